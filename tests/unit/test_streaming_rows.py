"""Rows handed over in chunks (shipbase.rows.RowLog), the .hist stream
(shiphil.history), the chunked tracking metrics (shiphil.metrics.TrackingAccumulator)
and the bounded percentile estimator (shipbase.stats.LogHistogram)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shipbase.rows import AUTOPILOT_ROW, EMULATOR_ROW, RowLog
from shipbase.stats import LogHistogram
from shiphil.history import History, HistoryOutput, HistoryWriter
from shiphil.metrics import METRIC_KEYS, TrackingAccumulator, tracking_metrics


def _row(schema, k):
    return tuple(float(k * 100 + i) for i in range(len(schema)))


def test_rowlog_keeps_everything_without_sinks_and_one_chunk_with():
    plain = RowLog(EMULATOR_ROW, chunk_rows=10)
    for k in range(95):
        plain.append(_row(EMULATOR_ROW, k))
    assert len(plain) == plain.count == 95 and plain[-1] == _row(EMULATOR_ROW, 94)

    got = []
    log = RowLog(EMULATOR_ROW, chunk_rows=10)
    log.add_sink(got.append)
    for k in range(95):
        log.append(_row(EMULATOR_ROW, k))
        assert len(log) < 10  # never more than a chunk held
    assert [len(a) for a in got] == [10] * 9 and log.count == 95 and len(log) == 5
    assert log.last == _row(EMULATOR_ROW, 94)
    log.flush()
    assert len(log) == 0 and log.last == _row(EMULATOR_ROW, 94) and log.count == 95
    allrows = np.concatenate(got)
    np.testing.assert_array_equal(allrows, np.array([_row(EMULATOR_ROW, k) for k in range(95)]))


def test_history_file_round_trip_chunks_columns_and_counters(tmp_path):
    log = RowLog(AUTOPILOT_ROW, chunk_rows=7)
    out = HistoryOutput(tmp_path / "a.hist", log)
    rows = [_row(AUTOPILOT_ROW, k) for k in range(50)]
    for r in rows:
        log.append(r)
    out.close({"overruns": 3, "hist": LogHistogram().to_dict()})
    h = History(tmp_path / "a.hist")
    assert h.names == AUTOPILOT_ROW.names and h.n_rows == 50
    arr = np.array(rows)
    for i, n in enumerate(AUTOPILOT_ROW.names):
        np.testing.assert_array_equal(h[n], arr[:, i])
    assert h["overruns"] == 3 and h.first("t") == arr[0, 0] and h.last("stamp_us") == arr[-1, 1]
    parts = list(h.chunks(rows=20, names=("t", "x")))
    assert sum(len(p["t"]) for p in parts) == 50 and all(len(p["t"]) <= 20 + 7 for p in parts)
    np.testing.assert_array_equal(np.concatenate([p["x"] for p in parts]), arr[:, AUTOPILOT_ROW.index["x"]])


def test_history_cut_short_keeps_every_complete_chunk(tmp_path):
    """A process killed while writing: the complete chunks read back, no counters."""
    p = tmp_path / "e.hist"
    w = HistoryWriter(p, EMULATOR_ROW.names)
    for k in range(4):
        w(np.full((5, len(EMULATOR_ROW)), float(k)))
    data = p.read_bytes()
    p.write_bytes(data[:-17])  # the last chunk cut in the middle
    h = History(p)
    assert h.n_rows == 15 and h.meta == {}
    np.testing.assert_array_equal(h["stamp_us"], np.repeat([0.0, 1.0, 2.0], 5))


def test_history_npz_is_the_old_format(tmp_path):
    log = RowLog(EMULATOR_ROW, chunk_rows=4)
    out = HistoryOutput(tmp_path / "e.npz", log)
    for k in range(10):
        log.append(_row(EMULATOR_ROW, k))
    out.close({"loop_wall_s": 1.5, "watchdog_events": 2})
    z = dict(np.load(tmp_path / "e.npz"))
    assert len(z["stamp_us"]) == 10 and float(z["loop_wall_s"]) == 1.5 and int(z["watchdog_events"]) == 2
    assert not (tmp_path / "e.npz.part").exists()


@pytest.mark.parametrize("seed", range(6))
def test_accumulator_equals_tracking_metrics_in_any_chunking(seed):
    """Chunked = whole to 1e-9 relative (the same trapezoids, summed in another order)."""
    rng = np.random.default_rng(seed)
    n = 3000
    t = np.cumsum(rng.uniform(0.01, 0.05, n))
    shape = [lambda: 3.0 * np.exp(-t / 10) + 0.2 * rng.random(n),  # converges
             lambda: 1.0 + rng.random(n),  # never inside
             lambda: 0.5 * rng.random(n),  # inside from the start
             lambda: np.where(rng.random(n) < 0.01, 2.0, 0.3)][seed % 4]  # in and out
    e = shape()
    if seed == 5:
        e[-1] = 1.5  # leaves the band at the last sample: never converged
    if seed == 4:
        e[:] = 0.3
        e[-2] = 2.0  # converges at the last sample
    tu, tr = rng.normal(0, 100, n), rng.normal(0, 50, n)
    sat = rng.random(n) < 0.1
    whole = tracking_metrics(t, e, tu, tr, sat, 1.0)
    cuts = np.sort(rng.choice(np.arange(1, n), size=40, replace=False))
    acc = TrackingAccumulator(1.0)
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, n]):
        acc.add(t[lo:hi], e[lo:hi], tu[lo:hi], tr[lo:hi], sat[lo:hi])
    got = acc.result()
    assert list(got) == list(METRIC_KEYS)
    for k in METRIC_KEYS:
        if whole[k] is None:
            assert got[k] is None, k
        else:
            assert got[k] == pytest.approx(whole[k], rel=1e-9, abs=1e-12), k


def test_accumulator_single_sample_chunks_and_bad_input():
    t = np.arange(10) * 0.1
    e = np.array([2, 2, 0.5, 0.5, 2, 0.5, 0.4, 0.3, 0.2, 0.1])
    acc = TrackingAccumulator(1.0)
    for k in range(10):
        acc.add(t[k:k + 1], e[k:k + 1], [0.0], [0.0], [False])
    whole = tracking_metrics(t, e, np.zeros(10), np.zeros(10), np.zeros(10, bool), 1.0)
    assert acc.result()["convergence_time_s"] == pytest.approx(0.5) == whole["convergence_time_s"]
    assert acc.result()["max_error_after_convergence_m"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="strictly increasing"):
        acc.add([0.5], [0.1], [0.0], [0.0], [False])
    with pytest.raises(ValueError, match="err_m must be finite"):
        acc.add([2.0], [math.nan], [0.0], [0.0], [False])
    with pytest.raises(ValueError, match="at least 2"):
        TrackingAccumulator(1.0).result()


def test_log_histogram_percentiles_within_stated_precision():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.lognormal(0.0, 1.5, 100_000), np.zeros(1000), -rng.lognormal(-2, 1, 500)])
    h = LogHistogram()
    for part in np.array_split(rng.permutation(x), 37):
        h.add(part)
    assert h.n == len(x) and h.min == x.min() and h.max == x.max()
    for q in (1, 5, 10, 50, 90, 99, 99.9):
        exact = np.percentile(x, q, method="nearest")
        assert h.percentile(q) == pytest.approx(exact, rel=0.012, abs=1e-12), q
    assert h.percentile(0) == x.min() and h.percentile(100) == x.max()
    z = LogHistogram()
    z.add(np.zeros(50))
    assert z.percentile(50) == 0.0 and z.percentile(99) == 0.0  # lockstep lateness: exactly 0
    r = LogHistogram.from_dict(h.to_dict())
    assert r.percentile(50) == h.percentile(50) and r.n == h.n
    assert math.isnan(LogHistogram().percentile(50))
