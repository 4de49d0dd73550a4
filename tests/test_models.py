"""graphs.models: eqs. 11-13, angle wrapping, motion covariance."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from robustloc.errors import InputError
from robustloc.graphs import models as M

angles = st.floats(-50.0, 50.0, allow_nan=False)


@given(angles)
def test_wrap_angle_range_and_equivalence(a):
    w = M.wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_wrap_angle_pi_maps_to_plus_pi():
    assert M.wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert M.wrap_angle(3 * math.pi) == pytest.approx(math.pi)


def test_motion_step_eq11_and_broadcast():
    u = M.motion_step([1.0, 2.0], math.pi / 2, 0.5)
    assert u == pytest.approx([1.0, 2.5])
    many = M.motion_step([0.0, 0.0], np.array([0.0, math.pi]), 2.0)
    assert many.shape == (2, 2)
    assert many[1] == pytest.approx([-2.0, 0.0])


def test_azimuth_compass_convention():
    # north = +x -> 0, east = +y -> +pi/2 (DESIGN §2)
    assert M.azimuth([1, 0], [0, 0]) == pytest.approx(0.0)
    assert M.azimuth([0, 1], [0, 0]) == pytest.approx(math.pi / 2)


@settings(max_examples=50)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5))
def test_implicit_residual_zero_for_exact_bearing_and_jacobians(sx, sy, ux, uy):
    s, u = np.array([sx, sy]), np.array([ux, uy])
    if np.linalg.norm(s - u) < 1e-3:
        return
    m = M.azimuth(s, u)
    assert abs(M.implicit_residual(s, u, m)) < 1e-9
    jx, ju, jm = M.implicit_jacobians(s, u, m)
    # J_m equals the range for an exact bearing (paper: rho_k)
    assert jm == pytest.approx(np.linalg.norm(s - u), rel=1e-9)
    assert ju == pytest.approx(-jx)
    # finite differences of f(u, x, m)
    h = 1e-6
    for i in range(2):
        e = np.eye(2)[i] * h
        num_x = (M.implicit_residual(s + e, u, m) - M.implicit_residual(s - e, u, m)) / (2 * h)
        num_u = (M.implicit_residual(s, u + e, m) - M.implicit_residual(s, u - e, m)) / (2 * h)
        assert num_x == pytest.approx(jx[i], abs=1e-6)
        assert num_u == pytest.approx(ju[i], abs=1e-6)
    num_m = (M.implicit_residual(s, u, m + h) - M.implicit_residual(s, u, m - h)) / (2 * h)
    assert num_m == pytest.approx(jm, rel=1e-5, abs=1e-7)


def _step_frame_draws(noise, rng, a0, r0, n):
    """n true steps of ``noise.sample`` for the commanded ``r0 (cos a0, sin a0)``, in the
    step's frame: (along, across) the commanded track."""
    r, a = np.array([noise.sample(rng, a0, r0) for _ in range(n)]).T
    return M.motion_step(np.zeros(2), a - a0, r)       # rotated by -a0: the step's frame


def _z(x, expected_mean):
    """z of a sample mean against its expectation (the sample's own standard error)."""
    return (x.mean() - expected_mean) / (x.std(ddof=1) / math.sqrt(len(x)))


def _z_var(x, y, expected):
    """z of the sample covariance of (x, y) against ``expected``; its standard error from
    the sample's fourth moments, sqrt(Var((x - mx)(y - my)) / n)."""
    p = (x - x.mean()) * (y - y.mean())
    return (p.mean() - expected) / (p.std(ddof=1) / math.sqrt(len(p)))


@pytest.mark.parametrize("rel_bound,heading_deg", [(0.01, 10.0), (0.2, 30.0), (0.05, 45.0), (0.3, 90.0)])
def test_the_step_moments_are_those_of_the_sampled_steps(rel_bound, heading_deg):
    """MotionNoise's mean step and covariance against 60 000 draws of its own ``sample``:
    every moment within 4.5 standard errors (a false alarm in about 7e-6 of streams per
    moment), and the first-order model's mean and along-track variance rejected."""
    noise = M.MotionNoise(rel_bound, math.radians(heading_deg))
    rng = np.random.default_rng(20261218)
    a0, r0, n = 0.7, 2.0, 60000
    t = _step_frame_draws(noise, rng, a0, r0, n)
    along, cross = t[:, 0], t[:, 1]
    mean = noise.mean_step(r0 * np.array([math.cos(a0), math.sin(a0)]))
    assert np.allclose(mean, noise.mean_step_scale * r0 * np.array([math.cos(a0), math.sin(a0)]), rtol=1e-15)
    c, s = math.cos(a0), math.sin(a0)
    q = np.array([[c, s], [-s, c]]) @ noise.step_covariance(a0, r0) @ np.array([[c, -s], [s, c]])   # step frame
    assert abs(q[0, 1]) < 1e-12 * q[0, 0]
    assert q[0, 0] == pytest.approx((r0 * noise.along_rel_std) ** 2, rel=1e-12)
    assert q[1, 1] == pytest.approx((r0 * noise.cross_rel_std) ** 2, rel=1e-12)
    zs = [_z(along, r0 * noise.mean_step_scale), _z(cross, 0.0),
          _z_var(along, along, q[0, 0]), _z_var(cross, cross, q[1, 1]), _z_var(along, cross, 0.0)]
    assert max(abs(z) for z in zs) < 4.5, zs
    # the first-order model fails the same test: its mean step (the commanded one) and
    # its along-track variance (r sigma_rel)^2, already at 10 deg
    assert abs(_z(along, r0)) > 6.0 and abs(_z_var(along, along, (r0 * noise.step_rel_std) ** 2)) > 6.0


def test_the_moments_reduce_to_the_first_order_model_and_have_no_cancellation():
    """At b = 0 the exact model is the first-order one (the paper's unscaled rule's zero
    noise among them); for small b its stds approach r sigma_rel and r b/sqrt(3) at
    O(b^2), and the series below 0.25 rad meets the closed forms there."""
    flat = M.MotionNoise(0.01, 0.0)
    assert flat.mean_step_scale == 1.0 and flat.cross_rel_std == 0.0 and flat.along_rel_std == flat.step_rel_std
    assert np.array_equal(M.MotionNoise(0.0, 0.0).step_covariance(0.3, 1.0), np.zeros((2, 2)))
    for b in (1e-7, 1e-4, 1e-2):
        mn = M.MotionNoise(0.0, b)
        assert mn.cross_rel_std == pytest.approx(b / math.sqrt(3.0) * math.sqrt(1.0 - b * b / 5.0), rel=1e-9)
        assert mn.along_rel_std == pytest.approx(b * b / math.sqrt(45.0), rel=1e-3)    # Var cos e = b^4/45 + O(b^6)
        assert 1.0 - mn.mean_step_scale == pytest.approx(b * b / 6.0, rel=1e-3)
    lo, hi = M.uniform_heading_moments(0.25 * (1 - 1e-12)), M.uniform_heading_moments(0.25)
    assert np.allclose(lo, hi, rtol=1e-10, atol=0)


def test_motion_noise_rejects_bad_bounds():
    with pytest.raises(InputError):
        M.MotionNoise(float("nan"), 0.1)
    with pytest.raises(InputError):
        M.MotionNoise(0.01, -1.0)


@pytest.mark.parametrize("bad", [[1.0], [float("inf"), 0.0], "ab", None])
def test_check_point_rejects(bad):
    with pytest.raises(InputError):
        M.check_point(bad, "p")


def test_wrap_angle_scalar_path_equals_the_array_path_bit_for_bit():
    """The one wrap of graphs/: a Python float (the factor callbacks' path) and an array
    give the same bits, inside (-pi, pi] and outside it, ends included."""
    rng = np.random.default_rng(11)
    a = np.r_[rng.uniform(-60.0, 60.0, 20_000), math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.0, -0.0, 1e-300]
    arr = M.wrap_angle(a)
    scalar = np.array([M.wrap_angle(float(x)) for x in a])
    assert np.array_equal(arr.view(np.int64), scalar.view(np.int64))
    assert arr.min() > -math.pi and arr.max() <= math.pi


def _same_bits(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.array_equal(a.view(np.int64), b.view(np.int64))


def test_one_step_paths_equal_the_array_paths_bit_for_bit():
    """The Python-float paths of one step (an odometry step, the gate's one point) give the
    bits of the array paths on the same step: step_covariance of a float heading and
    length against the same call on 0-d arrays (a float's ``** 2`` is numpy's scalar
    power, as there; a batch squares, which differs in the last bit now and then), and
    azimuth_gradient of one point against the broadcast over many."""
    rng = np.random.default_rng(5)
    mn = M.MotionNoise(0.01, math.radians(0.1))
    heads = np.r_[rng.uniform(-math.pi, math.pi, 3000), 0.0, math.pi, -math.pi / 2]
    lengths = np.r_[rng.uniform(1e-6, 2.0, 3000), 0.01, 1.0, 1e-9]
    arrays = np.array([mn.step_covariance(np.asarray(a), np.asarray(r)) for a, r in zip(heads, lengths)])
    one = np.array([mn.step_covariance(float(a), float(r)) for a, r in zip(heads, lengths)])
    assert _same_bits(arrays, one)
    assert np.allclose(mn.step_covariance(heads, lengths), one, rtol=1e-15, atol=0)
    src, pts = rng.uniform(-5, 5, 2), rng.uniform(-5, 5, (3000, 2))
    assert _same_bits(M.azimuth_gradient(src, pts), np.array([M.azimuth_gradient(src, p) for p in pts]))


def test_check_point_fast_path_is_the_checked_array():
    p = np.array([0.5, -2.0])
    assert M.check_point(p, "p") is p or np.shares_memory(M.check_point(p, "p"), p)
    for bad in (np.array([np.inf, 0.0]), np.array([0.0, np.nan])):
        with pytest.raises(InputError, match="finite"):
            M.check_point(bad, "p")


def test_wrap_angle_all_inside_path_is_a_copy_with_the_same_bits():
    rng = np.random.default_rng(2)
    inside = rng.uniform(-math.pi + 1e-12, math.pi, 5000)
    mixed = np.r_[inside, -math.pi, 4.0]
    for a in (inside, mixed, inside.reshape(50, 100).T, np.r_[math.pi, 0.0, -0.0]):
        w = M.wrap_angle(a)
        ref = np.where((a > -np.pi) & (a <= np.pi), a, np.pi - np.mod(np.pi - a, 2.0 * np.pi))
        assert _same_bits(w, ref) and w.flags.f_contiguous == ref.flags.f_contiguous
        assert not np.shares_memory(w, a)
