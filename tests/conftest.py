"""Shared pytest helpers: free ports, waiting on conditions, a pair of real Zenoh sessions.

- ``free_port(kind="tcp")``: an unused 127.0.0.1 port (tcp or udp).
- ``wait_until(predicate, timeout)``: poll a condition with a deadline (no fixed sleeps).
- ``query_json(session, key, payload)``: a Zenoh get with a JSON payload, its first reply decoded.
- ``zenoh_pair`` fixture: two real Zenoh peer sessions connected over
  ``tcp/127.0.0.1:<free port>`` with multicast scouting off; yields a ``ZenohPair``
  (``.a`` listens, ``.b`` connects, ``.endpoint`` is the locator).
- ``zenoh_session`` fixture: one in-process session with no endpoints.
- ``--nightly`` (or ``ROBUSTLOC_NIGHTLY=1``): longer fuzz and soak runs; ``nightly`` fixture.
- ``--cpu-durations=N``: the N tests of most CPU (the process that ran each, its threads and
  waited-for children; pytest-xdist's workers' too) and each file's total (docs/testing.md).
- the order files are handed to pytest-xdist's workers (``--dist loadfile`` with
  ``--no-loadscope-reorder``, as ``make test`` runs): FIRST, then most tests first.
- ``sigint_not_ignored()``: children started inside take SIGINT as a terminal's Ctrl-C,
  even where this process inherited it ignored (a background job of a script).
- ``tmpfs(path, size)``: a real tmpfs mounted at ``path`` (a small or full disk); skips where
  mounts cannot be made. ``read_only_folder`` fixture: a folder to fill, then ``freeze()``
  to make it really read-only (a tmpfs remounted ro as root, ``chmod 0555`` otherwise).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

import robustloc  # noqa: F401  (first: one BLAS thread, before any test module loads numpy)
from robustloc.bridges.zenoh_session import ZenohSettings, make_config


def free_port(kind: str = "tcp") -> int:
    """An unused port on 127.0.0.1 (``kind`` "tcp" or "udp")."""
    sock_type = socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, sock_type) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RecordedQuery:
    """A query object as the service's worker answers it (reply or reply_err, then drop),
    handed to ``Service.requests.put`` in process: each reply noted in ``replies`` as (``i``,
    its JSON body)."""

    def __init__(self, replies: list, i: int) -> None:
        self.replies, self.i = replies, i

    def reply(self, _key, payload, encoding=None) -> None:   # (zenoh's encoding: the service's JSON)
        self.replies.append((self.i, json.loads(payload)))

    def reply_err(self, payload, encoding=None) -> None:
        self.replies.append((self.i, json.loads(payload)))

    def drop(self) -> None:
        pass


def wait_until(predicate: Callable[[], Any], timeout: float = 5.0, interval: float = 0.01) -> Any:
    """Return the first truthy ``predicate()`` value within ``timeout`` s, else the last (falsy) one."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)


def wait_progressing(count: Callable[[], float], target: float, stall: float = 60.0, interval: float = 0.05) -> bool:
    """Wait until ``count()`` reaches ``target``, for as long as it keeps rising: False once it
    has not risen for ``stall`` s (work that a loaded machine slows but that must not stop)."""
    last, moved = count(), time.monotonic()
    while last < target:
        time.sleep(interval)
        now = count()
        if now > last:
            last, moved = now, time.monotonic()
        elif time.monotonic() - moved > stall:
            return False
    return True


def pipe_so_far(pipe) -> str:
    """What a child process has written to ``pipe`` so far, without waiting for more (for an
    assertion's message: a blocking read of a live child's stderr would hang the test)."""
    if pipe is None:
        return ""
    os.set_blocking(pipe.fileno(), False)
    try:
        data = pipe.read()
    except (BlockingIOError, ValueError):
        data = None
    return (data or b"").decode(errors="replace")


def query_json(session: zenoh.Session, key: str, payload: dict | None = None, timeout: float = 5.0) -> dict:
    """The first good reply of a Zenoh get on ``key`` (with a JSON ``payload``), decoded from JSON.

    A get that ends with no reply reached no queryable (the session has not yet learnt of a
    service started a moment before, as ``robustloc client`` also meets; or its link is down)
    or lost its link on the way: it is sent again, for up to REACH_TIMEOUT s. So is a read (no
    payload) that Zenoh timed out: reading twice changes nothing. A write that Zenoh timed out
    may have reached the service and is not repeated (a command must not be given twice).
    Fails saying what the gets met: no reply (with the session's peer or without one), Zenoh's
    timeout, or an error reply."""
    kwargs = {} if payload is None else {"payload": json.dumps(payload).encode()}
    start = time.monotonic()
    deadline = start + max(timeout, REACH_TIMEOUT)
    met: dict[str, int] = {}
    while True:
        sent = time.monotonic()
        replies = list(session.get(key, timeout=timeout, **kwargs))
        took = time.monotonic() - sent
        good = next((r.ok for r in replies if r.ok is not None), None)
        if good is not None:
            return json.loads(good.payload.to_bytes())
        errors = [r.err.payload.to_bytes().decode(errors="replace") for r in replies if r.err is not None]
        if not errors:
            outcome = "no reply, " + ("with a peer" if list(session.info.peers_zid()) else "no peer")
        else:
            outcome = "Zenoh's timeout" if errors == ["Timeout"] else f"error reply {errors[0][:300]!r}"
        met[outcome] = met.get(outcome, 0) + 1
        if (errors and not (payload is None and outcome == "Zenoh's timeout")) or time.monotonic() >= deadline:
            break
        time.sleep(0.05)
    total, gets = sum(met.values()), ", ".join(f"{n} {outcome}" for outcome, n in met.items())
    raise AssertionError(f"no reply on {key}: {total} get{'s' * (total != 1)} in {time.monotonic() - start:.1f} s "
                         f"({gets}; the last ended {took:.2f} s after it was sent)")


#: s a test's get is sent again while it ends with no reply, or a read with Zenoh's timeout (query_json)
REACH_TIMEOUT = 20.0


def wait_service_reachable(session: zenoh.Session, prefix: str = "robustloc", timeout: float = 30.0,
                           names: tuple[str, ...] = ("state",)) -> None:
    """Until a read of each of the service's queryables ``names`` (its state by default)
    answers over ``session``: a client's session learns of a service's new queryables
    asynchronously, each on its own, and a get before that gets no reply."""
    for name in names:
        key = f"{prefix}/service/{name}"
        assert wait_until(lambda key=key: [r for r in session.get(key, timeout=2.0) if r.ok], timeout), \
            f"no reply on {key}"


@contextlib.contextmanager
def worker_held(svc: Any, hold: float = 30.0) -> Iterator[None]:
    """A running Service's worker held inside a long step (its periodic tick blocks, as in a
    long estimator update) from entry until exit (at most ``hold`` s): what the Zenoh
    callbacks do on their own, before the worker's turn, is then what a test sees."""
    busy, release = threading.Event(), threading.Event()
    tick = svc.core.tick

    def long_step(now: float) -> None:
        busy.set()
        release.wait(hold)
        tick(now)

    svc.core.tick = long_step
    assert busy.wait(5), "the worker did not reach its tick"
    try:
        yield
    finally:
        release.set()


@contextlib.contextmanager
def sigint_not_ignored() -> Iterator[None]:
    """Children started inside take SIGINT as from a terminal's Ctrl-C (Python's
    KeyboardInterrupt), even where this process inherited it ignored: a background job of a
    non-interactive shell (``make test &`` in a script) ignores SIGINT, so do its children,
    and Python then installs no KeyboardInterrupt. A handler, unlike SIG_IGN, is not
    inherited across exec (the child starts with SIGINT's default)."""
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def station_command(station, command: int, *params: float) -> None:
    """A ground station's COMMAND_LONG to vehicle 1 over its own link (a pymavlink
    connection), sent again until the vehicle acknowledges it accepted."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    args = list(params) + [0.0] * (7 - len(params))
    while station.recv_match(type="COMMAND_ACK", blocking=False) is not None:
        pass   # an earlier command's late acks (of a retry) are not this one's
    for _ in range(5):
        station.mav.command_long_send(1, 1, command, 0, *args)
        ack = station.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
        if ack is not None and ack.command == command and ack.result == mavlink2.MAV_RESULT_ACCEPTED:
            return
    raise AssertionError(f"the rover did not accept command {command}")


def journal_mission_state(journal) -> str | None:
    """The last mission state in a journal file, read-only beside the service writing it."""
    if not os.path.exists(journal):
        return None
    try:
        with sqlite3.connect(f"file:{journal}?mode=ro", uri=True, timeout=1.0) as db:
            row = db.execute("SELECT payload FROM events WHERE kind='mission' ORDER BY seq DESC LIMIT 1").fetchone()
    except sqlite3.Error:
        return None
    return json.loads(row[0])["state"] if row else None


def journal_event_count(journal, kind: str) -> int:
    """How many events of ``kind`` a journal file holds, read-only beside the service writing it."""
    if not os.path.exists(journal):
        return 0
    try:
        with sqlite3.connect(f"file:{journal}?mode=ro", uri=True, timeout=1.0) as db:
            return db.execute("SELECT COUNT(*) FROM events WHERE kind=?", (kind,)).fetchone()[0]
    except sqlite3.Error:
        return 0


def listening_ports(pid: int | None = None) -> set[int]:
    """The TCP ports in LISTEN (IPv4 and IPv6) on this host, or only process ``pid``'s."""
    inodes = None
    if pid is not None:
        inodes = set()
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:   # closed meanwhile
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as fh:
            next(fh)
            for line in fh:
                f = line.split()
                if f[3] == "0A" and (inodes is None or f[9] in inodes):   # st LISTEN
                    ports.add(int(f[1].rsplit(":", 1)[1], 16))
    return ports


def zenoh_config(listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> zenoh.Config:
    """Peer-mode config, multicast scouting off, explicit endpoints only: robustloc's own
    (bridges.zenoh_session.make_config)."""
    return make_config(ZenohSettings(listen=tuple(listen), connect=tuple(connect)))


@dataclass
class ZenohPair:
    a: zenoh.Session  # listens on endpoint
    b: zenoh.Session  # connects to endpoint
    endpoint: str


def open_zenoh_pair(timeout: float = 10.0) -> ZenohPair:
    """Open two connected sessions; retries with a new port if the first is taken."""
    last_error: Exception | None = None
    for _ in range(3):
        endpoint = f"tcp/127.0.0.1:{free_port('tcp')}"
        try:
            a = zenoh.open(zenoh_config(listen=(endpoint,)))
        except zenoh.ZError as exc:  # port grabbed between free_port() and bind
            last_error = exc
            continue
        b = zenoh.open(zenoh_config(connect=(endpoint,)))
        if wait_until(lambda: list(b.info.peers_zid()) and list(a.info.peers_zid()), timeout):
            return ZenohPair(a, b, endpoint)
        b.close()
        a.close()
        last_error = TimeoutError(f"zenoh sessions did not connect over {endpoint} within {timeout} s")
    raise RuntimeError(f"cannot open a zenoh pair: {last_error}")


@pytest.fixture
def zenoh_pair() -> Iterator[ZenohPair]:
    pair = open_zenoh_pair()
    try:
        yield pair
    finally:
        pair.b.close()
        pair.a.close()


@pytest.fixture
def zenoh_session() -> Iterator[zenoh.Session]:
    session = zenoh.open(zenoh_config())
    try:
        yield session
    finally:
        session.close()


#: files of a few long tests, longest first (their slowest tests 14-39 s each in `make test`
#: on two cores, 2026-12-17). pytest-xdist's loadfile hands out the files with the most tests
#: first, so these came last, and one worker ran the last of them while the other had no
#: file left. They go first; the rest follow in xdist's order, most tests first, and the
#: files of one or two short tests fill the end. Not the soak (test_soak.py): it bounds the
#: service's latency, and beside the backlog's floods and two CPU hogs its p99 went from
#: 80 ms to 1.5 s (2026-12-17); at the end it runs beside short files, as before.
FIRST = ("test_faults_link.py", "test_fuzz_service.py", "test_memory.py", "test_backlog.py",
         "test_multihost.py", "test_faults_kill.py")


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    """Each file's tests kept together and in their order, the files in FIRST's order, then
    by their number of tests, most first (the order every worker collects alike)."""
    counts: dict[str, int] = {}
    for item in items:
        counts[item.path.name] = counts.get(item.path.name, 0) + 1

    def rank(item: pytest.Item) -> tuple[int, int]:
        name = item.path.name
        return (FIRST.index(name), 0) if name in FIRST else (len(FIRST), -counts[name])

    items.sort(key=rank)   # stable: within a file, and between files of one count, as collected


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--nightly", action="store_true", default=False,
                     help="longer fuzz and soak runs (same as ROBUSTLOC_NIGHTLY=1)")
    parser.addoption("--cpu-durations", type=int, default=None, metavar="N",
                     help="list the N tests of most CPU time (setup + call + teardown, this process and "
                          "the children it waited for) and each file's total; 0: every file, no tests")


_CPU: dict[str, float] = {}
_CPU_KEY = pytest.StashKey[float]()


def _cpu_now() -> float:
    """CPU s of this process (all threads) and of the children it has waited for."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _timed_phase(item: pytest.Item):
    if item.config.getoption("--cpu-durations") is None:
        yield
        return
    start = _cpu_now()
    yield
    item.stash[_CPU_KEY] = _cpu_now() - start


pytest_runtest_setup = pytest.hookimpl(hookwrapper=True)(_timed_phase)
pytest_runtest_call = pytest.hookimpl(hookwrapper=True)(_timed_phase)
pytest_runtest_teardown = pytest.hookimpl(hookwrapper=True)(_timed_phase)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    outcome = yield
    cpu = item.stash.get(_CPU_KEY, None)
    if cpu is not None:          # on the report: it reaches pytest-xdist's controller too
        outcome.get_result().user_properties.append(("cpu_s", cpu))
        del item.stash[_CPU_KEY]


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    for key, value in report.user_properties:
        if key == "cpu_s":
            _CPU[report.nodeid] = _CPU.get(report.nodeid, 0.0) + value


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    n = config.getoption("--cpu-durations")
    if n is None or not _CPU or hasattr(config, "workerinput"):
        return
    write = terminalreporter.write_line
    files: dict[str, list[float]] = {}
    for nodeid, cpu in _CPU.items():
        files.setdefault(nodeid.split("::")[0], []).append(cpu)
    terminalreporter.section("CPU s per file (setup + call + teardown)")
    for path, cpus in sorted(files.items(), key=lambda kv: -sum(kv[1])):
        write(f"{sum(cpus):8.2f} s  {len(cpus):4d} tests  {path}")
    write(f"{sum(_CPU.values()):8.2f} s  {len(_CPU):4d} tests  in all")
    if n:
        terminalreporter.section(f"the {n} tests of most CPU")
        for nodeid, cpu in sorted(_CPU.items(), key=lambda kv: -kv[1])[:n]:
            write(f"{cpu:8.2f} s  {nodeid}")


@pytest.fixture
def nightly(request: pytest.FixtureRequest) -> bool:
    """True for the long (nightly-style) runs of the fuzz and soak tests."""
    return bool(request.config.getoption("--nightly")) or os.environ.get("ROBUSTLOC_NIGHTLY", "") not in ("", "0")


def _mount(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["mount", *args], capture_output=True, text=True, timeout=30, check=False)


@contextlib.contextmanager
def tmpfs(path: Path, size: str = "1m") -> Iterator[Path]:
    """A real tmpfs of ``size`` mounted at ``path`` (made if missing), unmounted after: a
    small disk a test can fill, or remount read-only. Skips the test where a mount cannot
    be made (not root, no CAP_SYS_ADMIN in a container)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    path.mkdir(parents=True, exist_ok=True)
    run = _mount("-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path))
    if run.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {run.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=30, check=False)


def fill_disk(folder: Path, leave: int = 0) -> Path:
    """Fill the file system of ``folder`` with one file (returned), then give back ``leave``
    bytes of it: a disk with (about) that much free."""
    filler = folder / "filler"
    chunk = b"\0" * 65536
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(chunk)
        except OSError as exc:
            if exc.errno != errno.ENOSPC:
                raise
    if leave:
        os.truncate(filler, max(filler.stat().st_size - leave, 0))
    return filler


class ReadOnlyFolder:
    """A folder a test fills, then makes really read-only with :meth:`freeze`."""

    def __init__(self, path: Path, mounted: bool) -> None:
        self.path, self._mounted = path, mounted

    def freeze(self) -> None:
        if self._mounted:
            run = _mount("-o", "remount,ro", str(self.path))
            assert run.returncode == 0, run.stderr
        else:
            self.path.chmod(0o555)
        if os.access(self.path, os.W_OK):
            pytest.skip(f"cannot make {self.path} read-only here")

    def thaw(self) -> None:
        if not self._mounted:
            self.path.chmod(0o755)


@pytest.fixture
def read_only_folder(tmp_path: Path) -> Iterator[ReadOnlyFolder]:
    """A folder made really read-only on :meth:`ReadOnlyFolder.freeze`: as root a tmpfs
    remounted ro (root writes through ``chmod``; skipped where it cannot mount), otherwise
    a folder chmod 0555."""
    path = tmp_path / "ro"
    if os.geteuid() == 0:
        with tmpfs(path) as mounted:
            yield ReadOnlyFolder(mounted, mounted=True)
    else:
        path.mkdir()
        folder = ReadOnlyFolder(path, mounted=False)
        try:
            yield folder
        finally:
            folder.thaw()
