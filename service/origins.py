"""The vehicles' EKF origins (GPS_GLOBAL_ORIGIN) and the world frame's geodetic origin.

The first accepted origin is the world frame's (``ServiceCore.world_frame_origin``, latched:
the estimator's frame does not move after it; journaled, and restored by a restart); one of
a vehicle far from it is warned about. A vehicle heard for ``command_retry`` s without one is
asked for it (MAV_CMD_REQUEST_MESSAGE), at most ORIGIN_REQUESTS times. :class:`OriginWatch`
is the part of :class:`~robustloc.service.vehicles.VehicleControl` that does it; each
vehicle's requests are its :class:`OriginRequests` (``VehicleState.origin_asks``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.autopilot import CommandAck, GlobalOrigin, RequestMessage
from robustloc.bridges.geodesy import geodetic_to_local, is_geodetic_point

if TYPE_CHECKING:
    from robustloc.service.vehicles import VehicleState

#: VehicleControl's lines: its parts log under its name
log = logging.getLogger("robustloc.service.vehicles")

#: MAV_CMD_REQUEST_MESSAGE of GPS_GLOBAL_ORIGIN sent to a vehicle whose origin has not come
#: (ArduPilot sends it once when its EKF origin is set; a vehicle without GPS may never have one)
ORIGIN_REQUESTS = 5
#: two vehicles' EKF origins further apart than this (m) put their local frames apart
ORIGINS_AGREE_M = 0.05


@dataclass
class OriginRequests:
    """One vehicle's requests for its EKF origin."""

    wall: float | None = None   # wall of its first heartbeat, then of the last request for the origin
    sent: int = 0
    asked: bool = False         # the service's request for the origin awaits its COMMAND_ACK


class OriginWatch:
    """The origins of a service (``core``: the :class:`~robustloc.service.core.ServiceCore`
    that owns it; its config, counters, refusals, journal, world frame and estimate)."""

    def __init__(self, core: Any) -> None:
        self._core = core

    @staticmethod
    def heard(vs: VehicleState, now: float) -> None:
        """A heartbeat of ``vs`` taken at ``now``: its first starts the wait for its origin."""
        if vs.origin_asks.wall is None:
            vs.origin_asks.wall = now

    def ask_soon(self, vs: VehicleState, now: float) -> None:
        """Its origin is needed now (a geodetic report of its destination is placed through
        it): the next tick asks for it, not ``command_retry`` s later."""
        vs.origin_asks.wall = now - self._core.config.command_retry

    def ask(self, vs: VehicleState, now: float) -> None:
        """Request GPS_GLOBAL_ORIGIN (MAV_CMD_REQUEST_MESSAGE 49) of ``vs`` once heard for
        ``command_retry`` s without it, at most ORIGIN_REQUESTS times (the announcement at
        its boot may have gone before the service listened). The caller has found the vehicle
        one the service may ask (:meth:`VehicleAsks.origins`). Its COMMAND_ACK is told
        from a ground station's by :attr:`OriginRequests.asked` (:meth:`on_request_ack`)."""
        core, r = self._core, vs.origin_asks
        if vs.origin is not None or r.wall is None or r.sent >= ORIGIN_REQUESTS \
                or now - r.wall < core.config.command_retry:
            return
        r.wall, r.sent, r.asked = now, r.sent + 1, True
        core.counters["command.request_origin"] += 1
        core._send_command(vs, RequestMessage(M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN))

    def on_request_ack(self, vs: VehicleState, ack: CommandAck) -> bool:
        """A COMMAND_ACK of MAV_CMD_REQUEST_MESSAGE to the service: True when it answers the
        service's own request for the origin (counted, a refusal named); any other (a ground
        station's) is an ack like the rest (False)."""
        if ack.command != M.MAV_CMD_REQUEST_MESSAGE or not vs.origin_asks.asked:
            return False
        vs.origin_asks.asked = False
        core = self._core
        core.counters[f"vehicle.request_message_{'accepted' if ack.accepted else 'refused'}"] += 1
        if not ack.accepted:
            core.reject("mavlink", f"vehicle {vs.vehicle} refused the request for its GPS_GLOBAL_ORIGIN: "
                                   f"result {ack.result}")
        return True

    def on_origin(self, vs: VehicleState, o: GlobalOrigin, rebooted: bool) -> None:
        """GPS_GLOBAL_ORIGIN: the geodetic point of the vehicle's LOCAL_NED origin. The first
        accepted one is the world frame's (``world_frame_origin``, latched: the estimator's
        frame does not move after it; journaled as an ``origin`` event, which a restart
        restores, and the estimate published again through it); one from a vehicle that
        ``rebooted`` (its new EKF origin belongs to no frame the estimator has) and (0, 0) (no
        origin) are ignored and counted; any other far from the latched (or restored) one is
        warned about and counted."""
        core = self._core
        if not is_geodetic_point(o.lat, o.lon, o.alt):
            core.reject("mavlink", f"vehicle {vs.vehicle} GPS_GLOBAL_ORIGIN ({o.lat}, {o.lon}, {o.alt}) out of range",
                        publish=False)
            return
        if rebooted:
            core.counters["vehicle.origin_after_reboot"] += 1
            return
        if o.lat == 0.0 and o.lon == 0.0:
            # ArduPilot sends none before its EKF has an origin; zeros are an autopilot's "none"
            core.counters["vehicle.origin_zero"] += 1
            log.warning("vehicle %d GPS_GLOBAL_ORIGIN at (0, 0): taken as no origin", vs.vehicle)
            return
        origin = (o.lat, o.lon, o.alt)
        if origin == vs.origin:
            return
        log.info("vehicle %d EKF origin: %.7f, %.7f, %.1f m", vs.vehicle, *origin)
        world = core.world_frame_origin
        if world is None:
            # journaled before it is taken: a restart restores the frame's origin with the poses in it
            core.journal.append("origin", {"origin": list(origin), "vehicle": vs.vehicle}, vehicle=vs.vehicle)
            vs.origin = origin
            core.world_frame_origin, core.world_origin_from = origin, vs.vehicle
            # the estimate already out (a restart's restored one, or one before any origin) maps through it now,
            # not at the next step, which a completed, paused or stopped mission never takes
            core.publish_estimate()
            return
        vs.origin = origin
        apart = math.hypot(*geodetic_to_local(o.lat, o.lon, world[0], world[1]))
        if apart > ORIGINS_AGREE_M:
            # each LOCAL_POSITION_NED (and each target sent back) is about its own vehicle's
            # origin: the estimator's one world frame would mix them
            core.counters["vehicle.origin_mismatch"] += 1
            log.warning("vehicle %d has its EKF origin %.2f m from the world frame's (vehicle %d's%s, kept): their "
                        "local frames differ and the estimate mixes them; give every vehicle the same origin "
                        "(SET_GPS_GLOBAL_ORIGIN before its EKF sets one)", vs.vehicle, apart, core.world_origin_from,
                        ", from the journal" if core.world_origin_restored else "")
