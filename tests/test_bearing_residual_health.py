"""The bearings' global test on the service's health (``bearing_residual``) and its warning:
the core on its own clock (bearings exact, so far less noisy than told: one line at once,
none again within BEARING_RESIDUAL_WARNING_INTERVAL, one more after it); and the SITL rover
over real Zenoh with a goniometer twice as noisy as its data sheet says (the mismatch
scenario sigma-told-half) against a service told paper-2016's std: health, read with a
get, calls the bearings noisier than told, the log says so, and with ``covariance_scale =
"residual"`` the published covariance carries the factor."""

from __future__ import annotations

import logging
from pathlib import Path

from conftest import open_zenoh_pair, query_json, wait_until
from test_faults_reboot import Rovers

from robustloc.bridges import keys
from robustloc.graphs.variance import VARIANCE_TEST_ALPHA
from robustloc.service import estimator_warnings
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

MISMATCH = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "mismatch" / "sigma-told-half.toml"


def _residual_lines(records) -> list[str]:
    return [r.getMessage() for r in records if r.getMessage().startswith("the bearings are ")]


def test_exact_bearings_are_less_noisy_than_told_on_health_and_said_once_a_minute(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="robustloc")
    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        assert rig.core.health(worker_alive=True)["bearing_residual"] is None   # no source yet
        for _ in range(40):
            rig.step(1)
        assert rig.core.snapshot.observable
        # the innovations count once the source's std is a tenth of its range (graphs.variance)
        for _ in range(60):
            if rig.core.health(worker_alive=True)["bearing_residual"] is not None:
                break
            rig.step(1)
        got = rig.core.health(worker_alive=True)["bearing_residual"]
        assert got is not None and got["verdict"] == "less noisy than told", got
        assert got["p_under"] < VARIANCE_TEST_ALPHA and got["factor"] < 0.01 and got["dof"] == got["bearings"]
        assert got["statistic"] == "innovations"
        assert got["covariance_scale"] == "model" and got["covariance_factor"] == 1.0
        assert rig.core.health(worker_alive=True)["status"] == "ok"   # a model to check, not a fault
        lines = _residual_lines(caplog.records)
        assert len(lines) == 1 and "less noisy than told" in lines[0], lines
        for _ in range(5):
            rig.step(1)
        assert len(_residual_lines(caplog.records)) == 1   # within the interval: nothing more
        rig.now += estimator_warnings.BEARING_RESIDUAL_WARNING_INTERVAL
        rig.step(1)
        assert len(_residual_lines(caplog.records)) == 2
    finally:
        rig.journal.close()


def test_a_goniometer_twice_as_noisy_as_told_is_seen_on_health_over_zenoh(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="robustloc")
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=0, candidates=36, journal=str(tmp_path / "j.db"),
                           covariance_scale="residual")
    sitl = SitlVehicle(load_scenario(MISMATCH), SitlConfig(vehicle=1, seed=5, lockstep=False,
                                                           params=(("SIM_BRG_RATE", 20.0),)),
                       session=pair.b)
    key = keys.service_queryable("robustloc", "health")
    try:
        with Service(config, session=pair.a) as svc, sitl:
            def noisier():
                got = query_json(pair.b, key).get("bearing_residual")
                return got if got and got["verdict"] == "noisier than told" and got["bearings"] >= 40 else None
            got = wait_until(noisier, 180, interval=0.5)
            assert got, query_json(pair.b, key)
            assert got["p_over"] < VARIANCE_TEST_ALPHA and 2.0 < got["factor"] < 8.0, got
            assert got["covariance_scale"] == "residual" and got["covariance_factor"] == round(got["factor"], 4)
            est = svc.core.est

            def scaled():   # (the worker updates meanwhile: read until one update's three agree)
                vt, snap, cov = est.variance_test, svc.core.snapshot, est._source_cov
                return vt.covariance_factor > 1.0 and \
                    abs(snap.source_cov[0, 0] - vt.covariance_factor * cov[0, 0]) <= 1e-9 * abs(snap.source_cov[0, 0])
            assert wait_until(scaled, 30, interval=0.05)
    finally:
        pair.b.close()
        pair.a.close()
    lines = _residual_lines(caplog.records)
    assert lines and "noisier than told" in lines[0] and "scaled by" in lines[0], lines
