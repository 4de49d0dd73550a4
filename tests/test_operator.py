"""A human at a ground station always wins: MAVProxy (from PyPI) alongside a running mission,
the service over real Zenoh, the SITL rover on both; and what the service leaves the
vehicle in when a mission ends (``on_complete``)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conftest import (free_port, journal_mission_state, open_zenoh_pair, pipe_so_far, query_json, wait_until,
                      zenoh_config)
from robustloc.bridges import keys
from robustloc.bridges.autopilot import GUIDED, HOLD, MANUAL, RTL
from robustloc.bridges.messages import Plan
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle
from robustloc.sim.telemetry import latlon
from test_restart_operator import rule_decisions_from_where_it_is
from test_sim_mavproxy import MAVPROXY, Lines

PAPER = PRESETS["paper-2016"]
HOLD_FOR = 10.0   # s an operator's choice must stand with the service running


def _mavproxy(tmp_path: Path, port: int, modules: str = "mode,arm,cmdlong,misc") -> tuple[subprocess.Popen, Lines]:
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(tmp_path))
    proc = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}", f"--state-basedir={tmp_path}",
         f"--default-modules={modules}"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path)
    return proc, Lines(proc.stdout)


def _say(proc: subprocess.Popen, line: str) -> None:
    proc.stdin.write(line + "\n")
    proc.stdin.flush()


def _beside_mavproxy(tmp_path: Path, seed: int, scenario: str = "paper-2016", params=(),
                     modules: str = "mode,arm,cmdlong,misc"):
    """A service (real Zenoh) driving the SITL rover (real time), MAVProxy (with ``modules``)
    on the rover's UDP output: (sessions, the service's config, the rover, MAVProxy, its output lines)."""
    port = free_port("udp")
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=400, candidates=72, scenario=scenario,
                           journal=str(tmp_path / "j.db"))
    sitl = SitlVehicle(PRESETS[scenario], SitlConfig(vehicle=1, seed=seed, lockstep=False,
                                                     udp=(f"udpout:127.0.0.1:{port}",), params=params),
                       session=pair.b)
    proc, out = _mavproxy(tmp_path, port, modules)
    return pair, config, sitl, proc, out


def _close(proc: subprocess.Popen, pair) -> None:
    """MAVProxy's stdin closed (it quits), then both Zenoh sessions."""
    proc.stdin.close()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
    pair.b.close()
    pair.a.close()


def _commands(svc: Service) -> tuple[int, int, int, int]:
    c = svc.core.counters
    return c["command.set_mode"], c["command.arm"], c["command.target"], c["command.target_resent"]


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
@pytest.mark.parametrize("operator", ["mode HOLD", "disarm", "mode MANUAL"])
def test_the_ground_station_wins_and_resume_hands_the_vehicle_back(tmp_path, operator):
    pair, config, sitl, proc, out = _beside_mavproxy(tmp_path, seed=8)
    taken: list = []   # the bearings the rover took, as it took them
    sitl.add_bearing_sink(taken.append)
    try:
        with Service(config, session=pair.a) as svc, sitl:
            vs = svc.core.vehicles[1]
            assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])
            assert wait_until(lambda: vs.steps >= 3, 30), "the mission did not start"
            _say(proc, operator)
            assert wait_until(lambda: vs.control == "paused-by-operator", 10), "\n".join(out.lines[-20:])
            rover = sitl.state()
            want_mode = {"mode HOLD": HOLD, "mode MANUAL": MANUAL, "disarm": rover.mode}[operator]
            assert rover.mode == want_mode and rover.armed == (operator != "disarm")
            # a bearing taken before the takeover was seen may still be on its way (Zenoh, the
            # service's worker) and, the step's own, completes it: the steps are read once the
            # service used every bearing taken by then; any step after that is the operator's
            before = len(taken)
            assert wait_until(lambda: vs.bearings_used >= before and vs.phase != "completing", 10), \
                (vs.bearings_used, before, vs.phase)
            sent, steps, since = _commands(svc), vs.steps, vs.operator_since
            t0 = time.monotonic()
            while time.monotonic() - t0 < HOLD_FOR:   # the operator's choice stands, nothing from the service
                rover = sitl.state()
                assert rover.mode == want_mode and rover.armed == (operator != "disarm"), rover
                assert _commands(svc) == sent
                time.sleep(0.05)
            assert vs.steps == steps, (vs.steps, steps, len(taken), before)
            mission = query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "status"})
            assert mission["mission"]["paused_by_operator"] == {"1": svc.core.vehicles[1].control_reason}
            health = query_json(pair.b, keys.service_queryable("robustloc", "health"))
            assert health["vehicles_paused_by_operator"] == [1] and health["paused_by_operator"] == 1
            # a resume without the vehicle leaves the operator's vehicle alone
            assert query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "resume"})["ok"]
            assert svc.core.vehicles[1].control == "paused-by-operator"
            # the explicit resume hands it back: GUIDED, armed, and the mission goes on
            back = svc.core.vehicles[1].newest_time
            reply = query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "resume", "vehicle": 1})
            assert reply["ok"] and reply["mission"]["paused_by_operator"] == {}
            assert wait_until(lambda: svc.core.vehicles[1].steps >= steps + 3, 30)
            assert sitl.state().mode == GUIDED and sitl.state().armed
    finally:
        _close(proc, pair)
    with Journal(config.journal) as j:
        events = [e.payload for e in j.events(("control",))]
        bearings = [e.payload for e in j.events(("bearing",))]
    # none taken while the operator had it completes a step
    assert not any(b["completes_step"] for b in bearings if since + 1e-6 < b["time"] <= back), \
        (since, back, [(b["time"], b["completes_step"]) for b in bearings if b["time"] > since - 2.0][:8])
    # the hand-overs; beside them the link facts a restart needs: ready, ready again after the
    # resume, and the on_complete HOLD at the service's stop
    assert [p["control"] for p in events if "link" not in p] == ["paused-by-operator", "service"]
    assert [p["link"] for p in events if "link" in p] == ["ready", "ready", "own-change"]


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
@pytest.mark.parametrize("stop", ["arrives", "held"])
def test_a_vehicle_handed_back_is_driven_on_from_where_its_operator_left_it(tmp_path, stop):
    """MAVProxy takes the rover on its way to the service's target (MANUAL), flies it 12 m
    elsewhere ("guided"), and the resume hands it back: the service gives the old move up
    and plans from where the operator left it, one step away in the direction its decision
    rule scores best from there, not back to the old target. ``arrives``: the rover gets
    there (and takes a bearing there, as on every arrival); ``held``: the operator holds it
    (HOLD) on its way, where no bearing is taken, so the estimator's latest pose of it is
    metres behind where it is."""
    pair, config, sitl, proc, out = _beside_mavproxy(tmp_path, seed=8, scenario="field-100m",
                                                     params=(("WP_SPEED", 1.0),))   # 2 s a step
    resumed, seen, facts = threading.Event(), [], {}

    def first_plan_after_the_resume(topic: str, payload: bytes) -> None:
        # on the worker, right after the plan was made: the state the decision was made on
        if topic != "plan" or not resumed.is_set() or seen:
            return
        try:
            seen.append((Plan.from_bytes(payload), vs.telemetry[-1], rule_decisions_from_where_it_is(svc.core, vs)))
        except Exception as exc:  # noqa: BLE001 - said by the test's assertion
            seen.append(exc)
        track = svc.core.est.tracks[1]   # what the assertions' messages say
        facts.update(steps=vs.steps, phase=vs.phase, samples=list(vs.telemetry)[-3:], track_last=track.last,
                     pose_belief=vs.pose_belief(track.last), moved=svc.core.decisions.moved_since_pose(vs),
                     rover=tuple(sitl.state().believed[:2]), rover_time=sitl.rover.time_ms / 1e3)

    try:
        with Service(config, session=pair.a) as svc, sitl:
            vs = svc.core.vehicles[1]
            svc.listeners.append(first_plan_after_the_resume)
            assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])

            def planning() -> bool:   # the rule plans (no fallback before the source is estimated)
                plan = svc.core.last_plan.get(1)
                return (vs.steps >= 2 and vs.phase == "moving" and sitl.state().moving and plan is not None
                        and not plan.criterion.startswith("fallback"))

            assert wait_until(planning, 120), (vs.steps, vs.phase, svc.core.last_plan.get(1))
            _say(proc, "mode MANUAL")
            assert wait_until(lambda: vs.control == "paused-by-operator", 10), "\n".join(out.lines[-20:])
            assert vs.phase == "moving", vs.phase   # taken on its way
            old = vs.target
            x, y, _ = sitl.state().believed
            there = (x + 12.0 * math.cos(math.atan2(old[1] - y, old[0] - x) + math.pi / 2),
                     y + 12.0 * math.sin(math.atan2(old[1] - y, old[0] - x) + math.pi / 2))
            _say(proc, "mode GUIDED")
            assert out.wait_for("Mode GUIDED", 10), "\n".join(out.lines[-20:])
            _say(proc, "guided {:.7f} {:.7f} 0".format(*latlon(np.array(there))))
            if stop == "held":
                assert wait_until(lambda: math.dist(sitl.state().believed[:2], (x, y)) > 6.0, 60), sitl.state()
                _say(proc, "mode HOLD")
            else:
                assert wait_until(lambda: math.dist(sitl.state().believed[:2], there) < 0.05, 60), \
                    (sitl.state(), there, out.lines[-10:])
            assert wait_until(lambda: not sitl.state().moving, 30), sitl.state()
            # the operator hands it back once the rover shows its last command (HOLD; the
            # "guided" when it arrives) in the heartbeat of its mode: MAVProxy is on a link of its
            # own, so the acks of its commands went to it alone. A frame that arrived before the
            # resume is taken before it, however late its link's thread decodes it
            # (tests/test_handback_order.py); one the rover sends only after the resume (its
            # heartbeat is 1 Hz) is a change of the operator's after it, which pauses the vehicle
            # again, as it must: so the test waits for the service to have it
            assert wait_until(lambda: vs.mode == (HOLD if stop == "held" else GUIDED) == sitl.state().mode, 10), \
                repr((vs.mode, sitl.state(), out.lines[-10:]))
            assert svc.core.counters["mavlink.ack_for_other"] == 0
            where = tuple(sitl.state().believed[:2])
            assert (stop == "held") == (math.dist(where, there) > 1.0), (where, there)
            assert vs.control == "paused-by-operator"
            sent, resent = svc.core.counters["command.target"], svc.core.counters["command.target_resent"]
            steps = vs.steps
            resumed.set()
            reply = query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "resume", "vehicle": 1})
            assert reply["ok"], reply
            assert wait_until(lambda: svc.core.counters["command.target"] > sent and seen, 30), \
                repr((vs.link, vs.phase, vs.mode, vs.armed, sitl.state(), _commands(svc), out.lines[-10:]))
            assert svc.core.counters["command.target_resent"] == resent
            assert not isinstance(seen[0], Exception), seen[0]
            plan, (_t, tx, ty), (from_there, from_pose) = seen[0]
            said = repr(dict(facts, plan=(plan.step, plan.heading, plan.score, plan.criterion, plan.target, plan.time),
                             from_there=(from_there.heading, from_there.score), taken_at=(x, y), where=where,
                             from_pose=(from_pose.heading, from_pose.score), there=there, old=old))
            target = plan.target[:2]
            assert math.dist(target, where) == pytest.approx(PRESETS["field-100m"].step, abs=0.05), said
            # in the plan's direction from where the rover is, the one its rule scores best from there
            assert math.atan2(target[1] - ty, target[0] - tx) == pytest.approx(plan.heading, abs=1e-6), said
            assert (plan.heading, plan.score) == pytest.approx((from_there.heading, from_there.score), abs=1e-9), said
            if stop == "held":   # scored from the estimator's latest pose, 6 m and more behind, it is another
                # score (its heading, a point of the refinement's lattice, may be the same one)
                assert from_pose.score != pytest.approx(from_there.score, rel=1e-6, abs=1e-9), said
            # and the mission goes on
            assert wait_until(lambda: vs.steps >= steps + 2, 60), \
                repr((vs.steps, steps, vs.link, vs.phase, vs.control, vs.target, sitl.state(), _commands(svc),
                      out.lines[-10:]))
    finally:
        _close(proc, pair)


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_an_operator_who_drives_the_rover_to_the_services_target_makes_no_step_and_its_bearing_is_kept(tmp_path):
    """MAVProxy takes the rover on its way to the service's target (MANUAL) and flies it
    there itself ("guided" to that point): the rover arrives and takes its bearing there, as
    on every arrival. The bearing is kept (journaled, in the estimate) but the operator's
    arrival is no step of the service's: the step count stays, nothing is sent while the
    operator has the rover, and the resume plans the next move from where it is."""
    pair, config, sitl, proc, out = _beside_mavproxy(tmp_path, seed=8, scenario="field-100m",
                                                     params=(("WP_SPEED", 1.0),))   # 2 s a step
    try:
        with Service(config, session=pair.a) as svc, sitl:
            vs = svc.core.vehicles[1]
            assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])
            assert wait_until(lambda: vs.steps >= 2 and vs.phase == "moving" and sitl.state().moving, 60), \
                (vs.steps, vs.phase)
            _say(proc, "mode MANUAL")
            assert wait_until(lambda: vs.control == "paused-by-operator", 10), "\n".join(out.lines[-20:])
            assert vs.phase == "moving", vs.phase   # taken on its way
            target, steps, used = vs.target, vs.steps, vs.bearings_used
            _say(proc, "mode GUIDED")
            assert out.wait_for("Mode GUIDED", 10), "\n".join(out.lines[-20:])
            sent = _commands(svc)
            _say(proc, "guided {:.7f} {:.7f} 0".format(*latlon(np.array(target))))
            # there, and its arrival bearing taken there and kept
            assert wait_until(lambda: vs.bearings_used > used, 60), (sitl.state(), target, out.lines[-10:])
            assert math.dist(sitl.state().believed[:2], target) <= svc.core._tolerance(), (sitl.state(), target)
            assert (vs.steps, vs.phase, vs.control) == (steps, "moving", "paused-by-operator")
            assert _commands(svc) == sent
            reply = query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "resume", "vehicle": 1})
            assert reply["ok"], reply
            assert wait_until(lambda: svc.core.counters["command.target"] > sent[2], 30), (vs.link, vs.phase)
            assert vs.steps == steps and svc.core.counters["command.target_resent"] == sent[3]
            here = sitl.state().believed[:2]
            assert math.dist(vs.target, here) == pytest.approx(PRESETS["field-100m"].step, abs=0.05), (vs.target, here)
            assert wait_until(lambda: vs.steps >= steps + 1, 60), (vs.steps, steps)   # its own step, then
    finally:
        _close(proc, pair)
    with Journal(config.journal) as j:
        bearings = [e.payload for e in j.events(("bearing",))]
    assert bearings[used]["completes_step"] is False, bearings[used]   # the operator's arrival's
    assert any(b["completes_step"] for b in bearings[used + 1:])


@pytest.mark.slow
def test_a_pause_from_the_api_stops_all_commanding(tmp_path):
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=400, candidates=72, journal=str(tmp_path / "j.db"))
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=9, lockstep=False), session=pair.b)
    try:
        with Service(config, session=pair.a) as svc, sitl:
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 3, 30)
            assert query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "pause"})["ok"]
            sent = _commands(svc)
            # the rover arrives at its last target and holds there; an operator's HOLD then stands
            with sitl._lock:   # the rover's own thread drives it too
                sitl.rover.set_mode(HOLD)
            assert wait_until(lambda: svc.core.vehicles[1].control == "paused-by-operator", 5)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 3.0:
                assert _commands(svc) == sent and sitl.state().mode == HOLD
                time.sleep(0.05)
    finally:
        pair.b.close()
        pair.a.close()


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_an_operators_guided_after_a_stop_is_named_as_entered_and_a_start_leaves_the_vehicle_alone(tmp_path):
    """A stop holds the rover (its own HOLD); MAVProxy's ``mode GUIDED`` then is a ground
    station's: paused by its operator, the reason saying it entered GUIDED (it said "left
    GUIDED/armed (mode 15, armed True)"), and a start leaves it in the operator's hands."""
    pair, config, sitl, proc, out = _beside_mavproxy(tmp_path, seed=9)
    mission = keys.service_queryable("robustloc", "mission")
    try:
        with Service(config, session=pair.a) as svc, sitl:
            vs = svc.core.vehicles[1]
            assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])
            assert wait_until(lambda: vs.steps >= 3, 30), "the mission did not start"
            assert query_json(pair.b, mission, {"command": "stop"})["ok"]
            assert wait_until(lambda: vs.mode == HOLD, 10), vs.mode   # its own HOLD shows
            assert vs.control == "service"
            _say(proc, "mode GUIDED")
            assert wait_until(lambda: vs.control == "paused-by-operator", 10), "\n".join(out.lines[-20:])
            assert vs.control_reason == "entered GUIDED (mode 15, armed True) without a command of the service", \
                vs.control_reason
            status = query_json(pair.b, mission, {"command": "start"})
            assert status["ok"] and status["mission"]["paused_by_operator"] == {"1": vs.control_reason}
            sent = _commands(svc)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 2.0:   # a start's commands would go at once: none to the operator's
                assert _commands(svc) == sent and vs.control == "paused-by-operator"
                assert sitl.state().mode == GUIDED
                time.sleep(0.05)
    finally:
        _close(proc, pair)


def _finished(tmp_path: Path, on_complete: str, end: str):
    """A short mission ended by ``end`` ("complete", "stop"); the rover's state after it."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=3 if end == "complete" else 400, candidates=36,
                           journal=str(tmp_path / f"{on_complete}-{end}.db"), on_complete=on_complete)
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=10, lockstep=True), session=pair.b)
    try:
        with Service(config, session=pair.a) as svc, sitl:
            if end == "stop":
                assert wait_until(lambda: svc.core.vehicles[1].steps >= 2, 30)
                assert query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "stop"})["ok"]
            assert svc.wait(timeout=60)
            want = {"hold": lambda r: r.mode == HOLD and r.armed, "disarm": lambda r: not r.armed,
                    "rtl": lambda r: r.mode == RTL, "none": lambda r: r.mode == GUIDED and r.armed}[on_complete]
            ok = wait_until(lambda: want(sitl.state()), 5)
            rover = sitl.state()
    finally:
        pair.b.close()
        pair.a.close()
    return ok, rover


@pytest.mark.parametrize("on_complete", ["hold", "disarm", "rtl", "none"])
@pytest.mark.parametrize("end", ["complete", "stop"])
def test_on_complete_leaves_the_vehicle_as_configured(tmp_path, on_complete, end):
    ok, rover = _finished(tmp_path, on_complete, end)
    assert ok, (on_complete, end, rover)


def test_sigterm_while_running_holds_the_vehicle_and_a_restart_resumes(tmp_path):
    """``robustloc serve`` (a real process) killed with SIGTERM mid-mission: the rover is
    held (the default ``on_complete``), the journal still says running, and a new service on
    the same journal takes the rover back to GUIDED and finishes."""
    pair_port = free_port()
    session = zenoh.open(zenoh_config(listen=(f"tcp/127.0.0.1:{pair_port}",)))
    cfg = tmp_path / "service.toml"
    journal = tmp_path / "j.db"
    cfg.write_text(f'[service]\njournal = "{journal}"\nmax_steps = 12\ncandidates = 36\n'
                   f'[zenoh]\nconnect = ["tcp/127.0.0.1:{pair_port}"]\n')
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=12, lockstep=False), session=session)
    serve = [sys.executable, "-m", "robustloc.cli", "serve", "--config", str(cfg)]
    try:
        with sitl:
            proc = subprocess.Popen(serve, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            assert wait_until(lambda: sitl.state().legs_completed >= 3, 60), pipe_so_far(proc.stderr)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=30) == 0
            assert wait_until(lambda: sitl.state().mode == HOLD, 5), sitl.state()
            assert journal_mission_state(journal) == "running"
            proc = subprocess.Popen(serve, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                assert wait_until(lambda: sitl.state().mode == GUIDED and sitl.state().armed, 30)
                assert wait_until(lambda: journal_mission_state(journal) == "completed", 90)
                assert wait_until(lambda: sitl.state().mode == HOLD, 5)   # on_complete at the end
            finally:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
                    proc.wait(timeout=30)
    finally:
        session.close()
