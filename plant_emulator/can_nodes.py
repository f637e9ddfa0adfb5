"""The vessel's CAN actuator nodes: a rudder node and a propulsion node.

Each node supervises the command stream it consumes as a real actuator node
does, and falls back to its safe state (zero thrust; rudder amidships or held,
by config) when the stream cannot be trusted:

* a frame that fails its checks (bad checksum, wrong length, a signal out of
  range): rejected, safe state, a NODE_FAULT frame;
* an alive counter that does not move: a frame repeating the previous
  counter is not news and is not applied; ``frozen_frames`` frames in a row
  with one counter value is a frozen sender: safe state, NODE_FAULT;
* no accepted command for ``command_timeout_s``: safe state, NODE_FAULT.

A node leaves the safe state after ``recover_frames`` good frames in a row.
A fault frame is sent on entering the safe state and when the reason
changes, at most every ``FAULT_REPEAT_S`` per node while safe, never for every
bad frame (a babbling sender must not make the node babble too); the status
frames carry the fault flags all along. Frames with
an id the node does not consume are counted and ignored.

The supervision is pure (:func:`on_command`, :func:`on_bad`, :func:`on_tick`
on an immutable :class:`NodeState`); :class:`DbcNodes` is the I/O around it
for the DBC profile (drivers/can_codec.py).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

from drivers.can_codec import (Command, CommandCodec, FaultCode, Mode, NodeId, PropulsionStatus,
                               Reject, RejectReason)

FAULT_REPEAT_S = 0.1  # a safe node reports a new reason at most this often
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

    @classmethod
    def from_config(cls, can, node: str) -> "Supervision":
        return cls(can.command_timeout_s, can.frozen_frames, can.recover_frames,
                   node == "rudder" and can.rudder_safe == "hold")


class NodeState(NamedTuple):
    safe: bool = True  # no command yet: safe outputs, but no fault
    reason: FaultCode | None = None  # why the node is safe (None: never commanded)
    last_counter: int | None = None
    same_count: int = 0  # frames in a row carrying last_counter
    good_run: int = 0  # good frames in a row while safe
    last_ok_s: float = -math.inf
    demand: float = 0.0  # last accepted demand
    held: float = 0.0  # what a "hold" node keeps while safe


def _enter_safe(st: NodeState, code: FaultCode) -> tuple[NodeState, FaultCode | None]:
    send = not st.safe or st.reason != code
    held = st.demand if not st.safe else st.held
    return st._replace(safe=True, reason=code, good_run=0, held=held), (code if send else None)


def on_command(sup: Supervision, st: NodeState, value: float, counter: int | None,
               t: float) -> tuple[NodeState, FaultCode | None]:
    """A command frame that passed the codec's checks; ``counter`` None: the
    profile has no alive counter (DroneCAN)."""
    if counter is not None and counter == st.last_counter:
        same = st.same_count + 1
        st = st._replace(same_count=same)
        if same >= sup.frozen_frames:
            return _enter_safe(st, FaultCode.ALIVE_COUNTER_FROZEN)
        return st, None
    st = st._replace(last_counter=counter, same_count=1, last_ok_s=t, demand=value)
    if st.safe:
        run = st.good_run + 1
        if st.reason is None or run >= sup.recover_frames:
            return st._replace(safe=False, reason=None, good_run=0), None
        return st._replace(good_run=run), None
    return st, None


def on_bad(sup: Supervision, st: NodeState, code: FaultCode, t: float) -> tuple[NodeState, FaultCode | None]:
    """A command frame the codec rejected."""
    return _enter_safe(st, code)


def on_tick(sup: Supervision, st: NodeState, t: float) -> tuple[NodeState, FaultCode | None]:
    """Time passes: silence beyond the timeout (only once commanded)."""
    if st.last_ok_s > -math.inf and t - st.last_ok_s > sup.timeout_s and st.reason != FaultCode.COMMAND_TIMEOUT:
        if not st.safe or st.reason is not None:
            return _enter_safe(st, FaultCode.COMMAND_TIMEOUT)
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


def shaft_rpm(thrust_N: float, diameter_m: float, kt: float, rho: float = 1025.0) -> float:
    """Shaft speed of a propeller giving ``thrust_N``: T = K_T rho n^2 D^4 (sign kept)."""
    n = math.sqrt(abs(thrust_N) / (kt * rho * diameter_m**4))
    return math.copysign(60.0 * n, thrust_N)


class DbcNodes:
    """The rudder and propulsion nodes of the DBC profile on one bus.

    ``handle(msg, t)`` feeds one received frame and returns the command if the
    frame was a command both nodes accepted as new (lockstep matches its stamp);
    ``tick(t)`` applies the timeout; ``status(...)`` builds the feedback frames.
    Fault frames to send are queued in :attr:`outbox` as (id, data).
    """

    def __init__(self, can_cfg, codec: CommandCodec, vessel) -> None:
        self.codec = codec
        self.sup = {"rudder": Supervision.from_config(can_cfg, "rudder"),
                    "propulsion": Supervision.from_config(can_cfg, "propulsion")}
        self.state = {"rudder": NodeState(), "propulsion": NodeState()}
        self.node_id = {"rudder": NodeId.RUDDER, "propulsion": NodeId.PROPULSION}
        self.command_id = codec.role_ids["command"]
        self.diameter_m = vessel.propeller_rudder.propeller_diameter_m
        self.kt = vessel.propeller_rudder.propeller_kt
        self.outbox: list[tuple[int, bytes]] = []
        self.counter = {"rudder": 0, "propulsion": 0, "fault": 0}
        self.rx_frames = 0
        self.accepted = 0
        self.rejects: Counter[str] = Counter()
        self.unknown_ids = 0
        self.faults_sent: Counter[str] = Counter()
        self.faults_suppressed = 0
        self._last_fault_t = {"rudder": -math.inf, "propulsion": -math.inf}
        self.events: list[tuple[float, str]] = []  # (t, text) for the log

    def _fault(self, node: str, code: FaultCode | None, source_id: int, t: float, was_safe: bool = False) -> None:
        if code is None:
            return
        if was_safe and t - self._last_fault_t[node] < FAULT_REPEAT_S:
            self.faults_suppressed += 1  # a new reason while safe, too soon after the last report
            return
        self._last_fault_t[node] = t
        self.counter["fault"] = (self.counter["fault"] + 1) % 16
        self.outbox.append(self.codec.encode_node_fault(self.node_id[node], code, source_id, self.counter["fault"]))
        self.faults_sent[code.name.lower()] += 1
        self.events.append((t, f"{node} node: {code.name.lower()} (id 0x{source_id:03X}); safe state"))

    def handle(self, msg, t: float) -> Command | None:
        self.rx_frames += 1
        fid = getattr(msg, "arbitration_id", None)
        if fid != self.command_id or getattr(msg, "is_extended_id", False):
            self.unknown_ids += 1
            return None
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
                self._fault(node, f, self.command_id, t, before.safe and before.reason is not None)
            return None
        if not isinstance(res, Command):
            self.unknown_ids += 1
            return None
        active = res.mode == Mode.ACTIVE
        values = {"rudder": res.rudder_rad if active else 0.0, "propulsion": res.thrust_N if active else 0.0}
        news = True
        for node in self.state:
            before = self.state[node]
            self.state[node], f = on_command(self.sup[node], before, values[node], res.counter, t)
            self._fault(node, f, self.command_id, t, before.safe and before.reason is not None)
            news = news and self.state[node].last_ok_s == t and self.state[node].same_count == 1
            if before.safe and not self.state[node].safe and before.reason is not None:
                self.events.append((t, f"{node} node: commands trusted again; safe state left"))
        if news:
            self.accepted += 1
            return res
        self.rejects["repeated_counter"] += 1
        return None

    def tick(self, t: float) -> None:
        for node in self.state:
            before = self.state[node]
            self.state[node], f = on_tick(self.sup[node], before, t)
            self._fault(node, f, 0, t, before.safe and before.reason is not None)

    def demands(self) -> tuple[float, float]:
        """(thrust N, rudder rad) the actuators follow."""
        return (output(self.sup["propulsion"], self.state["propulsion"]),
                output(self.sup["rudder"], self.state["rudder"]))

    def safe(self) -> tuple[bool, bool]:
        return self.state["propulsion"].safe, self.state["rudder"].safe

    def status(self, thrust_N: float, rudder_rad: float) -> list[tuple[int, bytes]]:
        """RUDDER_STATUS and PROPULSION_STATUS for the actual actuator outputs."""
        c = self.counter
        c["rudder"] = (c["rudder"] + 1) % 16
        c["propulsion"] = (c["propulsion"] + 1) % 16
        lo, hi = self.codec.limits("rudder_status", "rudder_angle")
        rud = min(max(rudder_rad, lo if lo is not None else -math.inf), hi if hi is not None else math.inf)
        tlo, thi = self.codec.limits("propulsion_status", "thrust")
        thr = min(max(thrust_N, tlo if tlo is not None else -math.inf), thi if thi is not None else math.inf)
        return [
            self.codec.encode_rudder_status(rud, flags(self.state["rudder"]), c["rudder"]),
            self.codec.encode_propulsion_status(thr, shaft_rpm(thr, self.diameter_m, self.kt),
                                                flags(self.state["propulsion"]), c["propulsion"]),
        ]

    def counts(self) -> dict[str, int]:
        return {"can_rx_frames": self.rx_frames, "can_accepted": self.accepted,
                "can_unknown_ids": self.unknown_ids, "can_faults_suppressed": self.faults_suppressed,
                **{f"can_reject_{k}": v for k, v in self.rejects.items()},
                **{f"can_fault_{k}": v for k, v in self.faults_sent.items()}}


