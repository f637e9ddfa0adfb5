"""The CAN commands through an impairment stage: a python-can bus wrapper.

    port = CanPort.open(...)
    imp = impair_port(port, spec, speed_factor)   # port.bus is now an ImpairedBus
    ...                                           # port.send(...) / port.receive(...) as before
    imp.counts()                                  # {"can_impair_sent": ..., ...}

Every frame the port sends goes through a :class:`drivers.impair.ImpairStage`
(``spec`` applies when its ``dir`` is ``both`` or ``up``: CAN carries
autopilot -> vessel commands): lost, held (delay, jitter), duplicated,
reordered or corrupted. Corruption flips one random bit of the frame's data
field (the id is kept): as if the bus's own CRC had missed it, so what catches
it is the application's checksum (the shipped DBC's ``Checksum`` byte; a
DroneCAN single-frame transfer has none, its node takes the wrong value).

Frames are released onto the real bus when their time has come, at the next
call of the bus (the loop's ``receive`` polls, every few ms, or its next
send): a delay is quantised to that. The stage's clock is mission time: the
monotonic time since the first frame sent times ``speed_factor`` (outage
windows are counted from that frame, the autopilot's first command, about
mission time 0). The port still logs every frame as the autopilot sent it;
what reached the bus is in the vessel side's counters.
"""

from __future__ import annotations

import time

import can

from drivers.impair import ImpairStage

CAN_STREAM = 2  # the random stream of the CAN stage (0, 1: the MAVLink proxy's down, up)


class ImpairedBus:
    """A python-can bus whose ``send`` goes through an impairment stage;
    everything else is the wrapped bus's."""

    def __init__(self, bus: can.BusABC, spec, speed_factor: float = 1.0, clock=time.monotonic) -> None:
        self._bus = bus
        self._clock = clock
        self._speed = speed_factor
        self._t0: float | None = None
        self.stage = ImpairStage(spec, stream=CAN_STREAM, origin_s=0.0)
        self.send_errors = 0

    def now(self) -> float:
        return 0.0 if self._t0 is None else (self._clock() - self._t0) * self._speed

    def release(self, now_s: float | None = None) -> int:
        """Put every frame due by now on the bus; how many."""
        out = self.stage.due_tagged(self.now() if now_s is None else now_s)
        for data, (arb_id, ext, dlc) in out:
            self._put(can.Message(arbitration_id=arb_id, is_extended_id=ext, data=data, dlc=dlc))
        return len(out)

    def _put(self, msg: can.Message) -> None:
        try:
            self._bus.send(msg, timeout=0.0)
        except can.CanError:
            self.send_errors += 1  # a peer's queue full: as the port counts its own

    # ---- the bus API the port uses
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._t0 is None:
            self._t0 = self._clock()
        now = self.now()
        self.stage.push(now, bytes(msg.data), (msg.arbitration_id, msg.is_extended_id, msg.dlc))
        self.release(now)

    def recv(self, timeout: float | None = None):
        self.release()
        return self._bus.recv(timeout)

    def shutdown(self) -> None:
        """Frames still held leave now (they were on their way), then the bus closes."""
        try:
            nd = self.stage.next_due()
            while nd is not None:
                self.release(max(nd, self.now()))
                nd = self.stage.next_due()
        finally:
            self._bus.shutdown()

    def __getattr__(self, name):  # fileno, state, channel_info, ...
        return getattr(self._bus, name)

    def counts(self) -> dict:
        return {f"can_impair_{k}": v for k, v in self.stage.counters.as_dict().items()}


def impair_port(port, spec, speed_factor: float = 1.0) -> ImpairedBus:
    """Wrap ``port``'s bus (a drivers.can_link.CanPort) in an :class:`ImpairedBus`; returns it."""
    port.bus = ImpairedBus(port.bus, spec, speed_factor)
    return port.bus
