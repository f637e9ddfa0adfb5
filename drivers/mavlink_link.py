"""A MAVLink 2 link over a real transport, opened from a connection string.

The transport (UDP, TCP, serial) is opened by pymavlink's ``mavutil``, so the
strings users type work as in every MAVLink tool. Over UDP the link then sends
and receives on mavutil's socket itself (``sendto`` / ``recvfrom``: mavutil's
``mavudp`` keeps a client set and calls ``time.time()`` per datagram), with
mavutil's addressing: ``udpout`` sends to its address, ``udpin`` to every
address it has heard from. A datagram of whole MAVLink 2 frames is decoded
frame by frame (:func:`drivers.frames.decode_datagram`: the hot-path types
without pymavlink's message objects); anything else, and TCP and serial, goes
through the stream parser (:func:`drivers.mavlink_codec.parse_stream`). Bad
bytes are counted and never raise.

    link = MavLink.open("udpin:127.0.0.1:14550", system_id=245, component_id=191,
                        tlog="run.tlog")     # optional telemetry log, both directions
    link.send(frame_bytes)
    msgs = link.poll(timeout_s=0.01)     # good messages, possibly []
    link.close()                         # closes (and flushes) the tlog too

Counters: ``rx_frames`` (good messages), ``bad_frames`` (BAD_DATA and
UNKNOWN_*), ``skipped_frames`` (frames of ids not ``wanted``, not decoded),
``tx_frames`` (``send`` calls). A link is a context manager; ``close`` is
idempotent.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import time
from typing import Any

from drivers.frames import decode_datagram
from drivers.link import Connection, LinkError, parse_connection
from drivers.mav import mavutil, new_mav, reset_parser
from drivers.mavlink_codec import parse_stream
from drivers.tlog import TlogWriter, split_frames

_UDP_MAX = 65536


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
    def __init__(self, conn: Connection, transport: Any, system_id: int, component_id: int,
                 tlog: TlogWriter | None = None) -> None:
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
        fd = getattr(transport, "fd", None)
        self._fd = fd if isinstance(fd, int) and fd >= 0 else None
        # UDP: mavutil's socket, used directly (see the module docstring)
        sock = getattr(transport, "port", None) if self._datagrams else None
        self._sock: socket.socket | None = sock if isinstance(sock, socket.socket) else None
        self._dest: tuple[str, int] | None = None  # udpout: where every datagram goes
        self._peers: list[tuple[str, int]] = []  # udpin: every address heard from (mavutil's clients)
        self._last_addr: Any = None
        if self._sock is not None and conn.kind == "udpout":
            self._dest = (socket.gethostbyname(conn.host), conn.port)
        self._tlog: TlogWriter | None = tlog

    @classmethod
    def open(cls, spec: str, system_id: int, component_id: int, tlog: str | os.PathLike | None = None) -> "MavLink":
        """Open the link of connection string ``spec``; with ``tlog``, write every
        frame sent and received to that .tlog file (see :meth:`start_tlog`)."""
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
        link = cls(conn, t, system_id, component_id)
        if tlog is not None:
            try:
                link.start_tlog(tlog)
            except BaseException:
                link.close()
                raise
        return link

    def start_tlog(self, path: str | os.PathLike) -> TlogWriter:
        """From now on, write every frame sent and received to a new .tlog at
        ``path`` (MAVProxy's format, drivers/tlog.py), in the order they go and
        come; it is flushed and closed with the link. A datagram that splits
        into MAVLink 2 frames is logged frame by frame as it was on the wire
        (a corrupted frame too: the log is a capture); other received bytes (a
        stream, a datagram that does not split) as the frames the parser accepted.
        Raises UsageError (one line naming the path) if it cannot be created."""
        if self._tlog is not None:
            self._tlog.close()
        self._tlog = TlogWriter(path)
        return self._tlog

    @property
    def tlog(self) -> TlogWriter | None:
        return self._tlog

    def fileno(self) -> int | None:
        return self._fd

    def _log_out(self, data: bytes) -> None:
        frames = split_frames(data)
        self._tlog.frames(frames if frames is not None else (data,))  # type: ignore[union-attr]

    def send(self, frame: bytes) -> None:
        """Send one datagram (UDP: ``frame`` may hold several frames) or these bytes."""
        sock = self._sock
        if sock is not None:
            dest = self._dest
            if dest is not None:
                try:
                    sock.sendto(frame, dest)
                except OSError:
                    pass  # as mavutil: a UDP peer not there yet
            else:
                for addr in self._peers:
                    try:
                        sock.sendto(frame, addr)
                    except OSError:
                        pass
            self.tx_frames += 1
            if self._tlog is not None and (dest is not None or self._peers):
                self._log_out(frame)
            return
        try:
            self._t.write(frame)
            self.tx_frames += 1
        except OSError:
            return  # a UDP peer not there yet; counted as not sent
        if self._tlog is not None:
            self._log_out(frame)

    def _read(self) -> bytes:
        sock = self._sock
        if sock is not None:
            try:
                data, addr = sock.recvfrom(_UDP_MAX)
            except OSError:
                return b""
            if addr != self._last_addr:
                self._heard(addr)
            return data
        try:
            data = self._t.recv()
        except OSError:
            return b""
        if isinstance(data, str):
            return data.encode("latin-1")
        return bytes(data) if data else b""

    def _heard(self, addr: Any) -> None:
        """A datagram from ``addr``: a udpin link answers every address it has heard from."""
        self._last_addr = addr
        if self._dest is None and addr not in self._peers:
            self._peers.append(addr)
            clients = getattr(self._t, "clients", None)
            if isinstance(clients, set):  # mavutil's own view, kept in step
                clients.add(addr)

    def poll(self, timeout_s: float = 0.0, spin_s: float = 0.0) -> list[Any]:
        """Good messages received within ``timeout_s`` (returns early on data).

        ``spin_s``: first busy-poll this long before sleeping in ``select``
        (lockstep: the peer answers within about 0.1 ms, and a sleeping process
        pays the scheduler's wake-up at every hand-over), yielding the core
        between polls (benchmarks/README.md: not yielding, or sleeping in
        ``select`` when yields lose the core, were both measured slower).
        """
        fd = self._fd
        out: list[Any] = []
        poller = self._poller
        if poller is None and fd is not None:
            poller = self._poller = select.poll()
            poller.register(fd, select.POLLIN)
        if timeout_s > 0.0 and fd is not None:
            ready = False
            if spin_s > 0.0:
                clock = time.perf_counter
                end = clock() + min(spin_s, timeout_s)
                check = poller.poll
                while not (ready := bool(check(0))) and clock() < end:
                    os.sched_yield()  # let background work (the recorder) have the core
            if not ready and not select.select([fd], [], [], timeout_s)[0]:
                return out
        tlog = self._tlog
        for i in range(256):  # drain what is queued, bounded
            if i and self._datagrams and poller is not None and not poller.poll(0):
                break  # nothing more queued: spare the read that fails
            data = self._read()
            if not data:
                break
            split = decode_datagram(self.mav, data, self.wanted) if self._datagrams else None
            if split is not None:  # whole frames: each decoded on its own, no stream parser
                msgs, n_bad, skipped = split
                self.skipped_frames += skipped
                if tlog is not None:
                    tlog.frames(split_frames(data) or ())
            else:
                if self._datagrams:  # a datagram holds whole frames: no carry-over
                    reset_parser(self.mav)
                msgs, n_bad = parse_stream(self.mav, data)
                if tlog is not None and msgs:
                    tlog.frames(bytes(m.get_msgbuf()) for m in msgs)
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
            if self._tlog is not None:
                self._tlog.close()

    def __enter__(self) -> "MavLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict[str, int]:
        return {"rx_frames": self.rx_frames, "bad_frames": self.bad_frames, "tx_frames": self.tx_frames}
