"""How often iSAM2 relinearises the window's factors: updates, batch steps, linearisations.

    python benchmarks/linearisations.py [--runs 3] [--steps 120] [--scenario paper-2016]
                                        [--strategies straight,identification-d,posterior-d]

For each strategy, runs ``--runs`` runs of ``robustloc compare``'s simulation
(:func:`robustloc.sim.compare_run.simulate_run`, seed 0) with the two Python factors'
residual functions (``factors.odometry_error``, ``factors.azimuth_error``) counted and
``ISAM2Result.getBatchReorderTriggered()`` read after each update. GTSAM's iSAM2
re-eliminates the whole graph, relinearising every factor, whenever an update touches 65 %
or more of the variables (a constant of ISAM2.cpp): in a short window that is most
updates. Prints a table and, last, one JSON line ``{strategy: {"updates", "batch_steps",
"odometry_linearisations", "bearing_linearisations", "linearisations_per_update",
"batch_share"}}`` (per run, averaged). Counts, not times: they do not depend on the machine.
"""

from __future__ import annotations

import argparse
import collections
import json

from robustloc.graphs import factors
from robustloc.graphs.estimator import GraphEstimator
from robustloc.sim.compare_run import RunSpec, simulate_run
from robustloc.sim.scenarios import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--scenario", default="paper-2016")
    ap.add_argument("--strategies", default="straight,identification-d,posterior-d")
    args = ap.parse_args()
    if args.runs < 1 or args.steps < 3:
        ap.error("--runs must be at least 1 and --steps at least 3")
    scn = load_scenario(args.scenario)
    count: collections.Counter = collections.Counter()
    odometry, azimuth, commit = factors.odometry_error, factors.azimuth_error, GraphEstimator._commit

    def counted_odometry(*a, **k):
        count["odometry"] += 1
        return odometry(*a, **k)

    def counted_azimuth(*a, **k):
        count["bearing"] += 1
        return azimuth(*a, **k)

    def counted_commit(self, *a, **k):
        commit(self, *a, **k)
        count["updates"] += 1
        count["batch"] += bool(self._smoother.getISAM2Result().getBatchReorderTriggered())

    factors.odometry_error, factors.azimuth_error = counted_odometry, counted_azimuth
    GraphEstimator._commit = counted_commit
    out = {}
    try:
        for name in [s.strip() for s in args.strategies.split(",") if s.strip()]:
            count.clear()
            for run in range(args.runs):
                simulate_run(RunSpec(scn, name, "graph", run, 0, args.steps))
            n = args.runs
            out[name] = {"updates": count["updates"] / n, "batch_steps": count["batch"] / n,
                         "odometry_linearisations": count["odometry"] / n, "bearing_linearisations": count["bearing"] / n,
                         "linearisations_per_update": round((count["odometry"] + count["bearing"]) / count["updates"], 2),
                         "batch_share": round(count["batch"] / count["updates"], 3)}
    finally:
        factors.odometry_error, factors.azimuth_error = odometry, azimuth
        GraphEstimator._commit = commit
    print(f"{args.scenario}, {args.runs} runs x {args.steps} steps, seed 0 (per run)")
    print(f"{'strategy':<20} {'updates':>8} {'batch':>7} {'odometry':>9} {'bearing':>8} {'per update':>11}")
    for name, r in out.items():
        print(f"{name:<20} {r['updates']:>8.1f} {r['batch_steps']:>7.1f} {r['odometry_linearisations']:>9.1f} "
              f"{r['bearing_linearisations']:>8.1f} {r['linearisations_per_update']:>11.2f}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
