"""Coverage of the 95 % CIs of a median that ``robustloc compare`` could report: the percentile
bootstrap (``stats.bootstrap_ci(x, np.median, ...)``, 2000 resamples) and the order-statistic
interval (``stats.median_ci``), on data sets of n independent values from a few distributions.

    python benchmarks/median_ci.py [--sets 2000] [--sizes 6,8,10,20,40,200] [--seed 0]

Per distribution and n: the fraction of ``--sets`` data sets whose interval held the true
median (a 95 % interval: at least 0.95, up to the Monte Carlo error, sd about 0.005 at 2000
sets), and the order-statistic interval's exact coverage 1 - 2 P(B <= l - 1), B ~ Binomial(n,
1/2), which is the same for every continuous distribution. Last, one JSON line of them all.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from robustloc.sim.stats import bootstrap_ci, median_ci, median_ci_coverage

#: name -> (draw n values, true median)
DISTRIBUTIONS = {
    "lognormal": (lambda rng, n: rng.lognormal(0.0, 1.0, n), 1.0),
    "exponential": (lambda rng, n: rng.exponential(1.0, n), math.log(2.0)),
    "uniform": (lambda rng, n: rng.uniform(0.0, 1.0, n), 0.5),
    "student-t2": (lambda rng, n: rng.standard_t(2.0, n), 0.0),
}


def coverage(draw, truth: float, n: int, sets: int, seed: int) -> tuple[float, float]:
    """(bootstrap, order-statistic) fraction of ``sets`` data sets of ``n`` values whose CI holds ``truth``."""
    data = np.random.default_rng(np.random.SeedSequence([seed, n]))
    boot_rng, exact_rng = np.random.default_rng(1), np.random.default_rng(2)
    hits = np.zeros(2)
    for _ in range(sets):
        x = draw(data, n)
        for k, (lo, hi) in enumerate((bootstrap_ci(x, np.median, boot_rng), median_ci(x, exact_rng))):
            hits[k] += lo <= truth <= hi
    return float(hits[0] / sets), float(hits[1] / sets)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=2000)
    ap.add_argument("--sizes", default="6,8,10,20,40,200")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    out = {"sets": args.sets, "exact": {n: round(median_ci_coverage(n), 4) for n in sizes}}
    print(f"{'distribution':12s} {'n':>4s} {'bootstrap':>9s} {'order-stat':>10s} {'exact':>6s}")
    for name, (draw, truth) in DISTRIBUTIONS.items():
        out[name] = {}
        for n in sizes:
            boot, exact = coverage(draw, truth, n, args.sets, args.seed)
            out[name][n] = {"bootstrap": boot, "order_statistic": exact}
            print(f"{name:12s} {n:4d} {boot:9.3f} {exact:10.3f} {out['exact'][n]:6.3f}", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
