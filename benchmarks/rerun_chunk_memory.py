"""How the Rerun SDK's file sink grows with the number of chunks it writes: the
recorder process's batch interval (shiphil/recording.py FILE_BATCH_S) is chosen from it.

    python benchmarks/rerun_chunk_memory.py [--hours 1] [--speed 20] [--entities 40]
                                            [--batches 1,10] [--json PATH]

For each batch interval (seconds of rows per ``send_columns`` call), a fresh process
records ``--hours`` of ``--entities`` scalar entities at 50 Hz (with a sim-time and a
wall-time column, as the recorder does) to a temporary .rrd, paced at ``--speed``
times real time (a sink that falls behind would show its backlog, not its index),
sampling its RSS. Prints the RSS slope in MB per recorded hour and the file size, and
writes them as JSON (default benchmarks/results/rerun_chunk_memory.json).
Measured here (rerun-sdk 0.41, 1 h at 20x): +47 MB/h with 1 s batches, +7 MB/h with 10 s.
"""

from __future__ import annotations

import argparse
import ast
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import sys, time
import numpy as np, rerun as rr

def rss_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024

path, hours, speed, n_ent, batch_s = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5])
rec = rr.RecordingStream("shiphil-bench", recording_id="chunk-memory")
rec.save(path)
rows = int(round(50 * batch_s))
rng = np.random.default_rng(0)
n_batches = int(round(hours * 3600 / batch_s))
samples = []
t_sim = 0.0
start = time.monotonic()
for b in range(n_batches):
    t = t_sim + np.arange(rows) * 0.02
    wall = np.full(rows, time.time())
    for j in range(n_ent):
        idx = [rr.TimeColumn("sim_time", duration=t), rr.TimeColumn("wall_time", timestamp=wall)]
        rec.send_columns(f"/bench/{j}", indexes=idx, columns=rr.Scalars.columns(scalars=rng.random(rows)))
    t_sim += batch_s
    if b % max(1, n_batches // 20) == 0:
        samples.append((t_sim / 3600, rss_mb()))
    lag = start + t_sim / speed - time.monotonic()
    if lag > 0:
        time.sleep(lag)
rec.flush()
samples.append((t_sim / 3600, rss_mb()))
print(repr(samples))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--speed", type=float, default=20.0)
    ap.add_argument("--entities", type=int, default=40)
    ap.add_argument("--batches", default="1,10", help="batch intervals in seconds, comma-separated")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "rerun_chunk_memory.json"))
    args = ap.parse_args()
    import numpy as np

    out = {"hours": args.hours, "speed": args.speed, "entities": args.entities, "runs": []}
    with tempfile.TemporaryDirectory(prefix="shiphil-rrmem-") as tmp:
        for b in (float(x) for x in args.batches.split(",")):
            path = Path(tmp) / f"b{b:g}.rrd"
            r = subprocess.run([sys.executable, "-c", CHILD, str(path), repr(args.hours), repr(args.speed),
                                str(args.entities), repr(b)], capture_output=True, text=True, check=True)
            samples = ast.literal_eval(r.stdout.strip().splitlines()[-1])
            h, rss = np.array(samples).T
            keep = h >= 0.1 * args.hours  # past the start-up
            slope = float(np.polyfit(h[keep], rss[keep], 1)[0])
            run = {"batch_s": b, "rss_start_mb": round(float(rss[0]), 1), "rss_end_mb": round(float(rss[-1]), 1),
                   "slope_mb_per_h": round(slope, 1), "file_mb": round(path.stat().st_size / 1e6, 1)}
            out["runs"].append(run)
            print(f"batch {b:g} s: RSS {run['rss_start_mb']} -> {run['rss_end_mb']} MB, "
                  f"slope {run['slope_mb_per_h']:+.1f} MB/h, file {run['file_mb']} MB", flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
