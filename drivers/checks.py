"""The encoders' guard on every value they put on a wire: no NaN, no inf,
nothing that is not a number (shared by the MAVLink, DBC and DroneCAN codecs)."""

from __future__ import annotations

import math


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
