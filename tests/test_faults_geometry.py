"""Degenerate geometry and ill-posed graphs: no crash, and the state says
why the source is not (yet) observable."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robustloc.bridges.messages import Bearing
from robustloc.graphs.estimator import EstimatorConfig, make_estimator
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.journal import Journal
from robustloc.sim.scenarios import load_scenario
from pymavlink.dialects.v20 import ardupilotmega as M

from test_fuzz_service import FakeOutputs

PAPER = load_scenario("paper-2016")
CFG = EstimatorConfig(bearing_std=PAPER.bearing_std, motion=PAPER.motion_noise, lag=10)


def _check(snap) -> None:
    """A snapshot is either a finite observable estimate or says why not."""
    if snap.observable:
        assert snap.source is not None and np.all(np.isfinite(snap.source))
        assert np.all(np.isfinite(snap.source_cov))
    else:
        assert snap.reason, snap


@pytest.mark.parametrize("estimator", ["graph", "implicit"])
def test_all_bearings_from_one_point_is_not_observable(estimator):
    est = make_estimator(estimator, CFG)
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    rng = np.random.default_rng(1)
    for _ in range(30):
        est.add_bearing(1, math.pi / 2 + rng.normal(0, PAPER.bearing_std), frame="world", sigma=PAPER.bearing_std,
                        pose_index=0)
        snap = est.update()
        _check(snap)
    assert not snap.observable and "one position" in snap.reason


@pytest.mark.parametrize("estimator", ["graph", "implicit"])
def test_path_along_the_line_of_sight_is_not_observable(estimator):
    est = make_estimator(estimator, CFG)
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    for k in range(30):   # straight at the source (0, 1): every bearing is pi/2, no range information
        est.add_odometry(1, (0.0, 0.01), math.pi / 2)
        est.add_bearing(1, math.pi / 2, frame="world", sigma=PAPER.bearing_std, pose_index=k + 1)
        snap = est.update()
        _check(snap)
    assert not snap.observable and snap.reason


def test_graph_sub_micron_odometry_step_is_reported_not_raised():
    # was a strict xfail: a 1e-7 m step made a near-singular odometry factor and the
    # rollback re-raised GTSAM's error; odometry now has a 1 um / 1 urad std floor
    est = make_estimator("graph", CFG)
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    est.add_bearing(1, 0.3, frame="world", sigma=0.1, pose_index=0)
    est.update()
    est.add_bearing(1, 0.3001, frame="world", sigma=0.1, pose_index=0)
    est.update()
    i = est.add_odometry(1, (1e-7, 0.0), 0.0)
    est.add_bearing(1, 0.3, frame="world", sigma=0.1, pose_index=i)
    _check(est.update())


def test_service_telemetry_jitter_does_not_make_the_graph_indeterminate(tmp_path):
    """Positions jittering by 1e-7 m between bearings (float noise of a parked vehicle)."""
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, FakeOutputs())
        mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        for k in range(12):
            msg = mav.local_position_ned_encode(1000 + 100 * k, 1e-7 * k, 0.0, 0, 0, 0, 0)
            msg.pack(mav)
            core.handle_mavlink(1, mav.decode(bytearray(msg.get_msgbuf())), 1.0 + k)
            b = Bearing(vehicle=1, time=1.0 + 0.1 * k, azimuth=0.3 + 0.001 * k, frame="world", sigma=0.1)
            core.handle_bearing_payload(1, b.to_bytes(), 1.0 + k)
            core.flush(1.0 + k)
        state = core.state()
    assert state["estimate"]["bearings"] == 12 and not state["estimate"]["observable"]
    assert state["estimate"]["reason"]


def test_ill_posed_graphs_do_not_crash():
    """Near-singular systems GTSAM may call indeterminant: the smallest sigma accepted on the
    wire, bearings pointing away from each other, a zero-length odometry chain."""
    cases = {
        "tiny-sigma": [((0.0, 0.0), 0.3, 1e-9), ((0.0, 0.0), 0.3001, 1e-9), ((1e-3, 0.0), 0.3, 1e-9)],
        "diverging": [((0.0, 0.0), 0.0, 0.01), ((0.0, 0.01), math.pi, 0.01), ((0.0, 0.02), 0.0, 0.01)],
        "parallel": [((0.0, 0.01 * k), 0.0, 0.001) for k in range(10)],
        "zero-steps": [((0.0, 0.0), 0.1 * k, 0.1) for k in range(10)],
    }
    for name, seq in cases.items():
        est = make_estimator("graph", CFG)
        est.add_vehicle(1, (0.0, 0.0, 0.0))
        last, idx = (0.0, 0.0), 0
        for pos, az, sigma in seq:
            d = (pos[0] - last[0], pos[1] - last[1])
            if math.hypot(*d) > 0:
                idx = est.add_odometry(1, d, math.atan2(d[1], d[0]))
                last = pos
            est.add_bearing(1, az, frame="world", sigma=sigma, pose_index=idx)
            snap = est.update()
            _check(snap)
        assert snap is not None, name


def test_service_with_a_parked_vehicle_reports_why(tmp_path):
    """Through the service: a vehicle that never moves; every bearing accepted, the state
    says the source is not observable and why; nothing raises."""
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, FakeOutputs())
        mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        msg = mav.local_position_ned_encode(1000, 0.0, 0.0, 0, 0, 0, 0)
        msg.pack(mav)
        core.handle_mavlink(1, mav.decode(bytearray(msg.get_msgbuf())), 1.0)
        for k in range(20):
            b = Bearing(vehicle=1, time=1.0, azimuth=math.pi / 2 + 0.01 * k, frame="world", sigma=0.1)
            core.handle_bearing_payload(1, b.to_bytes(), 2.0 + k)
            core.flush(2.0 + k)
        state = core.state()
    assert state["estimate"]["bearings"] == 20
    assert state["estimate"]["observable"] is False and "one position" in state["estimate"]["reason"]
    assert core.counters.get("estimator.failures", 0) == 0
