"""Scenarios away from the paper's geometry (docs/science.md, "Off the paper's geometry"):
what a user's scenario file may ask for, and that the comparison and the estimator say
the truth there."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from robustloc.cli import main
from robustloc.errors import ConfigError
from robustloc.sim.compare_run import RunSpec, simulate_run
from robustloc.sim.scenarios import MIN_START_RANGE_M, PRESETS, VehicleStart, load_scenario

PAPER = PRESETS["paper-2016"]


@pytest.mark.parametrize("offset", [1e-320, 1e-200, 1e-12, 0.5 * MIN_START_RANGE_M])
def test_a_start_all_but_on_the_source_is_a_one_line_config_error(tmp_path, capsys, offset):
    """A start a denormal distance from the source made the CRLB's 1/rho^2 divide by zero
    (ZeroDivisionError, a traceback); any start nearer than MIN_START_RANGE_M is "on the
    source" and refused before anything is written, as a start exactly on it is."""
    path = tmp_path / "on-source.toml"
    path.write_text(f"source = [0.0, {offset!r}]\n")
    with pytest.raises(ConfigError, match=r"start must differ from source by at least 1e-9 m") as err:
        load_scenario(path)
    assert "\n" not in str(err.value)
    out = tmp_path / "out"
    assert main(["compare", "--scenario", str(path), "--runs", "2", "--steps", "3", "--strategies", "straight",
                 "--no-figures", "--quiet", "--out", str(out)]) == 1
    err_text = capsys.readouterr().err
    assert err_text.count("\n") == 1 and "start must differ from source" in err_text and "Traceback" not in err_text
    assert not out.exists()


def test_a_fleet_vehicle_all_but_on_the_source_is_refused_the_same_way():
    with pytest.raises(ConfigError, match=r"vehicle 2: start must differ from source by at least 1e-9 m, got 9.99e-14 m"):
        PAPER.with_(vehicles=(VehicleStart((0.0, 1.0 + 1e-13)),))


def test_a_start_just_off_the_source_runs_every_kind_of_rule():
    """At the floor itself a run is defined: the estimator, a planner rule and an oracle
    drive it without a crash and end with a finite error (the source is a step or less
    away the whole run)."""
    near = PAPER.with_(name="near", source=(0.0, 2 * MIN_START_RANGE_M))
    for strategy in ("adaptive-d", "posterior-d", "oracle-d"):
        res = simulate_run(RunSpec(near, strategy, "graph", 0, 0, 12))
        assert res.crash == "" and res.planner_errors == 0, (strategy, res.crash)
        assert math.isfinite(res.rows[-1][9]) and res.rows[-1][9] < 10 * near.step, (strategy, res.rows[-1][9])


def test_a_wide_range_uncertainty_puts_no_expected_hypothesis_on_the_robot():
    """A model discrepancy sigma_f of 1e7 m (the largest a scenario takes) makes the inverse
    range's spread huge: a sigma point then lay ~1e-12 m from the robot, where the past
    bearings' information (1/rho^2) was singular, and np.linalg.inv raised LinAlgError out of
    the plan (it killed ``robustloc compare --estimator implicit`` on such a scenario). The
    hypotheses now stay within MAX_RANGE_FACTOR of the estimated range either way."""
    from robustloc.graphs.guard import TrapGuard
    from robustloc.graphs.models import MotionNoise, azimuth
    from robustloc.graphs.planner import MAX_RANGE_FACTOR, PlannerState, expectation_hypotheses, plan_heading

    src = np.array([0.0, 1.0])
    u = np.stack([np.zeros(12), np.arange(12) * 0.01], 1) + np.stack([np.arange(12) * 0.004, np.zeros(12)], 1)
    az = azimuth(src, u) + np.linspace(-0.1, 0.1, 12)
    joint = np.diag([1e-6, 1e-6, 1e-2, 1e-2])
    state = PlannerState(u, az, np.array([0.03, 0.2]), u[-1], 0.01, MotionNoise(), PAPER.bearing_std, 1e7, joint)
    points, _, priors = expectation_hypotheses(state)
    rho = float(np.hypot(*(state.source - state.current)))
    ranges = np.hypot(points[:, 0], points[:, 1])
    assert ranges.min() >= rho / MAX_RANGE_FACTOR * (1 - 1e-12) and ranges.max() <= rho * MAX_RANGE_FACTOR * (1 + 1e-12)
    assert np.all(np.isfinite(priors))
    heading = plan_heading(state, "posterior-d", guard=TrapGuard.off(), horizon=20, expectation=True).heading
    assert math.isfinite(heading)


def test_the_implicit_estimator_with_the_largest_model_discrepancy_runs_the_expected_family():
    scn = load_scenario(str(Path(__file__).resolve().parents[1] / "examples/scenarios/edge/model-sigma.toml"))
    for strategy in ("adaptive-d", "expected-d"):
        res = simulate_run(RunSpec(scn, strategy, "implicit", 0, 0, 40))
        assert res.crash == "" and res.planner_errors == 0, (strategy, res.crash, res.planner_errors)
