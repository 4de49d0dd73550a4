"""``robustloc compare --grid``: strategies x scenarios, one table and one figure; the
scenarios shared with the estimator grid (sim.scenarios.CASES)."""

from __future__ import annotations

import json
import math

import pytest

from robustloc.cli import main as cli_main
from robustloc.errors import ConfigError
from robustloc.sim.grid import compare_grid, grid_markdown, load_grid
from robustloc.sim.scenarios import CASES, load_scenario

TINY = """
strategies = ["identification-d", "posterior-d"]
scenarios = ["paper-2016", "student-t"]
runs = 3
steps = 10
guard = false
candidates = 36
"""


def test_a_case_of_the_estimator_grid_is_a_scenario_of_the_comparison():
    s = load_scenario("student-t-far-5x")
    case = CASES["student-t-far-5x"]
    assert s.bearing_noise == "student-t" and math.hypot(*s.source) == pytest.approx(5.0)
    assert s.step == pytest.approx(case.r) and s.steps == case.n
    assert case.sigma == pytest.approx(math.radians(10.0) / math.sqrt(3.0))
    assert load_scenario("odometry-10x").motion_noise.step_rel_bound == pytest.approx(0.1)


def test_tiny_grid_writes_one_table_and_one_figure(tmp_path):
    (tmp_path / "g.toml").write_text(TINY)
    _, runs = compare_grid(tmp_path / "g.toml", out=tmp_path / "out")
    assert [r.summary["scenario"] for r in runs] == ["paper-2016", "student-t"]
    table = json.loads((tmp_path / "out" / "grid.json").read_text())["table"]
    assert list(table) == ["paper-2016", "student-t"]
    for scn, cells in table.items():
        assert list(cells) == ["identification-d", "posterior-d"]
        assert cells["identification-d"]["verdict"] == "baseline"
        summary = json.loads((tmp_path / "out" / scn / "summary.json").read_text())
        paired = summary["strategies"]["posterior-d"]["paired"]["10"]
        assert cells["posterior-d"]["ratio"] == paired["median_ratio"]
        assert cells["posterior-d"]["divergent_runs"] == summary["strategies"]["posterior-d"]["divergent_runs"]
    md = (tmp_path / "out" / "grid.md").read_text()
    assert "| student-t |" in md and "| scenario | identification-d | posterior-d |" in md
    # 3 runs cannot show a rule significantly worse: the per-scenario claim says so, with the reason
    assert "never significantly worse than identification-d: **not testable** (3 runs, fewer than 6" in md
    assert "**holds**" not in md
    png = (tmp_path / "out" / "grid.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("text, says", [
    (TINY + "bogus = 1\n", "unknown keys bogus"),
    (TINY.replace('"student-t"', '"nowhere"'), "unknown scenario 'nowhere'"),
    (TINY.replace('"posterior-d"', '"greedy-d"'), "unknown rule"),
    (TINY.replace("runs = 3", "runs = 0"), "runs must be an integer >= 1"),
    ("strategies = []\nscenarios = [\"paper-2016\"]\n", "strategies must be a non-empty list"),
    # a value of the wrong type is named as what it is
    (TINY.replace("runs = 3", 'runs = "3"'), "runs must be an integer, got the string '3'"),
    (TINY.replace("guard = false", 'guard = "no"'), "guard must be true or false, got the string 'no'"),
    (TINY.replace('scenarios = ["paper-2016", "student-t"]', 'scenarios = "paper-2016"'),
     "scenarios must be a non-empty list of names or .toml paths, got the string 'paper-2016'"),
    (TINY + "estimator = 1\n", "estimator must be one of graph, implicit, got the number 1"),
])
def test_a_bad_grid_file_is_one_line_and_writes_nothing(tmp_path, capsys, text, says):
    (tmp_path / "g.toml").write_text(text)
    assert cli_main(["compare", "--grid", str(tmp_path / "g.toml"), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip()
    assert says in err and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_a_missing_grid_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="grid file not found"):
        load_grid(tmp_path / "none.toml")


def test_the_example_grid_file_loads():
    from pathlib import Path

    grid = load_grid(Path(__file__).resolve().parents[1] / "examples" / "grid.toml")
    assert "far-source" in [s.name for s in grid.scenarios] and "oracle-d" in grid.strategies


def test_the_off_paper_grid_loads_every_off_paper_scenario():
    from pathlib import Path

    examples = Path(__file__).resolve().parents[1] / "examples"
    grid = load_grid(examples / "grid-off-paper.toml")
    files = {p.stem for p in (examples / "scenarios" / "off-paper").glob("*.toml")}
    assert files <= {s.name for s in grid.scenarios} and len(files) == 17
    near = next(s for s in grid.scenarios if s.name == "near-3")
    assert near.source == (0.0, 0.03) and near.step == 0.01


def _grid(tmp_path, text: str, scenarios: dict[str, str] | None = None):
    for name, body in (scenarios or {}).items():
        (tmp_path / name).write_text(body)
    (tmp_path / "g.toml").write_text(text)
    return tmp_path / "g.toml"


def _files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


ONE = 'strategies = ["identification-d"]\nruns = 2\nsteps = 6\n'


@pytest.mark.parametrize("name", ["{tmp}/escape", "", "a/../../b", "dupx/", "..", ".", "-x", "a b"])
def test_a_scenario_name_that_is_not_one_path_component_is_refused_before_any_run(tmp_path, capsys, name):
    name = name.format(tmp=tmp_path)
    g = _grid(tmp_path, ONE + 'scenarios = ["ok.toml", "bad.toml"]\n',
              {"ok.toml": 'name = "ok"\n', "bad.toml": f"name = {json.dumps(name)}\nsource = [0, 3]\n"})
    before = _files(tmp_path)
    assert cli_main(["compare", "--grid", str(g), "--no-figures", "--quiet", "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip()
    assert "scenario bad.toml: scenario name" in err and "cannot name an output folder" in err and "\n" not in err
    assert _files(tmp_path) == before          # nothing written, in --out or anywhere else


def test_two_scenarios_of_one_folder_are_refused_letter_case_too(tmp_path, capsys):
    g = _grid(tmp_path, ONE + 'scenarios = ["d1.toml", "d2.toml"]\n',
              {"d1.toml": 'name = "dupx"\nsource = [0, 2]\n', "d2.toml": 'name = "DupX"\nsource = [0, 3]\n'})
    assert cli_main(["compare", "--grid", str(g), "--no-figures", "--quiet", "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip()
    assert "scenarios d1.toml and d2.toml would share the output folder" in err
    assert not (tmp_path / "out").exists()


def test_an_output_folder_in_the_way_fails_before_the_first_scenario_runs(tmp_path, capsys):
    g = _grid(tmp_path, ONE + 'scenarios = ["paper-2016", "field-100m"]\n')
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "field-100m").write_text("a file")
    assert cli_main(["compare", "--grid", str(g), "--no-figures", "--quiet", "--out", str(tmp_path / "out")]) == 1
    assert "out/field-100m exists and is not a directory" in capsys.readouterr().err
    assert _files(tmp_path / "out") == ["field-100m"]


def test_a_scenario_the_grid_cannot_run_fails_before_the_first_runs(tmp_path, capsys):
    # steps = 2 is a fine scenario and too short a comparison: the second scenario's, checked first
    g = _grid(tmp_path, 'strategies = ["identification-d"]\nruns = 2\nscenarios = ["paper-2016", "short.toml"]\n',
              {"short.toml": 'name = "short"\nsteps = 2\n'})
    assert cli_main(["compare", "--grid", str(g), "--no-figures", "--quiet", "--out", str(tmp_path / "out")]) == 1
    assert "scenario short: steps must be an integer >= 3" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


G13 = """
strategies = ["identification-d", "posterior-d"]
scenarios = ["paper-2016"]
steps = 6
runs = 2
"""


def test_a_flag_fills_what_the_grid_file_leaves_out(tmp_path):
    g = _grid(tmp_path, G13)
    out = tmp_path / "out"
    assert cli_main(["compare", "--grid", str(g), "--no-guard", "--estimator", "implicit", "--candidates", "7",
                     "--seed", "7", "--baseline", "posterior-d", "--runs", "2", "--no-figures", "--quiet",
                     "--out", str(out)]) == 0
    summary = json.loads((out / "paper-2016" / "summary.json").read_text())
    assert (summary["estimator"], summary["guard"], summary["candidates"], summary["seed"], summary["runs"],
            summary["baseline"]) == ("implicit", False, 7, 7, 2, "posterior-d")
    md = (out / "grid.md").read_text()
    assert "2 runs per strategy and scenario, seed 7, implicit estimator, trap guard off, 7 candidate headings" in md
    assert json.loads((out / "grid.json").read_text())["candidates"] == 7


@pytest.mark.parametrize("argv, says", [
    (["--runs", "3"], "it sets runs = 2 and --runs 3 says otherwise: set it in one place"),
    (["--steps", "9"], "it sets steps = 6 and --steps 9 says otherwise"),
    (["--strategies", "posterior-d"], 'it sets strategies = ["identification-d", "posterior-d"] and --strategies '
                                      "posterior-d says otherwise"),
    (["--seeds", "0,1"], "--seeds cannot be combined with --grid"),
    (["--scenario", "field-100m"], "--scenario cannot be combined with --grid: the grid file lists its scenarios"),
])
def test_a_flag_the_grid_file_contradicts_is_one_line_naming_it(tmp_path, capsys, argv, says):
    g = _grid(tmp_path, G13)
    assert cli_main(["compare", "--grid", str(g), *argv, "--no-figures", "--quiet", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip()
    assert says in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_the_guard_flag_against_the_file_and_an_agreeing_flag(tmp_path):
    with pytest.raises(ConfigError, match="it sets guard = true and --no-guard says otherwise"):
        load_grid(_grid(tmp_path, G13 + "guard = true\n"), {"guard": False})
    grid = load_grid(_grid(tmp_path, G13), {"runs": 2, "strategies": ["Identification-D", "posterior-d"]})
    assert grid.runs == 2 and grid.strategies == ("identification-d", "posterior-d")


def test_strategies_from_the_command_line_and_a_scenario_listed_twice(tmp_path, capsys):
    g = _grid(tmp_path, 'scenarios = ["paper-2016"]\nruns = 2\nsteps = 6\n')
    assert load_grid(g, {"strategies": ["posterior-d"]}).strategies == ("posterior-d",)
    with pytest.raises(ConfigError, match="strategies must be a non-empty list"):
        load_grid(g)
    twice = _grid(tmp_path, ONE + 'scenarios = ["paper-2016", "paper-2016"]\n')
    with pytest.raises(ConfigError, match="scenarios paper-2016 and paper-2016 would share the output folder"):
        load_grid(twice)
    with pytest.raises(ConfigError, match=r"it sets strategies = 5 and --strategies posterior-d says otherwise"):
        load_grid(_grid(tmp_path, 'strategies = 5\nscenarios = ["paper-2016"]\n'), {"strategies": ["posterior-d"]})


def test_every_grid_setting_but_the_scenarios_has_its_flag():
    from robustloc.sim.compare import GRID_FLAGS
    from robustloc.sim.grid import GRID_KEYS

    assert set(GRID_FLAGS) == set(GRID_KEYS) - {"scenarios"}


def test_all_in_a_grid_file_is_every_rule(tmp_path):
    from robustloc.sim.strategies import STRATEGIES

    grid = load_grid(_grid(tmp_path, 'strategies = ["all", "oracle-d"]\nscenarios = ["paper-2016"]\n'))
    assert grid.strategies == STRATEGIES + ("oracle-d",)


def test_a_grid_without_a_baseline_pairs_nothing_and_says_so(tmp_path):
    g = _grid(tmp_path, 'strategies = ["posterior-d"]\nscenarios = ["paper-2016"]\nruns = 2\nsteps = 6\n')
    result, _ = compare_grid(g, out=tmp_path / "out", figures=True)
    out = tmp_path / "out"
    assert result["baseline"] is None and result["table"]["paper-2016"]["posterior-d"]["verdict"] == "unpaired"
    md = (out / "grid.md").read_text()
    assert "None" not in md and "No baseline among the strategies" in md and "baseline," not in md
    assert not (out / "grid.png").exists()
    assert not (out / "paper-2016" / "paired.png").exists() and (out / "paper-2016" / "error.png").is_file()


def test_an_unpaired_cell_keeps_three_significant_digits_of_its_error():
    # a grid without a baseline printed a 5 cm geometry's 0.000502 m as 0.0005 m
    cell = {"median_error": 0.000502, "divergent_runs": 0, "nees": 2.0, "ratio": None, "ratio_ci": [None, None],
            "verdict": "unpaired", "win_rate": None}
    result = {"strategies": ["posterior-d", "straight"], "baseline": None, "runs": 2, "seed": 0, "estimator": "graph",
              "guard": True, "candidates": 360, "claims": {},
              "table": {"near": {"posterior-d": cell, "straight": cell | {"median_error": 0.1234}}}}
    md = grid_markdown(result, "cmd")
    assert "| near | 0.000502 m; 0 div; NEES 2.00 | 0.1234 m; 0 div; NEES 2.00 |" in md


def test_a_grid_cells_text_is_white_on_the_dark_ends_of_the_colour_map():
    import matplotlib.pyplot as plt

    from robustloc.sim.plots import grid_figure

    def cell(ratio):
        return {"median_error": 0.01, "divergent_runs": 0, "nees": 2.0, "ratio": ratio, "ratio_ci": [None, None],
                "verdict": "baseline" if ratio is None else "not significant", "win_rate": None}

    result = {"strategies": ["identification-d", "a", "b", "c"], "baseline": "identification-d", "runs": 6, "seed": 0,
              "estimator": "graph", "guard": True,
              "table": {"s": {"identification-d": cell(None), "a": cell(0.16), "b": cell(1.05), "c": cell(3.9)}}}
    fig = grid_figure(result)
    try:
        ink = {t.get_text().split("\n")[0]: t.get_color() for t in fig.axes[0].texts}
        assert ink == {"baseline": "black", "0.16": "white", "1.05": "black", "3.90": "white"}, ink
    finally:
        plt.close(fig)


@pytest.mark.parametrize("name", ["grid.md", "Summary.JSON", "runs.csv", "seeds.md"])
def test_a_scenario_named_like_an_output_file_is_refused_before_any_run(tmp_path, capsys, name):
    (tmp_path / "s.toml").write_text(f'name = "{name}"\nsource = [1.0, 2.0]\n')
    (tmp_path / "g.toml").write_text('scenarios = ["s.toml"]\nstrategies = ["identification-d", "straight"]\n'
                                     'runs = 2\nsteps = 5\n')
    out = tmp_path / "out"
    assert cli_main(["compare", "--grid", str(tmp_path / "g.toml"), "--out", str(out), "--no-figures",
                     "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "one of the comparison's own output files" in err, err
    assert not out.exists()


def _oracle_summary(ratios: dict, runs: int, divergent: dict, seed: int = 0) -> dict:
    """A one-checkpoint summary of synthetic errors: identification-d lognormal, each rule =
    that x ``ratios[rule]`` (a median ratio, lognormal sigma 0.1), oracle-d 0.4 x; the rules'
    divergent runs ``divergent``."""
    import numpy as np

    from robustloc.sim.report import paired_block
    from robustloc.sim.strategies import family

    rng = np.random.default_rng(seed)
    base = rng.lognormal(math.log(0.018), 0.5, (runs, 1))
    ratios = ratios | {"oracle-d": 0.4}
    data = {"identification-d": {"error": base}} | {
        s: {"error": base * rng.lognormal(math.log(r), 0.1, (runs, 1))} for s, r in ratios.items()}
    block = paired_block(data, tuple(data), "identification-d", (1,), np.random.default_rng(seed + 1))
    per = {s: {"family": family(s), "median_error": {"1": float(np.median(d["error"]))}, "nees": 2.0,
               "divergent_runs": divergent.get(s, 0), "final_distance_ratio": 0.9, "final_distance_ci": [0.85, 0.95]}
           | ({"paired": block[s]} if s in block else {}) for s, d in data.items()}
    return {"checkpoints": ["1"], "initial_range": 1.0, "baseline": "identification-d", "strategies": per,
            "runs": runs, "steps": 120, "step": 0.01, "path_length": 1.2, "alpha": 0.05}


@pytest.mark.parametrize("ratios, runs, divergent, result", [
    ({"expected-d": 0.5}, 30, {}, "holds"),
    # 30 % better by its CI, but a divergent run: refuted (the grid used to say "holds")
    ({"expected-d": 0.5}, 30, {"expected-d": 1}, "does not hold"),
    ({"expected-d": 0.5, "posterior-d": 0.5}, 30, {"expected-d": 1}, "holds"),
    # 6 runs: too few for a Holm-adjusted p < 0.05 over three strategies, yet a divergent run
    # in every rule refutes the claim (the grid used to say "not testable")
    ({"expected-d": 0.5, "posterior-d": 0.5}, 6, {"expected-d": 1, "posterior-d": 2}, "does not hold"),
    ({"expected-d": 0.5, "posterior-d": 0.5}, 6, {"expected-d": 1}, "not testable"),
])
def test_the_grids_30_percent_claim_is_the_comparisons_rule(ratios, runs, divergent, result):
    """Where the oracle is >= 30 % better, the grid judges "an uncertainty-aware rule is too" by
    the comparison's own rule (sim.report.thirty_percent_claim): same verdict as summary.json's
    claim on the same numbers, a divergent run refuting its rule at any number of runs."""
    from robustloc.sim.grid import _cell, grid_claims, grid_markdown
    from robustloc.sim.report import claims

    summary = _oracle_summary(ratios, runs, divergent)
    names = list(summary["strategies"])
    table = {"synthetic": {s: _cell(summary, s, "identification-d") for s in names}}
    c = grid_claims(table, "identification-d", runs)["synthetic"]
    assert c["oracle_30_percent"] is True and c["oracle_ratio"] < 0.70
    assert c["thirty_percent"]["result"] == result == claims(summary)["best_30_percent_lower"]["result"]
    assert c["best_30_where_oracle_30"] is {"holds": True, "does not hold": False}.get(result)
    md = grid_markdown({"strategies": names, "baseline": "identification-d", "runs": runs, "seed": 0,
                        "estimator": "graph", "guard": True, "candidates": 360, "table": table,
                        "claims": {"synthetic": c}}, "robustloc compare --grid g.toml")
    line = next(ln for ln in md.splitlines() if ln.startswith("- synthetic:"))
    assert f"an uncertainty-aware rule is too: **{result}**" in line
    if result == "does not hold":
        assert "divergent run(s)" in line


def test_the_grid_does_not_take_the_oracles_gain_from_fewer_than_6_runs():
    from robustloc.sim.grid import _cell, grid_claims

    summary = _oracle_summary({"expected-d": 0.5}, 5, {"expected-d": 1})
    table = {"synthetic": {s: _cell(summary, s, "identification-d") for s in summary["strategies"]}}
    c = grid_claims(table, "identification-d", 5)["synthetic"]
    assert c["oracle_30_percent"] is False and "thirty_percent" not in c and c["best_30_where_oracle_30"] is None
    assert c["why"].startswith("5 runs, fewer than")
