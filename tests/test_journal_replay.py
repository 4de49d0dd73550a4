"""A journal replays the same wherever it is read, and a restart on it says what it
overrides.

The journal records the scenario's resolved mission model with the estimator settings,
so ``replay``, ``export`` and a restarted service rebuild the live graph from any working
directory and whatever the scenario file says now; an older journal that recorded only
the scenario's path still opens where the path resolves, and says why where it does not.
A restart keeps the journal's configuration and names each asked-for setting it
overrides. Real demo runs, real SQLite files, real ``robustloc`` processes.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import free_port, wait_service_reachable

from robustloc.errors import ConfigError, InputError
from robustloc.graphs.mission import MAX_HEADING_BOUND_DEG
from robustloc.scenario_files import load_mission
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.journal import Journal
from robustloc.service.recovery import journaled_estimator_config, replay_events
from test_fuzz_service import FakeOutputs
from test_journal import OneRover

SCENARIO = "bearing_bound_deg = 5\n"
EDITED = "bearing_bound_deg = 5\nstep_rel_bound = 0.5\nheading_bound_deg = 10\n"
TIMEOUT = 600   # s for one command on a loaded machine


def robustloc(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "robustloc", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=TIMEOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def serve_started_then_stopped(*args: str) -> tuple[int, str, str, str]:
    """``robustloc serve ARGS`` (a free loopback port): its start line once it runs, then
    SIGTERM; (exit status, the start line, the rest of stdout, stderr)."""
    proc = subprocess.Popen([sys.executable, "-m", "robustloc", "serve", *args,
                             "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        line = proc.stdout.readline()   # the start line, once the service runs
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, line, out, err


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> Path:
    """A demo's folder: ``s.toml`` (bearings +-5 deg) and ``out/journal.db`` of 25 steps."""
    run = tmp_path_factory.mktemp("demo")
    (run / "s.toml").write_text(SCENARIO)
    done = robustloc("demo", "--scenario", "s.toml", "--out", "out", "--quiet", "--steps", "25", cwd=run)
    assert done.returncode == 0, done.stderr
    return run


def test_replay_and_export_do_not_depend_on_where_the_scenario_file_is_or_what_it_says(demo_run, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "s.toml").write_text(SCENARIO)
    (run / "out").mkdir()
    for f in (demo_run / "out").glob("journal.db*"):
        (run / "out" / f.name).write_bytes(f.read_bytes())
    journal = run / "out" / "journal.db"
    first = robustloc("replay", "out/journal.db", "--every", "1", cwd=run)
    assert first.returncode == 0 and first.stderr == "", first.stderr
    assert len(first.stdout.splitlines()) > 20
    csv_first = robustloc("export", "out/journal.db", "--format", "csv", "--out", str(tmp_path / "a.csv"), cwd=run)
    assert csv_first.returncode == 0, csv_first.stderr

    (run / "s.toml").write_text(EDITED)   # another noise model: would build another graph
    edited = robustloc("replay", "out/journal.db", "--every", "1", cwd=run)
    (run / "s.toml").rename(tmp_path / "moved.toml")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    moved = robustloc("replay", str(journal), "--every", "1", cwd=elsewhere)
    csv_moved = robustloc("export", str(journal), "--format", "csv", "--out", "b.csv", cwd=elsewhere)
    for done in (edited, moved, csv_moved):
        assert done.returncode == 0 and done.stderr == "", done.stderr
    assert edited.stdout == first.stdout and moved.stdout == first.stdout
    assert (elsewhere / "b.csv").read_text() == (tmp_path / "a.csv").read_text()

    # the edit does matter: the graph built from the file as it reads now ends elsewhere
    with Journal(journal) as j:
        events = list(j.events())
    recorded = journaled_estimator_config(events, ServiceConfig(journal=str(journal)))
    assert recorded.mission().bearing_bound_deg == 5 and recorded.mission().step_rel_bound == 0.01
    _est, same = replay_events(events, recorded)
    _est, other = replay_events(events, recorded.with_mission(load_mission(tmp_path / "moved.toml")))
    assert same[-1].source.tolist() != other[-1].source.tolist()


def test_an_older_journal_without_the_scenarios_contents_opens_where_its_path_resolves(demo_run, tmp_path):
    """A journal of an older version recorded the scenario by its path only: replayed where
    the path resolves it is read as the file is now (with a warning); elsewhere one line
    says why, exit 1."""
    run = tmp_path / "run"
    (run / "out").mkdir(parents=True)
    (run / "s.toml").write_text(SCENARIO)
    for f in (demo_run / "out").glob("journal.db*"):
        (run / "out" / f.name).write_bytes(f.read_bytes())
    new = robustloc("replay", "out/journal.db", cwd=run)
    with sqlite3.connect(run / "out" / "journal.db") as db:   # what an older version wrote
        n = db.execute("UPDATE events SET payload = json_remove(payload, '$.estimator.mission') "
                       "WHERE kind = 'config'").rowcount
    assert n >= 1
    here = robustloc("replay", "out/journal.db", cwd=run)
    assert here.returncode == 0 and here.stdout == new.stdout
    assert "older version" in here.stderr
    away = robustloc("replay", str(run / "out" / "journal.db"), cwd=tmp_path)
    err = away.stderr.strip().splitlines()
    assert away.returncode == 1 and len(err) == 1, away.stderr
    assert "older version" in err[0] and "s.toml" in err[0] and "Traceback" not in away.stderr


def _recorded_journal(tmp_path: Path) -> tuple[Path, Path, list[float]]:
    """A journal of 12 steps with s.toml (+-5 deg), lag 10, its criterion changed live to
    lookahead-d; the scenario file, and the live core's last source estimate."""
    scenario = tmp_path / "s.toml"
    scenario.write_text(SCENARIO)
    (tmp_path / "j").mkdir()
    rig = OneRover(tmp_path / "j" / "j.db", lag=10, scenario=str(scenario))
    try:
        for i in range(12):
            if i == 6:
                rig.core.change_config({"criterion": "lookahead-d"})
            rig.step()
        live = rig.core.snapshot.source.tolist()
    finally:
        rig.journal.close()
    return tmp_path / "j" / "j.db", scenario, live


def test_a_restart_keeps_the_journals_configuration_and_names_what_it_overrides(tmp_path):
    path, scenario, live = _recorded_journal(tmp_path)
    scenario.write_text(EDITED)
    asked = ServiceConfig(vehicles=(1,), journal=str(path), max_steps=0, candidates=36, refine=False,
                          criterion="posterior-d", lag=20, estimator="implicit", scenario=str(scenario))
    with Journal(path) as journal:
        core = ServiceCore(asked, journal, FakeOutputs(), clock=lambda: 300.0)
        assert (core.config.criterion, core.config.lag, core.config.estimator) == ("lookahead-d", 10, "graph")
        assert core.mission_model.step_rel_bound == 0.01 and core.mission_model.bearing_bound_deg == 5
        assert core.est.config.lag == 10 and type(core.est).__name__ == "GraphEstimator"
        assert core.snapshot.source.tolist() == live            # the live graph, rebuilt
        assert set(core.overridden) == {"criterion", "lag", "estimator", "scenario"}
        assert core.overridden["criterion"] == ("posterior-d", "lookahead-d")
        assert "step_rel_bound 0.5" in core.overridden["scenario"][0]
        assert "step_rel_bound 0.01" in core.overridden["scenario"][1]
        restart = [e.payload for e in journal.events(("config",))][-1]
    assert restart["reason"] == "restart" and restart["config"]["criterion"] == "lookahead-d"
    assert restart["estimator"]["lag"] == 10 and restart["estimator"]["mission"]["step_rel_bound"] == 0.01
    # a restart asking for what the journal holds overrides nothing
    same = ServiceConfig(vehicles=(1,), journal=str(path), max_steps=0, candidates=36, refine=False,
                         criterion="lookahead-d", lag=10, scenario=str(scenario)).with_mission(core.mission_model)
    with Journal(path) as journal:
        assert ServiceCore(same, journal, FakeOutputs(), clock=lambda: 400.0).overridden == {}


def test_serve_on_a_journal_warns_for_each_flag_it_overrides_and_starts_with_the_effective_values(tmp_path):
    """A restart asking for another criterion and lag, its --scenario file gone since."""
    path, scenario, _live = _recorded_journal(tmp_path)
    scenario.rename(tmp_path / "moved.toml")   # --scenario names a file gone: the journal kept its contents
    code, line, out, err = serve_started_then_stopped("--vehicle", "1", "--journal", str(path), "--criterion",
                                                      "posterior-d",
                                                      "--lag", "20", "--scenario", str(scenario), "--candidates", "36")
    assert code == 0, err
    assert "criterion lookahead-d" in line and "lag 10" in line and "estimator graph" in line, line
    warnings = [w for w in err.splitlines() if w.startswith("robustloc serve: warning:")]
    assert len(warnings) == 3, err
    gone, = (w for w in warnings if "scenario file not found" in w)
    assert "resumes with the contents the journal" in gone
    criterion, = (w for w in warnings if "--criterion posterior-d" in w)
    lag, = (w for w in warnings if "--lag 20" in w)
    assert "recorded criterion lookahead-d" in criterion and "config set" in criterion
    assert "recorded lag 10" in lag and "new --journal" in lag
    assert "stopped cleanly" in out


def test_serve_on_a_completed_journal_says_it_is_completed_not_that_the_mission_resumes(demo_run, tmp_path):
    """The demo's journal (its 25 steps done: completed), served again with another budget and
    rule: one line says the mission is completed and nothing is commanded, and the flags'
    lines name the completed mission's settings, not a resume nor a ``config set`` the
    completed mission refuses."""
    for f in (demo_run / "out").glob("journal.db*"):
        (tmp_path / f.name).write_bytes(f.read_bytes())
    code, line, out, err = serve_started_then_stopped("--vehicle", "1", "--journal", str(tmp_path / "journal.db"),
                                                      "--max-steps", "200", "--criterion", "lookahead-d")
    assert code == 0, err
    warnings = [w for w in err.splitlines() if w.startswith("robustloc serve: warning:")]
    assert len(warnings) == 3, err
    assert "holds a completed mission (step budget met: 25 steps per vehicle)" in warnings[0], warnings
    assert "no vehicle is commanded" in warnings[0] and "new --journal" in warnings[0]
    budget, = (w for w in warnings if "--max-steps 200" in w)
    rule, = (w for w in warnings if "--criterion lookahead-d" in w)
    for w in (budget, rule):
        assert "completed mission keeps its recorded" in w and "resumes" not in w and "config set" not in w, w
    assert "recorded max_steps 25" in budget and "recorded criterion posterior-d" in rule


def test_a_restarted_service_answers_estimate_and_plan_as_before_and_counts_the_journals_events(tmp_path):
    """A real service on a journal of 12 steps (real Zenoh, its own session and a client's):
    a get on ``estimate`` answers the restored estimate at once (before any new input) and
    one on ``plan`` the vehicle's last plan; ``service/state`` counts every event in the file."""
    import json

    from conftest import open_zenoh_pair, query_json
    from robustloc.bridges import keys
    from robustloc.service.daemon import Service

    path, _scenario, live = _recorded_journal(tmp_path)
    with sqlite3.connect(path) as db:
        before = db.execute("SELECT COUNT(*) FROM events").fetchone()[0]
        last_plan = json.loads(db.execute("SELECT payload FROM events WHERE kind='plan' ORDER BY seq DESC "
                                          "LIMIT 1").fetchone()[0])
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(path), autostart=False, max_steps=0, candidates=36,
                           refine=False)
    try:
        with Service(config, session=pair.a) as svc:
            wait_service_reachable(pair.b)
            state = query_json(pair.b, keys.service_queryable("robustloc", "state"))
            replies = [r.ok.payload.to_bytes() for r in pair.b.get(keys.estimate("robustloc"), timeout=10) if r.ok]
            assert len(replies) == 1, "no reply on estimate after the restart"
            est = json.loads(replies[0])
            assert est["step"] == state["estimate"]["step"] == 12 and est["source"] == live
            plans = [json.loads(r.ok.payload.to_bytes()) for r in pair.b.get(keys.plan("robustloc"), timeout=10)
                     if r.ok]
            assert [p["vehicle"] for p in plans] == [1] and plans[0]["target"] == last_plan["target"]
            assert state["journal"]["events"] == svc.journal.count() == before + 1   # + the restart's config
    finally:
        pair.b.close()
        pair.a.close()


def test_a_restart_that_leaves_out_a_vehicle_of_the_journal_is_refused_one_that_adds_one_warns(tmp_path):
    """Vehicle 1 made a dozen steps; a restart with --vehicle 2 alone would drop its steps and
    targets while its poses and bearings stay in the rebuilt estimate: refused, one line,
    nothing written. With --vehicle 1 --vehicle 2 the mission goes on, vehicle 1's steps
    kept, and the line names vehicle 2 as joining."""
    path, scenario, live = _recorded_journal(tmp_path)
    asked = ServiceConfig(vehicles=(1, 2), journal=str(path), max_steps=0, candidates=36, refine=False,
                          scenario=str(scenario))
    with Journal(path) as journal:
        core = ServiceCore(asked, journal, FakeOutputs(), clock=lambda: 300.0)
        steps = core.vehicles[1].steps
        assert core.joined == [2] and steps >= 10 and core.vehicles[2].steps == 0
        assert core.snapshot.source.tolist() == live
    with Journal(path) as journal:
        events = len(list(journal.events()))
    only2 = robustloc("serve", "--vehicle", "2", "--journal", str(path), "--scenario", str(scenario),
                      "--candidates", "36", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", cwd=tmp_path)
    err = only2.stderr.strip().splitlines()
    assert only2.returncode == 1 and len(err) == 1, only2.stderr
    assert "leave out [1]" in err[0] and f"vehicle 1: {steps} steps" in err[0], err
    assert "--vehicle 1 --vehicle 2" in err[0] and "Traceback" not in only2.stderr, err
    with Journal(path) as journal:
        assert len(list(journal.events())) == events
    code, line, _out, err = serve_started_then_stopped("--vehicle", "1", "--vehicle", "2", "--journal", str(path),
                                                       "--scenario", str(scenario), "--candidates", "36")
    assert code == 0 and "vehicles [1, 2]" in line, err
    joined = [w for w in err.splitlines() if "join it" in w]
    assert len(joined) == 1 and "vehicles [1]" in joined[0] and "vehicles [2] join it" in joined[0], err


def test_a_bearing_journaled_wider_than_the_models_cap_is_replayed_at_the_cap_not_lost():
    """Journals written before the bearing std cap (BEARING_STD_MAX) may hold wider bearings:
    replay takes them at the cap; a NaN sigma is still refused as before."""
    from robustloc.graphs.estimator import GraphEstimator
    from robustloc.graphs.records import BEARING_STD_MAX
    from robustloc.service.recovery import apply_event

    est = GraphEstimator()
    apply_event(est, ("vehicle", {"vehicle": 1, "start": [0.0, 0.0, 0.0]}))
    apply_event(est, ("bearing", {"vehicle": 1, "azimuth": 0.5, "frame": "world", "sigma": 1.0, "pose_index": 0}))
    assert len(est.bearings) == 1 and est.bearings[0].sigma == BEARING_STD_MAX
    with pytest.raises(InputError):
        apply_event(est, ("bearing", {"vehicle": 1, "azimuth": 0.6, "frame": "world", "sigma": float("nan"),
                                      "pose_index": 0}))
    assert len(est.bearings) == 1


def test_replay_json_prints_every_estimate_unless_every_is_given(demo_run, capsys):
    from robustloc.cli import main

    journal = str(demo_run / "out" / "journal.db")
    assert main(["replay", journal, "--every", "1"]) == 0
    table = capsys.readouterr().out.splitlines()[1:]          # below its header: one line per estimate
    assert len(table) > 20
    assert main(["replay", journal, "--json"]) == 0
    objects = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [o["update"] for o in objects] == [int(line.split()[0]) for line in table]
    assert main(["replay", journal, "--json", "--every", "10"]) == 0
    thinned = [json.loads(line)["update"] for line in capsys.readouterr().out.splitlines()]
    assert thinned == [o["update"] for i, o in enumerate(objects) if i % 10 == 0 or i == len(objects) - 1]
    assert main(["replay", journal]) == 0                     # the table still samples every 10th
    assert len(capsys.readouterr().out.splitlines()) - 1 == len(thinned)


def _with_heading_bound(demo_run: Path, to: Path, bound: float) -> Path:
    """A copy of the demo's journal whose recorded mission has ``heading_bound_deg = bound``
    (what a version without MAX_HEADING_BOUND_DEG wrote)."""
    to.mkdir()
    for f in (demo_run / "out").glob("journal.db*"):
        (to / f.name).write_bytes(f.read_bytes())
    with sqlite3.connect(to / "journal.db") as db:
        n = db.execute("UPDATE events SET payload = json_set(payload, '$.estimator.mission.heading_bound_deg', ?) "
                       "WHERE kind = 'config'", (bound,)).rowcount
    assert n >= 1
    return to / "journal.db"


def test_a_journal_past_the_heading_limit_replays_and_exports_as_it_ran_with_a_warning_and_never_resumes(
        demo_run, tmp_path):
    """A journal recorded with a heading_bound_deg 5 deg past MAX_HEADING_BOUND_DEG: replay and
    export rebuild the graph it ran with (not one clamped to the limit) and say on one line that
    its estimates are biased; serve on it is refused, one line, nothing written."""
    limit, past = MAX_HEADING_BOUND_DEG, MAX_HEADING_BOUND_DEG + 5
    wide = _with_heading_bound(demo_run, tmp_path / "wide", past)
    at_limit = _with_heading_bound(demo_run, tmp_path / "limit", limit)
    replays = {}
    for name, journal in (("wide", wide), ("limit", at_limit)):
        replays[name] = robustloc("replay", str(journal), "--json", cwd=tmp_path)
        assert replays[name].returncode == 0, replays[name].stderr
    assert replays["limit"].stderr == ""
    warning, = replays["wide"].stderr.splitlines()
    assert warning == (f"robustloc replay: warning: the journal {wide} records heading_bound_deg {past:g}, past the {limit:g} deg "
                       "the odometry model holds: its estimates are biased and overconfident (docs/estimator.md)")
    last = {name: json.loads(done.stdout.splitlines()[-1]) for name, done in replays.items()}
    assert last["wide"]["update"] == last["limit"]["update"] >= 25
    assert last["wide"]["source"] != last["limit"]["source"]   # the wider odometry model, as the run had it
    exported = robustloc("export", str(wide), "--format", "csv", "--out", str(tmp_path / "w.csv"), cwd=tmp_path)
    assert exported.returncode == 0 and exported.stderr.splitlines() == [warning.replace("replay", "export", 1)]
    assert len((tmp_path / "w.csv").read_text().splitlines()) == last["wide"]["update"] + 1

    with sqlite3.connect(wide) as db:
        before = db.execute("SELECT COUNT(*) FROM events").fetchone()[0]
    served = robustloc("serve", "--journal", str(wide), "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}",
                       cwd=tmp_path)
    err = served.stderr.strip().splitlines()
    assert served.returncode == 1 and len(err) == 1 and "Traceback" not in served.stderr, served.stderr
    assert err[0].startswith(f"robustloc serve: error: journal {wide} records heading_bound_deg {past:g}, past the {limit:g} deg")
    assert "replay and export still read it" in err[0] and "new --journal" in err[0], err
    with sqlite3.connect(wide) as db:
        assert db.execute("SELECT COUNT(*) FROM events").fetchone()[0] == before
    with Journal(wide) as j:   # in process: the same refusal, whatever the asked config says
        events = list(j.events())
    with pytest.raises(ConfigError, match=f"records heading_bound_deg {past:g}"):
        journaled_estimator_config(events, ServiceConfig(journal=str(wide)))
    assert journaled_estimator_config(events, ServiceConfig(journal=str(wide)),
                                      read_only=True).mission().heading_bound_deg == past
