"""The bridge's summary pairs each state the autopilot used with the reference
and the truth at that state's own stamp, counts a held sample once, and reports
the truth every vessel step beside it (shiphil.bridge.honest_tracking), on
synthetic histories with known answers: no sockets, no processes.

The ship: on the paper's line x_d = 10 t, y_d = t except where a test moves it.
Tolerance 1e-9 m: the errors are computed from the same float64 numbers.
"""

from __future__ import annotations

import numpy as np
import pytest

from shipbase.trajectory import Line
from shiphil.bridge import honest_tracking, merged

TRAJ = Line()
TS = 0.02  # the control period
US = 1_000_000


def _vessel(n: int, off=lambda t: np.zeros_like(t)) -> dict:
    t = np.arange(n) * TS
    return {"stamp_us": np.round(t * US), "x": 10.0 * t + off(t), "y": t.copy(),
            "tau_u": np.full(n, 100.0), "tau_r": np.zeros(n)}


def _autopilot(stamps_us: np.ndarray) -> dict:
    n = len(stamps_us)
    return {"t": np.arange(n) * TS, "stamp_us": np.asarray(stamps_us, dtype=np.float64),
            "saturated": np.zeros(n), "lateness_ms": np.zeros(n), "compute_us": np.full(n, 50.0),
            "x_d": 10.0 * np.arange(n) * TS, "y_d": np.arange(n) * TS}


def _old_errors(run) -> np.ndarray:
    """What the summary used to report: the row's (loop-time) reference against the truth at its stamp."""
    m = merged(run)
    return np.hypot(m["true_x"] - m["ap_x_d"], m["true_y"] - m["ap_y_d"])


def _truth_at(vessel, stamps) -> np.ndarray:
    i = np.searchsorted(vessel["stamp_us"], stamps)
    t = stamps / US
    return np.hypot(vessel["x"][i] - 10.0 * t, vessel["y"][i] - t)


@pytest.mark.parametrize("chunk", [7, 100, 20_000])
def test_outage_held_sample_counted_once_and_truth_sees_the_excursion(chunk):
    """A 0.3 s outage at 10 m/s: the autopilot steps on the last sample (its stamp held).
    Paired with the current reference that invented 3 m of error; at its own stamp
    it is the ship's error then (0 here), counted once. The ship itself went 20 m
    off during a 2 s outage later: the truth shows it, the states cannot."""
    n = 3000
    lo, hi = int(20.0 / TS), int(22.0 / TS)
    ship = _vessel(n, lambda t: np.where((t >= 20.0) & (t < 22.0), 20.0, 0.0))
    st = ship["stamp_us"].copy()
    st[500:515] = st[499]  # 0.3 s outage: held sample
    st[lo:hi] = st[lo - 1]  # 2 s outage while the ship is off
    run = {"autopilot": _autopilot(st), "emulator": ship}
    assert _old_errors(run)[514] == pytest.approx(10.0 * 15 * TS / 1.0 * np.hypot(1, 0.1), rel=1e-6)  # 3 m: invented
    h = honest_tracking(run, TRAJ, 1.0, chunk_rows=chunk)
    c = h["counts"]
    assert c["steps"] == n and c["held"] == 15 + (hi - lo) and c["states"] == n - c["held"] and c["unpaired"] == 0
    s, tr = h["state"].result(), h["truth"].result()
    assert h["state_stats"].result()["max_m"] == pytest.approx(0.0, abs=1e-9)
    assert h["truth_stats"].result()["max_m"] == pytest.approx(20.0, abs=1e-9)
    assert tr["iae_m_s"] == pytest.approx(20.0 * 2.0, rel=0.02)  # 20 m for 2 s (trapezoid edges)
    assert s["iae_m_s"] == pytest.approx(0.0, abs=1e-6)
    # the summary is never better than the truth recorded: max and RMS over the same run
    assert h["truth_stats"].result()["max_m"] >= h["state_stats"].result()["max_m"]
    assert h["truth_stats"].result()["rms_m"] > 1.0 > h["state_stats"].result()["rms_m"] + 1e-9


def test_jitter_state_errors_are_the_truth_at_their_stamps():
    """Realtime under jitter: each step uses a sample 0..200 ms old (stamps still
    increasing, some repeated). The ship leads the reference by 20 m along x; the
    old pairing (reference at the step's loop time) mixed in 10 m/s x the age."""
    n = 4000
    rng = np.random.default_rng(5)
    ship = _vessel(n + 20, lambda t: np.full_like(t, 20.0))
    age = rng.integers(0, 11, n)  # steps, 0..0.2 s
    idx = np.maximum.accumulate(np.clip(np.arange(n) - age, 0, None))
    st = ship["stamp_us"][idx]
    run = {"autopilot": _autopilot(st), "emulator": ship}
    old = _old_errors(run)
    assert old.min() < 18.5  # the old summary under-reported the 20 m
    h = honest_tracking(run, TRAJ, 1.0, chunk_rows=333)
    fresh = np.r_[True, np.diff(st) > 0]
    assert h["counts"]["held"] == int(np.count_nonzero(~fresh)) > 0
    es = h["state_stats"].result()
    assert es["samples"] == int(np.count_nonzero(fresh))
    exact = _truth_at(ship, st[fresh])
    assert es["max_m"] == pytest.approx(exact.max(), abs=1e-9) and es["max_m"] == pytest.approx(20.0, abs=1e-9)
    assert es["rms_m"] == pytest.approx(np.sqrt(np.mean(exact**2)), abs=1e-9)
    tr = h["truth"].result()
    assert tr["rms_error_m"] == pytest.approx(20.0, abs=1e-9) and h["state"].result()["rms_error_m"] == pytest.approx(
        20.0, abs=1e-9)


def test_lockstep_rows_give_the_old_metrics_exactly():
    """No held rows: the state's stamp time is the step's time, so the metrics are those
    of the rows' own references (the paper-equivalence path)."""
    from shiphil.metrics import tracking_metrics

    n = 2000
    ship = _vessel(n, lambda t: 3.0 * np.exp(-t / 5.0))
    run = {"autopilot": _autopilot(ship["stamp_us"]), "emulator": ship}
    old = tracking_metrics(np.arange(n) * TS, _old_errors(run), ship["tau_u"], ship["tau_r"], np.zeros(n, bool), 1.0)
    new = honest_tracking(run, TRAJ, 1.0, chunk_rows=64)["state"].result()
    for k, v in old.items():
        assert new[k] == (None if v is None else pytest.approx(v, rel=1e-9, abs=1e-12)), k


def test_truth_covers_the_autopilots_span_only():
    """Vessel steps before the autopilot's first stamp (realtime: it starts on the first
    fix) and after its last (the vessel's tail) are not the run's tracking."""
    n = 1000
    ship = _vessel(n, lambda t: np.where(t < 2.0, 50.0, 0.5))
    st = ship["stamp_us"][200:900]  # the autopilot from t = 4 s to 18 s
    run = {"autopilot": _autopilot(st), "emulator": ship}
    h = honest_tracking(run, Line(x0_m=-40.0), 1.0)  # mission time 0 at the first stamp: x_d = 10 (t - 4) ...
    ts = h["truth_stats"].result()
    assert ts["samples"] == 700
    assert h["state_stats"].result()["samples"] == 700
