"""A burst of bearings on the vehicle's own Zenoh session (one companion process for the
MAVLink bridge and the camera): the service's full queue holds that whole link back, the
vehicle's heartbeat with it. The vehicle must not be declared lost for the service's own
push-back, nothing the transport delivered may be dropped, no command starts while the
service is behind, and a vehicle that really goes silent during an endless flood is still
declared lost within ``heartbeat_timeout + backlog_grace``
(docs/reliability.md#a-burst-on-the-vehicles-own-link)."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from conftest import (ZenohPair, free_port, journal_event_count, open_zenoh_pair, query_json, wait_progressing,
                      wait_until)
from test_faults_reboot import Rovers

from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.messages import Bearing
from robustloc.graphs.criteria import covariance_criteria
from robustloc.bridges.zenoh_session import ZenohSettings, make_config, open_session
from robustloc.service.config import ServiceConfig
from robustloc.service import daemon
from robustloc.service.daemon import Service
from robustloc.service.journal import open_existing
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle

BURST = 12_000   # bearings: three batches' worth (DRAIN_BATCH), or six queues' of SHALLOW
SHALLOW = 2048   # inputs: a queue the burst overfills, so that it pushes back
REORDER_WINDOW = 10.0   # s of the vehicle's clock (see the burst test's config)
CHUNK = 1000     # bearings of the burst stamped at one instant (see the burst test)
#: inputs: the stall test's queue, four batches (DRAIN_BATCH) deep. Full, it holds the service
#: behind and the link's thread waiting for room through the stall as the default MAX_QUEUE
#: (65 536) does, a quarter of the inputs flooded in before the stall. The endless flood keeps
#: the default: the time a heartbeat waits in the full queue is what it tells the rule by
#: (docs/testing.md, "The stall test's queue")
STALL_QUEUE = 4 * daemon.DRAIN_BATCH


def open_pair() -> ZenohPair:
    """Two sessions as the project opens them (bridges.zenoh_session: peer, scouting off,
    loopback TCP), as the service and a rover's companion process would have them."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    a = open_session(ZenohSettings(listen=(endpoint,)))
    b = open_session(ZenohSettings(connect=(endpoint,)))
    if not wait_until(lambda: list(b.info.peers_zid()), 10):
        b.close()
        a.close()
        raise AssertionError(f"the sessions did not connect on {endpoint}")
    return ZenohPair(a, b, endpoint)


def refusals(svc: Service) -> dict:
    """The service's refusal counts and its last distinct reasons: why bearings that arrived
    were not accepted (a count that stops is not always a loss in transit)."""
    c = svc.core.counters
    return {"counters": {k: v for k, v in c.items() if k.startswith("rejected.")},
            "reasons": sorted({r.reason for r in svc.core.rejections})[:5]}


def burst_bearings(svc: Service, n: int, sensor: str = "burst", first_seq: int = 1) -> list[bytes]:
    """``n`` bearings of the source from where vehicle 1 stands, at its newest telemetry
    time, with the scenario's bounded-uniform noise (what a camera replaying a buffer
    taken while standing would send), numbered from ``first_seq``."""
    vs = svc.core.vehicles[1]
    x, y = vs.belief[:2]
    src = PRESETS["paper-2016"].source
    az = math.atan2(src[1] - y, src[0] - x)
    noise = np.random.default_rng([7, first_seq]).uniform(-0.17, 0.17, n)
    return [Bearing(vehicle=1, time=vs.telemetry_time, azimuth=az + float(e), frame="world", sigma=0.1,
                    sensor=sensor, seq=first_seq + i).to_bytes() for i, e in enumerate(noise)]


def _ranged(snap) -> bool:
    """The estimate gives the source a range within half of it (2 sigma, the intake's bound)."""
    cov = None if snap is None or snap.source is None else snap.known_cov
    return cov is not None and 2.0 * float(covariance_criteria(cov)["e"]) < 0.5 * math.hypot(*snap.source)


@pytest.mark.parametrize("shallow", [False, True], ids=["deep-queue", "pushing-back"])
def test_a_burst_on_the_vehicles_own_session_keeps_the_vehicle_and_every_bearing(tmp_path, monkeypatch, shallow):
    """12 000 bearings put by a BLOCK publisher on the SITL's own session while the mission
    runs: the vehicle is not lost; every bearing is accepted and journaled once, none
    dropped; the service is behind while more than a batch waits, and no target went out
    then; the mission goes on afterwards. The default queue holds the burst (nothing
    pushes back, so the heartbeat is not held back upstream); a queue of SHALLOW inputs
    really pushes back (on the thread that moves bearings out of Zenoh's channel, and once
    that channel is full, upstream)."""
    if shallow:
        monkeypatch.setattr(daemon, "MAX_QUEUE", SHALLOW)
    pair = open_pair()
    # the default heartbeat_timeout (3 s): the SITL beats at 1 Hz, and on a loaded machine two
    # of its heartbeats may arrive up to 3 s apart (asserted below) with nothing holding them.
    # The mission goes on while the burst drains, and its own goniometer with it: a live bearing
    # put amid the burst and newer than the burst's stamp by more than reorder_window makes the
    # service refuse the rest of it as out of order (by design, counted). So the burst is put
    # in CHUNKs, each stamped at the vehicle's newest telemetry time when it is built (a camera
    # replaying its buffer a chunk at a time), and the window is REORDER_WINDOW: a chunk puts
    # in well under it, where the whole burst, stamped at one instant, took more than 10 s to
    # put on a loaded machine. This test is about the link, not the window
    config = ServiceConfig(vehicles=(1,), max_steps=400, candidates=36, journal=str(tmp_path / "j.db"),
                           heartbeat_timeout=3.0, reorder_window=REORDER_WINDOW)
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=3, lockstep=False), session=pair.b)
    behind_targets: list[bool] = []
    try:
        with Service(config, session=pair.a) as svc, sitl:
            # and until the source has a range: a late bearing goes onto the pose nearest its
            # time, refused when that pose is farther off than the bearing tells (sigma times the
            # least range the estimate allows; the 1 mm arrival tolerance before any estimate),
            # and on a loaded machine the mission moves on past the burst's stamp while it drains
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 3 and _ranged(svc.core.snapshot), 120), \
                "the mission did not start, or its source has no range yet"
            link = svc.links[1]
            send = link.send

            def watched_send(msg):   # every target the service sends: was it behind at that tick?
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    # sampled at each tick, once the worker has drained its queue: a burst that
                    # starts during the update after it is newer than the decision, as any input
                    behind_targets.append(svc.core.input_behind)
                return send(msg)

            link.send = watched_send
            c = svc.core.counters
            accepted, steps = c["bearing.accepted"], svc.core.vehicles[1].steps
            # the vehicle's own session: its MAVLink frames and the bearings share one link
            pub = pair.b.declare_publisher(keys.bearing("robustloc", 1), congestion_control=zenoh.CongestionControl.BLOCK)
            saw_behind = threading.Event()
            watching = threading.Event()

            heard_gaps = [0.0]   # s between the heartbeats' arrivals while the burst drains

            def watch() -> None:
                last = svc._heard.get(1)
                while not watching.is_set():
                    if svc.behind_until() == math.inf:
                        saw_behind.set()
                    now = svc._heard.get(1)
                    if now != last:
                        heard_gaps.append(now - last)
                        last = now
                    watching.wait(0.002)

            watcher = threading.Thread(target=watch, daemon=True)
            watcher.start()
            for first in range(1, BURST + 1, CHUNK):
                for p in burst_bearings(svc, min(CHUNK, BURST + 1 - first), first_seq=first):
                    pub.put(p)
            # as long as it drains (a loaded machine slows it); a count that stops names the refusals, if any
            assert wait_progressing(lambda: c["bearing.accepted"] - accepted, BURST, stall=60), \
                (c["bearing.accepted"] - accepted, refusals(svc))
            watching.set()
            watcher.join(5)
            assert saw_behind.is_set(), "the service was never behind: nothing tested"
            assert (svc.pushed_back > 0) == shallow, svc.pushed_back
            if not shallow:   # the SITL beats at 1 Hz: nothing held its heartbeat back upstream
                assert max(heard_gaps) < 3.0, heard_gaps
            assert c["vehicle.heartbeat_lost"] == 0
            assert svc.dropped == 0
            assert not any(k.startswith("rejected.") for k in c), refusals(svc)
            # the mission goes on once caught up: health ok, new steps and targets
            assert wait_until(lambda: svc.health()["status"] == "ok", 20), svc.health()
            assert wait_until(lambda: svc.core.vehicles[1].steps >= steps + 2, 60)
            assert behind_targets and not any(behind_targets), "a target went out while the service was behind"
            state = query_json(pair.a, keys.service_queryable("robustloc", "state"))
            assert state["dropped"] == 0 and state["pushed_back"] == svc.pushed_back and state["behind"] is False
            assert svc.core.diagnostics().counters.get("queue.pushed_back", 0) == svc.pushed_back
            pub.undeclare()
        with open_existing(str(tmp_path / "j.db")) as j:
            burst = [ev for ev in j.events() if ev.kind == "bearing" and ev.payload.get("sensor") == "burst"]
        assert sorted(ev.payload["seq"] for ev in burst) == list(range(1, BURST + 1))   # each once
        assert journal_event_count(str(tmp_path / "j.db"), "bearing") >= BURST + steps
    finally:
        pair.b.close()
        pair.a.close()


def flood_process(endpoint: str, t: float, azimuth: float) -> None:
    """A sensor in its own process (its own GIL: nothing here slows the service): new
    bearings, each accepted and journaled, as fast as a BLOCK publisher can put them,
    until stdin closes. It waits as long as the service pushes back: Zenoh's default
    closes a link whose BLOCK put waited 5 s."""
    conf = make_config(ZenohSettings(connect=(endpoint,)))
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", "600000000")
    session = zenoh.open(conf)
    pub = session.declare_publisher(keys.bearing("robustloc", 1), congestion_control=zenoh.CongestionControl.BLOCK)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    noise = np.random.default_rng(11).uniform(-0.17, 0.17, 4096)
    print("flooding", flush=True)
    i = 0
    while not stop.is_set():
        pub.put(Bearing(vehicle=1, time=t, azimuth=azimuth + float(noise[i % 4096]), frame="world", sigma=0.1,
                        sensor="flood", seq=1 + i).to_bytes())
        i += 1
    pub.undeclare()
    session.close()


def test_a_vehicle_silent_during_an_endless_flood_is_lost_within_timeout_plus_grace(tmp_path):
    """Negative control: a vehicle (pymavlink codec over Zenoh) heartbeats, then stops, while
    a sensor in another process floods bearings faster than the service drains them, for
    as long as it takes. The service stays behind, yet declares the vehicle lost at most
    heartbeat_timeout + backlog_grace (+ the update in progress) after the last heartbeat
    it heard, and not before heartbeat_timeout."""
    timeout, grace = 1.0, 2.0
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, max_steps=0,
                           heartbeat_timeout=timeout, backlog_grace=grace)
    beats = sensor = None
    try:
        with Service(config, session=pair.a) as svc:
            beats = start_autopilot(pair.endpoint)
            vs = svc.core.vehicles[1]
            sensor = start_flood(svc, pair.endpoint)
            c = svc.core.counters
            assert c["vehicle.heartbeat_lost"] == 0
            behind_while_silent = []
            flushes = [0.0]   # the service's own update times in this run (each stays shown until the next)
            tell(beats, "silent")   # the vehicle goes silent (its telemetry goes on: no heartbeat is no link)

            stalls = [0.0]    # how long the worker had not looped, as seen at each poll (updates, and a
            #                   loaded machine's scheduling: the worker is one of several busy threads)
            polls = [time.monotonic()]   # when this thread polled: its own gaps beyond the 10 ms it
            #                              asks for are the machine's scheduling too, which a stall
            #                              of the worker seen only at a poll can under-state

            def lost() -> bool:
                polls.append(time.monotonic())
                behind_while_silent.append(svc.behind_until() == math.inf)
                flushes.append(1e-3 * svc.core.timings.get("flush_ms", 0.0))
                stalls.append(svc.watchdog.age())
                return c["vehicle.heartbeat_lost"] >= 1

            assert wait_until(lost, 4 * (timeout + grace) + 30), "never declared lost"
            # when the service gave the verdict (its refusal's wall time on the monotonic clock
            # of _heard), not when this thread, competing with the flood for the GIL, saw it
            verdict = next(r for r in reversed(list(svc.core.rejections)) if "heartbeat lost" in r.reason)
            declared = verdict.time - (time.time() - time.monotonic())
            heard = svc._heard[1]
            # the bound holds whether the verdict came while still behind or just after a catch-up;
            # beyond it: the update in progress at the deadline and the one whose tick gives the
            # verdict (their longest in this run, or the worker's longest stall between loops: a
            # loaded machine widens the bound with them), and the ticks' and this poll's period
            gap = max(b - a for a, b in zip(polls, polls[1:]))
            worker = max(max(flushes), max(stalls), svc.watchdog.gap_max)   # the worker's own, not only as polled
            slack = 2.0 * worker + gap + 0.5
            assert timeout < declared - heard <= timeout + grace + slack, (declared - heard, max(flushes), max(stalls),
                                                                           svc.watchdog.gap_max, gap)
            assert sum(behind_while_silent) > len(behind_while_silent) / 2, "the flood did not hold the service behind"
            assert svc.pushed_back > 0 and svc.dropped == 0
            # the flood ends: the heartbeats that queued behind it before the verdict do not
            # bring the link back (the vehicle is still silent), one after it does
            sensor.stdin.close()
            # the queue's 65 536 inputs and the pump's channel drained: as long as it takes while the
            # worker goes on taking them (at load 30, one loop of 4 096 inputs took up to 12 s)
            caught_up = lambda: svc.behind_until() != math.inf and svc.inputs.queue.empty()   # noqa: E731
            assert wait_progressing(lambda: math.inf if caught_up() else svc.inputs.handled, math.inf, stall=60), \
                "never caught up: the worker stopped taking inputs"
            assert vs.link == "lost" and c["vehicle.heartbeat_back"] == 0, (vs.link, c["vehicle.heartbeat_back"],
                                                                            c["vehicle.heartbeat_before_lost"])
            assert c["vehicle.heartbeat_lost"] == 1
            tell(beats, "beat")
            assert wait_until(lambda: c["vehicle.heartbeat_back"] == 1 and vs.link != "lost", 20)
    finally:
        for proc in (beats, sensor):
            if proc is not None:
                proc.stdin.close()
                proc.wait(30)
        pair.b.close()
        pair.a.close()


def test_a_worker_stall_past_timeout_plus_grace_while_behind_is_not_the_vehicles_silence(tmp_path, monkeypatch):
    """The other side of the negative control: the vehicle (pymavlink codec over Zenoh) goes
    on heartbeating at 5 Hz while the flood holds the service behind, and the worker stalls
    in an update for longer than heartbeat_timeout + backlog_grace (a loaded machine). Its
    link's thread waits for room in the full queue meanwhile, so the heartbeats wait
    undecoded in the link's inbox; but they arrived: no loss, no heartbeat back."""
    timeout, grace = 1.0, 2.0
    stall = timeout + grace + 2.0
    monkeypatch.setattr(daemon, "MAX_QUEUE", STALL_QUEUE)
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, max_steps=0,
                           heartbeat_timeout=timeout, backlog_grace=grace)
    beats = sensor = None
    try:
        with Service(config, session=pair.a) as svc:
            beats = start_autopilot(pair.endpoint)
            vs, c = svc.core.vehicles[1], svc.core.counters
            sensor = start_flood(svc, pair.endpoint)
            assert c["vehicle.heartbeat_lost"] == 0
            flush, stalled, resumed = svc.core.flush, threading.Event(), threading.Event()

            def stalling_flush(now: float, force: bool = False) -> None:
                if svc.behind_until() != math.inf:   # the stall is one while behind (the flood's full queue)
                    flush(now, force)
                    return
                svc.core.flush = flush   # once: the update that stalls
                stalled.set()
                time.sleep(stall)   # the worker's thread held (no CPU for it), the rest of the service running
                # then it drains slowly (a loaded machine): its next tick comes before the link's
                # thread, one frame per room made in the queue, has decoded what waited
                svc.drain_batch = 4
                resumed.set()
                flush(time.monotonic(), force)

            svc.core.flush = stalling_flush
            assert stalled.wait(60) and resumed.wait(stall + 60)
            heard = svc._heard[1]
            # its heartbeats go on arriving: the link's thread caught up once the worker drained
            assert wait_progressing(lambda: math.inf if svc._heard[1] > heard + stall else svc.inputs.handled, math.inf,
                                    stall=60), "the link never caught up after the stall"
            assert c["vehicle.heartbeat_lost"] == 0 and c["vehicle.heartbeat_back"] == 0, \
                (c["vehicle.heartbeat_lost"], [r.reason for r in svc.core.rejections if "heartbeat" in r.reason])
            assert vs.link != "lost"
    finally:
        for proc in (beats, sensor):
            if proc is not None:
                proc.stdin.close()
                proc.wait(30)
        pair.b.close()
        pair.a.close()


def test_while_behind_no_command_starts_and_silence_counts_from_the_catch_up(tmp_path):
    """In process, on a clock the test moves: behind on its input, the core plans nothing,
    re-sends nothing, does not configure, and keeps a silent vehicle's link for
    backlog_grace; caught up, the silence counts from then and the plan goes out."""
    rig = Rovers(tmp_path, vehicles=(1,))
    core = rig.core
    caught_up = [math.inf]
    core.behind_until = lambda: caught_up[0]
    try:
        for _ in range(3):
            caught_up[0] = -math.inf
            rig.step(1)
        vs = core.vehicles[1]
        assert vs.phase == "moving"
        steps = vs.steps
        caught_up[0] = math.inf   # behind from here
        rig.t_ms[1] += 100
        rig.pos[1] = vs.target
        rig.position(1)   # at the target
        assert vs.phase == "awaiting-bearing"
        sent = len(rig.out.sent)
        rig.core.handle_bearing_payload(1, Bearing(vehicle=1, time=rig.t_ms[1] / 1000, azimuth=math.atan2(1 - vs.target[1], -vs.target[0]),
                                                   frame="world", sigma=0.1).to_bytes(), rig.now)
        heard = rig.now
        for _ in range(int((core.config.heartbeat_timeout + core.config.backlog_grace) / 0.5) - 1):
            rig.now += 0.5
            core.tick(rig.now)
        assert vs.steps == steps + 1 and vs.phase == "idle"   # the bearing completed the step ...
        assert len(rig.out.sent) == sent   # ... but nothing was planned nor sent while behind
        assert vs.link == "ready"          # silent for timeout + grace - 0.5 s: not lost
        rig.now += 1.0
        core.tick(rig.now)
        assert vs.link == "lost" and rig.now - heard > core.config.heartbeat_timeout + core.config.backlog_grace
        # caught up: a fresh heartbeat (and, the link having been lost, the vehicle's report of
        # the service's destination), the plan goes out at the next tick
        caught_up[0] = rig.now
        rig.heartbeat(1)
        rig.report(1)
        rig.position(1)
        core.tick(rig.now)
        assert vs.link == "ready" and "SET_POSITION_TARGET_LOCAL_NED" in rig.sent_to(1)[sent:]
        # a short backlog later: silence counts from the catch-up, not from the last heartbeat
        heard = rig.now
        caught_up[0] = heard + 2.0
        rig.now = heard + 2.0 + core.config.heartbeat_timeout - 0.1
        core.tick(rig.now)
        assert vs.link == "ready"
        rig.now += 0.2
        core.tick(rig.now)
        assert vs.link == "lost"
    finally:
        rig.journal.close()


def autopilot_process(endpoint: str) -> None:
    """A vehicle's autopilot in its own process (pymavlink codec over Zenoh): a heartbeat and
    a position every 0.2 s, the heartbeat only while beating; "silent" and "beat" on stdin
    switch it (each answered once applied), its end ends it. In the test's process its thread
    shared the GIL with the flooded service, and at load 30-40 went unscheduled for up to 2.5 s:
    a silence on the wire, rightly judged lost (the heartbeats never sent, not the service's)."""
    session = open_session(ZenohSettings(connect=(endpoint,)))
    vehicle = MavlinkLink(session, 1, side="vehicle", source_system=1, source_component=1)
    beating, stop = threading.Event(), threading.Event()
    beating.set()

    def commands() -> None:
        for line in sys.stdin:
            (beating.clear if line.strip() == "silent" else beating.set)()
            print(line.strip(), flush=True)
        stop.set()

    threading.Thread(target=commands, daemon=True).start()
    print("beating", flush=True)
    t0 = time.monotonic()
    while not stop.is_set():
        if beating.is_set():
            vehicle.send(vehicle.mav.heartbeat_encode(10, 3, 1 | 128, 15, 4))
        vehicle.send(vehicle.mav.local_position_ned_encode(int(1000 * (time.monotonic() - t0)), 0.0, 0.0, 0, 0, 0, 0))
        stop.wait(0.2)
    vehicle.close()
    session.close()


def start_autopilot(endpoint: str) -> subprocess.Popen:
    """:func:`autopilot_process`, started and beating."""
    proc = subprocess.Popen([sys.executable, __file__, "autopilot", endpoint], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "beating"
    return proc


def start_flood(svc: Service, endpoint: str) -> subprocess.Popen:
    """Once vehicle 1 is registered: :func:`flood_process` toward the source from its belief,
    started, and the service behind and pushing back (the queue full: a callback waited for
    room), not only a batch and more queued: a loaded machine's flooder takes longer to fill it."""
    vs = svc.core.vehicles[1]
    assert wait_until(lambda: vs.registered and vs.link != "waiting", 20)
    src = PRESETS["paper-2016"].source
    sensor = subprocess.Popen([sys.executable, __file__, endpoint, repr(vs.telemetry_time),
                               repr(math.atan2(src[1] - vs.belief[1], src[0] - vs.belief[0]))],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert sensor.stdout.readline().strip() == "flooding"
        assert wait_until(lambda: svc.pushed_back > 0 and svc.behind_until() == math.inf, 120), \
            "the flood never filled the queue"
    except BaseException:
        sensor.kill()
        sensor.wait(30)
        raise
    return sensor


def tell(proc: subprocess.Popen, command: str) -> None:
    """Send the autopilot process ``command`` and wait until it has applied it."""
    proc.stdin.write(command + "\n")
    proc.stdin.flush()
    assert proc.stdout.readline().strip() == command


if __name__ == "__main__":
    if sys.argv[1] == "autopilot":
        autopilot_process(sys.argv[2])
    else:
        flood_process(sys.argv[1], float(sys.argv[2]), float(sys.argv[3]))


def test_state_ages_the_heartbeat_from_its_arrival_not_from_when_a_stuck_worker_took_it(tmp_path):
    """The worker stuck on its journal writer (SIGSTOP) while the SITL rover's heartbeats
    arrive, then stop: once it runs again and takes the heartbeats that queued meanwhile,
    ``service/state``'s ``heartbeat_age`` counts from the last one's arrival, as the link's
    liveness does, not from when the worker took it."""
    import os
    import signal

    pair = open_pair()
    # a long heartbeat_timeout: the silence is not a lost link, only an age to report
    config = ServiceConfig(vehicles=(1,), max_steps=0, candidates=36, journal=str(tmp_path / "j.db"),
                           heartbeat_timeout=60.0)
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=3, lockstep=False), session=pair.b)
    silence = 4.0
    try:
        with Service(config, session=pair.a) as svc:
            sitl.start()
            vs = svc.core.vehicles[1]
            assert wait_until(lambda: vs.hb_wall is not None and vs.link != "waiting", 30), vs.link
            pid = svc.journal.writer_pid
            os.kill(pid, signal.SIGSTOP)
            try:
                # a config change is journaled before it applies: the worker waits on the writer
                pair.b.get(keys.service_queryable("robustloc", "config"), payload=b'{"candidates": 90}', timeout=1.0)
                assert wait_until(lambda: not svc.worker_alive(), 10 + daemon.WATCHDOG)
                stuck = svc._heard[1]
                assert wait_until(lambda: svc._heard[1] > stuck, 10), "no heartbeat arrived while it was stuck"
                sitl.stop()   # its heartbeats stop
                assert wait_until(lambda: time.monotonic() - svc._heard[1] > silence, 2 * silence + 10)
            finally:
                os.kill(pid, signal.SIGCONT)
            resumed = time.monotonic()
            arrived = svc._heard[1]
            assert wait_until(lambda: svc.snapshots.refreshed > resumed and svc.inputs.queue.empty() and vs.hb_wall >= resumed, 30)
            state = query_json(pair.b, keys.service_queryable("robustloc", "state"))
            took = vs.hb_wall
    finally:
        pair.b.close()
        pair.a.close()
    v = state["vehicles"]["1"]
    assert v["link"] in ("configuring", "ready") and svc._heard[1] == arrived, (v, arrived)   # not lost
    # the snapshot was made after the worker took it (took >= resumed) and after it arrived
    assert v["heartbeat_age"] >= resumed - arrived > silence, (v["heartbeat_age"], resumed - arrived, took - arrived)


def test_an_operators_manual_in_the_steady_heartbeat_taken_after_a_worker_stall_pauses_at_once(tmp_path):
    """Vehicle 1 over real Zenoh (pymavlink codec), ready in GUIDED; the worker takes its
    GUIDED heartbeat, then sticks on its journal writer (SIGSTOP) for over 2 s, while the
    next heartbeat of its 1 Hz rhythm says MANUAL, disarmed (an operator). Once the worker
    runs again it takes that heartbeat 2 s after its predecessor, but it arrived 1 s after
    it: no silence, no boot, the vehicle is its operator's at once (not boot-like, waiting
    for its clock)."""
    import os
    import signal

    pair = open_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=0, candidates=36, journal=str(tmp_path / "j.db"),
                           heartbeat_timeout=60.0, bearing_timeout=3600.0)
    link = MavlinkLink(pair.b, 1, side="vehicle", source_system=1, source_component=1)
    t_ms = [1000]

    def heartbeat(mode: int, armed: bool) -> float:
        link.send(link.mav.heartbeat_encode(10, 3, 1 | (128 if armed else 0), mode, 4))
        return time.monotonic()

    def position() -> None:
        t_ms[0] += 100
        link.send(link.mav.local_position_ned_encode(t_ms[0], 0.0, -0.5, 0, 0, 0, 0))

    try:
        with Service(config, session=pair.a) as svc:
            vs, c = svc.core.vehicles[1], svc.core.counters
            link.send(link.mav.attitude_encode(t_ms[0], 0, 0, 0.0, 0, 0, 0))
            deadline = time.monotonic() + 20
            while vs.link != "ready" and time.monotonic() < deadline:
                heartbeat(15, True)
                position()
                wait_until(lambda: vs.link == "ready", 0.3)
            assert vs.link == "ready", vs.link
            pid = svc.journal.writer_pid
            for _attempt in range(5):   # the stall must start within a second of the GUIDED heartbeat
                settled = heartbeat(15, True)
                if not wait_until(lambda: vs.hb_wall >= settled and svc.inputs.queue.empty(), 10):
                    continue   # not taken, or other input still queued (a loaded machine): again
                os.kill(pid, signal.SIGSTOP)
                try:
                    guided = heartbeat(15, True)
                    if not wait_until(lambda: vs.hb_wall >= guided, 2):
                        continue   # the worker was writing (the journal): it stuck before taking it
                    # a config change is journaled before it applies: the worker takes it, then waits on the writer
                    asked = svc.requests.next_id
                    pair.b.get(keys.service_queryable("robustloc", "config"), payload=b'{"candidates": 90}',
                               timeout=1.0)
                    assert wait_until(lambda: svc.requests.next_id > asked and not svc.requests.queries
                                      and svc.watchdog.age() > 0.3, 10), "the worker did not stick"
                    if time.monotonic() - guided > 1.2:
                        continue   # a loaded machine took too long: the next heartbeat would follow a silence
                    manual = heartbeat(0, False)   # the operator's, 1 s after the last at most
                    position()
                    assert wait_until(lambda: time.monotonic() - max(svc.watchdog.last, guided) > 2.0, 10)
                    taken = vs.hb_wall
                    break
                finally:
                    os.kill(pid, signal.SIGCONT)
                    assert wait_until(lambda: svc.inputs.queue.empty() and svc.watchdog.age() < 0.3, 20)
            else:
                pytest.fail("the worker never stuck within a second of a heartbeat")
            assert wait_until(lambda: vs.control == "paused-by-operator", 10), (vs.control, vs.boot_like)
            assert taken < guided + 0.5 and vs.hb_wall - taken > 2.0 and manual - guided <= 1.2
            boot_like, reason = c.get("vehicle.boot_like_change", 0), vs.control_reason
    finally:
        link.close()
        pair.b.close()
        pair.a.close()
    assert boot_like == 0, "an operator's change in the steady heartbeat was judged as a boot"
    assert reason == "left GUIDED/armed (mode 0, armed False) without a command of the service", reason
