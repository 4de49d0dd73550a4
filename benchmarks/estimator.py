"""Estimator update + marginal cost as the graph grows (target: growth <= 1.5 from 100 to 2000 steps).

    python benchmarks/estimator.py [--sizes 100,2000] [--timed 300] [--lag 10] [--pause 0.045]

Drives the paper-2016 scenario (source 1 m away, 0.01 m steps, +-10 deg bearings) on a
circle at ~1 m range. One estimator per size is first grown to that many steps
(untimed), then the estimators take ``--timed`` more steps *in turn*, one each, so
machine load hits every size alike (ratios side by side in one run). A step is
``add_odometry + add_bearing + update()`` plus the (pose, source) joint marginal the
planner reads. Prints the median per size and, last, one JSON line
``{"step_ms_at_100", "step_ms_at_2000", "growth", ...}``.

``--pause S``: every timed round also sleeps S s and times one step right after it, the
way the service steps at 20 Hz (S = 0.045) — back-to-back and after-idle side by side,
and their ratio (how much colder caches cost on this machine).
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


def measure(sizes: list[int], timed: int, lag: int, pause: float = 0.0) -> tuple[dict, dict]:
    drives = {}
    for n in sizes:
        d = Drive(lag, seed=n)
        for _ in range(n):
            d.step()
        drives[n] = d
    times = {n: [] for n in sizes}
    idle = {n: [] for n in sizes}
    for _ in range(timed):
        for n in sizes:
            times[n].append(drives[n].step())
            if pause > 0:
                time.sleep(pause)
                idle[n].append(drives[n].step())
    return ({n: np.array(t) * 1e3 for n, t in times.items()},
            {n: np.array(t) * 1e3 for n, t in idle.items() if t})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,2000", help="graph sizes in steps, comma separated")
    ap.add_argument("--timed", type=int, default=300, help="timed steps per size, interleaved")
    ap.add_argument("--lag", type=int, default=10)
    ap.add_argument("--pause", type=float, default=0.0, help="s of sleep before an extra timed step per round")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    t, idle = measure(sizes, args.timed, args.lag, args.pause)
    print(f"machine: {platform.machine()} python {platform.python_version()}; lag {args.lag}; "
          f"{args.timed} interleaved steps per size")
    print(f"{'steps':>8} {'median ms':>10} {'p90 ms':>8} {'p99 ms':>8}")
    for n in sizes:
        print(f"{n:>8} {np.median(t[n]):>10.3f} {np.percentile(t[n], 90):>8.3f} {np.percentile(t[n], 99):>8.3f}")
    lo, hi = sizes[0], sizes[-1]
    out = {f"step_ms_at_{n}": round(float(np.median(t[n])), 4) for n in sizes}
    out["growth"] = round(float(np.median(t[hi]) / np.median(t[lo])), 3)
    out["lag"] = args.lag
    if idle:
        print(f"after {args.pause:g} s idle:")
        for n in sizes:
            print(f"{n:>8} {np.median(idle[n]):>10.3f} {np.percentile(idle[n], 90):>8.3f} "
                  f"{np.percentile(idle[n], 99):>8.3f}   x{np.median(idle[n]) / np.median(t[n]):.2f} back to back")
        out.update({f"idle_step_ms_at_{n}": round(float(np.median(idle[n])), 4) for n in sizes})
        out["idle_vs_back_to_back"] = round(float(np.median(idle[lo]) / np.median(t[lo])), 3)
        out["pause_s"] = args.pause
    print(json.dumps(out))


if __name__ == "__main__":
    main()
