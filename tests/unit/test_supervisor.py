"""The vessel supervisor and the autopilot's loops without sockets: a
simulated clock, a scripted state source and a recording command port.

What tests/integration/test_failsafe.py checked over two real processes and an impairment
proxy (stale stream, hold until the stale limit, jump, time backwards,
duplicates, reordering, recovery), here on a simulated clock in milliseconds
and exactly: the windows are the clock's, not a loaded machine's.
"""

from __future__ import annotations

import math

import pytest

from autopilot.process import Autopilot, LockstepStall, VesselTimeout
from autopilot.supervisor import VesselSupervisor, VesselWatch, dead_reckoning_miss
from drivers.geodesy import LocalTangentPlane
from drivers.mav import mavlink2
from drivers.mavlink_codec import StateEstimate, VesselHeartbeat
from shipbase.clock import SimClock
from shipbase.config import load_scenario

from conftest import scenario_path

SC = load_scenario(scenario_path("paper_line"))
HIL = SC.hil
TS = SC.control_period_s
PSI = math.atan2(1.0, 10.0)
U = math.hypot(10.0, 1.0)
PLANE = LocalTangentPlane(HIL.origin_lat_deg, HIL.origin_lon_deg, HIL.origin_alt_m)
_HIL_MODE = (mavlink2.MAV_MODE_FLAG_HIL_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
             | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
# the contract's "hil" vessel: armed from the start, custom mode 0
ARMED_HIL = VesselHeartbeat(1, 1, mavlink2.MAV_TYPE_SURFACE_BOAT, mavlink2.MAV_AUTOPILOT_GENERIC, _HIL_MODE, 0,
                            mavlink2.MAV_STATE_ACTIVE)


def sample(t: float, dx: float = 0.0, fix: bool = True, stamp_t: float | None = None) -> StateEstimate:
    """The ship on the line x = 10 t, y = t at 10.05 m/s (plus ``dx`` north)."""
    n, e = 10.0 * t + dx, t
    lat, lon, _ = PLANE.ned_to_geodetic(n, e, 0.0)
    st = t if stamp_t is None else stamp_t
    return StateEstimate(int(round(st * 1e6)), n, e, PSI, U, 0.0, 0.0, lat, lon, fix)


# ---------------------------------------------------------------- the pure supervisor
def test_first_valid_sample_engages_without_a_recovery():
    sup = VesselSupervisor(HIL)
    d = sup.decide(sample(0.0), True)
    assert d.why is None and d.xy == pytest.approx((0.0, 0.0), abs=0.02)
    assert not sup.failsafe and sup.recoveries == 0 and sup.last_transitions.left
    assert sup.offset == (0.0, 0.0)  # the vessel's local origin is ours, to within the fix's quantisation


def _paired(t: float, global_age_s: float) -> StateEstimate:
    """The ship at t in a local frame 5 m north, 3 m west of ours, with a global position
    of ``global_age_s`` earlier."""
    import dataclasses

    lat, lon, _ = PLANE.ned_to_geodetic(10.0 * (t - global_age_s), t - global_age_s, 0.0)
    return dataclasses.replace(sample(t), x_m=10.0 * t - 5.0, y_m=t + 3.0, lat_deg=lat, lon_deg=lon,
                               global_time_usec=int(round((t - global_age_s) * 1e6)))


@pytest.mark.parametrize("global_age_s", [0.0, 0.002, 0.004])
def test_local_frame_offset_pairs_the_global_position_with_the_local_one_of_its_time(global_age_s):
    """ArduPilot stamps GLOBAL_POSITION_INT and LOCAL_POSITION_NED as it sends them, a
    millisecond or two apart in its POSITION stream: the pair sets the frame at once, the
    residual carried by the velocity (a global position 0.18 s older, taken as
    simultaneous, put the frame 1.8 m off at 10 m/s for the whole run)."""
    sup = VesselSupervisor(HIL)
    assert sup.frame(_paired(10.0, global_age_s)) == pytest.approx((100.0, 10.0), abs=0.01)
    assert sup.offset == pytest.approx((5.0, -3.0), abs=0.01)


def test_local_frame_waits_for_a_simultaneous_pair_then_takes_a_close_one():
    """Positions of different instants carry different noise (standalone GNSS: a pair
    0.2 s apart put the frame 1.4 m off): a pair 0.2 s apart waits up to 2 s for a
    simultaneous one, then is taken with the velocity; one 1 s apart never is."""
    sup = VesselSupervisor(HIL)
    assert sup.frame(_paired(10.0, 0.2)) is None and sup.offset is None
    assert sup.frame(_paired(11.9, 0.2)) is None and sup.offset is None
    assert sup.frame(_paired(12.1, 0.2)) == pytest.approx((121.0, 12.1), abs=0.01)
    assert sup.offset == pytest.approx((5.0, -3.0), abs=0.01)
    late = VesselSupervisor(HIL)
    assert all(late.frame(_paired(t, 1.0)) is None for t in (10.0, 13.0, 20.0)) and late.offset is None


def test_no_fix_yet_is_neutral_and_no_failsafe_event():
    sup = VesselSupervisor(HIL)
    d = sup.decide(sample(0.0, fix=False), True)
    assert d.xy is None and d.why == "no valid fix yet"
    assert sup.failsafe and sup.failsafe_events == 0  # it never engaged: nothing to leave


def test_offset_of_another_local_origin_is_taken_once():
    sup = VesselSupervisor(HIL)
    s = sample(0.0)
    shifted = StateEstimate(s.time_usec, s.x_m - 100.0, s.y_m + 50.0, s.psi_rad, s.u_m_s, 0.0, 0.0,
                            s.lat_deg, s.lon_deg, True)
    d = sup.decide(shifted, True)
    assert sup.offset == pytest.approx((100.0, -50.0), abs=0.02)
    assert d.xy == pytest.approx((0.0, 0.0), abs=0.02)


def test_first_fix_origin_puts_the_ship_at_zero():
    hil = HIL.model_copy(update={"origin": "first_fix"})
    sup = VesselSupervisor(hil)
    assert sup.decide(sample(3.0), True).xy == (0.0, 0.0)
    assert sup.decide(sample(3.02), True).xy == pytest.approx((0.2, 0.02), abs=1e-9)


def test_stale_enters_failsafe_once_and_fresh_recovers():
    sup = VesselSupervisor(HIL)
    sup.decide(sample(0.0), True)
    s1 = sample(0.02)
    for _ in range(5):
        d = sup.decide(s1, False)
        assert d.xy is None and d.why == f"no fresh state for {HIL.stale_s:g} s"
    assert sup.failsafe_events == 1  # entered once, not once per step
    d = sup.decide(sample(1.0), True)
    assert d.why is None and sup.recoveries == 1 and sup.last_transitions.recovered


def test_held_sample_is_controlled_on_without_new_checks():
    sup = VesselSupervisor(HIL)
    s = sample(0.0)
    sup.decide(s, True)
    for _ in range(3):
        assert sup.decide(s, True).xy == pytest.approx((0.0, 0.0), abs=0.02)
    assert sup.failsafe_events == 0


def test_jump_is_rejected_then_reacquired_after_agreeing_for_the_confirm_time():
    """A GNSS jump after an outage (the fix lost for 0.3 s, then back 100 m off): re-acquired.
    (The same jump with the fix held throughout is not: tests/unit/test_state_sanity.py.)"""
    sup = VesselSupervisor(HIL)
    t = 0.0
    while t < 1.0:
        assert sup.decide(sample(t), True).why is None
        t = round(t + TS, 6)
    while t < 1.3:
        assert sup.decide(sample(t, fix=False), True).why == "fix lost"
        t = round(t + TS, 6)
    jumped_at = t
    reasons = []
    while True:
        d = sup.decide(sample(t, dx=100.0), True)
        if d.why is None:
            break
        reasons.append(d.why)
        t = round(t + TS, 6)
    assert reasons[0].startswith("position jump of 100.") and f"gate {HIL.position_gate_m:g} m" in reasons[0]
    assert t - jumped_at == pytest.approx(HIL.jump_confirm_s, abs=TS + 1e-9)
    assert sup.last_transitions.reacquired and sup.failsafe_events == 1 and sup.recoveries == 1
    assert sup.jump_refusals == 0
    assert sup.jump_rejects == len(reasons) + 1


def test_a_burst_of_bad_positions_is_not_reacquired():
    sup = VesselSupervisor(HIL)
    for k in range(50):
        sup.decide(sample(k * TS), True)
    for k in range(50, 60):  # ten frames 100 m off, then back on the line
        assert sup.decide(sample(k * TS, dx=100.0 if k % 2 else -100.0), True).xy is None
    d = sup.decide(sample(60 * TS), True)
    assert d.why is None and sup.recoveries == 1


def test_time_going_backwards_is_refused():
    sup = VesselSupervisor(HIL)
    sup.decide(sample(1.0), True)
    d = sup.decide(sample(0.5), True)
    assert d.xy is None and d.why == "time went backwards" and sup.failsafe_events == 1
    # a vessel whose clock was reset: the backwards sample is the new reference, the next one is used
    assert sup.decide(sample(0.52), True).why is None and sup.recoveries == 1


def test_duplicated_sample_stamp_is_controlled_on():
    sup = VesselSupervisor(HIL)
    sup.decide(sample(1.0), True)
    assert sup.decide(sample(1.0), True).why is None  # the same stamp again, as a new object


def test_fix_lost_keeps_the_position_for_the_jump_test():
    sup = VesselSupervisor(HIL)
    sup.decide(sample(0.0), True)
    assert sup.decide(sample(0.02, fix=False), True).why == "fix lost"
    assert sup.decide(sample(0.04), True).why is None


def test_a_stream_pause_longer_than_stale_skips_the_jump_test():
    sup = VesselSupervisor(HIL)
    sup.decide(sample(0.0), True)
    # one second later the ship is 10 m on, but dead reckoning from 0 s would say so too;
    # move it 30 m off the prediction: after a pause the gate says nothing
    assert sup.decide(sample(1.0, dx=30.0), True).why is None


def test_dead_reckoning_miss_is_zero_on_the_line():
    a, b = sample(1.0), sample(1.5)
    assert dead_reckoning_miss(a, (a.x_m, a.y_m), b, (b.x_m, b.y_m)) == pytest.approx(0.0, abs=1e-9)


# ---------------------------------------------------------------- the loops on a simulated clock
class ScriptedSource:
    """State samples arriving at scripted clock times; ``poll`` lets time pass."""

    def __init__(self, clock: SimClock, arrivals: list[tuple[float, StateEstimate]], heartbeat: bool = True,
                 heartbeats=None):
        self.clock = clock
        self.arrivals = sorted(arrivals, key=lambda a: a[0])
        self.i = 0
        self.hb = heartbeat
        self.origin_calls = 0
        self.watch = VesselWatch(HIL.vessel_system_id, HIL.vessel_component_id, "hil")
        # (clock time, VesselHeartbeat): by default one armed HIL vessel's, repeated every second
        if heartbeats is None:
            heartbeats = [(clock.now() + k, ARMED_HIL) for k in range(-1, 120)] if heartbeat else []
        self.heartbeats = sorted(heartbeats, key=lambda h: h[0])
        self.j = 0

    def now(self) -> float:
        return self.clock.now()

    def service(self):
        while self.j < len(self.heartbeats) and self.heartbeats[self.j][0] <= self.clock.now():
            t, hb = self.heartbeats[self.j]
            self.watch.heartbeat(t, hb)
            self.j += 1
        return []

    def poll(self, timeout_s: float, spin_s: float = 0.0):
        now = self.clock.now()
        end = now + max(0.0, timeout_s)
        latest = None
        if self.i < len(self.arrivals) and self.arrivals[self.i][0] <= end:
            self.clock.advance_to(self.arrivals[self.i][0])
            while self.i < len(self.arrivals) and self.arrivals[self.i][0] <= self.clock.now():
                latest = self.arrivals[self.i][1]
                self.i += 1
        else:
            self.clock.advance_to(end)
        return latest

    def heartbeat_seen(self) -> bool:
        self.service()
        return self.watch.last is not None

    def origin_known(self) -> None:
        self.origin_calls += 1

    def fileno(self):
        return None

    def describe(self) -> str:
        return "the script"

    def counts(self) -> dict[str, int]:
        return {}


class RecordingPort:
    profile = "test"

    def __init__(self, clock: SimClock):
        self.clock = clock
        self.sent: list[tuple[float, int, float, float]] = []  # (clock, stamp, thrust, steer)

    def send(self, stamp_us, thrust_N, steer):
        assert math.isfinite(thrust_N) and math.isfinite(steer)
        self.sent.append((self.clock.now(), stamp_us, thrust_N, steer))

    def send_neutral(self, stamp_us, final=False):
        self.sent.append((self.clock.now(), stamp_us, 0.0, 0.0))

    def poll(self, t):
        return []

    def fileno(self):
        return None

    def feedback(self):
        return (math.nan, math.nan, math.nan, 0, 0, 0)

    def counts(self):
        return {}

    def close(self):
        pass


def _autopilot(arrivals, mode="realtime", heartbeat=True, t0=100.0, heartbeats=None, sc=SC):
    clock = SimClock(t0)
    hbs = None if heartbeats is None else [(t0 + a, h) for a, h in heartbeats]
    src = ScriptedSource(clock, [(t0 + a, s) for a, s in arrivals], heartbeat, hbs)
    port = RecordingPort(clock)
    ap = Autopilot(sc, src, port, mode, clock=clock)
    return ap, src, port, clock


def _stream(t_end: float, gaps=(), lag: float = 0.003) -> list[tuple[float, StateEstimate]]:
    """Samples at 50 Hz from 0 to t_end, arriving ``lag`` after their stamp, none within ``gaps``."""
    out = []
    for k in range(int(round(t_end / TS)) + 1):
        t = k * TS
        if not any(a <= t < b for a, b in gaps):
            out.append((t + lag, sample(t)))
    return out


def test_realtime_outage_goes_neutral_at_the_stale_limit_and_recovers():
    drop = (2.0, 3.0)
    ap, src, port, clock = _autopilot(_stream(6.0, gaps=[drop]))
    ap.run(5.0)
    rows = ap.rows
    assert len(rows) == int(round(5.0 / TS))
    fs = [r[0] for r in rows if r[28] == 1.0]  # column "failsafe", by mission time
    # the last sample before the drop is at 1.98 s; stale once no sample for stale_s
    assert fs[0] == pytest.approx(1.98 + HIL.stale_s, abs=2 * TS)
    # the phase lock slips 0.5 ms a step without samples (25 ms over the drop), so the
    # step that first sees the stream again may be labelled one period early
    assert fs[-1] == pytest.approx(drop[1] - TS, abs=TS + 1e-9)
    assert ap.failsafe_events == 1 and ap.recoveries == 1
    neutral = [s for s in port.sent if s[2] == 0.0 and s[3] == 0.0]
    assert len(neutral) == len(fs)
    assert src.origin_calls == 1
    assert any("failsafe at t = 2.4" in a or "failsafe at t = 2.5" in a for a in ap.alarms), ap.alarms


def test_realtime_holds_control_through_a_gap_shorter_than_stale():
    ap, _, port, _ = _autopilot(_stream(4.0, gaps=[(2.0, 2.0 + HIL.stale_s - 0.1)]))
    ap.run(3.5)
    assert ap.failsafe_events == 0
    assert all(s[2] != 0.0 for s in port.sent[1:])  # every command an active one


def test_realtime_phase_lock_uses_fresh_samples_at_its_deadlines():
    ap, _, _, _ = _autopilot(_stream(4.0, lag=0.007))
    ap.run(3.0)
    ages = [r[0] - r[1] / 1e6 for r in ap.rows[10:]]  # mission time - the stamp of the sample used
    assert max(abs(a) for a in ages) <= TS + 1e-9
    assert ap.overruns == 0


def test_lockstep_answers_every_sample_with_its_stamp():
    ap, _, port, _ = _autopilot(_stream(2.0), mode="lockstep")
    ap.run(2.0)
    stamps = [s[1] for s in port.sent]
    assert stamps == [int(round(k * TS * 1e6)) for k in range(100)]
    assert [r[0] for r in ap.rows] == pytest.approx([k * TS for k in range(100)])


def test_lockstep_silent_vessel_stalls_after_the_timeout():
    ap, _, _, clock = _autopilot(_stream(1.0), mode="lockstep")
    t0 = clock.now()
    with pytest.raises(LockstepStall, match="vessel silent for 5 s after 51 steps"):
        ap.run(10.0)
    assert clock.now() - t0 == pytest.approx(1.0 + HIL.lockstep_timeout_s, abs=0.1)


def test_no_heartbeat_times_out_naming_what_is_missing():
    ap, _, _, clock = _autopilot(_stream(20.0), heartbeat=False)
    with pytest.raises(VesselTimeout, match=r"no HEARTBEAT from vessel system 1 on the script within 10 s"):
        ap.run(1.0)
    assert VesselTimeout("x").exit_code == 2


def test_alarms_with_a_key_are_rate_limited_on_the_injected_clock():
    ap, _, _, clock = _autopilot([])
    for _ in range(10):
        ap._alarm("node silent", key="silent")
        clock.sleep(0.25)
    assert ap.alarms.count("node silent") == 3  # at 0, 1.0 and 2.0 s of the clock
    assert ap.alarms_suppressed == 7
