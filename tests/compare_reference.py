"""The comparison's one-robot loop as it was before fleets: the reference a one-vehicle
scenario's rows must still equal value for value (tests/test_fleet_compare.py).

A second copy of the run on purpose, as tests/planner_reference.py is of the planner: it
calls the same helpers (sensors, estimator, decision rule, oracle) in the one-robot order.
"""

from __future__ import annotations

import math

import numpy as np

from robustloc.errors import RobustlocError
from robustloc.graphs.estimator import EstimatorConfig, make_estimator
from robustloc.graphs.models import wrap_angle
from robustloc.graphs.policy import Decision, knowledge_from_estimator, next_heading, parse_rule
from robustloc.sim.compare_run import CrlbAccumulator, RunSpec, _nees, run_seed
from robustloc.sim.oracle import info_bound, is_oracle, oracle_heading, oracle_horizon
from robustloc.sim.sensors import Goniometer, noise_streams


def one_robot_rows(spec: RunSpec) -> tuple:
    """The rows of one run, one robot (the loop before fleets)."""
    scn = spec.scenario
    ss = run_seed(spec.seed, spec.run)
    seed_word = int(ss.generate_state(1)[0])
    rng_motion, rng_bearing, rng_strategy = noise_streams(ss)
    src = scn.source_array
    u_true = scn.start_array.copy()
    th_true = scn.start_heading
    motion, step, noise = scn.motion_noise, scn.step, scn.bearing_noise_model
    frame = scn.sensor_frame
    gonio = Goniometer(src, frame, rng_bearing)
    oracle = is_oracle(spec.strategy)
    rule = None if oracle else parse_rule(spec.strategy, guard=spec.guard, candidates=spec.candidates)
    initial_range = float(np.hypot(*(src - u_true)))
    est = make_estimator(spec.estimator, EstimatorConfig(bearing_std=scn.bearing_std, motion=motion))
    est.add_vehicle(1, (u_true[0], u_true[1], th_true))
    crlb = CrlbAccumulator(src, scn.bearing_std)

    def bearing() -> float:
        return gonio.measure(1, 0.0, u_true, th_true, noise).azimuth

    est.add_bearing(1, bearing(), frame=frame)
    crlb.add(u_true)
    snap = est.update()
    rows = []
    failures = planner_errors = 0
    crash = ""
    alpha = float(est.pose(1)[2])
    for k in range(1, spec.steps + 1):
        if oracle:
            dec = oracle_heading(crlb.info, src, u_true, step=step, bearing_std=scn.bearing_std,
                                 initial_range=initial_range, horizon=oracle_horizon(spec.strategy, spec.steps - k + 1), candidates=spec.candidates)
        elif not crash:
            know = knowledge_from_estimator(est, snap, 1, rule, step=step, motion=motion, bearing_std=scn.bearing_std,
                                            model_sigma=scn.model_sigma, reference_range=initial_range,
                                            steps_left=spec.steps - k + 1)
            try:
                dec = next_heading(know, rule, rng_strategy)
            except RobustlocError:
                planner_errors += 1
                dec = Decision(float(wrap_angle(know.own_azimuth - math.pi / 2)), math.nan, "", "planner-error")
        else:
            dec = Decision(alpha, math.nan, "", "estimator-crash")
        alpha = dec.heading
        r_true, a_true = motion.sample(rng_motion, alpha, step)
        u_true = u_true + r_true * np.array([math.cos(a_true), math.sin(a_true)])
        th_true = a_true
        m_meas = bearing()
        crlb.add(u_true)
        if not crash:
            try:
                est.add_odometry(1, step * np.array([math.cos(alpha), math.sin(alpha)]), alpha)
                est.add_bearing(1, m_meas, frame=frame)
                snap = est.update()
            except (RobustlocError, RuntimeError, IndexError, ValueError) as exc:
                # an estimator bug must not kill a whole comparison: record it, count the run
                first = (str(exc).strip().splitlines() or [""])[0]
                crash = f"step {k}: {type(exc).__name__}: {first}"
                snap = None
        if snap is not None and snap.failure:
            failures += 1
        if snap is not None and snap.source is not None:
            e = snap.source - src
            ex, ey, err = float(snap.source[0]), float(snap.source[1]), float(np.hypot(*e))
            nees = _nees(e, snap.source_cov) if snap.observable else math.nan
        else:
            ex = ey = err = nees = math.nan
        rows.append((spec.strategy, spec.estimator, spec.run, seed_word, k, float(src[0]), float(src[1]),
                     ex, ey, err, int(bool(snap is not None and snap.observable)), float(u_true[0]),
                     float(u_true[1]), float(np.hypot(*(src - u_true))), alpha, dec.used, dec.score, dec.mode,
                     crlb.sqrt_trace(), nees, info_bound(crlb.info)))
    return tuple(rows)
