"""The service over the lockstep SITL against the comparison's run: heading and estimate gaps.

    python benchmarks/lockstep.py [--rules posterior-d,identification-d,lookahead-d,uncertainty-d]
                                  [--steps 120] [--seed 7] [--runs 0,1,2]

For each rule and run, the service (``robustloc.service.daemon.Service``) drives the
lockstep SITL rover seeded ``[seed, run]`` over real Zenoh sessions on 127.0.0.1 and
MAVLink, and the comparison simulates its run ``run`` of the same scenario and seed
(``sim.compare_run.simulate_run``, the same estimator settings). Both take headings with
``graphs.policy.next_heading``; what differs is MAVLink's float32 positions in the SITL.
A fleet's scenario (``--scenario examples/scenarios/fleet-3.toml``): one SITL rover per
vehicle, each on its own Zenoh session, and the service in ``rounds`` (the comparison's
lockstep rounds); every vehicle's headings are compared. ``--floor EPS``: also the
comparison against itself with every start moved EPS m north (float32's size at 1 m is
6e-8 m), the gaps a rule's own sensitivity makes (``floor_*``). Prints one line per pair
and, last, one JSON object ``{"max_heading_diff_rad", "max_final_estimate_diff_m",
"pairs"}``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import tempfile
from pathlib import Path

from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.graphs.estimator import EstimatorConfig
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.demo import free_tcp_port
from robustloc.service.journal import Journal
from robustloc.sim.compare_run import COLUMNS, PATH_COLUMNS, RunSpec, simulate_run
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle


#: timeouts a loaded machine does not reach: a re-plan would make the paths incomparable
PATIENT = dict(arrival_timeout=60.0, bearing_timeout=30.0)


def served(scenario_name: str, rule: str, seed: int, run: int, steps: int, tmp: Path) -> tuple[dict, list[float]]:
    """({vehicle: headings the service journaled, in order}, its final source estimate)."""
    scenario = load_scenario(scenario_name)
    ids = tuple(range(1, scenario.n_vehicles + 1))
    config = ServiceConfig(vehicles=ids, max_steps=steps, criterion=rule, scenario=scenario_name,
                           journal=str(tmp / f"{rule}-{run}.db"), lag=EstimatorConfig().lag, rounds=len(ids) > 1,
                           **PATIENT)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = open_session(ZenohSettings(listen=(endpoint,)))
    rovers = [open_session(ZenohSettings(connect=(endpoint,))) for _ in ids]
    try:
        sims = [SitlVehicle(scenario, SitlConfig(vehicle=v, seed=(seed, run), lockstep=True), session=b)
                for v, b in zip(ids, rovers)]
        with Service(config, session=a) as svc:
            with contextlib.ExitStack() as stack:
                for sim in sims:
                    stack.enter_context(sim)
                if not svc.wait(timeout=600):
                    raise SystemExit(f"{rule} run {run}: the mission did not complete")
            source = svc.core.state()["estimate"]["source"]
            replans = svc.core.counters["rejected.mission"]   # a timeout re-planned a vehicle
    finally:
        for b in rovers:
            b.close()
        a.close()
    with Journal(config.journal) as j:
        plans = [(e.vehicle, e.payload["heading"]) for e in j.events(("plan",))]
    if replans:
        raise SystemExit(f"{rule} run {run}: {replans} re-plan(s) after an arrival or bearing timeout "
                         "(a loaded machine): the paths are no longer comparable; run it again")
    return {v: [h for w, h in plans if w == v] for v in ids}, source


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rules", default="posterior-d,identification-d,lookahead-d,uncertainty-d")
    ap.add_argument("--scenario", default="paper-2016")
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--runs", default="0,1,2")
    ap.add_argument("--floor", type=float, default=0.0, help="m; 0 = no floor")
    args = ap.parse_args()
    scenario = load_scenario(args.scenario)
    moved = scenario.with_(start=(scenario.start[0] + args.floor, scenario.start[1]), vehicles=tuple(
        dataclasses.replace(v, start=(v.start[0] + args.floor, v.start[1])) for v in scenario.vehicles))
    worst_h = worst_e = 0.0
    floor_h = floor_e = 0.0
    pairs = 0
    with tempfile.TemporaryDirectory() as tmp:
        for rule in args.rules.split(","):
            for run in (int(r) for r in args.runs.split(",")):
                headings, source = served(args.scenario, rule, args.seed, run, args.steps, Path(tmp))
                ref = simulate_run(RunSpec(scenario, rule, "graph", run, args.seed, args.steps))
                h = PATH_COLUMNS.index("heading")
                compared = {v: [p[h] for p in ref.paths if p[3] == v] for v in headings}
                diff = [abs(math.remainder(x - y, 2 * math.pi)) for v in headings
                        for x, y in zip(headings[v], compared[v], strict=True)]
                last = ref.rows[-1]
                gap = math.dist(source, (last[COLUMNS.index("est_x")], last[COLUMNS.index("est_y")]))
                worst_h, worst_e, pairs = max(worst_h, max(diff)), max(worst_e, gap), pairs + 1
                worst = diff.index(max(diff))
                floor = ""
                if args.floor:
                    alt = simulate_run(RunSpec(moved, rule, "graph", run, args.seed, args.steps))
                    fh = max(abs(math.remainder(p[h] - q[h], 2 * math.pi)) for p, q in zip(ref.paths, alt.paths))
                    fe = math.dist(last[COLUMNS.index("est_x"):COLUMNS.index("est_y") + 1],
                                   alt.rows[-1][COLUMNS.index("est_x"):COLUMNS.index("est_y") + 1])
                    floor_h, floor_e = max(floor_h, fh), max(floor_e, fe)
                    floor = f"; starts moved {args.floor:g} m: {fh:.2e} rad, {fe:.2e} m"
                print(f"{rule:18s} run {run}: {len(diff)} headings of {len(headings)} vehicle(s), largest gap "
                      f"{max(diff):.2e} rad (vehicle {worst // args.steps + 1}, step {worst % args.steps + 1}), "
                      f"final estimates {gap:.2e} m apart{floor}", flush=True)
    floors = {"floor_shift_m": args.floor, "floor_max_heading_diff_rad": floor_h,
              "floor_max_final_estimate_diff_m": floor_e} if args.floor else {}
    print(json.dumps({"max_heading_diff_rad": worst_h, "max_final_estimate_diff_m": worst_e, "pairs": pairs,
                      "steps": args.steps, "scenario": args.scenario, **floors}))


if __name__ == "__main__":
    main()
