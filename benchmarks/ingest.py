"""Ingest rate: bearings published as fast as one publisher can, for ``--seconds``.

    python benchmarks/ingest.py [--seconds 20] [--vehicles 1] [--rate 0]

The service runs in this process (its own Zenoh session, listening on a free loopback
port, a real SQLite journal in a temp folder); a second process (its own session,
connected over ``tcp/127.0.0.1``, so the RSS measured is the service's alone) plays the
vehicles: heartbeat (GUIDED, armed), one
LOCAL_POSITION_NED at t = 1 s and 2 s, then valid bearings stamped in between as fast as one
publisher (congestion control BLOCK, so Zenoh applies back-pressure instead of
dropping) can put them. The mission is paused so the vehicles stay put: every bearing
lands on the current pose, a stationary goniometer streaming at full rate.

Reports accepted bearings per second (published, accepted and journaled counts must be
equal: zero loss of valid samples), RSS growth of the service's process over the run (and
of the journal's writer process, which is the service's too), and, last, one JSON line
``{"accepted_per_s", "published", "accepted", "journaled", "lost", "rss_growth_mb",
"writer_rss_growth_mb", "service_and_writer_rss_growth_mb", ...}``.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import platform
import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.messages import Bearing
from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.heap import trim_heap
from robustloc.service.journal import Journal

SIGMA = math.radians(10.0) / math.sqrt(3.0)


def alternating(rounds: int, modes: dict[str, Callable[[int], dict]]) -> dict[str, list[dict]]:
    """Each mode's ``run(round)`` once a round, in turn, so every mode sees the same
    machine: mode -> its runs' results, in order."""
    runs: dict[str, list[dict]] = {mode: [] for mode in modes}
    for r in range(rounds):
        for mode, run in modes.items():
            runs[mode].append(run(r))
    return runs


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def status_mb(field: str, pid: int | str = "self") -> float | None:
    """A size field of ``/proc/<pid>/status`` (``VmRSS``, ``VmHWM``), MB; None if absent."""
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(f"{field}:"):
                return int(line.split()[1]) / 1024.0
    return None


def rss_mb(pid: int | str = "self") -> float:
    rss = status_mb("VmRSS", pid)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 if rss is None else rss


def settled_rss_mb() -> float:
    """RSS once garbage is collected and glibc has returned its free pages (what the
    process keeps, as opposed to what the allocator still holds from the burst)."""
    gc.collect()
    trim_heap()
    return rss_mb()


@contextlib.contextmanager
def vehicle_links(b: zenoh.Session, vehicles, **link_options):
    """Each vehicle's MAVLink link (vehicle side) and bearing publisher on session ``b``, as
    dicts by vehicle, heartbeating (rover, ArduPilot, GUIDED, armed) every 0.5 s until the
    block ends; then the heartbeats stop and the links and publishers close."""
    links = {v: MavlinkLink(b, v, side="vehicle", source_system=v, source_component=1, **link_options)
             for v in vehicles}
    pubs = {v: b.declare_publisher(keys.bearing("robustloc", v), congestion_control=zenoh.CongestionControl.BLOCK,
                                   reliability=zenoh.Reliability.RELIABLE) for v in vehicles}
    stop = threading.Event()

    def heartbeats():
        while not stop.is_set():
            for link in links.values():
                link.send(link.mav.heartbeat_encode(10, 3, 1 | 128, 15, 4))
            stop.wait(0.5)

    hb = threading.Thread(target=heartbeats, daemon=True)
    hb.start()
    try:
        yield links, pubs
    finally:
        stop.set()
        hb.join(2)
        for link in links.values():
            link.close()
        for p in pubs.values():
            p.undeclare()


def vehicles_process(endpoint: str, vehicles: tuple[int, ...], seconds: float, rate: float) -> None:
    """The vehicles, in their own process (so the service's RSS is the service's alone):
    heartbeats, two positions, then, on "go" from stdin, bearings for ``seconds``; prints
    one JSON line (published count, this process's RSS growth) and keeps the heartbeat
    going until stdin closes."""
    b = open_session(ZenohSettings(connect=(endpoint,)))
    with vehicle_links(b, vehicles) as (links, pubs):
        for i, link in enumerate(links.values()):
            # standing still: positions at t = 1 s and t = 2 s; bearings are stamped in between
            # (1 s + 1 us per bearing), so each one already has its pose
            link.send(link.mav.local_position_ned_encode(1000, 0.1 * i, -0.5, 0, 0, 0, 0))
            link.send(link.mav.local_position_ned_encode(2000, 0.1 * i, -0.5, 0, 0, 0, 0))
        if sys.stdin.readline().strip() != "go":
            return
        rss0 = settled_rss_mb()
        published, seq = 0, 0
        t0 = time.perf_counter()
        end = t0 + seconds
        while time.perf_counter() < end:
            seq += 1
            if rate > 0:
                lag = t0 + seq / rate - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
            for v, pub in pubs.items():
                pub.put(Bearing(vehicle=v, time=1.0 + 1e-6 * seq, azimuth=1.0 + 1e-6 * seq, frame="world",
                                sigma=SIGMA, seq=seq).to_bytes())
                published += 1
        t_pub = time.perf_counter() - t0
        print(json.dumps({"published": published, "seconds": t_pub, "rss_growth_mb": rss_mb() - rss0}), flush=True)
        sys.stdin.read()   # until the service has drained and closes our stdin
    b.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--vehicles", type=int, default=1)
    ap.add_argument("--rate", type=float, default=0.0, help="bearings/s per vehicle; 0 = as fast as possible")
    ap.add_argument("--vehicles-process", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    vehicles = tuple(range(1, args.vehicles + 1))
    if args.vehicles_process:
        vehicles_process(args.vehicles_process, vehicles, args.seconds, args.rate)
        return
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tmp = Path(tempfile.mkdtemp(prefix="robustloc-ingest-"))
    journal = tmp / "journal.db"
    a = open_session(ZenohSettings(listen=(endpoint,)))
    config = ServiceConfig(vehicles=vehicles, journal=str(journal), autostart=False, max_steps=0)
    with Service(config, session=a) as svc:
        child = subprocess.Popen([sys.executable, __file__, "--vehicles-process", endpoint, "--seconds",
                                  str(args.seconds), "--vehicles", str(args.vehicles), "--rate", str(args.rate)],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not all(vs.registered for vs in svc.core.vehicles.values()):
                time.sleep(0.01)
            writer = svc.journal.writer_pid   # the journal's writer process is the service's too
            rss0, wrss0 = settled_rss_mb(), rss_mb(writer)
            t0 = time.perf_counter()
            child.stdin.write("go\n")
            child.stdin.flush()
            pub = json.loads(child.stdout.readline())
            published, t_pub = pub["published"], pub["seconds"]
            # drain: wait until the service has accepted everything or stops making progress
            last, still = -1, time.monotonic()
            while True:
                acc = svc.core.counters.get("bearing.accepted", 0)
                if acc >= published:
                    break
                if acc != last:
                    last, still = acc, time.monotonic()
                elif time.monotonic() - still > 5.0:
                    break
                time.sleep(0.02)
            t_all = time.perf_counter() - t0
            rss1, wrss1 = rss_mb(), rss_mb(writer)
            rss2 = settled_rss_mb()
            accepted = svc.core.counters.get("bearing.accepted", 0)
            rejected = sum(v for k, v in svc.core.counters.items() if k.startswith("rejected."))
            dropped = svc.dropped
            updates = svc.core.counters.get("updates", 0)
            reasons = sorted({r.reason for r in svc.core.rejections})[:5]
        finally:
            child.stdin.close()
            child.wait(timeout=30)
    a.close()
    with Journal(journal) as j:
        journaled = j.count("bearing")
    lost = published - journaled
    rate = accepted / t_all
    print(f"machine: {platform.machine()} python {platform.python_version()}; {len(vehicles)} vehicle(s), "
          f"{args.seconds:g} s of publishing")
    print(f"published {published} in {t_pub:.1f} s ({published / t_pub:.0f}/s); accepted {accepted} in {t_all:.1f} s "
          f"-> {rate:.0f} bearings/s; journaled {journaled}; rejected {rejected}; dropped {dropped}; "
          f"estimator updates {updates} ({accepted / max(updates, 1):.0f} bearings per update)")
    for r in reasons:
        print(f"  rejected: {r}")
    print(f"service RSS {rss0:.1f} MB -> {rss1:.1f} MB (+{rss1 - rss0:.1f} MB, "
          f"{1e6 * (rss1 - rss0) / max(accepted, 1):.0f} bytes per accepted bearing); retained after gc + "
          f"malloc_trim: +{rss2 - rss0:.1f} MB ({1e6 * (rss2 - rss0) / max(accepted, 1):.0f} bytes per bearing); "
          f"the vehicles' process: +{pub['rss_growth_mb']:.1f} MB")
    print(f"the journal's writer process: {wrss0:.1f} MB -> {wrss1:.1f} MB (+{wrss1 - wrss0:.1f} MB); "
          f"service and writer together: +{rss1 - rss0 + wrss1 - wrss0:.1f} MB")
    print(json.dumps({"accepted_per_s": round(rate, 1), "published": published, "accepted": accepted,
                      "journaled": journaled, "lost": lost, "dropped": dropped, "rejected": rejected,
                      "rss_growth_mb": round(rss1 - rss0, 2),
                      "rss_retained_mb": round(rss2 - rss0, 2),
                      "writer_rss_growth_mb": round(wrss1 - wrss0, 2),
                      "service_and_writer_rss_growth_mb": round(rss1 - rss0 + wrss1 - wrss0, 2),
                      "publisher_rss_growth_mb": round(pub["rss_growth_mb"], 2), "updates": updates,
                      "seconds": args.seconds, "rate": args.rate or "max"}))


if __name__ == "__main__":
    main()
