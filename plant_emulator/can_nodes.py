"""The vessel's CAN actuator nodes: a rudder node and a propulsion node.

Each node supervises the command stream it consumes as a real actuator node
does, and falls back to its safe state (zero thrust; rudder amidships or held,
by config) when the stream cannot be trusted:

* a frame that fails its checks (bad checksum, wrong length, a signal out of
  range): rejected, safe state, a NODE_FAULT frame;
* an alive counter that does not move on by 1..3 (:func:`counter_verdict`):
  a repeated, old (replayed, delayed) or out-of-sequence frame is not news
  and is not applied; ``frozen_frames`` such frames in a row is a frozen
  sender: safe state, NODE_FAULT;
* no accepted command for ``command_timeout_s``: safe state, NODE_FAULT;
* with SecOC (``[can.secoc]``, drivers/can_secoc.py) a command is held until
  the authenticator frame that follows it verifies it; one whose MAC fails
  or whose freshness is stale is counted (``rejected_mac``,
  ``rejected_freshness``), reported at most once a second per kind and never
  applied, nor checked further: an unauthenticated frame has no say at all,
  so the node goes to its safe state only by its own timeout.

A node leaves the safe state after ``recover_frames`` good frames in a row,
each within ``command_timeout_s`` of the one before; after three entries into
the safe state within 5 s, ten times as many (:func:`latched`).
A fault frame is sent on entering the safe state and for each new reason
while in it (each reason once per stay), at most one every ``FAULT_REPEAT_S`` per node (a reason held back
goes out when the interval is over, if the node is still safe), never one for
every bad frame (a babbling sender must not make the node babble too); the status
frames carry the fault flags all along. Frames with
an id the node does not consume are counted and ignored.

The supervision is pure (:func:`on_command`, :func:`on_bad`, :func:`on_tick`
on an immutable :class:`NodeState`); :class:`DbcNodes` is the I/O around it
for the DBC profile (drivers/can_codec.py), :class:`DroneCanNodes` for the
DroneCAN profile (drivers/dronecan_codec.py).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

import can

from drivers.can_codec import (Command, CommandCodec, FaultCode, Mode, NodeId, Reject, RejectReason)
from shipbase.numeric import clip

FAULT_REPEAT_S = 0.1  # a node sends at most one fault frame this often
MAX_COUNTER_DELTA = 3  # an alive counter may skip this many - 1 frames (lost on the bus)
# a rudder demand beyond the steering gear's hard-over by more than this is
# out of range (the DBC's own range is checked by the codec first)
RUDDER_MARGIN_RAD = 0.1
# a node that entered its safe state LATCH_ENTRIES times within LATCH_WINDOW_S
# needs LATCH_FACTOR times recover_frames good frames to come back: an
# intermittently bad stream must not keep re-engaging the actuator
LATCH_ENTRIES = 3
LATCH_WINDOW_S = 5.0
LATCH_FACTOR = 10
FLAG_TIMEOUT = 1 << 2  # status Fault bit 2: command timeout
FLAG_REJECTED = 1 << 3  # status Fault bit 3: command rejected

# what a rejected command frame means to a node
REJECT_FAULT = {
    RejectReason.BAD_CHECKSUM: FaultCode.CHECKSUM_BAD,
    RejectReason.WRONG_LENGTH: FaultCode.WRONG_LENGTH,
    RejectReason.DLC_MISMATCH: FaultCode.WRONG_LENGTH,
    RejectReason.OUT_OF_RANGE: FaultCode.SIGNAL_OUT_OF_RANGE,
    RejectReason.DECODE_ERROR: FaultCode.SIGNAL_OUT_OF_RANGE,
}


@dataclass(frozen=True, slots=True)
class Supervision:
    timeout_s: float
    frozen_frames: int
    recover_frames: int
    hold_when_safe: bool  # rudder "hold" (else amidships / zero)
    counter_modulus: int = 16  # the alive counter's range (DroneCAN's transfer id: 32)
    max_delta: int = MAX_COUNTER_DELTA

    @classmethod
    def from_config(cls, can, node: str, counter_modulus: int = 16) -> "Supervision":
        return cls(can.command_timeout_s, can.frozen_frames, can.recover_frames,
                   node == "rudder" and can.rudder_safe == "hold", counter_modulus)


class NodeState(NamedTuple):
    safe: bool = True  # no command yet: safe outputs, but no fault
    reason: FaultCode | None = None  # why the node is safe (None: never commanded)
    last_counter: int | None = None
    stale_run: int = 0  # frames in a row that were not news (repeated, old or out of sequence)
    good_run: int = 0  # good frames in a row while safe
    last_ok_s: float = -math.inf
    demand: float = 0.0  # last accepted demand
    held: float = 0.0  # what a "hold" node keeps while safe
    entries: tuple[float, ...] = ()  # recent times the node entered its safe state
    latch_until: float = -math.inf  # latched (see latched()) until then
    reported: tuple = ()  # the fault codes reported in this stay in the safe state


def _enter_safe(st: NodeState, code: FaultCode, t: float) -> tuple[NodeState, FaultCode | None]:
    # each reason is reported once per stay in the safe state (reasons that
    # alternate, e.g. a frozen sender that also times out, do not babble)
    send = not st.safe or code not in st.reported
    reported = (code,) if not st.safe else (st.reported + (code,) if send else st.reported)
    held = st.demand if not st.safe else st.held
    entries, until = st.entries, st.latch_until
    if not st.safe:  # a new entry into the safe state: remembered for the latch
        entries = tuple(e for e in st.entries if t - e <= LATCH_WINDOW_S)[-(LATCH_ENTRIES - 1):] + (t,)
        if len(entries) >= LATCH_ENTRIES:
            until = t + LATCH_WINDOW_S
    elif t < until:  # more trouble while latched: the latch holds on
        until = t + LATCH_WINDOW_S
    return (st._replace(safe=True, reason=code, good_run=0, held=held, entries=entries, latch_until=until,
                        reported=reported), code if send else None)


def latched(st: NodeState, t: float) -> bool:
    """Entered the safe state ``LATCH_ENTRIES`` times within ``LATCH_WINDOW_S``
    (and no ``LATCH_WINDOW_S`` without trouble since): an intermittent stream;
    recovery then needs ``LATCH_FACTOR`` times the good frames."""
    return t < st.latch_until


def counter_verdict(sup: Supervision, last: int | None, counter: int) -> str:
    """E2E-style check of an alive counter against the last accepted one:
    "ok" (it moved on by 1..max_delta: frames may have been lost), "repeat"
    (it did not move), "old" (it went back: a delayed or replayed frame), or
    "jump" (too far forward: resynchronise on it, but do not apply it)."""
    if last is None:
        return "ok"
    d = (counter - last) % sup.counter_modulus
    if d == 0:
        return "repeat"
    if d <= sup.max_delta:
        return "ok"
    return "old" if d > sup.counter_modulus // 2 else "jump"


def on_command(sup: Supervision, st: NodeState, value: float, counter: int | None,
               t: float) -> tuple[NodeState, FaultCode | None]:
    """A command frame that passed the codec's checks; ``counter`` None: the
    profile has no alive counter.

    A frame that is not news (see :func:`counter_verdict`) is not applied and
    does not count as a sign of life; ``frozen_frames`` frames in a row
    without news (the last good one included) is a frozen sender. Recovery from the safe state needs ``recover_frames`` good
    frames in a row, each within ``timeout_s`` of the one before.
    """
    if counter is not None:
        verdict = counter_verdict(sup, st.last_counter, counter)
        if verdict != "ok":
            stale = st.stale_run + 1
            st = st._replace(stale_run=stale, last_counter=counter if verdict == "jump" else st.last_counter)
            if stale + 1 >= sup.frozen_frames:  # frozen_frames frames, the last good one included
                return _enter_safe(st, FaultCode.ALIVE_COUNTER_FROZEN, t)
            return st, None
    gap = t - st.last_ok_s
    st = st._replace(last_counter=counter, stale_run=0, last_ok_s=t, demand=value)
    if st.safe:
        run = st.good_run + 1 if gap <= sup.timeout_s else 1  # a silence breaks the run
        need = sup.recover_frames * (LATCH_FACTOR if latched(st, t) else 1)
        if st.reason is None or run >= need:
            return st._replace(safe=False, reason=None, good_run=0), None
        return st._replace(good_run=run), None
    return st, None


def on_bad(sup: Supervision, st: NodeState, code: FaultCode, t: float) -> tuple[NodeState, FaultCode | None]:
    """A command frame the codec rejected."""
    return _enter_safe(st, code, t)


def on_tick(sup: Supervision, st: NodeState, t: float) -> tuple[NodeState, FaultCode | None]:
    """Time passes: silence beyond the timeout (only once commanded)."""
    if st.last_ok_s > -math.inf and t - st.last_ok_s > sup.timeout_s and st.reason != FaultCode.COMMAND_TIMEOUT:
        if not st.safe or st.reason is not None:
            return _enter_safe(st, FaultCode.COMMAND_TIMEOUT, t)
    return st, None


def output(sup: Supervision, st: NodeState) -> float:
    """The demand the node's actuator follows."""
    if not st.safe:
        return st.demand
    return st.held if sup.hold_when_safe and st.reason is not None else 0.0


def flags(st: NodeState) -> int:
    if not st.safe or st.reason is None:
        return 0
    return FLAG_TIMEOUT if st.reason == FaultCode.COMMAND_TIMEOUT else FLAG_REJECTED


def _range(lo: float | None, hi: float | None) -> tuple[float, float]:
    return (-math.inf if lo is None else lo, math.inf if hi is None else hi)


def shaft_rpm(thrust_N: float, diameter_m: float, kt: float, rho: float = 1025.0) -> float:
    """Shaft speed of a propeller giving ``thrust_N``: T = K_T rho n^2 D^4 (sign kept)."""
    n = math.sqrt(abs(thrust_N) / (kt * rho * diameter_m**4))
    return math.copysign(60.0 * n, thrust_N)


class NodeCommand(NamedTuple):
    """A command both nodes accepted as new, in either profile: thrust (N),
    rudder (rad) and the state stamp it answers (low 16 bits of its ms; None
    when the profile carries no stamp, as DroneCAN's commands do)."""

    thrust_N: float
    rudder_rad: float
    stamp_ms: int | None


def _frame(fid_data: tuple[int, bytes]) -> can.Message:
    return can.Message(arbitration_id=fid_data[0], data=fid_data[1], is_extended_id=False, is_rx=False)


class DbcNodes:
    """The rudder and propulsion nodes of the DBC profile on one bus.

    ``handle(msg, t)`` feeds one received frame and returns the command if the
    frame was a command both nodes accepted as new (lockstep matches its stamp);
    ``tick(t)`` applies the timeout; ``status(...)`` builds the feedback frames.
    Fault frames to send are queued in :attr:`outbox`; frames are python-can
    Messages in both profiles.
    """

    def __init__(self, can_cfg, codec: CommandCodec, vessel) -> None:
        self.codec = codec
        # SecOC ([can.secoc], drivers/can_secoc.py): a command is held until its
        # authenticator verifies it, never applied otherwise
        self.auth = codec.auth
        self.auth_pending = can_cfg.secoc.pending
        self._unauth: list = []  # commands waiting for their authenticator, oldest first
        self.rejected_mac = 0
        self.rejected_freshness = 0
        self.resyncs = 0
        self._last_auth_alarm: dict[str, float] = {}
        self.has_stamp = codec.has_stamp
        self.sup = {"rudder": Supervision.from_config(can_cfg, "rudder"),
                    "propulsion": Supervision.from_config(can_cfg, "propulsion")}
        self.state = {"rudder": NodeState(), "propulsion": NodeState()}
        self.node_id = {"rudder": NodeId.RUDDER, "propulsion": NodeId.PROPULSION}
        self.command_id = codec.role_ids["command"]
        self.diameter_m = vessel.propeller_rudder.propeller_diameter_m
        self.kt = vessel.propeller_rudder.propeller_kt
        self.rudder_limit = vessel.propeller_rudder.rudder_max_rad + RUDDER_MARGIN_RAD
        # the status frames' value ranges, looked up once (status() runs every step)
        self._status_limits = {
            sig: _range(*codec.limits(msg, sig))
            for msg, sig in (("rudder_status", "rudder_angle"), ("propulsion_status", "thrust"),
                             ("propulsion_status", "shaft_speed"))
        }
        self.outbox: list[can.Message] = []
        self.counter = {"rudder": 0, "propulsion": 0, "fault": 0}
        self.rx_frames = 0
        self.accepted = 0
        self.rejects: Counter[str] = Counter()
        self.unknown_ids = 0
        self.faults_sent: Counter[str] = Counter()
        self.faults_suppressed = 0
        self._last_fault_t = {"rudder": -math.inf, "propulsion": -math.inf}
        self._pending = {"rudder": None, "propulsion": None}
        self.events: list[tuple[float, str, str]] = []  # (t, text, level) for the log

    def _fault(self, node: str, code: FaultCode | None, source_id: int, t: float) -> None:
        if code is None:
            return
        if t - self._last_fault_t[node] < FAULT_REPEAT_S:
            # a new reason while safe, too soon after the last report: the
            # latest one goes out when the interval is over (tick)
            self.faults_suppressed += 1
            self._pending[node] = (code, source_id)
            return
        self._pending[node] = None
        self._last_fault_t[node] = t
        self.counter["fault"] = (self.counter["fault"] + 1) % 16
        self.outbox.append(_frame(self.codec.encode_node_fault(self.node_id[node], code, source_id,
                                                               self.counter["fault"])))
        self.faults_sent[code.name.lower()] += 1
        self.events.append((t, f"{node} node: {code.name.lower()} (id 0x{source_id:03X}); safe state", "WARN"))

    def handle(self, msg, t: float) -> NodeCommand | None:
        self.rx_frames += 1
        fid = getattr(msg, "arbitration_id", None)
        ext = getattr(msg, "is_extended_id", False)
        if self.auth is not None and fid == self.auth.frame_id and not ext:
            return self._authenticate(msg, t)
        if fid != self.command_id or ext:
            self.unknown_ids += 1
            return None
        if self.auth is not None:
            # SecOC first, then the frame's own checks (as AUTOSAR orders SecOC
            # before E2E): an unauthenticated frame has no say at all
            if getattr(msg, "is_remote_frame", False) or getattr(msg, "is_error_frame", False):
                self.unknown_ids += 1
                return None
            self._unauth.append(msg)
            if len(self._unauth) > self.auth_pending:  # its authenticator never came
                self._unauth.pop(0)
                self._auth_reject("mac", t, "a command without a valid authenticator")
            return None
        return self._command(msg, t)

    def _auth_reject(self, kind: str, t: float, why: str, n: int = 1) -> None:
        """Counted; reported at most once a second per kind."""
        if kind == "mac":
            self.rejected_mac += n
        else:
            self.rejected_freshness += n
        if t - self._last_auth_alarm.get(kind, -math.inf) >= 1.0:
            self._last_auth_alarm[kind] = t
            total = self.rejected_mac if kind == "mac" else self.rejected_freshness
            self.events.append((t, f"nodes: SecOC {'MAC' if kind == 'mac' else 'freshness'} check failed: {why} "
                                   f"(id 0x{self.command_id:03X}; {total} so far); not applied", "WARN"))

    def _authenticate(self, msg, t: float) -> NodeCommand | None:
        """An authenticator frame: the newest waiting command it verifies is
        checked and applied; the others waiting are dropped, unauthenticated."""
        parsed = None
        if not (getattr(msg, "is_remote_frame", False) or getattr(msg, "is_error_frame", False)):
            parsed = self.auth.decode(getattr(msg, "data", b""))
        if parsed is None:
            self._auth_reject("mac", t, "a malformed authenticator")
            return None
        fv, tag = parsed
        secoc = self.auth.secoc
        stale = None
        for i in range(len(self._unauth) - 1, -1, -1):
            cand = self._unauth[i]
            v = secoc.check(self.command_id, bytes(cand.data), fv, tag)
            if v:
                secoc.accept(self.command_id, v)
                dropped = len(self._unauth) - 1
                self._unauth.clear()
                if dropped:
                    self._auth_reject("mac", t, "a command without a valid authenticator", dropped)
                if v.resynced:
                    self.resyncs += 1
                    self.events.append((t, f"nodes: SecOC freshness resynchronised on the clock at {v.freshness} "
                                           f"(id 0x{self.command_id:03X}: first frame, or a long gap)", "INFO"))
                return self._command(cand, t)
            if v.status == "stale" and stale is None:
                stale = i
        if stale is not None:
            del self._unauth[stale]
            self._auth_reject("freshness", t, "a replayed or delayed frame")
        else:
            self._auth_reject("mac", t, "an authenticator that verifies no command")
        return None

    def _command(self, msg, t: float) -> NodeCommand | None:
        res = self.codec.decode_message(msg)
        if isinstance(res, Reject):
            code = REJECT_FAULT.get(res.reason)
            if code is None:  # a remote frame on our id: not a command, ignored
                self.unknown_ids += 1
                return None
            self.rejects[code.name.lower()] += 1
            for node in self.state:
                before = self.state[node]
                self.state[node], f = on_bad(self.sup[node], before, code, t)
                self._fault(node, f, self.command_id, t)
            return None
        if not isinstance(res, Command):
            self.unknown_ids += 1
            return None
        if abs(res.rudder_rad) > self.rudder_limit:  # within the DBC, beyond this steering gear
            self.rejects["signal_out_of_range"] += 1
            for node in self.state:
                self.state[node], f = on_bad(self.sup[node], self.state[node], FaultCode.SIGNAL_OUT_OF_RANGE, t)
                self._fault(node, f, self.command_id, t)
            return None
        active = res.mode == Mode.ACTIVE
        values = {"rudder": res.rudder_rad if active else 0.0, "propulsion": res.thrust_N if active else 0.0}
        news = True
        for node in self.state:
            before = self.state[node]
            self.state[node], f = on_command(self.sup[node], before, values[node], res.counter, t)
            self._fault(node, f, self.command_id, t)
            news = news and self.state[node].last_ok_s == t and self.state[node].stale_run == 0
            if before.safe and not self.state[node].safe and before.reason is not None:
                self.events.append((t, f"{node} node: commands trusted again; safe state left", "INFO"))
        if news:
            self.accepted += 1
            return NodeCommand(res.thrust_N, res.rudder_rad, res.stamp_ms if self.has_stamp else None)
        self.rejects["stale_counter"] += 1  # repeated, old or out of sequence: not applied
        return None

    def tick(self, t: float) -> None:
        for node in self.state:
            before = self.state[node]
            self.state[node], f = on_tick(self.sup[node], before, t)
            self._fault(node, f, 0, t)
            p = self._pending[node]
            if p is not None and t - self._last_fault_t[node] >= FAULT_REPEAT_S:
                if self.state[node].safe:  # still safe: the held-back reason goes out now
                    self._fault(node, p[0], p[1], t)
                self._pending[node] = None

    def demands(self) -> tuple[float, float]:
        """(thrust N, rudder rad) the actuators follow."""
        return (output(self.sup["propulsion"], self.state["propulsion"]),
                output(self.sup["rudder"], self.state["rudder"]))

    def safe(self) -> tuple[bool, bool]:
        return self.state["propulsion"].safe, self.state["rudder"].safe

    def status(self, thrust_N: float, rudder_rad: float) -> list[can.Message]:
        """RUDDER_STATUS and PROPULSION_STATUS for the actual actuator outputs."""
        c = self.counter
        c["rudder"] = (c["rudder"] + 1) % 16
        c["propulsion"] = (c["propulsion"] + 1) % 16
        lim = self._status_limits
        rud = clip(rudder_rad, *lim["rudder_angle"])
        thr = clip(thrust_N, *lim["thrust"])
        rpm = clip(shaft_rpm(thr, self.diameter_m, self.kt), *lim["shaft_speed"])
        return [
            _frame(self.codec.encode_rudder_status(rud, flags(self.state["rudder"]), c["rudder"])),
            _frame(self.codec.encode_propulsion_status(thr, rpm, flags(self.state["propulsion"]), c["propulsion"])),
        ]

    def counts(self) -> dict[str, int]:
        secoc = {} if self.auth is None else {"can_rejected_mac": self.rejected_mac,
                                              "can_rejected_freshness": self.rejected_freshness,
                                              "can_secoc_resyncs": self.resyncs}
        return {"can_rx_frames": self.rx_frames, "can_accepted": self.accepted,
                "can_unknown_ids": self.unknown_ids, "can_faults_suppressed": self.faults_suppressed,
                **secoc,
                **{f"can_reject_{k}": v for k, v in self.rejects.items()},
                **{f"can_fault_{k}": v for k, v in self.faults_sent.items()}}


class DroneCanNodes:
    """The rudder node (actuator.ArrayCommand in, actuator.Status out) and the
    propulsion node (an ESC: esc.RawCommand in, esc.Status out; or, with
    ``can.dronecan.thrust_via = "actuator"``, a servo output taking its UNITLESS
    entry of the same ArrayCommand) of the DroneCAN profile, each with its own
    node id, NodeStatus at 1 Hz and answering uavcan.protocol.GetNodeInfo
    (name ``shiphil.emulator.rudder`` / ``shiphil.emulator.esc``, the software
    version given, hardware version 0.0, a unique id derived from the name and
    node id).

    The nodes follow ``[can.dronecan]``'s convention (actuator ids, command
    type; shipbase/config.py DroneCanConfig) and, as ArduPilot-style servos
    do, ignore commands with no entry of that type for their actuator id (and
    a RawCommand when the thrust goes by actuator): counted in
    ``ignored_commands`` and reported at most once a second per node. An
    ignored command is no sign of life: the timeout still runs.

    DroneCAN has no alive counter or checksum in the payload: the transfer id
    (5 bits, rolling, per data type and source) is supervised as the alive
    counter is, and the transfer layer's tail byte, toggle and CRC stand in
    for the checksum (a frame failing them is rejected by the codec). The
    other rules are the timeout, a value out of range (a rudder angle beyond
    the gear's hard-over by more than ``RUDDER_MARGIN_RAD``, a non-finite
    value) and a malformed transfer. Commands from any node but
    ``can.dronecan.autopilot_node_id`` are counted and ignored.
    The fault frame is the node's NodeStatus, sent at once with health
    ERROR and the fault code in ``vendor_specific_status_code``.

    Lockstep: commands carry no stamp, so ``handle`` returns the pair once a
    thrust and a rudder command have both arrived since the last pair.
    """

    has_stamp = False
    NAMES = {"rudder": "shiphil.emulator.rudder", "propulsion": "shiphil.emulator.esc"}

    def __init__(self, can_cfg, vessel, software_version: tuple[int, int] = (0, 0)) -> None:
        from drivers import dronecan_codec as dc

        self.dc = dc
        d = can_cfg.dronecan
        full_scale = vessel.propeller_rudder.rudder_max_rad  # a UNITLESS rudder's +-1
        self.rx = dc.DroneCanCodec.from_config(d, d.rudder_node_id, full_scale)
        self.tx = {"rudder": self.rx, "propulsion": dc.DroneCanCodec.from_config(d, d.esc_node_id, full_scale)}
        self.ids = {"rudder": d.rudder_node_id, "propulsion": d.esc_node_id}
        self.node_of_id = {v: k for k, v in self.ids.items()}
        self.thrust_by_actuator = d.thrust_via == "actuator"
        self.software_version = software_version
        self.unique_id = {node: dc.node_unique_id(self.NAMES[node], self.ids[node]) for node in self.ids}
        self.ignored_commands = 0
        self.node_info_answered = 0
        self._last_ignored_alarm = {"rudder": -math.inf, "propulsion": -math.inf}
        self.esc_index, self.actuator_id = d.esc_index, d.rudder_actuator_id
        self.autopilot_node_id = d.autopilot_node_id
        # a transfer id is a 5-bit rolling counter per data type and source:
        # supervised as the DBC's alive counter is
        self.sup = {"rudder": Supervision.from_config(can_cfg, "rudder", counter_modulus=32),
                    "propulsion": Supervision.from_config(can_cfg, "propulsion", counter_modulus=32)}
        self.state = {"rudder": NodeState(), "propulsion": NodeState()}
        self.thrust_lim = (vessel.limits.tau_u_min_N, vessel.limits.tau_u_max_N)
        self.rudder_limit = vessel.propeller_rudder.rudder_max_rad + RUDDER_MARGIN_RAD
        self.diameter_m = vessel.propeller_rudder.propeller_diameter_m
        self.kt = vessel.propeller_rudder.propeller_kt
        self.outbox: list[can.Message] = []
        self.events: list[tuple[float, str, str]] = []  # (t, text, level) for the log
        self.rx_frames = 0
        self.accepted = 0
        self.unknown_ids = 0
        self.rejects: Counter[str] = Counter()
        self.faults_sent: Counter[str] = Counter()
        self.faults_suppressed = 0
        self._last_fault_t = {"rudder": -math.inf, "propulsion": -math.inf}
        self._pending = {"rudder": None, "propulsion": None}
        self._pair = {"rudder": None, "propulsion": None}
        self._last_node_status = -math.inf
        self._t0 = None

    def _node_status(self, node: str, t: float, fault: FaultCode | None = None) -> can.Message:
        dc = self.dc
        st = self.state[node]
        health = dc.HEALTH_ERROR if fault is not None or (st.safe and st.reason is not None) else dc.HEALTH_OK
        code = int(fault if fault is not None else (st.reason or 0))
        up = int(max(0.0, t - (self._t0 if self._t0 is not None else t)))
        return self.tx[node].encode_node_status(up, health, dc.MODE_OPERATIONAL, code)

    def _fault(self, node: str, code: FaultCode | None, t: float) -> None:
        if code is None:
            return
        if t - self._last_fault_t[node] < FAULT_REPEAT_S:
            self.faults_suppressed += 1
            self._pending[node] = code
            return
        self._pending[node] = None
        self._last_fault_t[node] = t
        self.outbox += self._node_status(node, t, code)
        self.faults_sent[code.name.lower()] += 1
        self.events.append((t, f"{node} node: {code.name.lower()}; safe state", "WARN"))

    def _bad(self, node: str, code: FaultCode, t: float) -> None:
        self.rejects[code.name.lower()] += 1
        before = self.state[node]
        self.state[node], f = on_bad(self.sup[node], before, code, t)
        self._fault(node, f, t)

    def _ignored(self, nodes: tuple[str, ...], why: str, t: float) -> None:
        """A command not for these nodes' actuator ids or command type: counted,
        reported at most once a second per node."""
        self.ignored_commands += 1
        for node in nodes:
            if t - self._last_ignored_alarm[node] >= 1.0:
                self._last_ignored_alarm[node] = t
                self.events.append((t, f"{node} node: {why}; ignored (not its actuator id or command type)", "WARN"))

    def _answer_node_info(self, req, t: float) -> None:
        node = self.node_of_id.get(req.dest_node_id)
        if node is None:  # a request to another node
            self.unknown_ids += 1
            return
        st = self.state[node]
        dc = self.dc
        bad = st.safe and st.reason is not None
        self.outbox += self.tx[node].encode_get_node_info_response(
            req, name=self.NAMES[node], unique_id=self.unique_id[node], software_version=self.software_version,
            uptime_sec=int(max(0.0, t - (self._t0 if self._t0 is not None else t))),
            health=dc.HEALTH_ERROR if bad else dc.HEALTH_OK, mode=dc.MODE_OPERATIONAL,
            vendor_specific_status_code=int(st.reason or 0))
        self.node_info_answered += 1

    def handle(self, msg, t: float):
        if self._t0 is None:
            self._t0 = t
        self.rx_frames += 1
        dc = self.dc
        res = self.rx.feed(msg, t)
        if res is None:
            return None
        if isinstance(res, dc.GetNodeInfoRequest):
            self._answer_node_info(res, t)
            return None
        if isinstance(res, dc.Reject):
            r = res.reason
            if r is dc.RejectReason.NO_ENTRY_FOR_US:
                node = self._node_of(msg)
                nodes = ("rudder", "propulsion") if node == "rudder" and self.thrust_by_actuator else (node,)
                self._ignored(tuple(n for n in nodes if n is not None), res.detail, t)
                return None
            if r in (dc.RejectReason.UNKNOWN_DATA_TYPE, dc.RejectReason.STANDARD_ID, dc.RejectReason.OWN_NODE_ID,
                     dc.RejectReason.ANONYMOUS):
                self.unknown_ids += 1  # not ours
                return None
            node = self._node_of(msg)
            if node is None:
                self.rejects[r.name.lower()] += 1
                return None
            code = (FaultCode.SIGNAL_OUT_OF_RANGE if r in (dc.RejectReason.OUT_OF_RANGE, dc.RejectReason.NON_FINITE,
                                                            dc.RejectReason.DECODE_ERROR)
                    else FaultCode.WRONG_LENGTH)
            self._bad(node, code, t)
            return None
        values: dict[str, float] = {}  # node -> the demand this command carries for it
        if isinstance(res, dc.RawCommand):
            if self.thrust_by_actuator:  # the propulsion node is a servo output: an ESC command is not for it
                self._ignored(("propulsion",), f"esc.RawCommand from node {res.source_node_id}", t)
                return None
            values["propulsion"] = self._thrust_N(res.thrust)
        elif isinstance(res, dc.ActuatorCommand):
            if res.rudder_rad is not None:
                if abs(res.rudder_rad) > self.rudder_limit:
                    self._bad("rudder", FaultCode.SIGNAL_OUT_OF_RANGE, t)
                    return None
                values["rudder"] = res.rudder_rad
            if res.thrust is not None:
                values["propulsion"] = self._thrust_N(res.thrust)
        else:  # status traffic of other nodes
            self.unknown_ids += 1
            return None
        if res.source_node_id != self.autopilot_node_id:  # only our autopilot commands these nodes
            self.rejects["foreign_source"] += 1
            return None
        fresh = False
        for node, value in values.items():
            before = self.state[node]
            self.state[node], f = on_command(self.sup[node], before, value, res.transfer_id, t)
            self._fault(node, f, t)
            if self.state[node].last_ok_s != t or self.state[node].stale_run:
                self.rejects["stale_transfer_id"] += 1  # repeated, old or out of sequence: not applied
                continue
            if before.safe and not self.state[node].safe and before.reason is not None:
                self.events.append((t, f"{node} node: commands trusted again; safe state left", "INFO"))
            self._pair[node] = res
            fresh = True
        if fresh and self._pair["rudder"] is not None and self._pair["propulsion"] is not None:
            self._pair = {"rudder": None, "propulsion": None}
            self.accepted += 1
            thrust, rudder = self.demands()
            return NodeCommand(thrust, rudder, None)
        return None

    def _thrust_N(self, thrust: float) -> float:
        """-1..1 of the astern/ahead limits, in N."""
        return thrust * (self.thrust_lim[1] if thrust >= 0 else -self.thrust_lim[0])

    def _node_of(self, msg) -> str | None:
        """Which node a rejected frame was meant for, from its data type id."""
        try:
            dtid = (int(msg.arbitration_id) >> 8) & 0xFFFF
        except (TypeError, ValueError, AttributeError):
            return None
        return {self.dc.DTID_RAW_COMMAND: "propulsion", self.dc.DTID_ARRAY_COMMAND: "rudder"}.get(dtid)

    def tick(self, t: float) -> None:
        if self._t0 is None:
            self._t0 = t
        for node in self.state:
            before = self.state[node]
            self.state[node], f = on_tick(self.sup[node], before, t)
            self._fault(node, f, t)
            p = self._pending[node]
            if p is not None and t - self._last_fault_t[node] >= FAULT_REPEAT_S:
                if self.state[node].safe:
                    self._fault(node, p, t)
                self._pending[node] = None
        if t - self._last_node_status >= 1.0:
            self._last_node_status = t
            for node in self.state:
                self.outbox += self._node_status(node, t)

    def demands(self) -> tuple[float, float]:
        return (output(self.sup["propulsion"], self.state["propulsion"]),
                output(self.sup["rudder"], self.state["rudder"]))

    def safe(self) -> tuple[bool, bool]:
        return self.state["propulsion"].safe, self.state["rudder"].safe

    def status(self, thrust_N: float, rudder_rad: float) -> list[can.Message]:
        rpm = shaft_rpm(thrust_N, self.diameter_m, self.kt)
        return [*self.tx["rudder"].encode_actuator_status(self.actuator_id, rudder_rad),
                *self.tx["propulsion"].encode_esc_status(self.esc_index, rpm)]

    def counts(self) -> dict[str, int]:
        return {"can_rx_frames": self.rx_frames, "can_accepted": self.accepted,
                "can_unknown_ids": self.unknown_ids, "can_faults_suppressed": self.faults_suppressed,
                "can_ignored_commands": self.ignored_commands, "can_node_info_answered": self.node_info_answered,
                **{f"can_reject_{k}": v for k, v in self.rejects.items()},
                **{f"can_fault_{k}": v for k, v in self.faults_sent.items()}}
