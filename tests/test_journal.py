"""service/journal.py and the write-ahead path of the core: the transaction that makes a
step durable runs in the journal's writer process while the core computes; the plans are
deferred and recomputed on restore when a crash lost them. Real SQLite files and the real
writer process throughout; a failing disk is SQLite refusing writes for real (``PRAGMA
query_only``, or ``max_page_count`` at the file's size: SQLITE_FULL), a dead writer is a
killed process."""

from __future__ import annotations

import math
import os
import signal
import threading
import shutil
import subprocess
import sys
import sqlite3
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from robustloc.bridges.messages import Bearing, Plan
from robustloc.service.config import ServiceConfig
from conftest import open_zenoh_pair, wait_until
from robustloc.service.core import ServiceCore
from robustloc.service.recovery import journaled_estimator_config, replay_events
from robustloc.service.daemon import WATCHDOG, Service
from robustloc.service.journal import Journal, JournalError
from test_fuzz_service import FakeOutputs


def _durable(path: Path) -> list[tuple[str, int | None]]:
    """(kind, vehicle) of every row another connection can read (what a crash keeps)."""
    with sqlite3.connect(str(path)) as db:
        return db.execute("SELECT kind, vehicle FROM events ORDER BY seq").fetchall()


def test_async_write_is_durable_when_done_and_keeps_call_order(tmp_path):
    with Journal(tmp_path / "j.db") as j:
        fut = j.append_many_async([("bearing", 1, {"k": 0}), ("update", None, {"bearings": 1})])
        seq = j.append("mission", {"state": "running"})   # submitted after: lands after
        seqs = fut.result(timeout=5)
        assert seqs == [seqs[0], seqs[0] + 1] and seq == seqs[1] + 1
        assert _durable(tmp_path / "j.db") == [("bearing", 1), ("update", None), ("mission", None)]
        assert j.appended == 3


def test_deferred_rows_lead_the_next_transaction_and_survive_close(tmp_path):
    path = tmp_path / "j.db"
    with Journal(path) as j:
        j.append("bearing", {"k": 0}, vehicle=1)
        j.defer([("plan", 1, {"heading": 0.5})])
        assert j.deferred == 1
        assert _durable(path) == [("bearing", 1)]             # not yet written
        j.append_many([("bearing", 1, {"k": 1})])
        assert _durable(path) == [("bearing", 1), ("plan", 1), ("bearing", 1)]
        j.defer([("plan", 1, {"heading": 0.7})])
    assert _durable(path)[-1] == ("plan", 1)                   # close wrote it
    with Journal(path) as j:
        assert [e.payload.get("heading") for e in j.events(("plan",))] == [0.5, 0.7]


def test_a_failed_write_raises_keeps_deferred_rows_and_the_next_write_works(tmp_path):
    path = tmp_path / "j.db"
    with Journal(path) as j:
        j.defer([("plan", 1, {"heading": 0.5})])
        j._query("PRAGMA query_only=1")   # the writer's connection refuses every write
        with pytest.raises(JournalError, match="readonly"):
            j.append_many_async([("bearing", 1, {"k": 0})]).result(timeout=5)
        assert _durable(path) == [] and j.deferred == 1 and j.appended == 0
        j._query("PRAGMA query_only=0")
        j.append("bearing", {"k": 1}, vehicle=1)
        assert _durable(path) == [("plan", 1), ("bearing", 1)]
    with pytest.raises(JournalError, match="closed"):
        j.append("bearing", {"k": 2})


def test_a_really_full_disk_fails_the_write_and_the_journal_recovers(tmp_path):
    """The same path over the real thing: SQLite's own ``max_page_count`` at the file's
    current size is a full disk (SQLITE_FULL) for a row that needs a new page."""
    path = tmp_path / "j.db"
    with Journal(path) as j:
        j.append("bearing", {"k": 0}, vehicle=1)
        j.defer([("plan", 1, {"heading": 0.5})])
        pages = j._query("PRAGMA page_count")[0][0]
        j._query(f"PRAGMA max_page_count={pages}")
        with pytest.raises(JournalError, match="disk is full"):
            j.append_many_async([("bearing", 1, {"k": 1, "pad": "x" * 5000})]).result(timeout=5)
        assert _durable(path) == [("bearing", 1)] and j.deferred == 1 and j.appended == 1
        j._query("PRAGMA max_page_count=1073741823")
        j.append("bearing", {"k": 2, "pad": "x" * 5000}, vehicle=1)
    assert _durable(path) == [("bearing", 1), ("plan", 1), ("bearing", 1)]


@pytest.mark.parametrize("n", [1, 16, 17, 600])
def test_one_transaction_of_any_size_gets_consecutive_seqs_in_order(tmp_path, n):
    with Journal(tmp_path / "j.db") as j:
        j.defer([("plan", 1, {"p": 0})])
        seqs = j.append_many([("bearing", 1, {"k": k}) for k in range(n)])
        assert len(seqs) == n and seqs == list(range(seqs[0], seqs[0] + n))
        events = list(j.events())
    assert [e.kind for e in events] == ["plan"] + ["bearing"] * n
    assert [e.payload["k"] for e in events[1:]] == list(range(n))
    assert [e.seq for e in events[1:]] == seqs


class OneRover:
    """A ServiceCore for vehicle 1 driven by hand: heartbeat (GUIDED, armed), telemetry at
    each target, a bearing of the source at (0, 1)."""

    def __init__(self, journal_path: Path, **cfg) -> None:
        self.config = ServiceConfig(vehicles=(1,), journal=str(journal_path), max_steps=0, candidates=36,
                                    refine=False, **cfg)
        self.journal = Journal(journal_path)
        self.out = FakeOutputs()
        self.now = 100.0
        self.core = ServiceCore(self.config, self.journal, self.out, clock=lambda: self.now)
        self.mav = mavlink2.MAVLink(None, 1, 1)
        self.t_ms, self.x, self.y = 0, 0.0, 0.0
        self.msg(self.mav.heartbeat_encode(10, 3, 1 | 128, 15, 4))

    def msg(self, m) -> None:
        frame = bytes(m.pack(self.mav))
        self.core.handle_mavlink(1, mavlink2.MAVLink(None, 1, 1).parse_buffer(frame)[0], self.now)

    def step(self) -> None:
        """Report the position, take a bearing there, let the core update, plan and send."""
        self.t_ms += 100
        self.now += 0.05
        self.msg(self.mav.local_position_ned_encode(self.t_ms, self.x, self.y, 0, 0, 0, 0))
        self.core.tick(self.now)
        az = math.atan2(1.0 - self.y, -self.x)
        self.core.handle_bearing_payload(1, Bearing(vehicle=1, time=self.t_ms / 1000, azimuth=az, frame="world",
                                                    sigma=0.1).to_bytes(), self.now)
        self.core.tick(self.now)
        target = self.out.sent[-1][1]
        self.x, self.y = float(target.x), float(target.y)


@pytest.mark.parametrize("shown", [0, 12])
def test_plans_lost_in_a_crash_after_the_send_are_recomputed_identically_on_restore(tmp_path, shown):
    (tmp_path / "live").mkdir()
    rig = OneRover(tmp_path / "live" / "j.db", plan_candidates=shown)
    try:
        for _ in range(12):
            rig.step()
        assert rig.journal.deferred == 1          # the last plan: sent, not yet written
        sent = rig.out.sent[-1][1]
        kinds = [k for k, _v in _durable(tmp_path / "live" / "j.db")]
        assert kinds[-1] == "update" and kinds.count("plan") == 11
        # a crash now keeps exactly what is durable: copy the database files as they are
        crash = tmp_path / "crash"
        crash.mkdir()
        for f in (tmp_path / "live").iterdir():
            shutil.copy(f, crash / f.name)
    finally:
        rig.journal.close()
    journal = Journal(crash / "j.db")
    try:
        out = FakeOutputs()
        plans_out: list[Plan] = []
        out.publish = lambda topic, payload: plans_out.append(Plan.from_bytes(payload)) if topic == "plan" else None
        core = ServiceCore(rig.config, journal, out, clock=lambda: 200.0)
        vs = core.vehicles[1]
        assert core.counters["restore.replanned"] == 1
        # the recomputed plan is published with the view's candidates, journaled without them
        assert len(plans_out) == 1 and len(plans_out[0].candidates or ()) == shown
        assert vs.phase == "moving"
        assert vs.target == pytest.approx((sent.x, sent.y), abs=1e-5)   # float32 on the wire
        plans = [e.payload for e in journal.events(("plan",))]
        assert len(plans) == 12
        assert not any("candidates" in p or "candidate_scores" in p for p in plans)
        assert plans[-1]["target"][:2] == pytest.approx(list(vs.target), abs=1e-12)
        assert plans[-1]["target"][:2] == pytest.approx([sent.x, sent.y], abs=1e-5)
        # the live core had made the same decision to the last bit
        assert plans[-1]["heading"] == rig.core.last_plan[1].heading
    finally:
        journal.close()


def test_a_journal_failure_sends_nothing_and_is_raised(tmp_path):
    (tmp_path / "j").mkdir()
    rig = OneRover(tmp_path / "j" / "j.db")
    try:
        for _ in range(3):
            rig.step()
        n_sent = len(rig.out.sent)

        rig.journal._query("PRAGMA query_only=1")
        rig.t_ms += 100
        rig.msg(rig.mav.local_position_ned_encode(rig.t_ms, rig.x, rig.y, 0, 0, 0, 0))
        rig.core.handle_bearing_payload(1, Bearing(vehicle=1, time=rig.t_ms / 1000, azimuth=1.0, frame="world",
                                                   sigma=0.1).to_bytes(), rig.now)
        with pytest.raises(JournalError, match="readonly"):
            rig.core.flush(rig.now)
        assert len(rig.out.sent) == n_sent       # nothing commanded on a step that is not durable
    finally:
        rig.journal.close()


@pytest.mark.parametrize("change", [{"max_steps": 2}, {"max_steps": 3}, {"max_steps": 9},
                                    {"criterion": "posterior-e"}, {"covariance_budget": 0.5},
                                    {"max_steps": 2, "criterion": "posterior-e"}])
def test_a_config_change_whose_journal_write_fails_changes_nothing(tmp_path, change):
    """A run-time config change is journaled before anything changes: with the real journal
    refusing its row (a trigger that RAISEs on the file, the writer's own transaction
    failing), the change raises JournalError and the config, the vehicle's phase, the
    mission and the counters are as they were, for a budget lowered below or to the steps
    done (which would complete the mission), raised, or any other key; once the file takes
    the row again the same change applies."""
    path = tmp_path / "j.db"
    rig = _stepped_rover(path)
    try:
        core, vs = rig.core, rig.core.vehicles[1]

        def state():
            return (core.config, core.mission, core.mission_reason, vs.phase, vs.steps, vs.target,
                    dict(core.counters), len(rig.out.sent), rig.journal.deferred)

        before, rows = state(), _durable(path)
        _refuse(path, "config")
        with pytest.raises(JournalError, match="no room for a config row"):
            core.change_config(change)
        assert state() == before and _durable(path) == rows
        rig.step()   # the service goes on as it was (another step, planned with the old config)
        assert vs.steps == before[4] + 1 and core.mission == "running" and core.config == before[0]
        _accept(path, "config")
        core.change_config(change)
        assert all(getattr(core.config, k) == v for k, v in change.items()), core.config
        lowered = change.get("max_steps", 9) <= vs.steps
        assert core.mission == ("completed" if lowered else "running"), core.mission_status()
        assert vs.phase == ("done" if lowered else "moving") and core.counters["config.changes"] == 1
    finally:
        rig.journal.close()


def test_service_worker_stops_on_a_journal_failure(tmp_path):
    """Fail-stop in the daemon: a journal failure ends the worker (it is reported, not
    swallowed as a rejected input), and the watchdog then silences the heartbeat."""
    pair = open_zenoh_pair()
    try:
        config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), max_steps=0)
        with Service(config, session=pair.a) as svc:
            svc.journal._query("PRAGMA query_only=1")
            svc.requests.put("mission", _NoReply(), b'{"command": "start"}')
            assert wait_until(lambda: svc.error is not None, 5)
            assert isinstance(svc.error, JournalError)
            assert svc.watchdog.age() > WATCHDOG     # the heartbeat thread goes quiet
            assert svc.core.mission == "idle"                     # not applied without its journal row
    finally:
        pair.b.close()
        pair.a.close()


class _NoReply:
    key_expr = "robustloc/service/mission"

    def reply(self, key, payload, encoding=None) -> None:
        raise AssertionError("a request whose journal row failed must not be answered as done")

    def drop(self) -> None:
        pass


def test_replay_rebuilds_the_graph_the_journal_was_written_with(tmp_path):
    """The start config event records estimator, lag and scenario: a replay with today's
    defaults (lag 5) still rebuilds the lag-10 graph of the live run, bit for bit."""
    (tmp_path / "j").mkdir()
    rig = OneRover(tmp_path / "j" / "j.db", lag=10)
    try:
        for _ in range(25):
            rig.step()
        live = rig.core.snapshot.source.copy()
    finally:
        rig.journal.close()
    with Journal(tmp_path / "j" / "j.db") as j:
        events = list(j.events())
    defaults = ServiceConfig(journal=str(tmp_path / "x.db"))
    assert defaults.lag == 5
    config = journaled_estimator_config(events, defaults)
    assert (config.lag, config.estimator, config.scenario) == (10, "graph", "paper-2016")
    est, snaps = replay_events(events, config)
    assert snaps[-1].source.tolist() == live.tolist() and est.config.lag == 10
    other, _ = replay_events(events, defaults)          # today's defaults would build another graph
    assert other.config.lag == 5


def test_a_dead_writer_process_fails_every_write_and_keeps_deferred_rows(tmp_path):
    path = tmp_path / "j.db"
    with Journal(path) as j:
        j.append("bearing", {"k": 0}, vehicle=1)
        j.defer([("plan", 1, {"heading": 0.5})])
        pending = j.append_many_async([("bearing", 1, {"k": 1})])
        assert pending.result(timeout=5)
        j.defer([("plan", 1, {"heading": 0.6})])
        j._proc.kill()
        j._proc.wait(5)
        with pytest.raises(JournalError, match="exited|gone"):
            j.append_many_async([("bearing", 1, {"k": 2})]).result(timeout=5)
        assert j.deferred == 1                      # not written, still owed
        with pytest.raises(JournalError):
            j.append("bearing", {"k": 3}, vehicle=1)
    assert _durable(path) == [("bearing", 1), ("plan", 1), ("bearing", 1)]


def test_the_writer_ignores_sigint_and_sigterm_and_exits_with_its_journal(tmp_path):
    """A Ctrl-C or a service manager signals the whole process group; the journal, not
    the signal, ends the writer, after it has written what was deferred."""
    path = tmp_path / "j.db"
    j = Journal(path)
    j.append("bearing", {"k": 0}, vehicle=1)
    for sig in (signal.SIGINT, signal.SIGTERM):
        os.kill(j._proc.pid, sig)
    j.defer([("plan", 1, {"heading": 0.5})])
    assert j.append("bearing", {"k": 1}, vehicle=1) == 3
    j.defer([("plan", 1, {"heading": 0.6})])
    j.close()
    assert j._proc.returncode == 0
    assert _durable(path) == [("bearing", 1), ("plan", 1), ("bearing", 1), ("plan", 1)]


def test_threads_appending_at_once_get_distinct_seqs_and_every_row_lands(tmp_path):
    with Journal(tmp_path / "j.db") as j:
        got: list[list[int]] = []

        def writer(v: int) -> None:
            for k in range(50):
                got.append(j.append_many_async([("bearing", v, {"k": k})]).result(timeout=10))

        threads = [threading.Thread(target=writer, args=(v,)) for v in (1, 2, 3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        seqs = sorted(s for ss in got for s in ss)
        assert seqs == list(range(1, 151)) and j.count("bearing") == 150
        for v in (1, 2, 3):   # each thread's rows in its own call order
            assert [e.payload["k"] for e in j.events(("bearing",)) if e.vehicle == v] == list(range(50))


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_the_writer_is_kept_off_the_cpu_of_the_thread_that_writes(tmp_path):
    with Journal(tmp_path / "j.db") as j:
        allowed = os.sched_getaffinity(0)
        for cpu in sorted(allowed):
            os.sched_setaffinity(0, {cpu})    # this thread only (Linux affinity is per thread)
            try:
                j.append("bearing", {"cpu": cpu}, vehicle=1)
                assert os.sched_getaffinity(j._proc.pid) == allowed - {cpu}
            finally:
                os.sched_setaffinity(0, allowed)
    with Journal(tmp_path / "k.db", steer=False) as j:
        j.append("bearing", {"k": 0}, vehicle=1)
        assert os.sched_getaffinity(j._proc.pid) == os.sched_getaffinity(0)


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"   # exited, not yet reaped
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_the_writer_exits_when_its_service_is_killed_and_what_it_acknowledged_is_durable(tmp_path):
    path = tmp_path / "j.db"
    code = ("import sys; from robustloc.service.journal import Journal; j = Journal(sys.argv[1]); "
            "j.append('bearing', {'k': 0}, vehicle=1); print(j._proc.pid, flush=True); sys.stdin.read()")
    parent = subprocess.Popen([sys.executable, "-c", code, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    try:
        writer = int(parent.stdout.readline())
        assert not _gone(writer)
        parent.kill()                      # SIGKILL: no close, no atexit
        parent.wait(10)
        assert wait_until(lambda: _gone(writer), 10)
    finally:
        if parent.poll() is None:
            parent.kill()
    assert _durable(path) == [("bearing", 1)]


def test_a_step_hands_over_its_target_before_it_publishes_anything(tmp_path):
    """The target is what the loop's latency is made of: it goes out (and the outputs are
    told so, to let the transport send it now) before the plan and the estimate."""
    (tmp_path / "j").mkdir()
    rig = OneRover(tmp_path / "j" / "j.db")
    try:
        for _ in range(4):
            rig.out.order.clear()
            rig.step()
            order = rig.out.order
            target = "send SET_POSITION_TARGET_LOCAL_NED"
            assert order.count(target) == 1 and order.count("commands_sent") == 1, order
            i = order.index(target)
            assert order[i + 1] == "commands_sent"
            assert order.index("plan") > i + 1 and order.index("estimate") > i + 1
    finally:
        rig.journal.close()


def test_one_writer_a_second_service_fails_at_start_and_a_sigkilled_one_releases(tmp_path):
    """The journal's single-writer lock: a second ``robustloc serve`` on a journal in use
    exits 1 with one line and writes nothing; after SIGKILL of the first, a new one starts."""
    import signal
    import subprocess
    import sys

    journal = tmp_path / "j.db"
    cfg = tmp_path / "s.toml"
    cfg.write_text(f'[service]\njournal = "{journal}"\n')
    serve = [sys.executable, "-m", "robustloc.cli", "serve", "--config", str(cfg)]
    first = subprocess.Popen(serve, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert first.stdout.readline().startswith("robustloc serve: prefix")
        with Journal(journal) as j:   # a reader is not a writer: it may look
            before = j.count()
        second = subprocess.run(serve, capture_output=True, text=True, timeout=60)
        assert second.returncode == 1
        err = second.stderr.strip().splitlines()
        assert len(err) == 1 and "in use by another service" in err[0] and str(first.pid) in err[0], err
        with Journal(journal) as j:
            assert j.count() == before
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        third = subprocess.Popen(serve, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert third.stdout.readline().startswith("robustloc serve: prefix")
        finally:
            third.send_signal(signal.SIGTERM)
            assert third.wait(timeout=30) == 0
    finally:
        if first.poll() is None:
            first.kill()


def test_a_views_candidates_are_built_after_the_target_is_sent(tmp_path, monkeypatch):
    """With ``plan_candidates`` the scored grid goes on the published plan, but is thinned
    and attached only once the target is on its way (no part of the loop's latency)."""
    import robustloc.service.core as core_module

    rig = OneRover(tmp_path / "j.db", plan_candidates=12)
    real = core_module.shown_candidates
    monkeypatch.setattr(core_module, "shown_candidates", lambda dec, n: rig.out.order.append("shown") or real(dec, n))
    plans: list[Plan] = []
    publish = rig.out.publish
    rig.out.publish = lambda topic, payload: (plans.append(Plan.from_bytes(payload)) if topic == "plan" else None,
                                              publish(topic, payload))
    try:
        for _ in range(12):
            rig.step()
    finally:
        rig.journal.close()
    order = rig.out.order
    shown = [i for i, o in enumerate(order) if o == "shown"]
    assert len(shown) == len(plans) == 12 and sum(len(p.candidates or ()) == 12 for p in plans) >= 6, plans
    for i in shown:   # the target of that plan went out just before it
        sends = [j for j, o in enumerate(order[:i]) if o == "send SET_POSITION_TARGET_LOCAL_NED"]
        assert sends and order.index("plan", sends[-1]) > i, order


@pytest.mark.parametrize("command", [["replay"], ["export", "--format", "csv", "--out", "{tmp}/out.csv"]])
@pytest.mark.parametrize("contents, says", [(b"", "an empty file"), (b"hello\n" * 200, "file is not a database"),
                                            (None, "no events table")])
def test_replay_and_export_of_a_file_that_is_no_journal_are_one_line_and_leave_it_untouched(
        tmp_path, capsys, command, contents, says):
    import sqlite3

    from robustloc.cli import main

    path = tmp_path / "e.db"
    if contents is None:   # SQLite, but not a journal
        with sqlite3.connect(path) as db:
            db.execute("CREATE TABLE other (a)")
    else:
        path.write_bytes(contents)
    before = path.read_bytes()
    argv = [command[0], str(path)] + [a.replace("{tmp}", str(tmp_path)) for a in command[1:]]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0] and "not a robustloc journal" in err[0], err
    assert path.read_bytes() == before and not (tmp_path / "out.csv").exists()


def _four_steps_journal(path: Path) -> Path:
    """A real journal at ``path`` of four steps of :class:`OneRover`, its writer closed."""
    rig = OneRover(path)
    try:
        for _ in range(4):
            rig.step()
    finally:
        rig.journal.close()
    return path


def test_replay_and_export_read_a_journal_without_writing_to_it(tmp_path, capsys, monkeypatch):
    """A real journal (its writer process closed): replay and export read every event and
    the file's bytes stay the same; no writer process is started for them."""
    from robustloc import cli
    from robustloc.service import journal as journal_module

    path = _four_steps_journal(tmp_path / "j.db")
    db = sqlite3.connect(path)
    n = db.execute("SELECT COUNT(*) FROM events").fetchone()[0]
    db.close()
    before = path.read_bytes()
    started = []
    real = journal_module.Journal.__init__
    monkeypatch.setattr(journal_module.Journal, "__init__",
                        lambda self, *a, **k: started.append(a) or real(self, *a, **k))
    assert cli.main(["replay", str(path)]) == 0
    assert cli.main(["export", str(path), "--format", "csv", "--out", str(tmp_path / "j.csv")]) == 0
    assert f"from {n} journal events" in capsys.readouterr().out
    assert started == [] and path.read_bytes() == before


def test_export_makes_the_folder_of_out_as_every_out_folder_is_and_only_when_it_writes(tmp_path, capsys):
    """``export --out a/b/run.csv`` in a folder that does not exist makes it (as demo's and
    compare's --out do) and writes every format there; a folder that cannot be made is one
    line before the journal is read; an export refused (no journal) makes no folder."""
    from robustloc.cli import main

    journal = str(_four_steps_journal(tmp_path / "j.db"))
    for fmt in ("csv", "mcap", "tum"):
        out = tmp_path / "new" / fmt / "deeper" / f"run.{fmt}"
        assert main(["export", journal, "--format", fmt, "--out", str(out)]) == 0, capsys.readouterr().err
        written = sorted(p.name for p in out.parent.iterdir())
        assert written == (["run-vehicle-1.tum"] if fmt == "tum" else [out.name]), written
        assert all((out.parent / n).stat().st_size > 0 for n in written)
    capsys.readouterr()
    (tmp_path / "plain").write_text("keep\n")   # a file where a folder would go
    assert main(["export", journal, "--format", "csv", "--out", str(tmp_path / "plain" / "sub" / "e.csv")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"robustloc export: error: cannot create the --out folder {tmp_path / 'plain' / 'sub'}: "
                   f"{tmp_path / 'plain'} is in the way (not a writable directory)"], err
    assert (tmp_path / "plain").read_text() == "keep\n"
    # refused: nothing made on the way to it
    (tmp_path / "nojournal.db").write_bytes(b"")
    assert main(["export", str(tmp_path / "nojournal.db"), "--format", "csv",
                 "--out", str(tmp_path / "never" / "e.csv")]) == 1
    assert "not a robustloc journal" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()
    # a folder for --out (new or not): one line, no file named as the folder
    (tmp_path / "old").mkdir()
    for out in (str(tmp_path / "folder") + "/", str(tmp_path / "old")):
        for force in ([], ["--force"]):
            assert main(["export", journal, "--format", "mcap", "--out", out, *force]) == 1
            err = capsys.readouterr().err.strip().splitlines()
            assert err == [f"robustloc export: error: --out {out} is a folder: name the file to write in it "
                           f"(--out {Path(out) / 'run.mcap'})"], err
    assert not (tmp_path / "folder").exists() and list((tmp_path / "old").iterdir()) == []


def test_a_lock_file_that_cannot_be_written_is_one_line_and_no_lock_is_kept(tmp_path):
    """Every OSError of taking the single-writer lock is a ConfigError: here its write
    fails with ENOSPC for real (the lock file is /dev/full); its descriptor is closed
    and nothing else is made."""
    if not os.path.exists("/dev/full"):
        pytest.skip("needs /dev/full")
    from robustloc.errors import ConfigError

    def open_to_full() -> int:
        return sum(os.readlink(f"/proc/self/fd/{fd}") == "/dev/full" for fd in os.listdir("/proc/self/fd")
                   if os.path.exists(f"/proc/self/fd/{fd}"))

    (tmp_path / "j.db.lock").symlink_to("/dev/full")
    before = open_to_full()
    with pytest.raises(ConfigError, match=r"^cannot write the journal's lock file .*j\.db\.lock: No space left on"):
        Journal(tmp_path / "j.db", exclusive=True)
    assert open_to_full() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["j.db.lock"]


def _journal_with_events(path: Path, steps: int = 4) -> int:
    """A closed journal at ``path`` written by a core over ``steps`` steps; its event count."""
    rig = OneRover(path)
    try:
        for _ in range(steps):
            rig.step()
    finally:
        rig.journal.close()
    return _count(path)


def _count(path: Path) -> int:
    db = sqlite3.connect(path)
    try:
        return db.execute("SELECT COUNT(*) FROM events").fetchone()[0]
    finally:
        db.close()


def _replay_and_export(path: Path, out: Path, capsys) -> tuple[int, int, list[str], str]:
    """``replay`` and ``export --format csv`` of ``path``: their exit codes, stderr lines and stdout."""
    from robustloc.cli import main

    capsys.readouterr()
    codes = main(["replay", str(path)]), main(["export", str(path), "--format", "csv", "--out", str(out)])
    said = capsys.readouterr()
    return codes[0], codes[1], said.err.strip().splitlines(), said.out


def test_replay_and_export_read_a_journal_in_a_read_only_folder(tmp_path, read_only_folder, capsys):
    """A WAL journal read with ``mode=ro`` needs a ``-shm`` SQLite cannot make in a read-only
    folder: a journal closed cleanly (no ``-wal``) is then read whole, nothing written; one
    copied with its ``-wal`` (the copy of a running or crashed service's) is one line saying
    to copy it elsewhere, which then reads it; a file that is no SQLite database is still
    "not a robustloc journal"."""
    from robustloc.service import journal as journal_module

    folder = read_only_folder.path
    n = _journal_with_events(folder / "j.db")
    with Journal(tmp_path / "live.db") as live:   # open: its committed rows are in its -wal
        for k in range(5):
            live.append("bearing", {"k": k}, vehicle=1)
        for suffix in ("", "-wal"):
            shutil.copy(f"{live.path}{suffix}", folder / f"crashed.db{suffix}")
    (folder / "e.db").write_bytes(b"hello\n" * 200)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    read_only_folder.freeze()

    replay, export, err, out = _replay_and_export(folder / "j.db", tmp_path / "j.csv", capsys)
    assert (replay, export, err) == (0, 0, []), err
    assert f"from {n} journal events" in out and (tmp_path / "j.csv").read_text().count("\n") > 1

    replay, export, err, _ = _replay_and_export(folder / "crashed.db", tmp_path / "c.csv", capsys)
    assert (replay, export) == (1, 1) and len(err) == 2, err
    for line in err:
        assert "its folder is read-only" in line and "write-ahead log (crashed.db-wal)" in line, line
        assert "copy both to a writable folder" in line and "not a robustloc journal" not in line, line
    assert not (tmp_path / "c.csv").exists()
    copy = tmp_path / "copy"   # as the line says: the copy reads, its -wal's rows included
    copy.mkdir()
    for suffix in ("", "-wal"):
        shutil.copy(folder / f"crashed.db{suffix}", copy / f"crashed.db{suffix}")
    with journal_module.open_existing(copy / "crashed.db") as j:
        assert j.count("bearing") == 5

    replay, export, err, _ = _replay_and_export(folder / "e.db", tmp_path / "e.csv", capsys)
    assert (replay, export) == (1, 1) and len(err) == 2, err
    assert all("not a robustloc journal: file is not a database" in line for line in err), err
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before   # nothing written there


def test_a_read_only_open_that_sqlite_cannot_make_reads_the_file_itself_only_without_a_wal(
        tmp_path, monkeypatch, capsys):
    """The read-only folder's failure as SQLite gives it (SQLITE_CANTOPEN at the first read)
    on any machine: without a ``-wal`` the journal is read with ``immutable=1``, every event;
    with one, ``immutable`` (which ignores the log) is never tried: one line, "cannot read",
    not "not a robustloc journal"."""
    from robustloc.service import journal as journal_module

    path = tmp_path / "j.db"
    n = _journal_with_events(path)
    real = sqlite3.connect
    opened: list[str] = []

    def connect(database, *args, **kwargs):   # a mode=ro open fails as in a read-only folder
        opened.append(database)
        return real(database if "immutable=1" in database else "file:/nonexistent/j.db?mode=ro", *args, **kwargs)

    monkeypatch.setattr(journal_module.sqlite3, "connect", connect)
    with journal_module.open_existing(path) as j:
        assert j.count() == n
    assert [u.split("?")[1] for u in opened] == ["mode=ro", "mode=ro&immutable=1"]
    (tmp_path / "j.db-wal").write_bytes(b"")
    opened.clear()
    replay, export, err, _ = _replay_and_export(path, tmp_path / "j.csv", capsys)
    assert (replay, export) == (1, 1) and len(err) == 2, err
    assert all(f"cannot read journal {path}: unable to open database file" in line for line in err), err
    assert all("immutable" not in u for u in opened), opened


def _stepped_rover(path: Path, steps: int = 3) -> OneRover:
    """A :class:`OneRover` on the journal at ``path``, ``steps`` steps into its mission."""
    rig = OneRover(path)
    try:
        for _ in range(steps):
            rig.step()
    except BaseException:
        rig.journal.close()
        raise
    return rig


def _refuse(path: Path, kind: str) -> None:
    """The real journal file refuses every row of ``kind`` (a trigger that RAISEs)."""
    with sqlite3.connect(str(path)) as db:
        db.execute(f"CREATE TRIGGER no_{kind} BEFORE INSERT ON events WHEN NEW.kind = '{kind}' "
                   f"BEGIN SELECT RAISE(ABORT, 'no room for a {kind} row'); END")


def _accept(path: Path, kind: str) -> None:
    with sqlite3.connect(str(path)) as db:
        db.execute(f"DROP TRIGGER no_{kind}")


def _take_over(rig: OneRover) -> None:
    rig.msg(rig.mav.heartbeat_encode(10, 3, 1 | 128, 0, 4))      # MANUAL, armed: a ground station's


def _hand_back(rig: OneRover) -> None:
    rig.core.mission_command("resume", vehicle=1)


def _reboot(rig: OneRover) -> None:
    """Telemetry behind the newest sample for REBOOT_CONFIRM s of wall time: its clock went back."""
    from robustloc.service.reboots import REBOOT_CONFIRM, REBOOT_SAMPLES
    for i in range(REBOOT_SAMPLES):
        rig.now += REBOOT_CONFIRM / (REBOOT_SAMPLES - 1)
        rig.msg(rig.mav.local_position_ned_encode(10 + i, rig.x, rig.y, 0, 0, 0, 0))


@pytest.mark.parametrize("transition", ["takeover", "hand-back", "reboot"])
def test_a_control_transition_whose_journal_write_fails_changes_nothing(tmp_path, transition):
    """A ground station's takeover, the hand-back to the service and a reboot (which, the only
    vehicle, stops the mission in the same transaction) are journaled before anything
    changes: with the real journal refusing the control row, the transition raises
    JournalError and the vehicle, the mission, the counters and what was sent are as they
    were; once the file takes the row again the same input makes the transition."""
    path = tmp_path / "j.db"
    rig = _stepped_rover(path)
    try:
        core, vs = rig.core, rig.core.vehicles[1]
        if transition == "hand-back":
            _take_over(rig)
            assert vs.control == "paused-by-operator"
        act = {"takeover": _take_over, "hand-back": _hand_back, "reboot": _reboot}[transition]

        def state():
            return (core.mission, core.mission_reason, vs.control, vs.control_reason, vs.link, vs.phase,
                    vs.target, vs.journaled_link, vs.reports.gate, len(rig.out.sent),
                    # every counter but the messages' own (counted as they come)
                    {k: n for k, n in core.counters.items() if not k.startswith("mavlink.")},
                    rig.journal.deferred)

        before, rows = state(), _durable(path)
        _refuse(path, "control")
        with pytest.raises(JournalError, match="no room for a control row"):
            act(rig)
        assert state() == before and _durable(path) == rows
        _accept(path, "control")
        act(rig)
        control = [r for r in _durable(path)[len(rows):] if r[0] == "control"]
        assert control == [("control", 1)], _durable(path)[len(rows):]
        if transition == "takeover":
            assert vs.control == "paused-by-operator" and vs.link == "configuring"
            assert core.counters["vehicle.paused_by_operator"] == 1 and core.mission == "running"
        elif transition == "hand-back":
            assert vs.control == "service" and core.counters["vehicle.resumed"] == 1
        else:
            assert vs.phase == "out" and vs.link == "rebooted" and core.counters["vehicle.rebooted"] == 1
            assert core.mission == "stopped" and core.mission_reason == "every vehicle rebooted"
            assert _durable(path)[-1][0] == "mission"   # the stop, in the reboot's transaction
    finally:
        rig.journal.close()
