"""The autopilot against the emulator playing an ArduPilot Rover
(``hil.vessel_profile = "ardupilot-rover"``): two real processes over UDP on
127.0.0.1, in realtime, as the README's "Driving an ArduPilot boat" section
says to run them.

The boat starts as a stock Rover does for us (disarmed, HOLD, every stream at
its 1 Hz default); the README's parameter list is set (SYSID_MYGCS = the
autopilot's system id), and the autopilot is run with ``--arm --set-mode
MANUAL``. With SYSID_MYGCS left at its default (255) the autopilot must say why
nothing moves instead of steering a boat that ignores it.

The ship starts 3 m beside the line at the line's speed so that convergence
takes seconds, not the paper's minute; the run goes at twice real time.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys

import numpy as np
import pytest

from shiphil.bridge import merged

from conftest import SCENARIOS

PYTHON = sys.executable
SPEED = 2.0


def _scenario(tmp_path, **rover) -> str:
    text = (SCENARIOS / "paper_line.toml").read_text().replace(
        '"../vessels/', f'"{(SCENARIOS.parent / "vessels").as_posix()}/')
    init = (f"[initial_state]\nx_m = 0.0\ny_m = 3.0\npsi_rad = {math.atan2(1.0, 10.0)!r}\n"
            f"u_m_s = {math.hypot(10.0, 1.0)!r}\nv_m_s = 0.0\nr_rad_s = 0.0\n\n")
    head, _, rest = text.partition("[initial_state]")
    rest = rest.split("\n\n", 1)[1]
    text = head + init + rest
    text += (f'\n[hil]\nvessel_profile = "ardupilot-rover"\ncommand_profile = "ardupilot"\n'
             f"speed_factor = {SPEED}\n\n[hil.rover]\n")
    text += "".join(f"{k} = {v!r}\n".replace("'", '"').replace("True", "true").replace("False", "false")
                    for k, v in rover.items())
    p = tmp_path / "rover_line.toml"
    p.write_text(text)
    return str(p)


def _run(tmp_path, cfg: str, duration_s: float, *ap_args: str) -> tuple[dict, str, str]:
    pf = tmp_path / "ap.port"  # the autopilot binds a free port and names it; the boat waits for it
    emu_npz, ap_npz = tmp_path / "emu.npz", tmp_path / "ap.npz"
    wall = duration_s / SPEED
    # the vessel runs until the autopilot is done, then is stopped (as shiphil run does): a
    # fixed vessel duration ended before the autopilot's when the autopilot, which starts
    # after it, started more than that margin late (a loaded machine), and its last steps
    # then saw a vessel gone quiet (the fix age's p95 over 1 s, the error growing)
    emu = subprocess.Popen([PYTHON, "-m", "shiphil.emulator_app", "--config", cfg, "--connect",
                            "udpout:127.0.0.1:0", "--connect-port-file", str(pf), "--mode", "realtime", "--duration",
                            str(duration_s + 120.0), "--history", str(emu_npz)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ap = subprocess.run([PYTHON, "-m", "shiphil.autopilot_app", "--config", cfg, "--connect",
                             "udpin:127.0.0.1:0", "--port-file", str(pf), "--mode", "realtime", "--duration", str(duration_s),
                             "--history", str(ap_npz), *ap_args],
                            capture_output=True, text=True, timeout=wall + 40)
        emu.send_signal(signal.SIGTERM)  # it writes its history and exits 0
        emu_out, emu_err = emu.communicate(timeout=40)
    finally:
        if emu.poll() is None:
            emu.kill()
    assert ap.returncode == 0, ap.stderr
    assert emu.returncode == 0, emu_err
    run = {"autopilot": dict(np.load(ap_npz)), "emulator": dict(np.load(emu_npz))}
    return run, ap.stderr, emu_err


def test_autopilot_arms_sets_manual_and_tracks_a_rover_from_its_default_rates(tmp_path):
    cfg = _scenario(tmp_path, sysid_mygcs=245)  # README: SYSID_MYGCS = the autopilot's system id
    run, ap_err, emu_err = _run(tmp_path, cfg, 24.0, "--arm", "--set-mode", "MANUAL")
    e, a = run["emulator"], run["autopilot"]
    # the boat started disarmed in HOLD, and was armed and put in MANUAL by the autopilot
    assert e["vessel_armed"][0] == 0.0 and e["vessel_mode"][0] == 4.0
    assert e["vessel_armed"][-1] == 1.0 and e["vessel_mode"][-1] == 0.0
    armed_at = e["stamp_us"][np.argmax(e["vessel_armed"] > 0.5)] * 1e-6
    assert armed_at < 3.0, armed_at
    # nothing was applied before the boat was armed in MANUAL
    before = e["stamp_us"] * 1e-6 < armed_at
    assert np.all(e["cmd_thrust"][before] == 0.0) and np.all(e["cmd_steer"][before] == 0.0)
    assert np.abs(e["cmd_thrust"][~before]).max() > 0.05  # and then it was
    # the streams came at Rover's default 1 Hz first, and at the control rate once asked for: over
    # 80 frames a second of mission time (measured here 111; at the 1 Hz defaults about 10), and
    # the latest position and attitude typically a step old at most (median age, measured 4 ms;
    # at 1 Hz it would be 500). Not a tail: its 95th percentile, 7 ms here, was 110 ms once in a
    # suite that took 4:38 on this 2-core host, the loop's catch-up after the machine stalled
    # (ages 100, 111, 118, 126 ms on steps 20 ms apart), which is load, not the link's rate
    late = a["t"] > 5.0
    i0 = np.argmax(late)
    rate = (a["n_rx_frames"][-1] - a["n_rx_frames"][i0]) / (a["t"][-1] - a["t"][i0])
    assert rate > 80.0, rate
    for k in ("age_position_ms", "age_attitude_ms"):
        assert np.median(a[k][late]) <= 20.0, (k, np.median(a[k][late]))
    # and the boat was steered onto the line
    m = merged(run)
    # the control steps paired with the truth, and those a held-up loop skipped (said, not replayed).
    # How many are skipped is the host's load, not the link's: 948 rows and 2 % skipped once in a
    # clean-clone CI run, 6.5 % in another, 10 % beside two more realtime runs; the steering onto
    # the line below held in each. Bounded at 15 %, and every skip said
    skipped = int(a["steps_skipped"])
    assert len(m["ap_t"]) + skipped > 0.8 * 24.0 * 50 and skipped <= 0.15 * 24.0 * 50, (len(m["ap_t"]), skipped)
    assert (skipped > 0) == ("step(s) skipped, not replayed" in ap_err), skipped
    err = np.hypot(m["true_x"] - m["ap_x_d"], m["true_y"] - m["ap_y_d"])
    assert err[m["ap_t"] > 18.0].max() < 1.0, err[m["ap_t"] > 18.0].max()
    assert "vessel armed, MANUAL" in ap_err


def test_gcs_sysid_left_at_255_is_reported_and_nothing_moves(tmp_path):
    cfg = _scenario(tmp_path, start_armed=True, start_mode="MANUAL")  # SYSID_MYGCS left at 255
    run, ap_err, emu_err = _run(tmp_path, cfg, 6.0)
    line = next((ln for ln in ap_err.splitlines() if "SYSID_MYGCS" in ln), "")
    assert "255" in line and "245" in line, ap_err
    e = run["emulator"]
    assert np.all(e["cmd_thrust"] == 0.0) and np.all(e["cmd_steer"] == 0.0)
    # because the boat ignored what the autopilot sent, as a Rover does, not because nothing came
    assert "MANUAL_CONTROL from system 245 ignored" in emu_err, emu_err
