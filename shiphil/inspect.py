"""Read shiphil runs back from their Rerun recordings (.rrd).

:func:`load_series` gives every scalar entity as (sim_time_s, values);
:func:`history_from_recording` rebuilds a :class:`~shiphil.offline.RunHistory`
on the control steps (the samples of ``/reference/x_d``), joining the truth,
the reference, the controller's internals and the applied forces on
``sim_time`` exactly, so :func:`metrics_from_recording` gives the run's own
metrics. :func:`inspect_text`, :func:`compare_text` and :func:`report` are the
summaries and paper-style figures built on it.

Works for offline recordings and for the merged recordings of bridge runs
(``shiphil run ... --rrd``): the same entities, the truth from the emulator,
the reference and commands from the autopilot.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from shipbase.errors import UsageError
from shipbase.rows import OFFLINE_ROW
from shiphil.offline import COLUMNS, RunHistory

__all__ = [
    "RecordingError",
    "load_series",
    "load_static_texts",
    "history_from_recording",
    "metrics_from_recording",
    "inspect_text",
    "compare_text",
]

SCALAR_COL = "Scalars:scalars"
TEXT_COL = "TextDocument:text"
TIME_COL = "sim_time"
BASE_ENTITY = "/reference/x_d"

# history column -> entity: the offline layout, with the truth (not the
# autopilot's /estimate/*, which is not the vessel's position) for the state
ENTITY_OF = OFFLINE_ROW.entity_map()


class RecordingError(UsageError):
    """A recording that is missing, unreadable, empty or not a shiphil run."""


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _chunks(path: str | Path) -> list:
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: file not found")
    if not p.is_file():
        raise RecordingError(f"{p}: not a file")
    try:
        import rerun.chunk as rc

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no footer/manifest" on legacy/unclosed files
            return list(rc.RrdReader(str(p)).stream().to_chunks())
    except RecordingError:
        raise
    except Exception as e:  # noqa: BLE001 - rerun raises RuntimeError/ValueError/OSError
        msg = _one_line(e)
        msg = msg.replace(f"Failed to read RRD file at {p}: ", "")
        raise RecordingError(f"{p}: not a readable Rerun recording: {msg}") from None


def _scalar_values(col) -> np.ndarray:
    """A list<double> column with one value per row -> float64 (NaN where empty)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if not pa.types.is_list(col.type) and not pa.types.is_large_list(col.type) \
            and not pa.types.is_fixed_size_list(col.type):
        return np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64)
    lengths = pc.fill_null(pc.list_value_length(col), 0).to_numpy(zero_copy_only=False)
    if len(col) and np.all(lengths == 1) and col.null_count == 0:
        return np.asarray(pc.list_flatten(col).to_numpy(zero_copy_only=False), dtype=np.float64)
    out = np.full(len(col), np.nan)
    for i, v in enumerate(col.to_pylist()):
        if v:
            out[i] = np.nan if v[0] is None else float(v[0])
    return out


def _time_ns(col) -> np.ndarray:
    import pyarrow as pa

    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
        col = col.cast(pa.int64())
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.int64)


def _read(path: str | Path) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, str], list[str]]:
    """(entity -> (sim_time_ns sorted, values), static texts, event texts)."""
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    texts: dict[str, str] = {}
    events: list[tuple[int, str]] = []
    for ch in _chunks(path):
        ent = str(ch.entity_path)
        try:
            b = ch.to_record_batch()
        except Exception:  # noqa: BLE001 - a chunk we cannot decode is not ours
            continue
        names = b.schema.names
        if ch.is_static:
            if TEXT_COL in names:
                vals = [v for v in b.column(TEXT_COL).to_pylist() if v is not None]
                if vals:
                    v = vals[-1]
                    texts[ent] = v[-1] if isinstance(v, list) else str(v)
            continue
        if TIME_COL not in names:
            continue
        if SCALAR_COL in names:
            t = _time_ns(b.column(TIME_COL))
            v = _scalar_values(b.column(SCALAR_COL))
            parts.setdefault(ent, []).append((t, v))
        elif "TextLog:text" in names:
            t = _time_ns(b.column(TIME_COL))
            for ti, v in zip(t, b.column("TextLog:text").to_pylist()):
                if v is not None:
                    events.append((int(ti), v[-1] if isinstance(v, list) else str(v)))
    series = {}
    for ent, ps in parts.items():
        t = np.concatenate([p[0] for p in ps])
        v = np.concatenate([p[1] for p in ps])
        order = np.argsort(t, kind="stable")  # duplicates kept, in file order
        series[ent] = (t[order], v[order])
    events.sort(key=lambda e: e[0])
    return series, texts, [e[1] for e in events]


def load_series(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every scalar entity: path -> (sim_time_s sorted, values), float64.

    Chunks are concatenated and sorted by time (stable); a sim_time logged
    twice for one entity appears twice.
    """
    series, _, _ = _read(path)
    return {e: (t.astype(np.float64) / 1e9, v) for e, (t, v) in series.items()}


def load_static_texts(path: str | Path) -> dict[str, str]:
    """Static TextDocuments: entity path -> text."""
    return _read(path)[1]


def _lookup(base_ns: np.ndarray, series: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """Values of ``series`` at exactly the times ``base_ns`` (sorted), NaN where
    it has none; and the mask of matches. A time repeated in both is paired in
    order (k-th with k-th); one sample serves every repeat in ``base_ns``."""
    n = len(base_ns)
    out = np.full(n, np.nan)
    if series is None or len(series[0]) == 0:
        return out, np.zeros(n, bool)
    t, v = series
    if len(t) == n and np.array_equal(t, base_ns):
        return v.astype(np.float64, copy=True), np.ones(n, bool)
    i = np.searchsorted(t, base_ns, side="left")
    first = np.searchsorted(base_ns, base_ns, side="left")
    j = i + (np.arange(n) - first)  # rank within a run of equal times
    jc = np.minimum(j, len(t) - 1)
    use_j = (j < len(t)) & (t[jc] == base_ns)
    k = np.where(use_j, jc, np.minimum(i, len(t) - 1))
    ok = t[k] == base_ns
    out[ok] = v[k[ok]]
    return out, ok


NO_STEPS = ("no /truth/x or /estimate/x samples: no control step recorded (a run stopped before its first, "
            "or not a shiphil recording)")
#: a recording without the vessel's truth (the autopilot's own, as of a real vessel): the
#: tracking is read from the autopilot's estimate, and the total variations from its commands
ESTIMATE_ENTITY = {**{k: f"/estimate/{k}" for k in ("x", "y", "psi", "u", "v", "r")},
                   "tau_u": "/control/command/tau_u", "tau_r": "/control/command/tau_r"}
ESTIMATE_NOTE = ("no vessel truth (the autopilot's own recording, as of a real vessel): the errors are of "
                 "its estimate, tv_* and energy of its commands")


def _no_base(truth: bool) -> str:
    why = ("the vessel's recording alone: the control steps are the autopilot's" if truth else
           "a run stopped before its first, or not a shiphil recording")
    return f"no {BASE_ENTITY} samples: no control step recorded ({why})"


def _entity_map(has_truth: bool) -> dict[str, str]:
    return ENTITY_OF if has_truth else {**ENTITY_OF, **ESTIMATE_ENTITY}


def _meta(path: Path, texts: dict[str, str], events: list[str]) -> tuple[str, str, str]:
    scenario = controller = mode = None
    for key in ("/static/scenario", "/static/autopilot_scenario"):
        m = re.match(r"#\s*Scenario\s+(\S+)", texts.get(key, ""))
        if m:
            scenario = m.group(1)
            break
    for ev in events:
        m = re.match(r"offline run: (.+), ([^\s;,]+)(;.*)?\s*$", ev)
        if m:
            scenario = scenario or m.group(1)
            controller, mode = m.group(2), "offline"
            break
        m = re.match(r"mode: CONTROL \(([^)]+)\)", ev)
        if m and controller is None:
            controller = m.group(1).lower()
    for key in ("/static/autopilot_controller", "/static/controller"):
        if controller is not None:
            break
        m = re.search(r"```json\s*(.*?)```", texts.get(key, ""), re.S)
        if m:
            try:
                controller = str(json.loads(m.group(1))["kind"])
            except (ValueError, KeyError, TypeError):
                pass
    if mode is None:
        m = re.search(r"\bmode (\w+)", texts.get("/static/autopilot_run", ""))
        if m:  # lockstep or realtime, as the autopilot ran
            mode = m.group(1)
        elif "/static/autopilot_scenario" in texts:  # a recording from before /static/autopilot_run
            mode = "bridge"
        elif "/static/scenario" in texts:
            mode = "offline"
    return scenario or path.stem, controller or path.stem, mode or "unknown"


def history_from_recording(path: str | Path) -> RunHistory:
    """Rebuild a :class:`RunHistory` on the control steps of a recording.

    Rows are the samples of ``/reference/x_d`` (one per control step); the
    other columns are joined on sim_time exactly; rows without truth are
    dropped; columns the recording lacks are NaN.
    """
    p = Path(path)
    series, texts, events = _read(p)
    truth = "/truth/x" in series and len(series["/truth/x"][0]) > 0
    if BASE_ENTITY not in series or len(series[BASE_ENTITY][0]) == 0:
        raise RecordingError(f"{p}: {_no_base(truth)}")
    if not truth and ("/estimate/x" not in series or len(series["/estimate/x"][0]) == 0):
        raise RecordingError(f"{p}: {NO_STEPS}")
    entity_of = _entity_map(truth)
    base = series[BASE_ENTITY][0]
    data: dict[str, np.ndarray] = {}
    for name in COLUMNS:
        ent = entity_of.get(name)
        if ent == BASE_ENTITY:
            data[name] = series[ent][1].astype(np.float64, copy=True)
        else:
            data[name], _ = _lookup(base, series.get(ent) if ent else None)
    keep = np.ones(len(base), bool)
    for k in ("x", "y"):
        keep &= _lookup(base, series.get(entity_of[k]))[1]
        keep &= np.isfinite(data[k])  # the autopilot's estimate is NaN on its neutral steps
    if "/control/mission_time" not in series:
        data["t"] = base.astype(np.float64) / 1e9
    keep &= ~np.isnan(data["t"])
    if not keep.any():
        raise RecordingError(f"{p}: no control step has a {'/truth' if truth else '/estimate'} sample "
                             "at its sim_time")
    data = {k: v[keep] for k, v in data.items()}
    scenario, controller, mode = _meta(p, texts, events)
    dt = np.diff(data["t"])
    dt = dt[dt > 0]
    rate = float(1.0 / np.median(dt)) if len(dt) else float("nan")
    hist = RunHistory(scenario, controller, mode, rate)
    hist.data = data
    hist.truth = truth
    return hist


def metrics_from_recording(path: str | Path, band_m: float = 1.0) -> dict:
    """The run's tracking metrics, computed from its recording."""
    h = history_from_recording(path)
    if len(h["t"]) < 2:
        raise RecordingError(f"{Path(path)}: fewer than 2 control steps recorded")
    return h.metrics(band_m)


def _summary_lines(label: str, path: Path, h: RunHistory) -> list[str]:
    return [
        f"{label} ({path})",
        f"  scenario   {h.scenario}",
        f"  controller {h.controller}",
        f"  mode       {h.mode}",
        f"  duration   {h.duration_s:.2f} s",
        f"  control    {len(h['t'])} steps at {h.control_rate_hz:.4g} Hz",
    ]


def load_events(path: str | Path) -> list[str]:
    """The /log/events texts (mode changes, failsafe, alarms), in time order."""
    return _read(path)[2]


MAX_ALARMS_SHOWN = 10


def inspect_text(path: str | Path, band_m: float = 1.0) -> str:
    """A summary of one recording: what ran, for how long, its alarms and its metrics.

    Read a chunk at a time (:func:`scan_recording`): memory independent of the
    recording's length."""
    from shiphil.metrics import format_metrics_table

    p = Path(path)
    sc = scan_recording(p, band_m)
    lines = [
        f"{p.stem} ({p})",
        f"  scenario   {sc['scenario']}",
        f"  controller {sc['controller']}",
        f"  mode       {sc['mode']}",
        f"  duration   {sc['duration_s']:.2f} s",
        f"  control    {sc['steps']} steps at {sc['control_rate_hz']:.4g} Hz",
    ]
    if not sc["truth"]:
        lines.append(f"  truth      {ESTIMATE_NOTE}")
    alarms = sc["alarms"]
    lines.append(f"  alarms     {sc['n_alarms']}")
    lines += [f"    {a}" for a in alarms[:MAX_ALARMS_SHOWN]]
    if sc["n_alarms"] > MAX_ALARMS_SHOWN:
        lines.append(f"    ... and {sc['n_alarms'] - MAX_ALARMS_SHOWN} more")
    return "\n".join(lines) + "\n\n" + format_metrics_table([(p.stem, sc["metrics"])])


def _inspect_text_loaded(path: str | Path, band_m: float = 1.0) -> str:
    """:func:`inspect_text` from the whole recording in memory (the reference it is tested against)."""
    from shiphil.metrics import format_metrics_table

    p = Path(path)
    h = history_from_recording(p)
    lines = _summary_lines(p.stem, p, h)
    if not h.truth:
        lines.append(f"  truth      {ESTIMATE_NOTE}")
    alarms = [e for e in load_events(p) if _is_alarm(e)]
    lines.append(f"  alarms     {len(alarms)}")
    lines += [f"    {a}" for a in alarms[:MAX_ALARMS_SHOWN]]
    if len(alarms) > MAX_ALARMS_SHOWN:
        lines.append(f"    ... and {len(alarms) - MAX_ALARMS_SHOWN} more")
    return "\n".join(lines) + "\n\n" + format_metrics_table([(p.stem, h.metrics(band_m))])


def _is_alarm(e: str) -> bool:
    return "ALARM" in e or "WARN" in e or "safe state" in e


# ----------------------------------------------------------------------------- streaming


class _Unordered(Exception):
    """An entity's chunks are not in time order: the streaming join does not apply."""


class _EntityReader:
    """One entity's (sim_time ns, value) samples, pulled chunk by chunk in time order."""

    def __init__(self, stream, entity: str) -> None:
        self._it = iter(stream().filter(content=entity, is_static=False))
        self.t = np.zeros(0, np.int64)
        self.v = np.zeros(0)
        self.done = False
        self.seen = False  # any sample at all
        self._floor = None  # every sample at or below this time has been consumed

    def _pull(self) -> None:
        while True:
            try:
                ch = next(self._it)
            except StopIteration:
                self.done = True
                return
            try:
                b = ch.to_record_batch()
            except Exception:  # noqa: BLE001 - a chunk we cannot decode is not ours
                continue
            names = b.schema.names
            if TIME_COL not in names or SCALAR_COL not in names:
                continue
            t = _time_ns(b.column(TIME_COL))
            v = _scalar_values(b.column(SCALAR_COL))
            order = np.argsort(t, kind="stable")
            t, v = t[order], v[order]
            if not len(t):
                continue
            if (len(self.t) and t[0] < self.t[-1]) or (self._floor is not None and t[0] <= self._floor):
                raise _Unordered()
            self.seen = True
            self.t = np.concatenate([self.t, t])
            self.v = np.concatenate([self.v, v])
            return

    def cover(self, t_hi: int) -> None:
        """Pull until a sample after ``t_hi`` is held (or the entity ends)."""
        while not self.done and (not len(self.t) or self.t[-1] <= t_hi):
            self._pull()

    def take(self, t_hi: int) -> tuple[np.ndarray, np.ndarray]:
        """The samples up to ``t_hi`` (consumed)."""
        k = int(np.searchsorted(self.t, t_hi, side="right"))
        out = (self.t[:k], self.v[:k])
        self.t, self.v = self.t[k:], self.v[k:]
        self._floor = t_hi if self._floor is None else max(self._floor, t_hi)
        return out


_METRIC_COLUMNS = ("t", "x", "y", "y_d", "tau_u", "tau_r", "saturated")


def _opener(p: Path):
    """A function giving a fresh sequential stream over the file's chunks. Not Rerun's
    lazy store: its manifest is held in memory, ~1.7 kB a chunk (a recorder writes a
    chunk per entity a second: 740 MB for a 1.5 h recording, measured); a stream per
    entity reads the file once each but holds one chunk."""
    if not p.exists():
        raise RecordingError(f"{p}: file not found")
    if not p.is_file():
        raise RecordingError(f"{p}: not a file")
    import rerun.chunk as rc

    def stream():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return rc.RrdReader(str(p)).stream()

    stream()  # a file that is no recording fails here, before any pass
    return stream


def scan_recording(path: str | Path, band_m: float = 1.0) -> dict:
    """What :func:`inspect_text` shows, read a chunk at a time: each scalar entity
    the metrics need is pulled in time order (a sequential stream of the file
    each, filtered to that entity) and joined on the control steps
    (the samples of ``/reference/x_d``) window by window exactly as
    :func:`history_from_recording` joins the whole (a run of one sim_time is
    never split between windows); the metrics go to a
    :class:`shiphil.metrics.TrackingAccumulator`, the control rate is the
    median step from a count of the step lengths. Static texts and events are
    read on their own; of the alarms only the count and the first ten (in
    sim_time order) are kept. Memory: a window of each entity (a recorder
    chunk, about a second of steps) and the accumulators. A recording whose
    chunks are not in time order is read whole instead."""
    import heapq
    from collections import Counter

    from shiphil.metrics import TrackingAccumulator

    p = Path(path)
    try:
        store = _opener(p)
        texts: dict[str, str] = {}
        for ch in store().filter(is_static=True):
            b = ch.to_record_batch()
            if TEXT_COL in b.schema.names:
                vals = [v for v in b.column(TEXT_COL).to_pylist() if v is not None]
                if vals:
                    v = vals[-1]
                    texts[str(ch.entity_path)] = v[-1] if isinstance(v, list) else str(v)
        n_alarms, first_alarms, meta_events, seq = 0, [], [], 0
        for ch in store().filter(content="/log/events", is_static=False):
            b = ch.to_record_batch()
            if TIME_COL not in b.schema.names or "TextLog:text" not in b.schema.names:
                continue
            for ti, v in zip(_time_ns(b.column(TIME_COL)), b.column("TextLog:text").to_pylist()):
                if v is None:
                    continue
                text = v[-1] if isinstance(v, list) else str(v)
                item = (int(ti), seq, text)
                seq += 1
                if _is_alarm(text):
                    n_alarms += 1
                    heapq.heappush(first_alarms, (-item[0], -item[1], text))  # the ten earliest
                    if len(first_alarms) > MAX_ALARMS_SHOWN:
                        heapq.heappop(first_alarms)
                if text.startswith(("offline run: ", "mode: CONTROL")):
                    meta_events.append(item)
                    meta_events = sorted(meta_events)[:2]
        alarms = [t for _, _, t in sorted(first_alarms, reverse=True)]
        scenario, controller, mode = _meta(p, texts, [e[2] for e in sorted(meta_events)])
        truth = next(iter(store().filter(content="/truth/x", is_static=False)), None) is not None
        entity_of = _entity_map(truth)
        readers = {n: _EntityReader(store, entity_of[n]) for n in _METRIC_COLUMNS}
        base = _EntityReader(store, BASE_ENTITY)
        acc = TrackingAccumulator(band_m)
        steps, dts, t_first, t_last, prev_t = 0, Counter(), None, None, None
        base.cover(-(2**62))
        while len(base.t):
            base.cover(int(base.t[-1]))  # the next chunk is in: the last time's run is whole
            hi = int(base.t[-1]) if base.done else int(base.t[base.t < base.t[-1]][-1]) \
                if np.any(base.t < base.t[-1]) else int(base.t[-1])
            bt, bv = base.take(hi)
            cols = {"x_d": bv.astype(np.float64)}
            for n, r in readers.items():
                r.cover(hi)
                cols[n], ok = _lookup(bt, r.take(hi))
                if n in ("x", "y"):
                    cols[f"ok_{n}"] = ok
            if not readers["t"].seen:
                cols["t"] = bt.astype(np.float64) / 1e9
            keep = cols["ok_x"] & cols["ok_y"] & ~np.isnan(cols["t"]) & np.isfinite(cols["x"]) & np.isfinite(cols["y"])
            t = cols["t"][keep]
            if len(t):
                e = np.hypot(cols["x"][keep] - cols["x_d"][keep], cols["y"][keep] - cols["y_d"][keep])
                acc.add(t, e, cols["tau_u"][keep], cols["tau_r"][keep], cols["saturated"][keep] > 0.5)
                tt = t if prev_t is None else np.concatenate([[prev_t], t])
                d = np.diff(tt)
                dts.update(d[d > 0].tolist())
                steps += len(t)
                t_first = t[0] if t_first is None else t_first
                t_last = prev_t = float(t[-1])
            if len(base.t) == 0 and not base.done:
                base.cover(hi)
    except RecordingError:
        raise
    except _Unordered:
        return _scan_loaded(p, band_m)
    except ValueError as e:
        if "must be" in str(e) or "at least" in str(e):  # the metrics' own (e.g. a missing column: NaN)
            raise
        raise RecordingError(f"{p}: not a readable Rerun recording: {_one_line(e)}") from None
    except Exception as e:  # noqa: BLE001 - rerun raises RuntimeError/ValueError/OSError
        raise RecordingError(f"{p}: not a readable Rerun recording: {_one_line(e)}") from None
    if steps == 0 and not base.seen:
        raise RecordingError(f"{p}: {_no_base(truth)}")
    if not readers["x"].seen:
        raise RecordingError(f"{p}: {NO_STEPS}")
    if steps == 0:
        raise RecordingError(f"{p}: no control step has a {'/truth' if truth else '/estimate'} sample "
                             "at its sim_time")
    rate = 1.0 / _median_of_counts(dts) if dts else float("nan")
    if steps < 2:
        raise RecordingError(f"{p}: fewer than 2 control steps recorded")
    return {"scenario": scenario, "controller": controller, "mode": mode, "steps": steps,
            "control_rate_hz": rate, "duration_s": float(t_last - t_first) + 1.0 / rate,
            "n_alarms": n_alarms, "alarms": alarms, "metrics": acc.result(), "truth": truth}


def _median_of_counts(c) -> float:
    """np.median of the multiset ``c`` (value -> count)."""
    keys = sorted(c)
    cum = np.cumsum([c[k] for k in keys])
    n = int(cum[-1])

    def nth(i: int) -> float:
        return keys[int(np.searchsorted(cum, i + 1))]

    return nth(n // 2) if n % 2 else 0.5 * (nth(n // 2 - 1) + nth(n // 2))


def _scan_loaded(p: Path, band_m: float) -> dict:
    h = history_from_recording(p)
    alarms = [e for e in load_events(p) if _is_alarm(e)]
    return {"scenario": h.scenario, "controller": h.controller, "mode": h.mode, "steps": len(h["t"]),
            "control_rate_hz": h.control_rate_hz, "duration_s": h.duration_s, "n_alarms": len(alarms),
            "alarms": alarms[:MAX_ALARMS_SHOWN], "metrics": h.metrics(band_m), "truth": h.truth}


def _labels(paths: Sequence[Path]) -> list[str]:
    """File stems, made unique (parent dir prefixed) where two are the same."""
    stems = [p.stem for p in paths]
    out = []
    for p, s in zip(paths, stems):
        if stems.count(s) > 1:
            s = f"{p.parent.name}/{s}"
        while s in out:
            s += "'"
        out.append(s)
    return out


def compare_text(paths: Iterable[str | Path], band_m: float = 1.0) -> str:
    """The metrics table with one column per recording (label = file stem)."""
    from shiphil.metrics import format_metrics_table

    ps = [Path(p) for p in paths]
    if not ps:
        raise ValueError("compare_text needs at least one recording")
    labels = _labels(ps)
    hists = [history_from_recording(p) for p in ps]
    lines = []
    for lab, p, h in zip(labels, ps, hists):
        lines.append(f"{lab}: {h.scenario}, {h.controller}, {h.mode}, {h.duration_s:.2f} s, {len(h['t'])} steps ({p})")
    table = format_metrics_table([(lab, h.metrics(band_m)) for lab, h in zip(labels, hists)])
    return "\n".join(lines) + "\n\n" + table
