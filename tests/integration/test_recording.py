"""Rerun recordings of bridge runs, read back with rerun.chunk.RrdReader."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from shiphil.bridge import run_bridge
from shipbase.config import load_scenario
from tests.conftest import scenario_path

ENV = dict(os.environ)  # conftest points XDG at a private dir with rerun analytics disabled


def read_scalars(path):
    import rerun.chunk as rc

    out = {}
    for ch in rc.RrdReader(str(path)).stream().to_chunks():
        if ch.is_static:
            continue
        b = ch.to_record_batch()
        if "Scalars:scalars" not in b.schema.names or "sim_time" not in b.schema.names:
            continue
        t = b.column("sim_time").cast("int64").to_numpy() / 1e9
        v = np.array([x[0] for x in b.column("Scalars:scalars").to_pylist()], dtype=np.float64)
        ts, vs = out.get(ch.entity_path, (np.empty(0), np.empty(0)))
        out[ch.entity_path] = (np.concatenate([ts, t]), np.concatenate([vs, v]))
    for k, (t, v) in out.items():
        o = np.argsort(t, kind="stable")
        out[k] = (t[o], v[o])
    return out


def read_map(path):
    """The /map entities as drawn: {entity: array}; per-step ones sorted by sim_time."""
    import rerun.chunk as rc

    static, steps = {}, {}
    for ch in rc.RrdReader(str(path)).stream().to_chunks():
        ent = str(ch.entity_path)
        if not ent.startswith("/map"):
            continue
        b = ch.to_record_batch()
        for col in b.schema.names:
            if ":" not in col:
                continue
            vals = b.column(col).to_pylist()
            if ch.is_static:
                static[f"{ent}:{col.split(':')[1]}"] = vals[-1]
            else:
                t = b.column("sim_time").cast("int64").to_numpy()
                steps.setdefault(f"{ent}:{col.split(':')[1]}", []).extend(zip(t, [v[0] for v in vals]))
    out = dict(static)
    for k, tv in steps.items():
        tv.sort(key=lambda p: p[0])
        out[k] = np.array([v for _, v in tv], dtype=np.float64)
    return out


def verify(path):
    r = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "verify", str(path)], capture_output=True,
                       text=True, env=ENV, timeout=120)
    assert r.returncode == 0, r.stderr


def test_map_draws_north_up_and_east_right(tmp_path):
    """A recording written and read back: a point due north of the origin is
    drawn up (Rerun's 2D view: +y down), one due east to the right; the ship's
    bow points along its heading; the reference is in the same frame."""
    from shiphil.recording import Recorder, new_recording_id

    path = tmp_path / "map.rrd"
    L, B = 32.0, 7.0
    rows = [(0.0, 100.0, 0.0, 0.0), (1.0, 0.0, 100.0, np.pi / 2)]  # t, x north, y east, psi
    rec = Recorder(new_recording_id(), path=path)
    rec.static_map(np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0]]), L, B)  # north, then east
    rec.attach(rows, 0, [(1, "/truth/x"), (2, "/truth/y")], pose=(1, 2, 3))
    rec.close()
    m = read_map(path)
    north, east = m["/map/track:positions"]
    assert north[1] < -99.0 and abs(north[0]) < 1e-6  # up
    assert east[0] > 99.0 and abs(east[1]) < 1e-6  # right
    ref = np.array(m["/map/reference:strips"][0])
    np.testing.assert_allclose(ref, [[0, 0], [0, -100], [100, -100]], atol=1e-6)
    np.testing.assert_allclose(m["/map/ship:translation"][:, :2], [north, east], atol=1e-6)
    hull = np.array(m["/map/ship/hull:strips"][0])
    for q, bow_dir in zip(m["/map/ship:quaternion"], ((0.0, -1.0), (1.0, 0.0))):
        qv, w = q[:3], q[3]
        v3 = np.c_[hull, np.zeros(len(hull))]
        t = 2.0 * np.cross(qv, v3)
        turned = (v3 + w * t + np.cross(qv, t))[:, :2]
        np.testing.assert_allclose(turned[np.argmax(turned @ bow_dir)], 0.5 * L * np.array(bow_dir), atol=1e-5)
    assert any(lab.startswith("N ") for lab in m["/map/grid/labels:labels"])
    assert m["/map/north:labels"] == ["N"] and m["/map/north:vectors"][0][1] < 0


def test_lockstep_recording_has_every_step_of_both_processes(tmp_path):
    import io

    from shiphil.progress import Progress
    from shiphil.recording import ned_to_map

    p = scenario_path("paper_line")
    s = load_scenario(p, duration_s=20.0)
    out = tmp_path / "run.rrd"
    prog = Progress(20.0, "run", io.StringIO(), delay_s=0.0, interval_s=0.0, tty=False)
    run = run_bridge(p, s, "lockstep", "nftsmc", duration_s=20.0, rrd=out, progress=prog)
    verify(out)
    # the progress line followed the autopilot's sim time to the end
    sims = [float(line.split(": ")[1].split(" /")[0]) for line in prog.lines]
    assert sims and sims == sorted(sims) and sims[-1] == 20.0, prog.lines
    # the merged map: the truth as the track, north up and east right
    track = read_map(out)["/map/track:positions"]
    np.testing.assert_allclose(track, ned_to_map(run["emulator"]["x"], run["emulator"]["y"]), atol=1e-3)
    rec = read_scalars(out)
    e, a = run["emulator"], run["autopilot"]
    n = int(round(20.0 * s.control_rate_hz))
    # the emulator's truth: every step, in order, no gap, no duplicate, equal values
    t, x = rec["/truth/x"]
    assert len(t) == len(e["stamp_us"]) == n
    np.testing.assert_array_equal(np.round(t * 1e6), e["stamp_us"])
    assert np.all(np.diff(t) > 0)
    np.testing.assert_array_equal(x, e["x"])
    np.testing.assert_array_equal(rec["/actuators/tau_r"][1], e["tau_r"])
    np.testing.assert_array_equal(rec["/sensors/psi"][1], e["sens_psi"])
    # the autopilot's side: every control step with its values
    for ent, col in (("/estimate/y", "y"), ("/control/surge/s1", "s1"), ("/control/command/tau_u", "tau_u_cmd"),
                     ("/control/sent/steer", "steer_n"), ("/timing/compute_us", "compute_us"),
                     ("/control/mission_time", "t")):
        t, v = rec[ent]
        assert len(t) == len(a["t"]) == n, ent
        np.testing.assert_array_equal(np.round(t * 1e6), a["stamp_us"])
        np.testing.assert_array_equal(v, a[col])
    # both telemetry logs beside the recording, read by pymavlink's own mavlogdump: every
    # command the autopilot sent and every state the vessel published, in order
    assert run["tlogs"] == {"autopilot": str(tmp_path / "run.autopilot.tlog"),
                            "vessel": str(tmp_path / "run.vessel.tlog")}
    for side, sent in (("autopilot", "HIL_ACTUATOR_CONTROLS"), ("vessel", "LOCAL_POSITION_NED")):
        dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", sent,
                               run["tlogs"][side]], capture_output=True, text=True, timeout=60)
        assert dump.returncode == 0, dump.stderr
        lines = [ln for ln in dump.stdout.splitlines() if sent in ln]
        stamps = [int(ln.split("time_usec : " if sent == "HIL_ACTUATOR_CONTROLS" else "time_boot_ms : ")[1]
                      .split(",")[0]) for ln in lines]
        if side == "autopilot":  # one command a step, answering each state in turn (again for a re-sent
            # state: README "Impairment"), then the neutral at exit
            steps = [st for i, st in enumerate(stamps[:-1]) if i == 0 or st != stamps[i - 1]]
            assert steps == [k * 20_000 for k in range(n)] and "controls : [0.0, 0.0," in lines[-1]
        else:  # one state a step in order, re-sent when an answer is late (README "Impairment"), then the
            # state after the last step (it tells the autopilot its last answer came)
            assert sorted(set(stamps)) == [k * 20 for k in range(n + 1)] and stamps == sorted(stamps)


def test_sigterm_half_way_leaves_a_complete_readable_recording(tmp_path):
    """SIGTERM to shiphil run once it is going: both children stop cleanly and the
    recording is whole up to the stop. (A Ctrl-C to the whole group followed by SIGTERM
    still ends with a child killed by SIGTERM now and then: issue 13's signal work.)"""
    out = tmp_path / "stopped.rrd"
    proc = subprocess.Popen(
        [sys.executable, "-m", "shiphil.cli", "run", str(scenario_path("paper_line")), "--mode", "realtime",
         "--duration", "30", "--rrd", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, start_new_session=True,
    )
    seen = []
    for line in proc.stderr:  # stopped once the run is going: its first progress line (10 %, 3 s sim)
        seen.append(line)
        if " s sim (" in line:
            break
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    err = "".join(seen) + err
    assert "Traceback" not in err and "did not stop cleanly" not in err, err
    assert err.strip().splitlines()[-1] == "shiphil: interrupted", err
    assert "(100%)" not in err, err  # a stopped run's progress does not claim the end
    assert out.exists()
    verify(out)
    rec = read_scalars(out)
    # the vessel's truth: every INS step up to the stop, no gap
    t, _ = rec["/truth/x"]
    # the run got going before the stop (the start-up, recorders included, takes 3-7 s of the
    # 9 on a loaded machine)
    assert len(t) > 50 and t[-1] > 1.0
    np.testing.assert_allclose(np.diff(t), 0.02, atol=1e-6)
    # the autopilot: every control step up to the stop, no gap. Its samples sit at
    # the stamp of the state each step used, which repeats when a step held a late
    # sample, so the steps are counted on the mission-time values themselves.
    _, mt = rec["/control/mission_time"]
    assert len(mt) > 50 and mt[-1] > 1.0
    np.testing.assert_allclose(np.diff(np.sort(mt)), 0.02, atol=1e-9)
    for ent in ("/estimate/x", "/control/command/tau_u", "/timing/lateness_ms"):
        assert len(rec[ent][0]) == len(mt), ent
    # the processes stopped at about the same moment: their last samples are close
    assert abs(rec["/truth/x"][0][-1] - rec["/estimate/x"][0][-1]) < 1.0


def test_inspect_reports_the_summary_metrics_of_a_bridge_run(tmp_path):
    rrd, summ, ins = tmp_path / "r.rrd", tmp_path / "s.json", tmp_path / "i.json"
    r = subprocess.run(
        [sys.executable, "-m", "shiphil.cli", "run", str(scenario_path("paper_line")), "--mode", "lockstep",
         "--duration", "30", "--rrd", str(rrd), "--summary", str(summ)],
        capture_output=True, text=True, env=ENV, timeout=180,
    )
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "shiphil.cli", "inspect", str(rrd), "--json", str(ins)],
                       capture_output=True, text=True, env=ENV, timeout=120)
    assert r.returncode == 0, r.stderr
    import json

    a = json.loads(summ.read_text())["metrics"]
    b = json.loads(ins.read_text())
    assert set(a) == set(b)
    for k in a:
        if a[k] is None:
            assert b[k] is None, k
        else:
            assert b[k] == pytest.approx(a[k], rel=1e-9, abs=1e-12), k


@pytest.mark.parametrize("cmd", [["inspect"], ["compare"], ["report", "--out", "OUT"]])
def test_missing_or_corrupt_recording_is_one_line_exit_2(tmp_path, cmd, capsys):
    """The CLI's main in this process (an exception would fail the test); one
    case as a real process, where a traceback would show on stderr."""
    from shiphil import cli

    bad = tmp_path / "bad.rrd"
    bad.write_bytes(os.urandom(100))
    for path in (tmp_path / "missing.rrd", bad):
        args = [str(tmp_path / "out") if a == "OUT" else a for a in cmd]
        if cmd == ["inspect"] and path == bad:
            r = subprocess.run([sys.executable, "-m", "shiphil.cli", args[0], str(path), *args[1:]],
                               capture_output=True, text=True, env=ENV, timeout=60)
            rc, err = r.returncode, r.stderr
        else:
            rc, err = cli.main([args[0], str(path), *args[1:]]), capsys.readouterr().err
        assert rc == 2
        lines = err.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and "Traceback" not in err


def test_a_child_killed_hard_still_leaves_its_recording(tmp_path):
    """SIGKILL of the emulator mid-run: its recorder process sees the pipe close
    and writes what it had and its footer; the merged file verifies."""
    out = tmp_path / "killed.rrd"
    p = subprocess.Popen(
        [sys.executable, "-m", "shiphil.cli", "run", str(scenario_path("paper_line")), "--mode", "realtime",
         "--duration", "60", "--rrd", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, start_new_session=True,
    )
    seen = []
    for line in p.stderr:  # killed once the run is going: its first progress line (3 s sim), then 1 s more
        seen.append(line)
        if " s sim (" in line:
            break
    time.sleep(1.0)
    kids = subprocess.run(["pgrep", "-g", str(p.pid), "-f", "shiphil.emulator_app"], capture_output=True, text=True)
    pids = [int(x) for x in kids.stdout.split()]
    assert pids
    os.kill(min(pids), signal.SIGKILL)  # the emulator itself (its recorder has a larger pid)
    _, err = p.communicate(timeout=60)
    err = "".join(seen) + err
    assert p.returncode == 1 and "plant-emulator failed" in err
    verify(out)
    rec = read_scalars(out)
    t, _ = rec["/truth/x"]
    # the truth up to the last flush before the kill (0.5 s batches): past the 3 s of the
    # first progress line
    assert t[-1] > 2.5
    np.testing.assert_allclose(np.diff(t), 0.02, atol=1e-6)


def test_a_second_signal_during_cleanup_does_not_crash_either_process(tmp_path):
    """SIGINT, then SIGTERM 20 ms later while the process cleans up (its neutral command,
    its recording's footer): a clean stop, exit 0, the recording whole. It used to be a
    traceback out of the cleanup and exit 1 in both processes."""
    from shiphil.bridge import free_udp_port

    port = free_udp_port()
    cfg = str(scenario_path("paper_line"))
    common = ["--config", cfg, "--mode", "realtime", "--duration", "30"]
    emu = subprocess.Popen([sys.executable, "-m", "shiphil.emulator_app", *common, "--connect",
                            f"udpout:127.0.0.1:{port}", "--rrd", str(tmp_path / "e.rrd")],
                           stderr=subprocess.PIPE, text=True, env=ENV)
    ap = subprocess.Popen([sys.executable, "-m", "shiphil.autopilot_app", *common, "--connect",
                           f"udpin:127.0.0.1:{port}", "--rrd", str(tmp_path / "a.rrd")],
                          stderr=subprocess.PIPE, text=True, env=ENV)
    procs = {"autopilot": ap, "plant-emulator": emu}
    try:
        time.sleep(6.0)
        for p in procs.values():
            p.send_signal(signal.SIGINT)
        time.sleep(0.02)
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        errs = {name: p.communicate(timeout=60)[1] for name, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    for name, p in procs.items():
        assert p.returncode == 0 and "Traceback" not in errs[name], (name, errs[name])
        assert "stopped by signal" in errs[name]
    for part in ("a.rrd", "e.rrd"):
        verify(tmp_path / part)
