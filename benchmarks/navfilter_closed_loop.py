"""Closed-loop measurement of the navigation EKF inside the real autopilot core.

``shiphil.offline.run_offline`` with the vessel's sensor model (what lockstep
does, without the wire), deterministic (the scenario's seed). For each
scenario x sensor profile x controller it reports the metrics of
``RunHistory.metrics()`` (saturation_fraction: with a rudder, the steps whose
rudder demand sits at its angle or rate limit; convergence time into the 1 m
band; RMS error after convergence; final error; total variation of tau_r),
the RMS position error after 60 s, the drawn GNSS bias norm, and the
estimate's step-to-step noise in closed loop::

    n_r = RMS_k (e_r[k+1] - e_r[k]),  e_r = r_hat - r   (rad/s)   (same for v, m/s)

the part of the estimate the controller sees change from one step to the next
that the truth does not explain (for white errors it is sqrt(2) sigma).

Usage::

    python benchmarks/navfilter_closed_loop.py [--out FILE.json] [--set name=value ...]
        [--scenarios can_line,paper_line] [--sensors rtk-ins,standalone-gnss] [--ctrl nftsmc,smc]

``--set`` puts NavTuning fields into ``hil.navfilter`` (e.g. the previous
defaults, to compare). The reference ``state_filter = "none"`` runs of
paper_line rtk-ins are included.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from plant_emulator.sensors import Origin, SensorModel, get_profile  # noqa: E402
from shipbase.config import load_scenario  # noqa: E402
from shiphil.offline import run_offline  # noqa: E402


def _rms(a) -> float:
    a = np.asarray(a, dtype=float)
    return float(np.sqrt(np.mean(a * a))) if a.size else math.nan


def run_case(args) -> dict:
    scenario, sensors, ctrl, state_filter, tuning = args
    sc = load_scenario(ROOT / "configs" / "scenarios" / f"{scenario}.toml")
    if tuning:
        sc = sc.model_copy(update={"hil": sc.hil.model_copy(update={"navfilter": dict(tuning)})})
    t0 = time.process_time()
    h = run_offline(sc, ctrl, sensors=sensors, state_filter=state_filter)
    cpu = time.process_time() - t0
    m = h.metrics()
    e = h.position_error()
    t = h["t"]
    hil = sc.hil
    sst = SensorModel(get_profile(sensors), Origin(hil.origin_lat_deg, hil.origin_lon_deg, hil.origin_alt_m)
                      ).initial(np.random.default_rng([sc.seed, 1]))
    late = t >= 60.0
    er = h["est_r"] - h["r"]
    ev = h["est_v"] - h["v"]
    return {
        "scenario": scenario, "sensors": sensors, "ctrl": ctrl, "state_filter": state_filter or "auto",
        "saturation_fraction": m["saturation_fraction"],
        "convergence_time_s": m["convergence_time_s"],
        "rms_error_m": m["rms_error_m"],
        "rms_error_after_60s_m": _rms(e[late]),
        "final_error_m": m["final_error_m"],
        "tv_tau_r_Nm": m["tv_tau_r_Nm"],
        "bias_norm_m": math.hypot(sst.bias_n_m, sst.bias_e_m),
        "r_step_noise_rad_s": _rms(np.diff(er[late])),
        "v_step_noise_m_s": _rms(np.diff(ev[late])),
        "step_noise": {k: _rms(np.diff((h["est_" + k] - h[k])[late])) for k in ("x", "y", "psi", "u", "v", "r")},
        "r_err_rms_rad_s": _rms(er[late]),
        "v_err_rms_m_s": _rms(ev[late]),
        "alarms": len(h.events),
        "cpu_s": cpu,
    }


def fmt(r: dict) -> str:
    ct = r["convergence_time_s"]
    return (f"{r['scenario']:10s} {r['sensors']:15s} {r['ctrl']:6s} {r['state_filter']:5s} "
            f"sat {100 * r['saturation_fraction']:5.1f} %  conv {('%.1f' % ct) if ct is not None else 'never':>6s} s  "
            f"rms {r['rms_error_m']:.3f}  rms>60 {r['rms_error_after_60s_m']:.3f} (bias {r['bias_norm_m']:.3f})  "
            f"final {r['final_error_m']:.3f} m  TV tau_r {r['tv_tau_r_Nm']:.3g}  "
            f"step noise r {r['r_step_noise_rad_s']:.2e} v {r['v_step_noise_m_s']:.2e}  alarms {r['alarms']}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--scenarios", default="can_line,paper_line")
    ap.add_argument("--sensors", default="rtk-ins,standalone-gnss")
    ap.add_argument("--ctrl", default="nftsmc,smc")
    ap.add_argument("-j", type=int, default=2)
    a = ap.parse_args()
    tuning = {kv.split("=", 1)[0]: float(kv.split("=", 1)[1]) for kv in a.set}
    jobs = [(s, p, c, None, tuning) for s in a.scenarios.split(",") for p in a.sensors.split(",")
            for c in a.ctrl.split(",")]
    if "paper_line" in a.scenarios and "rtk-ins" in a.sensors:
        jobs += [("paper_line", "rtk-ins", c, "none", {}) for c in a.ctrl.split(",")]
    with Pool(a.j) as p:
        res = p.map(run_case, jobs, chunksize=1)
    for r in res:
        print(fmt(r))
    if a.out:
        Path(a.out).write_text(json.dumps({"tuning": tuning, "runs": res}, indent=2) + "\n")
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
