"""Conventional sliding mode control, the paper's baseline (section 4).

Same virtual control as NFTSMC, linear surfaces, sign reaching law
``s' = -k sgn(s) - mu s`` (the paper's "sign-type exponential reaching law";
``mu`` is the same exponential term NFTSMC uses, so the two differ only in the
surfaces and in where the sign acts):

* Surge (relative degree one in tau_u): ``s1 = u_e + lam * integral(u_e)``,
  tau_u algebraic, so the sign term acts on tau_u directly.
* Sway/yaw: from tau_r to v the relative degree is two, so the linear surface
  is ``s2 = v_e' + lam v_e``; its derivative contains ``r'`` with the same
  coefficient F / (m22 m33) as NFTSMC's, with the same floor on |F|.

Switching gains follow the same procedure as NFTSMC's:
``k = eta + (coefficient of the disturbance in s') * (its known bound)``.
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
    switching_bounds,
    virtual_C,
    yaw_boundary,
    yaw_law,
    yaw_mu,
)
from autopilot.virtual import virtual_terms
from shipbase.model import ShipCoefficients
from shipbase.numeric import clip, sgn


class SmcState(NamedTuple):
    """Integral of the surge velocity error (m)."""

    int_u_e: float = 0.0


@dataclass(frozen=True, slots=True)
class Smc(ShipCoefficients):
    lam: float
    eta_u: float
    eta_r: float
    mu: float
    surge_integral: bool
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
    lam_v: float
    phi_v: float
    mu_v: float

    name = "smc"

    @classmethod
    def from_config(cls, cc, vessel, actuators: str = "ideal") -> "Smc":
        g = cc.smc
        lim = vessel.limits
        return cls(
            vessel.m11_kg, vessel.m22_kg, vessel.m33_kg_m2,
            vessel.d11_kg_s, vessel.d22_kg_s, vessel.d33_kg_m2_s,
            g.lam, g.eta_u, g.eta_r, g.mu, g.surge_integral,
            cc.virtual.k_m_s, virtual_C(cc, actuators, vessel), *far_gains(cc, actuators, vessel),
            *switching_bounds(cc),
            vessel.m11_kg * cc.yaw_guard_speed_m_s,
            lim.tau_u_min_N, lim.tau_u_max_N, lim.tau_r_max_Nm,
            g.lam_v, yaw_boundary(cc), yaw_mu(cc, g, actuators, vessel),
        )  # fmt: skip

    def initial_state(self, tau_u_N: float = 0.0) -> SmcState:
        return SmcState()

    def step(self, state: SmcState, ref, meas: Measured, dt: float, ctx: StepContext = NO_CONTEXT) -> StepResult:
        m11, m22 = self.m11, self.m22
        d11, d22 = self.d11, self.d22
        lam, mu = self.lam, self.mu
        _, _, psi, u, v, r = meas
        d_u, d_v, d_r = ctx.loads
        c, s = math.cos(psi), math.sin(psi)

        # surge first (needs velocities only): s1' = du - dalpha_u + lam u_e
        vt0 = virtual_terms(ref, meas.x, meas.y, c, s, u, v, r, 0.0, 0.0, self.k, self.C, self.k_far, self.C_far)
        u_e = u - vt0.alpha_u
        integ = state.int_u_e if self.surge_integral else 0.0
        s1 = u_e + lam * integ
        k_u = self.eta_u + self.tau_wu_bound / m11
        tau_u_raw = (
            m11 * (vt0.dalpha_u - lam * u_e - k_u * sgn(s1) - mu * s1) - m22 * v * r + d11 * u - d_u
        )
        tau_u = clip(tau_u_raw, self.tau_u_min, self.tau_u_max)
        # conditional integration: freeze the integral while saturated
        new_int = integ + dt * u_e if (tau_u == tau_u_raw and self.surge_integral) else integ

        # yaw: the second derivatives need the accelerations, with the force acting
        tau_a = tau_u if ctx.tau_u_applied_N is None else ctx.tau_u_applied_N
        du = (m22 * v * r - d11 * u + tau_a + d_u) / m11
        dv = (-m11 * u * r - d22 * v + d_v) / m22
        vt = virtual_terms(ref, meas.x, meas.y, c, s, u, v, r, du, dv, self.k, self.C, self.k_far, self.C_far)
        v_e = v - vt.alpha_v
        dv_e = dv - vt.dalpha_v
        lam_v = self.lam_v
        s2 = dv_e + lam_v * v_e
        tau_r_raw, tau_r, F, guard, _ = yaw_law(
            self, vt, u, v, r, du, dv, s2, lam_v, dv_e, self.eta_r, self.mu_v, d_r, ctx.tau_r_min_Nm, ctx.tau_r_max_Nm,
            ctx.load_rates.d_v_N, ctx.yaw_rate_cap_rad_s,
        )

        return StepResult(
            Command(tau_u, tau_r),
            SmcState(new_int),
            Internals(
                vt.ex, vt.ey, u_e, v_e, vt.alpha_u, vt.alpha_v, s1, s2,
                0, 0, guard, F, tau_u_raw, tau_r_raw,
            ),
        )  # fmt: skip
