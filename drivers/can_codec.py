"""CAN codec for the shiphil actuator bus: typed values <-> (arbitration id, 8 bytes).

Pure: no buses, no clocks.  The frame layout lives in ``configs/can/shiphil.dbc``
(loaded with cantools); nothing here packs bits by hand.  A vessel's own DBC
can be used instead: :class:`CommandCodec` maps roles (:data:`MESSAGE_ROLES`:
command, rudder_status, propulsion_status, node_fault and their signals) to
the DBC's names; the defaults below are shiphil.dbc's.

Frames (classic CAN, standard 11-bit ids, DLC 8, little-endian signals)
-----------------------------------------------------------------------
``AP_COMMAND`` 0x100, AUTOPILOT -> RUDDER, PROPULSION
    bits  0..15 ThrustDemand  int16 x10 N        [-150000, 300000] N
    bits 16..31 RudderDemand  int16 x1e-4 rad    [-0.7, 0.7] rad
    bits 32..47 StampMs       uint16             low 16 bits of time_boot_ms
    bits 48..49 Mode          0 standby, 1 active, 2 neutral (3 invalid)
    bits 52..55 AliveCounter  uint4
    bits 56..63 Checksum      uint8
``RUDDER_STATUS`` 0x200, RUDDER: RudderAngle 0..15 (int16 x1e-4 rad,
    [-0.8, 0.8]), Fault 16..23 (flags), AliveCounter 52..55, Checksum 56..63
``PROPULSION_STATUS`` 0x201, PROPULSION: Thrust 0..15 (int16 x10 N,
    [-320000, 320000]), ShaftSpeed 16..31 (int16 x0.1 rpm, [-3000, 3000]),
    Fault 32..39 (flags), AliveCounter 52..55, Checksum 56..63
``NODE_FAULT`` 0x210, any node: NodeId 0..7 (1 autopilot, 2 rudder,
    3 propulsion), FaultCode 8..15 (1 alive counter frozen, 2 checksum bad,
    3 wrong length, 4 signal out of range, 5 command timeout), SourceId 16..26
    (id of the offending frame, 0 if none), AliveCounter 52..55, Checksum 56..63
Unlisted bits are reserved, sent as 0 and ignored on receipt.

Checksum (byte 7 of every frame)::

    checksum = ((sum(data[0:7]) + (arbitration_id & 0xFF)) % 256) ^ 0xFF

Encoding order: cantools encodes every signal with ``Checksum = 0`` (strict:
every value range-checked); the checksum is computed over bytes 0..6 of that
result and the message is encoded a second time with the computed
``Checksum`` (bytes 0..6 are unchanged, checked).

Decoding order (first failure wins, see :class:`RejectReason`): remote/error
frame, extended id, unknown id, DLC disagreeing with the data length, length
not exactly 8, bad checksum, cantools decode, signal outside the DBC
[min, max] (with half a resolution step of tolerance for the float scaling)
or non-finite.  The decoder never raises; it returns a typed frame or a
:class:`Reject`.  Alive-counter supervision (frozen / skipping) is stateful
and left to the caller; decoded frames carry ``counter``.

Encoders raise ``ValueError`` on non-finite or unrepresentable values.
``counter`` is taken modulo 16 and ``stamp_ms`` modulo 65536 (so a full
``time_boot_ms`` may be passed).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence, Union

import cantools
from cantools.database.errors import Error as CantoolsError

from shipbase.numeric import finite
from shipbase.resources import DEFAULT_DBC  # noqa: F401  (the shipped configs/can/shiphil.dbc)

FRAME_LENGTH = 8
CHECKSUM_SIGNAL = "Checksum"

# message name -> signals the codec uses.  Checked when the DBC is loaded.
REQUIRED_SIGNALS: Mapping[str, Sequence[str]] = {
    "AP_COMMAND": ("ThrustDemand", "RudderDemand", "StampMs", "Mode", "AliveCounter", "Checksum"),
    "RUDDER_STATUS": ("RudderAngle", "Fault", "AliveCounter", "Checksum"),
    "PROPULSION_STATUS": ("Thrust", "ShaftSpeed", "Fault", "AliveCounter", "Checksum"),
    "NODE_FAULT": ("NodeId", "FaultCode", "SourceId", "AliveCounter", "Checksum"),
}

# role of a message -> roles of the signals it must carry ("stamp" and
# "checksum" are optional: a mapping may set them to "")
MESSAGE_ROLES: Mapping[str, Sequence[str]] = {
    "command": ("thrust_demand", "rudder_demand", "stamp", "mode", "alive_counter", "checksum"),
    "rudder_status": ("rudder_angle", "fault", "alive_counter", "checksum"),
    "propulsion_status": ("thrust", "shaft_speed", "fault", "alive_counter", "checksum"),
    "node_fault": ("node_id", "fault_code", "source_id", "alive_counter", "checksum"),
}
OPTIONAL_SIGNAL_ROLES = frozenset({"stamp", "checksum"})
# the physical unit each value role must have after the DBC's scaling (a
# vessel DBC in % or degrees would otherwise be read as N or rad)
ROLE_UNITS: Mapping[str, tuple[str, frozenset[str]]] = {
    "thrust_demand": ("N", frozenset({"N"})),
    "thrust": ("N", frozenset({"N"})),
    "rudder_demand": ("rad", frozenset({"rad"})),
    "rudder_angle": ("rad", frozenset({"rad"})),
    "shaft_speed": ("rpm", frozenset({"rpm", "RPM", "1/min", "min-1"})),
}
DEFAULT_MESSAGES: Mapping[str, str] = {
    "command": "AP_COMMAND", "rudder_status": "RUDDER_STATUS",
    "propulsion_status": "PROPULSION_STATUS", "node_fault": "NODE_FAULT",
}  # fmt: skip
DEFAULT_SIGNALS: Mapping[str, str] = {
    "thrust_demand": "ThrustDemand", "rudder_demand": "RudderDemand", "stamp": "StampMs",
    "mode": "Mode", "alive_counter": "AliveCounter", "checksum": "Checksum",
    "rudder_angle": "RudderAngle", "thrust": "Thrust", "shaft_speed": "ShaftSpeed",
    "fault": "Fault", "node_id": "NodeId", "fault_code": "FaultCode", "source_id": "SourceId",
}  # fmt: skip


class Mode(enum.IntEnum):
    STANDBY = 0
    ACTIVE = 1
    NEUTRAL = 2


class FaultCode(enum.IntEnum):
    ALIVE_COUNTER_FROZEN = 1
    CHECKSUM_BAD = 2
    WRONG_LENGTH = 3
    SIGNAL_OUT_OF_RANGE = 4
    COMMAND_TIMEOUT = 5


class NodeId(enum.IntEnum):
    AUTOPILOT = 1
    RUDDER = 2
    PROPULSION = 3


class RejectReason(enum.Enum):
    REMOTE_OR_ERROR_FRAME = "remote or error frame"
    EXTENDED_ID = "extended id where standard expected"
    UNKNOWN_ID = "unknown id"
    DLC_MISMATCH = "dlc disagrees with data length"
    WRONG_LENGTH = "wrong length"
    BAD_CHECKSUM = "bad checksum"
    DECODE_ERROR = "cantools decode failed"
    OUT_OF_RANGE = "signal out of range"


@dataclass(frozen=True)
class Reject:
    """A frame not decoded (shared by the DBC and DroneCAN codecs, each with
    its own reason enum)."""

    reason: enum.Enum
    detail: str
    arbitration_id: int | None = None

    def __bool__(self) -> bool:  # so `if result:` means "decoded"
        return False


@dataclass(frozen=True)
class Command:
    thrust_N: float
    rudder_rad: float
    mode: Mode
    stamp_ms: int
    counter: int


@dataclass(frozen=True)
class RudderStatus:
    rudder_rad: float
    fault: int
    counter: int


@dataclass(frozen=True)
class PropulsionStatus:
    thrust_N: float
    shaft_rpm: float
    fault: int
    counter: int


@dataclass(frozen=True)
class NodeFault:
    node_id: NodeId
    fault_code: FaultCode
    source_id: int
    counter: int


Decoded = Union[Command, RudderStatus, PropulsionStatus, NodeFault]


def checksum(arbitration_id: int, data: bytes) -> int:
    """((sum of bytes 0..6 + low byte of the id) mod 256) XOR 0xFF."""
    return ((sum(data[:7]) + (arbitration_id & 0xFF)) & 0xFF) ^ 0xFF


def load_database(path: str | Path = DEFAULT_DBC,
                  required: Mapping[str, Sequence[str]] = REQUIRED_SIGNALS, *,
                  messages: Mapping[str, str] | None = None, signals: Mapping[str, str] | None = None):
    """Load a DBC and check it carries every required message and signal.

    Raises ``ValueError`` with a one-line message naming the file, message and
    signal if anything the codec relies on is missing or laid out wrongly.
    """
    path = Path(path)
    signal_map = dict(signals or {})
    try:
        db = cantools.database.load_file(str(path), database_format="dbc")
    except (OSError, CantoolsError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"{path}: cannot load DBC: {first}") from None
    for msg_name, sig_names in required.items():
        try:
            msg = db.get_message_by_name(msg_name)
        except KeyError:
            role = next((r for r, n in (messages or {}).items() if n == msg_name), None)
            where = f"can.messages.{role}: {msg_name!r}: no such message" if role else \
                f"message {msg_name!r} missing (required by the CAN codec)"
            raise ValueError(f"{path}: {where}") from None
        if msg.is_extended_frame or not 0 <= msg.frame_id <= 0x7FF:
            raise ValueError(f"{path}: message {msg_name!r} must have a standard 11-bit id")
        names = {s.name for s in msg.signals}
        cs_name = signal_map.get("checksum", CHECKSUM_SIGNAL)
        if cs_name and msg.length != FRAME_LENGTH:
            raise ValueError(f"{path}: message {msg_name!r} must be {FRAME_LENGTH} bytes, not {msg.length}")
        for sig in sig_names:
            if sig not in names:
                role = next((r for r, n in signal_map.items() if n == sig), None)
                where = f" (can.signals.{role})" if role else ""
                raise ValueError(f"{path}: message {msg_name!r} lacks required signal {sig!r}{where}")
        cs = msg.get_signal_by_name(cs_name) if cs_name and cs_name in names else None
        if cs is not None and (cs.start != 56 or cs.length != 8 or cs.byte_order != "little_endian"):
            raise ValueError(f"{path}: message {msg_name!r} signal {CHECKSUM_SIGNAL!r} must be byte 7 (bits 56..63)")
    return db


class CommandCodec:
    """Encoder/decoder for the command, feedback and fault frames of a DBC.

    ``messages`` and ``signals`` map roles (see :data:`MESSAGE_ROLES`) to the
    DBC's names, so a vessel's own DBC can be used; the defaults are
    ``shiphil.dbc``'s. A DBC or mapping that lacks what a role needs raises
    ``ValueError`` naming the file, the mapping field and the value.
    Signals of a mapped message that no role uses are sent as 0 (clipped into
    their range) and ignored on receipt.
    """

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC, messages: Mapping[str, str] | None = None,
                 signals: Mapping[str, str] | None = None):
        self.path = Path(dbc_path)
        self.messages = {**DEFAULT_MESSAGES, **(messages or {})}
        self.signals = {**DEFAULT_SIGNALS, **(signals or {})}
        required = {}
        for role, sig_roles in MESSAGE_ROLES.items():
            name = self.messages[role]
            if not name:
                raise ValueError(f"{self.path}: can.messages.{role}: {name!r}: a message name is required")
            sigs = []
            for sr in sig_roles:
                sname = self.signals[sr]
                if not sname and sr not in OPTIONAL_SIGNAL_ROLES:
                    raise ValueError(f"{self.path}: can.signals.{sr}: {sname!r}: a signal name is required")
                if sname:
                    sigs.append(sname)
            required[name] = tuple(sigs)
        self.db = load_database(self.path, required, messages=self.messages, signals=self.signals)
        self._msgs = {role: self.db.get_message_by_name(name) for role, name in self.messages.items()}
        for role, sig_roles in MESSAGE_ROLES.items():
            msg = self._msgs[role]
            for sr in sig_roles:
                if sr in ROLE_UNITS:
                    need, ok = ROLE_UNITS[sr]
                    unit = msg.get_signal_by_name(self.signals[sr]).unit or ""
                    if unit not in ok:
                        raise ValueError(
                            f"{self.path}: message {msg.name!r} signal {self.signals[sr]!r} (can.signals.{sr}) "
                            f"is in {unit!r}; it must be in {need} after the DBC's scaling")
        if len({m.frame_id for m in self._msgs.values()}) != len(self._msgs):
            raise ValueError(f"{self.path}: can.messages: two roles map to one frame id")
        self._role_by_id = {m.frame_id: role for role, m in self._msgs.items()}
        self.ids = {m.name: m.frame_id for m in self._msgs.values()}
        self.role_ids = {role: m.frame_id for role, m in self._msgs.items()}
        # SecOC (drivers/can_secoc.py AuthCodec), set by shiphil/can_setup.py from [can.secoc]:
        # the command frames are then followed by their authenticator; None: off
        self.auth = None
        self.has_stamp = bool(self.signals["stamp"])
        self.has_checksum = bool(self.signals["checksum"])
        s = self.signals
        self._role_of_signal = {role: {s[r]: r for r in MESSAGE_ROLES[role] if s[r]} for role in MESSAGE_ROLES}
        # signals no role uses: sent as 0 clipped into their range
        self._fill = {
            role: {sig.name: _fill_value(sig) for sig in m.signals if sig.name not in self._role_of_signal[role]}
            for role, m in self._msgs.items()
        }

    # ---------------------------------------------------------------- encode
    def _encode(self, role: str, values: dict[str, Any]) -> tuple[int, bytes]:
        """Encode a message by role; ``values`` keyed by signal role."""
        msg = self._msgs[role]
        sig = self.signals
        named = {**self._fill[role], **{sig[r]: v for r, v in values.items() if sig[r]}}
        try:
            if self.has_checksum:
                data = bytes(msg.encode({**named, sig["checksum"]: 0}, strict=True))
                cs = checksum(msg.frame_id, data)
                # values already range-checked by the strict pass: the second pass only adds the checksum
                out = bytes(msg.encode({**named, sig["checksum"]: cs}, strict=False))
            else:
                data = out = bytes(msg.encode(named, strict=True))
        except (CantoolsError, KeyError, OverflowError) as exc:
            raise ValueError(f"{msg.name}: cannot encode {values}: {exc}") from None
        if self.has_checksum:  # bytes 0..6 unchanged by the second encode
            assert len(out) == FRAME_LENGTH and out[:7] == data[:7] and out[7] == cs
        return msg.frame_id, out

    def encode_command(self, thrust_N: float, rudder_rad: float, mode: int | Mode,
                       stamp_ms: int, counter: int) -> tuple[int, bytes]:
        return self._encode("command", {
            "thrust_demand": finite("thrust_N", thrust_N),
            "rudder_demand": finite("rudder_rad", rudder_rad),
            "mode": int(Mode(mode)),
            "stamp": int(stamp_ms) & 0xFFFF,
            "alive_counter": int(counter) % 16,
        })

    def encode_rudder_status(self, rudder_rad: float, fault: int, counter: int) -> tuple[int, bytes]:
        return self._encode("rudder_status", {
            "rudder_angle": finite("rudder_rad", rudder_rad),
            "fault": int(fault),
            "alive_counter": int(counter) % 16,
        })

    def encode_propulsion_status(self, thrust_N: float, shaft_rpm: float, fault: int,
                                 counter: int) -> tuple[int, bytes]:
        return self._encode("propulsion_status", {
            "thrust": finite("thrust_N", thrust_N),
            "shaft_speed": finite("shaft_rpm", shaft_rpm),
            "fault": int(fault),
            "alive_counter": int(counter) % 16,
        })

    def encode_node_fault(self, node_id: int | NodeId, fault_code: int | FaultCode,
                          source_id: int, counter: int) -> tuple[int, bytes]:
        return self._encode("node_fault", {
            "node_id": int(NodeId(node_id)),
            "fault_code": int(FaultCode(fault_code)),
            "source_id": int(source_id),
            "alive_counter": int(counter) % 16,
        })

    def limits(self, role: str, signal_role: str) -> tuple[float | None, float | None]:
        """The DBC's [min, max] of a signal, e.g. ("command", "rudder_demand")."""
        sig = self._msgs[role].get_signal_by_name(self.signals[signal_role])
        return sig.minimum, sig.maximum

    # ---------------------------------------------------------------- decode
    def decode_message(self, msg: Any) -> Decoded | Reject:
        """Decode a python-can ``Message`` (duck typed); never raises."""
        try:
            if getattr(msg, "is_remote_frame", False) or getattr(msg, "is_error_frame", False):
                return Reject(RejectReason.REMOTE_OR_ERROR_FRAME, "remote/error frame",
                              getattr(msg, "arbitration_id", None))
            return self.decode(msg.arbitration_id, msg.data,
                               is_extended_id=bool(getattr(msg, "is_extended_id", True)),
                               dlc=getattr(msg, "dlc", None))
        except Exception as exc:  # malformed object: still never raise
            return Reject(RejectReason.DECODE_ERROR, f"{type(exc).__name__}: {exc}")

    def decode(self, arbitration_id: int, data: bytes | bytearray | Sequence[int], *,
               is_extended_id: bool = False, dlc: int | None = None) -> Decoded | Reject:
        """Decode one received frame; returns a typed frame or a :class:`Reject`."""
        try:
            return self._decode(arbitration_id, data, is_extended_id, dlc)
        except Exception as exc:  # belt and braces: nothing escapes
            return Reject(RejectReason.DECODE_ERROR, f"{type(exc).__name__}: {exc}", None)

    def _decode(self, arbitration_id, data, is_extended_id, dlc) -> Decoded | Reject:
        if is_extended_id:
            return Reject(RejectReason.EXTENDED_ID, f"extended id 0x{int(arbitration_id):X}", arbitration_id)
        if isinstance(arbitration_id, bool) or not isinstance(arbitration_id, int) \
                or not 0 <= arbitration_id <= 0x7FF:
            return Reject(RejectReason.UNKNOWN_ID, f"invalid standard id {arbitration_id!r}", None)
        role = self._role_by_id.get(arbitration_id)
        if role is None:
            return Reject(RejectReason.UNKNOWN_ID, f"id 0x{arbitration_id:03X}", arbitration_id)
        msg = self._msgs[role]
        data = bytes(data)
        if dlc is not None and dlc != len(data):
            return Reject(RejectReason.DLC_MISMATCH, f"{msg.name}: dlc {dlc}, {len(data)} data bytes",
                          arbitration_id)
        if len(data) != msg.length:
            return Reject(RejectReason.WRONG_LENGTH, f"{msg.name}: {len(data)} bytes, {msg.length} required",
                          arbitration_id)
        expected = checksum(arbitration_id, data) if self.has_checksum else None
        if expected is not None and data[7] != expected:
            return Reject(RejectReason.BAD_CHECKSUM, f"{msg.name}: 0x{data[7]:02X}, expected 0x{expected:02X}",
                          arbitration_id)
        try:
            values = msg.decode(data, decode_choices=False, scaling=True)
        except (CantoolsError, ValueError, KeyError) as exc:
            return Reject(RejectReason.DECODE_ERROR, f"{msg.name}: {exc}", arbitration_id)
        for sig in msg.signals:
            v = values.get(sig.name)
            if v is None or not math.isfinite(v):
                return Reject(RejectReason.OUT_OF_RANGE, f"{msg.name}.{sig.name} = {v!r}", arbitration_id)
            tol = 0.5 * abs(sig.scale)
            if (sig.minimum is not None and v < sig.minimum - tol) or \
               (sig.maximum is not None and v > sig.maximum + tol):
                return Reject(RejectReason.OUT_OF_RANGE,
                              f"{msg.name}.{sig.name} = {v!r} outside [{sig.minimum}, {sig.maximum}]",
                              arbitration_id)
        v = {r: values[n] for n, r in self._role_of_signal[role].items()}
        counter = int(v["alive_counter"])
        if role == "command":
            mode = int(v["mode"])
            if mode not in _MODES:
                return Reject(RejectReason.OUT_OF_RANGE, f"{msg.name}.{self.signals['mode']} = {mode}", arbitration_id)
            return Command(float(v["thrust_demand"]), float(v["rudder_demand"]), Mode(mode),
                           int(v["stamp"]) if "stamp" in v else -1, counter)
        if role == "rudder_status":
            return RudderStatus(float(v["rudder_angle"]), int(v["fault"]), counter)
        if role == "propulsion_status":
            return PropulsionStatus(float(v["thrust"]), float(v["shaft_speed"]), int(v["fault"]), counter)
        node, code = int(v["node_id"]), int(v["fault_code"])
        if node not in _NODES or code not in _CODES:
            return Reject(RejectReason.OUT_OF_RANGE, f"{msg.name}: node {node}, fault code {code}", arbitration_id)
        return NodeFault(NodeId(node), FaultCode(code), int(v["source_id"]), counter)


_MODES = frozenset(int(m) for m in Mode)
_NODES = frozenset(int(n) for n in NodeId)
_CODES = frozenset(int(c) for c in FaultCode)


def _fill_value(sig) -> float:
    lo = sig.minimum if sig.minimum is not None else -math.inf
    hi = sig.maximum if sig.maximum is not None else math.inf
    return min(max(0.0, lo), hi)
