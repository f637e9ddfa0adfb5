"""Closed loop on the paper's scenarios, determinism and the summary JSON."""

import json
import subprocess
import sys

import numpy as np
import pytest

from shipbase.config import load_scenario
from shiphil.offline import run_offline
from tests.conftest import scenario_path

# one xdist worker runs this module: its tests share a module-scoped fixture
pytestmark = pytest.mark.xdist_group("offline")


@pytest.fixture(scope="module")
def paper_runs():
    out = {}
    for sc in ("paper_line", "paper_curve"):
        s = load_scenario(scenario_path(sc))
        for c in ("nftsmc", "smc"):
            out[sc, c] = run_offline(s, c)
    return out


@pytest.mark.parametrize("sc", ["paper_line", "paper_curve"])
def test_nftsmc_converges_within_60_s_with_paper_disturbances(paper_runs, sc):
    m = paper_runs[sc, "nftsmc"].metrics(1.0)
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] < 60.0
    assert m["max_error_after_convergence_m"] < 1.0
    assert m["final_error_m"] < 0.3


@pytest.mark.parametrize("sc", ["paper_line", "paper_curve"])
def test_nftsmc_is_smoother_than_smc(paper_runs, sc):
    # The paper's smoothness claim in the surge channel, where NFTSMC's sign
    # acts on tau_u' (dynamic extension) and SMC's on tau_u: measured 30x.
    n = paper_runs[sc, "nftsmc"].metrics()
    s = paper_runs[sc, "smc"].metrics()
    assert n["tv_tau_u_N"] < 0.2 * s["tv_tau_u_N"]


@pytest.mark.parametrize("scenario", ["paper_line", "paper_curve"])
def test_nftsmc_ahead_of_smc_on_the_papers_scenarios(paper_runs, scenario):
    """The paper's claim, with SMC tuned by the same procedure
    (docs/controller.md 11.6): NFTSMC lower on IAE and on the total variation
    of both surge force and yaw moment. (Moved from test_tracking.py, which
    made these four runs again.)"""
    n, c = (paper_runs[scenario, k].metrics() for k in ("nftsmc", "smc"))
    for key in ("iae_m_s", "tv_tau_u_N", "tv_tau_r_Nm"):
        assert n[key] < c[key], (key, n[key], c[key])
    assert n["convergence_time_s"] is not None and n["convergence_time_s"] < 40.0


def test_offline_run_repeats_bit_for_bit():
    s = load_scenario(scenario_path("paper_line"), duration_s=20.0)
    s = s.model_copy(
        update={"environment": s.environment.model_copy(update={"gauss_markov": s.environment.gauss_markov.model_copy(update={"sigma_surge_N": 5e3, "sigma_yaw_Nm": 1e4})})}
    )
    a, b = run_offline(s, "nftsmc"), run_offline(s, "nftsmc")
    for k in a.data:
        assert np.array_equal(a[k], b[k], equal_nan=True), k  # NaN: a column this run does not fill
    # with the sensor model and the navigation EKF too
    a, b = (run_offline(s, "nftsmc", sensors="standalone-gnss") for _ in range(2))
    assert np.isfinite(a["nav_nis_pos"][1:]).all()
    for k in a.data:
        assert np.array_equal(a[k], b[k], equal_nan=True), k


def test_propeller_rudder_line_converges():
    s = load_scenario(scenario_path("paper_line"), actuators="propeller_rudder")
    m = run_offline(s, "nftsmc").metrics()
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] < 60.0


def test_run_cli_writes_summary(tmp_path):
    out = tmp_path / "s.json"
    p = subprocess.run(
        [sys.executable, "-m", "shiphil.cli", "run", str(scenario_path("paper_line")), "--mode", "offline",
         "--controller", "smc", "--duration", "40", "--summary", str(out), "--rrd", str(tmp_path / "r.rrd")],
        capture_output=True, text=True, timeout=120,
    )
    assert p.returncode == 0, p.stderr
    assert "convergence_time_s" in p.stdout
    summ = json.loads(out.read_text())
    assert summ["scenario"] == "paper_line" and summ["controller"] == "smc" and summ["mode"] == "offline"
    assert summ["duration_s"] == pytest.approx(40.0) and summ["control_rate_hz"] == 50.0
    keys = {"convergence_time_s", "convergence_band_m", "iae_m_s", "ise_m2_s", "itae_m_s2", "rms_error_m",
            "max_error_after_convergence_m", "final_error_m", "tv_tau_u_N", "tv_tau_r_Nm", "saturation_fraction"}
    assert keys <= set(summ["metrics"])
    assert summ["metrics"]["convergence_band_m"] == 1.0


def test_standalone_gnss_needs_the_state_filter():
    """Standalone GNSS (1.5 m white noise, a constant bias drawn with 1 m per axis),
    offline (the lockstep run's sensor noise, drawn with the emulator's seeding: the same
    stream): with the navigation EKF (the default "auto" for noisy sensors) the error
    settles at the bias, which no filter can see, plus a few cm of filtered noise, and the
    yaw moment is rarely saturated; without a filter it is saturated on a third of the
    steps. 100 s: 40 s after the filter has settled (t > 60 s); measured: saturated 3.3 %
    of the steps (no filter: 34.7 %), rms at the bias - 0.01 m, max at the bias + 0.10 m.
    (A lockstep run of it, 100 s in tests/integration/test_bridge.py, was this check over
    the wire; the wire with sensor noise is that file's rtk-ins runs.)"""
    from plant_emulator.sensors import Origin, SensorModel, get_profile

    s = load_scenario(scenario_path("paper_line"), duration_s=100.0)
    assert s.hil.state_filter == "auto"
    h = run_offline(s, "nftsmc", sensors="standalone-gnss")
    err = h.position_error()
    late = h["t"] > 60.0
    # the bias, drawn as the emulator draws it
    sm = SensorModel(get_profile("standalone-gnss"), Origin(s.hil.origin_lat_deg, s.hil.origin_lon_deg))
    bias = sm.initial(np.random.default_rng([s.seed, 1]))
    b = float(np.hypot(bias.bias_n_m, bias.bias_e_m))
    assert h.metrics()["saturation_fraction"] <= 0.05
    rms = float(np.sqrt(np.mean(err[late] ** 2)))
    assert rms <= b + 0.15, (rms, b)  # the bias plus the filtered noise (measured about 0.08 m)
    assert err[late].max() <= b + 0.5
    raw = run_offline(s, "nftsmc", sensors="standalone-gnss", state_filter="none")
    assert raw.metrics()["saturation_fraction"] >= 0.2  # the filter is what does it
