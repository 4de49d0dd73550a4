"""graphs.archive: the step's scalar and direct-LAPACK paths give the bits of the numpy
expressions they stand for (the estimator's results may not move by an ulp)."""

import math

import numpy as np
import pytest

from robustloc.graphs import archive as A
from robustloc.graphs.models import MotionNoise


def _same_bits(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.array_equal(a.view(np.int64), b.view(np.int64))


def _rows(rng, n, body_share):
    a = np.zeros((n, 9))
    a[:, 1] = rng.uniform(-math.pi, math.pi, n)
    a[:, 2] = rng.uniform(0.01, 0.2, n)
    a[:, 8] = np.where(rng.random(n) < body_share, rng.uniform(1e-8, 1e-4, n), 0.0)
    return a


@pytest.mark.parametrize("n", [1, 2, 5, 31, 32, 33, 200])
@pytest.mark.parametrize("body_share", [0.0, 0.5, 1.0])
def test_one_pose_sums_and_information_equal_the_array_forms(n, body_share):
    rng = np.random.default_rng(n)
    a = _rows(rng, n, body_share)
    wi, r = rng.uniform(0.5, 400.0, n), rng.normal(0.0, 0.2, n)
    sums = A._pose_sums(a, wi, r, np.zeros(n, dtype=np.int64), 1)[0]
    one = A._one_pose_sums(a, wi, r)
    assert _same_bits(sums, one)
    w, t = A._pose_information(sums, 0.0)
    assert _same_bits([w, t], A._one_pose_information(one))


def test_direct_lapack_calls_equal_numpy_linalg_and_raise_the_same():
    rng = np.random.default_rng(3)
    for n in (2, 3, 4):
        for _ in range(200):
            m = rng.normal(size=(n, n))
            spd = m @ m.T + 0.1 * np.eye(n)
            b, bm = rng.normal(size=n), rng.normal(size=(n, n))
            assert _same_bits(A._inv(spd), np.linalg.inv(spd))
            lam, vec = A._eigh(spd)
            ref = np.linalg.eigh(spd)
            assert _same_bits(lam, ref[0]) and _same_bits(vec, ref[1])
            low = A._cholesky(spd)
            assert _same_bits(low, np.linalg.cholesky(spd))
            assert _same_bits(A._solve(low, b), np.linalg.solve(low, b))
            assert _same_bits(A._solve(low, bm), np.linalg.solve(low, bm))
    with pytest.raises(np.linalg.LinAlgError):
        A._inv(np.zeros((2, 2)))
    with pytest.raises(np.linalg.LinAlgError):
        A._solve(np.zeros((2, 2)), np.ones(2))
    with pytest.raises(np.linalg.LinAlgError):
        A._cholesky(-np.eye(3))


def test_walk_steps_from_floats_equal_the_array_sums():
    rng = np.random.default_rng(8)
    mn = MotionNoise()
    walk = A.RandomWalk(np.array([0.3, -0.2]), 1e-3)
    dr, cum = np.array([0.3, -0.2]), np.eye(2).reshape(4) * 1e-6
    for _ in range(300):
        d = rng.uniform(-0.02, 0.02, 2)
        q = A.floored_step_covariance(mn, d)
        walk.add_step(d, q)
        dr, cum = dr + d, cum + q.reshape(4)
    assert _same_bits(walk.dr[-1], dr) and _same_bits(walk.cum[-1], cum)
