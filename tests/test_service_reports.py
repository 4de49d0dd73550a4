"""What the service says about itself over Zenoh: the estimate's time is the journal's wall
of its update (live and after a restart), the diagnostics name the service and their time,
and its health read as text names why it is degraded. In process, on a clock the test
moves: a completed mission's vehicles are ``connected`` (not ``configuring``), its budgets
are no longer changed, and a mission command whose state the mission is already in is
answered with a note, nothing journaled."""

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
