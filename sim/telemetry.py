"""The SITL rover's telemetry: how each reported message is built, and when a stream is due.

Messages report the vehicle as ArduPilot Rover does: HEARTBEAT (mode, armed, failsafe),
LOCAL_POSITION_NED (m, m/s) and ATTITUDE (yaw, rad) of the dead-reckoned belief in the
LOCAL_NED plane (x north, y east), GLOBAL_POSITION_INT (degE7, mm, cm/s, cdeg) of the
same belief about the EKF origin, SYS_STATUS, SYSTEM_TIME, POSITION_TARGET_GLOBAL_INT
(the mode's destination, while it has one), and on request
AUTOPILOT_VERSION, HOME_POSITION and GPS_GLOBAL_ORIGIN (both also once at boot, when
the EKF origin is set, as ArduPilot broadcasts them, on MAV_CMD_GET_HOME_POSITION, and
streamed at the interval a GCS sets for them); STATUSTEXT and the refusal of
MAVLink FTP. ``time_ms`` is ``time_boot_ms``.

:class:`Streams` holds the interval (us) of every streamed message and when it was last
emitted (simulated us, wall s), and takes a GCS's SET_MESSAGE_INTERVAL and
REQUEST_DATA_STREAM.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.geodesy import geodetic_to_local, local_to_geodetic
from robustloc.errors import InputError
from robustloc.sim.ardupilot import (CAPABILITIES, DATA_STREAMS, FLIGHT_SW_VERSION, ORIGIN_ALT_M,
                                     ORIGIN_LAT, ORIGIN_LON, STREAM_PARAMS, STREAMABLE, TARGET_REPORT_MASK,
                                     Mode)
from robustloc.sim.params import ParamTable

# HEARTBEAT base_mode flags by mode (as ArduPilot Rover sets them)
_MANUAL_MODES = (Mode.MANUAL, Mode.ACRO, Mode.STEERING)
_GUIDED_FLAG_MODES = (Mode.AUTO, Mode.RTL, Mode.SMART_RTL, Mode.GUIDED, Mode.LOITER, Mode.FOLLOW, Mode.SIMPLE,
                      Mode.CIRCLE)
_HEARTBEAT_US = 1_000_000  # HEARTBEAT at 1 Hz unless a GCS sets its interval
_MAX_INTERVAL_US = 60_000_000  # the longest interval ArduPilot takes (a longer one is 60 s)

# MAVLink FTP opcodes / errors (only what the refusal needs)
_FTP_TERMINATE, _FTP_RESET, _FTP_ACK, _FTP_NAK = 1, 2, 128, 129
_FTP_OPENS = (4, 6, 11)  # OpenFileRO, CreateFile, OpenFileWO
_FTP_ERR_UNKNOWN, _FTP_ERR_NOT_FOUND = 7, 10


# --- messages ------------------------------------------------------------------------------

#: the integer velocity fields' ranges: GLOBAL_POSITION_INT's vx, vy (int16 cm/s) and
#: GPS_RAW_INT's vel (uint16 cm/s, whose UINT16_MAX says "unknown")
_INT16_RANGE = (-(2**15), 2**15 - 1)
_GPS_VEL_RANGE = (0, 2**16 - 2)


def centi(value: float, bounds: tuple[int, int]) -> int:
    """``value`` x 100 rounded, saturated to an integer field's ``bounds``: a speed past the
    field (a step of kilometres the default CRUISE_SPEED drives in 0.1 s) is reported at the
    field's end, never packed out of range (struct.error ended the SITL's loop)."""
    return min(max(int(round(value * 100)), bounds[0]), bounds[1])


def base_mode(mode: Mode, armed: bool) -> int:
    """HEARTBEAT.base_mode (MAV_MODE_FLAG_*) of ``mode``."""
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if mode in _MANUAL_MODES:
        base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if mode == Mode.STEERING:
            base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED
    elif mode in _GUIDED_FLAG_MODES:
        base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
    if armed:
        base |= M.MAV_MODE_FLAG_SAFETY_ARMED
    return base


def system_status(mode: Mode, failsafe: bool) -> int:
    """HEARTBEAT.system_status (MAV_STATE_*) as Rover's ``vehicle_system_status``: CRITICAL
    while a failsafe is on, CALIBRATING while initialising, STANDBY in HOLD, else ACTIVE
    (armed or not)."""
    if failsafe:
        return M.MAV_STATE_CRITICAL
    if mode == Mode.INITIALISING:
        return M.MAV_STATE_CALIBRATING
    return M.MAV_STATE_STANDBY if mode == Mode.HOLD else M.MAV_STATE_ACTIVE


#: the EKF origin (lat deg, lon deg, alt m AMSL) unless SIM_OPOS_* say otherwise
DEFAULT_ORIGIN = (ORIGIN_LAT, ORIGIN_LON, ORIGIN_ALT_M)


def latlon(ne: np.ndarray, origin: tuple[float, float, float] = DEFAULT_ORIGIN) -> tuple[float, float]:
    """(lat, lon) in degrees of a LOCAL_NED position (m) about the EKF ``origin`` (flat earth)."""
    return local_to_geodetic(float(ne[0]), float(ne[1]), origin[0], origin[1])


def north_east(lat: float, lon: float, origin: tuple[float, float, float] = DEFAULT_ORIGIN) -> np.ndarray:
    """The LOCAL_NED position (m) of (lat, lon) degrees about the EKF ``origin``: latlon's inverse."""
    return np.array(geodetic_to_local(lat, lon, origin[0], origin[1]))


def global_origin(mav: Any, origin: tuple[float, float, float], unix_us: int = 0) -> Any:
    """GPS_GLOBAL_ORIGIN of the EKF ``origin`` (degE7, mm AMSL; time_usec the GPS clock's
    Unix time), as ArduPilot sends it once the origin is set and on request."""
    return mav.gps_global_origin_encode(int(round(origin[0] * 1e7)), int(round(origin[1] * 1e7)),
                                        int(round(origin[2] * 1000)), int(unix_us))


def build(mav: Any, name: str, *, time_ms: int, mode: Mode, armed: bool, failsafe: bool, belief: np.ndarray,
          heading: float, velocity: np.ndarray, unix_us: int = 0,
          origin: tuple[float, float, float] = DEFAULT_ORIGIN, target: np.ndarray | None = None) -> Any:
    """The streamed message ``name`` (one of STREAMABLE) of the believed pose (m, rad) and
    velocity (m/s) about the EKF ``origin``; ``unix_us``: the GPS clock's Unix time for
    SYSTEM_TIME (0 = none, as ArduPilot before a GPS fix); ``target``: the destination of
    the mode (m, LOCAL_NED; None: it has none, and POSITION_TARGET_GLOBAL_INT is not sent,
    as Rover's get_desired_location); None for another name."""
    t = time_ms
    if name == "HEARTBEAT":
        return mav.heartbeat_encode(M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode(mode, armed),
                                    int(mode), system_status(mode, failsafe))
    if name == "LOCAL_POSITION_NED":
        return mav.local_position_ned_encode(t, float(belief[0]), float(belief[1]), 0.0,
                                             float(velocity[0]), float(velocity[1]), 0.0)
    if name == "ATTITUDE":
        return mav.attitude_encode(t, 0.0, 0.0, float(heading), 0.0, 0.0, 0.0)
    if name == "GLOBAL_POSITION_INT":
        lat, lon = latlon(belief, origin)
        hdg = int(round(math.degrees(heading) * 100)) % 36000
        return mav.global_position_int_encode(t, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                              int(round(origin[2] * 1000)), 0, centi(velocity[0], _INT16_RANGE),
                                              centi(velocity[1], _INT16_RANGE), 0, hdg)
    if name == "SYS_STATUS":
        sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_GPS
                   | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS)
        # no fence: not present nor enabled, but healthy (no breach), as ArduPilot reports it
        return mav.sys_status_encode(sensors, sensors, sensors | M.MAV_SYS_STATUS_GEOFENCE, 100, 12600, -1, -1,
                                     0, 0, 0, 0, 0, 0)
    if name == "SYSTEM_TIME":
        return mav.system_time_encode(int(unix_us), t)
    if name == "POSITION_TARGET_GLOBAL_INT":
        if target is None:
            return None
        lat, lon = latlon(target, origin)
        return mav.position_target_global_int_encode(t, M.MAV_FRAME_GLOBAL, TARGET_REPORT_MASK, int(round(lat * 1e7)),
                                                     int(round(lon * 1e7)), float(origin[2]), 0, 0, 0, 0, 0, 0, 0, 0)
    if name == "GPS_RAW_INT":   # a 3D fix at the believed position, as ArduPilot's SITL GPS reports
        lat, lon = latlon(belief, origin)
        speed = float(np.hypot(velocity[0], velocity[1]))
        cog = int(round(math.degrees(heading) * 100)) % 36000
        return mav.gps_raw_int_encode(int(unix_us), M.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
                                      int(round(lon * 1e7)), int(round(origin[2] * 1000)), 121, 65535,
                                      centi(speed, _GPS_VEL_RANGE), cog, 10)
    return None


def requested(mav: Any, msg_id: int, *, vehicle: int, home: np.ndarray,
              origin: tuple[float, float, float] = DEFAULT_ORIGIN, unix_us: int = 0) -> Any:
    """A message that is not streamed, sent on request (MAV_CMD_REQUEST_MESSAGE):
    AUTOPILOT_VERSION (ArduRover's firmware number, the SITL's capabilities),
    HOME_POSITION of ``home`` (m, LOCAL_NED) or GPS_GLOBAL_ORIGIN (the EKF ``origin``);
    None for any other id."""
    if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        return mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                            vehicle)
    if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
        lat, lon = latlon(home, origin)
        return mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(origin[2] * 1000)),
                                        float(home[0]), float(home[1]), 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
    if msg_id == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
        return global_origin(mav, origin, unix_us)
    return None


def statustext(mav: Any, severity: int, text: str) -> Any:
    """STATUSTEXT (MAV_SEVERITY_*), at most 50 ASCII characters as ArduPilot sends them."""
    return mav.statustext_encode(severity, text.encode("ascii", "replace")[:50])


def ftp_refusal(mav: Any, request: Any) -> Any:
    """The answer to a FILE_TRANSFER_PROTOCOL request: MAVLink FTP is not offered, so every
    request is NAKed (FileNotFound for opens) and clients such as MAVProxy fall back to
    the parameter protocol at once; Terminate and Reset are ACKed."""
    payload = bytes(request.payload)
    seq, session, opcode = struct.unpack_from("<HBB", payload)
    if opcode in (_FTP_TERMINATE, _FTP_RESET):
        reply_op, err = _FTP_ACK, None
    else:
        reply_op, err = _FTP_NAK, _FTP_ERR_NOT_FOUND if opcode in _FTP_OPENS else _FTP_ERR_UNKNOWN
    body = struct.pack("<HBBBBBBI", (seq + 1) % 65536, session, reply_op, 0 if err is None else 1, opcode, 0, 0, 0)
    body += bytes([err]) if err is not None else b""
    return mav.file_transfer_protocol_encode(0, request.get_srcSystem(), request.get_srcComponent(),
                                             list(body.ljust(251, b"\0")))


def msg_name(msg_id: float) -> str | None:
    """The MAVLink message name of a (float) message id, or None."""
    if not math.isfinite(msg_id):
        return None
    cls = M.mavlink_map.get(int(msg_id))
    return cls.msgname if cls is not None else None


# --- schedule ------------------------------------------------------------------------------

def due(last: tuple[int, float], interval_us: int, now_us: int, wall: float, wall_only: bool = False) -> bool:
    """True when ``interval_us`` has passed since ``last`` (sim us, wall s) on the wall
    clock or, unless ``wall_only``, on the simulated clock (``now_us``)."""
    last_sim, last_wall = last
    if (wall - last_wall) * 1e6 >= interval_us:
        return True
    return not wall_only and now_us - last_sim >= interval_us


class Streams:
    """Intervals (us; 0 = off) and last emissions (sim us, wall s) of the streamed messages
    of one link (an ArduPilot channel: each has its own, GCS_MAVLINK's per ``chan``).

    As at boot after :meth:`reset`: HEARTBEAT 1 Hz, the rest from the SR0_ parameters of
    ``params`` (the SITL's one set of SRn_ rates, every link's at boot). HEARTBEAT is due on
    the wall clock only, the others on either clock, so both lockstep time and an idle rover
    keep them flowing.
    """

    def __init__(self, params: ParamTable) -> None:
        self._params = params
        self.intervals: dict[str, int] = {}
        self.last_emit: dict[str, tuple[int, float]] = {}
        #: a stream group's rate (Hz) REQUEST_DATA_STREAM gave this link, over its SR0_ parameter's
        self.group_rates: dict[str, float] = {}
        self.reset()

    def reset(self) -> None:
        """Intervals as at boot, nothing emitted yet."""
        self.intervals = {"HEARTBEAT": _HEARTBEAT_US}
        self.group_rates = {}
        for pname in STREAM_PARAMS:
            self.apply_param(pname)
        self.last_emit = {}

    def apply_param(self, pname: str) -> None:
        """Take the rate (Hz) of the SR0_ parameter ``pname`` for its messages (a PARAM_SET
        of it: every link's, as if each channel's SRn_ had been set)."""
        self.group_rates.pop(pname, None)
        self._apply_group(pname)

    def _apply_group(self, pname: str) -> None:
        for name in STREAM_PARAMS[pname]:
            self.intervals[name] = self._param_interval(pname)

    def _param_interval(self, pname: str) -> int:
        rate = self.group_rates.get(pname, self._params[pname])
        return int(1e6 / rate) if rate > 0 else 0

    def set_interval(self, msg_id: float, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL as ArduPilot's GCS_MAVLINK::set_message_interval
        takes it: param2 as an int32 us, -1 off, 0 the default rate, any other below 1 ms
        (another negative too) 1 ms, above 60 s 60 s, else whole ms; FAILED for a message
        it does not stream, and for 0 of one in no stream group (HOME_POSITION: no default
        rate, GCS_MAVLINK::get_default_interval_for_ap_message); MAV_RESULT."""
        name = msg_name(msg_id)
        if name not in STREAMABLE or not math.isfinite(interval_us):
            return M.MAV_RESULT_FAILED
        us = int(max(min(interval_us, 2**31 - 1), -(2**31)))   # (int32_t)param2
        if us == -1:
            self.intervals[name] = 0
        elif us == 0:  # default rate
            group = next((p for p, names in STREAM_PARAMS.items() if name in names), None)
            if name != "HEARTBEAT" and group is None:
                return M.MAV_RESULT_FAILED
            self.intervals[name] = _HEARTBEAT_US if group is None else self._param_interval(group)
        else:
            self.intervals[name] = 1000 if us < 1000 else min(us, _MAX_INTERVAL_US) // 1000 * 1000
        return M.MAV_RESULT_ACCEPTED

    def request_data_stream(self, stream_id: int, rate: float) -> None:
        """REQUEST_DATA_STREAM: this link's rate (Hz; 0 stops) of one stream group, or of
        all, as GCS_MAVLINK::handle_request_data_stream sets its own channel's; a rate its
        SR0_ parameter refuses leaves that group as it was. The parameter is not changed:
        it is every link's."""
        pnames = list(DATA_STREAMS.values()) if stream_id == M.MAV_DATA_STREAM_ALL else \
            [DATA_STREAMS[stream_id]] if stream_id in DATA_STREAMS else []
        for pname in pnames:
            try:
                self.group_rates[pname] = self._params.checked(pname, rate)
            except InputError:
                continue
            self._apply_group(pname)

    def emitted(self, name: str, now_us: int, wall: float) -> None:
        """``name`` went out at ``now_us`` / ``wall`` (its next one is an interval later)."""
        self.last_emit[name] = (now_us, wall)

    def due_now(self, now_us: int, wall: float) -> Iterator[str]:
        """The streamed messages due now, in stream order, each marked emitted as it is yielded."""
        for name, interval in self.intervals.items():
            if interval <= 0:
                continue
            last = self.last_emit.get(name)
            if last is None or due(last, interval, now_us, wall, wall_only=name == "HEARTBEAT"):
                self.emitted(name, now_us, wall)
                yield name

    def wall_deadlines(self) -> Iterator[float]:
        """Wall times (s) at which an emitted stream is next due."""
        for name, interval in self.intervals.items():
            if interval > 0 and name in self.last_emit:
                yield self.last_emit[name][1] + interval / 1e6
