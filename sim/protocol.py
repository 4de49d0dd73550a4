"""The SITL rover's ArduPilot behaviour: what it answers on MAVLink 2 and when.

:class:`Rover` is the vehicle as a ground station sees it: modes (:class:`Mode`; every
change goes through :meth:`Rover.set_mode`), arming, the GCS failsafe, reboot, the
command and guided-target handlers, the parameter protocol, and when telemetry goes out
(how each message is built and the stream schedule: :mod:`robustloc.sim.telemetry`).
No threads, no sockets: it consumes parsed pymavlink messages (:meth:`Rover.handle`), is
advanced by a clock (:meth:`Rover.advance`, :meth:`Rover.service`) and sends to every
transport (anything with ``send(msg)``). It *is* a
:class:`~robustloc.sim.rover.RoverMotion` and decides when that motion starts, stops and
takes bearings; telemetry carries the dead-reckoned belief, the truth goes only to the
truth sinks.

Frames: LOCAL_NED plane, x north, y east, m; headings rad from +x toward +y. Time:
``time_boot_ms`` (ms) and the bearings' time (s, a whole number of ms, so the two agree
exactly) count from the last (re)boot on the simulated clock; ``wall`` (s, monotonic)
drives heartbeats, the GCS failsafe and idle telemetry.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.autopilot import FS_ACTION_MODES
from robustloc.errors import ConfigError, InputError, TransportError
from robustloc.graphs.models import BEARING_NOISE_KINDS, BearingNoise, MotionNoise, uniform_std
from robustloc.sim import telemetry
from robustloc.sim.ardupilot import (MAX_TARGET_M, SAME_TARGET_M, MODES, ON_REQUEST, POSITION_ONLY_MASK, STREAM_PARAMS,
                                     STREAMABLE, Mode)
from robustloc.sim.mission import NAV_COMMANDS, ROVER_DO_COMMANDS, ROVER_UNSIMULATED, MissionProtocol
from robustloc.sim.params import Param, ParamTable, default_params, param_name, param_value_message
from robustloc.sim.rover import Leg, LegKind, RoverMotion
from robustloc.sim.scenarios import Scenario
from robustloc.sim.transports import Transport

logger = logging.getLogger(__name__)

#: modes the SITL can enter (the others are refused with a STATUSTEXT)
_SITL_MODES = (Mode.MANUAL, Mode.ACRO, Mode.STEERING, Mode.HOLD, Mode.LOITER, Mode.RTL, Mode.SMART_RTL, Mode.GUIDED)

# SET_POSITION_TARGET_LOCAL_NED type_mask bits and frames (POSITION_ONLY_MASK is the one use)
_IGNORE_X, _IGNORE_Y, _IGNORE_Z = 1, 2, 4
_MUST_IGNORE = 8 | 16 | 32 | 64 | 128 | 256 | 1024 | 2048
_SUPPORTED_FRAMES = (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                     M.MAV_FRAME_BODY_OFFSET_NED)
#: the frames a command's location may be in (GCS_Common.cpp
#: mavlink_coordinate_frame_to_location_alt_frame: the global ones), and the farthest altitude
#: from 0 a Location holds (AP_Common/Location.h LOCATION_ALT_MAX_M)
_LOCATION_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                    M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                    M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
LOCATION_ALT_MAX_M = 83000.0
#: s wall a reboot keeps the autopilot silent (a real one sends nothing while it boots:
#: seconds on hardware, the process restart under ArduPilot's SITL)
BOOT_SECONDS = 2.0
#: m/s, the least speed DO_CHANGE_SPEED sets (AR_WPNav's AR_WPNAV_SPEED_MIN)
MIN_SPEED = 0.05
#: DO_CHANGE_SPEED speed types Rover denies: climb, descent (SPEED_TYPE_CLIMB_SPEED, _DESCENT_SPEED, _ENUM_END)
_NO_ROVER_SPEED_TYPES = (2, 3, 4)
#: modes Rover does not arm in (Rover/mode.h: ModeRTL, ModeSmartRTL ``allows_arming`` false)
_NOT_ARMABLE = (Mode.RTL, Mode.SMART_RTL)
#: COMPONENT_ARM_DISARM param2 that skips the arming checks (GCS_Common.cpp: the magic force
#: arm value, 2989, and the force arm/disarm value, 21196)
_FORCE_ARM, _FORCE_ARM_DISARM = 2989.0, 21196.0


@dataclass(frozen=True)
class RoverState:
    """A snapshot of the rover (for tests and logs). Positions m, headings rad, time s."""

    time: float
    mode: Mode
    mode_name: str
    armed: bool
    failsafe: bool
    moving: bool
    believed: tuple[float, float, float]
    true: tuple[float, float, float]
    legs_completed: int


class Rover(RoverMotion):
    """The vehicle: ArduPilot-Rover-like MAVLink behaviour over the motion of :class:`RoverMotion`.

    Single-threaded: the owner calls :meth:`handle` for each received message,
    :meth:`advance` to move simulated time, :meth:`service` for periodic work. ``wall``
    arguments are monotonic wall-clock seconds (GCS failsafe and idle telemetry run on
    the wall clock). ``seed``, ``camera``: as :class:`RoverMotion`; ``params``: parameter
    values over :func:`default_params` (ConfigError if one is invalid).
    """

    def __init__(self, scenario: Scenario, *, vehicle: int = 1, seed: int | None = None,
                 params: dict[str, float] | None = None, camera: Any = None) -> None:
        super().__init__(scenario, vehicle=vehicle, seed=seed, camera=camera)
        self.params = ParamTable(default_params(scenario, vehicle))
        for name, value in (params or {}).items():
            try:
                self.params.set(name, value)
            except InputError as exc:
                raise ConfigError(str(exc)) from exc
        #: the MAVLink system id: SYSID_THISMAV at boot (default the vehicle's id; ``vehicle``
        #: stays the rover's Zenoh key and scenario start). A PARAM_SET of it takes effect at
        #: the next reboot, as on ArduPilot.
        self.system = int(self.params["SYSID_THISMAV"])
        # encoder used only to build message objects; transports pack them with their own seq
        #: the MAVLink component id of its autopilot: MAV_COMP_ID at start (PX4's; 1, ArduPilot's, by default)
        self.component = int(self.params["MAV_COMP_ID"])
        self._mav = M.MAVLink(None, srcSystem=self.system, srcComponent=self.component)
        self.transports: list[Transport] = []
        #: the link the message being handled came on (None: not known): its answers go there
        self._asker: Transport | None = None
        self.rejected_sysid = 0

        self.boot_us = 0     # sim time of the last (re)boot: time_boot_ms counts from here
        # Unix time (us) at sim time 0: the GPS clock SYSTEM_TIME reports (realtime: the wall's)
        self.unix_at_zero_us = int(time.time() * 1e6)
        self.reboots = 0
        #: wall s until which a reboot keeps it silent and deaf; None: running
        self.booting_until: float | None = None
        self.mode = self._initial_mode()
        self.armed = False
        self.home = self.scenario.start_array.copy()
        self.speed_override: float | None = None  # MAV_CMD_DO_CHANGE_SPEED, m/s
        self.gcs_last_seen: float | None = None  # wall s
        self.failsafe_triggered = False
        #: a mode change's HEARTBEAT is due (Rover::set_mode ``gcs().send_message(MSG_HEARTBEAT)``:
        #: a pushed message, one bit per channel, sent by the next GCS update_send, so two mode
        #: changes handled together show only the second); :meth:`service` sends it
        self.heartbeat_pushed = False
        #: each link's stream rates (telemetry.Streams), by the transport's id; made at its first use
        self._streams: dict[int, telemetry.Streams] = {}
        self.origin = telemetry.DEFAULT_ORIGIN   # the EKF origin (lat deg, lon deg, alt m), set at start
        self._last_stationary_bearing: tuple[int, float] | None = None
        #: the GUIDED destination (m, LOCAL_NED) since the last mode change; None: none given
        #: yet (Rover enters GUIDED stopped, with no destination to report)
        self.guided_target: np.ndarray | None = None
        #: the flight plan a ground station uploads (the mission protocol), flown in AUTO
        self.mission = MissionProtocol(self._mav, self._send_to, self._home_geodetic)
        #: AUTO: the plan's item being flown, and which plan it is of (MissionProtocol.changed)
        self.mission_seq, self._mission_plan = 1, 0

    # --- outputs -----------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        """To every link (ArduPilot's streams, texts and a parameter's new value go to all channels)."""
        for t in list(self.transports):
            self._send_on(t, msg)

    def _reply(self, msg: Any) -> None:
        """To the link the request being handled came on, as ArduPilot answers a command
        (COMMAND_ACK), a parameter read or list, a TIMESYNC, a message request or interval
        query, a guided waypoint and the mission protocol (GCS_Common.cpp, GCS_Param.cpp,
        MissionItemProtocol.cpp: on ``chan``); every link when that link is not known."""
        self._send_to(msg, self._asker)

    def _send_to(self, msg: Any, link: Transport | None) -> None:
        """To ``link`` only; to every link when it is None (not known)."""
        if link is None:
            self._send(msg)
        else:
            self._send_on(link, msg)

    @staticmethod
    def _send_on(t: Transport, msg: Any) -> None:
        try:
            t.send(msg)
        except (OSError, TransportError) as exc:
            logger.warning("transport %r failed to send %s: %s", t, msg.get_type(), exc)

    def text(self, severity: int, text: str) -> None:
        """STATUSTEXT (MAV_SEVERITY_*), at most 50 characters as ArduPilot sends them."""
        logger.info("STATUSTEXT %d: %s", severity, text)
        self._send(telemetry.statustext(self._mav, severity, text))

    def _truth(self, event: str, **extra: Any) -> None:
        self.publish_truth(event, self.time_ms / 1000.0, **extra)

    # --- clock -------------------------------------------------------------------------

    @property
    def time_ms(self) -> int:
        """The autopilot's boot clock (``time_boot_ms``, and the bearings' time): from 0 at
        each (re)boot; the simulation itself runs on :attr:`time_us`, which never goes back."""
        return (self.time_us - self.boot_us) // 1000

    def reboot(self, wall: float) -> None:
        """What ArduPilot does on MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (param1 = 1): the
        vehicle stops where it is, says nothing and hears nothing for BOOT_SECONDS s of the
        wall, then comes back (:meth:`start`), its boot clock from 0, disarmed in
        INITIAL_MODE with its stream rates from the parameters (GCS-set message intervals are
        gone). The local frame keeps its origin (the SITL's EKF origin is the fixed home, as
        with a GPS origin that is the same after the reboot)."""
        self.text(M.MAV_SEVERITY_INFO, "Rebooting")
        self._stop(report=False)
        self.armed = False
        self.speed_override = None
        self.failsafe_triggered = False
        self.heartbeat_pushed = False
        self.gcs_last_seen = None
        self.boot_us = self.time_us
        self.reboots += 1
        self.system = int(self.params["SYSID_THISMAV"])
        self._mav.srcSystem = self.system
        for t in self.transports:
            setter = getattr(t, "set_source_system", None)
            if setter is not None:
                setter(self.system)
        self.mode = self._initial_mode()
        self.guided_target = None
        self.mission.upload = None   # the plan is kept (in storage), a transfer under way is not
        for streams in self._streams.values():
            streams.reset()
        self._last_stationary_bearing = None
        self._truth("reboot")
        self.booting_until = wall + BOOT_SECONDS

    def _initial_mode(self) -> Mode:
        """INITIAL_MODE, or MANUAL when it names no Rover mode."""
        mode = int(self.params["INITIAL_MODE"])
        return Mode(mode) if mode in MODES else Mode.MANUAL

    @property
    def busy(self) -> bool:
        """True while a leg is being driven (lockstep advances time only then)."""
        return self.leg is not None and self.armed

    def state(self) -> RoverState:
        return RoverState(time=self.time_ms / 1000.0, mode=self.mode, mode_name=self.mode.name,
                          armed=self.armed, failsafe=self.failsafe_triggered, moving=self.busy,
                          believed=(float(self.belief[0]), float(self.belief[1]), float(self.belief_heading)),
                          true=(float(self.true_pos[0]), float(self.true_pos[1]), float(self.true_heading)),
                          legs_completed=self.legs_completed)

    def start(self, wall: float) -> None:
        """Announce the vehicle (banner, first heartbeat, initial truth); its GPS clock starts
        at the wall's Unix time now (realtime: simulated time follows the wall from here).
        The EKF origin is set from SIM_OPOS_LAT/LNG/ALT (ArduPilot SITL's start location)
        and announced as ArduPilot does once it has one: HOME_POSITION and GPS_GLOBAL_ORIGIN,
        once, on every link."""
        self.unix_at_zero_us = int(time.time() * 1e6) - self.time_us
        self.origin = tuple(float(self.params[n]) for n in ("SIM_OPOS_LAT", "SIM_OPOS_LNG", "SIM_OPOS_ALT"))
        self.text(M.MAV_SEVERITY_INFO, "ArduRover V4.5.7 (robustloc SITL)")
        self.text(M.MAV_SEVERITY_INFO, f"scenario {self.scenario.name}")
        self._truth("start")
        self.service(wall)
        for msg_id in (M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN):
            self._send(self._reply_for(msg_id))

    def advance(self, dt_us: int, wall: float) -> None:
        """Move simulated time forward by ``dt_us`` (us); drive the current leg while armed."""
        if dt_us < 0:
            raise InputError(f"time cannot go backwards (dt_us={dt_us})")
        if self.move(dt_us, driving=self.armed):
            self._arrived(wall)

    def service(self, wall: float) -> None:
        """Periodic work: failsafe, stationary bearings, telemetry streams; while a reboot
        boots, nothing, then the start."""
        if self.booting_until is not None:
            if wall < self.booting_until:
                return
            # its clock from 0 as it speaks again (a real autopilot's first message comes a
            # boot time into its clock: the same but for a vehicle up less than that before)
            self.booting_until, self.boot_us = None, self.time_us
            self.start(wall)
            return
        self._failsafe_check(wall)
        if self.heartbeat_pushed:
            self.heartbeat_pushed = False
            self._send(self._build("HEARTBEAT"))
        rate = self.params["SIM_BRG_RATE"]
        if rate > 0 and self.leg is None:
            interval_us = int(1e6 / rate)
            last = self._last_stationary_bearing
            if last is None or telemetry.due(last, interval_us, self.time_us, wall):
                self._last_stationary_bearing = (self.time_us, wall)
                self._send_position()
                self._take_bearing("stationary")
        built: dict[str, Any] = {}
        for t in list(self.transports):
            for name in self.streams_of(t).due_now(self.time_us, wall):
                if name not in built:
                    built[name] = self._build(name)
                if built[name] is not None:
                    self._send_on(t, built[name])
        self.mission.service(wall)

    def next_wall_deadline(self, wall: float) -> float:
        """Wall time (s) by which :meth:`service` should run again."""
        deadlines = [wall + 0.1]  # failsafe checked at 10 Hz, like Rover
        if self.booting_until is not None:
            return min(deadlines[0], self.booting_until)
        if self.heartbeat_pushed:
            return wall
        for streams in self._streams.values():
            deadlines.extend(streams.wall_deadlines())
        rate = self.params["SIM_BRG_RATE"]
        if rate > 0 and self._last_stationary_bearing is not None:
            deadlines.append(self._last_stationary_bearing[1] + 1.0 / rate)
        upload = self.mission.next_wall_deadline()
        if upload is not None:
            deadlines.append(upload)
        return min(deadlines)

    # --- telemetry ---------------------------------------------------------------------

    def streams_of(self, link: Transport) -> telemetry.Streams:
        """The stream rates of ``link`` (one of :attr:`transports`), as at boot until a
        station on it changes them: each ArduPilot channel has its own."""
        streams = self._streams.get(id(link))
        if streams is None:
            streams = self._streams[id(link)] = telemetry.Streams(self.params)
        return streams

    def _asking_streams(self) -> list[telemetry.Streams]:
        """The rates a request changes or reads: the asking link's; every link's when that
        link is not known (none at all: a detached set, as at boot)."""
        if self._asker is not None:
            return [self.streams_of(self._asker)]
        return [self.streams_of(t) for t in self.transports] or [telemetry.Streams(self.params)]

    def _build(self, name: str) -> Any:
        if name in ON_REQUEST:   # streamed at a GCS's interval: the message a request gets
            return self._reply_for(getattr(M, f"MAVLINK_MSG_ID_{name}"))
        return telemetry.build(self._mav, name, time_ms=self.time_ms, mode=self.mode, armed=self.armed,
                               failsafe=self.failsafe_triggered, belief=self.belief, heading=self.belief_heading,
                               velocity=self.velocity if self.busy else np.zeros(2), unix_us=self.unix_at_zero_us + self.time_us,
                               origin=self.origin, target=self.destination())

    def destination(self) -> np.ndarray | None:
        """Where the mode drives to, as Rover reports it (POSITION_TARGET_GLOBAL_INT): the
        GUIDED target once one was given, home in RTL, the waypoint in AUTO while it drives
        there; None in every other mode."""
        if self.mode == Mode.GUIDED:
            return self.guided_target
        if self.mode == Mode.AUTO:
            return None if self.leg is None else self.leg.belief_end
        return self.home if self.mode in (Mode.RTL, Mode.SMART_RTL) else None

    def _send_position(self) -> None:
        self._send(self._build("LOCAL_POSITION_NED"))
        self._send(self._build("ATTITUDE"))

    def _reply_for(self, msg_id: int) -> Any:
        """The reply to MAV_CMD_REQUEST_MESSAGE ``msg_id``, or None if there is none."""
        reply = telemetry.requested(self._mav, msg_id, vehicle=self.system, home=self.home, origin=self.origin,
                                    unix_us=self.unix_at_zero_us + self.time_us)
        name = telemetry.msg_name(msg_id)
        return reply if reply is not None else self._build(name) if name in STREAMABLE else None

    # --- driving ------------------------------------------------------------------------

    def _speed(self, kind: LegKind) -> float:
        """m/s of a leg: DO_CHANGE_SPEED's, else WP_SPEED (0: CRUISE_SPEED); home, RTL_SPEED
        (0: WP_SPEED, 0: CRUISE_SPEED), as Rover's RTL enters with (ModeRTL::_enter)."""
        wp = self.params["WP_SPEED"] or self.params["CRUISE_SPEED"]
        if kind is LegKind.RTL:
            return self.params["RTL_SPEED"] or wp
        return wp if self.speed_override is None else self.speed_override

    def _change_speed(self, speed: float) -> bool:
        """DO_CHANGE_SPEED (m/s) for the mode it is in, until a mode is entered again (Rover's
        modes start from the parameters' speed: AR_WPNav::init). As Rover's
        ``Mode::set_desired_speed``: only a mode that drives to a destination takes one (AUTO,
        RTL, SMART_RTL, LOITER; GUIDED once it has a destination, not in the stopped submode it
        enters with), and only at least AR_WPNAV_SPEED_MIN, with no upper bound
        (``AR_WPNav::set_speed_max``); False otherwise."""
        if self.mode == Mode.GUIDED:
            takes_speed = self.guided_target is not None
        else:
            takes_speed = self.mode in (Mode.AUTO, Mode.RTL, Mode.SMART_RTL, Mode.LOITER)
        if not (takes_speed and math.isfinite(speed) and speed >= MIN_SPEED):
            return False
        self.speed_override = float(speed)
        return True

    def _start_leg(self, target: np.ndarray, kind: LegKind) -> Leg:
        """A leg to ``target`` (m, believed frame) with the speed and the motion error of the parameters."""
        noise = MotionNoise(self.params["SIM_STEP_ERR"], math.radians(self.params["SIM_HDG_ERR"]))
        return self.start_leg(target, kind, self._speed(kind), noise)

    def _stop(self, report: bool = True) -> None:
        """Stop where we are (HOLD, disarm, reboot): the leg is cut at the current point and,
        with ``report``, the cut is a truth record."""
        if self.stop_leg() is not None and report:
            self._truth("stopped")

    def _arrived(self, wall: float) -> None:
        """What the autopilot says when a leg has been finished: the pose, then the bearing
        taken at that pose with the same timestamp, then MISSION_ITEM_REACHED (in GUIDED seq
        0 and no STATUSTEXT, as Rover's ModeGuided::update; in AUTO "Reached waypoint #n")."""
        self._last_stationary_bearing = (self.time_us, wall)
        self._send_position()
        for streams in self._streams.values():
            streams.emitted("LOCAL_POSITION_NED", self.time_us, wall)
        self._take_bearing("arrival")
        if self.mode == Mode.AUTO:
            self.text(M.MAV_SEVERITY_INFO, f"Reached waypoint #{self.mission_seq}")
            self._send(self._mav.mission_item_reached_encode(self.mission_seq))
            self.mission_seq += 1
            self._fly_plan(wall)
            return
        self._send(self._mav.mission_item_reached_encode(0))

    def _home_geodetic(self) -> tuple[float, float, float]:
        """Home (lat deg, lon deg, alt m AMSL): the mission's item 0 on download."""
        return (*telemetry.latlon(self.home, self.origin), self.origin[2])

    def _fly_plan(self, wall: float) -> None:
        """AUTO, armed and stopped: drive to the plan's next waypoint from :attr:`mission_seq`
        (a NAV_WAYPOINT in a global frame; a NAV_RETURN_TO_LAUNCH drives home), MISSION_CURRENT
        naming it; the items before it are run or passed over as Rover's AUTO does
        (:meth:`_run_item`); after the last, "Mission Complete" and the rover stays where it
        is, in AUTO."""
        if self.mode != Mode.AUTO or not self.armed or self.leg is not None:
            return
        items = self.mission.items
        while self.mission_seq < len(items) and not self._run_item(items[self.mission_seq]):
            self.mission_seq += 1
        if self.mission_seq >= len(items):
            if self.mission_seq == len(items):   # said once, at the end
                self.mission_seq += 1
                self.text(M.MAV_SEVERITY_INFO, "Mission Complete")
            return
        self._send(self._mav.mission_current_encode(self.mission_seq))
        item = items[self.mission_seq]
        home = item.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH
        target = self.home.copy() if home else telemetry.north_east(*item.lat_lon, self.origin)
        if home:   # Rover's AUTO enters RTL for it (ModeAuto::start_RTL): RTL's speed, the plan's gone
            self.speed_override = None
        if float(np.max(np.abs(target))) > MAX_TARGET_M:   # no valid lat/lng: passed over
            self.mission_seq += 1
            self._fly_plan(wall)
        elif self._start_leg(target, LegKind.RTL if home else LegKind.AUTO).duration_us == 0:
            self.finish_leg()
            self._arrived(wall)

    def _run_item(self, item: Any) -> bool:
        """True for an item AUTO drives to (a NAV_WAYPOINT with a global position, a
        NAV_RETURN_TO_LAUNCH); any other is done or passed over here, as Rover's AUTO does
        (Rover/mode_auto.cpp): a do command at once (DO_CHANGE_SPEED sets the speed), one it
        does not know with "Skipping invalid cmd #<id>"; a loiter, delay or other command of
        Rover's that the SITL does not simulate with a STATUSTEXT saying so."""
        if item.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return True
        if item.command in NAV_COMMANDS:
            return item.lat_lon is not None
        if item.command == M.MAV_CMD_DO_CHANGE_SPEED:
            self._change_speed(item.params[1])
        elif item.command in ROVER_UNSIMULATED:
            self.text(M.MAV_SEVERITY_WARNING, f"SITL: cmd #{item.command} not simulated, skipped")
        elif item.command not in ROVER_DO_COMMANDS:
            self.text(M.MAV_SEVERITY_WARNING, f"Skipping invalid cmd #{item.command}")
        return False

    def bearing_noise(self) -> BearingNoise:
        """The goniometer's error model from the SIM_BRG_* parameters."""
        kind = BEARING_NOISE_KINDS[int(self.params["SIM_BRG_DIST"])]
        return BearingNoise(kind, uniform_std(math.radians(self.params["SIM_BRG_ERR"])),
                            float(self.params["SIM_BRG_DOF"]), float(self.params["SIM_BRG_OUTL"]))

    def _take_bearing(self, event: str) -> None:
        self.take_bearing(event, self.time_ms / 1000.0, self.bearing_noise())

    # --- modes, arming, failsafe --------------------------------------------------------

    def set_mode(self, mode: int, reason: str = "GCS") -> bool:
        """Enter ``mode`` (ArduPilot Rover number); False (and a STATUSTEXT) if refused."""
        if mode not in MODES:
            self.text(M.MAV_SEVERITY_WARNING, f"No such mode {mode}")
            return False
        if mode == self.mode:
            return True
        mode = Mode(mode)
        name = mode.name
        if mode == Mode.AUTO and not self.mission.present():
            self.text(M.MAV_SEVERITY_NOTICE, "No Mission. Can't set AUTO.")
            return False
        if mode not in _SITL_MODES and mode != Mode.AUTO:
            self.text(M.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: unavailable in SITL")
            return False
        self._stop()
        self.mode = mode
        self.guided_target = None
        self.speed_override = None   # each of Rover's modes starts from the parameters' speed
        if mode in (Mode.RTL, Mode.SMART_RTL):  # SMART_RTL has no recorded path here: straight home like RTL
            self._start_leg(self.home.copy(), LegKind.RTL)
        # Rover says no word of a mode change it makes (Rover::set_mode): the heartbeat tells,
        # at the next :meth:`service` (after the messages received with this one are handled)
        logger.info("mode %s%s", name, "" if reason == "GCS" else f" ({reason})")
        self.heartbeat_pushed = True
        if mode == Mode.AUTO:
            # a new plan, or one flown to its end, starts at its first item (ArduPilot's resume)
            if self._mission_plan != self.mission.changed or self.mission_seq >= len(self.mission.items):
                self.mission_seq, self._mission_plan = 1, self.mission.changed
            self._fly_plan(time.monotonic())
        return True

    def arm(self, armed: bool, checks: bool = True) -> bool:
        """Arm or disarm; False if refused. As Rover's arming checks (Rover/AP_Arming.cpp
        ``mode_checks``, run by AP_Arming::arm with the "Arm: " prefix): RTL and SMART_RTL
        do not allow arming (Rover/mode.h ``allows_arming``), "Arm: Mode not armable"
        (MAV_SEVERITY_CRITICAL); ``checks`` False (a forced arm) skips that check."""
        if armed == self.armed:
            return True
        if armed:
            if self.mode == Mode.INITIALISING:
                self.text(M.MAV_SEVERITY_CRITICAL, "Arm: Initialising")
                return False
            if checks and self.mode in _NOT_ARMABLE:
                self.text(M.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
                return False
            self.armed = True
            self.text(M.MAV_SEVERITY_INFO, "Throttle armed")
            # the first look before moving: a bearing at the pose where the vehicle arms
            self._send_position()
            self._take_bearing("armed")
            if self.leg is not None:   # a destination taken disarmed: its whole leg is driven from now
                self.leg.start_us = self.time_us
            elif self.mode == Mode.GUIDED and self.guided_target is not None and \
                    float(np.max(np.abs(self.guided_target - self.belief))) > SAME_TARGET_M:
                # the destination it held when disarmed short of it: Rover keeps it across a disarm
                # (AR_WPNav::update only pauses while disarmed; neither disarm nor arm enters
                # GUIDED again) and, armed again, drives on to it
                self._start_leg(self.guided_target.copy(), LegKind.GUIDED)
            self._fly_plan(time.monotonic())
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
        if lost and not self.failsafe_triggered and self.mode not in (Mode.HOLD, Mode.RTL):
            self.failsafe_triggered = True
            self.text(M.MAV_SEVERITY_WARNING, "GCS Failsafe")
            for mode in FS_ACTION_MODES[int(self.params["FS_ACTION"])]:   # each if the one before fails
                if self.set_mode(mode, "failsafe"):
                    return

    # --- input -------------------------------------------------------------------------

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.system) and tc in (0, self.component)

    def handle(self, msg: Any, wall: float, link: Transport | None = None) -> None:
        """Process one received MAVLink message (pymavlink object) that came on ``link`` (one
        of :attr:`transports`; None: not known), where its answers go; never raises on bad content."""
        self._asker = link if link in self.transports else None
        try:
            self._handle(msg, wall)
        finally:
            self._asker = None

    def _handle(self, msg: Any, wall: float) -> None:
        if self.booting_until is not None:
            return   # booting: no autopilot to hear it yet
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        if msg.get_srcSystem() == self.system and mtype == "HEARTBEAT":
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
        """COMMAND_ACK to the asking station, on its link only (GCS_MAVLINK::handle_command_int:
        ``mavlink_msg_command_ack_send(chan, ...)``, target the asker's system and component)."""
        self._reply(self._mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_command_long(self, msg: Any, wall: float) -> None:
        self._command(msg, wall, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                                               msg.param6, msg.param7])

    def _on_command_int(self, msg: Any, wall: float) -> None:
        self._command(msg, wall, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x),
                                               float(msg.y), msg.z])

    def _command(self, msg: Any, wall: float, command: int, p: list[float]) -> None:
        result = M.MAV_RESULT_UNSUPPORTED
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:   # param2 2989 (or 21196) forces it past the arming checks
                forced = p[1] in (_FORCE_ARM, _FORCE_ARM_DISARM)
                result = M.MAV_RESULT_ACCEPTED if self.arm(True, checks=not forced) else M.MAV_RESULT_FAILED
            elif p[0] == 0.0:
                result = M.MAV_RESULT_ACCEPTED if self.arm(False) else M.MAV_RESULT_FAILED
            else:
                result = M.MAV_RESULT_UNSUPPORTED
        elif command == M.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])) or not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = M.MAV_RESULT_UNSUPPORTED
            else:
                result = M.MAV_RESULT_ACCEPTED if self.set_mode(int(p[1])) else M.MAV_RESULT_FAILED
        elif command == M.MAV_CMD_DO_REPOSITION:
            result = self._reposition(msg, p, wall)
        elif command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = M.MAV_RESULT_ACCEPTED if self.set_mode(Mode.RTL) else M.MAV_RESULT_FAILED
        elif command == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if p[0] == 1.0:   # reboot the autopilot (0: nothing, 2: shutdown, 3: bootloader: refused)
                self._ack(msg, command, M.MAV_RESULT_ACCEPTED)
                self.reboot(wall)
                return
            result = M.MAV_RESULT_UNSUPPORTED
        elif command == M.MAV_CMD_DO_CHANGE_SPEED:
            # param1 the speed type: climb and descent speeds (2, 3) and beyond are no rover's
            if math.isfinite(p[0]) and int(p[0]) in _NO_ROVER_SPEED_TYPES:
                result = M.MAV_RESULT_DENIED
            else:
                result = M.MAV_RESULT_ACCEPTED if self._change_speed(p[1]) else M.MAV_RESULT_FAILED
        elif command in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION if command != M.MAV_CMD_REQUEST_MESSAGE else int(p[0]) \
                if math.isfinite(p[0]) else -1
            reply = self._reply_for(msg_id)
            result = M.MAV_RESULT_ACCEPTED if reply is not None else M.MAV_RESULT_FAILED
            self._ack(msg, command, result)
            if reply is not None:
                self._reply(reply)
            return
        elif command == M.MAV_CMD_GET_HOME_POSITION:
            # GCS_Common.cpp handle_command_get_home_position: HOME_POSITION, then
            # GPS_GLOBAL_ORIGIN, sent as it is handled (before the ack); home is set at boot
            for msg_id in (M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN):
                self._reply(self._reply_for(msg_id))
            result = M.MAV_RESULT_ACCEPTED
        elif command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            # the asking link's interval only (GCS_MAVLINK::set_message_interval of its chan)
            result = M.MAV_RESULT_FAILED
            for streams in self._asking_streams():
                result = streams.set_interval(p[0], p[1])
        elif command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = telemetry.msg_name(p[0])
            if name in STREAMABLE:
                self._ack(msg, command, M.MAV_RESULT_ACCEPTED)
                interval = self._asking_streams()[0].intervals.get(name, 0)
                self._reply(self._mav.message_interval_encode(int(p[0]), interval if interval > 0 else -1))
                return
            result = M.MAV_RESULT_FAILED
        self._ack(msg, command, result)

    def _reposition(self, msg: Any, p: list[float], wall: float) -> int:
        """MAV_CMD_DO_REPOSITION ("fly to here", QGroundControl's go-to) as Rover answers it
        (Rover/GCS_MAVLink_Rover.cpp handle_command_int_do_reposition, GCS_Common.cpp
        location_from_command_t and try_command_long_as_command_int): a COMMAND_INT only (as a
        COMMAND_LONG ArduPilot has no frame for the location: COMMAND_INT_ONLY); outside GUIDED
        without param2's CHANGE_MODE flag, DENIED; a location that is none (latitude or
        longitude out of range, both 0, the altitude NaN or beyond 83 km, not a global frame),
        DENIED, before any mode change; then GUIDED (FAILED if refused), param1 > 0 the speed
        (m/s, FAILED if the mode does not take it), and the destination (FAILED if refused)."""
        if msg.get_type() != "COMMAND_INT":
            return M.MAV_RESULT_COMMAND_INT_ONLY
        change_mode = math.isfinite(p[1]) and int(p[1]) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if self.mode != Mode.GUIDED and not change_mode:
            return M.MAV_RESULT_DENIED
        lat_e7, lon_e7 = int(msg.x), int(msg.y)
        if (abs(lat_e7) > 90 * 10**7 or abs(lon_e7) > 180 * 10**7 or lat_e7 == lon_e7 == 0
                or not abs(msg.z) <= LOCATION_ALT_MAX_M or msg.frame not in _LOCATION_FRAMES):
            return M.MAV_RESULT_DENIED
        target = telemetry.north_east(lat_e7 * 1e-7, lon_e7 * 1e-7, self.origin)
        if self.mode != Mode.GUIDED and not self.set_mode(Mode.GUIDED):
            return M.MAV_RESULT_FAILED
        if p[0] > 0 and not self._change_speed(p[0]):
            return M.MAV_RESULT_FAILED
        return M.MAV_RESULT_ACCEPTED if self._guided_goto(target, wall) else M.MAV_RESULT_FAILED

    def _on_set_mode(self, msg: Any, wall: float) -> None:
        """The SET_MODE message (Mission Planner's and older stations' mode change), as
        GCS_Common.cpp handle_set_mode answers it: a COMMAND_ACK whose ``command`` is the
        message's id, 11 (ArduPilot's own comment calls it improper: no command 11 exists),
        to the asker on its link; ACCEPTED, FAILED when the mode is refused, DENIED without
        MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (``_set_mode_common``)."""
        if msg.target_system not in (0, self.system):
            return
        if not msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = M.MAV_RESULT_DENIED
        else:
            result = M.MAV_RESULT_ACCEPTED if self.set_mode(int(msg.custom_mode)) else M.MAV_RESULT_FAILED
        self._ack(msg, M.MAVLINK_MSG_ID_SET_MODE, result)

    def _on_request_data_stream(self, msg: Any, wall: float) -> None:
        for streams in self._asking_streams():   # the asking channel's rates, as Rover's
            streams.request_data_stream(msg.req_stream_id, msg.req_message_rate if msg.start_stop else 0)

    # parameters

    # parameters, as GCS_Param.cpp: a read or the list is answered on the asking link, a
    # set with the new value on every link; an unknown name (or a value not finite) gets no
    # answer at all; a read by name and a set's answer carry param_index -1 (65535)

    def _param_value(self, p: Param, index: int | None = None) -> Any:
        return param_value_message(self._mav, self.params, p, index)

    def _on_param_request_list(self, msg: Any, wall: float) -> None:
        for i in range(len(self.params)):
            self._reply(self._param_value(self.params.at(i)))

    def _on_param_request_read(self, msg: Any, wall: float) -> None:
        by_index = msg.param_index >= 0
        p = self.params.at(msg.param_index) if by_index else self.params.get(param_name(msg.param_id))
        if p is None:
            logger.info("PARAM_REQUEST_READ of no parameter (%s): unanswered",
                        msg.param_index if by_index else param_name(msg.param_id))
            return
        self._reply(self._param_value(p, None if by_index else -1))

    def _on_param_set(self, msg: Any, wall: float) -> None:
        name = param_name(msg.param_id)
        p = self.params.get(name)
        if p is None or not math.isfinite(msg.param_value):
            logger.info("PARAM_SET of %s to %r: no such parameter or not finite, unanswered", name, msg.param_value)
            return
        try:
            self.params.set(name, msg.param_value)
        except InputError as exc:
            # outside the SITL's range: refused as ArduPilot refuses a write it denies, a text
            # to all and the unchanged value to the asking link
            self.text(M.MAV_SEVERITY_WARNING, f"Param write denied ({name})")
            logger.warning("%s", exc)
            self._reply(self._param_value(p, -1))
            return
        if name in STREAM_PARAMS:   # the SITL's one SRn_ set: every link's
            for streams in self._streams.values():
                streams.apply_param(name)
        self._send(self._param_value(p, -1))

    # guided targets

    def _on_set_position_target_local_ned(self, msg: Any, wall: float) -> None:
        if self.mode != Mode.GUIDED:
            # Rover drops it without a word (GCS_MAVLINK_Rover::handle_set_position_target_local_ned)
            logger.info("SET_POSITION_TARGET_LOCAL_NED in %s: ignored", self.mode.name)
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
        frame = msg.coordinate_frame
        if frame == M.MAV_FRAME_LOCAL_NED:
            target = np.array([x, y])
        elif frame == M.MAV_FRAME_LOCAL_OFFSET_NED:
            target = self.belief + np.array([x, y])
        else:  # body frames: rotate by the believed yaw
            c, s = math.cos(self.belief_heading), math.sin(self.belief_heading)
            target = self.belief + np.array([c * x - s * y, s * x + c * y])
        self._guided_goto(target, wall)

    def _guided_goto(self, target: np.ndarray, wall: float) -> bool:
        """Drive to ``target`` (m, LOCAL_NED) in GUIDED, as every GUIDED way of asking does;
        False when refused: outside GUIDED without a word, as Rover; out of range with a
        STATUSTEXT. Disarmed it is taken, as Rover's ModeGuided::set_desired_location takes
        it (no arming check): the rover stays where it is and drives there once armed."""
        if self.mode != Mode.GUIDED:
            logger.info("guided target in %s: ignored", self.mode.name)
            return False
        if not np.all(np.isfinite(target)) or float(np.max(np.abs(target))) > MAX_TARGET_M:
            self.text(M.MAV_SEVERITY_WARNING, "Target rejected: out of range")   # outside valid lat/lng
            return False
        target = np.asarray(target, dtype=float)
        self.guided_target = target
        same = self.leg.belief_end if self.leg is not None else None if self.legs_started == 0 else self.belief
        if same is not None and float(np.max(np.abs(target - same))) <= SAME_TARGET_M:
            # the destination it already has (a ground station's or a restarted companion's
            # re-send): ArduPilot keeps going, or stays there, without a new leg or a new arrival
            return True
        if self._start_leg(target, LegKind.GUIDED).duration_us == 0:
            self.finish_leg()
            self._arrived(wall)
        return True

    def _on_set_position_target_global_int(self, msg: Any, wall: float) -> None:
        """A map click of a ground station: (lat, lon) degE7, position only."""
        mask = msg.type_mask
        if mask & (_IGNORE_X | _IGNORE_Y) or (mask & _MUST_IGNORE) != _MUST_IGNORE:
            self.text(M.MAV_SEVERITY_WARNING, f"Target type_mask {mask} unsupported, use {POSITION_ONLY_MASK}")
            return
        self._guided_goto(telemetry.north_east(msg.lat_int * 1e-7, msg.lon_int * 1e-7, self.origin), wall)

    def _on_mission_item_int(self, msg: Any, wall: float) -> None:
        """MISSION_ITEM_INT with current = 2: ArduPilot's "guided mode" waypoint (MAVProxy
        ``guided``, QGroundControl's go-to), answered with MISSION_ACK; any other is an item
        of a flight plan's upload (:mod:`robustloc.sim.mission`)."""
        if msg.current != 2:
            self.mission.on_item(msg, wall, self._asker)
            return
        self._guided_waypoint(msg, msg.x * 1e-7, msg.y * 1e-7, wall)

    def _on_mission_item(self, msg: Any, wall: float) -> None:
        """MISSION_ITEM (lat, lon in degrees): an item of an upload, or with current = 2 the
        same guided waypoint as a MISSION_ITEM_INT's (GCS_Common.cpp handle_mission_item
        converts it first, AP_Mission::convert_MISSION_ITEM_to_MISSION_ITEM_INT: a latitude
        or longitude out of range is MAV_MISSION_INVALID_PARAM5_X or _PARAM6_Y); older ground
        stations send it so (DroidPlanner's and Tower's ``MavLinkModes.setGuidedMode``)."""
        if msg.current != 2:
            self.mission.on_item(msg, wall, self._asker)
            return
        lat, lon = float(msg.x), float(msg.y)
        refused = M.MAV_MISSION_INVALID_PARAM5_X if not abs(lat) <= 90 else \
            M.MAV_MISSION_INVALID_PARAM6_Y if not abs(lon) <= 180 else None
        if refused is not None:
            self._mission_ack(msg, refused)
            return
        self._guided_waypoint(msg, lat, lon, wall)

    def _guided_waypoint(self, msg: Any, lat: float, lon: float, wall: float) -> None:
        """A guided waypoint at (``lat``, ``lon``) deg: a NAV_WAYPOINT is driven to in GUIDED
        (``handle_guided_request``), MISSION_ACK ACCEPTED, ERROR if refused; any other command
        UNSUPPORTED; on the asking link."""
        if msg.command != M.MAV_CMD_NAV_WAYPOINT:
            self._mission_ack(msg, M.MAV_MISSION_UNSUPPORTED)
            return
        ok = self._guided_goto(telemetry.north_east(lat, lon, self.origin), wall)
        self._mission_ack(msg, M.MAV_MISSION_ACCEPTED if ok else M.MAV_MISSION_ERROR)

    def _mission_ack(self, msg: Any, result: int) -> None:
        self._reply(self._mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                getattr(msg, "mission_type", 0)))

    def _on_mission_count(self, msg: Any, wall: float) -> None:
        self.mission.on_count(msg, wall, self._asker)

    def _on_mission_clear_all(self, msg: Any, wall: float) -> None:
        self.mission.on_clear_all(msg, wall, self._asker)

    def _on_mission_request_list(self, msg: Any, wall: float) -> None:
        self.mission.on_request_list(msg, wall, self._asker)

    def _on_mission_request_int(self, msg: Any, wall: float) -> None:
        self.mission.on_request(msg, wall, self._asker)

    def _on_mission_request(self, msg: Any, wall: float) -> None:
        self.mission.on_request(msg, wall, self._asker)

    def _on_file_transfer_protocol(self, msg: Any, wall: float) -> None:
        self._reply(telemetry.ftp_refusal(self._mav, msg))

    def _on_timesync(self, msg: Any, wall: float) -> None:
        if msg.tc1 == 0:
            self._reply(self._mav.timesync_encode(time.monotonic_ns(), msg.ts1))

