"""Non-singular fast terminal sliding mode control (the paper's section 3).

Surfaces (eqs. 15-16), on the velocity errors ``u_e = u - alpha_u`` and
``v_e = v - alpha_v``::

    S1 = u_e' + a u_e + b beta(u_e),   S2 = v_e' + a v_e + b beta(v_e)
    beta(e) = |e|^gamma sgn(e)         if |e| >= eps   (power branch, 0)
            = k1 e + k2 e |e|          if |e| <  eps   (switch branch, 1)

Reaching law on each surface: ``S' = -zeta sgn(S) - mu S``.

* Surge: S1 contains ``u'`` and so ``tau_u`` itself; S1' contains ``tau_u'``.
  We implement the dynamic extension: the law is solved for ``tau_u'``, which
  is integrated at the controller rate, so ``tau_u`` is a controller state and
  the sign function acts on its derivative (the smoothness of NFTSMC).
* Yaw: S2 has no input; S2' contains ``r'`` with the coefficient
  ``F / (m22 m33)``, ``F = m22 alpha_u - m11 u`` (the paper's F = H), so
  ``tau_r`` is algebraic. ``|F|`` is floored (sign kept) near its zeros.

``u'`` and ``v'`` come from the nominal model with the controller's own
``tau_u`` (the disturbance is unknown; INS accelerations are too noisy to
differentiate again). Derivation and term-by-term mapping to the paper's
A, B, D, E, F, G, H, I: docs/controller.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from autopilot.controller import NO_CONTEXT, Command, Internals, Measured, StepContext, StepResult
from autopilot.virtual import virtual_terms


class NftsmcState(NamedTuple):
    """The dynamic extension's state: the surge force being integrated (N)."""

    tau_u_N: float = 0.0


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


def _sgn(x: float) -> float:
    return 1.0 if x > 0.0 else -1.0 if x < 0.0 else 0.0


def _sat(x: float) -> float:
    return -1.0 if x < -1.0 else 1.0 if x > 1.0 else x


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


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
    sw = _sgn(S) if c.phi_v <= 0.0 else _sat(S / c.phi_v)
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
    return tau_r_raw, _clip(tau_r_raw, lo, hi), F, guard, N0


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
        cmd = _clip(raw, lo, hi)
        return raw, cmd, cmd
    ta = ctx.tau_u_applied_N
    e = math.exp(-dt / ctx.thrust_tc_s)
    target = _clip(ta + dt * dtau, lo, hi)
    raw = (target - ta * e) / (1.0 - e)
    cmd = _clip(raw, lo, hi)
    return raw, cmd, cmd + (ta - cmd) * e


@dataclass(frozen=True, slots=True)
class Nftsmc:
    """NFTSMC with the paper's structure; gains and nominal model frozen."""

    m11: float
    m22: float
    m33: float
    d11: float
    d22: float
    d33: float
    a: float
    b: float
    gamma: float
    eps: float
    k1: float
    k2: float
    eta1: float
    eta2: float
    eta3: float
    eta4: float
    mu: float
    k: float
    C: float
    k_far: float
    C_far: float
    tau_wu_bound: float
    tau_wr_bound: float
    F_min: float
    tau_u_min: float
    tau_u_max: float
    tau_r_max: float
    a_v: float
    b_v: float
    phi_v: float
    mu_v: float

    name = "nftsmc"

    @classmethod
    def from_config(cls, cc, vessel, actuators: str = "ideal") -> "Nftsmc":
        g = cc.nftsmc
        k1, k2 = g.k1_k2()
        lim = vessel.limits
        return cls(
            vessel.m11_kg, vessel.m22_kg, vessel.m33_kg_m2,
            vessel.d11_kg_s, vessel.d22_kg_s, vessel.d33_kg_m2_s,
            g.a, g.b, g.gamma, g.eps, k1, k2,
            g.eta1, g.eta2, g.eta3, g.eta4, g.mu,
            cc.virtual.k_m_s, virtual_C(cc, actuators, vessel), *far_gains(cc, actuators, vessel),
            *switching_bounds(cc),
            vessel.m11_kg * cc.yaw_guard_speed_m_s,
            lim.tau_u_min_N, lim.tau_u_max_N, lim.tau_r_max_Nm,
            g.a_v, g.b_v, yaw_boundary(cc), yaw_mu(cc, g, actuators, vessel),
        )  # fmt: skip

    def initial_state(self, tau_u_N: float = 0.0) -> NftsmcState:
        return NftsmcState(_clip(tau_u_N, self.tau_u_min, self.tau_u_max))

    # beta and its slope, with the branch taken
    def _beta(self, e: float) -> tuple[float, float, int]:
        ae = abs(e)
        if ae >= self.eps:
            p = ae**self.gamma
            return (p if e > 0 else -p), self.gamma * p / ae, 0
        return self.k1 * e + self.k2 * e * ae, self.k1 + 2.0 * self.k2 * ae, 1

    def beta_slope_bound(self, branch: int) -> float:
        """Upper bound of beta' on a branch: gamma eps^(gamma-1), or k1 + 2|k2| eps."""
        if branch == 0:
            return self.gamma * self.eps ** (self.gamma - 1.0)
        return abs(self.k1) + 2.0 * abs(self.k2) * self.eps

    def step(self, state: NftsmcState, ref, meas: Measured, dt: float, ctx: StepContext = NO_CONTEXT) -> StepResult:
        m11, m22, m33 = self.m11, self.m22, self.m33
        d11, d22 = self.d11, self.d22
        a, b, mu = self.a, self.b, self.mu
        _, _, psi, u, v, r = meas
        d_u, d_v, d_r = ctx.loads
        tau_u = state.tau_u_N if ctx.tau_u_applied_N is None else ctx.tau_u_applied_N
        c, s = math.cos(psi), math.sin(psi)

        # accelerations from the model with the force acting now and the load estimate
        du = (m22 * v * r - d11 * u + tau_u + d_u) / m11
        dv = (-m11 * u * r - d22 * v + d_v) / m22
        vt = virtual_terms(ref, meas.x, meas.y, c, s, u, v, r, du, dv, self.k, self.C, self.k_far, self.C_far)

        u_e = u - vt.alpha_u
        v_e = v - vt.alpha_v
        du_e = du - vt.dalpha_u
        dv_e = dv - vt.dalpha_v
        bu, dbu, br_u = self._beta(u_e)
        bv, dbv, br_v = self._beta(v_e)
        av, bvv = self.a_v, self.b_v
        S1 = du_e + a * u_e + b * bu
        S2 = dv_e + av * v_e + bvv * bv
        lin_u = a + b * dbu  # d/du_e of (a u_e + b beta(u_e))
        lin_v = av + bvv * dbv

        # ---- yaw: S2' = (F / (m22 m33)) (N0 + tau_r) + Q2 + lin_v dv_e
        eta_v = self.eta3 if br_v == 0 else self.eta4
        tau_r_raw, tau_r, F, guard, N0 = yaw_law(
            self, vt, u, v, r, du, dv, S2, lin_v, dv_e, eta_v, self.mu_v, d_r, ctx.tau_r_min_Nm, ctx.tau_r_max_Nm,
            ctx.load_rates.d_v_N, ctx.yaw_rate_cap_rad_s,
        )

        # ---- surge: S1' = tau_u'/m11 + r' (m22 v / m11 - alpha_v) + Q1
        dr = (N0 + tau_r) / m33
        df1 = r * vt.f2 + vt.h1
        Q1 = (m22 * dv * r - d11 * du) / m11 - r * vt.dalpha_v - df1 + lin_u * du_e
        zeta_u = (self.eta1 if br_u == 0 else self.eta2) + abs(
            a + b * self.beta_slope_bound(br_u) - d11 / m11
        ) / m11 * self.tau_wu_bound
        dtau_u = m11 * (-zeta_u * _sgn(S1) - mu * S1 - dr * (m22 * v / m11 - vt.alpha_v) - Q1) - ctx.load_rates.d_u_N
        tau_u_raw, tau_u_cmd, tau_u_next = surge_force(self, tau_u, dtau_u, dt, ctx)

        return StepResult(
            Command(tau_u_cmd, tau_r),
            NftsmcState(tau_u_next),
            Internals(
                vt.ex, vt.ey, u_e, v_e, vt.alpha_u, vt.alpha_v, S1, S2,
                br_u, br_v, guard, F, tau_u_raw, tau_r_raw,
            ),
        )  # fmt: skip
