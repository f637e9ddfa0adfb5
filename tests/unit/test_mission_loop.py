"""The realtime loop on the mission clock, and a resumed mission, on a simulated
clock with a scripted vessel (tests/unit/test_supervisor.py's helpers).

Found on 127.0.0.1 (issue 13): with the state delayed 20 +- 10 ms, the former
phase lock (slipping one way only) used stamps 1.44 s behind the step's
mission time after 30 s; a restarted autopilot started the mission over.
"""

from __future__ import annotations

import random

import numpy as np
import pytest

from shipbase.errors import UsageError
from test_supervisor import SC, TS, _autopilot, sample


def _delayed(t_end: float, seed: int, delay: float = 0.02, jitter: float = 0.01, t_from: float = 0.0,
             boot_s: float = 0.0):
    """Samples every period, delayed delay +- jitter in order (a later one never overtakes)."""
    rng = random.Random(seed)
    out, last = [], -1.0
    for k in range(int(round(t_from / TS)), int(round(t_end / TS)) + 1):
        t = k * TS
        a = max(last + 1e-4, t - t_from + delay + rng.uniform(-jitter, jitter))
        last = a
        out.append((a, sample(t, stamp_t=boot_s + t)))
    return out


def _drift(ap):
    """Per step: its mission time minus the mission time of the stamp it used (s)."""
    h = ap.history()
    return h["t"] - (h["stamp_us"] - ap.mission_start_usec) / 1e6


def test_the_issue_s_delay_no_longer_drifts():
    ap, _, _, _ = _autopilot(_delayed(31.0, seed=1))
    ap.run(30.0)
    d = _drift(ap)
    assert len(d) == int(round(30.0 / TS))
    assert abs(d.mean()) <= TS and np.abs(d).max() <= 0.1, (d.mean(), np.abs(d).max())
    assert np.abs(d[-500:]).mean() <= TS  # no slow walk: the last 10 s like the rest
    assert ap.failsafe_events == 0 and ap.overruns == 0


def test_lateness_is_measured_from_the_deadline():
    ap, _, _, _ = _autopilot(_delayed(6.0, seed=2))
    ap.run(5.0)
    late = ap.history()["lateness_ms"]
    assert np.all(late >= -1e-6) and np.percentile(late, 50) <= 1.0 + 1e-6  # at most the 1 ms grace
    assert ap.mclock.lead == pytest.approx(0.5 * TS)


def test_a_resumed_mission_continues_at_the_vessel_s_time():
    """The vessel has been running the mission for 20 s (its stamps from boot 1000 s, mission
    start at 1000 s): the first step is at t = 20 s, the reference where the ship is."""
    ap, _, _, _ = _autopilot(_delayed(26.0, seed=3, t_from=20.0, boot_s=1000.0))
    ap.mission_start_usec = 1_000_000_000
    ap.run(25.0)
    h = ap.history()
    t = h["t"]
    assert ap.resumed and t[0] == pytest.approx(20.0, abs=2 * TS) and t[-1] == pytest.approx(25.0 - TS)
    d = _drift(ap)
    assert np.abs(d).max() <= 0.1 and abs(d.mean()) <= TS
    # the reference at the first step is the ship's own position (the scripted ship is on the line)
    assert abs(h["x_d"][1] - h["x"][1]) < 1.0 and abs(h["y_d"][1] - h["y"][1]) < 1.0


def test_a_resumed_mission_before_its_start_or_after_its_end_is_refused():
    ap, _, _, _ = _autopilot(_delayed(3.0, seed=4, boot_s=5.0))
    ap.mission_start_usec = 9_000_000  # the vessel's clock (5 s) is before it: it rebooted
    with pytest.raises(UsageError, match=r"vessel's clock \(5.0.. s\) is before the mission's start \(9.000 s\)"):
        ap.run(10.0)
    ap, _, _, _ = _autopilot(_delayed(3.0, seed=4, boot_s=50.0))
    ap.mission_start_usec = 1_000_000
    with pytest.raises(UsageError, match="is over at vessel time 50.0"):
        ap.run(10.0)


def test_a_state_stamped_far_ahead_is_refused_and_alarmed():
    arr = _delayed(6.0, seed=5, jitter=0.002)
    a, s = arr[150]  # at 3 s: one sample stamped 5 s ahead (a spoofed or corrupt stamp)
    arr.insert(151, (a + 0.005, sample(s.time_usec / 1e6 + 0.01, stamp_t=s.time_usec / 1e6 + 5.0)))
    ap, _, _, _ = _autopilot(arr)
    ap.run(5.0)
    stamps = ap.history()["stamp_us"]
    assert max(stamps) < 5_100_000 and ap.mclock.refused_ahead == 1
    assert any("ahead of the vessel's clock refused" in x for x in ap.alarms), ap.alarms
    assert ap.failsafe_events == 0


def test_a_vessel_restart_mid_run_re_anchors_and_the_mission_start_follows():
    """The vessel's clock goes back to 0.5 s at mission time 3 s (a reboot): the loop
    alarms, mission time continues (no step back toward the start) and the recorded
    mission start (the mission file's) moves with the anchor."""
    arr = _delayed(3.0, seed=6, jitter=0.002)
    arr += [(a + 3.02, sample(s.time_usec / 1e6 + 3.02, stamp_t=0.5 + s.time_usec / 1e6))
            for a, s in _delayed(3.0, seed=7, jitter=0.002)]
    ap, _, _, _ = _autopilot(arr)
    starts = []
    ap.on_mission_start = lambda start, resumed: starts.append((start, resumed))
    ap.run(5.5)
    t = ap.history()["t"]
    assert np.all(np.diff(t) > 0) and len(t) == int(round(5.5 / TS))
    assert any("went back" in a and "re-anchored" in a for a in ap.alarms), ap.alarms
    assert len(starts) == 2 and starts[1][1] and starts[1][0] == ap.mission_start_usec
    d = _drift(ap)
    assert np.abs(d[t > 3.2]).max() <= 0.1


class _Stall:
    """The autopilot process held up for ``hold_s`` of the clock once (a loaded machine, a
    SIGSTOP): inside the ``n``-th command it sends, or inside a wait for the vessel."""

    def __init__(self, clock, hold_s: float, n: int):
        self.clock, self.hold_s, self.n, self.calls = clock, hold_s, n, 0

    def wrap(self, fn):
        def held(*a, **kw):
            self.calls += 1
            if self.calls == self.n:
                self.clock.advance_to(self.clock.now() + self.hold_s)
            return fn(*a, **kw)
        return held


@pytest.mark.parametrize("where", ["send", "wait"])
def test_a_loop_held_up_skips_the_missed_steps_and_the_filter_coasts_over_them(where):
    """Held up 0.3 s at 2 s (15 periods): the steps missed are not replayed (they were, back
    to back, each on the newest sample or on the one before the hold-up: stamps up to 0.3 s
    off their steps, and the navigation filter rejected a good sample as a jump), the filter
    predicts over them, and the loop goes on at the step due with the sample of its instant."""
    arr = _delayed(6.0, seed=8, delay=0.003, jitter=0.001)
    base, _, _, _ = _autopilot(arr)
    base.run(5.0)
    ap, src, port, clock = _autopilot(arr)
    stall = _Stall(clock, 0.3, 100)
    if where == "send":
        port.send = stall.wrap(port.send)
    else:
        src.poll = stall.wrap(src.poll)
    ap.run(5.0)
    h, hb = ap.history(), base.history()
    t = h["t"]
    # the slots missed are counted, not run: every row is a step of its own time, once
    assert ap.overruns == 1 and 13 <= ap.steps_skipped <= 16, (ap.overruns, ap.steps_skipped)
    assert ap.counters()["steps_skipped"] == ap.steps_skipped
    # the hold-up's length kept (from the first step missed), since the step after it is on time
    assert 250.0 <= ap.counters()["held_up_max_ms"] <= 300.0 + 1e-6, ap.held_up_max_ms
    assert ap.history()["lateness_ms"].max() < TS * 1e3
    assert len(t) + ap.steps_skipped == len(hb["t"]) == int(round(5.0 / TS))
    assert np.all(np.diff(t) > 0) and np.isin(np.round(t / TS), np.round(hb["t"] / TS)).all()
    assert np.diff(t).max() == pytest.approx((ap.steps_skipped + 1) * TS)
    # each step on the sample of its instant, the one after the hold-up too
    assert np.abs(_drift(ap)).max() <= TS + 1e-9
    # a command per step, none for a missed one
    assert ap.tx_commands == len(t) and len(port.sent) == len(t)
    # said once, with what was skipped
    held = [a for a in ap.alarms if a.startswith("control loop held up")]
    assert len(held) == 1 and f"{ap.steps_skipped} step(s) skipped" in held[0], ap.alarms
    # the filter coasted: no alarm the run without the hold-up did not have, and its estimate
    # after the gap where the undisturbed run's was (the scripted ship is on the line)
    nav = lambda alarms: {a.split(" at t = ")[0] for a in alarms if a.startswith("navigation filter")}  # noqa: E731
    assert nav(ap.alarms) <= nav(base.alarms), (ap.alarms, base.alarms)
    after = t > t[np.argmax(np.diff(t))]
    common = np.isin(np.round(hb["t"] / TS), np.round(t[after] / TS))
    assert np.abs(h["x"][after] - hb["x"][common]).max() < 0.05
    assert np.abs(h["y"][after] - hb["y"][common]).max() < 0.05


def _late_pairs(t_end: float, every: int = 25, extra: float = 0.03, delay: float = 0.003):
    """Samples every period, ``delay`` after their stamp; two in every ``every`` (from 1 s)
    ``extra`` later still, in order: their steps find the sample before, and the next step a
    sample a period or two older than itself."""
    out, last = [], -1.0
    for k in range(int(round(t_end / TS)) + 1):
        t = k * TS
        a = max(last + 1e-4, t + delay + (extra if k % every in (0, 1) and k > 50 else 0.0))
        last = a
        out.append((a, sample(t)))
    return out


def test_late_messages_are_neither_fused_twice_nor_taken_for_the_step_s_own():
    """Found in realtime Rover runs on a loaded host (19 position outlier alarms in three 24 s
    runs, 0.2 m each: a step's motion at 10 m/s): a step whose message was late used the
    sample before it, and the filter fused it again as this step's; the next step took a
    sample a period or two old for its own. Now a held quantity is predicted, not fused, and
    a late one carried to the step's time with its own velocity."""
    on_time, _, _, _ = _autopilot(_delayed(6.0, seed=9, delay=0.003, jitter=0.0))
    on_time.run(5.0)
    ap, _, _, _ = _autopilot(_late_pairs(6.0))
    ap.run(5.0)
    h = ap.history()
    used = (h["stamp_us"] - ap.mission_start_usec) / 1e6
    new = np.concatenate([[True], np.diff(h["stamp_us"]) != 0])
    # the conditions happened: steps on a held sample, and steps on a new one a period or more old
    assert ap.held_pos_steps >= 10 and ap.held_att_steps == ap.held_pos_steps, ap.held_pos_steps
    assert np.count_nonzero(new & (h["t"] - used >= TS - 1e-9)) >= 5
    assert len(h["t"]) == int(round(5.0 / TS)) and ap.steps_skipped == 0
    nav = lambda alarms: {a.split(" at t = ")[0] for a in alarms if a.startswith("navigation filter")}  # noqa: E731
    assert not [a for a in ap.alarms if "outlier" in a], ap.alarms
    assert nav(ap.alarms) <= nav(on_time.alarms), (ap.alarms, on_time.alarms)
    # and the estimate stayed on the scripted line (x = 10 t, y = t) to the centimetre
    assert np.abs(h["x"] - 10.0 * h["t"]).max() < 0.01 and np.abs(h["y"] - h["t"]).max() < 0.01


def test_a_loop_held_up_before_its_first_command_goes_on():
    """Held up 0.3 s at the start, before any command was sent (the coast's hold time was
    then -inf: an OverflowError ended a realtime Rover run in the suite)."""
    ap, src, port, clock = _autopilot(_delayed(4.0, seed=10, delay=0.003, jitter=0.001))
    src.poll = _Stall(clock, 0.3, 3).wrap(src.poll)
    ap.run(3.0)
    assert ap.tx_commands == 0 or port.sent[0][0] > 100.3  # nothing sent before the hold-up ended
    assert ap.steps_skipped >= 10 and len(ap.history()["t"]) + ap.steps_skipped == int(round(3.0 / TS))
    assert ap.tx_commands == len(ap.history()["t"]) and ap.failsafe_events == 0


def _speed(sf: float):
    return SC.model_copy(update={"hil": SC.hil.model_copy(update={"speed_factor": sf})})


def test_deadlines_moved_earlier_or_a_grace_longer_than_the_period_are_no_hold_up():
    """Found by review: the skip was taken whenever the loop woke past a later step's deadline.
    (a) The delay falls from 80 to 10 ms at 3 s (reordered, a UDP link): the delay's minimum
    falls with it, the deadlines move earlier at once, and 2 steps were skipped as 'held up
    50 ms'. (b) At 25x real time a period is 0.8 ms, under the 1 ms grace for a lost sample:
    each loss skipped the next step. Neither loop was held up: every step runs."""
    out = [(t + (0.08 if t < 3.0 else 0.01), sample(t)) for t in (k * TS for k in range(int(round(6.0 / TS)) + 1))]
    ap, _, _, _ = _autopilot(out)
    ap.run(5.0)
    assert ap.steps_skipped == 0 and len(ap.history()["t"]) == int(round(5.0 / TS))
    assert ap.overruns >= 1 and not [a for a in ap.alarms if "held up" in a], ap.alarms  # late, not held up
    for sf in (25.0, 50.0):
        rng = random.Random(1)
        out = [((k * TS) / sf + 0.0003 + rng.uniform(0, 0.0003), sample(k * TS))
               for k in range(int(round(6.0 / TS)) + 1)]
        out = [a for a in out if rng.random() >= 0.05]  # 5 % lost
        ap, _, _, _ = _autopilot(out, sc=_speed(sf))
        ap.run(5.0)
        assert ap.steps_skipped == 0 and len(ap.history()["t"]) == int(round(5.0 / TS)), (sf, ap.steps_skipped)


def test_a_frozen_position_is_still_seen_frozen_among_late_messages():
    """Found by review: with late samples carried to their step's time, a frozen position (one
    value, new stamps) no longer repeated one value, was never seen frozen, and 2 s later the
    filter re-acquired onto the dead sensor (20 m back). The filter now takes the samples as
    sampled, with their age beside them."""
    import dataclasses

    frozen = sample(2.0)
    out = [(a, dataclasses.replace(s, x_m=frozen.x_m, y_m=frozen.y_m, lat_deg=frozen.lat_deg,
                                   lon_deg=frozen.lon_deg) if s.time_usec >= 2_000_000 else s)
           for a, s in _late_pairs(6.0)]
    ap, _, _, _ = _autopilot(out)
    ap.run(5.0)
    pos = [a for a in ap.alarms if "navigation filter: position" in a]
    assert any("position frozen" in a for a in pos), ap.alarms
    assert not any("re-acquired" in a for a in pos), pos
