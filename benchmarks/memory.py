"""Memory of a long mission: the service's RSS (and its journal writer's) from step 10 000 to 100 000.

    python benchmarks/memory.py [--steps 100000] [--from 10000] [--every 10000] [--tracemalloc]
    python benchmarks/memory.py --inbox [--frames 234000] [--inbox-bytes N]

A :class:`~robustloc.service.core.ServiceCore` on a real SQLite journal (its writer
process included) drives one rover at full speed, in process, as ``step.py`` does
(heartbeat, LOCAL_POSITION_NED at the target, one bearing there, update, posterior-d
plan, target), with glibc's mmap threshold pinned as ``robustloc serve`` pins it. At
every ``--every`` steps it samples the VmRSS of this process and of the journal's writer
process, and the journal file's size. ``--tracemalloc`` also snapshots Python's
allocations at ``--from`` and at the end and prints the 12 sites that grew most (slower:
use it with fewer steps).

Prints a table and, last, one JSON line ``{"rss_growth_mb_10k_to_100k", "service_rss_growth_mb",
"writer_rss_growth_mb", "bytes_per_step", "journal_growth_mb", "last_trim_ms", ...}``; the growth is from
step ``--from`` to the last step (10 000 -> 100 000 by default; the key keeps its name
for shorter runs, with ``from_step`` / ``to_step`` beside it).

``--inbox``: a MAVLink link's inbox while its thread is stalled (the service's worker stuck:
its link's thread waits for room in the worker's queue). Two real Zenoh sessions on loopback
TCP, the service's kind of link (``inbox_bytes`` the service's INBOX_BYTES, or
``--inbox-bytes``; 0: unbounded, as before the bound), its thread held by a consumer, and a
vehicle sending ``--frames`` frames as fast as it can (an hour of a SITL's 65 frames/s by
default: LOCAL_POSITION_NED, a HEARTBEAT every 65th). Prints the RSS and the inbox as its
bound counts it every tenth of the frames, and one JSON line ``{"rss_growth_mb",
"queued_bytes_max", "queued", "refused", "missed", "heartbeats_sent", "heartbeats_decoded", ...}``.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ingest import rss_mb  # (benchmarks/: one home for reading VmRSS)
from step import Rover  # (the same in-process rover as step.py)

from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import INBOX_BYTES, pin_mmap_threshold
from robustloc.service.journal import Journal


def sample(rover: Rover, journal: Journal, path: Path) -> dict[str, float]:
    gc.collect()
    size = sum(p.stat().st_size for p in path.parent.glob(path.name + "*"))
    return {"service": rss_mb(), "writer": rss_mb(journal.writer_pid), "journal": size / 2**20}


def inbox(frames: int, inbox_bytes: int) -> None:
    """A stalled link's inbox under ``frames`` of a vehicle's traffic (see the module docstring)."""
    import threading

    from ingest import free_port

    from robustloc.bridges.mavlink_link import MavlinkLink
    from robustloc.bridges.zenoh_session import ZenohSettings, open_session

    pin_mmap_threshold()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = open_session(ZenohSettings(listen=(endpoint,)))
    b = open_session(ZenohSettings(connect=(endpoint,)))
    go, held = threading.Event(), threading.Event()
    beats_kept = 0

    def stall(msg) -> None:   # holds the link's thread on its first message, as a full worker queue does
        nonlocal beats_kept
        beats_kept += msg.get_type() == "HEARTBEAT"
        if not go.is_set():
            held.set()
            go.wait()

    try:
        gcs = MavlinkLink(a, 1, side="gcs", source_system=245, source_component=190, recv_queue=False,
                          inbox_size=0, inbox_bytes=inbox_bytes)
        gcs.add_callback(stall)
        vehicle = MavlinkLink(b, 1, side="vehicle", source_system=1, source_component=1)
        if not vehicle.wait_for_peer(10.0):
            raise SystemExit("the links did not match")
        vehicle.send(vehicle.mav.heartbeat_encode(10, 3, 1, 0, 4))
        if not held.wait(10.0):
            raise SystemExit("the link's thread took no frame")
        gc.collect()
        rss0, t0, beats, rows = rss_mb(), time.perf_counter(), 1, []
        for k in range(1, frames + 1):
            if k % 65 == 0:
                vehicle.send(vehicle.mav.heartbeat_encode(10, 3, 1, 0, 4))
                beats += 1
            else:
                vehicle.send(vehicle.mav.local_position_ned_encode(k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            if k % max(frames // 10, 1) == 0 or k == frames:
                time.sleep(0.5)   # what Zenoh still delivers reaches the inbox
                gc.collect()
                rows.append({"frames": k, "rss_mb": rss_mb() - rss0, **gcs.backlog, **gcs.stats})
                r = rows[-1]
                print(f"{k:>7} frames {time.perf_counter() - t0:6.1f} s: RSS {r['rss_mb']:+7.1f} MB  inbox "
                      f"{r['queued']:>7} frames {r['queued_bytes'] / 2**20:6.2f} MiB  refused {r['inbox_full']:>7}",
                      flush=True)
        last = rows[-1]
        go.set()
        deadline = time.monotonic() + 120
        while gcs.backlog["queued"] and time.monotonic() < deadline:
            time.sleep(0.1)
        print(json.dumps({"frames": frames, "inbox_bytes": inbox_bytes, "rss_growth_mb": round(last["rss_mb"], 1),
                          "queued": last["queued"], "queued_bytes_max": last["queued_bytes_max"],
                          "refused": last["inbox_full"], "missed": last["missed"],
                          "heartbeats_sent": beats, "heartbeats_decoded": beats_kept,
                          "load_avg": [round(x, 2) for x in os.getloadavg()]}))
        vehicle.close()
        gcs.close()
    finally:
        b.close()
        a.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inbox", action="store_true", help="a stalled MAVLink link's inbox, not a mission")
    ap.add_argument("--frames", type=int, default=65 * 3600, help="--inbox: frames the vehicle sends")
    ap.add_argument("--inbox-bytes", type=int, default=INBOX_BYTES, help="--inbox: the bound (0: none)")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--from", dest="start", type=int, default=10_000, help="the step the growth is measured from")
    ap.add_argument("--every", type=int, default=10_000)
    ap.add_argument("--criterion", default="posterior-d")
    ap.add_argument("--tracemalloc", action="store_true", help="print the allocation sites that grew most")
    args = ap.parse_args()
    if args.inbox and args.frames < 1:
        ap.error(f"--frames must be at least 1, got {args.frames}")
    if args.inbox and args.inbox_bytes < 0:
        ap.error(f"--inbox-bytes must be 0 (no bound) or more, got {args.inbox_bytes}")
    if not args.inbox and (args.steps < 1 or args.every < 1):
        ap.error("--steps and --every must be at least 1")
    if not args.inbox and not 1 <= args.start <= args.steps:
        ap.error(f"--from must be a step of the run, 1..{args.steps}, got {args.start}")
    if args.inbox:
        inbox(args.frames, args.inbox_bytes)
        return
    pin_mmap_threshold()
    rows = []
    with tempfile.TemporaryDirectory(prefix="robustloc-memory-") as tmp:
        path = Path(tmp) / "journal.db"
        with Journal(path) as journal:
            rover = Rover(journal, args.criterion, ServiceConfig().lag)
            t0 = time.perf_counter()
            snap0 = None
            for k in range(1, args.steps + 1):
                rover.step()
                if k == args.start and args.tracemalloc:
                    tracemalloc.start(4)
                    snap0 = tracemalloc.take_snapshot()
                if k == args.start or k % args.every == 0 or k == args.steps:
                    rows.append({"step": k, "wall_s": time.perf_counter() - t0, **sample(rover, journal, path)})
                    r = rows[-1]
                    print(f"step {k:>7}: {r['wall_s']:7.1f} s  service {r['service']:7.1f} MB  writer "
                          f"{r['writer']:6.1f} MB  journal {r['journal']:7.1f} MB", flush=True)
            bearings = len(rover.core.est.bearings)
            trim_ms = rover.core.timings.get("trim_ms", math.nan)
            targets = rover.core.counters.get("command.target", 0)
            if snap0 is not None:
                top = tracemalloc.take_snapshot().compare_to(snap0, "traceback")[:12]
                print("allocation sites that grew most (tracemalloc):")
                for stat in top:
                    frame = stat.traceback[-1]
                    print(f"  {stat.size_diff / 2**20:+8.3f} MB {stat.count_diff:+8d} blocks  "
                          f"{os.path.relpath(frame.filename)}:{frame.lineno}")
                tracemalloc.stop()
    a = next(r for r in rows if r["step"] == args.start)
    b = rows[-1]
    growth = (b["service"] - a["service"]) + (b["writer"] - a["writer"])
    steps = b["step"] - a["step"]
    print(f"machine: {platform.machine()} python {platform.python_version()}; {args.criterion}; "
          f"{args.steps} steps, {bearings} bearings, {targets} targets, {b['wall_s']:.0f} s")
    print(f"RSS growth, steps {a['step']} -> {b['step']}: service {b['service'] - a['service']:+.2f} MB, "
          f"writer {b['writer'] - a['writer']:+.2f} MB, together {growth:+.2f} MB "
          f"({growth * 2**20 / max(steps, 1):.1f} B a step); journal file {b['journal'] - a['journal']:+.1f} MB")
    print(json.dumps({"rss_growth_mb_10k_to_100k": round(growth, 2),
                      "service_rss_growth_mb": round(b["service"] - a["service"], 2),
                      "writer_rss_growth_mb": round(b["writer"] - a["writer"], 2),
                      "bytes_per_step": round(growth * 2**20 / max(steps, 1), 1),
                      "journal_growth_mb": round(b["journal"] - a["journal"], 2),
                      "from_step": a["step"], "to_step": b["step"], "bearings": bearings,
                      "wall_s": round(b["wall_s"], 1), "load_avg": [round(x, 2) for x in os.getloadavg()],
                      "last_trim_ms": round(trim_ms, 2),
                      "rss_mb_by_step": {r["step"]: round(r["service"] + r["writer"], 2) for r in rows}}))


if __name__ == "__main__":
    main()
