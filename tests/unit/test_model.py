"""The plant: RK4 order, energy, environment, actuators."""

import math

import numpy as np
import pytest

from plant_emulator.actuators import ActuatorCommand, ActuatorState, IdealActuators, PropellerRudder
from plant_emulator.environment import EnvironmentModel
from plant_emulator.model import Loads, ShipParams, ShipState, kinetic_energy, rk4_step
from shipbase.angles import ssa

P = ShipParams(1.2e5, 1.779e5, 6.36e7, 2.15e4, 1.47e5, 8.02e6)


def _surge_decay(h: float, T: float = 20.0, u0: float = 2.0, tau: float = 1e5) -> tuple[float, float]:
    """Integrate pure surge (v = r = 0 stay zero) and return (u, x) errors vs the analytic solution."""
    s = ShipState(0.0, 0.0, 0.0, u0, 0.0, 0.0)
    ld = Loads(tau_u=tau)
    for _ in range(int(round(T / h))):
        s = rk4_step(P, s, h, lambda dt: ld)
    a = P.d11 / P.m11
    ue = tau / P.d11
    u = ue + (u0 - ue) * math.exp(-a * T)
    x = ue * T + (u0 - ue) * (1.0 - math.exp(-a * T)) / a
    return abs(s.u - u), abs(s.x - x)


def test_rk4_converges_at_fourth_order():
    # Halving h must divide the error by 2^4 = 16; accept 14..18 (the
    # asymptotic regime: h is small against the 5.6 s surge time constant).
    errs = [_surge_decay(h) for h in (0.8, 0.4, 0.2)]
    for (eu1, ex1), (eu2, ex2) in zip(errs, errs[1:]):
        assert 14.0 < eu1 / eu2 < 18.0
        assert 14.0 < ex1 / ex2 < 18.0
    assert errs[-1][0] < 1e-6


def test_kinetic_energy_decays_without_inputs():
    s = ShipState(0.0, 0.0, 0.3, 5.0, -1.0, 0.2)
    e_prev = kinetic_energy(P, s)
    for _ in range(2000):
        s = rk4_step(P, s, 0.01, lambda dt: Loads())
        e = kinetic_energy(P, s)
        assert e <= e_prev * (1.0 + 1e-12)
        e_prev = e
    assert e_prev < 0.05 * kinetic_energy(P, ShipState(0.0, 0.0, 0.3, 5.0, -1.0, 0.2))


def test_heading_wrapped():
    s = ShipState(0.0, 0.0, 3.1, 0.0, 0.0, 0.5)
    s = rk4_step(P, s, 0.5, lambda dt: Loads())
    assert -math.pi <= s.psi < math.pi
    assert s.psi == pytest.approx(ssa(3.1 + 0.5 * 0.5), abs=0.02)


def test_current_drifts_a_passive_ship_at_current_speed():
    # No thrust: in steady state the ship moves with the water (damping acts on
    # the relative velocity), whatever its heading.
    s = ShipState(0.0, 0.0, 0.7, 0.0, 0.0, 0.0)
    ld = Loads(cx=0.5, cy=-0.2)
    for _ in range(6000):
        s = rk4_step(P, s, 0.01, lambda dt: ld)
    vx = s.u * math.cos(s.psi) - s.v * math.sin(s.psi)
    vy = s.u * math.sin(s.psi) + s.v * math.cos(s.psi)
    assert vx == pytest.approx(0.5, abs=1e-3)
    assert vy == pytest.approx(-0.2, abs=1e-3)


def test_paper_disturbance_exact():
    env = EnvironmentModel(surge_N=1e4, sway_N=1e2, yaw_Nm=1e3)
    t = 7.3
    wu, wv, wr = env.paper_forces(t)
    assert wu == 1e4 * (math.sin(0.2 * t) + math.cos(0.5 * t))
    assert wv == 1e2 * (math.sin(0.1 * t) + math.cos(0.4 * t))
    assert wr == 1e3 * (math.sin(0.5 * t) + math.cos(0.3 * t))


def test_gauss_markov_seeded_and_stationary():
    env = EnvironmentModel(gm_time_constant_s=2.0, gm_sigma=(1e4, 0.0, 5e3))
    def run(seed):
        rng = np.random.default_rng(seed)
        st = env.gm_initial(rng)
        out = []
        for _ in range(50000):
            st = env.gm_step(st, 0.05, rng)
            out.append(st)
        return np.array(out)
    a, b = run(3), run(3)
    assert np.array_equal(a, b)
    # 50000 * 0.05 s = 2500 s = 1250 time constants: the sample std is within
    # about 3/sqrt(2 * 625) = 8.5% of sigma; allow 15%.
    assert a[:, 0].std() == pytest.approx(1e4, rel=0.15)
    assert a[:, 2].std() == pytest.approx(5e3, rel=0.15)
    assert np.all(a[:, 1] == 0.0)
    # lag-one correlation exp(-dt/T)
    x = a[:, 0]
    rho = np.corrcoef(x[:-1], x[1:])[0, 1]
    assert rho == pytest.approx(math.exp(-0.05 / 2.0), abs=0.01)


def test_ideal_actuators_saturate():
    act = IdealActuators(-1.5e5, 3e5, 2e6)
    st = act.step(act.initial(), ActuatorCommand(1e9, -1e9), 0.01)
    assert st == ActuatorState(3e5, -2e6)
    assert act.saturated(ActuatorCommand(3e5, 0.0))
    assert not act.saturated(ActuatorCommand(1e5, 1e5))


def test_propeller_rudder_lag_and_rate_limit():
    act = PropellerRudder(-1.5e5, 3e5, 1.0, math.radians(35), math.radians(6), 5e4)
    st = act.initial()
    for _ in range(100):  # 1 s
        st = act.step(st, ActuatorCommand(2e5, 1.0), 0.01)
    # first-order lag: 1 - e^-1 of the step after one time constant
    assert st.thrust_N == pytest.approx(2e5 * (1.0 - math.exp(-1.0)), rel=1e-9)
    # rate limit: 6 deg/s for 1 s (the demand 1 rad is clipped to 35 deg)
    assert st.steer == pytest.approx(math.radians(6.0), rel=1e-9)
    for _ in range(1000):
        st = act.step(st, ActuatorCommand(2e5, 1.0), 0.01)
    assert st.steer == pytest.approx(math.radians(35.0))
    # yaw moment N_delta u|u| delta: zero at rest, sign follows u|u|
    assert act.yaw_moment(st, 0.0) == 0.0
    assert act.yaw_moment(st, 2.0) == pytest.approx(5e4 * 4.0 * math.radians(35.0))
    assert act.yaw_moment(st, -2.0) == pytest.approx(-5e4 * 4.0 * math.radians(35.0))
