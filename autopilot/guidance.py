"""Turn first: what the autopilot does when the ship points away from where
it should go.

The virtual control of eq. 5 asks for the earth-frame velocity
``g = p_d' - k e / W``; its body-frame components are
``alpha = R(psi)^T g = |g| (cos theta, sin theta)`` with ``theta`` the angle
from the bow to ``g``. The sway surface steers through the coefficient
``F = m22 alpha_u - m11 u`` (docs/controller.md section 5): turning changes
``v_e`` at the rate ``F r / m22``. With the bow more than about 48 degrees off
``g`` at speed (``cos theta < m11 u / (m22 |g|)``), F changes sign and the yaw
law loses its grip; from a reversed start (theta = pi) ``alpha_u < 0`` and the
surge law backs the ship away astern for ever.

So the supervisor switches to a **turn** mode when the bow is more than
``enter_rad`` off ``g``, or when F has changed sign while the ship makes way
ahead; it returns to **track** once the bow is within ``exit_rad`` of ``g``
and F is back above its floor (hysteresis). In turn mode:

* yaw: a desired yaw rate ``r_d`` toward ``g`` (``psi_e = ssa(psi - chi_g)``)
  of at most ``yaw_rate_rad_s`` and 80% of what the steering holds, reduced
  near the end so the ship can stop turning in the angle left
  (:meth:`TurnFirst.turn_rate`), held by
  ``tau_r = d33 r_d - (m11 - m22) u v - d_r - m33 k_r (r - r_d)``, clipped to
  what the steering can give this step;
* surge: a speed ``u_t = clip(|g|, speed_min, speed_max)`` ahead (a rudder
  needs way on to turn: its moment grows with u^2), held by
  ``tau_u = d11 u_t - m22 v r - d_u - m11 k_u (u - u_t)``.

Both loops are first order in their error with the model and the load
estimate cancelled; the rates and gains are modest so the commands stay
inside the actuators most of the time.

Pure: state in, state out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from autopilot.laws import far_gains, virtual_C
from shipbase.angles import ssa
from shipbase.model import ShipCoefficients

TRACK = 0
TURN = 1


class TurnOutput(NamedTuple):
    tau_u_N: float
    tau_r_Nm: float
    heading_error_rad: float
    yaw_rate_demand_rad_s: float


def course_of(ref, x: float, y: float, k: float, C: float, k_far: float, C_far: float) -> tuple[float, float]:
    """(direction, magnitude) of the virtual control's earth-frame velocity g."""
    ex, ey = x - ref.x, y - ref.y
    ee = ex * ex + ey * ey
    w = k / math.sqrt(ee + C) + k_far / math.sqrt(ee + C_far)
    gx = ref.dx - w * ex
    gy = ref.dy - w * ey
    return math.atan2(gy, gx), math.hypot(gx, gy)


@dataclass(frozen=True, slots=True)
class TurnFirst(ShipCoefficients):
    """The supervisor and the turn mode's two loops (see the module docstring)."""

    k: float
    C: float
    k_far: float
    C_far: float
    F_min: float
    enter_rad: float
    exit_rad: float
    yaw_rate_rad_s: float
    speed_min_m_s: float
    speed_max_m_s: float
    gain_r_per_s: float
    gain_u_per_s: float

    @classmethod
    def from_config(cls, cc, vessel, actuators: str = "ideal") -> "TurnFirst":
        t = cc.turn_first
        return cls(
            vessel.m11_kg, vessel.m22_kg, vessel.m33_kg_m2,
            vessel.d11_kg_s, vessel.d22_kg_s, vessel.d33_kg_m2_s,
            cc.virtual.k_m_s, virtual_C(cc, actuators, vessel), *far_gains(cc, actuators, vessel),
            vessel.m11_kg * cc.yaw_guard_speed_m_s,
            t.enter_rad, t.exit_rad, t.yaw_rate_rad_s, t.speed_min_m_s, t.speed_max_m_s,
            t.gain_r_per_s, t.gain_u_per_s,
        )  # fmt: skip

    def mode(self, prev_mode: int, ref, meas) -> tuple[int, float]:
        """(mode, heading error to g in rad) for this step."""
        chi, G = course_of(ref, meas.x, meas.y, self.k, self.C, self.k_far, self.C_far)
        psi_e = ssa(meas.psi - chi)
        alpha_u = G * math.cos(psi_e)
        F = self.m22 * alpha_u - self.m11 * meas.u
        if prev_mode == TRACK:
            if abs(psi_e) > self.enter_rad or (F < 0.0 and meas.u > 0.0):
                return TURN, psi_e
            return TRACK, psi_e
        if abs(psi_e) < self.exit_rad and F > self.F_min:
            return TRACK, psi_e
        return TURN, psi_e

    def step(self, ref, meas, loads, tau_r_lo: float, tau_r_hi: float, r_hold_max: float,
             moment_max_Nm: float = math.inf, swing_s: float = 0.0) -> TurnOutput:
        """The turn mode's commands. ``r_hold_max``: the steady yaw rate the
        steering can hold at this speed (rad/s); ``moment_max_Nm``: the most
        yaw moment it gives now; ``swing_s``: the time the gear takes from
        amidships to hard-over (0 for ideal actuators)."""
        _, _, psi, u, v, r = meas
        d_u, _, d_r = loads
        chi, G = course_of(ref, meas.x, meas.y, self.k, self.C, self.k_far, self.C_far)
        psi_e = ssa(psi - chi)
        r_d = -math.copysign(self.turn_rate(abs(psi_e), r_hold_max, moment_max_Nm, swing_s), psi_e)
        tau_r = self.d33 * r_d - (self.m11 - self.m22) * u * v - d_r - self.m33 * self.gain_r_per_s * (r - r_d)
        tau_r = min(max(tau_r, tau_r_lo), tau_r_hi)
        u_t = min(max(G, self.speed_min_m_s), self.speed_max_m_s)
        tau_u = self.d11 * u_t - self.m22 * v * r - d_u - self.m11 * self.gain_u_per_s * (u - u_t)
        return TurnOutput(tau_u, tau_r, psi_e, r_d)

    def turn_rate(self, err_rad: float, r_hold_max: float, moment_max_Nm: float, swing_s: float) -> float:
        """The yaw rate to turn with when ``err_rad`` is left to turn: at most
        the configured rate and 80% of what the steering holds, and no more
        than it can stop within the angle left. A ship of this inertia
        (m33 = 6.4e7 kg m^2) turning at 0.3 rad/s needs more than a radian to
        stop: the braking angle is r^2 / (2 a) + r T / 2, with a half the
        yaw acceleration the steering gives and T the gear's swing time, so
        the rate allowed is r = a (sqrt(T^2/4 + 2 err / a) - T / 2)."""
        r_max = min(self.yaw_rate_rad_s, 0.8 * r_hold_max)
        a = 0.5 * moment_max_Nm / self.m33
        if not math.isfinite(a) or a <= 0.0:
            return r_max
        T = swing_s
        return min(r_max, a * (math.sqrt(0.25 * T * T + 2.0 * err_rad / a) - 0.5 * T))
