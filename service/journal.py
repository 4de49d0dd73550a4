"""The service's journal: every accepted measurement, decision and config change.

SQLite in WAL mode with ``synchronous=FULL``: an ``append`` returns only once the row
is durable, and the service appends *before* it acts on the event, so a crash at any
point loses nothing that was accepted. On start the service replays the journal to
rebuild the graph (:func:`robustloc.service.core.replay_events`).

Table ``events(seq INTEGER PRIMARY KEY, kind TEXT, vehicle INTEGER, payload TEXT (JSON),
wall REAL)``; kinds: ``config``, ``vehicle``, ``odometry``, ``bearing``, ``update`` (the estimator
ran one update over the events since the previous one), ``plan``, ``mission``.
Bursts are group-committed (:meth:`Journal.append_many`: one transaction, one fsync).
:meth:`Journal.append_many_async` hands a transaction to the journal's writer
thread, so the service computes while the disk syncs (and sends nothing before it is
done); :meth:`Journal.defer` queues rows that may lag (plans, which the
journal's earlier events determine) into the next transaction.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from robustloc.errors import ConfigError, RobustlocError

KINDS = ("config", "vehicle", "odometry", "bearing", "update", "plan", "mission")
SCHEMA = """
CREATE TABLE IF NOT EXISTS events (
    seq     INTEGER PRIMARY KEY AUTOINCREMENT,
    kind    TEXT    NOT NULL,
    vehicle INTEGER,
    payload TEXT    NOT NULL,
    wall    REAL    NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


@dataclass(frozen=True)
class JournalEvent:
    seq: int
    kind: str
    vehicle: int | None
    payload: dict[str, Any]
    wall: float


class JournalError(RobustlocError):
    """The journal could not make a transaction durable (disk full, I/O error): nothing
    of that transaction counts as written, and the service must not act on it."""


Row = tuple[str, "int | None", str]
T = TypeVar("T")
INSERT = "INSERT INTO events(kind, vehicle, payload, wall) VALUES "
ONE_STATEMENT = 16     # rows up to which a transaction is one multi-row INSERT (autocommit)


class Journal:
    """Append-only event log on a real SQLite file (context manager).

    Every database operation runs, in call order, on the journal's own writer thread, so
    :meth:`append_many_async` can return at once and later calls still land after it.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise ConfigError(f"journal path {self.path} is a directory")
        if not self.path.parent.exists():
            raise ConfigError(f"journal directory {self.path.parent} does not exist")
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="journal-writer")
        self._db: sqlite3.Connection | None = None
        try:
            self._run(self._open)
        except BaseException:
            self._writer.shutdown(wait=True)
            raise
        self._deferred: list[Row] = []     # rows written at the start of the next transaction
        self._defer_lock = threading.Lock()
        self.appended = 0
        self.last_write_ms = math.nan   # the last write: submitted -> durable

    def _open(self) -> None:
        try:
            self._db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(SCHEMA)
        except sqlite3.Error as exc:
            raise ConfigError(f"cannot open journal {self.path}: {exc}") from exc

    def _run(self, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn`` on the writer thread after everything submitted before; its result."""
        return self._submit(fn, *args).result()

    def _submit(self, fn: Callable[..., T], *args: Any) -> "Future[T]":
        try:
            return self._writer.submit(fn, *args)
        except RuntimeError as exc:   # shut down
            raise JournalError(f"journal {self.path} is closed") from exc

    # -- writing -------------------------------------------------------------------------
    @staticmethod
    def _row(kind: str, vehicle: int | None, payload: dict[str, Any]) -> Row:
        if kind not in KINDS:
            raise ValueError(f"unknown journal kind {kind!r}")
        return (kind, vehicle, json.dumps(payload, sort_keys=True, allow_nan=False, separators=(",", ":")))

    def append(self, kind: str, payload: dict[str, Any], vehicle: int | None = None) -> int:
        """Write one event durably and return its sequence number."""
        return self.append_many([(kind, vehicle, payload)])[0]

    def append_many(self, items: list[tuple[str, int | None, dict[str, Any]]]) -> list[int]:
        """Write ``(kind, vehicle, payload)`` events in one durable transaction; their seqs."""
        return self.append_many_async(items).result()

    def append_many_async(self, items: list[tuple[str, int | None, dict[str, Any]]]) -> "Future[list[int]]":
        """Hand ``items`` (one transaction) to the writer thread and return at once: a
        future of their seqs, done once they are durable (JournalError if they cannot be).
        The caller computes meanwhile and must not act on the events before the future is
        done. The transaction is one SQLite statement, so the writer needs the GIL only
        to start it and to return (the service lowers the switch interval so that it gets
        it while the worker computes)."""
        rows = [self._row(*item) for item in items]
        return self._submit(self._write_deferred_and, rows, time.perf_counter())

    def defer(self, items: list[tuple[str, int | None, dict[str, Any]]]) -> None:
        """Queue events that need not be durable before anyone acts on them (they can be
        recomputed from earlier events, like the plans of a step); they are written at the
        start of the next transaction the writer begins, or by :meth:`flush_deferred` /
        :meth:`close` (so defer only what follows everything already submitted)."""
        rows = [self._row(*item) for item in items]
        with self._defer_lock:   # not through the writer: the caller is on its critical path
            self._deferred = self._deferred + rows

    @property
    def deferred(self) -> int:
        return len(self._deferred)

    def flush_deferred(self) -> None:
        """Make deferred events durable now (one transaction), if there are any."""
        if self._deferred:
            self.append_many([])

    def _write_deferred_and(self, rows: list[Row], submitted: float | None = None) -> list[int]:
        """(writer thread) The deferred rows then ``rows`` in one durable transaction;
        :attr:`last_write_ms` is set (submission -> durable) before the caller can see it."""
        with self._defer_lock:
            deferred, self._deferred = self._deferred, []
        try:
            seqs = self._write(deferred + rows)
        except BaseException:
            with self._defer_lock:   # not written: still owed
                self._deferred = deferred + self._deferred
            raise
        self.appended += len(deferred) + len(rows)
        if submitted is not None:
            self.last_write_ms = 1e3 * (time.perf_counter() - submitted)
        return seqs[len(deferred):]

    def _write(self, rows: list[Row]) -> list[int]:
        """Insert ``rows`` in one durable transaction; their seqs. Up to ONE_STATEMENT rows
        (a step: odometry, bearing, update marker, deferred plans) it is one multi-row
        INSERT in autocommit mode: one statement, one fsync, one GIL release. Bursts use
        BEGIN, executemany, COMMIT (one fsync too; only ONE_STATEMENT + 1 distinct
        statements are ever prepared, so SQLite's statement cache stays small)."""
        if not rows:
            return []
        if self._db is None:
            raise JournalError(f"journal {self.path} is closed")
        now = time.time()
        try:
            if len(rows) <= ONE_STATEMENT:
                params: list[Any] = []
                for kind, vehicle, text in rows:
                    params += (kind, vehicle, text, now)
                last = int(self._db.execute(INSERT + ",".join(["(?,?,?,?)"] * len(rows)), params).lastrowid)
            else:
                self._db.execute("BEGIN IMMEDIATE")
                self._db.executemany(INSERT + "(?,?,?,?)", [(k, v, t, now) for k, v, t in rows])
                last = int(self._db.execute("SELECT last_insert_rowid()").fetchone()[0])
                self._db.execute("COMMIT")
        except sqlite3.Error as exc:
            self._abort()
            raise JournalError(f"journal write failed: {exc}") from exc
        except BaseException:
            self._abort()
            raise
        return list(range(last - len(rows) + 1, last + 1))

    def _abort(self) -> None:
        try:
            if self._db is not None and self._db.in_transaction:
                self._db.execute("ROLLBACK")
        except sqlite3.Error:
            pass

    # -- reading -------------------------------------------------------------------------
    def events(self, kinds: tuple[str, ...] | None = None) -> Iterator[JournalEvent]:
        """Every durable event in sequence order (optionally only ``kinds``)."""
        rows = self._run(self._query, "SELECT seq, kind, vehicle, payload, wall FROM events ORDER BY seq", ())
        for seq, kind, vehicle, payload, wall in rows:
            if kinds is None or kind in kinds:
                yield JournalEvent(seq, kind, vehicle, json.loads(payload), wall)

    def count(self, kind: str | None = None) -> int:
        if kind is None:
            return int(self._run(self._query, "SELECT COUNT(*) FROM events", ())[0][0])
        return int(self._run(self._query, "SELECT COUNT(*) FROM events WHERE kind=?", (kind,))[0][0])

    def _query(self, sql: str, args: tuple) -> list[tuple]:
        if self._db is None:
            raise JournalError(f"journal {self.path} is closed")
        return self._db.execute(sql, args).fetchall()

    def close(self) -> None:
        """Write what is deferred, checkpoint and close (idempotent)."""
        try:
            self._run(self._close)
        except JournalError:
            pass
        self._writer.shutdown(wait=True)

    def _close(self) -> None:
        if self._db is None:
            return
        try:
            if self._deferred:
                self._write_deferred_and([])
        except JournalError:
            pass
        try:
            self._db.execute("PRAGMA wal_checkpoint(FULL)")
        except sqlite3.Error:
            pass
        self._db.close()
        self._db = None

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_existing(path: str | Path) -> Journal:
    """Open a journal that must already exist (for ``robustloc replay``)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"journal not found: {p}")
    return Journal(p)
