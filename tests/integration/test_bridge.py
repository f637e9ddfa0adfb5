"""The HIL bridge with real processes over real UDP sockets on 127.0.0.1."""

import subprocess
import sys
import time

import numpy as np
import pytest

from shiphil.bridge import free_udp_port, merged, run_bridge, summarise
from shipbase.config import load_scenario
from shiphil.offline import run_offline
from tests.conftest import SCENARIOS, scenario_path

from liveruns import RECORDED_S, RECORDED_SENSORS, recorded_lockstep


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory):
    """The file's lockstep runs, side by side (a lockstep pair mostly waits for its peer's
    datagram: on a loaded machine its wall time is the scheduler's latency, which runs
    side by side share): {(scenario, what): () -> (run, summary)}."""
    import concurrent.futures as cf

    def one(sc, duration, kw):
        p = scenario_path(sc)
        s = load_scenario(p, duration_s=duration)
        run = run_bridge(p, s, "lockstep", "nftsmc", duration_s=duration, **kw)
        return run, summarise(run, s, "nftsmc", "lockstep")

    jobs = {("paper_curve", "none"): ("paper_curve", 60.0, dict(sensors="none")),
            ("paper_line", "ardupilot"): ("paper_line", 60.0, dict(profile="ardupilot")),
            ("paper_curve", "hil"): ("paper_curve", 60.0, dict(profile="hil"))}
    def shared():  # the recorded run test_recording reads (liveruns.py)
        rec = recorded_lockstep(tmp_path_factory)
        assert (RECORDED_S, RECORDED_SENSORS) == (60.0, "none") and rec["summary"]["sensors"] == "none"
        return rec, rec["summary"]

    with cf.ThreadPoolExecutor(2) as ex:
        futs = {("paper_line", "none"): ex.submit(shared)}
        futs.update({k: ex.submit(one, *v) for k, v in jobs.items()})
        cf.wait(futs.values())
    return {k: f.result for k, f in futs.items()}  # a failed run fails (raises in) its own test only


@pytest.mark.parametrize("sc", ["paper_line", "paper_curve"])
def test_lockstep_reproduces_offline(sc, lockstep_runs):
    """With sensor noise off, lockstep over MAVLink = offline, step for step.

    What differs is only the float32 of LOCAL_POSITION_NED/ATTITUDE and
    HIL_ACTUATOR_CONTROLS: measured 1.3e-6 m on position over 60 s. The bound
    1e-3 m is 200 times below what a one-step timing slip would cause
    (10 m/s x 20 ms = 0.2 m), and a frame, sign or unit mistake is metres.
    tau_r is not compared step by step: its sign term (+-2e4 N m) may flip on
    a float32 rounding of S2 near zero; its total variation is (0.1%).
    The surge speed is held to 1e-3 m/s: the disturbance observer differences
    the velocity (gain m11 / Ts), so the float32 rounding of the velocity
    (1e-6 m/s at 10 m/s) moves it by up to 2.3e-4 m/s (measured; position 6e-5 m).
    """
    p = scenario_path(sc)
    s = load_scenario(p, duration_s=60.0)
    off = run_offline(s, "nftsmc")
    run, summ = lockstep_runs[(sc, "none")]()
    mb = summ["metrics"]
    m = merged(run)
    assert len(m["ap_t"]) == len(off["t"]) == 3000
    np.testing.assert_allclose(m["ap_t"], off["t"], atol=1e-9)
    for k in ("x", "y"):
        np.testing.assert_allclose(m["true_" + k], off[k], atol=1e-3, rtol=0)
    np.testing.assert_allclose(m["true_psi"], off["psi"], atol=1e-4, rtol=0)
    np.testing.assert_allclose(m["true_u"], off["u"], atol=1e-3, rtol=0)
    mo = off.metrics()
    assert mb["convergence_time_s"] == pytest.approx(mo["convergence_time_s"], abs=1e-6)
    assert mb["iae_m_s"] == pytest.approx(mo["iae_m_s"], rel=1e-5)
    assert mb["tv_tau_u_N"] == pytest.approx(mo["tv_tau_u_N"], rel=1e-4)
    assert mb["tv_tau_r_Nm"] == pytest.approx(mo["tv_tau_r_Nm"], rel=1e-3)
    # the same core raises the same alarms: the summary has the autopilot's, from its stderr
    assert summ["alarms"] == [text for _, text in off.events]


# each profile on one scenario and each scenario with one profile (the profiles' wire
# formats, round trips and watchdogs are tests/conformance/test_ports.py's)
@pytest.mark.parametrize(("sc", "profile"), [("paper_line", "ardupilot"), ("paper_curve", "hil")])
def test_both_profiles_close_the_loop_with_rtk_ins_noise(sc, profile, lockstep_runs):
    s = load_scenario(scenario_path(sc), duration_s=60.0)  # converged by ~22 s (rtk-ins): 38 s within 1 m after
    _, summ = lockstep_runs[(sc, profile)]()
    m = summ["metrics"]
    assert summ["sensors"] == "rtk-ins" and summ["command_profile"] == profile
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] < 60.0
    assert m["max_error_after_convergence_m"] < 1.0
    assert summ["link"]["failsafe_events"] == 0 and summ["link"]["bad_frames"] == 0
    assert summ["link"]["vessel_watchdog_events"] == 0
    assert summ["link"]["tx_commands"] >= int(s.duration_s * s.control_rate_hz)


def _cli(*args, timeout=60):
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout)


def _one_line_exit_2(r):
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr
    return lines[0]


@pytest.mark.parametrize("mod", ["shiphil.autopilot_app", "shiphil.emulator_app"])
def test_malformed_connection_string(mod):
    r = _cli(sys.executable, "-m", mod, "--config", str(scenario_path("paper_line")), "--connect", "udpin:nowhere")
    assert "udpin:nowhere" in _one_line_exit_2(r)


def test_a_rate_lockstep_cannot_run_is_exit_2_before_anything_starts():
    """lockstep needs the INS rate equal to the control rate: shiphil run says so in one line,
    exit 2, before a child starts (it was the emulator's exit 2, reported as "plant-emulator
    failed", exit 1, after both had started)."""
    from shipbase.config import OverrideError, load_scenario_dotted

    s = load_scenario_dotted(scenario_path("paper_line"), {"control_rate_hz": 20.0})
    t0 = time.monotonic()
    with pytest.raises(OverrideError) as ei:
        run_bridge(scenario_path("paper_line"), s, "lockstep", "nftsmc", duration_s=1.0)
    assert time.monotonic() - t0 < 1.0 and ei.value.exit_code == 2
    assert str(ei.value).endswith("hil.ins_rate_hz: 50.0: must equal control_rate_hz in lockstep")


def test_port_in_use():
    import socket

    port = free_udp_port()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    try:
        r = _cli(sys.executable, "-m", "shiphil.autopilot_app", "--config", str(scenario_path("paper_line")),
                 "--connect", f"udpin:127.0.0.1:{port}")
        assert "already in use" in _one_line_exit_2(r)
    finally:
        s.close()


def test_no_heartbeat_within_timeout(tmp_path):
    text = (SCENARIOS / "paper_line.toml").read_text().replace('"../vessels/', f'"{(SCENARIOS.parent / "vessels").as_posix()}/')
    cfg = tmp_path / "s.toml"
    cfg.write_text(text + "\n[hil]\nconnect_timeout_s = 1.0\n")
    t0 = time.monotonic()
    r = _cli(sys.executable, "-m", "shiphil.autopilot_app", "--config", str(cfg),
             "--connect", f"udpin:127.0.0.1:{free_udp_port()}")
    line = _one_line_exit_2(r)
    assert "no HEARTBEAT" in line and "1 s" in line
    assert time.monotonic() - t0 < 15


@pytest.mark.parametrize("bad", [["--profile", "px4"], ["--controller", "pid"], ["--mode", "warp"]])
def test_unknown_profile_controller_or_mode(bad, capsys):
    """The first case as a real process (where a traceback would show on stderr), the
    others through the CLI's main in this process (argparse's exit 2 and message)."""
    args = ["run", str(scenario_path("paper_line")), "--mode", "lockstep", *bad]
    if bad[0] == "--profile":
        r = _cli(sys.executable, "-m", "shiphil.cli", *args)
        rc, err = r.returncode, r.stderr
    else:
        from shiphil import cli

        with pytest.raises(SystemExit) as ei:
            cli.main(args)
        rc, err = ei.value.code, capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "invalid choice" in err


# SIGTERM to shiphil run (both children stop, nobody left in its process group) and a
# child killed mid-run (the run fails naming it, the other stopped, nobody left): the
# realtime runs of test_recording.py, which also read their recordings back
