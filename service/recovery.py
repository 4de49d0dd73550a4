"""Recovery: the journal as the service's memory (restore, replan, replay).

Everything the service accepts is journaled *before* it is acted on, and the estimator is
driven only through :func:`apply_event`, so replaying a journal (:func:`replay_events`)
rebuilds exactly the live state. :class:`Recovery` (a part of
:class:`~robustloc.service.core.ServiceCore`) restores a restarted service from its journal:
the estimator, each vehicle's poses and steps, the runtime config, the mission state, each
vehicle's last unfinished target, and the plans of the last update when they were not yet
written.

A resumed journal's recorded configuration wins over the one the service was started
with: the estimator settings of its first start (estimator, lag, the scenario's mission
model as it was then), so the graph is the one a replay builds, and the runtime settings
as last changed (an operator's live change survives a restart); :attr:`Recovery.overridden`
names each setting it decided otherwise (docs/configuration.md).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from robustloc.bridges.autopilot import GUIDED
from robustloc.bridges.geodesy import is_geodetic_point
from robustloc.bridges.messages import Plan
from robustloc.errors import ConfigError, InputError
from robustloc.graphs.estimator import EstimatorConfig, make_estimator
from robustloc.graphs.mission import MAX_HEADING_BOUND_DEG, MissionModel
from robustloc.graphs.records import BEARING_STD_MAX
from robustloc.service.config import ESTIMATOR_KEYS, RUNTIME_KEYS, ServiceConfig
from robustloc.service.journal import JournalEvent
from robustloc.service.vehicles import Control, Link, Mission, Phase, VehicleState, bearing_key

#: planning samples kept per vehicle while a journal is replayed (those within the reorder
#: window become anchors: at 20 updates a second, a 51 s window)
ANCHOR_SAMPLES = 1024

log = logging.getLogger(__name__)

#: runtime settings that shape only what a live view is shown: a restart's own, not the journal's
VIEW_KEYS = ("plan_candidates",)
#: s between two calls of a restore's progress hook (:class:`RestoreProgress`)
RESTORE_REPORT_INTERVAL = 5.0
#: s between two of a restore's progress lines in the log (INFO)
RESTORE_LOG_INTERVAL = 10.0

#: ``hook(done, total, within)``: ``done`` of the journal's ``total`` events replayed, the
#: next call within about ``within`` s while the replay goes on
ProgressHook = Callable[[int, int, float], None]


def journaled_plan(plan: Plan) -> dict[str, Any]:
    """What the journal keeps of a plan: all but the scored candidates (a view's, not the
    mission's: they would multiply the journal's size)."""
    d = plan.to_dict()
    d.pop("candidates", None)
    d.pop("candidate_scores", None)
    return d


def estimator_config(config: ServiceConfig) -> EstimatorConfig:
    sc = config.mission()
    return EstimatorConfig(bearing_std=sc.bearing_std, motion=sc.motion_noise, lag=config.lag,
                           covariance_scale=config.covariance_scale)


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
        # a journal written before the model's cap may hold wider bearings: taken at the cap, not lost
        sigma = min(float(p["sigma"]), BEARING_STD_MAX)
        est.add_bearing(int(p["vehicle"]), float(p["azimuth"]), frame=p["frame"], sigma=sigma,
                        pose_index=int(p["pose_index"]))
    elif kind == "update":
        return est.update()
    return None


def past_heading_limit(mission: MissionModel) -> str:
    """What a journal's mission with MissionModel.beyond_heading_limit is, for its messages."""
    return (f"heading_bound_deg {mission.heading_bound_deg:g}, past the {MAX_HEADING_BOUND_DEG:g} deg the odometry "
            "model holds")


def journaled_estimator_config(events, config: ServiceConfig, where: str = "the journal", *,
                               read_only: bool = False) -> ServiceConfig:
    """``config`` with what the journal's first start built the graph with (estimator, lag,
    scenario and the scenario's mission model as it was read then), when it recorded them:
    replay, export and a restart then rebuild the live graph whatever the defaults, the
    flags, the working directory or the scenario file say now. A journal that recorded the
    scenario only by its name or path (an older version) reads it now, with a warning, or
    raises ConfigError saying so when it is not found. ``where``: the journal, for messages.

    A recorded mission whose heading bound is past MAX_HEADING_BOUND_DEG (a journal of a
    version without the limit) is read as recorded when ``read_only`` (replay, export: the
    caller warns that its estimates are biased, MissionModel.beyond_heading_limit) and is a
    ConfigError otherwise (a restart would go on planning with biased, overconfident
    estimates)."""
    for ev in events:
        kind, p = (ev.kind, ev.payload) if isinstance(ev, JournalEvent) else ev
        if kind == "config" and isinstance(p.get("estimator"), dict):
            recorded = dict(p["estimator"])
            mission = recorded.pop("mission", None)
            try:
                out = config.with_changes(recorded)
            except ConfigError as exc:
                log.warning("journaled estimator settings ignored: %s", exc)
                break
            if isinstance(mission, dict):
                model = MissionModel.from_mapping(mission, out.scenario, where=f"{where}: its recorded mission",
                                                  heading_limit=False)
                if model.beyond_heading_limit and not read_only:
                    raise ConfigError(
                        f"{where} records {past_heading_limit(model)}: resumed, the mission would be planned on "
                        "biased, overconfident estimates (docs/estimator.md); robustloc replay and export still "
                        "read it, a new --journal starts the mission afresh")
                return out.with_mission(model)
            try:
                out = out.resolved()
            except ConfigError as exc:
                raise ConfigError(f"{where} records its scenario only as {out.scenario!r} (an older version's "
                                  f"journal) and {exc}: run it from the folder the mission ran in") from exc
            log.warning("%s records its scenario only as %r (an older version's journal): read as it is now",
                        where, out.scenario)
            return out
    return config


def overridden_settings(asked: ServiceConfig, effective: ServiceConfig) -> dict[str, tuple[str, str]]:
    """The settings a resumed journal decided otherwise than ``asked``: key -> (asked,
    recorded), as text. Estimator and runtime keys (not VIEW_KEYS); ``scenario`` also when
    its name is the same but its mission model differs (the file was edited since), with
    the fields that differ (when the asked scenario can be read here)."""
    out = {}
    for key in ESTIMATOR_KEYS + RUNTIME_KEYS:
        a, e = getattr(asked, key), getattr(effective, key)
        if a != e and key not in VIEW_KEYS:
            out[key] = (str(a), str(e))
    try:
        now = asdict(asked.mission())
    except ConfigError:   # the scenario asked for cannot be read here (replay, export): its name decides
        return out
    then = asdict(effective.mission())
    differ = [f for f in now if f != "name" and now[f] != then[f]]
    if differ and "scenario" not in out:
        out["scenario"] = (f"{asked.scenario} as it reads now (" + ", ".join(f"{f} {now[f]}" for f in differ) + ")",
                           f"{effective.scenario} as recorded (" + ", ".join(f"{f} {then[f]}" for f in differ) + ")")
    return out


def _check_vehicle_set(events, vehicles: tuple[int, ...], path) -> list[int]:
    """The vehicles of ``vehicles`` new to the journal's mission (they join it, from their
    first heartbeat); ConfigError if ``vehicles`` leaves out one the journal has a track of
    (its poses and bearings are in the graph a restart rebuilds, so dropping it from the
    mission would lose its steps and targets while its data stays in the estimate)."""
    steps: dict[int, int] = {}
    for ev in events:
        if ev.kind == "vehicle" and ev.vehicle is not None:
            steps.setdefault(ev.vehicle, 0)
        elif ev.kind == "bearing" and ev.vehicle in steps and ev.payload.get("completes_step"):
            steps[ev.vehicle] += 1
    left_out = sorted(set(steps) - set(vehicles))
    if left_out:
        held = ", ".join(f"vehicle {v}: {steps[v]} steps" for v in left_out)
        both = " ".join(f"--vehicle {v}" for v in sorted(set(steps) | set(vehicles)))
        raise ConfigError(f"the journal {path} holds the mission of vehicles {sorted(steps)}; vehicles "
                          f"{list(vehicles)} leave out {left_out} ({held}; their poses and bearings are in its "
                          f"estimate): give {both} to go on with them, or start a new --journal")
    return sorted(set(vehicles) - set(steps)) if steps else []


def replay_events(events, config: ServiceConfig):
    """Rebuild an estimator from journal events; returns (estimator, snapshots)."""
    est, timed = replay_timed(events, config)
    return est, [snap for _wall, snap in timed]


def replay_timed(events, config: ServiceConfig):
    """As :func:`replay_events`, each snapshot with the wall time (s since the epoch) its
    update was journaled at (None for events given as ``(kind, payload)`` pairs)."""
    est = make_estimator(config.estimator, estimator_config(config))
    timed = []
    for ev in events:
        try:
            snap = apply_event(est, ev)
        except InputError as exc:
            log.warning("journal event %s refused on replay: %s", getattr(ev, "seq", "?"), exc)
            continue
        if snap is not None:
            timed.append((getattr(ev, "wall", None), snap))
    return est, timed



class RestoreProgress:
    """How far a restore has got, for whoever waits on it: ``hook(done, total, within)``
    (:data:`ProgressHook`) at once, then every RESTORE_REPORT_INTERVAL s while events are
    replayed, and at the end (:meth:`finished`); a line at INFO every RESTORE_LOG_INTERVAL s.
    A replay stuck in one event calls nothing until it moves on."""

    def __init__(self, hook: ProgressHook | None, total: int, path: Any) -> None:
        self.hook, self.total, self.path = hook, total, path
        self.started = time.monotonic()
        self._next_report = self.started          # the first call comes at once
        self._next_log = self.started + RESTORE_LOG_INTERVAL

    def __call__(self, done: int) -> None:
        """``done`` events replayed so far (called before each; a clock read unless a report is due)."""
        now = time.monotonic()
        if now >= self._next_report:
            self._next_report = now + RESTORE_REPORT_INTERVAL
            if self.hook is not None:
                self.hook(done, self.total, RESTORE_REPORT_INTERVAL)
        if now >= self._next_log:
            self._next_log = now + RESTORE_LOG_INTERVAL
            log.info("restoring the journal %s: %d of %d events, %.0f s so far", self.path, done, self.total,
                     now - self.started)

    def finished(self, done: int) -> None:
        if self.hook is not None:
            self.hook(done, self.total, RESTORE_REPORT_INTERVAL)

    def elapsed(self) -> float:
        return time.monotonic() - self.started


@dataclass
class _Replayed:
    """What a restore's replay carries from one journaled event to the next."""
    plan_from: dict[str, list[float]] = field(default_factory=dict)   # planning inputs of the last update ...
    planned: set[int] = field(default_factory=set)                    # ... and the vehicles planned after it
    completing: list[VehicleState] = field(default_factory=list)      # vehicles whose step the next update completes
    completed: list[VehicleState] = field(default_factory=list)       # ... and those the last update completed
    last_plans: dict[int, dict[str, Any]] = field(default_factory=dict)   # vehicle -> its last journaled plan
    #: vehicle -> the telemetry samples (t s, x, y) journaled: those its updates were planned
    #: from and those of a takeover (:meth:`VehicleState.takeover_fact`), in journal order
    samples: dict[str, deque] = field(default_factory=dict)


class Recovery:
    """Restore and replan (mixed into ServiceCore; uses its journal, estimator, vehicles,
    config, mission state and :meth:`ServiceCore._decide`)."""

    def _restore(self) -> None:
        """Rebuild from an existing journal: estimator, per-vehicle poses and steps, the
        runtime config, the mission state and each vehicle's last unfinished target."""
        asked = self.config.with_mission(self.mission_model)
        self.overridden: dict[str, tuple[str, str]] = {}
        self.restored_events = 0   # service/state's journal events: these + those appended since
        self.joined: list[int] = []   # vehicles this start adds to the journal's mission
        if self.journal.empty():
            self._build_from(asked)
            self.journal.append("config", {"config": self.config.runtime_dict(), "reason": "start",
                                           "estimator": self.config.estimator_dict()})
            return
        # the journal is read as it is replayed, a page at a time (never held whole): first
        # the checks that may refuse the restart before anything is built, then the replay
        progress = RestoreProgress(self.restore_progress, self.journal.count(), self.journal.path)
        progress(0)
        self.joined = _check_vehicle_set(self.journal.events(("vehicle", "bearing")), asked.vehicles,
                                         self.journal.path)
        self._build_from(journaled_estimator_config(self.journal.events(("config",)), asked,
                                                    where=f"journal {self.journal.path}"))
        replayed = _Replayed()
        for ev in self.journal.events():
            progress(self.restored_events)   # the events replayed before this one
            self.restored_events += 1
            self._replay_event(ev, replayed)
        progress.finished(self.restored_events)
        self._after_replay(replayed)
        self._restored(asked, progress)

    def _replay_event(self, ev: Any, replayed: "_Replayed") -> None:
        """One journaled event, in journal order: a config change, a change of control, the
        mission's state, an origin, a plan or a target; any other goes to the estimator
        (:func:`apply_event`) and then to its vehicle's state (:meth:`_replay_estimated`)."""
        p = ev.payload
        if ev.kind == "config":
            self._replay_config(ev)
            return
        if ev.kind == "control":
            self._replay_control(ev, replayed.samples)
            return
        if ev.kind == "mission":
            self.mission, self.mission_reason = Mission(p["state"]), p.get("reason", "")
            return
        if ev.kind == "origin":
            self._restore_origin(ev)
            return
        v = ev.vehicle
        vs = self.vehicles.get(v) if v is not None else None
        if ev.kind == "plan" and vs is not None:
            vs.target, vs.heading = tuple(p["target"][:2]), p["heading"]
            self._sent(vs, vs.target)
            vs.phase, vs.plan_time = Phase.MOVING, float(p["time"])
            vs.count_plan()
            replayed.last_plans[v] = p   # made a Plan once, after the replay: only the last is kept
            replayed.planned.add(v)
            return
        if ev.kind == "target" and vs is not None:   # the service's own, sent with no plan
            self._sent(vs, tuple(p["target"][:2]))
            return
        try:
            snap = apply_event(self.est, ev)
        except InputError as exc:
            log.warning("journal event %d refused on restore: %s", ev.seq, exc)
            return
        if snap is not None:
            self.snapshot, self.snapshot_wall = snap, ev.wall
        if ev.kind == "update":
            replayed.plan_from, replayed.planned = p.get("plan_from", {}), set()
            for key, sample in replayed.plan_from.items():
                replayed.samples.setdefault(key, deque(maxlen=ANCHOR_SAMPLES)).append(sample)
            replayed.completed, replayed.completing = replayed.completing, []
        if vs is None:
            return
        self._replay_estimated(ev, vs, replayed.completing)

    def _replay_config(self, ev: Any) -> None:
        """A journaled config change, applied as it was (its runtime settings of this version)."""
        p = ev.payload
        if "config" not in p:   # a change refused when it was asked for: never applied
            return
        try:   # keys of another version (not runtime settings now) are left out
            known = {k: v for k, v in p["config"].items() if k in RUNTIME_KEYS and k not in VIEW_KEYS}
            if known:
                self.config = self.config.with_changes(known, runtime_only=True)
        except ConfigError as exc:   # refused now (tighter bounds): counted, the rest goes on
            self.counters["restore.config_refused"] += 1
            self.reject("config", f"journaled config #{ev.seq} refused on restore: {exc}", publish=False)

    def _replay_control(self, ev: Any, samples: dict[str, deque]) -> None:
        """A journaled change of control (a takeover, a hand-back, a held vehicle's start or
        resume) or link fact of its vehicle; ``samples``: the telemetry journaled so far."""
        p = ev.payload
        vs = self.vehicles.get(ev.vehicle)
        if vs is not None and "link" in p:
            self._restore_link(vs, p)
        elif vs is not None:
            was = vs.control
            if Control.OPERATOR in (was, p["control"]):   # the state it is in is an operator's
                vs.left_as, vs.own_change, vs.journaled_link, vs.left_heard = None, None, None, False
                # a takeover is made on what was heard (its link was back) and a hand-back
                # while it is lost is followed by its own ``lost`` (OwnChanges.journal_lost)
                vs.lost_at_restart = False
            if p["control"] == Control.OPERATOR:
                self._restore_takeover(vs, ev, samples.setdefault(str(vs.vehicle),
                                                                  deque(maxlen=ANCHOR_SAMPLES)))
            elif was == Control.OPERATOR:   # handed back by a resume: as live
                vs.handed_back()
            else:   # a held vehicle's start or resume: count afresh, as live
                vs.blind_moves = 0

    def _replay_estimated(self, ev: Any, vs: VehicleState, completing: list[VehicleState]) -> None:
        """What an event the estimator took (its vehicle's first pose, odometry, a bearing)
        leaves in ``vs``; a bearing that completed a step joins ``completing``."""
        p = ev.payload
        if ev.kind == "vehicle":
            vs.registered = True
            vs.start_poses(p["time"], p["start"][:2], self.history)
        elif ev.kind == "odometry":
            vs.add_pose(p["time"], p["belief"])
        elif ev.kind == "bearing":
            vs.bearings_used += 1
            vs.last_bearing_time = max(vs.last_bearing_time, p["time"])
            key = bearing_key(p.get("sensor", "goniometer"), p.get("seq", 0), p["time"], p["azimuth_raw"])
            vs.remember(key, p["azimuth_raw"], p["time"], self.config.reorder_window)
            if p.get("completes_step"):
                vs.steps += 1
                vs.phase, vs.target, vs.plan_time = Phase.IDLE, None, None
                completing.append(vs)

    def _after_replay(self, replayed: "_Replayed") -> None:
        """Once every event is in: each vehicle's anchors and last plan, the vehicles done,
        the plans the journal lacks recomputed (:meth:`_replan`), and what a get on estimate
        and plan answers, as before the restart."""
        for vs in self.vehicles.values():
            # where each vehicle was known to be over the reorder window: what a late bearing, and
            # one between then and its first live sample, is placed from, by the rule of a gap
            # of its telemetry (BearingIntake._placement)
            vs.anchors = restart_anchors(vs, replayed.samples.get(str(vs.vehicle), ()), self.config.reorder_window)
        for v, p in replayed.last_plans.items():
            self.last_plan[v] = Plan.from_dict(p)
        for vs in self.vehicles.values():
            if self.config.max_steps and vs.steps >= self.config.max_steps and vs.phase != Phase.OUT:
                vs.phase = Phase.DONE
        restored = dict(self.last_plan)
        if replayed.plan_from and not replayed.planned:
            self._replan(replayed.plan_from, replayed.completed)
        # what a get on estimate and plan answers, as before the restart (a replanned plan is published by _replan)
        if self.snapshot is not None:
            self.publish_estimate()
        for v, plan in restored.items():
            if self.last_plan.get(v) is plan:
                self.out.publish("plan", plan.to_bytes())

    def _restored(self, asked: ServiceConfig, progress: RestoreProgress) -> None:
        """The restore's end: the settings the journal overrides said and journaled, a line
        for the log, and one for each vehicle still its operator's."""
        self.overridden = overridden_settings(asked, self.config)
        for key, (was, now) in self.overridden.items():
            log.info("restore: the journal's %s %s overrides %s", key, now, was)
        self.journal.append("config", {"config": self.config.runtime_dict(), "reason": "restart",
                                       "estimator": self.config.estimator_dict()})
        log.info("restored from journal %s: %d events, %d bearings, mission %s, in %.1f s", self.journal.path,
                 self.restored_events, len(self.est.bearings), self.mission, progress.elapsed())
        for vs in self.vehicles.values():
            if vs.control == Control.OPERATOR:   # as live (Handover.take): one line for a person
                log.warning("vehicle %d is still its operator's (since before the restart: %s); the service sends "
                            "it nothing until `robustloc client mission resume --vehicle %d`", vs.vehicle,
                            vs.control_reason, vs.vehicle)

    def _restore_link(self, vs: VehicleState, p: dict[str, Any]) -> None:
        """A journaled link fact of ``vs`` (:func:`own_changes.link_fact`): ``ready`` (the
        service had it GUIDED and armed) and ``own-change`` (then sent it its own HOLD, RTL or
        disarm) are what its first heartbeat after this restart is judged against, as one
        after a lost link (:attr:`VehicleState.left_as`); ``lost``: its link was lost, and
        not ready again (:attr:`VehicleState.lost_at_restart`, until a later fact or change of
        control shows the link up; what it was left in stands, or, when nothing is, the mode
        and arming heard before the loss); ``rebooted``: out of the mission for good, never
        commanded again."""
        link = p["link"]
        vs.journaled_link = link
        if link == "lost":
            vs.lost_at_restart = True
            heard = p.get("heard")
            if vs.left_as is None and isinstance(heard, list) and len(heard) == 2 and \
                    isinstance(heard[0], int) and isinstance(heard[1], bool):
                # nothing the service left it in since control last changed (handed back, or first
                # heard, not yet ready): its first heartbeat is judged against the one before the loss
                vs.left_as, vs.left_heard = (heard[0], heard[1]), True
        elif link == "ready":
            vs.left_as, vs.own_change, vs.lost_at_restart, vs.left_heard = (GUIDED, True), None, False, False
        elif link == "own-change":
            # what the change leaves it in: a heartbeat showing anything else (GUIDED again
            # included: the service did not ask for it) is someone else's, or the change was
            # lost on the way; either way a human may have it, so it is the operator's
            mode, armed = vs.left_as or (GUIDED, True)
            vs.left_as = (mode if p.get("mode") is None else p["mode"], armed if p.get("armed") is None else p["armed"])
            vs.own_change, vs.lost_at_restart, vs.left_heard = None, False, False   # commanded on a link that was up
        elif link == "rebooted":
            vs.link, vs.phase, vs.target, vs.plan_time = Link.REBOOTED, Phase.OUT, None, None
            vs.left_as, vs.own_change, vs.lost_at_restart, vs.left_heard = None, None, False, False

    def _restore_takeover(self, vs: VehicleState, ev: JournalEvent, samples: deque) -> None:
        """A journaled takeover of ``vs`` (:meth:`Handover.take`): its
        operator's again, taken at the vehicle clock s the event says (``since``), awaiting the
        step's bearing when it had arrived (``arrived``), and its telemetry samples of then
        (``samples``) added to ``samples``, the journal's, which a late bearing is placed
        between: a bearing of the step delivered after the restart then completes it, or not,
        as it would live. A journal of a version before these fields has none: the vehicle is
        its operator's, and no bearing completes the step it was on (as before). A field that
        cannot be read is left out, counted (``restore.takeover_refused``) and said."""
        p = ev.payload
        since, arrived, taken = p.get("since"), p.get("arrived"), p.get("samples", [])
        try:
            since = None if since is None else _clock_seconds(since)
            arrived = None if arrived is None else _clock_seconds(arrived)
            if arrived is not None and (since is None or arrived > since + 1e-6):
                raise ValueError(f"arrived {arrived} after it was taken ({since})")
            if not isinstance(taken, list):
                raise ValueError(f"samples {taken!r}")
            taken = [_sample(s) for s in taken]
        except (TypeError, ValueError) as exc:
            self.counters["restore.takeover_refused"] += 1
            log.warning("journal event %d: vehicle %d's takeover restored without when it was taken (%s): no bearing "
                        "completes the step it was on", ev.seq, vs.vehicle, exc)
            since, arrived, taken = None, None, []
        vs.taken_over(p.get("reason", ""), since)
        samples.extend(taken)
        if arrived is not None:
            vs.restore_arrival(arrived, self.clock())

    def _restore_origin(self, ev: JournalEvent) -> None:
        """A journaled world-frame origin (:meth:`OriginWatch.on_origin`): the world
        frame's again, as latched then, so the restored estimate maps through it before any
        vehicle is heard. A journal of a version before these events has none: the origin is
        then learnt again from the vehicles. A vehicle reporting another one after the
        restart is warned about and counted, as live (``vehicle.origin_mismatch``); the
        frame the journal's poses are in stays."""
        if self.world_frame_origin is not None:   # one is written per run; the first stands
            return
        try:
            lat, lon, alt = (float(c) for c in ev.payload["origin"])
        except (KeyError, TypeError, ValueError) as exc:
            self.counters["restore.origin_refused"] += 1
            log.warning("journal event %d refused on restore: origin %r unreadable (%s)", ev.seq,
                        ev.payload.get("origin"), exc)
            return
        if not is_geodetic_point(lat, lon, alt):
            self.counters["restore.origin_refused"] += 1
            log.warning("journal event %d refused on restore: origin (%s, %s, %s) out of range", ev.seq, lat, lon, alt)
            return
        self.world_frame_origin, self.world_origin_from = (lat, lon, alt), ev.vehicle
        self.world_origin_restored = True

    def _build_from(self, config: ServiceConfig) -> None:
        """Take ``config`` (resolved) as the service's, and rebuild the estimator when it
        asks for another graph than the one built from the start's config."""
        before = self.config
        self.config, self.mission_model = config, config.mission()
        want = estimator_config(config)
        if config.estimator != before.estimator or want != self.est.config:
            self.est = make_estimator(config.estimator, want, self.history)

    def _sent(self, vs: VehicleState, target: tuple[float, float]) -> None:
        """A target the journal says the service sent ``vs`` (a plan's, or one no plan holds:
        the one where it is before arming it, a ``target`` event): the destination the vehicle
        reports after the restart is judged against the last two (the last may not have been
        sent: the one before stands then), as the live service judges it against those it sent,
        and at once: the vehicle had the time the service was down to take it, no report is
        awaited as after one just sent."""
        vs.reports.expect(*target, self.clock())
        while len(vs.reports.own) > 2:
            vs.reports.own.popleft()
        vs.reports.shown = True

    def _replan(self, plan_from: dict[str, list[float]], completed: list["VehicleState"]) -> None:
        """The journal ends with an update whose plans were not yet written (they are
        deferred, see :meth:`flush`) although the targets may have been sent: make the
        same decisions again from the same inputs (budgets, then each vehicle in turn
        from the telemetry sample journaled with the update) and journal them."""
        if self.mission != Mission.RUNNING:
            return
        for vs in completed:
            self.step_budget.check(vs)
        plans = []
        for vs in self.vehicles.values():
            sample = plan_from.get(str(vs.vehicle))
            if sample is None or vs.phase != Phase.IDLE or self.mission != Mission.RUNNING \
                    or vs.starved(self.config.max_moves_without_bearing):
                continue
            vs.telemetry.append(tuple(float(c) for c in sample))
            try:
                plan = self._shown(self._decide(vs))   # no target is sent here
            finally:
                vs.telemetry.clear()   # live telemetry only from the vehicle
            vs.plan_time = plan.time
            vs.reports.expect(*vs.target, self.clock())   # the dead service may have sent it
            plans.append((plan, journaled_plan(plan)))
        if plans:
            self.journal.append_many([("plan", p.vehicle, d) for p, d in plans])
            for p, _d in plans:   # what the service now acts on, for whoever watches (a view: with its candidates)
                self.out.publish("plan", p.to_bytes())
            self.counters["restore.replanned"] += len(plans)
            log.info("restore: recomputed %d plan(s) of the last update", len(plans))


def _clock_seconds(value: Any) -> float:
    """A journaled vehicle clock time, s (ValueError or TypeError if it is none)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{value!r} is no time in s")
    return float(value)


def _sample(value: Any) -> tuple[float, float, float]:
    """A journaled telemetry sample [t s, x m, y m] (ValueError or TypeError if it is none)."""
    if not isinstance(value, list) or len(value) != 3:
        raise ValueError(f"{value!r} is no sample [t, x, y]")
    t, x, y = (_clock_seconds(c) for c in value)
    return (t, x, y)


def restart_anchors(vs: VehicleState, samples, window: float) -> tuple:
    """Where the journal has ``vs`` over the reorder window (``window`` s before its newest
    bearing, and the last position before that), oldest first: its poses (time, believed
    x, y) and the telemetry samples journaled (``samples``, (t, x, y, ...): those its updates
    were planned from, those of a takeover). A late bearing after a restart (its publisher's
    re-delivery) falls between two of them as between two telemetry samples; without them
    the pose nearest it was taken for where it was. () for a vehicle without a pose."""
    if vs.belief is None:
        return ()
    kept = len(vs.pose_beliefs)
    known = [(float(t), *xy) for t, xy in zip(vs.pose_times[len(vs.pose_times) - kept:], vs.pose_beliefs)]
    known += [tuple(float(c) for c in s[:3]) for s in samples]
    known = sorted(set(known))
    horizon = vs.last_bearing_time - window
    first = 0
    while first + 1 < len(known) and known[first + 1][0] <= horizon:
        first += 1
    return tuple(known[first:])

