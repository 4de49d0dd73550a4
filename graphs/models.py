"""Robot motion and goniometric sensor models (Massein et al. 2016, eqs. 11-13).

Frames (DESIGN §2): world = horizontal plane of MAVLink LOCAL_NED, x north, y east,
metres. Angles in radians from +x toward +y; ``azimuth = atan2(dy, dx)``.

Everything here is pure numpy and broadcasts over leading axes, so the planner can
evaluate all candidate headings in one expression.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from robustloc.errors import InputError

SQRT3 = math.sqrt(3.0)


def wrap_angle(angle):
    """Wrap to (-pi, pi]; floats and arrays. An angle already inside is returned
    unchanged, bit for bit (the subtraction from pi would cost it an ulp). The one wrap of
    graphs/: a Python float takes a scalar path (GTSAM factor callbacks call it per
    factor), equal to the array path bit for bit."""
    if type(angle) is float:
        if -math.pi < angle <= math.pi:
            return angle
        return math.pi - (math.pi - angle) % (2.0 * math.pi)
    a = np.asarray(angle, dtype=float)
    if a.ndim and a.size and a.min() > -np.pi and a.max() <= np.pi:
        return a.copy(order="K")      # all inside (the usual residuals): np.where's copy, in two reductions
    w = np.where((a > -np.pi) & (a <= np.pi), a, np.pi - np.mod(np.pi - a, 2.0 * np.pi))
    return float(w) if w.ndim == 0 else w


def uniform_std(bound: float) -> float:
    """Standard deviation of a uniform error on [-bound, +bound]: bound/sqrt(3)."""
    return float(bound) / SQRT3


#: below this heading bound (rad) the moments of cos e and sin e come from their Taylor
#: series (through b^14), which the closed forms lose to cancellation (1 - sin(2b)/(2b)
#: at b = 1e-5 keeps 6 digits); at 0.25 rad the two agree to 1e-12 relative
_SERIES_BELOW = 0.25
#: Var(cos e) = (1 + sinc 2b)/2 - sinc^2 b and (1 - E cos 2e)/2 = (1 - sinc 2b)/2, for e
#: uniform on [-b, b], as series in b^2 (the coefficients of b^0, b^2, ..., b^14)
_VAR_COS_SERIES = (0.0, 0.0, 1 / 45, -1 / 315, 1 / 4725, -4 / 467775, 2 / 8513505, -1 / 212837625)
_MEAN_SIN2_SERIES = (0.0, 1 / 3, -1 / 15, 2 / 315, -1 / 2835, 2 / 155925, -2 / 6081075, 4 / 638512875)


def _series(coeffs, b: float) -> float:
    b2, out = b * b, 0.0
    for c in reversed(coeffs):
        out = out * b2 + c
    return out


def uniform_heading_moments(b: float) -> tuple[float, float, float, float]:
    """``(E cos e, E cos^2 e, Var cos e, E sin^2 e)`` of a heading error ``e`` uniform on
    ``[-b, b]`` (rad): ``sinc b``, ``(1 + sinc 2b)/2``, ``(1 + sinc 2b)/2 - sinc^2 b`` and
    ``(1 - sinc 2b)/2`` (``sinc x = sin(x)/x``; E sin e = E sin e cos e = 0)."""
    b = abs(float(b))
    if b == 0.0:
        return 1.0, 1.0, 0.0, 0.0
    sinc = math.sin(b) / b
    if b < _SERIES_BELOW:
        var_cos, sin2 = _series(_VAR_COS_SERIES, b), _series(_MEAN_SIN2_SERIES, b)
        return sinc, 1.0 - sin2, var_cos, sin2
    cos2 = (1.0 + math.sin(2.0 * b) / (2.0 * b)) / 2.0
    return sinc, cos2, cos2 - sinc * sinc, 1.0 - cos2


def motion_step(position, heading, step_length):
    """Eq. (11): ``u_{k+1} = u_k + r (cos a, sin a)``; heading absolute, world frame."""
    u = np.asarray(position, dtype=float)
    a = np.asarray(heading, dtype=float)
    d = np.stack([np.cos(a), np.sin(a)], axis=-1) * np.asarray(step_length, dtype=float)[..., None]
    return u + d


def azimuth(source, position):
    """Explicit bearing model: azimuth (rad, world frame) of ``source`` seen from ``position``."""
    d = np.asarray(source, dtype=float) - np.asarray(position, dtype=float)
    m = np.arctan2(d[..., 1], d[..., 0])
    return float(m) if np.ndim(m) == 0 else m


_TURN = np.array([-1.0, 1.0])    # (d_y, d_x) * _TURN = [-d_y, d_x], exactly


def azimuth_gradient(source, position):
    """``g = dm/ds = [-d_y, d_x] / rho^2`` with ``d = s - u``; ``dm/du = -g``."""
    d = np.asarray(source, dtype=float) - np.asarray(position, dtype=float)
    if d.shape == (2,):
        # one point (the gate's, a bearing at a time): the same operations on Python floats
        dx, dy = d.tolist()
        rho2 = dx * dx + dy * dy
        return np.array([-dy / rho2, dx / rho2])
    return (d[..., ::-1] * _TURN) / (d * d).sum(axis=-1, keepdims=True)


def body_bearing(source, pose):
    """Body-frame bearing of ``source`` from ``pose = (x, y, theta)``, wrapped."""
    p = np.asarray(pose, dtype=float)
    return wrap_angle(azimuth(source, p[..., :2]) - p[..., 2])


def implicit_residual(source, position, measured_azimuth):
    """Eq. (12): ``f = [sin m, -cos m] . (x - u)`` (metres; zero for a perfect bearing)."""
    m = np.asarray(measured_azimuth, dtype=float)
    d = np.asarray(source, dtype=float) - np.asarray(position, dtype=float)
    return np.sin(m) * d[..., 0] - np.cos(m) * d[..., 1]


def identification_row(measured_azimuth):
    """Eq. (14): row of ``J_x = df/dx``: ``[sin m, -cos m]``."""
    m = np.asarray(measured_azimuth, dtype=float)
    return np.stack([np.sin(m), -np.cos(m)], axis=-1)


def implicit_jacobians(source, position, measured_azimuth):
    """Eq. (13): ``(J_x, J_u, J_m)`` of the implicit residual at one or many steps.

    ``J_x = [sin m, -cos m]``, ``J_u = -J_x``, ``J_m = [cos m, sin m] . (x - u)``
    (approximately the range rho).
    """
    m = np.asarray(measured_azimuth, dtype=float)
    jx = identification_row(m)
    d = np.asarray(source, dtype=float) - np.asarray(position, dtype=float)
    jm = np.cos(m) * d[..., 0] + np.sin(m) * d[..., 1]
    return jx, -jx, jm


@dataclass(frozen=True)
class MotionNoise:
    """Bounded-uniform motion errors of one step (paper §3.3).

    ``step_rel_bound``: relative step-length error bound (0.01 = 1 %);
    ``heading_bound``: absolute heading error bound, rad.

    A commanded (believed) step ``r (cos a, sin a)`` is in truth ``r (1 + eps) (cos(a + e),
    sin(a + e))`` with ``eps`` and ``e`` uniform (:meth:`sample`). Its exact first two
    moments, in the step's frame (along, across the track), with ``s`` the length error's
    relative std and ``sinc x = sin(x)/x``:

    - mean ``r sinc(b)`` along the track, 0 across (:attr:`mean_step_scale`, :meth:`mean_step`);
    - variances ``r^2 ((1 + s^2)(1 + sinc 2b)/2 - sinc^2 b)`` along and
      ``r^2 (1 + s^2)(1 - sinc 2b)/2`` across, uncorrelated (:attr:`along_rel_std`,
      :attr:`cross_rel_std`).

    To first order in ``b`` they are the paper's: mean ``r``, stds ``r s`` and ``r b/sqrt(3)``
    (docs/estimator.md, how wide a heading error the odometry model holds).
    """

    step_rel_bound: float = 0.01
    heading_bound: float = math.radians(0.1)

    def __post_init__(self) -> None:
        for name in ("step_rel_bound", "heading_bound"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise InputError(f"MotionNoise.{name} must be finite and >= 0, got {v!r}")

    # computed once (read by every step covariance); the instance stays immutable
    @functools.cached_property
    def step_rel_std(self) -> float:
        """Std of the step length's relative error, bound/sqrt(3)."""
        return uniform_std(self.step_rel_bound)

    @functools.cached_property
    def heading_std(self) -> float:
        """Std of the heading error, bound/sqrt(3) rad (the heading after a step)."""
        return uniform_std(self.heading_bound)

    @functools.cached_property
    def _moments(self) -> tuple[float, float, float]:
        """(sinc b, along-track variance, cross-track variance) of a unit step."""
        sinc, cos2, var_cos, sin2 = uniform_heading_moments(self.heading_bound)
        s2 = self.step_rel_std ** 2
        # (1 + s^2) E cos^2 e - (E cos e)^2, written so that it is s^2 exactly at b = 0
        return sinc, s2 * cos2 + var_cos, (1.0 + s2) * sin2

    @property
    def mean_step_scale(self) -> float:
        """The true step's mean length over the commanded one: ``sinc(b)`` (1 at b = 0)."""
        return self._moments[0]

    @functools.cached_property
    def along_rel_std(self) -> float:
        """Along-track std of the true step about its mean, per metre of commanded step."""
        return self.step_rel_std if self.heading_bound == 0.0 else math.sqrt(self._moments[1])

    @functools.cached_property
    def cross_rel_std(self) -> float:
        """Cross-track std of the true step, per metre of commanded step."""
        return math.sqrt(self._moments[2])

    def mean_step(self, displacement):
        """The true step's mean for a commanded (believed) ``displacement``: ``sinc(b) d``."""
        k = self.mean_step_scale
        if type(displacement) is tuple:
            return tuple(k * float(x) for x in displacement)
        return np.asarray(displacement, dtype=float) * k

    def step_covariance_terms(self, cos_a, sin_a, step_length, floor: float = 0.0):
        """Entries (q11, q12, q22) of :meth:`step_covariance` from cos/sin of the heading
        (arrays broadcast): ``var_r c^2 + var_t s^2``, ``(var_r - var_t) c s``,
        ``var_r s^2 + var_t c^2`` with ``var_r = (r along_rel_std)^2`` and
        ``var_t = (r cross_rel_std)^2``, each at least ``floor`` (m^2;
        factors.floored_odometry_covariance)."""
        var_r = (step_length * self.along_rel_std) ** 2
        var_t = (step_length * self.cross_rel_std) ** 2   # transverse
        if floor:
            var_r, var_t = np.maximum(var_r, floor), np.maximum(var_t, floor)
        cc, ss, cs = cos_a * cos_a, sin_a * sin_a, cos_a * sin_a
        return var_r * cc + var_t * ss, (var_r - var_t) * cs, var_r * ss + var_t * cc

    def step_covariance(self, heading, step_length):
        """World-frame covariance ``Q`` of the true step for a commanded ``r (cos a, sin a)``.

        ``Q = R diag(var_r, var_t) R^T``, ``R`` the rotation by ``a``, ``var_r = (r along_rel_std)^2``,
        ``var_t = (r cross_rel_std)^2`` (the exact second moments about the mean step).
        Broadcasts over ``heading``; shape ``(..., 2, 2)``.
        """
        if type(heading) is float and type(step_length) is float:
            # one step (an odometry step, the gate's steps since its joint): the same
            # operations on Python floats (math.cos/sin equal numpy's bit for bit, and a
            # float's ** 2 is numpy's scalar one), without the arrays
            q11, q12, q22 = self.step_covariance_terms(math.cos(heading), math.sin(heading), step_length)
            return np.array([[q11, q12], [q12, q22]])
        a = np.asarray(heading, dtype=float)
        r = np.asarray(step_length, dtype=float) * np.ones_like(a)
        q11, q12, q22 = self.step_covariance_terms(np.cos(a), np.sin(a), r)
        q = np.empty(a.shape + (2, 2))
        q[..., 0, 0] = q11
        q[..., 1, 1] = q22
        q[..., 0, 1] = q[..., 1, 0] = q12
        return q

    def sample(self, rng: np.random.Generator, heading: float, step_length: float) -> tuple[float, float]:
        """Draw the true (step length, heading) for a commanded step (bounded uniform)."""
        r = step_length * (1.0 + rng.uniform(-self.step_rel_bound, self.step_rel_bound))
        a = heading + rng.uniform(-self.heading_bound, self.heading_bound)
        return float(r), float(a)


BEARING_NOISE_KINDS = ("uniform", "gaussian", "student-t")


@dataclass(frozen=True)
class BearingNoise:
    """Error model of one bearing reading, rad (the sensor's half of the mission model).

    ``kind``: "uniform" (the paper's bounded error, bound = std sqrt(3)), "gaussian", or
    "student-t" with ``dof`` > 2 degrees of freedom scaled to the same ``std``
    (scale = std sqrt((dof - 2) / dof)); ``outlier_rate``: fraction of readings replaced
    by an error uniform on the circle (a gross outlier: reflection, wrong target).

    :meth:`sample` makes the same number of draws for every reading of one model (one,
    plus two when ``outlier_rate`` > 0), so a seeded stream stays aligned whatever
    the values drawn.
    """

    kind: str = "uniform"
    std: float = uniform_std(math.radians(10.0))
    dof: float = 3.0
    outlier_rate: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in BEARING_NOISE_KINDS:
            raise InputError(f"bearing noise kind must be one of {', '.join(BEARING_NOISE_KINDS)}, got {self.kind!r}")
        for name, lo, hi in (("std", 0.0, math.pi), ("outlier_rate", 0.0, 1.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v < hi):
                raise InputError(f"BearingNoise.{name} must be a number in [{lo}, {hi}), got {v!r}")
        if isinstance(self.dof, bool) or not isinstance(self.dof, (int, float)) or not (
                math.isfinite(self.dof) and self.dof > 2.0):
            raise InputError(f"BearingNoise.dof must be a finite number > 2 (finite variance), got {self.dof!r}")

    @classmethod
    def uniform(cls, bound: float) -> "BearingNoise":
        """The paper's error: uniform on [-bound, +bound] rad."""
        return cls("uniform", uniform_std(bound))

    @property
    def bound(self) -> float:
        """Half-width of the uniform error, rad (std sqrt(3); the other kinds: the same)."""
        return self.std * SQRT3

    def sample(self, rng: np.random.Generator) -> float:
        """One error draw, rad (not wrapped)."""
        if self.kind == "uniform":
            b = self.bound
            e = float(rng.uniform(-b, b))
        elif self.kind == "gaussian":
            e = float(rng.normal(0.0, self.std))
        else:
            e = float(self.std * math.sqrt((self.dof - 2.0) / self.dof) * rng.standard_t(self.dof))
        if self.outlier_rate > 0.0:
            coin, wrong = float(rng.random()), float(rng.uniform(-math.pi, math.pi))
            if coin < self.outlier_rate:
                return wrong
        return e


def check_point(value, name: str) -> np.ndarray:
    """Return ``value`` as a finite float array of shape (2,), or raise InputError."""
    if type(value) is np.ndarray and value.shape == (2,) and value.dtype == np.float64:
        x, y = value.tolist()        # the common case (each odometry step), without the reductions
        if math.isfinite(x) and math.isfinite(y):
            return value
    try:
        p = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be two numbers, got {value!r}") from exc
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise InputError(f"{name} must be two finite numbers, got {value!r}")
    return p


def check_angle(value, name: str) -> float:
    """Return ``value`` as a finite float angle wrapped to (-pi, pi], or raise InputError."""
    try:
        a = float(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a number (rad), got {value!r}") from exc
    if not math.isfinite(a) or abs(a) > 1e3:
        raise InputError(f"{name} must be a finite angle in rad, got {value!r}")
    return wrap_angle(a)
