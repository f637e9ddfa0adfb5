"""CAN codec for the shiphil actuator bus: typed values <-> (arbitration id, 8 bytes).

Pure: no buses, no clocks.  The frame layout lives in ``configs/can/shiphil.dbc``
(loaded with cantools); nothing here packs bits by hand.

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

Encoding order: cantools encodes every signal with ``Checksum = 0``; the
checksum is computed over bytes 0..6 of that result and the message is encoded
a second time with the computed ``Checksum`` (bytes 0..6 are unchanged).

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

DEFAULT_DBC = Path(__file__).resolve().parent.parent / "configs" / "can" / "shiphil.dbc"

FRAME_LENGTH = 8
CHECKSUM_SIGNAL = "Checksum"

# message name -> signals the codec uses.  Checked when the DBC is loaded.
REQUIRED_SIGNALS: Mapping[str, Sequence[str]] = {
    "AP_COMMAND": ("ThrustDemand", "RudderDemand", "StampMs", "Mode", "AliveCounter", "Checksum"),
    "RUDDER_STATUS": ("RudderAngle", "Fault", "AliveCounter", "Checksum"),
    "PROPULSION_STATUS": ("Thrust", "ShaftSpeed", "Fault", "AliveCounter", "Checksum"),
    "NODE_FAULT": ("NodeId", "FaultCode", "SourceId", "AliveCounter", "Checksum"),
}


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
    reason: RejectReason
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
                  required: Mapping[str, Sequence[str]] = REQUIRED_SIGNALS):
    """Load a DBC and check it carries every required message and signal.

    Raises ``ValueError`` with a one-line message naming the file, message and
    signal if anything the codec relies on is missing or laid out wrongly.
    """
    path = Path(path)
    try:
        db = cantools.database.load_file(str(path), database_format="dbc")
    except (OSError, CantoolsError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"{path}: cannot load DBC: {first}") from None
    for msg_name, signals in required.items():
        try:
            msg = db.get_message_by_name(msg_name)
        except KeyError:
            raise ValueError(f"{path}: message {msg_name!r} missing (required by the CAN codec)") from None
        if msg.is_extended_frame or not 0 <= msg.frame_id <= 0x7FF:
            raise ValueError(f"{path}: message {msg_name!r} must have a standard 11-bit id")
        if msg.length != FRAME_LENGTH:
            raise ValueError(f"{path}: message {msg_name!r} must be {FRAME_LENGTH} bytes, not {msg.length}")
        names = {s.name for s in msg.signals}
        for sig in signals:
            if sig not in names:
                raise ValueError(f"{path}: message {msg_name!r} lacks required signal {sig!r}")
        cs = msg.get_signal_by_name(CHECKSUM_SIGNAL) if CHECKSUM_SIGNAL in names else None
        if cs is not None and (cs.start != 56 or cs.length != 8 or cs.byte_order != "little_endian"):
            raise ValueError(f"{path}: message {msg_name!r} signal {CHECKSUM_SIGNAL!r} must be byte 7 (bits 56..63)")
    return db


def _finite(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


class CommandCodec:
    """Encoder/decoder for every frame of ``shiphil.dbc`` (commands and feedback)."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC):
        self.path = Path(dbc_path)
        self.db = load_database(self.path)
        self._msgs = {name: self.db.get_message_by_name(name) for name in REQUIRED_SIGNALS}
        self._by_id = {m.frame_id: m for m in self._msgs.values()}
        self.ids = {name: m.frame_id for name, m in self._msgs.items()}

    # ---------------------------------------------------------------- encode
    def _encode(self, name: str, values: dict[str, Any]) -> tuple[int, bytes]:
        msg = self._msgs[name]
        try:
            data = bytes(msg.encode({**values, CHECKSUM_SIGNAL: 0}, strict=True))
            cs = checksum(msg.frame_id, data)
            out = bytes(msg.encode({**values, CHECKSUM_SIGNAL: cs}, strict=True))
        except (CantoolsError, KeyError, OverflowError) as exc:
            raise ValueError(f"{name}: cannot encode {values}: {exc}") from None
        assert len(out) == FRAME_LENGTH and out[:7] == data[:7] and out[7] == cs
        return msg.frame_id, out

    def encode_command(self, thrust_N: float, rudder_rad: float, mode: int | Mode,
                       stamp_ms: int, counter: int) -> tuple[int, bytes]:
        return self._encode("AP_COMMAND", {
            "ThrustDemand": _finite("thrust_N", thrust_N),
            "RudderDemand": _finite("rudder_rad", rudder_rad),
            "Mode": int(Mode(mode)),
            "StampMs": int(stamp_ms) & 0xFFFF,
            "AliveCounter": int(counter) % 16,
        })

    def encode_rudder_status(self, rudder_rad: float, fault: int, counter: int) -> tuple[int, bytes]:
        return self._encode("RUDDER_STATUS", {
            "RudderAngle": _finite("rudder_rad", rudder_rad),
            "Fault": int(fault),
            "AliveCounter": int(counter) % 16,
        })

    def encode_propulsion_status(self, thrust_N: float, shaft_rpm: float, fault: int,
                                 counter: int) -> tuple[int, bytes]:
        return self._encode("PROPULSION_STATUS", {
            "Thrust": _finite("thrust_N", thrust_N),
            "ShaftSpeed": _finite("shaft_rpm", shaft_rpm),
            "Fault": int(fault),
            "AliveCounter": int(counter) % 16,
        })

    def encode_node_fault(self, node_id: int | NodeId, fault_code: int | FaultCode,
                          source_id: int, counter: int) -> tuple[int, bytes]:
        return self._encode("NODE_FAULT", {
            "NodeId": int(NodeId(node_id)),
            "FaultCode": int(FaultCode(fault_code)),
            "SourceId": int(source_id),
            "AliveCounter": int(counter) % 16,
        })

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
        msg = self._by_id.get(arbitration_id)
        if msg is None:
            return Reject(RejectReason.UNKNOWN_ID, f"id 0x{arbitration_id:03X}", arbitration_id)
        data = bytes(data)
        if dlc is not None and dlc != len(data):
            return Reject(RejectReason.DLC_MISMATCH, f"{msg.name}: dlc {dlc}, {len(data)} data bytes",
                          arbitration_id)
        if len(data) != FRAME_LENGTH:
            return Reject(RejectReason.WRONG_LENGTH, f"{msg.name}: {len(data)} bytes, {FRAME_LENGTH} required",
                          arbitration_id)
        expected = checksum(arbitration_id, data)
        if data[7] != expected:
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
        name = msg.name
        counter = int(values["AliveCounter"])
        if name == "AP_COMMAND":
            return Command(float(values["ThrustDemand"]), float(values["RudderDemand"]),
                           Mode(int(values["Mode"])), int(values["StampMs"]), counter)
        if name == "RUDDER_STATUS":
            return RudderStatus(float(values["RudderAngle"]), int(values["Fault"]), counter)
        if name == "PROPULSION_STATUS":
            return PropulsionStatus(float(values["Thrust"]), float(values["ShaftSpeed"]),
                                    int(values["Fault"]), counter)
        return NodeFault(NodeId(int(values["NodeId"])), FaultCode(int(values["FaultCode"])),
                         int(values["SourceId"]), counter)
