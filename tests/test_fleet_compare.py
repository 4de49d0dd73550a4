"""The comparison with several robots: scenarios, lockstep rounds, outputs, and the service's decisions."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from compare_reference import one_robot_rows
from pymavlink.dialects.v20 import ardupilotmega as M
from test_policy import Outputs  # the service's outputs, keeping the targets it sends

from robustloc.errors import ConfigError
from robustloc.graphs.estimator import EstimatorConfig
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.journal import Journal
from robustloc.sim import compare_run
from robustloc.sim.compare import compare
from robustloc.sim.compare_run import COLUMNS, PATH_COLUMNS, RunSpec, simulate_run, vehicle_seed
from robustloc.sim.rover import LegKind, RoverMotion
from robustloc.sim.scenarios import MAX_VEHICLES, PRESETS, Scenario, VehicleStart, load_scenario

FLEET = Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "fleet-3.toml"


@pytest.fixture(scope="module")
def fleet() -> Scenario:
    return load_scenario(FLEET)


def _same(a, b) -> bool:
    """Rows equal value for value (nan equal to nan)."""
    return len(a) == len(b) and all(x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))
                                    for ra, rb in zip(a, b) for x, y in zip(ra, rb, strict=True))


# --- scenarios -------------------------------------------------------------------------------

def test_the_fleet_example_has_three_vehicles_around_the_paper_source(fleet):
    assert fleet.n_vehicles == 3 and fleet.source == PRESETS["paper-2016"].source
    assert np.allclose(np.hypot(*(fleet.starts - fleet.source_array).T), 1.0)
    second = fleet.for_vehicle(2)
    assert second.start == fleet.vehicles[0].start and second.n_vehicles == 1
    assert fleet.for_vehicle(1).start == fleet.start
    assert PRESETS["paper-2016"].n_vehicles == 1


@pytest.mark.parametrize("vehicles, message", [
    ("[{start = [1.0, nan]}]", "vehicle 2: start must be two finite numbers"),
    ("[{start = [1.0]}]", "vehicle 2: start must be two finite numbers"),
    ("[{start = [0.0, 1.0]}]", "vehicle 2: start must differ from source"),
    ("[{start = [1.0, 1.0]}, {start = [2.0, 2.0], start_heading_deg = inf}]", "vehicle 3: start_heading_deg"),
    ("[{start = [1.0, 1.0], speed = 2}]", "vehicle 2: unknown keys speed"),
    ("[{start_heading_deg = 3.0}]", "vehicle 2 needs a start"),
    ("[[1.0, 1.0]]", "vehicle 2 must be a table"),
    ('"two"', "vehicles must be a list of tables"),
    ("[" + ", ".join(["{start = [1.0, 1.0]}"] * MAX_VEHICLES) + "]", f"at most {MAX_VEHICLES} vehicles"),
])
def test_bad_vehicles_are_one_line_config_errors(tmp_path, vehicles, message):
    path = tmp_path / "bad.toml"
    path.write_text(f"vehicles = {vehicles}\n")
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert message in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_a_fleet_built_in_python_is_checked_the_same_way():
    two = PRESETS["paper-2016"].with_(vehicles=(VehicleStart((1, 1), 90),))
    assert two.n_vehicles == 2 and two.start_headings == (0.0, math.pi / 2) and two.vehicles[0].start == (1.0, 1.0)
    with pytest.raises(ConfigError, match="vehicle 2: start must differ from source"):
        PRESETS["paper-2016"].with_(vehicles=(VehicleStart((0.0, 1.0)),))


def test_a_vehicle_beyond_the_fleet_has_no_start(fleet):
    for bad in (0, 4, True, 2.0):
        with pytest.raises(ConfigError, match="has 3 vehicle"):
            fleet.for_vehicle(bad)
    with pytest.raises(ConfigError, match="has 3 vehicle"):
        RoverMotion(fleet, vehicle=4)
    assert RoverMotion(fleet, vehicle=3).true_pos.tolist() == list(fleet.vehicles[1].start)
    assert RoverMotion(PRESETS["paper-2016"], vehicle=3).true_pos.tolist() == list(PRESETS["paper-2016"].start)


def test_the_service_reads_a_fleet_file_as_its_mission_model():
    from robustloc.graphs.mission import MISSIONS
    from robustloc.scenario_files import load_mission

    assert load_mission(FLEET) == MISSIONS["paper-2016"].with_(name="fleet-3")


# --- one robot: the rows as the one-robot loop made them ---------------------------------------

@pytest.mark.parametrize("strategy", ["posterior-d", "adaptive-d", "random", "circle", "oracle-d"])
def test_one_vehicle_rows_are_the_one_robot_loops(strategy):
    scn = PRESETS["paper-2016"]
    spec = RunSpec(scn, strategy, "graph", 2, 5, 25)
    res = simulate_run(spec)
    assert _same(res.rows, one_robot_rows(spec))
    # its paths are the rows' robot columns, vehicle 1
    cols = [COLUMNS.index(c) for c in PATH_COLUMNS[4:]]
    assert [p[3] for p in res.paths] == [1] * 25
    assert _same([p[4:] for p in res.paths], [tuple(r[c] for c in cols) for r in res.rows])


# --- a fleet's run ------------------------------------------------------------------------------

def test_a_fleet_run_is_reproducible_and_makes_one_update_per_round(fleet, monkeypatch):
    updates, bearings = [], []
    real = compare_run.make_estimator

    def counted(*args, **kwargs):
        est = real(*args, **kwargs)
        update = est.update

        def counting_update():
            updates.append(1)
            bearings.append(len(est.bearing_arrays()[1]))
            return update()

        est.update = counting_update
        return est

    monkeypatch.setattr(compare_run, "make_estimator", counted)
    spec = RunSpec(fleet, "posterior-d", "graph", 1, 4, 12)
    a = simulate_run(spec)
    assert len(updates) == 12 + 1                              # the start, then one per round
    assert bearings == [3 * (k + 1) for k in range(13)]        # every vehicle's bearing in each
    monkeypatch.setattr(compare_run, "make_estimator", real)
    b = simulate_run(spec)
    assert _same(a.rows, b.rows) and _same(a.paths, b.paths)
    assert len(a.rows) == 12 and len(a.paths) == 36
    assert [p[3] for p in a.paths[:3]] == [1, 2, 3]
    c = simulate_run(RunSpec(fleet, "posterior-d", "graph", 1, 5, 12))
    assert not _same(a.paths, c.paths)
    # the fleet's bound uses every vehicle's positions: far below one robot's after one round
    one = simulate_run(RunSpec(fleet.for_vehicle(1), "posterior-d", "graph", 1, 4, 12))
    crlb = COLUMNS.index("crlb")
    assert a.rows[0][crlb] < 0.2 * one.rows[0][crlb] and math.isfinite(a.rows[0][crlb])


def test_vehicle_1_of_a_fleet_meets_the_one_robot_noise(fleet):
    """Vehicle 1's noise streams are the run's (the one robot's); the others' their own."""
    spec = RunSpec(fleet, "straight", "graph", 3, 9, 6)
    fleet_path = [p for p in simulate_run(spec).paths if p[3] == 1]
    alone = simulate_run(RunSpec(fleet.for_vehicle(1), "straight", "graph", 3, 9, 6))
    x, y = COLUMNS.index("robot_x"), COLUMNS.index("robot_y")
    # straight keeps the heading perpendicular to the first bearing: the same motion draws
    assert [(p[4], p[5]) for p in fleet_path] == [(r[x], r[y]) for r in alone.rows]
    assert vehicle_seed(9, 3, 1).entropy == [9, 3] and vehicle_seed(9, 3, 2).entropy == [9, 3, 2]


def test_vehicles_see_the_targets_decided_before_them(fleet):
    """Planning alone (the measurement path) changes the scores of vehicle 2's and 3's first
    decisions, never vehicle 1's (nothing is pending when it decides)."""
    shared = simulate_run(RunSpec(fleet, "posterior-d", "graph", 0, 2, 3))
    alone = simulate_run(RunSpec(fleet, "posterior-d", "graph", 0, 2, 3, share_targets=False))
    h, score = PATH_COLUMNS.index("heading"), PATH_COLUMNS.index("criterion_value")
    first_shared, first_alone = shared.paths[:3], alone.paths[:3]
    assert (first_shared[0][h], first_shared[0][score]) == (first_alone[0][h], first_alone[0][score])
    assert first_shared[1][score] != first_alone[1][score] and first_shared[2][score] != first_alone[2][score]
    assert first_shared[1][h] != first_alone[1][h]
    # the oracle too: each vehicle in turn on the truth's information with the earlier targets'
    shared = simulate_run(RunSpec(fleet, "oracle-d", "graph", 0, 2, 3))
    alone = simulate_run(RunSpec(fleet, "oracle-d", "graph", 0, 2, 3, share_targets=False))
    assert shared.paths[0][h] == alone.paths[0][h] and shared.paths[1][h] != alone.paths[1][h]
    assert {p[PATH_COLUMNS.index("mode")] for p in shared.paths} == {"oracle"}


def test_a_fleet_comparison_writes_every_vehicles_path(fleet, tmp_path):
    kw = dict(runs=2, steps=6, strategies="identification-d,posterior-d", seed=3)
    a = compare(FLEET, out=tmp_path / "a", jobs=1, figures=True, **kw)
    b = compare(FLEET, out=tmp_path / "b", jobs=2, figures=False, **kw)
    for name in ("runs.csv", "paths.csv"):
        assert (a.out / name).read_bytes() == (b.out / name).read_bytes(), name
    with open(a.out / "paths.csv", newline="") as fh:
        paths = list(csv.DictReader(fh))
    with open(a.out / "runs.csv", newline="") as fh:
        runs = list(csv.DictReader(fh))
    assert len(runs) == 2 * 2 * 6 and len(paths) == 3 * len(runs)
    assert tuple(paths[0]) == PATH_COLUMNS and {p["vehicle"] for p in paths} == {"1", "2", "3"}
    lead = {(r["strategy"], r["run"], r["step"]): r for r in runs}
    for p in paths:
        if p["vehicle"] == "1":
            assert p["robot_x"] == lead[p["strategy"], p["run"], p["step"]]["robot_x"]
    summary = json.loads((a.out / "summary.json").read_text())
    assert summary["vehicles"] == 3
    # the final distance is the fleet's mean range, run by run
    last = {s: np.mean([[float(p["distance"]) for p in paths if p["strategy"] == s and p["run"] == str(i)
                         and p["step"] == "6"] for i in range(2)]) for s in ("posterior-d",)}
    assert summary["strategies"]["posterior-d"]["final_distance"] == pytest.approx(last["posterior-d"], rel=1e-7)
    assert "3 vehicles in lockstep rounds" in (a.out / "summary.md").read_text()
    assert (a.out / "trajectories.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    one = compare("paper-2016", out=tmp_path / "one", runs=1, steps=4, strategies="posterior-d", figures=False)
    assert not (one.out / "paths.csv").exists() and one.summary["vehicles"] == 1


# --- the comparison's fleet decisions are the service's ------------------------------------------

@pytest.mark.parametrize("rule", ["posterior-d", "adaptive-d", "identification-d"])
def test_the_service_drives_a_fleet_as_the_comparison_does(tmp_path, fleet, rule):
    """ServiceCore in process (its journal a real SQLite file, MAVLink through pymavlink's
    codec) planning three SITL rovers' motion (sim.rover.RoverMotion, each seeded as the
    comparison's vehicle) in lockstep rounds: every vehicle arrives and takes its bearing,
    then one flush. The service plans each vehicle in turn, and its headings are the
    comparison's run step by step (up to the float32 of MAVLink's positions)."""
    steps, seed, run = 15, 7, 2
    ids = (1, 2, 3)
    config = ServiceConfig(vehicles=ids, max_steps=steps, criterion=rule, journal=str(tmp_path / "j.db"),
                           scenario=str(FLEET), lag=EstimatorConfig().lag)
    now = [100.0]
    out = Outputs()
    journal = Journal(config.journal)
    core = ServiceCore(config, journal, out, clock=lambda: now[0])
    mavs = {v: M.MAVLink(None, srcSystem=v, srcComponent=M.MAV_COMP_ID_AUTOPILOT1) for v in ids}
    rovers = {v: RoverMotion(fleet, vehicle=v, seed=(seed, run)) for v in ids}   # each derives its own (fleet_seed)
    readings: dict[int, list] = {v: [] for v in ids}
    for v in ids:
        rovers[v].bearing_sinks.append(readings[v].append)
    t = {v: 0.1 for v in ids}

    def wire(v, msg):
        return mavs[v].decode(bytearray(msg.pack(mavs[v])))

    def arrive(v):   # telemetry at the rover's belief, then its bearing there
        x, y = rovers[v].belief
        core.handle_mavlink(v, wire(v, mavs[v].local_position_ned_encode(int(round(t[v] * 1000)), x, y, 0, 0, 0, 0)),
                            now[0])
        rovers[v].take_bearing("bearing", t[v], fleet.bearing_noise_model)
        core.handle_bearing_payload(v, readings[v][-1].to_message().to_bytes(), now[0])

    served = {v: [] for v in ids}
    try:
        for v in ids:
            hb = mavs[v].heartbeat_encode(M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                          M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED, 15, 4)
            core.handle_mavlink(v, wire(v, hb), now[0])
            arrive(v)
        for _ in range(steps):
            before = len(out.targets)
            core.flush(now[0])
            sent = out.targets[before:]
            assert [v for v, _x, _y in sent] == list(ids)     # every vehicle, in turn, vehicle 1 first
            for v, x, y in sent:
                cur = rovers[v].belief
                served[v].append(math.atan2(y - cur[1], x - cur[0]))
                rovers[v].start_leg(np.array([x, y]), LegKind.GUIDED, 0.0, fleet.motion_noise)
                rovers[v].finish_leg()
            for v in ids:
                t[v] = round(t[v] + 0.1, 3)
                now[0] += 0.01
                arrive(v)
        core.flush(now[0])
        final = core.snapshot.source
    finally:
        journal.close()
    ref = simulate_run(RunSpec(fleet, rule, "graph", run, seed, steps))
    h = PATH_COLUMNS.index("heading")
    for v in ids:
        compared = [p[h] for p in ref.paths if p[3] == v]
        diff = [abs(math.remainder(a - b, 2 * math.pi)) for a, b in zip(served[v], compared, strict=True)]
        assert max(diff) < 1e-4, (rule, v, max(diff), int(np.argmax(diff)))
    last = ref.rows[-1]
    assert math.dist(final, (last[COLUMNS.index("est_x")], last[COLUMNS.index("est_y")])) < 1e-3
    # and the check can fail: vehicles planning alone are not what the service does
    alone = simulate_run(RunSpec(fleet, rule, "graph", run, seed, steps, share_targets=False))
    gaps = [abs(math.remainder(a - p[h], 2 * math.pi)) for v in ids
            for a, p in zip(served[v], [p for p in alone.paths if p[3] == v])]
    assert max(gaps) > 1e-3
