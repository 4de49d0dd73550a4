"""An error nobody expected from the planner (numpy's LinAlgError, a bug) neither kills the
service's worker nor loses a comparison's other runs (docs/reliability.md, docs/policy.md)."""

from __future__ import annotations

import logging
import math
import threading

import numpy as np
import pytest

from conftest import query_json, wait_until
from test_service import Mission
from robustloc.bridges import keys
from robustloc.graphs.models import wrap_angle
from robustloc.service import decisions as service_decisions
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.service.recovery import replay_events
from robustloc.sim import compare_run
from robustloc.graphs.policy import Knowledge, planner_error_decision
from robustloc.sim.compare import exception_lines
from robustloc.sim.compare_run import COLUMNS, RunSpec, simulate_run
from robustloc.sim.scenarios import load_scenario


class FailingPlanner:
    """graphs.policy.next_heading, raising LinAlgError while ``failing`` is set."""

    def __init__(self, real):
        self.real = real
        self.failing = threading.Event()
        self.raised = 0

    def __call__(self, know, rule, rng=None):
        if self.failing.is_set():
            self.raised += 1
            raise np.linalg.LinAlgError("Singular matrix")
        return self.real(know, rule, rng)


def test_service_survives_a_planner_error_holds_the_fallback_and_goes_on(tmp_path, monkeypatch, caplog):
    planner = FailingPlanner(service_decisions.next_heading)
    monkeypatch.setattr(service_decisions, "next_heading", planner)
    health_key = keys.service_queryable("robustloc", "health")
    m = Mission(tmp_path, steps=12)
    try:
        with caplog.at_level(logging.ERROR, logger="robustloc.service.core"):
            with Service(m.config, session=m.pair.a) as svc:
                m.start_sims()
                assert wait_until(lambda: svc.core.state()["mission"]["steps"][1] >= 3, 30)
                planner.failing.set()
                assert wait_until(lambda: svc.core.counters["plan.failed"] >= 3, 30), svc.core.counters
                # health is the worker's snapshot, which a busy machine may give from before the
                # failures: read until it says so (while the planner still fails)
                seen: list[dict] = []
                assert wait_until(lambda: seen.append(query_json(m.pair.b, health_key)) or
                                  seen[-1]["status"] == "degraded", 30), seen[-1:]
                failed_health = seen[-1]
                planner.failing.clear()
                assert svc.wait(timeout=60), "mission did not complete after the planner recovered"
                final_health = query_json(m.pair.b, health_key)
                state = svc.core.state()
                failed = svc.core.counters["plan.failed"]
        m.stop_sims()
    finally:
        m.close()
    # the worker lived through it, said why it was degraded, and the reason went with the failure
    assert failed_health["worker_alive"] is True
    assert failed_health["status"] == "degraded"
    assert any("vehicle 1: its latest plan failed (LinAlgError: Singular matrix)" in r
               for r in failed_health["reasons"]), failed_health["reasons"]
    assert not any("plan failed" in r for r in final_health["reasons"]), final_health["reasons"]
    assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {1: 12}
    assert failed == planner.raised >= 3
    # one traceback logged for the burst (rate-limited), naming the error
    logged = [r for r in caplog.records if "the plan failed" in r.getMessage()]
    assert len(logged) == 1 and logged[0].exc_info is not None and "LinAlgError" in logged[0].getMessage()
    with Journal(tmp_path / "journal.db") as j:
        bearings = [e.payload for e in j.events(("bearing",))]
        plans = [e.payload for e in j.events(("plan",))]
        events = list(j.events())
    # every plan journaled, the failed ones as the fallback: perpendicular to the latest bearing
    assert len(plans) == 12
    fallback = [p for p in plans if p["criterion"] == "planner-error"]
    assert len(fallback) == failed
    assert len(plans) - len(fallback) >= 3   # the mission planned again once the planner worked
    # nothing accepted lost: the arming look and one bearing per step
    assert len(bearings) == 13 and sum(1 for b in bearings if b["completes_step"]) == 12
    _est, snaps = replay_events(events, ServiceConfig(journal=str(tmp_path / "x.db")))
    assert np.allclose(snaps[-1].source, state["estimate"]["source"], rtol=0, atol=1e-12)


def test_fallback_heading_is_perpendicular_to_the_latest_bearing():
    """The unit level of the above, as the comparison's run uses it too (graphs.policy)."""
    def know(own_azimuth):
        z = np.zeros((0, 2))
        return Knowledge(z, np.zeros(0), np.zeros(2), 2.0, None, None, None, own_azimuth, None, 0, 0.2)
    dec = planner_error_decision(know(0.3))
    assert (dec.mode, dec.used, math.isnan(dec.score)) == ("planner-error", "", True)
    assert dec.heading == pytest.approx(float(wrap_angle(0.3 - math.pi / 2)), abs=1e-15)
    assert planner_error_decision(know(-3.0)).heading == pytest.approx(float(wrap_angle(-3.0 - math.pi / 2)))
    assert planner_error_decision(know(None)).heading == pytest.approx(2.0, abs=1e-15)   # no bearing: keep heading


def test_compare_run_records_a_planner_error_as_its_crash_and_the_others_go_on(monkeypatch):
    real = compare_run.next_heading
    calls = {"n": 0}

    def flaky(know, rule, rng=None):   # raises in run 1 only, at its 4th plan
        calls["n"] += 1
        if flaky.run == 1 and calls["n"] == 4:
            raise np.linalg.LinAlgError("Singular matrix")
        return real(know, rule, rng)

    monkeypatch.setattr(compare_run, "next_heading", flaky)
    scn = load_scenario("paper-2016")
    results = []
    for run in range(3):
        flaky.run, calls["n"] = run, 0
        results.append(simulate_run(RunSpec(scn, "uncertainty-d", "graph", run, 0, 8)))
    ok0, bad, ok2 = results
    assert bad.crash == "step 4, vehicle 1: planner LinAlgError: Singular matrix"
    assert bad.planner_errors == 1 and len(bad.rows) == 8   # every row kept
    assert (ok0.crash, ok2.crash, ok0.planner_errors, ok2.planner_errors) == ("", "", 0, 0)
    modes = [r[COLUMNS.index("mode")] for r in bad.rows]
    assert "planner-error" not in modes[:3] and modes[3] == "planner-error" and set(modes[4:]) == {"planner-crash"}
    # the other runs are exactly as without the error
    monkeypatch.setattr(compare_run, "next_heading", real)
    for run, res in ((0, ok0), (2, ok2)):
        again = simulate_run(RunSpec(scn, "uncertainty-d", "graph", run, 0, 8))
        assert again.rows == res.rows
    lines = exception_lines(results)
    assert lines == ["paper-2016, uncertainty-d: 1 of 3 runs raised and drove on blind, e.g. run 1, "
                     "step 4, vehicle 1: planner LinAlgError: Singular matrix"]


def test_a_fleets_plan_that_raises_the_projects_own_error_sends_the_fallback_and_loses_no_other_plan(
        tmp_path, monkeypatch):
    """Vehicles 1 and 2 planned on one update; vehicle 2's plan raises one of the project's own
    errors (a numeric failure the planner's input checks name: a covariance that is no longer
    finite or symmetric), as the comparison takes it (sim.compare_run, ``planner_errors``):
    vehicle 2 is sent the fallback heading, counted and named, and vehicle 1's target is sent
    and journaled on that update like any other (before, the error left the update with
    vehicle 1 moving to a target never sent nor journaled, and vehicle 2 never planned)."""
    from test_faults_reboot import Rovers

    from robustloc.bridges.messages import Bearing
    from robustloc.errors import InputError

    rig = Rovers(tmp_path, vehicles=(1, 2))
    real = service_decisions.next_heading
    failing = {"on": False}

    def planner(know, rule, rng=None):   # vehicle 2 starts at x = 0.2, vehicle 1 at 0.1
        if failing["on"] and know.current[0] > 0.15:
            raise InputError("PlannerState.joint_cov must be finite")
        return real(know, rule, rng)

    monkeypatch.setattr(service_decisions, "next_heading", planner)
    try:
        for _ in range(5):
            rig.step(1)
            rig.step(2)
        failing["on"] = True
        rig.journal.flush_deferred()
        sent, plans = len(rig.out.sent), rig.journal.count("plan")
        for v in (1, 2):   # both at their targets, both bearings in one update
            rig.t_ms[v] += 100
            rig.position(v)
        rig.now += 0.05
        rig.core.tick(rig.now)
        for v in (1, 2):
            x, y = rig.pos[v]
            rig.core.handle_bearing_payload(v, Bearing(vehicle=v, time=rig.t_ms[v] / 1000, azimuth=math.atan2(1 - y, -x),
                                                       frame="world", sigma=0.1).to_bytes(), rig.now)
        rig.core.tick(rig.now)
        rig.journal.flush_deferred()   # the update's plans, deferred into the next transaction
        targets = {v: m for v, m in rig.out.sent[sent:] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"}
        assert set(targets) == {1, 2}, rig.out.sent[sent:]
        assert rig.core.counters["plan.failed"] == 1 and set(rig.core.plan_failed) == {2}
        new = [e.payload for e in rig.journal.events(("plan",))][plans:]
        assert sorted((p["vehicle"], p["criterion"] == "planner-error") for p in new) == [(1, False), (2, True)]
        two = rig.core.vehicles[2]
        assert two.phase == "moving" and targets[2].x == pytest.approx(two.target[0])
        health = rig.core.health(True)
        assert "vehicle 2: its latest plan failed (InputError: PlannerState.joint_cov must be finite): the " \
               "fallback heading was sent" in health["reasons"], health["reasons"]
    finally:
        rig.journal.close()
