"""Rerun recordings of bridge runs, read back with rerun.chunk.RrdReader."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from liveruns import RECORDED_S, recorded_lockstep
from tests.conftest import scenario_path, terminal_popen, verify_rrd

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


verify = verify_rrd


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


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One recorded lockstep bridge run (liveruns.py: 60 s of paper_line, sensor noise
    off, shared with test_inspect_streaming and test_bridge's lockstep = offline) read by
    the tests below."""
    return recorded_lockstep(tmp_path_factory)


def test_lockstep_recording_has_every_step_of_both_processes(recorded):
    from shiphil.recording import ned_to_map

    run, s, out = recorded, recorded["scenario"], recorded["rrd"]
    verify(out)
    # the progress line followed the autopilot's sim time to the end
    sims = [float(line.split(": ")[1].split(" /")[0]) for line in run["progress_lines"]]
    assert sims and sims == sorted(sims) and sims[-1] == RECORDED_S, run["progress_lines"]
    # the merged map: the truth as the track, north up and east right
    track = read_map(out)["/map/track:positions"]
    np.testing.assert_allclose(track, ned_to_map(run["emulator"]["x"], run["emulator"]["y"]), atol=1e-3)
    rec = read_scalars(out)
    e, a = run["emulator"], run["autopilot"]
    n = int(round(RECORDED_S * s.control_rate_hz))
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
    assert run["tlogs"] == {"autopilot": str(out.parent / "run.autopilot.tlog"),
                            "vessel": str(out.parent / "run.vessel.tlog")}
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


def test_inspect_reports_the_summary_metrics_of_a_bridge_run(recorded, tmp_path, capsys):
    """``shiphil inspect --json`` of the recording gives the run's summary metrics (the
    summary ``shiphil run --summary`` writes: shiphil.bridge.summarise of the run). The
    CLI's main in this process: the command as a process (its exit code, no traceback)
    is test_missing_or_corrupt_recording_is_one_line_exit_2's."""
    import json

    from shiphil import cli

    ins = tmp_path / "i.json"
    assert cli.main(["inspect", str(recorded["rrd"]), "--json", str(ins)]) == 0
    assert "paper_line" in capsys.readouterr().out
    a = recorded["summary"]["metrics"]
    b = json.loads(ins.read_text())
    assert set(a) == set(b)
    assert a["convergence_time_s"] is not None  # 60 s: converged, every metric has a value
    for k in a:
        if a[k] is None:
            assert b[k] is None, k
        else:
            assert b[k] == pytest.approx(a[k], rel=1e-9, abs=1e-12), k


def _group_gone(pgid: int, within_s: float = 3.0) -> bool:
    """Nobody left in the process group (the run's children and their recorders) within
    ``within_s`` of the run's own exit."""
    end = time.monotonic() + within_s
    while True:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        if time.monotonic() > end:
            return False
        time.sleep(0.1)


def _until_first_progress(proc) -> list[str]:
    seen = []
    for line in proc.stderr:  # the run is going: its first progress line (10 %, 3 s sim)
        seen.append(line)
        if " s sim (" in line:
            break
    return seen


def _stopped_run(out, duration_s: str, stop) -> dict:
    """``shiphil run paper_line`` in realtime, recorded to ``out``, in a session of its own;
    ``stop(proc)`` once its first progress line is out (it returns what the test needs to
    know of it); then the run's end: {"rc", "err", "rrd", "group_gone", "stop"}."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "shiphil.cli", "run", str(scenario_path("paper_line")), "--mode", "realtime",
         "--duration", duration_s, "--rrd", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, start_new_session=True,
    )
    try:
        seen = _until_first_progress(proc)
        stopped = stop(proc)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return {"rc": proc.returncode, "err": "".join(seen) + err, "rrd": out, "group_gone": _group_gone(proc.pid),
            "stop": stopped}


def _sigterm_run(d):
    """SIGTERM to shiphil run once it is going."""
    return _stopped_run(d / "stopped.rrd", "30", lambda proc: proc.send_signal(signal.SIGTERM))


def _sigkill_emulator_run(d):
    """SIGKILL of the emulator 1 s after shiphil run's first progress line."""
    def kill_emulator(proc) -> bool:
        time.sleep(1.0)
        kids = subprocess.run(["pgrep", "-g", str(proc.pid), "-f", "shiphil.emulator_app"], capture_output=True,
                              text=True)
        pids = [int(x) for x in kids.stdout.split()]
        if pids:
            os.kill(min(pids), signal.SIGKILL)  # the emulator (python -m shiphil.emulator_app) itself
        return bool(pids)

    r = _stopped_run(d / "killed.rrd", "60", kill_emulator)
    r["found"] = r.pop("stop")
    return r


def _second_signal_run(d):
    """The two apps by hand: SIGINT once both run (the autopilot's progress file past
    1 s of sim time), SIGTERM 20 ms later, while each process cleans up."""
    from shiphil.recording import read_progress

    pf = d / "ap.port"  # the autopilot binds a free port and names it; the vessel waits for it
    cfg = str(scenario_path("paper_line"))
    common = ["--config", cfg, "--mode", "realtime", "--duration", "30"]
    emu = subprocess.Popen([sys.executable, "-m", "shiphil.emulator_app", *common, "--connect",
                            "udpout:127.0.0.1:0", "--connect-port-file", str(pf), "--rrd", str(d / "e.rrd")],
                           stderr=subprocess.PIPE, text=True, env=ENV)
    ap = subprocess.Popen([sys.executable, "-m", "shiphil.autopilot_app", *common, "--connect",
                           "udpin:127.0.0.1:0", "--port-file", str(pf), "--rrd", str(d / "a.rrd"),
                           "--progress-file", str(d / "progress")],
                          stderr=subprocess.PIPE, text=True, env=ENV)
    procs = {"autopilot": ap, "plant-emulator": emu}
    try:
        deadline = time.monotonic() + 60.0
        while (read_progress(d / "progress") or 0.0) < 1.0:  # the run is going
            assert all(p.poll() is None for p in procs.values()) and time.monotonic() < deadline, \
                "the run did not reach 1 s"
            time.sleep(0.05)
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
                p.wait()
    return {"rc": {n: p.returncode for n, p in procs.items()}, "err": errs, "parts": [d / "a.rrd", d / "e.rrd"]}


@pytest.fixture(scope="module", autouse=True)
def stopped(tmp_path_factory):
    """The three realtime runs stopped by a signal, at the same time and from the module's
    start, in threads (each waits for its run to get going, mostly sleeping), while the
    tests before them run: {"sigterm", "sigkill", "second"} -> () -> the run's outcome."""
    import concurrent.futures as cf

    runs = {"sigterm": _sigterm_run, "sigkill": _sigkill_emulator_run, "second": _second_signal_run}
    ex = cf.ThreadPoolExecutor(len(runs))
    futs = {k: ex.submit(f, tmp_path_factory.mktemp(k)) for k, f in runs.items()}
    yield {k: f.result for k, f in futs.items()}
    ex.shutdown(wait=True)


def test_sigterm_half_way_leaves_a_complete_readable_recording(stopped):
    """SIGTERM to shiphil run once it is going: both children stop cleanly, nobody is
    left in the run's process group, and the recording is whole up to the stop. (A
    Ctrl-C to the whole group followed by SIGTERM still ends with a child killed by
    SIGTERM now and then: issue 13's signal work.)"""
    r = stopped["sigterm"]()
    err, out = r["err"], r["rrd"]
    assert r["rc"] != 0 and "Traceback" not in err and "did not stop cleanly" not in err, err
    assert err.strip().splitlines()[-1] == "shiphil: interrupted", err
    assert "(100%)" not in err, err  # a stopped run's progress does not claim the end
    assert r["group_gone"], "children left in the run's process group"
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
    # on the 0.02 s grid, once each; a step missing only where the loop was held up (a loaded
    # host: it skips the steps it missed, says so, and does not replay them)
    d = np.diff(np.sort(mt)) / 0.02
    np.testing.assert_allclose(d, np.round(d), atol=1e-6)
    assert d.min() > 0.5
    missing = int(np.round(d).sum() - len(d))
    if missing:  # said where it happened: the autopilot's alarm, in the recording's events (shiphil run's
        # own lines do not repeat its children's)
        from shiphil.inspect import load_events

        skips = [e for e in load_events(out) if "step(s) skipped" in e]
        assert skips and missing <= 0.05 * len(mt), (missing, skips)
    for ent in ("/estimate/x", "/control/command/tau_u", "/timing/lateness_ms"):
        assert len(rec[ent][0]) == len(mt), ent
    # the processes stopped at about the same moment: their last samples are close
    assert abs(rec["/truth/x"][0][-1] - rec["/estimate/x"][0][-1]) < 1.0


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


def test_a_child_killed_hard_still_leaves_its_recording(stopped):
    """SIGKILL of the emulator mid-run: the run fails naming it (no traceback) and stops
    the autopilot, nobody is left in its process group; the emulator's recorder process
    sees the pipe close and writes what it had and its footer; the merged file verifies."""
    r = stopped["sigkill"]()
    err, out = r["err"], r["rrd"]
    assert r["found"], "emulator process not found"
    assert r["rc"] == 1 and "plant-emulator failed" in err and "Traceback" not in err, err
    assert r["group_gone"], "children left in the run's process group"
    verify(out)
    rec = read_scalars(out)
    t, _ = rec["/truth/x"]
    # the truth up to the last flush before the kill (0.5 s batches): past the 3 s of the
    # first progress line
    assert t[-1] > 2.5
    np.testing.assert_allclose(np.diff(t), 0.02, atol=1e-6)


def test_a_second_signal_during_cleanup_does_not_crash_either_process(stopped):
    """SIGINT, then SIGTERM 20 ms later while the process cleans up (its neutral command,
    its recording's footer): a clean stop, exit 0, the recording whole. It used to be a
    traceback out of the cleanup and exit 1 in both processes."""
    r = stopped["second"]()
    for name, rc in r["rc"].items():
        assert rc == 0 and "Traceback" not in r["err"][name], (name, r["err"][name])
        # stopped in the run (its own line), not before it started
        assert "stopped by signal" in r["err"][name] and "before the run started" not in r["err"][name]
    for part in r["parts"]:
        verify(part)


def test_a_run_streamed_to_a_viewer_reaches_it_whole(tmp_path):
    """``--viewer URL``: both processes' recorders stream to a running Rerun server instead of
    files, as one recording. The server here is Rerun's own CLI as a headless receiver
    (``rerun --save``, bound to 127.0.0.1, as a viewer's would be), and what it saved is read
    back: every step of the emulator's truth and of the autopilot's estimate and command,
    equal to the run's own histories, under the one recording id, with the run's blueprint."""
    import socket
    import warnings

    import rerun.chunk as rc

    from shipbase.config import load_scenario
    from shiphil.bridge import run_bridge

    with socket.socket() as s_:
        s_.bind(("127.0.0.1", 0))
        port = s_.getsockname()[1]
    got = tmp_path / "got.rrd"
    # its own process group: the CLI's Python wrapper and the rerun binary it runs take the
    # Ctrl-C together, as from a terminal (SIGINT at its default even under a script's job)
    err_path = tmp_path / "server.err"
    with open(err_path, "wb") as err_file:
        server = terminal_popen([sys.executable, "-m", "rerun_cli", "--bind", "127.0.0.1", "--port", str(port),
                                 "--save", str(got)], env=ENV, stdout=subprocess.DEVNULL, stderr=err_file,
                                start_new_session=True)
    try:
        end = time.monotonic() + 60.0
        while True:  # listening before the run connects
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
                break
            except OSError:
                assert server.poll() is None and time.monotonic() < end, err_path.read_text()
                time.sleep(0.05)
        p = scenario_path("paper_line")
        s = load_scenario(p, duration_s=3.0)
        run = run_bridge(p, s, "lockstep", "nftsmc", sensors="none", duration_s=3.0,
                         viewer=f"rerun+http://127.0.0.1:{port}/proxy")
    finally:
        try:
            os.killpg(server.pid, signal.SIGINT)  # it writes what it has and ends
            server.wait(timeout=60)
            gone = _group_gone(server.pid, within_s=30.0)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            gone = False
        if not gone:
            try:
                os.killpg(server.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            server.wait(timeout=10)
    assert gone, f"the rerun server did not stop on Ctrl-C: {err_path.read_text()}"
    assert run["rrd"] is None
    with warnings.catch_warnings():  # a receiver stopped by Ctrl-C writes no footer: read as a stream
        warnings.filterwarnings("ignore", "RRD file has no footer")
        reader = rc.RrdReader(str(got))
        stores = reader.recordings()
        assert len(stores) == 1 and stores[0].application_id == "shiphil", stores
        assert reader.blueprints()
        rec = read_scalars(got)
    e, a = run["emulator"], run["autopilot"]
    n = int(round(3.0 * s.control_rate_hz))  # every step of the 3 s
    t, x = rec["/truth/x"]
    assert len(t) == len(e["stamp_us"]) == n
    np.testing.assert_array_equal(np.round(t * 1e6), e["stamp_us"])
    np.testing.assert_array_equal(x, e["x"])
    for ent, col in (("/estimate/y", "y"), ("/control/command/tau_u", "tau_u_cmd")):
        t, v = rec[ent]
        assert len(t) == len(a["t"]) == n, ent
        np.testing.assert_array_equal(np.round(t * 1e6), a["stamp_us"])
        np.testing.assert_array_equal(v, a[col])


@pytest.mark.parametrize("movable", [True, False])
def test_a_recording_that_cannot_be_written_keeps_its_parts_and_says_so(tmp_path, monkeypatch, movable):
    """The run's --rrd cannot be written (here a directory of that name): the merge fails, and
    the run fails with one line naming the CLI's reason and where the processes' recordings
    are; they are kept beside it, each a whole recording with every step. They used to be
    deleted with nothing said: ``python -m rerun_cli`` exits 0 whatever its binary returned.
    A part that cannot be moved there either (a full disk) stays where it was, named, and
    that directory is not removed."""
    import errno
    import shutil

    from shipbase.config import load_scenario
    from shiphil import bridge
    from shiphil.bridge import BridgeError, run_bridge

    if not movable:
        def no_space(src, dst):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(bridge.shutil, "move", no_space)
    out = tmp_path / "run.rrd"
    out.mkdir()
    p = scenario_path("paper_line")
    s = load_scenario(p, duration_s=1.0)
    with pytest.raises(BridgeError) as ei:
        run_bridge(p, s, "lockstep", "nftsmc", sensors="none", duration_s=1.0, rrd=out)
    msg = str(ei.value)
    assert "\n" not in msg and "rerun rrd merge failed" in msg and "Is a directory" in msg, msg
    if movable:
        kept = [tmp_path / "run.autopilot.rrd", tmp_path / "run.emulator.rrd"]
        assert f"kept as {kept[0]}, {kept[1]}" in msg, msg
    else:
        found = re.findall(r"(\S+/(?:autopilot|emulator)\.rrd) \(not moved there: No space left on device\)", msg)
        kept = [Path(f) for f in found]
        assert [k.name for k in kept] == ["autopilot.rrd", "emulator.rrd"], msg
        assert not (tmp_path / "run.autopilot.rrd").exists()
    for part in kept:
        verify(part)
    n = int(round(1.0 * s.control_rate_hz))  # every step of the 1 s
    assert len(read_scalars(kept[1])["/truth/x"][0]) == n
    assert len(read_scalars(kept[0])["/estimate/y"][0]) == n
    if not movable:
        shutil.rmtree(kept[0].parent)
