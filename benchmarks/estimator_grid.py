"""Estimator against the batch optimum over a grid of geometries and noise models.

    python benchmarks/estimator_grid.py [--runs 100] [--cases far-5x,student-t] [--workers 2]
                                        [--config robust_loss=huber,lag=10] [--path true-circle|RULE]

Each case simulates ``--runs`` seeded runs in-process (no Zenoh): the robot drives a circle
at the true initial range (``true-circle``: constant turn r / rho_0 from perpendicular to the first bearing;
``--path RULE`` plans by any rule of :mod:`robustloc.graphs.policy` instead, e.g.
``identification-d``, ``posterior-d``, ``lookahead-d``, 72 candidates), the truth moves
with bounded-uniform motion errors, the estimator gets the *commanded* odometry and noisy
world-frame bearings. After the last step the batch maximum-likelihood optimum
(:func:`robustloc.graphs.batch.batch_optimum`) is solved on the estimator's own records.

One JSON line per case:
``median_err`` / ``batch_median_err`` / ``ratio`` (graph over batch, last step);
``divergent`` (runs whose final error exceeds both 3x the batch's and the batch's + 5
sigma, or with no estimate at all); ``not_entered`` (runs whose source never entered the
graph: their estimate is the one reported before entry); ``nees_min`` / ``nees_max`` (mean NEES over runs
at each step after entry: the extremes over steps with at least half of the runs entered);
``nees_last``; ``rmse_over_crlb`` (RMSE at the last step over sqrt(tr) of the mean bound:
the graph's marginal linearised at the true poses and source, which carries the odometry
uncertainty); ``rmse_over_crlb_known`` (same against the known-positions bound);
``outliers`` (mean gated bearings per run), ``ms`` (median update cost); ``batch_nees_last``
(the batch optimum's own mean NEES at the last step: the floor of what a Gaussian
covariance can do on those data).

``--steps N`` truncates every case at step N (the batch then gives the floor at that
checkpoint).

``per_pose`` bearings are taken at every pose after the start (``stream-10*``: a streaming
sensor, whose bearings of one pose share that pose's error).

The cases (geometries and noise kinds) are :data:`robustloc.sim.scenarios.CASES`, the ones
``robustloc compare --grid`` runs by name. Distances: ``distance`` scales the paper's source range (100 step lengths); a far case
keeps its angular sweep by scaling the step by sqrt(distance) and the number of steps by
sqrt(distance) (``far-5x-paper`` keeps the paper's step and 120 steps: the users' case).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from robustloc.errors import RobustlocError
from robustloc.graphs.batch import batch_optimum, marginal_at
from robustloc.graphs.estimator import EstimatorConfig, GraphEstimator
from robustloc.graphs.models import azimuth, azimuth_gradient, wrap_angle
from robustloc.graphs.policy import knowledge_from_estimator, next_heading, parse_rule
from robustloc.sim.scenarios import CASES, Case


def bearing_error(case: Case, rng: np.random.Generator) -> float:
    """One bearing error, rad: the case's :class:`BearingNoise` (outliers uniform on the circle)."""
    return case.bearing_noise.sample(rng)


def simulate(case: Case, seed: int, config: EstimatorConfig | None = None, path: str = "true-circle",
             batch: bool = True) -> dict:
    """One seeded run; per-step errors and NEES, the batch optimum and the bounds at the end."""
    rng_m, rng_b, rng_p = (np.random.default_rng(s) for s in np.random.SeedSequence([seed, 7]).spawn(3))
    rule = None if path == "true-circle" else parse_rule(path, candidates=72, refine=False)
    src = 1.0 * case.distance * np.array([math.cos(math.radians(case.direction)),
                                          math.sin(math.radians(case.direction))])
    cfg = config or EstimatorConfig()
    cfg = replace(cfg, bearing_std=case.sigma, motion=case.motion)
    est = GraphEstimator(cfg)
    u = np.zeros(2)
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    truth = [np.r_[u, 0.0]]
    est.add_bearing(1, wrap_angle(azimuth(src, u) + bearing_error(case, rng_b)))
    snap = est.update()
    rho0 = float(np.linalg.norm(src))
    alpha = float(est.bearing_arrays()[1][0]) - math.pi / 2
    errs, nees, ms = [], [], []
    r = case.r
    for k in range(1, case.n + 1):
        if rule is not None:
            know = knowledge_from_estimator(est, snap, 1, rule, step=r, motion=case.motion, bearing_std=case.sigma)
            alpha = next_heading(know, rule, rng_p).heading
        elif k > 1:
            alpha += r / rho0
        rt, at = case.motion.sample(rng_m, alpha, r)
        u = u + rt * np.array([math.cos(at), math.sin(at)])
        truth.append(np.r_[u, at])
        est.add_odometry(1, r * np.array([math.cos(alpha), math.sin(alpha)]), alpha)
        for _ in range(case.per_pose):
            est.add_bearing(1, wrap_angle(azimuth(src, u) + bearing_error(case, rng_b)))
        t0 = time.perf_counter()
        snap = est.update()
        ms.append(1e3 * (time.perf_counter() - t0))
        e = snap.source - src if snap.source is not None else None
        errs.append(float(np.hypot(*e)) if e is not None else math.nan)
        nees.append(float(e @ np.linalg.solve(snap.source_cov, e)) if snap.observable else math.nan)
    out = {"seed": seed, "err": errs, "nees": nees, "ms": float(np.median(ms)), "failures": est.failures,
           "entered": bool(snap.observable), "resolves": int(getattr(est, "resolves", 0)),
           "outliers": int(getattr(est, "outliers", 0))}
    known = np.zeros((2, 2))
    for p in truth[1:]:
        g = azimuth_gradient(src, p[:2])
        known += case.per_pose * np.outer(g, g) / case.sigma**2
    g = azimuth_gradient(src, truth[0][:2])
    known += np.outer(g, g) / case.sigma**2          # one bearing at the start
    out["crlb_known"] = float(np.trace(np.linalg.inv(known)))
    try:
        out["crlb"] = float(np.trace(marginal_at(est, src, {1: np.array(truth)})))
    except RobustlocError:
        out["crlb"] = math.nan
    if batch:
        try:
            b = batch_optimum(est)
            out["batch_err"] = float(np.hypot(*(b.source - src)))
            out["batch_sigma"] = float(math.sqrt(np.linalg.eigvalsh(b.source_cov)[-1]))
            out["batch_chi2"], out["batch_dof"] = b.chi2, b.dof
            eb = b.source - src
            out["batch_nees"] = float(eb @ np.linalg.solve(b.source_cov, eb))
        except RobustlocError:
            out["batch_err"] = out["batch_sigma"] = math.nan
    return out


def summarise(case: Case, runs: list[dict]) -> dict:
    err = np.array([r["err"] for r in runs])
    nees = np.array([r["nees"] for r in runs])
    last = err[:, -1]
    b = np.array([r.get("batch_err", math.nan) for r in runs])
    bs = np.array([r.get("batch_sigma", math.nan) for r in runs])
    entered = np.isfinite(nees)
    steps_ok = entered.mean(axis=0) >= 0.5
    with np.errstate(invalid="ignore"):
        mean_nees = np.array([np.nanmean(nees[:, j]) if steps_ok[j] else math.nan for j in range(nees.shape[1])])
    div = ~np.isfinite(last) | ((last > 3 * b) & (last > b + 5 * bs))
    fin = np.isfinite(last)
    rmse = float(np.sqrt(np.mean(last[fin] ** 2))) if fin.any() else math.nan
    crlb = np.nanmean([r["crlb"] for r in runs])
    crlb_known = np.mean([r["crlb_known"] for r in runs])
    out = {"case": case.name, "runs": len(runs), "steps": case.n, "step": round(case.r, 5),
           "median_err": float(np.nanmedian(last)), "batch_median_err": float(np.nanmedian(b)),
           "divergent": int(div.sum()),
           "nees_min": float(np.nanmin(mean_nees)) if steps_ok.any() else math.nan,
           "nees_max": float(np.nanmax(mean_nees)) if steps_ok.any() else math.nan,
           "nees_last": float(np.nanmean(nees[:, -1])),
           "first_full_step": int(np.argmax(steps_ok)) + 1 if steps_ok.any() else -1,
           "rmse_over_crlb": rmse / math.sqrt(crlb), "rmse_over_crlb_known": rmse / math.sqrt(crlb_known),
           "batch_rmse_over_crlb": float(np.sqrt(np.nanmean(b**2)) / math.sqrt(crlb)),
           "outliers": float(np.mean([r["outliers"] for r in runs])),
           "failures": int(sum(r["failures"] for r in runs)),
           "not_entered": int(sum(not r["entered"] for r in runs)),
           "resolves": int(sum(r["resolves"] for r in runs)),
           "ms": float(np.median([r["ms"] for r in runs]))}
    out["ratio"] = out["median_err"] / out["batch_median_err"]
    bc = [r.get("batch_chi2", math.nan) / r.get("batch_dof", 1) for r in runs]
    out["batch_chi2_per_dof"] = float(np.nanmean(bc))
    out["batch_nees_last"] = float(np.nanmean([r.get("batch_nees", math.nan) for r in runs]))
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}


def _job(args):
    case, seed, cfg, path = args
    return simulate(case, seed, cfg, path)


def parse_config(text: str) -> EstimatorConfig:
    kw = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        k, _, v = item.partition("=")
        try:
            kw[k] = int(v)
        except ValueError:
            try:
                kw[k] = float(v)
            except ValueError:
                kw[k] = v
    return EstimatorConfig(**kw)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--cases", default="", help="comma-separated case names (default: all)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--config", default="", help="EstimatorConfig overrides, k=v,...")
    ap.add_argument("--path", default="true-circle",
                    help="true-circle (a circle at the true range) or a rule name, e.g. posterior-d")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=0, help="truncate every case at this step (0: the case's own)")
    args = ap.parse_args(argv)
    names = [n for n in args.cases.split(",") if n] or list(CASES)
    unknown = [n for n in names if n not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {', '.join(unknown)}; known: {', '.join(CASES)}")
    if args.path != "true-circle":
        try:
            parse_rule(args.path)
        except RobustlocError as exc:
            ap.error(str(exc))
    cfg = parse_config(args.config)
    with ProcessPoolExecutor(args.workers) as pool:
        for name in names:
            case = CASES[name] if not args.steps else replace(CASES[name], steps=args.steps)
            t0 = time.perf_counter()
            runs = list(pool.map(_job, [(case, args.seed * 100_000 + i, cfg, args.path) for i in range(args.runs)]))
            line = summarise(case, runs)
            line["seconds"] = round(time.perf_counter() - t0, 1)
            line["config"] = args.config
            line["path"] = args.path
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    sys.exit(main())
