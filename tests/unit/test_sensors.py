"""Sensor model: geodesy, noise profiles, determinism, statistics, validation."""

import math

import numpy as np
import pytest

from plant_emulator.model import ShipState
from plant_emulator.sensors import (
    PROFILES,
    Origin,
    SensorModel,
    SensorProfile,
    geodetic_to_ned,
    get_profile,
    ned_to_geodetic,
)
from shipbase.angles import ssa

ORIGINS = [Origin(0.0, 0.0, 0.0), Origin(45.0, 10.0, 5.0), Origin(60.0, -5.0, 0.0), Origin(-33.9, 151.2, 0.0)]
SHIP = ShipState(x=120.0, y=-45.0, psi=3.0, u=2.0, v=-0.3, r=0.05)
ACC = (0.1, -0.02)


@pytest.mark.parametrize("origin", ORIGINS)
def test_ned_geodetic_round_trip(origin):
    for n in (-20_000.0, -1234.5, 0.0, 777.0, 20_000.0):
        for e in (-20_000.0, 0.0, 3456.7, 20_000.0):
            lat, lon, alt = ned_to_geodetic(origin, n, e)
            n2, e2, d2 = geodetic_to_ned(origin, lat, lon, alt)
            assert abs(n2 - n) < 1e-6 and abs(e2 - e) < 1e-6 and abs(d2) < 1e-6


def test_one_km_north_of_equator():
    lat, lon, _ = ned_to_geodetic(Origin(0.0, 0.0, 0.0), 1000.0, 0.0)
    # WGS-84 meridian degree at the equator is 110 574 m
    assert abs(lat - 1000.0 / 110574.0) < 1e-4
    assert abs(lon) < 1e-12


def test_none_profile_reproduces_truth():
    origin = Origin(60.0, 5.0, 0.0)
    m = SensorModel(get_profile("none"), origin)
    rng = np.random.default_rng(1)
    s = m.initial(rng)
    out = m.measure(s, SHIP, ACC, 1.234567, rng)
    assert out.time_usec == 1_234_567
    assert (out.x_m, out.y_m) == (SHIP.x, SHIP.y)
    n, e, d = geodetic_to_ned(origin, out.lat_deg, out.lon_deg, out.alt_m)
    assert abs(n - SHIP.x) < 1e-6 and abs(e - SHIP.y) < 1e-6 and abs(d) < 1e-6
    assert out.psi_rad == SHIP.psi
    assert (out.u_m_s, out.v_m_s, out.r_rad_s) == (SHIP.u, SHIP.v, SHIP.r)
    assert (out.ax_m_s2, out.ay_m_s2) == ACC
    assert out.fix_type == 3 and out.h_acc_m == 0.0


@pytest.mark.parametrize("name", ["rtk-ins", "standalone-gnss"])
def test_noise_is_the_sigmas_times_the_generators_normals_to_the_bit(name):
    """Each output is truth + sigma * the generator's next normal, in field order."""
    prof = get_profile(name)
    m = SensorModel(prof, ORIGINS[0])
    rng, ref = np.random.default_rng(5), np.random.default_rng(5)
    s = m.initial(rng)
    assert m.initial(ref) == s
    sig = np.array([prof.pos_sigma_m, prof.pos_sigma_m, prof.heading_sigma_rad, prof.vel_sigma_m_s,
                    prof.vel_sigma_m_s, prof.yaw_rate_sigma_rad_s, prof.accel_sigma_m_s2, prof.accel_sigma_m_s2])  # fmt: skip
    for k in range(200):
        out = m.measure(s, SHIP, ACC, 0.02 * k, rng)
        w = (ref.standard_normal(8) * sig).tolist()
        assert (out.x_m, out.y_m) == (SHIP.x + s.bias_n_m + w[0], SHIP.y + s.bias_e_m + w[1])
        assert out.psi_rad == ssa(SHIP.psi + w[2])
        assert (out.u_m_s, out.v_m_s, out.r_rad_s) == (SHIP.u + w[3], SHIP.v + w[4], SHIP.r + w[5])
        assert (out.ax_m_s2, out.ay_m_s2) == (ACC[0] + w[6], ACC[1] + w[7])
        assert (out.time_usec, out.fix_type, out.h_acc_m) == (round(0.02 * k * 1e6), prof.fix_type, prof.h_acc_m)


def test_heading_wrapped():
    m = SensorModel(get_profile("none"), ORIGINS[0])
    rng = np.random.default_rng(0)
    out = m.measure(m.initial(rng), SHIP._replace(psi=3 * math.pi), ACC, 0.0, rng)
    assert -math.pi <= out.psi_rad < math.pi
    assert out.psi_rad == pytest.approx(-math.pi)


def test_fix_types():
    assert get_profile("rtk-ins").fix_type == 6
    assert get_profile("standalone-gnss").fix_type == 3


@pytest.mark.parametrize("name", ["rtk-ins", "standalone-gnss"])
def test_seeded_determinism(name):
    def run(seed):
        m = SensorModel(get_profile(name), ORIGINS[1])
        rng = np.random.default_rng(seed)
        s = m.initial(rng)
        return [m.measure(s, SHIP, ACC, k * 0.1, rng) for k in range(20)]

    assert run(42) == run(42)
    assert run(42) != run(43)


@pytest.mark.parametrize("name", ["rtk-ins", "standalone-gnss"])
def test_noise_statistics(name):
    p = get_profile(name)
    m = SensorModel(p, ORIGINS[2])
    rng = np.random.default_rng(7)
    s = m.initial(rng)
    ship = SHIP._replace(psi=0.5)  # away from the wrap
    # 5,000 samples: one measure() costs ~0.3 ms (pymap3d), keeping this < 2 s.
    N = 5_000
    rows = np.array(
        [
            [o.x_m, o.y_m, o.psi_rad, o.u_m_s, o.v_m_s, o.r_rad_s, o.ax_m_s2, o.ay_m_s2]
            for o in (m.measure(s, ship, ACC, 0.0, rng) for _ in range(N))
        ]
    )
    truth = np.array([ship.x, ship.y, ship.psi, ship.u, ship.v, ship.r, *ACC])
    sig = np.array(
        [p.pos_sigma_m, p.pos_sigma_m, p.heading_sigma_rad, p.vel_sigma_m_s,
         p.vel_sigma_m_s, p.yaw_rate_sigma_rad_s, p.accel_sigma_m_s2, p.accel_sigma_m_s2]
    )
    # std within 5%: the relative sampling error of a std is 1/sqrt(2N) = 1%,
    # so 5% is a 5-sigma bound (and the seed is fixed).
    np.testing.assert_allclose(rows.std(axis=0), sig, rtol=0.05)
    # mean = truth + bias (position) within 5 standard errors
    bias = np.array([s.bias_n_m, s.bias_e_m, 0, 0, 0, 0, 0, 0])
    assert np.all(np.abs(rows.mean(axis=0) - truth - bias) < 5 * sig / math.sqrt(N))
    assert m.measure(s, ship, ACC, 0.0, rng).h_acc_m == p.h_acc_m


def test_bias_statistics():
    m = SensorModel(get_profile("standalone-gnss"), ORIGINS[0])
    rng = np.random.default_rng(3)
    b = np.array([[st.bias_n_m, st.bias_e_m] for st in (m.initial(rng) for _ in range(20_000))])
    # 20,000 draws: sampling error of the std ~0.5%, so 3% is ~6 sigma
    np.testing.assert_allclose(b.std(axis=0), 1.0, rtol=0.03)


@pytest.mark.parametrize(
    "field,value,msg",
    [
        ("pos_sigma_m", -1.0, "sensors.pos_sigma_m: -1.0 must be >= 0"),
        ("pos_bias_m", -0.5, "sensors.pos_bias_m: -0.5 must be >= 0"),
        ("heading_sigma_rad", -0.1, "sensors.heading_sigma_rad"),
        ("accel_sigma_m_s2", float("nan"), "sensors.accel_sigma_m_s2"),
        ("gnss_rate_hz", 0.0, "sensors.gnss_rate_hz: 0.0 must be > 0"),
        ("ins_rate_hz", -50.0, "sensors.ins_rate_hz: -50.0 must be > 0"),
        ("latency_s", 0.1, "sensors.latency_s"),
    ],
)
def test_bad_profile_values(field, value, msg):
    with pytest.raises(ValueError) as ei:
        SensorProfile(**{field: value})
    assert msg in str(ei.value)


def test_unknown_profile():
    with pytest.raises(ValueError) as ei:
        get_profile("x")
    assert str(ei.value) == "sensors.profile: 'x' is not one of none, rtk-ins, standalone-gnss"
    assert set(PROFILES) == {"none", "rtk-ins", "standalone-gnss"}
