"""The vessel's seam for commands: where thrust and rudder demands come from.

One ``CommandSource`` interface, three kinds:

    MavlinkCommandSource   the MAVLink link, in a profile of MAVLINK_DECODERS:
                           hil (HIL_ACTUATOR_CONTROLS, stamped with the state it
                           answers) or ardupilot (MANUAL_CONTROL to our system id);
                           the vessel-side watchdog is the source's
    RoverCommandSource     the "ardupilot-rover" vessel profile: MANUAL_CONTROL
                           as ArduPilot Rover takes it (only from SYSID_MYGCS,
                           target this system, y steering, z throttle; the
                           override lapses after RC_OVERRIDE_TIME), applied
                           only when the vessel is armed in a pilot mode
    CanCommandSource       the CAN bus and its rudder and propulsion nodes
                           (plant_emulator/can_nodes.py, DBC or DroneCAN), which
                           supervise their command stream themselves

Every other message on the MAVLink link (a ground station's commands,
parameter requests, heartbeats) goes to ``on_message(msg, t)``, the
vessel's services (plant_emulator/services.py).

The emulator's loops (plant_emulator/emulator.py) call the same methods
whichever it has: ``after_publish`` (the nodes' status frames), ``answer``
and ``lockstep_demand`` (lockstep), ``tick`` and ``take`` (realtime).
"""

from __future__ import annotations

import math
import os
import time
from typing import Callable, NamedTuple

from drivers.mavlink_codec import decode_manual_control, hil_actuator_values
from plant_emulator.actuators import ActuatorCommand
from shipbase.numeric import denormalise, normalise

# lockstep: busy-wait this long for the answer before sleeping; SHIPHIL_SPIN_S overrides
# it (the test suite sets 0: on a machine busier than its cores a spin only takes CPU)
SPIN_S = float(os.environ.get("SHIPHIL_SPIN_S", "0.001"))
NO_CAN = (math.nan, math.nan, 0.0, 0.0, 0, 0)


class Demand(NamedTuple):
    """The command in effect: normalised (-1..1) for the record, the actuator
    command (N, rad or N m), and whether the vessel's safe state holds it."""

    applied_n: tuple[float, float]
    act: ActuatorCommand
    watchdog: bool


def _hil(msg, sysid: int):
    return hil_actuator_values(msg)


def _manual(msg, sysid: int):
    c = decode_manual_control(msg)
    return None if c is None or c.target_system != sysid else (None, c.thrust, c.steer)


# MAVLink command profiles: name -> (message type, decoder -> (answered stamp or None, thrust, steer) | None)
MAVLINK_DECODERS = {"hil": ("HIL_ACTUATOR_CONTROLS", _hil), "ardupilot": ("MANUAL_CONTROL", _manual)}


class MavlinkCommandSource:
    """Commands from the MAVLink link, with the vessel-side watchdog."""

    what = "command"

    def __init__(self, link, hil, thrust_lim, steer_lim, event: Callable[[float, str, str], None],
                 on_message: Callable[[object, float], None] | None = None) -> None:
        self.link = link
        self.hil = hil
        self.on_message = on_message or (lambda msg, t: None)
        self._type, self._decode_fn = MAVLINK_DECODERS[hil.command_profile]
        self.sysid = hil.vessel_system_id
        self.thrust_lim, self.steer_lim = thrust_lim, steer_lim
        self.event = event
        self.commands_ok = self.commands_bad = self.watchdog_events = 0
        self.nodes = None
        self._answer = (0.0, 0.0)
        self._cmd_n = (0.0, 0.0)
        self._last_cmd_t = -math.inf
        self._watchdog = True  # no command yet: neutral
        self._pending: list = []
        # commands are the autopilot's: another system id's are dropped, counted, alarmed
        self.autopilot_sysid = hil.autopilot_system_id
        self.foreign = 0
        self._foreign_t = -math.inf
        self._link_events = getattr(link, "take_events", None)
        # lockstep over a lossy link: commands naming the state they answer (profile "hil") can be
        # told from a late or repeated one, so a lost one is recovered by re-sending the state
        self.stamped = hil.command_profile == "hil"
        self.retransmits = 0  # the emulator's re-sent states (counted here for the history's counts)
        self.answers_other = 0  # lockstep: commands naming another state (late, repeated): ignored

    def link_events(self, t: float) -> None:
        """The link's trust events (signing rejects, the source lock) as the vessel's events."""
        if self._link_events is not None:
            for kind, text, alarm in self._link_events():
                self.event(t, text, "WARN" if alarm else "INFO")

    def decode(self, msg, t: float = 0.0):
        """(answered stamp or None, thrust, steer) in -1..1, or None if not a
        valid command; a message of another type goes to ``on_message``."""
        if msg.get_type() != self._type:
            self.on_message(msg, t)
            return None
        src = msg.get_srcSystem()
        if src != self.autopilot_sysid:
            self.foreign += 1
            if t - self._foreign_t >= 1.0 or t < self._foreign_t:
                self._foreign_t = t
                self.event(t, f"{self._type} from system {src} dropped ({self.foreign} so far): the autopilot "
                           f"is system {self.autopilot_sysid} (hil.autopilot_system_id)", "WARN")
            return None
        d = self._decode_fn(msg, self.sysid)
        if d is None:
            self.commands_bad += 1
        return d

    def actuator_command(self, n) -> ActuatorCommand:
        """Normalised (thrust, steer) -> the actuator command (N; rad or N m)."""
        return tuple.__new__(ActuatorCommand, (denormalise(n[0], *self.thrust_lim), denormalise(n[1], *self.steer_lim)))

    def stamp_key(self, stamp_us: int) -> int:
        return stamp_us

    def fileno(self):
        return self.link.fileno()

    def after_publish(self, pst) -> None:
        pass

    def record_fields(self) -> tuple:
        return NO_CAN

    # ---------------------------------------------------------------- lockstep
    def answer(self, t: float, stamp_us: int, timeout_s: float) -> bool:
        """Whether the command answering ``stamp_us`` (or, without a stamp in the
        profile, the first valid one) came within ``timeout_s``. The other
        messages of the batch still reach ``on_message``; commands after the
        answer are dropped (they answer nothing yet)."""
        answered = False
        msgs = self.link.poll(timeout_s, spin_s=SPIN_S)
        if self._link_events is not None and self.link.events:
            self.link_events(t)
        for msg in msgs:
            if answered:
                if msg.get_type() != self._type:
                    self.on_message(msg, t)
                continue
            d = self.decode(msg, t)
            if d is not None:
                if d[0] is None or d[0] == stamp_us:
                    self.commands_ok += 1
                    self._answer = (d[1], d[2])
                    answered = True
                else:  # an answer to an earlier state, repeated or late: it answers nothing now
                    self.answers_other += 1
        return answered

    def lockstep_demand(self, t: float) -> Demand:
        # the step's NamedTuple without its generated __new__ (a Python call)
        return tuple.__new__(Demand, (self._answer, self.actuator_command(self._answer), False))

    # ---------------------------------------------------------------- realtime
    def tick(self, t: float) -> Demand:
        """The command for the tick at ``t``: the latest taken since the last
        tick, or the safe state when none came for ``watchdog_s``."""
        for d in self._pending:
            self._cmd_n = (d[1], d[2])
            self._last_cmd_t = t
        self._pending.clear()
        hil = self.hil
        stale = t - self._last_cmd_t > hil.watchdog_s
        if stale and not self._watchdog and self._last_cmd_t > -math.inf:
            self.watchdog_events += 1
            self.event(t, f"watchdog: no valid command for {hil.watchdog_s:g} s; thrust zero, rudder amidships",
                       "WARN")
        if not stale and self._watchdog and self._last_cmd_t > -math.inf and t > 0:
            # the first command engages; only after a watchdog event is it a resumption
            self.event(t, "commands resumed" if self.watchdog_events else "commands engaged", "INFO")
        self._watchdog = stale
        applied = (0.0, 0.0) if stale else self._cmd_n
        return Demand(applied, self.actuator_command(applied), stale)

    def take(self, mission_time: Callable[[], float], timeout_s: float, latest_key: int) -> list[int]:
        """Take the commands arriving within ``timeout_s``; the stamps they
        answer. ``mission_time()``: the mission time now (for the CAN nodes)."""
        out = []
        msgs = self.link.poll(timeout_s)
        t = mission_time() if msgs else 0.0
        if self._link_events is not None and self.link.events:
            self.link_events(mission_time())
        for msg in msgs:
            d = self.decode(msg, t)
            if d is None:
                continue
            self.commands_ok += 1
            self._pending.append(d)
            if d[0] is not None:
                out.append(d[0])
        return out

    def counts(self) -> dict[str, int]:
        return {"commands_foreign": self.foreign, **self.lockstep_counts()}

    def lockstep_counts(self) -> dict[str, int]:
        return {"lockstep_retransmits": self.retransmits, "lockstep_answers_other": self.answers_other}


_INT16_MAX = 32767  # MANUAL_CONTROL: "this axis is not used" (the channel's override released)


class RoverCommandSource(MavlinkCommandSource):
    """MANUAL_CONTROL as ArduPilot Rover takes it (GCS_Common.cpp
    handle_manual_control, Rover's handle_manual_control_axes): only from the
    system SYSID_MYGCS and only to this system, y the steering and z the
    throttle channel's override (-1000..1000 around the channel's trim,
    clamped to the channel's range; INT16_MAX releases it), x and r ignored;
    RC_OVERRIDE_TIME after the last one the overrides lapse (-1 never, 0
    overrides disabled) and the channels go back to trim: no thrust, rudder
    amidships. The overrides reach the actuators only while the vessel
    (plant_emulator/vessel_profiles.py RoverVessel) is armed in MANUAL, ACRO
    or STEERING; otherwise, and in HOLD, thrust zero and rudder amidships.
    A Rover ignores the other senders silently; the emulator counts them
    (``manual_control_ignored``) and says so once on its console."""

    def __init__(self, link, hil, thrust_lim, steer_lim, event, vessel, on_message=None) -> None:
        super().__init__(link, hil.model_copy(update={"command_profile": "ardupilot"}), thrust_lim, steer_lim,
                         event, on_message)
        self.vessel = vessel
        self.cfg = hil.rover
        self.ignored = 0
        self._said: set[str] = set()
        self._lapsed = False

    def _once(self, key: str, t: float, text: str) -> None:
        if key not in self._said:
            self._said.add(key)
            self.event(t, text, "WARN", wire=False)

    def decode(self, msg, t: float = 0.0):
        mtype = msg.get_type()
        if mtype == "HIL_ACTUATOR_CONTROLS":
            self.ignored += 1
            self._once("hil", t, "ignoring HIL_ACTUATOR_CONTROLS: an ArduPilot Rover takes MANUAL_CONTROL "
                       "(run the autopilot with --profile ardupilot)")
            return None
        if mtype != "MANUAL_CONTROL":
            self.on_message(msg, t)
            return None
        try:
            src, target, y, z = int(msg.get_srcSystem()), int(msg.target), int(msg.y), int(msg.z)
        except Exception:
            self.commands_bad += 1
            return None
        if target != self.sysid:
            self.ignored += 1
            self._once(f"target{target}", t, f"MANUAL_CONTROL to system {target} ignored: this vessel is "
                       f"system {self.sysid}")
            return None
        if src != self.cfg.sysid_mygcs:
            self.ignored += 1
            self._once(f"src{src}", t, f"MANUAL_CONTROL from system {src} ignored, as a Rover does: SYSID_MYGCS "
                       f"is {self.cfg.sysid_mygcs} ([hil.rover] sysid_mygcs)")
            return None
        if self.cfg.rc_override_time_s == 0.0:  # RC_OVERRIDE_TIME 0: overrides disabled
            self.ignored += 1
            return None

        def axis(v: int) -> float:
            return 0.0 if v == _INT16_MAX else max(-1000, min(1000, v)) / 1000.0

        return (None, axis(z), axis(y))

    def tick(self, t: float) -> Demand:
        for d in self._pending:
            self._cmd_n = (d[1], d[2])
            self._last_cmd_t = t
        self._pending.clear()
        timeout = self.cfg.rc_override_time_s
        seen = self._last_cmd_t > -math.inf
        lapsed = not seen or (timeout > 0 and t - self._last_cmd_t > timeout)
        if lapsed and seen and not self._lapsed:
            self.watchdog_events += 1
            self.event(t, f"RC override lapsed: no MANUAL_CONTROL for {timeout:g} s (RC_OVERRIDE_TIME); "
                       f"throttle and steering at trim", "WARN")
        if not lapsed and self._lapsed and seen:
            self.event(t, "RC override resumed" if self.watchdog_events else "RC override engaged", "INFO")
        self._lapsed = lapsed
        self._watchdog = lapsed
        applied = self._cmd_n if not lapsed and self.vessel.applies_commands() else (0.0, 0.0)
        return Demand(applied, self.actuator_command(applied), lapsed)

    def counts(self) -> dict[str, int]:
        return {"manual_control_ignored": self.ignored, "commands_foreign": self.foreign, **self.lockstep_counts()}


class CanCommandSource:
    """Commands over CAN to the rudder and propulsion nodes."""

    what = "CAN command"

    def __init__(self, link, port, nodes, physics_step_s: float, thrust_lim, steer_lim,
                 event: Callable[[float, str, str], None],
                 on_message: Callable[[object, float], None] | None = None) -> None:
        self.link = link  # the MAVLink link: heartbeats and a ground station's requests come on it
        self.on_message = on_message or (lambda msg, t: None)
        self.port = port
        self.nodes = nodes
        self.physics_step_s = physics_step_s
        self.thrust_lim, self.steer_lim = thrust_lim, steer_lim
        self.event = event
        self.commands_ok = self.commands_bad = self.watchdog_events = 0
        self.status_errors = 0
        self.stamped = bool(getattr(nodes, "has_stamp", False))  # StampMs names the state answered
        self.retransmits = 0
        self.answers_other = 0

    def _link_events(self, t: float) -> None:
        take = getattr(self.link, "take_events", None)
        if take is not None:
            for kind, text, alarm in take():
                self.event(t, text, "WARN" if alarm else "INFO")

    def stamp_key(self, stamp_us: int) -> int:
        return (stamp_us // 1000) & 0xFFFF  # CAN commands name the state by the low 16 bits of its ms stamp

    def fileno(self):
        return self.link.fileno()

    def _send(self, frame) -> None:
        self.port.send_message(frame)

    def _flush(self, t: float) -> None:
        nodes = self.nodes
        for frame in nodes.outbox:
            self._send(frame)
        nodes.outbox.clear()
        for te, text, level in nodes.events:
            self.event(te, f"CAN {text}", level)
        nodes.events.clear()

    def _take(self, t: float, timeout_s: float = 0.0, limit: int = 1000) -> list:
        """Feed the queued frames (at most ``limit``) to the nodes; the commands accepted as new."""
        out = []
        for msg in self.port.receive(timeout_s, limit):
            c = self.nodes.handle(msg, t)
            if c is not None:
                out.append(c)
        self._flush(t)
        return out

    def after_publish(self, pst) -> None:
        """The nodes' status frames for the state just published."""
        a = pst.actuators
        try:
            frames = self.nodes.status(a.thrust_N, a.steer)
        except ValueError as exc:  # a value the frame cannot carry: counted, never fatal
            self.status_errors += 1
            if self.status_errors == 1:
                self.event(pst.steps * self.physics_step_s, f"CAN status frame not sent: {exc}", "WARN")
            return
        for frame in frames:
            self._send(frame)

    def record_fields(self) -> tuple:
        nodes = self.nodes
        sp, sr = nodes.safe()
        return (*nodes.demands(), float(sp), float(sr), nodes.rx_frames, sum(nodes.faults_sent.values()))

    def _demand(self) -> Demand:
        thrust, rudder = self.nodes.demands()
        return Demand((normalise(thrust, *self.thrust_lim), normalise(rudder, *self.steer_lim)),
                      ActuatorCommand(thrust, rudder), any(self.nodes.safe()))

    # ---------------------------------------------------------------- lockstep
    def answer(self, t: float, stamp_us: int, timeout_s: float) -> bool:
        """True once the nodes accepted the command whose StampMs names
        ``stamp_us`` (without a stamp signal, the first new command); busy-waits
        SPIN_S, then sleeps up to ``timeout_s`` on the bus and the MAVLink socket."""
        want_ms = self.stamp_key(stamp_us)
        spin_end = time.perf_counter() + SPIN_S
        while True:
            # one frame at a time: what follows the answer is the next step's
            for c in self._take(t, limit=1):
                if c.stamp_ms is None or c.stamp_ms == want_ms:
                    return True
                self.answers_other += 1
            if time.perf_counter() >= spin_end:
                break
        for msg in self.link.poll(0.0):  # heartbeats, a ground station's requests
            self.on_message(msg, t)
        self._link_events(t)
        fd = self.link.fileno()
        self.port.wait([fd] if fd is not None else [], timeout_s)
        return False

    def lockstep_demand(self, t: float) -> Demand:
        self.nodes.tick(t)
        self._flush(t)
        return self._demand()

    # ---------------------------------------------------------------- realtime
    def tick(self, t: float) -> Demand:
        self.nodes.tick(t)  # the nodes supervise their command stream themselves
        self._flush(t)
        return self._demand()

    def take(self, mission_time: Callable[[], float], timeout_s: float, latest_key: int) -> list[int]:
        fd = self.link.fileno()
        self.port.wait([fd] if fd is not None else [], timeout_s)
        out = []
        for c in self._take(mission_time()):
            self.commands_ok += 1
            # a command without a stamp (DroneCAN) answers the latest state
            out.append(latest_key if c.stamp_ms is None else c.stamp_ms)
        msgs = self.link.poll(0.0)  # heartbeats, a ground station's requests
        if getattr(self.link, "events", None):
            self._link_events(mission_time())
        if msgs:
            t = mission_time()
            for msg in msgs:
                self.on_message(msg, t)
        return out

    def counts(self) -> dict[str, int]:
        return {**self.nodes.counts(), "can_status_errors": self.status_errors,
                "lockstep_retransmits": self.retransmits, "lockstep_answers_other": self.answers_other,
                **{f"can_port_{k}": v for k, v in self.port.stats().items()}}
