"""Memory per service step stays compact: what one step (a pose and a bearing) leaves
behind in Python's allocations is a few hundred bytes of numpy rows, not the kilobyte of
per-step Python objects (tuples, floats, small arrays) it used to be.

The service's own step in process (``benchmarks/step.py``'s rover: ServiceCore, a real
SQLite journal and its writer process, posterior-d plans), traced with tracemalloc from
step N1 to N2. Only allocations made in the estimator's records (``graphs/``) and the
intake (``service/intake.py``, ``service/recovery.py``) are counted: the structures that
are bounded by design (the telemetry history, the duplicate-check keys, both a few
thousand entries) fill up over the first few thousand steps and would hide the per-step
figure in a CI-sized run.
"""

from __future__ import annotations

import gc
import sys
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from step import Rover  # the in-process rover of benchmarks/step.py

from robustloc.service.config import ServiceConfig
from robustloc.service.journal import Journal

N1, N2 = 800, 2400
#: bytes a step. Measured 2026-12-16 in this window: 423 (the numpy rows of a step: bearing
#: log 40, archive row 64, planner cache 24, pose 24, odometry step 24, random walk 48, pose
#: time 8, and the growable arrays' 25 % steps, which land 1.18x that many rows in this
#: window); 765 with the per-step Python objects this replaced (a tuple of an ndarray and a
#: float per odometry step, a list of pose times, of believed positions, of update marks).
BOUND = 600.0

COUNTED = [tracemalloc.Filter(True, p) for p in ("*/graphs/*.py", "*/service/intake.py", "*/service/recovery.py")]


def traced(snapshot: tracemalloc.Snapshot) -> int:
    return sum(s.size for s in snapshot.filter_traces(COUNTED).statistics("filename"))


def test_memory_per_step_is_bounded(tmp_path):
    with Journal(tmp_path / "journal.db") as journal:
        rover = Rover(journal, "posterior-d", ServiceConfig().lag)
        for _ in range(N1):
            rover.step()
        gc.collect()
        tracemalloc.start(1)
        try:
            before = traced(tracemalloc.take_snapshot())
            for _ in range(N2 - N1):
                rover.step()
            gc.collect()
            after = traced(tracemalloc.take_snapshot())
        finally:
            tracemalloc.stop()
        assert len(rover.core.est.bearings) >= N2   # every step took its bearing
        assert rover.core.counters["command.target"] >= N2 - 1
    per_step = (after - before) / (N2 - N1)
    print(f"\n{per_step:.0f} B a step traced in the records, steps {N1} -> {N2}")
    assert 0 < per_step < BOUND
