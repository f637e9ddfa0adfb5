"""A MAVLink 2 link over a real transport, opened from a connection string.

The transport (UDP, TCP, serial) is pymavlink's ``mavutil`` connection, so the
strings users type work as in every MAVLink tool; framing and parsing go
through our own socket-less parser (:func:`drivers.mavlink_codec.parse_stream`),
so bad bytes are counted and never raise.

    link = MavLink.open("udpin:127.0.0.1:14550", system_id=245, component_id=191)
    link.send(frame_bytes)
    msgs = link.poll(timeout_s=0.01)     # good messages, possibly []
    link.close()

Counters: ``rx_frames`` (good messages), ``bad_frames`` (BAD_DATA and
UNKNOWN_*), ``tx_frames``. A link is a context manager; ``close`` is
idempotent.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import time
from typing import Any

from drivers.link import Connection, LinkError, parse_connection
from drivers.mav import mavutil, new_mav, reset_parser
from drivers.mavlink_codec import decode_frames, parse_stream


def _check_port_free(conn: Connection) -> None:
    """mavutil binds UDP with SO_REUSEADDR, which on Linux lets a second process
    bind the same port silently; probe without it so a port in use is an error."""
    if conn.kind not in ("udpin", "tcpin"):
        return
    kind = socket.SOCK_DGRAM if conn.kind == "udpin" else socket.SOCK_STREAM
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind((conn.host, conn.port))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise LinkError(f"connection '{conn.url()}': port {conn.port} is already in use") from None
        raise LinkError(f"connection '{conn.url()}': cannot bind: {exc.strerror}") from None
    finally:
        s.close()


def split_v2(data: bytes, wanted: frozenset[int]) -> tuple[bytes, int] | None:
    """Keep only the MAVLink 2 frames of a datagram whose message id is wanted.

    Walks the frames by their headers (magic 0xFD, payload length, signed
    flag); returns (kept bytes, frames skipped), or None when it does not split
    cleanly into v2 frames (then the caller parses it whole, so nothing is lost
    to a bad header). Kept frames still go through the full CRC check.
    """
    split = v2_frames(data, wanted)
    return None if split is None else (b"".join(split[0]), split[1])


def v2_frames(data: bytes, wanted: frozenset[int] | None = None) -> tuple[list[bytes], int] | None:
    """:func:`split_v2` with the kept frames as a list (all of them when ``wanted`` is None)."""
    out = []
    skipped = 0
    i, n = 0, len(data)
    while i < n:
        if data[i] != 0xFD or i + 10 > n:
            return None
        size = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        if i + size > n:
            return None
        msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        if wanted is None or msgid in wanted:
            out.append(data[i : i + size])
        else:
            skipped += 1
        i += size
    return out, skipped


class MavLink:
    def __init__(self, conn: Connection, transport: Any, system_id: int, component_id: int) -> None:
        self.connection = conn
        self._t = transport
        self.mav = new_mav(system_id, component_id)  # packs with our ids, parses input
        self.rx_frames = 0
        self.bad_frames = 0
        self.tx_frames = 0
        self._closed = False
        self._datagrams = conn.kind in ("udpin", "udpout")
        self.wanted: frozenset[int] | None = None  # decode only these message ids (UDP)
        self.skipped_frames = 0
        self._poller: Any = None  # select.poll on the socket, made at the first poll()

    @classmethod
    def open(cls, spec: str, system_id: int, component_id: int) -> "MavLink":
        conn = parse_connection(spec)
        _check_port_free(conn)
        try:
            if conn.kind == "serial":
                t = mavutil.mavlink_connection(
                    conn.device, baud=conn.baud, source_system=system_id, source_component=component_id
                )
            else:
                t = mavutil.mavlink_connection(
                    conn.url(), source_system=system_id, source_component=component_id
                )
        except (OSError, ValueError) as exc:
            raise LinkError(f"connection '{spec}': {exc}") from None
        return cls(conn, t, system_id, component_id)

    def fileno(self) -> int | None:
        fd = getattr(self._t, "fd", None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    def send(self, frame: bytes) -> None:
        try:
            self._t.write(frame)
            self.tx_frames += 1
        except OSError:
            pass  # a UDP peer not there yet; counted as not sent

    def _read(self) -> bytes:
        try:
            data = self._t.recv()
        except OSError:
            return b""
        if isinstance(data, str):
            return data.encode("latin-1")
        return bytes(data) if data else b""

    def poll(self, timeout_s: float = 0.0, spin_s: float = 0.0) -> list[Any]:
        """Good messages received within ``timeout_s`` (returns early on data).

        ``spin_s``: first busy-poll this long before sleeping in ``select``
        (lockstep: the peer answers within about 0.1 ms, and a sleeping process
        pays the scheduler's wake-up at every hand-over).
        """
        fd = self.fileno()
        out: list[Any] = []
        poller = self._poller
        if poller is None and fd is not None:
            poller = self._poller = select.poll()
            poller.register(fd, select.POLLIN)
        if timeout_s > 0.0 and fd is not None:
            ready = False
            if spin_s > 0.0:
                end = time.perf_counter() + min(spin_s, timeout_s)
                while not ready and time.perf_counter() < end:
                    ready = bool(poller.poll(0))
                    if not ready:
                        os.sched_yield()  # let background work (the recorder) have the core
            if not ready and not select.select([fd], [], [], timeout_s)[0]:
                return out
        for i in range(256):  # drain what is queued, bounded
            if i and self._datagrams and poller is not None and not poller.poll(0):
                break  # nothing more queued: spare the read that fails (an exception in mavutil)
            data = self._read()
            if not data:
                break
            split = None
            if self._datagrams:  # a datagram holds whole frames: no carry-over
                split = v2_frames(data, self.wanted)
                if split is None:
                    reset_parser(self.mav)
            if split is not None:  # whole frames: each decoded on its own, no stream parser
                frames, skipped = split
                self.skipped_frames += skipped
                msgs, n_bad = decode_frames(self.mav, frames)
            else:
                msgs, n_bad = parse_stream(self.mav, data)
            self.bad_frames += n_bad
            self.rx_frames += len(msgs)
            out.extend(msgs)
        return out

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._t.close()
            except OSError:
                pass

    def __enter__(self) -> "MavLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict[str, int]:
        return {"rx_frames": self.rx_frames, "bad_frames": self.bad_frames, "tx_frames": self.tx_frames}
