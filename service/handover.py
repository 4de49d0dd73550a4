"""Who drives a vehicle: a change the service did not make is its operator's, and the hand-back (the one idea here).

The ground station always wins. A mode change, disarm or failsafe the service did not command
(:meth:`Handover.judge_change`), another station's command on the vehicle's key
(:meth:`Handover.other_station`) or the vehicle's accepted answer to one
(:meth:`Handover.by_station`) puts the vehicle in ``paused-by-operator`` at once
(:meth:`Handover.take`: journaled, counted, one line for a person), and the service sends it
nothing until a resume hands it back (:meth:`Handover.release`). :class:`Handover` is the part
of :class:`~robustloc.service.vehicles.VehicleControl` that does it; its state per vehicle is
on ``VehicleState`` (``control``, ``control_reason``, ``operator_since``, ``handback_at``,
``station_heard``).
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

from robustloc.bridges import autopilot
from robustloc.bridges.autopilot import GUIDED
from robustloc.service.failsafe_watch import CHANGED_BEFORE_WORDS, NOT_RESUMED
from robustloc.service.states import Control, Link, Mission

if TYPE_CHECKING:
    from robustloc.service.vehicles import VehicleState

#: VehicleControl's lines: its parts log under its name
log = logging.getLogger("robustloc.service.vehicles")


def journal_newest(vs: VehicleState) -> float:
    """Vehicle clock s of the newest sample of ``vs`` the journal holds (its newest pose and
    planning sample, :attr:`VehicleState.anchors`): when a change its first heartbeat after
    a restart shows was made is not known, only that the service, still up then, had not
    seen it. A takeover made while the service was down is dated there, not at the newest
    live sample, which may have come before that heartbeat: a bearing taken after the date
    is the operator's (it completes no step of the service's), the human's side of the
    doubt (no message of the vehicle dates a mode change or a disarm)."""
    times = [a[0] for a in vs.anchors]
    if vs.pose_times is not None and len(vs.pose_times):
        times.append(float(vs.pose_times[-1]))
    return max(times) if times else vs.newest_time


class Handover:
    """The takeovers and hand-backs of a service (``core``: the
    :class:`~robustloc.service.core.ServiceCore` that owns it; its mission, journal, counters,
    refusals, clock, failsafe watch and the configuring of a vehicle)."""

    def __init__(self, core: Any) -> None:
        self._core = core

    def commanding(self, vs: VehicleState) -> bool:
        """The service drives ``vs`` now (or is configuring it to): a change it did not make is an
        operator's."""
        return (vs.control == Control.SERVICE and vs.link in (Link.READY, Link.CONFIGURING)
                and self._core.mission in (Mission.RUNNING, Mission.PAUSED))

    def watching(self, vs: VehicleState) -> bool:
        """A change the service did not make to ``vs`` is an operator's: while it drives the
        vehicle (:meth:`commanding`), and also while the mission is stopped, so that a later
        start or resume leaves a vehicle its operator took meanwhile alone."""
        return self.commanding(vs) or (vs.control == Control.SERVICE and vs.link in (Link.READY, Link.CONFIGURING)
                                       and self._core.mission == Mission.STOPPED)

    def judge_change(self, vs: VehicleState, before: tuple[int, bool] | None, restored: bool, silent: bool,
                     heard_before: float | None, now: float, arrived: float) -> None:
        """A heartbeat of ``vs`` (taken at ``now``, arrived at ``arrived``) shows a change the
        service did not make to the vehicle it drives or watches (``before``: the mode and
        arming it is judged against; ``restored``: that is what the journal says the service
        left it in; ``silent``: it came after a silence; ``heard_before``: the arrival of the
        heartbeat before it): a pilot, a ground station, a failsafe, a reboot. Seen just after
        the link came back, or on the service's restart (heartbeats of the outage arrive first),
        a failsafe's mode, still armed, is most likely the vehicle's failsafe for the service's
        own lost link (FAILSAFE_MODES); a disarm or a pilot's mode never is
        (FailsafeWatch.window_open) ... and only when the vehicle's own words say it was its GCS
        failsafe and no other station was heard driving it (failsafe_watch.failsafe_evidence): a
        station's HOLD made while the service heard nothing looks the same on the wire."""
        core = self._core
        back = core.failsafe_watch.window_open(vs, arrived)
        auto, said, why_not = core.failsafe_watch.judge_return(vs, back)
        if auto and said:
            return
        where = ("" if not back else " while the service was down" if vs.back_after_restart
                 else " while its link was lost")
        # into GUIDED from another mode (a ground station's "guided") is no leaving of it
        entered = vs.mode == GUIDED and before is not None and before[0] != GUIDED
        reason = (f"{'entered GUIDED' if entered else 'left GUIDED/armed'} (mode {vs.mode}, armed "
                  f"{vs.armed}) without a command of the service" + where
                  + ("" if back else core.failsafe_watch.note(vs, heard_before, arrived)))
        if auto and said is None and vs.failsafe.wait is None:
            core.failsafe_watch.await_words(vs, reason, arrived)   # nothing sent until they come
        elif auto:
            self.take(vs, reason + NOT_RESUMED + (why_not or CHANGED_BEFORE_WORDS))
        elif not vs.armed and vs.mode != GUIDED and (vs.telemetry or vs.pose_times) and (
                silent or vs.back_since is not None):
            # what an autopilot's first heartbeat after its boot looks like (disarmed, its
            # INITIAL_MODE), after a silence or with its telemetry gone back: its clock
            # tells a reboot from a ground station's change; nothing is sent until it does
            # (no command before a telemetry sample in order, no on_complete action)
            vs.boot_like, vs.clock_checked = (reason, now, vs.newest_time), False
            core.counters["vehicle.boot_like_change"] += 1
        else:   # journaled before the link changes (VehicleControl._on_heartbeat)
            self.take(vs, reason, since=journal_newest(vs) if restored else None)

    def take(self, vs: VehicleState, reason: str, since: float | None = None) -> None:
        """A ground station took ``vs`` over: stop commanding it at once (journaled). ``since``:
        vehicle clock s it was taken at (:attr:`VehicleState.operator_since`; default its newest
        sample now)."""
        if vs.control == Control.OPERATOR:
            # an operator's: nothing to wait for
            vs.reports.stop_waiting()
            vs.failsafe.wait = None
            return
        core = self._core
        since = vs.newest_time if since is None else since
        core.journal.append("control", {"vehicle": vs.vehicle, "control": Control.OPERATOR, "reason": reason,
                                        **vs.takeover_fact(since)}, vehicle=vs.vehicle)
        vs.reports.stop_waiting()
        vs.failsafe.wait = None
        vs.taken_over(reason, since)
        vs.journaled_link = None   # what it is in now is the operator's: the next ready is journaled
        core.counters["vehicle.paused_by_operator"] += 1
        core.reject("vehicle", f"vehicle {vs.vehicle} paused by the operator: {reason}; no command until "
                               f'{{"command": "resume", "vehicle": {vs.vehicle}}}')
        # the one line a person beside `robustloc serve` sees at the default level
        log.warning("vehicle %d paused by its operator (last seen in %s, %s): %s; the service sends it nothing until "
                    "`robustloc client mission resume --vehicle %d`", vs.vehicle, autopilot.mode_name(vs.mode),
                    "armed" if vs.armed else "disarmed", reason, vs.vehicle)

    def other_station(self, vehicle: int, msg: Any, arrived: float | None = None) -> None:
        """A message another node (not the service) sent to ``vehicle`` on its command key:
        one that drives it (:func:`autopilot.takeover_by`) is a ground station taking it.
        ``arrived``: clock s the transport delivered it (None: now, nothing stamped it), the
        time base its failsafe's evidence is judged on (:func:`failsafe_evidence`), as the
        vehicle's own frames are."""
        core = self._core
        vs = core.vehicles.get(vehicle)
        what = None if vs is None else autopilot.takeover_by(msg, vehicle)
        if what is None:
            return
        core.counters["mavlink.other_station_command"] += 1
        heard = core.clock() if arrived is None else arrived
        vs.station_heard = (msg.get_srcSystem(), heard)   # also while its link is lost
        self.by_station(vs, f"system {msg.get_srcSystem()} sent it {what}")

    def by_station(self, vs: VehicleState, reason: str) -> None:
        """Another ground station drove ``vs``: paused by its operator, if the service drives it."""
        if not self.watching(vs):
            return
        self.take(vs, reason)
        if vs.link == Link.READY:   # no arrival timeouts or re-sends while it is someone else's
            vs.link = Link.CONFIGURING

    def release(self, vs: VehicleState, now: float, reason: str) -> None:
        """Hand ``vs`` back to the service (an explicit resume): journaled, then configure."""
        core = self._core
        core.journal.append("control", {"vehicle": vs.vehicle, "control": Control.SERVICE, "reason": reason},
                            vehicle=vs.vehicle)
        log.warning("vehicle %d handed back to the service (%s): GUIDED and armed again, then planned from where "
                    "it is", vs.vehicle, reason)
        vs.handed_back()   # (the operator's destination stands until the service's next target)
        vs.handback_at = now   # its first plan waits for its frames from before to be taken
        core.counters["vehicle.resumed"] += 1
        core.own_changes.count_blind_afresh(vs, reason)
        if vs.link == Link.READY:
            vs.link = Link.CONFIGURING
        elif vs.link == Link.LOST:   # the service's again while its link is down: a restart must know
            core.own_changes.journal_lost(vs, "handed back while its heartbeat is lost")
        vs.last_command_wall, vs.configure_commands = -math.inf, 0
        if vs.link == Link.CONFIGURING:
            core._configure(vs, now)

    def end_failsafe_wait(self, vs: VehicleState, now: float, reason: str) -> None:
        """The operator hands ``vs`` to the service while its failsafe's words are awaited
        (:attr:`FailsafeFacts.wait`; a resume naming it): the wait ends as if they had
        come (nothing is left to judge), counted, and the vehicle is configured (GUIDED, armed)."""
        self._core.failsafe_watch.end_wait(vs, reason)
        vs.last_command_wall, vs.configure_commands = -math.inf, 0
        if vs.link == Link.CONFIGURING:
            self._core._configure(vs, now)
