"""The paper's rule as published: O1 of the unscaled U of eq. 15, greedy, never guarded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robustloc.graphs.models import identification_row
from robustloc.graphs.planner import candidate_headings
from robustloc.graphs.policy import RULES, Knowledge, next_heading, parse_rule


def _paper_u_d(positions, azimuths, source) -> float:
    """O1 of U = J_x^+ N with the paper's rows n_k = [sin m_k, -cos m_k, -rho_k, 1] (eq. 15)."""
    k = len(azimuths)
    jx = identification_row(azimuths)
    rho = np.cos(azimuths) * (source[0] - positions[:, 0]) + np.sin(azimuths) * (source[1] - positions[:, 1])
    n = np.zeros((k, 4 * k))
    for i in range(k):
        n[i, 4 * i:4 * i + 4] = (jx[i, 0], jx[i, 1], -rho[i], 1.0)
    s = np.linalg.svd(np.linalg.pinv(jx) @ n, compute_uv=False)
    return math.sqrt(s[0] * s[1])


@pytest.mark.parametrize("seed", range(4))
def test_paper_rule_minimises_o1_of_the_unscaled_u(seed):
    rng = np.random.default_rng(seed)
    src = np.array([0.0, 1.0])
    pos = np.cumsum(rng.normal(0.0, 0.02, (12, 2)), axis=0)
    m = np.arctan2(src[1] - pos[:, 1], src[0] - pos[:, 0]) + rng.normal(0.0, 0.1, 12)
    est = src + rng.normal(0.0, 0.05, 2)
    know = Knowledge(positions=pos, azimuths=m, current=pos[-1], heading=0.0, source=est, joint_cov=None,
                     own_position=pos[-1], own_azimuth=float(m[-1]), first_azimuth=float(m[0]), step_index=11,
                     step=0.01)
    n = 180
    d = next_heading(know, parse_rule("paper-uncertainty-d", candidates=n, refine=False))
    scores = []
    for a in candidate_headings(n):
        u = np.vstack([pos, pos[-1] + 0.01 * np.array([math.cos(a), math.sin(a)])])
        mm = np.append(m, math.atan2(est[1] - u[-1, 1], est[0] - u[-1, 0]))
        scores.append(_paper_u_d(u, mm, est))
    best = int(np.argmin(scores))
    assert d.heading == pytest.approx(candidate_headings(n)[best], abs=1e-12)
    assert d.score == pytest.approx(scores[best], rel=1e-9)
    assert d.mode == "plan"          # never guarded: no warm-up even with 12 bearings


def test_paper_rule_is_a_rule_of_the_default_comparison():
    assert "paper-uncertainty-d" in RULES
    rule = parse_rule("Paper-Uncertainty-D", guard=True)
    assert rule.name == "paper-uncertainty-d" and rule.family == "paper" and rule.criterion.key == "uncertainty-d"
