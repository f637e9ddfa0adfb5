"""Conformance of the CAN command ports, one suite over both profiles (DBC,
DroneCAN), the autopilot's CommandPort and the vessel's CommandSource on one
python-can virtual bus in this process.

Every profile must: never put a non-finite value on the bus; go neutral when
asked (the nodes' demands zero); round-trip thrust and rudder exactly to the
profile's quantisation; return the same frame type (python-can Messages) and
the same command type (NodeCommand) whatever the profile; and the autopilot's
alarms for a silent node come once, not once a step.
"""

from __future__ import annotations

import math
import random

import can
import pytest

from autopilot.can_output import DbcCommandOutput, DroneCanCommandOutput
from autopilot.ports import COMMAND_PORTS
from drivers.can_link import CanPort
from plant_emulator.can_nodes import DbcNodes, DroneCanNodes, NodeCommand
from plant_emulator.command_sources import CanCommandSource
from shipbase.config import command_limits, load_scenario
from shiphil.can_setup import check_can

from conftest import scenario_path


class NoLink:
    """The MAVLink side the CAN source drains heartbeats from: nothing here."""

    def fileno(self):
        return None

    def poll(self, timeout_s=0.0, spin_s=0.0):
        return []


class CanConformance:
    profile = ""
    scenario = ""
    thrust_step_N = 0.0  # the wire's quantum
    rudder_step_rad = 0.0

    @pytest.fixture
    def ends(self):
        path = scenario_path(self.scenario)
        sc = load_scenario(path)
        cfg = sc.can.model_copy(update={"interface": "virtual",
                                        "channel": f"conformance-{self.profile}-{random.randrange(1 << 30)}"})
        codec = check_can(sc, str(path))
        ap_port, v_port = CanPort.open(cfg), CanPort.open(cfg)
        thrust_lim, rudder_lim = command_limits(sc)
        if self.profile == "dronecan":
            port = DroneCanCommandOutput(cfg, ap_port, thrust_lim, rudder_lim)
            nodes = DroneCanNodes(cfg, sc.vessel)
        else:
            port = DbcCommandOutput(cfg, ap_port, codec, thrust_lim, rudder_lim)
            nodes = DbcNodes(cfg, codec, sc.vessel)
        events = []
        src = CanCommandSource(NoLink(), v_port, nodes, sc.physics_step_s, thrust_lim, rudder_lim,
                               lambda t, text, lvl: events.append((t, text)))
        yield port, src, sc
        ap_port.close()
        v_port.close()

    def _deliver(self, src, t):
        keys = src.take(lambda: t, 0.05, 7)
        return keys, src.tick(t)

    def test_profile_is_in_the_table(self):
        assert COMMAND_PORTS[self.profile] == "can"

    def thrust_tol_N(self, lo: float, hi: float) -> float:
        return self.thrust_step_N / 2 + 1e-9

    @pytest.mark.parametrize("frac", [-1.0, -0.37, 0.0, 0.123, 0.5, 1.0])
    def test_round_trip_exact_to_the_wire(self, ends, frac):
        port, src, sc = ends
        (lo, hi), (_, rm) = command_limits(sc)
        thrust = frac * (hi if frac >= 0 else -lo)
        rudder = frac * rm
        port.send(20_000, thrust, rudder)
        _, d = self._deliver(src, 0.02)
        assert not d.watchdog
        assert d.act.thrust_N == pytest.approx(thrust, abs=self.thrust_tol_N(lo, hi))
        assert d.act.steer == pytest.approx(rudder, abs=self.rudder_step_rad / 2 + 1e-9)

    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    @pytest.mark.parametrize("which", ["thrust", "rudder"])
    def test_never_puts_a_non_finite_value_on_the_bus(self, ends, bad, which):
        port, src, _ = ends
        args = (bad, 0.1) if which == "thrust" else (1e5, bad)
        if bad == bad:  # +-inf is clipped to the limit: a finite command
            port.send(20_000, *args)
            _, d = self._deliver(src, 0.02)
            assert math.isfinite(d.act.thrust_N) and abs(d.act.thrust_N) <= max(map(abs, src.thrust_lim))
            assert math.isfinite(d.act.steer) and abs(d.act.steer) <= src.steer_lim[1] + self.rudder_step_rad
            return
        with pytest.raises(ValueError):
            port.send(20_000, *args)
        assert src.port.receive(0.02, 100) == []  # nothing reached the bus

    def test_neutral_on_exit_zeroes_the_demands(self, ends):
        port, src, _ = ends
        port.send(20_000, 2e5, 0.3)
        self._deliver(src, 0.02)
        port.send_neutral(40_000, final=True)
        _, d = self._deliver(src, 0.04)
        assert d.act.thrust_N == 0.0 and d.act.steer == 0.0

    def test_frames_and_commands_are_the_same_types_in_every_profile(self, ends):
        port, src, _ = ends
        port.send(20_000, 1e5, 0.1)
        msgs = src.port.receive(0.05, 100)
        assert msgs and all(isinstance(m, can.Message) for m in msgs)
        got = [src.nodes.handle(m, 0.02) for m in msgs]
        cmds = [c for c in got if c is not None]
        assert len(cmds) == 1 and isinstance(cmds[0], NodeCommand)
        assert cmds[0].stamp_ms == (20 if self.profile == "dbc" else None)
        assert all(isinstance(m, can.Message) for m in src.nodes.status(1e5, 0.1))

    def test_a_silent_node_is_one_alarm_not_one_a_step(self, ends):
        port, src, sc = ends
        alarms = []
        for k in range(int(3 * sc.can.feedback_timeout_s / 0.02) + 10):  # nodes never answer
            t = k * 0.02
            port.send(k * 20_000, 1e5, 0.1)
            alarms += port.poll(t)
        never = [a for a in alarms if a[0].startswith("never")]
        assert sorted(a[0] for a in never) == ["never propulsion", "never rudder"]


class TestDbc(CanConformance):
    profile = "dbc"
    scenario = "can_line"
    thrust_step_N = 10.0  # ThrustDemand (10, 0)
    rudder_step_rad = 1e-4  # RudderDemand (0.0001, 0)


class TestDroneCan(CanConformance):
    profile = "dronecan"
    scenario = "can_line_dronecan"
    rudder_step_rad = 2.0 ** -11  # float16 below 1 rad: 2^-11 at 0.5..1

    def thrust_tol_N(self, lo: float, hi: float) -> float:
        return max(hi, -lo) / 8191 / 2 + 1e-6  # RawCommand: round(thrust * 8191) of the limit


def test_every_can_profile_has_a_conformance_suite():
    suites = {c.profile for c in CanConformance.__subclasses__()}
    assert suites == {p for p, link in COMMAND_PORTS.items() if link == "can"}
