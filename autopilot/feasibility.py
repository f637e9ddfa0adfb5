"""Can the ship follow this reference at all? Checked before a run.

A reference is a path and a timing. Along it the ship must reach the speed
``U = |p_d'|``, turn at ``r = U kappa`` (kappa the path's curvature) and change
that turn rate at ``r'``. In steady turning the sway settles at
``v = -m11 U r / d22`` (eq. 2 with v' = 0), so the yaw moment and surge force
the reference asks for are about::

    tau_r = m33 r' + d33 r - (m11 - m22) U v
    tau_u = m11 U' + d11 U - m22 v r

The vessel can give ``tau_u`` up to its thrust limit and ``tau_r`` up to
``tau_r_max`` (ideal actuators) or ``N_delta U^2 delta_max`` (a rudder, whose
moment falls with the square of the speed). A reference that asks for more
than ``margin`` (80% by default: the controller needs some authority to
correct errors and reject disturbances) of what is available somewhere along
its length is reported with the first place and the reason. Pure: the
trajectory, the vessel's numbers and the actuator kind in, findings out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from shipbase.config import rudder_turning_problem  # noqa: F401  (a vessel rule, checked at load)


@dataclass(frozen=True)
class Finding:
    """The first place where the reference asks for more than the ship has."""

    t_s: float
    x_m: float
    y_m: float
    what: str  # "yaw" or "surge"
    required: float
    available: float
    speed_m_s: float
    radius_m: float
    margin: float = 0.8  # the share of ``available`` the reference may ask for

    def _over(self, unit: str, source: str) -> str:
        return (f"more than the {self.margin:.0%} of the {self.available:.3g} {unit} {source} that leaves "
                "the controller room to correct errors and reject disturbances")

    def message(self, actuators: str) -> str:
        if self.what == "yaw":
            r = f"radius {self.radius_m:.0f} m" if math.isfinite(self.radius_m) else "a straight path"
            return (
                f"reference not followable with {actuators} actuators: at t = {self.t_s:.1f} s "
                f"(x = {self.x_m:.0f} m, y = {self.y_m:.0f} m) it turns with {r} at {self.speed_m_s:.1f} m/s, "
                f"needing a yaw moment of {self.required:.3g} N m, "
                + self._over("N m", "the steering gives at that speed")
            )
        return (
            f"reference not followable with {actuators} actuators: at t = {self.t_s:.1f} s "
            f"(x = {self.x_m:.0f} m, y = {self.y_m:.0f} m) it asks for {self.speed_m_s:.1f} m/s and a surge "
            f"force of {self.required:.3g} N, " + self._over("N", "the propeller gives")
        )


def check_reference(traj, duration_s: float, vessel, actuators: str, margin: float = 0.8,
                    step_s: float = 0.25) -> Finding | None:
    """The first infeasible point of ``traj`` over ``[0, duration_s]``, or None."""
    m11, m22, m33 = vessel.m11_kg, vessel.m22_kg, vessel.m33_kg_m2
    d11, d22, d33 = vessel.d11_kg_s, vessel.d22_kg_s, vessel.d33_kg_m2_s
    lim = vessel.limits
    pr = vessel.propeller_rudder
    n = max(2, int(duration_s / step_s) + 1)
    prev_r = None
    prev_U = None
    for i in range(n):
        t = min(duration_s, i * step_s)
        s = traj.sample(t)
        U = math.hypot(s.dx, s.dy)
        cross = s.dx * s.ddy - s.dy * s.ddx
        r = cross / (U * U) if U > 1e-6 else 0.0  # the course's rate, rad/s
        dr = 0.0 if prev_r is None else (r - prev_r) / step_s
        dU = 0.0 if prev_U is None else (U - prev_U) / step_s
        prev_r, prev_U = r, U
        v = -m11 * U * r / d22
        tau_r = m33 * dr + d33 * r - (m11 - m22) * U * v
        tau_u = m11 * dU + d11 * U - m22 * v * r
        radius = U / abs(r) if abs(r) > 1e-9 else math.inf
        if actuators == "propeller_rudder":
            avail_r = pr.n_delta_Ns2_rad * U * U * pr.rudder_max_rad
        else:
            avail_r = lim.tau_r_max_Nm
        if abs(tau_r) > margin * avail_r and abs(tau_r) > 0.0:
            return Finding(t, s.x, s.y, "yaw", abs(tau_r), avail_r, U, radius, margin)
        if tau_u > margin * lim.tau_u_max_N:
            return Finding(t, s.x, s.y, "surge", tau_u, lim.tau_u_max_N, U, radius, margin)
    return None
