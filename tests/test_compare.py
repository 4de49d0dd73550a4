"""The criterion comparison harness: outputs, determinism, CRLB, paired claims, figures, CLI errors."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from robustloc.cli import main as cli_main
from robustloc.errors import ConfigError
from robustloc.graphs.variance import chi2_quantile
from robustloc.sim.compare import compare
from robustloc.sim.compare_run import COLUMNS, RunSpec, crlb_of_path, crlb_sqrt_trace, simulate_run
from robustloc.sim.report import checkpoints
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.stats import bootstrap_ci
from robustloc.sim.strategies import STRATEGIES, parse_strategies


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp")
    return compare("paper-2016", runs=3, steps=10, out=out, seed=1)


def test_harness_three_runs_ten_steps_writes_every_output(small_run):
    out = small_run.out
    rows = _rows(out / "runs.csv")
    assert len(rows) == len(STRATEGIES) * 3 * 10
    assert tuple(rows[0].keys()) == COLUMNS
    assert {r["strategy"] for r in rows} == set(STRATEGIES)
    assert sorted({int(r["step"]) for r in rows}) == list(range(1, 11))
    # every run has an estimate by the last step, and the reported error is |x* - x_hat|
    for r in rows:
        if r["step"] == "10":
            err = math.hypot(float(r["est_x"]) - float(r["true_x"]), float(r["est_y"]) - float(r["true_y"]))
            assert float(r["error"]) == pytest.approx(err, rel=1e-8)
    for name in ("trajectories.png", "error.png", "paired.png", "difference.png", "crlb.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    md = (out / "summary.md").read_text()
    assert "Measured wall time" in md and "identification-d circles" in md and "Paired against identification-d" in md
    assert "issue" not in md.lower() and "goal" not in md.lower()


def test_summary_json_has_the_documented_keys(small_run):
    summary = json.loads((small_run.out / "summary.json").read_text())
    assert set(summary["strategies"]) == set(STRATEGIES)
    cps = [str(c) for c in checkpoints(10)]
    for name, entry in summary["strategies"].items():
        for key in ("median_error", "divergent_runs", "final_distance", "crlb_ratio", "nees", "nees_test"):
            assert key in entry, (name, key)
        assert list(entry["median_error"]) == cps
        assert 0 <= entry["divergent_runs"] <= 3
        # three runs: too few for a 95 % interval of anything (stats.bootstrap_ci), so none
        assert entry["median_error_ci"][cps[-1]] == [None, None] and entry["final_distance_ci"] == [None, None]
        assert all(v["ci"] is None for v in entry["steps_to_accuracy"].values())
    assert summary["wall_seconds"] > 0
    assert "best_30_percent_lower" in summary["claims"]
    assert summary["plan_kernel"] is True   # installed by pip: the compiled planner ran


def test_compare_warns_when_the_planner_kernel_is_missing(tmp_path, monkeypatch, capsys):
    """A source tree not installed with pip plans on the numpy path: the same decisions,
    several times slower; the comparison says so on stderr and in summary.json."""
    from robustloc.graphs import planner

    monkeypatch.setattr(planner, "_kernel", None)
    assert cli_main(["compare", "--runs", "1", "--steps", "4", "--strategies", "posterior-d", "--no-figures",
                     "--quiet", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "kernel is not built" in err and len(err.strip().splitlines()) == 1
    assert json.loads((tmp_path / "summary.json").read_text())["plan_kernel"] is False


def test_checkpoints_default_are_paper_steps():
    assert checkpoints(120) == (40, 80, 120)


def test_same_seed_gives_byte_identical_csv_and_jobs_do_not_matter(tmp_path):
    kw = dict(runs=2, steps=8, strategies="uncertainty-d,posterior-d,random", figures=False)
    a = compare("paper-2016", out=tmp_path / "a", seed=7, jobs=1, **kw)
    b = compare("paper-2016", out=tmp_path / "b", seed=7, jobs=2, **kw)
    c = compare("paper-2016", out=tmp_path / "c", seed=8, jobs=1, **kw)
    assert a.csv_path.read_bytes() == b.csv_path.read_bytes()
    assert a.csv_path.read_bytes() != c.csv_path.read_bytes()


def test_strategies_share_the_noise_stream_of_a_run():
    scn = load_scenario("paper-2016")
    a = simulate_run(RunSpec(scn, "straight", "implicit", 0, 3, 5))
    b = simulate_run(RunSpec(scn, "circle", "implicit", 0, 3, 5))
    # the first commanded heading is the same (perpendicular to the same first bearing)
    # and the same motion draw moves both robots to the same first position
    col = COLUMNS.index
    assert a.rows[0][col("heading")] == b.rows[0][col("heading")]
    assert a.rows[0][col("robot_x")] == b.rows[0][col("robot_x")]
    assert a.rows[1][col("robot_x")] != b.rows[1][col("robot_x")]


def test_crlb_two_bearings_hand_computed():
    sigma = 0.1
    # source (0, 1); from (0, 0): d = (0, 1), g = [-1, 0]; from (2, 1): d = (-2, 0), rho^2 = 4,
    # g = [0, -2] / 4 = [0, -0.5]. J = diag(1, 0.25) / sigma^2, J^-1 = diag(1, 4) sigma^2,
    # sqrt(tr J^-1) = sigma sqrt(5).
    assert crlb_of_path((0.0, 1.0), [(0.0, 0.0), (2.0, 1.0)], sigma) == pytest.approx(sigma * math.sqrt(5.0), rel=1e-12)
    # one bearing (or two collinear ones) does not fix the range: unbounded
    assert crlb_of_path((0.0, 1.0), [(0.0, 0.0)], sigma) == math.inf
    assert crlb_of_path((0.0, 1.0), [(0.0, 0.0), (0.0, -1.0)], sigma) == math.inf
    assert crlb_sqrt_trace(np.zeros((2, 2))) == math.inf


def test_csv_crlb_matches_the_true_path():
    scn = load_scenario("paper-2016")
    res = simulate_run(RunSpec(scn, "uncertainty-d", "graph", 0, 0, 6))
    col = COLUMNS.index
    path = [scn.start] + [(r[col("robot_x")], r[col("robot_y")]) for r in res.rows]
    for k, r in enumerate(res.rows, start=1):
        assert r[col("crlb")] == pytest.approx(crlb_of_path(scn.source, path[:k + 1], scn.bearing_std), rel=1e-9)


def test_the_graph_bound_is_the_estimators_where_odometry_dominates():
    """With bearings of +-0.01 deg the odometry limits the estimate: the run's graph at the
    truth (uncertain positions) bounds it, the known-position CRLB is ~10 x too small. Over 8
    runs the sum of (error / bound)^2 is inside the two-sided 99.9 % band of chi^2(8) (the
    most dispersed case of a 2-D error over the trace of its covariance; an isotropic one is
    chi^2(16) / 2, inside the same band) for the graph bound, far above it for the other."""
    scn = load_scenario("paper-2016").with_(name="precise", bearing_bound_deg=0.01, bearing_noise="gaussian")
    col = COLUMNS.index
    runs = [simulate_run(RunSpec(scn, "identification-d", "graph", i, 0, 30)) for i in range(8)]
    err = np.array([r.rows[-1][col("error")] for r in runs])
    graph = np.array([r.graph_bound for r in runs])
    known = np.array([r.rows[-1][col("crlb")] for r in runs])
    assert np.all(graph >= known * (1 - 1e-9)) and np.median(graph / known) > 5
    lo, hi = chi2_quantile(0.0005, 8), chi2_quantile(0.9995, 8)
    assert lo <= float(np.sum((err / graph) ** 2)) <= hi
    assert float(np.sum((err / known) ** 2)) > hi
    # paper-2016's odometry is negligible against +-10 deg bearings: the two bounds agree
    r = simulate_run(RunSpec(load_scenario("paper-2016"), "identification-d", "graph", 0, 0, 12))
    assert 1.0 - 1e-9 <= r.graph_bound / r.rows[-1][col("crlb")] < 1.05


def test_the_summary_reports_both_bounds(tmp_path):
    scn = load_scenario("paper-2016").with_(name="precise", bearing_bound_deg=0.01)
    res = compare(scn, runs=2, steps=8, strategies="identification-d", out=tmp_path, figures=False)
    e = res.summary["strategies"]["identification-d"]
    assert e["graph_bound"] > 1.5 * e["crlb"] and e["crlb_ratio"] > 1.5 * e["graph_bound_ratio"]
    md = (tmp_path / "summary.md").read_text()
    assert "RMSE/√trCRLB known positions" in md and "RMSE/√trCRLB graph at truth" in md
    assert "crlb" in (tmp_path / "runs.csv").read_text().splitlines()[0]


def test_true_path_follows_commands_without_motion_noise():
    scn = load_scenario("paper-2016").with_(step_rel_bound=0.0, heading_bound_deg=0.0)
    res = simulate_run(RunSpec(scn, "identification-d", "implicit", 0, 0, 12))
    col = COLUMNS.index
    u = np.array(scn.start)
    for r in res.rows:
        u = u + scn.step * np.array([math.cos(r[col("heading")]), math.sin(r[col("heading")])])
        assert (r[col("robot_x")], r[col("robot_y")]) == pytest.approx(tuple(u), abs=1e-12)


def test_no_guard_never_warms_up():
    """The guard's warm-up binds a plan on an estimate in the graph: fleet-3's three robots
    round the source enter it with their first bearings, before the warm-up's 10; a lone
    robot (paper-2016) does not plan its 12 first steps on the estimate before it enters
    (identification-d, unguarded: graphs.policy). Guard off: no warm-up."""
    from pathlib import Path

    fleet = load_scenario(Path(__file__).resolve().parents[1] / "examples/scenarios/fleet-3.toml")
    col = COLUMNS.index
    for est in ("implicit", "graph"):
        on = simulate_run(RunSpec(fleet, "uncertainty-d", est, 0, 0, 12, guard=True))
        off = simulate_run(RunSpec(fleet, "uncertainty-d", est, 0, 0, 12, guard=False))
        assert "warmup" in {p[-1] for p in on.paths} and "plan" in {p[-1] for p in on.paths}
        assert "warmup" not in {p[-1] for p in off.paths}
    lone = simulate_run(RunSpec(load_scenario("paper-2016"), "uncertainty-d", "implicit", 0, 0, 12, guard=True))
    for prev, row in zip(lone.rows, lone.rows[1:]):
        assert row[col("mode")] not in ("plan", "warmup") or prev[col("observable")] == 1


def test_bootstrap_ci_is_seeded_and_brackets_the_statistic():
    x = np.random.default_rng(0).normal(size=200)
    a = bootstrap_ci(x, np.median, np.random.default_rng(5))
    b = bootstrap_ci(x, np.median, np.random.default_rng(5))
    assert a == b
    assert a[0] < np.median(x) < a[1]
    assert a[1] - a[0] < 0.5


def test_unknown_strategy_is_one_line_error_exit_1(tmp_path, capsys):
    out = tmp_path / "never"
    code = cli_main(["compare", "--strategies", "uncertainty-d,bogus", "--runs", "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert len(err.strip().splitlines()) == 1
    assert "unknown rule" in err and "bogus" in err
    assert not out.exists()


def test_bad_arguments_raise_config_error(tmp_path):
    with pytest.raises(ConfigError):
        parse_strategies("uncertainty-d,uncertainty-d")
    with pytest.raises(ConfigError):
        compare("paper-2016", runs=0, out=tmp_path)
    with pytest.raises(ConfigError):
        compare("paper-2016", runs=1, estimator="kalman", out=tmp_path)


def test_an_estimator_exception_is_recorded_not_fatal(monkeypatch):
    import robustloc.sim.compare_run as compare_run
    from robustloc.graphs.estimator import make_estimator

    class Exploding:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def update(self):
            if self.inner.step >= 3:
                raise IndexError("Requested variable 'x1' is not in this VectorValues.")
            return self.inner.update()

    monkeypatch.setattr(compare_run, "make_estimator", lambda kind, cfg: Exploding(make_estimator(kind, cfg)))
    res = simulate_run(RunSpec(load_scenario("paper-2016"), "circle", "graph", 0, 0, 8))
    col = COLUMNS.index
    assert len(res.rows) == 8                      # the run drives on blind to the end
    assert res.crash.startswith("step 3: IndexError")
    assert all(math.isnan(r[col("error")]) and r[col("mode")] == "estimator-crash" for r in res.rows[3:])


# --- paired claims ----------------------------------------------------------------------------

def _claims_on(ratio_of_run, runs=60, seed=0):
    """The claims on synthetic errors: identification-d lognormal, uncertainty-d = that x ratio_of_run(rng, n)."""
    from robustloc.sim.report import claims, paired_block

    rng = np.random.default_rng(seed)
    base = rng.lognormal(math.log(0.018), 0.5, (runs, 3))
    data = {"identification-d": {"error": base}, "uncertainty-d": {"error": base * ratio_of_run(rng, (runs, 3))}}
    block = paired_block(data, tuple(data), "identification-d", (1, 2, 3), np.random.default_rng(1))
    per = {s: {"family": s.partition("-")[0], "final_distance_ratio": 0.9, "final_distance_ci": [0.85, 0.95],
               "divergent_runs": 0} for s in data}
    per["uncertainty-d"]["paired"] = block["uncertainty-d"]
    summary = {"checkpoints": ["1", "2", "3"], "initial_range": 1.0, "baseline": "identification-d",
               "strategies": per, "runs": runs, "steps": 120, "step": 0.01, "path_length": 1.2, "alpha": 0.05}
    return claims(summary)


def test_claim_is_not_significant_on_overlapping_paired_data():
    # no systematic difference: each run's ratio scatters around 1 (as 0.0696 vs 0.0705 m once did)
    c = _claims_on(lambda rng, shape: np.exp(rng.normal(0.0, 0.3, shape)))
    x = c["uncertainty_d_beats_identification_d"]
    assert x["result"] == "not significant" and not x["holds"]
    assert x["median_ratio_ci"][0] < 1.0 < x["median_ratio_ci"][1]
    assert c["best_30_percent_lower"]["result"] != "holds"


def test_claim_holds_on_a_clear_paired_difference_and_fails_on_the_reverse():
    c = _claims_on(lambda rng, shape: np.exp(rng.normal(math.log(0.6), 0.1, shape)))
    x = c["uncertainty_d_beats_identification_d"]
    assert x["result"] == "holds" and x["median_ratio_ci"][1] < 0.7 and x["win_rate"] == 1.0
    assert c["best_30_percent_lower"]["result"] == "holds"
    c = _claims_on(lambda rng, shape: np.exp(rng.normal(math.log(1.5), 0.1, shape)))
    assert c["uncertainty_d_beats_identification_d"]["result"] == "does not hold"


def test_paired_summary_and_baseline_flag(tmp_path):
    res = compare("paper-2016", runs=3, steps=6, out=tmp_path, strategies="identification-d,uncertainty-d,straight",
                  baseline="straight", figures=False)
    s = res.summary
    assert s["baseline"] == "straight" and "paired" not in s["strategies"]["straight"]
    p = s["strategies"]["uncertainty-d"]["paired"]["6"]
    assert p["verdict"] in ("lower", "higher", "not significant") and 0 <= p["wilcoxon_p_holm"] <= 1
    # the paper's claims stay against identification-d
    assert "uncertainty_d_beats_identification_d" in s["claims"]
    with pytest.raises(ConfigError):
        compare("paper-2016", runs=2, steps=4, out=tmp_path, baseline="nonsense", figures=False)


# --- figures ----------------------------------------------------------------------------------

def test_every_map_panel_shows_the_source_and_the_start_east_right_north_up():
    import matplotlib.pyplot as plt

    from robustloc.sim.compare import CompareConfig, run_all
    from robustloc.sim.plots import trajectories_figure
    from robustloc.sim.report import arrays, summarise

    scn = load_scenario("paper-2016")
    # a short run: the paths cover a few cm, the source is 1 m away
    config = CompareConfig(scenario=scn, strategies=("identification-d", "straight"), runs=2, steps=4)
    results = run_all(config)
    fig = trajectories_figure(config, arrays(results, config.strategies, 2, 4), summarise(config, results, 0.0))
    try:
        panels = [ax for ax in fig.axes if ax.get_visible()]
        assert len(panels) == 2
        for ax in panels:
            (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
            for north, east in (scn.source, scn.start):
                assert x0 < east < x1 and y0 < north < y1
            assert "final range / initial" in ax.get_title()      # a ratio, not metres
        assert "east" in panels[-1].get_xlabel() and "north" in panels[0].get_ylabel()
        star = next(ln for ln in panels[0].get_lines() if ln.get_marker() == "*")
        assert (star.get_xdata()[0], star.get_ydata()[0]) == (scn.source[1], scn.source[0])
    finally:
        plt.close(fig)


def test_every_run_is_drawn_in_every_panel_and_a_collection_renders_as_its_lines(tmp_path):
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from robustloc.sim.compare import CompareConfig, run_all
    from robustloc.sim.plots import save_figure, trajectories_figure
    from robustloc.sim.report import arrays, summarise

    scn = load_scenario("paper-2016")
    config = CompareConfig(scenario=scn, strategies=("identification-d", "straight", "random"), runs=3, steps=6)
    results = run_all(config)
    data = arrays(results, config.strategies, 3, 6)
    fig = trajectories_figure(config, data, summarise(config, results, 0.0))
    panels = [ax for ax in fig.axes if ax.get_visible()]
    try:
        # the legend is the figure's, above the panels: in a panel it can cover the source
        assert [ax.get_legend() for ax in panels] == [None] * 3 and len(fig.legends) == 1
        assert [t.get_text() for t in fig.legends[0].get_texts()] == ["median-error run", "source x*", "start u₁"]
        for ax, s in zip(panels, config.strategies):
            (runs,) = [c for c in ax.collections if isinstance(c, LineCollection)]
            drawn = runs.get_segments()
            assert len(drawn) == 3
            for i, path in enumerate(drawn):
                assert np.allclose(path[1:, 0], data[s]["robot_y"][i, :, 0])       # east right
                assert np.allclose(path[1:, 1], data[s]["robot_x"][i, :, 0])       # north up
                assert tuple(path[0]) == (scn.start[1], scn.start[0])
    finally:
        plt.close(fig)
    # the same paths as Line2D and as one collection: the same pixels
    pngs = []
    for as_lines in (True, False):
        fig, ax = plt.subplots(figsize=(3, 3))
        paths = np.stack([data["random"]["robot_y"][:, :, 0], data["random"]["robot_x"][:, :, 0]], axis=-1)
        paths[1, 2:4] = np.nan                                                      # a gap, as a run without a pose
        if as_lines:
            for p in paths:
                ax.plot(p[:, 0], p[:, 1], color="C1", lw=0.6, alpha=0.3)
        else:
            ax.add_collection(LineCollection(paths, colors=["C1"], linewidths=0.6, alpha=0.3, capstyle="projecting",
                                             joinstyle="round"), autolim=False)
        ax.set_xlim(np.nanmin(paths[..., 0]) - 1e-3, np.nanmax(paths[..., 0]) + 1e-3)
        ax.set_ylim(np.nanmin(paths[..., 1]) - 1e-3, np.nanmax(paths[..., 1]) + 1e-3)
        pngs.append(save_figure(fig, tmp_path / f"{as_lines}.png").read_bytes())
    assert pngs[0] == pngs[1]


def test_a_paired_figure_of_too_few_runs_draws_its_medians_and_no_interval():
    import matplotlib.pyplot as plt

    from robustloc.sim.compare import CompareConfig, run_all
    from robustloc.sim.plots import paired_figure
    from robustloc.sim.report import summarise

    config = CompareConfig(scenario=load_scenario("paper-2016"), strategies=("identification-d", "straight"), runs=1,
                           steps=6)
    summary = summarise(config, run_all(config), 0.0)
    assert summary["strategies"]["straight"]["paired"]["6"]["median_ratio_ci"] == [None, None]
    for quantity in ("ratio", "difference"):
        fig = paired_figure(config, summary, quantity=quantity)
        try:
            (ax,) = fig.axes
            marks = [ln for ln in ax.get_lines() if ln.get_marker() not in ("None", None, "")]
            bars = [ln for ln in ax.get_lines() if len(ln.get_ydata()) == 2 and ln.get_ydata()[0] == ln.get_ydata()[1]]
            assert len(marks) == 3 and not bars            # a median a checkpoint, no interval
            assert "(none: 1 run, fewer than 6)" in ax.get_title()
        finally:
            plt.close(fig)


def test_a_crlb_figure_without_any_finite_bound_says_so_over_the_steps_run(tmp_path):
    import matplotlib.pyplot as plt

    from robustloc.sim.compare import CompareConfig, run_all
    from robustloc.sim.plots import crlb_figure
    from robustloc.sim.report import arrays, summarise

    # a source 1e7 m away after 6 steps of 1 cm: the bearings cannot localise it, no bound is finite
    (tmp_path / "far.toml").write_text('name = "far"\nsource = [0.0, 1e7]\n')
    config = CompareConfig(scenario=load_scenario(str(tmp_path / "far.toml")), strategies=("identification-d",),
                           runs=2, steps=6)
    results = run_all(config)
    data = arrays(results, config.strategies, 2, 6)
    assert not np.isfinite(data["identification-d"]["crlb"]).any()
    fig = crlb_figure(config, data, summarise(config, results, 0.0))
    try:
        for ax in fig.axes:
            assert ax.get_xlim() == (1.0, 6.0)
            assert any(t.get_text().startswith(("no finite bound", "no run observable")) for t in ax.texts)
    finally:
        plt.close(fig)


def test_a_saved_figure_is_drawn_once_after_its_layout(tmp_path, monkeypatch):
    import matplotlib.figure
    import matplotlib.pyplot as plt

    from robustloc.sim.plots import save_figure

    draws = []
    draw = matplotlib.figure.Figure.draw
    monkeypatch.setattr(matplotlib.figure.Figure, "draw", lambda self, r: (draws.append(1), draw(self, r))[1])
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    save_figure(fig, tmp_path / "f.png")
    assert len(draws) == 1 and (tmp_path / "f.png").stat().st_size > 0


def test_map_limits_keep_the_points_outside_the_paths():
    from robustloc.sim.plots import map_limits

    east, north = np.linspace(0, 0.05, 50), np.linspace(0, 0.02, 50)
    (x0, x1), (y0, y1) = map_limits(east, north, [(1.0, 0.0), (0.0, 0.0), (-2.0, 3.0)])
    assert x0 < -2.0 and x1 > 1.0 and y0 < 0.0 and y1 > 3.0
    assert x1 - x0 == pytest.approx(y1 - y0)           # equal scales


def test_compare_help_speaks_of_the_science(capsys):
    with pytest.raises(SystemExit):
        cli_main(["compare", "--help"])
    text = capsys.readouterr().out.lower()
    assert "paired" in text and "wilcoxon" in text and "--baseline" in text
    assert "issue" not in text and "goal" not in text
    assert "%%" not in text and "oracle-d" in text and "oracle-final-d" in text   # every name --strategies takes


def test_compare_console_line_names_the_claim_it_judges(tmp_path, capsys):
    # the one-line verdict is the summary's "at least 30 % lower" claim, not the paired test's
    out = tmp_path / "c"
    assert cli_main(["compare", "--runs", "2", "--steps", "8", "--strategies", "identification-d,posterior-d",
                     "--no-figures", "--out", str(out)]) == 0
    line = capsys.readouterr().out.splitlines()[-1]
    claim = json.loads((out / "summary.json").read_text())["claims"]["best_30_percent_lower"]
    assert line.startswith("best uncertainty-aware rule: posterior-d")
    # eight steps of 1 cm from 1 m: posterior-d diverges in both runs, but the source never enters and
    # a fallback chooses every heading, which says nothing of its criterion; the line gives the
    # verdict with its reason
    assert claim["result"] == "not testable" and claim["holds"] is None
    assert claim["why"] == "no uncertainty-aware rule planned on its criterion in any run: a fallback chose every heading"
    assert line.endswith(f"; any rule at least 30 % lower (CI upper end <= 0.70, p (Holm) < 0.05, no divergent run): "
                         f"not testable ({claim['why']})")


def test_seeds_take_ranges():
    from robustloc.sim.compare import MAX_SEEDS, _seed_list

    assert _seed_list("0-3") == (0, 1, 2, 3) and _seed_list("7, 0-1") == (7, 0, 1) and _seed_list("4-4") == (4,)
    assert _seed_list("2,5") == (2, 5) and _seed_list("-1") == (-1,)      # refused by the config: non-negative
    with pytest.raises(ConfigError, match="range '3-1' is empty"):
        _seed_list("3-1")
    with pytest.raises(ConfigError, match=r"integers or ranges \(0,1,2 or 0-2\), got '0-x'"):
        _seed_list("0-x")
    # a huge range is refused before it is built (0-100000000 built a list of 10^8 seeds)
    assert len(_seed_list(f"0-{MAX_SEEDS - 1}")) == MAX_SEEDS
    with pytest.raises(ConfigError, match=f"more than {MAX_SEEDS} seeds \\('0-100000000'\\)"):
        _seed_list("0-100000000")
    with pytest.raises(ConfigError, match=f"more than {MAX_SEEDS}"):
        _seed_list(f"5000, 0-{MAX_SEEDS - 1}")
    with pytest.raises(ConfigError, match=f"{MAX_SEEDS + 1} seeds, more than {MAX_SEEDS}"):
        _seed_list(",".join(map(str, range(MAX_SEEDS + 1))))


def test_seeds_side_by_side(tmp_path, capsys):
    assert cli_main(["compare", "--runs", "2", "--steps", "5", "--seeds", "0,1", "--no-figures",
                     "--strategies", "identification-d,uncertainty-d", "--out", str(tmp_path)]) == 0
    md = (tmp_path / "seeds.md").read_text()
    assert "seed 0" in md and "seed 1" in md and "| uncertainty-d |" in md
    assert (tmp_path / "seed-0" / "summary.md").exists() and (tmp_path / "seed-1" / "runs.csv").exists()
    a = json.loads((tmp_path / "seeds.json").read_text())
    assert [s["seed"] for s in a] == [0, 1]
    assert cli_main(["compare", "--seeds", "0,x", "--out", str(tmp_path)]) == 1
    assert "--seeds" in capsys.readouterr().err


# --- the gate's restarts under heavy outliers -------------------------------------------------

def _half_outliers(tmp_path):
    path = tmp_path / "outliers-50.toml"
    path.write_text('name = "outliers-50"\noutlier_rate = 0.5\n')
    return path


def test_a_run_counts_the_gates_restarts_that_the_estimator_warns_of_elsewhere(tmp_path, caplog):
    """Outside a comparison (the service, a script) each restart of the estimator because the
    gate refused most new bearings is a warning; a comparison's run counts them instead, the
    same ones, and its rows are the same."""
    from robustloc.sim.compare_run import _simulate_run

    scn = load_scenario(str(_half_outliers(tmp_path)))
    spec = RunSpec(scn, "identification-d", "graph", 0, 0, scn.steps)
    caplog.set_level("WARNING", logger="robustloc.graphs.estimator")
    alone = _simulate_run(spec)
    warned = [r for r in caplog.records if getattr(r, "gate_restart", False)]
    assert alone.gate_restarts > 0 and len(warned) == alone.gate_restarts
    assert all(r.getMessage().startswith("the gate refused ") for r in warned)
    caplog.clear()
    counted = simulate_run(spec)
    assert not [r for r in caplog.records if getattr(r, "gate_restart", False)]
    assert counted.gate_restarts == alone.gate_restarts and counted.rows == alone.rows


def test_compare_with_heavy_outliers_says_the_gates_restarts_once_with_each_strategys_count(tmp_path, capfd, caplog):
    """``robustloc compare`` over two worker processes: no warning per restart (the workers'
    stderr), nor one per strategy: one line naming the strategies with their counts (the
    runs' own, as one process counts them), the same in summary.md, each strategy's count in
    summary.json; none with --quiet."""
    from robustloc.sim.compare import CompareConfig, run_all

    scenario = _half_outliers(tmp_path)
    strategies = ("identification-d", "straight")
    args = ["compare", "--scenario", str(scenario), "--runs", "3", "--jobs", "2", "--strategies", ",".join(strategies),
            "--no-figures"]
    caplog.set_level("WARNING", logger="robustloc")

    def said() -> list[str]:
        return [r.getMessage() for r in caplog.records if "the gate refused" in r.getMessage()]

    assert cli_main(args + ["--quiet", "--out", str(tmp_path / "quiet")]) == 0
    assert said() == [] and "the gate refused" not in capfd.readouterr().err
    assert cli_main(args + ["--out", str(tmp_path / "out")]) == 0
    assert "the gate refused" not in capfd.readouterr().err
    scn = load_scenario(str(scenario))
    results = run_all(CompareConfig(scenario=scn, strategies=strategies, runs=3, steps=scn.steps))
    counts = {}
    for s in strategies:
        n = [r.gate_restarts for r in results if r.spec.strategy == s]
        assert sum(n) > 0
        counts[s] = (sum(n), sum(1 for k in n if k))
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert {s: (e["gate_restarts"], e["gate_restart_runs"]) for s, e in summary["strategies"].items()} == counts
    groups: dict[tuple[int, int], list[str]] = {}
    for s, n in counts.items():
        groups.setdefault(n, []).append(s)
    text = ("the gate refused most new bearings and the estimate restarted from its records, in 2 of 2 strategies: "
            + "; ".join(f"{', '.join(names)} {n} times in {k} of 3 runs" for (n, k), names in groups.items()))
    assert said() == [f"outliers-50: {text}"] * 2   # the CLI's comparison, then this one's (the same runs)
    md = (tmp_path / "out" / "summary.md").read_text()
    assert md.count("the gate refused") == 1 and f"{text}." in md


def test_the_gates_restarts_are_said_once_grouping_the_strategies_with_the_same_counts():
    """Strategies with the same (restarts, runs with one, runs) are named together in merge
    order, the others each with their own; those without a restart are counted, not named."""
    from robustloc.sim.report import gate_restart_text

    assert gate_restart_text({"a": (0, 0, 4), "b": (0, 0, 4)}) is None
    assert gate_restart_text({"a": (6, 4, 4), "r": (0, 0, 4), "b": (1, 1, 4), "c": (6, 4, 4)}) == (
        "the gate refused most new bearings and the estimate restarted from its records, in 3 of 4 strategies: "
        "a, c 6 times in 4 of 4 runs; b 1 time in 1 of 4 runs")


@pytest.mark.parametrize("flag,value", [("--runs", "100000000000"), ("--steps", "1000000000"), ("--jobs", "100000")])
def test_huge_counts_are_refused_before_anything_is_built(tmp_path, capsys, flag, value):
    """--runs 10^11 built its task list until the machine's memory ran out (a GB in 15 s),
    --jobs 10^5 would spawn as many processes: refused in one line, nothing written."""
    out = tmp_path / "out"
    assert cli_main(["compare", flag, value, "--no-figures", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "must be at most" in err[0] and value in err[0], err
    assert not out.exists()
