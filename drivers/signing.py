"""MAVLink 2 message signing, both ways, checked here with hashlib.

The MAVLink 2 signing spec (mavlink.io/en/guide/message_signing.html): a signed
frame has bit 0 of its incompatibility flags set (inside the CRC) and 13 more
bytes after the CRC: the link id (1 byte), a timestamp (6 bytes, little-endian,
10 us units since 2015-01-01 00:00 UTC) and the signature, the first 6 bytes of
SHA-256(secret key + the frame up to and including the timestamp).

pymavlink's own check is not used: it stores a new stream's timestamp before the
signature is checked (so one forged frame with a far-future timestamp locks the
real sender out) and its stream table grows without bound. Here:

* the signature is checked first; only a good frame touches the stream table;
* a timestamp more than :data:`FUTURE_LIMIT_S` ahead of our own clock is
  refused (it never advances anything);
* a stream (system id, component id, link id) must move its timestamp forward;
  a stream not seen before may be at most 60 s behind our clock (the spec's rule);
* the stream table is an LRU of :data:`MAX_STREAMS` entries;
* our outgoing timestamp is max(last + 1, now) and, with the stream table, is
  persisted in a state file (at most once a second, and at close), so a replay
  of an earlier run's frames fails after a restart.

    sig = Signing(load_key("vessel.key"), link_id=0, state_file="vessel.key.autopilot.state")
    wire = sig.sign_datagram(frames)          # each frame signed
    reason = sig.check(frame)                 # None, or "unsigned", "bad_signature", "replay", "future"
    sig.close()
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import time
from collections import OrderedDict
from pathlib import Path
from typing import Callable

from drivers.keyfile import SIGNING_KEY, read_key
from drivers.mav import crc16_mcrf4xx, mavlink2
from shipbase.errors import UsageError

__all__ = ["EPOCH_2015", "FUTURE_LIMIT_S", "MAX_STREAMS", "Signing", "load_key", "mavlink_time",
           "passphrase_key", "REASONS"]

EPOCH_2015 = 1420070400  # 2015-01-01T00:00:00Z in Unix seconds
FUTURE_LIMIT_S = 60.0  # a signed frame's timestamp further ahead of our clock is refused
NEW_STREAM_BEHIND_S = 60.0  # a stream not seen before may be this far behind (the spec's minute)
MAX_STREAMS = 256  # the per-(sysid, compid, link id) timestamp table's bound (LRU)
PERSIST_EVERY_S = 1.0
SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
REASONS = ("unsigned", "bad_signature", "replay", "future", "bad_crc")

_TS = struct.Struct("<Q")
_CRC = struct.Struct("<H")
_EXTRA = {mid: bytes((cls.crc_extra,)) for mid, cls in mavlink2.mavlink_map.items()}


def mavlink_time(unix_s: float | None = None) -> int:
    """The MAVLink signing clock: 10 us units since 2015-01-01 UTC."""
    return int(((time.time() if unix_s is None else unix_s) - EPOCH_2015) * 100_000)


def passphrase_key(passphrase: str) -> bytes:
    """The key MAVProxy's ``signing setup PASSPHRASE`` gives: SHA-256 of the passphrase."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key(path: str | os.PathLike) -> bytes:
    """The 32-byte secret in ``path``: raw (32 bytes), 64 hex digits or base64
    (drivers/keyfile.py, the one reader of key files). UsageError (one line
    naming the file) when it is missing, accessible by group or others (as ssh
    refuses such a key), or not a 32-byte key."""
    return read_key(path, SIGNING_KEY)


def crc_ok(frame: bytes) -> bool:
    """Whether a whole MAVLink 2 frame's CRC is right (unknown message ids: False)."""
    if len(frame) < 12 or frame[0] != 0xFD:
        return False
    n = frame[1]
    extra = _EXTRA.get(frame[7] | frame[8] << 8 | frame[9] << 16)
    if extra is None or len(frame) < 12 + n:
        return False
    return crc16_mcrf4xx(frame[1:10 + n] + extra) == frame[10 + n] | frame[11 + n] << 8


class Signing:
    """One process's signing: the key, our link id, the outgoing timestamp and
    the incoming streams' timestamps, persisted in ``state_file`` (None: not
    persisted). ``clock``: Unix seconds (tests pass a simulated one)."""

    def __init__(self, key: bytes, link_id: int = 0, state_file: str | os.PathLike | None = None,
                 clock: Callable[[], float] = time.time, monotonic: Callable[[], float] = time.monotonic) -> None:
        if len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link id {link_id}: 0..255")
        self._key = bytes(key)
        self.link_id = link_id
        self._link = bytes((link_id,))
        self._clock = clock
        self._mono = monotonic
        self.state_file = Path(state_file) if state_file is not None else None
        self.tx_timestamp = 0  # the last timestamp we signed with
        self.rx_timestamp = 0  # the newest timestamp accepted
        self.streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self.evicted = 0
        self._dirty = False
        self._next_save = 0.0
        if self.state_file is not None:
            self._load()
            self.save()  # the file must be writable: fail now, not at the first second

    # ---------------------------------------------------------------- state
    def _load(self) -> None:
        f = self.state_file
        try:
            raw = f.read_text()
        except FileNotFoundError:
            return
        except OSError as exc:
            raise UsageError(f"{f}: signing state file cannot be read: {exc.strerror}") from None
        try:
            d = json.loads(raw)
            self.tx_timestamp = int(d["tx_timestamp"])
            self.rx_timestamp = int(d.get("rx_timestamp", 0))
            for s, c, ln, ts in d.get("streams", [])[-MAX_STREAMS:]:
                self.streams[(int(s), int(c), int(ln))] = int(ts)
        except (ValueError, KeyError, TypeError):
            raise UsageError(f"{f}: signing state file is not shiphil's (JSON with tx_timestamp): "
                             "remove it to start afresh") from None

    def save(self) -> None:
        """Write the timestamps now (atomically, mode 600)."""
        f = self.state_file
        if f is None:
            return
        d = {"tx_timestamp": self.tx_timestamp, "rx_timestamp": self.rx_timestamp,
             "streams": [[*k, v] for k, v in self.streams.items()]}
        tmp = f.with_name(f.name + ".tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as fh:
                json.dump(d, fh)
            os.replace(tmp, f)
        except OSError as exc:
            raise UsageError(f"{f}: signing state file cannot be written: {exc.strerror}") from None
        self._dirty = False
        self._next_save = self._mono() + PERSIST_EVERY_S

    def maybe_save(self) -> None:
        """Persist if something changed and the last write is a second old."""
        if self._dirty and self._mono() >= self._next_save:
            try:
                self.save()
            except UsageError:
                pass  # a run in progress keeps going; close() tries again

    def close(self) -> None:
        if self._dirty:
            self.save()

    # ---------------------------------------------------------------- sending
    def now(self) -> int:
        return mavlink_time(self._clock())

    def next_timestamp(self) -> int:
        ts = max(self.tx_timestamp + 1, self.now())
        self.tx_timestamp = ts
        self._dirty = True
        return ts

    def sign(self, frame: bytes) -> bytes:
        """One unsigned MAVLink 2 frame -> the same frame signed (flag, CRC, 13 bytes)."""
        n = frame[1]
        body = bytearray(frame[:10 + n])
        body[2] |= SIGNED
        extra = _EXTRA.get(frame[7] | frame[8] << 8 | frame[9] << 16, b"\x00")
        body += _CRC.pack(crc16_mcrf4xx(bytes(body[1:]) + extra))
        body += self._link
        body += _TS.pack(self.next_timestamp())[:6]
        body += hashlib.sha256(self._key + body).digest()[:6]
        return bytes(body)

    def sign_datagram(self, data: bytes) -> bytes:
        """Every MAVLink 2 frame of a datagram signed (already signed ones and
        anything that is not a v2 frame are left as they are)."""
        out = []
        i, n = 0, len(data)
        while i < n:
            if data[i] != 0xFD or i + 12 > n:
                out.append(data[i:])
                break
            size = 12 + data[i + 1] + (13 if data[i + 2] & SIGNED else 0)
            f = data[i:i + size]
            out.append(f if f[2] & SIGNED or len(f) < size else self.sign(f))
            i += size
        return b"".join(out)

    # ---------------------------------------------------------------- receiving
    def check(self, frame: bytes) -> str | None:
        """None when ``frame`` (one whole MAVLink 2 frame) is signed with our key
        and its timestamp is acceptable (then its stream moves forward); else
        why not: "unsigned", "bad_signature", "replay" (not newer than its
        stream, or a new stream older than a minute), "future" (more than
        FUTURE_LIMIT_S ahead of our clock), "bad_crc" (damaged, not forged)."""
        if len(frame) < 12 or frame[0] != 0xFD:
            return "bad_crc"
        n = frame[1]
        if not frame[2] & SIGNED or len(frame) != 25 + n:
            return "unsigned" if crc_ok(frame) and len(frame) == 12 + n else "bad_crc"
        if hashlib.sha256(self._key + frame[:-6]).digest()[:6] != frame[-6:]:
            return "bad_signature" if crc_ok(frame) else "bad_crc"
        ts = _TS.unpack(frame[-12:-6] + b"\x00\x00")[0]
        now = max(self.now(), self.tx_timestamp)
        if ts > now + int(FUTURE_LIMIT_S * 100_000):
            return "future"
        key = (frame[5], frame[6], frame[-13])
        last = self.streams.get(key)
        if last is not None:
            if ts <= last:
                return "replay"
            self.streams.move_to_end(key)
        elif ts + int(NEW_STREAM_BEHIND_S * 100_000) < max(now, self.rx_timestamp):
            return "replay"
        self.streams[key] = ts
        if len(self.streams) > MAX_STREAMS:
            self.streams.popitem(last=False)
            self.evicted += 1
        if ts > self.rx_timestamp:
            self.rx_timestamp = ts
        self._dirty = True
        return None


def open_signing(cfg, config_path: str | os.PathLike | None, key_path: str | os.PathLike | None,
                 role: str) -> Signing | None:
    """The process's Signing from ``[hil.signing]`` (``cfg``, a SigningConfig)
    and ``--signing-key`` (``key_path``, which wins), or None when neither
    names a key. A relative ``key_file`` / ``state_file`` in the config is from
    the config file's directory (shipbase.config resolves them as it loads);
    ``role`` ("autopilot", "vessel") names the default state file beside the
    key. UsageError, one line, on a bad key or an unwritable state file; for
    the config's key, naming the config file and the field."""
    base = Path(config_path).parent if config_path is not None else Path(".")
    if key_path is not None:
        key_file = Path(key_path)
        key = load_key(key_file)
    elif cfg.key_file:
        key_file = Path(cfg.key_file)
        if not key_file.is_absolute():
            key_file = base / key_file
        try:
            key = load_key(key_file)
        except UsageError as exc:
            raise UsageError(f"{config_path}: hil.signing.key_file: {exc}") from None
    else:
        return None
    if cfg.state_file:
        state = Path(cfg.state_file)
        if not state.is_absolute():
            state = base / state
    else:
        state = key_file.with_name(f"{key_file.name}.{role}.state")
    return Signing(key, cfg.link_id, state)
