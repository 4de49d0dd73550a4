"""A hand-back (``{"command": "resume", "vehicle": N}``) is taken in the order things arrived,
over real Zenoh: a request reaches the worker straight from Zenoh's query thread, while the
vehicle's frames wait for its link's own thread. Here a consumer of the service's link holds
that thread (tests/test_link_backlog.py), so that what the vehicle sent before the resume is
still undecoded when the resume comes.

- The operator's last HOLD (its heartbeat) arrived before the resume: it is the operator's,
  taken before the hand-back, and the vehicle handed back stays the service's (before, it was
  decoded after the resume and paused the vehicle again: a new takeover).
- A station's HOLD that arrived after the resume takes the vehicle over again (the human wins).
- A stop never waits for a vehicle's frames, and a resume waits at most
  min(ORDER_WAIT, backlog_grace) s for them (its reply says so).
(docs/reliability.md#zenohs-threads)
"""

from __future__ import annotations

import contextlib
import json
import threading
import time

import pytest
from conftest import query_json, wait_until
from test_faults_reboot import Rovers
from test_link_backlog import SlowConsumer, held_link_service

from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.service import worker
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service

GUIDED, HOLD, MANUAL = 15, 4, 0
MISSION = keys.service_queryable("robustloc", "mission")


class Autopilot:
    """Vehicle 1 over real Zenoh (pymavlink codec): heartbeat (``mode``, armed) and
    LOCAL_POSITION_NED at 5 Hz, none while :meth:`quiet` is held."""

    def __init__(self, pair) -> None:
        self.link = MavlinkLink(pair.b, 1, side="vehicle", source_system=1, source_component=1)
        self.mode = GUIDED
        self.lock, self.stop = threading.Lock(), threading.Event()
        self.t0 = time.monotonic()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def heartbeat(self) -> None:
        self.link.send(self.link.mav.heartbeat_encode(10, 3, 1 | 128, self.mode, 4))

    def position(self) -> None:
        ms = 1000 + int(1000 * (time.monotonic() - self.t0))
        self.link.send(self.link.mav.local_position_ned_encode(ms, 0.0, 0.0, 0, 0, 0, 0))

    def _run(self) -> None:
        while not self.stop.is_set():
            with self.lock:
                self.heartbeat()
                self.position()
            self.stop.wait(0.2)

    @contextlib.contextmanager
    def quiet(self):
        """Nothing sent but what the test sends itself."""
        with self.lock:
            yield

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.link.close()


class Request:
    """A mission request sent from the client's session on its own thread (the service may
    hold its reply): ``reply`` once answered."""

    def __init__(self, session, payload: dict) -> None:
        self.reply: dict | None = None
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, args=(session, payload), daemon=True)
        self.thread.start()

    def _run(self, session, payload) -> None:
        try:
            self.reply = query_json(session, MISSION, payload, timeout=10.0)
        finally:
            self.done.set()


@pytest.fixture
def rig(tmp_path, request):
    grace = getattr(request, "param", 6.0)
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, max_steps=0,
                           heartbeat_timeout=3.0, backlog_grace=grace)
    with held_link_service(config, Autopilot) as (svc, consumer, autopilot, pair):
        vs = svc.core.vehicles[1]
        assert wait_until(lambda: vs.link == "ready", 20), vs.link
        assert query_json(pair.b, MISSION, {"command": "start"})["ok"]
        assert vs.control == "service"
        autopilot.mode = MANUAL   # the operator takes it
        assert wait_until(lambda: vs.control == "paused-by-operator" and vs.mode == MANUAL, 10), \
            repr((vs.control, vs.mode))
        yield svc, consumer, autopilot, pair


def _held(svc: Service, consumer: SlowConsumer, autopilot: Autopilot) -> None:
    """Hold the link's thread on one of the vehicle's frames (inside ``quiet``), once every
    frame it sent before has been decoded: the frames in the inbox are then the test's own."""
    link = svc.links[1]
    assert wait_until(lambda: link.stats["received"] >= autopilot.link.stats["sent"], 10), \
        (link.stats, autopilot.link.stats)
    consumer.stall()
    autopilot.position()
    assert consumer.held.wait(10), "the link's thread never took a frame"


def _arrived(svc: Service, queued: int) -> None:
    """Wait until ``queued`` frames wait undecoded in vehicle 1's inbox (they have arrived)."""
    link = svc.links[1]
    assert wait_until(lambda: link.backlog["queued"] >= queued, 10), link.backlog


def _seen(svc: Service) -> dict:
    """Vehicle 1 as the service's state shows it: refreshed by the worker between inputs, so
    what an input changed is there whole (its control and reason, its counters)."""
    state = svc.snapshot()
    vehicles = state["vehicles"]
    return {**vehicles.get(1, vehicles.get("1", {})), "counters": state["counters"]}


def _resume_waiting(svc: Service, pair) -> Request:
    """Send vehicle 1's resume; return once the service holds it (or, without the wait for
    the frames before it, has answered it)."""
    resume = Request(pair.b, {"command": "resume", "vehicle": 1})
    assert wait_until(lambda: resume.done.is_set() or svc.snapshot().get("commands_waiting"), 10)
    return resume


def test_the_operators_hold_that_arrived_before_the_resume_is_taken_before_it(rig):
    svc, consumer, autopilot, pair = rig
    vs, c, link = svc.core.vehicles[1], svc.core.counters, svc.links[1]
    with autopilot.quiet():
        _held(svc, consumer, autopilot)
        autopilot.mode = HOLD   # the operator's last command: HOLD, then the hand-back
        autopilot.heartbeat()
        _arrived(svc, 1)
        resume = _resume_waiting(svc, pair)
        assert vs.mode == MANUAL   # the HOLD not taken yet
        consumer.resume()
        assert resume.done.wait(15), "no reply"
    assert resume.reply["ok"], resume.reply
    assert wait_until(lambda: link.backlog["queued"] == 0, 10), link.backlog
    # the HOLD was the operator's, from before the hand-back: taken first, no new takeover
    # (before, it was taken after the resume and paused the vehicle again)
    assert wait_until(lambda: _seen(svc)["mode"] == HOLD, 5), _seen(svc)
    seen = _seen(svc)
    assert seen["control"] == "service", seen["control_reason"]
    assert seen["counters"]["vehicle.paused_by_operator"] == 1 and seen["counters"]["vehicle.resumed"] == 1
    # the reply says it waited for the vehicle's frames from before it, and all were taken
    assert resume.reply["mission"].get("waited", {}).get("complete") is True, resume.reply
    assert resume.reply["mission"]["waited"]["vehicles"] == [1], resume.reply
    assert c["mission.command_waited"] == 1 and c.get("mission.command_order_cut", 0) == 0
    assert seen["link"] == "configuring"   # GUIDED and armed again, asked of it from HOLD


def test_a_stations_hold_that_arrived_after_the_resume_takes_the_vehicle_over_again(rig):
    svc, consumer, autopilot, pair = rig
    station = MavlinkLink(pair.b, 1, side="gcs", source_system=255, source_component=190)
    try:
        with autopilot.quiet():
            _held(svc, consumer, autopilot)
            resume = _resume_waiting(svc, pair)
            # after the resume arrived, while it waits for the frame before it: a ground station
            # sets HOLD (its command; the vehicle's heartbeat stays MANUAL, so the command alone
            # can take it)
            station.send(station.mav.command_long_encode(1, 1, 176, 0, 1 | 128, HOLD, 0, 0, 0, 0, 0))
            _arrived(svc, 1)
            assert not resume.done.is_set(), resume.reply
            consumer.resume()
            assert resume.done.wait(15), "no reply"
        assert resume.reply["ok"] and resume.reply["mission"]["waited"]["complete"] is True, resume.reply
        # handed back first, then the station's command taken: the operator has it again
        assert wait_until(lambda: _seen(svc)["control"] == "paused-by-operator", 10), _seen(svc)
        seen = _seen(svc)
        assert "system 255" in seen["control_reason"], seen["control_reason"]
        assert seen["counters"]["vehicle.resumed"] == 1 and seen["counters"]["vehicle.paused_by_operator"] == 2
    finally:
        station.close()


def test_a_stop_is_taken_at_once_with_the_resume_waiting_before_it(rig):
    svc, consumer, autopilot, pair = rig
    vs, c, link = svc.core.vehicles[1], svc.core.counters, svc.links[1]
    with autopilot.quiet():
        _held(svc, consumer, autopilot)
        resume = _resume_waiting(svc, pair)
        stop = Request(pair.b, {"command": "stop"})
        # both answered while the link's thread is still held: the stop waits for no frame
        assert stop.done.wait(10) and resume.done.is_set(), (resume.reply, stop.reply)
        assert consumer.held.is_set() and link.backlog["queued"] >= 0 and link.undelivered_since() is not None
        consumer.resume()
    assert resume.reply["ok"] and resume.reply["mission"]["waited"]["complete"] is False, resume.reply
    assert stop.reply["ok"] and stop.reply["mission"]["state"] == "stopped", stop.reply
    assert "waited" not in stop.reply["mission"]
    assert vs.control == "service"   # the resume was taken first: the request's order holds
    assert c["mission.command_order_cut"] == 1


@pytest.mark.parametrize("rig", [1.0], indirect=True)   # backlog_grace, below ORDER_WAIT
def test_a_resume_waits_at_most_backlog_grace_for_the_frames_before_it(rig):
    svc, consumer, autopilot, pair = rig
    vs, link = svc.core.vehicles[1], svc.links[1]
    assert worker.ORDER_WAIT > svc.config.backlog_grace
    with autopilot.quiet():
        _held(svc, consumer, autopilot)
        sent = time.monotonic()
        resume = _resume_waiting(svc, pair)
        assert resume.done.wait(10), "no reply while the link's thread is held"
        answered = time.monotonic()
        assert link.undelivered_since() is not None   # still held: the wait ran out
        consumer.resume()
    assert resume.reply["ok"], resume.reply
    waited = resume.reply["mission"]["waited"]
    assert waited["complete"] is False and waited["s"] >= svc.config.backlog_grace, waited
    assert answered - sent >= svc.config.backlog_grace
    assert vs.control == "service"
    assert svc.core.counters["mission.command_order_cut"] == 1


@pytest.mark.parametrize("name, request_, order", [
    ("mission", {"command": "resume", "vehicle": 2}, (2,)),
    ("mission", {"command": "resume"}, (1, 2)),
    ("mission", {"command": "start"}, (1, 2)),
    ("mission", {"command": "stop"}, ()),
    ("mission", {"command": "pause"}, ()),
    ("mission", {"command": "status"}, None),
    ("mission", {"command": "resume", "vehicle": 3}, None),        # refused: no such vehicle
    ("mission", {"command": "resume", "vehicle": True}, None),     # refused: not a vehicle id
    ("mission", {"command": "resume", "vehicle": [1]}, None),      # refused, and no TypeError here
    ("mission", {"command": "start", "vehicle": 1}, None),         # refused: a vehicle only with resume
    ("mission", {"command": "stop", "vehicle": 1}, None),          # refused likewise
    ("mission", ["resume"], None),
    ("config", {"criterion": "posterior-d"}, None),
])
def test_which_requests_wait_for_the_frames_before_them(tmp_path, name, request_, order):
    """service.daemon orders a request among the vehicles' frames by ServiceCore.command_order:
    a start or resume after its vehicles' frames, a pause or stop at once, any other in its turn."""
    rig = Rovers(tmp_path)
    try:
        assert rig.core.command_order(name, json.dumps(request_).encode()) == order
        assert rig.core.command_order("mission", b"{not json") is None
        assert rig.core.command_order("mission", b"") is None   # a status read
    finally:
        rig.journal.close()


class RawRequest(Request):
    """A :class:`Request` whose ``reply`` is the service's answer, an error reply's included
    ({"ok": false, "error": ...})."""

    def _run(self, session, payload) -> None:
        try:
            for r in session.get(MISSION, payload=json.dumps(payload).encode(), timeout=10.0):
                self.reply = json.loads((r.ok or r.err).payload.to_bytes())
                break
        finally:
            self.done.set()


def test_resumes_waiting_for_their_frames_count_in_the_requests_bound(rig, monkeypatch):
    """Resumes waiting for the frames before them (the link's thread held) are requests waiting
    for the worker: they count in MAX_REQUESTS, so a flood of them is refused at once past
    the lane's common places and a stop still finds its reserve (before, each left the lane
    for the wait and made room for the next: as many waited as came, and the stop answered
    every one of them before itself)."""
    svc, consumer, autopilot, pair = rig
    monkeypatch.setattr(worker, "MAX_REQUESTS", 8)
    monkeypatch.setattr(worker, "URGENT_RESERVE", 2)
    common = worker.MAX_REQUESTS - worker.URGENT_RESERVE
    resumes: list[RawRequest] = []
    with autopilot.quiet():
        _held(svc, consumer, autopilot)
        for _ in range(common + 4):
            resumes.append(RawRequest(pair.b, {"command": "resume", "vehicle": 1}))
            # the worker holds it (it waits for the held frame), or it was refused at once
            assert wait_until(lambda: resumes[-1].done.is_set()
                              or svc.snapshot().get("commands_waiting") == len(resumes), 10), \
                svc.snapshot().get("commands_waiting")
        refused = [i for i, r in enumerate(resumes) if r.done.is_set()]
        waiting = svc.snapshot().get("commands_waiting")
        stop = RawRequest(pair.b, {"command": "stop"})
        assert stop.done.wait(10), "the stop was not answered"
        consumer.resume()
    assert waiting == common, waiting
    assert refused == list(range(common, common + 4)), [r.reply for r in resumes]
    assert all("requests wait for the worker: ask again" in resumes[i].reply["error"] for i in refused), \
        [resumes[i].reply for i in refused]
    assert stop.reply["ok"] and stop.reply["mission"]["state"] == "stopped", stop.reply
    assert all(r.done.wait(10) and r.reply["ok"] for r in resumes[:common]), [r.reply for r in resumes]
