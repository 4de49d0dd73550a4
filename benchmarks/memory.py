"""Memory of a long mission: the service's RSS (and its journal writer's) from step 10 000 to 100 000.

    python benchmarks/memory.py [--steps 100000] [--from 10000] [--every 10000] [--tracemalloc]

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
from robustloc.service.daemon import pin_mmap_threshold
from robustloc.service.journal import Journal


def sample(rover: Rover, journal: Journal, path: Path) -> dict[str, float]:
    gc.collect()
    size = sum(p.stat().st_size for p in path.parent.glob(path.name + "*"))
    return {"service": rss_mb(), "writer": rss_mb(journal.writer_pid), "journal": size / 2**20}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--from", dest="start", type=int, default=10_000, help="the step the growth is measured from")
    ap.add_argument("--every", type=int, default=10_000)
    ap.add_argument("--criterion", default="posterior-d")
    ap.add_argument("--tracemalloc", action="store_true", help="print the allocation sites that grew most")
    args = ap.parse_args()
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
