"""A MAVLink 2 link over a real transport, opened from a connection string.

The transport (UDP, TCP, serial) is opened by pymavlink's ``mavutil``, so the
strings users type work as in every MAVLink tool. Over UDP the link then sends
and receives on mavutil's socket itself (``sendto`` / ``recvfrom``: mavutil's
``mavudp`` keeps a client set and calls ``time.time()`` per datagram), with
mavutil's addressing: ``udpout`` sends to its address, ``udpin`` to every
address it has heard from. A datagram of whole MAVLink 2 frames is decoded
frame by frame (:func:`drivers.frames.decode_datagram`: the hot-path types
without pymavlink's message objects); anything else, and TCP and serial, goes
through pymavlink's stream parser's rules (a datagram: :func:`drivers.frames.parse_datagram`,
the same outcome without its byte-by-byte walk; TCP and serial:
:func:`drivers.mavlink_codec.parse_stream`). Bad bytes are counted and never raise.

    link = MavLink.open("udpin:127.0.0.1:14550", system_id=245, component_id=191,
                        tlog="run.tlog")     # optional telemetry log, both directions
    link.send(frame_bytes)
    msgs = link.poll(timeout_s=0.01)     # good messages, possibly []
    link.close()                         # closes (and flushes) the tlog too

Counters: ``rx_frames`` (good messages), ``bad_frames`` (BAD_DATA and
UNKNOWN_*), ``skipped_frames`` (frames of ids not ``wanted``, not decoded),
``tx_frames`` (``send`` calls). A link is a context manager; ``close`` is
idempotent.

Trust (README "Signing and source lock"):

* :meth:`use_signing` (drivers/signing.py): every frame sent is signed; every
  frame received must be signed with our key, with an acceptable timestamp,
  else it is dropped and counted (``rejected_unsigned``,
  ``rejected_bad_signature``, ``rejected_replay``, ``rejected_future``);
* :meth:`lock_source`: after the first valid HEARTBEAT (or any frame) of the
  peer's system id, the link is bound to that endpoint (UDP address and
  port): frames claiming that system id from elsewhere are dropped and
  counted (``rejected_source``), and a udpin link sends to the bound endpoint
  only (before it, to the last :data:`MAX_PEERS` addresses heard). A re-bind
  takes a fresh stream from the new endpoint for ``rebind_s`` while the bound
  one is silent. While bound and the bound endpoint is live (a datagram from
  it within ``live_s``, 1 s), a datagram from any other endpoint is dropped
  before it is parsed (a ``recvfrom`` and a compare: a flood from elsewhere
  costs no decoding), counted (``foreign_datagrams``) and alarmed once a
  second with the endpoints it came from; ``read_per_s`` of them a second (50,
  bursts of 100) are still read (``foreign_read``), so a spoofer's frames are
  told apart as before (unsigned, another key, a claimed id) and a moved
  vessel's heartbeats reach the re-bind rule; when the bound endpoint goes
  silent, every endpoint is read again. A poll that read nothing but such
  datagrams waits on for the rest of its timeout, after a 1 ms nap (a flood
  wakes the loop at most a thousand times a second).

What they find goes to ``events`` as (kind, text, is_alarm), each kind at most
once a second (:meth:`take_events`).
"""

from __future__ import annotations

import errno
import math
import os
import select
import socket
import time
from typing import Any

from drivers.frames import decode_datagram, decode_frames, parse_datagram
from drivers.link import Connection, LinkError, parse_connection
from drivers.mav import mavutil, new_mav
from drivers.mavlink_codec import parse_stream
from drivers.tlog import TlogWriter, split_frames

_UDP_MAX = 65536
DRAIN_MAX = 256  # datagrams read in one poll, at most (the loop gets the core back)
FLOOD_NAP_S = 0.001  # a poll woken by foreign datagrams only waits this long before it looks again
DROP_MAX = 8192  # foreign datagrams dropped unread in one poll, at most (about 3 us each)
MAX_PEERS = 4  # udpin before the source lock binds: answer the last few addresses heard, no more
_SIGNED = 0x01
_HEARTBEAT = 0  # MAVLINK_MSG_ID_HEARTBEAT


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
        self._buf = bytearray(_UDP_MAX)  # UDP: every datagram is read into it (no 64 KB bytes made per read)
        self._view = memoryview(self._buf)
        self._dest: tuple[str, int] | None = None  # udpout: where every datagram goes
        self._peers: list[tuple[str, int]] = []  # udpin: every address heard from (mavutil's clients)
        self._last_addr: Any = None
        if self._sock is not None and conn.kind == "udpout":
            self._dest = (socket.gethostbyname(conn.host), conn.port)
            if self._dest[0].startswith("127.") and self._sock.getsockname()[1] == 0:
                try:  # to loopback, from loopback: the socket hears no other interface
                    self._sock.bind(("127.0.0.1", 0))
                except OSError:
                    pass
        self._tlog: TlogWriter | None = tlog
        # trust: signing (use_signing) and the source lock (lock_source)
        self._signing: Any = None
        self._lock: _SourceLock | None = None
        self.peer = "peer"  # what the other end is called in alarms ("vessel", "autopilot")
        self.rejected_unsigned = self.rejected_bad_signature = self.rejected_replay = 0
        self.rejected_future = self.rejected_source = self.unbound_dropped = 0
        self.foreign_datagrams = self.foreign_read = 0  # from other endpoints while the bound one is live
        self.peer_signs = 0  # signed datagrams received while we do not sign
        self.events: list[tuple[str, str, bool]] = []
        self.events_suppressed = 0
        self._event_t: dict[str, float] = {}
        self._mono = time.monotonic

    # ---------------------------------------------------------------- trust
    def use_signing(self, signing: Any, peer: str | None = None) -> None:
        """Sign every frame sent and accept only frames signed with the same key
        (a drivers.signing.Signing); ``peer`` names the other end in alarms."""
        self._signing = signing
        if peer is not None:
            self.peer = peer

    def lock_source(self, system_id: int, heartbeat: bool = True, rebind_s: float = 3.0,
                    peer: str | None = None, live_s: float = 1.0, read_per_s: float = 50.0,
                    read_burst: float = 100.0, pinned: tuple[str, int] | None = None,
                    component_id: int | None = None) -> None:
        """Bind to the endpoint of ``system_id``'s first valid HEARTBEAT (any
        frame with ``heartbeat=False``); see the module docstring. UDP only (a
        serial device or TCP connection is one endpoint already). ``live_s``:
        how recently the bound endpoint must have sent for other endpoints'
        datagrams to be dropped unread (0: never, every datagram is read);
        ``read_per_s`` / ``read_burst``: how many of those are read all the same
        (a token bucket; 0: none). ``pinned``: the endpoint (address, port) known
        to be the peer's: bound from the start, never re-bound. ``component_id``: the
        peer is that component of ``system_id`` (a vessel's autopilot: its other components,
        a companion computer among them, neither bind nor re-bind the lock)."""
        if peer is not None:
            self.peer = peer
        if self._sock is not None:
            self._lock = _SourceLock(system_id, heartbeat, rebind_s, live_s, read_per_s, read_burst, pinned,
                                     component_id)
            if pinned is not None:
                self._event("source", f"pinned to {self.peer} system {system_id} at "
                            f"{_SourceLock._name(pinned)} (hil.vessel_endpoint)", False)

    @property
    def bound(self) -> Any:
        """The endpoint the source lock is bound to (None: not yet, or no lock)."""
        return self._lock.bound if self._lock is not None else None

    def _event(self, kind: str, text: str, alarm: bool = True, now: float | None = None) -> None:
        if now is None:
            now = self._mono()
        if alarm and now - self._event_t.get(kind, -1e18) < 1.0:
            self.events_suppressed += 1
            return
        self._event_t[kind] = now
        self.events.append((kind, text, alarm))

    def take_events(self) -> list[tuple[str, str, bool]]:
        """The trust events since the last call, as (kind, text, is_alarm)."""
        out, self.events = self.events, []
        return out

    def _reject(self, reason: str, sysid: int) -> None:
        peer = self.peer
        if reason == "unsigned":
            self.rejected_unsigned += 1
            self._event("unsigned", f"unsigned frames from system {sysid} dropped ({self.rejected_unsigned} so "
                        f"far): is signing on at the {peer}?")
        elif reason == "bad_signature":
            self.rejected_bad_signature += 1
            self._event("bad_signature", f"frames from system {sysid} with a bad signature dropped "
                        f"({self.rejected_bad_signature} so far): another key at the {peer}, or forged")
        elif reason == "replay":
            self.rejected_replay += 1
            self._event("replay", f"replayed signed frames from system {sysid} dropped ({self.rejected_replay} "
                        "so far): timestamp not newer than its stream's, or a new stream over a minute old")
        elif reason == "future":
            self.rejected_future += 1
            self._event("future", f"signed frames from system {sysid} with a timestamp more than 60 s ahead of "
                        f"our clock dropped ({self.rejected_future} so far): forged, or the {peer}'s clock is off")
        else:
            self.bad_frames += 1

    def _verify(self, frames: list[bytes]) -> tuple[list[bytes], int]:
        """The frames whose signature and timestamp pass; the damaged ones counted as bad."""
        check = self._signing.check
        keep = []
        n_bad = 0
        for f in frames:
            r = check(f)
            if r is None:
                keep.append(f)
            elif r == "bad_crc":
                n_bad += 1
            else:
                self._reject(r, f[5] if len(f) > 5 else -1)
        return keep, n_bad

    def _guarded(self, data: bytes, addr: Any) -> tuple[list[Any], int, int, bool]:
        """A received chunk through signing and the source lock: (messages, n_bad,
        n_skipped, whether it split into frames)."""
        skipped = 0
        split = v2_frames(data) if self._datagrams else None
        if split is not None:
            frames = split[0]
            wanted = self.wanted
            if wanted is not None:
                kept = [f for f in frames if (f[7] | f[8] << 8 | f[9] << 16) in wanted]
                skipped = len(frames) - len(kept)
                frames = kept
            n_bad = 0
            if self._signing is not None:
                frames, n_bad = self._verify(frames)
            msgs, nb = decode_frames(self.mav, frames, signed_ok=self._signing is not None)
            n_bad += nb
        else:
            # a datagram holds whole frames: no carry-over
            msgs, n_bad = parse_datagram(self.mav, data) if self._datagrams else parse_stream(self.mav, data)
            if self._signing is not None and msgs:
                by_buf = {id(m): bytes(m.get_msgbuf()) for m in msgs}
                ok, nb = self._verify(list(by_buf.values()))
                good = set(ok)
                msgs = [m for m in msgs if by_buf[id(m)] in good]
                n_bad += nb
        if self._lock is not None and msgs:
            msgs = self._lock.filter(self, msgs, addr)
        return msgs, n_bad, skipped, split is not None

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

    @property
    def local_port(self) -> int | None:
        """The UDP port this link's socket is bound to (a ``udpin:HOST:0`` link: the free
        port the system chose); None for other kinds of link."""
        if self._sock is None or self.connection.kind != "udpin":
            return None
        return self._sock.getsockname()[1]

    def fileno(self) -> int | None:
        return self._fd

    def _log_out(self, data: bytes) -> None:
        frames = split_frames(data)
        self._tlog.frames(frames if frames is not None else (data,))  # type: ignore[union-attr]

    def send(self, frame: bytes) -> None:
        """Send one datagram (UDP: ``frame`` may hold several frames) or these bytes."""
        if self._signing is not None:
            frame = self._signing.sign_datagram(frame)
            self._signing.maybe_save()
        sock = self._sock
        if sock is not None:
            dest = self._dest
            if dest is None and self._lock is not None and self._lock.bound is not None:
                dest = self._lock.bound  # udpin, bound: the vessel's endpoint only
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
        """The next datagram (UDP; its address becomes ``_last_addr``) or chunk of a
        stream transport (TCP, serial): b"" when none. (benchmarks/lockstep_profile.py
        times the reads here.)"""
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
            if len(self._peers) > MAX_PEERS:  # bounded: one datagram each from many ports must not cost
                old = self._peers.pop(0)
                if isinstance(clients, set):
                    clients.discard(old)
            if isinstance(clients, set):  # mavutil's own view, kept in step
                clients.add(addr)

    def poll(self, timeout_s: float = 0.0, spin_s: float = 0.0) -> list[Any]:
        """Good messages received within ``timeout_s`` (returns early on data).

        ``spin_s``: first busy-poll this long before sleeping in ``select``
        (lockstep: the peer answers within about 0.1 ms, and a sleeping process
        pays the scheduler's wake-up at every hand-over), yielding the core
        between polls (benchmarks/README.md: not yielding, or sleeping in
        ``select`` when yields lose the core, were both measured slower).
        Datagrams from a foreign endpoint dropped unread (the source lock) are
        no data: the wait goes on for the rest of ``timeout_s``.
        """
        fd = self._fd
        out: list[Any] = []
        poller = self._poller
        if poller is None and fd is not None:
            poller = self._poller = select.poll()
            poller.register(fd, select.POLLIN)
        wait = timeout_s > 0.0 and fd is not None
        if wait:
            clock = time.perf_counter
            spin_end = clock() + min(spin_s, timeout_s)
            deadline = spin_end + timeout_s  # as ever: the spin, then up to timeout_s in select
        # the drain's state (one drain a wake-up; inline: this is every step's hot path)
        tlog = self._tlog
        sock = self._sock
        lock = self._lock
        datagrams = self._datagrams
        check = poller is not None and datagrams
        while True:
            if wait:
                ready = False
                if spin_s > 0.0:
                    check_ready = poller.poll
                    while not (ready := bool(check_ready(0))) and clock() < spin_end:
                        os.sched_yield()  # let background work (the recorder) have the core
                if not ready:
                    left = deadline - clock()
                    if left <= 0.0 or not select.select([fd], [], [], left)[0]:
                        return out
            bound = lock.bound if lock is not None else None
            now = self._mono() if bound is not None else None
            kept = dropped = 0
            after_drop = False
            while kept < DRAIN_MAX:
                if check and (kept or dropped) and not after_drop and not poller.poll(0):
                    break  # nothing more queued: spare the read that fails
                if after_drop:  # in a flood: into the link's buffer, no 64 KB bytes made per read
                    try:
                        nb, addr = sock.recvfrom_into(self._buf)  # type: ignore[union-attr]
                    except OSError:
                        break
                    if addr != bound and lock.unread(self, addr, now):  # type: ignore[union-attr]
                        dropped += 1
                        if dropped >= DROP_MAX:
                            break
                        continue
                    after_drop = False
                    if addr == bound:
                        lock.heard = now  # type: ignore[union-attr]
                    data = bytes(self._view[:nb])
                    if addr != self._last_addr:
                        self._heard(addr)
                else:  # the clean path as ever: _read's recvfrom
                    data = self._read()
                    if bound is not None and data:
                        if self._last_addr == bound:
                            lock.heard = now  # type: ignore[union-attr]
                        elif lock.unread(self, self._last_addr, now):  # type: ignore[union-attr]
                            dropped += 1  # a recvfrom and a compare: never parsed
                            if dropped >= DROP_MAX:
                                break
                            after_drop = True
                            continue
                if not data:
                    break
                kept += 1
                if self._signing is not None:
                    msgs, n_bad, skipped, whole = self._guarded(data, self._last_addr)
                    self.skipped_frames += skipped
                    if tlog is not None:  # a capture: what came, accepted or not
                        tlog.frames((split_frames(data) or ()) if whole else (bytes(m.get_msgbuf()) for m in msgs))
                    self.bad_frames += n_bad
                    self.rx_frames += len(msgs)
                    out.extend(msgs)
                    if lock is not None:
                        bound = lock.bound
                        if bound is not None and now is None:
                            now = self._mono()
                    continue
                if data[0] == 0xFD and len(data) > 5 and data[2] & _SIGNED:  # the peer signs, we do not
                    self.peer_signs += 1
                    self._event("peer_signs", f"signed frames from system {data[5]} ({self.peer_signs} so far): the "
                                f"{self.peer} signs and we do not, so it drops what we send: give this process the "
                                "same key (hil.signing.key_file or --signing-key)")
                split = decode_datagram(self.mav, data, self.wanted) if datagrams else None
                if split is not None:  # whole frames: each decoded on its own, no stream parser
                    msgs, n_bad, skipped = split
                    self.skipped_frames += skipped
                    if tlog is not None:
                        tlog.frames(split_frames(data) or ())
                else:
                    # a datagram holds whole frames: no carry-over
                    msgs, n_bad = parse_datagram(self.mav, data) if datagrams else parse_stream(self.mav, data)
                    if tlog is not None and msgs:
                        tlog.frames(bytes(m.get_msgbuf()) for m in msgs)
                if lock is not None:
                    if msgs:
                        msgs = lock.filter(self, msgs, self._last_addr)
                    bound = lock.bound
                    if bound is not None and now is None:
                        now = self._mono()
                self.bad_frames += n_bad
                self.rx_frames += len(msgs)
                out.extend(msgs)
            if kept or out or not wait:
                return out
            # only foreign datagrams, dropped unread: no data, the wait goes on, after a nap that
            # lets a flood queue up (one wake-up a millisecond at most, not one per datagram)
            left = deadline - clock()
            if left <= 0.0:
                return out
            time.sleep(min(FLOOD_NAP_S, left))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._t.close()
            except OSError:
                pass
            if self._signing is not None:
                try:
                    self._signing.close()  # the timestamps, for the next run
                except Exception:
                    pass
            if self._tlog is not None:
                self._tlog.close()

    def __enter__(self) -> "MavLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict[str, int]:
        return {"rx_frames": self.rx_frames, "bad_frames": self.bad_frames, "tx_frames": self.tx_frames,
                "rejected_unsigned": self.rejected_unsigned, "rejected_bad_signature": self.rejected_bad_signature,
                "rejected_replay": self.rejected_replay, "rejected_future": self.rejected_future,
                "rejected_source": self.rejected_source, "unbound_dropped": self.unbound_dropped,
                "peer_signs": self.peer_signs, "foreign_datagrams": self.foreign_datagrams,
                "foreign_read": self.foreign_read}


def trust_hint(link) -> str:
    """Why a peer that talks may still go unheard, from the link's trust counters
    (MavLink.stats), as the end of a "no HEARTBEAT / no answer" line; "" when
    nothing was dropped for trust."""
    stats = getattr(link, "stats", None)
    s = stats() if callable(stats) else {}
    peer = getattr(link, "peer", "peer")
    if s.get("rejected_unsigned"):
        return (f"; {s['rejected_unsigned']} unsigned frames were dropped: signing is on here "
                f"(hil.signing or --signing-key), is it on at the {peer} with the same key?")
    if s.get("rejected_bad_signature"):
        return (f"; {s['rejected_bad_signature']} frames signed with another key were dropped: "
                f"the {peer}'s key is not this one")
    if s.get("rejected_source"):
        return (f"; {s['rejected_source']} frames claiming the {peer}'s system id from another endpoint "
                "were dropped (the source lock)")
    return ""


class _SourceLock:
    """Which endpoint speaks for ``system_id`` (see MavLink.lock_source)."""

    GAP_S = 2.0  # a candidate's stream broken by a longer silence starts over
    TALLY_MAX = 16  # endpoints named in one alarm's count; the others summed

    def __init__(self, system_id: int, heartbeat: bool, rebind_s: float, live_s: float = 1.0,
                 read_per_s: float = 50.0, read_burst: float = 100.0, pinned: Any = None,
                 component_id: int | None = None) -> None:
        self.system_id = system_id
        self.component_id = component_id  # None: any component of the system is the peer
        self.heartbeat = heartbeat
        self.rebind_s = rebind_s
        self.pinned = pinned  # bound from the start and for good (a known endpoint)
        self.bound: Any = pinned
        self.bound_last = 0.0
        self.candidate: Any = None
        self.cand_first = self.cand_last = 0.0
        self.rebinds = 0
        # dropping other endpoints' datagrams unread while the bound one is live
        self.live_s = live_s
        self.heard = -math.inf  # the bound endpoint's last datagram (any bytes), link._mono time
        self.read_per_s, self.read_burst = read_per_s, read_burst
        self.tokens, self.tokens_t = read_burst, -math.inf
        self.tally: dict[Any, int] = {}  # endpoint -> datagrams dropped unread since the last alarm
        self.tally_others = 0
        self.alarm_t = -math.inf

    @staticmethod
    def _name(addr: Any) -> str:
        return f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) and len(addr) >= 2 else str(addr)

    def unread(self, link: "MavLink", addr: Any, now: float) -> bool:
        """A datagram from ``addr``, not the bound endpoint: True to drop it unread
        (counted, alarmed), False to read it (the bound endpoint silent for
        ``live_s``, or one of the ``read_per_s`` read all the same)."""
        if now - self.heard >= self.live_s:
            return False  # the bound endpoint is silent: everyone is heard (a re-bind can happen)
        if self.read_per_s > 0.0 and (now != self.tokens_t or self.tokens >= 1.0):  # else: none left
            tokens = min(self.read_burst, self.tokens + (now - self.tokens_t) * self.read_per_s)
            self.tokens_t = now
            if tokens >= 1.0:
                self.tokens = tokens - 1.0
                link.foreign_read += 1
                return False
            self.tokens = tokens
        link.foreign_datagrams += 1
        tally = self.tally
        if addr in tally:
            tally[addr] += 1
        elif len(tally) < self.TALLY_MAX:
            tally[addr] = 1
        else:
            self.tally_others += 1
        if now - self.alarm_t >= 1.0:
            self._alarm(link, now)
        return True

    def _alarm(self, link: "MavLink", now: float) -> None:
        tally, others = sorted(self.tally.items(), key=lambda kv: -kv[1]), self.tally_others
        n = sum(v for _, v in tally) + others
        named = ", ".join(f"{self._name(a)} ({v})" for a, v in tally[:3])
        more = len(tally) - 3 + (1 if others else 0)
        since = "" if self.alarm_t == -math.inf else f" in the last {now - self.alarm_t:.1f} s"
        link._event("foreign", f"{n} datagram{'s' if n != 1 else ''} from {named}"
                    f"{f' and {more} more endpoint' + ('s' if more > 1 else '') if more > 0 else ''} dropped unread"
                    f"{since} ({link.foreign_datagrams} so far): bound to the {link.peer} at "
                    f"{self._name(self.bound)}, which is live", now=now)
        self.alarm_t = now
        self.tally, self.tally_others = {}, 0

    def filter(self, link: "MavLink", msgs: list[Any], addr: Any) -> list[Any]:
        now = link._mono()
        if addr == self.bound:  # the bound endpoint: all of it (the hot path)
            self.bound_last = now
            return msgs
        sysid, compid = self.system_id, self.component_id
        out = []
        for m in msgs:
            if m.get_srcSystem() != sysid or (compid is not None and m.get_srcComponent() != compid):
                # another system, or another component of the peer's (a companion computer, a
                # camera, a gimbal: on the boat's own endpoint or its own): not the peer, never
                # bound to nor counted as claiming it; the readers take the peer's component only
                out.append(m)
                continue
            evidence = not self.heartbeat or m.get_msgId() == _HEARTBEAT
            if self.bound is None:
                if not evidence:
                    link.unbound_dropped += 1  # the peer's state before its first HEARTBEAT
                    continue
                self.bound, self.bound_last = addr, now
                self.heard = now
                comp = "" if compid is None else f" component {compid}"
                link._event("source", f"bound to {link.peer} system {sysid}{comp} at {self._name(addr)}", False)
            if addr == self.bound:
                self.bound_last = now
                out.append(m)
                continue
            link.rejected_source += 1
            link._event("source_reject", f"frames claiming {link.peer} system {sysid} from {self._name(addr)} "
                        f"dropped ({link.rejected_source} so far): bound to {self._name(self.bound)}")
            if evidence and self.pinned is None:
                if self.candidate != addr or now - self.cand_last > self.GAP_S:
                    self.candidate, self.cand_first = addr, now
                self.cand_last = now
                if now - self.cand_first >= self.rebind_s and now - self.bound_last >= self.rebind_s:
                    old, self.bound, self.bound_last = self.bound, addr, now
                    self.heard = now
                    self.candidate = None
                    self.rebinds += 1
                    link._event("rebind", f"{link.peer} system {sysid} re-bound from {self._name(old)} to "
                                f"{self._name(addr)}: {self.rebind_s:g} s of its stream from there while "
                                f"{self._name(old)} was silent", True)
        return out
