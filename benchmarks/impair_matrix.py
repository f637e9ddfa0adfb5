"""The impairment matrix: paper_line in real time through the impairment proxy,
one run per impairment (README "Impairment").

    python benchmarks/impair_matrix.py [--quick] [--speed F] [--json PATH]

Rows: a clean baseline; loss 1, 5, 20 %; delay 20 and 100 ms; jitter 10 ms
(on a 20 ms delay: netem's jitter needs a delay); duplication 1 %;
reordering 1 %; corruption 0.1 %; outages of 0.3 s and 2 s at mission time
35 s. Every impairment in both directions, seed 1. For each:

* failsafe: the autopilot's failsafe events, what was expected (one for the
  2 s outage, longer than hil.stale_s = 0.5 s; none for everything else,
  which never leaves the autopilot without a state sample for 0.5 s) and
  whether that held (fired when it should, not when it should not);
* tracking error after convergence: RMS and final position error (truth
  against the reference) over mission time >= 30 s (paper_line converges at
  about 25 s);
* clock drift: the mean and max over the steps of
  |t_step - (stamp_used - first_stamp) / 1e6|, the step's mission time
  against the vessel stamp of the state it used (a constant delay shows in
  it as well).

Full (`make bench`, benchmarks/run.py): 60 s at speed_factor 2 (30 s of wall
time a run, about 7 minutes). ``--quick``: 40 s at speed_factor 1 (about 9
minutes, but robust on a loaded machine: at speed 4 with a load average of 10
on 2 cores even the clean baseline went into failsafe). ``--speed F``
replaces the speed factor. The results go to benchmarks/results/impair_matrix.json (and, from
run.py, into latest.json); benchmarks/readme_table.py renders the README's
matrix from impair_matrix.json.
"""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import benchjson as bench  # noqa: E402
from benchjson import record  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "impair_matrix.json"
SETTLED_S = 30.0  # the tracking error is taken from here on
OUTAGE_AT_S = 35.0
SEED = 1
STALE_S = 0.5  # paper_line's hil.stale_s (the default)

# (key, label, spec, failsafe expected)
ROWS = (
    ("baseline", "clean link", "", False),
    ("loss_1", "loss 1 %", "loss=1%", False),
    ("loss_5", "loss 5 %", "loss=5%", False),
    ("loss_20", "loss 20 %", "loss=20%", False),
    ("delay_20ms", "delay 20 ms", "delay=20ms", False),
    ("delay_100ms", "delay 100 ms", "delay=100ms", False),
    ("jitter_10ms", "jitter 10 ms (delay 20 ms)", "delay=20ms,jitter=10ms", False),
    ("dup_1", "duplication 1 %", "dup=1%", False),
    ("reorder_1", "reordering 1 %", "reorder=1%", False),
    ("corrupt_0.1", "corruption 0.1 %", "corrupt=0.1%", False),
    ("outage_0.3s", "outage 0.3 s", f"outage={OUTAGE_AT_S:g}s+0.3s", False),
    ("outage_2s", "outage 2 s", f"outage={OUTAGE_AT_S:g}s+2s", True),
)


def scenario_file(tmp: Path, speed_factor: float) -> Path:
    """paper_line with its vessel's path made absolute and hil.speed_factor set."""
    src = (ROOT / "configs/scenarios/paper_line.toml").read_text()
    vessel = (ROOT / "configs/vessels/do_monohull.toml").as_posix()
    src = src.replace('vessel = "../vessels/do_monohull.toml"', f'vessel = "{vessel}"')
    if "\n[hil]\n" in src:
        src = src.replace("\n[hil]\n", f"\n[hil]\nspeed_factor = {speed_factor!r}\n", 1)
    else:
        src += f"\n[hil]\nspeed_factor = {speed_factor!r}\n"
    p = tmp / "paper_line_impair.toml"
    p.write_text(src)
    return p


def clock_drift_s(t: np.ndarray, stamp_us: np.ndarray) -> tuple[float, float]:
    """Mean and max of |(t_step - t_first) - (stamp_used - stamp_first)/1e6| over the steps
    that used a state (stamp > 0), both from the first such step. (From t = 0 instead, every
    step carried one control period of the measure's own: the emulator's first sample is
    stamped 0, left out as "no state", so the first kept step was t = 0.02 s on its stamp.)"""
    t = np.asarray(t, dtype=np.float64)
    st = np.asarray(stamp_us, dtype=np.float64)
    ok = np.isfinite(st) & (st > 0)
    if not ok.any():
        return math.nan, math.nan
    d = np.abs((t[ok] - t[ok][0]) - (st[ok] - st[ok][0]) / 1e6)
    return float(d.mean()), float(d.max())


def settled_error(t: np.ndarray, err: np.ndarray, from_s: float = SETTLED_S) -> tuple[float, float, float]:
    """(RMS, max, final) position error over t >= from_s; NaN when the run ended before."""
    sel = np.asarray(t) >= from_s
    if not sel.any():
        return math.nan, math.nan, math.nan
    e = np.asarray(err)[sel]
    return float(np.sqrt(np.mean(e**2))), float(e.max()), float(e[-1])


def row_result(run: dict, summ: dict, expected: bool) -> dict:
    from shiphil.bridge import merged

    m = merged(run)
    err = np.hypot(m["true_x"] - m["ap_x_d"], m["true_y"] - m["ap_y_d"])
    rms, emax, final = settled_error(m["ap_t"], err)
    a = run["autopilot"]
    dmean, dmax = clock_drift_s(a["t"], a["stamp_us"])
    fs = summ["link"]["failsafe_events"]
    imp = summ.get("impair", {})
    return {
        "failsafe_events": fs, "recoveries": summ["link"]["recoveries"], "failsafe_expected": expected,
        "failsafe_ok": (fs >= 1) == expected, "vessel_watchdog_events": summ["link"]["vessel_watchdog_events"],
        "rms_error_settled_m": rms, "max_error_settled_m": emax, "final_error_m": final,
        "drift_mean_ms": 1e3 * dmean, "drift_max_ms": 1e3 * dmax,
        "bad_frames": summ["link"]["bad_frames"], "stale_or_duplicate": summ["link"]["stale_or_duplicate"],
        "lateness_p99_ms": summ["timing"]["lateness_ms"]["p99"],
        "down": imp.get("down"), "up": imp.get("up"),
    }  # fmt: skip


def matrix(quick: bool = False, rows=ROWS, speed_factor: float | None = None) -> dict:
    from shipbase.config import load_scenario
    from shiphil.bridge import run_bridge, summarise

    duration, speed = (40.0, 1.0) if quick else (60.0, 2.0)
    speed = speed_factor or speed
    out = {"quick": quick, "duration_s": duration, "speed_factor": speed, "settled_from_s": SETTLED_S,
           "seed": SEED, "stale_s": STALE_S, "rows": {}}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="shiphil-impair-matrix-") as d:
        path = scenario_file(Path(d), speed)
        sc = load_scenario(path)
        assert sc.hil.stale_s == STALE_S
        for key, label, spec, expected in rows:
            full = f"{spec},dir=both,seed={SEED}" if spec else ""
            run = run_bridge(str(path), sc, "realtime", "nftsmc", duration_s=duration, impair=full)
            summ = summarise(run, sc, "nftsmc", "realtime")
            r = {"label": label, "spec": full, **row_result(run, summ, expected)}
            out["rows"][key] = r
            print(f"{label:28s} failsafe {r['failsafe_events']} (expected {'yes' if expected else 'no'}: "
                  f"{'ok' if r['failsafe_ok'] else 'WRONG'}), error after {SETTLED_S:g} s: RMS "
                  f"{r['rms_error_settled_m']:.3f} m, final {r['final_error_m']:.3f} m; clock drift mean "
                  f"{r['drift_mean_ms']:.1f} ms max {r['drift_max_ms']:.1f} ms", flush=True)
            what = f"impair {label}"
            record(f"impair.{key}.failsafe_ok", r["failsafe_ok"], "", f"{what}: failsafe as expected",
                   target=("==", True), readme=False, failsafe_events=r["failsafe_events"])
            record(f"impair.{key}.rms_error_settled", r["rms_error_settled_m"], "m",
                   f"{what}: RMS error after {SETTLED_S:g} s", readme=False)
            record(f"impair.{key}.drift_max", r["drift_max_ms"], "ms", f"{what}: clock drift max", readme=False,
                   mean_ms=r["drift_mean_ms"])
    bench.detail("impair_matrix", out)
    return out


def main(argv: list[str]) -> int:
    quick = "--quick" in argv
    speed = float(argv[argv.index("--speed") + 1]) if "--speed" in argv else None
    path = OUT
    if "--json" in argv:
        i = argv.index("--json")
        if i + 1 >= len(argv):
            raise SystemExit("impair_matrix.py: --json needs a path")
        path = Path(argv[i + 1])
    bench.RESULTS.argv = argv
    bench.sections(1)
    bench.section(f"impairment matrix ({'quick' if quick else 'full'})", "impair")
    matrix(quick, speed_factor=speed)
    write(path)
    return 0


def write(path: Path = OUT, standalone: bool = True) -> Path:
    """The matrix's own results file (the README's matrix renders from it): this
    run's ``impair.*`` results and the matrix, with the machine and commit."""
    import json

    data = bench.RESULTS.to_dict()
    data["results"] = {k: v for k, v in data["results"].items() if k.startswith("impair.")}
    data["details"] = {k: v for k, v in data["details"].items() if k == "impair_matrix"}
    if standalone:
        data["run"]["command"] = data["run"]["command"].replace("benchmarks/run.py", "benchmarks/impair_matrix.py", 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    print(f"impairment matrix written to {path}")
    return path


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
