"""Simulation scenarios: a mission model plus the truth, as presets and TOML files.

A scenario is a :class:`~robustloc.graphs.mission.MissionModel` (commanded step, motion and
bearing error models, sensor frame: what the service is configured with) plus the truth
the simulator needs and the service never sees: the true source, the start position and
heading, and a run length. ``paper-2016`` is the experiment of Massein et al. 2016 §3.3
(DESIGN §3).

TOML keys (all optional, defaults = paper-2016)::

    name = "my-scenario"
    source = [0.0, 1.0]          # m, LOCAL_NED (north, east)          -- truth
    start = [0.0, 0.0]           # m                                   -- truth
    start_heading_deg = 0.0      #                                     -- truth
    compass_bias_deg = 0.0       # fixed compass bias, unmodelled      -- truth
    bearing_noise_scale = 1.0    # the true bearing error's std over the model's, unmodelled -- truth
    bearing_bias_deg = 0.0       # fixed offset of every bearing, unmodelled                -- truth
    outlier_burst = 1            # outliers come in bursts of this many bearings            -- truth
    step_scale_error = 0.0       # true step length = (1 + this) x the commanded           -- truth
    heading_drift_deg = 0.0      # the compass bias grows by this a step, deg              -- truth
    bearing_lag_steps = 0.0      # bearings taken this many steps of travel early          -- truth
    steps = 120                  # run length
    step = 0.01                  # m per step                          -- mission model
    step_rel_bound = 0.01        # relative, bounded uniform
    heading_bound_deg = 0.1      # bounded uniform
    bearing_bound_deg = 10.0     # bounded uniform; the other kinds keep its std, bound/sqrt(3)
    bearing_noise = "uniform"    # "uniform" | "gaussian" | "student-t"
    bearing_dof = 3.0            # degrees of freedom of "student-t" (> 2)
    outlier_rate = 0.0           # fraction of bearings uniformly wrong on the circle
    model_sigma = 0.0            # sigma_f, model discrepancy of the implicit residual, m
    sensor_frame = "world"       # "world" (goniometer azimuth) or "body" (bearing in robot frame)
    vehicles = [                 # vehicles 2..N of a fleet (at most MAX_VEHICLES in all)  -- truth
      {start = [1.0, 1.0], start_heading_deg = 180.0, compass_bias_deg = -1.0},   # both optional, 0
    ]

The numeric keys' ranges are ``robustloc.scenario_files.NUMERIC_KEYS`` (step in [0.001,
10000] m as the service's step setting, step_rel_bound in [0, 1], heading_bound_deg in
[0, 30] (the odometry model measured consistent to 45, with a margin), bearing_bound_deg in
(0, 77.9] (a std of at most 45 deg), bearing_dof in (2, 1e6], outlier_rate in [0, 1),
model_sigma in [0, 1e7] m, start_heading_deg in [-360, 360], compass_bias_deg in [-180, 180]);
source and starts are within
+-1e7 m (the service's bound on a vehicle's position) and every start at least
``MIN_START_RANGE_M`` (1e-9 m) from the source, steps in 1..2^31 - 1 (its largest
max_steps); a value outside is a ConfigError naming the key and the unit written. A scenario
flown over MAVLink (demo, sim) must also keep float32 local positions fine enough for its
arrival tolerance (:meth:`Scenario.check_mavlink`); a comparison (no MAVLink) only notes it.

Vehicle 1 starts at ``start`` / ``start_heading_deg``; each entry of ``vehicles`` adds the
next vehicle (2, 3, ...) with its own start (m, finite, off the source), heading and compass
bias, so a file without ``vehicles`` (or with ``vehicles = []``: no vehicle after the first) is a
one-robot scenario.

The six keys after ``compass_bias_deg`` (:data:`robustloc.scenario_files.MODEL_ERROR_KEYS`) make
the world differ from the mission model the estimator is told, one error each, alike for
every vehicle, and never reach the service: the goniometer's error drawn with ``bearing_noise_scale``
x the model's std (it still reports the model's sigma), every bearing offset by
``bearing_bias_deg``, each outlier (``outlier_rate``, a rate of bearings) the start of a
burst of ``outlier_burst`` consecutive outliers (bursts start at ``outlier_rate /
outlier_burst`` a bearing), every true step ``1 + step_scale_error`` times the one the
odometry reports, the compass bias ``compass_bias_deg + k heading_drift_deg`` at step k
(the vehicle steers and a world-frame goniometer reads by it), each bearing taken
``bearing_lag_steps`` steps of travel before the pose it is given to (at the start pose
while the path is shorter). ``robustloc compare`` applies all six; ``robustloc sim``'s rover
the first five (the service stamps and associates the bearings of a SITL rover itself).
docs/science.md measures each against the decision rules.

``compass_bias_deg`` is vehicle 1's compass bias (each vehicle's entry has its own, default 0):
a fixed angle, the same in every run, that the vehicle's heading reference reads above the
true heading (deg, from +x toward +y). It is truth the estimator is never told (an
unmodelled error): the vehicle steers by it and a world-frame goniometer turns its reading
by it (:class:`robustloc.sim.sensors.Compass`; docs/science.md). ``robustloc sim
--vehicle N`` starts at the N-th start (:meth:`Scenario.for_vehicle`); the comparison drives
the fleet in lockstep rounds (``sim.compare_run``).

:data:`CASES` are the estimator grid's geometries and noise kinds (paper-2016 with the source
farther or nearer, other bearing-noise kinds and scales, outliers, worse odometry), as
:class:`Case` s; ``load_scenario`` accepts their names too, so ``benchmarks/estimator_grid.py``
and ``robustloc compare --grid`` run the same scenarios.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, fields, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from robustloc.errors import ConfigError, kind_text, shown
from robustloc.graphs.mission import MISSIONS, MissionModel
from robustloc.graphs.models import BearingNoise
from robustloc.graphs.records import BEARING_STD_MAX
from robustloc.scenario_files import (MAX_COORDINATE_M, MAX_STEPS, MODEL_ERROR_KEYS, NUMERIC_KEYS, TRUTH_KEYS,
                                      arrival_tolerance,
                                      check_numeric_keys, float32_problem, number_text, read_scenario_file,
                                      scenario_path)

#: most vehicles a scenario may have (vehicle 1 and MAX_VEHICLES - 1 entries of ``vehicles``)
MAX_VEHICLES = 16
#: m, the least distance from a start to the source: a millionth of the least step
#: (NUMERIC_KEYS). Nearer, a start is "on the source": the bearing's Jacobian 1/rho and the
#: Fisher information 1/rho^2 of its first bearing leave float64's range (the information's
#: determinant overflows below about 1e-77 m, rho^2 underflows to 0 below about 1e-154 m)
#: long before a nearer start means anything a sensor could tell apart
MIN_START_RANGE_M = 1e-9


def _finite_pair(v) -> bool:
    """Two finite numbers, each within +-MAX_COORDINATE_M (a position, m)."""
    return (isinstance(v, (tuple, list)) and len(v) == 2
            and all(_finite_number(c) and abs(c) <= MAX_COORDINATE_M for c in v))


def _pair_shown(v) -> str:
    """A refused position as its error names it: the list when its coordinates are numbers
    (of the wrong value), else what it is (:func:`robustloc.errors.kind_text`: "the list
    ['0', 1]" for a coordinate of the wrong type, "the string '0, 1'")."""
    numbers = isinstance(v, (tuple, list)) and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v)
    return shown(list(v)) if numbers else kind_text(v)


#: what a position must be, for the error messages
_PAIR_TEXT = f"two finite numbers within ±{number_text(MAX_COORDINATE_M)} m"
#: what an entry of ``vehicles`` must be, for the error messages
_VEHICLE_TABLE = "{start = [x, y], start_heading_deg = h, compass_bias_deg = b}"


def _check_start_range(source, start, where: str) -> None:
    """ConfigError (one line, ``where`` first) when ``start`` is within MIN_START_RANGE_M of ``source``."""
    rho = math.dist(source, start)
    if rho < MIN_START_RANGE_M:
        raise ConfigError(f"{where} must differ from source by at least {number_text(MIN_START_RANGE_M)} m, "
                          f"got {rho:.3g} m")


def _finite_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class VehicleStart:
    """Where one more vehicle of a fleet starts: ``start`` (m, world), ``start_heading_deg``,
    and its compass's bias ``compass_bias_deg`` (truth, :class:`Scenario`)."""

    start: tuple[float, float]
    start_heading_deg: float = 0.0
    compass_bias_deg: float = 0.0


@dataclass(frozen=True)
class Scenario(MissionModel):
    """A mission model plus the truth: ``source``, ``start`` (m, world), ``start_heading_deg``
    and ``compass_bias_deg`` (deg, unmodelled: module docstring) of vehicle 1, ``vehicles``
    (:class:`VehicleStart` of vehicles 2..N; empty: one robot) and the run length ``steps``."""

    source: tuple[float, float] = (0.0, 1.0)
    start: tuple[float, float] = (0.0, 0.0)
    start_heading_deg: float = 0.0
    compass_bias_deg: float = 0.0
    steps: int = 120
    vehicles: tuple[VehicleStart, ...] = ()
    # unmodelled errors of every vehicle (module docstring; MODEL_ERROR_KEYS has the values of none)
    bearing_noise_scale: float = 1.0
    bearing_bias_deg: float = 0.0
    outlier_burst: int = 1
    step_scale_error: float = 0.0
    heading_drift_deg: float = 0.0
    bearing_lag_steps: float = 0.0

    def where_text(self, where: str) -> str:
        return where or f"scenario {self.name!r}"

    def __post_init__(self, where: str = "") -> None:
        where = self.where_text(where)
        check_numeric_keys({k: getattr(self, k) for k in NUMERIC_KEYS}, where)
        super().__post_init__(where)
        for name in ("source", "start"):
            v = getattr(self, name)
            if not _finite_pair(v):
                raise ConfigError(f"{where}: {name} must be {_PAIR_TEXT}, got {_pair_shown(v)}")
            object.__setattr__(self, name, (float(v[0]), float(v[1])))
        if not _finite_number(self.start_heading_deg):
            raise ConfigError(f"{where}: start_heading_deg must be a finite number")
        if not isinstance(self.steps, (int, float)) or isinstance(self.steps, bool):
            raise ConfigError(f"{where}: steps must be an integer, got {kind_text(self.steps)}")
        if not isinstance(self.steps, int) or not 1 <= self.steps <= MAX_STEPS:
            raise ConfigError(f"{where}: steps must be an integer in 1..{MAX_STEPS}, got {self.steps!r}")
        _check_start_range(self.source, self.start, f"{where}: start")
        if not float(self.outlier_burst).is_integer():      # in range already (NUMERIC_KEYS); 8.0 is 8
            raise ConfigError(f"{where}: outlier_burst must be an integer in [1, 1000] bearings, "
                              f"got {self.outlier_burst!r}")
        object.__setattr__(self, "outlier_burst", int(self.outlier_burst))
        if self.bearing_std * self.bearing_noise_scale > BEARING_STD_MAX:
            raise ConfigError(f"{where}: bearing_noise_scale {self.bearing_noise_scale:g} makes the true "
                              f"bearing std {math.degrees(self.bearing_std * self.bearing_noise_scale):.3g} deg, "
                              f"above {math.degrees(BEARING_STD_MAX):g} deg")
        object.__setattr__(self, "vehicles", self._checked_vehicles(where))

    def _checked_vehicles(self, where: str) -> tuple[VehicleStart, ...]:
        """``vehicles`` as VehicleStart s (TOML tables or VehicleStart s), ConfigError otherwise
        (starting with ``where``)."""
        where = f"{where}: vehicles"
        if not isinstance(self.vehicles, (tuple, list)):
            raise ConfigError(f"{where} must be a list of tables {_VEHICLE_TABLE}, got {kind_text(self.vehicles)}")
        if len(self.vehicles) > MAX_VEHICLES - 1:
            raise ConfigError(f"{where}: at most {MAX_VEHICLES} vehicles in all, got {len(self.vehicles) + 1}")
        out = []
        for n, v in enumerate(self.vehicles, start=2):
            if isinstance(v, dict):
                unknown = sorted(set(v) - {"start", "start_heading_deg", "compass_bias_deg"})
                if unknown:
                    raise ConfigError(f"{where}: vehicle {n}: unknown keys {', '.join(map(str, unknown))}")
                if "start" not in v:
                    raise ConfigError(f"{where}: vehicle {n} needs a start = [x, y]")
                v = VehicleStart(v["start"], v.get("start_heading_deg", 0.0), v.get("compass_bias_deg", 0.0))
            if not isinstance(v, VehicleStart):
                raise ConfigError(f"{where}: vehicle {n} must be a table {_VEHICLE_TABLE}, got {kind_text(v)}")
            if not _finite_pair(v.start):
                raise ConfigError(f"{where}: vehicle {n}: start must be {_PAIR_TEXT}, got {_pair_shown(v.start)}")
            check_numeric_keys({"start_heading_deg": v.start_heading_deg, "compass_bias_deg": v.compass_bias_deg},
                               f"{where}: vehicle {n}")
            start = (float(v.start[0]), float(v.start[1]))
            _check_start_range(self.source, start, f"{where}: vehicle {n}: start")
            out.append(VehicleStart(start, float(v.start_heading_deg), float(v.compass_bias_deg)))
        return tuple(out)

    @property
    def model_errors(self) -> dict:
        """The unmodelled errors of MODEL_ERROR_KEYS that are set (key -> value; {} when the
        world is the mission model, a compass bias aside)."""
        return {k: getattr(self, k) for k, none in MODEL_ERROR_KEYS.items() if getattr(self, k) != none}

    @property
    def true_bearing_noise(self) -> BearingNoise:
        """The bearing error the world draws: the model's with ``bearing_noise_scale`` x its std."""
        model = self.bearing_noise_model
        return model if self.bearing_noise_scale == 1.0 else replace(model, std=model.std * self.bearing_noise_scale)

    @property
    def n_vehicles(self) -> int:
        """Vehicles of the scenario: 1 + len(vehicles)."""
        return 1 + len(self.vehicles)

    def for_vehicle(self, vehicle: int) -> "Scenario":
        """The scenario as vehicle ``vehicle`` (1..n_vehicles) sees it: its start, heading and
        compass bias as ``start`` / ``start_heading_deg`` / ``compass_bias_deg`` (the SITL
        rover's), no other vehicles."""
        if isinstance(vehicle, bool) or not isinstance(vehicle, int) or not 1 <= vehicle <= self.n_vehicles:
            raise ConfigError(f"scenario {self.name!r} has {self.n_vehicles} vehicle(s): no vehicle {vehicle!r} "
                              "(add its start to the scenario's vehicles list)")
        if vehicle == 1:
            return replace(self, vehicles=())
        v = self.vehicles[vehicle - 2]
        return replace(self, start=v.start, start_heading_deg=v.start_heading_deg,
                       compass_bias_deg=v.compass_bias_deg, vehicles=())

    @property
    def starts(self) -> np.ndarray:
        """(n_vehicles, 2) start positions, m, vehicle 1 first."""
        return np.array([self.start] + [v.start for v in self.vehicles], dtype=float)

    @property
    def start_headings(self) -> tuple[float, ...]:
        """Start headings of vehicles 1..n_vehicles, rad."""
        return (self.start_heading,) + tuple(math.radians(v.start_heading_deg) for v in self.vehicles)

    @property
    def start_heading(self) -> float:
        return math.radians(self.start_heading_deg)

    @property
    def compass_biases(self) -> tuple[float, ...]:
        """Compass biases of vehicles 1..n_vehicles, rad (truth, unmodelled)."""
        return tuple(math.radians(b) for b in (self.compass_bias_deg, *(v.compass_bias_deg for v in self.vehicles)))

    @property
    def start_ranges(self) -> np.ndarray:
        """(n_vehicles,) m from each vehicle's start to the source."""
        return np.hypot(*(self.starts - self.source_array).T)

    @property
    def initial_range(self) -> float:
        """m: the vehicles' mean start range, the scale of the scenario's distances."""
        return float(np.mean(self.start_ranges))

    @property
    def reach(self) -> float:
        """m: a bound on the |x|, |y| a vehicle of the scenario flies at: the largest of its
        source's and starts', plus the lesser of twice the farthest start's range (the
        decision rules circle the source or close in) and the whole run's path (steps x step)."""
        points = np.vstack([self.starts, self.source_array])
        return float(np.abs(points).max() + min(2.0 * self.start_ranges.max(), self.steps * self.step))

    def mavlink_problem(self, tolerance: float = 0.0) -> str | None:
        """Why the scenario cannot be flown over MAVLink (float32 local positions too coarse
        for the arrival tolerance, ``tolerance`` m or the default fraction of the step at
        :attr:`reach`), or None when it can."""
        return float32_problem(self.reach, arrival_tolerance(self.step, tolerance))

    def check_mavlink(self, tolerance: float = 0.0) -> None:
        """ConfigError (one line) when :meth:`mavlink_problem` finds a problem: the check of
        every mission flown over MAVLink (demo, sim), before anything is written."""
        problem = self.mavlink_problem(tolerance)
        if problem is not None:
            raise ConfigError(f"scenario {self.name!r} cannot be flown over MAVLink: {problem}")

    def file_keys(self, steps: int | None = None) -> dict:
        """Every key of the scenario as a scenario file writes it (pairs as lists, each more
        vehicle a table), the run length ``steps`` if given: what :func:`scenario_toml`
        writes and :func:`load_scenario` reads back into this scenario, so a comparison's
        summary.json records the problem it ran, not only the file's name. A compass bias
        only where a compass has one (absent is none), and an unmodelled error of
        :attr:`model_errors` only where it is set, so a problem without one never names it."""
        def bias(b: float) -> dict:
            return {"compass_bias_deg": b} if b else {}

        truth = {"name": self.name, "source": list(self.source), "start": list(self.start),
                 "start_heading_deg": self.start_heading_deg, **bias(self.compass_bias_deg),
                 "steps": self.steps if steps is None else int(steps)}
        mission = {f.name: getattr(self, f.name) for f in fields(MissionModel) if f.name != "name"}
        vehicles = [{"start": list(v.start), "start_heading_deg": v.start_heading_deg, **bias(v.compass_bias_deg)}
                    for v in self.vehicles]
        return truth | self.model_errors | mission | ({"vehicles": vehicles} if vehicles else {})

    @property
    def source_array(self) -> np.ndarray:
        return np.array(self.source, dtype=float)

    @property
    def start_array(self) -> np.ndarray:
        return np.array(self.start, dtype=float)


def _toml_string(s: str) -> str:
    """A TOML basic string: ``"`` and ``\\`` escaped, the control characters (and DEL) as
    ``\\uXXXX``, the rest as it is (JSON's ``\\ud83d\\ude00`` surrogate pairs are no TOML)."""
    return '"' + "".join(f"\\{c}" if c in '"\\' else f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else c
                         for c in s) + '"'


def _toml_value(v) -> str:
    """A TOML value of a scenario key: JSON's numbers and arrays are TOML's too; a string
    :func:`_toml_string`; a vehicle's table inline."""
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        if v and isinstance(v[0], dict):
            return "[\n" + "".join(f"  {_toml_value(x)},\n" for x in v) + "]"
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return json.dumps(v)


def scenario_toml(keys: dict) -> str:
    """:meth:`Scenario.file_keys` (or summary.json's ``scenario_keys``) as a scenario file's text."""
    return "".join(f"{k} = {_toml_value(v)}\n" for k, v in keys.items())


def _with_truth(mission: MissionModel, where: str = "", **truth) -> Scenario:
    """``mission`` with the ``truth`` keys; ``where`` starts every error (a file's name)."""
    return Scenario(**{f.name: getattr(mission, f.name) for f in fields(MissionModel)}, where=where, **truth)


PRESETS: dict[str, Scenario] = {
    "paper-2016": _with_truth(MISSIONS["paper-2016"]),
    "paper-2016-body": _with_truth(MISSIONS["paper-2016-body"]),
    # 100 m away, 2 m steps, 3 deg bearings
    "field-100m": _with_truth(MISSIONS["field-100m"], source=(100.0, 40.0)),
}


@dataclass(frozen=True)
class Case:
    """One scenario of the estimator grid: paper-2016 with the source ``distance`` x farther
    (at ``direction`` deg from the start, north = 0), the step scaled by sqrt(distance) and
    the run by sqrt(distance) unless given (so a far case keeps its angular sweep), the
    bearing noise of kind ``noise`` with ``noise_scale`` x the paper's std (``dof``,
    ``outlier_rate`` as in BearingNoise), the odometry bounds ``odometry_scale`` x the paper's."""

    name: str = "paper"
    distance: float = 1.0          # source range, x the paper's 1 m
    step: float | None = None      # default 0.01 * sqrt(distance)
    steps: int | None = None       # default 120 * sqrt(distance)
    noise: str = "uniform"         # uniform | gaussian | student-t
    noise_scale: float = 1.0       # bearing std, x the paper's
    dof: float = 3.0
    outlier_rate: float = 0.0      # gross outliers, uniform on the circle
    odometry_scale: float = 1.0    # motion-noise bounds, x the paper's
    direction: float = 90.0        # deg, source azimuth from the start
    #: bearings at every pose after the start: several for a streaming sensor (whose
    #: bearings of one pose share its error); the estimator grid only, since a comparison
    #: run takes one a step (:func:`load_scenario` refuses such a case)
    per_pose: int = 1

    @property
    def r(self) -> float:
        return self.step if self.step is not None else 0.01 * math.sqrt(self.distance)

    @property
    def n(self) -> int:
        return self.steps if self.steps is not None else round(120 * math.sqrt(self.distance))

    @cached_property
    def scenario(self) -> Scenario:
        """The case as a simulation scenario (mission model + truth)."""
        paper = MISSIONS["paper-2016"]
        a = math.radians(self.direction)
        return _with_truth(paper.with_(name=self.name, step=self.r, bearing_noise=self.noise,
                                       bearing_bound_deg=paper.bearing_bound_deg * self.noise_scale,
                                       bearing_dof=self.dof, outlier_rate=self.outlier_rate,
                                       step_rel_bound=paper.step_rel_bound * self.odometry_scale,
                                       heading_bound_deg=paper.heading_bound_deg * self.odometry_scale),
                           source=(self.distance * math.cos(a), self.distance * math.sin(a)), steps=self.n)

    @property
    def sigma(self) -> float:
        return self.scenario.bearing_std

    @property
    def bearing_noise(self):
        return self.scenario.bearing_noise_model

    @property
    def motion(self):
        return self.scenario.motion_noise


CASES: dict[str, Case] = {c.name: c for c in [
    Case("paper"),
    Case("far-5x-paper", distance=5.0, step=0.01, steps=120),
    Case("far-5x", distance=5.0),
    Case("far-20x", distance=20.0),
    Case("noise-3x", noise_scale=3.0),
    Case("gaussian", noise="gaussian"),
    Case("gaussian-3x-far-5x", noise="gaussian", noise_scale=3.0, distance=5.0),
    Case("student-t", noise="student-t"),
    Case("student-t-far-5x", noise="student-t", distance=5.0),
    Case("outliers-5pc", outlier_rate=0.05),
    Case("outliers-5pc-gaussian", noise="gaussian", outlier_rate=0.05),
    Case("odometry-10x", odometry_scale=10.0),
    Case("odometry-50x", odometry_scale=50.0),
    Case("odometry-100x", odometry_scale=100.0),
    Case("odometry-50x-far-5x", odometry_scale=50.0, distance=5.0),
    Case("odometry-100x-noise-3x", odometry_scale=100.0, noise_scale=3.0),
    Case("near-0.3x", distance=0.3),
    Case("stream-10", per_pose=10),
    Case("stream-10-odometry-50x", per_pose=10, odometry_scale=50.0),
]}


#: the :data:`CASES` :func:`load_scenario` takes by name (one bearing a step), for the commands' help
RUNNABLE_CASES: tuple[str, ...] = tuple(n for n, c in CASES.items() if c.per_pose == 1 and n not in PRESETS)

#: a scenario name that can name a folder (``robustloc compare --grid`` writes OUT/<name>/):
#: one path component of letters, digits and ``. _ + -``, a letter, digit or ``_`` first, at
#: most 100 characters (so never "", ".", "..", an absolute path or one with a separator)
FOLDER_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._+-]{0,99}")


def check_folder_name(name, where: str) -> str:
    """``name`` when it matches :data:`FOLDER_NAME`; else ConfigError naming ``where``."""
    if not isinstance(name, str) or FOLDER_NAME.fullmatch(name) is None:
        raise ConfigError(f"{where}: scenario name {name!r} cannot name an output folder: use one path component "
                          "of letters, digits and . _ + - (a letter, digit or _ first, at most 100 characters)")
    return name


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A preset or a :data:`CASES` name, or a TOML file (keys as in the module docstring)."""
    if str(name_or_path) in CASES and str(name_or_path) not in PRESETS:
        case = CASES[str(name_or_path)]
        if case.per_pose != 1:
            raise ConfigError(f"scenario {case.name!r} takes {case.per_pose} bearings a pose, an estimator-grid "
                              "case (benchmarks/estimator_grid.py); a comparison run takes one a step")
        return case.scenario
    path = scenario_path(name_or_path, (*PRESETS, *RUNNABLE_CASES))   # the names, for its error message
    if path is None:
        return PRESETS[str(name_or_path)]
    data = read_scenario_file(path)
    check_numeric_keys(data, f"scenario file {path}")
    mission = MissionModel.from_mapping(data, path.stem, where=f"scenario file {path}", ignore=TRUTH_KEYS)
    truth = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items() if k in TRUTH_KEYS}
    try:
        return _with_truth(mission, f"scenario file {path}", **truth)
    except TypeError as exc:
        raise ConfigError(f"scenario file {path}: {exc}") from exc
