"""The vessel's navigation sensor profiles: output rates and noise levels.

Shared by the plant emulator (which draws the noise) and the autopilot (whose
navigation filter takes its measurement noise from the profile the vessel is
configured with, ``hil.sensors``): the autopilot must never import the
emulator, so the table lives here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
