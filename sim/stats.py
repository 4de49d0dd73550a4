"""Statistics of the criterion comparison: confidence intervals and paired tests (pure numpy).

- :func:`quantile_ci`: the order-statistic (distribution-free) 95 % CI of a quantile, of every
  median (:func:`median_ci`) and 95th percentile the report gives, an end the values cannot
  give infinite (a 95th percentile's upper end below 72 values); :func:`mean_ci`: the
  studentized bootstrap, of its means; :func:`bootstrap_ci`: the percentile bootstrap, which
  under-covers all three at the report's run counts (docs/science.md), for other statistics.

Every strategy of a comparison sees the same noise draws in run i (``compare_run.run_seed``),
so two strategies are compared *paired*, run by run:

- :func:`paired_comparison`: per-run error ratio ``e_s / e_b`` and difference ``e_s - e_b``
  against a baseline b, the median of each with its distribution-free 95 % CI (the
  order-statistic interval of the per-run values, :func:`median_ci`), the win rate (fraction of runs where s has the smaller error, ties
  count half) with its exact CI (:func:`win_rate_ci`), and the two-sided Wilcoxon
  signed-rank p-value of the log ratios;
- :func:`clopper_pearson`: the exact (Clopper-Pearson) binomial interval;
- :func:`wilcoxon_signed_rank`: exact null distribution when there are no ties and at most
  :data:`EXACT_MAX` non-zero pairs, else the normal approximation with the tie-corrected
  variance (no continuity correction; scipy.stats.wilcoxon's defaults);
- :func:`holm`: Holm's step-down adjustment of p-values (family-wise error control);
- :func:`min_runs_for_significance`: the fewest pairs at which the exact signed-rank test,
  Holm-adjusted over m comparisons, can reach p < alpha at all (6 for one test at 5 %);
- :func:`steps_to_accuracy`: per run, the first step from which the error stays at or below
  a level to the end of the run;
- :func:`nees_test`: the chi-square test of an estimator's consistency over runs (the sum of
  n independent NEES of a d-dimensional estimate is chi^2 with n d degrees of freedom when
  the claimed covariance is right), two-sided, with the 95 % band of the mean NEES (the
  chi-square tails and quantiles: :func:`robustloc.graphs.variance.chi2_tails` and
  :func:`~robustloc.graphs.variance.chi2_quantile`, the project's one home of them).

A run without an estimate has an infinite error: it ranks as the worst, never as missing.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from robustloc.graphs.variance import chi2_quantile, chi2_tails

#: bootstrap resamples of every interval
BOOTSTRAP = 2000
#: largest number of non-zero pairs for which the signed-rank null is computed exactly
EXACT_MAX = 400


def min_runs_for_quantile_ci(q: float, level: float = 0.95) -> int:
    """The fewest values whose range covers their ``q``-quantile (0 < q < 1) with probability
    ``level``: the smallest n with 1 - q^n - (1 - q)^n >= level (the range misses it only when
    every value is on one side). An interval between the values, a bootstrap one included,
    covers it no more often, so with fewer none is a ``level`` interval: 6 for a median, 59
    for a 95th percentile."""
    if not (0.0 < q < 1.0 and 0.0 < level < 1.0):
        raise ValueError(f"min_runs_for_quantile_ci: q and level must be in (0, 1), got {q!r}, {level!r}")
    n = 1
    while 1.0 - q**n - (1.0 - q) ** n < level:
        n += 1
    return n


def min_runs_for_quantile_ends(q: float, level: float = 0.95) -> tuple[int, int]:
    """The fewest values of which :func:`quantile_ci` of the ``q``-quantile has a lower end, and
    an upper one: the smallest n with (1 - q)^n, and with q^n, at most (1 - level) / 2 (all
    the values above the quantile, all below it, are then unlikely enough): (6, 6) for a
    median, (2, 72) for a 95th percentile at 95 %."""
    if not (0.0 < q < 1.0 and 0.0 < level < 1.0):
        raise ValueError(f"min_runs_for_quantile_ends: q and level must be in (0, 1), got {q!r}, {level!r}")
    tail = 0.5 * (1.0 - level)

    def fewest(p: float) -> int:
        n = max(1, math.ceil(math.log(tail) / math.log(p)) - 1)
        while p**n > tail:
            n += 1
        return n

    return fewest(1.0 - q), fewest(q)


#: the fewest values of which :func:`bootstrap_ci` gives a 95 % interval of a median (or,
#: as a floor, of a mean: no number of values guarantees a mean's coverage)
MIN_CI_RUNS = min_runs_for_quantile_ci(0.5)
#: the fewest values of which it gives a 95 % interval of a 95th percentile
P95_CI_RUNS = min_runs_for_quantile_ci(0.95)


def bootstrap_ci(values, stat, rng: np.random.Generator, n: int = BOOTSTRAP,
                 min_n: int = MIN_CI_RUNS) -> tuple[float, float]:
    """Percentile bootstrap 95 % CI of ``stat(values, axis=1)`` over resampled runs; (nan,
    nan) for fewer than ``min_n`` values (:data:`MIN_CI_RUNS`, a median's; a 95th
    percentile needs :data:`P95_CI_RUNS`).

    For paired data pass the per-run paired quantity (ratio, difference, win): resampling
    its entries resamples the pairs. With fewer than 6 values no interval between them is a
    95 % interval of their median (the range of n runs covers it with probability
    1 - 2^(1-n), 94 % for 5; a bootstrap interval lies inside that range, and one run's is
    a point; :func:`min_runs_for_quantile_ci` for other quantiles): nan, though the draws are
    still taken, so the intervals computed after it from the same ``rng`` do not depend on it."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return (math.nan, math.nan)
    idx = rng.integers(0, x.size, size=(n, x.size))
    if x.size < min_n:
        return (math.nan, math.nan)
    s = stat(x[idx], axis=1)
    with np.errstate(invalid="ignore"):
        return (float(np.percentile(s, 2.5)), float(np.percentile(s, 97.5)))


def _binomial_tail_logs(trials: int) -> np.ndarray:
    """log C(trials, k), k = 0..trials."""
    log_fact = np.concatenate(([0.0], np.cumsum(np.log(np.arange(1, trials + 1, dtype=float)))))
    return log_fact[-1] - log_fact - log_fact[::-1]


def _binomial_sf(successes: int, trials: int, p: float, log_choose: np.ndarray) -> float:
    """P(X >= successes) for X ~ Binomial(trials, p), 0 < p < 1 (log-sum-exp of the pmf)."""
    k = np.arange(successes, trials + 1, dtype=float)
    logs = log_choose[successes:] + k * math.log(p) + (trials - k) * math.log1p(-p)
    top = float(np.max(logs))
    return float(min(1.0, math.exp(top) * np.sum(np.exp(logs - top))))


@functools.lru_cache(maxsize=1024)
def quantile_ci_ranks(n: int, q: float, level: float = 0.95) -> tuple[int, int]:
    """The 1-based ranks (l, u) of :func:`quantile_ci` on ``n`` values: with B ~ Binomial(n,
    q) the count of values below the ``q``-quantile, l the largest rank with P(B <= l - 1) <=
    (1 - level) / 2 and u the smallest with P(B >= u) <= (1 - level) / 2, each end alone a
    one-sided (1 + level) / 2 bound. l = 0 when even l = 1 fails (no lower end: P(B = 0) =
    (1 - q)^n is above the tail), u = n + 1 when even u = n fails (no upper end: q^n is above
    it); a median's ranks are l and n + 1 - l, none below 6 values at 95 %, a 95th
    percentile's lower end from 2 values and its upper end from 72."""
    if not (0.0 < q < 1.0 and 0.0 < level < 1.0 and n >= 1):
        raise ValueError(f"quantile_ci_ranks: need n >= 1 and q, level in (0, 1), got {n!r}, {q!r}, {level!r}")
    tail = 0.5 * (1.0 - level)
    log_choose = _binomial_tail_logs(n)
    l = 0
    while l + 1 <= n and _binomial_sf(n - l, n, 1.0 - q, log_choose) <= tail:   # P(B <= l) = P(n - B >= n - l)
        l += 1
    u = n + 1
    while u - 1 >= 1 and _binomial_sf(u - 1, n, q, log_choose) <= tail:         # P(B >= u - 1)
        u -= 1
    return l, u


def quantile_ci_coverage(n: int, q: float, level: float = 0.95) -> float:
    """The exact coverage of :func:`quantile_ci` of the ``q``-quantile on ``n`` values of a
    continuous distribution, 1 - P(B <= l - 1) - P(B >= u) (a missing end's term 0; nan when
    it gives no interval)."""
    l, u = quantile_ci_ranks(n, q, level)
    if l == 0 and u == n + 1:
        return math.nan
    log_choose = _binomial_tail_logs(n)
    below = _binomial_sf(n - l + 1, n, 1.0 - q, log_choose) if l >= 1 else 0.0
    above = _binomial_sf(u, n, q, log_choose) if u <= n else 0.0
    return 1.0 - below - above


def median_ci_coverage(n: int, level: float = 0.95) -> float:
    """The exact coverage of :func:`median_ci` on ``n`` values of a continuous distribution,
    1 - 2 P(B <= l - 1) (nan when it gives no interval): :func:`quantile_ci_coverage` at 1/2."""
    return quantile_ci_coverage(n, 0.5, level)


def quantile_ci(values, q: float, rng: np.random.Generator, n_boot: int = BOOTSTRAP,
                level: float = 0.95) -> tuple[float, float]:
    """The distribution-free ``level`` CI of the ``q``-quantile: the order statistics [x_(l),
    x_(u)] (1-based) of :func:`quantile_ci_ranks`. Its coverage, 1 - P(B <= l - 1) - P(B >=
    u), B ~ Binomial(n, q), is at least ``level`` for every continuous distribution (at least
    that for a discrete one, the ends being closed). An end the values cannot give is
    infinite: [x_(l), inf] says only that the quantile is at least x_(l) (a 95th percentile
    of fewer than 72 values: all of them below it has probability 0.95^n, above the 2.5 %
    tail), which the values do say with (1 + level) / 2 confidence; (nan, nan) when neither
    end exists (a median of fewer than 6 values, a 95th percentile of one). A percentile
    bootstrap is no such interval: of a lognormal's 95th percentile it held it in 40 % of data
    sets of 10 values, 93 % of 200 (docs/science.md). An inf (no estimate) sorts last, as the
    worst; a nan gives no interval. The draws :func:`bootstrap_ci` would take are still taken,
    so the intervals computed after it from the same ``rng`` keep theirs."""
    x = np.sort(np.asarray(values, dtype=float).ravel())
    if x.size == 0:
        return (math.nan, math.nan)
    rng.integers(0, x.size, size=(n_boot, x.size))
    if np.isnan(x).any():
        return (math.nan, math.nan)
    n = int(x.size)
    l, u = quantile_ci_ranks(n, q, level)
    if l == 0 and u == n + 1:
        return (math.nan, math.nan)
    return (float(x[l - 1]) if l >= 1 else -math.inf, float(x[u - 1]) if u <= n else math.inf)


def median_ci(values, rng: np.random.Generator, n_boot: int = BOOTSTRAP,
              min_n: int = MIN_CI_RUNS, level: float = 0.95) -> tuple[float, float]:
    """The distribution-free ``level`` CI of a median, :func:`quantile_ci` at 1/2: the order
    statistics [x_(l), x_(n+1-l)] with the largest l for which P(B <= l - 1) <= (1 - level) / 2,
    B ~ Binomial(n, 1/2) (the count of values below the median), coverage 1 - 2 P(B <= l - 1);
    a percentile bootstrap's is less: it held a lognormal's median in 90-93 % of data sets at
    6-20 values (docs/science.md). (nan, nan) for fewer than ``min_n`` values
    (:data:`MIN_CI_RUNS`: below 6 even the range covers under 95 %), the draws still taken."""
    x = np.asarray(values, dtype=float).ravel()
    if 0 < x.size < min_n:
        rng.integers(0, x.size, size=(n_boot, x.size))
        return (math.nan, math.nan)
    return quantile_ci(x, 0.5, rng, n_boot, level)


def mean_ci(values, rng: np.random.Generator, n_boot: int = BOOTSTRAP,
            min_n: int = MIN_CI_RUNS, level: float = 0.95, floor: float = -math.inf) -> tuple[float, float]:
    """The studentized (bootstrap-t) ``level`` CI of a mean: with t* = (mean* - mean) /
    (sd* / sqrt n) over resampled runs, [mean - t*_(1+level)/2 se, mean - t*_(1-level)/2 se],
    se = sd / sqrt n. No interval of a mean has a guaranteed coverage at a finite n (a tail too
    thin to be sampled can move it anywhere); of the bootstrap's, this one's error falls as
    1/n where the percentile interval's falls as 1/sqrt n, and it is longer on the skewed side:
    at 10 values it held the mean of a normal in 96 % of data sets and of an exponential in
    94 %, the percentile bootstrap in 91 and 85 % (docs/science.md). The same draws as
    :func:`bootstrap_ci` (nan, nan below ``min_n`` values, the draws still taken); resamples
    with no spread (t* not finite) are left out; values without spread give the point. The
    interval is not bound to the values' range: with one far run among few its lower end can
    fall below anything the quantity takes, so an end below ``floor`` (the least value the
    quantity can take: 0 for an error, a distance, a NEES) is ``floor``."""
    x = np.asarray(values, dtype=float).ravel()
    if x.size == 0:
        return (math.nan, math.nan)
    idx = rng.integers(0, x.size, size=(n_boot, x.size))
    if x.size < min_n:
        return (math.nan, math.nan)
    n = int(x.size)
    mean = float(np.mean(x))
    se = float(np.std(x, ddof=1)) / math.sqrt(n)
    if not math.isfinite(mean) or not math.isfinite(se):
        return (math.nan, math.nan)
    if se == 0.0:
        return (mean, mean)
    xb = x[idx]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (xb.mean(axis=1) - mean) / (xb.std(axis=1, ddof=1) / math.sqrt(n))
    t = t[np.isfinite(t)]
    if t.size == 0:
        return (mean, mean)
    tail = 50.0 * (1.0 - level)
    t_lo, t_hi = np.percentile(t, [tail, 100.0 - tail])
    return (max(mean - float(t_hi) * se, floor), max(mean - float(t_lo) * se, floor))


def clopper_pearson(successes: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper-Pearson) ``level`` interval of a binomial proportion from
    ``successes`` of ``trials``: the p with P(X >= successes) = alpha/2 and the p with
    P(X <= successes) = alpha/2 (bisection on the binomial tail), 0 and 1 at the ends.
    Its coverage is at least ``level`` for every p, near 0 and 1 as well: from 20 of 20
    the lower end is (alpha/2)^(1/20) = 0.83, where a percentile bootstrap gives the
    point [1, 1]."""
    if not (isinstance(trials, int) and trials >= 1 and isinstance(successes, int) and 0 <= successes <= trials):
        raise ValueError(f"clopper_pearson: need 0 <= successes <= trials, trials >= 1, got {successes!r}, {trials!r}")
    tail = 0.5 * (1.0 - level)
    log_choose = _binomial_tail_logs(trials)

    def solve(f) -> float:        # f increasing in p, f(p) = tail
        lo, hi = 0.0, 1.0
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            if f(mid) < tail:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    lower = 0.0 if successes == 0 else (
        tail ** (1.0 / trials) if successes == trials else solve(lambda p: _binomial_sf(successes, trials, p, log_choose)))
    upper = 1.0 if successes == trials else (
        1.0 - tail ** (1.0 / trials) if successes == 0 else
        1.0 - solve(lambda q: _binomial_sf(trials - successes, trials, q, log_choose)))
    return (lower, upper)


def win_rate_ci(win, rng: np.random.Generator, n_boot: int = BOOTSTRAP,
                min_n: int = MIN_CI_RUNS) -> tuple[float, float]:
    """95 % CI of a win rate: ``win`` per run 1 (won), 0 (lost) or 0.5 (tie), the rate their
    mean. The exact interval (:func:`clopper_pearson`) of the wins among the runs that are
    not ties, mapped onto all runs with each tie half a win: (m [lo, hi] + ties / 2) / n for
    m = n - ties (every run a tie: the point 0.5, as the sign test drops ties). A percentile
    bootstrap of the mean is no interval near 0 and 1: 20 wins of 20 resample to the point
    [1, 1]. (nan, nan) for fewer than ``min_n`` runs, as :func:`bootstrap_ci`; the draws a
    bootstrap of the runs would take are still taken, so the intervals computed after it
    from the same ``rng`` keep theirs."""
    w = np.asarray(win, dtype=float).ravel()
    if w.size == 0:
        return (math.nan, math.nan)
    rng.integers(0, w.size, size=(n_boot, w.size))
    if w.size < min_n:
        return (math.nan, math.nan)
    n, ties, wins = int(w.size), int(np.sum(w == 0.5)), int(np.sum(w == 1.0))
    if ties + wins + int(np.sum(w == 0.0)) != n:
        raise ValueError("win_rate_ci: a run's win must be 0, 0.5 or 1")
    m = n - ties
    if m == 0:
        return (0.5, 0.5)
    lo, hi = clopper_pearson(wins, m)
    return ((m * lo + 0.5 * ties) / n, (m * hi + 0.5 * ties) / n)


def _ranks(a: np.ndarray) -> tuple[np.ndarray, bool]:
    """Average ranks (1-based) of ``a`` and whether it has ties."""
    order = np.argsort(a, kind="stable")
    sorted_a = a[order]
    ranks = np.empty(a.size)
    ties = False
    i = 0
    while i < a.size:
        j = i
        while j + 1 < a.size and sorted_a[j + 1] == sorted_a[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        ties = ties or j > i
        i = j + 1
    return ranks, ties


def _signed_rank_null(n: int) -> np.ndarray:
    """P(W+ = t), t = 0..n(n+1)/2, for n non-zero pairs under the null (ranks 1..n, fair signs)."""
    total = n * (n + 1) // 2
    p = np.zeros(total + 1)
    p[0] = 1.0
    for j in range(1, n + 1):
        q = p.copy()
        q[j:] += p[:total + 1 - j]
        p = 0.5 * q
    return p


def wilcoxon_signed_rank(d) -> dict:
    """Two-sided Wilcoxon signed-rank test that ``d`` is symmetric about 0.

    Zeros are dropped (Wilcoxon's convention); infinities rank as the largest |d|; nan
    is not allowed. Returns ``{"n": pairs used, "w_plus": sum of the ranks of d > 0,
    "p": two-sided p-value, "method": "exact" | "normal"}``; p = 1 with no non-zero pair.
    """
    x = np.asarray(d, dtype=float).ravel()
    if np.isnan(x).any():
        raise ValueError("wilcoxon_signed_rank: nan in the differences")
    x = x[x != 0.0]
    n = int(x.size)
    if n == 0:
        return {"n": 0, "w_plus": 0.0, "p": 1.0, "method": "exact"}
    ranks, ties = _ranks(np.abs(x))
    w_plus = float(ranks[x > 0].sum())
    if not ties and n <= EXACT_MAX:
        null = _signed_rank_null(n)
        cdf = np.cumsum(null)
        w = round(w_plus)
        lower = float(cdf[w])
        upper = float(1.0 - cdf[w - 1]) if w > 0 else 1.0
        return {"n": n, "w_plus": w_plus, "p": min(1.0, 2.0 * min(lower, upper)), "method": "exact"}
    mean = n * (n + 1) / 4.0
    _, counts = np.unique(np.abs(x), return_counts=True)
    var = n * (n + 1) * (2 * n + 1) / 24.0 - float(np.sum(counts ** 3 - counts)) / 48.0
    z = (w_plus - mean) / math.sqrt(var) if var > 0 else 0.0
    return {"n": n, "w_plus": w_plus, "p": min(1.0, math.erfc(abs(z) / math.sqrt(2.0))), "method": "normal"}


def holm(pvalues) -> list[float]:
    """Holm-adjusted p-values, in the input order: ``p_(i) * (m - i + 1)``, made monotone."""
    p = np.asarray(pvalues, dtype=float)
    m = p.size
    order = np.argsort(p, kind="stable")
    adj = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        adj[i] = running
    return [float(v) for v in adj]


def worst_case_percentile(values, q, axis: int = 0) -> np.ndarray:
    """Percentiles ``q`` (0..100, scalar or sequence) of ``values`` along ``axis`` with a
    missing value (nan, or inf: no estimate) ranked as the worst, linear interpolation
    between order statistics: inf where the percentile falls on or between missing values
    (the quantity is unobservable there), the usual value elsewhere. Shape: ``q``'s, then the
    other axes (as ``np.percentile``)."""
    a = np.moveaxis(np.asarray(values, dtype=float), axis, 0)
    a = np.sort(np.where(np.isnan(a), np.inf, a), axis=0)       # inf (missing) last
    n = a.shape[0]
    if n == 0:
        raise ValueError("worst_case_percentile: no values")
    pos = np.asarray(q, dtype=float) / 100.0 * (n - 1)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, n - 1)
    w = (pos - lo).reshape(pos.shape + (1,) * (a.ndim - 1))
    v_lo, v_hi = a[lo], a[hi]
    missing = np.isinf(v_lo) | (np.isinf(v_hi) & (w > 0))
    with np.errstate(invalid="ignore"):           # inf - inf where missing: replaced below
        out = np.where(w > 0, v_lo + (v_hi - v_lo) * w, v_lo)
    return np.where(missing, np.inf, out)


def smallest_signed_rank_p(n: int) -> float:
    """The smallest two-sided p-value the exact signed-rank test can give on ``n`` non-zero
    pairs without ties (every sign alike: 2 P(W+ = 0) = 2^(1-n)); 1 for n = 0."""
    if n <= 0:
        return 1.0
    return min(1.0, 2.0 * float(_signed_rank_null(n)[0]))


def min_runs_for_significance(alpha: float = 0.05, comparisons: int = 1) -> int:
    """The fewest runs (pairs) at which a paired verdict can be significant at all: the
    smallest n with ``comparisons`` x :func:`smallest_signed_rank_p` (n) < ``alpha`` (Holm's
    adjusted p of the most significant of m comparisons is m p). 6 for one test at 5 %;
    fewer runs cannot refute anything, whatever the data."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"min_runs_for_significance: alpha must be in (0, 1), got {alpha!r}")
    m = max(1, int(comparisons))
    n = 1
    while m * smallest_signed_rank_p(n) >= alpha:
        n += 1
    return n


def paired_ratio(errors, baseline) -> np.ndarray:
    """Per-run ``e_s / e_b``; both infinite (no estimate either way) -> 1, only e_b -> 0."""
    e, b = np.asarray(errors, dtype=float), np.asarray(baseline, dtype=float)
    both = np.isinf(e) & np.isinf(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(both, 1.0, e / b)
    return np.where(np.isnan(r) & (e == 0) & (b == 0), 1.0, r)


def paired_comparison(errors, baseline, rng: np.random.Generator, n_boot: int = BOOTSTRAP) -> dict:
    """Paired statistics of per-run errors (m; inf = no estimate) against the baseline's.

    Keys: ``n``, ``median_ratio`` and ``median_ratio_ci`` (the order-statistic 95 % CI of the
    per-run ratios, :func:`median_ci`),
    ``median_difference`` / ``median_difference_ci`` (m), ``win_rate`` / ``win_rate_ci`` (exact:
    :func:`win_rate_ci`),
    ``wilcoxon_p`` (two-sided, on the log ratios) and ``wilcoxon_method``.
    """
    e = np.asarray(errors, dtype=float)
    b = np.asarray(baseline, dtype=float)
    if e.shape != b.shape or e.ndim != 1:
        raise ValueError("paired_comparison: errors and baseline must be 1-D arrays of the same length")
    e = np.where(np.isnan(e), np.inf, e)
    b = np.where(np.isnan(b), np.inf, b)
    ratio = paired_ratio(e, b)
    both = np.isinf(e) & np.isinf(b)
    with np.errstate(invalid="ignore"):
        diff = np.where(both, 0.0, e - b)
    win = np.where(e < b, 1.0, np.where(e == b, 0.5, 0.0))
    with np.errstate(divide="ignore"):
        log_ratio = np.log(ratio)
    test = wilcoxon_signed_rank(log_ratio)
    # a median between runs without an estimate on either side (-inf and +inf in the middle
    # of the differences) is undefined: nan, without numpy's warning for inf - inf
    with np.errstate(invalid="ignore"):
        med_ratio, med_diff = float(np.median(ratio)), float(np.median(diff))
        ratio_ci = median_ci(ratio, rng, n_boot)
        diff_ci = median_ci(diff, rng, n_boot)
    return {
        "n": int(e.size),
        "median_ratio": med_ratio,
        "median_ratio_ci": ratio_ci,
        "median_difference": med_diff,
        "median_difference_ci": diff_ci,
        "win_rate": float(np.mean(win)),
        "win_rate_ci": win_rate_ci(win, rng, n_boot),
        "wilcoxon_p": test["p"],
        "wilcoxon_method": test["method"],
    }


def verdict(ratio_ci, p_adjusted: float, alpha: float) -> str:
    """"lower" / "higher" when the CI of the median ratio excludes 1 on that side *and* the
    (multiplicity-adjusted) p-value is below ``alpha``; else "not significant"."""
    lo, hi = ratio_ci
    if p_adjusted < alpha and hi < 1.0:
        return "lower"
    if p_adjusted < alpha and lo > 1.0:
        return "higher"
    return "not significant"


def steps_to_accuracy(errors, level: float) -> np.ndarray:
    """Per run (rows of ``errors``, (runs, steps), m), the first step (1-based) from which
    the error stays <= ``level`` to the last step; inf when the last step is above it."""
    e = np.asarray(errors, dtype=float)
    above = ~(e <= level)                       # nan (no estimate) counts as above
    steps = e.shape[1]
    last_above = np.where(above.any(axis=1), steps - 1 - np.argmax(above[:, ::-1], axis=1), -1)
    return np.where(last_above == steps - 1, np.inf, last_above + 2.0)


def nees_test(nees, dim: int = 2, alpha: float = 0.05) -> dict:
    """Chi-square consistency test of NEES values over independent runs (nan = no covariance,
    left out and counted). Under a right covariance, ``sum NEES ~ chi^2(n dim)``.

    Keys: ``n`` (finite values), ``missing``, ``mean``, ``band`` (the two-sided 1 - alpha band
    of the mean NEES for n runs), ``p_over`` = P(sum at least this large) (small: the
    covariance is too small, overconfident), ``p_under`` = P(sum at most this large),
    ``p`` (two-sided), ``verdict``: "consistent" | "overconfident" | "underconfident" |
    "no estimate" (n = 0).
    """
    v = np.asarray(nees, dtype=float).ravel()
    fin = v[np.isfinite(v)]
    n = int(fin.size)
    out = {"n": n, "missing": int(v.size - n), "mean": math.nan, "band": (math.nan, math.nan),
           "p_over": math.nan, "p_under": math.nan, "p": math.nan, "verdict": "no estimate"}
    if n == 0:
        return out
    dof = n * dim
    total = float(np.sum(fin))
    p_under, p_over = chi2_tails(total, dof)
    out.update(mean=total / n, band=(chi2_quantile(alpha / 2, dof) / n, chi2_quantile(1 - alpha / 2, dof) / n),
               p_over=p_over, p_under=p_under, p=min(1.0, 2.0 * min(p_over, p_under)))
    out["verdict"] = ("overconfident" if p_over < alpha / 2 else "underconfident" if p_under < alpha / 2
                      else "consistent")
    return out


__all__ = ["BOOTSTRAP", "EXACT_MAX", "MIN_CI_RUNS", "P95_CI_RUNS", "bootstrap_ci", "median_ci", "median_ci_coverage", "mean_ci", "quantile_ci",
           "quantile_ci_coverage", "quantile_ci_ranks", "clopper_pearson", "holm",
           "min_runs_for_quantile_ci", "min_runs_for_quantile_ends", "min_runs_for_significance", "nees_test", "paired_comparison", "paired_ratio", "smallest_signed_rank_p",
           "steps_to_accuracy", "verdict", "wilcoxon_signed_rank", "win_rate_ci",
           "worst_case_percentile"]
