"""The service's request/reply API: the ``service/{state,config,health,mission}`` queryables.

Requests are JSON; replies are ``{"ok": true, ...}`` or ``{"ok": false, "error": ...}``,
and every refusal is a counted reason on diagnostics. A config change is validated,
tried (one plan with it), journaled, then applied, or journaled as refused; a mission command is a transition of the mission state machine.
"""

from __future__ import annotations

import json
import math
import re
import time
from dataclasses import fields
from typing import Any

import numpy as np

from robustloc.errors import (ConfigError, RobustlocError, StorageError, float_as_written, one_line, shown,
                              unique_names)
from robustloc.graphs.policy import parse_rule
from robustloc.service.config import PLAN_CPU_LIMIT, RUNTIME_KEYS, ServiceConfig
from robustloc.service.failsafe_watch import NOT_RESUMED
from robustloc.service.intake import MAX_PAYLOAD
from robustloc.service.reboots import BOOT_LIKE_WAIT, TWO_CLOCKS_WINDOW
from robustloc.service.vehicles import MISSED_WINDOW, NOT_READY_COMMANDS, Control, Link, Mission, Phase

_INT_MAP = {"type": "object", "propertyNames": {"pattern": "^[0-9]+$"}}
#: in a start's or resume's reply: it waited for the frames of its vehicles that arrived before it
_WAITED = {"description": "in a start's or resume's reply: it waited for the frames of its vehicles that "
                          "arrived before it (service/mission)",
           "type": "object", "required": ["s", "vehicles", "complete"],
           "properties": {"s": {"description": "s from the request's arrival to its taking", "type": "number"},
                          "vehicles": {"type": "array", "items": {"type": "integer"}},
                          "complete": {"description": "every frame they sent before it was taken first (false: "
                                                      "the wait's bound ran out, or a pause or stop came)",
                                       "type": "boolean"}}}
_MISSION = {"type": "object", "required": ["state", "reason", "steps", "max_steps", "paused_by_operator"],
            "properties": {"state": {"enum": [s.value for s in Mission]}, "reason": {"type": "string"},
                           "steps": {**_INT_MAP, "additionalProperties": {"type": "integer"}},
                           "max_steps": {"type": "integer"},
                           "paused_by_operator": {**_INT_MAP, "additionalProperties": {"type": "string"}},
                           "note": {"description": "in a command's reply: \"already <state>\" when the mission "
                                                   "was in the state the command asks for (nothing changed)",
                                    "type": "string"},
                           "waited": _WAITED}}
#: the run-time keys of a config reply, typed as ServiceConfig declares them
_RUNTIME_PROPERTIES = {f.name: {"type": {"int": "integer", "float": "number", "bool": "boolean", "str": "string"}[f.type]}
                       for f in fields(ServiceConfig) if f.name in RUNTIME_KEYS}
_REFUSED = {"type": "object", "required": ["ok", "error"],
            "properties": {"ok": {"const": False}, "error": {"type": "string"}}}
#: JSON Schemas of the ``service/{state,config,health,mission}`` replies (docs/api.md)
REPLY_SCHEMAS = {
    "state": {
        "title": "ServiceState",
        "description": "Everything a dashboard needs (service/state); a get with a payload is refused.",
        "oneOf": [{
            "type": "object",
            "required": ["mission", "config", "vehicles", "estimate", "plans", "counters", "journal", "timings"],
            "properties": {"mission": _MISSION, "config": {"type": "object"}, "vehicles": _INT_MAP,
                           "estimate": {"type": ["object", "null"]}, "plans": _INT_MAP,
                           "counters": {"type": "object", "additionalProperties": {"type": "integer"}},
                           "journal": {"type": "object"}, "timings": {"type": "object"},
                           "dropped": {"type": "integer"}, "pushed_back": {"type": "integer"},
                           "behind": {"type": "boolean"},
                           "commands_waiting": {"description": "starts and resumes waiting for the frames of "
                                                               "their vehicles that arrived before them",
                                                "type": "integer"},
                           "worker_gap_max_s": {"description": "the longest s between two of the worker's loops "
                                                               "since it started: how late a verdict given at its "
                                                               "ticks (a heartbeat lost, a timeout) can come",
                                                "type": "number", "minimum": 0},
                           "links": {**_INT_MAP, "additionalProperties": {
                               "type": "object", "additionalProperties": {"type": "integer"}}}}}, _REFUSED],
    },
    "health": {
        "title": "ServiceHealth",
        "description": "ok or degraded, and why (service/health); a get with a payload is refused.",
        "oneOf": [{
            "type": "object",
            "required": ["status", "reasons", "worker_alive", "mission", "vehicles_waiting",
                         "vehicles_without_bearings", "vehicles_lost", "vehicles_rebooted", "uptime_s"],
            "properties": {"status": {"enum": ["ok", "degraded"]},
                           "reasons": {"type": "array", "items": {"type": "string"}},
                           "worker_alive": {"type": "boolean"},
                           "mission": {"enum": [s.value for s in Mission]},
                           "vehicles_waiting": {"type": "array", "items": {"type": "integer"}},
                           "vehicles_without_bearings": {"type": "array", "items": {"type": "integer"}},
                           "bearings_refused": {
                               "description": "per vehicle (its id as a string) whose bearings were refused since "
                                              "it last had one accepted: how many, and the last reason",
                               "type": "object", "additionalProperties": {
                                   "type": "object", "required": ["since_accepted", "last"],
                                   "properties": {"since_accepted": {"type": "integer", "minimum": 1},
                                                  "last": {"type": "string"}}}},
                           "vehicles_lost": {"type": "array", "items": {"type": "integer"}},
                           "vehicles_rebooted": {"type": "array", "items": {"type": "integer"}},
                           "vehicles_not_ready": {"type": "array", "items": {"type": "integer"}},
                           "vehicles_paused_by_operator": {"type": "array", "items": {"type": "integer"}},
                           "paused_by_operator": {"type": "integer"},
                           "not_resumed": {
                               "description": "per vehicle (its id as a string) paused by its operator although "
                                              "auto_resume_after_own_failsafe is on: why its failsafe's mode was "
                                              "not taken for the vehicle's own failsafe",
                               **_INT_MAP, "additionalProperties": {"type": "string"}},
                           "estimator_failures": {"type": "integer"},
                           "bearing_residual": {
                               "description": "the bearings' global test (graphs.variance): factor = sum of "
                                              "squared normalised innovations (the graph estimator; residuals at "
                                              "the estimate for the implicit one: statistic) / dof, about (true / "
                                              "told bearing std)^2; p_over and p_under its chi-square tails under "
                                              "the told std; null before there is a degree of freedom",
                               "type": ["object", "null"],
                               "required": ["factor", "bearings", "dof", "p_over", "p_under", "verdict",
                                            "statistic"],
                               "properties": {"factor": {"type": "number", "minimum": 0},
                                              "bearings": {"type": "integer", "minimum": 1},
                                              "dof": {"type": "integer", "minimum": 1},
                                              "p_over": {"type": "number", "minimum": 0, "maximum": 1},
                                              "p_under": {"type": "number", "minimum": 0, "maximum": 1},
                                              "verdict": {"enum": ["consistent", "noisier than told",
                                                                   "less noisy than told"]},
                                              "statistic": {"enum": ["innovations", "residuals"]},
                                              "covariance_scale": {"enum": ["model", "residual"]},
                                              "covariance_factor": {"type": "number", "minimum": 1}}},
                           "input_behind": {"type": "boolean"},
                           "other_services": {"type": "array", "items": {"type": "string"}},
                           "uptime_s": {"type": "number"}, "last_update_age_s": {"type": ["number", "null"]}}},
            _REFUSED],
    },
    "config": {
        "title": "ServiceConfigReply",
        "description": "Without a payload the runtime config; with one, the change's result (service/config).",
        "oneOf": [
            {"type": "object", "required": ["criterion", "candidates", "step"], "not": {"required": ["ok"]},
             "properties": _RUNTIME_PROPERTIES},
            {"type": "object", "required": ["ok", "config", "changed"],
             "properties": {"ok": {"const": True}, "config": {"type": "object", "required": ["criterion"],
                                                              "properties": _RUNTIME_PROPERTIES},
                            "changed": {"description": "whether any key took a new value (false: each already "
                                                       "had it; nothing was journaled)",
                                        "type": "boolean"}}},
            _REFUSED],
    },
    "mission": {
        "title": "ServiceMissionReply", "description": "The mission's state after a command (service/mission).",
        "oneOf": [{"type": "object", "required": ["ok", "mission"],
                   "properties": {"ok": {"const": True}, "mission": _MISSION}}, _REFUSED],
    },
}

#: JSON Schemas of the requests a client sends: the payload of a get on ``service/config``
#: (a change) and on ``service/mission`` (a command). Types and names only: the ranges are
#: the service's to check, and it answers a value out of them with its refusal.
REQUEST_SCHEMAS = {
    "config-request": {
        "title": "ServiceConfigChange",
        "description": "A run-time config change, the payload of a get on service/config: one or more run-time "
                       "keys, each name once; integers without a fraction (90, not 90.0); the ranges are checked "
                       "by the service (docs/configuration.md).",
        "type": "object", "minProperties": 1, "additionalProperties": False, "properties": _RUNTIME_PROPERTIES,
    },
    "mission-request": {
        "title": "ServiceMissionCommand",
        "description": "A mission command, the payload of a get on service/mission (without a payload: the "
                       "status); vehicle only with resume, to hand that vehicle back.",
        "type": "object", "required": ["command"], "additionalProperties": False,
        "properties": {"command": {"enum": ["start", "pause", "resume", "stop", "status"]},
                       "vehicle": {"type": ["integer", "null"], "minimum": 1, "maximum": 255}},
        "if": {"required": ["vehicle"], "properties": {"vehicle": {"type": "integer"}}},
        "then": {"properties": {"command": {"const": "resume"}}},
    },
}

#: the run-time keys that end a mission when met (refused once it is completed)
BUDGET_KEYS = ("max_steps", "covariance_budget")
#: the mission commands each state is already the outcome of (answered with a note, nothing changed)
ALREADY = {Mission.RUNNING: ("start", "resume"), Mission.PAUSED: ("pause",), Mission.STOPPED: ("stop",),
           Mission.COMPLETED: ("stop",)}


class ServiceApi:
    """Queryable handlers (mixed into ServiceCore)."""

    def change_config(self, changes: Any) -> dict[str, Any]:
        """Validate, try and apply a run-time config change (journaled first): the reply's
        body, ``{"config": the runtime config, "changed": whether any key took a new value}``;
        ConfigError if bad. A valid change that sets every key to the value it has changes
        nothing: answered ``"changed": false``, neither tried nor journaled, counted
        ``config.unchanged``. An invalid change is refused and counted like any bad input,
        and so is a new budget (BUDGET_KEYS) for a completed mission; a valid one the planner
        cannot run (:meth:`_try_config`) is refused too, the config stays as it was, and the
        refusal is journaled with its reason (never as applied). Nothing changes before the
        change's row is durable: a write that fails (StorageError) leaves the config, the
        vehicles and the mission as they were."""
        if not isinstance(changes, dict):
            self.reject("config", "payload must be a JSON object")
            raise ConfigError("config change must be a JSON object")
        try:
            new = self.config.with_changes(changes, runtime_only=True)
        except ConfigError as exc:
            self.reject("config", str(exc))
            raise
        if new.runtime_dict() == self.config.runtime_dict():   # each key as it is (a criterion's alias included)
            self.counters["config.unchanged"] += 1
            return {"config": new.runtime_dict(), "changed": False}
        budgets = [k for k in BUDGET_KEYS if k in changes and getattr(new, k) != getattr(self.config, k)]
        if budgets and self.mission == Mission.COMPLETED:
            # a completed mission is over: a new budget would be shown beside steps it did not govern
            why = (f"cannot change {', '.join(budgets)}: the mission is completed ({self.mission_reason}) and stays "
                   "so; a new --journal starts another mission")
            self.reject("config", why)
            raise ConfigError(why)
        try:
            self._try_config(new)
        except ConfigError as exc:
            self.journal.append("config", {"refused": changes, "error": str(exc), "reason": "refused"})
            self.counters["config.refused"] += 1
            self.reject("config", str(exc))
            raise
        event = ("config", None, {"config": new.runtime_dict(), "reason": "request", "changes": changes})
        over, done = self.step_budget.over(new.max_steps) if "max_steps" in budgets else ([], None)

        def apply() -> None:
            self.config = new
            for vs in over:   # lowered to its steps done, or below: no further step
                vs.phase = Phase.DONE

        if done is None:
            self.journal.append_many([event])
            apply()
            if "max_steps" in budgets:
                # raised: a vehicle done for want of steps drives again, as a restart would find it
                self.step_budget.under_again(self.clock())
        else:   # the change and the completion it causes in one transaction
            self._set_mission(Mission.COMPLETED, done, also=[event], then=apply)
        self.counters["config.changes"] += 1
        return {"config": new.runtime_dict(), "changed": True}

    def _try_config(self, new: Any) -> None:
        """Plan once with ``new`` for a vehicle that could be planned now (nothing is sent or
        kept, the draws come from a generator of its own): ConfigError if the planner fails
        (memory, numerics) or takes more than PLAN_CPU_LIMIT s of CPU, so the running config
        stays. Without a vehicle to plan for there is nothing to try."""
        vs = next((vs for vs in self.vehicles.values() if vs.registered and vs.telemetry), None)
        if vs is None:
            return
        if parse_rule(new.criterion).family == "adaptive":
            # the estimator's range floor is computed once per entry test and kept: its cost
            # is not a plan's, and a second identical request must get the same answer
            self.est.range_floor(self.est.pose(vs.vehicle))
        t0 = time.thread_time()
        try:
            self.decisions.plan(vs, config=new, rng=np.random.default_rng(0))
        except (MemoryError, ArithmeticError, ValueError, RobustlocError) as exc:
            raise ConfigError(f"cannot apply: the planner fails with it ({type(exc).__name__}: {exc})") from exc
        cpu = time.thread_time() - t0
        if cpu > PLAN_CPU_LIMIT:
            raise ConfigError(f"cannot apply: one plan with it takes {1e3 * cpu:.0f} ms of CPU "
                              f"(limit {1e3 * PLAN_CPU_LIMIT:.0f} ms)")

    def mission_command(self, command: str | None, vehicle: int | None = None) -> dict[str, Any]:
        """start, pause, resume, stop or status. ``{"command": "resume", "vehicle": N}`` hands
        vehicle N alone back to the running mission (from its operator: the only way a
        paused-by-operator vehicle is commanded again; or held for want of bearings); it is
        refused while the mission is not running, which ``resume`` or ``start`` does. A resume
        without a vehicle leaves operators' vehicles alone. A command whose state the mission
        is already in (a pause of a paused one, a stop of a stopped or completed one, a start
        or resume of a running one that has no vehicle held for want of bearings, a resume of
        a vehicle the running mission already drives) changes, journals and sends nothing
        (a moving vehicle's target is not sent again): the status, with ``note``
        ``"already <state>"``."""
        now = self.clock()
        was = self.mission
        changed = False   # a vehicle handed back or given moves again (journaled): no note
        vs_one = None
        if vehicle is not None:
            vs_one = self.vehicles.get(vehicle)
            if command != "resume" or vs_one is None:
                why = (f"unknown vehicle {shown(vehicle)}" if vs_one is None and command == "resume"
                       else f"a vehicle is named only with resume, not {shown(command)}")
                self.reject("mission", why)
                raise ConfigError(why)
        if command in (None, "", "status"):
            pass
        elif vs_one is not None:
            changed = self._resume_vehicle_request(vs_one, now)
        elif command == "start" or command == "resume":
            if self.mission == Mission.COMPLETED:
                self.reject("mission", f"{command}: mission already {self.mission}")
                raise ConfigError(f"mission already {self.mission}: {self.mission_reason}")
            out = [v for v, vs in self.vehicles.items() if vs.phase == Phase.OUT]
            if len(out) == len(self.vehicles):
                # a rebooted vehicle never rejoins (its clock and maybe its origin are new):
                # a running mission with nothing to drive would contradict health
                why = (f"cannot {command}: every vehicle rebooted and is out of the mission (vehicles {out}); "
                       f"the mission stays {self.mission}: start a new --journal to drive them again")
                self.reject("mission", why)
                raise ConfigError(why)
            if self.mission != Mission.RUNNING:
                self._set_mission(Mission.RUNNING, command)
            for vs in self.vehicles.values():
                unheld = self._unhold_on_request(vs, command)
                changed |= unheld
                # a running mission already drives the others: their targets are out, nothing to send
                if vs.link == Link.READY and (unheld or was != Mission.RUNNING):
                    self._resume_vehicle(vs, now)
        elif command == "pause":
            if self.mission not in (Mission.RUNNING, Mission.PAUSED):
                self.reject("mission", f"pause: mission is {self.mission}")
                raise ConfigError(f"cannot pause a {self.mission} mission")
            if self.mission == Mission.RUNNING:
                self._set_mission(Mission.PAUSED, "request")
        elif command == "stop":
            # a stopped mission keeps why it stopped; a completed one stays so: nothing is left to stop
            if self.mission not in (Mission.STOPPED, Mission.COMPLETED):
                self._set_mission(Mission.STOPPED, "request")
        else:
            self.reject("mission", f"unknown mission command {shown(command)}")
            raise ConfigError(f"unknown mission command {shown(command)}: use start, pause, resume, stop or status")
        status = self.mission_status()
        if command in ALREADY.get(was, ()) and not changed:
            status["note"] = f"already {was}"
        return status

    def _resume_vehicle_request(self, vs: Any, now: float) -> bool:
        """``{"command": "resume", "vehicle": N}``: vehicle N alone goes on with the running
        mission (the others and the mission's state are untouched); ConfigError if the
        mission is not running or the vehicle rebooted. True if it was its operator's, awaited
        its failsafe's words (:attr:`FailsafeFacts.wait`: the operator has said it is
        the service's) or was held for want of bearings; one the service already drives is
        left as it is (its target is out: nothing is sent)."""
        v = vs.vehicle
        why = None
        if vs.phase == Phase.OUT:
            why = (f"cannot resume vehicle {v}: it rebooted and is out of the mission (a rebooted vehicle never "
                   "rejoins: start a new --journal to drive it again)")
        elif self.mission != Mission.RUNNING:
            why = (f"cannot resume vehicle {v}: the mission is {self.mission}"
                   + (f" ({self.mission_reason}): nothing is left to drive" if self.mission == Mission.COMPLETED
                      else '; send {"command": "resume"} (or "start") for the mission first, then this vehicle'))
        if why is not None:
            self.reject("mission", why)
            raise ConfigError(why)
        released = vs.control == Control.OPERATOR
        if released:   # configured again: once ready, it goes on from there (_configure)
            self.handover.release(vs, now, f"resume request for vehicle {v}")
        elif vs.failsafe.wait is not None:   # the operator says whose it is: no wait for its words
            released = True
            self.handover.end_failsafe_wait(vs, now, f"resume request for vehicle {v}")
        unheld = self._unhold_on_request(vs, "resume")
        if unheld and not released and vs.link == Link.READY:
            self._resume_vehicle(vs, now)
        return released or unheld

    def _unhold_on_request(self, vs: Any, command: str) -> bool:
        """A start or resume gives ``vs``, if held for want of bearings, another
        max_moves_without_bearing moves (a sensor that measures only on arrival): journaled,
        so a restore counts the same. True if it did."""
        if vs.phase == Phase.NO_BEARINGS and vs.control == Control.SERVICE:
            why = f"{command}: vehicle {vs.vehicle} held for want of bearings may move again"
            self.journal.append("control", {"vehicle": vs.vehicle, "control": vs.control, "reason": why},
                                vehicle=vs.vehicle)
            self.own_changes.count_blind_afresh(vs, why)
            return True
        return False

    def command_order(self, name: str, payload: bytes) -> tuple[int, ...] | None:
        """Where request ``payload`` to queryable ``name`` goes among the vehicles' frames
        (service.daemon): the vehicles whose frames that arrived before it it is taken after,
        for a start or resume (it hands them to the service: an operator's change that came
        first is taken first); ``()`` for a pause or stop (they take control away: taken at once,
        with every request before them); None for any other (a read, a config change, a request
        that is refused): answered in its turn, nothing to order."""
        mission = mission_request(name, payload)
        if mission is None:
            return None
        command, vehicle = mission
        if command in URGENT_COMMANDS and vehicle is None:
            return ()
        if command not in ("start", "resume"):
            return None
        if vehicle is None:
            return tuple(self.vehicles)
        named = command == "resume" and isinstance(vehicle, int) and not isinstance(vehicle, bool)
        return (vehicle,) if named and vehicle in self.vehicles else None

    def request(self, name: str, payload: bytes) -> dict[str, Any]:
        """Answer a ``config`` or ``mission`` queryable request with a payload (JSON bytes):
        ``{"ok": true, ...}`` or ``{"ok": false, "error": ...}``; every refusal is counted."""
        try:
            why = unread_refusal(name, len(payload))
            if why is not None:
                self.reject(name, why)
                raise ConfigError(why)
            try:
                # no payload is a read: for service/mission, its status
                request = _DECODE_REQUEST(payload.decode("utf-8")) if payload \
                    else {"command": "status"} if name == "mission" else {}
            except (UnicodeDecodeError, ValueError, RecursionError) as exc:
                self.reject(name, f"request is not JSON: {exc}")
                raise ConfigError(f"request is not JSON: {exc}") from exc
            if name == "config":
                return {"ok": True, **self.change_config(request)}
            if name == "mission":
                cmd = request.get("command") if isinstance(request, dict) else None
                veh = request.get("vehicle") if isinstance(request, dict) else None
                # a field it does not know (a config change sent here by mistake) and a
                # payload without a command ({}, "") are refused, not read as a status
                # request that would answer ok (a get without a payload is that read)
                if not isinstance(request, dict) or not isinstance(cmd, str) or not cmd or (
                        veh is not None and (isinstance(veh, bool) or not isinstance(veh, int))) or (
                        set(request) - {"command", "vehicle"}):
                    usage = ('mission request must be {"command": "start|pause|resume|stop|status"}, '
                             'or {"command": "resume", "vehicle": N}')
                    self.reject(name, usage)
                    raise ConfigError(usage)
                return {"ok": True, "mission": self.mission_command(cmd, veh)}
            return {"ok": False, "error": f"unknown queryable {name}"}
        except StorageError:
            raise   # not a refused request: the service cannot go on (fail-stop)
        except RobustlocError as exc:
            return {"ok": False, "error": one_line(str(exc))}

    def mission_status(self) -> dict[str, Any]:
        return {"state": self.mission, "reason": self.mission_reason,
                "steps": {v: vs.steps for v, vs in self.vehicles.items()},
                "max_steps": self.config.max_steps,
                "paused_by_operator": {v: vs.control_reason for v, vs in self.vehicles.items()
                                       if vs.control == Control.OPERATOR}}

    def state(self) -> dict[str, Any]:
        now = self.clock()
        snap = self.snapshot
        return {
            "mission": self.mission_status(),
            "config": self.config.runtime_dict(),
            "vehicles": {v: vs.to_dict(now, self.heard_at(vs)) for v, vs in self.vehicles.items()},
            "estimate": None if snap is None else {
                "step": snap.step, "observable": snap.observable, "reason": snap.reason,
                "source": None if snap.source is None else [float(c) for c in snap.source],
                "source_cov": None if snap.known_cov is None else np.asarray(snap.known_cov).tolist(),
                "bearings": snap.bearings},
            "plans": {v: p.to_dict() for v, p in self.last_plan.items()},
            "counters": dict(self.counters),
            "journal": {"path": str(self.journal.path), "events": self.restored_events + self.journal.appended},
            "timings": dict(self.timings),
        }

    def _refused_since(self, vehicle: int) -> str:
        """Why a vehicle has had no bearing accepted lately, if its bearings were refused: ""
        when none was (then none came)."""
        vs = self.vehicles[vehicle]
        if not vs.bearings_refused:
            return ""
        return f" ({vs.bearings_refused} of its bearings refused since its last accepted one; the last: " \
               f"{vs.bearing_refusal})"

    def health(self, worker_alive: bool) -> dict[str, Any]:
        now = self.clock()
        lost = [v for v, vs in self.vehicles.items() if vs.link == Link.LOST]
        rebooted = [v for v, vs in self.vehicles.items() if vs.link == Link.REBOOTED]
        # commanded to GUIDED and armed again and again, still not ready (pre-arm checks fail)
        not_ready = [v for v, vs in self.vehicles.items() if self.mission == Mission.RUNNING
                     and vs.link == Link.CONFIGURING and vs.control == Control.SERVICE
                     and vs.configure_commands >= NOT_READY_COMMANDS]
        # configured but never heard: no heartbeat since the service started
        waiting = [v for v, vs in self.vehicles.items() if vs.link == Link.WAITING]
        # held: they moved max_moves_without_bearing times in a row without a new bearing
        blind = [v for v, vs in self.vehicles.items() if vs.phase == Phase.NO_BEARINGS]
        # behind on its input: its queue full, inputs held upstream, no command started until caught up
        behind = self.behind_until() == math.inf
        reasons = ([] if worker_alive else ["the worker is not alive"]) + [
            f"vehicle {v}: its autopilot's heartbeat says {vs.not_rover}: not an ArduPilot Rover, nothing sent"
            for v, vs in self.vehicles.items() if vs.not_rover is not None] + [
            f"vehicle {v}: {why}" for group, why in (
                (waiting, "never heard (waiting for its heartbeat)"), (lost, "heartbeat lost"),
                (rebooted, "rebooted, out of the mission"), (not_ready, "not ready (GUIDED and arming refused)"))
            for v in group] + [
            f"vehicle {v}: its positions are refused: {vs.position_refused}"
            for v, vs in self.vehicles.items() if vs.position_refused is not None] + [
            f"vehicle {v}: its telemetry comes on two clocks (two autopilots with SYSID_THISMAV {v}?)"
            for v, vs in self.vehicles.items()
            if vs.two_clocks_wall is not None and now - vs.two_clocks_wall <= TWO_CLOCKS_WINDOW] + [
            f"vehicle {v}: disarmed out of GUIDED as after a reboot, {now - vs.boot_like[1]:.0f} s ago: nothing "
            "sent until its telemetry tells a reboot from an operator's change"
            for v, vs in self.vehicles.items()
            if vs.boot_like is not None and now - vs.boot_like[1] > BOOT_LIKE_WAIT] + [
            f"vehicle {v}: {vs.bearings_missed} bearing(s) lost in transit (no longer in its sensor's cache)"
            for v, vs in self.vehicles.items()
            if vs.missed_wall is not None and now - vs.missed_wall <= MISSED_WINDOW] + [
            f"vehicle {v}: {vs.gap_bearings} bearing(s) refused, stamped in a gap of its telemetry "
            "(its frames lost on the way)"
            for v, vs in self.vehicles.items()
            if vs.gap_wall is not None and now - vs.gap_wall <= MISSED_WINDOW] + [
            f"vehicle {v}: no bearings: held after {self.config.max_moves_without_bearing} moves without one"
            + self._refused_since(v) for v in blind] + [
            f"vehicle {v}: its latest plan failed ({why}): the fallback heading was sent"
            for v, why in sorted(self.plan_failed.items())] + (
            ["behind on its input (queue full, inputs held upstream)"] if behind else [])
        status = "degraded" if reasons else "ok"
        return {"status": status, "reasons": reasons, "worker_alive": worker_alive, "mission": self.mission,
                "vehicles_waiting": waiting, "vehicles_without_bearings": blind,
                "bearings_refused": {v: {"since_accepted": vs.bearings_refused, "last": vs.bearing_refusal}
                                     for v, vs in self.vehicles.items() if vs.bearings_refused},
                "vehicles_lost": lost, "vehicles_rebooted": rebooted, "vehicles_not_ready": not_ready,
                "input_behind": behind,
                "vehicles_paused_by_operator": [v for v, vs in self.vehicles.items() if vs.control == Control.OPERATOR],
                "paused_by_operator": self.counters.get("vehicle.paused_by_operator", 0),
                "not_resumed": {v: vs.control_reason.partition(NOT_RESUMED)[2] for v, vs in self.vehicles.items()
                                if vs.control == Control.OPERATOR and NOT_RESUMED in vs.control_reason},
                "uptime_s": round(now - self.started_wall, 3),
                "last_update_age_s": None if self.last_update_wall is None else round(now - self.last_update_wall, 3),
                "estimator_failures": self.counters.get("estimator.failures", 0),
                "bearing_residual": self.bearing_residual()}

    def bearing_residual(self) -> dict[str, Any] | None:
        """health's ``bearing_residual``: the estimator's latest global test of the bearings
        (``EstimatorBase.variance_test``, read at its updates), with the covariance setting and
        the factor the published covariance carries; None before there is one."""
        vt = getattr(self.est, "variance_test", None)
        if vt is None:
            return None
        scale = self.config.covariance_scale
        return dict(vt.to_dict(), covariance_scale=scale,
                    covariance_factor=round(vt.covariance_factor if scale == "residual" else 1.0, 4))


def read_only_refusal(what: str) -> str:
    """Why a get with a payload on the read-only ``what`` (``service/state``, ``estimate``)
    is refused, whatever the payload: a payload makes a get a write, and a read has nothing
    to write."""
    return f"{what} is read-only: a get with a payload is a write; send it without one"


def unread_refusal(name: str, size: int) -> str | None:
    """Why a request of ``size`` payload bytes on queryable ``service/<name>`` is refused
    before its payload is read, if it is: any payload on the reads ``state`` and ``health``
    (a payload makes a get a write, and these have nothing to write: whatever the payload
    is, JSON or not, small or large, the answer is this one), more than MAX_PAYLOAD bytes on
    the others. The daemon refuses an oversized one at the door with it, so that a flood of
    large requests is not copied and held for the worker."""
    if name in ("state", "health") and size:
        return read_only_refusal(f"service/{name}")
    if size > MAX_PAYLOAD:
        return f"request of {size} bytes exceeds {MAX_PAYLOAD}"
    return None


def health_now(health: dict[str, Any], problems: list[str], worker_alive: bool, uptime_s: float,
               last_update_age_s: float | None, **fields: Any) -> dict[str, Any]:
    """The ``service/health`` reply as of the moment a get is answered: ``health`` (the
    worker's last snapshot, made with ``worker_alive=True``) with ``problems`` (the worker not
    alive, the journal writer stalled, another service on the prefix) leading its reasons,
    the status they make, and the ages computed now; ``fields`` are added as they are."""
    reasons = list(problems) + list(health.get("reasons", []))
    return dict(health, status="degraded" if reasons else "ok", reasons=reasons, worker_alive=worker_alive,
                uptime_s=round(uptime_s, 3),
                last_update_age_s=None if last_update_age_s is None else round(last_update_age_s, 3), **fields)


def health_text(h: dict[str, Any]) -> tuple[str, str]:
    """(level, text) of a ``service/health`` reply for a person, "info" when ok, "warning"
    when degraded: its status, each of its reasons (why it is degraded), the mission, and
    the vehicles their operator holds. ``robustloc view``, ``serve``'s live view and
    ``robustloc client`` say the service's health with it."""
    tail = f"mission {h.get('mission')}"
    paused = h.get("vehicles_paused_by_operator") or []
    if paused:
        tail += f", vehicles {list(paused)} paused by their operator"
    text = f"service {h.get('status')}: " + "; ".join([*(h.get("reasons") or []), tail])
    return ("info" if h.get("status") == "ok" else "warning"), text


_DURATION = re.compile(r"\d+(?:\.\d+)? s\b")
#: a held vehicle's refused bearings (:meth:`ServiceApi._refused_since`): their count and last
#: reason change with each bearing refused, up to the end of its health reason
_REFUSED = re.compile(r" \(\d+ of its bearings refused since its last accepted one; the last: .*?\)(?=; |$)")


def health_gist(text: str) -> str:
    """A :func:`health_text` text without its durations ("for 8.1 s") and without the count
    and last reason of a held vehicle's refused bearings: what a log of the health's
    changes compares, so a stall is logged when it starts, not at every poll."""
    return _DURATION.sub("_ s", _REFUSED.sub(" (its bearings refused)", text))


def _no_constant(name: str) -> float:
    raise ValueError(f"non-finite number {name} is not allowed")


#: one decoder made once for the config and mission requests
_DECODE_REQUEST = json.JSONDecoder(parse_constant=_no_constant, parse_float=float_as_written,
                                   object_pairs_hook=unique_names).decode

#: mission commands that take control away, so only make the service do less: the daemon's
#: worker takes them at its next step, ahead of the inputs queued before them
#: (worker.Requests.put), and at once among the vehicles' frames (command_order)
URGENT_COMMANDS = ("pause", "stop")


def mission_request(name: str, payload: bytes) -> tuple[Any, Any] | None:
    """(command, vehicle) of a ``mission`` request with ``payload``, as read before the worker
    checks it (either may be of any JSON type, or None when absent); None for another
    queryable, no payload, or one that is no JSON object."""
    if name != "mission" or not payload or len(payload) > MAX_PAYLOAD:
        return None
    try:
        request = _DECODE_REQUEST(payload.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    return (request.get("command"), request.get("vehicle")) if isinstance(request, dict) else None


def is_urgent(name: str, payload: bytes) -> bool:
    """Whether a request with ``payload`` is a mission stop or pause (URGENT_COMMANDS, no
    vehicle named); anything else, a malformed request included (the worker refuses it in
    its turn), is not."""
    mission = mission_request(name, payload)
    return mission is not None and isinstance(mission[0], str) and mission[0] in URGENT_COMMANDS \
        and mission[1] is None
