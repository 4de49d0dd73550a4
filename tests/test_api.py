"""The Zenoh API as any client sees it, over real sessions: each reply under its
queryable's own key, estimate and plan by get and to a late subscriber, ``serve``
under ``$ZENOH_CONFIG`` saying what it waits for, ``sim`` saying where it listens; a
repeated ``start``/``resume`` sends the rover nothing, a lowered step budget ends at once,
a raised one drives a rover that was done on."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh
import zenoh.ext
from conftest import free_port, query_json, wait_service_reachable, wait_until, zenoh_config
from test_service import Mission
from test_sim_mavproxy import Lines

from robustloc.bridges import keys
from robustloc.bridges.messages import Estimate, Plan
from robustloc.service.cli import WAIT_REPORT, OperatorLines
from robustloc.service.daemon import Service
from robustloc.service.vehicles import Mission as MissionState

SERVICE_KEYS = sorted(keys.service_queryable("robustloc", n) for n in keys.SERVICE_QUERYABLES)


def replies(session: zenoh.Session, selector: str) -> dict[str, bytes]:
    return {str(r.ok.key_expr): r.ok.payload.to_bytes() for r in session.get(selector, timeout=5.0) if r.ok}


def test_get_returns_each_queryable_under_its_own_key_and_the_latest_estimate_and_plan(tmp_path):
    m = Mission(tmp_path, steps=4)
    client = m.pair.b
    try:
        with Service(m.config, session=m.pair.a) as svc:
            # before any step: the service keys answer, estimate and plan do not (nothing yet);
            # once the client's session has learnt of the queryables (a get before that has no reply)
            wait_service_reachable(client, names=keys.SERVICE_QUERYABLES)
            before = replies(client, "robustloc/**")
            assert sorted(before) == SERVICE_KEYS
            assert replies(client, keys.estimate("robustloc")) == {}
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            assert wait_until(lambda: len(m.estimates) >= 4 and len(m.plans) >= 4, 5)
            service = replies(client, "robustloc/service/**")
            everything = replies(client, "robustloc/**")
            estimate = replies(client, keys.estimate("robustloc"))
            plan = replies(client, keys.plan("robustloc") + "?vehicle=1")
            other_vehicle = replies(client, keys.plan("robustloc") + "?vehicle=2")
            # a late subscriber: an AdvancedSubscriber with history gets the latest at once
            late: list[bytes] = []
            got = threading.Event()
            sub = zenoh.ext.declare_advanced_subscriber(
                client, keys.estimate("robustloc"), lambda s: (late.append(s.payload.to_bytes()), got.set()),
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
            assert got.wait(10), "a late advanced subscriber got no estimate"
            sub.undeclare()
            # a completed mission stays completed: a stop changes nothing, a resume is refused,
            # and so is a new step budget; the rover, in the service's HOLD, is connected
            ask = keys.service_queryable("robustloc", "mission")
            after = {c: [json.loads(r.ok.payload.to_bytes()) for r in
                         client.get(ask, payload=json.dumps({"command": c}).encode(), timeout=5.0) if r.ok]
                     for c in ("stop", "resume")}
            budget = [json.loads(r.ok.payload.to_bytes()) for r in client.get(
                keys.service_queryable("robustloc", "config"), payload=b'{"max_steps": 40}', timeout=5.0) if r.ok]

            def link() -> str:
                state = replies(client, keys.service_queryable("robustloc", "state"))
                return json.loads(next(iter(state.values())))["vehicles"]["1"]["link"] if state else ""

            assert wait_until(lambda: link() == "connected", 10), link()
        m.stop_sims()
    finally:
        m.close()
    assert sorted(service) == SERVICE_KEYS
    assert json.loads(service[keys.service_queryable("robustloc", "health")])["status"] in ("ok", "degraded")
    def strict(name):   # Infinity and NaN are not JSON: a strict client refuses the whole reply
        raise ValueError(f"not JSON: {name}")

    state = json.loads(service[keys.service_queryable("robustloc", "state")], parse_constant=strict)
    assert state["mission"]["state"] == "completed"
    assert "criterion" in json.loads(service[keys.service_queryable("robustloc", "config")])
    assert json.loads(service[keys.service_queryable("robustloc", "mission")])["mission"]["state"] == "completed"
    assert set(SERVICE_KEYS) | {keys.estimate("robustloc"), keys.plan("robustloc")} <= set(everything)
    # the get returns the very last estimate and plan that were published
    assert Estimate.from_bytes(estimate[keys.estimate("robustloc")]) == m.estimates[-1]
    assert Plan.from_bytes(plan[keys.plan("robustloc")]) == m.plans[-1]
    assert other_vehicle == {}
    assert Estimate.from_bytes(late[0]) == m.estimates[-1]
    assert after["stop"][0]["ok"] and after["stop"][0]["mission"]["state"] == "completed", after
    assert after["stop"][0]["mission"]["note"] == "already completed", after
    assert budget[0]["ok"] is False and "the mission is completed" in budget[0]["error"], budget
    assert state["mission"]["max_steps"] == 4
    assert not after["resume"][0]["ok"] and "already completed" in after["resume"][0]["error"], after


def test_serve_says_a_completed_mission_and_its_lost_vehicle_once(tmp_path):
    """serve and the SITL over Zenoh: the mission's end is one line on stdout; the SITL
    switched off after it, the vehicle's loss is one line on stderr, not one every
    WAIT_REPORT s for as long as the service runs (nothing is driven any more)."""
    port = free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    serve = subprocess.Popen([sys.executable, "-m", "robustloc", "serve", "--journal", str(tmp_path / "j.db"),
                              "--vehicle", "1", "--max-steps", "2", "--zenoh-listen", f"tcp/127.0.0.1:{port}"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    sim = None
    try:
        out, err = Lines(serve.stdout), Lines(serve.stderr)
        assert out.wait_for("robustloc serve: prefix robustloc", 60), (out.lines, err.lines)
        sim = subprocess.Popen([sys.executable, "-m", "robustloc", "sim", "--vehicle", "1", "--seed", "1",
                                "--zenoh-connect", f"tcp/127.0.0.1:{port}"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        assert out.wait_for("robustloc serve: mission completed (step budget met", 120), (out.lines, err.lines)
        assert any("on_complete hold to each vehicle it drives" in line for line in out.lines), out.lines
        sim.terminate()
        assert sim.wait(timeout=30) is not None
        assert err.wait_for("vehicle 1 lost: its last heartbeat", 30), err.lines
        with zenoh.open(zenoh_config(connect=(f"tcp/127.0.0.1:{port}",))) as client:
            def silent_for() -> float:
                age = query_json(client, "robustloc/service/state")["vehicles"]["1"]["heartbeat_age"]
                return age if age is not None else 0.0
            # three report intervals past the loss (the service's own clock): the line once
            assert wait_until(lambda: silent_for() >= 3 * WAIT_REPORT + 3.0, 60), silent_for()
        # (a "waiting" line before the sim's first heartbeat, on a machine slow to start it, is not the loss's)
        waiting = [line for line in err.lines if "waiting for the heartbeat of vehicle 1" in line and "lost" in line]
        assert len(waiting) == 1, err.lines
        assert out.lines.count(next(x for x in out.lines if "mission completed" in x)) == 1, out.lines
        serve.send_signal(signal.SIGTERM)
        assert serve.wait(timeout=30) == 0, err.lines
    finally:
        for p in (sim, serve):
            if p is not None and p.poll() is None:
                p.kill()


def test_operator_lines_repeat_the_waiting_line_only_while_the_mission_may_drive():
    lines = OperatorLines(MissionState.IDLE)
    template = ("waiting for the heartbeat of vehicle 1 on k (vehicle 1 lost: its last heartbeat {} s ago; ...); "
                "zenoh peer; connected to {} peer(s), 0 router(s)")

    def lost(age: int, peers: int = 0) -> str:
        return template.format(age, peers)

    # before and during a mission: every report is said
    assert [lines.waiting(lost(n), MissionState.RUNNING) for n in (4, 9)] == [lost(4), lost(9)]
    assert lines.mission_ended(MissionState.RUNNING, "autostart", "hold") is None
    ended = lines.mission_ended(MissionState.COMPLETED, "step budget met: 2 steps per vehicle", "hold")
    assert ended == ("robustloc serve: mission completed (step budget met: 2 steps per vehicle): on_complete hold "
                     "to each vehicle it drives and reaches; no vehicle is commanded any more, a lost one is said once")
    assert lines.mission_ended(MissionState.COMPLETED, "step budget met: 2 steps per vehicle", "hold") is None
    # ended: said once per change, its growing age and a client's connecting aside
    assert lines.waiting(lost(14), MissionState.COMPLETED) == lost(14)
    assert lines.waiting(lost(19), MissionState.COMPLETED) is None
    assert lines.waiting(lost(24, peers=1), MissionState.COMPLETED) is None
    assert lines.waiting(None, MissionState.COMPLETED) is None          # heard again: nothing to say
    assert lines.waiting(lost(3), MissionState.COMPLETED) == lost(3)   # lost again: said
    other = lost(8).replace("vehicle 1 on k", "vehicles 1, 2 on k, k2")
    assert lines.waiting(other, MissionState.COMPLETED) == other
    # a mission started again: every report again
    assert [lines.waiting(lost(n), MissionState.RUNNING) for n in (4, 9)] == [lost(4), lost(9)]
    # a journal's completed mission (said at start by override_warnings) is not said again
    assert OperatorLines(MissionState.COMPLETED).mission_ended(MissionState.COMPLETED, "r", "hold") is None
    stopped = OperatorLines(MissionState.PAUSED).mission_ended(MissionState.STOPPED, "request", "none")
    assert stopped == ("robustloc serve: mission stopped (request): its vehicles are left as they are "
                       "(on_complete none); no vehicle is commanded any more, a lost one is said once")


def test_serve_honours_zenoh_config_and_says_what_it_waits_for(tmp_path):
    port = free_port()
    conf = tmp_path / "zenoh.json5"
    conf.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                "scouting": {"multicast": {"enabled": False}}}))
    env = dict(os.environ, PYTHONUNBUFFERED="1", ZENOH_CONFIG=str(conf))
    proc = subprocess.Popen([sys.executable, "-m", "robustloc", "serve", "--journal", str(tmp_path / "j.db"),
                             "--vehicle", "7"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        out, err = Lines(proc.stdout), Lines(proc.stderr)
        assert out.wait_for(f"tcp/127.0.0.1:{port}", 60), (out.lines, err.lines)
        # at the default log level, every few seconds: which vehicle, on which key, where
        assert err.wait_for("waiting for the heartbeat of vehicle 7 on robustloc/7/mavlink/out", 30), err.lines
        waiting = next(line for line in err.lines if "waiting for the heartbeat" in line)
        assert f"tcp/127.0.0.1:{port}" in waiting and str(conf) in waiting
        # the endpoint came from $ZENOH_CONFIG alone: a client reaches the service there
        with zenoh.open(zenoh_config(connect=(f"tcp/127.0.0.1:{port}",))) as client:
            got = wait_until(lambda: replies(client, "robustloc/service/**"), 20)
            assert sorted(got) == SERVICE_KEYS
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_sim_says_where_it_listens_and_warns_when_nothing_can_reach_it():
    port = free_port()
    cmd = [sys.executable, "-m", "robustloc", "sim", "--duration", "0.5"]
    listening = subprocess.run(cmd + ["--zenoh-listen", f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, check=False,
                               timeout=120)
    alone = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    assert listening.returncode == 0, listening.stderr
    assert f"listen ['tcp/127.0.0.1:{port}']" in listening.stdout
    assert "nothing outside this process can reach it" not in listening.stdout
    assert "nothing outside this process can reach it" in alone.stdout


def test_a_payload_without_a_command_and_a_payload_to_a_read_are_refused_and_change_nothing(tmp_path):
    """``service/mission`` with ``{}`` or ``{"command": ""}`` names no command: refused, not
    answered as a status; ``service/health`` and ``service/state`` are reads, so a get with
    a payload (a write) is refused there too; without a payload each is answered."""
    from conftest import open_zenoh_pair, query_json

    from robustloc.service.config import ServiceConfig

    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    try:
        with Service(config, session=pair.a) as svc:
            events, c = svc.core.journal.appended, svc.core.counters
            mission = keys.service_queryable("robustloc", "mission")
            # the client's session learns of the new queryables asynchronously: a get before that
            # has no reply (a read of each, answered, shows it has)
            wait_service_reachable(pair.b, names=("mission", "health", "state"))
            for body in ({}, {"command": ""}, {"vehicle": 1}):
                reply = query_json(pair.b, mission, body)
                assert reply["ok"] is False and "mission request must be" in reply["error"], (body, reply)
            assert query_json(pair.b, mission, {"command": "status"})["mission"]["state"] == "idle"
            replies = list(pair.b.get(mission, timeout=5.0))   # no payload: the status, a read
            assert json.loads(replies[0].ok.payload.to_bytes())["mission"]["state"] == "idle"
            for name in ("health", "state"):
                key = keys.service_queryable("robustloc", name)
                reply = query_json(pair.b, key, {"command": "stop"})
                assert reply == {"ok": False, "error": f"service/{name} is read-only: a get with a payload is a "
                                                       "write; send it without one"}, reply
                assert "ok" not in query_json(pair.b, key)
            assert wait_until(lambda: (c["rejected.mission"], c["rejected.health"], c["rejected.state"]) == (3, 1, 1), 5)
            assert svc.core.mission == "idle" and svc.core.journal.appended == events
    finally:
        pair.b.close()
        pair.a.close()


def test_a_config_write_of_the_values_the_keys_have_is_answered_unchanged_and_not_journaled(tmp_path):
    """A ``service/config`` change that gives each key the value it has (the default, a
    criterion's other spelling, a value set before, -0.0 for 0.0) is answered ``"changed":
    false``: no journal row (the real SQLite file), counted ``config.unchanged``, not
    ``config.changes``; one key new among them is a change, journaled once."""
    from conftest import journal_event_count, open_zenoh_pair

    from robustloc.service.config import ServiceConfig

    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    key = keys.service_queryable("robustloc", "config")
    try:
        with Service(config, session=pair.a) as svc:
            c = svc.core.counters
            wait_service_reachable(pair.b, names=("config",))
            rows = journal_event_count(config.journal, "config")
            assert rows >= 1   # the start's
            for same in ({"candidates": config.candidates}, {"criterion": "posterior-o1"},
                         {"covariance_budget": -0.0, "guard": config.guard}):
                reply = query_json(pair.b, key, same)
                assert reply == {"ok": True, "config": config.runtime_dict(), "changed": False}, (same, reply)
            assert journal_event_count(config.journal, "config") == rows
            assert (c["config.unchanged"], c["config.changes"]) == (3, 0)
            changed = query_json(pair.b, key, {"candidates": 90, "guard": config.guard})
            assert changed["ok"] and changed["changed"] is True and changed["config"]["candidates"] == 90, changed
            assert journal_event_count(config.journal, "config") == rows + 1
            again = query_json(pair.b, key, {"candidates": 90})
            assert again["changed"] is False and again["config"] == changed["config"], again
            assert journal_event_count(config.journal, "config") == rows + 1
            assert (c["config.unchanged"], c["config.changes"]) == (4, 1)
            assert svc.core.config.candidates == 90
    finally:
        pair.b.close()
        pair.a.close()


def test_state_says_null_for_a_covariance_not_yet_known(tmp_path):
    """Before the source enters, the estimator's covariance is unknown (infinite) until its
    range is bounded: ``service/state`` says null, as ``estimate`` does, not ``Infinity``
    (which no strict JSON parser reads). A far source seen along a straight track."""
    import math

    from test_policy import Outputs, _mav, _wire

    from robustloc.bridges.messages import Bearing
    from robustloc.service.config import ServiceConfig
    from robustloc.service.core import ServiceCore
    from robustloc.service.journal import Journal

    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, Outputs(), clock=lambda: 10.0)
        mav = _mav(1)
        for k in range(40):
            t, x = 1.0 + 0.5 * k, 0.5 * k
            core.handle_mavlink(1, _wire(mav, mav.local_position_ned_encode(int(1000 * t), x, 0.0, 0, 0, 0, 0)),
                                10.0 + k)
            core.handle_bearing_payload(1, Bearing(vehicle=1, time=t, azimuth=math.atan2(100.0, 100.0 - x),
                                                   frame="world", sigma=0.5, seq=k + 1).to_bytes(), 10.0 + k)
            core.flush(10.0 + k)
        assert not core.snapshot.observable and core.snapshot.source is not None
        assert not np.all(np.isfinite(core.snapshot.source_cov))   # the case under test
        text = json.dumps(core.state())

    def strict(name):
        raise ValueError(f"not JSON: {name}")

    estimate = json.loads(text, parse_constant=strict)["estimate"]
    assert estimate["source_cov"] is None and estimate["source"] is not None


def test_a_get_with_a_payload_on_what_the_service_publishes_is_refused_and_a_plan_selector_spells_its_vehicle(
        tmp_path):
    """``estimate``, ``plan`` and ``diagnostics`` are reads, as ``state`` and ``health``: a
    get with a payload (a write) gets one error reply, counted ``rejected.<name>``, and is
    not answered as a read; nothing changes. ``plan?vehicle=N`` takes N as the vehicle's
    keys spell it (``01``, `` 1`` and a vehicle named twice are refused, counted
    ``rejected.get``), and answers the one vehicle's plan."""
    m = Mission(tmp_path, steps=2, vehicles=(1, 2))
    client = m.pair.b
    plan = keys.plan("robustloc")
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            c = svc.core.counters
            # a bearing key no vehicle has: refused, so diagnostics has a latest sample too
            client.put("robustloc/01/bearing", b"{}")
            assert wait_until(lambda: c["rejected.bearing"] == 1, 10)
            assert wait_until(lambda: replies(client, keys.diagnostics("robustloc")), 10)
            events, mission = svc.core.journal.appended, svc.core.mission
            for topic, key in (("estimate", keys.estimate("robustloc")), ("plan", plan),
                               ("diagnostics", keys.diagnostics("robustloc"))):
                assert replies(client, key), f"nothing to read on {key}"
                for payload in (b'{"command": "stop"}', b"x"):
                    got = list(client.get(key, payload=payload, timeout=5.0))
                    assert len(got) == 1 and got[0].ok is None, (key, payload, got)
                    why = f"{topic} is read-only: a get with a payload is a write; send it without one"
                    assert json.loads(got[0].err.payload.to_bytes()) == {"ok": False, "error": why}
                assert wait_until(lambda topic=topic: c[f"rejected.{topic}"] == 2, 10), dict(c)
            assert c["rejected.get"] == 0
            for selector in (f"{plan}?vehicle=01", f"{plan}?vehicle= 1", f"{plan}?vehicle=2;vehicle=1",
                             f"{plan}?vehicle=1&vehicle=2", f"{plan}?vehicle=+1"):
                got = list(client.get(selector, timeout=5.0))
                assert len(got) == 1 and got[0].ok is None, (selector, got)
                error = json.loads(got[0].err.payload.to_bytes())["error"]
                assert "\n" not in error and ("names no vehicle" in error or "given 2 times" in error), error
            assert wait_until(lambda: c["rejected.get"] == 5, 10), dict(c)
            one = [Plan.from_bytes(r.ok.payload.to_bytes()) for r in client.get(f"{plan}?vehicle=2", timeout=5.0)]
            assert [p.vehicle for p in one] == [2]
            # a selector parameter a queryable does not read is refused, never a read that looks
            # like a stop, or every plan for a misspelt vehicle=
            for selector in (keys.service_queryable("robustloc", "mission") + "?command=stop",
                             f"{plan}?vehicel=1", keys.estimate("robustloc") + "?x=1"):
                got = list(client.get(selector, timeout=5.0))
                assert len(got) == 1 and got[0].ok is None, (selector, got)
                error = json.loads(got[0].err.payload.to_bytes())["error"]
                assert "not read" in error and "nothing done" in error and "\n" not in error, error
            assert wait_until(lambda: c["rejected.get"] == 8, 10), dict(c)
            assert svc.core.journal.appended == events and svc.core.mission == mission
        m.stop_sims()
    finally:
        m.close()



def test_a_repeated_start_or_resume_sends_nothing_and_a_budget_lowered_below_the_steps_done_completes_at_once(
        tmp_path):
    """Over Zenoh, the SITL rover on a slow leg: a ``start``, a ``resume`` and a ``resume`` of
    the vehicle while the mission runs say ``already running`` and put no target on the
    vehicle's ``mavlink/in`` (its target is out: not sent again); then ``max_steps`` lowered
    below the steps done completes the mission at once, in the change's own transaction,
    with no further step."""
    from conftest import query_json

    from robustloc.bridges.mavlink_link import new_mavlink
    from robustloc.service.journal import Journal
    from robustloc.sim.sitl import SitlConfig, SitlVehicle

    m = Mission(tmp_path, steps=400, arrival_timeout=600.0)   # no re-send on a timeout meanwhile
    sim = m.sims[0] = SitlVehicle(m.sims[0].scenario, SitlConfig(vehicle=1, seed=3, lockstep=False),
                                  session=m.pair.b)
    parser, targets = new_mavlink(0, 0), []
    sniff = m.pair.b.declare_subscriber(keys.mavlink_in("robustloc", 1), lambda s: targets.extend(
        f for f in parser.parse_buffer(s.payload.to_bytes()) or [] if f.get_type() == "SET_POSITION_TARGET_LOCAL_NED"))
    ask = keys.service_queryable("robustloc", "mission")
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            core, vs = svc.core, svc.core.vehicles[1]
            assert wait_until(lambda: vs.steps >= 2, 60), core.mission_status()
            with sim._lock:   # its next leg takes 20 s (0.01 m at 0.5 mm/s): the commands come mid-leg
                sim.rover.params.set("CRUISE_SPEED", 0.0005)
            on_slow_leg = vs.steps + 1
            assert wait_until(lambda: vs.steps >= on_slow_leg and vs.phase == "moving", 30), core.mission_status()
            with sim._lock:   # and slower still on it (200 s), so that a loaded machine's commands come mid-leg
                sim.rover.params.set("CRUISE_SPEED", 0.00005)
            query_json(m.pair.b, ask)   # answered by the worker: the step that sent this leg's target is done
            sent = dict(core.counters)
            out = sent["command.target"] + sent.get("command.target_resent", 0)
            assert wait_until(lambda: len(targets) == out, 10), (len(targets), out)   # its target is on the wire
            n, mid_leg = len(targets), time.monotonic()
            replies = [query_json(m.pair.b, ask, r) for r in
                       ({"command": "start"}, {"command": "resume"}, {"command": "resume", "vehicle": 1})]
            steps = vs.steps
            lowered = query_json(m.pair.b, keys.service_queryable("robustloc", "config"), {"max_steps": steps - 1})
            status = query_json(m.pair.b, ask)["mission"]
            assert wait_until(lambda: sim.state().mode == 4, 10), sim.state()   # its on_complete HOLD
            counted = {k: core.counters[k] - sent.get(k, 0) for k in ("command.target", "command.target_resent")}
            after, final_steps = targets[n:], vs.steps
            took = time.monotonic() - mid_leg
    finally:
        sniff.undeclare()
        m.stop_sims()
        m.close()
    for r in replies:
        assert r["ok"] and r["mission"]["state"] == "running" and r["mission"]["note"] == "already running", r
    assert counted == {"command.target": 0, "command.target_resent": 0} and after == [], (counted, after, steps,
                                                                                            final_steps, took)
    assert lowered["ok"] and lowered["config"]["max_steps"] == steps - 1, lowered
    assert status["state"] == "completed" and status["steps"] == {"1": steps} and final_steps == steps, status
    assert status["reason"] == (f"step budget lowered to {steps - 1} steps per vehicle, below the steps done "
                                f"(vehicle 1: {steps})"), status
    with Journal(tmp_path / "journal.db") as j:
        events = {e.seq: e for e in j.events()}
    change = next(e for e in events.values() if e.kind == "config" and e.payload.get("changes"))
    assert change.payload["changes"] == {"max_steps": steps - 1}
    ended = events[change.seq + 1]   # the same transaction
    assert ended.kind == "mission" and ended.payload["state"] == "completed"
    assert ended.payload["reason"] == status["reason"]
    assert ended.wall == change.wall


def test_a_budget_raised_over_zenoh_drives_a_done_vehicle_on_and_a_restart_finds_the_mission_as_it_ended(tmp_path):
    """Over Zenoh, two SITL rovers, vehicle 2 on slow legs: vehicle 1 meets ``max_steps`` 3
    (done) while vehicle 2 drives on; ``max_steps`` raised to 5 sends vehicle 1 a new
    target on its ``mavlink/in`` at once and it takes its two more steps; the mission
    completes with both at 5, a completed mission's budget is no longer raised, and a
    restart on the journal finds it so."""
    from conftest import query_json

    from robustloc.bridges.mavlink_link import new_mavlink
    from robustloc.sim.sitl import SitlConfig, SitlVehicle

    m = Mission(tmp_path, steps=3, vehicles=(1, 2), arrival_timeout=600.0)   # no re-send on a slow leg
    slow = m.sims[1] = SitlVehicle(m.sims[1].scenario, SitlConfig(vehicle=2, seed=4, lockstep=False,
                                                                   params=(("CRUISE_SPEED", 0.001),)),
                                   session=m.pair.b)   # 0.01 m at 1 mm/s: a leg of 10 s
    parser, targets = new_mavlink(0, 0), []
    sniff = m.pair.b.declare_subscriber(keys.mavlink_in("robustloc", 1), lambda s: targets.extend(
        f for f in parser.parse_buffer(s.payload.to_bytes()) or [] if f.get_type() == "SET_POSITION_TARGET_LOCAL_NED"))
    config, mission = keys.service_queryable("robustloc", "config"), keys.service_queryable("robustloc", "mission")
    try:
        try:
            with Service(m.config, session=m.pair.a) as svc:
                m.start_sims()
                core, v1 = svc.core, svc.core.vehicles[1]
                assert wait_until(lambda: v1.phase == "done", 60), core.mission_status()
                assert wait_until(lambda: len(targets) == 3, 10), len(targets)   # its three targets are on the wire
                done = query_json(m.pair.b, mission)["mission"]
                raised = query_json(m.pair.b, config, {"max_steps": 5})
                assert wait_until(lambda: len(targets) >= 4, 10), len(targets)   # its next one, at once (and on a busy
                # machine perhaps the one after it too, before this poll looks)
                assert wait_until(lambda: v1.steps == 5 and v1.phase == "done", 60), core.mission_status()
                with slow._lock:   # vehicle 2 at the default speed again: its next legs take 0.1 s
                    slow.rover.params.set("CRUISE_SPEED", 0.1)
                assert svc.wait(timeout=60), core.mission_status()
                ended = query_json(m.pair.b, mission)["mission"]
                refused = query_json(m.pair.b, config, {"max_steps": 8})
                sent_to_1 = len(targets)
        finally:
            sniff.undeclare()
            m.stop_sims()
        with Service(m.config, session=m.pair.a):
            restored = query_json(m.pair.b, mission)["mission"]
    finally:
        m.close()
    assert done["state"] == "running" and done["steps"]["1"] == 3 and done["steps"]["2"] < 3, done
    assert raised["ok"] and raised["config"]["max_steps"] == 5, raised
    assert sent_to_1 == 5, sent_to_1   # one a step: none sent twice
    assert ended["state"] == "completed" and ended["steps"] == {"1": 5, "2": 5}, ended
    assert ended["reason"] == "step budget met: 5 steps per vehicle", ended
    assert refused["ok"] is False and "the mission is completed" in refused["error"], refused
    assert {k: restored[k] for k in ("state", "reason", "steps", "max_steps")} == \
        {k: ended[k] for k in ("state", "reason", "steps", "max_steps")}, restored


def test_every_json_the_service_sends_says_it_is_json(tmp_path):
    """Replies, refusals (the worker's, the door's, a plan selector's, a wildcard write's)
    and the estimate, plan and diagnostics samples carry Zenoh's ``application/json``
    encoding, as the vision bridge's bearings and diagnostics do: a generic Zenoh client (a
    dashboard, the REST plugin) that reads a payload by its encoding reads them as JSON."""
    m = Mission(tmp_path, steps=2)
    client = m.pair.b
    samples: dict[str, set[str]] = {}
    subs = [client.declare_subscriber(k, lambda s: samples.setdefault(str(s.key_expr), set()).add(str(s.encoding)))
            for k in (keys.estimate("robustloc"), keys.plan("robustloc"), keys.diagnostics("robustloc"))]
    try:
        with Service(m.config, session=m.pair.a) as svc:
            wait_service_reachable(client, names=keys.SERVICE_QUERYABLES)
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            mission = keys.service_queryable("robustloc", "mission")
            gets = [("robustloc/**", None), (mission, b"{}"), (mission + "?x=1", None),
                    ("robustloc/service/*", b'{"command": "stop"}'), (keys.plan("robustloc") + "?vehicle=9", None),
                    (keys.estimate("robustloc"), b"{}")]
            got = [(selector, r.ok is not None, str((r.ok or r.err).encoding))
                   for selector, payload in gets for r in client.get(selector, payload=payload, timeout=10.0)]
            assert wait_until(lambda: len(samples) == 3, 10), samples
        m.stop_sims()
    finally:
        for sub in subs:
            sub.undeclare()
        m.close()
    # robustloc/** answered by each queryable (diagnostics' once a refusal is published); a
    # refusal of the worker's an ordinary reply; those at the door, error replies
    assert {s for s, ok, _e in got if ok} == {"robustloc/**", mission}, got
    assert sum(s == "robustloc/**" for s, _ok, _e in got) >= 6 and len({s for s, _ok, _e in got}) == len(gets), got
    assert {e for _s, _ok, e in got} == {"application/json"}, got
    assert samples == {k: {"application/json"} for k in (keys.estimate("robustloc"), keys.plan("robustloc"),
                                                         keys.diagnostics("robustloc"))}, samples
