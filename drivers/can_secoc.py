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
(its MAC verifies with a value at or below the last) is ``stale``.

Persisted freshness (``[can.secoc] state_file``)
------------------------------------------------
A receiver that forgot its last values at a restart would take a frame
recorded in the run before, within the clock tolerance, once; a sender
whose clock went back, or that ran ahead of it (more than 1,000 frames/s,
as lockstep does), would repeat values. As a real node keeps them in
non-volatile memory, :class:`Secoc` keeps its values per id (the last sent,
the last accepted) in a state file, JSON, mode 600, by default beside the
key (``KEY.secoc.state``), as MAVLink signing keeps its timestamps
(drivers/signing.py): loaded at start, written at most once a second while
they change (atomically), and at :meth:`Secoc.close` or the process's exit.
The sender and the receiver may share one file (one host: the autopilot
and the emulator): a write merges with what is there under a lock, each
value the larger of the two, so neither side's values are lost.

Pure but for that file: no bus; the clock is a parameter (ms), for tests.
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

try:
    import fcntl
except ImportError:  # not POSIX: the state file's writes are not locked
    fcntl = None  # type: ignore[assignment]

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


PERSIST_EVERY_S = 1.0  # the state file is written at most this often while values change
STATE_VERSION = 1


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
    :meth:`verify` (receiver) keep their freshness per id; with ``state_file``
    those values persist across restarts (:class:`FreshnessState`; written at
    most once a second, at :meth:`close` and when the object goes or the
    process exits). ``monotonic`` paces the writes (tests pass a simulated one)."""

    def __init__(self, key: bytes, mac_bits: int = 48, freshness_bits: int = 16,
                 clock_ms: Callable[[], int] = wall_ms, state_file: str | os.PathLike | None = None,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if mac_bits % 8 or not 24 <= mac_bits <= 48:
            raise ValueError(f"mac_bits {mac_bits}: 24, 32, 40 or 48")
        if not 8 <= freshness_bits <= 16:
            raise ValueError(f"freshness_bits {freshness_bits}: 8 to 16")
        self.key = bytes(key)
        self.mac_bits, self.freshness_bits = mac_bits, freshness_bits
        self.clock_ms = clock_ms
        # the persisted values (FreshnessState), or none: the dicts are the state's own
        self.state = FreshnessState(state_file, monotonic) if state_file is not None else None
        self._tx: dict[int, int] = self.state.tx if self.state else {}  # id -> last freshness sent
        self._rx: dict[int, int] = self.state.rx if self.state else {}  # id -> last freshness accepted
        if self.state is not None:  # written at exit too (a finalizer holds the state, not this object)
            weakref.finalize(self, self.state.flush)

    def close(self) -> None:
        """Write the freshness values now if they changed (the state file)."""
        if self.state is not None:
            self.state.save()

    # ---------------------------------------------------------------- sender
    def next_freshness(self, arbitration_id: int) -> int:
        fv = max(self._tx.get(arbitration_id, -1) + 1, int(self.clock_ms()))
        self._tx[arbitration_id] = fv
        if self.state is not None:
            self.state.changed()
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
            if self.state is not None:
                self.state.changed()

    def verify(self, arbitration_id: int, payload: bytes, truncated: int, tag: bytes) -> Verdict:
        """:meth:`check`, and an accepted value becomes the last one."""
        v = self.check(arbitration_id, payload, truncated, tag)
        self.accept(arbitration_id, v)
        return v


class FreshnessState:
    """A :class:`Secoc`'s freshness values in ``path`` (see the module
    docstring): ``tx`` and ``rx``, id -> value, loaded now; :meth:`changed`
    after each new value writes them at most once every
    :data:`PERSIST_EVERY_S`; :meth:`save` writes now. A write takes the
    larger of each value here and in the file (another process, or another
    Secoc of this one, may share it), under a lock (``PATH.lock``).
    UsageError, one line, when the file is not a state file or cannot be
    read, or its directory cannot be written."""

    def __init__(self, path: str | os.PathLike, monotonic: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self._mono = monotonic
        self.tx: dict[int, int] = {}
        self.rx: dict[int, int] = {}
        self.dirty = False
        self.save_errors = 0
        self._next = 0.0
        self._guard = threading.Lock()
        loaded = self._read()
        if loaded is not None:
            self.tx.update(loaded[0])
            self.rx.update(loaded[1])
        parent = self.path.parent
        if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
            raise UsageError(f"{self.path}: SecOC state file cannot be written (its directory {parent} "
                             "is missing or not writable)")

    def _read(self) -> tuple[dict[int, int], dict[int, int]] | None:
        try:
            raw = self.path.read_text()
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError) as exc:
            why = exc.strerror if isinstance(exc, OSError) else "not text"
            raise UsageError(f"{self.path}: SecOC state file cannot be read: {why}") from None
        try:
            d = json.loads(raw)
            out = tuple({int(k): int(v) for k, v in d[side].items()} for side in ("tx", "rx"))
            if any(v < 0 for side in out for v in side.values()):
                raise ValueError
        except (ValueError, KeyError, TypeError, AttributeError):
            raise UsageError(f"{self.path}: SecOC state file is not shiphil's (JSON with tx and rx freshness "
                             "values): remove it to start afresh (a replay of older frames may then pass once)") from None
        return out

    def changed(self) -> None:
        self.dirty = True
        if self._mono() >= self._next:
            try:
                self.save()
            except UsageError:
                self.save_errors += 1  # a run in progress keeps going; the next second tries again

    def save(self) -> None:
        """Merge with the file and write it now (mode 600, atomically)."""
        if not self.dirty:
            return
        with self._guard:
            self._next = self._mono() + PERSIST_EVERY_S
            try:
                with _locked(self.path.with_name(self.path.name + ".lock")):
                    try:
                        there = self._read()
                    except UsageError:
                        there = None  # not ours any more: ours replaces it
                    tx, rx = dict(self.tx), dict(self.rx)
                    for mine, theirs in zip((tx, rx), there or ({}, {})):
                        for k, v in theirs.items():
                            if v > mine.get(k, -1):
                                mine[k] = v
                    body = json.dumps({"version": STATE_VERSION, "tx": {str(k): v for k, v in sorted(tx.items())},
                                       "rx": {str(k): v for k, v in sorted(rx.items())}})
                    tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
                    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
                    with os.fdopen(fd, "w") as fh:
                        fh.write(body)
                    os.replace(tmp, self.path)
            except OSError as exc:
                raise UsageError(f"{self.path}: SecOC state file cannot be written: {exc.strerror}") from None
            self.dirty = False

    def flush(self) -> None:
        """:meth:`save`, quietly (at exit: nothing to report to)."""
        try:
            self.save()
        except Exception:
            pass


class _locked:
    """An exclusive lock on ``path`` (created, mode 600) for a with-block; none where fcntl is missing."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd = -1

    def __enter__(self) -> "_locked":
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        if fcntl is not None:
            fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc) -> None:
        os.close(self.fd)  # closing drops the lock


def state_path(key_file: str | os.PathLike, state_file: str = "") -> Path:
    """The SecOC state file: ``state_file`` (as resolved by the config loader), or ``KEY.secoc.state`` beside the key."""
    if state_file:
        return Path(state_file)
    k = Path(key_file)
    return k.with_name(f"{k.name}.secoc.state")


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
