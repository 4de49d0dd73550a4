"""Typed autopilot commands and telemetry, to and from pymavlink in one place (ArduPilot Rover).

The service speaks to a vehicle in these types; :func:`encode` turns a command into the
pymavlink message an ArduPilot Rover (or the SITL rover) obeys, and :func:`decode` turns
the messages the service reads into telemetry values. Frames: LOCAL_NED plane, x north,
y east, m; angles rad.

Commands: :class:`SetMode` (``MAV_CMD_DO_SET_MODE`` in a COMMAND_LONG, custom mode),
:class:`Arm` (``MAV_CMD_COMPONENT_ARM_DISARM``), :class:`GoTo`
(``SET_POSITION_TARGET_LOCAL_NED``, type_mask 3580: position only), :class:`RequestMessage`
(``MAV_CMD_REQUEST_MESSAGE``), :class:`ParamRead` (``PARAM_REQUEST_READ``).
Telemetry: :class:`Heartbeat`, :class:`LocalPosition`, :class:`Attitude`,
:class:`CommandAck`, :class:`SystemTime`, :class:`StatusText`, :class:`GlobalOrigin`,
:class:`MissionAck`, :class:`MissionRequest`, and the guided target the vehicle reports,
:class:`ReportedTarget`, and :class:`ParamValue`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

class Mode(enum.IntEnum):
    """ArduPilot Rover custom modes: HEARTBEAT.custom_mode (pymavlink mode_mapping_rover)."""

    MANUAL = 0
    ACRO = 1
    STEERING = 3
    HOLD = 4
    LOITER = 5
    FOLLOW = 6
    SIMPLE = 7
    DOCK = 8
    CIRCLE = 9
    AUTO = 10
    RTL = 11
    SMART_RTL = 12
    GUIDED = 15
    INITIALISING = 16


MANUAL, HOLD, RTL, GUIDED = Mode.MANUAL, Mode.HOLD, Mode.RTL, Mode.GUIDED
#: SET_POSITION_TARGET_LOCAL_NED type_mask: position only (ignore velocity, acceleration, yaw)
POSITION_ONLY_MASK = 3580


@dataclass(frozen=True)
class SetMode:
    """Enter ArduPilot custom ``mode`` (GUIDED = 15)."""

    mode: int


@dataclass(frozen=True)
class Arm:
    """Arm (``True``) or disarm the vehicle."""

    arm: bool


@dataclass(frozen=True)
class GoTo:
    """Drive to ``(x, y)`` m, LOCAL_NED; ``time_boot_ms`` stamps the target (the vehicle's clock)."""

    x: float
    y: float
    time_boot_ms: int = 0


@dataclass(frozen=True)
class RequestMessage:
    """Ask for one message by id (``MAV_CMD_REQUEST_MESSAGE``, param1; e.g. 49,
    GPS_GLOBAL_ORIGIN): ArduPilot acks the command and sends the message once."""

    msg_id: int


@dataclass(frozen=True)
class MessageInterval:
    """Ask for message ``msg_id`` every ``interval_us`` us on this link
    (``MAV_CMD_SET_MESSAGE_INTERVAL``, ArduPilot 4.0 on): acked; it lasts until the
    autopilot reboots or a station on the link sets the message's rate again."""

    msg_id: int
    interval_us: int


@dataclass(frozen=True)
class DataStream:
    """Ask for a stream group (``MAV_DATA_STREAM_*``) at ``rate_hz`` on this link
    (REQUEST_DATA_STREAM, the message older ArduPilot takes instead of
    SET_MESSAGE_INTERVAL): never acked, it sets the link's SRn_ rate of the group."""

    stream_id: int
    rate_hz: int


@dataclass(frozen=True)
class ParamRead:
    """Ask for one parameter by name (PARAM_REQUEST_READ, param_index -1): never acked,
    ArduPilot answers with its PARAM_VALUE, or nothing for a name it does not have."""

    name: str


Command = SetMode | Arm | GoTo | RequestMessage | MessageInterval | DataStream | ParamRead
#: the commands the autopilot answers with a COMMAND_ACK (sent as COMMAND_LONG); a target
#: (SET_POSITION_TARGET) and REQUEST_DATA_STREAM are never acked
ACKED_COMMANDS = (SetMode, Arm, RequestMessage, MessageInterval)

_TARGET = M.MAVLink_set_position_target_local_ned_message
#: the attributes pymavlink's constructor gives every GoTo's message (frame, type mask,
#: zero velocity, acceleration and yaw, the unpacked header it never mutates):
#: :func:`position_target` copies them in one call
_TARGET_ATTRIBUTES = dict(vars(_TARGET(0, 0, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK,
                                       0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0)))


#: the component a vehicle's autopilot sends from and is commanded at by default: ArduPilot's
#: (fixed) and PX4's (its default ``MAV_COMP_ID``); the service's ``autopilot_component`` names another
AUTOPILOT_COMPONENT = M.MAV_COMP_ID_AUTOPILOT1


def position_target(vehicle: int, x: float, y: float, time_boot_ms: int = 0,
                    component: int = AUTOPILOT_COMPONENT) -> Any:
    """``GoTo(x, y, time_boot_ms)``'s SET_POSITION_TARGET_LOCAL_NED to ``vehicle``'s autopilot
    ``component``: the message :func:`encode` gives, attribute for attribute, without running
    pymavlink's constructor (the service sends one a step, on its loop's critical path)."""
    msg = _TARGET.__new__(_TARGET)
    attributes = msg.__dict__
    attributes.update(_TARGET_ATTRIBUTES)
    attributes["time_boot_ms"], attributes["target_system"] = int(time_boot_ms) & 0xFFFFFFFF, vehicle
    attributes["target_component"] = component
    attributes["x"], attributes["y"] = x, y
    return msg


def encode(mav: M.MAVLink, vehicle: int, cmd: Command, component: int = AUTOPILOT_COMPONENT) -> Any:
    """The pymavlink message for ``cmd`` addressed to ``vehicle``'s autopilot ``component``."""
    if isinstance(cmd, GoTo):
        return position_target(vehicle, cmd.x, cmd.y, cmd.time_boot_ms, component)
    if isinstance(cmd, SetMode):
        return mav.command_long_encode(vehicle, component, M.MAV_CMD_DO_SET_MODE, 0,
                                       M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, cmd.mode, 0, 0, 0, 0, 0)
    if isinstance(cmd, Arm):
        return mav.command_long_encode(vehicle, component, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1 if cmd.arm else 0,
                                       0, 0, 0, 0, 0, 0)
    if isinstance(cmd, RequestMessage):
        return mav.command_long_encode(vehicle, component, M.MAV_CMD_REQUEST_MESSAGE, 0, cmd.msg_id,
                                       0, 0, 0, 0, 0, 0)
    if isinstance(cmd, MessageInterval):
        return mav.command_long_encode(vehicle, component, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, cmd.msg_id,
                                       cmd.interval_us, 0, 0, 0, 0, 0)
    if isinstance(cmd, DataStream):
        return mav.request_data_stream_encode(vehicle, component, cmd.stream_id, cmd.rate_hz, 1)
    if isinstance(cmd, ParamRead):
        return mav.param_request_read_encode(vehicle, component, cmd.name.encode("ascii"), -1)
    raise TypeError(f"not an autopilot command: {cmd!r}")

#: HEARTBEAT types of what is no vehicle's autopilot, whatever component it sends from: a
#: ground station, a companion computer, a gimbal, a camera, a peripheral
NOT_AUTOPILOT_TYPES = frozenset((
    M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_TYPE_GIMBAL, M.MAV_TYPE_CAMERA, M.MAV_TYPE_ADSB,
    M.MAV_TYPE_ODID, M.MAV_TYPE_OSD, M.MAV_TYPE_SERVO, M.MAV_TYPE_BATTERY, M.MAV_TYPE_CHARGING_STATION,
    M.MAV_TYPE_FLARM, M.MAV_TYPE_IMU, M.MAV_TYPE_GPS, M.MAV_TYPE_WINCH, M.MAV_TYPE_GRIPPER,
    M.MAV_TYPE_PARACHUTE, M.MAV_TYPE_ILLUMINATOR, M.MAV_TYPE_LOG))


def says_autopilot(heartbeat: Any) -> bool:
    """A HEARTBEAT that says it is an autopilot's: its autopilot not MAV_AUTOPILOT_INVALID,
    its type not NOT_AUTOPILOT_TYPES (what it says, not who sent it)."""
    return heartbeat.autopilot != M.MAV_AUTOPILOT_INVALID and heartbeat.type not in NOT_AUTOPILOT_TYPES


def from_autopilot(msg: Any, vehicle: int, component: int = AUTOPILOT_COMPONENT) -> bool:
    """``msg`` is the autopilot's of system ``vehicle``, what the vehicle's state is taken
    from (its heartbeat's mode and arming, positions, clock, acks, reported target, origin,
    status text): from that system id and the autopilot's ``component`` (one configured
    component, never one that only claims to be an autopilot: a companion could), and a
    HEARTBEAT only if it :func:`says_autopilot`. Anything else on the vehicle's system id is
    not: a companion computer, a gimbal, a camera, a ground station given the vehicle's id,
    a second autopilot on another component."""
    if msg.get_srcSystem() != vehicle or msg.get_srcComponent() != component:
        return False
    return msg.get_type() != "HEARTBEAT" or says_autopilot(msg)


#: vehicle types whose ArduPilot firmware is Rover, whose modes :class:`Mode` numbers (a boat runs Rover)
ROVER_TYPES = frozenset((M.MAV_TYPE_GROUND_ROVER, M.MAV_TYPE_SURFACE_BOAT))


def not_rover(heartbeat: Any) -> str | None:
    """Why an autopilot's HEARTBEAT is none of an ArduPilot Rover, whose custom modes the
    service reads and commands (GUIDED = 15: on Copter 15 is AUTOTUNE, on PX4 a custom mode
    is main_mode << 16 | sub_mode << 24): its autopilot not MAV_AUTOPILOT_ARDUPILOTMEGA, or its
    type not in ROVER_TYPES; None for a Rover's. (Its base_mode is not looked at: ArduPilot
    always sets MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.)"""
    if heartbeat.autopilot != M.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return f"autopilot {heartbeat.autopilot} ({_enum_name('MAV_AUTOPILOT', heartbeat.autopilot)}), not ArduPilot"
    if heartbeat.type not in ROVER_TYPES:
        return f"type {heartbeat.type} ({_enum_name('MAV_TYPE', heartbeat.type)}), not a rover or a boat"
    return None


def mode_name(mode: int | None) -> str:
    """A Rover custom mode for a person: "RTL (11)", "mode 99" for one Rover does not have."""
    try:
        return f"{Mode(mode).name} ({int(mode)})"
    except (TypeError, ValueError):
        return f"mode {mode}"


def command_name(command: int) -> str:
    """A MAV_CMD for a person: "MAV_CMD_DO_REPOSITION (192)", "command 9999" for an unknown one;
    an ack's :data:`SET_MODE_ACK` is "SET_MODE (11)"."""
    entry = M.enums.get("MAV_CMD", {}).get(command)
    if entry is None and command == SET_MODE_ACK:
        return f"SET_MODE ({command})"
    return f"{entry.name} ({command})" if entry is not None else f"command {command}"


def _enum_name(enum: str, value: int) -> str:
    """The MAVLink name of ``value`` in ``enum`` (e.g. MAV_AUTOPILOT_PX4), or "unknown"."""
    entry = M.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else "unknown"


@dataclass(frozen=True)
class Heartbeat:
    """custom_mode (ArduPilot mode number), armed. Whether it is the vehicle's is
    :func:`from_autopilot`'s to say (other components of the vehicle send heartbeats too)."""

    custom_mode: int
    armed: bool


@dataclass(frozen=True)
class LocalPosition:
    """The vehicle's odometry belief: ``time`` s on its boot clock, ``x``, ``y`` m LOCAL_NED."""

    time: float
    x: float
    y: float


@dataclass(frozen=True)
class Attitude:
    yaw: float   # rad, from +x (north) toward +y (east)
    time: float = math.nan   # s since the autopilot's boot (time_boot_ms)


#: commands that take a vehicle somewhere or change who drives it (mode, arming, a new
#: position, mission, pause/continue, reverse, return): one of these accepted for another
#: ground station means a human took the vehicle over
TAKEOVER_COMMANDS = frozenset((
    M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_DO_SET_MODE,
    M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_DO_PAUSE_CONTINUE, M.MAV_CMD_DO_SET_REVERSE, M.MAV_CMD_MISSION_START,
    M.MAV_CMD_DO_SET_MISSION_CURRENT, M.MAV_CMD_COMPONENT_ARM_DISARM))

#: the command a COMMAND_ACK of a SET_MODE *message* names: the message's id, 11, no MAV_CMD
#: (ArduPilot's ``GCS_MAVLINK::handle_set_mode`` acks it so)
SET_MODE_ACK = M.MAVLINK_MSG_ID_SET_MODE

#: a COMMAND_ACK's command that, accepted for another ground station, means a human took the
#: vehicle over: a takeover command, or a SET_MODE message (Mission Planner's mode buttons)
TAKEOVER_ACKS = TAKEOVER_COMMANDS | {SET_MODE_ACK}


#: messages by which a ground station drives a vehicle itself: a position, a mode (RC
#: overrides that carry a value: :func:`_overrides`). Not MANUAL_CONTROL: a ground station
#: with a joystick streams it all the time, and Rover ignores sticks in GUIDED (a stick
#: mode switch shows in the heartbeat)
_TAKEOVER_MESSAGES = frozenset(("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_MODE"))


def _overrides(msg: Any) -> bool:
    """An RC_CHANNELS_OVERRIDE that sets a channel: channels 1-8 carry a value unless 0
    (release) or UINT16_MAX (ignore); 9-18 unless 0, UINT16_MAX - 1 or UINT16_MAX."""
    low = any(getattr(msg, f"chan{i}_raw", 0) not in (0, 65535) for i in range(1, 9))
    return low or any(getattr(msg, f"chan{i}_raw", 0) not in (0, 65534, 65535) for i in range(9, 19))


def takeover_by(msg: Any, vehicle: int) -> str | None:
    """What a ground station's message does to ``vehicle`` if it takes it over (a position
    target, a mode, an RC override with a value, a :data:`TAKEOVER_COMMANDS` command, a guided
    MISSION_ITEM with current = 2), else None (heartbeats, parameter and stream requests)."""
    target = getattr(msg, "target_system", getattr(msg, "target", None))
    if target not in (vehicle, 0):
        return None
    kind = msg.get_type()
    if kind in _TAKEOVER_MESSAGES or (kind == "RC_CHANNELS_OVERRIDE" and _overrides(msg)):
        return kind
    if kind in ("COMMAND_LONG", "COMMAND_INT") and msg.command in TAKEOVER_COMMANDS:
        return f"{kind} {command_name(msg.command)}"
    if kind in ("MISSION_ITEM", "MISSION_ITEM_INT") and msg.current == 2:
        return f"{kind} (guided)"
    return None


@dataclass(frozen=True)
class CommandAck:
    """``target_system``: the system whose command this answers (MAVLink 2 extension;
    0 when the vehicle did not say, as in a MAVLink 1 frame)."""

    command: int
    result: int
    target_system: int = 0

    @property
    def accepted(self) -> bool:
        return self.result == M.MAV_RESULT_ACCEPTED

    def for_other_than(self, system: int) -> bool:
        """It answers a command of a system other than ``system`` (another ground station)."""
        return _answers_other(self.target_system, system)


def _answers_other(target_system: int, system: int) -> bool:
    """A reply addressed to ``target_system`` answers a system other than ``system`` (0: to nobody in particular)."""
    return target_system not in (0, system)


@dataclass(frozen=True)
class SystemTime:
    """The vehicle's GPS clock against its boot clock: ``unix`` s (0 = no GPS time yet),
    ``boot`` s (time_boot_ms)."""

    unix: float
    boot: float


@dataclass(frozen=True)
class StatusText:
    text: str


@dataclass(frozen=True)
class GlobalOrigin:
    """The EKF origin, the geodetic point of LOCAL_NED's (0, 0, 0) (GPS_GLOBAL_ORIGIN):
    ``lat``, ``lon`` degrees WGS84, ``alt`` m AMSL."""

    lat: float
    lon: float
    alt: float


@dataclass(frozen=True)
class MissionAck:
    """MISSION_ACK: ``result`` (MAV_MISSION_RESULT), ``target_system`` (the system it
    answers), ``mission_type`` (0: the mission, which a guided waypoint belongs to; 1
    fence, 2 rally)."""

    result: int
    target_system: int
    mission_type: int = 0

    @property
    def accepted(self) -> bool:
        return self.result == M.MAV_MISSION_ACCEPTED

    def for_other_than(self, system: int) -> bool:
        """It answers a system other than ``system`` (another ground station)."""
        return _answers_other(self.target_system, system)


@dataclass(frozen=True)
class MissionRequest:
    """MISSION_REQUEST(_INT): the vehicle asks ``target_system`` for an item of a mission
    upload (a guided waypoint is never asked for, only answered with a MISSION_ACK)."""

    target_system: int


#: POSITION_TARGET_* type_mask bits that say x or y is not given
_POSITION_IGNORED = 1 | 2


@dataclass(frozen=True)
class ReportedTarget:
    """The destination the vehicle reports it is driving to: ``geodetic`` (POSITION_TARGET_
    GLOBAL_INT, what ArduPilot Rover streams in GUIDED, AUTO and RTL) ``a``, ``b`` = lat,
    lon deg; else (POSITION_TARGET_LOCAL_NED, frame LOCAL_NED) x north, y east m."""

    a: float
    b: float
    geodetic: bool


@dataclass(frozen=True)
class ParamValue:
    """PARAM_VALUE: parameter ``name`` is ``value`` (a float on the wire; ArduPilot C-casts
    its integer parameters, MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT). It names no station: the
    answer to any station's read or set looks the same."""

    name: str
    value: float


#: Rover's GCS failsafe (Rover/failsafe.cpp): FS_ACTION -> the modes it tries, in order, each
#: if the one before cannot be entered (1 RTL, 2 Hold, 3 SmartRTL or RTL, 4 SmartRTL or Hold;
#: 0 changes no mode)
FS_ACTION_MODES: dict[int, tuple[Mode, ...]] = {
    0: (), 1: (Mode.RTL, Mode.HOLD), 2: (Mode.HOLD,), 3: (Mode.SMART_RTL, Mode.RTL, Mode.HOLD),
    4: (Mode.SMART_RTL, Mode.HOLD)}
#: the parameter naming the station whose heartbeat Rover's GCS failsafe watches: SYSID_MYGCS,
#: MAV_GCS_SYSID in newer releases (a vehicle answers the one it has)
GCS_SYSID_PARAMS = ("SYSID_MYGCS", "MAV_GCS_SYSID")


Telemetry = (Heartbeat | LocalPosition | Attitude | CommandAck | SystemTime | StatusText | GlobalOrigin
             | MissionAck | MissionRequest | ReportedTarget | ParamValue)


def decode(msg: Any) -> Telemetry | None:
    """The telemetry value of a pymavlink message, or None for a type the service ignores."""
    kind = msg.get_type()
    if kind == "HEARTBEAT":
        return Heartbeat(int(msg.custom_mode), bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED))
    if kind == "LOCAL_POSITION_NED":
        return LocalPosition(msg.time_boot_ms / 1000.0, float(msg.x), float(msg.y))
    if kind == "ATTITUDE":
        return Attitude(float(msg.yaw), msg.time_boot_ms / 1000.0)
    if kind == "COMMAND_ACK":
        return CommandAck(int(msg.command), int(msg.result), int(getattr(msg, "target_system", 0) or 0))
    if kind == "SYSTEM_TIME":
        return SystemTime(msg.time_unix_usec / 1e6, msg.time_boot_ms / 1000.0)
    if kind == "GPS_GLOBAL_ORIGIN":   # degE7, degE7, mm
        return GlobalOrigin(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude / 1000.0)
    if kind == "MISSION_ACK":
        return MissionAck(int(msg.type), int(msg.target_system), int(getattr(msg, "mission_type", 0) or 0))
    if kind in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
        return MissionRequest(int(msg.target_system))
    if kind == "POSITION_TARGET_GLOBAL_INT" and not msg.type_mask & _POSITION_IGNORED:
        return ReportedTarget(msg.lat_int * 1e-7, msg.lon_int * 1e-7, True)
    if kind == "POSITION_TARGET_LOCAL_NED" and not msg.type_mask & _POSITION_IGNORED \
            and msg.coordinate_frame == M.MAV_FRAME_LOCAL_NED:
        return ReportedTarget(float(msg.x), float(msg.y), False)
    if kind == "PARAM_VALUE":
        name = msg.param_id if isinstance(msg.param_id, str) else bytes(msg.param_id).decode("ascii", "replace")
        return ParamValue(name.split("\x00", 1)[0], float(msg.param_value))
    if kind == "STATUSTEXT":
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
        return StatusText(text.rstrip("\x00"))
    return None
