"""drivers.geodesy: scalar WGS-84 NED <-> geodetic against pymap3d (reference only)."""

import dataclasses
import random

import pymap3d
import pytest

from drivers.geodesy import LocalTangentPlane, ecef_to_geodetic, geodetic_to_ecef

ORIGINS = [
    (0.0, 0.0, 0.0),
    (60.0, -5.0, 12.0),
    (-45.0, 170.0, 0.0),
    (-12.0, 179.9, 0.0),  # near the antimeridian: points east of it wrap to ~-179.9
    (85.0, 30.0, -20.0),  # pole-adjacent
]
N_POINTS = 200
HALF_RANGE_M = 50_000.0
ALT_RANGE_M = 1_000.0

DEG_TOL = 1e-9  # ~0.1 mm on the ground
ALT_TOL = 1e-4  # m
NED_TOL = 1e-6  # m
ROUND_TRIP_TOL = 1e-6  # m


def wrap180(lon_deg: float) -> float:
    """Longitude in [-180, 180)."""
    return (float(lon_deg) + 180.0) % 360.0 - 180.0


def lon_diff(a: float, b: float) -> float:
    return abs(wrap180(a - b))


def random_ned(origin, n=N_POINTS):
    rng = random.Random(repr(origin))  # str seeds are deterministic
    return [
        (
            rng.uniform(-HALF_RANGE_M, HALF_RANGE_M),
            rng.uniform(-HALF_RANGE_M, HALF_RANGE_M),
            rng.uniform(-ALT_RANGE_M, ALT_RANGE_M),
        )
        for _ in range(n)
    ]


@pytest.mark.parametrize("origin", ORIGINS, ids=str)
def test_ned_to_geodetic_matches_pymap3d(origin):
    ltp = LocalTangentPlane(*origin)
    for n, e, d in random_ned(origin):
        lat, lon, alt = ltp.ned_to_geodetic(n, e, d)
        rlat, rlon, ralt = pymap3d.ned2geodetic(n, e, d, *origin)
        assert abs(lat - rlat) < DEG_TOL
        assert lon_diff(lon, rlon) < DEG_TOL
        assert abs(alt - ralt) < ALT_TOL
        assert -180.0 <= lon < 180.0
        assert all(type(v) is float for v in (lat, lon, alt))


@pytest.mark.parametrize("origin", ORIGINS, ids=str)
def test_geodetic_to_ned_matches_pymap3d(origin):
    ltp = LocalTangentPlane(*origin)
    for n, e, d in random_ned(origin):
        # Geodetic targets from the reference, so this test is independent of
        # ned_to_geodetic.
        lat, lon, alt = (float(v) for v in pymap3d.ned2geodetic(n, e, d, *origin))
        got = ltp.geodetic_to_ned(lat, lon, alt)
        ref = pymap3d.geodetic2ned(lat, lon, alt, *origin)
        for g, r in zip(got, ref):
            assert abs(g - r) < NED_TOL
        assert all(type(v) is float for v in got)


@pytest.mark.parametrize("origin", ORIGINS, ids=str)
def test_round_trip(origin):
    ltp = LocalTangentPlane(*origin)
    for n, e, d in random_ned(origin):
        n2, e2, d2 = ltp.geodetic_to_ned(*ltp.ned_to_geodetic(n, e, d))
        assert abs(n2 - n) < ROUND_TRIP_TOL
        assert abs(e2 - e) < ROUND_TRIP_TOL
        assert abs(d2 - d) < ROUND_TRIP_TOL


@pytest.mark.parametrize("origin", ORIGINS, ids=str)
def test_origin_maps_to_itself(origin):
    ltp = LocalTangentPlane(*origin)
    lat, lon, alt = ltp.ned_to_geodetic(0.0, 0.0)
    assert abs(lat - origin[0]) < 1e-12
    assert lon_diff(lon, origin[1]) < 1e-12
    assert abs(alt - origin[2]) < 1e-8
    assert all(abs(v) < 1e-8 for v in ltp.geodetic_to_ned(*origin))


def test_antimeridian_wraps():
    ltp = LocalTangentPlane(-12.0, 179.9)
    lat, lon, alt = ltp.ned_to_geodetic(0.0, 20_000.0)  # ~0.18 deg east
    assert -180.0 <= lon < -179.7
    rlat, rlon, _ = pymap3d.ned2geodetic(0.0, 20_000.0, 0.0, -12.0, 179.9, 0.0)
    assert abs(lat - rlat) < DEG_TOL
    assert abs(lon - wrap180(rlon)) < DEG_TOL
    # and back, from the wrapped longitude
    n, e, d = ltp.geodetic_to_ned(lat, lon, alt)
    assert abs(n) < ROUND_TRIP_TOL and abs(e - 20_000.0) < ROUND_TRIP_TOL
    assert abs(d) < ROUND_TRIP_TOL


def test_default_down_and_alt():
    ltp = LocalTangentPlane(45.0, 10.0, 5.0)
    assert ltp.ned_to_geodetic(100.0, -50.0) == ltp.ned_to_geodetic(100.0, -50.0, 0.0)
    lat, lon, _ = ltp.ned_to_geodetic(1000.0, 2000.0)
    assert ltp.geodetic_to_ned(lat, lon) == ltp.geodetic_to_ned(lat, lon, 5.0)


def test_one_km_north_of_equator():
    lat, lon, alt = LocalTangentPlane(0.0, 0.0).ned_to_geodetic(1000.0, 0.0)
    # WGS-84 meridian degree at the equator is 110 574 m
    assert abs(lat - 1000.0 / 110574.0) < 1e-4
    assert abs(lon) < 1e-12
    assert 0.0 < alt < 0.1  # the tangent plane rises above the curved surface


def test_ecef_poles_equator_and_centre():
    b = 6378137.0 * (1.0 - 1.0 / 298.257223563)
    assert ecef_to_geodetic(0.0, 0.0, b) == pytest.approx((90.0, 0.0, 0.0), abs=1e-9)
    assert ecef_to_geodetic(0.0, 0.0, -b - 10.0) == pytest.approx((-90.0, 0.0, 10.0), abs=1e-9)
    assert ecef_to_geodetic(6378137.0, 0.0, 0.0) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    lat, lon, alt = ecef_to_geodetic(-6378137.0, 0.0, 0.0)
    assert lon == -180.0  # [-180, 180)
    with pytest.raises(ValueError):
        ecef_to_geodetic(0.0, 0.0, 0.0)


def test_ecef_inverse_is_exact_worldwide():
    rng = random.Random(5)
    for _ in range(500):
        lat, lon, alt = rng.uniform(-90, 90), rng.uniform(-180, 180), rng.uniform(-2e3, 2e3)
        la, lo, al = ecef_to_geodetic(*geodetic_to_ecef(lat, lon, alt))
        assert abs(la - lat) < 1e-12 and lon_diff(lo, lon) < 1e-12 and abs(al - alt) < 1e-7


@pytest.mark.parametrize(
    "args,msg",
    [
        ((91.0, 0.0), "lat0_deg"),
        ((float("nan"), 0.0), "lat0_deg"),
        ((0.0, float("inf")), "lon0_deg"),
        ((0.0, 0.0, float("nan")), "alt0_m"),
    ],
)
def test_bad_origin(args, msg):
    with pytest.raises(ValueError, match=msg):
        LocalTangentPlane(*args)


def test_frozen_value_object():
    ltp = LocalTangentPlane(60.0, 5.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ltp.lat0_deg = 1.0  # type: ignore[misc]
    assert ltp == LocalTangentPlane(60.0, 5.0, 0.0)
    assert hash(ltp) == hash(LocalTangentPlane(60.0, 5.0, 0.0))
    assert not hasattr(ltp, "__dict__")
    assert "_x0" not in repr(ltp)
