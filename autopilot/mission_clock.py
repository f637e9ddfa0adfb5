"""The realtime loop's time base: the vessel's stamps, mapped onto our clock.

Mission time is the vessel's time: a sample stamped ``s`` (the vessel's
``time_usec``) is at mission time ``(s - start_usec) / 1e6``, ``start_usec``
being the stamp of mission t = 0 (the first sample of a fresh mission, or the
one a restarted autopilot recovers: README "Mission clock and restarts").
The realtime loop runs step k at mission time ``k * Ts``, with its deadline
the local time at which the vessel's sample of that instant is there:

    local(s) = offset + s / speed_factor       (offset: lower envelope)
    deadline(t) = local(start_usec + t) + lead

``offset`` is the minimum of (arrival - stamp / speed_factor) over the last
``window_s`` of vessel time: the least-delayed samples, so a constant delay,
jitter, loss, duplication and reordering move it by at most the spread of the
delay's minimum, and a drift of the two clocks (100 ppm: 0.2 ms over 2 s) is
followed as the window slides. ``lead`` is the ``lead_quantile`` of the
recent samples' delay beyond the minimum (bounded to half a period), so that
most steps find the sample of their own instant: the stamp a step uses stays
within about a period of its mission time, whatever the delay.

Vessel clock discontinuities: a sample stamped more than ``ahead_limit_s``
ahead of the vessel's clock as estimated (``too_far_ahead``) is refused,
unless such samples agree among themselves for ``confirm_s`` (the vessel's
clock did jump forward: re-anchored); a stamp more than ``reset_s`` behind the
newest is a vessel restart (re-anchored at once). A re-anchoring keeps the
mission time continuous on our clock (``start_usec`` moves) and is reported in
``events``. A stream that pauses and resumes on the same clock changes
nothing: the mapping holds across the gap.

Pure: no I/O, no clock of its own; arrival times are handed in (seconds of
the loop's clock, not scaled by the speed factor).
"""

from __future__ import annotations

import math
from collections import deque


class MissionClock:
    """Vessel stamps <-> local time, and the mission's anchor (see the module text)."""

    def __init__(self, period_s: float, speed_factor: float = 1.0, *, window_s: float = 2.0,
                 lead_quantile: float = 0.8, min_lead_s: float = 0.0005, ahead_limit_s: float = 0.1,
                 confirm_s: float = 1.0, reset_s: float = 2.0, start_usec: int | None = None) -> None:
        self.Ts = period_s
        self.sf = speed_factor
        self.window_s = window_s
        self.q = lead_quantile
        self.min_lead = min_lead_s / speed_factor
        self.max_lead = 0.5 * period_s / speed_factor
        self.ahead_limit_s = ahead_limit_s
        self.confirm_s = confirm_s
        self.reset_s = reset_s
        self.start_usec = start_usec
        self.offset: float | None = None  # local - stamp/sf of the least-delayed recent sample
        self.lead = self.min_lead
        self.last_stamp: int | None = None
        self.samples = 0
        self.ignored = 0  # not newer than the newest (duplicates, reordered)
        self.refused_ahead = 0
        self.reanchors = 0
        self.events: list[str] = []  # re-anchorings, for the loop to alarm
        self._env: deque = deque()  # (stamp s, d): a monotonic deque, the window's minimum at [0]
        self._recent: deque = deque(maxlen=64)  # recent d values, for the lead
        self._ahead_run: tuple[float, float] | None = None  # (first arrival, its lead ahead) of a run

    # ---------------------------------------------------------------- the mapping
    def local_of(self, stamp_usec: int) -> float:
        """Local time at which a least-delayed sample stamped ``stamp_usec`` arrives."""
        return self.offset + stamp_usec / 1e6 / self.sf

    def deadline(self, t: float) -> float:
        """Local deadline of the step at mission time ``t``."""
        return self.local_of(self.start_usec + round(t * 1e6)) + self.lead

    def vessel_now_usec(self, local_s: float) -> float:
        """The vessel's clock now (the stamp a least-delayed sample arriving now carries)."""
        return (local_s - self.offset) * self.sf * 1e6

    def mission_time(self, stamp_usec: int) -> float:
        return (stamp_usec - self.start_usec) / 1e6

    def mission_now(self, local_s: float) -> float:
        """Mission time of the vessel's clock now (as estimated)."""
        return (self.vessel_now_usec(local_s) - self.start_usec) / 1e6

    # ---------------------------------------------------------------- samples
    def _anchor(self, stamp_usec: int, d: float, keep_mission_at: float | None) -> None:
        if keep_mission_at is not None and self.start_usec is not None:
            self.start_usec = stamp_usec - round(keep_mission_at * 1e6)
        self.offset = d
        self._env.clear()
        self._recent.clear()
        self._ahead_run = None
        self.lead = self.min_lead

    def too_far_ahead(self, stamp_usec: int, arrival_s: float) -> bool:
        """Whether a stamp is beyond ``ahead_limit_s`` of the vessel's clock as
        estimated at its arrival (refuse it). Such stamps that agree among
        themselves for ``confirm_s`` are the vessel's clock jumping forward:
        the mapping is re-anchored (mission time continues) and False returned."""
        if self.offset is None:
            return False
        ahead = (stamp_usec / 1e6 - self.vessel_now_usec(arrival_s) / 1e6)
        if ahead <= self.ahead_limit_s:
            return False
        run = self._ahead_run
        if run is None or abs(ahead - run[1]) > max(self.ahead_limit_s, 0.5 * ahead * 0.1):
            self._ahead_run = (arrival_s, ahead)
            return True
        if (arrival_s - run[0]) * self.sf < self.confirm_s:
            return True
        t_keep = self.mission_now(arrival_s)
        self._anchor(stamp_usec, arrival_s - stamp_usec / 1e6 / self.sf, t_keep)
        self.reanchors += 1
        self.events.append(f"vessel clock jumped {ahead:.3f} s ahead (held {self.confirm_s:g} s): "
                           f"re-anchored, mission time continues at {t_keep:.2f} s")
        return False

    def observe(self, stamp_usec: int, arrival_s: float) -> str:
        """Take a new sample's stamp and local arrival time: "ok", "ignored"
        (not newer than the newest), "ahead" (refused), "reset" (re-anchored
        after a vessel restart)."""
        s = stamp_usec / 1e6 / self.sf
        d = arrival_s - s
        if self.offset is None:
            self._anchor(stamp_usec, d, None)
            if self.start_usec is None:
                self.start_usec = stamp_usec
            verdict = "ok"
        elif self.last_stamp is not None and stamp_usec <= self.last_stamp:
            if (self.last_stamp - stamp_usec) / 1e6 <= self.reset_s:
                self.ignored += 1
                return "ignored"
            t_keep = self.mission_now(arrival_s)
            self._anchor(stamp_usec, d, t_keep)
            self.reanchors += 1
            self.events.append(f"vessel clock went back {(self.last_stamp - stamp_usec) / 1e6:.3f} s (a restart): "
                               f"re-anchored, mission time continues at {t_keep:.2f} s")
            verdict = "reset"
        elif self.too_far_ahead(stamp_usec, arrival_s):
            self.refused_ahead += 1
            return "ahead"
        else:
            verdict = "ok"
        self.last_stamp = stamp_usec
        self.samples += 1
        env = self._env
        while env and env[-1][1] >= d:
            env.pop()
        env.append((s, d))
        horizon = s - self.window_s / self.sf
        while env[0][0] < horizon:
            env.popleft()
        self.offset = env[0][1]
        self._recent.append(d)
        r = sorted(self._recent)
        excess = r[min(len(r) - 1, int(math.ceil(self.q * len(r))) - 1)] - self.offset
        self.lead = min(self.max_lead, max(self.min_lead, excess))
        return verdict
