"""service/: end to end over real Zenoh sessions and MAVLink, SQLite journal on disk."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import free_port, open_zenoh_pair, query_json, wait_until
from robustloc.bridges import keys
from robustloc.bridges.messages import Bearing, Estimate, Plan
from robustloc.errors import ConfigError
from robustloc.service.config import ServiceConfig, load_config
from robustloc.service.recovery import replay_events
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

PAPER = load_scenario("paper-2016")


class Mission:
    """Service on session a, SITL rover(s) on session b, topics recorded."""

    def __init__(self, tmp_path: Path, steps: int, vehicles=(1,), seed=3, criterion="posterior-d", pair=None,
                 **cfg):
        self.pair = pair or open_zenoh_pair()
        self.config = ServiceConfig(vehicles=tuple(vehicles), max_steps=steps, criterion=criterion,
                                    journal=str(tmp_path / "journal.db"), **cfg)
        self.plans: list[Plan] = []
        self.estimates: list[Estimate] = []
        self.truth: list[dict] = []
        self.seed = seed
        self.vehicles = vehicles
        self._subs = [
            self.pair.a.declare_subscriber(keys.plan("robustloc"), lambda s: self.plans.append(
                Plan.from_bytes(s.payload.to_bytes()))),
            self.pair.a.declare_subscriber(keys.estimate("robustloc"), lambda s: self.estimates.append(
                Estimate.from_bytes(s.payload.to_bytes()))),
            self.pair.b.declare_subscriber(keys.sim_truth("robustloc"), lambda s: self.truth.append(
                json.loads(s.payload.to_bytes()))),
        ]
        self.sims = []
        for i, v in enumerate(vehicles):
            sc = PAPER if i == 0 else PAPER.with_(start=(0.3 * i, -0.2 * i))
            self.sims.append(SitlVehicle(sc, SitlConfig(vehicle=v, seed=seed + i, lockstep=True), session=self.pair.b))

    def start_sims(self):
        for s in self.sims:
            s.start()

    def stop_sims(self):
        for s in self.sims:
            s.stop()

    def close(self):
        for s in self._subs:
            s.undeclare()
        self.pair.b.close()
        self.pair.a.close()


def crlb_sqrt_trace(truth: list[dict], sigma: float) -> float:
    src = PAPER.source_array
    arrivals = [r for r in truth if "bearing" in r]   # the rover took a bearing there
    pts = np.array([[r["x"], r["y"]] for r in arrivals]) if arrivals else np.zeros((0, 2))
    d = src - pts
    rho2 = np.sum(d * d, axis=1)
    g = np.stack([-d[:, 1], d[:, 0]], axis=1) / rho2[:, None]
    info = g.T @ g / sigma**2
    return math.sqrt(np.trace(np.linalg.inv(info)))


def test_forty_step_mission_converges_journals_every_bearing_and_plan(tmp_path):
    m = Mission(tmp_path, steps=40)
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            assert wait_until(lambda: len(m.estimates) >= 40, 5)
            state = svc.core.state()
        m.stop_sims()
    finally:
        m.close()
    assert state["mission"]["state"] == "completed"
    assert state["mission"]["steps"] == {1: 40}
    # every bearing the rover took (the arming look, then one per step) is in the journal, once
    with Journal(tmp_path / "journal.db") as j:
        bearings = [e.payload for e in j.events(("bearing",))]
        plans = [e.payload for e in j.events(("plan",))]
    assert len(bearings) == 41
    assert len({(b["time"], b["azimuth"]) for b in bearings}) == 41
    # the plan topic carried every heading the journal decided
    assert [round(p.heading, 12) for p in m.plans] == [round(p["heading"], 12) for p in plans]
    assert len(plans) == 40
    # converged: within 5 sqrt(tr CRLB) of the truth (CRLB of the path actually driven,
    # sigma = 10 deg / sqrt(3)); the first-order bound of an efficient estimator is 1x,
    # 5x leaves room for the bias of a 40-bearing, 0.4 m baseline problem
    final = m.estimates[-1]
    assert final.observable
    err = math.dist(final.source, PAPER.source)
    bound = crlb_sqrt_trace(m.truth, PAPER.bearing_std)
    assert err < 5 * bound, (err, bound)
    assert err < 0.5


def test_restart_from_journal_continues_without_losing_a_measurement(tmp_path):
    pair = open_zenoh_pair()
    m = Mission(tmp_path, steps=20, pair=pair)
    try:
        with Service(m.config, session=pair.a) as svc:
            m.start_sims()
            assert wait_until(lambda: svc.core.state()["mission"]["steps"][1] >= 8, 30)
        # service stopped mid-mission (the rover keeps its state); start a new one on the same journal
        with Journal(tmp_path / "journal.db") as j:
            before = [e.payload for e in j.events(("bearing",))]
        assert 8 <= len(before) < 20
        with Service(m.config, session=pair.a) as svc2:
            restored = svc2.core.state()
            # every journaled bearing is back (the rover, still driving, may already have added one)
            assert restored["estimate"]["bearings"] >= len(before)
            assert svc2.wait(timeout=60)
            state = svc2.core.state()
        m.stop_sims()
    finally:
        m.close()
    assert state["mission"]["state"] == "completed"
    with Journal(tmp_path / "journal.db") as j:
        after = [e.payload for e in j.events(("bearing",))]
        events = list(j.events())
    # nothing accepted before the restart was lost, nothing duplicated
    assert after[:len(before)] == before
    assert len({(b["time"], b["azimuth"]) for b in after}) == len(after)
    assert sum(1 for b in after if b["completes_step"]) == 20
    # an offline replay of the journal reproduces the live final estimate
    _est, snaps = replay_events(events, ServiceConfig(journal=str(tmp_path / "x.db")))
    assert np.allclose(snaps[-1].source, state["estimate"]["source"], rtol=0, atol=1e-12)


def test_runtime_criterion_switch_and_bad_config_rejected(tmp_path):
    # guard off: its warm-up would otherwise (rightly) answer with identification-d early on
    m = Mission(tmp_path, steps=25, criterion="identification-d", guard=False)
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            assert wait_until(lambda: len(m.plans) >= 12, 30)
            # a bad value is refused with a clear error, the old value stays
            bad = query_json(m.pair.b, keys.service_queryable("robustloc", "config"), {"candidates": -3})
            assert bad["ok"] is False and "candidates" in bad["error"]
            bad2 = query_json(m.pair.b, keys.service_queryable("robustloc", "config"), {"criterion": "posterior-zz"})
            assert bad2["ok"] is False and "criterion" in bad2["error"]
            cur = query_json(m.pair.b, keys.service_queryable("robustloc", "config"))
            assert cur["criterion"] == "identification-d" and cur["candidates"] == 360
            ok = query_json(m.pair.b, keys.service_queryable("robustloc", "config"), {"criterion": "uncertainty-d"})
            assert ok["ok"] is True and ok["config"]["criterion"] == "uncertainty-d"
            n_switch = len(m.plans)
            assert svc.wait(timeout=60)
            health = query_json(m.pair.b, keys.service_queryable("robustloc", "health"))
            state = query_json(m.pair.b, keys.service_queryable("robustloc", "state"))
        m.stop_sims()
    finally:
        m.close()
    crits = [p.criterion for p in m.plans]
    # every plan decided before the switch used the old criterion; from the next step on, the new one
    assert all(c in ("identification-d", "fallback-heading", "fallback-perpendicular") for c in crits[:n_switch - 1])
    assert set(crits[n_switch + 1:]) == {"uncertainty-d"}
    assert health["status"] == "ok" and health["worker_alive"] is True
    assert state["mission"]["state"] == "completed"
    assert state["counters"]["rejected.config"] == 2
    with Journal(tmp_path / "journal.db") as j:
        changes = [e.payload for e in j.events(("config",)) if e.payload.get("reason") == "request"]
        refused = [e.payload for e in j.events(("config",)) if e.payload.get("reason") == "refused"]
    assert len(changes) == 1 and changes[0]["changes"] == {"criterion": "uncertainty-d"}
    assert refused == []   # invalid requests are counted, not journaled (only a valid one the planner cannot run)


def test_mission_pause_resume_and_bearing_rejections(tmp_path):
    m = Mission(tmp_path, steps=12)
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            assert wait_until(lambda: len(m.plans) >= 3, 30)
            paused = query_json(m.pair.b, keys.service_queryable("robustloc", "mission"), {"command": "pause"})
            assert paused["mission"]["state"] == "paused"
            # a second pause (a nervous operator, a script's retry): the same state, said so, nothing journaled
            twice = query_json(m.pair.b, keys.service_queryable("robustloc", "mission"), {"command": "pause"})
            assert twice["ok"] and (twice["mission"]["state"], twice["mission"]["reason"], twice["mission"]["note"]) \
                == ("paused", paused["mission"]["reason"], "already paused"), twice
            assert svc.core.counters["rejected.mission"] == 0
            time.sleep(0.3)  # let an in-flight step finish
            n = len(m.plans)
            # nothing is planned while paused (the rover reaches its target and waits)
            assert not wait_until(lambda: len(m.plans) > n + 1, 1.0)
            pub = m.pair.b.declare_publisher(keys.bearing("robustloc", 1))
            pub.put(b"\xff\x00 not json")
            pub.put(Bearing(vehicle=7, time=0.0, azimuth=0.1, frame="world", sigma=0.1).to_bytes())
            pub.put(Bearing(vehicle=1, time=-100.0, azimuth=0.1, frame="world", sigma=0.1).to_bytes())
            pub.put(Bearing(vehicle=1, time=1e6, azimuth=0.1, frame="world", sigma=0.1).to_bytes())
            assert wait_until(lambda: svc.core.counters["rejected.bearing"] >= 4, 5)
            reasons = " | ".join(r.reason for r in svc.core.rejections)
            assert "undecodable" in reasons and "vehicle 7 published on vehicle 1's key" in reasons
            assert "out of order" in reasons and "ahead of" in reasons
            bad = query_json(m.pair.b, keys.service_queryable("robustloc", "mission"), {"command": "jump"})
            assert bad["ok"] is False
            resumed = query_json(m.pair.b, keys.service_queryable("robustloc", "mission"), {"command": "resume"})
            assert resumed["mission"]["state"] == "running"
            assert svc.wait(timeout=60)
            with Journal(tmp_path / "journal.db") as j:
                # the arming look and 12 steps: the rejected ones never reached the journal
                assert j.count("bearing") == 13
                assert [e.payload["state"] for e in j.events(("mission",))] == ["running", "paused", "running",
                                                                                 "completed"]
        m.stop_sims()
    finally:
        m.close()


def test_two_vehicles_share_one_graph(tmp_path):
    m = Mission(tmp_path, steps=10, vehicles=(1, 2))
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            assert svc.wait(timeout=60)
            state = svc.core.state()
        m.stop_sims()
    finally:
        m.close()
    assert state["mission"]["steps"] == {1: 10, 2: 10}
    assert state["estimate"]["bearings"] == 22   # each vehicle's arming look, 10 steps each
    assert {p.vehicle for p in m.plans} == {1, 2}
    for v in (1, 2):   # Plan.step: the vehicle's own step the move starts, 0 ... max_steps - 1
        assert [p.step for p in m.plans if p.vehicle == v] == list(range(10))
    final = m.estimates[-1]
    assert set(final.poses) == {1, 2}


def test_config_file_errors_are_one_clear_line(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    f = tmp_path / "bad.toml"
    f.write_text('[service]\ncandidates = "many"\n')
    with pytest.raises(ConfigError, match="candidates must be an integer"):
        load_config(f)
    f.write_text('[service]\ncandidates = 90\nfrobnicate = 1\n[zenoh]\nlisten = ["tcp/127.0.0.1:7447"]\n')
    with pytest.raises(ConfigError, match=r"unknown key \[service\]\.frobnicate.*--allow-unknown"):
        load_config(f)
    c = load_config(f, allow_unknown=True)
    assert c.candidates == 90 and c.zenoh_listen == ("tcp/127.0.0.1:7447",)
    assert any("frobnicate" in w for w in c.warnings)
    f.write_text("not toml [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(f)
    with pytest.raises(ConfigError, match="criterion"):
        ServiceConfig(criterion="best-one")
    with pytest.raises(ConfigError, match="journal directory"):
        Journal(tmp_path / "no" / "such" / "dir" / "j.db")


def test_serve_cli_sigterm_exits_zero_and_replay_prints(tmp_path):
    port = free_port()
    journal = tmp_path / "j.db"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "robustloc.cli", "serve", "--journal", str(journal),
                             "--zenoh-listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert "robustloc serve" in line
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "stopped cleanly" in out
    with Journal(journal) as j:
        # no vehicle was heard: autostart waited, so no mission transition was journaled
        assert j.count("config") == 1 and j.count("mission") == 0
    # bad config: one line, exit 1, nothing written
    bad = subprocess.run([sys.executable, "-m", "robustloc.cli", "serve", "--candidates", "-1", "--journal",
                          str(tmp_path / "never.db")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1
    assert len(bad.stderr.strip().splitlines()) == 1 and "candidates" in bad.stderr
    assert not (tmp_path / "never.db").exists()


def test_liveliness_tokens_announce_service_and_vehicle(tmp_path):
    m = Mission(tmp_path, steps=1)
    try:
        with Service(m.config, session=m.pair.a):
            m.start_sims()
            alive = lambda key: [str(r.ok.key_expr) for r in m.pair.b.liveliness().get(key, timeout=2.0) if r.ok]  # noqa: E731
            assert wait_until(lambda: alive(keys.liveliness_service("robustloc")), 5)
            assert wait_until(lambda: alive(keys.liveliness_vehicle("robustloc", 1)), 5)
            m.stop_sims()
            # the token goes with the vehicle
            assert wait_until(lambda: not alive(keys.liveliness_vehicle("robustloc", 1)), 5)
    finally:
        m.close()


_PINNED_PROBE = """
import ctypes, sys
from robustloc.service.daemon import pin_mmap_threshold
def rss_kb():
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:"))
pinned = pin_mmap_threshold() if sys.argv[1] == "pin" else None
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
before = peak = rss_kb()
for _ in range(8):
    p = libc.malloc(8 << 20)
    ctypes.memset(p, 1, 8 << 20)
    peak = max(peak, rss_kb())
    libc.free(p)
print(pinned, peak - before, rss_kb() - before)
"""


def test_pinned_mmap_threshold_gives_large_freed_blocks_back_to_the_os():
    """daemon.pin_mmap_threshold, in a fresh process (a long-lived heap may hand back
    blocks it already holds): 8 MB blocks (an O(K) numpy temporary of a large graph)
    allocated, touched and freed eight times leave the RSS where it was; unpinned, glibc
    raises its threshold after the first free and keeps the next one on the heap."""
    def probe(mode: str) -> list[str]:
        return subprocess.run([sys.executable, "-c", _PINNED_PROBE, mode], capture_output=True, text=True,
                              timeout=60, check=True).stdout.split()

    pinned, peak, kept = probe("pin")
    assert pinned == "True"                    # glibc (the Linux machines this runs on)
    assert int(peak) >= 6 << 10                # each block was resident while held
    assert int(kept) < 2 << 10                 # and went back to the OS when freed
    _none, _peak, kept_unpinned = probe("default")
    assert int(kept_unpinned) >= 6 << 10       # what the pin is for


def test_a_state_read_as_soon_as_the_queryables_are_declared_has_the_whole_state(tmp_path, monkeypatch):
    """A read that reaches a starting service between its queryables' declaration and the
    rest of its start (here: while it follows the other services' tokens) is answered from
    the snapshot taken before them, not an empty one."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"))
    watch, seen = Service._watch_other_services, []

    def read_then_watch(svc):   # the queryables are declared; the start is not done
        key = keys.service_queryable(config.prefix, "state")
        assert wait_until(lambda: seen.extend(r.ok.payload.to_bytes() for r in pair.b.get(key, timeout=2.0)
                                               if r.ok) or seen, 20), "no reply on the state"
        watch(svc)

    monkeypatch.setattr(Service, "_watch_other_services", read_then_watch)
    try:
        with Service(config, session=pair.a):
            state = json.loads(seen[0])
            assert sorted(state["vehicles"]) == ["1"] and state["mission"]["state"] == "idle", state
            assert state["config"] == config.runtime_dict(), state["config"]
    finally:
        pair.b.close()
        pair.a.close()


def test_a_write_that_comes_after_a_long_restore_and_before_the_worker_runs_is_answered(tmp_path, monkeypatch):
    """The worker's watchdog counts from the worker's start, not from the service's
    construction: a journal restore longer than WATCHDOG s leaves no gap in which the
    worker is taken for stalled and a write that reaches the service before the worker
    runs (here: while it follows the other services' tokens) is refused for it. The
    write waits in the requests' lane and is answered once the worker runs."""
    from robustloc.service.daemon import WATCHDOG
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"))
    restoring: list[float] = []

    def slow_restore(*_progress):   # the restore's first report: the journal takes this long to load
        if not restoring:
            restoring.append(time.monotonic())
            time.sleep(WATCHDOG + 0.5)

    watch, replies, problems = Service._watch_other_services, [], []

    def write_then_watch(svc):   # the queryables are declared; the worker does not run yet
        problems.extend(svc.worker_problems())
        reached = threading.Event()
        on_query = svc._on_query

        def noted(name, query):
            on_query(name, query)
            reached.set()

        svc._on_query = noted
        key = keys.service_queryable(config.prefix, "mission")

        def ask():   # until the queryable's declaration has reached b, a get has no route and ends empty
            deadline = time.monotonic() + 10.0
            while True:
                got = list(pair.b.get(key, payload=b'{"command": "status"}', timeout=10.0))
                if reached.is_set() or time.monotonic() > deadline:
                    replies.extend(got)
                    return
                time.sleep(0.05)

        asking = threading.Thread(target=ask, daemon=True)
        asking.start()
        assert reached.wait(15), "the write did not reach the service"
        write_then_watch.asking = asking
        watch(svc)

    try:
        with Service(config, session=pair.a):   # a journal to restore
            pass
        monkeypatch.setattr(Service, "_watch_other_services", write_then_watch)
        with Service(config, session=pair.a, restore_progress=slow_restore):
            write_then_watch.asking.join(30)
        assert restoring and problems == [], problems
        assert len(replies) == 1 and replies[0].ok is not None, \
            [r.err.payload.to_bytes() if r.err else r.ok for r in replies]
        reply = json.loads(replies[0].ok.payload.to_bytes())
        assert reply["ok"] and reply["mission"]["state"] == "idle", reply
    finally:
        pair.b.close()
        pair.a.close()


def test_state_says_the_longest_gap_between_the_workers_loops(tmp_path):
    """``service/state``'s ``worker_gap_max_s``: the longest s between two of the worker's
    loops since it started, over a real Zenoh pair. Idle, about its tick; with its tick held
    for ``held`` s (a long update, a stalled write), at least that."""
    from conftest import worker_held

    held = 2.5
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    state_key = keys.service_queryable("robustloc", "state")
    try:
        with Service(config, session=pair.a) as svc:
            assert wait_until(lambda: "worker_gap_max_s" in query_json(pair.b, state_key, timeout=2.0), 10)
            idle = query_json(pair.b, state_key)["worker_gap_max_s"]
            assert 0 <= idle < held, idle
            with worker_held(svc):
                time.sleep(held)   # the stall under test: the worker is held this long
            assert wait_until(lambda: query_json(pair.b, state_key)["worker_gap_max_s"] >= held, 10), \
                query_json(pair.b, state_key)["worker_gap_max_s"]
            assert svc.watchdog.gap_max >= held
    finally:
        pair.b.close()
        pair.a.close()


def test_the_longest_gap_counts_the_requests_answered_in_one_loop(tmp_path):
    """The worker counts as alive with each request it answers (its watchdog beats), but
    its tick, which gives the verdicts ``worker_gap_max_s`` bounds, waits for the loop's end:
    30 config changes of 0.1 s each, answered in one loop, make a gap of at least 0.1 s for
    each answered (before: each request reset the gap, 0.1 s, while no tick ran for 3 s).
    Real Zenoh; the requests put in process while the worker is held, so that one loop
    takes them all."""
    from conftest import RecordedQuery, worker_held

    n, each = 30, 0.1
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    replies: list = []
    answered: list = []
    try:
        with Service(config, session=pair.a) as svc:
            change = svc.core.change_config

            def slow_change(changes):   # the worker takes 0.1 s over each (a plan tried)
                time.sleep(each)
                answered.append(1)
                return change(changes)

            with worker_held(svc):   # the requests all queue, to be answered in one loop
                svc.core.change_config = slow_change
                for i in range(n):
                    svc.requests.put("config", RecordedQuery(replies, i), json.dumps({"candidates": 100 + i % 2}).encode())
            # every one answered (a loaded machine may expire the last ones, past 5 s: not answered by the worker)
            assert wait_until(lambda: len(replies) == n, 30), len(replies)
            assert wait_until(lambda: svc.watchdog.gap_max >= len(answered) * each, 10), \
                (svc.watchdog.gap_max, len(answered))
    finally:
        pair.b.close()
        pair.a.close()
    assert len(answered) >= n // 2, len(answered)   # the premise: most were the worker's, in one loop
