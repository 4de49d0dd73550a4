"""What the archive's range rule costs and buys: the same records with and without it.

    python benchmarks/relinearise.py [--scenario paper-2016] [--rule adaptive-d] [--runs 8] [--seed 0]

Drives ``--rule`` closed loop (``sim.compare_run.simulate_run``, seed ``[seed, run]``) to get
each run's headings, then replays them with the run's own noise streams, so both settings see
identical odometry and bearings: the archive relinearised on the Mahalanobis shift only
(``graphs.archive.RELINEARIZE_RANGE`` = inf) and with the range rule (the default), one after
the other per run, the order alternating. One JSON line: CPU ms an update of each and their
ratio, and per setting the mean squared Mahalanobis gap of the final estimate to the batch
optimum on the same records (``graphs.batch.batch_optimum``, under its covariance) and the
mean NEES.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from robustloc.errors import RobustlocError
from robustloc.graphs import archive
from robustloc.graphs.batch import batch_optimum
from robustloc.graphs.estimator import EstimatorConfig, make_estimator
from robustloc.sim.compare_run import COLUMNS, RunSpec, run_seed, simulate_run
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sensors import Goniometer, noise_streams


def replay(scn, run: int, seed: int, headings) -> tuple[float, object, np.ndarray]:
    """(CPU s in update(), the estimator, its final snapshot's source) along ``headings``."""
    motion_rng, bearing_rng, _ = noise_streams(run_seed(seed, run))
    gonio = Goniometer(scn.source_array, scn.sensor_frame, bearing_rng)
    u, th = scn.start_array.copy(), scn.start_heading
    est = make_estimator("graph", EstimatorConfig(bearing_std=scn.bearing_std, motion=scn.motion_noise))
    est.add_vehicle(1, (u[0], u[1], th))
    est.add_bearing(1, gonio.measure(1, 0.0, u, th, scn.bearing_noise_model).azimuth, frame=scn.sensor_frame)
    snap = est.update()
    cpu = 0.0
    for a in headings:
        r, a_true = scn.motion_noise.sample(motion_rng, a, scn.step)
        u, th = u + r * np.array([math.cos(a_true), math.sin(a_true)]), a_true
        est.add_odometry(1, scn.step * np.array([math.cos(a), math.sin(a)]), a)
        est.add_bearing(1, gonio.measure(1, 0.0, u, th, scn.bearing_noise_model).azimuth, frame=scn.sensor_frame)
        t0 = time.process_time()
        snap = est.update()
        cpu += time.process_time() - t0
    return cpu, est, snap


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-2016")
    ap.add_argument("--rule", default="adaptive-d")
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    scn = load_scenario(args.scenario)
    settings = {"mahalanobis_only": math.inf, "with_range_rule": archive.RELINEARIZE_RANGE}
    cpu = {k: 0.0 for k in settings}
    gap = {k: [] for k in settings}
    nees = {k: [] for k in settings}
    updates = 0
    heading = COLUMNS.index("heading")
    try:
        for run in range(args.runs):
            rows = simulate_run(RunSpec(scn, args.rule, "graph", run, args.seed, scn.steps)).rows
            headings = [row[heading] for row in rows]
            order = list(settings) if run % 2 == 0 else list(settings)[::-1]
            for name in order:
                archive.RELINEARIZE_RANGE = settings[name]
                t, est, snap = replay(scn, run, args.seed, headings)
                cpu[name] += t
                e = snap.source - scn.source_array
                nees[name].append(float(e @ np.linalg.solve(snap.source_cov, e)) if snap.observable else math.nan)
                try:
                    b = batch_optimum(est)
                except RobustlocError:
                    continue
                d = snap.source - b.source
                gap[name].append(float(d @ np.linalg.solve(b.source_cov, d)))
            updates += len(headings)
    finally:
        archive.RELINEARIZE_RANGE = settings["with_range_rule"]
    out = {"scenario": scn.name, "rule": args.rule, "runs": args.runs, "updates_each": updates}
    for name in settings:
        out[f"cpu_ms_per_update_{name}"] = round(1000.0 * cpu[name] / updates, 3)
        out[f"gap2_to_batch_{name}"] = round(float(np.mean(gap[name])), 4) if gap[name] else None
        out[f"nees_{name}"] = round(float(np.nanmean(nees[name])), 3)
    out["cpu_ratio"] = round(cpu["with_range_rule"] / cpu["mahalanobis_only"], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
