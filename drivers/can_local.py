"""A python-can bus between processes on this host, over Unix datagram sockets.

Nothing here touches a network interface.  Each :class:`LocalCanBus` is a
node: it binds its own ``AF_UNIX``/``SOCK_DGRAM`` socket at
``<socket_dir>/<channel>/<node id>.sock`` and a send writes the frame to every
other ``*.sock`` in that directory, so (as on a CAN bus) every frame sent by
one node reaches every OTHER node on the channel; the sender sees its own
frames only with ``receive_own_messages=True`` (served from memory, marked
``is_rx=False``).

Delivery and ordering
---------------------
As on a CAN bus, a frame sent reaches every other node whatever the others'
receive queues hold, and the sender sees success: one node that does not
read must not make the frames of the others fail.  Linux never drops a
Unix datagram by itself (a receiver's queue holds ``net.unix.max_dgram_qlen``
datagrams, 10 by default, and a sender to a full queue is back-pressured),
so the bus decides: every peer with room gets the frame at once; a peer
whose queue is full is waited for up to ``timeout`` (``None``: up to
:data:`PEER_WAIT_S`; 0, what shiphil's ports use: not at all), and if it
still has no room the frame is lost for that peer alone, as a CAN
controller or a SocketCAN socket whose receive queue is full loses the frame
that does not fit (the newest: a sender cannot take the oldest out of
another process's queue).  Such a peer is marked stalled and is not waited
for again until it takes a frame.  Each peer has a sending socket of its own:
a datagram queued at a peer is charged to its sender's ``SO_SNDBUF`` until
read, and a stalled peer must not use up the buffer the others need.  The
loss is counted for the slow node:
the next frame that reaches it carries the number it lost
(:attr:`LocalCanBus.overflow_count` on its side; the sender keeps
:attr:`LocalCanBus.peer_drops`).  ``send`` raises only for the sender's own
trouble (shut down, a socket error).  Frames from one sender arrive in the
order they were sent.  A socket file with no process behind it
(ECONNREFUSED) is a crashed node and is removed; one that vanishes mid-send
(ENOENT) is skipped.

Wire format (little-endian, fixed :data:`FRAME_SIZE` bytes)
-----------------------------------------------------------
``magic b"LC"``, version u8, flags u8 (bit 0 extended id, 1 remote, 2 error,
3 FD, 4 bitrate switch, 5 error state indicator), timestamp f64 (the
sender's ``time.time()`` at send: one host, one clock, so this is the bus
time of the frame), arbitration_id u32, dlc u8, length u8, sender node id u64,
lost u32 (frames this sender could not hand to this receiver since the last
one it did: the receiver's queue was full), data (64 bytes, the first
``length`` meaningful).  Frames are carried as they
were sent (no CAN validity checks: receivers validate); only what cannot be
represented (more than 64 data bytes, id or dlc outside the field) is refused
at send with ValueError.  A received datagram that is not a well-formed frame
is dropped and counted in :attr:`LocalCanBus.malformed_count`.

Construction goes through :func:`open_bus`, which never lets python-can's
configuration (``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_CONFIG``, ``~/.canrc``)
leak into the bus.

A python-can interface
----------------------
The bus is registered with python-can as the interface ``shiphil-local``
(:data:`INTERFACE`; the ``can.interface`` entry point in pyproject.toml), so
once shiphil is installed python-can's own tools open it like any other::

    python -m can.logger -i shiphil-local -c shiphil -f frames.asc
    python -m can.player -i shiphil-local -c shiphil frames.asc

(the channel is the config's ``can.channel``; the socket directory is the
default one unless ``--socket_dir=DIR`` is given). In a scenario,
``interface = "local"`` and ``"shiphil-local"`` are the same bus.
"""

from __future__ import annotations

import collections
import os
import secrets
import select
import socket
import struct
import tempfile
import threading
import time
from typing import Any

import can
import can.interfaces

__all__ = ["FRAME_SIZE", "INTERFACE", "LOCAL_NAMES", "LocalCanBus", "check_interface", "default_socket_dir",
           "open_bus", "pack_frame", "unpack_frame"]

INTERFACE = "shiphil-local"  # the name python-can knows this bus by (pyproject.toml's can.interface entry point)
LOCAL_NAMES = ("local", INTERFACE)  # what a scenario's can.interface may call it

_MAGIC = b"LC"
_VERSION = 2
_FRAME = struct.Struct("<2sBBdIBBQI64s")
FRAME_SIZE = _FRAME.size  # 92 bytes
PEER_WAIT_S = 1.0  # send(timeout=None) waits this long at most for a peer whose queue is full
# even a send that must not block (timeout 0) waits this long for a full peer that is not
# stalled: a receive queue here holds only net.unix.max_dgram_qlen datagrams (10 by default),
# where a SocketCAN socket holds hundreds, so a node's multi-frame burst (a GetNodeInfo
# answer is 10 frames) would otherwise be cut for a peer that reads, just not at that instant
MIN_PEER_WAIT_S = 0.005
_MAX_DATA = 64
_F_EXT, _F_RTR, _F_ERR, _F_FD, _F_BRS, _F_ESI = (1 << i for i in range(6))
_SUN_PATH_MAX = 107  # sizeof(sockaddr_un.sun_path) - 1 on Linux


def default_socket_dir() -> str:
    """Per-user directory under the temp dir holding one subdirectory per channel."""
    return os.path.join(tempfile.gettempdir(), f"shiphil-can-local-{os.getuid()}")


def pack_frame(msg: can.Message, sender: int = 0, timestamp: float | None = None, lost: int = 0) -> bytes:
    """One datagram for ``msg``; ValueError if it cannot be represented."""
    data = bytes(msg.data or b"")
    if len(data) > _MAX_DATA:
        raise ValueError(f"CAN frame data is {len(data)} bytes, at most {_MAX_DATA} can be carried")
    if not 0 <= msg.arbitration_id <= 0xFFFFFFFF:
        raise ValueError(f"arbitration_id {msg.arbitration_id:#x} does not fit 32 bits")
    if not 0 <= msg.dlc <= 0xFF:
        raise ValueError(f"dlc {msg.dlc} does not fit 8 bits")
    flags = (
        (_F_EXT if msg.is_extended_id else 0)
        | (_F_RTR if msg.is_remote_frame else 0)
        | (_F_ERR if msg.is_error_frame else 0)
        | (_F_FD if msg.is_fd else 0)
        | (_F_BRS if msg.bitrate_switch else 0)
        | (_F_ESI if msg.error_state_indicator else 0)
    )
    ts = time.time() if timestamp is None else timestamp
    return _FRAME.pack(_MAGIC, _VERSION, flags, ts, msg.arbitration_id, msg.dlc, len(data), sender,
                       min(int(lost), 0xFFFFFFFF), data)


def unpack_frame(datagram: bytes, channel: Any = None) -> tuple[can.Message, int] | None:
    """``(message, sender node id)``, or None if ``datagram`` is not a frame of ours."""
    frame = _unpack(datagram, channel)
    return None if frame is None else frame[:2]


def _unpack(datagram: bytes, channel: Any = None) -> tuple[can.Message, int, int] | None:
    """``(message, sender node id, frames lost before it)`` or None."""
    if len(datagram) != FRAME_SIZE:
        return None
    magic, version, flags, ts, arb, dlc, length, sender, lost, data = _FRAME.unpack(datagram)
    if magic != _MAGIC or version != _VERSION or length > _MAX_DATA or flags >> 6:
        return None
    # check=False: deliver the frame as it was sent, the receivers validate.
    msg = can.Message(
        timestamp=ts,
        arbitration_id=arb,
        is_extended_id=bool(flags & _F_EXT),
        is_remote_frame=bool(flags & _F_RTR),
        is_error_frame=bool(flags & _F_ERR),
        is_fd=bool(flags & _F_FD),
        bitrate_switch=bool(flags & _F_BRS),
        error_state_indicator=bool(flags & _F_ESI),
        dlc=dlc,
        data=data[:length],
        channel=channel,
        is_rx=True,
        check=False,
    )
    return msg, sender, lost


def _private_dir(path: str) -> None:
    """Create ``path`` (mode 0700) or check an existing one is ours and private."""
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
    except OSError as exc:
        raise can.CanInitializationError(f"cannot create {path}: {exc}") from exc
    st = os.stat(path)
    if st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise can.CanInitializationError(
            f"{path} must be a directory owned by uid {os.getuid()} with mode 0700 "
            "(otherwise other users could put frames on the bus)"
        )


class LocalCanBus(can.BusABC):
    """A CAN node on a host-local bus named ``channel`` (see the module docstring).

    :param channel: bus name, a single path component (no ``/``).
    :param socket_dir: directory holding the channel directories; default
        :func:`default_socket_dir`.  Nodes meet only if they use the same one.
    :param receive_own_messages: also receive the frames this node sends.
    :param rcvbuf: optional ``SO_RCVBUF`` for this node's socket, in bytes.
    Other keyword arguments (``bitrate``, ...) are accepted and ignored, as by
    python-can's virtual bus.
    """

    def __init__(
        self,
        channel: str,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        socket_dir: str | os.PathLike[str] | None = None,
        rcvbuf: int | None = None,
        **kwargs: Any,
    ) -> None:
        if not isinstance(channel, str) or not channel or "/" in channel or channel in (".", "..") or "\0" in channel:
            raise ValueError(f"LocalCanBus channel must be a non-empty name without '/', got {channel!r}")
        self.channel = channel
        self.channel_info = f"Unix-socket local CAN channel {channel!r}"
        self.receive_own_messages = bool(receive_own_messages)
        self.malformed_count = 0
        self.overflow_count = 0  # frames lost for this node: its queue was full (told by their senders)
        self.peer_drops = 0  # frames this node could not hand to a peer whose queue was full
        self._lost: dict[str, int] = {}  # peer -> frames it lost since the last it took
        self._stalled: set[str] = set()  # peers not waited for (full at the last deadline)
        base = os.fspath(socket_dir) if socket_dir is not None else default_socket_dir()
        _private_dir(base)
        self.directory = os.path.join(base, channel)
        _private_dir(self.directory)
        self.node_id = int.from_bytes(secrets.token_bytes(8), "little")
        self.path = os.path.join(self.directory, f"{self.node_id:016x}.sock")
        if len(os.fsencode(self.path)) > _SUN_PATH_MAX:
            raise can.CanInitializationError(
                f"socket path {self.path!r} is longer than {_SUN_PATH_MAX} bytes; use a shorter socket_dir"
            )
        self._own: collections.deque[can.Message] = collections.deque()
        self._send_lock = threading.Lock()
        self._rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._txs: dict[str, socket.socket] = {}  # peer -> its sending socket (_tx_for)
        try:
            if rcvbuf:
                self._rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf))
            try:
                self._rx.bind(self.path)
            except FileNotFoundError:  # the last node of the channel removed its directory just now
                _private_dir(self.directory)
                self._rx.bind(self.path)
        except OSError as exc:
            self._rx.close()
            raise can.CanInitializationError(f"cannot bind {self.path}: {exc}") from exc
        self._poll = select.poll()
        self._poll.register(self._rx.fileno(), select.POLLIN)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # -- peers -------------------------------------------------------------

    def _peers(self) -> list[str]:
        own = os.path.basename(self.path)
        try:
            names = os.listdir(self.directory)
        except FileNotFoundError:
            return []
        return [os.path.join(self.directory, n) for n in names if n.endswith(".sock") and n != own]

    # -- python-can API ----------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Hand ``msg`` to every other node (see the module docstring): a peer
        whose queue is full is waited for up to ``timeout`` (None: up to
        :data:`PEER_WAIT_S`) unless it is stalled, then it loses the frame
        (counted for it); the send itself succeeds."""
        if self._is_shutdown:
            raise can.CanOperationError("LocalCanBus is shut down")
        now = time.time()
        datagram = pack_frame(msg, self.node_id, now)
        wait = PEER_WAIT_S if timeout is None else max(timeout, MIN_PEER_WAIT_S)
        deadline = time.monotonic() + wait
        with self._send_lock:
            full: list[str] = []
            for peer in self._peers():  # first pass: every peer with room gets it now
                if self._deliver(msg, datagram, now, peer, socket.MSG_DONTWAIT) == "full":
                    full.append(peer)
            for peer in full:  # then wait (up to the deadline) for the back-pressured ones
                left = max(deadline - time.monotonic(), 0.0)
                if left > 0.0 and peer not in self._stalled:
                    tx = self._tx_for(peer)
                    tx.settimeout(left)
                    try:
                        if self._deliver(msg, datagram, now, peer, 0) != "full":
                            continue
                    finally:
                        if tx.fileno() != -1:  # not closed by _gone: the peer went while we waited
                            tx.settimeout(None)
                # lost for this peer alone: its queue is full (a node that does not read)
                self._lost[peer] = self._lost.get(peer, 0) + 1
                self._stalled.add(peer)
                self.peer_drops += 1
        if self.receive_own_messages:
            echo = unpack_frame(datagram, self.channel)[0]
            echo.is_rx = False
            self._own.append(echo)

    def _deliver(self, msg: can.Message, datagram: bytes, now: float, peer: str, flags: int) -> str:
        lost = self._lost.get(peer, 0)
        if lost:  # tell the peer what it missed
            datagram = pack_frame(msg, self.node_id, now, lost)
        r = self._send_one(datagram, peer, flags)
        if r != "full":
            self._lost.pop(peer, None)
            self._stalled.discard(peer)
        return r

    def _tx_for(self, peer: str) -> socket.socket:
        """The sending socket for ``peer``: one each, because a datagram queued
        at a peer is charged to its sender's SO_SNDBUF until read, and a peer
        that never reads must not use up what the others need."""
        tx = self._txs.get(peer)
        if tx is None:
            tx = self._txs[peer] = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        return tx

    def _gone(self, peer: str) -> str:
        tx = self._txs.pop(peer, None)
        if tx is not None:
            tx.close()
        return "gone"

    def _send_one(self, datagram: bytes, peer: str, flags: int) -> str:
        try:
            self._tx_for(peer).sendto(datagram, flags, peer)
        except (BlockingIOError, TimeoutError):
            return "full"
        except ConnectionRefusedError:  # socket file left behind by a dead node
            try:
                os.unlink(peer)
            except OSError:
                pass
            return self._gone(peer)
        except FileNotFoundError:  # node shut down between listdir and sendto
            return self._gone(peer)
        except OSError as exc:
            raise can.CanOperationError(f"sending to {peer}: {exc}", exc.errno) from exc
        return "sent"

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + max(timeout, 0.0)
        while True:
            if self._is_shutdown:  # shut down by another thread while we waited
                raise can.CanOperationError("LocalCanBus is shut down")
            if self._own:
                return self._own.popleft(), False
            try:
                datagram = self._rx.recv(FRAME_SIZE + 1, socket.MSG_DONTWAIT)
            except BlockingIOError:
                datagram = None
            except OSError as exc:
                raise can.CanOperationError(f"receiving on {self.path}: {exc}", exc.errno) from exc
            if datagram is not None:
                frame = _unpack(datagram, self.channel)
                if frame is not None:
                    self.overflow_count += frame[2]
                    return frame[0], False
                self.malformed_count += 1
                continue
            if deadline is None:
                wait_ms = 1000  # wake now and then to notice a shutdown from another thread
            else:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None, False
                wait_ms = max(1, int(left * 1000 + 0.999))
            try:
                self._poll.poll(wait_ms)
            except OSError:  # socket closed by a concurrent shutdown: reported at the loop top
                pass

    def flush_tx_buffer(self) -> None:
        """Nothing to flush: a send returns once every peer has the frame (the
        dronecan package's python-can driver calls this after each send)."""

    def fileno(self) -> int:
        """The receive socket: readable when a peer's frame is queued (own echoes are not signalled)."""
        return self._rx.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        try:
            os.unlink(self.path)
        except OSError:
            pass
        try:
            os.rmdir(self.directory)  # the last node leaves no empty channel directory behind
        except OSError:
            pass
        self._rx.close()
        for tx in self._txs.values():
            tx.close()
        self._txs.clear()

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        """The channels with a node on them now, in the default socket directory."""
        base = default_socket_dir()
        try:
            names = sorted(os.listdir(base))
        except OSError:
            return []
        return [{"interface": INTERFACE, "channel": n} for n in names
                if any(f.endswith(".sock") for f in _listdir(os.path.join(base, n)))]


def _listdir(path: str) -> list[str]:
    try:
        return os.listdir(path)
    except OSError:
        return []


def open_bus(interface: str, channel: str, **options: Any) -> can.BusABC:
    """Open a bus from exactly these arguments, never from python-can's config.

    ``interface="local"`` (or ``"shiphil-local"``) builds a :class:`LocalCanBus`
    directly, installed or not; any other python-can interface goes through
    ``can.Bus(..., ignore_config=True)`` so the
    ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_CONFIG`` environment variables and
    ``~/.canrc`` have no say.  An unknown interface, or an option the
    interface does not take (shipbase.config.CAN_INTERFACE_OPTIONS: python-can's
    buses swallow unknown keywords silently), raises ValueError.
    """
    from shipbase.config import check_can_options  # here: python-can's tools load this module without pydantic

    check_interface(interface)
    bad = check_can_options(interface, options)
    if bad is not None:
        raise ValueError(f"can.options.{bad[0]}: {options[bad[0]]!r}: {bad[1]}")
    if interface in LOCAL_NAMES:
        return LocalCanBus(channel=channel, **options)
    return can.Bus(interface=interface, channel=channel, ignore_config=True, **options)


def check_interface(interface: str) -> None:
    """ValueError (one line) unless ``interface`` is "local" (shiphil-local) or a python-can interface."""
    if interface in LOCAL_NAMES:
        return
    if interface == "udp_multicast":
        raise ValueError("can.interface: 'udp_multicast' sends every frame to a multicast group on the network; "
                         "use 'local' between processes on this host, or socketcan/slcan on a real bus")
    if interface not in can.interfaces.VALID_INTERFACES:
        valid = sorted((set(can.interfaces.VALID_INTERFACES) | set(LOCAL_NAMES)) - {"udp_multicast"})
        raise ValueError(f"can.interface: {interface!r} is not a python-can interface (one of {', '.join(valid)})")
