"""Campaign throughput (part of `make bench`; `benchmarks/run.py --campaign` alone).

- 400 offline runs of paper_line, 150 s at 50 Hz (200 random starts x NFTSMC
  and SMC): a serial loop in this process, then the same runs on local Ray
  with 2 workers; runs per second of both and their ratio (target >= 1.8 on
  2 cores: Ray costs under 10%). The two tables must be equal but for wall
  times.
- A 20-run lockstep campaign (10 starts x 2 controllers, paper_line 150 s,
  both processes per run): its throughput.

Numbers are printed and written to benchmarks/results/campaign.json.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "campaign.json"
sys.path.insert(0, str(ROOT / "benchmarks"))

from benchjson import detail, record  # noqa: E402


def _campaign(path: Path, name: str, mode: str, samples: int) -> Path:
    base = (ROOT / "configs" / "scenarios" / "paper_line.toml").as_posix()
    path.write_text(f"""name = "{name}"
scenario = "{base}"
mode = "{mode}"
controllers = ["nftsmc", "smc"]
seed = 3
samples = {samples}
[random]
"initial_state.x_m" = [20.0, 60.0]
"initial_state.y_m" = [-20.0, 20.0]
"initial_state.psi_rad" = [-0.5, 0.5]
[success]
convergence_time_s = {{ max = 60.0 }}
final_error_m = {{ max = 0.5 }}
""")
    return path


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


_PLAIN = """
import sys, time
from shipbase.config import load_scenario
from shiphil.offline import run_offline
sc = load_scenario(sys.argv[1])
t = time.perf_counter()
for i in range(int(sys.argv[2])):
    run_offline(sc, ("nftsmc", "smc")[i % 2])
print(time.perf_counter() - t)
"""


def machine_reference(n: int = 16) -> dict:
    """What this machine gives two plain processes at this moment (others may
    share it): n runs in one process, then n in each of two at once."""
    import subprocess

    path = str(ROOT / "configs" / "scenarios" / "paper_line.toml")
    cmd = [sys.executable, "-c", _PLAIN, path, str(n)]
    one = float(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    t0 = time.perf_counter()
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) for _ in range(2)]
    for p in procs:
        p.communicate()
    two = time.perf_counter() - t0
    out = {"one_process_runs_per_s": round(n / one, 3), "two_processes_runs_per_s": round(2 * n / two, 3),
           "ratio": round((2 * n / two) / (n / one), 3), "loadavg_1min": round(os.getloadavg()[0], 2)}
    print(f"machine reference, two plain processes (no Ray) against one: {out['ratio']:.2f}x "
          f"({out['one_process_runs_per_s']:.2f} -> {out['two_processes_runs_per_s']:.2f} runs/s); "
          f"load average {out['loadavg_1min']}")
    record("campaign.reference_two_processes_ratio", out["ratio"], "x",
           "machine reference: two plain processes against one (no Ray)", readme=True, **out)
    return out


def _cpu_s(procs) -> float:
    total = 0.0
    for p in procs:
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except Exception:  # gone meanwhile
            pass
    return total


def offline(tmp: Path, workers: int = 2) -> dict:
    """Serial loop, then Ray; wall times, and CPU seconds on both sides (what
    Ray costs whatever else runs on the machine: its processes' CPU against
    the serial loop's)."""
    import psutil

    from shiphil.campaign import ray_init, read_rows, run_campaign
    from shiphil.campaign_spec import load_campaign

    spec = load_campaign(_campaign(tmp / "offline.toml", "bench-offline", "offline", 200))
    runs = len(spec.cases) * len(spec.controllers)
    quiet = open(os.devnull, "w")
    me = psutil.Process()
    c0 = _cpu_s([me])
    ser = run_campaign(spec, tmp / "serial", serial=True, record="none", report=False, stream=quiet, tty=False)
    serial_cpu = _cpu_s([me]) - c0
    serial_s = ser.summary["run_s"]
    t0 = time.perf_counter()
    ray, _ = ray_init(workers)
    start_s = time.perf_counter() - t0
    tree = [me, *me.children(recursive=True)]
    c0 = _cpu_s(tree)
    par = run_campaign(spec, tmp / "ray", workers=workers, record="none", report=False, stream=quiet, tty=False)
    tree += [p for p in me.children(recursive=True) if p not in tree]
    ray_cpu = _cpu_s(tree) - c0
    t1 = time.perf_counter()
    ray.shutdown()
    stop_s = time.perf_counter() - t1
    ray_s = par.summary["run_s"]
    same = _strip(read_rows(ser.out)) == _strip(read_rows(par.out))
    s = par.summary
    out = {
        "runs": runs,
        "scenario": "paper_line, 150 s at 50 Hz",
        "workers": workers,
        "serial_s": round(serial_s, 2),
        "serial_runs_per_s": round(runs / serial_s, 3),
        "serial_cpu_s": round(serial_cpu, 2),
        "ray_run_s": round(ray_s, 2),
        "ray_start_s": round(start_s, 2),
        "ray_stop_s": round(stop_s, 2),
        "ray_runs_per_s": round(runs / ray_s, 3),
        "ray_cpu_s": round(ray_cpu, 2),
        "ratio": round(serial_s / ray_s, 3),
        "ratio_end_to_end": round(serial_s / (ray_s + start_s + stop_s), 3),
        "ray_cpu_overhead": round(ray_cpu / serial_cpu - 1.0, 4),
        "tables_equal": same,
        "loadavg_1min_after": round(os.getloadavg()[0], 2),
        "ok": s["ok"], "failed": s["failed"], "errors": s["errors"],
    }
    print(f"campaign offline, {runs} runs of paper_line 150 s at 50 Hz: serial {out['serial_runs_per_s']:.2f} runs/s "
          f"({serial_s:.1f} s); Ray, {workers} workers: {out['ray_runs_per_s']:.2f} runs/s ({ray_s:.1f} s, "
          f"+{start_s:.1f} s to start Ray, {stop_s:.1f} s to stop it): ratio {out['ratio']:.2f}x "
          f"({out['ratio_end_to_end']:.2f}x with Ray's start and stop)   target >= 1.8x; tables equal: {same}")
    print(f"  CPU: serial {serial_cpu:.1f} s, Ray (driver, raylet, GCS, workers) {ray_cpu:.1f} s: Ray costs "
          f"{100 * out['ray_cpu_overhead']:.1f}% more CPU for the same runs   target < 10%")
    record("campaign.offline_serial_runs_per_s", out["serial_runs_per_s"], "runs/s",
           f"campaign offline, {runs} runs of paper_line 150 s at 50 Hz: serial", readme=True)
    record("campaign.offline_ray_runs_per_s", out["ray_runs_per_s"], "runs/s",
           f"campaign offline, {runs} runs: Ray, {workers} workers", readme=True)
    record("campaign.offline_ray_ratio", out["ratio"], "x", f"campaign offline: Ray ({workers} workers) / serial",
           target=(">=", 1.8), end_to_end=out["ratio_end_to_end"])
    record("campaign.offline_ray_cpu_overhead", 100 * out["ray_cpu_overhead"], "%",
           "campaign offline: Ray's CPU over the serial loop's for the same runs", target=("<", 10.0),
           serial_cpu_s=serial_cpu, ray_cpu_s=ray_cpu)
    record("campaign.offline_tables_equal", same, "", "campaign offline: serial and Ray tables equal",
           target=("==", True))
    return out


def lockstep(tmp: Path, workers: int = 2) -> dict:
    from shiphil.campaign import read_rows, run_campaign
    from shiphil.campaign_spec import load_campaign

    spec = load_campaign(_campaign(tmp / "lockstep.toml", "bench-lockstep", "lockstep", 10))
    runs = len(spec.cases) * len(spec.controllers)
    quiet = open(os.devnull, "w")
    t0 = time.perf_counter()
    o = run_campaign(spec, tmp / "lockstep", workers=workers, record="none", report=False, stream=quiet, tty=False)
    wall = time.perf_counter() - t0
    rows = read_rows(o.out)
    rtf = sorted(r["timing.realtime_factor"] for r in rows if r["timing.realtime_factor"] is not None)
    s = o.summary
    out = {
        "runs": runs,
        "scenario": "paper_line, 150 s at 50 Hz, sensors rtk-ins, two processes per run",
        "workers": workers,
        "run_s": s["run_s"],
        "runs_per_s": round(runs / s["run_s"], 3),
        "runs_per_s_end_to_end": round(runs / wall, 3),
        "sim_s_per_wall_s": round(runs * 150.0 / s["run_s"], 1),
        "realtime_factor_median": round(rtf[len(rtf) // 2], 1) if rtf else None,
        "realtime_factor_min": round(rtf[0], 1) if rtf else None,
        "ok": s["ok"], "failed": s["failed"], "errors": s["errors"],
    }
    print(f"campaign lockstep, {runs} runs of paper_line 150 s, {workers} at a time: {out['runs_per_s']:.2f} runs/s "
          f"({s['run_s']:.1f} s; {out['sim_s_per_wall_s']:.0f} simulated s per wall s); each run's loop at "
          f"{out['realtime_factor_median']}x real time (median; min {out['realtime_factor_min']}x); "
          f"ok {s['ok']} failed {s['failed']} errors {s['errors']}")
    record("campaign.lockstep_runs_per_s", out["runs_per_s"], "runs/s",
           f"campaign lockstep, {runs} runs of paper_line 150 s, {workers} at a time", readme=True,
           sim_s_per_wall_s=out["sim_s_per_wall_s"])
    record("campaign.lockstep_realtime_factor_median", out["realtime_factor_median"], "x",
           "campaign lockstep: each run's loop, real time factor (median)", readme=True,
           min=out["realtime_factor_min"])
    return out


def main() -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="shiphil-campaign-bench-"))
    result = {
        "machine": {"cores": os.cpu_count(), "python": sys.version.split()[0], "platform": platform.machine()},
        "when": time.strftime("%Y-%m-%d"),
        "reference": machine_reference(),
        "offline": offline(tmp),
        "lockstep": lockstep(tmp),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    detail("campaign", result)  # the same numbers in latest.json
    print(f"campaign numbers written to {RESULTS.relative_to(ROOT)}")
    return result


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
