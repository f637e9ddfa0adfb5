"""The offline runner: a scenario simulated in one process, deterministically.

The controller is sampled at its fixed rate; between samples the plant is
integrated with RK4 at the scenario's physics step, the command held (zero-order
hold), as a digital autopilot drives a real ship. The measurement is the true
state (no sensors offline). Everything is recorded per control step in a
:class:`RunHistory` of numpy arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from autopilot.allocation import Allocation
from autopilot.controller import Measured, make_controller
from plant_emulator.actuators import ActuatorCommand
from plant_emulator.plant import Plant
from shiphil.metrics import tracking_metrics

# Columns of the history, one row per control step (SI units, rad).
COLUMNS = (
    "t", "x", "y", "psi", "u", "v", "r",
    "x_d", "y_d", "dx_d", "dy_d",
    "x_e", "y_e", "u_e", "v_e", "alpha_u", "alpha_v", "s1", "s2",
    "branch_u", "branch_v", "guard", "F",
    "tau_u_cmd", "tau_r_cmd", "tau_u_raw", "tau_r_raw",
    "thrust_cmd", "steer_cmd",
    "tau_u", "tau_r", "saturated",
    "w_u", "w_v", "w_r",
)  # fmt: skip


@dataclass
class RunHistory:
    """One row per control step; ``data[name]`` is a float64 array."""

    scenario: str
    controller: str
    mode: str
    control_rate_hz: float
    data: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    @property
    def duration_s(self) -> float:
        t = self.data["t"]
        return float(t[-1] - t[0]) + 1.0 / self.control_rate_hz if len(t) else 0.0

    def position_error(self) -> np.ndarray:
        """True position error norm |p - p_d|, m."""
        return np.hypot(self.data["x"] - self.data["x_d"], self.data["y"] - self.data["y_d"])

    def metrics(self, band_m: float = 1.0) -> dict[str, Any]:
        d = self.data
        return tracking_metrics(
            d["t"], self.position_error(), d["tau_u"], d["tau_r"], d["saturated"] > 0.5, band_m
        )


def run_offline(
    scenario,
    controller: str | None = None,
    duration_s: float | None = None,
    rrd: str | None = None,
    recording_id: str | None = None,
    viewer: str | None = None,
) -> RunHistory:
    """Simulate ``scenario`` with the named controller (default: the scenario's).

    With ``rrd`` (a path) or ``viewer`` (a Rerun gRPC URL) the run is recorded
    with the same entities as the bridge's processes (shiphil.recording).
    """
    kind = controller or scenario.controller.kind
    ctrl = make_controller(kind, scenario.controller, scenario.vessel)
    plant = Plant.from_scenario(scenario)
    alloc = Allocation.from_vessel(scenario.vessel) if plant.actuators.kind == "propeller_rudder" else None
    traj = scenario.make_trajectory()
    rng = np.random.default_rng(scenario.seed)

    Ts = scenario.control_period_s
    n_steps = int(round((duration_s or scenario.duration_s) / Ts))
    pst = plant.initial(rng)
    cstate = ctrl.initial_state()
    rows = []
    append = rows.append
    recorder = None
    if rrd is not None or viewer is not None:
        from shiphil import recording as rec

        recorder = rec.Recorder(recording_id or rec.new_recording_id(), path=rrd, connect_url=viewer)
        for ent, text in rec.scenario_texts(scenario).items():
            recorder.static_text(ent, text)
        recorder.static_map(
            rec.reference_path(traj, n_steps * Ts), scenario.vessel.length_m, scenario.vessel.beam_m
        )
        recorder.attach(rows, 0, rec.columns_for(COLUMNS, rec.OFFLINE_MAP), pose=(1, 2, 3))
        recorder.event(0.0, f"offline run: {scenario.name}, {kind}")
    try:
        _loop(plant, ctrl, traj, alloc, rng, Ts, n_steps, pst, cstate, append)
    finally:
        if recorder is not None:
            recorder.close()
    arr = np.array(rows, dtype=np.float64).reshape(-1, len(COLUMNS))
    hist = RunHistory(scenario.name, kind, "offline", scenario.control_rate_hz)
    hist.data = {name: arr[:, i].copy() for i, name in enumerate(COLUMNS)}
    return hist


def _loop(plant, ctrl, traj, alloc, rng, Ts, n_steps, pst, cstate, append) -> None:
    for k in range(n_steps):
        t = k * Ts
        state = pst.ship
        ref = traj.sample(t)
        out = ctrl.step(cstate, ref, Measured(*state), Ts)
        cstate = out.state
        cmd = out.command
        if alloc is None:
            acmd = ActuatorCommand(cmd.tau_u_N, cmd.tau_r_Nm)
        else:
            acmd = ActuatorCommand(*alloc.allocate(cmd.tau_u_N, cmd.tau_r_Nm, state.u))
        pst, info = plant.transition(pst, acmd, Ts, rng)
        it = out.internals
        sat = (
            plant.actuators.saturated(acmd)
            or it.tau_u_raw_N != cmd.tau_u_N
            or it.tau_r_raw_Nm != cmd.tau_r_Nm
        )
        append((
            t, *state, ref.x, ref.y, ref.dx, ref.dy,
            it.x_e, it.y_e, it.u_e, it.v_e, it.alpha_u, it.alpha_v, it.s1, it.s2,
            it.branch_u, it.branch_v, float(it.guard), it.F,
            cmd.tau_u_N, cmd.tau_r_Nm, it.tau_u_raw_N, it.tau_r_raw_Nm,
            acmd.thrust_N, acmd.steer,
            info.tau_u_N, info.tau_r_Nm, float(sat), info.w_u, info.w_v, info.w_r,
        ))  # fmt: skip
        if not all(math.isfinite(x) for x in pst.ship):
            raise FloatingPointError(f"plant state became non-finite at t = {t:.2f} s")
