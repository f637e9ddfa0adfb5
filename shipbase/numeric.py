"""Numeric guards and scalings shared by every layer (pure, floats only).

- :func:`finite`: the encoders' guard on every value they put on a wire (no
  NaN, no inf, nothing that is not a number);
- :func:`normalise` / :func:`denormalise`: a physical command to and from the
  -1..1 of a wire (piecewise linear, 0 stays 0 with asymmetric limits);
- :func:`clip`, :func:`sgn`, :func:`sat`: the three scalar helpers the laws use.
"""

from __future__ import annotations

import math


def clip(x: float, lo: float, hi: float) -> float:
    """``x`` limited to [lo, hi]."""
    return lo if x < lo else hi if x > hi else x


def sgn(x: float) -> float:
    """-1, 0 or 1."""
    return 1.0 if x > 0.0 else -1.0 if x < 0.0 else 0.0


def sat(x: float) -> float:
    """``x`` limited to [-1, 1] (a boundary layer's sign)."""
    return -1.0 if x < -1.0 else 1.0 if x > 1.0 else x


def finite(name: str, value: float, limit: float | None = None) -> float:
    """``value`` as a float; ValueError naming ``name`` if it is not a number,
    not finite, or (with ``limit``) beyond +-limit."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if limit is not None and abs(v) > limit:
        raise ValueError(f"{name} = {v!r} outside [-{limit}, {limit}]")
    return v


def _check_limits(lo: float, hi: float) -> tuple[float, float]:
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= 0.0 <= hi and lo < hi):
        raise ValueError(f"need finite lo <= 0 <= hi, lo < hi; got {lo}, {hi}")
    return lo, hi


def normalise(value: float, lo: float, hi: float) -> float:
    """Physical value -> [-1, 1], piecewise linear: lo -> -1, 0 -> 0, hi -> +1, clipped.

    Raises ValueError on a non-finite value (NaN or inf: must never reach an actuator).
    With lo == 0 (or hi == 0) that side maps to 0.
    """
    lo, hi = _check_limits(lo, hi)
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"cannot normalise non-finite value {value!r}")
    if x >= 0.0:
        n = x / hi if hi > 0.0 else 0.0
    else:
        n = x / -lo if lo < 0.0 else 0.0
    return min(1.0, max(-1.0, n))


def denormalise(n: float, lo: float, hi: float) -> float:
    """[-1, 1] -> physical value, inverse of :func:`normalise` (input clipped to [-1, 1])."""
    lo, hi = _check_limits(lo, hi)
    x = float(n)
    if not math.isfinite(x):
        raise ValueError(f"cannot denormalise non-finite value {n!r}")
    x = min(1.0, max(-1.0, x))
    return x * hi if x >= 0.0 else -x * lo
