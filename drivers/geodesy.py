"""Fast scalar WGS-84 geodesy: local NED tangent plane <-> geodetic.

Pure ``math`` on Python floats (no numpy): one conversion costs a few
microseconds, against ~0.3 ms for pymap3d on scalars. Shared by the plant
emulator (truth -> GNSS fix) and the autopilot (received fix -> local NED), so
it lives under ``drivers`` and imports nothing from either side.

Conventions match pymap3d's ``ned2geodetic`` / ``geodetic2ned`` with the default
WGS-84 ellipsoid: NED is the local tangent plane at the origin, altitudes are
ellipsoidal heights, and longitudes are returned in [-180, 180).

ECEF -> geodetic uses Bowring's (1976) method with two iterations of the
reduced latitude: exact to float rounding (~1e-14 deg, ~3e-9 m in height) near
the ellipsoid surface; one iteration alone is already within ~1e-11 deg (~1 um)
for |h| < 10 km.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = [
    "WGS84_A",
    "WGS84_F",
    "LocalTangentPlane",
    "ecef_to_geodetic",
    "geodetic_to_ecef",
]

WGS84_A = 6378137.0  # semi-major axis (m)
WGS84_F = 1.0 / 298.257223563  # flattening
_A = WGS84_A
_B = _A * (1.0 - WGS84_F)  # semi-minor axis (m)
_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
_EP2 = _E2 / (1.0 - _E2)  # second eccentricity squared
_ONE_MINUS_F = 1.0 - WGS84_F
_ONE_MINUS_E2 = 1.0 - _E2
_AE2 = _A * _E2
_BEP2 = _B * _EP2
_D2R = math.pi / 180.0
_R2D = 180.0 / math.pi

_sin = math.sin
_cos = math.cos
_sqrt = math.sqrt
_hypot = math.hypot
_atan2 = math.atan2


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """Geodetic (deg, deg, m above the WGS-84 ellipsoid) -> ECEF (m)."""
    lat = lat_deg * _D2R
    lon = lon_deg * _D2R
    sl = _sin(lat)
    cl = _cos(lat)
    n = _A / _sqrt(1.0 - _E2 * sl * sl)  # prime vertical radius of curvature
    r = (n + alt_m) * cl
    return r * _cos(lon), r * _sin(lon), (n * _ONE_MINUS_E2 + alt_m) * sl


def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """ECEF (m) -> geodetic (lat_deg, lon_deg in [-180, 180), alt_m), WGS-84.

    Bowring's method, two iterations; ValueError at the Earth's centre, where
    latitude is undefined.
    """
    p = _hypot(x, y)
    # Reduced latitude, first guess: tan(beta) = a z / (b p); kept as an
    # unnormalised (cos, sin) pair so no trig is needed inside the loop.
    cb = _B * p
    sb = _A * z
    r = _hypot(cb, sb)
    if r == 0.0:
        raise ValueError("ecef_to_geodetic: undefined at the Earth's centre")
    cb /= r
    sb /= r
    # Iteration 1: geodetic latitude from beta, then beta from it again.
    num = z + _BEP2 * sb * sb * sb
    den = p - _AE2 * cb * cb * cb
    cb = den
    sb = _ONE_MINUS_F * num
    r = _hypot(cb, sb)
    cb /= r
    sb /= r
    # Iteration 2.
    num = z + _BEP2 * sb * sb * sb
    den = p - _AE2 * cb * cb * cb
    r = _hypot(den, num)
    sl = num / r
    cl = den / r
    # Height, stable at all latitudes (including the poles).
    alt = p * cl + z * sl - _A * _sqrt(1.0 - _E2 * sl * sl)
    lon = _atan2(y, x) * _R2D
    if lon >= 180.0:
        lon -= 360.0
    return _atan2(num, den) * _R2D, lon, alt


@dataclass(frozen=True, slots=True)
class LocalTangentPlane:
    """Local NED frame tangent to the WGS-84 ellipsoid at a geodetic origin.

    The origin's ECEF position and the ECEF -> NED rotation are computed once
    at construction; each conversion is then a handful of float operations.
    """

    lat0_deg: float
    lon0_deg: float
    alt0_m: float = 0.0
    # Precomputed (not part of the constructor, equality or repr).
    _slat: float = field(init=False, repr=False, compare=False)
    _clat: float = field(init=False, repr=False, compare=False)
    _slon: float = field(init=False, repr=False, compare=False)
    _clon: float = field(init=False, repr=False, compare=False)
    _x0: float = field(init=False, repr=False, compare=False)
    _y0: float = field(init=False, repr=False, compare=False)
    _z0: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lat0, lon0, alt0 = self.lat0_deg, self.lon0_deg, self.alt0_m
        if not (math.isfinite(lat0) and -90.0 <= lat0 <= 90.0):
            raise ValueError(f"LocalTangentPlane.lat0_deg: {lat0!r} must be in [-90, 90]")
        if not math.isfinite(lon0):
            raise ValueError(f"LocalTangentPlane.lon0_deg: {lon0!r} must be finite")
        if not math.isfinite(alt0):
            raise ValueError(f"LocalTangentPlane.alt0_m: {alt0!r} must be finite")
        lat = math.radians(lat0)
        lon = math.radians(lon0)
        x0, y0, z0 = geodetic_to_ecef(lat0, lon0, alt0)
        setattr_ = object.__setattr__
        setattr_(self, "_slat", math.sin(lat))
        setattr_(self, "_clat", math.cos(lat))
        setattr_(self, "_slon", math.sin(lon))
        setattr_(self, "_clon", math.cos(lon))
        setattr_(self, "_x0", x0)
        setattr_(self, "_y0", y0)
        setattr_(self, "_z0", z0)

    def ned_to_ecef(self, n: float, e: float, d: float = 0.0) -> tuple[float, float, float]:
        """Local NED (m) -> ECEF (m)."""
        sp, cp, sl, cl = self._slat, self._clat, self._slon, self._clon
        # Horizontal-plane component along the origin's meridian plane.
        t = -sp * n - cp * d
        return (
            self._x0 + cl * t - sl * e,
            self._y0 + sl * t + cl * e,
            self._z0 + cp * n - sp * d,
        )

    def ecef_to_ned(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """ECEF (m) -> local NED (m)."""
        sp, cp, sl, cl = self._slat, self._clat, self._slon, self._clon
        dx = x - self._x0
        dy = y - self._y0
        dz = z - self._z0
        t = cl * dx + sl * dy
        return cp * dz - sp * t, cl * dy - sl * dx, -cp * t - sp * dz

    def ned_to_geodetic(
        self, n: float, e: float, d: float = 0.0
    ) -> tuple[float, float, float]:
        """Local NED (m) -> (lat_deg, lon_deg in [-180, 180), alt_m)."""
        x, y, z = self.ned_to_ecef(n, e, d)
        return ecef_to_geodetic(x, y, z)

    def geodetic_to_ned(
        self, lat_deg: float, lon_deg: float, alt_m: float | None = None
    ) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) -> local NED (m); ``alt_m=None`` uses alt0."""
        if alt_m is None:
            alt_m = self.alt0_m
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
        return self.ecef_to_ned(x, y, z)
