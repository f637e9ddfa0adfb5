"""MAVLink 2 codec for the shiphil HIL link: bytes <-> typed values.

Pure functions and small explicit-state objects only: no sockets, no clocks.
All pymavlink access goes through :mod:`drivers.mav`.

Frames
------
Plant emulator -> autopilot (the emulated vessel's INS/GNSS):
    encode_state()  GLOBAL_POSITION_INT, ATTITUDE, LOCAL_POSITION_NED, HIGHRES_IMU
    encode_gps()    GPS_RAW_INT
    encode_heartbeat(), encode_system_time()
Autopilot -> plant emulator:
    encode_hil_actuator_controls()  (HIL_ACTUATOR_CONTROLS, common.xml)
    encode_manual_control()         (MANUAL_CONTROL, ArduPilot Rover convention)

Frames: the ship model uses x north, y east, psi clockwise from north, which *is*
MAVLink's local NED (x, y) and yaw, so no axis swap is needed; body (u, v) is FRD.

Time stamps: every message of one state sample carries the same stamp, derived
from ``VesselState.time_usec``: ``time_boot_ms = time_usec // 1000`` in
GLOBAL_POSITION_INT / ATTITUDE / LOCAL_POSITION_NED and ``time_usec`` itself in
HIGHRES_IMU / GPS_RAW_INT.  The receiver pairs LOCAL_POSITION_NED with ATTITUDE
by ``time_boot_ms``, so estimate stamps have 1 ms resolution.

Distrust of received data: pymavlink decodes UNKNOWN_<id> before any CRC check,
does not check payload length (short payloads are zero padded) and a corrupted
frame passes CRC-16 about once in 30,000; duplicates are not dropped.  Hence
every field that is acted upon is range checked, UNKNOWN/BAD_DATA are discarded
and the assembler drops samples that are not newer than the last one emitted.

Encoders raise ``ValueError`` on values that are non-finite or not
representable (a NaN must never be sent); decoders and the assembler never
raise and return ``None`` / count rejections instead.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

from shipbase.angles import ssa
from shipbase.state import VesselState  # noqa: F401  (what encode_state takes, re-exported)
from shipbase.numeric import denormalise, finite, normalise  # noqa: F401  (normalise is part of the codec interface)
from drivers.frames import UNPACKERS
from drivers.frames import decode_frames as _decode_frames
from drivers.mav import FramePacker, MAVLink, mavlink2, reset_parser

__all__ = [
    "ARMED_MODE",
    "HilCommand",
    "ManualControl",
    "MAX_LOCAL_M",
    "MAX_SPEED_M_S",
    "MAX_YAW_RATE_RAD_S",
    "StateAssembler",
    "StateEstimate",
    "VesselState",
    "decode_hil_actuator_controls",
    "decode_manual_control",
    "denormalise",
    "encode_gps",
    "encode_heartbeat",
    "encode_hil_actuator_controls",
    "encode_manual_control",
    "encode_state",
    "encode_system_time",
    "hdg_cdeg",
    "normalise",
    "decode_frames",
    "parse_stream",
    "wrap_pi",
]

# ---------------------------------------------------------------- limits
MAX_SPEED_M_S = 50.0  # |horizontal speed| accepted by the assembler (strict <)
MAX_YAW_RATE_RAD_S = 5.0  # |r| accepted by the assembler (strict <)
MAX_LOCAL_M = 1.0e7  # |x|, |y| accepted (10,000 km: beyond that it is corruption)
_YAW_SLACK_RAD = 1e-5  # ATTITUDE.yaw is float32 in [-pi, pi]; float32(pi) > pi
MANUAL_SCALE = 1000  # MANUAL_CONTROL axes: -1000..1000

_UINT16_MAX = 0xFFFF
_UINT32_MAX = 0xFFFFFFFF
_UINT64_MAX = 0xFFFFFFFFFFFFFFFF
_UINT8_MAX = 0xFF
_INT16_LIM = 32767
_INT32_LIM = 2**31 - 1
_GPS_FIX_MAX = mavlink2.GPS_FIX_TYPE_PPP  # 8: largest defined GPS_FIX_TYPE

#: HIL_ACTUATOR_CONTROLS.mode sent with every command: armed, in HIL.
ARMED_MODE = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_HIL_ENABLED

# the frames we send, packed without building pymavlink message objects
_PACK_GPI = FramePacker(mavlink2.MAVLink_global_position_int_message)
_PACK_ATT = FramePacker(mavlink2.MAVLink_attitude_message)
_PACK_LPN = FramePacker(mavlink2.MAVLink_local_position_ned_message)
_PACK_IMU = FramePacker(mavlink2.MAVLink_highres_imu_message)
_PACK_GPS = FramePacker(mavlink2.MAVLink_gps_raw_int_message)
_PACK_HB = FramePacker(mavlink2.MAVLink_heartbeat_message)
_PACK_SYSTIME = FramePacker(mavlink2.MAVLink_system_time_message)
_PACK_HIL_ACT = FramePacker(mavlink2.MAVLink_hil_actuator_controls_message)
_PACK_MANUAL = FramePacker(mavlink2.MAVLink_manual_control_message)

_IMU_FIELDS = (
    mavlink2.HIGHRES_IMU_UPDATED_XACC
    | mavlink2.HIGHRES_IMU_UPDATED_YACC
    | mavlink2.HIGHRES_IMU_UPDATED_ZGYRO
)


# ---------------------------------------------------------------- types
@dataclass(frozen=True, slots=True)
class StateEstimate:
    """What the autopilot gets from one complete (LOCAL_POSITION_NED + ATTITUDE) sample."""

    time_usec: int  # = time_boot_ms * 1000 of the sample
    x_m: float
    y_m: float
    psi_rad: float  # wrapped to [-pi, pi)
    u_m_s: float
    v_m_s: float
    r_rad_s: float
    lat_deg: float | None  # None: no recent valid global position
    lon_deg: float | None
    fix_ok: bool  # recent GPS_RAW_INT with fix_type >= 3D


@dataclass(frozen=True, slots=True)
class HilCommand:
    """Normalised actuator command, thrust and steer in [-1, 1].

    ``armed`` maps to MAV_MODE_FLAG_SAFETY_ARMED in HIL_ACTUATOR_CONTROLS.mode; a
    decoded disarmed command has thrust = steer = 0.
    """

    time_usec: int
    thrust: float
    steer: float
    armed: bool = True


@dataclass(frozen=True, slots=True)
class ManualControl:
    """Decoded MANUAL_CONTROL (Rover convention), thrust and steer in [-1, 1]."""

    target_system: int
    thrust: float
    steer: float


# ---------------------------------------------------------------- helpers
wrap_pi = ssa  # the one wrap to [-pi, pi) (shipbase/angles.py), by the name the codec used


def hdg_cdeg(psi_rad: float) -> int:
    """Heading in centidegrees, 0..35999 (GLOBAL_POSITION_INT.hdg / GPS cog convention)."""
    return int(round(math.degrees(psi_rad) * 100.0)) % 36000


def _uint(name: str, value: int, bits: int) -> int:
    try:
        v = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an int, got {value!r}") from None
    if not 0 <= v < (1 << bits):
        raise ValueError(f"{name} out of uint{bits} range: {v}")
    return v


def _bounded(name: str, value: float, limit: float) -> float:
    v = finite(name, value)
    if abs(v) > limit:
        raise ValueError(f"{name} out of range (|.| <= {limit}): {v}")
    return v


def _body_to_ned(u: float, v: float, psi: float) -> tuple[float, float]:
    c, s = math.cos(psi), math.sin(psi)
    return c * u - s * v, s * u + c * v


def _ned_to_body(vn: float, ve: float, psi: float) -> tuple[float, float]:
    c, s = math.cos(psi), math.sin(psi)
    return c * vn + s * ve, -s * vn + c * ve


def _ok(x: Any, limit: float) -> bool:
    """finite and |x| <= limit, for decoded values (never raises)."""
    try:
        f = float(x)
    except (TypeError, ValueError, OverflowError):
        return False
    return math.isfinite(f) and abs(f) <= limit


# ---------------------------------------------------------------- vessel -> autopilot
def _time_boot_ms(time_usec: int) -> int:
    t = _uint("time_usec", time_usec, 64)
    return _uint("time_usec // 1000 (time_boot_ms)", t // 1000, 32)


_TB_LIMIT_USEC = (_UINT32_MAX + 1) * 1000  # time_usec from which time_boot_ms no longer fits uint32
_ALT_LIM_M = _INT32_LIM / 1000.0
_IMU_ZEROS = (0.0,) * 7  # xmag .. temperature


def _checked_state(st: VesselState, boot_time_usec: int) -> tuple:
    """Every field encode_state uses, checked one by one: ValueError naming the first bad one."""
    tb = _time_boot_ms(st.time_usec)
    if _uint("boot_time_usec", boot_time_usec, 64) > st.time_usec:
        raise ValueError("boot_time_usec is after the state stamp")
    return (tb, _bounded("lat_deg", st.lat_deg, 90.0), _bounded("lon_deg", st.lon_deg, 180.0),
            _bounded("alt_m", st.alt_m, _ALT_LIM_M), _bounded("x_m", st.x_m, MAX_LOCAL_M),
            _bounded("y_m", st.y_m, MAX_LOCAL_M), finite("psi_rad", st.psi_rad), finite("u_m_s", st.u_m_s),
            finite("v_m_s", st.v_m_s), finite("r_rad_s", st.r_rad_s), finite("ax_m_s2", st.ax_m_s2),
            finite("ay_m_s2", st.ay_m_s2))  # fmt: skip


def encode_state(mav: MAVLink, st: VesselState, boot_time_usec: int = 0) -> list[bytes]:
    """Pack one INS sample: [GLOBAL_POSITION_INT, ATTITUDE, LOCAL_POSITION_NED, HIGHRES_IMU].

    GLOBAL_POSITION_INT goes first so that a receiver has lat/lon of the same
    stamp when ATTITUDE + LOCAL_POSITION_NED complete the sample.

    ``boot_time_usec`` is validated but does not shift the stamps: as specified,
    every message is stamped from ``st.time_usec`` (time_boot_ms = time_usec // 1000),
    i.e. the simulation clock is taken to start at emulator boot.

    Every field is checked (finite, in range) before anything is packed: all
    at once first, and one by one only when that fails, to name the bad one.
    """
    t = st.time_usec
    try:
        lat, lon, alt = float(st.lat_deg), float(st.lon_deg), float(st.alt_m)
        x, y, psi = float(st.x_m), float(st.y_m), float(st.psi_rad)
        u, v, r = float(st.u_m_s), float(st.v_m_s), float(st.r_rad_s)
        ax, ay = float(st.ax_m_s2), float(st.ay_m_s2)
        total = psi + u + v + r + ax + ay
        ok = (type(t) is int and type(boot_time_usec) is int and 0 <= boot_time_usec <= t < _TB_LIMIT_USEC
              and abs(lat) <= 90.0 and abs(lon) <= 180.0 and abs(alt) <= _ALT_LIM_M and abs(x) <= MAX_LOCAL_M
              and abs(y) <= MAX_LOCAL_M and total - total == 0.0)  # fmt: skip
    except (TypeError, ValueError, OverflowError):
        ok = False
    if ok:
        tb = t // 1000
    else:  # raises, naming the field, unless only the all-at-once test was too strict (a sum overflowing)
        tb, lat, lon, alt, x, y, psi, u, v, r, ax, ay = _checked_state(st, boot_time_usec)
        t = int(st.time_usec)
    c, s = math.cos(psi), math.sin(psi)
    vn, ve = c * u - s * v, s * u + c * v
    vn_cm, ve_cm = round(vn * 100.0), round(ve * 100.0)
    if abs(vn_cm) > _INT16_LIM or abs(ve_cm) > _INT16_LIM:
        raise ValueError(f"NED velocity not representable in int16 cm/s: {vn}, {ve}")
    alt_mm = round(alt * 1000.0)
    # the values in each payload's order (FramePacker.pack_wire); relative_alt = alt:
    # home taken at 0 m MSL (sea surface); HIGHRES_IMU's extension id 0 is pymavlink's default
    return [
        _PACK_GPI.pack_wire(mav, tb, round(lat * 1e7), round(lon * 1e7), alt_mm, alt_mm, vn_cm, ve_cm, 0,
                            hdg_cdeg(psi)),
        _PACK_ATT.pack_wire(mav, tb, 0.0, 0.0, wrap_pi(psi), 0.0, 0.0, r),
        _PACK_LPN.pack_wire(mav, tb, x, y, 0.0, vn, ve, 0.0),
        _PACK_IMU.pack_wire(mav, t, ax, ay, 0.0, 0.0, 0.0, r, *_IMU_ZEROS, _IMU_FIELDS, 0),
    ]  # fmt: skip


def encode_gps(mav: MAVLink, st: VesselState) -> bytes:
    """Pack GPS_RAW_INT for ``st`` (time_usec = st.time_usec).

    vel/cog are ground speed/course from the NED velocity (cog = UINT16_MAX when
    the speed rounds to 0 cm/s); yaw is the heading in cdeg with 36000 for north
    (0 means "unknown" in MAVLink); eph/epv and satellites_visible are sent as
    "unknown" (UINT16_MAX / UINT8_MAX), h_acc in mm.
    """
    t = _uint("time_usec", st.time_usec, 64)
    fix = _uint("fix_type", st.fix_type, 8)
    if fix > _GPS_FIX_MAX:
        raise ValueError(f"fix_type is not a GPS_FIX_TYPE: {fix}")
    lat = _bounded("lat_deg", st.lat_deg, 90.0)
    lon = _bounded("lon_deg", st.lon_deg, 180.0)
    alt = _bounded("alt_m", st.alt_m, _INT32_LIM / 1000.0)
    psi = finite("psi_rad", st.psi_rad)
    vn, ve = _body_to_ned(finite("u_m_s", st.u_m_s), finite("v_m_s", st.v_m_s), psi)
    vel_cm = round(math.hypot(vn, ve) * 100.0)
    if vel_cm >= _UINT16_MAX:
        raise ValueError(f"ground speed not representable in uint16 cm/s: {vel_cm}")
    cog = hdg_cdeg(math.atan2(ve, vn)) if vel_cm > 0 else _UINT16_MAX
    h_acc = finite("h_acc_m", st.h_acc_m)
    if h_acc < 0.0:
        raise ValueError(f"h_acc_m is negative: {h_acc}")
    h_acc_mm = _uint("h_acc mm", round(h_acc * 1000.0), 32)
    yaw = hdg_cdeg(psi) or 36000
    return _PACK_GPS(
        mav,
        t,
        fix,
        round(lat * 1e7),
        round(lon * 1e7),
        round(alt * 1000.0),
        _UINT16_MAX,  # eph unknown
        _UINT16_MAX,  # epv unknown
        vel_cm,
        cog,
        _UINT8_MAX,  # satellites_visible unknown
        0,  # alt_ellipsoid
        h_acc_mm,
        0,  # v_acc
        0,  # vel_acc
        0,  # hdg_acc
        yaw,
    )


def encode_heartbeat(
    mav: MAVLink,
    mav_type: int,
    autopilot: int,
    base_mode: int = 0,
    custom_mode: int = 0,
    system_status: int = mavlink2.MAV_STATE_ACTIVE,
) -> bytes:
    """Pack HEARTBEAT (e.g. mav_type=mavlink2.MAV_TYPE_SURFACE_BOAT)."""
    return _PACK_HB(
        mav,
        _uint("mav_type", mav_type, 8),
        _uint("autopilot", autopilot, 8),
        _uint("base_mode", base_mode, 8),
        _uint("custom_mode", custom_mode, 32),
        _uint("system_status", system_status, 8),
        3,  # mavlink_version: what pymavlink's heartbeat_encode sets
    )


def encode_system_time(mav: MAVLink, unix_usec: int, boot_ms: int) -> bytes:
    """Pack SYSTEM_TIME (time_unix_usec, time_boot_ms)."""
    return _PACK_SYSTIME(mav, _uint("unix_usec", unix_usec, 64), _uint("boot_ms", boot_ms, 32))


# ---------------------------------------------------------------- autopilot side: state assembly
class StateAssembler:
    """Turns decoded vessel messages into :class:`StateEstimate` samples.

    A sample is complete when a LOCAL_POSITION_NED and an ATTITUDE with the same
    ``time_boot_ms`` have both been accepted; position/velocity/heading/yaw rate
    come from these float messages (NED velocity rotated into body axes with the
    ATTITUDE yaw).  GLOBAL_POSITION_INT (preferred) / GPS_RAW_INT supply lat/lon,
    GPS_RAW_INT supplies ``fix_ok``; each must be within ``global_timeout_usec``
    of the sample stamp to be used.  The integer velocities/heading of
    GLOBAL_POSITION_INT are never used.

    Counters: ``rejected`` (a message of a used type with an invalid field; it is
    ignored), ``stale`` (halves/samples not newer than the last emitted sample,
    e.g. duplicates), ``ignored`` (BAD_DATA, UNKNOWN_*, other sources),
    ``time_resets`` (a complete sample more than ``time_reset_ms`` older than the
    last one is taken as an emulator restart and accepted).  ``feed`` never raises.
    """

    _FIX_OK = mavlink2.GPS_FIX_TYPE_3D_FIX

    def __init__(
        self,
        source_system: int | None = None,
        global_timeout_usec: int = 2_000_000,
        time_reset_ms: int = 2_000,
        max_pending: int = 8,
    ) -> None:
        self.source_system = source_system
        self.global_timeout_usec = global_timeout_usec
        self.time_reset_ms = time_reset_ms
        self.max_pending = max_pending
        self.rejected = 0
        self.stale = 0
        self.ignored = 0
        self.time_resets = 0
        self.reset()

    def reset(self) -> None:
        """Forget all buffered data (not the counters)."""
        self._pending: dict[int, list[Any]] = {}  # time_boot_ms -> [lpn, att]
        self._last_ms: int | None = None
        self._global: tuple[int, float, float] | None = None  # (t_usec, lat, lon)
        self._gps: tuple[int, int, float, float] | None = None  # (t_usec, fix, lat, lon)

    # -- entry point
    def feed(self, msg: Any) -> StateEstimate | None:
        try:
            mtype = msg.get_type()
            if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
                self.ignored += 1
                return None
            if self.source_system is not None and msg.get_srcSystem() != self.source_system:
                self.ignored += 1
                return None
            handler = self._HANDLERS.get(mtype)
            if handler is None:
                return None
            return handler(self, msg)
        except Exception:  # a malformed/hand-made object: never let it escape
            self.rejected += 1
            return None

    def feed_all(self, msgs: Iterable[Any]) -> list[StateEstimate]:
        out = []
        for m in msgs:
            est = self.feed(m)
            if est is not None:
                out.append(est)
        return out

    # -- per-type handlers (return an estimate when a sample completes)
    def _on_local_position(self, msg: Any) -> StateEstimate | None:
        if not (
            _ok(msg.x, MAX_LOCAL_M)
            and _ok(msg.y, MAX_LOCAL_M)
            and _ok(msg.vx, MAX_SPEED_M_S)
            and _ok(msg.vy, MAX_SPEED_M_S)
            and math.hypot(msg.vx, msg.vy) < MAX_SPEED_M_S
        ):
            self.rejected += 1
            return None
        return self._half(int(msg.time_boot_ms), 0, msg)

    def _on_attitude(self, msg: Any) -> StateEstimate | None:
        if not (
            _ok(msg.yaw, math.pi + _YAW_SLACK_RAD)
            and _ok(msg.yawspeed, MAX_YAW_RATE_RAD_S)
            and abs(msg.yawspeed) < MAX_YAW_RATE_RAD_S
        ):
            self.rejected += 1
            return None
        return self._half(int(msg.time_boot_ms), 1, msg)

    def _on_global_position(self, msg: Any) -> None:
        lat, lon = int(msg.lat), int(msg.lon)
        if abs(lat) > 900_000_000 or abs(lon) > 1_800_000_000:
            self.rejected += 1
            return None
        self._global = (int(msg.time_boot_ms) * 1000, lat / 1e7, lon / 1e7)
        return None

    def _on_gps_raw(self, msg: Any) -> None:
        fix, lat, lon = int(msg.fix_type), int(msg.lat), int(msg.lon)
        if not 0 <= fix <= _GPS_FIX_MAX or abs(lat) > 900_000_000 or abs(lon) > 1_800_000_000:
            self.rejected += 1
            return None
        self._gps = (int(msg.time_usec), fix, lat / 1e7, lon / 1e7)
        return None

    _HANDLERS = {
        "LOCAL_POSITION_NED": _on_local_position,
        "ATTITUDE": _on_attitude,
        "GLOBAL_POSITION_INT": _on_global_position,
        "GPS_RAW_INT": _on_gps_raw,
    }

    # -- sample pairing
    def _is_reset(self, t_ms: int) -> bool:
        return self._last_ms is not None and self._last_ms - t_ms > self.time_reset_ms

    def _half(self, t_ms: int, slot: int, msg: Any) -> StateEstimate | None:
        if self._last_ms is not None and t_ms <= self._last_ms and not self._is_reset(t_ms):
            self.stale += 1
            return None
        entry = self._pending.get(t_ms)
        if entry is None:
            entry = self._pending[t_ms] = [None, None]
            while len(self._pending) > self.max_pending:
                del self._pending[next(iter(self._pending))]
        entry[slot] = msg
        if entry[0] is None or entry[1] is None:
            return None
        del self._pending[t_ms]
        if self._is_reset(t_ms):
            self.time_resets += 1
            self._pending.clear()
        self._last_ms = t_ms
        return self._estimate(t_ms, entry[0], entry[1])

    def _recent(self, t_usec: int, sample_usec: int) -> bool:
        return abs(t_usec - sample_usec) <= self.global_timeout_usec

    def _estimate(self, t_ms: int, lpn: Any, att: Any) -> StateEstimate:
        t_usec = t_ms * 1000
        psi = wrap_pi(float(att.yaw))
        u, v = _ned_to_body(float(lpn.vx), float(lpn.vy), psi)
        lat = lon = None
        gps = self._gps if self._gps is not None and self._recent(self._gps[0], t_usec) else None
        if self._global is not None and self._recent(self._global[0], t_usec):
            lat, lon = self._global[1], self._global[2]
        elif gps is not None and gps[1] >= mavlink2.GPS_FIX_TYPE_2D_FIX:
            lat, lon = gps[2], gps[3]
        return StateEstimate(
            time_usec=t_usec,
            x_m=float(lpn.x),
            y_m=float(lpn.y),
            psi_rad=psi,
            u_m_s=u,
            v_m_s=v,
            r_rad_s=float(att.yawspeed),
            lat_deg=lat,
            lon_deg=lon,
            fix_ok=gps is not None and gps[1] >= self._FIX_OK,
        )


# ---------------------------------------------------------------- autopilot -> vessel: commands
def _command_value(name: str, value: float) -> float:
    v = finite(name, value)
    if abs(v) > 1.0:
        raise ValueError(f"{name} outside [-1, 1]: {v} (normalise() it first)")
    return v


_HIL_ZEROS = (0.0,) * 14  # controls[2:16]
_HIL_RECORD = UNPACKERS[mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS].record
_SAFETY_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
_HIL_DISARMED = mavlink2.MAV_MODE_FLAG_HIL_ENABLED


def encode_hil_actuator_controls(mav: MAVLink, cmd: HilCommand) -> bytes:
    """HIL_ACTUATOR_CONTROLS: controls[0] = thrust, controls[1] = steer, rest 0.

    mode = SAFETY_ARMED | HIL_ENABLED when ``cmd.armed`` else HIL_ENABLED; flags = 0.
    Raises ValueError on a thrust or steer not finite in [-1, 1] (never sent).
    """
    thrust, steer, t = cmd.thrust, cmd.steer, cmd.time_usec
    if not (type(thrust) is float and type(steer) is float and -1.0 <= thrust <= 1.0 and -1.0 <= steer <= 1.0):
        thrust = _command_value("thrust", thrust)
        steer = _command_value("steer", steer)
    if type(t) is not int or not 0 <= t <= _UINT64_MAX:
        t = _uint("time_usec", t, 64)
    mode = ARMED_MODE if cmd.armed else _HIL_DISARMED
    # the payload's order: time_usec, flags, controls[16], mode
    return _PACK_HIL_ACT.pack_wire(mav, t, 0, thrust, steer, *_HIL_ZEROS, mode)


def _is_type(msg: Any, mtype: str) -> bool:
    try:
        return msg.get_type() == mtype
    except Exception:
        return False


def decode_hil_actuator_controls(msg: Any) -> HilCommand | None:
    """HilCommand, or None if not a HIL_ACTUATOR_CONTROLS or controls[0..1] not finite in [-1, 1].

    A disarmed message (no MAV_MODE_FLAG_SAFETY_ARMED) decodes to thrust = steer = 0.
    """
    if type(msg) is _HIL_RECORD:  # drivers.frames' record: floats and ints as struct unpacked them
        c = msg.controls
        thrust, steer, mode = c[0], c[1], msg.mode
        if not (-1.0 <= thrust <= 1.0 and -1.0 <= steer <= 1.0):
            return None
        if mode & _SAFETY_ARMED:
            return HilCommand(msg.time_usec, thrust, steer, True)
        return HilCommand(msg.time_usec, 0.0, 0.0, False)
    if not _is_type(msg, "HIL_ACTUATOR_CONTROLS"):
        return None
    try:
        controls: Sequence[float] = msg.controls
        thrust, steer = float(controls[0]), float(controls[1])
        t_usec, mode = int(msg.time_usec), int(msg.mode)
    except Exception:
        return None
    if not (_ok(thrust, 1.0) and _ok(steer, 1.0)):
        return None
    armed = bool(mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
    if not armed:
        thrust = steer = 0.0
    return HilCommand(time_usec=t_usec, thrust=thrust, steer=steer, armed=armed)


def encode_manual_control(mav: MAVLink, target_system: int, thrust: float, steer: float) -> bytes:
    """MANUAL_CONTROL, ArduPilot Rover: y = steering, z = throttle (int16 -1000..1000), x = r = 0."""
    z = round(_command_value("thrust", thrust) * MANUAL_SCALE)
    y = round(_command_value("steer", steer) * MANUAL_SCALE)
    # x = r = buttons = 0; the extension fields at pymavlink's defaults (0)
    return _PACK_MANUAL(mav, _uint("target_system", target_system, 8), 0, y, z, 0, 0, *(0,) * 10)


def decode_manual_control(msg: Any) -> ManualControl | None:
    """ManualControl, or None if not MANUAL_CONTROL or y/z outside -1000..1000 (incl. INT16_MAX = unused)."""
    if not _is_type(msg, "MANUAL_CONTROL"):
        return None
    try:
        y, z, target = int(msg.y), int(msg.z), int(msg.target)
    except Exception:
        return None
    if abs(y) > MANUAL_SCALE or abs(z) > MANUAL_SCALE:
        return None
    return ManualControl(target_system=target, thrust=z / MANUAL_SCALE, steer=y / MANUAL_SCALE)


# ---------------------------------------------------------------- normalisation
# ---------------------------------------------------------------- stream parsing
def parse_stream(mav: MAVLink, data: bytes) -> tuple[list[Any], int]:
    """Feed ``data`` to ``mav``'s parser and drain it; returns ``(good_messages, n_bad)``.

    ``n_bad`` counts discarded chunks: BAD_DATA (bad prefix bytes, CRC/length
    errors) and UNKNOWN_<id> (never CRC-checked, so never trusted).  A trailing
    partial frame stays buffered in ``mav`` for the next call (use
    ``drivers.mav.reset_parser`` to drop it).  Never raises.
    """
    msgs: list[Any] = []
    n_bad = 0
    chunk = bytes(data)
    # every returned message consumes >= 1 byte: this bounds the loop
    budget = len(chunk) + mav.buf_len() + 2
    while budget > 0:
        budget -= 1
        available = mav.buf_len() + len(chunk)
        try:
            m = mav.parse_char(chunk)
        except Exception:
            n_bad += 1
            if mav.buf_len() >= available:  # no progress: drop the buffer
                reset_parser(mav)
            chunk = b""
            continue
        chunk = b""
        if m is None:
            break
        if _usable(m):
            msgs.append(m)
        else:
            n_bad += 1
    return msgs, n_bad


def _usable(m) -> bool:
    """Not BAD_DATA, and not UNKNOWN_<id> (those come back before the CRC check)."""
    mtype = m.get_type()
    return mtype != "BAD_DATA" and not mtype.startswith("UNKNOWN")


def decode_frames(mav: MAVLink, frames: Iterable[bytes]) -> tuple[list[Any], int]:
    """Decode whole MAVLink 2 frames one by one; ``(good_messages, n_bad)``.

    For frames split by their headers (``drivers.mavlink_link.v2_frames``):
    the same messages, field for field, and the same count as
    :func:`parse_stream` of their concatenation gives, without its byte-buffer
    bookkeeping. The hot-path types (``drivers.frames.FAST_TYPES``) come back
    as light records (``drivers.frames.Record``: the same attributes and
    ``get_*`` accessors, no message object); the others, and signed frames, are
    pymavlink's messages. ``mav``'s partial-frame buffer is not touched. Never raises.
    """
    return _decode_frames(mav, frames)
