"""A restart while an operator has a vehicle: the restarted service must show and do what the
live one does. In process over a real SQLite journal: one service goes on (live); what its
journal holds at the same moment is copied as a SIGKILL leaves it (SQLite's backup API) and
a second service restores from the copy (restarted); both are then given the same inputs
and compared. The vehicle had arrived at the service's target and awaited the step's
bearing when its operator took it (MANUAL); the step's bearing, taken at the arrival, is
delivered late. Over the SITL rover, Zenoh and a ground station on UDP:
tests/test_restart_takeover_sitl.py."""

from __future__ import annotations

import json
import math
import sqlite3

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from robustloc.bridges.autopilot import GUIDED, MANUAL
from robustloc.bridges.messages import Bearing
from robustloc.service.journal import Journal
from test_faults_reboot import Rovers
from test_restart_operator import SET_GUIDED, _heard, _modes_sent, rule_decisions_from_where_it_is

#: counters a run's own inputs make (not those of how its link came up, which a restart redoes)
COUNTED = ("bearing.accepted", "odometry.accepted", "vehicle.resumed", "command.target", "command.target_resent")


def _at_target(tmp_path, steps: int = 30, **cfg) -> tuple[Rovers, float]:
    """The live service (``cfg``: its settings) after ``steps`` steps (30: the source
    estimated, the rule plans): the vehicle reports it is at its target, awaiting the step's
    bearing. Returns the rig and the vehicle clock s of the arrival."""
    (tmp_path / "live").mkdir()
    rig = Rovers(tmp_path / "live", vehicles=(1,), **cfg)
    for _ in range(steps):
        rig.step(1)
    rig.t_ms[1] += 100
    rig.now += 0.05
    rig.position(1)   # at the target
    assert rig.core.vehicles[1].phase == "awaiting-bearing"
    return rig, rig.t_ms[1] / 1000


def _at_target_and_taken(tmp_path, steps: int = 30) -> tuple[Rovers, float]:
    """:func:`_at_target`, then its operator's MANUAL. Returns the rig and the vehicle clock s
    of the arrival."""
    rig, arrived = _at_target(tmp_path, steps)
    vs = rig.core.vehicles[1]
    rig.heartbeat(1, MANUAL, True)
    assert vs.control == "paused-by-operator", vs.control_reason
    return rig, arrived


def _killed_copy(live: Rovers, tmp_path, strip: tuple[str, ...] = (), **changes) -> Rovers:
    """A service restored from what ``live``'s journal holds now (a SIGKILL's leftovers),
    its control events' fields ``strip`` removed (a journal of an older version) and
    ``changes`` made to them; the vehicle's clock and place as live's."""
    (tmp_path / "killed").mkdir()
    a = sqlite3.connect(f"file:{live.config.journal}?mode=ro", uri=True)
    b = sqlite3.connect(tmp_path / "killed" / "j.db")
    try:
        a.backup(b)
        with b:   # one transaction
            for seq, payload in b.execute("SELECT seq, payload FROM events WHERE kind='control'").fetchall():
                p = json.loads(payload)
                if p.get("control") != "paused-by-operator":
                    continue
                p = {k: v for k, v in p.items() if k not in strip} | changes
                b.execute("UPDATE events SET payload=? WHERE seq=?", (json.dumps(p), seq))
    finally:
        a.close()
        b.close()
    again = Rovers(tmp_path / "killed", vehicles=(1,), heard=False)
    again.t_ms, again.pos, again.now = dict(live.t_ms), dict(live.pos), live.now
    return again


def _bearing(rig: Rovers, t: float, at: tuple[float, float]) -> bytes:
    x, y = at
    return Bearing(vehicle=1, time=t, azimuth=math.atan2(1 - y, -x), frame="world", sigma=0.1).to_bytes()


def _drive_off(rig: Rovers) -> None:
    """The operator drives it 3 m east in 1 s (telemetry at 4 Hz, heartbeats MANUAL)."""
    x, y = rig.pos[1]
    for k in range(1, 5):
        rig.pos[1] = (x, y + 0.75 * k)
        rig.t_ms[1] += 250
        rig.now += 0.25
        rig.heartbeat(1, MANUAL, True)
        rig.position(1)
        rig.core.tick(rig.now)


def _shown(rig: Rovers) -> dict:
    """What the service shows of vehicle 1 (service/state's entry, mission and health), all
    but the ages and what the restart's own link set-up changes (the commands this process sent
    and how many its vehicle left unanswered)."""
    core, vs = rig.core, rig.core.vehicles[1]
    entry = {k: v for k, v in core.state()["vehicles"][1].items() if k not in ("heartbeat_age", "configure_commands",
                                                                              "commands_unanswered")}
    health = core.health(worker_alive=True)
    return {"entry": entry, "mission": core.mission_status(), "operator_since": vs.operator_since,
            "arrival_time": vs.arrival_time, "bearings_used": vs.bearings_used,
            "poses": len(vs.pose_times), "health": {k: health[k] for k in ("status", "reasons",
                                                                           "vehicles_paused_by_operator")}}


def _last_bearing(rig: Rovers) -> dict:
    with Journal(rig.config.journal) as j:
        return [e.payload for e in j.events(("bearing",))][-1]


def _counted(rig: Rovers) -> dict:
    return {k: rig.core.counters.get(k, 0) for k in COUNTED}


@pytest.mark.parametrize("drive", ["none", "before the kill", "after the restart"])
@pytest.mark.parametrize("bearing", ["at the arrival", "after the takeover"])
def test_a_restart_while_an_operator_has_the_vehicle_shows_and_does_what_the_live_service_does(
        tmp_path, drive, bearing):
    """The step's bearing taken at the arrival, delivered after the restart, completes the
    step as it does live (it was taken before the operator took the vehicle; before, the
    restart had no arrival nor takeover time and it completed nothing); one taken after the
    takeover completes nothing in both. The vehicle stays its operator's (nothing sent),
    shown with the same reason, takeover time and phase; the resume gives up the step (if it
    is not complete) and plans from where the vehicle is, the same target in both."""
    live, arrived = _at_target_and_taken(tmp_path)
    try:
        if drive == "before the kill":
            _drive_off(live)
        again = _killed_copy(live, tmp_path)
        try:
            rigs = (live, again)
            base = {id(r): _counted(r) for r in rigs}
            sent = {id(r): len(r.out.sent) for r in rigs}
            vs_live, vs_again = live.core.vehicles[1], again.core.vehicles[1]
            steps = vs_live.steps
            assert vs_again.control == "paused-by-operator" and vs_again.control_reason == vs_live.control_reason
            assert vs_again.operator_since == vs_live.operator_since is not None
            for rig in rigs:   # the operator's MANUAL heartbeats and telemetry go on
                _heard(rig, 1, MANUAL, True, seconds=1.0)
                if drive == "after the restart":
                    _drive_off(rig)
            t = arrived if bearing == "at the arrival" else live.t_ms[1] / 1000
            payload = _bearing(live, t, vs_live.belief_at(t))
            for rig in rigs:
                rig.core.handle_bearing_payload(1, payload, rig.now)
                rig.core.tick(rig.now)
            completes = bearing == "at the arrival"
            shown = _shown(live)
            assert _shown(again) == shown
            assert shown["entry"]["steps"] == steps + completes, shown
            assert shown["entry"]["phase"] == ("idle" if completes else "awaiting-bearing"), shown
            assert shown["entry"]["control"] == "paused-by-operator"
            assert shown["health"]["vehicles_paused_by_operator"] == [1]
            placed = _last_bearing(live)
            assert (placed["time"], placed["completes_step"]) == (pytest.approx(t), completes), placed
            assert _last_bearing(again) == placed   # the same pose, sigma and verdict
            assert again.core.snapshot.source.tobytes() == live.core.snapshot.source.tobytes()
            for rig in rigs:
                assert rig.out.sent[sent[id(rig)]:] == []   # nothing to the operator's vehicle
                assert rig.core.counters.get("vehicle.paused_by_operator", 0) == (rig is live)   # no second takeover
            # the hand-back: GUIDED asked in MANUAL, then planned from where the vehicle is
            for rig in rigs:
                assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
                assert (rig.core.vehicles[1].phase, rig.core.vehicles[1].target) == ("idle", None)
                _heard(rig, 1, MANUAL, True, seconds=1.0)
                assert _modes_sent(rig, 1)[-1:] == [SET_GUIDED]
                _heard(rig, 1, GUIDED, True, seconds=1.0)
                vs = rig.core.vehicles[1]
                assert (vs.control, vs.link, vs.phase) == ("service", "ready", "moving"), (vs.link, vs.phase)
            assert vs_again.target == vs_live.target and vs_again.heading == vs_live.heading
            assert _shown(again) == _shown(live)
            from_there, from_pose = rule_decisions_from_where_it_is(live.core, vs_live)
            assert vs_live.heading == pytest.approx(from_there.heading, abs=1e-9)
            if drive != "none" and completes:   # the test tells the two apart: scored from 3 m off, not from
                # the pose at the target (a bearing taken after the drive made its pose where it is)
                assert from_there.score != pytest.approx(from_pose.score, rel=1e-9)
            step = live.core.mission_model.step
            assert math.dist(vs_live.target, live.pos[1]) == pytest.approx(step, abs=1e-5)
            deltas = [{k: _counted(r)[k] - base[id(r)][k] for k in COUNTED} for r in rigs]
            assert deltas[0] == deltas[1], deltas
            assert deltas[0]["bearing.accepted"] == 1 and deltas[0]["vehicle.resumed"] == 1, deltas
        finally:
            again.journal.close()
    finally:
        live.journal.close()


def test_a_takeover_journaled_by_an_older_version_restores_as_before(tmp_path):
    """A journal without the takeover's time, arrival and samples (an older version's): the
    vehicle is its operator's all the same, on its way to the target as far as the journal
    tells; the step's bearing delivered late completes no step (no takeover time to judge
    it by), and the resume plans from where the vehicle is."""
    live, arrived = _at_target_and_taken(tmp_path)
    try:
        with Journal(live.config.journal) as j:
            fact = [e.payload for e in j.events(("control",)) if e.payload.get("control") == "paused-by-operator"][-1]
        assert fact["since"] == arrived and fact["arrived"] == arrived, fact
        assert fact["samples"] == [[arrived, *live.core.vehicles[1].telemetry[-1][1:]]], fact
        again = _killed_copy(live, tmp_path, strip=("since", "arrived", "samples"))
        try:
            vs = again.core.vehicles[1]
            assert (vs.control, vs.phase, vs.operator_since) == ("paused-by-operator", "moving", None)
            assert vs.control_reason == live.core.vehicles[1].control_reason
            assert again.core.counters.get("restore.takeover_refused", 0) == 0
            _heard(again, 1, MANUAL, True, seconds=1.0)
            steps, sent = vs.steps, len(again.out.sent)
            again.core.handle_bearing_payload(1, _bearing(again, arrived, again.pos[1]), again.now)
            again.core.tick(again.now)
            assert vs.steps == steps and vs.phase == "moving" and again.out.sent[sent:] == []
            assert again.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
            _heard(again, 1, MANUAL, True, seconds=1.0)
            _heard(again, 1, GUIDED, True, seconds=1.0)
            assert (vs.control, vs.phase) == ("service", "moving")
            assert math.dist(vs.target, again.pos[1]) == pytest.approx(again.core.mission_model.step, abs=1e-5)
        finally:
            again.journal.close()
    finally:
        live.journal.close()


@pytest.mark.parametrize("changes", [{"since": "soon"}, {"since": None, "arrived": 61.0}, {"samples": [[1.0, 2.0]]},
                                     {"arrived": 1e9}, {"samples": "x"}, {"since": float("inf")}])
def test_an_unreadable_takeover_fact_is_counted_and_the_vehicle_stays_its_operators(tmp_path, changes):
    """A takeover event whose time, arrival or samples cannot be read: left out (counted,
    ``restore.takeover_refused``), restored as an older version's; the human still wins."""
    live, _arrived = _at_target_and_taken(tmp_path)
    try:
        again = _killed_copy(live, tmp_path, **changes)
        try:
            vs = again.core.vehicles[1]
            assert again.core.counters["restore.takeover_refused"] == 1
            assert (vs.control, vs.phase, vs.operator_since) == ("paused-by-operator", "moving", None)
            assert vs.control_reason == live.core.vehicles[1].control_reason
            _heard(again, 1, MANUAL, True, seconds=1.0)
            assert again.out.sent == []
        finally:
            again.journal.close()
    finally:
        live.journal.close()


def test_without_the_takeovers_samples_the_steps_bearing_would_be_placed_off_where_it_was(tmp_path):
    """The journal has no pose nor update at the arrival: only the takeover's samples say where
    the vehicle was when it took the step's bearing. Without them (the arrival and takeover
    time kept) the bearing, delivered after the restart, still completes the step but falls
    between the journal's pose of the previous step and the first live sample, and is placed
    with its sigma raised for that gap; with them, where the vehicle was, at its own sigma,
    as live."""
    live, arrived = _at_target_and_taken(tmp_path)
    try:
        again = _killed_copy(live, tmp_path, strip=("samples",))
        try:
            for rig in (live, again):
                _heard(rig, 1, MANUAL, True, seconds=1.0)
                rig.core.handle_bearing_payload(1, _bearing(live, arrived, live.core.vehicles[1].belief_at(arrived)),
                                                rig.now)
                rig.core.tick(rig.now)
            placed, off = _last_bearing(live), _last_bearing(again)
            assert placed["completes_step"] and off["completes_step"]
            assert "placement" not in placed and off["placement"] > again.core._tolerance(), off
            assert off["sigma"] > placed["sigma"], (off, placed)
        finally:
            again.journal.close()
    finally:
        live.journal.close()


@pytest.mark.parametrize("when,completes", [(0.25, False), (0.0, True)])
def test_a_takeover_that_looked_like_a_boot_is_restored_at_its_heartbeat(tmp_path, when, completes):
    """At the target, its heartbeat silent 2 s, then MANUAL disarmed (a boot's look), judged
    its operator's once a sample in order shows its clock went on, 0.5 s later: taken at that
    heartbeat (the journaled ``since``, not the sample that judged it). After a restart a
    bearing 0.25 s after that heartbeat completes no step, the step's own (at the arrival)
    does, as live."""
    live, at = _at_target(tmp_path, steps=4)
    try:
        vs = live.core.vehicles[1]
        live.now += 2.0
        live.t_ms[1] += 2000   # its clock runs through the silence (a live vehicle's does)
        live.heartbeat(1, MANUAL, False)
        live.t_ms[1] += 500
        live.now += 0.5
        live.position(1)   # its clock went on: its operator's, taken at the heartbeat
        assert vs.control == "paused-by-operator" and vs.operator_since == at, (vs.control, vs.operator_since)
        again = _killed_copy(live, tmp_path)
        try:
            assert again.core.vehicles[1].operator_since == at and again.core.vehicles[1].phase == "awaiting-bearing"
            payload = _bearing(live, at + when, live.pos[1])
            for rig in (live, again):
                _heard(rig, 1, MANUAL, False, seconds=1.0)
                rig.core.handle_bearing_payload(1, payload, rig.now)
                rig.core.tick(rig.now)
            assert _last_bearing(again) == _last_bearing(live)
            assert _last_bearing(live)["completes_step"] is completes
            assert _shown(again) == _shown(live)
        finally:
            again.journal.close()
    finally:
        live.journal.close()


def test_a_takeover_that_leaves_it_guided_and_armed_never_times_out_its_steps_bearing(tmp_path):
    """Another station's "fly to here" (SET_POSITION_TARGET_LOCAL_NED on its command key) while
    the vehicle awaits the step's bearing: it stays GUIDED and armed, but its link is no longer
    the service's ready one (an operator's vehicle is never made ready), so the periodic tick's
    "no bearing ... after arrival: re-planning" is not reached live, where bearing_timeout would
    count from the arrival, nor after a restart, where the restored arrival's clock is the
    restart's: ticked past both, the vehicle still awaits the step's bearing, nothing is sent
    or re-planned, and the step's bearing delivered late completes the step in both."""
    timeout = 2.0
    live, arrived = _at_target(tmp_path, bearing_timeout=timeout)
    try:
        vs_live, arrived_wall = live.core.vehicles[1], live.now
        station = mavlink2.MAVLink(None, 255, 190)
        x, y = live.pos[1]
        goto = station.set_position_target_local_ned_encode(0, 1, 1, 1, 3580, x + 3.0, y, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        live.core.handover.other_station(1, mavlink2.MAVLink(None, 0, 0).parse_buffer(bytes(goto.pack(station)))[0])
        assert vs_live.control == "paused-by-operator" and vs_live.link == "configuring", vs_live.control_reason
        _heard(live, 1, GUIDED, True, seconds=1.5)   # its operator's, in GUIDED and armed
        again = _killed_copy(live, tmp_path)
        try:
            vs_again = again.core.vehicles[1]
            assert (vs_again.control, vs_again.phase) == ("paused-by-operator", "awaiting-bearing")
            restarted = again.now
            rigs = (live, again)
            sent = {id(r): len(r.out.sent) for r in rigs}
            for rig in rigs:
                _heard(rig, 1, GUIDED, True, seconds=2 * timeout)
            assert live.now - arrived_wall > again.now - restarted > timeout   # past both clocks' timeout
            for rig in rigs:
                vs = rig.core.vehicles[1]
                assert (vs.control, vs.link, vs.phase) == ("paused-by-operator", "configuring", "awaiting-bearing")
                assert vs.mode == GUIDED and vs.armed
                assert not [r for r in rig.core.rejections if "after arrival" in r.reason], list(rig.core.rejections)
                assert rig.out.sent[sent[id(rig)]:] == []
            payload = _bearing(live, arrived, vs_live.belief_at(arrived))
            steps = vs_live.steps
            for rig in rigs:
                rig.core.handle_bearing_payload(1, payload, rig.now)
                rig.core.tick(rig.now)
                assert rig.core.vehicles[1].steps == steps + 1 and rig.core.vehicles[1].phase == "idle"
            assert _last_bearing(again) == _last_bearing(live) and _last_bearing(live)["completes_step"]
            assert _shown(again) == _shown(live)
        finally:
            again.journal.close()
    finally:
        live.journal.close()
