"""drivers/frames.py: the hot-path decoder is pymavlink's decode, field for field,
accept for accept (bytes only, no sockets).

The reference is pymavlink's own stream parser (``parse_stream`` on a fresh
MAVLink object) of the same bytes. Every comparison is exact: the type, id,
sequence, source ids, the frame's bytes, and every field's value and Python
type (``repr``, so ints stay ints, arrays lists, NaN compared as NaN).
"""

from __future__ import annotations

import pickle
import random
import struct

import pytest

from drivers.frames import FAST_TYPES, UNPACKERS, FrameUnpacker, Record, decode_datagram, decode_frames
from drivers.mav import crc16_mcrf4xx, mavlink2, new_mav, pack
from drivers.mavlink_codec import (
    HilCommand,
    VesselState,
    decode_hil_actuator_controls,
    decode_manual_control,
    encode_gps,
    encode_heartbeat,
    encode_hil_actuator_controls,
    encode_manual_control,
    encode_state,
    encode_system_time,
    parse_stream,
)
from drivers.mavlink_link import v2_frames

FAST_CLASSES = [mavlink2.mavlink_map[getattr(mavlink2, f"MAVLINK_MSG_ID_{t}")] for t in FAST_TYPES]


def key(m) -> tuple:
    """Everything a consumer can read from a decoded message, exactly."""
    return (m.get_type(), m.get_msgId(), m.get_seq(), m.get_srcSystem(), m.get_srcComponent(),
            bytes(m.get_msgbuf()), repr([(f, getattr(m, f)) for f in m.get_fieldnames()]))  # fmt: skip


def reference(data: bytes) -> tuple[list, int]:
    """pymavlink's stream parser on these bytes alone."""
    return parse_stream(new_mav(255, 190), data)


def seal(cls, payload: bytes, seq: int = 0, sysid: int = 1, compid: int = 1, flags: int = 0,
         msgid: int | None = None) -> bytes:
    """An unsigned v2 frame of ``payload`` as given (no trimming), its CRC good for ``cls``."""
    mid = cls.id if msgid is None else msgid
    head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), flags, 0, seq, sysid, compid, mid & 0xFFFF, mid >> 16)
    crc = crc16_mcrf4xx(head[1:] + payload + bytes((cls.crc_extra,)))
    return head + payload + struct.pack("<H", crc)


def random_payload(rng: random.Random, cls) -> bytes:
    """Random bytes (every bit pattern: NaN, inf, negative zero, extremes), often
    with a zero tail trimmed as MAVLink 2 does, sometimes cut or extended."""
    size = cls.unpacker.size
    p = bytearray(rng.randbytes(size))
    r = rng.random()
    if r < 0.4:  # trailing fields zero, trimmed as a sender does (at least one byte kept)
        cut = rng.randrange(0, size)
        p[cut:] = bytes(size - cut)
        p = p.rstrip(b"\x00") or p[:1]
    elif r < 0.5:  # all zero: one byte on the wire
        p = bytearray(1)
    elif r < 0.6:  # a truncation that is not a zero tail (a sender's bug): padded by the receiver
        p = p[: rng.randrange(0, size)]
    elif r < 0.7:  # longer than this dialect's type (a newer dialect's extensions): cut by the receiver
        p += rng.randbytes(rng.randrange(1, 255 - size + 1)) if size < 255 else b""
    return bytes(p)


@pytest.mark.parametrize("cls", FAST_CLASSES, ids=lambda c: c.msgname)
def test_every_field_as_pymavlink_decodes_it(cls):
    rng = random.Random(cls.id)
    u = UNPACKERS[cls.id]
    for k in range(300):
        frame = seal(cls, random_payload(rng, cls), seq=k % 256, sysid=rng.randrange(256), compid=rng.randrange(256))
        (want,), n_bad = reference(frame)
        assert n_bad == 0
        got = u.unpack(frame)
        assert isinstance(got, Record) and key(got) == key(want)
        (again,), n_bad = decode_frames(new_mav(2, 2), [frame])
        assert n_bad == 0 and key(again) == key(got)


@pytest.mark.parametrize("cls", FAST_CLASSES, ids=lambda c: c.msgname)
def test_values_packed_by_pymavlink_round_trip(cls):
    """Frames pymavlink packs from field values (its own zero-tail trimming)."""
    from tests.unit.test_mavlink_codec import _random_fields

    rng = random.Random(100 + cls.id)
    tx = new_mav(3, 4)
    for k in range(150):
        frame = pack(tx, cls(*_random_fields(rng, cls, zero=k == 0)))
        (want,), _ = reference(frame)
        assert key(UNPACKERS[cls.id].unpack(frame)) == key(want)


def test_every_type_of_the_dialect_unpacks_as_pymavlink():
    """The unpacker is built from pymavlink's layout of a type, whatever the type
    (arrays, strings, extensions): all of common.xml, random payloads."""
    rng = random.Random(21)
    for cls in mavlink2.mavlink_map.values():
        u = FrameUnpacker(cls)
        for _ in range(8):
            frame = seal(cls, random_payload(rng, cls), seq=rng.randrange(256))
            (want,), _ = reference(frame)
            assert key(u.unpack(frame)) == key(want), cls.msgname


def test_refuses_what_pymavlink_refuses():
    """A bad CRC, another type's id, a wrong length, a flag: None, never an exception."""
    tx = new_mav(1, 1)
    att = FrameUnpacker(mavlink2.MAVLink_attitude_message)
    good = pack(tx, mavlink2.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
    assert att.unpack(good) is not None
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0x01
    other = encode_heartbeat(tx, 11, 0)
    assert att.unpack(bytes(bad_crc)) is None and reference(bytes(bad_crc)) == ([], 1)
    assert att.unpack(other) is None  # not an ATTITUDE
    assert att.unpack(good[:-1]) is None and att.unpack(good + b"\x00") is None and att.unpack(b"") is None
    flagged = seal(mavlink2.MAVLink_attitude_message, good[10:-2], flags=0x02)
    assert att.unpack(flagged) is None and decode_frames(new_mav(2, 2), [flagged]) == ([], 1)


def test_records_read_as_pymavlink_messages():
    tx = new_mav(7, 9)
    st = VesselState(20_000, 52.0, 4.0, 0.0, 100.0, 20.0, 0.1, 9.8, 0.05, 0.001, 0.1, 0.01, 3, 0.02)
    frames = [encode_gps(tx, st), *encode_state(tx, st)[:3], encode_hil_actuator_controls(tx, HilCommand(20_000, 0.3, -0.1)),
              encode_manual_control(tx, 7, 0.5, -0.25), encode_heartbeat(tx, 11, 0)]  # fmt: skip
    recs, n_bad = decode_frames(new_mav(2, 2), frames)
    assert n_bad == 0 and all(isinstance(r, Record) for r in recs)
    assert [r.get_type() for r in recs] == ["GPS_RAW_INT", "GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED",
                                            "HIL_ACTUATOR_CONTROLS", "MANUAL_CONTROL", "HEARTBEAT"]  # fmt: skip
    want, _ = reference(b"".join(frames))
    assert [r.to_dict() for r in recs] == [m.to_dict() for m in want]
    assert [r.get_seq() for r in recs] == [0, 1, 2, 3, 5, 6, 7]  # HIGHRES_IMU (4) left out
    assert recs[3].x == pytest.approx(100.0) and recs[0].fix_type == 3 and recs[6].type == 11
    assert str(recs[2]) == str(want[2]) and not recs[2].get_signed()
    assert decode_hil_actuator_controls(recs[4]) == decode_hil_actuator_controls(want[4]) == HilCommand(
        20_000, pytest.approx(0.3), pytest.approx(-0.1))
    assert decode_manual_control(recs[5]) == decode_manual_control(want[5])
    assert pickle.loads(pickle.dumps(recs[4])) == recs[4]


def sample_pool(rng: random.Random) -> list[bytes]:
    tx = new_mav(1, 1)
    pool = []
    for k in range(32):
        st = VesselState(20_000 * k, rng.uniform(-89, 89), rng.uniform(-179, 179), 0.0, rng.uniform(-5e4, 5e4),
                         rng.uniform(-5e4, 5e4), rng.uniform(-3, 3), rng.uniform(0, 9), rng.uniform(-2, 2),
                         rng.uniform(-0.5, 0.5), 0.1, 0.01, rng.choice((0, 2, 3, 6)), rng.uniform(0, 5))  # fmt: skip
        pool += [encode_gps(tx, st), *encode_state(tx, st),
                 encode_hil_actuator_controls(tx, HilCommand(st.time_usec, rng.uniform(-1, 1), rng.uniform(-1, 1))),
                 encode_manual_control(tx, 1, rng.uniform(-1, 1), rng.uniform(-1, 1))]  # fmt: skip
    pool += [encode_heartbeat(tx, 11, 0), encode_system_time(tx, 1, 2)]
    signer = new_mav(1, 1)
    signer.signing.secret_key, signer.signing.sign_outgoing = bytes(32), True
    pool.append(pack(signer, mavlink2.MAVLink_attitude_message(5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.01)))
    pool.append(pack(signer, mavlink2.MAVLink_heartbeat_message(11, 0, 0, 0, 4, 3)))
    return pool


def recrc(frame: bytearray) -> bytes:
    """An unsigned frame's CRC recomputed for its (possibly altered) id and bytes."""
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    cls = mavlink2.mavlink_map.get(msgid)
    if cls is not None:
        frame[-2:] = struct.pack("<H", crc16_mcrf4xx(bytes(frame[1:-2]) + bytes((cls.crc_extra,))))
    return bytes(frame)


def test_datagrams_decode_as_the_stream_parser_with_exact_counters():
    """Datagrams of whole v2 frames, valid and damaged (bit flips, unknown ids,
    incompatibility flags, payloads altered and re-sealed, signed frames): the
    same messages field for field, the same bad count as pymavlink's stream
    parser, and the skipped count of the header walk, with and without a
    ``wanted`` set. Damaged framing: None (the link then parses a stream)."""
    rng = random.Random(13)
    pool = sample_pool(rng)
    hot = frozenset((30, 32, 24, 0))
    split = bad = refused = 0
    for _ in range(2000):
        frames = []
        for _ in range(rng.randint(1, 6)):
            f = bytearray(rng.choice(pool))
            r = rng.random()
            if r < 0.15:
                f[rng.randrange(3, len(f))] ^= 1 << rng.randrange(8)  # CRC fails (or a header field changed)
            elif r < 0.25:
                f[7:10] = (rng.randrange(256), rng.randrange(256), 0)  # unknown id, or another type: CRC fails
            elif r < 0.3 and not f[2] & 1:
                f[2] |= 1 << rng.randrange(1, 8)  # an incompatibility flag we do not know, CRC re-sealed
                f = bytearray(recrc(f))
            elif r < 0.4 and not f[2] & 1:
                f[10 + rng.randrange(f[1])] = rng.randrange(256)
                f = bytearray(recrc(f))  # CRC re-sealed: reaches the unpacker
            elif r < 0.45 and not f[2] & 1:
                f[7:10] = rng.choice((b"\x1e\x00\x00", b"\x20\x00\x00", b"\x5d\x00\x00", b"\x18\x00\x00"))
                f = bytearray(recrc(f))  # another hot type's id on this payload, re-sealed
            elif r < 0.5:
                f[1] = rng.randrange(256)  # the length byte: framing breaks, or another frame boundary
            frames.append(bytes(f))
        data = b"".join(frames)
        wanted = rng.choice((None, hot))
        kept = v2_frames(data, wanted)
        got = decode_datagram(new_mav(255, 190), data, wanted)
        if kept is None:
            assert got is None
            refused += 1
            continue
        split += 1
        want, want_bad = reference(b"".join(kept[0]))
        msgs, n_bad, skipped = got
        assert (n_bad, skipped) == (want_bad, kept[1])
        assert [key(m) for m in msgs] == [key(m) for m in want]
        by_frame, by_frame_bad = decode_frames(new_mav(255, 190), kept[0])
        assert by_frame_bad == n_bad and [key(m) for m in by_frame] == [key(m) for m in msgs]
        bad += n_bad
    assert split > 1200 and bad > 250 and refused > 50


def test_random_bytes_never_raise():
    rng = random.Random(14)
    mav = new_mav(255, 190)
    heads = [bytes([0xFD, n, 0, 0, 0, 1, 1, i, 0, 0]) for n, i in ((28, 30), (28, 32), (81, 93), (9, 0), (52, 24))]
    split = 0
    for _ in range(5000):
        data = rng.choice(heads) + rng.randbytes(rng.randrange(0, 120))
        out = decode_datagram(mav, data)
        if out is not None:  # whole v2 frames by their headers: what pymavlink's parser gives
            want, want_bad = reference(data)
            assert (out[1], out[2], [key(m) for m in out[0]]) == (want_bad, 0, [key(m) for m in want]), data.hex()
            split += 1
    assert split > 20, split  # the comparison was made (35 times of 5000 here)


def test_command_decoders_give_the_same_answer_on_records_and_messages():
    """decode_hil_actuator_controls / decode_manual_control on a record and on
    pymavlink's message of the same frame: the same command or the same None
    (random payloads: NaN, out of range, disarmed, truncated)."""
    rng = random.Random(15)
    for cls, decode in ((mavlink2.MAVLink_hil_actuator_controls_message, decode_hil_actuator_controls),
                        (mavlink2.MAVLink_manual_control_message, decode_manual_control)):  # fmt: skip
        answers = set()
        for k in range(1500):
            payload = bytearray(random_payload(rng, cls))
            if cls.id == 93 and k % 2 and len(payload) >= 16:  # plausible controls[0..1] in [-1, 1]
                payload[16:24] = struct.pack("<ff", rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2))
            frame = seal(cls, bytes(payload))
            (want,), _ = reference(frame)
            got = UNPACKERS[cls.id].unpack(frame)
            a, b = decode(got), decode(want)
            assert repr(a) == repr(b)
            answers.add(a is None)
        assert answers == {True, False}
