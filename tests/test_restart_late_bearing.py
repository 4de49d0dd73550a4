"""A late bearing after a restart: one older than the journal's newest pose, re-delivered by
its publisher's cache once the service is back, with no live telemetry around its time.

Live, a late bearing goes onto the existing pose nearest its time and is judged by how far
that pose is from where the vehicle was then (interpolated between the telemetry samples
around it). After a restart the live telemetry of that time is gone, but the journal holds
the poses, their times and beliefs, and the samples the updates were planned from: the
bearing is judged between those (BearingIntake._placement, the rule of a gap of the
telemetry, a·τ0·τ1/2), never as if taken exactly at the pose (before, its placement bound
was 0: the newest pose was the only known position, and the bearing "was" there).

The rover drives north at 1 m/s from t = 1 s, LOCAL_POSITION_NED at 4 Hz; a goniometer's
bearings come at each sample to 4.0 s and at 5.0 s (poses at 4.0 s, 3 m, and 5.0 s, 4 m);
a camera's bearing stamped 4.6 s (taken at 3.6 m) is published while the service is down.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from conftest import wait_until
from test_backlog import open_pair
from test_policy import Outputs
from test_restart_gap import SOURCE, _config, _live, _position, _rover_x

from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.messages import Bearing
from robustloc.bridges.zenoh_session import declare_bearing_publisher
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal

LATE = 4.6          # s: the camera's bearing, between the poses of 4.0 s and 5.0 s
A = 1.0             # m/s²: max_acceleration
#: m: the pose nearest it (5.0 s, 4 m) is 0.4 m from where the rover was (3.6 m, interpolated
#: between the poses of 4.0 s and 5.0 s), which is within a·τ0·τ1/2 of where it was
BOUND = 0.4 + 0.5 * A * 0.6 * 0.4


def _count(journal, kind: str) -> int:
    return len(list(journal.events((kind,))))


def _goniometer_times(t: float) -> list[float]:
    return [t] if 1.0 < t <= 4.0 or t == 5.0 else []


def _camera(t: float) -> Bearing:
    return Bearing(vehicle=1, time=t, azimuth=math.atan2(SOURCE[1], SOURCE[0] - _rover_x(t)), frame="world",
                   sigma=0.01, seq=1, sensor="camera")


def _least(snap, t: float) -> float:
    return math.hypot(snap.source[0] - _rover_x(t), snap.source[1] - 0.0) \
        - 2.0 * math.sqrt(np.linalg.eigvalsh(snap.known_cov)[-1])


def _killed(tmp_path, bearing_times) -> tuple[ServiceConfig, object]:
    """The live service of tests/test_restart_gap.py (a real SQLite journal), positions 1.0 s
    to 5.0 s and the goniometer's bearings ``bearing_times(t)``, copied as a kill leaves it;
    its config at max_acceleration A."""
    config, mav, _seq = _live(tmp_path, 17, bearing_times, last_update=_ends_at_five)
    return dataclasses.replace(config, max_acceleration=A), mav


def _ends_at_five(core, _journal) -> None:
    assert [float(t) for t in core.vehicles[1].pose_times.array][-2:] == [4.0, 5.0]


def test_a_late_bearing_after_a_restart_is_judged_between_the_journals_poses(tmp_path):
    """In process: the camera's 4.6 s bearing comes after the restart, then the first live
    sample (8.0 s, 7 m). It goes onto the pose of 5.0 s (nearest its time) with its sigma
    raised for the pose's 0.4 m from where the rover was plus a·τ0·τ1/2 between the
    journal's poses around it (0.52 m), as the live service would judge it; before, it went
    there at its own sigma (placement 0). A second restart rebuilds the same estimate."""
    config, mav = _killed(tmp_path, _goniometer_times)
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, Outputs(), clock=lambda: 20.0)
        vs = core.vehicles[1]
        assert [a[0] for a in vs.anchors][-2:] == [4.0, 5.0] and not vs.telemetry
        snap = core.snapshot
        assert snap.known_cov is not None   # the restored estimate has a range of the source
        before = _count(journal, "bearing")
        core.handle_bearing_payload(1, _camera(LATE).to_bytes(), 20.0)
        assert core.counters["bearing.held"] == 1   # no live telemetry yet
        _position(core, mav, 8.0)
        core.flush(20.0)
        placed = [e.payload for e in journal.events(("bearing",))][before:]
        assert [p["time"] for p in placed] == [LATE], list(core.rejections)
        p = placed[0]
        assert p["pose_index"] == len(vs.pose_times) - 1 and float(vs.pose_times[-1]) == 5.0
        assert p["placement"] == pytest.approx(BOUND, rel=1e-9), p
        assert p["sigma"] == pytest.approx(math.hypot(0.01, math.asin(BOUND / _least(snap, LATE)) / math.sqrt(3)),
                                           rel=1e-9), p
        assert core.counters["bearing.sigma_for_placement"] == 1
        live = core.snapshot
    with Journal(config.journal) as journal:   # restart again: the same estimate
        again = ServiceCore(config, journal, Outputs(), clock=lambda: 30.0)
        assert again.snapshot.source.tobytes() == live.source.tobytes()
        assert again.snapshot.source_cov.tobytes() == live.source_cov.tobytes()
        assert again.vehicles[1].seen(("camera", 1, LATE)) == p["azimuth_raw"]


def test_a_late_bearing_after_a_restart_without_a_range_is_refused_with_its_reason(tmp_path):
    """The goniometer's bearings at 2.0 s to 4.0 s and 5.0 s only: the restored estimate has
    no range of the source, so nothing bounds what 0.52 m of placement does to the azimuth:
    refused, counted, said, nothing journaled (before, journaled at its own sigma)."""
    config, mav = _killed(tmp_path, lambda t: [t] if t in (2.0, 3.0, 4.0, 5.0) else [])
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, Outputs(), clock=lambda: 20.0)
        assert core.snapshot is None or core.snapshot.known_cov is None
        events = _count(journal, "bearing"), _count(journal, "odometry")
        core.handle_bearing_payload(1, _camera(LATE).to_bytes(), 20.0)
        _position(core, mav, 8.0)
        core.flush(20.0)
        assert (_count(journal, "bearing"), _count(journal, "odometry")) == events
        assert core.counters["bearing.in_telemetry_gap"] == 1 and core.counters["rejected.bearing"] == 1
        reason = core.rejections[-1].reason
        assert reason.startswith(f"vehicle 1 camera seq 1: timestamp {LATE:.3f} s falls in a 1.0 s gap of its "
                                 "telemetry (4.000 s to 5.000 s"), reason
        assert "the pose at 5.000 s it would go onto (it came late) is 0.4 m from there" in reason, reason
        assert "no range of the source yet" in reason and "\n" not in reason, reason


def test_a_late_bearing_nothing_bounds_is_refused_not_taken_as_exact(tmp_path):
    """The pose nearest a late bearing has no belief kept (older than the newest HOT_ROWS,
    as here after the beliefs were dropped): nothing tells how far it is from where the
    bearing was taken, so it is refused (``bearing.late_off_pose``), not placed there as if
    exact."""
    config, mav = _killed(tmp_path, _goniometer_times)
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, Outputs(), clock=lambda: 20.0)
        vs = core.vehicles[1]
        _position(core, mav, 8.0)
        vs.pose_beliefs.clear()
        events = _count(journal, "bearing")
        core.handle_bearing_payload(1, _camera(LATE).to_bytes(), 20.0)
        core.flush(20.0)
        assert _count(journal, "bearing") == events
        assert core.counters["bearing.late_off_pose"] == 1
        assert "nothing tells how far the pose nearest its time, at 5.000 s, is from where it was" \
            in core.rejections[-1].reason


def test_over_zenoh_a_late_bearing_from_the_cache_after_a_restart_is_judged_between_the_journals_poses(tmp_path):
    """`Service` over real Zenoh (loopback TCP, scouting off) with its SQLite journal; the
    rover's LOCAL_POSITION_NED through pymavlink's codec on its MAVLink key. The service
    stops after 5.0 s; the camera (the project's bearing publisher, with its cache) publishes
    its 4.6 s bearing meanwhile; the restarted service gets it from the cache, holds it until
    the first live sample, and journals it with its sigma raised for 0.52 m; a restart on that
    journal rebuilds the same estimate."""
    pair = open_pair()
    config = dataclasses.replace(_config(tmp_path / "j.db"), max_acceleration=A)
    link = MavlinkLink(pair.b, 1, side="vehicle", source_system=1, source_component=1)
    goniometer = pair.b.declare_publisher(keys.bearing("robustloc", 1))
    camera = None

    def position(t: float) -> None:
        link.send(link.mav.local_position_ned_encode(int(round(t * 1000)), _rover_x(t), 0.0, 0, 1.0, 0, 0))

    try:
        with Service(config, session=pair.a) as svc:
            vs = svc.core.vehicles[1]
            link.send(link.mav.attitude_encode(1000, 0, 0, 0.0, 0, 0, 0))
            seq = 0
            for k in range(17):
                t = 1.0 + 0.25 * k
                position(t)
                assert wait_until(lambda: vs.telemetry_time >= t, 10), (t, vs.telemetry_time)
                for bt in _goniometer_times(t):
                    seq += 1
                    goniometer.put(Bearing(vehicle=1, time=bt, azimuth=math.atan2(SOURCE[1], SOURCE[0] - _rover_x(bt)),
                                           frame="world", sigma=0.01, seq=seq).to_bytes())
                    assert wait_until(lambda: vs.last_bearing_time >= bt, 10), (bt, list(svc.core.rejections))
            assert wait_until(lambda: _count(svc.journal, "bearing") == seq, 10)
        camera = declare_bearing_publisher(pair.b, keys.bearing("robustloc", 1))
        camera.put(_camera(LATE).to_bytes())   # while the service is down
        with Service(config, session=pair.a) as svc:
            vs, c = svc.core.vehicles[1], svc.core.counters
            assert [a[0] for a in vs.anchors][-2:] == [4.0, 5.0]
            snap = svc.core.snapshot
            assert snap.known_cov is not None
            assert wait_until(lambda: c["bearing.held"] == 1, 20), dict(c)   # from the cache, no live sample yet
            deadline = time.monotonic() + 20
            while _count(svc.journal, "bearing") == seq and time.monotonic() < deadline:
                position(8.0)
                wait_until(lambda: _count(svc.journal, "bearing") > seq, 0.5)
            placed = [e.payload for e in svc.journal.events(("bearing",))][seq:]
            assert [p["time"] for p in placed] == [LATE], list(svc.core.rejections)
            assert placed[0]["placement"] == pytest.approx(BOUND, rel=1e-9), placed[0]
            assert placed[0]["sigma"] == pytest.approx(
                math.hypot(0.01, math.asin(BOUND / _least(snap, LATE)) / math.sqrt(3)), rel=1e-9)
            assert wait_until(lambda: svc.core.snapshot is not None and svc.core.snapshot is not snap, 10)
            live = svc.core.snapshot
        with Journal(config.journal) as journal:
            again = ServiceCore(config, journal, Outputs(), clock=lambda: 30.0)
            assert again.snapshot.source.tobytes() == live.source.tobytes()
            assert again.snapshot.source_cov.tobytes() == live.source_cov.tobytes()
    finally:
        if camera is not None:
            camera.undeclare()
        goniometer.undeclare()
        link.close()
        pair.b.close()
        pair.a.close()
