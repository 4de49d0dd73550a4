"""The offline oracle: a rule that knows the true source (compare-only).

Two oracles, each receding (one step is taken, then it plans again) over straight legs:

- ``oracle-d`` scores the same horizon as the look-ahead rules (LOOKAHEAD_HORIZON bearings):
  the look-ahead's planner with the truth in place of the estimate, so its gap to a rule is
  what knowing x* is worth to that planner;
- ``oracle-final-d`` scores the steps left to the end of the run (at step k of N, the
  N - k + 1 bearings still to come), so every plan aims at the information at the step the
  comparison evaluates.

Both plan with the *information at the truth*: the Fisher information of the
bearings taken so far, evaluated at the true source x* and the true robot positions, plus
that of the candidate leg from the true current position,

    J(alpha) = sum_{past k} g_k g_k^T / sigma_m^2 + sum_{j=1..H} g_j(alpha) g_j(alpha)^T / sigma_m^2,

g = azimuth_gradient(x*, u) (DESIGN §4), and it chooses the heading that maximises det J
(D-optimality of the Cramér-Rao bound J^-1: the same criterion, "posterior-d", that the
look-ahead rules apply to their estimated covariance over LOOKAHEAD_HORIZON bearings). The planner is the look-ahead's own
fast path (:func:`robustloc.graphs.planner.lookahead_scores` through ``plan_heading``) on a
:class:`~robustloc.graphs.planner.PlannerState` built from the truth instead of the estimate;
the past information J_K enters as the covariance ``(J_K + I / (10 rho_0)^2)^-1``, the
weak prior making a one-bearing J invertible (the prior of
:func:`robustloc.graphs.planner.past_bearing_covariance`).

What it bounds: the *known-position* Fisher information of the driven path, ``det J`` after
the last bearing (runs.csv ``info_bound`` = det(J)^(-1/4), m; ``crlb`` = sqrt(tr J^-1)).
Straight legs replanned every step are not a global optimum over all paths, so "no rule
beats it" is a measured claim (``tests/test_oracle.py``), not a theorem, and neither is a
bound on the estimator's error. A bearing's known-position information grows as 1 / rho^2,
so over a long enough horizon the optimum drives onto the source: ``oracle-final-d`` does,
and shows how far a rule is from a robot that goes where the source is (its estimate then
limited by the odometry, not by the bearings).

The oracle needs the truth, so the service, the demo and the config API refuse its name
(``graphs.policy.canonical_rule_name``); only ``robustloc compare`` runs it.
"""

from __future__ import annotations

import math

import numpy as np

from robustloc.graphs.guard import TrapGuard
from robustloc.graphs.planner import PlannerState, plan_heading
from robustloc.graphs.policy import COMPARE_ONLY_RULES, LOOKAHEAD_HORIZON, Decision

#: the oracle strategies (compare-only), by name
ORACLES: tuple[str, ...] = COMPARE_ONLY_RULES
#: oracle -> horizon: "lookahead" (LOOKAHEAD_HORIZON bearings) or "final" (the steps left in the run)
ORACLE_HORIZONS = {"oracle-d": "lookahead", "oracle-final-d": "final"}
#: the weak prior of the oracle's information, in units of the initial range (as the expected
#: family's MAX_RANGE_FACTOR prior)
PRIOR_RANGE_FACTOR = 10.0


def is_oracle(name: str) -> bool:
    return name in ORACLES


def oracle_horizon(name: str, steps_left: int) -> int:
    """Bearings of the leg ``name`` scores when ``steps_left`` steps (this one included) remain."""
    return LOOKAHEAD_HORIZON if ORACLE_HORIZONS[name] == "lookahead" else max(1, int(steps_left))


#: a 2x2 information matrix J is singular to working precision when det(J) <= this x tr(J)^2:
#: det is the difference of two products of size up to tr^2 / 4, so below that it is rounding
#: (bearings from a path whose sweep, seen from the source, is under about 1e-6 rad)
SINGULAR_DET = 1e-12


def information_det(info) -> float:
    """det(J) of a 2x2 information matrix J; 0.0 when J is singular to working precision
    (det <= SINGULAR_DET tr(J)^2, or not finite): the one test of :func:`info_bound` and
    ``compare_run.crlb_sqrt_trace``."""
    j = np.asarray(info, dtype=float)
    det = float(j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0])
    tr = float(j[0, 0] + j[1, 1])
    return det if math.isfinite(det) and tr > 0 and det > SINGULAR_DET * tr * tr else 0.0


def info_bound(info) -> float:
    """det(J)^(-1/4), m, of a 2x2 information matrix J (the geometric mean of the CRLB's
    semi-axes: what D-optimality minimises); inf when J is singular to working precision
    (:func:`information_det`)."""
    det = information_det(info)
    return det ** -0.25 if det > 0 else math.inf


def oracle_heading(info, source, current, *, step: float, bearing_std: float, initial_range: float,
                   horizon: int = LOOKAHEAD_HORIZON, candidates: int = 360, refine: bool = True) -> Decision:
    """The oracle's next heading, rad (world).

    ``info``: J (2x2) of the bearings taken so far at the truth (CrlbAccumulator.info);
    ``source``: x*; ``current``: the true robot position; ``step``, m; ``bearing_std``, rad;
    ``initial_range``: m (scale of the weak prior); ``horizon``: bearings of the candidate leg
    (the comparison passes the steps left in the run)."""
    src = np.asarray(source, dtype=float)
    cur = np.asarray(current, dtype=float)
    prior = PRIOR_RANGE_FACTOR * float(initial_range)
    cov = np.linalg.inv(np.asarray(info, dtype=float) + np.eye(2) / prior**2)   # (J + I / prior^2)^-1
    joint = np.zeros((4, 4))
    joint[2:, 2:] = 0.5 * (cov + cov.T)
    d = src - cur
    state = PlannerState(cur[None, :], np.array([math.atan2(d[1], d[0])]), src, cur, step,
                         bearing_std=bearing_std, joint_cov=joint)
    res = plan_heading(state, "posterior-d", candidates=candidates, refine=refine, guard=TrapGuard.off(),
                       horizon=max(1, int(horizon)))
    return Decision(float(res.heading), float(res.score), res.criterion.key, "oracle")


__all__ = ["ORACLES", "ORACLE_HORIZONS", "SINGULAR_DET", "info_bound", "information_det", "is_oracle", "oracle_heading",
           "oracle_horizon"]
