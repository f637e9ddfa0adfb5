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

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from plant_emulator.actuators import ActuatorCommand, ActuatorState, make_actuators
from plant_emulator.environment import EnvironmentModel, GaussMarkovState
from plant_emulator.model import ShipParams, ShipState, rk4_step_loads


_new = tuple.__new__  # the step's NamedTuples built without their generated __new__ (a Python call each)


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
    # the environment's time-only loads of one transition, made ahead (see prepare)
    _ahead: list = field(default_factory=lambda: [None], compare=False, repr=False)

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

    def _environment(self, steps: int, n: int) -> list:
        """The sinusoidal disturbance and the current at the RK4 stage times of
        ``n`` physics steps from step ``steps``: per step, per stage (0, h/2, h),
        ``(wu, wv, wr, cx, cy)``. They depend on time only."""
        h = self.physics_step_s
        env = self.env
        out = []
        for j in range(n):
            tj = (steps + j) * h
            stages = []
            for dt in (0.0, 0.5 * h, h):
                wu, wv, wr = env.paper_forces(tj + dt)
                cx, cy = env.current(tj + dt)
                stages.append((wu, wv, wr, cx, cy))
            out.append(stages)
        return out

    def prepare(self, st: PlantState, duration_s: float) -> None:
        """Compute what :meth:`transition` from ``st`` over ``duration_s`` needs
        that does not depend on the command (the environment at its stage times),
        so that the transition does less once the command is there (lockstep:
        called while the autopilot computes). The results are the same bits."""
        n = max(1, round(duration_s / self.physics_step_s))
        self._ahead[0] = (st.steps, n, self._environment(st.steps, n))

    def transition(
        self, st: PlantState, cmd: ActuatorCommand, duration_s: float, rng: np.random.Generator
    ) -> tuple[PlantState, StepInfo]:
        """Hold ``cmd`` for ``duration_s`` (a whole number of physics steps)."""
        h = self.physics_step_s
        n = max(1, round(duration_s / h))
        env, act, p = self.env, self.actuators, self.params
        ship, ast, gm = st.ship, st.actuators, st.gm
        ahead = self._ahead[0]
        if ahead is not None and ahead[0] == st.steps and ahead[1] == n:
            table = ahead[2]
        else:
            table = self._environment(st.steps, n)
        gm_on = env.has_gauss_markov  # without it gm_step returns its state and draws nothing
        info = None
        for j in range(n):
            ast = act.step(ast, cmd, h)
            (a0, a1, a2, a3, a4), (m0, m1, m2, m3, m4), (b0, b1, b2, b3, b4) = table[j]
            if info is None:  # the loads at the start of the transition
                info = _new(StepInfo, (ast.thrust_N, act.yaw_moment(ast, ship.u), a0 + gm.wu, a1 + gm.wv, a2 + gm.wr))
            tu, tr, rg = act.loads(ast)
            gmu, gmv, gmr = gm
            # the loads (Loads' fields) at 0, h/2 and h: rk4_step over derivatives, written out
            ship = rk4_step_loads(p, ship, h, (tu, tr, rg, a0 + gmu, a1 + gmv, a2 + gmr, a3, a4),
                                  (tu, tr, rg, m0 + gmu, m1 + gmv, m2 + gmr, m3, m4),
                                  (tu, tr, rg, b0 + gmu, b1 + gmv, b2 + gmr, b3, b4))
            if gm_on:
                gm = env.gm_step(gm, h, rng)
        return _new(PlantState, (st.steps + n, ship, ast, gm)), info
