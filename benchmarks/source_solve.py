"""The source-only solve, compiled against numpy: one call, and the comparison's CPU a run.

    python benchmarks/source_solve.py [--runs 2] [--scenario paper-2016] [--sizes 20,120,500]

First ``graphs.batch.solve_source`` on K bearings of an arc (the estimator's loss and k, one
extra start, as the entry test calls it) with the compiled kernel (graphs/_plankernel.c) and
with the numpy path, call by call in alternation (best of 5 repeats each). Then ``--runs``
runs of every strategy (``sim.compare_run.simulate_run``) with the source solve compiled and
in numpy (the planner compiled in both), run by run in alternation, asserting the same rows;
CPU seconds a run of each and their ratio. One JSON line: ``solve_source_us`` (per K: kernel,
numpy, ratio), ``cpu_per_run_s_kernel``, ``cpu_per_run_s_numpy``, ``cpu_ratio``, ``same_rows``.
The machine is shared: read the ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import timeit

import numpy as np

from robustloc.graphs import batch, planner
from robustloc.graphs.estimator import EstimatorConfig
from robustloc.sim.compare_run import RunSpec, simulate_run
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.strategies import STRATEGIES


class _NumpyPath:
    """Within: graphs/batch.py takes its numpy path (the planner keeps its kernel)."""

    def __enter__(self):
        self._saved = batch._kernel_bearings
        batch._kernel_bearings = lambda *args: None

    def __exit__(self, *exc):
        batch._kernel_bearings = self._saved


def call_us(k: int, rng) -> dict:
    cfg = EstimatorConfig()
    t = np.linspace(0.0, 2.0, k)
    u = 0.5 * np.stack([np.sin(t), 1.0 - np.cos(t)], axis=1)
    m = np.arctan2(1.0 - u[:, 1], -u[:, 0]) + rng.normal(0.0, 0.1, k)
    extra = (np.array([0.1, 0.9]),)

    def solve():
        return batch.solve_source(u, m, 0.1, cfg.robust_loss, cfg.robust_k, extra=extra)

    best = {"kernel": np.inf, "numpy": np.inf}
    number = max(1, 2000 // k)
    for _ in range(5):
        best["kernel"] = min(best["kernel"], timeit.timeit(solve, number=number) / number)
        with _NumpyPath():
            best["numpy"] = min(best["numpy"], timeit.timeit(solve, number=number) / number)
    return {"kernel": round(best["kernel"] * 1e6, 1), "numpy": round(best["numpy"] * 1e6, 1),
            "ratio": round(best["numpy"] / best["kernel"], 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2, help="runs of each strategy, each setting")
    ap.add_argument("--scenario", default="paper-2016")
    ap.add_argument("--sizes", default="20,120,500", help="bearing counts K of the single-call timing")
    args = ap.parse_args()
    if args.runs < 1:
        ap.error("--runs must be at least 1")
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
    except ValueError:
        ap.error(f"--sizes must be integers separated by commas, got {args.sizes!r}")
    if not sizes or min(sizes) < 2:
        ap.error("--sizes must be bearing counts of at least 2")
    if not planner.kernel_loaded():
        ap.error("the compiled kernel is not built (pip install -e .): nothing to compare")
    rng = np.random.default_rng(0)
    calls = {str(k): call_us(k, rng) for k in sizes}
    scn = load_scenario(args.scenario)
    simulate_run(RunSpec(scn, "random", "graph", 0, 0, 20))        # imports, caches
    cpu = {"kernel": 0.0, "numpy": 0.0}
    same = True
    for i, (name, run) in enumerate((s, r) for s in STRATEGIES for r in range(args.runs)):
        spec = RunSpec(scn, name, "graph", run, 0, 120)
        rows = {}
        for setting in (("kernel", "numpy") if i % 2 == 0 else ("numpy", "kernel")):
            t0 = time.process_time()
            if setting == "numpy":
                with _NumpyPath():
                    res = simulate_run(spec)
            else:
                res = simulate_run(spec)
            cpu[setting] += time.process_time() - t0
            rows[setting] = (res.rows, res.paths)
        same = same and rows["kernel"] == rows["numpy"]
    n = args.runs * len(STRATEGIES)
    print(f"{args.scenario}: solve_source (us a call, kernel / numpy): "
          + ", ".join(f"K={k} {v['kernel']} / {v['numpy']} (x{v['ratio']})" for k, v in calls.items()))
    print(f"{n} runs each: CPU a run {cpu['kernel'] / n:.4f} s with the compiled source solve, "
          f"{cpu['numpy'] / n:.4f} s with numpy's; same rows: {same}; load average {os.getloadavg()[0]:.2f}")
    print(json.dumps({"solve_source_us": calls, "cpu_per_run_s_kernel": round(cpu["kernel"] / n, 4),
                      "cpu_per_run_s_numpy": round(cpu["numpy"] / n, 4),
                      "cpu_ratio": round(cpu["kernel"] / cpu["numpy"], 3), "same_rows": same, "runs": n,
                      "scenario": args.scenario, "load_avg": round(os.getloadavg()[0], 2)}))
    if not same:
        raise SystemExit("the compiled source solve changed a run's rows")


if __name__ == "__main__":
    main()
