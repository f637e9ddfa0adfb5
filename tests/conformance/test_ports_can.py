"""Conformance of the CAN command ports, one suite over both profiles (DBC,
DroneCAN, the latter in shiphil's default convention and in ArduPilot's), the
autopilot's CommandPort and the vessel's CommandSource on one python-can
virtual bus in this process.

Every profile must: never put a non-finite value on the bus; go neutral when
asked (the nodes' demands zero); round-trip thrust and rudder exactly to the
profile's quantisation; return the same frame type (python-can Messages) and
the same command type (NodeCommand) whatever the profile; and the autopilot's
alarms for a silent node come once, not once a step.

Every DroneCAN convention must also: put on the wire what it says (actuator
ids, command type, value scale; ArduPilot's: actuator_id = servo channel + 1,
UNITLESS -1..1); have nodes that ignore commands of another convention (as
ArduPilot-style servos do: counted, one alarm a second per node, and the
timeout runs); and answer uavcan.protocol.GetNodeInfo from every node, the
autopilot's included, asked by the dronecan library's own node.
"""

from __future__ import annotations

import math
import random
import time

import can
import pytest

from autopilot.can_output import DbcCommandOutput, DroneCanCommandOutput
from drivers import dronecan_codec as dc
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
    dronecan: dict = {}  # [can.dronecan] keys over the scenario's
    thrust_step_N = 0.0  # the wire's quantum
    rudder_step_rad = 0.0

    def config(self):
        path = scenario_path(self.scenario)
        sc = load_scenario(path)
        if self.dronecan:
            sc = sc.model_copy(update={"can": sc.can.model_copy(update={
                "dronecan": type(sc.can.dronecan).model_validate({**sc.can.dronecan.model_dump(), **self.dronecan})})})
        return path, sc

    @pytest.fixture
    def ends(self):
        path, sc = self.config()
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
        self.events = []
        src = CanCommandSource(NoLink(), v_port, nodes, sc.physics_step_s, thrust_lim, rudder_lim,
                               lambda t, text, lvl: self.events.append((t, text)))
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
    """shiphil's default: thrust as esc.RawCommand, the rudder in rad (POSITION), actuator 0."""

    profile = "dronecan"
    scenario = "can_line_dronecan"
    rudder_step_rad = 2.0 ** -11  # float16 below 1 rad: 2^-11 at 0.5..1
    # what the other convention's autopilot sends (the nodes must ignore it)
    other = {"command_type": "unitless", "rudder_actuator_id": 1, "thrust_via": "actuator", "thrust_actuator_id": 3}
    # the nodes that consume a command type the other convention sends (an ESC never reads an ArrayCommand)
    ignoring = ("rudder",)

    def thrust_tol_N(self, lo: float, hi: float) -> float:
        return max(hi, -lo) / 8191 / 2 + 1e-6  # RawCommand: round(thrust * 8191) of the limit

    def test_the_wire_follows_the_convention(self, ends):
        """One step's frames as any DroneCAN tool decodes them (dronecan's own
        transfer layer and deserialiser)."""
        from dronecan import transport

        port, src, sc = ends
        (lo, hi), (_, rm) = command_limits(sc)
        d = sc.can.dronecan
        port.send(20_000, 0.5 * hi, -0.5 * rm)
        by_type: dict[int, list] = {}
        for m in src.port.receive(0.05, 100):
            by_type.setdefault((m.arbitration_id >> 8) & 0xFFFF, []).append(
                transport.Frame(m.arbitration_id, bytes(m.data)))
        arrays = transport.Transfer()
        arrays.from_frames(by_type.pop(dc.DTID_ARRAY_COMMAND))
        entries = [(c.actuator_id, c.command_type, float(c.command_value)) for c in arrays.payload.commands]
        if d.command_type == "position":
            want = [(d.rudder_actuator_id, dc.COMMAND_TYPE_POSITION, -0.5 * rm)]
        else:
            want = [(d.rudder_actuator_id, dc.COMMAND_TYPE_UNITLESS, -0.5)]
        if d.thrust_via == "esc":  # thrust as esc.RawCommand entry esc_index
            raw = transport.Transfer()
            raw.from_frames(by_type.pop(dc.DTID_RAW_COMMAND))
            assert list(raw.payload.cmd)[d.esc_index] == round(0.5 * 8191)
        else:  # in the same ArrayCommand, in actuator id order (as ArduPilot sends its servos)
            want = sorted(want + [(d.thrust_actuator_id, dc.COMMAND_TYPE_UNITLESS, 0.5)])
        assert not by_type  # nothing else went out
        assert [(a, ty) for a, ty, _ in entries] == [(a, ty) for a, ty, _ in want]
        assert [v for *_, v in entries] == pytest.approx([v for *_, v in want], abs=2.0 ** -11)

    def test_nodes_ignore_another_convention(self, ends):
        """An ArduPilot-style servo ignores commands for other actuator ids or of
        another type: counted, one alarm a second per node, never applied."""
        port, src, sc = ends
        thrust_lim, rudder_lim = command_limits(sc)
        cfg = sc.can.model_copy(update={"dronecan": type(sc.can.dronecan).model_validate(
            {**sc.can.dronecan.model_dump(), **self.other})})
        wrong = DroneCanCommandOutput(cfg, port.port, thrust_lim, rudder_lim)  # same bus, other convention
        steps = 125  # 2.5 s at 50 Hz
        for k in range(steps):
            t = k * 0.02
            wrong.send(k * 20_000, 0.5 * thrust_lim[1], 0.3)
            self._deliver(src, t)
        nodes = src.nodes
        assert nodes.demands() == (0.0, 0.0) and nodes.accepted == 0
        assert nodes.ignored_commands >= steps  # every ArrayCommand (and RawCommand) ignored
        ignored = [(t, text) for t, text in self.events if "ignored" in text]
        for node in ("rudder", "propulsion"):
            times = [t for t, text in ignored if text.startswith(f"CAN {node} node")]
            assert times == (pytest.approx([0.0, 1.0, 2.0]) if node in self.ignoring else []), ignored  # one a second

    @pytest.mark.filterwarnings("ignore:The 'bustype' argument is deprecated:DeprecationWarning")  # dronecan's driver
    def test_every_node_answers_get_node_info(self, ends, monkeypatch):
        """The dronecan library's own node asks each node (the autopilot's too)
        for its info, as a DroneCAN GUI tool lists nodes by name."""
        import dronecan
        from dronecan.driver.python_can import PythonCAN

        # dronecan's driver flushes the bus's transmit buffer after each send; python-can's
        # virtual bus has none and does not implement the call (the local bus does: a no-op)
        monkeypatch.setattr(can.interfaces.virtual.VirtualBus, "flush_tx_buffer", lambda self: None, raising=False)
        port, src, sc = ends
        d = sc.can.dronecan
        channel = src.port.bus.channel_id
        client = dronecan.node.Node(PythonCAN(channel, bustype="virtual", bitrate=sc.can.bitrate), node_id=100)
        answers = {}
        try:
            for nid in (d.autopilot_node_id, d.rudder_node_id, d.esc_node_id):
                client.request(dronecan.uavcan.protocol.GetNodeInfo.Request(), nid,
                               lambda e, nid=nid: answers.setdefault(nid, e), timeout=5.0)
            end = time.monotonic() + 5.0
            t = 0.0
            while len(answers) < 3 and time.monotonic() < end:
                client.spin(0)
                t += 0.01
                src.take(lambda: t, 0.0, 0)
                src.tick(t)
                port.poll(t)
                time.sleep(0.002)
        finally:
            client.close()
        assert all(e is not None for e in answers.values()) and len(answers) == 3, answers
        names = {nid: e.response.name.decode() for nid, e in answers.items()}
        assert names == {d.autopilot_node_id: "shiphil.autopilot", d.rudder_node_id: "shiphil.emulator.rudder",
                         d.esc_node_id: "shiphil.emulator.esc"}
        uids = {bytes(e.response.hardware_version.unique_id) for e in answers.values()}
        assert len(uids) == 3 and all(any(u) for u in uids)  # one per node, none all zero
        for nid, e in answers.items():
            sw = e.response.software_version
            assert (sw.major, sw.minor) == (0, 0)  # the ports here are built without a version
            assert e.transfer.source_node_id == nid and e.response.status.mode == dc.MODE_OPERATIONAL
        assert src.nodes.node_info_answered == 2 and port.node_info_answered == 1


class TestDroneCanArduPilot(TestDroneCan):
    """ArduPilot's DroneCAN servo convention: steering on SERVO1, throttle on
    SERVO3 -> actuator ids 1 and 3, UNITLESS -1..1, one ArrayCommand a step."""

    dronecan = {"command_type": "unitless", "rudder_actuator_id": 1, "thrust_via": "actuator", "thrust_actuator_id": 3}
    other = {"command_type": "position", "rudder_actuator_id": 0, "thrust_via": "esc"}  # shiphil's default
    ignoring = ("rudder", "propulsion")  # a servo-output throttle ignores the RawCommand too
    rudder_step_rad = 0.6109 * 2.0 ** -11  # float16 of rudder / hard-over (35 deg)

    def thrust_tol_N(self, lo: float, hi: float) -> float:
        return max(hi, -lo) * 2.0 ** -11 / 2 + 1e-6  # float16 of thrust / limit


def test_every_can_profile_has_a_conformance_suite():
    suites = {c.profile for c in CanConformance.__subclasses__()}
    assert suites == {p for p, link in COMMAND_PORTS.items() if link == "can"}
