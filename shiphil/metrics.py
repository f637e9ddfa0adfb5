"""Trajectory-tracking metrics for one closed-loop run.

Pure functions (numpy only, no I/O) used to compare controllers such as
NFTSMC and SMC on the same scenario.  :func:`tracking_metrics` reduces the
logged signals of a run to a flat dict of plain Python floats (or ``None``),
so the result can be written straight to JSON.  :func:`format_metrics_table`
and :func:`metrics_markdown_table` render several such dicts side by side.

The dict keys are a public interface; their order is :data:`METRIC_KEYS`.
Units are part of each key's name (``_m``, ``_s``, ``_N`` ...).
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "METRIC_KEYS",
    "tracking_metrics",
    "format_metrics_table",
    "metrics_markdown_table",
]

METRIC_KEYS: tuple[str, ...] = (
    "convergence_time_s",
    "convergence_band_m",
    "iae_m_s",
    "ise_m2_s",
    "itae_m_s2",
    "rms_error_m",
    "max_error_after_convergence_m",
    "final_error_m",
    "tv_tau_u_N",
    "tv_tau_r_Nm",
    "energy_tau_u_N2s",
    "energy_tau_r_N2m2s",
    "saturation_fraction",
)


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------

def _trapezoid(y: np.ndarray, t: np.ndarray) -> float:
    """Trapezoidal integral of samples ``y`` over sample times ``t``.

    Written out rather than calling ``np.trapezoid`` / ``np.trapz`` because the
    name differs between numpy 1.x and 2.x.  Needs ``len(t) >= 2``.
    """
    dt = np.diff(t)
    return float(0.5 * np.sum((y[1:] + y[:-1]) * dt))


def _as_float_1d(name: str, value: Any) -> np.ndarray:
    """Convert ``value`` to a 1-D float array or raise a one-line ValueError."""
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged nested sequences etc.
        raise ValueError(f"{name} could not be converted to an array: {exc}") from None
    if np.iscomplexobj(arr):
        raise ValueError(f"{name} must be real-valued, got complex dtype {arr.dtype}")
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}")
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    return arr.astype(float, copy=False)


def _as_bool_1d(name: str, value: Any) -> np.ndarray:
    """Convert ``value`` to a 1-D bool array.

    Accepts a bool array, or a numeric array whose values are all 0 or 1.
    """
    try:
        arr = np.asarray(value)
    except Exception as exc:
        raise ValueError(f"{name} could not be converted to an array: {exc}") from None
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    if arr.dtype == bool:
        return arr
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be a bool array, got dtype {arr.dtype}")
    if not np.all((arr == 0) | (arr == 1)):
        raise ValueError(f"{name} must be a bool array (only True/False or 0/1 values)")
    return arr.astype(bool)


# --------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------

def _checked_samples(t_s, err_m, tau_u_N, tau_r_Nm, saturated, min_n: int = 0, first: int | None = None):
    """The metric inputs as 1-D arrays of one length, finite, the error >= 0 (the checks of
    :func:`tracking_metrics` and :class:`TrackingAccumulator`); a one-line ValueError naming
    the argument otherwise, the bad value's index (``first``: its sample number in a stream)."""
    t = _as_float_1d("t_s", t_s)
    e = _as_float_1d("err_m", err_m)
    tu = _as_float_1d("tau_u_N", tau_u_N)
    tr = _as_float_1d("tau_r_Nm", tau_r_Nm)
    sat = _as_bool_1d("saturated", saturated)
    n = t.shape[0]
    for name, arr in (("err_m", e), ("tau_u_N", tu), ("tau_r_Nm", tr), ("saturated", sat)):
        if arr.shape[0] != n:
            raise ValueError(f"{name} has length {arr.shape[0]}, expected {n} (length of t_s)")
    if n < min_n:
        raise ValueError(f"t_s must have at least {min_n} samples, got {n}")
    at = (lambda k: f"at index {k}") if first is None else (lambda k: f"at sample {first + k}")
    for name, arr in (("t_s", t), ("err_m", e), ("tau_u_N", tu), ("tau_r_Nm", tr)):
        bad = ~np.isfinite(arr)
        if bad.any():
            k = int(np.argmax(bad))
            raise ValueError(f"{name} must be finite, got {arr[k]} {at(k)}")
    if np.any(e < 0):
        k = int(np.argmax(e < 0))
        raise ValueError(f"err_m must be >= 0 (an error norm), got {e[k]} {at(k)}")
    return t, e, tu, tr, sat


def tracking_metrics(
    t_s,
    err_m,
    tau_u_N,
    tau_r_Nm,
    saturated,
    convergence_band_m: float = 1.0,
) -> dict:
    """Tracking and control-effort metrics of one run.

    Parameters
    ----------
    t_s : array_like, shape (N,)
        Sample times in seconds at the control steps, strictly increasing,
        not necessarily uniform.  N >= 2.
    err_m : array_like, shape (N,)
        Position error norm in metres (must be >= 0).
    tau_u_N : array_like, shape (N,)
        Applied surge force in N.
    tau_r_Nm : array_like, shape (N,)
        Applied yaw moment in N m.
    saturated : array_like of bool, shape (N,)
        True where an actuator limit was active at that step (0/1 integers
        are accepted too).
    convergence_band_m : float, default 1.0
        Error band in metres (> 0) used for the convergence metrics.

    Returns
    -------
    dict
        Keys in :data:`METRIC_KEYS` order, values plain ``float`` or ``None``:

        ``convergence_time_s``
            Time, relative to ``t_s[0]``, of the first sample after which the
            error stays *strictly* below the band until the end of the run.
            With ``j`` the last index where ``err_m[j] >= band``: ``0.0`` if
            there is no such index (always inside), ``None`` if ``j`` is the
            last sample (never converged), else ``t_s[j+1] - t_s[0]``.
            An error that dips inside and leaves again does not count; only
            the final entry into the band does.
        ``convergence_band_m``
            The band used.
        ``iae_m_s``, ``ise_m2_s``, ``itae_m_s2``
            Integrals of ``|e|``, ``e**2`` and ``(t - t0)|e|`` over the whole
            run.
        ``rms_error_m``
            Time-weighted RMS error ``sqrt(integral e^2 dt / duration)`` over
            ``[t_conv, t_end]``, i.e. the steady-state tracking accuracy.  If
            the run never converged it is taken over the whole run instead
            (so the value is always defined and the poor tracking still
            shows).  If convergence happens only at the last sample, the
            interval has zero length and ``|err_m[-1]|`` is reported.
        ``max_error_after_convergence_m``
            ``max(err_m)`` over samples with ``t >= t_conv``; ``None`` if the
            run never converged.
        ``final_error_m``
            ``err_m[-1]``.
        ``tv_tau_u_N``, ``tv_tau_r_Nm``
            Total variation ``sum |tau[k+1] - tau[k]|`` of ``tau_u`` and ``tau_r``
            as given (the chattering index). The runs give the force and moment
            applied to the hull, after the actuators: with a lagged propeller
            that is smoother than the demand sent to it.
        ``energy_tau_u_N2s``, ``energy_tau_r_N2m2s``
            Integrals of ``tau_u**2`` and ``tau_r**2``.
        ``saturation_fraction``
            Fraction of samples (not of time) with ``saturated`` True.

        All integrals use the trapezoidal rule over the given samples (exact
        for integrands that are piecewise linear between samples), so they
        are correct for non-uniform time steps.

    Raises
    ------
    ValueError
        One-line message naming the offending argument, if an array is not
        1-D, lengths differ, N < 2, a value is NaN/inf, ``err_m`` is
        negative, ``t_s`` is not strictly increasing, or the band is not a
        finite number > 0.
    """
    t, e, tu, tr, sat = _checked_samples(t_s, err_m, tau_u_N, tau_r_Nm, saturated, min_n=2)
    n = t.shape[0]
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0))
        raise ValueError(
            f"t_s must be strictly increasing, got t_s[{k + 1}]={t[k + 1]!r} <= t_s[{k}]={t[k]!r}"
        )

    if isinstance(convergence_band_m, (bool, np.bool_)):
        raise ValueError(f"convergence_band_m must be a number > 0, got {convergence_band_m!r}")
    try:
        band = float(convergence_band_m)
    except (TypeError, ValueError):
        raise ValueError(
            f"convergence_band_m must be a number > 0, got {convergence_band_m!r}"
        ) from None
    if not math.isfinite(band) or band <= 0.0:
        raise ValueError(f"convergence_band_m must be finite and > 0, got {convergence_band_m!r}")

    t0 = t[0]
    abs_e = np.abs(e)

    # Convergence: index k of the first sample of the final stay inside the band.
    outside = np.flatnonzero(e >= band)
    if outside.size == 0:
        k_conv: int | None = 0
    elif outside[-1] == n - 1:
        k_conv = None
    else:
        k_conv = int(outside[-1]) + 1
    conv_time = None if k_conv is None else float(t[k_conv] - t0)

    iae = _trapezoid(abs_e, t)
    ise = _trapezoid(e * e, t)
    itae = _trapezoid((t - t0) * abs_e, t)

    if k_conv is None:
        rms = math.sqrt(ise / float(t[-1] - t0))
        max_after = None
    elif k_conv == n - 1:
        rms = float(abs_e[-1])
        max_after = float(e[-1])
    else:
        ts, es = t[k_conv:], e[k_conv:]
        rms = math.sqrt(_trapezoid(es * es, ts) / float(ts[-1] - ts[0]))
        max_after = float(np.max(es))

    metrics = {
        "convergence_time_s": conv_time,
        "convergence_band_m": band,
        "iae_m_s": iae,
        "ise_m2_s": ise,
        "itae_m_s2": itae,
        "rms_error_m": float(rms),
        "max_error_after_convergence_m": max_after,
        "final_error_m": float(e[-1]),
        "tv_tau_u_N": float(np.sum(np.abs(np.diff(tu)))),
        "tv_tau_r_Nm": float(np.sum(np.abs(np.diff(tr)))),
        "energy_tau_u_N2s": _trapezoid(tu * tu, t),
        "energy_tau_r_N2m2s": _trapezoid(tr * tr, t),
        "saturation_fraction": float(np.count_nonzero(sat)) / n,
    }
    return metrics


# --------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------

def _format_value(key: str, value: Any) -> str:
    """Render one metric value: about 4 significant digits, fixed-point in
    [1e-3, 1e4), scientific outside; ``None`` -> "never" / "-"."""
    if value is None:
        return "never" if key == "convergence_time_s" else "-"
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if key == "saturation_fraction":
        return f"{v:.3f}"
    if v == 0.0:
        return "0"
    mag = abs(v)
    if 1e-3 <= mag < 1e4:
        decimals = max(0, 3 - math.floor(math.log10(mag)))
        return f"{v:.{decimals}f}"
    return f"{v:.3e}"


def _table_cells(rows: Sequence[tuple[str, Mapping[str, Any]]]) -> tuple[list[str], list[list[str]]]:
    """Header labels and per-metric formatted cells (missing key -> "-")."""
    labels: list[str] = []
    for i, row in enumerate(rows):
        try:
            label, metrics = row
        except (TypeError, ValueError):
            raise ValueError(f"rows[{i}] must be a (label, metrics dict) pair") from None
        if not isinstance(metrics, Mapping):
            raise ValueError(f"rows[{i}] metrics must be a dict, got {type(metrics).__name__}")
        labels.append(" ".join(str(label).split()))
    body = [
        [key] + [
            _format_value(key, metrics[key]) if key in metrics else "-"
            for _, metrics in rows
        ]
        for key in METRIC_KEYS
    ]
    return labels, body


def format_metrics_table(rows: list[tuple[str, dict]]) -> str:
    """Fixed-width text table: one column per run label, one row per metric.

    ``rows`` is a list of ``(label, metrics)`` pairs, ``metrics`` as returned
    by :func:`tracking_metrics`.  Metric names (which carry the units) are
    left-aligned, values right-aligned.  ``None`` is shown as "never" for
    ``convergence_time_s`` and "-" otherwise; a missing key shows as "-".
    The result has no trailing newline.
    """
    labels, body = _table_cells(rows)
    header = ["metric"] + labels
    table = [header] + body
    widths = [max(len(r[c]) for r in table) for c in range(len(header))]

    def line(cells: list[str]) -> str:
        parts = [cells[0].ljust(widths[0])]
        parts += [cell.rjust(w) for cell, w in zip(cells[1:], widths[1:])]
        return "  ".join(parts).rstrip()

    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), sep] + [line(r) for r in body])


def metrics_markdown_table(rows: list[tuple[str, dict]]) -> str:
    """The table of :func:`format_metrics_table` as a GitHub markdown table
    (values right-aligned; ``|`` in labels escaped).  No trailing newline."""
    labels, body = _table_cells(rows)
    esc = [lab.replace("|", "\\|") for lab in labels]
    lines = [
        "| " + " | ".join(["metric"] + esc) + " |",
        "|" + "|".join([" --- "] + [" ---: "] * len(esc)) + "|",
    ]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines)


# --------------------------------------------------------------------------
# streaming
# --------------------------------------------------------------------------

class TrackingAccumulator:
    """:func:`tracking_metrics` fed in chunks: the same numbers (to rounding:
    the integrals are the same trapezoid sums, added in a different order)
    with memory independent of the run's length.

    Kept: the last sample (for the trapezoid between chunks and the total
    variation), the running integrals, and for convergence only the last
    sample at or above the band: the time of the sample after it, the ISE
    integral up to that sample and the max of the error since then.
    """

    def __init__(self, convergence_band_m: float = 1.0) -> None:
        if isinstance(convergence_band_m, (bool, np.bool_)):
            raise ValueError(f"convergence_band_m must be a number > 0, got {convergence_band_m!r}")
        try:
            band = float(convergence_band_m)
        except (TypeError, ValueError):
            raise ValueError(f"convergence_band_m must be a number > 0, got {convergence_band_m!r}") from None
        if not math.isfinite(band) or band <= 0.0:
            raise ValueError(f"convergence_band_m must be finite and > 0, got {convergence_band_m!r}")
        self.band = band
        self.n = 0
        self.t0 = self.last = None  # last: (t, e, tau_u, tau_r)
        self.iae = self.ise = self.itae = self.eu = self.er = self.tvu = self.tvr = 0.0
        self.n_sat = 0
        self.outside_last = False  # the latest sample is at or above the band
        self.ever_outside = False
        self.t_conv = None  # the time of the first sample of the final stay inside
        self.ise_at_conv = 0.0
        self.max_since = -math.inf  # max error since t_conv

    def add(self, t_s, err_m, tau_u_N, tau_r_Nm, saturated) -> None:
        t, e, tu, tr, sat = _checked_samples(t_s, err_m, tau_u_N, tau_r_Nm, saturated, first=self.n)
        n = t.shape[0]
        if n == 0:
            return
        if self.last is not None:  # the trapezoid across the chunks' seam
            t = np.concatenate([[self.last[0]], t])
            e = np.concatenate([[self.last[1]], e])
            tu = np.concatenate([[self.last[2]], tu])
            tr = np.concatenate([[self.last[3]], tr])
            fresh = slice(1, None)
        else:
            self.t0 = float(t[0])
            fresh = slice(0, None)
        dt = np.diff(t)
        if np.any(dt <= 0):
            k = int(np.argmax(dt <= 0))
            raise ValueError(f"t_s must be strictly increasing, got {t[k + 1]!r} after {t[k]!r}")
        t0 = self.t0
        ae = np.abs(e)
        # cumulative ISE at each sample of this chunk (index 0: the carried sample)
        ise_steps = 0.5 * (e[1:] ** 2 + e[:-1] ** 2) * dt
        ise_cum = self.ise + np.concatenate([[0.0], np.cumsum(ise_steps)])
        self.iae += float(0.5 * np.sum((ae[1:] + ae[:-1]) * dt))
        self.ise = float(ise_cum[-1])
        w = (t - t0) * ae
        self.itae += float(0.5 * np.sum((w[1:] + w[:-1]) * dt))
        self.eu += float(0.5 * np.sum((tu[1:] ** 2 + tu[:-1] ** 2) * dt))
        self.er += float(0.5 * np.sum((tr[1:] ** 2 + tr[:-1] ** 2) * dt))
        self.tvu += float(np.sum(np.abs(np.diff(tu))))
        self.tvr += float(np.sum(np.abs(np.diff(tr))))
        self.n_sat += int(np.count_nonzero(sat))
        # convergence: the last sample of the new ones at or above the band
        new_e, new_t, new_ise = e[fresh], t[fresh], ise_cum[fresh]
        out = np.flatnonzero(new_e >= self.band)
        if out.size:
            j = int(out[-1])
            self.ever_outside = True
            if j == len(new_e) - 1:
                self.outside_last, self.t_conv, self.max_since = True, None, -math.inf
            else:
                self.outside_last = False
                self.t_conv, self.ise_at_conv = float(new_t[j + 1]), float(new_ise[j + 1])
                self.max_since = float(np.max(new_e[j + 1:]))
        else:
            if self.t_conv is None and not self.outside_last:  # inside from the start
                self.t_conv, self.ise_at_conv = t0, 0.0
            elif self.t_conv is None:  # entered the band at this chunk's first sample
                self.t_conv, self.ise_at_conv = float(new_t[0]), float(new_ise[0])
                self.max_since = -math.inf
            self.outside_last = False
            self.max_since = max(self.max_since, float(np.max(new_e)))
        self.n += len(new_e)
        self.last = (float(t[-1]), float(e[-1]), float(tu[-1]), float(tr[-1]))

    def result(self) -> dict:
        """The dict of :func:`tracking_metrics` (keys :data:`METRIC_KEYS`)."""
        if self.n < 2:
            raise ValueError(f"t_s must have at least 2 samples, got {self.n}")
        t_end, e_end = self.last[0], self.last[1]
        if self.outside_last:
            conv, rms, max_after = None, math.sqrt(self.ise / (t_end - self.t0)), None
        elif self.t_conv == t_end:
            conv, rms, max_after = self.t_conv - self.t0, abs(e_end), e_end
        else:
            conv = self.t_conv - self.t0
            rms = math.sqrt((self.ise - self.ise_at_conv) / (t_end - self.t_conv))
            max_after = self.max_since
        return {
            "convergence_time_s": None if conv is None else float(conv),
            "convergence_band_m": self.band,
            "iae_m_s": self.iae,
            "ise_m2_s": self.ise,
            "itae_m_s2": self.itae,
            "rms_error_m": float(rms),
            "max_error_after_convergence_m": None if max_after is None else float(max_after),
            "final_error_m": float(e_end),
            "tv_tau_u_N": self.tvu,
            "tv_tau_r_Nm": self.tvr,
            "energy_tau_u_N2s": self.eu,
            "energy_tau_r_N2m2s": self.er,
            "saturation_fraction": self.n_sat / self.n,
        }


class ErrorStats:
    """Time-free statistics of an error series fed in chunks: samples, RMS
    over samples, max (and the time of the max)."""

    def __init__(self) -> None:
        self.n, self.sq, self.max, self.t_max = 0, 0.0, -math.inf, None

    def add(self, t_s, err_m) -> None:
        e = np.asarray(err_m, dtype=np.float64)
        if e.size == 0:
            return
        self.n += e.size
        self.sq += float(np.sum(e * e))
        k = int(np.argmax(e))
        if e[k] > self.max:
            self.max, self.t_max = float(e[k]), float(np.asarray(t_s)[k])

    def result(self) -> dict:
        return {"samples": self.n, "rms_m": math.sqrt(self.sq / self.n) if self.n else None,
                "max_m": self.max if self.n else None, "t_max_s": self.t_max}
