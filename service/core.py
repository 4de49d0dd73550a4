"""The service's brain: estimation, planning and the mission state machine, with no I/O.

:class:`ServiceCore` is driven by one worker thread (``service.daemon``) that hands it
decoded inputs — bearing payloads, MAVLink messages from each vehicle, config and
mission requests, clock ticks — and gives it an :class:`Outputs` object to publish and
send through. Everything it accepts goes to the :class:`~robustloc.service.journal.Journal`
*before* it is acted on, and the estimator is driven only through :func:`apply_event`,
so replaying a journal (:func:`replay_events`) rebuilds exactly the live state.

Mission controller, per vehicle (ArduPilot Rover conventions)::

    waiting (no heartbeat) -> configuring (DO_SET_MODE GUIDED, ARM, retried until the
    heartbeat shows GUIDED + armed) -> ready -> [a first bearing of its own, or
    bearing_timeout] -> moving (SET_POSITION_TARGET_LOCAL_NED,
    type_mask 3580) -> awaiting-bearing (arrived within tolerance) -> [bearing: update]
    -> plan the next step (graphs.policy.next_heading) ... -> done (step or covariance budget met)

    heartbeat lost for heartbeat_timeout -> lost: stop commanding, report; heartbeat
    back -> configuring again (GCS failsafe may have put it in HOLD) -> resend the target.

Bearing/pose association: each vehicle's LOCAL_POSITION_NED (its odometry belief, in
``time_boot_ms``) is kept in a short history; a bearing stamped ``t`` (s, vehicle clock)
is attached to the belief at ``t``: a new pose (odometry step from the last pose) when
the vehicle moved, else the last pose. A bearing newer than the newest telemetry is held
until telemetry reaches its time (Zenoh keys are not ordered against each other); an
older one within ``reorder_window`` s is attached to the pose at its time; older than
that it is rejected with a counted reason.
"""

from __future__ import annotations

import bisect
import json
import logging
import math
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from robustloc.bridges.messages import Bearing, Diagnostics, Estimate, MessageError, Plan
from robustloc.errors import ConfigError, InputError, RobustlocError
from robustloc.graphs.estimator import EstimatorConfig, make_estimator
from robustloc.graphs.models import wrap_angle
from robustloc.graphs.policy import knowledge_from_estimator, next_heading, parse_rule
from robustloc.service.config import RUNTIME_KEYS, ServiceConfig
from robustloc.service.journal import Journal, JournalError, JournalEvent

log = logging.getLogger(__name__)

M = mavlink2
GUIDED = 15
POSITION_ONLY_MASK = 3580
MISSION_STATES = ("idle", "running", "paused", "stopped", "completed")
MAX_REJECTIONS = 50
FUTURE_TOLERANCE = 5.0  # s a bearing may lead the vehicle's newest telemetry before it is refused
DUPLICATE_MEMORY = 8_192  # accepted-bearing keys kept per vehicle for the duplicate check
HOLD_TIMEOUT = 0.5      # s wall a bearing waits for telemetry to reach its time
MAX_EARLY = 256         # bearings kept per vehicle before its first position
MIN_MOVE = 1e-3         # fraction of a step below which telemetry jitter is not a move (no odometry)
MAX_PAYLOAD = 64 * 1024  # bytes of a bearing or request payload; larger ones are refused unparsed
MAX_COORDINATE = 1e7    # m: |x|, |y| of LOCAL_POSITION_NED beyond this are implausible (Earth ~6.4e6 m)
MAX_TELEMETRY_JUMP = 3600.0  # s a telemetry sample may lead the previous one (while the link is up)
REBOOT_CONFIRM = 2.0    # s wall of telemetry only behind the newest sample before it counts as a reboot
REBOOT_SAMPLES = 3      # ... and at least this many samples (a re-delivered burst is neither)


class Outputs(Protocol):
    def publish(self, topic: str, payload: bytes) -> None: ...   # "estimate" | "plan" | "diagnostics"
    def send(self, vehicle: int, msg: Any) -> None: ...          # a pymavlink message to the vehicle
    def commands_sent(self) -> None: ...   # a target was handed over: let it go out before anything else


# ------------------------------------------------------------------------------ estimator glue

def estimator_config(config: ServiceConfig) -> EstimatorConfig:
    sc = config.scenario_obj()
    return EstimatorConfig(bearing_std=sc.bearing_std, motion=sc.motion_noise, lag=config.lag)


def apply_event(est, ev: JournalEvent | tuple[str, dict]):
    """Apply one journaled event to an estimator; returns the snapshot of an ``update``.

    The live service and ``replay`` both go through here, so they make the same calls in
    the same order. An event the estimator refuses raises InputError in both.
    """
    kind, p = (ev.kind, ev.payload) if isinstance(ev, JournalEvent) else ev
    if kind == "vehicle":
        est.add_vehicle(int(p["vehicle"]), tuple(p["start"]))
    elif kind == "odometry":
        est.add_odometry(int(p["vehicle"]), tuple(p["displacement"]), float(p["heading"]))
    elif kind == "bearing":
        est.add_bearing(int(p["vehicle"]), float(p["azimuth"]), frame=p["frame"], sigma=float(p["sigma"]),
                        pose_index=int(p["pose_index"]))
    elif kind == "update":
        return est.update()
    return None


def journaled_estimator_config(events, config: ServiceConfig) -> ServiceConfig:
    """``config`` with the estimator settings (estimator, lag, scenario) the
    journal's first run was started with, when it recorded them: the graph a replay
    builds is then the live one whatever the defaults are now."""
    for ev in events:
        kind, p = (ev.kind, ev.payload) if isinstance(ev, JournalEvent) else ev
        if kind == "config" and isinstance(p.get("estimator"), dict):
            try:
                return config.with_changes(p["estimator"])
            except ConfigError as exc:
                log.warning("journaled estimator settings ignored: %s", exc)
            break
    return config


def replay_events(events, config: ServiceConfig):
    """Rebuild an estimator from journal events; returns (estimator, snapshots)."""
    est = make_estimator(config.estimator, estimator_config(config))
    snaps = []
    for ev in events:
        try:
            snap = apply_event(est, ev)
        except InputError as exc:
            log.warning("journal event %s refused on replay: %s", getattr(ev, "seq", "?"), exc)
            continue
        if snap is not None:
            snaps.append(snap)
    return est, snaps


# ------------------------------------------------------------------------------ per-vehicle state

@dataclass
class VehicleState:
    vehicle: int
    link: str = "waiting"            # waiting | configuring | ready | lost | rebooted
    phase: str = "idle"              # idle | moving | awaiting-bearing | done | out (rebooted)
    hb_wall: float | None = None
    mode: int | None = None
    armed: bool = False
    last_command_wall: float = -math.inf
    telemetry: deque = field(default_factory=lambda: deque(maxlen=4096))   # (t s, x, y)
    yaw: float = 0.0
    registered: bool = False
    pose_times: list = field(default_factory=list)   # vehicle clock s of each pose
    pose_belief: list = field(default_factory=list)  # believed (x, y) of each pose
    target: tuple[float, float] | None = None
    heading: float | None = None
    target_wall: float = 0.0
    resends: int = 0
    arrival_time: float | None = None
    arrival_wall: float = 0.0
    ready_wall: float = 0.0          # wall when the link last became ready
    bearings_used: int = 0           # its bearings the estimator took (its first look is one)
    steps: int = 0
    last_bearing_time: float = -math.inf
    held: list = field(default_factory=list)        # (wall, Bearing) waiting for telemetry
    plan_time: float | None = None   # vehicle time of a target restored from the journal
    early: list = field(default_factory=list)   # Bearings received before the first position
    resume_pending: bool = False     # restored target: resume on the first telemetry sample
    back_since: float | None = None  # wall of the first of the samples on a restarted clock
    clock_checked: bool = True       # False: no command until a telemetry sample shows the clock went on
    back_count: int = 0
    suspect: list = field(default_factory=list)   # Bearings that came while the telemetry was behind
    accepted: dict = field(default_factory=dict)    # (time, azimuth) -> time, duplicate check
    _prune_at: int = 4096
    #   (pruned to the reorder window: anything older is refused as out of order anyway)

    def remember(self, key: tuple, t: float, window: float) -> None:
        """Record an accepted bearing's key for the duplicate check; forget those older
        than the reorder window (refused as out of order anyway) and, past
        DUPLICATE_MEMORY keys, the oldest (8x the 1 024 samples a publisher's
        cache can re-deliver), so memory stays bounded at any bearing rate."""
        self.accepted[hash(key)] = t
        if len(self.accepted) > DUPLICATE_MEMORY:
            del self.accepted[next(iter(self.accepted))]
        if len(self.accepted) > self._prune_at:
            horizon = max(self.last_bearing_time, t) - window - 1e-6
            self.accepted = {k: v for k, v in self.accepted.items() if v >= horizon}
            self._prune_at = max(4096, 2 * len(self.accepted))   # amortised O(1)

    def seen(self, key: tuple) -> bool:
        return hash(key) in self.accepted

    @property
    def telemetry_time(self) -> float:
        return self.telemetry[-1][0] if self.telemetry else -math.inf

    @property
    def newest_time(self) -> float:
        """Vehicle clock s of the newest sample known: live telemetry, else (just after a
        restart of ours) the newest journaled pose."""
        return self.telemetry_time if self.telemetry else self.pose_times[-1] if self.pose_times else -math.inf

    def belief_at(self, t: float) -> tuple[float, float] | None:
        """Believed (x, y) at vehicle time t: the newest telemetry sample at or before t
        (scanned from the newest end: bearings are nearly always recent, so O(1))."""
        if not self.telemetry:
            return None
        for s in reversed(self.telemetry):
            if s[0] <= t + 1e-9:
                return (s[1], s[2])
        s = self.telemetry[0]
        return (s[1], s[2])

    def to_dict(self, now: float) -> dict[str, Any]:
        return {
            "link": self.link, "phase": self.phase, "mode": self.mode, "armed": self.armed,
            "heartbeat_age": None if self.hb_wall is None else round(now - self.hb_wall, 3),
            "steps": self.steps, "target": self.target, "heading": self.heading,
            "position": list(self.telemetry[-1][1:]) if self.telemetry else None,
            "poses": len(self.pose_times),
        }


# ------------------------------------------------------------------------------ the core

class ServiceCore:
    """Single-threaded service logic (see module docstring)."""

    def __init__(self, config: ServiceConfig, journal: Journal, outputs: Outputs,
                 clock=time.monotonic) -> None:
        self.config = config
        self.journal = journal
        self.out = outputs
        self.clock = clock
        self.scenario = config.scenario_obj()
        self.est = make_estimator(config.estimator, estimator_config(config))
        self._rule_rng = np.random.default_rng()   # the random baseline's draws only
        self.vehicles = {v: VehicleState(v) for v in config.vehicles}
        self.mav = M.MAVLink(None, srcSystem=config.system_id, srcComponent=config.component_id)
        self.counters: Counter = Counter()
        self.rejections: deque = deque(maxlen=MAX_REJECTIONS)
        self.mission = "idle"
        self.mission_reason = ""
        self.snapshot = None
        self.last_plan: dict[int, Plan] = {}
        self.timings: dict[str, float] = {}
        self.last_update_wall: float | None = None
        self.started_wall = clock()
        self._staged: list[tuple[str, int | None, dict]] = []
        self._received: float | None = None   # perf_counter of the first input of the coming step
        self.counter_sources: list = []   # callables -> {name: count}, merged into diagnostics
        self._restore()
        if self.mission == "idle" and config.autostart:
            self._set_mission("running", "autostart")

    # -- journal ---------------------------------------------------------------------
    def _restore(self) -> None:
        """Rebuild from an existing journal: estimator, per-vehicle poses and steps, the
        runtime config, the mission state and each vehicle's last unfinished target."""
        events = list(self.journal.events())
        if not events:
            self.journal.append("config", {"config": self.config.runtime_dict(), "reason": "start",
                                           "estimator": self.config.estimator_dict()})
            return
        plan_from: dict[str, list[float]] = {}   # planning inputs of the last update ...
        planned: set[int] = set()                # ... and the vehicles planned after it
        completing: list[VehicleState] = []      # vehicles whose step the next update completes
        completed: list[VehicleState] = []       # ... and those the last update completed
        for ev in events:
            p = ev.payload
            if ev.kind == "config":
                try:   # keys of another version (not runtime settings now) are left out
                    known = {k: v for k, v in p["config"].items() if k in RUNTIME_KEYS}
                    self.config = self.config.with_changes(known, runtime_only=True)
                except ConfigError as exc:
                    log.warning("journal config event %d ignored: %s", ev.seq, exc)
                continue
            if ev.kind == "mission":
                self.mission, self.mission_reason = p["state"], p.get("reason", "")
                continue
            v = ev.vehicle
            vs = self.vehicles.get(v) if v is not None else None
            if ev.kind == "plan" and vs is not None:
                vs.target, vs.heading = tuple(p["target"][:2]), p["heading"]
                vs.phase, vs.plan_time = "moving", float(p["time"])
                self.last_plan[v] = Plan.from_dict(p)
                planned.add(v)
                continue
            try:
                snap = apply_event(self.est, ev)
            except InputError as exc:
                log.warning("journal event %d refused on restore: %s", ev.seq, exc)
                continue
            if snap is not None:
                self.snapshot = snap
            if ev.kind == "update":
                plan_from, planned = p.get("plan_from", {}), set()
                completed, completing = completing, []
            if vs is None:
                continue
            if ev.kind == "vehicle":
                vs.registered = True
                vs.pose_times, vs.pose_belief = [p["time"]], [tuple(p["start"][:2])]
            elif ev.kind == "odometry":
                vs.pose_times.append(p["time"])
                vs.pose_belief.append(tuple(p["belief"]))
            elif ev.kind == "bearing":
                vs.bearings_used += 1
                vs.last_bearing_time = max(vs.last_bearing_time, p["time"])
                vs.remember((p["time"], p["azimuth_raw"]), p["time"], self.config.reorder_window)
                if p.get("completes_step"):
                    vs.steps += 1
                    vs.phase, vs.target, vs.plan_time = "idle", None, None
                    completing.append(vs)
        for vs in self.vehicles.values():
            if self.config.max_steps and vs.steps >= self.config.max_steps:
                vs.phase = "done"
        if plan_from and not planned:
            self._replan(plan_from, completed)
        self.journal.append("config", {"config": self.config.runtime_dict(), "reason": "restart",
                                       "estimator": self.config.estimator_dict()})
        log.info("restored from journal %s: %d events, %d bearings, mission %s", self.journal.path,
                 len(events), len(self.est.bearings), self.mission)

    def _replan(self, plan_from: dict[str, list[float]], completed: list["VehicleState"]) -> None:
        """The journal ends with an update whose plans were not yet written (they are
        deferred, see :meth:`flush`) although the targets may have been sent: make the
        same decisions again from the same inputs (budgets, then each vehicle in turn
        from the telemetry sample journaled with the update) and journal them."""
        if self.mission != "running":
            return
        for vs in completed:
            self._check_budgets(vs)
        plans = []
        for vs in self.vehicles.values():
            sample = plan_from.get(str(vs.vehicle))
            if sample is None or vs.phase != "idle" or self.mission != "running":
                continue
            vs.telemetry.append(tuple(float(c) for c in sample))
            try:
                plan = self._decide(vs)
            finally:
                vs.telemetry.clear()   # live telemetry only from the vehicle
            vs.plan_time = plan.time
            plans.append(("plan", vs.vehicle, plan.to_dict()))
        if plans:
            self.journal.append_many(plans)
            self.counters["restore.replanned"] += len(plans)
            log.info("restore: recomputed %d plan(s) of the last update", len(plans))

    def _set_mission(self, state: str, reason: str) -> None:
        self.journal.append("mission", {"state": state, "reason": reason})
        self.mission, self.mission_reason = state, reason
        log.info("mission %s: %s", state, reason)

    # -- diagnostics -----------------------------------------------------------------
    def reject(self, key: str, reason: str, publish: bool = True) -> None:
        self.counters[f"rejected.{key}"] += 1
        self.rejections.append({"key": key, "reason": reason, "time": time.time()})
        log.info("rejected %s: %s", key, reason)
        if publish:
            self.publish_diagnostics()

    def diagnostics(self) -> Diagnostics:
        counters = dict(self.counters)
        for source in self.counter_sources:
            counters.update(source())
        return Diagnostics(counters=counters, last_rejections=list(self.rejections))

    def publish_diagnostics(self) -> None:
        try:
            self.out.publish("diagnostics", self.diagnostics().to_bytes())
        except RobustlocError as exc:  # never let diagnostics take the worker down
            log.warning("cannot publish diagnostics: %s", exc)

    # -- inputs ----------------------------------------------------------------------
    def handle_bearing_payload(self, key_vehicle: int | None, payload: bytes, now: float,
                               received: float | None = None) -> None:
        """A sample on ``<prefix>/<vehicle>/bearing``: decode, check, hold or process.
        ``received``: ``time.perf_counter()`` when the transport delivered it (for the
        ``ingest_ms`` / ``service_ms`` timings of the step it starts)."""
        if received is not None and self._received is None:
            self._received = received
        if len(payload) > MAX_PAYLOAD:
            self.reject("bearing", f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
            return
        try:
            b = Bearing.from_bytes(payload)
        except MessageError as exc:
            self.reject("bearing", f"undecodable: {exc}")
            return
        vs = self.vehicles.get(b.vehicle)
        if vs is None:
            self.reject("bearing", f"unknown vehicle {b.vehicle}")
            return
        if vs.link == "rebooted":
            self.reject("bearing", f"vehicle {b.vehicle} rebooted: its bearings are not used", publish=False)
            return
        if key_vehicle is not None and key_vehicle != b.vehicle:
            self.reject("bearing", f"vehicle {b.vehicle} published on vehicle {key_vehicle}'s key")
            return
        if not vs.registered:
            # valid but early (Zenoh keys are not ordered against each other): kept until the
            # vehicle's first position, at most MAX_EARLY of them
            if len(vs.early) >= MAX_EARLY:
                self.reject("bearing", f"vehicle {b.vehicle} has no position yet ({MAX_EARLY} bearings waiting)")
                return
            vs.early.append(b)
            self.counters["bearing.before_position"] += 1
            return
        self._check_bearing(vs, b, now)

    def _check_bearing(self, vs: VehicleState, b: Bearing, now: float) -> None:
        if vs.seen((b.time, b.azimuth)):
            # a re-delivery (Zenoh history after a restart, a retransmission): already journaled
            self.counters["bearing.already_journaled"] += 1
            return
        if any(h.time == b.time and h.azimuth == b.azimuth for _w, h in vs.held):
            self.counters["bearing.already_held"] += 1
            return
        # until live telemetry arrives (just after a restart) the newest journaled pose is the reference
        ref = vs.newest_time
        if b.time > ref + FUTURE_TOLERANCE:
            self.reject("bearing", f"timestamp {b.time:.3f} s is {b.time - ref:.1f} s ahead of "
                                   f"vehicle {b.vehicle}'s telemetry")
            return
        if b.time < vs.last_bearing_time - self.config.reorder_window:
            self.reject("bearing", f"out of order by {vs.last_bearing_time - b.time:.3f} s "
                                   f"> reorder window {self.config.reorder_window} s")
            return
        if b.time < vs.pose_times[0] - self.config.reorder_window:
            self.reject("bearing", f"timestamp {b.time:.3f} s predates vehicle {b.vehicle}'s first position "
                                   f"({vs.pose_times[0]:.3f} s)")
            return
        if vs.back_since is not None:
            # the telemetry is behind its newest sample: the clock may have restarted, and
            # then this bearing's time means nothing on the track; decided when it resolves
            if len(vs.suspect) >= MAX_EARLY:
                self.reject("bearing", f"vehicle {b.vehicle}'s telemetry is behind its newest sample "
                                       f"({MAX_EARLY} bearings waiting)")
                return
            vs.suspect.append(b)
            self.counters["bearing.suspect"] += 1
            return
        if b.time > vs.telemetry_time + 1e-9:
            vs.held.append((now, b))
            self.counters["bearing.held"] += 1
            return
        self._stage(vs, b)

    def _release_held(self, vs: VehicleState, now: float, force: bool = False) -> None:
        if not vs.held or not vs.telemetry:   # no live telemetry yet: nothing to attach a pose to
            return
        keep = []
        for wall, b in sorted(vs.held, key=lambda wb: wb[1].time):
            if b.time <= vs.telemetry_time + 1e-9 or force or now - wall > HOLD_TIMEOUT:
                self._stage(vs, b)
            else:
                keep.append((wall, b))
        vs.held = keep

    def _stage(self, vs: VehicleState, b: Bearing) -> None:
        """Accept a checked bearing: associate it with a pose and stage its journal events
        (odometry step if the vehicle moved, then the bearing); :meth:`flush` makes them
        durable in one transaction and only then applies them."""
        v = vs.vehicle
        if b.time < vs.pose_times[-1] - 1e-9:
            # late but within the window: the pose at its time
            k = max(bisect.bisect_right(vs.pose_times, b.time + 1e-9) - 1, 0)
        else:
            belief = vs.belief_at(b.time) or vs.pose_belief[-1]
            last = vs.pose_belief[-1]
            d = (belief[0] - last[0], belief[1] - last[1])
            # below 0.1 % of a step the vehicle has not moved: a sub-micron odometry factor
            # makes the graph indeterminate (GTSAM), so the bearing joins the last pose
            if math.hypot(*d) > MIN_MOVE * max(self._step(), 1e-9):
                ev = {"vehicle": v, "displacement": list(d), "heading": math.atan2(d[1], d[0]), "time": b.time,
                      "belief": list(belief)}
                self._staged.append(("odometry", v, ev))
                vs.pose_times.append(b.time)
                vs.pose_belief.append(tuple(belief))
            k = len(vs.pose_times) - 1
        completes = (vs.phase == "awaiting-bearing" and vs.arrival_time is not None
                     and b.time >= vs.arrival_time - 1e-6)
        if completes:
            vs.phase = "completing"
        floor = self.scenario.bearing_std if self.config.sigma_floor < 0 else self.config.sigma_floor
        ev = {"vehicle": v, "pose_index": k, "azimuth": b.azimuth, "azimuth_raw": b.azimuth, "frame": b.frame,
              "sigma": max(b.sigma, floor), "sigma_reported": b.sigma, "time": b.time, "seq": b.seq, "sensor": b.sensor, "completes_step": completes}
        self._staged.append(("bearing", v, ev))
        vs.remember((b.time, b.azimuth), b.time, self.config.reorder_window)
        vs.last_bearing_time = max(vs.last_bearing_time, b.time)

    def _plan_from(self, now: float) -> dict[str, list[float]]:
        """The vehicles that will be planned after the coming update (idle or completing a
        step, ready, mission running) and the telemetry sample each plans from: journaled
        with the update, they make the plans a function of the journal (:meth:`_replan`)."""
        if self.mission != "running":
            return {}
        return {str(vs.vehicle): list(vs.telemetry[-1]) for vs in self.vehicles.values()
                if vs.phase in ("idle", "completing") and vs.link == "ready" and vs.telemetry
                and self._looked(vs, now, staged=True)}

    def flush(self, now: float) -> None:
        """Apply the staged events, run one estimator update, plan every idle vehicle (in
        turn, each seeing the others' pending moves), and only then publish and command.

        Write-ahead with the fsync off the critical path: the staged events and the update
        marker (with the planning inputs, :meth:`_plan_from`) are made durable by the
        journal's writer process *while* the estimator and the planner compute here
        (:meth:`Journal.append_many_async`); nothing is sent before they are durable.
        The plans are deferred into the next transaction: they are a function of what is
        already durable, and a restart that finds them missing recomputes them
        (:meth:`_replan`). A crash before the write leaves no trace outside."""
        if not self._staged:
            return
        received, self._received = self._received, None
        t0 = time.perf_counter()
        if received is not None:
            self.timings["ingest_ms"] = 1e3 * (t0 - received)
        staged, self._staged = self._staged, []
        n_bearings = sum(1 for kind, _v, _e in staged if kind == "bearing")
        marker: dict[str, Any] = {"bearings": n_bearings}
        plan_from = self._plan_from(now)
        if plan_from:
            marker["plan_from"] = plan_from
        batch = staged + [("update", None, marker)]
        durable = self.journal.append_many_async(batch)
        snap, refused, decisions = self._compute(batch, now)
        seqs = durable.result()
        self.timings["journal_ms"] = self.journal.last_write_ms
        self.timings["flush_ms"] = 1e3 * (time.perf_counter() - t0)
        for vs, _plan in decisions:   # targets first: they are what the loop latency is made of
            self._send_target(vs, now)
        if decisions and received is not None:
            self.timings["service_ms"] = 1e3 * (time.perf_counter() - received)
        if decisions:
            self.journal.defer([("plan", vs.vehicle, p.to_dict()) for vs, p in decisions])
        for i, why in refused:
            self.reject("estimator", f"refused journal #{seqs[i]}: {why}", publish=False)
        if snap is not None and snap.failure:
            self.counters["estimator.failures"] += 1
            self.reject("estimator", snap.failure, publish=False)
        for _vs, plan in decisions:
            self.out.publish("plan", plan.to_bytes())
        self.publish_estimate()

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
        for vs in completed:
            vs.steps += 1
            vs.phase, vs.target, vs.arrival_time = "idle", None, None
        for vs in completed:
            self._check_budgets(vs)
        decisions = [(vs, self._decide(vs)) for vs in self.vehicles.values() if self._can_plan(vs, now)]
        self.timings["compute_ms"] = 1e3 * (time.perf_counter() - t0)
        return snap, refused, decisions

    def handle_mavlink(self, vehicle: int, msg: Any, now: float) -> None:
        vs = self.vehicles.get(vehicle)
        if vs is None:
            self.counters["mavlink.unknown_vehicle"] += 1
            return
        if msg.get_srcSystem() != vehicle:
            self.counters["mavlink.wrong_system"] += 1
            return
        mtype = msg.get_type()
        self.counters[f"mavlink.{mtype}"] += 1
        if mtype == "HEARTBEAT":
            if msg.get_srcComponent() != M.MAV_COMP_ID_AUTOPILOT1:
                return
            vs.hb_wall = now
            vs.mode = int(msg.custom_mode)
            vs.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            if vs.link in ("waiting", "lost"):
                log.info("vehicle %d heartbeat %s", vehicle, "back" if vs.link == "lost" else "seen")
                if vs.link == "lost":
                    self.counters["vehicle.heartbeat_back"] += 1
                # after a lost link, or a restart of ours with its telemetry restored from the
                # journal, the vehicle may have rebooted meanwhile: see its clock go on first
                vs.clock_checked = not (vs.telemetry or vs.pose_times)
                vs.link = "configuring"
            if vs.link == "configuring":
                self._configure(vs, now)
            elif vs.link == "ready" and (vs.mode != GUIDED or not vs.armed):
                log.warning("vehicle %d left GUIDED/armed (mode %s armed %s)", vehicle, vs.mode, vs.armed)
                vs.link = "configuring"
                # a failsafe, a pilot, or a reboot: set GUIDED and arm again only once a
                # telemetry sample shows the vehicle's clock went on (after a reboot it does not)
                vs.clock_checked = not (vs.telemetry or vs.pose_times)
                self._configure(vs, now)
        elif mtype == "LOCAL_POSITION_NED":
            if vs.link == "rebooted":
                self.counters["mavlink.telemetry_after_reboot"] += 1
                return
            t, x, y = msg.time_boot_ms / 1000.0, float(msg.x), float(msg.y)
            if not (math.isfinite(x) and math.isfinite(y)):
                self.reject("mavlink", f"vehicle {vehicle} LOCAL_POSITION_NED not finite")
                return
            if max(abs(x), abs(y)) > MAX_COORDINATE:
                self.reject("mavlink", f"vehicle {vehicle} LOCAL_POSITION_NED ({x:.3g}, {y:.3g}) m implausible")
                return
            if t < vs.newest_time:
                self.counters["mavlink.telemetry_out_of_order"] += 1
                self._clock_back(vs, t, now)
                return
            if vs.telemetry and vs.link != "lost" and t > vs.telemetry_time + MAX_TELEMETRY_JUMP:
                self.reject("mavlink", f"vehicle {vehicle} LOCAL_POSITION_NED time {t:.3f} s jumps "
                                       f"{t - vs.telemetry_time:.0f} s ahead")
                return
            vs.back_since, vs.back_count = None, 0
            vs.telemetry.append((t, x, y))
            if vs.suspect:   # the clock went on after all: check them as they came
                suspect, vs.suspect = vs.suspect, []
                for b in suspect:
                    self._check_bearing(vs, b, now)
            if not vs.clock_checked:
                vs.clock_checked = True
                if vs.link == "configuring":
                    self._configure(vs, now)
            if not vs.registered:
                self._register(vs, t, x, y)
                early, vs.early = vs.early, []
                for b in early:
                    self._check_bearing(vs, b, now)
            if vs.phase == "moving" and vs.target is not None:
                if math.hypot(x - vs.target[0], y - vs.target[1]) <= self._tolerance():
                    # at the target: after a restart the bearing may predate this sample, so any
                    # bearing after the plan was made completes the step
                    arrival = t if vs.plan_time is None else min(t, vs.plan_time + 1e-3)
                    vs.phase, vs.arrival_time, vs.arrival_wall = "awaiting-bearing", arrival, now
                    vs.plan_time = None
            if vs.resume_pending and vs.link == "ready":
                vs.resume_pending = False
                self._resume_vehicle(vs, now)
            self._release_held(vs, now)
        elif mtype == "ATTITUDE":
            if math.isfinite(msg.yaw) and abs(msg.yaw) <= 2 * math.pi:
                vs.yaw = float(msg.yaw)
            else:
                self.reject("mavlink", f"vehicle {vehicle} ATTITUDE yaw {msg.yaw!r} out of range", publish=False)
        elif mtype == "COMMAND_ACK":
            if msg.result != M.MAV_RESULT_ACCEPTED:
                self.reject("mavlink", f"vehicle {vehicle} refused command {msg.command}: result {msg.result}")
        elif mtype == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
            log.debug("vehicle %d: %s", vehicle, text.rstrip("\x00"))

    def _clock_back(self, vs: VehicleState, t: float, now: float) -> None:
        """A telemetry sample behind the newest: reordered, re-delivered (a burst, after a
        restart), or the vehicle's clock restarted. Only samples that keep coming behind for
        REBOOT_CONFIRM s of wall time (and REBOOT_SAMPLES of them, none in order between:
        a live stream is never that far out of order) are a reboot: then the vehicle's
        clock, and with it its poses and bearings, can no longer be tied to its track, and
        after a reboot an autopilot may also have a new local origin. The vehicle leaves the
        mission (:meth:`_rebooted`)."""
        if vs.back_since is None:
            vs.back_since, vs.back_count = now, 0
        vs.back_count += 1
        if vs.back_count >= REBOOT_SAMPLES and now - vs.back_since >= REBOOT_CONFIRM:
            self._rebooted(vs, t, now)

    def _rebooted(self, vs: VehicleState, t: float, now: float) -> None:
        """Take a rebooted vehicle out: never commanded again (not even to GUIDED and armed,
        which a heartbeat after the reboot would otherwise start), its bearings refused,
        reported (``link`` rebooted, ``vehicle.rebooted``, health degraded). The mission goes
        on with the others; with none left it stops."""
        newest = vs.newest_time
        log.warning("vehicle %d rebooted: telemetry at %.3f s after %.3f s", vs.vehicle, t, newest)
        self.counters["vehicle.rebooted"] += 1
        vs.link, vs.phase, vs.target, vs.arrival_time = "rebooted", "out", None, None
        for b in [h for _w, h in vs.held] + vs.suspect:
            self.reject("bearing", f"vehicle {vs.vehicle} rebooted: bearing at {b.time:.3f} s not used", publish=False)
        vs.held, vs.suspect = [], []
        self.reject("vehicle", f"vehicle {vs.vehicle} rebooted (its clock went back from {newest:.1f} s "
                               f"to {t:.1f} s): out of the mission, no longer commanded")
        if self.mission in ("running", "paused"):
            if all(o.phase == "out" for o in self.vehicles.values()):
                self._set_mission("stopped", "every vehicle rebooted")
            else:
                self._check_completion()

    def _register(self, vs: VehicleState, t: float, x: float, y: float) -> None:
        ev = {"vehicle": vs.vehicle, "start": [x, y, vs.yaw], "time": t}
        self.journal.append("vehicle", ev, vehicle=vs.vehicle)
        apply_event(self.est, ("vehicle", ev))
        vs.registered = True
        vs.pose_times, vs.pose_belief = [t], [(x, y)]

    # -- mission controller -----------------------------------------------------------
    def _configure(self, vs: VehicleState, now: float) -> None:
        if not vs.clock_checked:
            return   # until a telemetry sample in order (:meth:`handle_mavlink`)
        if vs.mode == GUIDED and vs.armed:
            vs.link, vs.ready_wall = "ready", now
            log.info("vehicle %d ready (GUIDED, armed)", vs.vehicle)
            if self.mission == "running":
                self._resume_vehicle(vs, now)
            return
        if now - vs.last_command_wall < self.config.command_retry:
            return
        vs.last_command_wall = now
        if vs.mode != GUIDED:
            self.counters["command.set_mode"] += 1
            self.out.send(vs.vehicle, self.mav.command_long_encode(
                vs.vehicle, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, 0, 0, 0, 0, 0))
        else:
            self.counters["command.arm"] += 1
            self.out.send(vs.vehicle, self.mav.command_long_encode(
                vs.vehicle, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))

    def _resume_vehicle(self, vs: VehicleState, now: float) -> None:
        if vs.phase in ("done", "out") or not vs.registered:
            return
        if vs.phase == "moving" and vs.target is not None:
            if not vs.telemetry:
                # just restarted: the vehicle may already be at the target (and its bearing on
                # the way); decide on the first telemetry sample instead of re-sending blindly
                vs.resume_pending = True
                return
            self._send_target(vs, now, resend=True)
        elif vs.phase == "awaiting-bearing":
            pass  # arrived: re-sending would make the vehicle take another bearing
        elif vs.phase == "idle":
            self._plan_and_send(vs, now)

    def _step(self) -> float:
        return self.config.step or self.scenario.step

    def _tolerance(self) -> float:
        return self.config.arrival_tolerance or 0.1 * self._step()

    def _check_budgets(self, vs: VehicleState) -> None:
        if self.config.max_steps and vs.steps >= self.config.max_steps:
            vs.phase = "done"
        snap = self.snapshot
        if (self.config.covariance_budget > 0 and snap is not None and snap.observable
                and math.sqrt(max(np.linalg.eigvalsh(snap.source_cov)[-1], 0.0)) <= self.config.covariance_budget):
            for other in self.vehicles.values():
                other.phase = "done"
            self._set_mission("completed", f"covariance budget met: sigma_max <= {self.config.covariance_budget} m")
            return
        self._check_completion()

    def _check_completion(self) -> None:
        phases = [o.phase for o in self.vehicles.values()]
        if "done" in phases and all(p in ("done", "out") for p in phases):
            out = [o.vehicle for o in self.vehicles.values() if o.phase == "out"]
            self._set_mission("completed", f"step budget met: {self.config.max_steps} steps per vehicle"
                              + (f" (vehicles {out} rebooted and left)" if out else ""))

    def _can_plan(self, vs: VehicleState, now: float) -> bool:
        return (vs.phase == "idle" and vs.link == "ready" and self.mission == "running" and bool(vs.telemetry)
                and self._looked(vs, now))

    def _looked(self, vs: VehicleState, now: float, staged: bool = False) -> bool:
        """The vehicle's first look before its first move: the estimator has a bearing of
        its own (the decision rule turns from it; ``staged``: or one is staged for the
        coming update), or it has waited ``bearing_timeout`` s for one since it became
        ready (then the rule keeps its heading)."""
        return (vs.bearings_used > 0 or (staged and vs.last_bearing_time > -math.inf)
                or now - vs.ready_wall > self.config.bearing_timeout)

    def _decide(self, vs: VehicleState) -> Plan:
        """Choose the vehicle's next target and take it as pending (in memory only)."""
        t0 = time.perf_counter()
        heading, criterion, score = self.plan(vs)
        self.timings["plan_ms"] = 1e3 * (time.perf_counter() - t0)
        cur = vs.telemetry[-1]
        r = self._step()
        target = (cur[1] + r * math.cos(heading), cur[2] + r * math.sin(heading))
        step = sum(o.steps for o in self.vehicles.values())
        plan = Plan(vehicle=vs.vehicle, step=step, heading=heading, target=(target[0], target[1], 0.0),
                    criterion=criterion, score=score if math.isfinite(score) else 0.0, time=cur[0])
        self.last_plan[vs.vehicle] = plan
        vs.target, vs.heading, vs.phase, vs.resends = target, heading, "moving", 0
        return plan

    def _act(self, vs: VehicleState, plan: Plan, now: float) -> None:
        """Command the vehicle with a journaled plan, then publish it (the target first:
        it is what the loop latency is made of)."""
        self._send_target(vs, now)
        self.out.publish("plan", plan.to_bytes())

    def _plan_and_send(self, vs: VehicleState, now: float) -> None:
        if not self._can_plan(vs, now):
            return
        plan = self._decide(vs)
        self.journal.append("plan", plan.to_dict(), vehicle=vs.vehicle)
        self._act(vs, plan, now)

    def _send_target(self, vs: VehicleState, now: float, resend: bool = False) -> None:
        if vs.link != "ready":
            return
        x, y = vs.target
        vs.target_wall = now
        self.counters["command.target_resent" if resend else "command.target"] += 1
        self.out.send(vs.vehicle, self.mav.set_position_target_local_ned_encode(
            int(1000 * (vs.telemetry_time if vs.telemetry else 0.0)) & 0xFFFFFFFF, vs.vehicle, 1,
            M.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK, x, y, 0.0, 0, 0, 0, 0, 0, 0, 0, 0))
        self.out.commands_sent()

    def plan(self, vs: VehicleState) -> tuple[float, str, float]:
        """Choose the next heading of ``vs`` with the decision rule (graphs.policy): (heading
        rad, criterion used or the fallback's mode, score)."""
        rule = parse_rule(self.config.criterion, guard=self.config.guard, candidates=self.config.candidates,
                          refine=self.config.refine)
        # other vehicles' pending moves: their targets, measured there as predicted
        pending = [o.target for o in self.vehicles.values()
                   if o is not vs and o.target is not None and o.phase in ("moving", "awaiting-bearing")]
        sc = self.scenario
        know = knowledge_from_estimator(self.est, self.snapshot, vs.vehicle, rule, step=self._step(),
                                        motion=sc.motion_noise, bearing_std=sc.bearing_std,
                                        model_sigma=sc.model_sigma, pending=pending)
        dec = next_heading(know, rule, self._rule_rng)
        label = dec.used if dec.mode in ("plan", "warmup", "fallback-identification") else dec.mode
        return dec.heading, label or rule.name, dec.score

    def publish_estimate(self) -> None:
        snap = self.snapshot
        if snap is None:
            return
        plan_scores = [p.score for p in self.last_plan.values()]
        est = Estimate(
            step=snap.step, time=time.time(),
            source=None if snap.source is None else tuple(float(c) for c in snap.source),
            source_cov=None if snap.source_cov is None or not np.all(np.isfinite(snap.source_cov))
            else tuple(tuple(float(c) for c in row) for row in snap.source_cov),
            poses={v: tuple(p) for v, p in snap.poses.items()},
            criterion=self.config.criterion,
            criterion_value=plan_scores[-1] if plan_scores else None,
            observable=bool(snap.observable and snap.source is not None and snap.source_cov is not None),
            reason=snap.reason, timings=dict(self.timings))
        self.out.publish("estimate", est.to_bytes())

    # -- clock -------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Periodic work: heartbeat loss, command retries, arrival and bearing timeouts."""
        for vs in self.vehicles.values():
            if vs.hb_wall is not None and vs.link not in ("lost", "rebooted") and \
                    now - vs.hb_wall > self.config.heartbeat_timeout:
                vs.link = "lost"
                self.counters["vehicle.heartbeat_lost"] += 1
                self.reject("vehicle", f"vehicle {vs.vehicle} heartbeat lost for {now - vs.hb_wall:.1f} s: "
                                       "commanding stopped")
            if vs.link == "configuring":
                self._configure(vs, now)
            self._release_held(vs, now)
            if vs.link != "ready" or self.mission != "running":
                continue
            if vs.phase == "moving" and vs.telemetry and now - vs.target_wall > self.config.arrival_timeout:
                if vs.resends < self.config.max_resends:
                    vs.resends += 1
                    self._send_target(vs, now, resend=True)
                else:
                    self.reject("mission", f"vehicle {vs.vehicle} did not reach its target after "
                                           f"{vs.resends} re-sends: re-planning")
                    vs.phase, vs.target = "idle", None
                    self._plan_and_send(vs, now)
            elif vs.phase == "awaiting-bearing" and now - vs.arrival_wall > self.config.bearing_timeout:
                self.reject("mission", f"vehicle {vs.vehicle}: no bearing {self.config.bearing_timeout} s after "
                                       "arrival: re-planning")
                vs.phase, vs.target = "idle", None
                self._plan_and_send(vs, now)
            elif vs.phase == "idle":
                self._plan_and_send(vs, now)
        self.flush(now)

    # -- requests ------------------------------------------------------------------------
    def change_config(self, changes: Any) -> dict[str, Any]:
        """Validate and apply a run-time config change (journaled first); ConfigError if bad."""
        if not isinstance(changes, dict):
            self.reject("config", "payload must be a JSON object")
            raise ConfigError("config change must be a JSON object")
        try:
            new = self.config.with_changes(changes, runtime_only=True)
        except ConfigError as exc:
            self.reject("config", str(exc))
            raise
        self.journal.append("config", {"config": new.runtime_dict(), "reason": "request", "changes": changes})
        self.config = new
        self.counters["config.changes"] += 1
        return new.runtime_dict()

    def mission_command(self, command: str | None) -> dict[str, Any]:
        now = self.clock()
        if command in (None, "", "status"):
            pass
        elif command == "start" or command == "resume":
            if self.mission in ("completed",):
                self.reject("mission", f"{command}: mission already {self.mission}")
                raise ConfigError(f"mission already {self.mission}: {self.mission_reason}")
            self._set_mission("running", command)
            for vs in self.vehicles.values():
                if vs.link == "ready":
                    self._resume_vehicle(vs, now)
        elif command == "pause":
            if self.mission != "running":
                self.reject("mission", f"pause: mission is {self.mission}")
                raise ConfigError(f"cannot pause a {self.mission} mission")
            self._set_mission("paused", "request")
        elif command == "stop":
            self._set_mission("stopped", "request")
        else:
            self.reject("mission", f"unknown mission command {command!r}")
            raise ConfigError(f"unknown mission command {command!r}: use start, pause, resume, stop or status")
        return self.mission_status()

    def request(self, name: str, payload: bytes) -> dict[str, Any]:
        """Answer a ``config`` or ``mission`` queryable request with a payload (JSON bytes):
        ``{"ok": true, ...}`` or ``{"ok": false, "error": ...}``; every refusal is counted."""
        try:
            if len(payload) > MAX_PAYLOAD:
                self.reject(name, f"request of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
                raise ConfigError(f"request of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
            try:
                request = json.loads(payload.decode("utf-8"), parse_constant=_no_constant) if payload else {}
            except (UnicodeDecodeError, ValueError, RecursionError) as exc:
                self.reject(name, f"request is not JSON: {exc}")
                raise ConfigError(f"request is not JSON: {exc}") from exc
            if name == "config":
                return {"ok": True, "config": self.change_config(request)}
            if name == "mission":
                cmd = request.get("command") if isinstance(request, dict) else None
                if not isinstance(request, dict) or (cmd is not None and not isinstance(cmd, str)):
                    usage = 'mission request must be {"command": "start|pause|resume|stop|status"}'
                    self.reject(name, usage)
                    raise ConfigError(usage)
                return {"ok": True, "mission": self.mission_command(cmd)}
            return {"ok": False, "error": f"unknown queryable {name}"}
        except JournalError:
            raise   # not a refused request: the service cannot go on (fail-stop)
        except RobustlocError as exc:
            return {"ok": False, "error": str(exc)}

    def mission_status(self) -> dict[str, Any]:
        return {"state": self.mission, "reason": self.mission_reason,
                "steps": {v: vs.steps for v, vs in self.vehicles.items()},
                "max_steps": self.config.max_steps}

    def state(self) -> dict[str, Any]:
        now = self.clock()
        snap = self.snapshot
        return {
            "mission": self.mission_status(),
            "config": self.config.runtime_dict(),
            "vehicles": {v: vs.to_dict(now) for v, vs in self.vehicles.items()},
            "estimate": None if snap is None else {
                "step": snap.step, "observable": snap.observable, "reason": snap.reason,
                "source": None if snap.source is None else [float(c) for c in snap.source],
                "source_cov": None if snap.source_cov is None else np.asarray(snap.source_cov).tolist(),
                "bearings": snap.bearings},
            "plans": {v: p.to_dict() for v, p in self.last_plan.items()},
            "counters": dict(self.counters),
            "journal": {"path": str(self.journal.path), "events": self.journal.appended},
            "timings": dict(self.timings),
        }

    def health(self, worker_alive: bool) -> dict[str, Any]:
        now = self.clock()
        lost = [v for v, vs in self.vehicles.items() if vs.link == "lost"]
        rebooted = [v for v, vs in self.vehicles.items() if vs.link == "rebooted"]
        status = "ok" if worker_alive and not lost and not rebooted else "degraded"
        return {"status": status, "worker_alive": worker_alive, "mission": self.mission,
                "vehicles_lost": lost, "vehicles_rebooted": rebooted, "uptime_s": round(now - self.started_wall, 3),
                "last_update_age_s": None if self.last_update_wall is None else round(now - self.last_update_wall, 3),
                "estimator_failures": self.counters.get("estimator.failures", 0)}


def _no_constant(name: str) -> float:
    raise ValueError(f"non-finite number {name} is not allowed")
