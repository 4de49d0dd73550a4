"""Statistics and summary files of the criterion comparison (paper §3.3, Fig. 1).

From the per-run results of :mod:`robustloc.sim.compare_run` (errors and distances in m,
headings in rad):

- :func:`summarise` -> the ``summary.json`` dict: per strategy, median / mean /
  95th-percentile error at three checkpoints (steps/3, 2 steps/3, steps: 40, 80, 120 by
  default) with 95 % confidence intervals (a median's and a 95th percentile's the
  order-statistic one, :func:`robustloc.sim.stats.quantile_ci`, null ends where the runs cannot
  bound it, a 95th percentile's upper end below 72 runs; a mean's, the final distance's and
  NEES's the studentized bootstrap, :func:`robustloc.sim.stats.mean_ci`), ``divergent_runs`` (final error > 0.5 x
  the larger of the initial range and the step, i.e. 0.5 m in paper-2016, or no estimate:
  :func:`divergence_threshold`), ``planned_runs`` (runs with at least one heading the rule's
  criterion chose, mode "plan"; 0: a fallback chose every heading), mean final distance to the
  source (a fleet's: each run's mean over its vehicles; its initial range is their mean), ``crlb_ratio`` = RMSE / sqrt(mean tr CRLB) at the last step with the
  known-position CRLB (runs.csv's ``crlb``) over the runs whose source is observable at the
  last step only (``observable_runs``; ``crlb_runs`` / ``graph_bound_runs``: those with the
  bound too, the count each ratio used), ``graph_bound_ratio`` the same with the CRLB of
  uncertain positions (:func:`robustloc.sim.compare_run.graph_bound`, the run's graph at the
  truth: the matching bound where odometry matters; under the scenario's own noise,
  :func:`robustloc.sim.compare_run.true_noise_bound`, when that is below the estimator's
  floors: ``model_floors`` lists them, and ``model_bound`` / ``model_bound_ratio`` are then
  the floored model's graph at truth; ``crlb_kind``: "bound" only for Gaussian bearing noise,
  else "gaussian-equivalent", :func:`bound_kind`), NEES of the estimator
  against its own covariance and its chi-square test over runs (``nees_test``:
  :func:`robustloc.sim.stats.nees_test`), the mean over runs of the bearings' final variance
  factor (``bearing_residual_ms``, the check without the truth the service's health makes:
  ``EstimatorBase.variance_test``, about 1 when the bearings' std is the told one; over the
  ``bearing_residual_runs`` runs that have one), runtime per run, steps to reach 5 % and 2 % of the initial
  range; ``paired``: per checkpoint, the statistics of the per-run error against the
  baseline's in the same run (:func:`robustloc.sim.stats.paired_comparison`: median ratio,
  median difference with their order-statistic CIs, win rate with its exact CI, Wilcoxon signed-rank p, its Holm
  adjustment over the strategies, and the verdict); and the paper's qualitative claims
  checked on those numbers (:func:`claims`), each only where the run can refute it (enough
  runs for a test at 5 % after Holm's adjustment, a path long enough to tell a circle from a
  straight line), else "not testable" with the reason;
- :func:`markdown` -> ``summary.md``.

Figures: :mod:`robustloc.sim.plots`. Bootstrap draws (taken for every interval, the
order-statistic ones too, so each interval's draws stay where they were) come from a generator seeded by the
comparison's seed, so the same results give the same summary.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import shlex

import numpy as np

from robustloc.graphs.planner import kernel_loaded
from robustloc.graphs.records import model_floors
from robustloc.graphs.variance import chi2_quantile
from robustloc.sim.compare_run import COLUMNS, PATH_COLUMNS, RunResult
from robustloc.sim.stats import (MIN_CI_RUNS, holm, mean_ci, min_runs_for_significance,
                                 nees_test, median_ci, min_runs_for_quantile_ends, paired_comparison, quantile_ci, steps_to_accuracy,
                                 verdict, worst_case_percentile)
from robustloc.sim.scenarios import scenario_toml
from robustloc.sim.strategies import family

CHI2_2_95 = chi2_quantile(0.95, 2)   # 95 % quantile of chi^2 with 2 dof, 5.99
#: significance level of every paired verdict (after Holm's adjustment over the strategies)
ALPHA = 0.05
#: accuracy levels of "steps to reach", as fractions of the initial range
ACCURACY_LEVELS = (0.05, 0.02)
#: a run is divergent when its final error exceeds this fraction of the problem's length scale
#: (:func:`divergence_threshold`): the paper's 0.5 x the initial range
DIVERGENCE_FRACTION = 0.5
#: the uncertainty-aware families (the paper's proposal and its extensions)
AWARE_FAMILIES = ("uncertainty", "posterior", "lookahead", "expected", "adaptive", "paper")
#: rules checked for the paper's spiral (Fig. 1a) and for its error claim (Fig. 1b)
SPIRAL_RULES = ("uncertainty-d", "posterior-d", "paper-uncertainty-d")
ERROR_CLAIM_RULES = ("uncertainty-d", "paper-uncertainty-d")


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------

def length_scale(initial_range: float, step: float) -> float:
    """m: the problem's length scale, the larger of the initial range and the step (m both):
    the initial range where the source is a step or more away (paper-2016: 1 m); with it
    nearer (:func:`within_a_step`), the robot's first step takes it about a step from the
    source, so the bearings are taken from a step's distance and their errors place the
    source to a fraction of a step, not of the start range. What divergence is judged
    against and summary.md's lengths are printed to."""
    return max(initial_range, step)


def within_a_step(initial_range: float, step: float) -> bool:
    """The source starts within a step of the start: the step, not the initial range, sets
    the scale of the errors (:func:`length_scale`), and the accuracy levels, fractions of the
    initial range, are not applicable."""
    return step > initial_range


def divergence_threshold(initial_range: float, step: float) -> float:
    """m: the final error above which a run is divergent, DIVERGENCE_FRACTION x
    :func:`length_scale`: the paper's 0.5 x the initial range where the source is a step or
    more away (paper-2016: 0.5 m), half a step where it is nearer (near-1um: 0.5 x 1 um would
    call every run divergent that ends 0.2 mm off)."""
    return DIVERGENCE_FRACTION * length_scale(initial_range, step)


def rerun_command(summary: dict, scenario_file: str = "FILE.toml") -> str:
    """The command that runs the comparison of ``summary`` again on its ``scenario_keys``
    written as ``scenario_file``: every setting that shapes runs.csv from summary.json, so it
    holds for a grid's scenario (whose own command names the grid) or a seed of ``--seeds``."""
    words = ["robustloc", "compare", "--scenario", scenario_file, "--runs", str(summary["runs"]),
             "--steps", str(summary["steps"]), "--strategies", ",".join(summary["strategies"]),
             "--estimator", summary["estimator"], "--seed", str(summary["seed"]),
             "--candidates", str(summary["candidates"])]
    words += [] if summary["guard"] else ["--no-guard"]
    words += ["--baseline", summary["baseline"]] if summary.get("baseline") else []
    scale = summary.get("covariance_scale", "model")
    words += [] if scale == "model" else ["--covariance-scale", scale]
    return shlex.join(words)


def gate_restart_text(counts: dict[str, tuple[int, int, int]]) -> str | None:
    """The restarts of the estimator because its gate refused most new bearings
    (:attr:`RunResult.gate_restarts`) of one scenario's strategies, said once: ``counts`` maps
    each strategy (in merge order) to (restarts, runs with one, runs); strategies with the
    same counts are named together, the counts of each kept. None when no run restarted.
    "the gate refused most new bearings and the estimate restarted from its records, in 2 of
    3 strategies: straight, circle 6 times in 4 of 4 runs; adaptive-d 7 times in 4 of 4 runs"."""
    groups: dict[tuple[int, int, int], list[str]] = {}
    for strategy, n in counts.items():
        if n[0]:
            groups.setdefault(n, []).append(strategy)
    if not groups:
        return None
    said = "; ".join(f"{', '.join(names)} {n} time{'s' if n > 1 else ''} in {k} of {runs} runs"
                     for (n, k, runs), names in groups.items())
    return (f"the gate refused most new bearings and the estimate restarted from its records, in "
            f"{sum(map(len, groups.values()))} of {len(counts)} strategies: {said}")


def checkpoints(steps: int) -> tuple[int, int, int]:
    """Report steps: (steps/3, 2 steps/3, steps) rounded; (40, 80, 120) for 120 steps."""
    return (max(1, round(steps / 3)), max(1, round(2 * steps / 3)), steps)


#: the fewest runs of which the 95th percentile's CI has an upper end (72 at 95 %)
P95_UPPER_RUNS = min_runs_for_quantile_ends(0.95)[1]


def _p95(x, axis=None):
    return worst_case_percentile(x, 95, axis=0 if axis is None else axis)


def _num(v):
    """JSON-safe float: None for nan/inf."""
    v = float(v)
    return round(v, 8) if math.isfinite(v) else None


#: arrays' per-vehicle columns, (runs, steps, vehicles) each (from RunResult.paths)
PATH_ARRAYS = ("robot_x", "robot_y", "distance")


def arrays(results: list[RunResult], strategies, runs: int, steps: int) -> dict[str, dict[str, np.ndarray]]:
    """strategy -> column -> array: (runs, steps) for the run's columns (error, observable,
    crlb, nees, info_bound: one value per round, whatever the fleet) and (runs, steps, vehicles) for
    :data:`PATH_ARRAYS` (every vehicle's position and range to the source)."""
    cols = ("error", "observable", "crlb", "nees", "info_bound")
    col = {name: COLUMNS.index(name) for name in cols + ("run", "step")}
    pcol = {name: PATH_COLUMNS.index(name) for name in PATH_ARRAYS + ("run", "step", "vehicle")}
    n = max((res.spec.scenario.n_vehicles for res in results), default=1)
    out = {s: {c: np.full((runs, steps), np.nan) for c in cols} | {c: np.full((runs, steps, n), np.nan)
                                                                     for c in PATH_ARRAYS} for s in strategies}
    for res in results:
        a = out[res.spec.strategy]
        for row in res.rows:
            i, k = row[col["run"]], row[col["step"]] - 1
            for c in cols:
                a[c][i, k] = row[col[c]]
        for row in res.paths:
            i, k, v = row[pcol["run"]], row[pcol["step"]] - 1, row[pcol["vehicle"]] - 1
            for c in PATH_ARRAYS:
                a[c][i, k, v] = row[pcol[c]]
    return out


def summarise(config, results: list[RunResult], wall_seconds: float) -> dict:
    """The summary dict written to summary.json (see the module docstring for the keys).

    ``config``: the comparison's :class:`~robustloc.sim.compare.CompareConfig` (scenario,
    strategies, runs, steps, estimator, seed, jobs, guard, candidates are read).
    """
    scn = config.scenario
    initial_range = scn.initial_range   # the vehicles' mean
    threshold = divergence_threshold(initial_range, scn.step)
    near = within_a_step(initial_range, scn.step)   # the accuracy levels are not applicable
    cps = checkpoints(config.steps)
    data = arrays(results, config.strategies, config.runs, config.steps)
    seconds = {s: [] for s in config.strategies}
    cpu = {s: [] for s in config.strategies}
    failures = {s: 0 for s in config.strategies}
    crashes = {s: [] for s in config.strategies}
    gate_restarts = {s: [] for s in config.strategies}
    planner_errors = {s: 0 for s in config.strategies}
    planned_runs = {s: 0 for s in config.strategies}      # runs with a heading its criterion chose
    mode_col = COLUMNS.index("mode")
    graph_bounds = {s: np.full(config.runs, np.nan) for s in config.strategies}
    model_bounds = {s: np.full(config.runs, np.nan) for s in config.strategies}
    residuals = {s: np.full(config.runs, np.nan) for s in config.strategies}
    floors = model_floors(scn.bearing_std, scn.motion_noise, scn.step)
    for res in results:
        graph_bounds[res.spec.strategy][res.spec.run] = res.graph_bound
        model_bounds[res.spec.strategy][res.spec.run] = res.model_bound
        residuals[res.spec.strategy][res.spec.run] = res.residual_ms
        seconds[res.spec.strategy].append(res.seconds)
        cpu[res.spec.strategy].append(res.cpu_seconds)
        failures[res.spec.strategy] += res.failures
        planner_errors[res.spec.strategy] += res.planner_errors
        planned_runs[res.spec.strategy] += any(row[mode_col] == "plan" for row in res.rows)
        gate_restarts[res.spec.strategy].append(res.gate_restarts)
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
            entry["median_error_ci"][key] = [_num(v) for v in median_ci(e_worst, rng)]
            entry["mean_error"][key] = _num(np.mean(e_fin)) if e_fin.size else None
            entry["mean_error_ci"][key] = [_num(v) for v in mean_ci(e_fin, rng, floor=0.0)]
            entry["p95_error"][key] = _num(_p95(e_worst))
            entry["p95_error_ci"][key] = [_num(v) for v in quantile_ci(e_worst, 0.95, rng)]
            entry["missing_estimates"][key] = int(missing.sum())
        last = err[:, -1]
        fin = np.isfinite(last)
        entry["divergent_runs"] = int(np.sum(~fin | (np.where(fin, last, 0.0) > threshold)))
        dist = d["distance"][:, -1, :].mean(axis=1)     # per run, the fleet's mean range
        entry["final_distance"] = _num(np.mean(dist))
        entry["final_distance_ci"] = [_num(v) for v in mean_ci(dist, rng, floor=0.0)]
        entry["final_distance_ratio"] = _num(np.mean(dist) / initial_range)
        # RMSE against a bound only over the runs observable at the last step: before that the
        # estimate is a placeholder, not an estimator's output the bound could be about
        observed = fin & (d["observable"][:, -1] == 1)
        entry["observable_runs"] = int(observed.sum())
        bounds = {"crlb": d["crlb"][:, -1], "graph_bound": graph_bounds[s]} | ({"model_bound": model_bounds[s]}
                                                                               if floors else {})
        for key, bound in bounds.items():
            ok = observed & np.isfinite(bound)
            rms_bound = math.sqrt(float(np.mean(bound[ok] ** 2))) if ok.any() else math.nan
            rmse = math.sqrt(float(np.mean(last[ok] ** 2))) if ok.any() else math.nan
            if key == "crlb":
                entry["rmse"] = _num(rmse)
            entry[key] = _num(rms_bound) if ok.any() else None
            entry[key + "_ratio"] = _num(rmse / rms_bound) if ok.any() else None
            entry[key + "_runs"] = int(ok.sum())
        nees = d["nees"][:, -1]
        nf = nees[np.isfinite(nees)]
        entry["nees"] = _num(np.mean(nf)) if nf.size else None
        entry["nees_ci"] = [_num(v) for v in mean_ci(nf, rng, floor=0.0)]
        entry["nees_inside_95"] = _num(np.mean(nf <= CHI2_2_95)) if nf.size else None
        test = nees_test(nees, alpha=ALPHA)
        entry["nees_test"] = {"n": test["n"], "missing": test["missing"], "band": [_num(v) for v in test["band"]],
                              "p_over": _num(test["p_over"]), "p_under": _num(test["p_under"]), "p": _num(test["p"]),
                              "verdict": test["verdict"]}
        rf = residuals[s][np.isfinite(residuals[s])]     # the truth-free check of the bearing noise model
        entry["bearing_residual_ms"] = _num(np.mean(rf)) if rf.size else None
        entry["bearing_residual_ms_ci"] = [_num(v) for v in mean_ci(rf, rng, floor=0.0)]
        entry["bearing_residual_runs"] = int(rf.size)
        entry["estimator_failures"] = failures[s]
        entry["estimator_exceptions"] = len(crashes[s])
        entry["estimator_exception_examples"] = crashes[s][:3]
        entry["planner_errors"] = planner_errors[s]
        entry["planned_runs"] = planned_runs[s]
        entry["gate_restarts"] = sum(gate_restarts[s])
        entry["gate_restart_runs"] = sum(1 for n in gate_restarts[s] if n)
        entry["runtime_per_run_s"] = _num(np.mean(seconds[s]))
        entry["cpu_per_run_s"] = _num(np.mean(cpu[s]))
        entry["steps_to_accuracy"] = {}
        for frac in ACCURACY_LEVELS:
            reach = steps_to_accuracy(err, frac * initial_range)
            ci = _steps_ci(reach, rng)     # its draws taken either way, so later intervals keep theirs
            entry["steps_to_accuracy"][str(frac)] = {"level": _num(frac * initial_range)} | (
                {"applicable": True, "median": _num(np.median(reach)), "ci": ci,
                 "reached": _num(np.mean(np.isfinite(reach)))} if not near else
                {"applicable": False, "median": None, "ci": None, "reached": None})
        per[s] = entry
    baseline = getattr(config, "baseline", REFERENCE)
    baseline = baseline if baseline in data else None       # the one actually paired against, or none
    for s, block in paired_block(data, config.strategies, baseline, cps, rng).items():
        per[s]["paired"] = block
    summary = {
        "scenario": scn.name, "vehicles": scn.n_vehicles, "estimator": config.estimator, "runs": config.runs, "steps": config.steps,
        "seed": config.seed, "jobs": config.jobs, "guard": config.guard, "candidates": config.candidates,
        "covariance_scale": getattr(config, "covariance_scale", "model"),
        "step": scn.step, "path_length": config.steps * scn.step,
        "checkpoints": [str(c) for c in cps], "initial_range": initial_range, "divergence_threshold": threshold,
        "baseline": baseline, "alpha": ALPHA, "accuracy_levels": list(ACCURACY_LEVELS),
        "wall_seconds": round(wall_seconds, 3),
        "cpu_seconds": round(sum(r.cpu_seconds for r in results), 3),
        "machine": f"{platform.machine()} {os.cpu_count()} cpu, python {platform.python_version()}",
        "plan_kernel": kernel_loaded(),
        "model_floors": list(floors),
        "bearing_noise": scn.bearing_noise, "crlb_kind": bound_kind(scn.bearing_noise),
        # every key of the problem run, as a scenario file writes them (sim.scenarios.scenario_toml)
        "scenario_keys": scn.file_keys(config.steps),
        # why this geometry cannot be flown over MAVLink (demo, sim, serve refuse it), or None
        "mavlink_problem": dataclasses.replace(scn, steps=config.steps).mavlink_problem(),
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
        "strategies": per,
    }
    biases = [scn.compass_bias_deg] + [v.compass_bias_deg for v in scn.vehicles]
    if any(biases):          # the unmodelled truth the runs were driven with (deg, vehicle 1 first)
        summary["compass_bias_deg"] = biases
    if scn.model_errors:     # the world's other unmodelled errors (scenario keys; sim.scenarios)
        summary["model_errors"] = scn.model_errors
    if baseline != REFERENCE and REFERENCE in data:
        summary["paired_identification_d"] = paired_block(data, config.strategies, REFERENCE, cps[-1:], rng)
    others = [s for s in config.strategies if family(s) != "oracle"]
    summary["oracles"] = {o: {"info_bound": paired_block(data, others + [o], o, cps[-1:], rng, "info_bound"),
                              "error": paired_block(data, others + [o], o, cps[-1:], rng)}
                          for o in config.strategies if family(o) == "oracle"}
    summary["claims"] = claims(summary)
    return summary


#: the paper's classical design, against which its claims are made
REFERENCE = "identification-d"


def _json_stats(stats: dict) -> dict:
    return {k: ([_num(x) for x in v] if isinstance(v, tuple) else _num(v) if isinstance(v, float) else v)
            for k, v in stats.items()}


def paired_block(data, strategies, baseline: str, cps, rng: np.random.Generator,
                 column: str = "error") -> dict[str, dict[str, dict]]:
    """strategy -> checkpoint -> paired statistics of its per-run ``column`` (the error, or
    another smaller-is-better quantity such as ``info_bound``) against ``baseline``'s
    (:func:`robustloc.sim.stats.paired_comparison`), with ``wilcoxon_p_holm`` (Holm over the
    strategies compared at that checkpoint) and ``verdict`` ("lower" / "higher" / "not
    significant" at :data:`ALPHA`); {} when the baseline was not run."""
    if baseline not in data:
        return {}
    others = [s for s in strategies if s != baseline]
    out: dict[str, dict[str, dict]] = {s: {} for s in others}
    for cp in cps:
        b = data[baseline][column][:, cp - 1]
        raw = {s: paired_comparison(data[s][column][:, cp - 1], b, rng) for s in others}
        for s, p_adj in zip(others, holm([raw[s]["wilcoxon_p"] for s in others])):
            r = raw[s]
            r["wilcoxon_p_holm"] = p_adj
            r["verdict"] = verdict(r["median_ratio_ci"], p_adj, ALPHA)
            out[s][str(cp)] = _json_stats(r)
    return out


def _versus_reference(summary: dict, name: str) -> dict | None:
    """``name``'s paired statistics against identification-d at the last checkpoint, or None."""
    last = summary["checkpoints"][-1]
    if summary.get("baseline") == REFERENCE:
        return summary["strategies"].get(name, {}).get("paired", {}).get(last)
    return summary.get("paired_identification_d", {}).get(name, {}).get(last)


def _judged(supported: bool, refuted: bool, why: str, refuted_why: str | None = None) -> dict:
    """A testable claim's verdict: "holds" only when its test supports it at the stated level,
    "does not hold" only when the data refute it (significant the other way, or the CI excludes
    the claimed region; ``refuted_why``: by what, when not plain from the figures), else "not
    significant" (``why``: what the interval still allows). ``holds``: True / False / None."""
    if supported:
        return {"holds": True, "testable": True, "result": "holds"}
    if refuted:
        return {"holds": False, "testable": True, "result": "does not hold"} | ({"why": refuted_why} if refuted_why else {})
    return {"holds": None, "testable": True, "result": "not significant", "why": why}


#: the band of final distance / initial range that counts as circling, and the end of "closes in"
CIRCLE_BAND = (0.8, 1.2)
SPIRAL_BELOW = 0.8
#: the shortest path, x the initial range, on which the shape claims can be judged: a robot that
#: starts tangent to the circle (as every rule's first heading, perpendicular to the first
#: bearing) and never turns leaves the circle band only after sqrt(1.2^2 - 1) = 0.66 x the
#: initial range; a circle has then turned 38 deg, and a spiral about 18 deg or more off the
#: tangent (range falling by sin of that angle per metre) has reached 0.8 x
MIN_SHAPE_PATH = math.sqrt(CIRCLE_BAND[1] ** 2 - 1.0)


def runs_text(n: int) -> str:
    """A count of runs in prose: "1 run", "2 runs"."""
    return f"{n} run" + ("" if n == 1 else "s")


def too_few_runs(runs: int, comparisons: int, alpha: float, test: str = "signed-rank test") -> str | None:
    """Why a verdict over ``comparisons`` Holm-adjusted signed-rank tests (or another test whose
    smallest two-sided p on n runs is also 2^(1-n), named ``test``) cannot be significant with
    ``runs`` runs (None when it can)."""
    need = min_runs_for_significance(alpha, comparisons)
    if runs >= need:
        return None
    holm_text = f", Holm-adjusted over {comparisons} strategies" if comparisons > 1 else ""
    smallest = "2^(1-n)" if comparisons == 1 else f"{comparisons} x 2^(1-n)"
    return (f"{runs_text(runs)}, fewer than {need}: the fewest at which the exact two-sided {test}"
            f"{holm_text} can reach p < {alpha:g}, its smallest p being {smallest}")


def _shape_untestable(summary: dict) -> str | None:
    """Why the circle / spiral claims cannot be judged on this run (None when they can): fewer
    runs than a test at ALPHA needs (the sign test of "every run on one side" is 2^(1-n)), or a
    path shorter than MIN_SHAPE_PATH x the initial range."""
    why = too_few_runs(summary["runs"], 1, summary["alpha"], "sign test (every run on one side)")
    if why is not None:
        return why
    length = summary["path_length"] / summary["initial_range"]
    if length < MIN_SHAPE_PATH:
        return (f"the path ({summary['steps']} steps x {summary['step']:g} m) is {length:.2g} x the initial range, "
                f"shorter than {MIN_SHAPE_PATH:.2f} x: a straight line from the same tangent start would also end "
                f"within {CIRCLE_BAND[0]}–{CIRCLE_BAND[1]} x, and a circle would have turned less than "
                f"{math.degrees(MIN_SHAPE_PATH):.0f}°")
    return None


def _untestable(why: str, **numbers) -> dict:
    return numbers | {"holds": None, "testable": False, "why": why, "result": "not testable"}


def reference_comparisons(summary: dict) -> int:
    """How many strategies the paired tests against identification-d are Holm-adjusted over."""
    if summary.get("baseline") == REFERENCE:
        return sum(1 for e in summary["strategies"].values() if e.get("paired"))
    return len(summary.get("paired_identification_d", {}))


#: each claim's test, as summary.json's ``test`` and summary.md print it
CLAIM_TESTS = {
    "circle": ("95 % studentized bootstrap CI of the mean final distance / initial range: holds when inside 0.8–1.2, "
               "does not hold when wholly outside"),
    "spiral": "95 % studentized bootstrap CI of the mean final distance / initial range: holds when below 0.8, does not hold "
              "when at or above 0.8",
    "error": ("paired median per-run error ratio: holds when its 95 % order-statistic CI is below 1 and the "
              f"Holm-adjusted Wilcoxon signed-rank p < {ALPHA:g}, does not hold when above 1 with that p"),
    "30": ("each uncertainty-aware rule's paired median per-run error ratio: a rule passes when its Holm-adjusted "
           f"Wilcoxon p < {ALPHA:g} with the 95 % order-statistic CI at or below 0.70 and no divergent run, and is refuted "
           "by a divergent run or a CI wholly above 0.70; the claim holds when any rule passes (Holm's adjustment is "
           "over every strategy compared), does not hold when every rule is refuted, else is not significant"),
}


#: the "30 % lower" claim's bound on the paired median error ratio to identification-d
THIRTY_PERCENT = 0.70


#: a rule's part of the "30 % lower" claim when no run of it ever planned on its criterion
NEVER_PLANNED = "it never planned on its criterion: a fallback chose every heading of every run"


def _thirty_percent_rule(p: dict, divergent: int, alpha: float, runs: int, can_pass: bool = True,
                         planned_runs: int | None = None) -> dict:
    """One uncertainty-aware rule's part of the "30 % lower" claim, from its paired statistics
    against identification-d at the last checkpoint (``p``) and its divergent runs: ``result``
    "passes" (verdict lower, i.e. Holm-adjusted Wilcoxon p < ``alpha`` with the CI below 1,
    the CI's upper end at or below 0.70 and no divergent run), "refuted" (a divergent run, or
    the CI wholly above 0.70) or "undecided", with ``why`` unless it passes.

    What ``runs`` runs can conclude: a divergent run is observed, so it refutes the rule
    whatever the number of runs; the CI wholly above 0.70 refutes it from
    :func:`~robustloc.sim.stats.min_runs_for_significance` (``alpha``) runs (6 at 5 %: with
    fewer no interval of a median has 95 % coverage, the range of n runs covering it with
    probability 1 - 2^(1-n)); passing needs the Holm-adjusted test (``can_pass`` False: too
    few runs for it), and a rule that cannot pass and is not refuted is "not testable" (its
    numbers only). A rule none of whose runs ever planned on its criterion (``planned_runs``
    0: every heading a fallback's, as where the source never enters) says nothing about its
    criterion, divergent runs or not: "not testable" with :data:`NEVER_PLANNED`."""
    lo, hi = p["median_ratio_ci"]
    known = lo is not None and hi is not None
    x = {"median_ratio": p["median_ratio"], "median_ratio_ci": p["median_ratio_ci"],
         "wilcoxon_p_holm": p["wilcoxon_p_holm"], "divergent_runs": divergent}
    if planned_runs == 0:
        return x | {"result": "not testable", "why": NEVER_PLANNED}
    if divergent:
        return x | {"result": "refuted", "why": f"{divergent} divergent run(s)"}
    if known and lo > THIRTY_PERCENT and runs >= min_runs_for_significance(alpha):
        return x | {"result": "refuted", "why": f"the CI [{_f(lo, 3)}, {_f(hi, 3)}] is wholly above 0.70"}
    if not can_pass:
        return x | {"result": "not testable"}
    if p["verdict"] == "lower" and known and hi <= THIRTY_PERCENT:
        return x | {"result": "passes"}
    if not known or hi > THIRTY_PERCENT:
        return x | {"result": "undecided", "why": f"the CI [{_f(lo, 3)}, {_f(hi, 3)}] reaches both sides of 0.70"}
    return x | {"result": "undecided", "why": (f"the CI is at or below 0.70 but p (Holm) {_p(p['wilcoxon_p_holm'])} "
                                               f"is not below {alpha:g}")}


def _band_why(lo, hi, band_text: str) -> str:
    return f"the 95 % CI [{_f(lo, 3)}, {_f(hi, 3)}] reaches both {band_text}"


def claims(summary: dict) -> dict:
    """The paper's qualitative claims (§3.3, Fig. 1), checked on the summary numbers.

    Each claim has ``result`` "holds", "does not hold", "not significant" or "not testable"
    (with ``why``), ``holds`` (True / False, None when undecided or not testable) and ``test``
    (its test, :data:`CLAIM_TESTS`). "holds" only when the test supports the claim at 5 %;
    "does not hold" only when the data refute it; otherwise "not significant". A claim is
    judged only when the run could refute it:

    - circle: identification-d's mean final distance / initial range, by its 95 % studentized bootstrap CI:
      inside 0.8..1.2 holds, wholly outside does not hold;
    - spiral: uncertainty-d / posterior-d / paper-uncertainty-d's CI wholly below 0.8 holds,
      wholly at or above it does not hold; both shape claims need at least
      :func:`~robustloc.sim.stats.min_runs_for_significance` runs (6 at 5 %) and a path of at
      least :data:`MIN_SHAPE_PATH` x the initial range;
    - error: uncertainty-d / paper-uncertainty-d localise better than identification-d at the
      last step: the paired verdict "lower" (CI of the median per-run ratio below 1 and
      Holm-adjusted Wilcoxon p < ALPHA) holds, "higher" does not hold;
    - 30 % lower: every uncertainty-aware rule is judged (:func:`_thirty_percent_rule`): it
      passes with a "lower" verdict, the upper end of its ratio CI at or below 0.70 and no
      divergent run, and is refuted by a divergent run (observed, so at any number of runs)
      or a CI whose lower end is above 0.70 (the CI excludes the claimed region; from 6 runs
      at 5 %). The claim holds when any rule passes (``passing`` names them; the p-values are
      Holm-adjusted over every strategy, the 0.70 end of each CI is not: docs/science.md),
      does not hold when every rule is refuted, else is not significant (``why``: each
      undecided rule's reason); ``rules`` has each rule's verdict and ``best`` the rule the
      line shows (the passing one with the smallest ratio, else the undecided one with the
      fewest divergent runs, then the smallest ratio). Both need identification-d run; the
      error claims, and the 30 % claim's "holds", need the runs at which the Holm-adjusted
      exact signed-rank test over those strategies can reach p < ALPHA. With fewer the 30 %
      claim still does not hold when every rule is refuted, and is otherwise not testable
      (``why`` names the rules already refuted).
    """
    per = summary["strategies"]
    initial = summary["initial_range"]
    shape_why = _shape_untestable(summary)

    def ratio_ci(name):
        ci = per[name].get("final_distance_ci") or [None, None]
        return [None if v is None else _num(v / initial) for v in ci]

    out: dict = {}
    if REFERENCE in per:
        lo, hi = ratio_ci(REFERENCE)
        numbers = {"final_distance_ratio": per[REFERENCE]["final_distance_ratio"], "ci_low": lo, "ci_high": hi,
                   "test": CLAIM_TESTS["circle"]}
        if shape_why is not None:
            out["identification_d_circles"] = _untestable(shape_why, **numbers)
        else:
            a, b = CIRCLE_BAND
            known = lo is not None and hi is not None
            out["identification_d_circles"] = numbers | _judged(
                known and a <= lo and hi <= b, known and (hi < a or lo > b),
                _band_why(lo, hi, f"inside and outside {a}–{b}") if known else "no final distance")
    for name in SPIRAL_RULES:
        if name in per:
            lo, hi = ratio_ci(name)
            numbers = {"final_distance_ratio": per[name]["final_distance_ratio"], "ci_low": lo, "ci_high": hi,
                       "test": CLAIM_TESTS["spiral"]}
            key = f"{name.replace('-', '_')}_spirals_in"
            if shape_why is not None:
                out[key] = _untestable(shape_why, **numbers)
                continue
            known = lo is not None and hi is not None
            out[key] = numbers | _judged(known and hi < SPIRAL_BELOW, known and lo >= SPIRAL_BELOW,
                                         _band_why(lo, hi, f"sides of {SPIRAL_BELOW}") if known else "no final distance")
    error_why = (f"{REFERENCE} was not among the strategies" if REFERENCE not in per else
                 too_few_runs(summary["runs"], reference_comparisons(summary), summary["alpha"]))
    for name in ERROR_CLAIM_RULES:
        key = f"{name.replace('-', '_')}_beats_identification_d"
        p = _versus_reference(summary, name)
        numbers = {"test": CLAIM_TESTS["error"]} | ({} if p is None else {
            "median_ratio": p["median_ratio"], "median_ratio_ci": p["median_ratio_ci"],
            "wilcoxon_p_holm": p["wilcoxon_p_holm"], "win_rate": p["win_rate"]})
        if name in per and error_why is not None:
            out[key] = _untestable(error_why, **numbers)
        elif p is not None:
            out[key] = numbers | _judged(p["verdict"] == "lower", p["verdict"] == "higher",
                                         f"neither below nor above 1 at p (Holm) < {summary['alpha']:g}")
    aware = [(s, _versus_reference(summary, s)) for s in per if per[s]["family"] in AWARE_FAMILIES]
    if aware and REFERENCE not in per:
        out["best_30_percent_lower"] = _untestable(error_why, best=None, test=CLAIM_TESTS["30"])
    aware = [(s, p) for s, p in aware if p is not None and p["median_ratio"] is not None]
    if aware:
        out["best_30_percent_lower"] = thirty_percent_claim(
            {s: (p, per[s]["divergent_runs"], per[s].get("planned_runs")) for s, p in aware},
            summary["alpha"], summary["runs"], error_why)
    return out


def thirty_percent_claim(aware: dict, alpha: float, runs: int, untestable: str | None) -> dict:
    """The "30 % lower" claim over the uncertainty-aware rules ``aware`` (name -> (its paired
    statistics against the baseline at the last checkpoint, its divergent runs)), each judged
    by :func:`_thirty_percent_rule`: "holds" when any rule passes, "does not hold" when every
    rule is refuted (a divergent run refutes its rule at any number of runs), else "not
    significant"; ``untestable`` (why ``runs`` runs cannot make a rule pass, or None): then
    "not testable" unless every rule is refuted. The one rule of the comparison's claim
    (:func:`claims`) and the grid's (``sim.grid.grid_claims``)."""
    rules = {s: _thirty_percent_rule(p, divergent, alpha, runs, untestable is None, *planned)
             for s, (p, divergent, *planned) in aware.items()}
    passing = sorted((s for s in rules if rules[s]["result"] == "passes"), key=lambda s: rules[s]["median_ratio"])
    open_ = [s for s in rules if rules[s]["result"] in ("undecided", "not testable")]
    # the rule whose numbers the claim's line shows: the passing one with the smallest ratio, else
    # the undecided (else refuted, or not testable) one with the fewest divergent runs, then the
    # smallest ratio
    shown = passing or open_ or list(rules)
    best = min(shown, key=lambda s: (rules[s]["divergent_runs"], rules[s]["median_ratio"]))
    x = rules[best]
    numbers = {"best": best, "median_ratio": x["median_ratio"], "median_ratio_ci": x["median_ratio_ci"],
               "wilcoxon_p_holm": x["wilcoxon_p_holm"], "divergent_runs": x["divergent_runs"],
               "passing": passing, "rules": rules, "test": CLAIM_TESTS["30"]}
    def reasons(names):
        return "; ".join(f"{s}: {rules[s]['why']}" for s in names)
    if all(r.get("why") == NEVER_PLANNED for r in rules.values()):
        return _untestable("no uncertainty-aware rule planned on its criterion in any run: a fallback chose "
                           "every heading", **numbers)
    refuted = [s for s in rules if rules[s]["result"] == "refuted"]
    refuted_by = None if open_ or passing else f"every uncertainty-aware rule is refuted: {reasons(rules)}"
    if untestable is not None and refuted_by is None:
        # no rule can pass with these runs, and not every rule is refuted (which needs no test)
        return _untestable(
            untestable + (f"; refuted whatever the runs: {reasons(refuted)}; not refuted: {', '.join(open_)}"
                          if refuted else ""), **numbers)
    why = f"no uncertainty-aware rule passes, and {reasons(open_)}" if open_ else ""
    return numbers | _judged(bool(passing), refuted_by is not None, why, refuted_by)


# ----------------------------------------------------------------------------------------------
# summary.md
# ----------------------------------------------------------------------------------------------

def _f(v, nd=4):
    return "–" if v is None else f"{v:.{nd}f}"


def _g3(v: float) -> str:
    """A length (m) of summary.md's prose to three significant digits, without an exponent
    from 1000 m up (1700 m, not 1.7e+03 m)."""
    text = f"{v:.3g}"
    return f"{v:.0f}" if "e+" in text else text


def _ci(v, ci, nd=4):
    """A value and its CI: [–, –] when there is none (both ends null), and an end the runs
    cannot bound (null beside a finite end in summary.json: an infinite end, a 95th
    percentile's upper one from fewer than 72 runs, or runs without an estimate) as ∞ / −∞."""
    lo, hi = ci
    if (lo is None) != (hi is None):
        return f"{_f(v, nd)} [{'−∞' if lo is None else _f(lo, nd)}, {'∞' if hi is None else _f(hi, nd)}]"
    return f"{_f(v, nd)} [{_f(lo, nd)}, {_f(hi, nd)}]"


def metre_decimals(scale: float) -> int:
    """Decimals of a distance (m) in a geometry of ``scale`` m (:func:`length_scale`): 4 from
    0.1 m to 10 m, one more per decade below, so an error of a tenth of the scale keeps three
    significant digits (a source 1 mm away printed its errors as 0.0002 [0.0000, 0.0004]), and
    one fewer per decade above, none from 10 km, so it keeps four (a 1.7 km range printed its
    errors as 1234.5678 m: 123.4 m now, 1234.6 m at worst)."""
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        return 4
    decade = math.floor(math.log10(scale))
    return 3 - decade if decade < -1 else max(0, 4 - max(decade, 0))


#: the most decimals a table of errors prints (0.1 nm)
MAX_METRE_DECIMALS = 10


def error_decimals(values, scale: float) -> int:
    """Decimals of one cell of summary.md's lengths (m; a value and its CI, or one value):
    :func:`metre_decimals` of ``scale`` (:func:`length_scale`), or more where the cell's
    smallest non-zero value needs them for three significant digits (at most
    :data:`MAX_METRE_DECIMALS`). Per cell, not per table: paper-2016's adaptive-d ends near
    0.6 mm, which the range's 4 decimals printed as 0.0006 [0.0006, 0.0007], and its 6
    decimals given to every cell printed identification-d's 0.0960 [0.0447, 0.1301] as
    0.096007 [0.044662, 0.130076], digits far inside its CI."""
    nd = metre_decimals(scale)
    mags = [abs(v) for v in values if v is not None and math.isfinite(v) and v != 0]
    if mags:
        nd = max(nd, 2 - math.floor(math.log10(min(mags))))
    return min(nd, MAX_METRE_DECIMALS)


def _metres(v, ci=None, scale: float = 1.0) -> str:
    """summary.md's cell of an error (m) ``v`` [with its ``ci``], to :func:`error_decimals`."""
    if ci is None:
        return _f(v, error_decimals([v], scale))
    return _ci(v, ci, error_decimals([v, *ci], scale))


def _p(v):
    return "–" if v is None else (f"{v:.2g}" if v >= 1e-4 else "< 1e-4")


def _nees_cell(t) -> str:
    """summary.md cell of the chi-square NEES test: verdict, two-sided p, runs with a covariance."""
    if not t or not t["n"]:
        return "–"
    word = t["verdict"] if t["verdict"] == "consistent" else f"**{t['verdict']}**"
    return f"{word} (p {_p(t['p'])}, n {t['n']})"


def _steps(v, steps):
    return f"> {steps}" if v is None else f"{v:.0f}"


def _steps_ci(reach, rng) -> list | None:
    """summary.json's CI of the median steps to reach a level: null ends where not reached
    (inf), the whole CI null with too few runs for one (stats.median_ci)."""
    ci = median_ci(reach, rng)
    return None if np.size(reach) < MIN_CI_RUNS else [_num(v) for v in ci]


def _steps_cell(entry: dict, steps: int) -> str:
    """summary.md's cell of steps to reach a level: the median [CI] ("> steps": not reached;
    "n/a": the level is not applicable, :func:`within_a_step`)."""
    if entry.get("applicable") is False:
        return "n/a"
    median = _steps(entry["median"], steps)
    if entry["ci"] is None:
        return f"{median} [–, –]"
    return f"{median} [{_steps(entry['ci'][0], steps)}, {_steps(entry['ci'][1], steps)}]"


def _fleet_text(vehicles: int) -> str:
    """summary.md's opening words on the fleet."""
    if vehicles == 1:
        return "One vehicle. "
    return (f"{vehicles} vehicles in lockstep rounds: in each step every vehicle plans in turn (vehicle 1 first), "
            "seeing the targets of those before it, then all move and take a bearing, and the estimator makes one "
            "update; the error is the fleet's source estimate, the distance the mean over the vehicles (each "
            "vehicle's path in paths.csv; initial range: the vehicles' mean). ")


def _compass_text(biases) -> str:
    """summary.md's words on an unmodelled compass bias ("" without one)."""
    if not biases:
        return ""
    each = ", ".join(f"{b:g}°" for b in biases)
    whose = "vehicle 1" if len(biases) == 1 else f"vehicles 1..{len(biases)}"
    return (f"Unmodelled compass bias ({whose}): {each}, the same in every run and never told to the estimator "
            "(docs/science.md, an unmodelled compass bias). ")


def _model_errors_text(errors) -> str:
    """summary.md's words on the scenario's other unmodelled errors ("" without any)."""
    if not errors:
        return ""
    each = ", ".join(f"{k} = {v:g}" for k, v in errors.items())
    return (f"Unmodelled errors of the world: {each}, never told to the estimator (docs/science.md, when the "
            "model is wrong); read NEES and its test as the check of the model. ")


def _residual_cell(e: dict, runs: int) -> str:
    """The bearing residual's mean, with how many runs had one when not all did."""
    used = e.get("bearing_residual_runs")
    cell = _f(e.get("bearing_residual_ms"), 2)
    return cell + ("" if used is None or used in (0, runs) else f" *({used} of {runs})*")


def _no_verdict_possible(runs: int, comparisons: int, alpha: float) -> list[str]:
    """summary.md's warning (lines) that no paired verdict can be significant with ``runs``
    runs and Holm over ``comparisons`` strategies; [] when one can."""
    why = too_few_runs(runs, comparisons, alpha)
    return [] if why is None else [f"**No verdict below can be significant**: {why}.", ""]


def bound_kind(bearing_noise: str | None) -> str:
    """What the Cramér–Rao columns are under the scenario's bearing noise: "bound" for Gaussian
    bearing errors (J = Σ g gᵀ/σ_m² is their Fisher information; uniform outliers on top only
    lose information, so it stays a bound), else "gaussian-equivalent": the information of a
    Gaussian of the same std, which bounds nothing (a bounded-uniform error's Fisher information
    is not finite, a Student-t's with ν dof is (ν+1)ν/((ν+3)(ν-2)) times the Gaussian's)."""
    return "bound" if bearing_noise == "gaussian" else "gaussian-equivalent"


def bounds_text(bearing_noise: str | None) -> str:
    """summary.md's opening of the sentence on the two Cramér–Rao bounds (:func:`bound_kind`)."""
    if bound_kind(bearing_noise) == "bound":
        return "Two Cramér–Rao bounds (the bearing errors are Gaussian, σ_m = bound/√3 their std)"
    kind, why = {"uniform": ("bounded-uniform", "a bounded-uniform error has no finite Fisher information"),
                 "student-t": ("Student-t", "a Student-t error with ν dof carries (ν+1)ν/((ν+3)(ν−2)) times the "
                                            "information of a Gaussian of its std")}.get(
        bearing_noise, ("not Gaussian", "the truth's information is not the Gaussian's"))
    return (f"Two Cramér–Rao bounds, both **Gaussian-equivalent, not bounds**: the bearing errors are {kind}, and "
            f"J is the information of Gaussian errors of the same std σ_m = bound/√3 ({why}), so RMSE/√tr below 1 "
            "is possible and does not mean the estimator beats a bound")


def _bound_cell(e: dict, key: str, runs: int) -> str:
    """summary.md's RMSE/√tr cell of bound ``key`` ("crlb", "graph_bound"): the ratio, and how
    many runs it is over when not all (observable at the last step, with a bound)."""
    ratio = e.get(f"{key}_ratio")
    used = e.get(f"{key}_runs")
    return _f(ratio, 2) + ("" if used is None or used == runs else f" *({used} of {runs})*")


def _claim_word(x: dict) -> str:
    """A claim's verdict in summary.md: the result in bold, why, its test."""
    return (f"**{x['result']}**" + (f" ({x['why']})" if x.get("why") else "")
            + (f". Test: {x['test']}" if x.get("test") else ""))


def markdown(summary: dict, command: str) -> str:
    """summary.md text."""
    cps = summary["checkpoints"]
    last = cps[-1]
    per = summary["strategies"]
    steps = summary["steps"]
    baseline = summary.get("baseline")
    bound_tag = "" if summary.get("crlb_kind") == "bound" else " (Gaussian-equivalent, not a bound)"
    lines = [f"# Criterion comparison — {summary['scenario']}, {summary['estimator']} estimator", "",
             f"Command: `{command}`", "",
             (f"{_fleet_text(summary.get('vehicles', 1))}{_compass_text(summary.get('compass_bias_deg'))}"
              f"{_model_errors_text(summary.get('model_errors'))}"
              f"{runs_text(summary['runs'])} x {summary['steps']} steps per "
              f"strategy, seed {summary['seed']}, "
              f"trap guard {'on' if summary['guard'] else 'off'} for the uncertainty/posterior/lookahead families "
              f"(identification-*, paper-uncertainty-d, expected-* and adaptive-* are never guarded), "
              f"{summary['candidates']} candidate headings (+ local refinement). Run i draws the same motion and "
              f"bearing noise for every strategy."), "",
             (f"Measured wall time {summary['wall_seconds']:.1f} s with {summary['jobs']} job(s) on "
              f"{summary['machine']} (1-min load average {summary['load_average_1min_at_end']} at the end; "
              f"CPU time of the runs {summary['cpu_seconds']:.1f} s)."), "",
             (f"Errors in m (initial range {_g3(summary['initial_range'])} m). Divergent = final error > "
              f"{_g3(summary['divergence_threshold'])} m"
              + (f" ({DIVERGENCE_FRACTION:g} x the step, {summary['step']:g} m: the source is within a step of the start)"
                 if within_a_step(summary["initial_range"], summary["step"]) else "")
              + " or no estimate. Brackets: 95 % CI over runs (a median's and a 95th "
              "percentile's the order-statistic one, distribution-free; a mean's the studentized bootstrap)"
              + (f" (none, –, with fewer than {MIN_CI_RUNS} runs: the range of n runs covers their median with "
                 "probability 1 − 2^(1−n), below 95 %)" if summary["runs"] < MIN_CI_RUNS else "")
              + (f"; the 95th percentile's has no upper end (∞) with fewer than {P95_UPPER_RUNS} runs: that all n "
                 "runs fall below it has probability 0.95^n, over 2.5 %, so the runs say only that it is at least "
                 "the lower end" if summary["runs"] < P95_UPPER_RUNS else "") + "."), "",
             "| strategy | " + " | ".join(f"median err @{c}" for c in cps) + f" | mean err @{last} | p95 err @{last} "
             f"| divergent | final dist / initial | RMSE/√trCRLB known positions{bound_tag} "
             f"| RMSE/√trCRLB graph at truth{bound_tag} | NEES (2 ideal) | NEES test | bearing residual (1 ideal) | s/run |",
             "|---|" + "---|" * (len(cps) + 10)]
    scale = length_scale(summary["initial_range"], summary["step"])
    for s, e in per.items():
        med = [_metres(e["median_error"][c], e["median_error_ci"][c], scale) for c in cps]
        # the mean is over the runs with an estimate (the median ranks the others the worst): say how many
        missing = e.get("missing_estimates", {}).get(last, 0)
        mean = _metres(e["mean_error"][last], e["mean_error_ci"][last], scale) + (
            f" *({summary['runs'] - missing} of {summary['runs']})*" if missing else "")
        lines.append(f"| {s} | " + " | ".join(med) + f" | {mean} | "
                     f"{_metres(e['p95_error'][last], e['p95_error_ci'][last], scale)} | "
                     f"{e['divergent_runs']} | {_f(e['final_distance_ratio'], 3)} | "
                     f"{_bound_cell(e, 'crlb', summary['runs'])} | {_bound_cell(e, 'graph_bound', summary['runs'])} | "
                     f"{_f(e['nees'], 2)} | {_nees_cell(e.get('nees_test'))} | {_residual_cell(e, summary['runs'])} | "
                     f"{_f(e['runtime_per_run_s'], 3)} |")
    floors = summary.get("model_floors") or []
    if floors:
        lines += ["", "**The scenario's noise is below the estimator's floors** (docs/estimator.md), so the "
                  "estimator models a noisier mission than the truth: " + "; ".join(floors) + ". Its covariance, "
                  "and so NEES and the NEES test, then describe the floored model, not the truth (expect "
                  "it underconfident" + ("; the implicit estimator's own covariance floors only the bearing std, the "
                                         "odometry floors are the factor graph's"
                                         if summary.get("estimator") == "implicit" else "") + "). *Graph at truth* is computed with the scenario's own noise (the bound with "
                  "uncertain positions of the truth; with exact odometry, the known-position one); against the "
                  "floored model's graph at truth (summary.json's model_bound_ratio) RMSE/√tr is "
                  + ", ".join(f"{s} {e['model_bound_ratio']:.3g}" if e.get("model_bound_ratio") is not None
                              else f"{s} –" for s, e in per.items()) + "."]
    if summary.get("mavlink_problem"):
        lines += ["", "**This geometry cannot be flown over MAVLink** (`robustloc demo`, `sim` and `serve` refuse it; "
                  f"docs/configuration.md): {summary['mavlink_problem']}. The comparison has no MAVLink and runs it."]
    gate = gate_restart_text({s: (e.get("gate_restarts", 0), e.get("gate_restart_runs", 0), summary["runs"])
                              for s, e in per.items()})
    if gate:
        lines += ["", f"**The estimator restarted** (summary.json's gate_restarts, gate_restart_runs): {gate}."]
    crashed = [(s, e) for s, e in per.items() if e["estimator_exceptions"]]
    if crashed:
        lines += ["", "**Estimator or planner exceptions** (the run drove on blind after the exception and counts as "
                  "divergent):", ""]
        for s, e in crashed:
            lines.append(f"- {s}: {e['estimator_exceptions']} run(s), e.g. {e['estimator_exception_examples'][0]}")
    paired = [s for s in per if per[s].get("paired")]
    if baseline is None:
        lines += ["", "## No paired comparison", "",
                  (f"The default baseline, {REFERENCE}, was not among the strategies, so nothing is paired; "
                   "add it to --strategies or name one of them with --baseline.")]
    if paired:
        levels = summary["accuracy_levels"]
        lvl = [f"{_g3(per[paired[0]]['steps_to_accuracy'][str(a)]['level'])} m" for a in levels]
        lines += ["", f"## Paired against {baseline}", "",
                  (f"Each run gives a pair (strategy, {baseline}) under the same noise. Ratio = the per-run error "
                   f"ratio e / e({baseline}) (a run without an estimate has an infinite error); its median over "
                   "runs with its order-statistic 95 % CI (distribution-free). Difference = e − e(baseline), m. "
                   "Win = fraction of runs with the smaller error (ties half), with the exact (Clopper–Pearson) 95 % CI "
                   "of the wins among the runs that are not ties. p = two-sided Wilcoxon signed-rank "
                   "test of the log ratios, " + (f"Holm-adjusted over the {len(paired)} strategies at each checkpoint. "
                                                 if len(paired) > 1 else "one strategy, nothing to adjust for. ") +
                   f"Verdict: **lower** / **higher** only when the CI excludes 1 *and* p (Holm) < {summary['alpha']}; "
                   "otherwise *not significant*. Steps to reach = median first step from which the error stays at "
                   "or below the level (95 % CI; > steps: not reached by the median run)"
                   + (f"; not applicable (n/a) here: the source is within a step of the start, so the first step "
                      f"alone sets the errors' scale, a fraction of the step ({summary['step']:g} m), not of the "
                      "initial range the levels are fractions of" if within_a_step(summary["initial_range"],
                                                                                   summary["step"]) else "")
                   + "."), "",
                  *_no_verdict_possible(summary["runs"], len(paired), summary["alpha"]),
                  "| strategy | " + " | ".join(f"ratio @{c}" for c in cps[:-1]) + f" | ratio @{last} [CI] "
                  f"| difference @{last}, m [CI] | win @{last} [CI] | p (Holm) @{last} | verdict @{last} | "
                  + " | ".join(f"steps to {x} [CI]" for x in lvl) + " |",
                  "|---|" + "---|" * (len(cps) + 4 + len(levels))]
        base_steps = per[baseline]["steps_to_accuracy"] if baseline in per else None
        if base_steps is not None:
            cells = ["1", ] * (len(cps) - 1) + ["1 (baseline)", "0", "–", "–", "–"]
            cells += [_steps_cell(base_steps[str(a)], steps) for a in levels]
            lines.append(f"| {baseline} | " + " | ".join(cells) + " |")
        for s in paired:
            pb = per[s]["paired"]
            q = pb[last]
            v = q["verdict"]
            cells = [_f(pb[c]["median_ratio"], 3) for c in cps[:-1]]
            cells += [_ci(q["median_ratio"], q["median_ratio_ci"], 3), _ci(q["median_difference"],
                      q["median_difference_ci"], error_decimals([q["median_difference"]], scale)), _ci(q["win_rate"], q["win_rate_ci"], 2),
                      _p(q["wilcoxon_p_holm"]), f"**{v}**" if v != "not significant" else v]
            st = per[s]["steps_to_accuracy"]
            cells += [_steps_cell(st[str(a)], steps) for a in levels]
            lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += oracle_markdown(summary)
    lines += ["", "## The paper's claims, checked", "",
              (f"A claim holds only when its test (named with it) supports it at {summary['alpha']:g}; "
               "it does not hold only when the data refute it (significant the other way, or the CI wholly "
               "outside the claimed region); otherwise it is not significant, with what the interval still allows. "
               f"A claim is judged only where this run can refute it: the paired claims need the runs at which "
               f"the Holm-adjusted exact signed-rank test can reach p < {summary['alpha']:g} (the 30 % claim only "
               f"to hold: a divergent run refutes a rule whatever the runs, a CI wholly above 0.70 from "
               f"{min_runs_for_significance(summary['alpha'])} runs), the shape claims at "
               f"least {min_runs_for_significance(summary['alpha'])} runs and a path of "
               f"{MIN_SHAPE_PATH:.2f} x the initial range; otherwise **not testable**, with the reason."), ""]
    c = summary["claims"]


    def dist(x):
        return f"{_f(x['final_distance_ratio'], 2)} x initial [CI {_f(x.get('ci_low'), 2)}, {_f(x.get('ci_high'), 2)}]"

    if "identification_d_circles" in c:
        x = c["identification_d_circles"]
        lines.append(f"- identification-d circles the source (final distance {dist(x)}; circle = within 0.8–1.2): "
                     f"{_claim_word(x)}.")
    for name in SPIRAL_RULES:
        key = f"{name.replace('-', '_')}_spirals_in"
        if key in c:
            x = c[key]
            lines.append(f"- {name} closes in / spirals toward the source (final distance {dist(x)}; "
                         f"spiral = below 0.8): {_claim_word(x)}.")
    for name in ERROR_CLAIM_RULES:
        key = f"{name.replace('-', '_')}_beats_identification_d"
        if key in c and "median_ratio" not in c[key]:
            lines.append(f"- {name} localises better than identification-d at step {last}: {_claim_word(c[key])}.")
        elif key in c:
            x = c[key]
            lines.append(f"- {name} localises better than identification-d at step {last} (paired median ratio "
                         f"{_ci(x['median_ratio'], x['median_ratio_ci'], 3)}, win rate {_f(x['win_rate'], 2)}, "
                         f"p (Holm) {_p(x['wilcoxon_p_holm'])}): {_claim_word(x)}.")
    if "best_30_percent_lower" in c:
        lines.append(thirty_percent_line(c["best_30_percent_lower"], last))
    lines += ["", ("The confidence intervals are over this seed's runs. Another `--seed` draws other noise; "
                   "the medians then move by about the width of these intervals, so compare rules by their paired "
                   "ratios (which share the noise), not by medians across seeds."), "",
              ("NEES is the estimator's normalised estimation error squared against its own source "
               "covariance at the last step (mean over runs; 2 = consistent; 'inside 95 %' in summary.json). "
               "NEES test: the sum over the n runs with a covariance is chi² with 2n dof if the covariance is "
               "right; two-sided p, overconfident / underconfident when p < 0.05 (band of the mean NEES "
               "in summary.json); each strategy's test at 5 % on its own, not adjusted across strategies, "
               "so about one in twenty consistent estimators is flagged by chance. Bearing residual: the mean "
               "over runs of the bearings' variance factor at the last step, the one a service's health shows "
               "(the check it can make without the truth): the graph estimator's mean squared normalised "
               "innovation, each bearing's residual at the prediction before it was used over its predicted "
               "variance (the implicit estimator's: its residuals at the estimate), of the bearings predicted where "
               "the source's std was at most a tenth of its range (nearer, the azimuth is too far from linear for "
               "the predicted variance), so a run that ends beside the source or with a poor estimate has none: "
               "the mean is over the runs with some, *(k of n)*, – when none has; about 1 when the bearings' "
               "std is the one configured, about (true / configured)² when not; a bearing offset, a late stamp "
               "or a heading drift leave it near 1 while NEES grows (docs/science.md, when the model is wrong). "
               + bounds_text(summary.get("bearing_noise")) + ": *known positions*, J = Σ g gᵀ/σ_m² at the "
               "true source over the true positions (runs.csv's crlb), which ignores the odometry; *graph at truth*, "
               "the source marginal of the run's whole factor graph (start priors, odometry, every bearing) "
               "linearised at the true source and poses after the last step, the odometry's bounded-uniform errors "
               "taken by their std (bound/√3): the bound with uncertain positions, the one matching the estimator's "
               "model. Where odometry dominates, only the second is the estimator's bound. RMSE/√tr is over the "
               "runs whose source is observable at the last step (before, the estimate is a placeholder): "
               "*(n of N)* after a ratio says how many runs it used when not all of them."), ""]
    if summary.get("scenario_keys"):
        lines += ["## The scenario", "",
                  ("Every key of the problem these runs drove, as a scenario file: this text in FILE.toml and "
                   f"`{rerun_command(summary)} --out DIR` run them again (summary.json's `scenario_keys`)."), "",
                   "```toml", scenario_toml(summary["scenario_keys"]).rstrip("\n"), "```", ""]
    return "\n".join(lines)


def thirty_percent_line(x: dict, last: str) -> str:
    """summary.md's line of the "30 % lower" claim ``x`` (:func:`claims`): every
    uncertainty-aware rule's numbers and part (with why, unless it passes; no part when the
    claim is not testable), then the verdict, naming the rules that pass."""
    head = (f"- An uncertainty-aware rule localises at least 30 % better than identification-d at step {last} with "
            "no divergent run (holds when any one passes)")
    if not x.get("rules"):
        return f"{head}: {_claim_word(x)}."
    parts = []
    for s, r in x["rules"].items():
        numbers = (f"{s} {_ci(r['median_ratio'], r['median_ratio_ci'], 3)}, p (Holm) {_p(r['wilcoxon_p_holm'])}, "
                   f"{r['divergent_runs']} divergent")
        if r["result"] == "not testable" and r.get("why") != NEVER_PLANNED:
            parts.append(numbers)           # too few runs: the claim's reason below, no rule's part
            continue
        if r["result"] == "not testable":
            parts.append(f"{numbers}: not testable ({r['why']})")
            continue
        part = {"passes": "**passes**", "refuted": "refuted"}.get(r["result"], "undecided")
        parts.append(f"{numbers}: {part}" + (f" ({r['why']})" if r.get("why") else ""))
    verdict = f"**{x['result']}**"
    if x["result"] == "holds":
        verdict += f" ({', '.join(x['passing'])} {'passes' if len(x['passing']) == 1 else 'pass'})"
    elif x["result"] == "not testable":
        verdict += f" ({x['why']})"
    return (f"{head}; paired median ratio to identification-d [CI]: " + "; ".join(parts) + f": {verdict}"
            + (f". Test: {x['test']}." if x.get("test") else "."))


#: what each oracle's leg covers, for summary.md
_ORACLE_TEXT = {"lookahead": "over the look-ahead rules' horizon (20 bearings, receding)",
                "final": "over the steps left to the last step (receding)"}


def oracle_markdown(summary: dict) -> list[str]:
    """summary.md's sections on the gap to each oracle (lines), [] when none was run."""
    from robustloc.sim.oracle import ORACLE_HORIZONS

    lines: list[str] = []
    last = summary["checkpoints"][-1]
    for name, o in summary.get("oracles", {}).items():
        lines += _oracle_section(name, o, last, _ORACLE_TEXT[ORACLE_HORIZONS[name]], summary["runs"], summary["alpha"])
    return lines


def _oracle_section(name: str, o: dict, last: str, horizon: str, runs: int, alpha: float) -> list[str]:
    beaten = [s for s, b in o["info_bound"].items() if b[last]["verdict"] == "lower"]
    why = too_few_runs(runs, len(o["info_bound"]), alpha)
    lines = ["", f"## Gap to the oracle ({name})", "",
             (f"{name} knows the true source and plans, {horizon}, the known-position "
              "Fisher information at the truth (D-optimality: it maximises det J, J = Σ g gᵀ/σ_m² over the true "
              "positions). Info bound = det(J)^(-1/4) of the driven path at the last step, m (the geometric "
              "mean of the CRLB's semi-axes): the quantity the oracle optimises. Ratio = the paired median of the "
              f"per-run ratio strategy / {name}, with its order-statistic 95 % CI and verdict as above (Holm over the "
              "strategies that are not oracles); > 1: the oracle did better. The error ratio is reported beside it, but the oracle is "
              "a bound on the information, not on an estimator's error."), "",
             f"| strategy | info bound ratio @{last} [CI] | verdict | error ratio @{last} [CI] | verdict |",
             "|---|---|---|---|---|"]
    for s in o["info_bound"]:
        ib, er = o["info_bound"][s][last], o["error"][s][last]
        lines.append(f"| {s} | {_ci(ib['median_ratio'], ib['median_ratio_ci'], 3)} | {ib['verdict']} | "
                     f"{_ci(er['median_ratio'], er['median_ratio_ci'], 3)} | {er['verdict']} |")
    verdict_text = (f"**not testable** ({why})." if why is not None else "**holds**." if not beaten
                    else f"**does not hold** ({', '.join(beaten)}).")
    lines += ["", f"No strategy has a significantly smaller info bound than {name}: {verdict_text}"]
    return lines


def seeds_markdown(summaries: list[dict], command: str) -> str:
    """seeds.md: the same comparison on several seeds, side by side: each strategy's median
    error and paired ratio (with their within-seed CIs) per seed, and the spread across seeds."""
    first = summaries[0]
    last = first["checkpoints"][-1]
    seeds = [s["seed"] for s in summaries]
    baseline = first.get("baseline")
    lines = [f"# Criterion comparison on {len(seeds)} seeds — {first['scenario']}, {first['estimator']} estimator", "",
             f"Command: `{command}`", "",
             (f"{runs_text(first['runs'])} x {first['steps']} steps per strategy and seed; seeds "
              f"{', '.join(map(str, seeds))} "
              f"(one directory each, with its own summary.md). Step {last}. Brackets: the within-seed "
              f"95 % CI; 'spread' = the largest over the smallest median across seeds. "
              + (f"Ratio: the paired median per-run error ratio to {baseline}; verdicts as in each summary.md (CI "
                 f"excludes 1 and Holm-adjusted Wilcoxon p < {first['alpha']})." if baseline else
                 "No ratio: no baseline was among the strategies.")), "",
             "| strategy | " + " | ".join(f"median err, seed {s}" for s in seeds) + " | spread | "
             + " | ".join(f"ratio, seed {s}" for s in seeds) + " |",
             "|---|" + "---|" * (2 * len(seeds) + 1)]
    for name in [n for n in first["strategies"] if all(n in x["strategies"] for x in summaries)]:
        med = [x["strategies"][name]["median_error"][last] for x in summaries]
        cells = [_metres(m, x["strategies"][name]["median_error_ci"][last], length_scale(x["initial_range"], x["step"]))
                 for m, x in zip(med, summaries)]
        ok = [m for m in med if m]
        cells.append(_f(max(ok) / min(ok), 2) if len(ok) == len(med) else "–")
        for x in summaries:
            p = x["strategies"][name].get("paired", {}).get(last)
            cells.append(("baseline" if baseline else "–") if p is None else
                         f"{_ci(p['median_ratio'], p['median_ratio_ci'], 3)} {p['verdict']}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)
