"""Real ground stations against a real emulator process on 127.0.0.1:
MAVSDK (the native binding, 4.x) sees a boat with position, heading, health,
home, its armed state and that it can be armed, and arms it; MAVProxy,
headless, counts no lost packet and pymavlink, through MAVProxy's output,
reads the parameter list and counts no gap in the sequence numbers;
mavlogdump reads MAVProxy's telemetry log. Nothing binds or sends beyond
the loopback, and nothing broadcasts."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from shiphil.bridge import free_udp_port
from tests.conftest import scenario_path

ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def _emulator(port: int, profile: str, duration: float) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "shiphil.emulator_app", "--config", str(scenario_path("paper_line")),
         "--connect", f"udpout:127.0.0.1:{port}", "--mode", "realtime", "--duration", str(duration),
         "--vessel-profile", profile, "--sensors", "rtk-ins"],
        env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _udp_sockets_of_this_process() -> list[tuple[str, int, bool]]:
    """(local address, port, SO_BROADCAST) of every UDP socket this process holds."""
    inodes = {}
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes[target[8:-1]] = int(fd)
    out = []
    for table in ("/proc/self/net/udp", "/proc/self/net/udp6"):
        if not Path(table).exists():
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[9] not in inodes:
                continue
            hexaddr, hexport = f[1].split(":")
            addr = socket.inet_ntoa(bytes.fromhex(hexaddr)[::-1]) if len(hexaddr) == 8 else hexaddr
            try:  # another thread (the MAVProxy session's) may have closed it meanwhile
                s = socket.socket(fileno=os.dup(inodes[f[9]]))
            except OSError:
                continue
            try:
                bcast = bool(s.getsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST))
            finally:
                s.close()
            out.append((addr, int(hexport, 16), bcast))
    return out


def test_mavsdk_sees_a_rover_it_can_arm():
    import mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.telemetry import Telemetry

    port = free_udp_port()
    before = set(_udp_sockets_of_this_process())
    m = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    emu = None
    try:
        assert m.add_any_connection(f"udpin://127.0.0.1:{port}") == mavsdk.ConnectionResult.SUCCESS
        new = set(_udp_sockets_of_this_process()) - before
        assert new and all(addr == "127.0.0.1" and not bcast for addr, _, bcast in new), new
        emu = _emulator(port, "ardupilot-rover", 20.0)
        system = m.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no vehicle"
        tel = Telemetry(system)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            h = tel.health()
            if h.is_global_position_ok and h.is_home_position_ok and h.is_armable:
                break
            time.sleep(0.2)
        h = tel.health()
        assert h.is_global_position_ok and h.is_local_position_ok and h.is_home_position_ok and h.is_armable, h
        assert h.is_gyrometer_calibration_ok and not h.is_magnetometer_calibration_ok  # no magnetometer: said so
        pos = tel.position()
        assert pos.latitude_deg == pytest.approx(24.5884, abs=1e-3) and pos.longitude_deg == pytest.approx(118.0972, abs=1e-3)
        hdg = tel.heading().heading_deg
        assert min(hdg, 360.0 - hdg) < 5.0  # the ship starts heading north
        home = tel.home()
        assert home.latitude_deg == pytest.approx(24.5880, abs=1e-6)
        gps = tel.gps_info()
        assert gps.num_satellites == 24 and int(gps.fix_type) == 6  # RTK fixed, from the sensor profile
        assert tel.armed() is False  # a Rover starts disarmed here
        Action(system).arm()  # COMMAND_LONG ARM_DISARM, answered ACCEPTED
        deadline = time.monotonic() + 5.0
        while not tel.armed() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert tel.armed() is True
        assert all(addr == "127.0.0.1" and not bcast for addr, _, bcast in
                   set(_udp_sockets_of_this_process()) - before)
    finally:
        if emu is not None:
            emu.terminate()
            err = emu.communicate(timeout=10)[1]
            assert "Traceback" not in err, err
        m.destroy()


def _mavproxy_session(tmp_path):
    """MAVProxy between the emulator and a pymavlink ground station: (the parameters read
    {index: (id, value, count)}, pymavlink's message and loss counts after 1 s more,
    MAVProxy's output, its telemetry log)."""
    import MAVProxy  # noqa: F401  (installed by make install; a missing client fails the test)
    from drivers.mav import mavutil

    p1, p2 = free_udp_port(), free_udp_port()
    tlog = tmp_path / "mp.tlog"
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{p2}", source_system=250, source_component=190)
    mp = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{p1}",
         f"--out=udpout:127.0.0.1:{p2}", f"--state-basedir={tmp_path}", f"--logfile={tlog}",
         "--default-modules=link,param,mode,arm,cmdlong,log,misc"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    emu = _emulator(p1, "hil", 30.0)
    try:
        assert gcs.wait_heartbeat(timeout=15) is not None
        gcs.mav.param_request_list_send(1, 1)
        params, deadline = {}, time.monotonic() + 5.0
        while time.monotonic() < deadline:
            msg = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcSystem() == 1:
                params[msg.param_index] = (msg.param_id, msg.param_value, msg.param_count)
                if len(params) == msg.param_count:
                    break
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            gcs.recv_match(blocking=True, timeout=0.1)
        counts = (gcs.mav_count, gcs.mav_loss)
        mp.stdin.write("link\n")
        mp.stdin.flush()
        time.sleep(0.5)
        mp.stdin.write("exit\n")
        mp.stdin.flush()
        out = mp.communicate(timeout=20)[0]
    finally:
        for p in (mp, emu):
            if p.poll() is None:
                p.kill()
                p.communicate()
        gcs.close()
    return params, counts, out, tlog


@pytest.fixture(scope="module", autouse=True)
def mavproxy(tmp_path_factory):
    """The MAVProxy session starts with the module, in a thread (it mostly waits), while the
    MAVSDK test runs; its ground station's socket is loopback too (the MAVSDK test's check
    of this process's new sockets sees it)."""
    import concurrent.futures as cf

    ex = cf.ThreadPoolExecutor(1)
    fut = ex.submit(_mavproxy_session, tmp_path_factory.mktemp("mavproxy"))
    yield fut.result
    ex.shutdown(wait=True)


def test_mavproxy_and_pymavlink_lose_nothing_and_read_the_parameters(mavproxy):
    params, (mav_count, mav_loss), out, tlog = mavproxy()
    count = next(iter(params.values()))[2]
    assert sorted(params) == list(range(count)) and {c for _, _, c in params.values()} == {count}
    assert dict((n, v) for n, v, _ in params.values())["SYSID_THISMAV"] == 1
    assert mav_count > 100 and mav_loss == 0  # pymavlink's count from the sequence numbers
    line = next(ln for ln in out.splitlines() if "link 1" in ln)
    assert " 0 lost" in line and "0.0% loss" in line, line
    assert "Mode MANUAL" in out  # custom_mode 0 read as ArduPilot's name for it
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types",
                           "SYS_STATUS,HOME_POSITION,GPS_RAW_INT", str(tlog)],
                          capture_output=True, text=True, timeout=60)
    # mavlogdump exits 0 on any file (garbage gives BAD_DATA lines): the 1 Hz types are there, and
    # nothing but the types asked for (HOME_POSITION, 0.2 Hz, may not come in a run this short)
    kinds = {ln.split("{", 1)[0].split()[-1] for ln in dump.stdout.splitlines() if "{" in ln}
    assert dump.returncode == 0 and {"SYS_STATUS", "GPS_RAW_INT"} <= kinds <= {
        "SYS_STATUS", "HOME_POSITION", "GPS_RAW_INT"}, (kinds, dump.stdout[-500:])
