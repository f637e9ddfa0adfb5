"""Benchmarks (``make bench``): prints numbers, asserts nothing.

Targets (issue 2): NFTSMC step median < 20 us; plant RK4 step median < 20 us;
the 150 s straight-line offline run at 100 Hz < 1 s.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from autopilot.controller import Measured, make_controller  # noqa: E402
from plant_emulator.environment import EnvironmentModel  # noqa: E402
from plant_emulator.model import Loads, ShipParams, ShipState, rk4_step  # noqa: E402
from shiphil.config import load_scenario  # noqa: E402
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


if __name__ == "__main__":
    main()
