"""Figures of the criterion comparison (matplotlib, Agg backend; paper Fig. 1 analogues).

- ``trajectories.png``: one panel per strategy, every run faint, the median-error run bold,
  source and start marked, equal axes (Fig. 1a);
- ``error.png``: median error and inter-quartile band vs step, log y (Fig. 1b);
- ``crlb.png``: sqrt(tr CRLB) of the driven path vs step, and RMSE / sqrt(tr CRLB).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from robustloc.sim.strategies import family

_FAMILY_COLOURS = {"identification": "Blues", "uncertainty": "Oranges", "posterior": "Greens",
                   "lookahead": "Purples", "baseline": "Greys"}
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

    from robustloc.sim.compare import arrays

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
