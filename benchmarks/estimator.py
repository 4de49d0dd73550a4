"""Estimator update + marginal cost as the graph grows, and against GTSAM's native smoother.

    python benchmarks/estimator.py [--sizes 100,1000,2000] [--timed 300] [--lag 5] [--pause 0.045]

Targets: growth <= 1.5 from the first to the last size (100 to 2000); ``native_ratio``
<= 1.5 at 1000 steps: the per-step p50 over that of GTSAM's own ``IncrementalFixedLagSmoother`` with
native factors (``PriorFactorPose2``, ``BetweenFactorPose2``, ``BearingFactor2D``) on
the same drive, at the same lag and size, doing the same work a step (the update and the
(pose, source) joint marginal the planner reads), stepped in the same rounds. The native
smoother is a speed floor, not a replacement: it linearises what it marginalises once
(biased on these problems, docs/estimator.md) and has no entry, gate or robust loss.

Drives the paper-2016 scenario (source 1 m away, 0.01 m steps, +-10 deg bearings) on a
circle at ~1 m range. One estimator per size is first grown to that many steps
(untimed), then the estimators take ``--timed`` more steps *in turn*, one each, so
machine load hits every size alike (ratios side by side in one run). A step is
``add_odometry + add_bearing + update()`` plus the (pose, source) joint marginal the
planner reads. Prints the median per size and, last, one JSON line
``{"step_ms_at_100", "step_ms_at_1000", "growth", "native_step_ms_at_1000", "native_ratio",
"joint_marginals_per_step", "marginals_per_step", ...}``.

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

import gtsam
import numpy as np

from robustloc.graphs.estimator import EstimatorConfig, GraphEstimator
from robustloc.graphs.keys import SOURCE_KEY, pose_key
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


class NativeDrive:
    """The same drive into GTSAM's ``IncrementalFixedLagSmoother`` with native factors:
    the body-frame bearing of the same world azimuth, the commanded step as a
    ``BetweenFactorPose2`` with the motion model's covariance, the source initialised near
    the truth with a weak prior (the floor needs no entry)."""

    def __init__(self, lag: int, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.u = np.zeros(2)
        self.motion = MotionNoise()
        cfg = EstimatorConfig(lag=lag)
        self.lag, self.k, self.t = lag, 0, 0.0
        self.heading_std = cfg.odometry_heading_std
        self.sigma = cfg.bearing_std
        params = gtsam.ISAM2Params()
        self.smoother = gtsam.IncrementalFixedLagSmoother(float(lag), params)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        key = pose_key(1, 0)
        graph.add(gtsam.PriorFactorPose2(key, gtsam.Pose2(0.0, 0.0, 0.0),
                                         gtsam.noiseModel.Diagonal.Sigmas([1e-3, 1e-3, 1e-2])))
        values.insert(key, gtsam.Pose2(0.0, 0.0, 0.0))
        values.insert(SOURCE_KEY, SOURCE + 0.05)
        graph.add(gtsam.PriorFactorPoint2(SOURCE_KEY, SOURCE + 0.05, gtsam.noiseModel.Isotropic.Sigma(2, 0.5)))
        z = wrap_angle(azimuth(SOURCE, self.u) + self.rng.uniform(-BOUND, BOUND))
        graph.add(gtsam.BearingFactor2D(key, SOURCE_KEY, gtsam.Rot2(z), gtsam.noiseModel.Isotropic.Sigma(1, self.sigma)))
        stamps = {key: 0.0, SOURCE_KEY: 0.0}
        self.smoother.update(graph, values, stamps)
        self.pose = gtsam.Pose2(0.0, 0.0, 0.0)

    def step(self) -> float:
        a = azimuth(SOURCE, self.u) + math.pi / 2 - 0.005
        r, at = self.motion.sample(self.rng, a, 0.01)
        self.u = motion_step(self.u, at, r)
        z = wrap_angle(azimuth(SOURCE, self.u) + self.rng.uniform(-BOUND, BOUND))
        t0 = time.perf_counter()
        self.k += 1
        self.t += 1.0
        prev, key = pose_key(1, self.k - 1), pose_key(1, self.k)
        d = self.motion.mean_step(0.01 * np.array([math.cos(a), math.sin(a)]))   # the odometry factor's mean
        q = np.asarray(self.motion.step_covariance(a, 0.01), dtype=float)
        new = gtsam.Pose2(self.pose.x() + d[0], self.pose.y() + d[1], a)
        rel = self.pose.between(new)
        c, s = math.cos(self.pose.theta()), math.sin(self.pose.theta())
        rot = np.array([[c, s], [-s, c]])
        cov = np.zeros((3, 3))
        cov[:2, :2] = rot @ q @ rot.T + np.eye(2) * 1e-12
        cov[2, 2] = 2 * self.heading_std**2
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(gtsam.BetweenFactorPose2(prev, key, rel, gtsam.noiseModel.Gaussian.Covariance(cov)))
        graph.add(gtsam.BearingFactor2D(key, SOURCE_KEY, gtsam.Rot2(wrap_angle(z - a)),
                                        gtsam.noiseModel.Isotropic.Sigma(1, self.sigma)))
        values.insert(key, new)
        self.smoother.update(graph, values, {key: self.t, SOURCE_KEY: self.t})
        self.pose = self.smoother.calculateEstimatePose2(key)
        self.smoother.getISAM2().jointMarginalCovariance(gtsam.KeyVector([key, SOURCE_KEY]))
        return time.perf_counter() - t0


class _Counted:
    """Delegates to ``inner``, counting the marginal queries made through it."""

    def __init__(self, inner, counts: dict) -> None:
        self._inner, self._counts = inner, counts

    def __getattr__(self, name):
        attr = getattr(self._inner, name)
        if name == "getISAM2":
            return lambda: _Counted(attr(), self._counts)
        if name in ("jointMarginalCovariance", "marginalCovariance"):
            def counted(*a):
                self._counts[name] = self._counts.get(name, 0) + 1
                return attr(*a)
            return counted
        return attr


def measure(sizes: list[int], timed: int, lag: int, pause: float = 0.0,
            native: bool = True) -> tuple[dict, dict, dict]:
    drives, natives = {}, {}
    for n in sizes:
        d = Drive(lag, seed=n)
        for _ in range(n):
            d.step()
        drives[n] = d
        if native:
            nd = NativeDrive(lag, seed=n)
            for _ in range(n):
                nd.step()
            natives[n] = nd
    times = {n: [] for n in sizes}
    ntimes = {n: [] for n in sizes}
    idle = {n: [] for n in sizes}
    for _ in range(timed):
        for n in sizes:
            times[n].append(drives[n].step())
            if native:
                ntimes[n].append(natives[n].step())
            if pause > 0:
                time.sleep(pause)
                idle[n].append(drives[n].step())
    return ({n: np.array(t) * 1e3 for n, t in times.items()},
            {n: np.array(t) * 1e3 for n, t in idle.items() if t},
            {n: np.array(t) * 1e3 for n, t in ntimes.items() if t})


def marginals_per_step(lag: int, steps: int = 50) -> dict:
    """Marginal queries (joint and single) of one GraphEstimator step, averaged over
    ``steps`` steps after the source has entered."""
    d = Drive(lag, seed=1)
    for _ in range(60):
        d.step()
    counts: dict = {}
    for _ in range(steps):
        d.est._smoother = _Counted(d.est._smoother, counts)
        d.step()
        d.est._smoother = d.est._smoother._inner if isinstance(d.est._smoother, _Counted) else d.est._smoother
    return {k: v / steps for k, v in counts.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="100,1000,2000", help="graph sizes in steps, comma separated")
    ap.add_argument("--timed", type=int, default=300, help="timed steps per size, interleaved")
    ap.add_argument("--lag", type=int, default=EstimatorConfig().lag)
    ap.add_argument("--pause", type=float, default=0.0, help="s of sleep before an extra timed step per round")
    ap.add_argument("--no-native", action="store_true", help="skip GTSAM's native smoother")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    t, idle, nat = measure(sizes, args.timed, args.lag, args.pause, native=not args.no_native)
    print(f"machine: {platform.machine()} python {platform.python_version()}; lag {args.lag}; "
          f"{args.timed} interleaved steps per size")
    print(f"{'steps':>8} {'median ms':>10} {'p90 ms':>8} {'p99 ms':>8}")
    for n in sizes:
        print(f"{n:>8} {np.median(t[n]):>10.3f} {np.percentile(t[n], 90):>8.3f} {np.percentile(t[n], 99):>8.3f}")
    lo, hi = sizes[0], sizes[-1]
    out = {f"step_ms_at_{n}": round(float(np.median(t[n])), 4) for n in sizes}
    out["growth"] = round(float(np.median(t[hi]) / np.median(t[lo])), 3)
    out["lag"] = args.lag
    if nat:
        for n in sizes:
            out[f"native_step_ms_at_{n}"] = round(float(np.median(nat[n])), 4)
            print(f"{n:>8} native {np.median(nat[n]):>10.3f} ms   ratio {np.median(t[n]) / np.median(nat[n]):.2f}")
        at = 1000 if 1000 in nat else hi
        out["native_ratio"] = round(float(np.median(t[at]) / np.median(nat[at])), 3)
        out["native_ratio_at"] = at
    m = marginals_per_step(args.lag)
    out["joint_marginals_per_step"] = m.get("jointMarginalCovariance", 0.0)
    out["marginals_per_step"] = m.get("marginalCovariance", 0.0)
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
