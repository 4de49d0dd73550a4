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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from robustloc.errors import ConfigError
from robustloc.graphs.mission import MISSIONS, MissionModel
from robustloc.scenario_files import TRUTH_KEYS, read_scenario_file, scenario_path


@dataclass(frozen=True)
class Scenario(MissionModel):
    """A mission model plus the truth: ``source``, ``start`` (m, world), ``start_heading_deg``
    and the run length ``steps``."""

    source: tuple[float, float] = (0.0, 1.0)
    start: tuple[float, float] = (0.0, 0.0)
    start_heading_deg: float = 0.0
    steps: int = 120

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("source", "start"):
            v = getattr(self, name)
            if len(v) != 2 or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v):
                raise ConfigError(f"scenario {self.name!r}: {name} must be two finite numbers, got {v!r}")
            object.__setattr__(self, name, (float(v[0]), float(v[1])))
        if not isinstance(self.start_heading_deg, (int, float)) or not math.isfinite(self.start_heading_deg):
            raise ConfigError(f"scenario {self.name!r}: start_heading_deg must be a finite number")
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 1:
            raise ConfigError(f"scenario {self.name!r}: steps must be a positive integer, got {self.steps!r}")
        if math.dist(self.source, self.start) == 0.0:
            raise ConfigError(f"scenario {self.name!r}: start must differ from source")

    @property
    def start_heading(self) -> float:
        return math.radians(self.start_heading_deg)

    @property
    def source_array(self) -> np.ndarray:
        return np.array(self.source, dtype=float)

    @property
    def start_array(self) -> np.ndarray:
        return np.array(self.start, dtype=float)


def _with_truth(mission: MissionModel, **truth) -> Scenario:
    return Scenario(**{f.name: getattr(mission, f.name) for f in fields(MissionModel)}, **truth)


PRESETS: dict[str, Scenario] = {
    "paper-2016": _with_truth(MISSIONS["paper-2016"]),
    "paper-2016-body": _with_truth(MISSIONS["paper-2016-body"]),
    # 100 m away, 2 m steps, 3 deg bearings
    "field-100m": _with_truth(MISSIONS["field-100m"], source=(100.0, 40.0)),
}


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A preset by name, or a TOML file (keys as in the module docstring)."""
    path = scenario_path(name_or_path, PRESETS)
    if path is None:
        return PRESETS[str(name_or_path)]
    data = read_scenario_file(path)
    mission = MissionModel.from_mapping(data, path.stem, where=f"scenario file {path}", ignore=TRUTH_KEYS)
    truth = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items() if k in TRUTH_KEYS}
    try:
        return _with_truth(mission, **truth)
    except TypeError as exc:
        raise ConfigError(f"scenario file {path}: {exc}") from exc
