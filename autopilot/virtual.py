"""The paper's virtual control law (eqs. 3-10) and its time derivatives.

With the position error ``e = p - p_d`` (earth frame) and
``W = sqrt(|e|^2 + C)`` (the square root was lost in the paper's extraction,
see docs/controller.md), the desired earth-frame velocity is
``g = p_d' - k e / W`` and the virtual surge/sway velocities are
``alpha = R(psi)^T g``.

The sliding surfaces need ``alpha'`` and the yaw law needs ``alpha''``, hence
``g'`` and ``g''``; ``g''`` contains ``p_d'''`` and the ship's acceleration
``p''``, which is why every reference gives three derivatives and why the
caller passes the (nominal) body accelerations ``du, dv``.
"""

from __future__ import annotations

import math
from typing import NamedTuple


class Nominal(NamedTuple):
    """Nominal model coefficients the controllers use (eq. 2, no disturbance)."""

    m11: float
    m22: float
    m33: float
    d11: float
    d22: float
    d33: float


class VirtualTerms(NamedTuple):
    """Virtual control and what the surfaces need of it.

    ``alpha_u, alpha_v``: eq. 5 (m/s). ``dalpha_u, dalpha_v``: eq. 10 (m/s^2).
    ``f1, f2 = R^T g'`` and ``h1, h2 = R^T g''``, so that
    ``f1' = r f2 + h1`` and ``f2' = -r f1 + h2``.
    """

    ex: float
    ey: float
    alpha_u: float
    alpha_v: float
    dalpha_u: float
    dalpha_v: float
    f1: float
    f2: float
    h1: float
    h2: float


def virtual_terms(ref, x, y, c, s, u, v, r, du, dv, k, C) -> VirtualTerms:
    """Evaluate eq. 5, eq. 10 and the second derivative terms.

    Parameters
    ----------
    ref : RefSample
        Reference position and three derivatives.
    x, y : float
        Ship position, m. ``c, s`` are cos and sin of the heading.
    u, v, r : float
        Surge, sway (m/s) and yaw rate (rad/s).
    du, dv : float
        Body-frame accelerations u', v' (m/s^2), from the nominal model.
    k, C : float
        Virtual-control gain (m/s) and constant (m^2).
    """
    ex = x - ref.x
    ey = y - ref.y
    # earth-frame velocity and acceleration of the ship
    pdx = u * c - v * s
    pdy = u * s + v * c
    ax_b = du - r * v
    ay_b = dv + r * u
    pddx = ax_b * c - ay_b * s
    pddy = ax_b * s + ay_b * c
    edx = pdx - ref.dx
    edy = pdy - ref.dy
    eddx = pddx - ref.ddx
    eddy = pddy - ref.ddy

    W2 = ex * ex + ey * ey + C
    W = math.sqrt(W2)
    iW = 1.0 / W
    iW3 = iW / W2
    iW5 = iW3 / W2
    m = ex * edx + ey * edy  # e . e'
    n = edx * edx + edy * edy + ex * eddx + ey * eddy  # e'.e' + e.e''

    # phi = e/W and its derivatives
    phx = ex * iW
    phy = ey * iW
    dphx = edx * iW - ex * m * iW3
    dphy = edy * iW - ey * m * iW3
    ddphx = eddx * iW - (2.0 * edx * m + ex * n) * iW3 + 3.0 * ex * m * m * iW5
    ddphy = eddy * iW - (2.0 * edy * m + ey * n) * iW3 + 3.0 * ey * m * m * iW5

    gx = ref.dx - k * phx
    gy = ref.dy - k * phy
    dgx = ref.ddx - k * dphx
    dgy = ref.ddy - k * dphy
    ddgx = ref.dddx - k * ddphx
    ddgy = ref.dddy - k * ddphy

    alpha_u = c * gx + s * gy
    alpha_v = -s * gx + c * gy
    f1 = c * dgx + s * dgy
    f2 = -s * dgx + c * dgy
    h1 = c * ddgx + s * ddgy
    h2 = -s * ddgx + c * ddgy
    return VirtualTerms(
        ex, ey, alpha_u, alpha_v, r * alpha_v + f1, -r * alpha_u + f2, f1, f2, h1, h2
    )
