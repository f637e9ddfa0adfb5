"""Sensor model of the emulated vessel: a GNSS-aided INS seen through MAVLink.

Pure: all randomness comes from a ``numpy.random.Generator`` passed in, and the
only state (the constant position bias drawn at start) is the explicit
:class:`SensorState`.

Geodesy: positions are local NED on the tangent plane at an :class:`Origin`,
converted with :class:`drivers.geodesy.LocalTangentPlane` (scalar WGS-84, a few
us per call; agrees with pymap3d's ``ned2geodetic`` / ``geodetic2ned`` to
< 0.1 mm). :class:`SensorModel` builds its plane once. Down = 0 (the ship is on
the surface); the reported altitude is the ellipsoidal height of that point of
the tangent plane, i.e. the origin's plus the plane's rise over the ellipsoid.

Noise: white Gaussian per sample on every output, plus a constant per-axis
bias (north, east) on position, drawn once in :meth:`SensorModel.initial`.

Latency: only ``latency_s == 0`` is supported for now (validated); a delayed
sensor would need a ring buffer of past true states in the sensor state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.geodesy import LocalTangentPlane
from shipbase.state import VesselState
from plant_emulator.model import ShipState
from shipbase.angles import ssa
from shipbase.sensor_profiles import FIX_3D, FIX_RTK_FIXED, PROFILES, SensorProfile, get_profile  # noqa: F401


@dataclass(frozen=True, slots=True)
class Origin:
    """Geodetic origin of the local NED frame (deg, deg, m above ellipsoid/MSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


def _plane(origin: Origin) -> LocalTangentPlane:
    return LocalTangentPlane(origin.lat_deg, origin.lon_deg, origin.alt_m)


def ned_to_geodetic(
    origin: Origin, north_m: float, east_m: float, down_m: float = 0.0
) -> tuple[float, float, float]:
    """Local NED (m) at ``origin`` -> (lat_deg, lon_deg, alt_m), WGS-84.

    Builds a tangent plane per call (~4 us); hot paths keep a LocalTangentPlane.
    """
    return _plane(origin).ned_to_geodetic(north_m, east_m, down_m)


def geodetic_to_ned(
    origin: Origin, lat_deg: float, lon_deg: float, alt_m: float
) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) -> local NED (m) at ``origin``, WGS-84.

    Builds a tangent plane per call (~4 us); hot paths keep a LocalTangentPlane.
    """
    return _plane(origin).geodetic_to_ned(lat_deg, lon_deg, alt_m)


@dataclass(frozen=True, slots=True)
class SensorState:
    """Sensor state: the constant position bias (m) drawn at start."""

    bias_n_m: float
    bias_e_m: float


NOISE_PER_SAMPLE = 8  # standard normals per INS sample (SensorModel.measure)
_new = tuple.__new__  # a NamedTuple built without its generated __new__ (a Python call)


class NoiseBlocks:
    """The standard normals of ``rng`` drawn ``samples`` INS samples at a time
    and handed out one sample's worth (8) at a time: the numbers, in their
    order, of one ``rng.standard_normal(8)`` per sample (a Generator fills an
    array value by value, from one stream: tested), for a tenth of the cost.
    The emulator owns its sensor generator and draws from it nothing else, so
    drawing ahead changes nothing; :meth:`refill` (while the autopilot
    computes) keeps the draws off the critical path."""

    def __init__(self, rng: np.random.Generator, samples: int = 256) -> None:
        self.rng = rng
        self.n = NOISE_PER_SAMPLE * samples
        self._buf: list[float] = []
        self._i = 0

    def refill(self) -> None:
        """Draw the next block when the current one cannot give another sample."""
        if self._i + NOISE_PER_SAMPLE > len(self._buf):
            self._buf = self._buf[self._i:] + self.rng.standard_normal(self.n).tolist()
            self._i = 0

    def take(self) -> list[float]:
        """The next sample's 8 standard normals."""
        i = self._i
        if i + NOISE_PER_SAMPLE > len(self._buf):
            self.refill()
            i = 0
        self._i = i + NOISE_PER_SAMPLE
        return self._buf[i:i + NOISE_PER_SAMPLE]


class SensorModel:
    """Turns the true ship state into one noisy :class:`VesselState` sample."""

    def __init__(self, profile: SensorProfile, origin: Origin) -> None:
        self.profile = profile
        self.origin = origin
        self._plane = _plane(origin)  # built once: measure() is the hot path
        p = profile
        self._sigma = np.array(
            [
                p.pos_sigma_m,
                p.pos_sigma_m,
                p.heading_sigma_rad,
                p.vel_sigma_m_s,
                p.vel_sigma_m_s,
                p.yaw_rate_sigma_rad_s,
                p.accel_sigma_m_s2,
                p.accel_sigma_m_s2,
            ]
        )
        self._sigmas = tuple(float(x) for x in self._sigma)
        self._fix_type, self._h_acc = p.fix_type, p.h_acc_m

    def initial(self, rng: np.random.Generator) -> SensorState:
        b = self.profile.pos_bias_m
        if b == 0.0:
            return SensorState(0.0, 0.0)
        bn, be = rng.normal(0.0, b, size=2)
        return SensorState(float(bn), float(be))

    def measure(
        self,
        sensor_state: SensorState,
        ship: ShipState,
        accel_body: tuple[float, float],
        t_s: float,
        rng: np.random.Generator | None,
        noise=None,
    ) -> VesselState:
        """``noise``: this sample's 8 standard normals drawn already (a :class:`NoiseBlocks`'
        ``take()``), else drawn from ``rng`` here."""
        s0, s1, s2, s3, s4, s5, s6, s7 = self._sigmas
        # Always draw (fixed consumption per sample); zero sigma -> zero noise. The
        # scaling in Python floats: the same IEEE products as numpy's, without an array op
        w0, w1, w2, w3, w4, w5, w6, w7 = rng.standard_normal(NOISE_PER_SAMPLE).tolist() if noise is None else noise
        n = ship.x + sensor_state.bias_n_m + w0 * s0
        e = ship.y + sensor_state.bias_e_m + w1 * s1
        lat, lon, alt = self._plane.ned_to_geodetic(n, e)
        psi = ssa(ship.psi + w2 * s2)
        if psi >= math.pi:  # float rounding in ssa can land on +pi
            psi -= 2.0 * math.pi
        # positional, in VesselState's field order: time_usec, lat, lon, alt, x, y, psi, u, v, r,
        # ax, ay, fix_type, h_acc (keywords cost 1.5 us more per sample)
        return _new(VesselState, (round(t_s * 1e6), lat, lon, alt, n, e, psi, ship.u + w3 * s3, ship.v + w4 * s4,
                                  ship.r + w5 * s5, accel_body[0] + w6 * s6, accel_body[1] + w7 * s7, self._fix_type,
                                  self._h_acc))  # fmt: skip
