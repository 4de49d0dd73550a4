"""The service's step: estimation, planning and commanding, with no I/O.

:class:`ServiceCore` is driven by one worker thread (``service.daemon``) that hands it
decoded inputs — bearing payloads, MAVLink messages from each vehicle, config and
mission requests, clock ticks — and gives it an :class:`Outputs` object to publish and
send through. Its parts, one module each:

- :mod:`~robustloc.service.intake`: a bearing's validation, association and reordering;
- :mod:`~robustloc.service.vehicles`: the link and mission state machines;
- :mod:`~robustloc.service.recovery`: restore and replan from the journal;
- :mod:`~robustloc.service.api`: the queryables;
- here: the step itself (:meth:`ServiceCore.flush`: journal, update, decide, command)
  and the clock (:meth:`ServiceCore.tick`).

Everything it accepts goes to the :class:`~robustloc.service.journal.Journal` *before* it
is acted on; headings come from the one decision rule, ``graphs.policy.next_heading``.
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from robustloc.bridges.messages import Diagnostics, Estimate, MessageError, Plan, Rejection
from robustloc.bridges.signing import PayloadKeys
from robustloc.errors import InputError, RobustlocError, one_line
from robustloc.graphs.estimator import EstimateSnapshot, gate_restarts_counted, make_estimator
from robustloc.graphs.policy import Decision, knowledge_from_estimator, next_heading, parse_rule, planner_error_decision
from robustloc.scenario_files import arrival_tolerance
from robustloc.service.api import ServiceApi
from robustloc.service.config import ServiceConfig
from robustloc.service.heap import TRIM_EVERY, trim_heap
from robustloc.service.history import spill_beside
from robustloc.service.intake import MIN_MOVE, BearingIntake
from robustloc.service.journal import Journal
from robustloc.service.recovery import ProgressHook, Recovery, apply_event, estimator_config, journaled_plan
from robustloc.service.vehicles import ATTITUDE_WALL_GRACE, Control, Link, M, Mission, Phase, VehicleControl, VehicleState

log = logging.getLogger(__name__)

MAX_REJECTIONS = 50
#: s: within a burst, at most one diagnostics message per rejection key this often; the
#: first refusal of a burst is published at once, the rest carry their count (``suppressed``)
DIAGNOSTICS_INTERVAL = 0.1
#: s between two warnings that the estimator restarted from its records because the gate refused
#: most new bearings (a sustained outlier stream restarts it every few bearings): the first at
#: once, the next, with how many came meanwhile, once this has passed (``estimator.restarts``
#: counts every one)
GATE_WARNING_INTERVAL = 60.0
#: s between two warnings that the bearings' residual calls their told std wrong (the global
#: test of graphs.variance, re-read as the bearings grow): the first at once, then at most
#: one a this often while it still does; health's ``bearing_residual`` has it at every read
BEARING_RESIDUAL_WARNING_INTERVAL = 60.0
#: s between two logged tracebacks of a plan that raised an error nobody expected (a numeric
#: failure in the planner, a bug): the first at once, the next, with how many failed
#: meanwhile, once this has passed (``plan.failed`` counts every one)
PLAN_FAILED_LOG_INTERVAL = 60.0
#: the reason of an idle mission that autostart will start when a vehicle is heard
AUTOSTART_WAITING = "autostart: waiting for a vehicle's heartbeat"


class Outputs(Protocol):
    def publish(self, topic: str, payload: bytes) -> None: ...   # "estimate" | "plan" | "diagnostics"
    #: a pymavlink message to the vehicle; False when withheld, not sent (another service on
    #: the prefix: neither commands), None or True when sent
    def send(self, vehicle: int, msg: Any) -> bool | None: ...
    def commands_sent(self) -> None: ...   # a target was handed over: let it go out before anything else




def estimate_message(snap: EstimateSnapshot, wall: float, **extra: Any) -> Estimate:
    """The Estimate message of an estimator snapshot at ``wall`` (s since the epoch);
    ``extra``: criterion, criterion_value, timings. Observable only with a source and a
    finite covariance."""
    known = snap.known_cov
    cov = None if known is None else tuple(tuple(float(c) for c in row) for row in known)
    return Estimate(step=snap.step, time=wall,
                    source=None if snap.source is None else tuple(float(c) for c in snap.source),
                    source_cov=cov, poses={v: tuple(p) for v, p in snap.poses.items()},
                    observable=bool(snap.observable and snap.source is not None and cov is not None),
                    reason=snap.reason, **extra)

def shown_candidates(dec: Decision, n: int) -> dict[str, tuple]:
    """The Plan fields ``candidates`` / ``candidate_scores`` of a decision: every k-th heading
    of the planner's grid, k = ceil(grid / n), with its score (None where not finite); none
    when ``n`` is 0 or the decision did not plan."""
    if n <= 0 or dec.candidates is None:
        return {}
    k = -(-dec.candidates.size // n)
    scores = dec.candidate_scores[::k]
    return {"candidates": tuple(dec.candidates[::k].tolist()),
            "candidate_scores": tuple(float(v) if math.isfinite(v) else None for v in scores.tolist())}


class ServiceCore(BearingIntake, VehicleControl, Recovery, ServiceApi):
    """Single-threaded service logic (see module docstring). A journal that holds a mission
    is restored from here (:meth:`Recovery._restore`); ``restore_progress`` is told how far
    that has got (:class:`~robustloc.service.recovery.RestoreProgress`)."""

    def __init__(self, config: ServiceConfig, journal: Journal, outputs: Outputs,
                 clock=time.monotonic, restore_progress: ProgressHook | None = None) -> None:
        self.config = config
        self.restore_progress = restore_progress
        self.journal = journal
        self.out = outputs
        self.clock = clock
        self.mission_model = config.mission()
        #: where the estimator's and the intake's older rows go: an unlinked file beside the journal
        self.history = spill_beside(journal.path)
        self.est = make_estimator(config.estimator, estimator_config(config), self.history)
        self._rule_rng = np.random.default_rng()   # the random baseline's draws only
        self.vehicles = {v: VehicleState(v) for v in config.vehicles}
        #: the world frame's geodetic origin: the first accepted EKF origin, which vehicle sent it,
        #: and whether it came from the journal (a restart's, :meth:`Recovery._restore`)
        self.world_frame_origin: tuple[float, float, float] | None = None
        self.world_origin_from: int | None = None
        self.world_origin_restored = False
        self.mav = M.MAVLink(None, srcSystem=config.system_id, srcComponent=config.component_id)
        self.counters: Counter = Counter()
        self._start_vehicle_control()   # its parts (VehicleControl), before the restore below
        #: the newest refusals, each checked once when made: diagnostics carries them as they are
        self.rejections: deque[Rejection] = deque(maxlen=MAX_REJECTIONS)
        #: see DIAGNOSTICS_INTERVAL (0: a message for every refusal)
        self.diagnostics_interval = DIAGNOSTICS_INTERVAL
        self._diagnosed: dict[str, float] = {}   # rejection key -> clock s of its last message
        self._suppressed: Counter = Counter()     # rejection key -> refusals not published since
        self.mission = Mission.IDLE
        self.mission_reason = ""
        self.snapshot = None
        self.last_plan: dict[int, Plan] = {}
        self._unshown: dict[int, Decision] = {}   # vehicle -> decision whose candidates its plan awaits
        self.timings: dict[str, float] = {}
        self.last_update_wall: float | None = None
        #: Unix time (s) the journal stamped the snapshot's update with: the estimate's ``time``
        self.snapshot_wall: float | None = None
        self.started_wall = clock()
        self._staged: list[tuple[str, int | None, dict]] = []
        self._received: float | None = None   # perf_counter of the first input of the coming step
        self.counter_sources: list = []   # callables -> {name: count}, merged into diagnostics
        #: vehicle -> when (clock s) its autopilot's heartbeat last arrived, set by the transport
        #: (service.daemon) before the heartbeat queues: the link's liveness, whatever the backlog
        self.heard: dict[int, float] = {}
        #: the transport's push-back: () -> math.inf while the service is behind on its input,
        #: else the clock s it last caught up (-inf: never behind); set by service.daemon
        self.behind_until = lambda: -math.inf
        #: vehicle -> when (clock s) the oldest of its link's frames not yet decoded and handed on
        #: arrived, None when none waits (MavlinkLink.undelivered_since); set by service.daemon
        self.undelivered_since: Callable[[int], float | None] = lambda _vehicle: None
        #: (vehicle) -> the arrival (clock s) of its oldest frame not taken yet by the worker: on its
        #: link's thread or in the worker's queue (worker.CommandOrder.untaken_since), None when
        #: none; set by service.daemon
        self.untaken_since: Callable[[int], float | None] = lambda _vehicle: None
        #: the arrivals (clock s, oldest first) of the vehicle's autopilot heartbeats that came
        #: and are not decoded yet (MavlinkLink.undelivered_heartbeats); set by service.daemon
        self.heartbeats_waiting: Callable[[int], tuple[float, ...]] = lambda _vehicle: ()
        self.input_behind = False   # read at each tick: no new command to any vehicle while True
        self.closing = False        # shutting down: a held round is journaled, nothing planned
        self.bearing_keys = PayloadKeys(config.bearing_key, config.vehicles) if config.bearing_key else None
        #: vehicle -> why its latest plan failed (the planner raised; the fallback heading was
        #: sent), until a plan of it works again: health's reason (:meth:`decision`)
        self.plan_failed: dict[int, str] = {}
        self._plan_failed_logged, self._plan_failed_unlogged = -math.inf, 0
        with gate_restarts_counted():   # the journal's own, warned of when they were made
            self._restore()
        #: the estimator's gate restarts already warned of (or replayed), and when the last warning was
        self._gate_said, self._gate_warned = int(getattr(self.est, "restarts", 0)), -math.inf
        self._residual_warned = -math.inf   # when the bearing residual was last warned of
        if self.mission == Mission.IDLE and config.autostart:
            # started by the first vehicle's heartbeat (:meth:`_on_heartbeat`), not before
            self.mission_reason = AUTOSTART_WAITING

    def reject(self, key: str, reason: str, publish: bool = True) -> None:
        """Count a refused input under ``rejected.<key>`` and keep its reason; ``publish``:
        on diagnostics, at once if ``key`` had no message for ``diagnostics_interval`` s,
        else coalesced into the next (:meth:`publish_suppressed`)."""
        self.counters[f"rejected.{key}"] += 1
        reason = one_line(reason)   # what a sender chose is named, not echoed: 50 of these go in each message
        self.rejections.append(Rejection(key=key, reason=reason, time=time.time()))
        log.info("rejected %s: %s", key, reason)
        if not publish:
            return
        now = self.clock()
        if now - self._diagnosed.get(key, -math.inf) >= self.diagnostics_interval:
            self._diagnosed[key] = now
            self.publish_diagnostics()
        else:
            self._suppressed[key] += 1

    def publish_suppressed(self) -> None:
        """Publish the refusals coalesced so far once their key's interval has passed (from
        :meth:`tick`): the count of each and its newest reason reach diagnostics about
        ``diagnostics_interval`` s after the burst (plus the worker's tick, or the update it
        is running), however long it lasts."""
        now = self.clock()
        if any(now - self._diagnosed.get(k, -math.inf) >= self.diagnostics_interval for k in self._suppressed):
            self.publish_diagnostics()

    def all_counters(self) -> dict[str, int]:
        """The counters diagnostics carries: the service's own, the graph estimator's and
        every ``counter_sources``' (without building the message)."""
        counters = dict(self.counters)
        for name in ("outliers", "restarts", "resolves", "regates", "qr_switches"):   # the graph estimator's own counts
            if getattr(self.est, name, 0):
                counters[f"estimator.{name}"] = int(getattr(self.est, name))
        for source in self.counter_sources:
            counters.update(source())
        return counters

    def diagnostics(self) -> Diagnostics:
        return Diagnostics(counters=self.all_counters(), last_rejections=tuple(self.rejections), component="service",
                           time=time.time(), suppressed=dict(self._suppressed))

    def publish_diagnostics(self) -> None:
        """Publish the diagnostics now; it carries (and clears) the coalesced refusals, and
        starts a new interval for each key whose count it carries."""
        message = self.diagnostics()
        if self._suppressed:
            now = self.clock()
            for key in self._suppressed:
                self._diagnosed[key] = now
            self._suppressed.clear()
        try:
            self.out.publish("diagnostics", message.to_bytes())
        except RobustlocError as exc:  # never let diagnostics take the worker down
            log.warning("cannot publish diagnostics: %s", exc)

    def say_gate_restarts(self, now: float, force: bool = False) -> None:
        """Warn that the estimator restarted from its records because the gate refused most
        new bearings (its estimate, not the data, was wrong): the first restart at once, then
        at most one line every GATE_WARNING_INTERVAL s (clock ``now``) with how many came
        since the last line (from the update that made them, or the tick once the interval
        has passed; ``force``: now, as the service stops), so a sustained outlier stream
        cannot flood the log. Every restart is counted all the same (``estimator.restarts``
        on diagnostics)."""
        total = int(getattr(self.est, "restarts", 0))
        n = total - self._gate_said
        if n <= 0 or (now - self._gate_warned < GATE_WARNING_INTERVAL and not force):
            return
        if self._gate_warned == -math.inf:
            log.warning("the gate refused most new bearings: the estimate restarted from its records "
                        "(estimator.restarts %d; the next such warnings are held back %.0f s and said in one line)",
                        total, GATE_WARNING_INTERVAL)
        else:
            held = f"{n - 1} warning{'s' if n > 2 else ''} held back; " if n > 1 else ""
            log.warning("the gate refused most new bearings: the estimate restarted from its records %d time%s "
                        "since the last such warning %.0f s ago (%sestimator.restarts %d)",
                        n, "s" if n > 1 else "", now - self._gate_warned, held, total)
        self._gate_said, self._gate_warned = total, now

    def say_bearing_residual(self, now: float) -> None:
        """Warn when the estimator's latest global test of the bearings (health's
        ``bearing_residual``) calls them noisier or less noisy than told: at once, then at
        most once every BEARING_RESIDUAL_WARNING_INTERVAL s (clock ``now``) while it still does."""
        vt = getattr(self.est, "variance_test", None)
        if vt is None or vt.verdict == "consistent" or now - self._residual_warned < BEARING_RESIDUAL_WARNING_INTERVAL:
            return
        p = vt.p_over if vt.verdict == "noisier than told" else vt.p_under
        if vt.verdict == "less noisy than told":
            effect = "the published covariance is larger than the bearings warrant"
        elif self.config.covariance_scale == "residual":
            effect = f"the published covariance is scaled by {vt.covariance_factor:.3g} (covariance_scale residual)"
        else:
            effect = "the published covariance is too small (covariance_scale model)"
        log.warning("the bearings are %s: the variance factor of their %s is %.3g over %d degrees of freedom "
                    "(chi-square p %.2g under the told std), their std about %.2g x the told one; %s: check the "
                    "bearing noise of the scenario and the sensor (docs/science.md)",
                    vt.verdict, vt.statistic, vt.factor, vt.dof, p, math.sqrt(vt.factor), effect)
        self._residual_warned = now

    def _plan_from(self, now: float) -> dict[str, list[float]]:
        """The vehicles that will be planned after the coming update (idle or completing a
        step, ready, mission running) and the telemetry sample each plans from: journaled
        with the update, they make the plans a function of the journal (:meth:`_replan`)."""
        if self.mission != Mission.RUNNING:
            return {}
        if self.input_behind or self.closing:   # no plan while behind or closing (:meth:`_can_plan`)
            return {}
        looking = {v for kind, v, _ev in self._staged if kind == "bearing"}
        return {str(vs.vehicle): list(vs.telemetry[-1]) for vs in self.vehicles.values()
                if vs.phase in (Phase.IDLE, Phase.COMPLETING) and vs.link == Link.READY and vs.telemetry
                and self._drained_to_handback(vs, now) and self._looked(vs, now, staged=True)
                and (vs.vehicle in looking or not vs.starved(self.config.max_moves_without_bearing))}

    def _round_open(self, now: float, steps: bool = True) -> bool:
        """``rounds``: the coming update (and any plan) waits for a vehicle the service drives
        that has not reported this round: ``steps``, one with a target out and no completing
        bearing staged (the tick's arrival and bearing timeouts bound that wait); or, until
        ``bearing_timeout`` s after the first vehicle became ready, one not yet ready or
        without its first look. Then every vehicle decides in turn on the update of the whole
        round, as the comparison's lockstep rounds (sim.compare_run)."""
        if not self.config.rounds or self.mission != Mission.RUNNING:
            return False
        first_ready = min((vs.ready_wall for vs in self.vehicles.values() if vs.link == Link.READY), default=now)
        looks = now - first_ready <= self.config.bearing_timeout
        for vs in self.vehicles.values():
            if vs.control != Control.SERVICE or vs.phase in (Phase.DONE, Phase.OUT) \
                    or vs.link in (Link.LOST, Link.REBOOTED):
                continue
            if steps and vs.phase in (Phase.MOVING, Phase.AWAITING_BEARING) and vs.link == Link.READY:
                return True
            if looks and vs.phase == Phase.IDLE and (vs.link != Link.READY or (
                    vs.bearings_used == 0 and vs.last_bearing_time == -math.inf)):
                return True
        return False

    def flush(self, now: float, force: bool = False) -> None:
        """Apply the staged events, run one estimator update, plan every idle vehicle (in
        turn, each seeing the others' pending moves), and only then publish and command.
        With ``rounds`` the staged events wait until the round is complete
        (:meth:`_round_open`; ``force``: not) and go in vehicle by vehicle, in the order of
        ``vehicles`` (each vehicle's in the order they came).

        Write-ahead with the fsync off the critical path: the staged events and the update
        marker (with the planning inputs, :meth:`_plan_from`) are made durable by the
        journal's writer process *while* the estimator and the planner compute here
        (:meth:`Journal.append_many_async`); nothing is sent before they are durable.
        The plans are deferred into the next transaction: they are a function of what is
        already durable, and a restart that finds them missing recomputes them
        (:meth:`_replan`). A crash before the write leaves no trace outside."""
        if not self._staged:
            return
        if not force and self._round_open(now):
            return
        received, self._received = self._received, None
        t0 = time.perf_counter()
        if received is not None:
            self.timings["ingest_ms"] = 1e3 * (t0 - received)
        staged, self._staged = self._staged, []
        if self.config.rounds:   # a round's reports vehicle by vehicle, whatever order they came in
            staged.sort(key=lambda e: self.config.vehicles.index(e[1]))
        n_bearings = sum(1 for kind, _v, _e in staged if kind == "bearing")
        marker: dict[str, Any] = {"bearings": n_bearings}
        plan_from = self._plan_from(now)
        if plan_from:
            marker["plan_from"] = plan_from
        batch = staged + [("update", None, marker)]
        durable = self.journal.append_many_async(batch)
        with gate_restarts_counted():   # said here, by time (:meth:`say_gate_restarts`)
            snap, refused, decisions = self._compute(batch, now)
        self.say_gate_restarts(self.clock())   # (the update may have taken a while since now)
        self.say_bearing_residual(self.clock())
        seqs = durable.result()
        self.snapshot_wall = durable.wall
        self.timings["journal_ms"] = self.journal.last_write_ms
        self.timings["flush_ms"] = 1e3 * (time.perf_counter() - t0)
        for vs, _chosen in decisions:   # targets first: they are what the loop latency is made of
            self._send_target(vs, now)
        if decisions and received is not None:
            self.timings["service_ms"] = 1e3 * (time.perf_counter() - received)
        if decisions:
            decisions = [(vs, self._shown(self._plan_message(vs, c))) for vs, c in decisions]
            self.journal.defer([("plan", vs.vehicle, journaled_plan(p)) for vs, p in decisions])
        for i, why in refused:
            self.reject("estimator", f"refused journal #{seqs[i]}: {why}", publish=False)
        if snap is not None and snap.failure:
            self.counters["estimator.failures"] += 1
            self.reject("estimator", snap.failure, publish=False)
        for _vs, plan in decisions:
            self.out.publish("plan", plan.to_bytes())
        self.publish_estimate()
        if self.counters["updates"] % TRIM_EVERY == 0:   # after the outputs: off the loop's latency
            t1 = time.perf_counter()
            trim_heap()
            self.timings["trim_ms"] = 1e3 * (time.perf_counter() - t1)

    def _compute(self, batch: list[tuple[str, int | None, dict]], now: float):
        """The step's computation (no output): apply ``batch``, update, complete steps,
        check budgets, decide. Returns (snapshot, refused [(index, why)], decisions)."""
        t0 = time.perf_counter()
        snap = None
        completed: list[VehicleState] = []
        refused: list[tuple[int, str]] = []
        for i, (kind, v, ev) in enumerate(batch):
            try:
                out = apply_event(self.est, (kind, ev))
            except InputError as exc:  # journaled, and refused the same way on replay
                refused.append((i, f"{kind}: {exc}"))
                continue
            if out is not None:
                snap = out
            if kind == "odometry":
                self.counters["odometry.accepted"] += 1
            elif kind == "bearing":
                self.counters["bearing.accepted"] += 1
                self.vehicles[v].bearings_used += 1
                if ev["completes_step"]:
                    completed.append(self.vehicles[v])
        self.timings["update_ms"] = 1e3 * (time.perf_counter() - t0)
        self.counters["updates"] += 1
        self.snapshot = snap
        self.last_update_wall = now
        for vs in self.vehicles.values():
            if vs.phase == Phase.NO_BEARINGS and vs.bearings_used > vs.bearings_at_plan:
                self.own_changes.unhold(vs, "a bearing of its own came")
        for vs in completed:
            vs.steps += 1
            vs.phase, vs.target, vs.arrival_time = Phase.IDLE, None, None
        for vs in completed:
            self.step_budget.check(vs)
        decisions = [(vs, self._choose(vs)) for vs in self.vehicles.values() if self._can_plan(vs, now)]
        self.timings["compute_ms"] = 1e3 * (time.perf_counter() - t0)
        return snap, refused, decisions

    def _step(self) -> float:
        return self.config.step or self.mission_model.step

    def _tolerance(self) -> float:
        return arrival_tolerance(self._step(), self.config.arrival_tolerance)

    def _can_plan(self, vs: VehicleState, now: float, blind: bool = False) -> bool:
        """``vs`` is to be planned now; ``blind``: even if it has already made
        ``max_moves_without_bearing`` moves in a row without a new bearing (then
        :meth:`_plan_and_send` holds it instead). Not while a bearing of its own is staged:
        the coming update applies it, then plans the vehicle on it (:meth:`flush`; a hand-back
        or a re-plan between the two would miss it). Not after a hand-back before its frames from
        before it are taken (:meth:`_drained_to_handback`: the target is offset from the newest
        sample). With rounds, nothing is planned beside a round held open (its flush plans
        them all) nor before every vehicle's first look (the first round)."""
        return (vs.phase == Phase.IDLE and vs.link == Link.READY and vs.control == Control.SERVICE
                and self.mission == Mission.RUNNING and bool(vs.telemetry) and self._drained_to_handback(vs, now)
                and not self.input_behind and not self.closing
                and not any(kind == "bearing" and v == vs.vehicle for kind, v, _ev in self._staged)
                and self._looked(vs, now) and (blind or not vs.starved(self.config.max_moves_without_bearing))
                and not (self.config.rounds and (self._staged or self._round_open(now, steps=False))))

    def _waited(self, since: float, now: float) -> float:
        """Clock s waited for a vehicle's input since ``since``, not counting the time the
        service was behind on its input after it (:attr:`behind_until`: that input may be
        held upstream by its own push-back), at most ``backlog_grace`` s of it."""
        return now - max(since, min(self.behind_until(), since + self.config.backlog_grace))

    def _heartbeat_undecoded(self, oldest: float | None, heard: float, now: float) -> bool:
        """A heartbeat that arrived in time may still wait on its link's thread (its inbox
        deep: a burst, a thread short of CPU): a frame that arrived before ``heard`` +
        heartbeat_timeout is not decoded yet. Its frames are decoded in arrival order, so once
        every one of them is, a silence past the timeout is sure. Held at most
        ``backlog_grace`` s past the timeout, as the service's own backlog (:meth:`_waited`).

        ``oldest`` is the link's :attr:`undelivered_since` read *before* ``heard``: every
        heartbeat that arrived before it was then decoded, so ``heard`` is at least as new as
        each of them. Read the other way round, the thread may drain its inbox between the two
        (a heartbeat read, then nothing undecoded) and a stale ``heard`` is judged silent."""
        return self._undecoded_by(oldest, heard + self.config.heartbeat_timeout, now)

    def _heard_through(self, waiting: tuple[float, ...], heard: float) -> float:
        """The last heartbeat known to have arrived with no silence of heartbeat_timeout
        since ``heard``: ``heard``, or a later one among ``waiting`` (the arrivals, oldest
        first, of heartbeats that came and wait undecoded on the link's thread, read *before*
        ``heard`` as for :meth:`_heartbeat_undecoded`), each within heartbeat_timeout of the
        one before. The vehicle was not silent then, however long the service itself was
        behind (its worker in a long update, its link's thread waiting for room in the queue);
        its silence counts from there. Read from the frames' headers only: one that turns out
        bad is dropped when its turn comes and leaves ``waiting`` then."""
        for arrived in waiting[bisect.bisect_right(waiting, heard):]:
            if arrived > heard + self.config.heartbeat_timeout:
                break
            heard = arrived
        return heard

    def _undecoded_before(self, vs: VehicleState, deadline: float, now: float) -> bool:
        """A frame of ``vs`` that arrived before ``deadline`` (clock s) is not decoded yet on
        its link's thread (:attr:`undelivered_since`): what a verdict due at ``deadline``
        waits for may be among them. True at most ``backlog_grace`` s past the deadline."""
        return self._undecoded_by(self.undelivered_since(vs.vehicle), deadline, now)

    def _undecoded_by(self, oldest: float | None, deadline: float, now: float) -> bool:
        """The frame that arrived at ``oldest`` (clock s; None: none waits), not decoded yet,
        came before ``deadline``, and ``now`` is at most ``backlog_grace`` s past it."""
        return oldest is not None and oldest <= deadline and now - deadline <= self.config.backlog_grace

    def _drained_to_handback(self, vs: VehicleState, now: float) -> bool:
        """Every frame of ``vs`` that arrived before its operator handed it back (live,
        :attr:`VehicleState.handback_at`) has been taken: none waits undecoded on its link's
        thread nor in the worker's queue (:attr:`untaken_since`), so its newest telemetry
        sample is where it was then, or since. A resume waits for those frames only so long
        (worker.CommandOrder) and the vehicle, GUIDED and armed, is ready at once: its samples
        at rest may still wait behind it, and its first move is offset from the newest sample
        (:meth:`_choose`). True when nothing is awaited, and at most ``backlog_grace`` s past
        the hand-back (as the service's own backlog, :meth:`_undecoded_by`)."""
        return vs.handback_at is None or not self._undecoded_by(self.untaken_since(vs.vehicle), vs.handback_at, now)

    def _looked(self, vs: VehicleState, now: float, staged: bool = False) -> bool:
        """The vehicle's first look before its first move: the estimator has a bearing of
        its own (the decision rule turns from it; ``staged``: or one is staged for the
        coming update), or it has waited ``bearing_timeout`` s for one since it became
        ready (then the rule keeps its heading)."""
        return (vs.bearings_used > 0 or (staged and vs.last_bearing_time > -math.inf)
                or now - vs.ready_wall > self.config.bearing_timeout)

    def _decide(self, vs: VehicleState) -> Plan:
        """Choose the vehicle's next target and take it as pending (in memory only)."""
        return self._plan_message(vs, self._choose(vs))

    def _choose(self, vs: VehicleState) -> tuple:
        """:meth:`_decide` up to the target (the vehicle's target, heading and phase set):
        what :meth:`_plan_message` makes the Plan of. A step's flush sends the target
        before it builds the Plan, which only its journal row and its publication need."""
        t0, cpu0 = time.perf_counter(), time.thread_time()
        dec, criterion = self.decision(vs, survive=True)
        heading, score = dec.heading, dec.score
        self.timings["plan_ms"] = 1e3 * (time.perf_counter() - t0)
        # CPU time of this thread: what the plan costs, whatever else the machine runs
        self.timings["plan_cpu_ms"] = cpu = 1e3 * (time.thread_time() - cpu0)
        self.timings["plan_cpu_ms_max"] = max(self.timings.get("plan_cpu_ms_max", 0.0), cpu)
        cur = vs.telemetry[-1]
        r = self._step()
        target = (cur[1] + r * math.cos(heading), cur[2] + r * math.sin(heading))
        if not (math.isfinite(target[0]) and math.isfinite(target[1])):   # as the Plan refuses it: before any change
            raise MessageError(f"plan: field 'target' must be finite, got {target!r} (heading {heading!r})")
        step = vs.steps   # this vehicle's step the move starts, 0-based (Plan.step)
        if self.config.plan_candidates:
            self._unshown[vs.vehicle] = dec   # its scored grid: :meth:`_shown`, once the target is sent
        vs.target, vs.heading, vs.phase, vs.resends = target, heading, Phase.MOVING, 0
        vs.handback_at = None   # planned on what came before the hand-back (_drained_to_handback)
        vs.count_plan()
        return step, heading, criterion, score, cur[0]

    def _plan_message(self, vs: VehicleState, chosen: tuple) -> Plan:
        """The Plan of a choice of :meth:`_choose` (also kept as the vehicle's last plan)."""
        step, heading, criterion, score, t = chosen
        plan = Plan(vehicle=vs.vehicle, step=step, heading=heading, target=(vs.target[0], vs.target[1], 0.0),
                    criterion=criterion, score=score if math.isfinite(score) else 0.0, time=t)
        self.last_plan[vs.vehicle] = plan
        return plan

    def _shown(self, plan: Plan) -> Plan:
        """``plan`` with the scored candidates a view draws (``plan_candidates``), attached
        after its target was sent: building and encoding them is no part of the loop's
        latency (the journal never keeps them, :func:`journaled_plan`)."""
        dec = self._unshown.pop(plan.vehicle, None)
        if dec is None:
            return plan
        plan = dataclasses.replace(plan, **shown_candidates(dec, self.config.plan_candidates))
        self.last_plan[plan.vehicle] = plan
        return plan

    def _act(self, vs: VehicleState, plan: Plan, now: float) -> None:
        """Command the vehicle with a journaled plan, then publish it (the target first:
        it is what the loop latency is made of)."""
        self._send_target(vs, now)
        self.out.publish("plan", self._shown(plan).to_bytes())

    def _plan_and_send(self, vs: VehicleState, now: float) -> None:
        """Plan ``vs`` and send its target, or hold it if that would be one move too many
        without a new bearing (every re-plan, and the first move without a first look, goes
        through here)."""
        if not self._can_plan(vs, now, blind=True):
            return
        if vs.starved(self.config.max_moves_without_bearing):
            self.own_changes.hold_for_bearings(vs, now)
            return
        plan = self._decide(vs)
        self.journal.append("plan", journaled_plan(plan), vehicle=vs.vehicle)
        self._act(vs, plan, now)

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
        c = config or self.config
        rule = parse_rule(c.criterion, guard=c.guard, candidates=c.candidates, refine=c.refine)
        # other vehicles' pending moves: their targets, measured there as predicted (not one an
        # operator has: what it does is no step of the service's, and the move is given up)
        others = [o for o in self.vehicles.values()
                  if o is not vs and o.target is not None and o.phase in (Phase.MOVING, Phase.AWAITING_BEARING)
                  and o.control == Control.SERVICE]
        sc = self.mission_model
        know = knowledge_from_estimator(self.est, self.snapshot, vs.vehicle, rule, step=self._step(),
                                        motion=sc.motion_noise, bearing_std=sc.bearing_std,
                                        model_sigma=sc.model_sigma, pending=[o.target for o in others],
                                        pending_vehicles=[o.vehicle for o in others],
                                        steps_left=max(c.max_steps - vs.steps, 1) if c.max_steps else None,
                                        moved=self._moved_since_pose(vs))
        try:
            dec = next_heading(know, rule, self._rule_rng if rng is None else rng)
        except Exception as exc:  # noqa: BLE001 - a long-running service outlives one plan's failure
            if not survive:
                raise
            dec = self._plan_failure(vs, exc, know)
        else:
            if survive:
                self.plan_failed.pop(vs.vehicle, None)
        label = dec.used if dec.mode in ("plan", "warmup", "fallback-identification") else dec.mode
        return dec, label or rule.name

    def _plan_failure(self, vs: VehicleState, exc: Exception, know) -> Decision:
        """The fallback of a plan of ``vs`` that raised ``exc`` (:meth:`decision`): counted,
        a health reason, its traceback logged at once or once PLAN_FAILED_LOG_INTERVAL has
        passed since the last (with how many failed meanwhile)."""
        first = (str(exc).strip().splitlines() or [""])[0]
        reason = f"{type(exc).__name__}: {first}" if first else type(exc).__name__
        self.counters["plan.failed"] += 1
        self.plan_failed[vs.vehicle] = reason
        now = self.clock()
        if now - self._plan_failed_logged >= PLAN_FAILED_LOG_INTERVAL:
            more = (f" ({self._plan_failed_unlogged} more failed since the last such message)"
                    if self._plan_failed_unlogged else "")
            log.error("vehicle %d: the plan failed (%s): the fallback heading is sent%s", vs.vehicle, reason, more,
                      exc_info=exc)
            self._plan_failed_logged, self._plan_failed_unlogged = now, 0
        else:
            self._plan_failed_unlogged += 1
        return planner_error_decision(know)

    def _moved_since_pose(self, vs: VehicleState) -> tuple[float, float] | None:
        """How far ``vs`` drove, by its telemetry, since the estimator's latest pose of it
        (:meth:`VehicleState.moved_since_pose`; as the intake's rule, below MIN_MOVE of a step
        it has not moved): its next step is scored from where it is, as its target is offset
        from its newest sample (:meth:`_choose`). After a hand-back that is the operator's
        drive; after a re-plan for want of a bearing, the move made."""
        track = self.est.tracks.get(vs.vehicle)
        return None if track is None else vs.moved_since_pose(track.last, MIN_MOVE * self._step())

    def publish_estimate(self) -> None:
        snap = self.snapshot
        if snap is None:
            return
        plan_scores = [p.score for p in self.last_plan.values()]
        wall = time.time() if self.snapshot_wall is None else self.snapshot_wall
        est = estimate_message(snap, wall, criterion=self.config.criterion,
                               criterion_value=plan_scores[-1] if plan_scores else None, timings=dict(self.timings),
                               origin=self.world_origin())
        self.out.publish("estimate", est.to_bytes())

    def world_origin(self) -> tuple[float, float, float] | None:
        """The geodetic point (lat deg, lon deg, alt m) of the world frame's (0, 0): the
        first EKF origin a vehicle sent, kept (the vehicles share one local frame, and it
        does not move) and journaled (a restart restores it), None before any has
        (:meth:`OriginWatch.on_origin`)."""
        return self.world_frame_origin

    def tick(self, now: float) -> None:
        """Periodic work: heartbeat loss, command retries, arrival and bearing timeouts, the
        vehicles' EKF origins and telemetry rates, the coalesced diagnostics.

        While the service is behind on its input (its queue full: the transport holds
        inputs upstream, a vehicle's heartbeat, acks and an operator's mode change among
        them) it sends a vehicle nothing but its heartbeat (no plan, re-send, GUIDED/arm
        retry or request) until it has caught up, and a vehicle's silence is counted only
        from the catch-up, at most ``backlog_grace`` s later than its last heartbeat
        (:meth:`_waited`); the mission's end (``on_complete``) is sent at once."""
        self.input_behind = self.behind_until() == math.inf
        if not self.input_behind:   # its answer would only queue behind the backlog
            self.asks.origins(now)
            self.asks.telemetry_rates(now)
            self.asks.failsafe_params(now)
        if self._suppressed:
            self.publish_suppressed()
        self.say_gate_restarts(now)
        for vs in self.vehicles.values():
            # its last heartbeat's arrival, not when the worker took it: a heartbeat that queued
            # behind a backlog was heard when it arrived. The link's undecoded frames first, then
            # the stamp (_heartbeat_undecoded: the thread may drain its inbox between the two)
            undecoded, waiting = self.undelivered_since(vs.vehicle), self.heartbeats_waiting(vs.vehicle)
            heard = self.heard_at(vs)
            if heard is not None and waiting:   # heartbeats that arrived, not decoded yet: not a silence
                heard = self._heard_through(waiting, heard)
            if heard is not None and vs.link not in (Link.LOST, Link.REBOOTED) and \
                    self._waited(heard, now) > self.config.heartbeat_timeout and \
                    not self._heartbeat_undecoded(undecoded, heard, now):
                if vs.control == Control.SERVICE:
                    # every loss of a vehicle the service may drive: a restart must know the outage
                    # began before it (lost_at_restart) and judge its first heartbeat against what
                    # was heard before the loss (:meth:`OwnChanges.journal_lost`)
                    self.own_changes.journal_lost(vs, f"heartbeat lost for {now - heard:.1f} s")
                vs.link, vs.configure_commands, vs.lost_heard = Link.LOST, 0, heard
                self.counters["vehicle.heartbeat_lost"] += 1
                self.reject("vehicle", f"vehicle {vs.vehicle} heartbeat lost for {now - heard:.1f} s: "
                                       "commanding stopped")
            if vs.boot_like is not None:
                self.reboot_watch.judge_boot_like(vs, now)
            if vs.link == Link.CONFIGURING:
                self._configure(vs, now)
            if not vs.registered and vs.first_position is not None and vs.link != Link.REBOOTED and \
                    not self.input_behind and now - vs.first_position_wall >= ATTITUDE_WALL_GRACE:
                self._register_without_heading(vs, now)
            self._release_held(vs, now)
            if vs.link != Link.READY or self.mission != Mission.RUNNING or self.input_behind:
                continue
            self.destination_watch.watch_lapse(vs, now)
            if vs.reports.gate is not None:
                # after an outage, its reported destination before any target (_send_target): no
                # arrival or bearing timeout meanwhile; when the wait ends without a report, DestinationWatch.gate_open decides
                if not self.destination_watch.gate_open(vs, now):
                    continue
                if vs.resume_pending:
                    self._retry_withheld(vs, now)
                    continue
            if vs.phase == Phase.MOVING and vs.telemetry and \
                    self._waited(vs.target_wall, now) > self.config.arrival_timeout:
                if vs.resends < self.config.max_resends:
                    vs.resends += 1
                    self._send_target(vs, now, resend=True)
                else:
                    self.reject("mission", f"vehicle {vs.vehicle} did not reach its target after "
                                           f"{vs.resends} re-sends: re-planning")
                    vs.phase, vs.target = Phase.IDLE, None
                    self._plan_and_send(vs, now)
            elif vs.phase == Phase.AWAITING_BEARING and \
                    self._waited(vs.arrival_wall, now) > self.config.bearing_timeout:
                self.reject("mission", f"vehicle {vs.vehicle}: no bearing {self.config.bearing_timeout} s after "
                                       "arrival: re-planning")
                vs.phase, vs.target = Phase.IDLE, None
                self._plan_and_send(vs, now)
            elif vs.phase == Phase.IDLE:
                self._plan_and_send(vs, now)
        self.flush(now)
