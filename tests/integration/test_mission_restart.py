"""A restarted autopilot resumes its mission against the still-running vessel
(README "Mission clock and restarts"): two real processes in realtime on
127.0.0.1, the autopilot killed (SIGKILL) a few seconds in.

Without --resume-mission (or --new-mission) the restart refuses: exit 2, one
line naming the mission file and both options. With it, the reference goes on
at the vessel's time: the first resumed step is at the mission time the
vessel has reached (not t = 0: the ship is not sent back toward the start),
and the ship, on the line at its speed, is tracked to within a few metres
(it coasted on the neutral command while no autopilot ran).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

from impair import await_port_file
from test_failsafe import _on_line_scenario

DURATION_S = 10.0


def _cmd(app, scenario, *extra):
    return [sys.executable, "-m", f"shiphil.{app}", "--config", scenario, "--mode", "realtime",
            "--link", "mavlink", *extra]


def test_killed_autopilot_resumes_its_mission_or_refuses_to_start_it_over(tmp_path_factory, tmp_path):
    scenario = _on_line_scenario(tmp_path_factory)
    mission = tmp_path / "run.mission.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    pf = tmp_path / "ap.port"  # the first autopilot binds a free port (as shiphil run starts it)
    common = ("--duration", repr(DURATION_S), "--mission-file", str(mission))
    ap1 = subprocess.Popen(_cmd("autopilot_app", scenario, *common, "--connect", "udpin:127.0.0.1:0", "--port-file",
                                str(pf), "--history", str(tmp_path / "ap1.npz")), env=env, stderr=subprocess.DEVNULL)
    emu = subprocess.Popen(_cmd("emulator_app", scenario, "--duration", repr(DURATION_S + 2.0),
                                "--connect", "udpout:127.0.0.1:0", "--connect-port-file", str(pf)), env=env,
                           stderr=subprocess.DEVNULL)
    try:
        # the later autopilots on that port: where the vessel sends (a boat's fixed ground-station port)
        ap_args = (*common, "--connect", f"udpin:127.0.0.1:{await_port_file(pf, ap1, 40.0)}")
        deadline = time.monotonic() + 40.0  # process start-up on a loaded machine
        while not mission.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert mission.exists(), "the autopilot wrote no mission file"
        time.sleep(1.0)
        # the frame (offset, origin) is in it: the resumed autopilot takes it, not a new one
        frame = json.loads(mission.read_text())["frame"]
        assert len(frame["offset_m"]) == 2 and frame["origin"][:2] == [24.588, 118.097], frame
        # a second autopilot while the mission is unfinished: refused before it touches the link
        refused = subprocess.run(_cmd("autopilot_app", scenario, *ap_args), env=env, capture_output=True,
                                 text=True, timeout=60)
        assert refused.returncode == 2
        lines = refused.stderr.strip().splitlines()
        assert len(lines) == 1 and str(mission) in lines[0], refused.stderr
        assert "--resume-mission" in lines[0] and "--new-mission" in lines[0] and "Traceback" not in refused.stderr
        ap1.send_signal(signal.SIGKILL)
        ap1.wait()
        hist = tmp_path / "ap2.npz"
        resumed = subprocess.run(_cmd("autopilot_app", scenario, *ap_args, "--resume-mission", "--history", str(hist)),
                                 env=env, capture_output=True, text=True, timeout=60)
        assert resumed.returncode == 0, resumed.stderr
        assert "mission resumed at t = " in resumed.stderr
    finally:
        for p in (ap1, emu):
            if p.poll() is None:
                p.kill()
            p.wait()
    h = np.load(hist)
    t, start = h["t"], int(h["mission_start_usec"])
    # the vessel's time went on while no autopilot ran: the first step is there, >= 2 s in
    assert t[0] >= 2.0 and t[-1] == np.float64(DURATION_S - 0.02)
    assert np.all(np.diff(t) > 0)
    # each step's stamp within 0.1 s of its mission time (the same anchor as the first run's)
    drift = t - (h["stamp_us"] - start) / 1e6
    assert np.abs(drift).max() <= 0.1 and abs(drift.mean()) <= 0.02
    # the reference continues at the vessel's time (on the line x = 10 t) and only forward, never
    # back toward the start (where the ship is against it depends on how long no autopilot ran:
    # the ship coasts on the watchdog's neutral command, a loaded machine's start-up is slower)
    err = np.hypot(h["x"] - h["x_d"], h["y"] - h["y_d"])
    assert abs(h["x_d"][0] - 10.0 * t[0]) < 1.0 and np.all(np.diff(h["x_d"]) > 0)
    assert err.max() < 0.3 * h["x"][0], (err[0], err.max(), h["x"][0])
