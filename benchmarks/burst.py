"""A burst of bearings on the vehicle's own Zenoh session, as one companion process (the
MAVLink bridge and a camera's bearing bridge) would send it after a link outage.

    python benchmarks/burst.py [--bearings 30000] [--steps 40] [--rounds 2]

The service runs in this process (its own Zenoh session on a free loopback port, a real
SQLite journal in a temp folder); the SITL rover (paper-2016, realtime) runs in a second
process, its own session over ``tcp/127.0.0.1``, as a rover's companion process would (two
sessions in one process share Zenoh's runtime threads, and a burst then stalls both). The mission runs until the rover has made ``--steps`` steps, is paused (the step under way
ends first, the rover's arrival bearing with it), and then ``--bearings`` bearings of the source from where it stands (the scenario's bounded-uniform
noise) are put by a BLOCK publisher on the *rover's* session: its MAVLink frames, the
heartbeat among them, share that link with the burst. ``--heartbeat-timeout`` 1.5 s.

Runs ``--rounds`` alternating pairs, each against a fresh service and rover: ``shallow``
(an input queue of 4 096 inputs, as it used to be: the burst overfills it and Zenoh pushes
back on the rover's session) and ``deep`` (the service's queue, ``MAX_QUEUE`` inputs and
``MAX_QUEUE_BYTES``: the burst waits in it); both take ``DRAIN_BATCH`` inputs an update.
Per run: bearings drained per second
(from the first put to the last accepted), the longest gap between two vehicle
heartbeats as they reached the service, whether the vehicle was declared lost (the
liveness rule of the service: silence not counted while it is behind, at most
``backlog_grace``) and whether it would have been with ``backlog_grace`` 0 (silence from
the last heartbeat heard: the rule before), samples the service dropped, bearings it refused
(its bearing refusals during the burst, each with a counted reason: not a loss), bearings lost
in transit (published − journaled − refused: Zenoh closes a link whose BLOCK put waited 5 s), samples
that waited for room (``pushed_back``), estimator updates and the longest. Last, one JSON
line: ``{"shallow_drain_median", "deep_drain_median", "drain_ratio", "shallow_...",
"deep_...": heartbeat_gap_max_s, heartbeat_lost, lost_without_grace, dropped,
refused, lost_in_transit, pushed_back, updates, update_ms_max}`` of each mode's run with the
(lower) median drain rate, and the medians.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from ingest import alternating, free_port

from robustloc.bridges import keys
from robustloc.bridges.messages import Bearing
from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import MAX_QUEUE, MAX_QUEUE_BYTES, Service
from robustloc.service.worker import InputQueue
from robustloc.service.journal import Journal
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle

HEARTBEAT_TIMEOUT = 1.5   # s


def wait(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return bool(predicate())


def rover_process(endpoint: str, seed: int) -> None:
    """The rover and its camera's bearings on one session, in their own process: the SITL
    drives; on ``burst N T AZ`` from stdin, N bearings at time T around azimuth AZ go out
    through a BLOCK publisher on the same session; prints ``done``; ends when stdin closes."""
    b = open_session(ZenohSettings(connect=(endpoint,)))
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=seed, lockstep=False), session=b)
    with sitl:
        pub = b.declare_publisher(keys.bearing("robustloc", 1), congestion_control=zenoh.CongestionControl.BLOCK)
        print("ready", flush=True)
        for line in sys.stdin:
            _word, n, t, az = line.split()
            noise = np.random.default_rng(seed).uniform(-0.17, 0.17, int(n))
            payloads = [Bearing(vehicle=1, time=float(t), azimuth=float(az) + float(e), frame="world", sigma=0.1,
                                sensor="burst", seq=1 + i).to_bytes() for i, e in enumerate(noise)]
            for p in payloads:
                pub.put(p)
            print("done", flush=True)
        pub.undeclare()
    b.close()


#: the input queue's depth before it was made deep (inputs)
SHALLOW_QUEUE = 4096


def run_once(n: int, steps: int, queue_items: int, seed: int) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tmp = Path(tempfile.mkdtemp(prefix="robustloc-burst-"))
    a = open_session(ZenohSettings(listen=(endpoint,)))
    config = ServiceConfig(vehicles=(1,), max_steps=10 * steps + 400, candidates=36, journal=str(tmp / "j.db"),
                           heartbeat_timeout=HEARTBEAT_TIMEOUT)
    rover = subprocess.Popen([sys.executable, __file__, "--rover-process", endpoint, "--seed", str(seed)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        if rover.stdout.readline().strip() != "ready":
            raise SystemExit("the rover process did not start")
        svc = Service(config, session=a)
        svc.inputs.queue = InputQueue(queue_items, MAX_QUEUE_BYTES)
        with svc:
            core = svc.core
            if not wait(lambda: core.vehicles[1].steps >= steps, 60 + 2 * steps):
                raise SystemExit(f"the mission made {core.vehicles[1].steps} of {steps} steps")
            for _reply in a.get(keys.service_queryable("robustloc", "mission"),
                                payload=json.dumps({"command": "pause"})):
                pass
            vs = core.vehicles[1]
            # a step under way goes on to its end, the rover's bearing on arrival: the burst is stamped
            # after it (older than it by more than reorder_window, the rest would be refused out of order)
            if not wait(lambda: vs.phase == "idle", 30):
                raise SystemExit(f"the paused mission's step did not end (phase {vs.phase})")
            c = core.counters
            accepted0, updates0, refused0 = c["bearing.accepted"], c["updates"], c["rejected.bearing"]
            src = PRESETS["paper-2016"].source
            az = math.atan2(src[1] - vs.belief[1], src[0] - vs.belief[0])
            update_ms: list[float] = []
            flush = core.flush

            def timed_flush(now):
                staged = bool(core._staged)
                t = time.perf_counter()
                flush(now)
                if staged:
                    update_ms.append(1e3 * (time.perf_counter() - t))

            core.flush = timed_flush
            gaps, done = [0.0], threading.Event()

            def watch():   # the heartbeats as they reached the service (its link's callback)
                prev = svc._heard.get(1)
                while not done.is_set():
                    h = svc._heard.get(1)
                    if h != prev:
                        gaps.append(h - prev)
                        prev = h
                    done.wait(0.002)

            watcher = threading.Thread(target=watch, daemon=True)
            watcher.start()
            lost0 = c["vehicle.heartbeat_lost"]
            t0 = time.monotonic()
            rover.stdin.write(f"burst {n} {vs.telemetry_time!r} {az!r}\n")
            rover.stdin.flush()
            # until all are accepted, or no progress for 10 s (lost in transit)
            last, still, t_last = -1, time.monotonic(), time.monotonic()
            while c["bearing.accepted"] - accepted0 < n:
                got = c["bearing.accepted"]
                if got != last:
                    last, still, t_last = got, time.monotonic(), time.monotonic()
                elif time.monotonic() - still > 10.0:
                    break
                time.sleep(0.005)
            else:
                t_last = time.monotonic()
            drained = c["bearing.accepted"] - accepted0
            time.sleep(2.0 * HEARTBEAT_TIMEOUT)   # a verdict after the burst would show here
            done.set()
            watcher.join(2)
            out = {"drain_per_s": round(drained / (t_last - t0)), "drained": drained,
                   "heartbeat_gap_max_s": round(max(gaps), 2),
                   "heartbeat_lost": c["vehicle.heartbeat_lost"] - lost0,
                   "lost_without_grace": max(gaps) > HEARTBEAT_TIMEOUT,
                   "dropped": svc.dropped, "refused": c["rejected.bearing"] - refused0,
                   "pushed_back": svc.pushed_back, "updates": c["updates"] - updates0,
                   "update_ms_max": round(max(update_ms or [0.0]))}
    finally:
        rover.stdin.close()
        rover.wait(60)
        a.close()
    with Journal(tmp / "j.db") as j:
        journaled = sum(1 for ev in j.events() if ev.kind == "bearing" and ev.payload.get("sensor") == "burst")
    out["lost_in_transit"] = n - journaled - out["refused"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bearings", type=int, default=30_000)
    ap.add_argument("--steps", type=int, default=40, help="steps the rover makes before the burst (default 40)")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds of both modes (default 2)")
    ap.add_argument("--rover-process", metavar="ENDPOINT", help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.rover_process:
        rover_process(args.rover_process, args.seed)
        return
    if args.bearings < 1 or args.steps < 1 or args.rounds < 1:
        ap.error("--bearings, --steps and --rounds must be at least 1")
    runs = alternating(args.rounds, {"shallow": lambda r: run_once(args.bearings, args.steps, SHALLOW_QUEUE, 3 + r),
                                     "deep": lambda r: run_once(args.bearings, args.steps, MAX_QUEUE, 3 + r)})
    print(f"machine: {platform.machine()} python {platform.python_version()}; {args.bearings} bearings on the "
          f"rover's session after {args.steps} steps; {args.rounds} alternating round(s)")
    for mode, rs in runs.items():
        for r in rs:
            print(f"  {mode:8s} {r['drain_per_s']:6d} bearings/s; heartbeat held {r['heartbeat_gap_max_s']} s, "
                  f"lost {r['heartbeat_lost']} (without the grace: {r['lost_without_grace']}); dropped {r['dropped']}, "
                  f"refused {r['refused']}, lost in transit {r['lost_in_transit']}; pushed back {r['pushed_back']}; {r['updates']} updates, "
                  f"longest {r['update_ms_max']} ms")
    med = {m: sorted(rs, key=lambda r: r["drain_per_s"])[(len(rs) - 1) // 2] for m, rs in runs.items()}
    line = {"bearings": args.bearings, "steps": args.steps, "rounds": args.rounds,
            "drain_ratio": round(med["deep"]["drain_per_s"] / max(med["shallow"]["drain_per_s"], 1), 2),
            "shallow_drain_median": statistics.median(r["drain_per_s"] for r in runs["shallow"]),
            "deep_drain_median": statistics.median(r["drain_per_s"] for r in runs["deep"])}
    for mode, r in med.items():
        line.update({f"{mode}_{k}": v for k, v in r.items()})
    print(json.dumps(line))


if __name__ == "__main__":
    main()
