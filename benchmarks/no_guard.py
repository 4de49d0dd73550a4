"""Does a rule need the trap guard? Paired statistics from ``robustloc compare`` outputs.

    python benchmarks/no_guard.py OUT_DIR [OUT_DIR ...] [--baseline identification-d]

Reads ``runs.csv`` of one or more comparison directories of the same scenario and seed
(for example one run with the guard on and one with ``--no-guard``: run i draws the same
noise in both, so runs pair across directories; a rule the guard binds is named
``<name> (no guard)`` in a ``--no-guard`` directory). Per strategy, at the last step:

- paired ratio to the baseline's final error: median, with its order-statistic 95 % CI (``stats.median_ci``, as the comparison's);
- win rate (final error below the baseline's in the same run) with the exact two-sided
  sign-test p-value (ties left out);
- divergent runs (final error above summary.json's ``divergence_threshold``, 0.5 x the larger of
  the initial range and the step as ``robustloc compare`` counts them, or no estimate) with the exact
  one-sided 95 % upper bound on the divergence rate (Clopper-Pearson; 3/n for 0 of n);
- the closest approach to the true source over the whole run: minimum over runs, 5th
  percentile, and the count of runs closer than 10 steps (the guard's standoff floor);
  in brackets those of them *blind*: the estimate's error at that step at least the
  distance (the robot on the source without knowing it: the trap), as opposed to homing
  in on a source already located to better than the distance;
- NEES of the final estimate: mean, median, and the share above the chi^2_2 99 % quantile.

Prints a markdown table.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np

from robustloc.errors import RobustlocError
from robustloc.graphs.policy import UNGUARDED_FAMILIES, parse_rule
from robustloc.sim.report import divergence_threshold
from robustloc.sim.stats import median_ci
from robustloc.sim.scenarios import load_scenario

CHI2_2_99 = 9.210340371976184      # 99 % quantile of chi^2 with 2 dof
STANDOFF_STEPS = 10                # the trap guard's standoff floor, in steps


def read_runs(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """strategy -> {"run", "error", "nees" (at the last step), "closest" (the run's least distance
    to the true source), "range0" (at step 1), "error_at_closest" (the estimate's error there)}, (runs,) each."""
    rows: dict[str, dict[int, list]] = {}
    with open(path / "runs.csv", newline="") as f:
        table = list(csv.DictReader(f))
    for r in table:
        runs = rows.setdefault(r["strategy"], {})
        run = runs.setdefault(int(r["run"]), [0, math.nan, math.nan, math.inf, math.nan, math.nan])
        step, dist = int(r["step"]), float(r["distance"])
        if dist < run[3]:
            run[3], run[5] = dist, float(r["error"])
        if step == 1:
            run[4] = dist
        if step >= run[0]:
            run[0], run[1], run[2] = step, float(r["error"]), float(r["nees"])
    out = {}
    for s, runs in rows.items():
        order = sorted(runs)
        a = np.array([runs[i] for i in order], dtype=float)
        out[s] = {"run": np.array(order), "error": a[:, 1], "nees": a[:, 2], "closest": a[:, 3], "range0": a[:, 4],
                  "error_at_closest": a[:, 5]}
    return out


def sign_test_p(wins: int, n: int) -> float:
    """Exact two-sided sign-test p-value of ``wins`` successes in ``n`` fair trials."""
    k = min(wins, n - wins)
    return min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n)


def upper_rate(events: int, n: int, alpha: float = 0.05) -> float:
    """One-sided (1 - alpha) Clopper-Pearson upper bound of a rate from ``events`` of ``n``."""
    if events >= n:
        return 1.0
    lo, hi = events / n, 1.0
    for _ in range(60):                      # bisection on P(X <= events | p) = alpha
        mid = 0.5 * (lo + hi)
        cdf = sum(math.comb(n, i) * mid**i * (1 - mid) ** (n - i) for i in range(events + 1))
        lo, hi = (mid, hi) if cdf > alpha else (lo, mid)
    return hi


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--baseline", default="identification-d")
    ap.add_argument("--step", type=float, default=None, help="step length, m (default: summary.json's step)")
    args = ap.parse_args(argv)
    data: dict[str, dict] = {}
    step = args.step
    threshold = None
    first = None
    for d in args.dirs:
        try:
            summary = json.loads((d / "summary.json").read_text())
        except (OSError, ValueError) as exc:
            raise SystemExit(f"{d}: no comparison's summary.json ({exc})") from None
        unguarded = not summary["guard"]
        first = first or summary
        pairing = ("scenario", "seed", "steps", "step")
        if tuple(summary.get(k) for k in pairing) != tuple(first.get(k) for k in pairing):
            def said(sm):
                return ", ".join(f"{k} {sm.get(k)!r}" for k in pairing)
            raise SystemExit(f"{d}: {said(summary)}, not the first directory's {said(first)}: its runs do not pair")
        if step is None:
            step = summary.get("step")
        if threshold is None:             # the comparison's own (the same scenario in every directory)
            threshold = summary.get("divergence_threshold")
        if step is None:                  # a summary.json written before it recorded the step
            try:
                step = load_scenario(summary["scenario"]).step
            except RobustlocError:
                raise SystemExit(f"{d}/summary.json has no step and scenario {summary['scenario']!r} is not a "
                                 "preset: pass --step") from None
        for s, v in read_runs(d).items():
            bound = parse_rule(s).family not in UNGUARDED_FAMILIES + ("baseline",)
            name = f"{s} (no guard)" if unguarded and bound else s
            if name not in data:          # a rule the guard never binds runs the same in both
                data[name] = v
    base = data[args.baseline]
    rng = np.random.default_rng(0)
    print(f"| strategy | paired ratio to {args.baseline}, median [95 % CI] | wins (sign-test p) | divergent "
          f"(95 % upper rate) | closest approach min / p5, m | runs < {STANDOFF_STEPS} steps (of them blind) | NEES mean / median / > chi2 99 % |")
    print("|---|---|---|---|---|---|---|")
    for s, v in data.items():
        if not np.array_equal(v["run"], base["run"]):
            raise SystemExit(f"{s}: runs do not pair with {args.baseline}")
        n = v["error"].size
        err = np.where(np.isfinite(v["error"]), v["error"], np.inf)
        ratio = err / base["error"]
        lo, hi = median_ci(ratio, rng)
        wins, ties = int(np.sum(err < base["error"])), int(np.sum(err == base["error"]))
        limit = threshold if threshold is not None else np.array([divergence_threshold(r, step) for r in v["range0"]])
        div = int(np.sum(~np.isfinite(v["error"]) | (v["error"] > limit)))
        near = v["closest"] < STANDOFF_STEPS * step
        close = int(np.sum(near))
        blind = int(np.sum(near & ~(v["error_at_closest"] < v["closest"])))
        nees = v["nees"][np.isfinite(v["nees"])]
        print(f"| {s} | {np.median(ratio):.3f} [{lo:.3f}, {hi:.3f}] | {wins}/{n} ({sign_test_p(wins, n - ties) if ties < n else math.nan:.2g}) | "
              f"{div}/{n} ({upper_rate(div, n):.3f}) | {v['closest'].min():.3g} / {np.percentile(v['closest'], 5):.3g} | "
              f"{close}/{n} ({blind}) | {np.mean(nees):.2f} / {np.median(nees):.2f} / {np.mean(nees > CHI2_2_99):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
