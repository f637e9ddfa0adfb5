"""A progress line for long runs, on stderr.

    paper_line nftsmc lockstep: 42.0 / 150 s sim (28%), 11.3x real time, ETA 10 s

Nothing is printed for a run that ends within ``delay_s`` of wall time (a short
offline run stays silent). On a terminal one line is rewritten in place
(carriage return) at most every ``interval_s``; otherwise (a log file, a pipe,
CI) a plain line is printed each time another tenth of the run is done, at most
every ``interval_s``. :meth:`Progress.done` ends the line. Callers report the
simulated time reached; the class measures the wall time itself, on an
injected clock so tests run without waiting. While running, the speed (and the
ETA) is measured from the first report on, so a bridge's process start-up does
not slow the estimate; the final line gives the end-to-end speed.

A batch (``shiphil paper``) is one :class:`Progress` over the sum of its runs'
durations; :meth:`Progress.stage` gives each run a view that adds its offset
and names it.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

DELAY_S = 3.0  # silent before this much wall time: short runs print nothing
INTERVAL_S = 2.0  # at most one update this often


def _fmt_s(s: float) -> str:
    if s >= 3600:
        return f"{s / 3600:.1f} h"
    if s >= 90:
        return f"{s / 60:.1f} min"
    return f"{s:.0f} s"


class Progress:
    """Simulated time against the wall clock, written to ``stream``.

    ``total_s`` is the simulated time the run (or batch) will reach; ``label``
    leads the line. ``tty`` overrides ``stream.isatty()``.
    """

    def __init__(
        self,
        total_s: float,
        label: str = "",
        stream: TextIO | None = None,
        *,
        delay_s: float = DELAY_S,
        interval_s: float = INTERVAL_S,
        clock: Callable[[], float] = time.monotonic,
        tty: bool | None = None,
    ) -> None:
        self.total_s = max(float(total_s), 1e-9)
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.delay_s = delay_s
        self.interval_s = interval_s
        self.clock = clock
        if tty is None:
            try:
                tty = bool(self.stream.isatty())
            except (AttributeError, ValueError):
                tty = False
        self.tty = tty
        self.t0 = clock()
        self.sim_s = 0.0
        self.detail = ""
        self._last_print = None  # wall time of the last line
        self._last_sim = None  # sim time of the last line
        self._base = None  # (wall, sim) of the first report
        self._last_tenth = 0
        self._width = 0  # of the line on the terminal, to blank what is left of a longer one
        self._open = False  # a terminal line without its newline yet
        self.lines: list[str] = []  # everything printed (tests, and the final line)

    # -- what the callers use --

    def update(self, sim_s: float, detail: str | None = None) -> None:
        """The run has reached ``sim_s`` of simulated time."""
        self.sim_s = min(max(float(sim_s), 0.0), self.total_s)
        if detail is not None:
            self.detail = detail
        now = self.clock()
        if self._base is None:  # the speed is measured from the first report on: start-up excluded
            self._base = (now, self.sim_s)
        if now - self.t0 < self.delay_s:
            return
        if self._last_print is not None and now - self._last_print < self.interval_s:
            return
        if self.tty:
            self._emit(now)
        else:
            tenth = int(10 * self.sim_s / self.total_s)
            if tenth > self._last_tenth:
                self._last_tenth = tenth
                self._emit(now)

    def done(self) -> None:
        """End the line: on a terminal the final state; a plain line only if
        earlier lines were printed."""
        now = self.clock()
        if self._last_print is None:
            return  # a short run: nothing was printed, nothing to finish
        if self.sim_s != self._last_sim:  # the state at the end, unless that line is up already
            self._emit(now)
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False

    def stage(self, offset_s: float, detail: str) -> "Stage":
        """A view for one run of a batch: its times are offset by ``offset_s``."""
        return Stage(self, offset_s, detail)

    # -- the line --

    def text(self, now: float | None = None) -> str:
        now = self.clock() if now is None else now
        wall = max(now - self.t0, 1e-9)
        speed = self.sim_s / wall  # end to end, start-up included
        if self._base is not None and self.sim_s < self.total_s:
            w0, s0 = self._base
            if now - w0 >= 0.5 and self.sim_s > s0:  # the pace now, for the ETA
                speed = (self.sim_s - s0) / (now - w0)
        frac = self.sim_s / self.total_s
        head = f"{self.label}: " if self.label else ""
        if self.detail:
            head += f"{self.detail}: "
        line = f"{head}{self.sim_s:.1f} / {self.total_s:g} s sim ({100 * frac:.0f}%)"
        if self.sim_s >= self.total_s:
            line += f", {speed:.3g}x real time, done in {_fmt_s(wall)}"
        elif self.sim_s > 0:
            eta = (self.total_s - self.sim_s) / speed
            line += f", {speed:.3g}x real time, ETA {_fmt_s(eta)}"
        else:
            line += f", {_fmt_s(wall)} elapsed"
        return line

    def _emit(self, now: float) -> None:
        line = self.text(now)
        self.lines.append(line)
        self._last_print = now
        self._last_sim = self.sim_s
        if self.tty:
            pad = max(0, self._width - len(line))
            self.stream.write("\r" + line + " " * pad)
            self._width = len(line)
            self._open = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


class Stage:
    """One run of a batch, reporting into the batch's :class:`Progress`."""

    def __init__(self, parent: Progress, offset_s: float, detail: str) -> None:
        self.parent, self.offset_s, self.detail = parent, offset_s, detail

    def update(self, sim_s: float, detail: str | None = None) -> None:
        self.parent.update(self.offset_s + sim_s, self.detail)

    def done(self) -> None:
        pass  # the batch ends the line


def make(progress, total_s: float, label: str):
    """``progress`` as the runners take it: False/None (silent), True (a line on
    stderr with this label), or a :class:`Progress`/:class:`Stage` to report into."""
    if progress is True:
        return Progress(total_s, label)
    return progress or None
