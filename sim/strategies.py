"""Heading strategies of the criterion comparison (issue 3; DESIGN §4).

A strategy turns what the robot knows after step k into the commanded heading
alpha_{k+1} (rad, world frame, from +x toward +y). Families:

- ``identification-{d,e,cond}``: the classical rule, criteria of J_x (paper's blue curve),
  planned with the trap guard *off* (it is the paper's baseline as published).
- ``uncertainty-{d,e,cond}``: criteria of the paper's uncertainty matrix U (orange curve).
- ``posterior-{d,a,e}``: criteria of the estimator's source marginal covariance, predicted
  from the (u_K, s) joint covariance.
  The uncertainty and posterior families use :class:`~robustloc.graphs.guard.TrapGuard`
  unless the comparison runs with ``guard=False`` (``--no-guard``).
- baselines: ``random`` (i.i.d. uniform heading each step, from its own seeded stream),
  ``straight`` (one straight line perpendicular to the first measured bearing),
  ``circle`` (constant turn rate ``omega = r / rho_0`` starting perpendicular to the first
  measured bearing, counter-clockwise; rho_0 is the scenario's true initial range, an
  oracle parameter, so the robot would circle the source at its initial range if the first
  bearing were exact).

Fallback before an estimate exists (model-based strategies): move perpendicular to the
latest measured world bearing, counter-clockwise (``m_K - pi/2``: the heading that changes
the bearing fastest, which is what identification-d chooses at any range). Once a
pseudo-linear estimate exists that lies ahead of the latest bearing, identification and
uncertainty strategies plan on the estimator's source estimate (the guard's warm-up covers
the uncertainty family's early phase). The posterior family needs the (u_K, s) joint
covariance; until the estimator has one (graph: until the source enters the graph) it plans
with identification-d on the current estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robustloc.errors import ConfigError
from robustloc.graphs.criteria import parse_criterion
from robustloc.graphs.guard import TrapGuard
from robustloc.graphs.planner import PlannerState, plan_heading

#: Every strategy, in the order tables and figures list them.
STRATEGIES: tuple[str, ...] = (
    "identification-d", "identification-e", "identification-cond",
    "uncertainty-d", "uncertainty-e", "uncertainty-cond",
    "posterior-d", "posterior-a", "posterior-e",
    "lookahead-d", "lookahead-a", "lookahead-e",
    "random", "straight", "circle",
)
#: steps ahead scored by the lookahead-* strategies (posterior criteria after that many
#: bearings along each candidate heading, graphs.planner.lookahead_scores)
LOOKAHEAD_HORIZON = 20
BASELINES = ("random", "straight", "circle")


def parse_strategies(text: str | None) -> tuple[str, ...]:
    """``"a,b"`` -> ("a", "b") in the order given; None/"" -> all. Unknown names -> ConfigError."""
    if text is None or str(text).strip() in ("", "all"):
        return STRATEGIES
    names = [t.strip() for t in str(text).split(",") if t.strip()]
    unknown = [n for n in names if n not in STRATEGIES]
    if unknown:
        raise ConfigError(f"unknown strategy {', '.join(map(repr, unknown))}; use any of {', '.join(STRATEGIES)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"strategy listed twice in {text!r}")
    return tuple(names)


def family(name: str) -> str:
    """"identification" / "uncertainty" / "posterior" / "baseline"."""
    return "baseline" if name in BASELINES else name.partition("-")[0]


@dataclass(frozen=True)
class Knowledge:
    """What the robot knows when it chooses alpha_{k+1} (all from the estimator, world frame).

    positions: (K, 2) believed bearing positions, m; azimuths: (K,) world azimuths, rad;
    current: (2,) believed current position, m; source: (2,) estimate or None;
    joint_cov: (4, 4) covariance of (u_K, s) or None; step_index: k (0 before the first step);
    first_azimuth: the first measured world azimuth, rad.
    """

    positions: np.ndarray
    azimuths: np.ndarray
    current: np.ndarray
    source: np.ndarray | None
    joint_cov: np.ndarray | None
    step_index: int
    first_azimuth: float


@dataclass(frozen=True)
class Decision:
    """A chosen heading (rad, world), the score of the criterion used (nan for baselines),
    the criterion actually used ("" for baselines), and how it was chosen."""

    heading: float
    score: float
    used: str
    mode: str   # "plan", "warmup", "fallback-perpendicular", "fallback-identification", "baseline"


class Strategy:
    """One heading strategy bound to a scenario (see module docstring)."""

    def __init__(self, name: str, *, step: float, motion, bearing_std: float, model_sigma: float,
                 initial_range: float, guard: bool = True, candidates: int = 360, refine: bool = True,
                 horizon: int = LOOKAHEAD_HORIZON) -> None:
        if name not in STRATEGIES:
            raise ConfigError(f"unknown strategy {name!r}; use any of {', '.join(STRATEGIES)}")
        self.name = name
        lookahead = name.startswith("lookahead-")
        self.family = "posterior" if lookahead else family(name)
        self.horizon = int(horizon) if lookahead else 1
        self.step = float(step)
        self.motion = motion
        self.bearing_std = float(bearing_std)
        self.model_sigma = float(model_sigma)
        self.turn_rate = self.step / float(initial_range)   # rad per step, circle baseline
        self.candidates = int(candidates)
        self.refine = bool(refine)
        self.criterion = (parse_criterion("posterior-" + name.partition("-")[2]) if lookahead
                          else parse_criterion(name) if self.family != "baseline" else None)
        if self.family in ("uncertainty", "posterior") and guard:
            self.guard = TrapGuard()
        else:
            self.guard = TrapGuard.off()

    def choose(self, know: Knowledge, rng: np.random.Generator) -> Decision:
        """alpha_{k+1} for the knowledge after step k. ``rng``: the strategy's own stream."""
        if self.name == "random":
            return Decision(float(rng.uniform(-math.pi, math.pi)), math.nan, "", "baseline")
        if self.name == "straight":
            return Decision(_wrap(know.first_azimuth - math.pi / 2), math.nan, "", "baseline")
        if self.name == "circle":
            return Decision(_wrap(know.first_azimuth - math.pi / 2 + know.step_index * self.turn_rate),
                            math.nan, "", "baseline")
        if not _usable(know):
            return Decision(_wrap(float(know.azimuths[-1]) - math.pi / 2), math.nan, "identification-d",
                            "fallback-perpendicular")
        crit, guard, mode = self.criterion, self.guard, "plan"
        joint = know.joint_cov if self.family == "posterior" else None
        if self.family == "posterior" and joint is None:
            crit, guard, mode = parse_criterion("identification-d"), TrapGuard.off(), "fallback-identification"
        state = PlannerState(positions=know.positions, azimuths=know.azimuths, source=know.source,
                             current=know.current, step=self.step, motion=self.motion,
                             bearing_std=self.bearing_std, model_sigma=self.model_sigma, joint_cov=joint)
        res = plan_heading(state, crit, candidates=self.candidates, refine=self.refine, guard=guard,
                           horizon=self.horizon)
        if mode == "plan" and res.criterion.key != crit.key:
            mode = "warmup"
        return Decision(res.heading, res.score, res.criterion.key, mode)


def _usable(know: Knowledge) -> bool:
    """An estimate exists, is finite, and lies ahead of the latest bearing (not behind it)."""
    s = know.source
    if s is None or not np.all(np.isfinite(s)) or know.positions.shape[0] < 2:
        return False
    d = s - know.positions[-1]
    m = float(know.azimuths[-1])
    return float(d[0] * math.cos(m) + d[1] * math.sin(m)) > 0.0 and float(np.hypot(*(s - know.current))) > 0.0


def _wrap(a: float) -> float:
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w
