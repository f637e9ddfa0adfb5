"""What the vessel does for a ground station: answers, parameters, status.

One :class:`VehicleServices` per emulator, whichever vessel profile
(plant_emulator/vessel_profiles.py) it plays:

* every COMMAND_LONG / COMMAND_INT to this system is answered with a
  COMMAND_ACK: MAV_CMD_REQUEST_MESSAGE (then the message),
  MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, MAV_CMD_SET_MESSAGE_INTERVAL,
  MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_DO_SET_MODE as the profile rules,
  anything else MAV_RESULT_UNSUPPORTED;
* the read-only parameter list (plant_emulator/params.py): PARAM_REQUEST_LIST,
  PARAM_REQUEST_READ by name or index, PARAM_SET answered with the unchanged
  PARAM_VALUE; an unknown name or index gets no answer (as ArduPilot);
* REQUEST_DATA_STREAM (no answer: it is a message, not a command);
* STATUSTEXT for the emulator's alarms and watchdog events;
* the scheduled messages: the ground station's extras (SYS_STATUS,
  VFR_HUD, HOME_POSITION) under "hil", every stream under "ardupilot-rover".

Nothing is sent when it is decided: answers and texts wait in a queue that
:meth:`VehicleServices.tick` empties where the emulator's loops send their
heartbeat (lockstep: with the heartbeat, never between a state and the
command that answers it; real time: at each tick, before the state). Frames
are packed when they are sent, so sequence numbers run in the order frames
go out. Under "hil" the lot goes in one datagram; under "ardupilot-rover"
every message is its own datagram, as a Rover's are.
"""

from __future__ import annotations

import math
from importlib import metadata
from typing import Any, Callable

from drivers.mav import mavlink2
from drivers.mavlink_codec import encode_gps, encode_heartbeat, encode_system_time
from drivers.mavlink_vessel import (
    SEVERITY,
    command_of,
    encode_attitude,
    encode_autopilot_version,
    encode_command_ack,
    encode_global_position,
    encode_highres_imu,
    encode_home_position,
    encode_local_position,
    encode_param_value,
    encode_statustext,
    encode_sys_status,
    encode_vfr_hud,
    param_name,
)
from plant_emulator.vessel_profiles import ACCEPTED, DENIED, MSG_IDS, MSG_NAMES, UNSUPPORTED

M = mavlink2

#: what the vessel has, as SYS_STATUS bits: the GNSS, the INS's gyro and
#: accelerometers (yaw rate, accelerations) and its attitude estimate, the
#: actuators, and the pre-arm check (healthy when the vessel may be armed);
#: no magnetometer, barometer or RC receiver, no battery monitor
SENSORS = (M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_PREARM_CHECK)

#: AUTOPILOT_VERSION's capabilities, only those that are true: MAVLink 2,
#: integer parameters C-cast to the float, COMMAND_INT handled as COMMAND_LONG
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)


def _version_word() -> int:
    """shiphil's version as AUTOPILOT_VERSION.flight_sw_version (major, minor,
    patch, FIRMWARE_VERSION_TYPE_DEV)."""
    try:
        parts = [int(x) for x in metadata.version("shiphil").split(".")[:3]]
    except (metadata.PackageNotFoundError, ValueError):
        parts = [0, 0, 0]
    parts += [0] * (3 - len(parts))
    return (parts[0] & 0xFF) << 24 | (parts[1] & 0xFF) << 16 | (parts[2] & 0xFF) << 8 | M.FIRMWARE_VERSION_TYPE_DEV


class VehicleServices:
    """The vessel's side of the ground-station protocols (module docstring)."""

    def __init__(self, vessel, link, hil, report, separate_datagrams: bool,
                 now_s: Callable[[], float]) -> None:
        self.vessel = vessel
        self.link = link
        self.hil = hil
        self.report = report  # plant_emulator.gnss_report.GnssReport
        self.separate = separate_datagrams
        self.now_s = now_s  # the vessel's clock (mission time, s) now
        self.sysid, self.compid = hil.vessel_system_id, hil.vessel_component_id
        self.latest = None  # the latest INS sample (VesselState)
        self.latest_fix = None  # the latest GNSS sample
        self.throttle_n = 0.0  # the thrust applied, -1..1
        self.load_permille = 0
        self._queue: list[Callable[[], list[bytes]]] = []
        self._chunk_id = 0
        self.counts = {"commands": 0, "command_acks": 0, "params_sent": 0, "statustexts": 0, "encode_errors": 0}
        self._version = _version_word()
        self._senders: dict[str, Callable[[], list[bytes]]] = {
            "HEARTBEAT": self._heartbeat, "SYS_STATUS": self._sys_status, "SYSTEM_TIME": self._system_time,
            "GPS_RAW_INT": self._gps, "ATTITUDE": self._state(encode_attitude, ms=True),
            "LOCAL_POSITION_NED": self._state(encode_local_position, ms=True),
            "GLOBAL_POSITION_INT": self._state(encode_global_position, ms=True),
            "HIGHRES_IMU": self._state(encode_highres_imu, ms=False), "VFR_HUD": self._vfr_hud,
            "HOME_POSITION": self._home, "AUTOPILOT_VERSION": self._autopilot_version,
        }
        assert set(self._senders) == set(MSG_IDS)

    # ---------------------------------------------------------------- sending
    def tick(self, t: float) -> None:
        """The profile's time-driven rules, the messages now due, then
        everything queued: sent now."""
        self.vessel.tick(t)
        for name in self.vessel.schedule.due(t):
            self._queue.append(self._senders[name])
        self.flush()

    def flush(self) -> None:
        if not self._queue:
            return
        queue, self._queue = self._queue, []
        frames: list[bytes] = []
        for make in queue:
            try:
                out = make()
            except ValueError:  # a value the frame cannot carry: counted, never sent, never fatal
                self.counts["encode_errors"] += 1
                continue
            if self.separate:
                for f in out:
                    self.link.send(f)
            else:
                frames += out
        if frames:
            self.link.send(b"".join(frames))

    def statustext(self, text: str, level: str = "INFO") -> None:
        sev = SEVERITY.get(level.upper(), M.MAV_SEVERITY_INFO)
        self.counts["statustexts"] += 1
        self._chunk_id = self._chunk_id % 0xFFFF + 1
        cid = self._chunk_id
        self._queue.append(lambda: encode_statustext(self.link.mav, sev, text, cid))

    def message_frames(self, name: str) -> list[bytes]:
        """``name`` packed now (from the latest sample, stamped now); [] when
        there is no sample yet."""
        return self._senders[name]()

    def _now_ms(self) -> int:
        return max(0, int(self.now_s() * 1000.0))

    def _state(self, enc, ms: bool):
        def make() -> list[bytes]:
            if self.latest is None:
                return []
            now = self.now_s()
            return [enc(self.link.mav, self.latest, max(0, int(now * 1000.0)) if ms else max(0, int(now * 1e6)))]
        return make

    def _heartbeat(self) -> list[bytes]:
        ap, base, custom, status = self.vessel.heartbeat()
        return [encode_heartbeat(self.link.mav, M.MAV_TYPE_SURFACE_BOAT, ap, base, custom, status)]

    def _system_time(self) -> list[bytes]:
        import time

        return [encode_system_time(self.link.mav, int(time.time() * 1e6), self._now_ms())]

    def fix_ok(self) -> bool:
        f = self.latest_fix
        return f is not None and f.fix_type >= M.GPS_FIX_TYPE_3D_FIX

    def _sys_status(self) -> list[bytes]:
        # health also has the geofence's bit, absent but not breached, as ArduPilot sends it
        # (GCS_Common.cpp): a ground station that watches it (MAVProxy) reads 0 as "fence breach"
        health = SENSORS | M.MAV_SYS_STATUS_GEOFENCE
        if not self.fix_ok():
            health &= ~(M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_PREARM_CHECK)
        return [encode_sys_status(self.link.mav, SENSORS, SENSORS, health, self.load_permille,
                                  getattr(self.link, "bad_frames", 0))]

    def _gps(self) -> list[bytes]:
        st = self.latest_fix
        if st is None:
            return []
        return [encode_gps(self.link.mav, st, **self.report.fields())]

    def _vfr_hud(self) -> list[bytes]:
        return [] if self.latest is None else [encode_vfr_hud(self.link.mav, self.latest, self.throttle_n)]

    def _home(self) -> list[bytes]:
        h = self.hil
        return [encode_home_position(self.link.mav, h.origin_lat_deg, h.origin_lon_deg, h.origin_alt_m,
                                     max(0, int(self.now_s() * 1e6)))]

    def _autopilot_version(self) -> list[bytes]:
        uid = 0x5348_4950 << 32 | self.sysid << 8 | self.compid  # "SHIP", system, component
        return [encode_autopilot_version(self.link.mav, CAPABILITIES, self._version, uid)]

    # ---------------------------------------------------------------- receiving
    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.sysid) and target_component in (0, self.compid)

    def handle(self, msg: Any, t: float) -> None:
        """One message that is not a thrust/rudder command (never raises)."""
        try:
            mtype = msg.get_type()
            if mtype in ("COMMAND_LONG", "COMMAND_INT"):
                self._command(msg, t)
            elif mtype == "HEARTBEAT":
                self.vessel.gcs_heartbeat(t, int(msg.get_srcSystem()))
            elif mtype == "PARAM_REQUEST_LIST":
                if self._for_me(int(msg.target_system), int(msg.target_component)):
                    for i in range(len(self.vessel.params)):
                        self._queue.append(self._param(i))
            elif mtype == "PARAM_REQUEST_READ":
                if self._for_me(int(msg.target_system), int(msg.target_component)):
                    idx = int(msg.param_index)
                    i = self.vessel.params.index(param_name(msg.param_id)) if idx < 0 else idx
                    if i is not None and 0 <= i < len(self.vessel.params):
                        self._queue.append(self._param(i))
            elif mtype == "PARAM_SET":
                if self._for_me(int(msg.target_system), int(msg.target_component)):
                    name = param_name(msg.param_id)
                    i = self.vessel.params.index(name)
                    if i is not None:
                        self._queue.append(self._param(i))
                        self.statustext(f"{name} is read-only here: set it in the scenario", "WARN")
            elif mtype == "REQUEST_DATA_STREAM":
                if self._for_me(int(msg.target_system), int(msg.target_component)):
                    start = int(msg.start_stop)
                    if start in (0, 1):
                        self.vessel.request_data_stream(t, int(msg.req_stream_id), int(msg.req_message_rate),
                                                        start == 1)
        except Exception:  # a malformed or hand-made message: ignored, never fatal
            return

    def _param(self, i: int):
        params = self.vessel.params

        def make() -> list[bytes]:
            p = params.params[i]
            self.counts["params_sent"] += 1
            return [encode_param_value(self.link.mav, p.name, params.value(i), p.param_type, len(params), i)]
        return make

    def _ack(self, cmd, result: int):
        self.counts["command_acks"] += 1
        self._queue.append(lambda: [encode_command_ack(self.link.mav, cmd.command, result, cmd.src_system,
                                                       cmd.src_component)])

    def _command(self, msg: Any, t: float) -> None:
        cmd = command_of(msg)
        if cmd is None or not self._for_me(cmd.target_system, cmd.target_component):
            return
        self.counts["commands"] += 1
        c, v = cmd.command, self.vessel
        then: list[str] = []
        if c == M.MAV_CMD_REQUEST_MESSAGE:
            name = MSG_NAMES.get(int(cmd.p1)) if math.isfinite(cmd.p1) else None
            result = ACCEPTED if name is not None else UNSUPPORTED
            if name is not None:
                then.append(name)
        elif c == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = ACCEPTED if cmd.p1 == 1 else DENIED
            if result == ACCEPTED:
                then.append("AUTOPILOT_VERSION")
        elif c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = math.isfinite(cmd.p1) and math.isfinite(cmd.p2)
            result = v.set_message_interval(t, int(cmd.p1), cmd.p2) if ok else DENIED
        elif c == M.MAV_CMD_COMPONENT_ARM_DISARM:
            result = v.arm(t, cmd.p1 == 1) if cmd.p1 in (0.0, 1.0) else DENIED
        elif c == M.MAV_CMD_DO_SET_MODE:
            ok = math.isfinite(cmd.p1) and math.isfinite(cmd.p2)
            result = v.set_mode(t, cmd.p1, cmd.p2) if ok else DENIED
        else:
            result = UNSUPPORTED
        self._ack(cmd, result)
        for name in then:  # after the ACK, as ArduPilot sends them
            self._queue.append(self._senders[name])
