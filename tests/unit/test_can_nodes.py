"""The actuator nodes' supervision of their command stream (plant_emulator/can_nodes.py),
pure: every safety rule, recovery, and the DBC nodes fed with real frames."""

from __future__ import annotations

import math
import time

import can
import pytest

from drivers.can_codec import CommandCodec, FaultCode, Mode, NodeFault
from plant_emulator.can_nodes import (FLAG_REJECTED, FLAG_TIMEOUT, DbcNodes, NodeState, Supervision, flags,
                                      on_bad, on_command, on_tick, output, shaft_rpm)
from shipbase.config import load_scenario

SUP = Supervision(timeout_s=0.25, frozen_frames=3, recover_frames=5, hold_when_safe=False)
HOLD = Supervision(timeout_s=0.25, frozen_frames=3, recover_frames=5, hold_when_safe=True)


def run(sup, st, frames):
    """frames: (value, counter, t) -> final state, faults raised."""
    faults = []
    for v, c, t in frames:
        st, f = on_command(sup, st, v, c, t)
        if f:
            faults.append(f)
    return st, faults


def test_first_command_engages_without_fault():
    st, faults = run(SUP, NodeState(), [(0.3, 1, 0.0)])
    assert not st.safe and output(SUP, st) == 0.3 and faults == [] and flags(st) == 0


def test_silence_before_any_command_is_not_a_fault():
    st, f = on_tick(SUP, NodeState(), 10.0)
    assert f is None and st.safe and output(SUP, st) == 0.0


def test_timeout_enters_safe_once_and_recovers_after_good_frames():
    st, _ = run(SUP, NodeState(), [(0.3, 1, 0.0)])
    st, f = on_tick(SUP, st, 0.25)
    assert f is None and not st.safe  # exactly at the limit: still fine
    st, f = on_tick(SUP, st, 0.2501)
    assert f == FaultCode.COMMAND_TIMEOUT and st.safe and output(SUP, st) == 0.0
    assert flags(st) == FLAG_TIMEOUT
    st, f = on_tick(SUP, st, 1.0)
    assert f is None  # one fault frame per entry, not one per tick
    st, faults = run(SUP, st, [(0.2, c, 1.0 + 0.02 * c) for c in range(2, 6)])
    assert st.safe and faults == []  # four good frames: not yet
    st, _ = run(SUP, st, [(0.2, 6, 1.2)])
    assert not st.safe and output(SUP, st) == 0.2 and flags(st) == 0


def test_repeated_counter_is_not_applied_and_frozen_counter_faults():
    st, _ = run(SUP, NodeState(), [(0.3, 7, 0.0)])
    st, faults = run(SUP, st, [(0.5, 7, 0.02)])
    assert faults == [] and output(SUP, st) == 0.3  # a repeat is no news
    st, faults = run(SUP, st, [(0.5, 7, 0.04)])
    assert faults == [FaultCode.ALIVE_COUNTER_FROZEN] and st.safe and output(SUP, st) == 0.0
    assert flags(st) == FLAG_REJECTED
    # a skipped counter (lost frames) is tolerated: counts as good
    st, faults = run(SUP, st, [(0.1, c, 0.1) for c in (9, 11, 12, 14, 15)])
    assert not st.safe and faults == [] and output(SUP, st) == 0.1


@pytest.mark.parametrize("code", [FaultCode.CHECKSUM_BAD, FaultCode.WRONG_LENGTH, FaultCode.SIGNAL_OUT_OF_RANGE])
def test_bad_frame_enters_safe_and_faults_once_per_reason(code):
    st, _ = run(SUP, NodeState(), [(0.3, 1, 0.0)])
    st, f = on_bad(SUP, st, code, 0.02)
    assert f == code and st.safe and output(SUP, st) == 0.0
    st, f = on_bad(SUP, st, code, 0.04)
    assert f is None
    other = FaultCode.CHECKSUM_BAD if code != FaultCode.CHECKSUM_BAD else FaultCode.WRONG_LENGTH
    st, f = on_bad(SUP, st, other, 0.06)
    assert f == other  # a new reason is reported


def test_hold_keeps_the_last_accepted_demand():
    st, _ = run(HOLD, NodeState(), [(0.3, 1, 0.0), (0.4, 2, 0.02)])
    st, f = on_bad(HOLD, st, FaultCode.CHECKSUM_BAD, 0.04)
    assert st.safe and output(HOLD, st) == 0.4
    st, f = on_tick(HOLD, st, 1.0)  # safe already: still holding
    assert output(HOLD, st) == 0.4


def test_shaft_rpm():
    # T = K_T rho n^2 D^4: 3e5 N with D = 1.2 m, K_T = 0.3 -> 1302 rpm
    assert shaft_rpm(3e5, 1.2, 0.3) == pytest.approx(60 * math.sqrt(3e5 / (0.3 * 1025 * 1.2**4)), rel=1e-12)
    assert 1290 < shaft_rpm(3e5, 1.2, 0.3) < 1310
    assert shaft_rpm(-1e5, 1.2, 0.3) == -shaft_rpm(1e5, 1.2, 0.3)


@pytest.fixture()
def nodes():
    sc = load_scenario("configs/scenarios/can_line.toml")
    return DbcNodes(sc.can, CommandCodec(), sc.vessel)


def _msg(fid, data, **kw):
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False, **kw)


def test_dbc_nodes_apply_commands_and_report_faults(nodes):
    codec = nodes.codec
    c = nodes.handle(_msg(*codec.encode_command(1.2e5, 0.2, Mode.ACTIVE, 20, 1)), 0.02)
    assert c is not None and c.stamp_ms == 20
    assert nodes.demands() == pytest.approx((1.2e5, 0.2), abs=1e-9)
    # neutral mode: zero outputs, not a fault
    assert nodes.handle(_msg(*codec.encode_command(1.2e5, 0.2, Mode.NEUTRAL, 40, 2)), 0.04) is not None
    assert nodes.demands() == (0.0, 0.0) and nodes.outbox == []
    nodes.handle(_msg(*codec.encode_command(1.0e5, 0.1, Mode.ACTIVE, 60, 3)), 0.06)
    fid, data = codec.encode_command(1.0e5, 0.1, Mode.ACTIVE, 80, 4)
    bad = bytes(data[:7]) + bytes([data[7] ^ 0x01])
    assert nodes.handle(_msg(fid, bad), 0.08) is None
    assert nodes.demands() == (0.0, 0.0) and nodes.safe() == (True, True)
    faults = [codec.decode_message(m) for m in nodes.outbox]
    assert [(x.node_id.name, x.fault_code, x.source_id) for x in faults] == [
        ("RUDDER", FaultCode.CHECKSUM_BAD, 0x100), ("PROPULSION", FaultCode.CHECKSUM_BAD, 0x100)]
    assert all(isinstance(x, NodeFault) for x in faults)
    st = [codec.decode_message(m) for m in nodes.status(5e4, 0.05)]
    assert st[0].fault == FLAG_REJECTED and st[1].fault == FLAG_REJECTED
    assert st[1].shaft_rpm == pytest.approx(shaft_rpm(5e4, 1.2, 0.3), abs=0.05)
    # a new reason while safe: reported, but not sooner than 0.1 s after the last report
    nodes.outbox.clear()
    nodes.handle(_msg(fid, data[:7]), 0.1)  # wrong length (7 bytes)
    assert nodes.outbox == [] and nodes.faults_suppressed == 2
    nodes.tick(0.15)
    assert nodes.outbox == []
    nodes.tick(0.19)  # the interval is over: the latest reason goes out
    assert [codec.decode_message(m).fault_code for m in nodes.outbox] == [FaultCode.WRONG_LENGTH] * 2
    nodes.outbox.clear()
    nodes.tick(0.3)
    assert nodes.outbox == []  # once; the last command (t = 0.06) times out after 0.31
    nodes.tick(0.32)
    assert [codec.decode_message(m).fault_code for m in nodes.outbox] == [FaultCode.COMMAND_TIMEOUT] * 2
    # an unknown id, an extended id
    n0 = nodes.unknown_ids
    nodes.handle(_msg(0x123, bytes(8)), 0.1)
    nodes.handle(can.Message(arbitration_id=0x100, data=data, is_extended_id=True), 0.1)
    assert nodes.unknown_ids == n0 + 2


def test_out_of_range_signal_is_rejected(nodes):
    codec = nodes.codec
    nodes.handle(_msg(*codec.encode_command(1e5, 0.1, Mode.ACTIVE, 20, 1)), 0.02)
    msg = codec.db.get_message_by_name("AP_COMMAND")
    raw = bytearray(msg.encode({"ThrustDemand": 0, "RudderDemand": 0, "StampMs": 40, "Mode": 1,
                                "AliveCounter": 2, "Checksum": 0}, strict=True))
    raw[2:4] = (9000).to_bytes(2, "little", signed=True)  # 0.9 rad: beyond the DBC's 0.7
    raw[7] = ((sum(raw[:7]) + 0x00) & 0xFF) ^ 0xFF
    assert nodes.handle(_msg(0x100, bytes(raw)), 0.04) is None
    assert nodes.safe() == (True, True)
    assert codec.decode_message(nodes.outbox[0]).fault_code == FaultCode.SIGNAL_OUT_OF_RANGE


def test_one_process_over_python_can_virtual_bus():
    """Both sides in one process: python-can's own virtual bus is enough, and
    CanPort opens it from config (python-can's env and ~/.canrc ignored)."""
    from autopilot.can_output import DbcCommandOutput
    from drivers.can_link import CanPort

    sc = load_scenario("configs/scenarios/can_line.toml")
    cfg = sc.can.model_copy(update={"interface": "virtual", "channel": "test-one-process"})
    ap_port, node_port = CanPort.open(cfg), CanPort.open(cfg)
    try:
        out = DbcCommandOutput(cfg, ap_port, CommandCodec(), (-1.5e5, 3e5), (-0.61, 0.61))
        nodes = DbcNodes(cfg, CommandCodec(), sc.vessel)
        for k in range(10):
            t = 0.02 * k
            out.send(k * 20_000, 1e5, 0.1)
            got = [nodes.handle(m, t) for m in node_port.receive(0.5)]
            assert [c.stamp_ms for c in got if c is not None] == [20 * k]
            for m in nodes.status(9e4, 0.05):
                node_port.send_message(m)
            time.sleep(0.001)
            assert out.poll(t) == []
        assert nodes.demands() == pytest.approx((1e5, 0.1), abs=1e-4)
        assert out.fb_rudder == pytest.approx(0.05, abs=5e-5) and out.fb_thrust == pytest.approx(9e4, abs=5)
    finally:
        ap_port.close()
        node_port.close()


# ---------------------------------------------------------------- review findings


def test_old_replayed_and_alternating_counters_are_not_applied():
    st, _ = run(SUP, NodeState(), [(0.1, 5, 0.0), (0.2, 6, 0.02)])
    st, faults = run(SUP, st, [(0.9, 5, 0.04)])  # a delayed or replayed frame
    assert output(SUP, st) == 0.2 and faults == []
    # a stuck two-mailbox sender alternating 5 and 6 never moves on: frozen
    st, _ = run(SUP, NodeState(), [(0.1, 5, 0.0), (0.2, 6, 0.02)])
    st, faults = run(SUP, st, [(0.1, 5, 0.04), (0.2, 6, 0.06)])
    assert faults == [FaultCode.ALIVE_COUNTER_FROZEN] and st.safe
    # a jump beyond 3 (4 frames lost): not applied, but resynchronised on
    st, _ = run(SUP, NodeState(), [(0.1, 5, 0.0)])
    st, faults = run(SUP, st, [(0.7, 10, 0.02)])
    assert output(SUP, st) == 0.1 and not st.safe
    st, faults = run(SUP, st, [(0.8, 11, 0.04)])
    assert output(SUP, st) == 0.8 and faults == []
    # wrap: 15 -> 0 -> 2 is fine
    st, faults = run(SUP, NodeState(), [(0.1, 15, 0.0), (0.2, 0, 0.02), (0.3, 2, 0.04)])
    assert output(SUP, st) == 0.3 and faults == []


def test_recovery_needs_good_frames_without_a_silence_between():
    st, _ = run(SUP, NodeState(), [(0.3, 1, 0.0)])
    st, f = on_tick(SUP, st, 0.3)
    assert f == FaultCode.COMMAND_TIMEOUT
    # a 1 Hz sender never brings a timed-out node back
    st, faults = run(SUP, st, [(0.3, c, 1.0 * c) for c in range(2, 12)])
    assert st.safe and output(SUP, st) == 0.0
    # four good frames, a long silence, one more: still safe
    st, _ = run(SUP, st, [(0.3, c, 20 + 0.02 * c) for c in range(12, 16)])
    st, _ = run(SUP, st, [(0.3, 0, 40.0)])
    assert st.safe
    st, _ = run(SUP, st, [(0.3, c, 40 + 0.02 * c) for c in range(1, 5)])
    assert not st.safe  # five in a row at 50 Hz


def test_an_intermittent_stream_latches_the_safe_state(nodes):
    """Five good frames, one bad, repeated: after three entries into the safe
    state within 5 s the node needs 50 good frames, so it stays safe; fault
    frames stay few."""
    codec = nodes.codec
    sent, engaged = 0, []
    c = 0
    for k in range(600):  # 12 s at 50 Hz
        t = 0.02 * k
        c = (c + 1) % 16
        fid, data = codec.encode_command(1e5, 0.1, Mode.ACTIVE, 20 * k, c)
        if k % 6 == 5:
            data = data[:7] + bytes([data[7] ^ 0x10])
        nodes.handle(_msg(fid, data), t)
        nodes.tick(t)
        sent += len(nodes.outbox)
        nodes.outbox.clear()
        engaged.append(not nodes.safe()[0])
    assert sent == 2 * 3  # three entries per node, then latched (same reason: no new frame)
    assert not any(engaged[20:])  # from the third fault (t = 0.34 s) on, never engaged again
    # a clean stream of 50 frames brings it back
    for j in range(50):
        c = (c + 1) % 16
        nodes.handle(_msg(*codec.encode_command(1e5, 0.1, Mode.ACTIVE, 0, c)), 12.0 + 0.02 * j)
    assert nodes.safe() == (False, False)


def test_held_back_fault_is_dropped_when_the_node_recovers(nodes):
    codec = nodes.codec
    for c in range(1, 4):
        nodes.handle(_msg(*codec.encode_command(1e5, 0.1, Mode.ACTIVE, 20 * c, c)), 0.02 * c)
    fid, data = codec.encode_command(1e5, 0.1, Mode.ACTIVE, 80, 4)
    nodes.handle(_msg(fid, data[:7] + bytes([data[7] ^ 1])), 0.08)  # checksum: fault sent
    nodes.handle(_msg(fid, data[:6]), 0.09)  # wrong length: held back
    for c in range(4, 9):
        nodes.handle(_msg(*codec.encode_command(1e5, 0.1, Mode.ACTIVE, 20 * c, c)), 0.1 + 0.002 * c)
    assert nodes.safe() == (False, False)
    nodes.outbox.clear()
    nodes.tick(0.3)
    assert nodes.outbox == []  # recovered: the held-back reason is not sent


def test_rudder_beyond_the_gear_is_out_of_range():
    """A 25 deg steering gear: 0.6 rad is inside the DBC's 0.7 but beyond 25 deg + 0.1 rad."""
    sc = load_scenario("configs/scenarios/can_line.toml")
    pr = sc.vessel.propeller_rudder.model_copy(update={"rudder_max_deg": 25.0})
    nodes = DbcNodes(sc.can, CommandCodec(), sc.vessel.model_copy(update={"propeller_rudder": pr}))
    codec = nodes.codec
    nodes.handle(_msg(*codec.encode_command(1e5, 0.1, Mode.ACTIVE, 20, 1)), 0.02)
    nodes.handle(_msg(*codec.encode_command(1e5, 0.6, Mode.ACTIVE, 40, 2)), 0.04)
    assert nodes.safe() == (True, True)
    assert codec.decode_message(nodes.outbox[0]).fault_code == FaultCode.SIGNAL_OUT_OF_RANGE


def test_shaft_speed_beyond_the_dbc_is_clipped_not_fatal():
    sc = load_scenario("configs/scenarios/can_line.toml")
    pr = sc.vessel.propeller_rudder.model_copy(update={"propeller_diameter_m": 0.4})
    vessel = sc.vessel.model_copy(update={"propeller_rudder": pr})
    n = DbcNodes(sc.can, CommandCodec(), vessel)
    assert shaft_rpm(3e5, 0.4, 0.3) > 3000
    assert CommandCodec().decode_message(n.status(3e5, 0.0)[1]).shaft_rpm == pytest.approx(3000.0, abs=0.1)


def test_a_dbc_in_other_units_is_refused(tmp_path):
    text = CommandCodec().path.read_text().replace('(10,0) [-150000|300000] "N"', '(1,0) [-100|100] "%"')
    dbc = tmp_path / "percent.dbc"
    dbc.write_text(text)
    with pytest.raises(ValueError) as ei:
        CommandCodec(dbc)
    msg = str(ei.value)
    assert "ThrustDemand" in msg and "'%'" in msg and "can.signals.thrust_demand" in msg and "\n" not in msg


def test_dronecan_nodes_ignore_repeats_and_other_sources():
    from drivers import dronecan_codec as dc
    from plant_emulator.can_nodes import DroneCanNodes

    sc = load_scenario("configs/scenarios/can_line_dronecan.toml")
    n = DroneCanNodes(sc.can, sc.vessel)
    ap = dc.DroneCanCodec(10)
    frame = ap.encode_raw_command(0.5)[0]
    n.handle(frame, 0.0)
    assert n.demands()[0] == pytest.approx(1.5e5, rel=1e-3)
    for k in range(1, 500):  # the same transfer again and again: no sign of life
        n.handle(frame, 0.02 * k)
        n.tick(0.02 * k)
    assert n.safe()[0] and n.demands()[0] == 0.0
    assert n.faults_sent["alive_counter_frozen"] == 1
    other = dc.DroneCanCodec(99).encode_raw_command(1.0)[0]
    before = n.rejects["foreign_source"]
    n.handle(other, 11.0)
    assert n.rejects["foreign_source"] == before + 1 and n.demands()[0] == 0.0


def test_autopilot_alarms_when_the_bus_is_dead():
    from autopilot.can_output import TX_FAIL_ALARM, DbcCommandOutput

    sc = load_scenario("configs/scenarios/can_line.toml")

    class DeadPort:
        description = "can local:nowhere"
        rx_frames = 0

        def receive(self, timeout_s=0.0, limit=1000):
            return []

        def send(self, fid, data, timeout_s=0.0):
            return False  # bus off

        def stats(self):
            return {}

    out = DbcCommandOutput(sc.can, DeadPort(), CommandCodec(), (-1.5e5, 3e5), (-0.61, 0.61))
    kinds = []
    for k in range(50):
        t = 0.02 * k
        kinds += [kind for kind, _ in out.poll(t)]
        out.send(20_000 * k, 1e5, 0.1)
    assert "tx" in kinds and kinds.count("tx") == 1
    assert "never rudder" in kinds and "never propulsion" in kinds
    assert TX_FAIL_ALARM <= 10
