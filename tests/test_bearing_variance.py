"""The bearings' global test (graphs.variance) and ``covariance_scale``: the chi-square
tails against exact forms; the test's verdicts and the scaled covariance over many seeded
missions of the graph estimator (its NEES consistent with "residual" when the bearings are
twice as noisy as told, and the covariance the model's when they are not); the setting
refused with one line wherever it is given; the comparison's decisions unchanged by it."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from robustloc.errors import ConfigError, InputError
from robustloc.graphs.estimator import make_estimator
from robustloc.graphs.records import EstimatorConfig
from robustloc.graphs.variance import FIT_DOF, VARIANCE_TEST_ALPHA, bearing_variance_test, chi2_quantile, chi2_tails
from robustloc.service.config import ServiceConfig, load_config
from robustloc.sim.compare import compare
from robustloc.sim.stats import clopper_pearson, nees_test

SOURCE = np.array([0.0, 1.0])
TOLD = 0.05            # rad: the bearing std the estimator is told
STEPS = 60
STEP = 0.05            # m, along +x: the source 1 m off the line


def _even_dof_upper_tail(x: float, dof: int) -> float:
    """P(X > x), X ~ chi^2(dof) with dof even: the Poisson sum sum_{i < dof/2} e^-l l^i / i!,
    l = x / 2, its terms in logs (the reference the continued fraction and series must meet)."""
    lam = x / 2
    logs = [-lam + i * math.log(lam) - math.lgamma(i + 1) for i in range(dof // 2)]
    top = max(logs)
    return math.exp(top) * math.fsum(math.exp(v - top) for v in logs)


@pytest.mark.parametrize("dof", [2, 4, 10, 118, 3000])
def test_chi2_tails_are_the_exact_even_dof_sum(dof):
    for x in (0.1 * dof, 0.5 * dof, dof, 1.5 * dof, 3.0 * dof + 10):
        lower, upper = chi2_tails(x, dof)
        assert upper == pytest.approx(_even_dof_upper_tail(x, dof), rel=1e-9, abs=1e-300)
        assert lower + upper == pytest.approx(1.0, abs=1e-12)


def test_chi2_tails_and_quantiles_hand_computed():
    # dof 2: P(X > x) = exp(-x/2); dof 4: exp(-x/2) (1 + x/2)
    for x in (0.1, 1.0, 5.991464547107979, 30.0):
        assert chi2_tails(x, 2)[1] == pytest.approx(math.exp(-x / 2), rel=1e-12)
        assert chi2_tails(x, 4)[1] == pytest.approx(math.exp(-x / 2) * (1 + x / 2), rel=1e-12)
    assert chi2_quantile(0.95, 2) == pytest.approx(-2 * math.log(0.05), rel=1e-12)       # 5.9915
    assert chi2_quantile(0.975, 16) == pytest.approx(28.845350723404742, rel=1e-9)   # tables: 28.845
    assert chi2_quantile(0.025, 400) == pytest.approx(346.48, abs=0.01)              # tables: 346.482
    assert chi2_quantile(0.95, 1) == pytest.approx(1.959963984540054**2, rel=1e-12)  # the normal's 97.5 % squared
    assert chi2_quantile(0.95, 3) == pytest.approx(7.814727903251178, rel=1e-9)      # tables: 7.815
    # far in either tail, the quantile's tail is the one asked for, to its relative precision
    for q, dof in ((1e-12, 4), (1 - 1e-12, 4), (1e-6, 1), (1 - 1e-9, 3000)):
        lower, upper = chi2_tails(chi2_quantile(q, dof), dof)
        assert (lower if q < 0.5 else upper) == pytest.approx(min(q, 1 - q), rel=1e-6)
    for bad in (0.0, 1.0, -0.5, math.nan):
        with pytest.raises(ValueError, match="q must be in"):
            chi2_quantile(bad, 4)
    with pytest.raises(ValueError, match="dof must be"):
        chi2_quantile(0.5, 0)


def test_chi2_tails_for_odd_dof_and_small_tails():
    for x in (0.01, 0.5, 3.0, 20.0):   # chi^2(1): P(X > x) = erfc(sqrt(x / 2))
        assert chi2_tails(x, 1)[1] == pytest.approx(math.erfc(math.sqrt(x / 2)), rel=1e-10)
    # a tiny lower tail keeps its relative precision: chi^2(3) P(X <= x) ~ x^1.5 / (1.5 * 2^1.5 * Gamma(1.5))
    x = 1e-6
    assert chi2_tails(x, 3)[0] == pytest.approx(x**1.5 / (1.5 * 2**1.5 * math.gamma(1.5)), rel=1e-5)
    assert chi2_tails(0.0, 5) == (0.0, 1.0) and chi2_tails(math.inf, 5) == (1.0, 0.0)
    with pytest.raises(ValueError):
        chi2_tails(1.0, 0)


def test_the_test_needs_a_degree_of_freedom_and_never_shrinks_the_covariance():
    assert bearing_variance_test(5.0, FIT_DOF) is None
    low = bearing_variance_test(0.1, 40)        # far below 38: less noisy than told
    assert low.verdict == "less noisy than told" and low.covariance_factor == 1.0
    high = bearing_variance_test(4.0 * 38, 40)
    assert high.verdict == "noisier than told" and high.covariance_factor == pytest.approx(4.0)
    edge = bearing_variance_test(1.2 * 38, 40)  # above 1, not significant: the model's
    assert edge.verdict == "consistent" and edge.covariance_factor == 1.0


def _mission(seed: int, scale: float, covariance_scale: str):
    """One straight mission of the graph estimator, bearings Gaussian with ``scale`` x the told
    std, odometry exact; (final error (2,), published covariance, the variance test)."""
    rng = np.random.default_rng(seed)
    est = make_estimator("graph", EstimatorConfig(bearing_std=TOLD, covariance_scale=covariance_scale))
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    pos = np.zeros(2)
    snap = None
    for _ in range(STEPS):
        est.add_odometry(1, (STEP, 0.0), 0.0)
        pos = pos + (STEP, 0.0)
        truth = math.atan2(SOURCE[1] - pos[1], SOURCE[0] - pos[0])
        est.add_bearing(1, math.remainder(truth + scale * TOLD * rng.standard_normal(), 2 * math.pi))
        snap = est.update()
    assert snap.observable
    return snap.source - SOURCE, snap.source_cov, est.variance_test


def _nees(err, cov) -> float:
    return float(err @ np.linalg.solve(cov, err))


RUNS = 40


@pytest.fixture(scope="module")
def missions():
    """(scale, covariance_scale) -> the RUNS missions' results, seeds 0..RUNS-1."""
    return {(scale, how): [_mission(seed, scale, how) for seed in range(RUNS)]
            for scale in (1.0, 2.0) for how in ("model", "residual")}


def test_twice_as_noisy_as_told_the_residual_scaled_covariance_is_consistent(missions):
    """Bearings with twice the told std: the model's covariance is overconfident (its NEES
    about 2 x 4), the residual-scaled one consistent (the chi-square test of the 40 runs'
    NEES); every run's test calls the bearings noisier, its factor near 4."""
    model = [_nees(e, c) for e, c, _ in missions[(2.0, "model")]]
    scaled = [_nees(e, c) for e, c, _ in missions[(2.0, "residual")]]
    assert nees_test(model)["verdict"] == "overconfident", np.mean(model)
    verdict = nees_test(scaled)
    assert verdict["verdict"] == "consistent", verdict
    factors = np.array([vt.factor for _e, _c, vt in missions[(2.0, "residual")]])
    assert all(vt.verdict == "noisier than told" for _e, _c, vt in missions[(2.0, "residual")])
    assert 3.0 < np.mean(factors) < 5.0, factors


def test_as_noisy_as_told_the_residual_setting_keeps_the_model_covariance(missions):
    """Bearings with the told std: the test calls them noisier in at most a few runs (a
    false alarm rate of VARIANCE_TEST_ALPHA: the 95 % Clopper-Pearson interval of the count
    covers it), the covariance is then the model's bit for bit, and both NEES are consistent."""
    model, scaled = missions[(1.0, "model")], missions[(1.0, "residual")]
    flagged = sum(vt.verdict != "consistent" for _e, _c, vt in scaled)
    lo, _hi = clopper_pearson(flagged, RUNS)
    assert lo <= 2 * VARIANCE_TEST_ALPHA, flagged
    same = sum(np.array_equal(a[1], b[1]) for a, b in zip(model, scaled))
    assert same >= RUNS - flagged
    for runs in (model, scaled):
        assert nees_test([_nees(e, c) for e, c, _ in runs])["verdict"] == "consistent"
    mean_factor = np.mean([vt.factor for _e, _c, vt in scaled])
    assert 0.8 < mean_factor < 1.2, mean_factor


def test_the_implicit_estimator_scales_its_covariance_the_same_way():
    rng = np.random.default_rng(3)
    made = {how: make_estimator("implicit", EstimatorConfig(bearing_std=TOLD, covariance_scale=how))
            for how in ("model", "residual")}
    for est in made.values():
        est.add_vehicle(1, (0.0, 0.0, 0.0))
    pos = np.zeros(2)
    for _ in range(STEPS):
        pos = pos + (STEP, 0.0)
        z = math.atan2(SOURCE[1] - pos[1], SOURCE[0] - pos[0]) + 2.0 * TOLD * rng.standard_normal()
        snaps = {}
        for how, est in made.items():
            est.add_odometry(1, (STEP, 0.0), 0.0)
            est.add_bearing(1, math.remainder(z, 2 * math.pi))
            snaps[how] = est.update()
    vt = made["residual"].variance_test
    assert snaps["model"].observable and vt.verdict == "noisier than told"
    np.testing.assert_allclose(snaps["residual"].source_cov, vt.factor * snaps["model"].source_cov, rtol=1e-12)


@pytest.mark.parametrize("bad", ["Residual", "", "none", 1])
def test_a_bad_covariance_scale_is_refused_with_one_line(bad, tmp_path):
    with pytest.raises(InputError, match="covariance_scale must be one of model, residual") as got:
        EstimatorConfig(covariance_scale=bad)
    assert "\n" not in str(got.value)
    with pytest.raises(ConfigError) as got:
        ServiceConfig(covariance_scale=bad)
    assert "covariance_scale" in str(got.value) and "\n" not in str(got.value)
    f = tmp_path / "service.toml"
    f.write_text(f"[service]\ncovariance_scale = {bad!r}\n".replace("'", '"'), encoding="utf-8")
    with pytest.raises(ConfigError, match="covariance_scale"):
        load_config(f)


def test_the_service_builds_its_estimator_and_journals_the_setting():
    from robustloc.service.recovery import estimator_config

    config = ServiceConfig(covariance_scale="residual")
    assert estimator_config(config).covariance_scale == "residual"
    assert config.estimator_dict()["covariance_scale"] == "residual"
    assert estimator_config(ServiceConfig()).covariance_scale == "model"


def test_the_comparison_moves_only_the_nees_column(tmp_path):
    """The residual setting changes the published covariance, never a decision: the two
    comparisons' runs.csv are the same but for the nees column, which is at least the
    model's NEES at most in every row and smaller in some (the bearings are twice as noisy as told)."""
    kw = dict(runs=2, steps=100, strategies="identification-d,posterior-d", jobs=1, figures=False)
    scenario = "examples/scenarios/mismatch/sigma-told-half.toml"
    a = compare(scenario, out=tmp_path / "model", **kw)
    b = compare(scenario, out=tmp_path / "residual", covariance_scale="residual", **kw)
    assert b.summary["covariance_scale"] == "residual" and a.summary["covariance_scale"] == "model"
    rows = [list(csv.DictReader(r.csv_path.open(encoding="utf-8"))) for r in (a, b)]
    assert len(rows[0]) == len(rows[1]) > 0
    larger = 0
    for ra, rb in zip(*rows):
        assert {k: v for k, v in ra.items() if k != "nees"} == {k: v for k, v in rb.items() if k != "nees"}
        if ra["nees"] not in ("", "nan"):
            assert float(rb["nees"]) <= float(ra["nees"]) * (1 + 1e-12)
            larger += float(rb["nees"]) < float(ra["nees"])
    assert larger > 0


def test_the_comparison_refuses_a_bad_scale():
    from robustloc.sim.compare import compare_config

    with pytest.raises(ConfigError, match="covariance scale"):
        compare_config("paper-2016", covariance_scale="bogus")


NEAR = "examples/scenarios/off-paper/near-3.toml"


def test_near_the_source_the_innovations_are_not_called_noisier_than_told():
    """A source 3 steps from the start, expected-d closing in on it, bearings as noisy as told:
    the residuals at the estimator's last state (its archived poses at the estimates they had
    when they left the window) read several times the told variance, the innovations about
    1. Over seeded runs: no run's innovation test calls the bearings noisier (at most what
    VARIANCE_TEST_ALPHA allows: Clopper-Pearson) and their pooled sum is within chi^2's two
    0.001 tails, where the residuals' statistic on the same runs is not."""
    from robustloc.sim import compare_run
    from robustloc.sim.compare_run import RunSpec, simulate_run
    from robustloc.sim.scenarios import load_scenario

    scn = load_scenario(NEAR)
    made = []
    make = compare_run.make_estimator

    def capture(*args, **kwargs):
        made.append(make(*args, **kwargs))
        return made[-1]

    new, old = [], []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(compare_run, "make_estimator", capture)
        for run in range(4):
            made.clear()
            res = simulate_run(RunSpec(scn, "expected-d", "graph", run, 0, scn.steps))
            est = made[0]
            assert est.variance_test is not None and est.variance_test.statistic == "innovations"
            assert res.residual_ms == est.variance_test.factor      # the comparison's column is health's
            new.append(est.variance_test)
            old.append(bearing_variance_test(*est._bearing_sum_sq(est.source_estimate())))
    flagged = sum(vt.verdict == "noisier than told" for vt in new)
    assert clopper_pearson(flagged, len(new))[0] <= 2 * VARIANCE_TEST_ALPHA, [vt.to_dict() for vt in new]

    def pooled(tests):
        lower, upper = chi2_tails(sum(vt.sum_sq for vt in tests), sum(vt.dof for vt in tests))
        return min(lower, upper)

    assert pooled(new) > VARIANCE_TEST_ALPHA, [vt.factor for vt in new]
    assert pooled(old) < VARIANCE_TEST_ALPHA, [vt.factor for vt in old]   # what the test replaced
