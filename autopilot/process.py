"""The autopilot's loop: NFTSMC (or SMC) at a fixed rate against a vessel,
emulated or real, through two ports (autopilot/ports.py) and a clock
(shipbase/clock.py) it is handed.

Each step reads like a functional environment step: supervise the latest
sample (autopilot/supervisor.py: staleness of each quantity, the origin
frame, jump gate, re-acquisition, whether the vessel takes commands (armed,
mode: no thrust before it has been seen armed), failsafe), run the core (autopilot/core.py: estimator,
guidance, controller, allocation) or take the neutral command, publish it on
the command port, record one row. The process's ``main`` (argument parsing,
opening links and buses, recording) is the application layer's:
shiphil/autopilot_app.py.

Clock modes, one step body:
* lockstep: the clock is the vessel's stamps; every state sample is answered
  with a command naming it (HIL_ACTUATOR_CONTROLS.time_usec).
* realtime: a fixed-rate loop on absolute deadlines of the injected clock;
  lateness, compute time and overruns are measured.

This module never imports plant_emulator nor the application layer.
"""

from __future__ import annotations

import gc
import math
import select
import sys
import time

import numpy as np

from autopilot.controller import Measured
from autopilot.core import AutopilotCore
from autopilot.ports import MavlinkCommandPort, MavlinkStateSource
from autopilot.supervisor import VesselSupervisor
from drivers.mav import mavlink2
from drivers.mavlink_codec import encode_heartbeat
from shipbase.clock import WALL, Clock
from shipbase.config import command_limits
from shipbase.errors import RunError, UsageError
from shipbase.numeric import normalise
from shipbase.rows import AUTOPILOT_ROW

SPIN_S = 0.001  # lockstep: busy-wait this long for the next sample before sleeping

A_COLUMNS = AUTOPILOT_ROW.names  # one row per control step (shipbase/rows.py)

_NO_CORE = (math.nan, math.nan, math.nan, math.nan)


class VesselTimeout(UsageError):
    """The vessel never showed itself (no HEARTBEAT, or a message or the fix
    missing, named), or is no boat: most often the wrong address or system
    id, so the user's to fix (exit 2)."""


class LockstepStall(RunError):
    """The vessel went silent in lockstep."""


class Autopilot:
    """One run of the autopilot: ports in, ports out, a clock, rows kept.

    ``source``: a StateSource; ``commands``: a CommandPort; ``clock``: the
    clock the realtime deadlines, staleness and alarm rate limits are on.
    ``recorder`` (set by the app layer, duck-typed): ``event(t, text, level)``.
    """

    COLUMNS = A_COLUMNS

    def __init__(self, scenario, source, commands, mode: str, controller: str | None = None,
                 clock: Clock = WALL, heartbeat=None) -> None:
        self.sc = scenario
        self.hil = scenario.hil
        self.source = source
        self.commands = commands
        self.mode = mode
        self.clock = clock
        self._send_heartbeat = heartbeat or (lambda: None)
        self.core = AutopilotCore.from_scenario(scenario, controller)
        self.ctrl = self.core.ctrl
        self.traj = self.core.traj
        self.thrust_lim, self.steer_lim = command_limits(scenario)
        self.sup = VesselSupervisor(self.hil)
        self.Ts = scenario.control_period_s
        self.rows: list[tuple] = []
        self.alarms: list[str] = []
        self.cstate = self.core.initial()
        self.last_est_wall = -math.inf
        self.overruns = 0
        self.tx_commands = 0
        self.first_stamp = None
        self.pending = None
        self.recorder = None
        self._alarm_last: dict[str, float] = {}
        self.alarms_suppressed = 0
        self._rx = getattr(source, "link", None)  # frame counters for the rows
        self._vessel_why: str | None = None  # why the vessel does not take commands now
        self._vessel_alarm = (None, -math.inf)  # (reason, loop time) of the last vessel alarm
        self._ages = (math.nan,) * 4  # the row's stream ages (ms)

    @classmethod
    def over_mavlink(cls, scenario, link, mode: str, controller: str | None = None, clock: Clock = WALL,
                     commands=None) -> "Autopilot":
        """State from a MAVLink link; commands on it too unless ``commands`` is given."""
        hil = scenario.hil
        source = MavlinkStateSource(link, hil, clock if mode == "realtime" else None, hil.command_profile)
        if commands is None:
            commands = MavlinkCommandPort(link, hil.command_profile, hil.vessel_system_id,
                                          *command_limits(scenario), lockstep=mode == "lockstep")
        hb = lambda: link.send(  # noqa: E731
            encode_heartbeat(link.mav, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID))
        return cls(scenario, source, commands, mode, controller, clock, hb)

    # the supervisor's counters, as the process reports them
    failsafe = property(lambda self: self.sup.failsafe)
    failsafe_events = property(lambda self: self.sup.failsafe_events)
    recoveries = property(lambda self: self.sup.recoveries)
    jump_rejects = property(lambda self: self.sup.jump_rejects)

    # ---------------------------------------------------------------- events
    def _alarm(self, text: str, t: float | None = None, key: str | None = None) -> None:
        """Report an alarm; with ``key``, the same alarm at most once per second
        of the clock (a babbling bus must not flood the log)."""
        if key is not None:
            now = self.clock.now()
            if now - self._alarm_last.get(key, -math.inf) < 1.0:
                self.alarms_suppressed += 1
                return
            self._alarm_last[key] = now
        self.alarms.append(text)
        print(f"autopilot: ALARM: {text}", file=sys.stderr, flush=True)
        if self.recorder is not None:
            self.recorder.event(self._sim_time(t), f"ALARM: {text}", "WARN")

    def _sim_time(self, t: float | None) -> float:
        """The sim_time (vessel stamp, s) of the latest good state, for events."""
        if self.sup.last is not None:
            return self.sup.last[0].time_usec / 1e6
        return 0.0 if t is None else t

    def _transitions(self, t: float) -> None:
        tr = self.sup.last_transitions
        if tr.reacquired:
            self._alarm(f"position re-acquired after a jump at t = {t:.2f} s")
        if tr.entered is not None and tr.entered != self._vessel_why:  # the vessel's own alarm says it
            self._alarm(f"failsafe at t = {t:.2f} s: {tr.entered}; neutral command", t)
        if tr.left:
            self.cstate = self.core.initial()
            if tr.recovered:
                print(f"autopilot: control resumed at t = {t:.2f} s (controller re-initialised)",
                      file=sys.stderr, flush=True)
            if self.recorder is not None:
                self.recorder.event(self._sim_time(t), f"mode: CONTROL ({self.ctrl.name}) at t = {t:.2f} s")

    # ---------------------------------------------------------------- ports
    def _send(self, stamp_us: int, thrust: float, steer: float) -> tuple[float, float]:
        """Thrust (N) and steer (rad, or N m with ideal actuators) to the vessel;
        the normalised values for the row."""
        tn = normalise(thrust, *self.thrust_lim)  # raises on NaN: never sent
        sn = normalise(steer, *self.steer_lim)
        self.commands.send(stamp_us, thrust, steer)
        self.tx_commands += 1
        return tn, sn

    def send_neutral(self, stamp_us: int, final: bool = False) -> None:
        self.commands.send_neutral(stamp_us, final)
        self.tx_commands += 1

    # ---------------------------------------------------------------- the vessel
    def _service(self, t: float | None = None) -> None:
        """The exchanges with the vessel (rates, parameters, arming); report what they say."""
        for key, text, alarm in self.source.service():
            if alarm:
                self._alarm(text, t, key=key)
            else:
                print(f"autopilot: {text}", file=sys.stderr, flush=True)
                if self.recorder is not None:
                    self.recorder.event(self._sim_time(t), text)

    def _check_vessel(self, now: float, t: float) -> str | None:
        """Why the vessel would not act on a command now (VesselWatch), alarmed
        when it changes and every 5 s while it lasts."""
        why = self.source.watch.why_not(now)
        last, when = self._vessel_alarm
        # "changes": another reason, not the same one with its seconds counted up ("no vessel
        # HEARTBEAT for 3.1 s" was alarmed every 0.1 s once the vessel had gone)
        kind = lambda w: None if w is None else "".join(c for c in w if not c.isdigit())  # noqa: E731
        if why is not None and (kind(why) != kind(last) or now - when >= 5.0):
            self._alarm(f"{why} at t = {t:.2f} s: neutral command", t)
            self._vessel_alarm = (why, now)
        elif why is None and last is not None:
            print(f"autopilot: vessel takes commands at t = {t:.2f} s ({self.source.watch.describe()})",
                  file=sys.stderr, flush=True)
            self._vessel_alarm = (None, -math.inf)
        self._vessel_why = why
        return why

    def freshness(self, est, now: float) -> bool | str:
        """Whether each quantity of ``est`` is fresh on the loop's clock (True),
        or the text naming the stale ones."""
        lim = self.hil.stale_s
        stale = []
        if est.pos_rx_s == est.pos_rx_s and now - est.pos_rx_s > lim:
            stale.append(self.source.asm.position_message if hasattr(self.source, "asm") else "position")
        if est.att_rx_s == est.att_rx_s and now - est.att_rx_s > lim:
            stale.append("ATTITUDE")
        if not stale:
            return True
        return f"no fresh {' or '.join(stale)} for {lim:g} s"

    def _row_ages(self, est, now: float) -> tuple[float, float, float, float]:
        w = self.source.watch
        hb = math.nan if w.t_last is None else (now - w.t_last) * 1e3
        if est is None:
            return (math.nan, math.nan, math.nan, hb)
        return ((now - est.pos_rx_s) * 1e3, (now - est.att_rx_s) * 1e3, (now - est.fix_rx_s) * 1e3, hb)

    def _poll_commands(self, t: float) -> None:
        for kind, text in self.commands.poll(t):
            self._alarm(f"CAN: {text} at t = {t:.2f} s", t, key=kind)

    def _wait(self, timeout_s: float, t: float):
        """The newest state sample within ``timeout_s``; a command port with
        feedback of its own (CAN) is watched meanwhile too."""
        fd = self.commands.fileno()
        if fd is None:
            return self.source.poll(timeout_s)
        sfd = self.source.fileno()
        if timeout_s > 0:
            select.select([f for f in (sfd, fd) if f is not None], [], [], timeout_s)
        self._poll_commands(t)
        return self.source.poll(0.0)

    # ---------------------------------------------------------------- one step
    def step(self, t: float, est, fresh: bool, lateness_ms: float) -> None:
        """One control step at mission time ``t`` with the latest sample:
        supervise, control or neutral, publish, record."""
        c0 = time.perf_counter_ns()
        stamp = est.time_usec if est is not None else 0
        self._poll_commands(t)  # the actuator nodes' feedback, faults, silence (CAN)
        self._service(t)
        now = self.source.now()
        vessel = self._check_vessel(now, t)
        self._ages = self._row_ages(est, now)
        had_origin = self.sup.offset is not None
        d = self.sup.decide(est, fresh, vessel)
        if not had_origin and self.sup.offset is not None:
            self.source.origin_known()
        self._transitions(t)
        if d.xy is None:
            self._neutral_step(t, stamp, lateness_ms, c0)
            return
        xy = d.xy
        meas = Measured(xy[0], xy[1], est.psi_rad, est.u_m_s, est.v_m_s, est.r_rad_s)
        cs, out = self.core.step(self.cstate, meas, t)
        if not (math.isfinite(out.thrust_N) and math.isfinite(out.steer)):
            self.sup.fault("controller produced a non-finite command")
            self._transitions(t)
            self._neutral_step(t, stamp, lateness_ms, c0)
            return
        self.cstate = cs
        for text in out.alarms:
            self._alarm(f"{text} at t = {t:.2f} s", t)
        n = self._send(stamp, out.thrust_N, out.steer)
        self._row(t, stamp, out.est, out.ref, out.internals, (out.tau_u_N, out.tau_r_Nm), n, out.saturated,
                  lateness_ms, c0, (float(out.mode), *out.loads))

    def _neutral_step(self, t: float, stamp: int, lateness_ms: float, c0: int) -> None:
        self.send_neutral(stamp)
        self._row(t, stamp, None, self.traj.sample(t), None, (0.0, 0.0), (0.0, 0.0), False, lateness_ms, c0)

    def _row(self, t, stamp, meas, ref, it, cmd, n, sat, lateness_ms, c0, core=_NO_CORE) -> None:
        nan = math.nan
        m = meas if meas is not None else (nan,) * 6
        i = (
            (it.x_e, it.y_e, it.u_e, it.v_e, it.alpha_u, it.alpha_v, it.s1, it.s2,
             it.branch_u, it.branch_v, float(it.guard))
            if it is not None else (nan,) * 11
        )  # fmt: skip
        compute_us = (time.perf_counter_ns() - c0) / 1e3
        lk = self._rx
        rx, bad = (lk.rx_frames, lk.bad_frames) if lk is not None else (0, 0)
        self.rows.append(
            (t, stamp, *m, ref.x, ref.y, ref.dx, ref.dy, *i, *cmd, *n, float(sat),
             float(self.sup.failsafe), lateness_ms, compute_us, rx, bad, self.tx_commands,
             *self.commands.feedback(), *core, self.source.watch.armed_value(), self.source.watch.mode_value(),
             *self._ages)
        )  # fmt: skip

    # ---------------------------------------------------------------- loops
    def wait_for_vessel(self) -> None:
        """HEARTBEAT from the vessel (a boat) and a first complete, fixed sample;
        the exchanges with the vessel (rates, parameters) start meanwhile."""
        clock = self.clock
        deadline = clock.now() + self.hil.connect_timeout_s
        last_hb = -math.inf
        src = self.source
        while clock.now() < deadline:
            now = clock.now()
            if now - last_hb >= 1.0:
                self._send_heartbeat()
                last_hb = now
            est = src.poll(0.05)
            if est is not None:
                self.pending = est
            self._service()
            wrong = src.watch.wrong_type()
            if wrong is not None:
                raise VesselTimeout(wrong)
            est = self.pending
            if est is not None and src.heartbeat_seen() and est.fix_ok and est.lat_deg is not None:
                return
        where = src.describe() if hasattr(src, "describe") else "the link"
        if not src.heartbeat_seen():
            what = "HEARTBEAT"
        else:
            what = (src.missing() if hasattr(src, "missing") else None) or "valid fix"
            what = what[3:] if what.startswith("no ") else what
        raise VesselTimeout(
            f"no {what} from vessel system {self.hil.vessel_system_id} on "
            f"{where} within {self.hil.connect_timeout_s:g} s"
        )

    def run(self, duration_s: float) -> None:
        self.wait_for_vessel()
        gc.collect()
        gc.freeze()  # start-up objects out of the collector's way (link-notes)
        gc.set_threshold(50_000, 20, 1000)
        if self.mode == "lockstep":
            self.run_lockstep(duration_s)
        else:
            self.run_realtime(duration_s)

    def run_lockstep(self, duration_s: float) -> None:
        """One step per state sample, at the sample's own stamp."""
        clock = self.clock
        n_steps = int(round(duration_s / self.Ts))
        est = self.pending
        self.first_stamp = est.time_usec
        last_hb = idle_since = clock.now()
        # the navigation filter's next prior, computed while the vessel computes (same bits)
        ahead = getattr(self.core.filter, "predict_ahead", None)
        k = 0
        while k < n_steps:
            if est is not None:
                self.step((est.time_usec - self.first_stamp) / 1e6, est, True, 0.0)
                if ahead is not None and self.cstate.filt is not None:
                    ahead(self.cstate.filt, *self.cstate.applied)
                k += 1
                est = None
                idle_since = clock.now()
                if k >= n_steps:
                    break
            now = clock.now()
            if now - last_hb >= 1.0:
                self._send_heartbeat()
                last_hb = now
            est = self.source.poll(0.05, spin_s=SPIN_S)
            if est is None and clock.now() - idle_since > self.hil.lockstep_timeout_s:
                raise LockstepStall(
                    f"lockstep: vessel silent for {self.hil.lockstep_timeout_s:g} s after {k} steps"
                )

    def run_realtime(self, duration_s: float) -> None:
        """Fixed rate on absolute deadlines, phase-locked to the INS stream.

        The deadlines are t0 + k * period. t0 starts 1 ms after the first
        sample's arrival and is pulled (half the error, at most 2 ms a cycle)
        towards a lead of 0.5 ms whenever the sample came more than 1 ms before
        its deadline or after it, so each step uses a sample about 1 ms old even
        if the vessel's clock drifts against ours. A sample not there at the
        deadline is waited for 1 ms (counted in the lateness).
        """
        clock = self.clock
        period = self.Ts / self.hil.speed_factor
        n_steps = int(round(duration_s / self.Ts))
        latest = self.pending
        arrival = self.last_est_wall = clock.now()
        t0 = arrival + 0.001
        used = None
        last_hb = t0
        for k in range(n_steps):
            deadline = t0 + k * period
            grace = deadline + 0.001
            while True:  # until the deadline (and, for a late sample, its grace), taking samples
                now = clock.now()
                end = deadline if latest is not used else grace
                if now >= end:
                    break
                e = self._wait(min(deadline - now, 0.005) if now < deadline else end - now, k * self.Ts)
                if e is not None:
                    latest = e
                    arrival = self.last_est_wall = clock.now()
            wake = clock.now()
            lateness = (wake - deadline) * 1e3
            if lateness > period * 1e3:
                self.overruns += 1
            if latest is not None and latest.pos_rx_s == latest.pos_rx_s:  # each quantity by its own age
                fresh = self.freshness(latest, self.source.now())
            else:
                fresh = (wake - self.last_est_wall) * self.hil.speed_factor <= self.hil.stale_s
            self.step(k * self.Ts, latest, fresh, lateness)
            if latest is not used:  # phase lock: aim at a lead of 0.5 ms
                lead = deadline - arrival
                if lead > 0.001 or lead < 0.0:
                    t0 -= max(-0.002, min(0.002, 0.5 * (lead - 0.0005)))
            else:
                t0 += 0.0005
            used = latest
            if wake - last_hb >= 1.0:
                self._send_heartbeat()
                last_hb = wake

    def history(self) -> dict[str, np.ndarray]:
        return AUTOPILOT_ROW.arrays(self.rows)

    def counters(self) -> dict[str, int]:
        return {
            **self.commands.counts(),
            "failsafe_events": self.sup.failsafe_events,
            "recoveries": self.sup.recoveries,
            "tx_commands": self.tx_commands,
            "overruns": self.overruns,
            "jump_rejects": self.sup.jump_rejects,
            "alarms_suppressed": self.alarms_suppressed,
            **self.source.counts(),
        }
