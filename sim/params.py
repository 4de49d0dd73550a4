"""The SITL rover's ArduPilot parameter table: names, values, MAVLink types and ranges.

With its MAVLink form: PARAM_VALUE messages and the names of PARAM_* requests.

Values are floats as on the wire (PARAM_VALUE.param_value; integer types are C-cast, as
ArduPilot does); speeds m/s, times s, angles deg. The index of a parameter is its
position in the table (PARAM_VALUE.param_index). An invalid value (unknown name, not
finite, out of range) raises InputError and leaves the table unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.geodesy import ARDUPILOT_SITL_HOME
from robustloc.errors import ConfigError, InputError
from robustloc.graphs.mission import MAX_BEARING_BOUND_DEG, MAX_HEADING_BOUND_DEG
from robustloc.graphs.models import BEARING_NOISE_KINDS
from robustloc.sim.ardupilot import FailsafeAction, Mode
from robustloc.sim.scenarios import Scenario

#: MAVLink parameter types (MAV_PARAM_TYPE) of the table
_REAL32, _INT8, _INT16, _INT32 = (M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_INT16,
                                  M.MAV_PARAM_TYPE_INT32)
_INT_TYPES = (_INT8, _INT16, _INT32)


@dataclass
class Param:
    """One parameter: value (float, C-cast for integer types as ArduPilot does), MAV_PARAM_TYPE, range."""

    name: str
    value: float
    type: int = _REAL32
    minimum: float = -math.inf
    maximum: float = math.inf
    doc: str = ""


def default_params(scenario: Scenario, vehicle: int) -> list[Param]:
    """ArduPilot Rover parameter names with this scenario's values (speeds m/s, times s).

    The default ``CRUISE_SPEED`` makes one scenario step take 0.1 s of simulated time.
    ``SIM_*`` are the simulated error bounds (ArduPilot SITL keeps its own under ``SIM_``).
    """
    speed = float(scenario.step) / 0.1
    return [
        Param("SYSID_THISMAV", vehicle, _INT16, 1, 255, "MAVLink system id (takes effect on restart)"),
        Param("MAV_COMP_ID", 1, _INT16, 1, 255, "MAVLink component id of the autopilot, read at start (PX4's "
              "parameter; ArduPilot's autopilot is always 1)"),
        Param("SYSID_MYGCS", 255, _INT16, 1, 255, "system id of the ground station whose heartbeat the failsafe watches"),
        Param("SYSID_ENFORCE", 0, _INT8, 0, 1, "1 = accept commands only from SYSID_MYGCS"),
        Param("FRAME_CLASS", 1, _INT8, 0, 3, "1 = Rover"),
        Param("INITIAL_MODE", int(Mode.MANUAL), _INT8, 0, 16, "mode at boot"),
        Param("ARMING_CHECK", 1, _INT32, 0, 2**31 - 1),
        Param("CRUISE_SPEED", speed, _REAL32, 0.0, 100.0, "m/s"),
        Param("WP_SPEED", 0.0, _REAL32, 0.0, 100.0, "m/s, 0 = CRUISE_SPEED"),
        Param("RTL_SPEED", 0.0, _REAL32, 0.0, 100.0, "m/s, 0 = WP_SPEED"),
        Param("FS_ACTION", int(FailsafeAction.HOLD), _INT8, 0, 4, "0 None, 1 RTL, 2 Hold, 3 SmartRTL or RTL, 4 SmartRTL or Hold"),
        Param("FS_TIMEOUT", 1.5, _REAL32, 0.1, 100.0, "s without GCS heartbeat before FS_ACTION"),
        Param("FS_GCS_ENABLE", 0, _INT8, 0, 2, "0 disabled, 1 enabled, 2 enabled continue in auto"),
        Param("SR0_EXT_STAT", 2, _INT16, 0, 50, "Hz, SYS_STATUS"),
        Param("SR0_POSITION", 10, _INT16, 0, 50, "Hz, LOCAL_POSITION_NED, GLOBAL_POSITION_INT"),
        Param("SR0_EXTRA1", 10, _INT16, 0, 50, "Hz, ATTITUDE"),
        Param("SIM_STEP_ERR", scenario.step_rel_bound, _REAL32, 0.0, 1.0, "relative step-length error bound"),
        Param("SIM_HDG_ERR", scenario.heading_bound_deg, _REAL32, 0.0, MAX_HEADING_BOUND_DEG,
              "deg, heading error bound (the odometry model's widest)"),
        Param("SIM_BRG_ERR", scenario.bearing_bound_deg, _REAL32, 0.0, MAX_BEARING_BOUND_DEG, "deg, bearing error bound"),
        Param("SIM_BRG_DIST", BEARING_NOISE_KINDS.index(scenario.bearing_noise), _INT8, 0, len(BEARING_NOISE_KINDS) - 1,
              "bearing error: " + ", ".join(f"{i} {k}" for i, k in enumerate(BEARING_NOISE_KINDS))
              + " (std = SIM_BRG_ERR / sqrt(3))"),
        Param("SIM_BRG_DOF", scenario.bearing_dof, _REAL32, 2.001, 1000.0, "degrees of freedom of the student-t error"),
        Param("SIM_BRG_OUTL", scenario.outlier_rate, _REAL32, 0.0, 0.999, "fraction of bearings uniformly wrong"),
        Param("SIM_BRG_RATE", 0.0, _REAL32, 0.0, 50.0,
              "Hz, bearings while stationary (0 = only when armed and on arrival)"),
        # ArduPilot SITL's start location, the EKF origin of LOCAL_NED (read at boot)
        Param("SIM_OPOS_LAT", ARDUPILOT_SITL_HOME[0], _REAL32, -90.0, 90.0, "deg, EKF origin latitude (at boot)"),
        Param("SIM_OPOS_LNG", ARDUPILOT_SITL_HOME[1], _REAL32, -180.0, 180.0, "deg, EKF origin longitude (at boot)"),
        Param("SIM_OPOS_ALT", ARDUPILOT_SITL_HOME[2], _REAL32, -1000.0, 10000.0, "m AMSL, EKF origin altitude (at boot)"),
    ]


class ParamTable:
    """Ordered parameter table; index = position in the list (PARAM_VALUE.param_index)."""

    def __init__(self, params: Iterable[Param]) -> None:
        self._list = list(params)
        self._by_name = {p.name: p for p in self._list}
        if len(self._by_name) != len(self._list):
            raise ConfigError("duplicate parameter names")

    def __len__(self) -> int:
        return len(self._list)

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def __getitem__(self, name: str) -> float:
        return self._by_name[name].value

    def get(self, name: str) -> Param | None:
        return self._by_name.get(name)

    def at(self, index: int) -> Param | None:
        return self._list[index] if 0 <= index < len(self._list) else None

    def index(self, name: str) -> int:
        return self._list.index(self._by_name[name])

    def names(self) -> list[str]:
        return [p.name for p in self._list]

    def set(self, name: str, value: float) -> float:
        """Set ``name`` to ``value`` (rounded for integer types); InputError (unchanged) if invalid."""
        v = self.checked(name, value)
        self._by_name[name].value = v
        return v

    def checked(self, name: str, value: float) -> float:
        """``value`` as ``name`` would take it (rounded for integer types), nothing set;
        InputError if it would refuse it."""
        p = self._by_name.get(name)
        if p is None:
            raise InputError(f"unknown parameter {name!r}")
        try:
            v = float(value)
        except (TypeError, ValueError) as exc:
            raise InputError(f"parameter {name}: not a number: {value!r}") from exc
        if not math.isfinite(v):
            raise InputError(f"parameter {name}: value must be finite, got {value!r}")
        if p.type in _INT_TYPES:
            v = float(round(v))
        if not p.minimum <= v <= p.maximum:
            raise InputError(f"parameter {name}: {v:g} outside [{p.minimum:g}, {p.maximum:g}]")
        return v


def param_value_message(mav: Any, table: ParamTable, p: Param, index: int | None = None) -> Any:
    """PARAM_VALUE of ``p`` in ``table``: its value as a float, the table's size and ``index``
    (None: its own; ArduPilot says -1, 65535 on the wire, answering a read by name or a set)."""
    index = table.index(p.name) if index is None else index
    return mav.param_value_encode(p.name.encode("ascii"), float(p.value), p.type, len(table), index & 0xFFFF)


def param_name(param_id: Any) -> str:
    """A PARAM_*.param_id (bytes or str, NUL-padded to 16 characters) as a name."""
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return str(param_id).split("\x00", 1)[0]
