"""Is the look-ahead's horizon what limits the expected family? Paired runs at other horizons.

    python benchmarks/horizon.py [--runs 20] [--seed 0] [--horizons 20,60] [--rule expected-d]

Runs ``--rule`` (a look-ahead or expected rule, trap guard off) on paper-2016 with its leg
of ``graphs.policy.LOOKAHEAD_HORIZON`` bearings set to each of ``--horizons`` in turn (a
diagnostic: a rule name fixes the horizon everywhere else), paired run by run with
identification-d under the same noise (``sim.compare_run.simulate_run``, seed ``[seed, run]``).
One JSON line per horizon: the median per-run error ratio at the last step with its
bootstrap 95 % CI, the win rate, divergent runs (final error > 0.5 m), the mean NEES and the
mean final distance to the source, m (the initial range is 1 m).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from robustloc.graphs import policy
from robustloc.sim.compare_run import COLUMNS, RunSpec, simulate_run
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
    scn = load_scenario("paper-2016")
    base = np.array([final(RunSpec(scn, "identification-d", "graph", i, args.seed, args.steps, False))[0]
                     for i in range(args.runs)])
    rng = np.random.default_rng(0)
    for h in (int(t) for t in args.horizons.split(",")):
        policy.LOOKAHEAD_HORIZON = h
        res = np.array([final(RunSpec(scn, args.rule, "graph", i, args.seed, args.steps, False))
                        for i in range(args.runs)])
        p = paired_comparison(res[:, 0], base, rng)
        nees = res[:, 1][np.isfinite(res[:, 1])]
        print(json.dumps({"rule": args.rule, "horizon": h, "runs": args.runs, "seed": args.seed,
                          "median_ratio": round(p["median_ratio"], 3),
                          "median_ratio_ci": [round(v, 3) for v in p["median_ratio_ci"]],
                          "win_rate": round(p["win_rate"], 3),
                          "divergent": int(np.sum(~np.isfinite(res[:, 0]) | (res[:, 0] > 0.5))),
                          "nees": round(float(np.mean(nees)), 2) if nees.size else math.nan,
                          "final_distance": round(float(np.mean(res[:, 2])), 3)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
