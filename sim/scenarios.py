"""Named scenario presets and TOML scenario files.

A scenario fixes the geometry and the error model of an experiment: true source,
start position and heading, commanded step length, motion-noise bounds, bearing
noise bound and sensor frame. ``paper-2016`` is the experiment of Massein et al. 2016
§3.3 (DESIGN §3).

TOML keys (all optional, defaults = paper-2016)::

    name = "my-scenario"
    source = [0.0, 1.0]          # m, LOCAL_NED (north, east)
    start = [0.0, 0.0]           # m
    start_heading_deg = 0.0
    step = 0.01                  # m per step
    step_rel_bound = 0.01        # relative, bounded uniform
    heading_bound_deg = 0.1      # bounded uniform
    bearing_bound_deg = 10.0     # bounded uniform; the other kinds keep its std, bound/sqrt(3)
    bearing_noise = "uniform"    # "uniform" | "gaussian" | "student-t"
    bearing_dof = 3.0            # degrees of freedom of "student-t" (> 2)
    outlier_rate = 0.0           # fraction of bearings uniformly wrong on the circle
    model_sigma = 0.0            # sigma_f, model discrepancy of the implicit residual, m
    sensor_frame = "world"       # "world" (goniometer azimuth) or "body" (bearing in robot frame)
    steps = 120
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from robustloc.errors import ConfigError, InputError
from robustloc.graphs.models import BearingNoise, MotionNoise, uniform_std


@dataclass(frozen=True)
class Scenario:
    name: str = "paper-2016"
    source: tuple[float, float] = (0.0, 1.0)
    start: tuple[float, float] = (0.0, 0.0)
    start_heading_deg: float = 0.0
    step: float = 0.01
    step_rel_bound: float = 0.01
    heading_bound_deg: float = 0.1
    bearing_bound_deg: float = 10.0
    model_sigma: float = 0.0
    sensor_frame: str = "world"
    bearing_noise: str = "uniform"
    bearing_dof: float = 3.0
    outlier_rate: float = 0.0
    steps: int = 120

    def __post_init__(self) -> None:
        def finite(name: str, v: float, positive: bool = False) -> None:
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0 or (positive and v == 0):
                raise ConfigError(f"scenario {self.name!r}: {name} must be a finite {'positive' if positive else 'non-negative'} number, got {v!r}")

        for name in ("source", "start"):
            v = getattr(self, name)
            if len(v) != 2 or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v):
                raise ConfigError(f"scenario {self.name!r}: {name} must be two finite numbers, got {v!r}")
            object.__setattr__(self, name, (float(v[0]), float(v[1])))
        finite("step", self.step, positive=True)
        for name in ("step_rel_bound", "heading_bound_deg", "bearing_bound_deg", "model_sigma"):
            finite(name, getattr(self, name))
        if not isinstance(self.start_heading_deg, (int, float)) or not math.isfinite(self.start_heading_deg):
            raise ConfigError(f"scenario {self.name!r}: start_heading_deg must be a finite number")
        if self.sensor_frame not in ("world", "body"):
            raise ConfigError(f"scenario {self.name!r}: sensor_frame must be 'world' or 'body', got {self.sensor_frame!r}")
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 1:
            raise ConfigError(f"scenario {self.name!r}: steps must be a positive integer, got {self.steps!r}")
        try:
            self.bearing_noise_model
        except InputError as exc:
            raise ConfigError(f"scenario {self.name!r}: {exc}") from exc
        if math.dist(self.source, self.start) == 0.0:
            raise ConfigError(f"scenario {self.name!r}: start must differ from source")

    # derived, in the units the maths uses
    @property
    def motion_noise(self) -> MotionNoise:
        return MotionNoise(self.step_rel_bound, math.radians(self.heading_bound_deg))

    @property
    def bearing_bound(self) -> float:
        """rad"""
        return math.radians(self.bearing_bound_deg)

    @property
    def bearing_std(self) -> float:
        """rad, bound/sqrt(3)"""
        return uniform_std(self.bearing_bound)

    @property
    def bearing_noise_model(self) -> BearingNoise:
        """The goniometer's error model (kind, std = bound/sqrt(3), dof, outlier rate)."""
        return BearingNoise(self.bearing_noise, self.bearing_std, self.bearing_dof, self.outlier_rate)

    @property
    def start_heading(self) -> float:
        return math.radians(self.start_heading_deg)

    @property
    def source_array(self) -> np.ndarray:
        return np.array(self.source, dtype=float)

    @property
    def start_array(self) -> np.ndarray:
        return np.array(self.start, dtype=float)

    def with_(self, **changes) -> "Scenario":
        return replace(self, **changes)


PRESETS: dict[str, Scenario] = {
    "paper-2016": Scenario(),
    # same geometry, bearing in the robot's body frame (BearingFactor2D on Pose2)
    "paper-2016-body": Scenario(name="paper-2016-body", sensor_frame="body"),
    # a field-sized variant: 100 m away, 2 m steps, 3 deg bearings
    "field-100m": Scenario(name="field-100m", source=(100.0, 40.0), step=2.0, bearing_bound_deg=3.0,
                           heading_bound_deg=1.0, step_rel_bound=0.02, steps=120),
}


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A preset by name, or a TOML file (keys as in the module docstring)."""
    key = str(name_or_path)
    if key in PRESETS:
        return PRESETS[key]
    path = Path(key)
    if not path.suffix == ".toml":
        raise ConfigError(f"unknown scenario {key!r}: use one of {', '.join(PRESETS)} or a .toml file")
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"scenario file not found: {path}") from exc
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read scenario file {path}: {exc}") from exc
    known = {f.name for f in fields(Scenario)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"scenario file {path}: unknown keys {', '.join(unknown)}")
    data.setdefault("name", path.stem)
    for k in ("source", "start"):
        if k in data:
            data[k] = tuple(data[k]) if isinstance(data[k], list) else data[k]
    return Scenario(**data)
