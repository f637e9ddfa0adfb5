"""The row schemas: what one step of a run records, declared once.

Three kinds of row, each a tuple of floats per step in the order of its
schema's fields: the autopilot's (one per control step), the vessel's (one
per emulator step: ground truth, sensors, commands applied) and the offline
runner's (both sides in one row). Each field has its name (the history's
column, the ``--history`` npz key), its unit and the Rerun entity it is
recorded at (None: kept in the history, not recorded). The recorder, inspect,
the bridge's merge (``ap_<autopilot field>``, ``true_<vessel field>``) and the
metrics all read names from here; nothing indexes a row by position except
through ``RowSchema.index``.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np


class Field(NamedTuple):
    name: str
    unit: str
    entity: str | None = None
    can: bool = False  # recorded only when commands go over CAN


class RowSchema:
    def __init__(self, kind: str, fields: Sequence[Field]) -> None:
        self.kind = kind
        self.fields = tuple(fields)
        self.names = tuple(f.name for f in self.fields)
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"{kind}: duplicate field names")
        self.index = {n: i for i, n in enumerate(self.names)}

    def __len__(self) -> int:
        return len(self.fields)

    def entity_map(self, can: bool = False) -> dict[str, str]:
        """field name -> Rerun entity, for the fields recorded (CAN ones with ``can``)."""
        return {f.name: f.entity for f in self.fields if f.entity is not None and (can or not f.can)}

    def unit(self, name: str) -> str:
        return self.fields[self.index[name]].unit

    def arrays(self, rows: Sequence[tuple]) -> dict[str, np.ndarray]:
        """The rows as one float64 array per field."""
        arr = np.array(rows, dtype=np.float64).reshape(-1, len(self.fields))
        return {name: arr[:, i].copy() for i, name in enumerate(self.names)}


STATE = ("x", "y", "psi", "u", "v", "r")
STATE_UNITS = ("m", "m", "rad", "m/s", "m/s", "rad/s")


def _state(prefix: str, root: str) -> list[Field]:
    return [Field(f"{prefix}{k}", u, f"{root}/{k}") for k, u in zip(STATE, STATE_UNITS)]


_REFERENCE = [Field("x_d", "m", "/reference/x_d"), Field("y_d", "m", "/reference/y_d"),
              Field("dx_d", "m/s", "/reference/dx_d"), Field("dy_d", "m/s", "/reference/dy_d")]
_CONTROL = [
    Field("x_e", "m", "/errors/x_e"), Field("y_e", "m", "/errors/y_e"),
    Field("u_e", "m/s", "/errors/u_e"), Field("v_e", "m/s", "/errors/v_e"),
    Field("alpha_u", "m/s", "/control/virtual/alpha_u"), Field("alpha_v", "m/s", "/control/virtual/alpha_v"),
    Field("s1", "m/s^2", "/control/surge/s1"), Field("s2", "m/s^2", "/control/yaw/s2"),
    Field("branch_u", "0|1", "/control/surge/branch"), Field("branch_v", "0|1", "/control/yaw/branch"),
    Field("guard", "0|1", "/control/yaw/guard"),
]  # fmt: skip
_COMMAND = [Field("tau_u_cmd", "N", "/control/command/tau_u"), Field("tau_r_cmd", "N m", "/control/command/tau_r")]
_CORE = [Field("mode", "0 track|1 turn", "/control/mode"), Field("d_u", "N", "/control/observer/d_u"),
         Field("d_v", "N", "/control/observer/d_v"), Field("d_r", "N m", "/control/observer/d_r")]
_DISTURBANCE = [Field("w_u", "N", "/truth/disturbance/w_u"), Field("w_v", "N", "/truth/disturbance/w_v"),
                Field("w_r", "N m", "/truth/disturbance/w_r")]
_ACTUATORS = [Field("tau_u", "N", "/actuators/tau_u"), Field("tau_r", "N m", "/actuators/tau_r")]

AUTOPILOT_ROW = RowSchema("autopilot", [
    Field("t", "s", "/control/mission_time"), Field("stamp_us", "us"),
    *_state("", "/estimate"), *_REFERENCE, *_CONTROL, *_COMMAND,
    Field("thrust_n", "-1..1", "/control/sent/thrust"), Field("steer_n", "-1..1", "/control/sent/steer"),
    Field("saturated", "0|1", "/control/saturated"), Field("failsafe", "0|1", "/control/failsafe"),
    Field("lateness_ms", "ms", "/timing/lateness_ms"), Field("compute_us", "us", "/timing/compute_us"),
    Field("n_rx_frames", "frames", "/link/rx_frames"), Field("n_bad_frames", "frames", "/link/bad_frames"),
    Field("n_tx_commands", "commands", "/link/tx_commands"),
    Field("fb_rudder", "rad", "/can/feedback/rudder_angle", can=True),
    Field("fb_thrust", "N", "/can/feedback/thrust", can=True),
    Field("fb_rpm", "rpm", "/can/feedback/shaft_rpm", can=True),
    Field("fb_fault", "bits", "/can/feedback/fault_flags", can=True),
    Field("n_can_rx", "frames", "/can/rx_frames", can=True), Field("n_can_bad", "frames", "/can/bad_frames", can=True),
    *_CORE,
    # the vessel link: what the vessel's HEARTBEAT said (NaN before the first) and the age
    # of the latest of each stream at the step, on the loop's clock (lockstep: the vessel's stamps)
    Field("vessel_armed", "0|1", "/vessel/armed"), Field("vessel_mode", "custom mode", "/vessel/custom_mode"),
    Field("age_position_ms", "ms", "/link/age/position_ms"), Field("age_attitude_ms", "ms", "/link/age/attitude_ms"),
    Field("age_fix_ms", "ms", "/link/age/fix_ms"), Field("age_heartbeat_ms", "ms", "/link/age/heartbeat_ms"),
])  # fmt: skip

EMULATOR_ROW = RowSchema("emulator", [
    Field("stamp_us", "us"), *_state("", "/truth"), *_ACTUATORS, *_DISTURBANCE,
    Field("cmd_thrust", "-1..1", "/actuators/demand/thrust"), Field("cmd_steer", "-1..1", "/actuators/demand/steer"),
    Field("watchdog", "0|1", "/actuators/watchdog"),
    *_state("sens_", "/sensors"),
    Field("can_thrust_demand", "N", "/can/node/thrust_demand", can=True),
    Field("can_rudder_demand", "rad", "/can/node/rudder_demand", can=True),
    Field("can_safe_propulsion", "0|1", "/can/node/propulsion_safe", can=True),
    Field("can_safe_rudder", "0|1", "/can/node/rudder_safe", can=True),
    Field("can_node_rx", "frames", "/can/node/rx_frames", can=True),
    Field("can_node_faults", "frames", "/can/node/faults_sent", can=True),
    # the vessel's state as it announces it (plant_emulator/vessel_profiles.py): under "hil" always 1, 0
    Field("vessel_armed", "0|1", "/vessel/armed"),
    Field("vessel_mode", "custom mode", "/vessel/mode"),
])  # fmt: skip

OFFLINE_ROW = RowSchema("offline", [
    Field("t", "s", "/control/mission_time"), *_state("", "/truth"), *_REFERENCE, *_CONTROL,
    Field("F", "kg", "/control/yaw/F"), *_COMMAND, Field("tau_u_raw", "N"), Field("tau_r_raw", "N m"),
    Field("thrust_cmd", "N", "/actuators/demand/thrust"), Field("steer_cmd", "N m|rad", "/actuators/demand/steer"),
    *_ACTUATORS, Field("saturated", "0|1", "/control/saturated"), *_DISTURBANCE,
    *_state("est_", "/estimate"), *_CORE,
    Field("nav_current_n", "m/s"), Field("nav_current_e", "m/s"), Field("nav_nis_pos", "-"),
])  # fmt: skip


class RowLog(list):
    """The rows of a run as the loop appends them, handed over in chunks.

    Without sinks it is a plain list keeping every row (unit tests, short runs
    read ``rows`` directly). With sinks (:meth:`add_sink`: the history file,
    the recorder), every ``chunk_rows`` rows are turned into one (n, fields)
    float64 array, given to each sink and dropped: memory stays one chunk
    whatever the run's length. :meth:`flush` hands over the rest (at the end).
    ``count`` is every row appended, ``last`` the latest row (kept after a
    hand-over: progress lines, the final state).
    """

    def __init__(self, schema: RowSchema, chunk_rows: int = 50) -> None:
        super().__init__()
        self.schema = schema
        self.chunk_rows = max(1, int(chunk_rows))
        self.sinks: list = []
        self.handed_over = 0
        self._last = None

    def append(self, row) -> None:  # the loop's only call: one list append and a length check
        list.append(self, row)
        if self.sinks and len(self) >= self.chunk_rows:
            self.flush()

    def add_sink(self, sink) -> None:
        """``sink(arr)`` is called with each chunk (an (n, len(schema)) float64 array)."""
        self.sinks.append(sink)

    @property
    def count(self) -> int:
        return self.handed_over + len(self)

    @property
    def last(self):
        return self[-1] if len(self) else self._last

    def flush(self) -> None:
        if not len(self) or not self.sinks:
            return
        arr = np.array(self, dtype=np.float64).reshape(-1, len(self.schema))
        self._last = self[-1]
        self.handed_over += len(self)
        del self[:]
        for sink in self.sinks:
            sink(arr)
