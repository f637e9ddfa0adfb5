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

from autopilot.controller import Measured
from autopilot.core import AutopilotCore
from plant_emulator.actuators import ActuatorCommand
from plant_emulator.plant import Plant
from plant_emulator.sensors import Origin, SensorModel, get_profile
from shipbase.errors import DivergedError
from shipbase.rows import OFFLINE_ROW
from shiphil.metrics import tracking_metrics
from shiphil.progress import make as make_progress

# Columns of the history, one row per control step (shipbase/rows.py: names, units, entities)
COLUMNS = OFFLINE_ROW.names


@dataclass
class RunHistory:
    """One row per control step; ``data[name]`` is a float64 array.
    ``events``: (t, text) of every alarm the autopilot core raised."""

    scenario: str
    controller: str
    mode: str
    control_rate_hz: float
    data: dict[str, np.ndarray] = field(default_factory=dict)
    events: list = field(default_factory=list)
    sensors: str = "none"
    truth: bool = True  # x, y, ... are the vessel's truth (False: an autopilot's estimate, its recording alone)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    @property
    def duration_s(self) -> float:
        t = self.data["t"]
        if not len(t):
            return 0.0
        # the span and the last step's period, to the nanosecond (3000 steps at 50 Hz: 60.0, not
        # 60.00000000000001); a span, not a count: a recording's realtime run can skip steps
        return round(float(t[-1] - t[0]) + 1.0 / self.control_rate_hz, 9)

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
    sensors: str | None = None,
    state_filter: str | None = None,
    progress=False,
) -> RunHistory:
    """Simulate ``scenario`` with the named controller (default: the scenario's).

    ``sensors`` (a profile name, default "none": the true state) puts the
    vessel's sensor model between the plant and the autopilot, with the
    emulator's seeding, so an offline run with sensors is the lockstep run
    without the wire; ``state_filter`` overrides ``hil.state_filter``.
    With ``rrd`` (a path) or ``viewer`` (a Rerun gRPC URL) the run is recorded
    with the same entities as the bridge's processes (shiphil.recording).
    ``progress``: True prints a progress line on stderr when the run takes more
    than a few seconds (shiphil.progress); a Progress (or a batch's Stage) is
    reported into; False (the default) is silent.
    """
    sensors = sensors or "none"
    core = AutopilotCore.from_scenario(scenario, controller, state_filter, sensors)
    kind = core.name
    plant = Plant.from_scenario(scenario)
    rng = np.random.default_rng(scenario.seed)
    sm = None
    if sensors != "none":
        hil = scenario.hil
        sm = SensorModel(get_profile(sensors), Origin(hil.origin_lat_deg, hil.origin_lon_deg, hil.origin_alt_m))

    Ts = scenario.control_period_s
    n_steps = int(round((duration_s or scenario.duration_s) / Ts))
    prog = make_progress(progress, n_steps * Ts, f"{scenario.name} {kind} offline")
    rows = []
    events: list = []
    recorder = None
    if rrd is not None or viewer is not None:
        from shiphil import recording as rec

        recorder = rec.Recorder(recording_id or rec.new_recording_id(), path=rrd, connect_url=viewer)
        for ent, text in rec.scenario_texts(scenario).items():
            recorder.static_text(ent, text)
        recorder.static_map(
            rec.reference_path(core.traj, n_steps * Ts), scenario.vessel.length_m, scenario.vessel.beam_m
        )
        recorder.attach(rows, 0, rec.columns_for(COLUMNS, OFFLINE_ROW.entity_map()), pose=(1, 2, 3))
        recorder.event(0.0, f"offline run: {scenario.name}, {kind}; sensors {sensors}")
    try:
        _loop(plant, core, sm, rng, scenario.seed, Ts, n_steps, rows.append, events, recorder, prog)
    finally:
        if prog is not None:
            prog.done()
        if recorder is not None:
            recorder.close()
    hist = RunHistory(scenario.name, kind, "offline", scenario.control_rate_hz, events=events, sensors=sensors)
    hist.data = OFFLINE_ROW.arrays(rows)
    return hist


PROGRESS_EVERY = 50  # steps between two progress reports (a clock read each: negligible)


def _loop(plant, core, sm, rng, seed, Ts, n_steps, append, events, recorder, prog=None) -> None:
    pst = plant.initial(rng)
    cs = core.initial()
    if sm is not None:  # the emulator's sensor seeding: lockstep draws the same noise
        srng = np.random.default_rng([seed, 1])
        sst = sm.initial(srng)
    prev = None
    for k in range(n_steps):
        t = k * Ts
        state = pst.ship
        if sm is None:
            meas = Measured(*state)
        else:
            if prev is None:
                ax = ay = 0.0
            else:  # body accelerations u' - r v, v' + r u, as the emulator gives them
                ax = (state.u - prev.u) / Ts - state.r * state.v
                ay = (state.v - prev.v) / Ts + state.r * state.u
            vs = sm.measure(sst, state, (ax, ay), t, srng)
            meas = Measured(vs.x_m, vs.y_m, vs.psi_rad, vs.u_m_s, vs.v_m_s, vs.r_rad_s)
        prev = state
        cs, out = core.step(cs, meas, t)
        acmd = ActuatorCommand(out.thrust_N, out.steer)
        pst, info = plant.transition(pst, acmd, Ts, rng)
        it = out.internals
        est, ref = out.est, out.ref
        append((
            t, *state, ref.x, ref.y, ref.dx, ref.dy,
            it.x_e, it.y_e, it.u_e, it.v_e, it.alpha_u, it.alpha_v, it.s1, it.s2,
            it.branch_u, it.branch_v, float(it.guard), it.F,
            out.tau_u_N, out.tau_r_Nm, it.tau_u_raw_N, it.tau_r_raw_Nm,
            acmd.thrust_N, acmd.steer,
            info.tau_u_N, info.tau_r_Nm, float(out.saturated), info.w_u, info.w_v, info.w_r,
            *est,
            float(out.mode), *out.loads, *out.nav,
        ))  # fmt: skip
        for text in out.alarms:
            events.append((t, text))
            if recorder is not None:
                recorder.event(t, f"ALARM: {text}", "WARN")
        if not all(math.isfinite(x) for x in pst.ship):
            raise DivergedError(f"plant state became non-finite at t = {t:.2f} s")
        if prog is not None and k % PROGRESS_EVERY == 0:
            prog.update(t + Ts)
    if prog is not None:
        prog.update(n_steps * Ts)

