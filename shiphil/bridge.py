"""``shiphil run --mode lockstep|realtime``: the autopilot and the plant
emulator as two processes over MAVLink on loopback.

Starts the autopilot (listening on a free UDP port of 127.0.0.1) and the
emulator (sending to it), waits for both, and merges their per-step histories
by the state stamp: the truth comes from the emulator, the reference, commands
and timing from the autopilot. Ctrl-C or SIGTERM stops both (SIGTERM, then
SIGKILL after a grace period); a child that fails fails the run with its
message. No orphan: children are killed in every exit path. With ``progress``
the sim time the autopilot reaches (its ``--progress-file``) drives a progress
line on stderr (shiphil.progress).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from shipbase.errors import RunError
from shiphil.metrics import tracking_metrics
from shiphil.progress import make as make_progress
from shiphil import stopping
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
) -> dict:
    """Run both processes; return {"autopilot": npz dict, "emulator": npz dict, "wall_s", ...}.

    With ``rrd``, both record with one recording id to their own .rrd, merged
    into ``rrd`` when they have stopped, whatever the reason; with ``viewer``,
    both stream to that Rerun viewer instead.

    ``link="can"`` (or the scenario's ``hil.command_link``) sends the commands
    over the scenario's CAN bus; on the host-local interface each run gets a
    channel of its own. Every CAN frame is logged to ``can_log`` (default:
    beside the recording, ``RUN.asc``).

    ``progress=True`` prints a progress line on stderr (shiphil.progress) from
    the sim time the autopilot reaches (its ``--progress-file``, written about
    once a second); a Progress is reported into; False (default) is silent.
    """
    link = link or scenario.hil.command_link
    if link == "can":  # a mistake in [can] is the user's: exit 2 before anything starts
        from shiphil.can_setup import check_can

        check_can(scenario, str(scenario_path))
    port = free_udp_port()
    duration = duration_s or scenario.duration_s
    tmp = Path(tempfile.mkdtemp(prefix="shiphil-"))
    ap_hist, emu_hist = tmp / "autopilot.npz", tmp / "emulator.npz"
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
              "--connect", f"udpin:127.0.0.1:{port}", "--controller", controller, "--history", str(ap_hist)]  # fmt: skip
    emu_cmd = [sys.executable, "-m", "shiphil.emulator_app", *common, "--duration", repr(emu_duration),
               "--connect", f"udpout:127.0.0.1:{port}", "--history", str(emu_hist)]  # fmt: skip
    if sensors:  # the emulator draws the noise, the autopilot's filter knows the profile
        emu_cmd += ["--sensors", sensors]
        ap_cmd += ["--sensors", sensors]
    if state_filter:
        ap_cmd += ["--filter", state_filter]
    if prog is not None:  # the autopilot's mission runs the run's duration: its time is the progress
        ap_cmd += ["--progress-file", str(progress_file)]
    if link == "can":
        can_args = ["--link", "can"]
        if can_channel is not None:
            can_args += ["--can-channel", can_channel]
        elif scenario.can.interface in ("local", "shiphil-local"):  # a bus of this run's own
            can_args += ["--can-channel", f"run-{os.getpid()}-{port}"]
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
    parts = []
    if rrd is not None or viewer is not None:
        from shiphil.recording import new_recording_id

        rid = new_recording_id()
        for cmd, name in ((ap_cmd, "autopilot"), (emu_cmd, "emulator")):
            cmd += ["--recording-id", rid]
            if viewer is not None:
                cmd += ["--viewer", viewer]
            else:
                part = tmp / f"{name}.rrd"
                parts.append(part)
                cmd += ["--rrd", str(part)]
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(extra_env or {}))
    procs: list[subprocess.Popen] = []
    held = None  # the signal handlers set aside while a stopped run cleans up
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
        ap = stopping.spawn(ap_cmd, stderr=err_files[0], stdout=subprocess.DEVNULL, env=env)
        procs.append(ap)
        time.sleep(0.05)
        emu = stopping.spawn(emu_cmd, stderr=err_files[1], stdout=subprocess.DEVNULL, env=env)
        procs.append(emu)
        end = time.monotonic() + limit
        stopped_vessel = False
        next_progress = 0.0
        while any(p.poll() is None for p in procs):
            if prog is not None and time.monotonic() >= next_progress:
                next_progress = time.monotonic() + 0.5
                sim = read_progress(progress_file)
                if sim is not None:
                    prog.update(sim)
            if time.monotonic() > end:
                raise BridgeError(f"run did not finish within {limit:.0f} s")
            for p in procs:  # a failed child stops the other
                if p.poll() not in (None, 0):
                    first_failed = first_failed or p  # the cause, not the child we then stop
                    _terminate(procs)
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
        _terminate(procs)
        _report_unclean_stops(procs, err_files)
        raise
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        if prog is not None:
            sim = read_progress(progress_file)
            if all(p.returncode == 0 for p in procs) and len(procs) == 2 and held is None:
                sim = duration  # the last step ran from duration - Ts to the end (not when stopped)
            if sim is not None:
                prog.update(sim)
            prog.done()
            for f in (progress_file, Path(f"{progress_file}.tmp")):
                f.unlink(missing_ok=True)
        if parts:  # merged even when the run failed or was stopped: the evidence
            from shiphil.recording import merge, wait_complete

            # a child killed hard leaves its recorder finishing the part: wait for it
            wait_complete(parts)
            present = [pt for pt in parts if pt.exists()]
            if present:
                merge(present, rrd)
            for pt in parts:
                pt.unlink(missing_ok=True)
                Path(str(pt) + ".done").unlink(missing_ok=True)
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
            raise BridgeError("; ".join([msg, *others]))
    out = {"autopilot": dict(np.load(ap_hist)), "emulator": dict(np.load(emu_hist)), "wall_s": wall,
           "stderr": errs, "duration_s": duration,
           "command_profile": profile or scenario.hil.command_profile,
           "sensors": sensors or scenario.hil.sensors,
           "state_filter": state_filter or scenario.hil.state_filter,
           "command_link": link, "can_log": str(can_log) if link == "can" and can_log is not None else None}  # fmt: skip
    out["rrd"] = str(rrd) if rrd is not None else None
    out["tlogs"] = tlogs
    for f in (ap_hist, emu_hist):
        f.unlink(missing_ok=True)
    tmp.rmdir()
    return out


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


def summarise(run: dict, scenario, controller: str, mode: str) -> dict:
    m = merged(run)
    a = run["autopilot"]
    t = m["ap_t"]
    err = np.hypot(m["true_x"] - m["ap_x_d"], m["true_y"] - m["ap_y_d"])
    metrics = tracking_metrics(
        t, err, m["true_tau_u"], m["true_tau_r"], m["ap_saturated"] > 0.5, scenario.metrics.convergence_band_m
    )
    late = a["lateness_ms"]
    comp = a["compute_us"]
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
        "timing": {
            # simulated time over the wall time of the emulator's loop (from the
            # first command on); "end_to_end_factor" includes process start-up
            "realtime_factor": sim / float(run["emulator"]["loop_wall_s"]),
            "end_to_end_factor": sim / run["wall_s"],
            "lateness_ms": {
                "p50": float(np.percentile(late, 50)),
                "p99": float(np.percentile(late, 99)),
                "max": float(late.max()),
            },
            "compute_us": {"p50": float(np.percentile(comp, 50)), "p99": float(np.percentile(comp, 99))},
            "overruns": int(a["overruns"]),
            # vessel side: a state sample sent -> the command answering it received
            "sensor_to_command_ms": _percentiles(run["emulator"].get("latency_ms")),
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
        },
        **({"can": _can_summary(run)} if run.get("command_link") == "can" else {}),
    }


def _can_summary(run: dict) -> dict:
    """CAN counters of both sides: autopilot ("can_*") and vessel nodes ("node_*")."""
    out: dict = {"log": run.get("can_log")}
    for side, prefix in (("autopilot", ""), ("emulator", "node_")):
        for k, v in run[side].items():
            if k.startswith("can_") and np.ndim(v) == 0:
                out[prefix + k[4:]] = int(v)
    return out
