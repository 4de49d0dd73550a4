"""Statistics, summary files and figures of the criterion comparison (paper §3.3, Fig. 1).

From the per-run results of :mod:`robustloc.sim.compare_run` (errors and distances in m,
headings in rad):

- :func:`summarise` -> the ``summary.json`` dict: per strategy, median / mean /
  95th-percentile error at three checkpoints (steps/3, 2 steps/3, steps: 40, 80, 120 by
  default) with bootstrap 95 % confidence intervals, ``divergent_runs`` (final error > 0.5 x
  the initial range, i.e. 0.5 m in paper-2016, or no estimate), mean final distance to the
  source, ``crlb_ratio`` = RMSE / sqrt(mean tr CRLB) at the last step, NEES of the estimator
  against its own covariance, runtime per run; and the paper's qualitative claims checked as
  numbers (:func:`claims`);
- :func:`markdown` -> ``summary.md``;
- :func:`write_figures` -> ``trajectories.png`` (Fig. 1a), ``error.png`` (Fig. 1b),
  ``crlb.png`` (matplotlib, Agg backend).

Bootstrap draws come from a generator seeded by the comparison's seed, so the same
results give the same summary.
"""

from __future__ import annotations

import math
import os
import platform
from pathlib import Path

import numpy as np

from robustloc.sim.compare_run import COLUMNS, RunResult
from robustloc.sim.strategies import family

BOOTSTRAP = 2000
CHI2_2_95 = 5.991464547107979   # 95 % quantile of chi^2 with 2 dof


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


def summarise(config, results: list[RunResult], wall_seconds: float) -> dict:
    """The summary dict written to summary.json (see the module docstring for the keys).

    ``config``: the comparison's :class:`~robustloc.sim.compare.CompareConfig` (scenario,
    strategies, runs, steps, estimator, seed, jobs, guard, candidates are read).
    """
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
    - goal: the best uncertainty-aware strategy (uncertainty-*, posterior-*, lookahead-*, expected-*) by final median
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
    aware = [s for s in per if per[s]["family"] in ("uncertainty", "posterior", "lookahead", "expected")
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
# summary.md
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


# ----------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------
# matplotlib is imported only when figures are drawn: ``--no-figures`` and every other
# ``robustloc`` command (which all import this module through the CLI) never load it, and
# the Agg backend is chosen before pyplot is first imported.

_FAMILY_COLOURS = {"identification": "Blues", "uncertainty": "Oranges", "posterior": "Greens",
                   "lookahead": "Purples", "expected": "Reds", "baseline": "Greys"}
_STYLES = ("-", "--", ":")
#: strategies whose inter-quartile band is drawn when many are plotted (the paper's pair + ours)
_BANDED = ("identification-d", "uncertainty-d", "posterior-d", "lookahead-d")


def _colours(strategies) -> dict[str, tuple]:
    import matplotlib

    out, count = {}, {}
    for s in strategies:
        f = family(s)
        i = count.get(f, 0)
        count[f] = i + 1
        cmap = matplotlib.colormaps[_FAMILY_COLOURS[f]]
        out[s] = (cmap(0.9 - 0.22 * i), _STYLES[i % 3])
    return out


def write_figures(out: Path, config, results, summary) -> tuple[Path, ...]:
    """Write the three PNGs into ``out``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = arrays(results, config.strategies, config.runs, config.steps)
    scn = config.scenario
    src, start = scn.source_array, scn.start_array
    colours = _colours(config.strategies)
    title = (f"{scn.name}, {config.estimator} estimator, {config.runs} runs x {config.steps} steps"
             f"{'' if config.guard else ', trap guard off'}")
    steps = np.arange(1, config.steps + 1)
    paths = []

    # -- trajectories --------------------------------------------------------------------
    n = len(config.strategies)
    ncols = min(4, n)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols, 3.5 * nrows + 0.6), sharex=True, sharey=True,
                             squeeze=False)
    xs = np.concatenate([data[s]["robot_x"].ravel() for s in config.strategies] + [[src[0], start[0]]])
    ys = np.concatenate([data[s]["robot_y"].ravel() for s in config.strategies] + [[src[1], start[1]]])
    lo_x, hi_x = np.nanpercentile(xs, [0.5, 99.5])
    lo_y, hi_y = np.nanpercentile(ys, [0.5, 99.5])
    half = 0.54 * max(hi_x - lo_x, hi_y - lo_y, 1e-9)     # equal spans on both axes
    cx, cy = 0.5 * (lo_x + hi_x), 0.5 * (lo_y + hi_y)
    for ax, s in zip(axes.flat, config.strategies):
        d = data[s]
        # axes: x north (horizontal), y east (vertical) as in the paper's (x, y)
        px = np.column_stack([np.full(config.runs, start[0]), d["robot_x"]])
        py = np.column_stack([np.full(config.runs, start[1]), d["robot_y"]])
        c, _ls = colours[s]
        alpha = max(0.03, min(0.3, 6.0 / config.runs))
        for i in range(config.runs):
            ax.plot(px[i], py[i], color=c, lw=0.6, alpha=alpha)
        final = np.where(np.isfinite(d["error"][:, -1]), d["error"][:, -1], np.inf)
        rep = int(np.argsort(final, kind="stable")[config.runs // 2])
        ax.plot(px[rep], py[rep], color="black", lw=1.8, label=f"median-error run ({rep})")
        ax.plot(*src, marker="*", ms=13, color="crimson", ls="none", label="source x*")
        ax.plot(*start, marker="o", ms=6, color="black", mfc="white", ls="none", label="start u1")
        e = summary["strategies"][s]
        ax.set_title(f"{s}\nfinal dist {e['final_distance']:.2f} m, {e['divergent_runs']} divergent", fontsize=9)
        ax.set_xlim(cx - half, cx + half)
        ax.set_ylim(cy - half, cy + half)
        ax.set_aspect("equal", adjustable="box")
        ax.grid(alpha=0.3)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("x (north), m")
    for ax in axes[:, 0]:
        ax.set_ylabel("y (east), m")
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"Robot trajectories (paper Fig. 1a) — {title}", fontsize=11)
    fig.tight_layout()
    p = out / "trajectories.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    # -- error vs step -------------------------------------------------------------------
    fig, ax = plt.subplots(figsize=(9, 5.5))
    for s in config.strategies:
        err = data[s]["error"]
        e = np.where(np.isfinite(err), err, np.inf)
        med = np.median(e, axis=0)
        q1, q3 = np.percentile(e, [25, 75], axis=0)
        c, ls = colours[s]
        ax.plot(steps, np.where(np.isfinite(med), med, np.nan), color=c, ls=ls, lw=1.8, label=s)
        if s in _BANDED or len(config.strategies) <= 4:
            ax.fill_between(steps, np.where(np.isfinite(q1), q1, np.nan), np.where(np.isfinite(q3), q3, np.nan),
                            color=c, alpha=0.15, lw=0, label=f"{s} IQR")
    ax.set_yscale("log")
    ax.set_xlabel("step k (bearings taken: k + 1)")
    ax.set_ylabel("source error ‖x* − x̂‖, m")
    ax.set_title(f"Source error: median (lines) and inter-quartile band (paper Fig. 1b)\n{title}", fontsize=10)
    ax.grid(which="both", alpha=0.3)
    ax.legend(fontsize=8, ncol=2, loc="upper right")
    fig.tight_layout()
    p = out / "error.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    # -- CRLB ------------------------------------------------------------------------------
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5.2))
    for s in config.strategies:
        crlb = data[s]["crlb"]
        err = data[s]["error"]
        c, ls = colours[s]
        med = np.median(np.where(np.isfinite(crlb), crlb, np.inf), axis=0)
        a1.plot(steps, np.where(np.isfinite(med), med, np.nan), color=c, ls=ls, lw=1.6, label=s)
        ok = np.isfinite(crlb) & np.isfinite(err)
        with np.errstate(invalid="ignore", divide="ignore"):
            rmse = np.sqrt(np.sum(np.where(ok, err, 0.0) ** 2, axis=0) / ok.sum(axis=0))
            bound = np.sqrt(np.sum(np.where(ok, crlb, 0.0) ** 2, axis=0) / ok.sum(axis=0))
            a2.plot(steps, rmse / bound, color=c, ls=ls, lw=1.6, label=s)
    a1.set_yscale("log")
    a1.set_xlabel("step k")
    a1.set_ylabel("√tr(CRLB) of the driven path, m")
    a1.set_title("Cramér–Rao bound at the true source (median over runs)", fontsize=10)
    a2.axhline(1.0, color="black", lw=0.8)
    a2.set_yscale("log")
    a2.set_xlabel("step k")
    a2.set_ylabel("RMSE / √mean tr(CRLB)  (1 = efficient)")
    a2.set_title("Efficiency of the estimate", fontsize=10)
    for a in (a1, a2):
        a.grid(which="both", alpha=0.3)
    a1.legend(fontsize=8, ncol=2)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    p = out / "crlb.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return tuple(paths)
