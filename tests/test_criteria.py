"""Criteria, identification / uncertainty matrices, pseudo-linear estimate (graphs/criteria.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robustloc.errors import InputError, ObservabilityError
from robustloc.graphs.criteria import (
    TIE_RELATIVE_SPREAD,
    Criterion,
    a_optimality,
    all_criteria,
    angular_spread,
    covariance_criteria,
    covariance_factor_criteria,
    d_optimality,
    e_optimality,
    identification_matrix,
    inverse_condition,
    parse_criterion,
    position_covariance,
    position_covariance_factor,
    pseudo_linear_estimate,
    scores_tied,
    singular_value_criteria,
    step_covariances,
    uncertainty_covariance,
    uncertainty_matrix,
    uncertainty_parts,
)
from robustloc.graphs.models import MotionNoise, azimuth

PHI = (1.0 + math.sqrt(5.0)) / 2.0


# ---------------------------------------------------------------- singular-value criteria

def test_diagonal_matrix_criteria():
    m = np.diag([9.0, 4.0])
    assert d_optimality(m) == pytest.approx(6.0)
    assert inverse_condition(m) == pytest.approx(4.0 / 9.0)
    assert e_optimality(m) == pytest.approx(4.0)
    assert a_optimality(m) == pytest.approx(1 / 81 + 1 / 16)
    # rectangular diagonal: L = 3 singular values
    r = np.zeros((5, 3))
    r[0, 0], r[1, 1], r[2, 2] = 2.0, 4.0, 8.0
    assert d_optimality(r) == pytest.approx(4.0)
    assert inverse_condition(r) == pytest.approx(0.25)
    assert e_optimality(r) == pytest.approx(2.0)


def test_hand_computed_shear_2x2():
    # [[1, 1], [0, 1]]: singular values phi and 1/phi
    m = np.array([[1.0, 1.0], [0.0, 1.0]])
    c = singular_value_criteria(m)
    assert c["d"] == pytest.approx(1.0)
    assert c["cond"] == pytest.approx(1.0 / PHI**2)
    assert c["e"] == pytest.approx(1.0 / PHI)
    assert c["a"] == pytest.approx(3.0)            # phi^2 + phi^-2
    f = covariance_factor_criteria(m)
    assert f["e"] == pytest.approx(PHI)             # largest for a covariance factor
    assert f["a"] == pytest.approx(3.0)             # tr(M M^T) = 1 + 1 + 1


def test_perpendicular_bearings_identity_information():
    jx = identification_matrix([0.0, math.pi / 2])
    np.testing.assert_allclose(jx.T @ jx, np.eye(2), atol=1e-15)
    c = singular_value_criteria(jx)
    assert (c["d"], c["cond"], c["e"], c["a"]) == pytest.approx((1.0, 1.0, 1.0, 2.0))
    # parallel bearings: rank deficient
    par = identification_matrix([0.3, 0.3 + math.pi])
    assert e_optimality(par) == pytest.approx(0.0, abs=1e-12)
    assert inverse_condition(par) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("scale", [0.1, 3.0, -2.0])
def test_scaling_laws(scale):
    rng = np.random.default_rng(3)
    m = rng.normal(size=(7, 2))
    base, scaled = singular_value_criteria(m), singular_value_criteria(scale * m)
    assert scaled["d"] == pytest.approx(abs(scale) * base["d"])
    assert scaled["e"] == pytest.approx(abs(scale) * base["e"])
    assert scaled["cond"] == pytest.approx(base["cond"])
    assert scaled["a"] == pytest.approx(base["a"] / scale**2)


def test_broadcasting_over_leading_axes():
    rng = np.random.default_rng(4)
    stack = rng.normal(size=(3, 4, 6, 2))
    d = d_optimality(stack)
    assert d.shape == (3, 4)
    assert d[1, 2] == pytest.approx(d_optimality(stack[1, 2]))
    covs = np.einsum("...ij,...kj->...ik", stack[..., :2, :], stack[..., :2, :]) + np.eye(2)
    assert covariance_criteria(covs)["a"].shape == (3, 4)


def test_covariance_criteria_match_factor():
    rng = np.random.default_rng(5)
    u = rng.normal(size=(2, 9))
    a, b = covariance_criteria(u @ u.T), covariance_factor_criteria(u)
    for k in a:
        assert a[k] == pytest.approx(b[k], rel=1e-12)


# ---------------------------------------------------------------- names

def test_criterion_keys_and_sense():
    assert len(all_criteria()) == 12
    assert parse_criterion("uncertainty-d") == Criterion("uncertainty", "d")
    assert parse_criterion("posterior-a").key == "posterior-a"
    assert parse_criterion("identification-O1").key == "identification-d"
    assert parse_criterion("uncertainty-o2").key == "uncertainty-cond"
    sense = {c.key: c.maximise for c in all_criteria()}
    assert sense["identification-d"] and sense["identification-e"] and sense["identification-cond"]
    assert not sense["identification-a"]
    assert not sense["uncertainty-d"] and not sense["uncertainty-e"] and not sense["posterior-a"]
    assert sense["uncertainty-cond"] and sense["posterior-cond"]
    assert Criterion("uncertainty", "d").best_index([3.0, 1.0, np.nan, 2.0]) == 1
    assert Criterion("identification", "d").best_index([3.0, 1.0, np.inf * 0, 2.0]) == 0


def test_scores_tie_at_rounding_and_not_at_a_real_difference():
    """Scores equal but for rounding (a few hundred ulps) tie; the smallest real spread
    measured (1.8e-9 relative, identification-d late in a long field mission) does not."""
    rng = np.random.default_rng(3)
    base = 0.2258522446266
    noisy = base * (1.0 + rng.integers(-300, 301, size=360) * np.finfo(float).eps)
    assert noisy.max() > noisy.min() and scores_tied(noisy)
    assert scores_tied(-noisy)                                   # the size is |s|, whatever the sign
    assert scores_tied(np.append(noisy, [np.nan, np.inf]))       # non-finite scores are not candidates
    assert scores_tied(np.zeros(5))                              # all exactly equal, even at 0
    real = noisy.copy()
    real[200] = base * (1.0 - 1.8e-9)
    assert not scores_tied(real)
    edge = np.array([1.0, 1.0 - 0.5 * TIE_RELATIVE_SPREAD]), np.array([1.0, 1.0 - 2.0 * TIE_RELATIVE_SPREAD])
    assert scores_tied(edge[0]) and not scores_tied(edge[1])
    assert not scores_tied([1.0]) and not scores_tied([1.0, np.nan]) and not scores_tied([])
    # far above rounding and far below the smallest real spread
    assert TIE_RELATIVE_SPREAD >= 1000 * np.finfo(float).eps and TIE_RELATIVE_SPREAD <= 1.8e-9 / 1000


@pytest.mark.parametrize("bad", ["uncertainty-x", "fisher-d", "d", "", None, 3])
def test_parse_criterion_rejects(bad):
    with pytest.raises(InputError):
        parse_criterion(bad)


# ---------------------------------------------------------------- pseudo-linear estimate, spread

def test_pseudo_linear_estimate_exact_without_noise():
    rng = np.random.default_rng(6)
    src = np.array([0.3, 1.7])
    u = rng.normal(size=(6, 2))
    x = pseudo_linear_estimate(u, azimuth(src, u))
    assert x.shape == (2,)
    np.testing.assert_allclose(x, src, atol=1e-12)
    np.testing.assert_allclose(pseudo_linear_estimate(u, azimuth(src, u), weights=np.arange(1, 7)), src, atol=1e-12)


def test_pseudo_linear_estimate_refuses():
    with pytest.raises(ObservabilityError):
        pseudo_linear_estimate([[0.0, 0.0]], [0.5])
    with pytest.raises(ObservabilityError):          # repeated bearing from one position
        pseudo_linear_estimate([[0.0, 0.0], [0.0, 0.0]], [0.5, 0.5])
    with pytest.raises(ObservabilityError):          # collinear: along the line of sight
        pseudo_linear_estimate([[0.0, 0.0], [0.0, 0.5]], [math.pi / 2, math.pi / 2])
    with pytest.raises(InputError):
        pseudo_linear_estimate([[0.0, np.nan], [1.0, 0.0]], [0.5, 1.0])
    with pytest.raises(InputError):
        pseudo_linear_estimate([[0.0, 0.0], [1.0, 0.0]], [0.5])
    with pytest.raises(InputError):
        pseudo_linear_estimate([[0.0, 0.0], [1.0, 0.0]], [0.5, 1.0], weights=[1.0, -1.0])


def test_angular_spread():
    assert angular_spread([0.0, math.pi / 2]) == pytest.approx(math.pi / 2)
    assert angular_spread([0.0, math.radians(170)]) == pytest.approx(math.radians(10))
    assert angular_spread([0.0, math.radians(170)], directed=True) == pytest.approx(math.radians(170))
    assert angular_spread([math.radians(179), math.radians(-179)]) == pytest.approx(math.radians(2))
    assert angular_spread([0.1, 0.2, 0.15, 0.12]) == pytest.approx(0.1)
    assert angular_spread([0.4]) == 0.0


# ---------------------------------------------------------------- uncertainty matrix

def _random_design(seed: int, k: int = 25):
    rng = np.random.default_rng(seed)
    src = np.array([0.4, 1.2])
    heads = rng.uniform(-np.pi, np.pi, size=k - 1)
    u = np.vstack([np.zeros(2), np.cumsum(0.05 * np.stack([np.cos(heads), np.sin(heads)], 1), axis=0)])
    m = azimuth(src, u) + rng.normal(scale=0.05, size=k)
    return src, u, m


def test_position_covariance_factor_and_random_walk():
    src, u, m = _random_design(7)
    q = step_covariances(u, MotionNoise(0.05, math.radians(2)))
    np.testing.assert_array_equal(q[0], np.zeros((2, 2)))
    sig = position_covariance(q)
    lu = position_covariance_factor(q)
    np.testing.assert_allclose(lu @ lu.T, sig, atol=1e-18)
    # cov(u_3, u_7) = Q_1 + Q_2 + Q_3
    np.testing.assert_allclose(sig[4:6, 12:14], q[:3].sum(axis=0), atol=1e-18)


@pytest.mark.parametrize("model_sigma", [0.0, 0.02])
def test_uncertainty_covariance_closed_form_equals_u_ut(model_sigma):
    src, u, m = _random_design(8)
    noise = MotionNoise(0.05, math.radians(2))
    umat = uncertainty_matrix(src, u, m, noise, 0.05, model_sigma)
    assert umat.shape == (2, 4 * u.shape[0])
    np.testing.assert_allclose(uncertainty_covariance(src, u, m, noise, 0.05, model_sigma), umat @ umat.T,
                               rtol=1e-10, atol=0)


def _rotate(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


@pytest.mark.parametrize("theta", [0.7, -2.1, math.pi])
def test_rotation_of_world_frame_leaves_criteria_unchanged(theta):
    src, u, m = _random_design(9)
    noise = MotionNoise(0.05, math.radians(2))
    rot = _rotate(theta)
    src_r, u_r, m_r = rot @ src, u @ rot.T, m + theta
    ident, ident_r = singular_value_criteria(identification_matrix(m)), singular_value_criteria(identification_matrix(m_r))
    unc = covariance_criteria(uncertainty_covariance(src, u, m, noise, 0.05, 0.01))
    unc_r = covariance_criteria(uncertainty_covariance(src_r, u_r, m_r, noise, 0.05, 0.01))
    for k in ident:
        assert ident_r[k] == pytest.approx(ident[k], rel=1e-10)
        assert unc_r[k] == pytest.approx(unc[k], rel=1e-9)
    np.testing.assert_allclose(pseudo_linear_estimate(u_r, m_r), rot @ pseudo_linear_estimate(u, m), atol=1e-12)


def test_u_ut_is_first_order_covariance_monte_carlo():
    """Sample covariance of the pseudo-linear estimate from *believed* positions vs U U^T.

    Paper geometry (source 1 m away, 1 cm steps) on a fixed 60-step commanded arc; true
    positions are a random walk (bounded-uniform step-length and heading errors), bearings
    carry bounded-uniform noise. Noise is small (bearing std 0.3 deg, step 3 %, heading 3 deg)
    so first order holds; the motion part is comparable to the bearing part, so W's
    off-diagonal (random-walk) terms matter. With N = 4000 draws the sample covariance has
    ~sqrt(2/N) = 2 % relative error per entry; we allow 10 % (Frobenius) and require that
    dropping the random-walk correlations is off by more than 50 %.
    """
    rng = np.random.default_rng(2016)
    src, r, k, n = np.array([0.0, 1.0]), 0.01, 60, 4000
    heads = np.radians(np.linspace(0.0, 40.0, k - 1))          # a gentle left turn, no LOS
    noise = MotionNoise(0.03 * math.sqrt(3), math.radians(3.0) * math.sqrt(3))  # stds 3 %, 3 deg
    bearing_bound = math.radians(0.3) * math.sqrt(3)
    believed = np.vstack([np.zeros(2), np.cumsum(r * np.stack([np.cos(heads), np.sin(heads)], 1), axis=0)])
    m_nominal = azimuth(src, believed)
    cov_pred = uncertainty_covariance(src, believed, m_nominal, noise, bearing_bound / math.sqrt(3))

    r_true = r * (1 + rng.uniform(-noise.step_rel_bound, noise.step_rel_bound, size=(n, k - 1)))
    a_true = heads + rng.uniform(-noise.heading_bound, noise.heading_bound, size=(n, k - 1))
    steps = r_true[..., None] * np.stack([np.cos(a_true), np.sin(a_true)], -1)
    true = np.concatenate([np.zeros((n, 1, 2)), np.cumsum(steps, axis=1)], axis=1)
    meas = azimuth(src, true) + rng.uniform(-bearing_bound, bearing_bound, size=(n, k))
    est = np.array([pseudo_linear_estimate(believed, meas[i]) for i in range(n)])
    cov_mc = np.cov(est.T)

    rel = np.linalg.norm(cov_mc - cov_pred) / np.linalg.norm(cov_pred)
    print(f"U U^T vs Monte Carlo: relative Frobenius difference {rel:.3f}")
    assert rel < 0.10, (cov_mc, cov_pred)
    # the pseudo-linear estimate's bias is second order (regressor noise, E[cos eps] < 1): small vs sigma
    assert np.linalg.norm(est.mean(axis=0) - src) < 0.3 * math.sqrt(np.trace(cov_pred))
    # without the random-walk correlations (each u_k independent with cov S_k) the prediction is wrong
    q = step_covariances(believed, noise)
    s_k = np.cumsum(q, axis=0)
    jx = identification_matrix(m_nominal)
    w_diag = np.einsum("ka,kab,kb->k", jx, s_k, jx) + (np.hypot(*(src - believed).T) * bearing_bound / math.sqrt(3)) ** 2
    a_inv = np.linalg.inv(jx.T @ jx)
    cov_indep = a_inv @ (jx.T * w_diag) @ jx @ a_inv
    rel_indep = np.linalg.norm(cov_mc - cov_indep) / np.linalg.norm(cov_pred)
    print(f"independent-positions prediction: relative difference {rel_indep:.3f}")
    assert rel_indep > 0.5


def test_compiled_uncertainty_parts_are_the_numpy_path_bit_for_bit(monkeypatch):
    """step_covariances and uncertainty_parts' sums from the compiled kernel
    (graphs/_plankernel.c) are the numpy expressions' to the bit, signs of zero included: K
    from 1 to 3000, the start's zero step, step covariances from motion models (zero
    noise, repeated positions) and random ones over 40 decades, with and without a model
    sigma."""
    from robustloc.graphs import planner

    kernel = planner._kernel
    assert kernel is not None, "graphs/_plankernel.c is not built: pip install -e . (make venv)"
    rng = np.random.default_rng(5)
    for i, k in enumerate((1, 2, 3, 7, 8, 9, 20, 64, 121, 200, 517, 3000) * 4):
        u = np.cumsum(rng.normal(size=(k, 2)) * np.exp(rng.uniform(-5.0, 5.0)), axis=0)
        m = rng.uniform(-4.0, 4.0, k)
        src = rng.normal(size=2) * 100.0
        if i % 2:
            motion = MotionNoise(*((0.01, math.radians(0.1)), (0.0, 0.0), (0.3, 0.5))[i % 3])
            if i % 5 == 0 and k > 2:
                u[1] = u[2]                     # a zero step
            q = step_covariances(u, motion)
            monkeypatch.setattr(planner, "_kernel", None)
            q_numpy = step_covariances(u, motion)
            monkeypatch.setattr(planner, "_kernel", kernel)
            assert np.array_equal(q, q_numpy) and np.array_equal(np.signbit(q), np.signbit(q_numpy)), (i, k)
        else:
            q = rng.normal(size=(k, 2, 2)) * np.exp(rng.uniform(-20.0, 20.0, (k, 1, 1)))
            q[0] = 0.0
        sigma, model = float(rng.uniform(1e-3, 0.2)), (0.0, 0.01)[i % 3 == 0]
        got = []
        for kern in (kernel, None):
            monkeypatch.setattr(planner, "_kernel", kern)
            got.append(uncertainty_parts(src, u, m, q, sigma, model))
        for name in ("normal", "b", "t", "s_last"):
            a, b = getattr(got[0], name), getattr(got[1], name)
            assert np.array_equal(a, b) and np.array_equal(np.signbit(a), np.signbit(b)), (i, k, name)
    with pytest.raises(ValueError):
        kernel.steps(np.zeros(2), np.zeros(2), np.zeros(3), 0.1, 0.1, np.empty((3, 2, 2)))
    with pytest.raises(ValueError):
        kernel.uncertainty(np.zeros((3, 2)), np.zeros((2, 2, 2)), np.zeros(2), np.zeros((3, 2)), 0.1, 0.0,
                           np.empty(12))


def test_u_ut_of_a_fleet_takes_each_vehicles_random_walk_apart_monte_carlo():
    """Two robots on either side of the source, their bearings interleaved round by round as
    a fleet's arrive: each one's dead reckoning is its own random walk from its own exact
    start. U U^T with ``vehicles`` matches the sample covariance of the pseudo-linear estimate
    (N = 4000 draws, 10 % Frobenius, as the one-robot test); read as one chain through the
    interleaved positions (each jump between the robots a "step" of about 2 m) it is off by
    more than 50 %, and it does not depend on the order the two robots' bearings come in."""
    rng = np.random.default_rng(2026)
    src, r, k, n = np.array([0.0, 1.0]), 0.01, 40, 4000
    noise = MotionNoise(0.03 * math.sqrt(3), math.radians(3.0) * math.sqrt(3))  # stds 3 %, 3 deg
    bearing_bound = math.radians(0.3) * math.sqrt(3)
    starts = (np.array([0.0, 0.0]), np.array([0.0, 2.0]))
    heads = (np.radians(np.linspace(0.0, 40.0, k - 1)), np.radians(np.linspace(180.0, 220.0, k - 1)))
    believed = [np.vstack([s, s + np.cumsum(r * np.stack([np.cos(h), np.sin(h)], 1), axis=0)])
                for s, h in zip(starts, heads)]
    rounds = np.stack(believed, axis=1).reshape(2 * k, 2)          # v1, v2, v1, v2, ...
    vehicles = np.tile([1, 2], k)
    m_nominal = azimuth(src, rounds)
    sigma = bearing_bound / math.sqrt(3)
    cov_pred = uncertainty_covariance(src, rounds, m_nominal, noise, sigma, vehicles=vehicles)

    true = []
    for s, h in zip(starts, heads):
        r_true = r * (1 + rng.uniform(-noise.step_rel_bound, noise.step_rel_bound, size=(n, k - 1)))
        a_true = h + rng.uniform(-noise.heading_bound, noise.heading_bound, size=(n, k - 1))
        steps = r_true[..., None] * np.stack([np.cos(a_true), np.sin(a_true)], -1)
        true.append(s + np.concatenate([np.zeros((n, 1, 2)), np.cumsum(steps, axis=1)], axis=1))
    true_rounds = np.stack(true, axis=2).reshape(n, 2 * k, 2)
    meas = azimuth(src, true_rounds) + rng.uniform(-bearing_bound, bearing_bound, size=(n, 2 * k))
    est = np.array([pseudo_linear_estimate(rounds, meas[i]) for i in range(n)])
    cov_mc = np.cov(est.T)

    rel = np.linalg.norm(cov_mc - cov_pred) / np.linalg.norm(cov_pred)
    print(f"fleet U U^T vs Monte Carlo: relative Frobenius difference {rel:.3f}")
    assert rel < 0.10, (cov_mc, cov_pred)
    one_chain = uncertainty_covariance(src, rounds, m_nominal, noise, sigma)
    rel_chain = np.linalg.norm(cov_mc - one_chain) / np.linalg.norm(cov_pred)
    print(f"one chain through both robots: relative difference {rel_chain:.3f}")
    assert rel_chain > 0.5
    order = np.argsort(vehicles, kind="stable")                     # every v1 bearing, then v2's
    np.testing.assert_allclose(uncertainty_covariance(src, rounds[order], m_nominal[order], noise, sigma,
                                                      vehicles=vehicles[order]), cov_pred, rtol=1e-10, atol=0)
    with pytest.raises(InputError, match="vehicles"):
        uncertainty_covariance(src, rounds, m_nominal, noise, sigma, vehicles=vehicles[:-1])
