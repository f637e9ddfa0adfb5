"""The navigation EKF (autopilot/navfilter.py) against the real plant, open loop.

The plant (plant_emulator: RK4 at 0.01 s, damping on velocities relative to the
current) is driven by a scripted surge force and yaw moment; the sensors are
plant_emulator.sensors.SensorModel with the named profile (white noise on
every output, a constant position bias drawn per seed, every sample at the
INS rate); body accelerations are the emulator's backward difference
u' - r v, v' + r u. Fixed seeds; each tolerance is stated where it is used.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pytest

from autopilot import navfilter as nf
from autopilot.controller import Measured
from autopilot.navfilter import (
    GROUPS,
    NavEkf,
    NavMeasurement,
    NavNoise,
    NavTuning,
    chi2_gate,
)
from plant_emulator.actuators import ActuatorCommand, IdealActuators
from plant_emulator.environment import EnvironmentModel, GaussMarkovState
from plant_emulator.model import Loads, ShipParams, ShipState, derivatives, rk4_step
from plant_emulator.plant import Plant
from plant_emulator.sensors import Origin, SensorModel, get_profile
from shipbase.angles import ssa
from shipbase.config import load_vessel
from tests.conftest import ROOT

# one xdist worker runs this module: its tests share a module-scoped fixture
pytestmark = pytest.mark.xdist_group("navfilter")

VESSEL = load_vessel(ROOT / "configs" / "vessels" / "do_monohull.toml")
PARAMS = ShipParams.from_config(VESSEL)
ORIGIN = Origin(45.0, 10.0, 0.0)


def thrust_default(t: float) -> float:
    return 2.0e5 + 5e4 * math.sin(0.05 * t)


def moment_default(t: float) -> float:
    return 4e5 * math.sin(0.03 * t)


class SineSurge:
    """An environment with a pure surge force ``amp sin(w t)`` (N), or a
    current switched on at ``t_on`` (m/s, flowing toward ``direction_rad``)."""

    has_gauss_markov = False

    def __init__(self, amp_N=0.0, w_rad_s=0.2, t_on=math.inf, speed_m_s=0.0, direction_rad=0.0):
        self.amp, self.w, self.t_on, self.speed, self.dir = amp_N, w_rad_s, t_on, speed_m_s, direction_rad

    def paper_forces(self, t):
        return (self.amp * math.sin(self.w * t), 0.0, 0.0)

    def current(self, t):
        if t < self.t_on:
            return 0.0, 0.0
        return self.speed * math.cos(self.dir), self.speed * math.sin(self.dir)

    def gm_initial(self, rng):
        return GaussMarkovState()

    def gm_step(self, st, dt, rng):
        return st


@dataclass
class Run:
    t: np.ndarray  # (n,)
    truth: np.ndarray  # (n, 6) x y psi u v r
    raw: np.ndarray  # (n, 6) the sensor's values
    est: np.ndarray  # (n, 6)
    d_true: np.ndarray  # (n, 3) d_u, d_v (incl. the current's d11 u_c, d22 v_c), d_r
    d_est: np.ndarray  # (n, 3)
    cur_true: np.ndarray  # (n, 2) earth frame
    cur_est: np.ndarray  # (n, 2) low-passed
    outs: list
    states: list
    bias: np.ndarray  # (2,) the drawn GNSS bias
    ekf: NavEkf


def simulate(
    profile: str = "standalone-gnss",
    T: float = 90.0,
    seed: int = 0,
    rate_hz: float = 50.0,
    env=None,
    thrust: Callable = thrust_default,
    moment: Callable = moment_default,
    accel: bool = True,
    meas_fn: Callable | None = None,
    psi0: float = 0.3,
    hold_heading_s: float = 0.0,
    u0: float = 8.0,
    physics_step_s: float = 0.01,
    keep_states: bool = False,
    noise_scale: float = 1.0,
    **tuning,
) -> Run:
    """Open-loop run: row k is the sample at t_k and the filter's output after fusing it.

    ``hold_heading_s``: until then the yaw moment holds the true heading at psi0
    (a straight line) instead of ``moment``. ``noise_scale``: every sensor sigma the
    filter is told, times this (a mistuned filter; the sensors themselves unchanged)."""
    env = env if env is not None else EnvironmentModel()
    dt = 1.0 / rate_hz
    h = min(physics_step_s, dt)
    plant = Plant(PARAMS, env, IdealActuators(-1.5e5, 3e5, 2e6), h, ShipState(0.0, 0.0, psi0, u0, 0.0, 0.0))
    prof = get_profile(profile)
    sens = SensorModel(prof, ORIGIN)
    rng = np.random.default_rng(seed)
    srng = np.random.default_rng(seed + 1000)
    noise = NavNoise.from_profile(prof)
    if noise_scale != 1.0:
        noise = NavNoise(*(getattr(noise, f.name) * noise_scale for f in dataclasses.fields(noise)))
    ekf = NavEkf.from_vessel(VESSEL, noise, dt, **tuning)
    pst = plant.initial(rng)
    sst = sens.initial(srng)
    n = int(round(T / dt)) + 1
    tru, raw, est, d_t, d_e, c_t, c_e = [], [], [], [], [], [], []
    outs, states = [], []
    prev = None
    st = None
    tau = (0.0, 0.0)
    d11, d22 = PARAMS.d11, PARAMS.d22
    for k in range(n):
        t = k * dt
        ship = pst.ship
        if prev is None:
            ax = ay = 0.0
        else:
            ax = (ship.u - prev.u) / dt - ship.r * ship.v
            ay = (ship.v - prev.v) / dt + ship.r * ship.u
        vs = sens.measure(sst, ship, (ax, ay), t, srng)
        have_acc = accel and prev is not None
        z = NavMeasurement(vs.x_m, vs.y_m, vs.psi_rad, vs.u_m_s, vs.v_m_s, vs.r_rad_s,
                           vs.ax_m_s2 if have_acc else None, vs.ay_m_s2 if have_acc else None)
        if meas_fn is not None:
            z = meas_fn(k, t, z, ship)
        if st is None:
            st = ekf.initial(z)
            est.append(st.xs[:6])
            d_e.append((0.0, 0.0, 0.0))
            c_e.append((0.0, 0.0))
            outs.append(None)
        else:
            st, out = ekf.step(st, z, *tau)
            est.append(out.estimate)
            d_e.append(out.disturbance)
            c_e.append(out.current)
            outs.append(out)
        if keep_states:
            states.append(st)
        tru.append(ship)
        raw.append((vs.x_m, vs.y_m, vs.psi_rad, vs.u_m_s, vs.v_m_s, vs.r_rad_s))
        wu, wv, wr = env.paper_forces(t)
        cx, cy = env.current(t)
        c, s = math.cos(ship.psi), math.sin(ship.psi)
        d_t.append((wu + d11 * (cx * c + cy * s), wv + d22 * (-cx * s + cy * c), wr))
        c_t.append((cx, cy))
        m_r = moment(t)
        if t < hold_heading_s:  # a heading hold on the truth: the Munk moment cancelled, psi kept at psi0
            m_r = ((PARAMS.m22 - PARAMS.m11) * ship.u * ship.v + PARAMS.d33 * ship.r
                   - PARAMS.m33 * (0.5 * ssa(ship.psi - psi0) + 1.0 * ship.r))
        tau = (min(max(thrust(t), -1.5e5), 3e5), min(max(m_r, -2e6), 2e6))
        prev = ship
        pst, _ = plant.transition(pst, ActuatorCommand(*tau), dt, rng)
    def A(rows):  # np.array(rows), the same float64 values, without numpy's per-row sequence probing
        return np.fromiter(itertools.chain.from_iterable(rows), float, count=len(rows) * len(rows[0])).reshape(
            len(rows), len(rows[0]))

    t_a = np.arange(n) * dt
    return Run(t_a, A(tru), A(raw), A(est), A(d_t), A(d_e), A(c_t), A(c_e), outs, states,
               np.array([sst.bias_n_m, sst.bias_e_m]), ekf)


def rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def errors(run: Run, which: np.ndarray, t0: float = 30.0) -> np.ndarray:
    e = (which - run.truth)[run.t >= t0]
    e[:, 2] = (e[:, 2] + math.pi) % (2 * math.pi) - math.pi
    return e


# ------------------------------------------------------------------ (1) standalone GNSS
@pytest.fixture(scope="module")
def standalone():
    return simulate("standalone-gnss", T=90.0, seed=3)


def test_standalone_position_within_bias_and_noise_averaged(standalone):
    run = standalone
    e_f, e_m = errors(run, run.est), errors(run, run.raw)
    bias = float(np.hypot(*run.bias))
    pos_f = np.hypot(e_f[:, 0], e_f[:, 1])
    # the bias is unobservable: the estimate carries it; tolerance 0.25 m over its norm
    assert rms(pos_f) <= bias + 0.25, (rms(pos_f), bias)
    # about the bias: the white part (1.5 m per axis, 2.1 m RMS norm) at least 5x down
    about_f = np.hypot(e_f[:, 0] - run.bias[0], e_f[:, 1] - run.bias[1])
    about_m = np.hypot(e_m[:, 0] - run.bias[0], e_m[:, 1] - run.bias[1])
    assert rms(about_f) * 5.0 <= rms(about_m), (rms(about_f), rms(about_m))
    # heading, velocities and yaw rate: smaller than raw (measured ratios 0.12-0.3)
    for i, name in ((2, "psi"), (3, "u"), (4, "v"), (5, "r")):
        assert rms(e_f[:, i]) < 0.5 * rms(e_m[:, i]), name
    # the reported position sigma is honest about the bias: >= its std (1 m)
    assert run.outs[-1].std.x_m >= 1.0 and run.outs[-1].std.y_m >= 1.0
    assert all(not o.alarms for o in run.outs[1:]), "no alarm on clean data"


# ------------------------------------------------------------------ (2) RTK-INS: no cost
def test_rtk_ins_no_worse_than_raw_and_no_lag():
    # unknown to the filter: the harder paper disturbance and a 0.5 m/s current
    env = EnvironmentModel(surge_N=1e5, sway_N=1e2, yaw_Nm=1e6, current_speed_m_s=0.5, current_direction_rad=1.0)
    run = simulate("rtk-ins", T=60.0, seed=1, env=env, moment=lambda t: 6e5 * math.sin(0.1 * t),
                   thrust=lambda t: 2e5 + 1e5 * math.sin(0.2 * t))
    e_f, e_m = errors(run, run.est, 10.0), errors(run, run.raw, 10.0)
    for i in range(6):
        assert rms(e_f[:, i]) <= rms(e_m[:, i]), i
        # no mean error: within a tenth of the raw noise
        assert abs(np.mean(e_f[:, i])) <= 0.1 * rms(e_m[:, i]) + abs(np.mean(e_m[:, i])), i
    # no lag: shifting the estimate against the truth by one or more samples never fits better
    late = run.t >= 10.0
    for i in (2, 3, 5):  # psi, u, r move visibly under this excitation
        est, tru = run.est[late, i], run.truth[late, i]
        fit = {s: rms(est[10 + s: len(est) - 10 + s] - tru[10: len(tru) - 10]) for s in range(-5, 6)}
        assert min(fit, key=fit.get) == 0, (i, fit)


# ------------------------------------------------------------------ (3) current, disturbance
# The autopilot core gives the filter no accelerations: the cases below run without them
# unless they say otherwise.
@pytest.mark.parametrize("profile", ["standalone-gnss", "rtk-ins"])
def test_constant_current_recovered_in_a_turn(profile):
    # 0.5 m/s toward 2.0 rad (from about 295 deg), the ship turning: current only
    env = EnvironmentModel(current_speed_m_s=0.5, current_direction_rad=2.0)
    run = simulate(profile, T=75.0, seed=2, env=env, accel=False, moment=lambda t: 5e5 * math.sin(0.05 * t))
    late = run.t >= 60.0
    err = np.hypot(*(run.cur_est[late] - run.cur_true[late]).T)
    assert err.max() <= 0.02, err.max()  # measured 0.004 (standalone), 0.0015 (rtk-ins)


def test_current_on_a_straight_line_goes_to_the_surge_load_until_the_ship_turns():
    """On a straight line the current's along-track component and the lumped
    surge load act alike (through d11 on u), so only their sum is observable:
    the along-track current is not estimated (it wanders within its prior:
    measured error 0.55 m/s, sigma 0.68 m/s) and the covariance says so,
    while the cross-track component (through d22 on v) and the whole body
    loads are estimated. A turn makes the whole current observable."""
    psi0 = 0.3
    env = EnvironmentModel(current_speed_m_s=0.5, current_direction_rad=psi0 + math.pi / 4)
    run = simulate("rtk-ins", T=75.0, seed=20, env=env, accel=False, psi0=psi0, hold_heading_s=50.0,
                   thrust=lambda t: 2e5, moment=lambda t: 8e5, keep_states=True)
    k = int(round(50.0 / 0.02))
    assert np.ptp(run.truth[:k, 2]) < 0.01  # straight: the heading held within 0.01 rad

    c, s = math.cos(psi0), math.sin(psi0)
    to_body = np.array([[c, s], [-s, c]])
    err = to_body @ (run.cur_est[k] - run.cur_true[k])  # (along, across) track
    sig = np.sqrt(np.diag(to_body @ np.asarray(run.states[k].P)[8:10, 8:10] @ to_body.T))
    assert abs(err[1]) < 0.01, err  # across: 0.35 m/s of it, measured error 4e-5
    assert abs(err[0]) > 0.2, err  # along (truth 0.35 m/s): not observable
    assert sig[0] > 10 * sig[1] and sig[0] > abs(err[0]) / 3, (sig, err)  # ... and the covariance knows it
    # the body loads themselves (what the prediction uses) are right, d_u = m11 a_u + d11 u_c:
    # mean error over the last 5 s within 500 N of the truth's 7.6e3 and 5.2e4 N (measured 9 and
    # 7 N; the surge load's sample noise is 850 N RMS with rtk-ins)
    last = (run.t >= 45.0) & (run.t < 50.0)
    de = np.mean(run.d_est[last, :2] - run.d_true[last, :2], axis=0)
    assert np.all(np.abs(de) < 500.0), de
    # then turning: the sway axis sweeps the current and all of it becomes observable
    late = run.t >= 70.0
    assert np.unwrap(run.truth[:, 2])[-1] - psi0 > 1.0  # turned by more than 1 rad
    err = np.hypot(*(run.cur_est[late] - run.cur_true[late]).T)
    assert err.max() < 0.05, err.max()  # measured 0.002 after turning 2.1 rad


@pytest.mark.parametrize("profile", ["standalone-gnss", "rtk-ins"])
def test_current_step_settles_within_20_s(profile):
    """An instantaneous 0.5 m/s current step (a sway force step of d22 0.48 = 7e4 N):
    the adaptation opens the current channel; with rtk-ins the velocity error
    passes the alarm gate (6 sigma) within 0.15 s, so the velocity group is
    rejected for about a second (56 samples, two alarms) before the filter
    follows; standalone: 3 rejected samples, no alarm. Within 0.1 m/s 20 s
    after the step (measured from 7.8 s on, standalone, and 7.2 s, rtk-ins)."""
    env = SineSurge(t_on=30.0, speed_m_s=0.5, direction_rad=-1.0)
    run = simulate(profile, T=70.0, seed=4, env=env, accel=False)
    after = run.t >= 50.0  # 20 s after the step
    err = np.hypot(*(run.cur_est[after] - run.cur_true[after]).T)
    assert err.max() <= 0.1, err.max()
    # the body sway load: its mean error over each second from 5 s after the step on is within
    # 10 kN of the truth's 7e4 N (measured at most 6.2e3 standalone, 840 rtk-ins)
    k5 = (run.t >= 35.0) & (run.t < 70.0)
    err = (run.d_est[k5, 1] - run.d_true[k5, 1]).reshape(-1, 50).mean(axis=1)
    assert np.abs(err).max() < 1e4, np.abs(err).max()
    assert not any("re-acquired" in a for o in run.outs[1:] for a in o.alarms)


@pytest.mark.parametrize("accel", [True, False])
def test_sinusoidal_surge_disturbance_tracked(accel):
    # 1e5 N, period 31 s (standalone): measured d_u error RMS 3.1e3 N with accelerations (a lag of
    # 0.16 s), 1.1e4 N without (0.6 s): the calm-water density lags it and the adaptation raises
    # it (135-fold with accelerations, to its maximum 1e3-fold without) while the sine lasts
    run = simulate("standalone-gnss", T=60.0, seed=5, env=SineSurge(1e5, 0.2), accel=accel)
    late = run.t >= 30.0
    err = run.d_est[late, 0] - run.d_true[late, 0]
    assert rms(err) < (5e3 if accel else 2e4), rms(err)
    assert rms(err) < 0.25 * rms(run.d_true[late, 0])
    assert max(o.noise_scale.d_u for o in run.outs[1:]) > 10.0  # the adaptation did it


def test_paper_hard_disturbance_tracked_with_accelerations():
    # 1e5 (sin 0.2t + cos 0.5t) N, 1e2 (...) N, 1e6 (...) N m (the harder variant)
    env = EnvironmentModel(surge_N=1e5, sway_N=1e2, yaw_Nm=1e6)
    run = simulate("standalone-gnss", T=60.0, seed=6, env=env)
    late = run.t >= 20.0
    assert rms(run.d_est[late, 0] - run.d_true[late, 0]) < 2e4
    # yaw: observed through r alone (no angular acceleration): half the truth's RMS
    assert rms(run.d_est[late, 2] - run.d_true[late, 2]) < 0.5 * rms(run.d_true[late, 2])
    e_f, e_m = errors(run, run.est, 20.0), errors(run, run.raw, 20.0)
    for i in range(2, 6):
        assert rms(e_f[:, i]) < 0.5 * rms(e_m[:, i]), i


# ------------------------------------------------------------------ (3b) smooth, and still tracking
@pytest.mark.parametrize("profile,r_max,v_max", [("rtk-ins", 3e-5, 3e-4), ("standalone-gnss", 6e-5, 1.5e-3)])
def test_estimate_is_smooth_step_to_step(profile, r_max, v_max):
    """The yaw law turns the estimate's step-to-step change into rudder demand at
    ~1e8 N m per rad/s (r) and ~1.4e7 N m per m/s (v). The RMS of the first
    difference of the estimation error, the paper's disturbance acting, no
    accelerations: rtk-ins below the lead's 3e-5 rad/s and 3e-4 m/s (measured
    3.1e-6 and 9.2e-5), standalone below 6e-5 and 1.5e-3 (measured 1.7e-5,
    5.8e-4); and at least 100x below the raw samples' (measured 150-450x)."""
    env = EnvironmentModel(surge_N=1e4, sway_N=1e2, yaw_Nm=1e3)
    run = simulate(profile, T=60.0, seed=1, env=env, accel=False)
    e_f, e_m = errors(run, run.est, 10.0), errors(run, run.raw, 10.0)
    step = lambda e: rms(np.diff(e))  # noqa: E731
    assert step(e_f[:, 5]) < r_max and step(e_f[:, 4]) < v_max, (step(e_f[:, 5]), step(e_f[:, 4]))
    assert step(e_f[:, 5]) * 100 < step(e_m[:, 5]) and step(e_f[:, 4]) * 100 < step(e_m[:, 4])
    assert all(not o.alarms for o in run.outs[1:])


@pytest.mark.parametrize("profile", ["standalone-gnss", "rtk-ins"])
@pytest.mark.parametrize("load_Nm", [1e3, 1e5, 1e6])
def test_yaw_load_step_tracked(profile, load_Nm):
    """A yaw moment the filter is not told about, switched on at 20 s: the
    calm-water density (3e4 N^2 m^2/s) cannot follow 1e5-1e6 N m quickly, the
    yaw rate's innovations turn biased and the adaptation opens the yaw
    channel. Required: no re-acquisition; no alarm, except one for 1e6 N m
    with rtk-ins (0.016 rad/s^2 takes the yaw-rate error past the alarm gate,
    6 gyro sigmas, before the adaptation has opened the channel: about 0.5 s
    of rejected samples); the mean d_r over 28-32 s within 10 % of the load
    (+ 2 kN m: 1e3 N m is below what the gyro resolves in 10 s); the yaw-rate
    error RMS over the 10 s after the step below the raw gyro's (measured
    ratios 0.02-0.03 for 1e3, 0.35-0.53 for 1e5, 0.85 for 1e6 N m standalone),
    except 1e6 N m with rtk-ins (measured 2.1: the 0.5 s of rejected
    samples); and back to calm: the factor on the yaw densities below 2 at
    40 s, 20 s after the step (measured: from 15-17 s after it on)."""

    class YawStep(SineSurge):
        def paper_forces(self, t):
            return (0.0, 0.0, load_Nm if t >= 20.0 else 0.0)

    run = simulate(profile, T=40.0, seed=21, env=YawStep(), accel=False, moment=lambda t: 0.0)
    alarms = [a for o in run.outs[1:] for a in o.alarms]
    hard = profile == "rtk-ins" and load_Nm == 1e6
    assert len(alarms) <= (1 if hard else 0) and not any("re-acquired" in a for a in alarms), alarms
    late = (run.t >= 28.0) & (run.t < 32.0)
    assert abs(np.mean(run.d_est[late, 2]) - load_Nm) < 0.1 * load_Nm + 2e3, np.mean(run.d_est[late, 2])
    win = (run.t >= 20.0) & (run.t < 30.0)
    ratio = rms(run.est[win, 5] - run.truth[win, 5]) / rms(run.raw[win, 5] - run.truth[win, 5])
    assert ratio < (2.5 if hard else 1.0), ratio
    assert run.outs[-1].noise_scale.d_r < 2.0, run.outs[-1].noise_scale


# ------------------------------------------------------------------ (4) NIS / NEES
def _chi2_interval(dof_total: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided interval of chi-square(dof_total) by the Wilson-Hilferty approximation."""
    from statistics import NormalDist

    zq = NormalDist().inv_cdf(0.5 + p / 2)
    k = dof_total

    def q(zz):
        return k * (1 - 2 / (9 * k) + zz * math.sqrt(2 / (9 * k))) ** 3

    return q(-zq), q(zq)


class RandomWalkEnv:
    """The filter's own load model as the truth: a surge force, a yaw moment
    and an earth-frame current that are random walks with the densities of
    ``tuning`` (Brownian paths sampled every ``h`` s, linear in between)."""

    has_gauss_markov = False

    def __init__(self, tuning: NavTuning, seed: int, T: float, h: float = 0.02):
        rng = np.random.default_rng(seed)
        n = int(round(T / h)) + 2
        sig = np.sqrt(np.array([tuning.q_du_N2_s, tuning.q_dr_N2m2_s, tuning.q_current_m2_s3,
                                tuning.q_current_m2_s3]) * h)
        self.h = h
        self.paths = np.vstack([np.zeros(4), np.cumsum(rng.standard_normal((n - 1, 4)) * sig, axis=0)])
        self._rows = self.paths.tolist()  # plain floats: the same arithmetic, without 4-element arrays
        self._last = (None, None)  # the plant asks for forces and current at the same stage time

    def _at(self, t):
        if t == self._last[0]:
            return self._last[1]
        i = min(int(t / self.h), len(self._rows) - 2)
        f = t / self.h - i
        g = 1.0 - f
        a, b = self._rows[i], self._rows[i + 1]
        p = (a[0] * g + b[0] * f, a[1] * g + b[1] * f, a[2] * g + b[2] * f, a[3] * g + b[3] * f)
        self._last = (t, p)
        return p

    def paper_forces(self, t):
        p = self._at(t)
        return (p[0], 0.0, p[1])

    def current(self, t):
        p = self._at(t)
        return p[2], p[3]

    def gm_initial(self, rng):
        return GaussMarkovState()

    def gm_step(self, st, dt, rng):
        return st


def _monte_carlo(profile: str, seeds, T: float = 12.0, t0: float = 4.0, noise_scale: float = 1.0) -> dict:
    """N = len(seeds) runs of T s (seeds 100 + s, truths 500 + s), from t0 on: the per-step
    N-run mean NIS of
    each group, the per-step mean NEES of (psi, u, v, r) and of the current, and the
    adaptation's largest factor at every step."""
    tn = NavTuning()
    nis = {g: [] for g in ("position", "heading", "velocity", "yaw_rate", "accel")}
    nees, nees_c, lam = [], [], []
    N = len(seeds)
    for seed in seeds:
        env = RandomWalkEnv(tn, 500 + seed, T)
        run = simulate(profile, T=T, seed=100 + seed, physics_step_s=0.02, keep_states=True, env=env,
                       noise_scale=noise_scale)
        keep = np.flatnonzero(run.t >= t0)
        for g in nis:
            nis[g].append([getattr(run.outs[k].nis, g) for k in keep])
        sts = [run.states[k] for k in keep]
        xs = np.array([st.xs for st in sts])
        P = np.array([st.P for st in sts])
        e = xs[:, 2:6] - run.truth[keep, 2:6]
        e[:, 0] = (e[:, 0] + math.pi) % (2 * math.pi) - math.pi
        ne = np.einsum("ki,ki->k", e, np.linalg.solve(P[:, 2:6, 2:6], e[:, :, None])[:, :, 0])
        ec = xs[:, 8:10] - run.cur_true[keep]
        nc = np.einsum("ki,ki->k", ec, np.linalg.solve(P[:, 8:10, 8:10], ec[:, :, None])[:, :, 0])
        lam.extend(max(st.adapt[:3]) for st in sts)
        nees.append(ne)
        nees_c.append(nc)
    return {"N": N, "nis": {g: np.mean(np.array(r), axis=0) for g, r in nis.items()},
            "nees": np.mean(np.array(nees), axis=0), "nees_c": np.mean(np.array(nees_c), axis=0),
            "lam": np.array(lam)}


def _mc_failures(mc: dict) -> list[str]:
    """Every acceptance criterion of the test below that ``mc`` fails (empty: consistent).
    The per-step intervals are chi2(N m) / N at 95 % for the N that ran."""
    N, bad = mc["N"], []
    for g, avg in mc["nis"].items():
        m = 1 if g in ("heading", "yaw_rate") else 2
        lo, hi = _chi2_interval(N * m)
        inside = float(np.mean((avg >= lo / N) & (avg <= hi / N)))
        if inside < 0.85:
            bad.append(f"NIS {g}: {inside:.2f} of the steps inside")
        if abs(np.mean(avg) - m) > 0.2 * m:
            bad.append(f"NIS {g}: grand mean {np.mean(avg):.3f}")
    for key, m, (lo_m, hi_m) in (("nees", 4, (2.0, 4.4)), ("nees_c", 2, (0.5, 2.2))):
        avg = mc[key]
        lo, hi = _chi2_interval(N * m)
        below = float(np.mean(avg <= hi / N))
        if below < 0.95:
            bad.append(f"{key}: {below:.2f} of the steps below the upper bound")
        if not lo_m <= np.mean(avg) <= hi_m:
            bad.append(f"{key}: grand mean {np.mean(avg):.3f}")
    if np.quantile(mc["lam"], 0.99) > 10.0:
        bad.append(f"adaptation: 99 % quantile {np.quantile(mc['lam'], 0.99):.1f}")
    return bad


@pytest.mark.parametrize("profile", ["standalone-gnss", "rtk-ins"])
def test_nis_and_nees_consistent_over_monte_carlo(profile):
    """Bar-Shalom's averaged NIS: over N = 40 seeds, at each time step, the
    mean NIS of a group of dimension m lies in the 95 % interval of
    chi2(N m) / N (m = 2: [1.43, 2.67]; m = 1: [0.61, 1.48]). Required: at
    least 85 % of the steps inside (95 % expected if consistent), and the
    grand mean within 20 % of m.

    NEES against the truth: of (psi, u, v, r), 4 dof (95 % upper bound of the
    40-run mean 4.92): at most 5 % of the steps above it (not overconfident)
    and a grand mean in [2, 4.4]; of the current (2 dof, bound 2.67): the same,
    grand mean in [0.5, 2.2]. The truth's loads and current are random walks
    with the filter's own calm-water densities, so the adaptation should stay
    idle: its factors are at most 10 on 99 % of the steps.

    Why 40 runs of 12 s from 4 s on (not 20 of 8 from 2 as before): with the
    calm-water densities the estimation errors are correlated over seconds, so
    a 20-run mean over 6 s swung between 3.5 and 5.2 from one 2-s window to
    the next, and the first seconds still carry the prior's EKF linearisation
    (the current's 0.7 m/s prior enters d u'/d psi). Measured: NIS grand means
    1.94-2.01 (2 dof) and 0.98-1.01 (1 dof), 93-96 % of the steps inside;
    NEES 3.5 (psi 0.83, u 0.92-1.0, v 0.66-0.77, r 0.98-1.03 each; the
    filter is conservative on v), current NEES 1.26 (standalone) and 1.79
    (rtk-ins); the adaptation's factor 1.0 on 99 % of the steps (max 5.7
    standalone, 16 rtk-ins: false detections under the filter's own model).

    Not fewer runs (measured for issue 11, the intervals recomputed for N): 20
    runs on seeds 0-19 fail the consistent standalone filter (NEES below its
    bound on 0.89 of the steps, grand mean 4.22; seeds 20-39: 2.84). And the
    test fails a mistuned filter (``noise_scale``: every sensor sigma it is
    told x3, x1/3 or x1.5): every NIS criterion of every group, both
    profiles (x1.5: NIS grand means 0.44-0.46 of m)."""
    assert _mc_failures(_monte_carlo(profile, range(40))) == []


# ------------------------------------------------------------------ (5) outliers
def test_position_jump_rejected_then_reacquired_when_it_persists():
    def jumpy(k, t, z, ship):
        if 20.0 <= t < 21.0 or t >= 40.0:  # a 1 s glitch, then a jump that stays (a GNSS reset)
            return z._replace(x=z.x + 30.0)
        return z

    run = simulate("standalone-gnss", T=50.0, seed=7, meas_fn=jumpy)
    glitch = (run.t >= 20.0) & (run.t < 21.0)
    assert all("position" in o.rejected for o, g in zip(run.outs, glitch) if g)
    alarms = [(t, a) for t, o in zip(run.t, run.outs) if o is not None for a in o.alarms]
    assert any(20.0 <= t < 20.05 and "position innovation outlier" in a for t, a in alarms)
    # not fused: the estimate stays within 1 m of where it was (truth + bias)
    err = np.hypot(*(run.est[glitch, :2] - run.truth[glitch, :2] - run.bias).T)
    assert err.max() < 1.0
    # at most one rejection alarm per second per group
    t_pos = [t for t, a in alarms if a.startswith("position innovation")]
    assert all(b - a >= 1.0 - 1e-9 for a, b in zip(t_pos, t_pos[1:]))
    # the persisting jump: re-acquired after reacquire_s = 2 s, with an alarm saying so
    re = [t for t, a in alarms if "re-acquired" in a]
    assert len(re) == 1 and 41.9 <= re[0] <= 42.1, re
    after = run.t >= 43.0
    err = np.hypot(*(run.est[after, :2] - run.truth[after, :2] - run.bias - (30.0, 0.0)).T)
    assert err.max() < 2.0


def test_jump_counters_and_state_counters():
    def jumpy(k, t, z, ship):
        return z._replace(x=z.x + 30.0) if 5.0 <= t < 5.5 else z

    run = simulate("standalone-gnss", T=8.0, seed=8, meas_fn=jumpy, keep_states=True)
    cnt = run.states[-1].counters()["position"]
    assert cnt == {"rejections": 25, "reacquisitions": 0, "freezes": 0}


@pytest.mark.parametrize("profile", ["standalone-gnss", "rtk-ins"])
def test_five_sigma_step_offset_is_alarmed(profile):
    sig = get_profile(profile).pos_sigma_m

    def offset(k, t, z, ship):
        return z._replace(y=z.y + 5.0 * sig) if t >= 15.0 else z

    run = simulate(profile, T=20.0, seed=9, meas_fn=offset)
    first = next(t for t, o in zip(run.t, run.outs) if o is not None and o.alarms)
    assert 15.0 <= first <= 15.5, first


@pytest.mark.parametrize("gnss_every", [1, 5])
def test_slow_drag_off_is_alarmed_by_the_drift_monitor(gnss_every):
    # 0.1 m/s drag-off of standalone GNSS (no single sample is an outlier), GNSS at 50 or 10 Hz
    def drag(k, t, z, ship):
        if k % gnss_every:
            return z._replace(x=None, y=None)
        return z._replace(x=z.x + 0.1 * (t - 20.0)) if t >= 20.0 else z

    run = simulate("standalone-gnss", T=45.0, seed=10, meas_fn=drag)
    al = [(t, a) for t, o in zip(run.t, run.outs) if o is not None for a in o.alarms]
    assert al and al[0][0] >= 20.0 and "biased" in al[0][1] and al[0][0] <= 40.0, al[:2]


@pytest.mark.parametrize("profile", ["standalone-gnss", "rtk-ins"])
def test_frozen_heading_detected_within_one_second(profile):
    held = {}

    def freeze(k, t, z, ship):
        if 20.0 <= t < 30.0:
            held.setdefault("psi", z.psi)
            return z._replace(psi=held["psi"])
        return z

    # turning at about 0.05 rad/s (4e5 N m against d33 = 8e6)
    run = simulate(profile, T=35.0, seed=11, meas_fn=freeze, moment=lambda t: 4e5)
    frozen_at = [t for t, o in zip(run.t, run.outs) if o is not None for a in o.alarms if "heading frozen" in a]
    assert len(frozen_at) == 1 and 20.0 < frozen_at[0] <= 21.0, frozen_at
    during = (run.t > frozen_at[0]) & (run.t < 30.0)
    assert all("heading" in o.frozen for o, d in zip(run.outs, during) if d)
    # the estimate coasts on the yaw rate: within 5 heading sigmas of the truth throughout
    e = np.abs([ssa(a) for a in run.est[during, 2] - run.truth[during, 2]])
    assert e.max() < 5 * max(get_profile(profile).heading_sigma_rad, 1e-3)
    resumed = [t for t, o in zip(run.t, run.outs) if o is not None for a in o.alarms if "fused again" in a]
    assert resumed and abs(resumed[0] - 30.0) < 0.05
    assert not any("re-acquired" in a for o in run.outs if o is not None for a in o.alarms)


def test_six_measurement_fast_path_agrees_with_the_general_split():
    # the fast path tests finiteness on the sum: a sum that overflows must still give the values
    big = NavMeasurement(1e308, 1e308, 0.1, 5.0, 0.2, 0.01)
    assert nf._split(big) == [(1e308, 1e308), (0.1,), (5.0, 0.2), (0.01,), None, None]
    bad = NavMeasurement(1.0, 2.0, 0.1, math.inf, 0.2, 0.01)
    assert nf._split(bad)[2] is nf._NONFINITE and nf._split(bad)[0] == (1.0, 2.0)
    assert nf._split(Measured(1, 2, 0.1, 5, 0.2, 0.01)) == [(1.0, 2.0), (0.1,), (5.0, 0.2), (0.01,), None, None]


def test_non_finite_sample_is_ignored_with_an_alarm():
    def nan_at(k, t, z, ship):
        return z._replace(u=math.nan, v=0.0) if k == 100 else z

    run = simulate("standalone-gnss", T=3.0, seed=12, meas_fn=nan_at)
    o = run.outs[100]
    assert any("velocity: non-finite" in a for a in o.alarms)
    assert math.isnan(o.nis.velocity) and all(math.isfinite(x) for x in o.estimate)


# ------------------------------------------------------------------ (6) heading wrap
@pytest.mark.parametrize("profile", ["standalone-gnss", "rtk-ins"])
def test_heading_wrap_through_south_gives_no_spike(profile):
    # psi from 2.6 rad turning at ~0.05 rad/s: through +-pi near t = 11 s
    run = simulate(profile, T=30.0, seed=13, psi0=2.6, moment=lambda t: 4e5)
    assert (np.diff(np.unwrap(run.truth[:, 2])) > 0).all() and np.ptp(np.unwrap(run.truth[:, 2])) > math.pi - 2.6
    e = np.abs([ssa(a) for a in run.est[50:, 2] - run.truth[50:, 2]])
    sig = get_profile(profile).heading_sigma_rad
    assert e.max() < 5 * sig, e.max()
    assert (np.abs(run.est[:, 2]) <= math.pi).all()
    r_err = np.abs(run.est[50:, 5] - run.truth[50:, 5])
    assert r_err.max() < 5 * get_profile(profile).yaw_rate_sigma_rad_s
    assert max(o.nis.heading for o in run.outs[1:]) < chi2_gate(0.9999, 1)
    assert not any(o.alarms for o in run.outs[1:])


# ------------------------------------------------------------------ (7) P stays SPD
def test_covariance_symmetric_positive_definite_over_ten_minutes():
    """10 min at 50 Hz (30 000 steps) with every group but GNSS velocity, a
    turning ship and the harder disturbance. The truth by the plant's own RK4
    (rk4_step, one step per sample), the sensor noise pre-drawn with the
    standalone-GNSS sigmas (SensorModel's geodesy would triple the cost).
    Checked every 50 steps: the correlation matrix symmetric to 1e-12, its
    smallest eigenvalue > 0, and the sigmas bounded."""
    prof = get_profile("standalone-gnss")
    dt, n = 0.02, 30_000
    ekf = NavEkf.from_vessel(VESSEL, NavNoise.from_profile(prof), dt)
    env = EnvironmentModel(surge_N=1e5, sway_N=1e2, yaw_Nm=1e6)
    rng = np.random.default_rng(14)
    sig = np.array([prof.pos_sigma_m] * 2 + [prof.heading_sigma_rad, prof.vel_sigma_m_s, prof.vel_sigma_m_s,
                                             prof.yaw_rate_sigma_rad_s] + [prof.accel_sigma_m_s2] * 2)
    noise = (rng.standard_normal((n, 8)) * sig).tolist()
    ship = ShipState(0.0, 0.0, 0.3, 8.0, 0.0, 0.0)
    st = ekf.initial(NavMeasurement(*ship))
    worst_asym, worst_eig, stds = 0.0, math.inf, []
    tau = (2e5, 0.0)
    for k in range(1, n + 1):
        t0 = (k - 1) * dt
        w0 = env.paper_forces(t0)
        prev = ship

        def loads(h, t0=t0, w0=w0):
            wu, wv, wr = env.paper_forces(t0 + h) if h else w0
            return Loads(tau[0], tau[1], 0.0, wu, wv, wr, 0.0, 0.0)

        ship = rk4_step(PARAMS, ship, dt, loads)
        w = noise[k - 1]
        ax = (ship.u - prev.u) / dt - ship.r * ship.v + w[6]
        ay = (ship.v - prev.v) / dt + ship.r * ship.u + w[7]
        z = NavMeasurement(ship.x + w[0], ship.y + w[1], ssa(ship.psi + w[2]), ship.u + w[3], ship.v + w[4],
                           ship.r + w[5], ax, ay)
        st, out = ekf.step(st, z, *tau)
        assert not out.alarms, (k, out.alarms)
        tau = (2e5 + 5e4 * math.sin(0.05 * k * dt), 8e5 * math.sin(0.02 * k * dt))
        if k % 50 == 0:
            P = np.asarray(st.P)
            d = np.sqrt(np.diag(P))
            C = P / np.outer(d, d)  # the correlation matrix: scale-free
            worst_asym = max(worst_asym, float(np.abs(C - C.T).max()))
            worst_eig = min(worst_eig, float(np.linalg.eigvalsh(0.5 * (C + C.T)).min()))
        if k >= 3000 and k % 50 == 0:
            stds.append(out.std)
    assert worst_asym < 1e-12, worst_asym
    assert worst_eig > 0.0, worst_eig
    # bounded, no trend: the median sigma over minutes 5-10 equals that over minutes 1-5 within
    # 15 % (measured within 9 %), and every sigma stays within 20x of its median (measured 0.11-8.7:
    # the load-noise adaptation moves the load and current sigmas with the disturbance, so one
    # sample is not compared with another)
    stds = np.array(stds)
    half = len(stds) // 2
    ratio = np.median(stds[half:], axis=0) / np.median(stds[:half], axis=0)
    assert np.all(np.abs(ratio - 1.0) < 0.15), ratio
    spread = stds / np.median(stds, axis=0)
    assert spread.max() < 20.0 and spread.min() > 0.05, (spread.max(axis=0), spread.min(axis=0))
    assert abs(ssa(st.xs[2] - ship.psi)) < 0.01 and math.hypot(st.xs[0] - ship.x, st.xs[1] - ship.y) < 1.0


# ------------------------------------------------------------------ (8) bad tuning
NOISE = NavNoise.from_profile(get_profile("standalone-gnss"))


@pytest.mark.parametrize(
    "field,value",
    [
        ("q_u_m2_s3", 0.0), ("q_v_m2_s3", -1.0), ("q_r_rad2_s3", math.nan), ("q_pos_m2_s", -1e-3),
        ("q_du_N2_s", math.inf), ("q_current_m2_s3", -1.0), ("q_dr_N2m2_s", "a lot"), ("d_u0_sigma_N", -1.0),
        ("current0_sigma_m_s", -0.1), ("q_du_max_N2_s", 1e6), ("q_current_max_m2_s3", 1e-8),
        ("q_dr_max_N2m2_s", math.nan), ("adapt_window_s", 0.0), ("adapt_probability", 1.0),
        ("adapt_rise_s", -1.0), ("adapt_decay_s", math.inf),
        ("vel0_sigma_m_s", 0.0), ("gate_probability", 1.0), ("gate_probability", 0.0),
        ("alarm_probability", 0.5), ("alarm_consecutive", 0), ("reacquire_s", 0.0),
        ("reacquire_sigma_factor", 0.5), ("frozen_s", -0.5), ("frozen_sigmas", 0.0),
        ("alarm_interval_s", math.nan), ("drift_window_s", -1.0),
        ("gnss_vel_sigma_m_s", 0.0), ("no_such_gain", 1.0), ("q_dv_N2_s", 1e6), ("current_tc_s", 5.0),
    ],
)
def test_bad_tuning_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"^filter\.{field}: "):
        NavEkf.from_vessel(VESSEL, NOISE, 0.02, **{field: value})


@pytest.mark.parametrize("field", ["pos_sigma_m", "pos_bias_m", "vel_sigma_m_s", "heading_sigma_rad",
                                   "yaw_rate_sigma_rad_s", "accel_sigma_m_s2"])
@pytest.mark.parametrize("value", [-1.0, math.nan, math.inf])
def test_bad_noise_names_the_field(field, value):
    vals = {f: 0.1 for f in ("pos_sigma_m", "pos_bias_m", "vel_sigma_m_s", "heading_sigma_rad",
                             "yaw_rate_sigma_rad_s", "accel_sigma_m_s2")}
    vals[field] = value
    with pytest.raises(ValueError, match=rf"^filter\.{field}: "):
        NavNoise(**vals)


def test_bad_model_and_rate_name_the_field():
    with pytest.raises(ValueError, match=r"^filter\.dt_s: 2\.0: must be < 1\.21 s \(m22_kg/d22_kg_s\)"):
        NavEkf.from_vessel(VESSEL, NOISE, 2.0)
    with pytest.raises(ValueError, match=r"^filter\.dt_s: "):
        NavEkf.from_vessel(VESSEL, NOISE, 0.0)
    with pytest.raises(ValueError, match=r"^filter\.d22_kg_s: "):
        NavEkf(1.2e5, 1.779e5, 6.36e7, 2.15e4, -1.0, 8.02e6, NOISE, 0.02)
    with pytest.raises(ValueError, match=r"^filter\.m11_kg: missing"):
        NavEkf.from_vessel(object(), NOISE, 0.02)
    with pytest.raises(ValueError, match=r"^filter\.pos_bias_m: missing"):
        NavNoise.from_profile(type("P", (), {"pos_sigma_m": 1.0})())


def test_zero_sigmas_of_the_none_profile_work():
    run = simulate("none", T=30.0, seed=15)
    e = errors(run, run.est, 5.0)
    assert np.abs(e[:, :2]).max() < 0.02 and np.abs(e[:, 2:]).max() < 1e-3
    assert not any(o.alarms for o in run.outs[1:])


# ------------------------------------------------------------------ (9) missing groups, rates
def test_position_at_10_hz_rest_at_50_hz():
    def gnss_10hz(k, t, z, ship):
        return z if k % 5 == 0 else z._replace(x=None, y=None)

    run = simulate("standalone-gnss", T=60.0, seed=16, meas_fn=gnss_10hz)
    e_f, e_m = errors(run, run.est, 20.0), errors(run, run.raw, 20.0)
    about_f = np.hypot(e_f[:, 0] - run.bias[0], e_f[:, 1] - run.bias[1])
    about_m = np.hypot(e_m[:, 0] - run.bias[0], e_m[:, 1] - run.bias[1])
    assert rms(about_f) * 5.0 <= rms(about_m)
    assert all(math.isnan(o.nis.position) for o, k in zip(run.outs[1:], range(1, 10**9)) if k % 5)
    for i in range(2, 6):
        assert rms(e_f[:, i]) < 0.5 * rms(e_m[:, i])


def test_gnss_outage_dead_reckons():
    def outage(k, t, z, ship):
        return z._replace(x=None, y=None) if 30.0 <= t < 40.0 else z

    run = simulate("standalone-gnss", T=41.0, seed=17, meas_fn=outage)
    during = (run.t >= 30.0) & (run.t < 40.0)
    err = np.hypot(*(run.est[during, :2] - run.truth[during, :2] - run.bias).T)
    assert err.max() < 1.5, err.max()  # INS velocity (0.1 m/s) integrated for 10 s
    std = [o.std.x_m for o, d in zip(run.outs, during) if d]
    assert std[-1] > std[0]  # the uncertainty grows while coasting
    assert not any(o.alarms for o in run.outs[1:])


@pytest.mark.parametrize("rate_hz", [10.0, 100.0])
def test_other_rates(rate_hz):
    run = simulate("standalone-gnss", T=40.0, seed=18, rate_hz=rate_hz)
    e_f, e_m = errors(run, run.est, 15.0), errors(run, run.raw, 15.0)
    about_f = np.hypot(e_f[:, 0] - run.bias[0], e_f[:, 1] - run.bias[1])
    about_m = np.hypot(e_m[:, 0] - run.bias[0], e_m[:, 1] - run.bias[1])
    assert rms(about_f) * 5.0 <= rms(about_m)
    for i in range(2, 6):
        assert rms(e_f[:, i]) < 0.7 * rms(e_m[:, i]), i
    assert not any(o.alarms for o in run.outs[1:])


def test_partial_pair_and_bad_first_sample():
    ekf = NavEkf.from_vessel(VESSEL, NOISE, 0.02)
    st = ekf.initial(NavMeasurement(0.0, 0.0, 0.1, 5.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"^meas\.ay: None while meas\.ax is given"):
        ekf.step(st, NavMeasurement(0.0, 0.0, 0.1, 5.0, 0.0, 0.0, ax=0.1), 0.0, 0.0)
    with pytest.raises(ValueError, match=r"^initial: "):
        ekf.initial(NavMeasurement(psi=0.1))
    with pytest.raises(ValueError, match=r"^step: tau_u_N"):
        ekf.step(st, NavMeasurement(), math.nan, 0.0)
    # nothing measured: a pure prediction, the uncertainty grows
    st2, out = ekf.step(st, NavMeasurement(), 0.0, 0.0)
    assert out.std.x_m > math.sqrt(st.P[0, 0] + 1.0) - 1e-12 and not out.rejected


def test_gnss_velocity_alone_gives_body_velocity():
    def vn_ve(k, t, z, ship):
        c, s = math.cos(ship.psi), math.sin(ship.psi)
        return z._replace(u=None, v=None, vn=ship.u * c - ship.v * s, ve=ship.u * s + ship.v * c)

    run = simulate("rtk-ins", T=20.0, seed=19, meas_fn=vn_ve)
    e = errors(run, run.est, 5.0)
    assert rms(e[:, 3]) < 0.01 and rms(e[:, 4]) < 0.01


# ------------------------------------------------------------------ (10) purity
def test_state_passed_in_is_not_mutated():
    ekf = NavEkf.from_vessel(VESSEL, NOISE, 0.02)
    st = ekf.initial(NavMeasurement(1.0, 2.0, 0.3, 5.0, 0.1, 0.01))
    z = NavMeasurement(1.1, 2.1, 0.31, 5.1, 0.1, 0.01, 0.01, 0.0)
    for _ in range(3):
        st, _ = ekf.step(st, z._replace(x=z.x + 50.0 * _), 2e5, 1e5)  # includes a rejected sample
    before = copy.deepcopy(st)
    P_before = np.array(st.P)
    new, out = ekf.step(st, z, 2e5, 1e5)
    assert st.xs == before.xs and st.k == before.k and st.monitors == before.monitors
    assert st.lasts == before.lasts and st.drift == before.drift and st.adapt == before.adapt
    assert np.array_equal(np.asarray(st.P), P_before)
    assert new.P is not st.P and not new.P.flags.writeable
    with pytest.raises(ValueError):
        st.P[0, 0] = 1.0
    # the same state stepped twice gives the same answer (no hidden state in the filter)
    again, out2 = ekf.step(st, z, 2e5, 1e5)
    assert again.xs == new.xs and out2 == out


def test_predict_ahead_gives_the_same_bits_and_is_used_once():
    """The prior computed ahead (lockstep: while the vessel computes) is the step's
    own, to the bit, over noise, a rejected jump and adapting process noise; it
    is used only by a step of that very state and inputs, and only once."""
    ekf = NavEkf.from_vessel(VESSEL, NOISE, 0.02)
    rng = np.random.default_rng(3)
    z0 = NavMeasurement(1.0, 2.0, 0.3, 5.0, 0.1, 0.01, 0.01, 0.0)
    a = b = ekf.initial(z0)
    calls = []
    real = ekf._predict
    object.__setattr__(ekf, "_predict", lambda *args: calls.append(1) or real(*args))
    for k in range(300):
        n = rng.normal(size=6) * (0.5 if 100 <= k < 120 else 0.05)  # a noisy spell: the noise adapts
        z = z0._replace(x=1.0 + 0.1 * k + n[0] + (40.0 if k == 200 else 0.0), y=2.0 + n[1], psi=0.3 + 0.1 * n[2],
                        u=5.0 + n[3], v=0.1 + 0.1 * n[4], r=0.01 + 0.01 * n[5])  # fmt: skip
        tau = (2e5 + 1e3 * k, 1e5 * math.sin(0.1 * k))
        a, out_a = ekf.step(a, z, *tau)
        ekf.predict_ahead(b, *tau)
        before = len(calls)
        b, out_b = ekf.step(b, z, *tau)
        assert len(calls) == before  # the step used the prior made ahead
        assert a.xs == b.xs and np.array_equal(a.P, b.P) and repr(out_a) == repr(out_b)
        assert a.adapt == b.adapt and a.monitors == b.monitors
    assert max(a.adapt[:3]) > 1.0  # the noisy spell did scale the process noise
    def predicts(st, *tau):
        before = len(calls)
        ekf.step(st, z, *tau)
        return len(calls) - before

    ekf.predict_ahead(b, 1.0, 2.0)
    assert predicts(b, 2e5, 1e5) == 1  # other inputs: not this prior
    ekf.predict_ahead(a, 2e5, 1e5)
    assert predicts(b, 2e5, 1e5) == 1  # another state (equal, not the same object): computed afresh
    assert predicts(a, 2e5, 1e5) == 1  # and the prior was dropped by that step
    ekf.predict_ahead(a, 2e5, 1e5)
    assert predicts(a, 2e5, 1e5) == 0 and predicts(a, 2e5, 1e5) == 1  # used once
    ekf.predict_ahead(a, math.nan, 0.0)  # the step raises on it, as without
    with pytest.raises(ValueError):
        ekf.step(a, z, math.nan, 0.0)


def test_public_solver_gives_the_same_answer(monkeypatch):
    z = NavMeasurement(1.1, 2.1, 0.31, 5.1, 0.1, 0.01, 0.01, 0.0)
    ekf = NavEkf.from_vessel(VESSEL, NOISE, 0.02)
    st0 = ekf.initial(z)
    a, _ = ekf.step(st0, z, 2e5, 1e5)
    monkeypatch.setattr(nf, "_solve", np.linalg.solve)
    b, _ = ekf.step(st0, z, 2e5, 1e5)
    np.testing.assert_allclose(a.xs, b.xs, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-10, atol=1e-18)


def test_api_output_fields_and_units():
    ekf = NavEkf.from_vessel(PARAMS, NOISE, 0.02)  # ShipParams spelling works too
    st = ekf.initial(NavMeasurement(1.0, 2.0, 0.3, 5.0, 0.1, 0.01))
    st, out = ekf.step(st, NavMeasurement(1.1, 2.1, 0.3, 5.0, 0.1, 0.01), 2e5, 1e5)
    assert isinstance(out.estimate, Measured)
    assert out.disturbance._fields == ("d_u_N", "d_v_N", "d_r_Nm")
    assert out.current._fields == ("north_m_s", "east_m_s")
    assert out.nis._fields == GROUPS and out.innovation._fields == GROUPS
    assert out.innovation.accel is None and math.isnan(out.nis.accel)
    assert out.std._fields[:6] == ("x_m", "y_m", "psi_rad", "u_m_s", "v_m_s", "r_rad_s")
    assert abs(out.t_s - 0.02) < 1e-15
    assert out.std._fields[6:] == ("d_u_N", "d_r_Nm", "c_n_m_s", "c_e_m_s")
    assert out.lumped._fields == ("d_u_N", "d_r_Nm") and out.noise_scale._fields == ("d_u", "current", "d_r")
    P = ekf.covariance_si(st)
    assert P.shape == (10, 10)
    assert P[6, 6] == pytest.approx(out.std.d_u_N ** 2) and P[0, 0] == pytest.approx(out.std.x_m ** 2)
    assert P[7, 7] == pytest.approx(out.std.d_r_Nm ** 2) and P[8, 8] == pytest.approx(out.std.c_n_m_s ** 2)
    assert isinstance(ekf.tuning, NavTuning)
    # the whole body load is the lumped load plus the current through the damping, as the plant has it
    st = st._replace(xs=st.xs[:6] + (0.05, 1e-4, 0.3, -0.4))
    st, out = ekf.step(st, NavMeasurement(), 0.0, 0.0)  # nothing measured: the state as predicted
    x, y, q, u, v, r, au, ar, cn, ce = st.xs
    uc, vc = cn * math.cos(q) + ce * math.sin(q), -cn * math.sin(q) + ce * math.cos(q)
    assert out.current == (cn, ce) and out.lumped == pytest.approx((au * PARAMS.m11, ar * PARAMS.m33))
    assert out.disturbance == pytest.approx((au * PARAMS.m11 + PARAMS.d11 * uc, PARAMS.d22 * vc, ar * PARAMS.m33))


# ------------------------------------------------------------------ the model and its Jacobian
def _f_reference(xs, tau_u, tau_r):
    """The filter's continuous model written independently: the plant's own
    ``derivatives`` with the lumped loads as body forces and the current as the
    plant's current (damping on the velocity through the water), then 0 for
    the four random walks. a_u in m/s^2, a_r in rad/s^2."""
    x, y, q, u, v, r, au, ar, cn, ce = xs
    d = derivatives(PARAMS, (x, y, q, u, v, r), Loads(tau_u, tau_r, 0.0, au * PARAMS.m11, 0.0, ar * PARAMS.m33, cn, ce))
    return np.array([*d, 0.0, 0.0, 0.0, 0.0])


STATES_10 = [
    (10.0, -5.0, 0.3, 8.0, 0.2, 0.03, 0.1, 1e-3, 0.4, -0.3),
    (0.0, 0.0, -3.0, 2.0, -0.5, -0.1, -0.2, -5e-3, -0.7, 0.2),
    (-50.0, 20.0, 3.1, 10.0, 0.0, 0.08, 0.0, 0.0, 0.0, 1.0),
]


@pytest.mark.parametrize("xs", STATES_10)
def test_jacobian_is_the_derivative_of_the_model(xs):
    ekf = NavEkf.from_vessel(VESSEL, NOISE, 0.02)
    A = (ekf._transition(xs) - np.eye(10)) / 0.02
    A_num = np.zeros((10, 10))
    for j in range(10):
        h = 1e-6 * max(1.0, abs(xs[j]))
        xp, xm = list(xs), list(xs)
        xp[j] += h
        xm[j] -= h
        A_num[:, j] = (_f_reference(xp, 2e5, 1e5) - _f_reference(xm, 2e5, 1e5)) / (2 * h)
    np.testing.assert_allclose(A, A_num, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("xs", STATES_10)
def test_accel_jacobian_rows_are_the_derivative_of_h(xs):
    """The accel group's H rows against central differences of h (ax = u' - r v,
    ay = v' + r u of the same model), to 1e-6 relative."""
    ekf = NavEkf.from_vessel(VESSEL, NOISE, 0.02)
    H = np.zeros((2, 10))
    for j, entries in enumerate(ekf._dense_rows(nf._ACC, xs)):
        for col, val in entries:
            H[j, col] = val
    H_num = np.zeros((2, 10))
    for j in range(10):
        h = 1e-6 * max(1.0, abs(xs[j]))
        xp, xm = list(xs), list(xs)
        xp[j] += h
        xm[j] -= h
        H_num[:, j] = (np.array(ekf._h(nf._ACC, xp, 2e5)) - np.array(ekf._h(nf._ACC, xm, 2e5))) / (2 * h)
    np.testing.assert_allclose(H, H_num, rtol=1e-6, atol=1e-9)
    # and h itself is the model's u' - r v, v' + r u
    f = _f_reference(xs, 2e5, 0.0)
    np.testing.assert_allclose(ekf._h(nf._ACC, xs, 2e5), (f[3] - xs[5] * xs[4], f[4] + xs[5] * xs[3]), rtol=1e-12)


@pytest.mark.parametrize("xs", STATES_10)
@pytest.mark.parametrize("dt", [0.01, 0.02, 0.1])
def test_mean_prediction_agrees_with_the_plant_rk4(xs, dt):
    """One RK2 step of the filter against one RK4 step of the plant with the
    lumped loads applied as constant body loads and the current state as the
    plant's current: local error O(dt^3)."""
    ekf = NavEkf.from_vessel(VESSEL, NOISE, dt)
    tau_u, tau_r = 2e5, 1e5
    got = np.array(ekf._predict_mean(xs, tau_u, tau_r)[:6])
    x, y, q, u, v, r, au, ar, cn, ce = xs
    loads = Loads(tau_u, tau_r, 0.0, au * PARAMS.m11, 0.0, ar * PARAMS.m33, cn, ce)
    ref = np.array(rk4_step(PARAMS, ShipState(x, y, q, u, v, r), dt, lambda _: loads))
    d = got - ref
    d[2] = ssa(d[2])
    # tolerance: 1 mm, 1e-5 rad, 3e-4 m/s, 1e-5 rad/s at dt = 0.1 s, scaled by (dt / 0.1)^3 (a 1 m/s
    # cross current is 0.83 m/s^2 of sway acceleration: measured 1.8e-4 m/s for the third state)
    tol = np.array([1e-3, 1e-3, 1e-5, 3e-4, 3e-4, 1e-5]) * (dt / 0.1) ** 3
    assert np.all(np.abs(d) <= tol), d / tol
