"""The parts of VehicleControl, each on its own with a fake owner (config, counters,
refusals, the commands it would send); test_telemetry_rate.py, test_own_failsafe.py and
test_failsafe_station.py drive the same parts through a real core and the SITL.

- TelemetryRates: a vehicle at 1 Hz is asked for the rate, once per ``command_retry``,
  RATE_REQUESTS times, then given up on (refused on diagnostics); its own samples at the
  rate settle a request whose answer was lost; an answer with none in flight is only
  counted; UNSUPPORTED falls back to REQUEST_DATA_STREAM; a silence measures again.
- FailsafeWatch: the words of its GCS failsafe in time take it back, none by the wait's end
  (or another station heard) is a takeover with why; the window after an outage is spent
  once taken; parameter reads go ``command_retry`` s apart, the newer name after the older;
  a value out of range changes nothing.
- TargetReports / DestinationWatch: a report of a target sent is the service's (the older
  forgotten), one within the slack of degE7 too, another is a takeover; the report gate holds
  targets back until an input that arrived after it, a vehicle that reported before and
  reports nothing since is its operator's.
- SourceFilter: on a vehicle's key only its autopilot's messages are taken: another system,
  another component (an autopilot's heartbeat on one named with the setting), a heartbeat that
  is no Rover's are counted, each named once.
- OriginWatch: asked ``command_retry`` s after its first heartbeat, ORIGIN_REQUESTS times;
  its ack is told from a station's; the first origin is the world frame's, journaled before
  it is taken, a far one is counted and the frame kept.
- RebootWatch: samples behind the newest are a reboot only when REBOOT_SAMPLES of them keep
  coming for REBOOT_CONFIRM s (then the vehicle is out, journaled first); a live sample whose
  clock lags the vehicle's carried-on clock by REBOOT_LAG s is a restarted clock.
- Handover: the service watches a vehicle while the mission runs, is paused or stopped, and
  commands it only while it runs or is paused; a takeover is journaled and counted once.
- StepBudget: a budget lowered to the steps done (a staged step's bearing counted) makes the
  vehicles at it done, and completes the mission only when none is left to drive.
- VehicleAsks, OwnChanges: a request goes only to the service's vehicle on a live link whose
  clock went on (a failsafe read also while its words are awaited); a heartbeat showing the
  service's own HOLD, or a GUIDED it asked for, is no change of someone else's.
"""

from __future__ import annotations

from collections import Counter
from types import SimpleNamespace

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.autopilot import (
    GUIDED, HOLD, CommandAck, DataStream, GlobalOrigin, MessageInterval, MissionAck, MissionRequest, ParamRead,
    ParamValue, ReportedTarget, RequestMessage)
from robustloc.service.failsafe_watch import (
    NO_FAILSAFE_WORDS, NOT_RESUMED, PARAM_READS, FailsafeWatch)
from robustloc.service.origins import ORIGIN_REQUESTS, ORIGINS_AGREE_M, OriginWatch
from robustloc.service.sources import SourceFilter
from robustloc.service.target_reports import TARGET_REPORT_M, DestinationWatch, TargetReports
from robustloc.service.telemetry_rates import (
    RATE_REQUESTS, RATE_SAMPLES, TelemetryRates, median_gap, newest_of, rates_afresh, sent_every)
from robustloc.service.asks import VehicleAsks
from robustloc.service.budgets import StepBudget
from robustloc.service.handover import Handover
from robustloc.service.own_changes import shows_uncommanded
from robustloc.service.reboots import REBOOT_CONFIRM, REBOOT_LAG, REBOOT_SAMPLES, RebootWatch, clock_restarted
from robustloc.service.states import Control, Link, Mission, Phase
from robustloc.service.vehicles import VehicleState

POS, ATT = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE


class Owner:
    """What a part uses of its VehicleControl: config, counters, reject, _send_command, handover."""

    def __init__(self, **config) -> None:
        self.config = SimpleNamespace(**{"autopilot_component": 1, "telemetry_rate_hz": 4.0, "command_retry": 1.0, "heartbeat_timeout": 3.0,
                                         "system_id": 245, "auto_resume_after_own_failsafe": True,
                                         "target_reports": True, **config})
        self.counters: Counter = Counter()
        self.refused: list[tuple[str, str]] = []
        self.sent: list = []
        self.takeovers: list[tuple[int, str]] = []   # Handover.take and Handover.by_station alike
        self.journaled: list = []
        self.journal = SimpleNamespace(append=lambda kind, ev, vehicle=None: self.journaled.append((kind, ev)))
        self.world_frame_origin, self.world_origin_from, self.world_origin_restored = None, None, False
        self.estimates = 0
        self.retried: list[int] = []
        self.watching = True
        self.handover = SimpleNamespace(take=self._took, by_station=self._took, watching=lambda vs: self.watching)
        self.waits = SimpleNamespace(waited=self._waited)

    def _took(self, vs: VehicleState, reason: str) -> None:
        self.takeovers.append((vs.vehicle, reason))

    def _waited(self, since: float, now: float) -> float:
        return now - since

    def _retry_withheld(self, vs: VehicleState, now: float) -> None:
        self.retried.append(vs.vehicle)

    def publish_estimate(self) -> None:
        self.estimates += 1

    def reject(self, key: str, reason: str, publish: bool = True) -> None:
        self.counters[f"rejected.{key}"] += 1
        self.refused.append((key, reason))

    def _send_command(self, vs: VehicleState, cmd) -> None:
        self.sent.append(cmd)


def _vehicle(hz: float, samples: int = RATE_SAMPLES, attitude: bool = False) -> VehicleState:
    vs = VehicleState(1)
    for k in range(samples):
        vs.telemetry.append((k / hz, 0.0, 0.0))
        if attitude:
            vs.rates.attitude(k / hz)
    return vs


def test_median_gap_skips_repeats_and_needs_two_times():
    assert median_gap([]) == 0.0 and median_gap([3.0]) == 0.0
    assert median_gap([0.0, 1.0, 1.0, 3.0, 3.5]) == 1.0


def test_a_slow_vehicle_is_asked_each_retry_then_given_up_on():
    owner, vs = Owner(), _vehicle(1.0)
    rates = TelemetryRates(owner)
    for k in range(RATE_REQUESTS + 2):
        rates.ask(vs, 10.0 + k)
        rates.ask(vs, 10.5 + k)   # within command_retry of the last: nothing
    asked = [c for c in owner.sent if isinstance(c, MessageInterval)]
    assert [c.msg_id for c in asked] == [POS] * RATE_REQUESTS, asked
    assert all(c.interval_us == 250_000 for c in asked)
    assert owner.counters["vehicle.message_interval_unanswered"] == 1 and POS in vs.rates.settled
    assert owner.refused and "did not answer SET_MESSAGE_INTERVAL of LOCAL_POSITION_NED" in owner.refused[0][1]


def test_its_samples_at_the_rate_settle_a_request_whose_answer_was_lost():
    owner, vs = Owner(), _vehicle(1.0)
    rates = TelemetryRates(owner)
    rates.ask(vs, 10.0)
    assert vs.rates.pending == POS and len(owner.sent) == 1
    t = vs.telemetry_time
    for k in range(1, RATE_SAMPLES + 1):
        vs.telemetry.append((t + k / 4.0, 0.0, 0.0))
    rates.ask(vs, 11.0)
    assert vs.rates.pending is None and POS in vs.rates.settled and len(owner.sent) == 1
    assert owner.counters["vehicle.message_interval_seen"] == 1 and not owner.refused


def test_a_vehicle_at_the_rate_is_not_asked():
    owner, vs = Owner(), _vehicle(10.0, attitude=True)
    TelemetryRates(owner).ask(vs, 10.0)
    assert owner.sent == [] and vs.rates.settled == {POS, ATT}
    assert owner.counters["vehicle.telemetry_rate_met"] == 2


def test_an_answer_with_none_in_flight_is_only_counted():
    owner, vs = Owner(), _vehicle(1.0)
    TelemetryRates(owner).on_ack(vs, CommandAck(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED), 10.0)
    assert owner.counters["vehicle.message_interval_ack_unmatched"] == 1 and vs.rates.settled == set()


@pytest.mark.parametrize("result, fallback", [(M.MAV_RESULT_UNSUPPORTED, True), (M.MAV_RESULT_DENIED, False)])
def test_a_refusal_is_named_and_unsupported_falls_back_to_a_data_stream(result, fallback):
    owner, vs = Owner(), _vehicle(1.0)
    rates = TelemetryRates(owner)
    rates.ask(vs, 10.0)
    rates.on_ack(vs, CommandAck(M.MAV_CMD_SET_MESSAGE_INTERVAL, result), 10.2)
    streams = [c for c in owner.sent if isinstance(c, DataStream)]
    assert streams == ([DataStream(M.MAV_DATA_STREAM_POSITION, 4)] if fallback else [])
    name = M.enums["MAV_RESULT"][result].name.removeprefix("MAV_RESULT_")
    assert owner.counters[f"vehicle.message_interval_{name.lower()}"] == 1
    assert len(owner.refused) == 1 and f"LOCAL_POSITION_NED at 4 Hz: {name}" in owner.refused[0][1]
    assert vs.rates.pending is None and POS in vs.rates.settled


def test_a_silence_measures_again_on_samples_after_it():
    owner, vs = Owner(), _vehicle(1.0)
    rates = TelemetryRates(owner)
    rates.after_silence(vs)   # nothing found or asked yet: nothing to do again
    assert owner.counters["vehicle.telemetry_rate_recheck"] == 0
    rates.ask(vs, 10.0)
    rates.after_silence(vs)
    assert owner.counters["vehicle.telemetry_rate_recheck"] == 1 and vs.rates.pending is None
    assert vs.rates.since[POS] == newest_of(vs, POS) and sent_every(vs, POS, vs.rates.since[POS]) is None
    rates_afresh(vs)
    assert vs.rates.settled == set() and vs.rates.requests == 0


def test_zero_rate_asks_nothing():
    owner, vs = Owner(telemetry_rate_hz=0.0), _vehicle(1.0)
    TelemetryRates(owner).ask(vs, 10.0)
    assert owner.sent == [] and sent_every(vs, POS) == pytest.approx(1.0)


def _back(mode=HOLD, armed=True) -> VehicleState:
    """A vehicle whose link came back at 100 s (lost at 95 s), found in ``mode``."""
    vs = VehicleState(1, mode=mode, armed=armed, lost_heard=95.0, back_wall=100.0, arrived_last=100.0)
    vs.failsafe.station, vs.failsafe.action = 245, 2   # its GCS failsafe watches the service, HOLD
    return vs


def test_its_gcs_failsafe_said_in_time_takes_it_back_and_spends_the_window():
    owner, vs = Owner(), _back()
    watch = FailsafeWatch(owner)
    assert watch.window_open(vs, 101.0) and not watch.window_open(vs, 107.0)   # 2 heartbeat_timeout
    auto, said, why = watch.judge_return(vs, back=True)
    assert (auto, said, why) == (True, None, "")
    watch.await_words(vs, "left GUIDED/armed", 101.0)
    assert vs.failsafe.wait == ("left GUIDED/armed" + NOT_RESUMED, 104.0)
    assert owner.counters["vehicle.failsafe_words_awaited"] == 1
    assert not watch.judge_wait(vs)   # nothing heard yet, the wait not over
    assert watch.on_status_text(vs, "GCS Failsafe Cleared ", 102.0)   # its words, spaces aside
    assert watch.judge_wait(vs) and vs.failsafe.wait is None and vs.failsafe.taken == 100.0
    assert owner.counters["vehicle.own_failsafe_said"] == 1 and owner.takeovers == []
    assert not watch.window_open(vs, 101.0)   # taken once: a failsafe's mode next is a new change


def test_no_word_by_the_end_of_the_wait_is_its_operators():
    owner, vs = Owner(), _back()
    watch = FailsafeWatch(owner)
    watch.await_words(vs, "left", 101.0)
    assert not watch.on_status_text(vs, "PreArm: Throttle below failsafe", 103.0)
    vs.arrived_last = 104.5   # an input that arrived after the wait's end
    assert watch.judge_wait(vs) and vs.failsafe.wait is None
    assert owner.takeovers == [(1, "left" + NOT_RESUMED + NO_FAILSAFE_WORDS)]
    assert owner.counters["vehicle.failsafe_unsaid"] == 1


def test_a_station_heard_makes_its_words_no_evidence():
    owner, vs = Owner(), _back()
    vs.station_heard = (255, 97.0)
    watch = FailsafeWatch(owner)
    watch.on_status_text(vs, "GCS Failsafe", 99.0)
    auto, said, why = watch.judge_return(vs, back=True)
    assert auto and said is False and "system 255" in why and vs.failsafe.taken is None
    assert watch.judge_return(vs, back=False)[0] is False
    owner.config.auto_resume_after_own_failsafe = False
    assert watch.judge_return(_back(), back=True) == (False, None, "")


def test_failsafe_parameters_are_read_apart_and_checked():
    owner, vs = Owner(), VehicleState(1)
    watch = FailsafeWatch(owner)
    for t in (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0):
        watch.ask_params(vs, t)
    names = [c.name for c in owner.sent if isinstance(c, ParamRead)]
    assert names == ["SYSID_MYGCS", "FS_ACTION"] + ["SYSID_MYGCS", "MAV_GCS_SYSID", "FS_ACTION"] * (PARAM_READS - 1)
    assert owner.counters["vehicle.param_reads_exhausted"] == 1
    watch.on_param_value(vs, ParamValue("FS_ACTION", 2.5))
    watch.on_param_value(vs, ParamValue("SYSID_MYGCS", 0.0))
    assert (vs.failsafe.station, vs.failsafe.action) == (None, None) and len(owner.refused) == 2
    watch.on_param_value(vs, ParamValue("MAV_GCS_SYSID", 245.0))
    watch.on_param_value(vs, ParamValue("CRUISE_SPEED", 2.0))
    assert vs.failsafe.station == 245 and owner.counters["vehicle.failsafe_param"] == 1


def test_a_report_of_a_target_sent_is_the_services_and_forgets_the_older():
    r = TargetReports()
    r.expect(1.0, 2.0, 10.0)
    r.expect(1.0, 2.0, 11.0)   # a re-send: one entry
    r.expect(3.0, 4.0, 12.0)
    assert list(r.own) == [(1.0, 2.0), (3.0, 4.0)] and r.own_wall == 10.0 and not r.shown
    assert r.reports_own(3.0 + 0.9 * TARGET_REPORT_M, 4.0) and list(r.own) == [(3.0, 4.0)] and r.shown
    assert not r.reports_own(1.0, 2.0)   # gone past it
    r.forget()
    assert not r.own and r.own_wall is None and not r.shown


def test_a_destination_the_service_did_not_send_is_a_takeover():
    owner, vs = Owner(), VehicleState(1, mode=GUIDED, armed=True)
    watch = DestinationWatch(owner)
    vs.reports.expect(1.0, 2.0, 0.0)
    watch.on_reported_target(vs, ReportedTarget(1.0, 2.0, geodetic=False), 1.0, 1.0)
    assert owner.takeovers == [] and vs.reports.last == 1.0
    watch.on_reported_target(vs, ReportedTarget(9.0, 9.0, geodetic=False), 2.0, 2.0)
    assert owner.takeovers and "(9.00, 9.00) m the service did not send" in owner.takeovers[0][1]
    vs2 = VehicleState(2, mode=GUIDED)
    vs2.reports.expect(1.0, 2.0, 0.0)
    watch.on_reported_target(vs2, ReportedTarget(47.0, 8.0, geodetic=True), 1.0, 1.0)
    assert owner.counters["vehicle.target_report_unplaced"] == 1   # no EKF origin to place it


def test_a_mission_ack_after_its_requests_is_an_upload_and_one_without_a_guided_waypoint():
    owner, vs = Owner(), VehicleState(1, mode=GUIDED, armed=True)
    watch = DestinationWatch(owner)
    watch.on_mission_request(vs, MissionRequest(255), 10.0)
    watch.on_mission_ack(vs, MissionAck(M.MAV_MISSION_ACCEPTED, 255), 11.0)
    assert owner.takeovers == [] and vs.station_heard is None   # the end of an upload
    watch.on_mission_ack(vs, MissionAck(M.MAV_MISSION_ACCEPTED, 245), 12.0)   # the service's own: not another's
    watch.on_mission_ack(vs, MissionAck(M.MAV_MISSION_ACCEPTED, 255), 12.0)   # no request before it
    assert owner.takeovers == [(1, "system 255 gave it a guided waypoint (MISSION_ACK accepted)")]
    assert vs.station_heard == (255, 12.0) and owner.counters["mavlink.mission_ack_for_other"] == 2


def test_the_report_gate_holds_targets_until_an_input_after_it():
    owner, vs = Owner(), VehicleState(1, mode=GUIDED, armed=True, back_wall=100.0)
    watch = DestinationWatch(owner)
    vs.reports.expect(1.0, 2.0, 0.0)
    vs.reports.last = 90.0   # it reported its destination before the outage
    vs.origin = (47.0, 8.0, 500.0)
    watch.await_report(vs, 100.0, 100.0)
    assert vs.reports.gate == 103.0 and vs.reports.gate_expects
    vs.arrived_last = 102.0
    assert not watch.gate_open(vs, 102.0)
    watch.on_reported_target(vs, ReportedTarget(1.0, 2.0, geodetic=False), 102.5, 102.5)
    assert vs.reports.gate is None and owner.retried == [1] and watch.gate_open(vs, 102.6)
    watch.await_report(vs, 110.0, 110.0)   # a second outage: nothing reported since
    vs.back_wall, vs.arrived_last = 110.0, 113.5
    assert not watch.gate_open(vs, 113.5) and owner.counters["vehicle.destination_cleared"] == 1
    assert "reports no destination since its link came back" in owner.takeovers[-1][1]


def test_the_origin_is_asked_after_a_retry_and_its_ack_told_from_a_stations():
    owner, vs = Owner(), VehicleState(1)
    watch = OriginWatch(owner)
    watch.ask(vs, 0.0)
    assert owner.sent == []   # no heartbeat yet
    watch.heard(vs, 0.0)
    for t in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0):
        watch.ask(vs, t)
    assert owner.sent == [RequestMessage(M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)] * ORIGIN_REQUESTS
    ack = CommandAck(M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_DENIED)
    assert watch.on_request_ack(vs, ack) and owner.counters["vehicle.request_message_refused"] == 1
    assert not watch.on_request_ack(vs, ack)   # none awaited: a ground station's
    assert not watch.on_request_ack(vs, CommandAck(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_DENIED))


def test_the_first_origin_is_the_world_frames_and_a_far_one_is_counted():
    owner, one, two = Owner(), VehicleState(1), VehicleState(2)
    watch = OriginWatch(owner)
    watch.on_origin(one, GlobalOrigin(0.0, 0.0, 0.0), rebooted=False)
    assert owner.counters["vehicle.origin_zero"] == 1 and owner.world_frame_origin is None
    watch.on_origin(one, GlobalOrigin(47.0, 8.0, 500.0), rebooted=True)
    assert owner.counters["vehicle.origin_after_reboot"] == 1 and one.origin is None
    watch.on_origin(one, GlobalOrigin(47.0, 8.0, 500.0), rebooted=False)
    assert owner.journaled == [("origin", {"origin": [47.0, 8.0, 500.0], "vehicle": 1})]
    assert owner.world_frame_origin == (47.0, 8.0, 500.0) and owner.estimates == 1
    watch.on_origin(two, GlobalOrigin(47.0 + 10 * ORIGINS_AGREE_M / 111e3, 8.0, 500.0), rebooted=False)
    assert owner.counters["vehicle.origin_mismatch"] == 1 and owner.world_frame_origin == (47.0, 8.0, 500.0)
    watch.on_origin(two, GlobalOrigin(91.0, 8.0, 500.0), rebooted=False)
    assert owner.counters["rejected.mavlink"] == 1


def _frame(msg, system: int, component: int):
    """``msg`` as the service gets it: encoded by a node (system, component), parsed back."""
    sender = M.MAVLink(None, srcSystem=system, srcComponent=component)
    return M.MAVLink(None).parse_char(msg.pack(sender))


def _heartbeat(system: int = 1, component: int = 1, autopilot: int = M.MAV_AUTOPILOT_ARDUPILOTMEGA,
               kind: int = M.MAV_TYPE_GROUND_ROVER):
    return _frame(M.MAVLink_heartbeat_message(kind, autopilot, 0, 15, 0, 3), system, component)


def test_only_its_autopilots_messages_are_taken():
    owner, vs = Owner(), VehicleState(1)
    source = SourceFilter(owner)
    assert source.takes(vs, _heartbeat())
    assert not source.takes(vs, _heartbeat(system=7)) and vs.other_systems == {7}
    assert owner.counters["mavlink.wrong_system"] == 1
    assert not source.takes(vs, _heartbeat(component=191))   # an autopilot's heartbeat on another component
    assert vs.other_autopilots == {191} and "set autopilot_component = 191" in owner.refused[-1][1]
    camera = _heartbeat(component=100, autopilot=M.MAV_AUTOPILOT_INVALID, kind=M.MAV_TYPE_CAMERA)
    assert not source.takes(vs, camera) and not source.takes(vs, camera)
    assert vs.other_components == {191, 100} and owner.counters["mavlink.other_component"] == 3
    assert len(owner.refused) == 2   # each component named once
    px4 = _heartbeat(autopilot=M.MAV_AUTOPILOT_PX4)
    assert not source.takes(vs, px4) and not source.takes(vs, px4)
    assert vs.not_rover.startswith("autopilot 12") and owner.counters["mavlink.not_rover"] == 2
    assert len(owner.refused) == 3   # its reason named once
    assert source.takes(vs, _heartbeat()) and vs.not_rover is None


class Fleet(Owner):
    """An owner with vehicles and a mission: what RebootWatch, Handover and StepBudget use besides."""

    def __init__(self, *vehicles: VehicleState, mission: Mission = Mission.RUNNING, **config) -> None:
        super().__init__(**config)
        self.vehicles = {vs.vehicle: vs for vs in vehicles}
        self.mission, self.missions, self._staged = mission, [], []
        self.journal.append_many = lambda events: self.journaled.extend((k, ev) for k, _v, ev in events)
        self.step_budget = SimpleNamespace(check_completion=lambda: self.missions.append("check"))

    def _set_mission(self, state: Mission, reason: str, also=None, then=None) -> None:
        self.journal.append_many(list(also or []))
        if then is not None:
            then()
        self.mission = state
        self.missions.append((state, reason))


def _at(vs: VehicleState, t: float, arrived: float) -> VehicleState:
    vs.telemetry.append((t, 0.0, 0.0))
    vs.newest_arrived = arrived
    return vs


def test_samples_behind_the_newest_are_a_reboot_only_when_they_keep_coming():
    """Fewer than REBOOT_SAMPLES, or for less than REBOOT_CONFIRM s of their arrivals, they are
    a reordered or re-delivered burst; then the vehicle is out, the one left stops the mission."""
    few, quick = _at(VehicleState(3, link=Link.READY), 50.0, 100.0), _at(VehicleState(4, link=Link.READY), 50.0, 100.0)
    watch = RebootWatch(Fleet(few, quick))
    for k in range(REBOOT_SAMPLES - 1):   # one too few, over more than REBOOT_CONFIRM s
        watch.clock_back(few, 0.1 * k, 100.0, 100.0 + 2 * REBOOT_CONFIRM * k)
    for k in range(REBOOT_SAMPLES + 3):   # more than enough, all within REBOOT_CONFIRM s
        watch.clock_back(quick, 0.1 * k, 100.0, 100.0 + 0.9 * REBOOT_CONFIRM * k / (REBOOT_SAMPLES + 2))
    assert few.link == quick.link == Link.READY and few.back_count == REBOOT_SAMPLES - 1
    vs, other = _at(VehicleState(1, link=Link.READY), 50.0, 100.0), VehicleState(2, phase=Phase.OUT)
    owner = Fleet(vs, other)
    watch = RebootWatch(owner)
    for k in range(REBOOT_SAMPLES):   # REBOOT_SAMPLES over REBOOT_CONFIRM s: the last one confirms it
        assert vs.link == Link.READY and not owner.journaled
        watch.clock_back(vs, 0.1 * k, 100.0, 100.0 + REBOOT_CONFIRM * k / (REBOOT_SAMPLES - 1))
    assert vs.link == Link.REBOOTED and vs.phase == Phase.OUT and owner.counters["vehicle.rebooted"] == 1
    assert [ev["link"] for kind, ev in owner.journaled if kind == "control"] == ["rebooted"]
    assert owner.missions == [(Mission.STOPPED, "every vehicle rebooted")]


def test_a_live_sample_lagging_the_carried_on_clock_is_a_restarted_clock():
    vs = _at(VehicleState(1), 10.0, 100.0)
    assert not clock_restarted(vs, 0.5, 100.5)   # nothing behind it, nor a boot-like change: not judged
    vs.back_since = 100.2
    assert clock_restarted(vs, 10.5 - REBOOT_LAG, 100.5)
    assert not clock_restarted(vs, 10.5 - REBOOT_LAG + 0.01, 100.5)   # within a live stream's delay
    vs.catching_up = True   # an outage's frames come late: not judged so
    assert not clock_restarted(vs, 0.5, 100.5)


@pytest.mark.parametrize("mission, watching, commanding", [
    (Mission.IDLE, False, False), (Mission.RUNNING, True, True), (Mission.PAUSED, True, True),
    (Mission.STOPPED, True, False), (Mission.COMPLETED, False, False)])
def test_the_service_watches_and_commands_its_vehicle_by_the_mission(mission, watching, commanding):
    vs = VehicleState(1, link=Link.READY)
    handover = Handover(Fleet(vs, mission=mission))
    assert (handover.watching(vs), handover.commanding(vs)) == (watching, commanding)
    vs.control = Control.OPERATOR
    assert not handover.watching(vs) and not handover.commanding(vs)


def test_a_takeover_is_journaled_and_counted_once_and_a_station_s_drops_the_ready_link():
    vs = _at(VehicleState(1, link=Link.READY, mode=GUIDED, armed=True), 7.0, 100.0)
    owner = Fleet(vs)
    handover = Handover(owner)
    handover.by_station(vs, "system 255 sent it DO_SET_MODE")
    handover.take(vs, "again")
    assert vs.control == Control.OPERATOR and vs.operator_since == 7.0 and vs.link == Link.CONFIGURING
    assert [(kind, ev["control"], ev["since"]) for kind, ev in owner.journaled] == [("control", Control.OPERATOR, 7.0)]
    assert owner.counters["vehicle.paused_by_operator"] == 1 and owner.refused[0][0] == "vehicle"


def test_a_lowered_budget_completes_the_mission_only_with_no_vehicle_left_to_drive():
    one, two = VehicleState(1, steps=3), VehicleState(2, steps=1)
    owner = Fleet(one, two)
    budget = StepBudget(owner)
    assert budget.over(2) == ([one], None)   # vehicle 2 still drives
    owner._staged = [("bearing", 2, {"completes_step": True})]   # its step's bearing: counted
    assert budget.staged_steps() == {2}
    over, done = budget.over(2)
    assert over == [one, two] and done == ("step budget lowered to 2 steps per vehicle, below the steps done "
                                           "(vehicle 1: 3, vehicle 2: 2)")
    owner.mission = Mission.COMPLETED
    assert budget.over(2) == ([], None)   # over: nothing to lower


def test_requests_go_only_to_the_services_vehicle_on_a_live_link_whose_clock_went_on():
    vs = VehicleState(1, link=Link.READY)
    assert VehicleAsks.may_ask(vs)
    vs.clock_checked = False
    assert not VehicleAsks.may_ask(vs) and VehicleAsks.may_ask(vs, failsafe_read=True)
    vs.clock_checked, vs.failsafe.wait = True, ("its words", 10.0)
    assert not VehicleAsks.may_ask(vs) and VehicleAsks.may_ask(vs, failsafe_read=True)
    for link, control in ((Link.LOST, Control.SERVICE), (Link.REBOOTED, Control.SERVICE),
                          (Link.READY, Control.OPERATOR)):
        assert not VehicleAsks.may_ask(VehicleState(1, link=link, control=control), failsafe_read=True)


def test_a_heartbeat_showing_the_services_own_change_is_no_one_elses():
    vs = VehicleState(1, mode=HOLD, armed=True, own_change=(HOLD, None, 5.0))
    assert not shows_uncommanded(vs, (GUIDED, True), restored=False) and vs.own_change is None
    vs.mode = 0   # MANUAL: no change of the service's
    assert shows_uncommanded(vs, (GUIDED, True), restored=False)
    vs.mode, vs.guided_asked = GUIDED, True   # the GUIDED it asked for
    assert not shows_uncommanded(vs, (HOLD, True), restored=False) and not vs.guided_asked
    assert shows_uncommanded(vs, (HOLD, True), restored=False)   # one it did not ask for: a station's
    assert not shows_uncommanded(vs, None, restored=False)   # first heard: nothing to judge against

