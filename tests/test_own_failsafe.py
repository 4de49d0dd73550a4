"""``auto_resume_after_own_failsafe``: the decision, in process over a real journal. A
failsafe's mode (armed) seen just after the service's link came back is taken back only when
the vehicle's own words say it was its GCS failsafe (Rover's "GCS Failsafe", or "GCS Failsafe
Cleared" once the service's heartbeat reaches it again) and no other ground station was heard
driving it around the outage; otherwise, or with no word within ``heartbeat_timeout`` s, the
human wins. Over the SITL, a UDP fade and a station: tests/test_failsafe_station.py."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from robustloc.bridges.autopilot import GUIDED, HOLD, RTL, Mode
from robustloc.service.failsafe_watch import (
    NO_FAILSAFE_WORDS, NOT_RESUMED, PARAM_READS, FailsafeFacts, failsafe_evidence, failsafe_setup, failsafe_words)
from robustloc.service.vehicles import VehicleState
from test_faults_reboot import Rovers

LEFT = "left GUIDED/armed (mode 4, armed True) without a command of the service while its link was lost"


@pytest.mark.parametrize("text,said", [
    ("GCS Failsafe", True), ("GCS Failsafe Cleared", True), ("  GCS Failsafe\x00", True),
    ("Throttle Failsafe", False), ("Throttle Failsafe Cleared", False), ("EKF Failsafe", False),
    ("GCS Failsafe?", None), ("Failsafe - Continuing Auto Mode", None), ("PreArm: Throttle below failsafe", None),
    ("Mode HOLD (failsafe)", None),   # words of a mode change (Rover says none): no failsafe event
    ("Throttle armed", None), ("ArduRover V4.5.7", None), ("", None),
    # Rover's other failsafes, in its own words: its RC link's (Rover/radio.cpp) and its EKF's
    # (Rover/ekf_check.cpp: HOLD, one of FAILSAFE_MODES, in lower case and with a "!")
    ("Radio Failsafe", False), ("Radio Failsafe Cleared", False),
    ("EKF failsafe!", False), ("EKF failsafe cleared", False),
    # its crash check's (Rover/crash_check.cpp): HOLD with mode reason CRASH_FAILSAFE
    ("Crash: Going to HOLD", False), ("Crash: Disarming", False),
])
def test_which_words_are_a_gcs_failsafes(text, said):
    assert failsafe_words(text.rstrip("\x00")) is said


@pytest.mark.parametrize("station,other,gcs,after_restart,want", [
    (None, None, 101.0, False, True),               # its words, after the outage began
    (None, None, 99.0, False, None),                # words of an earlier failsafe, before it: none of this one
    (None, None, None, False, None),                # no word yet
    ((255, 98.0), None, 101.0, False, False),       # a station heard driving it just before the outage
    ((255, 90.0), None, 101.0, False, True),        # ... long before it: not around this outage
    ((255, 102.0), None, 101.0, False, False),      # ... during it (heard on its command key)
    (None, ("Throttle Failsafe", 101.5), 101.0, False, False),   # its RC link's failsafe too
    (None, ("Throttle Failsafe", 90.0), 101.0, False, True),     # ... an old one
    (None, None, 5.0, True, True),                  # a restart of ours: all heard since it counts
])
def test_the_evidence_of_a_failsafe_for_the_services_link(station, other, gcs, after_restart, want):
    vs = VehicleState(1, lost_heard=None if after_restart else 100.0, back_after_restart=after_restart,
                      station_heard=station, mode=HOLD,
                      failsafe=FailsafeFacts(other_said=other, gcs_said=gcs, station=245, action=2))
    said, why = failsafe_evidence(vs, margin=3.0, system_id=245, reads_left=False)
    assert said is want
    assert bool(why) == (want is False)
    if station is not None and want is False:
        assert why == f"a ground station (system {station[0]}) was heard driving it around the outage"
    elif other is not None and want is False:
        assert why == ('its own words name another failsafe ("Throttle Failsafe"), not the GCS failsafe of the '
                       "service's link")


def _lost(tmp_path, **cfg) -> Rovers:
    """Driven 4 steps with ``auto_resume_after_own_failsafe``, then its heartbeat lost."""
    return _lost_from(Rovers(tmp_path, vehicles=(1,), auto_resume_after_own_failsafe=cfg.pop("auto", True), **cfg))


def _lost_from(rig: Rovers) -> Rovers:
    """``rig`` driven 4 steps, then its heartbeat lost."""
    for _ in range(4):
        rig.step(1)
    rig.now += 10.0
    rig.core.tick(rig.now)
    assert rig.core.vehicles[1].link == "lost"
    return rig


def _say(rig: Rovers, text: str) -> None:
    rig.msg(1, rig.mav[1].statustext_encode(mavlink2.MAV_SEVERITY_WARNING, text.encode()))


def _back(rig: Rovers, mode: int, seconds: float) -> None:
    """Its heartbeat (``mode``, armed) and telemetry at 2 Hz for ``seconds`` s."""
    for _ in range(int(seconds / 0.5)):
        rig.heartbeat(1, mode, True)
        rig.t_ms[1] += 500
        rig.position(1)
        rig.now += 0.5
        rig.core.tick(rig.now)


def _set_modes(rig: Rovers, since: int) -> list[int]:
    return [int(m.param2) for vv, m in rig.out.sent[since:] if m.get_type() == "COMMAND_LONG"
            and m.command == mavlink2.MAV_CMD_DO_SET_MODE]


@pytest.mark.parametrize("when", ["before", "after"])
def test_its_gcs_failsafe_said_is_taken_back(tmp_path, when):
    """"GCS Failsafe" recovered from the outage before the heartbeat in HOLD (taken at once),
    or "GCS Failsafe Cleared" after it (nothing sent until it comes)."""
    rig = _lost(tmp_path)
    try:
        vs, n = rig.core.vehicles[1], len(rig.out.sent)
        if when == "before":
            _say(rig, "GCS Failsafe")
        _back(rig, HOLD, 1.0)
        assert vs.control == "service"
        if when == "after":
            assert vs.failsafe.wait is not None and rig.out.sent[n:] == []   # nothing while it waits
            assert rig.core.counters["vehicle.failsafe_words_awaited"] == 1
            _say(rig, "GCS Failsafe Cleared")
            assert vs.failsafe.wait is None and rig.core.counters["vehicle.own_failsafe_said"] == 1
        _back(rig, HOLD, 2.0)
        assert vs.control == "service" and GUIDED in _set_modes(rig, n)
        assert rig.core.counters["vehicle.paused_by_operator"] == 0
    finally:
        rig.journal.close()


def test_no_word_of_a_failsafe_is_a_humans_hold(tmp_path):
    """A station's HOLD made while the service heard nothing: no word within heartbeat_timeout s
    of arrivals, paused by its operator, the reason saying why it was not taken back."""
    rig = _lost(tmp_path)
    try:
        vs, n = rig.core.vehicles[1], len(rig.out.sent)
        _back(rig, HOLD, rig.config.heartbeat_timeout)
        assert vs.control == "service" and vs.failsafe.wait is not None
        _back(rig, HOLD, 1.0)
        assert vs.control == "paused-by-operator" and vs.failsafe.wait is None
        assert vs.control_reason == LEFT + NOT_RESUMED + NO_FAILSAFE_WORDS, vs.control_reason
        assert rig.core.counters["vehicle.failsafe_unsaid"] == 1
        health = rig.core.health(worker_alive=True)
        assert health["vehicles_paused_by_operator"] == [1] and health["not_resumed"] == {1: NO_FAILSAFE_WORDS}
        _say(rig, "GCS Failsafe Cleared")   # too late: the human's it stays
        _back(rig, HOLD, 2.0)
        assert vs.control == "paused-by-operator" and rig.out.sent[n:] == []
    finally:
        rig.journal.close()


def test_a_station_heard_while_its_link_was_lost_makes_the_failsafe_the_humans(tmp_path):
    """A station's HOLD on the vehicle's command key, heard while its link is lost (the service
    is not driving it then, so it is no takeover yet): the HOLD seen after is the human's,
    whatever the vehicle says of its failsafe."""
    rig = _lost(tmp_path)
    try:
        vs, n = rig.core.vehicles[1], len(rig.out.sent)
        station = mavlink2.MAVLink(None, 255, 190)
        hold = station.command_long_encode(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, HOLD, 0, 0, 0, 0, 0)
        rig.core.handover.other_station(1, mavlink2.MAVLink(None, 0, 0).parse_buffer(bytes(hold.pack(station)))[0])
        assert vs.control == "service" and vs.station_heard[0] == 255
        _say(rig, "GCS Failsafe")
        _back(rig, HOLD, 1.0)
        assert vs.control == "paused-by-operator"
        assert vs.control_reason == LEFT + NOT_RESUMED + "a ground station (system 255) was heard driving it around " \
                                                         "the outage", vs.control_reason
        assert rig.out.sent[n:] == []
    finally:
        rig.journal.close()


def test_a_station_is_heard_at_its_frames_arrival_not_when_the_worker_took_it(tmp_path):
    """The station's frame is stamped with its arrival (the daemon's, as every frame of the
    vehicle's is), not the worker's clock when it took it: a worker behind on its input does
    not move the station into (or out of) the outage's window."""
    rig = _lost(tmp_path)
    try:
        vs = rig.core.vehicles[1]
        station = mavlink2.MAVLink(None, 255, 190)
        hold = station.command_long_encode(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, HOLD, 0, 0, 0, 0, 0)
        msg = mavlink2.MAVLink(None, 0, 0).parse_buffer(bytes(hold.pack(station)))[0]
        came = rig.now - 4.0   # it arrived 4 s before the worker took it
        rig.core.handover.other_station(1, msg, arrived=came)
        assert vs.station_heard == (255, came)
        rig.core.handover.other_station(1, msg)   # nothing stamped it: the worker's clock
        assert vs.station_heard == (255, rig.now)
    finally:
        rig.journal.close()


@pytest.mark.parametrize("then", ["throttle", "rtl"])
def test_what_follows_while_its_words_are_awaited_can_make_it_the_humans(tmp_path, then):
    """Its RC link's failsafe named, or its mode changed again, before a word of a GCS failsafe."""
    rig = _lost(tmp_path)
    try:
        vs, n = rig.core.vehicles[1], len(rig.out.sent)
        _back(rig, HOLD, 1.0)
        assert vs.failsafe.wait is not None
        if then == "throttle":
            _say(rig, "Throttle Failsafe")
            want = 'its own words name another failsafe ("Throttle Failsafe"), not the GCS failsafe of the ' \
                   "service's link"
        else:
            _back(rig, RTL, 0.5)
            want = "its mode changed again before it said a word of a GCS failsafe"
        assert vs.control == "paused-by-operator" and vs.control_reason.endswith(NOT_RESUMED + want), \
            vs.control_reason
        _say(rig, "GCS Failsafe Cleared")
        _back(rig, HOLD, 2.0)
        assert vs.control == "paused-by-operator" and rig.out.sent[n:] == []
    finally:
        rig.journal.close()


@pytest.mark.parametrize("words", ["EKF failsafe!", "Crash: Going to HOLD"])
def test_another_failsafe_said_in_the_outage_makes_the_hold_the_humans(tmp_path, words):
    """Rover's EKF failsafe ("EKF failsafe!", Rover/ekf_check.cpp) and its crash check
    ("Crash: Going to HOLD", Rover/crash_check.cpp) enter HOLD; its GCS failsafe may still say
    "GCS Failsafe" in the same outage (with FS_OPTIONS' failsafe active in HOLD). The HOLD
    seen when the link comes back is then not surely its GCS failsafe's: the human's, the
    reason naming the other failsafe's words."""
    rig = _lost(tmp_path)
    try:
        vs, n = rig.core.vehicles[1], len(rig.out.sent)
        _say(rig, words)
        _say(rig, "GCS Failsafe")
        _back(rig, HOLD, 1.0)
        assert vs.control == "paused-by-operator", vs.control_reason
        assert vs.control_reason == LEFT + NOT_RESUMED + (
            f'its own words name another failsafe ("{words}"), not the GCS failsafe of the '
            "service's link"), vs.control_reason
        assert GUIDED not in _set_modes(rig, n)
    finally:
        rig.journal.close()


def test_a_crash_while_its_link_is_up_is_named_in_the_takeovers_note(tmp_path):
    """The crash check's HOLD while the service's link is up: its operator's (the service
    did not command it), the note naming what the vehicle said just before."""
    rig = Rovers(tmp_path, vehicles=(1,), auto_resume_after_own_failsafe=True)
    try:
        for _ in range(4):
            rig.step(1)
        vs, n = rig.core.vehicles[1], len(rig.out.sent)
        _say(rig, "Crash: Going to HOLD")
        rig.heartbeat(1, HOLD, True)
        assert vs.control == "paused-by-operator", vs.control_reason
        assert vs.control_reason.endswith(
            ': just before, it said "Crash: Going to HOLD": that failsafe\'s action, most likely'), vs.control_reason
        assert GUIDED not in _set_modes(rig, n)
    finally:
        rig.journal.close()


def test_off_by_default_a_failsafe_said_is_still_the_operators(tmp_path):
    rig = _lost(tmp_path, auto=False)
    try:
        vs = rig.core.vehicles[1]
        _say(rig, "GCS Failsafe")
        _back(rig, HOLD, 0.5)
        assert vs.control == "paused-by-operator" and vs.control_reason == LEFT, vs.control_reason
        assert rig.core.health(worker_alive=True)["not_resumed"] == {}
        assert rig.core.counters["vehicle.failsafe_words_awaited"] == 0 and vs.failsafe.wait is None
        assert math.isfinite(vs.failsafe.gcs_said)
    finally:
        rig.journal.close()


@pytest.mark.parametrize("words", ["GCS Failsafe", "GCS Failsafe Cleared"])
def test_a_hold_after_its_failsafe_was_taken_back_is_the_humans(tmp_path, words):
    """Its GCS failsafe said and taken back, the vehicle GUIDED again (the service's): a HOLD
    a pilot makes next, still within 2 x heartbeat_timeout s of the link coming back (its RC
    mode switch: no ack nor command the service hears), is a new change, not the failsafe
    already taken back: the human's (before, the window and the words of the failsafe made it
    the vehicle's own failsafe again, and GUIDED was sent over the pilot's HOLD)."""
    rig = _lost(tmp_path)
    try:
        vs, n = rig.core.vehicles[1], len(rig.out.sent)
        if words == "GCS Failsafe":   # recovered from the outage, before the heartbeat in HOLD
            _say(rig, words)
        _back(rig, HOLD, 0.5)
        if words == "GCS Failsafe Cleared":   # once the service's heartbeat reaches it again
            _say(rig, words)
        _back(rig, HOLD, 0.5)
        assert vs.control == "service" and GUIDED in _set_modes(rig, n)
        _back(rig, GUIDED, 1.0)   # its GUIDED shows: the service's again
        assert (vs.control, vs.link) == ("service", "ready"), (vs.control, vs.link)
        assert rig.now - vs.back_wall < 2.0 * rig.config.heartbeat_timeout   # the premise: still in the window
        sent = len(rig.out.sent)
        _back(rig, HOLD, 1.0)   # the pilot's HOLD
        assert vs.control == "paused-by-operator", vs.control_reason
        assert vs.control_reason == "left GUIDED/armed (mode 4, armed True) without a command of the service", \
            vs.control_reason   # made after the link came back, and no failsafe's mode of the outage
        assert GUIDED not in _set_modes(rig, sent)
        assert rig.core.counters["vehicle.paused_by_operator"] == 1
    finally:
        rig.journal.close()


def test_a_resume_of_the_vehicle_while_its_words_are_awaited_hands_it_to_the_service(tmp_path):
    """``{"command": "resume", "vehicle": 1}`` while its failsafe's words are awaited: the
    operator says it is the service's, so the wait ends and it is configured (before, the reply
    said "already running", nothing was done, and once the wait ran out the vehicle was paused
    by its operator, the reason asking for the very resume that had been sent). The mission's
    resume, naming no vehicle, leaves the wait alone."""
    rig = _lost(tmp_path)
    try:
        vs, n = rig.core.vehicles[1], len(rig.out.sent)
        _back(rig, HOLD, 1.0)
        assert vs.failsafe.wait is not None and rig.out.sent[n:] == []
        mission = rig.core.request("mission", b'{"command": "resume"}')
        assert mission["ok"] and mission["mission"]["note"] == "already running", mission
        assert vs.failsafe.wait is not None and rig.out.sent[n:] == []
        reply = rig.core.request("mission", b'{"command": "resume", "vehicle": 1}')
        assert reply["ok"] and "note" not in reply["mission"], reply
        assert vs.failsafe.wait is None and GUIDED in _set_modes(rig, n)
        assert rig.core.counters["vehicle.failsafe_wait_resumed"] == 1
        _back(rig, HOLD, rig.config.heartbeat_timeout + 1.0)   # past the wait's end, no word
        assert vs.control == "service", vs.control_reason
        _back(rig, GUIDED, 1.0)
        assert (vs.control, vs.link) == ("service", "ready")
        assert rig.core.counters["vehicle.paused_by_operator"] == 0
        assert rig.core.counters.get("vehicle.failsafe_unsaid", 0) == 0
    finally:
        rig.journal.close()


@pytest.mark.parametrize("station,action,mode,reads_left,want,why", [
    (245, 2, HOLD, False, True, ""),
    (245, 1, RTL, False, True, ""),
    (245, 1, HOLD, False, True, ""),                  # Rover holds where it cannot enter RTL
    (245, 3, Mode.SMART_RTL, False, True, ""),
    (245, 4, RTL, False, False, "RTL (11) is not what its FS_ACTION 4 enters: changed by a human"),
    (245, 2, RTL, False, False, "RTL (11) is not what its FS_ACTION 2 enters: changed by a human"),
    (245, 0, HOLD, False, False, "HOLD (4) is not what its FS_ACTION 0 enters: changed by a human"),
    (255, 2, HOLD, False, False, "its GCS failsafe watches system 255 (SYSID_MYGCS), not the service's 245: "
                                 "another station's link"),
    (None, 2, HOLD, True, None, "its SYSID_MYGCS not known (PARAM_REQUEST_READ unanswered)"),
    (None, None, HOLD, False, False, "its SYSID_MYGCS and FS_ACTION not known (PARAM_REQUEST_READ unanswered)"),
    (245, None, HOLD, False, False, "its FS_ACTION not known (PARAM_REQUEST_READ unanswered)"),
])
def test_its_failsafe_parameters_decide_whose_link_and_which_mode(station, action, mode, reads_left, want, why):
    vs = VehicleState(1, mode=mode, failsafe=FailsafeFacts(station=station, action=action))
    assert failsafe_setup(vs, 245, reads_left) == (want, why)


def test_a_failsafe_watching_another_stations_heartbeat_is_the_humans(tmp_path):
    """SYSID_MYGCS 255: its "GCS Failsafe" is of a ground station's link, not the service's."""
    rig = Rovers(tmp_path, vehicles=(1,), heard=False, auto_resume_after_own_failsafe=True)
    rig.params[1]["SYSID_MYGCS"] = 255.0
    rig.heartbeat(1)
    try:
        rig = _lost_from(rig)
        vs, n = rig.core.vehicles[1], len(rig.out.sent)
        assert (vs.failsafe.station, vs.failsafe.action) == (255, 2)
        _say(rig, "GCS Failsafe")
        _back(rig, HOLD, 1.0)
        want = "its GCS failsafe watches system 255 (SYSID_MYGCS), not the service's 245: another station's link"
        assert vs.control == "paused-by-operator" and vs.control_reason == LEFT + NOT_RESUMED + want, vs.control_reason
        assert rig.core.health(worker_alive=True)["not_resumed"] == {1: want}
        assert GUIDED not in _set_modes(rig, n)
    finally:
        rig.journal.close()


def test_unanswered_reads_are_bounded_and_leave_the_failsafe_the_humans(tmp_path):
    """A vehicle that answers no PARAM_REQUEST_READ: PARAM_READS rounds ``command_retry`` s
    apart, counted; then its GCS failsafe said is the human's; nothing is read of it after."""
    rig = Rovers(tmp_path, vehicles=(1,), heard=False, auto_resume_after_own_failsafe=True)
    rig.params[1] = {}
    rig.heartbeat(1)
    try:
        rig.step(1)
        for _ in range(PARAM_READS + 2):
            rig.now += rig.config.command_retry
            rig.t_ms[1] += int(1000 * rig.config.command_retry)
            rig.heartbeat(1)
            rig.position(1)
            rig.core.tick(rig.now)
        reads = [m.param_id for v, m in rig.out.sent if m.get_type() == "PARAM_REQUEST_READ"]
        # the newer name (MAV_GCS_SYSID) only once the older went unanswered
        later = ["SYSID_MYGCS", "MAV_GCS_SYSID", "FS_ACTION"] * (PARAM_READS - 1)
        assert reads == ["SYSID_MYGCS", "FS_ACTION"] + later, reads
        assert rig.core.counters["command.param_read"] == len(reads)
        assert rig.core.counters["vehicle.param_reads_exhausted"] == 1
        rig = _lost_from(rig)
        vs, n = rig.core.vehicles[1], len(rig.out.sent)
        _say(rig, "GCS Failsafe")
        _back(rig, HOLD, 1.0)
        want = "its SYSID_MYGCS and FS_ACTION not known (PARAM_REQUEST_READ unanswered)"
        assert vs.control == "paused-by-operator" and vs.control_reason == LEFT + NOT_RESUMED + want, vs.control_reason
        assert rig.core.health(worker_alive=True)["not_resumed"] == {1: want}
        assert rig.out.sent[n:] == []
    finally:
        rig.journal.close()


def test_a_param_value_that_is_no_value_of_it_is_refused(tmp_path):
    """PARAM_VALUE of a station's read or set counts (the vehicle's value either way); one
    that cannot be a system id or an FS_ACTION is refused, counted, and changes nothing."""
    rig = _lost(tmp_path)
    try:
        vs = rig.core.vehicles[1]
        assert (vs.failsafe.station, vs.failsafe.action) == (245, 2)
        rejected = rig.core.counters["rejected.mavlink"]
        for name, value in (("SYSID_MYGCS", 300.0), ("SYSID_MYGCS", 2.5), ("FS_ACTION", math.nan),
                            ("SYSID_MYGCS", 0.0)):
            rig.msg(1, rig.mav[1].param_value_encode(name.encode(), value, mavlink2.MAV_PARAM_TYPE_INT16, 2, 0))
        assert (vs.failsafe.station, vs.failsafe.action) == (245, 2)
        assert rig.core.counters["rejected.mavlink"] == rejected + 4
        rig.msg(1, rig.mav[1].param_value_encode(b"SYSID_MYGCS", 255.0, mavlink2.MAV_PARAM_TYPE_INT16, 2, 0))
        assert vs.failsafe.station == 255   # a station's PARAM_SET of it, answered on every link
    finally:
        rig.journal.close()


def test_a_param_read_and_its_value_through_the_codec_and_the_sitls_table():
    """ParamRead -> PARAM_REQUEST_READ by name (index -1) to the vehicle's autopilot, as the
    SITL reads it; the SITL table's PARAM_VALUE (an INT16, C-cast to float) -> ParamValue."""
    from robustloc.bridges import autopilot
    from robustloc.sim.params import ParamTable, default_params, param_name, param_value_message
    from robustloc.sim.scenarios import load_scenario

    service, rover = mavlink2.MAVLink(None, 245, 191), mavlink2.MAVLink(None, 1, 1)
    frame = bytes(autopilot.encode(service, 1, autopilot.ParamRead("SYSID_MYGCS")).pack(service))
    read = mavlink2.MAVLink(None, 0, 0).parse_buffer(frame)[0]
    assert (read.get_type(), read.target_system, read.target_component, read.param_index) == \
        ("PARAM_REQUEST_READ", 1, 1, -1)
    assert param_name(read.param_id) == "SYSID_MYGCS"
    table = ParamTable(default_params(load_scenario("paper-2016"), 1))
    table.set("SYSID_MYGCS", 245)
    for name, want in (("SYSID_MYGCS", 245.0), ("FS_ACTION", 2.0)):
        msg = param_value_message(rover, table, table.get(name))
        value = autopilot.decode(mavlink2.MAVLink(None, 0, 0).parse_buffer(bytes(msg.pack(rover)))[0])
        assert value == autopilot.ParamValue(name, want)
