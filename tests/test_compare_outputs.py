"""``robustloc compare``'s output folder: checked before any run, never mixing an earlier
comparison's files with this one's, never touching a file the tool did not write; the
paired figures only with a baseline; the strategy and scenario names the help promises."""

from __future__ import annotations

import csv
import json
import shutil

import pytest

from robustloc.cli import main as cli_main
from robustloc.errors import ConfigError
from robustloc.sim.compare import OUTPUT_FILES, compare, named_strategies, previous_outputs
from robustloc.sim.plots import FIGURE_NAMES, PAIRED_FIGURES
from robustloc.sim.strategies import STRATEGIES

TINY = ["--runs", "2", "--steps", "6", "--quiet"]


def _cli(*argv) -> int:
    return cli_main(["compare", *TINY, *argv])


def _strategies(folder) -> set[str]:
    with open(folder / "runs.csv", newline="") as fh:
        return {r["strategy"] for r in csv.DictReader(fh)}


@pytest.fixture(scope="module")
def with_figures(tmp_path_factory):
    """A comparison with a baseline and every figure, as a user's earlier out/compare."""
    out = tmp_path_factory.mktemp("earlier") / "out"
    compare("paper-2016", runs=2, steps=6, strategies="identification-d,posterior-d", out=out)
    assert {p.name for p in out.glob("*.png")} == set(FIGURE_NAMES)
    return out


def test_a_rerun_without_figures_leaves_no_earlier_figure_and_keeps_the_users_files(with_figures, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(with_figures, out)
    (out / "notes.txt").write_text("mine")
    (out / "mine").mkdir()
    (out / "mine" / "summary.json").write_text("{}")      # not a comparison's: stays
    assert _cli("--strategies", "identification-d", "--no-figures", "--out", str(out)) == 0
    assert sorted(p.name for p in out.iterdir()) == ["mine", "notes.txt", "runs.csv", "summary.json", "summary.md"]
    assert _strategies(out) == {"identification-d"}
    assert (out / "notes.txt").read_text() == "mine" and (out / "mine" / "summary.json").read_text() == "{}"


def test_without_a_baseline_there_are_no_paired_figures_not_even_earlier_ones(with_figures, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(with_figures, out)
    assert _cli("--strategies", "posterior-d", "--out", str(out)) == 0
    assert capsys.readouterr().err == ""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["baseline"] is None
    assert {p.name for p in out.glob("*.png")} == set(FIGURE_NAMES) - set(PAIRED_FIGURES)


def test_earlier_seed_folders_and_grid_folders_go_a_users_file_in_one_stays(tmp_path):
    out = tmp_path / "out"
    assert _cli("--strategies", "identification-d", "--seeds", "0,1", "--no-figures", "--out", str(out)) == 0
    assert (out / "seeds.md").is_file() and (out / "seed-1" / "summary.json").is_file()
    (out / "seed-0" / "notes.txt").write_text("mine")
    (out / "seed-7").mkdir()                                 # no summary.json: not the tool's
    assert _cli("--strategies", "identification-d", "--no-figures", "--out", str(out)) == 0
    assert sorted(p.name for p in out.iterdir()) == ["runs.csv", "seed-0", "seed-7", "summary.json", "summary.md"]
    assert [p.name for p in (out / "seed-0").iterdir()] == ["notes.txt"]
    # a grid's scenario folders and its table go the same way
    (tmp_path / "g.toml").write_text('strategies = ["identification-d"]\nscenarios = ["paper-2016"]\nruns = 2\n'
                                     'steps = 6\n')
    assert cli_main(["compare", "--grid", str(tmp_path / "g.toml"), "--no-figures", "--quiet", "--out", str(out)]) == 0
    assert not (out / "runs.csv").exists() and (out / "paper-2016" / "summary.json").is_file()
    assert _cli("--strategies", "identification-d", "--seeds", "3", "--no-figures", "--out", str(out)) == 0
    assert sorted(p.name for p in out.iterdir()) == ["seed-0", "seed-3", "seed-7", "seeds.json", "seeds.md"]


def test_a_folder_that_never_held_a_comparison_is_left_as_it_is(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    for name in ("error.png", "seeds.md", "grid.md"):        # the tool's names, but not its files
        (out / name).write_text("mine")
    assert previous_outputs(out) == []
    assert _cli("--strategies", "identification-d", "--no-figures", "--out", str(out)) == 0
    assert all((out / n).read_text() == "mine" for n in ("error.png", "seeds.md", "grid.md"))


@pytest.mark.parametrize("in_the_way, says", [
    ("out", "exists and is not a directory"),
    ("out/summary.json/", "a directory of that name is in the way"),
    ("out/seed-1", "exists and is not a directory"),
])
def test_an_output_path_in_the_way_is_one_line_before_any_run(tmp_path, capsys, in_the_way, says):
    target = tmp_path / in_the_way
    target.parent.mkdir(parents=True, exist_ok=True)
    target.mkdir() if in_the_way.endswith("/") else target.write_text("x")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert _cli("--strategies", "identification-d", "--no-figures", "--seeds", "0,1",
                "--out", str(tmp_path / "out")) == 1
    err = capsys.readouterr().err.strip()
    assert says in err and "\n" not in err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_a_scenario_files_name_is_never_a_path_outside_a_single_comparison(tmp_path):
    escape = tmp_path / "escape"
    (tmp_path / "s.toml").write_text(f'name = "{escape}"\n')
    assert _cli("--scenario", str(tmp_path / "s.toml"), "--strategies", "identification-d", "--no-figures",
                "--out", str(tmp_path / "out")) == 0
    assert not escape.exists() and (tmp_path / "out" / "summary.json").is_file()
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["scenario"] == str(escape)


def test_every_name_the_tool_removes_is_one_it_writes():
    assert set(FIGURE_NAMES) <= set(OUTPUT_FILES) and len(set(OUTPUT_FILES)) == len(OUTPUT_FILES)


def test_all_among_other_strategies_is_every_rule_and_those(tmp_path, capsys):
    assert named_strategies("all,oracle-d") == STRATEGIES + ("oracle-d",)
    assert named_strategies("ALL") == STRATEGIES
    with pytest.raises(ConfigError, match="'all' already holds posterior-d"):
        named_strategies("all,posterior-d")
    assert _cli("--strategies", "posterior-d,bogus", "--out", str(tmp_path / "out")) == 1
    err = capsys.readouterr().err.strip()
    assert "unknown rule 'bogus'" in err and "also takes all" in err and "oracle-d" in err and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_an_estimator_grid_case_is_a_scenario_and_the_help_says_so(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli_main(["compare", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "a case of the estimator grid" in help_text and "gaussian" in help_text and "stream-10" not in help_text
    assert _cli("--scenario", "gaussian", "--steps", "3", "--strategies", "identification-d", "--no-figures",
                "--out", str(tmp_path / "out")) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["scenario"] == "gaussian"


@pytest.mark.parametrize("kind", ["seeds", "grid"])
def test_an_interrupted_seeds_or_grid_run_leaves_the_earlier_one_whole(tmp_path, monkeypatch, kind):
    """The earlier outputs are removed only once the new runs are done: a Ctrl-C (or a crash)
    in the middle leaves the earlier comparison as it was."""
    from robustloc.sim import compare as compare_module

    out = tmp_path / "out"
    assert _cli("--strategies", "identification-d", "--seeds", "0,1", "--no-figures", "--out", str(out)) == 0
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(compare_module, "run_all", interrupted)
    with pytest.raises(KeyboardInterrupt):
        if kind == "seeds":
            compare_module.compare_seeds("paper-2016", seeds=(2, 3), runs=2, steps=6, strategies="identification-d",
                                         figures=False, out=out)
        else:
            from robustloc.sim.grid import compare_grid

            (tmp_path / "g.toml").write_text('strategies = ["identification-d"]\nscenarios = ["paper-2016"]\n'
                                             'runs = 2\nsteps = 6\n')
            compare_grid(tmp_path / "g.toml", out=out, figures=False)
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before
