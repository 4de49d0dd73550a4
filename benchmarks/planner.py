"""Planner benchmark: fast (rank-one, vectorised) vs reference (rebuild per candidate).

Builds a 120-step paper-2016 state by simulating the scenario (true path driven by the
guarded uncertainty-d planner, bounded-uniform motion and bearing noise, pseudo-linear
estimate), adds a (u_K, s) joint covariance from the linearised batch factor graph, then
times a full 360-candidate scoring per family on both paths.

Prints a table and, as the last line, one JSON object:
``{"speedup", "fast_us", "same_choice", "fast_us_by_family", "reference_us_by_family", ...}``
where ``fast_us`` is the worst family's median microseconds per 360-candidate scoring and
``speedup`` the smallest per-family ratio reference/fast. Targets: speedup >= 100, fast_us <= 500.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
import time

import numpy as np

from robustloc.errors import ObservabilityError
from robustloc.graphs.criteria import NAMES, Criterion, pseudo_linear_estimate
from robustloc.graphs.guard import TrapGuard
from robustloc.graphs.models import azimuth, azimuth_gradient, motion_step, wrap_angle
from robustloc.graphs.policy import LOOKAHEAD_HORIZON
from robustloc.graphs.planner import (
    PlannerState,
    candidate_headings,
    candidate_scores,
    plan_heading,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from planner_reference import reference_scores  # noqa: E402  (the tests' slow reference path)
from robustloc.sim.scenarios import Scenario, load_scenario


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


def main() -> int:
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
    print(json.dumps({"speedup": round(speedup, 1), "fast_us": round(max(fast_us.values()), 1),
                      "same_choice": bool(same), "candidates": 360, "steps": state.n_bearings,
                      "fast_us_by_family": {k: round(v, 1) for k, v in fast_us.items()},
                      "reference_us_by_family": {k: round(v, 0) for k, v in ref_us.items()},
                      "plan_us_by_rule": {k: round(v, 0) for k, v in plan_us.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
