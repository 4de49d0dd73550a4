"""The service's Zenoh callbacks do not starve Zenoh, over real sessions on
``tcp/127.0.0.1``: a MAVLink handler made slow (0.1 s a frame, injected by the test on
the service's per-frame callback) leaves the service answering ``service/health`` and
``service/config`` gets, on the vehicle's own link and on a client's, and every Zenoh
link up; the frames are handled in their order and none is lost while the service runs.

Zenoh calls a Python callback on its receiving task: a callback that takes long holds
every sample behind it on that link (a get among them) and, past the lease, the link
closes. The service's callbacks only copy a sample's bytes and its arrival; decoding and
handling are on the service's own threads (docs/reliability.md, "Zenoh's threads")."""

from __future__ import annotations

import json
import math
import threading
import time

import pytest
import zenoh
from conftest import open_zenoh_pair, query_json, wait_service_reachable, wait_until, zenoh_config

from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.service.config import ServiceConfig
from robustloc.service import daemon
from robustloc.service.daemon import Service

#: s a frame's handling is made to take: slower than the vehicle's frames come
SLOW = 0.1
#: s the vehicle streams while gets are asked (past Zenoh's 10 s lease)
STREAM = 24.0
#: frames/s of the vehicle's telemetry (a SITL sends about 65)
RATE = 65.0
#: s each get waits for its reply
GET_TIMEOUT = 3.0


def _health_and_config_gets(session: zenoh.Session, prefix: str, until: float, answered: list, unanswered: list,
                            peerless: list) -> None:
    """Ask ``service/health`` and ``service/config`` in turn until ``until`` (monotonic s);
    sort each get by whether a good reply came, and note the gets asked with no peer."""
    names = ("health", "config")
    i = 0
    while time.monotonic() < until:
        key = keys.service_queryable(prefix, names[i % 2])
        i += 1
        if not list(session.info.peers_zid()):
            peerless.append(key)
        sent = time.monotonic()
        good = [r for r in session.get(key, timeout=GET_TIMEOUT) if r.ok is not None]
        (answered if good else unanswered).append((key, round(time.monotonic() - sent, 2)))
        time.sleep(0.2)


def test_a_slow_mavlink_handler_leaves_every_get_answered_and_every_zenoh_link_up(tmp_path):
    pair = open_zenoh_pair()   # a: the service, listening; b: the vehicle's session
    client = zenoh.open(zenoh_config(connect=(pair.endpoint,)))
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "journal.db"))
    handled: list[int] = []
    stop = threading.Event()
    try:
        with Service(config, session=pair.a) as svc:
            on_mavlink = svc.vehicle_links._on_mavlink

            def slow(vehicle, msg):   # the handler made slow by the test: every frame takes SLOW s
                time.sleep(SLOW)
                handled.append(msg.get_seq())
                on_mavlink(vehicle, msg)

            svc.vehicle_links._on_mavlink = slow   # the link's callback looks it up for each frame
            vehicle = MavlinkLink(pair.b, 1, side="vehicle", source_system=1, source_component=1)
            assert vehicle.wait_for_peer(10.0), "the service's link did not match the vehicle's"
            for s in (pair.b, client):   # the premise: each session has learnt of the service's queryables
                wait_service_reachable(s, config.prefix, names=("health", "config"))
            sent = 0

            def stream() -> None:   # a rover's heartbeat at 1 Hz and its telemetry at RATE
                nonlocal sent
                start = time.monotonic()
                while not stop.is_set() and time.monotonic() - start < STREAM:
                    if sent % int(RATE) == 0:
                        vehicle.send(vehicle.mav.heartbeat_encode(10, 3, 1, 0, 4))
                    else:
                        vehicle.send(vehicle.mav.local_position_ned_encode(int(1e3 * (time.monotonic() - start)),
                                                                           0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                    sent += 1
                    stop.wait(1.0 / RATE)

            streamer = threading.Thread(target=stream, name="test-vehicle-stream", daemon=True)
            streamer.start()
            until = time.monotonic() + STREAM
            results = {name: ([], [], []) for name in ("vehicle", "client")}
            askers = [threading.Thread(target=_health_and_config_gets, args=(s, config.prefix, until, *results[name]),
                                       name=f"test-gets-{name}", daemon=True)
                      for name, s in (("vehicle", pair.b), ("client", client))]
            for t in askers:
                t.start()
            for t in askers:
                t.join(STREAM + 3 * GET_TIMEOUT)
            stop.set()
            streamer.join(5.0)
            # everything that came is handled or waits in the link's inbox (one frame in the handler)
            assert wait_until(lambda: sent - len(handled) - svc.links[1].backlog["queued"] <= 1, 10), \
                (sent, len(handled), svc.links[1].backlog)
            link_stats = svc.links[1].stats
            shown = query_json(client, keys.service_queryable(config.prefix, "state"))["links"]["1"]
            peers_after = {name: len(list(s.info.peers_zid())) for name, s in (("vehicle", pair.b),
                                                                                ("client", client))}
            vehicle.close()
    finally:
        stop.set()
        client.close()
        pair.b.close()
        pair.a.close()
    summary = {name: {"answered": len(a), "unanswered": len(u), "asked without a peer": len(p),
                      "first unanswered": u[:3]} for name, (a, u, p) in results.items()}
    for name, (answered, unanswered, peerless) in results.items():
        assert len(answered) >= 10, summary   # about one get every 0.2 s + the reply's time
        assert not unanswered and not peerless, summary
    assert peers_after == {"vehicle": 1, "client": 1}, (peers_after, summary)
    # the handler was slower than the frames came: it was still behind, in order, nothing lost
    assert 0 < len(handled) < sent, (len(handled), sent)
    assert handled == sorted(handled), handled[:20]
    assert link_stats["dropped"] == 0 and link_stats["missed"] == 0, link_stats
    # the backlog is visible on service/state
    assert shown["queued_max"] >= shown["queued"] > 0 and shown["dropped"] == 0, shown


def test_a_full_input_queue_holds_the_links_thread_not_zenoh_reads_are_answered_a_write_is_refused_at_once(
        tmp_path, monkeypatch):
    """The worker made slow (0.1 s a MAVLink message, injected on its core) behind a queue
    of 16 inputs: the link's thread waits for room (pushed back, behind), its inbox takes
    the rest; reads are answered at once from the snapshot, a write is refused at once
    (nothing done) instead of holding Zenoh's thread; once the worker is quick again every
    frame is handled, none lost."""
    monkeypatch.setattr(daemon, "MAX_QUEUE", 16)
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "journal.db"), max_steps=5)
    slow = threading.Event()
    slow.set()
    taken = []
    try:
        with Service(config, session=pair.a) as svc:
            handle = svc.core.handle_mavlink

            def slowed(*args, **kwargs):   # the worker's handling made slow by the test
                if slow.is_set():
                    time.sleep(0.1)
                taken.append(args[1].get_seq())
                return handle(*args, **kwargs)

            svc.core.handle_mavlink = slowed   # the worker looks it up for each input
            svc.drain_batch = 4   # the worker still loops (its watchdog) while it drains slowly
            vehicle = MavlinkLink(pair.b, 1, side="vehicle", source_system=1, source_component=1)
            assert vehicle.wait_for_peer(10.0)
            for i in range(300):   # about 4.6 s of a SITL's frames
                vehicle.send(vehicle.mav.heartbeat_encode(10, 3, 1, 0, 4) if i % 65 == 0 else
                             vehicle.mav.local_position_ned_encode(i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                time.sleep(1 / 65)
            assert wait_until(lambda: svc.pushed_back > 0 and svc.links[1].backlog["queued"] > 100, 10), \
                (svc.pushed_back, svc.links[1].backlog)
            reads, took = {}, {}
            for name in ("health", "config", "state"):
                sent = time.monotonic()
                reads[name] = query_json(pair.b, keys.service_queryable(config.prefix, name), timeout=2.0)
                took[name] = time.monotonic() - sent
            sent = time.monotonic()
            write = [r for r in pair.b.get(keys.service_queryable(config.prefix, "config"),
                                           payload=json.dumps({"max_steps": 40}).encode(), timeout=5.0)]
            write_took = time.monotonic() - sent
            behind = svc.snapshot()["behind"] or svc.behind_until() == math.inf
            slow.clear()
            assert wait_until(lambda: len(taken) == 300, 30), (len(taken), svc.links[1].backlog)
            after = query_json(pair.b, keys.service_queryable(config.prefix, "config"))
            counters = svc.core.all_counters()
            dropped, link_stats = svc.dropped, svc.links[1].stats
            vehicle.close()
    finally:
        pair.b.close()
        pair.a.close()
    assert max(took.values()) < 1.0, took
    assert reads["health"]["input_behind"] is True, reads["health"]
    assert reads["config"]["max_steps"] == 5
    assert behind
    assert len(write) == 1 and write[0].err is not None and write_took < 1.0, (write, write_took)
    error = json.loads(write[0].err.payload.to_bytes())["error"]
    assert "behind on its input" in error and "nothing done" in error, error
    assert after["max_steps"] == 5   # the refused write changed nothing
    assert counters["rejected.config"] >= 1, counters
    assert taken == [i % 256 for i in range(300)], taken[:20]   # every frame, in order (seq wraps at 256)
    assert dropped == 0 and link_stats["dropped"] == 0 and link_stats["missed"] == 0, link_stats


def test_what_the_worker_leaves_queued_as_the_service_stops_is_counted_dropped(tmp_path):
    """The worker made slow (0.05 s a MAVLink message) and its batch small: 100 frames the
    link decoded wait in the worker's queue as the service stops. Each is either handled or
    counted ``dropped`` (the worker's leftovers, one handed on after it stopped, one a link's
    thread delivers after the teardown), never lost uncounted; none of the 100 lost by the link."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "journal.db"))
    taken = []
    try:
        svc = Service(config, session=pair.a).start()
        handle = svc.core.handle_mavlink

        def slowed(*args, **kwargs):   # the worker's handling made slow by the test
            time.sleep(0.05)
            taken.append(args[1].get_seq())
            return handle(*args, **kwargs)

        svc.core.handle_mavlink = slowed
        svc.drain_batch = 4
        link = svc.links[1]
        vehicle = MavlinkLink(pair.b, 1, side="vehicle", source_system=1, source_component=1)
        assert vehicle.wait_for_peer(10.0)
        for i in range(100):
            vehicle.send(vehicle.mav.local_position_ned_encode(i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        assert wait_until(lambda: link.stats["received"] == 100, 10), link.stats
        svc.stop()
        late = vehicle.mav.local_position_ned_encode(100, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        svc.inputs.put(("mavlink", 1, late, False, 0.0))   # handed on after the worker stopped
        svc.vehicle_links._on_mavlink(1, late)   # delivered by a link's thread still running after the teardown
        vehicle.close()
    finally:
        pair.b.close()
        pair.a.close()
    assert len(taken) < 100, len(taken)   # the premise: the worker left some queued
    assert len(taken) + svc.dropped == 102, (len(taken), svc.dropped)
    assert link.stats["dropped"] == 0, link.stats


@pytest.mark.parametrize("full", [False, True])
def test_an_input_handed_on_as_the_worker_ends_is_in_its_last_drain_or_counted_dropped(full):
    """The race between a thread handing an input on (the bearing pump, a link's thread) and
    the worker ending: the thread finds the worker's queue open, the worker then ends and
    takes what is left (its last drain, each counted dropped), and the thread's input lands
    after that. It must be in the drain or counted where it is handed on, never left in a
    queue nobody reads (before: left there, neither handled nor counted). Real threads on
    the worker's own Inputs; the test holds the handing thread between its check and its put,
    and lets the worker end meanwhile. ``full``: the thread was waiting for room first."""
    from robustloc.service.worker import Inputs

    checked, go, ended = threading.Event(), threading.Event(), threading.Event()

    def closed() -> bool:   # what the daemon's Inputs asks (stopping, or the worker ended)
        now = ended.is_set()
        # the handing thread held right after its check (when full: the one after its wait for room)
        if threading.current_thread().name == "handing" and not checked.is_set() and \
                (not full or inputs.pushed_back):
            checked.set()
            go.wait(10)   # the worker ends meanwhile (if it can)
        return now

    inputs = Inputs(2, 1 << 20, closed)
    if full:
        inputs.queue.put_nowait(("mavlink", 1))
        inputs.queue.put_nowait(("mavlink", 2))
    hand = threading.Thread(target=inputs.put, args=(("bearing", 1, b"x"),), name="handing")
    hand.start()
    if full:
        assert wait_until(lambda: inputs.pushed_back == 1, 5)
        inputs.queue.get_nowait()   # room: the worker took one; the thread then checks and puts
    assert checked.wait(10), "the handing thread did not check"
    left: list = []

    def end_worker() -> None:   # what WorkerLoop.run's end does: the watchdog ends, then _drop_left
        ended.set()
        left.extend(inputs.drain())

    worker = threading.Thread(target=end_worker, name="worker")
    worker.start()
    worker.join(1.0)   # at once when nothing keeps the drain from interleaving with the put
    go.set()
    hand.join(10)
    worker.join(10)
    assert not hand.is_alive() and not worker.is_alive()
    mine = [x for x in left if x[0] == "bearing"]
    # in the drain (the worker counts it dropped) or counted dropped by the handing thread
    assert len(mine) + inputs.dropped == 1, (left, inputs.dropped)
    assert inputs.queue.empty(), list(inputs.queue.queue)
    inputs.put_nowait(("refused", "bearing", "late"))   # a count from Zenoh's thread, after it all
    assert inputs.queue.empty() and not inputs.counts and inputs.dropped == 2 - len(mine), inputs.dropped
