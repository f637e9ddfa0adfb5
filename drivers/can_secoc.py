"""AUTOSAR SecOC-style authentication of the command frames (optional).

A classic CAN bus is shared: any node on it may send any id, and the
alive counter and checksum of AP_COMMAND are no secret (a forger that follows
them is obeyed). SecOC adds what a forger cannot make without the key: a
truncated MAC over the frame's id, its payload and a freshness value that
never repeats, so a forged frame fails its MAC and a recorded one its
freshness.

Layout: a secured I-PDU collection
----------------------------------
AP_COMMAND's 8 bytes are full (64 of 64 bits used, and a vessel's own DBC is
what it is), so the authentic PDU goes out unchanged and a cryptographic PDU
follows it from the same sender: ``AP_COMMAND_AUTH`` 0x101
(configs/can/shiphil_secoc.dbc, loaded with cantools), ``Freshness`` bits
0..15 (the low ``freshness_bits`` of the freshness value) and ``Mac`` bits
16..63 (the first ``mac_bits`` of the MAC, its bytes in order from byte 2);
bits beyond the configured widths are 0. A node keeps up to ``pending``
commands waiting for their authenticator and applies one only once an
authenticator verifies it (newest first: a forger's commands between ours
and our authenticator do not cost us ours).

MAC
---
HMAC-SHA256 (``hmac``/``hashlib``: the ``cryptography`` package, whose
AES-CMAC AUTOSAR names first, is not a dependency of shiphil) over::

    id (4 bytes, big-endian) || the command's 8 bytes || freshness (8 bytes, big-endian)

truncated to its first ``mac_bits`` (24..48). A forger's chance per frame
is 2^-mac_bits.

Freshness
---------
Per id, the sender's value is ``max(last + 1, its UNIX time in ms)``: it
grows by at least one a frame, tracks the clock at up to 1,000 frames/s,
and a restarted sender starts above everything it sent before without
storing anything (as long as its clock does not go back). The receiver
rebuilds the full value from the truncated one:

* from its last accepted value: the smallest value above it with those low
  bits (a lap of ``2**freshness_bits`` ms, 65 s at 16 bits, may pass
  between two frames);
* if that fails the MAC (a longer gap, a restarted sender) or the receiver
  has no last value (it has just started): from its own clock, every value
  with those low bits within ``2**(freshness_bits-1)`` ms, or 2 s if more,
  of now. Accepted once its MAC verifies, reported as a resynchronisation.
  This needs the sender's and the receiver's clocks within 32 s (16 bits)
  of each other: one host, or GNSS/NTP time on a vessel.

Only a value above the last accepted one is ever accepted: a replayed frame
(its MAC verifies with a value at or below the last) is ``stale``. After a
receiver's restart it has no last value, so a frame recorded within the
clock tolerance could be accepted once; a real node keeps its last value in
non-volatile memory.

Pure: no bus; the clock is a parameter (ms), for tests.
"""

from __future__ import annotations

import hmac
import json
import os
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cantools
from cantools.database.errors import Error as CantoolsError

from drivers.keyfile import SECOC_KEY, read_key
from shipbase.errors import UsageError
from shipbase.resources import config_file

# the shipped authenticator frame, found as every shipped file is (a checkout or a wheel)
SECOC_DBC = config_file("can/shiphil_secoc.dbc")
FRESHNESS_SIGNAL, MAC_SIGNAL = "Freshness", "Mac"
KEY_MIN_BYTES, KEY_MAX_BYTES = SECOC_KEY.min_bytes, SECOC_KEY.max_bytes
CLOCK_TOLERANCE_MS = 2000  # the clock resync looks at least this far either side of now


def wall_ms() -> int:
    return int(time.time() * 1000)


def load_key(path: str | Path) -> bytes:
    """The key in ``path``: 16 to 64 bytes, raw or written as hex or base64
    (drivers/keyfile.py, the one reader of key files).

    UsageError, a ValueError (one line naming the file), if it is missing, not
    a regular file, accessible by group or others (as ssh refuses a private
    key: ``chmod 600``), or of the wrong length."""
    return read_key(path, SECOC_KEY)


def mac(key: bytes, arbitration_id: int, payload: bytes, freshness: int, mac_bits: int) -> bytes:
    """The first ``mac_bits`` of HMAC-SHA256(key, id || payload || freshness)."""
    msg = arbitration_id.to_bytes(4, "big") + bytes(payload) + (freshness & 0xFFFF_FFFF_FFFF_FFFF).to_bytes(8, "big")
    return hmac.digest(key, msg, "sha256")[: mac_bits // 8]


@dataclass(frozen=True)
class Verdict:
    """``status``: "ok" (authentic and fresh), "mac" (no freshness value
    makes the MAC verify: forged, corrupted or not ours) or "stale" (it
    verifies only with a value at or below the last accepted: a replay).
    ``resynced``: accepted through the clock, not the last value."""

    status: str
    freshness: int | None = None
    resynced: bool = False

    def __bool__(self) -> bool:
        return self.status == "ok"


class Secoc:
    """Sender and receiver of one node: :meth:`protect` (sender) and
    :meth:`verify` (receiver) keep their freshness per id."""

    def __init__(self, key: bytes, mac_bits: int = 48, freshness_bits: int = 16,
                 clock_ms: Callable[[], int] = wall_ms) -> None:
        if mac_bits % 8 or not 24 <= mac_bits <= 48:
            raise ValueError(f"mac_bits {mac_bits}: 24, 32, 40 or 48")
        if not 8 <= freshness_bits <= 16:
            raise ValueError(f"freshness_bits {freshness_bits}: 8 to 16")
        self.key = bytes(key)
        self.mac_bits, self.freshness_bits = mac_bits, freshness_bits
        self.clock_ms = clock_ms
        self._tx: dict[int, int] = {}  # id -> last freshness sent
        self._rx: dict[int, int] = {}  # id -> last freshness accepted

    # ---------------------------------------------------------------- sender
    def next_freshness(self, arbitration_id: int) -> int:
        fv = max(self._tx.get(arbitration_id, -1) + 1, int(self.clock_ms()))
        self._tx[arbitration_id] = fv
        return fv

    def protect(self, arbitration_id: int, payload: bytes) -> tuple[int, bytes]:
        """(truncated freshness, truncated MAC) for the next frame on this id."""
        fv = self.next_freshness(arbitration_id)
        return fv & ((1 << self.freshness_bits) - 1), mac(self.key, arbitration_id, payload, fv, self.mac_bits)

    # ---------------------------------------------------------------- receiver
    def last_accepted(self, arbitration_id: int) -> int | None:
        return self._rx.get(arbitration_id)

    def candidates(self, arbitration_id: int, truncated: int) -> tuple[list[int], list[int]]:
        """(the full values the receiver would accept, in order; the values at
        or below its last, which would be replays)."""
        m = 1 << self.freshness_bits
        last = self._rx.get(arbitration_id)
        fresh: list[int] = []
        stale: list[int] = []
        if last is not None:
            c = (last & ~(m - 1)) | truncated
            if c <= last:
                c += m
            fresh.append(c)
            stale.append(c - m)
        now = int(self.clock_ms())
        reach = max(m // 2, CLOCK_TOLERANCE_MS)
        c = ((now - reach) & ~(m - 1)) | truncated
        if c < now - reach:
            c += m
        while c <= now + reach:
            if last is None or c > last:
                if c not in fresh:
                    fresh.append(c)
            elif c not in stale:
                stale.append(c)
            c += m
        return fresh, [s for s in stale if s >= 0]

    def check(self, arbitration_id: int, payload: bytes, truncated: int, tag: bytes) -> Verdict:
        """Verify without accepting (:meth:`accept` records a verdict's freshness)."""
        if truncated >> self.freshness_bits or len(tag) != self.mac_bits // 8:
            return Verdict("mac")
        fresh, stale = self.candidates(arbitration_id, truncated)
        last = self._rx.get(arbitration_id)
        for i, fv in enumerate(fresh):
            if hmac.compare_digest(mac(self.key, arbitration_id, payload, fv, self.mac_bits), tag):
                return Verdict("ok", fv, resynced=last is None or i > 0)
        for fv in stale:
            if hmac.compare_digest(mac(self.key, arbitration_id, payload, fv, self.mac_bits), tag):
                return Verdict("stale", fv)
        return Verdict("mac")

    def accept(self, arbitration_id: int, verdict: Verdict) -> None:
        if verdict:
            self._rx[arbitration_id] = verdict.freshness

    def verify(self, arbitration_id: int, payload: bytes, truncated: int, tag: bytes) -> Verdict:
        """:meth:`check`, and an accepted value becomes the last one."""
        v = self.check(arbitration_id, payload, truncated, tag)
        self.accept(arbitration_id, v)
        return v


class AuthCodec:
    """The authenticator frame of a DBC (by default configs/can/shiphil_secoc.dbc's
    AP_COMMAND_AUTH) around a :class:`Secoc`."""

    def __init__(self, secoc: Secoc, dbc_path: str | Path = SECOC_DBC, message: str = "AP_COMMAND_AUTH",
                 taken_ids: dict[str, int] | None = None) -> None:
        self.secoc = secoc
        self.path = Path(dbc_path)
        try:
            db = cantools.database.load_file(str(self.path), database_format="dbc")
        except (OSError, CantoolsError, ValueError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ValueError(f"{self.path}: cannot load DBC: {first}") from None
        try:
            self.msg = db.get_message_by_name(message)
        except KeyError:
            raise ValueError(f"{self.path}: can.secoc.message: {message!r}: no such message") from None
        m = self.msg
        if m.is_extended_frame or not 0 <= m.frame_id <= 0x7FF or m.length != 8:
            raise ValueError(f"{self.path}: message {message!r} must be 8 bytes with a standard 11-bit id")
        sigs = {s.name: s for s in m.signals}
        for name, width in ((FRESHNESS_SIGNAL, secoc.freshness_bits), (MAC_SIGNAL, secoc.mac_bits)):
            s = sigs.get(name)
            if s is None or s.is_signed or s.scale != 1 or s.offset != 0 or s.length < width \
                    or s.byte_order != "little_endian" or s.start % 8:
                raise ValueError(f"{self.path}: message {message!r} needs an unsigned, unscaled, byte-aligned "
                                 f"little-endian signal {name!r} of at least {width} bits")
        for role, fid in (taken_ids or {}).items():
            if fid == m.frame_id:
                raise ValueError(f"{self.path}: message {message!r}: id 0x{fid:03X} is the {role} frame's")
        self.frame_id = m.frame_id

    def encode(self, arbitration_id: int, payload: bytes) -> tuple[int, bytes]:
        """The authenticator of the frame ``(arbitration_id, payload)`` about to be sent."""
        fv, tag = self.secoc.protect(arbitration_id, payload)
        # in range by construction (masked, truncated): the strict pass would cost 11 us a frame
        data = bytes(self.msg.encode({FRESHNESS_SIGNAL: fv, MAC_SIGNAL: int.from_bytes(tag, "little")}, strict=False))
        return self.frame_id, data

    def decode(self, data: bytes) -> tuple[int, bytes] | None:
        """(truncated freshness, MAC bytes) of an authenticator frame, or None if malformed."""
        data = bytes(data)
        if len(data) != 8:
            return None
        try:
            v = self.msg.decode(data, decode_choices=False, scaling=False)
        except (CantoolsError, ValueError, KeyError):
            return None
        fv, tag = int(v[FRESHNESS_SIGNAL]), int(v[MAC_SIGNAL])
        n = self.secoc.mac_bits // 8
        if tag >> self.secoc.mac_bits:
            return None
        return fv, tag.to_bytes(n, "little")
