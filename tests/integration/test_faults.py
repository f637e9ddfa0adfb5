"""Faults and stopping, live (issue 13): a process killed with SIGKILL, and signals at any
moment (interpreter start-up, the run, the cleanup, the interpreter's own finish).

- kill -9 of the emulator (realtime): the autopilot goes neutral within ``stale_s`` of the
  last state's arrival (its history), and keeps running its mission in failsafe, as
  designed; it ends with exit 0 at its duration.
- kill -9 of the autopilot (realtime): the vessel's watchdog applies the neutral within
  ``watchdog_s`` (1 s) of the last command (its history); the emulator keeps running.
- ``shiphil run`` with a child killed -9: one line naming it as killed by SIGKILL, the
  other child stopped cleanly, exit 1, the recording merged and readable.
- a group Ctrl-C (SIGINT to the bridge and both children at once), then the bridge's
  SIGTERM to the children, then more signals, at several moments: every child stops
  cleanly, the recording verifies.
- a signal during a child's interpreter start-up, or while its interpreter finishes,
  is harmless (they were exit -15 and a KeyboardInterrupt traceback).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from shipbase.config import load_scenario
from shiphil import stopping
from tests.conftest import scenario_copy, scenario_path
from tests.impair import await_port_file
from tests.integration.test_recording import read_scalars, verify

ENV = dict(os.environ)
PY = sys.executable
SCENARIO = "paper_line"


def _wait_for(path, what: str, timeout_s: float = 30.0, proc=None) -> None:
    """Until the file ``path`` exists (a history the survivor wrote, a recording part)."""
    end = time.monotonic() + timeout_s
    while not os.path.exists(path):
        if proc is not None and proc.poll() is not None:
            return
        if time.monotonic() > end:
            raise AssertionError(f"no {what} within {timeout_s} s")
        time.sleep(0.05)


def _start_pair(tmp_path, duration_s: float):
    """The two apps over loopback, realtime, with histories and recordings (like the bridge)."""
    common = ["--config", str(scenario_path(SCENARIO)), "--mode", "realtime", "--duration", repr(duration_s)]
    ap = stopping.spawn([PY, "-m", "shiphil.autopilot_app", *common, "--connect", "udpin:127.0.0.1:0",
                         "--port-file", str(tmp_path / "ap.port"),
                         "--history", str(tmp_path / "ap.npz"), "--progress-file", str(tmp_path / "progress")],
                        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=ENV)
    # the vessel once the autopilot listens: the emulator's mission clock runs from its own start,
    # and on a loaded machine the autopilot's start-up can take seconds of it
    port = await_port_file(tmp_path / "ap.port", ap)
    emu = stopping.spawn([PY, "-m", "shiphil.emulator_app", *common, "--connect", f"udpout:127.0.0.1:{port}",
                          "--history", str(tmp_path / "emu.npz")],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=ENV)
    return ap, emu


def _wait_mission_time(tmp_path, t_s: float, procs, timeout_s: float = 40.0) -> None:
    from shiphil.recording import read_progress

    end = time.monotonic() + timeout_s
    while True:
        sim = read_progress(tmp_path / "progress")
        if sim is not None and sim >= t_s:
            return
        for p in procs:
            assert p.poll() is None, p.communicate()[1]
        assert time.monotonic() < end, "the run did not get going"
        time.sleep(0.05)


def _stop_all(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


KILL_AT_S = 1.0  # mission time of the kill: the pair has been controlling for 50 steps
REALTIME_S = 3.5  # and 2.5 s after it: the survivor's neutral (stale_s 0.5 s, watchdog 1 s), then its end
LOCKSTEP_TIMEOUT_S = 1.0  # the default 5 s, shortened (the rule is the same; the suite waits less)


def _realtime_kill(tmp_path, victim: str) -> tuple:
    """A realtime pair; ``victim`` killed -9 at KILL_AT_S; the survivor's exit code and stderr."""
    ap, emu = _start_pair(tmp_path, REALTIME_S)
    killed, survivor = (emu, ap) if victim == "emulator" else (ap, emu)
    try:
        _wait_mission_time(tmp_path, KILL_AT_S, (ap, emu))
        os.kill(killed.pid, signal.SIGKILL)
        _, err = survivor.communicate(timeout=60)
    finally:
        _stop_all((ap, emu))
    return survivor.returncode, err


def _lockstep_kill(tmp_path, victim: str) -> tuple:
    """A lockstep pair (hil.lockstep_timeout_s = LOCKSTEP_TIMEOUT_S); ``victim`` killed -9 at
    mission time 1 s; the survivor's exit code, stderr, and how long it took to exit."""
    cfg = scenario_copy(tmp_path, SCENARIO, f"[hil]\nlockstep_timeout_s = {LOCKSTEP_TIMEOUT_S!r}\n")
    assert load_scenario(cfg).hil.lockstep_timeout_s == LOCKSTEP_TIMEOUT_S
    common = ["--config", str(cfg), "--mode", "lockstep", "--duration", "150"]
    ap = stopping.spawn([PY, "-m", "shiphil.autopilot_app", *common, "--connect", "udpin:127.0.0.1:0",
                         "--port-file", str(tmp_path / "ap.port"), "--progress-file", str(tmp_path / "progress")],
                        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=ENV)
    port = await_port_file(tmp_path / "ap.port", ap)
    emu = stopping.spawn([PY, "-m", "shiphil.emulator_app", *common, "--connect", f"udpout:127.0.0.1:{port}"],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=ENV)
    killed, survivor = (emu, ap) if victim == "emulator" else (ap, emu)
    try:
        _wait_mission_time(tmp_path, 1.0, (ap, emu))
        os.kill(killed.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        _, err = survivor.communicate(timeout=60)
        waited = time.monotonic() - t_kill
    finally:
        _stop_all((ap, emu))
    return survivor.returncode, err, waited


@pytest.fixture(scope="module")
def kills(tmp_path_factory):
    """The four kill -9 runs (realtime and lockstep, each side), independent pairs, run
    concurrently (their waits overlap: the wall of one, not four)."""
    from concurrent.futures import ThreadPoolExecutor

    cases = {("realtime", v): _realtime_kill for v in ("emulator", "autopilot")}
    cases.update({("lockstep", v): _lockstep_kill for v in ("emulator", "autopilot")})
    dirs = {k: tmp_path_factory.mktemp(f"{k[0]}-{k[1]}-killed") for k in cases}
    with ThreadPoolExecutor(len(cases)) as pool:
        futs = {k: pool.submit(fn, dirs[k], k[1]) for k, fn in cases.items()}
        return {k: (dirs[k], f.result()) for k, f in futs.items()}


def test_emulator_killed_autopilot_goes_neutral_within_stale_s_and_runs_on(kills):
    sc = load_scenario(scenario_path(SCENARIO))
    stale_s, Ts = sc.hil.stale_s, sc.control_period_s
    duration = REALTIME_S
    tmp_path, (rc, err) = kills[("realtime", "emulator")]
    # the autopilot keeps to its mission without a vessel (neutral, alarmed), then exits 0
    assert rc == 0 and "Traceback" not in err, err
    assert "failsafe at t = " in err and "neutral command" in err, err
    # the vessel's silence alarmed when it starts and every 5 s while it lasts, not 10 times a second
    assert err.count("no vessel HEARTBEAT for") <= 2, err
    h = np.load(tmp_path / "ap.npz")
    # the age of the state each step used, on the loop's wall clock when the step ran (the
    # mission time is not that clock: the phase lock moves the deadlines)
    late, age, fs = h["lateness_ms"] / 1e3, h["age_position_ms"] / 1e3, h["failsafe"] > 0.5
    stamp, tx = h["stamp_us"], (h["thrust_n"], h["steer_n"])
    # a row per step of the mission, but for steps a held-up loop skipped (a loaded host; counted)
    assert len(stamp) + int(h["steps_skipped"]) == round(duration / Ts)
    assert int(h["steps_skipped"]) <= 0.1 * round(duration / Ts)
    after = np.flatnonzero(stamp == stamp[-1])  # the steps on the last state before the kill
    assert h["t"][-1] - h["t"][after[0]] > 1.0  # ... and the run went on for seconds without one
    k = int(after[np.argmax(fs[after])])  # the first neutral step on it
    assert fs[after[-1]] and np.all(fs[k:])  # failsafe from then on, to the end of the mission
    assert k > after[0] and not fs[k - 1] and age[k - 1] <= stale_s  # the step before still controlled
    # the neutral at most stale_s + one period (and that step's own lateness) after the last state
    assert stale_s < age[k] <= stale_s + Ts + 1e-3 + max(late[k], 0.0), (age[k], late[k])
    assert np.all(tx[0][k:] == 0.0) and np.all(tx[1][k:] == 0.0)  # neutral, never NaN
    assert np.all(np.isfinite(tx[0])) and np.all(np.isfinite(tx[1]))


def test_autopilot_killed_vessel_watchdog_applies_neutral_within_1_s_and_runs_on(kills):
    sc = load_scenario(scenario_path(SCENARIO))
    wd = sc.hil.watchdog_s
    dt = 1.0 / sc.hil.ins_rate_hz
    tmp_path, (rc, err) = kills[("realtime", "autopilot")]
    assert rc == 0 and "Traceback" not in err, err  # runs its duration, then exits 0
    h = np.load(tmp_path / "emu.npz")
    assert int(h["watchdog_events"]) == 1
    t = h["stamp_us"] / 1e6
    wdog = h["watchdog"] > 0.5
    cmd = np.stack([h["cmd_thrust"], h["cmd_steer"]], axis=1)
    assert np.all(np.isfinite(cmd))
    engaged = np.flatnonzero(~wdog)
    assert len(engaged) > 20  # the autopilot drove the vessel before the kill
    k = int(np.flatnonzero(wdog & (np.arange(len(t)) > engaged[0]))[0])  # the watchdog's first tick
    assert np.all(wdog[k:]) and np.all(cmd[k:] == 0.0)  # neutral to the end: thrust zero, rudder amidships
    assert t[-1] - t[k] > 0.3  # ... and the emulator ran on with it
    # the last command that arrived took effect at the first tick after it: the last change of
    # the applied command before the watchdog; it arrived at most one tick before that
    changed = np.flatnonzero(np.any(np.diff(cmd[:k], axis=0) != 0.0, axis=1)) + 1
    last_cmd_tick = t[changed[-1]]
    assert wd < t[k] - (last_cmd_tick - dt) and t[k] - last_cmd_tick <= wd + dt + 1e-9, (t[k], last_cmd_tick)


@pytest.mark.parametrize("killed", ["emulator", "autopilot"])
def test_lockstep_peer_killed_survivor_exits_with_one_line_after_the_lockstep_timeout(kills, killed):
    """Lockstep: each side waits for the other's next message; a killed peer leaves the
    survivor waiting hil.lockstep_timeout_s, then exiting 1 with one line."""
    limit = LOCKSTEP_TIMEOUT_S
    _, (rc, err, waited) = kills[("lockstep", killed)]
    assert rc == 1 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    if killed == "emulator":
        assert last.startswith(f"autopilot: lockstep: vessel silent for {limit:g} s after "), err
    else:
        assert last.startswith("plant-emulator: lockstep: no ") and last.endswith(f"within {limit:g} s"), err
    assert limit <= waited < limit + 10.0  # the timeout, then the cleanup (a loaded machine)


def _bridge(out, duration_s: float = 30.0, mode: str = "realtime", tmpdir=None):
    """``shiphil run`` in a session of its own; with ``tmpdir``, its TMPDIR (where its run's
    temporary directory goes: the test sees what is left there)."""
    env = ENV if tmpdir is None else {**ENV, "TMPDIR": str(tmpdir)}
    return subprocess.Popen(
        [PY, "-m", "shiphil.cli", "run", str(scenario_path(SCENARIO)), "--mode", mode, "--duration",
         repr(duration_s), "--rrd", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True,
    )


def _wait_progress(proc, seen: list) -> None:
    for line in proc.stderr:  # the run is going once its first progress line is out
        seen.append(line)
        if " s sim (" in line:
            return
    raise AssertionError("".join(seen))


def _children(proc) -> dict:
    """The bridge's two apps (pids) in its process group, from /proc (as ``pgrep -g PGID -f``
    does, without a pgrep process per look: the start-up case looks every 10 ms)."""
    found: dict[str, list[int]] = {"autopilot_app": [], "emulator_app": []}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as f:
                stat = f.read()
            pgid = int(stat[stat.rindex(b")") + 2:].split()[2])  # after "pid (comm)": state, ppid, pgrp
            if pgid != proc.pid:
                continue
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ")
        except (OSError, ValueError):
            continue  # gone meanwhile
        for name in found:
            if f"shiphil.{name}".encode() in cmd:
                found[name].append(int(d))
    # the app itself (its recorder has a larger pid)
    return {name: (min(pids) if pids else None) for name, pids in found.items()}


def test_bridge_reports_a_child_killed_by_sigkill_as_such(tmp_path):
    out = tmp_path / "killed.rrd"
    proc = _bridge(out)
    seen: list = []
    try:
        _wait_progress(proc, seen)
        pid = _children(proc)["autopilot_app"]
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    lines = [ln for ln in err.strip().splitlines() if ln.strip() and " s sim (" not in ln]  # not the progress
    assert proc.returncode == 1 and "Traceback" not in err, err
    assert len(lines) == 1, err  # one line: the killed child as such, and how the other ended
    msg = lines[0]
    assert msg.startswith("shiphil: error: autopilot failed: killed by SIGKILL (exit -9) at t = "), msg
    assert msg.endswith("; plant-emulator stopped cleanly"), msg
    t_kill = float(msg.split("at t = ")[1].split(" s")[0])
    assert 1.0 < t_kill < 60.0
    verify(out)  # both parts merged: the killed one complete up to its recorder's last batch
    rec = read_scalars(out)
    assert rec["/truth/x"][0][-1] > 1.0 and rec["/control/mission_time"][0][-1] > 1.0
    np.testing.assert_allclose(np.diff(rec["/truth/x"][0]), 0.02, atol=1e-6)


# (delay after the first progress line, or None: at once after the start; the later signals)
STOPS = [
    (None, ["INT-group", "TERM-bridge"]),
    (0.0, ["INT-group", "TERM-bridge", "INT-group"]),
    (0.5, ["INT-group", "TERM-bridge", "TERM-group", "INT-group"]),
]


@pytest.mark.parametrize("i", range(len(STOPS)))
def test_group_ctrl_c_then_sigterm_stops_every_child_cleanly(tmp_path, i):
    """A terminal's Ctrl-C (SIGINT to the whole group: bridge, children, recorders), the
    bridge's own SIGTERM to its children right after, and more signals a few ms apart
    during the cleanup: the run stops with "interrupted", no child is reported unclean
    (killed by a signal, a traceback, a non-zero exit), the recording verifies."""
    delay, sigs = STOPS[i]
    out = tmp_path / "stopped.rrd"
    # a TMPDIR as long as a CI's: over 75 bytes the forkserver's socket path (TMPDIR/pymp-*/
    # listener-*) overflows sun_path, and every recorded run was an "AF_UNIX path too long"
    # traceback (shiphil/recording.py _short_socket_dir)
    tmpdir = tmp_path / ("a-long-temporary-directory-" * 3)
    tmpdir.mkdir()
    assert len(str(tmpdir)) > 75
    proc = _bridge(out, tmpdir=tmpdir)
    seen: list = []
    try:
        if delay is None:  # the children still starting (interpreter, imports): once both exist
            end = time.monotonic() + 60
            while None in _children(proc).values() and proc.poll() is None and time.monotonic() < end:
                time.sleep(0.01)
        else:
            _wait_progress(proc, seen)
            time.sleep(delay)
        for s in sigs:
            kind, who = s.split("-")
            sig = signal.SIGINT if kind == "INT" else signal.SIGTERM
            if who == "group":
                os.killpg(proc.pid, sig)
            else:
                proc.send_signal(sig)
            time.sleep(0.01)
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = "".join(seen) + err
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "did not stop cleanly" not in err and "killed by" not in err, err
    assert err.strip().splitlines()[-1] == "shiphil: interrupted", err
    # the run's temporary directory (its histories, port file) is gone with it: every stopped
    # run used to leave one (3.5 MB for a lockstep run stopped at 110 s)
    assert not list(tmpdir.glob("shiphil-*")), list(tmpdir.rglob("*"))
    if delay is not None:  # the run was going: both recordings merged, whole up to the stop
        assert out.exists(), err  # (what the run said of its recording: shiphil/bridge.py _merge_parts)
        verify(out)
        rec = read_scalars(out)
        assert rec["/truth/x"][0][-1] > 1.0 and rec["/control/mission_time"][0][-1] > 1.0
    elif out.exists():
        verify(out)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_a_childs_interpreter_start_is_one_line(tmp_path, sig):
    """Sent 50 ms after the start (the interpreter and its imports): it waits, blocked, until
    the handler is in place, and then stops the child with one line, exit 0 (it was exit -15
    for SIGTERM, a KeyboardInterrupt traceback out of an import for SIGINT)."""
    p = stopping.spawn([PY, "-m", "shiphil.autopilot_app", "--config", str(scenario_path(SCENARIO)), "--mode",
                        "realtime", "--connect", "udpin:127.0.0.1:0"],
                       stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=ENV)
    time.sleep(0.05)
    p.send_signal(sig)
    p.send_signal(signal.SIGTERM)  # and the bridge's SIGTERM after it
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0, (p.returncode, err)
    assert err.strip().splitlines() == ["autopilot: stopped by signal before the run started"], err


FINISHING = textwrap.dedent(
    """
    import sys, time
    from shiphil import stopping

    class Slow:  # torn down with the modules, after CPython has put the signals back to SIG_DFL
        def __del__(self):
            sys.stderr.write("finishing\\n"); sys.stderr.flush()
            # 1.5 s asleep, not busy (a second and a half of CPU): a signal whose disposition
            # is SIG_DFL kills the process whatever it is doing; an ignored one does nothing
            # (and a sleep a handled one interrupts is resumed: PEP 475)
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                time.sleep(max(0.0, end - time.monotonic()))

    slow = Slow()
    sys.exit(stopping.run_main("finisher", lambda argv: 3, []))
    """
)


def test_a_signal_while_the_interpreter_finishes_is_harmless(tmp_path):
    """main has returned 3; SIGTERM and SIGINT while the interpreter tears its modules down
    (after CPython's _PySignal_Fini): the exit stays 3 (it was -15, killed by SIGTERM)."""
    script = tmp_path / "finisher.py"
    script.write_text(FINISHING)
    p = subprocess.Popen([PY, str(script)], stderr=subprocess.PIPE, text=True, env=ENV)
    assert p.stderr.readline().strip() == "finishing"
    p.send_signal(signal.SIGTERM)
    p.send_signal(signal.SIGINT)
    err = p.stderr.read()
    assert p.wait(timeout=30) == 3 and "Traceback" not in err, (p.returncode, err)
