"""``shiphil run --mode lockstep|realtime``: the autopilot and the plant
emulator as two processes over MAVLink on loopback.

Starts the autopilot (listening on a free UDP port of 127.0.0.1) and the
emulator (sending to it), waits for both, and summarises their per-step
histories (written as the run goes, read back a chunk at a time) by the state
stamp: the truth comes from the emulator, the reference at the stamp's mission
time, the commands and timing from the autopilot. Ctrl-C or SIGTERM stops both (SIGTERM, then
SIGKILL after a grace period); a child that fails fails the run with its
message. No orphan: children are killed in every exit path. With ``progress``
the sim time the autopilot reaches (its ``--progress-file``) drives a progress
line on stderr (shiphil.progress).
"""

from __future__ import annotations

import math
import os
import shutil
import weakref
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.link import LinkError, await_port_file, read_port_file
from shipbase.errors import ALARM_PREFIX, RunError
from shipbase.stats import LogHistogram
from shiphil.history import History
from shiphil.metrics import ErrorStats, TrackingAccumulator
from shiphil.progress import make as make_progress
from shiphil import launcher, stopping
from shiphil.recording import read_progress


class BridgeError(RunError):
    pass


REALTIME_TAIL_S = 5.0  # real time: the vessel publishes this much longer than the autopilot runs


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _terminate(procs, grace_s: float = 5.0) -> None:
    """SIGTERM to each child still running, SIGKILL to one still running ``grace_s`` later."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    end = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.killed_after_grace = True
            p.kill()
            p.wait()


def _merge_parts(parts: list[Path], rrd) -> tuple[str | None, bool]:
    """The processes' recordings merged into ``rrd`` and removed: (None, False). When the
    merge fails (``rrd`` not writable, a full disk) a partial ``rrd`` it made is removed,
    the parts are kept beside ``rrd`` (RUN.autopilot.rrd, RUN.emulator.rrd, ...: each
    readable on its own), and (the failure and where they are, one line; whether a part
    could not be moved and is still in the run's temporary directory, which must then stay)
    is returned. They used to be deleted with nothing said. A process that recorded nothing
    (it failed or was stopped before its recorder opened) is said the same way: no ``rrd``
    at all, or one without that process."""
    from shiphil.recording import merge

    present = [pt for pt in parts if pt.exists()]
    if not present:
        return f"no recording written to {rrd}: no process recorded anything (each stopped, or was never started, before it recorded)", False
    existed = Path(rrd).is_file()
    try:
        merge(present, rrd)
    except (RuntimeError, OSError) as exc:  # merge's own failure, or the output's directory
        if not existed and Path(rrd).is_file():  # what a failed merge wrote is no recording
            Path(rrd).unlink(missing_ok=True)
        stem = Path(rrd).with_suffix("")
        kept, stayed = [], False
        for pt in present:
            dest = Path(f"{stem}.{pt.stem}.rrd")
            try:
                shutil.move(str(pt), dest)
                kept.append(str(dest))
            except OSError as move_exc:  # a copy across file systems may have begun
                if pt.exists():
                    dest.unlink(missing_ok=True)
                kept.append(f"{pt} (not moved there: {move_exc.strerror or move_exc})")
                stayed = True
        return f"{exc}; the processes' recordings are kept as {', '.join(kept)}", stayed
    for pt in parts:
        pt.unlink(missing_ok=True)
    if len(present) < len(parts):
        missing = ", ".join(pt.stem for pt in parts if pt not in present)
        return f"{rrd} holds {', '.join(pt.stem for pt in present)} only: {missing} recorded nothing", False
    return None, False


def _file_text(f) -> str:
    """What a child wrote so far to its stderr file ``f`` (a TemporaryFile), read from the start."""
    pos = f.tell()
    f.seek(0)
    text = f.read().decode("utf-8", "replace")
    f.seek(pos)
    return text


def _last_line(text: str, default: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else default


def _child_end(name: str, p, text: str) -> str | None:
    """How a child ended, when not cleanly: killed by a signal (said as such: its last
    line is about its run, not its end), a non-zero exit or a traceback with its last line;
    None for a clean end (exit 0, no traceback)."""
    killed = p.describe_end(name)
    if killed is not None:
        return killed
    if p.returncode not in (0, None) or "Traceback" in text:
        return f"{name} did not stop cleanly (exit {p.returncode}): {_last_line(text, 'no output')}"
    return None


def _read(f) -> str:
    f.seek(0)
    text = f.read().decode("utf-8", "replace")
    f.seek(0, 2)
    return text


def _report_unclean_stops(procs, err_files) -> None:
    """A run stopped by the user: say which child did not stop cleanly (killed by a signal,
    a non-zero exit, a traceback out of its cleanup); a clean stop says nothing."""
    for name, p, f in zip(("autopilot", "plant-emulator"), procs, err_files):
        line = _child_end(name, p, _read(f))
        if line is not None:
            print(f"shiphil: {line}", file=sys.stderr)


def _last_file_line(path) -> str:
    lines = [ln for ln in Path(path).read_text(errors="replace").splitlines() if ln.strip()]
    return lines[-1] if lines else "no output"


def _fds(served: dict, name: str) -> tuple[int, ...]:
    """The recorder fd a child takes with it (``pass_fds``), if it records."""
    return (served[name].fd,) if name in served else ()


def _handed_over(served: dict, name: str) -> None:
    if name in served:
        served[name].handed_over()


def run_bridge(
    scenario_path: str,
    scenario,
    mode: str,
    controller: str,
    profile: str | None = None,
    sensors: str | None = None,
    duration_s: float | None = None,
    timeout_s: float | None = None,
    extra_env: dict | None = None,
    state_filter: str | None = None,
    rrd: str | Path | None = None,
    viewer: str | None = None,
    link: str | None = None,
    can_log: str | Path | None = None,
    can_channel: str | None = None,
    progress=False,
    signing_key: str | Path | None = None,
    mission: str | None = None,
    impair: str | None = None,
) -> dict:
    """Run both processes; return {"autopilot": History, "emulator": History, "wall_s", ...}.

    The histories (shiphil/history.py) are the children's files, read lazily:
    ``run["autopilot"]["t"]`` is a whole column, a counter is a number, and
    :func:`summarise` reads them a chunk at a time. The files (in a temporary
    directory) go when both histories are no longer referenced.

    With ``rrd``, both record with one recording id to their own .rrd, merged
    into ``rrd`` when they have stopped, whatever the reason; with ``viewer``,
    both stream to that Rerun viewer instead.

    ``link="can"`` (or the scenario's ``hil.command_link``) sends the commands
    over the scenario's CAN bus; on the host-local interface each run gets a
    channel of its own. Every CAN frame is logged to ``can_log`` (default:
    beside the recording, ``RUN.asc``).

    ``impair`` (a spec string; None: the scenario's ``[hil.impair]``) puts the
    impairment proxy (shiphil/impair_proxy.py) between the two processes, and
    on the CAN link the autopilot's CAN output through the same stage; in
    lockstep the re-sends make the run the clean run's, only slower.

    ``progress=True`` prints a progress line on stderr (shiphil.progress) from
    the sim time the autopilot reaches (its ``--progress-file``, written about
    once a second); a Progress is reported into; False (default) is silent.
    """
    link = link or scenario.hil.command_link
    from shipbase.config import check_mode

    check_mode(scenario, mode, str(scenario_path))  # a rate the mode cannot run: exit 2 before anything starts
    if link == "can":  # a mistake in [can] is the user's: exit 2 before anything starts
        from shiphil.can_setup import check_can

        check_can(scenario, str(scenario_path))
    from shiphil.impair_proxy import resolve as resolve_impair  # the ImpairSpec asked for, or None

    imp = resolve_impair(scenario, impair, mode, str(scenario_path), profile, link)
    duration = duration_s or scenario.duration_s
    tmp = Path(tempfile.mkdtemp(prefix="shiphil-"))
    # the autopilot binds a free port and says which (--port-file), and the vessel takes it from
    # there: a port picked here and bound there could be another's by then
    port_file = tmp / "autopilot.port"
    ap_hist, emu_hist = tmp / "autopilot.hist", tmp / "emulator.hist"
    prog = make_progress(progress, duration, f"{scenario.name} {controller} {mode}")
    progress_file = tmp / "progress"
    common = ["--config", str(scenario_path), "--mode", mode]
    if profile:
        common += ["--profile", profile]
    # in real time the vessel keeps publishing until the autopilot has run its
    # whole duration (it starts on the vessel's first fix, a moment after the
    # vessel's own start), then it is stopped: the autopilot's last steps must
    # not see a vessel that has already gone quiet
    emu_duration = duration + REALTIME_TAIL_S if mode == "realtime" else duration
    ap_cmd = [sys.executable, "-m", "shiphil.autopilot_app", *common, "--duration", repr(duration),
              "--connect", "udpin:127.0.0.1:0", "--port-file", str(port_file), "--controller", controller,
              "--history", str(ap_hist)]  # fmt: skip
    emu_cmd = [sys.executable, "-m", "shiphil.emulator_app", *common, "--duration", repr(emu_duration),
               "--history", str(emu_hist)]  # fmt: skip (its --connect: the port, once the autopilot has it)
    if sensors:  # the emulator draws the noise, the autopilot's filter knows the profile
        emu_cmd += ["--sensors", sensors]
        ap_cmd += ["--sensors", sensors]
    if state_filter:
        ap_cmd += ["--filter", state_filter]
    if signing_key is not None:  # both sign with it; each keeps its timestamps beside it
        ap_cmd += ["--signing-key", str(signing_key)]
        emu_cmd += ["--signing-key", str(signing_key)]
    if prog is not None:  # the autopilot's mission runs the run's duration: its time is the progress
        ap_cmd += ["--progress-file", str(progress_file)]
    if link == "can":
        can_args = ["--link", "can"]
        if can_channel is not None:
            can_args += ["--can-channel", can_channel]
        elif scenario.can.interface in ("local", "shiphil-local"):  # a bus of this run's own
            can_args += ["--can-channel", f"run-{tmp.name}"]
        ap_cmd += can_args
        emu_cmd += can_args
        if can_log is None and rrd is not None:
            can_log = Path(rrd).with_suffix(".asc")
        if can_log is not None:
            Path(can_log).parent.mkdir(parents=True, exist_ok=True)
            ap_cmd += ["--can-log", str(can_log)]
    else:
        ap_cmd += ["--link", "mavlink"]
        emu_cmd += ["--link", "mavlink"]
    tlogs = None
    if rrd is not None:  # the telemetry logs beside the recording: RUN.autopilot.tlog, RUN.vessel.tlog
        stem = Path(rrd).with_suffix("")
        tlogs = {"autopilot": f"{stem}.autopilot.tlog", "vessel": f"{stem}.vessel.tlog"}
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)
        ap_cmd += ["--tlog", tlogs["autopilot"]]
        emu_cmd += ["--tlog", tlogs["vessel"]]
        ap_cmd += ["--mission-file", f"{stem}.mission.json"]  # README "Mission clock and restarts"
    # both processes start here, the vessel's clock with them: a new mission unless told otherwise
    ap_cmd += ["--resume-mission" if mission == "resume" else "--new-mission"]
    parts = []
    rid = None
    proxy_cmd = proxy = None
    if imp is not None:
        from shiphil.impair_proxy import command as proxy_command

        if link == "can":  # the CAN commands through the same stage, in the autopilot
            ap_cmd += ["--impair", imp.text()]
        proxy_cmd = proxy_command(0, None, imp.text(), scenario.hil.speed_factor, tmp / "impair.json")
    # the recorders: this process's forkserver forks one per child (recording.serve), so
    # a run pays for one `import rerun` (none after this process's first run), not one a child
    served: dict[str, object] = {}
    if rrd is not None or viewer is not None:
        from shiphil.recording import new_recording_id, serve

        rid = new_recording_id()
        for cmd, name in ((ap_cmd, "autopilot"), (emu_cmd, "emulator"), (proxy_cmd, "impair")):
            if cmd is None:
                continue
            part = None if viewer is not None else tmp / f"{name}.rrd"
            if part is not None:
                parts.append(part)
            # the proxy's part is merged with the two processes': their blueprint, not a second one
            served[name] = rec = serve(rid, path=part, connect_url=viewer, with_blueprint=name != "impair")
            cmd += ["--recording-id", rid, "--recorder-fd", str(rec.fd)]
            cmd += ["--viewer", viewer] if viewer is not None else ["--rrd", str(part)]
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(extra_env or {}))
    procs: list[subprocess.Popen] = []
    held = None  # the signal handlers set aside while a stopped run cleans up
    raised = False  # the run is ending by an exception (a stop, its time limit): the cleanup says the rest
    merge_failed = None  # the recording's merge failed: why, and where its parts are
    parts_in_tmp = False  # and some could only stay in tmp: it is then not removed
    first_failed = None
    err_files = [tempfile.TemporaryFile(), tempfile.TemporaryFile()]
    limit = timeout_s if timeout_s is not None else (
        60.0 + (duration * 1.5 if mode == "realtime" else duration)
    )
    t0 = time.perf_counter()
    try:
        # stderr to files, not pipes: a child reporting a flood of alarms must
        # never block on a full pipe that is only read at the end
        # (stopping.spawn: SIGINT/SIGTERM wait in the child until its handler is in place)
        ap = launcher.spawn(ap_cmd, stderr=err_files[0], stdout=subprocess.DEVNULL, env=env, pass_fds=_fds(served, "autopilot"))
        procs.append(ap)
        _handed_over(served, "autopilot")
        end = time.monotonic() + limit
        # the vessel starts meanwhile and takes its port from a file: the autopilot's, or the proxy's
        # (which starts once the autopilot has its port, and writes its own to its ready file)
        if proxy_cmd is not None:
            from shiphil.impair_proxy import ready_path, wait_ready
        emu_cmd += ["--connect", "udpout:127.0.0.1:0", "--connect-port-file",
                    str(port_file if proxy_cmd is None else ready_path(tmp / "impair.json"))]
        time.sleep(0.05)
        emu = launcher.spawn(emu_cmd, stderr=err_files[1], stdout=subprocess.DEVNULL, env=env,
                             pass_fds=_fds(served, "emulator"))
        procs.append(emu)
        _handed_over(served, "emulator")
        if proxy_cmd is not None:
            try:  # the autopilot's port once it has bound it; None if it stopped first
                port = await_port_file(port_file, end - time.monotonic(), "--port-file",
                                       alive=lambda: ap.poll() is None)
            except LinkError:
                raise BridgeError("the autopilot did not bind its port within the run's time limit") from None
            if port is not None:  # else the autopilot has failed: said below (the vessel is stopped then)
                proxy_cmd += ["--autopilot-port", str(port)]
                proxy = subprocess.Popen(proxy_cmd, stderr=open(tmp / "impair.err", "wb"), stdout=subprocess.DEVNULL,
                                         env=env, pass_fds=_fds(served, "impair"))  # fmt: skip
                _handed_over(served, "impair")
                if wait_ready(proxy, tmp / "impair.json") is None:  # bound before the vessel sends
                    raise BridgeError(f"the impairment proxy did not start (exit {proxy.poll()}): "
                                      f"{_last_file_line(tmp / 'impair.err')}")
        stopped_vessel = False
        next_progress = 0.0
        while any(p.poll() is None for p in procs):
            if prog is not None and time.monotonic() >= next_progress:
                next_progress = time.monotonic() + 0.5
                sim = read_progress(progress_file)
                if sim is not None:
                    prog.update(sim)
            if time.monotonic() > end:
                raise BridgeError(f"run did not finish within {limit:g} s")
            if proxy is not None and proxy.poll() is not None:
                raise BridgeError(f"the impairment proxy stopped (exit {proxy.returncode}): {_last_file_line(tmp / 'impair.err')}")
            for p in procs:  # a failed child stops the other
                if p.poll() not in (None, 0):
                    first_failed = first_failed or p  # the cause, not the child we then stop
                    _terminate(procs)
            if ap.poll() == 0 and read_port_file(port_file) is None:  # a clean end before it even bound
                raise BridgeError("the autopilot stopped before it bound its port (exit 0): "
                                  f"{_last_line(_file_text(err_files[0]), 'no message')}")
            if mode == "realtime" and ap.poll() == 0 and emu.poll() is None and not stopped_vessel:
                emu.send_signal(signal.SIGTERM)  # the autopilot is done: the vessel may stop
                stopped_vessel = True
            time.sleep(0.02)
        wall = time.perf_counter() - t0
    except BaseException:
        # stopped (Ctrl-C, SIGTERM): the cleanup below stops the children and merges the
        # recordings; a second signal (a terminal's Ctrl-C reaches the whole group, then
        # SIGTERM follows) must not cut it short and lose the recording
        held = stopping.hold()
        raised = True
        _terminate(procs)
        _report_unclean_stops(procs, err_files)
        raise
    finally:
        if proxy is not None:  # its counters written on SIGTERM
            _terminate([proxy])
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        if prog is not None:
            sim = read_progress(progress_file)
            if all(p.returncode == 0 for p in procs) and len(procs) == 2 and not raised:
                sim = duration  # the last step ran from duration - Ts to the end (not when stopped)
            if sim is not None:
                prog.update(sim)
            prog.done()
            for f in (progress_file, Path(f"{progress_file}.tmp")):
                f.unlink(missing_ok=True)
        # every child has stopped (a child killed hard too): its recorder writes what it
        # received and its footer, and ends
        for rec in served.values():
            rec.join()
        if parts:  # merged even when the run failed or was stopped: the evidence
            merge_failed, parts_in_tmp = _merge_parts(parts, rrd)
            if merge_failed is not None and raised:  # the stop (or the limit) is the news, this beside it
                print(f"shiphil: {merge_failed}", file=sys.stderr)
        if raised and not parts_in_tmp:  # stopped, or over its limit: the histories go too
            shutil.rmtree(tmp, ignore_errors=True)
        stopping.release(held)
    errs = {}
    for name, f in zip(("autopilot", "plant-emulator"), err_files):
        f.seek(0)
        errs[name] = f.read().decode("utf-8", "replace")
        f.close()
    named = list(zip(("autopilot", "plant-emulator"), procs))
    named.sort(key=lambda np_: np_[1] is not first_failed)  # the child that failed first is the news
    for name, p in named:
        if p.returncode != 0:
            killed = p.describe_end(name)
            if killed is not None:  # "plant-emulator failed: killed by SIGKILL (exit -9) at t = ..."
                msg = killed.replace(f"{name} was killed", f"{name} failed: killed", 1)
            else:
                msg = f"{name} failed (exit {p.returncode}): {_last_line(errs[name], f'exit code {p.returncode}')}"
            others = []  # how the other child ended: stopped cleanly, or not
            for other, q in named:
                if q is not p:
                    end = _child_end(other, q, errs[other])
                    others.append(end if end is not None else f"{other} stopped cleanly")
            if not parts_in_tmp:
                shutil.rmtree(tmp, ignore_errors=True)  # the histories of a failed run
            raise BridgeError("; ".join([msg, *others, *([merge_failed] if merge_failed else [])]))
    if merge_failed is not None:  # the run went well, its recording could not be written as asked
        if not parts_in_tmp:
            shutil.rmtree(tmp, ignore_errors=True)
        raise BridgeError(merge_failed)
    keep = _TempDir(tmp)
    out = {"autopilot": History(ap_hist, keep), "emulator": History(emu_hist, keep), "wall_s": wall,
           "stderr": errs, "duration_s": duration,
           "command_profile": profile or scenario.hil.command_profile,
           "sensors": sensors or scenario.hil.sensors,
           "state_filter": state_filter or scenario.hil.state_filter,
           "command_link": link, "can_log": str(can_log) if link == "can" and can_log is not None else None}  # fmt: skip
    out["rrd"] = str(rrd) if rrd is not None else None
    out["tlogs"] = tlogs
    if imp is not None:  # the spec and the counts per direction (shiphil/impair_proxy.py)
        from shiphil.impair_proxy import summary as impair_summary

        out["impair"] = impair_summary(tmp, out["autopilot"])  # and removes its files from tmp
    return out


class _TempDir:
    """A run's temporary directory, removed with its last History."""

    def __init__(self, path: Path) -> None:
        self.path = path
        weakref.finalize(self, shutil.rmtree, str(path), True)


# a state stamp pairs with the vessel step it was measured at: the same stamp (our
# emulator's "hil" profile stamps every frame of a step with the step's time), or the last
# step at most this far before it (ArduPilot-shaped streams stamp each message when it is
# sent, a millisecond or two after the step)
PAIR_TOLERANCE_US = 5_000


def merged(run: dict) -> dict[str, np.ndarray]:
    """Autopilot rows joined with the emulator's truth at the step of their state's stamp
    (the last vessel step at or before it, within ``PAIR_TOLERANCE_US``)."""
    a, e = run["autopilot"], run["emulator"]
    es = np.asarray(e["stamp_us"], dtype=np.int64)
    order = np.argsort(es, kind="stable")
    es_sorted = es[order]
    st = np.asarray(a["stamp_us"], dtype=np.int64)
    j = np.searchsorted(es_sorted, st, side="right") - 1
    ok = j >= 0
    ok[ok] &= (st[ok] - es_sorted[j[ok]]) <= PAIR_TOLERANCE_US
    ai = np.flatnonzero(ok)
    ei = order[j[ok]]
    out = {f"ap_{k}": v[ai] for k, v in a.items() if isinstance(v, np.ndarray) and v.ndim == 1 and len(v) == len(a["t"])}
    out.update({f"true_{k}": v[ei] for k, v in e.items() if isinstance(v, np.ndarray) and v.ndim == 1 and len(v) == len(e["stamp_us"])})
    return out


def _percentiles(x) -> dict | None:
    if x is None or len(x) == 0:
        return None
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(np.max(x))}


def _chunks(h, names, rows: int = 20_000):
    """Column chunks of a history: a :class:`shiphil.history.History` (read
    from its file a chunk at a time) or a dict of arrays (sliced)."""
    if hasattr(h, "chunks"):
        yield from h.chunks(rows, names)
        return
    n = len(h[names[0]])
    for i in range(0, n, rows):
        yield {k: np.asarray(h[k], dtype=np.float64)[i:i + rows] for k in names}


def _last(h, name: str):
    if hasattr(h, "last"):
        return h.last(name)
    v = h[name]
    return float(v[-1]) if len(v) else None


def _first(h, name: str):
    if hasattr(h, "first"):
        return h.first(name)
    v = h[name]
    return float(v[0]) if len(v) else None


def _reference(traj, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = [traj.sample(float(ti)) for ti in t]
    return np.array([r.x for r in ref]), np.array([r.y for r in ref])


def honest_tracking(run: dict, traj, band_m: float, chunk_rows: int = 20_000) -> dict:
    """The tracking metrics of a run, in one streaming pass over both histories.

    ``state``: each state sample the autopilot used, at its own stamp: the
    reference at the stamp's mission time ((stamp - mission start) / 1e6, the
    trajectory evaluated there, not at the step's loop time), the truth of the
    vessel step of that stamp (``PAIR_TOLERANCE_US``); a row whose stamp is
    not newer than every earlier row's (a sample held through an outage, a
    failsafe's neutral steps on the last sample) is not counted again.
    ``truth``: the emulator's true position against the reference at the
    emulator's own mission time, every vessel step from the autopilot's first
    stamp to its last: what actually happened, held samples or not.
    Memory: one chunk of each history and the accumulators.
    """
    a, e = run["autopilot"], run["emulator"]
    first = _first(a, "stamp_us")
    last = _last(a, "stamp_us")
    # mission t = 0 on the vessel's clock: the autopilot's own (a resumed mission's starts
    # before its first row), else the first row's stamp (histories from before it was kept)
    start = a.get("mission_start_usec", -1) if hasattr(a, "get") else -1
    origin = int(start) if start is not None and np.ndim(start) == 0 and int(start) >= 0 else first
    state = TrackingAccumulator(band_m)
    truth = TrackingAccumulator(band_m)
    state_stats, truth_stats = ErrorStats(), ErrorStats()
    late, comp = LogHistogram(), LogHistogram()
    counts = {"steps": 0, "states": 0, "held": 0, "unpaired": 0}
    if first is None:
        return {"state": state, "truth": truth, "counts": counts, "lateness": late, "compute": comp}
    emu_names = ("stamp_us", "x", "y", "tau_u", "tau_r")
    emu_iter = _chunks(e, emu_names, chunk_rows)
    buf = {k: np.zeros(0) for k in emu_names}
    emu_done = False
    newest = -math.inf  # the newest stamp counted so far

    def more_truth() -> bool:
        nonlocal buf, emu_done
        try:
            ch = next(emu_iter)
        except StopIteration:
            emu_done = True
            return False
        st = ch["stamp_us"]
        sel = (st >= first) & (st <= last)
        if sel.any():
            tt = (st[sel] - origin) / 1e6
            xd, yd = _reference(traj, tt)
            err = np.hypot(ch["x"][sel] - xd, ch["y"][sel] - yd)
            truth.add(tt, err, ch["tau_u"][sel], ch["tau_r"][sel], np.zeros(len(tt), bool))
            truth_stats.add(tt, err)
        buf = {k: np.concatenate([buf[k], ch[k]]) for k in emu_names}
        return True

    for ch in _chunks(a, ("stamp_us", "saturated", "lateness_ms", "compute_us"), chunk_rows):
        st = ch["stamp_us"]
        counts["steps"] += len(st)
        late.add(ch["lateness_ms"])
        comp.add(ch["compute_us"])
        prev_max = np.maximum.accumulate(np.concatenate([[newest], st]))[:-1]
        fresh = st > prev_max
        counts["held"] += int(np.count_nonzero(~fresh))
        if len(st):
            newest = max(newest, float(st.max()))
        st_f, sat = st[fresh], ch["saturated"][fresh] > 0.5
        if not len(st_f):
            continue
        top = st_f.max()
        while not emu_done and (len(buf["stamp_us"]) == 0 or buf["stamp_us"][-1] <= top):
            more_truth()
        es = buf["stamp_us"]
        j = np.searchsorted(es, st_f, side="right") - 1
        ok = j >= 0
        ok[ok] &= (st_f[ok] - es[j[ok]]) <= PAIR_TOLERANCE_US
        counts["unpaired"] += int(np.count_nonzero(~ok))
        if ok.any():
            jj = j[ok]
            tt = (st_f[ok] - origin) / 1e6
            xd, yd = _reference(traj, tt)
            err = np.hypot(buf["x"][jj] - xd, buf["y"][jj] - yd)
            state.add(tt, err, buf["tau_u"][jj], buf["tau_r"][jj], sat[ok])
            state_stats.add(tt, err)
            counts["states"] += len(tt)
            keep = int(jj.max())  # later states pair at or after this vessel step
            buf = {k: v[keep:] for k, v in buf.items()}
    while not emu_done:
        more_truth()
    return {"state": state, "truth": truth, "counts": counts, "lateness": late, "compute": comp,
            "state_stats": state_stats, "truth_stats": truth_stats}


def summarise(run: dict, scenario, controller: str, mode: str) -> dict:
    """The run's summary: tracking metrics (``metrics``: at the states the
    autopilot used, paired honestly; ``truth_metrics``: every vessel step),
    timing and link counters. Computed in one streaming pass
    (:func:`honest_tracking`): memory independent of the run's length."""
    a = run["autopilot"]
    band = scenario.metrics.convergence_band_m
    h = honest_tracking(run, scenario.make_trajectory(), band)
    metrics = h["state"].result()
    truth = h["truth"].result()
    truth.pop("saturation_fraction")
    late, comp = h["lateness"], h["compute"]
    sim = float(run["duration_s"])
    return {
        "scenario": scenario.name,
        "controller": controller,
        "mode": mode,
        "duration_s": sim,
        "control_rate_hz": scenario.control_rate_hz,
        "actuators": scenario.actuators,
        "command_profile": run["command_profile"],
        "sensors": run["sensors"],
        "state_filter": run["state_filter"],
        "command_link": run.get("command_link", "mavlink"),
        "metrics": metrics,
        # the ship's own error every vessel step (held samples or not): a summary at the
        # states can miss an excursion between them, never report one that did not happen
        "truth_metrics": truth,
        "errors": {"state": h["state_stats"].result(), "truth": h["truth_stats"].result()},
        "pairing": h["counts"],
        "timing": {
            # simulated time over the wall time of the emulator's loop (from the
            # first command on); "end_to_end_factor" includes process start-up
            "realtime_factor": sim / float(run["emulator"]["loop_wall_s"]),
            "end_to_end_factor": sim / run["wall_s"],
            # percentiles from log-binned histograms (shipbase/stats.py): within 1.2 %; max exact
            "lateness_ms": {"p50": late.percentile(50), "p99": late.percentile(99), "max": late.max},
            "compute_us": {"p50": comp.percentile(50), "p99": comp.percentile(99)},
            "overruns": int(a["overruns"]),
            # realtime: the steps a held-up loop missed and did not replay (autopilot/process.py)
            "steps_skipped": int(a.get("steps_skipped", 0)),
            # and the longest hold-up, from the first step it missed (the step run after it is
            # on time: a hold-up is here, not in lateness_ms)
            "held_up_max_ms": float(a.get("held_up_max_ms", 0.0)),
            # vessel side: a state sample sent -> the command answering it received
            "sensor_to_command_ms": _latency(run["emulator"]),
        },
        "link": {
            "rx_frames": int(a["link_rx_frames"]),
            "bad_frames": int(a["link_bad_frames"]),
            "tx_commands": int(a["tx_commands"]),
            "failsafe_events": int(a["failsafe_events"]),
            "recoveries": int(a["recoveries"]),
            "rejected_fields": int(a["asm_rejected"]),
            "stale_or_duplicate": int(a["asm_stale"]),
            "vessel_rx_frames": int(run["emulator"]["link_rx_frames"]),
            "vessel_bad_frames": int(run["emulator"]["link_bad_frames"]),
            "vessel_watchdog_events": int(run["emulator"]["watchdog_events"]),
            # signing and the source lock (README "Signing and source lock"): frames dropped
            **{f"{side}{k}": int(run[proc].get(f"link_{k}", 0)) for side, proc in (("", "autopilot"),
               ("vessel_", "emulator")) for k in ("rejected_unsigned", "rejected_bad_signature",
                                                   "rejected_replay", "rejected_future", "rejected_source",
                                                   "foreign_datagrams")},
            "vessel_commands_foreign": int(run["emulator"].get("commands_foreign", 0)),
            # lockstep over a lossy link (README "Impairment"): states re-sent by the vessel, answered
            # again by the autopilot, older repeats it ignored, answers to other states the vessel ignored
            **({"lockstep_retransmits": int(run["emulator"].get("lockstep_retransmits", 0)),
                "lockstep_reanswers": int(a.get("lockstep_reanswers", 0)),
                "lockstep_stale_ignored": int(a.get("lockstep_stale_ignored", 0)),
                "lockstep_answers_other": int(run["emulator"].get("lockstep_answers_other", 0))}
               if mode == "lockstep" else {}),
        },
        **({"can": _can_summary(run)} if run.get("command_link") == "can" else {}),
        **({"impair": run["impair"]} if run.get("impair") else {}),
        # the autopilot's alarms, in order (each key at most once a second: autopilot/process.py)
        "alarms": alarm_lines(run["stderr"]["autopilot"]),
    }


def alarm_lines(stderr: str) -> list[str]:
    """The alarms in a child autopilot's stderr, without their prefix."""
    n = len(ALARM_PREFIX)
    return [ln[n:] for ln in stderr.splitlines() if ln.startswith(ALARM_PREFIX)]


def _latency(e) -> dict | None:
    d = e.get("latency_hist") if hasattr(e, "get") else None
    if isinstance(d, dict):
        hist = LogHistogram.from_dict(d)
        if hist.n == 0:
            return None
        return {"p50": hist.percentile(50), "p99": hist.percentile(99), "max": hist.max}
    return _percentiles(e.get("latency_ms"))


def _can_summary(run: dict) -> dict:
    """CAN counters of both sides: autopilot ("can_*") and vessel nodes ("node_*")."""
    out: dict = {"log": run.get("can_log")}
    for side, prefix in (("autopilot", ""), ("emulator", "node_")):
        for k, v in run[side].items():
            if k.startswith("can_") and np.ndim(v) == 0:
                out[prefix + k[4:]] = int(v)
    return out
