"""One JSON file of every benchmark result (`make bench` writes
benchmarks/results/latest.json; benchmarks/readme_table.py renders the
README's table from it).

The benchmark scripts print their lines as before and also call
:func:`record` for each number; :func:`write` puts them, with the machine
(CPU model, cores, Python, platform), the date and the git commit, in one
file::

    {"schema": 1, "machine": {...}, "run": {...},
     "results": {"micro.nftsmc_step_us": {"label": ..., "value": 6.1, "unit": "us",
                                          "target": {"op": "<", "value": 20}, "met": true, ...}},
     "details": {...}}

Nothing here times anything, and no absolute path of the machine is written.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
LATEST = ROOT / "benchmarks" / "results" / "latest.json"
SCHEMA = 1

_OPS = {
    "<": lambda v, t: v < t,
    "<=": lambda v, t: v <= t,
    ">": lambda v, t: v > t,
    ">=": lambda v, t: v >= t,
    "==": lambda v, t: v == t,
}


def rounded(v: Any, digits: int = 4) -> Any:
    """Floats to ``digits`` significant figures (the JSON stays readable and
    diffs show what changed); other values, and non-finite floats as None."""
    if isinstance(v, bool) or v is None or isinstance(v, (int, str)):
        return v
    if isinstance(v, float):
        if not math.isfinite(v):
            return None
        return float(f"{v:.{digits}g}")
    if isinstance(v, dict):
        return {k: rounded(x, digits) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [rounded(x, digits) for x in v]
    try:  # numpy scalars
        return rounded(v.item(), digits)
    except AttributeError:
        return v


def met(value: Any, target: dict | None) -> bool | None:
    """Whether ``value`` meets ``target`` ({"op", "value"}); None without a
    target or without a value."""
    if target is None or value is None:
        return None
    return bool(_OPS[target["op"]](value, target["value"]))


class Results:
    """The results of one benchmark run, in the order they were recorded."""

    def __init__(self) -> None:
        self.entries: dict[str, dict] = {}
        self.details: dict[str, Any] = {}
        self.started = time.time()
        self.loadavg_start = _loadavg()
        self.cpu_start = cpu_times()
        # the code measured: taken at the start (the run itself rewrites tracked
        # files such as results/campaign.json, which must not count as changes)
        self.git = git_info()
        self.argv: list[str] = []
        self.section_name: str | None = None

    def record(self, name: str, value: Any, unit: str = "", label: str | None = None,
               target: tuple[str, Any] | None = None, readme: bool | None = None, **extra: Any) -> dict:
        """One named result. ``target``: (op, value) with op one of < <= > >= ==;
        ``readme``: in the README's table (default: when it has a target)."""
        tgt = None
        if target is not None:
            op, tv = target
            if op not in _OPS:
                raise ValueError(f"target {target!r}: op must be one of {', '.join(_OPS)}")
            tgt = {"op": op, "value": tv}
        v = rounded(value)
        entry = {
            "label": label or name,
            "value": v,
            "unit": unit,
            "target": tgt,
            "met": met(v, tgt),
            "section": self.section_name,
            "readme": bool(tgt is not None if readme is None else readme),
        }
        if extra:
            entry["detail"] = rounded(extra)
        self.entries[name] = entry
        return entry

    def detail(self, name: str, value: Any) -> None:
        """A structured block kept beside the results (e.g. the campaign's table)."""
        self.details[name] = rounded(value)

    def to_dict(self, finished: float | None = None) -> dict:
        finished = time.time() if finished is None else finished
        return {
            "schema": SCHEMA,
            "machine": machine(),
            "run": {
                "command": " ".join(["benchmarks/run.py", *map(_portable, self.argv)]),
                "started_utc": _iso(self.started),
                "finished_utc": _iso(finished),
                "wall_s": round(finished - self.started, 1),
                "loadavg_start": self.loadavg_start,
                "loadavg_end": _loadavg(),
                "cpu": cpu_share(self.cpu_start, cpu_times()),
                "git": self.git,
            },
            "results": self.entries,
            "details": self.details,
        }

    def write(self, path: Path = LATEST) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path


def _portable(arg: str) -> str:
    """An argument as written to the file: a path of this machine relative to
    the repository, or only its name (no absolute path in the results)."""
    if not os.path.isabs(arg):
        return arg
    p = Path(arg).resolve()
    return p.relative_to(ROOT).as_posix() if p.is_relative_to(ROOT) else p.name


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def cpu_times() -> tuple[float, float] | None:
    """The whole machine's CPU seconds so far (Linux: /proc/stat): (busy, steal). Busy is
    user, nice, system, irq and softirq; steal is the time a virtual machine's CPUs were
    ready to run and the hypervisor ran something else. None elsewhere."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        hz = os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError):
        return None
    if len(fields) < 9 or fields[0] != "cpu":
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in fields[1:9])
    return (user + nice + system + irq + softirq) / hz, steal / hz


def cpu_share(start: tuple[float, float] | None, end: tuple[float, float] | None) -> dict | None:
    """The machine's CPU over a run: busy and stolen seconds, and the stolen share of the
    CPU the run's machine wanted (steal / (busy + steal)). On a shared virtual machine the
    timing figures are only comparable between runs with a similar share: on 2026-12-21 a
    35 s lockstep benchmark here had 18.7 s stolen against 28.2 s run (40 %)."""
    if start is None or end is None:
        return None
    busy, steal = end[0] - start[0], end[1] - start[1]
    want = busy + steal
    return {"busy_s": round(busy, 1), "steal_s": round(steal, 1),
            "steal_share": round(steal / want, 3) if want > 0 else 0.0}


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what platform says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine() -> dict:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "arch": platform.machine(),
        "os": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
    }


def git_info(root: Path = ROOT) -> dict:
    """Commit, branch and whether tracked files had changes (None outside git)."""
    def git(*args: str) -> str | None:
        try:
            r = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "branch": git("rev-parse", "--abbrev-ref", "HEAD"),
            "dirty": None if status is None else bool(status)}


# ---------------------------------------------------------------- the run's collector
RESULTS = Results()
_progress = {"k": 0, "n": 0, "t0": time.perf_counter()}


def record(name: str, value: Any, unit: str = "", label: str | None = None,
           target: tuple[str, Any] | None = None, readme: bool | None = None, **extra: Any) -> dict:
    """:meth:`Results.record` on this run's collector."""
    return RESULTS.record(name, value, unit, label, target, readme, **extra)


def detail(name: str, value: Any) -> None:
    RESULTS.detail(name, value)


def sections(n: int) -> None:
    """How many sections this run has (for the progress lines)."""
    _progress.update(k=0, n=n, t0=time.perf_counter())


def section(title: str, key: str | None = None) -> None:
    """A progress line; the results recorded next belong to ``key`` (default: the title)."""
    _progress["k"] += 1
    k, n = _progress["k"], _progress["n"]
    el = time.perf_counter() - _progress["t0"]
    count = f"[{k}/{n}] " if n else ""
    print(f"== {count}{title}  (at {int(el // 60)}:{int(el % 60):02d})", flush=True)
    RESULTS.section_name = key or title


def status(value: bool | None) -> str:
    """'met', 'NOT met' or '' for a line."""
    return "" if value is None else ("met" if value else "NOT met")


if __name__ == "__main__":  # python benchmarks/benchjson.py: the machine block, as written
    json.dump({"machine": machine(), "git": git_info()}, sys.stdout, indent=2)
    print()
