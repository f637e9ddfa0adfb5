"""The complementary state filter: averages GNSS noise, no lag at constant velocity."""

import math

import numpy as np

from autopilot.controller import Measured
from autopilot.estimator import ComplementaryFilter


def _truth(t):
    # constant velocity along psi = 0.3 rad at 10 m/s
    psi = 0.3
    return Measured(10 * t * math.cos(psi), 10 * t * math.sin(psi), psi, 10.0, 0.0, 0.0)


def test_constant_velocity_tracked_without_lag_and_noise_averaged():
    f = ComplementaryFilter(pos_tc_s=5.0, vel_tc_s=0.3)
    rng = np.random.default_rng(0)
    dt = 0.02
    st = f.initial(_truth(0.0))
    errs_f, errs_m = [], []
    for k in range(1, 5000):
        tr = _truth(k * dt)
        n = rng.normal(0, [1.5, 1.5, 0.0087, 0.1, 0.1, 0.005])
        m = Measured(*(a + b for a, b in zip(tr, n)))
        st = f.step(st, m, dt)
        if k > 1000:
            errs_f.append(math.hypot(st.x - tr.x, st.y - tr.y))
            errs_m.append(math.hypot(m.x - tr.x, m.y - tr.y))
    # white noise averaged over ~pos_tc: sigma * sqrt(dt / (2 tc)) per axis ~ 0.07 m;
    # the measurement error is ~1.9 m mean. Demand a tenfold reduction and no bias.
    assert np.mean(errs_f) < 0.1 * np.mean(errs_m)
    assert np.mean(errs_f) < 0.2
    assert abs(st.u - 10.0) < 0.05 and abs(st.psi - 0.3) < 0.01


def test_noise_free_input_passes_unchanged_at_constant_velocity():
    f = ComplementaryFilter()
    st = f.initial(_truth(0.0))
    for k in range(1, 500):
        st = f.step(st, _truth(k * 0.02), 0.02)
    tr = _truth(499 * 0.02)
    assert math.hypot(st.x - tr.x, st.y - tr.y) < 1e-9
