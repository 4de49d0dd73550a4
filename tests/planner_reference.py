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
    plan_with_scorer,
    scorer_for,
)


def reference_scores(state: PlannerState, family: str, headings, names=NAMES) -> dict[str, np.ndarray]:
    """Reference path: rebuild the full matrices per candidate (SVD, pinv, inverses). Slow."""
    if family not in FAMILIES:
        raise InputError(f"unknown criterion family {family!r}")
    names = check_criterion_names(names)
    alpha = np.asarray(headings, dtype=float).reshape(-1)
    out = {name: np.empty(alpha.shape) for name in ("d", "cond", "e", "a")}
    for i, a in enumerate(alpha):
        u_next = state.current + state.step * np.array([math.cos(a), math.sin(a)])
        m_next = azimuth(state.source, u_next)
        if family == "identification":
            jx = identification_row(np.append(state.azimuths, m_next))
            crit = singular_value_criteria(jx)
        elif family == "uncertainty":
            q_next = state.motion.step_covariance(a, state.step)
            qs = np.concatenate([state.step_covs, q_next[None]], axis=0)
            umat = uncertainty_matrix(state.source, np.vstack([state.positions, u_next]),
                                      np.append(state.azimuths, m_next), state.motion,
                                      state.bearing_std, state.model_sigma, step_covs=qs)
            crit = covariance_factor_criteria(umat)
        else:
            if state.joint_cov is None:
                raise InputError("the posterior family needs PlannerState.joint_cov (4x4 of u_K, s)")
            p_pred = state.joint_cov.copy()
            p_pred[:2, :2] += state.motion.step_covariance(a, state.step)
            g = azimuth_gradient(state.source, u_next)
            h = np.concatenate([-g, g])[None, :]
            info = np.linalg.inv(p_pred) + h.T @ h / state.bearing_std ** 2
            crit = covariance_criteria(np.linalg.inv(info)[2:, 2:])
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
    """:func:`expected_scores` rebuilt per candidate and hypothesis in batch form: the
    information matrix of (u_K, s, u_{K+1}, ..., u_{K+H}) -- the hypothesis' prior inverted,
    H odometry factors ``u_{K+k} - u_{K+k-1} ~ N(r e_alpha, Q(alpha))`` and H bearing
    factors linearised at the hypothesised relative positions, each with its variance
    sigma_m^2 + tr(H E H E) / 2 at the E of the information so far -- inverted whole (tests).
    ``block``: each factor pair is a block of that many steps (odometry ``N(b r e_alpha, b Q)``,
    the sum of b steps) and bearings at its end (variance ``sigma_m^2 / b + tr(H E H E) / 2``,
    the mean of b bearings sharing one geometry). Needs motion noise with both bounds > 0."""
    points, weights, priors = expectation_hypotheses_reference(state)
    n = 4 + 2 * horizon

    def pose(k):                      # columns of u_{K+k} in the batch state
        return slice(0, 2) if k == 0 else slice(4 + 2 * (k - 1), 4 + 2 * k)

    out: dict[str, list] = {name: [] for name in ("d", "cond", "e", "a")}
    for alpha in np.asarray(headings, dtype=float):
        e_a = np.array([math.cos(alpha), math.sin(alpha)])
        q_inv = np.linalg.inv(block * state.motion.step_covariance(alpha, state.step))
        total = {name: 0.0 for name in out}
        for d_j, w_j, prior in zip(points, weights, priors):
            info = np.zeros((n, n))
            info[:4, :4] = np.linalg.inv(prior)
            for k in range(1, horizon + 1):
                a = np.zeros((2, n))
                a[:, pose(k - 1)] = -np.eye(2)
                a[:, pose(k)] = np.eye(2)
                info += a.T @ q_inv @ a
                d = d_j - k * block * state.step * e_a
                g = azimuth_gradient(d, np.zeros(2))
                h = np.zeros(n)
                h[pose(k)] = -g
                h[2:4] = g
                # second-order term: E = cov(s - u_{K+k}) of the factors so far, H the Hessian
                m = 4 + 2 * k                 # the variables so far (the later ones are unconstrained)
                t = np.zeros((2, m))
                t[:, 2:4] = np.eye(2)
                t[:, pose(k)] = -np.eye(2)
                rel = t @ np.linalg.inv(info[:m, :m]) @ t.T
                rho2 = float(d @ d)
                hess = np.array([[2 * d[0] * d[1], d[1] ** 2 - d[0] ** 2],
                                 [d[1] ** 2 - d[0] ** 2, -2 * d[0] * d[1]]]) / rho2**2
                var = state.bearing_std**2 / block + 0.5 * np.trace(hess @ rel @ hess @ rel)
                info += np.outer(h, h) / var
            for name, v in covariance_criteria(np.linalg.inv(info)[2:4, 2:4]).items():
                total[name] += w_j * float(v)
        for name, value in total.items():
            out[name].append(value)
    return {name: np.array(out[name]) for name in names}


def plan_heading_reference(state: PlannerState, criterion="uncertainty-d", candidates: int = 360,
                           refine: bool = False, guard: TrapGuard | None = None, horizon: int = 1,
                           expectation: bool = False) -> PlanResult:
    """Same as :func:`plan_heading` but scored by :func:`reference_scores` (slow, for tests)."""
    ahead = expected_scores_reference if expectation else lookahead_scores_reference
    return plan_with_scorer(state, criterion, candidates, refine, guard,
                 scorer_for(reference_scores, horizon, ahead), horizon, expectation)
