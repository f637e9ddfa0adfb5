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
from drivers.mavlink_codec import VesselState
from plant_emulator.model import ShipState
from shiphil.angles import ssa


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


# GPS_FIX_TYPE values (MAVLink common.xml)
FIX_3D = 3
FIX_RTK_FIXED = 6

_SIGMA_FIELDS = (
    "pos_sigma_m",
    "pos_bias_m",
    "vel_sigma_m_s",
    "heading_sigma_rad",
    "yaw_rate_sigma_rad_s",
    "accel_sigma_m_s2",
    "latency_s",
    "h_acc_m",
)


@dataclass(frozen=True, slots=True)
class SensorProfile:
    """Output rates and 1-sigma noise levels of the vessel's navigation sensors."""

    gnss_rate_hz: float = 10.0
    ins_rate_hz: float = 50.0
    pos_sigma_m: float = 0.0  # white noise per axis (N, E)
    pos_bias_m: float = 0.0  # std of the constant per-axis bias drawn at start
    vel_sigma_m_s: float = 0.0  # on u and v
    heading_sigma_rad: float = 0.0
    yaw_rate_sigma_rad_s: float = 0.0
    accel_sigma_m_s2: float = 0.0  # on ax and ay
    latency_s: float = 0.0  # only 0 is supported
    h_acc_m: float = 0.0  # reported in GPS_RAW_INT
    fix_type: int = FIX_3D

    def __post_init__(self) -> None:
        for name in ("gnss_rate_hz", "ins_rate_hz"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f"sensors.{name}: {val!r} must be > 0")
        for name in _SIGMA_FIELDS:
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0.0):
                raise ValueError(f"sensors.{name}: {val!r} must be >= 0")
        if self.latency_s != 0.0:
            raise ValueError(
                f"sensors.latency_s: {self.latency_s!r} is not supported (only 0)"
            )
        if not (0 <= self.fix_type <= 8):
            raise ValueError(f"sensors.fix_type: {self.fix_type!r} must be in 0..8")


PROFILES: dict[str, SensorProfile] = {
    # Noise off: reproduces the true state exactly.
    "none": SensorProfile(fix_type=FIX_3D),
    # RTK-fixed GNSS + marine INS. Orders of magnitude from typical datasheets:
    # RTK horizontal ~1-2 cm (sigma 0.02 m, residual bias 0.01 m, reported
    # h_acc 0.03 m); INS velocity ~0.01 m/s; dual-antenna/INS heading ~0.1 deg;
    # gyro yaw rate noise ~0.001 rad/s; accelerometer noise ~0.02 m/s^2.
    "rtk-ins": SensorProfile(
        pos_sigma_m=0.02,
        pos_bias_m=0.01,
        vel_sigma_m_s=0.01,
        heading_sigma_rad=math.radians(0.1),
        yaw_rate_sigma_rad_s=0.001,
        accel_sigma_m_s2=0.02,
        h_acc_m=0.03,
        fix_type=FIX_RTK_FIXED,
    ),
    # Standalone (single-point) GPS, ~1.5 m CEP: white 1.5 m plus a 1 m slowly
    # varying error modelled as constant bias; h_acc 2.5 m. Doppler velocity
    # ~0.1 m/s; heading from a lower-grade INS/compass ~0.5 deg; MEMS gyro
    # ~0.005 rad/s; accelerometer ~0.05 m/s^2.
    "standalone-gnss": SensorProfile(
        pos_sigma_m=1.5,
        pos_bias_m=1.0,
        vel_sigma_m_s=0.1,
        heading_sigma_rad=math.radians(0.5),
        yaw_rate_sigma_rad_s=0.005,
        accel_sigma_m_s2=0.05,
        h_acc_m=2.5,
        fix_type=FIX_3D,
    ),
}


def get_profile(name: str) -> SensorProfile:
    """The named profile of :data:`PROFILES`; ValueError naming the choices."""
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        choices = ", ".join(sorted(PROFILES))
        raise ValueError(f"sensors.profile: {name!r} is not one of {choices}") from None


@dataclass(frozen=True, slots=True)
class SensorState:
    """Sensor state: the constant position bias (m) drawn at start."""

    bias_n_m: float
    bias_e_m: float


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
        rng: np.random.Generator,
    ) -> VesselState:
        p = self.profile
        # Always draw (fixed consumption per sample); zero sigma -> zero noise.
        w = (rng.standard_normal(8) * self._sigma).tolist()
        n = ship.x + sensor_state.bias_n_m + w[0]
        e = ship.y + sensor_state.bias_e_m + w[1]
        lat, lon, alt = self._plane.ned_to_geodetic(n, e)
        psi = ssa(ship.psi + w[2])
        if psi >= math.pi:  # float rounding in ssa can land on +pi
            psi -= 2.0 * math.pi
        return VesselState(
            time_usec=round(t_s * 1e6),
            lat_deg=lat,
            lon_deg=lon,
            alt_m=alt,
            x_m=n,
            y_m=e,
            psi_rad=psi,
            u_m_s=ship.u + w[3],
            v_m_s=ship.v + w[4],
            r_rad_s=ship.r + w[5],
            ax_m_s2=accel_body[0] + w[6],
            ay_m_s2=accel_body[1] + w[7],
            fix_type=p.fix_type,
            h_acc_m=p.h_acc_m,
        )
