"""Service configuration: one frozen dataclass, a TOML file, CLI overrides.

Every key has a default; docs/configuration.md lists them all. A TOML file (read with
``tomllib``) may set any key under ``[service]`` and the Zenoh keys under ``[zenoh]``::

    [service]
    vehicles = [1]
    criterion = "posterior-d"
    journal = "journal.db"

    [zenoh]
    listen = ["tcp/127.0.0.1:7447"]

Unknown sections and keys, wrong types and out-of-range values raise
:class:`robustloc.errors.ConfigError` with one clear line (``allow_unknown``: unknown
ones are warned about instead and listed in :attr:`ServiceConfig.warnings`). Three keys can change at run time through the ``service/config``
queryable: ``criterion`` (a decision rule name of :mod:`robustloc.graphs.policy`, which
fixes the horizon), ``candidates``, ``step`` (plus ``refine``, ``guard``, ``max_steps``,
``covariance_budget``, ``plan_candidates``), see :data:`RUNTIME_KEYS`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from robustloc.bridges import keys
from robustloc.errors import ConfigError, InputError, kind_text, number_as_float, shown
from robustloc.graphs.mission import MissionModel
from robustloc.graphs.planner import REFINE_SCORED
from robustloc.graphs.records import BEARING_STD_MAX, COVARIANCE_SCALES, EstimatorConfig
from robustloc.graphs.policy import canonical_rule_name, parse_rule
from robustloc.scenario_files import STEP_RANGE_M, load_mission, read_toml

log = logging.getLogger(__name__)

ESTIMATORS = ("graph", "implicit")
#: the planner's bounds: candidate headings, and (candidates + refinement) x bearings scored
#: per candidate (policy.Rule.scored_bearings: the horizon, times the hypotheses of the
#: expected family) a plan; at the bound a plan takes about 10 ms and 10-20 MB
#: (``python benchmarks/planner.py``)
MAX_CANDIDATES = 36_000
#: candidates a plan may carry for a view (``plan_candidates``): one a degree. They are
#: built, encoded and published with every plan (after its target is sent); their cost
#: grows with N (``python benchmarks/plan_message.py``, docs/performance.md)
MAX_SHOWN_CANDIDATES = 360
PLAN_BUDGET = 144_000
#: s of CPU one plan may take; a run-time config change whose trial plan takes longer is refused
PLAN_CPU_LIMIT = 0.05
#: the service's default MAVLink system id: distinct from the 255 of MAVProxy, QGroundControl
#: and Mission Planner (a ground station alongside must stay distinguishable) and from the
#: low ids vehicles take; an autopilot's SYSID_MYGCS names it when the service's heartbeat,
#: not a human's ground station, is to feed the vehicle's GCS failsafe
SERVICE_SYSTEM_ID = 245
#: what the service commands the vehicles it controls when a mission ends
ON_COMPLETE = ("hold", "disarm", "rtl", "none")
#: the most steps or re-sends a count may ask for (a 32-bit signed integer, as every JSON reader holds)
MAX_COUNT = 2**31 - 1
#: every duration setting, s: (0 is refused, the largest accepted). Finite bounds: a vehicle
#: silent for longer than the heartbeat timeout is lost, a target not reached in an hour is
#: re-sent, so no setting can switch either check off for good
DURATIONS = {
    "arrival_timeout": (True, 3600.0),
    "bearing_timeout": (True, 3600.0),
    "heartbeat_timeout": (True, 120.0),
    "command_retry": (True, 60.0),
    "backlog_grace": (False, 600.0),
    "reorder_window": (False, 60.0),
}
#: m/s²: the largest max_acceleration (10 g: no ground vehicle the service drives reaches it)
MAX_ACCELERATION = 100.0
#: Hz: the telemetry rates the service may ask a vehicle for (0: it asks for none). Below 1 Hz
#: is no ask (ArduPilot's least stock SRn_ rate); above 50 Hz no SRn_ parameter goes
TELEMETRY_RATE_HZ = (1.0, 50.0)
RUNTIME_KEYS = ("criterion", "candidates", "step", "refine", "guard", "max_steps", "covariance_budget",
                "plan_candidates")
ZENOH_KEYS = ("mode", "listen", "connect", "config_file", "multicast_scouting")
# what the graph is built with: journaled at start (with the scenario's resolved mission
# model, ServiceConfig.estimator_dict), so a replay and a restart rebuild the same graph
ESTIMATOR_KEYS = ("estimator", "lag", "scenario", "covariance_scale")
#: the type of every entry of a list setting (its values checked after: vehicle ids, locators)
LIST_ITEMS = {"vehicles": int, "zenoh_listen": str, "zenoh_connect": str}
#: ServiceConfig fields that are not settings (no TOML key, no flag, not in to_dict)
NOT_SETTINGS = ("warnings", "mission_model")


@dataclass(frozen=True)
class ServiceConfig:
    """All settings of ``robustloc serve`` (units in the names' docs; docs/configuration.md's table)."""

    prefix: str = "robustloc"               # Zenoh key prefix
    vehicles: tuple[int, ...] = (1,)        # MAVLink system ids of the vehicles to drive
    scenario: str = "paper-2016"            # noise model and step defaults (never the truth)
    criterion: str = "posterior-d"          # decision rule name, see graphs.policy (e.g. lookahead-d)
    candidates: int = 360                   # candidate headings per plan
    refine: bool = True                     # local refinement around the best candidate
    guard: bool = True                      # TrapGuard on uncertainty/posterior/lookahead rules
    plan_candidates: int = 0                # grid headings carried, with their scores, on each plan (a live view); 0 = none
    step: float = 0.0                       # m per step; 0 = the scenario's step
    estimator: str = "graph"                # "graph" (iSAM2) or "implicit" (pseudo-linear)
    lag: int = EstimatorConfig.lag          # fixed-lag window of the graph, updates (the comparison's too)
    covariance_scale: str = "model"         # published source covariance: "model", or "residual" (x the bearings' variance factor when significantly > 1)
    max_steps: int = 120                    # per vehicle; 0 = no step budget
    covariance_budget: float = 0.0          # m; stop when sqrt(lambda_max(Sigma_s)) <= this; 0 = off
    arrival_tolerance: float = 0.0          # m; 0 = 10 % of the step
    arrival_timeout: float = 10.0           # s wall before a target is re-sent
    max_resends: int = 2                    # re-sends before the step is reported and re-planned
    max_moves_without_bearing: int = 2      # moves in a row without a new bearing of its own; then the vehicle is held
    bearing_timeout: float = 5.0            # s wall waiting for the bearing after arrival
    heartbeat_timeout: float = 3.0          # s without vehicle heartbeat -> stop commanding
    command_retry: float = 1.0              # s between GUIDED/arm retries
    backlog_grace: float = 10.0             # s of its own push-back on input not held against a vehicle's link
    reorder_window: float = 1.0             # s: older bearings within it are inserted in order
    max_acceleration: float = 6.0           # m/s²: vehicles' largest, speed change and turn together; 0 = unknown
    telemetry_rate_hz: float = 4.0          # Hz of LOCAL_POSITION_NED and ATTITUDE asked of a slower vehicle; 0 = ask none
    sigma_floor: float = -1.0               # rad: least bearing std used; -1 = the scenario's; 0 = trust the sensor
    journal: str = "robustloc-journal.db"   # SQLite journal (WAL, synchronous=FULL)
    system_id: int = SERVICE_SYSTEM_ID      # our MAVLink system id: not a ground station's 255
    component_id: int = 191                 # MAV_COMP_ID_ONBOARD_COMPUTER (a companion computer)
    autopilot_component: int = 1            # the vehicles' autopilot's component id (ArduPilot's: 1; a PX4 is refused whatever it is)
    autostart: bool = True                  # start the mission as soon as a vehicle is ready
    rounds: bool = False                    # a fleet in lockstep rounds: the update waits for every driven vehicle's report
    on_complete: str = "hold"               # at the mission's end (and on shutdown): hold | disarm | rtl | none
    auto_resume_after_own_failsafe: bool = False   # re-take a vehicle that failsafed while its link was lost
    target_reports: bool = True             # a reported guided destination not the service's is an operator's (false: OA_TYPE > 0)
    signing_key: str = ""                   # path to a 32-byte MAVLink 2 key file (0600); "" = off
    bearing_key: str = ""                   # HMAC key file(s) of bearings, as signing_key; {vehicle} -> id; "" = off
    zenoh_mode: str = "peer"
    zenoh_listen: tuple[str, ...] = ()
    zenoh_connect: tuple[str, ...] = ()
    zenoh_config: str = ""                  # zenoh JSON5 file replacing the defaults
    zenoh_multicast_scouting: bool = False  # UDP multicast discovery of peers (off: explicit endpoints only)
    warnings: tuple[str, ...] = field(default=(), compare=False)
    #: the mission model ``scenario`` resolved to, once read (a file's contents at that
    #: time, or a journal's record of them); None: read ``scenario`` when asked
    mission_model: MissionModel | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        _validate(self)

    # -- derived -------------------------------------------------------------------------
    def mission(self) -> MissionModel:
        """The mission model named by ``scenario``: :attr:`mission_model` once resolved, else
        a preset or a scenario TOML file read now (its truth keys, source, start, ..., are
        never read)."""
        return self.mission_model if self.mission_model is not None else load_mission(self.scenario)

    def with_mission(self, model: MissionModel) -> "ServiceConfig":
        """A copy whose ``scenario`` is resolved to ``model`` (no file is read again)."""
        return replace(self, mission_model=model)

    def resolved(self) -> "ServiceConfig":
        """A copy with ``scenario`` read now and kept (:meth:`with_mission`)."""
        return self if self.mission_model is not None else self.with_mission(load_mission(self.scenario))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for name in NOT_SETTINGS:
            d.pop(name)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    def runtime_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in RUNTIME_KEYS}

    def estimator_dict(self) -> dict[str, Any]:
        """What the graph is built with, as the journal records it: ESTIMATOR_KEYS and the
        scenario's mission model (``mission``: every MissionModel field)."""
        return {**{k: getattr(self, k) for k in ESTIMATOR_KEYS}, "mission": asdict(self.mission())}

    def with_changes(self, changes: dict[str, Any], *, runtime_only: bool = False) -> "ServiceConfig":
        """A validated copy with ``changes`` applied (ConfigError, self unchanged, if invalid)."""
        if not isinstance(changes, dict) or not changes:
            raise ConfigError("config change must be a non-empty JSON object")
        allowed = RUNTIME_KEYS if runtime_only else setting_names()
        bad = sorted(set(changes) - set(allowed))
        if bad:
            named = ", ".join(shown(k, 32) for k in bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
            raise ConfigError(f"cannot change {named} at run time (allowed: {', '.join(allowed)})")
        coerced = {k: _coerce(k, v) for k, v in changes.items()}
        if coerced.get("scenario", self.scenario) != self.scenario:
            coerced["mission_model"] = None   # another scenario: read when asked
        return replace(self, **coerced)


def setting_names() -> tuple[str, ...]:
    """The settings of ServiceConfig (its fields but NOT_SETTINGS), in declaration order."""
    return tuple(f.name for f in fields(ServiceConfig) if f.name not in NOT_SETTINGS)




def plan_work(candidates: int, refine: bool, per_candidate: int) -> int:
    """Bearings one plan scores: every candidate heading (and the refinement's), each
    scoring ``per_candidate`` bearings (policy.Rule.scored_bearings)."""
    return (candidates + (REFINE_SCORED if refine else 0)) * per_candidate


def max_candidates(criterion: str, refine: bool = True) -> int:
    """The most candidate headings the planner's budget allows with ``criterion``."""
    per_candidate = parse_rule(criterion).scored_bearings
    return min(MAX_CANDIDATES, PLAN_BUDGET // per_candidate - (REFINE_SCORED if refine else 0))


def _coerce(name: str, value: Any) -> Any:
    """Check one value's type against the dataclass field; tuples from lists."""
    default = getattr(ServiceConfig, name, None) if name not in NOT_SETTINGS else ()
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {kind_text(value)}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} must be an integer, got {kind_text(value)}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name} must be a number, got {kind_text(value)}")
        try:
            return number_as_float(value) + 0.0   # -0.0 is 0.0 (shown and journaled as such)
        except InputError as exc:   # 400 digits: an int no float holds
            raise ConfigError(f"{name} {exc}") from None
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {kind_text(value)}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name} must be a list, got {kind_text(value)}")
        item = LIST_ITEMS.get(name)
        for i, v in enumerate(value):
            if item is int and (isinstance(v, bool) or not isinstance(v, int)):
                raise ConfigError(f"{name}[{i}] must be an integer, got {kind_text(v)}")
            if item is str and not isinstance(v, str):
                raise ConfigError(f"{name}[{i}] must be a string, got {kind_text(v)}")
        return tuple(value)
    return value


def _validate(c: ServiceConfig) -> None:
    for name in setting_names():
        _coerce(name, getattr(c, name))
    if c.mission_model is not None and not isinstance(c.mission_model, MissionModel):
        raise ConfigError(f"mission_model must be a MissionModel, got {c.mission_model!r}")
    try:
        keys.check_prefix(c.prefix)
    except InputError as exc:
        raise ConfigError(f"prefix: {exc}") from exc
    if " " in c.prefix:   # a concrete key, and one a shell and a get on the command line take as is
        raise ConfigError(f"prefix {c.prefix!r} must not contain spaces")
    if not c.vehicles or len(set(c.vehicles)) != len(c.vehicles):
        raise ConfigError(f"vehicles must be a non-empty list of distinct system ids, got {list(c.vehicles)}")
    for v in c.vehicles:
        try:
            keys.check_vehicle_id(v, "each vehicle id")
        except InputError as exc:
            raise ConfigError(str(exc)) from exc
    try:
        key = canonical_rule_name(c.criterion)
    except InputError as exc:
        raise ConfigError(f"criterion: {exc}") from exc
    object.__setattr__(c, "criterion", key)
    rule = parse_rule(key)
    work = plan_work(c.candidates, c.refine, rule.scored_bearings)
    if work > PLAN_BUDGET:
        refine = f" + {REFINE_SCORED} refined" if c.refine else ""
        raise ConfigError(f"candidates {c.candidates}{refine} x {rule.scored_bearings} bearings scored per candidate "
                          f"by {key} = {work} exceeds the planner's budget of {PLAN_BUDGET} scored bearings a plan "
                          f"(one plan <= 50 ms, <= 64 MB); at most {max_candidates(key, c.refine)} candidates with it")
    if c.on_complete not in ON_COMPLETE:
        raise ConfigError(f"on_complete must be one of {', '.join(ON_COMPLETE)}, got {c.on_complete!r}")
    if c.estimator not in ESTIMATORS:
        raise ConfigError(f"estimator must be one of {ESTIMATORS}, got {c.estimator!r}")
    if c.covariance_scale not in COVARIANCE_SCALES:
        raise ConfigError(f"covariance_scale must be one of {', '.join(COVARIANCE_SCALES)}, "
                          f"got {shown(c.covariance_scale)}")
    positive_int = {"candidates": (8, MAX_CANDIDATES), "lag": (3, 100_000)}
    for name, (lo, hi) in positive_int.items():
        v = getattr(c, name)
        if not lo <= v <= hi:
            raise ConfigError(f"{name} must be in {lo}..{hi}, got {v}")
    if not 0 <= c.plan_candidates <= MAX_SHOWN_CANDIDATES:
        raise ConfigError(f"plan_candidates must be in 0..{MAX_SHOWN_CANDIDATES}, got {c.plan_candidates}")
    for name in ("max_steps", "max_resends", "max_moves_without_bearing"):
        if not 0 <= getattr(c, name) <= MAX_COUNT:
            raise ConfigError(f"{name} must be in 0..{MAX_COUNT}, got {getattr(c, name)}")
    if not math.isfinite(c.sigma_floor) or not (c.sigma_floor == -1.0 or 0.0 <= c.sigma_floor <= BEARING_STD_MAX):
        raise ConfigError(f"sigma_floor must be -1 (the scenario's bearing std) or in [0, pi/4] rad, got {c.sigma_floor}")
    nonneg = ("step", "covariance_budget", "arrival_tolerance")
    for name in nonneg:
        v = getattr(c, name)
        if not math.isfinite(v) or v < 0:
            raise ConfigError(f"{name} must be a finite non-negative number, got {v}")
    if not (math.isfinite(c.max_acceleration) and 0 <= c.max_acceleration <= MAX_ACCELERATION):
        raise ConfigError(f"max_acceleration must be in [0, {MAX_ACCELERATION:g}] m/s², got {c.max_acceleration:g}")
    lo, hi = TELEMETRY_RATE_HZ
    if not (math.isfinite(c.telemetry_rate_hz) and (c.telemetry_rate_hz == 0 or lo <= c.telemetry_rate_hz <= hi)):
        raise ConfigError(f"telemetry_rate_hz must be 0 (ask for none) or in [{lo:g}, {hi:g}] Hz, "
                          f"got {c.telemetry_rate_hz:g}")
    for name, (positive, hi) in DURATIONS.items():
        v = getattr(c, name)
        if not (math.isfinite(v) and (0 < v if positive else 0 <= v) and v <= hi):
            raise ConfigError(f"{name} must be in {'(0' if positive else '[0'}, {hi:g}] s, got {v:g}")
    if c.step > STEP_RANGE_M[1] or 0 < c.step < STEP_RANGE_M[0]:
        raise ConfigError(f"step must be 0 (the scenario's) or in {STEP_RANGE_M[0]:g}..{STEP_RANGE_M[1]:g} m, "
                          f"got {c.step:g}")
    for name in ("system_id", "component_id", "autopilot_component"):
        if not 1 <= getattr(c, name) <= 255:
            raise ConfigError(f"{name} must be in 1..255, got {getattr(c, name)}")
    if c.system_id in c.vehicles:
        raise ConfigError(f"system_id {c.system_id} clashes with a vehicle id")
    if c.system_id == 255:
        log.warning("system_id 255 is every common ground station's default: a ground station alongside "
                    "cannot be told apart from the service")
    if c.zenoh_mode not in ("peer", "client", "router"):
        raise ConfigError(f"zenoh mode must be peer, client or router, got {c.zenoh_mode!r}")
    if not c.journal:
        raise ConfigError("journal path must not be empty")


def zenoh_field(key: str) -> str:
    """The ServiceConfig field of a ``[zenoh]`` key: ``listen`` -> ``zenoh_listen``,
    ``config_file`` -> ``zenoh_config``."""
    return "zenoh_config" if key == "config_file" else f"zenoh_{key}"


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None, *,
                allow_unknown: bool = False) -> ServiceConfig:
    """Defaults, then the TOML file at ``path`` (if given), then ``overrides`` (CLI flags).

    Missing or unreadable file, bad TOML, wrong types, unknown sections or keys (a typo
    would otherwise run with the default): ConfigError. With ``allow_unknown`` (a file
    shared with a newer version) unknown ones are a warning instead (logged and kept in
    ``warnings``).
    """
    data: dict[str, Any] = {}
    warnings: list[str] = []
    if path is not None:
        p = Path(path)
        raw = read_toml(p, "config file")
        known = set(setting_names())
        for section, body in raw.items():
            if section == "service" and isinstance(body, dict):
                for k, v in body.items():
                    if k in known and not k.startswith("zenoh_"):
                        data[k] = v
                    else:
                        warnings.append(f"unknown key [service].{k} ignored")
            elif section == "zenoh" and isinstance(body, dict):
                for k, v in body.items():
                    if k in ZENOH_KEYS:
                        data[zenoh_field(k)] = v
                    else:
                        warnings.append(f"unknown key [zenoh].{k} ignored")
            else:
                warnings.append(f"unknown section or key {section!r} ignored")
    for k, v in (overrides or {}).items():
        if v is not None:
            data[k] = v
    coerced = {}
    for k, v in data.items():
        coerced[k] = _coerce(k, v)
    if warnings and not allow_unknown:
        raise ConfigError(f"config file {path}: {'; '.join(w.removesuffix(' ignored') for w in warnings)} "
                          "(--allow-unknown to ignore)")
    for w in warnings:
        log.warning("%s", w)
    return ServiceConfig(**coerced, warnings=tuple(warnings))
