"""Where a lockstep step's time goes, in both processes (part of `make bench`;
``python benchmarks/lockstep_profile.py`` alone).

Runs paper_line in lockstep as ``shiphil run`` does (the autopilot listening
on a free UDP port of 127.0.0.1, the emulator sending to it), but each process
started through this file, which wraps the functions of the step with timers
before calling the process's own ``main`` (nothing under autopilot/,
plant_emulator/, drivers/ is edited; a hook whose target has gone is skipped
with a warning). Two measurements per process:

* component timers: calls and exclusive time (a function's own time, its
  wrapped callees' taken out) of each wrapped function, per step, over the
  steps after a warm-up;
* a timeline: the monotonic clock (the same in both processes on Linux) just
  before every datagram sent and just after every datagram read, so a step
  splits into the autopilot's critical path (state read -> command sent), the
  emulator's (command read -> next state sent) and the two hand-overs (sent
  -> read by the peer: send and receive calls, the kernel, the wake-up).

Wrapping costs about half a microsecond a call, so the instrumented run is a
little slower than `benchmarks/run.py --lockstep`; the overhead is printed.

Each stamp also carries the loop thread's CPU clock, so each critical path has
its CPU too (``*_path_cpu``), and each process its CPU per step after the
warm-up: on a shared machine these move with the load far less than the wall
segments. ``--cpu``: only one timeline run with the spin off
(SHIPHIL_SPIN_S=0), its CPU figures as JSON (what ``ab_lockstep.py --cpu``
compares, tree against tree).
"""

from __future__ import annotations

import importlib
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WARMUP_STEPS = 200  # steps dropped (start-up, first hand-overs, caches)

# (target "module:attr.path", label, category); module-level functions are
# patched where they are used (the importing module's name)
AUTOPILOT_HOOKS = [
    ("autopilot.process:Autopilot.run_lockstep", "lockstep loop (own code)", "loop bookkeeping"),
    ("autopilot.ports:MavlinkStateSource.poll", "state source poll (own code)", "MAVLink parse"),
    ("drivers.mavlink_link:MavLink.poll", "MavLink.poll (own code: spin loop, drain)", "wait for the peer"),
    ("@poller.poll", "select.poll().poll(0) readiness checks", "wait for the peer"),
    ("@select.select", "select.select (sleep)", "wait for the peer"),
    ("@os.sched_yield", "os.sched_yield in the spin", "wait for the peer"),
    ("drivers.mavlink_link:MavLink._read", "socket recv (recvfrom)", "socket recv"),
    ("drivers.mavlink_link:decode_datagram", "decode_datagram (header walk, CRC, unpack to records)", "MAVLink parse"),
    ("drivers.mavlink_codec:StateAssembler.feed", "StateAssembler.feed (checks, pairing, estimate)", "MAVLink parse"),
    ("autopilot.process:Autopilot.step", "Autopilot.step (own code)", "controller/core"),
    ("autopilot.supervisor:VesselSupervisor.decide", "supervisor (frame, jump gate, failsafe)", "controller/core"),
    ("autopilot.process:Autopilot._poll_commands", "command port feedback (CAN nodes; MAVLink: none)", "controller/core"),
    ("autopilot.process:Autopilot._service", "vessel exchanges, link events", "controller/core"),
    ("autopilot.process:Autopilot._check_vessel", "vessel armed and in a mode that takes commands", "controller/core"),
    ("autopilot.process:Autopilot._transitions", "failsafe transitions (alarms, events)", "controller/core"),
    ("shipbase.trajectory:Line.sample", "trajectory sample (x2: step and core)", "controller/core"),
    ("autopilot.core:AutopilotCore.step", "AutopilotCore.step (own code)", "controller/core"),
    ("autopilot.core:AutopilotCore.command", "AutopilotCore.command (own code: before the send)", "controller/core"),
    ("autopilot.core:AutopilotCore.finish", "AutopilotCore.finish (own code: after the send)", "after the send"),
    ("autopilot.navfilter:NavEkf.predict_ahead", "EKF predict_ahead (prior and update made ahead)", "after the send"),
    ("autopilot.navfilter:NavEkf.step", "navigation EKF step", "controller/core"),
    ("autopilot.observer:DisturbanceObserver.update", "disturbance observer update", "controller/core"),
    ("autopilot.observer:DisturbanceObserver.store", "disturbance observer store", "controller/core"),
    ("autopilot.nftsmc:Nftsmc.step", "NFTSMC law", "controller/core"),
    ("autopilot.guidance:TurnFirst.mode", "turn-first mode", "controller/core"),
    ("autopilot.monitor:ErrorGrowthMonitor.step", "error-growth monitor", "controller/core"),
    ("autopilot.process:Autopilot._send", "Autopilot._send (own code: normalise)", "MAVLink pack"),
    ("autopilot.ports:MavlinkCommandPort.send", "command port send (normalise, frame)", "MAVLink pack"),
    ("autopilot.ports:MavlinkCommandPort.send_normalised", "command port send (frame)", "MAVLink pack"),
    ("autopilot.ports:encode_hil_actuator_values", "encode_hil_actuator_values", "MAVLink pack"),
    ("drivers.mavlink_link:MavLink.send", "socket send (sendto)", "socket send"),
    ("autopilot.process:Autopilot._row", "Autopilot._row (row append)", "after the send"),
]

EMULATOR_HOOKS = [
    ("plant_emulator.emulator:Emulator._run_lockstep", "lockstep loop (own code)", "loop bookkeeping"),
    ("plant_emulator.emulator:Emulator._heartbeat", "heartbeat, SYSTEM_TIME (1 Hz)", "loop bookkeeping"),
    ("plant_emulator.emulator:Emulator._await_answer", "_await_answer (own code)", "wait for the peer"),
    ("plant_emulator.command_sources:MavlinkCommandSource.answer", "command source answer (own code)", "MAVLink parse"),
    ("drivers.mavlink_link:MavLink.poll", "MavLink.poll (own code: spin loop, drain)", "wait for the peer"),
    ("@poller.poll", "select.poll().poll(0) readiness checks", "wait for the peer"),
    ("@select.select", "select.select (sleep)", "wait for the peer"),
    ("@os.sched_yield", "os.sched_yield in the spin", "wait for the peer"),
    ("drivers.mavlink_link:MavLink._read", "socket recv (recvfrom)", "socket recv"),
    ("drivers.mavlink_link:decode_datagram", "decode_datagram (header walk, CRC, unpack to records)", "MAVLink parse"),
    ("plant_emulator.command_sources:MavlinkCommandSource.decode", "command decode (checks)", "MAVLink parse"),
    ("plant_emulator.command_sources:MavlinkCommandSource.lockstep_demand", "demand (denormalise)", "plant step"),
    ("plant_emulator.plant:Plant.transition", "Plant.transition (own code: loads closure)", "plant step"),
    ("plant_emulator.plant:rk4_step_loads", "rk4_step_loads (x2 per step at 100 Hz physics)", "plant step"),
    ("plant_emulator.environment:EnvironmentModel.gm_step", "Gauss-Markov forces step", "plant step"),
    ("plant_emulator.emulator:Emulator._row", "Emulator._row (the row, appended after the next state)", "row appends"),
    ("plant_emulator.plant:Plant.prepare", "Plant.prepare (the environment ahead)", "before the command"),
    ("plant_emulator.emulator:Emulator._publish", "Emulator._publish (own code)", "sensor model"),
    ("plant_emulator.sensors:SensorModel.measure", "SensorModel.measure (noise, geodesy)", "sensor model"),
    ("plant_emulator.emulator:encode_state", "encode_state (4 frames)", "MAVLink pack"),
    ("plant_emulator.emulator:encode_gps", "encode_gps (every 5th step)", "MAVLink pack"),
    ("drivers.mavlink_link:MavLink.send", "socket send (sendto)", "socket send"),
]


class Timers:
    """Exclusive and inclusive time per wrapped function (a stack of callee times)."""

    def __init__(self) -> None:
        self.stats: dict[str, list[int]] = {}  # label -> [calls, inclusive ns, exclusive ns]
        self.stack: list[int] = []
        # (t_ns, +1 sent / -1 read, first frame's msgid, the thread's CPU clock ns)
        self.events: list[tuple[int, int, int, int]] = []
        self.reset_ns: int | None = None
        self.reset_cpu_ns: int | None = None
        self.last_cpu_ns = 0  # the process's CPU clock as the last step began
        self.steps_at_reset = 0
        self.steps = 0

    def wrap(self, label: str, fn):
        stats = self.stats.setdefault(label, [0, 0, 0])
        stack = self.stack
        clock = time.perf_counter_ns

        def timed(*a, **k):
            stack.append(0)
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                dt = clock() - t0
                inner = stack.pop()
                stats[0] += 1
                stats[1] += dt
                stats[2] += dt - inner
                if stack:
                    stack[-1] += dt

        timed.__wrapped__ = fn
        return timed

    def counter(self, label: str) -> list[int]:
        """Calls only (for what runs in a spin loop, where a timer would slow the spin)."""
        return self.stats.setdefault(label, [0, 0, 0])

    def reset(self) -> None:
        for s in self.stats.values():
            s[0] = s[1] = s[2] = 0
        self.reset_ns = time.perf_counter_ns()
        self.reset_cpu_ns = time.process_time_ns()
        self.steps_at_reset = self.steps

    def overhead_ns(self, n: int = 200_000) -> float:
        """What one wrapped call costs over a plain one (ns), measured here."""
        def f():
            return None

        g = Timers().wrap("x", f)
        t0 = time.perf_counter_ns()
        for _ in range(n):
            f()
        t1 = time.perf_counter_ns()
        for _ in range(n):
            g()
        t2 = time.perf_counter_ns()
        return ((t2 - t1) - (t1 - t0)) / n


def _msgid(data) -> int:
    try:
        return data[7] | (data[8] << 8) | (data[9] << 16) if len(data) >= 10 and data[0] == 0xFD else -1
    except Exception:
        return -1


def _install(timers: Timers, hooks: list, step_counter: str, timeline_only: bool = False) -> list[str]:
    """Wrap every hook's target (``timeline_only``: only the step counter,
    the datagrams sent and read); returns the hooks skipped (target not found)."""
    import drivers.mavlink_link as ml

    skipped = []
    labels = {}
    for target, label, category in hooks:
        if timeline_only and target != step_counter and not target.endswith(("MavLink.send", "MavLink._read")):
            continue
        labels[target] = (label, category)
        if target.startswith("@"):
            continue
        mod_name, attr = target.split(":")
        try:
            obj = importlib.import_module(mod_name)
            *path, name = attr.split(".")
            for p in path:
                obj = getattr(obj, p)
            fn = obj.__dict__[name] if isinstance(obj, type) else getattr(obj, name)
        except (ImportError, AttributeError, KeyError):
            skipped.append(target)
            continue
        if isinstance(fn, (staticmethod, classmethod)):
            skipped.append(target)
            continue
        wrapped = timers.wrap(label, fn)
        if target == step_counter:
            inner = wrapped

            def counted(*a, _inner=inner, **k):
                timers.steps += 1
                if timers.steps == WARMUP_STEPS:
                    timers.reset()
                timers.last_cpu_ns = time.process_time_ns()
                return _inner(*a, **k)

            wrapped = counted
        if target.endswith("MavLink.send"):
            inner_send = wrapped

            def send(self, frame, _inner=inner_send):
                timers.events.append((time.perf_counter_ns(), 1, _msgid(frame), time.thread_time_ns()))
                return _inner(self, frame)

            wrapped = send
        elif target.endswith("MavLink._read"):
            inner_read = wrapped

            def read(self, _inner=inner_read):
                data = _inner(self)
                if data:
                    timers.events.append((time.perf_counter_ns(), -1, _msgid(data), time.thread_time_ns()))
                return data

            wrapped = read
        setattr(obj, name, wrapped)
    # the wait: select and os as the link module sees them, through shims
    if "@select.select" in labels:
        real_select = ml.select
        timed_select = timers.wrap(labels["@select.select"][0], real_select.select)
        poll_calls = timers.counter(labels["@poller.poll"][0])

        class _Poller:  # counted, not timed: it is called in the spin
            def __init__(self):
                self._p = real_select.poll()

            def poll(self, *a, _poll_calls=poll_calls):
                _poll_calls[0] += 1
                return self._p.poll(*a)

            def register(self, *a):
                return self._p.register(*a)

        ml.select = types.SimpleNamespace(select=timed_select, poll=_Poller, POLLIN=real_select.POLLIN)
    if "@os.sched_yield" in labels:
        # timed: a yield that hands the core to another process shows here
        ml.os = types.SimpleNamespace(sched_yield=timers.wrap(labels["@os.sched_yield"][0], os.sched_yield))
    return skipped


def side(which: str, out: Path, argv: list[str], timeline_only: bool = False) -> int:
    """One process of the bridge, instrumented; writes ``out`` (JSON) at exit.
    SHIPHIL_PROFILE_TREE: the source tree to import (default: this file's)."""
    sys.path.insert(0, os.environ.get("SHIPHIL_PROFILE_TREE") or str(ROOT))
    timers = Timers()
    overhead = timers.overhead_ns()  # before the run: the machine as the run finds it
    if which == "autopilot":
        hooks, counter = AUTOPILOT_HOOKS, "autopilot.process:Autopilot.step"
        module = "shiphil.autopilot_app"
    else:
        hooks, counter = EMULATOR_HOOKS, "plant_emulator.plant:Plant.transition"
        module = "shiphil.emulator_app"
    skipped = _install(timers, hooks, counter, timeline_only)
    for s in skipped:
        print(f"lockstep_profile: {which}: hook {s} not found, skipped", file=sys.stderr)
    main = importlib.import_module(module).main
    try:
        rc = main(argv)
    finally:
        end_ns = time.perf_counter_ns()
        cats = {label: cat for _, label, cat in hooks}
        out.write_text(json.dumps({
            "side": which,
            "steps": timers.steps - timers.steps_at_reset,
            "wall_ns": end_ns - (timers.reset_ns or end_ns),
            "reset_ns": timers.reset_ns,
            # CPU from the warm-up's end to the last step's start (that many steps less one)
            "cpu_ns": timers.last_cpu_ns - (timers.reset_cpu_ns or timers.last_cpu_ns),
            "overhead_ns_per_call": min(overhead, timers.overhead_ns()),
            "stats": {k: v for k, v in timers.stats.items() if v[0]},
            "categories": cats,
            "skipped": skipped,
            "events": timers.events,
        }))
    return rc


# ---------------------------------------------------------------- the orchestrator
def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


STATE_IDS = (33, 24)  # GLOBAL_POSITION_INT, GPS_RAW_INT: the first frame of a state datagram
COMMAND_ID = 93  # HIL_ACTUATOR_CONTROLS


def _timeline(ap: dict, emu: dict) -> dict:
    """Per-step segments (us) from both processes' send/read stamps, after the
    warm-up; ``*_cpu``: the CPU the loop's thread spent on each process's
    critical path (read -> send), steady on a loaded machine where the wall
    segments are not."""
    t_from = max(ap["reset_ns"] or 0, emu["reset_ns"] or 0)

    def pick(events, direction, ids):  # (t, cpu) of the events; cpu None in a profile without it
        return [(e[0], e[3] if len(e) > 3 else None) for e in events
                if e[1] == direction and e[2] in ids and e[0] >= t_from]

    e_send = pick(emu["events"], 1, STATE_IDS)
    a_read = pick(ap["events"], -1, STATE_IDS)
    a_send = pick(ap["events"], 1, (COMMAND_ID,))
    e_read = pick(emu["events"], -1, (COMMAND_ID,))
    seg = {"handover_state": [], "autopilot_path": [], "handover_command": [], "emulator_path": [], "step": [],
           "autopilot_path_cpu": [], "emulator_path_cpu": []}
    ia = ja = je = 0
    for k in range(len(e_send) - 1):
        (s0, _), (s1, sc1) = e_send[k], e_send[k + 1]
        while ia < len(a_read) and a_read[ia][0] < s0:
            ia += 1
        while ja < len(a_send) and a_send[ja][0] < s0:
            ja += 1
        while je < len(e_read) and e_read[je][0] < s0:
            je += 1
        if ia >= len(a_read) or ja >= len(a_send) or je >= len(e_read):
            break
        (r, rc), (c, cc), (q, qc) = a_read[ia], a_send[ja], e_read[je]
        if not (s0 <= r <= c <= q <= s1):
            continue  # a resend or a heartbeat in between: not a clean step
        seg["handover_state"].append((r - s0) / 1e3)
        seg["autopilot_path"].append((c - r) / 1e3)
        seg["handover_command"].append((q - c) / 1e3)
        seg["emulator_path"].append((s1 - q) / 1e3)
        seg["step"].append((s1 - s0) / 1e3)
        if None not in (rc, cc, qc, sc1):
            seg["autopilot_path_cpu"].append((cc - rc) / 1e3)
            seg["emulator_path_cpu"].append((sc1 - qc) / 1e3)
    return {k: {"median_us": round(statistics.median(v), 2), "mean_us": round(statistics.fmean(v), 2), "n": len(v)}
            for k, v in seg.items() if v}


def _per_step(prof: dict, overhead_ns: float) -> list[dict]:
    """Per wrapped function: calls, exclusive us a step as measured, and less
    the wrappers' cost (calls x the overhead of one; timed ones only)."""
    n = max(1, prof["steps"])
    rows = []
    for label, (calls, incl, excl) in prof["stats"].items():
        own = excl - (calls * overhead_ns if incl else 0)
        rows.append({"label": label, "category": prof["categories"].get(label, "other"),
                     "calls_per_step": round(calls / n, 3), "us_per_step": round(max(0.0, own) / n / 1e3, 2),
                     "measured_us_per_step": round(excl / n / 1e3, 2),
                     "inclusive_us_per_step": round(incl / n / 1e3, 2)})
    rows.sort(key=lambda r: -r["us_per_step"])
    return rows


def _pair(path: Path, duration: float, sensors: str | None, timeline_only: bool,
          tree: Path | None = None) -> tuple[dict, dict]:
    """One lockstep run of both processes, instrumented; their profiles
    (``tree``: the source tree both import, default this file's)."""
    port = _free_port()
    tmp = Path(tempfile.mkdtemp(prefix="shiphil-profile-"))
    common = ["--config", str(path), "--mode", "lockstep", "--duration", repr(duration), "--link", "mavlink"]
    if sensors:
        common += ["--sensors", sensors]
    me = [sys.executable, str(Path(__file__).resolve())] + (["--timeline-only"] if timeline_only else [])
    ap_cmd = [*me, "--side", "autopilot", "--out", str(tmp / "ap.json"), "--", *common,
              "--connect", f"udpin:127.0.0.1:{port}", "--controller", "nftsmc"]
    emu_cmd = [*me, "--side", "emulator", "--out", str(tmp / "emu.json"), "--", *common,
               "--connect", f"udpout:127.0.0.1:{port}"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if tree is not None:
        env["SHIPHIL_PROFILE_TREE"] = str(tree)
        env["PYTHONPATH"] = str(tree)
    procs = []
    try:
        procs.append(subprocess.Popen(ap_cmd, env=env, stdout=subprocess.DEVNULL))
        time.sleep(0.05)
        procs.append(subprocess.Popen(emu_cmd, env=env, stdout=subprocess.DEVNULL))
        for p in procs:
            p.wait(timeout=60.0 + 2.0 * duration)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    try:
        if any(p.returncode != 0 for p in procs):
            raise RuntimeError(f"lockstep_profile: a process failed: exit codes {[p.returncode for p in procs]}")
        return json.loads((tmp / "ap.json").read_text()), json.loads((tmp / "emu.json").read_text())
    finally:
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()


def _us_per_step(prof: dict) -> float:
    return round(prof["wall_ns"] / max(1, prof["steps"]) / 1e3, 1)


def _cpu_us_per_step(prof: dict) -> float:
    """The process's CPU (user + system) per step after the warm-up; with the spin
    off (SHIPHIL_SPIN_S=0) only the work, not the waiting, so steady under load."""
    return round(prof.get("cpu_ns", 0) / max(1, prof["steps"] - 1) / 1e3, 1)


def run(scenario: str = "configs/scenarios/paper_line.toml", duration_s: float | None = None,
        sensors: str | None = None, quiet: bool = False) -> dict:
    """Two lockstep runs of paper_line: one with only the timeline's stamps
    (four wrapped calls a step: the real split of a step), one with every
    component timed. The breakdown as a dict (printed unless ``quiet``)."""
    sys.path.insert(0, str(ROOT))
    from shipbase.config import load_scenario

    path = ROOT / scenario
    sc = load_scenario(path)
    duration = duration_s or sc.duration_s
    ap0, emu0 = _pair(path, duration, sensors, timeline_only=True)
    ap, emu = _pair(path, duration, sensors, timeline_only=False)
    overhead = min(ap["overhead_ns_per_call"], emu["overhead_ns_per_call"])
    result = {
        "scenario": sc.name,
        "sensors": sensors or sc.hil.sensors,
        "steps": emu["steps"],
        "warmup_steps": WARMUP_STEPS,
        "timeline_run_us_per_step": _us_per_step(emu0),
        "timeline": _timeline(ap0, emu0),
        "timeline_run_cpu_us_per_step": {"autopilot": _cpu_us_per_step(ap0), "emulator": _cpu_us_per_step(emu0)},
        "spin_s": os.environ.get("SHIPHIL_SPIN_S", "default"),
        "components_run_us_per_step": _us_per_step(emu),
        "components_run_timeline": _timeline(ap, emu),
        "wrapper_overhead_ns_per_call": round(overhead),
        "autopilot": _per_step(ap, overhead),
        "emulator": _per_step(emu, overhead),
        "skipped": {"autopilot": ap["skipped"], "emulator": emu["skipped"]},
    }
    cats: dict[str, float] = {}
    for who in ("autopilot", "emulator"):
        for r in result[who]:
            key = f"{who}: {r['category']}"
            cats[key] = cats.get(key, 0.0) + r["us_per_step"]
    result["by_category"] = dict(sorted(((k, round(v, 1)) for k, v in cats.items()), key=lambda kv: -kv[1]))
    if not quiet:
        report(result)
    return result


def cpu_per_step(tree: Path | None = None, scenario: str = "configs/scenarios/paper_line.toml",
                 duration_s: float | None = None, spin_s: str = "0") -> dict:
    """One timeline-only lockstep run of ``tree`` (default this one) with the
    spin off (``spin_s``: SHIPHIL_SPIN_S, "" for the processes' default):
    CPU us per step of each process, and the timeline's medians."""
    sys.path.insert(0, str(ROOT))
    from shipbase.config import load_scenario

    path = ROOT / scenario
    duration = duration_s or load_scenario(path).duration_s
    old = os.environ.get("SHIPHIL_SPIN_S")
    if spin_s:
        os.environ["SHIPHIL_SPIN_S"] = spin_s
    else:
        os.environ.pop("SHIPHIL_SPIN_S", None)
    try:
        ap, emu = _pair(path, duration, None, True, tree)
    finally:
        if old is None:
            os.environ.pop("SHIPHIL_SPIN_S", None)
        else:
            os.environ["SHIPHIL_SPIN_S"] = old
    tl = _timeline(ap, emu)
    return {"autopilot_cpu_us": _cpu_us_per_step(ap), "emulator_cpu_us": _cpu_us_per_step(emu),
            "steps": emu["steps"], **{f"{k}_median_us": v["median_us"] for k, v in tl.items()}}


def report(r: dict) -> None:
    def line(tl):
        return ",  ".join(f"{k.replace('_', ' ')} {v['median_us']:.1f} ({v['mean_us']:.1f})" for k, v in tl.items())

    print(f"lockstep profile, {r['scenario']} (sensors {r['sensors']}), {r['steps']} steps after {r['warmup_steps']}:")
    print(f"  timeline run (stamps only), {r['timeline_run_us_per_step']:.1f} us per step (mean); "
          f"median us (mean):  {line(r['timeline'])}")
    cpu = r["timeline_run_cpu_us_per_step"]
    print(f"  timeline run, CPU per step (SHIPHIL_SPIN_S={r['spin_s']}): autopilot {cpu['autopilot']:.1f} us, "
          f"emulator {cpu['emulator']:.1f} us")
    calls = sum(x["calls_per_step"] for w in ("autopilot", "emulator") for x in r[w])
    print(f"  component run, {r['components_run_us_per_step']:.1f} us per step (mean; {calls:.0f} wrapped calls a step "
          f"at ~{r['wrapper_overhead_ns_per_call']:.0f} ns each); {line(r['components_run_timeline'])}")
    for who in ("autopilot", "emulator"):
        print(f"  {who}: exclusive us per step, less the wrappers' cost (as measured) [category; calls a step]:")
        for x in r[who]:
            if x["us_per_step"] >= 0.05 or x["measured_us_per_step"] >= 0.05:
                print(f"    {x['us_per_step']:7.2f} ({x['measured_us_per_step']:7.2f})  {x['label']}  "
                      f"[{x['category']}; {x['calls_per_step']:g}]")
    print("  by category (us per step):  " + ",  ".join(f"{k} {v:.1f}" for k, v in r["by_category"].items()))


if __name__ == "__main__":
    if "--side" in sys.argv:
        i = sys.argv.index("--side")
        which = sys.argv[i + 1]
        out = Path(sys.argv[sys.argv.index("--out") + 1])
        rest = sys.argv[sys.argv.index("--") + 1:]
        sys.exit(side(which, out, rest, timeline_only="--timeline-only" in sys.argv[:sys.argv.index("--")]))
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="configs/scenarios/paper_line.toml", help="relative to the repository")
    p.add_argument("--duration", type=float)
    p.add_argument("--sensors", choices=["none", "rtk-ins", "standalone-gnss"])
    p.add_argument("--json", metavar="PATH", help="also write the breakdown here")
    p.add_argument("--cpu", action="store_true", help="only one run, spin off: CPU us per step of each process")
    a = p.parse_args()
    if a.cpu:
        print(json.dumps(cpu_per_step(None, a.scenario, a.duration)))
        sys.exit(0)
    res = run(a.scenario, a.duration, a.sensors)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
