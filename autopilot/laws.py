"""The pieces both sliding-mode laws share (autopilot/nftsmc.py, autopilot/smc.py).

The two laws differ in their surfaces; the yaw law solved through the coupling
coefficient F = m22 alpha_u - m11 u, the dynamic extension of the surge force,
the switching bounds, the virtual control's gains and the robust variant's
yaw reaching rate are the same code for both, so a fix lands in both.
"""

from __future__ import annotations

import math

from shipbase.numeric import clip, sat, sgn


def switching_bounds(cc) -> tuple[float, float]:
    """The disturbance bounds the switching gains cover (N, N m): the whole
    disturbance (Assumption 2) for the paper's structure, the observer's
    residual d - d_hat for the robust variant."""
    if cc.variant == "robust":
        return cc.observer.residual_surge_N, cc.observer.residual_yaw_Nm
    return cc.disturbance_bounds.tau_wu_N, cc.disturbance_bounds.tau_wr_Nm


def yaw_mu(cc, g, actuators: str, vessel) -> float:
    """The yaw surface's reaching rate (1/s). The paper's structure: mu. The
    robust variant: mu_v, at most the steering gear's full-swing rate
    rate_max / delta_max with a rudder (0.17 /s for 6 deg/s and 35 deg), so
    the law never asks for a rudder swing faster than the gear makes it."""
    if cc.variant != "robust":
        return g.mu
    if actuators == "propeller_rudder":
        pr = vessel.propeller_rudder
        return min(g.mu_v, pr.rudder_rate_max_deg_s / pr.rudder_max_deg)
    return g.mu_v


def virtual_C(cc, actuators: str, vessel) -> float:
    """The virtual control's C (m^2). The robust variant keeps the guidance's
    gain near the path, k / sqrt(C), at most the yaw reaching rate: an outer
    loop faster than the inner one it drives oscillates, and with a rudder
    the inner one is slow (mu_v 0.17 /s: C = 34 m^2 instead of 5)."""
    C = cc.virtual.C_m2
    if cc.variant != "robust":
        return C
    mu_v = yaw_mu(cc, cc.nftsmc, actuators, vessel)
    return max(C, (cc.virtual.k_m_s / mu_v) ** 2)


def yaw_boundary(cc) -> float:
    """The sway surface's boundary layer (m/s^2): sat(S/phi) for sgn(S) in the
    yaw law, robust variant only (0: the sign itself)."""
    return cc.yaw_boundary_layer_m_s2 if cc.variant == "robust" else 0.0


def far_gains(cc, actuators: str = "ideal", vessel=None) -> tuple[float, float]:
    """The virtual control's far-field closing term (k_far m/s, C_far m^2),
    robust variant only. Its closing speed scales with the yaw reaching rate:
    a steering gear slower than mu_v (a rudder at 6 deg/s: 0.17 /s against
    0.5) gets a gentler approach, k_far (0.17/0.5) = 0.68 m/s, or the heading
    overshoots the path at each approach into a limit cycle."""
    if cc.variant != "robust":
        return 0.0, 1.0
    scale = 1.0 if vessel is None else yaw_mu(cc, cc.nftsmc, actuators, vessel) / cc.nftsmc.mu_v
    return cc.virtual.k_far_m_s * min(1.0, scale), cc.virtual.C_far_m2


def yaw_law(c, vt, u, v, r, du, dv, S, slope, dv_e, eta, mu, d_r=0.0, lo=None, hi=None, dd_v=0.0, r_cap=None):
    """The yaw moment that makes a sway surface S = v_e' + (its v_e terms) obey
    S' = -zeta sgn S - mu S (NFTSMC eq. 18, and SMC's s2 with slope = lam_v).

    ``slope`` is d/dv_e of the surface's v_e terms. S' = (F / (m22 m33))
    (N0 + tau_r) + Q2 + slope v_e'; |F| is floored at ``c.F_min`` (sign kept);
    zeta = eta + |F| tau*_wr / (m22 m33) (the paper's zeta3/4 with |F| for Fbar).
    ``d_r`` is the yaw load estimate (N m, in N0), ``dd_v`` the sway load's
    rate (N/s, in v''); ``lo, hi`` the moment the steering can give this step
    (default: the vessel's +-tau_r_max).

    ``r_cap`` (rad/s): the surface is linear in r, S = (F/m22)(r - r*), so
    S = 0 asks for the yaw rate r*. A steering that can hold at most r_cap
    must not be asked for more: beyond it the law becomes a yaw-rate servo
    to +-r_cap (m33 r' = -m33 mu (r - r_c)), blended in over half a cap, so
    the ship turns at the rate it can hold instead of holding S constant
    against a saturated rudder (None: no cap).
    Returns (tau_r_raw, tau_r saturated, F, guard active, N0).
    """
    m11, m22, m33 = c.m11, c.m22, c.m33
    F = m22 * vt.alpha_u - m11 * u
    guard = abs(F) < c.F_min
    Fg = (c.F_min if F >= 0.0 else -c.F_min) if guard else F
    N0 = (m11 - m22) * u * v - c.d33 * r + d_r
    df2 = -r * vt.f1 + vt.h2
    Q2 = -(m11 * du * r + c.d22 * dv - dd_v) / m22 + r * vt.dalpha_u - df2
    zeta = eta + abs(Fg) / (m22 * m33) * c.tau_wr_bound
    sw = sgn(S) if c.phi_v <= 0.0 else sat(S / c.phi_v)
    tau_r_raw = (m22 * m33 / Fg) * (-zeta * sw - mu * S - Q2 - slope * dv_e) - N0
    if r_cap is not None and r_cap > 0.0:
        r_star = r - m22 * S / Fg
        over = abs(r_star) - r_cap
        if over > 0.0:
            # beyond what the steering holds: a yaw-rate servo to the cap,
            # m33 r' = -m33 mu (r - r_c), blended in over half a cap
            r_c = r_cap if r_star > 0.0 else -r_cap
            tau_rate = -m33 * mu * (r - r_c) - N0
            w = min(1.0, over / (0.5 * r_cap))
            tau_r_raw = (1.0 - w) * tau_r_raw + w * tau_rate
    lo = -c.tau_r_max if lo is None else max(lo, -c.tau_r_max)
    hi = c.tau_r_max if hi is None else min(hi, c.tau_r_max)
    return tau_r_raw, clip(tau_r_raw, lo, hi), F, guard, N0


def surge_force(c, state_tau_u: float, dtau: float, dt: float, ctx) -> tuple[float, float, float]:
    """The surge command that makes the applied force follow ``dtau`` (N/s)
    over one step, and the force expected at the end of it.

    Ideal actuators (``ctx.tau_u_applied_N`` None): the force is the
    controller's own state, integrated (the dynamic extension). A propeller
    with a first-order lag T: the applied force tau_a reaches
    tau_a + dt dtau at the end of the step when the demand is
    c = (target - tau_a e) / (1 - e), e = exp(-dt / T), the exact inverse of
    the lag over a zero-order hold; the demand is clipped to the limits.
    Returns (raw demand, clipped demand, expected applied force).
    """
    lo, hi = c.tau_u_min, c.tau_u_max
    if ctx.tau_u_applied_N is None or ctx.thrust_tc_s <= 0.0:
        raw = state_tau_u + dt * dtau
        cmd = clip(raw, lo, hi)
        return raw, cmd, cmd
    ta = ctx.tau_u_applied_N
    e = math.exp(-dt / ctx.thrust_tc_s)
    target = clip(ta + dt * dtau, lo, hi)
    raw = (target - ta * e) / (1.0 - e)
    cmd = clip(raw, lo, hi)
    return raw, cmd, cmd + (ta - cmd) * e
