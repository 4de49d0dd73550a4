"""What the service says about itself over Zenoh: the estimate's time is the journal's wall
of its update (live and after a restart), the diagnostics name the service and their time,
and its health read as text names why it is degraded. In process, on a clock the test
moves: a completed mission's vehicles are ``connected`` (not ``configuring``), its budgets
are no longer changed, a budget lowered to the steps done completes it at once, and a
mission command whose state the mission is already in is answered with a note, nothing
journaled."""

from __future__ import annotations

import time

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
