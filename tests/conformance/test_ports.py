"""Conformance of the command ports and sources, one suite run over every
MAVLink profile (the way python-can's back2back test runs one suite over every
interface): the autopilot's CommandPort writes real frames, the vessel's
CommandSource reads them, in memory, on a simulated clock.

Every profile must: never put a non-finite value on the wire; send neutral
when asked (and on exit); round-trip thrust and steer exactly to the wire's
quantisation; answer a state by its stamp where the profile can name it; and
the vessel's watchdog must fall to the safe state after ``watchdog_s`` without
commands, with one event each way.
"""

from __future__ import annotations

import math

import pytest

from autopilot.ports import COMMAND_PORTS, MAVLINK_PROFILES, MavlinkCommandPort
from drivers.mav import new_mav
from drivers.mavlink_codec import MANUAL_SCALE, parse_stream
from plant_emulator.command_sources import MAVLINK_DECODERS, MavlinkCommandSource
from shipbase.config import command_limits, load_scenario

from conftest import scenario_path

SC = load_scenario(scenario_path("paper_line"))


class MemoryLink:
    """Both ends of a MAVLink link in memory: frames sent by one are parsed by the other."""

    def __init__(self, sysid: int, compid: int) -> None:
        self.mav = new_mav(sysid, compid)
        self.peer: MemoryLink | None = None
        self.inbox: list[bytes] = []
        self.rx_frames = self.bad_frames = 0
        self.wanted = None
        self._parser = new_mav(255, 0)

    def send(self, frame: bytes) -> None:
        self.peer.inbox.append(bytes(frame))

    def poll(self, timeout_s: float = 0.0, spin_s: float = 0.0):
        msgs = []
        for data in self.inbox:
            m, bad = parse_stream(self._parser, data)
            msgs += m
            self.bad_frames += bad
        self.rx_frames += len(msgs)
        self.inbox.clear()
        return msgs

    def fileno(self):
        return None


def pair():
    ap = MemoryLink(SC.hil.autopilot_system_id, SC.hil.autopilot_component_id)
    vessel = MemoryLink(SC.hil.vessel_system_id, SC.hil.vessel_component_id)
    ap.peer, vessel.peer = vessel, ap
    return ap, vessel


class MavlinkConformance:
    profile = ""
    stamped = False
    quantum = 0.0  # the wire's step in normalised units (0: float32)

    @pytest.fixture
    def ends(self):
        hil = SC.hil.model_copy(update={"command_profile": self.profile})
        ap_link, v_link = pair()
        thrust_lim, steer_lim = command_limits(SC)  # paper_line: ideal actuators
        port = MavlinkCommandPort(ap_link, self.profile, hil.vessel_system_id, thrust_lim, steer_lim)
        events = []
        src = MavlinkCommandSource(v_link, hil, thrust_lim, steer_lim, lambda t, text, lvl: events.append((t, text)))
        return port, src, events, hil

    def test_profile_is_in_the_table(self):
        assert COMMAND_PORTS[self.profile] == "mavlink"
        assert self.profile in MAVLINK_PROFILES and self.profile in MAVLINK_DECODERS

    @pytest.mark.parametrize("frac", [-1.0, -0.5, -0.123456, 0.0, 0.3333, 0.77777, 1.0])
    def test_round_trip_exact_to_the_wire(self, ends, frac):
        port, src, _, _ = ends
        lo, hi = port.thrust_lim
        thrust = lo + (frac + 1.0) / 2.0 * (hi - lo)
        steer = frac * port.steer_lim[1]
        port.send(1_000_000, thrust, steer)
        assert src.answer(0.0, 1_000_000, 0.0)
        d = src.lockstep_demand(0.0)
        tol = self.quantum / 2 + 1e-7
        assert d.applied_n[1] == pytest.approx(frac, abs=tol)
        assert d.act.steer == pytest.approx(steer, abs=tol * port.steer_lim[1])
        assert d.act.thrust_N == pytest.approx(thrust, abs=tol * (hi - lo))
        assert not d.watchdog

    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_never_sends_a_non_finite_value(self, ends, bad):
        port, src, _, _ = ends
        with pytest.raises(ValueError):
            port.send(0, bad, 0.0)
        with pytest.raises(ValueError):
            port.send(0, 0.0, bad)
        assert src.link.inbox == []  # nothing reached the wire

    def test_neutral_is_zero_thrust_and_rudder_amidships(self, ends):
        port, src, _, _ = ends
        port.send(20_000, port.thrust_lim[1], port.steer_lim[1])
        port.send_neutral(40_000, final=True)
        src.take(lambda: 0.0, 0.0, 0)
        d = src.tick(0.0)
        assert d.applied_n == (0.0, 0.0) and d.act.steer == 0.0
        assert d.act.thrust_N == pytest.approx(0.0, abs=1e-6 * port.thrust_lim[1])

    def test_the_last_neutral_is_said_three_times_outside_lockstep(self, ends):
        """One datagram lost must not leave a Rover on the command before it for its
        RC_OVERRIDE_TIME (3 s): the final neutral goes three times, as over CAN; a step's
        neutral once. (In lockstep a command answers one state: once.)"""
        port, src, _, _ = ends
        src.link.inbox.clear()
        port.send_neutral(20_000)
        assert len(src.link.inbox) == 1
        port.send_neutral(40_000, final=True)
        assert len(src.link.inbox) == (2 if port.lockstep else 4)

    def test_answer_is_matched_by_stamp_where_the_profile_has_one(self, ends):
        port, src, _, _ = ends
        port.send(20_000, 1e5, 0.0)
        assert src.answer(0.02, 40_000, 0.0) is (not self.stamped)

    def test_watchdog_falls_to_safe_and_back_with_one_event_each(self, ends):
        port, src, events, hil = ends
        Ts = 0.02
        t = 0.0
        safe = []
        for k in range(200):  # commands for 1 s, silence for 2 s, commands again
            t = k * Ts
            if t < 1.0 or t >= 3.0:
                port.send(int(t * 1e6), 2e5, 0.5 * port.steer_lim[1])
                src.take(lambda: t, 0.0, 0)
            safe.append(src.tick(t + Ts).watchdog)
        assert src.watchdog_events == 1
        texts = [e[1] for e in events]
        assert texts == ["commands engaged", f"watchdog: no valid command for {hil.watchdog_s:g} s; thrust zero, "
                         "rudder amidships", "commands resumed"]
        first_safe = safe.index(True) * Ts + Ts
        assert first_safe == pytest.approx(1.0 + hil.watchdog_s, abs=Ts + 1e-9)
        assert not safe[-1]


class TestHilProfile(MavlinkConformance):
    profile = "hil"
    stamped = True
    quantum = 0.0  # float32 controls


class TestArdupilotProfile(MavlinkConformance):
    profile = "ardupilot"
    stamped = False
    quantum = 1.0 / MANUAL_SCALE  # int16 -1000..1000


def test_every_mavlink_profile_has_a_conformance_suite():
    suites = {c.profile for c in MavlinkConformance.__subclasses__()}
    assert suites == {p for p, link in COMMAND_PORTS.items() if link == "mavlink"}


@pytest.mark.parametrize("lockstep", [True, False])
def test_hil_commands_carry_the_lockstep_flag_in_lockstep_only(lockstep):
    """HIL_ACTUATOR_CONTROLS.flags: HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP (1) in lockstep, 0 in realtime."""
    from autopilot.ports import MavlinkCommandPort
    from drivers.mav import mavlink2, new_mav

    class Wire:
        mav = new_mav(245, 191)
        frames: list = []

        def send(self, frame):
            self.frames.append(frame)

    w = Wire()
    port = MavlinkCommandPort(w, "hil", 1, (-1e5, 1e5), (-1e6, 1e6), lockstep=lockstep)
    port.send(20_000, 5e4, -2e5)
    port.send_neutral(40_000)
    rx = new_mav(1, 1)
    msgs = [rx.decode(bytearray(f)) for f in w.frames]
    assert [m.flags for m in msgs] == [mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP if lockstep else 0] * 2
    assert msgs[0].controls[0] == pytest.approx(0.5) and msgs[0].controls[1] == pytest.approx(-0.2)
