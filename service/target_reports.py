"""The destination a vehicle reports in GUIDED, against the targets the service sent it.

ArduPilot Rover streams its guided destination (POSITION_TARGET_GLOBAL_INT, its
extended-status group). One the service did not send is an operator's "fly to here" over a
link the service does not hear, a takeover; the service's own are expected
(:meth:`TargetReports.reports_own`). After an outage (its link lost, or the service down, in
GUIDED the whole time) no target is sent until the vehicle has reported its destination (the
report gate), so a target sent first does not overwrite an operator's unseen; a MISSION_ACK to
another station that no MISSION_REQUEST explains (a guided waypoint, or a clear of the plan)
is told apart by the next report. :class:`DestinationWatch` is the part of
:class:`~robustloc.service.vehicles.VehicleControl` that does it; each vehicle's targets,
reports and gate are its :class:`TargetReports` (``VehicleState.reports``).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.autopilot import GUIDED, MissionAck, MissionRequest, ReportedTarget
from robustloc.bridges.geodesy import geodetic_to_local
from robustloc.service.sources import MAX_OTHER_SYSTEMS
from robustloc.service.telemetry_rates import RATE_SAMPLES, median_gap

if TYPE_CHECKING:
    from robustloc.service.vehicles import VehicleState

#: VehicleControl's lines: its parts log under its name
log = logging.getLogger("robustloc.service.vehicles")

#: a guided target the vehicle reports is one the service sent when within this (m) of it,
#: plus TARGET_REPORT_REL of its distance from the origin: degE7 rounds to 1.1 cm, and an
#: autopilot's own flat-earth conversion drifts from ours by a part in 1e4 over kilometres
TARGET_REPORT_M = 0.05
TARGET_REPORT_REL = 1e-3
#: the service's own targets remembered per vehicle until one it sent later is reported
OWN_TARGETS = 64
#: a vehicle streaming its destination has stopped when none came for this many of its
#: report intervals (their median, over its last RATE_SAMPLES reports) plus REPORT_LAPSE_S
REPORT_LAPSE_GAPS = 2.0
REPORT_LAPSE_S = 0.25


@dataclass
class TargetReports:
    """One vehicle's targets sent and destinations reported."""

    #: targets (x, y m) the service sent, oldest first, from the one the vehicle last reported
    #: on (:meth:`reports_own`)
    own: deque = field(default_factory=lambda: deque(maxlen=OWN_TARGETS))
    own_wall: float | None = None   # wall s the first of them was sent
    shown: bool = False             # a report has shown one of them
    #: clock s (of arrivals, the transport's stamps) until which no target is sent, waiting for
    #: the vehicle to report its destination (after an outage: its link lost, or the service
    #: down, in GUIDED the whole time): one the service did not send is an operator's "fly to
    #: here" made meanwhile, which a target sent first would overwrite unseen; it ends once an
    #: input of the vehicle that arrived after it is taken (``VehicleState.arrived_last``: a
    #: report that arrived before it has been taken by then, whenever a stalled worker took
    #: them); None: no wait (also once the vehicle leaves GUIDED/armed or is its operator's: its
    #: next GUIDED is judged by that mode change)
    gate: float | None = None
    #: clock s the vehicle's latest reported destination (POSITION_TARGET_*) arrived, None: none
    #: since the service heard it (its SRn_EXT_STAT may be 0); against ``VehicleState.back_wall``
    last: float | None = None
    #: the vehicle had reported a destination before the outage the gate waits after: it streams
    #: them, so none at all once it is back means it has none (its GUIDED was entered again)
    gate_expects: bool = False
    #: system -> arrival (clock s) of the vehicle's last MISSION_REQUEST to it
    mission_requests: dict = field(default_factory=dict)
    #: arrivals (clock s) of its latest reported destinations, for their interval (:meth:`DestinationWatch.watch_lapse`)
    arrivals: deque = field(default_factory=lambda: deque(maxlen=RATE_SAMPLES))
    #: the arrival of the last report before its reports stopped with the link up (the gate
    #: then waits for the next one); None: no such wait
    lapsed: float | None = None
    #: (station, arrival clock s) of an accepted MISSION_ACK to another station that followed
    #: no MISSION_REQUEST (a guided waypoint, or a clear of the plan) while the vehicle
    #: reports its destination: the next report tells which (:meth:`DestinationWatch.on_mission_ack`)
    ack_unexplained: tuple[int, float] | None = None

    def expect(self, x: float, y: float, now: float) -> None:
        """The service sends the vehicle the target (x, y) m now: a report of it is its own."""
        if not self.own:
            self.own_wall = now
        if not self.own or self.own[-1] != (x, y):
            self.own.append((x, y))

    def forget(self) -> None:
        """The vehicle's destination is no longer the service's (an operator had it): the
        next target sent starts the list again."""
        self.own.clear()
        self.own_wall, self.shown = None, False

    def reports_own(self, x: float, y: float) -> bool:
        """A reported destination (x, y) m is one of the service's targets (TARGET_REPORT_M);
        the ones sent before it are forgotten (the vehicle has gone past them)."""
        for i in range(len(self.own) - 1, -1, -1):
            tx, ty = self.own[i]
            if math.hypot(x - tx, y - ty) <= TARGET_REPORT_M + TARGET_REPORT_REL * math.hypot(tx, ty):
                for _ in range(i):
                    self.own.popleft()
                self.shown = True
                return True
        return False

    def stop_waiting(self) -> None:
        """Nothing is left for a report to tell (out of GUIDED/armed, an operator's, handed back)."""
        self.gate, self.ack_unexplained, self.lapsed = None, None, None


class DestinationWatch:
    """The reported-destination watch of a service (``core``: the
    :class:`~robustloc.service.core.ServiceCore` that owns it; its config, counters,
    refusals, clock and takeover)."""

    def __init__(self, core: Any) -> None:
        self._core = core

    def await_report(self, vs: VehicleState, arrived: float, now: float) -> None:
        """The service's link to ``vs`` came back (a heartbeat that arrived at ``arrived``),
        the vehicle in GUIDED and armed, the service's, with a target of it sent: its
        destination may be an operator's now, seen before any target is sent."""
        core, r = self._core, vs.reports
        if not (core.config.target_reports and r.own):
            return
        r.gate = arrived + core.config.heartbeat_timeout
        r.gate_expects = r.last is not None
        core.counters["vehicle.target_report_awaited"] += 1
        if vs.origin is None:   # a geodetic report is placed through its EKF origin: ask now
            core.origin_watch.ask_soon(vs, now)

    @staticmethod
    def on_mission_request(vs: VehicleState, req: MissionRequest, arrived: float) -> None:
        """A MISSION_REQUEST the vehicle sent another system (a mission upload), arrived at
        ``arrived`` (clock s): the MISSION_ACK that ends it is no takeover (:meth:`on_mission_ack`)."""
        requests = vs.reports.mission_requests
        if req.target_system in requests or len(requests) < MAX_OTHER_SYSTEMS:
            requests[req.target_system] = arrived

    def on_mission_ack(self, vs: VehicleState, ack: MissionAck, now: float) -> None:
        """A MISSION_ACK the vehicle sent another system, arrived at ``now`` (clock s; its
        MISSION_REQUESTs' arrivals are kept). The ack that ends a mission upload follows the
        vehicle's MISSION_REQUESTs to that station and is no takeover (AUTO, to fly it, shows
        in the heartbeat). One accepted with no request before it answers either a guided
        waypoint ("fly to here": MISSION_ITEM_INT current = 2, as MAVProxy, Mission Planner
        and QGroundControl send it over their own link), a takeover, or a clear of the plan
        (MISSION_CLEAR_ALL, MAVProxy's ``wp clear``; a MISSION_COUNT of 0), which changes
        nothing the vehicle does in GUIDED. While it reports its destination (GUIDED, a report
        within ``heartbeat_timeout`` s) the next report tells them apart: no target is sent
        until it comes (the report gate), an operator's destination is a takeover, the
        service's own a clear (:meth:`on_reported_target`); no report in time is a takeover
        (:meth:`gate_open`). Without reports to tell, it is a takeover at once: where it is
        not known, the human wins."""
        core, r = self._core, vs.reports
        config = core.config
        if not ack.for_other_than(config.system_id) or not ack.accepted \
                or ack.mission_type != M.MAV_MISSION_TYPE_MISSION:
            return
        core.counters["mavlink.mission_ack_for_other"] += 1
        asked = r.mission_requests.pop(ack.target_system, None)
        if asked is not None and now - asked <= config.heartbeat_timeout:
            return
        vs.station_heard = (ack.target_system, now)   # a guided waypoint, or a clear: a station at it
        if config.target_reports and core.handover.watching(vs) and vs.mode == GUIDED and r.own \
                and r.last is not None and now - r.last <= config.heartbeat_timeout:
            r.ack_unexplained = (ack.target_system, now)
            r.gate = max(r.gate or -math.inf, now + config.heartbeat_timeout)
            core.counters["vehicle.mission_ack_unexplained"] += 1
            return
        core.handover.by_station(vs, f"system {ack.target_system} gave it a guided waypoint (MISSION_ACK accepted)")

    def on_reported_target(self, vs: VehicleState, rt: ReportedTarget, now: float, arrived: float) -> None:
        """The destination the vehicle reports in GUIDED: one the service did not send is an
        operator's "fly to here" over a link the service does not hear
        (SET_POSITION_TARGET_*, DO_REPOSITION, a guided waypoint), a takeover. The service's
        own targets are expected (:meth:`TargetReports.reports_own`): re-sends, the previous
        one until the next is taken, and before a report has shown one of them (at the start,
        after a resume) whatever the vehicle had, for ``heartbeat_timeout`` s after the first
        was sent. Judged only while the service drives it in GUIDED and has sent it a target;
        a geodetic report waits for the vehicle's EKF origin. ``arrived``: clock s the report
        arrived (:attr:`TargetReports.last`)."""
        core, r = self._core, vs.reports
        if not core.config.target_reports:
            return
        r.last = arrived
        r.arrivals.append(arrived)
        r.lapsed = None
        if not core.handover.watching(vs) or vs.mode != GUIDED or not r.own:
            return
        if rt.geodetic:
            if vs.origin is None:
                core.counters["vehicle.target_report_unplaced"] += 1
                return
            x, y = geodetic_to_local(rt.a, rt.b, vs.origin[0], vs.origin[1])
        else:
            x, y = rt.a, rt.b
        if not (math.isfinite(x) and math.isfinite(y)):
            core.reject("mavlink", f"vehicle {vs.vehicle} reported a target that is not finite", publish=False)
            return
        if r.ack_unexplained is not None:   # the first report since a MISSION_ACK no request explains
            station, r.ack_unexplained = r.ack_unexplained[0], None
            if not r.reports_own(x, y):
                core.handover.by_station(vs, f"system {station} gave it a guided waypoint (MISSION_ACK accepted): it "
                                           f"reports a guided target ({x:.2f}, {y:.2f}) m the service did not send")
                return
            # its destination is still the service's: the ack was a clear of its plan (or an
            # upload of no items), the operator's to make; the vehicle stays the service's
            core.counters["vehicle.mission_ack_no_waypoint"] += 1
            log.info("vehicle %d: system %d changed its mission (MISSION_ACK accepted), its destination is still the "
                     "service's: no takeover", vs.vehicle, station)
        if r.reports_own(x, y):
            if r.gate is not None:   # its destination is the service's: targets may go again
                r.gate = None
                core._retry_withheld(vs, now)
            return
        if not r.shown and core.waits.waited(r.own_wall, now) <= core.config.heartbeat_timeout:
            core.counters["vehicle.target_report_before_own"] += 1
            return   # the service's first target may not have reached it yet
        ox, oy = r.own[-1]
        core.handover.by_station(vs, f"it reports a guided target ({x:.2f}, {y:.2f}) m the service did not send "
                                   f"(its own: ({ox:.2f}, {oy:.2f}) m)")

    def watch_lapse(self, vs: VehicleState, now: float) -> None:
        """With its link up, a vehicle in GUIDED that has reported the service's destination
        and then reports none for REPORT_LAPSE_GAPS of its report intervals (+ REPORT_LAPSE_S,
        on the arrivals: ``VehicleState.arrived_last``) has most likely no destination:
        Rover enters GUIDED stopped, with none to report, so its GUIDED was entered again and
        the heartbeat did not show the mode between (Rover pushes one heartbeat for mode
        changes handled together, and a radio may lose it). No target goes (the report gate)
        until a report comes; none within ``heartbeat_timeout`` s is a takeover
        (:meth:`gate_open`)."""
        core, r = self._core, vs.reports
        if not (core.config.target_reports and r.shown and r.own and r.gate is None and r.last is not None
                and len(r.arrivals) >= 3 and vs.mode == GUIDED and vs.armed and core.handover.watching(vs)):
            return
        gap = median_gap(list(r.arrivals))
        if gap <= 0 or vs.arrived_last - r.last <= REPORT_LAPSE_GAPS * gap + REPORT_LAPSE_S:
            return
        r.lapsed, r.gate = r.last, vs.arrived_last + core.config.heartbeat_timeout
        core.counters["vehicle.target_report_lapsed"] += 1
        log.info("vehicle %d: no destination reported for %.1f s (every %.2f s before): no target until one is",
                 vs.vehicle, vs.arrived_last - r.last, gap)

    def gate_open(self, vs: VehicleState, now: float) -> bool:
        """No wait for the vehicle's reported destination (:attr:`TargetReports.gate`) holds
        its targets back: none was set, or its time ran out without the report (then it is
        cleared and counted, and targets go as before it). Its time runs on the arrivals: it
        is out once an input of the vehicle that arrived after it was taken, so a worker that
        stalled does not end it before it took a report that came in time. False also when no
        report at all came from a vehicle that reported one before the outage: then it is its
        operator's (``vehicle.destination_cleared``)."""
        core, r = self._core, vs.reports
        if r.gate is None:
            return True
        if vs.arrived_last < r.gate:
            return False
        r.gate = None
        if r.ack_unexplained is not None:
            # a MISSION_ACK no request explains, and no report since to tell a guided waypoint
            # from a clear of the plan: the human wins
            station, r.ack_unexplained, vs.resume_pending = r.ack_unexplained[0], None, False
            core.handover.by_station(vs, f"system {station} gave it a guided waypoint (MISSION_ACK accepted; no "
                                       "destination reported since to tell it from a clear of its plan)")
            return False
        if r.lapsed is not None:
            # its reports stopped with the link up, none since: GUIDED entered again (a mode
            # change the heartbeat did not show): its operator's
            silent, r.lapsed, vs.resume_pending = vs.arrived_last - r.last, None, False
            core.counters["vehicle.destination_cleared"] += 1
            core.handover.by_station(vs, f"it reports no destination for {silent:.1f} s, having reported the "
                                       "service's: its GUIDED was entered again (a mode change its heartbeat did "
                                       "not show)")
            return False
        if r.gate_expects and (r.last is None or vs.back_wall is None or r.last < vs.back_wall):
            # no report at all from a vehicle that reported its destination before the outage:
            # Rover enters GUIDED stopped, with no destination to report, so its GUIDED was
            # entered again while the service did not hear it (a ground station's MANUAL, then
            # GUIDED): its operator's, as that mode change would have been
            core.counters["vehicle.destination_cleared"] += 1
            vs.resume_pending = False
            core.handover.by_station(vs, "it reports no destination since its link came back, having reported one "
                                       "before: its GUIDED was entered again (a mode change) while its link was lost")
            return False
        core.counters["vehicle.no_target_report"] += 1   # none came (its SRn_EXT_STAT 0, or no origin)
        return True
