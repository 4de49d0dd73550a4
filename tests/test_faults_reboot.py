"""A vehicle that reboots mid-mission: its boot clock (``time_boot_ms``) restarts, and an
autopilot may come back with a new local origin, so its poses and bearings can no longer
be tied to its track. The service takes it out of the mission: it never sets GUIDED or arms
it again, refuses its bearings, reports it; the other vehicles go on. A stale burst of old
telemetry (a re-delivery) must not look like one. In process over a real journal, then the
real thing: the SITL rover rebooted by a GCS's MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN over Zenoh."""

from __future__ import annotations

import math
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from conftest import query_json, station_command, wait_until
from robustloc.bridges import keys
from robustloc.bridges import mavlink_link
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.messages import Bearing
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.reboots import BOOT_LIKE_WAIT, REBOOT_CONFIRM
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.sim.ardupilot import GUIDED, HOLD
from test_faults_link import LinkRig, station_rig
from test_fuzz_service import FakeOutputs

MANUAL = 0


class Rovers:
    """A ServiceCore for vehicles 1 and 2 driven by hand (heartbeat GUIDED armed, telemetry
    at each target, a bearing of the source at (0, 1)), on a clock the test moves; a second
    one on the same ``tmp_path`` is the service restarted on the same journal."""

    def __init__(self, tmp_path, vehicles=(1, 2), heard: bool = True, **cfg) -> None:
        self.config = ServiceConfig(vehicles=vehicles, journal=str(tmp_path / "j.db"), max_steps=0, candidates=36,
                                    refine=False, **cfg)
        self.journal = Journal(self.config.journal)
        self.out = FakeOutputs()
        self.now = 100.0
        self.core = ServiceCore(self.config, self.journal, self.out, clock=lambda: self.now)
        self.mav = {v: mavlink2.MAVLink(None, v, 1) for v in vehicles}
        self.t_ms = {v: 60_000 for v in vehicles}   # up for a minute, as vehicles are
        self.pos = {v: (0.1 * v, 0.0) for v in vehicles}
        #: the parameters each answers a PARAM_REQUEST_READ of (with its next heartbeat), as Rover
        #: 4.5 does: its GCS failsafe watches the service's heartbeat and holds; none of another name
        self.params = {v: {"SYSID_MYGCS": float(self.config.system_id), "FS_ACTION": 2.0} for v in vehicles}
        self._answered: dict[int, object] = {}
        for v in vehicles if heard else ():   # (heard=False: the test sends the first heartbeat)
            self.heartbeat(v)

    def heartbeat(self, v: int, mode: int = GUIDED, armed: bool = True) -> None:
        self.msg(v, self.mav[v].heartbeat_encode(10, 3, 1 | (128 if armed else 0), mode, 4))
        self.answer_params()

    def answer_params(self) -> None:
        """Each PARAM_REQUEST_READ sent and not answered yet, answered with its PARAM_VALUE."""
        for v, m in list(self.out.sent):
            if m.get_type() != "PARAM_REQUEST_READ" or id(m) in self._answered:
                continue
            self._answered[id(m)] = m   # (held: its id stays its own)
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            if name in self.params.get(v, {}):
                self.msg(v, self.mav[v].param_value_encode(name.encode(), self.params[v][name],
                                                            mavlink2.MAV_PARAM_TYPE_INT16, len(self.params[v]),
                                                            list(self.params[v]).index(name)))

    def msg(self, v: int, m) -> None:
        frame = bytes(m.pack(self.mav[v]))
        self.core.handle_mavlink(v, mavlink2.MAVLink(None, v, 1).parse_buffer(frame)[0], self.now)

    def position(self, v: int, t_ms: int | None = None) -> None:
        x, y = self.pos[v]
        self.msg(v, self.mav[v].local_position_ned_encode(self.t_ms[v] if t_ms is None else t_ms, x, y, 0, 0, 0, 0))

    def step(self, v: int) -> None:
        """Report the position, take a bearing there, let the core update, plan and send."""
        self.t_ms[v] += 100
        self.now += 0.05
        self.position(v)
        self.core.tick(self.now)
        self.answer_params()
        x, y = self.pos[v]
        self.core.handle_bearing_payload(v, Bearing(vehicle=v, time=self.t_ms[v] / 1000, azimuth=math.atan2(1 - y, -x),
                                                    frame="world", sigma=0.1).to_bytes(), self.now)
        self.core.tick(self.now)
        targets = [m for vv, m in self.out.sent if vv == v and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        self.pos[v] = (float(targets[-1].x), float(targets[-1].y))

    def report(self, v: int) -> None:
        """The vehicle reports its destination, the last target the service sent it
        (POSITION_TARGET_LOCAL_NED), as Rover streams it in GUIDED."""
        x, y = self.pos[v]
        targets = [m for vv, m in self.out.sent if vv == v and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        if targets:
            x, y = float(targets[-1].x), float(targets[-1].y)
        self.msg(v, self.mav[v].position_target_local_ned_encode(self.t_ms[v], 1, 3580, x, y, 0, 0, 0, 0, 0, 0, 0,
                                                                 0, 0))

    def sent_to(self, v: int) -> list[str]:
        return [m.get_type() for vv, m in self.out.sent if vv == v]

    def reboot(self, v: int, others=()) -> None:
        """``v`` reboots: MANUAL, disarmed, its clock from 0, until the service takes it out
        (``others``: vehicles whose heartbeats go on meanwhile)."""
        self.t_ms[v] = 0
        while self.core.vehicles[v].link != "rebooted":
            assert self.t_ms[v] < 10_000, "the reboot was not seen"
            self.heartbeat(v, MANUAL, armed=False)
            for o in others:
                self.heartbeat(o)
            self.t_ms[v] += 250
            self.position(v)
            self.now += 0.25
            self.core.tick(self.now)
        assert self.t_ms[v] / 1000 >= REBOOT_CONFIRM


def test_a_redelivered_burst_of_old_telemetry_is_counted_not_a_reboot(tmp_path):
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        for _ in range(30):
            rig.step(1)
        for k in range(10):   # the last 1-2 s of samples again, within a few ms of wall time
            rig.now += 0.001
            rig.position(1, rig.t_ms[1] - 2000 + 100 * k)
        vs = rig.core.vehicles[1]
        assert rig.core.counters["mavlink.telemetry_out_of_order"] == 10 and vs.link == "ready"
        rig.core.handle_bearing_payload(1, Bearing(vehicle=1, time=rig.t_ms[1] / 1000, azimuth=0.4, frame="world",
                                                   sigma=0.1).to_bytes(), rig.now)   # waits: telemetry behind
        assert len(vs.suspect) == 1
        n_bearings = len(rig.core.est.bearings)
        rig.step(1)                              # the live stream goes on, in order
        assert vs.back_since is None and vs.suspect == []
        assert len(rig.core.est.bearings) == n_bearings + 2   # the waiting one, then the step's
        for _ in range(4):   # later single stale samples, each after fresh ones: never a run
            rig.now += REBOOT_CONFIRM
            rig.t_ms[1] += int(REBOOT_CONFIRM * 1000)   # its clock runs with the arrivals (a live vehicle's does)
            rig.heartbeat(1)
            rig.position(1, rig.t_ms[1] - 5000)
            rig.step(1)
        assert vs.link == "ready" and rig.core.counters.get("vehicle.rebooted", 0) == 0
    finally:
        rig.journal.close()


def test_a_rebooted_vehicle_is_never_commanded_again_and_the_other_goes_on(tmp_path):
    rig = Rovers(tmp_path)
    try:
        for _ in range(6):
            rig.step(1)
            rig.step(2)
        n1 = len(rig.sent_to(1))
        steps2 = rig.core.vehicles[2].steps

        def mine() -> int:
            return int((rig.core.est.bearings.array[:, 0] == 1).sum())

        mine_before = mine()
        # vehicle 1 reboots: back in MANUAL, disarmed, its clock from 0, on and on
        rig.heartbeat(1, MANUAL, armed=False)
        t = 0
        while True:
            t += 250
            rig.now += 0.25
            rig.position(1, t)
            if t == 500:   # a bearing on the new clock while it is not yet known to be one, and a
                # late one of the old clock (within the reorder window): that one waits as suspect
                for bt in (0.5, rig.t_ms[1] / 1000 - 0.5):
                    rig.core.handle_bearing_payload(1, Bearing(vehicle=1, time=bt, azimuth=0.2, frame="world",
                                                               sigma=0.1).to_bytes(), rig.now)
            rig.heartbeat(1, MANUAL, armed=False)
            rig.heartbeat(2)
            rig.core.tick(rig.now)
            if rig.core.vehicles[1].link == "rebooted" or t > 10_000:
                break
        vs = rig.core.vehicles[1]
        assert vs.link == "rebooted" and vs.phase == "out"
        assert REBOOT_CONFIRM <= t / 1000 <= REBOOT_CONFIRM + 0.5
        assert rig.sent_to(1)[n1:] == []        # no GUIDED, no arm, no target after the reboot
        assert rig.core.counters["vehicle.rebooted"] == 1
        assert any("rebooted (its clock went back" in r.reason for r in rig.core.rejections)
        # the bearings that came meanwhile are refused with a reason: the new clock's as a
        # minute out of order, the late one once the reboot is known; neither is used
        reasons = [r.reason for r in rig.core.rejections]
        assert any("out of order by 60" in r for r in reasons)
        assert rig.core.counters["bearing.suspect"] == 1
        assert any(f"rebooted: bearing at {rig.t_ms[1] / 1000 - 0.5:.3f} s not used" in r for r in reasons)
        assert mine() == mine_before
        health = rig.core.health(worker_alive=True)
        assert health["status"] == "degraded" and health["vehicles_rebooted"] == [1]
        # its bearings are refused with a reason, nothing about it changes any more
        before = (len(rig.core.est.bearings), rig.journal.count())
        n_rejected = rig.core.counters["rejected.bearing"]
        rig.core.handle_bearing_payload(1, Bearing(vehicle=1, time=t / 1000, azimuth=0.3, frame="world",
                                                   sigma=0.1).to_bytes(), rig.now)
        rig.core.flush(rig.now)
        for _ in range(5):
            rig.now += 5.0   # also past the heartbeat timeout: "rebooted" never turns into "lost" -> re-armed
            rig.core.tick(rig.now)
            rig.heartbeat(1, MANUAL, armed=False)
            rig.heartbeat(2)
        assert rig.core.counters["rejected.bearing"] == n_rejected + 1
        # nothing journaled of it: the rows since are vehicle 2's link lost and back
        since = [(e.vehicle, e.payload.get("link")) for e in list(rig.journal.events())[before[1]:]]
        assert len(rig.core.est.bearings) == before[0] and set(since) <= {(2, "lost"), (2, "ready")}, since
        assert vs.link == "rebooted" and rig.sent_to(1)[n1:] == []
        # vehicle 2 goes on (its link was lost meanwhile: once it reports the service's destination)
        assert rig.core.vehicles[2].reports.gate is not None
        rig.report(2)
        for _ in range(3):
            rig.step(2)
        assert rig.core.vehicles[2].steps == steps2 + 3 and rig.core.mission == "running"
    finally:
        rig.journal.close()


def test_a_vehicle_that_left_guided_is_resumed_only_on_request_and_once_its_clock_goes_on(tmp_path):
    """Leaving GUIDED is not a reboot, and it was not the service's doing: the vehicle is
    paused by its operator and nothing is sent to it, even once its clock is seen going on;
    the mission API's resume for it then sets GUIDED again (DO_SET_MODE)."""
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        for _ in range(3):
            rig.step(1)
        n = len(rig.sent_to(1))
        rig.heartbeat(1, 4, armed=True)   # HOLD (a ground station, or a failsafe)
        assert rig.core.vehicles[1].control == "paused-by-operator"
        rig.now += 0.1
        rig.t_ms[1] += 100
        rig.position(1)
        for _ in range(3):
            rig.now += 1.5
            rig.core.tick(rig.now)
            rig.heartbeat(1, 4, armed=True)
        assert rig.sent_to(1)[n:] == []    # the operator's HOLD stands
        assert rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')["ok"]
        assert rig.sent_to(1)[n:] == ["COMMAND_LONG"]   # DO_SET_MODE GUIDED
        assert rig.out.sent[-1][1].command == mavlink2.MAV_CMD_DO_SET_MODE
    finally:
        rig.journal.close()


def test_sitl_rebooted_by_a_gcs_mid_mission_is_taken_out_and_left_disarmed(tmp_path):
    # bearings at rest too (5 Hz); 1 s of simulated time a step, so that its clock is well past
    # the reorder window when it reboots (a vehicle that has been up a while): a bearing on the
    # new clock that overtakes the first telemetry sample is then refused as out of order
    rig = LinkRig(tmp_path, steps=30, sitl_params=(("SIM_BRG_RATE", 5.0), ("CRUISE_SPEED", 0.01)))
    readings: list[tuple[int, int]] = []   # (seq, reboots so far), in the rover's own thread
    rig.sitl.add_bearing_sink(lambda r: readings.append((r.seq, rig.sitl.rover.reboots)))
    gcs = None
    try:
        with Service(rig.config, session=rig.a) as svc:
            rig.sitl.start()
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 3, 30)
            assert rig.sitl.rover.time_ms >= 2500
            gcs = MavlinkLink(rig.a, 1, side="gcs", source_system=255, source_component=190)
            before = list(svc.core.rejections)
            gcs.send(gcs.mav.command_long_encode(1, 1, mavlink2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0,
                                                 1, 0, 0, 0, 0, 0, 0))
            assert wait_until(lambda: rig.sitl.rover.reboots == 1, 5)
            t_reboot = time.monotonic()
            assert wait_until(lambda: svc.core.vehicles[1].link == "rebooted", REBOOT_CONFIRM + 5)
            assert time.monotonic() - t_reboot >= REBOOT_CONFIRM - 0.1
            n_targets = len(rig.targets)
            time.sleep(1.5)   # the scenario: heartbeats keep coming, the service stays away
            state = rig.sitl.state()
            assert not state.armed and state.mode != GUIDED      # never set GUIDED or armed again
            assert len(rig.targets) == n_targets
            assert svc.core.mission == "stopped"                 # its only vehicle left
            assert svc.core.health(worker_alive=True)["vehicles_rebooted"] == [1]
            # a start or resume has nothing to drive: refused, saying why; state and health agree
            for command in ("start", "resume"):
                reply = query_json(rig.b, keys.service_queryable("robustloc", "mission"), {"command": command})
                assert reply["ok"] is False and "every vehicle rebooted" in reply["error"], reply
            health = query_json(rig.b, keys.service_queryable("robustloc", "health"))
            assert health["mission"] == "stopped" and health["vehicles_rebooted"] == [1]
            assert "vehicle 1: rebooted, out of the mission" in health["reasons"]
            assert health["vehicles_paused_by_operator"] == []
            counters = dict(svc.core.counters)
            # the first thing said of the vehicle after the reboot is the reboot, not its boot-time
            # MANUAL (disarmed) taken for an operator's
            said = [r.reason for r in svc.core.rejections if r.key == "vehicle" and r not in before]
            assert said and said[0].startswith("vehicle 1 rebooted (its clock went back"), said
    finally:
        if gcs is not None:
            gcs.close()
        rig.close()
    assert counters["vehicle.rebooted"] == 1
    assert counters["rejected.bearing"] >= 1        # those it took after the reboot, each with a reason
    with Journal(tmp_path / "journal.db") as j:
        missions = [e.payload for e in j.events(("mission",))]
        controls = [e.payload for e in j.events(("control",))]
        journaled = {e.payload["seq"] for e in j.events(("bearing",))}
    assert (missions[-1]["state"], missions[-1]["reason"]) == ("stopped", "every vehicle rebooted")
    assert counters.get("vehicle.paused_by_operator", 0) == 0 and counters["vehicle.boot_like_change"] == 1
    assert [p["control"] for p in controls] == ["service"] * len(controls), controls
    assert controls[-1]["link"] == "rebooted"
    after = {seq for seq, n in readings if n == 1}
    assert after and not journaled & after     # no bearing taken after the reboot was used


def test_a_vehicle_that_rebooted_while_the_service_was_down_is_not_armed_on_restart(tmp_path):
    rig = Rovers(tmp_path, vehicles=(1,))
    for _ in range(5):
        rig.step(1)
    rig.journal.close()
    journal = Journal(rig.config.journal)
    try:
        out = FakeOutputs()
        now = [rig.now + 30.0]
        core = ServiceCore(rig.config, journal, out, clock=lambda: now[0])
        mav = mavlink2.MAVLink(None, 1, 1)

        def feed(m) -> None:
            core.handle_mavlink(1, mavlink2.MAVLink(None, 1, 1).parse_buffer(bytes(m.pack(mav)))[0], now[0])

        for k in range(12):   # back after its reboot: MANUAL, disarmed, its clock from 0
            feed(mav.heartbeat_encode(10, 3, 1, MANUAL, 4))
            feed(mav.local_position_ned_encode(100 * k, *rig.pos[1], 0, 0, 0, 0))
            core.tick(now[0])
            now[0] += 0.25
        assert core.vehicles[1].link == "rebooted"
        assert out.sent == []          # never set to GUIDED or armed
    finally:
        journal.close()


def test_a_boot_time_heartbeat_before_the_new_clocks_telemetry_is_the_reboots_not_an_operators(tmp_path):
    """A rebooted autopilot's first heartbeat (MANUAL, disarmed) may come before any telemetry
    on its new clock: the change looks like a boot, so nothing is sent and it is judged by the
    clock; the samples from 0 that follow are the reboot, and the vehicle is only ever said
    to have rebooted (no operator's pause, no on_complete HOLD at the mission's stop)."""
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        for _ in range(5):
            rig.step(1)
        n = len(rig.sent_to(1))
        rig.now += 2.0                              # silent while it boots
        rig.heartbeat(1, MANUAL, armed=False)       # first, before any sample of the new clock
        vs = rig.core.vehicles[1]
        assert vs.control == "service" and vs.boot_like is not None
        rig.reboot(1)
        assert vs.link == "rebooted" and vs.control == "service" and vs.boot_like is None
        assert rig.core.mission == "stopped"
        assert rig.sent_to(1)[n:] == []              # no GUIDED, no arm, no HOLD
        assert rig.core.counters.get("vehicle.paused_by_operator", 0) == 0
        said = [r.reason for r in rig.core.rejections if r.key == "vehicle"]
        assert said[0].startswith("vehicle 1 rebooted (its clock went back"), said
    finally:
        rig.journal.close()


@pytest.mark.parametrize("boot_ms", [0, 2000])
def test_a_reboot_after_a_short_uptime_is_a_reboot_not_an_operators(tmp_path, boot_ms):
    """A vehicle up only about 1.4 s reboots (2 s silent while it boots): its new clock, from 0
    or from its power-on (``boot_ms``: one that kept running through the boot), overtakes the
    newest sample before REBOOT_CONFIRM s of samples behind it, so the clock going back does
    not show it; that the new clock lags the old one carried on by the arrivals does: the boot's
    heartbeat (MANUAL, disarmed) is the reboot's, not an operator's pause, and nothing is sent."""
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        rig.t_ms[1] = 1_000   # up a second
        for _ in range(4):
            rig.step(1)
        vs = rig.core.vehicles[1]
        assert vs.newest_time < REBOOT_CONFIRM and vs.link == "ready"
        n = len(rig.sent_to(1))
        rig.now += 2.0                                # silent while it boots
        rig.t_ms[1] = boot_ms
        rig.heartbeat(1, MANUAL, armed=False)
        assert vs.boot_like is not None and vs.control == "service"
        for k in range(30):                           # 3 s of its new clock at 10 Hz
            if k % 10 == 0:
                rig.heartbeat(1, MANUAL, armed=False)
            rig.position(1)
            rig.t_ms[1] += 100
            rig.now += 0.1
            rig.core.tick(rig.now)
            if vs.link == "rebooted":
                break
        assert vs.link == "rebooted" and vs.control == "service", (vs.link, vs.control_reason)
        assert rig.sent_to(1)[n:] == []
        assert rig.core.counters.get("vehicle.paused_by_operator", 0) == 0
        said = [r.reason for r in rig.core.rejections if r.key == "vehicle"]
        assert said[0].startswith("vehicle 1 rebooted (its clock restarted: "), said
    finally:
        rig.journal.close()


def test_a_reboot_seen_first_in_attitude_is_the_reboots_not_an_operators(tmp_path):
    """ArduPilot sends ATTITUDE from its boot but LOCAL_POSITION_NED only once its EKF has an
    origin, seconds later: the boot's heartbeat (MANUAL, disarmed) and ATTITUDE on a clock from
    0 are the reboot, before any position comes (no operator's pause, nothing sent)."""
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        for _ in range(5):
            rig.step(1)
        n = len(rig.sent_to(1))
        rig.now += 2.0                      # silent while it boots
        rig.t_ms[1] = 0
        vs = rig.core.vehicles[1]
        for k in range(20):                 # 5 s: heartbeat 1 Hz, ATTITUDE 4 Hz, no position yet
            if k % 4 == 0:
                rig.heartbeat(1, MANUAL, armed=False)
            rig.msg(1, rig.mav[1].attitude_encode(rig.t_ms[1], 0, 0, 0.0, 0, 0, 0))
            rig.t_ms[1] += 250
            rig.now += 0.25
            rig.core.tick(rig.now)
        assert vs.link == "rebooted" and vs.control == "service" and vs.boot_like is None
        assert rig.sent_to(1)[n:] == []
        assert rig.core.counters.get("vehicle.paused_by_operator", 0) == 0
        assert rig.core.counters["mavlink.attitude_clock_back"] >= 3
        said = [r.reason for r in rig.core.rejections if r.key == "vehicle"]
        assert said[0].startswith("vehicle 1 rebooted (its clock went back"), said
    finally:
        rig.journal.close()


def test_an_attitude_of_another_component_on_its_own_clock_is_no_reboot(tmp_path):
    """A gimbal or companion computer on the vehicle's system id sends ATTITUDE on a clock of
    its own (here from 0): not the autopilot's, so no reboot; the vehicle goes on."""
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        for _ in range(5):
            rig.step(1)
        gimbal = mavlink2.MAVLink(None, 1, 154)
        for k in range(20):
            if k % 4 == 0:
                rig.heartbeat(1)
            frame = bytes(gimbal.attitude_encode(250 * k, 0, 0, 0.0, 0, 0, 0).pack(gimbal))
            rig.core.handle_mavlink(1, mavlink2.MAVLink(None, 1, 1).parse_buffer(frame)[0], rig.now)
            rig.now += 0.25
            rig.core.tick(rig.now)
        vs = rig.core.vehicles[1]
        assert vs.link == "ready" and rig.core.counters.get("mavlink.attitude_clock_back", 0) == 0
    finally:
        rig.journal.close()


def test_a_boot_like_change_whose_telemetry_went_behind_and_stopped_waits_and_health_says_so(tmp_path):
    """A boot-like change (MANUAL, disarmed after a silence) with one telemetry sample behind
    its newest and then none: neither a reboot nor its clock going on can be seen, so nothing
    is sent, and health says why the vehicle waits (it said nothing)."""
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        for _ in range(5):
            rig.step(1)
        n = len(rig.sent_to(1))
        rig.now += 2.0
        rig.heartbeat(1, MANUAL, armed=False)
        rig.position(1, 0)                          # one sample of a clock from 0, then none
        vs = rig.core.vehicles[1]
        for _ in range(10):
            rig.now += 1.0
            rig.heartbeat(1, MANUAL, armed=False)
            rig.core.tick(rig.now)
        assert vs.boot_like is not None and vs.link != "rebooted" and vs.control == "service"
        assert rig.sent_to(1)[n:] == []
        health = rig.core.health(worker_alive=True)
        assert health["status"] == "degraded"
        assert any(r.startswith("vehicle 1: disarmed out of GUIDED as after a reboot") for r in health["reasons"]), \
            health["reasons"]
    finally:
        rig.journal.close()


def test_an_operators_disarm_out_of_guided_that_looks_like_a_boot_still_pauses_the_vehicle(tmp_path):
    """A ground station's MANUAL and disarm seen in one heartbeat after a silence (a link that
    faded a moment) look like a boot: the vehicle is its operator's at the next telemetry
    sample in order (its clock went on), with nothing sent to it meanwhile; a vehicle that
    sends no telemetry at all is its operator's after BOOT_LIKE_WAIT s; a mission stopped
    meanwhile sends it no on_complete HOLD. In the steady heartbeat the same change pauses it
    at once."""
    rig = Rovers(tmp_path, vehicles=(1, 2, 3))
    try:
        for _ in range(4):
            for v in (1, 2, 3):
                rig.step(v)
        n1 = len(rig.sent_to(1))
        rig.now += 0.5
        rig.heartbeat(3)
        rig.now += 0.5
        rig.heartbeat(3, MANUAL, armed=False)         # in its steady heartbeat: no boot's
        v3 = rig.core.vehicles[3]
        assert v3.control == "paused-by-operator" and v3.boot_like is None
        rig.now += 1.0                                # 2 s without a heartbeat of 1 and 2
        for v in (1, 2):                              # their clocks run through it (a live vehicle's do)
            rig.t_ms[v] += 2000
        rig.heartbeat(1, MANUAL, armed=False)
        v1 = rig.core.vehicles[1]
        assert v1.boot_like is not None and v1.link == "configuring"
        rig.core.tick(rig.now)
        rig.t_ms[1] += 100
        rig.now += 0.1
        rig.position(1)                               # its clock goes on: no reboot
        assert v1.control == "paused-by-operator" and v1.boot_like is None
        assert v1.control_reason == "left GUIDED/armed (mode 0, armed False) without a command of the service"
        # vehicle 2: the same change, then silence: its operator's after the wait, by the tick
        n2 = len(rig.sent_to(2))
        rig.heartbeat(2, HOLD, armed=False)
        v2 = rig.core.vehicles[2]
        assert v2.boot_like is not None
        assert rig.core.request("mission", b'{"command": "stop"}')["ok"]   # no HOLD for it: not the service's
        rig.now += BOOT_LIKE_WAIT / 2
        rig.core.tick(rig.now)
        assert v2.control == "service"
        rig.now += BOOT_LIKE_WAIT
        rig.core.tick(rig.now)
        assert v2.control == "paused-by-operator" and v2.boot_like is None
        for _ in range(4):
            rig.now += 1.0
            rig.heartbeat(1, MANUAL, armed=False)
            rig.heartbeat(2, HOLD, armed=False)
            rig.t_ms[1] += 1000
            rig.position(1)
            rig.core.tick(rig.now)
        assert rig.sent_to(1)[n1:] == [] and rig.sent_to(2)[n2:] == []
        assert rig.core.counters["vehicle.paused_by_operator"] == 3
        assert rig.core.counters["vehicle.boot_like_change"] == 2
    finally:
        rig.journal.close()


def test_a_manual_and_disarm_while_the_link_was_lost_pause_the_sitl_rover_once_its_clock_goes_on(
        tmp_path, monkeypatch):
    """The real SITL rover driven by the service, a station on its own UDP link. The service's
    link to the rover is cut, and the rover's frames of the cut are lost (a cache of one
    frame, as from a bridge that caches nothing); meanwhile the station switches it to MANUAL
    and disarms it. Back, its first heartbeat shows MANUAL, disarmed, as a boot's would: its
    clock goes on, so it is its operator's, with nothing sent to it (a reboot would be said)."""
    monkeypatch.setattr(mavlink_link, "OUT_CACHE", 1)
    rig, station = station_rig(tmp_path)
    try:
        with Service(rig.config, session=rig.a) as svc:
            rig.sitl.start()
            assert station.wait_heartbeat(timeout=10)
            vs = svc.core.vehicles[1]
            assert wait_until(lambda: vs.steps >= 2, 30), vs.to_dict(0.0, None)
            rig.proxy.cut()
            assert wait_until(lambda: vs.link == "lost", 25)
            station_command(station, mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL)
            station_command(station, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
            sent = (len(rig.targets), svc.core.counters["command.set_mode"], svc.core.counters["command.arm"])
            rig.proxy.reopen()
            assert wait_until(lambda: vs.control == "paused-by-operator", 30), \
                (vs.to_dict(0.0, None), dict(svc.core.counters))
            assert vs.control_reason == ("left GUIDED/armed (mode 0, armed False) without a command of the service "
                                         "while its link was lost"), vs.control_reason
            assert svc.core.counters["vehicle.boot_like_change"] == 1   # judged by its clock
            t0 = time.monotonic()
            while time.monotonic() - t0 < 3.0:   # the operator's choice stands: nothing from the service
                rover = rig.sitl.state()
                assert (rover.mode, rover.armed) == (MANUAL, False)
                assert (len(rig.targets), svc.core.counters["command.set_mode"],
                        svc.core.counters["command.arm"]) == sent
                time.sleep(0.05)
            assert vs.link != "rebooted" and svc.core.health(worker_alive=True)["vehicles_paused_by_operator"] == [1]
    finally:
        station.close()
        rig.close()


def _frame(rig: Rovers, v: int, m):
    """``m`` from vehicle ``v`` through pymavlink's codec, as the transport hands it over."""
    return mavlink2.MAVLink(None, v, 1).parse_buffer(bytes(m.pack(rig.mav[v])))[0]


def test_a_heartbeat_is_judged_boot_like_by_its_arrival_after_a_silence_not_by_a_stalled_worker(tmp_path):
    """An operator's MANUAL and disarm in the vehicle's steady 1 Hz heartbeat, taken by a
    worker that stalled 3 s before it took it: the heartbeat came 1 s after the last, no
    silence, so the vehicle is its operator's at once (nothing waits for its clock). The
    same heartbeat after a real silence of its arrivals is boot-like, taken at once or not."""
    rig = Rovers(tmp_path, vehicles=(1, 2))
    try:
        for _ in range(4):
            for v in (1, 2):
                rig.step(v)
        c = rig.core.counters
        for v in (1, 2):
            rig.core.handle_mavlink(v, _frame(rig, v, rig.mav[v].heartbeat_encode(10, 3, 1 | 128, GUIDED, 4)),
                                    rig.now, arrived=rig.now)
        t0 = rig.now
        manual = {v: _frame(rig, v, rig.mav[v].heartbeat_encode(10, 3, 1, MANUAL, 4)) for v in (1, 2)}
        rig.now = t0 + 4.0                         # the worker takes it 3 s after it came
        rig.core.handle_mavlink(1, manual[1], rig.now, arrived=t0 + 1.0)
        v1 = rig.core.vehicles[1]
        assert v1.control == "paused-by-operator" and v1.boot_like is None, (v1.control, v1.boot_like)
        assert v1.control_reason == "left GUIDED/armed (mode 0, armed False) without a command of the service"
        assert c.get("vehicle.boot_like_change", 0) == 0
        # vehicle 2's came after 2 s of silence (taken at once): what a boot looks like, judged by its clock
        rig.core.handle_mavlink(2, manual[2], rig.now, arrived=t0 + 2.0)
        v2 = rig.core.vehicles[2]
        assert v2.boot_like is not None and v2.control == "service" and c["vehicle.boot_like_change"] == 1
    finally:
        rig.journal.close()


def test_telemetry_behind_its_newest_is_a_reboot_by_its_arrivals_not_by_a_stalled_worker(tmp_path):
    """Three samples of a clock from 0 that arrived within 30 ms (a re-delivered burst), taken
    one by one by a worker that stalled 1.5 s between them: no reboot (they did not keep
    coming for REBOOT_CONFIRM s). Samples that arrive behind over REBOOT_CONFIRM s are one."""
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        for _ in range(5):
            rig.step(1)
        vs, t = rig.core.vehicles[1], rig.now
        for k in range(3):
            rig.now += 1.5
            sample = _frame(rig, 1, rig.mav[1].local_position_ned_encode(100 * k, 0.1, 0, 0, 0, 0, 0))
            rig.core.handle_mavlink(1, sample, rig.now, arrived=t + 0.01 * k)
        assert vs.link == "ready" and rig.core.counters.get("vehicle.rebooted", 0) == 0
        for k in range(3, 6):
            rig.now += 1.5
            sample = _frame(rig, 1, rig.mav[1].local_position_ned_encode(100 * k, 0.1, 0, 0, 0, 0, 0))
            rig.core.handle_mavlink(1, sample, rig.now, arrived=rig.now)
        assert vs.link == "rebooted" and rig.core.counters["vehicle.rebooted"] == 1
    finally:
        rig.journal.close()
