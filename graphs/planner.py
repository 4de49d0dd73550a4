"""Greedy next-heading planner (Massein et al. 2016 §3.2; DESIGN §4).

For each candidate heading alpha (rad, world frame) the robot would move to
``u_{K+1} = current + r (cos alpha, sin alpha)`` (eq. 11) and take a bearing; the bearing is
*predicted* at the current estimate s_hat. Each candidate is scored by a criterion of the
predicted design after that step (:mod:`robustloc.graphs.criteria`) and the best allowed one
(:class:`~robustloc.graphs.guard.TrapGuard`) is chosen; when the allowed candidates all score
alike to rounding (criteria.scores_tied), the one that keeps the range to the estimate
(:func:`orbit_heading`), not the grid's first.

Fast path (:func:`candidate_scores`): a new bearing is a rank-one update of a 2x2 (or 4x4)
block, so after O(K) precomputation per state every candidate is O(1) and all candidates are
one vectorised numpy expression of plain float arrays:

- identification: ``I' = J^T J + j j^T``, j = [sin m, -cos m] of the predicted azimuth (eq. 14).
- uncertainty: ``A' = A + j j^T``; ``B' = B + (T j) j^T + j (T j)^T + W' j j^T`` with
  ``T = sum_i j_i j_i^T S_i`` and ``W' = j^T (S_K + Q(alpha)) j + rho^2 sigma_m^2 + sigma_f^2``;
  ``Cov' = A'^-1 B' A'^-1`` (eqs. 10, 15; see criteria.uncertainty_covariance).
- posterior: P = joint covariance of (u_K, s); ``P^- = P + blkdiag(Q(alpha), 0)``;
  ``h = [-g, g]``, g = azimuth_gradient(s_hat, u_{K+1}); ``S = h P^- h^T + sigma_m^2``;
  ``c = (P^- h^T)_s``; ``Sigma+ = Sigma - c c^T / S``.

Look-ahead (horizon H > 1, the posterior criteria of a straight leg of H bearings):
:func:`lookahead_scores` at the point estimate with the poses taken as known;
:func:`expected_scores` carries the leg's odometry noise and the robot-source correlation
in the 4x4 joint and averages the criterion over sigma-point hypotheses of where the source
is (:func:`expectation_hypotheses`); with ``block`` > 1 each scored bearing stands for a
block of steps and bearings, so the adaptive family's long leg (:func:`adaptive_leg`, its
length from :func:`relative_range_std` and the steps left) costs what a short one does.

Reference path (``tests/planner_reference.py``): rebuild J_x / U / the information matrix
per candidate and use SVD / pinv / inverses. Tests prove the two agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, partial

import numpy as np

from robustloc.errors import InputError
from robustloc.graphs.criteria import (
    FAMILIES,
    NAMES,
    check_criterion_names,
    covariance_criteria_2x2,
    information_criteria_2x2,
    TIE_RELATIVE_SPREAD,
    Criterion,
    UncertaintyParts,
    angular_spread,
    parse_criterion,
    scores_tied,
    step_covariances,
    uncertainty_parts,
    walk_labels,
    walk_uncertainty_parts,
)
from robustloc.graphs.guard import TrapGuard, default_guard
from robustloc.graphs.models import MotionNoise, azimuth_gradient, identification_row, wrap_angle


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _checked(value, name: str, shape: tuple, copy: bool = True) -> np.ndarray:
    """``value`` as a finite float array of ``shape`` (a leading None: any length, the K
    bearings), read-only (a copy unless ``copy`` is False), or InputError."""
    try:
        a = np.array(value, dtype=float, copy=copy or None)
    except (TypeError, ValueError) as exc:
        raise InputError(f"PlannerState.{name} must be numeric") from exc
    if shape[0] is None and a.ndim:
        shape = (a.shape[0],) + shape[1:]
    if a.shape != shape:
        expected = tuple("K" if want is None else want for want in shape)
        raise InputError(f"PlannerState.{name} has shape {a.shape}, expected {expected}")
    if not np.isfinite(a).all():
        raise InputError(f"PlannerState.{name} must be finite")
    if copy:
        a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class PlannerState:
    """What the planner knows after K bearings (world frame, m, rad).

    positions: (K, 2) believed robot positions u_1..u_K where bearings were taken;
    azimuths: (K,) measured world-frame azimuths m_k; source: (2,) current estimate s_hat;
    current: (2,) current robot position (normally positions[-1]); step: r, m;
    motion: per-step motion noise; bearing_std: sigma_m, rad; model_sigma: sigma_f, m;
    joint_cov: (4, 4) joint covariance of (u_K, s) in that order (from iSAM2), needed by the
    posterior family, else None; heading: the robot's current heading, rad, or None (only a
    tie between the candidates reads it: :func:`orbit_heading`); walks: (K,) the vehicle of
    each bearing, for a fleet (each vehicle's positions its own random walk: the uncertainty
    family's U U^T, criteria.walk_uncertainty_parts), with own_walk the vehicle that plans;
    None: one walk through every position.
    """

    positions: np.ndarray
    azimuths: np.ndarray
    source: np.ndarray
    current: np.ndarray
    step: float
    motion: MotionNoise = field(default_factory=MotionNoise)
    bearing_std: float = math.radians(10.0) / math.sqrt(3.0)
    model_sigma: float = 0.0
    joint_cov: np.ndarray | None = None
    heading: float | None = None
    walks: np.ndarray | None = None
    own_walk: int | None = None

    def __post_init__(self) -> None:
        for name, shape in (("positions", (None, 2)), ("azimuths", (None,)), ("source", (2,)), ("current", (2,))):
            object.__setattr__(self, name, _checked(getattr(self, name), name, shape))
        if self.positions.shape[0] != self.azimuths.shape[0] or self.positions.shape[0] < 1:
            raise InputError("PlannerState: positions and azimuths must have the same length K >= 1")
        if not isinstance(self.motion, MotionNoise):
            raise InputError("PlannerState.motion must be a MotionNoise")
        for name, v, positive in (("step", self.step, True), ("bearing_std", self.bearing_std, True),
                                  ("model_sigma", self.model_sigma, False)):
            if type(v) is not float and (not isinstance(v, (int, float)) or isinstance(v, bool)) \
                    or not math.isfinite(v) or v < 0 or (positive and v == 0):
                raise InputError(f"PlannerState.{name} must be a finite {'positive' if positive else 'non-negative'} number, got {v!r}")
            if type(v) is not float:
                object.__setattr__(self, name, float(v))
        if self.joint_cov is not None:
            p = _checked(self.joint_cov, "joint_cov", (4, 4), copy=False)
            if not (p == p.T).all():
                ap = np.abs(p)   # np.allclose(p, p.T, rtol=1e-9, atol=...) without its overhead
                if not (np.abs(p - p.T) <= 1e-15 * max(1.0, float(ap.max())) + 1e-9 * ap.T).all():
                    raise InputError("PlannerState.joint_cov must be symmetric")
                p = 0.5 * (p + p.T)                     # (exactly symmetric p: the same, bit for bit)
            object.__setattr__(self, "joint_cov", _readonly(p))
        if self.heading is not None:
            h = self.heading
            if isinstance(h, bool) or not isinstance(h, (int, float)) or not math.isfinite(h):
                raise InputError(f"PlannerState.heading must be None or a finite number, got {h!r}")
            object.__setattr__(self, "heading", float(h))
        if self.walks is not None:
            walks = walk_labels(self.walks, self.positions.shape[0]).copy()
            walks.setflags(write=False)
            object.__setattr__(self, "walks", walks)

    @classmethod
    def from_checked(cls, positions, azimuths, source, current, step: float, motion: MotionNoise,
                     bearing_std: float, model_sigma: float, joint_cov, heading: float | None = None,
                     walks=None, own_walk: int | None = None) -> PlannerState:
        """A state from arrays already known to be finite float64 of the right shapes (the
        estimator's, as :func:`robustloc.graphs.policy.knowledge_from_estimator` reads them):
        no O(K) checks or copies (the arrays are made read-only in place); the joint is
        symmetrised as the checked constructor does."""
        self = object.__new__(cls)
        for a in (positions, azimuths, source, current):
            a.setflags(write=False)
        if joint_cov is not None:
            if not (joint_cov == joint_cov.T).all():
                joint_cov = 0.5 * (joint_cov + joint_cov.T)
            joint_cov = _readonly(joint_cov)
        for name, v in (("positions", positions), ("azimuths", azimuths), ("source", source), ("current", current),
                        ("step", float(step)), ("motion", motion), ("bearing_std", float(bearing_std)),
                        ("model_sigma", float(model_sigma)), ("joint_cov", joint_cov),
                        ("heading", None if heading is None else float(heading)),
                        ("walks", None if walks is None else walk_labels(walks, positions.shape[0])),
                        ("own_walk", own_walk)):
            object.__setattr__(self, name, v)
        return self

    @property
    def n_bearings(self) -> int:
        return int(self.azimuths.shape[0])

    @cached_property
    def step_covs(self) -> np.ndarray:
        """Q_k (K, 2, 2), Q_1 = 0 (criteria.step_covariances)."""
        return step_covariances(self.positions, self.motion)

    @cached_property
    def normal(self) -> np.ndarray:
        """J_x^T J_x (2, 2) of the K bearings (eq. 14)."""
        j = identification_row(self.azimuths)
        return j.T @ j

    @cached_property
    def uncertainty(self) -> UncertaintyParts:
        if self.walks is not None:
            return walk_uncertainty_parts(self.source, self.positions, self.azimuths, self.motion,
                                          self.bearing_std, self.model_sigma, self.walks, self.own_walk)
        return uncertainty_parts(self.source, self.positions, self.azimuths, self.step_covs,
                                 self.bearing_std, self.model_sigma)

    @cached_property
    def source_covariance(self) -> np.ndarray:
        """Current 2x2 source covariance: joint_cov's source block, else U U^T (inf if K < 2)."""
        if self.joint_cov is not None:
            return self.joint_cov[2:, 2:].copy()
        return self.uncertainty_covariance

    @cached_property
    def uncertainty_covariance(self) -> np.ndarray:
        """U U^T (2x2, eqs. 10, 15) at the estimate, inf if J_x^T J_x is singular."""
        parts = self.uncertainty
        a = parts.normal
        det = a[0, 0] * a[1, 1] - a[0, 1] ** 2
        if not det > 1e-12 * (a[0, 0] + a[1, 1]) ** 2:
            return np.full((2, 2), np.inf)
        a_inv = np.linalg.inv(a)
        return a_inv @ parts.b @ a_inv


@dataclass(frozen=True, eq=False)
class PlanResult:
    """Chosen heading (rad, world), its score, and every grid candidate's score.

    ``criterion`` is the criterion actually used (the guard's warm-up may replace the
    requested one); ``guard_info`` says what the guard did; ``tie``: no candidate the guard
    allows scored measurably better than another (criteria.scores_tied), and the heading is
    the allowed candidate nearest :func:`orbit_heading`.
    """

    heading: float
    score: float
    scores: np.ndarray
    headings: np.ndarray
    criterion: Criterion
    guard_info: dict
    tie: bool = False


_HEADINGS: dict[int, np.ndarray] = {}


def candidate_headings(n: int) -> np.ndarray:
    """n headings uniformly spaced in (-pi, pi], rad (read-only, cached per n)."""
    h = _HEADINGS.get(n) if type(n) is int else None
    if h is None:
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 3:
            raise InputError(f"candidates must be an integer >= 3, got {n!r}")
        h = -np.pi + 2.0 * np.pi * np.arange(1, n + 1) / n
        h.setflags(write=False)
        if type(n) is int and len(_HEADINGS) < 64:
            _HEADINGS[n] = h
    return h


# ----------------------------------------------------------------------------------------------
# Fast path
# ----------------------------------------------------------------------------------------------

def candidate_scores(state: PlannerState, family: str, headings, names=NAMES) -> dict[str, np.ndarray]:
    """Fast path: the criteria ``names`` (default all of "d", "cond", "e", "a") of ``family``
    for every heading, name -> (n,).

    O(K) precomputation (cached on the state) + O(1) vectorised work per candidate.
    """
    if family not in FAMILIES:
        raise InputError(f"unknown criterion family {family!r}")
    names = check_criterion_names(names)
    alpha = np.asarray(headings, dtype=float)
    cos_a, sin_a = np.cos(alpha), np.sin(alpha)
    r = state.step
    sx, sy = float(state.source[0]), float(state.source[1])
    dx = sx - (float(state.current[0]) + r * cos_a)          # d = s_hat - u_{K+1}
    dy = sy - (float(state.current[1]) + r * sin_a)
    rho2 = dx * dx + dy * dy

    if family == "identification":
        inv_rho = 1.0 / np.sqrt(rho2)
        jx, jy = dy * inv_rho, -dx * inv_rho                 # [sin m, -cos m], m = atan2(dy, dx)
        n = state.normal
        return information_criteria_2x2(n[0, 0] + jx * jx, n[0, 1] + jx * jy, n[1, 1] + jy * jy, names)

    q11, q12, q22 = state.motion.step_covariance_terms(cos_a, sin_a, state.step)

    if family == "uncertainty":
        parts = state.uncertainty
        inv_rho = 1.0 / np.sqrt(rho2)
        jx, jy = dy * inv_rho, -dx * inv_rho
        n, b, t, s = parts.normal, parts.b, parts.t, parts.s_last
        a11 = n[0, 0] + jx * jx
        a12 = n[0, 1] + jx * jy
        a22 = n[1, 1] + jy * jy
        tjx = t[0, 0] * jx + t[0, 1] * jy                    # T j
        tjy = t[1, 0] * jx + t[1, 1] * jy
        s11, s12, s22 = s[0, 0] + q11, s[0, 1] + q12, s[1, 1] + q22   # S_{K+1}
        w = (s11 * jx * jx + 2.0 * s12 * jx * jy + s22 * jy * jy
             + rho2 * state.bearing_std ** 2 + state.model_sigma ** 2)
        b11 = b[0, 0] + 2.0 * tjx * jx + w * jx * jx
        b12 = b[0, 1] + tjx * jy + jx * tjy + w * jx * jy
        b22 = b[1, 1] + 2.0 * tjy * jy + w * jy * jy
        # Cov = A^-1 B A^-1 = adj(A) B adj(A) / det(A)^2, adj(A) = [[p, q], [q, rr]]
        p, q, rr = a22, -a12, a11
        det = a11 * a22 - a12 * a12
        m11, m12 = p * b11 + q * b12, p * b12 + q * b22       # adj(A) B
        m21, m22 = q * b11 + rr * b12, q * b12 + rr * b22
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_det2 = 1.0 / (det * det)
        return covariance_criteria_2x2((m11 * p + m12 * q) * inv_det2, (m11 * q + m12 * rr) * inv_det2,
                                    (m21 * q + m22 * rr) * inv_det2, names)

    # posterior
    pj = _joint(state)
    gx, gy = -dy / rho2, dx / rho2                           # g = dm/ds
    e, dmat, sig = pj["e"], pj["d"], pj["sigma"]
    ssum = (e[0, 0] + q11) * gx * gx + 2.0 * (e[0, 1] + q12) * gx * gy + (e[1, 1] + q22) * gy * gy \
        + state.bearing_std ** 2
    cx = dmat[0, 0] * gx + dmat[0, 1] * gy                   # c = (P_ss - P_su) g
    cy = dmat[1, 0] * gx + dmat[1, 1] * gy
    inv_s = 1.0 / ssum
    return covariance_criteria_2x2(sig[0, 0] - cx * cx * inv_s, sig[0, 1] - cx * cy * inv_s,
                                sig[1, 1] - cy * cy * inv_s, names)


def _joint(state: PlannerState) -> dict[str, np.ndarray]:
    if state.joint_cov is None:
        raise InputError("the posterior family needs PlannerState.joint_cov (4x4 of u_K, s)")
    cache = state.__dict__.get("_joint_terms")
    if cache is None:
        p = state.joint_cov
        uu, us, su, ss = p[:2, :2], p[:2, 2:], p[2:, :2], p[2:, 2:]
        cache = {"e": uu - us - su + ss, "d": ss - su, "sigma": ss}
        state.__dict__["_joint_terms"] = cache            # cache only; the state stays immutable
    return cache


def _joint_floats(state: PlannerState) -> list[float]:
    """:func:`_joint`'s e (e00, e01, e11), d (d00, d01, d10, d11) and sigma (s00, s01, s11)
    as floats: the same operations on the same entries, so the same values bit for bit."""
    if state.joint_cov is None:
        raise InputError("the posterior family needs PlannerState.joint_cov (4x4 of u_K, s)")
    p = state.joint_cov.tolist()
    e = [[p[i][j] - p[i][2 + j] - p[2 + i][j] + p[2 + i][2 + j] for j in (0, 1)] for i in (0, 1)]
    d = [[p[2 + i][2 + j] - p[2 + i][j] for j in (0, 1)] for i in (0, 1)]
    return [e[0][0], e[0][1], e[1][1], d[0][0], d[0][1], d[1][0], d[1][1], p[2][2], p[2][3], p[3][3]]


# ----------------------------------------------------------------------------------------------
# Planning
# ----------------------------------------------------------------------------------------------

def _guard_setup(state: PlannerState, criterion: Criterion, guard: TrapGuard):
    """(criterion actually used, sigma_max, info dict)."""
    d = state.source - state.current
    rng = float(math.hypot(d[0], d[1]))
    cov = state.joint_cov[2:, 2:] if state.joint_cov is not None else state.uncertainty_covariance
    a, b, c = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
    if math.isfinite(a) and math.isfinite(b) and math.isfinite(c):
        half = 0.5 * (a - c)                          # criteria.eig2x2's largest eigenvalue, on floats
        sigma_max = math.sqrt(max(0.5 * (a + c) + math.sqrt(half * half + b * b), 0.0))
    else:
        sigma_max = math.inf
    # the spread of bearing lines only grows with more bearings, so for the warm-up test
    # the last 256 suffice when they already pass (O(1) instead of an O(K log K) sort)
    m = state.azimuths
    spread = angular_spread(m[-256:], checked=True)
    if m.shape[0] > 256 and spread < math.radians(guard.min_spread_deg):
        spread = angular_spread(m, checked=True)
    info = {"enabled": guard.enabled, "requested": criterion.key, "sigma_max": sigma_max,
            "spread_deg": math.degrees(spread), "range": rng, "warmup": None}
    used = criterion
    if criterion.family != "identification":
        reason = guard.in_warmup(state.n_bearings, spread, sigma_max, rng)
        if reason is not None:
            used = parse_criterion(guard.warmup_criterion)
            info["warmup"] = reason
    info["standoff"] = guard.standoff(sigma_max, state.step)
    return used, sigma_max, info


_REFINE_STEPS = np.arange(21.0)
REFINE_ROUNDS = 3
#: headings the local refinement scores beyond the grid (REFINE_ROUNDS grids of 21)
REFINE_SCORED = REFINE_ROUNDS * _REFINE_STEPS.size


def _refine_offsets(width: float) -> np.ndarray:
    """``np.linspace(-width, width, 21)`` bit for bit, without its overhead."""
    off = _REFINE_STEPS * (2.0 * width / 20.0) - width
    off[-1] = width
    return off


_REFINE_GRIDS: dict[int, tuple[np.ndarray, ...]] = {}


def _refine_grids(n: int) -> tuple[np.ndarray, ...]:
    """The offsets of the REFINE_ROUNDS refinement grids around the best of ``n``
    candidates: +-2 pi / n in 20 steps, then each round 10 times finer (cached per n)."""
    grids = _REFINE_GRIDS.get(n)
    if grids is None:
        width, out = 2.0 * np.pi / n, []
        for _ in range(REFINE_ROUNDS):
            out.append(_refine_offsets(width))
            out[-1].setflags(write=False)
            width /= 10.0
        grids = tuple(out)
        if len(_REFINE_GRIDS) < 64:
            _REFINE_GRIDS[n] = grids
    return grids


def orbit_heading(state: PlannerState) -> float:
    """The heading (rad, world) of the step that keeps the range to the estimate: the
    tie-break of a plan whose candidates all score alike (:func:`plan_heading`).

    A step r from range rho ends at range rho along ``los +- acos(r / (2 rho))`` (los: the
    azimuth of the estimate from ``state.current``); for rho < r / 2 none does and the
    line of sight (acos 1 = 0) changes the range least. Of the two, the one nearer
    ``state.heading`` (the robot keeps circling the way it goes), or without a heading the
    clockwise one, ``los - acos(...)`` (the rule's perpendicular side, ``m - pi/2``). At the
    estimate itself (rho = 0): ``state.heading``, else 0.
    """
    dx = float(state.source[0]) - float(state.current[0])
    dy = float(state.source[1]) - float(state.current[1])
    rho = math.hypot(dx, dy)
    if not rho > 0.0:
        return 0.0 if state.heading is None else wrap_angle(state.heading)
    los = math.atan2(dy, dx)
    off = math.acos(min(state.step / (2.0 * rho), 1.0))
    clockwise, counter = wrap_angle(los - off), wrap_angle(los + off)
    if state.heading is None:
        return clockwise
    h = state.heading
    return counter if abs(wrap_angle(counter - h)) < abs(wrap_angle(clockwise - h)) else clockwise


def _tie_index(state: PlannerState, headings: np.ndarray, ok: np.ndarray) -> int:
    """Index of the candidate among ``ok`` angularly nearest :func:`orbit_heading`."""
    gap = np.abs(wrap_angle(headings - orbit_heading(state)))
    return int(np.argmin(np.where(ok, gap, np.inf)))


def _choose(state, criterion, headings, guard, sigma_max, scorer, refine):
    """(heading, score, grid scores, allowed count, fallback, tie): the best candidate the
    guard allows (any, when it allows none: the fallback), refined; when they all score
    alike (criteria.scores_tied) the one nearest :func:`orbit_heading`, not refined (the
    grid's order, or rounding, would choose otherwise)."""
    if scorer is candidate_scores and _kernel is not None:
        return _choose_compiled(state, criterion, headings, guard, sigma_max, refine)
    names = (criterion.name,)
    scores = scorer(state, criterion.family, headings, names)[criterion.name]
    allowed = guard.feasible(headings, state.current, state.source, state.step, sigma_max)
    masked = np.where(allowed, scores, np.nan)
    ok = allowed & np.isfinite(scores)
    fallback = not np.any(ok)
    best = criterion.best_index(scores if fallback else masked)
    if fallback:
        ok = np.isfinite(scores)
    tie = scores_tied(scores[ok])
    if tie:
        best = _tie_index(state, headings, ok)
    heading, score = float(headings[best]), float(scores[best])
    if refine and not fallback and not tie:
        for offsets in _refine_grids(headings.size):
            fine = heading + offsets
            fs = scorer(state, criterion.family, fine, names)[criterion.name]
            ok = guard.feasible(fine, state.current, state.source, state.step, sigma_max) & np.isfinite(fs)
            if ok.any():
                j = criterion.best_index(np.where(ok, fs, np.nan))
                if criterion.better(float(fs[j]), score):
                    heading, score = float(fine[j]), float(fs[j])
    heading = wrap_angle(heading)
    return heading, score, scores, int(np.count_nonzero(allowed)), fallback, tie


# ----------------------------------------------------------------------------------------------
# The compiled one-step path: _choose for candidate_scores in one C pass per grid
# ----------------------------------------------------------------------------------------------

try:   # built by pip from graphs/_plankernel.c; without it the numpy path above plans alike
    from robustloc.graphs import _plankernel as _kernel
except ImportError:  # pragma: no cover - a source tree not installed with pip
    _kernel = None


def kernel_loaded() -> bool:
    """Whether the compiled kernel (graphs/_plankernel.c, built by pip) plans and solves the
    source (graphs/batch.py); without it the numpy paths give the same values, several
    times slower."""
    return _kernel is not None


_FAMILY_CODES = {family: i for i, family in enumerate(FAMILIES)}
_NAME_CODES = {name: i for i, name in enumerate(NAMES)}


def _kernel_terms(state: PlannerState, family: str) -> np.ndarray:
    """The per-state constants of :func:`candidate_scores` for ``family``, in the kernel's
    order (graphs/_plankernel.c); cached on the state."""
    key = "_kernel_terms_" + family
    cache = state.__dict__.get(key)
    if cache is not None:
        return cache
    var_r = (state.step * state.motion.along_rel_std) ** 2     # MotionNoise.step_covariance_terms'
    var_t = (state.step * state.motion.cross_rel_std) ** 2
    terms = [float(state.source[0]), float(state.source[1]), float(state.current[0]), float(state.current[1]),
             state.step, var_r, var_t]
    if family == "identification":
        n = state.normal
        terms += [n[0, 0], n[0, 1], n[1, 1]]
    elif family == "uncertainty":
        parts = state.uncertainty
        n, b, t, sl = parts.normal, parts.b, parts.t, parts.s_last
        terms += [n[0, 0], n[0, 1], n[1, 1], b[0, 0], b[0, 1], b[1, 1], t[0, 0], t[0, 1], t[1, 0], t[1, 1],
                  sl[0, 0], sl[0, 1], sl[1, 1], state.bearing_std ** 2, state.model_sigma ** 2]
    else:
        terms += _joint_floats(state) + [state.bearing_std ** 2]
    cache = np.array(terms, dtype=float)
    state.__dict__[key] = cache                     # cache only; the state stays immutable
    return cache


_GRID_TRIG: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _grid_trig(headings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of ``headings``; of a :func:`candidate_headings` grid, computed once."""
    if headings is not _HEADINGS.get(headings.size):
        return np.cos(headings), np.sin(headings)
    trig = _GRID_TRIG.get(headings.size)
    if trig is None:
        trig = _GRID_TRIG[headings.size] = (np.cos(headings), np.sin(headings))
    return trig


def _choose_compiled(state, criterion, headings, guard, sigma_max, refine):
    """:func:`_choose` with :func:`candidate_scores` as scorer, each grid scored, guarded
    and searched in one kernel call: the same heading, score and scores bit for bit."""
    family, name, maximise = _FAMILY_CODES[criterion.family], _NAME_CODES[criterion.name], criterion.maximise
    terms = _kernel_terms(state, criterion.family)
    gterms = np.array(guard.terms(state.current, state.source, state.step, sigma_max), dtype=float)
    cos_a, sin_a = _grid_trig(headings)
    scores = np.empty(headings.size)
    best_ok, best_any, n_allowed = _kernel.choose(cos_a, sin_a, scores, family, name, maximise, terms, gterms)
    fallback = best_ok < 0
    best = best_any if fallback else best_ok
    if best < 0:
        criterion.best_index(scores)                 # raises: no finite score
    # A tie (criteria.scores_tied over the candidates in play: the allowed finite ones, all
    # finite ones in a fallback) puts each of them within TIE_RELATIVE_SPREAD x their largest
    # |score|, itself at most |best| / (1 - TIE_RELATIVE_SPREAD), of the best: so count the
    # candidates within twice that of the best (usually the best alone, and then no tie), and
    # only when they can be all those in play test the tie exactly on the guard's mask, as
    # _choose does.
    tie = False
    b = float(scores[best])
    near = int(np.count_nonzero(np.abs(scores - b) <= 2.0 * TIE_RELATIVE_SPREAD * abs(b)))
    if near > 1:
        finite = np.isfinite(scores)
        n_finite = int(np.count_nonzero(finite))
        if near >= (n_finite if fallback else n_allowed - (scores.size - n_finite)):
            ok = finite if fallback else finite & guard.feasible(headings, state.current, state.source, state.step,
                                                                   sigma_max)
            tie = scores_tied(scores[ok])
            if tie:
                best = _tie_index(state, headings, ok)
    heading, score = float(headings[best]), float(scores[best])
    if refine and not fallback and not tie:
        fs = np.empty(_REFINE_STEPS.size)
        for offsets in _refine_grids(headings.size):
            fine = heading + offsets
            j, _, _ = _kernel.choose(np.cos(fine), np.sin(fine), fs, family, name, maximise, terms, gterms)
            if j >= 0 and criterion.better(fs[j], score):
                heading, score = float(fine[j]), float(fs[j])
    return wrap_angle(heading), score, scores, n_allowed, fallback, tie


def lookahead_scores(state: PlannerState, headings, horizon: int, names=NAMES) -> dict[str, np.ndarray]:
    """Posterior criteria after ``horizon`` more bearings along a straight leg (fast path).

    For candidate alpha the robot would take bearings at ``u_K + k r (cos a, sin a)``,
    k = 1..H, predicted at s_hat; with the poses along the leg taken as known (their
    odometry noise over H steps is small next to the bearing noise), the source
    covariance after them is ``Sigma_H = (Sigma^-1 + sum_k g_k g_k^T / sigma_m^2)^-1``
    (information form, g_k = azimuth_gradient(s_hat, u_k)). All candidates x H terms in
    one vectorised expression; O(H) per candidate. H = 1 scores one step ahead with
    known poses (the plain posterior family also carries the pose noise).
    """
    names = check_criterion_names(names)
    a = np.asarray(headings, dtype=float)
    k = np.arange(1, horizon + 1, dtype=float)
    px = state.current[0] + state.step * k[None, :] * np.cos(a)[:, None]
    py = state.current[1] + state.step * k[None, :] * np.sin(a)[:, None]
    dx, dy = state.source[0] - px, state.source[1] - py
    rho2 = dx * dx + dy * dy
    gx, gy = -dy / rho2, dx / rho2
    w = 1.0 / state.bearing_std**2
    i0 = np.linalg.inv(state.joint_cov[2:, 2:])
    ixx = i0[0, 0] + w * np.sum(gx * gx, axis=1)
    ixy = i0[0, 1] + w * np.sum(gx * gy, axis=1)
    iyy = i0[1, 1] + w * np.sum(gy * gy, axis=1)
    det = ixx * iyy - ixy * ixy
    return covariance_criteria_2x2(iyy / det, -ixy / det, ixx / det, names)


#: Julier's kappa = 3 - n for n = 2 (sigma_points_2d): the mean and mean +- sqrt(n + kappa) L e_i
#: (L L^T = cov), weights kappa / (n + kappa) and 1 / (2 (n + kappa))
SIGMA_KAPPA = 1.0
#: hypotheses the expected family scores each candidate under (the sigma points of sigma_points_2d)
EXPECTATION_HYPOTHESES = 5


def sigma_points_2d(mean, cov) -> tuple[np.ndarray, np.ndarray]:
    """Unscented sigma points (5, 2) and weights (5,) of a 2-D Gaussian (mean (2,), cov 2x2).

    ``L`` is the lower Cholesky factor of ``cov`` in closed form (a negative pivot, from a
    covariance that is PSD only to rounding, counts as 0); weights sum to 1.
    """
    m = np.asarray(mean, dtype=float)
    c = np.asarray(cov, dtype=float)
    l11 = math.sqrt(max(float(c[0, 0]), 0.0))
    l21 = float(c[1, 0]) / l11 if l11 > 0 else 0.0
    l22 = math.sqrt(max(float(c[1, 1]) - l21 * l21, 0.0))
    scale = math.sqrt(2.0 + SIGMA_KAPPA)
    cols = scale * np.array([[l11, l21], [0.0, l22]])         # rows: the columns L e_1, L e_2
    points = np.vstack([m, m + cols[0], m - cols[0], m + cols[1], m - cols[1]])
    outer = 1.0 / (2.0 * (2.0 + SIGMA_KAPPA))
    return points, np.array([SIGMA_KAPPA / (2.0 + SIGMA_KAPPA), outer, outer, outer, outer])


#: the farthest and nearest hypotheses of the expected family, in units of the estimated range:
#: inverse ranges of sigma points are clipped to [1 / (MAX_RANGE_FACTOR rho_hat), MAX_RANGE_FACTOR /
#: rho_hat] (a wide inverse-range spread otherwise puts a hypothesis on the robot itself, where
#: the past bearings' information 1/rho^2 is singular), and the past bearings' information at a
#: hypothesis has a prior of the farthest range, I / (MAX_RANGE_FACTOR rho_hat)^2
MAX_RANGE_FACTOR = 10.0


def _psd_part(m: np.ndarray) -> np.ndarray:
    """The positive semi-definite part of symmetric (..., 2, 2) matrices (negative eigenvalues -> 0)."""
    lam, vec = np.linalg.eigh(0.5 * (m + np.swapaxes(m, -1, -2)))
    return (vec * np.clip(lam, 0.0, None)[..., None, :]) @ np.swapaxes(vec, -1, -2)


def past_bearing_covariance(sources, positions, bearing_std: float, prior_range: float) -> np.ndarray:
    """(J, 2, 2) covariance of the source the past bearings from ``positions`` (K, 2) leave at
    each hypothesised source (J, 2), positions known: ``(sum_i g_i g_i^T / sigma_m^2 +
    I / prior_range^2)^-1``, g_i = azimuth_gradient(source, u_i) (the CRLB form)."""
    g = azimuth_gradient(np.asarray(sources, dtype=float)[:, None, :], positions[None, :, :])   # (J, K, 2)
    info = np.einsum("jka,jkb->jab", g, g) / bearing_std**2 + np.eye(2) / prior_range**2
    return np.linalg.inv(info)


def relative_polar_covariance(state: PlannerState) -> np.ndarray:
    """Covariance (2x2) of the robot-source relative position d = s - u_K in modified polar
    coordinates (bearing, rad; inverse range, 1/m), first order: ``C = E + U U^T`` (E of the
    joint, U U^T the paper's uncertainty of eq. 15 when J_x^T J_x is regular) through the
    Jacobian of (atan2(d_y, d_x), 1 / |d|). Cached on the state."""
    cache = state.__dict__.get("_relative_polar_covariance")
    if cache is not None:
        return cache
    if state.joint_cov is None:
        raise InputError("the expected family needs PlannerState.joint_cov (4x4 of u_K, s)")
    d0 = state.source - state.current
    rho = float(math.hypot(d0[0], d0[1]))
    cov = _joint(state)["e"]
    if np.all(np.isfinite(state.uncertainty_covariance)):
        cov = cov + state.uncertainty_covariance
    jac = np.array([[-d0[1] / rho**2, d0[0] / rho**2], [-d0[0] / rho**3, -d0[1] / rho**3]])   # d(beta, 1/rho)/dd
    cache = jac @ cov @ jac.T
    state.__dict__["_relative_polar_covariance"] = cache       # cache only; the state stays immutable
    return cache


def relative_range_std(state: PlannerState) -> float:
    """The relative range uncertainty std(rho) / rho of the source seen from u_K (first order:
    rho_hat times the std of the inverse range, :func:`relative_polar_covariance`)."""
    d0 = state.source - state.current
    return float(math.hypot(d0[0], d0[1])) * math.sqrt(max(float(relative_polar_covariance(state)[1, 1]), 0.0))


def expectation_hypotheses(state: PlannerState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The expected family's hypotheses: relative positions d_j (5, 2), weights (5,), and
    each one's prior joint covariance of (u_K, s) (5, 4, 4). Cached on the state.

    - Where the source may be: d = s - u_K with the covariance ``C = E + U U^T`` (E of the
      joint, U U^T the paper's uncertainty of eq. 15 when J_x^T J_x is regular: the two
      models' uncertainties together), taken to modified polar coordinates (bearing,
      inverse range; Aidala & Hammel 1983), where a bearings-only range uncertainty is
      near Gaussian; unscented sigma points there (:func:`sigma_points_2d`), inverse
      ranges clipped to [1 / (MAX_RANGE_FACTOR rho_hat), MAX_RANGE_FACTOR / rho_hat], mapped back.
    - What is known there: the joint covariance plus, on the source block, the PSD part of
      ``C_j - C_hat``, C_x = :func:`past_bearing_covariance` at x: a hypothesis at which the
      same past bearings would say less than at s_hat starts from that much less.
    """
    cache = state.__dict__.get("_expectation_hypotheses")
    if cache is not None:
        return cache
    d0 = state.source - state.current
    rho = float(math.hypot(d0[0], d0[1]))
    polar, weights = sigma_points_2d([math.atan2(d0[1], d0[0]), 1.0 / rho], relative_polar_covariance(state))
    inv_range = np.clip(polar[:, 1], 1.0 / (MAX_RANGE_FACTOR * rho), MAX_RANGE_FACTOR / rho)
    points = np.stack([np.cos(polar[:, 0]), np.sin(polar[:, 0])], axis=1) / inv_range[:, None]
    past = past_bearing_covariance(np.vstack([state.source, state.current + points]), state.positions,
                                   state.bearing_std, MAX_RANGE_FACTOR * rho)
    priors = np.array(np.broadcast_to(state.joint_cov, (points.shape[0], 4, 4)))
    priors[:, 2:, 2:] += _psd_part(past[1:] - past[0])
    cache = (points, weights, priors)
    state.__dict__["_expectation_hypotheses"] = cache          # cache only; the state stays immutable
    return cache


#: the adaptive family's horizon grows from the base horizon, while the relative range std
#: (:func:`relative_range_std`) is above ADAPTIVE_RANGE_STD[0], to the longest leg once it is
#: below ADAPTIVE_RANGE_STD[1], linearly in between
ADAPTIVE_RANGE_STD = (0.5, 0.2)
#: without a known mission end, the longest leg reaches ADAPTIVE_REACH x the estimated range
ADAPTIVE_REACH = 2.0


def adaptive_leg(state: PlannerState, steps_left: int | None, base: int) -> tuple[int, int, int]:
    """The adaptive family's leg: (scored bearings, block, steps of the leg).

    The leg is ``base`` steps while the range is unresolved and grows, as the relative
    range std falls through :data:`ADAPTIVE_RANGE_STD`, to the longest leg: the steps left
    in the mission (``steps_left``, this one included), or without a known end (None)
    enough to reach ADAPTIVE_REACH x the estimated range. A leg never runs past the
    mission's end. It is scored in at most ``base`` blocks (:func:`leg_scores`), so a plan
    costs what a leg of ``base`` bearings costs whatever its length.
    """
    d0 = state.source - state.current
    rho = float(math.hypot(d0[0], d0[1]))
    longest = math.ceil(ADAPTIVE_REACH * rho / state.step) if steps_left is None else int(steps_left)
    longest = max(1, min(longest, 1000 * base))
    hi, lo = ADAPTIVE_RANGE_STD
    grow = min(max((hi - relative_range_std(state)) / (hi - lo), 0.0), 1.0)
    steps = min(longest, max(base, round(base + grow * (longest - base))))
    block = -(-steps // base)
    return max(1, steps // block), block, steps


def expected_scores(state: PlannerState, headings, horizon: int, names=NAMES, block: int = 1) -> dict[str, np.ndarray]:
    """Posterior criteria after ``horizon`` bearings along a straight leg, *expected* over
    where the source may be (fast path of the expected family): :func:`leg_scores` over the
    hypotheses of :func:`expectation_hypotheses`.

    So a path is worth what it is worth on average over the source's hypotheses: a leg that
    is informative only if s_hat is exact (down the line of sight onto a wrong estimate,
    closing in on it) scores what it scores on the hypotheses beside and beyond it, where
    it tells little. ``block``: see :func:`leg_scores`.
    """
    return leg_scores(state, headings, horizon, *expectation_hypotheses(state), names, block=block)


def leg_scores(state: PlannerState, headings, horizon: int, points, weights, priors, names=NAMES,
               block: int = 1) -> dict[str, np.ndarray]:
    """Expected posterior criteria of straight legs under weighted hypotheses (vectorised).

    For candidate alpha and hypothesis j (relative position d_j = s - u_K, (J, 2); weight
    w_j, (J,); prior joint covariance P_j of (u_K, s), (J, 4, 4)), P is carried along the
    leg by an extended Kalman prediction, k = 1..H: ``P += blkdiag(Q(alpha), 0)`` (the
    odometry noise of the step), then the bearing from ``u_K + k r e_alpha`` with
    ``h = [-g, g]``, g = azimuth_gradient at ``d_j - k r e_alpha``: ``S = h P h^T +
    sigma_m^2 + tr(H E H E) / 2``, ``P -= (P h^T)(P h^T)^T / S`` (the robot-source
    correlation is carried in P). The last term of S is the variance of the azimuth's
    second-order term for d ~ N(., E), E = cov(s - u) from P, H the azimuth's Hessian in d
    (second-order filter; Bar-Shalom et al. 2001, §10.3): negligible while rho^2 >> tr E, it
    makes a bearing taken within the relative uncertainty of the source worth little, as it
    is to a Gaussian estimator. Score: ``sum_j w_j crit(P_ss^(j))``. All candidates x
    hypotheses in one expression per step; O(H J) per candidate.

    ``block`` > 1 scores a leg of ``horizon * block`` steps in ``horizon`` blocks: block k
    is ``block`` steps (odometry covariance ``block Q(alpha)``) ending at
    ``u_K + k block r e_alpha``, where ``block`` bearings are taken at once (variance
    ``sigma_m^2 / block``; the second-order term, an error of the common geometry, is not
    divided). So a long leg costs what ``horizon`` bearings cost; block = 1 is the
    bearing-by-bearing recursion.
    """
    names = check_criterion_names(names)
    if isinstance(block, bool) or not isinstance(block, int) or block < 1:
        raise InputError(f"block must be an integer >= 1, got {block!r}")
    a = np.asarray(headings, dtype=float).reshape(-1)
    points, weights, priors = (np.ascontiguousarray(x, dtype=float) for x in (points, weights, priors))
    floor = 1e-24 * max(float(np.sum((state.source - state.current) ** 2)), state.step ** 2)
    # a block's odometry: block x Q(alpha), Q's terms at the step length r sqrt(block)
    step, var_m, q_step = state.step, state.bearing_std ** 2, state.step
    if block > 1:
        step, var_m, q_step = block * step, var_m / block, state.step * math.sqrt(block)
    if _kernel is not None:      # the same recursion compiled (graphs/_plankernel.c), bit for bit
        terms = np.array([(q_step * state.motion.along_rel_std) ** 2, (q_step * state.motion.cross_rel_std) ** 2,
                          step, var_m, floor])
        cos_a, sin_a = np.cos(a), np.sin(a)
        out = {}
        for name in names:
            crit = np.empty((weights.size, a.size))         # the numpy path's (n, J) layout, transposed
            _kernel.leg(cos_a, sin_a, crit, _NAME_CODES[name], terms, points, weights, priors, horizon)
            out[name] = crit.T @ weights
        return out
    cos_a, sin_a = np.cos(a)[:, None], np.sin(a)[:, None]
    q11, q12, q22 = state.motion.step_covariance_terms(cos_a, sin_a, q_step)        # (n, 1)
    # P entry-major, (4, 4, n, J): every entry one contiguous array over candidates x hypotheses
    p = np.array(np.broadcast_to(priors.transpose(1, 2, 0)[:, :, None, :], (4, 4, a.size, points.shape[0])))
    px, py = points[None, :, 0], points[None, :, 1]
    for k in range(1, horizon + 1):
        p[0, 0] += q11
        p[0, 1] += q12
        p[1, 0] += q12
        p[1, 1] += q22
        dx = px - (k * step) * cos_a                                        # d_j - k r e_alpha (n, J)
        dy = py - (k * step) * sin_a
        inv_rho2 = 1.0 / np.maximum(dx * dx + dy * dy, floor)
        gx, gy = -dy * inv_rho2, dx * inv_rho2
        dd = p[:, 2:] - p[:, :2]                                            # P h^T = (P_.s - P_.u) g
        ph = dd[:, 0] * gx + dd[:, 1] * gy                                  # (4, n, J)
        e11, e12, e22 = dd[2, 0] - dd[0, 0], dd[2, 1] - dd[0, 1], dd[3, 1] - dd[1, 1]   # E = cov(s - u)
        h11 = 2.0 * dx * dy * inv_rho2 * inv_rho2                           # Hessian of the azimuth in d
        h12 = (dy * dy - dx * dx) * inv_rho2 * inv_rho2
        m11, m12 = h11 * e11 + h12 * e12, h11 * e12 + h12 * e22             # H E
        m21, m22 = h12 * e11 - h11 * e12, h12 * e12 - h11 * e22
        second = 0.5 * (m11 * m11 + 2.0 * m12 * m21 + m22 * m22)            # tr(H E H E) / 2
        ph /= np.sqrt((ph[2] - ph[0]) * gx + (ph[3] - ph[1]) * gy + var_m + second)   # / sqrt(S)
        p -= ph[:, None] * ph[None, :]
    crit = covariance_criteria_2x2(p[2, 2], p[2, 3], p[3, 3], names)
    return {name: crit[name] @ weights for name in names}


def scorer_for(base, horizon: int, lookahead):
    """The scorer for a plan: the one-step ``base`` or, for the posterior family with
    horizon > 1, the look-ahead one."""
    if horizon <= 1:
        return base

    def score(state, family, headings, names=NAMES):
        if family != "posterior":
            return base(state, family, headings, names)
        return lookahead(state, headings, horizon, names)

    return score


#: the longest horizon (bearings scored ahead) a plan takes
MAX_HORIZON = 1000


def plan_heading(state: PlannerState, criterion="uncertainty-d", candidates: int = 360, refine: bool = True,
                 guard: TrapGuard | None = None, horizon: int = 1, expectation: bool = False,
                 block: int = 1) -> PlanResult:
    """Choose the next heading alpha_{K+1} (rad, world) by the predicted criterion (fast path).

    ``criterion``: a Criterion or key like "uncertainty-d"; ``candidates``: grid size over
    (-pi, pi]; ``refine``: finer grids around the best candidate (never worse than the grid
    best); ``guard``: TrapGuard (TrapGuard.off() for the plain greedy rule; None: the policy's
    rule for the family, guard.default_guard: TrapGuard() for the uncertainty and posterior
    criteria, none for identification criteria or with ``expectation``);
    ``horizon``: for the posterior family, score the source covariance after that many
    steps along each candidate heading (:func:`lookahead_scores`); 1 = greedy one step;
    ``expectation``: with horizon > 1, score that leg by :func:`expected_scores` instead
    (odometry noise, robot-source correlation, expectation over the relative position);
    ``block``: with ``expectation``, each of the ``horizon`` scored bearings stands for
    ``block`` steps and bearings (:func:`leg_scores`; :func:`adaptive_leg` chooses both).
    """
    if block != 1:
        if not expectation:
            raise InputError("block > 1 needs expectation=True (graphs.planner.leg_scores)")
        ahead = partial(expected_scores, block=block)
    else:
        ahead = expected_scores if expectation else lookahead_scores
    return plan_with_scorer(state, criterion, candidates, refine, guard, scorer_for(candidate_scores, horizon, ahead),
                 horizon, expectation)


def plan_with_scorer(state, criterion, candidates, refine, guard, scorer, horizon: int = 1,
                     expectation: bool = False) -> PlanResult:
    """:func:`plan_heading` with ``scorer(state, family, headings, names) -> {name: (n,)}`` in
    place of the fast path (the tests' reference path plans through here); ``expectation``:
    the scorer is an expected one (only for ``guard=None``: no guard)."""
    if not isinstance(state, PlannerState):
        raise InputError("state must be a PlannerState")
    crit = parse_criterion(criterion)
    if crit.family == "posterior" and state.joint_cov is None:
        raise InputError("the posterior family needs PlannerState.joint_cov (4x4 of u_K, s)")
    if guard is None:
        guard = default_guard("expected" if expectation else crit.family)
    if not isinstance(guard, TrapGuard):
        raise InputError("guard must be a TrapGuard")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or not 1 <= horizon <= MAX_HORIZON:
        raise InputError(f"horizon must be an integer in 1..{MAX_HORIZON}, got {horizon!r}")
    headings = candidate_headings(candidates)
    used, sigma_max, info = _guard_setup(state, crit, guard)
    heading, score, scores, n_allowed, fallback, tie = _choose(state, used, headings, guard, sigma_max, scorer, refine)
    info.update({"used": used.key, "allowed": n_allowed, "fallback": fallback})
    return PlanResult(heading=heading, score=score, scores=scores, headings=headings, criterion=used, guard_info=info,
                      tie=tie)
