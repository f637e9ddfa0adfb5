"""Signing and the source lock in a real run: the two apps in lockstep over
127.0.0.1 with ``--signing-key``, and a third process-like spoofer (its own
sockets, its own ports) sending the vessel's state into the autopilot and
commands into the emulator the whole time: unsigned, signed with another key,
and signed with the right key from another endpoint. No control step uses the
spoofed state (the autopilot's estimate is the emulator's truth at every
step), no spoofed command is applied (every applied command is the one the
autopilot sent for that step), and every kind is counted."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.mav import mavlink2, new_mav, pack
from drivers.mavlink_codec import HilCommand, encode_heartbeat, encode_hil_actuator_controls
from drivers.signing import Signing
from shiphil.bridge import merged

from conftest import scenario_path
from impair import await_port_file

KEY = bytes(range(100, 132))
LOOP = "127.0.0.1"
SPOOF_X = 500.0  # the spoofed position, far from the paper line's start
SPOOF_THRUST, SPOOF_STEER = 0.987654, -0.876543


def _udp_port_of(pid: int) -> int | None:
    """The local port of the UDP socket process ``pid`` holds (Linux /proc)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            t = os.readlink(fd)
        except OSError:
            continue
        if t.startswith("socket:["):
            inodes.add(t[8:-1])
    for line in Path(f"/proc/{pid}/net/udp").read_text().splitlines()[1:]:
        f = line.split()
        if f[9] in inodes:
            return int(f[1].split(":")[1], 16)
    return None


def _spoof_state(mav, signer=None):
    frames = [encode_heartbeat(mav, mavlink2.MAV_TYPE_SURFACE_BOAT, mavlink2.MAV_AUTOPILOT_GENERIC),
              bytes(pack(mav, mavlink2.MAVLink_local_position_ned_message(10, SPOOF_X, SPOOF_X, 0, 3, 3, 0))),
              bytes(pack(mav, mavlink2.MAVLink_attitude_message(10, 0, 0, 2.0, 0, 0, 0)))]
    data = b"".join(frames)
    return signer.sign_datagram(data) if signer is not None else data


def _spoof_command(mav, signer=None):
    data = encode_hil_actuator_controls(mav, HilCommand(0, SPOOF_THRUST, SPOOF_STEER))
    return signer.sign_datagram(data) if signer is not None else data


def _spoofed_run(tmp_path):
    """The signed lockstep run with the spoofers: (ap, emu, sent, ap_log, emu_log, ap_hist, emu_hist)."""
    key = tmp_path / "hil.key"
    key.write_bytes(KEY)
    os.chmod(key, 0o600)
    ap_hist, emu_hist = tmp_path / "ap.npz", tmp_path / "emu.npz"
    common = ["--config", str(scenario_path("paper_line")), "--mode", "lockstep", "--duration", "10",
              "--sensors", "none", "--signing-key", str(key), "--link", "mavlink"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    ap_log, emu_log = tmp_path / "ap.err", tmp_path / "emu.err"
    with open(ap_log, "w") as f:
        ap = subprocess.Popen([sys.executable, "-m", "shiphil.autopilot_app", *common, "--filter", "none",
                               "--connect", f"udpin:{LOOP}:0", "--port-file", str(tmp_path / "ap.port"),
                               "--history", str(ap_hist)],
                              stderr=f, stdout=subprocess.DEVNULL, env=env)
    port = await_port_file(tmp_path / "ap.port", ap)
    with open(emu_log, "w") as f:
        emu = subprocess.Popen([sys.executable, "-m", "shiphil.emulator_app", *common,
                                "--connect", f"udpout:{LOOP}:{port}", "--history", str(emu_hist)],
                               stderr=f, stdout=subprocess.DEVNULL, env=env)
    stop = threading.Event()
    sent = {"state": 0, "command": 0}

    def spoof():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((LOOP, 0))
        vessel_mav, ap_mav, other_mav = new_mav(1, 1), new_mav(245, 191), new_mav(77, 1)
        wrong = Signing(bytes(32))
        holder = Signing(KEY, link_id=5)  # a key holder at another endpoint: the source lock's case
        emu_port = None
        bound = False  # the key holder speaks once both are bound (before, the first to speak is trusted)
        try:
            while not stop.is_set():
                if not bound:
                    bound = "bound to vessel" in ap_log.read_text() and "bound to autopilot" in emu_log.read_text()
                for data in (_spoof_state(vessel_mav), _spoof_state(vessel_mav, wrong),
                             *((_spoof_state(vessel_mav, holder),) if bound else ())):
                    s.sendto(data, (LOOP, port))
                    sent["state"] += 1
                if emu_port is None and emu.poll() is None:
                    try:
                        emu_port = _udp_port_of(emu.pid)
                    except OSError:
                        pass
                if emu_port is not None:
                    for data in (_spoof_command(ap_mav), _spoof_command(other_mav), _spoof_command(ap_mav, wrong),
                                 *((_spoof_command(ap_mav, holder), _spoof_command(other_mav, holder))
                                   if bound else ())):
                        s.sendto(data, (LOOP, emu_port))
                        sent["command"] += 1
                time.sleep(0.002)
        finally:
            s.close()

    th = threading.Thread(target=spoof, daemon=True)
    th.start()
    try:
        ap.wait(timeout=120)
        emu.wait(timeout=30)
    finally:
        stop.set()
        th.join(5)
        for p in (ap, emu):
            if p.poll() is None:
                p.kill()
                p.wait()
    return ap, emu, sent, ap_log, emu_log, ap_hist, emu_hist


@pytest.fixture(scope="module", autouse=True)
def spoofed(tmp_path_factory):
    """The spoofed run starts with the module, in a thread: it mostly waits (lockstep over
    loopback, the spoofer's sleeps), and test_shiphil_run_with_a_signing_key_and_the_bad_keys
    runs meanwhile. (tmp dir, the run's outputs) when done."""
    import concurrent.futures as cf

    tmp = tmp_path_factory.mktemp("spoofed")
    ex = cf.ThreadPoolExecutor(1)
    fut = ex.submit(_spoofed_run, tmp)
    yield lambda: (tmp, fut.result())
    ex.shutdown(wait=True)


def _shiphil(*args, cwd):
    return subprocess.run([sys.executable, "-m", "shiphil.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def test_shiphil_run_with_a_signing_key_and_the_bad_keys(tmp_path):
    key = tmp_path / "hil.key"
    key.write_text(KEY.hex() + "\n")
    os.chmod(key, 0o600)
    summ = tmp_path / "s.json"
    r = _shiphil("run", str(scenario_path("paper_line")), "--mode", "lockstep", "--duration", "2", "--no-record",
                 "--quiet", "--signing-key", str(key), "--summary", str(summ), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    import json

    link = json.loads(summ.read_text())["link"]
    assert link["tx_commands"] >= 100 and link["bad_frames"] == 0
    assert all(link[k] == 0 for k in link if "rejected_" in k and k != "rejected_fields"), link
    assert "ALARM" not in r.stderr
    # a key readable by others, and a short one: one line, exit 2, nothing started
    os.chmod(key, 0o644)
    r = _shiphil("run", str(scenario_path("paper_line")), "--mode", "lockstep", "--signing-key", str(key),
                 cwd=tmp_path)
    assert r.returncode == 2 and "mode 0644" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    short = tmp_path / "short.key"
    short.write_bytes(KEY[:31])
    os.chmod(short, 0o600)
    r = subprocess.run([sys.executable, "-m", "shiphil.autopilot_app", "--config", str(scenario_path("paper_line")),
                        "--connect", "udpin:127.0.0.1:0", "--signing-key", str(short)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a 32-byte signing key" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_signed_lockstep_run_with_spoofers_uses_nothing_of_theirs(spoofed):
    tmp_path, (ap, emu, sent, ap_log, emu_log, ap_hist, emu_hist) = spoofed()
    ap_err, emu_err = ap_log.read_text(), emu_log.read_text()
    assert ap.returncode == 0, ap_err[-1500:] + emu_err[-1500:]
    assert emu.returncode == 0, emu_err[-2000:]
    assert sent["state"] > 100 and sent["command"] > 100, sent
    a, e = dict(np.load(ap_hist)), dict(np.load(emu_hist))
    m = merged({"autopilot": a, "emulator": e})
    assert len(m["ap_t"]) >= 490  # 10 s at 50 Hz, every step paired with the vessel's
    # no step used the spoofed state: the estimate is the truth (sensors "none", no filter)
    assert np.max(np.abs(m["ap_x"] - m["true_x"])) < 0.01 and np.max(np.abs(m["ap_y"] - m["true_y"])) < 0.01
    # every applied command is the one the autopilot sent for that step (float32 on the wire)
    assert np.max(np.abs(m["true_cmd_thrust"] - m["ap_thrust_n"])) < 1e-6
    assert np.max(np.abs(m["true_cmd_steer"] - m["ap_steer_n"])) < 1e-6
    assert not np.any(np.isclose(e["cmd_thrust"], SPOOF_THRUST, atol=1e-5))
    assert not np.any(np.isclose(e["cmd_steer"], SPOOF_STEER, atol=1e-5))
    # counted on both sides, each kind
    assert a["link_rejected_unsigned"] > 0 and a["link_rejected_bad_signature"] > 0, a
    assert a["link_rejected_source"] > 0
    assert e["link_rejected_unsigned"] > 0 and e["link_rejected_bad_signature"] > 0
    assert e["link_rejected_source"] > 0 and e["commands_foreign"] > 0
    assert e["commands_ok"] >= 490
    # and alarmed, at most once a second per kind (a 10 s lockstep run takes a few seconds)
    assert "is signing on at the vessel?" in ap_err and "bad signature" in ap_err
    assert ap_err.count("ALARM: unsigned frames") <= 20
    assert "is signing on at the autopilot?" in emu_err
    # the timestamps persisted beside the key, one state file per process
    assert (tmp_path / "hil.key.autopilot.state").exists() and (tmp_path / "hil.key.vessel.state").exists()
    # the run summary's "link" has the counters of both sides
    from shipbase.config import load_scenario
    from shiphil.bridge import summarise

    run = {"autopilot": a, "emulator": e, "duration_s": 10.0, "wall_s": 1.0, "command_profile": "hil",
           "sensors": "none", "state_filter": "none", "stderr": {"autopilot": ap_err, "plant-emulator": emu_err}}
    summ = summarise(run, load_scenario(scenario_path("paper_line")), "nftsmc", "lockstep")
    link = summ["link"]
    # and its "alarms" every one the autopilot raised, the spoofers' among them
    assert len(summ["alarms"]) == ap_err.count("autopilot: ALARM: ") > 0
    assert any(t.startswith("unsigned frames") for t in summ["alarms"]), summ["alarms"]
    assert link["rejected_unsigned"] == int(a["link_rejected_unsigned"]) > 0
    assert link["vessel_rejected_source"] == int(e["link_rejected_source"]) > 0
    assert link["vessel_commands_foreign"] == int(e["commands_foreign"]) > 0
