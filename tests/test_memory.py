"""Memory per service step is bounded: once the records' hot tails are full, what one
step (a pose and a bearing) leaves behind in Python's allocations is a few bytes, not the
few hundred bytes of numpy rows (nor the kilobyte of per-step Python objects) it used to
be: the older rows are in the history file beside the journal (service.history).

The service's own step in process (``benchmarks/step.py``'s rover: ServiceCore, a real
SQLite journal and its writer process, posterior-d plans), traced with tracemalloc from
step N1, with the hot tail cut to HOT rows so that a CI-sized run reaches the steady state
a mission reaches after 2 x 4096 steps. What a step leaves is the growth of the traced
allocations from step NA to N2, a whole number of spills of the hot tail apart: a buffer
made anew after tracing began (a growable array's, a cache's) is counted at its full size
the first time, and the traced steps up to NA take those one-off sizes out of the figure.
Only allocations made in the estimator's records (``graphs/``) and the intake
(``service/intake.py``, ``service/recovery.py``) are counted: the structures that are bounded by design (the
telemetry history, the duplicate-check keys, both a few thousand entries) fill up over
the first few thousand steps and would hide the per-step figure in a CI-sized run.
"""

from __future__ import annotations

import gc
import sys
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from step import Rover  # the in-process rover of benchmarks/step.py

from robustloc.graphs import archive
from robustloc.service.config import ServiceConfig
from robustloc.service.journal import Journal

#: rows each record keeps in memory in this test (the service's is archive.HOT_ROWS)
HOT = 128
#: tracing from step N1, measured from NA to N2 (4 spills of HOT rows)
N1, NA, N2 = 400, 528, 1040
#: bytes a step. Measured 2026-12-16 from steps 800 to 2400 with HOT = 256 and the first
#: snapshot at 800: 26 (10 of them the archive frame's normal equations growing with its
#: keyframe count, bounded); 423 with every row in memory (bearing log 40, archive row 72,
#: planner cache 24, pose 24, odometry step 24, random walk 48, pose time 8, and the
#: growable arrays' slack), 765 with the per-step Python objects those rows replaced.
#: Measured 2026-12-17 in this window (HOT = 128): 4-6 in five runs at three phases of the
#: spill cycle; 268 with every row in memory (HOT_ROWS = 10^9), one-off buffers left out of
#: both; 8-23 in three runs beside two CPU hogs. The bound is 35 B above the quiet figure,
#: as the old window's 60 was 34 above its 26: a leak of 35 B a step fails.
BOUND = 40.0

COUNTED = [tracemalloc.Filter(True, p) for p in ("*/graphs/*.py", "*/service/intake.py", "*/service/recovery.py")]


def traced(snapshot: tracemalloc.Snapshot) -> int:
    return sum(s.size for s in snapshot.filter_traces(COUNTED).statistics("filename"))


def test_memory_per_step_is_bounded(tmp_path, monkeypatch):
    monkeypatch.setattr(archive, "HOT_ROWS", HOT)
    with Journal(tmp_path / "journal.db") as journal:
        rover = Rover(journal, "posterior-d", ServiceConfig().lag)
        for _ in range(N1):
            rover.step()
        gc.collect()
        tracemalloc.start(1)
        try:
            for _ in range(NA - N1):
                rover.step()
            gc.collect()
            before = traced(tracemalloc.take_snapshot())
            for _ in range(N2 - NA):
                rover.step()
            gc.collect()
            after = traced(tracemalloc.take_snapshot())
        finally:
            tracemalloc.stop()
        assert len(rover.core.est.bearings) >= N2   # every step took its bearing
        assert len(rover.core.est.bearings) - rover.core.est.bearings.rows._cold <= 2 * HOT   # the rest spilled
        assert rover.core.counters["command.target"] >= N2 - 1
    per_step = (after - before) / (N2 - NA)
    print(f"\n{per_step:.0f} B a step traced in the records, steps {NA} -> {N2}")
    assert per_step < BOUND
