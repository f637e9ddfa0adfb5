"""Telemetry logs (.tlog) as MAVProxy writes them, readable by pymavlink's tools
(``mavlogdump.py``, ``mavlogfile``) and by MAVExplorer / Mission Planner.

A .tlog is a plain sequence of records, one per MAVLink frame::

    8 bytes   microseconds since the Unix epoch, unsigned, big-endian
    N bytes   the frame as it went over the wire (MAVLink 1 or 2, signed or not)

with no file header. :class:`TlogWriter` keeps the records in a buffered file
(one ``write`` into the buffer a frame: cheap enough for the lockstep path)
and flushes it when closed; a link (drivers/mavlink_link.py) writes both
directions through it in the order frames are sent and received.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import Callable, Iterable

from shipbase.errors import UsageError

__all__ = ["TlogWriter", "split_frames"]

_STAMP = struct.Struct(">Q")
_BUFFER = 1 << 16


def split_frames(data: bytes) -> list[bytes] | None:
    """The MAVLink 2 frames a datagram holds, by their headers (magic 0xFD,
    payload length, signed flag), or None when it does not split cleanly."""
    out = []
    i, n = 0, len(data)
    while i < n:
        if data[i] != 0xFD or i + 10 > n:
            return None
        end = i + 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        if end > n:
            return None
        out.append(data[i:end])
        i = end
    return out


class TlogWriter:
    """Appends frames to a new .tlog file at ``path`` (an existing file is replaced).

        with TlogWriter("run.tlog") as log:
            log.frame(frame)              # one record, stamped now
            log.frames([f1, f2, f3])      # several, one stamp

    ``now_us``: the stamp's clock, microseconds since the Unix epoch (the wall
    clock unless given). ``records`` counts what was written. ``close`` flushes
    and is idempotent; a closed writer ignores further frames.
    """

    def __init__(self, path: str | Path, now_us: Callable[[], int] | None = None) -> None:
        self.path = Path(path)
        try:
            self._f = open(self.path, "wb", buffering=_BUFFER)  # noqa: SIM115 (closed in close())
        except OSError as exc:
            raise UsageError(f"tlog '{path}': cannot open for writing: {exc.strerror}") from None
        self._write = self._f.write
        self._now_us = now_us or (lambda: time.time_ns() // 1000)
        self.records = 0
        self.closed = False

    def frame(self, frame: bytes) -> None:
        """One record: the frame, stamped now."""
        if not self.closed:
            self._write(_STAMP.pack(self._now_us()) + frame)
            self.records += 1

    def frames(self, frames: Iterable[bytes]) -> None:
        """One record per frame, all with one stamp (frames that came or went in one datagram)."""
        if self.closed:
            return
        stamp = _STAMP.pack(self._now_us())
        write = self._write
        k = 0
        for f in frames:
            write(stamp + f)
            k += 1
        self.records += k

    def flush(self) -> None:
        if not self.closed:
            self._f.flush()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._f.close()

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
