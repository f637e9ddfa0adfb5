"""The autopilot's command output over CAN and its watch on the actuator
nodes' feedback: :class:`DbcCommandOutput` (a DBC, by default
configs/can/shiphil.dbc) and :class:`DroneCanCommandOutput` (DroneCAN).

Commands: one AP_COMMAND per control step (thrust in N, rudder angle in rad,
mode, the state stamp it answers in ms, a rolling alive counter, a checksum),
values clipped into the vessel's and the DBC's ranges, never NaN (the codec
refuses non-finite values before anything is sent).

Feedback: RUDDER_STATUS and PROPULSION_STATUS are decoded and kept as the
latest actual rudder angle, thrust, shaft speed and fault flags; NODE_FAULT
frames, fault flags appearing, a feedback counter that stops moving and
feedback silence beyond ``feedback_timeout_s`` raise alarms (returned as
text for the autopilot to report). Rejected frames and unknown ids are
counted and ignored.

SecOC (``[can.secoc]``, drivers/can_secoc.py): each AP_COMMAND is followed
by its authenticator frame (freshness and truncated MAC); the command counts
as delivered only if both frames were.
"""

from __future__ import annotations

import math
from collections import Counter

from drivers.can_codec import (Command, CommandCodec, FaultCode, Mode, NodeFault, PropulsionStatus, Reject,
                               RudderStatus)
from shipbase.numeric import clip
from drivers.can_link import CanPort

FEEDBACK = ("rudder", "propulsion")
# frames taken per control step: 200 at 50 Hz is 10,000 frames/s, more than a
# saturated 1 Mbit/s bus carries (~8,000 8-byte frames/s); a flood beyond that
# waits in the queue instead of stretching the control step
POLL_LIMIT = 200
TX_FAIL_ALARM = 5  # commands in a row not delivered: alarm
FINAL_TIMEOUT_S = 0.05  # the neutral commands at shutdown wait this long for the bus each


def _bounds(lim) -> tuple[float, float]:
    """A (lo, hi) with None for "no limit" as floats."""
    lo, hi = lim
    return (-math.inf if lo is None else lo, math.inf if hi is None else hi)


class _CommandOutput:
    """What both profiles keep: counters, the latest feedback, feedback silence."""

    profile = ""

    def __init__(self, can_cfg, port: CanPort) -> None:
        self.cfg = can_cfg
        self.port = port
        self.tx_commands = 0
        self.rx_feedback = 0
        self.rejects: Counter[str] = Counter()
        self.unknown_ids = 0
        self.node_faults: Counter[str] = Counter()
        self.fb_rudder = math.nan
        self.fb_thrust = math.nan
        self.fb_rpm = math.nan
        self.fb_fault = 0
        self._last_t = {k: None for k in FEEDBACK}  # when each node's feedback last came
        self._silent = {k: False for k in FEEDBACK}
        self._never = {k: False for k in FEEDBACK}
        self._first_tx_t: float | None = None
        self._now = 0.0  # mission time of the latest poll
        self._tx_fail_run = 0
        self._pending_alarms: list[tuple[str, str]] = []

    def _heard(self, node: str, t: float) -> list[tuple[str, str]]:
        self._last_t[node] = t
        if self._silent[node]:
            self._silent[node] = False
            return [(f"back {node}", f"{node} node feedback back")]
        return []

    def _silence(self, t: float) -> list[tuple[str, str]]:
        alarms = []
        for node in FEEDBACK:
            last = self._last_t[node]
            if last is not None and t - last > self.cfg.feedback_timeout_s and not self._silent[node]:
                self._silent[node] = True
                alarms.append((f"silent {node}", f"{node} node feedback silent for {self.cfg.feedback_timeout_s:g} s"))
            if last is None and self._first_tx_t is not None and not self._never[node] \
                    and t - self._first_tx_t > self.cfg.feedback_timeout_s:
                self._never[node] = True  # wrong channel, bitrate or ids, or the node is off
                alarms.append((f"never {node}", f"no feedback from the {node} node "
                               f"{self.cfg.feedback_timeout_s:g} s after the first command ({self.port.description})"))
        return alarms

    def _sent(self, ok: bool) -> None:
        """Account for a command handed to the bus (``ok``: delivered everywhere)."""
        if self._first_tx_t is None:
            self._first_tx_t = self._now
        self._tx_fail_run = 0 if ok else self._tx_fail_run + 1
        if self._tx_fail_run == TX_FAIL_ALARM:
            self._pending_alarms.append(("tx", f"{TX_FAIL_ALARM} commands in a row not delivered on "
                                               f"{self.port.description} (bus off, or a node's queue full)"))

    # the CommandPort interface (autopilot/ports.py)
    def fileno(self) -> int | None:
        return self.port.fileno()

    def feedback(self) -> tuple:
        return (self.fb_rudder, self.fb_thrust, self.fb_rpm, self.fb_fault, self.port.rx_frames,
                sum(self.rejects.values()) + self.unknown_ids)

    def describe(self) -> str:
        c = self.cfg
        return (f"commands over CAN, profile {self.profile}\nbus: {self.port.description}\n"
                f"frame log: {self.port.log_path or 'none'}\n"
                f"node command timeout {c.command_timeout_s:g} s, frozen counter after "
                f"{c.frozen_frames} frames, rudder safe state: {c.rudder_safe}")

    def close(self) -> None:
        self.port.close()

    def counts(self) -> dict[str, int]:
        return {"can_tx_commands": self.tx_commands, "can_rx_feedback": self.rx_feedback,
                "can_unknown_ids": self.unknown_ids, "can_rejected": sum(self.rejects.values()),
                "can_node_faults": sum(self.node_faults.values()),
                **{f"can_reject_{k}": v for k, v in self.rejects.items()},
                **{f"can_node_fault_{k}": v for k, v in self.node_faults.items()},
                **{f"can_port_{k}": v for k, v in self.port.stats().items()}}


class DbcCommandOutput(_CommandOutput):
    profile = "dbc"

    def __init__(self, can_cfg, port: CanPort, codec: CommandCodec, thrust_lim, rudder_lim) -> None:
        super().__init__(can_cfg, port)
        self.codec = codec
        tlo, thi = codec.limits("command", "thrust_demand")
        rlo, rhi = codec.limits("command", "rudder_demand")
        self.thrust_lim = (max(thrust_lim[0], tlo if tlo is not None else -math.inf),
                           min(thrust_lim[1], thi if thi is not None else math.inf))
        self.rudder_lim = (max(rudder_lim[0], rlo if rlo is not None else -math.inf),
                           min(rudder_lim[1], rhi if rhi is not None else math.inf))
        self.counter = 0
        self.auth = codec.auth  # SecOC ([can.secoc]): each command is followed by its authenticator
        self._last = {k: None for k in FEEDBACK}  # (counter, repeats)
        self._frozen = {k: False for k in FEEDBACK}
        self._flags = {k: 0 for k in FEEDBACK}

    def describe(self) -> str:
        a = self.auth
        if a is None:
            return super().describe() + "\nSecOC: off"
        return (f"{super().describe()}\nSecOC: each command followed by {a.msg.name} 0x{a.frame_id:03X}, "
                f"HMAC-SHA256 truncated to {a.secoc.mac_bits} bits, {a.secoc.freshness_bits}-bit freshness")

    # ---------------------------------------------------------------- commands
    def send(self, stamp_us: int, thrust_N: float, rudder_rad: float) -> tuple[float, float]:
        """Send an active command; returns the values sent (after clipping)."""
        t = clip(float(thrust_N), *_bounds(self.thrust_lim))
        r = clip(float(rudder_rad), *_bounds(self.rudder_lim))
        self._send(stamp_us, t, r, Mode.ACTIVE)
        return t, r

    def send_neutral(self, stamp_us: int, final: bool = False) -> None:
        """Neutral (zero thrust, rudder amidships); ``final``: the last words at
        shutdown, sent three times and waited for (up to 50 ms each)."""
        for _ in range(3 if final else 1):
            self._send(stamp_us, 0.0, 0.0, Mode.NEUTRAL, FINAL_TIMEOUT_S if final else 0.0)

    def _send(self, stamp_us: int, thrust_N: float, rudder_rad: float, mode: Mode, timeout_s: float = 0.0) -> None:
        counter = (self.counter + 1) % 16
        # raises on NaN before anything is sent (and before the counter moves)
        fid, data = self.codec.encode_command(thrust_N, rudder_rad, mode, int(stamp_us) // 1000, counter)
        self.counter = counter
        ok = self.port.send(fid, data, timeout_s=timeout_s)
        if self.auth is not None:  # SecOC: the authenticator follows its command
            afid, adata = self.auth.encode(fid, data)
            ok = self.port.send(afid, adata, timeout_s=timeout_s) and ok
        self._sent(ok)
        self.tx_commands += 1

    # ---------------------------------------------------------------- feedback
    def poll(self, t: float) -> list[tuple[str, str]]:
        """Take the queued frames; the alarms raised, as (kind, text): the
        autopilot reports each kind at most once a second."""
        self._now = t
        alarms, self._pending_alarms = self._pending_alarms, []
        for msg in self.port.receive(0.0, POLL_LIMIT):
            if self.auth is not None and msg.arbitration_id == self.auth.frame_id and not msg.is_extended_id:
                self.rejects["foreign_command"] += 1  # only this node authenticates commands
                alarms.append(("foreign", "another node is sending command authenticators on the bus"))
                continue
            res = self.codec.decode_message(msg)
            if isinstance(res, Reject):
                if res.reason.name in ("UNKNOWN_ID", "EXTENDED_ID"):
                    self.unknown_ids += 1
                else:
                    self.rejects[res.reason.name.lower()] += 1
                continue
            if isinstance(res, NodeFault):
                name = res.fault_code.name.lower()
                self.node_faults[name] += 1
                node = res.node_id.name.lower()
                alarms.append((f"fault {node} {name}", f"{node} node fault: {name} (frame 0x{res.source_id:03X})"))
                continue
            if isinstance(res, Command):  # another commander on the bus
                self.rejects["foreign_command"] += 1
                alarms.append(("foreign", "another node is sending AP_COMMAND on the bus"))
                continue
            node = "rudder" if isinstance(res, RudderStatus) else "propulsion"
            alarms += self._feedback(node, res, t)
        return alarms + self._silence(t)

    def _feedback(self, node: str, res: RudderStatus | PropulsionStatus, t: float) -> list[tuple[str, str]]:
        alarms = []
        self.rx_feedback += 1
        prev = self._last[node]
        repeats = prev[1] + 1 if prev is not None and prev[0] == res.counter else 0
        self._last[node] = (res.counter, repeats)
        if repeats + 1 >= self.cfg.frozen_frames:
            if not self._frozen[node]:
                self._frozen[node] = True
                alarms.append((f"frozen {node}", f"{node} node feedback alive counter frozen at {res.counter}"))
            return alarms
        if repeats:
            return alarms  # a repeat is no news
        self._frozen[node] = False
        alarms += self._heard(node, t)
        if isinstance(res, RudderStatus):
            self.fb_rudder = res.rudder_rad
        else:
            self.fb_thrust, self.fb_rpm = res.thrust_N, res.shaft_rpm
        if res.fault and not self._flags[node]:
            alarms.append((f"flags {node}", f"{node} node reports fault flags 0x{res.fault:02X}"))
        self._flags[node] = res.fault
        self.fb_fault = self._flags["rudder"] | (self._flags["propulsion"] << 8)
        return alarms



class DroneCanCommandOutput(_CommandOutput):
    """Commands in the DroneCAN profile, by ``[can.dronecan]``'s convention:
    uavcan.equipment.esc.RawCommand for thrust (-8191..8191 of the
    astern/ahead limits, 0 = stop) and uavcan.equipment.actuator.ArrayCommand
    for the rudder (entry ``rudder_actuator_id``: the angle in rad, POSITION,
    or -1..1 of the hard-over, UNITLESS), one of each per step; or, with
    ``thrust_via = "actuator"``, one ArrayCommand a step holding both (the thrust
    UNITLESS, -1..1 of the astern/ahead limits), as ArduPilot drives DroneCAN
    servos. This node's NodeStatus goes out at 1 Hz and it answers
    uavcan.protocol.GetNodeInfo (name ``shiphil.autopilot``). Feedback:
    actuator.Status (rudder position) and esc.Status (shaft rpm) from the
    nodes; a node's NodeStatus with health other than OK is its fault report
    (its vendor-specific status code names the fault), a node silent beyond
    ``feedback_timeout_s`` an alarm."""

    profile = "dronecan"
    NAME = "shiphil.autopilot"

    def __init__(self, can_cfg, port: CanPort, thrust_lim, rudder_lim,
                 software_version: tuple[int, int] = (0, 0)) -> None:
        from drivers import dronecan_codec as dc

        super().__init__(can_cfg, port)  # fb_thrust stays NaN: an ESC reports speed, not thrust
        self.dc = dc
        d = can_cfg.dronecan
        self.codec = dc.DroneCanCodec.from_config(d, d.autopilot_node_id, rudder_lim[1])
        self.thrust_by_actuator = d.thrust_via == "actuator"
        self.software_version = software_version
        self.unique_id = dc.node_unique_id(self.NAME, d.autopilot_node_id)
        self.node_info_answered = 0
        self.thrust_lim = thrust_lim
        self.rudder_lim = rudder_lim
        self.nodes = {d.rudder_node_id: "rudder", d.esc_node_id: "propulsion"}
        self._health = {k: 0 for k in FEEDBACK}
        self._last_status = -math.inf
        self._t0 = None

    def send(self, stamp_us: int, thrust_N: float, rudder_rad: float) -> tuple[float, float]:
        lo, hi = self.thrust_lim
        t = clip(float(thrust_N), *_bounds((lo, hi)))
        r = clip(float(rudder_rad), *_bounds(self.rudder_lim))
        n = t / hi if t >= 0 else t / -lo
        self._send(n, r)
        return t, r

    def send_neutral(self, stamp_us: int, final: bool = False) -> None:
        for _ in range(3 if final else 1):
            self._send(0.0, 0.0, FINAL_TIMEOUT_S if final else 0.0)

    def _send(self, thrust_n: float, rudder_rad: float, timeout_s: float = 0.0) -> None:
        if self.thrust_by_actuator:  # one ArrayCommand: the rudder's and the thrust's entries
            msgs = self.codec.encode_rudder_command(rudder_rad, thrust=thrust_n)
        else:
            msgs = [*self.codec.encode_raw_command(thrust_n), *self.codec.encode_rudder_command(rudder_rad)]
        ok = True
        for m in msgs:
            ok = self.port.send_message(m, timeout_s=timeout_s) and ok
        self._sent(ok)
        self.tx_commands += 1

    def poll(self, t: float) -> list[tuple[str, str]]:
        dc = self.dc
        self._now = t
        if self._t0 is None:
            self._t0 = t
        if t - self._last_status >= 1.0:  # every DroneCAN node says it is alive at 1 Hz
            self._last_status = t
            for m in self.codec.encode_node_status(int(t - self._t0), dc.HEALTH_OK, dc.MODE_OPERATIONAL):
                self.port.send_message(m)
        alarms, self._pending_alarms = self._pending_alarms, []
        for msg in self.port.receive(0.0, POLL_LIMIT):
            res = self.codec.feed(msg, t)
            if res is None:
                continue
            if isinstance(res, dc.GetNodeInfoRequest):
                self._answer_node_info(res, t)
                continue
            if isinstance(res, dc.Reject):
                if res.reason in (dc.RejectReason.UNKNOWN_DATA_TYPE, dc.RejectReason.STANDARD_ID,
                                  dc.RejectReason.NO_ENTRY_FOR_US):
                    self.unknown_ids += 1
                else:
                    self.rejects[res.reason.name.lower()] += 1
                continue
            node = self.nodes.get(res.source_node_id)
            if node is None:
                if isinstance(res, (dc.RawCommand, dc.ActuatorCommand)):
                    self.rejects["foreign_command"] += 1
                    alarms.append(("foreign", f"another node ({res.source_node_id}) is sending commands on the bus"))
                else:
                    self.unknown_ids += 1
                continue
            if isinstance(res, dc.NodeStatus):
                if res.health != dc.HEALTH_OK and self._health[node] == dc.HEALTH_OK:
                    code = res.vendor_specific_status_code
                    name = FaultCode(code).name.lower() if code in _CODES else f"code {code}"
                    self.node_faults[name] += 1
                    alarms.append((f"fault {node} {name}", f"{node} node fault: {name} (health {res.health})"))
                self._health[node] = res.health
                self.fb_fault = (self._health["rudder"] | (self._health["propulsion"] << 8))
                continue
            if isinstance(res, dc.ActuatorStatus):
                self.fb_rudder = res.position_rad
            elif isinstance(res, dc.EscStatus):
                self.fb_rpm = float(res.rpm)
            else:
                self.rejects["foreign_command"] += 1
                continue
            self.rx_feedback += 1
            alarms += self._heard(node, t)
        return alarms + self._silence(t)



    def _answer_node_info(self, req, t: float) -> None:
        if req.dest_node_id != self.codec.node_id:  # a request to another node
            self.unknown_ids += 1
            return
        dc = self.dc
        for m in self.codec.encode_get_node_info_response(
                req, name=self.NAME, unique_id=self.unique_id, software_version=self.software_version,
                uptime_sec=int(max(0.0, t - (self._t0 if self._t0 is not None else t))),
                health=dc.HEALTH_OK, mode=dc.MODE_OPERATIONAL):
            self.port.send_message(m)
        self.node_info_answered += 1

    def describe(self) -> str:
        d = self.cfg.dronecan
        thrust = (f"thrust: ArrayCommand actuator {d.thrust_actuator_id} UNITLESS" if self.thrust_by_actuator
                  else f"thrust: esc.RawCommand index {d.esc_index}")
        return (f"{super().describe()}\nrudder: ArrayCommand actuator {d.rudder_actuator_id} "
                f"{d.command_type.upper()}, {thrust}; node ids: autopilot {d.autopilot_node_id}, "
                f"rudder {d.rudder_node_id}, ESC {d.esc_node_id}")

    def counts(self) -> dict[str, int]:
        return {**super().counts(), "can_node_info_answered": self.node_info_answered}


_CODES = frozenset(int(c) for c in FaultCode)
