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
from robustloc.graphs.planner import PlannerState, PlanResult, plan_with_scorer, scorer_for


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


def plan_heading_reference(state: PlannerState, criterion="uncertainty-d", candidates: int = 360,
                           refine: bool = False, guard: TrapGuard | None = None, horizon: int = 1) -> PlanResult:
    """Same as :func:`plan_heading` but scored by :func:`reference_scores` (slow, for tests)."""
    return plan_with_scorer(state, criterion, candidates, refine, guard,
                 scorer_for(reference_scores, horizon, lookahead_scores_reference), horizon)
