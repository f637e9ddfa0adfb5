"""MAVLink 2 frames decoded without pymavlink's message objects: the receivers' hot path.

pymavlink's ``MAVLink.decode`` builds a message object per frame (its header
object, lists, the constructor's keyword handling): 5-10 us a frame here. For
the few message types the bridge receives every step, :class:`FrameUnpacker`
does the same checks on the frame's bytes and gives a light record instead:

* the CRC-16/MCRF4XX over the header (after the magic byte), the payload and
  the type's ``crc_extra`` (pymavlink's fastcrc when installed, else its
  ``x25crc``);
* MAVLink 2's trailing-zero truncation: a payload shorter than the type's is
  padded with zeros, a longer one cut to the type's length (pymavlink's rules);
* the values as pymavlink's ``struct`` layout of the type unpacks them, arrays
  as lists and strings up to their first NUL as ASCII, as pymavlink gives them.

A record (:class:`Record`) is a tuple with the message's field names as
attributes (``rec.x``, ``rec.controls``) and pymavlink's accessors
``get_type()``, ``get_msgId()``, ``get_seq()``, ``get_srcSystem()``,
``get_srcComponent()``, ``get_msgbuf()``, ``get_fieldnames()``,
``get_signed()`` and ``to_dict()``. It is not a ``MAVLink_message``: it cannot
be packed again; the frame it came from is ``get_msgbuf()``.

Signed frames, frames with an incompatibility flag, and every type not in
:data:`FAST_TYPES` go through pymavlink's ``decode`` as before
(:func:`decode_frames`); UNKNOWN_<id> and BAD_DATA are discarded and counted.
tests/unit/test_frames.py holds this path equal to pymavlink's on every field
and on every accept/reject.

A datagram that does not split cleanly into frames (garbage, a damaged
header, a MAVLink 1 frame) goes to :func:`parse_datagram`: pymavlink's robust
stream parser's outcome on a fresh parser (the same frames found, the same
BAD_DATA count), without its byte-by-byte Python walk: the next magic byte is
found with ``re``, a frame of an unknown id or with a bad CRC is refused
before any message object is made, the hot-path types are records.
tests/unit/test_frames_resync.py holds it equal to pymavlink's parser.
"""

from __future__ import annotations

import re
from typing import Any, Iterable

from drivers.mav import MAVLink, crc16_mcrf4xx, mavlink2

try:  # the C accessor namedtuple uses; a property of an itemgetter otherwise
    from collections import _tuplegetter  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover - other Pythons
    from operator import itemgetter as _itemgetter

    def _tuplegetter(index: int, doc: str) -> Any:
        return property(_itemgetter(index), doc=doc)


__all__ = [
    "FAST_TYPES",
    "FrameUnpacker",
    "Record",
    "UNPACKERS",
    "decode_datagram",
    "decode_frames",
    "parse_datagram",
]

_MAGIC_V2 = 0xFD
_MAGIC_V1 = 0xFE
_MAGIC = re.compile(b"[\xfd\xfe]")  # where pymavlink's parser resynchronises
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_HEADER = 4  # the record's leading items: seq, srcSystem, srcComponent, frame

#: the message types decoded here: what the autopilot takes from a vessel and
#: what the vessel takes from the autopilot
FAST_TYPES = (
    "HEARTBEAT",
    "GPS_RAW_INT",
    "GLOBAL_POSITION_INT",
    "ATTITUDE",
    "LOCAL_POSITION_NED",
    "HIL_ACTUATOR_CONTROLS",
    "MANUAL_CONTROL",
)


class Record(tuple):
    """A decoded frame: ``(seq, srcSystem, srcComponent, frame, *values)``, the
    values under the message's field names (one subclass per message type)."""

    __slots__ = ()
    _type = ""
    _msgid = -1
    _fieldnames: tuple[str, ...] = ()

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:
        return self._msgid

    def get_seq(self) -> int:
        return self[0]

    def get_srcSystem(self) -> int:
        return self[1]

    def get_srcComponent(self) -> int:
        return self[2]

    def get_msgbuf(self) -> bytes:
        return self[3]

    def get_fieldnames(self) -> list[str]:
        return list(self._fieldnames)

    def get_signed(self) -> bool:
        return False  # signed frames are pymavlink's

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"mavpackettype": self._type}
        d.update(zip(self._fieldnames, (getattr(self, n) for n in self._fieldnames)))
        return d

    def __repr__(self) -> str:
        return f"{self._type} {{{', '.join(f'{n} : {getattr(self, n)!r}' for n in self._fieldnames)}}}"

    def __reduce__(self):  # pickles as the tuple it is, rebuilt into its type
        return (_rebuild, (self._msgid, tuple(self)))


def _rebuild(msgid: int, items: tuple) -> Record:
    return UNPACKERS[msgid].record(items) if msgid in UNPACKERS else FrameUnpacker(
        mavlink2.mavlink_map[msgid]).record(items)


class FrameUnpacker:
    """One message type's MAVLink 2 frames -> :class:`Record` (or None when the
    frame is not a good one of this type), from pymavlink's own description of
    the type (``unpacker``, ``crc_extra``, ``orders``, ``lengths``).

        ATT = FrameUnpacker(mavlink2.MAVLink_attitude_message)
        rec = ATT.unpack(frame)          # None: not a valid unsigned ATTITUDE frame
        rec.yaw, rec.get_seq()
    """

    def __init__(self, cls: type) -> None:
        self.cls = cls
        self.msgid = cls.id
        self.name = cls.msgname
        self._struct = cls.unpacker
        self.size = cls.unpacker.size
        self._extra = bytes((cls.crc_extra,))
        self._zeros = bytes(self.size)
        fmt = cls.unpacker.format
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        codes = re.findall(r"\d*([a-zA-Z?])", fmt)  # one per wire field ("16f", "s")
        if len(codes) != len(cls.lengths):
            raise ValueError(f"{self.name}: format {fmt!r} does not match its {len(cls.lengths)} fields")
        starts, k = [], 0  # each wire field's first unpacked item
        for ln in cls.lengths:
            starts.append(k)
            k += ln
        names = list(cls.fieldnames)
        attrs: dict[str, Any] = {"__slots__": (), "_type": self.name, "_msgid": self.msgid,
                                 "_fieldnames": tuple(names)}
        if all(ln == 1 for ln in cls.lengths) and "s" not in codes:
            # the values stay in wire order; each name reads its wire position
            self._regroup = None
            for i, name in enumerate(names):
                attrs[name] = _tuplegetter(_HEADER + cls.orders[i], name)
        else:
            # pymavlink's rules: in the field names' order, a string up to its first
            # NUL as ASCII (its constructor's), one item as it is, more items as a list
            plan = []
            for i, name in enumerate(names):
                w = cls.orders[i]
                ln = cls.lengths[w]
                plan.append((starts[w], ln, 1 if codes[w] == "s" else 0 if ln == 1 else 2))
                attrs[name] = _tuplegetter(_HEADER + i, name)

            def regroup(t: tuple, plan: tuple = tuple(plan)) -> list:
                return [t[s] if kind == 0 else list(t[s:s + ln]) if kind == 2
                        else t[s].split(b"\x00", 1)[0].decode("ascii", errors="replace") for s, ln, kind in plan]

            self._regroup = regroup
        self.record = type(f"{self.name.title().replace('_', '')}Record", (Record,), attrs)

    def at(self, data: bytes, i: int, n: int) -> Record | None:
        """The unsigned frame of this type at ``data[i:i + 12 + n]`` (``n`` its payload
        length, the caller's framing checked), or None when its CRC fails."""
        end = i + 10 + n
        if crc16_mcrf4xx(data[i + 1:end] + self._extra) != data[end] | data[end + 1] << 8:
            return None
        if n >= self.size:
            t = self._struct.unpack_from(data, i + 10)
        else:  # MAVLink 2 dropped the payload's trailing zeros
            t = self._struct.unpack(data[i + 10:end] + self._zeros[n:])
        if self._regroup is not None:
            t = self._regroup(t)
        return self.record((data[i + 4], data[i + 5], data[i + 6], data[i:end + 2], *t))

    def unpack(self, frame: bytes) -> Record | None:
        """One whole frame: None unless it is an unsigned MAVLink 2 frame of this
        type, without incompatibility flags, of a consistent length, with a good CRC."""
        if len(frame) < 12 or frame[0] != _MAGIC_V2 or frame[2] != 0:
            return None
        n = frame[1]
        if len(frame) != 12 + n or (frame[7] | frame[8] << 8 | frame[9] << 16) != self.msgid:
            return None
        return self.at(frame, 0, n)


#: message id -> its unpacker, for :data:`FAST_TYPES`
UNPACKERS: dict[int, FrameUnpacker] = {
    u.msgid: u for u in (FrameUnpacker(mavlink2.mavlink_map[getattr(mavlink2, f"MAVLINK_MSG_ID_{t}")])
                         for t in FAST_TYPES)
}


def _pymavlink(mav: MAVLink, frame: bytes) -> Any | None:
    """pymavlink's decode of one whole frame: the message, or None when it is
    refused (incompatibility flags, CRC, length, signature) or not trusted
    (UNKNOWN_<id> comes back before any CRC check)."""
    if frame[2] & ~_SIGNED:  # what pymavlink's robust stream parser turns into BAD_DATA
        return None
    try:
        m = mav.decode(bytearray(frame))
    except Exception:  # MAVError: bad CRC, length, signature, payload
        return None
    mtype = m.get_type()
    if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
        return None
    return m


def decode_frames(mav: MAVLink, frames: Iterable[bytes], signed_ok: bool = False) -> tuple[list[Any], int]:
    """Decode whole MAVLink 2 frames one by one: ``(good_messages, n_bad)``; the
    types of :data:`FAST_TYPES` as records, the others (and signed frames) by
    pymavlink. ``signed_ok``: the signed frames' signatures were checked by the
    caller (drivers/signing.py): those of FAST_TYPES are decoded here too, their
    13 signature bytes past the CRC ignored. Never raises."""
    msgs: list[Any] = []
    n_bad = 0
    fast = UNPACKERS
    for f in frames:
        flags = f[2] if len(f) >= 12 else -1
        u = fast.get(f[7] | f[8] << 8 | f[9] << 16) if flags == 0 or (signed_ok and flags == _SIGNED) else None
        if u is None:
            m = _pymavlink(mav, f)
        elif flags == 0:
            m = u.unpack(f)
        else:  # signed, checked: the frame's CRC and payload as an unsigned one's
            m = u.at(f, 0, f[1]) if len(f) == 25 + f[1] and u.msgid == (f[7] | f[8] << 8 | f[9] << 16) else None
        if m is None:
            n_bad += 1
        else:
            msgs.append(m)
    return msgs, n_bad


def decode_datagram(mav: MAVLink, data: bytes, wanted: frozenset[int] | None = None
                    ) -> tuple[list[Any], int, int] | None:
    """A datagram of whole MAVLink 2 frames: ``(good_messages, n_bad, n_skipped)``
    with only the ``wanted`` message ids decoded (all when None), or None when
    it does not split cleanly into v2 frames by their headers (then the caller
    parses it as a stream, so nothing is lost to a bad header). Never raises."""
    n = len(data)
    starts = []
    i = 0
    while i < n:  # the framing first: a datagram decodes whole or not at all
        if data[i] != _MAGIC_V2 or i + 10 > n:
            return None
        starts.append(i)
        i += 12 + data[i + 1] + (13 if data[i + 2] & _SIGNED else 0)
        if i > n:
            return None
    msgs: list[Any] = []
    n_bad = skipped = 0
    fast = UNPACKERS
    for i in starts:
        msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        if wanted is not None and msgid not in wanted:
            skipped += 1
            continue
        u = fast.get(msgid) if data[i + 2] == 0 else None
        if u is not None:
            m = u.at(data, i, data[i + 1])
        else:
            m = _pymavlink(mav, data[i:i + 12 + data[i + 1] + (13 if data[i + 2] & _SIGNED else 0)])
        if m is None:
            n_bad += 1
        else:
            msgs.append(m)
    return msgs, n_bad, skipped


_MAP = mavlink2.mavlink_map


def _checked(mav: MAVLink, frame: bytes, msgid: int) -> Any | None:
    """A whole v1 or v2 frame (v2 without incompatibility flags but signing) of a
    known id: pymavlink's message, or None when its CRC fails or pymavlink refuses it.
    The CRC is checked here first: most damaged frames never reach ``decode``."""
    cls = _MAP[msgid]
    end = len(frame) - (13 if frame[0] == _MAGIC_V2 and frame[2] & _SIGNED else 0)
    if crc16_mcrf4xx(frame[1:end - 2] + bytes((cls.crc_extra,))) != frame[end - 2] | frame[end - 1] << 8:
        return None
    try:
        m = mav.decode(bytearray(frame))
    except Exception:  # MAVError: payload, length
        return None
    mtype = m.get_type()
    if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
        return None
    return m


def parse_datagram(mav: MAVLink, data: bytes) -> tuple[list[Any], int]:
    """One datagram as pymavlink's robust stream parser reads it from a fresh
    start (``reset_parser`` then ``parse_stream``): ``(good_messages, n_bad)``.

    Its rules: bytes up to the next magic (0xFD or 0xFE) are one BAD_DATA; at
    a magic the frame's length is read from its header (v2: + 13 when the
    signed flag is set) and the frame taken whole; a v2 frame with another
    incompatibility flag, an unknown id (UNKNOWN_<id>) or a bad CRC is one bad;
    a frame cut short by the end of the datagram (or fewer than 3 bytes after
    a magic) is dropped uncounted, as pymavlink keeps it waiting for bytes that
    never come. Unsigned v2 frames of :data:`FAST_TYPES` come back as records,
    the others as pymavlink's messages. Never raises; ``mav`` is used only to
    decode (its stream buffer is untouched)."""
    n = len(data)
    msgs: list[Any] = []
    n_bad = 0
    fast = UNPACKERS
    find = _MAGIC.search
    i = 0
    while i < n:
        c = data[i]
        if c != _MAGIC_V2 and c != _MAGIC_V1:  # a bad prefix: one BAD_DATA up to the next magic
            n_bad += 1
            m = find(data, i + 1)
            if m is None:
                break
            i = m.start()
            continue
        if n - i < 3:
            break
        ln = data[i + 1]
        if c == _MAGIC_V2:
            flags = data[i + 2]
            size = 12 + ln + (13 if flags & _SIGNED else 0)
            if n - i < size:
                break
            j, i = i, i + size
            if flags & ~_SIGNED:
                n_bad += 1
                continue
            msgid = data[j + 7] | data[j + 8] << 8 | data[j + 9] << 16
            u = fast.get(msgid) if flags == 0 else None
            if u is not None:
                r = u.at(data, j, ln)
            elif msgid in _MAP:
                r = _checked(mav, data[j:i], msgid)
            else:
                r = None
        else:
            size = 8 + ln
            if n - i < size:
                break
            j, i = i, i + size
            msgid = data[j + 5]
            r = _checked(mav, data[j:i], msgid) if msgid in _MAP else None
        if r is None:
            n_bad += 1
        else:
            msgs.append(r)
    return msgs, n_bad
