"""What the service says about itself over Zenoh: the estimate's time is the journal's wall
of its update (live and after a restart), the diagnostics name the service and their time,
and its health read as text names why it is degraded. In process, on a clock the test
moves: a completed mission's vehicles are ``connected`` (not ``configuring``), its budgets
are no longer changed, a budget lowered to the steps done completes it at once, one
raised past them drives a vehicle done for want of steps again as a restart finds it, and
a mission command whose state the mission is already in is answered with a note, nothing
journaled."""

from __future__ import annotations

import time

import pytest
from conftest import open_zenoh_pair, query_json, wait_service_reachable, wait_until
from test_service import Mission

from robustloc.bridges import keys
from robustloc.bridges.messages import Diagnostics
from robustloc.service.api import health_gist, health_text
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.foxglove import health_line
from robustloc.service.journal import Journal


def test_the_estimate_time_is_its_updates_journal_wall_live_and_after_a_restart(tmp_path):
    m = Mission(tmp_path, steps=3)
    estimate = keys.estimate("robustloc")
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            assert wait_until(lambda: len(m.estimates) >= 3, 10)
            live = query_json(m.pair.b, estimate)
        m.stop_sims()
        with Journal(m.config.journal) as j:
            walls = [e.wall for e in j.events(("update",))]
        assert walls and live["time"] == walls[-1], (live["time"], walls[-1])
        # every estimate published carries the wall of an update, in order
        assert [e.time for e in m.estimates] == walls[-len(m.estimates):]
        # a restart on the journal restores the estimate with that time, not the restart's
        assert wait_until(lambda: time.time() > walls[-1] + 0.05, 5)
        with Service(m.config, session=m.pair.a):
            wait_service_reachable(m.pair.b)
            restored = query_json(m.pair.b, estimate)
        assert restored["step"] == live["step"] and restored["time"] == walls[-1], (restored["time"], walls[-1])
    finally:
        m.close()


def test_the_service_diagnostics_name_it_and_their_time(tmp_path):
    pair = open_zenoh_pair()
    got: list[Diagnostics] = []
    sub = pair.b.declare_subscriber(keys.diagnostics("robustloc"),
                                    lambda s: got.append(Diagnostics.from_bytes(s.payload.to_bytes())))
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"))
    try:
        with Service(config, session=pair.a):
            wait_service_reachable(pair.b)
            before = time.time()
            pair.b.put(keys.bearing("robustloc", 1), b"not json")
            assert wait_until(lambda: got, 20), "no diagnostics"
            cached = Diagnostics.from_bytes(next(iter(pair.b.get(keys.diagnostics("robustloc"), timeout=5)))
                                            .ok.payload.to_bytes())
        after = time.time()
    finally:
        sub.undeclare()
        pair.b.close()
        pair.a.close()
    for d in (got[0], cached):
        assert d.component == "service"
        assert before <= d.time <= after, (before, d.time, after)
        assert d.counters.get("rejected.bearing") == 1


def test_the_health_line_says_why_the_service_is_degraded(tmp_path):
    """Over Zenoh, as ``robustloc view`` polls it: a configured vehicle never heard."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"))
    try:
        with Service(config, session=pair.a):
            wait_service_reachable(pair.b)
            level, text = health_line(pair.b, "robustloc", timeout=5.0)
            health = query_json(pair.b, keys.service_queryable("robustloc", "health"))
    finally:
        pair.b.close()
        pair.a.close()
    assert health["reasons"] == ["vehicle 1: never heard (waiting for its heartbeat)"], health
    assert (level, text) == ("warning", "service degraded: vehicle 1: never heard (waiting for its heartbeat); "
                                        "mission idle"), text


def test_health_text_names_every_reason_and_the_operators_vehicles():
    h = {"status": "degraded", "mission": "running", "worker_alive": False, "vehicles_paused_by_operator": [2],
         "reasons": ["the worker is not alive (it has not looped for 3.2 s)", "vehicle 1: heartbeat lost",
                     "another service on prefix robustloc (zenoh id ab12): no command is sent until it goes"]}
    level, text = health_text(h)
    assert level == "warning"
    assert text == ("service degraded: the worker is not alive (it has not looped for 3.2 s); vehicle 1: heartbeat "
                    "lost; another service on prefix robustloc (zenoh id ab12): no command is sent until it goes; "
                    "mission running, vehicles [2] paused by their operator")
    assert health_text({"status": "ok", "mission": "completed", "reasons": []}) == \
        ("info", "service ok: mission completed")
    # a stall that goes on is one change, not one a poll; another reason is a change
    later = health_text({**h, "reasons": ["the worker is not alive (it has not looped for 5.2 s)", *h["reasons"][1:]]})
    assert health_gist(later[1]) == health_gist(text)
    assert health_gist(health_text({**h, "reasons": h["reasons"][:1]})[1]) != health_gist(text)


def test_the_gist_of_a_held_vehicles_refused_bearings_does_not_change_with_each_refusal():
    """A held vehicle's reason carries its refused bearings' count and last reason, which
    change with every bearing refused: the gist (what a log of changes compares) does not,
    but it does change when the refusals start or the vehicle is held for another reason."""
    def text(n: int, last: str, also: str = "") -> str:
        reason = "vehicle 1: no bearings: held after 2 moves without one" + (
            f" ({n} of its bearings refused since its last accepted one; the last: {last})" if n else "")
        return health_text({"status": "degraded", "reasons": [reason] + ([also] if also else []),
                            "mission": "running"})[1]

    a = text(3, "vehicle 1 goniometer seq 7: timestamp still 2.000 s ahead (> 1.2 s, its period): refused")
    b = text(9, "no HMAC on a bearing on vehicle 1's key: refused")
    assert health_gist(a) == health_gist(b) != health_gist(text(0, ""))
    assert health_gist(text(3, "x (y): z", also="vehicle 2: heartbeat lost")) != health_gist(a)
    assert "vehicle 2: heartbeat lost" in health_gist(text(3, "x (y): z", also="vehicle 2: heartbeat lost"))


def _mission_events(path) -> list[str]:
    with Journal(path) as j:
        return [e.payload["state"] for e in j.events(("mission",))]


def test_a_completed_missions_vehicles_are_connected_and_its_budgets_stay_as_it_completed(tmp_path):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2
    from test_faults_reboot import Rovers

    from robustloc.bridges.autopilot import GUIDED, HOLD

    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        assert rig.core.request("config", b'{"max_steps": 3}')["ok"]
        while rig.core.mission == "running":
            rig.step(1)
        vs = rig.core.vehicles[1]
        assert rig.core.mission_status()["reason"] == "step budget met: 3 steps per vehicle" and vs.steps == 3
        assert vs.link == "configuring"   # its own HOLD (on_complete) is on the way
        rig.heartbeat(1, HOLD, True)
        assert vs.link == "connected", vs.link
        def driving() -> list:   # what sets a vehicle up or moves it: all but the requests for its origin
            return [m for _v, m in rig.out.sent if getattr(m, "command", None) != mavlink2.MAV_CMD_REQUEST_MESSAGE]

        sent = len(driving())
        for _ in range(4):   # nothing sets it up again
            rig.now += 1.0
            rig.heartbeat(1, HOLD, True)
            rig.core.tick(rig.now)
        assert vs.link == "connected" and len(driving()) == sent
        assert rig.core.counters["command.request_origin"] >= 1   # a view still maps through its origin
        assert rig.core.state()["vehicles"][1]["link"] == "connected"
        rig.heartbeat(1, GUIDED, True)   # an operator's GUIDED: the link says what it hears
        assert vs.link == "ready"
        rig.heartbeat(1, HOLD, True)
        assert vs.link == "connected"
        events = rig.journal.count()
        refused = rig.core.counters["rejected.config"]
        for change in (b'{"max_steps": 10}', b'{"covariance_budget": 0.01}', b'{"max_steps": 10, "candidates": 90}'):
            reply = rig.core.request("config", change)
            assert reply["ok"] is False and "\n" not in reply["error"], reply
            assert reply["error"].startswith("cannot change ") and "the mission is completed (step budget met: " \
                "3 steps per vehicle)" in reply["error"] and "new --journal" in reply["error"], reply
        assert rig.core.counters["rejected.config"] == refused + 3
        assert rig.core.config.max_steps == 3 and rig.core.mission_status()["max_steps"] == 3
        assert rig.journal.count() == events   # nothing journaled
        assert rig.core.request("config", b'{"max_steps": 3, "candidates": 90}')["ok"]   # the same budget: not a change
        assert rig.core.request("config", b'{"candidates": 72}')["ok"]
        stop = rig.core.request("mission", b'{"command": "stop"}')
        assert stop["ok"] and stop["mission"]["state"] == "completed" and stop["mission"]["note"] == "already completed"
    finally:
        rig.journal.close()
    again = Rovers(tmp_path, vehicles=(1,), heard=False)   # restarted on the completed journal
    try:
        again.t_ms[1] = rig.t_ms[1] + 30_000
        again.heartbeat(1, HOLD, True)
        assert again.core.mission == "completed" and again.core.vehicles[1].link == "connected"
        assert again.core.mission_status()["max_steps"] == 3
    finally:
        again.journal.close()


def test_a_mission_command_whose_state_the_mission_is_in_changes_nothing_and_says_so(tmp_path):
    from test_faults_reboot import Rovers

    rig = Rovers(tmp_path, vehicles=(1,))
    path = rig.config.journal
    try:
        rig.step(1)
        ask = lambda c: rig.core.request("mission", ('{"command": "%s"}' % c).encode())   # noqa: E731
        first = ask("pause")
        assert first["ok"] and first["mission"]["state"] == "paused" and "note" not in first["mission"]
        events = rig.journal.count()
        again = ask("pause")
        assert again["ok"] and again["mission"] == {**first["mission"], "note": "already paused"}, again
        assert rig.journal.count() == events and rig.core.counters["rejected.mission"] == 0
        assert ask("resume")["mission"].get("note") is None
        assert ask("resume")["mission"]["note"] == "already running"
        assert ask("start")["mission"]["note"] == "already running"
        assert ask("stop")["mission"].get("note") is None
        stopped = rig.core.mission_status()
        again = ask("stop")
        assert again["mission"] == {**stopped, "note": "already stopped"}
        refused = ask("pause")   # nothing to pause: still refused, counted
        assert refused["ok"] is False and refused["error"] == "cannot pause a stopped mission"
        assert rig.core.counters["rejected.mission"] == 1
        assert ask("status")["mission"].get("note") is None
    finally:
        rig.journal.close()
    assert _mission_events(path) == ["running", "paused", "running", "stopped"]


def test_a_budget_lowered_to_the_steps_done_ends_each_vehicle_at_once_and_a_restart_keeps_it(tmp_path):
    """In a fleet, ``max_steps`` lowered to a vehicle's steps done makes it take no further
    step while the other goes on to the new budget, then the mission completes; lowered
    below the steps done of a paused mission it completes at once ("below"), and at them
    on a stopped one too ("at"), without a second mission event from a later bearing; a
    restart on the journal finds the same."""
    from test_faults_reboot import Rovers

    (tmp_path / "fleet").mkdir()
    rig = Rovers(tmp_path / "fleet", vehicles=(1, 2))
    try:
        for _ in range(4):
            rig.step(1)
        rig.step(2)
        core, v1, v2 = rig.core, rig.core.vehicles[1], rig.core.vehicles[2]
        assert (v1.steps, v2.steps) == (3, 0) and v1.phase == v2.phase == "moving"
        assert core.request("config", b'{"max_steps": 3}')["ok"]
        assert (v1.phase, v2.phase, core.mission) == ("done", "moving", "running")
        targets = rig.sent_to(1).count("SET_POSITION_TARGET_LOCAL_NED")
        for _ in range(3):
            rig.step(2)
            rig.step(1)   # arrives at its last target: its bearing is taken, no step, no target
        assert rig.sent_to(1).count("SET_POSITION_TARGET_LOCAL_NED") == targets and v1.steps == 3
        assert core.mission == "completed" and core.mission_reason == "step budget met: 3 steps per vehicle"
    finally:
        rig.journal.close()
    for command, state, budget, word in (("pause", "paused", 1, "below"), ("stop", "stopped", 2, "at")):
        path = tmp_path / state
        path.mkdir()
        rig = Rovers(path, vehicles=(1,))
        try:
            for _ in range(3):
                rig.step(1)
            core, vs = rig.core, rig.core.vehicles[1]
            assert core.request("mission", b'{"command": "%s"}' % command.encode())["ok"]
            assert core.mission == state and vs.steps == 2
            assert core.request("config", b'{"max_steps": %d}' % budget)["ok"]
            why = f"step budget lowered to {budget} steps per vehicle, {word} the steps done (vehicle 1: 2)"
            assert (core.mission, core.mission_reason, vs.phase) == ("completed", why, "done")
            rig.step(1)   # a bearing after the end: accepted, nothing more
            assert core.mission_reason == why
            refused = core.request("mission", b'{"command": "resume"}')
            assert refused["ok"] is False and why in refused["error"], refused
        finally:
            rig.journal.close()
        assert _mission_events(path / "j.db")[-2:] == [state, "completed"]
        again = Rovers(path, vehicles=(1,), heard=False)
        try:
            status = again.core.mission_status()
            assert (status["state"], status["reason"], status["max_steps"]) == ("completed", why, budget)
            assert again.core.vehicles[1].phase == "done"
        finally:
            again.journal.close()


def test_a_budget_lowered_while_a_steps_bearing_waits_for_its_update_counts_that_step_once(tmp_path):
    """The vehicle arrived and its bearing is staged (completing) when ``max_steps`` is
    lowered: that step is done, named in the reason, counted by the update, and the mission
    completes once (one ``completed`` event)."""
    import math

    from test_faults_reboot import Rovers

    from robustloc.bridges.messages import Bearing

    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        for _ in range(4):
            rig.step(1)
        core, vs = rig.core, rig.core.vehicles[1]
        rig.t_ms[1] += 100
        rig.now += 0.05
        rig.position(1)   # at its target
        core.tick(rig.now)
        x, y = rig.pos[1]
        core.handle_bearing_payload(1, Bearing(vehicle=1, time=rig.t_ms[1] / 1000, azimuth=math.atan2(1 - y, -x),
                                               frame="world", sigma=0.1).to_bytes(), rig.now)
        assert (vs.phase, vs.steps) == ("completing", 3)
        assert core.request("config", b'{"max_steps": 2}')["ok"]
        why = "step budget lowered to 2 steps per vehicle, below the steps done (vehicle 1: 4)"
        assert (core.mission, core.mission_reason) == ("completed", why)
        bearings = core.counters["bearing.accepted"]
        core.tick(rig.now)
        assert (vs.phase, vs.steps, core.mission_reason) == ("done", 4, why)
        assert core.counters["bearing.accepted"] == bearings + 1   # accepted, not lost
    finally:
        rig.journal.close()
    assert _mission_events(tmp_path / "j.db") == ["running", "completed"]


def test_a_resume_of_an_operators_vehicle_in_guided_sends_its_target_once_and_again_nothing(tmp_path):
    """Taken by a ground station that left it in GUIDED (a destination the service did not
    send): ``resume`` of the vehicle makes it ready again, and its target goes out once (it
    went twice: from its configuration, then again from the request); a second resume of it
    sends nothing and says ``already running``."""
    from test_faults_reboot import Rovers

    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        for _ in range(4):
            rig.step(1)
        core, vs = rig.core, rig.core.vehicles[1]
        rig.report(1)   # its own target first, then another's
        rig.t_ms[1] += 100
        rig.msg(1, rig.mav[1].position_target_local_ned_encode(rig.t_ms[1], 1, 3580, 5.0, 5.0, 0, 0, 0, 0, 0, 0, 0,
                                                               0, 0))
        assert (vs.control, vs.phase, vs.link) == ("paused-by-operator", "moving", "configuring")
        n = len(rig.sent_to(1))
        first = core.request("mission", b'{"command": "resume", "vehicle": 1}')
        assert first["ok"] and "note" not in first["mission"] and vs.link == "ready"
        assert rig.sent_to(1)[n:] == ["SET_POSITION_TARGET_LOCAL_NED"]
        again = core.request("mission", b'{"command": "resume", "vehicle": 1}')
        assert again["ok"] and again["mission"]["note"] == "already running"
        assert rig.sent_to(1)[n:] == ["SET_POSITION_TARGET_LOCAL_NED"]
    finally:
        rig.journal.close()


def _parts(core) -> dict:
    """What a restart must find as the live service left it: the mission, its budget and,
    per vehicle, its phase, steps, target and who drives it."""
    return {"mission": (core.mission, core.mission_reason, core.config.max_steps),
            **{v: (vs.phase, vs.steps, vs.target, vs.control) for v, vs in core.vehicles.items()}}


def _driving(rig, v: int) -> list:
    """What was sent to vehicle ``v`` that sets it up or moves it: all but the requests for its origin."""
    return [m for vv, m in rig.out.sent if vv == v and getattr(m, "command", None) != 512]   # MAV_CMD_REQUEST_MESSAGE


def _targets(rig, v: int) -> list[tuple[float, float]]:
    return [(float(m.x), float(m.y)) for vv, m in rig.out.sent
            if vv == v and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


def _fleet(tmp_path, max_steps: int = 0):
    """Vehicles 1 and 2 in process: vehicle 1 has done 3 steps (with ``max_steps`` 3 it has
    met it: done; with 0, no budget, it is on its fourth), vehicle 2 is on its first."""
    from test_faults_reboot import Rovers

    rig = Rovers(tmp_path, vehicles=(1, 2))
    assert rig.core.request("config", b'{"max_steps": %d}' % max_steps)["ok"]
    for _ in range(4):
        rig.step(1)
    rig.step(2)
    return rig


def _restarted(tmp_path, rig, live: dict, heard: bool = False):
    """The service restarted on ``rig``'s (closed) journal, the vehicles where ``rig`` left
    them and their clocks on; it must find the mission and vehicles as ``live`` (:func:`_parts`)."""
    from test_faults_reboot import Rovers

    again = Rovers(tmp_path, vehicles=tuple(rig.core.vehicles), heard=heard)
    again.pos, again.t_ms = dict(rig.pos), {v: t + 100 for v, t in rig.t_ms.items()}
    if _parts(again.core) != live:
        again.journal.close()
        assert _parts(again.core) == live
    return again


def test_a_budget_raised_after_it_was_lowered_drives_the_vehicle_on_to_its_unfinished_target_as_a_restart_does(
        tmp_path):
    """In a fleet, ``max_steps`` lowered below vehicle 1's steps done ends its part mid-move;
    raised to its steps done it stays done (nothing sent); raised above them it goes on to
    the target it was on (sent again), live as a restart on the journal finds it, then on to
    the new budget; the mission completes with it, and a completed mission's budget is no
    longer raised."""
    rig = _fleet(tmp_path)
    try:
        core, v1 = rig.core, rig.core.vehicles[1]
        assert (v1.steps, v1.phase) == (3, "moving")
        on = v1.target
        assert core.request("config", b'{"max_steps": 2}')["ok"] and (v1.phase, core.mission) == ("done", "running")
        sent = len(_driving(rig, 1))
        assert core.request("config", b'{"max_steps": 3}')["ok"]   # still at the steps done
        rig.now += 1.0
        core.tick(rig.now)
        assert v1.phase == "done" and len(_driving(rig, 1)) == sent
        assert core.request("config", b'{"max_steps": 5}')["ok"]
        assert (v1.phase, v1.steps, v1.target) == ("moving", 3, on) and _targets(rig, 1)[-1] == on
        assert _targets(rig, 1)[-2:] == [on, on]   # the same move, again
        assert core.counters["command.target_resent"] == 1
        live = _parts(core)
    finally:
        rig.journal.close()
    again = _restarted(tmp_path, rig, live, heard=True)
    try:
        again.pos[1] = on   # it went on to that target
        core, v1, v2 = again.core, again.core.vehicles[1], again.core.vehicles[2]
        for v in (1, 2):
            again.report(v)   # its destination is the service's: driven again
        while core.mission == "running":
            for v in (1, 2):
                if core.vehicles[v].phase == "moving":
                    again.step(v)
            assert v1.steps <= 5 and v2.steps <= 5, _parts(core)
        assert (v1.steps, v2.steps, v1.phase, v2.phase) == (5, 5, "done", "done")
        assert core.mission_reason == "step budget met: 5 steps per vehicle"
        refused = core.request("config", b'{"max_steps": 8}')
        assert refused["ok"] is False and "the mission is completed" in refused["error"], refused
        assert (core.mission, v1.phase, core.config.max_steps) == ("completed", "done", 5)
    finally:
        again.journal.close()


@pytest.mark.parametrize("command", ["running", "pause", "stop"])
def test_a_budget_raised_past_a_done_vehicles_steps_drives_it_again_when_the_mission_runs_live_and_restored(
        tmp_path, command):
    """In a fleet, vehicle 1 met ``max_steps`` (done) while vehicle 2 drives on; the budget
    raised (to 0, no budget, in a stopped mission) makes it idle again, as a restart on the
    journal finds it: planned and sent its next target at once while the mission runs;
    nothing is sent while it is paused or stopped, and its ``resume`` or ``start`` drives
    it on."""
    from robustloc.bridges.autopilot import GUIDED, HOLD

    rig = _fleet(tmp_path, max_steps=3)
    try:
        core, v1, v2 = rig.core, rig.core.vehicles[1], rig.core.vehicles[2]
        assert (v1.steps, v1.phase, v1.target, v2.phase, core.mission) == (3, "done", None, "moving", "running")
        if command != "running":
            assert core.request("mission", b'{"command": "%s"}' % command.encode())["ok"]
            if command == "stop":   # its on_complete HOLD shows
                for v in (1, 2):
                    rig.heartbeat(v, HOLD)
        before = len(_targets(rig, 1))
        raised = b'{"max_steps": 0}' if command == "stop" else b'{"max_steps": 6}'
        assert core.request("config", raised)["ok"]
        assert v1.phase == ("moving" if command == "running" else "idle"), v1.phase
        assert len(_targets(rig, 1)) == before + (command == "running")
        live = _parts(core)
    finally:
        rig.journal.close()
    again = _restarted(tmp_path, rig, live)
    try:
        core, v1 = again.core, again.core.vehicles[1]
        for v in (1, 2):
            again.heartbeat(v, HOLD if command == "stop" else GUIDED)
            again.position(v)
            again.report(v)   # its destination is the service's
        if command != "running":
            assert _targets(again, 1) == [] and v1.phase == "idle"
            assert core.request("mission", b'{"command": "%s"}' % (b"resume" if command == "pause" else b"start"))["ok"]
            again.now += 1.1
            core.tick(again.now)   # configured again (GUIDED) after the stop's HOLD
            for v in (1, 2):
                again.heartbeat(v)
            core.tick(again.now)
        assert v1.phase == "moving" and len(_targets(again, 1)) == 1, (v1.phase, _targets(again, 1))
        again.pos[1] = _targets(again, 1)[-1]
        for _ in range(4):
            again.step(1)
        assert (v1.steps, v1.phase) == ((7, "moving") if command == "stop" else (6, "done")), (v1.steps, v1.phase)
    finally:
        again.journal.close()


def test_a_budget_raised_leaves_an_operators_done_vehicle_the_operators_live_and_restored(tmp_path):
    """Vehicle 1 met ``max_steps`` and was then taken by its operator (MANUAL): the budget
    raised makes it idle again, but nothing is sent to it, live or after a restart, until
    its operator hands it back (``resume`` of the vehicle); then it drives on."""
    from robustloc.bridges.autopilot import MANUAL

    rig = _fleet(tmp_path, max_steps=3)
    try:
        core, v1 = rig.core, rig.core.vehicles[1]
        rig.heartbeat(1, MANUAL)
        assert (v1.phase, v1.control) == ("done", "paused-by-operator")
        sent = len(_driving(rig, 1))
        assert core.request("config", b'{"max_steps": 6}')["ok"]
        for _ in range(3):
            rig.now += 1.0
            rig.heartbeat(1, MANUAL)
            core.tick(rig.now)
        assert (v1.phase, v1.control) == ("idle", "paused-by-operator") and len(_driving(rig, 1)) == sent
        live = _parts(core)
    finally:
        rig.journal.close()
    again = _restarted(tmp_path, rig, live)
    try:
        core, v1 = again.core, again.core.vehicles[1]
        for _ in range(2):
            again.now += 1.0
            again.heartbeat(1, MANUAL)
            again.position(1)
            core.tick(again.now)
        assert _driving(again, 1) == [] and v1.control == "paused-by-operator"
        assert core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
        again.heartbeat(1)   # its operator put it back in GUIDED
        core.tick(again.now)
        assert (v1.phase, v1.control, len(_targets(again, 1))) == ("moving", "service", 1)
    finally:
        again.journal.close()


def test_a_budget_raised_while_the_lowered_budgets_last_bearing_waits_for_its_update_counts_it_once(tmp_path):
    """Vehicle 1's bearing is staged (completing) when ``max_steps`` is lowered below its
    steps, then raised past them before the update: that step is counted once, by the
    update, and the vehicle is planned once after it (not before it as well)."""
    import math

    from robustloc.bridges.messages import Bearing

    rig = _fleet(tmp_path)
    try:
        core, v1 = rig.core, rig.core.vehicles[1]
        rig.t_ms[1] += 100
        rig.position(1)   # at its target
        x, y = rig.pos[1]
        core.handle_bearing_payload(1, Bearing(vehicle=1, time=rig.t_ms[1] / 1000, azimuth=math.atan2(1 - y, -x),
                                               frame="world", sigma=0.1).to_bytes(), rig.now)
        assert (v1.phase, v1.steps) == ("completing", 3)
        assert core.request("config", b'{"max_steps": 2}')["ok"] and v1.phase == "done"
        targets = len(_targets(rig, 1))
        assert core.request("config", b'{"max_steps": 6}')["ok"]
        assert v1.phase == "completing" and len(_targets(rig, 1)) == targets
        core.tick(rig.now)
        assert (v1.phase, v1.steps, len(_targets(rig, 1))) == ("moving", 4, targets + 1)
    finally:
        rig.journal.close()
