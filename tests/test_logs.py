"""Logs in standard formats: the MAVLink .tlog of what the service sends and receives,
read back by pymavlink's mavlogdump.py as MAVExplorer would, and the CSV of the
estimates a journal implies."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import threading
from pathlib import Path

import jsonschema
import pytest
from conftest import wait_until
from mcap.reader import make_reader
from pymavlink import mavutil
from test_service import Mission

from robustloc.bridges import keys
from robustloc.bridges.framing import decode_frame, load_dialect, new_mavlink
from robustloc.bridges.messages import Estimate
from robustloc.bridges.tlog import TlogWriter
from robustloc.cli import main
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal

MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"


def dump(path: Path, types: str) -> list[dict]:
    """mavlogdump.py --format json of ``path``: one dict per message of ``types``."""
    done = subprocess.run([sys.executable, str(MAVLOGDUMP), "--format", "json", "--types", types, str(path)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    return [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]


def test_tlog_records_are_stamped_frames_pymavlink_reads(tmp_path):
    mav = new_mavlink(245, 191, load_dialect("ardupilotmega"))
    frames = [bytes(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav)),
              bytes(mav.set_position_target_local_ned_encode(7, 1, 1, 1, 3580, 1.5, -2.0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
                    .pack(mav))]
    with TlogWriter(tmp_path / "x.tlog") as tlog:
        tlog.write(frames[0], wall_time=1_700_000_000.25)
        tlog.write(frames[1], wall_time=1_700_000_001.5)
    raw = (tmp_path / "x.tlog").read_bytes()
    assert raw[:8] == int(1_700_000_000.25e6).to_bytes(8, "big") and raw[8:8 + len(frames[0])] == frames[0]
    log = mavutil.mavlink_connection(str(tmp_path / "x.tlog"))
    first, second = log.recv_match(), log.recv_match()
    assert first.get_type() == "HEARTBEAT" and abs(first._timestamp - 1_700_000_000.25) < 1e-6
    assert second.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and (second.x, second.y) == (1.5, -2.0)


def test_service_tlog_holds_every_target_it_sent_and_the_csv_every_estimate(tmp_path):
    m = Mission(tmp_path, steps=5)
    mav = new_mavlink(1, 1, load_dialect("ardupilotmega"))
    dialect = load_dialect("ardupilotmega")
    lock = threading.Lock()
    sent: list[tuple[float, float]] = []

    def on_frame(sample):   # every frame to the vehicle, as the vehicle's side of Zenoh sees it
        with lock:
            msg, error = decode_frame(mav, dialect, sample.payload.to_bytes())
        if error is None and msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            sent.append((msg.x, msg.y))

    wire = m.pair.b.declare_subscriber(keys.mavlink_in("robustloc", 1), on_frame)
    try:
        with Service(m.config, session=m.pair.a, tlog_dir=tmp_path / "tlogs") as svc:
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            assert wait_until(lambda: len(sent) >= 5, 5)
        m.stop_sims()
    finally:
        wire.undeclare()
        m.close()
    tlog = tmp_path / "tlogs" / "vehicle-1.tlog"
    targets = dump(tlog, "SET_POSITION_TARGET_LOCAL_NED")
    assert [(t["data"]["x"], t["data"]["y"]) for t in targets] == sent
    assert all(t["data"]["type_mask"] == 3580 and t["data"]["target_system"] == 1 for t in targets)
    # both directions: the rover's heartbeats (MAV_TYPE_GROUND_ROVER) and telemetry, the
    # service's (MAV_TYPE_ONBOARD_CONTROLLER)
    beats = dump(tlog, "HEARTBEAT")
    assert {b["data"]["type"] for b in beats} >= {10, 18}
    assert dump(tlog, "LOCAL_POSITION_NED")
    # the CSV of the journal's estimates: the very estimates the live run published
    assert main(["export", str(tmp_path / "journal.db"), "--format", "csv", "--out", str(tmp_path / "est.csv")]) == 0
    with (tmp_path / "est.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(m.estimates)
    for row, est in zip(rows, m.estimates):
        assert int(row["update"]) == est.step and bool(int(row["observable"])) == est.observable
        if est.observable:
            assert (float(row["source_x"]), float(row["source_y"])) == est.source
            (xx, xy), (_yx, yy) = est.source_cov
            assert (float(row["cov_xx"]), float(row["cov_xy"]), float(row["cov_yy"])) == (xx, xy, yy)
        x, y, _theta = est.poses[1]
        assert (float(row["vehicle_1_x"]), float(row["vehicle_1_y"])) == (x, y)
        assert float(row["wall_time"]) > 1.7e9
    # the MCAP: every journaled bearing, plan and odometry step, every estimate, each
    # valid against the JSON Schema its channel carries
    assert main(["export", str(tmp_path / "journal.db"), "--format", "mcap", "--out", str(tmp_path / "m.mcap")]) == 0
    with (tmp_path / "m.mcap").open("rb") as fh:
        messages = [(ch.topic, json.loads(msg.data), json.loads(sc.data), msg.log_time)
                    for sc, ch, msg in make_reader(fh).iter_messages()]
    with Journal(tmp_path / "journal.db") as j:
        journaled = {kind: [e.payload for e in j.events((kind,))] for kind in ("bearing", "plan", "odometry")}
    by_topic = {t: [obj for topic, obj, _s, _t in messages if topic == t]
                for t in ("/estimate", "/bearing", "/plan", "/odometry")}
    for kind, payloads in journaled.items():
        assert [{k: v for k, v in obj.items() if k not in ("type", "schema")} for obj in by_topic[f"/{kind}"]] \
            == payloads, kind
    assert [Estimate.from_dict(obj).source for obj in by_topic["/estimate"]] == [e.source for e in m.estimates]
    assert [p["score"] for p in by_topic["/plan"]] == [p.score for p in m.plans]
    for topic, obj, schema, _t in messages:
        assert jsonschema.Draft202012Validator(schema).is_valid(obj), (topic, obj)
    assert [t for *_x, t in messages] == sorted(t for *_x, t in messages)


def test_demo_writes_vehicle_1_tlog(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--steps", "3", "--out", str(out), "--quiet"]) == 0
    targets = dump(out / "vehicle-1.tlog", "SET_POSITION_TARGET_LOCAL_NED")
    assert len(targets) >= 3


def test_demo_on_a_fleet_scenario_runs_every_vehicle(tmp_path):
    """``robustloc demo --scenario fleet-3.toml``: three SITL rovers, each from its own start,
    one service planning them all; a tlog per vehicle with its targets, every vehicle's
    steps counted, and the truth of each vehicle starting at its scenario start."""
    import json

    from robustloc.sim.scenarios import load_scenario

    from robustloc.demo import DemoOptions, run_demo_mission

    fleet = Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "fleet-3.toml"
    scenario = load_scenario(fleet)
    out = tmp_path / "demo"
    result = run_demo_mission(DemoOptions(out=out, steps=4, scenario=str(fleet), quiet=True))
    assert result.completed and result.steps == 4 * scenario.n_vehicles == 12
    written = json.loads((out / "result.json").read_text())
    assert written["steps"] == 12 and written["vehicle_steps"] == {"1": 4, "2": 4, "3": 4}   # the table's too
    for v in range(1, scenario.n_vehicles + 1):
        assert len(dump(out / f"vehicle-{v}.tlog", "SET_POSITION_TARGET_LOCAL_NED")) >= 4, v
        first = next(r for r in result.truth if r["vehicle"] == v)
        assert (first["x"], first["y"]) == pytest.approx(scenario.for_vehicle(v).start, abs=1e-9), v
    assert (out / "trajectory.png").stat().st_size > 0
    # each rover draws its own bearing noise: the errors of the first bearings differ
    errors = {v: [r["bearing"]["measured"] - r["bearing"]["true"] for r in result.truth
                  if r["vehicle"] == v and "bearing" in r][:4] for v in range(1, scenario.n_vehicles + 1)}
    assert all(len(e) == 4 for e in errors.values()), errors
    assert errors[1] != errors[2] and errors[2] != errors[3] and errors[1] != errors[3], errors
