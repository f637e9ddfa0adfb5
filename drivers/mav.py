"""The ONE place in shiphil that touches pymavlink's global state.

pymavlink is configured through process-wide environment variables that are
read at import time:

* ``MAVLINK20``       -> MAVLink 2 framing (mavutil reads it when it chooses a dialect),
* ``MAVLINK_DIALECT`` -> the dialect mavutil loads,
* ``MAV_IGNORE_CRC``  -> read by every generated dialect module; ANY non-empty
  string (even ``"0"``) disables the CRC check.  We remove it before the import
  and force the module flag off afterwards.

Every other project module must import MAVLink things from here
(``from drivers.mav import mavlink2, new_mav``), never from pymavlink directly.

Exports
-------
mavlink2        the ``pymavlink.dialects.v20.common`` module (enums, message classes)
new_mav()       a socket-less ``MAVLink`` object (``file=None``, robust parsing) to
                pack and parse bytes
pack()          serialise one message with a MAVLink object and advance its sequence
reset_parser()  drop any partially received frame held by a MAVLink object
mavutil         ``pymavlink.mavutil`` (imported lazily on first access, ~0.25 s, for
                the processes that open real links), already set to the same dialect
"""

from __future__ import annotations

import os
from typing import Any

DIALECT = "common"

os.environ["MAVLINK20"] = "1"
os.environ["MAVLINK_DIALECT"] = DIALECT
os.environ.pop("MAV_IGNORE_CRC", None)

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

# The module flag was read from the environment at its first import, which may
# have happened before ours: force the CRC check on regardless.
mavlink2.MAVLINK_IGNORE_CRC = 0

MAVLink = mavlink2.MAVLink
MAVLinkMessage = mavlink2.MAVLink_message

__all__ = [
    "DIALECT",
    "MAVLink",
    "MAVLinkMessage",
    "mavlink2",
    "mavutil",
    "new_mav",
    "pack",
    "reset_parser",
]


def new_mav(system_id: int, component_id: int) -> MAVLink:
    """A MAVLink 2 object with no file, for packing/parsing bytes.

    robust_parsing=True: garbage yields BAD_DATA messages instead of exceptions.
    """
    if not (0 <= system_id <= 255 and 0 <= component_id <= 255):
        raise ValueError(f"system/component id out of range: {system_id}/{component_id}")
    mav = MAVLink(file=None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    return mav


def pack(mav: MAVLink, msg: MAVLinkMessage) -> bytes:
    """Serialise ``msg`` with ``mav``'s ids and sequence number, then advance the sequence.

    (``msg.pack(mav)`` alone does not advance ``mav.seq``; ``mav.send`` does but needs a file.)
    """
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)
    return buf


def reset_parser(mav: MAVLink) -> None:
    """Discard any partial frame buffered in ``mav`` (e.g. after a link reconnect)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


def __getattr__(name: str) -> Any:  # PEP 562: lazy ``drivers.mav.mavutil``
    if name == "mavutil":
        from pymavlink import mavutil as _mavutil

        if getattr(_mavutil, "current_dialect", None) != DIALECT or _mavutil.mavlink is not mavlink2:
            _mavutil.set_dialect(DIALECT)
        globals()["mavutil"] = _mavutil
        return _mavutil
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
