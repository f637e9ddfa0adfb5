"""``shiphil vessel-check`` as a user runs it: a subprocess on a loopback UDP
port, a minimal ArduPilot-shaped boat in a thread sending to it."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

from drivers.mav import mavlink2, new_mav, pack
from drivers.mavlink_codec import parse_stream
from shiphil.bridge import free_udp_port

from conftest import ROOT


def _loopback_boat(port: int, stop: threading.Event) -> None:
    """A minimal armed MANUAL Rover at 50 Hz over UDP to 127.0.0.1:port, answering
    COMMAND_LONG and SYSID_MYGCS (= 245) as ArduPilot does."""
    mav, rx = new_mav(1, 1), new_mav(1, 1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setblocking(False)
    t0 = time.monotonic()
    k = 0
    try:
        while not stop.is_set():
            tb = int((time.monotonic() - t0) * 1000) + 5000
            out = [mavlink2.MAVLink_attitude_message(tb, 0, 0, 0.1, 0, 0, 0.0),
                   mavlink2.MAVLink_local_position_ned_message(tb + 1, k * 0.2, 0.0, 0, 10.0, 0, 0)]
            if k % 5 == 0:
                out.append(mavlink2.MAVLink_gps_raw_int_message(int(time.time() * 1e6), 3, 245880000, 1180970000,
                                                                0, 80, 120, 1000, 0, 12))
                out.append(mavlink2.MAVLink_global_position_int_message(tb, 245880000, 1180970000, 0, 0, 1000, 0, 0, 0))
            if k % 50 == 0:
                out.append(mavlink2.MAVLink_heartbeat_message(11, 3, 129, 0, 4, 3))
            for m in out:
                s.sendto(pack(mav, m), ("127.0.0.1", port))
            try:
                while True:
                    data, addr = s.recvfrom(4096)
                    for m in parse_stream(rx, data)[0]:
                        if m.get_type() == "COMMAND_LONG":
                            s.sendto(pack(mav, mavlink2.MAVLink_command_ack_message(m.command, 0, 0, 0, 245, 191)), addr)
                        elif m.get_type() == "PARAM_REQUEST_READ" and m.param_id == "SYSID_MYGCS":
                            s.sendto(pack(mav, mavlink2.MAVLink_param_value_message(b"SYSID_MYGCS", 245.0, 4, 900, 1)),
                                     addr)
            except BlockingIOError:
                pass
            k += 1
            time.sleep(0.02)
    finally:
        s.close()


def test_vessel_check_over_loopback_exit_0():
    port = free_udp_port()
    stop = threading.Event()
    boat = threading.Thread(target=_loopback_boat, args=(port, stop), daemon=True)
    try:
        p = subprocess.Popen([sys.executable, "-m", "shiphil.cli", "vessel-check", "--connect",
                              f"udpin:127.0.0.1:{port}", "--seconds", "3.5"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(0.5)  # the check binds its port first
        boat.start()
        out, err = p.communicate(timeout=60)
    finally:
        stop.set()
    assert p.returncode == 0, out + err
    assert "SURFACE_BOAT, autopilot ARDUPILOTMEGA" in out and "armed, MANUAL" in out and "usable: yes" in out
