"""Which vessel the emulator plays on the wire (``hil.vessel_profile``).

The plant, the sensors and the recording are the same under every profile;
what differs is what a ground station or an autopilot sees and what the
vessel obeys:

``hil`` (default)
    Our HIL vessel: HEARTBEAT MAV_AUTOPILOT_GENERIC, base_mode HIL_ENABLED |
    SAFETY_ARMED | CUSTOM_MODE_ENABLED, custom_mode 0, ACTIVE: armed and
    taking commands from the start. The state stream (one datagram per INS
    sample, every message stamped with the sample's time) is the scenario's,
    lockstep depends on it: a SET_MESSAGE_INTERVAL is ACCEPTED when it asks
    for no more than is published, DENIED above (or to stop a message).
    Arming is ACCEPTED (it is armed), disarming and other modes UNSUPPORTED.

``ardupilot-rover`` (real time only)
    ArduPilot Rover (boat frame) as its source has it (Rover/GCS_Mavlink.cpp,
    libraries/GCS_MAVLink/GCS_Common.cpp): HEARTBEAT MAV_AUTOPILOT_ARDUPILOTMEGA,
    base_mode CUSTOM_MODE_ENABLED | SAFETY_ARMED when armed |
    MANUAL_INPUT_ENABLED in the modes with pilot input, custom_mode the
    Rover mode number, STANDBY disarmed, ACTIVE armed, CRITICAL in a
    failsafe. Telemetry in independent streams at Rover's default rates
    (``[hil.rover]``), each message its own datagram stamped with the
    vessel's millis when it is sent, rates set per message
    (MAV_CMD_SET_MESSAGE_INTERVAL) or per stream (REQUEST_DATA_STREAM).
    MANUAL_CONTROL only from SYSID_MYGCS to this system, applied only when
    armed in MANUAL, ACRO or STEERING (the emulator passes them straight to
    the actuators: Rover's ACRO rate and STEERING speed controllers are not
    emulated); HOLD holds: thrust zero, rudder amidships.
"""

from __future__ import annotations

import math
from typing import Callable

from drivers.mav import mavlink2
from plant_emulator.params import INT8, INT16, REAL32, Param, ParamTable
from shipbase.errors import UsageError

VESSEL_PROFILES = ("hil", "ardupilot-rover")

M = mavlink2
ACCEPTED, DENIED, UNSUPPORTED, FAILED = (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED,
                                         M.MAV_RESULT_FAILED)

#: Rover's mode numbers (Rover/mode.h, Mode::Number)
ROVER_MODES = {"MANUAL": 0, "ACRO": 1, "STEERING": 3, "HOLD": 4, "LOITER": 5, "FOLLOW": 6, "SIMPLE": 7,
               "DOCK": 8, "CIRCLE": 9, "AUTO": 10, "RTL": 11, "SMART_RTL": 12, "GUIDED": 15}
MODE_NAMES = {v: k for k, v in ROVER_MODES.items()}
PILOT_MODES = frozenset({0, 1, 3})  # MANUAL, ACRO, STEERING: the modes that use pilot input
EMULATED_MODES = PILOT_MODES | {4}  # and HOLD

# message name -> id, for what the vessels publish or answer requests for
MSG_IDS = {n: getattr(M, f"MAVLINK_MSG_ID_{n}") for n in (
    "HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "GPS_RAW_INT", "ATTITUDE", "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT", "HIGHRES_IMU", "VFR_HUD", "HOME_POSITION", "AUTOPILOT_VERSION")}
MSG_NAMES = {v: k for k, v in MSG_IDS.items()}

# Rover's streams (libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp, *_msgs[]) as far as
# the emulator has the messages: MAV_DATA_STREAM id -> (SRn_ suffix, messages)
ROVER_STREAMS = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: ("EXT_STAT", ("SYS_STATUS", "GPS_RAW_INT")),
    M.MAV_DATA_STREAM_POSITION: ("POSITION", ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED")),
    M.MAV_DATA_STREAM_EXTRA1: ("EXTRA1", ("ATTITUDE",)),
    M.MAV_DATA_STREAM_EXTRA2: ("EXTRA2", ("VFR_HUD",)),
    M.MAV_DATA_STREAM_EXTRA3: ("EXTRA3", ("SYSTEM_TIME",)),
    M.MAV_DATA_STREAM_RAW_SENSORS: ("RAW_SENS", ()),
    M.MAV_DATA_STREAM_RC_CHANNELS: ("RC_CHAN", ()),
    M.MAV_DATA_STREAM_RAW_CONTROLLER: ("RAW_CTRL", ()),
}
# the messages a Rover sends only when asked (MAV_CMD_SET_MESSAGE_INTERVAL / REQUEST_MESSAGE)
ROVER_ON_REQUEST = ("HIGHRES_IMU", "HOME_POSITION", "AUTOPILOT_VERSION")


def check_vessel_profile(name: str, mode: str, where: str) -> None:
    """UsageError (one line naming ``where``) for an unknown profile, or the
    rover profile in lockstep: ArduPilot has no lockstep with a companion."""
    if name not in VESSEL_PROFILES:
        raise UsageError(f"{where}: {name!r} is not a vessel profile (one of {', '.join(VESSEL_PROFILES)})")
    if name == "ardupilot-rover" and mode == "lockstep":
        raise UsageError(f"{where}: {name!r} runs in real time only (ArduPilot Rover keeps its own clock, it has "
                         f"no lockstep): use --mode realtime or hil.vessel_profile = \"hil\"")


class StreamSchedule:
    """When each message is next due, on the vessel's clock (s). An interval
    of 0 means not sent. Messages with equal intervals fall due on the same
    tick (ArduPilot's buckets do the same); each starts ``phase`` ticks in,
    so streams at their defaults go out on different ticks. Catching up is
    never a burst: a message late by more than its interval is rescheduled."""

    def __init__(self, intervals: dict[str, float], tick_s: float) -> None:
        self.tick_s = tick_s
        self.interval: dict[str, float] = {}
        self.next_due: dict[str, float] = {}
        self.sent: dict[str, int] = {}
        for i, (name, iv) in enumerate(intervals.items()):
            self.interval[name] = iv
            self.next_due[name] = i * tick_s if iv > 0 else math.inf
            self.sent[name] = 0

    def set(self, name: str, interval_s: float, now: float) -> None:
        self.interval[name] = interval_s
        self.next_due[name] = now if interval_s > 0 else math.inf
        self.sent.setdefault(name, 0)

    def rate_hz(self, name: str) -> float:
        iv = self.interval.get(name, 0.0)
        return 1.0 / iv if iv > 0 else 0.0

    def due(self, now: float) -> list[str]:
        out = []
        eps = 1e-9 + self.tick_s * 1e-6
        for name, nd in self.next_due.items():
            if nd <= now + eps:
                iv = self.interval[name]
                nxt = nd + iv
                self.next_due[name] = nxt if nxt > now - iv else now + iv
                self.sent[name] += 1
                out.append(name)
        return out


class HilVessel:
    """The ``hil`` profile: armed, one mode, the scenario's streams."""

    name = "hil"
    autopilot = M.MAV_AUTOPILOT_GENERIC
    realtime_only = False

    def __init__(self, hil, mode: str, statustext: Callable[[float, str, str], None]) -> None:
        self.hil = hil
        self.clock_mode = mode
        self.statustext = statustext
        self.armed = True
        self.custom_mode = 0
        gnss_every = max(1, round(hil.ins_rate_hz / hil.gnss_rate_hz))
        ins = hil.ins_rate_hz
        extras_hz = 1.0 if mode == "lockstep" else 4.0  # lockstep: extras only with the heartbeat
        #: what the vessel publishes (Hz on the vessel's clock), by message
        self.published_hz = {"HEARTBEAT": 1.0, "SYSTEM_TIME": 1.0, "GPS_RAW_INT": ins / gnss_every,
                             "GLOBAL_POSITION_INT": ins, "ATTITUDE": ins, "LOCAL_POSITION_NED": ins,
                             "HIGHRES_IMU": ins, "SYS_STATUS": 1.0, "VFR_HUD": extras_hz, "HOME_POSITION": 0.2}
        # the ground station's extras, sent with the heartbeat in lockstep, at the tick in real time
        self.schedule = StreamSchedule({"SYS_STATUS": 1.0, "VFR_HUD": 1.0 / extras_hz, "HOME_POSITION": 5.0},
                                       1.0 / ins)
        self.params = ParamTable([
            Param("HIL_CMD_PROFILE", INT8, lambda: 0 if hil.command_profile == "hil" else 1),
            Param("HIL_GNSS_RATE", REAL32, lambda: hil.gnss_rate_hz),
            Param("HIL_INS_RATE", REAL32, lambda: hil.ins_rate_hz),
            Param("HIL_LOCKSTEP", INT8, lambda: 1 if mode == "lockstep" else 0),
            Param("HIL_SPEED_FACTOR", REAL32, lambda: hil.speed_factor),
            Param("HIL_WATCHDOG", REAL32, lambda: hil.watchdog_s),
            Param("SYSID_THISMAV", INT16, lambda: hil.vessel_system_id),
        ])

    def heartbeat(self) -> tuple[int, int, int, int]:
        """(autopilot, base_mode, custom_mode, system_status)."""
        return (self.autopilot, M.MAV_MODE_FLAG_HIL_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED
                | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, M.MAV_STATE_ACTIVE)

    def applies_commands(self) -> bool:
        return True

    def arm(self, t: float, arm: bool) -> int:
        return ACCEPTED if arm else UNSUPPORTED

    def set_mode(self, t: float, base_mode: float, custom_mode: float) -> int:
        ok = int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and int(custom_mode) == self.custom_mode
        return ACCEPTED if ok else UNSUPPORTED

    def set_message_interval(self, t: float, msg_id: int, interval_us: float) -> int:
        name = MSG_NAMES.get(msg_id)
        if name is None or name not in self.published_hz:
            return UNSUPPORTED
        if interval_us == 0:  # "the default rate": what it publishes
            return ACCEPTED
        if interval_us < 0:  # stop: the state stream does not stop
            return DENIED
        want_hz = 1e6 / max(interval_us, 1.0)
        return ACCEPTED if want_hz <= self.published_hz[name] * (1 + 1e-6) else DENIED

    def request_data_stream(self, t: float, stream_id: int, rate_hz: int, start: bool) -> None:
        pass  # the scenario's stream: no REQUEST_DATA_STREAM changes it (and none is acknowledged)

    def gcs_heartbeat(self, t: float, sysid: int) -> None:
        pass

    def tick(self, t: float) -> None:
        pass


class RoverVessel:
    """The ``ardupilot-rover`` profile: arming, modes, streams and failsafes."""

    name = "ardupilot-rover"
    autopilot = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    realtime_only = True

    def __init__(self, hil, mode: str, statustext: Callable[[float, str, str], None],
                 fix_ok: Callable[[], bool] = lambda: True) -> None:
        self.hil = hil
        self.cfg = cfg = hil.rover
        self.statustext = statustext
        self.fix_ok = fix_ok
        self.armed = bool(cfg.start_armed)
        self.custom_mode = ROVER_MODES[cfg.start_mode]
        self.failsafe = False
        self._gcs_seen_t: float | None = None
        tick = 1.0 / hil.ins_rate_hz
        self.stream_hz = {sid: self._default_hz(key) for sid, (key, _) in ROVER_STREAMS.items()}
        intervals = {}
        for sid, (_, msgs) in ROVER_STREAMS.items():
            for m in msgs:
                intervals[m] = self._interval(self.stream_hz[sid])
        for m in ROVER_ON_REQUEST:
            intervals[m] = 0.0
        self.schedule = StreamSchedule(intervals, tick)
        self.defaults = dict(intervals)
        sr = [Param(f"SR0_{key}", INT16, (lambda s=sid: self.stream_hz[s])) for sid, (key, _) in ROVER_STREAMS.items()]
        sr += [Param("SR0_PARAMS", INT16, lambda: 10), Param("SR0_ADSB", INT16, lambda: 0)]
        self.params = ParamTable(sorted([
            Param("FRAME_CLASS", INT8, lambda: 2),  # 2 = boat
            Param("FS_ACTION", INT8, lambda: 2),  # 2 = Hold
            Param("FS_GCS_ENABLE", INT8, lambda: cfg.fs_gcs_enable),
            Param("FS_GCS_TIMEOUT", REAL32, lambda: cfg.fs_gcs_timeout_s),
            Param("INITIAL_MODE", INT8, lambda: ROVER_MODES[cfg.start_mode]),
            Param("RC_OVERRIDE_TIME", REAL32, lambda: cfg.rc_override_time_s),
            Param("SYSID_MYGCS", INT16, lambda: cfg.sysid_mygcs),
            Param("SYSID_THISMAV", INT16, lambda: hil.vessel_system_id),
            *sr,
        ], key=lambda p: p.name))

    def _default_hz(self, key: str) -> float:
        c = self.cfg
        return {"EXT_STAT": c.sr_ext_stat_hz, "POSITION": c.sr_position_hz, "EXTRA1": c.sr_extra1_hz,
                "EXTRA2": c.sr_extra2_hz, "EXTRA3": c.sr_extra3_hz}.get(key, 1.0)

    @staticmethod
    def _interval(hz: float) -> float:
        return 1.0 / hz if hz > 0 else 0.0

    # ---------------------------------------------------------------- state
    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.custom_mode, str(self.custom_mode))

    def heartbeat(self) -> tuple[int, int, int, int]:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.custom_mode in PILOT_MODES:
            base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        status = (M.MAV_STATE_CRITICAL if self.failsafe else
                  M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY)
        return self.autopilot, base, self.custom_mode, status

    def applies_commands(self) -> bool:
        """Pilot input reaches the actuators: armed, in MANUAL, ACRO or STEERING."""
        return self.armed and self.custom_mode in PILOT_MODES

    # ---------------------------------------------------------------- commands
    def arm(self, t: float, arm: bool) -> int:
        if arm == self.armed:
            return ACCEPTED
        if arm and not self.fix_ok():
            self.statustext(t, "PreArm: GPS: no 3D fix", "CRITICAL")
            return FAILED
        self.armed = arm
        self.statustext(t, "Throttle armed" if arm else "Throttle disarmed", "INFO")
        return ACCEPTED

    def set_mode(self, t: float, base_mode: float, custom_mode: float) -> int:
        if not int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED
        number = int(custom_mode)
        if number == self.custom_mode:
            return ACCEPTED
        if number not in MODE_NAMES:
            return FAILED
        if number not in EMULATED_MODES:
            self.statustext(t, f"Mode {MODE_NAMES[number]} is not emulated", "WARN")
            return UNSUPPORTED
        self.custom_mode = number
        self.statustext(t, f"Mode {MODE_NAMES[number]}", "INFO")
        return ACCEPTED

    def set_message_interval(self, t: float, msg_id: int, interval_us: float) -> int:
        """ArduPilot's rules (GCS_Common.cpp, set_message_interval): 0 the
        default, -1 stop, under 1 ms taken as 1 ms, above 60 s as 60 s; a
        message it does not have: FAILED."""
        name = MSG_NAMES.get(msg_id)
        if name is None or name not in self.schedule.interval:
            return FAILED
        if interval_us == 0:
            iv = self.defaults[name]
        elif interval_us == -1:
            iv = 0.0
        elif interval_us < 0:
            return FAILED
        else:
            iv = min(max(interval_us, 1000.0), 60e6) / 1e6
        self.schedule.set(name, iv, t)
        return ACCEPTED

    def request_data_stream(self, t: float, stream_id: int, rate_hz: int, start: bool) -> None:
        """REQUEST_DATA_STREAM as GCS_Common.cpp's handle_request_data_stream:
        start_stop 0 stops the stream, ALL sets every stream (not PARAMS);
        the stream's rate sets each of its messages' interval."""
        hz = float(rate_hz) if start else 0.0
        ids = list(ROVER_STREAMS) if stream_id == M.MAV_DATA_STREAM_ALL else [stream_id]
        for sid in ids:
            if sid not in ROVER_STREAMS:
                continue
            self.stream_hz[sid] = hz
            for name in ROVER_STREAMS[sid][1]:
                self.schedule.set(name, self._interval(hz), t)

    # ---------------------------------------------------------------- failsafe
    def gcs_heartbeat(self, t: float, sysid: int) -> None:
        if sysid != self.cfg.sysid_mygcs:
            return
        self._gcs_seen_t = t
        if self.failsafe:
            self.failsafe = False
            self.statustext(t, "GCS Failsafe Cleared", "INFO")

    def tick(self, t: float) -> None:
        """FS_GCS_ENABLE: armed, and the GCS (SYSID_MYGCS) once seen but silent
        for FS_GCS_TIMEOUT: the failsafe's action, Hold (FS_ACTION 2)."""
        c = self.cfg
        if (c.fs_gcs_enable and self.armed and not self.failsafe and self._gcs_seen_t is not None
                and t - self._gcs_seen_t > c.fs_gcs_timeout_s):
            self.failsafe = True
            self.custom_mode = ROVER_MODES["HOLD"]
            self.statustext(t, "Failsafe. Event: GCS, action: Hold", "CRITICAL")


def make_vessel(hil, mode: str, statustext, fix_ok=lambda: True):
    """The profile ``hil.vessel_profile`` names."""
    if hil.vessel_profile == "ardupilot-rover":
        return RoverVessel(hil, mode, statustext, fix_ok)
    return HilVessel(hil, mode, statustext)
