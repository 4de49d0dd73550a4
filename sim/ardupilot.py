"""ArduPilot Rover's numbers as the SITL rover reports and accepts them on MAVLink.

Modes (Rover/mode.h), GCS failsafe actions (Rover/defines.h), the reported firmware and
capabilities, the one supported SET_POSITION_TARGET_LOCAL_NED use, the EKF origin
(ArduPilot SITL's default location, CMAC; degrees and m) and the SR0_ stream groups.
Every value is the wire value; the behaviour that uses them is in
:mod:`robustloc.sim.protocol`, the parameters in :mod:`robustloc.sim.params`.
"""

from __future__ import annotations

import enum

from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.autopilot import POSITION_ONLY_MASK, Mode  # noqa: F401  (the wire vocabulary's home)
from robustloc.bridges.geodesy import ARDUPILOT_SITL_HOME


#: mode number -> name, every Rover mode
MODES: dict[int, str] = {m.value: m.name for m in Mode}
MODE_NUMBERS = {m.name: m.value for m in Mode}
MANUAL, ACRO, STEERING, HOLD, LOITER, AUTO, RTL, SMART_RTL, GUIDED, INITIALISING = (
    Mode.MANUAL, Mode.ACRO, Mode.STEERING, Mode.HOLD, Mode.LOITER, Mode.AUTO, Mode.RTL, Mode.SMART_RTL, Mode.GUIDED,
    Mode.INITIALISING)


class FailsafeAction(enum.IntEnum):
    """FS_ACTION values: what the GCS failsafe does (Rover/defines.h FailsafeAction)."""

    NONE = 0
    RTL = 1
    HOLD = 2
    SMARTRTL = 3          # SmartRTL, else RTL
    SMARTRTL_HOLD = 4     # SmartRTL, else Hold


#: reported firmware: ArduRover 4.5.7 (major<<24 | minor<<16 | patch<<8 | FIRMWARE_VERSION_TYPE_OFFICIAL)
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | 255
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)

#: SET_POSITION_TARGET_LOCAL_NED: the only supported use is "position only" (bridges.autopilot's
#: POSITION_ONLY_MASK, 3580; 3576 with z given is taken too)
MAX_TARGET_M = 1e7  # m: |x|, |y| of a target beyond this are refused
SAME_TARGET_M = 1e-6  # m: a target this close to the current destination is the same one

#: ArduPilot SITL default location (CMAC), the EKF origin and home of GLOBAL_POSITION_INT
ORIGIN_LAT, ORIGIN_LON, ORIGIN_ALT_M = ARDUPILOT_SITL_HOME

STREAM_PARAMS = {  # SRx_ stream rate parameter -> messages (ArduPilot stream groups)
    # POSITION_TARGET_GLOBAL_INT: only while the mode has a destination (GUIDED once given one, RTL)
    "SR0_EXT_STAT": ("SYS_STATUS", "SYSTEM_TIME", "GPS_RAW_INT", "POSITION_TARGET_GLOBAL_INT"),
    "SR0_POSITION": ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"),
    "SR0_EXTRA1": ("ATTITUDE",),
}
DATA_STREAMS = {  # REQUEST_DATA_STREAM stream id -> SRx_ parameter
    M.MAV_DATA_STREAM_EXTENDED_STATUS: "SR0_EXT_STAT",
    M.MAV_DATA_STREAM_POSITION: "SR0_POSITION",
    M.MAV_DATA_STREAM_EXTRA1: "SR0_EXTRA1",
}
#: messages in no stream group, sent on request, that a GCS may also stream by their interval
#: (QGroundControl asks HOME_POSITION's on connect): GCS_Common.cpp maps them to MSG_HOME and
#: MSG_ORIGIN as any other; off until set, with no default rate to reset to
ON_REQUEST = ("HOME_POSITION", "GPS_GLOBAL_ORIGIN")
#: messages whose interval a GCS may set or query
STREAMABLE = ("HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "GPS_RAW_INT", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
              "ATTITUDE", "POSITION_TARGET_GLOBAL_INT") + ON_REQUEST
#: POSITION_TARGET_GLOBAL_INT type_mask as Rover sends it: position only (velocity,
#: acceleration, yaw and yaw rate ignored, and the top four bits set)
TARGET_REPORT_MASK = 8 | 16 | 32 | 64 | 128 | 256 | 1024 | 2048 | 0xF000
