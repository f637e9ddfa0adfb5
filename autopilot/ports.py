"""The autopilot's seams to the vessel: where state comes from, where commands go.

``StateSource``: the vessel's state samples (MAVLink today: HEARTBEAT, GPS,
position and attitude assembled into ``StateEstimate``s), the vessel's armed
state and mode, and the requests a companion autopilot makes of a vessel.
``CommandPort``: thrust (N) and steer (rad of rudder, or N m of yaw moment
with ideal actuators) to the vessel, in one of the profiles of ``COMMAND_PORTS``:

    profile      link     wire
    hil          MAVLink  HIL_ACTUATOR_CONTROLS, stamped with the state it answers
    ardupilot    MAVLink  MANUAL_CONTROL to the vessel's system id
    dbc          CAN      the DBC's command frames (autopilot/can_output.py)
    dronecan     CAN      DroneCAN ArrayCommand / ESC RawCommand

Every port takes the same call, ``send(stamp_us, thrust_N, steer)``, and the
loop never asks which kind it has. Ports never see a non-finite value: the
loop normalises first, and ``normalise`` raises on NaN.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

from autopilot.supervisor import CommandQueue, StreamMonitor, VesselWatch
from drivers.mav import mavlink2
from drivers.mavlink_codec import (
    STREAM_OF_MESSAGE,
    StateAssembler,
    decode_command_ack,
    decode_heartbeat,
    decode_param_value,
    encode_arm,
    encode_hil_actuator_values,
    encode_manual_control,
    encode_param_request_read,
    encode_request_data_stream,
    encode_set_message_interval,
    encode_set_mode,
    enum_name,
    result_text,
    rover_mode_name,
)
from shipbase.numeric import normalise

NO_FEEDBACK = (float("nan"), float("nan"), float("nan"), 0, 0, 0)


class StateSource(Protocol):
    def poll(self, timeout_s: float, spin_s: float = 0.0) -> Any | None:
        """The newest sample assembled within ``timeout_s`` (None if none)."""
        ...

    def heartbeat_seen(self) -> bool: ...

    def origin_known(self) -> None:
        """The local frame is set: the source may stop decoding global positions."""
        ...

    def origin_unknown(self) -> None:
        """The local frame is to be placed again (a vessel restart): decode them again."""
        ...

    def fileno(self) -> int | None: ...

    def counts(self) -> dict[str, int]: ...

    watch: VesselWatch  # the vessel's HEARTBEAT: armed, mode, type

    def now(self) -> float:
        """The loop's clock (mission seconds) the sample arrivals are stamped on."""
        ...

    def service(self) -> list[tuple[str, str, bool]]:
        """The exchanges with the vessel due now; lines to report as (key, text, is_alarm)."""
        ...


class CommandPort(Protocol):
    profile: str

    def send(self, stamp_us: int, thrust_N: float, steer: float) -> None: ...

    def send_neutral(self, stamp_us: int, final: bool = False) -> None: ...

    def poll(self, t: float) -> list[tuple[str, str]]:
        """Take the vessel's feedback; alarms as (key, text)."""
        ...

    def fileno(self) -> int | None:
        """A descriptor to wait on for feedback, None when the port has none."""
        ...

    def feedback(self) -> tuple:
        """(rudder rad, thrust N, rpm, fault bits, frames received, frames bad)."""
        ...

    def counts(self) -> dict[str, int]: ...

    def close(self) -> None: ...


class MavlinkStateSource:
    """State samples from a MAVLink link (drivers/mavlink_link.py), and the
    rest of being a good MAVLink citizen towards the vessel:

    * the vessel's HEARTBEATs go to a ``VesselWatch`` (``.watch``): armed,
      mode, type; the loop asks it before every command;
    * realtime (``hil.request_streams``): once the vessel is seen, ask it for
      the position and attitude messages at ``hil.ins_rate_hz`` and
      GPS_RAW_INT at ``hil.gnss_rate_hz`` with MAV_CMD_SET_MESSAGE_INTERVAL,
      one at a time, each waiting about 1 s for its COMMAND_ACK; on no answer
      (then for all) or a refusal, REQUEST_DATA_STREAM for the message's
      stream (POSITION, EXTRA1, EXTENDED_STATUS). Then a ``StreamMonitor``
      alarms on each stream slower than 70 % of what is needed. Never in lockstep;
    * command profile ``ardupilot``: read SYSID_MYGCS (and MAV_GCS_SYSID, its
      4.7+ name) and say so when the vessel obeys MANUAL_CONTROL from another
      system id than ours; read RC_OVERRIDE_TIME, how long the vessel holds the
      last MANUAL_CONTROL (``override_time_s``; -1 for ever, 0: it ignores them,
      alarmed; unanswered: its default, 3 s, said so);
    * ``arm`` / ``set_mode``: MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_DO_SET_MODE,
      only when asked (a human arms a boat), results reported in words.

    ``clock``: the realtime loop's clock; arrivals are stamped on it in
    mission seconds (times ``hil.speed_factor``). Without one (lockstep) the
    vessel's own stamps are the clock (StateAssembler), so runs repeat.
    ``service(t)`` does the exchanges and returns the lines to report as
    (key, text, is_alarm).
    """

    PARAM_NAMES = ("SYSID_MYGCS", "MAV_GCS_SYSID")
    OVERRIDE_PARAM = "RC_OVERRIDE_TIME"
    OVERRIDE_DEFAULT_S = 3.0  # ArduPilot's default (its parameter reference)

    def __init__(self, link, hil, clock=None, command_profile: str | None = None) -> None:
        self.link = link
        self.hil = hil
        self.vessel_system_id = hil.vessel_system_id
        self.vessel_component_id = hil.vessel_component_id
        self.other_components = 0  # messages of the vessel's system from its other components, ignored
        self.clock = clock
        self.scale = hil.speed_factor
        origin = (hil.origin_lat_deg, hil.origin_lon_deg, hil.origin_alt_m)
        self.asm = StateAssembler(source_system=hil.vessel_system_id, position_source=hil.position_source,
                                  origin=origin)
        self.profile = command_profile or hil.command_profile
        self.watch = VesselWatch(hil.vessel_system_id, hil.vessel_component_id, self.profile,
                                 hil.heartbeat_timeout_s)
        pos = self.asm.position_message
        self.needed = {pos: hil.ins_rate_hz, "ATTITUDE": hil.ins_rate_hz, "GPS_RAW_INT": hil.gnss_rate_hz}
        self.monitor = StreamMonitor(self.needed)
        self.requests = CommandQueue(1.0)
        self.commands = CommandQueue(1.0)  # --arm, --set-mode
        self.streams_asked = clock is not None and hil.request_streams
        self._started = False
        self._fallback: dict[int, float] = {}  # REQUEST_DATA_STREAM sent: stream id -> Hz
        self._events: list[tuple[str, str, bool]] = []
        self._params: dict[str, float] = {}
        self._param_tries = 0
        self._param_next = 0.0
        self._param_done = self.profile != "ardupilot"
        self._sysid_said = False
        self.override_time_s: float | None = None  # the vessel's RC_OVERRIDE_TIME, once read
        self._next_check = 0.0
        self.acks: list[tuple[str, int | None]] = []  # (what, result) of every command sent
        # the link's trust events (signing rejects, the source lock), when it has them
        self._link_events = getattr(link, "take_events", None)
        # decode only what the autopilot acts on (HIGHRES_IMU, SYSTEM_TIME are skipped)
        link.wanted = frozenset(
            getattr(mavlink2, f"MAVLINK_MSG_ID_{n}")
            for n in ("HEARTBEAT", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED",
                      "COMMAND_ACK", "PARAM_VALUE")
        )

    # ---------------------------------------------------------------- clock
    def now(self) -> float:
        """The loop's clock: mission seconds of the realtime clock, or the vessel's stamps."""
        if self.clock is not None:
            return self.clock.now() * self.scale
        return self.asm._rx

    def _rx(self) -> float | None:
        return None if self.clock is None else self.clock.now() * self.scale

    # ---------------------------------------------------------------- receiving
    def poll(self, timeout_s: float, spin_s: float = 0.0):
        return self.take(self.link.poll(timeout_s, spin_s=spin_s))

    def take(self, msgs) -> Any | None:
        """Take one batch of decoded messages; the new sample, if any."""
        rx = self._rx()
        changed = False
        asm = self.asm
        monitor = self.monitor
        sysid, compid = self.vessel_system_id, self.vessel_component_id
        rejected = asm.rejected
        for msg in msgs:
            if msg.get_srcSystem() == sysid and msg.get_srcComponent() != compid:
                # a companion computer, a camera: its ATTITUDE or PARAM_VALUE on its own clock is
                # not the vessel's (taken, it looked like the vessel's clock going back: a reset)
                self.other_components += 1
                continue
            mtype = msg.get_type()
            if mtype == "HEARTBEAT":
                hb = decode_heartbeat(msg)
                if hb is not None:
                    line = self.watch.heartbeat(rx if rx is not None else (asm._rx if asm._boot_ms is not None else None), hb)
                    if line is not None:
                        self._events.append(("vessel", line, False))
                continue
            if mtype == "COMMAND_ACK":
                self._on_ack(msg)
                continue
            if mtype == "PARAM_VALUE":
                self._on_param(msg)
                continue
            if asm.update(msg, rx):
                changed = True
            if rx is not None and msg.get_srcSystem() == sysid:
                monitor.arrival(mtype, rx)
        if asm.rejected != rejected:  # a value out of range, or not finite: never used, said (the batch's last)
            self._events.append(("state_rejected", f"vessel's {asm.last_rejected} refused "
                                 f"({asm.rejected} message(s) refused so far)", True))
        return asm.estimate() if changed else None

    def heartbeat_seen(self) -> bool:
        return self.watch.last is not None

    def origin_known(self) -> None:
        # from here on, in "local" mode, the position is LOCAL_POSITION_NED's and
        # the fix state GPS_RAW_INT's: GLOBAL_POSITION_INT need not be decoded any more
        if self.link.wanted is not None and self.hil.position_source == "local":
            self.link.wanted = self.link.wanted - {mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}

    def origin_unknown(self) -> None:
        """The local frame is to be placed again (a vessel restart): global positions again."""
        if self.link.wanted is not None:
            self.link.wanted = self.link.wanted | {mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}

    def fileno(self) -> int | None:
        return self.link.fileno()

    def describe(self) -> str:
        c = self.link.connection
        port = getattr(self.link, "local_port", None) if getattr(c, "port", None) == 0 else None
        return f"'{c.kind}:{c.host}:{port}'" if port is not None else f"'{c.url()}'"  # udpin:HOST:0: the port bound

    def missing(self) -> str | None:
        """What keeps a first usable sample from coming, in words (None: nothing)."""
        lacking = self.asm.missing()
        if lacking:
            refused = (f" ({self.asm.rejected} message(s) refused for a value out of range, the last: "
                       f"{self.asm.last_rejected})") if self.asm.rejected else ""
            return "no " + " and no ".join(lacking) + refused
        fix = self.asm.fix_type
        if fix is None:
            return "no GPS_RAW_INT (the fix)"
        if fix < mavlink2.GPS_FIX_TYPE_3D_FIX:
            return f"no 3D fix (GPS_RAW_INT fix_type {fix}: {enum_name('GPS_FIX_TYPE', fix)})"
        est = self.asm.estimate()
        if est is not None and not est.fix_ok:
            return "no recent GPS_RAW_INT (the last one is older than 2 s)"
        if est is not None and est.lat_deg is None:
            return "no GLOBAL_POSITION_INT (needed to place the vessel's local frame)"
        return None

    def counts(self) -> dict[str, int]:
        a = self.asm
        return {"asm_rejected": a.rejected, "asm_stale": a.stale, "asm_ignored": a.ignored,
                "asm_time_resets": a.time_resets, "vessel_heartbeats": self.watch.seen,
                "vessel_other_components": self.other_components}

    # ---------------------------------------------------------------- sending
    def _send(self, frame: bytes) -> None:
        self.link.send(frame)

    def _target(self) -> tuple[int, int]:
        return self.hil.vessel_system_id, self.hil.vessel_component_id

    def _on_ack(self, msg) -> None:
        ack = decode_command_ack(msg)
        if ack is None or ack.system != self.vessel_system_id:
            return
        if ack.target_system not in (0, self.link.mav.srcSystem):
            return  # another GCS's answer
        t = self.now()
        self.requests.ack(t, ack.command, ack.result) or self.commands.ack(t, ack.command, ack.result)

    def _on_param(self, msg) -> None:
        pv = decode_param_value(msg)
        if pv is None or pv.system != self.vessel_system_id:
            return
        if pv.name in self.PARAM_NAMES:
            self._params[pv.name] = pv.value
        elif pv.name == self.OVERRIDE_PARAM and self.override_time_s is None:
            v = self.override_time_s = float(pv.value)  # finite (decode_param_value drops the rest)
            if v == 0.0:
                self._events.append(("override", f"the vessel ignores MANUAL_CONTROL ({self.OVERRIDE_PARAM} = 0 "
                                     "disables RC overrides): set it to the seconds it should hold a command "
                                     f"({self.OVERRIDE_DEFAULT_S:g} by default)", True))

    def arm(self) -> None:
        """Ask the vessel to arm (MAV_CMD_COMPONENT_ARM_DISARM)."""
        self.commands.add("arming", mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, ("arm",))

    def set_mode(self, custom_mode: int) -> None:
        """Ask the vessel for a custom mode (MAV_CMD_DO_SET_MODE)."""
        name = rover_mode_name(custom_mode)
        self.commands.add(f"mode {name}", mavlink2.MAV_CMD_DO_SET_MODE, ("mode", custom_mode))

    def _start(self, t: float) -> None:
        self._started = True
        if self.streams_asked:
            for name, hz in self.needed.items():
                mid = getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")
                self.requests.add(f"SET_MESSAGE_INTERVAL {name}", mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                                  (name, mid, hz))
        self._param_next = t

    def _fallback_stream(self, name: str, hz: float) -> str:
        sid = STREAM_OF_MESSAGE[name]
        if self._fallback.get(sid, 0.0) < hz:
            self._fallback[sid] = hz
            self._send(encode_request_data_stream(self.link.mav, *self._target(), sid, hz))
        return enum_name("MAV_DATA_STREAM", sid)

    def service(self, t: float | None = None) -> list[tuple[str, str, bool]]:
        """The exchanges with the vessel due at loop time ``t``; the lines to report."""
        t = self.now() if t is None else t
        if self._link_events is not None:  # alarms: the loop says each kind at most once a second
            for kind, text, alarm in self._link_events():
                self._events.append((f"link-{kind}", text, alarm))
        if not self._started:
            if self.watch.last is None:
                return self._flush()
            self._start(t)
        mav = self.link.mav
        for item, result in self.requests.finished(t):
            name, _, hz = item.payload
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                continue
            if result is None:  # the vessel does not answer: the old way for everything
                streams = [self._fallback_stream(n, h) for n, h in self.needed.items()]
                self.requests.clear()
                self._events.append((
                    "rates", f"vessel {self.vessel_system_id} did not answer SET_MESSAGE_INTERVAL ({name}) "
                    f"within 1 s: asked with REQUEST_DATA_STREAM instead ({', '.join(dict.fromkeys(streams))})",
                    False))
            else:
                stream = self._fallback_stream(name, hz)
                self._events.append(("rates", f"vessel {self.vessel_system_id}: SET_MESSAGE_INTERVAL {name} at "
                                     f"{hz:g} Hz {result_text(result)}: asked with REQUEST_DATA_STREAM {stream}",
                                     result != mavlink2.MAV_RESULT_UNSUPPORTED))
        send = self.requests.next(t)
        if send is not None:
            name, mid, hz = send.payload
            self._send(encode_set_message_interval(mav, *self._target(), mid, hz))
        if self.streams_asked and self.requests.idle and self.monitor.t_start is None:
            self.monitor.start(t)
        self._service_commands(t)
        self._service_params(t)
        if self.monitor.t_start is not None and t >= self._next_check:
            self._next_check = t + 1.0
            self._events.extend(self.monitor.check(t))
        return self._flush()

    def _service_commands(self, t: float) -> None:
        for item, result in self.commands.finished(t):
            self.acks.append((item.label, result))
            ok = result == mavlink2.MAV_RESULT_ACCEPTED
            self._events.append(("command", f"{item.label} (COMMAND_LONG {enum_name('MAV_CMD', item.command)}): "
                                 f"{result_text(result)}" + ("" if ok else " by the vessel" if result is not None
                                                             else " within 1 s"), not ok))
        send = self.commands.next(t)
        if send is not None:
            mav = self.link.mav
            if send.payload[0] == "arm":
                self._send(encode_arm(mav, *self._target(), True))
            else:
                self._send(encode_set_mode(mav, *self._target(), send.payload[1]))

    def _service_params(self, t: float) -> None:
        if self._param_done:
            return
        ours = self.link.mav.srcSystem
        if not self._sysid_said and self._params:
            self._sysid_said = True
            name, value = next((n, self._params[n]) for n in self.PARAM_NAMES if n in self._params)
            gcs = int(round(value))
            if gcs != ours:
                self._events.append(("sysid", f"the vessel obeys MANUAL_CONTROL only from system {gcs} ({name} = "
                                     f"{gcs}) but the autopilot is system {ours}: set {name} = {ours} on the "
                                     f"vessel, or run the autopilot with hil.autopilot_system_id = {gcs}", True))
        if self._sysid_said and self.override_time_s is not None:
            self._param_done = True
            return
        if t < self._param_next:
            return
        if self._param_tries >= 3:
            self._param_done = True
            if not self._sysid_said:
                self._events.append(("sysid", f"vessel {self.vessel_system_id} did not answer PARAM_REQUEST_READ "
                                     f"{' / '.join(self.PARAM_NAMES)}: make sure it is {ours} (our system id), or "
                                     f"MANUAL_CONTROL is ignored", False))
            if self.override_time_s is None:
                self._events.append(("override", f"vessel {self.vessel_system_id} did not answer PARAM_REQUEST_READ "
                                     f"{self.OVERRIDE_PARAM}: taken as {self.OVERRIDE_DEFAULT_S:g} s (ArduPilot's "
                                     "default), how long it holds a command", False))
            return
        self._param_tries += 1
        self._param_next = t + 1.0
        names = () if self._sysid_said else self.PARAM_NAMES
        for name in (*names, *(() if self.override_time_s is not None else (self.OVERRIDE_PARAM,))):
            self._send(encode_param_request_read(self.link.mav, *self._target(), name))

    def _flush(self) -> list[tuple[str, str, bool]]:
        out, self._events = self._events, []
        return out


_LOCKSTEP_FLAG = mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP


def _hil_frame(mav, sysid: int, stamp_us: int, tn: float, sn: float, lockstep: bool = False) -> bytes:
    # the spec's flag: this command answers the state stamped stamp_us, in lockstep
    return encode_hil_actuator_values(mav, stamp_us, tn, sn, _LOCKSTEP_FLAG if lockstep else 0)


def _manual_frame(mav, sysid: int, stamp_us: int, tn: float, sn: float, lockstep: bool = False) -> bytes:
    return encode_manual_control(mav, sysid, tn, sn)


# MAVLink command profiles: name -> frame of (mav, vessel sysid, stamp, thrust, steer normalised, lockstep)
MAVLINK_PROFILES: dict[str, Callable[..., bytes]] = {"hil": _hil_frame, "ardupilot": _manual_frame}


class MavlinkCommandPort:
    """Commands over the MAVLink link the state comes on, in one of MAVLINK_PROFILES."""

    def __init__(self, link, profile: str, vessel_system_id: int, thrust_lim, steer_lim,
                 lockstep: bool = False) -> None:
        self.link = link
        self.profile = profile
        self._frame = MAVLINK_PROFILES[profile]
        self.lockstep = lockstep
        self.sysid = vessel_system_id
        self.thrust_lim = thrust_lim
        self.steer_lim = steer_lim

    def send(self, stamp_us: int, thrust_N: float, steer: float) -> None:
        tn = normalise(thrust_N, *self.thrust_lim)  # raises on NaN: never sent
        sn = normalise(steer, *self.steer_lim)
        self.link.send(self._frame(self.link.mav, self.sysid, stamp_us, tn, sn, self.lockstep))

    def send_normalised(self, stamp_us: int, tn: float, sn: float) -> None:
        """:meth:`send` of values the caller normalised with this port's limits (the loop has them)."""
        self.link.send(self._frame(self.link.mav, self.sysid, stamp_us, tn, sn, self.lockstep))

    def send_neutral(self, stamp_us: int, final: bool = False) -> None:
        """Neutral; ``final`` (the process's last words, outside lockstep): three times, as the
        CAN ports do, so that one datagram lost does not leave a Rover holding the command
        before it (full astern, say) for its RC_OVERRIDE_TIME."""
        frame = self._frame(self.link.mav, self.sysid, stamp_us, 0.0, 0.0, self.lockstep)
        self.link.send(frame)
        if final and not self.lockstep:
            for _ in range(2):
                self.link.send(self._frame(self.link.mav, self.sysid, stamp_us, 0.0, 0.0, self.lockstep))

    def poll(self, t: float) -> list[tuple[str, str]]:
        return []

    def fileno(self) -> int | None:
        return None

    def feedback(self) -> tuple:
        return NO_FEEDBACK

    def counts(self) -> dict[str, int]:
        return {}

    def close(self) -> None:
        pass  # the link is the state source's too; the app closes it


# every command profile, by link; the CAN ones are built by the app layer
COMMAND_PORTS = {"hil": "mavlink", "ardupilot": "mavlink", "dbc": "can", "dronecan": "can"}
