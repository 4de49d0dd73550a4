"""The mission model: what the service is configured with, never the truth (DESIGN §1.1).

A :class:`MissionModel` fixes the commanded step and the error models of one experiment:
step length (m), motion-noise bounds (paper §3.3, eq. 11), the bearing error model
(:class:`~robustloc.graphs.models.BearingNoise`), the model discrepancy sigma_f of the
implicit residual and the sensor frame. A simulation scenario (``sim.scenarios.Scenario``)
is this model plus the truth (source, start) and a run length.

Presets by name in :data:`MISSIONS`; :meth:`MissionModel.from_mapping` builds one from the
keys of a scenario file (the truth keys are left to the caller), so the service and the
simulator read the same files the same way. Pure: no file I/O here.
"""

from __future__ import annotations

import math
from dataclasses import InitVar, dataclass, fields, replace
from typing import Any

from robustloc.errors import ConfigError, InputError, kind_text, refused_text
from robustloc.graphs.models import BEARING_NOISE_KINDS, BearingNoise, MotionNoise, uniform_std
from robustloc.graphs.records import BEARING_STD_MAX

FRAMES = ("world", "body")
#: deg: the widest bearing error bound a mission may have: the largest tenth of a degree
#: whose std (bound / sqrt(3), which every noise kind keeps) is within the estimators'
#: BEARING_STD_MAX (45 deg; 77.94 deg exactly)
MAX_BEARING_BOUND_DEG = math.floor(10.0 * math.degrees(BEARING_STD_MAX) * math.sqrt(3.0)) / 10.0
#: deg: the widest heading error bound a mission may have: the odometry factor and the
#: planners' step covariance hold the exact first two moments of a bounded-uniform heading
#: error (MotionNoise: mean step r sin(b)/b); measured consistent up to 45 deg on two seeds
#: (docs/estimator.md), this keeps a margin below it
MAX_HEADING_BOUND_DEG = 30.0


@dataclass(frozen=True)
class MissionModel:
    """Step and noise models of a mission (defaults: the paper's experiment, §3.3).

    ``step``: m per step; ``step_rel_bound``: relative step-length error bound;
    ``heading_bound_deg``: heading error bound, deg; ``bearing_bound_deg``: bound of the
    uniform bearing error, deg (every kind keeps its std, bound / sqrt(3));
    ``bearing_noise``: "uniform" | "gaussian" | "student-t"; ``bearing_dof``: student-t
    degrees of freedom (> 2); ``outlier_rate``: fraction of bearings uniformly wrong;
    ``model_sigma``: sigma_f of the implicit residual, m; ``sensor_frame``: "world"
    (goniometer azimuth) or "body" (bearing from the robot's heading).
    """

    name: str = "paper-2016"
    step: float = 0.01
    step_rel_bound: float = 0.01
    heading_bound_deg: float = 0.1
    bearing_bound_deg: float = 10.0
    bearing_noise: str = "uniform"
    bearing_dof: float = 3.0
    outlier_rate: float = 0.0
    model_sigma: float = 0.0
    sensor_frame: str = "world"
    #: what every error of its checks starts with (not a field: never stored, compared or
    #: written): the file its keys came from (:meth:`from_mapping`), else "mission '<name>'"
    where: InitVar[str] = ""

    def where_text(self, where: str) -> str:
        """The context an error of the checks starts with: ``where`` when given (a scenario
        file's), else the model's name (a preset, a model built in code)."""
        return where or f"mission {self.name!r}"

    def __post_init__(self, where: str = "") -> None:
        where = self.where_text(where)

        def finite(name: str, positive: bool = False) -> None:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise ConfigError(f"{where}: {name} must be a number, got {kind_text(v)}")
            if not math.isfinite(v) or v < 0 or (positive and v == 0):
                kind = "positive" if positive else "non-negative"
                raise ConfigError(f"{where}: {name} must be a finite {kind} number, got {v!r}")

        finite("step", positive=True)
        for name in ("step_rel_bound", "heading_bound_deg", "bearing_bound_deg", "model_sigma"):
            finite(name)
        if self.bearing_bound_deg > MAX_BEARING_BOUND_DEG:
            raise ConfigError(f"{where}: bearing_bound_deg must be in (0, {MAX_BEARING_BOUND_DEG:.1f}] "
                              f"deg (a bearing std of at most 45 deg), got {self.bearing_bound_deg!r}")
        if self.heading_bound_deg > MAX_HEADING_BOUND_DEG:
            raise ConfigError(f"{where}: heading_bound_deg must be in [0, {MAX_HEADING_BOUND_DEG:g}] deg "
                              "(the odometry model's heading error is measured consistent up to there), "
                              f"got {self.heading_bound_deg!r}")
        for name, allowed in (("sensor_frame", FRAMES), ("bearing_noise", BEARING_NOISE_KINDS)):
            v = getattr(self, name)
            if not isinstance(v, str) or v not in allowed:
                raise ConfigError(f"{where}: {name} must be one of {', '.join(allowed)}, "
                                  f"got {refused_text(v, str)}")
        try:
            self.bearing_noise_model
        except InputError as exc:
            raise ConfigError(f"{where}: {exc}") from exc

    @property
    def motion_noise(self) -> MotionNoise:
        return MotionNoise(self.step_rel_bound, math.radians(self.heading_bound_deg))

    @property
    def bearing_bound(self) -> float:
        """rad"""
        return math.radians(self.bearing_bound_deg)

    @property
    def bearing_std(self) -> float:
        """rad, bound / sqrt(3)"""
        return uniform_std(self.bearing_bound)

    @property
    def bearing_noise_model(self) -> BearingNoise:
        """The bearing error model (kind, std = bound / sqrt(3), dof, outlier rate)."""
        return BearingNoise(self.bearing_noise, self.bearing_std, self.bearing_dof, self.outlier_rate)

    def mission(self) -> "MissionModel":
        """The mission model alone (for a scenario: without its truth)."""
        return MissionModel(**{f.name: getattr(self, f.name) for f in fields(MissionModel)})

    def with_(self, **changes) -> "MissionModel":
        return replace(self, **changes)

    @property
    def beyond_heading_limit(self) -> bool:
        """Its heading bound is past MAX_HEADING_BOUND_DEG (only a journal read for a replay
        or an export holds one: :meth:`from_mapping` with ``heading_limit=False``)."""
        return self.heading_bound_deg > MAX_HEADING_BOUND_DEG

    @classmethod
    def from_mapping(cls, data: dict[str, Any], name: str, *, where: str = "", ignore: tuple[str, ...] = (),
                     heading_limit: bool = True) -> "MissionModel":
        """A mission (named ``name`` unless ``data`` names it) from a scenario file's keys;
        keys in ``ignore`` (another layer's, such as the truth) are skipped, any other
        unknown key is a ConfigError that starts with ``where``. ``heading_limit=False``
        (reading what a journal recorded, never to run it): a finite heading bound past
        MAX_HEADING_BOUND_DEG is kept as it is (every other check holds); the estimates of
        a graph built with it are biased and overconfident (docs/estimator.md)."""
        known = {f.name for f in fields(MissionModel)}
        unknown = sorted(set(data) - known - set(ignore))
        where = where or f"mission {name!r}"
        if unknown:
            raise ConfigError(f"{where}: unknown keys {', '.join(unknown)}")
        values = {k: v for k, v in data.items() if k in known}
        values.setdefault("name", name)
        if not isinstance(values["name"], str):
            raise ConfigError(f"{where}: name must be a string, got {kind_text(values['name'])}")
        wide = values.get("heading_bound_deg")
        keep_wide = (not heading_limit and isinstance(wide, (int, float)) and not isinstance(wide, bool)
                     and math.isfinite(wide) and wide > MAX_HEADING_BOUND_DEG)
        if keep_wide:
            values["heading_bound_deg"] = MAX_HEADING_BOUND_DEG   # the rest checked as for any mission
        try:
            model = MissionModel(**values, where=where)
        except TypeError as exc:
            raise ConfigError(f"{where}: {exc}") from exc
        if keep_wide:
            object.__setattr__(model, "heading_bound_deg", float(wide))
        return model


#: mission presets; sim.scenarios adds the truth of each
MISSIONS: dict[str, MissionModel] = {
    "paper-2016": MissionModel(),
    # same experiment, bearing in the robot's body frame (BearingFactor2D on Pose2)
    "paper-2016-body": MissionModel(name="paper-2016-body", sensor_frame="body"),
    # field-sized: 2 m steps, 3 deg bearings, 2 % / 1 deg odometry
    "field-100m": MissionModel(name="field-100m", step=2.0, bearing_bound_deg=3.0, heading_bound_deg=1.0,
                               step_rel_bound=0.02),
}
