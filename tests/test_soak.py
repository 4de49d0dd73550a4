"""Bounded soak: several realtime SITL rovers taking bearings at full rate
(SIM_BRG_RATE 50 Hz each, plus one per arrival) while the service drives all of them over
real Zenoh. Memory (RSS) stays bounded, no valid bearing is dropped (each one the rovers
published is in the journal), latency publish -> durable in the journal p99 bounded on the
process's CPU clock (:class:`CpuClock`) and reported on the wall clock too.

CI: ~30 s; ``--nightly`` / ROBUSTLOC_NIGHTLY=1: 10 minutes.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from conftest import open_zenoh_pair, wait_progressing
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

PAPER = load_scenario("paper-2016")
VEHICLES = (1, 2, 3)
RATE_HZ = 50
#: publish -> durable p99 bound, ms of the soak process's CPU time
LATENCY_CPU_MS = 1000.0


class CpuClock:
    """The soak process's CPU time (all its threads: the service and its rovers) against the
    wall clock, sampled every ``period`` s by a thread of its own, so that a wall time
    stamped elsewhere (the journal writer's) reads as the CPU time the process had had by
    then (:meth:`at`). On a shared machine the process is off the CPU for whole seconds
    (docs/testing.md): its wall latency then measures the machine. The CPU time between a
    bearing's publication and its durability is the work the process did meanwhile, which a
    service that falls behind its input (a growing queue, a step costlier than the bearings'
    period) lengthens on this clock as on the wall's.

    Its thread is also the run's ping: woken every ``period`` s, as a rover is for its next
    bearing, it ticks less often when the machine keeps the process off the CPU (and a rover
    skips the bearings it was late for): :meth:`ticked`."""

    def __init__(self, period: float) -> None:
        self.period = period
        self._samples: list[tuple[float, float]] = [(time.time(), time.process_time())]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cpu-clock", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self._samples.append((time.time(), time.process_time()))

    def __enter__(self) -> "CpuClock":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._samples.append((time.time(), time.process_time()))

    def at(self, wall: np.ndarray) -> np.ndarray:
        """The process's CPU time (s) at the Unix times ``wall``, linear between samples (a
        gap between two is a stretch off the CPU, over which the clock hardly moves)."""
        w, c = np.array(self._samples).T
        return np.interp(wall, w, c)

    def ticked(self, since: float, until: float) -> float:
        """The clock thread's ticks between the Unix times ``since`` and ``until`` over those
        its period allows there (a little under 1 on an idle machine: each tick is late by
        its own work)."""
        w = np.array([t for t, _ in self._samples])
        return float(np.count_nonzero((w > since) & (w <= until))) * self.period / (until - since)

    def share(self) -> float:
        """CPU s the process had per wall s, over the clock's life."""
        (w0, c0), (w1, c1) = self._samples[0], self._samples[-1]
        return (c1 - c0) / (w1 - w0)


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def test_soak_several_vehicles_full_rate(tmp_path, nightly):
    """The soak in a fresh interpreter: the RSS it bounds is the service's, not that of a
    pytest process that has already run every test before it (whose heap, several hundred
    MB by then, breathes by tens of MB as it is reused)."""
    duration = 600.0 if nightly else float(os.environ.get("SOAK_S", 30))
    code = (f"import sys, pathlib; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_soak; "
            f"test_soak.soak(pathlib.Path({str(tmp_path)!r}), {duration!r})")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=duration + 180)
    print(run.stdout)
    assert run.returncode == 0, (run.stdout[-2000:], run.stderr[-4000:])
    assert "soak " in run.stdout


def soak(tmp_path: Path, duration: float) -> None:
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=VEHICLES, max_steps=0, candidates=72, journal=str(tmp_path / "journal.db"))
    published: dict[tuple[int, float, float], tuple[float, float]] = {}   # (wall, process CPU) at publication
    lock = threading.Lock()

    def sink(reading):
        with lock:
            published[(reading.vehicle, reading.time, reading.azimuth)] = (time.time(), time.process_time())

    sims = []
    for i, v in enumerate(VEHICLES):
        sc = PAPER.with_(start=(0.3 * i, -0.2 * i))
        sim = SitlVehicle(sc, SitlConfig(vehicle=v, seed=20 + i, lockstep=False,
                                         params=(("SIM_BRG_RATE", RATE_HZ), ("CRUISE_SPEED", 10.0))),
                          session=pair.b)   # 1 ms legs: the rovers are mostly parked, streaming at 50 Hz
        sim.add_bearing_sink(sink)
        sims.append(sim)
    rss: list[tuple[float, float]] = []
    try:
        with CpuClock(1.0 / RATE_HZ) as clock, Service(config, session=pair.a) as svc:
            streamed = time.time()
            for s in sims:
                s.start()
            t0 = time.monotonic()
            while time.monotonic() - t0 < duration:
                rss.append((time.monotonic() - t0, rss_mb()))
                assert svc.error is None
                time.sleep(1.0)   # sampling period of the memory probe
            for s in sims:
                s.stop()
            ping = clock.ticked(streamed, time.time())
            with lock:
                n_pub = len(published)
            # the backlog a loaded machine left drains for as long as it shrinks
            wait_progressing(lambda: svc.core.counters["bearing.accepted"], n_pub, stall=10)
            state = svc.core.state()
            dropped = svc.dropped
    finally:
        for s in sims:
            try:
                s.stop()
            except Exception:  # noqa: BLE001 - already stopped
                pass
        pair.b.close()
        pair.a.close()
    with Journal(tmp_path / "journal.db") as j:
        rows = [(e.vehicle, e.payload["time"], e.payload["azimuth"], e.wall) for e in j.events(("bearing",))]
    journaled = {(v, t, a): w for v, t, a, w in rows}
    missing = set(published) - set(journaled)
    assert not missing, (f"{len(missing)} valid bearings not journaled", sorted(missing)[:5], state["counters"],
                         [r["reason"] for r in state.get("rejections", [])])
    assert len(rows) == len(journaled)   # none twice
    assert dropped == 0 and state["counters"].get("rejected.bearing", 0) == 0
    keys = list(published)
    pub_wall, pub_cpu = np.array([published[k] for k in keys]).T
    durable_wall = np.array([journaled[k] for k in keys])
    lat = (durable_wall - pub_wall) * 1e3
    lat_cpu = (clock.at(durable_wall) - pub_cpu) * 1e3
    p50, p99 = np.percentile(lat, [50, 99])
    c50, c99 = np.percentile(lat_cpu, [50, 99])
    # memory: the second half of the run grows by less than 40 MB (the graph is fixed-lag)
    half = [m for t, m in rss if t >= duration / 2]
    growth = max(half) - min(half)
    steps = state["mission"]["steps"]
    print(f"\nsoak {duration:.0f} s, {len(VEHICLES)} vehicles: {len(published)} bearings "
          f"({len(published) / duration:.0f}/s), steps {steps}, latency p50 {p50:.1f} ms p99 {p99:.1f} ms "
          f"(CPU clock p50 {c50:.1f} ms p99 {c99:.1f} ms; {clock.share():.2f} CPU s a wall s, ping "
          f"{ping:.2f} of its ticks, "
          f"load {os.getloadavg()[0]:.1f}), RSS {rss[0][1]:.0f} -> {rss[-1][1]:.0f} MB (second-half growth {growth:.1f} MB)")
    # the rovers streamed: half their stationary bearings, of those the machine let a thread
    # woken at their rate take (the ping's share of its ticks)
    assert len(published) >= 0.5 * len(VEHICLES) * RATE_HZ * duration * ping, ping
    assert all(n > 0 for n in steps.values())
    assert growth < 40.0, rss
    assert c99 < LATENCY_CPU_MS, (c99, p99)
