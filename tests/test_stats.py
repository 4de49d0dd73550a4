"""Paired statistics of the comparison: hand-computed cases, the test's size under the null."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from robustloc.graphs.variance import chi2_quantile
from robustloc.sim.report import _p95
from robustloc.sim.stats import (
    MIN_CI_RUNS,
    P95_CI_RUNS,
    _signed_rank_null,
    bootstrap_ci,
    clopper_pearson,
    holm,
    mean_ci,
    median_ci,
    median_ci_coverage,
    min_runs_for_quantile_ci,
    min_runs_for_quantile_ends,
    min_runs_for_significance,
    nees_test,
    paired_comparison,
    paired_ratio,
    quantile_ci,
    quantile_ci_coverage,
    quantile_ci_ranks,
    steps_to_accuracy,
    verdict,
    wilcoxon_signed_rank,
    win_rate_ci,
)


def test_wilcoxon_exact_hand_computed():
    # ranks 1..5, W+ = 1 + 3 + 4 + 5 = 13; of the 32 sign patterns 3 give W+ >= 13
    # ({}, {1}, {2} negative), so the two-sided p is 2 * 3 / 32
    res = wilcoxon_signed_rank([1.0, -2.0, 3.0, 4.0, 5.0])
    assert res == {"n": 5, "w_plus": 13.0, "p": pytest.approx(6 / 32, abs=1e-15), "method": "exact"}
    # zeros are dropped; all one sign with n = 4: p = 2 / 16
    assert wilcoxon_signed_rank([0.0, 0.1, 0.2, 0.3, 0.4])["p"] == pytest.approx(2 / 16, abs=1e-15)
    assert wilcoxon_signed_rank([0.0, 0.0])["p"] == 1.0


def test_wilcoxon_null_matches_enumeration():
    n = 10
    counts = np.zeros(n * (n + 1) // 2 + 1)
    for signs in itertools.product((0, 1), repeat=n):
        counts[sum(r for r, s in zip(range(1, n + 1), signs) if s)] += 1
    assert np.allclose(_signed_rank_null(n), counts / 2**n, rtol=0, atol=1e-15)


def test_wilcoxon_normal_with_ties_hand_computed():
    # |d| ranks 1.5 1.5 3 5 5 5 7 8, W+ = 1.5 + 1.5 + 5 + 5 + 5 + 8 = 26, mean 18,
    # var = 8*9*17/24 - ((2^3 - 2) + (3^3 - 3)) / 48 = 50.375
    res = wilcoxon_signed_rank([1, 1, -2, 3, 3, 3, -4, 5])
    assert res["method"] == "normal" and res["w_plus"] == 26.0
    assert res["p"] == pytest.approx(math.erfc(8 / math.sqrt(50.375) / math.sqrt(2)), rel=1e-12)


def test_wilcoxon_size_under_the_null():
    # 600 data sets of 15 symmetric pairs: the number rejected at 5 % is Binomial(600, size)
    # with size <= 0.05 (exact test, discrete); 30 expected, sd 5.3
    rng = np.random.default_rng(7)
    rejected = sum(wilcoxon_signed_rank(rng.normal(size=15))["p"] < 0.05 for _ in range(600))
    assert 14 <= rejected <= 46


def test_holm_hand_computed():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5]) == [0.5]


def test_paired_ratio_of_missing_estimates():
    r = paired_ratio([1.0, np.inf, np.inf, 2.0, 0.0], [2.0, 1.0, np.inf, np.inf, 0.0])
    assert list(r) == [0.5, np.inf, 1.0, 0.0, 1.0]


def test_paired_ci_on_a_constructed_case_with_a_known_answer():
    rng = np.random.default_rng(0)
    base = rng.lognormal(-4.0, 0.5, 20)
    res = paired_comparison(0.8 * base, base, np.random.default_rng(1))
    # every pair has ratio 0.8: the CI of the median ratio (order statistics) is the point itself
    assert res["median_ratio"] == pytest.approx(0.8)
    assert res["median_ratio_ci"] == pytest.approx((0.8, 0.8))
    # 20 wins of 20: the exact interval's lower end is (0.025)^(1/20), not the point 1
    assert res["win_rate"] == 1.0 and res["win_rate_ci"] == pytest.approx((0.025 ** (1 / 20), 1.0), abs=1e-12)
    # 20 tied negative log ratios: W+ = 0, var = 20*21*41/24 - (20^3 - 20)/48 = 551.25
    assert res["wilcoxon_method"] == "normal"
    assert res["wilcoxon_p"] == pytest.approx(math.erfc(105 / math.sqrt(551.25) / math.sqrt(2)), rel=1e-12)
    assert res["median_difference"] == pytest.approx(np.median(-0.2 * base))
    assert verdict(res["median_ratio_ci"], res["wilcoxon_p"], 0.05) == "lower"


def test_paired_median_ratio_ci_covers_the_true_median_ratio():
    # ratio = exp(N(mu, 0.3)): true median ratio exp(mu); 100 data sets of 40 pairs, the
    # 95 % CI misses in Binomial(100, ~0.05) of them (5 expected, sd 2.2)
    rng = np.random.default_rng(3)
    mu = math.log(0.9)
    misses = 0
    for _ in range(100):
        base = rng.lognormal(-4.0, 0.6, 40)
        res = paired_comparison(base * np.exp(rng.normal(mu, 0.3, 40)), base, rng, n_boot=500)
        lo, hi = res["median_ratio_ci"]
        misses += not lo <= math.exp(mu) <= hi
    assert misses <= 13


def test_steps_to_accuracy():
    e = np.array([[0.1, 0.04, 0.06, 0.01, 0.01],
                  [0.01, 0.01, 0.01, 0.01, 0.01],
                  [0.01, 0.01, 0.01, 0.01, 0.1],
                  [np.nan, 0.01, 0.01, 0.01, 0.01]])
    assert list(steps_to_accuracy(e, 0.05)) == [4.0, 1.0, np.inf, 2.0]


def test_nees_test_size_under_the_null_and_power_against_a_wrong_covariance():
    # 800 sets of 12 runs of a 2-D Gaussian estimate: with the right covariance the NEES is
    # chi^2(2) and the two-sided test rejects ~5 % (Binomial(800, 0.05): 40, sd 6.2)
    rng = np.random.default_rng(11)

    def nees_of(cov_scale: float, runs: int = 12) -> np.ndarray:
        err = rng.normal(size=(runs, 2))
        return np.sum(err * err, axis=1) / cov_scale    # the claimed covariance = cov_scale x the true one

    verdicts = [nees_test(nees_of(1.0))["verdict"] for _ in range(800)]
    assert 20 <= sum(v != "consistent" for v in verdicts) <= 62
    # a covariance claiming a third of the true variance (or 3x it) is found in ~96 % of the sets of
    # 12 runs (sum NEES = 3 chi^2(24) against the band [12.4, 39.4]: P(chi^2(24) > 13.1) = 0.96)
    assert np.mean([nees_test(nees_of(1 / 3))["verdict"] == "overconfident" for _ in range(200)]) > 0.9
    assert np.mean([nees_test(nees_of(3.0))["verdict"] == "underconfident" for _ in range(200)]) > 0.9


def test_nees_test_counts_runs_without_a_covariance_and_gives_the_band():
    t = nees_test([1.0, np.nan, 3.0, np.inf])
    assert (t["n"], t["missing"], t["mean"]) == (2, 2, 2.0)
    lo, hi = t["band"]
    assert lo == pytest.approx(chi2_quantile(0.025, 4) / 2) and hi == pytest.approx(chi2_quantile(0.975, 4) / 2)
    assert t["verdict"] == "consistent" and lo < 2.0 < hi
    assert nees_test([np.nan])["verdict"] == "no estimate"


def test_fewest_runs_for_a_significant_signed_rank_test():
    from robustloc.sim.stats import min_runs_for_significance, smallest_signed_rank_p

    # every sign alike is the most extreme pattern: 2 / 2^n; at 5 n = 6 is the first below
    assert [smallest_signed_rank_p(n) for n in (1, 5, 6)] == [1.0, 0.0625, 0.03125]
    assert min_runs_for_significance(0.05) == 6
    # the test itself agrees: all six (five) pairs one way give p below (above) 0.05
    assert wilcoxon_signed_rank(-np.arange(1.0, 7.0))["p"] < 0.05 < wilcoxon_signed_rank(-np.arange(1.0, 6.0))["p"]
    # Holm over m comparisons multiplies the smallest p by m: 18 strategies need 10 runs
    assert min_runs_for_significance(0.05, 18) == 10
    rest = [1.0] * 17
    assert holm([smallest_signed_rank_p(10)] + rest)[0] < 0.05 <= holm([smallest_signed_rank_p(9)] + rest)[0]
    with pytest.raises(ValueError):
        min_runs_for_significance(0.0)


def test_worst_case_percentile_ranks_a_missing_estimate_worst_without_warnings():
    import warnings

    from robustloc.sim.stats import worst_case_percentile

    x = np.random.default_rng(3).lognormal(size=(9, 4))
    assert np.allclose(worst_case_percentile(x, [5, 25, 50, 95], axis=0), np.percentile(x, [5, 25, 50, 95], axis=0))
    assert np.allclose(worst_case_percentile(x, 50, axis=1), np.median(x, axis=1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # 1, 2, 3, missing: the quartiles between finite values are interpolated, those that touch
        # the missing run are unobservable (inf); an order statistic hit exactly is itself
        assert worst_case_percentile([1.0, 2.0, 3.0, np.inf], [25, 50, 75, 100]).tolist() == [1.75, 2.5, math.inf,
                                                                                                 math.inf]
        assert worst_case_percentile([1.0, 2.0, np.nan], [50, 75]).tolist() == [2.0, math.inf]
        cols = worst_case_percentile(np.array([[1.0, np.inf], [2.0, np.inf], [np.inf, np.inf]]), [25, 75])
        assert cols.tolist() == [[1.5, math.inf], [math.inf, math.inf]]


def test_a_median_between_runs_without_an_estimate_on_either_side_is_nan_without_a_warning():
    import warnings

    from robustloc.sim.stats import paired_comparison

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = paired_comparison([math.inf, 0.1], [0.2, math.inf], np.random.default_rng(0), n_boot=200)
    assert math.isnan(out["median_difference"]) and out["n"] == 2
    assert out["win_rate"] == 0.5


def test_no_bootstrap_interval_from_fewer_runs_than_a_95_percent_interval_of_a_median_needs():
    # the range of n runs covers their median with probability 1 - 2^(1-n): below 95 % up to 5 runs
    assert [1 - 2.0 ** (1 - n) >= 0.95 for n in range(4, 8)] == [False, False, True, True]
    assert MIN_CI_RUNS == min_runs_for_significance(0.05) == 6
    for n in (1, 2, 5):
        assert all(math.isnan(v) for v in bootstrap_ci(np.arange(1.0, n + 1), np.median, np.random.default_rng(0)))
    lo, hi = bootstrap_ci(np.arange(1.0, 7.0), np.median, np.random.default_rng(0))
    assert 1.0 <= lo < hi <= 6.0
    # the draws are taken all the same: an interval after one of too few runs is the one it would be anyway
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    bootstrap_ci(np.ones(3), np.median, a)
    bootstrap_ci(np.ones(3) + 1.0, np.median, b)
    x = np.random.default_rng(9).lognormal(size=40)
    assert bootstrap_ci(x, np.median, a) == bootstrap_ci(x, np.median, b)


def test_a_95th_percentile_gets_no_bootstrap_interval_from_fewer_runs_than_can_cover_it():
    # the range of n values covers their q-quantile with probability 1 - q^n - (1-q)^n, and
    # a bootstrap interval lies inside that range: for the 95th percentile below 95 % up to
    # 58 values (26 % at the median's 6), so no interval from fewer
    assert min_runs_for_quantile_ci(0.5) == MIN_CI_RUNS == 6
    assert min_runs_for_quantile_ci(0.95) == P95_CI_RUNS == 59
    assert 1 - 0.95**58 - 0.05**58 < 0.95 <= 1 - 0.95**59 - 0.05**59
    rng = np.random.default_rng(4)
    # what the interval of 20 uniform values would cover: the true 95th percentile (0.95) far less often than 95 %
    covered = 0
    for _ in range(200):
        lo, hi = bootstrap_ci(rng.uniform(size=20), _p95, rng, min_n=MIN_CI_RUNS)
        covered += lo <= 0.95 <= hi
    assert covered / 200 < 0.8
    for n in (6, 20, 58):
        assert all(math.isnan(v) for v in bootstrap_ci(rng.uniform(size=n), _p95, rng, min_n=P95_CI_RUNS))
    lo, hi = bootstrap_ci(rng.uniform(size=59), _p95, rng, min_n=P95_CI_RUNS)
    assert 0.0 <= lo < hi <= 1.0


def test_clopper_pearson_hand_computed():
    # the ends in closed form, and binom.test(9, 10) / (5, 10) of R
    assert clopper_pearson(200, 200) == pytest.approx((0.025 ** (1 / 200), 1.0), abs=1e-12)
    assert clopper_pearson(0, 10) == pytest.approx((0.0, 1.0 - 0.025 ** (1 / 10)), abs=1e-12)
    assert clopper_pearson(9, 10) == pytest.approx((0.5549838829718, 0.9974714214555), abs=1e-10)
    assert clopper_pearson(5, 10) == pytest.approx((0.1870860284474, 0.8129139715526), abs=1e-10)
    with pytest.raises(ValueError):
        clopper_pearson(3, 2)


def test_win_rate_ci_covers_a_win_rate_near_one():
    # a percentile bootstrap of the mean resamples 20 wins of 20 to the point [1, 1], so for a
    # true win rate of 0.97 on 20 runs its interval missed in about 60 % of the data sets; the
    # exact interval misses in at most 5 % (300 data sets: 15 expected at most, sd 3.8)
    rng = np.random.default_rng(11)
    for p, n in ((0.97, 20), (0.995, 200)):
        misses = 0
        for _ in range(300):
            lo, hi = win_rate_ci((rng.random(n) < p).astype(float), rng, n_boot=50)
            misses += not lo <= p <= hi
        assert misses <= 27, (p, n, misses)


def test_win_rate_ci_counts_a_tie_half_and_keeps_the_bootstrap_draws():
    # 6 wins, 2 losses, 4 ties of 12: the exact interval of 6 of 8, each tie half a win
    win = np.array([1.0] * 6 + [0.0] * 2 + [0.5] * 4)
    lo, hi = clopper_pearson(6, 8)
    assert win_rate_ci(win, np.random.default_rng(0)) == pytest.approx(((8 * lo + 2) / 12, (8 * hi + 2) / 12))
    assert win_rate_ci(np.full(10, 0.5), np.random.default_rng(0)) == (0.5, 0.5)
    assert all(math.isnan(v) for v in win_rate_ci(np.ones(5), np.random.default_rng(0)))
    # it takes the draws a bootstrap of the runs takes: the intervals after it do not move
    a, b = np.random.default_rng(4), np.random.default_rng(4)
    win_rate_ci(win, a)
    bootstrap_ci(win, np.mean, b)
    assert a.integers(0, 1 << 30) == b.integers(0, 1 << 30)


def test_median_ci_covers_the_median_at_least_95_percent_where_the_bootstrap_does_not():
    # 2000 lognormal data sets of n values: a 95 % interval misses in Binomial(2000, <= 0.05)
    # of them (at most 100 expected, sd 9.7), so at most 130 misses fails a correct interval
    # with probability under 1e-3 and passes a 90 % interval (200 expected, sd 13) with
    # probability under 1e-7. The percentile bootstrap misses more than that at n = 8
    # (coverage 0.90-0.92 measured, docs/science.md).
    for n in (8, 20):
        rng = np.random.default_rng(np.random.SeedSequence([11, n]))
        misses = {"order": 0, "bootstrap": 0}
        for _ in range(2000):
            x = rng.lognormal(0.0, 1.0, n)
            lo, hi = median_ci(x, rng)
            misses["order"] += not lo <= 1.0 <= hi
            if n == 8:
                lo, hi = bootstrap_ci(x, np.median, rng, n=500)
                misses["bootstrap"] += not lo <= 1.0 <= hi
        assert misses["order"] <= 130, (n, misses)
        # the exact miss rate, 2 P(B <= l - 1), B ~ Binomial(n, 1/2): within 4 sd of it
        expected = 2000 * (1.0 - median_ci_coverage(n))
        assert abs(misses["order"] - expected) <= 4.0 * math.sqrt(expected) + 1.0, (n, misses, expected)
        assert n != 8 or misses["bootstrap"] > 130, misses


def test_median_ci_is_the_order_statistics_of_the_binomial_quantiles():
    # n = 20: ranks 6 and 15 (P(B <= 5) = 0.0207 <= 0.025 < P(B <= 6) = 0.0577); n = 6: the range
    x = np.random.default_rng(0).permutation(np.arange(1.0, 21.0))
    assert median_ci(x, np.random.default_rng(0)) == (6.0, 15.0)
    assert median_ci_coverage(20) == pytest.approx(1.0 - 2.0 * sum(math.comb(20, k) for k in range(6)) / 2**20)
    assert median_ci(np.arange(6.0), np.random.default_rng(0)) == (0.0, 5.0)
    assert median_ci_coverage(6) == pytest.approx(1.0 - 2.0 / 64)
    assert all(math.isnan(v) for v in median_ci(np.arange(5.0), np.random.default_rng(0)))
    # a run without an estimate (inf) sorts as the worst: the upper end, not nan
    assert median_ci(np.array([1.0, 2.0, 3.0, 4.0, 5.0, np.inf]), np.random.default_rng(0)) == (1.0, math.inf)
    # it takes the draws a bootstrap of the runs takes: the intervals after it do not move
    for values in (x, np.arange(3.0)):
        a, b = np.random.default_rng(4), np.random.default_rng(4)
        median_ci(values, a)
        bootstrap_ci(values, np.median, b)
        assert a.integers(0, 1 << 30) == b.integers(0, 1 << 30)


def test_quantile_ci_ranks_are_the_binomial_quantiles_of_any_quantile():
    def cdf(k, n, q):       # P(B <= k), B ~ Binomial(n, q)
        return sum(math.comb(n, j) * q**j * (1 - q) ** (n - j) for j in range(k + 1))

    for n, q in ((20, 0.5), (4, 0.95), (50, 0.95), (71, 0.95), (72, 0.95), (200, 0.95), (30, 0.1)):
        l, u = quantile_ci_ranks(n, q)
        # l the largest rank with P(B <= l - 1) <= 2.5 %, u the smallest with P(B >= u) <= 2.5 %
        assert (l == 0 or cdf(l - 1, n, q) <= 0.025) and (l == n or cdf(l, n, q) > 0.025), (n, q, l)
        assert (u == n + 1 or 1 - cdf(u - 1, n, q) <= 0.025) and (u == 1 or 1 - cdf(u - 2, n, q) > 0.025), (n, q, u)
        below = cdf(l - 1, n, q) if l else 0.0
        above = 1 - cdf(u - 1, n, q) if u <= n else 0.0
        assert quantile_ci_coverage(n, q) == pytest.approx(1 - below - above, abs=1e-9)
    assert quantile_ci_ranks(20, 0.5) == (6, 15)
    # a 95th percentile: all n values below it has probability 0.95^n, above 2.5 % up to 71 values
    assert quantile_ci_ranks(71, 0.95)[1] == 72 and quantile_ci_ranks(72, 0.95)[1] == 72
    assert 0.95**71 > 0.025 >= 0.95**72
    assert min_runs_for_quantile_ends(0.95) == (2, 72) and min_runs_for_quantile_ends(0.5) == (MIN_CI_RUNS,) * 2
    # the median's interval is the quantile's at 1/2
    x = np.random.default_rng(2).lognormal(size=33)
    assert median_ci(x, np.random.default_rng(0)) == quantile_ci(x, 0.5, np.random.default_rng(0))
    with pytest.raises(ValueError):
        quantile_ci_ranks(10, 1.0)


def test_a_95th_percentile_of_too_few_runs_for_an_upper_end_gets_only_its_lower_one():
    # 4 values: P(B <= 2) = 0.014 <= 2.5 % < P(B <= 3) = 0.19, so the 95th percentile is at least
    # the 3rd smallest with 97.5 % confidence, and nothing bounds it above: [x_(3), inf], not a
    # bootstrap interval inside the values (which held it in 12-20 % of data sets, docs/science.md)
    x = np.array([0.4, 0.1, 0.3, 0.2])
    assert quantile_ci(x, 0.95, np.random.default_rng(0)) == (0.3, math.inf)
    assert quantile_ci_coverage(4, 0.95) == pytest.approx(1 - sum(
        math.comb(4, j) * 0.95**j * 0.05 ** (4 - j) for j in range(3)))
    # one value: neither end (P(B = 0) = 5 %): no interval
    assert all(math.isnan(v) for v in quantile_ci([0.2], 0.95, np.random.default_rng(0)))
    # from 72 values both ends; a run without an estimate (inf) is the worst, the upper end then inf
    y = np.random.default_rng(1).lognormal(size=72)
    lo, hi = quantile_ci(y, 0.95, np.random.default_rng(0))
    assert np.sort(y)[63] == lo < hi == np.sort(y)[71]
    assert quantile_ci(np.append(y[:71], np.inf), 0.95, np.random.default_rng(0))[1] == math.inf
    # it takes the draws a bootstrap of the runs takes: the intervals after it do not move
    for values in (x, y):
        a, b = np.random.default_rng(4), np.random.default_rng(4)
        quantile_ci(values, 0.95, a)
        bootstrap_ci(values, _p95, b, min_n=P95_CI_RUNS)
        assert a.integers(0, 1 << 30) == b.integers(0, 1 << 30)


def test_quantile_ci_covers_a_95th_percentile_where_the_bootstrap_does_not():
    # 1000 lognormal data sets of 50 values: the order-statistic interval's exact miss rate is
    # 1.2 %; a 95 % interval misses in Binomial(1000, <= 0.05), at most 50 expected (sd 6.9), so
    # at most 75 fails a correct one with probability under 1e-3; the percentile bootstrap
    # missed 111 of them (coverage 0.89)
    truth = math.exp(1.6448536269514722)
    rng = np.random.default_rng(np.random.SeedSequence([12, 50]))
    misses = {"order": 0, "bootstrap": 0}
    for _ in range(1000):
        x = rng.lognormal(0.0, 1.0, 50)
        lo, hi = quantile_ci(x, 0.95, rng, n_boot=500)
        misses["order"] += not lo <= truth <= hi
        lo, hi = bootstrap_ci(x, _p95, rng, n=500, min_n=1)
        misses["bootstrap"] += not lo <= truth <= hi
    assert misses["order"] <= 75 and misses["bootstrap"] > 75, misses
    expected = 1000 * (1.0 - quantile_ci_coverage(50, 0.95))
    assert abs(misses["order"] - expected) <= 4.0 * math.sqrt(expected) + 1.0, (misses, expected)


def test_mean_ci_is_the_studentized_bootstrap_of_the_same_draws():
    x = np.random.default_rng(3).exponential(size=12)
    idx = np.random.default_rng(8).integers(0, 12, size=(2000, 12))
    xb = x[idx]
    se = x.std(ddof=1) / math.sqrt(12)
    t = (xb.mean(axis=1) - x.mean()) / (xb.std(axis=1, ddof=1) / math.sqrt(12))
    t_lo, t_hi = np.percentile(t, [2.5, 97.5])
    lo, hi = mean_ci(x, np.random.default_rng(8))
    assert (lo, hi) == pytest.approx((x.mean() - t_hi * se, x.mean() - t_lo * se), rel=1e-12)
    # longer on the skewed side than the percentile bootstrap's
    b_lo, b_hi = bootstrap_ci(x, np.mean, np.random.default_rng(8))
    assert hi - x.mean() > b_hi - x.mean()
    # below 6 values none; no spread, the point; the draws of a bootstrap of the runs either way
    assert all(math.isnan(v) for v in mean_ci(x[:5], np.random.default_rng(0)))
    assert mean_ci(np.full(8, 0.3), np.random.default_rng(0)) == (0.3, 0.3)
    for values in (x, x[:5], np.full(8, 0.3)):
        a, b = np.random.default_rng(4), np.random.default_rng(4)
        mean_ci(values, a)
        bootstrap_ci(values, np.mean, b)
        assert a.integers(0, 1 << 30) == b.integers(0, 1 << 30)


def test_mean_ci_covers_a_skewed_mean_better_than_the_percentile_bootstrap():
    # 1000 exponential data sets of 10 values (a mean NEES, an error): no interval of a mean has a
    # guaranteed coverage, but the studentized one held it in about 94 % (52 misses measured),
    # the percentile bootstrap in about 87 % (128): at most 90 misses is 4.8 sd above the first's
    # and 3.8 sd below the second's
    rng = np.random.default_rng(np.random.SeedSequence([13, 10]))
    misses = {"studentized": 0, "bootstrap": 0}
    for _ in range(1000):
        x = rng.exponential(1.0, 10)
        lo, hi = mean_ci(x, rng, n_boot=500)
        misses["studentized"] += not lo <= 1.0 <= hi
        lo, hi = bootstrap_ci(x, np.mean, rng, n=500)
        misses["bootstrap"] += not lo <= 1.0 <= hi
    assert misses["studentized"] <= 90 < misses["bootstrap"], misses


def test_a_verdict_keeps_its_level_where_the_wilcoxon_test_alone_does_not():
    # a skewed per-run log ratio with median 0 (true median ratio 1) but a positive pseudo-median:
    # the Wilcoxon p alone is below 5 % in about 27 % of 400 data sets of 50 pairs; the verdict
    # needs the median ratio's CI to exclude 1 as well, a test at 2.5 % a side (10 of 400
    # expected at most, sd 3.1), so at most 20 "higher"
    rng = np.random.default_rng(np.random.SeedSequence([14, 50]))
    called = {"lower": 0, "higher": 0, "wilcoxon": 0}
    for _ in range(400):
        e_b = np.exp(rng.standard_normal(50))
        e_s = e_b * np.exp(0.5 * (np.exp(rng.standard_normal(50)) - 1.0))
        p = paired_comparison(e_s, e_b, rng, n_boot=200)
        v = verdict(p["median_ratio_ci"], p["wilcoxon_p"], 0.05)
        if v != "not significant":
            called[v] += 1
        called["wilcoxon"] += p["wilcoxon_p"] < 0.05
    assert called["lower"] <= 20 and called["higher"] <= 20 and called["wilcoxon"] > 60, called


def test_a_mean_ci_never_leaves_what_the_quantity_can_take():
    # the final errors (m) of paper-uncertainty-d in `robustloc compare --scenario
    # examples/scenarios/researcher/far-200m.toml --runs 8` (a source 200 m away, step 1 m), two
    # runs of them divergent: the studentized interval's lower end fell below 0 m; with floor 0
    # it is 0, the upper end as before
    e = np.array([178.7959594, 5.597170652, 30.69535385, 181.2612193, 6.313323309, 3.078474804, 11.42601055,
                  3.377713479])
    lo, hi = mean_ci(e, np.random.default_rng(5))
    assert lo < 0.0 < e.mean() < hi
    assert mean_ci(e, np.random.default_rng(5), floor=0.0) == (0.0, hi)
    # an end above the floor is left as it was
    x = np.random.default_rng(3).exponential(size=12)
    assert mean_ci(x, np.random.default_rng(8), floor=0.0) == mean_ci(x, np.random.default_rng(8))
