"""Actuator models between a command and the force/moment on the hull.

Two models, chosen by the scenario's ``actuators``:

* ``ideal``: the commanded surge force and yaw moment are applied directly,
  saturated to the vessel's limits (this reproduces the paper).
* ``propeller_rudder``: a propeller whose thrust follows its demand with a
  first-order lag, and a rudder with rate and angle limits whose yaw moment is
  ``N_delta u|u| delta`` (zero at rest). Positive rudder turns the bow to
  starboard (positive yaw moment). Rudder drag and sway force are neglected.

Both keep their state explicit: ``step(state, command, dt) -> state``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from shipbase.numeric import clip


class ActuatorCommand(NamedTuple):
    """What the autopilot sends: surge thrust (N) and either a yaw moment (N m,
    ideal actuators) or a rudder angle (rad, propeller and rudder)."""

    thrust_N: float
    steer: float


_new = tuple.__new__  # the plant's NamedTuples of every step built without their generated __new__


class ActuatorState(NamedTuple):
    """Actual (not demanded) actuator outputs."""

    thrust_N: float = 0.0
    steer: float = 0.0  # yaw moment (ideal) or rudder angle (propeller_rudder)


@dataclass(frozen=True, slots=True)
class IdealActuators:
    """Force and moment applied directly, saturated."""

    tau_u_min_N: float
    tau_u_max_N: float
    tau_r_max_Nm: float

    kind = "ideal"

    def initial(self) -> ActuatorState:
        return ActuatorState()

    def step(self, st: ActuatorState, cmd: ActuatorCommand, dt: float) -> ActuatorState:
        return _new(ActuatorState, (
            clip(cmd.thrust_N, self.tau_u_min_N, self.tau_u_max_N),
            clip(cmd.steer, -self.tau_r_max_Nm, self.tau_r_max_Nm),
        ))

    def loads(self, st: ActuatorState) -> tuple[float, float, float]:
        """(tau_u, tau_r, rudder_gain) for :class:`plant_emulator.model.Loads`."""
        return st.thrust_N, st.steer, 0.0

    def yaw_moment(self, st: ActuatorState, u: float) -> float:
        return st.steer

    def saturated(self, cmd: ActuatorCommand) -> bool:
        return not (
            self.tau_u_min_N < cmd.thrust_N < self.tau_u_max_N and abs(cmd.steer) < self.tau_r_max_Nm
        )


@dataclass(frozen=True, slots=True)
class PropellerRudder:
    """Thrust with a first-order lag and limits; rudder with rate/angle limits."""

    thrust_min_N: float
    thrust_max_N: float
    thrust_time_constant_s: float
    rudder_max_rad: float
    rudder_rate_max_rad_s: float
    n_delta: float

    kind = "propeller_rudder"

    def initial(self) -> ActuatorState:
        return ActuatorState()

    def step(self, st: ActuatorState, cmd: ActuatorCommand, dt: float) -> ActuatorState:
        """Advance the actuators by ``dt`` (s): exact first-order lag on the
        saturated thrust demand, rate-limited rudder towards its saturated demand."""
        t_dem = clip(cmd.thrust_N, self.thrust_min_N, self.thrust_max_N)
        a = 1.0 - math.exp(-dt / self.thrust_time_constant_s)
        thrust = st.thrust_N + a * (t_dem - st.thrust_N)
        d_dem = clip(cmd.steer, -self.rudder_max_rad, self.rudder_max_rad)
        max_move = self.rudder_rate_max_rad_s * dt
        delta = st.steer + clip(d_dem - st.steer, -max_move, max_move)
        return _new(ActuatorState, (thrust, delta))

    def loads(self, st: ActuatorState) -> tuple[float, float, float]:
        return st.thrust_N, 0.0, self.n_delta * st.steer

    def yaw_moment(self, st: ActuatorState, u: float) -> float:
        return self.n_delta * u * abs(u) * st.steer

    def saturated(self, cmd: ActuatorCommand) -> bool:
        return not (
            self.thrust_min_N < cmd.thrust_N < self.thrust_max_N and abs(cmd.steer) < self.rudder_max_rad
        )


def make_actuators(kind: str, vessel):
    """The actuator model named ``kind`` with the vessel's limits."""
    lim = vessel.limits
    if kind == "ideal":
        return IdealActuators(lim.tau_u_min_N, lim.tau_u_max_N, lim.tau_r_max_Nm)
    if kind == "propeller_rudder":
        pr = vessel.propeller_rudder
        return PropellerRudder(
            lim.tau_u_min_N,
            lim.tau_u_max_N,
            pr.thrust_time_constant_s,
            pr.rudder_max_rad,
            pr.rudder_rate_max_rad_s,
            pr.n_delta_Ns2_rad,
        )
    raise ValueError(f"actuators: {kind!r} is not one of ideal, propeller_rudder")
