"""Estimator update + marginal cost as the graph grows (issue 2 target: growth <= 1.5).

    python benchmarks/estimator.py [--sizes 100,2000] [--timed 300] [--lag 10]

Drives the paper-2016 scenario (source 1 m away, 0.01 m steps, +-10 deg bearings) on a
circle at ~1 m range. One estimator per size is first grown to that many steps
(untimed), then the estimators take ``--timed`` more steps *in turn*, one each, so
machine load hits every size alike (ratios side by side in one run). A step is
``add_odometry + add_bearing + update()`` plus the (pose, source) joint marginal the
planner reads. Prints the median per size and, last, one JSON line
``{"step_ms_at_100", "step_ms_at_2000", "growth", ...}``.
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

SOURCE = np.array([0.0, 1.0])
BOUND = math.radians(10.0)


class Drive:
    """One estimator and its simulated robot."""

    def __init__(self, lag: int, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.u = np.zeros(2)
        self.motion = MotionNoise()
        self.est = GraphEstimator(EstimatorConfig(lag=lag))
        self.est.add_vehicle(1, (0.0, 0.0, 0.0))
        self.est.add_bearing(1, wrap_angle(azimuth(SOURCE, self.u) + self.rng.uniform(-BOUND, BOUND)))
        self.est.update()

    def step(self) -> float:
        a = azimuth(SOURCE, self.u) + math.pi / 2 - 0.005   # circle: range stays ~1 m
        r, at = self.motion.sample(self.rng, a, 0.01)
        self.u = motion_step(self.u, at, r)
        z = wrap_angle(azimuth(SOURCE, self.u) + self.rng.uniform(-BOUND, BOUND))
        t0 = time.perf_counter()
        self.est.add_odometry(1, 0.01 * np.array([math.cos(a), math.sin(a)]), a)
        self.est.add_bearing(1, z)
        self.est.update()
        self.est.joint_covariance(1)
        return time.perf_counter() - t0


def measure(sizes: list[int], timed: int, lag: int) -> dict[int, np.ndarray]:
    drives = {}
    for n in sizes:
        d = Drive(lag, seed=n)
        for _ in range(n):
            d.step()
        drives[n] = d
    times = {n: [] for n in sizes}
    for _ in range(timed):
        for n in sizes:
            times[n].append(drives[n].step())
    return {n: np.array(t) * 1e3 for n, t in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,2000", help="graph sizes in steps, comma separated")
    ap.add_argument("--timed", type=int, default=300, help="timed steps per size, interleaved")
    ap.add_argument("--lag", type=int, default=10)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    t = measure(sizes, args.timed, args.lag)
    print(f"machine: {platform.machine()} python {platform.python_version()}; lag {args.lag}; "
          f"{args.timed} interleaved steps per size")
    print(f"{'steps':>8} {'median ms':>10} {'p90 ms':>8} {'p99 ms':>8}")
    for n in sizes:
        print(f"{n:>8} {np.median(t[n]):>10.3f} {np.percentile(t[n], 90):>8.3f} {np.percentile(t[n], 99):>8.3f}")
    lo, hi = sizes[0], sizes[-1]
    out = {f"step_ms_at_{n}": round(float(np.median(t[n])), 4) for n in sizes}
    out["growth"] = round(float(np.median(t[hi]) / np.median(t[lo])), 3)
    out["lag"] = args.lag
    print(json.dumps(out))


if __name__ == "__main__":
    main()
