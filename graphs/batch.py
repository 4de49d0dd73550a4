"""Batch maximum-likelihood reference and the source-only multi-start solve (DESIGN §3).

* :func:`solve_source` — the source alone, robot positions held fixed: a robust
  Gauss-Newton (IRLS) from many range hypotheses along the bearing lines (geometric in
  range, i.e. uniform in inverse range), the lowest chi^2 kept. Vectorised numpy, O(K)
  per hypothesis; :class:`~robustloc.graphs.estimator.GraphEstimator` uses it to enter
  the source into the graph and to re-solve it when the incremental solution is stuck.
* :func:`batch_optimum` — Levenberg-Marquardt over *all* poses and the source of an
  estimator's own records (start poses, commanded odometry, every accepted bearing), the
  same noise models as the estimator (robust loss and gate included), started from the
  best source hypotheses of :func:`solve_source`; the source marginal from
  ``gtsam.Marginals``. Native GTSAM factors where they exist (``PriorFactorPose2``,
  ``BearingFactor2D`` for body-frame bearings), the project's factors otherwise.

chi^2 is twice the graph error: the whitened sum of squares for Gaussian factors, twice
the summed M-estimator loss with a robust one.

:func:`source_chi2` and the refinement of :func:`solve_source` run in the compiled kernel
(graphs/_plankernel.c, built by pip) when it is there, and in numpy otherwise: the same
values bit for bit (the kernel takes its azimuths and logarithms from numpy and sums as
``np.sum`` does).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import gtsam
import numpy as np

from robustloc.errors import ObservabilityError
from robustloc.graphs import planner as _planner
from robustloc.graphs.factors import (azimuth_factor, bearing_noise, body_bearing_factor, odometry_factor,
                                      robust_loss, robust_weight)
from robustloc.graphs.keys import SOURCE_KEY, pose_key
from robustloc.graphs.models import azimuth, azimuth_gradient, wrap_angle

#: ranges of the hypotheses along each reference bearing line, in units of the path's extent
HYPOTHESIS_RANGES = np.geomspace(1e-2, 1e4, 49)
#: reference bearing lines the hypotheses lie on (fractions of the bearing sequence)
HYPOTHESIS_LINES = (0.0, 0.25, 0.5, 0.75, 1.0)


@dataclass(frozen=True)
class SourceSolution:
    """Result of :func:`solve_source`: the source (2,), m; chi2 at it; info = J^T W J (2, 2)
    of the whitened, robust-weighted bearings (its inverse is the fixed-pose covariance);
    z the whitened residuals (K,) at the solution; hypotheses tried."""

    source: np.ndarray
    chi2: float
    info: np.ndarray
    z: np.ndarray
    hypotheses: int


#: sources x bearings evaluated at once by :func:`source_chi2`: its temporaries stay near
#: 2 MB each however many bearings there are (245 hypotheses x 5000 bearings made ~60 MB
#: of transient arrays, which showed as RSS spikes in a long-running service)
CHI2_BLOCK = 1 << 18


#: the kernel's codes of factors.ROBUST_LOSSES
_LOSS_CODES = {"none": 0, "huber": 1, "cauchy": 2}


@functools.cache
def _sums_like_numpy(kernel) -> bool:
    """Whether the kernel's pairwise summation is this numpy's ``np.sum`` bit for bit (numpy
    has changed how an add reduction starts; on any difference the numpy path runs)."""
    rng = np.random.default_rng(0)
    for n in (*range(1, 20), 127, 128, 129, 255, 256, 257, 1000, 4097, 70001):
        a = rng.standard_normal(n) * np.exp(rng.uniform(-30.0, 30.0, n))
        if kernel.pairwise_sum(a) != float(np.sum(a)):
            return False
    return True


def _kernel_bearings(u, m, sigma, loss: str):
    """The kernel and the bearings as it takes them (u (K, 2), m (K,), sigma (K,) float64, C
    order), or None when the numpy path runs: no kernel, another loss (whose error the numpy
    path raises), shapes that are not those of K bearings."""
    kernel = _planner._kernel
    if kernel is None or loss not in _LOSS_CODES or not _sums_like_numpy(kernel):
        return None
    u = np.ascontiguousarray(u, dtype=float)
    m = np.ascontiguousarray(m, dtype=float)
    if m.ndim != 1 or u.shape != (len(m), 2):
        return None
    if type(sigma) is not np.ndarray or sigma.shape != m.shape:
        if np.shape(sigma) not in ((), (1,), m.shape):
            return None
        sigma = np.broadcast_to(np.asarray(sigma, dtype=float), m.shape)
    return kernel, u, m, np.ascontiguousarray(sigma, dtype=float)


def source_chi2(s: np.ndarray, u: np.ndarray, m: np.ndarray, sigma: np.ndarray, loss: str = "none",
                k: float = 3.0) -> np.ndarray:
    """chi^2 = 2 sum rho(z) of the bearings (u (K, 2), m (K,), sigma (K,)) at sources ``s``
    (..., 2); broadcasts over leading axes of ``s``, evaluated in blocks of CHI2_BLOCK."""
    s = np.asarray(s, dtype=float)
    kb = _kernel_bearings(u, m, sigma, loss) if s.ndim and s.shape[-1] == 2 else None
    if kb is not None:
        kernel, u, m, sigma = kb
        out = np.empty(s.shape[:-1])
        kernel.chi2(np.ascontiguousarray(s), u, m, sigma, _LOSS_CODES[loss], float(k), out, CHI2_BLOCK)
        return out[()] if s.ndim == 1 else out
    per = max(1, CHI2_BLOCK // max(len(np.atleast_1d(m)), 1))
    if s.ndim > 1 and s.size // 2 > per:
        flat = s.reshape(-1, 2)
        out = np.empty(len(flat))
        for i in range(0, len(flat), per):
            out[i:i + per] = _source_chi2(flat[i:i + per], u, m, sigma, loss, k)
        return out.reshape(s.shape[:-1])
    return _source_chi2(s, u, m, sigma, loss, k)


def _source_chi2(s: np.ndarray, u, m, sigma, loss: str, k: float) -> np.ndarray:
    d = s[..., None, :] - u
    z = wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - m) / sigma
    return 2.0 * np.sum(robust_loss(z, loss, k), axis=-1)


def _refine(s: np.ndarray, u, m, sigma, loss, k, iterations: int = 50) -> tuple[np.ndarray, float]:
    """Damped robust Gauss-Newton (Levenberg, Marquardt scaling) on the source from ``s``;
    returns (s, chi2). Stops when a step changes chi^2 by less than 1e-10 relative."""
    s = np.asarray(s, dtype=float).copy()
    kb = _kernel_bearings(u, m, sigma, loss) if s.shape == (2,) else None
    if kb is not None:
        kernel, u, m, sigma = kb
        sx, sy, chi = kernel.refine(float(s[0]), float(s[1]), u, m, sigma, _LOSS_CODES[loss], float(k), int(iterations))
        return np.array([sx, sy]), chi
    chi = float(source_chi2(s, u, m, sigma, loss, k))
    lam = 1e-6
    for _ in range(iterations):
        dx, dy = s[0] - u[:, 0], s[1] - u[:, 1]
        rho2 = np.maximum(dx * dx + dy * dy, 1e-300)
        z = wrap_angle(np.arctan2(dy, dx) - m) / sigma
        w = robust_weight(z, loss, k)
        jx, jy = -dy / rho2 / sigma, dx / rho2 / sigma
        h00, h01, h11 = float(np.sum(w * jx * jx)), float(np.sum(w * jx * jy)), float(np.sum(w * jy * jy))
        g0, g1 = float(np.sum(w * jx * z)), float(np.sum(w * jy * z))
        improved = converged = False
        for _ in range(12):
            a00, a11 = h00 * (1.0 + lam) + 1e-300, h11 * (1.0 + lam) + 1e-300
            det = a00 * a11 - h01 * h01
            if not det > 0:
                lam *= 10.0
                continue
            step = np.array([-(a11 * g0 - h01 * g1) / det, -(a00 * g1 - h01 * g0) / det])
            trial = s + step
            c = float(source_chi2(trial, u, m, sigma, loss, k))
            if np.isfinite(c) and c <= chi:
                converged = chi - c <= 1e-10 * max(chi, 1.0)
                s, chi, lam = trial, c, max(lam / 10.0, 1e-12)
                improved = True
                break
            lam *= 10.0
        if not improved or converged:
            break
    return s, chi


def source_hypotheses(u: np.ndarray, m: np.ndarray, extra=()) -> np.ndarray:
    """Candidate sources (N, 2): points along a few bearing lines at ranges geometric from
    1e-2 to 1e4 times the path's extent (uniform in inverse range), plus ``extra`` points."""
    extent = float(np.max(np.linalg.norm(u - u.mean(axis=0), axis=1)))
    extent = max(extent, 1e-6)
    idx = sorted({int(round(f * (len(m) - 1))) for f in HYPOTHESIS_LINES})
    t = HYPOTHESIS_RANGES * extent
    lines = np.array([[math.cos(m[i]), math.sin(m[i])] for i in idx])
    pts = [(u[idx][:, None, :] + t[None, :, None] * lines[:, None, :]).reshape(-1, 2)]
    pts += [np.asarray(e, dtype=float).reshape(1, 2) for e in extra if e is not None]
    return np.concatenate(pts, axis=0)


def solve_source(positions, azimuths, sigmas, loss: str = "none", k: float = 3.0, extra=(),
                 refine: int = 4) -> SourceSolution:
    """Source-only maximum likelihood with the robot positions held fixed.

    positions (K, 2) m, azimuths (K,) rad world frame, sigmas (K,) rad. Every hypothesis of
    :func:`source_hypotheses` (and ``extra`` starts, e.g. the current estimate) is scored by
    chi^2; the ``refine`` best, on distinct lines or ranges, are refined by damped robust
    Gauss-Newton and the lowest chi^2 wins (ties: the first). Deterministic.
    Raises ObservabilityError with fewer than two bearings.
    """
    u = np.asarray(positions, dtype=float).reshape(-1, 2)
    m = np.asarray(azimuths, dtype=float).reshape(-1)
    sig = np.broadcast_to(np.asarray(sigmas, dtype=float), m.shape).copy()
    if len(m) < 2:
        raise ObservabilityError(f"the source needs at least two bearings, got {len(m)}")
    cand = source_hypotheses(u, m, extra)
    chi = source_chi2(cand, u, m, sig, loss, k)
    order = np.argsort(chi, kind="stable")
    picked: list[np.ndarray] = []
    apart: list[float] = []     # a picked start's exclusion radius, 0.2 of its range from the last position
    for i in order:
        c = cand[i]
        if not np.isfinite(chi[i]):
            break
        if all(np.linalg.norm(c - p) > r for p, r in zip(picked, apart)):
            picked.append(c)
            apart.append(0.2 * max(np.linalg.norm(c - u[-1]), 1e-9))
        if len(picked) >= refine:
            break
    for e in extra:   # explicit starts are always refined
        if e is not None:
            picked.append(np.asarray(e, dtype=float))
    best_s, best_chi = None, math.inf
    for p in picked:
        s, c = _refine(np.asarray(p, dtype=float), u, m, sig, loss, k)
        if c < best_chi - 1e-9 * max(best_chi, 1.0) if math.isfinite(best_chi) else np.isfinite(c):
            best_s, best_chi = s, c
    if best_s is None:
        raise ObservabilityError("no finite source hypothesis")
    d = best_s - u
    rho2 = np.maximum(np.sum(d * d, axis=1), 1e-300)
    z = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - m) / sig
    w = robust_weight(z, loss, k)
    jac = np.stack([-d[:, 1], d[:, 0]], axis=1) / rho2[:, None] / sig[:, None]
    info = (jac * w[:, None]).T @ jac
    return SourceSolution(best_s, best_chi, info, z, len(cand) + len(picked))


#: rounds of :func:`solve_source_gated` (gate, re-solve on the rest) before its set is kept
GATE_ROUNDS = 3


def solve_source_gated(positions, azimuths, sigmas, loss: str = "none", k: float = 3.0, gate: float = 0.0,
                       extra=(), refine: int = 4, position_cov=None) -> tuple[SourceSolution, np.ndarray]:
    """:func:`solve_source` with the outlier gate at its own optimum: (solution, keep).

    Bearings whose whitened residual at the solution exceeds ``gate`` are left out and the
    source re-solved on the rest (from that solution), until the set is stable or for
    GATE_ROUNDS rounds; ``keep`` (K,) bool is the final set, the solution's chi^2 and
    information are of the kept bearings, its ``z`` of all K at it. A robust loss bounds an
    outlier's pull but does not remove it: with many bearings wrong, the maximum
    likelihood of all of them can sit where the kept ones' chi^2 is far from its minimum,
    so a test on the kept ones must start from their own optimum. ``gate`` 0: no gate,
    keep all. ``position_cov`` (K, 2, 2): the positions' own covariance (dead reckoning's),
    added to the gate's variance through the bearing's gradient (``sigma^2 + g S g^T``) and
    not to the fit's weights: with bearings far more precise than the positions they were
    taken from, sigma alone would gate every bearing but the nearest few. Raises
    ObservabilityError with fewer than two bearings.
    """
    u = np.asarray(positions, dtype=float).reshape(-1, 2)
    m = np.asarray(azimuths, dtype=float).reshape(-1)
    sig = np.broadcast_to(np.asarray(sigmas, dtype=float), m.shape).copy()
    sol = solve_source(u, m, sig, loss, k, extra=extra, refine=refine)
    keep = np.ones(len(m), dtype=bool)
    if not gate > 0:
        return sol, keep

    def gate_z(src: np.ndarray, z: np.ndarray) -> np.ndarray:
        if position_cov is None:
            return z
        g = azimuth_gradient(src, u)
        return z * sig / np.sqrt(sig * sig + np.einsum("ki,kij,kj->k", g, position_cov, g))

    z_all = sol.z
    for _ in range(GATE_ROUNDS):
        new = np.abs(gate_z(sol.source, z_all)) <= gate
        if np.array_equal(new, keep) or new.sum() < 2:
            break
        keep = new
        sol = solve_source(u[keep], m[keep], sig[keep], loss, k, extra=(sol.source,), refine=refine)
        z_all = wrap_angle(azimuth(sol.source, u) - m) / sig
    return SourceSolution(sol.source, sol.chi2, sol.info, z_all, sol.hypotheses), keep


def range_profile(positions, azimuths, sigmas, origin, source, factors, loss: str = "none",
                  k: float = 3.0, directions: int = 241) -> np.ndarray:
    """Profile chi^2 of the range: for each ``f`` in ``factors``, the least chi^2 over
    sources at distance ``f x |source - origin|`` from ``origin`` (minimised over the
    direction: a grid of ``directions`` directions within +-60 deg of ``source``'s, then
    three finer grids of 21 around the best). Bearing-only information evaluated at a short estimate is overstated,
    so a covariance alone cannot say the range is bounded; the profile can."""
    u = np.asarray(positions, dtype=float).reshape(-1, 2)
    m = np.asarray(azimuths, dtype=float).reshape(-1)
    sig = np.broadcast_to(np.asarray(sigmas, dtype=float), m.shape)
    o = np.asarray(origin, dtype=float)
    d = np.asarray(source, dtype=float) - o
    rho, phi0 = float(np.hypot(*d)), math.atan2(d[1], d[0])
    out = []
    for f in factors:
        phis = phi0 + np.linspace(-math.pi / 3, math.pi / 3, int(directions))
        step = phis[1] - phis[0]
        for _ in range(4):
            pts = o + f * rho * np.stack([np.cos(phis), np.sin(phis)], axis=1)
            chi = source_chi2(pts, u, m, sig, loss, k)
            j = int(np.argmin(chi))
            best = float(chi[j])
            phis = phis[j] + np.linspace(-step, step, 21)
            step = phis[1] - phis[0]
        out.append(best)
    return np.array(out)


# ----------------------------------------------------------------------------------------------
# Full batch maximum likelihood over an estimator's records
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BatchResult:
    """Batch maximum-likelihood solution of an estimator's records.

    source (2,) m and source_cov (2, 2) m^2 (``gtsam.Marginals``); chi2 = 2 x graph error
    at the solution; dof = bearings used + 3 x odometry steps + 3 x vehicles - unknowns
    (the expectation of chi2 for Gaussian noise); iterations of the winning LM run;
    poses: vehicle -> (N, 3) (x, y, theta); used: bearings in the graph (the gate's
    outliers excluded, as in the estimator); outliers: bearings the gate left out;
    starts: LM runs tried.
    """

    source: np.ndarray
    source_cov: np.ndarray
    chi2: float
    dof: int
    iterations: int
    poses: dict
    used: int
    outliers: int
    starts: int


def _start_pose(track) -> np.ndarray:
    return np.asarray(getattr(track, "start", track.poses[0]), dtype=float)


def dead_reckoning(track, motion=None) -> np.ndarray:
    """(N, 3) poses of a vehicle track from its start and commanded odometry: with a
    ``motion`` model, its true steps' mean (``MotionNoise.mean_step``, the odometry
    factors' mean), else the commanded steps."""
    start = _start_pose(track)
    out = np.empty((len(track.steps) + 1, 3))
    out[0] = start
    if track.steps:
        d = np.array([s[0] for s in track.steps], dtype=float)
        cum = np.cumsum(d, axis=0)
        out[1:, :2] = start[:2] + (cum if motion is None else motion.mean_step(cum))
        out[1:, 2] = [s[1] for s in track.steps]
    return out


def _world_bearings(rows: np.ndarray, poses: dict) -> tuple[np.ndarray, np.ndarray]:
    u = np.empty((len(rows), 2))
    m = np.empty(len(rows))
    for i, r in enumerate(rows):
        p = poses[int(r[0])][int(r[1])]
        u[i] = p[:2]
        m[i] = r[2] + (p[2] if r[3] > 0 else 0.0)
    return u, wrap_angle(m)


def records_graph(est, keep=None, loss: str = "none", k: float = 3.0) -> gtsam.NonlinearFactorGraph:
    """The full factor graph of ``est``'s records: start priors, odometry and the bearings
    selected by ``keep`` (bool (K,), default all), with ``loss`` on the bearings."""
    c = est.config
    rows = np.asarray(est.bearings.array, dtype=float)
    keep = np.ones(len(rows), dtype=bool) if keep is None else keep
    prior_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([c.start_position_std, c.start_position_std,
                                                              c.start_heading_std]))
    g = gtsam.NonlinearFactorGraph()
    for v, tr in est.tracks.items():
        g.add(gtsam.PriorFactorPose2(pose_key(v, 0), gtsam.Pose2(*_start_pose(tr)), prior_noise))
        for i, (d, h) in enumerate(tr.steps):
            g.add(odometry_factor(pose_key(v, i), pose_key(v, i + 1), d, h, c.motion, c.odometry_heading_std))
    for r in rows[keep]:
        key = pose_key(int(r[0]), int(r[1]))
        noise = bearing_noise(float(r[4]), loss, k)
        if r[3] > 0:
            g.add(body_bearing_factor(key, SOURCE_KEY, float(r[2]), float(r[4]), noise))
        else:
            g.add(azimuth_factor(key, SOURCE_KEY, float(r[2]), float(r[4]), noise))
    return g


def _values(source, poses: dict) -> gtsam.Values:
    vals = gtsam.Values()
    for v, p in poses.items():
        for i, q in enumerate(p):
            vals.insert(pose_key(v, i), gtsam.Pose2(*q))
    vals.insert(SOURCE_KEY, np.asarray(source, dtype=float))
    return vals


def marginal_at(est, source, poses: dict) -> np.ndarray:
    """(2, 2) source marginal of ``est``'s full Gaussian graph linearised at the given
    ``source`` and ``poses`` (vehicle -> (N, 3)): at the truth, the Cramer-Rao bound with
    uncertain positions (DESIGN §4)."""
    graph = records_graph(est)
    try:
        return np.asarray(gtsam.Marginals(graph, _values(source, poses)).marginalCovariance(SOURCE_KEY), dtype=float)
    except RuntimeError as exc:
        raise ObservabilityError(f"the source is unconstrained at these values ({str(exc).strip()[:80]})") from exc


def batch_optimum(est, starts: int = 3, max_iterations: int = 200, gate: bool = True) -> BatchResult:
    """Levenberg-Marquardt over all poses and the source of ``est``'s records.

    ``est``: a GraphEstimator or PseudoLinearEstimator (reads ``est.tracks`` (start pose,
    ``steps``), ``est.bearings`` and ``est.config``: bearing sigmas as recorded, motion
    noise, heading std, start priors, robust loss). Poses start at dead reckoning; the
    source at the ``starts`` best hypotheses of :func:`solve_source` on the dead-reckoned
    positions; the lowest final chi^2 wins. With ``gate`` and ``config.outlier_gate`` > 0,
    bearings whose whitened residual at the solution exceeds the gate are left out and LM
    runs once more from that solution (the estimator's gate, applied to the batch).
    Raises ObservabilityError when there are fewer than two bearings.
    """
    c = est.config
    rows = np.asarray(est.bearings.array, dtype=float)
    if len(rows) < 2:
        raise ObservabilityError(f"the source needs at least two bearings, got {len(rows)}")
    loss, k = getattr(c, "robust_loss", "none"), float(getattr(c, "robust_k", 3.0))
    dr = {v: dead_reckoning(tr, c.motion) for v, tr in est.tracks.items()}

    def build(keep: np.ndarray) -> gtsam.NonlinearFactorGraph:
        return records_graph(est, keep, loss, k)

    def run(graph, vals):
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(1e-12)
        params.setAbsoluteErrorTol(1e-12)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, vals, params)
        try:
            res = opt.optimize()
        except RuntimeError:
            return None, math.inf, 0
        return res, 2.0 * graph.error(res), opt.iterations()

    def values(source, poses):
        return _values(source, poses)

    keep = np.ones(len(rows), dtype=bool)
    u, m = _world_bearings(rows, dr)
    hyp = solve_source(u, m, rows[:, 4], loss, k, refine=starts)
    cand = [hyp.source]
    # the other refined hypotheses: re-derive them as distinct low-chi^2 starts
    pts = source_hypotheses(u, m)
    chi = source_chi2(pts, u, m, rows[:, 4], loss, k)
    for i in np.argsort(chi, kind="stable"):
        if len(cand) >= starts:
            break
        p = pts[i]
        if all(np.linalg.norm(p - q) > 0.2 * max(np.linalg.norm(q - u[-1]), 1e-9) for q in cand):
            cand.append(_refine(p, u, m, rows[:, 4], loss, k)[0])
    graph = build(keep)
    best = (None, math.inf, 0)
    for s0 in cand:
        r = run(graph, values(s0, dr))
        if r[1] < best[1]:
            best = r
    if best[0] is None:
        raise ObservabilityError("batch optimisation failed from every start")
    res, chi2, iters = best
    gate_sigmas = float(getattr(c, "outlier_gate", 0.0) or 0.0)
    if gate and gate_sigmas > 0:
        poses = {v: np.array([[res.atPose2(pose_key(v, i)).x(), res.atPose2(pose_key(v, i)).y(),
                               res.atPose2(pose_key(v, i)).theta()] for i in range(len(p))]) for v, p in dr.items()}
        u, m = _world_bearings(rows, poses)
        s = res.atPoint2(SOURCE_KEY)
        z = wrap_angle(np.arctan2(s[1] - u[:, 1], s[0] - u[:, 0]) - m) / rows[:, 4]
        keep = np.abs(z) <= gate_sigmas
        if not keep.all() and keep.sum() >= 2:
            graph = build(keep)
            r = run(graph, res)
            if r[0] is not None:
                res, chi2, iters = r[0], r[1], iters + r[2]
        else:
            keep = np.ones(len(rows), dtype=bool)
    try:
        cov = np.asarray(gtsam.Marginals(graph, res).marginalCovariance(SOURCE_KEY), dtype=float)
    except RuntimeError as exc:
        raise ObservabilityError(f"batch marginals: the source is unconstrained ({str(exc).strip()[:80]})") from exc
    poses = {v: np.array([[res.atPose2(pose_key(v, i)).x(), res.atPose2(pose_key(v, i)).y(),
                           res.atPose2(pose_key(v, i)).theta()] for i in range(len(p))]) for v, p in dr.items()}
    n_steps = sum(len(tr.steps) for tr in est.tracks.values())
    n_vehicles = len(est.tracks)
    dof = int(keep.sum()) + 3 * n_steps + 3 * n_vehicles - (3 * (n_steps + n_vehicles) + 2)
    return BatchResult(np.asarray(res.atPoint2(SOURCE_KEY), dtype=float).copy(), cov, float(chi2), dof, int(iters),
                       poses, int(keep.sum()), int((~keep).sum()), len(cand))

