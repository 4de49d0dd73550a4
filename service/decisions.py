"""The decision rule's call for one vehicle of the service (``ServiceCore``'s part:
:class:`Decisions`): its knowledge from the estimator, the other vehicles' pending moves,
``graphs.policy.next_heading``, and the documented fallback heading when the planner
raises during the mission (counted, a health reason, its traceback logged at most so often).
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

import numpy as np

from robustloc.graphs.policy import Decision, knowledge_from_estimator, next_heading, parse_rule, planner_error_decision
from robustloc.service.config import ServiceConfig
from robustloc.service.intake import MIN_MOVE
from robustloc.service.vehicles import Control, Phase, VehicleState

if TYPE_CHECKING:
    from robustloc.service.core import ServiceCore

#: the core's logger: these lines are the core's, as they were (an operator's filters on them)
log = logging.getLogger("robustloc.service.core")

#: s between two logged tracebacks of a plan that raised an error nobody expected (a numeric
#: failure in the planner, a bug): the first at once, the next, with how many failed
#: meanwhile, once this has passed (``plan.failed`` counts every one)
PLAN_FAILED_LOG_INTERVAL = 60.0


class Decisions:
    """The plans of ``core``'s vehicles (its config, estimator, snapshot and mission model,
    read at each call); ``core.plan_failed`` holds why a vehicle's latest plan failed."""

    def __init__(self, core: "ServiceCore") -> None:
        self.core = core
        self._rule_rng = np.random.default_rng()   # the random baseline's draws only
        self._plan_failed_logged, self._plan_failed_unlogged = -math.inf, 0

    def plan(self, vs: VehicleState, config: ServiceConfig | None = None,
             rng: np.random.Generator | None = None) -> tuple[float, str, float]:
        """Choose the next heading of ``vs`` with the decision rule (graphs.policy): (heading
        rad, criterion used or the fallback's mode, score). ``config`` (default: the running
        one) and ``rng`` (default: the service's) for a trial plan."""
        dec, label = self.decision(vs, config, rng)
        return dec.heading, label, dec.score

    def decision(self, vs: VehicleState, config: ServiceConfig | None = None,
                 rng: np.random.Generator | None = None, survive: bool = False) -> tuple[Decision, str]:
        """:meth:`plan`'s decision (graphs.policy.Decision, with the planner's scored grid)
        and its label (the criterion used or the fallback's mode). ``survive`` (the mission's
        own plans, :meth:`_choose`): an error the planner raised, the project's own (its input
        checks naming a numeric failure: a covariance no longer finite or symmetric) as any
        other (numpy's LinAlgError, a bug), gives the documented fallback heading instead, as
        the comparison takes both (graphs.policy.planner_error_decision, label
        ``planner-error``), counted (``plan.failed``), logged with its traceback (at most once
        per PLAN_FAILED_LOG_INTERVAL) and a health reason until a plan of the vehicle works
        again: the update's other plans are sent and journaled. A trial plan (a config
        change's) lets it through, to be refused."""
        c = config or self.core.config
        rule = parse_rule(c.criterion, guard=c.guard, candidates=c.candidates, refine=c.refine)
        # other vehicles' pending moves: their targets, measured there as predicted (not one an
        # operator has: what it does is no step of the service's, and the move is given up)
        others = [o for o in self.core.vehicles.values()
                  if o is not vs and o.target is not None and o.phase in (Phase.MOVING, Phase.AWAITING_BEARING)
                  and o.control == Control.SERVICE]
        sc = self.core.mission_model
        know = knowledge_from_estimator(self.core.est, self.core.snapshot, vs.vehicle, rule, step=self.core._step(),
                                        motion=sc.motion_noise, bearing_std=sc.bearing_std,
                                        model_sigma=sc.model_sigma, pending=[o.target for o in others],
                                        pending_vehicles=[o.vehicle for o in others],
                                        steps_left=max(c.max_steps - vs.steps, 1) if c.max_steps else None,
                                        moved=self.moved_since_pose(vs))
        try:
            dec = next_heading(know, rule, self._rule_rng if rng is None else rng)
        except Exception as exc:  # noqa: BLE001 - a long-running service outlives one plan's failure
            if not survive:
                raise
            dec = self.plan_failure(vs, exc, know)
        else:
            if survive:
                self.core.plan_failed.pop(vs.vehicle, None)
        label = dec.used if dec.mode in ("plan", "warmup", "fallback-identification") else dec.mode
        return dec, label or rule.name

    def plan_failure(self, vs: VehicleState, exc: Exception, know) -> Decision:
        """The fallback of a plan of ``vs`` that raised ``exc`` (:meth:`decision`): counted,
        a health reason, its traceback logged at once or once PLAN_FAILED_LOG_INTERVAL has
        passed since the last (with how many failed meanwhile)."""
        first = (str(exc).strip().splitlines() or [""])[0]
        reason = f"{type(exc).__name__}: {first}" if first else type(exc).__name__
        self.core.counters["plan.failed"] += 1
        self.core.plan_failed[vs.vehicle] = reason
        now = self.core.clock()
        if now - self._plan_failed_logged >= PLAN_FAILED_LOG_INTERVAL:
            more = (f" ({self._plan_failed_unlogged} more failed since the last such message)"
                    if self._plan_failed_unlogged else "")
            log.error("vehicle %d: the plan failed (%s): the fallback heading is sent%s", vs.vehicle, reason, more,
                      exc_info=exc)
            self._plan_failed_logged, self._plan_failed_unlogged = now, 0
        else:
            self._plan_failed_unlogged += 1
        return planner_error_decision(know)

    def moved_since_pose(self, vs: VehicleState) -> tuple[float, float] | None:
        """How far ``vs`` drove, by its telemetry, since the estimator's latest pose of it
        (:meth:`VehicleState.moved_since_pose`; as the intake's rule, below MIN_MOVE of a step
        it has not moved): its next step is scored from where it is, as its target is offset
        from its newest sample (:meth:`ServiceCore._choose`). After a hand-back that is the operator's
        drive; after a re-plan for want of a bearing, the move made."""
        track = self.core.est.tracks.get(vs.vehicle)
        return None if track is None else vs.moved_since_pose(track.last, MIN_MOVE * self.core._step())
