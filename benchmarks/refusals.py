"""A hostile flood: refused bearings as fast as a publisher can put them, with one good
bearing in the middle.

    python benchmarks/refusals.py [--bad 10000] [--rounds 2]

The service runs in this process (its own Zenoh session on a free loopback port, a real
SQLite journal in a temp folder); a second process (its own session over
``tcp/127.0.0.1``) plays vehicle 1 (heartbeat, two positions, the mission paused so it
stays put) and, on "go", puts ``--bad`` bearings the service must refuse (a third
undecodable, a third of an unknown vehicle, a third of another vehicle on vehicle 1's
key), with one valid bearing after the first half, all with congestion control BLOCK
(nothing is dropped: the publisher waits for the service).

Runs ``--rounds`` alternating pairs, each against a fresh service: ``every`` (the
diagnostics interval 0: one message per refusal, as before coalescing) and
``coalesced`` (the service's default). Per run: refusals per second (counted / wall s
from the first put to the last refusal counted), CPU s of the service's worker thread
over the flood, the valid bearing's latency (its put to the estimate it produced,
published by the worker), diagnostics messages published and the refusals they say
were coalesced. Last, one JSON line of the best run (least worker CPU) of each mode:
``{"every_refusals_per_s", "coalesced_refusals_per_s", "every_worker_cpu_s",
"coalesced_worker_cpu_s", "every_good_latency_ms", "coalesced_good_latency_ms",
"every_diagnostics", "coalesced_diagnostics", "coalesced_suppressed", "refused_exact"
(every run counted every refusal), "rate_ratio", "worker_cpu_ratio"}``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from ingest import SIGMA, alternating, free_port, vehicle_links

from robustloc.bridges.messages import Bearing, Diagnostics
from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.service.config import ServiceConfig
from robustloc.service.core import DIAGNOSTICS_INTERVAL
from robustloc.service.daemon import Service


def bad_payload(i: int) -> bytes:
    """The i-th refused bearing: three kinds of refusal, in turn."""
    if i % 3 == 0:
        return b"{not json " + str(i).encode()
    vehicle = 77 if i % 3 == 1 else 2   # 77: no such vehicle; 2: a vehicle of the service on vehicle 1's key
    return Bearing(vehicle=vehicle, time=1.5, azimuth=0.5, frame="world", sigma=SIGMA, seq=i).to_bytes()


def flood_process(endpoint: str, bad: int) -> None:
    """Vehicle 1 and the flood, in their own process: on "go" from stdin, ``bad`` refused
    bearings with one good one after the first half; prints one JSON line (counts, the
    good bearing's put time on the monotonic clock) and waits for stdin to close."""
    b = open_session(ZenohSettings(connect=(endpoint,)))
    with vehicle_links(b, (1,)) as (links, pubs):
        link, pub = links[1], pubs[1]
        link.send(link.mav.local_position_ned_encode(1000, 0.0, -0.5, 0, 0, 0, 0))
        link.send(link.mav.local_position_ned_encode(2000, 0.0, -0.5, 0, 0, 0, 0))
        if sys.stdin.readline().strip() != "go":
            return
        good = Bearing(vehicle=1, time=1.5, azimuth=1.0, frame="world", sigma=SIGMA, seq=1).to_bytes()
        t0 = time.perf_counter()
        t_good = None
        for i in range(bad):
            if i == bad // 2:
                t_good = time.perf_counter()
                pub.put(good)
            pub.put(bad_payload(i))
        print(json.dumps({"bad": bad, "t0": t0, "t_good": t_good, "put_s": time.perf_counter() - t0}), flush=True)
        sys.stdin.read()
    b.close()


def run_once(bad: int, interval: float) -> dict:
    """One flood against a fresh service whose diagnostics coalesce over ``interval`` s
    (0: one message per refusal); the measurements of the module docstring."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tmp = Path(tempfile.mkdtemp(prefix="robustloc-refusals-"))
    a = open_session(ZenohSettings(listen=(endpoint,)))
    config = ServiceConfig(vehicles=(1, 2), journal=str(tmp / "journal.db"), autostart=False, max_steps=0)
    estimated = threading.Event()
    seen = {"estimate_at": None, "diagnostics": 0, "suppressed": 0}

    def listener(topic: str, payload: bytes) -> None:   # on the worker, as it publishes
        if topic == "estimate" and seen["estimate_at"] is None:
            seen["estimate_at"] = time.perf_counter()
            estimated.set()
        elif topic == "diagnostics":
            seen["diagnostics"] += 1
            seen["suppressed"] += sum(Diagnostics.from_bytes(payload).suppressed.values())

    with Service(config, session=a) as svc:
        svc.core.diagnostics_interval = interval
        svc.add_listener(listener)
        child = subprocess.Popen([sys.executable, __file__, "--flood-process", endpoint, "--bad", str(bad)],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not svc.core.vehicles[1].registered:
                time.sleep(0.01)
            if not svc.core.vehicles[1].registered:
                raise SystemExit("refusals.py: vehicle 1 never registered")
            worker = next(t for t in svc._threads if t.name == "service-worker")
            clock = time.pthread_getcpuclockid(worker.ident)
            cpu0 = time.clock_gettime(clock)
            child.stdin.write("go\n")
            child.stdin.flush()
            put = json.loads(child.stdout.readline())
            # until every refusal is counted (or no progress for 5 s)
            last, still, t_last = -1, time.monotonic(), None
            while True:
                n = svc.core.counters.get("rejected.bearing", 0)
                if n != last:
                    last, still, t_last = n, time.monotonic(), time.perf_counter()
                if n >= bad or time.monotonic() - still > 5.0:
                    break
                time.sleep(0.005)
            cpu = time.clock_gettime(clock) - cpu0
            estimated.wait(5.0)
            time.sleep(3 * max(interval, 0.1))   # the coalesced tail is published within one interval
            refused = svc.core.counters.get("rejected.bearing", 0)
            accepted = svc.core.counters.get("bearing.accepted", 0)
            published = seen["diagnostics"]
        finally:
            child.stdin.close()
            child.wait(timeout=30)
    a.close()
    wall = t_last - put["t0"]
    return {"refused": refused, "accepted": accepted, "refusals_per_s": round(refused / wall), "wall_s": round(wall, 3),
            "worker_cpu_s": round(cpu, 3), "worker_cpu_us_per_refusal": round(1e6 * cpu / max(refused, 1), 1),
            "good_latency_ms": None if seen["estimate_at"] is None else round(1e3 * (seen["estimate_at"] - put["t_good"]), 1),
            "diagnostics_published": published, "suppressed": seen["suppressed"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bad", type=int, default=10_000, help="refused bearings to put (default 10 000)")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds of both modes (default 2)")
    ap.add_argument("--flood-process", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.bad < 2:
        ap.error("--bad must be at least 2")
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    if args.flood_process:
        flood_process(args.flood_process, args.bad)
        return
    runs = alternating(args.rounds, {"every": lambda _r: run_once(args.bad, 0.0),
                                     "coalesced": lambda _r: run_once(args.bad, DIAGNOSTICS_INTERVAL)})
    print(f"machine: {platform.machine()} python {platform.python_version()}; {args.bad} refused bearings, "
          f"one good one in the middle; {args.rounds} alternating round(s)")
    for mode, rs in runs.items():
        for r in rs:
            print(f"  {mode:9s} {r['refusals_per_s']:6d} refusals/s, worker CPU {r['worker_cpu_s']:.2f} s, "
                  f"good bearing {r['good_latency_ms']} ms, {r['diagnostics_published']} diagnostics messages "
                  f"({r['suppressed']} refusals coalesced)")
    best = {m: min(rs, key=lambda r: r["worker_cpu_s"]) for m, rs in runs.items()}
    ev, co = best["every"], best["coalesced"]
    print(json.dumps({"bad": args.bad, "rounds": args.rounds,
                      "every_refusals_per_s": ev["refusals_per_s"], "coalesced_refusals_per_s": co["refusals_per_s"],
                      "every_worker_cpu_s": ev["worker_cpu_s"], "coalesced_worker_cpu_s": co["worker_cpu_s"],
                      "every_good_latency_ms": ev["good_latency_ms"], "coalesced_good_latency_ms": co["good_latency_ms"],
                      "every_diagnostics": ev["diagnostics_published"], "coalesced_diagnostics": co["diagnostics_published"],
                      "coalesced_suppressed": co["suppressed"],
                      "refused_exact": all(r["refused"] == args.bad for rs in runs.values() for r in rs),
                      "rate_ratio": round(co["refusals_per_s"] / ev["refusals_per_s"], 1),
                      "worker_cpu_ratio": round(ev["worker_cpu_s"] / co["worker_cpu_s"], 1)}))


if __name__ == "__main__":
    main()
