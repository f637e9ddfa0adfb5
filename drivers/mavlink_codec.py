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

Time stamps: every message of one state sample we send carries the same stamp,
derived from ``VesselState.time_usec``: ``time_boot_ms = time_usec // 1000`` in
GLOBAL_POSITION_INT / ATTITUDE / LOCAL_POSITION_NED and ``time_usec`` itself in
HIGHRES_IMU / GPS_RAW_INT.  The receiver does not rely on it: a real vessel
(ArduPilot) sends position and attitude in separate streams, each stamped when
sent, so the assembler keeps the latest of each quantity with its own stamp
(estimate stamps have 1 ms resolution).

Distrust of received data: pymavlink decodes UNKNOWN_<id> before any CRC check,
does not check payload length (short payloads are zero padded) and a corrupted
frame passes CRC-16 about once in 30,000; duplicates are not dropped.  Hence
every field that is acted upon is range checked, UNKNOWN/BAD_DATA are discarded
and the assembler drops a quantity's message that is not newer than its last.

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
from drivers.geodesy import LocalTangentPlane
from drivers.mav import FramePacker, MAVLink, mavlink2, pack, reset_parser

__all__ = [
    "ARMED_MODE",
    "HilCommand",
    "ManualControl",
    "MAX_LOCAL_M",
    "MAX_SPEED_M_S",
    "MAX_YAW_RATE_RAD_S",
    "POSITION_SOURCES",
    "StateAssembler",
    "StateEstimate",
    "VesselState",
    "decode_hil_actuator_controls",
    "hil_actuator_values",
    "decode_manual_control",
    "denormalise",
    "encode_gps",
    "encode_heartbeat",
    "encode_hil_actuator_controls",
    "encode_hil_actuator_values",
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

#: where the autopilot's position comes from (hil.position_source)
POSITION_SOURCES = frozenset({"local", "global"})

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
@dataclass(slots=True, unsafe_hash=True)
class StateEstimate:
    """One state sample: the latest position, velocity, attitude and fix the
    vessel sent (:class:`StateAssembler`), each with its own stamp and arrival.

    Treated as immutable (``dataclasses.replace`` for a changed copy) but not
    frozen: the autopilot builds one per state on lockstep's critical path,
    and a frozen dataclass's ``__init__`` (an ``object.__setattr__`` per
    field) took 3 us of the 0.4 us a plain one takes.

    ``time_usec`` is the sample's stamp, the newer of ``pos_time_usec`` and
    ``att_time_usec`` (vessel boot clock, 1 ms resolution); the ``*_rx_s`` are
    arrival times on the receiver's clock (see :class:`StateAssembler`), from
    which the autopilot judges each quantity's freshness. The trailing fields
    default to "the sample's own stamp" for samples built by hand.
    """

    time_usec: int
    x_m: float
    y_m: float
    psi_rad: float  # wrapped to [-pi, pi)
    u_m_s: float
    v_m_s: float
    r_rad_s: float
    lat_deg: float | None  # None: no recent valid global position
    lon_deg: float | None
    fix_ok: bool  # a recent GPS_RAW_INT with fix_type >= 3D
    pos_time_usec: int | None = None  # stamp of the position and velocity (None: time_usec)
    att_time_usec: int | None = None  # stamp of heading and yaw rate (None: time_usec)
    pos_rx_s: float = math.nan  # arrival of the position (nan: unknown)
    att_rx_s: float = math.nan  # arrival of the attitude
    fix_rx_s: float = math.nan  # arrival of the last GPS_RAW_INT (nan: none yet)
    fix_type: int = -1  # its fix_type (-1: none yet)
    # stamp of lat/lon when they come from GLOBAL_POSITION_INT (None: from GPS_RAW_INT,
    # whose time_usec may be UNIX time; its arrival fix_rx_s tells its age then)
    global_time_usec: int | None = None

    @property
    def pos_stamp_usec(self) -> int:
        return self.time_usec if self.pos_time_usec is None else self.pos_time_usec

    @property
    def att_stamp_usec(self) -> int:
        return self.time_usec if self.att_time_usec is None else self.att_time_usec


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
    if type(x) is float:  # a decoded field (every state frame's): NaN and inf fail the comparison
        return -limit <= x <= limit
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
_WRAP_MS = _UINT32_MAX + 1  # time_boot_ms wraps here (49.7 days)
_WRAP_WINDOW_MS = 60_000  # how close to the wrap a stamp is taken as crossing it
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


def encode_gps(
    mav: MAVLink,
    st: VesselState,
    *,
    hdop: float | None = None,
    vdop: float | None = None,
    satellites: int | None = None,
    v_acc_m: float | None = None,
    vel_acc_m_s: float | None = None,
    hdg_acc_deg: float | None = None,
) -> bytes:
    """Pack GPS_RAW_INT for ``st`` (time_usec = st.time_usec: the fix's time).

    vel/cog are ground speed/course from the NED velocity (cog = UINT16_MAX when
    the speed rounds to 0 cm/s); yaw is the heading in cdeg with 36000 for north
    (0 means "unknown" in MAVLink). The receiver's quality, each None for
    "unknown" as common.xml spells it: eph/epv = HDOP/VDOP x 100 (UINT16_MAX
    unknown), satellites_visible (UINT8_MAX unknown); h_acc (from
    ``st.h_acc_m``), v_acc in mm, vel_acc in mm/s, hdg_acc in degE5, where 0
    would read as perfect: an unknown one is sent as 0 only because the field
    has no other way to say it, and a known positive one is at least 1.
    """
    def _quality(name: str, value: float | None, scale: float, unknown: int, bits: int, top: int | None = None) -> int:
        """A GPS_RAW_INT quality field: ``value * scale`` rounded, ``unknown`` for
        None; at least 1 when the value is positive (0 would read as perfect or as
        not reported), at most ``top`` (the largest value that is not ``unknown``)."""
        if value is None:
            return unknown
        v = finite(name, value)
        if v < 0.0:
            raise ValueError(f"{name} is negative: {v}")
        q = max(1, round(v * scale)) if v > 0.0 else 0
        return _uint(name, min(q, top if top is not None else (1 << bits) - 1), bits)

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
        _quality("hdop", hdop, 100.0, _UINT16_MAX, 16, _UINT16_MAX - 1),  # eph
        _quality("vdop", vdop, 100.0, _UINT16_MAX, 16, _UINT16_MAX - 1),  # epv
        vel_cm,
        cog,
        _quality("satellites", satellites, 1.0, _UINT8_MAX, 8, _UINT8_MAX - 1),
        0,  # alt_ellipsoid
        h_acc_mm,
        _quality("v_acc_m", v_acc_m, 1000.0, 0, 32),
        _quality("vel_acc_m_s", vel_acc_m_s, 1000.0, 0, 32),
        _quality("hdg_acc_deg", hdg_acc_deg, 1e5, 0, 32),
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
    """Turns decoded vessel messages into :class:`StateEstimate` samples, as
    real vessels send them.

    It keeps the latest accepted value of each quantity, with the vessel's
    stamp and the arrival time of the message that carried it:

    * position and velocity: LOCAL_POSITION_NED (``position_source="local"``,
      float m and m/s in the vessel's local frame, whose origin is the
      vessel's EKF origin) or GLOBAL_POSITION_INT (``"global"``: WGS-84
      lat/lon converted to NED around ``origin``, the configured origin, with
      drivers/geodesy.py; velocity in cm/s, heading not used);
    * attitude and yaw rate: ATTITUDE;
    * the fix: GPS_RAW_INT's fix_type, lat/lon (its ``time_usec`` may be UNIX
      time or boot time, so its age is judged by arrival, never by comparing
      it with ``time_boot_ms``);
    * lat/lon of GLOBAL_POSITION_INT in "local" mode (the supervisor places the
      vessel's local origin with it once).

    A sample is the latest of each: :meth:`update` takes one message,
    :meth:`estimate` builds the sample once position and attitude have both
    been seen; :meth:`feed` does both per message. No stamp has to match
    another, and how the frames are packed into datagrams does not matter.
    The sample's ``time_usec`` is the newer of its position and attitude
    stamps; with our emulator (every frame of a sample with one
    ``time_boot_ms``, in one datagram) the sample after a datagram is exactly
    the one the former stamp-pairing assembler gave.

    Arrival times (``rx_s``) are on the caller's clock (the autopilot passes
    its loop's clock); without one, the vessel's own clock stands in: the
    newest ``time_boot_ms`` accepted so far, so lockstep stays repeatable.
    ``fix_ok`` is a 3D fix (or better) from a GPS_RAW_INT that arrived within
    ``global_timeout_usec`` of the newest arrival; lat/lon of "local" mode
    come from a GLOBAL_POSITION_INT stamped within that much of the position
    (both are the vessel's boot clock), else from a 2D-or-better GPS_RAW_INT.

    Counters: ``rejected`` (a message of a used type with an invalid field; it
    is ignored), ``stale`` (a quantity's message not newer than the last one
    accepted, e.g. duplicates), ``ignored`` (BAD_DATA, UNKNOWN_*, other
    sources), ``time_resets`` (a stamp more than ``time_reset_ms`` older than
    its quantity's last is taken as a vessel restart: everything is
    forgotten and the message accepted), ``ahead`` (a stamp the ``ahead_of``
    check refuses: with a clock, ``ahead_of(stamp_usec, rx_s)`` says whether a
    stamp is too far ahead of the vessel's clock as estimated, the realtime
    loop's mission clock; such a message is ignored, so one spoofed future
    stamp cannot make every true one after it look old; without a clock, the
    check is called with ``rx_s`` None: lockstep's "beyond the next step").
    ``last_stale_ms`` is the stamp of the last ``stale`` message (lockstep
    answers a repeat of the state it answered again). Without a clock a
    GPS_RAW_INT older than the last one, or the same frame again (time_usec
    and sequence number), is a repeat (a re-sent, duplicated or reordered
    datagram) and does not refresh the fix.
    ``feed`` and ``update`` never raise.
    """

    _FIX_OK = mavlink2.GPS_FIX_TYPE_3D_FIX
    _FIX_2D = mavlink2.GPS_FIX_TYPE_2D_FIX

    def __init__(
        self,
        source_system: int | None = None,
        global_timeout_usec: int = 2_000_000,
        time_reset_ms: int = 2_000,
        position_source: str = "local",
        origin: tuple[float, float, float] | None = None,
    ) -> None:
        if position_source not in POSITION_SOURCES:
            raise ValueError(f"position_source must be one of {sorted(POSITION_SOURCES)}, got {position_source!r}")
        if position_source == "global" and origin is None:
            raise ValueError("position_source 'global' needs the origin (lat_deg, lon_deg, alt_m)")
        self.source_system = source_system
        self.global_timeout_usec = global_timeout_usec
        self.time_reset_ms = time_reset_ms
        self.position_source = position_source
        self.plane = LocalTangentPlane(*origin) if origin is not None else None
        self.rejected = 0
        self.stale = 0
        self.ignored = 0
        self.time_resets = 0
        self.ahead = 0
        self.ahead_of = None  # (stamp_usec, rx_s) -> bool: refuse a stamp ahead of the vessel's clock
        self.last_stale_ms = -1  # the stamp of the last message counted ``stale`` (lockstep re-answers)
        self._boot_hi = 0  # the newest time_boot_ms seen, unwrapped (:meth:`_unwrap`)
        self.last_rejected = ""  # what the last refused message had wrong (:meth:`_bad`)
        self._handlers = dict(self._HANDLERS)
        if position_source == "global":
            self._handlers["GLOBAL_POSITION_INT"] = StateAssembler._on_global_as_position
            self._handlers["LOCAL_POSITION_NED"] = StateAssembler._on_unused
        self.reset()

    def reset(self) -> None:
        """Forget all buffered data (not the counters)."""
        self._pos: tuple | None = None  # (t_ms, x, y, vn, ve, rx_s)
        self._att: tuple | None = None  # (t_ms, yaw, yawspeed, rx_s)
        self._global: tuple | None = None  # (t_ms, lat, lon)
        self._gps: tuple | None = None  # (rx_s or None, fix, lat, lon, time_usec, seq)
        self._boot_ms: int | None = None  # newest time_boot_ms accepted (the vessel's clock)
        self._rx: float = 0.0  # newest arrival

    # -- what is there (for error messages)
    @property
    def position_message(self) -> str:
        return "LOCAL_POSITION_NED" if self.position_source == "local" else "GLOBAL_POSITION_INT"

    def missing(self) -> list[str]:
        """The messages a sample still lacks (position, attitude), by name."""
        out = []
        if self._pos is None:
            out.append(self.position_message)
        if self._att is None:
            out.append("ATTITUDE")
        return out

    @property
    def fix_type(self) -> int | None:
        """The last GPS_RAW_INT's fix_type (None: none received)."""
        return None if self._gps is None else self._gps[1]

    # -- entry points
    def update(self, msg: Any, rx_s: float | None = None) -> bool:
        """Take one message; True when it updated position or attitude."""
        try:
            mtype = msg.get_type()
            if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
                self.ignored += 1
                return False
            if self.source_system is not None and msg.get_srcSystem() != self.source_system:
                self.ignored += 1
                return False
            handler = self._handlers.get(mtype)
            if handler is None:
                return False
            return handler(self, msg, rx_s)
        except Exception:  # a malformed/hand-made object: never let it escape
            self.rejected += 1
            return False

    def feed(self, msg: Any, rx_s: float | None = None) -> StateEstimate | None:
        """:meth:`update`, and the new sample when position or attitude changed."""
        return self.estimate() if self.update(msg, rx_s) else None

    def feed_all(self, msgs: Iterable[Any], rx_s: float | None = None) -> list[StateEstimate]:
        """:meth:`update` with each message (one batch: a datagram, a poll of
        the link), then ``[the sample]`` if position or attitude changed, else []."""
        changed = False
        for m in msgs:
            changed = self.update(m, rx_s) or changed
        est = self.estimate() if changed else None
        return [] if est is None else [est]

    # -- stamps and arrival
    def _arrival(self, rx_s: float | None, t_ms: int | None = None) -> float | None:
        """The arrival time of a message (stamped ``t_ms``, or None for one
        without a boot stamp). Without a clock a message with no stamp of its
        own (GPS_RAW_INT) takes the next stamp accepted: None until then."""
        if rx_s is None:
            if t_ms is None:
                return None
            if self._boot_ms is None or t_ms > self._boot_ms:
                self._boot_ms = t_ms
            rx_s = self._boot_ms / 1000.0
            gps = self._gps
            if gps is not None and gps[0] is None:
                self._gps = (rx_s, *gps[1:])
        if rx_s > self._rx:
            self._rx = rx_s
        return rx_s

    def _bad(self, msg: Any, fields, otherwise: str) -> None:
        """A message refused for a value out of range: counted, and named (``last_rejected``:
        "ATTITUDE yaw nan", the first field found bad, or ``otherwise``) for the alarm."""
        self.rejected += 1
        what = otherwise
        for name, limit in fields:
            if not _ok(getattr(msg, name, None), limit):
                what = f"{name} {getattr(msg, name, None)!r} (limit {limit:g})"
                break
        self.last_rejected = f"{msg.get_type()} {what}".rstrip()

    def _unwrap(self, raw_ms: int) -> int:
        """``time_boot_ms`` on a clock that does not wrap. The field is a uint32 and wraps
        after 49.7 days of a vessel's uptime: taken as it is, the wrap looked like the
        vessel's clock going back 4294967 s (a restart: everything forgotten, a failsafe).
        A stamp within a minute past zero while the newest is within a minute of the wrap
        is the next era (and one from just before it, come late, the era before); any other
        stamp behind the newest is what it was, a restart or a late message."""
        hi = self._boot_hi
        era = hi - hi % _WRAP_MS
        t = era + raw_ms
        low, top = hi % _WRAP_MS, _WRAP_MS - _WRAP_WINDOW_MS
        if raw_ms < _WRAP_WINDOW_MS and low > top:
            t += _WRAP_MS
        elif era and raw_ms > top and low < _WRAP_WINDOW_MS:
            t -= _WRAP_MS
        if t > hi or t < hi - self.time_reset_ms:  # newer, or a restart: the clock's era follows
            self._boot_hi = t
        return t

    def _newer(self, last: tuple | None, t_ms: int, count: bool = True, rx_s: float | None = None) -> bool:
        """Whether a quantity's message stamped ``t_ms`` is to be taken (a
        vessel restart forgets everything first; a stamp ahead of the vessel's
        clock is refused)."""
        if self.ahead_of is not None and self.ahead_of(t_ms * 1000, rx_s):
            self.ahead += 1
            return False
        if last is None or t_ms > last[0]:
            return True
        if last[0] - t_ms > self.time_reset_ms:
            self.time_resets += 1
            self.reset()
            return True
        self.stale += count
        self.last_stale_ms = t_ms
        return False

    # -- per-type handlers
    def _on_local_position(self, msg: Any, rx_s: float | None) -> bool:
        if not (
            _ok(msg.x, MAX_LOCAL_M)
            and _ok(msg.y, MAX_LOCAL_M)
            and _ok(msg.vx, MAX_SPEED_M_S)
            and _ok(msg.vy, MAX_SPEED_M_S)
            and math.hypot(msg.vx, msg.vy) < MAX_SPEED_M_S
        ):
            self._bad(msg, (("x", MAX_LOCAL_M), ("y", MAX_LOCAL_M), ("vx", MAX_SPEED_M_S), ("vy", MAX_SPEED_M_S)),
                      f"speed {math.hypot(msg.vx, msg.vy):.3g} m/s over {MAX_SPEED_M_S:g}")
            return False
        t_ms = self._unwrap(int(msg.time_boot_ms))
        if not self._newer(self._pos, t_ms, rx_s=rx_s):
            return False
        rx = self._arrival(rx_s, t_ms)
        self._pos = (t_ms, float(msg.x), float(msg.y), float(msg.vx), float(msg.vy), rx)
        return True

    def _on_attitude(self, msg: Any, rx_s: float | None) -> bool:
        if not (
            _ok(msg.yaw, math.pi + _YAW_SLACK_RAD)
            and _ok(msg.yawspeed, MAX_YAW_RATE_RAD_S)
            and abs(msg.yawspeed) < MAX_YAW_RATE_RAD_S
        ):
            self._bad(msg, (("yaw", math.pi + _YAW_SLACK_RAD), ("yawspeed", MAX_YAW_RATE_RAD_S)),
                      f"yawspeed {msg.yawspeed!r} at its limit {MAX_YAW_RATE_RAD_S:g}")
            return False
        t_ms = self._unwrap(int(msg.time_boot_ms))
        if not self._newer(self._att, t_ms, rx_s=rx_s):
            return False
        rx = self._arrival(rx_s, t_ms)
        self._att = (t_ms, float(msg.yaw), float(msg.yawspeed), rx)
        return True

    def _global_fields(self, msg: Any) -> tuple[int, int, int] | None:
        lat, lon = int(msg.lat), int(msg.lon)
        if abs(lat) > 900_000_000 or abs(lon) > 1_800_000_000:
            self._bad(msg, (("lat", 900_000_000), ("lon", 1_800_000_000)), "")
            return None
        return self._unwrap(int(msg.time_boot_ms)), lat, lon

    def _on_global_position(self, msg: Any, rx_s: float | None) -> bool:
        g = self._global_fields(msg)
        if g is not None and self._newer(self._global, g[0], count=False, rx_s=rx_s):
            self._arrival(rx_s, g[0])
            self._global = (g[0], g[1] / 1e7, g[2] / 1e7)
        return False

    def _on_global_as_position(self, msg: Any, rx_s: float | None) -> bool:
        g = self._global_fields(msg)
        if g is None:
            return False
        vn, ve = int(msg.vx) / 100.0, int(msg.vy) / 100.0
        if not math.hypot(vn, ve) < MAX_SPEED_M_S:
            self._bad(msg, (), f"speed {math.hypot(vn, ve):.3g} m/s over {MAX_SPEED_M_S:g}")
            return False
        t_ms, lat, lon = g[0], g[1] / 1e7, g[2] / 1e7
        if not self._newer(self._pos, t_ms, rx_s=rx_s):
            return False
        n, e, _ = self.plane.geodetic_to_ned(lat, lon)
        rx = self._arrival(rx_s, t_ms)
        self._global = (t_ms, lat, lon)
        self._pos = (t_ms, n, e, vn, ve, rx)
        return True

    def _on_gps_raw(self, msg: Any, rx_s: float | None) -> bool:
        fix, lat, lon = int(msg.fix_type), int(msg.lat), int(msg.lon)
        if not 0 <= fix <= _GPS_FIX_MAX or abs(lat) > 900_000_000 or abs(lon) > 1_800_000_000:
            self._bad(msg, (("lat", 900_000_000), ("lon", 1_800_000_000)), f"fix_type {fix}")
            return False
        t_us = int(msg.time_usec)
        gps = self._gps
        if rx_s is None and gps is not None and 0 <= gps[4] - t_us <= self.time_reset_ms * 1000:
            # on the vessel's clock, the fix held again (a duplicated or re-sent datagram, or a new
            # frame of it: a vessel paused for a second sends its last fix before the state it
            # re-sends) or an older one is no fresh fix: its arrival stays the first one's
            return False
        late = rx_s is None and self._boot_ms is not None and t_us == self._boot_ms * 1000
        # on the vessel's clock, the fix of the sample already taken (its own frame lost, come re-sent
        # after the sample's): it arrived with that sample, and completes it (lockstep waits for it)
        self._gps = (t_us / 1e6 if late else self._arrival(rx_s), fix, lat / 1e7, lon / 1e7, t_us)
        return late

    def _on_unused(self, msg: Any, rx_s: float | None) -> bool:
        return False

    _HANDLERS = {
        "LOCAL_POSITION_NED": _on_local_position,
        "ATTITUDE": _on_attitude,
        "GLOBAL_POSITION_INT": _on_global_position,
        "GPS_RAW_INT": _on_gps_raw,
    }

    # -- the sample
    def estimate(self) -> StateEstimate | None:
        """The latest of each quantity as one sample; None until position and
        attitude have both been received."""
        pos, att = self._pos, self._att
        if pos is None or att is None:
            return None
        timeout_us = self.global_timeout_usec
        gps = self._gps
        if gps is not None and gps[0] is not None and (self._rx - gps[0]) * 1e6 > timeout_us:
            gps = None
        lat = lon = g_us = None
        g = self._global
        if g is not None and abs(g[0] - pos[0]) * 1000 <= timeout_us:
            lat, lon, g_us = g[1], g[2], g[0] * 1000
        elif gps is not None and gps[1] >= self._FIX_2D:
            lat, lon = gps[2], gps[3]
        psi = wrap_pi(att[1])
        u, v = _ned_to_body(pos[3], pos[4], psi)
        return StateEstimate(
            (pos[0] if pos[0] >= att[0] else att[0]) * 1000,
            pos[1],
            pos[2],
            psi,
            u,
            v,
            att[2],
            lat,
            lon,
            gps is not None and gps[1] >= self._FIX_OK,
            pos[0] * 1000,
            att[0] * 1000,
            pos[5],
            att[3],
            math.nan if self._gps is None or self._gps[0] is None else self._gps[0],
            -1 if self._gps is None else self._gps[1],
            g_us,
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


def encode_hil_actuator_controls(mav: MAVLink, cmd: HilCommand, flags: int = 0) -> bytes:
    """HIL_ACTUATOR_CONTROLS: controls[0] = thrust, controls[1] = steer, rest 0.

    mode = SAFETY_ARMED | HIL_ENABLED when ``cmd.armed`` else HIL_ENABLED;
    ``flags``: HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP (1) in lockstep, else 0.
    Raises ValueError on a thrust or steer not finite in [-1, 1] (never sent).
    """
    return encode_hil_actuator_values(mav, cmd.time_usec, cmd.thrust, cmd.steer, flags, cmd.armed)


def encode_hil_actuator_values(mav: MAVLink, t: int, thrust: float, steer: float, flags: int = 0,
                               armed: bool = True) -> bytes:
    """:func:`encode_hil_actuator_controls` of ``HilCommand(t, thrust, steer, armed)``
    without making the HilCommand (the autopilot's every step); the same checks, the same bytes."""
    if not (type(thrust) is float and type(steer) is float and -1.0 <= thrust <= 1.0 and -1.0 <= steer <= 1.0):
        thrust = _command_value("thrust", thrust)
        steer = _command_value("steer", steer)
    if type(t) is not int or not 0 <= t <= _UINT64_MAX:
        t = _uint("time_usec", t, 64)
    if type(flags) is not int or not 0 <= flags <= _UINT64_MAX:
        flags = _uint("flags", flags, 64)
    mode = ARMED_MODE if armed else _HIL_DISARMED
    # the payload's order: time_usec, flags, controls[16], mode
    return _PACK_HIL_ACT.pack_wire(mav, t, flags, thrust, steer, *_HIL_ZEROS, mode)


def _is_type(msg: Any, mtype: str) -> bool:
    try:
        return msg.get_type() == mtype
    except Exception:
        return False


def hil_actuator_values(msg: Any) -> tuple[int, float, float] | None:
    """:func:`decode_hil_actuator_controls` as ``(time_usec, thrust, steer)`` (the
    vessel's every lockstep step): the same checks and values, no HilCommand made."""
    if type(msg) is _HIL_RECORD:
        c = msg.controls
        thrust, steer = c[0], c[1]
        if not (-1.0 <= thrust <= 1.0 and -1.0 <= steer <= 1.0):
            return None
        if msg.mode & _SAFETY_ARMED:
            return msg.time_usec, thrust, steer
        return msg.time_usec, 0.0, 0.0
    c = decode_hil_actuator_controls(msg)
    return None if c is None else (c.time_usec, c.thrust, c.steer)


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


# ---------------------------------------------------------------- autopilot <-> vessel: the vessel link
# What a companion autopilot says to a vessel besides its commands (requests
# for streams, parameters, arming and mode) and what it reads back (HEARTBEAT,
# COMMAND_ACK, PARAM_VALUE). Not on the hot path: pymavlink's message classes.
__all__ += [
    "CommandAck",
    "ParamValue",
    "VesselHeartbeat",
    "decode_command_ack",
    "decode_heartbeat",
    "decode_param_value",
    "encode_arm",
    "encode_command_long",
    "encode_param_request_read",
    "encode_request_data_stream",
    "encode_set_message_interval",
    "encode_set_mode",
    "enum_name",
    "result_text",
]

#: the MAVLink data streams of REQUEST_DATA_STREAM that carry what the autopilot needs
#: (ArduPilot: POSITION = GLOBAL_POSITION_INT, LOCAL_POSITION_NED; EXTRA1 = ATTITUDE;
#: EXTENDED_STATUS = GPS_RAW_INT, SYS_STATUS)
STREAM_OF_MESSAGE = {
    "LOCAL_POSITION_NED": mavlink2.MAV_DATA_STREAM_POSITION,
    "GLOBAL_POSITION_INT": mavlink2.MAV_DATA_STREAM_POSITION,
    "ATTITUDE": mavlink2.MAV_DATA_STREAM_EXTRA1,
    "GPS_RAW_INT": mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS,
}
__all__ += ["STREAM_OF_MESSAGE"]


def enum_name(enum: str, value: int, prefix: str | None = None) -> str:
    """The MAVLink name of an enum value, without its prefix: ``enum_name("MAV_TYPE", 11)``
    is "SURFACE_BOAT"; an unknown value is "<enum> <value>"."""
    entry = mavlink2.enums.get(enum, {}).get(value)
    if entry is None or entry.name.endswith("_ENUM_END"):
        return f"{enum} {value}"
    p = (prefix if prefix is not None else enum) + "_"
    return entry.name[len(p):] if entry.name.startswith(p) else entry.name


_RESULT_WORDS = {
    mavlink2.MAV_RESULT_ACCEPTED: "accepted",
    mavlink2.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected (try again later)",
    mavlink2.MAV_RESULT_DENIED: "denied",
    mavlink2.MAV_RESULT_UNSUPPORTED: "unsupported (the vessel does not know this command)",
    mavlink2.MAV_RESULT_FAILED: "failed",
    mavlink2.MAV_RESULT_IN_PROGRESS: "in progress",
}


def result_text(result: int | None) -> str:
    """A COMMAND_ACK result in words; None is "no answer"."""
    if result is None:
        return "no answer"
    return _RESULT_WORDS.get(result, f"result {result}")


@dataclass(frozen=True, slots=True)
class VesselHeartbeat:
    """A decoded HEARTBEAT: what the vessel is and what state it is in."""

    system: int
    component: int
    mav_type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def type_name(self) -> str:
        return enum_name("MAV_TYPE", self.mav_type)

    @property
    def autopilot_name(self) -> str:
        return enum_name("MAV_AUTOPILOT", self.autopilot)


def decode_heartbeat(msg: Any) -> VesselHeartbeat | None:
    """VesselHeartbeat of a HEARTBEAT (None for anything else or bad fields)."""
    if not _is_type(msg, "HEARTBEAT"):
        return None
    try:
        hb = VesselHeartbeat(int(msg.get_srcSystem()), int(msg.get_srcComponent()), int(msg.type),
                             int(msg.autopilot), int(msg.base_mode), int(msg.custom_mode), int(msg.system_status))
    except Exception:
        return None
    if not (0 <= hb.mav_type <= 255 and 0 <= hb.autopilot <= 255 and 0 <= hb.base_mode <= 255):
        return None
    return hb


@dataclass(frozen=True, slots=True)
class CommandAck:
    system: int  # who answered
    command: int
    result: int
    target_system: int
    target_component: int


def decode_command_ack(msg: Any) -> CommandAck | None:
    """CommandAck of a COMMAND_ACK. target_system/component are MAVLink 2
    extensions: 0 when the sender leaves them out (then the ack is for anyone)."""
    if not _is_type(msg, "COMMAND_ACK"):
        return None
    try:
        return CommandAck(int(msg.get_srcSystem()), int(msg.command), int(msg.result),
                          int(getattr(msg, "target_system", 0) or 0), int(getattr(msg, "target_component", 0) or 0))
    except Exception:
        return None


@dataclass(frozen=True, slots=True)
class ParamValue:
    system: int
    name: str
    value: float


def decode_param_value(msg: Any) -> ParamValue | None:
    """ParamValue of a PARAM_VALUE (name without its NUL padding); None if not finite."""
    if not _is_type(msg, "PARAM_VALUE"):
        return None
    try:
        name = msg.param_id
        if isinstance(name, bytes):
            name = name.decode("ascii", "replace")
        value = float(msg.param_value)
        system = int(msg.get_srcSystem())
    except Exception:
        return None
    if not math.isfinite(value):
        return None
    return ParamValue(system, str(name).rstrip("\x00"), value)


def encode_command_long(mav: MAVLink, target_system: int, target_component: int, command: int,
                        params: Sequence[float] = (), confirmation: int = 0) -> bytes:
    """COMMAND_LONG with up to seven params (the rest 0)."""
    p = [finite(f"param{i + 1}", float(v)) for i, v in enumerate(params)]
    if len(p) > 7:
        raise ValueError(f"COMMAND_LONG takes 7 params, got {len(p)}")
    p += [0.0] * (7 - len(p))
    return pack(mav, mavlink2.MAVLink_command_long_message(
        _uint("target_system", target_system, 8), _uint("target_component", target_component, 8),
        _uint("command", command, 16), _uint("confirmation", confirmation, 8), *p))


def encode_set_message_interval(mav: MAVLink, target_system: int, target_component: int, message_id: int,
                                rate_hz: float) -> bytes:
    """MAV_CMD_SET_MESSAGE_INTERVAL (511): param1 the message id, param2 the interval in us."""
    rate = finite("rate_hz", rate_hz)
    if rate <= 0:
        raise ValueError(f"rate_hz must be > 0: {rate}")
    return encode_command_long(mav, target_system, target_component, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                               (message_id, round(1e6 / rate)))


def encode_request_data_stream(mav: MAVLink, target_system: int, target_component: int, stream_id: int,
                               rate_hz: float, start: bool = True) -> bytes:
    """REQUEST_DATA_STREAM (deprecated by MAVLink, still what ArduPilot's SRn_ streams answer)."""
    rate = max(1, min(0xFFFF, round(finite("rate_hz", rate_hz))))
    return pack(mav, mavlink2.MAVLink_request_data_stream_message(
        _uint("target_system", target_system, 8), _uint("target_component", target_component, 8),
        _uint("stream_id", stream_id, 8), rate, 1 if start else 0))


def encode_param_request_read(mav: MAVLink, target_system: int, target_component: int, name: str) -> bytes:
    """PARAM_REQUEST_READ by name (param_index -1)."""
    if not name or len(name) > 16 or not name.isascii():
        raise ValueError(f"parameter name must be 1..16 ASCII characters: {name!r}")
    return pack(mav, mavlink2.MAVLink_param_request_read_message(
        _uint("target_system", target_system, 8), _uint("target_component", target_component, 8),
        name.encode("ascii"), -1))


def encode_arm(mav: MAVLink, target_system: int, target_component: int, arm: bool = True) -> bytes:
    """MAV_CMD_COMPONENT_ARM_DISARM (400), param1 1 to arm, 0 to disarm."""
    return encode_command_long(mav, target_system, target_component, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                               (1.0 if arm else 0.0,))


def encode_set_mode(mav: MAVLink, target_system: int, target_component: int, custom_mode: int) -> bytes:
    """MAV_CMD_DO_SET_MODE (176): param1 MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 the custom mode."""
    return encode_command_long(mav, target_system, target_component, mavlink2.MAV_CMD_DO_SET_MODE,
                               (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, _uint("custom_mode", custom_mode, 32)))

#: the ArduPilot parameter suffix of each stream (SRn_<suffix>, MAVn_<suffix> in 4.7+)
STREAM_PARAM = {
    mavlink2.MAV_DATA_STREAM_POSITION: "POSITION",
    mavlink2.MAV_DATA_STREAM_EXTRA1: "EXTRA1",
    mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS: "EXT_STAT",
}
__all__ += ["STREAM_PARAM", "rover_mode_name", "rover_mode_number"]


def _rover_modes() -> dict[int, str]:
    from drivers import mav  # pymavlink's mavutil holds ArduPilot's mode tables (loaded on first use)

    return mav.mavutil.mode_mapping_rover


def rover_mode_name(custom_mode: int) -> str:
    """ArduPilot Rover's name of a custom mode (pymavlink's table): 0 -> "MANUAL", 4 -> "HOLD"."""
    return _rover_modes().get(custom_mode, f"mode {custom_mode}")


def rover_mode_number(name: str) -> int | None:
    """The custom mode number of a Rover mode name (None: not a Rover mode)."""
    for n, m in _rover_modes().items():
        if m == name.upper():
            return n
    return None
