"""graphs.batch: the batch maximum-likelihood reference and the source-only solve.

Records are built with a PseudoLinearEstimator (input checks and records only, no
update), so the batch is tested on exactly what an estimator would hand it.
"""

import math
import sys

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from robustloc.graphs.batch import (batch_optimum, dead_reckoning, marginal_at, range_profile, solve_source,
                                    solve_source_gated, source_chi2)
from robustloc.graphs.estimator import EstimatorConfig, PseudoLinearEstimator
from robustloc.graphs.factors import (ROBUST_LOSSES, azimuth_error, azimuth_factor, bearing_noise,
                                      body_bearing_factor, robust_loss, robust_weight)
from robustloc.graphs.keys import SOURCE_KEY, pose_key
from robustloc.graphs.models import MotionNoise, azimuth, body_bearing, uniform_std, wrap_angle

SIGMA = uniform_std(math.radians(10.0))


def records(seed, source=(0.0, 1.0), steps=120, step=0.01, noise="gaussian", motion=MotionNoise(),
            frame="world", config=None, outliers=()):
    """A circle at the initial range (commanded odometry, noisy truth); returns the
    estimator holding the records and the true poses (N, 3)."""
    rng = np.random.default_rng(seed)
    src = np.asarray(source, dtype=float)
    cfg = config or EstimatorConfig(bearing_std=SIGMA, motion=motion)
    est = PseudoLinearEstimator(cfg)
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    u, th = np.zeros(2), 0.0
    truth = [np.r_[u, th]]
    rho0 = float(np.hypot(*src))

    def bearing():
        e = rng.normal(0.0, SIGMA) if noise == "gaussian" else rng.uniform(-math.sqrt(3) * SIGMA, math.sqrt(3) * SIGMA)
        m = azimuth(src, u) + e + (0.9 * math.pi if len(est.bearings) in outliers else 0.0)
        return wrap_angle(m - th) if frame == "body" else wrap_angle(m)

    est.add_bearing(1, bearing(), frame=frame)
    alpha = azimuth(src, u) - math.pi / 2
    for _ in range(steps):
        alpha += step / rho0
        r, a = motion.sample(rng, alpha, step)
        u = u + r * np.array([math.cos(a), math.sin(a)])
        th = a
        truth.append(np.r_[u, th])
        est.add_odometry(1, step * np.array([math.cos(alpha), math.sin(alpha)]), alpha)
        est.add_bearing(1, bearing(), frame=frame)
    return est, np.array(truth)


def test_batch_covariance_matches_monte_carlo_spread():
    """Gaussian bearings, paper geometry: the batch's marginal covariance describes its
    own error. Mean NEES over N = 48 runs has std 2/sqrt(48) = 0.29 for a consistent
    estimator (chi^2, 2 dof); the band [1.1, 2.9] is about 3 sigma each side."""
    nees, spread, cov_mean = [], [], np.zeros((2, 2))
    for seed in range(48):
        est, _ = records(seed)
        b = batch_optimum(est)
        e = b.source - np.array([0.0, 1.0])
        nees.append(e @ np.linalg.solve(b.source_cov, e))
        spread.append(e)
        cov_mean += b.source_cov / 48
    assert 1.1 < np.mean(nees) < 2.9
    sample = np.cov(np.array(spread).T)
    ratio = np.trace(sample) / np.trace(cov_mean)
    assert 0.6 < ratio < 1.6        # trace of a 48-sample covariance: about +-20 % at 1 sigma


def test_batch_chi2_near_its_expectation():
    """chi^2 at the optimum ~ chi^2(dof), dof = bearings - 2 (odometry and priors add as
    many residuals as pose unknowns). Over 24 runs of dof = 119 the mean chi^2/dof has
    std sqrt(2/119)/sqrt(24) = 0.026; band +-0.1 (~4 sigma)."""
    ratios = []
    for seed in range(24):
        est, _ = records(100 + seed)
        b = batch_optimum(est)
        assert b.dof == len(est.bearings) - 2
        ratios.append(b.chi2 / b.dof)
    assert abs(np.mean(ratios) - 1.0) < 0.1


def test_batch_is_the_global_optimum_for_a_far_source():
    """Source 5 m away, 1.2 m of path: the chi^2 surface is a long valley in range. LM from
    the hypotheses ends at a chi^2 no LM run from a dense set of other starts beats."""
    est, truth = records(3, source=(0.0, 5.0))
    b = batch_optimum(est)
    graph_truth = marginal_at(est, np.array([0.0, 5.0]), {1: truth})   # exists: observable at the truth
    assert np.all(np.isfinite(graph_truth))
    from robustloc.graphs.batch import _values, records_graph
    g = records_graph(est)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(200)
    dr = {1: dead_reckoning(est.tracks[1])}
    best_other = math.inf
    for rng_ in (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 50.0):
        for ang in (60.0, 90.0, 120.0):
            s0 = rng_ * np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
            res = gtsam.LevenbergMarquardtOptimizer(g, _values(s0, dr), params).optimize()
            best_other = min(best_other, 2.0 * g.error(res))
    assert b.chi2 <= best_other + 1e-6


def test_batch_equals_the_source_only_solve_with_exact_odometry():
    """With (almost) noiseless odometry the poses are known, and the batch optimum is the
    source-only optimum on the dead-reckoned positions."""
    motion = MotionNoise(1e-9, 1e-9)
    est, _ = records(5, motion=motion)
    b = batch_optimum(est)
    u = dead_reckoning(est.tracks[1])[:, :2]
    m = est.bearings.array[:, 2]
    sol = solve_source(u, m, SIGMA)
    assert np.linalg.norm(b.source - sol.source) < 1e-6
    assert np.allclose(b.source_cov, np.linalg.inv(sol.info), rtol=1e-3)
    assert abs(b.chi2 - sol.chi2) < 1e-3


def test_native_bearing_factor_agrees_with_the_azimuth_factor():
    """BearingFactor2D (body frame, native) and the project's world-frame azimuth factor:
    same whitened error and Jacobians when the world azimuth is the body bearing plus the
    heading (source block; the heading column is the body factor's only extra)."""
    rng = np.random.default_rng(2)
    for _ in range(20):
        pose = gtsam.Pose2(*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi))
        src = rng.uniform(-3, 3, 2)
        body = body_bearing(src, np.array([pose.x(), pose.y(), pose.theta()])) + 0.05
        world = wrap_angle(body + pose.theta())
        vals = gtsam.Values()
        vals.insert(pose_key(1, 0), pose)
        vals.insert(SOURCE_KEY, src)
        fb = body_bearing_factor(pose_key(1, 0), SOURCE_KEY, body, 0.1)
        fw = azimuth_factor(pose_key(1, 0), SOURCE_KEY, world, 0.1)
        assert abs(fb.error(vals) - fw.error(vals)) < 1e-12
        jb = fb.linearize(vals).jacobian()[0]
        jw = fw.linearize(vals).jacobian()[0]
        assert np.allclose(abs(jb[0, 3:]), abs(jw[0, 3:]), atol=1e-9)   # source block (sign convention of Rot2)
        assert np.allclose(abs(jb[0, :2]), abs(jw[0, :2]), atol=1e-9)   # translation block
        # the project's analytic Jacobians against numerical ones
        jac = [None, None]
        azimuth_error(pose, src, world, jac)
        f = lambda p, s: azimuth_error(p, s, world)  # noqa: E731
        assert np.allclose(jac[0], numericalDerivative21(f, pose, src), atol=1e-6)
        assert np.allclose(jac[1], numericalDerivative22(f, pose, src), atol=1e-6)


def test_batch_on_body_frame_records_equals_world_frame():
    """The same run recorded in the body frame (native BearingFactor2D) and the world frame
    (custom factor): the optima agree to a small fraction of their sigma (the body frame
    adds the heading's uncertainty, 0.06 deg against 5.8 deg of bearing noise)."""
    w, _ = records(7, frame="world")
    b, _ = records(7, frame="body")
    bw, bb = batch_optimum(w), batch_optimum(b)
    sig = math.sqrt(np.linalg.eigvalsh(bw.source_cov)[-1])
    assert np.linalg.norm(bw.source - bb.source) < 0.05 * sig
    assert np.allclose(bw.source_cov, bb.source_cov, rtol=0.05)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_numpy_losses_equal_gtsam_m_estimators(loss):
    est = {"huber": gtsam.noiseModel.mEstimator.Huber.Create(2.5),
           "cauchy": gtsam.noiseModel.mEstimator.Cauchy.Create(2.5)}[loss]
    z = np.linspace(-9, 9, 37)
    assert np.allclose(robust_loss(z, loss, 2.5), [est.loss(float(v)) for v in z], rtol=1e-12)
    assert np.allclose(robust_weight(z, loss, 2.5), [est.weight(float(v)) for v in z], rtol=1e-12)
    # and the factor's robust error is that loss of the whitened residual
    vals = gtsam.Values()
    vals.insert(pose_key(1, 0), gtsam.Pose2(0.0, 0.0, 0.0))
    vals.insert(SOURCE_KEY, np.array([1.0, 0.0]))
    f = azimuth_factor(pose_key(1, 0), SOURCE_KEY, 0.4, 0.1, bearing_noise(0.1, loss, 2.5))
    assert abs(f.error(vals) - robust_loss(0.4 / 0.1, loss, 2.5)) < 1e-9
    assert set(ROBUST_LOSSES) == {"none", "huber", "cauchy"}


def test_gross_outliers_do_not_drag_the_batch_with_a_robust_loss():
    """5 of 121 bearings turned by 162 deg: the Huber batch with the gate leaves exactly
    those out and stays within 1 sigma of the batch on the clean data; the Gaussian batch
    without the gate is dragged farther."""
    bad = {17, 40, 41, 77, 110}
    ref = batch_optimum(records(11)[0])
    robust = batch_optimum(records(11, outliers=bad, config=EstimatorConfig(bearing_std=SIGMA))[0])
    gauss = batch_optimum(records(11, outliers=bad, config=EstimatorConfig(bearing_std=SIGMA, robust_loss="none",
                                                                         outlier_gate=0.0))[0])
    sig = math.sqrt(np.linalg.eigvalsh(ref.source_cov)[-1])
    assert robust.outliers == 5 and gauss.outliers == 0
    assert np.linalg.norm(robust.source - ref.source) < sig
    assert np.linalg.norm(gauss.source - ref.source) > 2 * np.linalg.norm(robust.source - ref.source)


def test_range_profile_and_chi2_are_consistent():
    est, _ = records(1)
    u = dead_reckoning(est.tracks[1])[:, :2]
    m = est.bearings.array[:, 2]
    sol = solve_source(u, m, SIGMA)
    assert abs(float(source_chi2(sol.source, u, m, np.full(len(m), SIGMA))) - sol.chi2) < 1e-9
    prof = range_profile(u, m, SIGMA, u[-1], sol.source, (1.0, 1.5, 1 / 1.5))
    assert abs(prof[0] - sol.chi2) < 1e-3 * max(sol.chi2, 1.0)    # at the optimum's own range
    assert prof[1] > sol.chi2 and prof[2] > sol.chi2


def _outlier_circle(seed, rate=0.3, n=60, arc=2.0):
    """``n`` positions on an arc of ``arc`` rad of radius 0.5 through the origin, bearings to
    (0, 1) with ``rate`` of them uniform on the circle; returns (u, m, inlier mask, source)."""
    rng = np.random.default_rng(seed)
    src = np.array([0.0, 1.0])
    t = np.linspace(0.0, arc, n)
    u = 0.5 * np.stack([np.sin(t), 1.0 - np.cos(t)], axis=1) + rng.normal(0, 1e-3, (n, 2))
    m = np.arctan2(src[1] - u[:, 1], src[0] - u[:, 0]) + rng.normal(0.0, SIGMA, n)
    bad = rng.random(n) < rate
    m[bad] = rng.uniform(-math.pi, math.pi, int(bad.sum()))
    return u, m, ~bad, src


def test_gated_source_solve_is_the_optimum_of_the_bearings_it_keeps():
    """With 30 % of the bearings uniformly wrong, the gate at the solve's own optimum: the
    kept bearings' chi^2 at the gated solution is at most theirs at the one-shot robust
    solution (it is their optimum, re-solved), its ``z`` is of every bearing at it. Over 30
    draws the gated error is the lower (Wilcoxon signed-rank on the log error ratios,
    p < 0.01; measured: lower in 24 of 30, median error 0.045 against 0.099), and without
    outliers or with the gate off it is the one-shot solve itself."""
    from robustloc.sim.stats import wilcoxon_signed_rank

    logr = []
    for seed in range(30):
        u, m, _inl, src = _outlier_circle(seed)
        one = solve_source(u, m, SIGMA, "huber", 3.0)
        sol, keep = solve_source_gated(u, m, SIGMA, "huber", 3.0, gate=5.0)
        assert keep.sum() >= 2 and sol.z.shape == m.shape
        kept = (u[keep], m[keep], np.full(int(keep.sum()), SIGMA))
        assert source_chi2(sol.source, *kept, "huber", 3.0) <= source_chi2(one.source, *kept, "huber", 3.0) + 1e-9
        assert abs(sol.chi2 - float(source_chi2(sol.source, *kept, "huber", 3.0))) < 1e-9
        d = sol.source - u
        assert np.allclose(sol.z, wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - m) / SIGMA)
        logr.append(math.log(np.linalg.norm(sol.source - src) / np.linalg.norm(one.source - src)))
    test = wilcoxon_signed_rank(logr)
    assert np.median(logr) < 0 and test["p"] < 0.01, (np.median(logr), test)
    u, m, _inl, _src = _outlier_circle(1, rate=0.0)
    one = solve_source(u, m, SIGMA, "huber", 3.0)
    for gate in (0.0, 5.0):
        sol, keep = solve_source_gated(u, m, SIGMA, "huber", 3.0, gate=gate)
        assert keep.all() and np.array_equal(sol.source, one.source)


# ----------------------------------------------------------------------------------------------
# The compiled source solve (graphs/_plankernel.c) against the numpy path, bit for bit
# ----------------------------------------------------------------------------------------------

def _kernel_or_fail():
    from robustloc.graphs import planner

    assert planner._kernel is not None, "graphs/_plankernel.c is not built: pip install -e . (make venv)"
    return planner._kernel


def test_the_kernels_sum_is_np_sum_bit_for_bit():
    """The kernel sums as np.sum does (pairwise, after numpy's 0.0 start), on random
    float64 arrays of every length 1..2000 and a few longer, magnitudes over 30 decades."""
    kernel = _kernel_or_fail()
    rng = np.random.default_rng(21)
    assert kernel.pairwise_sum(np.empty(0)) == 0.0 and math.copysign(1.0, kernel.pairwise_sum(-np.zeros(9))) == 1.0
    for n in (*range(1, 2001), 4095, 4096, 8192, 8193, 65537, 262145):
        a = rng.standard_normal(n) * np.exp(rng.uniform(-35.0, 35.0, n))
        assert kernel.pairwise_sum(a) == float(np.sum(a)), n


def test_the_kernels_take_only_native_float64_buffers():
    """A buffer of another type of 8-byte items (int64, a byte-swapped float64, complex64)
    is refused with a TypeError, not read as doubles; a float64 with an explicit native
    byte order is taken."""
    kernel = _kernel_or_fail()
    swapped = ">f8" if sys.byteorder == "little" else "<f8"
    for a in (np.arange(5), np.arange(5, dtype=swapped), np.arange(5, dtype=np.complex64)):
        with pytest.raises(TypeError, match="float64 buffer"):
            kernel.pairwise_sum(a)
    native = "<f8" if sys.byteorder == "little" else ">f8"
    assert kernel.pairwise_sum(np.arange(5, dtype=native)) == 10.0


def _random_bearings(rng, n: int, case: int):
    """K = n bearings of a random source from random positions: case 1 adds whole turns to
    some azimuths and far-out values to others (the wrap's modulo), case 2 puts the source
    on a position (rho^2 = 0), case 3 both."""
    scale = 10.0 ** rng.uniform(-3.0, 2.0)
    u = rng.normal(0.0, scale, (n, 2))
    src = rng.normal(0.0, 3.0 * scale, 2)
    m = np.arctan2(src[1] - u[:, 1], src[0] - u[:, 0]) + rng.normal(0.0, 0.1, n)
    m[rng.random(n) < 0.1] = rng.uniform(-math.pi, math.pi)     # outliers
    if case & 1:
        m += 2.0 * math.pi * rng.integers(-4, 5, n)
        m[rng.random(n) < 0.05] = rng.uniform(-1e4, 1e4)
    if case & 2:
        u[0] = src
    sigma = rng.uniform(0.005, 0.5, n)
    return u, m, sigma, src


def test_the_compiled_source_solve_is_the_numpy_path_bit_for_bit(monkeypatch):
    """source_chi2 (one source, a grid, blocks of CHI2_BLOCK), the refinement, solve_source
    (source, chi^2, information, residuals, hypotheses), the gated solve and the range
    profile are the numpy path's bit for bit with the kernel: every loss, K from 2 to 3000,
    wrapped and far-out azimuths, a source on a position."""
    from robustloc.graphs import batch, planner

    kernel = _kernel_or_fail()
    rng = np.random.default_rng(17)
    sizes = (2, 3, 7, 8, 9, 20, 64, 127, 129, 200, 517, 3000)

    def both(f):
        out = []
        for k in (kernel, None):
            monkeypatch.setattr(planner, "_kernel", k)
            out.append(f())
        return out

    for i in range(48):
        n = sizes[i % len(sizes)]
        u, m, sigma, src = _random_bearings(rng, n, i % 4)
        loss = ROBUST_LOSSES[i % len(ROBUST_LOSSES)]
        k = float(rng.uniform(0.5, 4.0))
        monkeypatch.setattr(planner, "_kernel", kernel)
        assert batch._kernel_bearings(u, m, sigma, loss) is not None     # the kernel path is the one taken
        grid = src + rng.normal(0.0, 2.0, (int(rng.integers(1, 400)), 2)) * np.abs(src).max()
        grid[0] = u[0]
        a, b = both(lambda: batch.source_chi2(grid, u, m, sigma, loss, k))
        assert np.array_equal(a, b, equal_nan=True), (i, n, loss)
        cube = grid[: len(grid) // 2 * 2].reshape(2, -1, 2)
        a, b = both(lambda: batch.source_chi2(cube, u, m, sigma, loss, k))
        assert a.shape == b.shape == cube.shape[:-1] and np.array_equal(a, b, equal_nan=True)
        a, b = both(lambda: batch.source_chi2(grid[0], u, m, sigma, loss, k))
        assert type(a) is type(b) and (a == b or (np.isnan(a) and np.isnan(b)))
        (sa, ca), (sb, cb) = both(lambda: batch._refine(grid[-1], u, m, sigma, loss, k))
        assert np.array_equal(sa, sb) and (ca == cb or (math.isnan(ca) and math.isnan(cb))), (i, n, loss)
        a, b = both(lambda: solve_source(u, m, sigma, loss, k, extra=(src + 0.1,)))
        assert (np.array_equal(a.source, b.source) and a.chi2 == b.chi2 and np.array_equal(a.info, b.info)
                and np.array_equal(a.z, b.z) and a.hypotheses == b.hypotheses), (i, n, loss)
        if n <= 600:
            (a, ka), (b, kb) = both(lambda: solve_source_gated(u, m, sigma, loss, k, gate=3.0))
            assert np.array_equal(ka, kb) and np.array_equal(a.source, b.source) and a.chi2 == b.chi2
            a, b = both(lambda: range_profile(u, m, sigma, u[-1], src, (0.5, 1.0, 2.0), loss, k, directions=61))
            assert np.array_equal(a, b, equal_nan=True)


def test_the_kernel_refuses_inconsistent_arrays():
    """The kernel's own checks: bearings of different lengths, an unknown loss code."""
    kernel = _kernel_or_fail()
    u, m, s, out = np.zeros((3, 2)), np.zeros(3), np.ones(3), np.empty(1)
    with pytest.raises(ValueError, match="u must be"):
        kernel.chi2(np.zeros(2), u, m[:2], s, 0, 3.0, out, 1 << 18)
    with pytest.raises(ValueError, match="loss"):
        kernel.refine(0.0, 1.0, u, m, s, 3, 3.0, 50)
    with pytest.raises(ValueError, match="points"):
        kernel.chi2(np.zeros(4), u, m, s, 0, 3.0, out, 1 << 18)


_NO_KERNEL = """
import sys
sys.modules["robustloc.graphs._plankernel"] = None    # as a tree that pip did not build
import numpy as np
from robustloc.graphs import planner
from robustloc.graphs.batch import solve_source, source_chi2
assert not planner.kernel_loaded()
rng = np.random.default_rng(5)
for loss in ("none", "huber", "cauchy"):
    u = rng.normal(0.0, 1.0, (150, 2))
    m = np.arctan2(2.0 - u[:, 1], 1.0 - u[:, 0]) + rng.normal(0.0, 0.1, 150) + 2 * np.pi * rng.integers(-2, 3, 150)
    sol = solve_source(u, m, 0.1, loss, 2.0)
    grid = source_chi2(rng.normal(0.0, 3.0, (300, 2)), u, m, np.full(150, 0.1), loss, 2.0)
    print(loss, *(float(v).hex() for v in (*sol.source, sol.chi2, *sol.info.ravel(), *sol.z, *grid)))
"""


def test_without_the_kernel_the_source_solve_gives_the_same_bits():
    """A tree without the compiled kernel (its import blocked in a fresh interpreter) solves
    with the numpy path, and gets the same source, chi^2, information, residuals and grid
    chi^2 as this process's compiled kernel, bit for bit."""
    import subprocess
    import sys

    _kernel_or_fail()
    code = _NO_KERNEL.replace('sys.modules["robustloc.graphs._plankernel"] = None', "")
    code = code.replace("assert not planner.kernel_loaded()", "assert planner.kernel_loaded()")
    runs = [subprocess.run([sys.executable, "-c", c], capture_output=True, text=True, timeout=300, check=False)
            for c in (_NO_KERNEL, code)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-2000:]
    assert runs[0].stdout == runs[1].stdout and len(runs[0].stdout.splitlines()) == 3
