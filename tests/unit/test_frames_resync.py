"""drivers/frames.py ``parse_datagram``: a datagram that does not split into
whole v2 frames gives what pymavlink's robust stream parser gives on a fresh
parser (``reset_parser`` + ``parse_stream``, the link's fallback before),
exactly: the same messages (type, id, sequence, source ids, the frame's
bytes, every field's value and Python type) and the same bad count, on
garbage, damaged frames, MAVLink 1 frames, signed frames, other types, and
frames cut by the end of the datagram. Bytes only, no sockets."""

from __future__ import annotations

import random
import struct

from drivers.frames import Record, parse_datagram
from pymavlink.dialects.v10 import common as mavlink1

from drivers.mav import crc16_mcrf4xx, mavlink2, new_mav, pack, reset_parser
from drivers.mavlink_codec import (
    HilCommand,
    VesselState,
    encode_gps,
    encode_heartbeat,
    encode_hil_actuator_controls,
    encode_state,
    encode_system_time,
    parse_stream,
)


def key(m) -> tuple:
    return (m.get_type(), m.get_msgId(), m.get_seq(), m.get_srcSystem(), m.get_srcComponent(),
            bytes(m.get_msgbuf()), repr([(f, getattr(m, f)) for f in m.get_fieldnames()]))  # fmt: skip


def reference(data: bytes) -> tuple[list, int]:
    mav = new_mav(255, 190)
    reset_parser(mav)
    return parse_stream(mav, data)


def frames(rng: random.Random) -> list[bytes]:
    tx = new_mav(1, 1)
    out = []
    for k in range(16):
        st = VesselState(20_000 * k, rng.uniform(-89, 89), rng.uniform(-179, 179), 0.0, rng.uniform(-5e4, 5e4),
                         rng.uniform(-5e4, 5e4), rng.uniform(-3, 3), rng.uniform(0, 9), rng.uniform(-2, 2),
                         rng.uniform(-0.5, 0.5), 0.1, 0.01, 3, rng.uniform(0, 5))  # fmt: skip
        out += [encode_gps(tx, st), *encode_state(tx, st),
                encode_hil_actuator_controls(tx, HilCommand(st.time_usec, rng.uniform(-1, 1), rng.uniform(-1, 1)))]
    out += [encode_heartbeat(tx, 11, 0), encode_system_time(tx, 1, 2),
            pack(tx, mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
            pack(tx, mavlink2.MAVLink_statustext_message(4, b"hello"))]
    signer = new_mav(1, 1)
    signer.signing.secret_key, signer.signing.sign_outgoing = bytes(32), True
    out += [pack(signer, mavlink2.MAVLink_attitude_message(5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.01)),
            pack(signer, mavlink2.MAVLink_heartbeat_message(11, 0, 0, 0, 4, 3))]
    v1 = mavlink1.MAVLink(None, srcSystem=1, srcComponent=1)  # MAVLink 1 frames: 0xFE, parsed as pymavlink does
    out += [bytes(mavlink1.MAVLink_heartbeat_message(11, 0, 0, 0, 4, 3).pack(v1)),
            bytes(mavlink1.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(v1))]
    return out


def recrc(f: bytearray) -> bytes:
    if f[0] == 0xFD and not f[2] & 1:
        cls = mavlink2.mavlink_map.get(f[7] | f[8] << 8 | f[9] << 16)
        if cls is not None:
            f[-2:] = struct.pack("<H", crc16_mcrf4xx(bytes(f[1:-2]) + bytes((cls.crc_extra,))))
    return bytes(f)


def damaged(rng: random.Random, f: bytes) -> bytes:
    b = bytearray(f)
    r = rng.random()
    if r < 0.2:
        b[rng.randrange(len(b))] = rng.randrange(256)
    elif r < 0.3:
        b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
    elif r < 0.4:
        del b[rng.randrange(len(b))]
    elif r < 0.45 and b[0] == 0xFD:
        b[2] |= 1 << rng.randrange(1, 8)  # an unknown incompatibility flag, CRC re-sealed
        return recrc(b)
    elif r < 0.5 and b[0] == 0xFD:
        b[7:10] = bytes((rng.randrange(256), rng.randrange(256), rng.randrange(2)))  # unknown ids, others
        return recrc(b) if rng.random() < 0.5 else bytes(b)
    elif r < 0.55:
        b[1] = rng.randrange(256)  # the length byte
    elif r < 0.6:
        return bytes(b[: rng.randrange(1, len(b))])  # cut short
    return bytes(b)


def datagram(rng: random.Random, pool: list[bytes]) -> bytes:
    parts = []
    for _ in range(rng.randint(1, 5)):
        r = rng.random()
        if r < 0.3:
            parts.append(rng.randbytes(rng.randint(1, 200)))
        elif r < 0.4:
            parts.append(bytes(rng.choice((0xFD, 0xFE)) for _ in range(rng.randint(1, 4))))  # magic runs
        elif r < 0.7:
            parts.append(damaged(rng, rng.choice(pool)))
        else:
            parts.append(rng.choice(pool))
    return b"".join(parts)


def test_equal_to_pymavlinks_stream_parser_on_a_fresh_parser():
    rng = random.Random(2026)
    pool = frames(rng)
    mav = new_mav(255, 190)
    total_good = total_bad = with_records = v1 = signed = 0
    for _ in range(6000):
        data = datagram(rng, pool)
        want, want_bad = reference(data)
        got, got_bad = parse_datagram(mav, data)
        assert got_bad == want_bad, data.hex()
        assert [key(m) for m in got] == [key(m) for m in want], data.hex()
        total_good += len(got)
        total_bad += got_bad
        with_records += any(isinstance(m, Record) for m in got)
        v1 += sum(bytes(m.get_msgbuf())[0] == 0xFE for m in got)
        signed += sum(bool(m.get_signed()) or len(m.get_msgbuf()) > 12 + m.get_msgbuf()[1] for m in got)
    # the corpus exercises both outcomes, the fast records, MAVLink 1 and signed frames
    assert total_good > 5000 and total_bad > 8000 and with_records > 2000 and v1 > 50 and signed > 50


def test_edge_cases():
    tx = new_mav(1, 1)
    att = encode_state(tx, VesselState(1000, 10.0, 20.0, 0.0, 1.0, 2.0, 0.1, 1.0, 0.0, 0.0, 0.0, 0.0, 3, 1.0))[0]
    cases = [b"", b"\x00", b"\xfd", b"\xfd\x05", b"\xfe", b"\xfe\x00\x00", b"\x00" * 300, b"\xfd" * 40,
             b"junk" + att, att + b"junk", att + att[:-1], att[:5] + att, b"\xfe" + att, att + b"\xfd\x00"]
    for data in cases:
        want, want_bad = reference(data)
        got, got_bad = parse_datagram(new_mav(255, 190), data)
        assert (got_bad, [key(m) for m in got]) == (want_bad, [key(m) for m in want]), data.hex()
    # a frame after garbage is found and is a record (the hot path's type)
    got, n_bad = parse_datagram(new_mav(255, 190), b"junk" + att)
    assert n_bad == 1 and len(got) == 1 and isinstance(got[0], Record)


def test_random_bytes_never_raise():
    rng = random.Random(7)
    mav = new_mav(255, 190)
    for _ in range(3000):
        data = rng.randbytes(rng.randint(0, 400))
        msgs, n_bad = parse_datagram(mav, data)
        want, want_bad = reference(data)  # and gives what pymavlink's parser gives
        assert (n_bad, [key(m) for m in msgs]) == (want_bad, [key(m) for m in want]), data.hex()
