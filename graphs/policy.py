"""The decision rule: the one function that chooses a robot's next heading (DESIGN §1.1, §4).

:func:`next_heading` turns what a vehicle knows (:class:`Knowledge`) into the commanded
heading alpha_{k+1} (rad, world frame, from +x toward +y). The service's mission loop and
the comparison's strategies both call it, so a result of ``robustloc compare`` describes
what ``robustloc serve`` does. :func:`knowledge_from_estimator` builds the knowledge from
an estimator the same way for both.

Rule names (:func:`parse_rule`), accepted alike by ``compare --strategies``,
``serve --criterion``, ``demo --criterion`` and the ``service/config`` queryable:

- ``<family>-<name>`` with family ``identification`` (criteria of J_x, eq. 14, maximised),
  ``uncertainty`` (criteria of the paper's U, eq. 15), ``posterior`` (criteria of the factor
  graph's source marginal, predicted one step) or ``lookahead`` (posterior criteria after
  ``Rule.horizon`` bearings along a straight leg, :data:`LOOKAHEAD_HORIZON` unless the rule says otherwise) or ``expected`` (the same leg
  with its odometry noise and the robot-source correlation carried, the criterion expected
  over sigma points of the robot-source relative position; never guarded:
  graphs.planner.expected_scores) or ``adaptive`` (the expected leg, grown to the steps
  left in the mission as the range is resolved and scored in blocks,
  graphs.planner.adaptive_leg; before it can plan it approaches at :func:`approach_angle`; never
  guarded), and name ``d``, ``cond``, ``e`` or ``a`` (graphs.criteria). A rule name fixes
  the horizon (the adaptive family's from the estimate and ``Knowledge.steps_left``); only
  ``Rule(..., horizon=H)`` (a diagnostic: benchmarks/horizon.py) sets another.
- ``paper-uncertainty-d``: the paper's rule as published (§3.2, eq. 15): O1 of U with
  ``n_k = [sin m_k, -cos m_k, -rho_k, 1]``, i.e. unit, unscaled errors on each position
  component, bearing and residual, greedy and never guarded (:data:`PAPER_UNSCALED`).
- baselines ``random`` (uniform heading each step, from the caller's generator),
  ``straight`` (perpendicular to the vehicle's first bearing, clockwise) and ``circle``
  (constant turn rate ``r / rho`` from that heading; rho = ``Knowledge.reference_range``,
  else the range to the current estimate).

The rule, in order (:func:`next_heading`):

1. baselines answer at once;
2. before the vehicle has a bearing of its own: keep the current heading;
3. before an estimate is usable (one exists, is finite, lies ahead of the vehicle's latest
   bearing and off its current position): turn perpendicular to that bearing, clockwise
   (``m - pi/2``, the heading that changes the bearing fastest);
4. otherwise plan (:func:`robustloc.graphs.planner.plan_heading`) on the estimate, with the
   other vehicles' pending moves taken as already measured there. The trap guard
   (:class:`~robustloc.graphs.guard.TrapGuard`) applies to the uncertainty, posterior and
   lookahead families when the rule has it on; the identification family (the paper's
   baseline) and paper-uncertainty-d (its proposal) are run as published, and the expected
   family needs none, so none of them is ever guarded. The guard binds a plan on an
   estimate in the graph: before the source enters (``Knowledge.observable`` False: the
   estimate is the estimator's pre-entry one, a placeholder the guard's sigma test,
   line-of-sight exclusion and standoff mean nothing around) a guarded rule plans with
   identification-d, unguarded, and so does a posterior/lookahead/expected rule without a
   joint covariance yet (``fallback-identification``). When no allowed candidate scores measurably better than
   another (criteria.scores_tied), the planner keeps the range to the estimate on the
   side of ``Knowledge.heading`` (planner.orbit_heading; docs/policy.md, "Ties").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from robustloc.errors import InputError, shown
from robustloc.graphs import planner as _planner
from robustloc.graphs.criteria import NAMES, parse_criterion
from robustloc.graphs.guard import NO_GUARD, UNGUARDED_FAMILIES, default_guard  # noqa: F401 (public here too)
from robustloc.graphs.models import MotionNoise, azimuth, wrap_angle
from robustloc.graphs.planner import EXPECTATION_HYPOTHESES, MAX_HORIZON, PlannerState, adaptive_leg, plan_heading

#: bearings scored ahead by the lookahead and expected families (graphs.planner.lookahead_scores,
#: expected_scores)
LOOKAHEAD_HORIZON = 20
FAMILIES = ("identification", "uncertainty", "posterior", "lookahead", "expected", "adaptive")
#: families that score a leg of LOOKAHEAD_HORIZON bearings with posterior criteria (the
#: adaptive family's leg is longer, scored in LOOKAHEAD_HORIZON blocks)
AHEAD_FAMILIES = ("lookahead", "expected", "adaptive")
#: families that score their leg expected over hypotheses of the source (planner.expected_scores)
EXPECTED_FAMILIES = ("expected", "adaptive")
BASELINES = ("random", "straight", "circle")
#: the adaptive family's heading before it can plan (no usable estimate, or no source in the
#: graph yet): turned this far (rad) from perpendicular to the latest bearing toward the
#: source, so it closes in at cos(pi/4) of the speed while the bearing still changes at
#: sin(pi/4) of the perpendicular rate
APPROACH_ANGLE = math.pi / 4
#: the paper's rule as published: uncertainty-d on the unscaled U of eq. 15, never guarded.
#: Its U U^T = A^-1 J_x^T W J_x A^-1 with W = diag(|n_k|^2) = diag(1 + rho_k^2 + 1) (j_k is a
#: unit vector), which is the scaled U of graphs.criteria with no motion noise,
#: sigma_m = 1 and sigma_f^2 = 2: those are the planner settings below.
PAPER_RULE = "paper-uncertainty-d"
PAPER_UNSCALED = {"motion": MotionNoise(0.0, 0.0), "bearing_std": 1.0, "model_sigma": math.sqrt(2.0)}
#: every rule of the default comparison, in the order tables and figures list them
RULES: tuple[str, ...] = (
    "identification-d", "identification-e", "identification-cond",
    "uncertainty-d", "uncertainty-e", "uncertainty-cond",
    "posterior-d", "posterior-a", "posterior-e",
    "lookahead-d", "lookahead-a", "lookahead-e",
    "paper-uncertainty-d",
    "expected-d", "expected-a", "adaptive-d",
    "random", "straight", "circle",
)
FALLBACK = "identification-d"
#: rules that need the truth (sim.oracle): only ``robustloc compare`` runs them
COMPARE_ONLY_RULES = ("oracle-d", "oracle-final-d")


@dataclass(frozen=True)
class Rule:
    """A decision rule: its ``name`` (module docstring) and how it plans.

    ``guard``: the trap guard on the uncertainty/posterior/lookahead families (the
    identification and expected families ignore it);
    ``candidates``: headings of the planner's grid over (-pi, pi]; ``refine``: local
    refinement around the grid's best; ``horizon``: bearings scored ahead, None for the
    family's (LOOKAHEAD_HORIZON for the lookahead, expected and adaptive families, the
    adaptive one's a block of steps each: planner.adaptive_leg; 1 for the others, which
    score one bearing and accept no other). Build with :func:`parse_rule`.
    """

    name: str
    guard: bool = True
    candidates: int = 360
    refine: bool = True
    horizon: int | None = None

    def __post_init__(self) -> None:
        key = canonical_rule_name(self.name)
        object.__setattr__(self, "name", key)
        if not isinstance(self.guard, bool) or not isinstance(self.refine, bool):
            raise InputError("Rule.guard and Rule.refine must be booleans")
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, int) or self.candidates < 3:
            raise InputError(f"Rule.candidates must be an integer >= 3, got {self.candidates!r}")
        ahead = self.family in AHEAD_FAMILIES
        h = self.horizon
        if h is None:
            h = LOOKAHEAD_HORIZON if ahead else 1
        elif isinstance(h, bool) or not isinstance(h, int) or not 1 <= h <= MAX_HORIZON:
            raise InputError(f"Rule.horizon must be None or an integer in 1..{MAX_HORIZON}, got {h!r}")
        elif not ahead and h != 1:
            raise InputError(f"{key} scores one bearing ahead: a horizon of {h} needs a "
                             f"{', '.join(AHEAD_FAMILIES)} rule")
        object.__setattr__(self, "horizon", h)

    @cached_property
    def family(self) -> str:
        """"identification" / "uncertainty" / "posterior" / "lookahead" / "expected" / "adaptive" /
        "paper" / "baseline"."""
        return "baseline" if self.name in BASELINES else self.name.partition("-")[0]

    @cached_property
    def scored_bearings(self) -> int:
        """Predicted bearings scored per candidate heading: the horizon, times the
        EXPECTATION_HYPOTHESES of the expected family (the planner's work per candidate)."""
        return self.horizon * (EXPECTATION_HYPOTHESES if self.family in EXPECTED_FAMILIES else 1)

    @cached_property
    def criterion(self):
        """The planner criterion (graphs.criteria.Criterion), None for a baseline."""
        if self.family == "baseline":
            return None
        if self.name == PAPER_RULE:
            return parse_criterion("uncertainty-d")
        fam, _, crit = self.name.partition("-")
        return parse_criterion(("posterior" if fam in AHEAD_FAMILIES else fam) + "-" + crit)

    @cached_property
    def needs_joint(self) -> bool:
        """True when the rule reads the (u_K, s) joint covariance (posterior, lookahead, expected)."""
        return self.family in ("posterior",) + AHEAD_FAMILIES


def canonical_rule_name(name) -> str:
    """The canonical spelling of a rule name ("lookahead-o1" -> "lookahead-d"); InputError
    naming the grammar for anything else."""
    if not isinstance(name, str):
        raise InputError(f"rule name must be a string, got {name!r}")
    text = name.strip().lower()
    if text in COMPARE_ONLY_RULES:
        raise InputError(f"{text} plans with the true source, which only a simulation knows: "
                         f"it is a strategy of robustloc compare, not a rule the service can run")
    if text in BASELINES or text == PAPER_RULE:
        return text
    fam, sep, crit = text.partition("-")
    if sep and fam in FAMILIES:
        base = "posterior" if fam in AHEAD_FAMILIES else fam
        try:
            c = parse_criterion(f"{base}-{crit}")
        except InputError:
            pass
        else:
            return f"{fam}-{c.name}"
    raise InputError(f"unknown rule {shown(name)}: use <family>-<criterion> (family one of "
                     f"{', '.join(FAMILIES)}; criterion one of {', '.join(NAMES)}), "
                     f"{PAPER_RULE} (the paper's rule as published) or a baseline ({', '.join(BASELINES)})")


_RULES: dict[tuple, Rule] = {}


def parse_rule(name, *, guard: bool = True, candidates: int = 360, refine: bool = True,
               horizon: int | None = None) -> Rule:
    """``"lookahead-d"`` -> Rule; a Rule passes through unchanged. ``horizon``: Rule.horizon
    (None: the family's). (Rules are frozen: the same arguments give one shared Rule.)"""
    if isinstance(name, Rule):
        return name
    key = (name, guard, candidates, refine, horizon)
    plain = type(name) is str and type(guard) is bool and type(candidates) is int and type(refine) is bool \
        and (horizon is None or type(horizon) is int)
    rule = _RULES.get(key) if plain else None
    if rule is None:
        rule = Rule(name, guard=guard, candidates=candidates, refine=refine, horizon=horizon)
        if plain and len(_RULES) < 256:
            _RULES[key] = rule
    return rule


@dataclass(frozen=True, eq=False)
class Knowledge:
    """What one vehicle knows when it chooses alpha_{k+1} (world frame, m, rad).

    positions (K, 2), azimuths (K,): every vehicle's bearings so far (believed positions,
    world azimuths); current (2,): this vehicle's believed position; heading: its believed
    heading; source (2,): the estimate, or None; joint_cov: (4, 4) covariance of
    (u_K, s) of this vehicle, or None; own_position (2,) / own_azimuth: this vehicle's latest
    bearing, None before it has one; first_azimuth: its first bearing (baselines);
    step_index: its steps so far; pending (P, 2): the other vehicles' targets not yet
    measured; vehicles (K,) / pending_vehicles (P,): a fleet's vehicle of each bearing and
    of each pending target, with vehicle the one that plans (the uncertainty family's U U^T
    takes each vehicle's positions as its own random walk; a pending target with no vehicle
    named starts a walk of its own); None: one walk; step, motion, bearing_std (rad),
    model_sigma (m): the mission model;
    reference_range: the circle baseline's radius, m (None: the range to the estimate);
    steps_left: the steps this vehicle has left in its mission, this one included (None: no
    known end; the adaptive family's longest leg, planner.adaptive_leg); range_floor,
    observable: below.
    """

    positions: np.ndarray
    azimuths: np.ndarray
    current: np.ndarray
    heading: float
    source: np.ndarray | None
    joint_cov: np.ndarray | None
    own_position: np.ndarray | None
    own_azimuth: float | None
    first_azimuth: float | None
    step_index: int
    step: float
    motion: MotionNoise = field(default_factory=MotionNoise)
    bearing_std: float = math.radians(10.0) / math.sqrt(3.0)
    model_sigma: float = 0.0
    pending: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    reference_range: float | None = None
    steps_left: int | None = None
    #: before the source is estimated, a distance (m) from ``current`` it is beyond at one-sided 1 sigma
    #: (the estimator's range profile, ``range_floor``), or None
    range_floor: float | None = None
    #: the source is in the graph (the estimator's snapshot says ``observable``); False:
    #: ``source`` is the estimator's pre-entry estimate, which a guarded rule does not plan on
    #: (module docstring, step 4)
    observable: bool = True
    vehicles: np.ndarray | None = None
    pending_vehicles: np.ndarray | None = None
    vehicle: int | None = None
    #: the arrays are the estimator's (finite float64, the shapes above; set by
    #: knowledge_from_estimator): the planner's state skips its O(K) checks
    from_estimator: bool = field(default=False, repr=False, compare=False)


@dataclass(frozen=True)
class Decision:
    """A chosen heading (rad, world, wrapped to (-pi, pi]), the score of the criterion used
    (nan for baselines and fallbacks), the criterion actually used ("" for baselines), and
    how it was chosen: "plan", "warmup" (the guard's warm-up criterion), "fallback-heading",
    "fallback-perpendicular", "fallback-identification", "fallback-approach" (the adaptive
    family before it can plan), "baseline" or "planner-error" (:func:`planner_error_decision`).

    ``candidates`` / ``candidate_scores``: when the planner chose, its grid (rad, world)
    and each heading's score under ``used`` before the guard (nan or inf where undefined):
    the arrays the planner computed anyway, for a view of the choice; None otherwise."""

    heading: float
    score: float
    used: str
    mode: str
    candidates: np.ndarray | None = field(default=None, repr=False, compare=False)
    candidate_scores: np.ndarray | None = field(default=None, repr=False, compare=False)


def usable_estimate(know: Knowledge) -> bool:
    """An estimate exists, is finite, lies ahead of the vehicle's latest bearing (not
    behind it) and off the vehicle's current position."""
    s = know.source
    if s is None or know.own_azimuth is None or know.positions.shape[0] < 2:
        return False
    sx, sy = float(s[0]), float(s[1])
    if not (math.isfinite(sx) and math.isfinite(sy)):
        return False
    m = float(know.own_azimuth)
    ahead = (sx - float(know.own_position[0])) * math.cos(m) + (sy - float(know.own_position[1])) * math.sin(m)
    return ahead > 0.0 and math.hypot(sx - float(know.current[0]), sy - float(know.current[1])) > 0.0


#: the least squared range (m^2) a pending bearing is predicted from: a vehicle whose
#: target is the source estimate itself gives a finite (if very large) information
#: instead of a division by zero (the compiled kernel uses the same floor)
PENDING_R2_FLOOR = 1e-24


def predicted_update(joint: np.ndarray, source: np.ndarray, at, sigma: float) -> np.ndarray:
    """(u_K, s) covariance after other vehicles' predicted bearings of the source from ``at``
    ((2,) or (P, 2); their own position uncertainty is not in ``joint``): the first-order
    Kalman update of all P at once, O(1) in P beyond one gradient each. With
    ``Y = sum_i g_i g_i^T / sigma^2`` (what the bearings tell about s) and C = P[:, s],
    ``P+ = P - C (I + Y P_ss)^-1 Y C^T`` (the push-through form of
    ``P - P H^T (H P H^T + sigma^2 I)^-1 H P`` with H = [0, G]), symmetrised. On floats,
    or in one call of the planner's compiled kernel (graphs/_plankernel.c ``update``, the
    same operations in the same order: the same values bit for bit)."""
    joint = np.ascontiguousarray(joint, dtype=float)
    source = np.ascontiguousarray(source, dtype=float)
    at = np.ascontiguousarray(at, dtype=float).reshape(-1, 2)
    var_m = float(sigma) ** 2
    if _planner._kernel is not None:
        out = np.empty((4, 4))
        _planner._kernel.update(joint, source, at, var_m, out)
        return out
    sx, sy = float(source[0]), float(source[1])
    y11 = y12 = y22 = 0.0
    for ux, uy in at.tolist():
        dx, dy = sx - ux, sy - uy
        r2 = dx * dx + dy * dy
        if r2 < PENDING_R2_FLOOR:                       # a pending position on the source estimate
            r2 = PENDING_R2_FLOOR
        gx, gy = -dy / r2, dx / r2                      # models.azimuth_gradient
        y11, y12, y22 = y11 + gx * gx, y12 + gx * gy, y22 + gy * gy
    y11, y12, y22 = y11 / var_m, y12 / var_m, y22 / var_m
    p = joint.tolist()
    p11, p12, p22 = p[2][2], p[2][3], p[3][3]
    # (I + Y P_ss)^-1 Y (2x2, closed form), then C times it
    a11, a12 = 1.0 + y11 * p11 + y12 * p12, y11 * p12 + y12 * p22
    a21, a22 = y12 * p11 + y22 * p12, 1.0 + y12 * p12 + y22 * p22
    det = a11 * a22 - a12 * a21
    k = ((a22 * y11 - a12 * y12) / det, (a22 * y12 - a12 * y22) / det), \
        ((a11 * y12 - a21 * y11) / det, (a11 * y22 - a21 * y12) / det)
    kc = [[row[2] * k[0][j] + row[3] * k[1][j] for j in (0, 1)] for row in p]
    o = [[p[i][j] - (kc[i][0] * p[j][2] + kc[i][1] * p[j][3]) for j in range(4)] for i in range(4)]
    return np.array([[0.5 * (o[i][j] + o[j][i]) for j in range(4)] for i in range(4)])


def approach_angle(know: Knowledge) -> float:
    """The adaptive family's turn (rad) from perpendicular toward the source before it can plan:
    APPROACH_ANGLE, or less when the mission's remaining path ``L = steps_left * step`` is short
    against the range ``rho`` to a usable estimate: ``asin(L / rho)``, the straight leg of length
    L whose bearing sweep is the largest (it ends where the line of sight is perpendicular to
    it; for L << rho, perpendicular). Approaching a source the mission cannot reach only
    shortens the baseline. ``rho`` is at least ``know.range_floor``: the pre-entry estimate
    (pseudo-linear) is biased short at long range, or behind the bearings, the range profile
    is neither."""
    if know.steps_left is None:
        return APPROACH_ANGLE
    rho = 0.0
    if usable_estimate(know):
        rho = math.hypot(float(know.source[0]) - float(know.current[0]), float(know.source[1]) - float(know.current[1]))
    if know.range_floor is not None and know.range_floor > rho:
        rho = float(know.range_floor)       # the pre-entry estimate is nearer than the data allow, or unusable
    if not rho > 0.0:
        return APPROACH_ANGLE
    reach = know.steps_left * know.step / rho
    return APPROACH_ANGLE if reach >= math.sin(APPROACH_ANGLE) else math.asin(reach)


def _baseline(know: Knowledge, rule: Rule, rng: np.random.Generator | None) -> Decision:
    if rule.name == "random":
        if rng is None:
            raise InputError("the random rule needs a numpy Generator")
        return Decision(float(rng.uniform(-math.pi, math.pi)), math.nan, "", "baseline")
    if know.first_azimuth is None:
        return Decision(wrap_angle(know.heading), math.nan, "", "fallback-heading")
    start = know.first_azimuth - math.pi / 2
    if rule.name == "straight":
        return Decision(wrap_angle(start), math.nan, "", "baseline")
    radius = know.reference_range
    if radius is None and know.source is not None and np.all(np.isfinite(know.source)):
        radius = float(np.hypot(*(know.source - know.current)))
    rate = know.step / radius if radius else 0.0
    return Decision(wrap_angle(start + know.step_index * rate), math.nan, "", "baseline")


def next_heading(know: Knowledge, rule: Rule | str, rng: np.random.Generator | None = None) -> Decision:
    """alpha_{k+1} (rad, world) for ``know`` under ``rule`` (module docstring, steps 1-4).

    ``rng``: the caller's generator, used only by the random baseline. Pure: the same
    knowledge and rule give the same decision bit for bit.
    """
    rule = parse_rule(rule)
    if rule.family == "baseline":
        return _baseline(know, rule, rng)
    if know.own_azimuth is None:
        return Decision(wrap_angle(know.heading), math.nan, FALLBACK, "fallback-heading")
    if rule.family == "adaptive" and (know.joint_cov is None or not usable_estimate(know)):
        return Decision(wrap_angle(know.own_azimuth - math.pi / 2 + approach_angle(know)), math.nan, FALLBACK,
                        "fallback-approach")
    if not usable_estimate(know):
        return Decision(wrap_angle(know.own_azimuth - math.pi / 2), math.nan, FALLBACK, "fallback-perpendicular")
    crit, mode = rule.criterion, "plan"
    guard = default_guard(rule.family) if rule.guard else NO_GUARD
    joint = know.joint_cov if rule.needs_joint else None
    horizon = rule.horizon
    if (rule.needs_joint and joint is None) or (guard.enabled and not know.observable):
        crit, guard, horizon, mode = parse_criterion(FALLBACK), NO_GUARD, 1, "fallback-identification"
    source = np.asarray(know.source, dtype=float)
    positions, azimuths = know.positions, know.azimuths
    pending = know.pending if know.from_estimator else np.asarray(know.pending, dtype=float).reshape(-1, 2)
    walks = _walks(know, len(pending))
    if len(pending):
        positions = np.concatenate([positions, pending])
        azimuths = np.concatenate([azimuths, azimuth(source, pending).reshape(-1)])
        if joint is not None:
            joint = predicted_update(joint, source, pending, know.bearing_std)
    weights = {"motion": know.motion, "bearing_std": know.bearing_std, "model_sigma": know.model_sigma}
    if rule.family == "paper":
        weights = PAPER_UNSCALED
    build = PlannerState.from_checked if know.from_estimator else PlannerState
    state = build(positions, azimuths, source, know.current, know.step, weights["motion"],
                  weights["bearing_std"], weights["model_sigma"], joint, heading=know.heading,
                  walks=walks, own_walk=know.vehicle)
    block = 1
    if rule.family == "adaptive" and joint is not None:
        horizon, block, _ = adaptive_leg(state, know.steps_left, horizon)
    res = plan_heading(state, crit, candidates=rule.candidates, refine=rule.refine,
                       guard=guard, horizon=horizon,
                       expectation=rule.family in EXPECTED_FAMILIES, block=block)
    if mode == "plan" and res.criterion.key != crit.key:
        mode = "warmup"
    return Decision(float(res.heading), float(res.score), res.criterion.key, mode, res.headings, res.scores)


def _walks(know: Knowledge, n_pending: int) -> np.ndarray | None:
    """The vehicle of each of the planner's rows (bearings, then pending targets) for a fleet,
    or None (one walk). A pending target whose vehicle is not named is a walk of its own."""
    if know.vehicles is None:
        return None
    named = np.zeros(0, dtype=np.int64) if know.pending_vehicles is None else np.asarray(know.pending_vehicles)
    if named.size > n_pending:
        raise InputError(f"pending_vehicles names {named.size} vehicles for {n_pending} pending targets")
    unnamed = -np.arange(1, n_pending - named.size + 1, dtype=np.int64)   # no vehicle's id is negative
    return np.concatenate([np.asarray(know.vehicles), named.astype(np.int64, copy=False), unnamed])


def planner_error_decision(know: Knowledge) -> Decision:
    """The decision when the planner raised an error nobody expected (a numeric failure, a
    bug): the documented fallback of step 3, perpendicular (clockwise) to the vehicle's
    latest bearing, ``m_K - pi/2``, or its current heading (step 2) when it has no bearing of
    its own; mode ``planner-error``, no criterion, no score. The service and the comparison
    both use it (docs/policy.md, docs/reliability.md)."""
    if know.own_azimuth is None:
        return Decision(wrap_angle(know.heading), math.nan, "", "planner-error")
    return Decision(float(wrap_angle(know.own_azimuth - math.pi / 2)), math.nan, "", "planner-error")


def knowledge_from_estimator(est, snapshot, vehicle: int, rule: Rule | str, *, step: float, motion: MotionNoise,
                             bearing_std: float, model_sigma: float = 0.0, pending=(), pending_vehicles=None,
                             reference_range: float | None = None, steps_left: int | None = None,
                             moved=None) -> Knowledge:
    """What ``vehicle`` knows, read off an estimator (graphs.estimator) the one way the
    service and the comparison both use: its bearing arrays, its latest pose estimate, the
    source estimate of ``snapshot`` (the estimator's last EstimateSnapshot, or None) and
    whether the source is in the graph (its ``observable``; no snapshot: not), the
    (u_K, s) joint covariance when the rule needs it, and the vehicle's own first and
    latest bearings. ``pending``: the other vehicles' targets (P, 2) not yet measured, and
    ``pending_vehicles`` (P,) their vehicles (a fleet's U U^T continues each vehicle's own walk
    to its target; None: each target a walk of its own);
    ``steps_left``: the vehicle's steps left in the mission, this one included (None: no known end).
    ``moved``: (dx, dy) m, world frame, the vehicle has driven by its own odometry since its
    latest pose, not in the graph (no bearing was taken where it stopped: an operator drove
    it, a move's bearing never came): the next step is scored from that pose plus ``moved``,
    where the vehicle is, with the pose's covariance; None: from the pose (a comparison's
    vehicle always plans at its latest pose)."""
    rule = parse_rule(rule)
    positions, azimuths = est.bearing_arrays()
    pose = est.pose(vehicle)
    if moved is not None:
        moved = np.asarray(moved, dtype=float).reshape(-1)
        if moved.shape != (2,) or not np.isfinite(moved).all():
            raise InputError(f"moved must be a finite (dx, dy), got {moved!r}")
        pose[:2] += moved
    first, last = est.bearings.own(vehicle)
    own_pos = own_az = first_az = None
    if last is not None:
        own_pos, own_az = positions[last].copy(), float(azimuths[last])
        first_az = float(azimuths[first])
    source = None if snapshot is None or snapshot.source is None else np.array(snapshot.source, dtype=float)
    joint = est.joint_covariance(vehicle) if rule.needs_joint and source is not None else None
    observable = bool(snapshot is not None and snapshot.observable)
    floor = est.range_floor(pose) if rule.family == "adaptive" and not observable else None
    pending = np.array(pending, dtype=float).reshape(-1, 2)
    if not np.isfinite(pending).all():
        raise InputError("pending targets must be finite")
    if steps_left is not None and (isinstance(steps_left, bool) or not isinstance(steps_left, int) or steps_left < 1):
        raise InputError(f"steps_left must be None or an integer >= 1, got {steps_left!r}")
    vehicles = est.bearing_vehicles()
    if pending_vehicles is not None:
        pending_vehicles = np.array(pending_vehicles, dtype=np.int64).reshape(-1)
        if pending_vehicles.size != len(pending):
            raise InputError(f"pending_vehicles names {pending_vehicles.size} vehicles for {len(pending)} pending targets")
    return Knowledge(positions=positions, azimuths=azimuths, current=pose[:2], heading=float(pose[2]), source=source,
                     joint_cov=joint, own_position=own_pos, own_azimuth=own_az, first_azimuth=first_az,
                     step_index=len(est.tracks[vehicle].steps), step=float(step), motion=motion,
                     bearing_std=float(bearing_std), model_sigma=float(model_sigma), pending=pending,
                     reference_range=reference_range, steps_left=steps_left, range_floor=floor,
                     observable=observable, vehicles=vehicles, pending_vehicles=pending_vehicles,
                     vehicle=vehicle if vehicles is not None else None, from_estimator=True)
