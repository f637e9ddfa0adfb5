"""The one controller interface every trajectory-tracking law implements.

A controller is a frozen object holding its gains. Its state is a value passed
in and out, so the same controller object serves the offline runner, the
lockstep bridge and real time, and a failsafe recovery just starts again from
``initial_state()``::

    out = ctrl.step(state, ref, meas, dt)
    send(out.command); state = out.state; record(out.internals)

No hidden globals, no I/O, no clocks.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

from autopilot.observer import ZERO_LOADS, Loads
from shipbase.state import ShipState


# the ship state as the autopilot measures it: the same type as the plant's
Measured = ShipState


class Command(NamedTuple):
    """Generalised command: surge force (N) and yaw moment (N m), saturated."""

    tau_u_N: float
    tau_r_Nm: float


class Internals(NamedTuple):
    """What is worth recording of one step (both controllers fill every field).

    ``s1, s2``: the surfaces (NFTSMC eqs. 15-16, or the SMC's linear ones);
    ``branch_u, branch_v``: 0 for the power branch |e|^gamma, 1 for the
    k1 e + k2 e|e| branch (always 0 for SMC); ``guard``: the yaw law's
    coefficient F = m22 alpha_u - m11 u was below its floor;
    ``tau_u_raw_N, tau_r_raw_Nm``: the laws' outputs before saturation.
    """

    x_e: float
    y_e: float
    u_e: float
    v_e: float
    alpha_u: float
    alpha_v: float
    s1: float
    s2: float
    branch_u: int
    branch_v: int
    guard: bool
    F: float
    tau_u_raw_N: float
    tau_r_raw_Nm: float


class StepContext(NamedTuple):
    """What the autopilot knows this step beyond the measured state.

    ``loads``, ``load_rates``: the lumped disturbance estimate and its rate of
    change (autopilot/observer.py), zero for the paper's structure. ``tau_u_applied_N``: the surge force acting now
    (the actuator estimate of a lagging propeller); None means the controller's
    own last command (ideal actuators). ``thrust_tc_s``: the propeller's time
    constant (0 for ideal). ``tau_r_min_Nm, tau_r_max_Nm``: the yaw moment the
    steering can give by the end of this step (rudder angle, rate and speed);
    None means the vessel's static limit. ``yaw_rate_cap_rad_s``: the yaw
    rate the steering can hold at this speed, with a margin (None: no cap).
    """

    loads: Loads = ZERO_LOADS
    load_rates: Loads = ZERO_LOADS
    tau_u_applied_N: float | None = None
    thrust_tc_s: float = 0.0
    tau_r_min_Nm: float | None = None
    tau_r_max_Nm: float | None = None
    yaw_rate_cap_rad_s: float | None = None


NO_CONTEXT = StepContext()


class StepResult(NamedTuple):
    command: Command
    state: Any
    internals: Internals


class Controller(Protocol):
    name: str

    def initial_state(self, tau_u_N: float = 0.0) -> Any: ...

    def step(self, state: Any, ref, meas: Measured, dt: float, ctx: StepContext = NO_CONTEXT) -> StepResult: ...

