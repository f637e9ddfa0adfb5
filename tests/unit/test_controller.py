"""The controllers: the derivation (reaching law step by step), singular
points, limits, and closed-loop behaviour on the paper's scenarios."""

import functools
import math

import numpy as np
import pytest

from autopilot.allocation import Allocation
from autopilot.controller import Measured
from autopilot.controllers import make_controller
from shipbase.trajectory import Line, RefSample
from shipbase.config import load_scenario
from shiphil.offline import run_offline
from tests.conftest import scenario_path

# one xdist worker runs this module: its tests share a module-scoped fixture
pytestmark = pytest.mark.xdist_group("controller")


def upd(m, **kw):
    return m.model_copy(update=kw)


def nominal_scenario(rate: float, duration: float = 30.0, variant: str = "paper"):
    """paper_line on the nominal model: no disturbance, no saturation, zero
    disturbance bounds (so zeta = eta), started off the track and moving."""
    s = load_scenario(
        scenario_path("paper_line"), control_rate_hz=rate, physics_step_s=1.0 / rate, duration_s=duration
    )
    lim = upd(s.vessel.limits, tau_u_max_N=1e12, tau_u_min_N=-1e12, tau_r_max_Nm=1e12)
    pd = upd(s.environment.paper_disturbance, surge_N=0.0, sway_N=0.0, yaw_Nm=0.0)
    cc = upd(
        s.controller,
        variant=variant,
        disturbance_bounds=upd(s.controller.disturbance_bounds, tau_wu_N=0.0, tau_wr_Nm=0.0),
        observer=upd(s.controller.observer, residual_surge_N=0.0, residual_yaw_Nm=0.0),
    )
    init = upd(s.initial_state, x_m=5.0, y_m=3.0, psi_rad=0.1, u_m_s=8.0)
    return upd(
        s,
        vessel=upd(s.vessel, limits=lim),
        environment=upd(s.environment, paper_disturbance=pd),
        controller=cc,
        initial_state=init,
    )


@functools.cache
def _nominal_run(rate: float, variant: str, controller: str):
    """The nominal run at ``rate``, once for both surfaces (offline runs are deterministic,
    test_offline.py::test_offline_run_repeats_bit_for_bit); read only."""
    s = nominal_scenario(rate, variant=variant)
    return s, run_offline(s, controller)


def reaching_residual(hist, name: str, mu: float, zeta: float, Ts: float, phi: float = 0.0) -> tuple[float, float]:
    S = hist[name]
    sw = np.sign(S[:-1]) if phi == 0.0 else np.clip(S[:-1] / phi, -1.0, 1.0)
    res = S[1:] - S[:-1] - Ts * (-zeta * sw - mu * S[:-1])
    return float(np.abs(res[1:]).max()), float(np.abs(np.diff(S)).max())


@pytest.mark.parametrize("variant", ["paper", "robust"])
@pytest.mark.parametrize("controller", ["nftsmc", "smc"])
@pytest.mark.parametrize("surface", ["s1", "s2"])
def test_surfaces_obey_the_reaching_law_step_by_step(controller, surface, variant):
    """S_k+1 - S_k = Ts (-zeta sgn S_k - mu S_k) + O(Ts^2).

    The robust variant's yaw law reaches with sat(S2/phi) and its own mu_v,
    and its surfaces hold the observer's load estimate (about zero here).

    With the command held over the step (zero-order hold), the discrete map
    differs from the continuous reaching law by Ts^2/2 S'' only, so the
    residual must (a) be a small part of the per-step change and (b) fall by
    4x when Ts halves. A wrong term in the derivation (sign, missing
    alpha'' piece, wrong F) leaves an O(Ts) residual instead: ratio 2, and a
    residual as large as the change itself. Measured at 50/100 Hz: ratio 3.9,
    residual/change 0.05 (s1) and 0.054 (s2).
    """
    out = {}
    for rate in (50.0, 100.0):
        s, h = _nominal_run(rate, variant, controller)
        assert h["guard"].max() == 0.0 and h["saturated"].max() == 0.0
        assert h["mode"].max() == 0.0  # tracking all along, never turning first
        g = s.controller.nftsmc if controller == "nftsmc" else s.controller.smc
        if controller == "nftsmc":
            zeta = g.eta1
            assert g.eta1 == g.eta2
        else:
            zeta = g.eta_u if surface == "s1" else g.eta_r
        mu = g.mu_v if (variant == "robust" and surface == "s2") else g.mu
        phi = s.controller.yaw_boundary_layer_m_s2 if (variant == "robust" and surface == "s2") else 0.0
        out[rate] = reaching_residual(h, surface, mu, zeta, 1.0 / rate, phi)
    (r50, d50), (r100, _) = out[50.0], out[100.0]
    assert r50 < 0.08 * d50
    assert 3.3 < r50 / r100 < 4.7


def _ref(t=3.0) -> RefSample:
    return Line().sample(t)


@pytest.fixture(scope="module")
def ctrls():
    s = load_scenario(scenario_path("paper_line"))
    return s, {k: make_controller(k, s.controller, s.vessel) for k in ("nftsmc", "smc")}


@pytest.mark.parametrize("kind", ["nftsmc", "smc"])
def test_singular_points_give_finite_commands_within_limits(ctrls, kind):
    s, cs = ctrls
    c = cs[kind]
    ref = RefSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # zero reference speed
    cases = [
        Measured(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # at the reference at rest: u_e = u = alpha_u = F = 0
        Measured(1e-12, 0.0, 0.0, 0.0, 0.0, 0.0),
        Measured(3.0, -2.0, 1.0, 0.0, 0.0, 0.0),
    ]
    # F = m22 alpha_u - m11 u = 0 with alpha_u != 0: u = (m22/m11) alpha_u
    r2 = _ref()
    st = c.initial_state()
    for m in cases + [Measured(r2.x, r2.y, 0.0, 0.0, 0.0, 0.0)]:
        out = c.step(st, ref if m is not cases[-1] else r2, m, 0.02)
        assert all(math.isfinite(v) for v in out.command)
    # find alpha_u at a state on the line, then put u at the singular value
    m0 = Measured(r2.x + 1.0, r2.y, math.atan2(r2.dy, r2.dx), 0.0, 0.0, 0.0)
    a_u = c.step(st, r2, m0, 0.02).internals.alpha_u
    m_sing = m0._replace(u=s.vessel.m22_kg / s.vessel.m11_kg * a_u)
    out = c.step(st, r2, m_sing, 0.02)
    assert out.internals.F == pytest.approx(0.0, abs=1e-6)
    assert out.internals.guard
    assert all(math.isfinite(v) for v in out.command)


@pytest.mark.parametrize("kind", ["nftsmc", "smc"])
def test_random_states_never_give_nan_and_stay_in_limits(ctrls, kind):
    s, cs = ctrls
    c = cs[kind]
    lim = s.vessel.limits
    rng = np.random.default_rng(1)
    st = c.initial_state()
    for _ in range(5000):
        t = float(rng.uniform(0, 300))
        ref = Line(0.0, 0.0, *rng.uniform(-15, 15, 2)).sample(t)
        x, y = ref.x + rng.normal(0, 200), ref.y + rng.normal(0, 200)
        meas = Measured(x, y, *rng.uniform(-math.pi, math.pi, 1), *rng.uniform(-20, 20, 2), *rng.uniform(-1, 1, 1))
        if rng.random() < 0.2:  # exact zeros: u = 0, u_e = 0 etc.
            meas = meas._replace(u=0.0, v=0.0, r=0.0)
        out = c.step(st, ref, meas, 0.02)
        tu, tr = out.command
        assert math.isfinite(tu) and math.isfinite(tr)
        assert lim.tau_u_min_N <= tu <= lim.tau_u_max_N
        assert -lim.tau_r_max_Nm <= tr <= lim.tau_r_max_Nm
        st = out.state if rng.random() < 0.9 else c.initial_state()


def test_beta_is_c1_at_eps_with_c1_gains(ctrls):
    s, cs = ctrls
    c = cs["nftsmc"]
    e = c.eps
    lo = c._beta(e - 1e-9)
    hi = c._beta(e + 1e-9)
    assert lo[2] == 1 and hi[2] == 0
    assert lo[0] == pytest.approx(hi[0], abs=1e-8)
    assert lo[1] == pytest.approx(hi[1], abs=1e-7)
    k1, k2 = s.controller.nftsmc.k1_k2()
    assert k1 == pytest.approx(1.251, abs=1e-3) and k2 == pytest.approx(-0.253, abs=1e-3)


def test_paper_gain_set_loads_exactly_as_printed():
    s = load_scenario(scenario_path("paper_line_paper_gains"))
    g = s.controller.nftsmc
    assert (g.a, g.b, g.q, g.p, g.eps, g.k1, g.k2, g.mu) == (1.0, 1.0, 21, 27, 0.9, 1.0, 1.0, 1000.0)
    assert (g.eta1, g.eta2, g.eta3, g.eta4) == (1e-3,) * 4
    assert (s.controller.virtual.k_m_s, s.controller.virtual.C_m2) == (1.0, 5.0)
    assert (g.a_v, g.b_v) == (g.a, g.b)  # the paper has one a, b for both surfaces
    assert g.k1_k2() == (1.0, 1.0)


def test_allocation_low_speed_bounded():
    s = load_scenario(scenario_path("paper_line"))
    al = Allocation.from_vessel(s.vessel)
    for u in (0.0, 1e-9, -1e-9, 0.3, -0.3):
        th, d = al.allocate(1e5, 1e6, u)
        assert math.isfinite(d) and abs(d) <= al.rudder_max_rad
    th, d = al.allocate(1e5, 1e5, 5.0)
    assert d == pytest.approx(1e5 / (al.n_delta * 25.0))
    th, d = al.allocate(1e5, 1e5, -5.0)  # astern: the rudder's moment reverses
    assert d == pytest.approx(-1e5 / (al.n_delta * 25.0))
    assert al.allocate(1e9, 0.0, 5.0).thrust_N == s.vessel.limits.tau_u_max_N
