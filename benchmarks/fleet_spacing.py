"""What a fleet's spacing costs: closely started robots against spread ones and one robot.

    python benchmarks/fleet_spacing.py [--close out/fleet-3-close --spread out/fleet-3 --one out/fleet-1]
                                       [--runs 30] [--jobs 2]

Without a directory, runs that comparison itself first (``sim.compare.compare``, ``--runs``,
``--jobs``, the five strategies below, seed 0, into a temporary directory): fleet-3-close,
fleet-3 and paper-2016.

Reads three ``robustloc compare`` output directories of the same strategies, runs and seed
(a fleet's run i: vehicle 1 meets the one-robot run i's noise, ``sim.compare_run.vehicle_seed``):
``--close`` and ``--spread`` two fleets' (runs.csv, paths.csv), ``--one`` one robot's
(runs.csv). One JSON line: per strategy and checkpoint (steps/3, 2 steps/3, steps: the
comparison's), each error median (m) and the paired comparisons close / one, close / spread
and spread / one (sim.stats.paired_comparison: median per-run ratio with its order-statistic 95 %
CI, win rate, Wilcoxon p Holm-adjusted over the strategies at that checkpoint, verdict); per
strategy from paths.csv the closest pair of the close fleet (median over runs, in steps of
``--scenario``, the close fleet's) at its start and steps 1, 10, steps/3 and steps and its
minimum over the run, and whether anything degenerated
(a missing or non-finite estimate, estimator failures or exceptions, planner errors, from
summary.json).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from robustloc.sim.compare import compare
from robustloc.sim.report import ALPHA, checkpoints
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.stats import holm, paired_comparison, verdict


def _r(v, nd=4):
    return None if v is None or not np.isfinite(v) else round(float(v), nd)


def errors(out: Path) -> dict[tuple[str, int, int], float]:
    """(strategy, run, step) -> the fleet's (or robot's) source error, m (inf: no estimate)."""
    with open(out / "runs.csv", newline="") as fh:
        return {(r["strategy"], int(r["run"]), int(r["step"])): float(r["error"]) if r["error"] != "nan" else math.inf
                for r in csv.DictReader(fh)}


def closest_pairs(paths) -> dict[tuple[str, int], np.ndarray]:
    """(strategy, run) -> the smallest pairwise distance between the vehicles at each step, m,
    of path rows in sim.compare_run.PATH_COLUMNS order (strategy, run, step, vehicle, robot_x,
    robot_y, ...)."""
    pos: dict[tuple[str, int, int], list] = defaultdict(list)
    for row in paths:
        pos[row[0], int(row[1]), int(row[2])].append((float(row[4]), float(row[5])))
    per_run: dict[tuple[str, int], dict[int, float]] = defaultdict(dict)
    for (s, run, step), pts in pos.items():
        per_run[s, run][step] = min(math.dist(a, b) for a, b in itertools.combinations(pts, 2))
    return {k: np.array([v[step] for step in sorted(v)]) for k, v in per_run.items()}


def read_paths(out: Path):
    """paths.csv's rows, in PATH_COLUMNS order."""
    with open(out / "paths.csv", newline="") as fh:
        reader = csv.reader(fh)
        next(reader)
        yield from reader


def degenerate(out: Path) -> dict[str, dict[str, int]]:
    summary = json.loads((out / "summary.json").read_text())
    keys = ("missing_estimates", "estimator_failures", "estimator_exceptions", "planner_errors")
    return {s: {k: int(v[k]) if not isinstance(v[k], dict) else int(sum(v[k].values())) for k in keys}
            for s, v in summary["strategies"].items()}


SCENARIOS = Path(__file__).resolve().parents[1] / "examples" / "scenarios"
STRATEGIES = "identification-d,posterior-d,adaptive-d,straight,random"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--close", type=Path, help="compare output of the close fleet")
    ap.add_argument("--spread", type=Path, help="compare output of the spread fleet")
    ap.add_argument("--one", type=Path, help="compare output of one robot")
    ap.add_argument("--scenario", default=str(SCENARIOS / "fleet-3-close.toml"), help="the close fleet's (its step)")
    ap.add_argument("--runs", type=int, default=30, help="of a comparison run here")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="of the bootstrap")
    args = ap.parse_args(argv)
    if args.runs < 2 or args.jobs < 1:
        ap.error("--runs must be at least 2 and --jobs at least 1")
    with tempfile.TemporaryDirectory() as tmp:
        for name, scenario in (("close", args.scenario), ("spread", str(SCENARIOS / "fleet-3.toml")),
                               ("one", "paper-2016")):
            if getattr(args, name) is None:
                setattr(args, name, compare(scenario, runs=args.runs, strategies=STRATEGIES, jobs=args.jobs,
                                            out=Path(tmp) / name, figures=False).out)
        return report(args)


def report(args) -> int:
    close, spread, one = (errors(d) for d in (args.close, args.spread, args.one))
    names = sorted({k[0] for k in close}, key=[k[0] for k in close].index)
    runs = sorted({k[1] for k in close})
    steps = max(k[2] for k in close)
    scn = load_scenario(args.scenario)
    rng = np.random.default_rng(np.random.SeedSequence([args.seed, 0x5BACE]))
    out: dict = {s: {"errors": {}} for s in names}
    pairs = {"close_vs_one": (close, one), "close_vs_spread": (close, spread), "spread_vs_one": (spread, one)}
    for cp in checkpoints(steps):
        e = {name: np.array([[d[s, i, cp] for i in runs] for s in names]) for name, d in
             (("close", close), ("spread", spread), ("one", one))}
        for pname, (a, b) in pairs.items():
            a_name, b_name = pname.split("_vs_")
            raw = [paired_comparison(e[a_name][j], e[b_name][j], rng) for j in range(len(names))]
            for j, (p, p_holm) in enumerate(zip(raw, holm([p["wilcoxon_p"] for p in raw]))):
                out[names[j]]["errors"].setdefault(str(cp), {
                    f"median_{k}": _r(np.median(v[j]), 6) for k, v in e.items()})[pname] = {
                    "median_ratio": _r(p["median_ratio"], 3), "median_ratio_ci": [_r(v, 3) for v in p["median_ratio_ci"]],
                    "win_rate": _r(p["win_rate"], 2), "wilcoxon_p_holm": _r(p_holm, 6),
                    "verdict": verdict(p["median_ratio_ci"], p_holm, ALPHA)}
    gaps = closest_pairs(read_paths(args.close))
    scale = scn.step
    start = min(math.dist(a, b) for a, b in itertools.combinations(scn.starts.tolist(), 2)) / scale
    for s in names:
        g = np.array([gaps[s, i] for i in runs]) / scale     # runs x steps, in steps
        out[s]["closest_pair_steps"] = {"0": _r(start, 3), **{str(k): _r(np.median(g[:, k - 1]), 3)
                                                              for k in (1, 10, steps // 3, steps)}}
        out[s]["closest_pair_min_over_run_steps"] = {"median": _r(np.median(g.min(axis=1)), 3),
                                                     "min": _r(g.min(), 4)}
    for name, d in (("close", args.close), ("spread", args.spread)):
        for s, counts in degenerate(d).items():
            out[s].setdefault("degenerate", {})[name] = counts
    print(json.dumps({"scenario": scn.name, "runs": len(runs), "steps": steps, "step_m": scale, "strategies": out}),
          flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
