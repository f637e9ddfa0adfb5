"""Benchmarks (``make bench``): prints numbers, asserts nothing, and writes
every number to one JSON file, benchmarks/results/latest.json (benchjson.py:
each a named entry with its value, unit, target and whether it is met, with
the machine, the date and the git commit); benchmarks/readme_table.py renders
the README's table from it.

Targets (issue 2): NFTSMC step median < 20 us; plant RK4 step median < 20 us;
the 150 s straight-line offline run at 100 Hz < 1 s. Lockstep: >= 50x real
time, and a step <= 2.5x this machine's floor (udp_floor.py: a bare UDP
ping-pong between two processes, blocking, one on each core).

``--no-bridge``: skip the two-process runs; ``--lockstep [RUNS]``: only the
floor and the lockstep throughput, RUNS runs (default 3) and their median;
``--profile``: only where a lockstep step's time goes (lockstep_profile.py);
``--campaign``: only the campaign throughput (campaign_bench.py: 400 offline
runs serial vs Ray, a 20-run lockstep campaign), which `make bench` also runs
at the end; ``--impair [--quick]``: only the impairment matrix
(impair_matrix.py), which `make bench` also runs. ``--json PATH``: write the JSON there (a full run writes
benchmarks/results/latest.json; a partial one only with --json).
"""

from __future__ import annotations

import json
import statistics
import sys

import numpy as np
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import benchjson as bench  # noqa: E402  (benchmarks/ is on sys.path when this file runs)
from benchjson import record  # noqa: E402

from autopilot.controller import Measured  # noqa: E402
from autopilot.controllers import make_controller  # noqa: E402
from plant_emulator.environment import EnvironmentModel  # noqa: E402
from plant_emulator.model import Loads, ShipParams, ShipState, rk4_step  # noqa: E402
from shipbase.config import load_scenario  # noqa: E402
from shiphil.offline import run_offline  # noqa: E402


def per_call_us(fn, n: int = 20000, repeats: int = 7) -> tuple[float, float]:
    """Median and p90 over ``repeats`` batches of ``n`` calls, per call in us."""
    batches = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        batches.append((time.perf_counter_ns() - t0) / n / 1e3)
    batches.sort()
    return statistics.median(batches), batches[int(0.9 * (len(batches) - 1))]


def main() -> None:
    sc = load_scenario(ROOT / "configs/scenarios/paper_line.toml")
    traj = sc.make_trajectory()
    ref = traj.sample(30.0)
    meas = Measured(ref.x + 0.3, ref.y - 0.2, 0.1, 9.8, 0.05, 0.001)
    print(f"python {sys.version.split()[0]}")
    for kind in ("nftsmc", "smc"):
        c = make_controller(kind, sc.controller, sc.vessel)
        st = c.initial_state(2e5)
        med, p90 = per_call_us(lambda: c.step(st, ref, meas, 0.02))
        print(f"{kind} step: median {med:.2f} us (p90 of batches {p90:.2f} us)   target < 20 us")
        record(f"micro.{kind}_step", med, "us", f"{kind} step (median)", target=("<", 20.0), p90_of_batches_us=p90)
    med, _ = per_call_us(lambda: traj.sample(30.0))
    print(f"trajectory sample (line): median {med:.2f} us")
    record("micro.trajectory_sample_line", med, "us", "trajectory sample (line)")
    robust_steps(sc, ref, meas)

    p = ShipParams.from_config(sc.vessel)
    env = EnvironmentModel.from_config(sc.environment)
    s = ShipState(0.0, 0.0, 0.1, 9.0, 0.1, 0.01)

    def loads_at(dt, t=30.0):
        wu, wv, wr = env.paper_forces(t + dt)
        return Loads(2e5, 1e5, 0.0, wu, wv, wr, 0.0, 0.0)

    med, p90 = per_call_us(lambda: rk4_step(p, s, 0.01, loads_at))
    print(f"plant RK4 step (with paper disturbance): median {med:.2f} us (p90 {p90:.2f} us)   target < 20 us")
    record("micro.plant_rk4_step", med, "us", "plant RK4 step, with the paper's disturbance (median)",
           target=("<", 20.0), p90_of_batches_us=p90)

    sc100 = load_scenario(ROOT / "configs/scenarios/paper_line.toml", control_rate_hz=100.0)
    for kind in ("nftsmc", "smc"):
        walls = []
        for _ in range(3):
            t0 = time.perf_counter()
            run_offline(sc100, kind)
            walls.append(time.perf_counter() - t0)
        print(f"offline paper_line 150 s at 100 Hz, {kind}: median {statistics.median(walls):.3f} s "
              f"(min {min(walls):.3f} s, {150.0 / statistics.median(walls):.0f}x real time)   target < 1 s")
        record(f"micro.offline_paper_line_100hz_{kind}", statistics.median(walls), "s",
               f"offline paper_line 150 s at 100 Hz, {kind} (median of 3)", target=("<", 1.0),
               min_s=min(walls), realtime_factor=150.0 / statistics.median(walls))


def robust_steps(sc, ref, meas) -> None:
    """Issue 10: the controller step with the disturbance observer <= 20 us,
    the navigation filter step <= 30 us; and the whole autopilot core step."""
    from autopilot.controller import StepContext
    from autopilot.core import AutopilotCore
    from autopilot.navfilter import NavMeasurement
    from autopilot.observer import DisturbanceObserver

    obs = DisturbanceObserver.from_config(sc.controller.observer, sc.vessel)
    ost = obs.store(obs.update(obs.initial(), 0.1, 9.8, 0.05, 0.001, 0.02), 9.79, 0.05, 0.001, 2e5, 1e4)
    for kind in ("nftsmc", "smc"):
        c = make_controller(kind, sc.controller, sc.vessel)
        st = c.initial_state(2e5)

        def step():
            o = obs.update(ost, meas.psi, meas.u, meas.v, meas.r, 0.02)
            out = c.step(st, ref, meas, 0.02, StepContext(o.loads, o.rates, None, 0.0, -2e6, 2e6, 0.2))
            obs.store(o, meas.u, meas.v, meas.r, out.command.tau_u_N, out.command.tau_r_Nm)

        med, p90 = per_call_us(step)
        print(f"{kind} step with the disturbance observer (robust): median {med:.2f} us (p90 {p90:.2f} us)"
              f"   target <= 20 us")
        record(f"micro.{kind}_step_robust", med, "us", f"{kind} step with the disturbance observer (median)",
               target=("<=", 20.0), p90_of_batches_us=p90)
    # the core and the filter stepped along a real run's measurements (repeating
    # one sample would look like a frozen sensor to the filter)
    from shiphil.offline import run_offline

    h = run_offline(sc.model_copy(update={"duration_s": 60.0}), "nftsmc", sensors="rtk-ins")
    ms = [Measured(*(float(h[f"est_{k}"][i]) for k in ("x", "y", "psi", "u", "v", "r"))) for i in range(len(h["t"]))]
    ts = [float(t) for t in h["t"]]
    for sensors in ("none", "rtk-ins"):
        for act in ("ideal", "propeller_rudder"):
            s2 = sc.model_copy(update={"actuators": act})
            core = AutopilotCore.from_scenario(s2, "nftsmc", sensors=sensors)
            per = []
            for _ in range(3):
                cs = core.initial()
                t0 = time.perf_counter_ns()
                for m, t in zip(ms, ts):
                    cs, _ = core.step(cs, m, t)
                per.append((time.perf_counter_ns() - t0) / len(ms) / 1e3)
            print(f"autopilot core step (filter, observer, supervisor, nftsmc, allocation), sensors {sensors}, "
                  f"{act}: median {statistics.median(per):.2f} us")
            record(f"micro.core_step_{sensors.replace('-', '_')}_{act}", statistics.median(per), "us",
                   f"autopilot core step, sensors {sensors}, {act} (median of 3 passes)", readme=True)
    core = AutopilotCore.from_scenario(sc, "nftsmc", sensors="rtk-ins")
    ekf = core.filter
    zs = [NavMeasurement(*m) for m in ms]
    per = []
    for _ in range(5):
        est = ekf.initial(zs[0])
        t0 = time.perf_counter_ns()
        for z in zs[1:]:
            est, _ = ekf.step(est, z, 2e5, 1e4)
        per.append((time.perf_counter_ns() - t0) / (len(zs) - 1) / 1e3)
    print(f"navigation EKF step (position, heading, velocity, yaw rate): median {statistics.median(per):.2f} us"
          f"   target <= 30 us")
    record("micro.navigation_ekf_step", statistics.median(per), "us",
           "navigation EKF step along a closed-loop RTK-INS run (median of 5 passes)", target=("<=", 30.0))


def lockstep(runs: int = 3) -> float:
    """Only the lockstep throughput (issue 3: >= 50x): ``runs`` runs of
    paper_line with the scenario's sensors, each value and the median; the
    median us per step (the emulator's loop wall time over its steps)."""
    from shiphil.bridge import run_bridge, summarise

    path = ROOT / "configs/scenarios/paper_line.toml"
    sc = load_scenario(path)
    factors = []
    for _ in range(runs):
        summ = summarise(run_bridge(str(path), sc, "lockstep", "nftsmc"), sc, "nftsmc", "lockstep")
        factors.append(summ["timing"]["realtime_factor"])
    med = statistics.median(factors)
    us = 1e6 * sc.control_period_s / med
    print(f"lockstep paper_line 150 s, sensors {sc.hil.sensors}: median {med:.1f}x real time (loop) over {runs} runs "
          f"({', '.join(f'{f:.1f}' for f in factors)}); {us:.0f} us per step   "
          f"target >= 50x")
    record("lockstep.realtime_factor", med, "x", f"lockstep paper_line 150 s, sensors {sc.hil.sensors}: real time "
           f"factor (loop, median of {runs})", target=(">=", 50.0), runs=factors)
    record("lockstep.us_per_step", us, "us", f"lockstep paper_line, sensors {sc.hil.sensors}: us per step "
           f"(loop wall over steps, median of {runs})", readme=True)
    return us


def floor() -> dict:
    """This machine's floor for a lockstep step (udp_floor.py), every variant."""
    import udp_floor

    out, back = udp_floor.lockstep_sizes()
    found = {}
    for variant, pin in udp_floor.VARIANTS:
        r = udp_floor.measure(variant, pin, out=out, back=back)
        print(udp_floor.describe(r))
        key = f"{variant}_{r['placement']}"
        found[key] = r
        what = {"cross": "one process on each core", "same": "both on one core",
                "unpinned": "where the scheduler puts them"}[r["placement"]]
        record(f"floor.udp_{key}", r["median_us"], "us",
               f"UDP ping-pong floor, {variant}, {what} ({out} B out, {back} B back): median round trip",
               readme=len(found) == 1 or variant == "spin", **{k: v for k, v in r.items() if k != "median_us"})
    return found


def floor_and_lockstep(runs: int = 3) -> None:
    """The floor, the lockstep step, and their ratio (target <= 2.5x): the
    floor is the first variant of udp_floor.VARIANTS (blocking, one process on
    each core); the ratios to the others are recorded beside it."""
    import udp_floor

    fl = floor()
    us = lockstep(runs)
    primary = "_".join(p or "unpinned" for p in udp_floor.VARIANTS[0])
    for key, r in fl.items():
        ratio = us / r["median_us"]
        first = key == primary
        record(f"lockstep.ratio_to_floor{'' if first else '_' + key}", ratio, "x",
               f"lockstep us per step / floor ({key.replace('_', ', ')})", target=("<=", 2.5) if first else None,
               readme=first or key.startswith("spin"), floor_us=r["median_us"], lockstep_us=us)
        if first:
            print(f"lockstep step / floor (blocking, one process on each core): {us:.0f} / {r['median_us']:.1f} us = "
                  f"{ratio:.2f}x   target <= 2.5x: {bench.status(ratio <= 2.5)}")
        else:
            print(f"  against the floor {key.replace('_', ', ')} ({r['median_us']:.1f} us): {ratio:.1f}x")


def profile() -> None:
    """Where a lockstep step's time goes (lockstep_profile.py); the breakdown
    goes to the JSON's details, its headline figures to the results."""
    import lockstep_profile

    try:
        r = lockstep_profile.run()
    except Exception as exc:  # a hook broken by a rewrite must not cost the rest of the bench
        print(f"lockstep profile failed: {exc}")
        bench.detail("lockstep_profile", {"error": str(exc)})
        return
    bench.detail("lockstep_profile", r)
    for k, v in r["timeline"].items():
        what = "lockstep step" if k == "step" else f"lockstep step, {k.replace('_', ' ')}"
        record(f"profile.{k}_median", v["median_us"], "us", f"{what} (median, timeline run)", readme=True,
               mean_us=v["mean_us"], n=v["n"])
    for k, v in r["by_category"].items():
        record("profile." + k.replace(": ", ".").replace(" ", "_").replace("/", "_"), v, "us",
               f"lockstep step, {k} (component run)")
    import hotpath_alternatives

    print("what the proposals of benchmarks/README.md would save (prototypes, one process):")
    for key, what, today, sketch in hotpath_alternatives.main():
        record(f"alternatives.{key}", today - sketch, "us", f"{what}: saved a call", today_us=today,
               sketch_us=sketch)


def bridge() -> None:
    """Issue 3 targets: lockstep >= 50x real time (aim 200x); realtime at 50 Hz
    for 60 s: lateness p99 < 1 ms, max < 5 ms; sensor-to-command p99 < 2 ms."""
    from shiphil.bridge import run_bridge, summarise

    path = ROOT / "configs/scenarios/paper_line.toml"
    sc = load_scenario(path)
    for sensors in ("none", "rtk-ins"):
        summ = summarise(run_bridge(str(path), sc, "lockstep", "nftsmc", sensors=sensors), sc, "nftsmc", "lockstep")
        tm = summ["timing"]
        print(f"lockstep paper_line 150 s, sensors {sensors}: {tm['realtime_factor']:.1f}x real time "
              f"(loop), {tm['end_to_end_factor']:.1f}x with process start-up; "
              f"state-to-command {tm['sensor_to_command_ms']['p50']:.3f} ms p50   target >= 50x")
        key = sensors.replace("-", "_")
        record(f"bridge.lockstep_{key}.realtime_factor", tm["realtime_factor"], "x",
               f"lockstep paper_line 150 s, sensors {sensors}: real time factor (loop)", target=(">=", 50.0),
               end_to_end_factor=tm["end_to_end_factor"])
        record(f"bridge.lockstep_{key}.state_to_command_p50", tm["sensor_to_command_ms"]["p50"], "ms",
               f"lockstep, sensors {sensors}: state-to-command p50")
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="shiphil-bench-"))
    factors = {"off": [], "on": []}
    for rep in range(3):
        for mode in ("off", "on"):
            rrd = tmp / f"ls{rep}.rrd" if mode == "on" else None
            summ = summarise(run_bridge(str(path), sc, "lockstep", "nftsmc", rrd=rrd), sc, "nftsmc", "lockstep")
            factors[mode].append(summ["timing"]["realtime_factor"])
    off, on = np.median(factors["off"]), np.median(factors["on"])
    print(f"lockstep with Rerun recording: {on:.1f}x vs {off:.1f}x without (median of 3): "
          f"{100 * (1 - on / off):.1f}% slower   target within 10%")
    record("bridge.lockstep_recording_slowdown", 100 * (1 - on / off), "%",
           "lockstep with a Rerun recording: slower than without (median of 3)", target=("<=", 10.0),
           with_recording_x=float(on), without_x=float(off), runs_on=factors["on"], runs_off=factors["off"])
    for rec in (False, True):
        rrd = tmp / "rt.rrd" if rec else None
        summ = summarise(run_bridge(str(path), sc, "realtime", "nftsmc", duration_s=60.0, rrd=rrd), sc, "nftsmc",
                         "realtime")
        tm = summ["timing"]
        lat, s2c = tm["lateness_ms"], tm["sensor_to_command_ms"]
        tag = "recording on" if rec else "recording off"
        print(f"realtime 60 s at 50 Hz, {tag}: lateness p50 {lat['p50']:.3f} p99 {lat['p99']:.3f} max "
              f"{lat['max']:.3f} ms (targets p99 < 1, max < 5); overruns {tm['overruns']}, "
              f"steps skipped {tm['steps_skipped']} (longest hold-up {tm['held_up_max_ms']:.1f} ms); "
              f"compute p99 {tm['compute_us']['p99']:.0f} us")
        print(f"  sensor-to-command (vessel side): p50 {s2c['p50']:.3f} p99 {s2c['p99']:.3f} max {s2c['max']:.3f} ms "
              f"(target p99 < 2)")
        key = "recording" if rec else "plain"
        what = f"realtime 60 s at 50 Hz, {tag}"
        record(f"bridge.realtime_{key}.lateness_p99", lat["p99"], "ms", f"{what}: lateness p99", target=("<", 1.0),
               p50=lat["p50"])
        record(f"bridge.realtime_{key}.lateness_max", lat["max"], "ms", f"{what}: lateness max", target=("<", 5.0))
        record(f"bridge.realtime_{key}.overruns", tm["overruns"], "", f"{what}: overruns",
               steps_skipped=tm["steps_skipped"], held_up_max_ms=tm["held_up_max_ms"])
        record(f"bridge.realtime_{key}.compute_p99", tm["compute_us"]["p99"], "us", f"{what}: compute p99")
        record(f"bridge.realtime_{key}.state_to_command_p99", s2c["p99"], "ms",
               f"{what}: state-to-command p99 (vessel side)", target=("<", 2.0), p50=s2c["p50"], max=s2c["max"])


def _json_path(argv: list[str]) -> Path | None:
    if "--json" in argv:
        i = argv.index("--json")
        if i + 1 >= len(argv):
            raise SystemExit("run.py: --json needs a path")
        return Path(argv[i + 1])
    return None


def _finish(path: Path | None) -> None:
    if path is None:
        return
    out = bench.RESULTS.write(path)
    shown = out.resolve().relative_to(ROOT) if out.resolve().is_relative_to(ROOT) else out
    n = len(bench.RESULTS.entries)
    missed = [k for k, e in bench.RESULTS.entries.items() if e["met"] is False]
    print(f"{n} results written to {shown}; targets not met: {', '.join(missed) if missed else 'none'}")
    cpu = json.loads(out.read_text())["run"].get("cpu")
    if cpu:  # a shared virtual machine's timing figures compare only at a similar share
        print(f"the machine's CPU over the run: {cpu['busy_s']:g} s run, {cpu['steal_s']:g} s stolen by the "
              f"hypervisor ({100 * cpu['steal_share']:.0f} % of what it wanted)")


if __name__ == "__main__":
    import campaign_bench  # benchmarks/ is on sys.path when this file runs

    argv = sys.argv[1:]
    bench.RESULTS.argv = argv
    json_path = _json_path(argv)
    if "--campaign" in argv:  # only the campaign throughput
        bench.sections(1)
        bench.section("campaigns (about 4 minutes)", "campaign")
        campaign_bench.main()
        _finish(json_path)
        sys.exit(0)
    if "--impair" in argv:  # only the impairment matrix
        import impair_matrix

        sys.exit(impair_matrix.main([a for a in argv if a != "--impair"]))
    if "--lockstep" in argv:  # --lockstep [RUNS]: only the floor and the lockstep throughput
        i = argv.index("--lockstep")
        n = argv[i + 1] if len(argv) > i + 1 else ""
        bench.sections(1)
        bench.section("floor (bare UDP ping-pong) and lockstep", "lockstep")
        floor_and_lockstep(int(n) if n.isdigit() else 3)
        _finish(json_path)
        sys.exit(0)
    if "--profile" in argv:  # only where a lockstep step's time goes
        bench.sections(1)
        bench.section("lockstep profile (both processes)", "profile")
        profile()
        _finish(json_path)
        sys.exit(0)
    bridges = "--no-bridge" not in argv
    bench.sections(8 if bridges else 2)
    bench.section("micro-benchmarks: controllers, core, EKF, plant, offline runs", "micro")
    main()
    if bridges:
        bench.section("floor (bare UDP ping-pong) and lockstep (3 runs)", "lockstep")
        floor_and_lockstep(3)
        bench.section("lockstep profile (both processes, 2 runs)", "profile")
        profile()
        bench.section("bridge: lockstep, recording, realtime (about 5 minutes)", "bridge")
        bridge()
    import can_bench  # benchmarks/ is on sys.path when this file runs

    bench.section("CAN codecs and local bus", "can")
    can_bench.codecs()
    if bridges:
        bench.section("CAN runs: lockstep and realtime over MAVLink, CAN, DroneCAN", "can")
        can_bench.runs()
        bench.section("campaigns: offline serial vs Ray, lockstep (about 4 minutes)", "campaign")
        campaign_bench.main()
        import impair_matrix  # the impairment matrix (README "Impairment"): also its own JSON

        bench.section("impairment matrix: paper_line realtime through the proxy (about 7 minutes)", "impair")
        impair_matrix.matrix()
        impair_matrix.write(standalone=False)
    _finish(json_path or (bench.LATEST if bridges else None))
