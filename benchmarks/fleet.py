"""A fleet through real Zenoh: 10 vehicles, 10 bearings/s each, against 1 vehicle, in one run.

    python benchmarks/fleet.py [--seconds 60] [--vehicles 10] [--rate 10]

Two phases, each a fresh :class:`~robustloc.service.daemon.Service` in this process (its
own Zenoh session listening on a free loopback port, a real SQLite journal and its
writer process; the real intake: advanced subscriber, queue, worker, journal, update,
plan): first one vehicle, then ``--vehicles``, for ``--seconds`` each. The vehicles run
in a second process (its own session, connected over ``tcp/127.0.0.1``): heartbeat at
2 Hz, and per vehicle every 1 / ``--rate`` s a LOCAL_POSITION_NED at the target it was
last sent (it arrives at once) and a bearing there (paper-2016 source, +-10 deg), so
every bearing completes a step and each vehicle is planned ``--rate`` times a second.
Bearings are put with congestion control BLOCK.

Measured per phase: ``lost`` (bearings published and not in the journal), the input
queue's depth sampled at 20 Hz (``backlog_max_s``: its maximum in seconds of input at
the phase's input rate), publish -> durable (``durable_p99_ms``: the journal row's write
time in the writer process minus the publish time, plus the write's own p99 until the
fsync returned, so an upper bound) and one plan's CPU time as the service times it
(``plan_cpu_ms`` on ``<prefix>/estimate``). Last line, one JSON object:
``{"lost", "backlog_max_s", "durable_p99_ms", "plan_per_vehicle_growth_10_vs_1", ...}``
(the headline keys are the fleet phase's; ``phases`` holds both).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ingest import free_port, vehicle_links

from robustloc.bridges import keys
from robustloc.bridges.messages import Bearing, Estimate
from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.graphs.models import azimuth, wrap_angle
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal

SOURCE = np.array([0.0, 1.0])
BOUND = math.radians(10.0)


def vehicles_process(endpoint: str, n: int, seconds: float, rate: float) -> None:
    """The vehicles (see the module docstring); on "go" from stdin, ``seconds`` of
    bearings; prints one JSON line {"published": [[vehicle, seq, wall], ...]}."""
    b = open_session(ZenohSettings(connect=(endpoint,)))
    vehicles = list(range(1, n + 1))
    pos = {v: [0.2 * (v - 1), -0.5] for v in vehicles}
    with vehicle_links(b, vehicles, recv_queue=False) as (links, pubs):
        for v, link in links.items():
            def on_msg(msg, v=v):
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    pos[v] = [float(msg.x), float(msg.y)]
            link.add_callback(on_msg)
        rng = np.random.default_rng(11)
        boot = time.monotonic() - 1.0
        for v, link in links.items():
            link.send(link.mav.local_position_ned_encode(1000, *pos[v], 0, 0, 0, 0))
        if sys.stdin.readline().strip() != "go":
            return
        published = []
        period = 1.0 / (rate * n)   # the vehicles take turns, evenly spread
        t0 = time.monotonic()
        k = 0
        while True:
            due = t0 + k * period
            if due - t0 >= seconds:
                break
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            v = vehicles[k % n]
            k += 1
            t_ms = int(1000 * (time.monotonic() - boot))
            x, y = pos[v]
            links[v].send(links[v].mav.local_position_ned_encode(t_ms, x, y, 0, 0, 0, 0))
            m = wrap_angle(azimuth(SOURCE, [x, y]) + rng.uniform(-BOUND, BOUND))
            payload = Bearing(vehicle=v, time=t_ms / 1000.0, azimuth=m, frame="world", sigma=BOUND / math.sqrt(3),
                              seq=k).to_bytes()
            published.append((v, k, time.time()))
            pubs[v].put(payload)
        print(json.dumps({"published": published}), flush=True)
        sys.stdin.read()   # until the service has drained and closes our stdin
    b.close()


def phase(n: int, seconds: float, rate: float) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tmp = Path(tempfile.mkdtemp(prefix="robustloc-fleet-"))
    journal = tmp / "journal.db"
    a = open_session(ZenohSettings(listen=(endpoint,)))
    config = ServiceConfig(vehicles=tuple(range(1, n + 1)), journal=str(journal), max_steps=0)
    plan_cpu, write_ms = [], []
    depth: list[int] = []
    with Service(config, session=a) as svc:
        est_sub = a.declare_subscriber(keys.estimate("robustloc"), lambda s: _timings(s, plan_cpu, write_ms))
        child = subprocess.Popen([sys.executable, __file__, "--vehicles-process", endpoint, "--seconds", str(seconds),
                                  "--vehicles", str(n), "--rate", str(rate)],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not all(vs.registered for vs in svc.core.vehicles.values()):
                time.sleep(0.01)
            plan_cpu.clear()
            write_ms.clear()
            child.stdin.write("go\n")
            child.stdin.flush()
            done = threading.Event()

            def probe():
                while not done.wait(0.05):
                    depth.append(svc.inputs.queue.qsize())

            th = threading.Thread(target=probe, daemon=True)
            th.start()
            published = json.loads(child.stdout.readline())["published"]
            last, still = -1, time.monotonic()
            while True:   # drain: until every bearing is accepted or nothing moves for 5 s
                acc = svc.core.counters.get("bearing.accepted", 0)
                if acc >= len(published):
                    break
                if acc != last:
                    last, still = acc, time.monotonic()
                elif time.monotonic() - still > 5.0:
                    break
                time.sleep(0.02)
            done.set()
            th.join()
            svc.journal.flush_deferred()
            dropped = svc.dropped
            steps = sum(vs.steps for vs in svc.core.vehicles.values())
        finally:
            child.stdin.close()
            child.wait(timeout=30)
            est_sub.undeclare()
    a.close()
    with Journal(journal) as j:
        rows = {(e.vehicle, e.payload["seq"]): e.wall for e in j.events(("bearing",))}
    lat = np.array([1e3 * (rows[(v, k)] - w) for v, k, w in published if (v, k) in rows])
    lost = sum(1 for v, k, _w in published if (v, k) not in rows)
    inputs_per_s = n * (2 * rate + 2)   # a position and a bearing per bearing, heartbeats at 2 Hz
    write_p99 = float(np.percentile(write_ms, 99)) if write_ms else math.nan
    return {"vehicles": n, "published": len(published), "journaled": len(rows), "lost": lost, "dropped": dropped,
            "steps": steps, "backlog_max_items": max(depth, default=0),
            "backlog_max_s": round(max(depth, default=0) / inputs_per_s, 3),
            "durable_p50_ms": round(float(np.percentile(lat, 50)) + float(np.median(write_ms or [math.nan])), 2),
            "durable_p99_ms": round(float(np.percentile(lat, 99)) + write_p99, 2),
            "write_p99_ms": round(write_p99, 2),
            "plan_cpu_p50_ms": round(float(np.median(plan_cpu)), 3) if plan_cpu else math.nan,
            "plans_timed": len(plan_cpu)}


def _timings(sample, plan_cpu: list, write_ms: list) -> None:
    t = Estimate.from_bytes(sample.payload.to_bytes()).timings
    if "plan_cpu_ms" in t:
        plan_cpu.append(t["plan_cpu_ms"])
    if "journal_ms" in t and math.isfinite(t["journal_ms"]):
        write_ms.append(t["journal_ms"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--vehicles", type=int, default=10)
    ap.add_argument("--rate", type=float, default=10.0, help="bearings/s per vehicle")
    ap.add_argument("--vehicles-process", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.vehicles_process:
        vehicles_process(args.vehicles_process, args.vehicles, args.seconds, args.rate)
        return
    load0 = os.getloadavg()
    one = phase(1, args.seconds, args.rate)
    many = phase(args.vehicles, args.seconds, args.rate)
    growth = many["plan_cpu_p50_ms"] / one["plan_cpu_p50_ms"]
    print(f"machine: {platform.machine()} python {platform.python_version()}; {args.seconds:g} s a phase, "
          f"{args.rate:g} bearings/s a vehicle; load average {load0[0]:.2f} -> {os.getloadavg()[0]:.2f}")
    cols = ("published", "lost", "dropped", "steps", "backlog_max_items", "backlog_max_s", "durable_p50_ms",
            "durable_p99_ms", "write_p99_ms", "plan_cpu_p50_ms")
    print(f"{'vehicles':<10}" + "".join(f"{c:>19}" for c in cols))
    for r in (one, many):
        print(f"{r['vehicles']:<10}" + "".join(f"{r[c]:>19}" for c in cols))
    print(f"plan CPU per vehicle at {args.vehicles} vehicles vs 1: x{growth:.2f}")
    print(json.dumps({"lost": many["lost"], "backlog_max_s": many["backlog_max_s"],
                      "durable_p99_ms": many["durable_p99_ms"],
                      "plan_per_vehicle_growth_10_vs_1": round(growth, 3),
                      "vehicles": args.vehicles, "rate_hz": args.rate, "seconds": args.seconds,
                      "load_avg": [round(x, 2) for x in os.getloadavg()], "phases": {"1": one, str(args.vehicles): many}}))


if __name__ == "__main__":
    main()
