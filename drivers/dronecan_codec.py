"""DroneCAN (UAVCAN v0) codec for the shiphil actuator bus: typed values <-> python-can frames.

Pure: no buses, no sockets, no clocks (the receive path uses only the ``now_s``
the caller passes in).  The ``dronecan`` package is used for DSDL
serialisation and transfer framing only (``dronecan.transport.Transfer`` /
``Frame`` and the ``dronecan.uavcan...`` data types); its drivers, nodes and
``TransferManager`` are not used (see "Reassembly" below for why).  Frames are
``can.Message`` objects, classic CAN, ``is_extended_id=True``.

Frames (classic CAN 2.0B, 29-bit ids, 1..8 data bytes, last byte = tail byte)
---------------------------------------------------------------------------
Message-frame id (DroneCAN v0)::

    bits 24..28 priority  (0 highest .. 31 lowest)
    bits  8..23 data type id (16 bits)
    bit       7 service-not-message (0 for every type below)
    bits  0..6  source node id (1..127; 0 = anonymous)

Tail byte (last data byte): bit 7 start of transfer, bit 6 end of transfer,
bit 5 toggle (0 on the first frame, alternating), bits 0..4 transfer id.
A transfer whose payload exceeds 7 bytes is split into frames of 7 payload
bytes + tail; the first frame then begins with the transfer CRC
(CRC-16-CCITT seeded with the data type signature, little-endian).

Data types used (payload sizes with tail-array optimisation, classic CAN):

``uavcan.equipment.esc.RawCommand`` DTID 1030, AUTOPILOT -> PROPULSION, priority 8
    ``int14[<=20] cmd``, 14 bits per entry, no length prefix.  This codec sends
    ``esc_index + 1`` entries: entry ``esc_index`` = ``round(thrust * 8191)``
    clipped to [-8191, 8191] (thrust -1 full astern .. 0 stop .. +1 full ahead),
    every other entry 0.  1..4 entries fit one frame; 5..20 entries are
    multi-frame (5 entries = 9 payload bytes = 2 frames).
``uavcan.equipment.actuator.ArrayCommand`` DTID 1010, AUTOPILOT -> RUDDER, priority 8
    ``Command[<=15] commands``; ``Command`` = ``uint8 actuator_id``,
    ``uint8 command_type``, ``float16 command_value``.  This codec sends the
    rudder's command (rudder_actuator_id, ``command_type``, value) and, when
    thrust goes by actuator (``thrust_actuator_id`` set), the thrust's
    (thrust_actuator_id, UNITLESS, -1..1) in the same transfer, in actuator id
    order: one command is 4 payload bytes (single frame), two are 8 (2 frames).
    ``command_type`` POSITION (the default): the rudder angle in rad.
    UNITLESS: -1..1 of ``rudder_full_scale_rad`` (the gear's hard-over),
    clipped, as ArduPilot sends its DroneCAN servo outputs
    (libraries/AP_DroneCAN/AP_DroneCAN.cpp, SRV_send_actuator:
    ``actuator_id = servo channel index + 1``, i.e. the n of SERVOn,
    ``COMMAND_TYPE_UNITLESS``, ``(pwm - 1000) / 500 - 1`` constrained to
    -1..1).
``uavcan.equipment.actuator.Status`` DTID 1011, RUDDER -> AUTOPILOT, priority 16
    ``uint8 actuator_id, float16 position, float16 force, float16 speed,
    void1, uint7 power_rating_pct``: 8 payload bytes, so always 2 frames.
``uavcan.equipment.esc.Status`` DTID 1034, PROPULSION -> AUTOPILOT, priority 16
    ``uint32 error_count, float16 voltage, float16 current, float16
    temperature (K), int18 rpm, uint7 power_rating_pct, uint5 esc_index``:
    14 payload bytes, always 3 frames.
``uavcan.protocol.NodeStatus`` DTID 341, every node, priority 16
    ``uint32 uptime_sec, uint2 health, uint3 mode, uint3 sub_mode,
    uint16 vendor_specific_status_code``: 7 bytes, single frame.
``uavcan.protocol.GetNodeInfo`` service 1, answered by every node
    The request is empty (one frame: the tail byte); the response
    (:meth:`DroneCanCodec.encode_get_node_info_response`) is the node's
    NodeStatus, software version, hardware version with a 16-byte unique id,
    and its name (``[a-z0-9._-]``, 1..80 characters), about 60 bytes, 9-10
    frames.  Service frame id: bits 24..28 priority, 16..23 service type id,
    bit 15 request-not-response, 8..14 destination node id, bit 7 = 1,
    0..6 source node id.  The response carries the request's transfer id and
    priority, as libuavcan answers.

Priorities: commands at 8 (libcanard's "HIGH"), all status including
NodeStatus at 16 ("MEDIUM"); see :data:`PRIORITY_COMMAND`,
:data:`PRIORITY_STATUS`.  The decoder accepts any priority.

Transfer ids: one 5-bit counter per data type, starting at 0 and incremented
modulo 32 after each transfer (all frames of one transfer share the id).

Float16: values are rounded by dronecan's libuavcan-derived converter; the
round-trip error is at most half a float16 step (<= 2.5e-4 for |x| < 1,
<= 9.8e-4 for |x| < 4; pi encodes as 3.140625).

Decoding (``feed``; first failure wins, see :class:`RejectReason`)
------------------------------------------------------------------
object not a CAN message, ``now_s`` not finite, remote/error frame, CAN FD
frame, standard 11-bit id, id wider than 29 bits, data length outside 1..8,
DLC disagreeing with the data length; then from the id: service frame (see
GetNodeInfo above), anonymous frame (source node 0) -> reject, source node == our node id -> reject ``OWN_NODE_ID`` (an
echo; counted in :attr:`DroneCanCodec.echo_count`, never decoded), data type
id not one of the five above -> reject (a service frame: a GetNodeInfo
request -> :class:`GetNodeInfoRequest` for the caller to answer if it is
addressed to one of its nodes; any other service -> ``None``); then the tail byte / reassembly
(``TRANSFER_ERROR``, ``TRANSFER_TIMEOUT``; a transfer longer than its data
type allows is a ``TRANSFER_ERROR``); DSDL deserialisation (``DECODE_ERROR``:
payload too short, stray trailing bits, a RawCommand with more than 20
entries); a command with no entry for this codec's ``esc_index``, or an
ArrayCommand with no entry of ``command_type`` for ``rudder_actuator_id`` or
``thrust_actuator_id`` (``NO_ENTRY_FOR_US``: an ArduPilot-style servo ignores
other actuator ids and command types; the detail lists what the command
held); non-finite float16 (``NON_FINITE``); physical range (``OUT_OF_RANGE``).

Physical ranges checked on receipt: a POSITION rudder command and actuator
position |x| <= pi + one float16 step at pi (2**-9 rad, so an encoded +-pi is
accepted); a UNITLESS command |x| <= 1 + one float16 step at 1 (2**-10,
then clipped to 1); thrust raw |cmd| <= 8192 (always true for int14, kept as a guard);
actuator ``power_rating_pct`` 0..100 or 127 (unknown); ESC temperature >= 0 K;
NodeStatus ``mode`` one of the defined modes (0, 1, 2, 3, 7).  Decoded thrust
is ``raw / 8191`` clipped to [-1, 1] (raw -8192 reads as -1).  For an
ArrayCommand only entries with our ``rudder_actuator_id`` (or
``thrust_actuator_id``) and our ``command_type`` count; if there are several
the last one wins.  It decodes to :class:`ActuatorCommand` (the rudder in
rad whatever the command type, the thrust -1..1; either None if absent).
Status messages are returned for every actuator id / ESC index (the caller
filters).

Reassembly (multi-frame transfers)
----------------------------------
Own bounded store keyed by (29-bit id, transfer id); the dronecan
``Transfer.from_frames`` then validates toggles, transfer id and CRC and
deserialises.  ``dronecan.transport.TransferManager`` is not used: it reads
``time.monotonic()`` itself, keeps every started transfer and appends
continuation frames without any limit (unbounded memory under random ids),
and its ``remove_inactive_transfers`` raises ``RuntimeError: dictionary
changed size during iteration`` as soon as it deletes anything.

Bounds: at most ``max_partial_transfers`` (default 32) partial transfers; a
new start-of-transfer with the store full evicts the oldest partial.  A
partial expires ``transfer_timeout_s`` (default 1 s) after its first frame
(by ``now_s``; a clock jump of more than the timeout in either direction also
expires it).  A transfer may not grow beyond its data type's maximum size
(max payload + 2 CRC bytes), every frame but the last must carry 8 bytes, and
toggles must alternate; any violation drops the partial.  A start-of-transfer
frame with a key already in progress restarts it.

The decoder never raises; it returns a decoded dataclass, a :class:`Reject`
(falsy) or ``None`` (frame accepted into an incomplete transfer, or an ignored
service frame).  Encoders raise ``ValueError`` on non-finite or
unrepresentable values.
"""

from __future__ import annotations

import collections
import enum
import hashlib
import math
import operator
from dataclasses import dataclass
from typing import Any, Union

import can
import dronecan
from dronecan import transport as _tp

from drivers.can_codec import Reject  # the same Reject as the DBC codec's
from shipbase.numeric import finite

# ----------------------------------------------------------------- wire facts
_U = dronecan.uavcan
DT_RAW_COMMAND = _U.equipment.esc.RawCommand
DT_ARRAY_COMMAND = _U.equipment.actuator.ArrayCommand
DT_ACTUATOR_COMMAND = _U.equipment.actuator.Command
DT_ACTUATOR_STATUS = _U.equipment.actuator.Status
DT_ESC_STATUS = _U.equipment.esc.Status
DT_NODE_STATUS = _U.protocol.NodeStatus
DT_GET_NODE_INFO = _U.protocol.GetNodeInfo

DTID_RAW_COMMAND = 1030
DTID_ARRAY_COMMAND = 1010
DTID_ACTUATOR_STATUS = 1011
DTID_ESC_STATUS = 1034
DTID_NODE_STATUS = 341
STID_GET_NODE_INFO = 1  # a service type id (8 bits)

PRIORITY_COMMAND = 8    # libcanard CANARD_TRANSFER_PRIORITY_HIGH
PRIORITY_STATUS = 16    # libcanard CANARD_TRANSFER_PRIORITY_MEDIUM

FRAME_MAX = 8                   # classic CAN
RAW_COMMAND_MAX = 8191          # full scale used by the encoder
RAW_COMMAND_LIMIT = 8192        # |raw| beyond this is rejected (int14 cannot exceed it)
RAW_COMMAND_MAX_ENTRIES = 20
RUDDER_LIMIT_RAD = math.pi
RUDDER_TOLERANCE_RAD = 2.0 ** -9    # one float16 step at pi
UNITLESS_TOLERANCE = 2.0 ** -10     # one float16 step at 1
FLOAT16_MAX = 65504.0
RPM_MIN, RPM_MAX = -(1 << 17), (1 << 17) - 1          # int18
UINT32_MAX = (1 << 32) - 1

COMMAND_TYPE_UNITLESS = 0
COMMAND_TYPE_POSITION = 1
COMMAND_TYPE_FORCE = 2
COMMAND_TYPE_SPEED = 3
COMMAND_TYPE_PWM = 4
COMMAND_TYPE_NAMES = {COMMAND_TYPE_UNITLESS: "UNITLESS", COMMAND_TYPE_POSITION: "POSITION",
                      COMMAND_TYPE_FORCE: "FORCE", COMMAND_TYPE_SPEED: "SPEED", COMMAND_TYPE_PWM: "PWM"}
# the [can.dronecan] command_type values
COMMAND_TYPES = {"position": COMMAND_TYPE_POSITION, "unitless": COMMAND_TYPE_UNITLESS}

POWER_RATING_PCT_UNKNOWN = 127

HEALTH_OK = 0
HEALTH_WARNING = 1
HEALTH_ERROR = 2
HEALTH_CRITICAL = 3

MODE_OPERATIONAL = 0
MODE_INITIALIZATION = 1
MODE_MAINTENANCE = 2
MODE_SOFTWARE_UPDATE = 3
MODE_OFFLINE = 7
VALID_MODES = frozenset({MODE_OPERATIONAL, MODE_INITIALIZATION, MODE_MAINTENANCE,
                         MODE_SOFTWARE_UPDATE, MODE_OFFLINE})

DEFAULT_TRANSFER_TIMEOUT_S = 1.0
DEFAULT_MAX_PARTIAL_TRANSFERS = 32


def _check_dsdl() -> None:
    """Fail at import if the installed DSDL disagrees with the constants above."""
    for dtype, dtid in ((DT_RAW_COMMAND, DTID_RAW_COMMAND), (DT_ARRAY_COMMAND, DTID_ARRAY_COMMAND),
                        (DT_ACTUATOR_STATUS, DTID_ACTUATOR_STATUS), (DT_ESC_STATUS, DTID_ESC_STATUS),
                        (DT_NODE_STATUS, DTID_NODE_STATUS), (DT_GET_NODE_INFO, STID_GET_NODE_INFO)):
        if dtype.default_dtid != dtid:
            raise ImportError(f"{dtype.full_name}: DTID {dtype.default_dtid}, expected {dtid}")
    expected = {
        DT_ACTUATOR_COMMAND: {"COMMAND_TYPE_UNITLESS": COMMAND_TYPE_UNITLESS,
                              "COMMAND_TYPE_POSITION": COMMAND_TYPE_POSITION,
                              "COMMAND_TYPE_FORCE": COMMAND_TYPE_FORCE,
                              "COMMAND_TYPE_SPEED": COMMAND_TYPE_SPEED,
                              "COMMAND_TYPE_PWM": COMMAND_TYPE_PWM},
        DT_ACTUATOR_STATUS: {"POWER_RATING_PCT_UNKNOWN": POWER_RATING_PCT_UNKNOWN},
        DT_NODE_STATUS: {"HEALTH_OK": HEALTH_OK, "HEALTH_WARNING": HEALTH_WARNING,
                         "HEALTH_ERROR": HEALTH_ERROR, "HEALTH_CRITICAL": HEALTH_CRITICAL,
                         "MODE_OPERATIONAL": MODE_OPERATIONAL,
                         "MODE_INITIALIZATION": MODE_INITIALIZATION,
                         "MODE_MAINTENANCE": MODE_MAINTENANCE,
                         "MODE_SOFTWARE_UPDATE": MODE_SOFTWARE_UPDATE, "MODE_OFFLINE": MODE_OFFLINE},
    }
    for dtype, consts in expected.items():
        have = {c.name: int(c.value) for c in dtype.constants}
        for name, value in consts.items():
            if have.get(name) != value:
                raise ImportError(f"{dtype.full_name}.{name} = {have.get(name)!r}, expected {value}")


_check_dsdl()

# data type id -> (dronecan type, largest legal reassembled size incl. 2 CRC bytes)
_KNOWN: dict[int, tuple[Any, int]] = {
    dt.default_dtid: (dt, (dt.get_max_bitlen() + 7) // 8)
    for dt in (DT_RAW_COMMAND, DT_ARRAY_COMMAND, DT_ACTUATOR_STATUS, DT_ESC_STATUS, DT_NODE_STATUS)
}

TAIL_SOT = 0x80
TAIL_EOT = 0x40
TAIL_TOGGLE = 0x20
TAIL_TID_MASK = 0x1F


class RejectReason(enum.Enum):
    MALFORMED = "not a usable CAN message object"
    INVALID_NOW = "now_s not a finite number"
    REMOTE_OR_ERROR_FRAME = "remote or error frame"
    FD_FRAME = "CAN FD frame where classic CAN expected"
    STANDARD_ID = "standard 11-bit id where 29-bit expected"
    INVALID_ID = "arbitration id not a 29-bit integer"
    WRONG_LENGTH = "data length outside 1..8"
    DLC_MISMATCH = "dlc disagrees with data length"
    ANONYMOUS = "anonymous transfer (source node 0)"
    OWN_NODE_ID = "frame carries our own node id (echo)"
    UNKNOWN_DATA_TYPE = "unknown data type id"
    TRANSFER_ERROR = "bad tail byte, toggle, CRC or reassembly"
    TRANSFER_TIMEOUT = "multi-frame transfer expired"
    DECODE_ERROR = "DSDL deserialisation failed"
    NON_FINITE = "non-finite float value"
    OUT_OF_RANGE = "value outside its physical range"
    NO_ENTRY_FOR_US = "command has no entry for our esc index / actuator id"


@dataclass(frozen=True)
class RawCommand:
    source_node_id: int
    thrust: float               # our esc_index entry / 8191, clipped to [-1, 1]
    raw: tuple[int, ...]        # every cmd entry as sent
    transfer_id: int = 0


@dataclass(frozen=True)
class ActuatorCommand:
    """An ArrayCommand's entries for us: the rudder (rad, whatever the command
    type) and, when thrust goes by actuator, the thrust (-1..1); None if absent."""

    source_node_id: int
    rudder_rad: float | None
    transfer_id: int = 0
    thrust: float | None = None


RudderCommand = ActuatorCommand  # the name before thrust could come by actuator


@dataclass(frozen=True)
class GetNodeInfoRequest:
    """A uavcan.protocol.GetNodeInfo request: answer it if ``dest_node_id`` is ours."""

    source_node_id: int
    dest_node_id: int
    transfer_id: int
    priority: int


@dataclass(frozen=True)
class ActuatorStatus:
    source_node_id: int
    actuator_id: int
    position_rad: float
    force: float
    speed: float
    power_rating_pct: int
    transfer_id: int = 0


@dataclass(frozen=True)
class EscStatus:
    source_node_id: int
    esc_index: int
    rpm: int
    error_count: int
    voltage: float
    current: float
    temperature_K: float
    power_rating_pct: int
    transfer_id: int = 0


@dataclass(frozen=True)
class NodeStatus:
    source_node_id: int
    uptime_sec: int
    health: int
    mode: int
    vendor_specific_status_code: int
    sub_mode: int = 0
    transfer_id: int = 0


Decoded = Union[RawCommand, ActuatorCommand, ActuatorStatus, EscStatus, NodeStatus, GetNodeInfoRequest]

_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyz0123456789._-")


# -------------------------------------------------------------------- helpers
def _int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    try:
        v = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    if not lo <= v <= hi:
        raise ValueError(f"{name} = {v} outside [{lo}, {hi}]")
    return v


def node_unique_id(name: str, node_id: int) -> bytes:
    """A 16-byte unique id for a node (GetNodeInfo's hardware_version.unique_id):
    fixed for its name and node id, as a device's does not change between runs;
    never all zero."""
    uid = hashlib.blake2b(f"{name}/{node_id}".encode(), digest_size=16).digest()
    return uid if any(uid) else b"\x01" + uid[1:]


class _Partial:
    __slots__ = ("start_s", "chunks", "size", "next_toggle")

    def __init__(self, start_s: float, data: bytes):
        self.start_s = start_s
        self.chunks = [data]
        self.size = len(data) - 1
        self.next_toggle = TAIL_TOGGLE


# ---------------------------------------------------------------------- codec
class DroneCanCodec:
    """Encoder/decoder for the five DroneCAN messages of the ship's actuator bus."""

    def __init__(self, node_id: int, *, esc_index: int = 0, rudder_actuator_id: int = 0,
                 command_type: int = COMMAND_TYPE_POSITION, thrust_actuator_id: int | None = None,
                 rudder_full_scale_rad: float | None = None,
                 transfer_timeout_s: float = DEFAULT_TRANSFER_TIMEOUT_S,
                 max_partial_transfers: int = DEFAULT_MAX_PARTIAL_TRANSFERS):
        self.node_id = _int("node_id", node_id, 1, 127)
        self.esc_index = _int("esc_index", esc_index, 0, RAW_COMMAND_MAX_ENTRIES - 1)
        self.rudder_actuator_id = _int("rudder_actuator_id", rudder_actuator_id, 0, 255)
        if command_type not in (COMMAND_TYPE_POSITION, COMMAND_TYPE_UNITLESS):
            raise ValueError(f"command_type = {command_type!r}: POSITION ({COMMAND_TYPE_POSITION}) "
                             f"or UNITLESS ({COMMAND_TYPE_UNITLESS})")
        self.command_type = command_type
        self.thrust_actuator_id = (None if thrust_actuator_id is None
                                   else _int("thrust_actuator_id", thrust_actuator_id, 0, 255))
        if self.thrust_actuator_id is not None:
            if command_type != COMMAND_TYPE_UNITLESS:
                raise ValueError("thrust_actuator_id: a thrust by actuator is UNITLESS (-1..1), "
                                 "so is the rudder's command type")
            if self.thrust_actuator_id == self.rudder_actuator_id:
                raise ValueError(f"thrust_actuator_id = {self.thrust_actuator_id} is the rudder's actuator id")
        self.rudder_full_scale_rad = None
        if command_type == COMMAND_TYPE_UNITLESS:
            if rudder_full_scale_rad is None:
                raise ValueError("rudder_full_scale_rad: a UNITLESS rudder command needs the angle of +-1")
            self.rudder_full_scale_rad = finite("rudder_full_scale_rad", rudder_full_scale_rad, RUDDER_LIMIT_RAD)
            if self.rudder_full_scale_rad <= 0:
                raise ValueError("rudder_full_scale_rad must be > 0")
        self.transfer_timeout_s = finite("transfer_timeout_s", transfer_timeout_s)
        if self.transfer_timeout_s <= 0:
            raise ValueError("transfer_timeout_s must be > 0")
        self.max_partial_transfers = _int("max_partial_transfers", max_partial_transfers, 1, 4096)
        self._tid: dict[int, int] = {}
        self._partials: collections.OrderedDict[tuple[int, int], _Partial] = collections.OrderedDict()
        # one count per fed frame: RejectReason members, "decoded", "none"
        self.stats: collections.Counter = collections.Counter()
        self.echo_count = 0
        self.evicted_count = 0      # partial transfers dropped because the store was full
        self.expired_count = 0      # partial transfers dropped by the timeout

    # ------------------------------------------------------------- encode
    def next_transfer_id(self, data_type_id: int) -> int:
        """The transfer id the next transfer of ``data_type_id`` will carry."""
        return self._tid.get(data_type_id, 0)

    def _frames(self, payload: Any, priority: int) -> list[can.Message]:
        dtid = payload._type.default_dtid
        tid = self._tid.get(dtid, 0)
        try:
            transfer = _tp.Transfer(transfer_id=tid, source_node_id=self.node_id, payload=payload,
                                    transfer_priority=priority)
            frames = transfer.to_frames()
        except (ValueError, OverflowError, AttributeError, IndexError, AssertionError) as exc:
            raise ValueError(f"{payload._type.full_name}: cannot encode: {exc}") from None
        self._tid[dtid] = (tid + 1) & TAIL_TID_MASK
        return [can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True)
                for f in frames]

    def encode_raw_command(self, thrust: float) -> list[can.Message]:
        """ESC RawCommand with ``esc_index + 1`` entries; ours = round(thrust * 8191)."""
        t = max(-1.0, min(1.0, finite("thrust", thrust)))
        value = max(-RAW_COMMAND_MAX, min(RAW_COMMAND_MAX, int(round(t * RAW_COMMAND_MAX))))
        cmd = [0] * (self.esc_index + 1)
        cmd[self.esc_index] = value
        return self._frames(DT_RAW_COMMAND(cmd=cmd), PRIORITY_COMMAND)

    @classmethod
    def from_config(cls, d: Any, node_id: int, rudder_full_scale_rad: float) -> "DroneCanCodec":
        """A codec for node ``node_id`` following ``[can.dronecan]`` (``d``)."""
        return cls(node_id, esc_index=d.esc_index, rudder_actuator_id=d.rudder_actuator_id,
                   command_type=COMMAND_TYPES[d.command_type],
                   thrust_actuator_id=d.thrust_actuator_id if d.thrust_via == "actuator" else None,
                   rudder_full_scale_rad=rudder_full_scale_rad)

    def encode_rudder_command(self, rudder_rad: float, thrust: float | None = None) -> list[can.Message]:
        """Actuator ArrayCommand: the rudder's command for ``rudder_actuator_id``
        (POSITION: rad; UNITLESS: -1..1 of ``rudder_full_scale_rad``, clipped)
        and, with ``thrust`` (-1..1, clipped), the thrust's UNITLESS command for
        ``thrust_actuator_id``, in actuator id order."""
        r = finite("rudder_rad", rudder_rad, RUDDER_LIMIT_RAD)
        if self.command_type == COMMAND_TYPE_UNITLESS:
            r = max(-1.0, min(1.0, r / self.rudder_full_scale_rad))
        cmds = [(self.rudder_actuator_id, r)]
        if thrust is not None:
            if self.thrust_actuator_id is None:
                raise ValueError("thrust by ArrayCommand needs thrust_actuator_id (else esc.RawCommand)")
            cmds.append((self.thrust_actuator_id, max(-1.0, min(1.0, finite("thrust", thrust)))))
        payload = DT_ARRAY_COMMAND(commands=[
            DT_ACTUATOR_COMMAND(actuator_id=aid, command_type=self.command_type, command_value=v)
            for aid, v in sorted(cmds)])
        return self._frames(payload, PRIORITY_COMMAND)

    def encode_get_node_info_response(self, request: GetNodeInfoRequest, *, name: str, unique_id: bytes,
                                      software_version: tuple[int, int] = (0, 0),
                                      hardware_version: tuple[int, int] = (0, 0), uptime_sec: int = 0,
                                      health: int = HEALTH_OK, mode: int = MODE_OPERATIONAL,
                                      vendor_specific_status_code: int = 0) -> list[can.Message]:
        """This node's answer to ``request``: its status, versions, unique id and name."""
        if not isinstance(name, str) or not 1 <= len(name) <= 80 or not set(name) <= _NAME_CHARS:
            raise ValueError(f"node name {name!r}: 1..80 characters of a-z 0-9 . - _")
        uid = bytes(unique_id)
        if len(uid) != 16 or not any(uid):
            raise ValueError("unique_id: 16 bytes, not all zero")
        resp = DT_GET_NODE_INFO.Response()
        st = resp.status
        st.uptime_sec = _int("uptime_sec", uptime_sec, 0, UINT32_MAX)
        st.health = _int("health", health, HEALTH_OK, HEALTH_CRITICAL)
        st.mode = _int("mode", mode, 0, 7)
        st.vendor_specific_status_code = _int("vendor_specific_status_code", vendor_specific_status_code, 0, 0xFFFF)
        for version, (major, minor) in ((resp.software_version, software_version),
                                        (resp.hardware_version, hardware_version)):
            version.major = _int("major", major, 0, 255)
            version.minor = _int("minor", minor, 0, 255)
        resp.hardware_version.unique_id = list(uid)
        resp.name = name
        src = _int("request.source_node_id", request.source_node_id, 1, 127)
        try:
            transfer = _tp.Transfer(transfer_id=request.transfer_id & TAIL_TID_MASK, source_node_id=self.node_id,
                                    dest_node_id=src, payload=resp, transfer_priority=request.priority & 0x1F,
                                    request_not_response=False, service_not_message=True)
            frames = transfer.to_frames()
        except (ValueError, OverflowError, AttributeError, IndexError, AssertionError) as exc:
            raise ValueError(f"GetNodeInfo response: cannot encode: {exc}") from None
        return [can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True)
                for f in frames]

    def encode_actuator_status(self, actuator_id: int, position_rad: float, force: float = 0.0,
                               speed: float = 0.0, power_rating_pct: int = 0) -> list[can.Message]:
        aid = _int("actuator_id", actuator_id, 0, 255)
        pos = finite("position_rad", position_rad, RUDDER_LIMIT_RAD)
        f = finite("force", force, FLOAT16_MAX)
        s = finite("speed", speed, FLOAT16_MAX)
        pct = _int("power_rating_pct", power_rating_pct, 0, POWER_RATING_PCT_UNKNOWN)
        if 100 < pct < POWER_RATING_PCT_UNKNOWN:
            raise ValueError(f"power_rating_pct = {pct}: 0..100 or {POWER_RATING_PCT_UNKNOWN} (unknown)")
        return self._frames(DT_ACTUATOR_STATUS(actuator_id=aid, position=pos, force=f, speed=s,
                                               power_rating_pct=pct), PRIORITY_STATUS)

    def encode_esc_status(self, esc_index: int, rpm: float, voltage: float = 0.0, current: float = 0.0,
                          temperature_K: float = 0.0, power_rating_pct: int = 0,
                          error_count: int = 0) -> list[can.Message]:
        idx = _int("esc_index", esc_index, 0, 31)
        r = finite("rpm", rpm)
        r_int = int(round(r))
        if not RPM_MIN <= r_int <= RPM_MAX:
            raise ValueError(f"rpm = {r!r} outside int18 [{RPM_MIN}, {RPM_MAX}]")
        v = finite("voltage", voltage, FLOAT16_MAX)
        c = finite("current", current, FLOAT16_MAX)
        temp = finite("temperature_K", temperature_K, FLOAT16_MAX)
        if temp < 0:
            raise ValueError(f"temperature_K = {temp!r} is below 0 K")
        pct = _int("power_rating_pct", power_rating_pct, 0, 127)
        err = _int("error_count", error_count, 0, UINT32_MAX)
        return self._frames(DT_ESC_STATUS(error_count=err, voltage=v, current=c, temperature=temp,
                                          rpm=r_int, power_rating_pct=pct, esc_index=idx),
                            PRIORITY_STATUS)

    def encode_node_status(self, uptime_sec: int, health: int, mode: int,
                           vendor_specific_status_code: int = 0, *, sub_mode: int = 0) -> list[can.Message]:
        up = _int("uptime_sec", uptime_sec, 0, UINT32_MAX)
        h = _int("health", health, HEALTH_OK, HEALTH_CRITICAL)
        m = _int("mode", mode, 0, 7)
        if m not in VALID_MODES:
            raise ValueError(f"mode = {m} is not a defined NodeStatus mode {sorted(VALID_MODES)}")
        sm = _int("sub_mode", sub_mode, 0, 7)
        vssc = _int("vendor_specific_status_code", vendor_specific_status_code, 0, 0xFFFF)
        return self._frames(DT_NODE_STATUS(uptime_sec=up, health=h, mode=m, sub_mode=sm,
                                           vendor_specific_status_code=vssc), PRIORITY_STATUS)

    # ------------------------------------------------------------- decode
    @property
    def partial_transfer_count(self) -> int:
        return len(self._partials)

    def feed(self, msg: Any, now_s: float) -> Decoded | Reject | None:
        """Feed one received frame; never raises.  See the module docstring."""
        try:
            result = self._feed(msg, now_s)
        except Exception as exc:  # belt and braces: nothing escapes
            result = Reject(RejectReason.DECODE_ERROR, f"{type(exc).__name__}: {exc}", None)
        if result is None:
            self.stats["none"] += 1
        elif isinstance(result, Reject):
            self.stats[result.reason] += 1
            if result.reason is RejectReason.OWN_NODE_ID:
                self.echo_count += 1
        else:
            self.stats["decoded"] += 1
        return result

    def _feed(self, msg: Any, now_s: Any) -> Decoded | Reject | None:
        try:
            remote = bool(getattr(msg, "is_remote_frame", False))
            error = bool(getattr(msg, "is_error_frame", False))
            fd = bool(getattr(msg, "is_fd", False))
            extended = bool(getattr(msg, "is_extended_id", True))
            arb = msg.arbitration_id
            raw_data = msg.data
            if isinstance(raw_data, (int, str)):    # bytes(5) would be five zero bytes
                raise TypeError(f"data is {type(raw_data).__name__}")
            data = bytes(raw_data) if raw_data is not None else b""
            dlc = getattr(msg, "dlc", None)
        except Exception as exc:
            return Reject(RejectReason.MALFORMED, f"{type(exc).__name__}: {exc}", None)
        if not isinstance(arb, int) or isinstance(arb, bool):
            return Reject(RejectReason.MALFORMED, f"arbitration_id {arb!r} is not an int", None)
        try:
            now = float(now_s)
        except (TypeError, ValueError):
            now = math.nan
        if not math.isfinite(now):
            return Reject(RejectReason.INVALID_NOW, f"now_s = {now_s!r}", arb)
        if remote or error:
            return Reject(RejectReason.REMOTE_OR_ERROR_FRAME, "remote/error frame", arb)
        if fd:
            return Reject(RejectReason.FD_FRAME, "CAN FD frame", arb)
        if not extended:
            return Reject(RejectReason.STANDARD_ID, f"standard id 0x{arb:X}", arb)
        if not 0 <= arb <= 0x1FFFFFFF:
            return Reject(RejectReason.INVALID_ID, f"id {arb:#x} is not 29-bit", arb)
        n = len(data)
        if not 1 <= n <= FRAME_MAX:
            return Reject(RejectReason.WRONG_LENGTH, f"{n} data bytes", arb)
        if dlc is not None and dlc != n:
            return Reject(RejectReason.DLC_MISMATCH, f"dlc {dlc!r}, {n} data bytes", arb)

        if arb & 0x80:                      # service frame: GetNodeInfo requests only
            return self._service(arb, data)
        source = arb & 0x7F
        if source == 0:
            return Reject(RejectReason.ANONYMOUS, f"anonymous frame 0x{arb:08X}", arb)
        if source == self.node_id:
            return Reject(RejectReason.OWN_NODE_ID, f"source node {source} is us", arb)
        dtid = (arb >> 8) & 0xFFFF
        known = _KNOWN.get(dtid)
        if known is None:
            return Reject(RejectReason.UNKNOWN_DATA_TYPE, f"data type id {dtid}", arb)
        dtype, max_payload = known

        tail = data[-1]
        tid = tail & TAIL_TID_MASK
        key = (arb, tid)
        sot, eot, toggle = tail & TAIL_SOT, tail & TAIL_EOT, tail & TAIL_TOGGLE
        part = self._partials.get(key)
        timed_out = part is not None and abs(now - part.start_s) > self.transfer_timeout_s
        if timed_out:
            del self._partials[key]
            self.expired_count += 1
        self._expire(now)

        if sot:
            self._partials.pop(key, None)           # a new start supersedes
            if toggle:
                return Reject(RejectReason.TRANSFER_ERROR, "toggle set on first frame", arb)
            if eot:                                 # single-frame transfer (<= 7 bytes fits every type)
                return self._decode(dtype, [data], arb)
            if n != FRAME_MAX:
                return Reject(RejectReason.TRANSFER_ERROR,
                              f"first frame of a multi-frame transfer has {n} bytes", arb)
            while len(self._partials) >= self.max_partial_transfers:
                self._partials.popitem(last=False)  # evict the oldest start
                self.evicted_count += 1
            self._partials[key] = _Partial(now, data)
            return None

        if timed_out:
            return Reject(RejectReason.TRANSFER_TIMEOUT,
                          f"started at {part.start_s}, now {now} (timeout {self.transfer_timeout_s} s)", arb)
        part = self._partials.get(key)      # None: never started, evicted, or already dropped
        if part is None:
            return Reject(RejectReason.TRANSFER_ERROR, "continuation frame without a transfer in progress", arb)
        if toggle != part.next_toggle:
            del self._partials[key]
            return Reject(RejectReason.TRANSFER_ERROR, "toggle bit out of sequence", arb)
        if not eot and n != FRAME_MAX:
            del self._partials[key]
            return Reject(RejectReason.TRANSFER_ERROR, f"non-final frame has {n} bytes", arb)
        part.size += n - 1
        if part.size > max_payload + 2:
            del self._partials[key]
            return Reject(RejectReason.TRANSFER_ERROR,
                          f"transfer exceeds {max_payload + 2} bytes for {dtype.full_name}", arb)
        part.chunks.append(data)
        part.next_toggle ^= TAIL_TOGGLE
        if not eot:
            return None
        del self._partials[key]
        return self._decode(dtype, part.chunks, arb)

    def _service(self, arb: int, data: bytes) -> GetNodeInfoRequest | Reject | None:
        if (arb >> 16) & 0xFF != STID_GET_NODE_INFO or not arb & 0x8000:
            return None                     # another service, or a response: not served here
        source, dest = arb & 0x7F, (arb >> 8) & 0x7F
        if source == 0 or dest == 0:
            return Reject(RejectReason.ANONYMOUS, f"service frame 0x{arb:08X} from or to node 0", arb)
        tail = data[-1]
        if len(data) != 1 or tail & (TAIL_SOT | TAIL_EOT | TAIL_TOGGLE) != TAIL_SOT | TAIL_EOT:
            return Reject(RejectReason.TRANSFER_ERROR, f"GetNodeInfo request of {len(data)} bytes, tail {tail:#x} "
                          "(the request is empty: one frame, the tail byte)", arb)
        return GetNodeInfoRequest(source, dest, tail & TAIL_TID_MASK, (arb >> 24) & 0x1F)

    def _expire(self, now: float) -> None:
        parts = self._partials
        while parts:
            key, part = next(iter(parts.items()))
            if abs(now - part.start_s) <= self.transfer_timeout_s:
                break
            del parts[key]
            self.expired_count += 1

    def _decode(self, dtype: Any, chunks: list[bytes], arb: int) -> Decoded | Reject:
        transfer = _tp.Transfer()
        try:
            transfer.from_frames([_tp.Frame(arb, c) for c in chunks])
        except _tp.TransferError as exc:
            return Reject(RejectReason.TRANSFER_ERROR, str(exc), arb)
        except Exception as exc:  # dronecan raises ValueError/IndexError/... on short payloads
            return Reject(RejectReason.DECODE_ERROR, f"{dtype.full_name}: {type(exc).__name__}: {exc}", arb)
        p = transfer.payload
        if getattr(p, "_type", None) is not dtype:
            return Reject(RejectReason.DECODE_ERROR, f"decoded as {getattr(p, '_type', None)!r}", arb)
        src, tid = transfer.source_node_id, transfer.transfer_id
        try:
            if dtype is DT_RAW_COMMAND:
                return self._raw_command(p, src, tid, arb)
            if dtype is DT_ARRAY_COMMAND:
                return self._rudder_command(p, src, tid, arb)
            if dtype is DT_ACTUATOR_STATUS:
                return self._actuator_status(p, src, tid, arb)
            if dtype is DT_ESC_STATUS:
                return self._esc_status(p, src, tid, arb)
            return self._node_status(p, src, tid, arb)
        except Exception as exc:
            return Reject(RejectReason.DECODE_ERROR, f"{dtype.full_name}: {type(exc).__name__}: {exc}", arb)

    def _raw_command(self, p, src, tid, arb) -> RawCommand | Reject:
        raw = tuple(int(v) for v in p.cmd)
        if len(raw) > RAW_COMMAND_MAX_ENTRIES:
            return Reject(RejectReason.DECODE_ERROR, f"RawCommand with {len(raw)} entries", arb)
        bad = [v for v in raw if abs(v) > RAW_COMMAND_LIMIT]
        if bad:
            return Reject(RejectReason.OUT_OF_RANGE, f"RawCommand cmd {bad[0]} beyond +-{RAW_COMMAND_LIMIT}", arb)
        if len(raw) <= self.esc_index:
            return Reject(RejectReason.NO_ENTRY_FOR_US,
                          f"RawCommand has {len(raw)} entries, esc_index {self.esc_index}", arb)
        thrust = max(-1.0, min(1.0, raw[self.esc_index] / RAW_COMMAND_MAX))
        return RawCommand(src, thrust, raw, tid)

    def _rudder_command(self, p, src, tid, arb) -> ActuatorCommand | Reject:
        rudder = thrust = None
        for c in p.commands:
            if c.command_type != self.command_type:
                continue
            if c.actuator_id == self.rudder_actuator_id:
                rudder = float(c.command_value)
            elif c.actuator_id == self.thrust_actuator_id:
                thrust = float(c.command_value)
        ctype = COMMAND_TYPE_NAMES[self.command_type]
        if rudder is None and thrust is None:
            want = f"actuator {self.rudder_actuator_id}" + (
                f" or {self.thrust_actuator_id}" if self.thrust_actuator_id is not None else "")
            held = ", ".join(f"{int(c.actuator_id)} {COMMAND_TYPE_NAMES.get(int(c.command_type), int(c.command_type))}"
                             for c in p.commands) or "none"
            return Reject(RejectReason.NO_ENTRY_FOR_US, f"ArrayCommand has no {ctype} command for {want} "
                          f"(it holds: {held})", arb)
        for what, v in (("rudder", rudder), ("thrust", thrust)):
            if v is not None and not math.isfinite(v):
                return Reject(RejectReason.NON_FINITE, f"{what} command {v!r}", arb)
        if self.command_type == COMMAND_TYPE_UNITLESS:
            for what, v in (("rudder", rudder), ("thrust", thrust)):
                if v is not None and abs(v) > 1.0 + UNITLESS_TOLERANCE:
                    return Reject(RejectReason.OUT_OF_RANGE, f"UNITLESS {what} command {v!r} beyond +-1", arb)
            if rudder is not None:
                rudder = max(-1.0, min(1.0, rudder)) * self.rudder_full_scale_rad
            if thrust is not None:
                thrust = max(-1.0, min(1.0, thrust))
        elif abs(rudder) > RUDDER_LIMIT_RAD + RUDDER_TOLERANCE_RAD:
            return Reject(RejectReason.OUT_OF_RANGE, f"rudder command {rudder!r} rad beyond +-pi", arb)
        return ActuatorCommand(src, rudder, tid, thrust)

    def _actuator_status(self, p, src, tid, arb) -> ActuatorStatus | Reject:
        pos, force, speed = float(p.position), float(p.force), float(p.speed)
        for name, v in (("position", pos), ("force", force), ("speed", speed)):
            if not math.isfinite(v):
                return Reject(RejectReason.NON_FINITE, f"actuator.Status.{name} = {v!r}", arb)
        if abs(pos) > RUDDER_LIMIT_RAD + RUDDER_TOLERANCE_RAD:
            return Reject(RejectReason.OUT_OF_RANGE, f"actuator position {pos!r} rad beyond +-pi", arb)
        pct = int(p.power_rating_pct)
        if 100 < pct < POWER_RATING_PCT_UNKNOWN:
            return Reject(RejectReason.OUT_OF_RANGE, f"actuator power_rating_pct {pct}", arb)
        return ActuatorStatus(src, int(p.actuator_id), pos, force, speed, pct, tid)

    def _esc_status(self, p, src, tid, arb) -> EscStatus | Reject:
        volt, cur, temp = float(p.voltage), float(p.current), float(p.temperature)
        for name, v in (("voltage", volt), ("current", cur), ("temperature", temp)):
            if not math.isfinite(v):
                return Reject(RejectReason.NON_FINITE, f"esc.Status.{name} = {v!r}", arb)
        if temp < 0:
            return Reject(RejectReason.OUT_OF_RANGE, f"esc temperature {temp!r} K below 0", arb)
        return EscStatus(src, int(p.esc_index), int(p.rpm), int(p.error_count), volt, cur, temp,
                         int(p.power_rating_pct), tid)

    def _node_status(self, p, src, tid, arb) -> NodeStatus | Reject:
        mode = int(p.mode)
        if mode not in VALID_MODES:
            return Reject(RejectReason.OUT_OF_RANGE, f"NodeStatus mode {mode} undefined", arb)
        return NodeStatus(src, int(p.uptime_sec), int(p.health), mode,
                          int(p.vendor_specific_status_code), int(p.sub_mode), tid)
