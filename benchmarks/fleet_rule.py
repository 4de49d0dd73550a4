"""What the fleet rule is worth: a fleet's vehicles seeing each other's targets, or planning alone.

    python benchmarks/fleet_rule.py [--scenario examples/scenarios/fleet-3.toml] [--runs 30]
                                    [--strategies identification-d,posterior-d] [--seed 0] [--jobs 2]

Runs each strategy on a fleet's scenario twice, under the same noise run by run
(``sim.compare_run.simulate_run``, vehicle v of run i seeded ``vehicle_seed(seed, i, v)``): with
the service's rule (each vehicle plans seeing the targets of the vehicles that decided
before it in the round, ``pending``) and with those targets ignored (``RunSpec.share_targets
= False``: each vehicle plans as if alone on the shared estimate; a measurement, no rule the
service runs). One JSON line: per strategy and checkpoint (steps/3, 2 steps/3, steps: the
comparison's), the median error of each (m), the paired median per-run ratio shared / alone
with its order-statistic 95 % CI, the win rate of the shared rule, the two-sided Wilcoxon
signed-rank p, Holm-adjusted over the strategies at that checkpoint, and the verdict
("lower": the fleet rule localises better; CI excludes 1 and p (Holm) < 0.05); and per
strategy the closest pair of vehicles at the last step, median over runs, in steps, with
each rule (``closest_pair_final_steps``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from robustloc.sim.compare import run_specs
from robustloc.sim.compare_run import COLUMNS, RunSpec
from robustloc.sim.report import ALPHA, checkpoints
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.stats import holm, paired_comparison, verdict
from robustloc.sim.strategies import parse_strategies

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fleet_spacing import closest_pairs  # noqa: E402

FLEET_3 = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "fleet-3.toml"


def _r(v, nd=4):
    return None if v is None or not np.isfinite(v) else round(float(v), nd)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(FLEET_3))
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--steps", type=int, default=None, help="default: the scenario's")
    ap.add_argument("--strategies", default="identification-d,posterior-d")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    if args.runs < 2 or args.jobs < 1:
        ap.error("--runs must be at least 2 and --jobs at least 1")
    scn = load_scenario(args.scenario)
    if scn.n_vehicles < 2:
        ap.error(f"scenario {scn.name} has one vehicle: the fleet rule needs several")
    steps = args.steps or scn.steps
    names = parse_strategies(args.strategies)
    specs = [RunSpec(scn, s, "graph", i, args.seed, steps, share_targets=shared)
             for s in names for shared in (True, False) for i in range(args.runs)]
    t0 = time.perf_counter()
    results = run_specs(specs, args.jobs)
    wall = time.perf_counter() - t0
    error = COLUMNS.index("error")
    rng = np.random.default_rng(np.random.SeedSequence([args.seed, 0xF1EE7]))
    out: dict = {s: {} for s in names}
    for cp in checkpoints(steps):
        err = np.array([res.rows[cp - 1][error] for res in results], dtype=float).reshape(len(names), 2, args.runs)
        err = np.where(np.isfinite(err), err, np.inf)       # no estimate ranks as the worst error
        raw = {s: paired_comparison(err[j, 0], err[j, 1], rng) for j, s in enumerate(names)}
        for j, (s, p_holm) in enumerate(zip(names, holm([raw[s]["wilcoxon_p"] for s in names]))):
            p = raw[s]
            out[s][str(cp)] = {"median_error_shared": _r(np.median(err[j, 0]), 7),
                               "median_error_alone": _r(np.median(err[j, 1]), 7),
                               "median_ratio": _r(p["median_ratio"], 3),
                               "median_ratio_ci": [_r(v, 3) for v in p["median_ratio_ci"]],
                               "win_rate": _r(p["win_rate"], 3), "wilcoxon_p_holm": _r(p_holm, 6),
                               "verdict": verdict(p["median_ratio_ci"], p_holm, ALPHA)}
    for s in names:
        out[s]["closest_pair_final_steps"] = {}
        for shared, label in ((True, "shared"), (False, "alone")):
            gaps = closest_pairs(p for res in results if res.spec.strategy == s and res.spec.share_targets == shared
                                 for p in res.paths)
            out[s]["closest_pair_final_steps"][label] = _r(np.median([g[-1] for g in gaps.values()]) / scn.step, 3)
    print(json.dumps({"scenario": scn.name, "vehicles": scn.n_vehicles, "runs": args.runs, "steps": steps,
                      "seed": args.seed, "jobs": args.jobs, "wall_seconds": round(wall, 1),
                      "shared_vs_alone": out}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
