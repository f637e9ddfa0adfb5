"""Control allocation: generalised force (tau_u, tau_r) to propeller thrust and
rudder angle, for the ``propeller_rudder`` actuator model, and the autopilot's
estimate of what its actuators are doing.

The rudder's yaw moment is ``N_delta u|u| delta``, so ``delta = tau_r /
(N_delta u|u|)`` is singular at ``u = 0``. Below ``min_speed`` the speed used
is held at ``min_speed`` (sign kept, +1 at rest): the rudder demand stays
bounded and, being saturated at the angle limit, asks for the most moment the
rudder can give; the shortfall is what the ship really cannot do at low speed.

Knowing its actuators (``ActuatorEstimate``): the vessel file gives the
propeller's time constant and the steering gear's angle and rate limits. The
autopilot runs the same first-order lag and rate limit on its own commands,
so that it knows

* the thrust acting now (the surge law inverts the lag instead of ignoring it),
* the rudder angle now, hence the yaw moment the rudder can give by the end of
  the step: ``N_delta u|u| [delta - rate Ts, delta + rate Ts]`` within the
  hard-over. The yaw law is clipped to that interval, so it never asks for a
  moment the gear cannot reach in time (the anti-windup of a rate limit), and
  the disturbance observer compares the ship's response with the moment
  really applied, not with the demand.

With ideal actuators the estimate is the clipped command itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple


class RudderThrust(NamedTuple):
    thrust_N: float
    rudder_rad: float


@dataclass(frozen=True, slots=True)
class Allocation:
    thrust_min_N: float
    thrust_max_N: float
    rudder_max_rad: float
    n_delta: float
    min_speed_m_s: float

    @classmethod
    def from_vessel(cls, vessel) -> "Allocation":
        pr = vessel.propeller_rudder
        return cls(
            vessel.limits.tau_u_min_N,
            vessel.limits.tau_u_max_N,
            pr.rudder_max_rad,
            pr.n_delta_Ns2_rad,
            pr.allocation_min_speed_m_s,
        )

    def allocate(
        self, tau_u_N: float, tau_r_Nm: float, u_m_s: float, lo_rad: float | None = None, hi_rad: float | None = None
    ) -> RudderThrust:
        """Thrust (N) and rudder angle (rad) for the demanded force and moment,
        the angle within ``[lo_rad, hi_rad]`` (default: the hard-over)."""
        thrust = min(max(tau_u_N, self.thrust_min_N), self.thrust_max_N)
        ue = u_m_s if abs(u_m_s) >= self.min_speed_m_s else (
            self.min_speed_m_s if u_m_s >= 0.0 else -self.min_speed_m_s
        )
        delta = tau_r_Nm / (self.n_delta * ue * abs(ue))
        lo = -self.rudder_max_rad if lo_rad is None else lo_rad
        hi = self.rudder_max_rad if hi_rad is None else hi_rad
        return RudderThrust(thrust, min(max(delta, lo), hi))


class ActuatorBelief(NamedTuple):
    """What the autopilot believes its actuators do now: thrust (N) and
    rudder angle (rad, propeller and rudder) or yaw moment (N m, ideal)."""

    thrust_N: float = 0.0
    steer: float = 0.0


@dataclass(frozen=True, slots=True)
class ActuatorEstimate:
    """The vessel's actuator dynamics as the autopilot knows them (see the
    module docstring). ``kind`` is "ideal" or "propeller_rudder"."""

    kind: str
    thrust_min_N: float
    thrust_max_N: float
    tau_r_max_Nm: float
    thrust_tc_s: float
    rudder_max_rad: float
    rudder_rate_rad_s: float
    n_delta: float

    @classmethod
    def from_vessel(cls, kind: str, vessel) -> "ActuatorEstimate":
        lim, pr = vessel.limits, vessel.propeller_rudder
        return cls(
            kind, lim.tau_u_min_N, lim.tau_u_max_N, lim.tau_r_max_Nm,
            pr.thrust_time_constant_s if kind == "propeller_rudder" else 0.0,
            pr.rudder_max_rad, pr.rudder_rate_max_rad_s, pr.n_delta_Ns2_rad,
        )  # fmt: skip

    @property
    def lagged(self) -> bool:
        return self.kind == "propeller_rudder"

    def initial(self) -> ActuatorBelief:
        return ActuatorBelief()

    def rudder_range(self, b: ActuatorBelief, dt: float) -> tuple[float, float]:
        """The rudder angles reachable by the end of a step of ``dt`` (rad)."""
        m = self.rudder_rate_rad_s * dt
        return max(-self.rudder_max_rad, b.steer - m), min(self.rudder_max_rad, b.steer + m)

    def yaw_range(self, b: ActuatorBelief, u_m_s: float, dt: float) -> tuple[float, float]:
        """The yaw moment the steering can give by the end of the step (N m)."""
        if not self.lagged:
            return -self.tau_r_max_Nm, self.tau_r_max_Nm
        lo, hi = self.rudder_range(b, dt)
        g = self.n_delta * u_m_s * abs(u_m_s)
        return (g * lo, g * hi) if g >= 0.0 else (g * hi, g * lo)

    def yaw_rate_hold(self, u_m_s: float, d33: float) -> float:
        """The steady yaw rate the steering can hold at speed ``u`` (rad/s)."""
        if not self.lagged:
            return self.tau_r_max_Nm / d33
        return self.n_delta * u_m_s * u_m_s * self.rudder_max_rad / d33

    def moment_max(self, u_m_s: float) -> float:
        """The most yaw moment the steering gives at speed ``u`` (N m)."""
        if not self.lagged:
            return self.tau_r_max_Nm
        return self.n_delta * u_m_s * u_m_s * self.rudder_max_rad

    @property
    def swing_s(self) -> float:
        """Time from amidships to hard-over (s); 0 for ideal actuators."""
        return self.rudder_max_rad / self.rudder_rate_rad_s if self.lagged else 0.0

    def advance(self, b: ActuatorBelief, thrust_cmd_N: float, steer_cmd: float, dt: float) -> ActuatorBelief:
        """The belief at the end of a step with these demands held."""
        t = min(max(thrust_cmd_N, self.thrust_min_N), self.thrust_max_N)
        if not self.lagged:
            return ActuatorBelief(t, min(max(steer_cmd, -self.tau_r_max_Nm), self.tau_r_max_Nm))
        e = math.exp(-dt / self.thrust_tc_s)
        lo, hi = self.rudder_range(b, dt)
        return ActuatorBelief(t + (b.thrust_N - t) * e, min(max(steer_cmd, lo), hi))

    def applied(self, b0: ActuatorBelief, b1: ActuatorBelief, u_m_s: float) -> tuple[float, float]:
        """Mean surge force (N) and yaw moment (N m) over a step from b0 to b1."""
        if not self.lagged:
            return b1.thrust_N, b1.steer
        return 0.5 * (b0.thrust_N + b1.thrust_N), self.n_delta * u_m_s * abs(u_m_s) * 0.5 * (b0.steer + b1.steer)
