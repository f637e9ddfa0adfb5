"""The robust variant's pure parts, each on its own: the disturbance observer,
the actuator estimate, turn first, the error-growth monitor, the feasibility
check. No sockets, no processes; the plant is the real one where it matters."""

import math

import numpy as np
import pytest

from autopilot.allocation import ActuatorBelief, ActuatorEstimate
from autopilot.feasibility import check_reference, rudder_turning_problem
from autopilot.guidance import TRACK, TURN, TurnFirst
from autopilot.monitor import ErrorGrowthMonitor
from autopilot.observer import DisturbanceObserver
from shipbase.trajectory import Circle, Line, RefSample
from plant_emulator.model import Loads as PlantLoads
from plant_emulator.model import ShipParams, ShipState, rk4_step
from shipbase.config import ConfigError, load_scenario, load_scenario_dotted
from tests.conftest import scenario_path

# one xdist worker runs this module: its tests share a module-scoped fixture
pytestmark = pytest.mark.xdist_group("robust_parts")

Ts = 0.02


@pytest.fixture(scope="module")
def sc():
    return load_scenario(scenario_path("paper_line"))


def _drive(sc, obs, n, load_at, thrust=1.5e5, moment=2e5, current=(0.0, 0.0), s0=None):
    """Open loop on the real plant (RK4, 0.01 s) with a scripted force and moment;
    the observer fed the true velocities every control step."""
    p = ShipParams.from_config(sc.vessel)
    s = s0 or ShipState(0.0, 0.0, 0.0, 5.0, 0.0, 0.0)
    st = obs.initial()
    out = []
    for k in range(n):
        t = k * Ts
        st = obs.update(st, s.psi, s.u, s.v, s.r, Ts)
        out.append((t, st, s))
        st = obs.store(st, s.u, s.v, s.r, thrust, moment)
        for j in range(2):
            wu, wv, wr = load_at(t + 0.01 * j)
            s = rk4_step(p, s, 0.01, lambda dt, wu=wu, wv=wv, wr=wr: PlantLoads(thrust, moment, 0.0, wu, wv, wr,
                                                                                 *current))
    return out


def test_observer_converges_to_a_constant_load_at_its_bandwidth(sc):
    """e_d' = -L e_d: after 5/L the error of a step load is below 1% (exp(-5)
    = 0.7%, plus the Euler discretisation)."""
    obs = DisturbanceObserver.from_config(sc.controller.observer, sc.vessel)
    d = (8e4, -3e4, 5e5)
    out = _drive(sc, obs, int(6.0 / Ts), lambda t: d)
    by_t = {round(t, 2): st for t, st, _ in out}
    for ch, L, true in zip(range(3), (obs.L_u, obs.L_v, obs.L_r), d):
        t5 = round(5.0 / L + Ts, 2)
        assert abs(by_t[t5].loads[ch] - true) < 0.01 * abs(true), (ch, by_t[t5].loads[ch])
    # half way through the first time constant it is clearly not there yet: the lag is real
    assert abs(by_t[round(0.5 / obs.L_r, 2)].loads.d_r_Nm - d[2]) > 0.3 * d[2]


def test_observer_lags_a_moving_load_by_at_most_its_rate_over_L(sc):
    obs = DisturbanceObserver.from_config(sc.controller.observer, sc.vessel)
    A, w = 1e5, 0.5  # the paper's fastest surge component, at the hard amplitude
    out = _drive(sc, obs, int(60.0 / Ts), lambda t: (A * math.sin(w * t), 0.0, 0.0))
    err = [abs(st.loads.d_u_N - A * math.sin(w * t)) for t, st, _ in out if t > 10.0]
    bound = A * w / obs.L_u  # max|d'| / L
    assert max(err) <= 1.05 * bound and max(err) > 0.5 * bound  # it does lag, and no more than that


def test_observer_finds_an_earth_fixed_current_as_the_ship_turns(sc):
    """A 0.8 m/s current from 40 deg: the sway load is d22 v_c, and once the ship
    has turned through a quarter circle the fitted current is the true one."""
    obs = DisturbanceObserver.from_config(sc.controller.observer, sc.vessel)
    cur = (0.8 * math.cos(0.7), 0.8 * math.sin(0.7))
    out = _drive(sc, obs, int(150.0 / Ts), lambda t: (0.0, 0.0, 0.0), thrust=1.5e5, moment=6e5, current=cur)
    t, st, s = out[-1]
    assert abs(s.psi) > 0.0 and np.hypot(*np.subtract(st.current, cur)) < 0.05
    v_c = -cur[0] * math.sin(s.psi) + cur[1] * math.cos(s.psi)
    assert st.loads.d_v_N == pytest.approx(sc.vessel.d22_kg_s * v_c, rel=0.05)
    # the sway load's rate is that of the current turning in the body frame
    u_c = cur[0] * math.cos(s.psi) + cur[1] * math.sin(s.psi)
    assert st.rates.d_v_N == pytest.approx(-sc.vessel.d22_kg_s * s.r * u_c, rel=0.05)


def test_observer_ignores_a_non_finite_velocity(sc):
    obs = DisturbanceObserver.from_config(sc.controller.observer, sc.vessel)
    st = obs.store(obs.update(obs.initial(), 0.0, 5.0, 0.0, 0.0, Ts), 5.0, 0.0, 0.0, 1e5, 0.0)
    st = obs.store(obs.update(st, 0.0, 5.01, 0.0, 0.0, Ts), 5.01, 0.0, 0.0, 1e5, 0.0)
    bad = obs.update(st, 0.0, math.nan, 0.0, 0.0, Ts)
    assert bad.loads == st.loads and all(math.isfinite(x) for x in bad.loads)


@pytest.mark.parametrize("gain", ["bandwidth_u_rad_s", "bandwidth_v_rad_s", "bandwidth_r_rad_s"])
def test_an_observer_gain_the_rate_cannot_hold_is_one_line(gain):
    with pytest.raises(ConfigError) as e:
        load_scenario_dotted(scenario_path("paper_line"), {f"controller.observer.{gain}": 60.0})
    msg = str(e.value)
    assert f"controller.observer.{gain}: 60.0" in msg and "L Ts = 1.2" in msg and "\n" not in msg
    # at 100 Hz the same gain is accepted (L Ts = 0.6)
    load_scenario_dotted(scenario_path("paper_line"), {f"controller.observer.{gain}": 60.0,
                                                        "control_rate_hz": 100.0, "physics_step_s": 0.01})


def test_a_rudder_that_cannot_turn_the_ship_is_one_line():
    with pytest.raises(ConfigError) as e:
        load_scenario_dotted(scenario_path("can_line"), {"vessel.propeller_rudder.n_delta_Ns2_rad": 1.0})
    msg = str(e.value)
    assert "vessel.propeller_rudder.n_delta_Ns2_rad: 1.0" in msg and "cannot turn the ship" in msg
    # with ideal actuators the rudder is not used: no error
    load_scenario_dotted(scenario_path("can_line"), {"vessel.propeller_rudder.n_delta_Ns2_rad": 1.0,
                                                     "actuators": "ideal", "hil.command_link": "mavlink"})


# ---------------------------------------------------------------- actuators


def test_actuator_estimate_is_the_plants_lag_and_rate_limit(sc):
    """The autopilot's belief follows the plant's actuator model exactly when
    both see the same demands."""
    from plant_emulator.actuators import ActuatorCommand, make_actuators

    act = ActuatorEstimate.from_vessel("propeller_rudder", sc.vessel)
    plant = make_actuators("propeller_rudder", sc.vessel)
    b, ps = act.initial(), plant.initial()
    rng = np.random.default_rng(3)
    for _ in range(500):
        thrust, rudder = rng.uniform(-2e5, 4e5), rng.uniform(-0.8, 0.8)
        lo, hi = act.rudder_range(b, Ts)
        rudder_c = min(max(rudder, lo), hi)
        b = act.advance(b, thrust, rudder_c, Ts)
        for _ in range(2):
            ps = plant.step(ps, ActuatorCommand(thrust, rudder_c), 0.01)
        assert b.thrust_N == pytest.approx(ps.thrust_N, rel=1e-3, abs=1.0)
        assert b.steer == pytest.approx(ps.steer, abs=1e-12)
    # the reachable rudder in one step is the rate times the step, within the hard-over
    lo, hi = act.rudder_range(ActuatorBelief(0.0, act.rudder_max_rad), Ts)
    assert hi == act.rudder_max_rad and lo == pytest.approx(act.rudder_max_rad - act.rudder_rate_rad_s * Ts)
    # and the yaw moment range scales with u|u| (reversed astern)
    a, bb = act.yaw_range(ActuatorBelief(0.0, 0.1), 10.0, Ts)
    c, d = act.yaw_range(ActuatorBelief(0.0, 0.1), -10.0, Ts)
    assert a < bb and c < d and a == pytest.approx(-d) and bb == pytest.approx(-c)


# ---------------------------------------------------------------- turn first


def _turn(sc):
    return TurnFirst.from_config(sc.controller, sc.vessel)


def test_turn_first_enters_and_leaves_with_hysteresis(sc):
    tf = _turn(sc)
    ref = RefSample(0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # northward at 10 m/s, ship on it
    from autopilot.controller import Measured

    def at(psi, u=8.0):
        return Measured(0.0, 0.0, psi, u, 0.0, 0.0)

    assert tf.mode(TRACK, ref, at(0.3))[0] == TRACK
    assert tf.mode(TRACK, ref, at(tf.enter_rad + 0.05))[0] == TURN
    assert tf.mode(TRACK, ref, at(math.pi))[0] == TURN  # the reversed start
    # between exit and enter: each mode stays (hysteresis)
    mid = 0.5 * (tf.exit_rad + tf.enter_rad)
    assert tf.mode(TRACK, ref, at(mid, u=1.0))[0] == TRACK and tf.mode(TURN, ref, at(mid))[0] == TURN
    assert tf.mode(TURN, ref, at(tf.exit_rad - 0.05))[0] == TRACK
    # F = m22 alpha_u - m11 u < 0 ahead: the sway surface has lost its grip, turn
    psi_f = math.acos(0.9 * sc.vessel.m11_kg * 10.0 / (sc.vessel.m22_kg * 10.0))
    assert psi_f < tf.enter_rad and tf.mode(TRACK, ref, at(psi_f, u=10.0))[0] == TURN


def test_turn_rate_lets_the_ship_stop_in_the_angle_left(sc):
    """A rigid yaw model with the steering's deceleration and the gear's swing
    delay: turning at the allowed rate, the ship can stop before the target."""
    act = ActuatorEstimate.from_vessel("propeller_rudder", sc.vessel)
    tf = _turn(sc)
    u = 8.0
    M, T = act.moment_max(u), act.swing_s
    a = M / sc.vessel.m33_kg_m2  # the full deceleration (the law plans with half)
    for err in (0.2, 0.5, 1.0, 2.0, 3.0):
        r = tf.turn_rate(err, act.yaw_rate_hold(u, sc.vessel.d33_kg_m2_s), M, T)
        stop = r * r / (2.0 * a) + r * T / 2.0
        assert 0.0 < r <= tf.yaw_rate_rad_s and stop < err, (err, r, stop)
    # ideal actuators: no swing time, the plain braking parabola
    ideal = ActuatorEstimate.from_vessel("ideal", sc.vessel)
    r = tf.turn_rate(0.1, ideal.yaw_rate_hold(u, sc.vessel.d33_kg_m2_s), ideal.moment_max(u), 0.0)
    assert r == pytest.approx(math.sqrt(2 * 0.5 * ideal.moment_max(u) / sc.vessel.m33_kg_m2 * 0.1))


# ---------------------------------------------------------------- monitor


def test_growing_error_raises_one_alarm_and_rearms():
    m = ErrorGrowthMonitor(window_s=8.0, growth_m=2.0, band_m=1.0)
    st, alarms = m.initial(), []
    for k in range(0, 60 * 50):
        t = k * 0.02
        e = 5.0 + 0.5 * t if t < 20 else max(0.0, 15.0 - (t - 20))  # grows 10 m, then shrinks to 0
        if 40 <= t:
            e = 0.5 * (t - 40)  # grows again
        st, a = m.step(st, t, e)
        if a:
            alarms.append((t, a))
    assert len(alarms) == 2
    assert 8.0 <= alarms[0][0] <= 9.5 and "growing" in alarms[0][1]
    assert alarms[1][0] > 40.0


def test_no_alarm_for_a_shrinking_or_noisy_error():
    m = ErrorGrowthMonitor(window_s=8.0, growth_m=2.0, band_m=1.0)
    rng = np.random.default_rng(1)
    for trace in (lambda t: 50.0 - t, lambda t: 3.0 + rng.normal(0.0, 1.0), lambda t: 0.5 + 0.01 * t):
        st = m.initial()
        for k in range(0, 40 * 50):
            st, a = m.step(st, k * 0.02, max(0.0, trace(k * 0.02)))
            assert a is None


# ---------------------------------------------------------------- feasibility


def test_feasibility_finds_the_curve_beyond_a_rudder(sc):
    curve = load_scenario(scenario_path("paper_curve"))
    f = check_reference(curve.make_trajectory(), curve.duration_s, curve.vessel, "propeller_rudder")
    assert f is not None and f.what == "yaw" and f.required > 0.8 * f.available
    msg = f.message("propeller_rudder")
    assert "radius" in msg and f"t = {f.t_s:.1f} s" in msg and "\n" not in msg
    # the need may be below the limit itself (paper_curve: 1.39e5 of 1.74e5 N m): the message says
    # which share of it a reference may take, or it reads as its own contradiction
    assert f.required < f.available and f"more than the 80% of the {f.available:.3g} N m" in msg
    assert check_reference(curve.make_trajectory(), curve.duration_s, curve.vessel, "ideal") is None
    assert check_reference(sc.make_trajectory(), sc.duration_s, sc.vessel, "propeller_rudder") is None


def test_feasibility_radius_limits_scale_with_speed(sc):
    """The rudder's moment grows with u^2 and the steady turn needs d33 r = d33 U/R:
    R_min = d33 / (N_delta delta_max U) at 80% margin, to within the sway terms."""
    pr = sc.vessel.propeller_rudder
    for U in (4.0, 8.0):
        r_min = sc.vessel.d33_kg_m2_s / (0.8 * pr.n_delta_Ns2_rad * pr.rudder_max_rad * U)
        ok = Circle(radius_m=1.6 * r_min, omega_rad_s=U / (1.6 * r_min))
        bad = Circle(radius_m=0.6 * r_min, omega_rad_s=U / (0.6 * r_min))
        assert check_reference(ok, 100.0, sc.vessel, "propeller_rudder") is None
        assert check_reference(bad, 100.0, sc.vessel, "propeller_rudder") is not None
    # too fast for the thrust: a surge finding
    f = check_reference(Line(vx_m_s=30.0, vy_m_s=0.0), 10.0, sc.vessel, "ideal")
    assert f is not None and f.what == "surge"
    assert f"more than the 80% of the {f.available:.3g} N the propeller gives" in f.message("ideal")


def test_rudder_turning_problem_only_for_a_useless_rudder(sc):
    assert rudder_turning_problem(sc.vessel) is None
    weak = sc.vessel.model_copy(update={"propeller_rudder": sc.vessel.propeller_rudder.model_copy(
        update={"n_delta_Ns2_rad": 10.0})})
    assert "cannot turn the ship" in rudder_turning_problem(weak)
