"""Secret key files: one reader for every key shiphil takes from a file.

The MAVLink signing key (drivers/signing.py, exactly 32 bytes) and the SecOC
key (drivers/can_secoc.py, 16 to 64 bytes) are the same kind of file: the
secret as raw bytes, or written as hex or base64 (one line, a trailing
newline allowed), readable by its owner only, as ssh insists for a private
key (``chmod 600``). :func:`read_key` checks all of it and says what is wrong
in one line that names the file (a :class:`~shipbase.errors.UsageError`:
exit 2, no traceback)::

    key = read_key("vessel.key", SIGNING_KEY)
    key = read_key("can.key", SECOC_KEY)

The forms, tried in this order: hex (an even number of hex digits), base64
(standard alphabet, padded), raw; the first that gives a key of an accepted
length is taken (a raw key that happens to be valid hex or base64 of the
accepted length is taken as that: with 32 random bytes that chance is
below 2^-60).
"""

from __future__ import annotations

import base64
import binascii
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

from shipbase.errors import UsageError

__all__ = ["KeyKind", "SECOC_KEY", "SIGNING_KEY", "read_key"]

_HEX = re.compile(rb"[0-9a-fA-F]+")
_B64 = re.compile(rb"[A-Za-z0-9+/]+={0,2}")


@dataclass(frozen=True)
class KeyKind:
    """What a key is called in messages and how long it may be (bytes)."""

    name: str
    min_bytes: int
    max_bytes: int

    @property
    def size(self) -> str:
        return f"{self.min_bytes}" if self.min_bytes == self.max_bytes else f"{self.min_bytes}- to {self.max_bytes}"

    def fits(self, n: int) -> bool:
        return self.min_bytes <= n <= self.max_bytes


SIGNING_KEY = KeyKind("signing key", 32, 32)  # MAVLink 2: SHA-256 over a 32-byte secret
SECOC_KEY = KeyKind("SecOC key", 16, 64)  # HMAC-SHA256: 16 bytes at least, 64 (its block) at most


def read_key(path: str | os.PathLike, kind: KeyKind) -> bytes:
    """The key in ``path``; :class:`UsageError` (one line naming the file and
    the problem) when it is missing, not a regular file, accessible by group or
    others, unreadable, or not a key of ``kind``'s length in any form."""
    p = Path(path)
    what = f"{kind.name} file"
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise UsageError(f"{p}: cannot read the key: {what} not found") from None
    except OSError as exc:
        raise UsageError(f"{p}: cannot read the key: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise UsageError(f"{p}: {what} is not a regular file" + (" (a directory)" if stat.S_ISDIR(st.st_mode) else ""))
    if st.st_mode & 0o077:
        raise UsageError(f"{p}: mode {stat.S_IMODE(st.st_mode):04o}: {what} is accessible by group or others; "
                         f"a key must be readable by its owner only (chmod 600 {p})")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise UsageError(f"{p}: cannot read the key: {exc.strerror}") from None
    text = data.strip()
    hexed = bool(_HEX.fullmatch(text)) and len(text) % 2 == 0
    if hexed and kind.fits(len(text) // 2):
        return binascii.unhexlify(text)
    if _B64.fullmatch(text) and len(text) % 4 == 0:
        key = base64.b64decode(text, validate=True)
        if kind.fits(len(key)):
            return key
    if kind.fits(len(data)):
        return data
    want = (f"want {kind.size} raw bytes, {2 * kind.min_bytes}"
            + ("" if kind.min_bytes == kind.max_bytes else f" to {2 * kind.max_bytes}")
            + " hex digits or their base64; e.g. `head -c 32 /dev/urandom > KEY`")
    if not hexed and kind.fits(len(text) // 2) and len(text) % 2 == 0 and text.isascii() and text.isalnum():
        raise UsageError(f"{p}: not a {kind.size}-byte {kind.name}: {len(text)} characters, but not hex ({want})")
    n = len(text) // 2 if hexed else len(data)
    raise UsageError(f"{p}: not a {kind.size}-byte {kind.name} (the key is {n} bytes; {want})")
