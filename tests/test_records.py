"""graphs.records: the duplicate-bearing rule kept in O(1) is the scan of the last 64 rows."""

import numpy as np
import pytest

from robustloc.errors import InputError
from robustloc.graphs.estimator import GraphEstimator, PseudoLinearEstimator
from robustloc.graphs.records import BearingLog, BearingRecord


def _scan(log: BearingLog, vehicle, pose, azimuth, body) -> bool:
    """The rule as a scan of the log's last RECENT rows."""
    recent = log.array[-BearingLog.RECENT:]
    return bool(np.any((recent[:, 0] == vehicle) & (recent[:, 1] == pose) & (recent[:, 2] == azimuth)
                       & (recent[:, 3] == (1.0 if body else 0.0))))


def test_recent_duplicate_equals_the_scan_of_the_last_rows():
    rng = np.random.default_rng(4)
    log = BearingLog()
    azimuths = [0.1, -0.2, 0.0, -0.0, 0.3]      # few values: many repeats, +-0 alike
    for i in range(2000):
        rec = BearingRecord(int(rng.integers(1, 3)), int(rng.integers(0, 4)), float(rng.choice(azimuths)),
                            "body" if rng.random() < 0.5 else "world", 0.1)
        q = (int(rng.integers(1, 3)), int(rng.integers(0, 4)), float(rng.choice(azimuths)), bool(rng.random() < 0.5))
        assert log.recent_duplicate(*q) == _scan(log, *q)
        log.append(rec)
    assert len(log._recent) == BearingLog.RECENT and sum(log._recent_count.values()) == BearingLog.RECENT


@pytest.mark.parametrize("cls", [GraphEstimator, PseudoLinearEstimator])
def test_a_duplicate_is_refused_within_the_last_64_bearings_only(cls):
    est = cls()
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    est.add_bearing(1, 0.5)
    for i in range(BearingLog.RECENT - 1):
        est.add_bearing(1, 1.0 + 0.01 * i)
    with pytest.raises(InputError, match="duplicate"):
        est.add_bearing(1, 0.5)                 # 63 bearings since: refused, nothing changed
    assert len(est.bearings) == BearingLog.RECENT
    est.add_bearing(1, 0.5, frame="body")     # another frame: not a duplicate
    est.add_bearing(1, 0.5)                   # 64 since the first: accepted
    assert len(est.bearings) == BearingLog.RECENT + 2


@pytest.mark.parametrize("cls", [GraphEstimator, PseudoLinearEstimator])
def test_the_dead_reckoning_is_the_true_steps_mean_and_the_steps_stay_as_reported(cls):
    """A track keeps each step as reported (the commanded, believed step) and dead-reckons
    its poses by the true step's mean, sinc(b) d (MotionNoise.mean_step); the graph's
    random walk (the archive's positions) the same."""
    import math

    from robustloc.graphs.models import MotionNoise
    from robustloc.graphs.records import EstimatorConfig
    motion = MotionNoise(0.01, math.radians(20.0))
    est = cls(EstimatorConfig(motion=motion))
    est.add_vehicle(1, (0.5, -0.25, 0.0))
    steps = [np.array([0.01, 0.0]), np.array([0.006, 0.008]), np.array([-0.003, 0.004])]
    for d in steps:
        est.add_odometry(1, d)
    tr = est.tracks[1]
    assert all(np.array_equal(tr.steps[i][0], d) for i, d in enumerate(steps))
    k = math.sin(math.radians(20.0)) / math.radians(20.0)
    expected = np.array([0.5, -0.25]) + k * np.cumsum(steps, axis=0)
    assert np.allclose(np.array([tr.poses[i + 1][:2] for i in range(3)]), expected, rtol=0, atol=1e-15)
    assert not np.allclose(expected[-1], np.array([0.5, -0.25]) + np.sum(steps, axis=0), rtol=0, atol=1e-4)
    if cls is GraphEstimator:
        assert np.allclose(est._walks[1].dr.array, np.vstack([[0.5, -0.25], expected]), rtol=0, atol=1e-15)
