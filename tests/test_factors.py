"""graphs.factors: analytic Jacobians against gtsam.utils.numerical_derivative."""

import math

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

from robustloc.errors import InputError
from robustloc.graphs.factors import (ODOMETRY_STD_FLOOR, azimuth_error, azimuth_factor, body_bearing_factor,
                                      floored_odometry_covariance, odometry_error, odometry_factor)
from robustloc.graphs.models import MotionNoise, azimuth, body_bearing

rng = np.random.default_rng(11)


def random_pose():
    return gtsam.Pose2(*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi))


@pytest.mark.parametrize("trial", range(25))
def test_azimuth_jacobians_match_numerical(trial):
    pose, src = random_pose(), rng.uniform(-3, 3, 2)
    m = rng.uniform(-math.pi, math.pi)
    jac = [None, None]
    azimuth_error(pose, src, m, jac)
    f = lambda p, s: azimuth_error(p, s, m)  # noqa: E731
    num_p = numericalDerivative21(f, pose, src)
    num_s = numericalDerivative22(f, pose, src)
    assert np.allclose(jac[0], num_p, atol=1e-6)
    assert np.allclose(jac[1], num_s, atol=1e-6)


@pytest.mark.parametrize("trial", range(25))
def test_odometry_jacobians_match_numerical(trial):
    a, b = random_pose(), random_pose()
    d, h = rng.uniform(-1, 1, 2), rng.uniform(-3, 3)
    jac = [None, None]
    odometry_error(a, b, d, h, jac)
    f = lambda pa, pb: odometry_error(pa, pb, d, h)  # noqa: E731
    assert np.allclose(jac[0], numericalDerivative21(f, a, b), atol=1e-6)
    assert np.allclose(jac[1], numericalDerivative22(f, a, b), atol=1e-6)


def test_azimuth_factor_zero_error_at_truth_and_wrapped():
    pose, src = gtsam.Pose2(0.0, 0.0, 0.3), np.array([-1.0, -1e-9])
    m = azimuth(src, [0.0, 0.0])   # close to +pi
    v = gtsam.Values()
    v.insert(1, pose)
    v.insert(2, src)
    f = azimuth_factor(1, 2, m, 0.1)
    assert f.error(v) == pytest.approx(0.0, abs=1e-12)
    # a measurement on the other side of the +-pi cut is a small error, not 2 pi
    f2 = azimuth_factor(1, 2, -math.pi + 0.01, 0.1)
    assert abs(f2.unwhitenedError(v)[0]) < 0.02


def test_body_bearing_factor_agrees_with_model():
    pose, src = gtsam.Pose2(0.2, -0.1, 1.0), np.array([1.0, 2.0])
    b = body_bearing(src, [0.2, -0.1, 1.0])
    v = gtsam.Values()
    v.insert(1, pose)
    v.insert(2, src)
    assert body_bearing_factor(1, 2, b, 0.05).error(v) == pytest.approx(0.0, abs=1e-12)
    assert body_bearing_factor(1, 2, b + 0.05, 0.05).error(v) == pytest.approx(0.5, rel=1e-6)


def test_odometry_factor_covariance_from_motion_model():
    mn = MotionNoise(0.01, math.radians(0.1))
    d = np.array([0.0, 0.01])
    f = odometry_factor(1, 2, d, math.pi / 2, mn, 1e-3)
    cov = np.linalg.inv(f.noiseModel().R().T @ f.noiseModel().R())
    q = mn.step_covariance(math.pi / 2, 0.01)
    assert np.allclose(cov[:2, :2], q, rtol=1e-6)
    assert cov[2, 2] == pytest.approx(1e-6)


def test_the_odometry_factor_holds_the_true_steps_mean():
    """The factor's error is zero where the pose moved by the true step's mean
    ``sinc(b) d`` (MotionNoise.mean_step), not by the commanded ``d``: at a 30 deg heading
    bound the commanded step leaves a whitened along-track error of over 0.6 sigma."""
    mn = MotionNoise(0.01, math.radians(30.0))
    d = np.array([0.006, -0.008])
    f = odometry_factor(1, 2, d, -0.9, mn, 1e-3)
    a = gtsam.Pose2(0.3, -0.1, 0.2)
    at_mean, at_commanded = gtsam.Values(), gtsam.Values()
    for v, step in ((at_mean, mn.mean_step(d)), (at_commanded, d)):
        v.insert(1, a)
        v.insert(2, gtsam.Pose2(a.x() + step[0], a.y() + step[1], -0.9))
    assert f.error(at_mean) < 1e-20
    assert 2 * f.error(at_commanded) > 0.6 ** 2
    assert mn.mean_step_scale == pytest.approx(math.sin(math.radians(30.0)) / math.radians(30.0), rel=1e-15)


def test_odometry_factor_refuses_zero_and_nonfinite_steps():
    mn = MotionNoise()
    with pytest.raises(InputError):
        odometry_factor(1, 2, [0.0, 0.0], 0.0, mn, 1e-3)
    with pytest.raises(InputError):
        odometry_factor(1, 2, [float("nan"), 0.0], 0.0, mn, 1e-3)


@pytest.mark.parametrize("trial", range(25))
def test_jacobians_equal_the_matrix_forms_bit_for_bit(trial):
    """The callbacks' closed-form Jacobians are the matrix expressions they replace, to
    the bit: ``-R_a``, ``R_b`` from Rot2.matrix() and ``[-g R, 0]`` from numpy arrays; the
    odometry residual of a step given as Python floats is the array step's."""
    a, b = random_pose(), random_pose()
    d, h = rng.uniform(-1, 1, 2), rng.uniform(-3, 3)
    jac = [None, None]
    err = odometry_error(a, b, d, h, jac)
    ha, hb = np.zeros((3, 3)), np.eye(3)
    ha[:2, :2] = -a.rotation().matrix()
    hb[:2, :2] = b.rotation().matrix()
    assert np.array_equal(jac[0], ha) and np.array_equal(jac[1], hb)
    t_a, t_b = a.translation(), b.translation()
    assert np.array_equal(err[:2], t_b - t_a - d)
    floats = [None, None]      # the factor's closure passes the step as Python floats: the same bits
    assert np.array_equal(odometry_error(a, b, tuple(d.tolist()), h, floats), err)
    assert np.array_equal(floats[0], ha) and np.array_equal(floats[1], hb)
    src, m = rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)
    azimuth_error(a, src, m, jac)
    dd = src - a.translation()
    g = np.array([-dd[1], dd[0]]) / (dd[0] * dd[0] + dd[1] * dd[1])
    c, s = math.cos(a.theta()), math.sin(a.theta())
    assert np.array_equal(jac[0], np.array([[-(g[0] * c + g[1] * s), -(-g[0] * s + g[1] * c), 0.0]]))
    assert np.array_equal(jac[1], g.reshape(1, 2))


def test_floored_odometry_covariance_is_the_factors_and_floors_each_std():
    mn = MotionNoise(0.01, math.radians(0.1))
    d = np.array([0.006, -0.008])
    cov = floored_odometry_covariance(mn, d, 1e-3)
    q = mn.step_covariance(math.atan2(d[1], d[0]), float(np.hypot(d[0], d[1])))
    assert np.array_equal(cov[:2, :2], q) and cov[2, 2] == 1e-3**2
    f = odometry_factor(1, 2, d, -0.9, mn, 1e-3)
    assert np.allclose(np.linalg.inv(f.noiseModel().R().T @ f.noiseModel().R()), cov, rtol=1e-9, atol=0)
    tiny = floored_odometry_covariance(MotionNoise(0.0, 0.0), d, 1e-9)
    assert np.array_equal(np.diag(tiny), np.full(3, ODOMETRY_STD_FLOOR**2))


@pytest.mark.parametrize("loss", ["none", "huber", "cauchy"])
def test_robust_loss_and_weight_inside_path_equal_the_general_one(loss):
    from robustloc.graphs.factors import robust_loss, robust_weight
    z_in = rng.normal(0.0, 1.0, 2000).clip(-2.9, 2.9)
    z_mixed = np.r_[z_in, 3.0, -7.5]
    for z in (z_in, z_mixed):
        a = np.abs(z)
        ref_loss = {"none": 0.5 * a * a, "huber": np.where(a <= 3.0, 0.5 * a * a, 3.0 * a - 4.5),
                    "cauchy": 4.5 * np.log1p((a / 3.0) ** 2)}[loss]
        ref_w = {"none": np.ones_like(a), "huber": np.where(a <= 3.0, 1.0, 3.0 / np.maximum(a, 1e-300)),
                 "cauchy": 1.0 / (1.0 + (a / 3.0) ** 2)}[loss]
        assert np.array_equal(robust_loss(z, loss, 3.0), ref_loss)
        assert np.array_equal(robust_weight(z, loss, 3.0), ref_w)


def test_the_odometry_floor_acts_along_and_across_the_step():
    # a length error but an exact heading: Q has rank one; on an oblique step the world-axis
    # diagonal is above the floor, yet the cross-track std must be floored too, or the
    # factor's covariance stays singular (every run of such a scenario was indeterminate)
    mn = MotionNoise(0.01, 0.0)
    d = np.array([0.01, 0.01]) / math.sqrt(2.0)
    cov = floored_odometry_covariance(mn, d, 0.0)
    t = np.array([-d[1], d[0]]) / 0.01
    a = d / 0.01
    assert t @ cov[:2, :2] @ t == pytest.approx(ODOMETRY_STD_FLOOR**2, rel=1e-6)
    assert a @ cov[:2, :2] @ a == pytest.approx((0.01 * mn.step_rel_std) ** 2, rel=1e-9)
    assert np.linalg.eigvalsh(cov).min() == pytest.approx(ODOMETRY_STD_FLOOR**2, rel=1e-6)
    assert cov[2, 2] == ODOMETRY_STD_FLOOR**2
