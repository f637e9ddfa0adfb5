"""An ArduPilot-Rover-shaped boat behind a link-like object, on a simulated clock.

For tests of the autopilot's vessel link without sockets. What it does as a
stock Rover does (docs: /README "Driving an ArduPilot boat"; facts from
ArduPilot's GCS_MAVLink and Rover code):

* each message in its own stream at its own rate, stamped with the boot
  clock when it is sent (``time_boot_ms`` never shared except by chance),
  GPS_RAW_INT.time_usec in UNIX time, one frame a datagram (or, with
  ``packed``, the frames due at one instant in one batch);
* HEARTBEAT at 1 Hz: ``mav_type``, ``autopilot``, SAFETY_ARMED when armed,
  custom_mode = the Rover mode;
* MAV_CMD_SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM, ARM_DISARM, DO_SET_MODE
  (answered with COMMAND_ACK unless ``answers`` is False; SET_MESSAGE_INTERVAL
  with ``interval_result`` when given), PARAM_REQUEST_READ of SYSID_MYGCS;
* MANUAL_CONTROL recorded with whether it would be obeyed (armed, a pilot
  mode, from SYSID_MYGCS).

The ship runs along x = 10 t, y = t (m, the local frame of the configured
origin shifted by ``local_offset``) at 10.05 m/s.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

from drivers.geodesy import LocalTangentPlane
from drivers.mav import mavlink2, new_mav, pack
from drivers.mavlink_codec import parse_stream

PSI = math.atan2(1.0, 10.0)
STREAMS = {  # REQUEST_DATA_STREAM id -> the messages it carries (here)
    mavlink2.MAV_DATA_STREAM_POSITION: ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"),
    mavlink2.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS: ("GPS_RAW_INT",),
}
PILOT_MODES = (0, 1, 3)


class FakeBoat:
    def __init__(self, clock, hil, *, rates=None, offsets=None, armed=True, mode=0, sysid_mygcs=255,
                 answers=True, params=True, interval_result=None, mav_type=mavlink2.MAV_TYPE_SURFACE_BOAT,
                 autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, packed=False, fix_type=3,
                 local_offset=(0.0, 0.0), ours=None, obey_streams=True, actions=(), rc_override_time=3.0) -> None:
        self.clock = clock
        self.t_boot = clock.now() - 100.0  # booted 100 s ago
        self.vessel = new_mav(hil.vessel_system_id, hil.vessel_component_id)
        self.mav = new_mav(*(ours or (hil.autopilot_system_id, hil.autopilot_component_id)))  # the autopilot's end: packs what it sends, parses what it gets
        self._vparser = new_mav(hil.vessel_system_id, hil.vessel_component_id)
        self.plane = LocalTangentPlane(hil.origin_lat_deg, hil.origin_lon_deg, hil.origin_alt_m)
        self.rates = {"HEARTBEAT": 1.0, "LOCAL_POSITION_NED": 1.0, "GLOBAL_POSITION_INT": 1.0, "ATTITUDE": 1.0,
                      "GPS_RAW_INT": 1.0, **(rates or {})}
        self.offsets = offsets or {}
        self.armed, self.mode, self.mav_type, self.autopilot = armed, mode, mav_type, autopilot
        self.sysid_mygcs, self.answers, self.params, self.interval_result = sysid_mygcs, answers, params, interval_result
        self.packed, self.fix_type, self.local_offset = packed, fix_type, local_offset
        self.obey_streams = obey_streams
        self.rc_override_time = rc_override_time  # RC_OVERRIDE_TIME, s (None: not answered)
        self.actions = sorted(actions, key=lambda a: a[0])  # (clock time, fn(boat)) run as time passes
        self._next = {m: clock.now() + self.offsets.get(m, 0.0) for m in self.rates}
        self._replies: list[bytes] = []
        self.manual: list[tuple[float, int, int, bool]] = []  # (t, throttle z, steer y, obeyed)
        self.commands: list[tuple[int, tuple]] = []  # COMMAND_LONGs received (command, params)
        self.stream_requests: list[tuple[int, int]] = []
        self.param_requests: list[str] = []
        # what a MavLink offers the autopilot
        self.wanted = None
        self.rx_frames = self.bad_frames = self.tx_frames = 0
        self.connection = SimpleNamespace(url=lambda: "udpin:127.0.0.1:14550 (fake boat)")

    # ---------------------------------------------------------------- the link's face
    def fileno(self):
        return None

    def close(self):
        pass

    def stats(self):
        return {"rx_frames": self.rx_frames, "bad_frames": self.bad_frames, "tx_frames": self.tx_frames}

    def send(self, frame: bytes) -> None:
        self.tx_frames += 1
        for m in parse_stream(self._vparser, frame)[0]:
            self._handle(m)

    def poll(self, timeout_s: float = 0.0, spin_s: float = 0.0) -> list:
        now = self.clock.now()
        while self.actions and self.actions[0][0] <= now:
            self.actions.pop(0)[1](self)
        if self._replies:
            return self._deliver([self._replies.pop(0) for _ in range(len(self._replies))])
        due = [(t, m) for m, t in self._next.items() if self.rates.get(m, 0.0) > 0]
        t_next = min((t for t, _ in due), default=math.inf)
        end = now + max(0.0, timeout_s)
        if t_next > end:
            self.clock.advance_to(end)
            return []
        self.clock.advance_to(max(now, t_next))
        now = self.clock.now()
        frames = []
        for name in [m for t, m in sorted(due) if t <= now + 1e-12]:
            frames.append(self._frame(name, now))
            self._next[name] = max(self._next[name] + 1.0 / self.rates[name], now)
            if not self.packed:
                break  # one datagram: the others come at the next poll, a moment later
        return self._deliver(frames)

    def _deliver(self, frames: list[bytes]) -> list:
        msgs, bad = parse_stream(self.mav, b"".join(frames))
        if self.wanted is not None:
            msgs = [m for m in msgs if m.get_msgId() in self.wanted]
        self.rx_frames += len(msgs)
        self.bad_frames += bad
        return msgs

    # ---------------------------------------------------------------- the boat
    def state(self, t: float):
        s = t - self.t_boot - 100.0
        return 10.0 * s, s, 10.0, 1.0  # n, e, vn, ve

    def _frame(self, name: str, t: float) -> bytes:
        tb = int((t - self.t_boot) * 1000)
        n, e, vn, ve = self.state(t)
        v = self.vessel
        if name == "HEARTBEAT":
            base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            status = mavlink2.MAV_STATE_ACTIVE if self.armed else mavlink2.MAV_STATE_STANDBY
            return pack(v, mavlink2.MAVLink_heartbeat_message(self.mav_type, self.autopilot, base, self.mode, status, 3))
        if name == "LOCAL_POSITION_NED":
            dx, dy = self.local_offset
            return pack(v, mavlink2.MAVLink_local_position_ned_message(tb, n - dx, e - dy, 0.0, vn, ve, 0.0))
        if name == "ATTITUDE":
            return pack(v, mavlink2.MAVLink_attitude_message(tb, 0.0, 0.0, PSI, 0.0, 0.0, 0.0))
        lat, lon, _ = self.plane.ned_to_geodetic(n, e, 0.0)
        if name == "GLOBAL_POSITION_INT":
            return pack(v, mavlink2.MAVLink_global_position_int_message(
                tb, round(lat * 1e7), round(lon * 1e7), 0, 0, round(vn * 100), round(ve * 100), 0, 571))
        if name == "GPS_RAW_INT":
            epoch_us = int((1.77e9 + t) * 1e6)
            return pack(v, mavlink2.MAVLink_gps_raw_int_message(
                epoch_us, self.fix_type, round(lat * 1e7), round(lon * 1e7), 0, 80, 120, 1005, 571, 14))
        raise ValueError(name)

    def _set_rate(self, name: str, hz: float) -> None:
        self.rates[name] = hz
        if hz > 0:
            self._next[name] = min(self._next[name], self.clock.now() + 1.0 / hz)

    def _ack(self, command: int, result: int, m) -> None:
        if self.answers:
            self._replies.append(pack(self.vessel, mavlink2.MAVLink_command_ack_message(
                command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())))

    def _handle(self, m) -> None:
        kind = m.get_type()
        if kind == "COMMAND_LONG" and m.target_system == self.vessel.srcSystem:
            p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
            self.commands.append((m.command, p))
            if m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                name = mavlink2.mavlink_map[int(p[0])].msgname
                result = self.interval_result if self.interval_result is not None else mavlink2.MAV_RESULT_ACCEPTED
                if result == mavlink2.MAV_RESULT_ACCEPTED and self.answers:
                    self._set_rate(name, 1e6 / p[1])
                self._ack(m.command, result, m)
            elif m.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = p[0] == 1.0
                self._ack(m.command, mavlink2.MAV_RESULT_ACCEPTED, m)
            elif m.command == mavlink2.MAV_CMD_DO_SET_MODE:
                self.mode = int(p[1])
                self._ack(m.command, mavlink2.MAV_RESULT_ACCEPTED, m)
            else:
                self._ack(m.command, mavlink2.MAV_RESULT_UNSUPPORTED, m)
        elif kind == "REQUEST_DATA_STREAM":
            self.stream_requests.append((m.req_stream_id, m.req_message_rate))
            for name in STREAMS.get(m.req_stream_id, ()) if self.obey_streams else ():
                self._set_rate(name, float(m.req_message_rate) if m.start_stop else 0.0)
        elif kind == "PARAM_REQUEST_READ":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            self.param_requests.append(name)
            if self.params and name == "SYSID_MYGCS":
                self._replies.append(pack(self.vessel, mavlink2.MAVLink_param_value_message(
                    b"SYSID_MYGCS", float(self.sysid_mygcs), mavlink2.MAV_PARAM_TYPE_INT16, 900, 17)))
            if self.params and name == "RC_OVERRIDE_TIME" and self.rc_override_time is not None:
                self._replies.append(pack(self.vessel, mavlink2.MAVLink_param_value_message(
                    b"RC_OVERRIDE_TIME", float(self.rc_override_time), mavlink2.MAV_PARAM_TYPE_REAL32, 900, 18)))
        elif kind == "MANUAL_CONTROL":
            obeyed = self.armed and self.mode in PILOT_MODES and m.get_srcSystem() == self.sysid_mygcs
            self.manual.append((self.clock.now(), m.z, m.y, obeyed))
