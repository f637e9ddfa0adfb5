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
* re-acquisition after a jump: the new position is believed once the samples
  have agreed with each other for ``hil.jump_confirm_s`` (a GNSS reset that
  stays, not a burst of bad frames);
* failsafe transitions: entering (an alarm), leaving (the controller state is
  re-initialised; a recovery unless it is the first engagement).

A sample is new when it is another object than the last one handed in (state
sources hand the same object until they assemble a new one).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from drivers.geodesy import LocalTangentPlane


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


_HOLD = Transitions(None, False, False, False)


def dead_reckoning_miss(prev, pxy, est, xy) -> float:
    """Distance between a sample's position and the one predicted from the
    previous sample's velocity (m)."""
    dt = (est.time_usec - prev.time_usec) / 1e6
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
        self.offset: tuple[float, float] | None = None  # vessel local frame -> ours (n, e)
        self.plane: LocalTangentPlane | None = None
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
            if h.origin == "config":
                self.plane = LocalTangentPlane(h.origin_lat_deg, h.origin_lon_deg, h.origin_alt_m)
                n, e, _ = self.plane.geodetic_to_ned(est.lat_deg, est.lon_deg)
            else:
                self.plane = LocalTangentPlane(est.lat_deg, est.lon_deg, h.origin_alt_m)
                n, e = 0.0, 0.0
            off = (n - est.x_m, e - est.y_m)
            if math.hypot(*off) < 0.05:
                off = (0.0, 0.0)  # same origin to within the fix's quantisation (1e-7 deg ~ 1 cm)
            self.offset = off
        return est.x_m + self.offset[0], est.y_m + self.offset[1]

    def _invalid(self, est, xy) -> str | None:
        """Why this new sample cannot be used, or None."""
        if not est.fix_ok:
            return "fix lost"
        if self.last is not None:
            prev, pxy = self.last
            if est.time_usec < prev.time_usec:
                return "time went backwards"
            if self._prev_stamp is not None and (est.time_usec - self._prev_stamp) / 1e6 > self.hil.stale_s:
                # the vessel's clock jumped (or its stream paused) by more than
                # stale_s since the previous sample: dead reckoning from the
                # last good one says nothing about this one, so no jump test
                return None
            miss = dead_reckoning_miss(prev, pxy, est, xy)
            if miss > self.hil.position_gate_m:
                return f"position jump of {miss:.1f} m (gate {self.hil.position_gate_m:g} m)"
        return None

    def _reacquired(self, est, xy) -> bool:
        c = self._jump_track
        if c is not None and dead_reckoning_miss(c[0], c[1], est, xy) <= self.hil.position_gate_m:
            start = c[2]
        else:
            start = est.time_usec
        self._jump_track = (est, xy, start)
        return (est.time_usec - start) / 1e6 >= self.hil.jump_confirm_s

    # ---------------------------------------------------------------- one step
    def _neutral(self, why: str, reacquired: bool = False) -> Decision:
        entered = None
        if not self.failsafe:
            self.failsafe = True
            self.failsafe_events += 1
            entered = why
        self.last_transitions = Transitions(entered, False, False, reacquired)
        return Decision(None, why)

    def decide(self, est, fresh: bool) -> Decision:
        """The decision for one control step on the latest sample ``est``."""
        if not fresh or est is None:
            return self._neutral(f"no fresh state for {self.hil.stale_s:g} s")
        if est is self._last_bad:  # the same invalid sample again: stay neutral
            self.last_transitions = _HOLD
            return Decision(None, "invalid sample held")
        reacquired = False
        if self.last is not None and est is self.last[0]:
            xy = self.last[1]  # no new sample this cycle: hold the last good one
        else:
            xy = self.frame(est)
            why = "no valid fix yet" if xy is None else self._invalid(est, xy)
            self._prev_stamp = est.time_usec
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
            self.last = (est, xy)
        left = recovered = False
        if self.failsafe:
            self.failsafe = False
            left = True
            recovered = self.engaged_once
            self.recoveries += recovered
            self.engaged_once = True
        self.last_transitions = Transitions(None, left, recovered, reacquired)
        return Decision(xy, None)

    def fault(self, why: str) -> Decision:
        """Something downstream (a non-finite command) forces the neutral command."""
        return self._neutral(why)
