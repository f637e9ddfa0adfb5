"""The vessel's loops without sockets: the emulator on a simulated clock,
its link a script of autopilot commands (parsed from real MAVLink frames).

The realtime loop publishes at the INS rate whatever the autopilot does, and
its watchdog falls to the safe state when commands stop; lockstep answers
each state with the command that names it.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.mav import new_mav
from drivers.mavlink_codec import HilCommand, encode_hil_actuator_controls, parse_stream
from plant_emulator.emulator import Emulator, LockstepStall
from shipbase.clock import SimClock
from shipbase.config import load_scenario

from conftest import scenario_path

SC = load_scenario(scenario_path("paper_line"))


class ScriptLink:
    """The vessel's end of a link: what it sends is counted, what it receives
    is the script's frames whose time (on the simulated clock) has come."""

    def __init__(self, clock: SimClock, script):
        self.clock = clock
        self.mav = new_mav(SC.hil.vessel_system_id, SC.hil.vessel_component_id)
        self.script = script  # callable(clock time, sent datagrams) -> frames to deliver now
        self.sent: list[bytes] = []
        self.rx_frames = self.bad_frames = 0
        self._parser = new_mav(255, 0)

    def send(self, frame: bytes) -> None:
        self.sent.append(bytes(frame))

    def fileno(self):
        return None

    def poll(self, timeout_s: float = 0.0, spin_s: float = 0.0):
        self.clock.sleep(max(timeout_s, 1e-4))
        msgs = []
        for data in self.script(self.clock.now(), self.sent):
            m, _ = parse_stream(self._parser, data)
            msgs += m
        return msgs

    def stats(self):
        return {}


def _ap_mav():
    return new_mav(SC.hil.autopilot_system_id, SC.hil.autopilot_component_id)


def test_realtime_watchdog_falls_to_safe_when_commands_stop():
    clock = SimClock()
    mav = _ap_mav()
    last = [-1.0]

    def script(now, sent):  # a command every 20 ms for the first 2 s, then silence
        if now < 2.0 and now - last[0] >= 0.02:
            last[0] = now
            return [encode_hil_actuator_controls(mav, HilCommand(int(now * 1e6), 0.5, 0.2))]
        return []

    link = ScriptLink(clock, script)
    emu = Emulator(SC, link, "realtime", clock=clock)
    emu.run(4.0)
    h = emu.history()
    n = int(round(4.0 * SC.hil.ins_rate_hz))
    assert len(h["stamp_us"]) == n  # published every tick whether or not commands come
    wd = h["watchdog"] > 0.5
    t = h["stamp_us"] / 1e6
    assert emu.watchdog_events == 1
    first_safe = t[wd & (t > 1.0)][0]
    assert first_safe == pytest.approx(2.0 + SC.hil.watchdog_s, abs=2.0 / SC.hil.ins_rate_hz)
    assert (h["cmd_thrust"][wd] == 0).all() and (h["cmd_steer"][wd] == 0).all()
    active = (t > 0.1) & (t < 2.0)
    assert (h["cmd_thrust"][active] == 0.5).all()
    assert clock.now() == pytest.approx(4.0, abs=0.05)


def test_lockstep_answers_each_state_by_its_stamp_and_stalls_when_silent():
    clock = SimClock()
    mav = _ap_mav()
    answered = [0]
    parser = new_mav(1, 1)

    def script(now, sent):  # answer every new state datagram, for 50 steps
        out = []
        while answered[0] < len(sent):
            msgs, _ = parse_stream(parser, sent[answered[0]])
            answered[0] += 1
            for m in msgs:
                if m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms < 1000:
                    out.append(encode_hil_actuator_controls(mav, HilCommand(m.time_boot_ms * 1000, 0.3, -0.1)))
        return out

    emu = Emulator(SC, ScriptLink(clock, script), "lockstep", clock=clock)
    with pytest.raises(LockstepStall, match="no command answering t = 1.000 s"):
        emu.run(2.0)
    h = emu.history()
    assert len(h["stamp_us"]) == 50 and emu.commands_ok == 50
    # HIL_ACTUATOR_CONTROLS carries float32: the value exact to its quantum
    assert (h["cmd_thrust"] == np.float32(0.3)).all() and (h["cmd_steer"] == np.float32(-0.1)).all()


def test_sequence_numbers_run_in_the_order_the_frames_go_out():
    """A ground station counts a gap in MAVLink's sequence numbers as loss: every frame the
    vessel sends (state, GPS, heartbeat, system time) is one more than the one before."""
    clock = SimClock()
    link = ScriptLink(clock, lambda now, sent: [])
    Emulator(SC, link, "realtime", clock=clock).run(2.0)
    parser = new_mav(255, 0)
    seqs = []
    for datagram in link.sent:
        msgs, bad = parse_stream(parser, datagram)
        assert bad == 0
        seqs += [m.get_seq() for m in msgs]
    assert len(seqs) > 400
    assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:]))


@pytest.mark.parametrize(("field", "value"), [("r_rad_s", 1e6), ("x_m", 1e200)])
def test_a_diverging_plant_ends_the_run_in_one_line_and_sends_nothing_of_it(field, value):
    """Values the schema lets through but the model cannot hold (a spin of 1e6 rad/s, a start
    1e200 m north) leave the plant beyond what the vessel's messages can carry: the run ends
    with a DivergedError naming the sample and the field (the emulator's one line, exit 1),
    and no datagram of the diverged state goes out (the encoders refuse it whole)."""
    from shipbase.errors import DivergedError

    sc = SC.model_copy(update={"initial_state": SC.initial_state.model_copy(update={field: value})})
    clock = SimClock()
    link = ScriptLink(clock, lambda now, sent: [])
    emu = Emulator(sc, link, "realtime", clock=clock)
    with pytest.raises(DivergedError, match=r"the vessel's sample \d+ cannot be sent: \w+ (out of range|must be finite)"):
        emu.run(2.0)
    assert DivergedError.exit_code == 1
    sent = [m for d in link.sent for m in parse_stream(new_mav(255, 0), d)[0]]
    states = [m for m in sent if m.get_type() in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE")]
    assert len(states) <= 3 * 2 and all(np.isfinite(m.x) and abs(m.x) < 1e7 for m in states
                                        if m.get_type() == "LOCAL_POSITION_NED")
