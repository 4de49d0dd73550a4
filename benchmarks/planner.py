"""Planner benchmark: the service's decision against its floor, and the fast scoring
against the reference (rebuild per candidate).

    python benchmarks/planner.py [--steps 1000] [--rounds 400]

1. **The service's decision** (``service_plan_us``): a ServiceCore in process (no Zenoh,
   a real journal; step.py's rover, paper-2016, ``lag`` 5) is driven for ``--steps``
   bearings (K = 1000), then ``ServiceCore.plan`` — from the estimator's state to the
   heading: knowledge, guard, 360 candidates and the refinement, posterior-d — is timed,
   interleaved round by round with its floor: the same 360 candidates scored by one
   minimal numpy expression (the posterior-d criterion, constants precomputed, argmin; no
   guard, no refinement). ``floor_ratio`` = service / floor, both p50 of the same run.
   GraphEstimator.joint_covariance (a GTSAM joint marginal query) is timed beside it
   (``joint_query_us``) and, the estimator's answer held for the step,
   ``service_plan_us_given_joint``.
   The same decision with 9 other vehicles moving (their pending targets predicted as
   measured): ``plan_us_10_vehicles / plan_us_1_vehicle``, and against one other moving
   (``plan_us_10_vehicles / plan_us_2_vehicles``: the growth per vehicle). expected-d in the service at
   360 candidates: ``expected_plan_ms``; adaptive-d there with 500 steps left (its longest leg,
   20 blocks of 25 steps): ``adaptive_plan_ms``. ``same_as_reference``: the service's decision
   equals the tests' reference path (tests/planner_reference.py) on that state.
2. **Fast vs reference scoring** on a 120-step paper-2016 state (true path driven by the
   guarded uncertainty-d planner, bounded-uniform noise, pseudo-linear estimate, a (u_K, s)
   joint from the linearised batch graph): a full 360-candidate scoring per family on both
   paths (``speedup``, ``fast_us``, ``same_choice``), and one whole plan of the horizon
   rules (``plan_us_by_rule``).

Prints a table and, as the last line, one JSON object with those keys. Targets:
service_plan_us <= 150, floor_ratio <= 4, expected_plan_ms <= 5, adaptive_plan_ms <= 5,
plan_us_10_vehicles / plan_us_1_vehicle <= 1.3; speedup >= 100, fast_us <= 500.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
from pathlib import Path
import time

import numpy as np

from robustloc.errors import ObservabilityError
from robustloc.graphs import planner
from robustloc.graphs.criteria import NAMES, Criterion, pseudo_linear_estimate
from robustloc.graphs.guard import TrapGuard
from robustloc.graphs.models import azimuth, azimuth_gradient, motion_step, wrap_angle
from robustloc.graphs.policy import LOOKAHEAD_HORIZON, knowledge_from_estimator, next_heading, parse_rule
from robustloc.graphs.planner import (
    PlannerState,
    candidate_headings,
    candidate_scores,
    plan_heading,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from planner_reference import plan_heading_reference, reference_scores  # noqa: E402  (the tests' reference path)
from robustloc.service.journal import Journal  # noqa: E402
from robustloc.service.vehicles import Phase  # noqa: E402
from robustloc.sim.scenarios import Scenario, load_scenario  # noqa: E402
from step import Rover  # noqa: E402  (benchmarks/step.py: the service's step in process)

OTHERS = 9


def graph_joint_covariance(scn: Scenario, positions: np.ndarray, source: np.ndarray) -> np.ndarray:
    """(u_K, s) 4x4 joint covariance of the linearised batch graph at (positions, source).

    Variables u_1..u_K, s; u_1 fixed by a tight prior; odometry u_k - u_{k-1} with Q_k from
    the motion model; world-frame azimuth factors with sigma_m. What iSAM2 would report.
    """
    k = positions.shape[0]
    n = 2 * k + 2
    info = np.zeros((n, n))
    info[:2, :2] += np.eye(2) * 1e12
    d = np.diff(positions, axis=0)
    q = scn.motion_noise.step_covariance(np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1]))
    for i in range(1, k):
        w = np.linalg.inv(q[i - 1])
        a, b = slice(2 * i - 2, 2 * i), slice(2 * i, 2 * i + 2)
        info[a, a] += w
        info[b, b] += w
        info[a, b] -= w
        info[b, a] -= w
    g = azimuth_gradient(source, positions)
    for i in range(k):
        h = np.zeros(n)
        h[2 * i:2 * i + 2] = -g[i]
        h[-2:] = g[i]
        info += np.outer(h, h) / scn.bearing_std ** 2
    cov = np.linalg.inv(info)
    idx = [2 * k - 2, 2 * k - 1, n - 2, n - 1]
    return cov[np.ix_(idx, idx)]


def simulate_state(scn: Scenario, steps: int = 120, seed: int = 0, criterion: str = "uncertainty-d") -> PlannerState:
    """Drive the scenario for ``steps`` bearings and return the planner state after them."""
    rng = np.random.default_rng(seed)
    src, true = scn.source_array, scn.start_array.copy()
    believed = true.copy()
    noise, bound = scn.motion_noise, scn.bearing_bound
    pos, az = [believed.copy()], [wrap_angle(azimuth(src, true) + rng.uniform(-bound, bound))]
    heading = scn.start_heading
    for _ in range(1, steps):
        try:
            est = pseudo_linear_estimate(np.array(pos), np.array(az))
        except ObservabilityError:
            est = None
        if est is not None:
            st = PlannerState(np.array(pos), np.array(az), est, believed, scn.step, noise, scn.bearing_std, scn.model_sigma)
            heading = plan_heading(st, criterion, candidates=90, refine=False, guard=TrapGuard()).heading
        r, a = noise.sample(rng, heading, scn.step)
        true = motion_step(true, a, r)
        believed = motion_step(believed, heading, scn.step)
        pos.append(believed.copy())
        az.append(wrap_angle(azimuth(src, true) + rng.uniform(-bound, bound)))
    positions, azimuths = np.array(pos), np.array(az)
    est = pseudo_linear_estimate(positions, azimuths)
    return PlannerState(positions, azimuths, est, believed, scn.step, noise, scn.bearing_std, scn.model_sigma,
                        graph_joint_covariance(scn, positions, est))


def _median_us(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times))


def posterior_floor(know, candidates: int = 360):
    """The floor: posterior-d of ``candidates`` headings in one minimal numpy expression,
    every constant precomputed; returns a function giving the grid's best index."""
    a = candidate_headings(candidates)
    p = know.joint_cov
    e = p[:2, :2] - p[:2, 2:] - p[2:, :2] + p[2:, 2:]
    d, sig = p[2:, 2:] - p[2:, :2], p[2:, 2:]
    (e11, e12), (_, e22) = e.tolist()
    (d11, d12), (d21, d22) = d.tolist()
    (s11, s12), (_, s22) = sig.tolist()
    sx, sy = (float(v) for v in know.source)
    cx, cy = (float(v) for v in know.current)
    r, vm = know.step, know.bearing_std ** 2
    vr, vt = (r * know.motion.along_rel_std) ** 2, (r * know.motion.cross_rel_std) ** 2

    def floor() -> int:
        c, sn = np.cos(a), np.sin(a)
        dx, dy = sx - (cx + r * c), sy - (cy + r * sn)
        rho2 = dx * dx + dy * dy
        gx, gy = -dy / rho2, dx / rho2
        cc, ss, cs = c * c, sn * sn, c * sn
        q11, q12, q22 = vr * cc + vt * ss, (vr - vt) * cs, vr * ss + vt * cc
        inv = 1.0 / ((e11 + q11) * gx * gx + 2.0 * (e12 + q12) * gx * gy + (e22 + q22) * gy * gy + vm)
        px, py = d11 * gx + d12 * gy, d21 * gx + d22 * gy
        a11, a12, a22 = s11 - px * px * inv, s12 - px * py * inv, s22 - py * py * inv
        return int(np.argmin(a11 * a22 - a12 * a12))

    return floor


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def service_decision(steps: int, rounds: int) -> dict:
    """Part 1 of the module docstring."""
    with tempfile.TemporaryDirectory(prefix="robustloc-planner-") as tmp, Journal(Path(tmp) / "j.db") as journal:
        rover = Rover(journal, "posterior-d", lag=5, vehicles=tuple(range(1, 2 + OTHERS)))
        while len(rover.core.est.bearings) < steps:
            rover.step()
        core, est = rover.core, rover.core.est
        vs, others = core.vehicles[1], [core.vehicles[v] for v in range(2, 2 + OTHERS)]
        rule = parse_rule(core.config.criterion, guard=core.config.guard, candidates=core.config.candidates,
                          refine=core.config.refine)
        sc = core.mission_model
        know = knowledge_from_estimator(est, core.snapshot, 1, rule, step=core._step(), motion=sc.motion_noise,
                                        bearing_std=sc.bearing_std, model_sigma=sc.model_sigma)
        floor = posterior_floor(know)
        rng = np.random.default_rng(3)
        targets = [tuple(know.current + rng.uniform(-0.5, 0.5, 2)) for _ in others]

        def moving(count: int) -> None:
            for i, (o, t) in enumerate(zip(others, targets)):
                o.target, o.phase = (t, Phase.MOVING) if i < count else (None, Phase.IDLE)

        expected = dataclasses.replace(core.config, criterion="expected-d")
        # adaptive-d with 500 steps left: its longest leg, 20 blocks of 25 steps
        adaptive = dataclasses.replace(core.config, criterion="adaptive-d", max_steps=vs.steps + 500)
        joint_query = est.joint_covariance
        held = joint_query(1)
        times: dict[str, list[float]] = {k: [] for k in ("service", "floor", "joint", "given_joint", "one", "two",
                                                          "ten", "expected", "adaptive")}
        for i in range(rounds):
            times["service"].append(_timed(lambda: core.plan(vs)))
            times["floor"].append(_timed(floor))
            times["joint"].append(_timed(lambda: joint_query(1)))
            est.joint_covariance = lambda v: held.copy()      # the estimator's answer held for the step
            try:
                times["given_joint"].append(_timed(lambda: core.plan(vs)))
                times["one"].append(_timed(lambda: core.plan(vs)))
                moving(1)
                times["two"].append(_timed(lambda: core.plan(vs)))
                moving(OTHERS)
                times["ten"].append(_timed(lambda: core.plan(vs)))
                moving(0)
            finally:
                del est.joint_covariance
            if i % 20 == 0:
                t0 = time.process_time()
                core.plan(vs, config=expected)
                times["expected"].append(time.process_time() - t0)
                t0 = time.process_time()
                core.plan(vs, config=adaptive)
                times["adaptive"].append(time.process_time() - t0)
        heading, _label, _score = core.plan(vs)
        grid_best = candidate_headings(360)[floor()]
        ref = plan_heading_reference(PlannerState(know.positions, know.azimuths, know.source, know.current,
                                                  know.step, know.motion, know.bearing_std, know.model_sigma,
                                                  know.joint_cov),
                                     rule.criterion, candidates=360, refine=True, guard=TrapGuard())
        same = heading == next_heading(know, rule).heading == ref.heading
    p50 = {k: 1e6 * float(np.median(v)) for k, v in times.items()}
    return {"service_plan_us": round(p50["service"], 1), "floor_us": round(p50["floor"], 1),
            "floor_ratio": round(p50["service"] / p50["floor"], 2), "joint_query_us": round(p50["joint"], 1),
            "service_plan_us_given_joint": round(p50["given_joint"], 1),
            "floor_ratio_given_joint": round(p50["given_joint"] / p50["floor"], 2),
            "plan_us_1_vehicle": round(p50["one"], 1), "plan_us_2_vehicles": round(p50["two"], 1),
            "plan_us_10_vehicles": round(p50["ten"], 1),
            "plan_us_10_vehicles / plan_us_1_vehicle": round(p50["ten"] / p50["one"], 3),
            "plan_us_10_vehicles / plan_us_2_vehicles": round(p50["ten"] / p50["two"], 3),
            "expected_plan_ms": round(p50["expected"] / 1e3, 2),
            "adaptive_plan_ms": round(p50["adaptive"] / 1e3, 2), "same_as_reference": bool(same),
            "bearings": len(est.bearings), "heading": heading,
            "grid_heading_of_floor": float(grid_best)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000, help="bearings in the service's estimator (K)")
    ap.add_argument("--rounds", type=int, default=400, help="interleaved timing rounds")
    args = ap.parse_args()
    service = service_decision(args.steps, args.rounds)
    print(f"the service's decision, K = {service['bearings']} bearings, posterior-d, guard, 360 candidates + "
          f"refinement (p50 of {args.rounds} interleaved rounds):")
    for key in ("service_plan_us", "floor_us", "floor_ratio", "joint_query_us", "service_plan_us_given_joint",
                "floor_ratio_given_joint", "plan_us_1_vehicle", "plan_us_2_vehicles", "plan_us_10_vehicles",
                "plan_us_10_vehicles / plan_us_1_vehicle", "plan_us_10_vehicles / plan_us_2_vehicles",
                "expected_plan_ms", "adaptive_plan_ms", "same_as_reference"):
        print(f"  {key:42s}{service[key]}")
    scn = load_scenario("paper-2016")
    state = simulate_state(scn, steps=120, seed=0)
    headings = candidate_headings(360)
    rows, fast_us, ref_us, same = [], {}, {}, True
    for family in ("identification", "uncertainty", "posterior"):
        def fast():
            # a fresh state each time so the O(K) precomputation is included in the timing
            st = PlannerState(state.positions, state.azimuths, state.source, state.current, state.step,
                              state.motion, state.bearing_std, state.model_sigma, state.joint_cov)
            return candidate_scores(st, family, headings)
        fast_us[family] = _median_us(fast, 200)
        ref_us[family] = _median_us(lambda: reference_scores(state, family, headings), 3)
        f, r = fast(), reference_scores(state, family, headings)
        for name in NAMES:
            c = Criterion(family, name)
            fi, ri = c.best_index(f[name]), c.best_index(r[name])
            rel = float(np.max(np.abs(f[name] - r[name]) / np.maximum(np.abs(r[name]), 1e-300)))
            ok = fi == ri
            same &= ok
            rows.append((c.key, math.degrees(headings[fi]), math.degrees(headings[ri]), rel, ok))
    print(f"paper-2016 state: K={state.n_bearings} bearings, |s_hat - s*| = "
          f"{np.linalg.norm(state.source - scn.source_array):.4f} m, 360 candidates")
    print(f"{'family':16s}{'fast us':>10s}{'reference us':>15s}{'speedup':>10s}")
    for family in fast_us:
        print(f"{family:16s}{fast_us[family]:10.1f}{ref_us[family]:15.0f}{ref_us[family] / fast_us[family]:10.0f}")
    print(f"{'criterion':20s}{'fast deg':>10s}{'ref deg':>10s}{'max rel diff':>14s}  same")
    for key, fd, rd, rel, ok in rows:
        print(f"{key:20s}{fd:10.1f}{rd:10.1f}{rel:14.2e}  {ok}")
    # one whole plan (360 candidates + refinement, guard off) of the horizon rules, fresh state each time
    plan_us = {}
    for label, expectation in (("lookahead-d", False), ("expected-d", True)):
        def plan(expectation=expectation):
            st = PlannerState(state.positions, state.azimuths, state.source, state.current, state.step,
                              state.motion, state.bearing_std, state.model_sigma, state.joint_cov)
            return plan_heading(st, "posterior-d", guard=TrapGuard.off(), horizon=LOOKAHEAD_HORIZON,
                                expectation=expectation)
        plan_us[label] = _median_us(plan, 30)
        print(f"one {label} plan (horizon {LOOKAHEAD_HORIZON}, 360 candidates + refinement): {plan_us[label]:.0f} us")
    speedup = min(ref_us[f] / fast_us[f] for f in fast_us)
    print(json.dumps({**{k: v for k, v in service.items() if k not in ("heading", "grid_heading_of_floor")},
                      "speedup": round(speedup, 1), "fast_us": round(max(fast_us.values()), 1),
                      "same_choice": bool(same), "candidates": 360, "steps": state.n_bearings,
                      "fast_us_by_family": {k: round(v, 1) for k, v in fast_us.items()},
                      "reference_us_by_family": {k: round(v, 0) for k, v in ref_us.items()},
                      "plan_us_by_rule": {k: round(v, 0) for k, v in plan_us.items()},
                      "plan_kernel": planner.kernel_loaded()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
