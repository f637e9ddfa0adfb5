"""The autopilot's seams to the vessel: where state comes from, where commands go.

``StateSource``: the vessel's state samples (MAVLink today: HEARTBEAT, GPS,
position and attitude assembled into ``StateEstimate``s).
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

from drivers.mav import mavlink2
from drivers.mavlink_codec import (
    HilCommand,
    StateAssembler,
    encode_hil_actuator_controls,
    encode_manual_control,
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

    def fileno(self) -> int | None: ...

    def counts(self) -> dict[str, int]: ...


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
    """State samples from a MAVLink link (drivers/mavlink_link.py)."""

    def __init__(self, link, vessel_system_id: int) -> None:
        self.link = link
        self.vessel_system_id = vessel_system_id
        self.asm = StateAssembler(source_system=vessel_system_id)
        self._hb = False
        # decode only what the autopilot acts on (HIGHRES_IMU, SYSTEM_TIME are skipped)
        link.wanted = frozenset(
            getattr(mavlink2, f"MAVLINK_MSG_ID_{n}")
            for n in ("HEARTBEAT", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED")
        )

    def poll(self, timeout_s: float, spin_s: float = 0.0):
        latest = None
        for msg in self.link.poll(timeout_s, spin_s=spin_s):
            if not self._hb and msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == self.vessel_system_id:
                self._hb = True
            e = self.asm.feed(msg)
            if e is not None:
                latest = e
        return latest

    def heartbeat_seen(self) -> bool:
        return self._hb

    def origin_known(self) -> None:
        # from here on the position is LOCAL_POSITION_NED's and the fix state
        # GPS_RAW_INT's: GLOBAL_POSITION_INT need not be decoded any more
        if self.link.wanted is not None:
            self.link.wanted = self.link.wanted - {mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}

    def fileno(self) -> int | None:
        return self.link.fileno()

    def describe(self) -> str:
        return f"'{self.link.connection.url()}'"

    def counts(self) -> dict[str, int]:
        a = self.asm
        return {"asm_rejected": a.rejected, "asm_stale": a.stale, "asm_ignored": a.ignored,
                "asm_time_resets": a.time_resets}


def _hil_frame(mav, sysid: int, stamp_us: int, tn: float, sn: float) -> bytes:
    return encode_hil_actuator_controls(mav, HilCommand(stamp_us, tn, sn))


def _manual_frame(mav, sysid: int, stamp_us: int, tn: float, sn: float) -> bytes:
    return encode_manual_control(mav, sysid, tn, sn)


# MAVLink command profiles: name -> frame of (mav, vessel sysid, stamp, thrust, steer normalised)
MAVLINK_PROFILES: dict[str, Callable[..., bytes]] = {"hil": _hil_frame, "ardupilot": _manual_frame}


class MavlinkCommandPort:
    """Commands over the MAVLink link the state comes on, in one of MAVLINK_PROFILES."""

    def __init__(self, link, profile: str, vessel_system_id: int, thrust_lim, steer_lim) -> None:
        self.link = link
        self.profile = profile
        self._frame = MAVLINK_PROFILES[profile]
        self.sysid = vessel_system_id
        self.thrust_lim = thrust_lim
        self.steer_lim = steer_lim

    def send(self, stamp_us: int, thrust_N: float, steer: float) -> None:
        tn = normalise(thrust_N, *self.thrust_lim)  # raises on NaN: never sent
        sn = normalise(steer, *self.steer_lim)
        self.link.send(self._frame(self.link.mav, self.sysid, stamp_us, tn, sn))

    def send_neutral(self, stamp_us: int, final: bool = False) -> None:
        self.link.send(self._frame(self.link.mav, self.sysid, stamp_us, 0.0, 0.0))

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
