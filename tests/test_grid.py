"""``robustloc compare --grid``: strategies x scenarios, one table and one figure; the
scenarios shared with the estimator grid (sim.scenarios.CASES)."""

from __future__ import annotations

import json
import math

import pytest

from robustloc.cli import main as cli_main
from robustloc.errors import ConfigError
from robustloc.sim.grid import compare_grid, load_grid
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
