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


def virtual_terms(ref, x, y, c, s, u, v, r, du, dv, k, C, k_far=0.0, C_far=1.0) -> VirtualTerms:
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
    k_far, C_far : float
        A second closing term ``- k_far e / sqrt(|e|^2 + C_far)`` (m/s, m^2)
        for large errors (0: the paper's law). With C_far >> C it adds little
        near the path and up to k_far of closing speed far from it.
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
    m = ex * edx + ey * edy  # e . e'
    n = edx * edx + edy * edy + ex * eddx + ey * eddy  # e'.e' + e.e''
    ee = ex * ex + ey * ey

    # k phi = k e/W and its derivatives (W' = m / W, m' = n)
    phx, phy, dphx, dphy, ddphx, ddphy = _phi(k, ee + C, ex, ey, edx, edy, eddx, eddy, m, n)
    if k_far != 0.0:
        p2 = _phi(k_far, ee + C_far, ex, ey, edx, edy, eddx, eddy, m, n)
        phx += p2[0]
        phy += p2[1]
        dphx += p2[2]
        dphy += p2[3]
        ddphx += p2[4]
        ddphy += p2[5]

    gx = ref.dx - phx
    gy = ref.dy - phy
    dgx = ref.ddx - dphx
    dgy = ref.ddy - dphy
    ddgx = ref.dddx - ddphx
    ddgy = ref.dddy - ddphy

    alpha_u = c * gx + s * gy
    alpha_v = -s * gx + c * gy
    f1 = c * dgx + s * dgy
    f2 = -s * dgx + c * dgy
    h1 = c * ddgx + s * ddgy
    h2 = -s * ddgx + c * ddgy
    return VirtualTerms(
        ex, ey, alpha_u, alpha_v, r * alpha_v + f1, -r * alpha_u + f2, f1, f2, h1, h2
    )


def _phi(k, W2, ex, ey, edx, edy, eddx, eddy, m, n):
    """k phi = k e / W with W^2 = ``W2``, and its first two time derivatives."""
    W = math.sqrt(W2)
    iW = k / W
    iW3 = iW / W2
    iW5 = iW3 / W2
    return (
        ex * iW,
        ey * iW,
        edx * iW - ex * m * iW3,
        edy * iW - ey * m * iW3,
        eddx * iW - (2.0 * edx * m + ex * n) * iW3 + 3.0 * ex * m * m * iW5,
        eddy * iW - (2.0 * edy * m + ey * n) * iW3 + 3.0 * ey * m * m * iW5,
    )
