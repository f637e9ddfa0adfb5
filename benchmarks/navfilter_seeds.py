"""paper_line with rtk-ins over several seeds: the EKF against the raw INS output.

The single-sample final error of one run is dominated by the drawn GNSS bias
(rtk-ins: 0.01 m per axis) and the sample's noise; over seeds 0..N-1 this
reports, for ``state_filter`` "none" and "auto" (the EKF), the mean and the
spread of the final error, the RMS error after 60 s, the convergence time
and the saturation fraction. Usage::

    python benchmarks/navfilter_seeds.py [N] [scenario] [sensors]
"""

from __future__ import annotations

import sys
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shipbase.config import load_scenario  # noqa: E402
from shiphil.offline import run_offline  # noqa: E402


def run(args):
    scenario, sensors, ctrl, filt, seed = args
    sc = load_scenario(ROOT / "configs" / "scenarios" / f"{scenario}.toml").model_copy(update={"seed": seed})
    h = run_offline(sc, ctrl, sensors=sensors, state_filter=filt)
    m = h.metrics()
    e, t = h.position_error(), h["t"]
    return (m["final_error_m"], float(np.sqrt(np.mean(e[t >= 60.0] ** 2))), m["convergence_time_s"],
            m["saturation_fraction"], float(np.mean(e[t >= 140.0])))


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    scenario = sys.argv[2] if len(sys.argv) > 2 else "paper_line"
    sensors = sys.argv[3] if len(sys.argv) > 3 else "rtk-ins"
    jobs = [(scenario, sensors, c, f, s) for c in ("nftsmc", "smc") for f in ("none", "auto") for s in range(n)]
    with Pool(2) as p:
        res = p.map(run, jobs)
    for i in range(0, len(jobs), n):
        c, f = jobs[i][2], jobs[i][3]
        r = np.array([[np.nan if v is None else v for v in row] for row in res[i:i + n]], dtype=float)
        names = ("final error (m)", "RMS error after 60 s (m)", "convergence time (s)", "saturation",
                 "mean error 140-150 s (m)")
        print(f"{scenario} {sensors} {c} state_filter={f}: " + "; ".join(
            f"{nm} {np.nanmean(r[:, j]):.4g} +- {np.nanstd(r[:, j]):.2g}" for j, nm in enumerate(names)))


if __name__ == "__main__":
    main()
