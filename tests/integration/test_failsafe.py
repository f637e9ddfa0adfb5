"""Failsafe and robustness of the two processes against an impaired link.

Both processes run in realtime on 127.0.0.1 with the impairment proxy of
``tests/impair.py`` between them (vessel -> autopilot traffic impaired). The
cases run concurrently from one module-scoped fixture, four runs: the NaN frames
and the stream drop are independent in time and share one run (the NaNs at 1.5,
2.0, 2.5 s, control checked from 2.6 s to just before the drop's failsafe, the
drop from 4.2 to 5.7 s, control checked after its recovery); the SIGSTOP (1 s
after the vessel's commands engaged, for 2 s), the reordering and the baseline
have a run each.

Scenario: ``paper_line`` (7.5 s), except the "control unaffected" cases
(reordering, the baseline: 9 s) which use paper_line with the ship starting on
the line at the line's speed, so that "final error within 1 m" is meaningful in
a short run (from the paper's start at (40, 20) m the error is still ~10 m).

The supervisor's rules alone (position jump and re-acquisition, time going
backwards, duplicated stamps, hold until the stale limit) are unit tests on a
simulated clock in tests/unit/test_supervisor.py; the assembler's (out-of-range
latitude, NaN fields, duplicates, a vessel restart, reordering) in
tests/unit/test_mavlink_codec.py. What stays here needs the real processes: a
stream drop, the emulator's watchdog when the autopilot stops, a NaN frame and
reordering on the wire, and the baseline.

Windows are on the proxy's clock (from the first vessel datagram ~ the
emulator's mission time; the autopilot's mission time starts within a few ms of
it, see ``Run.start``).
"""

from __future__ import annotations

import math
import os
import re
import signal
import threading

import numpy as np
import pytest

import impair
from impair import ImpairProxy, Run, free_udp_port
from shiphil.bridge import merged

from conftest import scenario_path

# one xdist worker runs this module: its tests share a module-scoped fixture
pytestmark = pytest.mark.xdist_group("failsafe")

DURATION_S = 7.5  # the drop (and NaN) run and the SIGSTOP run: 2 s after the fault ends
LONG_S = 9.0  # the baseline and the reordering: the final error within 1 m; > 200 pairs reordered
TS = 0.02  # control period of paper_line (50 Hz)
STALE_S = 0.5  # HilConfig.stale_s
SLACK_S = 0.05  # scheduling slack on a loaded 2-CPU machine (all runs are concurrent)
# 1.5 s, between the emulator's 1 Hz heartbeats (at whole seconds of its clock) so that it takes
# one: from 4.0 to 5.5 it took two, the gap from the 3 s one to the 6 s one was the 3.0 s limit
# of hil.heartbeat_timeout_s to the millisecond, and under the suite's load "no vessel HEARTBEAT
# for 3.0 s" failed safe at t = 6.00 s, after the recovery (3 of 18 loaded runs here)
DROP = (4.2, 5.7)
STOP_AFTER_S, STOP_FOR = 1.0, 2.0  # SIGSTOP of the autopilot, s after the vessel's commands engaged
NAN_AT = (1.5, 2.0, 2.5)  # one NaN LOCAL_POSITION_NED at each (vessel stamps), before the drop
LAG_S = 0.7  # the autopilot's mission time behind the proxy's clock, at most (0.54 s seen under load)

# concurrent runs per batch: all four at once (eight processes at 50 Hz, a few per cent of a core each)
BATCHES = (("drop", "sigstop", "baseline", "reorder"),)



def _on_line_scenario(tmp_path_factory) -> str:
    """paper_line with the ship on the line at t = 0, at the line's velocity."""
    src = scenario_path("paper_line").read_text()
    vessel = (scenario_path("paper_line").parent / "../vessels/do_monohull.toml").resolve()
    src = src.replace('vessel = "../vessels/do_monohull.toml"', f'vessel = "{vessel}"')
    init = (
        "[initial_state]\nx_m = 0.0\ny_m = 0.0\n"
        f"psi_rad = {math.atan2(1.0, 10.0)!r}\nu_m_s = {math.hypot(10.0, 1.0)!r}\n"
        "v_m_s = 0.0\nr_rad_s = 0.0\n\n"
    )
    src, n = re.subn(r"\[initial_state\].*?\n\n", init, src, flags=re.S)
    assert n == 1
    path = tmp_path_factory.mktemp("scenario") / "paper_line_on_line.toml"
    path.write_text(src)
    return str(path)


def _proxy(**impairments) -> ImpairProxy:
    p = ImpairProxy(free_udp_port())
    for k, v in impairments.items():
        setattr(p, k, v)
    return p


def _sigstop_once_engaged(run):
    """SIGSTOP of the autopilot STOP_AFTER_S after the vessel says its commands are engaged
    (on a loaded machine the pair's start-up takes seconds: a stop timed from the start
    can come before the first command), SIGCONT STOP_FOR later."""
    import time

    err = run.tmp / "emulator.err"
    end = time.monotonic() + 30.0
    while "commands engaged" not in (err.read_text() if err.exists() else ""):
        if time.monotonic() > end or run.emu.poll() is not None:
            return
        time.sleep(0.02)
    time.sleep(STOP_AFTER_S)
    os.kill(run.ap.pid, signal.SIGSTOP)
    time.sleep(STOP_FOR)
    os.kill(run.ap.pid, signal.SIGCONT)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    line = str(scenario_path("paper_line"))
    on_line = _on_line_scenario(tmp_path_factory)
    cases = {
        "baseline": (on_line, _proxy(), (), LONG_S),
        # the NaN frames, then the drop: one run ("nan" below is the same run)
        "drop": (line, _proxy(drop=[DROP], mutate=impair.nan_local_x_once_at(NAN_AT)), (), DURATION_S),
        "sigstop": (line, _proxy(), ((0.0, _sigstop_once_engaged),), DURATION_S),
        "reorder": (on_line, _proxy(reorder=True), (), LONG_S),
    }
    started: dict[str, Run] = {}
    out = {}
    try:
        for batch in BATCHES:
            for name in batch:
                sc, proxy, actions, duration = cases[name]
                started[name] = Run(sc, duration, proxy, actions).start()
            for name in batch:
                out[name] = started[name].finish()
                out[name]["duration_s"] = cases[name][3]
        out["nan"] = out["drop"]
    finally:
        for run in started.values():
            run.kill()  # idempotent; also stops the proxy
        for _, proxy, _, _ in cases.values():
            proxy.stop()
    yield out
    assert not any(t.name == "impair-proxy" and t.is_alive() for t in threading.enumerate())


# ---------------------------------------------------------------- helpers
def _ok(r) -> None:
    assert r["rc"] == (0, 0), r["stderr"]
    assert r["proxy_error"] is None
    a = r["autopilot"]
    # a row per step, but for the steps a held-up loop missed and did not replay (counted): on
    # this 2-core host in a loaded suite, up to 19 in 9 s; the SIGSTOP run's own 2 s
    assert len(a["t"]) + int(a["steps_skipped"]) == round(r["duration_s"] / TS)
    assert np.all(np.diff(a["t"]) > 0)
    # no NaN ever commanded: every row's normalised command is finite
    assert np.isfinite(a["thrust_n"]).all() and np.isfinite(a["steer_n"]).all()
    assert (np.abs(a["thrust_n"]) <= 1).all() and (np.abs(a["steer_n"]) <= 1).all()


def _count(r, key) -> int:
    return int(r["autopilot"][key])


def _after_ok(a, t_from: float, t_to: float = np.inf) -> None:
    """Control from ``t_from`` on (to ``t_to``): no failsafe at all (a late or missing
    sample is held until stale_s; it does not fail safe)."""
    sel = (a["t"] >= t_from) & (a["t"] < t_to)
    fs = a["failsafe"][sel] > 0.5
    assert sel.sum() > 50
    assert not fs.any(), f"failsafe at t = {a['t'][sel][fs][:5]} after t = {t_from}"
    ok = ~(a["failsafe"] > 0.5) & sel
    assert np.isfinite(a["tau_u_cmd"][ok]).all() and np.isfinite(a["tau_r_cmd"][ok]).all()
    assert (np.abs(a["tau_u_cmd"][ok]) > 0).any()  # the controller acts


def _final_error(r) -> float:
    m = merged(r)
    return float(np.hypot(m["true_x"] - m["ap_x_d"], m["true_y"] - m["ap_y_d"])[-1])


def _drop_failsafe(a):
    """(t of the first failsafe row in the drop, t of the step that first used the last sample)."""
    t, fs, st = a["t"], a["failsafe"] > 0.5, a["stamp_us"]
    i = int(np.flatnonzero(fs & (t >= DROP[0] - 0.5))[0])
    j = int(np.flatnonzero(st == st[i])[0])
    return t[i], t[j]


# ---------------------------------------------------------------- tests
def test_baseline_tracks_within_1m(runs):
    r = runs["baseline"]
    _ok(r)
    assert _final_error(r) < 1.0
    assert int(r["emulator"]["watchdog_events"]) == 0


def test_stream_drop_goes_neutral_by_stale_limit_and_recovers(runs):
    r = runs["drop"]
    _ok(r)
    a = r["autopilot"]
    assert r["proxy"]["dropped"] >= 70  # 1.5 s at 50 Hz
    assert _count(r, "failsafe_events") >= 1 and _count(r, "recoveries") >= 1
    t_fs, t_last = _drop_failsafe(a)
    # neutral within one control period after the staleness limit
    assert t_fs - t_last <= STALE_S + TS + SLACK_S
    # neutral command while failsafe: zero thrust/steer sent
    sel = a["failsafe"] > 0.5
    assert (a["thrust_n"][sel] == 0).all() and (a["steer_n"][sel] == 0).all()
    # recovery after the drop; the controller resumes
    t_rec = a["t"][(a["failsafe"] < 0.5) & (a["t"] > t_fs)][0]
    assert DROP[1] - DROP[0] - 0.6 < t_rec - t_fs < DROP[1] - DROP[0] + 0.2
    _after_ok(a, t_rec)
    assert int(r["emulator"]["watchdog_events"]) == 0  # neutral commands kept coming


def test_stream_drop_holds_control_until_stale_limit(runs):
    """No failsafe before stale_s without a sample: the first one is > 0.5 s - Ts after the last sample."""
    t_fs, t_last = _drop_failsafe(runs["drop"]["autopilot"])
    assert t_fs - t_last >= STALE_S - TS - SLACK_S


def test_autopilot_stopped_emulator_watchdog(runs):
    r = runs["sigstop"]
    _ok(r)
    # the autopilot's own view of the stop: its steps in it skipped (not replayed back to back)
    assert int(r["autopilot"]["steps_skipped"]) >= (STOP_FOR - 0.1) / TS
    err = r["stderr"]["autopilot"]
    # the stop said once, with its steps (a loaded host may hold the loop up for a step or two
    # besides: 24 ms once, its own alarm)
    stops = [int(n) for n in re.findall(r"control loop held up \d+ ms at t = [0-9.]+ s: (\d+) step\(s\) skipped", err)]
    assert len([n for n in stops if n >= (STOP_FOR - 0.1) / TS]) == 1, err
    # and its filter predicted the vessel over the stop (the command held to the vessel's 1 s
    # watchdog, then neutral): the samples after it fitted. Predicted with the command held
    # throughout, the first was rejected as a yaw rate jump of 0.62 deg/s (each of 3 runs), and
    # once as a velocity jump of 0.99 m/s; a loaded host's occasional sample outside the gate is
    # a few hundredths of a m/s
    jumps = [float(m.group(1)) for m in re.finditer(
        r"(?:velocity|position|yaw_rate) innovation outlier \(jump of ([0-9.e+-]+) (?:m/s|m,|deg/s)", err)]
    assert not [j for j in jumps if j > 0.3], err
    e = r["emulator"]
    assert int(e["watchdog_events"]) >= 1
    wd = e["watchdog"] > 0.5
    first_cmd = int(np.flatnonzero(~wd)[0])  # the watchdog is on until the first command
    w = wd.copy()
    w[:first_cmd] = False
    edges = np.diff(np.concatenate(([0], w.astype(int), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    k = int(np.argmax(ends - starts))
    stretch_s = (ends[k] - starts[k]) * TS
    assert abs(stretch_s - (STOP_FOR - 1.0)) < 0.3, stretch_s
    s = slice(starts[k], ends[k])
    assert (e["cmd_thrust"][s] == 0).all() and (e["cmd_steer"][s] == 0).all()
    assert (e["tau_u"][s] == 0).all() and (e["tau_r"][s] == 0).all()
    # commands resume afterwards: no watchdog to the end, non-zero commands applied
    assert not wd[ends[k]:].any()
    assert (np.abs(e["cmd_thrust"][ends[k]:]) > 0).any()
    # 80 % of the steps from the first command to the end, but for the stop, had a command
    t_first = e["stamp_us"][first_cmd] / 1e6
    assert int(e["commands_ok"]) > 0.8 * (DURATION_S - t_first - STOP_FOR) / TS


def test_nan_field_rejected(runs):
    r = runs["nan"]
    _ok(r)
    assert _count(r, "asm_rejected") >= len(NAN_AT)
    # up to the drop of the same run (its failsafe at DROP[0] + STALE_S on the proxy's clock, the
    # autopilot's clock up to LAG_S behind it): 60 steps
    _after_ok(r["autopilot"], NAN_AT[-1] + 0.1, DROP[0] + STALE_S - LAG_S - TS)


def test_single_nan_frame_needs_no_failsafe(runs):
    """A single rejected sample among good ones is well inside stale_s: no failsafe should follow."""
    a = runs["nan"]["autopilot"]
    near = np.zeros(len(a["t"]), bool)
    for t in NAN_AT:
        near |= (a["t"] > t - 0.2) & (a["t"] < t + 0.2)
    assert not (a["failsafe"][near] > 0.5).any()


def test_reordered_frames_no_crash(runs):
    r = runs["reorder"]
    _ok(r)
    assert r["proxy"]["reordered"] > 200
    assert _count(r, "asm_stale") > 200  # the late one of each swapped pair


def test_reordered_frames_control_unaffected(runs):
    a = runs["reorder"]["autopilot"]
    assert _count(runs["reorder"], "failsafe_events") <= 2
    assert (a["failsafe"][a["t"] > 0.2] < 0.5).mean() > 0.98
    assert _final_error(runs["reorder"]) < 1.0
