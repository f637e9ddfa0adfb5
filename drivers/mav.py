"""The ONE place in shiphil that touches pymavlink's global state.

pymavlink is configured through process-wide environment variables that are
read at import time:

* ``MAVLINK20``       -> MAVLink 2 framing (mavutil reads it when it chooses a dialect),
* ``MAVLINK_DIALECT`` -> the dialect mavutil loads,
* ``MAV_IGNORE_CRC``  -> read by every generated dialect module; ANY non-empty
  string (even ``"0"``) disables the CRC check.  We remove it before the import
  and force the module flag off afterwards.

Every other project module must import MAVLink things from here
(``from drivers.mav import mavlink2, new_mav``), never from pymavlink directly.

Exports
-------
mavlink2        the ``pymavlink.dialects.v20.common`` module (enums, message classes)
new_mav()       a socket-less ``MAVLink`` object (``file=None``, robust parsing) to
                pack and parse bytes
pack()          serialise one message with a MAVLink object and advance its sequence
FramePacker     fields of one message type -> the frame ``pack`` would give, without
                building the message object (the senders' hot path)
crc16_mcrf4xx() MAVLink's frame CRC of some bytes (drivers/frames.py checks frames with it)
reset_parser()  drop any partially received frame held by a MAVLink object
mavutil         ``pymavlink.mavutil`` (imported lazily on first access, ~0.25 s, for
                the processes that open real links), already set to the same dialect
"""

from __future__ import annotations

import operator
import os
import struct
from typing import Any

DIALECT = "common"

os.environ["MAVLINK20"] = "1"
os.environ["MAVLINK_DIALECT"] = DIALECT
os.environ.pop("MAV_IGNORE_CRC", None)

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

# The module flag was read from the environment at its first import, which may
# have happened before ours: force the CRC check on regardless.
mavlink2.MAVLINK_IGNORE_CRC = 0

MAVLink = mavlink2.MAVLink
MAVLinkMessage = mavlink2.MAVLink_message

__all__ = [
    "DIALECT",
    "FramePacker",
    "MAVLink",
    "MAVLinkMessage",
    "crc16_mcrf4xx",
    "mavlink2",
    "mavutil",
    "new_mav",
    "pack",
    "reset_parser",
]


def new_mav(system_id: int, component_id: int) -> MAVLink:
    """A MAVLink 2 object with no file, for packing/parsing bytes.

    robust_parsing=True: garbage yields BAD_DATA messages instead of exceptions.
    """
    if not (0 <= system_id <= 255 and 0 <= component_id <= 255):
        raise ValueError(f"system/component id out of range: {system_id}/{component_id}")
    mav = MAVLink(file=None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    return mav


def pack(mav: MAVLink, msg: MAVLinkMessage) -> bytes:
    """Serialise ``msg`` with ``mav``'s ids and sequence number, then advance the sequence.

    (``msg.pack(mav)`` alone does not advance ``mav.seq``; ``mav.send`` does but needs a file.)
    """
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)
    return buf


_HEADER_V2 = struct.Struct("<BBBBBBBHB")  # as MAVLink_header.pack
_CRC16 = struct.Struct("<H")
_mcrf4xx = getattr(mavlink2, "mcrf4xx", None)  # fastcrc's CRC-16/MCRF4XX when installed
assert float(mavlink2.WIRE_PROTOCOL_VERSION) == 2.0


def crc16_mcrf4xx(buf: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX (X.25) of ``buf``: fastcrc's when installed, else pymavlink's ``x25crc``."""
    return _mcrf4xx(buf, 0xFFFF) if _mcrf4xx is not None else mavlink2.x25crc(buf).crc


_x25 = crc16_mcrf4xx


class FramePacker:
    """Packs the fields of one message type into a MAVLink 2 frame: the bytes
    ``pack(mav, cls(*fields))`` gives, from pymavlink's own layout of the type
    (its ``unpacker``, field order and CRC extra), without building a message
    object or pymavlink's header and CRC objects (about 8 us a frame saved).

        GPI = FramePacker(mavlink2.MAVLink_global_position_int_message)
        frame = GPI(mav, time_boot_ms, lat, lon, ...)   # fields as cls() takes them

    Uses and advances ``mav``'s sequence and counters as :func:`pack`; a link
    that signs goes through :func:`pack` (tests/unit/test_mavlink_codec.py holds the
    two byte for byte equal over every message type of the dialect).
    """

    def __init__(self, cls: type) -> None:
        self.cls = cls
        self.msgid = cls.id
        self._struct = cls.unpacker
        self._extra = bytes((cls.crc_extra,))
        names = list(cls.fieldnames)
        types = dict(zip(names, cls.fieldtypes))
        # the payload's field order; arrays of numbers are packed element by element
        self._wire = [(names.index(n), ln if ln and types[n] != "char" else 0)
                      for n, ln in zip(cls.ordered_fieldnames, cls.array_lengths)]  # fmt: skip
        plain = all(ln == 0 for _, ln in self._wire)
        idx = [i for i, _ in self._wire]
        self._order = operator.itemgetter(*idx) if plain and len(idx) > 1 else None
        # pack_wire: the header and the payload in one struct; the frame's fixed header bytes
        fmt = self._struct.format
        self._frame = struct.Struct("<BBBBBBBHB" + (fmt.decode() if isinstance(fmt, bytes) else fmt)[1:])
        self._size = self._struct.size
        # wire values -> the constructor's fields (for a signing link): (first value, count) per field
        starts, k = {}, 0
        for i, ln in self._wire:
            starts[i] = (k, ln)
            k += ln or 1
        self._from_wire = [starts[i] for i in range(len(names))]

    def _values(self, fields: tuple) -> tuple:
        if self._order is not None:
            return self._order(fields)
        out: list = []
        for i, ln in self._wire:
            if ln:
                out.extend(fields[i][:ln])
            else:
                out.append(fields[i])
        return tuple(out)

    def __call__(self, mav: MAVLink, *fields: Any) -> bytes:
        if len(fields) != len(self._wire):
            raise TypeError(f"{self.cls.__name__}: {len(self._wire)} fields, got {len(fields)}")
        if mav.signing.sign_outgoing:
            return pack(mav, self.cls(*fields))
        payload = self._struct.pack(*self._values(fields))
        # MAVLink 2 drops the payload's trailing zeros, keeping at least one byte
        payload = payload.rstrip(b"\x00") or payload[:1]
        mid = self.msgid
        head = _HEADER_V2.pack(0xFD, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, mid & 0xFFFF,
                               mid >> 16)  # fmt: skip
        body = head + payload
        buf = body + _CRC16.pack(_x25(body[1:] + self._extra))
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        return buf


    def pack_wire(self, mav: MAVLink, *values: Any) -> bytes:
        """:meth:`__call__` with the values already in the payload's order (the
        order of ``cls.ordered_fieldnames``, arrays spread element by element):
        one ``struct`` pack of header and payload, the MAVLink 2 trailing-zero
        truncation, the CRC. The same bytes as ``__call__`` (tested), for the
        encoders of the hot path, which check their values themselves."""
        if mav.signing.sign_outgoing:
            fields = [values[k] if not ln else list(values[k:k + ln]) for k, ln in self._from_wire]
            return pack(mav, self.cls(*fields))
        mid = self.msgid
        buf = self._frame.pack(0xFD, self._size, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, mid & 0xFFFF,
                               mid >> 16, *values)  # fmt: skip
        if buf[-1] == 0:  # MAVLink 2 drops the payload's trailing zeros, keeping at least one byte
            n = max(1, len(buf.rstrip(b"\x00")) - 10)
            buf = b"\xfd" + _LENGTH[n] + buf[2:10 + n]
        buf += _CRC16.pack(_x25(buf[1:] + self._extra))
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        return buf


_LENGTH = [bytes((n,)) for n in range(256)]


def reset_parser(mav: MAVLink) -> None:
    """Discard any partial frame buffered in ``mav`` (e.g. after a link reconnect)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


def __getattr__(name: str) -> Any:  # PEP 562: lazy ``drivers.mav.mavutil``
    if name == "mavutil":
        import sys

        # mavutil imports the whole MAVLink 1 "all" dialect at import time, inside a
        # try/except, only so that PyInstaller bundles it (~70 ms of CPU in every
        # process; we never use MAVLink 1 dialects): a None in sys.modules makes that
        # import fail, which mavutil catches; then the entry goes, for anyone who wants it
        v10_all = "pymavlink.dialects.v10.all"
        blocked = v10_all not in sys.modules
        if blocked:
            sys.modules[v10_all] = None
        try:
            from pymavlink import mavutil as _mavutil
        finally:
            if blocked and v10_all in sys.modules and sys.modules[v10_all] is None:
                del sys.modules[v10_all]

        if getattr(_mavutil, "current_dialect", None) != DIALECT or _mavutil.mavlink is not mavlink2:
            _mavutil.set_dialect(DIALECT)
        globals()["mavutil"] = _mavutil
        return _mavutil
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
