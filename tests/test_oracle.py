"""The offline oracle (sim/oracle.py): compare-only, and never beaten by more than noise on
the quantity it optimises (the known-position Fisher information at the truth)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robustloc.errors import ConfigError, InputError
from robustloc.graphs.policy import parse_rule
from robustloc.service.config import ServiceConfig
from robustloc.sim.compare import compare
from robustloc.sim.compare_run import CrlbAccumulator
from robustloc.sim.oracle import info_bound, oracle_heading
from robustloc.sim.strategies import family, parse_strategies


def test_the_service_and_the_config_api_refuse_the_oracle_in_one_line():
    with pytest.raises(InputError, match="true source") as exc:
        parse_rule("oracle-d")
    assert "\n" not in str(exc.value) and "compare" in str(exc.value)
    with pytest.raises(ConfigError, match="criterion: oracle-d plans with the true source"):
        ServiceConfig(criterion="Oracle-D")
    base = ServiceConfig()
    with pytest.raises(ConfigError, match="true source"):
        base.with_changes({"criterion": "oracle-d"}, runtime_only=True)
    assert base.criterion == "posterior-d"
    assert parse_strategies("identification-d,oracle-d") == ("identification-d", "oracle-d")
    assert family("oracle-d") == "oracle"


def test_info_bound_is_the_geometric_mean_of_the_crlb_semi_axes():
    assert info_bound(np.diag([4.0, 1.0 / 4.0])) == pytest.approx(1.0)
    assert info_bound(np.diag([100.0, 1.0])) == pytest.approx((0.1 * 1.0) ** 0.5)
    assert info_bound(np.array([[1.0, 1.0], [1.0, 1.0]])) == math.inf


FARFAR = """
name = "farfar"
source = [1e7, -1e7]
start = [-1e7, 1e7]
step = 0.001
"""


def test_info_bound_and_the_crlb_call_the_same_information_singular():
    """Bearings from a 3 cm path 2.8e7 m from the source sweep about 1e-9 rad: det J is then
    rounding (its sign too), so both bounds are inf, not a finite number of noise."""
    from robustloc.sim.compare_run import crlb_sqrt_trace

    src = np.array([1e7, -1e7])
    acc = CrlbAccumulator(src, math.radians(10) / math.sqrt(3))
    for k in range(30):
        acc.add(np.array([-1e7, 1e7]) + k * 1e-3 * np.array([0.6, 0.8]))
    assert crlb_sqrt_trace(acc.info) == math.inf
    assert info_bound(acc.info) == math.inf
    rounding = np.array([[1.0, 1.0], [1.0, 1.0 + 1e-14]])     # det 1e-14 > 0, but 12 digits below tr^2
    assert crlb_sqrt_trace(rounding) == math.inf and info_bound(rounding) == math.inf
    # a regular J keeps its value: the threshold is relative to tr(J)^2
    assert info_bound(1e-20 * np.diag([4.0, 0.25])) == pytest.approx(1e10)


def test_a_comparison_at_1e7_m_warns_of_nothing(tmp_path):
    """The oracle's info bound of such a path was a finite number in some runs and inf in
    others, and the median of their paired differences averaged +inf and -inf (numpy's
    RuntimeWarning on stderr, even with --quiet)."""
    import warnings

    (tmp_path / "farfar.toml").write_text(FARFAR)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        result = compare(str(tmp_path / "farfar.toml"), runs=6, steps=30, strategies="identification-d,oracle-final-d",
                         figures=False, out=tmp_path / "out")
    gap = result.summary["oracles"]["oracle-final-d"]["info_bound"]["identification-d"]["30"]
    assert gap["median_ratio"] == 1.0      # both inf in every run: no information either way


def test_the_oracle_plans_the_information_at_the_truth():
    """With one bearing from the start, the best straight leg of H bearings at the truth: a
    brute-force scan of the same objective (det J after the leg) agrees with the oracle."""
    src, cur, r, sigma = np.array([0.0, 1.0]), np.zeros(2), 0.01, math.radians(10) / math.sqrt(3)
    acc = CrlbAccumulator(src, sigma)
    acc.add(cur)
    dec = oracle_heading(acc.info, src, cur, step=r, bearing_std=sigma, initial_range=1.0, horizon=30,
                         candidates=360, refine=True)

    def det_after(alpha):
        a = CrlbAccumulator(src, sigma)
        a.info = acc.info + np.eye(2) / 10.0**2
        for k in range(1, 31):
            a.add(cur + k * r * np.array([math.cos(alpha), math.sin(alpha)]))
        return np.linalg.det(a.info)

    grid = np.linspace(-math.pi, math.pi, 7201)
    best = max(det_after(a) for a in grid)
    assert det_after(dec.heading) >= best * (1 - 1e-6)
    assert dec.mode == "oracle"


def test_no_rule_beats_the_oracle_by_more_than_noise(tmp_path):
    """Paired over 8 seeded runs of 50 steps, the final info bound det(J)^(-1/4) (what the
    oracles minimise): no rule's median ratio to an oracle's is significantly below 1 (its
    CI and the Holm-adjusted Wilcoxon test), and identification-d's is significantly above."""
    res = compare("paper-2016", runs=8, steps=50, strategies="identification-d,expected-d,oracle-d,oracle-final-d",
                  guard=False, candidates=72, out=tmp_path, figures=False, seed=3)
    oracles = res.summary["oracles"]
    assert set(oracles) == {"oracle-d", "oracle-final-d"}
    for oracle, gap in oracles.items():
        assert set(gap["info_bound"]) == {"identification-d", "expected-d"}
        for name, block in gap["info_bound"].items():
            assert block["50"]["verdict"] != "lower", (oracle, name, block["50"])
            assert block["50"]["median_ratio_ci"][1] >= 1.0, (oracle, name, block["50"])
        assert gap["info_bound"]["identification-d"]["50"]["verdict"] == "higher"
    md = (tmp_path / "summary.md").read_text()
    assert "Gap to the oracle (oracle-d)" in md and "than oracle-d: **holds**" in md
    assert "than oracle-final-d: **holds**" in md


def test_the_mission_horizon_oracle_bounds_the_adaptive_rule(tmp_path):
    """adaptive-d plans to the mission's end: paired over 8 seeded runs of 50 steps, its
    final info bound is significantly below oracle-d's (20-bearing legs bound only the
    20-bearing rules) and not significantly below oracle-final-d's (the oracle of its own
    horizon: CI upper end >= 1, verdict not "lower")."""
    res = compare("paper-2016", runs=8, steps=50, strategies="identification-d,adaptive-d,oracle-d,oracle-final-d",
                  guard=False, candidates=72, out=tmp_path, figures=False, seed=3)
    gaps = {oracle: gap["info_bound"]["adaptive-d"]["50"] for oracle, gap in res.summary["oracles"].items()}
    assert gaps["oracle-d"]["verdict"] == "lower", gaps
    assert gaps["oracle-final-d"]["verdict"] != "lower" and gaps["oracle-final-d"]["median_ratio_ci"][1] >= 1.0, gaps
