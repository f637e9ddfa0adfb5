"""Lockstep's shorter critical paths (issue 11) change no number: the work
moved off them (made ahead while the peer computes, or done after the send)
gives the same bits as the work done in place.

* the navigation EKF's measurement-free update (H P, S, K, P+) made with the
  prior by ``predict_ahead``, over group changes, rejections and the dense
  (accelerometer) rows, and actually used on the usual step;
* ``AutopilotCore.command`` then ``finish`` is ``step``, and ``command``
  leaves the state it is given as it was;
* the emulator's sensor noise drawn in blocks is the per-sample draws' stream;
* the emulator's row of a step, appended once the next state is out, holds
  that step's values (its sensor columns are the state it sent for it).
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.controller import Measured
from autopilot.core import AutopilotCore
from autopilot.navfilter import NavEkf, NavMeasurement, NavNoise
from drivers.mav import new_mav
from drivers.mavlink_codec import HilCommand, encode_hil_actuator_controls, parse_stream
from plant_emulator.emulator import Emulator
from plant_emulator.sensors import NoiseBlocks
from shipbase.clock import SimClock
from shipbase.config import load_scenario
from shipbase.sensor_profiles import get_profile

from conftest import scenario_path

SC = load_scenario(scenario_path("paper_line"))


def test_noise_blocks_are_the_per_sample_draws():
    """Blocks of 7 samples (56 normals) handed out 8 at a time, refilled at odd
    moments: the same floats, in the same order, as one draw of 8 per sample."""
    blocks = NoiseBlocks(np.random.default_rng([5, 1]), samples=7)
    ref = np.random.default_rng([5, 1])
    for k in range(300):
        if k % 3 == 0:
            blocks.refill()  # the emulator's, while the autopilot computes: never skips a value
        assert blocks.take() == ref.standard_normal(8).tolist()


def _ekf():
    return NavEkf.from_vessel(SC.vessel, NavNoise.from_profile(get_profile("rtk-ins")), SC.control_period_s)


def test_ekf_update_made_ahead_is_the_steps_own_and_is_used():
    """Two filters over the same 600 measurements, one stepping alone, one with
    predict_ahead before each step (as the lockstep autopilot does): the same
    state, covariance and output to the bit, through a heading dropout (other
    groups: the update made ahead is not theirs), a position jump (rejected: a
    subset is fused), a spell with the accelerations (dense rows) and a
    frozen yaw rate; the update made ahead is used on the usual steps."""
    a_f, b_f = _ekf(), _ekf()
    prof = get_profile("rtk-ins")
    sig = np.array([prof.pos_sigma_m, prof.pos_sigma_m, prof.heading_sigma_rad, prof.vel_sigma_m_s,
                    prof.vel_sigma_m_s, prof.yaw_rate_sigma_rad_s, prof.accel_sigma_m_s2, prof.accel_sigma_m_s2])
    rng = np.random.default_rng(11)
    z0 = NavMeasurement(0.0, 0.0, 0.0, 5.0, 0.0, 0.0)
    a = b = a_f.initial(z0)
    used = 0
    for k in range(600):
        n = rng.normal(size=8) * sig  # a ship at 5 m/s due north, measured with the profile's noise
        x = 5.0 * 0.02 * k + n[0] + (30.0 if 300 <= k < 303 else 0.0)
        z = NavMeasurement(x, n[1], n[2], 5.0 + n[3], n[4], 0.0 if 400 <= k < 430 else n[5],  # frozen yaw rate
                           *((n[6], n[7]) if 200 <= k < 260 else (None, None)))  # fmt: skip
        if 100 <= k < 110:
            z = z._replace(psi=None)
        tau = (SC.vessel.d11_kg_s * 5.0, 0.0)
        a, out_a = a_f.step(a, z, *tau)
        b_f.predict_ahead(b, *tau)
        ahead = b_f._ahead[0]
        b, out_b = b_f.step(b, z, *tau)
        assert a.xs == b.xs and np.array_equal(a.P, b.P) and repr(out_a) == repr(out_b), k
        assert a.adapt == b.adapt and a.monitors == b.monitors and a.drift == b.drift, k
        if ahead[5] is not None and ahead[5][4] is not None and b.P is ahead[5][5]:
            used += 1  # the step's covariance is the one made ahead
    assert a.monitors[0].rejections >= 3
    assert used >= 0.9 * 600  # not the steps after a change of groups, nor those with a rejection


def test_core_command_then_finish_is_step():
    """The autopilot sends ``command``'s thrust and steer, then ``finish``es the
    step: over 500 closed-loop steps with the EKF (rtk-ins) the same commands
    and core states as ``step``; ``command`` twice on one state gives the same."""
    core_a = AutopilotCore.from_scenario(SC, "nftsmc", sensors="rtk-ins")
    core_b = AutopilotCore.from_scenario(SC, "nftsmc", sensors="rtk-ins")
    ca, cb = core_a.initial(), core_b.initial()
    rng = np.random.default_rng(2)
    ref0 = core_a.traj.sample(0.0)
    x, y, psi, u = ref0.x + 3.0, ref0.y - 2.0, math.atan2(ref0.dy, ref0.dx), 4.0
    for k in range(500):
        t = k * SC.control_period_s
        n = rng.normal(size=6) * 0.02
        meas = Measured(x + n[0], y + n[1], psi + 0.1 * n[2], u + n[3], 0.1 * n[4], 0.01 * n[5])
        ca, out_a = core_a.step(ca, meas, t)
        pre = core_b.command(cb, meas, t)
        if k % 50 == 0:  # the same state commanded again: nothing in it was changed
            core_b.filter._ahead[0] = None
            again = core_b.command(cb, meas, t)
            assert again[:2] == pre[:2]
        cb, out_b = core_b.finish(cb, pre, t)
        assert (pre[0], pre[1]) == (out_a.thrust_N, out_a.steer), k
        assert repr(ca) == repr(cb) and repr(out_a) == repr(out_b), k
        # a crude vessel so the loop is closed: the speed follows the thrust, the heading the steer
        u += 0.02 * (out_a.thrust_N / 2e5 - 0.1 * u)
        psi += 0.02 * 0.01 * max(-1.0, min(1.0, out_a.steer))
        x += 0.02 * u * math.cos(psi)
        y += 0.02 * u * math.sin(psi)
    assert ca.filt is not None and ca.filt.k == 499


class _AnsweringLink:
    """The vessel's end of a lockstep link on a simulated clock: every state
    datagram sent is answered at once with a command naming its stamp."""

    def __init__(self, clock: SimClock, steps: int):
        self.clock = clock
        self.mav = new_mav(SC.hil.vessel_system_id, SC.hil.vessel_component_id)
        self.ap = new_mav(SC.hil.autopilot_system_id, SC.hil.autopilot_component_id)
        self.parser = new_mav(255, 0)
        self.sent: list[bytes] = []
        self.states: list = []  # the LOCAL_POSITION_NED of each state datagram answered
        self.rx_frames = self.bad_frames = 0
        self._answered = 0
        self.steps = steps

    def send(self, frame: bytes) -> None:
        self.sent.append(bytes(frame))

    def fileno(self):
        return None

    def stats(self):
        return {}

    def poll(self, timeout_s: float = 0.0, spin_s: float = 0.0):
        self.clock.sleep(max(timeout_s, 1e-4))
        out = []
        while self._answered < len(self.sent):
            msgs, _ = parse_stream(self.parser, self.sent[self._answered])
            self._answered += 1
            for m in msgs:
                if m.get_type() == "LOCAL_POSITION_NED":
                    self.states.append(m)
                    k = len(self.states) - 1
                    cmd = encode_hil_actuator_controls(self.ap, HilCommand(m.time_boot_ms * 1000, 0.4, 0.05 * (k % 7 - 3) / 3))
                    out += parse_stream(new_mav(255, 0), cmd)[0]
        return out


def test_emulator_row_appended_late_holds_its_steps_values():
    """Each step's row goes into the history after the next state is sent: its
    stamp, its sensor columns (the state it sent for that step, float32 on the
    wire) and its command are that step's, one row a step, none lost at the end."""
    clock = SimClock()
    link = _AnsweringLink(clock, 150)
    emu = Emulator(SC, link, "lockstep", clock=clock)
    emu.run(3.0)
    h = emu.history()
    n = int(round(3.0 / SC.control_period_s))
    parser = new_mav(255, 0)
    states = [m for d in link.sent for m in parse_stream(parser, d)[0] if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(h["stamp_us"]) == n and len(states) == n + 1  # and the state after the last step
    assert (np.diff(h["stamp_us"]) == round(SC.control_period_s * 1e6)).all()
    assert np.array_equal(np.array([m.time_boot_ms for m in states[:n]]) * 1000, h["stamp_us"])
    xs = np.array([m.x for m in states[:n]], dtype=np.float32)
    assert np.array_equal(h["sens_x"].astype(np.float32), xs)
    assert (xs[1:] != xs[:-1]).all()  # every step's differs from the next's: a row one step off would show
    steer = np.float32([0.05 * (k % 7 - 3) / 3 for k in range(n)])
    assert np.array_equal(h["cmd_steer"].astype(np.float32), steer)


def test_command_values_are_the_command_messages():
    """The hot path's HIL_ACTUATOR_CONTROLS pack and unpack without a HilCommand:
    the same bytes as ``encode_hil_actuator_controls`` (pymavlink's, tested there),
    the same values back as ``decode_hil_actuator_controls``, NaN refused."""
    import pytest

    from drivers.frames import decode_datagram
    from drivers.mavlink_codec import decode_hil_actuator_controls, encode_hil_actuator_values, hil_actuator_values

    rng = np.random.default_rng(4)
    tx_a, tx_b, rx = new_mav(245, 190), new_mav(245, 190), new_mav(1, 1)
    for k in range(200):
        t, th, st = int(rng.integers(0, 2**40)), float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1))
        armed, flags = bool(k % 3), int(k % 2)
        a = encode_hil_actuator_controls(tx_a, HilCommand(t, th, st, armed), flags)
        b = encode_hil_actuator_values(tx_b, t, th, st, flags, armed)
        assert a == b
        (rec,), bad, _ = decode_datagram(rx, b)
        c = decode_hil_actuator_controls(rec)
        assert hil_actuator_values(rec) == (c.time_usec, c.thrust, c.steer) == (
            (t, np.float32(th), np.float32(st)) if armed else (t, 0.0, 0.0))
        slow = parse_stream(new_mav(1, 1), b)[0][0]  # pymavlink's message object: the other path
        assert hil_actuator_values(slow) == hil_actuator_values(rec)
    with pytest.raises(ValueError):
        encode_hil_actuator_values(tx_b, 0, math.nan, 0.0)


def test_decoded_value_check_fast_path_is_the_general_one():
    """The assembler's check of a decoded float (finite, within its limit) answers
    as the general check does, at the edges, for NaN and the infinities."""
    from drivers.mavlink_codec import _ok

    for limit in (1.0, 50.0, math.pi + 1e-5, 1.0e7):
        for x in (0.0, -0.0, limit, -limit, math.nextafter(limit, math.inf), -math.nextafter(limit, math.inf),
                  0.5 * limit, math.nan, math.inf, -math.inf, 1e308):
            assert _ok(x, limit) == (math.isfinite(x) and abs(x) <= limit), (x, limit)
            with np.errstate(over="ignore"):  # 1e308 as float32: inf
                x32 = np.float32(x)
            assert _ok(x32, limit) == (math.isfinite(x32) and abs(float(x32)) <= limit)
    assert not _ok("1.0e400", 1.0) and _ok(1, 1.0) and not _ok(None, 1.0)


def test_a_fix_re_sent_after_its_state_was_answered_is_no_new_step():
    """A vessel paused for a second re-sends, before the state, its heartbeat and its
    last fix packed again (a new sequence number). When the state it re-sends is the
    one already answered and a fix step, that fix completes the sample once more: the
    autopilot must answer it again, not step a second time on the same stamp (it did,
    on a loaded machine: one step early at the end, the vessel then stalled waiting
    for the last answer). The run is the clean run, row for row."""
    from test_lockstep_retransmit import N, _datagrams, _first_answers, _fix_packed_again, _pilot, _same_rows

    def refix(k):  # the fix of step k again, a new frame; then the state of step k again
        return _fix_packed_again(k), _datagrams()[k]

    clean, clink = _pilot()
    ap, link = _pilot(after=lambda k: refix(k) if k % 10 == 5 else ())
    _same_rows(clean, ap)
    assert ap.tx_commands == clean.tx_commands == N  # no second step on a stamp
    assert ap.reanswers >= len([k for k in range(N) if k % 10 == 5])
    assert _first_answers(link) == _first_answers(clink)
