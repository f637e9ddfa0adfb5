"""The 3-DOF model's coefficients (the paper's eq. 2), declared once.

The plant (plant_emulator/model.py) and every model-based part of the
autopilot (the controllers, the disturbance observer, turn first) carry the
same six numbers; each of those classes extends this one, so the names,
order and units are the same everywhere and the autopilot's nominal model is
visibly the same kind of thing as the plant's true one.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ShipCoefficients:
    """Inertia incl. added mass and linear damping, SI: m11, m22 (kg), m33
    (kg m^2), d11, d22 (kg/s), d33 (kg m^2/s)."""

    m11: float
    m22: float
    m33: float
    d11: float
    d22: float
    d33: float
