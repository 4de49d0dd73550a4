"""The service's journal: every accepted measurement, decision and config change.

SQLite in WAL mode with ``synchronous=FULL``: an ``append`` returns only once the row
is durable, and the service appends *before* it acts on the event, so a crash at any
point loses nothing that was accepted. On start the service replays the journal to
rebuild the graph (:func:`robustloc.service.recovery.replay_events`).

Table ``events(seq INTEGER PRIMARY KEY, kind TEXT, vehicle INTEGER, payload TEXT (JSON),
wall REAL)``; kinds: ``config``, ``vehicle``, ``odometry``, ``bearing``, ``update`` (the estimator
ran one update over the events since the previous one), ``plan``, ``mission``, ``control`` (a
vehicle paused by its operator, with when it was taken, the arrival at the service's target it
awaited the step's bearing at, and its telemetry samples of then; or resumed; or a link fact
of what the service left it in), ``origin`` (the world frame's geodetic origin,
the first EKF origin a vehicle sent), ``target`` (a target the service sent a vehicle that no
plan holds: the one where it is, before arming it).
Bursts are group-committed (:meth:`Journal.append_many`: one transaction, one fsync).

The database is written by the journal's own writer *process*
(:mod:`robustloc.service.journal_writer`), which has its own GIL:
:meth:`Journal.append_many_async` sends it a transaction and returns at once, so the
service computes while the disk syncs (and sends nothing before it is done), and the
writer needs nothing from the computing thread to finish. Before each write the journal
keeps the writer off the CPU the caller is running on (``sched_setaffinity``), because
Linux wakes a task on its waker's CPU, behind the computation. :meth:`Journal.defer`
queues rows that may lag (plans, which the journal's earlier events determine) into the
next transaction.
"""

from __future__ import annotations

import collections
import ctypes
import fcntl
import json
import math
import os
import pickle
import select
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robustloc.errors import ConfigError, StorageError
from robustloc.service.journal_writer import HEADER, INSERT, ONE_STATEMENT, SCHEMA, frame, write_all

__all__ = ["KINDS", "SCHEMA", "INSERT", "ONE_STATEMENT", "Journal", "JournalError", "JournalEvent", "Durable",
           "check_journal_path", "check_creatable_dir", "check_single_writer", "make_dir", "open_existing"]

KINDS = ("config", "vehicle", "odometry", "bearing", "update", "plan", "mission", "control", "origin", "target")
WRITER = Path(__file__).with_name("journal_writer.py")
OPEN_TIMEOUT = 30.0     # s for the writer process to start and open the database
CLOSE_TIMEOUT = 30.0    # s for it to checkpoint and exit
#: events one read of :meth:`JournalReads.events` takes at a time: a long journal (72 000
#: steps an hour at 20 Hz, 1.5 KB an event parsed) is never held whole, by the reader nor
#: by the writer process that answers a :class:`Journal`'s query
EVENTS_PAGE = 4096


def _cpu_probe():
    """``sched_getcpu`` from the C library (glibc, musl), or None where there is none."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).sched_getcpu
    except (OSError, AttributeError):
        return None
    fn.restype, fn.argtypes = ctypes.c_int, []
    return fn if fn() >= 0 and hasattr(os, "sched_setaffinity") else None


_sched_getcpu = _cpu_probe()


@dataclass(frozen=True)
class JournalEvent:
    seq: int
    kind: str
    vehicle: int | None
    payload: dict[str, Any]
    wall: float


class JournalError(StorageError):
    """The journal could not make a transaction durable (disk full, I/O error, its writer
    process gone): nothing of that transaction counts as written, and the service must not
    act on it."""


Row = tuple[str, "int | None", str]

#: a row's JSON (sorted keys, no NaN, compact), one encoder made once: json.dumps with
#: these options builds a new JSONEncoder on every call, on the step's critical path
_ROW_JSON = json.JSONEncoder(sort_keys=True, allow_nan=False, separators=(",", ":")).encode


class Durable:
    """One submitted request of a :class:`Journal`: its result once the writer process has
    replied (for a write: its seqs, once durable). Replies are read by whoever waits, in
    request order, so no thread has to be woken to deliver them."""

    __slots__ = ("_journal", "_op", "_rows", "_deferred", "_submitted", "_done", "_value", "_error", "wall")

    def __init__(self, journal: "Journal", op: str, rows: list[Row] | None = None, deferred: list[Row] | None = None,
                 submitted: float = math.nan) -> None:
        self._journal, self._op, self._rows, self._deferred = journal, op, rows, deferred or []
        self._submitted = submitted
        self._done = False
        self._value: Any = None
        self._error: BaseException | None = None
        #: a write's rows' ``wall`` (Unix time, s) once durable; None before, or with no rows
        self.wall: float | None = None

    def done(self) -> bool:
        """Whether the reply is in (reads those already sent, without waiting)."""
        return self._done or self._journal._collect(self, 0.0)

    def result(self, timeout: float | None = None) -> Any:
        """The reply's value; JournalError if the request failed, TimeoutError if no reply
        came within ``timeout`` s (None: wait as long as it takes)."""
        if not self._done and not self._journal._collect(self, timeout):
            raise TimeoutError(f"no reply from the journal writer in {timeout} s")
        if self._error is not None:
            raise self._error
        return self._value


class JournalReads:
    """The reads of a journal (mixed into :class:`Journal` and :class:`JournalReader`;
    each runs its SQL through its own ``_query``)."""

    def events(self, kinds: tuple[str, ...] | None = None) -> Iterator[JournalEvent]:
        """Every durable event in sequence order (optionally only ``kinds``), read
        EVENTS_PAGE at a time (each page its own query, after the last seq read: rows are
        only ever appended, so the pages follow on without a gap or a repeat)."""
        if kinds is not None and not kinds:
            return
        where = "" if kinds is None else f" AND kind IN ({', '.join('?' * len(kinds))})"
        sql = f"SELECT seq, kind, vehicle, payload, wall FROM events WHERE seq > ?{where} ORDER BY seq LIMIT ?"
        after = -(1 << 63)   # below any seq SQLite gives
        while True:
            page = EVENTS_PAGE
            rows = self._query(sql, (after, *(kinds or ()), page))
            for seq, kind, vehicle, payload, wall in rows:
                yield JournalEvent(seq, kind, vehicle, json.loads(payload), wall)
            if len(rows) < page:
                return
            after = rows[-1][0]

    def first(self, kind: str) -> JournalEvent | None:
        """The earliest durable event of ``kind`` (None if there is none)."""
        rows = self._query("SELECT seq, kind, vehicle, payload, wall FROM events WHERE kind=? ORDER BY seq LIMIT 1",
                           (kind,))
        if not rows:
            return None
        seq, kind, vehicle, payload, wall = rows[0]
        return JournalEvent(seq, kind, vehicle, json.loads(payload), wall)

    def empty(self) -> bool:
        """Whether the journal holds no durable event (one row looked up, not counted)."""
        return not self._query("SELECT 1 FROM events LIMIT 1")

    def count(self, kind: str | None = None) -> int:
        if kind is None:
            return int(self._query("SELECT COUNT(*) FROM events")[0][0])
        return int(self._query("SELECT COUNT(*) FROM events WHERE kind=?", (kind,))[0][0])


class Journal(JournalReads):
    """Append-only event log on a real SQLite file (context manager).

    Every database operation runs, in call order, in the journal's writer process, so
    :meth:`append_many_async` can return at once and later calls still land after it.
    ``steer=False`` leaves the writer wherever the OS puts it (for comparisons).
    """

    def __init__(self, path: str | Path, *, steer: bool = True, exclusive: bool = False) -> None:
        self.path = check_journal_path(path)
        self._lock_fd: int | None = None
        self._send_lock = threading.Lock()     # request bytes and the pending queue, in one order
        self._recv_lock = threading.Lock()     # one reader of replies at a time
        self._defer_lock = threading.Lock()
        self._pending: collections.deque[Durable] = collections.deque()
        self._rbuf = bytearray()               # replies read but not yet taken
        self._deferred: list[Row] = []     # rows written at the start of the next transaction
        self._broken: str | None = None    # why the writer process can take no more requests
        self.appended = 0
        self.last_write_ms = math.nan   # the last write: submitted -> durable
        self._cpus = frozenset(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else frozenset()
        self._steer = steer and _sched_getcpu is not None and len(self._cpus) > 1
        self._kept_off: int | None = None   # the CPU the writer is currently kept off
        if exclusive:
            self._lock_fd = _lock_single_writer(self.path)
        try:
            self._start_writer()
        except BaseException:   # a journal that did not open holds no lock
            self._unlock()
            raise

    def _start_writer(self) -> None:
        """Start the writer process and wait until it has opened the database (ConfigError
        if it cannot: a full disk, a read-only folder, no writer in OPEN_TIMEOUT s)."""
        try:
            self._proc = subprocess.Popen([sys.executable, "-I", "-S", str(WRITER), str(self.path)],
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)
        except OSError as exc:
            raise ConfigError(f"cannot start the journal writer for {self.path}: {exc}") from exc
        self._wfd, self._rfd = self._proc.stdin.fileno(), self._proc.stdout.fileno()
        opened = Durable(self, "open")
        self._pending.append(opened)
        try:
            opened.result(OPEN_TIMEOUT)
        except (JournalError, TimeoutError) as exc:
            self._stop_process()
            raise ConfigError(str(exc) if isinstance(exc, JournalError) else
                              f"journal writer for {self.path} did not start in {OPEN_TIMEOUT:.0f} s") from exc

    # -- the writer process -----------------------------------------------------------
    def _request(self, message: tuple, durable: Durable) -> Durable:
        data = frame(message)
        with self._send_lock:
            if self._broken is not None:
                raise JournalError(self._broken)
            if self._steer and message[0] == "write":
                self._keep_writer_off_this_cpu()
            self._pending.append(durable)
            try:
                write_all(self._wfd, data)
            except OSError as exc:   # the writer is gone: whoever reads next sees its EOF
                self._pending.pop()
                self._broken = self._broken or f"journal writer for {self.path} is gone ({exc})"
                raise JournalError(self._broken) from exc
        return durable

    def _keep_writer_off_this_cpu(self) -> None:
        """Let the writer run anywhere but here: woken by this thread, Linux would queue
        it on this CPU behind the computation (``benchmarks/floor.py``: durable 2.9 ms
        into 2.5 ms of Python, against 1.5 ms kept off). One syscall, only when this
        thread has moved to another CPU since the last write."""
        cpu = _sched_getcpu()
        if cpu == self._kept_off or cpu < 0:
            return
        try:
            os.sched_setaffinity(self._proc.pid, self._cpus - {cpu})
            self._kept_off = cpu
        except OSError:   # not allowed here (a cpuset, a sandbox) or the writer is gone
            self._steer = False

    def _collect(self, target: Durable, timeout: float | None) -> bool:
        """Read replies, in order, until ``target`` has its own; False if ``timeout`` s
        (None: no limit) passed first."""
        deadline = None if timeout is None else time.monotonic() + timeout
        if not self._recv_lock.acquire(timeout=-1 if timeout is None else max(timeout, 0.0)):
            return target._done
        try:
            while not target._done:
                if not self._pending:   # only once the writer is gone
                    self._resolve(target, ("err", self._broken or f"journal writer for {self.path}: reply lost"))
                    break
                if deadline is not None and not self._buffered_end():
                    left = deadline - time.monotonic()
                    if not select.select([self._rfd], [], [], max(left, 0.0))[0]:
                        return False
                reply = self._read_reply()
                if reply is None:   # EOF: the writer is gone, every pending request failed
                    code = self._proc.poll()
                    self._fail(f"journal writer for {self.path} exited" + ("" if code is None else f" (code {code})"))
                else:
                    self._resolve(self._pending.popleft(), reply)
        finally:
            self._recv_lock.release()
        return True

    def _read_reply(self) -> tuple | None:
        """The next reply (one ``os.read`` when it is already in), None at EOF."""
        buf = self._rbuf
        while True:
            if end := self._buffered_end():
                reply = pickle.loads(buf[HEADER.size:end])
                del buf[:end]
                return reply
            try:
                chunk = os.read(self._rfd, 1 << 16)
            except OSError:
                return None
            if not chunk:
                return None
            buf += chunk

    def _buffered_end(self) -> int:
        """The end of the first whole reply in the read buffer, or 0 if there is none yet."""
        if len(self._rbuf) < HEADER.size:
            return 0
        end = HEADER.size + HEADER.unpack_from(self._rbuf)[0]
        return end if len(self._rbuf) >= end else 0

    def _fail(self, why: str) -> None:
        """The writer can take no more requests: every one still pending fails with ``why``."""
        if self._broken is None:
            self._broken = why
        for d in list(self._pending):
            if not d._done:
                self._resolve(d, ("err", why))
        self._pending.clear()

    def _resolve(self, d: Durable, reply: tuple) -> None:
        d._done = True
        if reply[0] != "ok":
            d._error = JournalError(reply[1])
            if d._deferred:
                with self._defer_lock:   # not written: still owed, ahead of what came since
                    self._deferred = d._deferred + self._deferred
            return
        value, t_done = reply[1], reply[2]
        if d._op == "write":   # value: (the seq of the transaction's last row, its wall), None if it had none
            n = len(d._rows or [])
            self.appended += len(d._deferred) + n
            self.last_write_ms = 1e3 * (t_done - d._submitted)
            last, d.wall = value if value is not None else (None, None)
            value = list(range(last - n + 1, last + 1)) if n else []
        d._value = value

    # -- writing -------------------------------------------------------------------------
    @staticmethod
    def _row(kind: str, vehicle: int | None, payload: dict[str, Any]) -> Row:
        if kind not in KINDS:
            raise ValueError(f"unknown journal kind {kind!r}")
        return (kind, vehicle, _ROW_JSON(payload))

    def append(self, kind: str, payload: dict[str, Any], vehicle: int | None = None) -> int:
        """Write one event durably and return its sequence number."""
        return self.append_many([(kind, vehicle, payload)])[0]

    def append_many(self, items: list[tuple[str, int | None, dict[str, Any]]]) -> list[int]:
        """Write ``(kind, vehicle, payload)`` events in one durable transaction; their seqs."""
        return self.append_many_async(items).result()

    def append_many_async(self, items: list[tuple[str, int | None, dict[str, Any]]]) -> Durable:
        """Send ``items`` (one transaction, after the deferred rows) to the writer process and
        return at once: a :class:`Durable` whose ``result()`` is their seqs once they are
        durable (JournalError if they cannot be), and whose ``wall`` is then the Unix time
        the journal stamped them with. The caller computes meanwhile and must not
        act on the events before it has the result."""
        rows = [self._row(*item) for item in items]
        with self._defer_lock:
            deferred, self._deferred = self._deferred, []
        try:
            return self._request(("write", deferred + rows), Durable(self, "write", rows, deferred,
                                                                     time.perf_counter()))
        except BaseException:
            if deferred:
                with self._defer_lock:
                    self._deferred = deferred + self._deferred
            raise

    def defer(self, items: list[tuple[str, int | None, dict[str, Any]]]) -> None:
        """Queue events that need not be durable before anyone acts on them (they can be
        recomputed from earlier events, like the plans of a step); they lead the next
        transaction sent, or are written by :meth:`flush_deferred` / :meth:`close` (so
        defer only what follows everything already submitted)."""
        rows = [self._row(*item) for item in items]
        with self._defer_lock:   # the caller is on its critical path: no request here
            self._deferred = self._deferred + rows

    @property
    def deferred(self) -> int:
        return len(self._deferred)

    def flush_deferred(self) -> None:
        """Make deferred events durable now (one transaction), if there are any."""
        if self._deferred:
            self.append_many([])

    # -- reading -------------------------------------------------------------------------
    def _query(self, sql: str, args: tuple = ()) -> list[tuple]:
        """Run one SQL statement in the writer process, after everything sent before."""
        return self._request(("query", sql, args), Durable(self, "query")).result()

    def close(self) -> None:
        """Write what is deferred, checkpoint and close; the writer process exits
        (idempotent). A failed write of the deferred rows is not raised: they are plans,
        which the next start recomputes (``restore.replanned``)."""
        if self._broken is None:
            try:
                self.flush_deferred()
            except JournalError:
                pass
            try:
                self._request(("close",), Durable(self, "close")).result(CLOSE_TIMEOUT)
            except (JournalError, TimeoutError):
                pass
            self._fail(f"journal {self.path} is closed")
        self._stop_process()
        self._unlock()

    def _unlock(self) -> None:
        """Release the single-writer lock, if this journal holds it (idempotent)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def write_waiting_s(self) -> float | None:
        """How long, s, the oldest write sent to the writer process has waited for its reply
        (None when none waits). Safe from any thread: it only reads. A write waits a few ms;
        one waiting for seconds means the writer (or its disk) is stalled."""
        try:
            oldest = next((d._submitted for d in list(self._pending) if d._op == "write" and not d._done), None)
        except RuntimeError:   # the deque changed while it was copied: ask again next time
            return None
        return None if oldest is None else time.perf_counter() - oldest

    @property
    def writer_pid(self) -> int:
        """The writer process's pid (its memory is the service's too: ``benchmarks/ingest.py``)."""
        return self._proc.pid

    def _stop_process(self) -> None:
        for f in (self._proc.stdin, self._proc.stdout):
            try:
                f.close()
            except OSError:
                pass
        try:
            self._proc.wait(CLOSE_TIMEOUT)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_journal_path(path: str | Path) -> Path:
    """``path`` as a Path if a journal can be made there (ConfigError otherwise); creates nothing."""
    p = Path(path)
    try:
        if p.is_dir():
            raise ConfigError(f"journal path {p} is a directory")
        if not p.parent.exists():
            raise ConfigError(f"journal directory {p.parent} does not exist")
    except OSError as exc:   # a folder on the way this user may not search
        raise ConfigError(f"cannot use the journal path {p}: {exc.strerror or exc}") from exc
    return p


def check_creatable_dir(path: str | Path, what: str) -> Path:
    """``path`` as a Path if it is a writable directory or could be made as one (its
    nearest existing ancestor is a writable directory); ConfigError naming ``what``
    otherwise. Creates nothing: for output folders checked before anything is written."""
    path = Path(path)
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir() or not os.access(p, os.W_OK | os.X_OK):
        raise ConfigError(f"cannot create the {what} {path}: {p} is in the way (not a writable directory)")
    return path


def make_dir(path: str | Path, what: str) -> Path:
    """Create the directory ``path`` (and its parents) if missing; ConfigError naming
    ``what`` if it cannot be (``/proc/x``, a read-only or full file system)."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the {what} {path}: {exc.strerror or exc}") from exc
    return path


def check_single_writer(path: str | Path) -> None:
    """Raise JournalError if another process holds the single-writer lock of the journal
    at ``path`` (see :func:`_lock_single_writer`); creates and writes nothing, so a
    service can refuse to start before it touches the disk."""
    lock = Path(str(path) + ".lock")
    try:
        fd = os.open(lock, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return
    except OSError as exc:
        raise ConfigError(f"cannot open the journal's lock file {lock}: {exc.strerror}") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise JournalError(_in_use(path, fd)) from None
    except OSError as exc:   # a file system without locks (ENOLCK)
        raise ConfigError(f"cannot lock the journal's lock file {lock}: {exc.strerror or exc}") from exc
    finally:
        os.close(fd)   # closing drops a lock this probe took


def _in_use(path: str | Path, fd: int) -> str:
    try:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
    except OSError:
        holder = "?"
    return f"journal {path} is in use by another service (pid {holder}): one writer at a time"


def _lock_single_writer(path: Path) -> int:
    """Take the journal's single-writer lock: ``flock`` on the sidecar ``<journal>.lock``,
    held for the life of this process (the kernel drops it when the process dies, SIGKILL
    included), so a second service on the same journal fails before it writes anything.
    The lock file names the holder's pid. Returns the lock's file descriptor."""
    lock = Path(str(path) + ".lock")
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    except OSError as exc:
        raise ConfigError(f"cannot open the journal's lock file {lock}: {exc.strerror or exc}") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        why = _in_use(path, fd)
        os.close(fd)
        raise JournalError(why) from None
    except OSError as exc:   # a file system without locks (ENOLCK)
        os.close(fd)
        raise ConfigError(f"cannot lock the journal's lock file {lock}: {exc.strerror or exc}") from exc
    holder = f"{os.getpid()}\n".encode()
    try:   # written, then cut to length: a failed write leaves the previous holder's pid
        os.pwrite(fd, holder, 0)
        os.ftruncate(fd, len(holder))
    except OSError as exc:   # a full disk (ENOSPC), an I/O error
        os.close(fd)   # and the lock with it
        raise ConfigError(f"cannot write the journal's lock file {lock}: {exc.strerror or exc}") from exc
    return fd


class JournalReader(JournalReads):
    """A journal opened read-only (``robustloc replay``, ``export``): one SQLite connection
    with ``mode=ro``, no writer process, nothing ever written to the file; the same reads
    as :class:`Journal`. An empty or non-journal file is a ConfigError, the file untouched.

    SQLite's ``mode=ro`` on a WAL journal makes a ``-shm`` beside it when there is none: in
    a read-only folder it cannot, and the open fails (SQLITE_CANTOPEN). Without a
    ``-wal`` (or ``-journal``) beside it every committed row is in the file itself, so it
    is then read with ``immutable=1`` (no ``-shm``, no locks, no change detection: safe
    while nothing writes it, and a writer in WAL mode keeps a ``-wal`` while it is open).
    With a ``-wal`` there, ``immutable`` would ignore the rows in it: one line says so."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise ConfigError(f"journal not found: {self.path}")
        uri = f"{self.path.resolve().as_uri()}?mode=ro"
        try:
            self._db, tables = _open_read_only(uri)
        except sqlite3.Error as exc:
            if _sqlite_code(exc) not in (sqlite3.SQLITE_CANTOPEN, sqlite3.SQLITE_READONLY):
                raise _unreadable(self.path, exc) from exc
            log_file = next((f for f in (Path(f"{self.path}-wal"), Path(f"{self.path}-journal"))
                             if os.path.lexists(f)), None)
            if log_file is not None:
                if os.access(self.path.parent, os.W_OK):   # not for want of a writable folder
                    raise _unreadable(self.path, exc) from exc
                what = ("a write-ahead log ({}) that needs its -shm" if log_file.name.endswith("-wal")
                        else "an unfinished transaction ({}) to roll back").format(log_file.name)
                raise ConfigError(f"cannot read journal {self.path}: its folder is read-only and the journal has "
                                  f"{what}; copy both to a writable folder and read the copy there") from exc
            try:
                self._db, tables = _open_read_only(uri + "&immutable=1")
            except sqlite3.Error as again:
                raise _unreadable(self.path, again) from again
        if "events" not in tables:
            self._db.close()
            raise ConfigError(f"{self.path} is not a robustloc journal: "
                              f"{'an empty file' if self.path.stat().st_size == 0 else 'it has no events table'}")

    def _query(self, sql: str, args: tuple = ()) -> list[tuple]:
        try:
            return self._db.execute(sql, args).fetchall()
        except sqlite3.Error as exc:
            raise ConfigError(f"cannot read journal {self.path}: {exc}") from exc

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "JournalReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _open_read_only(uri: str) -> tuple[sqlite3.Connection, set[str]]:
    """A read-only connection to ``uri`` and the database's table names: SQLite opens the
    file at the first statement, so a file it cannot open or read raises here."""
    db = sqlite3.connect(uri, uri=True)
    try:
        return db, {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except BaseException:
        db.close()
        raise


def _sqlite_code(exc: sqlite3.Error) -> int | None:
    """The primary SQLite result code of ``exc`` (SQLITE_CANTOPEN for
    SQLITE_CANTOPEN_ISDIR...), None when SQLite gave none."""
    code = getattr(exc, "sqlite_errorcode", None)
    return None if code is None else code & 0xFF


def _unreadable(path: Path, exc: sqlite3.Error) -> ConfigError:
    """The one line for a journal SQLite refused to read: "not a robustloc journal" only
    for a file that is no SQLite database at all."""
    if _sqlite_code(exc) == sqlite3.SQLITE_NOTADB:
        return ConfigError(f"{path} is not a robustloc journal: {exc}")
    return ConfigError(f"cannot read journal {path}: {exc}")


def open_existing(path: str | Path) -> JournalReader:
    """Open a journal that must already exist, read-only (for ``robustloc replay``, ``export``)."""
    return JournalReader(path)
