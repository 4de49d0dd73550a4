"""Bounded soak: several realtime SITL rovers taking bearings at full rate
(SIM_BRG_RATE 50 Hz each, plus one per arrival) while the service drives all of them over
real Zenoh. Memory (RSS) stays bounded, no valid bearing is dropped (each one the rovers
published is in the journal), latency publish -> durable in the journal p99 reported.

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

from conftest import open_zenoh_pair, wait_until
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

PAPER = load_scenario("paper-2016")
VEHICLES = (1, 2, 3)
RATE_HZ = 50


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
    published: dict[tuple[int, float, float], float] = {}
    lock = threading.Lock()

    def sink(reading):
        with lock:
            published[(reading.vehicle, reading.time, reading.azimuth)] = time.time()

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
        with Service(config, session=pair.a) as svc:
            for s in sims:
                s.start()
            t0 = time.monotonic()
            while time.monotonic() - t0 < duration:
                rss.append((time.monotonic() - t0, rss_mb()))
                assert svc.error is None
                time.sleep(1.0)   # sampling period of the memory probe
            for s in sims:
                s.stop()
            with lock:
                n_pub = len(published)
            wait_until(lambda: svc.core.counters["bearing.accepted"] >= n_pub, 10)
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
    lat = np.array([journaled[k] - published[k] for k in published]) * 1e3
    p50, p99 = np.percentile(lat, [50, 99])
    # memory: the second half of the run grows by less than 40 MB (the graph is fixed-lag)
    half = [m for t, m in rss if t >= duration / 2]
    growth = max(half) - min(half)
    steps = state["mission"]["steps"]
    print(f"\nsoak {duration:.0f} s, {len(VEHICLES)} vehicles: {len(published)} bearings "
          f"({len(published) / duration:.0f}/s), steps {steps}, latency p50 {p50:.1f} ms p99 {p99:.1f} ms, "
          f"RSS {rss[0][1]:.0f} -> {rss[-1][1]:.0f} MB (second-half growth {growth:.1f} MB)")
    assert len(published) >= 0.5 * len(VEHICLES) * RATE_HZ * duration
    assert all(n > 0 for n in steps.values())
    assert growth < 40.0, rss
    assert p99 < 1000.0
