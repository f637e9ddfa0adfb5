"""The vessel supervisor: which state samples the controller may act on.

A pure state machine, no I/O and no clock of its own: each control step hands
it the mission time, the latest sample (or None) and whether that sample is
fresh, and it answers with a ``Decision``: control from this position, or send
the neutral command, and why. What it watches:

* staleness: no fresh sample for ``hil.stale_s`` -> failsafe;
* the origin: our local frame comes from the config's origin or the first fix;
  the vessel's LOCAL_POSITION_NED origin is offset once against it (from the
  fix's GLOBAL_POSITION_INT), to within the fix's quantisation;
* validity of each new sample: fix lost, stamps going backwards, a position
  jump beyond ``hil.position_gate_m`` from the dead-reckoned previous sample;
* re-acquisition after a jump: the new position is believed only when (1) the
  jump came after a GNSS outage (fix lost since the last good sample: the
  INS drifted, the fix snaps it back), (2) the jumped samples have agreed
  with each other for ``hil.jump_confirm_s`` (it stays, not a burst of bad
  frames) and (3) their own motion over that window agrees with the
  velocity they report (within a quarter of the gate). A jump with the fix
  held throughout (a spoofed or faulty position: +100 m that moves with
  the ship) is never re-acquired: the failsafe holds, alarmed when the
  window is over and every 5 s (``Transitions.refused``); so are jumped
  positions that move against their velocity. The navigation filter gates
  its own innovations besides (autopilot/navfilter.py);
* the vessel: no command while it would not act on one (disarmed, a mode
  that ignores MANUAL_CONTROL, HEARTBEAT lost: ``VesselWatch`` below);
* failsafe transitions: entering (an alarm), leaving (the controller state is
  re-initialised; a recovery unless it is the first engagement).

Below the supervisor, the other pure parts of the vessel link: what the
vessel's HEARTBEAT says (``VesselWatch``), the measured rates of the streams
the autopilot needs (``StreamMonitor``), COMMAND_LONGs waiting for their
COMMAND_ACK (``CommandQueue``). All run on the loop's clock handed in.

A sample is new when it is another object than the last one handed in (state
sources hand the same object until they assemble a new one).
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

from drivers.geodesy import LocalTangentPlane
from drivers.mav import mavlink2
from drivers.mavlink_codec import STREAM_OF_MESSAGE, STREAM_PARAM, rover_mode_name


class Decision(NamedTuple):
    """``xy`` is our frame's position (m) to control from, or None for the
    neutral command; ``why`` the reason when neutral (None when controlling)."""

    xy: tuple[float, float] | None
    why: str | None


class Transitions(NamedTuple):
    entered: str | None  # failsafe entered this step, and why
    left: bool  # control (re)engaged this step
    recovered: bool  # ... after a failsafe, not the first engagement
    reacquired: bool  # a jump's new position believed this step
    refused: str | None = None  # a held jump not re-acquired, and why (alarm it)


_HOLD = Transitions(None, False, False, False)
REFUSAL_REPEAT_S = 5.0  # a refused jump is alarmed again this often (vessel time)

# the local frame's offset is set once, from a global and a local position of the same
# instant: within FRAME_PAIR_S (ArduPilot sends both in its POSITION stream, a millisecond
# or two apart) if such a pair comes within FRAME_PAIR_WAIT_S of the first one seen, else
# at most MAX_FRAME_PAIR_S apart; the residual carried by the velocity. Two samples of
# different instants carry different position noise: with standalone GNSS a pair 0.2 s
# apart put the frame 1.4 m off for the whole run
FRAME_PAIR_S = 0.005
FRAME_PAIR_WAIT_S = 2.0
MAX_FRAME_PAIR_S = 0.25


def _pos_stamp(est) -> int:
    """The stamp of a sample's position (its own stamp for a hand-made sample)."""
    p = getattr(est, "pos_time_usec", None)
    return est.time_usec if p is None else p


def dead_reckoning_miss(prev, pxy, est, xy) -> float:
    """Distance between a sample's position and the one predicted from the
    previous sample's velocity (m), over the time between their position stamps."""
    dt = (_pos_stamp(est) - _pos_stamp(prev)) / 1e6
    c, s = math.cos(prev.psi_rad), math.sin(prev.psi_rad)
    vx = prev.u_m_s * c - prev.v_m_s * s
    vy = prev.u_m_s * s + prev.v_m_s * c
    return math.hypot(xy[0] - pxy[0] - vx * dt, xy[1] - pxy[1] - vy * dt)


class VesselSupervisor:
    """Failsafe and sample supervision of one run (see the module text)."""

    def __init__(self, hil) -> None:
        self.hil = hil
        self.failsafe = True
        self.engaged_once = False
        self.failsafe_events = 0
        self.recoveries = 0
        self.jump_rejects = 0
        self.jump_refusals = 0  # held jumps not re-acquired (no outage before them, or moving wrong)
        self.time_rejects = 0  # samples whose stamp went backwards
        self._outage = False  # the fix was lost since the last good sample
        self._refused: str | None = None  # this step's refusal text
        self._refused_at: int | None = None  # stamp of the last refusal alarm
        self.offset: tuple[float, float] | None = None  # vessel local frame -> ours (n, e)
        self._frame_since_us: int | None = None  # stamp of the first sample that could set it
        self.plane: LocalTangentPlane | None = None
        # called once the frame is known, with (offset, plane origin (lat, lon, alt)): the app
        # keeps them in the mission file, so a restarted autopilot resumes the same frame
        self.on_frame = None
        self._replaced: tuple[float, float] | None = None  # the offset before a vessel restart
        self.notes: list[str] = []  # what the frame's placing has to say (the loop reports them)
        self.last: tuple | None = None  # (last good sample, its xy)
        self._last_bad = None
        self._prev_stamp: int | None = None  # stamp of the previous new sample, valid or not
        self._jump_track = None  # (last sample, its xy, stamp the agreeing run began) after a jump
        self.last_transitions = _HOLD

    # ---------------------------------------------------------------- frame
    def frame(self, est) -> tuple[float, float] | None:
        """Our local frame's (x, y) of a sample; None until the origin is known."""
        if self.offset is None:
            if not est.fix_ok or est.lat_deg is None:
                return None
            h = self.hil
            if self._replaced is not None:  # placed again after a vessel restart: in the mission's plane
                n, e, _ = self.plane.geodetic_to_ned(est.lat_deg, est.lon_deg)
            elif h.origin == "config":
                self.plane = LocalTangentPlane(h.origin_lat_deg, h.origin_lon_deg, h.origin_alt_m)
                n, e, _ = self.plane.geodetic_to_ned(est.lat_deg, est.lon_deg)
            else:
                self.plane = LocalTangentPlane(est.lat_deg, est.lon_deg, h.origin_alt_m)
                n, e = 0.0, 0.0
            # the global position and the local one need not be of the same instant (ArduPilot
            # stamps each message when it sends it, and the fix may be a stream of its own at
            # 1 Hz): carry the local position to the global one's time with the velocity, or
            # wait for a pair closer in time (an offset off by 0.2 s is 2 m at 10 m/s, for ever)
            if est.global_time_usec is not None:
                dt = (est.global_time_usec - est.pos_stamp_usec) / 1e6
            elif math.isfinite(est.fix_rx_s) and math.isfinite(est.pos_rx_s):
                dt = est.fix_rx_s - est.pos_rx_s
            else:
                dt = 0.0
            if self._frame_since_us is None:
                self._frame_since_us = est.pos_stamp_usec
            waited_s = (est.pos_stamp_usec - self._frame_since_us) / 1e6
            if abs(dt) > (FRAME_PAIR_S if waited_s < FRAME_PAIR_WAIT_S else MAX_FRAME_PAIR_S):
                return None
            c, s = math.cos(est.psi_rad), math.sin(est.psi_rad)
            vn, ve = est.u_m_s * c - est.v_m_s * s, est.u_m_s * s + est.v_m_s * c
            off = (n - (est.x_m + vn * dt), e - (est.y_m + ve * dt))
            if math.hypot(*off) < 0.05:
                off = (0.0, 0.0)  # same origin to within the fix's quantisation (1e-7 deg ~ 1 cm)
            old, self._replaced = self._replaced, None
            if old is not None:
                moved = math.hypot(off[0] - old[0], off[1] - old[1])
                if moved < 0.5:  # the same origin, to within the pairing of its fix and local position
                    off = old
                self.notes.append(f"vessel's local frame placed again from its fix after its restart: its origin "
                                  f"moved {moved:.1f} m" if moved >= 0.5 else
                                  "vessel's local frame checked against its fix after its restart: the same origin")
            self.offset = off
            if self.on_frame is not None:
                p = self.plane
                self.on_frame(off, (p.lat0_deg, p.lon0_deg, p.alt0_m))
        return est.x_m + self.offset[0], est.y_m + self.offset[1]

    def vessel_restarted(self) -> bool:
        """The vessel restarted (its clock went back). ArduPilot sets its EKF origin at the
        first fix after it boots, so the origin of the local positions it now sends may be
        anywhere it rebooted: kept, the offset taken at the start put the ship where it is
        not (90 m off for a boat rebooted 90 m away) and the loop steered on that, with no
        alarm. The offset to our frame is derived again, from its next fix paired with its
        local position, in the mission's plane; neutral until then. True if a frame was set."""
        if self.offset is None or self.plane is None:
            return False
        self._replaced, self.offset, self._frame_since_us = self.offset, None, None
        self.last = self._jump_track = None
        return True

    def resume_frame(self, offset: tuple[float, float], origin: tuple[float, float, float]) -> None:
        """Take the frame of the mission resumed (its offset and plane origin), not one
        derived again from the fix now: far from the origin the vessel's flat local frame
        and our tangent plane part (d^3 / 2R^2: 1.4 m at 48 km, 13 m at 100 km), and a
        restart there re-derived an offset off by that much (the lockstep soak)."""
        self.plane = LocalTangentPlane(*origin)
        self.offset = (float(offset[0]), float(offset[1]))

    def _invalid(self, est, xy) -> str | None:
        """Why this new sample cannot be used, or None."""
        if not est.fix_ok:
            return "fix lost"
        if self.last is not None:
            prev, pxy = self.last
            if est.time_usec < prev.time_usec:
                return "time went backwards"
            if self._prev_stamp is not None and (_pos_stamp(est) - self._prev_stamp) / 1e6 > self.hil.stale_s:
                # the vessel's clock jumped (or its stream paused) by more than
                # stale_s since the previous sample: dead reckoning from the
                # last good one says nothing about this one, so no jump test
                return None
            miss = dead_reckoning_miss(prev, pxy, est, xy)
            if miss > self.hil.position_gate_m:
                return f"position jump of {miss:.1f} m (gate {self.hil.position_gate_m:g} m)"
        return None

    def _reacquired(self, est, xy) -> bool:
        """Whether a jumped sample's track is to be believed now (see the module text)."""
        c = self._jump_track
        gate = self.hil.position_gate_m
        if c is not None and dead_reckoning_miss(c[0], c[1], est, xy) <= gate:
            prev, pxy, start, sxy, pred, after_outage = c
            dt = (_pos_stamp(est) - _pos_stamp(prev)) / 1e6
            cs, sn = math.cos(prev.psi_rad), math.sin(prev.psi_rad)
            pred = (pred[0] + (prev.u_m_s * cs - prev.v_m_s * sn) * dt,
                    pred[1] + (prev.u_m_s * sn + prev.v_m_s * cs) * dt)
        else:
            start, sxy, pred, after_outage = _pos_stamp(est), xy, (0.0, 0.0), self._outage
        self._jump_track = (est, xy, start, sxy, pred, after_outage)
        held_s = (_pos_stamp(est) - start) / 1e6
        if held_s < self.hil.jump_confirm_s:
            return False
        miss = math.hypot(xy[0] - sxy[0] - pred[0], xy[1] - sxy[1] - pred[1])
        if after_outage and miss <= gate / 4:
            return True
        if not after_outage:
            why = (f"position jump held {held_s:.1f} s not re-acquired: the fix held throughout "
                   "(no GNSS outage before it), so it is taken for a spoofed or faulty position")
        else:
            why = (f"position jump held {held_s:.1f} s not re-acquired: the jumped positions moved "
                   f"{miss:.1f} m against their own velocity (tolerance {gate / 4:g} m)")
        stamp = _pos_stamp(est)
        if self._refused_at is None or (stamp - self._refused_at) / 1e6 >= REFUSAL_REPEAT_S:
            self._refused_at = stamp
            self._refused = why
            self.jump_refusals += 1
        return False

    # ---------------------------------------------------------------- one step
    def _neutral(self, why: str, reacquired: bool = False) -> Decision:
        entered = None
        if not self.failsafe:
            self.failsafe = True
            self.failsafe_events += 1
            entered = why
        self.last_transitions = Transitions(entered, False, False, reacquired, self._refused)
        self._refused = None
        return Decision(None, why)

    def decide(self, est, fresh: bool | str, vessel: str | None = None) -> Decision:
        """The decision for one control step on the latest sample ``est``.

        ``fresh``: True, or False / a text naming what is stale (the state is
        then not used); ``vessel``: why the vessel would not act on a command
        (VesselWatch.why_not), None when it takes them. Samples are checked
        and tracked while the vessel does not take commands, so that control
        engages from a known position once it does.
        """
        if fresh is not True or est is None:
            why = fresh if isinstance(fresh, str) and fresh else f"no fresh state for {self.hil.stale_s:g} s"
            return self._neutral(why)
        if est is self._last_bad:  # the same invalid sample again: stay neutral
            self.last_transitions = _HOLD
            return Decision(None, "invalid sample held")
        reacquired = False
        if self.last is not None and est is self.last[0]:
            xy = self.last[1]  # no new sample this cycle: hold the last good one
        else:
            xy = self.frame(est)
            why = "no valid fix yet" if xy is None else self._invalid(est, xy)
            self._prev_stamp = _pos_stamp(est)
            if why == "fix lost":
                self._outage = True
            elif why == "time went backwards":
                self.time_rejects += 1
            if why is not None and "jump" in why:
                self.jump_rejects += 1
                if self._reacquired(est, xy):
                    reacquired = True
                    why = None
            if why is not None:
                self._last_bad = est
                if xy is not None and "jump" not in why:
                    self.last = (est, xy)
                return self._neutral(why)
            self._jump_track = None
            self._refused_at = None
            self._outage = False
            self.last = (est, xy)
        if vessel is not None:
            return self._neutral(vessel, reacquired)
        left = recovered = False
        if self.failsafe:
            self.failsafe = False
            left = True
            recovered = self.engaged_once
            self.recoveries += recovered
            self.engaged_once = True
        # the usual step's two NamedTuples without their generated __new__ (a Python call each)
        self.last_transitions = tuple.__new__(Transitions, (None, left, recovered, reacquired, None))
        return tuple.__new__(Decision, (xy, None))

    def fault(self, why: str) -> Decision:
        """Something downstream (a non-finite command) forces the neutral command."""
        return self._neutral(why)


# ---------------------------------------------------------------- the vessel's state and streams
def _pilot_modes() -> dict[int, str]:
    """Rover's modes that drive from pilot input (MANUAL_CONTROL): MANUAL, ACRO, STEERING."""
    return {n: rover_mode_name(n) for n in (0, 1, 3)}


class VesselWatch:
    """What the vessel's HEARTBEAT says and whether it will act on our commands.

    Pure: ``heartbeat(t, hb)`` with each decoded HEARTBEAT (drivers.mavlink_codec.
    decode_heartbeat), ``why_not(t)`` before each command. Thrust is allowed
    only once a HEARTBEAT of the vessel (its system and component) has shown
    MAV_MODE_FLAG_SAFETY_ARMED and, with the ``ardupilot`` command profile, a
    Rover mode that takes MANUAL_CONTROL (MANUAL, ACRO, STEERING). A vessel
    whose last HEARTBEAT is older than ``timeout_s`` is in an unknown state.
    ``t`` is the loop's clock (seconds); None for a HEARTBEAT that came before
    the clock was known (lockstep's first): it is dated by the next question.
    """

    BOAT_TYPES = frozenset({mavlink2.MAV_TYPE_SURFACE_BOAT, mavlink2.MAV_TYPE_GROUND_ROVER})

    def __init__(self, system: int, component: int, command_profile: str, timeout_s: float = 3.0) -> None:
        self.system = system
        self.component = component
        self.profile = command_profile
        self.timeout_s = timeout_s
        self.last = None  # the last HEARTBEAT of the vessel
        self.t_last: float | None = None
        self.seen = 0
        self.others = 0  # HEARTBEATs of other systems or components

    def heartbeat(self, t: float | None, hb) -> str | None:
        """Take one HEARTBEAT; returns a line when the armed state or mode changed."""
        if hb.system != self.system or hb.component != self.component:
            self.others += 1
            return None
        prev, self.last, self.t_last = self.last, hb, t
        self.seen += 1
        if prev is None or prev.armed != hb.armed or prev.custom_mode != hb.custom_mode:
            return f"vessel {self.describe()}"
        return None

    def mode_name(self) -> str:
        hb = self.last
        if hb is None:
            return "unknown"
        if hb.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA or self.profile == "ardupilot":
            return rover_mode_name(hb.custom_mode)
        return f"custom mode {hb.custom_mode}"

    def describe(self) -> str:
        hb = self.last
        if hb is None:
            return "not seen"
        arm = "armed" if hb.armed else "disarmed"
        return f"{arm}, {self.mode_name()} ({hb.autopilot_name} {hb.type_name})"

    def wrong_type(self) -> str | None:
        """Why the vessel is not one this autopilot can drive, or None."""
        hb = self.last
        if hb is None or hb.mav_type in self.BOAT_TYPES:
            return None
        return (f"vessel system {self.system} is a {hb.type_name} ({hb.autopilot_name}), not a boat "
                f"(SURFACE_BOAT or GROUND_ROVER): check --connect and hil.vessel_system_id")

    def profile_mismatch(self) -> str | None:
        """Why the vessel will not act on this command profile's messages, or None: an
        ArduPilot vessel (its HEARTBEAT's autopilot) with the hil profile. ArduPilot drives
        from MANUAL_CONTROL only and ignores HIL_ACTUATOR_CONTROLS: a mission moves nothing."""
        hb = self.last
        if hb is None or self.profile != "hil" or hb.autopilot != mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
            return None
        return (f"vessel system {self.system} is ArduPilot, which drives from MANUAL_CONTROL and ignores the "
                "hil command profile's HIL_ACTUATOR_CONTROLS: use the ardupilot profile "
                "(hil.command_profile, --profile ardupilot)")

    def why_not(self, t: float) -> str | None:
        """Why thrust must not be sent now (None: the vessel takes it)."""
        hb = self.last
        if hb is None:
            return "no vessel HEARTBEAT yet"
        if self.t_last is None:
            self.t_last = t
        if t - self.t_last > self.timeout_s:
            return f"no vessel HEARTBEAT for {t - self.t_last:.1f} s: armed state unknown"
        wrong = self.wrong_type()
        if wrong is not None:
            return wrong
        if not hb.armed:
            return "vessel disarmed"
        if self.profile == "ardupilot" and hb.custom_mode not in _pilot_modes():
            return f"vessel in {self.mode_name()}: it ignores MANUAL_CONTROL"
        return None

    def armed_value(self) -> float:
        """1/0, NaN while unknown (for the rows)."""
        return math.nan if self.last is None else float(self.last.armed)

    def mode_value(self) -> float:
        return math.nan if self.last is None else float(self.last.custom_mode)


def stream_hint(name: str) -> str:
    """Where a message's rate is set on ArduPilot (the SRn_/MAVn_ stream parameter)."""
    stream = STREAM_PARAM.get(STREAM_OF_MESSAGE.get(name))
    hint = f"SRn_{stream} (MAVn_{stream} in 4.7+) or " if stream else ""
    return f"{hint}MAV_CMD_SET_MESSAGE_INTERVAL"


class StreamMonitor:
    """Measured rates of the messages the autopilot needs, against what it needs.

    Pure: ``arrival(name, t)`` per message, ``check(t)`` now and then, on the
    loop's clock. A stream is slow below ``slow_fraction`` of its needed rate
    over the last ``window_s``; nothing is judged before ``start(t)`` (the
    requests answered) plus ``settle_s`` (a vessel applies a new interval from
    its next message) plus a window. ``check`` returns the changes: (key,
    text, is_alarm).
    """

    OUTAGE_S = 0.3  # a silence this long in a faster stream is an outage, not its rate
    STOPPED_S = 1.0  # a stream that came at its rate and is silent this long has stopped

    def __init__(self, needed: dict[str, float], window_s: float = 2.0, slow_fraction: float = 0.7,
                 settle_s: float = 1.0) -> None:
        self.needed = dict(needed)
        self.window_s = window_s
        self.settle_s = settle_s
        self.slow_fraction = slow_fraction
        self._times: dict[str, deque] = {n: deque() for n in needed}
        self._last: dict[str, float] = {}
        self._came: dict[str, bool] = {}
        self._bad: dict[str, bool] = {}
        self.t_start: float | None = None

    def start(self, t: float) -> None:
        self.t_start = t

    def arrival(self, name: str, t: float) -> None:
        q = self._times.get(name)
        if q is not None:
            q.append(t)
            self._last[name] = t
            while q and q[0] <= t - self.window_s:
                q.popleft()

    def rate(self, name: str, t: float) -> float:
        """Arrivals per second over the last window (Hz)."""
        q = self._times.get(name)
        if not q:
            return 0.0
        return sum(1 for a in q if a > t - self.window_s) / self.window_s

    def judged_rate(self, name: str, t: float) -> float:
        """The rate the stream is set to, as :meth:`rate` but without the window's longest
        silence when that is an outage rather than the stream's spacing (at least
        ``OUTAGE_S`` and five times the median spacing of its arrivals in the window): a
        1 s outage of a 50 Hz stream is not a 25 Hz setting (its advice, SRn_*, was wrong);
        a stream set to 1 Hz is still 1 Hz."""
        lo = t - self.window_s
        q = [a for a in self._times.get(name, ()) if lo < a <= t]
        if not q:
            return 0.0
        # (the arrivals kept are the newest's window, and the newest is never after t: q is
        # every arrival in (lo, t], and the silence before its first counts from lo)
        lead = q[0] - lo
        spacing = sorted(b - a for a, b in zip(q, q[1:]))
        gap = max(spacing[-1] if spacing else 0.0, t - q[-1], lead)
        if (len(spacing) >= 2 and gap >= max(self.OUTAGE_S, 5.0 * spacing[len(spacing) // 2])
                and self.window_s - gap > self.OUTAGE_S):
            return len(q) / (self.window_s - gap)
        return len(q) / self.window_s

    def age(self, name: str, t: float) -> float:
        """Seconds since the last arrival (inf: never)."""
        a = self._last.get(name)
        return math.inf if a is None else t - a

    def check(self, t: float) -> list[tuple[str, str, bool]]:
        if self.t_start is None or t - self.t_start < self.window_s + self.settle_s:
            return []
        out = []
        for name, need in self.needed.items():
            came = self._came.get(name, False)  # judged at its rate when it last came: not set slow
            # a stream that came at its rate and has been silent STOPPED_S: stopped, not slow
            got = 0.0 if came and self.age(name, t) >= self.STOPPED_S else self.judged_rate(name, t)
            bad = got < self.slow_fraction * need
            if not bad or got > 0.0:
                self._came[name] = not bad
            if bad == self._bad.get(name, False):
                continue
            self._bad[name] = bad
            if not bad:
                out.append((f"stream:{name}", f"{name} at {got:.1f} Hz again (needs {need:g} Hz)", False))
            elif got == 0.0 and came:
                out.append((f"stream:{name}", f"no {name} for {self.age(name, t):.1f} s, after it came at its "
                            "rate: the vessel or the link stopped", True))
            elif got == 0.0:
                out.append((f"stream:{name}", f"no {name} for {min(self.age(name, t), t - self.t_start):.1f} s "
                            f"(needs {need:g} Hz): set {stream_hint(name)}", True))
            else:
                out.append((f"stream:{name}", f"{name} at {got:.1f} Hz, needs {need:g} Hz: "
                            f"set {stream_hint(name)}", True))
        return out

    def slow(self) -> list[str]:
        return [n for n, b in self._bad.items() if b]


class CommandQueue:
    """COMMAND_LONGs one at a time, each answered by a COMMAND_ACK (matched by
    command id) or given up after ``timeout_s`` (MAV_RESULT_IN_PROGRESS
    extends the wait). Pure: the caller sends what ``poll`` hands it.

        q.add("SET_MESSAGE_INTERVAL ATTITUDE", 511, payload)
        for item, result in q.finished(t): ...   # answered (result) or timed out (None)
        item = q.next(t)                         # send it now (None: wait)
        q.ack(t, command, result)
    """

    class Item(NamedTuple):
        label: str
        command: int
        payload: object

    def __init__(self, timeout_s: float = 1.0) -> None:
        self.timeout_s = timeout_s
        self._queue: deque = deque()
        self._flight: CommandQueue.Item | None = None
        self._deadline = math.inf
        self._done: list = []

    def add(self, label: str, command: int, payload: object = None) -> None:
        self._queue.append(CommandQueue.Item(label, command, payload))

    def clear(self) -> list:
        """Drop what has not been sent yet; returns it."""
        out = list(self._queue)
        self._queue.clear()
        return out

    @property
    def idle(self) -> bool:
        return self._flight is None and not self._queue

    def ack(self, t: float, command: int, result: int) -> bool:
        f = self._flight
        if f is None or command != f.command:
            return False
        if result == mavlink2.MAV_RESULT_IN_PROGRESS:
            self._deadline = t + self.timeout_s
            return True
        self._done.append((f, result))
        self._flight = None
        return True

    def finished(self, t: float) -> list:
        """The commands answered or timed out since the last call: [(item, result or None)]."""
        if self._flight is not None and t >= self._deadline:
            self._done.append((self._flight, None))
            self._flight = None
        done, self._done = self._done, []
        return done

    def next(self, t: float):
        """The command to send now (None: one is in flight, or none is queued)."""
        if self._flight is not None or not self._queue:
            return None
        self._flight = self._queue.popleft()
        self._deadline = t + self.timeout_s
        return self._flight
