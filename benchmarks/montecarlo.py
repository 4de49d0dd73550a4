"""Monte Carlo harness throughput: runs per second per strategy, one core and two (issue 7 item 4).

    python benchmarks/montecarlo.py [--runs 6] [--steps 120] [--estimator graph] [--scenario paper-2016]

For each strategy, times ``--runs`` runs of ``robustloc compare``'s simulation
(:func:`robustloc.sim.compare_run.simulate_run`, 360 candidates + refinement) in this
process (1 core), then the same runs on a pool of two spawned workers started once
(2 cores; pool start-up is not counted). Prints a table and, as the last line, one JSON
object ``{"runs_per_s_1": {...}, "runs_per_s_2": {...}, "total_runs_per_s_1", "total_runs_per_s_2",
"speedup_2_vs_1", "full_default_estimate_s"}`` where the estimate is the wall time of the
full default comparison (all strategies, 200 runs) at the measured two-core rate.
The machine is shared: read ratios, not absolute times.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import time

from robustloc.sim.compare_run import RunSpec, simulate_run
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.strategies import STRATEGIES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=6)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--estimator", default="graph")
    ap.add_argument("--scenario", default="paper-2016")
    args = ap.parse_args()
    scn = load_scenario(args.scenario)

    def specs(name):
        return [RunSpec(scn, name, args.estimator, i, 0, args.steps) for i in range(args.runs)]

    one, two = {}, {}
    for name in STRATEGIES:
        t0 = time.perf_counter()
        for spec in specs(name):
            simulate_run(spec)
        one[name] = args.runs / (time.perf_counter() - t0)
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        pool.map(simulate_run, specs("random")[:2])          # warm the workers (imports)
        for name in STRATEGIES:
            t0 = time.perf_counter()
            pool.map(simulate_run, specs(name), chunksize=1)
            two[name] = args.runs / (time.perf_counter() - t0)
    tot1 = len(STRATEGIES) / sum(1.0 / v for v in one.values())
    tot2 = len(STRATEGIES) / sum(1.0 / v for v in two.values())
    print(f"machine: {platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}, "
          f"load avg {os.getloadavg()[0]:.2f} (shared)")
    print(f"{args.scenario}, {args.estimator} estimator, {args.runs} runs x {args.steps} steps per strategy")
    print(f"{'strategy':<22}{'runs/s 1 core':>15}{'runs/s 2 cores':>16}{'ratio':>8}")
    for name in STRATEGIES:
        print(f"{name:<22}{one[name]:>15.2f}{two[name]:>16.2f}{two[name] / one[name]:>8.2f}")
    print(f"{'all (harmonic)':<22}{tot1:>15.2f}{tot2:>16.2f}{tot2 / tot1:>8.2f}")
    full = 200 * len(STRATEGIES) / tot2 * (120 / args.steps)
    print(f"full default comparison ({len(STRATEGIES)} x 200 runs x 120 steps) at the 2-core rate, estimated: ~{full:.0f} s")
    print(json.dumps({"runs_per_s_1": {k: round(v, 3) for k, v in one.items()},
                      "runs_per_s_2": {k: round(v, 3) for k, v in two.items()},
                      "total_runs_per_s_1": round(tot1, 3), "total_runs_per_s_2": round(tot2, 3),
                      "speedup_2_vs_1": round(tot2 / tot1, 3), "full_default_estimate_s": round(full, 1),
                      "estimator": args.estimator, "steps": args.steps, "runs": args.runs}))


if __name__ == "__main__":
    main()
