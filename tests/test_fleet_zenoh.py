"""A fleet over the real thing: the service (service.daemon.Service) on a real Zenoh session
driving three lockstep SITL rovers (sim.sitl.SitlVehicle, each on its own session) over
MAVLink, in rounds (``ServiceConfig.rounds``), against the comparison's fleet run of the same
scenario and seed (sim.compare_run.simulate_run)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conftest import open_zenoh_pair, wait_until, zenoh_config
from robustloc.graphs.estimator import EstimatorConfig
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.sim.compare_run import COLUMNS, PATH_COLUMNS, RunSpec, simulate_run
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

FLEET = Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "fleet-3.toml"
IDS = (1, 2, 3)
ROUNDS = True
STEPS, SEED, RUN = 15, 7, 2
#: the one-vehicle lockstep test's tolerances (MAVLink's float32 positions enter the odometry)
HEADING_TOL, ESTIMATE_TOL = 1e-4, 1e-3


def _gap(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


def served_fleet(tmp_path: Path, rule: str) -> tuple[list, tuple[float, float]]:
    """Run the mission; (the journaled plans in order: (vehicle, heading, target x, y), the
    service's final source estimate)."""
    fleet = load_scenario(FLEET)
    config = ServiceConfig(vehicles=IDS, max_steps=STEPS, criterion=rule, scenario=str(FLEET), rounds=ROUNDS,
                           journal=str(tmp_path / f"{rule}.db"), lag=EstimatorConfig().lag)
    pair = open_zenoh_pair()
    extra: list[zenoh.Session] = []
    try:
        # vehicle 1 on the pair's second session, vehicles 2 and 3 each on its own
        for _ in IDS[1:]:
            s = zenoh.open(zenoh_config(connect=(pair.endpoint,)))
            extra.append(s)
            assert wait_until(lambda s=s: list(s.info.peers_zid()), 10), "a rover's session did not connect"
        sims = [SitlVehicle(fleet, SitlConfig(vehicle=v, seed=(SEED, RUN), lockstep=True), session=s)
                for v, s in zip(IDS, [pair.b, *extra])]
        with Service(config, session=pair.a) as svc:
            for sim in sims:
                sim.start()
            try:
                assert svc.wait(timeout=120), f"mission did not complete: {svc.core.state()['mission']}"
            finally:
                for sim in sims:
                    sim.stop()
            source = tuple(svc.core.state()["estimate"]["source"])
    finally:
        for s in extra:
            s.close()
        pair.b.close()
        pair.a.close()
    with Journal(config.journal) as j:
        plans = [(e.vehicle, e.payload["heading"], *e.payload["target"][:2]) for e in j.events(("plan",))]
    return plans, source


def compared_fleet(rule: str, **kw) -> tuple[dict, dict, tuple[float, float]]:
    """The comparison's run: per vehicle its headings and the targets the service would take
    (the believed position, its start plus the commanded steps, plus the next step), and the
    final estimate."""
    fleet = load_scenario(FLEET)
    ref = simulate_run(RunSpec(fleet, rule, "graph", kw.get("run", RUN), SEED, STEPS,
                               share_targets=kw.get("share_targets", True)))
    h = PATH_COLUMNS.index("heading")
    headings = {v: [p[h] for p in ref.paths if p[3] == v] for v in IDS}
    targets = {}
    for v in IDS:
        steps = fleet.step * np.stack([np.cos(headings[v]), np.sin(headings[v])], axis=1)
        targets[v] = fleet.starts[v - 1] + np.cumsum(steps, axis=0)
    last = ref.rows[-1]
    return headings, targets, (last[COLUMNS.index("est_x")], last[COLUMNS.index("est_y")])


@pytest.mark.parametrize("rule", ["posterior-d", "identification-d", "adaptive-d"])
def test_the_service_over_zenoh_drives_a_fleet_as_the_comparison_does(tmp_path, rule):
    """Every round: the three plans in one update, vehicle 1 first, each seeing the targets
    decided before it; headings and targets the comparison's step by step, final estimate
    the comparison's. Negative controls: vehicles planning alone, and another run's noise,
    are far from what the service did."""
    plans, source = served_fleet(tmp_path, rule)
    assert [p[0] for p in plans] == list(IDS) * STEPS            # in rounds, vehicle 1 first
    headings, targets, final = compared_fleet(rule)
    served = {v: [p for p in plans if p[0] == v] for v in IDS}
    for v in IDS:
        gaps = [_gap(p[1], c) for p, c in zip(served[v], headings[v], strict=True)]
        assert max(gaps) < HEADING_TOL, (rule, v, max(gaps), int(np.argmax(gaps)))
        off = np.hypot(*(np.array([p[2:] for p in served[v]]) - targets[v]).T)
        assert off.max() < 1e-6, (rule, v, off.max())              # float32 telemetry plus a step
    assert math.dist(source, final) < ESTIMATE_TOL, (source, final)
    # the check can fail: the same comparison with each vehicle planning alone, or run 3's noise
    for control in (dict(share_targets=False), dict(run=RUN + 1)):
        other, _t, _f = compared_fleet(rule, **control)
        worst = max(_gap(p[1], c) for v in IDS for p, c in zip(served[v], other[v]))
        assert worst > 1e-3, (rule, control, worst)
