"""A CAN port for a process: a python-can bus opened from config, a standard
log of every frame, and counters.

    port = CanPort.open(can_cfg, channel=None, log_path="runs/x.asc")
    port.send(0x100, data)          # never blocks; a frame the bus refused is counted
    for msg in port.receive(0.0):   # everything queued now (or within the timeout)
        ...
    port.close()

The bus comes from :func:`drivers.can_local.open_bus`, so python-can's
environment variables and ~/.canrc never override the config. The log is
python-can's own writer for the suffix (``.asc``, ``.blf``, ``.log``,
``.csv``), fed with every frame sent and received (sent frames marked Tx),
readable with ``can.LogReader``, replayed by ``python -m can.player`` and read
by the usual CAN tools.

One clock per log
-----------------
python-can's writers take each message's own ``timestamp``, and a received
frame carries whatever its bus put there (the local bus: the sender's
``time.time()`` at sending; another process's clock, so a log mixing it with
our own sends goes backwards, and ``can.player`` then sleeps for the gap).
The port therefore stamps every frame itself, with one clock: a sent frame
when it is handed to the bus, a received one when the port takes it from the
bus. The clock (:meth:`CanPort.clock`) is the wall time at the port's opening
(the run's start) plus ``time.monotonic()`` since then: it never goes back
(whatever NTP does to the wall clock) and keeps python-can's convention of
epoch seconds. An .asc log starts its measurement at the port's opening, so
its times are seconds since the run's start (.blf stores them relative to its
first frame); frames are written in the order they were stamped.
"""

from __future__ import annotations

import select
import time
from pathlib import Path
from typing import Any

import can

from shipbase.errors import UsageError
from drivers.can_local import open_bus


LOG_CHANNEL = 0  # one bus per log: python-can's writers show channel 0 as "1" in .asc


class CanPortError(UsageError):
    """The bus could not be opened: a one-line message naming interface and channel."""


class CanPort:
    def __init__(self, bus: can.BusABC, description: str, log_path: str | Path | None = None) -> None:
        self.bus = bus
        self.description = description
        self._mono0 = time.monotonic()
        self.start_s = time.time()  # the run's start on the wall clock: clock() at the opening
        self.log = can.Logger(str(log_path)) if log_path else None
        self.log_path = str(log_path) if log_path else None
        if isinstance(self.log, can.ASCWriter):
            # the measurement starts now, not at the first frame: times in the file
            # are seconds since the run's start
            self.log.log_event(f"shiphil {description}: frames stamped by this process", self.start_s)
        self.tx_frames = 0
        # frames the bus refused (bus off, a full transmit queue); on the local bus a
        # peer whose receive queue is full loses the frame alone, as on a CAN bus
        # (stats(): peer_drops here, rx_overflow on its side), and the send succeeds
        self.tx_dropped = 0
        self.rx_frames = 0
        try:
            self._fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            self._fd = None

    @classmethod
    def open(cls, can_cfg, *, interface: str | None = None, channel: str | None = None,
             log_path: str | Path | None = None) -> "CanPort":
        iface = interface or can_cfg.interface
        chan = channel or can_cfg.channel
        opts: dict[str, Any] = dict(can_cfg.options)
        opts.setdefault("bitrate", can_cfg.bitrate)
        desc = f"can {iface}:{chan}"
        try:
            bus = open_bus(iface, chan, **opts)
        except ValueError as exc:
            flag = f" (--can-interface {iface}; the config's is {can_cfg.interface!r})" \
                if interface and interface != can_cfg.interface else ""
            raise CanPortError(f"{exc}{flag}") from None
        except (can.CanError, OSError, ImportError, TypeError) as exc:
            first = (str(exc).splitlines() or [type(exc).__name__])[0]
            raise CanPortError(f"can.interface {iface!r}, channel {chan!r}: cannot open: {first}") from None
        try:
            return cls(bus, desc, log_path)
        except (OSError, ValueError) as exc:
            bus.shutdown()
            raise CanPortError(f"CAN log {log_path}: {exc}") from None

    def send(self, arbitration_id: int, data: bytes, *, extended: bool = False, timeout_s: float = 0.0) -> bool:
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended, is_rx=False)
        return self.send_message(msg, timeout_s=timeout_s)

    def clock(self) -> float:
        """This port's time (s): the wall time at its opening plus the monotonic
        time since, so it never goes back; every logged frame is stamped by it."""
        return self.start_s + (time.monotonic() - self._mono0)

    def send_message(self, msg: can.Message, timeout_s: float = 0.0) -> bool:
        """Send (by default without blocking); False, and counted, if the
        frame was not delivered everywhere (a peer's queue full, bus off, ...).
        ``msg.timestamp`` becomes the port's clock at sending."""
        ok = True
        msg.timestamp = self.clock()
        try:
            self.bus.send(msg, timeout=timeout_s)
        except can.CanError:
            ok = False
            self.tx_dropped += 1
        self.tx_frames += 1
        if self.log is not None:  # the channel only on what is logged, never on what is sent
            msg.is_rx = False
            msg.channel = LOG_CHANNEL
            self.log.on_message_received(msg)
        return ok

    def receive(self, timeout_s: float = 0.0, limit: int = 1000) -> list[can.Message]:
        """Frames queued now; if none, wait up to ``timeout_s`` for the first.
        Each frame's ``timestamp`` is re-stamped with the port's clock on
        arrival (the bus's own stamp may be another process's clock)."""
        out: list[can.Message] = []
        t = timeout_s
        while len(out) < limit:
            try:
                msg = self.bus.recv(t)
            except can.CanError:
                break
            if msg is None:
                break
            msg.timestamp = self.clock()
            out.append(msg)
            t = 0.0
        self.rx_frames += len(out)
        if self.log is not None:
            for m in out:
                m.channel = LOG_CHANNEL
                self.log.on_message_received(m)
        return out

    def fileno(self) -> int | None:
        return self._fd

    def wait(self, other_fds: list[int], timeout_s: float) -> None:
        """Block until this bus or one of ``other_fds`` is readable, or the timeout."""
        fds = [f for f in (self._fd, *other_fds) if f is not None]
        if len(fds) < 1 + len(other_fds):  # a bus without a descriptor: poll it briefly
            timeout_s = min(timeout_s, 0.001)
        if timeout_s > 0:
            select.select(fds, [], [], timeout_s)

    def close(self) -> None:
        try:
            self.bus.shutdown()
        finally:
            if self.log is not None:
                self.log.stop()
                self.log = None

    def stats(self) -> dict[str, int]:
        out = {"tx_frames": self.tx_frames, "tx_dropped": self.tx_dropped, "rx_frames": self.rx_frames}
        for key, attr in (("rx_overflow", "overflow_count"), ("peer_drops", "peer_drops")):  # the local bus's
            v = getattr(self.bus, attr, None)
            if isinstance(v, int):
                out[key] = v
        return out
