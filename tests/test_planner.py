"""Heading planner (graphs/planner.py) and the greedy-trap guard (graphs/guard.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robustloc.errors import InputError, ObservabilityError
from robustloc.graphs.criteria import (NAMES, Criterion, all_criteria, covariance_criteria_2x2, pseudo_linear_estimate,
                                       uncertainty_covariance)
from robustloc.graphs.guard import TrapGuard
from robustloc.graphs.models import MotionNoise, azimuth, motion_step, wrap_angle
from robustloc.graphs.planner import (
    EXPECTATION_HYPOTHESES,
    PlannerState,
    candidate_headings,
    candidate_scores,
    expectation_hypotheses,
    expected_scores,
    leg_scores,
    plan_heading,
    sigma_points_2d,
)
from planner_reference import (
    expected_scores_reference,
    lookahead_scores_reference,
    plan_heading_reference,
    reference_scores,
)
from robustloc.sim.scenarios import load_scenario

PAPER = load_scenario("paper-2016")


def random_state(rng: np.random.Generator) -> PlannerState:
    """Random geometry: K in 2..150, random-walk path, source somewhere around it."""
    k = int(rng.integers(2, 151))
    r = float(rng.uniform(0.01, 2.0))
    heads = np.cumsum(rng.normal(scale=rng.uniform(0.05, 1.5), size=k - 1)) + rng.uniform(-np.pi, np.pi)
    u = np.vstack([np.zeros(2), np.cumsum(r * np.stack([np.cos(heads), np.sin(heads)], 1), axis=0)])
    u += rng.normal(size=2) * 10 * r
    src = u[-1] + rng.normal(size=2) * r * rng.uniform(3.0, 50.0)
    sigma_m = float(rng.uniform(0.005, 0.3))
    m = azimuth(src, u) + rng.normal(scale=sigma_m, size=k)
    a = rng.normal(size=(4, 4))
    joint = (a @ a.T + 0.05 * np.eye(4)) * (r * rng.uniform(0.1, 5.0)) ** 2
    return PlannerState(u, m, src + rng.normal(size=2) * r, u[-1], r,
                        MotionNoise(float(rng.uniform(0, 0.1)), float(rng.uniform(0, 0.1))),
                        sigma_m, float(rng.uniform(0, 0.2)) * r, joint)


def test_fast_path_matches_reference_on_random_states():
    """>= 200 random states x 3 families x 4 criteria: every score to 1e-9 relative, same choice."""
    rng = np.random.default_rng(20160)
    headings = candidate_headings(24)
    worst, ties = 0.0, 0
    for _ in range(200):
        state = random_state(rng)
        for family in ("identification", "uncertainty", "posterior"):
            fast, ref = candidate_scores(state, family, headings), reference_scores(state, family, headings)
            for name in NAMES:
                rel = np.abs(fast[name] - ref[name]) / np.abs(ref[name])
                worst = max(worst, float(rel.max()))
                c = Criterion(family, name)
                i, j = c.best_index(fast[name]), c.best_index(ref[name])
                if i != j:       # only acceptable for an exact tie in the reference
                    assert abs(ref[name][i] - ref[name][j]) <= 1e-12 * abs(ref[name][j])
                    ties += 1
    assert worst < 1e-9, worst
    assert ties == 0


def test_asking_for_one_criterion_gives_exactly_its_full_value():
    """The planner asks for its criterion alone (``names``; "d" and "a" skip the
    eigenvalues): bit for bit what the full dict holds, for every family and name."""
    rng = np.random.default_rng(11)
    headings = candidate_headings(36)
    for _ in range(20):
        state = random_state(rng)
        for family in ("identification", "uncertainty", "posterior"):
            full = candidate_scores(state, family, headings)
            for name in NAMES:
                one = candidate_scores(state, family, headings, (name,))
                assert list(one) == [name]
                np.testing.assert_array_equal(one[name], full[name])
            assert list(reference_scores(state, family, headings[:3], ("e",))) == ["e"]
    for bad in ((), ("x",), ("d", "det")):
        with pytest.raises(InputError, match="criterion names"):
            candidate_scores(state, "posterior", headings, bad)


def test_plan_heading_fast_equals_reference_result():
    rng = np.random.default_rng(7)
    state = random_state(rng)
    for crit in all_criteria():
        fast = plan_heading(state, crit, candidates=72, refine=False, guard=TrapGuard.off())
        ref = plan_heading_reference(state, crit, candidates=72, guard=TrapGuard.off())
        assert fast.heading == ref.heading
        np.testing.assert_allclose(fast.scores, ref.scores, rtol=1e-9)


def test_decision_equals_reference_on_200_random_states():
    """The decision as the service makes it (guard on, 360 candidates and the refinement)
    equals the reference path's (every candidate rebuilt from scratch) on 200 random
    states, the one-step posterior and identification criteria in turn: the same heading,
    or a tie within the reference's own rounding."""
    rng = np.random.default_rng(21)
    crits = [c for c in all_criteria() if c.family != "uncertainty"]
    ties = 0
    for i in range(200):
        state = random_state(rng)
        crit = crits[i % len(crits)]
        fast = plan_heading(state, crit, candidates=360, refine=True, guard=TrapGuard())
        ref = plan_heading_reference(state, crit, candidates=360, refine=True, guard=TrapGuard(), stacked=True)
        assert fast.criterion == ref.criterion and fast.guard_info["allowed"] == ref.guard_info["allowed"]
        if fast.heading != ref.heading:
            again = reference_scores(state, fast.criterion.family, [fast.heading, ref.heading])[fast.criterion.name]
            assert abs(again[0] - again[1]) <= 1e-9 * abs(again[1]), (i, crit, fast.heading, ref.heading)
            ties += 1
    assert ties <= 2


def test_the_compiled_kernel_is_the_numpy_path_bit_for_bit(monkeypatch):
    """graphs/_plankernel.c (built by pip) scores, guards and searches exactly as the numpy
    fast path: the same heading, score, grid scores and guard report, bit for bit, for every
    criterion, random guards, grid sizes and the refinement; and the expected family's leg
    recursion gives the same scores bit for bit."""
    from robustloc.graphs import planner

    kernel = planner._kernel
    assert kernel is not None, "graphs/_plankernel.c is not built: pip install -e . (make venv)"
    rng = np.random.default_rng(4)
    for i in range(60):
        state = random_state(rng)
        guard = (TrapGuard(warmup_steps=int(rng.integers(0, 20)), min_spread_deg=float(rng.uniform(0, 30)),
                           max_relative_sigma=float(rng.uniform(0, 2)), los_exclusion_deg=float(rng.uniform(0, 60)),
                           standoff_sigmas=float(rng.uniform(0, 5)), min_standoff_steps=float(rng.uniform(0, 40)))
                 if i % 3 else TrapGuard() if i % 2 else TrapGuard.off())
        n = int(rng.integers(3, 400)) if i % 4 == 0 else 360
        for crit in all_criteria():
            for refine in (False, True):
                monkeypatch.setattr(planner, "_kernel", kernel)
                a = plan_heading(state, crit, candidates=n, refine=refine, guard=guard)
                monkeypatch.setattr(planner, "_kernel", None)
                b = plan_heading(state, crit, candidates=n, refine=refine, guard=guard)
                assert (a.heading, a.score, a.guard_info) == (b.heading, b.score, b.guard_info), (i, crit)
                assert np.array_equal(a.scores, b.scores, equal_nan=True)
        if i % 2:
            leg_state = _expected_state(rng)
            hyp, horizon = expectation_hypotheses(leg_state), int(rng.integers(1, 25))
            legs = []
            for k in (kernel, None):
                monkeypatch.setattr(planner, "_kernel", k)
                legs.append(leg_scores(leg_state, candidate_headings(n), horizon, *hyp))
            for name in NAMES:
                np.testing.assert_array_equal(legs[0][name], legs[1][name])


def test_candidates_and_refinement_never_worse():
    h = candidate_headings(360)
    assert h.shape == (360,) and h[-1] == pytest.approx(math.pi) and h[0] > -math.pi
    rng = np.random.default_rng(11)
    improved = 0
    for _ in range(20):
        state = random_state(rng)
        for crit in all_criteria():
            coarse = plan_heading(state, crit, candidates=36, refine=False, guard=TrapGuard.off())
            fine = plan_heading(state, crit, candidates=36, refine=True, guard=TrapGuard.off())
            assert not crit.better(coarse.score, fine.score)
            assert -math.pi < fine.heading <= math.pi
            # the refined score is the true score at the refined heading
            again = candidate_scores(state, crit.family, [fine.heading])[crit.name][0]
            assert again == pytest.approx(fine.score, rel=1e-9)
            improved += crit.better(fine.score, coarse.score)
    assert improved > 0


def test_identification_d_moves_across_the_line_of_sight():
    # two bearings along x toward a source due east: best next step is perpendicular to LOS
    u = np.array([[0.0, 0.0], [0.01, 0.0]])
    src = np.array([0.0, 1.0])
    state = PlannerState(u, azimuth(src, u), src, u[-1], 0.01)
    res = plan_heading(state, "identification-d", guard=TrapGuard.off())
    los = azimuth(src, u[-1])
    assert abs(math.cos(res.heading - los)) < 0.05


def test_planner_state_refuses_bad_input():
    u, m = np.zeros((2, 2)) + [[0, 0], [0.01, 0]], np.array([1.5, 1.5])
    with pytest.raises(InputError):
        PlannerState(u, m[:1], [0, 1], u[-1], 0.01)
    with pytest.raises(InputError):
        PlannerState(u, [np.nan, 1.0], [0, 1], u[-1], 0.01)
    with pytest.raises(InputError):
        PlannerState(u, m, [0, 1], u[-1], 0.0)
    with pytest.raises(InputError):
        PlannerState(u, m, [0, 1], u[-1], 0.01, joint_cov=np.ones((3, 3)))
    with pytest.raises(InputError):
        PlannerState(u, m, [0, 1], u[-1], 0.01, joint_cov=np.arange(16.0).reshape(4, 4))
    state = PlannerState(u, m, [0, 1], u[-1], 0.01)
    with pytest.raises(InputError):
        plan_heading(state, "posterior-d")                 # needs the joint covariance
    with pytest.raises(InputError):
        plan_heading(state, "uncertainty-x")
    with pytest.raises(InputError):
        plan_heading(state, "uncertainty-d", candidates=1)
    with pytest.raises(ValueError):                        # arrays are read-only
        state.positions[0, 0] = 5.0


# ---------------------------------------------------------------- closed loop (no GTSAM)

def closed_loop(criterion, guard, seed, steps=120, scn=PAPER, candidates=90):
    """Drive the scenario with the pseudo-linear estimate; returns (final error m, states)."""
    rng = np.random.default_rng(seed)
    src, true = scn.source_array, scn.start_array.copy()
    believed = true.copy()
    noise, bound = scn.motion_noise, scn.bearing_bound
    pos, az = [believed.copy()], [wrap_angle(azimuth(src, true) + rng.uniform(-bound, bound))]
    heading, states = scn.start_heading, []
    for _ in range(1, steps):
        try:
            est = pseudo_linear_estimate(np.array(pos), np.array(az))
        except ObservabilityError:
            est = None
        if est is not None:
            state = PlannerState(np.array(pos), np.array(az), est, believed, scn.step, noise, scn.bearing_std)
            heading = plan_heading(state, criterion, candidates=candidates, refine=False, guard=guard).heading
            states.append(state)
        r, a = noise.sample(rng, heading, scn.step)
        true = motion_step(true, a, r)
        believed = motion_step(believed, heading, scn.step)
        pos.append(believed.copy())
        az.append(wrap_angle(azimuth(src, true) + rng.uniform(-bound, bound)))
    final = pseudo_linear_estimate(np.array(pos), np.array(az))
    return float(np.linalg.norm(final - src)), states


def _off_los(heading, state):
    """|sin| of the angle between a heading and the line of sight to the estimate."""
    return abs(math.sin(heading - azimuth(state.source, state.current)))


@pytest.fixture(scope="module")
def trapped_state():
    """The unguarded uncertainty-d run (paper-2016, seed 1) after 40 steps: parked on a wrong estimate."""
    _, states = closed_loop("uncertainty-d", TrapGuard.off(), seed=1, steps=41)
    return states[-1]


def test_unguarded_criterion_is_trapped_and_guard_frees_it(trapped_state):
    st = trapped_state
    rng_to_est = float(np.linalg.norm(st.source - st.current))
    assert np.linalg.norm(st.source - PAPER.source_array) > 0.5       # the estimate is wrong ...
    assert rng_to_est < 5 * st.step                                   # ... and the robot sits on it
    off = plan_heading(st, "uncertainty-d", guard=TrapGuard.off())
    assert _off_los(off.heading, st) < math.sin(math.radians(20))     # greedy: along the line of sight
    on = plan_heading(st, "uncertainty-d", guard=TrapGuard())
    assert _off_los(on.heading, st) >= math.sin(math.radians(20)) - 1e-9
    assert on.guard_info["warmup"] is not None and on.criterion.key == "identification-d"
    # without warm-up, line-of-sight exclusion + standoff alone still refuse the trap
    no_warm = TrapGuard(warmup_steps=0, min_spread_deg=0, max_relative_sigma=0)
    res = plan_heading(st, "uncertainty-d", guard=no_warm)
    assert res.criterion.key == "uncertainty-d"
    assert _off_los(res.heading, st) >= math.sin(math.radians(20)) - 1e-9


def test_standoff_respected(trapped_state):
    st = trapped_state
    guard = TrapGuard(warmup_steps=0, min_spread_deg=0, max_relative_sigma=0, los_exclusion_deg=0)
    res = plan_heading(st, "uncertainty-d", guard=guard)
    radius = res.guard_info["standoff"]
    assert radius >= guard.min_standoff_steps * st.step
    now = np.linalg.norm(st.source - st.current)
    nxt = np.linalg.norm(st.source - motion_step(st.current, res.heading, st.step))
    assert now < radius and nxt >= now                 # inside the radius: never closer
    # outside the radius: every allowed candidate keeps the standoff
    far = PlannerState(st.positions, st.azimuths, st.current + [0.0, radius + 0.5 * st.step], st.current,
                       st.step, st.motion, st.bearing_std)
    res = plan_heading(far, "uncertainty-d", guard=guard)
    nxt = np.linalg.norm(far.source - motion_step(far.current, res.heading, far.step))
    assert nxt >= res.guard_info["standoff"]
    allowed = guard.feasible(res.headings, far.current, far.source, far.step, res.guard_info["sigma_max"])
    ends = np.linalg.norm(far.source - motion_step(far.current, res.headings, far.step), axis=1)
    assert np.all(ends[allowed] >= res.guard_info["standoff"]) and not allowed.all()


def test_warmup_then_requested_criterion():
    _, states = closed_loop("uncertainty-d", TrapGuard(), seed=3, steps=120)
    early, late = states[2], states[-1]
    res = plan_heading(early, "uncertainty-d")
    assert res.criterion.key == "identification-d" and "bearings" in res.guard_info["warmup"]
    assert res.guard_info["requested"] == "uncertainty-d"
    res = plan_heading(late, "uncertainty-d")
    assert res.guard_info["warmup"] is None and res.criterion.key == "uncertainty-d"
    # identification criteria are never replaced
    assert plan_heading(early, "identification-e").criterion.key == "identification-e"
    # the guard off is the plain grid optimum
    plain = plan_heading(late, "uncertainty-d", refine=False, guard=TrapGuard.off())
    scores = candidate_scores(late, "uncertainty", candidate_headings(360))["d"]
    assert plain.heading == candidate_headings(360)[int(np.argmin(scores))]


@pytest.mark.parametrize("bad", [dict(warmup_steps=-1), dict(los_exclusion_deg=95.0), dict(standoff_sigmas=math.nan),
                                 dict(warmup_criterion="uncertainty-d"), dict(warmup_criterion="nope")])
def test_guard_refuses_bad_config(bad):
    with pytest.raises(InputError):
        TrapGuard(**bad)


def test_guard_prevents_divergence_closed_loop():
    """paper-2016, uncertainty-d, 20 seeds, 120 steps: greedy diverges, guarded does not.

    Measured (90 candidates): unguarded 19/20 runs end > 0.5 m off (parked on a wrong early
    estimate, median error 0.99 m); guarded median 0.038 m, worst 0.068 m
    (identification-d for comparison: median 0.053 m, worst 0.127 m).
    """
    off = np.array([closed_loop("uncertainty-d", TrapGuard.off(), seed)[0] for seed in range(20)])
    on = np.array([closed_loop("uncertainty-d", TrapGuard(), seed)[0] for seed in range(20)])
    print(f"unguarded: median {np.median(off):.3f} m, diverged {(off > 0.5).sum()}/20; "
          f"guarded: median {np.median(on):.3f} m, max {on.max():.3f} m")
    assert (off > 0.5).sum() >= 10
    assert on.max() < 0.15


# --------------------------------------------------------------------------------------
# look-ahead (horizon > 1) for the posterior family
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(40))
def test_lookahead_fast_matches_reference(seed):
    from robustloc.graphs.planner import lookahead_scores
    rng = np.random.default_rng(1000 + seed)
    k = int(rng.integers(2, 60))
    src = rng.uniform(-2, 2, 2)
    pos = src + rng.uniform(0.3, 3.0) * np.stack([np.cos(t := rng.uniform(-np.pi, np.pi, k)), np.sin(t)], 1)
    az = np.arctan2(src[1] - pos[:, 1], src[0] - pos[:, 0]) + rng.uniform(-0.1, 0.1, k)
    a = rng.normal(size=(4, 4))
    joint = a @ a.T * 1e-3 + np.eye(4) * 1e-4
    state = PlannerState(pos, az, src + rng.normal(0, 0.05, 2), pos[-1], 0.02, MotionNoise(), 0.1, 0.0, joint)
    h = np.linspace(-np.pi, np.pi, 37)
    horizon = int(rng.integers(1, 30))
    fast, ref = lookahead_scores(state, h, horizon), lookahead_scores_reference(state, h, horizon)
    for name in ("d", "cond", "e", "a"):
        assert np.allclose(fast[name], ref[name], rtol=1e-9, atol=0), name
    # and the plans agree
    p1 = plan_heading(state, "posterior-d", candidates=72, refine=False, guard=TrapGuard.off(), horizon=horizon)
    p2 = plan_heading_reference(state, "posterior-d", candidates=72, refine=False, guard=TrapGuard.off(),
                                horizon=horizon)
    assert p1.heading == p2.heading


def test_lookahead_choice_is_best_of_the_horizon_objective_and_bad_horizon_refused():
    src = np.array([0.0, 1.0])
    pos = np.array([[0.0, 0.0], [0.02, 0.0], [0.04, 0.0]])
    az = np.arctan2(src[1] - pos[:, 1], src[0] - pos[:, 0])
    joint = np.diag([1e-8, 1e-8, 0.01, 0.04])
    state = PlannerState(pos, az, src, pos[-1], 0.01, MotionNoise(), 0.1, 0.0, joint)
    plan = plan_heading(state, "posterior-d", candidates=120, refine=False, guard=TrapGuard.off(), horizon=40)
    grid = np.linspace(-np.pi, np.pi, 721)
    ref = lookahead_scores_reference(state, np.r_[grid, plan.heading], 40)["d"]
    # no heading on a 0.5 deg grid beats the chosen one by more than the grid's own resolution
    assert ref[-1] <= ref[:-1].min() * (1 + 1e-3)
    one = plan_heading(state, "posterior-d", candidates=120, refine=False, guard=TrapGuard.off(), horizon=1)
    assert lookahead_scores_reference(state, [one.heading], 40)["d"][0] >= ref[-1]
    with pytest.raises(InputError):
        plan_heading(state, "posterior-d", horizon=0)


# --------------------------------------------------------------------------------------
# expected family: the leg's criterion expected over the relative position, odometry carried
# --------------------------------------------------------------------------------------

def _expected_state(rng: np.random.Generator) -> PlannerState:
    """Random geometry with an invertible joint and both motion-noise bounds > 0 (the batch
    reference inverts them)."""
    k = int(rng.integers(2, 60))
    src = rng.uniform(-2, 2, 2)
    t = rng.uniform(-np.pi, np.pi, k)
    pos = src + rng.uniform(0.3, 3.0) * np.stack([np.cos(t), np.sin(t)], 1)
    az = np.arctan2(src[1] - pos[:, 1], src[0] - pos[:, 0]) + rng.uniform(-0.1, 0.1, k)
    a = rng.normal(size=(4, 4))
    joint = a @ a.T * 10 ** rng.uniform(-4, -1) + np.eye(4) * 1e-4
    motion = MotionNoise(float(rng.uniform(0.01, 0.1)), float(rng.uniform(0.01, 0.1)))
    return PlannerState(pos, az, src + rng.normal(0, 0.05, 2), pos[-1], float(rng.uniform(0.01, 0.1)), motion,
                        float(rng.uniform(0.02, 0.3)), 0.0, joint)


@pytest.mark.parametrize("seed", range(20))
def test_expected_fast_matches_batch_reference(seed):
    """Sequential Kalman prediction over candidates x sigma points (fast) == the batch
    information matrix of the leg inverted whole per candidate and point (reference)."""
    rng = np.random.default_rng(2000 + seed)
    state = _expected_state(rng)
    h = candidate_headings(48)
    horizon = int(rng.integers(1, 25))
    fast, ref = expected_scores(state, h, horizon), expected_scores_reference(state, h, horizon)
    for name in NAMES:
        np.testing.assert_allclose(fast[name], ref[name], rtol=1e-7, atol=0, err_msg=name)
    for crit in ("posterior-d", "posterior-a"):     # planned on the grid the reference has just scored
        p1 = plan_heading(state, crit, candidates=48, refine=False, guard=TrapGuard.off(), horizon=horizon,
                          expectation=True)
        p2 = plan_heading_reference(state, crit, candidates=48, refine=False, guard=TrapGuard.off(),
                                    horizon=horizon, expectation=True, grid_scores=ref)
        if p1.heading != p2.heading:          # only for a tie within the reference's rounding
            i, j = (int(np.flatnonzero(p1.headings == x)[0]) for x in (p1.heading, p2.heading))
            assert abs(p2.scores[i] - p2.scores[j]) <= 1e-7 * abs(p2.scores[j])


def test_expected_sigma_points_and_the_one_step_posterior():
    """The sigma points have the Gaussian's mean and covariance; the leg recursion under one
    hypothesis at the estimate with the joint as its prior, one step ahead, is the greedy
    posterior family's one-step score (the same Kalman update) when s - u_K is known (E = 0,
    so the second-order term vanishes), and takes less from the bearing when it is not."""
    rng = np.random.default_rng(5)
    a = rng.normal(size=(2, 2))
    cov = a @ a.T
    pts, w = sigma_points_2d([0.3, -0.2], cov)
    assert pts.shape == (EXPECTATION_HYPOTHESES, 2) and w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(w @ pts, [0.3, -0.2], atol=1e-15)
    dev = pts - w @ pts
    np.testing.assert_allclose((w[:, None] * dev).T @ dev, cov, rtol=1e-12)
    h = candidate_headings(36)
    for _ in range(10):
        state = _expected_state(rng)
        one = leg_scores(state, h, 1, [state.source - state.current], [1.0], [state.joint_cov])
        assert np.all(one["a"] >= candidate_scores(state, "posterior", h)["a"] * (1 - 1e-12))
        b = rng.normal(size=(2, 2))
        c = b @ b.T * 1e-3
        known = PlannerState(state.positions, state.azimuths, state.source, state.current, state.step,
                             state.motion, state.bearing_std, 0.0, np.block([[c, c], [c, c]]))
        one = leg_scores(known, h, 1, [known.source - known.current], [1.0], [known.joint_cov])
        post = candidate_scores(known, "posterior", h)
        for name in NAMES:
            np.testing.assert_allclose(one[name], post[name], rtol=1e-9, err_msg=name)
    with pytest.raises(InputError, match="joint_cov"):
        expected_scores(PlannerState(state.positions, state.azimuths, state.source, state.current, 0.01), h, 5)


def test_expected_hypotheses_reach_beyond_an_overconfident_estimate():
    """Bearings from a short baseline, an estimate too close and a joint far too sure of it:
    the hypotheses still reach several times farther along the line of sight, and start
    from less knowledge there."""
    src_true, u = np.array([0.0, 1.0]), np.stack([np.arange(8) * 0.01, np.zeros(8)], 1)
    az = azimuth(src_true, u) + np.array([0.05, -0.1, 0.08, -0.02, 0.1, -0.09, 0.03, 0.0])
    joint = np.diag([1e-8, 1e-8, 1e-4, 1e-4])                   # 1 cm: NEES ~ 10^4 at the truth
    state = PlannerState(u, az, np.array([0.07, 0.2]), u[-1], 0.01, MotionNoise(), PAPER.bearing_std, 0.0, joint)
    points, _, priors = expectation_hypotheses(state)
    ranges = np.hypot(points[:, 0], points[:, 1])
    assert ranges.max() > 3 * ranges[0]
    far = int(np.argmax(ranges))
    assert np.trace(priors[far][2:, 2:]) > 10 * np.trace(joint[2:, 2:])
def test_expected_plan_is_fast_enough():
    """One 360-candidate plan with refinement, horizon 20: best of 5 under 50 ms of CPU time
    (process time, so that other processes on a loaded machine do not count)."""
    import time

    state = _expected_state(np.random.default_rng(9))
    best = math.inf
    for _ in range(5):
        t0 = time.process_time()
        plan_heading(state, "posterior-d", guard=TrapGuard.off(), horizon=20, expectation=True)
        best = min(best, time.process_time() - t0)
    assert best < 0.05, best


# --- the adaptive family's leg: blocks of steps, a horizon that grows with the range --------

@pytest.mark.parametrize("seed", range(8))
def test_block_leg_matches_batch_reference(seed):
    """A leg scored in blocks (each ``block`` steps with ``block Q`` of odometry, ending in
    ``block`` bearings of one geometry) == the batch information matrix of the same factors
    inverted whole; block = 1 is the bearing-by-bearing leg bit for bit."""
    rng = np.random.default_rng(3000 + seed)
    state = _expected_state(rng)
    h = np.linspace(-np.pi, np.pi, 19)
    horizon, block = int(rng.integers(1, 12)), int(rng.integers(2, 7))
    fast = expected_scores(state, h, horizon, block=block)
    ref = expected_scores_reference(state, h, horizon, block=block)
    for name in NAMES:
        np.testing.assert_allclose(fast[name], ref[name], rtol=1e-7, atol=0, err_msg=name)
    one, plain = expected_scores(state, h, horizon, block=1), expected_scores(state, h, horizon)
    for name in NAMES:
        np.testing.assert_array_equal(one[name], plain[name])
    with pytest.raises(InputError, match="block"):
        expected_scores(state, h, horizon, block=0)
    with pytest.raises(InputError, match="expectation"):
        plan_heading(state, "posterior-d", horizon=horizon, block=2)


def test_block_leg_kernel_is_the_numpy_path_bit_for_bit(monkeypatch):
    from robustloc.graphs import planner

    kernel = planner._kernel
    assert kernel is not None, "graphs/_plankernel.c is not built: pip install -e . (make venv)"
    rng = np.random.default_rng(8)
    for _ in range(10):
        state = _expected_state(rng)
        hyp, horizon, block = expectation_hypotheses(state), int(rng.integers(1, 25)), int(rng.integers(2, 9))
        legs = []
        for k in (kernel, None):
            monkeypatch.setattr(planner, "_kernel", k)
            legs.append(leg_scores(state, candidate_headings(90), horizon, *hyp, block=block))
        for name in NAMES:
            np.testing.assert_array_equal(legs[0][name], legs[1][name])


def _paper_state(rel_range_std: float, source=(0.0, 1.0)) -> PlannerState:
    """paper-2016's step and noise after 60 bearings along a quarter circle of 1 m around the
    source, the joint's source block set so that std(range) / range is ``rel_range_std`` (the
    bearing direction 1 mm)."""
    src = np.array(source)
    t = np.linspace(-np.pi / 2, 0.0, 60)
    u = src + np.stack([np.cos(t), np.sin(t)], 1)
    d = src - u[-1]
    rho = float(np.hypot(*d))
    e_r, e_t = d / rho, np.array([-d[1], d[0]]) / rho
    cov = (rel_range_std * rho) ** 2 * np.outer(e_r, e_r) + 1e-6 * np.outer(e_t, e_t)
    joint = np.zeros((4, 4))
    joint[:2, :2] = 1e-10 * np.eye(2)
    joint[2:, 2:] = cov
    return PlannerState(u, azimuth(src, u), src, u[-1], 0.01, MotionNoise(0.01, math.radians(0.1)),
                        PAPER.bearing_std, 0.0, joint)


def test_adaptive_leg_grows_as_the_range_is_resolved():
    """The leg is the base horizon while std(range)/range is above ADAPTIVE_RANGE_STD[0],
    the steps left once it is below ADAPTIVE_RANGE_STD[1], monotone in between; it never
    runs past the mission's end, is scored in at most ``base`` blocks, and without a known
    end reaches ADAPTIVE_REACH x the estimated range."""
    from robustloc.graphs.planner import ADAPTIVE_RANGE_STD, ADAPTIVE_REACH, adaptive_leg, relative_range_std

    hi, lo = ADAPTIVE_RANGE_STD
    # the paper's uncertainty of eq. 15 adds to the joint's: measure what the rule sees
    seen = [relative_range_std(_paper_state(r)) for r in (0.05, 0.9)]
    assert seen[0] < lo < hi < seen[1]
    assert adaptive_leg(_paper_state(0.9), 90, 20) == (20, 1, 20)
    assert adaptive_leg(_paper_state(0.05), 90, 20) == (18, 5, 90)
    steps = [adaptive_leg(_paper_state(r), 90, 20)[2] for r in np.linspace(0.9, 0.02, 30)]
    assert steps == sorted(steps) and steps[0] == 20 and steps[-1] == 90 and len(set(steps)) > 5
    for left in (1, 7, 20, 21, 333, 5000):
        for r in (0.05, 0.3, 0.9):
            scored, block, total = adaptive_leg(_paper_state(r), left, 20)
            assert total <= max(left, 1) and scored <= 20 and scored * block <= total
            assert total == min(left, 20) or r < hi
    far = _paper_state(0.05)
    rho = float(np.hypot(*(far.source - far.current)))
    assert adaptive_leg(far, None, 20)[2] == math.ceil(ADAPTIVE_REACH * rho / 0.01)


def test_block_leg_is_close_to_the_bearing_by_bearing_leg():
    """On paper-2016's geometry a 100-step leg scored in 20 blocks of 5 chooses as the 100
    bearings do: the chosen heading within 3 degrees and its score within 6 %, 90 % of the
    candidates within 5 % (the legs through the source, where a block's bearings are spread
    over a fast-changing geometry, differ most)."""
    for rel in (0.1, 0.3):
        state = _paper_state(rel)
        h = candidate_headings(360)
        blocks, full = expected_scores(state, h, 20, block=5)["d"], expected_scores(state, h, 100)["d"]
        assert np.quantile(np.abs(blocks / full - 1), 0.9) < 0.05
        assert abs(blocks.min() / full.min() - 1) < 0.06
        assert abs(wrap_angle(h[np.argmin(blocks)] - h[np.argmin(full)])) < math.radians(3)


def test_the_default_guard_is_the_policys_rule_for_the_family():
    """plan_heading(guard=None) guards what the policy guards (guard.default_guard, read by
    both): never an identification criterion (no standoff, no line-of-sight exclusion) nor an
    expected leg; TrapGuard() for uncertainty and posterior criteria."""
    from robustloc.graphs.guard import DEFAULT_GUARD, NO_GUARD, UNGUARDED_FAMILIES, default_guard
    from robustloc.graphs.policy import Knowledge, next_heading, parse_rule

    rng = np.random.default_rng(1)
    src = np.array([0.0, 0.05])              # 5 steps ahead: the standoff and the exclusion would bind
    u = np.column_stack([np.linspace(-0.3, 0.0, 31), np.zeros(31)])
    m = azimuth(src, u).reshape(-1) + rng.normal(0, 0.05, 31)
    motion = MotionNoise(0.01, math.radians(0.1))
    st = PlannerState(u, m, src, u[-1], step=0.01, motion=motion, bearing_std=0.05)
    plain = plan_heading(st, "identification-d", guard=TrapGuard.off())
    guarded = plan_heading(st, "identification-d", guard=TrapGuard())
    assert guarded.guard_info["allowed"] < 360 and abs(guarded.heading - plain.heading) > 0.05
    default = plan_heading(st, "identification-d")
    assert not default.guard_info["enabled"] and default.guard_info["allowed"] == 360
    assert (default.heading, default.score) == (plain.heading, plain.score)
    # the policy's identification-d, guard on, plans the same heading on the same knowledge
    know = Knowledge(positions=u, azimuths=m, current=u[-1], heading=0.0, source=src, joint_cov=None,
                     own_position=u[-1], own_azimuth=float(m[-1]), first_azimuth=float(m[0]), step_index=30,
                     step=0.01, motion=motion, bearing_std=0.05)
    assert next_heading(know, parse_rule("identification-d", guard=True)).heading == default.heading
    # uncertainty and posterior criteria keep TrapGuard(); an expected leg none
    unc = plan_heading(st, "uncertainty-d")
    assert unc.guard_info["enabled"] and unc.heading == plan_heading(st, "uncertainty-d", guard=TrapGuard()).heading
    joint = np.diag([1e-8, 1e-8, 1e-4, 1e-4])
    sj = PlannerState(u, m, src, u[-1], step=0.01, motion=motion, bearing_std=0.05, joint_cov=joint)
    assert plan_heading(sj, "posterior-d").guard_info["enabled"]
    assert plan_heading(sj, "posterior-d", horizon=20).guard_info["enabled"]
    assert not plan_heading(sj, "posterior-d", horizon=20, expectation=True).guard_info["enabled"]
    assert [default_guard(f) for f in ("identification", "paper", "expected", "adaptive")] == [NO_GUARD] * 4
    assert [default_guard(f) for f in ("uncertainty", "posterior", "lookahead")] == [DEFAULT_GUARD] * 3
    assert set(UNGUARDED_FAMILIES) == {"identification", "paper", "expected", "adaptive"}


# --------------------------------------------------------------------------------------
# ties: no candidate measurably better
# --------------------------------------------------------------------------------------

def _saturated_state(delta: float, heading=None, rho: float = 25.0) -> PlannerState:
    """field-100m's geometry late in a long mission: 2 m steps, the source estimate ``rho`` m
    due +x, its marginal (0.23 m) all the robot's own drift but ``delta`` m^2 (the joint of
    (u_K, s) is [[A, A], [A, A + delta I]]): a bearing tells about s - u only, so for delta = 0
    every candidate scores the same posterior, and ~delta^2 apart otherwise."""
    a = 0.23**2 * np.eye(2)
    joint = np.block([[a, a], [a, a + delta * np.eye(2)]])
    arc = np.linspace(-0.8, 0.0, 12)                       # 12 bearings taken around the source
    u = np.column_stack([rho * (1.0 - np.cos(arc)), -rho * np.sin(arc)])
    src = np.array([rho, 0.0])
    return PlannerState(u, azimuth(src, u).reshape(-1), src, u[-1], 2.0,
                        MotionNoise(0.02 / math.sqrt(3.0), math.radians(1.0) / math.sqrt(3.0)),
                        math.radians(3.0) / math.sqrt(3.0), 0.0, joint, heading=heading)


def _range_after(state: PlannerState, heading: float) -> float:
    return float(np.linalg.norm(state.source - motion_step(state.current, heading, state.step)))


def test_a_tie_keeps_the_range_and_a_real_difference_takes_the_best():
    """The tie rule on the planner's own scorer path (plan_with_scorer): scores equal but for
    rounding -> the candidate nearest the range-keeping heading (orbit_heading), on the side
    of the robot's heading (clockwise without one), whatever the grid's order; one candidate
    better by 1e-9 relative (a real difference) -> that candidate."""
    from robustloc.graphs.planner import orbit_heading, plan_with_scorer

    headings = candidate_headings(360)
    rng = np.random.default_rng(5)
    noise = 1.0 + rng.integers(-50, 51, size=360) * np.finfo(float).eps

    def flat(state, family, h, names=NAMES):
        s = 0.2258522446266 * (noise if len(h) == 360 else np.ones(len(h)))
        return {n: s for n in names}

    st = _saturated_state(0.0)
    res = plan_with_scorer(st, "posterior-d", 360, True, TrapGuard.off(), flat)
    rho = float(np.linalg.norm(st.source - st.current))
    assert res.tie and res.heading in headings                             # a grid candidate, not refined
    assert abs(_range_after(st, res.heading) - rho) <= st.step * math.sin(math.pi / 360)   # the orbit
    assert math.sin(res.heading - azimuth(st.source, st.current)) < 0      # clockwise: m - pi/2's side
    assert res.heading != headings[Criterion("posterior", "d").best_index(res.scores)]
    assert abs(wrap_angle(res.heading - orbit_heading(st))) <= math.pi / 360
    # the robot going the other way round keeps going that way
    other = _saturated_state(0.0, heading=azimuth(st.source, st.current) + 1.4)
    res = plan_with_scorer(other, "posterior-d", 360, True, TrapGuard.off(), flat)
    assert res.tie and math.sin(res.heading - azimuth(st.source, st.current)) > 0
    assert abs(_range_after(other, res.heading) - rho) <= st.step * math.sin(math.pi / 360)

    def one_better(state, family, h, names=NAMES):
        s = flat(state, family, h, names)["d"].copy()
        if len(h) == 360:
            s[17] *= 1.0 - 1.8e-9
        return {n: s for n in names}

    res = plan_with_scorer(st, "posterior-d", 360, False, TrapGuard.off(), one_better)
    assert not res.tie and res.heading == headings[17]


def test_a_saturated_posterior_orbits_the_estimate_on_both_paths(monkeypatch):
    """A source marginal that a bearing can no longer improve (the repro's state: the robot's
    own drift dominates) ties every candidate: the plan keeps the range instead of taking
    the grid's first heading (-pi + 2 pi / 360, the runaway), with the guard and without,
    and the compiled kernel's path ties exactly as the numpy path; a marginal a bearing
    still improves takes the best candidate, on both paths alike."""
    from robustloc.graphs import planner

    kernel = planner._kernel
    assert kernel is not None, "graphs/_plankernel.c is not built: pip install -e . (make venv)"
    headings = candidate_headings(360)
    for delta, tied in ((0.0, True), (1e-8, True), (1e-3, False)):
        st = _saturated_state(delta)
        rho = float(np.linalg.norm(st.source - st.current))
        for guard in (TrapGuard.off(), TrapGuard()):
            monkeypatch.setattr(planner, "_kernel", kernel)
            a = plan_heading(st, "posterior-d", guard=guard)
            monkeypatch.setattr(planner, "_kernel", None)
            b = plan_heading(st, "posterior-d", guard=guard)
            assert (a.heading, a.score, a.tie, a.guard_info) == (b.heading, b.score, b.tie, b.guard_info)
            assert a.criterion.key == "posterior-d" and a.tie is tied, (delta, guard)
            if tied:
                assert a.heading != headings[0] and a.heading in headings
                assert abs(_range_after(st, a.heading) - rho) <= 2.0 * st.step * math.sin(math.pi / 360)
                assert guard.feasible([a.heading], st.current, st.source, st.step, a.guard_info["sigma_max"])[0]
            else:
                plain = plan_heading(st, "posterior-d", guard=guard, refine=False)
                allowed = guard.feasible(headings, st.current, st.source, st.step, a.guard_info["sigma_max"])
                assert plain.heading == headings[Criterion("posterior", "d").best_index(
                    np.where(allowed, plain.scores, np.nan))]
    # near the tolerance, and with the guard excluding some candidates, both paths decide alike
    seen = set()
    for delta in np.geomspace(1e-8, 1e-4, 25):
        for guard in (TrapGuard.off(), TrapGuard(), TrapGuard(los_exclusion_deg=80.0)):
            st = _saturated_state(float(delta), heading=0.5, rho=21.0)
            monkeypatch.setattr(planner, "_kernel", kernel)
            a = plan_heading(st, "posterior-d", guard=guard)
            monkeypatch.setattr(planner, "_kernel", None)
            b = plan_heading(st, "posterior-d", guard=guard)
            assert (a.heading, a.score, a.tie) == (b.heading, b.score, b.tie), (delta, guard)
            seen.add(a.tie)
    assert seen == {True, False}


def test_planner_state_heading_is_checked():
    u, m = np.array([[0.0, 0.0], [0.01, 0.0]]), np.array([1.5, 1.5])
    for bad in (math.nan, math.inf, "north", True):
        with pytest.raises(InputError):
            PlannerState(u, m, [0, 1], u[-1], 0.01, heading=bad)
    assert PlannerState(u, m, [0, 1], u[-1], 0.01, heading=1).heading == 1.0


def test_a_fleets_uncertainty_scores_continue_the_planning_vehicles_own_walk():
    """A fleet's U U^T takes each vehicle's positions as its own random walk
    (criteria.walk_uncertainty_parts): a candidate's score is U U^T of every vehicle's
    bearings plus the candidate's, appended to the planning vehicle's walk, computed whole.
    With ``walks`` the fast scores equal that, for the planning vehicle and for the other;
    read as one walk through the interleaved rounds (each jump between the vehicles a step),
    they do not."""
    rng = np.random.default_rng(7)
    src, step = np.array([0.0, 1.0]), 0.01
    noise = MotionNoise(0.03 * math.sqrt(3), math.radians(3.0) * math.sqrt(3))
    sigma = math.radians(1.0)
    starts = (np.array([0.0, 0.0]), np.array([0.5, 2.0]))
    walks_of = [np.vstack([s, s + np.cumsum(step * np.stack([np.cos(h), np.sin(h)], 1), axis=0)])
                for s, h in zip(starts, (rng.uniform(-np.pi, np.pi, 29), rng.uniform(-np.pi, np.pi, 29)))]
    rounds = np.stack(walks_of, axis=1).reshape(-1, 2)               # v1, v2, v1, v2, ...
    walks = np.tile([1, 2], 30)
    m = azimuth(src, rounds) + rng.normal(0.0, sigma, rounds.shape[0])
    headings = np.linspace(-np.pi, np.pi, 24, endpoint=False)
    for own in (1, 2):
        current = walks_of[own - 1][-1]
        state = PlannerState(rounds, m, src, current, step, noise, sigma, walks=walks, own_walk=own)
        fast = candidate_scores(state, "uncertainty", headings)["d"]
        whole = []
        for a in headings:
            p = current + step * np.array([math.cos(a), math.sin(a)])
            cov = uncertainty_covariance(src, np.vstack([rounds, p]), np.append(m, azimuth(src, p)), noise, sigma,
                                         vehicles=np.append(walks, own))
            whole.append(float(covariance_criteria_2x2(cov[0, 0], cov[0, 1], cov[1, 1])["d"]))
        np.testing.assert_allclose(fast, whole, rtol=1e-9)
        one_walk = candidate_scores(PlannerState(rounds, m, src, current, step, noise, sigma), "uncertainty",
                                    headings)["d"]
        assert np.max(np.abs(one_walk / np.asarray(whole) - 1.0)) > 0.5, own
