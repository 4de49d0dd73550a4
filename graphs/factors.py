"""GTSAM factors for bearing-only localisation (DESIGN §3).

Variables: robot poses ``Pose2(x, y, theta)`` (world frame, theta = heading from +x
toward +y) and the source ``Point2`` (numpy array of shape (2,)).

* :func:`azimuth_factor` — world-frame goniometer: ``m = atan2(s_y - t_y, s_x - t_x)``.
* :func:`body_bearing_factor` — body-frame bearing: GTSAM's ``BearingFactor2D``.
* :func:`odometry_factor` — one motion step (eq. 11) as a world-frame displacement
  with the motion model's covariance ``Q(a, r)`` plus the heading after the step.
* :func:`bearing_noise` — the bearings' noise model: Gaussian, or GTSAM's ``Robust``
  wrapper with a Huber or Cauchy M-estimator; :func:`robust_loss` and
  :func:`robust_weight` are the same functions on numpy arrays of whitened residuals
  (for the archive and the source-only solves), equal to GTSAM's ``mEstimator``.

Residual functions are pure (``*_error``) and fill Jacobians only when asked (STYLE §2);
the ``CustomFactor`` adapters are one line each.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from robustloc.errors import InputError
from robustloc.graphs.models import MotionNoise, wrap_angle


#: least standard deviation of an odometry factor's components (m, m, rad)
ODOMETRY_STD_FLOOR = 1e-6


def azimuth_error(pose: gtsam.Pose2, source: np.ndarray, measured: float, jacobians: list | None = None) -> np.ndarray:
    """``wrap(atan2(d_y, d_x) - m)`` with ``d = s - t`` (rad).

    Jacobians (Pose2 tangent = body-frame [dx, dy, dtheta]): ``de/dpose = [-g R, 0]``,
    ``de/ds = g`` with ``g = [-d_y, d_x] / rho^2``.
    """
    sx, sy = np.asarray(source, dtype=float).tolist()
    dx, dy = sx - pose.x(), sy - pose.y()
    rho2 = dx * dx + dy * dy
    err = wrap_angle(math.atan2(dy, dx) - measured)
    if jacobians is not None:
        gx, gy = (-dy / rho2, dx / rho2) if rho2 > 0.0 else (0.0, 0.0)
        th = pose.theta()
        c, s = math.cos(th), math.sin(th)
        jacobians[0] = np.array([[-(gx * c + gy * s), -(-gx * s + gy * c), 0.0]])
        jacobians[1] = np.array([[gx, gy]])
    return np.array([err])


def odometry_error(pose_a: gtsam.Pose2, pose_b: gtsam.Pose2, displacement: np.ndarray, heading: float,
                   jacobians: list | None = None) -> np.ndarray:
    """``[t_b - t_a - d, wrap(theta_b - heading)]`` (m, m, rad), world frame.

    Jacobians: ``de/dpose_a = [[-R_a, 0], [0, 0]]``, ``de/dpose_b = [[R_b, 0], [0, 1]]``.
    """
    d0, d1 = displacement[0], displacement[1]
    err = np.array([pose_b.x() - pose_a.x() - d0, pose_b.y() - pose_a.y() - d1,
                    wrap_angle(pose_b.theta() - heading)])
    if jacobians is not None:
        ra, rb = pose_a.rotation(), pose_b.rotation()
        ca, sa, cb, sb = ra.c(), ra.s(), rb.c(), rb.s()     # R = [[c, -s], [s, c]], Rot2.matrix()'s
        ha = np.zeros((3, 3))
        ha[0, 0], ha[0, 1], ha[1, 0], ha[1, 1] = -ca, sa, -sa, -ca
        hb = np.zeros((3, 3))
        hb[0, 0], hb[0, 1], hb[1, 0], hb[1, 1], hb[2, 2] = cb, -sb, sb, cb, 1.0
        jacobians[0] = ha
        jacobians[1] = hb
    return err


#: robust losses of the bearing factors: "none" (Gaussian), "huber", "cauchy"
ROBUST_LOSSES = ("none", "huber", "cauchy")


def bearing_noise(sigma: float, loss: str = "none", k: float = 3.0):
    """1-D noise model of a bearing of std ``sigma`` (rad): Gaussian, or GTSAM's
    ``noiseModel.Robust`` with ``mEstimator.Huber(k)`` / ``Cauchy(k)``; ``k`` is in
    sigmas (the M-estimator sees the whitened residual ``e / sigma``)."""
    base = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
    if loss == "none":
        return base
    if loss == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(float(k)), base)
    if loss == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(float(k)), base)
    raise InputError(f"robust loss must be one of {', '.join(ROBUST_LOSSES)}, got {loss!r}")


def robust_loss(z, loss: str = "none", k: float = 3.0) -> np.ndarray:
    """rho(z) of whitened residuals ``z`` (GTSAM's ``mEstimator.loss``; z^2/2 for "none").
    Twice the sum over the bearings is the chi^2 the estimators report."""
    z = np.abs(np.asarray(z, dtype=float))
    if loss == "none":
        return 0.5 * z * z
    if loss == "huber":
        if z.ndim and z.size and z.max() <= k:       # every residual inside the quadratic part
            return 0.5 * z * z
        return np.where(z <= k, 0.5 * z * z, k * z - 0.5 * k * k)
    if loss == "cauchy":
        return 0.5 * k * k * np.log1p((z / k) ** 2)
    raise InputError(f"robust loss must be one of {', '.join(ROBUST_LOSSES)}, got {loss!r}")


def robust_weight(z, loss: str = "none", k: float = 3.0) -> np.ndarray:
    """IRLS weight rho'(z)/z of whitened residuals ``z`` (GTSAM's ``mEstimator.weight``)."""
    z = np.abs(np.asarray(z, dtype=float))
    if loss == "none":
        return np.ones_like(z)
    if loss == "huber":
        if z.ndim and z.size and z.max() <= k:
            return np.ones_like(z)
        return np.where(z <= k, 1.0, k / np.maximum(z, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (z / k) ** 2)
    raise InputError(f"robust loss must be one of {', '.join(ROBUST_LOSSES)}, got {loss!r}")


def azimuth_factor(pose_key: int, source_key: int, measured: float, sigma: float,
                   noise=None) -> gtsam.CustomFactor:
    """World-frame azimuth ``measured`` (rad) of the source from the pose, std ``sigma`` (rad).
    ``noise``: a 1-D noise model to use instead (e.g. :func:`bearing_noise` with a loss)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)) if noise is None else noise
    m = float(measured)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians):
        return azimuth_error(values.atPose2(pose_key), values.atPoint2(source_key), m, jacobians)

    return gtsam.CustomFactor(noise, [pose_key, source_key], error)


def body_bearing_factor(pose_key: int, source_key: int, measured: float, sigma: float,
                        noise=None) -> gtsam.BearingFactor2D:
    """Body-frame bearing (rad, from the robot's heading toward its right = +y side);
    ``noise`` as in :func:`azimuth_factor`."""
    noise = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma)) if noise is None else noise
    return gtsam.BearingFactor2D(pose_key, source_key, gtsam.Rot2(float(measured)), noise)


def odometry_covariance(motion: MotionNoise, displacement: np.ndarray, heading_std: float,
                        floor: float = 0.0) -> np.ndarray:
    """3x3 covariance of :func:`odometry_error`: ``blkdiag(Q(a, r), heading_std^2)``, with
    the along- and cross-track variances of Q and the heading's each at least ``floor``."""
    r = float(np.hypot(displacement[0], displacement[1]))
    a = math.atan2(displacement[1], displacement[0])
    q11, q12, q22 = motion.step_covariance_terms(math.cos(a), math.sin(a), r, floor)   # MotionNoise.step_covariance
    return np.array([[q11, q12, 0.0], [q12, q22, 0.0], [0.0, 0.0, max(heading_std**2, floor)]])


def floored_odometry_covariance(motion: MotionNoise, displacement: np.ndarray, heading_std: float) -> np.ndarray:
    """:func:`odometry_covariance` with the step's along- and cross-track std and the
    heading's std each at least ODOMETRY_STD_FLOOR: the covariance of :func:`odometry_factor`
    (whose (2, 2) block is the archive's walk step).

    A perfect motion model or a sub-micron step still needs a covariance GTSAM can factor
    next to bearings: at least 1 um and 1 urad standard deviation. Floored in the step's
    frame, not on the world-axis diagonal: an oblique step with an exact heading (a
    rank-one Q) would keep a singular covariance there (docs/estimator.md, the floors)."""
    return odometry_covariance(motion, displacement, heading_std, ODOMETRY_STD_FLOOR**2)


def odometry_factor(key_a: int, key_b: int, displacement, heading: float, motion: MotionNoise,
                    heading_std: float, min_step: float = 1e-9, covariance: np.ndarray | None = None
                    ) -> gtsam.CustomFactor:
    """Motion step ``u_b = u_a + sinc(b) d`` (eq. 11 with the true step's mean,
    ``MotionNoise.mean_step``) with covariance from the motion model.

    ``displacement``: the commanded (believed) step, world-frame (north, east) metres; ``heading``: robot heading after
    the step (rad); ``heading_std``: std of that heading (rad). A step shorter than
    ``min_step`` has no direction and is refused (the motion covariance is singular).
    ``covariance``: :func:`floored_odometry_covariance` of these arguments, when the
    caller already has it.
    """
    d = np.asarray(displacement, dtype=float).reshape(2)
    d0, d1 = d.tolist()
    r = float(np.hypot(d[0], d[1]))
    if not (math.isfinite(d0) and math.isfinite(d1) and math.isfinite(heading)):
        raise InputError(f"odometry step must be finite, got d={d.tolist()}, heading={heading!r}")
    if r < min_step:
        raise InputError(f"zero-length odometry step ({r:.3g} m < {min_step:.3g} m): no motion to add")
    cov = floored_odometry_covariance(motion, d, heading_std) if covariance is None else covariance
    noise = gtsam.noiseModel.Gaussian.Covariance(cov)
    h = float(wrap_angle(heading))
    dd = motion.mean_step((d0, d1))   # Python floats: the same subtractions as numpy's scalars, without their overhead

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians):
        return odometry_error(values.atPose2(key_a), values.atPose2(key_b), dd, h, jacobians)

    return gtsam.CustomFactor(noise, [key_a, key_b], error)
