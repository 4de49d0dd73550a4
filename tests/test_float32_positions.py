"""Missions far from the local origin: MAVLink's float32 LOCAL_POSITION_NED is too coarse
there for the arrival tolerance, so demo, sim and serve refuse them with a reason and
compare (no MAVLink) says so in its summary."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.cli import main
from robustloc.errors import ConfigError
from robustloc.scenario_files import (FLOAT32_SPACING_FRACTION, arrival_tolerance, float32_problem, float32_reach,
                                      float32_spacing)
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.journal import Journal
from robustloc.sim.compare import compare
from robustloc.sim.scenarios import load_scenario

from test_fuzz_service import FakeOutputs

PAPER = load_scenario("paper-2016")
#: the researcher's geometry: 1e5 m out, where float32 spacing is 7.8 mm (the tolerance is 1 mm)
OFFSET = 'name = "offset"\nstart = [100000.0, 100000.0]\nsource = [100000.0, 100001.0]\n'
#: paper-2016 moved as far out as a 1 cm step allows (reach 1001.05 m < 1024 m), five steps
NEAR = 'name = "near"\nstart = [1000.0, 1000.0]\nsource = [1000.0, 1001.0]\nsteps = 5\n'


@pytest.mark.parametrize("tolerance", [1e-4, 1e-3, 0.2, 3.0])
def test_the_reach_is_where_the_float32_spacing_passes_a_tenth_of_the_tolerance(tolerance):
    reach = float32_reach(tolerance)
    below = float(np.nextafter(np.float32(reach), np.float32(0)))
    assert float32_spacing(below) <= FLOAT32_SPACING_FRACTION * tolerance < float32_spacing(reach)
    assert float32_problem(below, tolerance) is None and float32_problem(-below, tolerance) is None
    why = float32_problem(reach, tolerance)
    assert why is not None and "float32" in why and "local origin" in why and "\n" not in why


def test_paper_2016_and_its_moved_copy_fly_the_researchers_offset_does_not():
    assert arrival_tolerance(PAPER.step) == pytest.approx(1e-3) and arrival_tolerance(PAPER.step, 0.05) == 0.05
    assert PAPER.mavlink_problem() is None and load_scenario("field-100m").mavlink_problem() is None
    near = PAPER.with_(name="near", start=(1000.0, 1000.0), source=(1000.0, 1001.0), steps=5)
    assert near.reach == pytest.approx(1001.05) and near.mavlink_problem() is None
    # the whole run's path bounds the reach of a short run; twice the range that of a long one
    assert PAPER.with_(start=(1000.0, 1000.0), source=(1000.0, 1001.0)).reach == pytest.approx(1002.2)
    assert near.with_(steps=10**6).reach == pytest.approx(1003.0)
    edge = near.with_(start=(1021.0, 1021.0), source=(1021.0, 1022.0))     # reach 1022.05 m
    assert edge.mavlink_problem() is None and edge.with_(steps=10**6).mavlink_problem() is not None   # 1024 m
    # a looser tolerance lets the same geometry fly (the service's arrival_tolerance setting)
    far = PAPER.with_(name="offset", start=(1e5, 1e5), source=(1e5, 1e5 + 1.0))
    with pytest.raises(ConfigError, match=r"^scenario 'offset' cannot be flown over MAVLink: .*spacing at 100002 m "
                                          r"is 0\.00781 m, not well below the arrival tolerance 0\.001 m"):
        far.check_mavlink()
    far.check_mavlink(tolerance=0.1)


@pytest.mark.parametrize("argv", [
    ["demo", "--scenario", "{tmp}/offset.toml", "--out", "{tmp}/out", "--timeout", "60"],
    ["sim", "--no-zenoh", "--udp", "udpout:127.0.0.1:9", "--scenario", "{tmp}/offset.toml"],
])
def test_demo_and_sim_refuse_a_far_geometry_in_one_line_and_write_nothing(tmp_path, capsys, argv):
    (tmp_path / "offset.toml").write_text(OFFSET)
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot be flown over MAVLink" in err[0] and "float32" in err[0], err
    assert "0.00781 m" in err[0] and "0.001 m" in err[0] and "local origin" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.slow
def test_the_demo_completes_a_geometry_just_inside_the_limit(tmp_path, capsys):
    (tmp_path / "near.toml").write_text(NEAR)
    code = main(["demo", "--scenario", str(tmp_path / "near.toml"), "--out", str(tmp_path / "out"),
                 "--timeout", "240", "--quiet"])
    out = capsys.readouterr().out
    assert code == 0 and "mission                       completed" in out, out
    assert "steps                         5" in out, out


def _position(core, x: float, y: float, ms: int) -> None:
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mav.local_position_ned_encode(ms, x, y, 0, 0, 0, 0)
    msg.pack(mav)
    core.handle_mavlink(1, mav.decode(bytearray(msg.get_msgbuf())), ms / 1000.0)


def test_the_service_refuses_a_position_too_far_out_for_its_tolerance_with_a_counted_reason(tmp_path):
    """paper-2016's 1 mm tolerance: 1030 m is past the 1024 m bound (refused, counted, on
    diagnostics, the vehicle not registered); 1000 m is inside (registered)."""
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    with Journal(config.journal) as journal:
        outputs = FakeOutputs()
        core = ServiceCore(config, journal, outputs)
        _position(core, 1030.0, 0.0, 1000)
        vs = core.vehicles[1]
        assert core.counters["rejected.mavlink"] == 1 and not vs.telemetry and vs.first_position is None
        reason = core.rejections[-1].reason
        assert "vehicle 1 LOCAL_POSITION_NED (1030, 0) m cannot be flown" in reason and "float32" in reason, reason
        assert any("float32" in r.reason for d in outputs.diagnostics for r in d.last_rejections)
        health = core.health(worker_alive=True)   # health says so while its positions are refused
        assert health["status"] == "degraded" and any(
            r.startswith("vehicle 1: its positions are refused: MAVLink's LOCAL_POSITION_NED is float32")
            for r in health["reasons"]), health["reasons"]
        _position(core, 1031.0, 0.0, 1050)   # the next ones: counted, not one rejection line each
        assert core.counters["rejected.mavlink"] == 2 and len(core.rejections) == 1
        _position(core, 1000.0, 0.0, 1100)
        assert core.counters["rejected.mavlink"] == 2 and len(vs.telemetry) == 1
        assert not any("positions are refused" in r for r in core.health(worker_alive=True)["reasons"])


def test_the_service_takes_its_own_arrival_tolerance(tmp_path):
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False, arrival_tolerance=0.1)
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, FakeOutputs())
        _position(core, 1e5, 1e5, 1000)
        assert core.counters.get("rejected.mavlink", 0) == 0 and len(core.vehicles[1].telemetry) == 1


def test_compare_runs_a_far_geometry_and_says_it_cannot_be_flown(tmp_path):
    (tmp_path / "offset.toml").write_text(OFFSET)
    res = compare(str(tmp_path / "offset.toml"), runs=1, steps=3, strategies="identification-d", figures=False,
                  out=tmp_path / "far")
    assert "float32" in res.summary["mavlink_problem"]
    written = json.loads((tmp_path / "far" / "summary.json").read_text())
    assert written["mavlink_problem"] == res.summary["mavlink_problem"]
    assert "**This geometry cannot be flown over MAVLink**" in (tmp_path / "far" / "summary.md").read_text()
    res = compare("paper-2016", runs=1, steps=3, strategies="identification-d", figures=False, out=tmp_path / "near")
    assert res.summary["mavlink_problem"] is None
    assert "cannot be flown" not in (tmp_path / "near" / "summary.md").read_text()
    assert math.isfinite(res.summary["initial_range"])
