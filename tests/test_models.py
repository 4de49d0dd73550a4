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


def test_step_covariance_matches_sampled_displacements():
    noise = M.MotionNoise(0.05, math.radians(5.0))
    rng = np.random.default_rng(3)
    a0, r0 = 0.7, 2.0
    d = np.array([M.motion_step([0, 0], a, r) for r, a in (noise.sample(rng, a0, r0) for _ in range(40000))])
    emp = np.cov(d.T)
    q = noise.step_covariance(a0, r0)
    # first-order model vs bounded-uniform samples: within a few percent
    assert np.allclose(emp, q, rtol=0.05, atol=1e-3 * np.abs(q).max())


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
