"""The paper's 3-DOF ship model (eq. 2) and a fixed-step RK4 integrator.

State ``(x, y, psi, u, v, r)``: earth-fixed position (m) and heading (rad),
body-fixed surge and sway velocity over ground (m/s) and yaw rate (rad/s)::

    x'   = u cos(psi) - v sin(psi)
    y'   = u sin(psi) + v cos(psi)
    psi' = r
    u'   = ( m22 v r - d11 u_r + tau_u + tau_wu ) / m11
    v'   = (-m11 u r - d22 v_r          + tau_wv ) / m22
    r'   = ((m11 - m22) u v - d33 r + tau_r + tau_wr ) / m33

``u_r, v_r`` are the velocities relative to an irrotational current (equal to
``u, v`` when there is none): the current acts through the damping only. The
math is scalar ``math`` on floats: a plant step is called tens of thousands of
times a run and numpy's per-call overhead would dominate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from shipbase.angles import ssa
from shipbase.model import ShipCoefficients
from shipbase.state import ShipState  # noqa: F401  (the plant's state type, re-exported)


@dataclass(frozen=True, slots=True)
class ShipParams(ShipCoefficients):
    """Inertia (incl. added mass) and linear damping of eq. 2 (the true ship's)."""

    @classmethod
    def from_config(cls, vessel) -> "ShipParams":
        return cls(
            vessel.m11_kg,
            vessel.m22_kg,
            vessel.m33_kg_m2,
            vessel.d11_kg_s,
            vessel.d22_kg_s,
            vessel.d33_kg_m2_s,
        )


class Loads(NamedTuple):
    """Everything acting on the hull over one integration step (held constant).

    ``tau_u`` and ``tau_r`` are the actuator force and moment; the rudder's
    moment ``rudder_gain * u|u|`` (``rudder_gain = N_delta * delta``) is added
    inside the derivative because it depends on the surge speed. ``w*`` are the
    environmental forces in the body frame, ``cx, cy`` the current (earth frame).
    """

    tau_u: float = 0.0
    tau_r: float = 0.0
    rudder_gain: float = 0.0
    wu: float = 0.0
    wv: float = 0.0
    wr: float = 0.0
    cx: float = 0.0
    cy: float = 0.0


def derivatives(p: ShipParams, s: tuple, ld: Loads) -> tuple:
    """Time derivative of the state under constant loads (eq. 2)."""
    _, _, psi, u, v, r = s
    c, sn = math.cos(psi), math.sin(psi)
    ur = u - (ld.cx * c + ld.cy * sn)
    vr = v - (-ld.cx * sn + ld.cy * c)
    tau_r = ld.tau_r + ld.rudder_gain * u * abs(u)
    return (
        u * c - v * sn,
        u * sn + v * c,
        r,
        (p.m22 * v * r - p.d11 * ur + ld.tau_u + ld.wu) / p.m11,
        (-p.m11 * u * r - p.d22 * vr + ld.wv) / p.m22,
        ((p.m11 - p.m22) * u * v - p.d33 * r + tau_r + ld.wr) / p.m33,
    )


def rk4_step(p: ShipParams, s: tuple, h: float, loads_at) -> ShipState:
    """One classical RK4 step of length ``h`` (s); heading wrapped to [-pi, pi).

    ``loads_at(tau)`` returns the :class:`Loads` at ``tau`` in {0, h/2, h}
    after the step's start: actuator inputs are held over the step, smooth
    time-varying disturbances are evaluated at the stage times.
    """
    l0 = loads_at(0.0)
    lm = loads_at(0.5 * h)
    l1 = loads_at(h)
    x0, y0, q0, u0, v0, r0 = s
    k1 = derivatives(p, s, l0)
    hh = 0.5 * h
    k2 = derivatives(
        p,
        (x0 + hh * k1[0], y0 + hh * k1[1], q0 + hh * k1[2], u0 + hh * k1[3], v0 + hh * k1[4], r0 + hh * k1[5]),
        lm,
    )
    k3 = derivatives(
        p,
        (x0 + hh * k2[0], y0 + hh * k2[1], q0 + hh * k2[2], u0 + hh * k2[3], v0 + hh * k2[4], r0 + hh * k2[5]),
        lm,
    )
    k4 = derivatives(
        p,
        (x0 + h * k3[0], y0 + h * k3[1], q0 + h * k3[2], u0 + h * k3[3], v0 + h * k3[4], r0 + h * k3[5]),
        l1,
    )
    h6 = h / 6.0
    return ShipState(
        x0 + h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
        y0 + h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
        ssa(q0 + h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])),
        u0 + h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]),
        v0 + h6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4]),
        r0 + h6 * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5]),
    )


def rk4_step_loads(p: ShipParams, s: tuple, h: float, l0: tuple, lm: tuple, l1: tuple) -> ShipState:
    """:func:`rk4_step` with the loads at 0, h/2 and h given, the derivatives
    written out (the plant's hot path: two calls a control step). The same
    operations in the same order as ``rk4_step`` over :func:`derivatives`, so
    the same bits (tests/unit/test_speed_paths.py)."""
    m11, m22, m33, d11, d22, d33 = p.m11, p.m22, p.m33, p.d11, p.d22, p.d33
    dm = m11 - m22
    cos, sin = math.cos, math.sin
    x0, y0, q0, u0, v0, r0 = s
    hh = 0.5 * h
    # k1 at the start
    tu, tr, rg, wu, wv, wr, cx, cy = l0
    c, sn = cos(q0), sin(q0)
    a1 = u0 * c - v0 * sn
    b1 = u0 * sn + v0 * c
    e1 = (m22 * v0 * r0 - d11 * (u0 - (cx * c + cy * sn)) + tu + wu) / m11
    f1 = (-m11 * u0 * r0 - d22 * (v0 - (-cx * sn + cy * c)) + wv) / m22
    g1 = (dm * u0 * v0 - d33 * r0 + (tr + rg * u0 * abs(u0)) + wr) / m33
    # k2 at the midpoint, from k1
    tu, tr, rg, wu, wv, wr, cx, cy = lm
    q, u, v, r = q0 + hh * r0, u0 + hh * e1, v0 + hh * f1, r0 + hh * g1
    c, sn = cos(q), sin(q)
    a2 = u * c - v * sn
    b2 = u * sn + v * c
    q2 = r
    e2 = (m22 * v * r - d11 * (u - (cx * c + cy * sn)) + tu + wu) / m11
    f2 = (-m11 * u * r - d22 * (v - (-cx * sn + cy * c)) + wv) / m22
    g2 = (dm * u * v - d33 * r + (tr + rg * u * abs(u)) + wr) / m33
    # k3 at the midpoint, from k2 (the same loads)
    q, u, v, r = q0 + hh * q2, u0 + hh * e2, v0 + hh * f2, r0 + hh * g2
    c, sn = cos(q), sin(q)
    a3 = u * c - v * sn
    b3 = u * sn + v * c
    q3 = r
    e3 = (m22 * v * r - d11 * (u - (cx * c + cy * sn)) + tu + wu) / m11
    f3 = (-m11 * u * r - d22 * (v - (-cx * sn + cy * c)) + wv) / m22
    g3 = (dm * u * v - d33 * r + (tr + rg * u * abs(u)) + wr) / m33
    # k4 at the end, from k3
    tu, tr, rg, wu, wv, wr, cx, cy = l1
    q, u, v, r = q0 + h * q3, u0 + h * e3, v0 + h * f3, r0 + h * g3
    c, sn = cos(q), sin(q)
    a4 = u * c - v * sn
    b4 = u * sn + v * c
    e4 = (m22 * v * r - d11 * (u - (cx * c + cy * sn)) + tu + wu) / m11
    f4 = (-m11 * u * r - d22 * (v - (-cx * sn + cy * c)) + wv) / m22
    g4 = (dm * u * v - d33 * r + (tr + rg * u * abs(u)) + wr) / m33
    h6 = h / 6.0
    return tuple.__new__(ShipState, (  # without ShipState's generated __new__ (a Python call)
        x0 + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
        y0 + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
        ssa(q0 + h6 * (r0 + 2.0 * q2 + 2.0 * q3 + r)),
        u0 + h6 * (e1 + 2.0 * e2 + 2.0 * e3 + e4),
        v0 + h6 * (f1 + 2.0 * f2 + 2.0 * f3 + f4),
        r0 + h6 * (g1 + 2.0 * g2 + 2.0 * g3 + g4),
    ))


def kinetic_energy(p: ShipParams, s: tuple) -> float:
    """0.5 (m11 u^2 + m22 v^2 + m33 r^2), J: non-increasing without inputs."""
    return 0.5 * (p.m11 * s[3] ** 2 + p.m22 * s[4] ** 2 + p.m33 * s[5] ** 2)
