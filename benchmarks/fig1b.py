"""The paper's Fig. 1b with the paper's own estimator and settings, under readings of its noise.

    python benchmarks/fig1b.py [--runs 200] [--seed 0] [--steps 120]

The paper's experiment (§3.3) as written: source x* = (0, 1), start (0, 0), r = 0.01 with a
relative error bounded by 1 %, heading error bounded by 0.1 deg, bearings with an error
bounded by 10 deg; the robot driven greedily by O1(J_x) (identification-d) or O1 of the
unscaled U (paper-uncertainty-d), both through ``graphs.policy.next_heading``; the estimate
is the paper's regression (eqs. 4-6, 12): Gauss-Newton on the implicit residual
``[sin m_k, -cos m_k] (x - u_k)`` over the dead-reckoned positions, unweighted. The residual
is linear in x, so Gauss-Newton stops after one step at the closed-form pseudo-linear
solution (``graphs.criteria.pseudo_linear_estimate``), whatever its stopping tolerance.

Readings of "the uncertainty of the measured angle is uniformly distributed and bounded by
±10 deg", each one JSON line per rule:

- ``uniform``: e ~ U(-10, 10) deg, independent (the project's paper-2016);
- ``one-sided``: e ~ U(0, 10) deg (a bounded error that is not centred: mean 5 deg);
- ``at-bound``: e = +10 deg on every bearing (the bound itself, a worst case);
- ``constant-<deg>``: e = <deg> on every bearing (``constant-7.2``: asin(0.125) = 7.2 deg, the
  constant error whose flat error the paper's 0.125 would be: a robot at range rho sees its
  bearing lines all shifted sideways by rho sin e, so the estimate is off by about that).

Per reading and rule: the median error at steps 40, 80, 120 (``e40``, ``e80``, ``e120``, m),
the median per-run ratio e120 / e40 (1 = flat), and the fraction of runs whose error lies
in 0.11-0.14 at every step from 40 to 120 (``flat_near_0_125``), the paper's Fig. 1b.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from robustloc.errors import ObservabilityError
from robustloc.graphs.criteria import pseudo_linear_estimate
from robustloc.graphs.models import azimuth, wrap_angle
from robustloc.graphs.policy import Knowledge, next_heading, parse_rule
from robustloc.sim.scenarios import load_scenario

READINGS = ("uniform", "one-sided", "at-bound", "constant-7.2")
RULES = ("identification-d", "paper-uncertainty-d")


def bearing_error(reading: str, bound: float, rng: np.random.Generator) -> float:
    """One bearing error, rad, under a reading of the paper's noise (module docstring)."""
    if reading == "uniform":
        return float(rng.uniform(-bound, bound))
    if reading == "one-sided":
        return float(rng.uniform(0.0, bound))
    if reading.startswith("constant-"):
        return math.radians(float(reading.partition("-")[2]))
    return bound


def run(reading: str, rule_name: str, seed: int, steps: int) -> np.ndarray:
    """One run of the paper's experiment; the estimator's error (m) after each step 1..steps."""
    scn = load_scenario("paper-2016")
    rng_m, rng_b, _ = (np.random.default_rng(s) for s in np.random.SeedSequence([seed, 19]).spawn(3))
    rule = parse_rule(rule_name, guard=False)
    src, motion, r = scn.source_array, scn.motion_noise, scn.step
    u_true, u_dr = scn.start_array.copy(), scn.start_array.copy()
    positions = [u_dr.copy()]
    azimuths = [wrap_angle(azimuth(src, u_true) + bearing_error(reading, scn.bearing_bound, rng_b))]
    est, heading, errors = None, 0.0, []
    for k in range(1, steps + 1):
        know = Knowledge(positions=np.array(positions), azimuths=np.array(azimuths), current=u_dr.copy(),
                         heading=heading, source=est, joint_cov=None, own_position=positions[-1].copy(),
                         own_azimuth=azimuths[-1], first_azimuth=azimuths[0], step_index=k - 1, step=r,
                         motion=motion, bearing_std=scn.bearing_std)
        heading = next_heading(know, rule).heading
        r_true, a_true = motion.sample(rng_m, heading, r)
        u_true = u_true + r_true * np.array([math.cos(a_true), math.sin(a_true)])
        u_dr = u_dr + r * np.array([math.cos(heading), math.sin(heading)])      # dead reckoning
        positions.append(u_dr.copy())
        azimuths.append(wrap_angle(azimuth(src, u_true) + bearing_error(reading, scn.bearing_bound, rng_b)))
        try:
            est = pseudo_linear_estimate(np.array(positions), np.array(azimuths))
        except ObservabilityError:
            est = None
        errors.append(math.inf if est is None else float(np.hypot(*(est - src))))
    return np.array(errors)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=120)
    args = ap.parse_args(argv)
    if args.steps < 80 or args.runs < 1:
        ap.error(f"--steps must be at least 80 (the checkpoints are steps 40, 80 and the last) and --runs at "
                 f"least 1, got --steps {args.steps} --runs {args.runs}")
    for reading in READINGS:
        for rule in RULES:
            e = np.array([run(reading, rule, args.seed * 100_000 + i, args.steps) for i in range(args.runs)])
            window = e[:, 39:]
            line = {"reading": reading, "rule": rule, "runs": args.runs,
                    "e40": round(float(np.median(e[:, 39])), 4), "e80": round(float(np.median(e[:, 79])), 4),
                    "e120": round(float(np.median(e[:, -1])), 4),
                    "e120_over_e40": round(float(np.median(e[:, -1] / e[:, 39])), 3),
                    "flat_near_0_125": round(float(np.mean(np.all((window >= 0.11) & (window <= 0.14), axis=1))), 3)}
            print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
