"""A comparison records the problem it ran: summary.json's ``scenario_keys`` (and summary.md's
last section) are every key of the scenario as a scenario file writes them, so the out
folder alone reruns it, whatever became of the file the command named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from robustloc.cli import main as cli_main
from robustloc.sim.scenarios import PRESETS, RUNNABLE_CASES, load_scenario, scenario_toml

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "scenarios"

#: every key off paper-2016's, a fleet with biased compasses and a name TOML must quote
OWN = """\
name = "a \\"narrow\\" corridor, ±5 m"
source = [30.0, -0.25]
start = [0.0, 0.0]
start_heading_deg = -90.0
compass_bias_deg = 1.5
steps = 9
step = 0.2
step_rel_bound = 0.05
heading_bound_deg = 0.5
bearing_bound_deg = 4.0
bearing_noise = "student-t"
bearing_dof = 4.5
outlier_rate = 0.05
model_sigma = 0.001
sensor_frame = "body"
vehicles = [{start = [0.0, 1e-3], start_heading_deg = 45.0, compass_bias_deg = -2.0}, {start = [-1.0, 0.5]}]
"""


@pytest.mark.parametrize("name", [*PRESETS, *RUNNABLE_CASES, *sorted(str(p) for p in EXAMPLES.rglob("*.toml")), "own"])
def test_a_scenarios_keys_written_as_a_file_read_back_are_the_same_scenario(tmp_path, name):
    if name == "own":
        (tmp_path / "own.toml").write_text(OWN)
        name = str(tmp_path / "own.toml")
    scenario = load_scenario(name)
    written = tmp_path / "again.toml"
    written.write_text(scenario_toml(scenario.file_keys()))
    assert load_scenario(written) == scenario
    keys = scenario.file_keys(steps=7)
    assert keys["steps"] == 7 and load_scenario(_write(tmp_path / "seven.toml", keys)).steps == 7


def _write(path: Path, keys: dict) -> Path:
    path.write_text(scenario_toml(keys))
    return path


def test_the_summary_records_the_problem_and_its_text_reruns_the_same_runs(tmp_path):
    """A fleet file of every key, run with --steps other than its own; then the file removed:
    summary.json's scenario_keys, as a file, give runs.csv and paths.csv byte for byte."""
    own = tmp_path / "own.toml"
    own.write_text(OWN)
    flags = ["--runs", "2", "--steps", "6", "--strategies", "straight,posterior-d", "--no-figures", "--quiet"]
    assert cli_main(["compare", "--scenario", str(own), *flags, "--out", str(tmp_path / "first")]) == 0
    own.unlink()
    summary = json.loads((tmp_path / "first" / "summary.json").read_text())
    keys = summary["scenario_keys"]
    assert keys["steps"] == 6 and keys["sensor_frame"] == "body" and len(keys["vehicles"]) == 2
    assert keys["compass_bias_deg"] == 1.5 and keys["vehicles"][0]["compass_bias_deg"] == -2.0
    assert keys["vehicles"][1] == {"start": [-1.0, 0.5], "start_heading_deg": 0.0}   # no bias: none named
    md = (tmp_path / "first" / "summary.md").read_text()
    toml_text = md.split("## The scenario", 1)[1].split("```toml\n", 1)[1].split("```", 1)[0]
    assert toml_text == scenario_toml(keys)
    again = tmp_path / "again.toml"
    again.write_text(toml_text)
    assert cli_main(["compare", "--scenario", str(again), *flags, "--out", str(tmp_path / "second")]) == 0
    for name in ("runs.csv", "paths.csv"):
        assert (tmp_path / "second" / name).read_bytes() == (tmp_path / "first" / name).read_bytes()


@pytest.mark.parametrize("name", ["a \U0001F600 beyond the BMP", "DEL \\u007f, tab \\t, bell \\u0007", "back\\\\slash"])
def test_a_name_any_toml_string_can_hold_is_written_as_one_the_loader_reads(tmp_path, name):
    """A name beyond the BMP (JSON writes a surrogate pair, which TOML refuses) or with a
    control character comes back the same."""
    own = tmp_path / "own.toml"
    own.write_text(f'name = "{name}"\nsteps = 3\n', encoding="utf-8")
    scenario = load_scenario(own)
    again = tmp_path / "again.toml"
    again.write_text(scenario_toml(scenario.file_keys()), encoding="utf-8")
    assert load_scenario(again) == scenario


def test_a_grid_scenarios_summary_names_a_command_that_reruns_it(tmp_path):
    """A grid's scenario: its summary.md's command is the grid's (which takes no --scenario);
    the scenario section's own command, with its text as FILE.toml, gives runs.csv byte for byte."""
    import shlex

    from robustloc.sim.grid import compare_grid

    (tmp_path / "own.toml").write_text('name = "corridor"\n' + OWN.split("\n", 1)[1])   # a grid's name is a folder
    (tmp_path / "grid.toml").write_text('strategies = ["identification-d", "posterior-d"]\nscenarios = ["own.toml"]\n'
                                        'runs = 2\nsteps = 5\nseed = 3\nguard = false\ncandidates = 90\n'
                                        'baseline = "posterior-d"\n')
    _, (result,) = compare_grid(tmp_path / "grid.toml", out=tmp_path / "grid", figures=False)
    first = result.out
    md = (first / "summary.md").read_text()
    section = md.split("## The scenario", 1)[1]
    command = section.split("and `", 1)[1].split(" --out DIR`", 1)[0]
    (tmp_path / "FILE.toml").write_text(section.split("```toml\n", 1)[1].split("```", 1)[0])
    words = shlex.split(command)
    assert words[:2] == ["robustloc", "compare"] and "--no-guard" in words and words[words.index("--seed") + 1] == "3"
    words[words.index("FILE.toml")] = str(tmp_path / "FILE.toml")
    assert cli_main([*words[1:], "--out", str(tmp_path / "again"), "--no-figures", "--quiet"]) == 0
    for name in ("runs.csv", "paths.csv"):
        assert (tmp_path / "again" / name).read_bytes() == (first / name).read_bytes()
