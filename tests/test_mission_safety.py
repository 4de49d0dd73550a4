"""What the service does when it cannot do its job: a vehicle without bearings is held
after ``max_moves_without_bearing`` moves (never driven on for ever) and moves again when
a bearing of its own comes; its own HOLD at a stop is never taken for an operator's,
also when a resume comes before the heartbeat shows it (an operator's change in that
window still wins); health is degraded, and autostart waits, while a configured vehicle
has never been heard. The real thing (the service and the SITL rover over Zenoh on
tcp/127.0.0.1), and the heartbeat race in process on a clock the test moves."""

from __future__ import annotations

import math
import time

import pytest

from conftest import open_zenoh_pair, query_json, wait_until
from robustloc.bridges import keys
from robustloc.bridges.autopilot import GUIDED, HOLD, MANUAL, RTL
from robustloc.bridges.messages import Bearing
from robustloc.errors import ConfigError
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.vehicles import Control, Mission, Phase
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle
from test_faults_reboot import Rovers

PAPER = PRESETS["paper-2016"]
HEALTH = keys.service_queryable("robustloc", "health")
MISSION = keys.service_queryable("robustloc", "mission")


def _health(pair) -> dict:
    return query_json(pair.b, HEALTH)


# -- no bearings ---------------------------------------------------------------------------

def test_a_vehicle_without_bearings_is_held_after_a_bounded_number_of_moves_and_goes_on_when_they_come(tmp_path):
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=10, candidates=36, bearing_timeout=0.5,
                           max_moves_without_bearing=2, journal=str(tmp_path / "j.db"))
    # the goniometer is dead: no bearing at arming, none on arrival
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=4, lockstep=False, goniometer=False), session=pair.b)
    try:
        with Service(config, session=pair.a) as svc, sitl:
            vs, c = svc.core.vehicles[1], svc.core.counters
            assert wait_until(lambda: vs.phase == Phase.NO_BEARINGS, 30), svc.snapshot()["vehicles"]
            assert c["command.target"] == 2 and c["vehicle.held_no_bearings"] == 1 and vs.steps == 0
            assert wait_until(lambda: sitl.state().mode == HOLD, 10), sitl.state()   # held where it is
            assert sitl.state().armed
            health = wait_until(lambda: (h := _health(pair))["vehicles_without_bearings"] == [1] and h, 10)
            assert health["status"] == "degraded" and health["mission"] == "running"
            assert any(r.startswith("vehicle 1: no bearings") for r in health["reasons"]), health["reasons"]
            # its own HOLD: no operator took it
            assert vs.control == Control.SERVICE and health["vehicles_paused_by_operator"] == []
            assert any("vehicle 1: no bearings" in r.reason for r in svc.core.rejections)
            # held: several bearing timeouts pass without a target
            t0 = time.monotonic()
            while time.monotonic() - t0 < 4 * config.bearing_timeout:
                assert c["command.target"] == 2 and sitl.state().mode == HOLD
                time.sleep(0.05)
            # the sensor is back (a camera's bearing on the vehicle's key): it moves again, by itself
            x, y = sitl.state().true[:2]
            azimuth = math.atan2(PAPER.source[1] - y, PAPER.source[0] - x)
            pub = pair.b.declare_publisher(keys.bearing("robustloc", 1))
            pub.put(Bearing(vehicle=1, time=vs.telemetry_time, azimuth=azimuth, frame="world", sigma=0.1,
                            sensor="camera", seq=1).to_bytes())
            assert wait_until(lambda: c["vehicle.bearings_back"] == 1, 10), c
            assert wait_until(lambda: sitl.state().mode == GUIDED and c["command.target"] >= 3, 10), sitl.state()
            assert wait_until(lambda: _health(pair)["vehicles_without_bearings"] == [], 10)
            # that one bearing buys one move and two more without one: then held again
            assert wait_until(lambda: c["vehicle.held_no_bearings"] == 2, 30), svc.snapshot()["vehicles"]
            assert c["command.target"] == 5 and vs.control == Control.SERVICE
            assert svc.core.mission == Mission.RUNNING
            pub.undeclare()
    finally:
        pair.b.close()
        pair.a.close()


def test_a_vehicle_held_because_its_bearings_are_refused_says_why_on_health(tmp_path):
    """Its bearings come but are refused (unsigned, where the service wants them signed):
    health names the refusals, not only "no bearings", so that an operator looks at the key
    and not at a dead sensor; the reason goes once a bearing is accepted."""
    from robustloc.bridges.signing import generate_key_file

    template = str(tmp_path / "bearing-{vehicle}.key")
    generate_key_file(template.replace("{vehicle}", "1"))
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=10, candidates=36, bearing_timeout=0.5,
                           max_moves_without_bearing=2, journal=str(tmp_path / "j.db"), bearing_key=template)
    # the SITL's goniometer works but does not sign
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=4, lockstep=False), session=pair.b)
    try:
        with Service(config, session=pair.a) as svc, sitl:
            vs = svc.core.vehicles[1]
            assert wait_until(lambda: vs.phase == Phase.NO_BEARINGS, 30), svc.snapshot()["vehicles"]
            health = wait_until(lambda: (h := _health(pair))["vehicles_without_bearings"] == [1] and h, 10)
            why = next(r for r in health["reasons"] if r.startswith("vehicle 1: no bearings"))
            assert "bearings refused since its last accepted one" in why and "no HMAC" in why, why
            refused = health["bearings_refused"]["1"]
            assert refused["since_accepted"] >= 1 and "no HMAC" in refused["last"], refused
            assert refused["since_accepted"] <= svc.core.counters["bearing.unsigned"]
    finally:
        pair.b.close()
        pair.a.close()


def test_a_resume_gives_a_held_vehicle_its_moves_again_and_a_restore_counts_the_same(tmp_path):
    """In process: held after 1 blind move; a mission resume (journaled) gives it one more;
    a service restarted on the journal counts the same moves and holds it where the live
    one did."""
    rig = Rovers(tmp_path, vehicles=(1,), max_moves_without_bearing=1, bearing_timeout=0.5)
    try:
        rig.step(1)   # a bearing, and the plan after it
        core, vs = rig.core, rig.core.vehicles[1]

        def arrive_without_bearing() -> None:
            rig.pos[1] = (float(vs.target[0]), float(vs.target[1]))
            rig.t_ms[1] += 100
            rig.position(1)
            rig.now += 0.6
            core.tick(rig.now)

        arrive_without_bearing()   # re-planned: one move without a bearing
        assert vs.phase == Phase.MOVING and vs.blind_moves == 1
        arrive_without_bearing()   # a second would be one too many
        assert vs.phase == Phase.NO_BEARINGS and core.counters["vehicle.held_no_bearings"] == 1
        assert rig.sent_to(1)[-1] == "COMMAND_LONG" and rig.out.sent[-1][1].param2 == HOLD
        rig.heartbeat(1, mode=HOLD)   # its own HOLD shows: no operator
        assert vs.control == Control.SERVICE
        resumed = core.mission_command("resume")   # of the running mission: not "already running"
        assert resumed["state"] == "running" and "note" not in resumed, resumed
        assert vs.phase == Phase.IDLE and vs.blind_moves == 0
        assert core.mission_command("resume")["note"] == "already running"   # nothing held now
        rig.now += 1.1
        core.tick(rig.now)   # configured again
        assert rig.out.sent[-1][1].get_type() == "COMMAND_LONG" and rig.out.sent[-1][1].param2 == GUIDED
        rig.heartbeat(1)
        core.tick(rig.now)
        assert vs.phase == Phase.MOVING and vs.blind_moves == 1   # the one more move
        arrive_without_bearing()
        assert vs.phase == Phase.NO_BEARINGS and core.counters["vehicle.held_no_bearings"] == 2
        targets = rig.sent_to(1).count("SET_POSITION_TARGET_LOCAL_NED")
        assert targets == 3
    finally:
        rig.journal.close()
    again = Rovers(tmp_path, vehicles=(1,), heard=False, max_moves_without_bearing=1, bearing_timeout=0.5)
    try:
        vs = again.core.vehicles[1]
        assert vs.blind_moves == 1 and vs.starved(1)   # the journal's plans and bearings, counted again
        again.heartbeat(1, mode=HOLD)   # in the service's own (second) HOLD, as the journal left it
        again.pos[1], again.t_ms[1] = rig.pos[1], rig.t_ms[1] + 100   # where the live one left it
        again.position(1)
        again.now += 1.0
        again.core.tick(again.now)   # configured again (GUIDED asked), then held at once: no target
        assert again.core.counters["command.set_mode"] >= 1 and vs.control == Control.SERVICE
        again.heartbeat(1)
        for _ in range(3):
            again.now += 0.5
            again.core.tick(again.now)
        assert vs.phase == Phase.NO_BEARINGS and vs.control == Control.SERVICE
        assert again.core.counters["command.target"] == 0
        modes = [m.param2 for _v, m in again.out.sent if m.get_type() == "COMMAND_LONG" and m.command == 176]
        assert modes[-1] == HOLD and GUIDED in modes, modes   # (176: MAV_CMD_DO_SET_MODE)
    finally:
        again.journal.close()
    # the same journal, the vehicle found GUIDED again: its own HOLD was lost on the way, or a
    # ground station put it back in GUIDED ("guided", "fly to here"); a human may have it
    again = Rovers(tmp_path, vehicles=(1,), max_moves_without_bearing=1, bearing_timeout=0.5)
    try:
        vs = again.core.vehicles[1]
        again.position(1)
        again.now += 1.0
        again.core.tick(again.now)
        assert vs.control == Control.OPERATOR and again.out.sent == [], vs.control_reason
    finally:
        again.journal.close()


@pytest.mark.parametrize("bad", [-1, 2**31, 1.5, True])
def test_max_moves_without_bearing_is_validated(tmp_path, bad):
    with pytest.raises(ConfigError, match="max_moves_without_bearing") as err:
        ServiceConfig(journal=str(tmp_path / "j.db"), max_moves_without_bearing=bad)
    assert "\n" not in str(err.value)


# -- the service's own HOLD ------------------------------------------------------------------

def _stopped_and_resumed(rig):
    """Three steps of vehicle 1, then a stop and at once a resume (no heartbeat between):
    (core, vehicle 1's state)."""
    for _ in range(3):
        rig.step(1)
    rig.core.mission_command("stop")
    rig.core.mission_command("resume")
    return rig.core, rig.core.vehicles[1]


@pytest.mark.parametrize("on_complete, shows", [("hold", {"mode": HOLD}), ("rtl", {"mode": RTL}),
                                                ("disarm", {"armed": False})])
def test_its_own_change_still_in_flight_at_a_resume_is_not_an_operator(tmp_path, on_complete, shows):
    """stop, then resume before any heartbeat shows the stop's command: the last heartbeat
    (GUIDED, armed) predates it, so the vehicle is not ready yet; the heartbeat that then
    shows it is the service's own; GUIDED (and arming) follow, the mission goes on."""
    rig = Rovers(tmp_path, vehicles=(1,), on_complete=on_complete)
    try:
        core, vs = _stopped_and_resumed(rig)
        rig.now += 0.05
        core.tick(rig.now)
        sent = len(rig.out.sent)
        rig.heartbeat(1, **{"mode": GUIDED, "armed": True, **shows})
        assert vs.control == Control.SERVICE and core.counters["vehicle.paused_by_operator"] == 0
        for _ in range(3):   # configured again: GUIDED and armed
            rig.now += 1.1
            core.tick(rig.now)
            if rig.out.sent[sent:]:
                rig.heartbeat(1)
        assert any(m.get_type() == "COMMAND_LONG" for _v, m in rig.out.sent[sent:])
        steps = vs.steps
        for _ in range(2):
            rig.step(1)
        assert vs.steps == steps + 2 and vs.control == Control.SERVICE
    finally:
        rig.journal.close()


@pytest.mark.parametrize("operator", [{"mode": MANUAL}, {"mode": HOLD, "armed": False}])
def test_an_operators_change_in_the_same_window_still_wins(tmp_path, operator):
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        core, vs = _stopped_and_resumed(rig)
        rig.heartbeat(1, **{"mode": GUIDED, "armed": True, **operator})   # not what the service commanded
        assert vs.control == Control.OPERATOR and core.counters["vehicle.paused_by_operator"] == 1
        sent = len(rig.out.sent)
        for _ in range(5):
            rig.now += 1.1
            core.tick(rig.now)
            rig.heartbeat(1, **{"mode": GUIDED, "armed": True, **operator})
        assert rig.out.sent[sent:] == []   # nothing sent to the operator's vehicle
    finally:
        rig.journal.close()


def test_stop_then_resume_at_once_over_zenoh_never_pauses_the_vehicle_as_an_operator(tmp_path):
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=0, candidates=36, journal=str(tmp_path / "j.db"))
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=5, lockstep=False), session=pair.b)
    try:
        with Service(config, session=pair.a) as svc, sitl:
            vs = svc.core.vehicles[1]
            assert wait_until(lambda: vs.steps >= 3, 30), "the mission did not start"
            for held_first in (False, True, False, True):
                assert query_json(pair.b, MISSION, {"command": "stop"})["ok"]
                if held_first:   # the rover took the HOLD (the service may not have seen it yet)
                    assert wait_until(lambda: sitl.state().mode == HOLD, 10)
                assert query_json(pair.b, MISSION, {"command": "resume"})["ok"]
                steps = vs.steps
                assert wait_until(lambda: vs.steps >= steps + 2 or vs.control != Control.SERVICE, 30)
                assert vs.control == Control.SERVICE, vs.control_reason
                assert sitl.state().mode == GUIDED
            status = query_json(pair.b, MISSION, {"command": "status"})["mission"]
            assert status["paused_by_operator"] == {} and status["state"] == "running"
            assert svc.core.counters["vehicle.paused_by_operator"] == 0
    finally:
        pair.b.close()
        pair.a.close()


# -- a vehicle never heard -------------------------------------------------------------------

def test_health_is_degraded_and_autostart_waits_while_a_configured_vehicle_was_never_heard(tmp_path):
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1, 2), max_steps=0, candidates=36, journal=str(tmp_path / "j.db"))
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=6, lockstep=False), session=pair.b)
    try:
        with Service(config, session=pair.a) as svc:
            health = _health(pair)
            assert health["status"] == "degraded" and health["vehicles_waiting"] == [1, 2]
            assert health["mission"] == "idle" and sorted(health["reasons"]) == [
                "vehicle 1: never heard (waiting for its heartbeat)", "vehicle 2: never heard (waiting for its heartbeat)"]
            mission = query_json(pair.b, MISSION, {"command": "status"})["mission"]
            assert mission["state"] == "idle" and mission["reason"].startswith("autostart: waiting")
            assert svc.core.journal.appended == 1   # the start config only: no mission event yet
            with sitl:   # vehicle 1 comes; vehicle 2 never does
                assert wait_until(lambda: svc.core.vehicles[1].steps >= 2, 30)
                mission = query_json(pair.b, MISSION, {"command": "status"})["mission"]
                assert mission["state"] == "running" and mission["reason"] == "autostart: vehicle 1 heard"
                health = _health(pair)
                assert health["status"] == "degraded" and health["vehicles_waiting"] == [2]
                assert health["reasons"] == ["vehicle 2: never heard (waiting for its heartbeat)"]
    finally:
        pair.b.close()
        pair.a.close()


def test_its_own_hold_shown_only_after_a_backlog_is_still_its_own(tmp_path):
    """stop, resume; the service then falls behind on its input for longer than
    ``heartbeat_timeout`` (a burst holding the vehicle's heartbeats upstream): the time
    behind does not count against the HOLD it expects (as for every other silence), so the
    heartbeat that finally shows it is the service's own, not an operator's. Counted on
    the wall clock, the expectation had expired and the vehicle was handed to an
    "operator"."""
    rig = Rovers(tmp_path, vehicles=(1,))
    core = rig.core
    caught_up = [-math.inf]
    core.behind_until = lambda: caught_up[0]
    try:
        _core, vs = _stopped_and_resumed(rig)
        sent_at = rig.now
        caught_up[0] = math.inf                      # behind from here
        for _ in range(int(2 * core.config.heartbeat_timeout / 0.5)):
            rig.now += 0.5
            core.tick(rig.now)
        caught_up[0] = rig.now                       # caught up: the held heartbeat arrives now
        assert rig.now - sent_at > core.config.heartbeat_timeout
        core.tick(rig.now)
        rig.heartbeat(1, mode=HOLD, armed=True)      # the stop's HOLD, shown at last
        assert vs.control == Control.SERVICE and core.counters["vehicle.paused_by_operator"] == 0
        assert core.counters["vehicle.own_change_unseen"] == 0
    finally:
        rig.journal.close()
