"""Estimator update + marginal cost as the graph grows (issue 2 target: growth <= 1.5).

    python benchmarks/estimator.py [--steps 2000] [--lag 50]

Drives the paper-2016 scenario (source 1 m away, 0.01 m steps, +-10 deg bearings) on a
circle-like path and times, per step, ``add_odometry + add_bearing + update()`` plus the
(pose, source) joint marginal the planner reads. Prints the median per-step cost around
step 100 and step 2000 and, last, one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import numpy as np

from robustloc.graphs.estimator import EstimatorConfig, GraphEstimator
from robustloc.graphs.models import MotionNoise, azimuth, motion_step, wrap_angle


def run(steps: int, lag: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    src, u = np.array([0.0, 1.0]), np.zeros(2)
    motion = MotionNoise()
    est = GraphEstimator(EstimatorConfig(lag=lag))
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    est.add_bearing(1, wrap_angle(azimuth(src, u) + rng.uniform(-0.1745, 0.1745)))
    est.update()
    times = np.zeros(steps)
    for k in range(steps):
        a = azimuth(src, u) + math.pi / 2 - 0.02   # slow inward spiral: range stays ~1 m
        r, at = motion.sample(rng, a, 0.01)
        u = motion_step(u, at, r)
        t0 = time.perf_counter()
        est.add_odometry(1, 0.01 * np.array([math.cos(a), math.sin(a)]), a)
        est.add_bearing(1, wrap_angle(azimuth(src, u) + rng.uniform(-0.1745, 0.1745)))
        est.update()
        est.joint_covariance(1)
        times[k] = time.perf_counter() - t0
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--lag", type=int, default=50)
    args = ap.parse_args()
    times = run(args.steps, args.lag) * 1e3
    at100 = float(np.median(times[80:120]))
    end = args.steps
    at_end = float(np.median(times[end - 40:end]))
    print(f"machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()}")
    print(f"{'step':>8} {'median ms':>10}")
    for lo in (20, 100, 500, 1000, end):
        if lo <= end:
            print(f"{lo:>8} {float(np.median(times[max(0, lo - 40):lo])):>10.3f}")
    print(f"p99 over all steps: {np.percentile(times, 99):.3f} ms, max {times.max():.3f} ms")
    print(json.dumps({"step_ms_at_100": round(at100, 4), f"step_ms_at_{end}": round(at_end, 4),
                      "growth": round(at_end / at100, 3), "lag": args.lag}))


if __name__ == "__main__":
    main()
