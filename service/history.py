"""Where the estimator's history goes when it leaves memory: an unlinked file beside the journal.

The estimator's per-step records (bearing log, pose estimates, odometry steps, random
walk, archive rows, planner cache; the intake's pose times) are
:class:`robustloc.graphs.archive.Rows`; given a store, a ``Rows`` keeps only its newest
few thousand rows in memory and writes older ones to it, reading them back for the rare
full scans (a full archive build, a re-solve check, a rollback). This is that store.

Why a file of its own, and why unlinked: the journal holds every bearing and odometry
event, but not what the estimator derived from them (each pose's final window estimate,
the world azimuth at archiving, the walk's sums), so it cannot serve the estimator's
reads without a replay; and the rows are a cache of the process's own state, rebuilt
from the journal on a restart, so nothing of them may outlive the process. The file is
made in the journal's directory (the mission's disk, not a RAM-backed ``/tmp``) with
``O_TMPFILE`` where the file system has it (no name at all), else created and unlinked
at once; its pages live in the kernel's page cache, not in the service's RSS.
"""

from __future__ import annotations

import os
import tempfile
import weakref
from pathlib import Path

from robustloc.errors import StorageError


class SpillFile:
    """An unlinked file in ``directory``, read and written at byte offsets (``pread`` /
    ``pwrite``); closed when the object is collected (its ``Rows`` is gone)."""

    def __init__(self, directory: str | Path) -> None:
        try:
            self._file = tempfile.TemporaryFile(  # noqa: SIM115 (lives as long as its Rows)
                dir=directory, prefix=".robustloc-history-", buffering=0)
        except OSError as exc:
            raise StorageError(f"cannot make the estimator's history file in {directory}: {exc}") from exc
        self._fd = self._file.fileno()
        weakref.finalize(self, self._file.close)

    def write(self, offset: int, data: bytes) -> None:
        view = memoryview(data)
        try:
            while view:
                done = os.pwrite(self._fd, view, offset)
                view, offset = view[done:], offset + done
        except OSError as exc:
            raise StorageError(f"cannot write the estimator's history file: {exc}") from exc

    def read(self, offset: int, size: int) -> bytes:
        try:
            data = os.pread(self._fd, size, offset)
            while len(data) < size:
                more = os.pread(self._fd, size - len(data), offset + len(data))
                if not more:
                    raise StorageError(f"the estimator's history file ends before byte {offset + size}")
                data += more
        except OSError as exc:
            raise StorageError(f"cannot read the estimator's history file: {exc}") from exc
        return data


def spill_beside(journal_path: str | Path):
    """The store factory for :class:`~robustloc.graphs.archive.Rows`: a new
    :class:`SpillFile` in the journal's directory for each ``Rows`` that spills."""
    directory = Path(journal_path).resolve().parent
    return lambda: SpillFile(directory)
