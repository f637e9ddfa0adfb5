"""shiphil.inspect: runs read back from their Rerun recordings."""

from __future__ import annotations

import math

import numpy as np
import pytest


from shipbase.config import load_scenario  # noqa: E402
from shiphil.inspect import (  # noqa: E402
    RecordingError,
    compare_text,
    history_from_recording,
    inspect_text,
    load_series,
    load_static_texts,
    metrics_from_recording,
)
from shiphil.offline import run_offline  # noqa: E402
from shipbase.resources import config_file  # noqa: E402
from shiphil.paper import report  # noqa: E402

# one xdist worker runs this module: its tests share a module-scoped fixture
pytestmark = pytest.mark.xdist_group("inspect")

SCENARIO = config_file("scenarios/paper_line.toml")

# recorded columns that must come back bit for bit
EXACT = (
    "t", "x", "y", "psi", "u", "v", "r", "x_d", "y_d", "dx_d", "dy_d",
    "x_e", "y_e", "u_e", "v_e", "alpha_u", "alpha_v", "s1", "s2",
    "branch_u", "branch_v", "guard", "tau_u_cmd", "tau_r_cmd",
    "tau_u", "tau_r", "saturated",
)  # fmt: skip


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    s = load_scenario(SCENARIO, duration_s=20.0)
    out = {}
    for kind in ("nftsmc", "smc"):
        p = d / f"{kind}.rrd"
        out[kind] = (p, run_offline(s, kind, rrd=str(p)))
    return out


def test_every_control_step_recorded_exactly(runs):
    path, h = runs["nftsmc"]
    r = history_from_recording(path)
    n = len(h["t"])
    assert n == 1000
    assert len(r["t"]) == n
    for col in EXACT:
        assert np.array_equal(r[col], h[col]), col  # exact, no gap, same order
    # F may be NaN in places (not sent then): NaN exactly where the run had NaN
    assert np.array_equal(r["F"], h["F"], equal_nan=True)
    assert np.isnan(r["tau_u_raw"]).all()  # not recorded -> NaN
    assert r.scenario == "paper_line" and r.controller == "nftsmc" and r.mode == "offline"
    assert r.control_rate_hz == pytest.approx(50.0, rel=1e-9)
    assert r.duration_s == pytest.approx(h.duration_s, rel=1e-12)


def test_series_sorted_no_duplicates_no_gaps(runs):
    path, h = runs["nftsmc"]
    s = load_series(path)
    for ent in ("/truth/x", "/reference/x_d", "/actuators/tau_u", "/control/surge/s1", "/control/mission_time"):
        t, v = s[ent]
        assert len(t) == len(h["t"]), ent
        assert np.all(np.diff(t) > 0), ent  # sorted, no duplicate sim_time
    t, v = s["/control/mission_time"]
    assert np.array_equal(v, h["t"])
    assert np.allclose(t, h["t"], rtol=0, atol=1.5e-9)  # sim_time: the step time, to the ns (truncated)
    assert np.array_equal(s["/control/surge/s1"][1], h["s1"])
    texts = load_static_texts(path)
    assert texts["/static/scenario"].startswith("# Scenario paper_line")


def test_controller_from_recording_not_from_scenario_default(runs):
    # the scenario's controller is nftsmc; the run used smc
    r = history_from_recording(runs["smc"][0])
    assert r.controller == "smc"


@pytest.mark.parametrize("kind", ["nftsmc", "smc"])
def test_metrics_equal_run_metrics(runs, kind):
    path, h = runs[kind]
    want = h.metrics()
    got = metrics_from_recording(path)
    assert list(got) == list(want)
    assert got["convergence_time_s"] == want["convergence_time_s"]
    for k, v in want.items():
        if v is None:
            assert got[k] is None, k
        else:
            assert math.isclose(got[k], v, rel_tol=1e-9, abs_tol=0.0), k
    got2 = metrics_from_recording(path, band_m=0.5)
    assert got2["convergence_band_m"] == 0.5
    assert got2 == h.metrics(0.5)


def test_inspect_and_compare_text(runs):
    a, b = runs["nftsmc"][0], runs["smc"][0]
    txt = inspect_text(a)
    assert "paper_line" in txt and "nftsmc" in txt and "1000" in txt
    assert "convergence_time_s" in txt and "iae_m_s" in txt
    cmp = compare_text([a, b])
    header = next(line for line in cmp.splitlines() if line.startswith("metric"))
    assert "nftsmc" in header and "smc" in header.replace("nftsmc", "")
    assert "rms_error_m" in cmp


def test_report_writes_pngs(runs, tmp_path):
    paths = report([runs["nftsmc"][0], runs["smc"][0]], tmp_path / "fig")
    assert len(paths) == 5
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", p
        assert len(data) > 5000, p


def _assert_one_line_error(path, match):
    with pytest.raises(RecordingError) as ei:
        metrics_from_recording(path)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(str(path) + ":"), msg
    assert match in msg, msg
    assert isinstance(ei.value, ValueError)


def test_missing_file(tmp_path):
    _assert_one_line_error(tmp_path / "nope.rrd", "file not found")


def test_random_bytes(tmp_path):
    p = tmp_path / "random.rrd"
    p.write_bytes(np.random.default_rng(1).bytes(100))
    _assert_one_line_error(p, "not a readable Rerun recording")


def test_zero_bytes(tmp_path):
    p = tmp_path / "zero.rrd"
    p.write_bytes(b"")
    with pytest.raises(RecordingError, match="zero.rrd"):
        load_series(p)


def test_truncated_recording(runs, tmp_path):
    data = runs["nftsmc"][0].read_bytes()
    p = tmp_path / "half.rrd"
    p.write_bytes(data[: len(data) // 2])
    _assert_one_line_error(p, "not a readable Rerun recording")


def test_empty_valid_recording(tmp_path):
    import rerun as rr

    p = tmp_path / "empty.rrd"
    rec = rr.RecordingStream("shiphil", recording_id="empty-test")
    rec.save(str(p))
    rec.log("/static/note", rr.TextDocument("# nothing here"), static=True)
    rec.flush()
    rec.disconnect()
    assert load_static_texts(p) == {"/static/note": "# nothing here"}
    assert load_series(p) == {}
    _assert_one_line_error(p, "no /reference/x_d samples: no control step recorded (a run stopped before its "
                              "first, or not a shiphil recording)")


def test_join_keeps_repeated_sim_times_in_order():
    from shiphil.inspect import _lookup

    base = np.array([0, 10, 10, 20, 30], dtype=np.int64)
    # a series with the same repeat: k-th paired with k-th
    got, ok = _lookup(base, (np.array([0, 10, 10, 20], dtype=np.int64), np.array([1.0, 2.0, 3.0, 4.0])))
    assert np.array_equal(got, [1.0, 2.0, 3.0, 4.0, np.nan], equal_nan=True)
    assert ok.tolist() == [True, True, True, True, False]
    # one sample (e.g. the truth) serves both repeats; a time it lacks is NaN
    got, ok = _lookup(base, (np.array([0, 10, 30], dtype=np.int64), np.array([1.0, 2.0, 5.0])))
    assert np.array_equal(got, [1.0, 2.0, 2.0, np.nan, 5.0], equal_nan=True)
    assert ok.tolist() == [True, True, True, False, True]
