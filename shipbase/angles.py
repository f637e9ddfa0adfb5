"""Angle helpers (radians)."""

import math

_TWO_PI = 2.0 * math.pi


def ssa(angle_rad: float) -> float:
    """Smallest signed angle: wrap ``angle_rad`` to [-pi, pi).

    Parameters
    ----------
    angle_rad : float
        Any angle, rad.

    Returns
    -------
    float
        The same direction in [-pi, pi), rad.
    """
    a = (angle_rad + math.pi) % _TWO_PI - math.pi
    return a - _TWO_PI if a >= math.pi else a  # a tiny negative sum rounds up to 2 pi
