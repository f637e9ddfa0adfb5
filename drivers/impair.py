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
import re
from dataclasses import dataclass, field, replace

import numpy as np

from shipbase.errors import UsageError

DOWN, UP = 0, 1  # stream numbers of the two directions (independent random streams of one seed)
DIRECTIONS = ("both", "up", "down")
MAX_DELAY_S = 10.0  # a larger delay or jitter is a typing mistake (20s for 20ms)
MAX_OUTAGE_S = 30 * 86400.0  # a scenario's longest duration
REORDER_HOLD_S = 0.1  # a held-back datagram leaves after this when no next one came


class ImpairSpecError(UsageError):
    """A bad impairment spec: one line naming the item and what was expected."""


@dataclass(frozen=True)
class ImpairSpec:
    """Probabilities as fractions (0..1), times in seconds."""

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    outages: tuple[tuple[float, float], ...] = ()  # (start, length)
    direction: str = "both"
    seed: int = 0

    @property
    def active(self) -> bool:
        """Does it change anything at all?"""
        return bool(self.loss or self.delay_s or self.jitter_s or self.dup or self.reorder or self.corrupt
                    or self.outages)  # fmt: skip

    def applies(self, stream: int) -> bool:
        return self.direction == "both" or self.direction == ("down" if stream == DOWN else "up")

    def text(self) -> str:
        """The canonical spec string (parse_spec(spec.text()) == spec)."""
        items = []
        for key, v in (("loss", self.loss), ("dup", self.dup), ("reorder", self.reorder), ("corrupt", self.corrupt)):
            if v:
                items.append(f"{key}={_num(100 * v)}%")
        for key, v in (("delay", self.delay_s), ("jitter", self.jitter_s)):
            if v:
                items.append(f"{key}={_num(1000 * v)}ms")
        if self.outages:
            items.append("outage=" + ";".join(f"{_num(a)}s+{_num(b)}s" for a, b in self.outages))
        items.append(f"dir={self.direction}")
        items.append(f"seed={self.seed}")
        return ",".join(items)


def _num(x: float) -> str:
    return f"{x:.12g}"


_NUM = r"[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?"
_PCT = re.compile(rf"^({_NUM})%$")
_DUR = re.compile(rf"^({_NUM})(ms|s)$")
_OUT_PART = re.compile(rf"^({_NUM})(ms|s)?$")


def _percent(item: str, value: str, where: str) -> float:
    m = _PCT.match(value)
    if not m:
        raise ImpairSpecError(f"{where} '{item}': expected a percentage like 5%")
    p = float(m.group(1))
    if not 0.0 <= p <= 100.0:
        raise ImpairSpecError(f"{where} '{item}': {value} is out of range (0-100%)")
    return p / 100.0


def _duration(item: str, value: str, where: str) -> float:
    m = _DUR.match(value)
    if not m:
        raise ImpairSpecError(f"{where} '{item}': expected a duration like 20ms or 0.1s")
    d = float(m.group(1)) * (1e-3 if m.group(2) == "ms" else 1.0)
    if not 0.0 <= d <= MAX_DELAY_S:
        raise ImpairSpecError(f"{where} '{item}': {value} is out of range (0 to {MAX_DELAY_S:g} s)")
    return d


def _outages(item: str, value: str, where: str) -> list[tuple[float, float]]:
    out = []
    for part in value.split(";"):
        ab = part.strip().split("+")
        ms = [_OUT_PART.match(x.strip()) for x in ab]
        if len(ab) != 2 or not all(ms):
            raise ImpairSpecError(f"{where} '{item}': expected START+LENGTH in seconds like 35s+2s "
                                  "(several: 35s+2s;80s+0.3s)")  # fmt: skip
        a, b = (float(m.group(1)) * (1e-3 if m.group(2) == "ms" else 1.0) for m in ms)
        if not (0.0 <= a <= MAX_OUTAGE_S and 0.0 < b <= MAX_OUTAGE_S):
            raise ImpairSpecError(f"{where} '{item}': {part.strip()}: start must be >= 0 and length > 0 "
                                  f"(at most {MAX_OUTAGE_S:g} s)")  # fmt: skip
        out.append((a, b))
    return out


_KEYS = ("loss", "delay", "jitter", "dup", "reorder", "corrupt", "outage", "dir", "seed")


def parse_spec(text: str, where: str = "impair", direction: str = "both", seed: int = 0) -> ImpairSpec:
    """``"loss=5%,delay=20ms,...,outage=35s+2s;80s+0.3s,dir=down,seed=3"`` -> ImpairSpec.

    ``where`` starts the error message (``impair 'loss=5': expected a
    percentage like 5%``); ``direction`` and ``seed`` are the defaults the
    items ``dir=`` and ``seed=`` replace. An empty string is no impairment."""
    kw: dict = {"direction": direction, "seed": seed}
    outages: list[tuple[float, float]] = []
    seen: set[str] = set()
    for raw in text.split(","):
        item = raw.strip()
        if not item:
            continue
        key, eq, value = (s.strip() for s in item.partition("="))
        if key not in _KEYS:
            raise ImpairSpecError(f"{where} '{item}': unknown impairment {key!r} (one of {', '.join(_KEYS)})")
        if not eq or not value:
            raise ImpairSpecError(f"{where} '{item}': expected {key}=VALUE")
        if key in seen and key != "outage":
            raise ImpairSpecError(f"{where} '{item}': {key} given twice")
        seen.add(key)
        if key in ("loss", "dup", "reorder", "corrupt"):
            kw[key] = _percent(item, value, where)
        elif key in ("delay", "jitter"):
            kw[f"{key}_s"] = _duration(item, value, where)
        elif key == "outage":
            outages += _outages(item, value, where)
        elif key == "dir":
            if value not in DIRECTIONS:
                raise ImpairSpecError(f"{where} '{item}': expected dir=both, dir=up (autopilot -> vessel) "
                                      "or dir=down (vessel -> autopilot)")  # fmt: skip
            kw["direction"] = value
        else:  # seed
            if not re.fullmatch(r"[0-9]{1,19}", value):
                raise ImpairSpecError(f"{where} '{item}': expected a whole number >= 0 like seed=1")
            kw["seed"] = int(value)
    return ImpairSpec(outages=tuple(sorted(outages)), **kw)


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
        self._heap: list[tuple[float, int, float, bytes]] = []  # (due, seq, pushed at, data)
        self._seq = 0
        self._last_due = -math.inf  # FIFO: the latest due time given out
        self._held: tuple[float, float, bytes] | None = None  # (pushed at, due, data) waiting for the next

    # ------------------------------------------------------------- in
    def push(self, now_s: float, data: bytes) -> None:
        sp, c = self.spec, self.counters
        c.pushed += 1
        if self.origin_s is None:
            self.origin_s = now_s
        if not sp.active:  # a clean stage: no draws, straight through
            self._queue(now_s, now_s, data)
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
            held_at, _, held = self._held
            self._held = None
            for _ in range(copies):
                self._queue(now_s, due, data)
            self._queue(held_at, due, held)
            c.reordered += 1  # a swap done (a held one that times out is not counted)
            return
        if u[4] < sp.reorder:
            self._held = (now_s, due, data)
            if copies == 2:
                self._queue(now_s, due, data)  # the copy goes on; the original waits
            return
        for _ in range(copies):
            self._queue(now_s, due, data)

    def _queue(self, pushed_s: float, due_s: float, data: bytes) -> None:
        self._last_due = max(self._last_due, due_s)
        heapq.heappush(self._heap, (due_s, self._seq, pushed_s, data))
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
        if self._held is not None and self._held[1] + REORDER_HOLD_S <= now_s:  # no next one came
            held_at, d, data = self._held
            self._held = None
            self._queue(held_at, d + REORDER_HOLD_S, data)
        out = []
        c = self.counters
        while self._heap and self._heap[0][0] <= now_s:
            due_s, _, pushed_s, data = heapq.heappop(self._heap)
            out.append(data)
            c.sent += 1
            c.delay_sum_s += due_s - pushed_s
            c.delay_max_s = max(c.delay_max_s, due_s - pushed_s)
        return out

    def pending(self) -> int:
        return len(self._heap) + (self._held is not None)
