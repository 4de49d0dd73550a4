"""SIGKILL the service at random steps of a lockstep mission and restart it on the same
journal.

The service is a real ``robustloc serve`` subprocess connected over Zenoh/TCP to the test
process, which runs the seeded lockstep SITL. Kill points (seeded): just *before* the
rover publishes a bearing (the bearing is published while the service is dead: it must
come back from the SITL's advanced-publisher cache), just *after* a bearing is seen on
Zenoh (the service is decoding / journaling it), just after a plan is published (the
service has committed and is commanding), and after a random delay. After the mission:
the journal holds every bearing the rover took, once, in the same order as an
uninterrupted run with the same seed, the rover drove the same truth trajectory, and the
final estimate matches the uninterrupted run's to 1e-9.
"""

from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from conftest import free_port, journal_mission_state, wait_until, zenoh_config
from robustloc.bridges import keys
from robustloc.service.config import ServiceConfig
from robustloc.service.recovery import replay_events
from robustloc.service.journal import Journal
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

import zenoh

PAPER = load_scenario("paper-2016")
STEPS = 14
SEED = 11


def journaled_restarts(journal) -> int:
    """Restart events in a journal file, read-only beside the service writing it."""
    try:
        with sqlite3.connect(f"file:{journal}?mode=ro", uri=True, timeout=1.0) as db:
            rows = db.execute("SELECT payload FROM events WHERE kind='config'").fetchall()
    except sqlite3.Error:
        return 0
    return sum(1 for (p,) in rows if json.loads(p).get("reason") == "restart")


class Run:
    """A seeded lockstep SITL in this process, the service as a subprocess."""

    def __init__(self, tmp: Path, name: str) -> None:
        tmp.mkdir(parents=True, exist_ok=True)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = zenoh.open(zenoh_config(listen=(self.endpoint,)))
        self.journal = tmp / f"{name}.db"
        self.cfg = tmp / f"{name}.toml"
        self.cfg.write_text(
            f'[service]\njournal = "{self.journal}"\nmax_steps = {STEPS}\ncandidates = 72\n'
            f'arrival_timeout = 30.0\nbearing_timeout = 30.0\n'
            f'[zenoh]\nconnect = ["{self.endpoint}"]\n')
        self.truth: list[dict] = []
        self.bearings_published: list[tuple[float, float]] = []
        self.proc: subprocess.Popen | None = None
        self.kills = 0
        self.starts = 0
        #: kills of a restarted service before it had journaled its restart (still starting up)
        self.early = 0
        self.sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=SEED, lockstep=True), session=self.session)
        self.sitl.add_truth_sink(lambda p: self.truth.append(json.loads(p)))
        self.sitl.add_bearing_sink(lambda r: self.bearings_published.append((r.time, r.azimuth)))
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")

    def start_service(self) -> None:
        self.starts += 1
        self.proc = subprocess.Popen([sys.executable, "-m", "robustloc.cli", "serve", "--config", str(self.cfg)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=self.env)

    def kill(self) -> None:
        proc = self.proc
        if proc is not None and proc.poll() is None:
            if journaled_restarts(self.journal) < self.starts - 1:
                self.early += 1
            proc.send_signal(signal.SIGKILL)
            self.kills += 1

    def wait_completed(self, timeout: float) -> bool:
        return bool(wait_until(lambda: journal_mission_state(self.journal) == "completed", timeout, interval=0.05))

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.communicate()
        self.sitl.stop()
        self.session.close()

    def result(self):
        with Journal(self.journal) as j:
            events = list(j.events())
        bearings = [(e.payload["time"], e.payload["azimuth"], e.payload["completes_step"])
                    for e in events if e.kind == "bearing"]
        _est, snaps = replay_events(events, ServiceConfig(journal=str(self.journal)))
        return events, bearings, snaps[-1]


def test_sigkill_at_random_steps_resumes_and_matches_uninterrupted_run(tmp_path):
    # the uninterrupted run
    ref = Run(tmp_path / "ref", "ref")
    try:
        ref.sitl.start()
        ref.start_service()
        assert ref.wait_completed(90), "reference mission did not complete"
    finally:
        ref.stop()
    _ref_events, ref_bearings, ref_final = ref.result()
    assert len(ref_bearings) == STEPS + 1 and sum(b[2] for b in ref_bearings) == STEPS   # + the arming look

    # the crashed run: the same seed, SIGKILL at >= 5 seeded points
    rng = random.Random(2024)
    steps = sorted(rng.sample(range(2, STEPS - 1), 6))
    modes = ["before-bearing", "after-bearing", "after-plan", "before-bearing", "delay", "after-bearing"]
    plan = dict(zip(steps, modes))
    run = Run(tmp_path / "kill", "kill")
    lock = threading.Lock()
    fired: list[tuple[int, str]] = []
    restart = threading.Event()

    def fire(step: int, mode: str) -> None:
        with lock:
            if mode == "after-plan":
                # the first plan seen at or after its step (a plan recomputed by a restart may
                # be journaled before this process's subscriber sees the new service)
                step = min((s for s, m in plan.items() if m == mode and s <= step), default=-1)
            if plan.get(step) != mode:
                return
            del plan[step]
        if mode == "delay":
            time.sleep(rng.uniform(0.0, 0.05))
        run.kill()
        fired.append((step, mode))
        restart.set()

    # kill points count the rover's arrivals: its bearing 0 is the arming look
    def on_bearing_sink(reading) -> None:   # SITL thread, before the bearing is put on Zenoh
        k = len(run.bearings_published) - 1  # this reading is not appended yet (sink order)
        fire(k, "before-bearing")
        fire(k, "delay")

    run.sitl.rover.bearing_sinks.insert(0, on_bearing_sink)
    subs = [
        run.session.declare_subscriber(keys.bearing("robustloc", 1),
                                       lambda s: fire(len(run.bearings_published) - 2, "after-bearing")),
        run.session.declare_subscriber(keys.plan("robustloc"),
                                       lambda s: fire(json.loads(s.payload.to_bytes())["step"], "after-plan")),
    ]
    try:
        run.sitl.start()
        run.start_service()
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            if run.wait_completed(0.2):
                break
            if restart.is_set():
                restart.clear()
                run.proc.wait(timeout=10)
                assert run.proc.returncode == -signal.SIGKILL
                run.start_service()   # same journal
        else:
            raise AssertionError(f"killed mission did not complete; kills {fired}, pending {plan}")
        for s in subs:
            s.undeclare()
    finally:
        run.stop()
    events, bearings, final = run.result()
    assert run.kills >= 5, fired
    assert {m for _s, m in fired} >= {"before-bearing", "after-bearing", "after-plan"}, fired
    # every bearing the rover took is in the journal once, none lost, none duplicated
    assert [(t, a) for t, a, _c in bearings] == run.bearings_published
    assert bearings == ref_bearings
    # the rover drove the same path (no extra leg, no extra bearing)
    strip = lambda rs: [(r["event"], r["x"], r["y"], r["time"]) for r in rs]  # noqa: E731
    assert strip(run.truth) == strip(ref.truth)
    # the same estimate to 1e-9
    assert final.bearings == ref_final.bearings == STEPS + 1   # + the arming look
    np.testing.assert_allclose(final.source, ref_final.source, rtol=0, atol=1e-9)
    np.testing.assert_allclose(final.source_cov, ref_final.source_cov, rtol=0, atol=1e-9)
    # each restart that got as far as its journal wrote one restart event, and none other
    # did: a kill that lands while a restarted service is still starting up (possible
    # under load: the rover may arrive meanwhile) leaves none, and changes nothing else
    restarts = sum(1 for e in events if e.kind == "config" and e.payload.get("reason") == "restart")
    assert run.kills - run.early <= restarts <= run.kills, (restarts, run.kills, run.early)
    print(f"\nkills: {fired}; {len(events)} journal events; final source {final.source}")
