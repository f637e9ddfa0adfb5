"""A campaign's figures and report.md, from its directory alone
(``results.parquet`` and ``campaign.json``): ``shiphil campaign-report DIR``.

Figures (PNG, matplotlib Agg) in ``DIR/figures/``:

- ``success_rate.png``: ok / failed / error fractions per controller;
- ``convergence_time.png``, ``final_error.png``: their distributions per
  controller (empirical CDFs, the success bound drawn in);
- ``sweep_<path>.png`` for every override that takes more than one value:
  numeric ones against the final error (scatter, coloured by status), the
  others as success rate per value;
- ``grid_heatmap.png`` when the grid has exactly two numeric paths: success
  rate over the grid per controller.

``report.md`` has the counts and success rates per controller, the figures
and the worst cases with their overrides.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shiphil.campaign_spec import COUNTED, CampaignError, success_rate, tally

DPI = 110
CONTROLLER_COLORS = {"nftsmc": "tab:red", "smc": "tab:blue"}
FALLBACK_COLORS = ("tab:green", "tab:purple", "tab:brown", "tab:olive", "tab:cyan")
STATUS_COLORS = {"ok": "tab:green", "failed": "tab:orange", "error": "tab:red"}
MARKERS = ("o", "s", "^", "D", "v")
WORST = 12

_UNITS = [  # name suffix -> unit, longest first
    ("_N2m2s", "N² m² s"), ("_N2s", "N² s"), ("_m2_s", "m² s"), ("_m_s2", "m s²"), ("_rad_s", "rad/s"),
    ("_deg_s", "deg/s"), ("_m_s", "m/s"), ("_Nm", "N m"), ("_kg_m2", "kg m²"), ("_deg", "deg"),
    ("_rad", "rad"), ("_hz", "Hz"), ("_kg", "kg"), ("_N", "N"), ("_m", "m"), ("_s", "s"),
]


def label_of(path: str) -> str:
    """``environment.current.speed_m_s`` -> ``environment.current.speed (m/s)``."""
    head, _, last = path.rpartition(".")
    for suffix, unit in _UNITS:
        if last.endswith(suffix) and len(last) > len(suffix):
            last = f"{last[: -len(suffix)]} ({unit})"
            break
    return f"{head}.{last}" if head else last


def _color(controller: str, controllers: Sequence[str]) -> str:
    if controller in CONTROLLER_COLORS:
        return CONTROLLER_COLORS[controller]
    others = [c for c in controllers if c not in CONTROLLER_COLORS]
    return FALLBACK_COLORS[others.index(controller) % len(FALLBACK_COLORS)]


def _figure(title: str, ncols: int = 1, figsize=(8.0, 5.0)):
    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    fig.suptitle(title, fontsize=12)
    for ax in axes:
        ax.grid(True, alpha=0.35)
    return fig, list(axes)


def _slug(path: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", path)


def _short(value: Any, width: int = 40, keys: Sequence[str] | None = None) -> str:
    """A cell for tables and tick labels: a JSON table (a whole trajectory) by
    its kind and its values (only ``keys``, the ones that differ, if given)."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    text = str(value)
    if text.startswith("{"):
        try:
            d = json.loads(text)
        except ValueError:
            d = None
        if isinstance(d, dict):
            items = [f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in d.items()
                     if k != "kind" and not isinstance(v, (list, dict)) and (keys is None or k in keys)]
            text = " ".join([str(d.get("kind", "")), ", ".join(items)]).strip()
    return text if len(text) <= width else text[: width - 1] + "…"


def _varying_keys(values: Sequence[Any]) -> list[str] | None:
    """For JSON tables: the keys whose value differs between the tables that have them."""
    dicts = []
    for v in values:
        try:
            d = json.loads(v) if isinstance(v, str) and v.startswith("{") else None
        except ValueError:
            d = None
        if not isinstance(d, dict):
            return None
        dicts.append(d)
    keys = {k for d in dicts for k in d}
    return [k for k in keys if len({json.dumps(d[k]) for d in dicts if k in d}) > 1]


def _tick(text: str, width: int = 18) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width)[:4])


class _Data:
    def __init__(self, directory: Path) -> None:
        import pyarrow.parquet as pq

        self.dir = Path(directory)
        meta_path, res_path = self.dir / "campaign.json", self.dir / "results.parquet"
        if not meta_path.exists() or not res_path.exists():
            raise CampaignError(f"{self.dir}: not a campaign directory (needs campaign.json and results.parquet)")
        self.meta = json.loads(meta_path.read_text())
        self.rows = pq.read_table(res_path).to_pylist()
        self.controllers = [c for c in self.meta["controllers"] if any(r["controller"] == c for r in self.rows)]
        self.sources: dict[str, str] = {k: v for k, v in self.meta.get("sources", {}).items() if k != "seed"}
        self.success: dict[str, dict] = self.meta.get("success", {})

    def of(self, controller: str) -> list[dict]:
        return [r for r in self.rows if r["controller"] == controller]

    def values(self, rows: Sequence[dict], col: str) -> np.ndarray:
        return np.array([np.nan if r.get(col) is None else float(r[col]) for r in rows], dtype=float)


# -------------------------------------------------------------- figures ----


def _success_figure(d: _Data, out: Path) -> Path:
    fig, (ax,) = _figure(f"{d.meta['name']}: outcome per controller", figsize=(7.0, 4.5))
    x = np.arange(len(d.controllers))
    bottom = np.zeros(len(x))
    for status in COUNTED:
        frac = []
        for c in d.controllers:
            st = [r["status"] for r in d.of(c) if r["status"] in COUNTED]
            frac.append(sum(1 for s in st if s == status) / len(st) if st else 0.0)
        frac = np.array(frac)
        ax.bar(x, frac, bottom=bottom, color=STATUS_COLORS[status], label=status, width=0.55)
        for xi, b, f in zip(x, bottom, frac):
            if f >= 0.04:
                ax.text(xi, b + f / 2, f"{100 * f:.0f}%", ha="center", va="center", fontsize=10, color="white")
        bottom += frac
    ticks = []
    for c in d.controllers:
        st = [r["status"] for r in d.of(c)]
        rate = success_rate(st)
        ticks.append(f"{c.upper()}\n{len(st)} cases, success {100 * rate:.0f}%" if rate is not None else c.upper())
    ax.set_xticks(x, ticks)
    ax.set_ylim(0, 1.0)
    ax.set_ylabel("fraction of cases")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False, title="status")
    path = out / "success_rate.png"
    fig.savefig(path)
    return path


def _ecdf_figure(d: _Data, out: Path, metric: str, title: str, xlabel: str, log: bool) -> Path:
    fig, (ax,) = _figure(f"{d.meta['name']}: {title}", figsize=(8.0, 4.8))
    col = f"metrics.{metric}"
    for i, c in enumerate(d.controllers):
        rows = [r for r in d.of(c) if r["status"] in COUNTED]
        v = d.values(rows, col)
        finite = np.sort(v[np.isfinite(v)])
        n = len(rows)
        if n == 0:
            continue
        missing = n - len(finite)
        y = np.arange(1, len(finite) + 1) / n
        why = "never converged" if metric == "convergence_time_s" else "without a value (errors)"
        note = f", {missing} of {n} {why}" if missing else ""
        if len(finite):
            ax.step(np.concatenate([[finite[0]], finite]), np.concatenate([[0.0], y]), where="post",
                    color=_color(c, d.controllers), linewidth=1.6, label=f"{c.upper()} (n = {n}{note})")
    stepped = bool(ax.lines)  # a distribution drawn (the bound's line below is not one)
    if not stepped:
        ax.text(0.5, 0.5, f"no run has a value of {metric}", transform=ax.transAxes, ha="center", va="center")
    bound = d.success.get(metric, {})
    for side in ("max", "min"):
        if side in bound:
            ax.axvline(bound[side], color="black", linestyle="--", linewidth=1.1, label=f"success bound ({side} {bound[side]:g})")
    if log and stepped:  # (a bound's axvline alone has list data: .size raised on it)
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of cases at or below")
    ax.set_ylim(0, 1.02)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower right", fontsize=9)
    path = out / f"{metric}.png"
    fig.savefig(path)
    return path


def _is_numeric(values: Sequence[Any]) -> bool:
    vals = [v for v in values if v is not None]
    return bool(vals) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)


def _sweep_figure(d: _Data, out: Path, key: str) -> Path | None:
    vals = [r.get(key) for r in d.rows]
    distinct = {json.dumps(v) for v in vals if v is not None}
    if len(distinct) < 2:
        return None
    kind = d.sources.get(key, "")
    if _is_numeric(vals):
        fig, (ax,) = _figure(f"{d.meta['name']}: final error against {key} ({kind})", figsize=(8.5, 5.0))
        fe = d.values(d.rows, "metrics.final_error_m")
        top = np.nanmax(fe) * 3 if np.isfinite(fe).any() else 1.0
        for ci, c in enumerate(d.controllers):
            for status in COUNTED:
                sel = [i for i, r in enumerate(d.rows) if r["controller"] == c and r["status"] == status]
                if not sel:
                    continue
                x = np.array([float(d.rows[i][key]) if d.rows[i][key] is not None else np.nan for i in sel])
                y = np.array([fe[i] if np.isfinite(fe[i]) else top for i in sel])
                ax.scatter(x, y, s=22, marker=MARKERS[ci % len(MARKERS)], color=STATUS_COLORS[status],
                           alpha=0.75, edgecolors="none", label=f"{c.upper()} {status}")
        bound = d.success.get("final_error_m", {})
        if "max" in bound:
            ax.axhline(bound["max"], color="black", linestyle="--", linewidth=1.1, label=f"bound {bound['max']:g} m")
        ax.set_yscale("log")
        ax.set_xlabel(label_of(key))
        ax.set_ylabel("final position error (m); errors drawn at the top")
        ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    else:
        cats = []
        for v in vals:
            if v is not None and v not in cats:
                cats.append(v)
        fig, (ax,) = _figure(f"{d.meta['name']}: success rate per {key} ({kind})",
                             figsize=(max(7.0, 1.3 * len(cats) + 3), 5.0))
        width = 0.8 / max(1, len(d.controllers))
        for ci, c in enumerate(d.controllers):
            rates, ns = [], []
            for cat in cats:
                st = [r["status"] for r in d.of(c) if r.get(key) == cat]
                rate = success_rate(st)
                rates.append(rate if rate is not None else 0.0)
                ns.append(len(st))
            xs = np.arange(len(cats)) + (ci - (len(d.controllers) - 1) / 2) * width
            ax.bar(xs, rates, width=width, color=_color(c, d.controllers), label=c.upper())
            for xi, rt, n in zip(xs, rates, ns):
                ax.text(xi, rt + 0.01, f"{100 * rt:.0f}%\nn={n}", ha="center", va="bottom", fontsize=7)
        vary = _varying_keys(cats)
        ax.set_xticks(np.arange(len(cats)), [_tick(_short(c, 72, vary)) for c in cats], fontsize=8)
        ax.set_ylim(0, 1.15)
        ax.set_xlabel(label_of(key))
        ax.set_ylabel("success rate (ok / cases)")
        ax.legend(loc="upper right", fontsize=9)
    path = out / f"sweep_{_slug(key)}.png"
    fig.savefig(path)
    return path


def _heatmap_figure(d: _Data, out: Path) -> Path | None:
    grid = {k: v for k, v in d.meta.get("grid", {}).items() if k in d.sources and len(v) > 1}
    if len(grid) != 2 or not all(_is_numeric(v) for v in grid.values()):
        return None
    (kx, xs), (ky, ys) = list(grid.items())
    fig, axes = _figure(f"{d.meta['name']}: success rate over the grid", ncols=len(d.controllers),
                        figsize=(4.2 * len(d.controllers) + 1.2, 4.4))
    im = None
    for ax, c in zip(axes, d.controllers):
        ax.grid(False)
        m = np.full((len(ys), len(xs)), np.nan)
        for iy, yv in enumerate(ys):
            for ix, xv in enumerate(xs):
                st = [r["status"] for r in d.of(c) if r.get(kx) == xv and r.get(ky) == yv]
                rate = success_rate(st)
                if rate is not None:
                    m[iy, ix] = rate
                    ax.text(ix, iy, f"{100 * rate:.0f}%\nn={len(st)}", ha="center", va="center", fontsize=8,
                            color="black" if 0.3 < rate < 0.8 else "white")
        im = ax.imshow(m, origin="lower", vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
        ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
        ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
        ax.set_xlabel(label_of(kx))
        ax.set_ylabel(label_of(ky))
        ax.set_title(c.upper())
    if im is not None:
        fig.colorbar(im, ax=axes, label="success rate", shrink=0.9)
    path = out / "grid_heatmap.png"
    fig.savefig(path)
    return path


# --------------------------------------------------------------- report ----


def _worst(d: _Data) -> list[dict]:
    """Errors first, then failed and ok by final error, largest first."""
    rank = {"error": 0, "failed": 1, "ok": 2}

    def key(r):
        fe = r.get("metrics.final_error_m")
        return (rank.get(r["status"], 3), -(fe if fe is not None and math.isfinite(fe) else math.inf))

    return sorted([r for r in d.rows if r["status"] in COUNTED], key=key)[:WORST]


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if math.isfinite(v) else str(v)
    return str(v)


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _by_group(d: _Data, varying: Sequence[str], max_values: int = 8) -> list[str]:
    """A success table per override that takes a few values (actuators,
    sensors, a grid axis): ok / counted runs per value and controller."""
    out: list[str] = []
    for key in varying:
        vals = sorted({json.dumps(r.get(key), sort_keys=True) for r in d.rows})
        if not 1 < len(vals) <= max_values:
            continue
        out += [f"## Success by `{key}`", "", "| " + " | ".join([key, *(c.upper() for c in d.controllers)]) + " |",
                "| --- | " + " | ".join("---:" for _ in d.controllers) + " |"]
        for v in vals:
            cells = [_short(json.loads(v), 60)]
            for c in d.controllers:
                st = [r["status"] for r in d.of(c) if json.dumps(r.get(key), sort_keys=True) == v]
                counted = [x for x in st if x in COUNTED]
                ok = sum(1 for x in counted if x == "ok")
                inf = sum(1 for x in st if x == "infeasible")
                rate = f"{100 * ok / len(counted):.1f}%" if counted else "-"
                cells.append(f"{rate} ({ok}/{len(counted)}" + (f", {inf} infeasible)" if inf else ")"))
            out.append("| " + " | ".join(_md_cell(str(c)) for c in cells) + " |")
        out.append("")
    return out


def _failures(d: _Data, keys: Sequence[str]) -> list[str]:
    """Every run that failed or erred, with its cause; every infeasible case."""
    bad = [r for r in d.rows if r["status"] in ("failed", "error")]
    out = ["", f"## Every failure ({len(bad)})", ""]
    if bad:
        head = ["case", "controller", "status", *keys, "cause"]
        out += ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
        for r in sorted(bad, key=lambda r: (r["case_id"], r["controller"])):
            cells = [r["case_id"], r["controller"].upper(), r["status"], *(_short(r.get(k), 60) for k in keys),
                     r["error"] or ""]
            out.append("| " + " | ".join(_md_cell(str(c)) for c in cells) + " |")
    inf = {}
    for r in d.rows:
        if r["status"] == "infeasible":
            inf.setdefault(r["case_id"], r)
    if inf:
        out += ["", f"## Infeasible cases ({len(inf)})", "", "| case | " + " | ".join(keys) + " | why |",
                "| --- | " + " | ".join("---" for _ in keys) + " | --- |"]
        for cid, r in sorted(inf.items()):
            cells = [cid, *(_short(r.get(k), 60) for k in keys), r["error"] or ""]
            out.append("| " + " | ".join(_md_cell(str(c)) for c in cells) + " |")
    return out


def write_report(directory: str | Path) -> list[Path]:
    """Draw the figures and write report.md; returns the paths written."""
    d = _Data(Path(directory))
    figdir = d.dir / "figures"
    figdir.mkdir(exist_ok=True)
    for old in figdir.glob("*.png"):
        old.unlink()
    figs = [_success_figure(d, figdir)]
    bands = sorted({r.get("metrics.convergence_band_m") or 1.0 for r in d.rows})
    band_text = " or ".join(f"{b:g}" for b in bands) if bands else "1"
    figs.append(_ecdf_figure(d, figdir, "convergence_time_s", "convergence time",
                             f"time to stay within the band, {band_text} m (s)" if len(bands) > 1
                             else f"time to stay within {band_text} m (s)", log=False))
    figs.append(_ecdf_figure(d, figdir, "final_error_m", "final position error", "final position error (m)", log=True))
    heat = _heatmap_figure(d, figdir)
    if heat is not None:
        figs.append(heat)
    for key in d.sources:  # one value only: _sweep_figure draws nothing
        p = _sweep_figure(d, figdir, key)
        if p is not None:
            figs.append(p)

    m = d.meta
    lines = [f"# Campaign {m['name']}", ""]
    if m.get("description"):
        lines += [m["description"], ""]
    planned = m.get("planned_rows", len(d.rows))
    counts = tally([r["status"] for r in d.rows])
    lines += [
        f"{len(d.rows)} of {planned} runs ({m.get('cases')} cases x {len(m['controllers'])} controllers), "
        f"mode {m['mode']}, base scenario `{m['scenario']}`, seed {m.get('seed')}"
        + ("" if len(d.rows) == planned else " (**incomplete**: `shiphil campaign FILE --out DIR --resume`)"),
        f"ok {counts['ok']}, failed {counts['failed']}, errors {counts['error']}"
        + (f", infeasible {counts['infeasible']} (the feasibility check rejected them before the run; "
           "counted neither as successes nor as failures)" if counts.get("infeasible") else "") + ".",
        "",
    ]
    if d.success:
        bounds = ", ".join(f"`{k}` " + " and ".join(f"{s} {v:g}" for s, v in b.items()) for k, b in d.success.items())
        lines += [f"A case is ok when {bounds}.", ""]
    lines += ["| controller | runs | ok | failed | errors | success rate | median convergence (s) | "
              "median final error (m) | p90 final error (m) |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for c in d.controllers:
        rows = d.of(c)
        t = tally([r["status"] for r in rows])
        rate = success_rate([r["status"] for r in rows])
        conv = d.values(rows, "metrics.convergence_time_s")
        fe = d.values(rows, "metrics.final_error_m")
        fin_fe = fe[np.isfinite(fe)]
        med_conv = np.median(conv[np.isfinite(conv)]) if np.isfinite(conv).any() else None
        lines.append(
            f"| {c.upper()} | {len(rows)} | {t['ok']} | {t['failed']} | {t['error']} | "
            f"{'-' if rate is None else f'{100 * rate:.1f}%'} | {_fmt(med_conv)} | "
            f"{_fmt(float(np.median(fin_fe)) if len(fin_fe) else None)} | "
            f"{_fmt(float(np.percentile(fin_fe, 90)) if len(fin_fe) else None)} |"
        )
    never = sum(1 for r in d.rows if r["status"] in ("ok", "failed") and r.get("metrics.convergence_time_s") is None)
    lines += ["", f"The median convergence time is over the runs that converged ({never} runs never did).", ""]
    fixed = {k for k in d.sources if len({json.dumps(r.get(k)) for r in d.rows}) <= 1}
    varying = [k for k in d.sources if k not in fixed]
    if varying:
        lines += ["Overrides: " + ", ".join(f"`{k}` ({d.sources[k]})" for k in varying) + ".", ""]
    if fixed and d.rows:
        lines += ["The same in every case: " + ", ".join(f"`{k}` = {_short(d.rows[0].get(k), 60)}" for k in sorted(fixed))
                  + ".", ""]
    lines += _by_group(d, varying)
    lines += ["## Figures", ""]
    for p in figs:
        lines += [f"![{p.stem}](figures/{p.name})", ""]
    lines += ["## Worst cases", "", "Errors first, then by final position error; recordings (if kept) in "
              "`recordings/CASE-CONTROLLER.rrd`.", ""]
    keys = varying
    head = ["case", "controller", "status", "final error (m)", "convergence (s)", *keys, "message"]
    lines += ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    for r in _worst(d):
        cells = [r["case_id"], r["controller"].upper(), r["status"], _fmt(r.get("metrics.final_error_m")),
                 _fmt(r.get("metrics.convergence_time_s")), *(_short(r.get(k), 60) for k in keys), r["error"] or ""]
        lines.append("| " + " | ".join(_md_cell(str(c)) for c in cells) + " |")
    lines += _failures(d, keys)
    report = d.dir / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return [report, *figs]
