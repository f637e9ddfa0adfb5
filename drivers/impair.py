"""A seeded, pure link impairment stage (a network emulator in the manner of
Linux netem) and the parser of its spec string.

    spec = parse_spec("loss=5%,delay=20ms,jitter=10ms,dup=1%,reorder=1%,corrupt=0.1%,outage=35s+2s")
    stage = ImpairStage(spec, seed=spec.seed, stream=DOWN)
    stage.push(now_s, datagram)      # one datagram (or CAN frame payload) in
    for d in stage.due(now_s): ...   # what leaves the stage by now, in order
    stage.next_due()                 # when the next one leaves (None: nothing queued)

No I/O and no clock of its own: every call takes the time (s) from its caller
(a proxy's monotonic clock scaled to mission time, or a SimClock in tests), so
the same seed and the same pushes give the same output, bit for bit.

Semantics, per datagram pushed (the random draws are a fixed six uniforms per
datagram whatever happens to it, so that one impairment's rate never shifts
another's stream):

* ``outage=START+LENGTH``: everything pushed in [START, START+LENGTH) (s after
  the stage's origin: its first push, or ``origin_s``) is dropped. Several
  outages: ``outage=35s+2s;80s+0.3s`` or the key repeated.
* ``loss=P%``: dropped with probability P.
* ``corrupt=P%``: one random bit of the datagram flipped (a MAVLink frame then
  fails its CRC and the receiver counts a bad frame).
* ``delay=D``, ``jitter=J``: held D + U(-J, +J) s (clipped at 0; netem's
  default uniform jitter). Order is kept unless ``reorder`` is given (a
  datagram never leaves before the one pushed before it): a radio link is a
  FIFO. With ``reorder`` > 0, jitter may reorder as in netem.
* ``reorder=P%``: with probability P the datagram is held back and leaves just
  after the next one (a swap of neighbours); held at most ``REORDER_HOLD_S``
  when no next one comes.
* ``dup=P%``: a second copy leaves right after the first.

``dir=both|up|down`` says which directions a user wants impaired (up: autopilot
-> vessel commands, down: vessel -> autopilot state); ``seed=N`` seeds it.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field, replace

import numpy as np

from shipbase.impair_spec import (  # noqa: F401  (the spec's names are part of this module's API)
    DIRECTIONS,
    DOWN,
    MAX_DELAY_S,
    UP,
    ImpairSpec,
    ImpairSpecError,
    parse_spec,
)

REORDER_HOLD_S = 0.1  # a held-back datagram leaves after this when no next one came


@dataclass
class Counters:
    pushed: int = 0  # datagrams in
    sent: int = 0  # datagrams out (duplicates included)
    dropped: int = 0  # by loss
    outage_dropped: int = 0  # in an outage window
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    delay_sum_s: float = 0.0  # over the datagrams sent: time out - time in
    delay_max_s: float = 0.0

    @property
    def delay_mean_s(self) -> float:
        return self.delay_sum_s / self.sent if self.sent else 0.0

    def as_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("pushed", "sent", "dropped", "outage_dropped", "duplicated",
                                            "reordered", "corrupted")}  # fmt: skip
        d["delay_mean_ms"] = 1e3 * self.delay_mean_s
        d["delay_max_ms"] = 1e3 * self.delay_max_s
        return d


@dataclass
class ImpairStage:
    """One direction of an impaired link. ``stream`` (DOWN, UP, or any int)
    picks an independent random stream of ``seed``; a spec that does not
    apply to this stream (``dir=``) passes everything through unchanged."""

    spec: ImpairSpec
    seed: int | None = None
    stream: int = DOWN
    origin_s: float | None = None  # outage time zero; None: the first push
    counters: Counters = field(default_factory=Counters)

    def __post_init__(self) -> None:
        seed = self.spec.seed if self.seed is None else self.seed
        self.rng = np.random.default_rng([seed, self.stream])
        if not self.spec.applies(self.stream):
            self.spec = replace(ImpairSpec(), direction=self.spec.direction, seed=seed)
        self._heap: list[tuple] = []  # (due, seq, pushed at, data, tag)
        self._seq = 0
        self._last_due = -math.inf  # FIFO: the latest due time given out
        self._held: tuple | None = None  # (pushed at, due, data, tag) waiting for the next one

    # ------------------------------------------------------------- in
    def push(self, now_s: float, data: bytes, tag=None) -> None:
        """One datagram in at ``now_s``; ``tag`` (anything) leaves with it and its copies
        (:meth:`due_tagged`): a CAN frame's id, say."""
        sp, c = self.spec, self.counters
        c.pushed += 1
        if self.origin_s is None:
            self.origin_s = now_s
        if not sp.active:  # a clean stage: no draws, straight through
            self._queue(now_s, now_s, data, tag)
            return
        u = self.rng.random(6)  # loss, corrupt, bit, jitter, reorder, dup: always six
        t = now_s - self.origin_s
        if any(a <= t < a + b for a, b in sp.outages):
            c.outage_dropped += 1
            return
        if u[0] < sp.loss:
            c.dropped += 1
            return
        if u[1] < sp.corrupt and data:
            bit = min(int(u[2] * len(data) * 8), len(data) * 8 - 1)
            b = bytearray(data)
            b[bit // 8] ^= 1 << (bit % 8)
            data = bytes(b)
            c.corrupted += 1
        due = now_s + max(0.0, sp.delay_s + sp.jitter_s * (2.0 * u[3] - 1.0))
        if sp.reorder == 0.0:
            due = max(due, self._last_due)  # in order: never before the previous one
        copies = 2 if u[5] < sp.dup else 1
        c.duplicated += copies - 1
        if self._held is not None:  # the next one after a held-back datagram: it goes first
            held_at, _, held, held_tag = self._held
            self._held = None
            for _ in range(copies):
                self._queue(now_s, due, data, tag)
            self._queue(held_at, due, held, held_tag)
            c.reordered += 1  # a swap done (a held one that times out is not counted)
            return
        if u[4] < sp.reorder:
            self._held = (now_s, due, data, tag)
            if copies == 2:
                self._queue(now_s, due, data, tag)  # the copy goes on; the original waits
            return
        for _ in range(copies):
            self._queue(now_s, due, data, tag)

    def _queue(self, pushed_s: float, due_s: float, data: bytes, tag=None) -> None:
        self._last_due = max(self._last_due, due_s)
        heapq.heappush(self._heap, (due_s, self._seq, pushed_s, data, tag))
        self._seq += 1

    # ------------------------------------------------------------- out
    def next_due(self) -> float | None:
        """When the next datagram leaves (s), or None when nothing waits."""
        t = self._heap[0][0] if self._heap else None
        if self._held is not None:
            h = self._held[1] + REORDER_HOLD_S
            t = h if t is None else min(t, h)
        return t

    def due(self, now_s: float) -> list[bytes]:
        """Every datagram whose time has come by ``now_s``, in leaving order."""
        return [d for d, _ in self.due_tagged(now_s)]

    def due_tagged(self, now_s: float) -> list[tuple[bytes, object]]:
        """As :meth:`due`, each datagram with the tag it was pushed with."""
        if self._held is not None and self._held[1] + REORDER_HOLD_S <= now_s:  # no next one came
            held_at, d, data, tag = self._held
            self._held = None
            self._queue(held_at, d + REORDER_HOLD_S, data, tag)
        out = []
        c = self.counters
        while self._heap and self._heap[0][0] <= now_s:
            due_s, _, pushed_s, data, tag = heapq.heappop(self._heap)
            out.append((data, tag))
            c.sent += 1
            c.delay_sum_s += due_s - pushed_s
            c.delay_max_s = max(c.delay_max_s, due_s - pushed_s)
        return out

    def pending(self) -> int:
        return len(self._heap) + (self._held is not None)
