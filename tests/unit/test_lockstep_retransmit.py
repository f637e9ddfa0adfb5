"""Lockstep as a reliable request and answer over a lossy link, without sockets,
on a simulated clock (README "Impairment").

The vessel (plant_emulator/emulator.py) re-sends the state of a step it got no
answer for, the same bytes, after a retransmit timeout that follows the
measured answer latency and doubles at each re-send; answers naming another
state are ignored. The autopilot (autopilot/process.py) answers a repeat of
the state it answered again with the same command (no step, no row), ignores
older ones and refuses a stamp beyond the next step. Either side's history is
then the clean run's, bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.process import Autopilot
from drivers.mav import new_mav
from drivers.mavlink_codec import HilCommand, StateAssembler, encode_gps, encode_hil_actuator_controls, parse_stream
from drivers.tlog import split_frames
from plant_emulator.emulator import RTO_MAX_S, RTO_MIN_S, Emulator, LockstepStall, retransmit_timeout
from shipbase.clock import SimClock
from shipbase.config import load_scenario

from conftest import scenario_path

SC = load_scenario(scenario_path("paper_line"))
TS = SC.control_period_s
N = 60  # steps of each run (1.2 s: a heartbeat in the middle)


def _ap_mav():
    return new_mav(SC.hil.autopilot_system_id, SC.hil.autopilot_component_id)


def _local_stamp(datagram: bytes):
    """The LOCAL_POSITION_NED stamp (ms) of a vessel datagram, None if it has none."""
    msgs, _ = parse_stream(new_mav(255, 0), datagram)
    for m in msgs:
        if m.get_type() == "LOCAL_POSITION_NED":
            return m.time_boot_ms
    return None


# ---------------------------------------------------------------- the timeout
def test_retransmit_timeout_is_four_medians_clamped():
    assert retransmit_timeout([]) == RTO_MAX_S  # nothing measured yet: the old fixed period
    assert retransmit_timeout([0.010, 0.001, 0.002]) == pytest.approx(4 * 0.002)
    assert retransmit_timeout([0.001, 0.003]) == pytest.approx(4 * 0.002)  # even: the middle two
    assert retransmit_timeout([1e-4] * 5) == RTO_MIN_S
    assert retransmit_timeout([0.5] * 5) == RTO_MAX_S
    # one slow answer among fast ones does not move it (a median, not a mean)
    assert retransmit_timeout([0.001] * 31 + [2.0]) == pytest.approx(RTO_MIN_S)


# ---------------------------------------------------------------- the vessel side
class AutopilotScript:
    """The vessel's link: the autopilot answers each state datagram ``latency``
    after it was sent (simulated clock), thrust and steer a function of the stamp;
    ``lose(k, copy)`` says whether the copy-th datagram of step k (or its
    answer) is lost; ``extra(k)`` answers to deliver before step k's (stale ones)."""

    def __init__(self, clock, latency=0.001, lose=lambda k, copy: False, extra=lambda k: ()):
        self.clock = clock
        self.mav = new_mav(SC.hil.vessel_system_id, SC.hil.vessel_component_id)
        self.sent: list[tuple[float, bytes]] = []
        self.rx_frames = self.bad_frames = 0
        self.latency, self.lose, self.extra = latency, lose, extra
        self.copies: dict[int, int] = {}
        self.state_sends: dict[int, list[tuple[float, bytes]]] = {}
        self.due: list[tuple[float, bytes]] = []
        self._ap = _ap_mav()
        self._parser = new_mav(255, 0)

    def send(self, frame: bytes) -> None:
        now = self.clock.now()
        frame = bytes(frame)
        self.sent.append((now, frame))
        ms = _local_stamp(frame)
        if ms is None or ms >= N * TS * 1000 - 0.5:  # not a state, or the one after the last step
            return
        k = int(round(ms / 1000 / TS))
        copy = self.copies.get(k, 0)
        self.copies[k] = copy + 1
        self.state_sends.setdefault(k, []).append((now, frame))
        if self.lose(k, copy):
            return
        stamp = ms * 1000
        for old in self.extra(k):
            self.due.append((now + self.latency / 2, encode_hil_actuator_controls(
                self._ap, HilCommand(int(round(old * TS * 1e6)), -0.5, 0.5))))
        self.due.append((now + self.latency, encode_hil_actuator_controls(
            self._ap, HilCommand(stamp, math.sin(k / 7.0) * 0.8, math.cos(k / 5.0) * 0.5))))

    def fileno(self):
        return None

    def poll(self, timeout_s: float = 0.0, spin_s: float = 0.0):
        now = self.clock.now()
        ready = [d for d in self.due if d[0] <= now]
        if not ready:
            nxt = min((d[0] for d in self.due), default=math.inf)
            self.clock.advance_to(min(now + max(timeout_s, 1e-5), nxt))
            ready = [d for d in self.due if d[0] <= self.clock.now()]
        self.due = [d for d in self.due if d not in ready]
        msgs = []
        for _, data in sorted(ready, key=lambda d: d[0]):
            m, _ = parse_stream(self._parser, data)
            msgs += m
        return msgs

    def stats(self):
        return {}


def _emulate(**script):
    clock = SimClock()
    link = AutopilotScript(clock, **script)
    emu = Emulator(SC, link, "lockstep", clock=clock)
    emu.run(N * TS)
    return emu, link, clock


def test_a_lost_state_or_answer_is_re_sent_the_same_bytes_and_the_run_is_the_clean_run():
    clean, _, _ = _emulate()
    # every 4th step's first datagram (or its answer) lost, every 9th step's first three
    lost = lambda k, copy: (k % 4 == 3 and copy == 0) or (k % 9 == 5 and copy < 3)  # noqa: E731
    emu, link, _ = _emulate(lose=lost)
    a, b = clean.history(), emu.history()
    assert set(a) == set(b) and len(a["stamp_us"]) == N
    for col in a:
        np.testing.assert_array_equal(a[col], b[col], err_msg=col)  # bit for bit
    def first_through(k):  # the copy of step k that gets through
        return next(c for c in range(10) if not lost(k, c))

    n_lost = sum(first_through(k) for k in range(N))
    assert n_lost == 13 + 7 * 3  # 15 steps with k % 4 == 3, two of them (23, 59) among the 7 that lose three
    assert emu.retransmits == n_lost and emu.commands.retransmits == n_lost
    assert emu.commands.counts()["lockstep_retransmits"] == n_lost
    assert sorted(link.state_sends) == list(range(N))
    for k, sends in link.state_sends.items():
        assert len(sends) == 1 + first_through(k), k
        assert len({frame for _, frame in sends}) == 1, k  # the same bytes each time: the noise drawn once


def test_the_timeout_follows_the_answer_latency_and_backs_off():
    lost = lambda k, copy: k == 40 and copy < 4  # noqa: E731
    emu, link, _ = _emulate(latency=0.003, lose=lost)
    # 4 x the median latency (3 ms, on the simulated clock) once measured
    assert emu.rto_s == pytest.approx(4 * 0.003, rel=0.05)
    times = [t for t, _ in link.state_sends[40]]
    gaps = np.diff(times)
    assert len(times) == 5
    # the first re-send one timeout after the first send, then doubling each time
    np.testing.assert_allclose(gaps, [0.012, 0.024, 0.048, 0.096], rtol=0.05, atol=2e-4)
    # and capped at RTO_MAX_S
    emu2, link2, _ = _emulate(latency=0.04, lose=lambda k, copy: k == 40 and copy < 5)
    gaps2 = np.diff([t for t, _ in link2.state_sends[40]])
    assert gaps2.max() == pytest.approx(RTO_MAX_S, abs=2e-3) and gaps2[0] == pytest.approx(emu2.rto_s, abs=2e-3)


def test_answers_to_other_states_are_ignored():
    clean, _, _ = _emulate()
    # before each 3rd step's answer, a repeated (k - 1) and a late (k - 2) answer with other values
    emu, _, _ = _emulate(extra=lambda k: (k - 1, k - 2) if k % 3 == 2 and k >= 2 else ())
    a, b = clean.history(), emu.history()
    for col in a:
        np.testing.assert_array_equal(a[col], b[col], err_msg=col)
    assert emu.commands.answers_other == 2 * len([k for k in range(2, N) if k % 3 == 2])


def test_an_outage_shorter_than_the_timeout_pauses_and_a_longer_one_stalls():
    clean, _, _ = _emulate()
    # step 30: nothing gets through for 2 s (simulated), then it does
    t_out = {}

    def pause(k, copy):
        if k != 30:
            return False
        now = clock_ref[0].now()
        t_out.setdefault("start", now)
        return now - t_out["start"] < 2.0

    clock_ref = [None]
    clock = SimClock()
    clock_ref[0] = clock
    link = AutopilotScript(clock, lose=pause)
    emu = Emulator(SC, link, "lockstep", clock=clock)
    emu.run(N * TS)
    for col in clean.history():
        np.testing.assert_array_equal(clean.history()[col], emu.history()[col], err_msg=col)
    sends = link.state_sends[30]
    assert sends[-1][0] - sends[0][0] == pytest.approx(2.0, abs=RTO_MAX_S + 0.01)
    assert max(np.diff([t for t, _ in sends])) <= RTO_MAX_S + 1e-4  # never longer than 0.2 s apart (+ a poll)
    # the heartbeat (and the fix) went out again meanwhile, each second: a restarted autopilot finds the vessel
    hb = [t for t, f in link.sent if sends[0][0] < t < sends[-1][0] and b"\xfd\x09" in f[:2] and _local_stamp(f) is None]
    assert len(hb) >= 1
    # longer than hil.lockstep_timeout_s: the one-line stall
    clock = SimClock()
    link = AutopilotScript(clock, lose=lambda k, copy: k >= 10)
    emu = Emulator(SC, link, "lockstep", clock=clock)
    with pytest.raises(LockstepStall, match=r"^lockstep: no command answering t = 0.200 s within 5 s$"):
        emu.run(N * TS)


# ---------------------------------------------------------------- the autopilot side
def _vessel_datagrams():
    """The vessel's state datagrams of a clean lockstep run (N steps and the one after)."""
    emu, link, _ = _emulate()
    out = {}
    for _, frame in link.sent:
        ms = _local_stamp(frame)
        if ms is not None:
            out.setdefault(int(round(ms / 1000 / TS)), frame)
    others = [f for _, f in link.sent if _local_stamp(f) is None]
    return out, others


DATAGRAMS, _OTHERS = None, None


def _datagrams():
    global DATAGRAMS, _OTHERS
    if DATAGRAMS is None:
        DATAGRAMS, _OTHERS = _vessel_datagrams()
    return DATAGRAMS


class VesselScript:
    """The autopilot's link: the vessel's datagrams of a clean run, step k+1's
    sent when step k's answer comes. ``after(k)``: datagrams delivered after step
    k's answer and before step k+1's state (repeats, old ones, forgeries);
    ``drop(k)``: step k's first answer is lost (the vessel re-sends the state)."""

    def __init__(self, clock, after=lambda k: (), drop=lambda k: False, half=lambda k: False, first=None,
                 half_type="LOCAL_POSITION_NED", paused=lambda k: ()):
        self.clock = clock
        self.mav = _ap_mav()
        self.wanted = None
        self.rx_frames = self.bad_frames = 0
        self.dg = _datagrams()
        self.after, self.drop, self.half, self.half_type = after, drop, half, half_type
        self.paused = paused  # paused(k): what a vessel paused for a second sends before re-sending step k
        self.queue: list[bytes] = list(first) if first is not None else [self.dg[0]]
        self.answers: list[tuple[int, float, float]] = []  # (stamp, thrust, steer) of every command
        self.k = 0
        self.dropped: set[int] = set()
        self._parser = new_mav(255, 0)

    def send(self, frame: bytes) -> None:
        msgs, _ = parse_stream(self._parser, bytes(frame))
        for m in msgs:
            if m.get_type() != "HIL_ACTUATOR_CONTROLS":
                continue
            self.answers.append((m.time_usec, m.controls[0], m.controls[1]))
            k = int(round(m.time_usec / 1e6 / TS))
            if k != self.k:
                continue  # an answer to another state: the vessel ignores it
            if self.drop(k) and k not in self.dropped:
                self.dropped.add(k)
                self.queue += list(self.paused(k))
                self.queue.append(self.dg[k])  # lost: the vessel re-sends the state
                continue
            self.queue += list(self.after(k))
            self.k = k + 1
            if self.k in self.dg:
                if self.half(self.k):  # a frame of it corrupted (its position): half a state, then the re-send
                    self.queue.append(_without(self.dg[self.k], self.half_type))
                self.queue.append(self.dg[self.k])

    def fileno(self):
        return None

    def poll(self, timeout_s: float = 0.0, spin_s: float = 0.0):
        if not self.queue:
            self.clock.sleep(max(timeout_s, 1e-5))
            return []
        data = self.queue.pop(0)
        self.clock.sleep(1e-5)
        msgs, _ = parse_stream(self._parser, data)
        return msgs

    def take_events(self):
        return []


def _without(datagram: bytes, mtype: str) -> bytes:
    """The datagram without its frame of type ``mtype``."""
    frames = split_frames(datagram)
    keep = [f for f in frames if parse_stream(new_mav(255, 0), f)[0][0].get_type() != mtype]
    assert len(keep) == len(frames) - 1
    return b"".join(keep)


def _pilot(**script):
    clock = SimClock()
    link = VesselScript(clock, **script)
    ap = Autopilot.over_mavlink(SC, link, "lockstep", clock=clock)
    ap.run(N * TS)
    return ap, link


def _first_answers(link):
    out = {}
    for stamp, th, st in link.answers:
        out.setdefault(stamp, (th, st))
    return out


def _forged_ahead(k: int, ahead_s: float) -> bytes:
    mav = new_mav(SC.hil.vessel_system_id, SC.hil.vessel_component_id)
    ms = int(round((k * TS + ahead_s) * 1000))
    return (mav.local_position_ned_encode(ms, 500.0, 500.0, 0.0, 0.0, 0.0, 0.0).pack(mav)
            + mav.attitude_encode(ms, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0).pack(mav))


# the link's counters (more frames came), the step's CPU time, and the heartbeat's age: a repeated
# datagram's heartbeat is one more heartbeat heard (no stamp tells it from a new one)
LINK_COLUMNS = {"n_rx_frames", "n_bad_frames", "compute_us", "age_heartbeat_ms"}


def _same_rows(a, b):
    ha, hb = a.history(), b.history()
    assert len(ha["t"]) == len(hb["t"]) == N
    for col in ha:
        if col not in LINK_COLUMNS:
            np.testing.assert_array_equal(ha[col], hb[col], err_msg=col)


def test_a_repeat_of_the_state_answered_is_answered_again_with_the_same_command():
    clean, clink = _pilot()
    # after each 5th step's answer its state comes again (a duplicate, or the vessel missed the answer)
    ap, link = _pilot(after=lambda k: (link_dg()[k],) if k % 5 == 0 else ())
    _same_rows(clean, ap)
    n = len([k for k in range(N) if k % 5 == 0])
    assert ap.reanswers == n and ap.counters()["lockstep_reanswers"] == n
    assert ap.tx_commands == clean.tx_commands == N  # a re-answer is not a step
    # the re-answer is the answer: the same stamp and the same values, bit for bit
    by_stamp: dict[int, set] = {}
    for stamp, th, st in link.answers:
        by_stamp.setdefault(stamp, set()).add((th, st))
    assert all(len(v) == 1 for v in by_stamp.values())
    assert _first_answers(link) == _first_answers(clink)


def link_dg():
    return _datagrams()


def test_a_lost_answer_is_recovered_by_the_re_sent_state():
    clean, clink = _pilot()
    ap, link = _pilot(drop=lambda k: k % 7 == 3)
    _same_rows(clean, ap)
    assert ap.reanswers == len(link.dropped) == len([k for k in range(N) if k % 7 == 3])
    assert _first_answers(link) == _first_answers(clink)


def test_older_states_are_ignored_and_counted():
    clean, _ = _pilot()
    ap, link = _pilot(after=lambda k: (link_dg()[k - 2], link_dg()[k - 1]) if k % 6 == 4 else ())
    _same_rows(clean, ap)
    assert ap.reanswers == 0
    assert ap.stale_ignored >= 1 and ap.counters()["lockstep_stale_ignored"] == ap.stale_ignored


def test_a_stamp_beyond_the_next_step_is_refused_and_alarmed():
    clean, _ = _pilot()
    ap, link = _pilot(after=lambda k: (_forged_ahead(k, 5.0),) if k in (10, 11, 30) else ())
    _same_rows(clean, ap)  # never used: the true states after it are taken as before
    assert ap.source.asm.ahead == 6  # position and attitude of each of the three
    alarms = [a for a in ap.alarms if "beyond the next lockstep step" in a]
    # at most one a second of the loop's clock per kind (the scripted vessel answers in microseconds)
    assert len(alarms) == 1 and ap.alarms_suppressed >= 1
    assert ap.counters()["stamps_ahead_refused"] == 6


def test_the_last_answer_lost_is_answered_again_before_the_autopilot_ends():
    clean, _ = _pilot()
    ap, link = _pilot(drop=lambda k: k == N - 1)
    _same_rows(clean, ap)
    assert ap.reanswers == 1 and link.k == N  # the vessel got the last answer


def test_half_a_state_is_never_stepped_on():
    """A corrupted frame drops out of its datagram (MAVLink's CRC): the attitude of step k
    with the position of step k - 1 is no state; the autopilot waits for the re-send."""
    clean, clink = _pilot()
    ap, link = _pilot(half=lambda k: k % 8 == 4)
    _same_rows(clean, ap)
    assert _first_answers(link) == _first_answers(clink)
    assert ap.tx_commands == N and ap.reanswers == 0


def test_a_state_without_its_fix_is_never_stepped_on():
    """Every 5th step's datagram leads with GPS_RAW_INT: that frame alone corrupted leaves
    a whole position and attitude, but stepped on, the filter misses a fix the clean run
    fuses (a live impaired run differed so in age_fix_ms); the autopilot waits for the
    re-send, whose fix completes the state."""
    clean, clink = _pilot()
    ap, link = _pilot(half=lambda k: k % 10 == 5, half_type="GPS_RAW_INT")
    _same_rows(clean, ap)
    assert _first_answers(link) == _first_answers(clink)
    assert ap.tx_commands == N and ap.reanswers == 0


def test_a_repeated_fix_does_not_refresh_it_on_the_vessel_s_clock():
    """Lockstep's assembler (no clock: the vessel's stamps): GPS_RAW_INT again, the same frame
    (a duplicated or re-sent datagram) or an older one, leaves the fix's arrival where it was;
    and so does a new frame of the same time (another sequence number: a paused vessel's last
    fix sent again), which is the same fix."""
    est0 = _datagrams()
    asm = StateAssembler(source_system=SC.hil.vessel_system_id)
    parser = new_mav(255, 0)
    for k in (0, 1, 2, 3, 4, 5):
        for m in parse_stream(parser, est0[k])[0]:
            asm.update(m)
    fix_rx = asm.estimate().fix_rx_s
    assert fix_rx == pytest.approx(5 * TS)  # step 5's fix (GNSS every 5th step)
    for m in parse_stream(parser, est0[5])[0] + parse_stream(parser, est0[0])[0]:  # step 5 again, step 0's
        asm.update(m)
    for m in parse_stream(parser, est0[6])[0]:
        asm.update(m)
    assert asm.estimate().fix_rx_s == pytest.approx(fix_rx)  # still step 5's arrival
    vessel = new_mav(SC.hil.vessel_system_id, SC.hil.vessel_component_id)
    gps = [m for m in parse_stream(parser, est0[5])[0] if m.get_type() == "GPS_RAW_INT"][0]
    again = vessel.gps_raw_int_encode(gps.time_usec, gps.fix_type, gps.lat, gps.lon, gps.alt, gps.eph, gps.epv,
                                      gps.vel, gps.cog, gps.satellites_visible).pack(vessel)
    for m in parse_stream(parser, again)[0] + parse_stream(parser, est0[7])[0]:
        asm.update(m)
    assert asm.estimate().fix_rx_s == pytest.approx(fix_rx)  # a new frame of the same fix: step 5's arrival


def _fix_packed_again(k: int) -> bytes:
    """The fix of step k in a new frame (another sequence number), as a paused vessel re-sends it."""
    gps = [m for m in parse_stream(new_mav(255, 0), _datagrams()[k])[0] if m.get_type() == "GPS_RAW_INT"][0]
    vessel = new_mav(SC.hil.vessel_system_id, SC.hil.vessel_component_id)
    vessel.seq = (gps.get_seq() + 77) % 256
    return vessel.gps_raw_int_encode(gps.time_usec, gps.fix_type, gps.lat, gps.lon, gps.alt, gps.eph, gps.epv,
                                     gps.vel, gps.cog, gps.satellites_visible).pack(vessel)


def test_a_paused_vessel_s_last_fix_sent_again_is_no_new_fix():
    """A vessel that waited a second for an answer sends its heartbeat and its last fix (a new
    frame of the same fix) before the state it re-sends. When that state was answered and is no
    fix step, the fix must not take the next state's arrival: a CI run under load had the fix
    of step 290 aged 0 at step 293 (its arrival taken as 293's), where the clean run had 60 ms."""
    clean, clink = _pilot()
    ap, link = _pilot(drop=lambda k: k % 5 == 2, paused=lambda k: (_fix_packed_again(k - k % 5),))
    _same_rows(clean, ap)
    assert _first_answers(link) == _first_answers(clink)
    assert ap.reanswers == len(link.dropped) == len(range(2, N, 5))


def test_a_fix_after_the_state_it_belongs_to_still_starts_the_autopilot():
    """A paused vessel (waiting for a restarted autopilot) re-sends one state and, each second,
    its heartbeat and last fix: when the fix comes after the state (the first lost, or
    reordered), no new sample follows (the re-sends repeat the state), yet the autopilot
    starts on the state as it stands with the fix."""
    dg0 = _datagrams()[0]
    gps = [f for f in split_frames(dg0) if parse_stream(new_mav(255, 0), f)[0][0].get_type() == "GPS_RAW_INT"]
    clean, clink = _pilot()
    ap, link = _pilot(first=[_without(dg0, "GPS_RAW_INT"), gps[0], dg0, dg0])
    assert len(ap.history()["t"]) == N and ap.tx_commands == N
    assert _first_answers(link) == _first_answers(clink)
