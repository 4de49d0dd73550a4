"""The service's start-up and health tell the truth: one service per prefix (Zenoh
liveliness), health computed when it is asked (a stalled journal writer named), a
refused start leaves no file behind, and the small cases an operator's review found."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from conftest import (fill_disk, free_port, journal_event_count, open_zenoh_pair, tmpfs, wait_service_reachable,
                      wait_until, zenoh_config)
from robustloc.bridges import keys
from robustloc.cli import main
from robustloc.client import query
from robustloc.errors import ConfigError, SecurityError
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import WATCHDOG, Service
from robustloc.service.worker import QUERY_TIMEOUT
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

CLI = [sys.executable, "-m", "robustloc.cli"]


def _config(tmp_path: Path, name: str, **kw) -> ServiceConfig:
    return ServiceConfig(vehicles=(1,), journal=str(tmp_path / name), max_steps=0, **kw)


def _listening(endpoint: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(listen=(endpoint,)))


def _endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def test_a_second_service_on_the_prefix_is_refused_before_it_writes(tmp_path):
    pair = open_zenoh_pair()
    try:
        with Service(_config(tmp_path, "a.db"), session=pair.a):
            # the first service runs, and its token has reached the second's session (a token
            # declared a moment before is not yet known there: that race is the next test's)
            token = f"{keys.liveliness_service('robustloc')}/**"
            assert wait_until(lambda: list(pair.b.liveliness().get(token, timeout=1.0)), 20.0)
            with pytest.raises(ConfigError, match="another robustloc service runs on prefix robustloc"):
                Service(_config(tmp_path, "b.db"), session=pair.b).start()
            assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("b.db")) == []
            # another prefix is another mission: it starts
            with Service(_config(tmp_path, "c.db", prefix="other"), session=pair.b) as other:
                assert other.health()["other_services"] == []
    finally:
        pair.b.close()
        pair.a.close()


def _commands(frames: list[bytes]) -> list[str]:
    """The message types of the frames, the service's HEARTBEATs left out."""
    out = []
    for raw in frames:
        parser = mavlink2.MAVLink(None)
        for msg in parser.parse_buffer(raw) or []:
            if msg.get_type() != "HEARTBEAT":
                out.append(msg.get_type())
    return out


def test_services_that_meet_while_running_both_stop_commanding_until_one_goes(tmp_path):
    """Two services started apart (neither sees the other), then joined by a third
    session (a SITL rover that reaches both, as in a field mix-up): both report degraded
    naming the other, neither sends the rover a command; when one stops, the other
    commands again."""
    ep_a, ep_b = _endpoint(), _endpoint()
    a, b = _listening(ep_a), _listening(ep_b)
    rover_session = None
    try:
        with Service(_config(tmp_path, "a.db"), session=a) as svc_a:
            svc_b = Service(_config(tmp_path, "b.db"), session=b).start()
            try:
                assert svc_a.health()["other_services"] == [] and svc_b.health()["other_services"] == []
                rover_session = zenoh.open(zenoh_config(connect=(ep_a, ep_b)))
                frames: list[bytes] = []
                sub = rover_session.declare_subscriber(keys.mavlink_in("robustloc", 1),
                                                       lambda s: frames.append(s.payload.to_bytes()))
                rover = SitlVehicle(load_scenario("paper-2016"), SitlConfig(vehicle=1, seed=5, lockstep=True),
                                    session=rover_session)
                rover.start()
                try:
                    assert wait_until(lambda: svc_a.other_services() and svc_b.other_services(), 20)
                    zid_a, zid_b = str(a.zid()), str(b.zid())
                    for svc, other in ((svc_a, zid_b), (svc_b, zid_a)):
                        h = svc.health()
                        assert h["status"] == "degraded" and h["other_services"] == [other]
                        assert any(other in r and "no command" in r for r in h["reasons"])
                    # both heard the rover and try to command it: every command is withheld
                    assert wait_until(lambda: svc_a.withheld >= 1 and svc_b.withheld >= 1, 30)
                    sent_while_met = _commands(list(frames))
                    withheld = svc_a.withheld, svc_b.withheld
                    unanswered = [svc.core.vehicles[1].commands_unanswered for svc in (svc_a, svc_b)]
                    assert wait_until(lambda: svc_a.withheld > withheld[0] and svc_b.withheld > withheld[1], 30)
                    assert _commands(list(frames)) == sent_while_met
                    # a withheld command never went out: none is waited on for an answer (the
                    # signing hint counts only commands the vehicle could have answered)
                    now_unanswered = [svc.core.vehicles[1].commands_unanswered for svc in (svc_a, svc_b)]
                    assert all(n <= u for n, u in zip(now_unanswered, unanswered)), (now_unanswered, unanswered)
                    svc_b.stop()
                    assert wait_until(lambda: not svc_a.other_services(), 10)
                    assert svc_a.health()["other_services"] == []
                    # alone again: it commands (configures, then targets) once more
                    assert wait_until(lambda: len(_commands(list(frames))) > len(sent_while_met), 30)
                finally:
                    rover.stop()
                    sub.undeclare()
                assert svc_a._link_counters().get("command.withheld_other_service", 0) >= 2
            finally:
                svc_b.stop()
    finally:
        if rover_session is not None:
            rover_session.close()
        b.close()
        a.close()


def test_health_names_a_stalled_journal_writer_and_requests_get_an_error_reply(tmp_path, capsys):
    pair = open_zenoh_pair()
    try:
        with Service(_config(tmp_path, "j.db"), session=pair.a) as svc:
            key = keys.service_queryable("robustloc", "health")
            first = json.loads(query(pair.b, key, None, 10, "test"))
            assert first["status"] in ("ok", "degraded") and first["worker_alive"]
            pid = svc.journal.writer_pid
            os.kill(pid, signal.SIGSTOP)
            try:
                # a config change is journaled before it applies: the worker waits on the writer
                pair.b.get(keys.service_queryable("robustloc", "config"), payload=b'{"candidates": 90}',
                           timeout=1.0)
                assert wait_until(lambda: not svc.worker_alive(), 10 + WATCHDOG)
                h1 = json.loads(query(pair.b, key, None, 10, "test"))
                assert h1["status"] == "degraded" and h1["worker_alive"] is False
                assert h1["reasons"][0].startswith("the worker is not alive")
                assert wait_until(lambda: any(f"journal writer (pid {pid})" in r for r in svc.health()["reasons"]),
                                  10)
                # computed when asked, not frozen (two gets within a millisecond round alike)
                assert wait_until(lambda: json.loads(query(pair.b, key, None, 10, "test"))["uptime_s"] >
                                  h1["uptime_s"], 10)
                # a request the worker must answer: an error reply at once, nothing done
                raw = query(pair.b, keys.service_queryable("robustloc", "mission"), None, 10, "test")
                reply = json.loads(raw)
                assert reply["ok"] is False and "not answered, nothing done" in reply["error"]
                assert "journal writer" in reply["error"]
                # the operator's command: the degraded health on stdout, the refusal as one line
                capsys.readouterr()
                assert main(["client", "--zenoh-connect", pair.endpoint, "status"]) == 1
                out, err = capsys.readouterr()
                shown = json.loads(out)
                assert shown["health"]["status"] == "degraded" and shown["mission"] is None
                assert len(err.strip().splitlines()) == 1 and "not answered, nothing done" in err
            finally:
                os.kill(pid, signal.SIGCONT)
            assert wait_until(lambda: svc.worker_alive() and svc.health()["worker_alive"], 10)
            # the change the worker had taken when its journal write stalled completes once the
            # writer runs again (journaled, then applied)
            assert wait_until(lambda: svc.snapshot()["config"]["candidates"] == 90, 10)
    finally:
        pair.b.close()
        pair.a.close()


def test_a_request_the_stuck_worker_has_not_taken_expires_with_an_error(tmp_path):
    """Queued while the worker is alive, then the worker stalls: the reply is an error
    within QUERY_TIMEOUT (and the heartbeat thread's period), never silence."""
    pair = open_zenoh_pair()
    try:
        with Service(_config(tmp_path, "j.db"), session=pair.a) as svc:
            wait_service_reachable(pair.b, names=("config",))   # or the gets below reach no queryable
            pid = svc.journal.writer_pid
            os.kill(pid, signal.SIGSTOP)
            try:
                pair.b.get(keys.service_queryable("robustloc", "config"), payload=b'{"candidates": 90}',
                           timeout=1.0)
                replies = list(pair.b.get(keys.service_queryable("robustloc", "config"),
                                          payload=b'{"candidates": 120}', timeout=QUERY_TIMEOUT + 10))
            finally:
                os.kill(pid, signal.SIGCONT)
            assert replies and replies[0].err is not None
            assert "not answered, nothing done" in json.loads(replies[0].err.payload.to_bytes())["error"]
            assert wait_until(lambda: svc.worker_alive(), 10)
            # the first change (taken by the worker) completes; the expired one was never done
            assert wait_until(lambda: svc.snapshot()["config"]["candidates"] == 90, 10)
            assert svc.snapshot()["config"]["candidates"] != 120
    finally:
        pair.b.close()
        pair.a.close()


def _serve(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + ["serve", *args], capture_output=True, text=True, timeout=60, cwd=cwd)


@pytest.mark.parametrize("how", ["flag", "config", "tlog", "print-config"])
def test_a_refused_start_writes_nothing(tmp_path, how):
    args = ["--journal", "j.db", "--max-steps", "0", "--zenoh-listen", _endpoint()]
    if how == "flag":
        args += ["--prefix", "a//b"]
    elif how == "config":
        (tmp_path / "s.toml").write_text('[service]\nprefix = "a//b"\n')
        args += ["--config", "s.toml"]
    elif how == "tlog":
        args += ["--tlog-dir", "/proc/x"]
    else:
        args += ["--print-config", "--prefix", "a//b"]
    run = _serve(*args, cwd=tmp_path)
    assert run.returncode == 1, run.stdout + run.stderr
    assert len(run.stderr.strip().splitlines()) == 1
    assert ("tlog directory" if how == "tlog" else "must be a concrete key") in run.stderr
    assert run.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == (["s.toml"] if how == "config" else [])


def test_a_restart_refused_for_its_vehicle_set_leaves_no_lock(tmp_path):
    pair = open_zenoh_pair()
    try:
        with Service(ServiceConfig(vehicles=(1, 2), journal=str(tmp_path / "j.db"), max_steps=0), session=pair.a):
            rover = SitlVehicle(load_scenario("paper-2016"), SitlConfig(vehicle=2, seed=4, lockstep=True),
                                session=pair.b)
            rover.start()
            try:   # vehicle 2 is heard: the journal has its track
                assert wait_until(lambda: journal_event_count(tmp_path / "j.db", "vehicle") >= 1, 30)
            finally:
                rover.stop()
        (tmp_path / "j.db.lock").unlink()   # the journal moved to another host, say
        before = sorted(p.name for p in tmp_path.iterdir())
        with pytest.raises(ConfigError, match="holds the mission of vehicles"):
            Service(_config(tmp_path, "j.db"), session=pair.a).start()
        assert sorted(p.name for p in tmp_path.iterdir()) == before
        # with a tlog folder whose parents it made: they go too
        with pytest.raises(ConfigError, match="holds the mission of vehicles"):
            Service(_config(tmp_path, "j.db"), session=pair.a, tlog_dir=tmp_path / "logs" / "today").start()
        assert sorted(p.name for p in tmp_path.iterdir()) == before
    finally:
        pair.b.close()
        pair.a.close()


def test_a_missing_bearing_key_is_named_as_such(tmp_path):
    with pytest.raises(SecurityError, match="^bearing key file .* does not exist"):
        Service(_config(tmp_path, "j.db", bearing_key=str(tmp_path / "none.key")))
    run = _serve("--journal", "j.db", "--bearing-key", "none.key", cwd=tmp_path)
    assert run.returncode == 1 and "bearing key file" in run.stderr and "signing" not in run.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("payload", [b"not json", b"{}", b'{"status": 1}'])
def test_health_and_state_with_any_payload_are_read_only(tmp_path, payload):
    pair = open_zenoh_pair()
    try:
        with Service(_config(tmp_path, "j.db"), session=pair.a):
            for name in ("health", "state"):
                raw = query(pair.b, keys.service_queryable("robustloc", name), None, 10, "test")
                assert json.loads(raw)   # reachable
                replies = list(pair.b.get(keys.service_queryable("robustloc", name), payload=payload, timeout=10))
                body = json.loads(replies[0].ok.payload.to_bytes())
                assert body["ok"] is False and f"service/{name} is read-only" in body["error"]
    finally:
        pair.b.close()
        pair.a.close()


@pytest.mark.parametrize("free", [0, 8 * 1024])
def test_a_start_on_a_full_disk_is_one_line_and_leaves_nothing(tmp_path, free):
    """A journal on a disk with no room for its lock file's pid (0 bytes free), or for the
    database (8 KB): the start is refused with one line, the lock is not kept (its
    descriptor closed) and the disk holds what it held."""
    with tmpfs(tmp_path / "disk") as disk:
        fill_disk(disk, leave=free)
        journal = disk / "j.db"
        pair = open_zenoh_pair()
        try:
            with pytest.raises(ConfigError) as refused:
                Service(_config(disk, "j.db"), session=pair.a).start()
        finally:
            pair.b.close()
            pair.a.close()
        assert "\n" not in str(refused.value) and str(journal) in str(refused.value)
        if free == 0:
            assert "cannot write the journal's lock file" in str(refused.value)
        assert sorted(p.name for p in disk.iterdir()) == ["filler"]
        held = [os.readlink(f"/proc/self/fd/{fd}") for fd in os.listdir("/proc/self/fd")
                if os.path.exists(f"/proc/self/fd/{fd}")]
        assert not [h for h in held if h.startswith(str(journal))], held
        run = _serve("--journal", str(journal), "--max-steps", "0", "--zenoh-listen", _endpoint(), cwd=tmp_path)
        assert run.returncode == 1 and run.stdout == "", run.stdout + run.stderr
        err = run.stderr.strip().splitlines()
        assert len(err) == 1 and str(journal) in err[0], err
        assert free or "No space left on device" in err[0], err
        assert sorted(p.name for p in disk.iterdir()) == ["filler"]


def test_a_start_refused_in_a_read_only_folder_says_one_line_and_removes_nothing(tmp_path, read_only_folder):
    """A refused start removes only what it made: in a read-only folder it made nothing,
    so it warns of nothing (an unlink of a missing file there fails with EROFS)."""
    folder = read_only_folder.path
    (folder / "other.db").write_bytes(b"kept")
    read_only_folder.freeze()
    run = _serve("--journal", str(folder / "new.db"), "--max-steps", "0", "--zenoh-listen", _endpoint(),
                 cwd=tmp_path)
    assert run.returncode == 1 and run.stdout == "", run.stdout + run.stderr
    err = run.stderr.strip().splitlines()
    assert len(err) == 1 and "cannot open the journal's lock file" in err[0], err
    assert "cannot remove" not in run.stderr
    assert sorted(p.name for p in folder.iterdir()) == ["other.db"]
