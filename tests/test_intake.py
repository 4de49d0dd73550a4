"""Bearing intake: duplicates on (sensor, seq, time), conflicts, bearings after completion;
and the SITL's idempotent re-sent target (a restarted service's re-send is no new leg)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_policy import Outputs, _mav, _wire

from robustloc.bridges.messages import Bearing
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.journal import Journal
from robustloc.service.vehicles import Mission
from robustloc.sim.protocol import Rover
from robustloc.sim.scenarios import PRESETS


def _core(tmp_path):
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    journal = Journal(config.journal)
    core = ServiceCore(config, journal, Outputs(), clock=lambda: 10.0)
    mav = _mav(1)
    core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(1000, 0.0, 0.0, 0, 0, 0, 0)), 10.0)
    core.handle_mavlink(1, _wire(mav, mav.attitude_encode(1000, 0, 0, 0.0, 0, 0, 0)), 10.0)   # its heading
    return core, journal


def _b(t: float, az: float, seq: int) -> bytes:
    return Bearing(vehicle=1, time=t, azimuth=az, frame="world", sigma=0.1, seq=seq).to_bytes()


def test_a_reused_bearing_key_with_another_value_is_a_conflict(tmp_path):
    core, journal = _core(tmp_path)
    try:
        core.handle_bearing_payload(1, _b(1.0, 0.5, 7), 10.0)
        core.flush(10.0)
        n = journal.count("bearing")
        core.handle_bearing_payload(1, _b(1.0, 0.5, 7), 10.0)        # a re-delivery: counted, ignored
        core.handle_bearing_payload(1, _b(1.0, -0.9, 7), 10.0)       # the same key, another azimuth
        core.flush(10.0)
        assert journal.count("bearing") == n
        assert core.counters["bearing.already_journaled"] == 1 and core.counters["bearing.conflict"] == 1
        assert "conflict" in core.rejections[-1].reason
        core.handle_bearing_payload(1, _b(1.0, -0.9, 8), 10.0)       # another seq: a bearing of its own
        core.flush(10.0)
        assert journal.count("bearing") == n + 1
        before = None if core.snapshot is None or core.snapshot.source is None else core.snapshot.source.copy()
        core.mission = Mission.COMPLETED
        core.handle_bearing_payload(1, _b(1.0, 2.0, 9), 10.0)        # after the mission: refused
        core.flush(10.0)
        assert journal.count("bearing") == n + 1 and "mission completed" in core.rejections[-1].reason
        after = None if core.snapshot.source is None else core.snapshot.source
        assert (before is None and after is None) or np.array_equal(before, after)   # the estimate did not move
    finally:
        journal.close()


def test_a_vehicles_refused_bearings_are_kept_for_health_until_one_is_accepted(tmp_path):
    core, journal = _core(tmp_path)
    try:
        core.handle_bearing_payload(1, b"not json", 10.0)                # on its key: its own
        core.handle_bearing_payload(1, _b(99.0, 0.5, 1), 10.0)           # far ahead of its telemetry
        core.handle_bearing_payload(None, b"not json", 10.0)             # no vehicle's: nobody's
        vs = core.vehicles[1]
        assert vs.bearings_refused == 2 and "ahead of vehicle 1's telemetry" in vs.bearing_refusal
        assert core.health(True)["bearings_refused"] == {1: {"since_accepted": 2, "last": vs.bearing_refusal}}
        core.handle_bearing_payload(1, _b(1.0, 0.5, 2), 10.0)            # accepted: the count starts again
        core.flush(10.0)
        assert vs.bearings_refused == 0 and core.health(True)["bearings_refused"] == {}
    finally:
        journal.close()


def test_the_first_pose_time_is_no_read_of_the_spilled_history(tmp_path, monkeypatch):
    """Once a vehicle's pose times have spilled to their file, a bearing's checks read
    nothing back from it (the first pose's time is kept on the vehicle)."""
    import os

    from robustloc.graphs.archive import HOT_ROWS

    core, journal = _core(tmp_path)
    try:
        mav = _mav(1)
        core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(5000, 0.0, 0.0, 0, 0, 0, 0)), 10.0)
        vs = core.vehicles[1]
        vs.start_poses(3.0, (0.0, 0.0), core.history)   # a long history: poses 3.0 s .. 4.2 s
        for k in range(1, 3 * HOT_ROWS):
            vs.add_pose(3.0 + 1e-4 * k, (0.0, 0.0))
        assert vs.pose_times.array.size == 3 * HOT_ROWS and vs.first_pose_time == vs.pose_times[0] == 3.0
        reads = []
        real = os.pread
        monkeypatch.setattr(os, "pread", lambda fd, n, off: reads.append(off) or real(fd, n, off))
        assert vs.pose_times[0] == 3.0 and reads, "the first pose time is not in the file: nothing tested"
        reads.clear()
        core.handle_bearing_payload(1, _b(1.5, 0.3, 1), 10.0)     # before the first pose: refused
        assert "predates" in core.rejections[-1].reason and "(3.000 s)" in core.rejections[-1].reason
        n = len(core.rejections)
        core.handle_bearing_payload(1, _b(4.5, 0.3, 2), 10.0)     # after the last pose: taken
        assert len(core.rejections) == n
        assert reads == []
    finally:
        journal.close()


def test_the_sitl_takes_a_re_sent_target_as_the_one_it_has():
    rover = Rover(PRESETS["paper-2016"], seed=1)
    rover.set_mode(15)
    rover.arm(True)
    assert rover._guided_goto(np.array([0.01, 0.0]), 0.0)
    leg = rover.leg
    assert rover._guided_goto(np.array([0.01, 0.0]), 0.0) and rover.leg is leg   # driving on, no new draw
    rover.advance(200_000, 0.0)   # arrives
    arrivals = rover.legs_completed
    assert rover._guided_goto(np.array([0.01, 0.0]), 0.0)
    assert rover.leg is None and rover.legs_completed == arrivals              # already there: no arrival


def test_planner_budget_bounds_a_plan_and_a_journaled_oversized_setting_is_refused_on_restore(tmp_path):
    """At the config's bounds one plan stays within 64 MB (tracemalloc); a journal holding a
    setting the bounds now refuse restarts with it refused and counted, not by dying."""
    import json
    import tracemalloc

    import pytest

    from robustloc.errors import ConfigError
    from robustloc.service.config import max_candidates

    with pytest.raises(ConfigError, match="budget"):
        ServiceConfig(criterion="lookahead-d", candidates=100_000)
    at_bound = max_candidates("lookahead-d")
    with pytest.raises(ConfigError, match=f"at most {at_bound} candidates"):   # the refinement counts too
        ServiceConfig(criterion="lookahead-d", candidates=at_bound + 1)
    assert ServiceConfig(criterion="lookahead-d", candidates=at_bound + 1, refine=False).candidates == at_bound + 1
    for criterion in ("posterior-d", "lookahead-d"):
        candidates = max_candidates(criterion)
        (tmp_path / criterion).mkdir()
        core, journal = _core(tmp_path / criterion)
        try:
            core.config = core.config.with_changes({"criterion": criterion, "candidates": candidates}, runtime_only=True)
            rng = np.random.default_rng(1)
            mav = _mav(1)
            for k in range(30):   # a mission's worth of bearings: the source enters the graph
                t = 1.0 + 0.1 * (k + 1)
                x, y = 0.01 * (k + 1) * np.cos(0.3 * k), 0.01 * (k + 1) * np.sin(0.3 * k)
                core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(t * 1000), x, y, 0, 0, 0, 0)), 10.0)
                az = float(np.arctan2(1.0 - y, -x) + rng.normal(0, 0.05))
                core.handle_bearing_payload(1, Bearing(vehicle=1, time=t, azimuth=az, frame="world", sigma=0.05,
                                                       seq=k + 1).to_bytes(), 10.0)
                core.flush(10.0)
            tracemalloc.start()
            core.plan(core.vehicles[1])
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            assert peak < 64e6, (criterion, peak)
        finally:
            journal.close()
    # an old journal with what is now over the bounds
    path = tmp_path / "old.db"
    with Journal(path) as j:
        j.append("config", {"config": {"criterion": "lookahead-d", "candidates": 100_000}, "reason": "request"})
    config = ServiceConfig(vehicles=(1,), journal=str(path), autostart=False)
    with Journal(path) as j:
        core = ServiceCore(config, j, Outputs(), clock=lambda: 10.0)
        assert core.config.candidates == 360 and core.counters["restore.config_refused"] == 1
        assert "refused on restore" in core.rejections[-1].reason
    assert json.loads(json.dumps(core.state()["counters"]))["restore.config_refused"] == 1


def test_a_valid_change_the_planner_cannot_run_is_rolled_back_and_journaled_as_refused(tmp_path, monkeypatch):
    """The worker tries a valid change with one plan before taking it: when that plan fails
    (here an allocation, as a too large setting would) or takes more than PLAN_CPU_LIMIT s
    of CPU, the reply is ``ok: false`` with the reason, the config stays, the refusal is
    journaled and counted, and a restart does not apply it."""
    import json

    import robustloc.service.decisions as decisions_module
    from robustloc.service import api

    real = decisions_module.next_heading

    def allocates(know, rule, rng):
        if rule.candidates > 1000:
            raise MemoryError("Unable to allocate 763. MiB for an array with shape (100000, 1000)")
        return real(know, rule, rng)

    monkeypatch.setattr(decisions_module, "next_heading", allocates)
    core, journal = _core(tmp_path)
    try:
        reply = core.request("config", json.dumps({"candidates": 2000}).encode())
        assert reply["ok"] is False and "cannot apply" in reply["error"] and "MemoryError" in reply["error"]
        assert core.config.candidates == 360 and core.counters["config.refused"] == 1
        assert core.request("config", b'{"candidates": 900}')["ok"] is True and core.config.candidates == 900
        monkeypatch.setattr(api, "PLAN_CPU_LIMIT", 0.0)   # no plan is that fast: every change is refused
        reply = core.request("config", b'{"candidates": 500}')
        assert reply["ok"] is False and "ms of CPU" in reply["error"] and core.config.candidates == 900
        events = [e.payload for e in journal.events(("config",))]
    finally:
        journal.close()
    refused = [p for p in events if p.get("reason") == "refused"]
    assert [p["refused"] for p in refused] == [{"candidates": 2000}, {"candidates": 500}]
    assert all("config" not in p and "cannot apply" in p["error"] for p in refused)
    monkeypatch.setattr(decisions_module, "next_heading", real)
    with Journal(tmp_path / "j.db") as j:   # a restart: the applied change stays, the refused ones never apply
        again = ServiceCore(ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False), j,
                            Outputs(), clock=lambda: 10.0)
        assert again.config.candidates == 900 and again.counters["restore.config_refused"] == 0


@pytest.mark.parametrize("payload", [b'{"candidates": 90, "candidates": 900}',
                                     b'{"command": "status", "command": "stop"}'])
def test_a_request_naming_a_key_twice_is_refused_and_changes_nothing(tmp_path, payload):
    """Which of two values a request means is its sender's to say: a name given twice is
    refused with one line, counted, and nothing changes (json's default keeps the last)."""
    name = "config" if b"candidates" in payload else "mission"
    core, journal = _core(tmp_path)
    try:
        before = (core.config, core.mission, len(list(journal.events())))
        reply = core.request(name, payload)
        assert reply["ok"] is False and "appears more than once" in reply["error"], reply
        assert "\n" not in reply["error"] and core.counters[f"rejected.{name}"] == 1
        assert (core.config, core.mission, len(list(journal.events()))) == before
        assert core.request(name, payload.replace(b', "candidates": 900', b"").replace(
            b', "command": "stop"', b""))["ok"] is True   # the same request once is fine
    finally:
        journal.close()


def test_a_config_trial_does_not_pay_for_the_estimators_range_floor(tmp_path, monkeypatch):
    """The trial plan of a change to an adaptive rule is timed against PLAN_CPU_LIMIT; the
    estimator's range floor (computed once per entry test, then kept) is not a plan's cost.
    With a floor that costs more than the limit, the change is accepted at once, not
    refused and then accepted when sent again."""
    import json
    import math
    import time

    from robustloc.graphs import graph_recovery
    from robustloc.service.config import PLAN_CPU_LIMIT

    real = graph_recovery.GraphEstimatorRecovery._near_range
    calls = []

    def slow(self, *args):
        calls.append(1)
        t0 = time.thread_time()
        while time.thread_time() - t0 < 1.5 * PLAN_CPU_LIMIT:
            pass
        return real(self, *args)

    monkeypatch.setattr(graph_recovery.GraphEstimatorRecovery, "_near_range", slow)
    core, journal = _core(tmp_path)
    try:
        rng = np.random.default_rng(1)
        src, pos = np.array([0.0, 100.0]), np.zeros(2)    # a far source: its range is not resolved
        est = core.est
        for _ in range(30):
            for _ in range(5):
                est.add_bearing(1, math.atan2(src[1] - pos[1], src[0] - pos[0]) + rng.uniform(-0.17, 0.17), sigma=0.1)
            core.snapshot = est.update()
            d = 0.02 * np.array([math.cos(0.3), math.sin(0.3)])
            est.add_odometry(1, d)
            pos = pos + d
        core.snapshot = est.update()
        assert not core.snapshot.observable and est._range_floor is not None and est._range_floor[0] == "pending"
        reply = core.request("config", json.dumps({"criterion": "adaptive-d"}).encode())
        assert reply["ok"] is True, reply
        assert core.config.criterion == "adaptive-d" and calls == [1]
    finally:
        journal.close()


def test_a_held_bearing_waits_past_its_timeout_while_its_vehicles_link_has_an_older_frame_undecoded(tmp_path):
    """The telemetry that places a held bearing may be waiting on the link's thread (its
    inbox deep, the thread short of CPU) while the worker's queue is empty: while a frame of
    the vehicle's that arrived before the hold's wait ended is undecoded (the link's
    ``undelivered_since``), the bearing is not refused; the sample, once decoded, places
    it. A link whose thread stays stuck holds a bearing at most ``backlog_grace`` s past its
    wait, then it is refused as before."""
    core, journal = _core(tmp_path)     # telemetry at 1.0 s, at (0, 0)
    try:
        mav = _mav(1)
        undecoded = [11.0]   # a frame that arrived at 11 s (clock), not decoded yet
        core.undelivered_since = lambda vehicle: undecoded[0] if vehicle == 1 else None
        core.handle_bearing_payload(1, _b(3.0, 0.4, 1), 10.0)     # 2 s ahead: held, its wait 2 s
        core.tick(12.5)   # past the wait: refused before, as still ahead of the telemetry
        assert core.counters["bearing.ahead_of_telemetry"] == 0 and core.vehicles[1].held
        core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(3000, 0.0, 0.0, 0, 0, 0, 0)), 12.6)
        undecoded[0] = None
        core.flush(12.6)
        assert [e.payload["seq"] for e in journal.events(("bearing",))] == [1] and not core.vehicles[1].held
        # the thread stuck: a bearing 3 s ahead of the newest sample (its wait: two 2 s periods)
        undecoded[0] = 12.7
        core.handle_bearing_payload(1, _b(6.0, 0.4, 2), 13.0)
        core.tick(13.0 + 4.0 + core.config.backlog_grace - 0.5)
        assert core.counters["bearing.ahead_of_telemetry"] == 0 and core.vehicles[1].held
        core.tick(13.0 + 4.0 + core.config.backlog_grace + 0.5)
        assert core.counters["bearing.ahead_of_telemetry"] == 1 and not core.vehicles[1].held
    finally:
        journal.close()


def test_a_bearing_still_ahead_of_the_telemetry_at_its_hold_timeout_moves_no_pose(tmp_path):
    """A bearing stamped 2 s ahead of the vehicle's telemetry is held, and refused (counted)
    when it is still ahead at HOLD_TIMEOUT: it never puts the newest pose in the future, so
    the vehicle's own bearings after it each get the pose at their time, none refused."""
    from robustloc.service.intake import HOLD_TIMEOUT

    core, journal = _core(tmp_path)     # telemetry at 1.0 s, at (0, 0)
    try:
        mav = _mav(1)
        core.handle_bearing_payload(1, _b(3.0, 0.4, 1), 10.0)     # 2 s ahead: held
        assert core.counters["bearing.held"] == 1
        wall = 10.0
        for k in range(1, 16):      # the rover moves 1 cm per 0.1 s; its sensor's bearing each sample
            t, wall = 1.0 + 0.1 * k, 10.0 + 0.1 * k
            core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(round(t * 1000)), 0.01 * k, 0.0,
                                                                              0, 0, 0, 0)), wall)
            core.handle_bearing_payload(1, _b(t, 0.5 + 0.01 * k, 100 + k), wall)
            core.flush(wall)
        assert wall - 10.0 > HOLD_TIMEOUT
        assert core.counters["bearing.ahead_of_telemetry"] == 1 and core.counters["rejected.bearing"] == 1
        assert "ahead of its telemetry" in core.rejections[-1].reason
        assert not core.vehicles[1].held
        rows = [(e.payload["seq"], e.payload["pose_index"], e.payload["time"]) for e in journal.events(("bearing",))]
        assert [s for s, _k, _t in rows] == list(range(101, 116))       # every own bearing, not the future one
        poses = [k for _s, k, _t in rows]
        assert poses == sorted(set(poses)), "own bearings share a stale pose"
        assert max(core.vehicles[1].pose_times.array) < 2.6      # no pose at the future time
    finally:
        journal.close()


@pytest.mark.parametrize("hz", [1.0, 2.0, 10.0])
def test_bearings_are_not_refused_for_leading_slow_telemetry(tmp_path, hz):
    """A vehicle reporting its position at ``hz`` (as a real Rover's stream rate may be) and a
    goniometer at 10 Hz: a bearing taken after the newest sample leads it by up to one
    telemetry period and waits for the next sample; none is refused as ahead of the
    telemetry, whatever the rate (with the fixed 0.1 s lead, 65 of 187 were at 1 Hz)."""
    rng = np.random.default_rng(0)
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, Outputs(), clock=lambda: 0.0)
        mav = _mav(1)
        events, t, seq = [], 1.0, 0
        while t < 20.0:   # telemetry stamped t, arriving 20 +- 15 ms later
            events.append((t + 0.02 + rng.uniform(-0.015, 0.015), "position", t))
            t += 1.0 / hz
        t = 1.3
        while t < 20.0:   # bearings at 10 Hz, arriving 20 ms later
            seq += 1
            events.append((t + 0.02, "bearing", t, seq))
            t += 0.1
        events += [(0.05 * k, "tick") for k in range(420)]
        for ev in sorted(events, key=lambda e: e[0]):
            if ev[1] == "position":
                msg = mav.local_position_ned_encode(int(round(1000 * ev[2])), 0.01 * ev[2], 0.0, 0, 0, 0, 0)
                core.handle_mavlink(1, _wire(mav, msg), ev[0])
            elif ev[1] == "bearing":
                core.handle_bearing_payload(1, Bearing(vehicle=1, time=ev[2], azimuth=0.5, frame="world", sigma=0.1,
                                                       seq=ev[3]).to_bytes(), ev[0])
            else:
                core.tick(ev[0])
        assert core.counters["bearing.ahead_of_telemetry"] == 0
        assert core.counters["bearing.held"] > 0   # the case under test: bearings led the telemetry


def _bare_core(tmp_path):
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    journal = Journal(config.journal)
    return ServiceCore(config, journal, Outputs(), clock=lambda: 10.0), journal, _mav(1)


def test_the_start_pose_waits_for_the_vehicles_heading_before_a_body_frame_bearing(tmp_path):
    """LOCAL_POSITION_NED comes before ATTITUDE (the SITL's order, and often ArduPilot's): a
    body-frame bearing at the start pose waits for the heading it is turned by, and the
    start pose is the first position with that heading."""
    core, journal, mav = _bare_core(tmp_path)
    try:
        core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(1000, 0.5, -0.25, 0, 0, 0, 0)), 10.0)
        body = Bearing(vehicle=1, time=1.05, azimuth=-1.886, frame="body", sigma=0.1, seq=1).to_bytes()
        core.handle_bearing_payload(1, body, 10.0)
        core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(1100, 0.5, -0.25, 0, 0, 0, 0)), 10.0)
        assert not core.vehicles[1].registered and core.counters["bearing.before_heading"] == 1
        core.handle_mavlink(1, _wire(mav, mav.attitude_encode(1100, 0, 0, np.pi, 0, 0, 0)), 10.0)
        assert core.vehicles[1].registered
        core.flush(10.0)
        start = [e.payload["start"] for e in journal.events(("vehicle",))]
        assert start == [[0.5, -0.25, pytest.approx(np.pi)]]        # the first position, the heading
        assert journal.count("bearing") == 1 and core.counters.get("vehicle.no_attitude", 0) == 0
    finally:
        journal.close()


def test_a_world_frame_bearing_needs_no_heading_and_a_vehicle_without_attitude_starts_at_heading_0(tmp_path):
    core, journal, mav = _bare_core(tmp_path)
    try:   # a world-frame bearing is not turned by the heading: the start pose is made at once
        core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(1000, 0.0, 0.0, 0, 0, 0, 0)), 10.0)
        assert not core.vehicles[1].registered
        core.handle_bearing_payload(1, _b(1.0, 0.5, 1), 10.0)
        assert core.vehicles[1].registered and core.counters.get("bearing.before_position", 0) == 0
    finally:
        journal.close()
    (tmp_path / "b").mkdir()
    core, journal, mav = _bare_core(tmp_path / "b")
    try:   # no ATTITUDE at all: registered after ATTITUDE_GRACE s of its clock, at heading 0, counted
        from robustloc.service.vehicles import ATTITUDE_GRACE
        for k in range(int(10 * ATTITUDE_GRACE) + 1):
            assert not core.vehicles[1].registered, k
            core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(1000 + 100 * k, 0.0, 0.0, 0, 0, 0, 0)),
                                10.0)
        assert core.vehicles[1].registered and core.counters["vehicle.no_attitude"] == 1
        assert [e.payload["start"] for e in journal.events(("vehicle",))] == [[0.0, 0.0, 0.0]]
    finally:
        journal.close()


def test_a_vehicle_that_sends_one_position_and_nothing_else_is_registered_after_the_grace(tmp_path):
    """No ATTITUDE, no bearing, no more telemetry (a vehicle waiting for its first target):
    the service's own clock ends the wait for the heading."""
    from robustloc.service.vehicles import ATTITUDE_WALL_GRACE

    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    journal = Journal(config.journal)
    now = [10.0]
    core = ServiceCore(config, journal, Outputs(), clock=lambda: now[0])
    mav = _mav(1)
    try:
        core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(1000, 0.0, 0.0, 0, 0, 0, 0)), now[0])
        core.tick(now[0] + ATTITUDE_WALL_GRACE / 2)     # a stall on the way, say: it waits
        assert not core.vehicles[1].registered
        core.tick(now[0] + ATTITUDE_WALL_GRACE)
        assert core.vehicles[1].registered and core.counters["vehicle.no_attitude"] == 1
    finally:
        journal.close()


def test_a_bearing_stamped_in_a_gap_of_the_telemetry_is_refused_not_put_on_the_pose_before_it(tmp_path):
    """The vehicle's telemetry (10 Hz, driving 1 cm a sample) jumps 5 s (its samples lost on
    the way, a stall through a bridge without a cache): a bearing stamped in the gap, held
    ahead of the telemetry or come after it, would go onto the sample before the gap, where
    the vehicle no longer was. It is refused (counted, its reason, health), no pose moves;
    one at the sample before the gap, and one in a gap the vehicle stood still across, are
    placed as usual. One 0.05 s after that sample, within a telemetry period of it, went onto
    it unchecked before; between it and the next, 5 s later, the interpolation is no better
    bounded than in the gap (paper-2016's 1 mm tolerance, no range yet): refused too
    (``bearing.off_its_samples``)."""
    core, journal = _core(tmp_path)     # telemetry at 1.0 s, at (0, 0)
    try:
        mav = _mav(1)

        def position(t: float, x: float, wall: float) -> None:
            core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(round(t * 1000)), x, 0.0,
                                                                              0, 0, 0, 0)), wall)
        for k in range(1, 6):
            position(1.0 + 0.1 * k, 0.01 * k, 10.0 + 0.1 * k)     # up to 1.5 s, at 5 cm
        core.handle_bearing_payload(1, _b(1.5, 0.5, 1), 10.6)    # at the last sample: placed there
        core.handle_bearing_payload(1, _b(1.55, 0.55, 5), 10.6)  # 0.05 s after the last sample: held
        core.handle_bearing_payload(1, _b(3.0, 0.6, 2), 10.6)    # in the gap to come: held
        assert core.counters["bearing.held"] == 2
        position(6.5, 0.5, 10.7)                                  # 5 s later, 45 cm further
        core.handle_bearing_payload(1, _b(4.0, 0.7, 3), 10.7)    # in the gap, come after it
        core.flush(10.7)
        assert core.counters["bearing.in_telemetry_gap"] == 2 and core.counters["bearing.off_its_samples"] == 1
        assert core.counters["rejected.bearing"] == 3
        reason = core.rejections[-1].reason
        assert "timestamp 4.000 s falls in a 5.0 s gap of its telemetry (1.500 s to 6.500 s" in reason, reason
        first = [r.reason for r in core.rejections if "seq 5" in r.reason]
        assert len(first) == 1 and "timestamp 1.550 s falls between its telemetry samples of 1.500 s and " \
            "6.500 s" in first[0], first
        rows = [(e.payload["seq"], e.payload["time"]) for e in journal.events(("bearing",))]
        assert rows == [(1, 1.5)], rows
        assert [e.payload["time"] for e in journal.events(("odometry",))] == [1.5]
        health = core.health(True)
        assert "vehicle 1: 2 bearing(s) refused, stamped in a gap of its telemetry (its frames lost on the way)" \
            in health["reasons"] and health["status"] == "degraded"
        assert health["bearings_refused"][1]["since_accepted"] == 3
        # standing still across a gap: where it was is where it is
        position(6.6, 0.51, 10.8)
        position(12.0, 0.51, 10.9)
        core.handle_bearing_payload(1, _b(9.0, 0.8, 4), 10.9)
        core.flush(10.9)
        assert [e.payload["seq"] for e in journal.events(("bearing",))] == [1, 4]
        assert core.counters["bearing.in_telemetry_gap"] == 2
    finally:
        journal.close()


def test_a_parked_vehicle_keeps_its_bearings_across_a_sample_lost_on_a_radio_link(tmp_path):
    """A rover parked at its target (EKF jitter of 3 mm, a 1 m step: a 10 cm arrival
    tolerance), LOCAL_POSITION_NED at 4 Hz over a radio link that loses one sample: a bearing
    stamped in the lost sample's half-second is placed on the sample before it, as any
    other (it is where the service holds it to be), not refused, and health stays ok. The
    same gap with a move past the tolerance (30 cm) is bridged too: the bearing goes onto the
    position interpolated between the samples around it (at the default max_acceleration of
    6 m/s² within 6 m/s² x 0.45 s x 0.05 s / 2 = 6.8 cm of where the rover was); a gap of 3 s
    (6.75 m off mid-gap) is not: refused, health degraded."""
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, step=1.0)
    journal = Journal(config.journal)
    core = ServiceCore(config, journal, Outputs(), clock=lambda: 10.0)
    mav = _mav(1)
    try:
        def position(t: float, x: float) -> None:
            y = 0.003 if round(4 * t) % 2 else -0.003      # jitter
            core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(round(t * 1000)), 5.0 + x, y,
                                                                              0, 0, 0, 0)), 10.0)
        core.handle_mavlink(1, _wire(mav, mav.heartbeat_encode(10, 3, 0, 15, 4)), 10.0)
        core.handle_mavlink(1, _wire(mav, mav.attitude_encode(1000, 0, 0, 0.0, 0, 0, 0)), 10.0)
        for k in range(8):
            position(1.0 + 0.25 * k, 0.0)                    # up to 2.75 s
        position(3.25, 0.004)                                # the sample at 3.0 s lost
        core.handle_bearing_payload(1, _b(3.2, 0.5, 1), 10.0)   # 0.45 s after the sample before it
        core.flush(10.0)
        assert _gap_refusals(core) == 0 and [e.payload["seq"] for e in journal.events(("bearing",))] == [1]
        health = core.health(True)
        assert health["status"] == "ok", health["reasons"]
        for k in range(1, 4):
            position(3.25 + 0.25 * k, 0.0)                   # up to 4.0 s
        position(4.5, 0.3)                                   # 4.25 s lost, and 30 cm driven
        core.handle_bearing_payload(1, _b(4.45, 0.6, 2), 10.0)
        core.flush(10.0)
        assert _gap_refusals(core) == 0 and core.counters["bearing.gap_bridged"] == 1
        rows = list(journal.events(("bearing",)))
        assert [e.payload["seq"] for e in rows] == [1, 2]
        odometry = list(journal.events(("odometry",)))[-1].payload
        assert odometry["time"] == 4.45 and odometry["belief"][0] == pytest.approx(5.0 + 0.3 * 0.45 / 0.5)
        assert rows[-1].payload["pose_index"] == len(core.vehicles[1].pose_times) - 1
        assert core.health(True)["status"] == "ok"
        position(7.5, 1.5)                                   # 3 s lost, and 1.2 m driven
        core.handle_bearing_payload(1, _b(6.0, 0.7, 3), 10.0)
        core.flush(10.0)
        assert _gap_refusals(core) == 1 and [e.payload["seq"] for e in journal.events(("bearing",))] == [1, 2]
        reason = core.rejections[-1].reason
        assert "between them it may be 6.75 m off (max_acceleration 6 m/s²), more than the 0.1 m" in reason, reason
        assert core.health(True)["status"] == "degraded"
    finally:
        journal.close()


def _gap_refusals(core) -> int:
    return core.counters.get("bearing.in_telemetry_gap", 0)


def _heading_0_core(config, journal, mav):
    """A ServiceCore at wall time 10 s whose vehicle 1 has told its heading (0)."""
    core = ServiceCore(config, journal, Outputs(), clock=lambda: 10.0)
    core.handle_mavlink(1, _wire(mav, mav.attitude_encode(1000, 0, 0, 0.0, 0, 0, 0)), 10.0)
    return core


def _position_at(core, mav, t: float, at: tuple[float, float]) -> None:
    """Vehicle 1's LOCAL_POSITION_NED at ``at`` (north, east), stamped ``t`` s of its boot clock."""
    core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(round(t * 1000)), at[0], at[1], 0, 1.0,
                                                                      0, 0)), 10.0)


def _bearing_from(core, t: float, at: tuple[float, float], source: tuple[float, float], sigma: float,
                  seq: int) -> None:
    """Vehicle 1's world-frame bearing of ``source`` from ``at``, stamped ``t``, flushed."""
    az = math.atan2(source[1] - at[1], source[0] - at[0])
    core.handle_bearing_payload(1, Bearing(vehicle=1, time=t, azimuth=az, frame="world", sigma=sigma,
                                           seq=seq).to_bytes(), 10.0)
    core.flush(10.0)


def test_a_bearing_between_two_samples_of_the_vehicles_own_cadence_is_held_to_the_same_bound(tmp_path):
    """LOCAL_POSITION_NED at 1 Hz (a stock Rover's ``SRn_POSITION``), none lost, the rover
    driving north at 1 m/s; step 2 m (a 0.2 m arrival tolerance), the default
    max_acceleration (6 m/s²): mid-way between two samples the interpolated position may be
    6 x 0.5 x 0.5 / 2 = 0.75 m from the rover's. Before the source has a range a bearing there
    is refused (``bearing.off_its_samples``: no gap, health names none); one 0.05 s after a
    sample (0.14 m) and one at a sample are placed as they were. Once the source has a range
    the one mid-way is placed with its sigma combined in quadrature with what 0.75 m does to
    its azimuth at the least range the estimate allows (asin(0.75 / least), the bound of a
    uniform error: std that / sqrt(3)), journaled, and so is one held past its wait for a sample that was lost
    (onto the newest sample, as far off as the speed between the two newest and the bound
    allow); a restart on the journal rebuilds the same estimate bit for bit. Before, no bound
    was checked within the cadence nor past the newest sample: every one went in at its own
    sigma."""
    from test_restart_restore import _assert_same, _state

    source = (10.0, 10.0)
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, step=2.0,
                           sigma_floor=0.0)
    assert config.max_acceleration == 6.0
    mav = _mav(1)

    def position(core, t: float) -> None:
        _position_at(core, mav, t, (t - 1.0, 0.0))

    def bearing(core, t: float, seq: int) -> None:
        _bearing_from(core, t, (t - 1.0, 0.0), source, 0.01, seq)

    with Journal(config.journal) as journal:
        core = _heading_0_core(config, journal, mav)
        for t in (1.0, 2.0, 3.0):
            position(core, t)
        bearing(core, 2.0, 1)
        assert core.snapshot is None or core.snapshot.known_cov is None   # no range yet
        bearing(core, 2.5, 2)    # mid-way: 0.75 m
        bearing(core, 2.05, 3)   # 0.05 s after the sample: 6 x 0.05 x 0.95 / 2 = 0.14 m
        bearing(core, 3.0, 4)    # at the sample
        rows = [e.payload for e in journal.events(("bearing",))]
        assert [(p["seq"], p["sigma"]) for p in rows] == [(1, 0.01), (3, 0.01), (4, 0.01)], rows
        assert core.counters["bearing.off_its_samples"] == 1 and core.counters["rejected.bearing"] == 1
        reason = core.rejections[-1].reason
        assert "seq 2: timestamp 2.500 s falls between its telemetry samples of 2.000 s and 3.000 s (between " \
               "them it may be 0.75 m off (max_acceleration 6 m/s²), more than the 0.2 m its bearing tells (no " \
               "range of the source yet)): refused" in reason, reason
        assert core.counters.get("bearing.in_telemetry_gap", 0) == 0
        assert not any("gap of its telemetry" in r for r in core.health(True)["reasons"])
        seq, t = 4, 3.0
        while core.snapshot.known_cov is None:   # bearings at the samples until the source has a range
            t += 1.0
            assert t < 12.0, "no range of the source after 10 m"
            position(core, t)
            seq += 1
            bearing(core, t, seq)
        position(core, t + 1.0)
        snap = core.snapshot
        at = (t - 0.5, 0.0)
        least = math.hypot(snap.source[0] - at[0], snap.source[1] - at[1]) \
            - 2.0 * math.sqrt(np.linalg.eigvalsh(snap.known_cov)[-1])
        assert 0.01 * least < 0.75   # more than its own sigma tells: the raise is no rounding
        bearing(core, t + 0.5, seq + 1)
        row = [e.payload for e in journal.events(("bearing",))][-1]
        assert row["seq"] == seq + 1 and row["sigma_reported"] == 0.01
        # in quadrature with its own: asin(0.75 / least), a uniform's bound, has a std of that / sqrt(3)
        assert row["sigma"] == pytest.approx(math.sqrt(0.01 ** 2 + math.asin(0.75 / least) ** 2 / 3.0), rel=1e-9)
        assert core.counters["bearing.sigma_for_placement"] == 1 and core.counters["rejected.bearing"] == 1
        # 0.5 s past the newest sample, the next one lost: held two periods, then onto the newest
        # sample, which the rover (1 m/s between the two newest) may be 1 x 0.5 + 6 x 0.5 x 1.5 / 2 from
        snap = core.snapshot
        least = math.hypot(snap.source[0] - t, snap.source[1]) \
            - 2.0 * math.sqrt(np.linalg.eigvalsh(snap.known_cov)[-1])
        core.handle_bearing_payload(1, Bearing(vehicle=1, time=t + 1.5, azimuth=0.9, frame="world", sigma=0.01,
                                               seq=seq + 2).to_bytes(), 10.0)
        assert core.counters["bearing.held"] == 1
        core.tick(12.5)
        core.flush(12.5)
        row = [e.payload for e in journal.events(("bearing",))][-1]
        assert row["seq"] == seq + 2 and row["placement"] == pytest.approx(0.5 + 2.25, rel=1e-9), row
        assert row["sigma"] == pytest.approx(math.sqrt(0.01 ** 2 + math.asin(2.75 / least) ** 2 / 3.0), rel=1e-9), row
        live = _state(core.est)
    with Journal(config.journal) as journal:
        restored = ServiceCore(config, journal, Outputs(), clock=lambda: 20.0)
        _assert_same(_state(restored.est), live)


def test_a_placed_bearings_sigma_adds_its_placements_variance_to_its_own():
    """sigma^2 = sigma0^2 + asin(bound / least)^2 / 3: independent errors, the placement's
    uniform within the azimuth a disc of radius ``bound`` subtends at ``least`` m; nothing
    bounds it without a range, nor when the source may be within the bound."""
    from robustloc.service.intake import placed_sigma

    assert placed_sigma(0.02, 0.0, 10.0) == 0.02
    for sigma, bound, least in ((0.01, 0.75, 14.0), (0.3, 0.75, 14.0), (0.01, 5.0, 6.0)):
        got = placed_sigma(sigma, bound, least)
        assert got ** 2 - sigma ** 2 == pytest.approx(math.asin(bound / least) ** 2 / 3.0, rel=1e-9)
        assert got > max(sigma, 0.0) and got < sigma + bound / least   # not a max, not a sum
    # a bound small against its own sigma hardly moves it (the rule before kept it exactly);
    # one large against it is no longer the bound over the range, which took a worst case for a std
    assert placed_sigma(0.0175, 0.05, 15.0) == pytest.approx(0.0175, rel=1e-2)
    assert placed_sigma(0.0175, 1.0, 15.0) == pytest.approx(math.asin(1.0 / 15.0) / math.sqrt(3.0), rel=0.1)
    assert placed_sigma(0.01, 1.0, None) == math.inf and placed_sigma(0.01, 2.0, 2.0) == math.inf
    assert placed_sigma(0.01, 1.0, -0.5) == math.inf


def test_a_journal_of_sigmas_another_rule_raised_restores_the_estimate_it_made(tmp_path, monkeypatch):
    """The journal carries the sigma each bearing was used with: a journal written when a
    raised sigma replaced the bearing's own (bound / least range) restores, under the rule
    that adds them in quadrature, the estimate it made bit for bit, and those sigmas are
    not the ones the rule now gives."""
    from test_restart_restore import _assert_same, _state

    from robustloc.service import intake

    source = (10.0, 10.0)
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, step=2.0,
                           sigma_floor=0.0)
    mav = _mav(1)
    with monkeypatch.context() as m:
        m.setattr(intake, "placed_sigma",
                  lambda sigma, bound, least: math.inf if least is None or least <= 0 else max(sigma, bound / least))
        with Journal(config.journal) as journal:
            core = _heading_0_core(config, journal, mav)
            for k in range(1, 16):   # 1 Hz, driving north at 1 m/s: a bearing at each sample, one mid-way
                t = float(k)
                _position_at(core, mav, t, (t - 1.0, 0.0))
                _bearing_from(core, t, (t - 1.0, 0.0), source, 0.01, 2 * k)
                if k > 1:
                    _bearing_from(core, t - 0.5, (t - 1.5, 0.0), source, 0.01, 2 * k + 1)
            raised = [e.payload for e in journal.events(("bearing",)) if "placement" in e.payload]
            assert raised and all(p["sigma"] > p["sigma_reported"] for p in raised)
            live = _state(core.est)
    for p in raised:   # what the rule now would give them is another sigma
        assert placed_sigma_now(p) != p["sigma"]
    with Journal(config.journal) as journal:
        restored = ServiceCore(config, journal, Outputs(), clock=lambda: 20.0)
        _assert_same(_state(restored.est), live)


def test_a_bearing_whose_placement_reaches_the_least_range_is_refused_saying_the_source_may_be_within_it(
        tmp_path, monkeypatch):
    """A bearing mid-way between two samples 1 s apart (0.75 m off at 6 m/s²): where the
    estimate allows the source 0.5 m from the vehicle, nothing bounds its azimuth (the source
    may be within the bound): refused, and its reason says so; at 10 m it is placed, its sigma
    and asin(0.75 / 10) / sqrt(3) in quadrature. (The least range is set here: the rule, not
    the estimate, is under test.)"""
    from robustloc.service.intake import BearingIntake

    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, step=2.0,
                           sigma_floor=0.0)
    mav = _mav(1)
    least = [0.5]
    monkeypatch.setattr(BearingIntake, "_least_range", lambda self, at: least[0])
    with Journal(config.journal) as journal:
        core = _heading_0_core(config, journal, mav)
        for t in (1.0, 2.0, 3.0):
            _position_at(core, mav, t, (t - 1.0, 0.0))
        _bearing_from(core, 1.5, (0.5, 0.0), (10.0, 10.0), 0.01, 1)
        assert journal.count("bearing") == 0 and core.counters["bearing.off_its_samples"] == 1
        reason = core.rejections[-1].reason
        assert "more than its bearing can tell at 0.5 m (the least range the estimate allows: the source may be " \
               "within that of where it was)" in reason, reason
        least[0] = 10.0
        _bearing_from(core, 2.5, (1.5, 0.0), (10.0, 10.0), 0.01, 2)
        row = [e.payload for e in journal.events(("bearing",))][-1]
        assert row["seq"] == 2 and row["placement"] == pytest.approx(0.75, rel=1e-9)
        assert row["sigma"] == pytest.approx(math.sqrt(0.01 ** 2 + math.asin(0.075) ** 2 / 3.0), rel=1e-9), row


def placed_sigma_now(p: dict) -> float:
    """The sigma the rule now gives a journaled bearing row raised as ``bound / least``."""
    from robustloc.service.intake import placed_sigma

    least = p["placement"] / p["sigma"]
    return placed_sigma(p["sigma_reported"], p["placement"], least)


def test_a_bearing_placed_where_the_estimate_allows_the_source_says_so_not_that_it_has_no_range(tmp_path):
    """A rover driving 1 m/s past a source 0.71 m off its track, LOCAL_POSITION_NED at 1 Hz,
    a bearing (sigma 0.3 rad) at each sample: at 6 s (at 5 m) the source has a range. The
    next sample, at 7 s, has the rover turned towards it (5, 0.35); a bearing mid-way
    (0.75 m off at 6 m/s²) is where the estimate's 2 sigma reach the source (its least
    range below 0): no sigma covers an offset there, so it is refused, and its reason says
    that, not "no range of the source yet", which the snapshot contradicts."""
    from robustloc.graphs.criteria import covariance_criteria

    source = (5.0, 0.71)
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, step=2.0,
                           sigma_floor=0.0)
    mav = _mav(1)

    def position(core, t: float, x: float, y: float) -> None:
        _position_at(core, mav, t, (x, y))

    def bearing(core, t: float, at: tuple[float, float], seq: int) -> None:
        _bearing_from(core, t, at, source, 0.3, seq)

    with Journal(config.journal) as journal:
        core = _heading_0_core(config, journal, mav)
        for k in range(1, 7):
            position(core, float(k), k - 1.0, 0.0)
            bearing(core, float(k), (k - 1.0, 0.0), k)
        snap = core.snapshot
        assert snap.known_cov is not None   # the source has a range
        position(core, 7.0, 5.0, 0.35)
        at = (5.0, 0.175)   # interpolated at 6.5 s
        assert math.hypot(snap.source[0] - at[0], snap.source[1] - at[1]) \
            < 2.0 * float(covariance_criteria(snap.known_cov)["e"])   # the least range is below 0
        n = journal.count("bearing")
        bearing(core, 6.5, at, 7)
        assert journal.count("bearing") == n and core.counters["bearing.off_its_samples"] == 1
        reason = core.rejections[-1].reason
        assert "timestamp 6.500 s falls between its telemetry samples of 6.000 s and 7.000 s" in reason, reason
        assert "no range of the source yet" not in reason and "the estimate allows the source where it was" \
            in reason, reason


def test_a_bearing_in_a_gap_is_placed_with_its_sigma_and_the_interpolations_in_quadrature(tmp_path):
    """paper-2016's step (1 cm: an arrival tolerance of 1 mm), a rover driving 0.1 m/s with
    LOCAL_POSITION_NED at 4 Hz and a goniometer at 4 Hz, the source ~1 m away: once the
    source is estimated, a sample lost while it drives leaves a 0.5 s gap; at 0.375 s into it
    the default 6 m/s² bounds the interpolation's error by 14 cm: far past the tolerance.
    Placed, between the samples, its sigma and what the 14 cm do to its azimuth at the least
    range the estimate allows in quadrature (before, the latter alone); with no estimate of
    the source (its own tolerance alone) the same gap refuses it."""
    source = np.array([0.5, 1.0])

    def drive(core, lose: float, samples: int):
        mav = _mav(1)
        for k in range(1, samples):
            t = 1.0 + 0.25 * k
            x = 0.025 * k
            if abs(t - lose) > 1e-9:
                core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(round(t * 1000)), x, 0.0,
                                                                                  0, 0, 0, 0)), 10.0)
            bt = t - 0.125 if abs(t - 0.125 - lose) < 0.2 else t
            az = math.atan2(source[1], source[0] - (bt - 1.0) * 0.1)
            core.handle_bearing_payload(1, _b(bt, az, k), 10.0)
            core.flush(10.0)

    core, journal = _core(tmp_path)     # telemetry at 1.0 s, at (0, 0)
    try:
        drive(core, lose=7.0, samples=26)   # the sample at 7 s lost; the bearing of 7.125 s in its gap
        assert core.snapshot.source is not None and core.snapshot.known_cov is not None
        assert _gap_refusals(core) == 0 and core.counters["bearing.gap_bridged"] == 1
        odometry = {e.payload["time"]: e.payload["belief"] for e in journal.events(("odometry",))}
        assert odometry[7.125][0] == pytest.approx(0.1 * 6.125)
        assert odometry[6.875][0] == pytest.approx(0.1 * 5.875)   # within the cadence: interpolated too
        row = next(e.payload for e in journal.events(("bearing",)) if e.payload["time"] == 7.125)
        assert row["placement"] == pytest.approx(0.5 * 6.0 * 0.375 * 0.125, rel=1e-9)
        assert row["sigma"] > 0.1 and row["sigma_reported"] == 0.1, row
        # sigma^2 = 0.1^2 + asin(bound / least)^2 / 3: the least range it was raised at is below
        # the rover's distance from the source (1.006 m), and not far below (the estimate is close)
        least = row["placement"] / math.sin(math.sqrt(3.0 * (row["sigma"] ** 2 - 0.1 ** 2)))
        assert 0.5 < least < math.hypot(*(source - [0.1 * 6.125, 0.0])), (least, row)
    finally:
        journal.close()
    other = tmp_path / "no-estimate"
    other.mkdir()
    core, journal = _core(other)
    try:
        drive(core, lose=1.75, samples=5)   # the same gap before any estimate of the source
        assert _gap_refusals(core) == 1 and "more than the 0.001 m its bearing tells" in core.rejections[-1].reason
    finally:
        journal.close()


def test_the_telemetry_period_is_computed_once_per_sample_and_not_for_a_bearing_no_sample_brackets(
        tmp_path, monkeypatch):
    """The median of the last 8 intervals is kept until the next sample; a bearing at or
    after the newest sample, the usual case, cannot be in a gap and asks for no period."""
    from robustloc.service.vehicles import VehicleState

    vs = VehicleState(vehicle=1)
    for k in range(10):
        vs.telemetry.append((0.25 * k, 0.0, 0.0))
    assert vs.telemetry_period() == 0.25
    vs.telemetry.append((2.5, 0.0, 0.0))
    vs.telemetry.append((3.5, 0.0, 0.0))
    vs.telemetry.append((4.5, 0.0, 0.0))
    vs.telemetry.append((5.5, 0.0, 0.0))
    vs.telemetry.append((6.5, 0.0, 0.0))
    assert vs.telemetry_period() == 1.0     # recomputed: 5 of the last 8 intervals are 1 s
    vs.telemetry.clear()
    assert vs.telemetry_period() == 0.0

    core, journal = _core(tmp_path)     # telemetry at 1.0 s, at (0, 0)
    try:
        calls = []
        real = VehicleState.telemetry_period
        monkeypatch.setattr(VehicleState, "telemetry_period", lambda self: calls.append(1) or real(self))
        mav = _mav(1)
        for k in range(1, 40):
            t = 1.0 + 0.25 * k
            core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(round(t * 1000)), 0.01 * k, 0.0,
                                                                              0, 0, 0, 0)), 10.0)
            core.handle_bearing_payload(1, _b(t, 0.5, k), 10.0)   # at the newest sample: staged at once
            core.flush(10.0)
        assert len(list(journal.events(("bearing",)))) == 39 and calls == []
    finally:
        journal.close()


def test_a_late_bearing_in_a_gap_is_judged_by_the_pose_it_goes_onto_not_the_interpolation(tmp_path):
    """A rover driving 1 m/s with LOCAL_POSITION_NED at 4 Hz; the samples of 4.25-4.75 s are
    lost (a 1 s gap, 1 m driven). Bearings at 4.0 s and 5.0 s make poses there; then one
    stamped 4.6 s comes late (within the reorder window): the interpolation between the
    samples around it is within 1 m/s² x 0.6 s x 0.4 s / 2 = 12 cm of where the rover was
    (under the 20 cm tolerance), but a late bearing goes onto the existing pose nearest its
    time (5.0 s, 40 cm on), not onto the interpolated position: judged by that, it is
    refused (it went onto the pose of 4.0 s, 60 cm back). One at 4.1 s (0.1 s after a sample:
    not in the gap by its name, held to the same bound: 1 m/s² x 0.1 s x 0.9 s / 2 = 4.5 cm)
    goes onto the pose of 4.0 s, 10 cm back. (max_acceleration 1 m/s²: a rover that turns only
    where it stands.)"""
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, step=2.0,
                           sigma_floor=0.0, max_acceleration=1.0)
    journal = Journal(config.journal)
    core = ServiceCore(config, journal, Outputs(), clock=lambda: 10.0)
    mav = _mav(1)

    def bearing(t: float, seq: int) -> None:
        core.handle_bearing_payload(1, Bearing(vehicle=1, time=t, azimuth=0.5 + 0.01 * seq, frame="world",
                                               sigma=1e-3, seq=seq).to_bytes(), 10.0)
        core.flush(10.0)

    try:
        core.handle_mavlink(1, _wire(mav, mav.attitude_encode(1000, 0, 0, 0.0, 0, 0, 0)), 10.0)
        for k in range(17):
            t = 1.0 + 0.25 * k
            if not 4.1 < t < 4.9:   # 4.25, 4.5, 4.75 lost
                core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(round(t * 1000)), t - 1.0, 0.0,
                                                                                  0, 1.0, 0, 0)), 10.0)
        bearing(4.0, 1)
        bearing(5.0, 2)
        vs = core.vehicles[1]
        assert [float(t) for t in vs.pose_times][-2:] == [4.0, 5.0]
        bearing(4.6, 3)   # late: in the gap, and the pose at or before it is 0.6 m back
        bearing(4.1, 4)   # late, within the cadence: the pose of 4.0 s, 0.1 m back (as it always was)
        rows = [e.payload for e in journal.events(("bearing",))]
        assert [p["seq"] for p in rows] == [1, 2, 4], rows
        assert _gap_refusals(core) == 1 and core.counters.get("bearing.gap_bridged", 0) == 0
        reason = core.rejections[-1].reason
        assert "seq 3" in reason, reason
        assert "the pose at 5.000 s it would go onto (it came late) is 0.4 m from there" in reason, reason
        assert rows[-1]["pose_index"] == len(vs.pose_times) - 2   # 4.1 s: the pose of 4.0 s
    finally:
        journal.close()


def test_a_late_bearing_goes_onto_the_pose_nearest_its_time_or_is_refused_when_that_is_too_far(tmp_path):
    """Two sensors on a rover driving 1 m/s, LOCAL_POSITION_NED at 4 Hz with none lost: a
    camera's bearings at 3.0 s and 5.0 s make poses there; then a goniometer's, with more
    latency, stamped 4.9 s (0.1 s older than the newest pose, within the reorder window):
    it goes onto the pose of 5.0 s, 10 cm from where the rover was (it went onto the pose
    at or before its time: 3.0 s, 1.9 m back). One stamped 4.0 s, 1 m from either pose,
    is refused (``bearing.late_off_pose``) rather than put 1 m from where it was taken."""
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, step=2.0,
                           sigma_floor=0.0)
    journal = Journal(config.journal)
    core = ServiceCore(config, journal, Outputs(), clock=lambda: 10.0)
    mav = _mav(1)

    def bearing(t: float, seq: int, sensor: str) -> None:
        core.handle_bearing_payload(1, Bearing(vehicle=1, time=t, azimuth=0.5 + 0.01 * seq, frame="world",
                                               sigma=1e-3, seq=seq, sensor=sensor).to_bytes(), 10.0)
        core.flush(10.0)

    try:
        core.handle_mavlink(1, _wire(mav, mav.attitude_encode(1000, 0, 0, 0.0, 0, 0, 0)), 10.0)
        for k in range(21):
            t = 1.0 + 0.25 * k
            core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(round(t * 1000)), t - 1.0, 0.0,
                                                                              0, 1.0, 0, 0)), 10.0)
        bearing(3.0, 1, "camera")
        bearing(5.0, 2, "camera")
        bearing(4.9, 3, "goniometer")
        bearing(4.0, 4, "goniometer")
        vs = core.vehicles[1]
        times = [float(t) for t in vs.pose_times]
        placed = {p["seq"]: times[p["pose_index"]] for p in (e.payload for e in journal.events(("bearing",)))}
        assert placed == {1: 3.0, 2: 5.0, 3: 5.0}, placed
        assert core.counters["bearing.late_off_pose"] == 1 and _gap_refusals(core) == 0
        reason = core.rejections[-1].reason
        assert "goniometer seq 4: timestamp 4.000 s came late" in reason and "at 3.000 s, is 1 m from where it " \
            "was, more than the 0.2 m its bearing tells" in reason, reason
    finally:
        journal.close()
