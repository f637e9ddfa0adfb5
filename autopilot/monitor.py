"""Tracking alarms, pure: an error that keeps growing.

IMO MSC.74(69) asks a track controller for a cross-track alarm; the failure a
trajectory tracker must never hide is an error that grows while the
controller believes it is working (a ship backing away from its path, a
current it cannot beat, a reference it cannot follow). The monitor samples
the position error once a second; when the error is outside the band and has
grown by more than ``growth_m`` over the last ``window_s`` without falling
back by more than a tenth of that on the way, it raises one alarm. It is
re-armed once the error has fallen back by ``growth_m`` from its peak.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple


class MonitorState(NamedTuple):
    samples: tuple = ()  # (t, e) once a second, the newest last
    alarmed: bool = False
    peak_m: float = 0.0


@dataclass(frozen=True, slots=True)
class ErrorGrowthMonitor:
    window_s: float
    growth_m: float
    band_m: float

    def initial(self) -> MonitorState:
        return MonitorState()

    def step(self, st: MonitorState, t: float, e: float) -> tuple[MonitorState, str | None]:
        """The new state and an alarm text, or None."""
        samples = st.samples
        if samples and t - samples[-1][0] < 1.0:
            peak = max(st.peak_m, e) if st.alarmed else st.peak_m
            return st._replace(peak_m=peak), None
        n = int(self.window_s) + 1
        samples = (samples + ((t, e),))[-n:]
        alarmed, peak = st.alarmed, max(st.peak_m, e)
        if alarmed:
            if e < peak - self.growth_m:
                alarmed, peak = False, e
            return MonitorState(samples, alarmed, peak), None
        t0, e0 = samples[0]
        if t - t0 < self.window_s - 1e-9 or e <= self.band_m or e - e0 <= self.growth_m:
            return MonitorState(samples, False, e), None
        tol = 0.1 * self.growth_m
        running = e0
        for _, ek in samples[1:]:
            if ek < running - tol:
                return MonitorState(samples, False, e), None
            running = max(running, ek)
        text = (
            f"tracking error growing: {e0:.1f} -> {e:.1f} m over {t - t0:.0f} s "
            f"(band {self.band_m:g} m)"
        )
        return MonitorState(samples, True, e), text
