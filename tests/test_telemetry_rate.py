"""The service asks a vehicle for the telemetry rate it needs (``telemetry_rate_hz``).

- Over real Zenoh, the SITL at a stock Rover's 1 Hz (SR0_POSITION, SR0_EXTRA1): the service
  sends MAV_CMD_SET_MESSAGE_INTERVAL for LOCAL_POSITION_NED and ATTITUDE, the SITL acks
  them, and a ground station on the link reads the new interval (GET_MESSAGE_INTERVAL) and
  sees the positions come at it.
- The SITL at 10 Hz (faster than asked): nothing is sent, the interval stays 10 Hz.
- The SITL's answers lost on the way (the first, or all): the telemetry at the rate confirms
  each request; none is reported unanswered.
- The SITL rebooted by a station while the service's link to it was cut, back once its new
  clock passed the old one: its silence has the rates measured and asked again.
- With a core driven by hand: one request in flight at a time, each answer matched to it (a
  lost ack shifts no later answer onto the wrong message; a late one is counted, unmatched);
  UNSUPPORTED (ArduPilot before 4.0) falls back to REQUEST_DATA_STREAM once, DENIED is named
  on diagnostics; an unanswered request goes RATE_REQUESTS times, then no more; after a
  silence the rates are asked again; 0 asks for nothing.
- The setting is validated: one line, nothing written.
"""

from __future__ import annotations

import pytest
from conftest import free_port, open_zenoh_pair, query_json, wait_until
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M
from test_faults_link import LinkRig
from test_faults_reboot import Rovers
from test_service import PAPER

from robustloc.bridges import keys, mavlink_link
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.cli import main
from robustloc.errors import ConfigError
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.telemetry_rates import RATE_REQUESTS, RATE_SAMPLES, sent_every
from robustloc.sim.ardupilot import GUIDED, MANUAL
from robustloc.sim.sitl import SitlConfig, SitlVehicle
from robustloc.sim.transports import ZenohTransport

POS, ATT = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE


def _interval(station: MavlinkLink, msg_id: int) -> int:
    """The SITL's interval (us) of ``msg_id`` on the link, as a ground station reads it."""
    station.send(station.mav.command_long_encode(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, msg_id, 0, 0, 0, 0, 0, 0))
    reply = station.recv_match("MESSAGE_INTERVAL", timeout=10, condition=lambda m: m.message_id == msg_id)
    assert reply is not None, f"no MESSAGE_INTERVAL of {msg_id}"
    return reply.interval_us


def _live(tmp_path, sitl_params, rate: float):
    """The service (autostart off: the rover stays idle) and the SITL on one Zenoh pair, a
    ground station beside them; returns the service's state once ``done(state)`` holds."""
    pair = open_zenoh_pair()
    sim = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=7, lockstep=False, params=sitl_params), session=pair.b)
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, telemetry_rate_hz=rate)
    return pair, sim, config


def _counters(pair) -> dict:
    return query_json(pair.b, keys.service_queryable("robustloc", "state"))["counters"]


def test_a_stock_1_hz_stream_is_raised_to_the_configured_rate_over_zenoh(tmp_path):
    pair, sim, config = _live(tmp_path, (("SR0_POSITION", 1), ("SR0_EXTRA1", 1)), 4.0)
    try:
        with sim, MavlinkLink(pair.b, 1, side="gcs", source_system=255, source_component=190) as gcs:
            assert _interval(gcs, POS) == 1_000_000 and _interval(gcs, ATT) == 1_000_000
            with Service(config, session=pair.a):
                assert wait_until(lambda: _counters(pair).get("vehicle.message_interval_accepted", 0) >= 2, 60,
                                  0.2), _counters(pair)
                counters = _counters(pair)
            assert _interval(gcs, POS) == 250_000 and _interval(gcs, ATT) == 250_000
            # and the positions come at it (the SITL's clock: time_boot_ms)
            times = []
            while len(times) < 6:
                m = gcs.recv_match("LOCAL_POSITION_NED", timeout=5)
                assert m is not None
                times.append(m.time_boot_ms)
            gaps = sorted(b - a for a, b in zip(times, times[1:]))
            assert 200 <= gaps[len(gaps) // 2] <= 300, times
    finally:
        pair.b.close()
        pair.a.close()
    assert counters["command.set_message_interval"] == 2
    assert "vehicle.message_interval_denied" not in counters and "command.request_data_stream" not in counters


def test_a_stream_faster_than_asked_is_left_as_it_is(tmp_path):
    pair, sim, config = _live(tmp_path, (("SR0_POSITION", 10), ("SR0_EXTRA1", 10)), 4.0)
    try:
        with sim, MavlinkLink(pair.b, 1, side="gcs", source_system=255, source_component=190) as gcs:
            with Service(config, session=pair.a):
                assert wait_until(lambda: _counters(pair).get("vehicle.telemetry_rate_met", 0) >= 2, 60, 0.2), \
                    _counters(pair)
                counters = _counters(pair)
            assert _interval(gcs, POS) == 100_000 and _interval(gcs, ATT) == 100_000
    finally:
        pair.b.close()
        pair.a.close()
    assert "command.set_message_interval" not in counters


def _losing_acks(sim: SitlVehicle, to_system: int, n: int | None) -> list:
    """The SITL's Zenoh link loses the rover's first ``n`` (None: every) COMMAND_ACK of
    SET_MESSAGE_INTERVAL to system ``to_system`` on the way out (call after ``sim.start()``);
    returns the list of those lost."""
    link = next(t for t in sim._owned if isinstance(t, ZenohTransport))
    send, lost = link.send, []

    def lossy(msg) -> None:
        if msg.get_type() == "COMMAND_ACK" and msg.command == M.MAV_CMD_SET_MESSAGE_INTERVAL \
                and msg.target_system == to_system and (n is None or len(lost) < n):
            lost.append(msg)
            return
        send(msg)

    link.send = lossy
    return lost


@pytest.mark.parametrize("lost", [1, None])
def test_lost_acks_over_zenoh_the_rate_is_confirmed_by_the_telemetry_itself(tmp_path, lost):
    """The SITL at 1 Hz takes each request, but its answers (the first, or all of them) are
    lost on the way: each message is settled by the positions and ATTITUDEs coming at the
    rate (or by its own answer), none is reported unanswered, and a station reads the rate."""
    pair, sim, config = _live(tmp_path, (("SR0_POSITION", 1), ("SR0_EXTRA1", 1)), 4.0)
    try:
        with sim, MavlinkLink(pair.b, 1, side="gcs", source_system=255, source_component=190) as gcs:
            dropped = _losing_acks(sim, config.system_id, lost)
            with Service(config, session=pair.a):
                def settled() -> int:
                    c = _counters(pair)
                    return c.get("vehicle.message_interval_accepted", 0) + c.get("vehicle.message_interval_seen", 0)
                assert wait_until(lambda: settled() >= 2, 60, 0.2), _counters(pair)
                counters = _counters(pair)
            assert _interval(gcs, POS) == 250_000 and _interval(gcs, ATT) == 250_000
    finally:
        pair.b.close()
        pair.a.close()
    assert dropped and (lost is None or len(dropped) == lost)
    assert "vehicle.message_interval_unanswered" not in counters, counters
    seen = counters.get("vehicle.message_interval_seen", 0)
    accepted = counters.get("vehicle.message_interval_accepted", 0)
    if lost is None:   # nothing answered: both confirmed by what the rover sends
        assert (seen, accepted) == (2, 0), counters
    else:              # the first request's answer lost: the position's re-sent (or seen), the ATTITUDE's answered
        assert seen + accepted == 2 and accepted >= 1 and counters["command.set_message_interval"] in (2, 3), counters
    assert 2 <= counters["command.set_message_interval"] <= 2 * RATE_REQUESTS, counters


def test_a_reboot_unseen_while_its_link_was_cut_is_asked_its_rate_again_over_the_sitl(tmp_path, monkeypatch):
    """The real SITL at a stock Rover's 1 Hz, raised to 4 Hz; the service's link to it is cut,
    a station on the rover's own UDP link reboots it (its intervals are the SRn_ ones again,
    1 Hz), and the link comes back only once its new clock has passed the old one (so its
    clock does not show the reboot). Its silence is taken as a boot could be: the rates are
    measured afresh and asked again, and the service's link is at 4 Hz once more. The
    station's own link keeps its own rates (each ArduPilot channel has its own): 1 Hz all
    along, as it reads them."""
    monkeypatch.setattr(mavlink_link, "OUT_CACHE", 1)   # no burst of the cut's frames (their clock went back)
    udp = free_port("udp")
    rig = LinkRig(tmp_path, 0, lockstep=False, udp=(f"udpout:127.0.0.1:{udp}",),
                  sitl_params=(("SR0_POSITION", 1), ("SR0_EXTRA1", 1)), autostart=False, telemetry_rate_hz=4.0)
    station = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp}", source_system=255, source_component=190)
    try:
        with Service(rig.config, session=rig.a) as svc:
            rig.sitl.start()
            c, vs = svc.core.counters, svc.core.vehicles[1]
            settled = lambda: c["vehicle.message_interval_accepted"] + c["vehicle.message_interval_seen"]  # noqa: E731
            assert wait_until(lambda: settled() >= 2, 60), dict(c)
            assert station.wait_heartbeat(timeout=10)
            assert _service_link_interval(rig, "LOCAL_POSITION_NED") == 250_000
            assert _station_interval(station, POS) == 1_000_000   # the station's link: its own rate
            rig.proxy.cut()
            assert wait_until(lambda: vs.link == "lost", 25)
            station.mav.command_long_send(1, 1, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0, 0)
            assert wait_until(lambda: rig.sitl.rover.reboots == 1, 10)
            newest = vs.newest_time
            assert wait_until(lambda: rig.sitl.rover.time_ms / 1000 > newest + 1.0, newest + 10), newest
            assert _service_link_interval(rig, "LOCAL_POSITION_NED") == 1_000_000   # its SRn_ rate again
            asked = c["command.set_message_interval"]
            rig.proxy.reopen()
            assert wait_until(lambda: settled() >= 4, 60), dict(c)
            assert vs.link != "rebooted" and c["vehicle.telemetry_rate_recheck"] == 1, (vs.link, dict(c))
            assert c["command.set_message_interval"] >= asked + 2
            assert wait_until(lambda: _service_link_interval(rig, "LOCAL_POSITION_NED") == 250_000
                              and _service_link_interval(rig, "ATTITUDE") == 250_000, 10)
            assert _station_interval(station, POS) == 1_000_000 and _station_interval(station, ATT) == 1_000_000
    finally:
        station.close()
        rig.close()


def _service_link_interval(rig, name: str) -> int:
    """The rover's interval (us) of ``name`` on its Zenoh link, the service's."""
    rover = rig.sitl.rover
    with rig.sitl._lock:   # the rover's own thread changes them
        link = next(t for t in rover.transports if isinstance(t, ZenohTransport))
        return rover.streams_of(link).intervals[name]


def _station_interval(station, msg_id: int) -> int:
    """The rover's interval (us) of ``msg_id``, as a station on its UDP link reads it."""
    for _ in range(5):
        station.mav.command_long_send(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, msg_id, 0, 0, 0, 0, 0, 0)
        reply = station.recv_match(type="MESSAGE_INTERVAL", blocking=True, timeout=2,
                                   condition=f"MESSAGE_INTERVAL.message_id=={msg_id}")
        if reply is not None:
            return reply.interval_us
    raise AssertionError(f"no MESSAGE_INTERVAL of {msg_id}")


class SlowRover(Rovers):
    """One vehicle whose position and ATTITUDE come at 1 Hz, on a clock the test moves."""

    def second(self, hz: int = 1, mode: int = GUIDED, armed: bool = True) -> None:
        """One second of the vehicle: a heartbeat (``mode``, ``armed``), and its position and
        ATTITUDE ``hz`` times."""
        for _ in range(hz):
            self.t_ms[1] += 1000 // hz
            self.now += 1.0 / hz
            if _ == 0:
                self.heartbeat(1, mode, armed)
            self.position(1)
            self.msg(1, self.mav[1].attitude_encode(self.t_ms[1], 0, 0, 0.5, 0, 0, 0))
            self.core.tick(self.now)

    def asked(self) -> list:
        return [m for _, m in self.out.sent if m.get_type() == "COMMAND_LONG"
                and m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL]

    def asked_for(self) -> list[int]:
        """The message ids asked for, in the order sent."""
        return [int(m.param1) for m in self.asked()]

    def ack(self, result: int) -> None:
        self.msg(1, self.mav[1].command_ack_encode(M.MAV_CMD_SET_MESSAGE_INTERVAL, result, 0, 0,
                                                   self.config.system_id, self.config.component_id))

    def refusals(self) -> list[str]:
        """The reasons kept for diagnostics' last_rejections."""
        return [r.reason for r in self.core.rejections]


def _slow(tmp_path, **cfg) -> SlowRover:
    """The rig once its rate is known: RATE_SAMPLES seconds of telemetry."""
    rig = SlowRover(tmp_path, vehicles=(1,), **cfg)
    for _ in range(RATE_SAMPLES):
        assert rig.asked() == []   # not before its rate is known
        rig.second()
    return rig


def test_each_slow_message_is_asked_in_turn_at_the_rate_and_an_ack_ends_it(tmp_path):
    rig = _slow(tmp_path, telemetry_rate_hz=5.0)
    try:
        asked = rig.asked()   # one request in flight at a time
        assert [(m.param1, m.param2) for m in asked] == [(POS, 200_000)]
        assert all(m.target_system == 1 and m.target_component == 1 for m in asked)
        rig.ack(M.MAV_RESULT_ACCEPTED)
        rig.second()          # the next, command_retry after the answer
        assert [(m.param1, m.param2) for m in rig.asked()] == [(POS, 200_000), (ATT, 200_000)]
        rig.ack(M.MAV_RESULT_ACCEPTED)
        for _ in range(5):   # still 1 Hz (a station on the link set it back): not asked again
            rig.second()
        assert len(rig.asked()) == 2
        assert rig.core.counters["vehicle.message_interval_accepted"] == 2
    finally:
        rig.journal.close()


def test_unsupported_falls_back_to_request_data_stream_once_and_denied_is_named(tmp_path):
    rig = _slow(tmp_path)
    try:
        assert rig.asked_for() == [POS]
        rig.ack(M.MAV_RESULT_UNSUPPORTED)
        rig.second()
        assert rig.asked_for() == [POS, ATT]
        rig.ack(M.MAV_RESULT_DENIED)
        rig.core.tick(rig.now + 1)
        streams = [m for _, m in rig.out.sent if m.get_type() == "REQUEST_DATA_STREAM"]
        assert [(m.req_stream_id, m.req_message_rate, m.start_stop) for m in streams] == \
            [(M.MAV_DATA_STREAM_POSITION, 4, 1)]
        for _ in range(5):
            rig.second()
        assert len(rig.asked()) == 2 and len([m for _, m in rig.out.sent if m.get_type() == "REQUEST_DATA_STREAM"]) == 1
        c = rig.core.counters
        assert c["vehicle.message_interval_unsupported"] == 1 and c["vehicle.message_interval_denied"] == 1
        reasons = rig.refusals()
        assert any("LOCAL_POSITION_NED" in r and "UNSUPPORTED" in r and "REQUEST_DATA_STREAM" in r for r in reasons), \
            reasons
        assert any("ATTITUDE" in r and "DENIED" in r for r in reasons), reasons
    finally:
        rig.journal.close()


def test_a_lost_ack_shifts_no_later_answer_onto_the_wrong_message(tmp_path):
    """The ack of the first request is lost: the request goes again and its answer is the
    position's; the first request's answer, late, finds nothing in flight (counted, taken
    for nothing); the ATTITUDE's DENIED is then named as the ATTITUDE's."""
    rig = _slow(tmp_path)
    try:
        assert rig.asked_for() == [POS]     # its answer lost on the way
        rig.second()
        assert rig.asked_for() == [POS, POS]
        rig.ack(M.MAV_RESULT_ACCEPTED)      # the re-sent one's
        rig.ack(M.MAV_RESULT_ACCEPTED)      # the first one's, late
        rig.second()
        assert rig.asked_for() == [POS, POS, ATT]
        rig.ack(M.MAV_RESULT_DENIED)
        for _ in range(3):
            rig.second()
        assert rig.asked_for() == [POS, POS, ATT]
        c = rig.core.counters
        assert c["vehicle.message_interval_accepted"] == 1 and c["vehicle.message_interval_denied"] == 1
        assert c["vehicle.message_interval_ack_unmatched"] == 1
        reasons = rig.refusals()
        assert [r for r in reasons if "DENIED" in r] == [
            "vehicle 1 refused SET_MESSAGE_INTERVAL of ATTITUDE at 4 Hz: DENIED; its telemetry stays at its own rate"]
    finally:
        rig.journal.close()


def test_a_message_seen_at_the_rate_after_its_request_is_settled_without_its_ack(tmp_path):
    rig = _slow(tmp_path, telemetry_rate_hz=5.0)
    try:
        assert rig.asked_for() == [POS]     # taken, its answer lost: its telemetry comes at 5 Hz
        rig.second(hz=5)
        rig.second(hz=5)
        c = rig.core.counters
        # not asked again; the ATTITUDE (at 5 Hz too, a group's rate) is found at the rate
        assert c["vehicle.message_interval_seen"] == 1 and rig.asked_for() == [POS], rig.asked_for()
        assert c["vehicle.telemetry_rate_met"] == 1 and "vehicle.message_interval_unanswered" not in c
    finally:
        rig.journal.close()


def test_an_unanswered_request_goes_a_few_times_then_no_more(tmp_path):
    rig = _slow(tmp_path)
    try:
        for _ in range(3 * RATE_REQUESTS):
            rig.second()
        assert rig.asked_for() == [POS] * RATE_REQUESTS + [ATT] * RATE_REQUESTS
        assert rig.core.counters["vehicle.message_interval_unanswered"] == 2
        reasons = [r for r in rig.refusals() if "did not answer SET_MESSAGE_INTERVAL" in r]
        assert len(reasons) == 2 and "LOCAL_POSITION_NED" in reasons[0] and "ATTITUDE" in reasons[1], reasons
        for _ in range(3):
            rig.second()
        assert len(rig.asked()) == 2 * RATE_REQUESTS
    finally:
        rig.journal.close()


def _both_answered(rig: SlowRover) -> None:
    """Each slow message asked for in turn and acked: both settled."""
    rig.ack(M.MAV_RESULT_ACCEPTED)
    rig.second()
    rig.ack(M.MAV_RESULT_ACCEPTED)
    for _ in range(3):
        rig.second()
    assert rig.asked_for() == [POS, ATT]


def test_after_a_silence_its_rates_are_measured_and_asked_again(tmp_path):
    """A vehicle silent for longer than a boot takes (a reboot whose clock did not show it:
    it came back past its old newest sample) is at its SRn_ rates again: once its fresh
    samples show 1 Hz, the rates are asked again, each once."""
    rig = _slow(tmp_path)
    try:
        _both_answered(rig)
        rig.now += 5.0                # silent for 5 s
        rig.t_ms[1] += 20_000         # its new clock past the old one
        rig.second()
        assert rig.core.counters["vehicle.telemetry_rate_recheck"] == 1
        for _ in range(RATE_SAMPLES - 2):
            rig.second()
            assert rig.asked_for() == [POS, ATT]   # not before its fresh samples tell its rate
        rig.second()
        assert rig.asked_for() == [POS, ATT, POS]
        rig.ack(M.MAV_RESULT_ACCEPTED)
        rig.second()
        assert rig.asked_for() == [POS, ATT, POS, ATT]
        rig.ack(M.MAV_RESULT_ACCEPTED)
        for _ in range(3):
            rig.second()
        assert len(rig.asked()) == 4 and rig.core.counters["vehicle.message_interval_accepted"] == 4
    finally:
        rig.journal.close()


def test_zero_asks_for_nothing(tmp_path):
    rig = _slow(tmp_path, telemetry_rate_hz=0.0)
    try:
        for _ in range(5):
            rig.second()
        assert rig.asked() == [] and "command.set_message_interval" not in rig.core.counters
        assert sent_every(rig.core.vehicles[1], POS) == pytest.approx(1.0)
    finally:
        rig.journal.close()


def test_a_reboot_taken_for_its_operators_is_asked_its_rates_once_handed_back(tmp_path):
    """Rebooted unseen while the mission runs (back after a silence, MANUAL and disarmed, its
    clock past the old one): its operator's, so nothing is asked of it, not even its rate;
    once a resume hands it back, the rates its fresh samples show (1 Hz) are asked again."""
    rig = _slow(tmp_path)
    try:
        rig.ack(M.MAV_RESULT_ACCEPTED)
        rig.second()
        rig.ack(M.MAV_RESULT_ACCEPTED)
        assert rig.asked_for() == [POS, ATT] and rig.core.mission == "running"
        rig.now += 5.0
        rig.t_ms[1] += 20_000
        vs = rig.core.vehicles[1]
        for _ in range(2 * RATE_SAMPLES):
            rig.second(mode=MANUAL, armed=False)
        assert vs.control == "paused-by-operator" and vs.link != "rebooted", (vs.control, vs.link)
        assert rig.asked_for() == [POS, ATT]          # an operator's: nothing asked
        rig.core.handover.release(vs, rig.now, "resume request for vehicle 1")
        rig.second()
        assert rig.asked_for() == [POS, ATT, POS]
    finally:
        rig.journal.close()


@pytest.mark.parametrize("value", [0.5, 51, -1, "nan"])
def test_a_telemetry_rate_out_of_range_is_one_line_and_writes_nothing(tmp_path, capsys, value):
    (tmp_path / "service.toml").write_text(f"[service]\ntelemetry_rate_hz = {value}\n")
    before = sorted(p.name for p in tmp_path.iterdir())
    code = main(["serve", "--config", str(tmp_path / "service.toml"), "--journal", str(tmp_path / "j.db")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "telemetry_rate_hz must be 0 (ask for none) or in [1, 50] Hz" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    for ok in (0.0, 1.0, 50.0):
        assert ServiceConfig(telemetry_rate_hz=ok).telemetry_rate_hz == ok
    with pytest.raises(ConfigError, match="telemetry_rate_hz"):
        ServiceConfig(telemetry_rate_hz=0.9)


@pytest.mark.parametrize("asked, interval", [(-1, 0), (-5, 1000), (500, 1000), (250_700, 250_000),
                                             (1e9, 60_000_000), (0, 1_000_000)])
def test_the_sitl_takes_an_interval_as_ardupilot_does(asked, interval):
    """GCS_MAVLINK::set_message_interval: -1 off, 0 the SRn_ default (here SR0_POSITION 1 Hz),
    another value below 1 ms 1 ms, above 60 s 60 s, else whole ms; all ACCEPTED."""
    from robustloc.sim.params import ParamTable, default_params
    from robustloc.sim.telemetry import Streams
    table = ParamTable(default_params(PAPER, 1))
    table.set("SR0_POSITION", 1)
    streams = Streams(table)
    assert streams.set_interval(POS, asked) == M.MAV_RESULT_ACCEPTED
    assert streams.intervals["LOCAL_POSITION_NED"] == interval
    assert streams.set_interval(M.MAVLINK_MSG_ID_STATUSTEXT, 100_000) == M.MAV_RESULT_FAILED


def test_a_lost_heartbeat_while_its_telemetry_goes_on_is_no_silence_its_rates_stand(tmp_path):
    """One heartbeat lost on the radio (2 s between two, past BOOT_SILENCE) while the
    vehicle's positions and ATTITUDE came all along: no boot (an autopilot is silent while it
    boots, every message of it), so what was settled stands: no recheck, nothing asked again
    (a rate a station set back since is not fought over). A silence of every message is
    still one (test_after_a_silence_its_rates_are_measured_and_asked_again)."""
    rig = _slow(tmp_path)
    try:
        _both_answered(rig)
        # a second whose heartbeat was lost: its position and ATTITUDE came
        rig.t_ms[1] += 1000
        rig.now += 1.0
        rig.position(1)
        rig.msg(1, rig.mav[1].attitude_encode(rig.t_ms[1], 0, 0, 0.5, 0, 0, 0))
        rig.core.tick(rig.now)
        for _ in range(2 * RATE_SAMPLES):
            rig.second()
        assert rig.core.counters["vehicle.telemetry_rate_recheck"] == 0
        assert rig.asked_for() == [POS, ATT]
    finally:
        rig.journal.close()
