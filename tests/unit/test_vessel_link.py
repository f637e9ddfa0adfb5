"""The autopilot against an ArduPilot-shaped boat (tests/fakeboat.py) on a
simulated clock: state assembly from independent streams, the vessel's
HEARTBEAT (armed, mode, type), stream-rate requests and checks, SYSID_MYGCS,
arming and mode commands. No sockets; the realtime loop runs on the SimClock.
"""

from __future__ import annotations

import math

import pytest

from autopilot.process import Autopilot, VesselTimeout
from autopilot.supervisor import CommandQueue, StreamMonitor, VesselWatch
from drivers.mav import mavlink2, pack
from drivers.mavlink_codec import VesselHeartbeat
from shipbase.clock import SimClock
from shipbase.config import load_scenario
from shipbase.rows import AUTOPILOT_ROW

from conftest import scenario_path
from fakeboat import FakeBoat

SC = load_scenario(scenario_path("paper_line"))
COL = AUTOPILOT_ROW.index
MANUAL, HOLD = 0, 4


def _scenario(**hil):
    # the fake boat's state is exact and its velocity constant: no navigation filter (a constant
    # velocity is what its frozen-sensor check flags)
    return SC.model_copy(update={"hil": SC.hil.model_copy(update={"sensors": "none", **hil})})


def _run(duration_s=3.0, profile="ardupilot", hil=None, before=None, **boat):
    sc = _scenario(command_profile=profile, **(hil or {}))
    clock = SimClock(1000.0)
    b = FakeBoat(clock, sc.hil, **boat)
    ap = Autopilot.over_mavlink(sc, b, "realtime", clock=clock)
    if before is not None:
        before(ap)
    ap.run(duration_s)
    return ap, b


def _active(ap):
    return [r for r in ap.rows if r[COL["failsafe"]] == 0.0]


# ---------------------------------------------------------------- streams as ArduPilot sends them
@pytest.mark.parametrize(("att_hz", "pos_hz", "att_after_s", "packed"), [
    (50.0, 50.0, 0.002, False),  # the boat: ATTITUDE 2 ms after the position, own datagrams
    (100.0, 5.0, 0.0137, False),
    (5.0, 100.0, 0.0, True),
    (50.0, 10.0, 0.0, True),
])
def test_independent_streams_at_any_rate_and_alignment_are_controlled(att_hz, pos_hz, att_after_s, packed):
    """The boat answers SET_MESSAGE_INTERVAL by going to the asked rates; the
    ones here override what the autopilot asks (ins_rate_hz = 50): a boat that
    streams what it was set to (SRn_), stamps each message when it sends it."""
    sc = _scenario(command_profile="ardupilot", request_streams=False, autopilot_system_id=255)
    clock = SimClock(1000.0)
    b = FakeBoat(clock, sc.hil, rates={"ATTITUDE": att_hz, "LOCAL_POSITION_NED": pos_hz,
                                       "GLOBAL_POSITION_INT": 5.0, "GPS_RAW_INT": 5.0},
                 offsets={"ATTITUDE": att_after_s}, packed=packed)
    ap = Autopilot.over_mavlink(sc, b, "realtime", clock=clock)
    ap.run(3.0)
    assert ap.failsafe_events == 0 and len(_active(ap)) >= len(ap.rows) - 3
    r = ap.rows[-1]
    # the latest of each quantity, its age under its own period (+ the loop's 20 ms)
    assert 0.0 <= r[COL["age_position_ms"]] <= 1e3 / pos_hz + 21
    assert 0.0 <= r[COL["age_attitude_ms"]] <= 1e3 / att_hz + 21
    assert r[COL["age_fix_ms"]] <= 221 and r[COL["vessel_armed"]] == 1.0 and r[COL["vessel_mode"]] == MANUAL
    # the estimate is the boat's line (x = 10 s, y = s) to within 10 m/s over the position's age
    s = r[COL["stamp_us"]] / 1e6 - 100.0
    assert math.hypot(r[COL["x"]] - 10 * s, r[COL["y"]] - s) <= 10.05 * (1 / pos_hz + 0.001) + 1e-3
    assert all(m[3] for m in b.manual[5:])  # the boat obeys (armed, MANUAL, from SYSID_MYGCS = ours)


def test_global_position_source_uses_global_position_int_around_the_origin():
    ap, b = _run(hil={"position_source": "global", "autopilot_system_id": 255}, local_offset=(500.0, -300.0),
                 rates={"GLOBAL_POSITION_INT": 50.0, "ATTITUDE": 50.0, "GPS_RAW_INT": 10.0, "LOCAL_POSITION_NED": 0.0})
    assert ap.failsafe_events == 0 and ap.sup.offset == (0.0, 0.0)  # WGS-84 around our origin: no offset
    r = ap.rows[-1]
    s = r[COL["stamp_us"]] / 1e6 - 100.0
    assert math.hypot(r[COL["x"]] - 10 * s, r[COL["y"]] - s) <= 0.03  # 1e-7 deg ~ 1.1 cm
    assert not any(m[0] == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL and int(m[1][0]) == 32 for m in b.commands)


def test_local_frame_with_another_origin_is_offset_once():
    ap, _ = _run(hil={"autopilot_system_id": 255}, local_offset=(500.0, -300.0))
    assert ap.sup.offset == pytest.approx((500.0, -300.0), abs=0.05)


# ---------------------------------------------------------------- rates: asked for, checked
def test_rates_are_asked_for_and_delivered():
    ap, b = _run(hil={"autopilot_system_id": 255})
    asked = {int(p[0]): 1e6 / p[1] for c, p in b.commands if c == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert asked == {32: 50.0, 30: 50.0, 24: 10.0}
    assert b.rates["ATTITUDE"] == 50.0 and b.stream_requests == []
    assert not any("Hz" in a for a in ap.alarms), ap.alarms
    assert ap.failsafe_events == 0


def test_a_vessel_that_never_answers_gets_request_data_stream(capsys):
    ap, b = _run(hil={"autopilot_system_id": 255}, answers=False)
    assert sorted(b.stream_requests) == [(mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS, 10),
                                         (mavlink2.MAV_DATA_STREAM_POSITION, 50), (mavlink2.MAV_DATA_STREAM_EXTRA1, 50)]
    err = capsys.readouterr().err
    assert "did not answer SET_MESSAGE_INTERVAL (LOCAL_POSITION_NED) within 1 s: asked with REQUEST_DATA_STREAM " \
           "instead (POSITION, EXTRA1, EXTENDED_STATUS)" in err
    assert err.count("did not answer SET_MESSAGE_INTERVAL") == 1
    assert len([c for c in b.commands if c[0] == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL]) == 1  # not the others
    assert not any("Hz" in a for a in ap.alarms), ap.alarms  # the streams came


def test_unsupported_interval_falls_back_per_stream():
    ap, b = _run(hil={"autopilot_system_id": 255}, interval_result=mavlink2.MAV_RESULT_UNSUPPORTED)
    assert len(b.stream_requests) == 3 and b.rates["ATTITUDE"] == 50.0


def test_slow_streams_are_named_with_their_rate_and_the_fix():
    ap, b = _run(duration_s=5.0, hil={"autopilot_system_id": 255}, answers=False, obey_streams=False)
    slow = [a for a in ap.alarms if "needs" in a]
    assert any(a.startswith("ATTITUDE at 1.0 Hz, needs 50 Hz: set SRn_EXTRA1 (MAVn_EXTRA1 in 4.7+)") for a in slow)
    assert any(a.startswith("LOCAL_POSITION_NED at 1.0 Hz, needs 50 Hz: set SRn_POSITION") for a in slow)
    assert any(a.startswith("GPS_RAW_INT at 1.0 Hz, needs 10 Hz: set SRn_EXT_STAT") for a in slow)
    assert len(slow) == 3  # each once, not once a second
    # at 1 Hz the state is stale half the time: neutral, naming what is stale
    assert any("no fresh LOCAL_POSITION_NED or ATTITUDE for 0.5 s" in a for a in ap.alarms), ap.alarms


# ---------------------------------------------------------------- the vessel's state
def test_disarmed_boat_gets_no_thrust_until_it_is_seen_armed():
    arm_at = 1002.0
    ap, b = _run(duration_s=4.0, hil={"autopilot_system_id": 255}, armed=False,
                 actions=[(arm_at, lambda boat: setattr(boat, "armed", True))])
    # the first armed HEARTBEAT comes at the next whole second of the boat's 1 Hz after arm_at
    before = [m for m in b.manual if m[0] < arm_at]
    assert before and all(m[1] == 0 and m[2] == 0 for m in before)
    assert any(m[1] != 0 and m[3] for m in b.manual if m[0] > arm_at + 1.0)
    assert any(a.startswith("vessel disarmed at t = 0.00 s: neutral command") for a in ap.alarms), ap.alarms
    arm = [r[COL["vessel_armed"]] for r in ap.rows]
    assert arm[0] == 0.0 and arm[-1] == 1.0
    assert ap.failsafe_events == 0  # never engaged before: nothing to fail from


@pytest.mark.parametrize(("profile", "mode", "blocked"), [("ardupilot", HOLD, True), ("ardupilot", 3, False),
                                                          ("hil", HOLD, False)])
def test_a_mode_that_ignores_manual_control_is_alarmed(profile, mode, blocked):
    ap, b = _run(duration_s=2.0, profile=profile, hil={"autopilot_system_id": 255}, mode=mode)
    alarmed = [a for a in ap.alarms if "ignores MANUAL_CONTROL" in a]
    assert bool(alarmed) == blocked
    if blocked:
        assert alarmed[0].startswith("vessel in HOLD: it ignores MANUAL_CONTROL")
        assert len(alarmed) == 1  # at most one per second, here one per 5 s
        assert not _active(ap) and all(m[1] == 0 for m in b.manual)


def test_heartbeat_lost_goes_neutral():
    ap, b = _run(duration_s=6.0, hil={"autopilot_system_id": 255},
                 actions=[(1002.0, lambda boat: boat.rates.__setitem__("HEARTBEAT", 0.0))])
    assert any("no vessel HEARTBEAT for 3.0 s: armed state unknown" in a or "no vessel HEARTBEAT for 3.1 s" in a
               for a in ap.alarms), ap.alarms
    assert ap.rows[-1][COL["failsafe"]] == 1.0 and ap.failsafe_events == 1


def test_a_quadrotor_is_refused_with_one_line():
    with pytest.raises(VesselTimeout, match="vessel system 1 is a QUADROTOR .ARDUPILOTMEGA., not a boat"):
        _run(mav_type=mavlink2.MAV_TYPE_QUADROTOR)


def test_the_timeout_names_the_missing_message_not_the_fix():
    sc = _scenario(connect_timeout_s=2.0)
    with pytest.raises(VesselTimeout, match=r"no ATTITUDE from vessel system 1 on .* within 2 s"):
        _run(hil={"connect_timeout_s": 2.0}, rates={"ATTITUDE": 0.0}, answers=False, obey_streams=False)
    with pytest.raises(VesselTimeout, match=r"no 3D fix \(GPS_RAW_INT fix_type 1: NO_FIX\)"):
        _run(hil={"connect_timeout_s": 2.0}, fix_type=1)
    assert sc.hil.connect_timeout_s == 2.0


# ---------------------------------------------------------------- parameters, arming, mode
def test_sysid_mygcs_other_than_ours_is_one_clear_line():
    ap, b = _run(duration_s=2.0)  # autopilot 245, the boat's SYSID_MYGCS 255
    lines = [a for a in ap.alarms if "SYSID_MYGCS" in a]
    assert lines == ["the vessel obeys MANUAL_CONTROL only from system 255 (SYSID_MYGCS = 255) but the autopilot "
                     "is system 245: set SYSID_MYGCS = 245 on the vessel, or run the autopilot with "
                     "hil.autopilot_system_id = 255"]
    assert set(b.param_requests) == {"SYSID_MYGCS", "MAV_GCS_SYSID", "RC_OVERRIDE_TIME"}
    assert b.manual and not any(m[3] for m in b.manual)  # the boat ignored every command, as a Rover would


@pytest.mark.parametrize(("answer", "timeout_s", "said"), [
    (3.0, 3.0, None),
    (1.5, 1.5, None),
    (-1.0, math.inf, None),  # never times out: the coast holds the command for the whole gap
    (0.0, 0.0, "the vessel ignores MANUAL_CONTROL (RC_OVERRIDE_TIME = 0 disables RC overrides)"),
    (None, 3.0, "did not answer PARAM_REQUEST_READ RC_OVERRIDE_TIME: taken as 3 s (ArduPilot's default)"),
])
def test_rc_override_time_is_how_long_the_coast_holds_a_command(answer, timeout_s, said, capsys):
    """ArduPilot holds the last MANUAL_CONTROL for RC_OVERRIDE_TIME: read from the boat, it is the
    autopilot's command timeout (a held-up loop's coast holds the command that long); 0 (overrides
    off: every command ignored) is an alarm, no answer after three tries is said and the default used."""
    ap, b = _run(duration_s=4.5, rc_override_time=answer, sysid_mygcs=245)
    assert ap.command_timeout_s == timeout_s
    assert b.param_requests.count("RC_OVERRIDE_TIME") == (1 if answer is not None else 3)
    assert b.param_requests.count("SYSID_MYGCS") == 1  # answered at once: not asked again
    # 0 is an alarm; no answer is said (a line on stderr, not an alarm)
    hits = [a for a in ap.alarms if "RC_OVERRIDE_TIME" in a]
    if answer is None:
        hits = [ln for ln in capsys.readouterr().err.splitlines() if "RC_OVERRIDE_TIME" in ln]
    if said is None:
        assert hits == []
    else:
        assert len(hits) == 1 and said in hits[0], hits


def test_a_held_up_loop_coasts_the_command_for_the_vessels_timeout():
    """The coast's hold (autopilot/process.py _hold_steps): the steps of the vessel's command
    timeout left after the last command sent; all of them for RC_OVERRIDE_TIME -1; none before
    the first command (the vessel is at its neutral)."""
    ap, _ = _run(duration_s=2.0, rc_override_time=-1.0, sysid_mygcs=245)
    t = ap._sent_t + 0.5
    assert ap._hold_steps(t) is None
    ap.source.override_time_s = 1.0
    assert ap._hold_steps(t) == round(0.5 / ap.Ts)  # 1 s from the last command, 0.5 s of it gone
    assert ap._hold_steps(ap._sent_t + 2.0) == 0  # timed out: neutral for the whole gap
    ap._sent_t = -math.inf
    assert ap._hold_steps(t) == 0


def test_rc_override_time_unknown_until_answered_is_the_default():
    sc = _scenario(command_profile="ardupilot")
    clock = SimClock(1000.0)
    ap = Autopilot.over_mavlink(sc, FakeBoat(clock, sc.hil, rc_override_time=7.0), "realtime", clock=clock)
    assert ap.command_timeout_s == 3.0  # nothing heard yet
    hil = Autopilot.over_mavlink(_scenario(command_profile="hil", watchdog_s=0.8), FakeBoat(clock, sc.hil), "realtime",
                                 clock=clock)
    assert hil.command_timeout_s == 0.8  # the contract's vessel: hil.watchdog_s


def test_sysid_not_read_with_the_hil_profile():
    ap, b = _run(duration_s=1.5, profile="hil")
    assert b.param_requests == []
    # and the boat is an ArduPilot one (FakeBoat's HEARTBEAT), which ignores HIL_ACTUATOR_CONTROLS:
    # said once, at the connect (vessel-check calls it BAD)
    said = [a for a in ap.alarms if "ignores the hil command profile's HIL_ACTUATOR_CONTROLS" in a]
    assert len(said) == 1 and said[0].startswith("vessel system 1 is ArduPilot"), ap.alarms


def test_arm_and_set_mode_are_sent_only_when_asked_and_reported():
    def ask(ap):
        ap.source.set_mode(MANUAL)
        ap.source.arm()

    ap, b = _run(duration_s=3.0, hil={"autopilot_system_id": 255}, armed=False, mode=HOLD, before=ask)
    assert ap.source.acks == [("mode MANUAL", 0), ("arming", 0)]
    assert b.armed and b.mode == MANUAL and _active(ap)
    ap2, b2 = _run(duration_s=1.5, hil={"autopilot_system_id": 255}, armed=False, mode=HOLD)
    assert not any(c[0] in (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_CMD_DO_SET_MODE) for c in b2.commands)
    ap3, _ = _run(duration_s=2.5, hil={"autopilot_system_id": 255}, answers=False, armed=False,
                  before=lambda ap: ap.source.arm())
    assert ("arming", None) in ap3.source.acks
    assert any(a == "arming (COMMAND_LONG COMPONENT_ARM_DISARM): no answer within 1 s" for a in ap3.alarms), ap3.alarms


# ---------------------------------------------------------------- the pure parts
def _hb(armed=True, mode=0, mav_type=mavlink2.MAV_TYPE_SURFACE_BOAT, comp=1):
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return VesselHeartbeat(1, comp, mav_type, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, base, mode, 4)


def test_vessel_watch_rules():
    w = VesselWatch(1, 1, "ardupilot", timeout_s=3.0)
    assert w.why_not(0.0) == "no vessel HEARTBEAT yet"
    assert w.heartbeat(0.0, _hb(armed=False, mode=HOLD)) == "vessel disarmed, HOLD (ARDUPILOTMEGA SURFACE_BOAT)"
    assert w.why_not(0.5) == "vessel disarmed"
    assert w.heartbeat(1.0, _hb(armed=True, mode=HOLD)) is not None
    assert w.why_not(1.5) == "vessel in HOLD: it ignores MANUAL_CONTROL"
    assert w.heartbeat(2.0, _hb(armed=True, mode=HOLD)) is None  # no change: no line
    w.heartbeat(3.0, _hb(mode=1))
    assert w.why_not(3.0) is None and w.why_not(6.0) is None
    assert w.why_not(6.01) == "no vessel HEARTBEAT for 3.0 s: armed state unknown"
    w.heartbeat(7.0, _hb(comp=191))  # another component of the system: not the vessel
    assert w.others == 1 and w.why_not(7.0).startswith("no vessel HEARTBEAT")
    hil = VesselWatch(1, 1, "hil")
    hil.heartbeat(None, _hb(mode=HOLD))  # lockstep's first, before the vessel's clock is known
    assert hil.why_not(50.0) is None and hil.t_last == 50.0


def test_stream_monitor_judges_after_a_window_and_reports_changes_once():
    m = StreamMonitor({"ATTITUDE": 50.0}, window_s=2.0, settle_s=1.0)
    m.start(0.0)
    for k in range(88):  # (arrivals before the checks that see them, as in the loop)
        m.arrival("ATTITUDE", k * 0.04)  # 25 Hz
    assert m.check(2.9) == []
    (change,) = m.check(3.5)
    assert change[2] and change[1].startswith("ATTITUDE at 25.0 Hz, needs 50 Hz")  # 50 in (1.5, 3.5]
    assert m.check(3.6) == []
    for k in range(200):
        m.arrival("ATTITUDE", 4.0 + k * 0.02)
    (back,) = m.check(7.99)  # 100 arrivals in (5.99, 7.99]
    assert not back[2] and back[1] == "ATTITUDE at 50.0 Hz again (needs 50 Hz)"


def test_command_queue_one_at_a_time_with_timeouts():
    q = CommandQueue(1.0)
    q.add("a", 511)
    q.add("b", 400)
    assert q.next(0.0).label == "a" and q.next(0.1) is None
    assert not q.ack(0.2, 400, 0)  # not the one in flight
    assert q.ack(0.2, 511, mavlink2.MAV_RESULT_IN_PROGRESS)  # waits on
    assert q.finished(1.1) == []
    (done,) = q.finished(1.3)
    assert done[0].label == "a" and done[1] is None
    assert q.next(1.3).label == "b" and q.ack(1.4, 400, 0)
    assert [(i.label, r) for i, r in q.finished(1.4)] == [("b", 0)] and q.idle


class _MemoryLink:
    """What a MavLink offers a state source, without a socket: the frames it is given kept."""

    wanted = None

    def __init__(self) -> None:
        from drivers.mav import new_mav

        self.mav = new_mav(245, 191)
        self.sent: list = []

    def send(self, f) -> None:
        self.sent.append(f)


def test_lockstep_source_takes_our_emulators_datagrams_exactly_and_asks_for_nothing():
    """Our emulator's traffic (all frames of a sample with one time_boot_ms, in one
    datagram): one sample a datagram, stamped with it, as the stamp-pairing assembler gave."""
    from autopilot.ports import MavlinkStateSource
    from drivers.mav import new_mav
    from drivers.mavlink_codec import VesselState, encode_gps, encode_heartbeat, encode_state, parse_stream
    from fakeboat import PSI

    link, tx = _MemoryLink(), new_mav(1, 1)
    src = MavlinkStateSource(link, SC.hil, None, "ardupilot")
    hb = mavlink2.MAV_MODE_FLAG_HIL_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | 1
    src.take(parse_stream(link.mav, encode_heartbeat(tx, 11, 8, hb))[0])
    for k in range(100):
        t_us = 20_000 * k
        st = VesselState(t_us, 24.588, 118.097, 0.0, 0.2 * k, 0.02 * k, PSI, 10.05, 0.0, 0.0, 0.0, 0.0, 3, 0.02)
        frames = ([encode_gps(tx, st)] if k % 5 == 0 else []) + encode_state(tx, st)
        est = src.take(parse_stream(link.mav, b"".join(frames))[0])
        assert est.time_usec == est.pos_time_usec == est.att_time_usec == t_us and est.fix_ok
        assert est.x_m == pytest.approx(0.2 * k, rel=1e-7) and est.pos_rx_s == t_us / 1e6
        src.service()
        assert src.watch.why_not(src.now()) is None
    assert all(parse_stream(new_mav(1, 1), f)[0][0].get_type() == "PARAM_REQUEST_READ" for f in link.sent)


def test_stream_monitor_tells_an_outage_from_a_slow_stream():
    """A 1-2 s silence of streams that came at their rates (a link outage, the vessel
    stopped) was advised as a rate setting: "LOCAL_POSITION_NED at 23.0 Hz, needs 50 Hz: set
    SRn_POSITION". The window's outage is left out of the rate; a stream that stops after
    coming at its rate is said to have stopped; one set slow (1 Hz, ArduPilot's default) is
    still advised, and one that never came too."""
    m = StreamMonitor({"ATTITUDE": 50.0, "LOCAL_POSITION_NED": 50.0, "GPS_RAW_INT": 10.0}, window_s=2.0, settle_s=1.0)
    m.start(0.0)
    said = []
    t = 0.0
    while t < 12.0:
        in_outage = 5.0 <= t < 6.5  # every stream silent 1.5 s
        stopped = t >= 9.0  # then the vessel stops for good
        if not in_outage and not stopped:
            m.arrival("ATTITUDE", t)
            m.arrival("LOCAL_POSITION_NED", t)
            if round(t / 0.02) % 5 == 0:
                m.arrival("GPS_RAW_INT", t)
        if round(t / 0.02) % 5 == 0:
            said += [(round(t, 2), text) for _, text, alarm in m.check(t) if alarm]
        t = round(t + 0.02, 6)
    assert not any("set SRn" in text or "MAV_CMD_SET_MESSAGE_INTERVAL" in text for _, text in said), said
    # what is said instead: each stream stopped, once in the outage (over STOPPED_S) and once at the end
    assert all("after it came at its rate: the vessel or the link stopped" in text for _, text in said), said
    for when in ((5.0, 6.5), (9.0, 12.0)):
        assert sorted(text.split(" for ")[0] for t_, text in said if when[0] <= t_ < when[1]) == [
            "no ATTITUDE", "no GPS_RAW_INT", "no LOCAL_POSITION_NED"], said
    # a stream set to 1 Hz, and one never sent: the advice as before
    s = StreamMonitor({"ATTITUDE": 50.0, "GPS_RAW_INT": 10.0}, window_s=2.0, settle_s=1.0)
    s.start(0.0)
    for k in range(6):
        s.arrival("ATTITUDE", float(k))
    out = {k: text for k, text, alarm in s.check(5.5) if alarm}
    assert out["stream:ATTITUDE"].startswith("ATTITUDE at ") and "set SRn_EXTRA1" in out["stream:ATTITUDE"]
    assert out["stream:GPS_RAW_INT"].startswith("no GPS_RAW_INT for 5.5 s (needs 10 Hz): set SRn_")


def test_a_companion_computer_of_the_vessels_system_is_not_the_vessel():
    """ArduPilot's system holds more than the autopilot: a companion computer (component
    191) relayed on the boat's endpoint, with ATTITUDE on its own boot clock 90 s behind.
    Taken as the vessel's, each of its frames looked like the vessel's clock going back (a
    reset): the fix thrown away at 10 Hz, failsafe and resume in turns, then neutral to the
    end. Only the vessel's component (hil.vessel_component_id) is read; the companion's
    frames are counted, nothing else."""
    from autopilot.ports import MavlinkStateSource
    from drivers.mav import new_mav
    from drivers.mavlink_codec import VesselState, encode_gps, encode_heartbeat, encode_state, parse_stream
    from fakeboat import PSI

    link, tx, companion = _MemoryLink(), new_mav(1, 1), new_mav(1, 191)
    src = MavlinkStateSource(link, SC.hil, None, "hil")
    hb = mavlink2.MAV_MODE_FLAG_HIL_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | 1
    src.take(parse_stream(link.mav, encode_heartbeat(tx, 11, 8, hb))[0])
    # the companion's own heartbeat says another vehicle type, disarmed: not the vessel's watch
    src.take(parse_stream(link.mav, encode_heartbeat(companion, 18, 8, 0))[0])
    assert src.watch.armed_value() == 1.0
    ests = []
    for k in range(100):
        t_us = 100_000_000 + 20_000 * k
        st = VesselState(t_us, 24.588, 118.097, 0.0, 0.2 * k, 0.02 * k, PSI, 10.05, 0.0, 0.0, 0.0, 0.0, 3, 0.02)
        frames = ([encode_gps(tx, st)] if k % 5 == 0 else []) + encode_state(tx, st)
        if k % 5 == 2:  # the companion's ATTITUDE, 90 s behind on its own clock, another heading
            other = st._replace(time_usec=t_us - 90_000_000, psi_rad=PSI + 1.0)
            frames += [f for f in encode_state(companion, other) if parse_stream(link.mav, f)[0][0].get_type() == "ATTITUDE"]
        est = src.take(parse_stream(link.mav, b"".join(frames))[0])
        assert est is not None and est.time_usec == t_us, k
        assert est.psi_rad == pytest.approx(PSI, abs=1e-6)
        ests.append(est)
    counts = src.counts()
    assert counts["asm_time_resets"] == 0 and counts["vessel_other_components"] == 20 + 1, counts


@pytest.mark.parametrize("moved", [(50.0, 5.0), (0.0, 0.0)])
def test_a_vessel_rebooted_elsewhere_has_its_local_frame_placed_again(moved):
    """ArduPilot sets its EKF origin at its first fix after it boots: a boat rebooted 50 m
    from where it started streams LOCAL_POSITION_NED about a new origin. Kept, the frame
    offset taken at the start put the ship 50 m from where it was, and the autopilot
    steered on it with no alarm. Its restart (boot clock gone back, 2 s of silence) places
    the frame again from its next fix (neutral until then), and an alarm says what moved;
    a boat rebooted with the same origin keeps its frame."""
    sc = _scenario(command_profile="ardupilot")
    clock = SimClock(1000.0)

    def silent(b):
        b.saved = dict(b.rates)
        b.rates = {m: 0.0 for m in b.rates}

    def reboot(b):  # the truth goes on along x = 10 s, y = s (s = clock - 1000); the boot clock restarts
        b.state = lambda t: (10.0 * (t - 1000.0), t - 1000.0, 10.0, 1.0)
        b.t_boot = clock.now()
        b.local_offset = moved  # its new origin: where it rebooted (s = 5), or where it always was
        b.rates = b.saved
        for m in b.rates:
            b._next[m] = clock.now()

    b = FakeBoat(clock, sc.hil, actions=[(1003.0, silent), (1005.0, reboot)])
    ap = Autopilot.over_mavlink(sc, b, "realtime", clock=clock)
    ap.run(9.0)
    after = [r for r in ap.rows if r[COL["failsafe"]] == 0.0 and r[COL["stamp_us"]] < 50e6]  # the new boot clock
    assert len(after) > 100, len(after)
    for r in after:  # the estimate is the truth (to 10 m/s over the position's age), not 50 m off
        s = r[COL["stamp_us"]] / 1e6 + 5.0
        assert math.hypot(r[COL["x"]] - 10.0 * s, r[COL["y"]] - s) <= 10.05 * 0.021 + 0.05, (r[COL["x"]], s)
    said = [a for a in ap.alarms if "local frame" in a]
    assert any(a.startswith("vessel restarted: neutral until its local frame is placed again") for a in said), said
    if moved != (0.0, 0.0):
        assert any("placed again from its fix after its restart: its origin moved 50." in a for a in said), said
    else:
        assert any("checked against its fix after its restart: the same origin" in a for a in said), said


def test_a_refused_value_is_named():
    """A NaN yaw, an absurd position: refused (never used), and the alarm said only
    "no fresh ATTITUDE for 0.5 s" when the failsafe came, the refused frames left in a
    counter. The refusal itself is said, naming the message, the field and its value."""
    from autopilot.ports import MavlinkStateSource
    from drivers.mav import new_mav
    from drivers.mavlink_codec import parse_stream

    link, tx = _MemoryLink(), new_mav(1, 1)
    src = MavlinkStateSource(link, SC.hil, None, "hil")
    for frame in (pack(tx, mavlink2.MAVLink_attitude_message(1000, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0)),
                  pack(tx, mavlink2.MAVLink_local_position_ned_message(1000, 3e9, 0.0, 0.0, 1.0, 0.0, 0.0))):
        assert src.take(parse_stream(link.mav, frame)[0]) is None  # a datagram each: said for each
    said = [(key, text, alarm) for key, text, alarm in src.service() if key == "state_rejected"]
    assert said[0] == ("state_rejected", "vessel's ATTITUDE yaw nan (limit 3.1416) refused (1 message(s) refused so far)",
                       True), said
    assert said[1][1].startswith("vessel's LOCAL_POSITION_NED x 3000000000.0 (limit "), said
    assert src.counts()["asm_rejected"] == 2


def test_a_first_sample_kept_away_by_refused_values_says_why():
    """A start spinning at 1e6 rad/s passed the schema; its ATTITUDE was refused (yawspeed
    beyond the limit), and the autopilot timed out saying only "no ATTITUDE ... within 10 s"
    while the vessel was sending it at 50 Hz. The timeout now names the refusal."""
    from autopilot.ports import MavlinkStateSource
    from drivers.mav import new_mav
    from drivers.mavlink_codec import parse_stream

    link, tx = _MemoryLink(), new_mav(1, 1)
    src = MavlinkStateSource(link, SC.hil, None, "hil")
    for k in range(3):
        frames = [pack(tx, mavlink2.MAVLink_attitude_message(20 * k, 0.0, 0.0, 0.1, 0.0, 0.0, 1e6)),
                  pack(tx, mavlink2.MAVLink_local_position_ned_message(20 * k, 1.0, 2.0, 0.0, 1.0, 0.0, 0.0))]
        assert src.take(parse_stream(link.mav, b"".join(frames))[0]) is None
    assert src.missing() == ("no ATTITUDE (3 message(s) refused for a value out of range, the last: ATTITUDE "
                             "yawspeed 1000000.0 (limit 5))")
