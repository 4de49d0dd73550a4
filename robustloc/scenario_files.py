"""Scenario files (TOML): the one reader the service and the simulator share.

A scenario file holds a mission model's keys (graphs.mission.MissionModel: step, error
models, sensor frame) and the truth's (:data:`TRUTH_KEYS`). The service reads only the
mission model (:func:`load_mission`); the simulator adds the truth
(``sim.scenarios.load_scenario``). Keys are listed in ``sim/scenarios.py``'s docstring; the
numeric ones' ranges, in the unit the file uses, are :data:`NUMERIC_KEYS`, checked by both
readers before the mission model sees a value (:func:`check_numeric_keys`).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from robustloc.errors import ConfigError, kind_text
from robustloc.graphs.mission import MAX_BEARING_BOUND_DEG, MAX_HEADING_BOUND_DEG, MISSIONS, MissionModel

#: a scenario file's keys that describe the truth (and the run length): never the service's
TRUTH_KEYS = ("source", "start", "start_heading_deg", "compass_bias_deg", "steps", "vehicles",
              *("bearing_noise_scale", "bearing_bias_deg", "outlier_burst", "step_scale_error", "heading_drift_deg",
                "bearing_lag_steps"))
#: the truth keys of an unmodelled error of every vehicle's sensors or odometry, with the value
#: that means none (sim.scenarios.Scenario: the world is not the mission model)
MODEL_ERROR_KEYS: dict[str, float] = {"bearing_noise_scale": 1.0, "bearing_bias_deg": 0.0, "outlier_burst": 1,
                                      "step_scale_error": 0.0, "heading_drift_deg": 0.0, "bearing_lag_steps": 0.0}


#: m: a step, the scenario's and the service's ``step`` setting (1 mm .. 10 km; below 1 mm no
#: vehicle's position telemetry, float32 m, resolves the arrival)
STEP_RANGE_M = (1e-3, 1e4)
#: m: the largest |x|, |y| of a source or start, the service's bound on a vehicle's
#: LOCAL_POSITION_NED and the SITL's on a target (the Earth's radius is 6.4e6 m)
MAX_COORDINATE_M = 1e7
#: a step's arrival tolerance when none is set: this fraction of the step (the service's
#: ``arrival_tolerance = 0``)
ARRIVAL_TOLERANCE_FRACTION = 0.1
#: a float32 LOCAL_POSITION_NED (and SET_POSITION_TARGET_LOCAL_NED) resolves an arrival where
#: its spacing is at most this fraction of the arrival tolerance
FLOAT32_SPACING_FRACTION = 0.1
#: the largest student-t bearing_dof: beyond it the t is the gaussian to 1e-6 in std
MAX_BEARING_DOF = 1e6
#: the largest run length (steps), the service's largest max_steps (2^31 - 1)
MAX_STEPS = 2**31 - 1

#: every numeric scenario key with its range, in the unit the file uses: (low, low allowed,
#: high, high allowed, unit). A relative step error above 1 could reverse a
#: step; bounds and headings past a full turn say nothing more; a model discrepancy larger
#: than the coordinates' range says nothing either.
NUMERIC_KEYS: dict[str, tuple[float, bool, float, bool, str]] = {
    "step": (STEP_RANGE_M[0], True, STEP_RANGE_M[1], True, "m"),
    "step_rel_bound": (0.0, True, 1.0, True, ""),
    "heading_bound_deg": (0.0, True, MAX_HEADING_BOUND_DEG, True, "deg"),   # the odometry model's, measured
    "bearing_bound_deg": (0.0, False, MAX_BEARING_BOUND_DEG, True, "deg"),   # a std of at most 45 deg
    "bearing_dof": (2.0, False, MAX_BEARING_DOF, True, ""),
    "outlier_rate": (0.0, True, 1.0, False, ""),
    "model_sigma": (0.0, True, MAX_COORDINATE_M, True, "m"),
    "start_heading_deg": (-360.0, True, 360.0, True, "deg"),
    "compass_bias_deg": (-180.0, True, 180.0, True, "deg"),     # truth: the estimator never knows it
    # truth, unmodelled (MODEL_ERROR_KEYS): the bearing error's std over the model's, a fixed
    # bearing offset, outliers in bursts of this many bearings, the true step's relative length
    # over the commanded's minus 1, the compass bias's growth per step, bearings taken this many
    # steps of travel before the pose they are stamped with
    "bearing_noise_scale": (0.0, False, 4.0, True, ""),
    "bearing_bias_deg": (-180.0, True, 180.0, True, "deg"),
    "outlier_burst": (1.0, True, 1000.0, True, "bearings"),
    "step_scale_error": (-0.5, True, 0.5, True, ""),
    "heading_drift_deg": (-10.0, True, 10.0, True, "deg a step"),
    "bearing_lag_steps": (0.0, True, 10.0, True, "steps"),
}


def arrival_tolerance(step: float, tolerance: float = 0.0) -> float:
    """m: the arrival tolerance of a step of ``step`` m: ``tolerance`` if set (> 0), else
    ARRIVAL_TOLERANCE_FRACTION x the step."""
    return tolerance or ARRIVAL_TOLERANCE_FRACTION * step


def float32_spacing(coordinate: float) -> float:
    """m: the gap between adjacent float32 values at ``|coordinate|`` m, the resolution there
    of MAVLink's LOCAL_POSITION_NED and local position targets."""
    return float(np.spacing(np.float32(abs(coordinate))))


def float32_reach(tolerance: float) -> float:
    """m: the bound on |x|, |y| below which float32 positions resolve an arrival tolerance
    of ``tolerance`` m (a spacing of at most FLOAT32_SPACING_FRACTION of it); a power of 2."""
    finest = FLOAT32_SPACING_FRACTION * tolerance
    # float32 spacing on [2^e, 2^(e+1)) is 2^(e-23)
    return 2.0 ** (math.floor(math.log2(finest)) + 24)


def float32_problem(coordinate: float, tolerance: float) -> str | None:
    """Why positions at ``coordinate`` m (the largest |x|, |y|) cannot be flown over MAVLink
    with an arrival tolerance of ``tolerance`` m, or None when they can."""
    if abs(coordinate) < float32_reach(tolerance):
        return None
    spacing = float32_spacing(coordinate)
    return (f"MAVLink's LOCAL_POSITION_NED is float32, whose spacing at {abs(coordinate):.6g} m is {spacing:.3g} m, "
            f"not well below the arrival tolerance {tolerance:.3g} m (at most {FLOAT32_SPACING_FRACTION:g} of it): "
            f"move the local origin near the mission (every |x|, |y| below {float32_reach(tolerance):g} m)")


def number_text(v: float) -> str:
    """A bound as the error messages write it: 0.001, 10000, 1e7, 1e-9."""
    return f"{v:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def _range_text(lo: float, lo_ok: bool, hi: float, hi_ok: bool, unit: str) -> str:
    unit = f" {unit}" if unit else ""
    if math.isinf(hi):
        return f"a finite number {'>=' if lo_ok else '>'} {number_text(lo)}{unit}"
    return f"in {'[' if lo_ok else '('}{number_text(lo)}, {number_text(hi)}{']' if hi_ok else ')'}{unit}"


def check_numeric_keys(values, where: str) -> None:
    """ConfigError ``"<where>: <key> must be in (0, 180] deg, got 400"`` for the first numeric
    scenario key of ``values`` (a mapping) outside :data:`NUMERIC_KEYS`, ``"<where>: <key>
    must be a number, got the string '1'"`` for one that is no number; keys absent are fine."""
    for key, (lo, lo_ok, hi, hi_ok, unit) in NUMERIC_KEYS.items():
        if key not in values:
            continue
        v = values[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{where}: {key} must be a number, got {kind_text(v)}")
        ok = math.isfinite(v) and (v >= lo if lo_ok else v > lo) and (v <= hi if hi_ok else v < hi)
        if not ok:
            raise ConfigError(f"{where}: {key} must be {_range_text(lo, lo_ok, hi, hi_ok, unit)}, got {v!r}")


def read_toml(path: str | Path, what: str) -> dict:
    """The tables of the TOML file at ``path``: the one reader of robustloc's files (scenario,
    grid and service config files); ``what`` names the kind in its ConfigError, one line,
    when the file is missing, unreadable, not UTF-8 (tomllib's UnicodeDecodeError, no
    TOMLDecodeError) or not valid TOML."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"{what} not found: {path}") from exc
    except PermissionError as exc:
        raise ConfigError(f"{what} not readable: {path}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} {path} is not UTF-8 text, as TOML must be: byte 0x{exc.object[exc.start]:02x} "
                          f"at offset {exc.start}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {path} is not valid TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"cannot read {what} {path}: {exc}") from exc


def read_scenario_file(path: str | Path) -> dict:
    """The keys of a TOML scenario file (ConfigError naming the file if unreadable)."""
    return read_toml(path, "scenario file")


def scenario_path(name_or_path: str | Path, presets) -> Path | None:
    """None for a preset name in ``presets``, else the .toml path (ConfigError otherwise)."""
    key = str(name_or_path)
    if key in presets:
        return None
    path = Path(key)
    if path.suffix != ".toml":
        raise ConfigError(f"unknown scenario {key!r}: use one of {', '.join(presets)} or a .toml file")
    return path


def load_mission(name_or_path: str | Path) -> MissionModel:
    """A mission preset by name, or the mission part of a scenario file (the truth keys
    are skipped unread)."""
    path = scenario_path(name_or_path, MISSIONS)
    if path is None:
        return MISSIONS[str(name_or_path)]
    data = read_scenario_file(path)
    check_numeric_keys({k: v for k, v in data.items() if k not in TRUTH_KEYS}, f"scenario file {path}")
    return MissionModel.from_mapping(data, path.stem, where=f"scenario file {path}", ignore=TRUTH_KEYS)
