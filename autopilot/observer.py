"""A discrete nonlinear disturbance observer for the three lumped body loads.

The ship model of eq. 2 with everything the controller does not know lumped
into one body-frame load per degree of freedom::

    m11 u' = f_u + tau_u + d_u,   f_u = m22 v r - d11 u
    m22 v' = f_v         + d_v,   f_v = -m11 u r - d22 v
    m33 r' = f_r + tau_r + d_r,   f_r = (m11 - m22) u v - d33 r

``d_u, d_v, d_r`` (N, N, N m) hold the environmental forces, the current
(which acts through the damping: ``d_u = d11 u_c``, ``d_v = d22 v_c`` for a
current ``(u_c, v_c)`` in the body frame), any model error, and the actuator
error that the caller's actuator estimate leaves.

The observer is the first-order nonlinear disturbance observer of Chen
(2000, "A nonlinear disturbance observer for robotic manipulators", IEEE TIE
47(4)), per channel, with gain L::

    d_hat = z + L m u,    z' = -L z - L (f + tau + L m u)
    =>  d_hat' = L (d - d_hat)

so the estimation error e = d - d_hat obeys e' = -L e + d': it converges
exponentially for a constant load and lags a load that moves by at most
|d'|max / L. Discretised at the control period Ts (forward Euler on z, which
is what makes it implementable with sampled velocities), the update reads::

    d_hat[k+1] = d_hat[k] + l (m (u[k+1] - u[k]) / Ts - f[k] - tau[k] - d_hat[k]),   l = L Ts

a low-pass filter (pole 1 - l) on the load implied by the measured velocity
change. It is stable for 0 < l < 2 and free of ringing for l < 1; we accept
l < 1 (config validation). Noise: a velocity noise sigma gives about
L m sigma of load noise (rtk-ins, L = 1: 1.2e3 N surge).

Pure: state in, state out; no clocks, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from shipbase.model import ShipCoefficients


class Loads(NamedTuple):
    """Lumped body-frame loads: surge N, sway N, yaw N m."""

    d_u_N: float = 0.0
    d_v_N: float = 0.0
    d_r_Nm: float = 0.0


ZERO_LOADS = Loads()


class ObserverState(NamedTuple):
    """The estimate and what the next update needs of this step.

    ``rates``: the loads' rate of change (N/s, N/s, N m/s): in surge and yaw
    the observer's increments low-passed with ``rate_tc_s``; in sway the rate
    at which an earth-fixed current turns in the body frame of a turning
    ship, -d22 r u_c (see :meth:`DisturbanceObserver.update`).
    ``current``: the earth-frame current (north, east, m/s) that explains the
    sway load. ``prev`` is (u, v, r, f_u + tau_u, f_v, f_r + tau_r) at the
    last update, None before the first one.
    """

    loads: Loads = ZERO_LOADS
    rates: Loads = ZERO_LOADS
    prev: tuple | None = None
    current: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True, slots=True)
class DisturbanceObserver(ShipCoefficients):
    """Gains ``L_*`` (1/s) per channel and the nominal model."""

    L_u: float
    L_v: float
    L_r: float
    rate_tc_s: float = 0.2
    L_c: float = 0.2

    @classmethod
    def from_config(cls, obs, vessel) -> "DisturbanceObserver":
        return cls(
            vessel.m11_kg, vessel.m22_kg, vessel.m33_kg_m2,
            vessel.d11_kg_s, vessel.d22_kg_s, vessel.d33_kg_m2_s,
            obs.bandwidth_u_rad_s, obs.bandwidth_v_rad_s, obs.bandwidth_r_rad_s, obs.rate_time_constant_s,
            obs.current_gain_per_s,
        )  # fmt: skip

    def initial(self) -> ObserverState:
        return ObserverState()

    def model_terms(self, u: float, v: float, r: float, tau_u: float, tau_r: float) -> tuple:
        """(u, v, r, m11 u'_n, m22 v'_n, m33 r'_n) without the loads: what the
        next update compares the measured velocity change with."""
        return (
            u, v, r,
            self.m22 * v * r - self.d11 * u + tau_u,
            -self.m11 * u * r - self.d22 * v,
            (self.m11 - self.m22) * u * v - self.d33 * r + tau_r,
        )  # fmt: skip

    def update(self, st: ObserverState, psi: float, u: float, v: float, r: float, dt: float) -> ObserverState:
        """The state with the load estimate, its rate and the current after
        the heading and velocities of this step (``prev`` unchanged).

        The sway load of an earth-fixed current (V_n, V_e) is d22 v_c with
        v_c = -V_n sin psi + V_e cos psi; as the ship turns, the body-frame
        current turns with it, v_c' = -r u_c, u_c = V_n cos psi + V_e sin psi.
        A gradient observer (gain L_c) fits (V_n, V_e) to d_v / d22 over the
        headings the ship has had; only the cross component is seen on a
        straight course, which is all a straight course needs (r = 0). The
        sway load's rate -d22 r u_c is then smooth and exact for a current,
        where differencing the estimate would put the velocity noise into
        the yaw law at a gain of 2e7.
        """
        p = st.prev
        if p is None:
            return st
        lu, lv, lr = self.L_u * dt, self.L_v * dt, self.L_r * dt
        d0u, d0v, d0r = st.loads
        du = d0u + lu * (self.m11 * (u - p[0]) / dt - p[3] - d0u)
        # sway: the load predicted to turn with the current over the step (its
        # rate from the last step), then corrected: no lag for a current
        dv = d0v + dt * st.rates.d_v_N + lv * (self.m22 * (v - p[1]) / dt - p[4] - d0v)
        dr = d0r + lr * (self.m33 * (r - p[2]) / dt - p[5] - d0r)
        if not (math.isfinite(du) and math.isfinite(dv) and math.isfinite(dr) and math.isfinite(psi)):
            return st  # a non-finite input must not poison the estimate
        c, s = math.cos(psi), math.sin(psi)
        vn, ve = st.current
        innov = dv / self.d22 - (-vn * s + ve * c)
        g = self.L_c * dt
        vn, ve = vn - g * s * innov, ve + g * c * innov
        u_c = vn * c + ve * s
        a = min(1.0, dt / self.rate_tc_s)
        ru, _, rr = st.rates
        new = tuple.__new__  # the NamedTuples without their generated __new__ (a Python call each)
        rates = new(Loads, (ru + a * ((du - d0u) / dt - ru), -self.d22 * r * u_c, rr + a * ((dr - d0r) / dt - rr)))
        return new(ObserverState, (new(Loads, (du, dv, dr)), rates, p, (vn, ve)))

    def store(self, st: ObserverState, u: float, v: float, r: float, tau_u: float, tau_r: float) -> ObserverState:
        """The state after this step, with the force and moment applied over it."""
        return st._replace(prev=self.model_terms(u, v, r, tau_u, tau_r))
