"""The telemetry rate the service asks each vehicle for (``telemetry_rate_hz``).

A vehicle that sends its LOCAL_POSITION_NED or ATTITUDE slower than the service reads them
is asked for them at that rate with MAV_CMD_SET_MESSAGE_INTERVAL, one request in flight at
a time; the vehicle's own samples confirm it (a lost COMMAND_ACK), an UNSUPPORTED answer
falls back to REQUEST_DATA_STREAM of the message's group, and after a silence of the
vehicle (a boot) every rate is measured and asked again. :class:`TelemetryRates` is the
part of :class:`~robustloc.service.vehicles.VehicleControl` that does it; each vehicle's
requests are its :class:`RateRequests` (``VehicleState.rates``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.autopilot import CommandAck, DataStream, MessageInterval

if TYPE_CHECKING:
    from robustloc.service.vehicles import VehicleState

#: the telemetry the service reads at its rate (``telemetry_rate_hz``): message id -> the
#: REQUEST_DATA_STREAM group that holds it on ArduPilot (SRn_POSITION, SRn_EXTRA1)
RATE_MESSAGES = {M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: M.MAV_DATA_STREAM_POSITION,
                 M.MAVLINK_MSG_ID_ATTITUDE: M.MAV_DATA_STREAM_EXTRA1}
#: times (one per ``command_retry``) the rate is asked for while its COMMAND_ACKs have not come
RATE_REQUESTS = 3
#: samples of a message whose median interval tells the rate the vehicle sends it at
RATE_SAMPLES = 5
#: a message whose median interval is within this factor of the one asked for is at the rate already
RATE_SLACK = 1.25


def median_gap(times: list[float]) -> float:
    """The median of the increasing intervals between ``times`` (s); 0 without one."""
    gaps = sorted(b - a for a, b in zip(times, times[1:]) if b > a)
    return gaps[len(gaps) // 2] if gaps else 0.0


@dataclass
class RateRequests:
    """One vehicle's telemetry-rate requests: the message ids found at the rate, answered or
    given up on (``settled``); the one whose SET_MESSAGE_INTERVAL is in flight (``pending``,
    None: none), the requests sent of it, wall s of the last request or answer; vehicle
    clock s after which its samples tell the rate it sends at (``since``: a silence, maybe
    a boot, starts it afresh); the vehicle clock s of its newest ATTITUDEs."""

    settled: set = field(default_factory=set)
    pending: int | None = None
    requests: int = 0
    wall: float = -math.inf
    since: dict = field(default_factory=dict)
    attitude_times: deque = field(default_factory=lambda: deque(maxlen=RATE_SAMPLES))

    def attitude(self, t: float) -> None:
        """An ATTITUDE with a valid yaw at vehicle clock ``t`` s (kept when finite and newer)."""
        if math.isfinite(t) and (not self.attitude_times or t > self.attitude_times[-1]):
            self.attitude_times.append(t)


def newest_of(vs: VehicleState, msg_id: int) -> float:
    """Vehicle clock s of its newest ``msg_id`` (one of RATE_MESSAGES); -inf before one."""
    if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        return vs.telemetry_time
    times = vs.rates.attitude_times
    return times[-1] if times else -math.inf


def sent_every(vs: VehicleState, msg_id: int, since: float = -math.inf) -> float | None:
    """s (vehicle clock) between the vehicle's ``msg_id`` (one of RATE_MESSAGES) as it
    sends them now: the median interval of its last RATE_SAMPLES, of those after vehicle
    time ``since`` s; None before those came."""
    n = len(vs.telemetry)
    times = [vs.telemetry[i][0] for i in range(max(0, n - RATE_SAMPLES), n)] \
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED else list(vs.rates.attitude_times)
    times = [t for t in times if t > since]
    return median_gap(times) if len(times) >= RATE_SAMPLES else None


def rates_afresh(vs: VehicleState) -> None:
    """Its telemetry rates are to be measured again, on samples from now on: it was silent
    (an autopilot is while it boots, and a rebooted ArduPilot sends at its SRn_ rates
    again, the intervals a station set gone), so what was found or asked before may no
    longer hold. A request in flight is forgotten: its answer is not waited for."""
    r = vs.rates
    r.settled = set()
    r.pending, r.requests = None, 0
    r.since = {m: newest_of(vs, m) for m in RATE_MESSAGES}


class TelemetryRates:
    """The telemetry-rate requests of a service (``core``: the
    :class:`~robustloc.service.core.ServiceCore` that owns it; its config, counters,
    refusals and command sender)."""

    def __init__(self, core: Any) -> None:
        self._core = core

    def ask(self, vs: VehicleState, now: float) -> None:
        """Ask ``vs`` for the telemetry the service reads (RATE_MESSAGES: its
        LOCAL_POSITION_NED and ATTITUDE) at ``telemetry_rate_hz`` with
        MAV_CMD_SET_MESSAGE_INTERVAL, each once it has sent RATE_SAMPLES of it, and only if
        it sends it slower than that (RATE_SLACK): a rate a ground station on the link asked
        for is never lowered, and one a station set back later is not fought over. The
        caller has found the vehicle one the service may ask
        (:meth:`VehicleAsks.telemetry_rates`).

        One request is in flight at a time: a COMMAND_ACK says which command it answers but
        not which message, so an answer is the in-flight request's (:meth:`on_ack`), and the
        next request goes ``command_retry`` s after it (a late answer to a re-sent request
        then finds none in flight and is only counted). The vehicle's own samples are the
        confirmation: a message seen at the rate since its request is settled without its
        answer (a lost ack). Without either, the request goes again every ``command_retry``
        s, at most RATE_REQUESTS times."""
        core = self._core
        rate, r = core.config.telemetry_rate_hz, vs.rates
        if rate <= 0 or now - r.wall < core.config.command_retry:
            return
        interval = 1.0 / rate
        m = r.pending
        if m is not None:
            every = sent_every(vs, m, r.since.get(m, -math.inf))
            if every is not None and every <= interval * RATE_SLACK:
                # at the rate since it was asked: the answer was lost on the way
                r.settled.add(m)
                r.pending, r.requests, r.wall = None, 0, now
                core.counters["vehicle.message_interval_seen"] += 1
                return
            if r.requests >= RATE_REQUESTS:   # no answer: asked enough (no retry storm)
                r.settled.add(m)
                r.pending, r.requests, r.wall = None, 0, now
                core.counters["vehicle.message_interval_unanswered"] += 1
                core.reject("mavlink", f"vehicle {vs.vehicle} did not answer SET_MESSAGE_INTERVAL of "
                                       f"{M.mavlink_map[m].msgname} ({RATE_REQUESTS} times): it stays at its own rate")
                return
        else:
            for candidate in RATE_MESSAGES:
                every = None if candidate in r.settled else sent_every(vs, candidate, r.since.get(candidate, -math.inf))
                if every is None:   # settled, or its rate not known yet (none sent: none read)
                    continue
                if every <= interval * RATE_SLACK:
                    r.settled.add(candidate)
                    core.counters["vehicle.telemetry_rate_met"] += 1
                elif m is None:
                    m = candidate
            if m is None:
                return
            # what it sends after this request tells whether it took it
            r.pending, r.requests, r.since[m] = m, 0, newest_of(vs, m)
        r.requests, r.wall = r.requests + 1, now
        core.counters["command.set_message_interval"] += 1
        core._send_command(vs, MessageInterval(m, int(round(interval * 1e6))))

    def on_ack(self, vs: VehicleState, ack: CommandAck, now: float) -> None:
        """A COMMAND_ACK of SET_MESSAGE_INTERVAL from the vehicle to the service: the answer
        to the request in flight (:meth:`ask`), if there is one; else a late answer to a
        request already settled (re-sent, or seen at its rate), counted
        (``vehicle.message_interval_ack_unmatched``) and nothing more. Counted by its result
        (``vehicle.message_interval_accepted``, ``_unsupported``, ``_denied``, ...); any but
        ACCEPTED refused on diagnostics with the message's name. UNSUPPORTED (ArduPilot
        before 4.0 has no such command) falls back to REQUEST_DATA_STREAM of the message's
        group, once. Asked again only after a silence of the vehicle (:meth:`after_silence`)."""
        core, r = self._core, vs.rates
        msg_id = r.pending
        if msg_id is None:
            core.counters["vehicle.message_interval_ack_unmatched"] += 1
            return
        r.settled.add(msg_id)
        r.pending, r.requests, r.wall = None, 0, now
        result = M.enums["MAV_RESULT"][ack.result].name.removeprefix("MAV_RESULT_") \
            if ack.result in M.enums["MAV_RESULT"] else str(ack.result)
        core.counters[f"vehicle.message_interval_{result.lower()}"] += 1
        if ack.accepted:
            return
        name = M.mavlink_map[msg_id].msgname
        rate = core.config.telemetry_rate_hz
        if ack.result == M.MAV_RESULT_UNSUPPORTED:
            core.counters["command.request_data_stream"] += 1
            core._send_command(vs, DataStream(RATE_MESSAGES[msg_id], math.ceil(rate)))
            fallback = f"asked with REQUEST_DATA_STREAM (group {RATE_MESSAGES[msg_id]}) instead"
        else:
            fallback = "its telemetry stays at its own rate"
        core.reject("mavlink", f"vehicle {vs.vehicle} refused SET_MESSAGE_INTERVAL of {name} at {rate:g} Hz: "
                               f"{result}; {fallback}")

    def after_silence(self, vs: VehicleState) -> None:
        """The vehicle was silent (every message of it, not one heartbeat lost beside its
        telemetry: maybe its boot, and a rebooted ArduPilot is at its SRn_ rates again):
        what was found or asked is measured and asked again (:func:`rates_afresh`), counted
        (``vehicle.telemetry_rate_recheck``) when there was any."""
        if vs.rates.settled or vs.rates.pending is not None:
            rates_afresh(vs)
            self._core.counters["vehicle.telemetry_rate_recheck"] += 1
