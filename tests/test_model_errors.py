"""The world is not the mission model: the scenario's unmodelled errors (MODEL_ERROR_KEYS:
bearing_noise_scale, bearing_bias_deg, outlier_burst, step_scale_error, heading_drift_deg,
bearing_lag_steps). Validated as the other truth keys and never read by the service; none by
default, bit for bit; each reaches the goniometer, the comparison's run and (all but the lag)
the SITL rover, over its real MAVLink too; and the comparison's NEES test calls the
estimate overconfident when the bearings are noisier than it is told (docs/science.md, when
the model is wrong)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_sim_rover import guided_armed, sitl_factory  # noqa: F401  (the fixture: a SITL on real UDP, a pymavlink GCS)

from robustloc.errors import ConfigError
from robustloc.graphs.models import BearingNoise, azimuth, wrap_angle
from robustloc.scenario_files import MODEL_ERROR_KEYS, TRUTH_KEYS, load_mission
from robustloc.sim.compare_run import RunSpec, lagged_pose, simulate_run
from robustloc.sim.rover import LegKind, RoverMotion
from robustloc.sim.scenarios import PRESETS, load_scenario, scenario_toml
from robustloc.sim.sensors import Goniometer, SensorErrors

PAPER = PRESETS["paper-2016"]
NOISE = BearingNoise("uniform", math.radians(5.0))
POSE, HEADING = np.array([0.3, -0.2]), 0.4


def test_the_keys_are_truth_never_the_service_s_and_none_by_default(tmp_path):
    assert set(MODEL_ERROR_KEYS) <= set(TRUTH_KEYS)
    assert PAPER.model_errors == {} and all(getattr(PAPER, k) == v for k, v in MODEL_ERROR_KEYS.items())
    path = tmp_path / "wrong.toml"
    path.write_text("bearing_noise_scale = 2.0\nbearing_bias_deg = 3.0\noutlier_rate = 0.05\noutlier_burst = 8\n"
                    "step_scale_error = 0.02\nheading_drift_deg = 0.05\nbearing_lag_steps = 1.5\n")
    scn = load_scenario(path)
    assert scn.model_errors == {"bearing_noise_scale": 2.0, "bearing_bias_deg": 3.0, "outlier_burst": 8,
                                "step_scale_error": 0.02, "heading_drift_deg": 0.05, "bearing_lag_steps": 1.5}
    assert load_mission(path) == PAPER.mission().with_(name="wrong", outlier_rate=0.05)   # the service's: none of them
    # the scenario's file keys name them (only where set) and read back into the same scenario
    again = tmp_path / "again.toml"
    again.write_text(scenario_toml(scn.file_keys()))
    assert load_scenario(again) == scn
    assert not set(MODEL_ERROR_KEYS) & set(PAPER.file_keys())


@pytest.mark.parametrize("text, message", [
    ("outlier_burst = 2.5\n", "outlier_burst must be an integer in [1, 1000] bearings, got 2.5"),
    ("outlier_burst = 0\n", "outlier_burst must be in [1, 1000] bearings, got 0"),
    ("bearing_noise_scale = 0\n", "bearing_noise_scale must be in (0, 4], got 0"),
    ("bearing_bound_deg = 77.9\nbearing_noise_scale = 2.0\n", "bearing_noise_scale 2 makes the true bearing std 90 deg, above 45 deg"),
    ("bearing_lag_steps = -1\n", "bearing_lag_steps must be in [0, 10] steps, got -1"),
    ("heading_drift_deg = nan\n", "heading_drift_deg must be in [-10, 10] deg a step, got nan"),
    ("step_scale_error = true\n", "step_scale_error must be a number, got the boolean true"),
])
def test_a_bad_value_is_one_line_naming_the_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_a_goniometer_without_errors_reads_as_before_bit_for_bit():
    noisy = BearingNoise("gaussian", math.radians(5.0), outlier_rate=0.1)
    plain = Goniometer((0.0, 1.0), "world", np.random.default_rng(3))
    none = Goniometer((0.0, 1.0), "world", np.random.default_rng(3), errors=SensorErrors())
    rng = np.random.default_rng(3)
    for _ in range(50):
        a, b = plain.measure(1, 0.0, POSE, HEADING, noisy), none.measure(1, 0.0, POSE, HEADING, noisy)
        assert a.azimuth == b.azimuth == wrap_angle(azimuth(np.array([0.0, 1.0]), POSE) + noisy.sample(rng))


@pytest.mark.parametrize("frame", ["world", "body"])
def test_the_scaled_noise_and_the_bias_are_in_the_reading_not_in_its_sigma_or_truth(frame):
    plain = Goniometer((0.0, 1.0), frame, np.random.default_rng(5))
    wrong = Goniometer((0.0, 1.0), frame, np.random.default_rng(5), errors=SensorErrors(2.0, math.radians(3.0)))
    for _ in range(40):
        a, b = plain.measure(1, 0.0, POSE, HEADING, NOISE), wrong.measure(1, 0.0, POSE, HEADING, NOISE)
        e_a, e_b = wrap_angle(a.azimuth - a.true_azimuth), wrap_angle(b.azimuth - b.true_azimuth)
        assert e_b == pytest.approx(2.0 * e_a + math.radians(3.0), abs=1e-12)   # the same draw, twice, plus 3 deg
        assert b.sigma == a.sigma == NOISE.std and b.true_azimuth == a.true_azimuth


def test_outliers_come_in_bursts_of_the_given_length_at_about_the_rate():
    noise = BearingNoise("uniform", 1e-6, outlier_rate=0.05)      # an outlier is never inside the noise band
    rng_plain, rng_burst = np.random.default_rng(9), np.random.default_rng(9)
    plain = Goniometer((0.0, 1.0), "world", rng_plain)
    burst = Goniometer((0.0, 1.0), "world", rng_burst, errors=SensorErrors(burst=8))
    wild = []
    for _ in range(20000):
        plain.measure(1, 0.0, POSE, HEADING, noise)
        r = burst.measure(1, 0.0, POSE, HEADING, noise)
        wild.append(abs(wrap_angle(r.azimuth - r.true_azimuth)) > noise.bound * 1.001)
    # the same number of draws a reading: the two streams stay aligned
    assert rng_plain.random() == rng_burst.random()
    runs, n = [], 0
    for w in wild + [False]:
        if w:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    # a burst is 8 outliers (two may touch: a run of 16)
    assert all(r % 8 == 0 for r in runs) and np.median(runs) == 8 and len(runs) > 50
    assert 0.035 < np.mean(wild) < 0.05


def test_lagged_pose_goes_back_along_the_path_with_the_leg_s_heading():
    path = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.1), (1.0, 1.0, 0.2), (1.0, 3.0, 0.3)]
    p, h = lagged_pose(path, 0.0)
    assert list(p) == [1.0, 3.0] and h == 0.3
    p, h = lagged_pose(path, 0.5)
    assert list(p) == [1.0, 2.0] and h == 0.3         # halfway along the last leg, its heading
    p, h = lagged_pose(path, 2.0)
    assert list(p) == [1.0, 0.0] and h == 0.1
    p, h = lagged_pose(path, 7.0)                     # longer than the path: the start
    assert list(p) == [0.0, 0.0] and h == 0.0


def _steps(res) -> np.ndarray:
    xy = np.array([PAPER.start] + [r[11:13] for r in res.rows])
    return np.diff(xy, axis=0)


def test_the_comparison_drives_each_error():
    base = simulate_run(RunSpec(PAPER, "circle", "graph", 0, 4, 40))
    headings = np.array([r[14] for r in base.rows])
    # a 2 % odometry scale error: every true step 1.02 x the unscaled one (same draws)
    longer = simulate_run(RunSpec(PAPER.with_(step_scale_error=0.02), "circle", "graph", 0, 4, 40))
    assert [r[14] for r in longer.rows] == list(headings)            # circle: the same commands
    ratio = np.hypot(*_steps(longer).T) / np.hypot(*_steps(base).T)
    assert ratio == pytest.approx(1.02, abs=1e-9)
    # a drifting compass: at step k the robot goes k x drift (+ its first bias) right of the command
    drift = math.radians(0.5)
    turned = simulate_run(RunSpec(PAPER.with_(heading_drift_deg=0.5), "circle", "graph", 0, 4, 40))
    off = [wrap_angle(math.atan2(d[1], d[0]) - a) - wrap_angle(math.atan2(e[1], e[0]) - a)
           for d, e, a in zip(_steps(turned), _steps(base), headings)]
    assert off == pytest.approx([-(k + 1) * drift for k in range(40)], abs=1e-9)
    # each unmodelled bearing error changes the estimate (it reached the estimator)
    for changes in ({"bearing_noise_scale": 2.0}, {"bearing_bias_deg": 3.0}, {"bearing_lag_steps": 2.0}):
        res = simulate_run(RunSpec(PAPER.with_(**changes), "circle", "graph", 0, 4, 40))
        assert res.rows[-1][7:9] != base.rows[-1][7:9]


def test_a_bearing_lag_measures_from_the_pose_lag_steps_back():
    """Without noise, the estimator given bearings taken a step late sees the same bearings
    as a goniometer at the true positions a step back (lagged_pose) would give."""
    quiet = PAPER.with_(name="quiet", step_rel_bound=0.0, heading_bound_deg=0.0, bearing_bound_deg=1e-4)
    res = simulate_run(RunSpec(quiet.with_(bearing_lag_steps=1.0), "circle", "graph", 0, 0, 30))
    xy = [quiet.start] + [tuple(r[11:13]) for r in res.rows]
    # with a lag of one step, step k's bearing is from the true position of step k - 1: the
    # estimate is the source the lagged bearings point at, off the true one
    lagged = np.array([azimuth(quiet.source_array, np.array(xy[max(k - 1, 0)])) for k in range(len(xy))])
    stamped = np.array([azimuth(quiet.source_array, np.array(p)) for p in xy])
    assert np.max(np.abs(lagged - stamped)) > math.radians(0.3)
    assert res.rows[-1][9] > 1e-3 > simulate_run(RunSpec(quiet, "circle", "graph", 0, 0, 30)).rows[-1][9]


def test_the_sitl_rover_and_the_comparison_drive_the_same_wrong_odometry():
    scn = PAPER.with_(step_scale_error=0.02, heading_drift_deg=0.2, compass_bias_deg=1.0)
    res = simulate_run(RunSpec(scn, "circle", "graph", 0, 11, 25))
    rover = RoverMotion(scn, seed=[11, 0])
    for row in res.rows:
        alpha = row[14]
        rover.start_leg(rover.belief + scn.step * np.array([math.cos(alpha), math.sin(alpha)]), LegKind.GUIDED,
                        0.0, scn.motion_noise)
        rover.finish_leg()
        assert rover.true_pos == pytest.approx([row[11], row[12]], abs=1e-12)
    assert rover.compass.bias == pytest.approx(math.radians(1.0 + 25 * 0.2))


def test_the_sitl_over_mavlink_sends_the_wrong_bearings(sitl_factory):
    """A real pymavlink ground station over UDP drives the SITL: its bearings carry the
    scaled error and the offset, and report the model's sigma; the truth records the
    longer steps."""
    quiet = PAPER.with_(name="quiet", step_rel_bound=0.0, heading_bound_deg=0.0, bearing_bound_deg=1e-4,
                        bearing_bias_deg=3.0, step_scale_error=0.02)
    v, gcs, truth, bearings = sitl_factory(scenario=quiet)
    guided_armed(gcs)
    first = bearings.get(timeout=5)
    targets = [(0.01 * (k + 1), 0.0) for k in range(3)]
    readings = []
    for x, y in targets:
        gcs.target(x, y)
        readings.append(bearings.get(timeout=5))
    v.stop()
    for r in [first, *readings]:
        assert wrap_angle(r.azimuth - r.true_azimuth) == pytest.approx(math.radians(3.0), abs=1e-5)
        assert r.sigma == pytest.approx(quiet.bearing_std)
    arrivals = [json.loads(t) for t in truth if json.loads(t)["event"] == "arrival"]
    assert [a["x"] for a in arrivals] == pytest.approx([0.0102, 0.0204, 0.0306], abs=1e-9)
    assert [a["believed"][0] for a in arrivals] == pytest.approx([0.01, 0.02, 0.03], abs=1e-6)


def test_the_comparison_names_the_errors_and_its_nees_test_finds_bearings_noisier_than_told(tmp_path):
    from robustloc.sim.compare import compare

    told_half = compare(PAPER.with_(name="told-half", bearing_noise_scale=2.0), runs=12, steps=120,
                        strategies="identification-d", out=tmp_path / "w", figures=False, jobs=1)
    assert told_half.summary["model_errors"] == {"bearing_noise_scale": 2.0}
    text = (tmp_path / "w" / "summary.md").read_text()
    assert "Unmodelled errors of the world: bearing_noise_scale = 2" in text
    entry = told_half.summary["strategies"]["identification-d"]
    assert entry["nees_test"]["verdict"] == "overconfident" and entry["nees"] > 4.0
    # the truth-free check sees it too: the residuals are twice the std they report
    assert 3.0 < entry["bearing_residual_ms"] < 5.0
    assert "| bearing residual (1 ideal) |" in text
    plain = compare(PAPER, runs=2, steps=3, strategies="identification-d", out=tmp_path / "p", figures=False)
    assert "model_errors" not in plain.summary
    # 3 steps: the source never entered, its placeholder is no estimate to check the bearings against
    assert plain.summary["strategies"]["identification-d"]["bearing_residual_ms"] is None
    assert "Unmodelled errors" not in (tmp_path / "p" / "summary.md").read_text()


def test_the_bearing_residual_check_is_the_squared_ratio_of_true_to_told_std():
    """Without the truth: an estimator's mean squared normalised residual is about 1 when its
    bearings' std is the told one, about 1/4 and 4 when it is half and twice; a fixed 3 deg
    bearing offset it does not see (the fit absorbs it), though the estimate is off."""
    import robustloc.sim.compare_run as compare_run

    made, make = [], compare_run.make_estimator

    def capture(*args, **kwargs):
        made.append(make(*args, **kwargs))
        return made[-1]

    def check(scn, run):
        made.clear()
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(compare_run, "make_estimator", capture)
            res = simulate_run(RunSpec(scn, "identification-d", "graph", run, 0, 120))
        assert res.residual_ms == made[0].variance_test.factor
        return res.residual_ms

    for run in range(3):
        assert 0.7 < check(PAPER, run) < 1.3
        assert 0.15 < check(PAPER.with_(bearing_noise_scale=0.5), run) < 0.35
        assert 2.8 < check(PAPER.with_(bearing_noise_scale=2.0), run) < 5.2
        assert 0.7 < check(PAPER.with_(bearing_bias_deg=3.0), run) < 1.3
