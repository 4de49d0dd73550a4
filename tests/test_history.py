"""A mission's history leaves memory: Rows with a store (service.history.SpillFile) read
back exactly what they were given, and an estimator whose records spill gives the same
estimates, bit for bit, as one that keeps them in memory."""

from __future__ import annotations

import errno
import gc
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from robustloc.errors import StorageError
from robustloc.graphs import archive
from robustloc.graphs import estimator as E
from robustloc.graphs.archive import Rows
from robustloc.service import history
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import WATCHDOG, Service
from robustloc.service.history import SpillFile, spill_beside
from robustloc.service.journal import Journal, JournalError

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from conftest import wait_until
from step import Rover  # the in-process rover of benchmarks/step.py
from test_estimator import drive
from test_service import Mission


@pytest.fixture
def small_hot(monkeypatch):
    """A hot tail of 8 to 16 rows, so a short run spills most of its rows."""
    monkeypatch.setattr(archive, "HOT_ROWS", 8)


@pytest.mark.parametrize("shape", [(3,), ()])
def test_spilled_rows_read_back_as_written(tmp_path, small_hot, shape):
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(300,) + shape)
    rows = Rows(ref[0], store=lambda: SpillFile(tmp_path))
    for r in ref[1:]:
        rows.append(r)
    assert len(rows) == len(ref)
    assert rows._a.nbytes <= 2 * archive.HOT_ROWS * ref[0].nbytes + 16   # the rest is in the file
    np.testing.assert_array_equal(rows.array, ref)
    for k in (0, 1, 7, 150, 291, 299, -1, -9, -300, np.int64(42)):
        np.testing.assert_array_equal(rows[k], ref[k])
    for s in (slice(None), slice(5, 40), slice(-64, None), slice(290, 400), slice(10, 5), slice(3, 200, 7),
              slice(None, None, -1)):
        np.testing.assert_array_equal(rows[s], ref[s])
    for idx in ([0, 299, 5, 5], np.arange(0, 300, 1), np.array([-1, -2]), ref[:, 0] > 0 if shape else ref > 0,
                np.zeros(0, dtype=int)):
        np.testing.assert_array_equal(rows[idx], ref[idx])
    if shape:
        np.testing.assert_array_equal(rows[:, 1], ref[:, 1])
        np.testing.assert_array_equal(rows[17, 2], ref[17, 2])
    with pytest.raises(IndexError):
        rows[300]
    with pytest.raises(IndexError):
        rows[[0, 300]]
    # writes land in the file (cold rows) and in memory (hot rows) alike
    new = rng.normal(size=ref[0].shape)
    for k in (3, 150, -1):
        rows[k] = new
        ref[k] = new
    rows[20:25] = 0.5
    ref[20:25] = 0.5
    np.testing.assert_array_equal(rows.array, ref)


def test_spilled_rows_take_writes_as_numpy_does(tmp_path, small_hot):
    """Rows, cells and column ranges written into a spilled Rows (cold and hot rows alike)
    land where numpy puts them."""
    rng = np.random.default_rng(1)
    for _ in range(40):
        ref = rng.normal(size=(60, 3))
        rows = Rows(ref[0], store=lambda: SpillFile(tmp_path))
        for row in ref[1:]:
            rows.append(row)
        assert rows._cold > 0
        for k in (int(rng.integers(-60, 60)), slice(int(rng.integers(0, 30)), int(rng.integers(30, 60))),
                  rng.permutation(60)[:5], (int(rng.integers(0, 60)), 2), (slice(10, 50), 1),
                  (rng.permutation(60)[:4], slice(0, 2))):
            value = rng.normal(size=np.shape(ref[k]))
            ref[k] = value
            rows[k] = value
            assert np.array_equal(rows.array, ref), k


def test_rows_without_a_store_stay_views():
    rows = Rows.empty(2)
    for k in range(100):
        rows.append((k, -k))
    assert rows.array.base is not None and np.shares_memory(rows.array, rows[5:9])
    rows[3] = (9.0, 9.0)
    assert rows.array[3].tolist() == [9.0, 9.0]


def test_spill_file_errors_are_one_line(tmp_path):
    f = SpillFile(tmp_path)
    f.write(0, b"\x01" * 16)
    assert f.read(8, 8) == b"\x01" * 8
    with pytest.raises(StorageError, match="ends before byte 32"):
        f.read(16, 16)
    with pytest.raises(StorageError, match="cannot make the estimator's history file"):
        SpillFile(tmp_path / "missing")
    assert os.listdir(tmp_path) == []         # unlinked: nothing of it has a name


@pytest.mark.parametrize("kind,frame", [("graph", "world"), ("graph", "body"), ("implicit", "world")])
def test_a_spilling_estimator_gives_the_same_estimates(tmp_path, small_hot, kind, frame):
    kept, _ = drive(E.make_estimator(kind), 220, seed=5, frame=frame)
    est = E.make_estimator(kind, store=spill_beside(tmp_path / "journal.db"))
    spilled, _ = drive(est, 220, seed=5, frame=frame)
    assert est.bearings.rows._cold > 100 and est.tracks[1].poses._cold > 100   # most rows left memory
    if kind == "graph":
        assert est.archived_bearings > 100
    for a, b in zip(kept, spilled, strict=True):
        assert a.observable == b.observable and a.reason == b.reason and a.poses == b.poses
        for x, y in ((a.source, b.source), (a.source_cov, b.source_cov)):
            assert (x is None) == (y is None)
            if x is not None:
                np.testing.assert_array_equal(x, y)
    u, m = est.bearing_arrays()
    assert len(m) == len(est.bearings) and np.isfinite(u).all()


def test_a_rollback_rebuilds_from_spilled_records(tmp_path, small_hot):
    """The rollback after a GTSAM failure re-reads every record, most of them from the file."""
    runs = []
    for store in (None, spill_beside(tmp_path / "j.db")):
        est = E.GraphEstimator(store=store)
        drive(est, 150, seed=2)
        est._rollback()
        snap = est.update()
        runs.append((snap, est.bearing_arrays()))
    (a, (ua, ma)), (b, (ub, mb)) = runs
    assert a.poses == b.poses and a.reason == b.reason
    np.testing.assert_array_equal(ua, ub)
    np.testing.assert_array_equal(ma, mb)


def _history_fds(directory: Path) -> list[str]:
    out = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith(str(directory.resolve())) and target.endswith("(deleted)"):
            out.append(target)
    return out


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc")
def test_the_service_spills_to_unlinked_files_beside_its_journal(tmp_path, small_hot):
    with Journal(tmp_path / "journal.db") as journal:
        rover = Rover(journal, "posterior-d", ServiceConfig().lag)
        for _ in range(120):
            rover.step()
        est = rover.core.est
        assert len(est.bearings) >= 120 and est.bearings.rows._cold > 0
        assert rover.core.vehicles[1].pose_times._cold > 0
        assert _history_fds(tmp_path), "no unlinked history file beside the journal"
        names = {p.name for p in tmp_path.iterdir()}
        assert all(n.startswith("journal.db") for n in names), names
        del rover, est
    gc.collect()
    assert _history_fds(tmp_path) == []        # closed with the rows


def test_the_service_stops_when_its_history_file_cannot_be_written(tmp_path, small_hot, monkeypatch):
    """A full disk under the history file is the service's own storage failing, like the
    journal's: the worker fail-stops (the heartbeat goes quiet) instead of rejecting the
    input and going on with records applied in part. What was accepted is in the journal."""
    def full(fd, data, offset):
        raise OSError(errno.ENOSPC, "No space left on device")
    m = Mission(tmp_path, steps=200)
    try:
        with Service(m.config, session=m.pair.a) as svc:
            monkeypatch.setattr(history.os, "pwrite", full)
            m.start_sims()
            assert wait_until(lambda: svc.error is not None, 60), "the worker did not stop"
            assert isinstance(svc.error, StorageError) and not isinstance(svc.error, JournalError)
            assert "history file" in str(svc.error) and "No space left" in str(svc.error)
            assert wait_until(lambda: svc.watchdog.age() > WATCHDOG, 10)   # heartbeat quiet
            assert svc.core.est.step < 200
        m.stop_sims()
    finally:
        m.close()


_TRIM_PROBE = """
import ctypes, sys
from robustloc.service.heap import pin_mmap_threshold, trim_heap
def rss_kb():
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:"))
pin_mmap_threshold()
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
blocks = []
for _ in range(512):                     # 32 MB of 64 kB blocks, below the mmap threshold: the heap
    p = libc.malloc(64 << 10)
    ctypes.memset(p, 1, 64 << 10)
    blocks.append(p)
before = rss_kb()
for i, p in enumerate(blocks):
    if i % 8:                            # every eighth stays: the freed pages lie between live blocks
        libc.free(p)
freed = rss_kb()
trimmed = trim_heap() if sys.argv[1] == "trim" else None
print(trimmed, before - freed, before - rss_kb())
"""


def test_trim_heap_gives_the_free_pages_between_live_blocks_back():
    """service.heap.trim_heap, in a fresh process: 28 MB freed between live heap blocks stay
    resident after free(); trimmed, they go back to the OS."""
    def probe(mode: str) -> list[str]:
        return subprocess.run([sys.executable, "-c", _TRIM_PROBE, mode], capture_output=True, text=True,
                              timeout=60, check=True).stdout.split()

    trimmed, at_free, after = probe("trim")
    assert trimmed == "True"
    assert int(at_free) < 4 << 10              # free() alone kept them
    assert int(after) >= 20 << 10              # the trim gave them back
    _none, _at_free, untrimmed = probe("none")
    assert int(untrimmed) < 4 << 10
