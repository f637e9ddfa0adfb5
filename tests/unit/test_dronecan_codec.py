"""Tests for drivers.dronecan_codec (DroneCAN / UAVCAN v0 over python-can frames).

Tolerances: float16 has a 10-bit mantissa, so a round trip is within half a
step: <= 2.5e-4 for |x| < 1 (tested at 1e-3 rad for the rudder), <= 9.8e-4
for |x| < 4 (tested at 1e-3 rad over +-pi), relative <= 2**-11 elsewhere
(tested at 5e-4 relative).  Thrust is an int14 of full scale 8191: a round
trip is within half a count, 0.5 / 8191 = 6.1e-5 (tested at 6.2e-5).
"""

from __future__ import annotations

import gc
import math
import random
import socket
import time
import tracemalloc
from dataclasses import FrozenInstanceError, fields

import can
import pytest

import dronecan
from dronecan import transport as tp
from drivers import dronecan_codec as dc
from tests.conftest import fuzz_frames
from drivers.dronecan_codec import (ActuatorStatus, DroneCanCodec, EscStatus, NodeStatus, RawCommand,
                                    Reject, RejectReason, RudderCommand)

AP, VESSEL = 10, 20          # node ids: autopilot, vessel (rudder + propulsion)
OTHER = 33                   # a third node
ESC, RUDDER_ID = 2, 3
F16_ABS_1 = 1e-3             # |x| < 4 float16 round trip, rad
F16_REL = 5e-4
THRUST_TOL = 6.2e-5


@pytest.fixture
def ap() -> DroneCanCodec:
    return DroneCanCodec(AP, esc_index=ESC, rudder_actuator_id=RUDDER_ID)


@pytest.fixture
def vessel() -> DroneCanCodec:
    return DroneCanCodec(VESSEL, esc_index=ESC, rudder_actuator_id=RUDDER_ID)


# -------------------------------------------------------------------- helpers
def msg_id(dtid: int, src: int, prio: int = 16) -> int:
    return (prio << 24) | (dtid << 8) | src


def mk(arb: int, data, **kw) -> can.Message:
    return can.Message(arbitration_id=arb, data=bytes(data), is_extended_id=kw.pop("is_extended_id", True), **kw)


def to_messages(transfer: tp.Transfer) -> list[can.Message]:
    return [can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True)
            for f in transfer.to_frames()]


def dc_frames(payload, src: int, tid: int = 0, prio: int = 16) -> list[can.Message]:
    """Frames built by dronecan directly, bypassing the codec's encoder checks."""
    return to_messages(tp.Transfer(transfer_id=tid, source_node_id=src, payload=payload,
                                   transfer_priority=prio))


def raw_frames(dtype, payload: bytes, src: int, tid: int = 0, prio: int = 16) -> list[can.Message]:
    """Frames with a hand-made payload (correct tail bytes and CRC)."""
    t = tp.Transfer(transfer_id=tid, source_node_id=src, transfer_priority=prio)
    t.payload = bytearray(payload)
    t.data_type_id = dtype.default_dtid
    t.data_type_crc = dtype.base_crc
    return to_messages(t)


def payload_of(payload) -> bytes:
    return bytes(tp.Transfer(transfer_id=0, source_node_id=1, payload=payload).payload)


def feed_all(codec: DroneCanCodec, frames, now_s: float = 0.0):
    out = [codec.feed(f, now_s) for f in frames]
    assert all(r is None for r in out[:-1]), out
    return out[-1]


def f16(value: float) -> float:
    return tp.f32_from_f16(tp.f16_from_f32(value))


# --------------------------------------------------------------- constructor
@pytest.mark.parametrize("bad", [0, 128, -1, 1.0, True, None, "5"])
def test_node_id_validated(bad):
    with pytest.raises(ValueError):
        DroneCanCodec(bad)


def test_other_constructor_arguments_validated():
    for kw in ({"esc_index": 20}, {"esc_index": -1}, {"rudder_actuator_id": 256},
               {"transfer_timeout_s": 0.0}, {"transfer_timeout_s": math.nan}, {"max_partial_transfers": 0}):
        with pytest.raises(ValueError):
            DroneCanCodec(5, **kw)
    c = DroneCanCodec(127, esc_index=19, rudder_actuator_id=255)
    assert (c.node_id, c.esc_index, c.rudder_actuator_id) == (127, 19, 255)


# ---------------------------------------------------------------- wire facts
def test_wire_layout(ap, vessel):
    assert dc.PRIORITY_COMMAND < dc.PRIORITY_STATUS        # 0 is the highest priority
    cases = [
        (ap.encode_raw_command(0.1), 1030, dc.PRIORITY_COMMAND, AP),
        (ap.encode_rudder_command(0.1), 1010, dc.PRIORITY_COMMAND, AP),
        (vessel.encode_actuator_status(RUDDER_ID, 0.1), 1011, dc.PRIORITY_STATUS, VESSEL),
        (vessel.encode_esc_status(ESC, 100), 1034, dc.PRIORITY_STATUS, VESSEL),
        (vessel.encode_node_status(1, dc.HEALTH_OK, dc.MODE_OPERATIONAL), 341, dc.PRIORITY_STATUS, VESSEL),
    ]
    for frames, dtid, prio, src in cases:
        for i, f in enumerate(frames):
            assert isinstance(f, can.Message)
            assert f.is_extended_id and not f.is_remote_frame and not f.is_fd
            assert f.arbitration_id == msg_id(dtid, src, prio)
            assert 1 <= len(f.data) <= 8 and f.dlc == len(f.data)
            tail = f.data[-1]
            assert bool(tail & 0x80) == (i == 0)                 # start of transfer
            assert bool(tail & 0x40) == (i == len(frames) - 1)   # end of transfer
            assert bool(tail & 0x20) == (i % 2 == 1)             # toggle
            if i < len(frames) - 1:
                assert len(f.data) == 8
    # frame counts follow from the DSDL sizes (see the module docstring)
    assert [len(c[0]) for c in cases] == [1, 1, 2, 3, 1]


def test_rudder_wire_bytes(ap):
    (f,) = ap.encode_rudder_command(0.6)
    # actuator_id, command_type POSITION, float16 0.6 = 0x38CD little-endian, tail SOT|EOT|tid 0
    assert bytes(f.data) == bytes([RUDDER_ID, 1, 0xCD, 0x38, 0xC0])


def test_exported_constants_match_dsdl():
    ns = dronecan.uavcan.protocol.NodeStatus()
    assert (dc.HEALTH_OK, dc.HEALTH_WARNING, dc.HEALTH_ERROR, dc.HEALTH_CRITICAL) == \
        (ns.HEALTH_OK, ns.HEALTH_WARNING, ns.HEALTH_ERROR, ns.HEALTH_CRITICAL)
    assert (dc.MODE_OPERATIONAL, dc.MODE_INITIALIZATION, dc.MODE_MAINTENANCE, dc.MODE_SOFTWARE_UPDATE,
            dc.MODE_OFFLINE) == (ns.MODE_OPERATIONAL, ns.MODE_INITIALIZATION, ns.MODE_MAINTENANCE,
                                 ns.MODE_SOFTWARE_UPDATE, ns.MODE_OFFLINE)
    assert dc.COMMAND_TYPE_POSITION == dronecan.uavcan.equipment.actuator.Command().COMMAND_TYPE_POSITION


# ---------------------------------------------------------------- round trips
@pytest.mark.parametrize("thrust", [-1.0, -0.73, -1e-5, 0.0, 0.25, 0.5, 0.999, 1.0])
def test_raw_command_round_trip(ap, vessel, thrust):
    frames = ap.encode_raw_command(thrust)
    out = feed_all(vessel, frames)
    assert isinstance(out, RawCommand), out
    assert out.source_node_id == AP
    assert abs(out.thrust - thrust) <= THRUST_TOL
    assert len(out.raw) == ESC + 1
    assert out.raw[ESC] == round(thrust * 8191)
    assert all(v == 0 for i, v in enumerate(out.raw) if i != ESC)


def test_thrust_scaling_and_clipping(vessel):
    def raw(thrust, esc_index=0):
        c = DroneCanCodec(AP, esc_index=esc_index)
        r = feed_all(DroneCanCodec(VESSEL, esc_index=esc_index), c.encode_raw_command(thrust))
        assert isinstance(r, RawCommand), r
        return r.raw[esc_index], r.thrust
    assert raw(0.0) == (0, 0.0)
    assert raw(1.0) == (8191, 1.0)
    assert raw(-1.0) == (-8191, -1.0)
    assert raw(0.5)[0] == round(0.5 * 8191) == 4096
    assert raw(1e-4)[0] == 1 and raw(6e-5)[0] == 0
    assert raw(1.7) == (8191, 1.0) and raw(1e300) == (8191, 1.0)   # clipped, not an error
    assert raw(-3.0) == (-8191, -1.0) and raw(-1e300) == (-8191, -1.0)
    assert raw(-0.25, esc_index=19)[0] == round(-0.25 * 8191)
    # raw -8192 (int14 minimum, never sent by this encoder) is accepted and reads as -1
    r = feed_all(vessel, dc_frames(dc.DT_RAW_COMMAND(cmd=[-8192] * (ESC + 1)), AP))
    assert isinstance(r, RawCommand) and r.raw[ESC] == -8192 and r.thrust == -1.0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "fast", None])
def test_raw_command_rejects_non_finite(ap, bad):
    tid = ap.next_transfer_id(dc.DTID_RAW_COMMAND)
    with pytest.raises(ValueError):
        ap.encode_raw_command(bad)
    assert ap.next_transfer_id(dc.DTID_RAW_COMMAND) == tid     # a failed encode sends nothing


@pytest.mark.parametrize("rudder", [-0.6, 0.6, 0.0, 0.35, -math.pi, math.pi, 2.0, -3.0])
def test_rudder_round_trip(ap, vessel, rudder):
    out = feed_all(vessel, ap.encode_rudder_command(rudder))
    assert isinstance(out, RudderCommand), out
    assert out.source_node_id == AP
    assert abs(out.rudder_rad - rudder) <= F16_ABS_1
    assert out.rudder_rad == f16(rudder)               # exactly dronecan's float16 rounding
    if abs(rudder) < 1:
        assert abs(out.rudder_rad - rudder) <= 2.5e-4


def test_rudder_sweep_within_float16_tolerance(ap, vessel):
    rng = random.Random(7)
    worst = 0.0
    for _ in range(300):
        r = rng.uniform(-math.pi, math.pi)
        out = vessel.feed(ap.encode_rudder_command(r)[0], 0.0)
        assert isinstance(out, RudderCommand), out
        worst = max(worst, abs(out.rudder_rad - r))
    assert worst <= 9.8e-4


@pytest.mark.parametrize("bad", [math.nan, math.inf, math.pi + 1e-3, -3.2, 10.0, "x"])
def test_rudder_encoder_rejects(ap, bad):
    with pytest.raises(ValueError):
        ap.encode_rudder_command(bad)


def test_actuator_status_round_trip(ap, vessel):
    for pos, force, speed, pct in [(0.6, 1500.0, -0.25, 42), (-math.pi, 0.0, 0.0, 0), (0.0, -65504.0, 65504.0, 100),
                                   (1.234, 3.3, 1e-3, dc.POWER_RATING_PCT_UNKNOWN)]:
        frames = vessel.encode_actuator_status(RUDDER_ID, pos, force, speed, pct)
        assert len(frames) == 2
        out = feed_all(ap, frames)
        assert isinstance(out, ActuatorStatus), out
        assert (out.source_node_id, out.actuator_id, out.power_rating_pct) == (VESSEL, RUDDER_ID, pct)
        assert abs(out.position_rad - pos) <= F16_ABS_1
        assert abs(out.force - force) <= F16_REL * abs(force) + 1e-7
        assert abs(out.speed - speed) <= F16_REL * abs(speed) + 1e-7


def test_esc_status_round_trip(ap, vessel):
    frames = vessel.encode_esc_status(ESC, -1234.4, voltage=24.1, current=-3.3, temperature_K=310.15,
                                      power_rating_pct=55, error_count=2**32 - 1)
    assert len(frames) == 3
    out = feed_all(ap, frames)
    assert isinstance(out, EscStatus), out
    assert (out.source_node_id, out.esc_index, out.rpm, out.error_count, out.power_rating_pct) == \
        (VESSEL, ESC, -1234, 2**32 - 1, 55)
    for got, want in ((out.voltage, 24.1), (out.current, -3.3), (out.temperature_K, 310.15)):
        assert abs(got - want) <= F16_REL * abs(want)
    out = feed_all(ap, vessel.encode_esc_status(31, 131071))
    assert isinstance(out, EscStatus) and (out.esc_index, out.rpm) == (31, 131071)
    out = feed_all(ap, vessel.encode_esc_status(0, -131072))
    assert isinstance(out, EscStatus) and out.rpm == -131072


def test_node_status_round_trip(ap, vessel):
    for up, health, mode, vssc, sub in [(0, dc.HEALTH_OK, dc.MODE_OPERATIONAL, 0, 0),
                                        (2**32 - 1, dc.HEALTH_CRITICAL, dc.MODE_OFFLINE, 0xFFFF, 7),
                                        (3600, dc.HEALTH_WARNING, dc.MODE_MAINTENANCE, 1234, 2)]:
        (f,) = vessel.encode_node_status(up, health, mode, vssc, sub_mode=sub)
        out = ap.feed(f, 0.0)
        assert out == NodeStatus(VESSEL, up, health, mode, vssc, sub, out.transfer_id)


@pytest.mark.parametrize("call", [
    lambda c: c.encode_actuator_status(256, 0.0),
    lambda c: c.encode_actuator_status(0, 3.2),
    lambda c: c.encode_actuator_status(0, math.nan),
    lambda c: c.encode_actuator_status(0, 0.0, force=70000.0),
    lambda c: c.encode_actuator_status(0, 0.0, speed=math.inf),
    lambda c: c.encode_actuator_status(0, 0.0, power_rating_pct=101),
    lambda c: c.encode_actuator_status(0, 0.0, power_rating_pct=1.5),
    lambda c: c.encode_esc_status(32, 0.0),
    lambda c: c.encode_esc_status(0, 131072),
    lambda c: c.encode_esc_status(0, math.nan),
    lambda c: c.encode_esc_status(0, 0.0, voltage=1e6),
    lambda c: c.encode_esc_status(0, 0.0, temperature_K=-1.0),
    lambda c: c.encode_esc_status(0, 0.0, power_rating_pct=128),
    lambda c: c.encode_esc_status(0, 0.0, error_count=-1),
    lambda c: c.encode_esc_status(0, 0.0, error_count=2**32),
    lambda c: c.encode_node_status(-1, 0, 0),
    lambda c: c.encode_node_status(2**32, 0, 0),
    lambda c: c.encode_node_status(0, 4, 0),
    lambda c: c.encode_node_status(0, 0, 5),
    lambda c: c.encode_node_status(0, 0, 0, 0x10000),
    lambda c: c.encode_node_status(0, 0, 0, sub_mode=8),
])
def test_encoders_reject_unrepresentable(vessel, call):
    with pytest.raises(ValueError):
        call(vessel)


# -------------------------------------------------------------- transfer ids
def test_transfer_id_wraps_at_32_per_data_type(ap, vessel):
    seen = []
    for i in range(70):
        frames = ap.encode_raw_command(0.1)
        assert {f.data[-1] & 0x1F for f in frames} == {i % 32}
        seen.append(feed_all(vessel, frames).transfer_id)
        if i == 40:   # another data type has its own counter
            assert ap.encode_rudder_command(0.0)[0].data[-1] & 0x1F == 0
            assert ap.encode_rudder_command(0.0)[0].data[-1] & 0x1F == 1
    assert seen == [i % 32 for i in range(70)]
    assert ap.next_transfer_id(dc.DTID_RAW_COMMAND) == 70 % 32
    assert ap.next_transfer_id(dc.DTID_ARRAY_COMMAND) == 2
    # multi-frame transfers: every frame carries the same id, one increment per transfer
    for i in range(33):
        frames = vessel.encode_esc_status(0, i)
        assert len(frames) == 3 and {f.data[-1] & 0x1F for f in frames} == {i % 32}


# ------------------------------------------------------ multi-frame transfers
def test_multi_frame_raw_command_reassembly():
    tx = DroneCanCodec(AP, esc_index=7)
    rx = DroneCanCodec(VESSEL, esc_index=7)
    frames = tx.encode_raw_command(-0.4)   # 8 x int14 = 14 bytes + CRC = 3 frames
    assert len(frames) == 3
    assert rx.feed(frames[0], 0.0) is None and rx.partial_transfer_count == 1
    assert rx.feed(frames[1], 0.01) is None and rx.partial_transfer_count == 1
    out = rx.feed(frames[2], 0.02)
    assert isinstance(out, RawCommand) and abs(out.thrust + 0.4) <= THRUST_TOL and len(out.raw) == 8
    assert rx.partial_transfer_count == 0
    assert DroneCanCodec(AP, esc_index=3).encode_raw_command(0.1).__len__() == 1    # 4 entries fit 7 bytes
    assert DroneCanCodec(AP, esc_index=4).encode_raw_command(0.1).__len__() == 2    # 5 entries do not
    assert DroneCanCodec(AP, esc_index=19).encode_raw_command(0.1).__len__() == 6   # 20 entries


def test_interleaved_transfers_from_two_sources(ap):
    a = DroneCanCodec(21).encode_esc_status(0, 111)
    b = DroneCanCodec(22).encode_esc_status(1, 222)
    order = [a[0], b[0], b[1], a[1], a[2], b[2]]
    outs = [ap.feed(f, 0.0) for f in order]
    assert outs[:4] == [None] * 4
    assert isinstance(outs[4], EscStatus) and (outs[4].source_node_id, outs[4].rpm) == (21, 111)
    assert isinstance(outs[5], EscStatus) and (outs[5].source_node_id, outs[5].rpm) == (22, 222)


def test_interrupted_transfer(ap, vessel):
    first = vessel.encode_esc_status(0, 1)     # tid 0
    second = vessel.encode_esc_status(0, 2)    # tid 1
    # sender stops after frame 0, then sends a whole new transfer: the new one decodes
    assert ap.feed(first[0], 0.0) is None
    out = feed_all(ap, second, 0.1)
    assert isinstance(out, EscStatus) and out.rpm == 2
    assert ap.partial_transfer_count == 1       # the abandoned one waits for its timeout...
    r = ap.feed(first[2], 0.2)                  # ...and its late last frame is out of toggle sequence
    assert isinstance(r, Reject) and r.reason is RejectReason.TRANSFER_ERROR
    assert ap.partial_transfer_count == 0
    # a lost middle frame: toggle sequence broken
    third = vessel.encode_esc_status(0, 3)
    assert ap.feed(third[0], 0.3) is None
    r = ap.feed(third[2], 0.3)
    assert isinstance(r, Reject) and r.reason is RejectReason.TRANSFER_ERROR
    # a restarted transfer (same id, new start frame) supersedes the partial one
    fourth = vessel.encode_esc_status(0, 4)
    assert ap.feed(fourth[0], 0.4) is None and ap.feed(fourth[1], 0.4) is None
    out = feed_all(ap, fourth, 0.4)
    assert isinstance(out, EscStatus) and out.rpm == 4 and ap.partial_transfer_count == 0


def test_partial_transfer_expires_by_now_s(ap, vessel):
    frames = vessel.encode_esc_status(0, 5)
    assert ap.feed(frames[0], 100.0) is None
    assert ap.feed(frames[1], 100.9) is None
    assert isinstance(ap.feed(frames[2], 101.0), EscStatus)      # 1.0 s after the start: still on time
    frames = vessel.encode_esc_status(0, 6)
    assert ap.feed(frames[0], 200.0) is None
    r = ap.feed(frames[1], 201.5)
    assert isinstance(r, Reject) and r.reason is RejectReason.TRANSFER_TIMEOUT
    assert ap.partial_transfer_count == 0
    # an unrelated frame also sweeps stale partials (no clock of its own)
    assert ap.feed(vessel.encode_esc_status(0, 7)[0], 300.0) is None
    assert ap.partial_transfer_count == 1
    assert isinstance(ap.feed(vessel.encode_node_status(1, 0, 0)[0], 301.1), NodeStatus)
    assert ap.partial_transfer_count == 0
    # a backwards clock jump beyond the timeout expires too
    assert ap.feed(vessel.encode_esc_status(0, 8)[0], 50.0) is None
    assert isinstance(ap.feed(vessel.encode_node_status(1, 0, 0)[0], 10.0), NodeStatus)
    assert ap.partial_transfer_count == 0


def test_partial_store_is_capped():
    rx = DroneCanCodec(VESSEL, max_partial_transfers=8)
    senders = [DroneCanCodec(src) for src in range(30, 60)]
    pending = [s.encode_esc_status(0, i) for i, s in enumerate(senders)]
    for fr in pending:
        assert rx.feed(fr[0], 0.0) is None
        assert rx.partial_transfer_count <= 8
    assert rx.partial_transfer_count == 8 and rx.evicted_count == 22
    r = rx.feed(pending[0][1], 0.0)            # evicted (oldest)
    assert isinstance(r, Reject) and r.reason is RejectReason.TRANSFER_ERROR
    out = feed_all(rx, pending[-1][1:])        # newest survived
    assert isinstance(out, EscStatus) and out.rpm == 29 and out.source_node_id == 59
    # random start frames of every kind never exceed the default cap
    rx = DroneCanCodec(VESSEL)
    rng = random.Random(3)
    for _ in range(5000):
        arb = msg_id(rng.choice(list(dc._KNOWN)), rng.randint(1, 127), rng.randint(0, 31))
        rx.feed(mk(arb, rng.randbytes(7) + bytes([0x80 | rng.randint(0, 31)])), rng.uniform(0, 0.5))
        assert rx.partial_transfer_count <= dc.DEFAULT_MAX_PARTIAL_TRANSFERS
    assert rx.partial_transfer_count == dc.DEFAULT_MAX_PARTIAL_TRANSFERS


def test_oversized_and_short_frames_in_transfer(ap, vessel):
    # actuator.Status is 8 payload bytes + 2 CRC = 2 frames; a third frame is too long
    frames = vessel.encode_actuator_status(RUDDER_ID, 0.1)
    arb = frames[0].arbitration_id
    assert ap.feed(frames[0], 0.0) is None
    filler = mk(arb, bytes(7) + bytes([0x20]))  # toggle 1, not end, 8 bytes
    r = ap.feed(filler, 0.0)
    assert isinstance(r, Reject) and r.reason is RejectReason.TRANSFER_ERROR and "exceeds" in r.detail
    assert ap.partial_transfer_count == 0
    # an endless continuation stream is bounded by the same check
    big = DroneCanCodec(OTHER, esc_index=19).encode_raw_command(0.3)   # 6 frames
    for f in big[:5]:
        ap.feed(f, 0.0)
    for i in range(20):
        r = ap.feed(mk(big[0].arbitration_id, bytes(7) + bytes([0x20 if i % 2 == 0 else 0x00])), 0.0)
    assert ap.partial_transfer_count == 0
    # a short non-final frame breaks the transfer
    frames = vessel.encode_esc_status(0, 9)
    assert ap.feed(frames[0], 0.0) is None
    r = ap.feed(mk(frames[1].arbitration_id, bytes(frames[1].data)[:4] + bytes([frames[1].data[-1]])), 0.0)
    assert isinstance(r, Reject) and r.reason is RejectReason.TRANSFER_ERROR
    # a short first frame of a multi-frame transfer too
    r = ap.feed(mk(frames[0].arbitration_id, bytes([1, 2, 3, 0x80])), 0.0)
    assert isinstance(r, Reject) and r.reason is RejectReason.TRANSFER_ERROR


def test_crc_corruption_rejected(ap, vessel):
    frames = vessel.encode_esc_status(0, 1000, voltage=12.0)
    data = bytearray(frames[1].data)
    data[2] ^= 0x10
    r = feed_all(ap, [frames[0], mk(frames[1].arbitration_id, data), frames[2]])
    assert isinstance(r, Reject) and r.reason is RejectReason.TRANSFER_ERROR and "CRC" in r.detail


# -------------------------------------------------------------- reject reasons
def _nan_rudder():
    cmd = dc.DT_ACTUATOR_COMMAND(actuator_id=RUDDER_ID, command_type=1, command_value=math.nan)
    return dc_frames(dc.DT_ARRAY_COMMAND(commands=[cmd]), AP)


def _inf_rudder():
    return raw_frames(dc.DT_ARRAY_COMMAND, bytes([RUDDER_ID, 1, 0x00, 0x7C]), AP)   # float16 +inf


def _esc_status_with(**kw):
    base = dict(error_count=0, voltage=12.0, current=1.0, temperature=300.0, rpm=10, power_rating_pct=1,
                esc_index=0)
    base.update(kw)
    return dc_frames(dc.DT_ESC_STATUS(**base), OTHER)


def _esc_status_inf_voltage():
    payload = bytearray(payload_of(dc.DT_ESC_STATUS(voltage=12.0, temperature=300.0)))
    payload[4:6] = bytes([0x00, 0xFC])          # voltage bytes 4..5 (after uint32 error_count): -inf
    return raw_frames(dc.DT_ESC_STATUS, payload, OTHER)


def _rudder_cmd(actuator_id, command_type, value):
    cmd = dc.DT_ACTUATOR_COMMAND(actuator_id=actuator_id, command_type=command_type, command_value=value)
    return dc_frames(dc.DT_ARRAY_COMMAND(commands=[cmd]), AP)


class _Junk:
    arbitration_id = property(lambda self: 1 / 0)


class _BadData:                 # duck-typed message whose data is not bytes
    arbitration_id = msg_id(341, 5)
    is_extended_id = True

    def __init__(self, data=(300, 1)):
        self.data = data


REJECT_CASES = [
    (RejectReason.MALFORMED, lambda: [None]),
    (RejectReason.MALFORMED, lambda: [42]),
    (RejectReason.MALFORMED, lambda: [_Junk()]),
    (RejectReason.MALFORMED, lambda: [_BadData()]),
    (RejectReason.MALFORMED, lambda: [_BadData(5)]),
    (RejectReason.MALFORMED, lambda: [_BadData("\xc0")]),
    (RejectReason.MALFORMED, lambda: [can.Message(arbitration_id=None, data=[1], is_extended_id=True)]),
    (RejectReason.REMOTE_OR_ERROR_FRAME, lambda: [can.Message(arbitration_id=msg_id(341, 5), is_remote_frame=True, dlc=8)]),
    (RejectReason.REMOTE_OR_ERROR_FRAME, lambda: [can.Message(arbitration_id=0, is_error_frame=True, data=b"\x01")]),
    (RejectReason.FD_FRAME, lambda: [can.Message(arbitration_id=msg_id(341, 5), data=bytes(8), is_fd=True)]),
    (RejectReason.STANDARD_ID, lambda: [mk(0x123, b"\x00\xc0", is_extended_id=False)]),
    (RejectReason.INVALID_ID, lambda: [mk(1 << 29, b"\xc0")]),
    (RejectReason.INVALID_ID, lambda: [mk(-1, b"\xc0")]),
    (RejectReason.WRONG_LENGTH, lambda: [mk(msg_id(341, 5), b"")]),
    (RejectReason.WRONG_LENGTH, lambda: [mk(msg_id(341, 5), bytes(9))]),
    (RejectReason.WRONG_LENGTH, lambda: [mk(msg_id(341, 5), bytes(64))]),
    (RejectReason.DLC_MISMATCH, lambda: [mk(msg_id(341, 5), bytes(7) + b"\xc0", dlc=7)]),
    (RejectReason.DLC_MISMATCH, lambda: [mk(msg_id(341, 5), bytes(7) + b"\xc0", dlc=15)]),
    (RejectReason.ANONYMOUS, lambda: [mk((16 << 24) | (0x1234 << 10) | (1 << 8), bytes(7) + b"\xc0")]),
    (RejectReason.OWN_NODE_ID, lambda: DroneCanCodec(VESSEL).encode_node_status(1, 0, 0)),
    (RejectReason.UNKNOWN_DATA_TYPE, lambda: [mk(msg_id(1063, 5), bytes(7) + b"\xc0")]),
    (RejectReason.UNKNOWN_DATA_TYPE, lambda: [mk(msg_id(0xFFFF, 5), b"\xc0")]),
    (RejectReason.TRANSFER_ERROR, lambda: [mk(msg_id(341, 5), bytes(7) + b"\xe0")]),     # toggle on first frame
    (RejectReason.TRANSFER_ERROR, lambda: [mk(msg_id(341, 5), bytes(7) + b"\x40")]),     # no start
    (RejectReason.TRANSFER_ERROR, lambda: raw_frames(dc.DT_NODE_STATUS, bytes(9), 5)),   # too long for its type
    (RejectReason.TRANSFER_TIMEOUT, None),                                             # see the test body
    (RejectReason.DECODE_ERROR, lambda: [mk(msg_id(341, 5), bytes(3) + b"\xc0")]),       # NodeStatus too short
    (RejectReason.DECODE_ERROR, lambda: [mk(msg_id(1030, AP), bytes(3) + b"\xc0")]),     # 1 cmd + 10 stray bits
    (RejectReason.DECODE_ERROR, lambda: raw_frames(dc.DT_RAW_COMMAND, bytes(36), AP)),   # 288 bits: stray bits
    (RejectReason.NON_FINITE, _nan_rudder),
    (RejectReason.NON_FINITE, _inf_rudder),
    (RejectReason.NON_FINITE, lambda: _esc_status_with(current=math.nan)),
    (RejectReason.NON_FINITE, _esc_status_inf_voltage),
    (RejectReason.NON_FINITE, lambda: dc_frames(dc.DT_ACTUATOR_STATUS(actuator_id=1, position=0.0,
                                                                      force=math.nan, speed=0.0), OTHER)),
    (RejectReason.OUT_OF_RANGE, lambda: _rudder_cmd(RUDDER_ID, 1, 3.2)),
    (RejectReason.OUT_OF_RANGE, lambda: _rudder_cmd(RUDDER_ID, 1, -100.0)),
    (RejectReason.OUT_OF_RANGE, lambda: dc_frames(dc.DT_ACTUATOR_STATUS(actuator_id=1, position=-4.0), OTHER)),
    (RejectReason.OUT_OF_RANGE, lambda: dc_frames(dc.DT_ACTUATOR_STATUS(actuator_id=1, power_rating_pct=110),
                                                  OTHER)),
    (RejectReason.OUT_OF_RANGE, lambda: _esc_status_with(temperature=-5.0)),
    (RejectReason.OUT_OF_RANGE, lambda: dc_frames(dc.DT_NODE_STATUS(mode=5), OTHER)),
    (RejectReason.NO_ENTRY_FOR_US, lambda: _rudder_cmd(RUDDER_ID + 1, 1, 0.2)),
    (RejectReason.NO_ENTRY_FOR_US, lambda: _rudder_cmd(RUDDER_ID, dc.COMMAND_TYPE_UNITLESS, 0.2)),
    (RejectReason.NO_ENTRY_FOR_US, lambda: dc_frames(dc.DT_RAW_COMMAND(cmd=[100] * ESC), AP)),
    (RejectReason.NO_ENTRY_FOR_US, lambda: raw_frames(dc.DT_RAW_COMMAND, b"", AP)),     # empty RawCommand
    (RejectReason.INVALID_NOW, None),
]


def test_every_reject_reason_is_covered():
    assert {r for r, _ in REJECT_CASES} == set(RejectReason)


@pytest.mark.parametrize("reason,make", REJECT_CASES, ids=[f"{r.name}-{i}" for i, (r, _) in enumerate(REJECT_CASES)])
def test_reject_reasons(vessel, reason, make):
    if reason is RejectReason.TRANSFER_TIMEOUT:
        frames = DroneCanCodec(AP, esc_index=5).encode_raw_command(0.2)
        assert vessel.feed(frames[0], 0.0) is None
        out = vessel.feed(frames[1], 1.01)
    elif reason is RejectReason.INVALID_NOW:
        frames = DroneCanCodec(AP).encode_rudder_command(0.1)
        for bad in (math.nan, math.inf, None, "soon"):
            r = vessel.feed(frames[0], bad)
            assert isinstance(r, Reject) and r.reason is reason
        out = r
    else:
        out = [vessel.feed(f, 0.0) for f in make()][-1]
    assert isinstance(out, Reject), out
    assert out.reason is reason, out
    assert not out and isinstance(out.detail, str)
    assert vessel.stats[reason] >= 1


def test_echo_is_counted_not_acted_on(vessel):
    frames = vessel.encode_esc_status(0, 5) + vessel.encode_node_status(1, 0, 0)
    outs = [vessel.feed(f, 0.0) for f in frames]
    assert all(isinstance(o, Reject) and o.reason is RejectReason.OWN_NODE_ID for o in outs)
    assert vessel.echo_count == 4 and vessel.partial_transfer_count == 0


def test_get_node_info_requests_decoded_other_services_ignored(vessel):
    # GetNodeInfo request (service id 1) to us from node 5, transfer id 3: the caller answers it
    arb = (16 << 24) | (1 << 16) | (1 << 15) | (VESSEL << 8) | 0x80 | 5
    assert vessel.feed(mk(arb, b"\xc3"), 0.0) == dc.GetNodeInfoRequest(5, VESSEL, 3, 16)
    # to another node: decoded too (a codec may serve several nodes), the caller checks dest_node_id
    arb = (16 << 24) | (1 << 16) | (1 << 15) | (99 << 8) | 0x80 | 5
    assert vessel.feed(mk(arb, b"\xc0"), 0.0).dest_node_id == 99
    # the request is empty: a longer one is a transfer error, never a partial transfer
    out = vessel.feed(mk(arb, bytes(7) + b"\x80"), 0.0)
    assert isinstance(out, Reject) and out.reason is RejectReason.TRANSFER_ERROR
    # a GetNodeInfo response, and any other service (here GetTransportStats, 4): ignored
    assert vessel.feed(mk(arb & ~(1 << 15), bytes(7) + b"\x80"), 0.0) is None
    assert vessel.feed(mk((16 << 24) | (4 << 16) | (1 << 15) | (VESSEL << 8) | 0x80 | 5, b"\xc0"), 0.0) is None
    assert vessel.partial_transfer_count == 0


def test_rudder_command_entry_selection(vessel):
    Cmd = dc.DT_ACTUATOR_COMMAND
    cmds = [Cmd(actuator_id=RUDDER_ID + 1, command_type=1, command_value=0.5),
            Cmd(actuator_id=RUDDER_ID, command_type=dc.COMMAND_TYPE_SPEED, command_value=2.0),
            Cmd(actuator_id=RUDDER_ID, command_type=1, command_value=-0.3),
            Cmd(actuator_id=0, command_type=1, command_value=math.nan)]   # not ours: ignored
    out = feed_all(vessel, dc_frames(dc.DT_ARRAY_COMMAND(commands=cmds), AP))   # 16 bytes: multi-frame
    assert isinstance(out, RudderCommand) and abs(out.rudder_rad + 0.3) <= 2.5e-4
    cmds.append(Cmd(actuator_id=RUDDER_ID, command_type=1, command_value=0.7))
    out = feed_all(vessel, dc_frames(dc.DT_ARRAY_COMMAND(commands=cmds), AP, tid=1))
    assert isinstance(out, RudderCommand) and abs(out.rudder_rad - 0.7) <= 2.5e-4   # last one wins
    # +-pi encodes above/below pi by float16 rounding at most one step: accepted
    out = feed_all(vessel, raw_frames(dc.DT_ARRAY_COMMAND, bytes([RUDDER_ID, 1]) +
                                      (tp.f16_from_f32(math.pi) + 1).to_bytes(2, "little"), AP))
    assert isinstance(out, RudderCommand) and math.pi < out.rudder_rad <= math.pi + dc.RUDDER_TOLERANCE_RAD


def test_results_are_frozen_and_rejects_falsy(ap, vessel):
    out = vessel.feed(ap.encode_rudder_command(0.1)[0], 0.0)
    assert out
    with pytest.raises(FrozenInstanceError):
        out.rudder_rad = 1.0
    assert not Reject(RejectReason.MALFORMED, "x")


def test_pure_no_bus_socket_or_clock(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("codec touched a bus, socket or clock")
    for mod, name in ((socket, "socket"), (socket, "create_connection"), (can, "Bus"),
                      (time, "monotonic"), (time, "time"), (time, "perf_counter")):
        monkeypatch.setattr(mod, name, boom)
    tx, rx = DroneCanCodec(AP, esc_index=6), DroneCanCodec(VESSEL, esc_index=6)
    frames = (tx.encode_raw_command(0.5) + tx.encode_rudder_command(0.2) + rx.encode_esc_status(0, 1)
              + rx.encode_actuator_status(0, 0.1) + rx.encode_node_status(0, 0, 0))
    for f in frames:
        (rx if f.arbitration_id & 0x7F == AP else tx).feed(f, 5.0)
    assert rx.stats["decoded"] == 2 and tx.stats["decoded"] == 3


# ------------------------------------------------------------------------ fuzz
FUZZ_FRAMES = max(60_000, fuzz_frames(100_000))  # enough to fill the partial-transfer cap
# bytes over the traced window, the last quarter of the frames: 100 kB over 15 000 frames
# catches a leak of 7 B a frame, as 200 kB over the last half of them did
MEMORY_SLACK = 100_000 * FUZZ_FRAMES // 60_000


def _valid_pool(rng: random.Random) -> list[list[can.Message]]:
    pool = []
    for src in (AP, 33, 77, VESSEL):           # VESSEL = echoes
        for esc in (0, 2, 6, 19):
            c = DroneCanCodec(src, esc_index=esc, rudder_actuator_id=RUDDER_ID)
            for _ in range(3):
                pool.append(c.encode_raw_command(rng.uniform(-1, 1)))
                pool.append(c.encode_rudder_command(rng.uniform(-3, 3)))
                pool.append(c.encode_actuator_status(RUDDER_ID, rng.uniform(-1, 1), 10.0, -1.0, 50))
                pool.append(c.encode_esc_status(ESC, rng.uniform(-3000, 3000), 24.0, 5.0, 300.0, 40, 3))
                pool.append(c.encode_node_status(rng.randrange(1000), 0, 0, 7))
    return pool


def _mutate(rng: random.Random, f: can.Message) -> can.Message:
    arb, data = f.arbitration_id, bytearray(f.data)
    kind = rng.randrange(7)
    if kind == 0 and data:
        i = rng.randrange(len(data))
        data[i] ^= 1 << rng.randrange(8)
    elif kind == 1 and data:
        data[-1] = rng.randrange(256)                     # random tail byte
    elif kind == 2:
        data = data[:rng.randrange(len(data) + 1)]        # truncated
    elif kind == 3:
        data += rng.randbytes(rng.randint(1, 60))        # lengthened (often illegal)
    elif kind == 4:
        arb ^= 1 << rng.randrange(29)                     # id bit flip
    elif kind == 5 and data:
        data[:-1] = rng.randbytes(len(data) - 1)           # random payload, valid tail
    else:
        return can.Message(arbitration_id=arb, data=bytes(data), is_extended_id=True,
                           dlc=rng.choice([len(data), rng.randrange(16)]))
    return can.Message(arbitration_id=arb, data=bytes(data), is_extended_id=True)


def _payload_mutant(rng: random.Random, frames: list[can.Message]) -> list[can.Message]:
    """Re-frame a valid transfer's payload after flipping bits in it: tail bytes and CRC stay
    valid, so the DSDL deserialiser itself gets the garbage (NaN/inf float16, bad modes, ...)."""
    arb = frames[0].arbitration_id
    body = b"".join(bytes(f.data[:-1]) for f in frames)
    payload = bytearray(body[2:] if len(frames) > 1 else body)
    for _ in range(rng.randint(1, 3)):
        if payload:
            payload[rng.randrange(len(payload))] ^= 1 << rng.randrange(8)
    if payload and rng.random() < 0.3:                   # an all-ones float16 exponent somewhere
        payload[rng.randrange(len(payload))] |= 0x7C
    if rng.random() < 0.2:
        payload = payload[:rng.randrange(len(payload) + 1)] if rng.random() < 0.5 else payload + rng.randbytes(3)
    dtype = dc._KNOWN[(arb >> 8) & 0xFFFF][0]
    return raw_frames(dtype, bytes(payload), arb & 0x7F, tid=frames[0].data[-1] & 0x1F, prio=arb >> 24)


def _fuzz_stream(rng: random.Random, pool):
    known = list(dc._KNOWN)
    while True:
        k = rng.random()
        if k < 0.55:                                      # noise: random ids and lengths
            ext = rng.random() < 0.7
            n = rng.randint(0, 8) if rng.random() < 0.93 else rng.randint(9, 64)
            yield can.Message(arbitration_id=rng.getrandbits(29 if ext else 11), data=rng.randbytes(n),
                              is_extended_id=ext)
        elif k < 0.75:                                    # known data types, random source/tail/payload
            arb = msg_id(rng.choice(known), rng.randrange(128), rng.randrange(32))
            if rng.random() < 0.1:
                arb |= 0x80
            n = 8 if rng.random() < 0.5 else rng.randint(1, 8)
            data = rng.randbytes(n - 1) + bytes([rng.choice([0x80, 0x00, 0x20, 0x40, 0x60, 0xC0,
                                                              rng.randrange(256)]) | rng.randrange(32)])
            yield can.Message(arbitration_id=arb, data=data, is_extended_id=True)
        elif k < 0.87:                                    # mutated valid transfers, frame level
            frames = list(rng.choice(pool))
            if len(frames) > 1 and rng.random() < 0.3:
                rng.shuffle(frames)
            for f in frames:
                if rng.random() < 0.1:
                    continue                              # lost frame
                yield _mutate(rng, f) if rng.random() < 0.5 else f
        elif k < 0.90:                                    # mutated payloads, valid framing and CRC
            yield from _payload_mutant(rng, rng.choice(pool))
        elif k < 0.915:                                   # valid transfers
            yield from rng.choice(pool)
        else:                                             # odd objects and flags
            j = rng.randrange(6)
            if j == 0:
                yield can.Message(arbitration_id=rng.getrandbits(29), is_remote_frame=True, dlc=rng.randrange(9))
            elif j == 1:
                yield can.Message(arbitration_id=rng.getrandbits(29), is_error_frame=True)
            elif j == 2:
                yield can.Message(arbitration_id=rng.getrandbits(29), data=rng.randbytes(rng.randint(0, 64)),
                                  is_fd=True)
            elif j == 3:
                yield rng.choice([None, 0, "frame", b"\x00", object(), _Junk()])
            elif j == 4:
                yield can.Message(arbitration_id=rng.choice([-5, 1 << 29, 1 << 40]), data=b"\xc0")
            else:
                yield can.Message(arbitration_id=msg_id(341, 5), data=bytes(8), dlc=rng.randrange(16))


def _finite_fields(obj) -> bool:
    for fld in fields(obj):
        v = getattr(obj, fld.name)
        vals = v if isinstance(v, tuple) else (v,)
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x):
                return False
    return True


def test_fuzz_never_raises_no_nan_memory_flat():
    pool = _valid_pool(random.Random(11))
    rng = random.Random(20240601)
    # Frames and clock are generated before tracing starts, so the traced memory is the
    # codec's own (and tracemalloc, which slows dronecan's allocation-heavy decoding ~5x,
    # does not also pay for the generator).
    stream = _fuzz_stream(rng, pool)
    frames = [next(stream) for _ in range(FUZZ_FRAMES)]
    now, clock = 0.0, []
    for _ in range(FUZZ_FRAMES):
        now += rng.uniform(0.0, 2e-3) if rng.random() < 0.999 else rng.choice([-5.0, 3.0])  # clock jumps
        clock.append(now)
    rx = DroneCanCodec(VESSEL, esc_index=ESC, rudder_actuator_id=RUDDER_ID)
    decoded_types: set[type] = set()
    max_partials = 0
    mem = []
    # Traced over the last quarter only (the rest fills the codec's tables, untraced, at 1/5
    # of the cost): what the last quarter allocated and still holds at the end is the growth.
    # Stricter than a traced whole run's end-minus-middle, where earlier objects freed in the
    # traced window would offset a leak.
    try:
        for i in range(FUZZ_FRAMES):
            if i == FUZZ_FRAMES - FUZZ_FRAMES // 4:
                gc.collect()
                before_stats, before = rx.stats.copy(), (rx.expired_count, rx.evicted_count)
                tracemalloc.start()
                mem.append(tracemalloc.get_traced_memory()[0])
            out = rx.feed(frames[i], clock[i])
            frames[i] = None                                   # drop our reference as we go
            if out is not None and not isinstance(out, Reject):
                decoded_types.add(type(out))
                assert _finite_fields(out), out
                if isinstance(out, RudderCommand):
                    assert abs(out.rudder_rad) <= math.pi + dc.RUDDER_TOLERANCE_RAD
                if isinstance(out, RawCommand):
                    assert -1.0 <= out.thrust <= 1.0 and all(abs(v) <= 8192 for v in out.raw)
            n = rx.partial_transfer_count
            assert n <= rx.max_partial_transfers
            max_partials = max(max_partials, n)
        gc.collect()
        mem.append(tracemalloc.get_traced_memory()[0])
    finally:
        tracemalloc.stop()
    print(f"\nfuzz: traced memory {mem[0]} -> {mem[1]} B (delta {mem[1] - mem[0]} B), max partials "
          f"{max_partials}, expired {rx.expired_count}, evicted {rx.evicted_count}, "
          f"outcomes {dict((str(k), v) for k, v in rx.stats.most_common())}")
    assert mem[1] - mem[0] <= MEMORY_SLACK, mem
    assert max_partials == rx.max_partial_transfers          # the cap was actually reached
    assert decoded_types == {RawCommand, RudderCommand, ActuatorStatus, EscStatus, NodeStatus}
    assert sum(rx.stats.values()) == FUZZ_FRAMES             # one outcome per frame
    assert rx.stats["decoded"] > FUZZ_FRAMES // 50 and rx.echo_count > FUZZ_FRAMES // 200
    assert rx.expired_count > 0 and rx.evicted_count > 0
    # the traced window had every kind of outcome the whole fuzz had (measured: all 18, 341
    # expiries, all 17 evictions), so a leak on any path shows in the traced memory
    window = {k for k, v in (rx.stats - before_stats).items() if v}
    assert window == {k for k, v in rx.stats.items() if v}, window
    assert rx.expired_count > before[0] and rx.evicted_count > before[1], before
    # the fuzz reached every reject reason except the caller-clock one
    assert {r for r in RejectReason if rx.stats[r]} == set(RejectReason) - {RejectReason.INVALID_NOW}, rx.stats


# ------------------------------------------------- ArduPilot's servo convention
RM = math.radians(35.0)  # a rudder hard-over: a UNITLESS command's +-1


def _ardupilot(node_id: int = VESSEL, **kw) -> DroneCanCodec:
    """Steering on SERVO1, throttle on SERVO3: actuator ids 1 and 3, UNITLESS."""
    return DroneCanCodec(node_id, rudder_actuator_id=1, thrust_actuator_id=3,
                         command_type=dc.COMMAND_TYPE_UNITLESS, rudder_full_scale_rad=RM, **kw)


def _servos(values: dict[int, float], command_type=dc.COMMAND_TYPE_UNITLESS, src: int = AP):
    """An ArrayCommand as ArduPilot's SRV_send_actuator builds it: one entry per
    servo output in CAN_D1_UC_SRV_BM, in channel order."""
    cmds = [dc.DT_ACTUATOR_COMMAND(actuator_id=a, command_type=command_type, command_value=v)
            for a, v in sorted(values.items())]
    return dc_frames(dc.DT_ARRAY_COMMAND(commands=cmds), src)


def test_ardupilot_array_command_with_other_servos_gives_our_two_entries():
    out = feed_all(_ardupilot(), _servos({1: -0.5, 2: 0.9, 3: 0.25, 4: -1.0}))
    assert isinstance(out, dc.ActuatorCommand)
    assert out.rudder_rad == pytest.approx(-0.5 * RM, abs=RM * 2 ** -11)
    assert out.thrust == pytest.approx(0.25, abs=2 ** -11)


def test_unitless_round_trip_clipped_and_in_actuator_order():
    tx, rx = _ardupilot(AP), _ardupilot()
    frames = tx.encode_rudder_command(-2 * RM, thrust=1.7)  # beyond full scale: clipped to -1 and 1
    assert len(frames) == 2  # two commands = 8 payload bytes: a 2-frame transfer
    t = tp.Transfer()
    t.from_frames([tp.Frame(m.arbitration_id, bytes(m.data)) for m in frames])
    assert [(c.actuator_id, c.command_type, float(c.command_value)) for c in t.payload.commands] == \
        [(1, dc.COMMAND_TYPE_UNITLESS, -1.0), (3, dc.COMMAND_TYPE_UNITLESS, 1.0)]
    for r, th in ((0.3, -0.4), (0.0, 0.0), (RM, -1.0)):
        out = feed_all(rx, tx.encode_rudder_command(r, thrust=th))
        assert out.rudder_rad == pytest.approx(r, abs=RM * 2 ** -11) and out.thrust == pytest.approx(th, abs=2 ** -11)
    # only the rudder: thrust None (the thrust then comes from elsewhere, or not at all)
    out = feed_all(rx, tx.encode_rudder_command(0.2))
    assert out.thrust is None and out.rudder_rad == pytest.approx(0.2, abs=RM * 2 ** -11)
    with pytest.raises(ValueError):
        tx.encode_rudder_command(0.1, thrust=math.nan)
    with pytest.raises(ValueError, match="thrust_actuator_id"):
        DroneCanCodec(AP).encode_rudder_command(0.1, thrust=0.5)


@pytest.mark.parametrize("values, ctype, reason", [
    ({1: 0.2, 3: 0.1}, dc.COMMAND_TYPE_POSITION, RejectReason.NO_ENTRY_FOR_US),   # the other type
    ({1: 0.2, 3: 0.1}, dc.COMMAND_TYPE_PWM, RejectReason.NO_ENTRY_FOR_US),
    ({0: 0.2, 2: 0.1}, dc.COMMAND_TYPE_UNITLESS, RejectReason.NO_ENTRY_FOR_US),   # other ids
    ({1: 1.01, 3: 0.1}, dc.COMMAND_TYPE_UNITLESS, RejectReason.OUT_OF_RANGE),     # beyond +-1
    ({1: 0.1, 3: -1.5}, dc.COMMAND_TYPE_UNITLESS, RejectReason.OUT_OF_RANGE),
    ({1: math.inf}, dc.COMMAND_TYPE_UNITLESS, RejectReason.OUT_OF_RANGE),      # dronecan saturates to 65504
])
def test_ardupilot_style_node_ignores_other_ids_and_types(values, ctype, reason):
    out = feed_all(_ardupilot(), _servos(values, ctype))
    assert isinstance(out, Reject) and out.reason is reason, out
    if reason is RejectReason.NO_ENTRY_FOR_US:  # the detail says what the command held
        assert "no UNITLESS command for actuator 1 or 3" in out.detail and "(it holds: " in out.detail


def test_position_codec_ignores_unitless_commands(vessel):
    out = feed_all(vessel, _servos({RUDDER_ID: 0.2}))
    assert isinstance(out, Reject) and out.reason is RejectReason.NO_ENTRY_FOR_US
    assert out.detail == f"ArrayCommand has no POSITION command for actuator {RUDDER_ID} (it holds: {RUDDER_ID} UNITLESS)"


@pytest.mark.parametrize("kw, match", [
    ({"command_type": dc.COMMAND_TYPE_PWM}, "command_type"),
    ({"command_type": dc.COMMAND_TYPE_UNITLESS}, "rudder_full_scale_rad"),
    ({"command_type": dc.COMMAND_TYPE_UNITLESS, "rudder_full_scale_rad": 0.0}, "rudder_full_scale_rad"),
    ({"thrust_actuator_id": 3}, "UNITLESS"),
    ({"thrust_actuator_id": 0, "command_type": dc.COMMAND_TYPE_UNITLESS, "rudder_full_scale_rad": RM}, "rudder's"),
])
def test_convention_arguments_checked(kw, match):
    with pytest.raises(ValueError, match=match):
        DroneCanCodec(AP, **kw)


# ------------------------------------------------------------- GetNodeInfo
def test_get_node_info_response_as_dronecan_reads_it(vessel):
    req = dc.GetNodeInfoRequest(source_node_id=100, dest_node_id=VESSEL, transfer_id=7, priority=30)
    uid = dc.node_unique_id("shiphil.emulator.rudder", VESSEL)
    frames = vessel.encode_get_node_info_response(req, name="shiphil.emulator.rudder", unique_id=uid,
                                                  software_version=(0, 1), hardware_version=(2, 3), uptime_sec=42,
                                                  health=dc.HEALTH_WARNING, vendor_specific_status_code=9)
    assert len(frames) > 1 and all(m.is_extended_id and len(m.data) <= 8 for m in frames)
    t = tp.Transfer()
    t.from_frames([tp.Frame(m.arbitration_id, bytes(m.data)) for m in frames])
    assert (t.service_not_message, t.request_not_response) == (True, False)
    assert (t.source_node_id, t.dest_node_id, t.transfer_id, t.transfer_priority) == (VESSEL, 100, 7, 30)
    r = t.payload
    assert r.name.decode() == "shiphil.emulator.rudder" and bytes(r.hardware_version.unique_id) == uid
    assert (r.software_version.major, r.software_version.minor) == (0, 1)
    assert (r.hardware_version.major, r.hardware_version.minor) == (2, 3)
    assert (r.status.uptime_sec, r.status.health, r.status.vendor_specific_status_code) == (42, 1, 9)
    # the next message transfers are not disturbed by answering (its transfer id is the request's)
    assert vessel.next_transfer_id(dc.DTID_NODE_STATUS) == 0
    # the codec's own request decoding, round trip through dronecan's request encoder
    q = tp.Transfer(transfer_id=5, source_node_id=100, dest_node_id=VESSEL, payload=dc.DT_GET_NODE_INFO.Request(),
                    transfer_priority=24, request_not_response=True, service_not_message=True)
    assert feed_all(vessel, to_messages(q)) == dc.GetNodeInfoRequest(100, VESSEL, 5, 24)


@pytest.mark.parametrize("kw, match", [
    ({"name": ""}, "node name"), ({"name": "Shiphil"}, "node name"), ({"name": "a" * 81}, "node name"),
    ({"unique_id": bytes(16)}, "unique_id"), ({"unique_id": b"\x01" * 15}, "unique_id"),
    ({"software_version": (256, 0)}, "major"),
])
def test_get_node_info_response_checks_its_fields(vessel, kw, match):
    req = dc.GetNodeInfoRequest(100, VESSEL, 0, 30)
    args = {"name": "x", "unique_id": b"\x01" * 16, **kw}
    with pytest.raises(ValueError, match=match):
        vessel.encode_get_node_info_response(req, **args)


def test_node_unique_ids_fixed_and_distinct():
    a, b = dc.node_unique_id("shiphil.emulator.rudder", 20), dc.node_unique_id("shiphil.emulator.esc", 21)
    assert a == dc.node_unique_id("shiphil.emulator.rudder", 20) and a != b and len(a) == 16 and any(a)
