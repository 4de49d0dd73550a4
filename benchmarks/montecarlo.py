"""Monte Carlo harness throughput: runs per second per strategy, one core and two.

    python benchmarks/montecarlo.py [--runs 6] [--steps 120] [--estimator graph] [--scenario paper-2016]
                                    [--no-full] [--full-out DIR]

For each strategy, times ``--runs`` runs of ``robustloc compare``'s simulation
(:func:`robustloc.sim.compare_run.simulate_run`, 360 candidates + refinement) in this
process (1 core), then the same runs on a pool of two spawned workers started once
(2 cores; pool start-up is not counted). Prints a table and, as the last line, one JSON
object ``{"runs_per_s_1": {...}, "runs_per_s_2": {...}, "total_runs_per_s_1", "total_runs_per_s_2",
"speedup_2_vs_1", "full_default_estimate_s", "plan_kernel"}`` where the estimate is the wall
time of the full default comparison (all strategies, 200 runs) at the measured two-core
rate, and ``plan_kernel`` whether the planner's compiled kernel was loaded (without it the
same plans cost several times more: rebuild it with ``pip install -e .``).
Then (unless ``--no-full``) it *runs* the full default comparison, ``robustloc compare
--scenario paper-2016 --runs 200 --steps 120 --jobs <CPUs>`` with its figures, into
``--full-out`` (default a temp folder), and adds ``full_default_s`` (its measured wall
time), ``full_default_cpu_s`` (CPU of this process and its workers), the load average
before and after (the machine is shared: a loaded figure is pessimistic) and the SHA-256
of its runs.csv (the same arguments must give the same file).
The machine is shared: read ratios, not absolute times.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

from robustloc.graphs import planner
from robustloc.sim.compare import compare
from robustloc.sim.compare_run import RunSpec, simulate_run
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.strategies import STRATEGIES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=6)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--estimator", default="graph")
    ap.add_argument("--scenario", default="paper-2016")
    ap.add_argument("--no-full", action="store_true", help="skip running the full default comparison")
    ap.add_argument("--full-out", default=None, help="output folder of the full comparison (default: a temp folder)")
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
    print(f"{args.scenario}, {args.estimator} estimator, {args.runs} runs x {args.steps} steps per strategy; "
          f"planner kernel {'compiled' if planner.kernel_loaded() else 'MISSING (numpy path, pip install -e .)'}")
    print(f"{'strategy':<22}{'runs/s 1 core':>15}{'runs/s 2 cores':>16}{'ratio':>8}")
    for name in STRATEGIES:
        print(f"{name:<22}{one[name]:>15.2f}{two[name]:>16.2f}{two[name] / one[name]:>8.2f}")
    print(f"{'all (harmonic)':<22}{tot1:>15.2f}{tot2:>16.2f}{tot2 / tot1:>8.2f}")
    full = 200 * len(STRATEGIES) / tot2 * (120 / args.steps)
    print(f"full default comparison ({len(STRATEGIES)} x 200 runs x 120 steps) at the 2-core rate, estimated: ~{full:.0f} s")
    full_run = {} if args.no_full else full_default(args.full_out)
    if full_run:
        print(f"full default comparison, measured: {full_run['full_default_s']:.1f} s wall, "
              f"{full_run['full_default_cpu_s']:.0f} s CPU on {full_run['jobs']} workers, load average "
              f"{full_run['load_before'][0]:.2f} before, {full_run['load_after'][0]:.2f} after; "
              f"runs.csv sha256 {full_run['runs_csv_sha256'][:16]}...")
    print(json.dumps({**full_run, "runs_per_s_1": {k: round(v, 3) for k, v in one.items()},
                      "runs_per_s_2": {k: round(v, 3) for k, v in two.items()},
                      "total_runs_per_s_1": round(tot1, 3), "total_runs_per_s_2": round(tot2, 3),
                      "speedup_2_vs_1": round(tot2 / tot1, 3), "full_default_estimate_s": round(full, 1),
                      "estimator": args.estimator, "steps": args.steps, "runs": args.runs,
                      "plan_kernel": planner.kernel_loaded()}))


def full_default(out: str | None) -> dict:
    """Run the full default comparison (all CPUs this process may use) and time it."""
    jobs = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    with tempfile.TemporaryDirectory(prefix="robustloc-mc-") as tmp:
        folder = Path(out or tmp)
        load0 = os.getloadavg()
        cpu0 = _cpu_s()
        t0 = time.perf_counter()
        compare("paper-2016", runs=200, steps=120, jobs=jobs, out=folder)
        wall = time.perf_counter() - t0
        cpu = _cpu_s() - cpu0
        digest = hashlib.sha256((folder / "runs.csv").read_bytes()).hexdigest()
    return {"full_default_s": round(wall, 1), "full_default_cpu_s": round(cpu, 1), "jobs": jobs,
            "load_before": [round(x, 2) for x in load0], "load_after": [round(x, 2) for x in os.getloadavg()],
            "runs_csv_sha256": digest, "strategies": len(STRATEGIES)}


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its waited-for children."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


if __name__ == "__main__":
    main()
