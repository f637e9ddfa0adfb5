"""The impairment spec: what ``shiphil run --impair`` and ``[hil.impair]``
take, parsed and checked (pure; the stage that applies it is drivers/impair.py).

    parse_spec("loss=5%,delay=20ms,jitter=10ms,dup=1%,reorder=1%,corrupt=0.1%,outage=35s+2s;80s+0.3s,dir=down,seed=1")

Items, comma-separated, each at most once (``outage`` may repeat): ``loss``,
``dup``, ``reorder``, ``corrupt`` as percentages (0-100%); ``delay``,
``jitter`` as durations (``20ms``, ``0.1s``; 0 to 10 s); ``outage`` as
START+LENGTH in seconds (several separated by ``;``); ``dir=both|up|down``;
``seed=N``. A mistake raises :class:`ImpairSpecError`, one line naming the item.
Lives in shipbase so the config schema can check ``hil.impair.spec`` at load.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from shipbase.errors import UsageError

DOWN, UP = 0, 1  # stream numbers of the two directions (independent random streams of one seed)
DIRECTIONS = ("both", "up", "down")
MAX_DELAY_S = 10.0  # a larger delay or jitter is a typing mistake (20s for 20ms)
MAX_OUTAGE_S = 30 * 86400.0  # a scenario's longest duration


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
