"""A restart's gap: the bearings between the newest journaled pose and a vehicle's first live
telemetry sample after the restart.

The service's core drives on a real SQLite journal (its writer process) while the rover
drives at 1 m/s; what is durable is copied as a kill leaves it (SQLite's backup API) and a
fresh ServiceCore restores from the copy. The rover drove on meanwhile; its sensor's cache
delivers the bearings it took while the service was down, then its first live sample
comes. Those bearings fall in the gap between where the journal last had the rover and
that sample: each is placed between the two, by the rule of a gap of the telemetry
(BearingIntake._placed_sigma), with the sigma their placement needs, or refused; none goes
onto the first live sample, 3 m away from where the rover took it.
"""

from __future__ import annotations

import dataclasses
import math
import sqlite3

import numpy as np
import pytest
from test_policy import Outputs, _mav, _wire

from robustloc.bridges.messages import Bearing
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.journal import Journal

SOURCE = (20.0, 10.0)


def _rover_x(t: float) -> float:
    """m north at vehicle time t s: the rover drives north at 1 m/s from t = 1 s."""
    return t - 1.0


def _position(core: ServiceCore, mav, t: float) -> None:
    core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(round(t * 1000)), _rover_x(t), 0.0,
                                                                      0, 1.0, 0, 0)), 10.0)


def _bearing(core: ServiceCore, t: float, seq: int) -> None:
    az = math.atan2(SOURCE[1], SOURCE[0] - _rover_x(t))
    core.handle_bearing_payload(1, Bearing(vehicle=1, time=t, azimuth=az, frame="world", sigma=0.01,
                                           seq=seq).to_bytes(), 10.0)


def _config(path) -> ServiceConfig:
    return ServiceConfig(vehicles=(1,), journal=str(path), autostart=False, step=2.0, sigma_floor=0.0)


def _live(tmp_path, samples: int, bearing_times, last_update=None) -> tuple[ServiceConfig, object, int]:
    """The live service: LOCAL_POSITION_NED at 4 Hz from 1 s (``samples`` of them), after each
    the bearings ``bearing_times(t)``, then a flush; ``last_update(core, journal)`` last. What
    is durable is then copied as a kill leaves it (SQLite's backup API): the copy's config,
    the rover's codec and the last bearing seq."""
    mav, seq = _mav(1), 0
    with Journal(str(tmp_path / "live.db")) as journal:
        core = ServiceCore(_config(journal.path), journal, Outputs(), clock=lambda: 10.0)
        core.handle_mavlink(1, _wire(mav, mav.attitude_encode(1000, 0, 0, 0.0, 0, 0, 0)), 10.0)
        for k in range(samples):
            t = 1.0 + 0.25 * k
            _position(core, mav, t)
            for bt in bearing_times(t):
                seq += 1
                _bearing(core, bt, seq)
            core.flush(10.0)
        if last_update is not None:
            last_update(core, journal)
        with sqlite3.connect(f"file:{journal.path}?mode=ro", uri=True) as a, \
                sqlite3.connect(tmp_path / "killed.db") as b:
            a.backup(b)   # what is durable now: what a kill leaves
    return _config(tmp_path / "killed.db"), mav, seq


def test_bearings_between_the_journals_newest_pose_and_the_first_live_sample_are_placed_between_them(tmp_path):
    """Live: LOCAL_POSITION_NED at 4 Hz from 1 s to 5 s, bearings 0.2 s before each sample
    and at it. The kill copy ends with the pose of 5.0 s (at 4 m). After the restart, the
    bearings of 5.1, 5.3, 6.0 and 7.9 s come, then the first live sample, at 8.0 s (7 m):
    a 3 s gap; at max_acceleration 1 m/s² the interpolation's error is bounded by 0.15 m at
    5.1 s and 7.9 s (within the 0.2 m arrival tolerance: placed at 4.1 m and 6.9 m, where the
    rover was, at their own sigma) and by 0.41 m and 1 m at 5.3 s and 6.0 s: more than their
    sigma (0.01 rad) tells at the least range the restored estimate allows (about 18 m), so
    they are placed with their sigma raised to the bound over that range (journaled), not
    refused as before the estimate's range was used for it. Before that, all four went onto
    the first live sample's position: the first on a new pose at 5.1 s believed at 7 m, the
    three others on that pose."""
    def live_end(core, _journal):
        assert float(core.vehicles[1].pose_times[-1]) == 5.0 and core.vehicles[1].belief == (4.0, 0.0)

    config, mav, seq = _live(tmp_path, 17, lambda t: [bt for bt in (round(t - 0.2, 3), t) if bt > 1.0], live_end)
    config = dataclasses.replace(config, max_acceleration=1.0)
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, Outputs(), clock=lambda: 20.0)
        vs = core.vehicles[1]
        assert vs.anchor == (5.0, 4.0, 0.0) and not vs.telemetry
        snap = core.snapshot
        assert snap.known_cov is not None   # the restored estimate has a range of the source

        def least(t: float) -> float:
            return math.hypot(snap.source[0] - _rover_x(t), snap.source[1]) \
                - 2.0 * math.sqrt(np.linalg.eigvalsh(snap.known_cov)[-1])
        before = len(list(journal.events(("bearing",))))
        for bt in (5.1, 5.3, 6.0, 7.9):   # the sensor's cache, after the restart
            seq += 1
            _bearing(core, bt, seq)
        assert core.counters["bearing.held"] == 4   # no live telemetry yet: nothing to place them from
        _position(core, mav, 8.0)
        core.flush(20.0)
        odometry = {e.payload["time"]: e.payload["belief"] for e in journal.events(("odometry",))}
        placed = [e.payload for e in journal.events(("bearing",))][before:]
        assert [p["time"] for p in placed] == [5.1, 5.3, 6.0, 7.9]
        for p in placed:   # each on a pose of its own, where the rover was at its time
            assert odometry[p["time"]] == pytest.approx([_rover_x(p["time"]), 0.0], abs=1e-9)
        assert len({p["pose_index"] for p in placed}) == 4
        bounds = {5.3: 0.5 * 0.3 * 2.7, 6.0: 0.5 * 1.0 * 2.0}   # a t0 t1 / 2
        for p in placed:
            if p["time"] in bounds:
                # its own sigma and its placement's (a uniform within asin(bound / least)) in quadrature
                placement = math.asin(bounds[p["time"]] / least(p["time"])) / math.sqrt(3.0)
                assert p["sigma"] == pytest.approx(math.hypot(0.01, placement), rel=1e-9), p
                assert p["placement"] == pytest.approx(bounds[p["time"]], rel=1e-9) and p["sigma"] > 0.01, p
            else:
                assert p["sigma"] == 0.01 and "placement" not in p, p
        assert core.counters.get("bearing.in_telemetry_gap", 0) == 0 and core.counters["bearing.gap_bridged"] == 4
        assert core.counters["bearing.sigma_for_placement"] == 2
        assert not any("gap of its telemetry" in r for r in core.health(True)["reasons"])
        # the live telemetry goes on: its cadence is the vehicle's own again, placed at its sigma
        for k in range(1, 5):
            t = 8.0 + 0.25 * k
            _position(core, mav, t)
            seq += 1
            _bearing(core, t - 0.1, seq)
            core.flush(20.0)
        assert core.counters["bearing.sigma_for_placement"] == 2
        assert [e.payload["time"] for e in journal.events(("bearing",))][-4:] == [8.15, 8.4, 8.65, 8.9]


def test_a_bearing_between_the_newest_pose_and_the_newer_planning_sample_is_placed_between_them(tmp_path):
    """The journal's newest pose is at 5.0 s (4 m) and its last update planned the rover from
    the telemetry sample of 5.25 s (4.25 m; what a flush journals with the update, written
    here as the flush writes it, for a rover the service planned from that sample). Both are
    where the rover was; a bearing stamped 5.1 s, between them, comes from the sensor's cache
    after the restart, then the first live sample, at 8.0 s (7 m). It is placed between the
    pose and the planning sample (4.1 m), not onto the first live sample (7 m: no known
    position at or before it was taken for none)."""
    def planned_from_a_newer_sample(core, journal):
        vs = core.vehicles[1]
        assert float(vs.pose_times[-1]) == 5.0 and vs.telemetry[-1] == (5.25, 4.25, 0.0)
        journal.append_many([("update", None, {"bearings": 0, "plan_from": {"1": list(vs.telemetry[-1])}})])

    config, mav, seq = _live(tmp_path, 18, lambda t: [t] if 1.0 < t <= 5.0 else [], planned_from_a_newer_sample)
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, Outputs(), clock=lambda: 20.0)
        before = len(list(journal.events(("bearing",))))
        seq += 1
        _bearing(core, 5.1, seq)
        _position(core, mav, 8.0)
        core.flush(20.0)
        odometry = {e.payload["time"]: e.payload["belief"] for e in journal.events(("odometry",))}
        placed = [e.payload for e in journal.events(("bearing",))][before:]
        assert [p["time"] for p in placed] == [5.1], (placed, core.rejections[-1:])
        assert odometry[5.1] == pytest.approx([_rover_x(5.1), 0.0], abs=1e-9), odometry[5.1]
