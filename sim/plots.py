"""Figures of the criterion comparison and the demo (matplotlib, Agg backend).

One map convention for every plan view, as a map: east (world y) to the right, north
(world x) up, equal scales (:func:`map_axes`; DESIGN §2 frames: x north, y east).

- ``trajectories.png`` (paper Fig. 1a): one panel per strategy, every run's path (every
  vehicle's, for a fleet), the median-error run in black; every panel shows the source and
  the start(s);
- ``error.png`` (paper Fig. 1b): source error against step, small multiples by family,
  each panel with the baseline's median and inter-quartile band and the oracle's median
  (a run without an estimate ranks as the worst error; where a quantile falls on such
  runs it is unobservable and the line has a gap);
- ``paired.png``: the per-run error ratio to the baseline at each checkpoint (median with
  its order-statistic 95 % CI), filled where the difference is significant;
- ``difference.png``: the same for the per-run error difference, m (these two only when
  there is a baseline);
- ``crlb.png``: the Cramér–Rao bound of the driven paths and RMSE / √tr CRLB (observable runs).

Each figure names the command that produced it and the date. matplotlib is imported only
when a figure is drawn: ``--no-figures`` and every other ``robustloc`` command never load it.
"""

from __future__ import annotations

import datetime
import math
from pathlib import Path

import numpy as np

from robustloc.sim.report import runs_text
from robustloc.sim.stats import MIN_CI_RUNS, worst_case_percentile
from robustloc.sim.strategies import family

_FAMILY_COLOURS = {"identification": "Blues", "uncertainty": "Oranges", "posterior": "Greens",
                   "lookahead": "Purples", "expected": "YlOrBr", "adaptive": "RdPu", "paper": "Reds",
                   "baseline": "Greys", "oracle": "copper"}
_FAMILY_ORDER = ("identification", "uncertainty", "posterior", "lookahead", "expected", "adaptive", "paper", "baseline",
                 "oracle")
_STYLES = ("-", "--", ":")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def map_xy(points) -> tuple[np.ndarray, np.ndarray]:
    """World (north x, east y) points (..., 2) -> plot coordinates (east, north)."""
    p = np.asarray(points, dtype=float)
    return p[..., 1], p[..., 0]


def map_axes(ax, xlabel: bool = True, ylabel: bool = True) -> None:
    """Label a plan view as a map (east right, north up) with equal scales."""
    if xlabel:
        ax.set_xlabel("east (world y), m →")
    if ylabel:
        ax.set_ylabel("north (world x), m ↑")
    ax.set_aspect("equal", adjustable="box")


def map_limits(east, north, keep, margin: float = 0.06) -> tuple[tuple[float, float], tuple[float, float]]:
    """Equal-span (x, y) plot limits covering the 0.5-99.5 % percentiles of the paths
    (``east``, ``north`` arrays, nan ignored) and every point of ``keep`` ((P, 2) plot
    coordinates, e.g. the source and the start) with a ``margin`` fraction around them."""
    k = np.asarray(keep, dtype=float).reshape(-1, 2)
    xs = np.concatenate([np.ravel(east)[np.isfinite(np.ravel(east))], k[:, 0]])
    ys = np.concatenate([np.ravel(north)[np.isfinite(np.ravel(north))], k[:, 1]])
    lo_x, hi_x = np.percentile(xs, [0.5, 99.5])
    lo_y, hi_y = np.percentile(ys, [0.5, 99.5])
    lo_x, hi_x = min(lo_x, k[:, 0].min()), max(hi_x, k[:, 0].max())
    lo_y, hi_y = min(lo_y, k[:, 1].min()), max(hi_y, k[:, 1].max())
    half = (0.5 + margin) * max(hi_x - lo_x, hi_y - lo_y, 1e-9)
    cx, cy = 0.5 * (lo_x + hi_x), 0.5 * (lo_y + hi_y)
    return (cx - half, cx + half), (cy - half, cy + half)


def _bottom_of_columns(axes, n: int) -> list:
    """The lowest of the first ``n`` panels in each column of an axes grid (the others are hidden);
    its x tick labels are turned on (``sharex`` hides them above the bottom row)."""
    nrows, ncols = axes.shape
    out = []
    for c in range(ncols):
        rows = [r for r in range(nrows) if r * ncols + c < n]
        if rows:
            ax = axes[rows[-1], c]
            ax.xaxis.set_tick_params(labelbottom=True)
            out.append(ax)
    return out


def stamp(fig, command: str | None) -> None:
    """The command that produced the figure and today's date, bottom left."""
    text = f"{command or 'robustloc compare'}  ·  {datetime.date.today().isoformat()}"
    fig.text(0.005, 0.003, text, fontsize=6.5, color="0.35", ha="left", va="bottom")


def colours(strategies) -> dict[str, tuple]:
    """strategy -> (colour, line style): one colour map per family, darker first."""
    import matplotlib

    out, count = {}, {}
    for s in strategies:
        f = family(s)
        i = count.get(f, 0)
        count[f] = i + 1
        out[s] = (matplotlib.colormaps[_FAMILY_COLOURS[f]](0.9 - 0.22 * i), _STYLES[i % 3])
    return out


def _title(config) -> str:
    fleet = f"{config.scenario.n_vehicles} vehicles, " if config.scenario.n_vehicles > 1 else ""
    return (f"{config.scenario.name}, {fleet}{config.estimator} estimator, {runs_text(config.runs)} x "
            f"{config.steps} steps, "
            f"seed {config.seed}{'' if config.guard else ', trap guard off'}")


def _no_ci(config) -> str:
    """A paired figure's note when its runs are too few for a CI (stats.median_ci), else ""."""
    return f" (none: {runs_text(config.runs)}, fewer than {MIN_CI_RUNS})" if config.runs < MIN_CI_RUNS else ""


def _finite_or_nan(a):
    return np.where(np.isfinite(a), a, np.nan)


# ----------------------------------------------------------------------------------------------
# The figures (each returns a matplotlib Figure; write_figures saves and closes them)
# ----------------------------------------------------------------------------------------------

def trajectories_figure(config, data, summary, command=None):
    """Paper Fig. 1a: each strategy's paths in a map view (every vehicle's, for a fleet); the
    source and the starts in every panel."""
    plt = _pyplot()
    from matplotlib.collections import LineCollection
    scn = config.scenario
    src_e, src_n = map_xy(scn.source_array)
    st_e, st_n = map_xy(scn.starts)            # (vehicles,) each
    strategies = config.strategies
    n = len(strategies)
    ncols = min(4, n)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.5 * ncols, 3.5 * nrows + 0.8), sharex=True, sharey=True,
                             squeeze=False)
    east = np.concatenate([data[s]["robot_y"].ravel() for s in strategies])
    north = np.concatenate([data[s]["robot_x"].ravel() for s in strategies])
    xlim, ylim = map_limits(east, north, [(src_e, src_n)] + list(zip(st_e, st_n)))
    col = colours(strategies)
    alpha = max(0.03, min(0.3, 6.0 / config.runs))
    for ax, s in zip(axes.flat, strategies):
        d = data[s]
        c, _ls = col[s]
        final = np.where(np.isfinite(d["error"][:, -1]), d["error"][:, -1], np.inf)
        rep = int(np.argsort(final, kind="stable")[config.runs // 2])
        for v in range(scn.n_vehicles):
            pe = np.column_stack([np.full(config.runs, st_e[v]), d["robot_y"][:, :, v]])
            pn = np.column_stack([np.full(config.runs, st_n[v]), d["robot_x"][:, :, v]])
            # one collection a panel, drawn as the lines would be
            ax.add_collection(LineCollection(np.stack([pe, pn], axis=-1), colors=[c], linewidths=0.6,
                                             alpha=alpha, capstyle="projecting", joinstyle="round"),
                              autolim=False)
            ax.plot(pe[rep], pn[rep], color="black", lw=1.6, label="median-error run" if v == 0 else None)
        ax.plot(src_e, src_n, marker="*", ms=13, color="crimson", ls="none", label="source x*", zorder=5)
        ax.plot(st_e, st_n, marker="o", ms=6, color="black", mfc="white", ls="none",
                label="start u₁" if scn.n_vehicles == 1 else "starts", zorder=5)
        e = summary["strategies"][s]
        ratio = e["final_distance_ratio"]
        ax.set_title(f"{s}\nfinal range / initial {'–' if ratio is None else f'{ratio:.2f}'}, "
                     f"{e['divergent_runs']} divergent", fontsize=9)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        map_axes(ax, xlabel=False, ylabel=False)
        ax.grid(alpha=0.3)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax in _bottom_of_columns(axes, n):
        map_axes(ax, ylabel=False)
    for ax in axes[:, 0]:
        map_axes(ax, xlabel=False)
    # above the panels, not in one: in a panel, loc="best" covers the least data, which can
    # be the source marker itself (two robots either side of it leave it the emptiest spot)
    inch = 1.0 / (3.5 * nrows + 0.8)                # of the figure's height
    fig.suptitle(f"Robot paths, map view (paper Fig. 1a) — {_title(config)}", fontsize=11,
                 y=1.0 - 0.08 * inch, va="top")
    fig.legend(*axes.flat[0].get_legend_handles_labels(), fontsize=7.5, loc="upper center", ncol=3,
               frameon=False, bbox_to_anchor=(0.5, 1.0 - 0.3 * inch))
    fig.tight_layout(rect=(0, 0.035, 1, 1.0 - 0.6 * inch))
    stamp(fig, command)
    return fig


def error_figure(config, data, summary, command=None):
    """Paper Fig. 1b as small multiples: one panel per family, the baseline (median and IQR)
    and the oracle's median (when run) in each."""
    plt = _pyplot()
    baseline = summary.get("baseline")
    steps = np.arange(1, config.steps + 1)
    fams = [f for f in _FAMILY_ORDER if any(family(s) == f for s in config.strategies)]
    ncols = min(3, len(fams))
    nrows = math.ceil(len(fams) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 3.6 * nrows + 0.8), sharex=True, sharey=True,
                             squeeze=False)
    col = colours(config.strategies)

    def band(err):
        # a run without an estimate ranks as the worst; a quartile that falls on such runs is
        # unobservable at that step and drawn as a gap
        med, q1, q3 = worst_case_percentile(err, [50, 25, 75], axis=0)
        return _finite_or_nan(med), _finite_or_nan(q1), _finite_or_nan(q3)

    base = band(data[baseline]["error"]) if baseline in data else None
    oracles = [s for s in config.strategies if family(s) == "oracle"]
    for ax, f in zip(axes.flat, fams):
        if base is not None:
            ax.fill_between(steps, base[1], base[2], color="0.6", alpha=0.25, lw=0)
            ax.plot(steps, base[0], color="0.25", lw=1.4, label=f"{baseline} (baseline), IQR grey")
        if f != "oracle":
            for o, ls in zip(oracles, ("--", ":", "-.")):
                ax.plot(steps, band(data[o]["error"])[0], color="black", ls=ls, lw=1.2, label=f"{o} (knows x*)")
        members = [s for s in config.strategies if family(s) == f and s != baseline]
        last = summary["checkpoints"][-1]
        best = min(members, key=lambda s: summary["strategies"][s]["median_error"][last] or math.inf, default=None)
        for s in members:
            med, q1, q3 = band(data[s]["error"])
            c, ls = col[s]
            if s == best:
                ax.fill_between(steps, q1, q3, color=c, alpha=0.2, lw=0)
            ax.plot(steps, med, color=c, ls=ls, lw=1.8, label=s + (", IQR" if s == best else ""))
        ax.set_yscale("log")
        ax.set_title(f"{f} family", fontsize=10)
        ax.grid(which="both", alpha=0.3)
        ax.legend(fontsize=7.5, loc="upper right")
    for ax in axes.flat[len(fams):]:
        ax.set_visible(False)
    for ax in _bottom_of_columns(axes, len(fams)):
        ax.set_xlabel("step k (bearings taken: k + 1)")
    for ax in axes[:, 0]:
        ax.set_ylabel("source error ‖x* − x̂‖, m")
    fig.suptitle(f"Source error: median over runs (lines), inter-quartile band (paper Fig. 1b)\n{_title(config)}",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    stamp(fig, command)
    return fig


def _paired_axes(config, summary):
    """(pyplot, baseline, per-strategy summary, paired strategies, checkpoints, fig, ax) of
    a paired-comparison figure: one row a strategy."""
    plt = _pyplot()
    baseline = summary.get("baseline")
    per = summary["strategies"]
    names = [s for s in config.strategies if per[s].get("paired")]
    cps = summary["checkpoints"]
    fig, ax = plt.subplots(figsize=(8.0, 0.42 * max(len(names), 1) + 1.9))
    if not names:
        why = "no baseline among the strategies" if baseline is None else f"no strategy besides {baseline}"
        ax.text(0.5, 0.5, f"no paired comparison ({why})", ha="center", transform=ax.transAxes)
    return plt, baseline, per, names, cps, fig, ax


def paired_figure(config, summary, command=None, quantity: str = "ratio"):
    """Median per-run error ratio (``quantity="ratio"``, log axis) or difference
    (``"difference"``, m) to the baseline with its order-statistic 95 % CI, by checkpoint;
    filled markers where the verdict is significant."""
    if quantity == "difference":
        return _difference_figure(config, summary, command)
    plt, baseline, per, names, cps, fig, ax = _paired_axes(config, summary)
    markers = ("o", "s", "D")
    offsets = np.linspace(-0.25, 0.25, len(cps))
    ends = [v for s in names for cp in cps
            for v in (*per[s]["paired"][cp]["median_ratio_ci"], per[s]["paired"][cp]["median_ratio"])
            if v is not None and v > 0]
    # the axis spans the intervals, at most 0.2..3 x: a rule far off (random) is drawn at the edge
    lo_lim = max(min(ends + [0.8]) / 1.1, 0.2)
    hi_lim = min(max(ends + [1.25]) * 1.1, 3.0)
    for j, cp in enumerate(cps):
        for i, s in enumerate(names):
            p = per[s]["paired"][cp]
            lo, hi = p["median_ratio_ci"]
            m = p["median_ratio"]
            if m is None or not m > 0:
                continue
            sig = p["verdict"] != "not significant"
            c = f"C{j}"
            y = i + offsets[j]
            if lo is not None and hi is not None:       # none with fewer runs than a 95 % CI needs
                ax.plot(np.clip([lo, hi], lo_lim, hi_lim), [y, y], color=c, lw=1.4)
            ax.plot(np.clip(m, lo_lim, hi_lim), y, marker=markers[j % 3], color=c, mfc=c if sig else "white", ms=6,
                    ls="none", label=f"step {cp}" if i == 0 else None)
            if not lo_lim <= m <= hi_lim:       # off the axis: its median and CI in figures
                right = m > hi_lim
                text = f"{m:.3g}" + (f" [{lo:.3g}, {hi:.3g}]" if lo is not None and hi is not None else "")
                ax.annotate(f"{text} →" if right else f"← {text}", (np.clip(m, lo_lim, hi_lim), y),
                            xytext=(-9 if right else 9, 0), textcoords="offset points", ha="right" if right else "left",
                            va="center", fontsize=7, color=c)
            else:                               # the median on the axis, an end of its CI off it: that end's value
                for end, right in ((lo, False), (hi, True)):
                    if end is not None and not lo_lim <= end <= hi_lim:
                        ax.annotate(f"{end:.3g} →" if right else f"← {end:.3g}", (lo_lim if not right else hi_lim, y),
                                    xytext=(-2 if right else 2, 2), textcoords="offset points",
                                    ha="right" if right else "left", va="bottom", fontsize=7, color=c)
    ax.axvline(1.0, color="black", lw=0.9)
    ax.set_xscale("log")
    ax.set_xlim(lo_lim, hi_lim)
    ticks = [t for t in (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.25, 1.5, 2.0, 3.0) if lo_lim <= t <= hi_lim]
    ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
    ax.xaxis.set_minor_locator(plt.NullLocator())
    ax.set_yticks(range(len(names)), names, fontsize=8.5)
    ax.invert_yaxis()
    ax.set_xlabel(f"median over runs of the error ratio  e(strategy) / e({baseline})  (1 = same error)")
    ax.grid(axis="x", which="both", alpha=0.3)
    if names:                   # no paired strategy: no legend (the axes say why)
        ax.legend(fontsize=8, loc="best", title="filled: significant", title_fontsize=7.5)
    ax.set_title(f"Per-run error ratio to {baseline}: median and 95 % order-statistic CI{_no_ci(config)}\n"
                 f"filled = significant "
                 f"(CI excludes 1 and Holm-adjusted Wilcoxon p < {summary.get('alpha', 0.05)})\n{_title(config)}",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    stamp(fig, command)
    return fig


def _difference_figure(config, summary, command=None):
    plt, baseline, per, names, cps, fig, ax = _paired_axes(config, summary)
    offsets = np.linspace(-0.25, 0.25, len(cps))
    # a symmetric-log axis (linear within 0.1 % of the initial range): differences of a few mm
    # and of a metre (a rule far off) on one axis
    lin = 1e-3 * float(summary.get("initial_range", 1.0))
    for j, cp in enumerate(cps):
        for i, s in enumerate(names):
            p = per[s]["paired"][cp]
            lo, hi = p["median_difference_ci"]
            m = p["median_difference"]
            if m is None:
                continue
            c = f"C{j}"
            y = i + offsets[j]
            if lo is not None and hi is not None:
                ax.plot([lo, hi], [y, y], color=c, lw=1.4)
            ax.plot(m, y, marker=("o", "s", "D")[j % 3], color=c, mfc=c if p["verdict"] != "not significant" else "white",
                    ms=6, ls="none", label=f"step {cp}" if i == 0 else None)
    ax.axvline(0.0, color="black", lw=0.9)
    ax.set_xscale("symlog", linthresh=lin)
    ax.set_yticks(range(len(names)), names, fontsize=8.5)
    ax.invert_yaxis()
    ax.set_xlabel(f"median of the per-run difference e(strategy) − e({baseline}), m  (< 0: smaller error; "
                  f"linear within ±{lin:.2g} m)", fontsize=8.5)
    ax.grid(axis="x", which="both", alpha=0.3)
    if names:                   # no paired strategy: no legend (the axes say why)
        ax.legend(fontsize=8, loc="best", title="filled: significant", title_fontsize=7.5)
    ax.set_title(f"Per-run error difference to {baseline}, m: median and 95 % order-statistic CI{_no_ci(config)}\n"
                 f"filled = significant "
                 f"(ratio CI excludes 1 and Holm-adjusted Wilcoxon p < {summary.get('alpha', 0.05)})\n{_title(config)}",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    stamp(fig, command)
    return fig


def crlb_figure(config, data, summary, command=None):
    """The Cramér–Rao bound of the driven paths and the estimate's efficiency: RMSE over the
    runs observable at each step against their bound (Gaussian-equivalent, and so no bound,
    unless the bearing noise is Gaussian: :func:`robustloc.sim.report.bound_kind`)."""
    plt = _pyplot()
    steps = np.arange(1, config.steps + 1)
    col = colours(config.strategies)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5.4))
    drawn = {a1: False, a2: False}
    for s in config.strategies:
        crlb = data[s]["crlb"]
        err = data[s]["error"]
        c, ls = col[s]
        med = worst_case_percentile(crlb, 50, axis=0)
        a1.plot(steps, _finite_or_nan(med), color=c, ls=ls, lw=1.6, label=s)
        drawn[a1] |= bool(np.isfinite(med).any())
        ok = np.isfinite(crlb) & np.isfinite(err) & (data[s]["observable"] == 1)    # as summary.json's crlb_ratio
        with np.errstate(invalid="ignore", divide="ignore"):
            rmse = np.sqrt(np.sum(np.where(ok, err, 0.0) ** 2, axis=0) / ok.sum(axis=0))
            bound = np.sqrt(np.sum(np.where(ok, crlb, 0.0) ** 2, axis=0) / ok.sum(axis=0))
            a2.plot(steps, rmse / bound, color=c, ls=ls, lw=1.6, label=s)
            drawn[a2] |= bool(np.isfinite(rmse / bound).any())
    a1.set_yscale("log")
    a1.set_xlabel("step k")
    a1.set_ylabel("√tr(CRLB) of the driven path, m")
    a1.set_title("Cramér–Rao bound at the true source (median over runs)", fontsize=10)
    a2.axhline(1.0, color="black", lw=0.8)
    a2.set_yscale("log")
    a2.set_xlabel("step k")
    a2.set_ylabel("RMSE / √mean tr(CRLB), observable runs  (1 = efficient), ratio")
    a2.set_title("Efficiency of the estimate" if summary.get("crlb_kind") == "bound" else
                 f"Against a Gaussian-equivalent CRLB ({summary.get('bearing_noise', 'non-Gaussian')} bearings): "
                 "not a bound", fontsize=10)
    for a, why in ((a1, "no finite bound at any step:\nno run's path could yet localise the source"),
                   (a2, "no run observable at any step\nwith a finite bound")):
        a.grid(which="both", alpha=0.3)
        if not drawn[a]:        # empty axes would show nothing, over a made-up step range
            a.set_xlim(1, max(config.steps, 2))
            a.text(0.5, 0.5, why, ha="center", va="center", fontsize=9, transform=a.transAxes)
    a1.legend(fontsize=7, ncol=2)
    fig.suptitle(_title(config), fontsize=11)
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    stamp(fig, command)
    return fig


def grid_figure(result: dict, command: str | None = None):
    """``robustloc compare --grid``: rows scenario, columns strategy; colour = log of the paired
    median error ratio to the baseline at the last step (blue lower, red higher), text = the
    ratio (* significant), divergent runs and NEES."""
    import matplotlib.colors as mcolors

    plt = _pyplot()
    rows, cols = list(result["table"]), result["strategies"]
    ratio = np.full((len(rows), len(cols)), np.nan)
    for i, scn in enumerate(rows):
        for j, s in enumerate(cols):
            r = result["table"][scn][s]["ratio"]
            ratio[i, j] = 1.0 if r is None else r
    fig, ax = plt.subplots(figsize=(1.9 * len(cols) + 2.6, 0.75 * len(rows) + 2.0))
    norm = mcolors.LogNorm(vmin=0.25, vmax=4.0)
    im = ax.imshow(np.clip(ratio, 0.25, 4.0), cmap="RdBu_r", norm=norm, aspect="auto")
    for i, scn in enumerate(rows):
        for j, s in enumerate(cols):
            c = result["table"][scn][s]
            head = "baseline" if c["ratio"] is None else f"{c['ratio']:.2f}" + (
                "*" if c["verdict"] in ("lower", "higher") else "")
            nees = "–" if c["nees"] is None else f"{c['nees']:.1f}"
            # white on the dark ends of the colour map (black was unreadable on a ratio below 0.3)
            r, g, b, _ = im.cmap(norm(np.clip(ratio[i, j], 0.25, 4.0)))
            ink = "white" if 0.299 * r + 0.587 * g + 0.114 * b < 0.45 else "black"
            ax.text(j, i, f"{head}\n{c['divergent_runs']} div, NEES {nees}", ha="center", va="center", fontsize=7.5,
                    color=ink)
    ax.set_xticks(range(len(cols)), cols, rotation=25, ha="right", fontsize=8.5)
    ax.set_yticks(range(len(rows)), rows, fontsize=8.5)
    bar = fig.colorbar(im, ax=ax, fraction=0.04)
    ticks = (0.25, 0.5, 0.7, 1.0, 1.5, 2.0, 4.0)
    bar.set_ticks(ticks, labels=[f"{t:g}" for t in ticks])
    bar.ax.minorticks_off()
    bar.set_label(f"error ratio to {result['baseline']}, log scale", fontsize=8)
    ax.set_xlabel("strategy")
    ax.set_ylabel("scenario")
    fig.suptitle(f"Paired median error ratio to {result['baseline']} at the last step\n* significant (CI excludes 1, "
                 f"Holm p < 0.05); {runs_text(result['runs'])}, seed {result['seed']}, {result['estimator']} "
                 "estimator, "
                 f"trap guard {'on' if result['guard'] else 'off'}", fontsize=9)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    stamp(fig, command)
    return fig


def save_figure(fig, path: Path) -> Path:
    """Save ``fig`` as a PNG at ``path`` and close it."""
    from matplotlib.layout_engine import PlaceHolderLayoutEngine

    plt = _pyplot()
    # the layout is done (tight_layout); the placeholder engine it leaves would make
    # savefig draw the whole figure once more, for nothing, before drawing it
    if isinstance(fig.get_layout_engine(), PlaceHolderLayoutEngine):
        fig.set_layout_engine(None)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


#: every figure file a comparison may write, in the order written
FIGURE_NAMES = ("trajectories.png", "error.png", "paired.png", "difference.png", "crlb.png")
#: the figures of the paired comparison: written only when there is a baseline
PAIRED_FIGURES = ("paired.png", "difference.png")


def write_figures(out: Path, config, data, summary, command: str | None = None) -> tuple[Path, ...]:
    """Write :data:`FIGURE_NAMES` into ``out`` (without a baseline, summary.json's ``baseline``
    null, not the :data:`PAIRED_FIGURES`: nothing is paired); returns their paths.

    ``data``: strategy -> column -> (runs, steps) array (:func:`robustloc.sim.report.arrays`)."""
    draw = {"trajectories.png": lambda: trajectories_figure(config, data, summary, command),
            "error.png": lambda: error_figure(config, data, summary, command),
            "paired.png": lambda: paired_figure(config, summary, command),
            "difference.png": lambda: paired_figure(config, summary, command, "difference"),
            "crlb.png": lambda: crlb_figure(config, data, summary, command)}
    names = [n for n in FIGURE_NAMES if summary.get("baseline") is not None or n not in PAIRED_FIGURES]
    return tuple(save_figure(draw[name](), Path(out) / name) for name in names)


__all__ = [
    "FIGURE_NAMES",
    "PAIRED_FIGURES",
    "colours",
    "crlb_figure",
    "error_figure",
    "grid_figure",
    "map_axes",
    "map_limits",
    "map_xy",
    "paired_figure",
    "save_figure",
    "stamp",
    "trajectories_figure",
    "write_figures",
]
