"""The service's own changes to a vehicle's mode or arming, and what a heartbeat is judged against (the one idea here).

The service changes a vehicle's mode or arming itself only for the mission's end
(``on_complete``: HOLD, disarm or RTL, :meth:`OwnChanges.end_of_mission`) and for a vehicle
held for want of bearings (HOLD, :meth:`OwnChanges.hold_for_bearings`, until a bearing of its
own or a resume lets it move again, :meth:`OwnChanges.unhold`). Each is journaled before it is
sent and expected until a heartbeat shows it (``VehicleState.own_change``), so neither the
live service nor a restart takes it for an operator's. The ``control`` events with a ``link``
field (ready, own-change, lost, rebooted) are what a restart judges each vehicle's first
heartbeat against (:meth:`Recovery._restore_link`): a heartbeat is compared with what the
service left the vehicle in, or last heard (:func:`judged_against`), and shows either a change
of the service's own or one it did not make (:func:`shows_uncommanded`). :class:`OwnChanges` is
the part of :class:`~robustloc.service.vehicles.VehicleControl` that sends and journals them.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

from robustloc.bridges import autopilot
from robustloc.bridges.autopilot import GUIDED, HOLD, RTL, Arm, SetMode
from robustloc.service.states import Control, Link, Phase

if TYPE_CHECKING:
    from robustloc.service.vehicles import VehicleState

#: VehicleControl's lines: its parts log under its name
log = logging.getLogger("robustloc.service.vehicles")


def link_fact(vs: VehicleState, link: str, reason: str, **extra: Any) -> dict[str, Any]:
    """The ``control`` journal event of a link fact of ``vs`` (``link``: ready, own-change,
    lost, rebooted) that a restart needs (:meth:`Recovery._restore_link`). Changes nothing: the
    caller notes it as the last one journaled (:attr:`VehicleState.journaled_link`) once
    its row is written."""
    return {"vehicle": vs.vehicle, "control": vs.control, "link": link, "reason": reason, **extra}


def own_fact(vs: VehicleState, cmd: SetMode | Arm, reason: str) -> dict[str, Any]:
    """The journal event of a mode change or disarm of the service's own, sent to ``vs``."""
    return link_fact(vs, "own-change", reason, mode=cmd.mode if isinstance(cmd, SetMode) else None,
                     armed=cmd.arm if isinstance(cmd, Arm) else None)


def judged_against(vs: VehicleState) -> tuple[tuple[int, bool] | None, bool, bool, bool]:
    """What a heartbeat of ``vs`` is judged against, before its mode is taken: (``before``,
    the mode and arming it is compared with, None: nothing; ``restored``, that is what the
    journal says the service left it in; ``sent_before``, the journal holds a target of the
    service's with no such fact; ``heard_only``, the journal's is only what was heard before
    its link was lost)."""
    # the first heartbeat after a restart of ours is judged against what the journal says
    # the service left the vehicle in, as one after a lost link against the last one heard
    restored = vs.mode is None and vs.left_as is not None
    # ... and one whose journal holds a target of the service's that stands with no fact of
    # what it left the vehicle in (its target where it is, sent after a hand-back before it
    # was ready): its reported destination is awaited as then (an operator's "fly to here"
    # made while the service was down is seen before any target goes over it)
    sent_before = vs.mode is None and not restored and bool(vs.reports.own)
    before = vs.left_as if restored else None if vs.mode is None else (vs.mode, vs.armed)
    heard_only, vs.left_heard = restored and vs.left_heard, False
    return before, restored, sent_before, heard_only


def shows_uncommanded(vs: VehicleState, before: tuple[int, bool] | None, restored: bool) -> bool:
    """The heartbeat just taken (``vs.mode``, ``vs.armed``) shows a change from ``before`` that
    the service did not make; the change of its own it shows is no longer expected."""
    # the change the service commanded itself (a stop's HOLD, a hold for bearings): only
    # the part it commanded (a HOLD is its own, a disarm with it is not)
    own_mode, own_disarm = False, False
    if vs.shows_own(vs.mode, vs.armed):
        own_mode, own_disarm = vs.own_change[0] is not None, vs.own_change[1] is False
        vs.own_change = None
    if restored:   # a journaled change of its own that this heartbeat does not show never will
        vs.own_change, vs.left_as = None, None
    # while a mission runs the service only asks for GUIDED and for arming, and for the
    # changes it expects in own_change (its on_complete action, a hold for want of
    # bearings; the vehicle is then configured again): a change to another mode, or a
    # disarm, is someone else's, also while it is still configuring the vehicle (a ground
    # station taking a vehicle whose arming keeps failing); entering or leaving
    # INITIALISING is the autopilot's own (re)boot, which its clock tells
    # GUIDED is a change of the service's only if it asked for it (:meth:`VehicleControl._configure`): one
    # into GUIDED from the service's own HOLD (a stop, a SIGTERM, a hold for want of
    # bearings) or a pilot's mode is a ground station's "guided" and its "fly to here"
    own_guided = vs.mode == GUIDED and vs.guided_asked
    if vs.mode == GUIDED:
        vs.guided_asked = False
    return before is not None and autopilot.Mode.INITIALISING not in (before[0], vs.mode) and (
        (vs.mode != before[0] and not own_guided and not own_mode) or (before[1] and not vs.armed
                                                                        and not own_disarm))


class OwnChanges:
    """The own changes of a service (``core``: the :class:`~robustloc.service.core.ServiceCore`
    that owns it; its config, vehicles, journal, counters, refusals, clock and command sender)."""

    def __init__(self, core: Any) -> None:
        self._core = core

    def end_of_mission(self, reason: str) -> None:
        """The ``on_complete`` action to each vehicle the service controls and can reach."""
        core = self._core
        action = core.config.on_complete
        cmd = {"hold": SetMode(HOLD), "disarm": Arm(False), "rtl": SetMode(RTL)}.get(action)
        if cmd is None:
            return
        # not one whose change awaits its clock's judgement (a reboot or an operator's: neither
        # is the service's to act on), nor its words (its failsafe's or a human's)
        held = [vs for vs in core.vehicles.values()
                if vs.control == Control.SERVICE and vs.commanded and vs.link in (Link.READY, Link.CONFIGURING)
                and vs.boot_like is None and vs.failsafe.wait is None]
        why = f"on_complete {action}: {reason}"
        if held:   # one transaction for them all, before any is sent
            core.journal.append_many([("control", vs.vehicle, own_fact(vs, cmd, why)) for vs in held])
        for vs in held:
            core.counters[f"command.on_complete_{action}"] += 1
            log.info("vehicle %d: %s (%s)", vs.vehicle, action, reason)
            self.command(vs, cmd, core.clock(), why=None)
        core.out.commands_sent()

    def journal_lost(self, vs: VehicleState, reason: str) -> None:
        """Journal the loss of the link of ``vs``, a vehicle the service may drive (``reason``):
        a restart before a ``ready`` knows the outage began before it
        (:attr:`VehicleState.lost_at_restart`) and, when the journal shows nothing the service
        left it in since the last change of control (a vehicle handed back, or first heard, and
        not yet GUIDED and armed), judges its first heartbeat against the mode and arming last
        heard before the loss (``heard``), as the live service judges the heartbeat that brings
        the link back (:meth:`Recovery._restore_link`)."""
        extra = {} if vs.mode is None else {"heard": [int(vs.mode), bool(vs.armed)]}
        self._core.journal.append("control", link_fact(vs, "lost", reason, **extra), vehicle=vs.vehicle)
        vs.journaled_link = "lost"

    def command(self, vs: VehicleState, cmd: SetMode | Arm, now: float, why: str | None = "") -> None:
        """Send ``vs`` a mode change or a disarm of the service's own (HOLD, RTL, disarm) and
        expect it: the heartbeat that shows it is no operator's, and a heartbeat from before
        it does not make the vehicle ready (:meth:`VehicleControl._configure`); a resumed mission
        configures the vehicle again. Journaled first with the reason ``why`` (None: the
        caller has journaled it), so that a restart expects it too."""
        if why is not None:
            self._core.journal.append("control", own_fact(vs, cmd, why), vehicle=vs.vehicle)
        vs.journaled_link = "own-change"
        vs.own_change = (cmd.mode, None, now) if isinstance(cmd, SetMode) else (None, cmd.arm, now)
        vs.guided_asked = False   # its own HOLD (or disarm) supersedes a GUIDED it asked for
        self._core._send_command(vs, cmd)
        vs.link = Link.CONFIGURING

    def hold_for_bearings(self, vs: VehicleState, now: float) -> None:
        """``vs`` moved ``max_moves_without_bearing`` times in a row without a new bearing
        of its own (a dead or unreachable sensor): no further move; HOLD where it is (the
        on_complete hold), health degraded, until a bearing of its own comes or a resume."""
        core = self._core
        n = vs.blind_moves
        hold = SetMode(HOLD)
        core.journal.append("control", own_fact(vs, hold, f"no bearings: held after {n} moves without one"),
                            vehicle=vs.vehicle)
        vs.phase, vs.target, vs.arrival_time = Phase.NO_BEARINGS, None, None
        core.counters["vehicle.held_no_bearings"] += 1
        core.reject("mission", f"vehicle {vs.vehicle}: no bearings ({n} moves without a new bearing of its "
                               "own): held (HOLD) until one comes")
        self.command(vs, hold, now, why=None)
        core.out.commands_sent()

    def count_blind_afresh(self, vs: VehicleState, why: str) -> None:
        """After a control event handing it to the service (journaled: a restore counts the
        same): its moves without a bearing count from 0, and one held for want of bearings
        may move again."""
        vs.blind_moves = 0
        if vs.phase == Phase.NO_BEARINGS:
            self.unhold(vs, why, "vehicle.unheld_by_resume")

    def unhold(self, vs: VehicleState, why: str, counter: str = "vehicle.bearings_back") -> None:
        """A vehicle held for want of bearings may move again (``why``; counted under
        ``counter``): configured to GUIDED at the next tick, then planned."""
        vs.phase, vs.last_command_wall, vs.configure_commands = Phase.IDLE, -math.inf, 0
        self._core.counters[counter] += 1
        log.info("vehicle %d: %s: moving again", vs.vehicle, why)
