"""The service's journal: every accepted measurement, decision and config change.

SQLite in WAL mode with ``synchronous=FULL``: an ``append`` returns only once the row
is durable, and the service appends *before* it acts on the event, so a crash at any
point loses nothing that was accepted. On start the service replays the journal to
rebuild the graph (:func:`robustloc.service.core.replay_events`).

Table ``events(seq INTEGER PRIMARY KEY, kind TEXT, vehicle INTEGER, payload TEXT (JSON),
wall REAL)``; kinds: ``config``, ``vehicle``, ``odometry``, ``bearing``, ``update`` (the estimator
ran one update over the events since the previous one), ``plan``, ``mission``.
Bursts are group-committed (:meth:`Journal.append_many`: one transaction, one fsync).
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robustloc.errors import ConfigError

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


class Journal:
    """Append-only event log on a real SQLite file (context manager)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise ConfigError(f"journal path {self.path} is a directory")
        if not self.path.parent.exists():
            raise ConfigError(f"journal directory {self.path.parent} does not exist")
        try:
            self._db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(SCHEMA)
        except sqlite3.Error as exc:
            raise ConfigError(f"cannot open journal {self.path}: {exc}") from exc
        self._lock = threading.Lock()
        self.appended = 0

    def append(self, kind: str, payload: dict[str, Any], vehicle: int | None = None) -> int:
        """Write one event durably and return its sequence number."""
        if kind not in KINDS:
            raise ValueError(f"unknown journal kind {kind!r}")
        text = json.dumps(payload, sort_keys=True, allow_nan=False, separators=(",", ":"))
        with self._lock:
            cur = self._db.execute("INSERT INTO events(kind, vehicle, payload, wall) VALUES (?, ?, ?, ?)",
                                   (kind, vehicle, text, time.time()))
            self.appended += 1
            return int(cur.lastrowid)

    def append_many(self, items: list[tuple[str, int | None, dict[str, Any]]]) -> list[int]:
        """Write ``(kind, vehicle, payload)`` events in one durable transaction; their seqs."""
        rows = []
        for kind, vehicle, payload in items:
            if kind not in KINDS:
                raise ValueError(f"unknown journal kind {kind!r}")
            rows.append((kind, vehicle, json.dumps(payload, sort_keys=True, allow_nan=False, separators=(",", ":"))))
        now = time.time()
        seqs = []
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for kind, vehicle, text in rows:
                    cur = self._db.execute("INSERT INTO events(kind, vehicle, payload, wall) VALUES (?, ?, ?, ?)",
                                           (kind, vehicle, text, now))
                    seqs.append(int(cur.lastrowid))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self.appended += len(rows)
        return seqs

    def events(self, kinds: tuple[str, ...] | None = None) -> Iterator[JournalEvent]:
        """Every event in sequence order (optionally only ``kinds``)."""
        with self._lock:
            rows = self._db.execute("SELECT seq, kind, vehicle, payload, wall FROM events ORDER BY seq").fetchall()
        for seq, kind, vehicle, payload, wall in rows:
            if kinds is None or kind in kinds:
                yield JournalEvent(seq, kind, vehicle, json.loads(payload), wall)

    def count(self, kind: str | None = None) -> int:
        with self._lock:
            if kind is None:
                return int(self._db.execute("SELECT COUNT(*) FROM events").fetchone()[0])
            return int(self._db.execute("SELECT COUNT(*) FROM events WHERE kind=?", (kind,)).fetchone()[0])

    def close(self) -> None:
        with self._lock:
            try:
                self._db.execute("PRAGMA wal_checkpoint(FULL)")
            except sqlite3.Error:
                pass
            self._db.close()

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
