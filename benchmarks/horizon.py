"""Is the look-ahead's horizon what limits the expected family? Paired runs at other horizons.

    python benchmarks/horizon.py [--runs 20] [--seed 0] [--horizons 20,60] [--rule expected-d]

Runs ``--rule`` (a look-ahead or expected rule, trap guard off) on paper-2016 with its leg
of ``graphs.policy.Rule.horizon`` bearings set to each of ``--horizons`` in turn
(``RunSpec.horizon``; a diagnostic: a rule name fixes the horizon everywhere else), paired run by run with
identification-d under the same noise (``sim.compare_run.simulate_run``, seed ``[seed, run]``).
One JSON line per horizon: the median per-run error ratio at the last step with its
order-statistic 95 % CI, the win rate, divergent runs (final error > 0.5 m,
``sim.report.divergence_threshold`` of paper-2016), the mean NEES and the
mean final distance to the source, m (the initial range is 1 m).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from robustloc.errors import RobustlocError
from robustloc.graphs import policy
from robustloc.sim.compare_run import COLUMNS, RunSpec, simulate_run
from robustloc.sim.report import divergence_threshold
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.stats import paired_comparison


def final(spec: RunSpec) -> tuple[float, float, float]:
    """(error, NEES, distance) at the last step of one run."""
    row = simulate_run(spec).rows[-1]
    return tuple(float(row[COLUMNS.index(c)]) for c in ("error", "nees", "distance"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--horizons", default="20,60")
    ap.add_argument("--rule", default="expected-d")
    args = ap.parse_args(argv)
    try:        # every horizon a rule takes, before any work
        horizons = [int(t) for t in args.horizons.split(",")]
        for h in horizons:
            policy.parse_rule(args.rule, guard=False, horizon=h)
    except (ValueError, RobustlocError) as exc:
        ap.error(f"--rule {args.rule} --horizons {args.horizons}: {exc}")
    if args.runs < 1 or args.steps < 1:
        ap.error("--runs and --steps must be at least 1")
    scn = load_scenario("paper-2016")
    base = np.array([final(RunSpec(scn, "identification-d", "graph", i, args.seed, args.steps, False))[0]
                     for i in range(args.runs)])
    threshold = divergence_threshold(scn.initial_range, scn.step)   # as the comparison counts "divergent"
    for h in horizons:
        rng = np.random.default_rng(0)      # each horizon's bootstrap its own: a row does not depend on the order
        res = np.array([final(RunSpec(scn, args.rule, "graph", i, args.seed, args.steps, False, horizon=h))
                        for i in range(args.runs)])
        p = paired_comparison(res[:, 0], base, rng)
        nees = res[:, 1][np.isfinite(res[:, 1])]
        print(json.dumps({"rule": args.rule, "horizon": h, "runs": args.runs, "seed": args.seed,
                          "median_ratio": round(p["median_ratio"], 3),
                          "median_ratio_ci": [round(v, 3) for v in p["median_ratio_ci"]],
                          "win_rate": round(p["win_rate"], 3),
                          "divergent": int(np.sum(~np.isfinite(res[:, 0]) | (res[:, 0] > threshold))),
                          "nees": round(float(np.mean(nees)), 2) if nees.size else math.nan,
                          "final_distance": round(float(np.mean(res[:, 2])), 3)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
