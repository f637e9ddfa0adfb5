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
  with a command naming it (HIL_ACTUATOR_CONTROLS.time_usec). Over a lossy
  link (README "Impairment") the vessel re-sends a state it got no answer
  for: a repeat of the state just answered is answered again with the same
  command (no controller step, no row: ``lockstep_reanswers``), an older one
  ignored (``lockstep_stale_ignored``), one beyond the next step refused and
  alarmed, half a state (its position, attitude or due fix frame lost) waited
  for the rest, never stepped on; after the last step the loop stays until the vessel's next state
  says the last answer came (or LINGER_S of quiet).
* realtime: a fixed-rate loop on the vessel's clock mapped onto the injected
  one (autopilot/mission_clock.py): step k at mission time k * Ts, its deadline
  where the sample of that instant arrives; lateness, compute time and
  overruns are measured.

Mission time is anchored to the vessel's stamps (``mission_start_usec``), so
a restarted autopilot given the start (hil.mission_start_usec, a mission
file) resumes the mission where the vessel is.

This module never imports plant_emulator nor the application layer.
"""

from __future__ import annotations

import gc
import math
import os
import select
import sys
import time

import numpy as np

from autopilot.controller import Measured
from autopilot.core import AutopilotCore
from autopilot.mission_clock import MissionClock
from autopilot.ports import MavlinkCommandPort, MavlinkStateSource
from autopilot.supervisor import VesselSupervisor
from drivers.mav import mavlink2
from drivers.mavlink_codec import encode_heartbeat
from drivers.mavlink_link import trust_hint
from shipbase.clock import WALL, Clock
from shipbase.config import command_limits
from shipbase.errors import ALARM_PREFIX, RunError, UsageError
from shipbase.numeric import normalise
from shipbase.rows import AUTOPILOT_ROW, RowLog

# lockstep: busy-wait this long for the next sample before sleeping; SHIPHIL_SPIN_S overrides
# it (the test suite sets 0: on a machine busier than its cores a spin only takes CPU)
SPIN_S = float(os.environ.get("SHIPHIL_SPIN_S", "0.001"))

A_COLUMNS = AUTOPILOT_ROW.names  # one row per control step (shipbase/rows.py)

# lockstep: after the last answer, wait this long without a repeat of it for the vessel's next
# state (the sign the answer arrived) before ending: the vessel re-sends every 0.2 s at most
LINGER_S = 1.0
# command profiles whose commands name the state they answer (a re-answer cannot be mistaken
# for the answer to the next state): only these re-answer a repeated state
STAMPED_PROFILES = frozenset({"hil", "dbc"})

_NO_CORE = (math.nan, math.nan, math.nan, math.nan)
_new = tuple.__new__  # a NamedTuple on the critical path built without its generated __new__ (a Python call)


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
        # one row per step, handed over about once a second to the sinks the app attaches
        # (history file, recorder) and dropped: nothing per step is kept for the whole run
        self.rows = RowLog(AUTOPILOT_ROW, chunk_rows=round(scenario.control_rate_hz))
        self.alarms: list[str] = []
        self.cstate = self.core.initial()
        self.last_est_wall = -math.inf
        self.overruns = 0  # realtime: steps woken more than a period late, and hold-ups (steps skipped)
        self.steps_skipped = 0
        self.held_up_max_ms = 0.0  # the longest hold-up (from the first step missed); not in lateness_ms
        # how long the vessel holds a command (a held-up loop's coast): hil.watchdog_s for the
        # contract's vessel; CAN actuator nodes' supervision; an ArduPilot boat's RC_OVERRIDE_TIME
        # (command_timeout_s, as the vessel answers it)
        profile = getattr(commands, "profile", "hil")
        self._command_timeout_s = (None if profile == "ardupilot" else scenario.can.command_timeout_s
                                   if profile in ("dbc", "dronecan") else self.hil.watchdog_s)
        self._sent_t = -math.inf  # mission time of the step whose command was sent last
        # the position and attitude stamps the last control step used; the control steps whose
        # position / attitude was one of them again (predicted by the filter, not fused again)
        self._used_stamps: tuple[int | None, int | None] = (None, None)
        self.held_pos_steps = 0
        self.held_att_steps = 0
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
        # mission time (README "Mission clock and restarts"): the vessel stamp of t = 0, recovered
        # (hil.mission_start_usec, a mission file) or the first sample's; realtime maps it onto our clock
        self.mission_start_usec: int | None = self.hil.mission_start_usec
        self.resumed = False
        self.on_mission_start = None  # (start_usec, resumed) -> None, set by the app layer
        self.mclock = MissionClock(self.Ts, self.hil.speed_factor, ahead_limit_s=self.hil.max_stamp_ahead_s)
        self._ahead_seen = 0
        # lockstep: the stamp last answered and its command (thrust None: neutral), for re-answers
        self._ans_stamp: int | None = None
        self._ans_thrust: float | None = None
        self._ans_steer = 0.0
        self.reanswers = 0
        self.stale_ignored = 0
        self._next_step_us = round(self.Ts * 1e6) + 1000  # lockstep: a stamp beyond the next step (+1 ms)
        self._Ts_us = self.Ts * 1e6
        self._fix_every = max(1, round(self.hil.ins_rate_hz / self.hil.gnss_rate_hz))  # steps between fixes
        sn_ = getattr(commands, "send_normalised", None)
        self._send_normalised = sn_ if sn_ is not None and (getattr(commands, "thrust_lim", None), getattr(
            commands, "steer_lim", None)) == (self.thrust_lim, self.steer_lim) else None
        self.stamped = getattr(commands, "profile", "") in STAMPED_PROFILES and bool(
            getattr(getattr(commands, "codec", None), "has_stamp", True))  # a DBC may lack the stamp signal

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
        ap = cls(scenario, source, commands, mode, controller, clock, hb)
        if mode == "realtime":  # the assembler refuses stamps ahead of the vessel's clock (arrivals: mission s)
            mc, sf = ap.mclock, hil.speed_factor
            source.asm.ahead_of = lambda stamp_us, rx_s: mc.too_far_ahead(stamp_us, rx_s / sf)
        else:  # lockstep: the vessel's clock is the step answered; a stamp beyond the next one is refused
            source.asm.ahead_of = ap.beyond_next_step
        return ap

    def beyond_next_step(self, stamp_us: int, rx_s=None) -> bool:
        """Lockstep: whether a vessel stamp is beyond the step after the one
        answered (the vessel waits for each answer: it cannot be there)."""
        ans = self._ans_stamp
        return ans is not None and stamp_us - ans > self._next_step_us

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
        print(f"{ALARM_PREFIX}{text}", file=sys.stderr, flush=True)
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
            self._alarm(f"position re-acquired after a jump at t = {t:.2f} s (after a GNSS outage, "
                        "held and moving with its velocity)")
        if tr.refused is not None:
            self._alarm(f"{tr.refused} at t = {t:.2f} s: neutral command", t)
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
        if self._send_normalised is not None:  # the port's limits are ours: not normalised twice
            self._send_normalised(stamp_us, tn, sn)
        else:
            self.commands.send(stamp_us, thrust, steer)
        self.tx_commands += 1
        self._ans_stamp, self._ans_thrust, self._ans_steer = stamp_us, thrust, steer
        return tn, sn

    def send_neutral(self, stamp_us: int, final: bool = False) -> None:
        self.commands.send_neutral(stamp_us, final)
        self.tx_commands += 1
        if not final:
            self._ans_stamp, self._ans_thrust = stamp_us, None

    def _reanswer(self) -> None:
        """Lockstep: the command of the state answered, sent again (the same values, the same
        stamp; not a step: no row, not in ``tx_commands``)."""
        if self._ans_thrust is None:
            self.commands.send_neutral(self._ans_stamp)
        else:
            self.commands.send(self._ans_stamp, self._ans_thrust, self._ans_steer)
        self.reanswers += 1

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
        had_origin = self.sup.offset is not None
        d = self.sup.decide(est, fresh, vessel)
        if not had_origin and self.sup.offset is not None:
            self.source.origin_known()
            while self.sup.notes:
                self._alarm(f"{self.sup.notes.pop(0)} (t = {t:.2f} s)", t)
        self._transitions(t)
        if d.xy is None:
            self._neutral_step(t, stamp, lateness_ms, c0, est, now)
            return
        xy = d.xy
        meas = _new(Measured, (xy[0], xy[1], est.psi_rad, est.u_m_s, est.v_m_s, est.r_rad_s))
        cs0 = self.cstate
        held_pos = held_att = False
        ages = (0.0, 0.0)
        if self.mode == "realtime":  # lockstep answers each state once, on its own stamp
            # a quantity no newer than the last control step's (its message late): predicted, not fused again
            pos_s, att_s = est.pos_stamp_usec, est.att_stamp_usec
            held_pos, held_att = pos_s == self._used_stamps[0], att_s == self._used_stamps[1]
            if self.mclock.start_usec is not None:
                # how much older than the step each quantity was sampled (a late message's is a period
                # or more); integer microseconds, so a sample of the step's own instant is as it is
                t_us = self.mclock.start_usec + round(t * 1e6)
                if t_us != pos_s or t_us != att_s:
                    ages = ((t_us - pos_s) / 1e6, (t_us - att_s) / 1e6)
        pre = self.core.command(cs0, meas, t, held_pos, held_att, ages)
        thrust, steer = pre[0], pre[1]
        if not (math.isfinite(thrust) and math.isfinite(steer)):
            self.sup.fault("controller produced a non-finite command")
            self._transitions(t)
            self._neutral_step(t, stamp, lateness_ms, c0, est, now)
            return
        n = self._send(stamp, thrust, steer)  # the command out first; the step's bookkeeping after it
        self._sent_t = t
        self.cstate, out = self.core.finish(cs0, pre, t)
        if self.mode == "realtime":
            self._used_stamps = (pos_s, att_s)
            self.held_pos_steps += held_pos
            self.held_att_steps += held_att
        self._ages = self._row_ages(est, now)
        for text in out.alarms:
            self._alarm(f"{text} at t = {t:.2f} s", t)
        self._row(t, stamp, out.est, out.ref, out.internals, (out.tau_u_N, out.tau_r_Nm), n, out.saturated,
                  lateness_ms, c0, (float(out.mode), *out.loads))

    def _neutral_step(self, t: float, stamp: int, lateness_ms: float, c0: int, est, now: float) -> None:
        self.send_neutral(stamp)
        self._ages = self._row_ages(est, now)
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
                if self.mode == "realtime":
                    self.last_est_wall = clock.now()
                    self.mclock.observe(est.time_usec, self.last_est_wall)
            self._service()
            wrong = src.watch.wrong_type()
            if wrong is not None:
                raise VesselTimeout(wrong)
            mismatch = src.watch.profile_mismatch()
            if mismatch is not None and mismatch not in self.alarms:  # said once: the run may be a test
                self._alarm(mismatch)
            est = self.pending
            if est is not None and not est.fix_ok and self.mode == "lockstep" and hasattr(src, "asm"):
                # a paused lockstep vessel re-sends one state: its fix may come after it (lost,
                # reordered), and a repeated state is no new sample: the sample as it stands now
                est = self.pending = src.asm.estimate() or est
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
            f"{where} within {self.hil.connect_timeout_s:g} s{trust_hint(getattr(src, 'link', None))}"
        )

    def begin_mission(self, duration_s: float) -> None:
        """Mission t = 0: the vessel stamp ``mission_start_usec`` when one was
        recovered (a restart: config or mission file), else the first sample's.
        A recovered start the vessel's clock is before (it restarted) or that
        the mission is over at: UsageError. ``on_mission_start(start_usec,
        resumed)`` is called once it is known (the app writes the mission file)."""
        est = self.pending
        start = self.mission_start_usec
        self.resumed = start is not None
        if start is None:
            start = est.time_usec
        else:
            now_s = (est.time_usec - start) / 1e6
            if now_s < 0:
                raise UsageError(
                    f"the vessel's clock ({est.time_usec / 1e6:.3f} s) is before the mission's start "
                    f"({start / 1e6:.3f} s): it restarted, the mission cannot be resumed (--new-mission)")
            if now_s >= duration_s:
                raise UsageError(f"the mission ({duration_s:g} s from vessel time {start / 1e6:.3f} s) is over "
                                 f"at vessel time {est.time_usec / 1e6:.3f} s (--new-mission to start another)")
            print(f"autopilot: mission resumed at t = {now_s:.2f} s (start at vessel time {start / 1e6:.6f} s)",
                  file=sys.stderr, flush=True)
            if self.recorder is not None:
                self.recorder.event(est.time_usec / 1e6, f"mission resumed at t = {now_s:.2f} s")
        self.mission_start_usec = start
        self.mclock.start_usec = start
        if self.on_mission_start is not None:
            self.on_mission_start(start, self.resumed)

    def _drain(self) -> None:
        """Realtime: take what arrived meanwhile, so the mission starts on the newest sample."""
        for _ in range(1000):
            est = self.source.poll(0.0)
            if est is None:
                return
            self.pending = est
            self.last_est_wall = self.clock.now()
            self.mclock.observe(est.time_usec, self.last_est_wall)

    def run(self, duration_s: float) -> None:
        self.wait_for_vessel()
        gc.collect()
        gc.freeze()  # start-up objects out of the collector's way (link-notes)
        gc.set_threshold(50_000, 20, 1000)
        if self.mode == "realtime":
            self._drain()
        self.begin_mission(duration_s)
        if self.mode == "lockstep":
            self.run_lockstep(duration_s)
        else:
            self.run_realtime(duration_s)

    def run_lockstep(self, duration_s: float) -> None:
        """One step per state sample, at the sample's own stamp; a repeat of
        the state answered is answered again (:meth:`_lockstep_repeat`)."""
        clock = self.clock
        n_steps = int(round(duration_s / self.Ts))
        est = self.pending
        self.first_stamp = self.mission_start_usec if self.mission_start_usec is not None else est.time_usec
        if self.resumed:
            n_steps -= int(round((est.time_usec - self.first_stamp) / 1e6 / self.Ts))
        last_hb = idle_since = clock.now()
        # the navigation filter's next prior, computed while the vessel computes (same bits)
        ahead = getattr(self.core.filter, "predict_ahead", None)
        asm = getattr(self.source, "asm", None)
        seen = 0 if asm is None else asm.stale  # the assembler's repeats taken into account
        step_us = round(self.Ts * 1e6)  # the next state's stamp is this one's plus a period
        k = 0
        while k < n_steps:
            if est is not None:
                if asm is not None:
                    seen = asm.stale  # a repeat in the batch of a new state answers itself
                self.step((est.time_usec - self.first_stamp) / 1e6, est, True, 0.0)
                # while the vessel computes: the filter's next prior and the next step's reference
                if ahead is not None and self.cstate.filt is not None:
                    ahead(self.cstate.filt, *self.cstate.applied)
                self.core.prepare((est.time_usec + step_us - self.first_stamp) / 1e6)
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
            if est is not None and est.time_usec == self._ans_stamp:
                self._refixed()  # the state answered, completed again: a repeat, not a step
                est = None
            if est is not None and (est.pos_time_usec != est.att_time_usec
                                    or (asm is not None and self._fix_missing(est))):
                est = None  # half a state (a frame of its datagram corrupted): the rest comes re-sent
            if est is None:
                if asm is not None and (asm.stale != seen or asm.ahead != self._ahead_seen):
                    seen = self._lockstep_repeat(asm, seen)
                if clock.now() - idle_since > self.hil.lockstep_timeout_s:
                    raise LockstepStall(
                        f"lockstep: vessel silent for {self.hil.lockstep_timeout_s:g} s after {k} steps"
                    )
        if k > 0 and asm is not None and self.stamped:
            self._linger(asm, seen)

    def _refixed(self) -> None:
        """Lockstep: a sample of the stamp just answered (a fix of that stamp come late,
        completing it once more; the assembler already holds a paused vessel's last fix
        sent again as the same fix). It is a repeat: answered again, never a second step
        on one stamp (which ended the run a step early, the vessel left waiting)."""
        if self.stamped:
            self._reanswer()

    def _fix_missing(self, est) -> bool:
        """Lockstep: the sample of a step the vessel sends its fix with (GPS_RAW_INT leads
        every ``ins_rate / gnss_rate``-th step's datagram) taken without that fix (its
        frame lost): stepped on, the filter would miss a fix the clean run fuses."""
        if round(est.time_usec / self._Ts_us) % self._fix_every or not math.isfinite(est.fix_rx_s):
            return False  # no fix due at this step (or none ever: nothing to wait for)
        return round(est.fix_rx_s * 1e3) * 1000 != est.time_usec

    def _lockstep_repeat(self, asm, seen: int) -> int:
        """A poll that brought no new state but a repeated or refused one:
        a repeat of the state answered is answered again (a profile whose
        commands name the state they answer: STAMPED_PROFILES), an older one
        counted and ignored, one beyond the next step alarmed (at most once a
        second). Returns the assembler's repeat count now taken into account."""
        if asm.ahead != self._ahead_seen:
            n = asm.ahead - self._ahead_seen
            self._ahead_seen = asm.ahead
            t = (self._ans_stamp - self.first_stamp) / 1e6 if self._ans_stamp is not None else 0.0
            self._alarm(f"{n} vessel message(s) stamped beyond the next lockstep step (after t = {t:.2f} s) "
                        "refused", t, key="stamp_ahead")
        if asm.stale != seen:
            rep, ans = asm.last_stale_ms * 1000, self._ans_stamp
            if ans is not None and rep == ans:
                if self.stamped:
                    self._reanswer()
            elif ans is not None and rep < ans:
                self.stale_ignored += 1
        return asm.stale

    def _linger(self, asm, seen: int) -> None:
        """After the last answer: until the vessel's next state (it got the
        answer and stepped) or LINGER_S without a repeat, answering repeats."""
        clock = self.clock
        quiet_end = clock.now() + LINGER_S
        while True:
            now = clock.now()
            if now >= quiet_end:
                return
            est = self.source.poll(min(0.05, quiet_end - now))
            if est is not None:
                if est.time_usec != self._ans_stamp:
                    return  # the vessel's next state: it got the last answer
                self._refixed()
                quiet_end = clock.now() + LINGER_S
                continue
            if asm.stale != seen or asm.ahead != self._ahead_seen:
                seen = self._lockstep_repeat(asm, seen)
                quiet_end = clock.now() + LINGER_S

    def run_realtime(self, duration_s: float) -> None:
        """Step k at mission time k * Ts, on the vessel's clock (autopilot/mission_clock.py).

        Step k's deadline is the local time at which the vessel's sample of
        mission time k * Ts arrives (the lower envelope of the delays) plus a
        lead (the recent delays' 80 % quantile beyond it, at most half a
        period); a sample of that instant not there at the deadline is waited
        for 1 ms more (counted in the lateness). So the stamp each step uses
        stays within about a period of its mission time under delay, jitter,
        loss, duplication, reordering and a drift of the two clocks. A
        resumed mission starts at the step of the vessel's time now.
        """
        clock = self.clock
        mc = self.mclock
        Ts = self.Ts
        period = Ts / self.hil.speed_factor
        grace = 0.001
        half_us = Ts * 5e5
        n_end = int(round(duration_s / Ts))
        latest = self.pending
        k0 = 0 if not self.resumed else max(0, math.ceil(mc.mission_now(clock.now()) / Ts - 1e-6))
        last_hb = clock.now()
        k = k0
        # hold-ups: the loop's time not asked for (beyond the waits it asked, in work or in a wait
        # that overslept), the longest gap between two looks at the clock since the last step
        look, asked, held_up = clock.now(), 0.0, 0.0
        while k < n_end:
            t = k * Ts
            target = mc.start_usec + round(t * 1e6)
            while True:  # until the deadline (and, without this instant's sample, its grace), taking samples
                now = clock.now()
                held_up = max(held_up, now - look - asked)
                look, asked = now, 0.0
                if now - last_hb >= 1.0:
                    self._send_heartbeat()
                    last_hb = now
                deadline = mc.deadline(t)
                end = deadline if latest is not None and latest.time_usec >= target - half_us else deadline + grace
                if now >= end:
                    break
                asked = min(deadline - now, 0.005) if now < deadline else end - now
                e = self._wait(asked, t)
                if e is not None:
                    latest = self._take(e, latest, t)
            self._check_refused(t)
            wake = clock.now()
            held_up = max(held_up, wake - look - asked)
            if k + 1 < n_end and held_up >= period and wake >= mc.deadline(t + Ts):
                # held up by a period or more (a loaded machine, the process stopped) and woken past
                # a later step's deadline. A fixed-rate loop does not replay the steps it missed:
                # their commands would all be late, each on the newest sample (a stamp ahead of its
                # step: the filter took the sample for a jump of the whole gap). What came meanwhile
                # is taken, the missed steps coasted (core.coast) and the loop goes on at the step
                # due now. A deadline that moved earlier (the delay's minimum fell) is no hold-up:
                # its steps run, late, as they are
                for _ in range(1000):
                    e = self._wait(0.0, t)
                    if e is None:
                        break
                    latest = self._take(e, latest, t)
                j = min(n_end - 1, math.floor(mc.mission_now(clock.now() - mc.lead) / Ts + 1e-6))
                if j > k:
                    self._skip(t, j - k, held_up * 1e3)
                    look, asked, held_up = clock.now(), 0.0, 0.0
                    k = j
                    continue
            lateness = (wake - deadline) * 1e3
            if lateness > period * 1e3:
                self.overruns += 1
            if latest is not None and latest.pos_rx_s == latest.pos_rx_s:  # each quantity by its own age
                fresh = self.freshness(latest, self.source.now())
            else:
                fresh = (wake - self.last_est_wall) * self.hil.speed_factor <= self.hil.stale_s
            self.step(t, latest, fresh, lateness)
            look, asked, held_up = wake, 0.0, 0.0  # the step's own time counts toward the next one's
            k += 1

    def _take(self, e, latest, t: float):
        """A sample come in: onto the mission clock (refused if stamped ahead of the vessel's
        clock); the newest sample now."""
        mc = self.mclock
        arrival = self.clock.now()
        verdict = mc.observe(e.time_usec, arrival)
        if verdict == "ahead":
            self._alarm(f"state stamped {(e.time_usec - mc.vessel_now_usec(arrival)) / 1e6:.3f} s ahead "
                        f"of the vessel's clock refused at t = {t:.2f} s", t, key="stamp_ahead")
        else:
            latest = e
            self.last_est_wall = arrival
            if verdict == "reset" and self.sup.vessel_restarted():  # its local origin may have moved
                origin_unknown = getattr(self.source, "origin_unknown", None)
                if origin_unknown is not None:
                    origin_unknown()  # its global positions decoded again, to place the frame
                self._alarm(f"vessel restarted: neutral until its local frame is placed again from its fix "
                            f"(t = {t:.2f} s)", t)
        while mc.events:
            self._alarm(f"{mc.events.pop(0)} (t = {t:.2f} s)", t)
        if mc.start_usec != self.mission_start_usec:  # re-anchored: the mission file follows
            self.mission_start_usec = mc.start_usec
            if self.on_mission_start is not None:
                self.on_mission_start(mc.start_usec, True)
        return latest

    @property
    def command_timeout_s(self) -> float:
        """How long the vessel holds the last command (s; inf: for ever): ``hil.watchdog_s`` for
        the contract's vessel, ``can.command_timeout_s`` for CAN actuator nodes, an ArduPilot
        boat's RC_OVERRIDE_TIME once it has answered (-1: for ever; until then, and if it never
        does, ArduPilot's default 3 s)."""
        if self._command_timeout_s is not None:
            return self._command_timeout_s
        v = getattr(self.source, "override_time_s", None)
        return MavlinkStateSource.OVERRIDE_DEFAULT_S if v is None else math.inf if v < 0.0 else v

    def _hold_steps(self, t: float) -> int | None:
        """Of the steps missed from mission time ``t``, how many the vessel still holds the last
        command for (its command timeout from that command; then its neutral); None: all."""
        timeout = self.command_timeout_s
        if self._sent_t == -math.inf:  # before the first command: neutral held
            return 0
        if timeout == math.inf:  # an ArduPilot boat with RC_OVERRIDE_TIME -1: held for ever
            return None
        return max(0, math.ceil((self._sent_t + timeout - t) / self.Ts - 1e-9))

    def _skip(self, t: float, n: int, late_ms: float) -> None:
        """``n`` steps from mission time ``t`` missed: counted, alarmed, coasted (the vessel
        holds the last command sent until its command timeout, then its neutral)."""
        self.overruns += 1
        self.steps_skipped += n
        self.held_up_max_ms = max(self.held_up_max_ms, late_ms)
        held = (0.0, 0.0) if self._ans_thrust is None else (self._ans_thrust, self._ans_steer)
        self.cstate, alarms = self.core.coast(self.cstate, n, *held, hold_steps=self._hold_steps(t))
        for text in alarms:
            self._alarm(f"{text} at t = {t:.2f} s", t)
        self._alarm(f"control loop held up {late_ms:.0f} ms at t = {t:.2f} s: {n} step(s) skipped, not replayed; "
                    f"on at t = {t + n * self.Ts:.2f} s with the newest sample", t, key="overrun")

    def _check_refused(self, t: float) -> None:
        """Alarm on the assembler's refusals of stamps ahead of the vessel's clock."""
        asm = getattr(self.source, "asm", None)
        n = getattr(asm, "ahead", 0)
        if n > self._ahead_seen:
            self._alarm(f"{n - self._ahead_seen} vessel message(s) stamped more than "
                        f"{self.hil.max_stamp_ahead_s:g} s ahead of its clock refused at t = {t:.2f} s",
                        t, key="stamp_ahead")
            self._ahead_seen = n

    def history(self) -> dict[str, np.ndarray]:
        """The rows still held (all of them when no sink was attached: tests)."""
        return AUTOPILOT_ROW.arrays(self.rows)

    def counters(self) -> dict[str, int]:
        return {
            **self.commands.counts(),
            "failsafe_events": self.sup.failsafe_events,
            "recoveries": self.sup.recoveries,
            "tx_commands": self.tx_commands,
            "overruns": self.overruns,
            "steps_skipped": self.steps_skipped,
            "held_up_max_ms": self.held_up_max_ms,
            "held_position_steps": self.held_pos_steps,
            "held_attitude_steps": self.held_att_steps,
            "jump_rejects": self.sup.jump_rejects,
            "jump_refusals": self.sup.jump_refusals,
            "time_rejects": self.sup.time_rejects,
            "alarms_suppressed": self.alarms_suppressed,
            "mission_start_usec": self.mission_start_usec if self.mission_start_usec is not None else -1,
            "stamps_ahead_refused": self.mclock.refused_ahead + getattr(getattr(self.source, "asm", None), "ahead", 0),
            "lockstep_reanswers": self.reanswers,
            "lockstep_stale_ignored": self.stale_ignored,
            "clock_reanchors": self.mclock.reanchors,
            **self.source.counts(),
        }
