"""The vessel's parameter list, as the MAVLink parameter protocol serves it.

Read-only: a ground station can list it (PARAM_REQUEST_LIST), read one by
name or index (PARAM_REQUEST_READ) and is answered PARAM_SET with the value
unchanged. Each parameter reads its value when it is sent, so one that
follows the vessel's state (a stream rate a ground station changed) shows
what is in effect. Integer types are sent C-cast to the float, as ArduPilot
does (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

from drivers.mav import mavlink2

INT8 = mavlink2.MAV_PARAM_TYPE_INT8
INT16 = mavlink2.MAV_PARAM_TYPE_INT16
INT32 = mavlink2.MAV_PARAM_TYPE_INT32
REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32


class Param(NamedTuple):
    name: str  # 1..16 ASCII characters
    param_type: int  # MAV_PARAM_TYPE
    get: Callable[[], float]


class ParamTable:
    """The parameters in a fixed order (their ``param_index``)."""

    def __init__(self, params: list[Param]) -> None:
        names = [p.name for p in params]
        if len(set(names)) != len(names):
            raise ValueError("duplicate parameter names")
        for n in names:
            if not 0 < len(n) <= 16 or not n.isascii():
                raise ValueError(f"parameter name must be 1..16 ASCII characters: {n!r}")
        self.params = list(params)
        self._index = {p.name: i for i, p in enumerate(params)}

    def __len__(self) -> int:
        return len(self.params)

    def index(self, name: str) -> int | None:
        return self._index.get(name)

    def value(self, i: int) -> float:
        p = self.params[i]
        v = float(p.get())
        return float(int(v)) if p.param_type != REAL32 else v

    def names(self) -> list[str]:
        return [p.name for p in self.params]
