"""Rerun recordings of runs: buffered, batched, readable later.

One recording per run: the same ``recording_id`` in every process, one .rrd
per process (never two processes on one file), merged by ``rerun rrd merge``
when ``shiphil run`` ends. The control loop never calls ``rr.log`` per
signal: it appends one row per step to an in-memory buffer (:meth:`Recorder.row`);
a writer thread drains the buffer every ``flush_s`` with ``send_columns``
(about 0.1 us per sample instead of 30-40 us per ``rr.log``, link-notes).

Timelines: ``sim_time`` (a duration, s: the vessel's state stamp) and
``wall_time`` (a timestamp). Entities (scalars unless noted)::

    /truth/{x,y,psi,u,v,r}            ground truth (emulator, offline)
    /truth/disturbance/{w_u,w_v,w_r}  environmental loads
    /actuators/{tau_u,tau_r}          force and moment actually applied
    /actuators/demand/{thrust,steer}  actuator demand received (-1..1 or SI)
    /actuators/watchdog               1 while the vessel's watchdog holds neutral
    /sensors/{x,y,psi,u,v,r}          sensor outputs as sent (with their noise)
    /estimate/{x,y,psi,u,v,r}         the autopilot's state (after its filter)
    /reference/{x_d,y_d,dx_d,dy_d}    reference and its velocity
    /errors/{x_e,y_e,u_e,v_e}         position and velocity errors
    /control/mission_time             the controller's time (s)
    /control/virtual/{alpha_u,alpha_v}
    /control/surge/{s1,branch}        surface and switch branch (0 power, 1 k1/k2)
    /control/yaw/{s2,branch,guard,F}
    /control/command/{tau_u,tau_r}    the controller's saturated output
    /control/sent/{thrust,steer}      the command as sent (normalised)
    /control/saturated, /control/failsafe
    /control/mode                     0 track, 1 turn first (autopilot/guidance.py)
    /control/observer/{d_u,d_v,d_r}   the disturbance observer's lumped loads
    /timing/{lateness_ms,compute_us}
    /link/{rx_frames,bad_frames,tx_commands}
    /log/events                       TextLog: mode changes, failsafe, alarms
    /map/reference                    LineStrips2D (static): the reference path
    /map/track                        Points2D per step: the ship's position
    /map/ship                         Transform3D per step; /map/ship/hull LineStrips2D (static)
    /map/grid, /map/grid/labels       LineStrips2D, Points2D (static): a grid in metres, labelled
    /map/north                        Arrows2D (static): a north arrow
    /static/*                         TextDocument (static): vessel, gains, scenario, versions; a bridge run
                                      the autopilot's (/static/autopilot_*), its clock mode and link too

The map is drawn north up and east right. Positions are NED (x north, y east)
and Rerun's 2D view draws +x right and +y down, so every /map entity is in the
*map frame* (:func:`ned_to_map`): map x = east y, map y = -north x, in metres.
A rotation by +psi about the map's z axis (into the screen) turns the screen's
up toward its right, clockwise as seen, as a heading turns north toward east:
the ship's Transform3D carries the heading itself, and its hull is drawn bow
up (heading 0, north) in its own frame.

The blueprint (:func:`blueprint`) puts each kind of scalar on a panel of its
own, from the units in shipbase/rows.py: 0/1 flags, frame and command counts,
latencies in ms and compute times in us never share an axis.

Rerun's usage analytics follow the user's own rerun configuration (``rerun analytics disable``
turns them off); tests and CI run with XDG directories of their own with analytics disabled.
"""

from __future__ import annotations

import argparse
import os
import queue
import re
import threading
import time
import uuid
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np


# rerun is imported only where it is used (the recorder process, readers):
# the control processes never load it.

APP_ID = "shiphil"
# The recorder process writes what it received at most this often: every write is one
# Rerun chunk per entity, and the SDK's file sink holds an index entry per chunk until it
# writes the footer at the end. Measured with rerun-sdk 0.41 (40 scalar entities at 50 Hz,
# paced like a realtime run): RSS +47 MB per recorded hour with 1 s batches, +7 MB with
# 10 s ones. A live viewer wants its data within a second; a file can wait (a stopped or
# killed control process still has every row it sent written: the recorder writes them
# when the pipe closes).
BATCH_S = 1.0  # a live viewer (connect_grpc)
FILE_BATCH_S = 10.0  # a file sink
QUEUE_CHUNKS = 64  # RowLog chunks (about a second each) waiting for the feeder, at most


def new_recording_id() -> str:
    return str(uuid.uuid4())


def ned_to_map(north_m, east_m) -> np.ndarray:
    """NED horizontal positions -> the map frame of Rerun's 2D view (x right =
    east, y down = south): ``(east, -north)``, an (n, 2) array in metres."""
    n = np.asarray(north_m, dtype=np.float64)
    e = np.asarray(east_m, dtype=np.float64)
    return np.stack([e, -n], axis=-1)


def hull_outline(length_m: float, beam_m: float) -> np.ndarray:
    """A ship-shaped outline in the body frame (x forward, y starboard), m."""
    L, B = length_m, beam_m
    return np.array(
        [[0.5 * L, 0.0], [0.3 * L, 0.5 * B], [-0.5 * L, 0.5 * B], [-0.5 * L, -0.5 * B], [0.3 * L, -0.5 * B], [0.5 * L, 0.0]]
    )


def hull_on_map(length_m: float, beam_m: float) -> np.ndarray:
    """The hull outline at heading 0 in the map frame: bow up (north),
    starboard right (east)."""
    h = hull_outline(length_m, beam_m)
    return ned_to_map(h[:, 0], h[:, 1])


def nice_step(span_m: float, lines: int = 6) -> float:
    """A grid spacing of 1, 2 or 5 times a power of ten giving about ``lines``
    lines over ``span_m``."""
    raw = max(float(span_m), 1e-3) / max(lines, 1)
    p = 10.0 ** np.floor(np.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * p >= raw:
            return float(m * p)
    return float(10.0 * p)


def map_grid(north_m: np.ndarray, east_m: np.ndarray, margin_m: float = 10.0) -> dict:
    """A labelled grid covering the NED points (plus a margin), in the map frame.

    Returns ``strips`` (lines of constant north and of constant east), ``step``
    (m), ``label_xy`` and ``labels`` ("N 200 m" at the left end of each line of
    constant north, "E 50 m" at the lower end of each line of constant east but
    the leftmost),
    and ``north_arrow`` ((origin, vector) of an arrow pointing north, at the
    upper left corner)."""
    n = np.asarray(north_m, dtype=np.float64)
    e = np.asarray(east_m, dtype=np.float64)
    n, e = n[np.isfinite(n)], e[np.isfinite(e)]
    if n.size == 0 or e.size == 0:
        n = e = np.zeros(1)
    span = max(float(np.ptp(n)), float(np.ptp(e)), 10.0)
    pad = 0.05 * span + margin_m
    step = nice_step(span + 2 * pad)
    n0, n1 = np.floor((n.min() - pad) / step) * step, np.ceil((n.max() + pad) / step) * step
    e0, e1 = np.floor((e.min() - pad) / step) * step, np.ceil((e.max() + pad) / step) * step
    ns = np.arange(n0, n1 + 0.5 * step, step)
    es = np.arange(e0, e1 + 0.5 * step, step)
    strips, label_xy, labels = [], [], []
    for v in ns:  # a line of constant north: horizontal on the map
        strips.append(ned_to_map([v, v], [e0, e1]))
        label_xy.append(ned_to_map(v, e0))
        labels.append(f"N {v:g} m")
    for v in es:  # a line of constant east: vertical on the map
        strips.append(ned_to_map([n0, n1], [v, v]))
        if v != e0:  # the lower left corner has the north label already
            label_xy.append(ned_to_map(n0, v))
            labels.append(f"E {v:g} m")
    arrow_len = step
    origin = ned_to_map(n1 - arrow_len, e0 + 0.5 * step)
    return {
        "strips": strips,
        "step": step,
        "label_xy": np.array(label_xy),
        "labels": labels,
        "north_arrow": (origin, ned_to_map(arrow_len, 0.0)),
    }


# the panels of the health column: (title, units of shipbase.rows fields shown on it)
HEALTH_PANELS = (
    ("flags (0/1)", ("0|1", "0 track|1 turn")),
    ("link counters (cumulative)", ("frames", "commands")),
    ("latency (ms)", ("ms",)),
    ("compute (us)", ("us",)),
)
# the controller's switching internals are 0/1 too, but chatter at the control rate: they
# stay with their surfaces, off the health panels
_NOT_HEALTH = ("/control/surge/", "/control/yaw/")


def health_panels() -> list[tuple[str, list[str]]]:
    """(title, entities) of the health panels, from the units of the row
    schemas: one unit kind per panel, so a 0/1 axis never carries counts. A
    field added to shipbase/rows.py with one of these units (a new flag, a
    counter) lands on its panel without a change here."""
    from shipbase.rows import AUTOPILOT_ROW, EMULATOR_ROW, OFFLINE_ROW

    out = []
    for title, units in HEALTH_PANELS:
        ents: list[str] = []
        for schema in (AUTOPILOT_ROW, EMULATOR_ROW, OFFLINE_ROW):
            for f in schema.fields:
                if f.entity and f.unit in units and not f.entity.startswith(_NOT_HEALTH) and f.entity not in ents:
                    ents.append(f.entity)
        out.append((title, ents))
    return out


def blueprint():
    """The map (north up, east right, a grid in metres) beside time series
    mirroring the paper's figures, and a column of health panels: flags,
    cumulative counters, latencies and compute times each on their own axis."""
    import rerun.blueprint as rrb

    def ts(name: str, *paths: str):
        return rrb.TimeSeriesView(name=name, origin="/", contents=list(paths))

    health = [ts(title, *ents) for title, ents in health_panels() if ents]
    whole_track = rrb.VisibleTimeRange(
        "sim_time", start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="map: north up, east right, grid in m", origin="/map", time_ranges=whole_track),
            rrb.Vertical(
                ts("position vs reference", "/truth/x", "/truth/y", "/reference/x_d", "/reference/y_d"),
                ts("yaw", "/truth/psi", "/estimate/psi"),
                ts("position errors", "/errors/x_e", "/errors/y_e"),
                ts("velocity errors", "/errors/u_e", "/errors/v_e"),
            ),
            rrb.Vertical(
                ts("surge force", "/actuators/tau_u", "/control/command/tau_u"),
                ts("yaw moment", "/actuators/tau_r", "/control/command/tau_r"),
                ts("surfaces", "/control/surge/s1", "/control/yaw/s2"),
                rrb.TextLogView(name="events", origin="/log"),
            ),
            rrb.Vertical(*health),
            column_shares=[3, 3, 3, 2],
        ),
        collapse_panels=True,
    )


class Recorder:
    """A Rerun recording fed from a control loop without disturbing it.

    The loop keeps doing what it already does: append one tuple per step to a
    list. :meth:`attach` names that list, the index of its sim-time column and
    which columns go to which entity. A daemon thread takes the rows added
    since its last pass every ``flush_s``, turns them into one float64 array
    and hands it over a pipe to a recorder *process* (spawned), which does all
    of Rerun's work (``send_columns`` per entity, the file sink, the footer):
    the control process pays one array conversion per flush, never Rerun's
    per-call cost or its GIL hold (link-notes: a CPU-bound thread in the
    control process makes every cycle late).

    :meth:`close` sends what is left and waits for the footer. If the control
    process dies without closing (SIGKILL), the recorder sees the pipe close,
    writes what it received and its footer: the recording is complete up to
    the last flush. The recorder ignores SIGINT/SIGTERM for that reason.
    """

    def __init__(
        self,
        recording_id: str,
        path: str | Path | None = None,
        connect_url: str | None = None,
        flush_s: float = 0.5,
        application_id: str = APP_ID,
        with_blueprint: bool = True,
        progress_file: str | Path | None = None,
        fd: int | None = None,
    ) -> None:

        if path is None and connect_url is None and fd is None:
            raise ValueError("Recorder: a path or a connect URL is needed")
        if path is not None and fd is None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.path = Path(path) if path is not None else None
        if fd is not None:  # a recorder started for us (serve(), by shiphil run): open it
            from multiprocessing.connection import Connection

            self._conn = Connection(fd)
            self._proc = None
            self._put(("open",))
        else:
            ctx = _recorder_context()
            self._conn, child = ctx.Pipe(duplex=True)
            self._proc = ctx.Process(
                target=_recorder_main,
                args=(child, application_id, recording_id, str(path) if path else None, connect_url, with_blueprint),
                daemon=False,
                name="shiphil-recorder",
            )
            self._proc.start()
            child.close()
        # wait until the recorder has imported rerun and opened its sink, so its
        # start-up does not run beside the control loop
        try:
            ready = self._conn.poll(60.0) and self._conn.recv() == "ready"
        except (EOFError, OSError):
            ready = False
        if not ready:
            raise RuntimeError("the Rerun recorder process did not start")
        self._sources: list[dict] = []
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_CHUNKS)
        self._events: list[tuple[float, str, str]] = []
        self._ev_done = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._flush_s = flush_s
        self._closed = False
        self._progress_file = progress_file
        self._thread = threading.Thread(target=self._writer, name="rerun-feeder", daemon=True)
        self._thread.start()

    def _put(self, msg) -> None:
        try:
            self._conn.send(msg)
        except (BrokenPipeError, OSError):
            pass  # the recorder is gone; the run goes on

    def attach(
        self,
        rows: list,
        time_index: int,
        columns: Sequence[tuple[int, str]],
        pose: tuple[int, int, int] | None = None,
        skip_nan: bool = True,
        time_scale: float = 1.0,
    ) -> None:
        """Record ``rows``: ``columns`` are (index in the row, entity path);
        ``pose`` the (x, y, psi) indices for the map. NaN values (no estimate
        in failsafe) are left out.

        A :class:`shipbase.rows.RowLog` pushes its chunks here as it hands them
        over (and drops them): they wait in a bounded queue (``QUEUE_CHUNKS``;
        a loop faster than the recorder waits for it rather than the queue
        growing) until the feeder sends them. A plain list (offline runs) is
        read from instead: the rows added since the last pass, every flush."""
        with self._lock:
            i = len(self._sources)
            push = hasattr(rows, "add_sink")
            self._sources.append({"rows": rows, "done": 0, "t": time_index, "scale": time_scale, "push": push})
            self._put(("attach", i, time_index, list(columns), pose, skip_nan, time_scale))
        if push:
            rows.add_sink(lambda arr, i=i: self._queue.put((i, arr)))

    def event(self, sim_time_s: float, text: str, level: str = "INFO") -> None:
        """A text log entry (mode changes, failsafe, alarms): rare."""
        self._events.append((sim_time_s, text, level))

    def static_text(self, entity: str, text: str) -> None:
        self._put(("text", entity, text))

    def static_map(self, reference_xy: np.ndarray, length_m: float, beam_m: float) -> None:
        self._put(("map", np.asarray(reference_xy, dtype=np.float64), length_m, beam_m))

    def _feed(self) -> None:
        while True:  # the chunks pushed by RowLogs
            try:
                i, arr = self._queue.get_nowait()
            except queue.Empty:
                break
            self._put(("rows", i, arr, time.time()))
        for i, src in enumerate(self._sources):
            if src["push"]:
                continue
            rows = src["rows"]
            n = len(rows)  # the loop only appends: rows[:n] are complete
            if n > src["done"]:
                arr = np.asarray(rows[src["done"] : n], dtype=np.float64)
                src["done"] = n
                self._put(("rows", i, arr, time.time()))
        n = len(self._events)
        if n > self._ev_done:
            self._put(("events", self._events[self._ev_done : n]))
            del self._events[:n]  # sent: not kept (the loop only appends, after these)
            self._ev_done = 0

    def _writer(self) -> None:
        while not self._stop.wait(self._flush_s):
            with self._lock:
                self._feed()
            if self._progress_file is not None:
                write_progress(self._progress_file, self._sources)

    def close(self, timeout_s: float = 60.0) -> None:
        """Send what is left, let the recorder write its footer; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout=10.0)
        with self._lock:
            self._feed()
        if self._progress_file is not None:
            write_progress(self._progress_file, self._sources)
        self._put(("close",))
        if self._proc is None:  # not our child: its end of the pipe closing is its footer written
            end = time.monotonic() + timeout_s
            try:
                while self._conn.poll(max(0.0, end - time.monotonic())):
                    self._conn.recv()
            except (EOFError, OSError):
                pass
            self._conn.close()
            return
        self._conn.close()
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.kill()


class Served:
    """A recorder process started by one process for another (:func:`serve`):
    ``fd`` goes to that process (``pass_fds``, ``--recorder-fd``), which opens it
    with ``Recorder(..., fd=fd)``; :meth:`handed_over` once it is started, :meth:`join`
    once it has stopped."""

    def __init__(self, conn, proc) -> None:
        self._conn, self._proc = conn, proc
        self.fd = conn.fileno()

    def handed_over(self) -> None:
        """The other process holds its end now: ours goes, so the recorder sees the
        pipe close when that process stops, however it stops."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def join(self, timeout_s: float = 30.0) -> None:
        self.handed_over()
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5.0)


def serve(recording_id: str, path: str | Path | None = None, connect_url: str | None = None,
          application_id: str = APP_ID, with_blueprint: bool = True) -> Served:
    """A recorder process for another process of this run (``shiphil run``'s children):
    forked from this process's forkserver, which imported rerun once, so a run's two
    or three recorders, and every later run's from the same process (a test session,
    a campaign's Ray worker), cost a fork each instead of a forkserver of their own
    (about 1.2 s of CPU each: ``import rerun`` is 1.0 s). It opens its sink (``path``
    or ``connect_url``) only when that process opens it: a process that fails before
    it records leaves no part, as a process that never started its recorder did."""
    if path is None and connect_url is None:
        raise ValueError("serve: a path or a connect URL is needed")
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    ctx = _recorder_context()
    conn, child = ctx.Pipe(duplex=True)
    proc = ctx.Process(
        target=_recorder_main,
        args=(child, application_id, recording_id, str(path) if path else None, connect_url, with_blueprint, True),
        daemon=False,
        name="shiphil-recorder",
    )
    proc.start()
    child.close()
    return Served(conn, proc)


def write_progress(path: str | Path, sources: Sequence[dict]) -> None:
    """Write the latest sim time (s) of the attached rows to ``path``, atomically
    (a reader never sees half a number): the bridge's progress line reads it."""
    t = None
    for src in sources:
        rows = src["rows"]
        last = rows.last if hasattr(rows, "add_sink") else (rows[-1] if rows else None)
        if last is not None:
            v = float(last[src["t"]]) * src["scale"]
            if np.isfinite(v):
                t = v if t is None else max(t, v)
    if t is None:
        return
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "w") as f:
            f.write(repr(t))
        os.replace(tmp, path)
    except OSError:
        pass  # a progress line is not worth failing a run for


def read_progress(path: str | Path) -> float | None:
    """The sim time :func:`write_progress` last wrote, None before the first."""
    try:
        return float(Path(path).read_text())
    except (OSError, ValueError):
        return None


class ProgressFeed:
    """The recorder's interface without a recording: only the progress file
    (``--progress-file`` with ``--no-record``). A thread reads the last row's
    time every ``every_s``: a length check and one float, nothing the control
    loop would notice."""

    def __init__(self, progress_file: str | Path, every_s: float = 1.0) -> None:
        self._path = progress_file
        self._sources: list[dict] = []
        self._stop = threading.Event()
        self._every_s = every_s
        self._thread = threading.Thread(target=self._run, name="progress-feed", daemon=True)
        self._thread.start()

    def attach(self, rows: list, time_index: int, columns=(), pose=None, skip_nan=True, time_scale=1.0) -> None:
        self._sources.append({"rows": rows, "t": time_index, "scale": time_scale})

    def event(self, sim_time_s: float, text: str, level: str = "INFO") -> None:
        pass

    def static_text(self, entity: str, text: str) -> None:
        pass

    def static_map(self, reference_xy, length_m: float, beam_m: float) -> None:
        pass

    def _run(self) -> None:
        while not self._stop.wait(self._every_s):
            write_progress(self._path, self._sources)

    def close(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)
        write_progress(self._path, self._sources)


_CTX = None


def _recorder_context():
    """Recorder processes are forked from a forkserver that has imported rerun
    and this module once (the first recorder of a process pays ~0.5 s, every
    later one ~0.05 s: make paper, campaigns and the test suite start dozens).
    The forkserver is a clean single-threaded process, so forking it is safe
    whatever threads the parent runs."""
    global _CTX
    if _CTX is None:
        import multiprocessing as mp

        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["rerun", "shiphil.recording"])
        _start_forkserver_deaf()
        _CTX = ctx
    return _CTX


def _start_forkserver_deaf() -> None:
    """Start the forkserver with SIGINT and SIGTERM blocked (the mask is inherited across
    exec, and the forkserver and the recorders it forks never take them): a Ctrl-C on the
    terminal reaches the whole process group, and the forkserver printed a KeyboardInterrupt
    traceback into the run's output. Blocked in this thread only while it starts, not
    ignored: a stop signal sent to this process meanwhile is taken once it is unblocked,
    not lost (it was, and the run then went on until it was killed). It ends with its parent."""
    import signal as _signal
    from multiprocessing import forkserver, resource_tracker

    # the forkserver starts the resource tracker first, which unblocks both signals after
    # its own start (SIG_UNBLOCK, not the mask it found): started before, it is not again
    resource_tracker.ensure_running()
    _short_socket_dir()
    old = _signal.pthread_sigmask(_signal.SIG_BLOCK, (_signal.SIGINT, _signal.SIGTERM))
    try:
        forkserver.ensure_running()
    except OSError as exc:  # one line (shiphil.errors), not a traceback out of multiprocessing
        from shipbase.errors import RunError

        raise RunError(f"the recorders' forkserver did not start: {exc}") from None
    finally:
        _signal.pthread_sigmask(_signal.SIG_SETMASK, old)


#: the forkserver's socket: multiprocessing's directory in TMPDIR, then the listener's name
_SOCKET_TAIL = len("/pymp-abcdefgh/listener-abcdefgh")
_SUN_PATH_MAX = 107  # AF_UNIX: sockaddr_un.sun_path is 108 bytes with its NUL


def _short_socket_dir() -> None:
    """The forkserver listens on an AF_UNIX socket in multiprocessing's temporary directory
    (TMPDIR/pymp-XXXXXXXX/listener-XXXXXXXX); with a TMPDIR longer than 75 bytes (a CI's, a
    test's) that path does not fit in sun_path and every recorded run ended in "AF_UNIX path
    too long". That directory (made once a process, and only for such sockets) is then made
    in /tmp instead; the run's own files stay in TMPDIR."""
    import tempfile
    from multiprocessing import util

    if len(os.fsencode(tempfile.gettempdir())) + _SOCKET_TAIL <= _SUN_PATH_MAX:
        return
    if not (os.path.isdir("/tmp") and os.access("/tmp", os.W_OK | os.X_OK)):
        return  # nowhere shorter: the forkserver's error says so
    saved = tempfile.tempdir
    tempfile.tempdir = "/tmp"
    try:
        util.get_temp_dir()  # made now, and kept for this process (removed at its exit)
    finally:
        tempfile.tempdir = saved


def _recorder_main(conn, application_id, recording_id, path, connect_url, with_blueprint, wait_open=False) -> None:
    """The recorder process: receives rows and writes them with send_columns.
    ``wait_open`` (:func:`serve`): the sink is opened on the first message, ("open",);
    the pipe closing before it ends the recorder with nothing written."""
    import signal as _signal

    _signal.signal(_signal.SIGINT, _signal.SIG_IGN)  # the parent decides when we stop
    _signal.signal(_signal.SIGTERM, _signal.SIG_IGN)
    try:
        os.nice(10)  # background work: the control loops come first
    except OSError:
        pass
    import gc

    import rerun as rr

    gc.freeze()  # rerun's modules live as long as this process: the collector stops walking them
    if wait_open:
        try:
            if conn.recv()[0] != "open":
                return
        except (EOFError, OSError):
            return  # the process it was for stopped before it recorded: no part
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    bp = blueprint() if with_blueprint else None
    if path is not None:
        rec.save(path, default_blueprint=bp)
    else:
        rec.connect_grpc(connect_url, default_blueprint=bp)
    try:
        conn.send("ready")
        gone = False
    except OSError:  # the control process stopped (a signal) while we started: no traceback
        gone = True
    sources: dict[int, dict] = {}
    pending: dict[int, list] = {}  # rows received, written in batches of batch_s
    batch_s = FILE_BATCH_S if path is not None else BATCH_S
    last_write = time.monotonic()

    def write_pending() -> None:
        for i, parts in pending.items():
            if parts:
                arr = np.concatenate([a for a, _ in parts])
                wall = np.concatenate([np.full(len(a), w) for a, w in parts])
                _send_rows(rec, sources[i], arr, wall)
                parts.clear()

    try:
        while not gone:
            if time.monotonic() - last_write >= batch_s:
                write_pending()
                last_write = time.monotonic()
            if not conn.poll(min(batch_s, 1.0)):
                continue
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break  # the control process is gone: keep what we have
            kind = msg[0]
            if kind == "close":
                break
            if kind == "text":
                rec.log(msg[1], rr.TextDocument(msg[2], media_type="text/markdown"), static=True)
            elif kind == "map":
                _, ref, L, B = msg
                _log_map(rec, ref, L, B)
            elif kind == "attach":
                _, i, ti, cols, pose, skip_nan, scale = msg
                sources[i] = {"t": ti, "cols": cols, "pose": pose, "skip_nan": skip_nan, "scale": scale}
            elif kind == "rows":
                _, i, arr, wall_now = msg
                pending.setdefault(i, []).append((arr, wall_now))
            elif kind == "events":
                ev = msg[1]
                rec.send_columns(
                    "/log/events",
                    indexes=[rr.TimeColumn("sim_time", duration=[e[0] for e in ev])],
                    columns=rr.TextLog.columns(text=[e[1] for e in ev], level=[e[2] for e in ev]),
                )
    finally:
        write_pending()
        rec.flush()
        rec.disconnect()


def _send_rows(rec, src: dict, arr: np.ndarray, wall: np.ndarray) -> None:
    import rerun as rr

    t = arr[:, src["t"]] * src["scale"]
    for j, path in src["cols"]:
        col = arr[:, j]
        ok = ~np.isnan(col) if src["skip_nan"] else np.ones(len(col), bool)
        if not ok.any():
            continue
        idx = [rr.TimeColumn("sim_time", duration=t[ok]), rr.TimeColumn("wall_time", timestamp=wall[ok])]
        rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=col[ok]))
    if src["pose"] is not None:
        ix, iy, ip = src["pose"]
        ok = ~np.isnan(arr[:, ix])
        if ok.any():
            x, y, psi, tt = arr[ok, ix], arr[ok, iy], arr[ok, ip], t[ok]
            idx = [rr.TimeColumn("sim_time", duration=tt)]
            xy = ned_to_map(x, y)
            rec.send_columns("/map/track", indexes=idx, columns=rr.Points2D.columns(positions=xy))
            # the heading psi (from north toward east) is a rotation of +psi about the map's
            # z axis (into the screen), turning its up toward its right: quaternion (x, y, z, w)
            z = np.zeros(len(x))
            rec.send_columns(
                "/map/ship",
                indexes=idx,
                columns=rr.Transform3D.columns(
                    translation=np.c_[xy, z], quaternion=np.c_[z, z, np.sin(psi / 2), np.cos(psi / 2)]
                ),
            )


def _log_map(rec, ref_ned: np.ndarray, length_m: float, beam_m: float) -> None:
    """The static part of the map, in the map frame: reference, hull, grid, north arrow."""
    import rerun as rr

    ref = np.asarray(ref_ned, dtype=np.float64).reshape(-1, 2)
    rec.log("/map/reference", rr.LineStrips2D([ned_to_map(ref[:, 0], ref[:, 1])], colors=[[120, 120, 120]],
                                               labels=["reference"]), static=True)
    rec.log("/map/ship/hull", rr.LineStrips2D([hull_on_map(length_m, beam_m)], colors=[[220, 60, 40]]), static=True)
    g = map_grid(ref[:, 0], ref[:, 1], margin_m=max(10.0, 2.0 * length_m))
    ui = rr.components.Radius.ui_points  # screen-space widths: thin at any zoom
    rec.log("/map/grid", rr.LineStrips2D(g["strips"], colors=[[200, 200, 200, 110]], radii=[ui(0.5)],
                                         draw_order=-10.0), static=True)
    rec.log("/map/grid/labels", rr.Points2D(g["label_xy"], labels=g["labels"], radii=[ui(1.5)],
                                            colors=[[160, 160, 160]], show_labels=True), static=True)
    origin, vec = g["north_arrow"]
    rec.log("/map/north", rr.Arrows2D(origins=[origin], vectors=[vec], labels=["N"], radii=[ui(2.0)],
                                      colors=[[60, 60, 200]], show_labels=True), static=True)


def add_arguments(parser, peer: str) -> None:
    """The recording options both processes take."""
    parser.add_argument("--rrd", metavar="PATH.rrd", help="record to this Rerun file")
    parser.add_argument("--viewer", metavar="URL", help="stream the recording to a Rerun viewer (gRPC URL)")
    parser.add_argument("--recording-id", help=f"Rerun recording id (shared with the {peer})")
    parser.add_argument("--progress-file", metavar="PATH",
                        help="write the sim time reached here about every second (shiphil run's progress line)")
    # shiphil run's: a recorder it started for this process (recording.serve), on this fd
    parser.add_argument("--recorder-fd", type=int, help=argparse.SUPPRESS)


def from_arguments(args) -> "Recorder | ProgressFeed | None":
    """The recorder the options ask for, started; a :class:`ProgressFeed` when
    only ``--progress-file`` is given; None when neither."""
    progress_file = getattr(args, "progress_file", None)
    fd = getattr(args, "recorder_fd", None)
    if not (args.rrd or args.viewer or fd is not None):
        return ProgressFeed(progress_file) if progress_file else None
    return Recorder(args.recording_id or new_recording_id(), path=args.rrd, connect_url=args.viewer,
                    progress_file=progress_file, fd=fd)


def versions() -> str:
    import importlib.metadata as md

    out = []
    for pkg in ("shiphil", "rerun-sdk", "pymavlink", "python-can", "numpy", "pydantic"):
        try:
            out.append(f"- {pkg} {md.version(pkg)}")
        except md.PackageNotFoundError:
            out.append(f"- {pkg} (not installed)")
    return "\n".join(out)


def scenario_texts(scenario) -> dict[str, str]:
    """Static documents: vessel parameters, controller gains, the scenario."""
    import json

    def block(obj) -> str:
        return "```json\n" + json.dumps(obj, indent=2, default=str) + "\n```"

    return {
        "/static/vessel": f"# Vessel {scenario.vessel.name}\n\n" + block(scenario.vessel.model_dump()),
        "/static/controller": "# Controller\n\n" + block(scenario.controller.model_dump()),
        "/static/scenario": f"# Scenario {scenario.name}\n\n{scenario.description}\n\n"
        + block(scenario.model_dump(exclude={"vessel", "controller"})),
        "/static/versions": "# Software\n\n" + versions(),
    }


def reference_path(traj, duration_s: float, n: int = 600) -> np.ndarray:
    ts = np.linspace(0.0, duration_s, n)
    return np.array([[traj.sample(float(t)).x, traj.sample(float(t)).y] for t in ts])


#: the rerun CLI shipped in the wheel, found by its own launcher (rerun_cli.__main__.main, which
#: honours RERUN_CLI_PATH), with the binary's exit code: ``python -m rerun_cli`` exits 0 whatever
#: the binary returned (its ``__main__`` calls ``main()`` without ``sys.exit``), so a merge that
#: failed looked done, and a recording's ``rrd verify`` could not fail
RERUN_CLI = ("-c", "import sys; from rerun_cli.__main__ import main; sys.exit(main())")


def rerun_cli(args: Sequence[str], timeout_s: float = 120.0):
    """``rerun ARGS`` (a ``subprocess.CompletedProcess``, text), in a session of its own: a
    stopped run's merge is its cleanup, and a terminal's Ctrl-C (the whole process group)
    again during it killed the merge (exit -2) and lost the recording. On the timeout both
    the launcher and the binary it started are killed (the launcher alone left the binary
    running), and ``subprocess.TimeoutExpired`` is raised; so on any exception here."""
    import signal as _signal
    import subprocess
    import sys

    cmd = [sys.executable, *RERUN_CLI, *args]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, encoding="utf-8", errors="replace",
                         start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout_s)
    except BaseException:  # its timeout, or this process stopped: not left running on its own
        try:
            os.killpg(p.pid, _signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.communicate()
        raise
    return subprocess.CompletedProcess(cmd, p.returncode, out, err)


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
MERGE_TIMEOUT_S = 120.0


def merge(parts: Iterable[str | Path], out: str | Path) -> None:
    """Merge per-process .rrd files into one with the rerun CLI shipped in the wheel;
    RuntimeError with the CLI's last line when it fails (``out`` not writable, a full
    disk): the caller still has the parts."""
    import subprocess

    parts = [str(p) for p in parts]
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    try:
        r = rerun_cli(["rrd", "merge", *parts, "-o", str(out)], timeout_s=MERGE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"rerun rrd merge failed: no answer within {MERGE_TIMEOUT_S:g} s") from None
    if r.returncode != 0:
        lines = [ln for ln in _ANSI.sub("", r.stderr).strip().splitlines() if ln.strip()]
        raise RuntimeError(f"rerun rrd merge failed: {lines[-1] if lines else f'exit {r.returncode}'}")


def columns_for(names: Sequence[str], mapping: dict[str, str | tuple[str, ...]]) -> list[tuple[int, str]]:
    """(index, entity) pairs for the named columns of a row layout."""
    out = []
    for i, n in enumerate(names):
        ents = mapping.get(n)
        if ents is None:
            continue
        for e in (ents,) if isinstance(ents, str) else ents:
            out.append((i, e))
    return out


