"""What the service loop's floor is made of on this machine: thread hand-offs and Python factors.

    python benchmarks/floor.py [--rounds 200] [--pause 0.045]

``loop.py`` splits the loop's overhead into parts; this script measures the mechanisms
under them, without the service, so they can be compared from machine to machine.

1. Thread hand-offs (CPython's GIL with the service's 0.2 ms switch interval, and the OS
   scheduler), each after ``--pause`` s of idling like a 20 Hz step:

   * *wake, main idle*: a thread blocked on a queue until it runs, the main thread asleep;
   * *wake, main busy*: the same while the main thread runs Python (the woken thread has
     to claim the GIL from it);
   * *journal write* on a writer **thread** (how the service wrote until the writer
     became a process): a thread makes the service's kind of write durable (a multi-row
     INSERT into SQLite in WAL mode with ``synchronous=FULL``: one fsync) while the main
     thread runs 2.5 ms of Python, as the worker computes during the write. When did the
     writer start, when was the write durable, and how much later was it than the same
     write with the main thread idle? Once with the scheduler free to place both threads,
     once with the two on different CPUs (``sched_setaffinity``).
   * *journal write* by the service's own :class:`~robustloc.service.journal.Journal`,
     whose writer is a **process** (its own GIL): durable when, and how long the main
     thread waits for the reply after its 2.5 ms; kept off the main thread's CPU (the
     journal's default) and placed by the OS (``steer=False``), alternating round by round.

2. Python factors: one ``linearize`` of the Python ``CustomFactor`` residuals
   (:func:`~robustloc.graphs.factors.azimuth_factor`, :func:`~robustloc.graphs.factors.odometry_factor`)
   next to GTSAM's native ``BearingFactor2D`` / ``BetweenFactorPose2``, and how many
   Python-factor linearisations one service step makes (``step.py``'s rover, default lag).

Prints a table and, last, one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import sqlite3
import sys
import tempfile
import threading
import time
import timeit
from collections import Counter
from pathlib import Path

import gtsam
import numpy as np

from robustloc.service.journal import INSERT, SCHEMA, Journal

sys.path.insert(0, str(Path(__file__).resolve().parent))

SWITCH_INTERVAL = 2e-4    # the service's (service/daemon.py)
BUSY = 0.0025             # s of Python the main thread runs while the writer writes
ROWS = [("bearing", 1, "x" * 300, 1.0)] * 4   # about one step's journal rows


def _busy(until: float) -> None:
    x = 0
    while time.perf_counter() < until:
        x += 1


def wake(rounds: int, pause: float, busy: bool) -> np.ndarray:
    """ms from ``put`` on a queue until the blocked thread runs."""
    q: queue.SimpleQueue = queue.SimpleQueue()
    out: list[float] = []

    def woken() -> None:
        while (t0 := q.get()) is not None:
            out.append(time.perf_counter() - t0)

    th = threading.Thread(target=woken)
    th.start()
    for _ in range(rounds):
        time.sleep(pause)
        t0 = time.perf_counter()
        q.put(t0)
        if busy:
            _busy(t0 + 0.002)
        else:
            time.sleep(0.002)
    q.put(None)
    th.join()
    return 1e3 * np.array(out)


def journal_write(rounds: int, pause: float, busy: bool, pinned: bool) -> dict[str, np.ndarray]:
    """The writer thread's start and durable times (ms after submission)."""
    cpus = sorted(os.sched_getaffinity(0)) if pinned else []
    tmp = tempfile.TemporaryDirectory(prefix="robustloc-floor-")
    db = sqlite3.connect(str(Path(tmp.name) / "j.db"), isolation_level=None, check_same_thread=False)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=FULL")
    db.executescript(SCHEMA)   # the service journal's own table and statement
    sql = INSERT + ",".join(["(?,?,?,?)"] * len(ROWS))
    params = [v for row in ROWS for v in row]
    jobs: queue.SimpleQueue = queue.SimpleQueue()
    done: queue.SimpleQueue = queue.SimpleQueue()

    def writer() -> None:
        if pinned:
            os.sched_setaffinity(0, set(cpus[1:]))
        while (t0 := jobs.get()) is not None:
            t1 = time.perf_counter()
            db.execute(sql, params)
            done.put((t1 - t0, time.perf_counter() - t0))

    th = threading.Thread(target=writer)
    th.start()
    before = os.sched_getaffinity(0) if pinned else None
    if pinned:
        os.sched_setaffinity(0, {cpus[0]})
    start, durable = [], []
    try:
        for _ in range(rounds):
            time.sleep(pause)
            t0 = time.perf_counter()
            jobs.put(t0)
            if busy:
                _busy(t0 + BUSY)
            s, d = done.get()
            start.append(s)
            durable.append(d)
    finally:
        if before is not None:
            os.sched_setaffinity(0, before)
        jobs.put(None)
        th.join()
        db.close()
        tmp.cleanup()
    return {"start": 1e3 * np.array(start), "durable": 1e3 * np.array(durable)}


def journal_process(rounds: int, pause: float, two: bool) -> dict[str, dict[str, np.ndarray]]:
    """The service's own :class:`~robustloc.service.journal.Journal` (its writer process):
    a step's rows sent, 2.5 ms of Python here, then the reply. ms from sending until
    durable (the writer's clock), and from the end of the Python until the reply is read;
    with the writer kept off this CPU (the default) and, alternating round by round, with
    a second journal whose writer the OS places (``steer=False``; only with two CPUs)."""
    tmp = tempfile.TemporaryDirectory(prefix="robustloc-floor-")
    items = [(kind, vehicle, {"x": text}) for kind, vehicle, text, _wall in ROWS]
    kinds = ("steered", "unsteered") if two else ("steered",)
    out = {k: {"durable": [], "tail": []} for k in kinds}
    journals = {k: Journal(Path(tmp.name) / f"{k}.db", steer=k == "steered") for k in kinds}
    try:
        for _ in range(rounds):
            for k in kinds:
                time.sleep(pause)
                t0 = time.perf_counter()
                pending = journals[k].append_many_async(items)
                _busy(t0 + BUSY)
                t1 = time.perf_counter()
                pending.result()
                out[k]["tail"].append(time.perf_counter() - t1)
                out[k]["durable"].append(journals[k].last_write_ms / 1e3)
    finally:
        for j in journals.values():
            j.close()
        tmp.cleanup()
    return {k: {m: 1e3 * np.array(v) for m, v in d.items()} for k, d in out.items()}


def factor_costs(n: int = 20000) -> dict[str, float]:
    """µs per ``linearize`` of each factor."""
    from robustloc.graphs.factors import azimuth_factor, odometry_factor
    from robustloc.graphs.models import MotionNoise
    v = gtsam.Values()
    v.insert(1, gtsam.Pose2(0.1, 0.2, 0.3))
    v.insert(2, gtsam.Pose2(0.5, 0.2, 0.3))
    v.insert(9, np.array([0.0, 1.0]))
    noise1, noise3 = gtsam.noiseModel.Isotropic.Sigma(1, 0.1), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
    factors = {
        "azimuth (Python CustomFactor)": azimuth_factor(1, 9, 1.0, 0.1),
        "BearingFactor2D (native)": gtsam.BearingFactor2D(1, 9, gtsam.Rot2(1.0), noise1),
        "odometry (Python CustomFactor)": odometry_factor(1, 2, np.array([0.4, 0.0]), 0.3, MotionNoise(), 0.01),
        "BetweenFactorPose2 (native)": gtsam.BetweenFactorPose2(1, 2, gtsam.Pose2(0.4, 0, 0), noise3),
    }
    return {name: 1e6 * timeit.timeit(lambda f=f: f.linearize(v), number=n) / n for name, f in factors.items()}


def python_factor_calls(steps: int = 200) -> dict[str, float]:
    """Python-factor residual calls per service step (with / without Jacobians), step.py's rover."""
    from robustloc.service.journal import Journal
    from step import Rover
    counts: Counter = Counter()
    original = gtsam.CustomFactor

    def counting(noise, keys, fn):
        def wrapped(this, values, jacobians):
            counts["linearize" if jacobians is not None else "error only"] += 1
            return fn(this, values, jacobians)
        return original(noise, keys, wrapped)

    gtsam.CustomFactor = counting
    try:
        with tempfile.TemporaryDirectory(prefix="robustloc-floor-") as tmp, Journal(Path(tmp) / "j.db") as j:
            rover = Rover(j, "posterior-d", lag=5)
            for _ in range(120):
                rover.step()
            counts.clear()
            for _ in range(steps):
                rover.step()
    finally:
        gtsam.CustomFactor = original
    return {k: counts[k] / steps for k in ("linearize", "error only")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=200)
    ap.add_argument("--pause", type=float, default=0.045, help="idle s before each round (the service's 20 Hz)")
    args = ap.parse_args()
    sys.setswitchinterval(SWITCH_INTERVAL)
    two = hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) >= 2   # Linux
    r, pz = args.rounds, args.pause
    wakes = {"wake, main idle": wake(r, pz, False), "wake, main busy in Python": wake(r, pz, True)}
    alone = journal_write(r, pz, busy=False, pinned=False)
    free = journal_write(r, pz, busy=True, pinned=False)
    pinned = journal_write(r, pz, busy=True, pinned=True) if two else None
    procs = journal_process(r, pz, two)
    process, unsteered = procs["steered"], procs.get("unsteered")
    costs = factor_costs()
    calls = python_factor_calls()
    med = lambda v: float(np.median(v))  # noqa: E731
    print(f"machine: {platform.machine()} python {platform.python_version()}, {os.cpu_count()} CPUs; "
          f"switch interval {SWITCH_INTERVAL * 1e3:g} ms; {r} rounds, each after {pz * 1e3:g} ms idle")
    print(f"{'thread hand-off':<52}{'p50 ms':>9}{'p90 ms':>9}")
    for name, v in wakes.items():
        print(f"  {name:<50}{med(v):>9.3f}{np.percentile(v, 90):>9.3f}")
    rows = [("journal write alone: durable", alone["durable"]),
            ("main busy 2.5 ms, threads free: writer starts", free["start"]),
            ("main busy 2.5 ms, threads free: durable", free["durable"])]
    if pinned is not None:
        rows += [("main busy 2.5 ms, different CPUs: writer starts", pinned["start"]),
                 ("main busy 2.5 ms, different CPUs: durable", pinned["durable"])]
    for name, v in rows:
        print(f"  {name:<50}{med(v):>9.3f}{np.percentile(v, 90):>9.3f}")
    procs = [("writer process (the journal's), kept off this CPU", process)]
    if unsteered is not None:
        procs.append(("writer process, placed by the OS", unsteered))
    print(f"{'journal write, main busy 2.5 ms':<52}{'p50 ms':>9}{'p90 ms':>9}")
    for name, v in procs:
        print(f"  {name}")
        print(f"    {'durable':<48}{med(v['durable']):>9.3f}{np.percentile(v['durable'], 90):>9.3f}")
        print(f"    {'reply read after the Python (the wait)':<48}{med(v['tail']):>9.3f}{np.percentile(v['tail'], 90):>9.3f}")
    print(f"{'factor linearize':<52}{'us':>9}")
    for name, us in costs.items():
        print(f"  {name:<50}{us:>9.1f}")
    print(f"Python-factor calls per service step: {calls['linearize']:.2f} linearize, "
          f"{calls['error only']:.2f} error only")
    result = {"wake_idle_p50_ms": round(med(wakes["wake, main idle"]), 3),
              "wake_busy_p50_ms": round(med(wakes["wake, main busy in Python"]), 3),
              "write_alone_p50_ms": round(med(alone["durable"]), 3),
              "write_busy_free_p50_ms": round(med(free["durable"]), 3),
              "write_busy_free_start_p50_ms": round(med(free["start"]), 3),
              "write_busy_pinned_p50_ms": None if pinned is None else round(med(pinned["durable"]), 3),
              "write_busy_pinned_start_p50_ms": None if pinned is None else round(med(pinned["start"]), 3),
              "write_process_p50_ms": round(med(process["durable"]), 3),
              "write_process_wait_p50_ms": round(med(process["tail"]), 3),
              "write_process_unsteered_p50_ms": None if unsteered is None else round(med(unsteered["durable"]), 3),
              "write_process_unsteered_wait_p50_ms": None if unsteered is None else round(med(unsteered["tail"]), 3),
              "linearize_us": {k: round(v, 2) for k, v in costs.items()},
              "python_factor_calls_per_step": {k: round(v, 2) for k, v in calls.items()},
              "busy_ms": BUSY * 1e3, "rounds": r, "pause_s": pz}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
