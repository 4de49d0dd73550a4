"""The parts of VehicleControl, each on its own with a fake owner (config, counters,
refusals, the commands it would send); test_telemetry_rate.py, test_own_failsafe.py and
test_failsafe_station.py drive the same parts through a real core and the SITL.

- TelemetryRates: a vehicle at 1 Hz is asked for the rate, once per ``command_retry``,
  RATE_REQUESTS times, then given up on (refused on diagnostics); its own samples at the
  rate settle a request whose answer was lost; an answer with none in flight is only
  counted; UNSUPPORTED falls back to REQUEST_DATA_STREAM; a silence measures again.
"""

from __future__ import annotations

from collections import Counter
from types import SimpleNamespace

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.autopilot import CommandAck, DataStream, MessageInterval
from robustloc.service.telemetry_rates import (
    RATE_REQUESTS, RATE_SAMPLES, TelemetryRates, median_gap, newest_of, rates_afresh, sent_every)
from robustloc.service.vehicles import VehicleState

POS, ATT = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE


class Owner:
    """What a part uses of its VehicleControl: config, counters, reject, _send_command."""

    def __init__(self, **config) -> None:
        self.config = SimpleNamespace(**{"telemetry_rate_hz": 4.0, "command_retry": 1.0, **config})
        self.counters: Counter = Counter()
        self.refused: list[tuple[str, str]] = []
        self.sent: list = []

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
