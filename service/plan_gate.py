"""Which vehicles the service plans now, and which the coming update will plan
(``ServiceCore``'s part: :class:`PlanGate`).

A vehicle is planned when it is idle, ready, the service's, the mission running, with
telemetry to plan from, its first look taken (a bearing of its own, or ``bearing_timeout``
s waited for one), its frames from before a hand-back taken (:class:`InputWaits`), not one
move too many without a bearing, no bearing of its own staged, the service neither behind
on its input nor closing; with ``rounds``, not beside a round held open. What the coming
update will plan, and from which telemetry sample, is journaled with it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from robustloc.service.vehicles import Control, Link, Mission, Phase, VehicleState

if TYPE_CHECKING:
    from robustloc.service.core import ServiceCore


class PlanGate:
    """The plan conditions of ``core`` (its config, vehicles, mission, staged events and
    flags, read at each call)."""

    def __init__(self, core: "ServiceCore") -> None:
        self.core = core

    def plan_from(self, now: float) -> dict[str, list[float]]:
        """The vehicles that will be planned after the coming update (idle or completing a
        step, ready, mission running) and the telemetry sample each plans from: journaled
        with the update, they make the plans a function of the journal (:meth:`Recovery._replan`)."""
        if self.core.mission != Mission.RUNNING:
            return {}
        if self.core.input_behind or self.core.closing:   # no plan while behind or closing (:meth:`can_plan`)
            return {}
        looking = {v for kind, v, _ev in self.core._staged if kind == "bearing"}
        return {str(vs.vehicle): list(vs.telemetry[-1]) for vs in self.core.vehicles.values()
                if vs.phase in (Phase.IDLE, Phase.COMPLETING) and vs.link == Link.READY and vs.telemetry
                and self.core.waits.drained_to_handback(vs, now) and self.looked(vs, now, staged=True)
                and (vs.vehicle in looking or not vs.starved(self.core.config.max_moves_without_bearing))}

    def round_open(self, now: float, steps: bool = True) -> bool:
        """``rounds``: the coming update (and any plan) waits for a vehicle the service drives
        that has not reported this round: ``steps``, one with a target out and no completing
        bearing staged (the tick's arrival and bearing timeouts bound that wait); or, until
        ``bearing_timeout`` s after the first vehicle became ready, one not yet ready or
        without its first look. Then every vehicle decides in turn on the update of the whole
        round, as the comparison's lockstep rounds (sim.compare_run)."""
        if not self.core.config.rounds or self.core.mission != Mission.RUNNING:
            return False
        first_ready = min((vs.ready_wall for vs in self.core.vehicles.values() if vs.link == Link.READY), default=now)
        looks = now - first_ready <= self.core.config.bearing_timeout
        for vs in self.core.vehicles.values():
            if vs.control != Control.SERVICE or vs.phase in (Phase.DONE, Phase.OUT) \
                    or vs.link in (Link.LOST, Link.REBOOTED):
                continue
            if steps and vs.phase in (Phase.MOVING, Phase.AWAITING_BEARING) and vs.link == Link.READY:
                return True
            if looks and vs.phase == Phase.IDLE and (vs.link != Link.READY or (
                    vs.bearings_used == 0 and vs.last_bearing_time == -math.inf)):
                return True
        return False

    def can_plan(self, vs: VehicleState, now: float, blind: bool = False) -> bool:
        """``vs`` is to be planned now; ``blind``: even if it has already made
        ``max_moves_without_bearing`` moves in a row without a new bearing (then
        :meth:`ServiceCore._plan_and_send` holds it instead). Not while a bearing of its own is staged:
        the coming update applies it, then plans the vehicle on it (:meth:`ServiceCore.flush`; a hand-back
        or a re-plan between the two would miss it). Not after a hand-back before its frames from
        before it are taken (:meth:`InputWaits.drained_to_handback`: the target is offset from the newest
        sample). With rounds, nothing is planned beside a round held open (its flush plans
        them all) nor before every vehicle's first look (the first round)."""
        return (vs.phase == Phase.IDLE and vs.link == Link.READY and vs.control == Control.SERVICE
                and self.core.mission == Mission.RUNNING and bool(vs.telemetry)
                and self.core.waits.drained_to_handback(vs, now)
                and not self.core.input_behind and not self.core.closing
                and not any(kind == "bearing" and v == vs.vehicle for kind, v, _ev in self.core._staged)
                and self.looked(vs, now) and (blind or not vs.starved(self.core.config.max_moves_without_bearing))
                and not (self.core.config.rounds and (self.core._staged or self.round_open(now, steps=False))))

    def looked(self, vs: VehicleState, now: float, staged: bool = False) -> bool:
        """The vehicle's first look before its first move: the estimator has a bearing of
        its own (the decision rule turns from it; ``staged``: or one is staged for the
        coming update), or it has waited ``bearing_timeout`` s for one since it became
        ready (then the rule keeps its heading)."""
        return (vs.bearings_used > 0 or (staged and vs.last_bearing_time > -math.inf)
                or now - vs.ready_wall > self.core.config.bearing_timeout)
