"""``robustloc compare``: Monte Carlo comparison of design criteria (issue 3; paper §3.3, Fig. 1).

Runs every (strategy, run) of a scenario in-process on ``robustloc.graphs`` with the
simulated robot of :mod:`robustloc.sim.compare_run`, then writes to ``--out``:

- ``runs.csv``: one row per (strategy, run, step) (columns: ``compare_run.COLUMNS``; m, rad);
  the same arguments give byte-identical files (explicit seeds, fixed merge order);
- ``summary.json`` / ``summary.md``: per strategy, median / mean / 95th-percentile error at
  three checkpoints (steps/3, 2 steps/3, steps: 40, 80, 120 by default) with bootstrap 95 %
  confidence intervals, ``divergent_runs`` (final error > 0.5 x the initial range, i.e.
  0.5 m in paper-2016, or no estimate), mean final distance to the source,
  ``crlb_ratio`` = RMSE / sqrt(mean tr CRLB) at the last step, NEES of the estimator against
  its own covariance, runtime per run; and the paper's qualitative claims checked as numbers;
- ``trajectories.png``, ``error.png``, ``crlb.png`` (:mod:`robustloc.sim.plots`).

Parallelism: ``jobs`` worker processes (``spawn``); tasks are submitted and merged in
(strategy, run) order, so the output does not depend on ``jobs``.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import math
import multiprocessing
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robustloc.errors import ConfigError
from robustloc.sim.compare_run import COLUMNS, RunResult, RunSpec, simulate_run
from robustloc.sim.scenarios import PRESETS, Scenario, load_scenario
from robustloc.sim.strategies import STRATEGIES, family, parse_strategies

log = logging.getLogger(__name__)

ESTIMATORS = ("graph", "implicit")
BOOTSTRAP = 2000
CHI2_2_95 = 5.991464547107979   # 95 % quantile of chi^2 with 2 dof


@dataclass(frozen=True)
class CompareConfig:
    """Arguments of one comparison (the CLI flags, validated)."""

    scenario: Scenario
    strategies: tuple[str, ...]
    runs: int
    steps: int
    estimator: str = "graph"
    seed: int = 0
    jobs: int = 1
    guard: bool = True
    candidates: int = 360

    def __post_init__(self) -> None:
        for name, lo in (("runs", 1), ("steps", 3), ("jobs", 1), ("candidates", 3)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ConfigError(f"{name} must be an integer >= {lo}, got {v!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"unknown estimator {self.estimator!r}; use graph or implicit")
        if not self.strategies:
            raise ConfigError("no strategy selected")
        parse_strategies(",".join(self.strategies))

    def specs(self) -> list[RunSpec]:
        """Every (strategy, run) task, in merge order."""
        return [RunSpec(self.scenario, s, self.estimator, i, self.seed, self.steps, self.guard, self.candidates)
                for s in self.strategies for i in range(self.runs)]


@dataclass(frozen=True)
class CompareResult:
    """What :func:`compare` produced: output paths, the summary dict, wall time (s)."""

    out: Path
    csv_path: Path
    summary: dict
    wall_seconds: float
    figures: tuple[Path, ...]


# ----------------------------------------------------------------------------------------------
# Running
# ----------------------------------------------------------------------------------------------

def _worker_init() -> None:
    # tiny matrices: BLAS threads only contend with the other worker
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def run_all(config: CompareConfig, progress: bool = False) -> list[RunResult]:
    """Run every task of ``config`` (in ``config.jobs`` processes) and return results in merge order."""
    specs = config.specs()
    bar = _progress(len(specs), progress)
    results: list[RunResult] = []
    try:
        if config.jobs == 1:
            for spec in specs:
                results.append(simulate_run(spec))
                bar.update(1)
        else:
            ctx = multiprocessing.get_context("spawn")
            chunk = max(1, min(8, len(specs) // (8 * config.jobs)))
            with ctx.Pool(config.jobs, initializer=_worker_init) as pool:
                for res in pool.imap(simulate_run, specs, chunksize=chunk):
                    results.append(res)
                    bar.update(1)
    finally:
        bar.close()
    return results


def _progress(total: int, enabled: bool):
    from tqdm import tqdm
    return tqdm(total=total, unit="run", desc="compare", disable=not enabled, leave=False, dynamic_ncols=True)


# ----------------------------------------------------------------------------------------------
# CSV
# ----------------------------------------------------------------------------------------------

def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return f"{v:.10g}"
    return str(v)


def csv_text(results: list[RunResult]) -> str:
    """runs.csv content: header + one row per (strategy, run, step); deterministic."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for res in results:
        for row in res.rows:
            w.writerow([_fmt(v) for v in row])
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------

def checkpoints(steps: int) -> tuple[int, int, int]:
    """Report steps: (steps/3, 2 steps/3, steps) rounded; (40, 80, 120) for 120 steps."""
    return (max(1, round(steps / 3)), max(1, round(2 * steps / 3)), steps)


def bootstrap_ci(values: np.ndarray, stat, rng: np.random.Generator, n: int = BOOTSTRAP) -> tuple[float, float]:
    """Percentile bootstrap 95 % CI of ``stat(values, axis=1)`` over resampled runs."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return (math.nan, math.nan)
    idx = rng.integers(0, x.size, size=(n, x.size))
    s = stat(x[idx], axis=1)
    return (float(np.percentile(s, 2.5)), float(np.percentile(s, 97.5)))


def _p95(x, axis=None):
    return np.percentile(x, 95, axis=axis)


def _finite_mean(x, axis=None):
    x = np.asarray(x, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.nanmean(np.where(np.isfinite(x), x, np.nan), axis=axis)


def _num(v):
    """JSON-safe float: None for nan/inf."""
    v = float(v)
    return round(v, 8) if math.isfinite(v) else None


def arrays(results: list[RunResult], strategies, runs: int, steps: int) -> dict[str, dict[str, np.ndarray]]:
    """strategy -> column -> (runs, steps) array (error, distance, crlb, nees, robot_x, robot_y)."""
    col = {name: COLUMNS.index(name) for name in ("error", "distance", "crlb", "nees", "robot_x", "robot_y", "run", "step")}
    out = {s: {c: np.full((runs, steps), np.nan) for c in ("error", "distance", "crlb", "nees", "robot_x", "robot_y")}
           for s in strategies}
    for res in results:
        a = out[res.spec.strategy]
        for row in res.rows:
            i, k = row[col["run"]], row[col["step"]] - 1
            for c in a:
                a[c][i, k] = row[col[c]]
    return out


def summarise(config: CompareConfig, results: list[RunResult], wall_seconds: float) -> dict:
    """The summary dict written to summary.json (see module docstring for the keys)."""
    scn = config.scenario
    initial_range = float(np.hypot(*(scn.source_array - scn.start_array)))
    threshold = 0.5 * initial_range
    cps = checkpoints(config.steps)
    data = arrays(results, config.strategies, config.runs, config.steps)
    seconds = {s: [] for s in config.strategies}
    cpu = {s: [] for s in config.strategies}
    failures = {s: 0 for s in config.strategies}
    crashes = {s: [] for s in config.strategies}
    planner_errors = {s: 0 for s in config.strategies}
    for res in results:
        seconds[res.spec.strategy].append(res.seconds)
        cpu[res.spec.strategy].append(res.cpu_seconds)
        failures[res.spec.strategy] += res.failures
        planner_errors[res.spec.strategy] += res.planner_errors
        if res.crash:
            crashes[res.spec.strategy].append(f"run {res.spec.run}, {res.crash}")
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0xB007]))
    per = {}
    for s in config.strategies:
        d = data[s]
        err = d["error"]
        entry = {"family": family(s), "median_error": {}, "median_error_ci": {}, "mean_error": {},
                 "mean_error_ci": {}, "p95_error": {}, "p95_error_ci": {}, "missing_estimates": {}}
        for cp in cps:
            e = err[:, cp - 1]
            missing = ~np.isfinite(e)
            e_worst = np.where(missing, np.inf, e)          # no estimate ranks as the worst error
            e_fin = e[~missing]
            key = str(cp)
            entry["median_error"][key] = _num(np.median(e_worst))
            entry["median_error_ci"][key] = [_num(v) for v in bootstrap_ci(e_worst, np.median, rng)]
            entry["mean_error"][key] = _num(np.mean(e_fin)) if e_fin.size else None
            entry["mean_error_ci"][key] = [_num(v) for v in bootstrap_ci(e_fin, np.mean, rng)]
            entry["p95_error"][key] = _num(np.percentile(e_worst, 95))
            entry["p95_error_ci"][key] = [_num(v) for v in bootstrap_ci(e_worst, _p95, rng)]
            entry["missing_estimates"][key] = int(missing.sum())
        last = err[:, -1]
        fin = np.isfinite(last)
        entry["divergent_runs"] = int(np.sum(~fin | (np.where(fin, last, 0.0) > threshold)))
        dist = d["distance"][:, -1]
        entry["final_distance"] = _num(np.mean(dist))
        entry["final_distance_ci"] = [_num(v) for v in bootstrap_ci(dist, np.mean, rng)]
        entry["final_distance_ratio"] = _num(np.mean(dist) / initial_range)
        crlb = d["crlb"][:, -1]
        ok = fin & np.isfinite(crlb)
        rmse = math.sqrt(float(np.mean(last[ok] ** 2))) if ok.any() else math.nan
        entry["rmse"] = _num(rmse)
        entry["crlb"] = _num(math.sqrt(float(np.mean(crlb[ok] ** 2)))) if ok.any() else None
        entry["crlb_ratio"] = _num(rmse / math.sqrt(float(np.mean(crlb[ok] ** 2)))) if ok.any() else None
        nees = d["nees"][:, -1]
        nf = nees[np.isfinite(nees)]
        entry["nees"] = _num(np.mean(nf)) if nf.size else None
        entry["nees_ci"] = [_num(v) for v in bootstrap_ci(nf, np.mean, rng)]
        entry["nees_inside_95"] = _num(np.mean(nf <= CHI2_2_95)) if nf.size else None
        entry["estimator_failures"] = failures[s]
        entry["estimator_exceptions"] = len(crashes[s])
        entry["estimator_exception_examples"] = crashes[s][:3]
        entry["planner_errors"] = planner_errors[s]
        entry["runtime_per_run_s"] = _num(np.mean(seconds[s]))
        entry["cpu_per_run_s"] = _num(np.mean(cpu[s]))
        per[s] = entry
    summary = {
        "scenario": scn.name, "estimator": config.estimator, "runs": config.runs, "steps": config.steps,
        "seed": config.seed, "jobs": config.jobs, "guard": config.guard, "candidates": config.candidates,
        "checkpoints": [str(c) for c in cps], "initial_range": initial_range, "divergence_threshold": threshold,
        "wall_seconds": round(wall_seconds, 3),
        "cpu_seconds": round(sum(r.cpu_seconds for r in results), 3),
        "machine": f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}",
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
        "strategies": per,
    }
    summary["claims"] = claims(summary)
    return summary


def claims(summary: dict) -> dict:
    """The paper's qualitative claims and the project goal, checked on the summary numbers.

    - circle: identification-d's final distance within 0.8..1.2 x the initial range;
    - spiral: uncertainty-d / posterior-d end below 0.8 x the initial range;
    - paper error claim: uncertainty-d's final median error below identification-d's;
    - goal: the best uncertainty-aware strategy (uncertainty-*, posterior-*, lookahead-*) by final median
      error is >= 30 % below identification-d with zero divergent runs.
    """
    per = summary["strategies"]
    last = summary["checkpoints"][-1]
    out: dict = {}

    def ratio(name):
        return per[name]["final_distance_ratio"] if name in per else None

    if "identification-d" in per:
        r = ratio("identification-d")
        out["identification_d_circles"] = {"final_distance_ratio": r, "holds": r is not None and 0.8 <= r <= 1.2}
    for name in ("uncertainty-d", "posterior-d"):
        if name in per:
            r = ratio(name)
            out[f"{name.replace('-', '_')}_spirals_in"] = {"final_distance_ratio": r, "holds": r is not None and r < 0.8}
    ref = per.get("identification-d", {}).get("median_error", {}).get(last)
    if ref is not None and "uncertainty-d" in per:
        u = per["uncertainty-d"]["median_error"][last]
        out["uncertainty_d_beats_identification_d"] = {"median_error": u, "identification_d": ref,
                                                       "holds": u is not None and u < ref}
    aware = [s for s in per if per[s]["family"] in ("uncertainty", "posterior", "lookahead")
             and per[s]["median_error"][last] is not None]
    if ref is not None and aware:
        best = min(aware, key=lambda s: (per[s]["divergent_runs"], per[s]["median_error"][last]))
        m = per[best]["median_error"][last]
        reduction = 1.0 - m / ref
        out["goal_30_percent"] = {"best": best, "median_error": m, "identification_d": ref,
                                  "reduction": round(reduction, 4), "divergent_runs": per[best]["divergent_runs"],
                                  "holds": reduction >= 0.30 and per[best]["divergent_runs"] == 0}
    return out


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------

def _f(v, nd=4):
    return "–" if v is None else f"{v:.{nd}f}"


def markdown(summary: dict, command: str) -> str:
    """summary.md text."""
    cps = summary["checkpoints"]
    last = cps[-1]
    per = summary["strategies"]
    lines = [f"# Criterion comparison — {summary['scenario']}, {summary['estimator']} estimator", "",
             f"Command: `{command}`", "",
             f"{summary['runs']} runs x {summary['steps']} steps per strategy, seed {summary['seed']}, "
             f"trap guard {'on' if summary['guard'] else 'off'} for the uncertainty/posterior families, "
             f"{summary['candidates']} candidate headings (+ local refinement).", "",
             f"**Measured wall time: {summary['wall_seconds']:.1f} s** with {summary['jobs']} job(s) on "
             f"{summary['machine']} (shared machine, 1-min load average {summary['load_average_1min_at_end']} at the end; "
             f"times are indicative). CPU time of the runs: "
             f"{summary['cpu_seconds']:.1f} s, i.e. {summary['cpu_seconds'] / max(summary['jobs'], 1):.1f} s of wall "
             f"time on {summary['jobs']} free core(s). Issue target for the full default comparison (all "
             f"strategies, 200 runs, 120 steps, graph estimator, 2 cores): <= 600 s.", "",
             f"Errors in m (initial range {summary['initial_range']:.3g} m). Divergent = final error > "
             f"{summary['divergence_threshold']:.3g} m or no estimate. Brackets: bootstrap 95 % CI over runs.", "",
             "| strategy | " + " | ".join(f"median err @{c}" for c in cps) + f" | mean err @{last} | p95 err @{last} "
             "| divergent | final dist | RMSE/√trCRLB | NEES (2 ideal) | s/run |",
             "|---|" + "---|" * (len(cps) + 7)]
    for s, e in per.items():
        med = [f"{_f(e['median_error'][c])} [{_f(e['median_error_ci'][c][0])}, {_f(e['median_error_ci'][c][1])}]"
               for c in cps]
        lines.append(f"| {s} | " + " | ".join(med) + f" | {_f(e['mean_error'][last])} | {_f(e['p95_error'][last])} | "
                     f"{e['divergent_runs']} | {_f(e['final_distance'], 3)} | {_f(e['crlb_ratio'], 2)} | "
                     f"{_f(e['nees'], 2)} | {_f(e['runtime_per_run_s'], 3)} |")
    crashed = [(s, e) for s, e in per.items() if e["estimator_exceptions"]]
    if crashed:
        lines += ["", "**Estimator exceptions** (the run drove on blind after the exception and counts as divergent):", ""]
        for s, e in crashed:
            lines.append(f"- {s}: {e['estimator_exceptions']} run(s), e.g. {e['estimator_exception_examples'][0]}")
    lines += ["", "## The paper's claims, checked", ""]
    c = summary["claims"]

    def verdict(ok):
        return "**holds**" if ok else "**does not hold**"

    if "identification_d_circles" in c:
        x = c["identification_d_circles"]
        lines.append(f"- identification-d circles the source (final distance {_f(x['final_distance_ratio'], 2)} x the "
                     f"initial range; circle = within 0.8–1.2): {verdict(x['holds'])}.")
    for name in ("uncertainty-d", "posterior-d"):
        key = f"{name.replace('-', '_')}_spirals_in"
        if key in c:
            x = c[key]
            lines.append(f"- {name} closes in / spirals toward the source (final distance "
                         f"{_f(x['final_distance_ratio'], 2)} x initial; spiral = below 0.8): {verdict(x['holds'])}.")
    if "uncertainty_d_beats_identification_d" in c:
        x = c["uncertainty_d_beats_identification_d"]
        lines.append(f"- uncertainty-d localises better than identification-d at step {last} (median error "
                     f"{_f(x['median_error'])} vs {_f(x['identification_d'])} m): {verdict(x['holds'])}.")
    if "goal_30_percent" in c:
        x = c["goal_30_percent"]
        lines.append(f"- Project goal (best uncertainty-aware strategy >= 30 % below identification-d at step {last}, "
                     f"zero divergent runs): best is {x['best']} with median error {_f(x['median_error'])} m vs "
                     f"{_f(x['identification_d'])} m, a {100 * x['reduction']:.1f} % reduction, "
                     f"{x['divergent_runs']} divergent run(s): {verdict(x['holds'])}.")
    lines += ["", "NEES is the estimator's normalised estimation error squared against its own source "
              "covariance at the last step (mean over runs; 2 = consistent; 'inside 95 %' in summary.json). "
              "The CRLB is the Gaussian-equivalent bound J = Σ g gᵀ/σ_m² at the true source over the true "
              "positions (σ_m = bound/√3); the bearing noise is bounded-uniform, so ratios near or below 1 are "
              "possible.", ""]
    return "\n".join(lines)


def compare(scenario: str | Scenario = "paper-2016", *, runs: int = 200, steps: int | None = None,
            strategies: str | tuple[str, ...] | None = None, estimator: str = "graph", seed: int = 0,
            jobs: int = 1, out: str | Path = "out/compare", guard: bool = True, candidates: int = 360,
            progress: bool = False, figures: bool = True, command: str | None = None) -> CompareResult:
    """Run the comparison and write runs.csv, summary.json, summary.md and the figures to ``out``.

    ``scenario``: preset name, TOML path or Scenario; ``steps``: default the scenario's;
    ``strategies``: "a,b" or a tuple (default all). Bad arguments raise ConfigError.
    """
    scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    names = strategies if isinstance(strategies, tuple) else parse_strategies(strategies)
    config = CompareConfig(scenario=scn, strategies=names, runs=runs, steps=scn.steps if steps is None else steps,
                           estimator=estimator, seed=seed, jobs=jobs, guard=guard, candidates=candidates)
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create output directory {out}: {exc}") from exc
    t0 = time.perf_counter()
    results = run_all(config, progress=progress)
    wall = time.perf_counter() - t0
    csv_path = out / "runs.csv"
    csv_path.write_text(csv_text(results), encoding="utf-8")
    summary = summarise(config, results, wall)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    cmd = command or (f"robustloc compare --scenario {scn.name} --runs {runs} --steps {config.steps} --jobs {jobs} "
                      f"--estimator {estimator} --seed {seed} --out {out}")
    (out / "summary.md").write_text(markdown(summary, cmd), encoding="utf-8")
    figs: tuple[Path, ...] = ()
    if figures:
        from robustloc.sim import plots
        figs = plots.write_figures(out, config, results, summary)
    return CompareResult(out, csv_path, summary, wall, figs)


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------

def register(subparsers) -> None:
    p = subparsers.add_parser("compare", help="Monte Carlo comparison of design criteria (paper Fig. 1)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="paper-2016", help=f"preset ({', '.join(PRESETS)}) or a .toml file")
    p.add_argument("--runs", type=int, default=200, help="Monte Carlo runs per strategy (default 200)")
    p.add_argument("--steps", type=int, default=None, help="steps per run (default: the scenario's, 120)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--out", default="out/compare", help="output directory")
    p.add_argument("--strategies", default=None, help=f"comma-separated subset of: {', '.join(STRATEGIES)}")
    p.add_argument("--estimator", default="graph", help="graph (GTSAM iSAM2, default) or implicit (pseudo-linear)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--candidates", type=int, default=360, help="candidate headings per plan (default 360)")
    p.add_argument("--no-guard", action="store_true", help="turn the trap guard off (shows the greedy trap)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    strategies = parse_strategies(args.strategies)   # unknown name -> ConfigError before any work
    result = compare(args.scenario, runs=args.runs, steps=args.steps, strategies=strategies,
                     estimator=args.estimator, seed=args.seed, jobs=args.jobs, out=args.out,
                     guard=not args.no_guard, candidates=args.candidates,
                     progress=not args.quiet and sys.stderr.isatty(), figures=not args.no_figures,
                     command="robustloc compare " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["compare"] else None)
    if not args.quiet:
        print(f"wrote {result.csv_path.parent} in {result.wall_seconds:.1f} s")
        c = result.summary["claims"].get("goal_30_percent")
        if c:
            print(f"best uncertainty-aware: {c['best']} median error {c['median_error']} m vs identification-d "
                  f"{c['identification_d']} m ({100 * c['reduction']:.1f} % lower), {c['divergent_runs']} divergent")
    return 0


__all__ = ["CompareConfig", "CompareResult", "compare", "register", "run", "checkpoints", "bootstrap_ci",
           "csv_text", "summarise"]
