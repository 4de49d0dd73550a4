"""Coverage of every 95 % CI ``robustloc compare`` reports, and the error rates of its paired
verdict, on synthetic data sets like the comparison's (per-run errors: lognormal, exponential,
heavy-tailed; pairs of errors correlated through the shared noise of a run).

    python benchmarks/ci_coverage.py [--sets 1000] [--sizes 4,10,20,50,200] [--seed 0]
                                     [--intervals median,mean,p95,paired,verdict]

Per interval, distribution and n: the fraction of ``--sets`` data sets whose interval held the
true value (a 95 % interval: at least 0.95 up to the Monte Carlo error, sd about 0.007 at 1000
sets), the report's interval beside the one it had before:

- median: percentile bootstrap / order-statistic (``stats.median_ci``), with the latter's exact
  coverage (the same for every continuous distribution);
- mean: percentile bootstrap / studentized bootstrap (``stats.mean_ci``);
- p95 (95th percentile): percentile bootstrap (of ``report._p95``, computed at every n although
  the report printed none below 59 values) / order-statistic (``stats.quantile_ci``), with the
  latter's exact coverage; below 72 values its upper end is unbounded (inf);
- paired (``stats.paired_comparison`` of a strategy against a baseline, correlated pairs): the
  median ratio's and median difference's order-statistic CIs and the win rate's exact one;
- verdict: how often one comparison (no Holm adjustment) is called "lower" / "higher" at a true
  median ratio of 1 (the error of the first kind, at most 2.5 % a side) and of 0.7 (power),
  and, beside it, how often the Wilcoxon p alone is below 0.05.

A method that gives no interval at an n (too few values) has coverage null, "none". Truths of the paired models are
taken from 4 million pairs of the same model. Last, one JSON line of them all.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics

import numpy as np

from robustloc.sim.report import _p95
from robustloc.sim.stats import (bootstrap_ci, mean_ci, median_ci, paired_comparison, quantile_ci,
                                 quantile_ci_coverage, verdict)

_Z = statistics.NormalDist()


def _abs_t2_quantile(q: float) -> float:
    """q-quantile of |T|, T Student-t with 2 dof (P(|T| <= t) = t / sqrt(2 + t^2))."""
    return q * math.sqrt(2.0) / math.sqrt(1.0 - q * q)


#: one-sample distributions: name -> (draw n values, median, mean, 95th percentile)
DISTRIBUTIONS = {
    "lognormal": (lambda rng, n: rng.lognormal(0.0, 1.0, n), 1.0, math.exp(0.5), math.exp(_Z.inv_cdf(0.95))),
    "lognormal-0.5": (lambda rng, n: rng.lognormal(0.0, 0.5, n), 1.0, math.exp(0.125),
                      math.exp(0.5 * _Z.inv_cdf(0.95))),
    "exponential": (lambda rng, n: rng.exponential(1.0, n), math.log(2.0), 1.0, -math.log(0.05)),
    "normal": (lambda rng, n: rng.normal(1.0, 0.1, n), 1.0, 1.0, 1.0 + 0.1 * _Z.inv_cdf(0.95)),
    "abs-student-t2": (lambda rng, n: np.abs(rng.standard_t(2.0, n)), _abs_t2_quantile(0.5), math.sqrt(2.0),
                       _abs_t2_quantile(0.95)),
}


def _pairs(kind: str, rng: np.random.Generator, n: int, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """n pairs (strategy, baseline) of errors of a paired model whose median ratio is about ``ratio``
    (exactly, except "divergent", whose truth is the Monte Carlo one):

    - "lognormal": log errors normal, sd 1, correlated 0.8 (the shared noise of a run);
    - "heavy": log errors Student-t with 3 dof, correlated 0.5;
    - "skewed": the log ratio skewed (exp(Z) - 1 scaled, median 0 before the shift): the
      Wilcoxon test is of its pseudo-median, not its median;
    - "divergent": "lognormal" with 10 % of the strategy's runs and 5 % of the baseline's
      without an estimate (inf), some of them in the same run (a ratio 1, a tie)."""
    if kind in ("lognormal", "divergent", "skewed"):
        z1, z2 = rng.standard_normal(n), rng.standard_normal(n)
        rho = 0.8
    elif kind == "heavy":
        z1, z2 = rng.standard_t(3.0, n), rng.standard_t(3.0, n)
        rho = 0.5
    else:
        raise ValueError(kind)
    log_b = z1
    if kind == "skewed":
        log_r = 0.5 * (np.exp(z2) - 1.0) + math.log(ratio)
    else:
        log_r = (rho - 1.0) * z1 + math.sqrt(1.0 - rho * rho) * z2 + math.log(ratio)
    e_b = np.exp(log_b)
    e_s = np.exp(log_b + log_r)
    if kind == "divergent":
        u = rng.random(n)
        e_s = np.where(u < 0.10, np.inf, e_s)
        e_b = np.where((u < 0.03) | (u > 0.98), np.inf, e_b)
    return e_s, e_b


PAIRED = ("lognormal", "heavy", "skewed", "divergent")


def _paired_truth(kind: str, ratio: float, seed: int) -> dict:
    """The paired model's median ratio, median difference and win rate (ties half), from 4e6 pairs."""
    e_s, e_b = _pairs(kind, np.random.default_rng(np.random.SeedSequence([seed, 7])), 4_000_000, ratio)
    both = np.isinf(e_s) & np.isinf(e_b)
    with np.errstate(invalid="ignore"):
        r = np.where(both, 1.0, e_s / e_b)
        d = np.where(both, 0.0, e_s - e_b)
    win = np.where(e_s < e_b, 1.0, np.where(e_s == e_b, 0.5, 0.0))
    return {"median_ratio": float(np.median(r)), "median_difference": float(np.median(d)),
            "win_rate": float(np.mean(win))}


def _round(v: float) -> float | None:
    return None if math.isnan(v) else round(v, 4)


def _held(ci, truth: float) -> bool:
    lo, hi = ci
    return bool(lo <= truth <= hi)          # nan (no interval) holds nothing


def _fractions(hits: dict, given: dict, sets: int) -> dict:
    """method -> fraction of the data sets whose interval held the truth; None where the method
    gave no interval for any of them (too few values)."""
    return {k: round(hits[k] / sets, 4) if given[k] else None for k in hits}


def _line(head: str, fractions: dict) -> str:
    return head + " " + " ".join(f"{k} {'none' if v is None else f'{v:.3f}'}" for k, v in fractions.items())


def one_sample(which: str, sizes, sets: int, seed: int) -> dict:
    """Coverage of the median's, mean's or p95's intervals: name -> n -> {method: fraction}."""
    out: dict = {}
    for name, (draw, median, mean, p95) in DISTRIBUTIONS.items():
        out[name] = {}
        for n in sizes:
            data = np.random.default_rng(np.random.SeedSequence([seed, n, len(name)]))
            rng = np.random.default_rng(1)
            hits, given = {}, {}
            for _ in range(sets):
                x = draw(data, n)
                if which == "median":
                    cis = {"bootstrap": bootstrap_ci(x, np.median, rng), "order_statistic": median_ci(x, rng)}
                    truth = median
                elif which == "mean":
                    cis = {"bootstrap": bootstrap_ci(x, np.mean, rng), "studentized": mean_ci(x, rng)}
                    truth = mean
                else:
                    cis = {"bootstrap": bootstrap_ci(x, _p95, rng, min_n=1), "order_statistic": quantile_ci(x, 0.95, rng)}
                    truth = p95
                for k, ci in cis.items():
                    hits[k] = hits.get(k, 0) + _held(ci, truth)
                    given[k] = given.get(k, 0) + (not math.isnan(ci[0]))
            out[name][n] = _fractions(hits, given, sets)
            print(_line(f"{which:7s} {name:15s} {n:4d}", out[name][n]), flush=True)
    return out


def paired(sizes, sets: int, seed: int, ratio: float = 0.7) -> dict:
    """Coverage of the paired intervals: model -> n -> {quantity: fraction}."""
    out: dict = {}
    for kind in PAIRED:
        truth = _paired_truth(kind, ratio, seed)
        out[kind] = {"truth": {k: round(v, 5) for k, v in truth.items()}}
        for n in sizes:
            data = np.random.default_rng(np.random.SeedSequence([seed, n, 11, len(kind)]))
            rng = np.random.default_rng(2)
            hits, given = dict.fromkeys(truth, 0), dict.fromkeys(truth, 0)
            for _ in range(sets):
                p = paired_comparison(*_pairs(kind, data, n, ratio), rng)
                for k in truth:
                    hits[k] += _held(p[k + "_ci"], truth[k])
                    given[k] += not math.isnan(p[k + "_ci"][0])
            out[kind][n] = _fractions(hits, given, sets)
            print(_line(f"paired  {kind:15s} {n:4d}", out[kind][n]), flush=True)
    return out


def verdicts(sizes, sets: int, seed: int, alpha: float = 0.05) -> dict:
    """Fractions of data sets called "lower" / "higher", and with the Wilcoxon p alone below
    ``alpha``: model -> true median ratio -> n -> {...}."""
    out: dict = {}
    for kind in ("lognormal", "heavy", "skewed"):
        out[kind] = {}
        for ratio in (1.0, 0.7):
            out[kind][ratio] = {}
            for n in sizes:
                data = np.random.default_rng(np.random.SeedSequence([seed, n, 13, len(kind), int(ratio * 10)]))
                rng = np.random.default_rng(3)
                count = {"lower": 0, "higher": 0, "wilcoxon_p_below": 0}
                for _ in range(sets):
                    p = paired_comparison(*_pairs(kind, data, n, ratio), rng)
                    v = verdict(p["median_ratio_ci"], p["wilcoxon_p"], alpha)
                    if v != "not significant":
                        count[v] += 1
                    count["wilcoxon_p_below"] += p["wilcoxon_p"] < alpha
                out[kind][ratio][n] = {k: round(c / sets, 4) for k, c in count.items()}
                print(_line(f"verdict {kind:9s} ratio {ratio:.1f} {n:4d}", out[kind][ratio][n]), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=1000)
    ap.add_argument("--sizes", default="4,10,20,50,200")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--intervals", default="median,mean,p95,paired,verdict")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    which = args.intervals.split(",")
    unknown = set(which) - {"median", "mean", "p95", "paired", "verdict"}
    if unknown:
        ap.error(f"--intervals: unknown {', '.join(sorted(unknown))}")
    out: dict = {"sets": args.sets, "sizes": sizes,
                 "exact": {q: {n: _round(quantile_ci_coverage(n, p)) for n in sizes}
                           for q, p in (("median", 0.5), ("p95", 0.95))}}
    for w in which:
        if w in ("median", "mean", "p95"):
            out[w] = one_sample(w, sizes, args.sets, args.seed)
        elif w == "paired":
            out[w] = paired(sizes, args.sets, args.seed)
        else:
            out[w] = verdicts(sizes, args.sets, args.seed)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
