"""``shiphil campaign FILE.toml``: every case of a campaign as a Ray task, one
table out.

The pure parts (the file, the cases, seeds, success) are in
:mod:`shiphil.campaign_spec`; this module runs the cases and writes the
results. Ray runs locally (``ray.init(num_cpus=workers)`` bound to 127.0.0.1,
no dashboard, no usage statistics; shut down at the end) or joins a cluster by
address (``auto``, ``ray://host:10001``), which it leaves running.

Outputs in the campaign's directory::

    campaign.json       what was run (file, digest, cases' sources, bounds)
    results.parquet     one row per case and controller
    results.csv         the same table
    summary.json        counts, success rate per controller, throughput
    report.md, figures/ (shiphil.campaign_report; ``shiphil campaign-report DIR``)
    recordings/         CASE-CONTROLLER.rrd per --record

The table is rewritten (atomically) every few seconds while the campaign runs,
so a hard kill loses little; Ctrl-C keeps every finished row and ``--resume``
runs only the rest. A case that raises, times out or gives a non-finite metric
is a row with status "error"; the campaign never dies of one case.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from shiphil.campaign_spec import (
    Bound,
    CampaignError,
    CampaignSpec,
    evaluate,
    success_rate,
    tally,
)
from shiphil.metrics import METRIC_KEYS

RECORD_CHOICES = ("failures", "all", "none")
BASE_COLUMNS = ("case_id", "controller", "status", "error")
METRIC_COLUMNS = tuple(f"metrics.{k}" for k in METRIC_KEYS)
RTF_COLUMN = "timing.realtime_factor"
# numpy/BLAS in each worker on one thread: one case per core, no oversubscription
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "RAY_USAGE_STATS_ENABLED": "0"}


# ------------------------------------------------------------ one case ----


@dataclass(frozen=True)
class CaseTask:
    """Everything a worker needs for one (case, controller): no file paths
    for offline runs (the scenario carries its vessel)."""

    case_id: str
    controller: str
    mode: str
    scenario: Any  # shipbase.config.Scenario
    success: Mapping[str, Bound]
    record: str
    timeout_s: float


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    msg = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return msg if len(msg) <= 400 else msg[:397] + "..."


def write_case_files(scenario, directory: Path) -> Path:
    """The resolved scenario (base + overrides, every default written out) as
    ``scenario.toml`` beside its own ``vessel.toml``: what the lockstep
    processes read. Loading it gives back ``scenario`` (but ``vessel_file``)."""
    import tomli_w

    directory.mkdir(parents=True, exist_ok=True)
    data = scenario.model_dump()
    vessel = data.pop("vessel")
    data.pop("vessel_file")
    data["vessel"] = "vessel.toml"
    (directory / "vessel.toml").write_text(tomli_w.dumps(vessel))
    path = directory / "scenario.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def _offline(task: CaseTask, rrd: str | None):
    from shiphil.offline import run_offline

    sc = task.scenario
    # the vessel's sensors as configured (hil.sensors): an offline case is the
    # lockstep case without the wire; "none" gives the paper's perfect state
    hist = run_offline(sc, task.controller, rrd=rrd, sensors=sc.hil.sensors)
    return hist.metrics(sc.metrics.convergence_band_m), {}


def infeasibility(sc) -> str | None:
    """Why the ship cannot follow this case's reference at all, or None."""
    from autopilot.feasibility import check_reference

    f = check_reference(sc.make_trajectory(), sc.duration_s, sc.vessel, sc.actuators)
    return None if f is None else f.message(sc.actuators)


def _lockstep(task: CaseTask, rrd: str | None, workdir: Path):
    from shiphil.bridge import run_bridge, summarise

    sc = task.scenario
    path = write_case_files(sc, workdir)
    run = run_bridge(str(path), sc, "lockstep", task.controller, timeout_s=task.timeout_s, rrd=rrd)
    summ = summarise(run, sc, task.controller, "lockstep")
    return summ["metrics"], {RTF_COLUMN: float(summ["timing"]["realtime_factor"])}


def run_case(task: CaseTask) -> dict:
    """Run one (case, controller); never raises for the case's own failure.

    Returns ``{"row": {status, error, wall_s, metrics.*, ...}, "rrd": bytes or
    None}``, or ``{"interrupted": True}`` when stopped by Ctrl-C (that row is
    not finished). With ``record="failures"`` a case that is not ok is run
    again with a recording: runs are deterministic (lockstep too, sensor
    noise seeded), and starting the recorder processes costs about 0.7 s
    offline and 3 s a lockstep case, paid so only for the cases kept. A case
    that ran into its time limit is not run again.
    """
    for k, v in WORKER_ENV.items():
        os.environ.setdefault(k, v)
    tmp = Path(tempfile.mkdtemp(prefix=f"shiphil-case-{task.case_id}-"))
    rrd_path = tmp / "run.rrd"
    record_now = task.record == "all"
    t0 = time.perf_counter()
    why = infeasibility(task.scenario)
    if why is not None:  # reported, not run: counted neither as a success nor as a failure
        shutil.rmtree(tmp, ignore_errors=True)
        row = {"status": "infeasible", "error": why, "wall_s": time.perf_counter() - t0}
        row.update({f"metrics.{k}": None for k in METRIC_KEYS})
        return {"row": row, "rrd": None}
    try:
        try:
            if task.mode == "offline":
                metrics, extra = _offline(task, str(rrd_path) if record_now else None)
            else:
                metrics, extra = _lockstep(task, str(rrd_path) if record_now else None, tmp / "case")
            status, message = evaluate(metrics, task.success)
        except KeyboardInterrupt:
            return {"interrupted": True}
        except Exception as exc:  # the case's own failure: a row, not a dead campaign
            metrics, extra, status, message = {}, {}, "error", _one_line(exc)
        wall = time.perf_counter() - t0
        keep = task.record == "all" or (task.record == "failures" and status != "ok")
        if keep and not record_now and wall < 0.9 * task.timeout_s:
            try:  # the same run again, recorded: the evidence of what went wrong
                if task.mode == "offline":
                    _offline(task, str(rrd_path))
                else:
                    _lockstep(task, str(rrd_path), tmp / "again")
            except KeyboardInterrupt:
                return {"interrupted": True}
            except Exception:
                pass  # it fails as it did the first time; the recording is closed in run_offline
        rrd = rrd_path.read_bytes() if keep and rrd_path.exists() else None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    row = {"status": status, "error": message, "wall_s": wall}
    for k in METRIC_KEYS:
        v = metrics.get(k)
        row[f"metrics.{k}"] = None if v is None else float(v)
    row.update(extra)
    return {"row": row, "rrd": rrd}


# ---------------------------------------------------------------- table ----


def _column_kind(values: Sequence[Any]) -> str:
    vals = [v for v in values if v is not None]
    if vals and all(isinstance(v, bool) for v in vals):
        return "bool"
    if vals and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return "int"
    if vals and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        return "float"
    if all(isinstance(v, str) for v in vals):
        return "string"
    return "json"  # tables and lists (e.g. a whole trajectory), or mixed types


def _cell(value: Any, kind: str) -> Any:
    if value is None:
        return None
    if kind == "float":
        return float(value)
    if kind == "json":
        return json.dumps(value, sort_keys=False)
    return value


@dataclass
class Table:
    """The results table's columns and types, fixed by the whole campaign (not
    by the rows present), so a partial table and a full one have one schema."""

    spec: CampaignSpec
    override_kinds: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in self.spec.override_keys:
            if key == "seed":  # the seed column is the seed the case ran with
                continue
            if key in METRIC_COLUMNS:  # metrics.convergence_band_m: the metric reports the band used
                continue
            self.override_kinds[key] = _column_kind([c.overrides.get(key) for c in self.spec.cases])

    @property
    def columns(self) -> list[str]:
        cols = [*BASE_COLUMNS, *self.override_kinds, "seed", "wall_s", *METRIC_COLUMNS]
        if self.spec.data.mode == "lockstep":
            cols.append(RTF_COLUMN)
        return cols

    def schema(self):
        import pyarrow as pa

        types = {"bool": pa.bool_(), "int": pa.int64(), "float": pa.float64(), "string": pa.string(),
                 "json": pa.string()}
        fields = [pa.field(c, pa.string()) for c in BASE_COLUMNS]
        fields += [pa.field(k, types[kind]) for k, kind in self.override_kinds.items()]
        fields += [pa.field("seed", pa.int64()), pa.field("wall_s", pa.float64())]
        fields += [pa.field(c, pa.float64()) for c in METRIC_COLUMNS]
        if self.spec.data.mode == "lockstep":
            fields.append(pa.field(RTF_COLUMN, pa.float64()))
        return pa.schema(fields, metadata={"shiphil.campaign": self.spec.name, "shiphil.digest": self.spec.digest})

    def row(self, case, controller: str, result_row: Mapping[str, Any]) -> dict:
        out = {"case_id": case.case_id, "controller": controller}
        out.update({"status": result_row["status"], "error": result_row["error"]})
        for key, kind in self.override_kinds.items():
            out[key] = _cell(case.overrides.get(key), kind)
        out["seed"] = case.seed
        out["wall_s"] = result_row["wall_s"]
        for c in METRIC_COLUMNS:
            out[c] = result_row.get(c)
            if out[c] is None and c in case.overrides:  # a run that did not run still has its band
                out[c] = float(case.overrides[c])
        if self.spec.data.mode == "lockstep":
            out[RTF_COLUMN] = result_row.get(RTF_COLUMN)
        return out

    def sorted_rows(self, rows: Iterable[dict]) -> list[dict]:
        order = {c: i for i, c in enumerate(self.spec.controllers)}
        return sorted(rows, key=lambda r: (r["case_id"], order.get(r["controller"], len(order)), r["controller"]))

    def write(self, directory: Path, rows: Iterable[dict]) -> None:
        """results.parquet and results.csv, each replaced atomically."""
        import pyarrow as pa
        import pyarrow.csv as pcsv
        import pyarrow.parquet as pq

        table = pa.Table.from_pylist(self.sorted_rows(rows), schema=self.schema())
        for name, writer in (("results.parquet", lambda t, p: pq.write_table(t, p)),
                             ("results.csv", lambda t, p: pcsv.write_csv(t, p))):
            tmp = directory / f".{name}.tmp"
            writer(table, str(tmp))
            os.replace(tmp, directory / name)


def read_rows(directory: Path) -> list[dict]:
    import pyarrow.parquet as pq

    path = Path(directory) / "results.parquet"
    return pq.read_table(path).to_pylist() if path.exists() else []


# ------------------------------------------------------------- summary ----


def summarise_rows(spec_name: str, controllers: Sequence[str], rows: Sequence[dict], planned: int,
                   wall_s: float, ran: int, workers: int, **extra: Any) -> dict:
    counts = tally([r["status"] for r in rows])
    rates = {c: success_rate([r["status"] for r in rows if r["controller"] == c]) for c in controllers}
    return {
        "name": spec_name,
        # a run is a row (a case under one controller): "cases" counts the cases among them
        "runs": len(rows),
        "cases": len({r["case_id"] for r in rows}),
        "ok": counts["ok"],
        "failed": counts["failed"],
        "errors": counts["error"],
        "infeasible": counts["infeasible"],
        "success_rate": rates,
        "wall_s": wall_s,
        "throughput_runs_per_s": ran / wall_s if wall_s > 0 else None,
        "workers": workers,
        "planned": planned,
        "complete": len(rows) == planned,
        "ran_this_time": ran,
        **extra,
    }


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


# ------------------------------------------------------------ progress ----


class Progress:
    """tqdm on a terminal (cases done, ok/failed/errors, rate, ETA); else one
    plain line every 10%."""

    def __init__(self, total: int, done: int, name: str, stream=None, tty: bool | None = None) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.total, self.done, self.name = total, done, name
        self.counts = {"ok": 0, "failed": 0, "error": 0, "infeasible": 0}
        self.t0 = time.perf_counter()
        self.start_done = done
        self.next_pct = (int(100 * done / total) // 10 + 1) * 10 if total else 100
        self.bar = None
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, unit="case", desc=name, file=self.stream,
                            dynamic_ncols=True, smoothing=0.05)

    def update(self, status: str) -> None:
        self.done += 1
        self.counts[status] = self.counts.get(status, 0) + 1
        c = self.counts
        if self.bar is not None:
            inf = f" infeasible {c['infeasible']}" if c.get("infeasible") else ""
            self.bar.set_postfix_str(f"ok {c['ok']} failed {c['failed']} errors {c['error']}{inf}", refresh=False)
            self.bar.update(1)
            return
        pct = 100 * self.done / self.total if self.total else 100
        if pct + 1e-9 >= self.next_pct or self.done == self.total:
            el = time.perf_counter() - self.t0
            rate = (self.done - self.start_done) / el if el > 0 else 0.0
            eta = (self.total - self.done) / rate if rate > 0 else float("nan")
            inf = f" infeasible {c['infeasible']}" if c.get("infeasible") else ""
            print(f"{self.name}: {self.done}/{self.total} ({pct:.0f}%), ok {c['ok']} failed {c['failed']} "
                  f"errors {c['error']}{inf}, {rate:.2f} runs/s, ETA {eta:.0f} s", file=self.stream, flush=True)
            while self.next_pct <= pct + 1e-9:
                self.next_pct += 10

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ------------------------------------------------------------------ Ray ----


def ray_init(workers: int | None = None, address: str | None = None) -> tuple[Any, bool]:
    """Ray, started here (local, bound to 127.0.0.1) or joined (``address``).

    Returns (ray, started_here). An already initialised Ray is used as it is.
    Local workers run at the driver's priority (``RAY_worker_niceness=0``;
    set it to 15, Ray's default, to have them yield). Locally, Ray would advertise the machine's address to other nodes; with
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` (read when ray is imported) it
    takes 127.0.0.1 as its node address and every server binds there only.
    """
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"  # never report usage anywhere
    if address is None:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        # Ray nices its workers to 15: on a shared machine they would then get
        # a fraction of the core a plain process gets; a campaign is the work
        os.environ.setdefault("RAY_worker_niceness", "0")
    import ray

    if ray.is_initialized():
        return ray, False
    common = dict(log_to_driver=False, logging_level="warning", configure_logging=True)
    if address is not None:  # the cluster's workers get WORKER_ENV from the job's runtime environment
        try:
            ray.init(address=address, runtime_env={"env_vars": dict(WORKER_ENV)}, **common)
        except Exception as exc:  # a wrong address is the user's mistake
            raise CampaignError(f"--address {address}: cannot join the Ray cluster: {_one_line(exc)}") from None
        return ray, True
    # a local cluster's workers inherit the environment its raylet is started with: WORKER_ENV
    # there, and no runtime environment. With one, the workers Ray starts with the cluster (one
    # a CPU) could not take the job's tasks and sat idle while as many again were started for
    # them (measured: 9.4 s of CPU for a 2-worker start, 4 tasks and stop, 7.2 s without)
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    try:
        ray.init(address="local", num_cpus=workers or os.cpu_count() or 1, include_dashboard=False,
                 _node_ip_address="127.0.0.1",
                 object_store_memory=256 * 1024 * 1024, **common)
    finally:  # this process's own environment as it was
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    ip = ray.util.get_node_ip_address()
    if ip != "127.0.0.1":  # ray was imported before the switch was set
        ray.shutdown()
        raise RuntimeError(f"local Ray took node address {ip}, not 127.0.0.1: import ray only through ray_init")
    return ray, True


# ----------------------------------------------------------- the driver ----


@dataclass
class Outcome:
    out: Path
    summary: dict
    interrupted: bool


def default_out(spec: CampaignSpec) -> Path:
    return Path("runs") / "campaigns" / f"{spec.name}-{time.strftime('%Y%m%d-%H%M%S')}"


def _campaign_meta(spec: CampaignSpec) -> dict:
    d = spec.data
    return {
        "name": spec.name,
        "description": d.description,
        "file": str(spec.file),
        "scenario": d.scenario,
        "mode": d.mode,
        "controllers": list(d.controllers),
        "digest": spec.digest,
        "cases": len(spec.cases),
        "planned_rows": len(spec.cases) * len(d.controllers),
        "duration_s": spec.scenarios[0].duration_s if spec.scenarios else None,
        "seed": d.seed,
        "samples": d.samples,
        "sources": spec.sources,
        "grid": {k: v for k, v in d.grid.items()},
        "random": {k: list(v) for k, v in d.random.items()},
        "success": {k: b.model_dump(exclude_none=True) for k, b in d.success.items()},
    }


def prepare_out(spec: CampaignSpec, out: Path, resume: bool) -> list[dict]:
    """Make ``out`` ready; returns the rows already there (``resume``)."""
    meta_path = out / "campaign.json"
    has_results = bool(read_rows(out)) if (out / "results.parquet").exists() else False
    if has_results and not resume:
        raise CampaignError(f"{out}: already holds results: --resume to continue it, or another --out")
    if resume and meta_path.exists():
        try:
            old = json.loads(meta_path.read_text())
        except (OSError, ValueError) as exc:
            raise CampaignError(f"{meta_path}: unreadable ({exc})") from None
        if old.get("digest") != spec.digest:
            raise CampaignError(f"{out}: was made by a different campaign ({old.get('name')}, digest "
                                f"{old.get('digest')}; this file: {spec.digest}): the file, its scenario or the "
                                "vessel changed; use another --out")
    elif resume and has_results:
        raise CampaignError(f"{out}: has results but no campaign.json: cannot tell what they are")
    out.mkdir(parents=True, exist_ok=True)
    _write_json(meta_path, _campaign_meta(spec))
    if not resume:
        return []
    planned = {(c.case_id, k) for c in spec.cases for k in spec.controllers}
    return [r for r in read_rows(out) if (r["case_id"], r["controller"]) in planned]


def run_campaign(
    spec: CampaignSpec,
    out: str | Path | None = None,
    *,
    workers: int | None = None,
    address: str | None = None,
    resume: bool = False,
    record: str = "failures",
    flush_s: float = 5.0,
    stream=None,
    tty: bool | None = None,
    report: bool = True,
    serial: bool = False,
    on_row: Callable[[dict], None] | None = None,
) -> Outcome:
    """Run every (case, controller) not yet in ``out``; write table, summary, report.

    ``serial=True`` runs the cases one after the other in this process, no Ray
    (the benchmark's baseline). Ctrl-C (KeyboardInterrupt) keeps the finished
    rows: the Outcome says ``interrupted``.
    """
    if record not in RECORD_CHOICES:
        raise CampaignError(f"--record: {record!r}: one of {', '.join(RECORD_CHOICES)}")
    if workers is not None and workers < 1:
        raise CampaignError(f"--workers: {workers}: must be >= 1")
    out = Path(out) if out is not None else default_out(spec)
    stream = stream or sys.stderr
    t_start = time.perf_counter()
    done_rows = prepare_out(spec, out, resume)
    table = Table(spec)
    rows = {(r["case_id"], r["controller"]): r for r in done_rows}
    by_id = {c.case_id: (c, sc) for c, sc in zip(spec.cases, spec.scenarios)}
    todo = [CaseTask(c.case_id, k, spec.data.mode, sc, dict(spec.data.success), record, spec.timeout_s(sc))
            for c, sc in zip(spec.cases, spec.scenarios) for k in spec.controllers if (c.case_id, k) not in rows]
    planned = len(spec.cases) * len(spec.controllers)
    rec_dir = out / "recordings"
    progress: Progress | None = None  # made when the runs start: its rate is of the runs, not of Ray's start
    ran = 0
    last_flush = time.perf_counter()
    interrupted = False
    n_workers = workers or os.cpu_count() or 1
    timing: dict[str, float] = {}

    def accept(task: CaseTask, result: dict) -> None:
        nonlocal ran, last_flush
        case = by_id[task.case_id][0]
        row = table.row(case, task.controller, result["row"])
        rows[(task.case_id, task.controller)] = row
        if result.get("rrd"):
            rec_dir.mkdir(exist_ok=True)
            (rec_dir / f"{task.case_id}-{task.controller}.rrd").write_bytes(result["rrd"])
        ran += 1
        progress.update(row["status"])
        if on_row is not None:
            on_row(row)
        if time.perf_counter() - last_flush > flush_s:
            table.write(out, rows.values())
            last_flush = time.perf_counter()

    ray = None
    started = False
    try:
        table.write(out, rows.values())  # a valid (maybe empty) table from the start
        if serial:
            progress = Progress(planned, len(rows), spec.name, stream, tty)
            t_run = time.perf_counter()
            for task in todo:
                result = run_case(task)
                if result.get("interrupted"):
                    raise KeyboardInterrupt
                accept(task, result)
            timing["run_s"] = time.perf_counter() - t_run
        elif todo:
            t_ray = time.perf_counter()
            ray, started = ray_init(n_workers, address)
            if address is not None and workers is None:
                n_workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
            timing["ray_start_s"] = time.perf_counter() - t_ray
            progress = Progress(planned, len(rows), spec.name, stream, tty)
            t_run = time.perf_counter()
            _drive(ray, todo, n_workers, accept)
            timing["run_s"] = time.perf_counter() - t_run
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if progress is not None:
            progress.close()
        if started:
            t_stop = time.perf_counter()
            ray.shutdown()
            timing["ray_stop_s"] = time.perf_counter() - t_stop
        table.write(out, rows.values())
        wall = time.perf_counter() - t_start
        summary = summarise_rows(spec.name, spec.controllers, list(rows.values()), planned, wall, ran,
                                 1 if serial else n_workers, mode=spec.data.mode, interrupted=interrupted,
                                 **{k: round(v, 3) for k, v in timing.items()})
        _write_json(out / "summary.json", summary)
    if report and not interrupted:
        from shiphil.campaign_report import write_report

        write_report(out)
    return Outcome(out, summary, interrupted)


@dataclass
class _InFlight:
    task: CaseTask
    started: float | None = None  # the clock of its timeout
    cancelled: float | None = None
    forced: bool = False


def _drive(ray, todo: Sequence[CaseTask], workers: int, accept: Callable[[CaseTask, dict], None]) -> None:
    """Submit at most 2 x workers tasks at a time; a task's clock starts when
    it is among the ``workers`` oldest outstanding (they run in order); one
    past its timeout is cancelled and becomes an error row."""
    remote = ray.remote(num_cpus=1, max_retries=0, retry_exceptions=False)(run_case)
    queue = deque(todo)
    pending: list = []  # refs in submission order
    info: dict = {}
    try:
        while queue or pending:
            while queue and len(pending) < 2 * workers:
                task = queue.popleft()
                ref = remote.remote(task)
                pending.append(ref)
                info[ref] = _InFlight(task)
            now = time.perf_counter()
            for ref in pending[:workers]:
                if info[ref].started is None:
                    info[ref].started = now
            ready, _ = ray.wait(pending, num_returns=1, timeout=0.2, fetch_local=True)
            now = time.perf_counter()
            for ref in ready:
                f = info.pop(ref)
                pending.remove(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # cancelled, or the worker died (OOM, segfault)
                    result = {"error": _one_line(exc)}
                if "row" not in result:
                    if f.cancelled is not None:
                        result = _error_result(f"timed out after {now - f.started:.0f} s (limit "
                                               f"{f.task.timeout_s:g} s)" if f.task.mode == "lockstep" else
                                               f"timed out after {f.task.timeout_s:g} s", now - f.started)
                    elif result.get("interrupted"):  # Ctrl-C reached the worker first
                        raise KeyboardInterrupt
                    else:
                        result = _error_result(result["error"], now - (f.started or now))
                accept(f.task, result)
            for ref in pending[:workers]:
                f = info[ref]
                # lockstep: run_bridge keeps the same limit itself and stops its processes
                # with a message of its own; this is the backstop
                limit = f.task.timeout_s + (30.0 if f.task.mode == "lockstep" else 0.0)
                if f.started is not None and f.cancelled is None and now - f.started > limit:
                    # lockstep: an interrupt lets run_bridge stop its two processes;
                    # offline: the worker is killed (a pure-Python loop may not see one)
                    ray.cancel(ref, force=f.task.mode == "offline")
                    f.cancelled, f.forced = now, f.task.mode == "offline"
                elif f.cancelled is not None and not f.forced and now - f.cancelled > 15.0:
                    ray.cancel(ref, force=True)
                    f.forced = True
    finally:
        for ref in pending:  # Ctrl-C or an error: nothing may run on
            try:
                ray.cancel(ref, force=False)
            except Exception:
                pass


def _error_result(message: str, wall_s: float) -> dict:
    row = {"status": "error", "error": message, "wall_s": wall_s}
    row.update({c: None for c in METRIC_COLUMNS})
    return {"row": row, "rrd": None}
