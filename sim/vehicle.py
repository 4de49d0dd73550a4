"""A software-in-the-loop rover that speaks MAVLink 2 like ArduPilot Rover.

Layers (STYLE §1, §6):

- :class:`Rover` -- the vehicle itself: modes, arming, parameters, GCS failsafe,
  guided position targets, noisy motion, telemetry scheduling. No threads, no
  sockets: it consumes parsed pymavlink messages (:meth:`Rover.handle`), is advanced
  by a clock (:meth:`Rover.advance`, :meth:`Rover.service`) and emits messages through
  sinks: MAVLink transports (anything with ``send(msg)``), bearing, camera and truth
  sinks.
- transports -- :class:`MavutilTransport` (pymavlink ``mavutil`` UDP/TCP, e.g.
  ``udpout:127.0.0.1:14550``) and :class:`ZenohTransport` (``bridges.mavlink_link``);
  several may be active at once, every output goes to all of them.
- :class:`SitlVehicle` -- runs a :class:`Rover` in a thread, lockstep or realtime, with
  its transports and Zenoh publishers; a context manager a test can start and stop.

Frames: LOCAL_NED plane, x north, y east, m; headings rad from +x toward +y.
LOCAL_POSITION_NED and ATTITUDE carry the rover's dead-reckoned *belief* (the
integration of the commanded motion, what its odometry says); the truth (noisy
motion, MotionNoise.sample) goes only to the truth sinks (``<prefix>/sim/truth``).

Time: simulated time in integer microseconds, reported in ms in
``time_boot_ms`` and in s in ``Bearing.time`` (always a whole number of ms, so the
two agree exactly). Lockstep: simulated time advances in fixed ticks, as fast as the
loop allows, only while the rover has something to do (a leg to drive); idle, it
stands still while heartbeats, telemetry and the GCS failsafe keep running on the wall
clock. A step's noise is drawn once when the target is accepted; so for a seed and a
sequence of targets each sent after the previous one was reached, the truth
trajectory is identical byte for byte. Realtime: simulated time = wall time since
start.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from robustloc.errors import ConfigError, InputError, TransportError
from robustloc.graphs.models import BEARING_NOISE_KINDS, BearingNoise, MotionNoise, uniform_std, wrap_angle
from robustloc.sim.scenarios import Scenario
from robustloc.sim.sensors import BearingReading, CameraSensor, Goniometer, noise_streams

logger = logging.getLogger(__name__)

M = mavlink2

# --- ArduPilot Rover conventions -------------------------------------------------------

#: ArduPilot Rover custom modes (Rover/mode.h, pymavlink mode_mapping_rover)
MODES: dict[int, str] = {
    0: "MANUAL", 1: "ACRO", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW", 7: "SIMPLE",
    8: "DOCK", 9: "CIRCLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL", 15: "GUIDED", 16: "INITIALISING",
}
MODE_NUMBERS = {v: k for k, v in MODES.items()}
MANUAL, ACRO, STEERING, HOLD, LOITER, AUTO, RTL, SMART_RTL, GUIDED, INITIALISING = 0, 1, 3, 4, 5, 10, 11, 12, 15, 16
_MANUAL_MODES = (MANUAL, ACRO, STEERING)
_GUIDED_FLAG_MODES = (AUTO, RTL, SMART_RTL, GUIDED, LOITER, 6, 7, 9)
_DRIVING_MODES = (GUIDED, RTL, SMART_RTL)

#: reported firmware: ArduRover 4.5.7 (major<<24 | minor<<16 | patch<<8 | FIRMWARE_VERSION_TYPE_OFFICIAL)
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | 255
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)

#: SET_POSITION_TARGET_LOCAL_NED: the only supported use is "position only":
#: x, y given (z ignored or not), velocity, acceleration, yaw and yaw rate ignored (3576 / 3580).
POSITION_ONLY_MASK = 3580
MAX_TARGET_M = 1e7  # m: |x|, |y| of a target beyond this are refused
_IGNORE_X, _IGNORE_Y, _IGNORE_Z = 1, 2, 4
_MUST_IGNORE = 8 | 16 | 32 | 64 | 128 | 256 | 1024 | 2048
_SUPPORTED_FRAMES = (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                     M.MAV_FRAME_BODY_OFFSET_NED)

#: ArduPilot SITL default location (CMAC), the EKF origin and home of GLOBAL_POSITION_INT
ORIGIN_LAT, ORIGIN_LON, ORIGIN_ALT_M = -35.363261, 149.165230, 584.0
EARTH_RADIUS_M = 6378137.0

#: FS_ACTION values (Rover/defines.h FailsafeAction)
FS_NONE, FS_RTL, FS_HOLD, FS_SMARTRTL, FS_SMARTRTL_HOLD = 0, 1, 2, 3, 4

_REAL32, _INT8, _INT16, _INT32 = (M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_INT16,
                                  M.MAV_PARAM_TYPE_INT32)
_INT_TYPES = (_INT8, _INT16, _INT32)

_STREAM_PARAMS = {  # SRx_ stream rate parameter -> messages (ArduPilot stream groups)
    "SR0_EXT_STAT": ("SYS_STATUS", "SYSTEM_TIME"),
    "SR0_POSITION": ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"),
    "SR0_EXTRA1": ("ATTITUDE",),
}
_DATA_STREAMS = {  # REQUEST_DATA_STREAM stream id -> SRx_ parameter
    M.MAV_DATA_STREAM_EXTENDED_STATUS: "SR0_EXT_STAT",
    M.MAV_DATA_STREAM_POSITION: "SR0_POSITION",
    M.MAV_DATA_STREAM_EXTRA1: "SR0_EXTRA1",
}
# MAVLink FTP opcodes / errors (only what the refusal needs)
_FTP_TERMINATE, _FTP_RESET, _FTP_ACK, _FTP_NAK = 1, 2, 128, 129
_FTP_OPENS = (4, 6, 11)  # OpenFileRO, CreateFile, OpenFileWO
_FTP_ERR_UNKNOWN, _FTP_ERR_NOT_FOUND = 7, 10

STREAMABLE = ("HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE")


class Transport(Protocol):
    """Where the rover's MAVLink goes: anything with ``send(msg)`` (a pymavlink message)."""

    def send(self, msg: Any) -> None: ...


# --- parameters ---------------------------------------------------------------------------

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
        Param("SYSID_MYGCS", 255, _INT16, 1, 255, "system id of the ground station whose heartbeat the failsafe watches"),
        Param("SYSID_ENFORCE", 0, _INT8, 0, 1, "1 = accept commands only from SYSID_MYGCS"),
        Param("FRAME_CLASS", 1, _INT8, 0, 3, "1 = Rover"),
        Param("INITIAL_MODE", MANUAL, _INT8, 0, 16, "mode at boot"),
        Param("ARMING_CHECK", 1, _INT32, 0, 2**31 - 1),
        Param("CRUISE_SPEED", speed, _REAL32, 0.0, 100.0, "m/s"),
        Param("WP_SPEED", 0.0, _REAL32, 0.0, 100.0, "m/s, 0 = CRUISE_SPEED"),
        Param("RTL_SPEED", 0.0, _REAL32, 0.0, 100.0, "m/s, 0 = WP_SPEED"),
        Param("FS_ACTION", FS_HOLD, _INT8, 0, 4, "0 None, 1 RTL, 2 Hold, 3 SmartRTL or RTL, 4 SmartRTL or Hold"),
        Param("FS_TIMEOUT", 1.5, _REAL32, 0.1, 100.0, "s without GCS heartbeat before FS_ACTION"),
        Param("FS_GCS_ENABLE", 0, _INT8, 0, 2, "0 disabled, 1 enabled, 2 enabled continue in auto"),
        Param("SR0_EXT_STAT", 2, _INT16, 0, 50, "Hz, SYS_STATUS"),
        Param("SR0_POSITION", 10, _INT16, 0, 50, "Hz, LOCAL_POSITION_NED, GLOBAL_POSITION_INT"),
        Param("SR0_EXTRA1", 10, _INT16, 0, 50, "Hz, ATTITUDE"),
        Param("SIM_STEP_ERR", scenario.step_rel_bound, _REAL32, 0.0, 1.0, "relative step-length error bound"),
        Param("SIM_HDG_ERR", scenario.heading_bound_deg, _REAL32, 0.0, 180.0, "deg, heading error bound"),
        Param("SIM_BRG_ERR", scenario.bearing_bound_deg, _REAL32, 0.0, 180.0, "deg, bearing error bound"),
        Param("SIM_BRG_DIST", BEARING_NOISE_KINDS.index(scenario.bearing_noise), _INT8, 0, len(BEARING_NOISE_KINDS) - 1,
              "bearing error: " + ", ".join(f"{i} {k}" for i, k in enumerate(BEARING_NOISE_KINDS))
              + " (std = SIM_BRG_ERR / sqrt(3))"),
        Param("SIM_BRG_DOF", scenario.bearing_dof, _REAL32, 2.001, 1000.0, "degrees of freedom of the student-t error"),
        Param("SIM_BRG_OUTL", scenario.outlier_rate, _REAL32, 0.0, 0.999, "fraction of bearings uniformly wrong"),
        Param("SIM_BRG_RATE", 0.0, _REAL32, 0.0, 50.0,
              "Hz, bearings while stationary (0 = only when armed and on arrival)"),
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
        p.value = v
        return v


# --- state -------------------------------------------------------------------------------

@dataclass
class Leg:
    """One commanded motion: believed start -> believed end, and the true (noisy) counterpart."""

    belief_start: np.ndarray
    belief_end: np.ndarray
    true_start: np.ndarray
    true_end: np.ndarray
    belief_heading: float
    true_heading: float
    start_us: int
    duration_us: int
    kind: str  # "guided" | "rtl"
    index: int


@dataclass(frozen=True)
class RoverState:
    """A snapshot of the rover (for tests and logs). Positions m, headings rad, time s."""

    time: float
    mode: int
    mode_name: str
    armed: bool
    failsafe: bool
    moving: bool
    believed: tuple[float, float, float]
    true: tuple[float, float, float]
    legs_completed: int


def _encode_text(text: str) -> bytes:
    return text.encode("ascii", "replace")[:50]


class Rover:
    """The vehicle: ArduPilot-Rover-like MAVLink behaviour, physics and sensors.

    Single-threaded: the owner calls :meth:`handle` for each received message,
    :meth:`advance` to move simulated time, :meth:`service` for periodic work. ``wall``
    arguments are monotonic wall-clock seconds (GCS failsafe and idle telemetry run on
    the wall clock); ``rng_seed`` seeds one :class:`numpy.random.SeedSequence` whose
    children feed the motion noise, the goniometer and the camera separately, so
    stationary bearings never shift the motion noise.
    """

    def __init__(self, scenario: Scenario, *, vehicle: int = 1, seed: int | None = None,
                 params: dict[str, float] | None = None, camera: Any = None) -> None:
        if isinstance(vehicle, bool) or not isinstance(vehicle, int) or not 1 <= vehicle <= 255:
            raise InputError(f"vehicle must be a MAVLink system id in 1..255, got {vehicle!r}")
        self.scenario = scenario
        self.vehicle = vehicle
        self.seed_sequence = np.random.SeedSequence(seed)
        self._motion_rng, gonio_rng, camera_rng = noise_streams(self.seed_sequence)
        self.goniometer = Goniometer(scenario.source, scenario.sensor_frame, gonio_rng)
        self.camera: CameraSensor | None = None
        if camera is not None:
            self.camera = CameraSensor(scenario.source, scenario.sensor_frame, camera_rng,
                                       model=None if camera is True else camera)
        self.params = ParamTable(default_params(scenario, vehicle))
        for name, value in (params or {}).items():
            try:
                self.params.set(name, value)
            except InputError as exc:
                raise ConfigError(str(exc)) from exc
        # encoder used only to build message objects; transports pack them with their own seq
        self._mav = M.MAVLink(None, srcSystem=vehicle, srcComponent=M.MAV_COMP_ID_AUTOPILOT1)
        self.transports: list[Transport] = []
        self.bearing_sinks: list[Callable[[BearingReading], None]] = []
        self.camera_sinks: list[Callable[[BearingReading, bytes], None]] = []
        self.truth_sinks: list[Callable[[bytes], None]] = []
        self.sink_errors = 0
        self.rejected_sysid = 0

        self.time_us = 0
        self.boot_us = 0     # sim time of the last (re)boot: time_boot_ms counts from here
        self.reboots = 0
        self.mode = int(self.params["INITIAL_MODE"]) if int(self.params["INITIAL_MODE"]) in MODES else MANUAL
        self.armed = False
        self.home = scenario.start_array.copy()
        self.belief = scenario.start_array.copy()
        self.belief_heading = wrap_angle(scenario.start_heading)
        self.true_pos = scenario.start_array.copy()
        self.true_heading = wrap_angle(scenario.start_heading)
        self.velocity = np.zeros(2)
        self.leg: Leg | None = None
        self.legs_started = 0
        self.legs_completed = 0
        self.speed_override: float | None = None  # MAV_CMD_DO_CHANGE_SPEED, m/s
        self.gcs_last_seen: float | None = None  # wall s
        self.failsafe_triggered = False
        # streams: message name -> interval us (0 = off); last emission (sim us, wall s)
        self.intervals: dict[str, int] = {}
        self._reset_streams()
        self._last_emit: dict[str, tuple[int, float]] = {}
        self._last_stationary_bearing: tuple[int, float] | None = None
        self._pending_text: list[tuple[int, str]] = []

    # --- outputs -----------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        for t in list(self.transports):
            try:
                t.send(msg)
            except (OSError, TransportError) as exc:
                logger.warning("transport %r failed to send %s: %s", t, msg.get_type(), exc)

    def text(self, severity: int, text: str) -> None:
        """STATUSTEXT (MAV_SEVERITY_*), at most 50 characters as ArduPilot sends them."""
        logger.info("STATUSTEXT %d: %s", severity, text)
        self._send(self._mav.statustext_encode(severity, _encode_text(text)))

    def _truth(self, event: str, **extra: Any) -> None:
        if not self.truth_sinks:
            return
        record = {
            "vehicle": self.vehicle, "time": self.time_ms / 1000.0, "event": event, "leg": self.legs_completed,
            "x": float(self.true_pos[0]), "y": float(self.true_pos[1]), "heading": float(self.true_heading),
            "believed": [float(self.belief[0]), float(self.belief[1]), float(self.belief_heading)],
            "source": [float(v) for v in self.scenario.source], "scenario": self.scenario.name,
        }
        record.update(extra)
        payload = json.dumps(record, sort_keys=True, separators=(",", ":")).encode()
        for sink in list(self.truth_sinks):
            self._call_sink(sink, payload)

    def _call_sink(self, sink: Callable[..., None], *args: Any) -> None:
        """Sinks are user code (publishers, test queues): one failing must not stop the vehicle."""
        try:
            sink(*args)
        except Exception:  # boundary with foreign code: log with traceback, count, go on
            self.sink_errors += 1
            logger.exception("sensor/truth sink %r failed", sink)

    # --- clock -------------------------------------------------------------------------

    @property
    def time_ms(self) -> int:
        """The autopilot's boot clock (``time_boot_ms``, and the bearings' time): from 0 at
        each (re)boot; the simulation itself runs on :attr:`time_us`, which never goes back."""
        return (self.time_us - self.boot_us) // 1000

    def reboot(self, wall: float) -> None:
        """What ArduPilot does on MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (param1 = 1): the
        vehicle stops where it is, the boot clock restarts from 0, and it comes back
        disarmed in INITIAL_MODE with its stream rates from the parameters (GCS-set message
        intervals are gone). The local frame keeps its origin (the SITL's EKF origin is the
        fixed home, as with a GPS origin that is the same after the reboot)."""
        self.text(M.MAV_SEVERITY_INFO, "Rebooting")
        self._stop(report=False)
        self.armed = False
        self.speed_override = None
        self.failsafe_triggered = False
        self.gcs_last_seen = None
        self.boot_us = self.time_us
        self.reboots += 1
        mode = int(self.params["INITIAL_MODE"])
        self.mode = mode if mode in MODES else MANUAL
        self._reset_streams()
        self._last_emit = {}
        self._last_stationary_bearing = None
        self._truth("reboot")
        self.start(wall)

    @property
    def busy(self) -> bool:
        """True while a leg is being driven (lockstep advances time only then)."""
        return self.leg is not None and self.armed

    def state(self) -> RoverState:
        return RoverState(time=self.time_ms / 1000.0, mode=self.mode, mode_name=MODES.get(self.mode, str(self.mode)),
                          armed=self.armed, failsafe=self.failsafe_triggered, moving=self.busy,
                          believed=(float(self.belief[0]), float(self.belief[1]), float(self.belief_heading)),
                          true=(float(self.true_pos[0]), float(self.true_pos[1]), float(self.true_heading)),
                          legs_completed=self.legs_completed)

    def start(self, wall: float) -> None:
        """Announce the vehicle (banner, first heartbeat, initial truth)."""
        self.text(M.MAV_SEVERITY_INFO, "ArduRover V4.5.7 (robustloc SITL)")
        self.text(M.MAV_SEVERITY_INFO, f"scenario {self.scenario.name}")
        self._truth("start")
        self.service(wall)

    def advance(self, dt_us: int, wall: float) -> None:
        """Move simulated time forward by ``dt_us`` (us); drive the current leg."""
        if dt_us < 0:
            raise InputError(f"time cannot go backwards (dt_us={dt_us})")
        self.time_us += int(dt_us)
        leg = self.leg
        if leg is None or not self.armed:
            return
        elapsed = self.time_us - leg.start_us
        if elapsed >= leg.duration_us:
            self._arrive(wall)
            return
        f = elapsed / leg.duration_us
        self.belief = leg.belief_start + f * (leg.belief_end - leg.belief_start)
        self.true_pos = leg.true_start + f * (leg.true_end - leg.true_start)

    def service(self, wall: float) -> None:
        """Periodic work: failsafe, stationary bearings, telemetry streams."""
        self._failsafe_check(wall)
        rate = self.params["SIM_BRG_RATE"]
        if rate > 0 and self.leg is None:
            interval_us = int(1e6 / rate)
            last = self._last_stationary_bearing
            if last is None or self._due(last, interval_us, wall):
                self._last_stationary_bearing = (self.time_us, wall)
                self._send_position()
                self._take_bearing("stationary")
        for name, interval in self.intervals.items():
            if interval <= 0:
                continue
            last = self._last_emit.get(name)
            wall_only = name == "HEARTBEAT"
            if last is None or self._due(last, interval, wall, wall_only=wall_only):
                self._last_emit[name] = (self.time_us, wall)
                msg = self._build(name)
                if msg is not None:
                    self._send(msg)

    def _due(self, last: tuple[int, float], interval_us: int, wall: float, wall_only: bool = False) -> bool:
        last_sim, last_wall = last
        if (wall - last_wall) * 1e6 >= interval_us:
            return True
        return not wall_only and self.time_us - last_sim >= interval_us

    def next_wall_deadline(self, wall: float) -> float:
        """Wall time (s) by which :meth:`service` should run again."""
        deadlines = [wall + 0.1]  # failsafe checked at 10 Hz, like Rover
        for name, interval in self.intervals.items():
            if interval > 0 and name in self._last_emit:
                deadlines.append(self._last_emit[name][1] + interval / 1e6)
        rate = self.params["SIM_BRG_RATE"]
        if rate > 0 and self._last_stationary_bearing is not None:
            deadlines.append(self._last_stationary_bearing[1] + 1.0 / rate)
        return min(deadlines)

    # --- telemetry ---------------------------------------------------------------------

    def _base_mode(self) -> int:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in _MANUAL_MODES:
            base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if self.mode == STEERING:
                base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif self.mode in _GUIDED_FLAG_MODES:
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return base

    def _system_status(self) -> int:
        if self.failsafe_triggered:
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY

    def _build(self, name: str) -> Any:
        mav, t = self._mav, self.time_ms
        if name == "HEARTBEAT":
            return mav.heartbeat_encode(M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA, self._base_mode(),
                                        self.mode, self._system_status())
        if name == "LOCAL_POSITION_NED":
            return mav.local_position_ned_encode(t, float(self.belief[0]), float(self.belief[1]), 0.0,
                                                 float(self.velocity[0]), float(self.velocity[1]), 0.0)
        if name == "ATTITUDE":
            return mav.attitude_encode(t, 0.0, 0.0, float(self.belief_heading), 0.0, 0.0, 0.0)
        if name == "GLOBAL_POSITION_INT":
            lat, lon = self._latlon(self.belief)
            hdg = int(round(math.degrees(self.belief_heading) * 100)) % 36000
            return mav.global_position_int_encode(t, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                  int(ORIGIN_ALT_M * 1000), 0, int(round(self.velocity[0] * 100)),
                                                  int(round(self.velocity[1] * 100)), 0, hdg)
        if name == "SYS_STATUS":
            sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_GPS
                       | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS)
            # no fence: not present nor enabled, but healthy (no breach), as ArduPilot reports it
            return mav.sys_status_encode(sensors, sensors, sensors | M.MAV_SYS_STATUS_GEOFENCE, 100, 12600, -1, -1,
                                         0, 0, 0, 0, 0, 0)
        if name == "SYSTEM_TIME":
            return mav.system_time_encode(0, t)
        return None

    def _latlon(self, ne: np.ndarray) -> tuple[float, float]:
        lat = ORIGIN_LAT + math.degrees(ne[0] / EARTH_RADIUS_M)
        lon = ORIGIN_LON + math.degrees(ne[1] / (EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT))))
        return lat, lon

    def _send_position(self) -> None:
        self._send(self._build("LOCAL_POSITION_NED"))
        self._send(self._build("ATTITUDE"))

    def _reset_streams(self) -> None:
        """Message intervals as at boot: HEARTBEAT 1 Hz, the rest from the SR0_ parameters."""
        self.intervals = {"HEARTBEAT": 1_000_000}
        for pname in _STREAM_PARAMS:
            self._apply_stream_param(pname)

    def _apply_stream_param(self, pname: str) -> None:
        rate = self.params[pname]
        for name in _STREAM_PARAMS[pname]:
            self.intervals[name] = int(1e6 / rate) if rate > 0 else 0

    # --- motion ------------------------------------------------------------------------

    def _speed(self, kind: str) -> float:
        cruise = self.params["CRUISE_SPEED"]
        wp = self.params["WP_SPEED"] or cruise
        if self.speed_override is not None:
            wp = self.speed_override
        if kind == "rtl":
            return self.params["RTL_SPEED"] or wp
        return wp

    def _start_leg(self, target: np.ndarray, kind: str) -> None:
        """Drive from the believed position to ``target`` (believed frame); noise drawn now."""
        self._stop(report=False)
        d = target - self.belief
        length = float(math.hypot(d[0], d[1]))
        heading = float(math.atan2(d[1], d[0])) if length > 0 else self.belief_heading
        noise = MotionNoise(self.params["SIM_STEP_ERR"], math.radians(self.params["SIM_HDG_ERR"]))
        true_len, true_heading = noise.sample(self._motion_rng, heading, length)  # always two draws
        true_end = self.true_pos + true_len * np.array([math.cos(true_heading), math.sin(true_heading)])
        speed = self._speed(kind)
        duration_us = int(round(length / speed * 1e6)) if speed > 0 else 0
        self.legs_started += 1
        self.leg = Leg(belief_start=self.belief.copy(), belief_end=np.array(target, dtype=float),
                       true_start=self.true_pos.copy(), true_end=true_end, belief_heading=wrap_angle(heading),
                       true_heading=wrap_angle(true_heading), start_us=self.time_us, duration_us=duration_us,
                       kind=kind, index=self.legs_started)
        if length > 0:
            self.belief_heading = wrap_angle(heading)
            self.true_heading = wrap_angle(true_heading)
            self.velocity = d / length * speed if speed > 0 else np.zeros(2)
        logger.debug("leg %d: %s -> %s, %.4f m, %.3f s", self.legs_started, self.belief, target, length,
                     duration_us / 1e6)

    def _stop(self, report: bool = True) -> None:
        """Stop where we are (HOLD, disarm, new leg): the leg is cut at the current point."""
        if self.leg is not None and report:
            self._truth("stopped")
        self.leg = None
        self.velocity = np.zeros(2)

    def _arrive(self, wall: float) -> None:
        leg = self.leg
        assert leg is not None  # internal invariant, only called with a leg
        # the arrival time is the tick at which the leg's duration elapsed (a whole ms)
        self.belief = leg.belief_end.copy()
        self.true_pos = leg.true_end.copy()
        self.belief_heading = leg.belief_heading
        self.true_heading = leg.true_heading
        self.velocity = np.zeros(2)
        self.leg = None
        self.legs_completed += 1
        self._last_stationary_bearing = (self.time_us, wall)
        # pose first, then the bearing taken at that pose, with the same timestamp
        self._send_position()
        self._last_emit["LOCAL_POSITION_NED"] = (self.time_us, wall)
        self._take_bearing("arrival")
        self.text(M.MAV_SEVERITY_INFO, "Reached destination")
        self._send(self._mav.mission_item_reached_encode(0))

    def bearing_noise(self) -> BearingNoise:
        """The goniometer's error model from the SIM_BRG_* parameters."""
        kind = BEARING_NOISE_KINDS[int(self.params["SIM_BRG_DIST"])]
        return BearingNoise(kind, uniform_std(math.radians(self.params["SIM_BRG_ERR"])),
                            float(self.params["SIM_BRG_DOF"]), float(self.params["SIM_BRG_OUTL"]))

    def _take_bearing(self, event: str) -> None:
        noise = self.bearing_noise()
        reading = self.goniometer.measure(self.vehicle, self.time_ms / 1000.0, self.true_pos, self.true_heading, noise)
        for sink in list(self.bearing_sinks):
            self._call_sink(sink, reading)
        extra: dict[str, Any] = {"bearing": {"measured": reading.azimuth, "true": reading.true_azimuth,
                                             "frame": reading.frame, "seq": reading.seq}}
        if self.camera is not None and self.camera_sinks:
            try:
                shot, payload = self.camera.capture(self.vehicle, self.time_ms / 1000.0, self.true_pos,
                                                    self.true_heading, noise, reported_heading=self.belief_heading)
            except Exception:  # the renderer is foreign code: a failed frame must not stop the vehicle
                self.sink_errors += 1
                logger.exception("camera frame failed")
            else:
                for sink in list(self.camera_sinks):
                    self._call_sink(sink, shot, payload)
                extra["camera"] = {"shown": shot.azimuth, "true": shot.true_azimuth, "seq": shot.seq}
        self._truth(event, **extra)

    # --- modes, arming, failsafe --------------------------------------------------------

    def set_mode(self, mode: int, reason: str = "GCS") -> bool:
        """Enter ``mode`` (ArduPilot Rover number); False (and a STATUSTEXT) if refused."""
        if mode not in MODES:
            self.text(M.MAV_SEVERITY_WARNING, f"No such mode {mode}")
            return False
        if mode == self.mode:
            return True
        name = MODES[mode]
        if mode == AUTO:
            self.text(M.MAV_SEVERITY_NOTICE, "No Mission. Can't set AUTO.")
            return False
        if mode not in (MANUAL, ACRO, STEERING, HOLD, LOITER, RTL, SMART_RTL, GUIDED):
            self.text(M.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: unavailable in SITL")
            return False
        self._stop()
        self.mode = mode
        if mode in (RTL, SMART_RTL):  # SMART_RTL has no recorded path here: straight home like RTL
            self._start_leg(self.home.copy(), "rtl")
        self.text(M.MAV_SEVERITY_INFO, f"Mode {name}" + ("" if reason == "GCS" else f" ({reason})"))
        self._send(self._build("HEARTBEAT"))
        return True

    def arm(self, armed: bool) -> bool:
        if armed == self.armed:
            return True
        if armed:
            if self.mode == INITIALISING:
                self.text(M.MAV_SEVERITY_CRITICAL, "Arm: Initialising")
                return False
            self.armed = True
            self.text(M.MAV_SEVERITY_INFO, "Throttle armed")
            # the first look before moving: a bearing at the pose where the vehicle arms
            self._send_position()
            self._take_bearing("armed")
        else:
            self._stop()
            self.armed = False
            self.text(M.MAV_SEVERITY_INFO, "Throttle disarmed")
        self._send(self._build("HEARTBEAT"))
        return True

    def _failsafe_check(self, wall: float) -> None:
        """Rover GCS failsafe: no heartbeat from SYSID_MYGCS for FS_TIMEOUT s -> FS_ACTION.

        As in Rover/failsafe.cpp it never triggers before a GCS has been seen, nor in
        HOLD or RTL; it clears (STATUSTEXT) when the heartbeat returns, the mode stays.
        """
        if int(self.params["FS_GCS_ENABLE"]) == 0 or self.gcs_last_seen is None:
            lost = False
        else:
            lost = wall - self.gcs_last_seen >= self.params["FS_TIMEOUT"]
        if self.failsafe_triggered and not lost:
            self.failsafe_triggered = False
            self.text(M.MAV_SEVERITY_INFO, "GCS Failsafe Cleared")
            return
        if lost and not self.failsafe_triggered and self.mode not in (HOLD, RTL):
            self.failsafe_triggered = True
            self.text(M.MAV_SEVERITY_WARNING, "GCS Failsafe")
            action = int(self.params["FS_ACTION"])
            if action == FS_NONE:
                return
            if action == FS_SMARTRTL and self.set_mode(SMART_RTL, "failsafe"):
                return
            if action in (FS_RTL, FS_SMARTRTL) and self.set_mode(RTL, "failsafe"):
                return
            if action == FS_SMARTRTL_HOLD and self.set_mode(SMART_RTL, "failsafe"):
                return
            self.set_mode(HOLD, "failsafe")

    # --- input -------------------------------------------------------------------------

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.vehicle) and tc in (0, M.MAV_COMP_ID_AUTOPILOT1)

    def handle(self, msg: Any, wall: float) -> None:
        """Process one received MAVLink message (pymavlink object); never raises on bad content."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        if msg.get_srcSystem() == self.vehicle and mtype == "HEARTBEAT":
            return  # our own echo
        handler = getattr(self, "_on_" + mtype.lower(), None)
        if handler is None:
            return
        if mtype != "HEARTBEAT" and not self._for_me(msg):
            return
        if (int(self.params["SYSID_ENFORCE"]) and mtype not in ("HEARTBEAT", "RADIO", "RADIO_STATUS")
                and msg.get_srcSystem() != int(self.params["SYSID_MYGCS"])):
            self.rejected_sysid += 1   # as ArduPilot's accept_packet: silently dropped
            return
        try:
            handler(msg, wall)
        except (ValueError, TypeError, OverflowError, struct.error) as exc:
            # a message pymavlink decoded but whose content we cannot use: drop it, keep flying
            logger.warning("dropped %s from %d/%d: %s", mtype, msg.get_srcSystem(), msg.get_srcComponent(), exc)

    def _on_heartbeat(self, msg: Any, wall: float) -> None:
        if msg.get_srcSystem() == int(self.params["SYSID_MYGCS"]):
            self.gcs_last_seen = wall
            self._failsafe_check(wall)

    def _ack(self, msg: Any, command: int, result: int) -> None:
        self._send(self._mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_command_long(self, msg: Any, wall: float) -> None:
        self._command(msg, wall, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                                               msg.param6, msg.param7])

    def _on_command_int(self, msg: Any, wall: float) -> None:
        self._command(msg, wall, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x),
                                               float(msg.y), msg.z])

    def _command(self, msg: Any, wall: float, command: int, p: list[float]) -> None:
        result = M.MAV_RESULT_UNSUPPORTED
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                result = M.MAV_RESULT_ACCEPTED if self.arm(True) else M.MAV_RESULT_FAILED
            elif p[0] == 0.0:
                result = M.MAV_RESULT_ACCEPTED if self.arm(False) else M.MAV_RESULT_FAILED
            else:
                result = M.MAV_RESULT_UNSUPPORTED
        elif command == M.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])) or not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = M.MAV_RESULT_UNSUPPORTED
            else:
                result = M.MAV_RESULT_ACCEPTED if self.set_mode(int(p[1])) else M.MAV_RESULT_FAILED
        elif command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = M.MAV_RESULT_ACCEPTED if self.set_mode(RTL) else M.MAV_RESULT_FAILED
        elif command == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if p[0] == 1.0:   # reboot the autopilot (0: nothing, 2: shutdown, 3: bootloader: refused)
                self._ack(msg, command, M.MAV_RESULT_ACCEPTED)
                self.reboot(wall)
                return
            result = M.MAV_RESULT_UNSUPPORTED
        elif command == M.MAV_CMD_DO_CHANGE_SPEED:
            if math.isfinite(p[1]) and 0 < p[1] <= self.params.get("CRUISE_SPEED").maximum:
                self.speed_override = float(p[1])
                result = M.MAV_RESULT_ACCEPTED
            else:
                result = M.MAV_RESULT_FAILED
        elif command in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION if command != M.MAV_CMD_REQUEST_MESSAGE else int(p[0]) \
                if math.isfinite(p[0]) else -1
            reply = self._reply_for(msg_id)
            result = M.MAV_RESULT_ACCEPTED if reply is not None else M.MAV_RESULT_FAILED
            self._ack(msg, command, result)
            if reply is not None:
                self._send(reply)
            return
        elif command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(p[0], p[1])
        elif command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = self._msg_name(p[0])
            if name in STREAMABLE:
                self._ack(msg, command, M.MAV_RESULT_ACCEPTED)
                interval = self.intervals.get(name, 0)
                self._send(self._mav.message_interval_encode(int(p[0]), interval if interval > 0 else -1))
                return
            result = M.MAV_RESULT_FAILED
        self._ack(msg, command, result)

    @staticmethod
    def _msg_name(msg_id: float) -> str | None:
        if not math.isfinite(msg_id):
            return None
        cls = M.mavlink_map.get(int(msg_id))
        return cls.msgname if cls is not None else None

    def _set_interval(self, msg_id: float, interval_us: float) -> int:
        name = self._msg_name(msg_id)
        if name not in STREAMABLE or not math.isfinite(interval_us):
            return M.MAV_RESULT_FAILED
        if interval_us == -1:
            self.intervals[name] = 0
        elif interval_us == 0:  # default rate
            self.intervals[name] = 1_000_000 if name == "HEARTBEAT" else next(
                int(1e6 / self.params[p]) if self.params[p] > 0 else 0
                for p, names in _STREAM_PARAMS.items() if name in names)
        elif interval_us > 0:
            self.intervals[name] = max(int(interval_us), 1000)
        else:
            return M.MAV_RESULT_DENIED
        return M.MAV_RESULT_ACCEPTED

    def _reply_for(self, msg_id: int) -> Any:
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                                                      [0] * 8, 0, 0, self.vehicle)
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon = self._latlon(self.home)
            return self._mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                  int(ORIGIN_ALT_M * 1000), float(self.home[0]), float(self.home[1]),
                                                  0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
        if msg_id == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            return self._mav.gps_global_origin_encode(int(ORIGIN_LAT * 1e7), int(ORIGIN_LON * 1e7),
                                                      int(ORIGIN_ALT_M * 1000))
        name = self._msg_name(msg_id)
        if name in STREAMABLE:
            return self._build(name)
        return None

    def _on_set_mode(self, msg: Any, wall: float) -> None:
        # legacy SET_MODE: no ack message exists for it; the heartbeat shows the result
        if msg.target_system not in (0, self.vehicle) or not msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return
        self.set_mode(int(msg.custom_mode))

    def _on_request_data_stream(self, msg: Any, wall: float) -> None:
        pnames = list(_DATA_STREAMS.values()) if msg.req_stream_id == M.MAV_DATA_STREAM_ALL else \
            [_DATA_STREAMS[msg.req_stream_id]] if msg.req_stream_id in _DATA_STREAMS else []
        rate = msg.req_message_rate if msg.start_stop else 0
        for pname in pnames:
            try:
                self.params.set(pname, rate)
            except InputError:
                continue
            self._apply_stream_param(pname)

    # parameters

    def _param_value(self, p: Param) -> Any:
        return self._mav.param_value_encode(p.name.encode("ascii"), float(p.value), p.type, len(self.params),
                                            self.params.index(p.name))

    def _on_param_request_list(self, msg: Any, wall: float) -> None:
        for i in range(len(self.params)):
            self._send(self._param_value(self.params.at(i)))

    def _on_param_request_read(self, msg: Any, wall: float) -> None:
        p = self.params.at(msg.param_index) if msg.param_index >= 0 else self.params.get(_param_name(msg.param_id))
        if p is None:
            self.text(M.MAV_SEVERITY_WARNING, f"Unknown parameter {_param_name(msg.param_id) or msg.param_index}")
            return
        self._send(self._param_value(p))

    def _on_param_set(self, msg: Any, wall: float) -> None:
        name = _param_name(msg.param_id)
        p = self.params.get(name)
        if p is None:
            self.text(M.MAV_SEVERITY_WARNING, f"Unknown parameter {name}")
            return
        try:
            self.params.set(name, msg.param_value)
        except InputError as exc:
            self.text(M.MAV_SEVERITY_WARNING, f"Param {name} rejected")
            logger.warning("%s", exc)
        if name in _STREAM_PARAMS:
            self._apply_stream_param(name)
        self._send(self._param_value(p))  # new value, or the unchanged one when refused

    # guided targets

    def _on_set_position_target_local_ned(self, msg: Any, wall: float) -> None:
        if self.mode != GUIDED:
            self.text(M.MAV_SEVERITY_WARNING, "Target ignored: not in GUIDED")
            return
        if not self.armed:
            self.text(M.MAV_SEVERITY_WARNING, "Target ignored: disarmed")
            return
        if msg.coordinate_frame not in _SUPPORTED_FRAMES:
            self.text(M.MAV_SEVERITY_WARNING, f"Target frame {msg.coordinate_frame} unsupported")
            return
        mask = msg.type_mask
        if mask & (_IGNORE_X | _IGNORE_Y) or (mask & _MUST_IGNORE) != _MUST_IGNORE:
            self.text(M.MAV_SEVERITY_WARNING, f"Target type_mask {mask} unsupported, use {POSITION_ONLY_MASK}")
            return
        x, y = float(msg.x), float(msg.y)
        if not (math.isfinite(x) and math.isfinite(y)):
            self.text(M.MAV_SEVERITY_WARNING, "Target rejected: not finite")
            return
        if max(abs(x), abs(y)) > MAX_TARGET_M:  # ArduPilot refuses targets outside valid lat/lng
            self.text(M.MAV_SEVERITY_WARNING, "Target rejected: out of range")
            return
        frame = msg.coordinate_frame
        if frame == M.MAV_FRAME_LOCAL_NED:
            target = np.array([x, y])
        elif frame == M.MAV_FRAME_LOCAL_OFFSET_NED:
            target = self.belief + np.array([x, y])
        else:  # body frames: rotate by the believed yaw
            c, s = math.cos(self.belief_heading), math.sin(self.belief_heading)
            target = self.belief + np.array([c * x - s * y, s * x + c * y])
        self._start_leg(target, "guided")
        if self.leg is not None and self.leg.duration_us == 0:
            self._arrive(wall)

    def _on_mission_request_list(self, msg: Any, wall: float) -> None:
        self._send(self._mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                  getattr(msg, "mission_type", 0)))

    def _on_file_transfer_protocol(self, msg: Any, wall: float) -> None:
        """MAVLink FTP is not offered: NAK every request (FileNotFound for opens) so
        clients such as MAVProxy fall back to the parameter protocol at once."""
        payload = bytes(msg.payload)
        seq, session, opcode = struct.unpack_from("<HBB", payload)
        if opcode in (_FTP_TERMINATE, _FTP_RESET):
            reply_op, err = _FTP_ACK, None
        else:
            reply_op, err = _FTP_NAK, _FTP_ERR_NOT_FOUND if opcode in _FTP_OPENS else _FTP_ERR_UNKNOWN
        body = struct.pack("<HBBBBBBI", (seq + 1) % 65536, session, reply_op, 0 if err is None else 1, opcode, 0, 0, 0)
        body += bytes([err]) if err is not None else b""
        self._send(self._mav.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                           list(body.ljust(251, b"\0"))))

    def _on_timesync(self, msg: Any, wall: float) -> None:
        if msg.tc1 == 0:
            self._send(self._mav.timesync_encode(time.monotonic_ns(), msg.ts1))


def _param_name(param_id: Any) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return str(param_id).split("\x00", 1)[0]


# --- transports ----------------------------------------------------------------------------

Inbox = Callable[[Any], None]


class MavutilTransport:
    """A pymavlink ``mavutil`` connection (``udpout:``, ``udpin:``, ``tcp:``, ``tcpin:`` ...).

    Frames are MAVLink 2 (ardupilotmega dialect) from ``source_system``/component 1. A
    reader thread hands every parsed message to ``deliver``.
    """

    def __init__(self, device: str, source_system: int, deliver: Inbox) -> None:
        from pymavlink import mavutil

        try:
            conn = mavutil.mavlink_connection(device, source_system=source_system,
                                              source_component=M.MAV_COMP_ID_AUTOPILOT1, autoreconnect=True)
        except (OSError, ValueError) as exc:
            raise TransportError(f"cannot open MAVLink connection {device!r}: {exc}") from exc
        # MAVLink 2 on this connection only, without flipping mavutil's process-wide dialect
        conn.mav = M.MAVLink(conn, srcSystem=source_system, srcComponent=M.MAV_COMP_ID_AUTOPILOT1)
        conn.mav.robust_parsing = True
        conn.WIRE_PROTOCOL_VERSION = "2.0"
        conn.first_byte = False
        self.device = device
        self.conn = conn
        self._deliver = deliver
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._read, name=f"sim-mavutil-{device}", daemon=True)
        self._thread.start()

    def __repr__(self) -> str:
        return f"MavutilTransport({self.device!r})"

    def _read(self) -> None:
        while not self._closed.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError) as exc:
                if self._closed.is_set():
                    return
                logger.debug("%s: receive error %s", self.device, exc)
                time.sleep(0.05)
                continue
            if msg is not None and msg.get_type() != "BAD_DATA":
                self._deliver(msg)

    def send(self, msg: Any) -> None:
        if self._closed.is_set():
            return
        with self._lock:
            self.conn.mav.send(msg)

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=1.0)
        with self._lock:
            try:
                self.conn.close()
            except OSError as exc:
                logger.debug("close %s: %s", self.device, exc)


class ZenohTransport:
    """MAVLink over Zenoh through :class:`robustloc.bridges.mavlink_link.MavlinkLink` (vehicle side)."""

    def __init__(self, session: Any, vehicle: int, deliver: Inbox, *, prefix: str = "robustloc",
                 signing: Any = None) -> None:
        from robustloc.bridges.mavlink_link import MavlinkLink

        self.link = MavlinkLink(session, vehicle, side="vehicle", prefix=prefix, source_system=vehicle,
                                source_component=M.MAV_COMP_ID_AUTOPILOT1, signing=signing)
        self.link.add_callback(deliver)

    def __repr__(self) -> str:
        return "ZenohTransport()"

    def send(self, msg: Any) -> None:
        self.link.send(msg)

    def close(self) -> None:
        self.link.close()


# --- the runner ------------------------------------------------------------------------------

LOCKSTEP_TICK_US = 20_000  # 50 Hz physics, like a Rover main loop tick
BEARING_CACHE = 1024       # bearings kept for late or recovering subscribers (Zenoh advanced pub)


@dataclass(frozen=True)
class SitlConfig:
    """How to run the SITL: clock, identity and outputs."""

    vehicle: int = 1
    seed: int | None = None
    lockstep: bool = True
    tick_us: int = LOCKSTEP_TICK_US
    udp: tuple[str, ...] = ()
    prefix: str = "robustloc"
    camera: bool = False
    goniometer: bool = True     # publish goniometer bearings (off: the camera + vision bridge give them)
    params: tuple[tuple[str, float], ...] = field(default_factory=tuple)


class SitlVehicle:
    """A :class:`Rover` running in a thread with its transports; a context manager.

    ``session``: an open zenoh.Session (optional): MAVLink over Zenoh, bearings on
    ``<prefix>/<vehicle>/bearing``, camera frames on ``<prefix>/<vehicle>/camera``,
    truth on ``<prefix>/sim/truth``; ``signing``: a
    :class:`robustloc.bridges.signing.SigningConfig` for the Zenoh MAVLink link (the
    link then drops unsigned or badly signed frames). ``config.udp``: mavutil device
    strings (unsigned).
    Extra in-process sinks (tests) can be added before :meth:`start`.
    """

    def __init__(self, scenario: Scenario, config: SitlConfig = SitlConfig(), *, session: Any = None,
                 transports: Iterable[Transport] = (), signing: Any = None) -> None:
        if config.tick_us <= 0 or config.tick_us % 1000:
            raise ConfigError(f"tick_us must be a positive whole number of ms, got {config.tick_us}")
        self.scenario = scenario
        self.config = config
        self.session = session
        self.signing = signing
        self.rover = Rover(scenario, vehicle=config.vehicle, seed=config.seed, params=dict(config.params),
                           camera=True if config.camera else None)
        self._inbox: queue.Queue = queue.Queue()
        self._extra_transports = list(transports)
        self._owned: list[Any] = []  # closed on stop
        self._publishers: list[Any] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    # sinks for in-process users (call before start)
    def add_truth_sink(self, sink: Callable[[bytes], None]) -> None:
        self.rover.truth_sinks.append(sink)

    def add_bearing_sink(self, sink: Callable[[BearingReading], None]) -> None:
        self.rover.bearing_sinks.append(sink)

    def add_camera_sink(self, sink: Callable[[BearingReading, bytes], None]) -> None:
        """Frames (needs ``config.camera``): the reading the picture shows and the encoded bytes."""
        self.rover.camera_sinks.append(sink)

    def deliver(self, msg: Any) -> None:
        """Queue a received message for the rover (any thread)."""
        self._inbox.put(msg)

    def state(self) -> RoverState:
        with self._lock:
            return self.rover.state()

    @property
    def link_stats(self) -> dict[str, int]:
        """Counters of the Zenoh MAVLink link (received, bad_signature, unsigned_rejected, ...);
        empty before :meth:`start` or without a Zenoh session."""
        for t in self._owned:
            if isinstance(t, ZenohTransport):
                return t.link.stats
        return {}

    def start(self) -> "SitlVehicle":
        if self._thread is not None:
            raise InputError("SitlVehicle already started")
        try:
            self._open()
        except BaseException:
            self._close_owned()
            raise
        self._thread = threading.Thread(target=self._run, name=f"sim-rover-{self.config.vehicle}", daemon=True)
        self._thread.start()
        return self

    def _open(self) -> None:
        rover, cfg = self.rover, self.config
        for device in cfg.udp:
            t = MavutilTransport(device, cfg.vehicle, self.deliver)
            self._owned.append(t)
            rover.transports.append(t)
        rover.transports.extend(self._extra_transports)
        if self.session is not None:
            import zenoh.ext

            from robustloc.bridges import keys

            z = ZenohTransport(self.session, cfg.vehicle, self.deliver, prefix=cfg.prefix, signing=self.signing)
            self._owned.append(z)
            rover.transports.append(z)
            # cached, so a service that was down (or cut off) when a bearing was taken gets it
            # back from history on (re)connection: no measurement is lost to a restart
            bearing_pub = zenoh.ext.declare_advanced_publisher(
                self.session, keys.bearing(cfg.prefix, cfg.vehicle), cache=zenoh.ext.CacheConfig(BEARING_CACHE),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=0.5), publisher_detection=True)
            # truth is for evaluation: never dropped behind a large camera frame (BLOCK)
            truth_pub = self.session.declare_publisher(keys.sim_truth(cfg.prefix),
                                                       congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers += [bearing_pub, truth_pub]
            # liveliness token: <prefix>/liveliness/vehicle/<id> is alive while the SITL runs
            self._publishers.append(self.session.liveliness().declare_token(
                keys.liveliness_vehicle(cfg.prefix, cfg.vehicle)))
            if cfg.goniometer:
                rover.bearing_sinks.append(lambda r: bearing_pub.put(r.to_message().to_bytes()))
            rover.truth_sinks.append(truth_pub.put)
            if cfg.camera:
                camera_pub = self.session.declare_publisher(keys.camera(cfg.prefix, cfg.vehicle))
                self._publishers.append(camera_pub)
                rover.camera_sinks.append(lambda r, payload: camera_pub.put(payload))

    def _run(self) -> None:
        rover, cfg = self.rover, self.config
        t0 = time.monotonic()
        try:
            with self._lock:
                rover.start(t0)
            while not self._stop.is_set():
                wall = time.monotonic()
                with self._lock:
                    self._drain(wall)
                    if cfg.lockstep:
                        if rover.busy:
                            rover.advance(cfg.tick_us, wall)
                    else:
                        now_us = int((wall - t0) * 1000) * 1000
                        if now_us > rover.time_us:
                            rover.advance(now_us - rover.time_us, wall)
                    rover.service(wall)
                    busy = rover.busy
                    deadline = rover.next_wall_deadline(wall)
                if cfg.lockstep and busy:
                    time.sleep(0)  # as fast as the loop allows, but let the transport threads run
                    continue
                timeout = max(0.0, deadline - time.monotonic())
                if not cfg.lockstep:
                    timeout = min(timeout, cfg.tick_us / 1e6)
                try:
                    msg = self._inbox.get(timeout=timeout)
                except queue.Empty:
                    continue
                with self._lock:
                    rover.handle(msg, time.monotonic())
        except Exception as exc:  # surfaced by stop(); the thread must not die silently
            logger.exception("SITL rover loop failed")
            self._error = exc

    def _drain(self, wall: float) -> None:
        while True:
            try:
                msg = self._inbox.get_nowait()
            except queue.Empty:
                return
            self.rover.handle(msg, wall)

    def _close_owned(self) -> None:
        for obj in self._owned + self._publishers:
            try:
                obj.close() if hasattr(obj, "close") else obj.undeclare()
            except Exception as exc:  # closing is best effort, every handle gets its turn
                logger.debug("closing %r: %s", obj, exc)
        self._owned.clear()
        self._publishers.clear()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._close_owned()
        if self._error is not None:
            err, self._error = self._error, None
            raise TransportError(f"SITL rover loop failed: {err}") from err

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the loop ends (stop() from another thread); True if it ended."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def __enter__(self) -> "SitlVehicle":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
