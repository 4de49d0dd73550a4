"""The planner's slow reference paths: every candidate rebuilt from scratch (SVD, pinv,
explicit inverses). The tests (and benchmarks/planner.py) hold the fast paths of
:mod:`robustloc.graphs.planner` against these."""

from __future__ import annotations

import math

import numpy as np

from robustloc.errors import InputError
from robustloc.graphs.criteria import (
    FAMILIES,
    NAMES,
    check_criterion_names,
    parse_criterion,
    covariance_criteria,
    covariance_factor_criteria,
    singular_value_criteria,
    uncertainty_matrix,
)
from robustloc.graphs.guard import TrapGuard
from robustloc.graphs.models import azimuth, azimuth_gradient, identification_row
from robustloc.graphs.planner import (
    MAX_RANGE_FACTOR,
    SIGMA_KAPPA,
    PlannerState,
    PlanResult,
    candidate_headings,
    plan_with_scorer,
    scorer_for,
)


def reference_scores(state: PlannerState, family: str, headings, names=NAMES,
                     stacked: bool = False) -> dict[str, np.ndarray]:
    """Reference path: rebuild the full matrices per candidate (SVD, pinv, inverses). Slow.

    ``stacked``: the same matrices, one per candidate, their criteria taken in one call over
    the stack (the criteria functions take ``(..., n, p)``) instead of one call a candidate:
    the same values to rounding, several times faster (the tests that plan through it on
    hundreds of states); benchmarks/planner.py times the plain path."""
    if family not in FAMILIES:
        raise InputError(f"unknown criterion family {family!r}")
    names = check_criterion_names(names)
    alpha = np.asarray(headings, dtype=float).reshape(-1)
    if family == "posterior" and state.joint_cov is None:
        raise InputError("the posterior family needs PlannerState.joint_cov (4x4 of u_K, s)")
    matrices = []
    for a in alpha:
        u_next = state.current + state.step * np.array([math.cos(a), math.sin(a)])
        m_next = azimuth(state.source, u_next)
        if family == "identification":
            matrices.append(identification_row(np.append(state.azimuths, m_next)))
        elif family == "uncertainty":
            q_next = state.motion.step_covariance(a, state.step)
            qs = np.concatenate([state.step_covs, q_next[None]], axis=0)
            matrices.append(uncertainty_matrix(state.source, np.vstack([state.positions, u_next]),
                                               np.append(state.azimuths, m_next), state.motion,
                                               state.bearing_std, state.model_sigma, step_covs=qs))
        else:
            p_pred = state.joint_cov.copy()
            p_pred[:2, :2] += state.motion.step_covariance(a, state.step)
            g = azimuth_gradient(state.source, u_next)
            h = np.concatenate([-g, g])[None, :]
            info = np.linalg.inv(p_pred) + h.T @ h / state.bearing_std ** 2
            matrices.append(np.linalg.inv(info)[2:, 2:])
    criteria = {"identification": singular_value_criteria, "uncertainty": covariance_factor_criteria,
                "posterior": covariance_criteria}[family]
    if not matrices:
        return {n: np.empty(0) for n in names}
    if stacked:
        crit = criteria(np.stack(matrices))
        return {n: np.asarray(crit[n], dtype=float).reshape(alpha.shape) for n in names}
    out = {name: np.empty(alpha.shape) for name in ("d", "cond", "e", "a")}
    for i, matrix in enumerate(matrices):
        crit = criteria(matrix)
        for name in out:
            out[name][i] = crit[name]
    return {n: out[n] for n in names}


def lookahead_scores_reference(state: PlannerState, headings, horizon: int, names=NAMES) -> dict[str, np.ndarray]:
    """:func:`lookahead_scores` rebuilt per candidate with explicit sums and inverses (tests)."""
    out: dict[str, list] = {n: [] for n in ("d", "cond", "e", "a")}
    info0 = np.linalg.inv(state.joint_cov[2:, 2:])
    for alpha in np.asarray(headings, dtype=float):
        info = info0.copy()
        for k in range(1, horizon + 1):
            u = state.current + k * state.step * np.array([math.cos(alpha), math.sin(alpha)])
            g = azimuth_gradient(state.source, u)
            info += np.outer(g, g) / state.bearing_std**2
        for name, v in covariance_criteria(np.linalg.inv(info)).items():
            out[name].append(float(v))
    return {n: np.array(out[n]) for n in names}


def expectation_hypotheses_reference(state: PlannerState):
    """:func:`expectation_hypotheses` spelled out: U U^T from the explicit U, the polar
    Jacobian and sigma points with ``np.linalg.cholesky``, the past bearings' information
    summed bearing by bearing, the PSD part by ``np.linalg.eigh`` (tests)."""
    p = state.joint_cov
    cov = p[:2, :2] - p[:2, 2:] - p[2:, :2] + p[2:, 2:]
    umat = uncertainty_matrix(state.source, state.positions, state.azimuths, state.motion, state.bearing_std,
                              state.model_sigma, step_covs=state.step_covs)
    cov = cov + umat @ umat.T
    d0 = state.source - state.current
    rho = float(np.linalg.norm(d0))
    jac = np.vstack([azimuth_gradient(d0, np.zeros(2)), -d0 / rho**3])      # d(bearing, 1/range) / dd
    chol = np.linalg.cholesky(jac @ cov @ jac.T)
    mean = np.array([math.atan2(d0[1], d0[0]), 1.0 / rho])
    c = math.sqrt(2.0 + SIGMA_KAPPA)
    polar = [mean, mean + c * chol[:, 0], mean - c * chol[:, 0], mean + c * chol[:, 1], mean - c * chol[:, 1]]
    weights = [SIGMA_KAPPA / (2.0 + SIGMA_KAPPA)] + [1.0 / (2.0 * (2.0 + SIGMA_KAPPA))] * 4
    r_max = MAX_RANGE_FACTOR * rho
    points = [np.array([math.cos(b), math.sin(b)]) / min(max(i, 1.0 / r_max), MAX_RANGE_FACTOR / rho) for b, i in polar]

    def past(src):
        info = np.eye(2) / r_max**2
        for u in state.positions:
            g = azimuth_gradient(src, u)
            info = info + np.outer(g, g) / state.bearing_std**2
        return np.linalg.inv(info)

    at_estimate = past(state.source)
    priors = []
    for d_j in points:
        lam, vec = np.linalg.eigh(past(state.current + d_j) - at_estimate)
        prior = p.copy()
        prior[2:, 2:] += vec @ np.diag(np.clip(lam, 0.0, None)) @ vec.T
        priors.append(prior)
    return points, weights, priors


def expected_scores_reference(state: PlannerState, headings, horizon: int, names=NAMES,
                              block: int = 1) -> dict[str, np.ndarray]:
    """:func:`expected_scores` rebuilt in batch form for every candidate and hypothesis: the
    information matrix of (u_K, s, u_{K+1}, ..., u_{K+H}) -- the hypothesis' prior inverted,
    H odometry factors ``u_{K+k} - u_{K+k-1} ~ N(r e_alpha, Q(alpha))`` and H bearing
    factors linearised at the hypothesised relative positions, each with its variance
    sigma_m^2 + tr(H E H E) / 2 at the E of the information so far -- inverted whole (tests).
    ``block``: each factor pair is a block of that many steps (odometry ``N(b r e_alpha, b Q)``,
    the sum of b steps) and bearings at its end (variance ``sigma_m^2 / b + tr(H E H E) / 2``,
    the mean of b bearings sharing one geometry). Needs motion noise with both bounds > 0.
    The matrices of all candidates x hypotheses are held as one stack (axes 0 and 1), each
    factor added to and each inverse taken of every matrix of the stack at once."""
    points, weights, priors = expectation_hypotheses_reference(state)
    alpha = np.asarray(headings, dtype=float).reshape(-1)
    n = 4 + 2 * horizon

    def pose(k):                      # columns of u_{K+k} in the batch state
        return slice(0, 2) if k == 0 else slice(4 + 2 * (k - 1), 4 + 2 * k)

    e_a = np.stack([np.cos(alpha), np.sin(alpha)], axis=-1)                       # (A, 2)
    q_inv = np.linalg.inv(block * state.motion.step_covariance(alpha, state.step))  # (A, 2, 2)
    info = np.zeros((alpha.size, len(points), n, n))
    info[:, :, :4, :4] = np.linalg.inv(np.array(priors))
    for k in range(1, horizon + 1):
        before, now = pose(k - 1), pose(k)
        for rows, cols, sign in ((before, before, 1.0), (now, now, 1.0), (before, now, -1.0), (now, before, -1.0)):
            info[:, :, rows, cols] += sign * q_inv[:, None]     # a^T Q^-1 a, a = [-I at u_{K+k-1}, I at u_{K+k}]
        d = np.array(points)[None, :, :] - k * block * state.step * e_a[:, None, :]    # (A, J, 2)
        g = azimuth_gradient(d, np.zeros(2))
        h = np.zeros(info.shape[:3])
        h[..., now] = -g
        h[..., 2:4] = g
        # second-order term: E = cov(s - u_{K+k}) of the factors so far, H the Hessian
        m = 4 + 2 * k                 # the variables so far (the later ones are unconstrained)
        t = np.zeros((2, m))
        t[:, 2:4] = np.eye(2)
        t[:, now] = -np.eye(2)
        rel = t @ np.linalg.solve(info[:, :, :m, :m], np.broadcast_to(t.T, info.shape[:2] + t.T.shape))
        rho2 = np.sum(d * d, axis=-1)
        off = d[..., 1] ** 2 - d[..., 0] ** 2
        hess = np.stack([np.stack([2 * d[..., 0] * d[..., 1], off], -1),
                         np.stack([off, -2 * d[..., 0] * d[..., 1]], -1)], -2) / (rho2**2)[..., None, None]
        prod = hess @ rel
        var = state.bearing_std**2 / block + 0.5 * np.trace(prod @ prod, axis1=-2, axis2=-1)
        info += h[..., :, None] * h[..., None, :] / var[..., None, None]
    crit = covariance_criteria(np.linalg.inv(info)[:, :, 2:4, 2:4])
    out = {}
    for name in names:
        total = np.zeros(alpha.size)
        for j, w_j in enumerate(weights):
            total = total + w_j * crit[name][:, j]
        out[name] = total
    return out


def plan_heading_reference(state: PlannerState, criterion="uncertainty-d", candidates: int = 360,
                           refine: bool = False, guard: TrapGuard | None = None, horizon: int = 1,
                           expectation: bool = False, stacked: bool = False, grid_scores=None) -> PlanResult:
    """Same as :func:`plan_heading` but scored by :func:`reference_scores` (slow, for tests).

    ``stacked``: :func:`reference_scores`' stacked criteria (the same values to rounding);
    ``grid_scores``: the reference's scores ({name: (candidates,)}) of the candidate grid in
    the criterion's family, already computed, for several criteria planned on one state
    (other grids and families are scored afresh)."""
    ahead = expected_scores_reference if expectation else lookahead_scores_reference

    def base(st, family, headings, names=NAMES):
        return reference_scores(st, family, headings, names, stacked=stacked)

    scorer = scorer_for(base, horizon, ahead)
    if grid_scores is not None:
        grid, fresh, family_of = candidate_headings(candidates), scorer, parse_criterion(criterion).family

        def scorer(st, family, headings, names=NAMES):
            if st is state and family == family_of and np.array_equal(headings, grid):
                return {n: grid_scores[n] for n in names}
            return fresh(st, family, headings, names)

    return plan_with_scorer(state, criterion, candidates, refine, guard, scorer, horizon, expectation)
