"""Closed-loop tracking of the default (robust) controller, offline on the real
plant, deterministic: the conditions the paper's world leaves out. Each test
states the bound it holds the run to; the numbers measured when the test was
written are in the docstrings."""

import math

import pytest

from shipbase.config import load_scenario_dotted
from shiphil.offline import run_offline
from tests.conftest import scenario_path


def _after(h, t0):
    return h.position_error()[h["t"] >= t0]


def test_surge_disturbance_of_1e5_n_is_rejected():
    """1e5 N (sin 0.2t + cos 0.5t) in surge, thrust +-600 kN so the propeller
    can beat it: inside 0.5 m within 60 s (measured 0.09 m after 60 s; the
    paper's structure never settles: 0.8 m final, 1.6 m peaks)."""
    s = load_scenario_dotted(scenario_path("paper_line"), {
        "environment.paper_disturbance.surge_N": 1e5,
        "vessel.limits.tau_u_max_N": 6e5, "vessel.limits.tau_u_min_N": -6e5})
    h = run_offline(s, "nftsmc")
    assert _after(h, 60.0).max() <= 0.5
    paper = run_offline(s.model_copy(update={"controller": s.controller.model_copy(update={"variant": "paper"})}),
                        "nftsmc")
    assert _after(paper, 60.0).max() > 0.5  # the observer is what does it


@pytest.mark.parametrize("direction_rad", [math.pi / 2 + 0.1, -math.pi / 2 + 0.1, math.pi + 0.1])
def test_a_steady_current_leaves_no_steady_error(direction_rad):
    """0.5 m/s across the line (both sides) and against it: final error <= 0.5 m
    (measured 0.004 m across); 1 m/s across: within the 1 m band by 60 s."""
    for speed, bound in ((0.5, 0.5), (1.0, 1.0)):
        s = load_scenario_dotted(scenario_path("paper_line"), {
            "environment.current.speed_m_s": speed, "environment.current.direction_rad": direction_rad})
        for kind in ("nftsmc", "smc"):
            h = run_offline(s, kind)
            m = h.metrics()
            assert m["final_error_m"] <= bound, (kind, speed, m["final_error_m"])
            assert m["convergence_time_s"] is not None and m["convergence_time_s"] < 60.0


def test_reversed_start_turns_toward_the_path_and_says_so():
    """psi = pi: turn first, never backing away; converged within 150 s
    (measured 104.7 s) and one growing-error alarm while it turns."""
    s = load_scenario_dotted(scenario_path("paper_line"), {"initial_state.psi_rad": math.pi})
    h = run_offline(s, "nftsmc")
    m = h.metrics()
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] <= 150.0
    assert h["u"].min() > -0.5  # never astern
    assert h["mode"][:50].min() == 1.0 and h["mode"][-500:].max() == 0.0  # turned, then tracked
    assert any("tracking error growing" in text for _, text in h.events)
    # the paper's structure backs away for ever; the monitor (on in both
    # variants) no longer lets that pass in silence
    paper = s.model_copy(update={"controller": s.controller.model_copy(update={"variant": "paper"})})
    hp = run_offline(paper, "nftsmc")
    assert hp.metrics()["convergence_time_s"] is None and hp["u"][-1] < 0.0
    assert any("tracking error growing" in text for _, text in hp.events)


# NFTSMC ahead of SMC on the paper's scenarios (IAE, total variation of both channels):
# test_offline.py::test_nftsmc_ahead_of_smc_on_the_papers_scenarios, on the runs that file
# already makes of both controllers on both scenarios.


@pytest.mark.parametrize("rate_hz", [20.0, 100.0])
@pytest.mark.parametrize("actuators", ["ideal", "propeller_rudder"])
def test_other_control_rates_converge_without_a_limit_cycle(rate_hz, actuators):
    """At 20 Hz (the rudder fell into a heading limit cycle there, 12-26 m RMS)
    and 100 Hz: converged within 60 s and held inside 0.3 m after 80 s."""
    s = load_scenario_dotted(scenario_path("paper_line"), {
        "control_rate_hz": rate_hz, "physics_step_s": 0.01 if rate_hz <= 100 else 0.005,
        "actuators": actuators, "duration_s": 150.0})
    h = run_offline(s, "nftsmc")
    m = h.metrics()
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] < 60.0
    assert _after(h, 80.0).max() < 0.3


def test_rudder_from_odd_starts():
    """Propeller and rudder from the starts that used to fall into a heading
    limit cycle (50 m behind, moving astern, off to the side): each converges
    within 120 s and stays inside the band after."""
    starts = [
        {"initial_state.x_m": -50.0, "initial_state.y_m": 0.0},
        {"initial_state.u_m_s": -2.0, "initial_state.x_m": 20.0, "initial_state.y_m": -30.0},
        {"initial_state.y_m": 45.0, "initial_state.psi_rad": 1.5},
    ]
    for st in starts:
        s = load_scenario_dotted(scenario_path("can_line"), {**st, "duration_s": 200.0})
        m = run_offline(s, "nftsmc").metrics()
        assert m["convergence_time_s"] is not None and m["convergence_time_s"] < 120.0, (st, m)
