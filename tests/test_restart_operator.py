"""The ground station wins across restarts of the service, in process over a real journal:
a vehicle the journal says the service had (GUIDED and armed, or then its own HOLD) and
that its first heartbeat after the restart shows otherwise is its operator's, as after a
lost link; a vehicle armed in a pilot's mode when first heard is its operator's; a reboot
is journaled and a restart keeps the vehicle out; ``resume`` with a vehicle hands back that
vehicle alone. The same over the SITL rover, Zenoh and UDP: tests/test_restart_operator_sitl.py."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from robustloc.bridges.autopilot import GUIDED, HOLD, MANUAL
from robustloc.bridges.messages import Bearing
from robustloc.errors import ConfigError
from robustloc.graphs.policy import knowledge_from_estimator, next_heading, parse_rule
from robustloc.service.journal import Journal
from test_faults_reboot import Rovers, _frame


def _driven(tmp_path, vehicles=(1,), steps: int = 4, **cfg) -> Rovers:
    """A service that made ``steps`` steps with each vehicle, GUIDED and armed by it."""
    rig = Rovers(tmp_path, vehicles=vehicles, **cfg)
    for _ in range(steps):
        for v in vehicles:
            rig.step(v)
    return rig


def _restart(rig: Rovers, tmp_path, **cfg) -> Rovers:
    """The service gone (its journal closed), then started again on the same journal; the
    vehicles' clocks went on 30 s meanwhile. No heartbeat yet."""
    rig.journal.close()
    again = Rovers(tmp_path, vehicles=tuple(rig.core.vehicles), heard=False, **cfg)
    for v in again.core.vehicles:
        again.t_ms[v], again.pos[v] = rig.t_ms[v] + 30_000, rig.pos[v]
    return again


def _heard(rig: Rovers, v: int, mode: int, armed: bool, seconds: float = 5.0) -> None:
    """The vehicle's heartbeat and telemetry in order, for ``seconds`` s of the service's clock."""
    for _ in range(int(seconds / 0.5)):
        rig.heartbeat(v, mode, armed)
        rig.t_ms[v] += 500
        rig.position(v)
        rig.now += 0.5
        rig.core.tick(rig.now)


def rule_headings_from_where_it_is(core, vs) -> tuple[float, float]:
    """The heading (rad) the service's decision rule gives ``vs`` now scored from where its
    newest telemetry sample puts it (the estimator's latest pose of it plus the drive its
    odometry shows since that pose), and the one scored from that pose itself."""
    from_there, from_pose = rule_decisions_from_where_it_is(core, vs)
    return from_there.heading, from_pose.heading


def rule_decisions_from_where_it_is(core, vs):
    """:func:`rule_headings_from_where_it_is`'s two decisions (graphs.policy.Decision: the
    heading and its score): the headings are the refinement's lattice points, so from two
    places metres apart they can be the same to the bit; the scores tell the places apart."""
    c, sc = core.config, core.mission_model
    rule = parse_rule(c.criterion, guard=c.guard, candidates=c.candidates, refine=c.refine)
    # the belief of the estimator's latest pose of it (a bearing staged for the coming update
    # may have added a newer pose the estimator does not have yet)
    k = len(core.est.tracks[vs.vehicle].poses) - 1
    at = vs.pose_beliefs[k - (len(vs.pose_times) - len(vs.pose_beliefs))]
    pending = [o.target for o in core.vehicles.values()
               if o is not vs and o.target is not None and o.phase in ("moving", "awaiting-bearing")
               and o.control == "service"]
    know = knowledge_from_estimator(core.est, core.snapshot, vs.vehicle, rule, step=core._step(),
                                    motion=sc.motion_noise, bearing_std=sc.bearing_std,
                                    model_sigma=sc.model_sigma, pending=pending,
                                    steps_left=max(c.max_steps - vs.steps, 1) if c.max_steps else None)
    here = know.current + np.array(vs.telemetry[-1][1:]) - np.array(at)
    return next_heading(dataclasses.replace(know, current=here), rule), next_heading(know, rule)


def _modes_sent(rig: Rovers, v: int) -> list[tuple[int, float]]:
    return [(m.command, m.param1 if m.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM else m.param2)
            for vv, m in rig.out.sent if vv == v and m.get_type() == "COMMAND_LONG"
            and m.command in (mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM)]


SET_GUIDED = (mavlink2.MAV_CMD_DO_SET_MODE, GUIDED)


@pytest.mark.parametrize("mode,armed,stopped_by", [
    (mode, armed, by) for by in ("kill", "term") for mode, armed in ((MANUAL, False), (HOLD, True), (GUIDED, False),
                                                                     (MANUAL, True))
    if (mode, armed, by) not in ((HOLD, True, "term"), (GUIDED, True, "kill"))] + [
    # GUIDED from the service's own HOLD: a ground station's "guided" (and its "fly to here")
    (GUIDED, True, "term")])   # (HOLD after a SIGTERM, GUIDED after a kill: what it left; the next test)
def test_a_change_made_while_the_service_was_down_is_the_operators(tmp_path, mode, armed, stopped_by):
    rig = _driven(tmp_path)
    if stopped_by == "term":   # SIGTERM: its own HOLD (on_complete) sent and journaled first
        rig.core.shutdown()
        assert _modes_sent(rig, 1)[-1] == (mavlink2.MAV_CMD_DO_SET_MODE, HOLD)
    again = _restart(rig, tmp_path)
    try:
        _heard(again, 1, mode, armed)
        vs = again.core.vehicles[1]
        assert vs.control == "paused-by-operator", (vs.link, vs.control)
        assert f"(mode {mode}, armed {armed})" in vs.control_reason and "while the service was down" in \
            vs.control_reason, vs.control_reason
        # GUIDED found after its own HOLD was entered by someone, not left
        assert vs.control_reason.startswith("entered GUIDED" if (mode, stopped_by) == (GUIDED, "term") else
                                            "left GUIDED/armed"), vs.control_reason
        assert again.out.sent == []   # no mode, no arm, no target, no request
        health = again.core.health(worker_alive=True)
        assert health["vehicles_paused_by_operator"] == [1]
        assert again.core.mission_status()["paused_by_operator"] == {1: vs.control_reason}
        # the explicit resume hands it back
        assert again.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
        want = [] if (mode, armed) == (GUIDED, True) else [SET_GUIDED] if mode != GUIDED else \
            [(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)]
        assert _modes_sent(again, 1) == want
        if not want:   # already GUIDED and armed: ready at once, driven again
            assert vs.link == "ready" and vs.control == "service"
    finally:
        again.journal.close()


@pytest.mark.parametrize("stopped_by", ["kill", "term"])
def test_what_the_service_left_the_vehicle_in_is_taken_back_after_a_restart(tmp_path, stopped_by):
    """Still GUIDED and armed after a kill, or in the service's own HOLD after a SIGTERM: the
    restarted service drives it again, no operator."""
    rig = _driven(tmp_path)
    if stopped_by == "term":
        rig.core.shutdown()
    again = _restart(rig, tmp_path)
    try:
        mode = HOLD if stopped_by == "term" else GUIDED
        _heard(again, 1, mode, True, seconds=1.0)
        vs = again.core.vehicles[1]
        assert vs.control == "service", vs.control_reason
        assert set(_modes_sent(again, 1)) == ({SET_GUIDED} if stopped_by == "term" else set())   # (retried)
        _heard(again, 1, GUIDED, True, seconds=1.0)
        assert vs.link == "ready" and vs.control == "service"
    finally:
        again.journal.close()


def test_a_guided_the_service_asked_for_just_before_a_crash_is_taken_for_the_operators(tmp_path):
    """After its own HOLD (a stop) a resume asks for GUIDED; the service dies before a
    heartbeat shows it, so the journal ends at its own HOLD. GUIDED found after the restart
    may be its own request's or an operator's made while it was down: the restart takes the
    side where a human wins (paused by its operator, one resume hands it back), not the one
    where it would drive a vehicle a human has (docs/reliability.md#restarts)."""
    rig = _driven(tmp_path)
    assert rig.core.request("mission", b'{"command": "stop"}')["ok"]
    _heard(rig, 1, HOLD, True, seconds=1.0)   # its own HOLD shows
    assert rig.core.request("mission", b'{"command": "resume"}')["ok"]
    rig.now += 1.5
    rig.core.tick(rig.now)
    assert _modes_sent(rig, 1)[-1] == SET_GUIDED and rig.core.vehicles[1].guided_asked
    again = _restart(rig, tmp_path)
    try:
        _heard(again, 1, GUIDED, True, seconds=1.0)
        vs = again.core.vehicles[1]
        assert vs.control == "paused-by-operator" and "while the service was down" in vs.control_reason, vs
        assert again.out.sent == []
        assert again.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
        assert vs.control == "service" and vs.link == "ready"
    finally:
        again.journal.close()


@pytest.mark.parametrize("mode,armed,auto,words,resumed", [
    # its GCS failsafe, said as Rover says it once the service's heartbeat reaches it again,
    # and the setting lets the service take it back
    (HOLD, True, True, "GCS Failsafe Cleared", True),
    (HOLD, True, False, "GCS Failsafe Cleared", False),   # the same without the setting: its operator's
    # no word of a failsafe: a station's HOLD made while the service was down looks the same
    (HOLD, True, True, None, False),
    (HOLD, True, True, "Throttle Failsafe", False),       # its RC link's failsafe, not the service's link's
    (MANUAL, True, True, "GCS Failsafe Cleared", False),  # a pilot's mode is no failsafe's, whatever the setting
    (HOLD, False, True, "GCS Failsafe Cleared", False),   # nor is a disarm
])
def test_the_vehicles_own_failsafe_across_a_restart_follows_auto_resume(tmp_path, mode, armed, auto, words, resumed):
    cfg = {"auto_resume_after_own_failsafe": auto}
    rig = _driven(tmp_path, **cfg)
    again = _restart(rig, tmp_path, **cfg)
    try:
        _heard(again, 1, mode, armed, seconds=1.0)
        if words is not None:
            again.msg(1, again.mav[1].statustext_encode(mavlink2.MAV_SEVERITY_INFO, words.encode()))
        _heard(again, 1, mode, armed, seconds=again.config.heartbeat_timeout + 1.0)
        vs = again.core.vehicles[1]
        assert (vs.control == "service") == resumed, vs.control_reason
        assert set(_modes_sent(again, 1)) == ({SET_GUIDED} if resumed else set())
    finally:
        again.journal.close()


def _station_hold(rig: Rovers, v: int = 1) -> None:
    """A station's (system 255) HOLD on ``v``'s command key, as the service hears it."""
    station = mavlink2.MAVLink(None, 255, 190)
    hold = station.command_long_encode(v, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, HOLD, 0, 0, 0, 0, 0)
    rig.core.handover.other_station(v, mavlink2.MAVLink(None, 0, 0).parse_buffer(bytes(hold.pack(station)))[0])


def _said(rig: Rovers, text: str, v: int = 1) -> None:
    rig.msg(v, rig.mav[v].statustext_encode(mavlink2.MAV_SEVERITY_INFO, text.encode()))


def _gcs_failsafe_said(rig: Rovers, mode: int = HOLD, armed: bool = True) -> None:
    """Vehicle 1 heard in ``mode`` after a restart, saying "GCS Failsafe Cleared" (as Rover
    does once the service's heartbeat reaches it again), then heard on past the wait for
    those words (heartbeat_timeout)."""
    _heard(rig, 1, mode, armed, seconds=1.0)
    _said(rig, "GCS Failsafe Cleared")
    _heard(rig, 1, mode, armed, seconds=rig.config.heartbeat_timeout + 1.0)


@pytest.mark.parametrize("station", [True, False])
def test_a_failsafe_after_an_outage_that_began_before_a_restart_is_the_humans(tmp_path, station):
    """``auto_resume_after_own_failsafe``: the vehicle's link lost (journaled: a ``lost`` link
    fact), a station's HOLD heard on its command key meanwhile (evidence that lives in memory
    only) or not, then the service restarted: what the first process heard of the outage is
    gone, so the HOLD, armed, found after the restart is the human's whatever the vehicle says
    (before: taken back, GUIDED sent over the station's HOLD). One resume hands it back."""
    from robustloc.service.failsafe_watch import LOST_BEFORE_RESTART, NOT_RESUMED

    cfg = {"auto_resume_after_own_failsafe": True}
    rig = _driven(tmp_path, **cfg)
    rig.now += 10.0
    rig.core.tick(rig.now)
    assert rig.core.vehicles[1].link == "lost"
    if station:
        _station_hold(rig)
        assert rig.core.vehicles[1].control == "service"   # no takeover while lost: evidence for its return
    facts = [e.payload for e in rig.journal.events(("control",))]
    assert facts[-1]["link"] == "lost" and facts[-1]["reason"].startswith("heartbeat lost for"), facts[-1]
    again = _restart(rig, tmp_path, **cfg)
    try:
        vs = again.core.vehicles[1]
        assert vs.lost_at_restart and vs.left_as == (GUIDED, True)
        _gcs_failsafe_said(again)
        assert vs.control == "paused-by-operator", (vs.control, vs.failsafe)
        assert vs.control_reason.endswith(NOT_RESUMED + LOST_BEFORE_RESTART), vs.control_reason
        assert "while the service was down" in vs.control_reason
        assert _modes_sent(again, 1) == []
        assert again.core.health(worker_alive=True)["not_resumed"] == {1: LOST_BEFORE_RESTART}
        assert again.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
        assert _modes_sent(again, 1) == [SET_GUIDED]
    finally:
        again.journal.close()


def test_a_lost_link_that_came_back_before_a_restart_leaves_the_failsafe_rule_as_it_was(tmp_path):
    """The ``lost`` fact holds only until the vehicle is ready again (journaled ``ready``): a
    link lost and back before the restart, then the vehicle's own GCS failsafe while the
    service was down, is taken back as after any restart (its words, its parameters read)."""
    cfg = {"auto_resume_after_own_failsafe": True}
    rig = _driven(tmp_path, **cfg)
    rig.now += 10.0
    rig.core.tick(rig.now)
    assert rig.core.vehicles[1].link == "lost"
    _heard(rig, 1, GUIDED, True, seconds=2.0)
    assert rig.core.vehicles[1].link == "ready"
    assert [e.payload["link"] for e in rig.journal.events(("control",))][-2:] == ["lost", "ready"]
    again = _restart(rig, tmp_path, **cfg)
    try:
        vs = again.core.vehicles[1]
        assert not vs.lost_at_restart
        _gcs_failsafe_said(again)
        assert vs.control == "service", vs.control_reason
        assert set(_modes_sent(again, 1)) == {SET_GUIDED}
    finally:
        again.journal.close()


@pytest.mark.parametrize("after", ["another-station", "unanswered"])
def test_a_restarted_service_reads_the_failsafe_parameters_afresh_before_any_take_back(tmp_path, after):
    """The failsafe parameters (SYSID_MYGCS, FS_ACTION) and the wait for the vehicle's words
    live in memory only: a restarted service reads the parameters again (PARAM_REQUEST_READ
    after its start, although the first process had them) and takes nothing back on what it
    has not read. SYSID_MYGCS changed to a station's while it was down: the HOLD is the
    human's (another station's link); no answer at all: nothing sent but the reads, then
    the human's once they are spent."""
    cfg = {"auto_resume_after_own_failsafe": True}
    rig = _driven(tmp_path, **cfg)
    assert rig.core.vehicles[1].failsafe.station == rig.config.system_id   # read by the first process
    again = _restart(rig, tmp_path, **cfg)
    if after == "another-station":
        again.params[1]["SYSID_MYGCS"] = 255.0
    else:
        again.params[1] = {}
    try:
        vs = again.core.vehicles[1]
        assert vs.failsafe.station is None and vs.failsafe.reads == 0
        _gcs_failsafe_said(again)
        reads = [m.param_id for vv, m in again.out.sent if m.get_type() == "PARAM_REQUEST_READ"]
        assert "SYSID_MYGCS" in reads and "FS_ACTION" in reads, reads
        assert vs.control == "paused-by-operator", (vs.control, vs.failsafe)
        assert ("watches system 255" if after == "another-station" else "not known") in vs.control_reason, \
            vs.control_reason
        assert _modes_sent(again, 1) == []
        assert {m.get_type() for _v, m in again.out.sent} <= {"PARAM_REQUEST_READ", "HEARTBEAT"}, \
            {m.get_type() for _v, m in again.out.sent}
    finally:
        again.journal.close()


@pytest.mark.parametrize("auto", [True, False])
def test_a_pilots_change_after_a_lost_link_is_the_operators_whatever_auto_resume(tmp_path, auto):
    """The same rule live (one home): MANUAL seen when the heartbeat comes back."""
    rig = _driven(tmp_path, auto_resume_after_own_failsafe=auto)
    try:
        rig.now += 10.0
        rig.core.tick(rig.now)
        assert rig.core.vehicles[1].link == "lost"
        n = len(rig.out.sent)
        _heard(rig, 1, MANUAL, True, seconds=2.0)
        vs = rig.core.vehicles[1]
        assert vs.control == "paused-by-operator" and "while its link was lost" in vs.control_reason
        assert rig.out.sent[n:] == []
    finally:
        rig.journal.close()


@pytest.mark.parametrize("hold_after,taken_after,own", [
    # the worker stalls right after the heartbeat that brings the link back arrived, then takes
    # it and what queued meanwhile at once: a HOLD that arrived past the window is an operator's
    ("past", "stall", False),
    # the HOLD arrived within the window but a stalled worker takes it past it: the own failsafe
    ("within", "stall_after", True),
    ("within", "at_once", True),
    ("past", "at_once", False),
])
def test_the_own_failsafe_window_counts_from_the_heartbeats_arrivals_not_from_a_stalled_worker(
        tmp_path, hold_after, taken_after, own):
    """``auto_resume_after_own_failsafe``: a failsafe's HOLD (armed) is the vehicle's own only
    within 2 x heartbeat_timeout s of the heartbeat that brought its link back, counted between
    the two heartbeats' arrivals (the transport's stamps), not between when a worker that
    stalled took them."""
    rig = _driven(tmp_path, auto_resume_after_own_failsafe=True)
    try:
        vs, window = rig.core.vehicles[1], 2.0 * rig.config.heartbeat_timeout
        rig.now += 10.0
        rig.core.tick(rig.now)
        assert vs.link == "lost"

        def heartbeat(mode: int, arrived: float) -> None:
            m = rig.mav[1].heartbeat_encode(10, 3, 1 | 128, mode, 4)
            rig.core.handle_mavlink(1, _frame(rig, 1, m), rig.now, arrived=arrived)

        t0 = rig.now   # the heartbeat that brings the link back arrives; 1 Hz after it
        hold_at = t0 + (window + 1.0 if hold_after == "past" else window - 1.0)
        arrivals = [t0 + k for k in range(int(hold_at - t0))]
        if taken_after != "stall":   # each taken as it comes, up to the HOLD
            for a in arrivals:
                rig.now = a
                heartbeat(GUIDED, a)
            arrivals = []
        rig.now = hold_at + (window + 2.0 if taken_after == "stall_after" else 0.0)
        if taken_after == "stall":
            rig.now = hold_at + 0.5   # all of them at once, the first window + 1.5 s late
        for a in arrivals:
            heartbeat(GUIDED, a)
        assert vs.link == "configuring" and vs.control == "service"
        heartbeat(HOLD, hold_at)
        # Rover's "GCS Failsafe Cleared" right after it (the vehicle's words of its failsafe)
        m = rig.mav[1].statustext_encode(mavlink2.MAV_SEVERITY_INFO, b"GCS Failsafe Cleared")
        rig.core.handle_mavlink(1, _frame(rig, 1, m), rig.now, arrived=hold_at + 0.1)
        assert (vs.control == "service") == own, (vs.control, vs.control_reason, vs.back_wall, t0)
        assert vs.failsafe.wait is None
        if not own:
            # no longer "while its link was lost": the link had been back for longer than the window
            assert vs.control_reason == "left GUIDED/armed (mode 4, armed True) without a command of the service", \
                vs.control_reason
    finally:
        rig.journal.close()


@pytest.mark.parametrize("mode,armed,taken", [(MANUAL, True, False), (HOLD, True, False), (MANUAL, False, True),
                                              (HOLD, False, True), (GUIDED, True, True)])
def test_a_vehicle_armed_in_a_pilots_mode_when_first_heard_is_its_operators(tmp_path, mode, armed, taken):
    rig = Rovers(tmp_path, vehicles=(1,), heard=False)
    try:
        _heard(rig, 1, mode, armed, seconds=3.0)
        vs = rig.core.vehicles[1]
        assert rig.core.mission == "running"   # autostart
        if taken:
            assert vs.control == "service"
            assert _modes_sent(rig, 1)[:1] == ([] if mode == GUIDED else [SET_GUIDED])
            return
        assert vs.control == "paused-by-operator"
        assert vs.control_reason == f"armed in mode {mode} when first heard: armed by someone else, not by the service"
        assert rig.out.sent == []
        assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
        assert _modes_sent(rig, 1) == [SET_GUIDED]
    finally:
        rig.journal.close()


@pytest.mark.parametrize("autostart", [True, False])
def test_a_vehicle_a_pilot_arms_in_a_pilots_mode_after_it_was_first_heard_is_its_operators(tmp_path, autostart):
    """First heard disarmed in MANUAL (the service would configure it), then armed by a pilot
    in MANUAL: the service never arms outside GUIDED, so the vehicle is its operator's, with
    or without a mission running; no GUIDED goes to it afterwards."""
    rig = Rovers(tmp_path, vehicles=(1,), heard=False, autostart=autostart)
    try:
        _heard(rig, 1, MANUAL, False, seconds=1.0)
        vs = rig.core.vehicles[1]
        assert vs.control == "service"
        _heard(rig, 1, MANUAL, True, seconds=1.0)
        assert vs.control == "paused-by-operator"
        assert vs.control_reason == f"armed in mode {MANUAL} without a command of the service"
        n = len(_modes_sent(rig, 1))
        if not autostart:
            assert rig.core.request("mission", b'{"command": "start"}')["ok"]
        _heard(rig, 1, MANUAL, True, seconds=3.0)
        assert len(_modes_sent(rig, 1)) == n       # nothing more to a vehicle a pilot drives
    finally:
        rig.journal.close()


def test_a_reboot_is_journaled_and_a_restart_keeps_the_vehicle_out(tmp_path):
    rig = _driven(tmp_path)
    rig.reboot(1)
    assert rig.core.mission == "stopped"
    with_stop = [(e.kind, e.payload) for e in rig.journal.events(("control", "mission"))][-2:]
    assert [k for k, _p in with_stop] == ["control", "mission"] and with_stop[0][1]["link"] == "rebooted"
    rig.journal.close()
    # one transaction: the two rows share the writer's commit
    with Journal(rig.config.journal) as j:
        walls = [e.wall for e in j.events(("control", "mission"))][-2:]
    assert walls[0] == walls[1]
    rig.journal = Journal(rig.config.journal)
    again = _restart(rig, tmp_path)
    again.t_ms[1] = 90_000   # its new clock is now past the old one (60 s)
    try:
        assert again.t_ms[1] / 1000 > again.core.vehicles[1].newest_time
        _heard(again, 1, MANUAL, False)
        vs = again.core.vehicles[1]
        assert vs.link == "rebooted" and vs.phase == "out" and again.out.sent == []
        health = again.core.health(worker_alive=True)
        assert health["status"] == "degraded" and health["vehicles_rebooted"] == [1]
        assert "vehicle 1: rebooted, out of the mission" in health["reasons"]
        for command in (b'{"command": "start"}', b'{"command": "resume"}', b'{"command": "resume", "vehicle": 1}'):
            reply = again.core.request("mission", command)
            assert reply["ok"] is False and "rebooted" in reply["error"], reply
        n_poses = len(vs.pose_times)
        _heard(again, 1, GUIDED, True)   # even armed in GUIDED by someone: no new pose, no command
        assert len(vs.pose_times) == n_poses and again.out.sent == [] and again.core.mission == "stopped"
    finally:
        again.journal.close()


def test_in_a_fleet_the_rebooted_vehicle_stays_out_after_a_restart_and_the_other_goes_on(tmp_path):
    rig = _driven(tmp_path, vehicles=(1, 2))
    rig.reboot(2, others=(1,))
    assert rig.core.mission == "running"
    again = _restart(rig, tmp_path)
    again.t_ms[2] = 90_000   # its new clock is now past the old one (60 s)
    try:
        for _ in range(4):
            again.heartbeat(1)
            _heard(again, 2, MANUAL, False, seconds=0.5)
        assert again.core.vehicles[2].link == "rebooted"
        reply = again.core.request("mission", b'{"command": "resume", "vehicle": 2}')
        assert reply["ok"] is False and "vehicle 2: it rebooted" in reply["error"], reply
        steps = again.core.vehicles[1].steps
        again.report(1)   # its destination is the service's: driven again
        for _ in range(3):
            again.step(1)
        assert again.core.vehicles[1].steps == steps + 3
        assert [m for v, m in again.out.sent if v == 2] == []
    finally:
        again.journal.close()


@pytest.mark.parametrize("taken", ["before", "after"])
def test_a_bearing_taken_while_the_operator_has_the_vehicle_is_kept_and_completes_no_step(tmp_path, taken):
    """The vehicle arrives at the service's target and its operator takes it (MANUAL) before
    the step's bearing came. A bearing taken by then (its time at the takeover: the step's,
    delivered late) completes the step; one taken after it is kept (journaled, in the
    estimate) but completes nothing: the operator may have driven it off, and no step is the
    operator's. Either way nothing is sent to it, and the resume plans from where it is."""
    rig = _driven(tmp_path)
    try:
        vs, c = rig.core.vehicles[1], rig.core.counters
        rig.t_ms[1] += 100
        rig.now += 0.05
        rig.position(1)   # at the target
        assert vs.phase == "awaiting-bearing"
        arrived_ms, steps, used = rig.t_ms[1], vs.steps, vs.bearings_used
        rig.heartbeat(1, MANUAL, True)
        assert vs.control == "paused-by-operator", vs.control_reason
        if taken == "after":   # the operator drove it 3 m off, where the sensor took a bearing
            rig.pos[1] = (rig.pos[1][0] + 3.0, rig.pos[1][1])
            for _ in range(4):
                rig.t_ms[1] += 250
                rig.now += 0.25
                rig.position(1)
                rig.core.tick(rig.now)
        sent = len(rig.out.sent)
        t = (arrived_ms if taken == "before" else rig.t_ms[1]) / 1000
        x, y = vs.belief_at(t)
        rig.core.handle_bearing_payload(1, Bearing(vehicle=1, time=t, azimuth=math.atan2(1 - y, -x), frame="world",
                                                   sigma=0.1).to_bytes(), rig.now)
        rig.core.tick(rig.now)
        assert vs.bearings_used == used + 1 and c["bearing.accepted"] == used + 1   # kept, whoever had it
        with Journal(rig.config.journal) as j:
            completes = [e.payload["completes_step"] for e in j.events(("bearing",))][-1]
        assert completes == (taken == "before") and vs.steps == steps + (taken == "before")
        assert vs.phase == ("idle" if taken == "before" else "awaiting-bearing"), vs.phase
        assert rig.out.sent[sent:] == []   # nothing to the operator's vehicle
        assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
        assert (vs.phase, vs.target, vs.steps) == ("idle", None, steps + (taken == "before"))   # the step given up
        _heard(rig, 1, MANUAL, True, seconds=1.0)   # its clock goes on: GUIDED asked
        assert SET_GUIDED in _modes_sent(rig, 1)[-1:]
        _heard(rig, 1, GUIDED, True, seconds=1.0)   # its GUIDED shows: planned from where it is
        assert vs.phase == "moving" and vs.steps == steps + (taken == "before"), (vs.phase, vs.control_reason)
        step = rig.core.mission_model.step
        assert math.dist(vs.target, rig.pos[1]) == pytest.approx(step, abs=1e-5)
    finally:
        rig.journal.close()


@pytest.mark.parametrize("when,completes", [(0.25, False), (0.0, True)])
def test_a_takeover_that_looked_like_a_boot_is_taken_at_its_heartbeat_not_when_its_clock_showed_no_reboot(
        tmp_path, when, completes):
    """At the service's target, awaiting its bearing, the vehicle's heartbeat falls silent
    2 s, then shows MANUAL, disarmed (a boot's look): nothing is decided until a telemetry
    sample in order shows its clock went on, 0.5 s of its clock later. The takeover is
    then its operator's, taken at that heartbeat: a bearing of 0.25 s after it (before the
    sample that judged it) completes no step; the step's own, taken at the arrival, does."""
    rig = _driven(tmp_path)
    try:
        vs = rig.core.vehicles[1]
        rig.t_ms[1] += 100
        rig.now += 0.05
        rig.position(1)   # at the target
        assert vs.phase == "awaiting-bearing"
        at, steps = rig.t_ms[1], vs.steps
        rig.now += 2.0   # its heartbeat silent (not yet lost)
        rig.t_ms[1] += 2000   # its clock runs through the silence (a live vehicle's does)
        rig.heartbeat(1, MANUAL, False)
        assert vs.boot_like is not None and vs.control == "service"
        rig.t_ms[1] += 500
        rig.now += 0.5
        rig.position(1)   # its clock went on: no reboot, its operator's
        assert vs.boot_like is None and vs.control == "paused-by-operator", vs.control_reason
        x, y = rig.pos[1]
        t = at / 1000 + when
        rig.core.handle_bearing_payload(1, Bearing(vehicle=1, time=t, azimuth=math.atan2(1 - y, -x),
                                                   frame="world", sigma=0.1).to_bytes(), rig.now)
        rig.core.tick(rig.now)
        with Journal(rig.config.journal) as j:
            last = [e.payload for e in j.events(("bearing",))][-1]
        assert (last["time"], last["completes_step"]) == (pytest.approx(t), completes), last
        assert vs.steps == steps + completes
    finally:
        rig.journal.close()


def test_a_vehicle_handed_back_with_a_bearing_of_its_own_waiting_is_planned_on_that_bearing(tmp_path):
    """Its operator drove it 3 m off and hands it back; a bearing it took there is staged
    (not yet in the estimate) when its GUIDED shows: the plan waits for the update that
    applies the bearing (the worker's next flush), so it is scored on it, not on the
    estimate without it; the update's planning sample is journaled with it (a restart
    makes the same plan)."""
    rig = _driven(tmp_path, steps=30)   # the source estimated: the rule plans (no fallback)
    try:
        vs, core = rig.core.vehicles[1], rig.core
        rig.heartbeat(1, MANUAL, True)
        assert vs.control == "paused-by-operator", vs.control_reason
        rig.pos[1] = (rig.pos[1][0] + 3.0, rig.pos[1][1])
        _heard(rig, 1, MANUAL, True, seconds=1.0)
        assert core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
        _heard(rig, 1, MANUAL, True, seconds=1.0)   # its clock goes on: GUIDED asked
        assert SET_GUIDED in _modes_sent(rig, 1)[-1:]
        x, y = rig.pos[1]
        n, targets = len(core.est.bearings), core.counters["command.target"]
        core.handle_bearing_payload(1, Bearing(vehicle=1, time=rig.t_ms[1] / 1000, azimuth=math.atan2(1 - y, -x),
                                               frame="world", sigma=0.1).to_bytes(), rig.now)
        rig.heartbeat(1, GUIDED, True)   # ready, before the worker's next flush
        assert vs.link == "ready" and len(core.est.bearings) == n
        assert (vs.phase, core.counters["command.target"]) == ("idle", targets), "planned without its bearing"
        core.tick(rig.now)   # the update applies the bearing, then plans
        assert len(core.est.bearings) == n + 1 and vs.phase == "moving"
        assert core.counters["command.target"] == targets + 1
        from_there, _from_pose = rule_headings_from_where_it_is(core, vs)
        assert vs.heading == pytest.approx(from_there, abs=1e-9), (vs.heading, from_there)
        with Journal(rig.config.journal) as j:
            update = [e.payload for e in j.events(("update",))][-1]
        assert "1" in update.get("plan_from", {}), update   # a restart replans it from the same sample
    finally:
        rig.journal.close()


def test_in_a_fleet_the_others_are_not_planned_on_the_move_of_a_vehicle_its_operator_has(tmp_path):
    """Vehicle 2 is taken on its way to its target (MANUAL): that move is no longer the
    service's (no arrival, no step; given up at the resume), so vehicle 1's next plan does
    not count on a bearing to be taken there (the decision rule's pending moves: only
    those of vehicles the service drives)."""
    rig = _driven(tmp_path, vehicles=(1, 2), steps=15)   # the source estimated: the rule plans
    try:
        core = rig.core
        one, two = core.vehicles[1], core.vehicles[2]
        assert two.phase == "moving" and two.target is not None
        rig.heartbeat(2, MANUAL, True)
        assert two.control == "paused-by-operator", two.control_reason
        rig.step(1)
        assert one.phase == "moving" and core.last_plan[1].criterion and not core.last_plan[1].criterion.startswith(
            "fallback"), core.last_plan[1]
        c, sc = core.config, core.mission_model
        rule = parse_rule(c.criterion, guard=c.guard, candidates=c.candidates, refine=c.refine)

        def decision(pending):   # vehicle 1's decision on the estimate it was planned on
            know = knowledge_from_estimator(core.est, core.snapshot, 1, rule, step=core._step(),
                                            motion=sc.motion_noise, bearing_std=sc.bearing_std,
                                            model_sigma=sc.model_sigma, pending=pending,
                                            moved=core.decisions.moved_since_pose(one))
            return next_heading(know, rule)

        alone, beside = decision([]), decision([two.target])
        assert alone.score != pytest.approx(beside.score, rel=1e-9)   # the test tells the two apart
        plan = core.last_plan[1]
        assert (plan.heading, plan.score) == (pytest.approx(alone.heading, abs=1e-12),
                                              pytest.approx(alone.score, rel=1e-12)), (plan, alone, beside)
    finally:
        rig.journal.close()


def test_resume_with_a_vehicle_hands_back_that_vehicle_alone(tmp_path):
    rig = _driven(tmp_path, vehicles=(1, 2), steps=2)
    core = rig.core
    try:
        for command, state in ((b'{"command": "stop"}', "stopped"), (b'{"command": "pause"}', "paused")):
            assert core.request("mission", b'{"command": "start"}')["ok"]
            assert core.request("mission", command)["ok"]
            n = len(rig.out.sent)
            reply = core.request("mission", b'{"command": "resume", "vehicle": 2}')
            assert reply == {"ok": False, "error": f'cannot resume vehicle 2: the mission is {state}; send '
                                                   '{"command": "resume"} (or "start") for the mission first, '
                                                   'then this vehicle'}
            assert core.mission == state and rig.out.sent[n:] == []
        assert core.request("mission", b'{"command": "resume"}')["ok"]
        for v in (1, 2):
            rig.heartbeat(v, MANUAL, armed=True)   # both taken by their operators
        assert [core.vehicles[v].control for v in (1, 2)] == ["paused-by-operator"] * 2
        n = len(rig.out.sent)
        reply = core.request("mission", b'{"command": "resume", "vehicle": 2}')
        assert reply["ok"] and reply["mission"]["paused_by_operator"] == {1: core.vehicles[1].control_reason}
        assert [core.vehicles[v].control for v in (1, 2)] == ["paused-by-operator", "service"]
        for _ in range(4):   # (the stop's own HOLD, never shown, is waited for heartbeat_timeout s first)
            rig.now += 1.5
            for v in (1, 2):
                rig.heartbeat(v, MANUAL, armed=True)
            core.tick(rig.now)
        assert {v for v, _m in rig.out.sent[n:]} == {2} and SET_GUIDED in _modes_sent(rig, 2)
        with pytest.raises(ConfigError, match="unknown vehicle 3"):
            core.mission_command("resume", 3)
    finally:
        rig.journal.close()


@pytest.mark.parametrize("mode,armed", [(GUIDED, True), (MANUAL, True), (HOLD, False)])
def test_a_change_made_while_the_mission_is_stopped_is_the_operators_at_the_next_resume(tmp_path, mode, armed):
    """Stopped: the service's own HOLD. A ground station then takes the vehicle (its
    "guided" and "fly to here" too: GUIDED is the service's only when it asked for it); a
    mission-wide resume leaves it alone, and the journal says whose it is, not "ready"."""
    rig = _driven(tmp_path)
    try:
        core, vs = rig.core, rig.core.vehicles[1]
        core.mission_command("stop")
        _heard(rig, 1, HOLD, True, seconds=1.0)   # its own HOLD shows
        assert vs.control == "service"
        sent = len(rig.out.sent)
        _heard(rig, 1, mode, armed, seconds=1.0)   # the operator's change, while stopped
        assert vs.control == "paused-by-operator" and f"(mode {mode}, armed {armed})" in vs.control_reason
        assert core.mission_command("resume")["state"] == "running"
        _heard(rig, 1, mode, armed, seconds=3.0)
        assert rig.out.sent[sent:] == [], [m.get_type() for _v, m in rig.out.sent[sent:]]   # nothing sent
        facts = [e.payload for e in rig.journal.events(("control",))]
        assert facts[-1]["control"] == "paused-by-operator" and "link" not in facts[-1], facts[-1]
    finally:
        rig.journal.close()


def test_a_stop_and_resume_without_an_operator_drives_the_vehicle_again(tmp_path):
    """The GUIDED the service asks for after a resume is its own: ready, driven."""
    rig = _driven(tmp_path)
    try:
        core, vs = rig.core, rig.core.vehicles[1]
        core.mission_command("stop")
        _heard(rig, 1, HOLD, True, seconds=1.0)
        core.mission_command("resume")
        _heard(rig, 1, HOLD, True, seconds=1.5)
        assert SET_GUIDED in _modes_sent(rig, 1)[-2:]
        _heard(rig, 1, GUIDED, True, seconds=1.0)
        assert vs.control == "service" and vs.link == "ready", vs.control_reason
        rig.step(1)   # and driven: its next target
        assert vs.control == "service" and vs.phase == "moving"
    finally:
        rig.journal.close()


def _lose_link(rig: Rovers, v: int = 1) -> None:
    """No heartbeat for longer than heartbeat_timeout: the vehicle is lost."""
    for _ in range(8):
        rig.now += 0.5
        rig.core.tick(rig.now)
    assert rig.core.vehicles[v].link == "lost"


def _targets(rig: Rovers, v: int = 1) -> int:
    return sum(1 for vv, m in rig.out.sent if vv == v and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")


def _report(rig: Rovers, v: int, x: float, y: float) -> None:
    rig.msg(v, rig.mav[v].position_target_local_ned_encode(rig.t_ms[v], 1, 3580, x, y, 0, 0, 0, 0, 0, 0, 0, 0, 0))


@pytest.mark.parametrize("outage", ["lost link", "restart"])
def test_after_an_outage_no_target_goes_before_the_vehicle_reports_its_destination(tmp_path, outage):
    """Still GUIDED and armed after its link was lost or the service was down: an operator's
    "fly to here" made meanwhile (over the station's own link) is seen in the destination
    the vehicle reports, before any target of the service would overwrite it."""
    rig = _driven(tmp_path)
    if outage == "lost link":
        _lose_link(rig)
    else:
        rig = _restart(rig, tmp_path)
    try:
        vs, sent = rig.core.vehicles[1], _targets(rig)
        _heard(rig, 1, GUIDED, True, seconds=2.0)   # back: heartbeat and telemetry, no report yet
        assert vs.link == "ready" and vs.reports.gate is not None
        assert _targets(rig) == sent and rig.core.counters["vehicle.target_report_awaited"] == 1
        _report(rig, 1, 40.0, -60.0)                # the operator's destination
        assert vs.control == "paused-by-operator" and "(40.00, -60.00) m the service did not send" in \
            vs.control_reason, vs.control_reason
        _heard(rig, 1, GUIDED, True, seconds=5.0)
        assert _targets(rig) == sent                # nothing overwrote it
    finally:
        rig.journal.close()


@pytest.mark.parametrize("reported", [True, False])
def test_after_a_lost_link_the_service_drives_on_once_its_own_destination_is_reported_or_none_comes(
        tmp_path, reported):
    rig = _driven(tmp_path)
    try:
        vs = rig.core.vehicles[1]
        _lose_link(rig)
        sent = _targets(rig)
        rig.heartbeat(1)
        if reported:   # its destination is the service's own: on at once
            rig.report(1)
            assert vs.reports.gate is None
        else:          # no report (SRn_EXT_STAT 0): on after heartbeat_timeout, as before
            _heard(rig, 1, GUIDED, True, seconds=rig.config.heartbeat_timeout + 1.0)
            assert vs.reports.gate is None and rig.core.counters["vehicle.no_target_report"] == 1
        assert vs.control == "service"
        steps = vs.steps
        for _ in range(3):
            rig.step(1)
        assert vs.steps >= steps + 2 and _targets(rig) > sent
    finally:
        rig.journal.close()


@pytest.mark.parametrize("after", ["none", "its own"])
def test_a_vehicle_that_reported_its_destination_and_reports_none_after_a_lost_link_is_its_operators(
        tmp_path, after):
    """Rover enters GUIDED stopped, with no destination to report: a vehicle that streamed
    its destination before its link was lost and reports none once it is back had its GUIDED
    entered again meanwhile (a ground station's MANUAL, then GUIDED, unheard): paused by its
    operator, no target sent. One that reports the service's destination goes on."""
    rig = _driven(tmp_path)
    try:
        vs = rig.core.vehicles[1]
        rig.report(1)   # it streams its destination (SRn_EXT_STAT > 0)
        assert vs.control == "service"
        _lose_link(rig)
        sent = _targets(rig)
        _heard(rig, 1, GUIDED, True, seconds=1.0)
        assert vs.reports.gate is not None
        if after == "its own":
            rig.report(1)
        _heard(rig, 1, GUIDED, True, seconds=rig.config.heartbeat_timeout + 1.0)
        if after == "none":
            assert vs.control == "paused-by-operator" and "reports no destination" in vs.control_reason, \
                vs.control_reason
            assert _targets(rig) == sent and rig.core.counters["vehicle.destination_cleared"] == 1
            assert rig.core.health(worker_alive=True)["vehicles_paused_by_operator"] == [1]
        else:
            assert vs.control == "service" and rig.core.counters["vehicle.destination_cleared"] == 0
            rig.step(1)
            assert _targets(rig) > sent
    finally:
        rig.journal.close()


@pytest.mark.parametrize("reported", [True, False])
def test_the_wait_for_a_report_after_a_lost_link_ends_by_the_arrivals_not_by_a_stalled_worker(tmp_path, reported):
    """Back from a lost link (a vehicle that streams its destination), the worker stalls
    longer than the wait (heartbeat_timeout) right after it took the heartbeat that brought
    the link back, then takes what queued meanwhile, in order: the 1 Hz heartbeats and
    telemetry, and the vehicle's report 0.5 s after that heartbeat. The report arrived within
    the wait: the vehicle is the service's and its target goes again, not paused as its
    operator's by a wait counted on the stalled worker's clock. Without the report
    (``reported`` False) the wait ends with the first input taken that arrived after it: its
    operator's, as without a stall."""
    rig = _driven(tmp_path)
    try:
        vs, c = rig.core.vehicles[1], rig.core.counters
        x, y = rig.pos[1]
        rig.pos[1] = (x - 3.0, y)   # on its way: not yet at its target
        rig.report(1)   # it streams its destination (SRn_EXT_STAT > 0)
        _lose_link(rig)
        sent, timeout = _targets(rig), rig.config.heartbeat_timeout
        tx, ty = vs.target
        t0, ms0 = rig.now, rig.t_ms[1]

        def heartbeat():
            return rig.mav[1].heartbeat_encode(10, 3, 1 | 128, GUIDED, 4)

        def position(dt: float):
            return rig.mav[1].local_position_ned_encode(ms0 + int(1000 * dt), *rig.pos[1], 0, 0, 0, 0)

        rig.core.handle_mavlink(1, _frame(rig, 1, heartbeat()), t0, arrived=t0)   # back
        assert vs.reports.gate is not None and vs.reports.gate_expects
        queued = [(0.2, position(0.2))]
        if reported:
            queued.append((0.5, rig.mav[1].position_target_local_ned_encode(ms0 + 500, 1, 3580, tx, ty, 0, 0, 0, 0,
                                                                            0, 0, 0, 0, 0)))
        for k in range(1, 5):
            queued += [(k, heartbeat()), (k + 0.2, position(k + 0.2))]
        rig.now = t0 + timeout + 1.5   # the worker stalled until now
        for dt, m in queued:
            if dt == timeout and not reported:   # all that arrived within the wait taken: still waiting
                assert vs.control == "service" and _targets(rig) == sent and vs.reports.gate is not None
            rig.core.handle_mavlink(1, _frame(rig, 1, m), rig.now, arrived=t0 + dt)
        rig.core.tick(rig.now)
        if reported:
            assert vs.control == "service", vs.control_reason
            assert _targets(rig) == sent + 1 and c["vehicle.destination_cleared"] == 0
        else:
            assert vs.control == "paused-by-operator" and "reports no destination" in vs.control_reason, \
                vs.control_reason
            assert _targets(rig) == sent and c["vehicle.destination_cleared"] == 1
    finally:
        rig.journal.close()


@pytest.mark.parametrize("meanwhile", ["an operator took it", "the mission stopped"])
def test_the_wait_for_a_report_ends_when_the_vehicle_leaves_guided_and_a_resume_drives_it(tmp_path, meanwhile):
    """Back from a lost link, the vehicle awaits its report; before one comes it leaves
    GUIDED (a pilot's MANUAL, or the service's own HOLD at a stop). A resume later hands it
    back, and the service's own GUIDED (Rover: stopped, no destination to report) is
    followed by its target: the wait from before the resume decides nothing, in particular
    it does not pause the vehicle as its operator's against the human's resume."""
    rig = _driven(tmp_path)
    try:
        vs = rig.core.vehicles[1]
        x, y = rig.pos[1]
        rig.pos[1] = (x - 3.0, y)   # on its way: not yet at its target
        rig.report(1)   # it streams its destination (SRn_EXT_STAT > 0)
        _lose_link(rig)
        rig.heartbeat(1, GUIDED, True)   # back: its destination first
        assert vs.reports.gate is not None and vs.reports.gate_expects
        if meanwhile == "an operator took it":
            _heard(rig, 1, MANUAL, True, seconds=1.0)
            assert vs.control == "paused-by-operator"
            _heard(rig, 1, MANUAL, True, seconds=rig.config.heartbeat_timeout + 2.0)
            assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
            _heard(rig, 1, MANUAL, True, seconds=1.0)
        else:
            assert rig.core.request("mission", b'{"command": "stop"}')["ok"]
            _heard(rig, 1, HOLD, True, seconds=rig.config.heartbeat_timeout + 2.0)   # in HOLD: no report
            assert rig.core.request("mission", b'{"command": "start"}')["ok"]
            _heard(rig, 1, HOLD, True, seconds=1.5)
        assert _modes_sent(rig, 1)[-1] == SET_GUIDED
        sent = _targets(rig)
        _heard(rig, 1, GUIDED, True, seconds=1.0)   # its own GUIDED shows
        assert vs.control == "service", vs.control_reason
        assert rig.core.counters["vehicle.destination_cleared"] == 0 and _targets(rig) == sent + 1
    finally:
        rig.journal.close()


def test_a_target_withheld_by_the_wait_goes_once_when_the_mission_resumes(tmp_path):
    """The wait for the report ends while the mission is paused; the resume sends the
    withheld target, and the next telemetry sample sends it no second time."""
    rig = _driven(tmp_path)
    try:
        vs = rig.core.vehicles[1]
        x, y = rig.pos[1]
        rig.pos[1] = (x - 3.0, y)   # on its way: not yet at its target
        _lose_link(rig)   # (it never reported its destination: SRn_EXT_STAT 0)
        _heard(rig, 1, GUIDED, True, seconds=1.0)
        assert vs.reports.gate is not None and vs.resume_pending
        rig.core.mission_command("pause")
        _heard(rig, 1, GUIDED, True, seconds=rig.config.heartbeat_timeout + 1.0)
        sent, resent = _targets(rig), rig.core.counters["command.target_resent"]
        rig.core.mission_command("resume")
        _heard(rig, 1, GUIDED, True, seconds=2.0)
        assert _targets(rig) == sent + 1 and rig.core.counters["command.target_resent"] == resent + 1
        assert not vs.resume_pending
    finally:
        rig.journal.close()


@pytest.mark.parametrize("command,cfg", [("pause", {}), ("stop", {"on_complete": "none"})])
def test_a_mission_paused_or_stopped_while_targets_await_the_report_sends_none(tmp_path, command, cfg):
    """The wait for the report ends (no report) while the mission is paused or stopped (left
    GUIDED, on_complete none): nothing is sent then."""
    rig = _driven(tmp_path, **cfg)
    try:
        vs = rig.core.vehicles[1]
        x, y = rig.pos[1]
        rig.pos[1] = (x - 3.0, y)   # on its way: not yet at its target
        _lose_link(rig)
        sent = _targets(rig)
        _heard(rig, 1, GUIDED, True, seconds=1.0)   # back: the target waits for the report
        assert vs.reports.gate is not None and vs.resume_pending
        rig.core.mission_command(command)
        _heard(rig, 1, GUIDED, True, seconds=rig.config.heartbeat_timeout + 2.0)
        assert _targets(rig) == sent, f"a target was sent while the mission is {rig.core.mission}"
        assert rig.core.counters["vehicle.target_report_awaited"] == 1
    finally:
        rig.journal.close()


def test_a_restart_after_a_target_whose_plan_was_not_yet_journaled_knows_it_as_its_own(tmp_path):
    """A SIGKILL right after a target went out, before its (deferred) plan row was written:
    the restart makes the same plan again, and the destination the vehicle reports, the
    one the killed service sent, is the service's own, not an operator's."""
    rig = _driven(tmp_path, steps=3, step=2.0)
    last = [m for v, m in rig.out.sent if v == 1 and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"][-1]
    rig.journal._deferred = []   # what a SIGKILL does to the plan row not yet written
    rig.journal.close()
    again = Rovers(tmp_path, vehicles=(1,), heard=False, step=2.0)
    again.t_ms[1], again.pos[1] = rig.t_ms[1] + 30_000, (float(last.x) - 3.0, float(last.y))
    try:
        vs = again.core.vehicles[1]
        assert again.core.counters["restore.replanned"] == 1
        _heard(again, 1, GUIDED, True, seconds=1.0)
        _report(again, 1, float(last.x), float(last.y))
        assert vs.control == "service", vs.control_reason
        assert vs.reports.gate is None
    finally:
        again.journal.close()


def test_a_vehicle_handed_back_mid_move_is_planned_from_where_its_operator_left_it_also_after_a_restart(tmp_path):
    """The operator takes the vehicle on its way to the service's target and drives it 10 m
    elsewhere; the hand-back gives that move up (the target was planned from where the
    vehicle was), as the journal read back after a restart does: no target re-sent, the next
    plan starts where the operator left it; the restored state says what the live one says."""
    rig = _driven(tmp_path, steps=30)   # the source estimated: the rule plans (no fallback)
    vs = rig.core.vehicles[1]
    assert vs.phase == "moving" and vs.target is not None
    old = vs.target
    rig.pos[1] = (old[0] + 10.0, old[1])   # the operator's MANUAL, then the vehicle driven by hand
    _heard(rig, 1, MANUAL, True, seconds=1.0)
    assert vs.control == "paused-by-operator", vs.control_reason
    resent = rig.core.counters["command.target_resent"]
    assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]   # in MANUAL: GUIDED asked
    assert (vs.control, vs.control_reason, vs.phase, vs.target) == ("service", "", "idle", None)
    again = _restart(rig, tmp_path)
    try:
        restored = again.core.vehicles[1]
        assert (restored.control, restored.control_reason, restored.phase, restored.target) == \
            ("service", "", "idle", None)
        _heard(again, 1, GUIDED, True, seconds=1.0)   # the resume's GUIDED shows: driven from where it is
        assert restored.link == "ready" and restored.phase == "moving", (restored.link, restored.phase)
        x, y = again.pos[1]
        step = again.core.mission_model.step
        assert abs(((restored.target[0] - x) ** 2 + (restored.target[1] - y) ** 2) ** 0.5 - step) < 1e-6
        # and in the plan's direction from there, the direction the rule scores best from where
        # the vehicle is (no bearing was taken there: the estimator's latest pose is 10 m behind)
        _t, tx, ty = restored.telemetry[-1]   # where it is (float32 on the wire)
        assert math.atan2(restored.target[1] - ty, restored.target[0] - tx) == \
            pytest.approx(restored.heading, abs=1e-6)
        from_there, from_pose = rule_headings_from_where_it_is(again.core, restored)
        assert restored.heading == pytest.approx(from_there, abs=1e-9), (restored.heading, from_there, from_pose)
        assert abs(math.remainder(from_there - from_pose, math.tau)) > 0.1   # the test tells the two apart
        assert again.core.counters["command.target_resent"] == 0 and rig.core.counters["command.target_resent"] == \
            resent
    finally:
        again.journal.close()


@pytest.mark.parametrize("taken,found", [
    ((MANUAL, False), (HOLD, False)),   # a station's HOLD on a vehicle the service had not armed yet
    ((HOLD, True), (HOLD, False)),      # a station's disarm
    ((HOLD, True), (HOLD, True)),       # the same HOLD, armed: a station's (over a HOLD) or its failsafe's
    ((MANUAL, True), (GUIDED, True)),   # a station's "guided" (or the service's GUIDED: not journaled)
])
def test_a_loss_after_a_hand_back_before_the_vehicle_is_ready_is_journaled_and_the_human_wins_a_restart(
        tmp_path, taken, found):
    """Its operator takes the vehicle, resumes it, and its link is lost before it is GUIDED and
    armed again (no ``ready`` since the hand-back); a station heard meanwhile; the service
    restarted. The loss is journaled with the mode and arming heard before it, so the first
    heartbeat after the restart is judged against them, as live: any other state is its
    operator's, and the same armed pilot's mode is, as when first heard (before: nothing was
    journaled, and a HOLD or disarm made in the outage was driven over, GUIDED sent)."""
    cfg = {"auto_resume_after_own_failsafe": True}
    rig = _driven(tmp_path, **cfg)
    _heard(rig, 1, *taken, seconds=1.0)
    assert rig.core.vehicles[1].control == "paused-by-operator"
    assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
    assert rig.core.vehicles[1].link == "configuring"   # GUIDED (and arm) asked, not shown
    _lose_link(rig)
    _station_hold(rig)
    facts = [e.payload for e in rig.journal.events(("control",))]
    assert facts[-1]["link"] == "lost" and facts[-1]["heard"] == [int(taken[0]), taken[1]], facts[-1]
    again = _restart(rig, tmp_path, **cfg)
    try:
        vs = again.core.vehicles[1]
        assert vs.lost_at_restart and vs.left_as == taken
        _gcs_failsafe_said(again, *found)
        assert vs.control == "paused-by-operator", (vs.control, vs.link)
        assert _modes_sent(again, 1) == []
        assert {m.get_type() for _v, m in again.out.sent} <= {"PARAM_REQUEST_READ", "HEARTBEAT"}, \
            {m.get_type() for _v, m in again.out.sent}
        assert again.core.health(worker_alive=True)["vehicles_paused_by_operator"] == [1]
    finally:
        again.journal.close()


def test_a_vehicle_handed_back_while_its_link_is_lost_has_that_loss_journaled(tmp_path):
    """A resume while the vehicle's link is lost makes it one the service may drive with its
    link down: the loss is journaled after the hand-back, so a restart knows the outage began
    before it (``lost_at_restart``) and judges its first heartbeat against the state before it."""
    rig = _driven(tmp_path)
    _heard(rig, 1, MANUAL, True, seconds=1.0)
    _lose_link(rig)
    assert "link" not in [e.payload for e in rig.journal.events(("control",))][-1]   # the operator's: none
    assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
    facts = [e.payload for e in rig.journal.events(("control",))]
    assert facts[-2]["control"] == "service" and "link" not in facts[-2]
    assert facts[-1]["link"] == "lost" and facts[-1]["heard"] == [int(MANUAL), True], facts[-1]
    again = _restart(rig, tmp_path)
    try:
        vs = again.core.vehicles[1]
        assert vs.control == "service" and vs.lost_at_restart and vs.left_as == (MANUAL, True)
        _heard(again, 1, HOLD, False, seconds=1.0)
        assert vs.control == "paused-by-operator" and "while the service was down" in vs.control_reason
        assert again.out.sent == []
    finally:
        again.journal.close()


@pytest.mark.parametrize("then", ["resume", "stop-disarm"])
def test_a_loss_the_journal_shows_ended_before_a_restart_is_not_taken_for_an_outage_across_it(tmp_path, then):
    """Lost, back (its operator's MANUAL seen: a takeover), resumed, then the service restarted:
    the journal's takeover shows the link came back after the loss, so the restart does not
    take the outage for one that began before it (``lost_at_restart``, before: kept from the
    loss). Then a HOLD, armed, with the vehicle's words of its GCS failsafe: the human is asked,
    for what the journal shows (armed in HOLD when first heard after a resume; armed after the
    service's own disarm at a stop, journaled on a link that was up), not "its link was lost
    before the service restarted"."""
    from robustloc.service.failsafe_watch import LOST_BEFORE_RESTART

    cfg = {"auto_resume_after_own_failsafe": True, "on_complete": "disarm"}
    rig = _driven(tmp_path, **cfg)
    _lose_link(rig)
    _heard(rig, 1, MANUAL, True, seconds=1.0)
    assert rig.core.vehicles[1].control == "paused-by-operator"
    assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
    if then == "stop-disarm":
        assert rig.core.request("mission", b'{"command": "stop"}')["ok"]
    links = [e.payload.get("link") for e in rig.journal.events(("control",))]
    assert "lost" in links and links[-1] != "lost", links
    again = _restart(rig, tmp_path, **cfg)
    try:
        vs = again.core.vehicles[1]
        assert not vs.lost_at_restart
        _gcs_failsafe_said(again)
        assert LOST_BEFORE_RESTART not in vs.control_reason, vs.control_reason
        assert vs.control == "paused-by-operator", vs.control
        assert vs.control_reason.startswith("armed in mode 4 when first heard" if then == "resume" else
                                            "armed in mode 4 without a command of the service"), vs.control_reason
        assert _modes_sent(again, 1) == []
    finally:
        again.journal.close()
