"""The paper's comparison figures and tables (Zheng et al. 2025, Figs. 3-12).

:func:`plot_comparison` draws, for one scenario, the five figures the paper
shows per trajectory (trajectory, position and yaw, position errors, velocity
errors, control inputs) with every controller on the same axes and the
reference dashed black.  :func:`make_paper` runs both paper scenarios with
both controllers offline, draws the figures and writes ``results.md`` and
``results.json``.

Figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg
canvas directly: no pyplot, no global state, no display needed.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shipbase.config import load_scenario
from shipbase.resources import config_root, scenario_path
from shiphil.inspect import _labels, history_from_recording
from shiphil.metrics import metrics_markdown_table
from shiphil.offline import RunHistory, run_offline
from shiphil.progress import make as make_progress

__all__ = ["plot_comparison", "make_paper", "DEFAULT_SCENARIOS"]

DEFAULT_SCENARIOS = ("paper_line", "paper_curve")  # the shipped ones (shipbase.resources)

DPI = 110
FIGSIZE = (9.0, 6.0)
START_MARKERS = ("s", "D", "o", "^", "v", "P")
REF_STYLE = dict(color="black", linestyle="--", linewidth=1.2, label="reference", zorder=5)

# Known controllers: colour, line width, alpha, z-order (NFTSMC on top).
_STYLES = {
    "NFTSMC": dict(color="tab:red", linewidth=1.3, alpha=0.95, zorder=4),
    "SMC": dict(color="tab:blue", linewidth=0.8, alpha=0.75, zorder=3),
}
_FALLBACK_COLORS = ("tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:olive")


def _styles(labels: Iterable[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    extra = iter(_FALLBACK_COLORS * 4)
    for lab in labels:
        style = _STYLES.get(lab.upper())
        if style is None:
            style = dict(color=next(extra), linewidth=1.0, alpha=0.85, zorder=2)
        out[lab] = dict(style)
    return out


def _draw_order(runs: Mapping[str, RunHistory]) -> list[str]:
    """Labels in drawing order: SMC (chattering, thin) below, NFTSMC last, on top."""
    return sorted(runs, key=lambda lab: _styles([lab])[lab]["zorder"])


def _new_figure(nrows: int, title: str, *, sharex: bool = True, figsize=FIGSIZE):
    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, 1, sharex=sharex, squeeze=False)[:, 0]
    fig.suptitle(title, fontsize=12)
    for ax in axes:
        ax.grid(True, alpha=0.35)
    return fig, list(axes)


def _fig_legend(fig: Figure, axes) -> None:
    """One legend for the whole figure, below the panels: it never covers data."""
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels and not lab.startswith("_"):
                handles.append(h)
                labels.append(lab)
    # as many columns as fit the figure's width (a 9-inch figure holds about 110 characters of
    # 9-point text with the handles): long recording names went past its edges, cut off
    width_chars = fig.get_figwidth() * 12.5
    per = max(len(lab) for lab in labels) + 6 if labels else 1
    fig.legend(handles, labels, loc="outside lower center", ncol=max(1, min(len(labels), 6, int(width_chars // per))),
               fontsize=9, frameon=False)


def _save(fig: Figure, out_dir: Path, name: str) -> Path:
    path = out_dir / name
    fig.savefig(path, dpi=DPI, format="png")
    return path


def _robust_range(arrays: Iterable[np.ndarray], symmetric: bool, pct: float = 99.5,
                  factor: float = 1.3) -> tuple[float, float]:
    """A y range that ignores short initial spikes.

    Symmetric: +-``factor`` times the ``pct``-th percentile of |y|.  Otherwise
    the ``100 - pct`` .. ``pct`` percentile range widened by ``factor`` about
    its middle, and extended to include 0.
    """
    allv = np.concatenate([np.asarray(a, dtype=float).ravel() for a in arrays])
    allv = allv[np.isfinite(allv)]
    if allv.size == 0:
        return -1.0, 1.0
    if symmetric:
        lim = float(np.percentile(np.abs(allv), pct)) * factor
        if lim <= 0.0:
            lim = float(np.max(np.abs(allv))) * factor or 1.0
        return -lim, lim
    lo, hi = (float(v) for v in np.percentile(allv, [100.0 - pct, pct]))
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * factor
    if half <= 0.0:
        half = abs(mid) * 0.1 or 1.0
    return min(0.0, mid - half), max(0.0, mid + half)


def _conv_time(run: RunHistory) -> float | None:
    return run.metrics().get("convergence_time_s")


def _fmt_conv(tc: float | None) -> str:
    return "never" if tc is None else f"{tc:.1f} s"


# ------------------------------------------------------------------ figures --


EAST_LABEL = "east, y (m)"
NORTH_LABEL = "north, x (m)"


def _map_axes(ax) -> None:
    """A plan view as on a chart and in the Rerun map: east to the right, north
    up, one metre the same length on both axes."""
    ax.set_xlabel(EAST_LABEL)
    ax.set_ylabel(NORTH_LABEL)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.35)


def _plot_trajectory(runs, order, styles, title, out_dir, stem) -> Path:
    """The paths in the horizontal plane, east right and north up at equal
    scale (NED: x north, y east, so y is drawn across and x up).

    A long straight run is a thin strip at equal scale: it is drawn whole in a
    narrow panel, beside (a northward run) or above (an eastward one) a zoom on
    the approach (1.5x the slowest convergence, + 5 s), both at equal scale.
    """
    ref = runs[order[-1]]
    xr, yr = ref["x_d"], ref["y_d"]
    xs = np.concatenate([xr] + [runs[k]["x"] for k in order])
    ys = np.concatenate([yr] + [runs[k]["y"] for k in order])
    span_n = float(np.ptp(xs)) or 1.0
    span_e = float(np.ptp(ys)) or 1.0
    tall, wide = span_n / span_e > 3.0, span_e / span_n > 3.0
    tcs = [_conv_time(runs[k]) for k in order]
    t_end = float(ref["t"][-1])
    t_zoom = min(t_end, 1.5 * max([tc for tc in tcs if tc is not None] or [t_end / 4]) + 5.0)

    fig = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(title, fontsize=12)
    if tall:  # the whole run as a narrow column at the left, the zoom beside it
        ax_full, ax_zoom = fig.subplots(1, 2, width_ratios=[1, 1.6])
    elif wide:
        ax_full, ax_zoom = fig.subplots(2, 1, height_ratios=[1, 2.2])
    else:
        ax_full, ax_zoom = fig.subplots(1, 1), None

    for ax, zoom in ((ax_full, False), (ax_zoom, True)):
        if ax is None:
            continue
        sel = ref["t"] <= t_zoom if zoom else slice(None)
        ax.plot(yr[sel], xr[sel], **REF_STYLE)
        ax.plot(yr[0], xr[0], marker="o", mfc="white", mec="black", ms=6, ls="none", zorder=6,
                label="reference start")
        for i, k in enumerate(order):
            r = runs[k]
            s = r["t"] <= t_zoom if zoom else slice(None)
            st = styles[k]
            ax.plot(r["y"][s], r["x"][s], color=st["color"], lw=max(st["linewidth"], 1.1),
                    alpha=st["alpha"], zorder=st["zorder"], label=k)
            # runs from one start: each its own open marker, the earlier ones larger, so none hides another
            ax.plot(r["y"][0], r["x"][0], marker=START_MARKERS[i % len(START_MARKERS)], mfc="none",
                    mec=st["color"], mew=1.5, ms=7 + 3 * (len(order) - 1 - i), ls="none", zorder=7,
                    label=f"{k} start")
        _map_axes(ax)
    if ax_zoom is not None:
        ax_full.set_title("whole run", fontsize=9)
        ax_zoom.set_title(f"approach, first {t_zoom:.0f} s", fontsize=9)
        if tall:
            ax_full.tick_params(axis="x", labelrotation=90)
    _fig_legend(fig, [ax_full])
    return _save(fig, out_dir, f"{stem}_trajectory.png")


def _plot_position(runs, order, styles, title, out_dir, stem) -> Path:
    fig, axes = _new_figure(3, f"{title}: position and heading", figsize=(9.0, 7.0))
    ref = runs[order[-1]]
    t = ref["t"]
    course = np.degrees(np.unwrap(np.arctan2(ref["dy_d"], ref["dx_d"])))
    for k in order:
        r = runs[k]
        st = styles[k]
        psi = np.degrees(np.unwrap(r["psi"]))
        # Same branch as the reference course (heading is defined modulo 360 deg).
        psi -= 360.0 * round((psi[0] - course[0]) / 360.0)
        for ax, y in zip(axes, (r["x"], r["y"], psi)):
            ax.plot(r["t"], y, label=k, **st)
    axes[0].plot(t, ref["x_d"], **dict(REF_STYLE, label="reference $x_d$, $y_d$"))
    axes[1].plot(t, ref["y_d"], **dict(REF_STYLE, label="reference $x_d$, $y_d$"))
    axes[2].plot(t, course, **dict(REF_STYLE, linestyle=":", linewidth=1.6,
                                   label="reference course atan2($\\dot y_d$, $\\dot x_d$)"))
    for ax, lab in zip(axes, ("north x (m)", "east y (m)", "yaw ψ (deg, unwrapped)")):
        ax.set_ylabel(lab)
    axes[-1].set_xlabel("time (s)")
    _fig_legend(fig, axes)
    return _save(fig, out_dir, f"{stem}_position.png")


def _plot_position_error(runs, order, styles, title, out_dir, stem) -> Path:
    fig, axes = _new_figure(3, f"{title}: position tracking errors", figsize=(9.0, 7.0))
    band = 1.0
    conv = []
    for k in order:
        r = runs[k]
        st = styles[k]
        axes[0].plot(r["t"], r["x_e"], label=k, **st)
        axes[1].plot(r["t"], r["y_e"], label=k, **st)
        axes[2].semilogy(r["t"], np.maximum(r.position_error(), 1e-6), label=k, **st)
        m = r.metrics()
        band = m["convergence_band_m"]
        tc = m["convergence_time_s"]
        conv.append(f"{k} {_fmt_conv(tc)}")
        if tc is not None:
            axes[2].axvline(tc, color=st["color"], lw=0.9, ls=":", alpha=0.9)
    axes[2].axhline(band, color="black", ls="--", lw=1.0, label=f"{band:g} m band")
    for ax in axes[:2]:
        ax.axhline(0.0, color="black", ls="--", lw=0.8, alpha=0.7)
    lo, hi = axes[2].get_ylim()
    axes[2].set_ylim(max(lo, 1e-3), hi)
    axes[2].set_title(
        f"error norm |e| = |p - $p_d$|; stays below {band:g} m from (dotted): " + ", ".join(conv),
        fontsize=9,
    )
    axes[0].set_ylabel("$x_e = x - x_d$ (m)")
    axes[1].set_ylabel("$y_e = y - y_d$ (m)")
    axes[2].set_ylabel("|e| (m, log scale)")
    axes[2].set_xlabel("time (s)")
    _fig_legend(fig, axes)
    return _save(fig, out_dir, f"{stem}_position_error.png")


def _plot_velocity_error(runs, order, styles, title, out_dir, stem) -> Path:
    fig, axes = _new_figure(2, f"{title}: velocity tracking errors")
    for k in order:
        r = runs[k]
        st = styles[k]
        axes[0].plot(r["t"], r["u_e"], label=k, **st)
        axes[1].plot(r["t"], r["v_e"], label=k, **st)
    for ax in axes:
        ax.axhline(0.0, color="black", ls="--", lw=0.8, alpha=0.7)
    axes[0].set_ylabel("$u_e = u - α_u$ (m/s)")
    axes[1].set_ylabel("$v_e = v - α_v$ (m/s)")
    axes[1].set_xlabel("time (s)")
    _fig_legend(fig, axes)
    return _save(fig, out_dir, f"{stem}_velocity_error.png")


def _zoom_window(runs, order, width_s: float = 2.0) -> tuple[float, float, bool]:
    """A short window in the steady part, to show the command sample by sample.

    Returns (start, end, steady): ``steady`` is False if no run converged.
    """
    t = runs[order[-1]]["t"]
    t0, t1 = float(t[0]), float(t[-1])
    tcs = [_conv_time(runs[k]) for k in order]
    steady = all(c is not None for c in tcs)
    tc = max([c for c in tcs if c is not None] or [0.0])
    start = t0 + tc + 0.5 * (t1 - t0 - tc) - 0.5 * width_s
    start = min(max(start, t0), max(t0, t1 - width_s))
    return start, min(t1, start + width_s), steady


def _plot_controls(runs, order, styles, title, out_dir, stem) -> Path:
    fig = Figure(figsize=(10.0, 6.0), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(f"{title}: control inputs", fontsize=12)
    grid = fig.subplots(2, 2, width_ratios=[3, 1], sharex="col")
    w0, w1, steady = _zoom_window(runs, order)
    cols = (("tau_u", 1e-3, "$τ_u$ (kN)", False, "kN"), ("tau_r", 1e-3, "$τ_r$ (kN m)", True, "kN m"))
    for (ax, axz), (col, scale, lab, sym, unit) in zip(grid, cols):
        ax.grid(True, alpha=0.35)
        axz.grid(True, alpha=0.35)
        sig = []
        for k in order:
            r = runs[k]
            st = dict(styles[k])
            # thin lines so the chattering shows as a band, not a solid block
            st["linewidth"] = min(st["linewidth"], 0.7)
            y = r[col] * scale
            sig.append(y)
            ax.plot(r["t"], y, label=k, **st)
            sel = (r["t"] >= w0) & (r["t"] <= w1)
            # zero-order hold: the command is constant over each control period
            axz.plot(r["t"][sel], y[sel], drawstyle="steps-post",
                     **dict(st, linewidth=max(st["linewidth"], 0.9)))
        lo, hi = _robust_range(sig, symmetric=sym)
        pmin = min(float(np.min(s)) for s in sig)
        pmax = max(float(np.max(s)) for s in sig)
        ax.set_ylabel(lab)
        if pmin < lo or pmax > hi:
            ax.set_ylim(lo, hi)
            how = "±1.3 × 99.5th pct of |τ|" if sym else "0.5-99.5th pct range × 1.3"
            cut = [f"{name} {v:.3g} {unit}" for name, v, out in (("min", pmin, pmin < lo), ("max", pmax, pmax > hi))
                   if out]
            ax.set_title(f"y clipped to {how}; {' and '.join(cut)} not shown", fontsize=8)  # (only what is cut)
        else:
            ax.set_title(f"full range {pmin:.3g} .. {pmax:.3g} {unit}", fontsize=8)
        axz.set_title(f"zoom {w0:.4g}-{w1:.4g} s" + (" (after convergence)" if steady else ""),
                      fontsize=8)
        axz.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4))
    grid[-1][0].set_xlabel("time (s)")
    grid[-1][1].set_xlabel("time (s)")
    _fig_legend(fig, [grid[0][0]])
    return _save(fig, out_dir, f"{stem}_controls.png")


def plot_comparison(runs: dict[str, RunHistory], title: str, out_dir: Path, stem: str) -> list[Path]:
    """Draw the paper's five comparison figures for one scenario.

    ``runs`` maps a controller label ("NFTSMC", "SMC") to its history of the
    same scenario.  Writes ``{stem}_trajectory.png``, ``{stem}_position.png``,
    ``{stem}_position_error.png``, ``{stem}_velocity_error.png`` and
    ``{stem}_controls.png`` into ``out_dir`` (created if needed) and returns
    their paths in that order.
    """
    if not runs:
        raise ValueError("plot_comparison needs at least one run")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    order = _draw_order(runs)
    styles = _styles(order)
    args = (runs, order, styles, title, out_dir, stem)
    return [
        _plot_trajectory(*args),
        _plot_position(*args),
        _plot_position_error(*args),
        _plot_velocity_error(*args),
        _plot_controls(*args),
    ]


# -------------------------------------------------------------------- paper --


def _display_path(p: Path) -> str:
    """A shipped file as configs/... (where it is in the repository, and how
    scenario_path finds it from anywhere); another relative to the current
    directory when under it."""
    p = p.resolve()
    for base, prefix in ((config_root().resolve(), Path("configs")), (Path.cwd().resolve(), Path())):
        try:
            return (prefix / p.relative_to(base)).as_posix()
        except ValueError:
            pass
    return str(p)


def _label(controller: str) -> str:
    return controller.upper()


VARIANTS = {
    "paper": "the paper's structure as printed, with our documented departures",
    "robust": "the default HIL controller: disturbance observer, actuator-aware laws, turn first",
}


def _with_variant(scenario, variant: str):
    return scenario.model_copy(update={"controller": scenario.controller.model_copy(update={"variant": variant})})


def make_paper(
    out_dir: Path,
    scenarios: Iterable[str | Path] = DEFAULT_SCENARIOS,
    controllers: Iterable[str] = ("nftsmc", "smc"),
    actuators: str | None = None,
    duration_s: float | None = None,
    runs_dir: str | Path | None = None,
    variants: Iterable[str] = ("paper", "robust"),
    progress=False,
) -> dict:
    """Run every scenario with every controller offline; figures and tables.

    Every scenario runs in each controller variant (``controller.variant``):
    "paper" reproduces the paper as printed (with our documented departures,
    docs/controller.md), "robust" is the default HIL controller. Both
    controllers of a variant share everything but their laws.

    Runs are recorded to ``runs_dir`` (default ``out_dir/runs``, not committed)
    and the figures are drawn from the recordings.

    Writes the figures of :func:`plot_comparison` per scenario and variant
    (stem = the scenario name for "paper", ``NAME_robust`` for "robust"),
    ``results.md`` (a metrics table per scenario and variant, the config
    files, control rate and actuator model used) and ``results.json``
    (``{scenario: {variant: {controller: metrics}}}``) into ``out_dir``.
    ``actuators`` and ``duration_s`` override the scenario files' values when
    given. ``progress=True`` prints a progress line for the whole batch on
    stderr (shiphil.progress): simulated time of all runs, speed, ETA.
    Returns the ``results.json`` dict.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    controllers = tuple(controllers)
    variants = tuple(variants)
    results: dict[str, dict[str, Any]] = {}
    md: list[str] = ["# NFTSMC vs SMC: the paper's scenarios, offline", ""]
    used: list[str] = []
    rec_dir = Path(runs_dir) if runs_dir is not None else out_dir / "runs"
    loaded = []
    for spath in scenarios:
        path = scenario_path(spath)
        loaded.append((path, load_scenario(path, actuators=actuators, duration_s=duration_s)))
    n_runs = len(loaded) * len(variants) * len(controllers)
    batch = make_progress(progress, sum(b.duration_s for _, b in loaded) * len(variants) * len(controllers),
                          "paper")
    done_s, i_run = 0.0, 0
    try:
        for path, base in loaded:
            results[base.name] = {}
            used.append(f"`{_display_path(path)}` at {base.control_rate_hz:g} Hz")
            note = f" (actuators set to `{actuators}` for this run)" if actuators is not None else ""
            md += [
                f"## {base.name}",
                "",
                base.description + note,
                "",
                f"Config: `{_display_path(path)}` (vessel `{_display_path(Path(base.vessel_file))}`); "
                f"control rate {base.control_rate_hz:g} Hz (Ts = {base.control_period_s * 1e3:g} ms), "
                f"physics step {base.physics_step_s:g} s, actuators `{base.actuators}`, "
                f"duration {base.duration_s:g} s, seed {base.seed}.",
                "",
            ]
            for variant in variants:
                scenario = _with_variant(base, variant)
                # each run is recorded, and the figures and tables are drawn from the
                # recordings (what `shiphil report` does), so they show what a user
                # inspecting the .rrd files would see
                runs: dict[str, RunHistory] = {}
                suffix = "" if variant == "paper" else f"_{variant}"
                for ctrl in controllers:
                    rrd = rec_dir / f"{scenario.name}{suffix}-{ctrl}.rrd"
                    i_run += 1
                    name = f"run {i_run}/{n_runs} {scenario.name}{suffix} {ctrl}"
                    stage = batch.stage(done_s, name) if batch is not None else False
                    run_offline(scenario, ctrl, rrd=str(rrd), progress=stage)
                    done_s += scenario.duration_s
                    runs[_label(ctrl)] = history_from_recording(rrd)
                metrics = {ctrl: runs[_label(ctrl)].metrics() for ctrl in controllers}
                results[base.name][variant] = metrics
                head = scenario.description.split(";")[0].strip()
                title = f"{scenario.name}: {head}" if head else scenario.name
                title += f" ({scenario.actuators} actuators, {variant} variant)"
                figs = plot_comparison(runs, title, out_dir, scenario.name + suffix)
                md += [
                    f"### {variant} variant: {VARIANTS.get(variant, variant)}",
                    "",
                    metrics_markdown_table([(_label(c), metrics[c]) for c in controllers]),
                    "",
                    "Figures: " + ", ".join(f"[{p.name}]({p.name})" for p in figs),
                    "",
                ]
    finally:
        if batch is not None:
            batch.done()
    md[2:2] = [
        "Offline runs (run_offline), controllers "
        + ", ".join(_label(c) for c in controllers)
        + ", variants " + ", ".join(variants)
        + "; config files and control rates: "
        + "; ".join(used)
        + ".",
        "",
    ]
    (out_dir / "results.md").write_text("\n".join(md), encoding="utf-8")
    (out_dir / "results.json").write_text(
        json.dumps(results, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    return results


def report(paths: Iterable[str | Path], out_dir: str | Path, title: str | None = None,
           stem: str | None = None) -> list[Path]:
    """Paper-style comparison figures (:func:`plot_comparison`) of the
    recordings, one line per recording (label = file stem); returns the PNGs."""
    ps = [Path(p) for p in paths]
    if not ps:
        raise ValueError("report needs at least one recording")
    runs = {lab: history_from_recording(p) for lab, p in zip(_labels(ps), ps)}
    scen = sorted({h.scenario for h in runs.values()})
    if title is None:
        title = ", ".join(scen)
    if stem is None:
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", scen[0] if len(scen) == 1 else "compare")
    return plot_comparison(runs, title, Path(out_dir), stem)
