"""Control allocation: generalised force (tau_u, tau_r) to propeller thrust and
rudder angle, for the ``propeller_rudder`` actuator model.

The rudder's yaw moment is ``N_delta u|u| delta``, so ``delta = tau_r /
(N_delta u|u|)`` is singular at ``u = 0``. Below ``min_speed`` the speed used
is held at ``min_speed`` (sign kept, +1 at rest): the rudder demand stays
bounded and, being saturated at the angle limit, asks for the most moment the
rudder can give; the shortfall is what the ship really cannot do at low speed.
"""

from __future__ import annotations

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

    def allocate(self, tau_u_N: float, tau_r_Nm: float, u_m_s: float) -> RudderThrust:
        """Thrust (N) and rudder angle (rad) for the demanded force and moment."""
        thrust = min(max(tau_u_N, self.thrust_min_N), self.thrust_max_N)
        ue = u_m_s if abs(u_m_s) >= self.min_speed_m_s else (
            self.min_speed_m_s if u_m_s >= 0.0 else -self.min_speed_m_s
        )
        delta = tau_r_Nm / (self.n_delta * ue * abs(ue))
        delta = min(max(delta, -self.rudder_max_rad), self.rudder_max_rad)
        return RudderThrust(thrust, delta)
