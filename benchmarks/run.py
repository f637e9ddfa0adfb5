"""Benchmarks (``make bench``): prints numbers, asserts nothing.

Targets (issue 2): NFTSMC step median < 20 us; plant RK4 step median < 20 us;
the 150 s straight-line offline run at 100 Hz < 1 s.

``--no-bridge``: skip the two-process runs; ``--lockstep [RUNS]``: only the
lockstep throughput, RUNS runs (default 3) and their median; ``--campaign``:
only the campaign throughput (campaign_bench.py: 400 offline runs serial vs
Ray, a 20-run lockstep campaign), which `make bench` also runs at the end.
"""

from __future__ import annotations

import statistics
import sys

import numpy as np
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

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
    med, _ = per_call_us(lambda: traj.sample(30.0))
    print(f"trajectory sample (line): median {med:.2f} us")
    robust_steps(sc, ref, meas)

    p = ShipParams.from_config(sc.vessel)
    env = EnvironmentModel.from_config(sc.environment)
    s = ShipState(0.0, 0.0, 0.1, 9.0, 0.1, 0.01)

    def loads_at(dt, t=30.0):
        wu, wv, wr = env.paper_forces(t + dt)
        return Loads(2e5, 1e5, 0.0, wu, wv, wr, 0.0, 0.0)

    med, p90 = per_call_us(lambda: rk4_step(p, s, 0.01, loads_at))
    print(f"plant RK4 step (with paper disturbance): median {med:.2f} us (p90 {p90:.2f} us)   target < 20 us")

    sc100 = load_scenario(ROOT / "configs/scenarios/paper_line.toml", control_rate_hz=100.0)
    for kind in ("nftsmc", "smc"):
        walls = []
        for _ in range(3):
            t0 = time.perf_counter()
            run_offline(sc100, kind)
            walls.append(time.perf_counter() - t0)
        print(f"offline paper_line 150 s at 100 Hz, {kind}: median {statistics.median(walls):.3f} s "
              f"(min {min(walls):.3f} s, {150.0 / statistics.median(walls):.0f}x real time)   target < 1 s")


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


def lockstep(runs: int = 3) -> None:
    """Only the lockstep throughput (issue 3: >= 50x): ``runs`` runs of
    paper_line with the scenario's sensors, each value and the median."""
    from shiphil.bridge import run_bridge, summarise

    path = ROOT / "configs/scenarios/paper_line.toml"
    sc = load_scenario(path)
    factors = []
    for _ in range(runs):
        summ = summarise(run_bridge(str(path), sc, "lockstep", "nftsmc"), sc, "nftsmc", "lockstep")
        factors.append(summ["timing"]["realtime_factor"])
    med = statistics.median(factors)
    print(f"lockstep paper_line 150 s, sensors {sc.hil.sensors}: median {med:.1f}x real time (loop) over {runs} runs "
          f"({', '.join(f'{f:.1f}' for f in factors)}); {1e6 * sc.control_period_s / med:.0f} us per step   "
          f"target >= 50x")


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
    for rec in (False, True):
        rrd = tmp / "rt.rrd" if rec else None
        summ = summarise(run_bridge(str(path), sc, "realtime", "nftsmc", duration_s=60.0, rrd=rrd), sc, "nftsmc",
                         "realtime")
        tm = summ["timing"]
        lat, s2c = tm["lateness_ms"], tm["sensor_to_command_ms"]
        tag = "recording on" if rec else "recording off"
        print(f"realtime 60 s at 50 Hz, {tag}: lateness p50 {lat['p50']:.3f} p99 {lat['p99']:.3f} max "
              f"{lat['max']:.3f} ms (targets p99 < 1, max < 5); overruns {tm['overruns']}; "
              f"compute p99 {tm['compute_us']['p99']:.0f} us")
        print(f"  sensor-to-command (vessel side): p50 {s2c['p50']:.3f} p99 {s2c['p99']:.3f} max {s2c['max']:.3f} ms "
              f"(target p99 < 2)")


if __name__ == "__main__":
    import campaign_bench  # benchmarks/ is on sys.path when this file runs

    if "--campaign" in sys.argv:  # only the campaign throughput
        campaign_bench.main()
        sys.exit(0)
    if "--lockstep" in sys.argv:  # --lockstep [RUNS]: only the lockstep throughput
        i = sys.argv.index("--lockstep")
        n = sys.argv[i + 1] if len(sys.argv) > i + 1 else ""
        lockstep(int(n) if n.isdigit() else 3)
        sys.exit(0)
    main()
    if "--no-bridge" not in sys.argv:
        bridge()
    import can_bench  # benchmarks/ is on sys.path when this file runs

    can_bench.codecs()
    if "--no-bridge" not in sys.argv:
        can_bench.runs()
        campaign_bench.main()
