"""The plant as a functional environment: ship, environment and actuators.

In the style of Gymnasium's functional env: parameters frozen, state passed in
and out, randomness from a generator the caller owns::

    plant = Plant.from_scenario(scenario)
    st = plant.initial(rng)
    st = plant.transition(st, command, period, rng)   # zero-order hold

The same transition serves the offline runner and the emulator process
(lockstep or real time): the emulator only adds I/O around it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from plant_emulator.actuators import ActuatorCommand, ActuatorState, make_actuators
from plant_emulator.environment import EnvironmentModel, GaussMarkovState
from plant_emulator.model import Loads, ShipParams, ShipState, rk4_step


class PlantState(NamedTuple):
    steps: int  # physics steps taken; time is steps * physics_step_s (no drift)
    ship: ShipState
    actuators: ActuatorState
    gm: GaussMarkovState


class StepInfo(NamedTuple):
    """What the plant applied at the start of a transition (for recording)."""

    tau_u_N: float  # actual surge force
    tau_r_Nm: float  # actual yaw moment
    w_u: float  # environmental loads at the start of the step (body frame)
    w_v: float
    w_r: float


@dataclass(frozen=True, slots=True)
class Plant:
    params: ShipParams
    env: EnvironmentModel
    actuators: object  # IdealActuators | PropellerRudder
    physics_step_s: float
    initial_ship: ShipState

    @classmethod
    def from_scenario(cls, scenario) -> "Plant":
        return cls(
            ShipParams.from_config(scenario.vessel),
            EnvironmentModel.from_config(scenario.environment),
            make_actuators(scenario.actuators, scenario.vessel),
            scenario.physics_step_s,
            ShipState(*scenario.initial_state.as_tuple()),
        )

    def initial(self, rng: np.random.Generator) -> PlantState:
        return PlantState(0, self.initial_ship, self.actuators.initial(), self.env.gm_initial(rng))

    def transition(
        self, st: PlantState, cmd: ActuatorCommand, duration_s: float, rng: np.random.Generator
    ) -> tuple[PlantState, StepInfo]:
        """Hold ``cmd`` for ``duration_s`` (a whole number of physics steps)."""
        h = self.physics_step_s
        n = max(1, round(duration_s / h))
        env, act, p = self.env, self.actuators, self.params
        t0 = st.steps * h
        ship, ast, gm = st.ship, st.actuators, st.gm
        w0 = env.paper_forces(t0)
        info = None
        for j in range(n):
            tj = (st.steps + j) * h
            ast = act.step(ast, cmd, h)
            if info is None:
                info = StepInfo(
                    ast.thrust_N, act.yaw_moment(ast, ship.u), w0[0] + gm.wu, w0[1] + gm.wv, w0[2] + gm.wr
                )
            tu, tr, rg = act.loads(ast)
            gmu, gmv, gmr = gm

            def loads_at(dt, tj=tj, tu=tu, tr=tr, rg=rg, gmu=gmu, gmv=gmv, gmr=gmr):
                wu, wv, wr = env.paper_forces(tj + dt)
                cx, cy = env.current(tj + dt)
                return Loads(tu, tr, rg, wu + gmu, wv + gmv, wr + gmr, cx, cy)

            ship = rk4_step(p, ship, h, loads_at)
            gm = env.gm_step(gm, h, rng)
        return PlantState(st.steps + n, ship, ast, gm), info
