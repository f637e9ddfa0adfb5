"""The state types every layer speaks, their units in the docstrings and,
where a type crosses a wire or a sensor, in the field names.

``ShipState``: the ship's pose and velocities, the plant's truth and the
autopilot's measurement alike (autopilot.controller.Measured is this type).
``VesselState``: one sample of what a vessel's INS publishes: the sensor
model produces it, the MAVLink codec encodes it (it is not a wire format, so
it does not live in one).
"""

from __future__ import annotations

from typing import NamedTuple


class ShipState(NamedTuple):
    """Earth-fixed pose and body-fixed velocities: x, y (m, north and east),
    psi (rad, clockwise from north), u, v (m/s, surge and sway), r (rad/s)."""

    x: float
    y: float
    psi: float
    u: float
    v: float
    r: float


class VesselState(NamedTuple):
    """What a vessel's INS publishes (one sample). A NamedTuple (it was a
    frozen dataclass): the emulator makes one every step on lockstep's
    critical path, and a tuple is built in a tenth of the time (changed with
    ``_replace``)."""

    time_usec: int  # simulation time stamp of the sample
    lat_deg: float
    lon_deg: float
    alt_m: float  # above MSL
    x_m: float  # local NED north
    y_m: float  # local NED east
    psi_rad: float  # heading, clockwise from north
    u_m_s: float  # body surge
    v_m_s: float  # body sway (starboard positive)
    r_rad_s: float  # yaw rate
    ax_m_s2: float  # body x acceleration
    ay_m_s2: float  # body y acceleration
    fix_type: int  # GPS_FIX_TYPE (0..8)
    h_acc_m: float  # horizontal position accuracy
