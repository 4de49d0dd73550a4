"""The service's step: estimation, planning and commanding, with no I/O.

:class:`ServiceCore` is driven by one worker thread (``service.daemon``) that hands it
decoded inputs — bearing payloads, MAVLink messages from each vehicle, config and
mission requests, clock ticks — and gives it an :class:`Outputs` object to publish and
send through. Its parts, one module each:

- :mod:`~robustloc.service.intake`: a bearing's validation, association and reordering;
- :mod:`~robustloc.service.vehicles`: the link and mission state machines;
- :mod:`~robustloc.service.recovery`: restore and replan from the journal;
- :mod:`~robustloc.service.api`: the queryables;
- :mod:`~robustloc.service.waits`, :mod:`~robustloc.service.plan_gate`,
  :mod:`~robustloc.service.decisions`, :mod:`~robustloc.service.estimator_warnings`
  (composed: ``waits``, ``plan_gate``, ``decisions``, ``estimator_warnings``): how long an
  input was waited for net of the backlogs, who is planned now, the decision rule's call
  for a vehicle, the estimator's warnings;
- here: the step itself (:meth:`ServiceCore.flush`: journal, update, decide, command)
  and the clock (:meth:`ServiceCore.tick`).

Everything it accepts goes to the :class:`~robustloc.service.journal.Journal` *before* it
is acted on; headings come from the one decision rule, ``graphs.policy.next_heading``.
"""

from __future__ import annotations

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
from robustloc.graphs.policy import Decision
from robustloc.scenario_files import arrival_tolerance
from robustloc.service.api import ServiceApi
from robustloc.service.config import ServiceConfig
from robustloc.service.decisions import Decisions
from robustloc.service.estimator_warnings import EstimatorWarnings
from robustloc.service.heap import TRIM_EVERY, trim_heap
from robustloc.service.history import spill_beside
from robustloc.service.intake import BearingIntake
from robustloc.service.journal import Journal
from robustloc.service.plan_gate import PlanGate
from robustloc.service.recovery import ProgressHook, Recovery, apply_event, estimator_config, journaled_plan
from robustloc.service.vehicles import ATTITUDE_WALL_GRACE, Control, Link, M, Mission, Phase, VehicleControl, VehicleState
from robustloc.service.waits import InputWaits

log = logging.getLogger(__name__)

MAX_REJECTIONS = 50
#: s: within a burst, at most one diagnostics message per rejection key this often; the
#: first refusal of a burst is published at once, the rest carry their count (``suppressed``)
DIAGNOSTICS_INTERVAL = 0.1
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
        #: the decision rule's calls for the vehicles (:class:`Decisions`)
        self.decisions = Decisions(self)
        self.vehicles = {v: VehicleState(v) for v in config.vehicles}
        #: the world frame's geodetic origin: the first accepted EKF origin, which vehicle sent it,
        #: and whether it came from the journal (a restart's, :meth:`Recovery._restore`)
        self.world_frame_origin: tuple[float, float, float] | None = None
        self.world_origin_from: int | None = None
        self.world_origin_restored = False
        self.mav = M.MAVLink(None, srcSystem=config.system_id, srcComponent=config.component_id)
        self.counters: Counter = Counter()
        #: how long a vehicle's input was waited for, net of the backlogs; who is planned now
        self.waits, self.plan_gate = InputWaits(self), PlanGate(self)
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
        self._transport_defaults()
        self.input_behind = False   # read at each tick: no new command to any vehicle while True
        self.closing = False        # shutting down: a held round is journaled, nothing planned
        self.bearing_keys = PayloadKeys(config.bearing_key, config.vehicles) if config.bearing_key else None
        #: vehicle -> why its latest plan failed (the planner raised; the fallback heading was
        #: sent), until a plan of it works again: health's reason (:meth:`Decisions.decision`)
        self.plan_failed: dict[int, str] = {}
        with gate_restarts_counted():   # the journal's own, warned of when they were made
            self._restore()
        #: the estimator's warnings, from here on (the gate restarts the journal replayed are not warned of)
        self.estimator_warnings = EstimatorWarnings(self)
        if self.mission == Mission.IDLE and config.autostart:
            # started by the first vehicle's heartbeat (:meth:`_on_heartbeat`), not before
            self.mission_reason = AUTOSTART_WAITING

    def _transport_defaults(self) -> None:
        """What the transport (service.daemon) tells the core, until it sets its own: nothing
        heard, never behind, no frame undecoded or untaken."""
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

    def flush(self, now: float, force: bool = False) -> None:
        """Apply the staged events, run one estimator update, plan every idle vehicle (in
        turn, each seeing the others' pending moves), and only then publish and command.
        With ``rounds`` the staged events wait until the round is complete
        (:meth:`PlanGate.round_open`; ``force``: not) and go in vehicle by vehicle, in the order of
        ``vehicles`` (each vehicle's in the order they came).

        Write-ahead with the fsync off the critical path: the staged events and the update
        marker (with the planning inputs, :meth:`PlanGate.plan_from`) are made durable by the
        journal's writer process *while* the estimator and the planner compute here
        (:meth:`Journal.append_many_async`); nothing is sent before they are durable.
        The plans are deferred into the next transaction: they are a function of what is
        already durable, and a restart that finds them missing recomputes them
        (:meth:`_replan`). A crash before the write leaves no trace outside."""
        if not self._staged:
            return
        if not force and self.plan_gate.round_open(now):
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
        plan_from = self.plan_gate.plan_from(now)
        if plan_from:
            marker["plan_from"] = plan_from
        batch = staged + [("update", None, marker)]
        durable = self.journal.append_many_async(batch)
        with gate_restarts_counted():   # said here, by time (:meth:`EstimatorWarnings.say_gate_restarts`)
            snap, refused, decisions = self._compute(batch, now)
        self.estimator_warnings.say_gate_restarts(self.clock())   # (the update may have taken a while since now)
        self.estimator_warnings.say_bearing_residual(self.clock())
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
        decisions = [(vs, self._choose(vs)) for vs in self.vehicles.values() if self.plan_gate.can_plan(vs, now)]
        self.timings["compute_ms"] = 1e3 * (time.perf_counter() - t0)
        return snap, refused, decisions

    def _step(self) -> float:
        return self.config.step or self.mission_model.step

    def _tolerance(self) -> float:
        return arrival_tolerance(self._step(), self.config.arrival_tolerance)

    def _decide(self, vs: VehicleState) -> Plan:
        """Choose the vehicle's next target and take it as pending (in memory only)."""
        return self._plan_message(vs, self._choose(vs))

    def _choose(self, vs: VehicleState) -> tuple:
        """:meth:`_decide` up to the target (the vehicle's target, heading and phase set):
        what :meth:`_plan_message` makes the Plan of. A step's flush sends the target
        before it builds the Plan, which only its journal row and its publication need."""
        t0, cpu0 = time.perf_counter(), time.thread_time()
        dec, criterion = self.decisions.decision(vs, survive=True)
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
        vs.handback_at = None   # planned on what came before the hand-back (InputWaits.drained_to_handback)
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
        if not self.plan_gate.can_plan(vs, now, blind=True):
            return
        if vs.starved(self.config.max_moves_without_bearing):
            self.own_changes.hold_for_bearings(vs, now)
            return
        plan = self._decide(vs)
        self.journal.append("plan", journaled_plan(plan), vehicle=vs.vehicle)
        self._act(vs, plan, now)

    def plan(self, vs: VehicleState, config: ServiceConfig | None = None,
             rng: np.random.Generator | None = None) -> tuple[float, str, float]:
        """The next heading of ``vs`` by the decision rule (:meth:`Decisions.plan`)."""
        return self.decisions.plan(vs, config, rng)

    def decision(self, vs: VehicleState, config: ServiceConfig | None = None,
                 rng: np.random.Generator | None = None, survive: bool = False) -> tuple[Decision, str]:
        """:meth:`plan`'s decision and its label (:meth:`Decisions.decision`)."""
        return self.decisions.decision(vs, config, rng, survive)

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
        (:meth:`InputWaits.waited`); the mission's end (``on_complete``) is sent at once."""
        self.input_behind = self.behind_until() == math.inf
        if not self.input_behind:   # its answer would only queue behind the backlog
            self.asks.origins(now)
            self.asks.telemetry_rates(now)
            self.asks.failsafe_params(now)
        if self._suppressed:
            self.publish_suppressed()
        self.estimator_warnings.say_gate_restarts(now)
        for vs in self.vehicles.values():
            self._judge_silence(vs, now)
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
                    self.waits.waited(vs.target_wall, now) > self.config.arrival_timeout:
                if vs.resends < self.config.max_resends:
                    vs.resends += 1
                    self._send_target(vs, now, resend=True)
                else:
                    self.reject("mission", f"vehicle {vs.vehicle} did not reach its target after "
                                           f"{vs.resends} re-sends: re-planning")
                    vs.phase, vs.target = Phase.IDLE, None
                    self._plan_and_send(vs, now)
            elif vs.phase == Phase.AWAITING_BEARING and \
                    self.waits.waited(vs.arrival_wall, now) > self.config.bearing_timeout:
                self.reject("mission", f"vehicle {vs.vehicle}: no bearing {self.config.bearing_timeout} s after "
                                       "arrival: re-planning")
                vs.phase, vs.target = Phase.IDLE, None
                self._plan_and_send(vs, now)
            elif vs.phase == Phase.IDLE:
                self._plan_and_send(vs, now)
        self.flush(now)

    def _judge_silence(self, vs: VehicleState, now: float) -> None:
        """``vs``'s link is lost once no heartbeat of it arrived for heartbeat_timeout s, as
        waited for net of the backlogs (:class:`InputWaits`): journaled when the service may
        drive it, counted, refused on diagnostics."""
        # its last heartbeat's arrival, not when the worker took it: a heartbeat that queued
        # behind a backlog was heard when it arrived. The link's undecoded frames first, then
        # the stamp (InputWaits.heartbeat_undecoded: the thread may drain its inbox between the two)
        undecoded, waiting = self.undelivered_since(vs.vehicle), self.heartbeats_waiting(vs.vehicle)
        heard = self.heard_at(vs)
        if heard is not None and waiting:   # heartbeats that arrived, not decoded yet: not a silence
            heard = self.waits.heard_through(waiting, heard)
        if heard is not None and vs.link not in (Link.LOST, Link.REBOOTED) and \
                self.waits.waited(heard, now) > self.config.heartbeat_timeout and \
                not self.waits.heartbeat_undecoded(undecoded, heard, now):
            if vs.control == Control.SERVICE:
                # every loss of a vehicle the service may drive: a restart must know the outage
                # began before it (lost_at_restart) and judge its first heartbeat against what
                # was heard before the loss (:meth:`OwnChanges.journal_lost`)
                self.own_changes.journal_lost(vs, f"heartbeat lost for {now - heard:.1f} s")
            vs.link, vs.configure_commands, vs.lost_heard = Link.LOST, 0, heard
            self.counters["vehicle.heartbeat_lost"] += 1
            self.reject("vehicle", f"vehicle {vs.vehicle} heartbeat lost for {now - heard:.1f} s: "
                                   "commanding stopped")
