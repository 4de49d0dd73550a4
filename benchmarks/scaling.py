"""One service step's cost as the graph grows, incremental vs batch.

    python benchmarks/scaling.py [--sizes 100,1000,10000] [--timed 200] [--criterion posterior-d]

A step = estimator update (one odometry step + one bearing) + the (pose, source) joint
marginal + planning over 360 candidates (the service's work per bearing). One
:class:`GraphEstimator` per size is grown to that many steps on the paper-2016 scenario
(circle at ~1 m), then all sizes take ``--timed`` steps in turn, so machine load hits
them alike. The planning is the service's decision (``knowledge_from_estimator`` and
``next_heading``, as ``ServiceCore.plan``). The same step at 1000 is also done the batch
way: a Levenberg-Marquardt solve of the whole graph (warm-started at the previous
solution) and ``gtsam.Marginals``, with GTSAM's native factors (``BetweenFactorPose2``
odometry, ``BearingFactor2D`` bearings in the body frame): a fair batch, all C++. Batch and
incremental steps at 1000 alternate, one each (each follows one of the other). The batch
with the project's Python factors (world-frame azimuth, world-frame odometry) is timed
after them for reference (a second of allocation per step, it would otherwise sit
between them and leave the incremental step's data out of cache).

Last line: ``{"step_ms": {"100": ..., "1000": ..., "10000": ...},
"growth_10000_vs_100": ..., "batch_vs_incremental_at_1000": ... (native batch),
"python_batch_vs_incremental_at_1000": ...}``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import gtsam
import numpy as np

from robustloc.graphs.archive import floored_step_covariance
from robustloc.graphs.estimator import SOURCE_KEY, EstimatorConfig, GraphEstimator, pose_key
from robustloc.graphs.factors import azimuth_factor, body_bearing_factor, odometry_factor
from robustloc.graphs.models import MotionNoise, azimuth, motion_step, wrap_angle
from robustloc.graphs.policy import knowledge_from_estimator, next_heading, parse_rule

SOURCE = np.array([0.0, 1.0])
BOUND = math.radians(10.0)
SIGMA = BOUND / math.sqrt(3.0)


class Step:
    def __init__(self, seed: int, criterion: str) -> None:
        self.rng = np.random.default_rng(seed)
        self.u = np.zeros(2)
        self.motion = MotionNoise()
        self.criterion = criterion
        self.est = GraphEstimator(EstimatorConfig(bearing_std=SIGMA))
        self.est.add_vehicle(1, (0.0, 0.0, 0.0))
        self.est.add_bearing(1, self.bearing())
        self.snap = self.est.update()
        self.log: list[tuple[np.ndarray, float, float]] = []   # (displacement, heading, bearing)
        self.first_bearing = self.est.bearings[0].azimuth
        self.heading = azimuth(SOURCE, self.u) + math.pi / 2

    def bearing(self) -> float:
        return wrap_angle(azimuth(SOURCE, self.u) + self.rng.uniform(-BOUND, BOUND))

    def move(self) -> tuple[np.ndarray, float, float]:
        a = azimuth(SOURCE, self.u) + math.pi / 2 - 0.005      # the path: a circle at ~1 m
        r, at = self.motion.sample(self.rng, a, 0.01)
        self.u = motion_step(self.u, at, r)
        d = 0.01 * np.array([math.cos(a), math.sin(a)])
        z = self.bearing()
        self.log.append((d, a, z))
        return d, a, z

    def step(self, plan: bool = True) -> float:
        d, a, z = self.move()
        t0 = time.perf_counter()
        self.est.add_odometry(1, d, a)
        self.est.add_bearing(1, z)
        self.snap = self.est.update()
        if plan:
            self.plan()
        return time.perf_counter() - t0

    def plan(self) -> float:
        """The service's decision (ServiceCore.plan's path): knowledge off the estimator,
        then the rule (guard on, 360 candidates and the refinement)."""
        rule = parse_rule(self.criterion)
        know = knowledge_from_estimator(self.est, self.snap, 1, rule, step=0.01, motion=self.motion, bearing_std=SIGMA)
        return next_heading(know, rule).heading


def _python_graph(s: Step) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The whole graph with the project's factors (as the incremental estimator has it)."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(gtsam.PriorFactorPose2(pose_key(1, 0), gtsam.Pose2(0, 0, 0),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-6, 1e-6, math.radians(1)]))))
    pose = np.zeros(3)
    values.insert(pose_key(1, 0), gtsam.Pose2(*pose))
    graph.add(azimuth_factor(pose_key(1, 0), SOURCE_KEY, s.first_bearing, SIGMA))
    for k, (dk, ak, zk) in enumerate(s.log, start=1):
        graph.add(odometry_factor(pose_key(1, k - 1), pose_key(1, k), dk, ak, s.motion, s.motion.heading_std))
        pose = np.r_[pose[:2] + dk, ak]
        values.insert(pose_key(1, k), gtsam.Pose2(*pose))
        graph.add(azimuth_factor(pose_key(1, k), SOURCE_KEY, zk, SIGMA))
    return graph, values


def _native_graph(s: Step) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The same graph with GTSAM's native factors: ``BetweenFactorPose2`` for each step
    (the commanded displacement in the previous pose's frame; sigmas from the step's
    world-frame covariance, floored as the project's odometry factor) and
    ``BearingFactor2D`` (the world azimuth minus the commanded heading)."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(gtsam.PriorFactorPose2(pose_key(1, 0), gtsam.Pose2(0, 0, 0),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-6, 1e-6, math.radians(1)]))))
    prev = gtsam.Pose2(0.0, 0.0, 0.0)
    values.insert(pose_key(1, 0), prev)
    bearing_noise = gtsam.noiseModel.Isotropic.Sigma(1, SIGMA)
    graph.add(body_bearing_factor(pose_key(1, 0), SOURCE_KEY, s.first_bearing, SIGMA, bearing_noise))
    for k, (dk, ak, zk) in enumerate(s.log, start=1):
        cur = gtsam.Pose2(prev.x() + dk[0], prev.y() + dk[1], ak)
        q = floored_step_covariance(s.motion, dk)
        sig = np.r_[np.sqrt(np.max(np.diag(q))) * np.ones(2), max(s.motion.heading_std, 1e-6)]
        graph.add(gtsam.BetweenFactorPose2(pose_key(1, k - 1), pose_key(1, k), prev.between(cur),
                                           gtsam.noiseModel.Diagonal.Sigmas(sig)))
        values.insert(pose_key(1, k), cur)
        graph.add(body_bearing_factor(pose_key(1, k), SOURCE_KEY, wrap_angle(zk - ak), SIGMA, bearing_noise))
        prev = cur
    return graph, values


def batch_step(s: Step, native: bool = True) -> float:
    """The same step the batch way: rebuild the whole graph, LM from the last solution,
    then gtsam.Marginals for the (pose, source) joint marginal, then plan."""
    d, a, z = s.move()
    t0 = time.perf_counter()
    graph, values = (_native_graph if native else _python_graph)(s)
    values.insert(SOURCE_KEY, np.asarray(s.snap.source))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(5)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    marg = gtsam.Marginals(graph, result)
    last = pose_key(1, len(s.log))
    marg.jointMarginalCovariance(gtsam.KeyVector([last, SOURCE_KEY])).fullMatrix()
    elapsed = time.perf_counter() - t0
    # keep the incremental estimator in step with the path (untimed)
    s.est.add_odometry(1, d, a)
    s.est.add_bearing(1, z)
    s.snap = s.est.update()
    return elapsed + _timed(s.plan)


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,1000,10000")
    ap.add_argument("--timed", type=int, default=200)
    ap.add_argument("--batch-steps", type=int, default=10, help="timed batch steps at 1000")
    ap.add_argument("--criterion", default="posterior-d")
    args = ap.parse_args()
    sizes = [int(x) for x in args.sizes.split(",")]
    steps = {}
    for n in sizes:
        s = Step(seed=n, criterion=args.criterion)
        for _ in range(n):
            s.step(plan=False)
        steps[n] = s
    times = {n: [] for n in sizes}
    for _ in range(args.timed):
        for n in sizes:
            times[n].append(steps[n].step())
    med = {n: 1e3 * float(np.median(times[n])) for n in sizes}
    # batch at 1000, interleaved with incremental steps at 1000 on the same machine state
    ref = 1000
    b = Step(seed=ref, criterion=args.criterion)
    bp = Step(seed=ref + 2, criterion=args.criterion)
    inc = Step(seed=ref + 1, criterion=args.criterion)
    for s in (b, bp, inc):
        for _ in range(ref):
            s.step(plan=False)
    batch_t, python_t, inc_t = [], [], []
    for _ in range(args.batch_steps):   # native batch and incremental alternate: each step follows one of the other
        batch_t.append(batch_step(b, native=True))
        inc_t.append(inc.step())
    for _ in range(args.batch_steps):   # the Python-factor batch, for reference (about 1 s a step), after them
        python_t.append(batch_step(bp, native=False))
    batch_ms, inc_ms = 1e3 * float(np.median(batch_t)), 1e3 * float(np.median(inc_t))
    python_ms = 1e3 * float(np.median(python_t))
    print(f"machine: {platform.machine()} python {platform.python_version()}; criterion {args.criterion}, "
          f"360 candidates; {args.timed} interleaved steps per size")
    print(f"{'graph steps':>12} {'step ms (p50)':>14} {'p90':>8}")
    for n in sizes:
        print(f"{n:>12} {med[n]:>14.3f} {1e3 * np.percentile(times[n], 90):>8.3f}")
    print(f"at {ref}: incremental {inc_ms:.3f} ms, batch LM + Marginals {batch_ms:.1f} ms with native factors, "
          f"{python_ms:.1f} ms with the project's ({args.batch_steps} steps each; native batch and incremental "
          f"alternating, the Python-factor batch after them)")
    hi, lo = sizes[-1], sizes[0]
    print(json.dumps({"step_ms": {str(n): round(med[n], 4) for n in sizes},
                      f"growth_{hi}_vs_{lo}": round(med[hi] / med[lo], 3),
                      f"batch_vs_incremental_at_{ref}": round(batch_ms / inc_ms, 1),
                      f"python_batch_vs_incremental_at_{ref}": round(python_ms / inc_ms, 1),
                      "batch_ms_at_1000": round(batch_ms, 2), "python_batch_ms_at_1000": round(python_ms, 2),
                      "criterion": args.criterion}))


if __name__ == "__main__":
    main()
