"""The mission's step and covariance budgets: when a vehicle, or the mission, is done (the one idea here).

``max_steps`` a vehicle (a step whose completing bearing is staged counts: the coming update
counts it), ``covariance_budget`` m the source's largest standard deviation: met, the vehicle
is ``done``, and with every vehicle done (or out) the mission completes. A budget changed at
run time (a ``config`` write) is judged here too: lowered, the vehicles at or over it are done
at once (:meth:`StepBudget.over`); raised, those done for want of steps take part again
(:meth:`StepBudget.under_again`). :class:`StepBudget` is the part of
:class:`~robustloc.service.vehicles.VehicleControl` that does it; it keeps no state of its own.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from robustloc.service.states import Link, Mission, Phase

if TYPE_CHECKING:
    from robustloc.service.vehicles import VehicleState

#: VehicleControl's lines: its parts log under its name
log = logging.getLogger("robustloc.service.vehicles")


class StepBudget:
    """The budgets of a service (``core``: the :class:`~robustloc.service.core.ServiceCore`
    that owns it; its config, vehicles, mission, estimate, staged events and mission changes)."""

    def __init__(self, core: Any) -> None:
        self._core = core

    def check(self, vs: VehicleState) -> None:
        """After a step of ``vs`` was counted: is it done, is the mission (covariance budget met,
        or every vehicle done)?"""
        core = self._core
        if core.config.max_steps and vs.steps >= core.config.max_steps:
            vs.phase = Phase.DONE
        if core.mission == Mission.COMPLETED:
            return   # a step whose bearing came after the end (a lowered budget): counted, nothing more
        snap = core.snapshot
        if (core.config.covariance_budget > 0 and snap is not None and snap.observable
                and math.sqrt(max(np.linalg.eigvalsh(snap.source_cov)[-1], 0.0)) <= core.config.covariance_budget):
            def done() -> None:
                for other in core.vehicles.values():
                    other.phase = Phase.DONE

            core._set_mission(Mission.COMPLETED,
                              f"covariance budget met: sigma_max <= {core.config.covariance_budget} m", then=done)
            return
        self.check_completion()

    def over(self, n: int) -> tuple[list[VehicleState], str | None]:
        """If ``max_steps`` were lowered to ``n``: the vehicles that have done that many steps
        or more, done at once with no further step (the one each may be driving to is left
        unfinished), and the mission's completion reason when that leaves no vehicle to
        drive, else None. Changes nothing: the change is journaled first."""
        core = self._core
        if not n or core.mission not in (Mission.RUNNING, Mission.PAUSED, Mission.STOPPED):
            return [], None
        # a step whose bearing is staged is done: the coming update counts it
        staged = self.staged_steps()
        steps = {vs.vehicle: vs.steps + (vs.vehicle in staged) for vs in core.vehicles.values()}
        over = [vs for vs in core.vehicles.values() if steps[vs.vehicle] >= n and vs.phase != Phase.OUT]
        left = [o for o in core.vehicles.values() if o not in over and o.phase not in (Phase.DONE, Phase.OUT)]
        if not over or left:
            return over, None
        done = ", ".join(f"vehicle {vs.vehicle}: {steps[vs.vehicle]}" for vs in over)
        out = [o.vehicle for o in core.vehicles.values() if o.phase == Phase.OUT]
        below = any(steps[vs.vehicle] > n for vs in over)
        return over, (f"step budget lowered to {n} steps per vehicle, {'below' if below else 'at'} the steps done "
                      f"({done})" + (f" (vehicles {out} rebooted and left)" if out else ""))

    def staged_steps(self) -> set[int]:
        """The vehicles whose step's completing bearing is staged (the coming update counts the step)."""
        return {v for kind, v, ev in self._core._staged if kind == "bearing" and ev["completes_step"]}

    def under_again(self, now: float) -> None:
        """After ``max_steps`` was raised (or made 0, no budget) in a mission that is not over:
        each vehicle done for want of steps, with fewer done than the new budget, takes part
        again as a restart on the journal finds it (:meth:`Recovery._restore`): a step whose
        bearing is staged is completing (the coming update counts it), the move a lowered
        budget left unfinished goes on (arrived, or its target sent again), otherwise it is
        planned. Only while the mission runs, and only a vehicle the service drives, is
        commanded (:meth:`VehicleControl._resume_vehicle`); an operator's stays the operator's,
        a paused or stopped mission's goes on at its ``resume`` or ``start``."""
        core = self._core
        n = core.config.max_steps
        if core.mission not in (Mission.RUNNING, Mission.PAUSED, Mission.STOPPED):
            return
        staged = self.staged_steps()
        again = [vs for vs in core.vehicles.values()
                 if vs.phase == Phase.DONE and (not n or vs.steps + (vs.vehicle in staged) < n)]
        for vs in again:
            if vs.vehicle in staged:
                vs.phase = Phase.COMPLETING
            elif vs.target is not None:
                vs.phase, vs.resends = Phase.MOVING, 0
                core._check_arrival(vs, now)
            else:
                vs.phase = Phase.IDLE
            log.info("vehicle %d: step budget raised to %s: %s again", vs.vehicle, n or "none", vs.phase)
            if vs.link == Link.READY and core.mission == Mission.RUNNING:
                core._resume_vehicle(vs, now)

    def check_completion(self) -> None:
        """Every vehicle done (or out), one at least done: the mission completes."""
        core = self._core
        phases = [o.phase for o in core.vehicles.values()]
        if Phase.DONE in phases and all(p in (Phase.DONE, Phase.OUT) for p in phases):
            out = [o.vehicle for o in core.vehicles.values() if o.phase == Phase.OUT]
            core._set_mission(Mission.COMPLETED, f"step budget met: {core.config.max_steps} steps per vehicle"
                              + (f" (vehicles {out} rebooted and left)" if out else ""))
