"""`robustloc demo` (the SITL rovers and the service over loopback Zenoh) decides as
`robustloc compare` does for the same scenario and seed: a body-frame sensor on a rover
that does not start facing +x (its start pose needs the ATTITUDE that comes after its
first position), and a fleet, which the demo runs in lockstep rounds as the comparison."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

from robustloc.demo import DemoOptions, run_demo_mission
from robustloc.sim.compare_run import COLUMNS, RunSpec, simulate_run
from robustloc.sim.scenarios import load_scenario

FLEET = "examples/scenarios/fleet-3.toml"


def _scenario_file(tmp_path, text: str):
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("heading", [180.0, 90.0])
def test_a_body_frame_rover_facing_away_is_planned_as_the_comparison_plans_it(tmp_path, heading):
    path = _scenario_file(tmp_path, f'name = "behind"\nsensor_frame = "body"\nstart_heading_deg = {heading}\n'
                                    'source = [1.0, 2.0]\nstep = 0.05\n')
    steps, seed = 12, 2
    result = run_demo_mission(DemoOptions(out=tmp_path / "demo", steps=steps, seed=seed, scenario=str(path),
                                          criterion="adaptive-d", quiet=True))
    ref = simulate_run(RunSpec(load_scenario(path), "adaptive-d", "graph", 0, seed, steps))
    assert result.completed and result.steps == steps
    rows = [dict(zip(COLUMNS, r)) for r in ref.rows]
    assert result.estimate == pytest.approx((rows[-1]["est_x"], rows[-1]["est_y"]), abs=1e-5)
    # the first move is the comparison's (away from the source with the start heading taken as 0)
    first = next(r for r in result.truth if r.get("event") == "arrival")
    row = next(r for r in rows if r["step"] == 1)
    assert math.dist((first["x"], first["y"]), (row["robot_x"], row["robot_y"])) < 1e-3


def test_a_fleet_demo_runs_in_rounds_as_the_comparison(tmp_path):
    steps, seed = 6, 1
    result = run_demo_mission(DemoOptions(out=tmp_path / "demo", steps=steps, seed=seed, scenario=FLEET,
                                          criterion="posterior-d", quiet=True))
    scenario = load_scenario(FLEET)
    ref = simulate_run(RunSpec(scenario, "posterior-d", "graph", 0, seed, steps))
    assert result.completed and result.steps == steps * scenario.n_vehicles
    # --steps is per vehicle: the table's total says so
    assert "\nsteps                         18 (6 a vehicle x 3 vehicles)\n" in result.table()
    last = dict(zip(COLUMNS, ref.rows[-1]))
    assert result.estimate == pytest.approx((last["est_x"], last["est_y"]), abs=1e-5)


def test_a_demo_that_never_resolves_the_range_says_so(tmp_path):
    """A source 58 m away after 6 steps of 1 cm: the demo's estimate is the pre-entry one,
    with no covariance, and the table says why it is not observable."""
    path = _scenario_file(tmp_path, 'name = "far"\nsource = [50.0, -30.0]\n')
    result = run_demo_mission(DemoOptions(out=tmp_path / "demo", steps=6, scenario=str(path), quiet=True))
    assert result.completed and not result.observable and result.sigma_axes is None
    assert result.estimate_reason.startswith("range not yet resolved")
    assert "observable                    no: range not yet resolved" in result.table()
    # the estimate row says its numbers are no estimate of the source yet
    est_row = next(ln for ln in result.table().splitlines() if ln.startswith("estimate "))
    assert est_row.endswith(" m (a placeholder: the source is not observable yet)")


def test_a_demo_whose_rover_fails_ends_at_once_naming_it(tmp_path, monkeypatch):
    """A rover's loop raising mid-mission (here its telemetry, once the vehicle has moved) ends
    the demo with the rover's error at once; it used to wait out --timeout (600 s) for a
    mission the dead rover could not finish."""
    import time

    from robustloc.errors import TransportError
    from robustloc.sim import telemetry

    real = telemetry.build

    def failing(mav, name, **kw):
        if name == "LOCAL_POSITION_NED" and math.hypot(*kw["belief"][:2]) > 0.025:   # a few steps out
            raise ValueError("injected telemetry fault")
        return real(mav, name, **kw)

    monkeypatch.setattr(telemetry, "build", failing)
    t0 = time.monotonic()
    with pytest.raises(TransportError, match="vehicle 1: SITL rover loop failed: injected telemetry fault"):
        run_demo_mission(DemoOptions(out=tmp_path / "demo", steps=120, criterion="adaptive-d", quiet=True,
                                     timeout=120.0))
    assert time.monotonic() - t0 < 60


def test_the_demo_table_prints_a_millimetre_geometry_in_its_significant_digits():
    """A source 1 mm from the start: the table's metres take the decimals of the range
    (it printed the estimate (-0.0000, 0.0007), the error 0.0003 m)."""
    from robustloc.demo import DemoResult

    r = DemoResult(completed=True, steps=40, estimate=(-1.234e-5, 7.0456e-4), source=(0.0, 0.001), error=2.98e-4,
                   sigma_axes=(3.1e-4, 1.2e-4), wall_s=3.0, criterion="posterior-d", journal="j.db", bearings=41,
                   observable=True, initial_range=0.001)
    table = r.table()
    assert "(-0.000012, 0.000705) m" in table and "0.000298 m" in table and "0.000310 m x 0.000120 m" in table
    paper = DemoResult(completed=True, steps=120, estimate=(0.018, 0.9913), source=(0.0, 1.0), error=0.0199,
                       sigma_axes=None, wall_s=1.9, criterion="posterior-d", journal="j.db", bearings=121,
                       initial_range=1.0)
    assert "(0.0180, 0.9913) m" in paper.table() and "0.0199 m" in paper.table()


def test_a_fleets_paths_take_no_colour_of_the_estimate_source_or_belief_and_the_figure_names_its_command(
        tmp_path, monkeypatch):
    """Four vehicles: the third's path was drawn in the estimate's and its ellipse's green (C2),
    the fourth's in a red (C3) beside the source's; every path now has its own colour, none of
    the estimate's, the ellipse's, the belief's or the source's, and the figure names the
    command that drew it and the date, as the comparison's do."""
    import matplotlib
    from matplotlib.colors import same_color

    import robustloc.demo as demo

    path = _scenario_file(tmp_path, 'name = "four"\nsource = [3.0, 1.0]\nvehicles = [{start = [0.0, 1.0]}, '
                                    '{start = [1.0, 0.0]}, {start = [1.0, 1.0]}]\n')
    scenario = load_scenario(path)
    truth = [{"vehicle": v, "x": x + 0.01 * k, "y": y, "believed": [x + 0.01 * k, y]}
             for v, (x, y) in enumerate(scenario.starts.tolist(), start=1) for k in range(3)]
    result = demo.DemoResult(completed=True, steps=8, estimate=(2.9, 1.1), source=scenario.source, error=0.14,
                             sigma_axes=(0.1, 0.05), wall_s=1.0, criterion="posterior-d", journal="j.db",
                             bearings=8, truth=truth, observable=True, initial_range=scenario.initial_range)
    figures = []
    monkeypatch.setattr(demo, "save_figure", lambda fig, where: figures.append(fig))
    command = f"robustloc demo --scenario {path} --steps 2"
    demo.plot_trajectory(result, [[0.01, 0.0], [0.0, 0.0025]], tmp_path / "t.png", scenario, command)
    (fig,) = figures
    lines = {ln.get_label(): ln.get_color() for ln in fig.axes[0].get_lines()}
    paths = [lines[f"true path {v}"] for v in range(1, 5)]
    assert len({matplotlib.colors.to_hex(c) for c in paths}) == 4
    others = [lines["estimate"], lines["3-sigma ellipse"], lines["odometry belief"], lines["true source"]]
    assert not any(same_color(p, o) for p in paths for o in others)
    assert any(command in t.get_text() for t in fig.texts)
    matplotlib.pyplot.close(fig)


def test_the_demo_tables_steps_name_each_vehicles_when_they_differ():
    from robustloc.demo import DemoResult

    def row(**kw):
        r = DemoResult(completed=False, estimate=None, source=(0.0, 1.0), error=None, sigma_axes=None, wall_s=1.0,
                       criterion="posterior-d", journal="j.db", bearings=3, **kw)
        return next(ln for ln in r.table().splitlines() if ln.startswith("steps "))

    assert row(steps=11, vehicle_steps={"1": 6, "2": 5}).endswith("  11 (vehicle 1: 6, vehicle 2: 5)")
    assert row(steps=6, vehicle_steps={"1": 6}).endswith("  6")
    assert row(steps=6).endswith("  6")


def test_the_demo_figures_title_names_each_vehicles_steps_when_they_differ(tmp_path, monkeypatch):
    """A fleet whose vehicles ended apart (6 and 5 steps): the title is not 11 // 2 = "5 steps x 2"."""
    import matplotlib

    from robustloc import demo

    matplotlib.use("Agg")
    path = tmp_path / "two.toml"
    path.write_text('source = [3.0, 1.0]\nvehicles = [{start = [1.0, 0.0]}]\n')
    scenario = load_scenario(path)
    figures = []
    monkeypatch.setattr(demo, "save_figure", lambda fig, where: figures.append(fig))
    for per, title in (({"1": 6, "2": 5}, "11 steps (6, 5)"), ({"1": 6, "2": 6}, "6 steps x 2 vehicles")):
        result = demo.DemoResult(completed=False, steps=sum(per.values()), estimate=None, source=scenario.source,
                                 error=None, sigma_axes=None, wall_s=1.0, criterion="posterior-d", journal="j.db",
                                 bearings=3, vehicle_steps=per, initial_range=scenario.initial_range)
        demo.plot_trajectory(result, None, tmp_path / "t.png", scenario, "robustloc demo")
        assert f", {title}, " in figures[-1].axes[0].get_title()
        matplotlib.pyplot.close(figures[-1])


@pytest.mark.parametrize("argv", [["robustloc"], ["robustloc", "-v", "compare"]])
def test_the_demo_figure_names_a_command_that_runs_its_options(tmp_path, monkeypatch, argv):
    """Run from code (or from another command): every option off its default, none as "None",
    each word quoted, so the stamp's text parses back to the same options."""
    import argparse
    import shlex

    from robustloc import demo

    monkeypatch.setattr(sys, "argv", argv)
    opts = demo.DemoOptions(out=tmp_path / "my demo", camera=True, steps=None, seed=3, scenario="far-source.toml",
                            criterion="lookahead-d", candidates=90, estimator="implicit", guard=False, timeout=30.0)
    words = shlex.split(demo.demo_command(opts))
    assert words[:2] == ["robustloc", "demo"] and "None" not in words
    ap = argparse.ArgumentParser()
    demo.register(ap.add_subparsers())
    args = ap.parse_args(words[1:])
    assert (Path(args.out), args.camera, args.steps, args.seed, args.scenario, args.criterion, args.candidates,
            args.estimator, args.guard, args.timeout) == (opts.out, True, None, 3, opts.scenario, opts.criterion,
                                                          90, "implicit", False, 30.0)
    assert shlex.split(demo.demo_command(demo.DemoOptions()))[2:] == ["--out", "out/demo"]
    monkeypatch.setattr(sys, "argv", ["robustloc", "-v", "demo", "--out", "a b"])
    assert shlex.split(demo.demo_command(opts)) == ["robustloc", "demo", "--out", "a b"]


def test_a_fleet_of_sixteen_draws_no_two_paths_alike(tmp_path, monkeypatch):
    """Seven colours are the paths': the eighth vehicle's path was the first's, colour and style."""
    import matplotlib

    from robustloc import demo

    matplotlib.use("Agg")
    more = ", ".join(f"{{start = [{k}.0, 2.0]}}" for k in range(1, 16))
    path = tmp_path / "sixteen.toml"
    path.write_text(f"source = [30.0, 1.0]\nvehicles = [{more}]\n")
    scenario = load_scenario(path)
    truth = [{"vehicle": v, "x": x + 0.01 * k, "y": y} for v, (x, y) in enumerate(scenario.starts.tolist(), start=1)
             for k in range(2)]
    figures = []
    monkeypatch.setattr(demo, "save_figure", lambda fig, where: figures.append(fig))
    result = demo.DemoResult(completed=False, steps=0, estimate=None, source=scenario.source, error=None,
                             sigma_axes=None, wall_s=1.0, criterion="posterior-d", journal="j.db", bearings=0,
                             truth=truth, initial_range=scenario.initial_range)
    demo.plot_trajectory(result, None, tmp_path / "t.png", scenario, "robustloc demo")
    drawn = [(matplotlib.colors.to_hex(ln.get_color()), ln.get_linestyle()) for ln in figures[0].axes[0].get_lines()
             if ln.get_label().startswith("true path")]
    assert len(drawn) == 16 and len(set(drawn)) == 16
    assert "--" not in {style for _, style in drawn}   # the odometry belief's
    matplotlib.pyplot.close(figures[0])
