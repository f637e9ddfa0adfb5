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

from autopilot.controller import (
    NO_CONTEXT,
    Command,
    Internals,
    Measured,
    StepContext,
    StepResult,
)
from autopilot.laws import (
    far_gains,
    surge_force,
    switching_bounds,
    virtual_C,
    yaw_boundary,
    yaw_law,
    yaw_mu,
)
from autopilot.virtual import virtual_terms
from shipbase.model import ShipCoefficients
from shipbase.numeric import clip, sgn


class NftsmcState(NamedTuple):
    """The dynamic extension's state: the surge force being integrated (N)."""

    tau_u_N: float = 0.0


@dataclass(frozen=True, slots=True)
class Nftsmc(ShipCoefficients):
    """NFTSMC with the paper's structure; gains and nominal model frozen."""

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
        return NftsmcState(clip(tau_u_N, self.tau_u_min, self.tau_u_max))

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
        dtau_u = m11 * (-zeta_u * sgn(S1) - mu * S1 - dr * (m22 * v / m11 - vt.alpha_v) - Q1) - ctx.load_rates.d_u_N
        tau_u_raw, tau_u_cmd, tau_u_next = surge_force(self, tau_u, dtau_u, dt, ctx)

        new = tuple.__new__  # the NamedTuples without their generated __new__ (a Python call each)
        return new(StepResult, (
            new(Command, (tau_u_cmd, tau_r)),
            new(NftsmcState, (tau_u_next,)),
            new(Internals, (
                vt.ex, vt.ey, u_e, v_e, vt.alpha_u, vt.alpha_v, S1, S2,
                br_u, br_v, guard, F, tau_u_raw, tau_r_raw,
            )),
        ))  # fmt: skip
