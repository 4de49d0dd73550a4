"""An unmodelled compass bias (the scenario's ``compass_bias_deg``): validated as the other
truth keys, never read by the service, and the same truth in the sensors, the SITL rover
and the comparison's run: the rover steers by its compass (true heading = commanded - b), a
world-frame goniometer turns its reading by it, so the estimator sees the true world turned
by b about the start."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_sim_rover import guided_armed, sitl_factory  # noqa: F401  (the fixture: a SITL on real UDP, a pymavlink GCS)

from robustloc.cli import main as cli_main
from robustloc.errors import ConfigError
from robustloc.graphs.mission import MISSIONS
from robustloc.graphs.models import BearingNoise, azimuth, wrap_angle
from robustloc.scenario_files import load_mission
from robustloc.sim.compare_run import RunSpec, simulate_run
from robustloc.sim.rover import LegKind, RoverMotion
from robustloc.sim.scenarios import PRESETS, VehicleStart, load_scenario
from robustloc.sim.sensors import Compass, Goniometer

PAPER = PRESETS["paper-2016"]
#: paper-2016 with (almost) no noise: what the bias alone does
QUIET = PAPER.with_(name="quiet", step_rel_bound=0.0, heading_bound_deg=0.0, bearing_bound_deg=1e-4)


def _turned(point, about, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    d = np.asarray(point, dtype=float) - about
    return about + np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])


def test_a_scenario_file_carries_the_bias_per_vehicle_and_the_service_never_reads_it(tmp_path):
    path = tmp_path / "biased.toml"
    path.write_text('compass_bias_deg = 2.0\nvehicles = [{start = [1.0, 1.0], compass_bias_deg = -1.5}, '
                    '{start = [-1.0, 1.0]}]\n')
    scn = load_scenario(path)
    assert scn.compass_biases == pytest.approx((math.radians(2.0), math.radians(-1.5), 0.0))
    assert scn.for_vehicle(2).compass_bias_deg == -1.5 and scn.for_vehicle(3).compass_bias_deg == 0.0
    assert PAPER.compass_biases == (0.0,)
    # the service's reader skips it as truth: the mission is paper-2016's
    assert load_mission(path) == MISSIONS["paper-2016"].with_(name="biased")


@pytest.mark.parametrize("text, says", [
    ("compass_bias_deg = 200.0\n", "compass_bias_deg must be in [-180, 180] deg, got 200.0"),
    ('compass_bias_deg = "2"\n', "compass_bias_deg must be a number, got the string '2'"),
    ("compass_bias_deg = nan\n", "compass_bias_deg must be in [-180, 180] deg, got nan"),
    ("compass_bias_deg = true\n", "compass_bias_deg must be a number, got the boolean true"),
    ("vehicles = [{start = [1.0, 1.0], compass_bias_deg = -181}]\n",
     "vehicles: vehicle 2: compass_bias_deg must be in [-180, 180] deg, got -181"),
])
def test_a_bad_bias_is_one_line_and_nothing_is_written(tmp_path, capsys, text, says):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    assert cli_main(["compare", "--scenario", str(path), "--runs", "2", "--steps", "3", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert says in err and "\n" not in err
    assert not out.exists()
    with pytest.raises(ConfigError, match="compass_bias_deg"):
        load_scenario(path)


def test_a_bias_given_in_code_is_checked_too():
    with pytest.raises(ConfigError, match=r"compass_bias_deg must be in \[-180, 180\] deg"):
        PAPER.with_(compass_bias_deg=math.inf)
    with pytest.raises(ConfigError, match="vehicle 2: compass_bias_deg"):
        PAPER.with_(vehicles=(VehicleStart((1.0, 1.0), 0.0, 720.0),))


def test_the_compass_reads_above_the_truth_and_steers_below_it():
    b = math.radians(2.0)
    c = Compass(b)
    for h in (0.0, 1.0, math.pi - 0.01, -math.pi + 0.01):
        assert c.reads(h) == pytest.approx(wrap_angle(h + b))
        assert c.reads(c.steers(h)) == pytest.approx(h)    # steering to h, it reads h
    # no bias: every angle as it is, bit for bit (the default scenarios' results unchanged)
    for h in (-0.0, 0.0, 3.0, -math.pi):
        assert math.copysign(1.0, Compass().reads(h)) == math.copysign(1.0, h) and Compass().steers(h) == h


@pytest.mark.parametrize("frame, shift", [("world", 2.0), ("body", 0.0)])
def test_a_world_frame_goniometer_is_turned_by_the_bias_a_body_frame_one_is_not(frame, shift):
    noise = BearingNoise("uniform", math.radians(5.0))
    pose, heading = np.array([0.3, -0.2]), 0.4
    plain = Goniometer((0.0, 1.0), frame, np.random.default_rng(5))
    biased = Goniometer((0.0, 1.0), frame, np.random.default_rng(5), Compass(math.radians(2.0)))
    for _ in range(20):
        a, b = plain.measure(1, 0.0, pose, heading, noise), biased.measure(1, 0.0, pose, heading, noise)
        assert math.degrees(wrap_angle(b.azimuth - a.azimuth)) == pytest.approx(shift, abs=1e-9)
        assert b.true_azimuth == a.true_azimuth     # the truth is the geometry's, without the bias


@pytest.mark.parametrize("frame", ["world", "body"])
def test_the_estimator_sees_the_world_turned_by_the_bias_about_the_start(frame):
    """Without noise, the estimate converges on the true source turned by b about the start
    (the bias is a rotation of the whole picture the vehicle gives: no design can see it)."""
    b = 2.0
    scn = QUIET.with_(sensor_frame=frame, compass_bias_deg=b)
    res = simulate_run(RunSpec(scn, "identification-d", "graph", 0, 0, 40))
    est = np.array(res.rows[-1][7:9])
    turned = _turned(scn.source, scn.start_array, math.radians(b))
    assert np.hypot(*(est - turned)) < 1e-4
    assert res.rows[-1][9] == pytest.approx(2.0 * math.sin(math.radians(b) / 2.0), abs=1e-4)   # 2 rho sin(b/2)
    unbiased = simulate_run(RunSpec(scn.with_(compass_bias_deg=0.0), "identification-d", "graph", 0, 0, 40))
    assert unbiased.rows[-1][9] < 1e-4


def test_the_sitl_rover_and_the_comparison_drive_the_same_biased_truth():
    """The rover, seeded as comparison run 0, driven along the headings the run commanded,
    reaches the run's true positions: both steer by the same compass."""
    scn = PAPER.with_(compass_bias_deg=3.0)
    res = simulate_run(RunSpec(scn, "circle", "graph", 0, 11, 30))
    rover = RoverMotion(scn, seed=[11, 0])
    noise = scn.motion_noise
    assert rover.belief_heading == pytest.approx(math.radians(3.0))   # what its compass reads at the start
    for row in res.rows:
        alpha = row[14]
        rover.start_leg(rover.belief + scn.step * np.array([math.cos(alpha), math.sin(alpha)]), LegKind.GUIDED,
                        0.0, noise)
        rover.finish_leg()
        assert rover.true_pos == pytest.approx([row[11], row[12]], abs=1e-9)
        assert wrap_angle(rover.belief_heading - rover.true_heading) == pytest.approx(
            math.radians(3.0), abs=3 * noise.heading_std * math.sqrt(3.0))
    unbiased = simulate_run(RunSpec(PAPER, "circle", "graph", 0, 11, 30))
    assert unbiased.rows[-1][11:13] != res.rows[-1][11:13]


def test_the_sitl_over_mavlink_reports_the_compass_and_drives_turned(sitl_factory):
    """A real pymavlink ground station over UDP: ATTITUDE reports the heading the compass
    reads, the truth (``<prefix>/sim/truth`` records) is the belief turned by -b about the
    start, and the arrival bearings read b above the true azimuth."""
    b = math.radians(2.0)
    v, gcs, truth, bearings = sitl_factory(scenario=QUIET.with_(compass_bias_deg=2.0))
    att = gcs.recv("ATTITUDE", timeout=5, since=0)
    assert att is not None and att.yaw == pytest.approx(b, abs=1e-6)
    guided_armed(gcs)
    bearings.get(timeout=5)
    targets = [(0.01 * (k + 1), 0.004 * k) for k in range(4)]
    readings = []
    for x, y in targets:
        gcs.target(x, y)
        readings.append(bearings.get(timeout=5))
    v.stop()
    arrivals = [json.loads(t) for t in truth if json.loads(t)["event"] == "arrival"]
    assert len(arrivals) == len(targets)
    for rec, target, reading in zip(arrivals, targets, readings):
        assert rec["believed"][:2] == pytest.approx(target, abs=1e-6)
        assert [rec["x"], rec["y"]] == pytest.approx(_turned(target, np.zeros(2), -b), abs=1e-9)
        assert wrap_angle(rec["believed"][2] - rec["heading"]) == pytest.approx(b, abs=1e-9)
        true_az = azimuth(np.array(QUIET.source), np.array([rec["x"], rec["y"]]))
        assert reading.true_azimuth == pytest.approx(true_az, abs=1e-12)
        assert wrap_angle(reading.azimuth - true_az) == pytest.approx(b, abs=1e-5)


def test_a_comparison_with_a_bias_says_so_and_one_without_is_unchanged(tmp_path):
    from robustloc.sim.compare import compare

    biased = compare(PAPER.with_(name="biased", compass_bias_deg=2.0), runs=2, steps=3,
                     strategies="identification-d", out=tmp_path / "b", figures=False)
    assert biased.summary["compass_bias_deg"] == [2.0]
    assert "Unmodelled compass bias (vehicle 1): 2°" in (tmp_path / "b" / "summary.md").read_text()
    plain = compare(PAPER, runs=2, steps=3, strategies="identification-d", out=tmp_path / "p", figures=False)
    assert "compass_bias_deg" not in json.loads((tmp_path / "p" / "summary.json").read_text())
    assert "compass" not in (tmp_path / "p" / "summary.md").read_text()
    # the truth differs, so the runs do: the bias reached the runs
    assert biased.summary["strategies"]["identification-d"]["median_error"] != \
        plain.summary["strategies"]["identification-d"]["median_error"]
