"""The comparison's summary judges a claim only where the run can refute it; the baseline is
one of the strategies or none; --quiet; figures over missing estimates; scenario key errors."""

from __future__ import annotations

import csv
import json
import logging
import math
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from robustloc.cli import main as cli_main
from robustloc.errors import ConfigError
from robustloc.graphs.variance import chi2_quantile
from robustloc.sim.compare import compare
from robustloc.sim.report import MIN_SHAPE_PATH, claims, markdown, metre_decimals, paired_block, seeds_markdown, thirty_percent_line
from robustloc.scenario_files import NUMERIC_KEYS, TRUTH_KEYS, load_mission
from robustloc.sim.scenarios import load_scenario


def _summary(runs=60, path_length=1.2, circle_ci=(0.9, 1.0), spiral_ci=(0.4, 0.6), strategies=2, ratio=0.5, seed=0):
    """A summary as report.summarise writes it, on synthetic errors: identification-d lognormal,
    uncertainty-d (and strategies - 2 more) = that x ``ratio`` in every run; identification-d's
    final distance CI ``circle_ci``, the others' ``spiral_ci`` (x the initial range, 1 m)."""
    rng = np.random.default_rng(seed)
    base = rng.lognormal(math.log(0.018), 0.5, (runs, 3))
    data = {"identification-d": {"error": base}, "uncertainty-d": {"error": base * ratio}}
    for i in range(strategies - 2):
        data[f"straight-{i}"] = {"error": base * rng.lognormal(0.0, 0.3, (runs, 3))}
    block = paired_block(data, tuple(data), "identification-d", (1, 2, 3), np.random.default_rng(1))
    per = {s: {"family": s.partition("-")[0], "final_distance_ratio": sum(spiral_ci) / 2,
               "final_distance_ci": list(spiral_ci), "divergent_runs": 0} for s in data}
    per["identification-d"].update(final_distance_ratio=sum(circle_ci) / 2, final_distance_ci=list(circle_ci))
    for s, b in block.items():
        per[s]["paired"] = b
    return {"checkpoints": ["1", "2", "3"], "initial_range": 1.0, "baseline": "identification-d", "strategies": per,
            "runs": runs, "steps": round(path_length / 0.01), "step": 0.01, "path_length": path_length, "alpha": 0.05}


def test_shape_claims_need_six_runs_and_a_path_that_could_leave_the_circle():
    ok = claims(_summary(runs=6))
    assert ok["identification_d_circles"]["result"] == "holds"
    assert claims(_summary(runs=6, circle_ci=(1.4, 1.6)))["identification_d_circles"]["result"] == "does not hold"
    for c in (claims(_summary(runs=5)), claims(_summary(path_length=0.6))):
        x = c["identification_d_circles"]
        assert x["result"] == "not testable" and x["holds"] is None and x["why"]
    assert "fewer than 6" in claims(_summary(runs=5))["identification_d_circles"]["why"]
    assert "shorter than 0.66" in claims(_summary(path_length=0.6))["identification_d_circles"]["why"]
    # the criterion: a tangent straight line of MIN_SHAPE_PATH ends exactly at the band's edge
    assert math.hypot(1.0, MIN_SHAPE_PATH) == pytest.approx(1.2)


@pytest.mark.parametrize("ci, result", [((0.9, 1.0), "holds"), ((1.3, 1.5), "does not hold"),
                                        ((0.5, 0.7), "does not hold"), ((1.1, 1.3), "not significant")])
def test_circle_claim_is_judged_by_the_ci_of_its_mean_distance(ci, result):
    x = claims(_summary(runs=6, circle_ci=ci))["identification_d_circles"]
    assert x["result"] == result and x["holds"] == {"holds": True, "does not hold": False}.get(result)
    assert "bootstrap CI" in x["test"]
    assert (x.get("why") is None) == (result != "not significant")
    assert result != "not significant" or "reaches both inside and outside 0.8–1.2" in x["why"]


@pytest.mark.parametrize("ci, result", [((0.4, 0.6), "holds"), ((0.85, 1.0), "does not hold"),
                                        ((0.7, 0.9), "not significant")])
def test_spiral_claim_is_judged_by_the_ci_of_its_mean_distance(ci, result):
    x = claims(_summary(runs=6, spiral_ci=ci))["uncertainty_d_spirals_in"]
    assert x["result"] == result and "below 0.8" in x["test"]


def _thirty_percent(ratio_of_run, runs=30, seed=0, divergent=0):
    """The "30 % lower" and error claims on one checkpoint of synthetic errors: identification-d
    lognormal, uncertainty-d = that x ratio_of_run(rng, runs)."""
    return _thirty_percent_of({"uncertainty-d": ratio_of_run}, runs, seed, {"uncertainty-d": divergent})


def _thirty_percent_of(ratios: dict, runs=30, seed=0, divergent=None):
    """The claims of several uncertainty-aware rules, each rule's errors = identification-d's x
    ``ratios[rule](rng, shape)``, its divergent runs ``divergent[rule]`` (default 0)."""
    rng = np.random.default_rng(seed)
    base = rng.lognormal(math.log(0.018), 0.5, (runs, 1))
    data = {"identification-d": {"error": base}} | {s: {"error": base * f(rng, (runs, 1))} for s, f in ratios.items()}
    block = paired_block(data, tuple(data), "identification-d", (1,), np.random.default_rng(seed + 1))
    per = {s: {"family": s.partition("-")[0], "final_distance_ratio": 0.9, "final_distance_ci": [0.85, 0.95],
               "divergent_runs": (divergent or {}).get(s, 0)} for s in data}
    for s in ratios:
        per[s]["paired"] = block[s]
    return claims({"checkpoints": ["1"], "initial_range": 1.0, "baseline": "identification-d", "strategies": per,
                   "runs": runs, "steps": 120, "step": 0.01, "path_length": 1.2, "alpha": 0.05})


def _lognormal(median, sigma):
    return lambda rng, shape: rng.lognormal(math.log(median), sigma, shape)


def test_thirty_percent_claim_holds_fails_or_is_undecided_by_its_ci():
    assert _thirty_percent(_lognormal(0.5, 0.1))["best_30_percent_lower"]["result"] == "holds"
    # clearly lower than identification-d, but clearly not 30 % lower: refuted by the CI above 0.70
    x = _thirty_percent(_lognormal(0.85, 0.05))["best_30_percent_lower"]
    assert x["result"] == "does not hold" and x["median_ratio_ci"][0] > 0.70 and "above 0.70" in x["why"]
    # the reviewer's case: median about 0.8 with a CI from below 0.70 to about 1: the data cannot refute it
    x = _thirty_percent(_lognormal(0.8, 0.5), seed=1)["best_30_percent_lower"]
    assert x["median_ratio_ci"][0] < 0.70 < x["median_ratio"] and x["result"] == "not significant"
    assert x["holds"] is None and "both sides of 0.70" in x["why"] and "Wilcoxon" in x["test"]
    # a divergent run is observed: no divergent run is refuted whatever the ratio
    assert _thirty_percent(_lognormal(0.5, 0.1), divergent=1)["best_30_percent_lower"]["result"] == "does not hold"


def test_thirty_percent_claim_holds_when_any_rule_passes_not_only_the_best_point_estimate():
    # the reviewer's case: posterior-d has the smaller median ratio but a CI reaching 0.70,
    # uncertainty-d a CI well below it: the claim holds, for uncertainty-d
    rules = {"uncertainty-d": _lognormal(0.5, 0.1), "posterior-d": _lognormal(0.45, 1.0)}
    x = _thirty_percent_of(rules)["best_30_percent_lower"]
    r = x["rules"]
    assert r["posterior-d"]["median_ratio"] < r["uncertainty-d"]["median_ratio"]
    assert r["posterior-d"]["result"] == "undecided" and r["posterior-d"]["median_ratio_ci"][1] > 0.70
    assert x["result"] == "holds" and x["holds"] is True and x["passing"] == ["uncertainty-d"]
    assert x["best"] == "uncertainty-d" and x["median_ratio"] == r["uncertainty-d"]["median_ratio"]
    assert "any rule passes" in x["test"]
    line = thirty_percent_line(x, "1")
    for name in rules:
        assert f"{name} {r[name]['median_ratio']:.3f} [{r[name]['median_ratio_ci'][0]:.3f}," in line
    assert line.count("**passes**") == 1
    assert "**holds** (uncertainty-d passes)" in line
    # one refuted (a divergent run), one undecided: not significant, with the undecided rule's reason
    x = _thirty_percent_of(rules, divergent={"uncertainty-d": 1})["best_30_percent_lower"]
    assert x["result"] == "not significant" and x["passing"] == [] and x["best"] == "posterior-d"
    assert x["rules"]["uncertainty-d"]["result"] == "refuted" and "posterior-d: the CI" in x["why"]
    assert "uncertainty-d" not in x["why"]
    # does not hold only when every rule is refuted, each by its own reason
    x = _thirty_percent_of({"uncertainty-d": _lognormal(0.5, 0.1), "posterior-d": _lognormal(0.9, 0.05)},
                           divergent={"uncertainty-d": 2})["best_30_percent_lower"]
    assert x["result"] == "does not hold" and x["holds"] is False
    assert "uncertainty-d: 2 divergent run(s)" in x["why"] and "posterior-d: the CI" in x["why"]
    assert "wholly above 0.70" in x["why"]


def test_thirty_percent_claim_finds_a_passing_rule_the_best_point_estimate_hides():
    """Power over 100 seeds of 30 runs: uncertainty-d truly 0.5 x identification-d (spread 0.15),
    posterior-d 0.45 x with a wide spread. Judging only the rule with the best point estimate
    leaves the claim undecided whenever that is posterior-d; judging every rule, it holds in
    (almost) every seed."""
    rules = {"uncertainty-d": _lognormal(0.5, 0.15), "posterior-d": _lognormal(0.45, 1.2)}
    xs = [_thirty_percent_of(rules, seed=s)["best_30_percent_lower"] for s in range(100)]
    hidden = sum(1 for x in xs if min(x["rules"], key=lambda s: x["rules"][s]["median_ratio"]) == "posterior-d"
                 and x["rules"]["posterior-d"]["result"] != "passes")
    assert hidden >= 20             # the old choice would have said "not significant" there
    assert sum(x["result"] == "holds" for x in xs) >= 95
    assert all("uncertainty-d" in x["passing"] for x in xs if x["result"] == "holds")


def test_thirty_percent_claim_with_two_rules_at_the_boundary_rarely_decides():
    """Negative control: two rules each with a true median ratio of 0.70 (their own noise, the
    same baseline), 100 seeds of 30 runs. Each rule's CI end at 0.70 is a one-sided 2.5 % test,
    so "holds" (either passes) comes out in at most about 2 x 2.5 % of the seeds; "does not hold"
    needs both refuted, rarer still. More than 15 of 100 at a rate of 5 % has probability < 1e-4."""
    rules = {"uncertainty-d": _lognormal(0.70, 0.3), "posterior-d": _lognormal(0.70, 0.3)}
    results = [_thirty_percent_of(rules, seed=s)["best_30_percent_lower"]["result"] for s in range(100)]
    assert results.count("holds") <= 15 and results.count("does not hold") <= 15
    assert results.count("not significant") >= 70


def _binomial_tail(k: int, n: int, p: float) -> float:
    """P(X >= k), X ~ Binomial(n, p)."""
    return sum(math.comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(k, n + 1))


def test_claims_decide_no_more_often_than_their_level_at_the_boundary():
    """Negative control over 100 seeds of 30 synthetic runs: with no effect (ratio about 1) the
    error claim holds, and with the true median ratio at 0.70 the 30 % claim holds or does not
    hold, each in at most about 2.5 % of the seeds (a one-sided side of a 95 % test). More than
    15 of 100 has probability below 1e-4 at 5 %; judging the point estimate (half the seeds
    above 0.70) fails it."""
    seeds = 100
    assert _binomial_tail(16, seeds, 0.05) < 1e-4
    null = [_thirty_percent(_lognormal(1.0, 0.3), seed=s)["uncertainty_d_beats_identification_d"]["result"]
            for s in range(seeds)]
    edge = [_thirty_percent(_lognormal(0.70, 0.3), seed=s)["best_30_percent_lower"]["result"] for s in range(seeds)]
    assert null.count("holds") <= 15 and null.count("does not hold") <= 15
    assert edge.count("holds") <= 15 and edge.count("does not hold") <= 15
    assert edge.count("not significant") >= 70


def test_error_claims_need_the_runs_at_which_holm_can_reach_five_percent():
    # every run 50 % lower: with 8 runs and Holm over 2 strategies the test can and does say so,
    # over 11 it cannot (smallest adjusted p 11 x 2/256 > 0.05): not testable, not "not significant"
    few = claims(_summary(runs=8, strategies=3))["uncertainty_d_beats_identification_d"]
    assert few["result"] == "holds" and few["wilcoxon_p_holm"] < 0.05
    many = claims(_summary(runs=8, strategies=12))["uncertainty_d_beats_identification_d"]
    assert many["result"] == "not testable" and "Holm-adjusted over 11" in many["why"]
    assert many["wilcoxon_p_holm"] >= 0.05
    assert claims(_summary(runs=10, strategies=12))["uncertainty_d_beats_identification_d"]["result"] == "holds"


def test_a_three_step_run_judges_no_claim(tmp_path):
    assert cli_main(["compare", "--runs", "1", "--steps", "3", "--strategies", "identification-d", "--no-figures",
                     "--quiet", "--out", str(tmp_path)]) == 0
    md = (tmp_path / "summary.md").read_text()
    assert "identification-d circles the source" in md and "**not testable**" in md
    assert "**holds**" not in md and "**does not hold**" not in md
    assert "1 run x 3 steps" in md and "1 runs" not in md
    c = json.loads((tmp_path / "summary.json").read_text())["claims"]["identification_d_circles"]
    assert c["result"] == "not testable" and c["holds"] is None


def test_thirty_percent_claim_with_too_few_runs_to_pass_still_refutes_what_the_runs_refute(tmp_path):
    """Two rules (7 runs needed for a Holm-adjusted p < 0.05 over 2): with fewer no rule can
    pass, but a divergent run refutes its rule at any number of runs, and a CI wholly above
    0.70 from 6 runs (with 5 the range of the runs covers their median only with probability
    1 - 2^-4 < 95 %). The claim does not hold when every rule is refuted, else is not
    testable, naming what is refuted; an open rule gets its numbers, no part."""
    rules = {"uncertainty-d": _lognormal(0.9, 0.02), "posterior-d": _lognormal(0.5, 0.1)}
    x = _thirty_percent_of(rules, runs=5, divergent={"posterior-d": 1})["best_30_percent_lower"]
    assert x["result"] == "not testable" and x["holds"] is None and x["passing"] == []
    assert x["why"].startswith("5 runs, fewer than 7")
    assert "refuted whatever the runs: posterior-d: 1 divergent run(s); not refuted: uncertainty-d" in x["why"]
    r = x["rules"]
    assert r["posterior-d"]["result"] == "refuted" and r["uncertainty-d"]["result"] == "not testable"
    assert list(r["uncertainty-d"]["median_ratio_ci"]) == [None, None] and "why" not in r["uncertainty-d"]
    assert r["uncertainty-d"]["median_ratio"] > 0.70
    assert x["best"] == "uncertainty-d"   # the fewest divergent runs
    claim = thirty_percent_line(x, "1").partition(" Test: ")[0]
    assert "posterior-d 0." in claim and "1 divergent: refuted (1 divergent run(s))" in claim
    assert claim.count("refuted (") == 1 and "passes" not in claim.partition("[CI]: ")[2]
    assert claim.endswith(f"**not testable** ({x['why']}).")
    # six runs: the CI refutes uncertainty-d too, and with every rule refuted the claim does not hold
    x = _thirty_percent_of(rules, runs=6, divergent={"posterior-d": 1})["best_30_percent_lower"]
    assert x["result"] == "does not hold" and x["holds"] is False
    assert {v["result"] for v in x["rules"].values()} == {"refuted"} and "wholly above 0.70" in x["why"]
    # every rule divergent in every run of a real three-run comparison, but no rule ever planned on
    # its criterion (3 steps: the source never enters, a fallback chose every heading): the
    # divergent runs are the fallback's, so they refute no criterion, and the claim is not testable
    res = compare("paper-2016", runs=3, steps=3, strategies="identification-d,uncertainty-d,posterior-d", out=tmp_path,
                  figures=False)
    x = res.summary["claims"]["best_30_percent_lower"]
    assert all(v["divergent_runs"] == 3 for v in x["rules"].values())
    assert all(res.summary["strategies"][s]["planned_runs"] == 0 for s in x["rules"])
    assert res.summary["strategies"]["identification-d"]["planned_runs"] >= 1   # its criterion needs no estimate
    assert x["result"] == "not testable" and x["holds"] is None
    assert x["why"] == "no uncertainty-aware rule planned on its criterion in any run: a fallback chose every heading"
    assert {v["result"] for v in x["rules"].values()} == {"not testable"}
    md = next(ln for ln in (tmp_path / "summary.md").read_text().splitlines() if "at least 30 % better" in ln)
    assert "**not testable**" in md and md.count("3 divergent: not testable (it never planned on its criterion") == 2
    # one rule that planned beside one that never did: only the first is judged (refuted by its divergent run)
    planned = _thirty_percent_of(rules, runs=6, divergent={"posterior-d": 1})["best_30_percent_lower"]["rules"]
    from robustloc.sim.report import thirty_percent_claim
    y = thirty_percent_claim({"posterior-d": (planned["posterior-d"] | {"verdict": "not significant"}, 1, 6),
                              "uncertainty-d": (planned["uncertainty-d"] | {"verdict": "not significant"}, 1, 0)},
                             0.05, 6, None)
    assert y["rules"]["posterior-d"]["result"] == "refuted" and y["rules"]["uncertainty-d"]["result"] == "not testable"
    assert y["result"] == "not significant" and "uncertainty-d: it never planned on its criterion" in y["why"]
    # with rules that do not diverge (40 steps), the same three runs decide nothing
    compare("paper-2016", runs=3, steps=40, strategies="identification-d,uncertainty-d,posterior-d", out=tmp_path,
            figures=False)
    md = next(ln for ln in (tmp_path / "summary.md").read_text().splitlines() if "at least 30 % better" in ln)
    claim = md.partition(" Test: ")[0]
    assert "**not testable** (3 runs, fewer than 7: the fewest at which the exact two-sided signed-rank test, " \
           "Holm-adjusted over 2 strategies can reach p < 0.05, its smallest p being 2 x 2^(1-n)" in claim, claim


def test_oracle_claim_is_not_testable_with_three_runs(tmp_path):
    res = compare("paper-2016", runs=3, steps=4, strategies="identification-d,oracle-d", out=tmp_path, figures=False)
    md = (tmp_path / "summary.md").read_text()
    assert "smaller info bound than oracle-d: **not testable** (3 runs, fewer than 6" in md
    assert res.summary["baseline"] == "identification-d"


def test_a_baseline_not_among_the_strategies_is_refused_before_any_run(tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(ConfigError, match="baseline posterior-d is not among the strategies"):
        compare("paper-2016", runs=1, steps=3, strategies="identification-d", baseline="posterior-d", out=out)
    assert cli_main(["compare", "--runs", "1", "--steps", "3", "--strategies", "posterior-d,lookahead-d",
                     "--baseline", "identification-d", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert "not among the strategies" in err and "\n" not in err
    assert not out.exists()


def test_without_the_default_baseline_nothing_is_paired_and_the_summary_says_so(tmp_path):
    res = compare("paper-2016", runs=1, steps=3, strategies="posterior-d", out=tmp_path, figures=False)
    assert res.summary["baseline"] is None
    assert json.loads((tmp_path / "summary.json").read_text())["baseline"] is None
    md = (tmp_path / "summary.md").read_text()
    assert "## No paired comparison" in md and "--baseline" in md and "Paired against" not in md


def test_seed_and_seeds_together_are_refused(tmp_path, capsys):
    out = tmp_path / "never"
    assert cli_main(["compare", "--seeds", "0,1", "--seed", "5", "--runs", "1", "--steps", "3", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert "--seed and --seeds" in err and "\n" not in err
    assert not out.exists()


@pytest.mark.parametrize("seeds, message", [("", "no seed given"), (",", "no seed given"),
                                            ("1,2,1", "seed 1 twice")])
def test_an_empty_or_repeated_seed_list_is_named_so(tmp_path, capsys, seeds, message):
    # an empty --seeds was refused as "seeds must be distinct, got ()"
    out = tmp_path / "never"
    assert cli_main(["compare", "--seeds", seeds, "--runs", "1", "--steps", "3", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not out.exists()


def _compare_stderr(tmp_path, *flags) -> str:
    scenario = tmp_path / "outliers.toml"
    scenario.write_text("outlier_rate = 0.6\n")
    cmd = [sys.executable, "-m", "robustloc.cli", "compare", "--scenario", str(scenario), "--runs", "2", "--steps",
           "40", "--strategies", "posterior-d", "--no-figures", "--out", str(tmp_path / "out"), *flags]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc.stderr


def test_quiet_keeps_estimator_warnings_off_stderr_in_workers_too(tmp_path):
    # the scenario makes the estimator's gate restart, which the comparison warns of once (shown
    # without --quiet) ...
    assert re.search(r"WARNING robustloc.sim.compare: outliers: the gate refused .* in 1 of 1 strategies: "
                     r"posterior-d \d+ times? in \d of 2 runs$", _compare_stderr(tmp_path), re.M)
    # ... and --quiet keeps them off stderr, in process and in spawned workers
    assert "WARNING" not in _compare_stderr(tmp_path, "--quiet")
    assert "WARNING" not in _compare_stderr(tmp_path, "--quiet", "--jobs", "2")


def test_project_log_level_lets_errors_through(caplog):
    from robustloc.sim.compare import _worker_init, project_log_level

    log = logging.getLogger("robustloc.sim.somewhere")
    with caplog.at_level(logging.DEBUG), project_log_level(logging.ERROR):
        log.warning("hidden")
        log.error("shown")
    assert [r.getMessage() for r in caplog.records] == ["shown"]
    assert logging.getLogger("robustloc").level == logging.NOTSET        # restored
    try:
        _worker_init(logging.ERROR)
        assert logging.getLogger("robustloc").getEffectiveLevel() == logging.ERROR
    finally:
        logging.getLogger("robustloc").setLevel(logging.NOTSET)


def test_error_figure_over_missing_estimates_warns_nothing_and_draws_gaps():
    import matplotlib.pyplot as plt

    from robustloc.sim.compare import CompareConfig
    from robustloc.sim.plots import error_figure

    config = CompareConfig(scenario=load_scenario("paper-2016"), strategies=("identification-d", "posterior-d"),
                           runs=3, steps=5)
    err = np.array([[np.inf, 0.3, 0.2, 0.1, 0.05], [np.inf, np.inf, 0.2, 0.1, 0.05], [0.5, 0.4, 0.3, 0.2, 0.1]])
    data = {s: {"error": err.copy()} for s in config.strategies}
    summary = {"baseline": "identification-d", "checkpoints": ["2", "3", "5"],
               "strategies": {s: {"median_error": {"5": 0.05}} for s in config.strategies}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = error_figure(config, data, summary)
    try:
        line = next(ln for ln in fig.axes[0].get_lines() if "baseline" in str(ln.get_label()))
        y = np.asarray(line.get_ydata(), dtype=float)
        # step 1: two of three runs have no estimate, the median is unobservable (a gap); step 2:
        # one of three, the median is the middle run's 0.4; then the ordinary median
        assert math.isnan(y[0]) and y[1:].tolist() == [0.4, 0.2, 0.1, 0.05]
    finally:
        plt.close(fig)


@pytest.mark.parametrize("strategies", ["posterior-d", "identification-d"])
def test_figures_of_a_comparison_with_nothing_paired_warn_nothing(tmp_path, strategies):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = compare("paper-2016", runs=1, steps=3, strategies=strategies, out=tmp_path)
    # without a baseline (posterior-d alone) no paired.png / difference.png: nothing to pair with
    assert len(res.figures) == (5 if strategies == "identification-d" else 3)
    assert all(p.stat().st_size > 10_000 for p in res.figures)


BAD_VALUES = {"step": 0, "step_rel_bound": 1.5, "heading_bound_deg": 400, "bearing_bound_deg": 400,
              "bearing_dof": 2, "outlier_rate": 1, "model_sigma": -1, "start_heading_deg": 1e308,
              "compass_bias_deg": -200, "bearing_noise_scale": 0, "bearing_bias_deg": 181, "outlier_burst": 0,
              "step_scale_error": 0.6, "heading_drift_deg": -11, "bearing_lag_steps": -0.5}


@pytest.mark.parametrize("key", list(NUMERIC_KEYS))
def test_every_numeric_scenario_key_is_checked_in_the_unit_written(tmp_path, key):
    lo, lo_ok, hi, hi_ok, unit = NUMERIC_KEYS[key]
    extra = 'bearing_noise = "student-t"\n' if key == "bearing_dof" else ""
    path = tmp_path / "s.toml"
    path.write_text(f"{key} = {BAD_VALUES[key]!r}\n{extra}")
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    text = str(exc.value)
    assert f"scenario file {path}: {key} must be" in text and f"got {BAD_VALUES[key]!r}" in text
    assert (unit in text) and "BearingNoise" not in text and "EstimatorConfig" not in text and "\n" not in text
    # the service reads the same file's mission keys the same way (and never the truth's)
    if key in TRUTH_KEYS:
        load_mission(path)
    else:
        with pytest.raises(ConfigError, match=f"scenario file .*: {key} must be"):
            load_mission(path)
    # the edges the range allows load
    for edge in [v for v, ok in ((lo, lo_ok), (hi, hi_ok)) if ok and math.isfinite(v)]:
        path.write_text(f"{key} = {edge!r}\n{extra}")
        assert getattr(load_scenario(path), key) == edge


def test_a_scenario_built_in_code_names_the_key_too():
    with pytest.raises(ConfigError, match=r"scenario 'paper-2016': bearing_bound_deg must be in \(0, 77.9\] deg, got 0"):
        load_scenario("paper-2016").with_(bearing_bound_deg=0)


def test_a_heading_bound_past_the_odometry_models_is_refused_wherever_it_is_set(tmp_path):
    from robustloc.graphs.mission import MAX_HEADING_BOUND_DEG, MissionModel
    from robustloc.sim.params import default_params

    paper = load_scenario("paper-2016")
    assert paper.with_(heading_bound_deg=MAX_HEADING_BOUND_DEG).heading_bound_deg == MAX_HEADING_BOUND_DEG
    wide = MAX_HEADING_BOUND_DEG + 0.1
    bound = rf"heading_bound_deg must be in \[0, {MAX_HEADING_BOUND_DEG:g}\] deg"
    with pytest.raises(ConfigError, match=rf"mission 'm': {bound} \(the odometry model's heading error is measured"):
        MissionModel(name="m", heading_bound_deg=wide)
    with pytest.raises(ConfigError, match=r"scenario 'paper-2016': heading_bound_deg must be in"):
        paper.with_(heading_bound_deg=wide)
    path = tmp_path / "hdg.toml"
    path.write_text(f"heading_bound_deg = {wide}\n")
    for read in (load_scenario, load_mission):     # the simulator's and the service's reader
        with pytest.raises(ConfigError, match=bound):
            read(path)
    # the SITL's PARAM_SET range of its simulated heading error is the same
    hdg = {p.name: p for p in default_params(paper, 1)}["SIM_HDG_ERR"]
    assert (hdg.minimum, hdg.maximum) == (0.0, MAX_HEADING_BOUND_DEG)


def test_only_a_journals_recorded_mission_read_for_a_replay_keeps_a_heading_bound_past_the_limit():
    """from_mapping(heading_limit=False), as replay and export read a journal's mission: a
    finite bound past the limit is kept (beyond_heading_limit says so), every other check
    holds; the default refuses it as any mission."""
    from robustloc.graphs.mission import MAX_HEADING_BOUND_DEG, MissionModel

    wide = {"heading_bound_deg": MAX_HEADING_BOUND_DEG + 5, "bearing_bound_deg": 5.0}
    kept = MissionModel.from_mapping(wide, "m", heading_limit=False)
    assert kept.heading_bound_deg == MAX_HEADING_BOUND_DEG + 5 and kept.beyond_heading_limit and kept.bearing_bound_deg == 5.0
    assert kept.motion_noise.heading_bound == pytest.approx(math.radians(MAX_HEADING_BOUND_DEG + 5))
    assert not MissionModel.from_mapping({"heading_bound_deg": MAX_HEADING_BOUND_DEG}, "m").beyond_heading_limit
    with pytest.raises(ConfigError, match="heading_bound_deg must be in"):
        MissionModel.from_mapping(wide, "m")
    for bad in ({"heading_bound_deg": math.inf}, {"heading_bound_deg": -1.0}, {"heading_bound_deg": True},
                {**wide, "bearing_bound_deg": 90.0}, {**wide, "sensor_frame": "up"}):
        with pytest.raises(ConfigError):
            MissionModel.from_mapping(bad, "m", heading_limit=False)


#: the heading-bound test's runs at the limit, with the exact model and the first-order one,
#: and its levels: chi-square p-values of the NEES sum (robustloc.sim.stats.nees_test) below
#: which the runs are called overconfident / underconfident (docs/testing.md: the
#: false-alarm rates they give)
HEADING_RUNS_EXACT, HEADING_RUNS_FIRST = 20, 25
HEADING_P_OVER, HEADING_P_UNDER = 1e-3, 1e-6


def _first_order_motion(monkeypatch) -> None:
    """MotionNoise as it was: the commanded step as the mean, stds r sigma_rel and r b/sqrt(3)."""
    from robustloc.graphs.models import MotionNoise
    monkeypatch.setattr(MotionNoise, "mean_step_scale", property(lambda self: 1.0))
    monkeypatch.setattr(MotionNoise, "along_rel_std", property(lambda self: self.step_rel_std))
    monkeypatch.setattr(MotionNoise, "cross_rel_std", property(lambda self: self.heading_std))


@pytest.mark.slow
def test_the_odometry_model_is_consistent_at_the_heading_bound_limit_and_the_first_order_one_is_not(
        tmp_path, monkeypatch):
    """The measurement behind MAX_HEADING_BOUND_DEG (docs/estimator.md): identification-d's
    final NEES over 20 runs at the limit is neither overconfident (p_over of the chi-square
    sum >= 1e-3) nor underconfident (p_under >= 1e-6); with the first-order model of the
    motion (the commanded step as the mean, MotionNoise patched here only) 25 runs there are
    overconfident (p_over < 1e-3). A random stream fails it in about 1.4e-4 of cases
    (docs/testing.md)."""
    import robustloc.graphs.mission as mission

    at = load_scenario("paper-2016").with_(name="at", heading_bound_deg=mission.MAX_HEADING_BOUND_DEG)
    exact = compare(at, runs=HEADING_RUNS_EXACT, strategies="identification-d", figures=False, out=tmp_path / "exact")
    test = exact.summary["strategies"]["identification-d"]["nees_test"]
    assert test["n"] == HEADING_RUNS_EXACT and test["p_over"] >= HEADING_P_OVER and test["p_under"] >= HEADING_P_UNDER, test
    _first_order_motion(monkeypatch)
    first = compare(at, runs=HEADING_RUNS_FIRST, strategies="identification-d", figures=False, out=tmp_path / "first")
    test = first.summary["strategies"]["identification-d"]["nees_test"]
    assert test["n"] == HEADING_RUNS_FIRST and test["p_over"] < HEADING_P_OVER, test


@pytest.mark.parametrize("flags, message", [
    (["--strategies", ""], "--strategies is empty"), (["--strategies", "  "], "--strategies is empty"),
    (["--strategies", " , "], "no strategy selected"), (["--baseline", ""], "--baseline names one strategy"),
    (["--baseline", "all"], "--baseline names one strategy"),
    (["--baseline", "identification-d,straight"], "--baseline names one strategy")])
def test_an_empty_strategy_list_or_baseline_is_refused_before_any_run(tmp_path, capsys, flags, message):
    out = tmp_path / "never"
    assert cli_main(["compare", "--runs", "1", "--steps", "3", *flags, "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not out.exists()
    with pytest.raises(ConfigError, match="--strategies is empty"):
        compare("paper-2016", runs=1, steps=3, strategies="", out=out)
    assert not out.exists()


def test_a_scenario_of_one_step_runs_elsewhere_but_a_comparison_says_why_it_needs_three(tmp_path, capsys):
    path = tmp_path / "s1.toml"
    path.write_text('name = "s1"\nsteps = 1\n')
    assert load_scenario(path).steps == 1          # a positive integer, as configuration.md says
    out = tmp_path / "never"
    assert cli_main(["compare", "--scenario", str(path), "--runs", "1", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert "steps must be an integer >= 3 in a comparison" in err and "scenario's steps" in err and "got 1" in err
    assert "\n" not in err and not out.exists()
    with pytest.raises(ConfigError, match="scenario .s0.: steps must be an integer in 1..2147483647, got 0"):
        load_scenario("paper-2016").with_(name="s0", steps=0)


EXTREMES = [("step = 1e300", "step must be in [0.001, 10000] m, got 1e+300"),
            ("step = 1e-4", "step must be in [0.001, 10000] m, got 0.0001"),
            ("bearing_dof = 1e300", "bearing_dof must be in (2, 1e6], got 1e+300"),
            ("model_sigma = 1e300", "model_sigma must be in [0, 1e7] m, got 1e+300"),
            ("source = [1e308, 1e308]", "source must be two finite numbers within ±1e7 m"),
            ("start = [0.0, -2e7]", "start must be two finite numbers within ±1e7 m"),
            ("steps = 3000000000", "steps must be an integer in 1..2147483647, got 3000000000"),
            ("vehicles = [{start = [1e8, 0.0]}]", "vehicle 2: start must be two finite numbers within ±1e7 m")]


@pytest.mark.parametrize("line, message", EXTREMES)
def test_extreme_scenario_values_are_refused_in_one_line_before_any_run(tmp_path, capsys, line, message):
    path = tmp_path / "x.toml"
    path.write_text(f'name = "x"\n{line}\n')
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_scenario(path)
    out = tmp_path / "never"
    assert cli_main(["compare", "--scenario", str(path), "--runs", "1", "--steps", "3", "--quiet",
                     "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Warning" not in err
    assert not out.exists()


def test_the_scenario_step_range_is_the_services():
    from robustloc.scenario_files import MAX_COORDINATE_M, STEP_RANGE_M
    from robustloc.service.config import ServiceConfig
    from robustloc.service.vehicles import MAX_COORDINATE
    from robustloc.sim.ardupilot import MAX_TARGET_M

    assert MAX_COORDINATE_M == MAX_COORDINATE == MAX_TARGET_M      # a source or start the service would take

    lo, hi = STEP_RANGE_M
    for ok in (lo, hi):
        assert ServiceConfig(step=ok).step == ok
        assert load_scenario("paper-2016").with_(step=ok).step == ok
    for bad in (lo / 2, hi * 2):
        with pytest.raises(ConfigError, match="step must be"):
            ServiceConfig(step=bad)
        with pytest.raises(ConfigError, match="step must be"):
            load_scenario("paper-2016").with_(step=bad)


def test_a_comparison_at_the_edges_of_the_ranges_runs_without_numpy_warnings(tmp_path):
    path = tmp_path / "far.toml"
    path.write_text('name = "far"\nsource = [1e7, -1e7]\nstep = 1e4\nbearing_dof = 1e6\nbearing_noise = "student-t"\n')
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = compare(str(path), runs=1, steps=3, strategies="identification-d", out=tmp_path / "o", figures=False)
    assert math.isfinite(res.summary["strategies"]["identification-d"]["final_distance"])


# --- the estimator's floors -----------------------------------------------------------------

def test_the_floors_a_scenario_is_below_are_named():
    from robustloc.graphs.records import model_floors
    paper = load_scenario("paper-2016")
    assert model_floors(paper.bearing_std, paper.motion_noise, paper.step) == ()
    exact = paper.with_(name="exact", bearing_bound_deg=1e-6, step_rel_bound=0.0, heading_bound_deg=0.0)
    floors = model_floors(exact.bearing_std, exact.motion_noise, exact.step)
    assert [f.split(" (")[-1] for f in floors] == ["BEARING_STD_FLOOR)"] + ["ODOMETRY_STD_FLOOR)"] * 3 + \
        ["EstimatorConfig.start_position_std; the truth's start is exact)",
         "EstimatorConfig.start_heading_std; the truth's start is exact)"]
    odo = paper.with_(name="odo", bearing_bound_deg=1e-3, step_rel_bound=0.0, heading_bound_deg=0.0)
    assert not any("bearing" in f for f in model_floors(odo.bearing_std, odo.motion_noise, odo.step))
    assert len(model_floors(odo.bearing_std, odo.motion_noise, odo.step)) == 5


def test_the_true_noise_bound_is_the_graphs_where_the_model_is_the_truths(monkeypatch):
    """The closed form (sim.compare_run.true_noise_bound) is the GTSAM marginal at the truth
    when no floor binds and the sensor is world-frame (the graph's model is then the
    truth's, Gaussian-equivalent): to 1e-5 with noisy odometry; with exact odometry it is the
    known-position CRLB, below the floored model's graph at truth."""
    from robustloc.sim import compare_run as cr

    seen = {}
    real = cr.graph_bound

    def capture(est, src, poses):
        seen.update(est=est, src=src, poses=poses)
        return real(est, src, poses)

    monkeypatch.setattr(cr, "graph_bound", capture)
    paper = load_scenario("paper-2016")
    for scn in (paper.with_(name="odo", step_rel_bound=0.2, heading_bound_deg=5.0), paper):
        r = cr.simulate_run(cr.RunSpec(scn, "identification-d", "graph", 1, 0, 40))
        assert r.graph_bound == r.model_bound
        assert cr.true_noise_bound(scn, seen["est"], seen["src"], seen["poses"]) == pytest.approx(r.graph_bound, rel=1e-5)
    exact = paper.with_(name="exact-odo", step_rel_bound=0.0, heading_bound_deg=0.0)
    r = cr.simulate_run(cr.RunSpec(exact, "identification-d", "graph", 1, 0, 40))
    assert r.graph_bound == pytest.approx(r.rows[-1][cr.COLUMNS.index("crlb")], rel=1e-9)
    assert r.model_bound > r.graph_bound          # the floored model is the noisier one


def test_below_the_floors_the_summary_says_so_and_the_bound_is_not_beaten(tmp_path):
    """Bearings of 1e-6 deg (std 1e-8 rad, below BEARING_STD_FLOOR) and exact odometry: the
    summary names the floors, and its graph-at-truth bound is the truth's, so the error is
    not below it: over 8 runs of Gaussian bearings, sum (error / bound)^2 is at least the
    0.05 % quantile of chi^2(8) (module test above: the most dispersed 2-D case), while the
    floored model's graph at truth is beaten by orders of magnitude (what the column showed)."""
    scn = load_scenario("paper-2016").with_(name="exact", bearing_bound_deg=1e-6, bearing_noise="gaussian",
                                            step_rel_bound=0.0, heading_bound_deg=0.0)
    res = compare(scn, runs=8, steps=30, strategies="identification-d", out=tmp_path, figures=False)
    s = res.summary
    assert any("BEARING_STD_FLOOR" in f for f in s["model_floors"])
    assert any("ODOMETRY_STD_FLOOR" in f for f in s["model_floors"])
    e = s["strategies"]["identification-d"]
    n = 8
    lo = chi2_quantile(0.0005, 8)
    assert n * e["graph_bound_ratio"] ** 2 >= lo
    assert n * e["model_bound_ratio"] ** 2 < lo and e["model_bound_ratio"] < 0.05
    md = (tmp_path / "summary.md").read_text()
    assert "below the estimator's floors" in md and "BEARING_STD_FLOOR" in md and "model_bound_ratio" in md
    on = json.loads((tmp_path / "summary.json").read_text())
    assert on["model_floors"] == s["model_floors"]
    paper = compare(load_scenario("paper-2016"), runs=2, steps=6, strategies="identification-d",
                    out=tmp_path / "paper", figures=False).summary
    assert paper["model_floors"] == [] and "model_bound_ratio" not in paper["strategies"]["identification-d"]
    assert "below the estimator's floors" not in (tmp_path / "paper" / "summary.md").read_text()


def _synthetic_results(scenario, last_errors: dict, observable: dict, crlb: float = 0.01, steps: int = 3):
    """RunResults of ``steps`` steps whose last-step error is ``last_errors[strategy][run]`` (m),
    observable at the last step where ``observable[strategy][run]`` (always before it, with
    a 0.05 m error), known-position and graph bounds ``crlb`` (m) in every run."""
    from robustloc.sim.compare_run import COLUMNS, PATH_COLUMNS, RunResult, RunSpec

    results = []
    for s, errors in last_errors.items():
        for run, err in enumerate(errors):
            rows, paths = [], []
            for k in range(1, steps + 1):
                e, obs = (err, observable[s][run]) if k == steps else (0.05, 1)
                row = dict(strategy=s, estimator="graph", run=run, seed=0, step=k, true_x=0.0, true_y=1.0,
                           est_x=e, est_y=1.0, error=e, observable=int(obs), robot_x=0.0, robot_y=0.0,
                           distance=1.0, heading=0.0, criterion="", criterion_value=math.nan, mode="",
                           crlb=crlb, nees=2.0 if obs else math.nan, info_bound=crlb)
                rows.append(tuple(row[c] for c in COLUMNS))
                paths.append(tuple({"vehicle": 1, **row}[c] for c in PATH_COLUMNS))
            spec = RunSpec(scenario, s, "graph", run, 0, steps)
            results.append(RunResult(spec, tuple(rows), 0.1, 0, 0.1, paths=tuple(paths), graph_bound=crlb,
                                     model_bound=crlb))
    return results


def _synthetic_summary(bearing_noise="uniform", **kw):
    from types import SimpleNamespace

    from robustloc.sim.report import summarise

    scn = load_scenario("paper-2016").with_(bearing_noise=bearing_noise) if bearing_noise != "uniform" else \
        load_scenario("paper-2016")
    results = _synthetic_results(scn, **kw)
    strategies = tuple(kw["last_errors"])
    runs = len(next(iter(kw["last_errors"].values())))
    config = SimpleNamespace(scenario=scn, strategies=strategies, runs=runs, steps=3, estimator="graph", seed=0,
                             jobs=1, guard=True, candidates=360, baseline="identification-d")
    return summarise(config, results, 1.0)


def test_rmse_over_a_bound_uses_only_the_runs_observable_at_the_last_step():
    # uncertainty-d: four runs never observable with a placeholder estimate 2 m off, two at 0.02 m
    errors = {"identification-d": [0.01, 0.012, 0.009, 0.011, 0.01, 0.013],
              "uncertainty-d": [2.0, 2.0, 2.0, 2.0, 0.02, 0.02]}
    observable = {"identification-d": [1] * 6, "uncertainty-d": [0, 0, 0, 0, 1, 1]}
    summary = _synthetic_summary(last_errors=errors, observable=observable)
    e = summary["strategies"]["uncertainty-d"]
    assert e["observable_runs"] == 2 and e["crlb_runs"] == 2 and e["graph_bound_runs"] == 2
    assert e["rmse"] == pytest.approx(0.02) and e["crlb_ratio"] == pytest.approx(2.0)
    assert e["graph_bound_ratio"] == pytest.approx(2.0)        # not sqrt(mean(e^2)) / 0.01 = 163 over all six
    base = summary["strategies"]["identification-d"]
    assert base["crlb_runs"] == 6
    assert base["crlb_ratio"] == pytest.approx(math.sqrt(np.mean(np.square(errors["identification-d"]))) / 0.01)
    from robustloc.sim.report import markdown
    row = next(line for line in markdown(summary, "cmd").splitlines() if line.startswith("| uncertainty-d |"))
    assert "| 2.00 *(2 of 6)* | 2.00 *(2 of 6)* |" in row
    row = next(line for line in markdown(summary, "cmd").splitlines() if line.startswith("| identification-d |"))
    assert "of 6)" not in row


@pytest.mark.parametrize("noise, kind", [("gaussian", "bound"), ("uniform", "gaussian-equivalent"),
                                         ("student-t", "gaussian-equivalent")])
def test_the_cramer_rao_columns_are_called_bounds_only_for_gaussian_bearing_noise(noise, kind):
    from robustloc.sim.report import markdown

    summary = _synthetic_summary(noise, last_errors={"identification-d": [0.01] * 3},
                                 observable={"identification-d": [1] * 3})
    assert summary["bearing_noise"] == noise and summary["crlb_kind"] == kind
    md = markdown(summary, "cmd")
    header = next(line for line in md.splitlines() if line.startswith("| strategy | median err"))
    assert ("Gaussian-equivalent, not a bound" in header) == (kind != "bound")
    assert ("**Gaussian-equivalent, not bounds**" in md) == (kind != "bound")
    assert noise != "student-t" or "(ν+1)ν/((ν+3)(ν−2))" in md
    assert noise != "gaussian" or "the bearing errors are Gaussian" in md


def test_errors_far_below_the_range_keep_their_significant_digits(tmp_path):
    """Bearings good to 1e-6 deg: the errors (the odometry's, well under a millimetre) printed
    with the 4 decimals of a 1 m range, as 0.0004 [0.0002, 0.0012]; summary.md now prints the
    smallest median error to three significant digits, and every other as closely."""
    scenario = tmp_path / "sharp.toml"
    scenario.write_text('name = "sharp"\nbearing_bound_deg = 1e-6\n')
    res = compare(str(scenario), runs=2, steps=12, strategies="identification-d,posterior-d", out=tmp_path / "o",
                  figures=False)
    smallest = min(v for e in res.summary["strategies"].values() for v in e["median_error"].values())
    assert smallest < 1e-3
    md = (tmp_path / "o" / "summary.md").read_text()
    for name, e in res.summary["strategies"].items():
        row = next(line for line in md.splitlines() if line.startswith(f"| {name} | "))
        printed = [float(x) for x in re.findall(r"\d+\.\d+", " ".join(row.split(" | ")[1:4]))]
        assert printed == pytest.approx([e["median_error"][c] for c in ("4", "8", "12")], rel=5e-3), row


def test_errors_of_a_millimetre_geometry_keep_their_significant_digits(tmp_path):
    """A source 1 mm away: summary.md printed its errors with 4 decimals (0.0002 [0.0000,
    0.0004]), losing what the runs measured; the metres now take the decimals of the initial
    range, and each printed error is summary.json's to three significant digits."""
    scenario = tmp_path / "near.toml"
    scenario.write_text('name = "near"\nsource = [0.0, 0.001]\n')
    res = compare(str(scenario), runs=6, steps=12, strategies="identification-d,posterior-d", out=tmp_path / "o",
                  figures=False)
    md = (tmp_path / "o" / "summary.md").read_text()
    for name, e in res.summary["strategies"].items():
        row = next(line for line in md.splitlines() if line.startswith(f"| {name} | "))
        printed = [float(x) for x in re.findall(r"\d+\.\d+", row.split(" | ")[1])]   # median err @4 [CI]
        want = [e["median_error"]["4"], *e["median_error_ci"]["4"]]
        assert printed == pytest.approx(want, rel=5e-3), (row, want)
    diff = res.summary["strategies"]["posterior-d"]["paired"]["12"]["median_difference"]
    row = next(line for line in md.splitlines() if line.startswith("| posterior-d | ") and "not significant" in line)
    assert float(row.split(" | ")[4].split(" ")[0]) == pytest.approx(diff, rel=5e-3, abs=5e-7)
    # the paper's geometry keeps its 4 decimals
    assert metre_decimals(1.0) == metre_decimals(0.3) == 4 and metre_decimals(1e-3) == 6


def _significant_digits(text: str) -> int:
    return len(text.lstrip("-").replace(".", "").lstrip("0"))


def test_each_error_cell_keeps_three_significant_digits_and_no_more(tmp_path):
    """One strategy's errors a thousandth of another's (paper-2016's adaptive-d ends near
    0.6 mm, identification-d near 2 cm): the table took the decimals the smallest median
    needs for every cell, and printed identification-d's 0.0960 [0.0447, 0.1301] as
    0.096007 [0.044662, 0.130076]; each cell now has the decimals its own smallest value
    needs (three significant digits, at least the 4 decimals of the 1 m range)."""
    import copy

    res = compare("paper-2016", runs=6, steps=12, strategies="identification-d,posterior-d", out=tmp_path / "o",
                  figures=False)
    summary = copy.deepcopy(res.summary)
    e = summary["strategies"]["posterior-d"]
    for key in ("median_error", "mean_error", "p95_error"):
        e[key] = {c: v * 1e-3 for c, v in e[key].items()}
    e["median_error_ci"] = {c: [v * 1e-3 for v in ci] for c, ci in e["median_error_ci"].items()}
    md = markdown(summary, "cmd")
    seeds = seeds_markdown([summary, summary], "cmd")
    for name in ("identification-d", "posterior-d"):
        for text in (md, seeds):
            row = next(line for line in text.splitlines() if line.startswith(f"| {name} | "))
            cells = row.split(" | ")[1:4] if text is md else row.split(" | ")[1:3]
            for cell in cells:
                numbers = re.findall(r"-?\d+\.\d+", cell)
                assert numbers, row
                digits = min(_significant_digits(x) for x in numbers)
                decimals = {len(x.partition(".")[2]) for x in numbers}
                # three significant digits, or the 4 decimals of the 1 m range where they give more
                assert len(decimals) == 1 and digits >= 3 and (digits == 3 or decimals == {4}), (name, cell)


def test_a_paired_ratio_off_the_figures_axis_is_written_with_its_interval():
    """adaptive-d's 0.036 [0.031, 0.042] lies left of the axis's 0.2: the figure wrote "← 0.036"
    and drew no interval, under a title promising the median and its CI."""
    import matplotlib.pyplot as plt

    from robustloc.sim.compare import CompareConfig
    from robustloc.sim.plots import paired_figure

    summary = _summary(ratio=0.05)
    summary["strategies"]["uncertainty-d"]["paired"]["3"]["median_ratio_ci"] = [0.031, 0.042]
    summary["strategies"]["uncertainty-d"]["paired"]["3"]["median_ratio"] = 0.036
    config = CompareConfig(scenario=load_scenario("paper-2016"), strategies=("identification-d", "uncertainty-d"),
                           runs=60, steps=120)
    fig = paired_figure(config, summary)
    try:
        texts = [t.get_text() for t in fig.axes[0].texts]
        assert "← 0.036 [0.031, 0.042]" in texts, texts
    finally:
        plt.close(fig)


def test_an_end_of_a_paired_ratios_interval_off_the_figures_axis_is_written_at_the_edge():
    """A fleet's adaptive-d at 0.245 [0.090, 0.321] (its median on the axis, which stops at
    0.2): the interval was cut at 0.2 with nothing said, as if 0.2 were its end; the end off
    the axis is now written at the edge, "← 0.09", and so is one past the axis's 3 on the right."""
    import matplotlib.pyplot as plt

    from robustloc.sim.compare import CompareConfig
    from robustloc.sim.plots import paired_figure

    summary = _summary(ratio=0.5)
    paired = summary["strategies"]["uncertainty-d"]["paired"]
    paired["3"].update(median_ratio=0.245, median_ratio_ci=[0.09, 0.321])
    paired["2"].update(median_ratio=2.2, median_ratio_ci=[1.1, 4.5])
    config = CompareConfig(scenario=load_scenario("paper-2016"), strategies=("identification-d", "uncertainty-d"),
                           runs=60, steps=120)
    fig = paired_figure(config, summary)
    try:
        ax = fig.axes[0]
        assert ax.get_xlim() == pytest.approx((0.2, 3.0))
        texts = [t.get_text() for t in ax.texts]
        assert "← 0.09" in texts and "4.5 →" in texts, texts
        assert not any(t.startswith("← 0.245") or t.startswith("2.2") for t in texts)   # medians on the axis
    finally:
        plt.close(fig)


def test_a_mean_error_over_fewer_runs_than_the_median_says_how_many(tmp_path):
    """A run without an estimate ranks as the worst in the median and is left out of the mean:
    summary.md printed that mean as if over every run."""
    import copy

    res = compare("paper-2016", runs=2, steps=6, strategies="identification-d,posterior-d", out=tmp_path / "o",
                  figures=False)
    summary = copy.deepcopy(res.summary)
    summary["strategies"]["posterior-d"]["missing_estimates"]["6"] = 1
    md = markdown(summary, "cmd")
    rows = {name: next(line for line in md.splitlines() if line.startswith(f"| {name} | "))
            for name in ("identification-d", "posterior-d")}
    assert rows["posterior-d"].split(" | ")[4].endswith("*(1 of 2)*"), rows
    assert "of 2)*" not in rows["identification-d"].split(" | ")[4], rows


def test_a_95th_percentile_of_4_runs_has_only_a_lower_end_and_says_so(tmp_path):
    """The 95th percentile of n runs has no upper end below 72 runs (all n below it has
    probability 0.95^n, over 2.5 %): summary.json gives [x_(3), null] from 4 runs, the order
    statistic, not a bootstrap interval inside the runs, and summary.md prints the open end
    as ∞ and says why; the mean's studentized interval needs 6 runs, so none."""
    import csv

    res = compare("paper-2016", runs=4, steps=6, strategies="identification-d", out=tmp_path / "o", figures=False)
    with open(tmp_path / "o" / "runs.csv", newline="") as f:
        final = sorted(float(r["error"]) for r in csv.DictReader(f) if r["step"] == "6")
    e = res.summary["strategies"]["identification-d"]
    assert len(final) == 4 and all(math.isfinite(v) for v in final)
    assert e["p95_error_ci"]["6"] == [pytest.approx(final[2], abs=1e-8), None]
    assert e["mean_error_ci"]["6"] == [None, None] and e["median_error_ci"]["6"] == [None, None]
    md = (tmp_path / "o" / "summary.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| identification-d | "))
    mean_cell, p95_cell = row.split(" | ")[4:6]
    assert mean_cell.endswith("[–, –]") and re.fullmatch(r"\d\.\d+ \[\d\.\d+, ∞\]", p95_cell), row
    assert "the 95th percentile's has no upper end (∞) with fewer than 72 runs" in md


def test_divergence_is_judged_against_a_step_when_the_source_is_nearer_than_one(tmp_path):
    """Divergent = final error > 0.5 x max(initial range, step): the paper's 0.5 x the initial
    range where the source is a step or more away, half a step where it is nearer (there the
    first step takes the robot a step off, and 0.5 x 1 um called every run divergent that
    ended a fraction of a millimetre off). Synthetic errors either side of half a step, then a
    real comparison from 1 um."""
    from types import SimpleNamespace

    from robustloc.sim.report import divergence_threshold, markdown, summarise

    assert divergence_threshold(1.0, 0.01) == 0.5            # paper-2016: unchanged
    assert divergence_threshold(1.0, 10000.0) == 5000.0      # huge-step: half its 10 km step
    near_file = str(Path(__file__).resolve().parents[1] / "examples/scenarios/edge/near-1um.toml")
    near = load_scenario(near_file)
    assert near.initial_range == pytest.approx(1e-6) and near.step == 0.01
    errors = {"identification-d": [0.0049, 0.0051, 0.0002]}
    results = _synthetic_results(near, last_errors=errors, observable={"identification-d": [1, 1, 1]})
    config = SimpleNamespace(scenario=near, strategies=("identification-d",), runs=3, steps=3, estimator="graph",
                             seed=0, jobs=1, guard=True, candidates=360, baseline="identification-d")
    summary = summarise(config, results, 1.0)
    assert summary["divergence_threshold"] == pytest.approx(0.005)
    assert summary["strategies"]["identification-d"]["divergent_runs"] == 1
    assert "Divergent = final error > 0.005 m (0.5 x the step, 0.01 m: the source is within a step of the start)" \
        in markdown(summary, "cmd")

    res = compare(near_file, runs=2, steps=12,
                  strategies="identification-d,straight", out=tmp_path / "o", figures=False)
    with (tmp_path / "o" / "runs.csv").open() as fh:
        last = [r for r in csv.DictReader(fh) if r["step"] == "12"]
    for s in ("identification-d", "straight"):
        final = np.array([float(r["error"]) for r in last if r["strategy"] == s])
        assert len(final) == 2 and np.all(final > 0.5e-6)   # every run divergent by 0.5 x the initial range
        assert res.summary["strategies"][s]["divergent_runs"] == int(np.sum(~np.isfinite(final) | (final > 0.005)))
    assert res.summary["strategies"]["identification-d"]["divergent_runs"] < 2


@pytest.mark.parametrize("others, words", [(1, "one strategy, nothing to adjust for"),
                                           (2, "Holm-adjusted over the 2 strategies at each checkpoint")])
def test_the_paired_tables_sentence_names_holms_adjustment_only_where_there_is_one(others, words):
    errors = {"identification-d": [0.01, 0.012, 0.009, 0.011, 0.01, 0.013]}
    for i, name in enumerate(("uncertainty-d", "posterior-d")[:others]):
        errors[name] = [e * (0.5 + 0.1 * i) for e in errors["identification-d"]]
    summary = _synthetic_summary(last_errors=errors, observable={s: [1] * 6 for s in errors})
    md = markdown(summary, "cmd")
    assert words in md
    assert "over the 1 strategies" not in md


def test_the_bearing_residuals_note_says_it_is_the_healths_statistic_on_the_innovations():
    errors = {"identification-d": [0.01, 0.012, 0.009], "adaptive-d": [0.001, 0.002, 0.001]}
    summary = _synthetic_summary(last_errors=errors, observable={s: [1] * 3 for s in errors})
    md = markdown(summary, "cmd")
    assert "the one a service's health shows" in md and "normalised innovation" in md
    assert "can read 2–3 with the std right" not in md


@pytest.mark.parametrize("scale, decimals", [(1e-3, 6), (0.05, 5), (0.1, 4), (1.0, 4), (9.99, 4), (10.0, 3),
                                             (100.0, 2), (1700.0, 1), (1e4, 0), (1e5, 0)])
def test_a_length_has_the_decimals_of_the_problems_scale(scale, decimals):
    assert metre_decimals(scale) == decimals


def test_the_length_scale_is_the_step_where_the_source_is_within_a_step():
    from robustloc.sim.report import divergence_threshold, length_scale, within_a_step

    assert length_scale(1.0, 0.01) == 1.0 and not within_a_step(1.0, 0.01) and not within_a_step(1.0, 1.0)
    assert length_scale(1e-6, 0.01) == 0.01 and within_a_step(1e-6, 0.01)
    assert divergence_threshold(1e-6, 0.01) == 0.5 * length_scale(1e-6, 0.01)


def test_errors_at_kilometre_scale_keep_four_significant_digits_not_four_decimals(tmp_path):
    """A source 1.7 km away (20 m steps): summary.md printed its errors to 0.1 mm (1234.5678
    m); every length now takes the decimals of the scale (one for 1-10 km), more only where a
    cell's smallest value needs them for three significant digits, and the prose's lengths no
    exponent (1700 m, not 1.7e+03 m)."""
    scenario = tmp_path / "km.toml"
    scenario.write_text('name = "km"\nsource = [1500.0, 800.0]\nstep = 20.0\nbearing_bound_deg = 3.0\n')
    res = compare(str(scenario), runs=6, steps=12, strategies="identification-d,posterior-d", out=tmp_path / "o",
                  figures=False)
    md = (tmp_path / "o" / "summary.md").read_text()
    assert "initial range 1700 m" in md and "final error > 850 m" in md and "e+0" not in md
    for name, e in res.summary["strategies"].items():
        row = next(line for line in md.splitlines() if line.startswith(f"| {name} | "))
        for column, (value, ci) in enumerate([(e["median_error"][c], e["median_error_ci"][c]) for c in ("4", "8", "12")]
                                             + [(e["mean_error"]["12"], e["mean_error_ci"]["12"])], start=1):
            cell = row.split(" | ")[column].split(" *(")[0]   # without "(n of N)"
            printed = re.findall(r"-?\d+\.?\d*", cell)
            smallest = min(abs(v) for v in [value, *ci] if v)
            want = max(1, 2 - math.floor(math.log10(smallest)))
            assert all(len(p.split(".")[1]) == want if "." in p else want == 0 for p in printed), (cell, want)
            assert [float(p) for p in printed] == pytest.approx([value, *ci], rel=5e-3), (cell, value, ci)
    diff = next(line for line in md.splitlines() if line.startswith("| posterior-d | ") and "not significant" in line)
    d = res.summary["strategies"]["posterior-d"]["paired"]["12"]["median_difference"]
    assert float(diff.split(" | ")[4].split(" ")[0]) == pytest.approx(d, rel=5e-3, abs=0.05)


def test_steps_to_reach_are_not_applicable_where_the_source_is_within_a_step_and_nothing_else_moves(tmp_path,
                                                                                                 monkeypatch):
    """A source 1 mm away with 1 cm steps: 5 % and 2 % of the initial range (50 and 20 um)
    say nothing of runs whose errors a step sets; summary.json says ``applicable: false``
    with null medians, summary.md n/a with the reason. Judged as if the source were a step
    away (the check patched off), the same runs give the same summary but for those entries:
    their draws are taken either way."""
    from robustloc.sim import report

    scenario = tmp_path / "near.toml"
    scenario.write_text('name = "near"\nsource = [0.0, 0.001]\n')
    args = dict(runs=6, steps=12, strategies="identification-d,posterior-d", figures=False)
    near = compare(str(scenario), out=tmp_path / "near", **args).summary
    md = (tmp_path / "near" / "summary.md").read_text()
    for e in near["strategies"].values():
        assert all(v["applicable"] is False and v["median"] is None and v["ci"] is None and v["reached"] is None
                   for v in e["steps_to_accuracy"].values()), e["steps_to_accuracy"]
    assert "| identification-d | 1 | 1 | 1 (baseline) | 0 | – | – | – | n/a | n/a |" in md
    assert "not applicable (n/a) here: the source is within a step of the start" in md
    monkeypatch.setattr(report, "within_a_step", lambda initial_range, step: False)
    judged = compare(str(scenario), out=tmp_path / "judged", **args).summary
    assert (tmp_path / "near" / "runs.csv").read_bytes() == (tmp_path / "judged" / "runs.csv").read_bytes()
    for e in judged["strategies"].values():
        assert all(v["applicable"] is True and v["reached"] is not None for v in e["steps_to_accuracy"].values())
    timing = ("wall_seconds", "cpu_seconds", "load_average_1min_at_end", "runtime_per_run_s", "cpu_per_run_s",
              "steps_to_accuracy")

    def without(d):
        return {k: without(v) if isinstance(v, dict) else v for k, v in d.items() if k not in timing}

    assert without(near) == without(judged)
    paper = compare("paper-2016", out=tmp_path / "paper", **args).summary
    assert all(v["applicable"] is True for v in paper["strategies"]["posterior-d"]["steps_to_accuracy"].values())
    assert "n/a" not in (tmp_path / "paper" / "summary.md").read_text()


def test_the_mean_errors_interval_in_the_summary_stays_at_or_above_zero():
    # two far runs among eight (paper-uncertainty-d's final errors, m, with a source 200 m away):
    # the studentized interval of the mean error went below 0 m in summary.json and summary.md
    far = [178.7959594, 5.597170652, 30.69535385, 181.2612193, 6.313323309, 3.078474804, 11.42601055,
           3.377713479]
    summary = _synthetic_summary(last_errors={"identification-d": far}, observable={"identification-d": [1] * 8})
    lo, hi = summary["strategies"]["identification-d"]["mean_error_ci"]["3"]
    assert lo == 0.0 and hi > np.mean(far)
    for key in ("final_distance_ci", "nees_ci"):
        assert summary["strategies"]["identification-d"][key][0] >= 0.0, key


def test_the_bearing_residual_says_over_how_many_runs_it_is():
    # 15 deg Gaussian bearings (robustloc compare --scenario with bearing_bound_deg = 26): rules that park
    # beside the source predict no bearing where the azimuth is near linear, and their column was "–"
    # or a mean of a few runs without saying so
    from robustloc.sim.report import markdown

    summary = _synthetic_summary(last_errors={"identification-d": [0.01] * 6}, observable={"identification-d": [1] * 6})
    e = summary["strategies"]["identification-d"]
    assert e["bearing_residual_runs"] == 0 and e["bearing_residual_ms"] is None
    e["bearing_residual_ms"], e["bearing_residual_runs"] = 1.07, 2
    md = markdown(summary, "cmd")
    row = next(line for line in md.splitlines() if line.startswith("| identification-d |"))
    assert "| 1.07 *(2 of 6)* |" in row
    assert "the mean is over the runs with some, *(k of n)*, – when none has" in md
