"""State sanity (issue 13): a spoofed position jump is not re-acquired, a real
GNSS jump after an outage still is; stamps going backwards are counted; a
stamp far ahead of the vessel's clock is refused by the assembler without
locking out the true ones after it. Pure parts and the loop on a simulated
clock (tests/unit/test_supervisor.py's helpers)."""

from __future__ import annotations

import dataclasses

import pytest

from autopilot.mission_clock import MissionClock
from autopilot.supervisor import REFUSAL_REPEAT_S, VesselSupervisor
from drivers.mav import mavlink2
from drivers.mavlink_codec import StateAssembler
from test_supervisor import HIL, TS, _autopilot, _stream, sample


def _steps(t0: float, t1: float):
    k = int(round(t0 / TS))
    while k * TS < t1 - 1e-9:
        yield round(k * TS, 6)
        k += 1


def test_a_spoofed_jump_with_the_fix_held_is_never_re_acquired_and_alarmed_every_5_s():
    """+100 m that moves exactly with the ship (the velocity agrees, it is sustained):
    with the fix held throughout it is no GNSS reset, so it is never believed."""
    sup = VesselSupervisor(HIL)
    for t in _steps(0.0, 1.0):
        assert sup.decide(sample(t), True).why is None
    refusals = []
    for t in _steps(1.0, 13.5):
        d = sup.decide(sample(t, dx=100.0), True)
        assert d.xy is None
        assert not sup.last_transitions.reacquired
        if sup.last_transitions.refused:
            refusals.append((t, sup.last_transitions.refused))
    assert [t for t, _ in refusals] == pytest.approx([1.0 + HIL.jump_confirm_s + k * REFUSAL_REPEAT_S
                                                      for k in range(3)], abs=TS + 1e-9)
    assert "the fix held throughout" in refusals[0][1] and sup.jump_refusals == 3
    assert sup.failsafe_events == 1 and sup.recoveries == 0
    # the spoofing stops: the true position, on the dead-reckoned track, is taken again
    assert sup.decide(sample(13.5), True).why is None and sup.recoveries == 1


def test_a_jump_after_an_outage_that_moves_against_its_velocity_is_not_re_acquired():
    """After a fix outage, positions 50 m off that then run 3 m/s sideways while the
    reported velocity says straight on: held, but not consistent, so not believed."""
    sup = VesselSupervisor(HIL)
    for t in _steps(0.0, 1.0):
        sup.decide(sample(t), True)
    for t in _steps(1.0, 1.3):
        sup.decide(sample(t, fix=False), True)
    texts = []
    for t in _steps(1.3, 5.0):
        s = sample(t, dx=50.0)
        d = sup.decide(dataclasses.replace(s, y_m=s.y_m + 3.0 * (t - 1.3)), True)
        assert d.xy is None
        if sup.last_transitions.refused:
            texts.append(sup.last_transitions.refused)
    assert len(texts) == 1 and "against their own velocity" in texts[0]


def test_a_real_gnss_jump_after_an_outage_is_re_acquired_once_held():
    sup = VesselSupervisor(HIL)
    for t in _steps(0.0, 1.0):
        sup.decide(sample(t), True)
    for t in _steps(1.0, 1.4):
        assert sup.decide(sample(t, fix=False), True).why == "fix lost"
    got = None
    for t in _steps(1.4, 5.0):
        if sup.decide(sample(t, dx=30.0), True).why is None:
            got = t
            break
    assert got == pytest.approx(1.4 + HIL.jump_confirm_s, abs=TS + 1e-9)
    assert sup.last_transitions.reacquired and sup.jump_refusals == 0


def test_stamps_going_backwards_are_counted():
    sup = VesselSupervisor(HIL)
    sup.decide(sample(1.0), True)
    sup.decide(sample(1.02), True)
    assert sup.decide(sample(0.5), True).why == "time went backwards"
    assert sup.time_rejects == 1


def test_the_loop_alarms_a_refused_jump_and_never_steers_on_it():
    arr = _stream(9.0)
    arr = [(a, sample(s.time_usec / 1e6, dx=100.0)) if s.time_usec >= 3_000_000 else (a, s) for a, s in arr]
    ap, _, port, _ = _autopilot(arr)
    ap.run(8.0)
    fs = ap.history()["failsafe"]
    t = ap.history()["t"]
    assert fs[t >= 3.04].min() == 1.0  # neutral from the jump on
    assert all(c[2] == 0.0 for c in port.sent if c[0] >= 100.0 + 3.1)
    refused = [a for a in ap.alarms if "not re-acquired" in a]
    assert len(refused) == 1 and "t = 5.0" in refused[0]  # at 3 + 2 s (the next would be at 10 s)
    assert not any("re-acquired after" in a for a in ap.alarms)
    assert ap.counters()["jump_refusals"] == 1


# ---------------------------------------------------------------- the assembler
def _pos(t_ms, x=0.0):
    m = mavlink2.MAVLink_local_position_ned_message(t_ms, x, 0.0, 0.0, 1.0, 0.0, 0.0)
    return m


def _att(t_ms):
    return mavlink2.MAVLink_attitude_message(t_ms, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)


def test_the_assembler_refuses_a_stamp_ahead_and_keeps_taking_the_true_ones():
    mc = MissionClock(TS)
    asm = StateAssembler()
    asm.ahead_of = lambda stamp_us, rx_s: mc.too_far_ahead(stamp_us, rx_s)
    for j in range(50):  # 50 Hz from vessel time 100 s, arriving 5 ms after their stamps, local = vessel - 90 s
        t_ms = 100_000 + 20 * j
        rx = t_ms / 1000 - 90.0 + 0.005
        est = asm.feed_all([_pos(t_ms, x=0.02 * j), _att(t_ms)], rx)[0]
        mc.observe(est.time_usec, rx)
    rx = 101.0 - 90.0 + 0.005
    assert asm.feed_all([_pos(101_000 + 1_000, x=999.0)], rx) == []  # stamped 1 s ahead: refused
    assert asm.ahead == 1
    est = asm.feed_all([_pos(101_000, x=1.0), _att(101_000)], rx)[0]  # the true one after it is taken
    assert est.time_usec == 101_000_000 and est.x_m == 1.0 and asm.stale == 0


def test_without_the_hook_the_assembler_is_unchanged():
    asm = StateAssembler()
    asm.feed_all([_pos(1000), _att(1000)])
    assert asm.feed_all([_pos(5000), _att(5000)])[0].time_usec == 5_000_000 and asm.ahead == 0


def test_a_jump_under_the_gate_is_alarmed_by_the_navigation_filter():
    """10 m (under the 20 m gate): the supervisor takes it, the EKF's innovation gate
    (hil.state_filter auto, rtk-ins) refuses to fuse it and says so with the size."""
    arr = [(a, sample(s.time_usec / 1e6, dx=10.0)) if s.time_usec >= 3_000_000 else (a, s) for a, s in _stream(6.0)]
    ap, _, _, _ = _autopilot(arr)
    ap.run(5.0)
    assert ap.jump_rejects == 0
    hits = [a for a in ap.alarms if "position innovation outlier (jump of 10 m" in a]
    assert hits and "t = 3.0" in hits[0], ap.alarms
