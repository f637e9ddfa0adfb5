"""What the emulated GNSS receiver says about its own fix, per sensor profile
(shipbase/sensor_profiles.py): the quality fields of GPS_RAW_INT.

The profile fixes the noise the emulator draws; this is what the receiver
reports alongside, consistent with it: the accuracies are the profile's
1-sigma noise where it has one (h_acc is the profile's own figure), the
dilutions and satellite counts those of an open sky over a harbour with
GPS + Galileo + BeiDou (multi-constellation receivers see 20-30 there;
HDOP about 0.6-0.9). Vertical accuracy is taken at 1.6 times the horizontal
(a typical ratio of VDOP to HDOP).

``none`` is the noise-free truth: an ideal receiver under the same sky as
rtk-ins, its accuracies the smallest the fields can carry (1 mm, 1 mm/s,
1e-5 deg) rather than 0, which a ground station reads as "not reported".
"""

from __future__ import annotations

import math
from typing import NamedTuple

from shipbase.sensor_profiles import SensorProfile, get_profile


class GnssReport(NamedTuple):
    h_acc_m: float
    hdop: float
    vdop: float
    satellites: int
    v_acc_m: float
    vel_acc_m_s: float
    hdg_acc_deg: float

    def fields(self) -> dict:
        """encode_gps()'s keyword arguments (h_acc travels in the sample)."""
        d = self._asdict()
        del d["h_acc_m"]
        return d


_SKY = {  # profile -> (HDOP, VDOP, satellites visible)
    "none": (0.6, 1.0, 24),
    "rtk-ins": (0.6, 1.0, 24),
    "standalone-gnss": (0.9, 1.4, 14),
}
_V_OVER_H = 1.6
_TINY = {"h_acc_m": 0.001, "v_acc_m": 0.001, "vel_acc_m_s": 0.001, "hdg_acc_deg": 1e-5}


def gnss_report(name: str, profile: SensorProfile | None = None) -> GnssReport:
    """The report of sensor profile ``name`` (ValueError naming the choices)."""
    p = profile if profile is not None else get_profile(name)
    hdop, vdop, sats = _SKY.get(name, (0.9, 1.4, 14))
    v_acc = p.h_acc_m * _V_OVER_H
    vel_acc = p.vel_sigma_m_s
    hdg_acc = math.degrees(p.heading_sigma_rad)
    return GnssReport(p.h_acc_m or _TINY["h_acc_m"], hdop, vdop, sats, v_acc or _TINY["v_acc_m"], vel_acc or _TINY["vel_acc_m_s"],
                      hdg_acc or _TINY["hdg_acc_deg"])
