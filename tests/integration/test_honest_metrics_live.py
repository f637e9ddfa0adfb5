"""One short real-time run through tests/impair.py's ImpairProxy (two outages and
a stretch of reordering): the summary's errors are the truth at the states' own
stamps, a held sample is counted once, and the summary is never better than
the truth recorded every vessel step."""

from __future__ import annotations

import numpy as np
import pytest

from shipbase.config import load_scenario
from shipbase.resources import scenario_path
from shiphil.bridge import honest_tracking, merged
from tests.impair import ImpairProxy, free_udp_port, run_impaired

DURATION_S = 10.0


@pytest.fixture(scope="module")
def run():
    p = ImpairProxy(free_udp_port())
    p.drop = [(4.0, 4.3), (6.0, 7.2)]  # 0.3 s and 1.2 s without a sample
    p.reorder = [(2.0, 3.0)]
    out = run_impaired(str(scenario_path("paper_line")), DURATION_S, p)
    assert out["rc"] == (0, 0), out["stderr"]
    return out


def test_states_paired_at_their_own_stamps_and_never_better_than_truth(run):
    sc = load_scenario(str(scenario_path("paper_line")), duration_s=DURATION_S)
    traj = sc.make_trajectory()
    h = honest_tracking(run, traj, sc.metrics.convergence_band_m, chunk_rows=97)
    a, e = run["autopilot"], run["emulator"]
    st = a["stamp_us"]
    c = h["counts"]
    assert c["steps"] == len(st) and c["held"] >= 10  # the outages held the last sample
    assert c["states"] + c["held"] + c["unpaired"] == c["steps"] and c["unpaired"] == 0
    # independently: each new stamp, the truth row of that stamp, the reference at its mission time
    fresh = st > np.maximum.accumulate(np.r_[-1.0, st[:-1]])
    s = st[fresh]
    i = np.searchsorted(e["stamp_us"], s)
    assert np.array_equal(e["stamp_us"][i], s)  # profile "hil": every state is a vessel step's
    tm = (s - st[0]) / 1e6
    ref = np.array([[traj.sample(float(t)).x, traj.sample(float(t)).y] for t in tm])
    err = np.hypot(e["x"][i] - ref[:, 0], e["y"][i] - ref[:, 1])
    es, ts = h["state_stats"].result(), h["truth_stats"].result()
    assert es["samples"] == len(s)
    assert es["max_m"] == pytest.approx(err.max(), abs=1e-9)
    assert es["rms_m"] == pytest.approx(np.sqrt(np.mean(err**2)), abs=1e-9)
    # never better than the truth: every state's error is one of the truth's samples
    assert ts["max_m"] >= es["max_m"] - 1e-9
    sm, tr = h["state"].result(), h["truth"].result()
    assert tr["iae_m_s"] == pytest.approx(sm["iae_m_s"], rel=0.1)  # same run, denser sampling
    # the old pairing (a held row's old truth with the current reference) invented error
    m = merged(run)
    old = np.hypot(m["true_x"] - m["ap_x_d"], m["true_y"] - m["ap_y_d"])
    tm_rows = (m["ap_stamp_us"] - st[0]) / 1e6
    ref_rows = np.array([[traj.sample(float(t)).x, traj.sample(float(t)).y] for t in tm_rows])
    honest = np.hypot(m["true_x"] - ref_rows[:, 0], m["true_y"] - ref_rows[:, 1])
    held = ~fresh[np.isin(st, m["ap_stamp_us"])] if len(m["ap_stamp_us"]) == len(st) else None
    assert held is not None and held.any()
    assert np.abs(old - honest)[held].max() > 1.0  # metres the 1.2 s outage made up
