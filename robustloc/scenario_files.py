"""Scenario files (TOML): the one reader the service and the simulator share.

A scenario file holds a mission model's keys (graphs.mission.MissionModel: step, error
models, sensor frame) and the truth's (:data:`TRUTH_KEYS`). The service reads only the
mission model (:func:`load_mission`); the simulator adds the truth
(``sim.scenarios.load_scenario``). Keys are listed in ``sim/scenarios.py``'s docstring.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from robustloc.errors import ConfigError
from robustloc.graphs.mission import MISSIONS, MissionModel

#: a scenario file's keys that describe the truth (and the run length): never the service's
TRUTH_KEYS = ("source", "start", "start_heading_deg", "steps", "vehicles")


def read_scenario_file(path: str | Path) -> dict:
    """The keys of a TOML scenario file (ConfigError naming the file if unreadable)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"scenario file not found: {path}") from exc
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read scenario file {path}: {exc}") from exc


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
    return MissionModel.from_mapping(read_scenario_file(path), path.stem, where=f"scenario file {path}",
                                     ignore=TRUTH_KEYS)
