"""Tests for drivers.can_codec and configs/can/shiphil.dbc.

Resolution: thrust 10 N, rudder 1e-4 rad, shaft speed 0.1 rpm; a round trip
must land within half a step (cantools rounds to the nearest raw value).
"""

from __future__ import annotations

import math
import random

import can
import pytest

from drivers import can_codec as cc
from drivers.can_codec import (Command, CommandCodec, FaultCode, Mode, NodeFault, NodeId,
                               PropulsionStatus, Reject, RejectReason, RudderStatus)

# one xdist worker runs this module: its tests share a module-scoped fixture
pytestmark = pytest.mark.xdist_group("can_codec")


@pytest.fixture(scope="module")
def codec() -> CommandCodec:
    return CommandCodec()


def test_dbc_layout(codec):
    assert codec.ids == {"AP_COMMAND": 0x100, "RUDDER_STATUS": 0x200,
                         "PROPULSION_STATUS": 0x201, "NODE_FAULT": 0x210}
    for m in codec.db.messages:
        assert not m.is_extended_frame and m.length == 8
        for s in m.signals:
            assert s.byte_order == "little_endian"
    cmd = codec.db.get_message_by_name("AP_COMMAND")
    assert cmd.senders == ["AUTOPILOT"]
    assert cmd.get_signal_by_name("ThrustDemand").unit == "N"
    assert cmd.get_signal_by_name("RudderDemand").unit == "rad"
    fc = codec.db.get_message_by_name("NODE_FAULT").get_signal_by_name("FaultCode")
    assert {k: str(v) for k, v in fc.choices.items()} == {
        1: "alive_counter_frozen", 2: "checksum_bad", 3: "wrong_length",
        4: "signal_out_of_range", 5: "command_timeout"}
    assert [int(c) for c in FaultCode] == sorted(fc.choices)


def test_command_round_trip(codec):
    rng = random.Random(1)
    for i in range(2000):
        thrust = rng.uniform(-150000, 300000)
        rudder = rng.uniform(-0.7, 0.7)
        mode = rng.choice(list(Mode))
        stamp = rng.randrange(0, 2**32)
        fid, data = codec.encode_command(thrust, rudder, mode, stamp, i)
        assert fid == 0x100 and len(data) == 8
        assert data[7] == cc.checksum(fid, data)
        out = codec.decode(fid, data)
        assert isinstance(out, Command), out
        assert abs(out.thrust_N - thrust) <= 5 + 1e-6
        assert abs(out.rudder_rad - rudder) <= 0.5e-4 + 1e-12
        assert out.mode is mode
        assert out.stamp_ms == stamp & 0xFFFF
        assert out.counter == i % 16


@pytest.mark.parametrize("thrust,rudder", [(-150000, -0.7), (300000, 0.7), (0, 0)])
def test_command_limits_round_trip(codec, thrust, rudder):
    out = codec.decode(*codec.encode_command(thrust, rudder, Mode.ACTIVE, 0, 0))
    assert isinstance(out, Command)
    assert out.thrust_N == thrust and math.isclose(out.rudder_rad, rudder, abs_tol=1e-12)


def test_feedback_round_trips(codec):
    rng = random.Random(2)
    for i in range(500):
        a = rng.uniform(-0.8, 0.8)
        out = codec.decode(*codec.encode_rudder_status(a, i & 0xFF, i))
        assert isinstance(out, RudderStatus)
        assert abs(out.rudder_rad - a) <= 0.5e-4 + 1e-12 and out.fault == i & 0xFF and out.counter == i % 16
        t, n = rng.uniform(-320000, 320000), rng.uniform(-3000, 3000)
        out = codec.decode(*codec.encode_propulsion_status(t, n, 5, i))
        assert isinstance(out, PropulsionStatus)
        assert abs(out.thrust_N - t) <= 5 + 1e-6 and abs(out.shaft_rpm - n) <= 0.05 + 1e-9
        assert out.fault == 5
    for node in NodeId:
        for code in FaultCode:
            fid, data = codec.encode_node_fault(node, code, 0x100, 7)
            assert fid == 0x210
            assert codec.decode(fid, data) == NodeFault(node, code, 0x100, 7)


def test_python_can_message(codec):
    fid, data = codec.encode_command(1000, 0.1, Mode.ACTIVE, 42, 3)
    ok = codec.decode_message(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    assert isinstance(ok, Command) and ok.stamp_ms == 42
    # python-can defaults to extended ids: must be rejected
    r = codec.decode_message(can.Message(arbitration_id=fid, data=data))
    assert isinstance(r, Reject) and r.reason is RejectReason.EXTENDED_ID
    # DLC disagreeing with the data (the virtual bus delivers this unchanged)
    r = codec.decode_message(can.Message(arbitration_id=fid, data=data, dlc=6, is_extended_id=False,
                                         check=False))
    assert isinstance(r, Reject) and r.reason is RejectReason.DLC_MISMATCH
    r = codec.decode_message(can.Message(arbitration_id=fid, is_remote_frame=True, dlc=8,
                                         is_extended_id=False))
    assert isinstance(r, Reject) and r.reason is RejectReason.REMOTE_OR_ERROR_FRAME
    r = codec.decode_message(object())
    assert isinstance(r, Reject)


def test_checksum_detects_single_bit_flips(codec):
    frames = [codec.encode_command(12340, -0.321, Mode.ACTIVE, 999, 5),
              codec.encode_rudder_status(0.2, 0, 1),
              codec.encode_propulsion_status(-1000, 120.5, 0, 2),
              codec.encode_node_fault(NodeId.RUDDER, FaultCode.CHECKSUM_BAD, 0x100, 3)]
    for fid, data in frames:
        for byte in range(7):
            for bit in range(8):
                bad = bytearray(data)
                bad[byte] ^= 1 << bit
                r = codec.decode(fid, bytes(bad))
                assert isinstance(r, Reject) and r.reason is RejectReason.BAD_CHECKSUM, (fid, byte, bit)
        # a flipped checksum byte too
        bad = bytearray(data)
        bad[7] ^= 0x10
        assert codec.decode(fid, bytes(bad)).reason is RejectReason.BAD_CHECKSUM


def test_checksum_definition():
    data = bytes([1, 2, 3, 4, 5, 6, 7, 0])
    assert cc.checksum(0x100, data) == ((28 + 0x00) % 256) ^ 0xFF == 0xE3
    assert cc.checksum(0x201, data) == ((28 + 0x01) % 256) ^ 0xFF
    assert cc.checksum(0x210, bytes([0xFF] * 8)) == ((7 * 255 + 0x10) % 256) ^ 0xFF


def _with_checksum(fid: int, data: bytes) -> bytes:
    return data[:7] + bytes([cc.checksum(fid, data)])


def test_rejections(codec):
    fid, data = codec.encode_command(0, 0, Mode.STANDBY, 0, 0)
    for n in (0, 1, 7, 9, 12):
        d = (data + bytes(8))[:n]
        r = codec.decode(fid, d)
        assert isinstance(r, Reject) and r.reason is RejectReason.WRONG_LENGTH, n
    for bad_id in (0x000, 0x101, 0x7FF, 0x800, -1):
        assert codec.decode(bad_id, data).reason is RejectReason.UNKNOWN_ID
    assert codec.decode(fid, data, is_extended_id=True).reason is RejectReason.EXTENDED_ID
    assert codec.decode(0x100, data, is_extended_id=True).reason is RejectReason.EXTENDED_ID

    # out of range with a valid checksum: cantools decodes it, the range check rejects it
    msg = codec.db.get_message_by_name("AP_COMMAND")
    base = {"ThrustDemand": 0, "RudderDemand": 0, "StampMs": 0, "Mode": 1, "AliveCounter": 0, "Checksum": 0}
    for sig, value in [("ThrustDemand", -150010), ("ThrustDemand", 300010),
                       ("RudderDemand", 0.7001), ("RudderDemand", -0.7001), ("Mode", 3)]:
        d = _with_checksum(0x100, msg.encode({**base, sig: value}, strict=False))
        r = codec.decode(0x100, d)
        assert isinstance(r, Reject) and r.reason is RejectReason.OUT_OF_RANGE and sig in r.detail, (sig, r)
    nf = codec.db.get_message_by_name("NODE_FAULT")
    for sig, value in [("FaultCode", 0), ("FaultCode", 6), ("NodeId", 0), ("NodeId", 9)]:
        vals = {"NodeId": 1, "FaultCode": 1, "SourceId": 0, "AliveCounter": 0, "Checksum": 0, sig: value}
        d = _with_checksum(0x210, nf.encode(vals, strict=False))
        assert codec.decode(0x210, d).reason is RejectReason.OUT_OF_RANGE


def test_encode_rejects_bad_values(codec):
    for args in [(300010, 0, 1, 0, 0), (0, 0.71, 1, 0, 0), (math.nan, 0, 1, 0, 0),
                 (0, math.inf, 1, 0, 0), (0, 0, 3, 0, 0)]:
        with pytest.raises(ValueError):
            codec.encode_command(*args)
    with pytest.raises(ValueError):
        codec.encode_rudder_status(0, 256, 0)
    with pytest.raises(ValueError):
        codec.encode_node_fault(NodeId.RUDDER, 6, 0, 0)


def test_missing_signal_is_one_line_error(tmp_path):
    text = cc.DEFAULT_DBC.read_text()
    line = next(l for l in text.splitlines() if "SG_ RudderDemand" in l)
    bad = tmp_path / "no_rudder.dbc"
    bad.write_text(text.replace(line + "\n", ""))
    with pytest.raises(ValueError) as ei:
        CommandCodec(bad)
    msg = str(ei.value)
    assert "\n" not in msg
    assert str(bad) in msg and "AP_COMMAND" in msg and "RudderDemand" in msg


def test_missing_message_is_one_line_error(tmp_path):
    with pytest.raises(ValueError) as ei:
        cc.load_database(cc.DEFAULT_DBC, {**cc.REQUIRED_SIGNALS, "GYRO_STATUS": ("Rate",)})
    msg = str(ei.value)
    assert "\n" not in msg and str(cc.DEFAULT_DBC) in msg and "GYRO_STATUS" in msg


def test_unloadable_dbc_is_value_error(tmp_path):
    bad = tmp_path / "garbage.dbc"
    bad.write_text("BO_ this is not a dbc\n")
    with pytest.raises(ValueError):
        CommandCodec(bad)
    with pytest.raises(ValueError):
        CommandCodec(tmp_path / "absent.dbc")


def test_random_frames_never_raise(codec):
    rng = random.Random(1234)
    known = list(codec.ids.values())
    decoded = 0
    reasons = set()
    for _ in range(100_000):
        r = rng.random()
        ext = rng.random() < 0.1
        if r < 0.5:
            fid = rng.choice(known)
        else:
            fid = rng.randrange(0, 0x800) if not ext else rng.randrange(0, 0x2000_0000)
        n = 8 if rng.random() < 0.5 else rng.randrange(0, 13)
        data = bytes(rng.getrandbits(8) for _ in range(n))
        if n == 8 and rng.random() < 0.5:
            data = _with_checksum(fid, data)  # get past the checksum to the range check
        dlc = None if rng.random() < 0.7 else rng.randrange(0, 16)
        out = codec.decode(fid, data, is_extended_id=ext, dlc=dlc)
        if isinstance(out, Reject):
            reasons.add(out.reason)
            continue
        decoded += 1
        for v in vars(out).values():
            assert not (isinstance(v, float) and not math.isfinite(v))
    assert decoded > 1000
    assert {RejectReason.EXTENDED_ID, RejectReason.UNKNOWN_ID, RejectReason.WRONG_LENGTH,
            RejectReason.DLC_MISMATCH, RejectReason.BAD_CHECKSUM, RejectReason.OUT_OF_RANGE} <= reasons
