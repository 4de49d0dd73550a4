"""The bearings' a posteriori variance factor: is the bearing std the one the estimator is told?

Two statistics, one test. The graph estimator tests its normalised *innovations* (the
tracking literature's NIS test; Bar-Shalom, Li and Kirubarajan, "Estimation with
Applications to Tracking and Navigation"): each bearing's residual at the prediction
before it is used, ``nu_k = wrap(azimuth(s_hat, u_k) - m_k)``, over its predicted variance
``S_k = sigma_k^2 [+ the heading's, body frame] + h P h^T`` (P the joint covariance of its
pose and the source), the gate's own two numbers. Innovations of a consistent filter are
white, so

    S = sum nu_k^2 / S_k ~ chi^2(n)   when the told std is right (no dof absorbed),

O(1) a bearing and blind to the estimates poses keep once they leave the fixed-lag window
(:class:`InnovationSum`). Only innovations predicted where the azimuth is close to linear
over P count (INNOVATION_MAX_REL_STD). The implicit estimator has no prediction (it re-solves its
regression from every bearing at each update); it keeps the least-squares residuals below.

Least-squares adjustment's global test (geodesy's "variance of unit weight", a physicist's
reduced chi-square, the Birge ratio): with ``n`` bearings of told std ``sigma_k`` and the
normalised residuals ``z_k = wrap(azimuth(s_hat, u_k) - m_k) / sigma_k`` at the estimate,

    S = sum z_k^2 ~ chi^2(n - 2)   when the told std is right (Gaussian errors),

two degrees of freedom fewer than bearings because the fit of the source absorbs them (the
poses absorb almost nothing: their odometry is far more precise than the bearings' lines
at the source's range; if they absorbed more, S would only be smaller, so the upper test
stays conservative). The variance factor ``S / (n - 2)`` estimates ``(true / told std)^2``.

:func:`bearing_variance_test` reads the test's two tails; the estimators keep the latest one
(``EstimatorBase.variance_test``), the service puts it on its health
(docs/api.md#servicehealth) and ``EstimatorConfig.covariance_scale = "residual"`` scales
the published source covariance by the factor when it is significantly above 1
(docs/science.md, "scaling the covariance by the bearing residual").

:func:`chi2_tails` and :func:`chi2_quantile` are the project's one home of the chi-square
distribution (any dof): this test's, and the comparison's NEES test over runs
(``sim.stats.nees_test``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

#: each tail of the global test: a residual this improbable under the told std is called
#: off (the service warns; ``covariance_scale = "residual"`` scales). Small because the test
#: is re-read as the bearings grow, many times a mission, on statistics that are cumulative
VARIANCE_TEST_ALPHA = 1e-3
#: parameters the bearings' fit absorbs: the source's two coordinates
FIT_DOF = 2
#: an innovation counts only when the source's std relative to the bearing's pose,
#: sqrt(tr cov(s - u)), is below this fraction of their distance: above it the azimuth is far
#: from linear over the prediction's covariance, h P h^T understates the innovation's spread
#: (right bearings read 2-3 x), as it does just after the source enters and near the source
INNOVATION_MAX_REL_STD = 0.1


def chi2_tails(x: float, dof: float) -> tuple[float, float]:
    """(P(X <= x), P(X > x)) for X ~ chi^2(dof), any dof > 0: the regularised incomplete
    gamma functions P(dof/2, x/2) and Q(dof/2, x/2), by their series below x/2 < dof/2 + 1
    and Lentz's continued fraction above (Numerical Recipes §6.2), each tail computed
    directly so that a small one keeps its relative precision."""
    if not (dof > 0 and math.isfinite(dof)):
        raise ValueError(f"chi2_tails: dof must be a finite positive number, got {dof!r}")
    if not x > 0.0:
        return 0.0, 1.0
    if math.isinf(x):
        return 1.0, 0.0
    a, y = 0.5 * dof, 0.5 * x
    log_front = -y + a * math.log(y) - math.lgamma(a)
    if y < a + 1.0:
        term = total = 1.0 / a
        ap = a
        for _ in range(10_000):
            ap += 1.0
            term *= y / ap
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        lower = min(1.0, math.exp(log_front) * total)
        return lower, 1.0 - lower
    tiny = 1e-300
    b = y + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    upper = min(1.0, math.exp(log_front) * h)
    return 1.0 - upper, upper


@functools.lru_cache(maxsize=256)
def chi2_quantile(q: float, dof: float) -> float:
    """x with P(X <= x) = ``q`` for X ~ chi^2(dof), 0 < q < 1, any dof > 0: bisection on
    :func:`chi2_tails`, on the lower tail below q = 1/2 and the upper one above, so a
    quantile far in either tail is found from a tail kept to its relative precision."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"chi2_quantile: q must be in (0, 1), got {q!r}")
    chi2_tails(1.0, dof)                     # the dof's check

    def below(x: float) -> bool:             # P(X <= x) < q
        lower, upper = chi2_tails(x, dof)
        return lower < q if q <= 0.5 else upper > 1.0 - q

    lo, hi = 0.0, float(dof) + 20.0 * math.sqrt(2.0 * dof) + 50.0
    while below(hi):
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if below(mid):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class VarianceTest:
    """The bearings' global test at one estimate.

    sum_sq: ``S``, the sum of the squared normalised innovations (``statistic`` "innovations")
    or residuals at the estimate (``"residuals"``) over ``bearings`` (the gate's outliers
    left out); dof: ``bearings``, or ``bearings - FIT_DOF`` for residuals; factor: ``S / dof``,
    the estimated (true / told std)^2; p_over / p_under: P(chi^2(dof) >= S) / P(chi^2(dof) <= S)
    under the told std.
    """

    sum_sq: float
    bearings: int
    dof: int
    factor: float
    p_over: float
    p_under: float
    statistic: str = "residuals"

    @property
    def verdict(self) -> str:
        """"noisier than told" | "less noisy than told" (a tail below VARIANCE_TEST_ALPHA) | "consistent"."""
        if self.p_over < VARIANCE_TEST_ALPHA:
            return "noisier than told"
        if self.p_under < VARIANCE_TEST_ALPHA:
            return "less noisy than told"
        return "consistent"

    @property
    def covariance_factor(self) -> float:
        """What ``covariance_scale = "residual"`` multiplies the source covariance by: the
        factor when the bearings are significantly noisier than told, else 1 (never below
        the model's covariance)."""
        return self.factor if self.p_over < VARIANCE_TEST_ALPHA and self.factor > 1.0 else 1.0

    def to_dict(self) -> dict:
        return {"factor": round(self.factor, 4), "bearings": self.bearings, "dof": self.dof,
                "p_over": float(f"{self.p_over:.3g}"), "p_under": float(f"{self.p_under:.3g}"),
                "verdict": self.verdict, "statistic": self.statistic}


def bearing_variance_test(sum_sq: float, bearings: int, statistic: str = "residuals") -> VarianceTest | None:
    """The global test of ``bearings`` squared normalised residuals (FIT_DOF absorbed) or
    innovations (none absorbed) summing ``sum_sq``; None with no degree of freedom left."""
    dof = int(bearings) - (FIT_DOF if statistic == "residuals" else 0)
    if dof < 1 or not math.isfinite(sum_sq):
        return None
    p_under, p_over = chi2_tails(float(sum_sq), dof)
    return VarianceTest(float(sum_sq), int(bearings), dof, float(sum_sq) / dof, p_over, p_under, statistic)


class InnovationSum:
    """Running sum of the squared normalised innovations ``nu^2 / S`` of the bearings a
    filter lets in, those predicted where the linearisation is poor left out
    (INNOVATION_MAX_REL_STD; ``offered`` counts them all)."""

    def __init__(self) -> None:
        self.offered = 0
        self.sum_sq = 0.0
        self.count = 0

    def add(self, innovation: float, variance: float, rel_std: float) -> None:
        """One innovation (rad), its predicted variance (rad^2) and the source's std relative
        to the pose over their distance at the prediction."""
        self.offered += 1
        if rel_std <= INNOVATION_MAX_REL_STD and variance > 0.0 and math.isfinite(innovation):
            self.sum_sq += innovation * innovation / variance
            self.count += 1

    def test(self) -> VarianceTest | None:
        return bearing_variance_test(self.sum_sq, self.count, "innovations")
