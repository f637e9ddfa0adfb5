"""benchmarks/impair_matrix.py's measures (pure) and the README matrix rendered
by benchmarks/readme_table.py."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import benchjson  # noqa: E402
import impair_matrix  # noqa: E402
import readme_table  # noqa: E402


def test_clock_drift_against_the_first_stamp():
    t = np.arange(100) * 0.02
    stamps = 5_000_000 + np.arange(100) * 20_000  # the vessel's stamps, in step
    assert impair_matrix.clock_drift_s(t, stamps) == pytest.approx((0.0, 0.0), abs=1e-12)
    late = stamps.copy()
    late[50:60] = late[49]  # ten steps on a held sample: 20, 40, ... 200 ms behind
    mean, mx = impair_matrix.clock_drift_s(t, late)
    assert mx == pytest.approx(0.2) and mean == pytest.approx(sum(0.02 * k for k in range(1, 11)) / 100)
    no = np.zeros(5)
    assert all(math.isnan(x) for x in impair_matrix.clock_drift_s(t[:5], no))  # no state used
    # our emulator's first sample is stamped 0 (its boot clock starts with the run), a stamp the
    # measure leaves out as "no state": the steps after it, each on its own instant's sample, drift 0
    # (measured from t = 0, every one of them showed one control period: 20 ms in every row)
    from_zero = np.arange(100) * 20_000
    assert impair_matrix.clock_drift_s(t, from_zero) == pytest.approx((0.0, 0.0), abs=1e-12)


def test_settled_error_window():
    t = np.arange(0, 40, 0.5)
    err = np.where(t < 30, 10.0, 0.3)
    rms, mx, final = impair_matrix.settled_error(t, err, 30.0)
    assert (rms, mx, final) == pytest.approx((0.3, 0.3, 0.3))
    assert math.isnan(impair_matrix.settled_error(t, err, 50.0)[0])


def test_every_row_is_a_valid_spec_and_only_the_long_outage_expects_failsafe():
    from shipbase.impair_spec import parse_spec

    keys = [r[0] for r in impair_matrix.ROWS]
    assert len(set(keys)) == len(keys) == 12
    for key, _, spec, expected in impair_matrix.ROWS:
        sp = parse_spec(spec)
        longest = max((b for _, b in sp.outages), default=0.0)
        assert expected == (longest > impair_matrix.STALE_S), key


def _data():
    r = benchjson.Results()
    rows = {"baseline": {"label": "clean link", "failsafe_events": 0, "failsafe_expected": False,
                         "failsafe_ok": True, "rms_error_settled_m": 0.12, "final_error_m": 0.1,
                         "drift_mean_ms": 1.5, "drift_max_ms": 20.0},
            "outage_2s": {"label": "outage 2 s", "failsafe_events": 0, "failsafe_expected": True,
                          "failsafe_ok": False, "rms_error_settled_m": 0.5, "final_error_m": 0.2,
                          "drift_mean_ms": 3.0, "drift_max_ms": 2000.0}}  # fmt: skip
    r.detail("impair_matrix", {"quick": True, "duration_s": 40.0, "speed_factor": 1.0, "settled_from_s": 30.0,
                               "seed": 1, "stale_s": 0.5, "rows": rows})  # fmt: skip
    return r.to_dict()


def test_render_impair_rows_and_splice(tmp_path):
    md = readme_table.render_impair(_data())
    lines = md.splitlines()
    assert "| clean link | 0 | none | yes | 0.12 | 0.1 | 1.50 | 20.0 |" in lines
    assert "| outage 2 s | 0 | fires | **no** | 0.5 | 0.2 | 3.00 | 2,000 |" in lines
    assert "Quick form: paper_line 40 s at speed_factor 1" in md
    js = tmp_path / "impair.json"
    js.write_text(json.dumps(_data()))
    readme = f"a\n{readme_table.IMPAIR_BEGIN}\nold\n{readme_table.IMPAIR_END}\nb\n"
    out = readme_table._splice_impair(readme, js)
    assert out.startswith("a\n") and out.endswith("\nb\n") and "old" not in out and "| clean link |" in out
    assert readme_table._splice_impair("no markers\n", js) == "no markers\n"
    with pytest.raises(readme_table.RenderError):
        readme_table.render_impair({"details": {}})
