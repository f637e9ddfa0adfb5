"""Live runs that several test files read: made once per test session, whatever
the xdist worker that asks first (the others wait for it, then read its files).

A live run costs seconds of CPU before its first step (two processes, their
recorders, the merge), so one recorded run serves every test that reads a
recording, its telemetry logs, its progress and its summary."""

from __future__ import annotations

import fcntl
import io
import json
import os
import shutil
from pathlib import Path

from shipbase.config import load_scenario
from shiphil.history import History
from tests.conftest import scenario_path

# the shared recorded lockstep run: paper_line, NFTSMC, sensor noise off (so that it is
# also test_bridge's lockstep = offline run of paper_line), 60 s: the equivalence's
# length, well past the convergence, so every summary metric has a value
RECORDED_S = 60.0
RECORDED_SENSORS = "none"


def shared_dir(tmp_path_factory, name: str) -> Path:
    """A directory all xdist workers of this session see (the session's base temp's
    parent under xdist, which holds one base temp per worker)."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    d = base / f"shared-{name}"
    d.mkdir(exist_ok=True)
    return d


def recorded_lockstep(tmp_path_factory) -> dict:
    """The run of ``run_bridge(paper_line, lockstep, nftsmc, sensors="none", rrd=..., progress=...)``:
    {"autopilot", "emulator" (Histories), "rrd", "tlogs", "progress_lines" (the
    Progress lines reported into), "summary" (shiphil.bridge.summarise's, as
    ``shiphil run --summary`` writes it), "scenario", "dir"}."""
    d = shared_dir(tmp_path_factory, "recorded-lockstep")
    with open(str(d) + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not (d / "done.json").exists():
            from shiphil.bridge import run_bridge, summarise
            from shiphil.progress import Progress

            p = scenario_path("paper_line")
            s = load_scenario(p, duration_s=RECORDED_S)
            prog = Progress(RECORDED_S, "run", io.StringIO(), delay_s=0.0, interval_s=0.0, tty=False)
            run = run_bridge(p, s, "lockstep", "nftsmc", sensors=RECORDED_SENSORS, duration_s=RECORDED_S,
                             rrd=d / "run.rrd", progress=prog)
            for side in ("autopilot", "emulator"):
                shutil.copyfile(run[side].path, d / f"{side}.hist")
            summ = summarise(run, s, "nftsmc", "lockstep")
            (d / "summary.json").write_text(json.dumps(summ, indent=2) + "\n")
            (d / "done.json").write_text(json.dumps({"progress_lines": prog.lines, "tlogs": run["tlogs"],
                                                     "rrd": run["rrd"]}))
    done = json.loads((d / "done.json").read_text())
    return {"autopilot": History(d / "autopilot.hist"), "emulator": History(d / "emulator.hist"),
            "rrd": Path(done["rrd"]), "tlogs": done["tlogs"], "progress_lines": done["progress_lines"],
            "summary": json.loads((d / "summary.json").read_text()),
            "scenario": load_scenario(scenario_path("paper_line"), duration_s=RECORDED_S), "dir": d}
