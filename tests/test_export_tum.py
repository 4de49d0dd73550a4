"""``robustloc export JOURNAL --format tum``: one TUM trajectory per vehicle and one of the
source, with the poses and source estimates the live run published."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from conftest import wait_until
from test_service import Mission

from robustloc.cli import main
from robustloc.graphs.estimator import EstimateSnapshot
from robustloc.service.daemon import Service
from robustloc.service.export import tum_paths, tum_trajectories, yaw_quaternion


def read_tum(path) -> np.ndarray:
    """A TUM file as an (N, 8) array, the format's own way: whitespace-separated, # comments."""
    return np.loadtxt(path, comments="#", ndmin=2)


def test_export_tum_writes_each_vehicle_and_the_source(tmp_path, capsys):
    m = Mission(tmp_path, steps=30)    # long enough to become observable, with placeholders before
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            assert wait_until(lambda: len(m.estimates) >= 5, 5)
        m.stop_sims()
    finally:
        m.close()
    out = tmp_path / "traj.tum"
    assert main(["export", str(tmp_path / "journal.db"), "--format", "tum", "--out", str(out)]) == 0
    paths = tum_paths(out, ("vehicle-1", "source"))
    said = capsys.readouterr().out.splitlines()
    assert said[:2] == [str(paths["vehicle-1"]), str(paths["source"])]
    # the count names the files written, not the --out path, which is none of them
    assert said[2].endswith("journal events, in 2 TUM files") and str(out) not in said[2], said
    assert not out.exists()
    veh, src = read_tum(paths["vehicle-1"]), read_tum(paths["source"])
    assert veh.shape[1] == 8 and src.shape[1] == 8
    for traj in (veh, src):
        assert np.all(np.diff(traj[:, 0]) > 0) and traj[0, 0] > 1.7e9   # strictly increasing Unix times
        assert np.allclose(np.linalg.norm(traj[:, 4:8], axis=1), 1.0)   # unit quaternions
        assert np.all(traj[:, 3] == 0.0)
    # the last row: the pose and the source of the last estimate the service published
    last = m.estimates[-1]
    x, y, theta = last.poses[1]
    assert tuple(veh[-1, 1:3]) == pytest.approx((x, y), abs=1e-12)
    qz, qw = veh[-1, 6], veh[-1, 7]
    assert math.remainder(2 * math.atan2(qz, qw) - theta, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    assert tuple(src[-1, 1:3]) == pytest.approx(last.source, abs=1e-12)
    # one row per update with a pose (the updates of a mission have distinct wall times)
    assert len(veh) == len({e.step for e in m.estimates if 1 in e.poses})
    # the source only where it is observable: exactly the CSV export's observable rows, at their
    # wall times, none of the placeholder estimates before (which the CSV has, flagged 0)
    table = tmp_path / "est-observable.csv"
    assert main(["export", str(tmp_path / "journal.db"), "--format", "csv", "--out", str(table)]) == 0
    with table.open() as fh:
        rows = list(csv.DictReader(fh))
    observed = [r for r in rows if r["observable"] == "1"]
    assert observed and any(r["observable"] == "0" and r["source_x"] for r in rows)   # placeholders exist
    assert len(src) == len(observed) < len(veh)
    assert np.allclose(src[:, 0], [float(r["wall_time"]) for r in observed], rtol=0, atol=1e-6)
    assert np.allclose(src[:, 1:3], [(float(r["source_x"]), float(r["source_y"])) for r in observed], atol=1e-12)
    # an existing output is refused (nothing written) unless --force, for every format
    paths["vehicle-1"].write_text("keep\n")
    assert main(["export", str(tmp_path / "journal.db"), "--format", "tum", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{paths['vehicle-1']} exists: give --force" in err and len(err.strip().splitlines()) == 1
    assert paths["vehicle-1"].read_text() == "keep\n"
    for fmt in ("csv", "mcap"):
        target = tmp_path / f"est.{fmt}"
        target.write_text("keep\n")
        assert main(["export", str(tmp_path / "journal.db"), "--format", fmt, "--out", str(target)]) == 1
        assert target.read_text() == "keep\n"
        assert main(["export", str(tmp_path / "journal.db"), "--format", fmt, "--out", str(target), "--force"]) == 0
        assert target.read_bytes() != b"keep\n"
    assert main(["export", str(tmp_path / "journal.db"), "--format", "tum", "--out", str(out), "--force"]) == 0
    assert len(read_tum(paths["vehicle-1"])) == len(veh)


def test_tum_source_rows_only_where_the_source_is_observable():
    def snap(step, observable):
        return EstimateSnapshot(step=step, source=np.array([float(step), 1.0]), source_cov=None,
                                poses={1: (0.0, 0.0, 0.0)}, observable=observable, reason="" if observable else "why",
                                bearings=step, update_ms=0.0)
    rows = tum_trajectories([(10.0 + k, snap(k, k >= 3)) for k in range(1, 6)])
    assert [r[0] for r in rows["source"]] == [13.0, 14.0, 15.0] and rows["source"][0][1] == 3.0
    assert len(rows["vehicle-1"]) == 5
    # never observable: no source trajectory at all (no empty file)
    assert list(tum_trajectories([(10.0, snap(1, False))])) == ["vehicle-1"]


def test_tum_rows_keep_time_strictly_increasing():
    def snap(step, x):
        return EstimateSnapshot(step=step, source=None, source_cov=None, poses={2: (x, 0.0, 0.5)},
                                observable=False, reason="", bearings=step, update_ms=0.0)
    rows = tum_trajectories([(10.0, snap(1, 0.0)), (10.0, snap(2, 1.0)), (None, snap(3, 2.0)), (11.0, snap(4, 3.0))])
    assert list(rows) == ["vehicle-2"]
    assert [(r[0], r[1]) for r in rows["vehicle-2"]] == [(10.0, 1.0), (11.0, 3.0)]   # the later of two at t=10
    assert rows["vehicle-2"][0][4:] == yaw_quaternion(0.5)
    assert tum_paths("/x/run", ["source"])["source"].name == "run-source.tum"
