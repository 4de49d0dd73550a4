"""A restart on a long journal: the restore's seconds at each size, per step against the live step.

    python benchmarks/restart.py [--sizes 1000,5000,20000] [--window 200] [--criterion posterior-d]

One rover at full speed in process (``step.py``'s: a
:class:`~robustloc.service.core.ServiceCore` on a real SQLite journal and its writer
process; heartbeat, LOCAL_POSITION_NED at the target, one bearing there, update, plan,
target) is driven to each size in turn. At each, what is durable is copied with SQLite's
backup API (what a kill leaves: the last plan, deferred, is not in it) and restored by a
fresh ``ServiceCore`` in a child process, as ``robustloc serve`` restores: the journal
read, every event replayed through the estimator, poses, steps, plans and the mission
state restored, the lost plan recomputed. The child reports the restore's wall and CPU
seconds and the peak RSS of itself and of its journal writer above what they held before.

The live cost a step is measured in the same run, over the ``--window`` steps before each
size: the whole service step (CPU of this process) and the estimator's part of it
(``add_odometry`` + ``add_bearing`` + ``update``, CPU, as the service called them). CPU
seconds are the comparison to read on a loaded machine (wall seconds there are mostly
waiting for a core).

Prints a table and, last, one JSON line ``{"restore_s", "restore_cpu_s",
"restore_us_per_step", "live_step_us", "live_estimator_us", "restore_vs_live_step",
"restore_vs_live_estimator", "restore_peak_mb", "writer_peak_mb", "cpu_s_per_hour_at_20hz",
...}`` (the maps keyed by size).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ingest import status_mb  # (benchmarks/: one home for reading /proc/<pid>/status)
from step import Recorder, Rover  # (the same in-process rover as step.py)

from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.journal import Journal

#: the service's step rate the per-hour figure is given at (s^-1)
RATE_HZ = 20.0


def peak_mb(pid: int | str = "self") -> float:
    """The process's peak RSS (VmHWM), MB."""
    peak = status_mb("VmHWM", pid)
    return float("nan") if peak is None else peak


def reset_peak(pid: int | str = "self") -> None:
    """Start the process's VmHWM afresh from its current RSS (Linux ``clear_refs`` 5)."""
    try:
        with open(f"/proc/{pid}/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


class CpuMeter:
    """CPU seconds (this thread) spent in some methods of one object, wrapped in place."""

    def __init__(self, obj, names: tuple[str, ...]) -> None:
        self.seconds = 0.0
        for name in names:
            setattr(obj, name, self._timed(getattr(obj, name)))

    def _timed(self, fn):
        def timed(*args, **kwargs):
            t0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.thread_time() - t0
        return timed


def restore_child(path: Path, criterion: str, lag: int) -> None:
    """The child's part: restore a ServiceCore from ``path``; print one JSON line."""
    config = ServiceConfig(vehicles=(1,), journal=str(path), criterion=criterion, max_steps=0, lag=lag)
    with Journal(path) as journal:
        reset_peak()
        reset_peak(journal.writer_pid)
        base, writer_base = peak_mb(), peak_mb(journal.writer_pid)
        t0, c0 = time.perf_counter(), time.process_time()
        core = ServiceCore(config, journal, Recorder(), clock=lambda: 1e6)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        print(json.dumps({"wall_s": wall, "cpu_s": cpu, "peak_mb": peak_mb() - base,
                          "writer_peak_mb": peak_mb(journal.writer_pid) - writer_base,
                          "restored_steps": core.vehicles[1].steps, "updates": core.est.step,
                          "bearings": len(core.est.bearings), "events": core.restored_events,
                          "replanned": core.counters.get("restore.replanned", 0)}))


def restore(src: Path, dst: Path, criterion: str, lag: int) -> dict:
    """Copy what is durable in ``src`` to ``dst`` and time its restore in a child process."""
    with sqlite3.connect(f"file:{src}?mode=ro", uri=True) as a, sqlite3.connect(dst) as b:
        a.backup(b)
    p = subprocess.run([sys.executable, __file__, "--restore", str(dst), "--criterion", criterion, "--lag", str(lag)],
                       capture_output=True, text=True, check=False)
    if p.returncode != 0:
        raise SystemExit(f"restore of {dst} failed:\n{p.stderr}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def sizes_arg(text: str) -> list[int]:
    try:
        sizes = sorted({int(s) for s in text.split(",") if s.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sizes must be integers, got {text!r}") from None
    if not sizes or sizes[0] < 2:
        raise argparse.ArgumentTypeError(f"--sizes must be step counts of at least 2, got {text!r}")
    return sizes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=sizes_arg, default=[1000, 5000, 20000], help="journal sizes, steps")
    ap.add_argument("--window", type=int, default=200, help="live steps timed before each size")
    ap.add_argument("--criterion", default="posterior-d")
    ap.add_argument("--lag", type=int, default=ServiceConfig().lag, help="the estimator's fixed-lag window")
    ap.add_argument("--restore", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.restore is not None:
        restore_child(args.restore, args.criterion, args.lag)
        return
    if args.window < 1:
        ap.error(f"--window must be at least 1, got {args.window}")
    rows = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="robustloc-restart-") as tmp:
        path = Path(tmp) / "journal.db"
        with Journal(path) as journal:
            rover = Rover(journal, args.criterion, args.lag)
            est = CpuMeter(rover.core.est, ("add_odometry", "add_bearing", "update"))
            k = 0
            for n in args.sizes:
                first = max(k, n - args.window)
                while k < first:
                    rover.step()
                    k += 1
                est.seconds, c0 = 0.0, time.process_time()
                while k < n:
                    rover.step()
                    k += 1
                live = (time.process_time() - c0) / (n - first)
                live_est = est.seconds / (n - first)
                r = restore(path, Path(tmp) / f"restore-{n}.db", args.criterion, args.lag)
                rows.append({"steps": n, "live_us": 1e6 * live, "live_est_us": 1e6 * live_est, **r,
                             "us_per_step": 1e6 * r["cpu_s"] / n})
                print(f"{n:>7} steps: restore {r['wall_s']:7.1f} s wall, {r['cpu_s']:7.1f} s CPU "
                      f"({rows[-1]['us_per_step']:6.0f} us a step); live step {1e6 * live:6.0f} us CPU, "
                      f"its estimator {1e6 * live_est:6.0f} us", flush=True)
    print(f"machine: {platform.machine()} python {platform.python_version()}; {args.criterion}, lag {args.lag}; "
          f"{time.perf_counter() - t_start:.0f} s, load {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"{'steps':>7} {'events':>8} {'restore s':>10} {'CPU s':>8} {'us/step':>8} {'live us':>8} "
          f"{'est us':>8} {'x live':>7} {'x est':>6} {'peak MB':>8} {'writer MB':>9}")
    for r in rows:
        print(f"{r['steps']:>7} {r['events']:>8} {r['wall_s']:>10.1f} {r['cpu_s']:>8.1f} {r['us_per_step']:>8.0f} "
              f"{r['live_us']:>8.0f} {r['live_est_us']:>8.0f} {r['us_per_step'] / r['live_us']:>7.2f} "
              f"{r['us_per_step'] / r['live_est_us']:>6.2f} {r['peak_mb']:>8.1f} {r['writer_peak_mb']:>9.1f}")
    last = rows[-1]
    per_hour = last["us_per_step"] * 1e-6 * RATE_HZ * 3600.0
    print(f"restore CPU per hour of mission at {RATE_HZ:g} Hz: {per_hour:.0f} s (at {last['steps']} steps)")

    def by_size(key, digits=3):
        return {r["steps"]: round(r[key], digits) for r in rows}

    print(json.dumps({"restore_s": by_size("wall_s", 2), "restore_cpu_s": by_size("cpu_s", 2),
                      "restore_us_per_step": by_size("us_per_step", 1), "live_step_us": by_size("live_us", 1),
                      "live_estimator_us": by_size("live_est_us", 1),
                      "restore_vs_live_step": {r["steps"]: round(r["us_per_step"] / r["live_us"], 3) for r in rows},
                      "restore_vs_live_estimator": {r["steps"]: round(r["us_per_step"] / r["live_est_us"], 3)
                                                    for r in rows},
                      "restore_peak_mb": by_size("peak_mb", 1), "writer_peak_mb": by_size("writer_peak_mb", 1),
                      "events": {r["steps"]: r["events"] for r in rows},
                      "replanned": {r["steps"]: r["replanned"] for r in rows},
                      "cpu_s_per_hour_at_20hz": round(per_hour, 1), "window": args.window,
                      "criterion": args.criterion, "lag": args.lag,
                      "load_avg": [round(x, 2) for x in os.getloadavg()]}))


if __name__ == "__main__":
    main()
