"""The autopilot's pure core: one control step from a measured state to
actuator demands, the same in the offline runner, lockstep and real time.

    core = AutopilotCore.from_scenario(scenario, "nftsmc")
    cs = core.initial()
    cs, out = core.step(cs, meas, t)      # meas: the state as measured (SI, rad)
    send(out.thrust_N, out.steer)

One step (``variant = "robust"``, the default):

1. the navigation filter, if any, turns the measurement into the estimate;
2. the disturbance observer updates its load estimate from the velocity
   change over the last step and the force and moment applied over it;
3. the supervisor picks track or turn (autopilot/guidance.py);
4. the controller (NFTSMC or SMC, the same context for both) or the turn
   mode gives the surge force and yaw moment, the yaw moment within what the
   steering can give this step;
5. the allocation gives thrust and rudder angle; the actuator estimate
   advances; the observer stores what was applied;
6. the monitor watches the tracking error.

``variant = "paper"`` skips 2, 3 and the actuator awareness of 4: the paper's
structure with our documented departures (docs/controller.md).

No I/O, no clocks: state in, state out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from autopilot.allocation import ActuatorBelief, ActuatorEstimate, Allocation
from autopilot.controller import Internals, Measured, StepContext
from autopilot.controllers import make_controller
from autopilot.estimator import ComplementaryFilter
from autopilot.navfilter import NavEkf, NavMeasurement, NavNoise
from autopilot.guidance import TRACK, TURN, TurnFirst
from autopilot.monitor import ErrorGrowthMonitor, MonitorState
from autopilot.observer import ZERO_LOADS, DisturbanceObserver, Loads, ObserverState


def resolve_filter(kind: str, sensors: str) -> str:
    """The state filter a configuration means: "auto" is the EKF unless the
    vessel's sensors are noise-free ("none")."""
    if kind == "auto":
        return "none" if sensors == "none" else "ekf"
    return kind


def at_step_time(meas: Measured, pos_age_s: float, att_age_s: float) -> Measured:
    """The measured state carried from its stamps to the step's time: the
    position moved on with its velocity over ``pos_age_s`` (the step's time
    minus the position's stamp), the heading with its yaw rate over
    ``att_age_s``; velocities as measured. In realtime a step can take a
    sample a period older than itself (its message late past the deadline):
    taken as the step's own it is a step's motion behind (0.2 m at 10 m/s),
    which the navigation filter rejected as an outlier under RTK noise."""
    x, y, psi, u, v, r = meas
    c, s = math.cos(psi), math.sin(psi)
    return _new(Measured, (x + (u * c - v * s) * pos_age_s, y + (u * s + v * c) * pos_age_s, psi + r * att_age_s,
                           u, v, r))


class CoreState(NamedTuple):
    ctrl: Any
    obs: ObserverState
    act: ActuatorBelief
    mode: int
    filt: Any
    mon: MonitorState
    applied: tuple[float, float] = (0.0, 0.0)  # surge force and yaw moment over the last step


NO_NAV = (math.nan, math.nan, math.nan)
NO_MEASUREMENT = NavMeasurement()  # a step of the filter with nothing measured: its prediction
# the groups of a quantity held from the last step (not measured again): position and velocity, attitude
_HELD_POS = {"x": None, "y": None, "u": None, "v": None, "vn": None, "ve": None}
_HELD_ATT = {"psi": None, "r": None, "ax": None, "ay": None}
_new = tuple.__new__  # NamedTuples of every step built without their generated __new__ (a Python call each)


class CoreStep(NamedTuple):
    """What one step produced (SI units, rad)."""

    thrust_N: float  # propeller demand (N)
    steer: float  # rudder angle demand (rad) or yaw moment demand (N m, ideal)
    tau_u_N: float  # the law's surge force and yaw moment, saturated
    tau_r_Nm: float
    est: Measured  # the state the laws used
    ref: Any  # the reference sample (shipbase.trajectory.RefSample)
    internals: Internals
    loads: Loads  # the observer's estimate
    mode: int  # TRACK or TURN
    saturated: bool
    alarms: tuple[str, ...]
    nav: tuple[float, float, float] = NO_NAV  # the EKF's equivalent current (N, E m/s), position NIS


@dataclass(frozen=True)
class AutopilotCore:
    ctrl: Any
    traj: Any
    Ts: float
    actuators: ActuatorEstimate
    alloc: Allocation | None
    observer: DisturbanceObserver | None
    turn: TurnFirst | None
    monitor: ErrorGrowthMonitor
    filter: Any
    d33: float
    rate_cap: float = 0.8
    rudder_filter_s: float = 0.0
    loads_from_filter: bool = False
    # the reference of a coming step, sampled ahead (prepare): (t, sample); used by a step at that t
    _ref_ahead: list = field(default_factory=lambda: [None], init=False, compare=False, repr=False)

    @classmethod
    def from_scenario(cls, sc, controller: str | None = None, state_filter: str | None = None,
                      sensors: str | None = None) -> "AutopilotCore":
        """``sensors``: the vessel's sensor profile (default ``hil.sensors``);
        the EKF takes its noise from it, and ``state_filter = "auto"`` is the
        EKF unless it is "none"."""
        cc, vessel = sc.controller, sc.vessel
        robust = cc.variant == "robust"
        sensors = sensors or sc.hil.sensors
        kind = resolve_filter(state_filter or sc.hil.state_filter, sensors)
        if kind == "complementary":
            filt = ComplementaryFilter(sc.hil.filter_position_tc_s, sc.hil.filter_velocity_tc_s)
        elif kind == "ekf":
            from shipbase.sensor_profiles import get_profile

            filt = NavEkf.from_vessel(vessel, NavNoise.from_profile(get_profile(sensors)), sc.control_period_s,
                                      **sc.hil.navfilter)
        else:
            filt = None
        return cls(
            make_controller(controller or cc.kind, cc, vessel, sc.actuators),
            sc.make_trajectory(),
            sc.control_period_s,
            ActuatorEstimate.from_vessel(sc.actuators, vessel),
            Allocation.from_vessel(vessel) if sc.actuators == "propeller_rudder" else None,
            DisturbanceObserver.from_config(cc.observer, vessel) if robust else None,
            TurnFirst.from_config(cc, vessel, sc.actuators) if robust else None,
            ErrorGrowthMonitor(cc.monitor.growth_window_s, cc.monitor.growth_m, sc.metrics.convergence_band_m),
            filt,
            vessel.d33_kg_m2_s,
            rudder_filter_s=cc.rudder_filter_s,
            loads_from_filter=isinstance(filt, NavEkf) and cc.observer.source in ("auto", "filter"),
        )

    @property
    def name(self) -> str:
        return self.ctrl.name

    def initial(self, thrust_N: float = 0.0) -> CoreState:
        obs = self.observer.initial() if self.observer is not None else ObserverState()
        return CoreState(
            self.ctrl.initial_state(thrust_N), obs, ActuatorBelief(thrust_N, 0.0), TRACK, None,
            self.monitor.initial(),
        )  # fmt: skip

    def step(self, cs: CoreState, meas: Measured, t: float) -> tuple[CoreState, CoreStep]:
        return self.finish(cs, self.command(cs, meas, t), t)

    def command(self, cs: CoreState, meas: Measured, t: float, held_pos: bool = False,
                held_att: bool = False, ages: tuple[float, float] = (0.0, 0.0)) -> tuple:
        """The first part of :meth:`step`: everything the actuator demands need
        (filter, observer update, guidance, law, allocation). ``thrust, steer =
        pre[0], pre[1]`` can be sent before :meth:`finish` (the actuator belief,
        the observer's store, the monitor, the step's records) completes the
        step: ``finish(cs, command(cs, meas, t), t)`` is :meth:`step`, to the bit.

        ``held_pos`` / ``held_att``: the position and velocity / the heading and
        yaw rate in ``meas`` are the ones an earlier step had (no newer message
        came in time: realtime): the navigation filter predicts them instead of
        fusing a measurement one step old as this step's (a jump of a step's
        motion, 0.2 m at 10 m/s: rejected as an outlier under RTK noise, fused
        as a lag under noisier sensors). Not a frozen sensor: that is the same
        value with new stamps, which the filter watches for itself.

        ``ages``: how much older than ``t`` the position and the attitude were
        sampled (s; realtime: a message late past its step's deadline): the
        navigation filter takes each innovation at its sample's time (the
        measurement as sampled, so that a frozen sensor still repeats one
        value); without it the state is carried to ``t`` (:func:`at_step_time`)."""
        Ts = self.Ts
        ra = self._ref_ahead[0]
        ref = ra[1] if ra is not None and ra[0] == t else self.traj.sample(t)
        alarms: list[str] = []
        nav = NO_NAV
        nout = None
        ekf_step = cs.filt is not None and isinstance(self.filter, NavEkf)
        # the state at the step's time, for all but the EKF's own step (which takes the ages itself)
        m0 = at_step_time(meas, *ages) if (ages[0] != 0.0 or ages[1] != 0.0) and not ekf_step else meas
        if self.filter is None:
            est, filt = m0, None
        elif isinstance(self.filter, NavEkf):
            if not ekf_step:
                filt = self.filter.initial(_new(NavMeasurement, (*m0, None, None, None, None)) if len(m0) == 6
                                           else NavMeasurement(*m0))
                est = m0
            else:
                z = _new(NavMeasurement, (*meas, None, None, None, None)) if len(meas) == 6 else NavMeasurement(*meas)
                if held_pos or held_att:
                    z = z._replace(**(_HELD_POS if held_pos else {}), **(_HELD_ATT if held_att else {}))
                filt, nout = self.filter.step(cs.filt, z, *cs.applied, ages)
                est = nout.estimate
                alarms.extend(f"navigation filter: {a}" for a in nout.alarms)
                nav = (nout.current[0], nout.current[1], nout.nis[0])
        else:
            filt = self.filter.initial(m0) if cs.filt is None else self.filter.step(cs.filt, m0, Ts)
            est = filt
        u = est.u
        act = self.actuators
        ost = None
        if self.observer is not None:
            ost = self.observer.update(cs.obs, est.psi, est.u, est.v, est.r, Ts)
            loads, rates = ost.loads, ost.rates
            if nout is not None and self.loads_from_filter:
                # the navigation filter estimates the loads with its model and the
                # current as a state: its loads, and the rates of the current's
                # through the damping as the ship turns (d_u' = d11 r v_c, d_v' = -d22 r u_c)
                cn, ce = nout.current
                c, sn = math.cos(est.psi), math.sin(est.psi)
                u_c, v_c = cn * c + ce * sn, -cn * sn + ce * c
                dd = nout.disturbance
                loads = _new(Loads, (dd[0], dd[1], dd[2]))
                rates = _new(Loads, (self.observer.d11 * est.r * v_c, -self.observer.d22 * est.r * u_c, 0.0))
            lo, hi = act.yaw_range(cs.act, u, Ts)
            ctx = _new(StepContext, (
                loads,
                rates,
                cs.act.thrust_N if act.lagged else None,
                act.thrust_tc_s,
                lo,
                hi,
                self.rate_cap * act.yaw_rate_hold(u, self.d33),
            ))
        else:
            loads, ctx = ZERO_LOADS, StepContext()

        mode = TRACK
        if self.turn is not None:
            mode, _ = self.turn.mode(cs.mode, ref, est)
        if mode == TURN:
            lo, hi = ctx.tau_r_min_Nm, ctx.tau_r_max_Nm
            to = self.turn.step(ref, est, loads, lo, hi, act.yaw_rate_hold(u, self.d33), act.moment_max(u), act.swing_s)
            tau_u_cmd = min(max(to.tau_u_N, act.thrust_min_N), act.thrust_max_N)
            tau_r = to.tau_r_Nm
            # tracking resumes from the force acting at hand-over
            ctrl_state = self.ctrl.initial_state(cs.act.thrust_N)
            internals = Internals(est.x - ref.x, est.y - ref.y, math.nan, math.nan, math.nan, math.nan,
                              math.nan, math.nan, 0, 0, False, math.nan, to.tau_u_N, to.tau_r_Nm)
        else:
            if cs.mode == TURN:
                ctrl_state = self.ctrl.initial_state(cs.act.thrust_N)
            else:
                ctrl_state = cs.ctrl
            out = self.ctrl.step(ctrl_state, ref, est, Ts, ctx)
            ctrl_state = out.state
            tau_u_cmd, tau_r = out.command
            internals = out.internals

        if self.alloc is None:
            thrust, steer = tau_u_cmd, tau_r
            lo_s, hi_s = -act.tau_r_max_Nm, act.tau_r_max_Nm
        else:
            lo_s, hi_s = act.rudder_range(cs.act, Ts) if self.observer is not None else (
                -act.rudder_max_rad, act.rudder_max_rad)
            thrust, steer = self.alloc.allocate(tau_u_cmd, tau_r, u)
            if self.observer is not None and self.rudder_filter_s > 0.0:
                # the rudder demand smoothed, as marine autopilots do: the yaw law's
                # equivalent control carries the gyro's noise at a gain of ~1e8 N m
                # per rad/s, more than a 6 deg/s gear can follow step to step
                steer = cs.act.steer + (steer - cs.act.steer) * min(1.0, Ts / self.rudder_filter_s)
            steer = min(max(steer, lo_s), hi_s)
        return (thrust, steer, tau_u_cmd, tau_r, lo_s, hi_s, est, ref, internals, loads, mode, ctrl_state, filt,
                ost, alarms, nav)

    def coast(self, cs: CoreState, n: int, thrust_N: float, steer: float,
              hold_steps: int | None = None) -> tuple[CoreState, list[str]]:
        """``n`` steps missed (the realtime loop was held up past them): no
        sample, no command; what went on meanwhile, predicted. The vessel held
        the last demand (``thrust_N``, ``steer``) for ``hold_steps`` of them
        (its command timeout; None: all), then its neutral (no thrust, rudder
        amidships): the actuator belief advances under that; the navigation
        filter predicts over each missed step, so the
        next sample is compared with where the ship has got to (not taken for
        a jump of the whole gap) and the filter's step count stays the
        mission's; the observer restarts its difference (its next update
        would otherwise take the gap's velocity change for one step's) and
        holds its loads. The controller's state is kept. The complementary
        filter has no prediction: its next sample closes the gap.
        Returns the state and the filter's alarms over the gap."""
        act, filt, applied = cs.act, cs.filt, cs.applied
        ekf = filt is not None and isinstance(self.filter, NavEkf)
        prev = cs.obs.prev if self.observer is not None else None
        u = prev[0] if prev is not None else 0.0
        alarms: list[str] = []
        acts = self.actuators
        for i in range(n):
            if hold_steps is not None and i == hold_steps:
                thrust_N, steer = 0.0, 0.0
            if ekf:
                filt, nout = self.filter.step(filt, NO_MEASUREMENT, *applied)
                u = nout.estimate.u
                alarms.extend(f"navigation filter: {a}" for a in nout.alarms)
            b1 = acts.advance(act, thrust_N, steer, self.Ts)
            applied = acts.applied(act, b1, u)
            act = b1
        obs = cs.obs._replace(prev=None) if self.observer is not None else cs.obs
        return cs._replace(act=act, filt=filt, obs=obs, applied=applied), alarms

    def prepare(self, t: float) -> None:
        """Sample the reference of the step at mission time ``t`` now (lockstep:
        while the vessel computes); a step at exactly that ``t`` takes it (the
        trajectory is a function of time: the same sample)."""
        self._ref_ahead[0] = (t, self.traj.sample(t))

    def finish(self, cs: CoreState, pre: tuple, t: float) -> tuple[CoreState, CoreStep]:
        """The rest of :meth:`step` after :meth:`command` gave ``pre``."""
        (thrust, steer, tau_u_cmd, tau_r, lo_s, hi_s, est, ref, internals, loads, mode, ctrl_state, filt,
         ost, alarms, nav) = pre
        Ts = self.Ts
        act = self.actuators
        u = est.u
        # saturated: a demand at its limit (thrust, or the steering's angle, moment or rate)
        saturated = not (act.thrust_min_N < thrust < act.thrust_max_N and lo_s < steer < hi_s)
        belief = act.advance(cs.act, thrust, steer, Ts)
        applied = act.applied(cs.act, belief, u)
        if self.observer is not None:
            obs = self.observer.store(ost, est.u, est.v, est.r, *applied)
        else:
            obs = cs.obs
        e = math.hypot(est.x - ref.x, est.y - ref.y)
        mon, alarm = self.monitor.step(cs.mon, t, e)
        if alarm:
            alarms.append(alarm)
        return (
            CoreState(ctrl_state, obs, belief, mode, filt, mon, applied),
            CoreStep(thrust, steer, tau_u_cmd, tau_r, est, ref, internals, loads, mode, saturated,
                     tuple(alarms), nav),
        )  # fmt: skip
