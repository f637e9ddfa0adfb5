"""MAVLink 2 frames a vehicle sends a ground station, and the ground
station's requests it reads: pure functions, no sockets, no clocks.

The vessel's state frames (drivers/mavlink_codec.py) are what an autopilot
needs; these are what a ground station (MAVProxy, MAVSDK, QGroundControl)
looks for before it believes there is a vehicle:

    encode_sys_status()        SYS_STATUS: sensors present / enabled / healthy
    encode_vfr_hud()           VFR_HUD
    encode_home_position()     HOME_POSITION
    encode_statustext()        STATUSTEXT (chunked past 50 characters)
    encode_autopilot_version() AUTOPILOT_VERSION (capabilities)
    encode_command_ack()       COMMAND_ACK
    encode_param_value()       PARAM_VALUE
    encode_global_position(), encode_attitude(), encode_local_position(),
    encode_highres_imu()       one state message each, stamped when it is sent
                               (ArduPilot's streams: every message its own
                               ``AP_HAL::millis()``)

and the readers of what a ground station sends: :func:`command_of`
(COMMAND_LONG / COMMAND_INT), :func:`param_name`.

Frames are built from pymavlink's message classes and packed with
:func:`drivers.mav.pack`, which advances the link's sequence number: pack a
frame just before it is sent, so the numbers run in the order frames go out.
Encoders raise ``ValueError`` on a non-finite or unrepresentable value.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from drivers.mav import MAVLink, mavlink2, pack
from drivers.mavlink_codec import MAX_LOCAL_M, VesselState, _body_to_ned, _bounded, _uint, hdg_cdeg, wrap_pi
from shipbase.numeric import finite

STATUSTEXT_LEN = 50  # characters of one STATUSTEXT chunk
PARAM_ID_LEN = 16

_INT32_LIM = 2**31 - 1
_INT16_LIM = 32767

# the severities the emulator's events carry
SEVERITY = {
    "DEBUG": mavlink2.MAV_SEVERITY_DEBUG,
    "INFO": mavlink2.MAV_SEVERITY_INFO,
    "NOTICE": mavlink2.MAV_SEVERITY_NOTICE,
    "WARN": mavlink2.MAV_SEVERITY_WARNING,
    "WARNING": mavlink2.MAV_SEVERITY_WARNING,
    "ERROR": mavlink2.MAV_SEVERITY_ERROR,
    "CRITICAL": mavlink2.MAV_SEVERITY_CRITICAL,
}


def encode_sys_status(mav: MAVLink, present: int, enabled: int, health: int, load_permille: int = 0,
                      errors_comm: int = 0) -> bytes:
    """SYS_STATUS with no battery: voltage UINT16_MAX, current -1 and
    remaining -1 are common.xml's "not measured"; ``load_permille`` is the
    main loop's use of its period (0..1000); errors_comm the frames received
    corrupted (saturating at 65535)."""
    load = min(1000, max(0, int(load_permille)))
    return pack(mav, mavlink2.MAVLink_sys_status_message(
        _uint("present", present, 32), _uint("enabled", enabled, 32), _uint("health", health, 32),
        load, 0xFFFF, -1, -1, 0, min(0xFFFF, max(0, int(errors_comm))), 0, 0, 0, 0, 0, 0, 0))


def encode_vfr_hud(mav: MAVLink, st: VesselState, throttle_n: float) -> bytes:
    """VFR_HUD: a boat without a water-speed sensor reports its ground speed as
    both speeds; heading in degrees 0..359; throttle in percent of forward
    thrust (0 while it reverses: the field has no sign); climb 0."""
    vn, ve = _body_to_ned(finite("u_m_s", st.u_m_s), finite("v_m_s", st.v_m_s), finite("psi_rad", st.psi_rad))
    speed = math.hypot(vn, ve)
    heading = (hdg_cdeg(st.psi_rad) // 100) % 360
    throttle = round(100.0 * min(1.0, max(0.0, finite("throttle_n", throttle_n))))
    return pack(mav, mavlink2.MAVLink_vfr_hud_message(speed, speed, heading, throttle,
                                                       _bounded("alt_m", st.alt_m, 1e6), 0.0))


def encode_home_position(mav: MAVLink, lat_deg: float, lon_deg: float, alt_m: float, time_usec: int) -> bytes:
    """HOME_POSITION at (lat, lon, alt MSL); the local frame's origin is the
    home, so x = y = z = 0; no approach vector; q the identity."""
    lat = round(_bounded("lat_deg", lat_deg, 90.0) * 1e7)
    lon = round(_bounded("lon_deg", lon_deg, 180.0) * 1e7)
    alt = round(_bounded("alt_m", alt_m, _INT32_LIM / 1000.0) * 1000.0)
    return pack(mav, mavlink2.MAVLink_home_position_message(
        lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, _uint("time_usec", time_usec, 64)))


def statustext_chunks(text: str) -> list[str]:
    """``text`` (ASCII, other characters replaced by '?') cut into 50-character chunks."""
    t = text.encode("ascii", "replace").decode("ascii")
    return [t[i : i + STATUSTEXT_LEN] for i in range(0, max(len(t), 1), STATUSTEXT_LEN)]


def encode_statustext(mav: MAVLink, severity: int, text: str, chunk_id: int) -> list[bytes]:
    """STATUSTEXT frames for ``text``: one frame with id 0 when it fits in 50
    characters, else chunks numbered by chunk_seq under the non-zero
    ``chunk_id`` (MAVLink 2's extension; a text ending exactly at a chunk's end
    gets an empty last chunk, as the spec asks, so the receiver knows it ended)."""
    chunks = statustext_chunks(text)
    sev = _uint("severity", severity, 8)
    if len(chunks) == 1 and len(chunks[0]) < STATUSTEXT_LEN:
        return [pack(mav, mavlink2.MAVLink_statustext_message(sev, chunks[0].encode(), 0, 0))]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append("")
    cid = _uint("chunk_id", chunk_id, 16)
    if cid == 0:
        raise ValueError("a chunked STATUSTEXT needs a non-zero id")
    return [pack(mav, mavlink2.MAVLink_statustext_message(sev, c.encode(), cid, i)) for i, c in enumerate(chunks)]


def encode_autopilot_version(mav: MAVLink, capabilities: int, flight_sw_version: int, uid: int) -> bytes:
    """AUTOPILOT_VERSION: ``capabilities`` (MAV_PROTOCOL_CAPABILITY bits),
    ``flight_sw_version`` (major << 24 | minor << 16 | patch << 8 | type),
    ``uid``; no middleware, OS or board versions, vendor or product id."""
    return pack(mav, mavlink2.MAVLink_autopilot_version_message(
        _uint("capabilities", capabilities, 64), _uint("flight_sw_version", flight_sw_version, 32), 0, 0, 0,
        [0] * 8, [0] * 8, [0] * 8, 0, 0, _uint("uid", uid, 64), [0] * 18))


def encode_command_ack(mav: MAVLink, command: int, result: int, target_system: int, target_component: int,
                       result_param2: int = 0) -> bytes:
    """COMMAND_ACK of ``command`` to the system and component that sent it."""
    return pack(mav, mavlink2.MAVLink_command_ack_message(
        _uint("command", command, 16), _uint("result", result, 8), 0, int(result_param2),
        _uint("target_system", target_system, 8), _uint("target_component", target_component, 8)))


def encode_param_value(mav: MAVLink, name: str, value: float, param_type: int, count: int, index: int) -> bytes:
    """PARAM_VALUE; integer types are C-cast to the float (ArduPilot's
    encoding, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)."""
    pid = name.encode("ascii")
    if not 0 < len(pid) <= PARAM_ID_LEN:
        raise ValueError(f"parameter name must be 1..16 ASCII characters: {name!r}")
    return pack(mav, mavlink2.MAVLink_param_value_message(
        pid, finite(name, value), _uint("param_type", param_type, 8), _uint("param_count", count, 16),
        _uint("param_index", index, 16)))


# ---------------------------------------------------------------- state, one message each
def encode_global_position(mav: MAVLink, st: VesselState, time_boot_ms: int) -> bytes:
    """GLOBAL_POSITION_INT of ``st`` stamped ``time_boot_ms`` (the sending time)."""
    psi = finite("psi_rad", st.psi_rad)
    vn, ve = _body_to_ned(finite("u_m_s", st.u_m_s), finite("v_m_s", st.v_m_s), psi)
    vn_cm, ve_cm = round(vn * 100.0), round(ve * 100.0)
    if abs(vn_cm) > _INT16_LIM or abs(ve_cm) > _INT16_LIM:
        raise ValueError(f"NED velocity not representable in int16 cm/s: {vn}, {ve}")
    alt_mm = round(_bounded("alt_m", st.alt_m, _INT32_LIM / 1000.0) * 1000.0)
    return pack(mav, mavlink2.MAVLink_global_position_int_message(
        _uint("time_boot_ms", time_boot_ms, 32), round(_bounded("lat_deg", st.lat_deg, 90.0) * 1e7),
        round(_bounded("lon_deg", st.lon_deg, 180.0) * 1e7), alt_mm, alt_mm, vn_cm, ve_cm, 0, hdg_cdeg(psi)))


def encode_attitude(mav: MAVLink, st: VesselState, time_boot_ms: int) -> bytes:
    """ATTITUDE of ``st`` (roll = pitch = 0 on the surface) stamped ``time_boot_ms``."""
    return pack(mav, mavlink2.MAVLink_attitude_message(
        _uint("time_boot_ms", time_boot_ms, 32), 0.0, 0.0, wrap_pi(finite("psi_rad", st.psi_rad)), 0.0, 0.0,
        finite("r_rad_s", st.r_rad_s)))


def encode_local_position(mav: MAVLink, st: VesselState, time_boot_ms: int) -> bytes:
    """LOCAL_POSITION_NED of ``st`` stamped ``time_boot_ms``."""
    vn, ve = _body_to_ned(finite("u_m_s", st.u_m_s), finite("v_m_s", st.v_m_s), finite("psi_rad", st.psi_rad))
    return pack(mav, mavlink2.MAVLink_local_position_ned_message(
        _uint("time_boot_ms", time_boot_ms, 32), _bounded("x_m", st.x_m, MAX_LOCAL_M),
        _bounded("y_m", st.y_m, MAX_LOCAL_M), 0.0, vn, ve, 0.0))


def encode_highres_imu(mav: MAVLink, st: VesselState, time_usec: int) -> bytes:
    """HIGHRES_IMU of ``st`` (x, y accelerations and the yaw rate) stamped ``time_usec``."""
    fields = (mavlink2.HIGHRES_IMU_UPDATED_XACC | mavlink2.HIGHRES_IMU_UPDATED_YACC
              | mavlink2.HIGHRES_IMU_UPDATED_ZGYRO)
    return pack(mav, mavlink2.MAVLink_highres_imu_message(
        _uint("time_usec", time_usec, 64), finite("ax_m_s2", st.ax_m_s2), finite("ay_m_s2", st.ay_m_s2), 0.0,
        0.0, 0.0, finite("r_rad_s", st.r_rad_s), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, fields, 0))


# ---------------------------------------------------------------- what a ground station sends
class Command(NamedTuple):
    """A COMMAND_LONG or COMMAND_INT: the command, its first four parameters
    and who sent it to whom."""

    command: int
    p1: float
    p2: float
    p3: float
    p4: float
    target_system: int
    target_component: int
    src_system: int
    src_component: int


def command_of(msg: Any) -> Command | None:
    """The command in a COMMAND_LONG or COMMAND_INT (attributes and
    get_type/get_srcSystem/get_srcComponent only), or None if it is neither
    or malformed. Parameters come as sent, NaN included (NaN is "unset" in
    some commands): a handler checks the ones it uses."""
    try:
        if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
            return None
        ps = [float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)]
        c = Command(int(msg.command), *ps, int(msg.target_system), int(msg.target_component),
                    int(msg.get_srcSystem()), int(msg.get_srcComponent()))
    except Exception:
        return None
    return c


def param_name(value: Any) -> str:
    """A param_id field as text (str or bytes, NUL-terminated or full 16)."""
    if isinstance(value, (bytes, bytearray)):
        value = bytes(value).split(b"\x00", 1)[0].decode("ascii", "replace")
    return str(value).split("\x00", 1)[0]
