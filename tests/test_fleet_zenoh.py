"""The service's rounds (``ServiceConfig.rounds``) and a fleet over the real thing.

In process (ServiceCore, its journal a real SQLite file, MAVLink through pymavlink's codec):
a round waits for every vehicle and goes in vehicle by vehicle, and a vehicle that never
arrives holds it only until the tick's timeouts re-plan it. Over real Zenoh: the service
(service.daemon.Service) driving three lockstep SITL rovers (sim.sitl.SitlVehicle, each on
its own session) plans as the comparison's fleet run of the same scenario and seed
(sim.compare_run.simulate_run)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conftest import open_zenoh_pair, wait_until, zenoh_config
from pymavlink.dialects.v20 import ardupilotmega as M
from test_policy import Outputs  # the service's outputs, keeping the targets it sends

from robustloc.graphs.estimator import EstimatorConfig
from robustloc.service.config import ServiceConfig
from robustloc.service.core import ServiceCore
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.sim.compare_run import COLUMNS, PATH_COLUMNS, RunSpec, simulate_run
from robustloc.sim.rover import LegKind, RoverMotion
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

FLEET = Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "fleet-3.toml"
IDS = (1, 2, 3)
STEPS, SEED, RUN = 15, 7, 2
#: the one-vehicle lockstep test's tolerances (MAVLink's float32 positions enter the odometry)
HEADING_TOL, ESTIMATE_TOL = 1e-4, 1e-3


def _gap(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


def served_fleet(tmp_path: Path, rule: str) -> tuple[list, tuple[float, float]]:
    """Run the mission; (the journaled plans in order: (vehicle, heading, target x, y), the
    service's final source estimate)."""
    fleet = load_scenario(FLEET)
    # timeouts a loaded machine does not reach: a re-plan would make the paths incomparable
    config = ServiceConfig(vehicles=IDS, max_steps=STEPS, criterion=rule, scenario=str(FLEET), rounds=True,
                           journal=str(tmp_path / f"{rule}.db"), lag=EstimatorConfig().lag,
                           arrival_timeout=60.0, bearing_timeout=30.0)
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
            assert svc.core.counters["rejected.mission"] == 0, svc.core.rejections   # no timeout re-planned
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


# --- rounds in process ---------------------------------------------------------------------------

class Fleet:
    """ServiceCore with ``rounds`` and three rovers (sim.rover.RoverMotion) on a test clock."""

    def __init__(self, tmp_path: Path, **cfg) -> None:
        self.scn = load_scenario(FLEET)
        self.config = ServiceConfig(vehicles=IDS, max_steps=STEPS, scenario=str(FLEET), rounds=True,
                                    journal=str(tmp_path / "j.db"), **cfg)
        self.now = 100.0
        self.out = Outputs()
        self.journal = Journal(self.config.journal)
        self.core = ServiceCore(self.config, self.journal, self.out, clock=lambda: self.now)
        self.mavs = {v: M.MAVLink(None, srcSystem=v, srcComponent=M.MAV_COMP_ID_AUTOPILOT1) for v in IDS}
        self.rovers = {v: RoverMotion(self.scn, vehicle=v, seed=(SEED, RUN)) for v in IDS}
        self.readings: dict[int, list] = {v: [] for v in IDS}
        for v in IDS:
            self.rovers[v].bearing_sinks.append(self.readings[v].append)
        self.t = {v: 0.1 for v in IDS}

    def wire(self, v, msg):
        return self.mavs[v].decode(bytearray(msg.pack(self.mavs[v])))

    def heartbeat(self, v):
        hb = self.mavs[v].heartbeat_encode(M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED, 15, 4)
        self.core.handle_mavlink(v, self.wire(v, hb), self.now)

    def arrive(self, v):
        """Vehicle v drives to its latest target (if any), reports its position and bearing; a flush."""
        targets = [(x, y) for w, x, y in self.out.targets if w == v]
        if targets and self.core.vehicles[v].target is not None:
            self.rovers[v].start_leg(np.array(targets[-1]), LegKind.GUIDED, 0.0, self.scn.motion_noise)
            self.rovers[v].finish_leg()
            self.t[v] = round(self.t[v] + 0.1, 3)
        x, y = self.rovers[v].belief
        msg = self.mavs[v].local_position_ned_encode(int(round(self.t[v] * 1000)), x, y, 0, 0, 0, 0)
        self.core.handle_mavlink(v, self.wire(v, msg), self.now)
        self.rovers[v].take_bearing("bearing", self.t[v], self.scn.bearing_noise_model)
        self.core.handle_bearing_payload(v, self.readings[v][-1].to_message().to_bytes(), self.now)
        self.now += 0.01
        self.core.flush(self.now)

    def sent(self) -> list[int]:
        return [v for v, _x, _y in self.out.targets]

    def close(self):
        self.journal.close()


def test_a_round_waits_for_every_vehicle_and_goes_in_vehicle_by_vehicle(tmp_path):
    f = Fleet(tmp_path)
    try:
        for v in IDS:
            f.heartbeat(v)
        for v in (3, 2):          # the first looks, in reverse: nothing is updated or planned yet
            f.arrive(v)
            f.core.tick(f.now)
            assert f.core.counters["updates"] == 0 and f.sent() == []
        f.arrive(1)
        assert f.core.counters["updates"] == 1 and f.sent() == [1, 2, 3]
        for v in (2, 3):          # round 1's reports from vehicles 2 and 3: held
            f.arrive(v)
            assert f.core.counters["updates"] == 1 and len(f.sent()) == 3
        f.arrive(1)
        assert f.core.counters["updates"] == 2 and f.sent() == [1, 2, 3] * 2
        events = [(e.kind, e.vehicle) for e in f.journal.events(("odometry", "bearing", "update"))]
        # each update's reports vehicle by vehicle, whatever order they came in
        assert events == [("bearing", 1), ("bearing", 2), ("bearing", 3), ("update", None),
                          ("odometry", 1), ("bearing", 1), ("odometry", 2), ("bearing", 2),
                          ("odometry", 3), ("bearing", 3), ("update", None)]
    finally:
        f.close()
    # the headings are the comparison's, vehicle 1 first, as in the arrival order 1, 2, 3
    headings, _targets, _final = compared_fleet("posterior-d")
    for v in IDS:
        cur = f.scn.starts[v - 1]
        for k, (x, y) in enumerate([(x, y) for w, x, y in f.out.targets if w == v]):
            assert _gap(math.atan2(y - cur[1], x - cur[0]), headings[v][k]) < HEADING_TOL
            cur = np.array([x, y], dtype=np.float32).astype(float)


def test_a_vehicle_that_never_arrives_holds_the_round_only_until_it_is_re_planned(tmp_path):
    f = Fleet(tmp_path, arrival_timeout=1.0, max_resends=1)
    try:
        for v in IDS:
            f.heartbeat(v)
        for v in IDS:
            f.arrive(v)
        assert f.sent() == [1, 2, 3]
        f.arrive(1)
        f.arrive(2)               # vehicle 3 never gets there
        assert f.core.counters["updates"] == 1
        for _ in range(30):       # 3 s of ticks, heartbeats kept alive
            f.now += 0.1
            for v in IDS:
                f.heartbeat(v)
            f.core.tick(f.now)
        # one re-send, then re-planned: the round's update, and every vehicle decides in turn
        assert f.core.counters["command.target_resent"] == 1
        assert f.core.counters["updates"] == 2
        assert f.sent() == [1, 2, 3, 3, 1, 2, 3], f.sent()
    finally:
        f.close()


# --- vehicles on one spot --------------------------------------------------------------------------

@pytest.mark.parametrize("rule", ["identification-d", "posterior-d", "adaptive-d", "random"])
def test_vehicles_starting_on_one_spot_degenerate_nothing(rule):
    """Three vehicles at one start (the same position and heading): their first bearings give
    the source no range (no estimate is observable), yet nothing raises, no plan fails, no
    update is rolled back, every error is finite, and the planning rules reach an observable
    estimate as the vehicles part."""
    from robustloc.sim.scenarios import PRESETS, VehicleStart

    scn = PRESETS["paper-2016"].with_(vehicles=(VehicleStart((0.0, 0.0)), VehicleStart((0.0, 0.0))))
    res = simulate_run(RunSpec(scn, rule, "graph", 1, 0, 40))
    assert (res.crash, res.planner_errors, res.failures) == ("", 0, 0)
    err, obs = COLUMNS.index("error"), COLUMNS.index("observable")
    assert all(math.isfinite(r[err]) for r in res.rows)
    assert res.rows[0][obs] == 0                                   # one spot: bearings alone give no range
    if rule != "random":
        assert any(r[obs] for r in res.rows) and res.rows[-1][err] < 0.5
    x, y = PATH_COLUMNS.index("robot_x"), PATH_COLUMNS.index("robot_y")
    last = [(p[x], p[y]) for p in res.paths if p[2] == 40]
    assert min(math.dist(a, b) for a in last for b in last if a is not b) > 0   # they parted


def test_a_stop_journals_a_held_round(tmp_path):
    f = Fleet(tmp_path)
    try:
        for v in IDS:
            f.heartbeat(v)
        for v in IDS:
            f.arrive(v)
        f.arrive(2)
        f.arrive(1)               # held: vehicle 3 has not reported
        assert f.journal.count("update") == 1
        f.core.shutdown()
        bearings = [e.vehicle for e in f.journal.events(("bearing",))]
        assert f.journal.count("update") == 2 and bearings == [1, 2, 3, 1, 2]
    finally:
        f.close()
