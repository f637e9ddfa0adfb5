"""Lockstep us per step of two source trees, interleaved (A, B, A, B, ...), on
a machine shared with other work: a change's effect is read from runs made
side by side in time instead of minutes apart, when the load has moved.

    python benchmarks/ab_lockstep.py TREE_A TREE_B [--pairs 6] [--duration 60] [--cpu]

Each tree is a checkout of the project (``git worktree add`` or ``git archive``
of a commit); each run is one ``run_bridge`` of paper_line in lockstep (sensors
of the scenario, NFTSMC) with ``PYTHONPATH`` set to the tree, so both
processes import that tree's code. Prints every run, then per tree the median
us per step, the median of the B/A ratios of neighbouring runs, and the load
average before and after.

``--cpu``: each run is instead lockstep_profile.py's timeline run with the
spin off (SHIPHIL_SPIN_S=0): per process the CPU per step, and the CPU of
each critical path (autopilot: state read -> command sent; emulator: command
read -> next state sent), medians per tree and of the B/A ratios. On a shared
machine CPU moves with the load less than wall time does, but it moves too
(caches, the other core's work): read the neighbouring-run ratios.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

_CHILD = """
import sys
from shipbase.config import load_scenario
from shiphil.bridge import run_bridge, summarise
path = sys.argv[1]
sc = load_scenario(path, duration_s=float(sys.argv[2]))
summ = summarise(run_bridge(path, sc, "lockstep", "nftsmc", duration_s=sc.duration_s), sc, "nftsmc", "lockstep")
print(1e6 * sc.control_period_s / summ["timing"]["realtime_factor"])
"""


def one(tree: Path, duration: float) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([sys.executable, "-c", _CHILD, str(tree / "configs/scenarios/paper_line.toml"), str(duration)],
                       env=env, cwd=tree, capture_output=True, text=True, timeout=600)  # fmt: skip
    if r.returncode != 0:
        raise SystemExit(f"{tree}: run failed:\n{r.stderr[-2000:]}")
    return float(r.stdout.strip().splitlines()[-1])


CPU_KEYS = ("autopilot_cpu_us", "emulator_cpu_us", "autopilot_path_cpu_median_us", "emulator_path_cpu_median_us",
            "step_median_us")


def main_cpu(a) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import lockstep_profile

    load0 = os.getloadavg()
    runs: dict[str, list[dict]] = {"A": [], "B": []}
    for k in range(a.pairs):
        order = (("A", a.a), ("B", a.b)) if k % 2 == 0 else (("B", a.b), ("A", a.a))
        for name, tree in order:
            try:
                r = lockstep_profile.cpu_per_step(tree.resolve(), duration_s=a.duration, spin_s="" if a.spin else "0")
            except RuntimeError as exc:  # a run that failed (a stall on a loaded machine): said, not counted
                print(f"pair {k + 1}: {name} failed: {exc}", flush=True)
                runs[name].append({})  # keeps the pairs aligned
                continue
            runs[name].append(r)
            print(f"pair {k + 1}: {name} " + ", ".join(f"{key} {r[key]:.1f}" for key in CPU_KEYS if key in r),
                  flush=True)
    out = {"load_before": load0[0], "load_after": os.getloadavg()[0]}
    for key in CPU_KEYS:
        va = [r.get(key) for r in runs["A"]]
        vb = [r.get(key) for r in runs["B"]]
        pairs = [(x, y) for x, y in zip(va, vb) if x and y]
        va, vb = [x for x in va if x], [y for y in vb if y]
        if va and vb and pairs:
            out[key] = {"A_median": statistics.median(va), "B_median": statistics.median(vb),
                        "B_over_A_median": statistics.median([y / x for x, y in pairs])}
            o = out[key]
            print(f"{key}: A {o['A_median']:.1f}, B {o['B_median']:.1f}, B / A (neighbouring runs) "
                  f"{o['B_over_A_median']:.3f}")
    print(f"load average {out['load_before']:.1f} -> {out['load_after']:.1f}")
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    p.add_argument("--pairs", type=int, default=6)
    p.add_argument("--duration", type=float, default=60.0, help="simulated s per run")
    p.add_argument("--cpu", action="store_true", help="CPU per step and per critical path (spin off)")
    p.add_argument("--spin", action="store_true", help="with --cpu: the processes' own spin (the bench's)")
    a = p.parse_args(argv)
    if a.cpu:
        return main_cpu(a)
    load0 = os.getloadavg()
    runs: dict[str, list[float]] = {"A": [], "B": []}
    for k in range(a.pairs):
        order = (("A", a.a), ("B", a.b)) if k % 2 == 0 else (("B", a.b), ("A", a.a))
        for name, tree in order:
            us = one(tree.resolve(), a.duration)
            runs[name].append(us)
            print(f"pair {k + 1}: {name} {us:.0f} us per step", flush=True)
    ratios = [b / x for x, b in zip(runs["A"], runs["B"])]
    load1 = os.getloadavg()
    out = {"A_median_us": statistics.median(runs["A"]), "B_median_us": statistics.median(runs["B"]),
           "B_over_A_median": statistics.median(ratios), "load_before": load0[0], "load_after": load1[0]}  # fmt: skip
    print(f"A {a.a}: median {out['A_median_us']:.0f} us per step ({', '.join(f'{x:.0f}' for x in runs['A'])})")
    print(f"B {a.b}: median {out['B_median_us']:.0f} us per step ({', '.join(f'{x:.0f}' for x in runs['B'])})")
    print(f"B / A (neighbouring runs): median {out['B_over_A_median']:.2f}; load average {load0[0]:.1f} -> {load1[0]:.1f}")
    return out


if __name__ == "__main__":
    main()
