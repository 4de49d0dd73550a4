"""Identifiability criteria, identification and uncertainty matrices (Massein et al. 2016, §2.3-2.4, §3.2).

Frames and units: world frame of DESIGN §2 (x north, y east, metres); azimuths in rad
from +x toward +y. Every function is pure numpy and broadcasts over leading axes (the sums
of :func:`uncertainty_parts` and :func:`step_covariances` also run in the planner's compiled
kernel, the same bits).

Singular-value criteria (paper §2.3), on the singular values s_1 >= ... >= s_L of a matrix M:

- ``O1`` (D-optimality) ``= (prod_l s_l)^(1/L)``   -> :func:`d_optimality`
- ``O2`` (inverse condition number) ``= s_L / s_1`` -> :func:`inverse_condition`
- ``O3`` (E-optimality) ``= s_L``                   -> :func:`e_optimality`
- ``A``  (A-optimality) ``= tr((M^T M)^-1) = sum_l s_l^-2`` -> :func:`a_optimality`

Criterion families and their sense (this convention matters; see :class:`Criterion`):

``identification`` -- M = J_x, the identification matrix (eq. 14, rows ``[sin m_k, -cos m_k]``).
    J_x is an *information* factor (J_x^T J_x is the normal matrix), so O1, O2, O3 are
    **maximised** and A = tr((J_x^T J_x)^-1) is **minimised**.

``uncertainty`` -- M = U, the uncertainty matrix (eqs. 10, 15)
    ``U = -J_x^+ [J_u L_u, J_m sigma_m, -sigma_f I]``, each column block scaled by the
    standard deviation of its uncertainty source (L_u L_u^T = Sigma_u, the covariance of the
    dead-reckoned positions, a random walk). U is a *covariance* factor:
    ``U U^T = Cov(x_hat)`` to first order, with singular values sigma_1 >= sigma_2 = square
    roots of the eigenvalues of Cov. Criteria:

    * ``d``    = (sigma_1 sigma_2)^(1/2) = det(Cov)^(1/4), **minimised** (the paper's choice, Fig. 1);
    * ``cond`` = sigma_2 / sigma_1, **maximised** (balanced uncertainty);
    * ``e``    = sigma_1, the *largest* singular value, **minimised**. This is the E-optimal
      sense for a covariance factor (reduce the worst direction). The paper's literal
      O3 = sigma_L of U would minimise the *best-known* direction, which is not what
      E-optimality means; we deliberately use sigma_1 and say so here;
    * ``a``    = tr(U U^T) = tr(Cov), **minimised**.

``posterior`` -- the same covariance criteria as ``uncertainty``, on the factor graph's 2x2
    marginal covariance Sigma of the source (sigma = sqrt(eig Sigma)).

Planner keys are ``"<family>-<name>"``, e.g. ``"identification-d"``, ``"uncertainty-cond"``,
``"posterior-a"``; :func:`parse_criterion` parses them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robustloc.errors import InputError, ObservabilityError
from robustloc.graphs.models import MotionNoise, identification_row

FAMILIES = ("identification", "uncertainty", "posterior")
NAMES = ("d", "cond", "e", "a")
#: Largest condition number of the 2x2 normal matrix accepted by :func:`pseudo_linear_estimate`.
MAX_NORMAL_CONDITION = 1e12
#: Candidate scores whose spread (max - min) is at most this times their largest magnitude
#: are a tie (:func:`scores_tied`): about 4500 ulps (float64's 2.2e-16), far above the few
#: ulps of rounding a 2x2 criterion carries, far below the smallest spread a real choice has
#: shown (1.8e-9: identification-d after 900 steps of field-100m; docs/policy.md, "Ties").
TIE_RELATIVE_SPREAD = 1e-12


# ----------------------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------------------

def _finite_array(value, name: str, shape_tail: tuple[int, ...] | None = None, ndim: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be numeric, got {value!r}") from exc
    if ndim is not None and a.ndim != ndim:
        raise InputError(f"{name} must have {ndim} dimension(s), got shape {a.shape}")
    if shape_tail is not None and a.shape[a.ndim - len(shape_tail):] != shape_tail:
        raise InputError(f"{name} must have trailing shape {shape_tail}, got {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"{name} must be finite")
    return a


def _bearing_set(positions, azimuths) -> tuple[np.ndarray, np.ndarray]:
    u = _finite_array(positions, "positions", shape_tail=(2,), ndim=2)
    m = _finite_array(azimuths, "azimuths", ndim=1)
    if m.shape[0] != u.shape[0]:
        raise InputError(f"positions ({u.shape[0]}) and azimuths ({m.shape[0]}) differ in length")
    return u, m


# ----------------------------------------------------------------------------------------------
# Closed-form estimate and observability (paper eq. 12)
# ----------------------------------------------------------------------------------------------

def pseudo_linear_estimate(positions, azimuths, weights=None) -> np.ndarray:
    """Closed-form pseudo-linear least-squares source estimate (paper eq. 12).

    ``x_hat = argmin_x sum_k w_k ([sin m_k, -cos m_k] . (x - u_k))^2``, i.e. the solution of
    ``(sum_k w_k j_k j_k^T) x = sum_k w_k j_k j_k^T u_k`` with ``j_k = identification_row(m_k)``.

    positions: (K, 2) robot positions u_k, m, world frame; azimuths: (K,) world-frame
    azimuths m_k, rad; weights: optional (K,) non-negative weights (e.g. 1/(rho_k sigma_m)^2).
    Returns the estimate, shape (2,), m, world frame.

    Raises InputError on malformed input and ObservabilityError when fewer than two bearings
    are given or the 2x2 normal matrix has condition number > 1e12 (parallel bearing lines).
    """
    u, m = _bearing_set(positions, azimuths)
    if m.shape[0] < 2:
        raise ObservabilityError(f"the source needs at least two bearings, got {m.shape[0]}")
    if weights is None:
        w = np.ones_like(m)
    else:
        w = _finite_array(weights, "weights", ndim=1)
        if w.shape != m.shape or np.any(w < 0.0):
            raise InputError("weights must be (K,) finite and non-negative")
    j = identification_row(m)                      # (K, 2)
    wj = j * w[:, None]
    normal = wj.T @ j                              # (2, 2)
    rhs = wj.T @ np.sum(j * u, axis=1)             # sum w_k j_k (j_k . u_k)
    eig = np.linalg.eigvalsh(normal)
    if not (eig[1] > 0.0) or eig[0] <= eig[1] / MAX_NORMAL_CONDITION:
        raise ObservabilityError(
            "bearing lines are (nearly) parallel: normal matrix condition "
            f"{(eig[1] / eig[0]) if eig[0] > 0 else math.inf:.3g} > {MAX_NORMAL_CONDITION:.0e}"
        )
    return np.linalg.solve(normal, rhs)


def angular_spread(azimuths, *, directed: bool = False, checked: bool = False) -> float:
    """Angular spread of a set of bearings, rad.

    The width of the smallest arc containing every bearing. With ``directed=False`` (default)
    bearings are taken as *lines* (m and m + pi are the same line, which is what matters for
    triangulating the source), so the spread lies in [0, pi); two bearings 90 deg apart give
    pi/2, 170 deg apart give 10 deg. With ``directed=True`` the azimuths themselves are used,
    spread in [0, 2 pi). Fewer than two bearings give 0. ``checked``: ``azimuths`` is
    already a finite float array (no check).
    """
    m = azimuths.reshape(-1) if checked else _finite_array(azimuths, "azimuths").reshape(-1)
    if m.size < 2:
        return 0.0
    period = 2.0 * np.pi
    scale = 1.0 if directed else 2.0               # lines: double the angles
    a = np.mod(m * scale, period)
    a.sort()
    widest = max(float((a[1:] - a[:-1]).max()), float(a[0] + period - a[-1]))   # gaps, the wrap-around last
    return float((period - widest) / scale)


# ----------------------------------------------------------------------------------------------
# Singular-value criteria (paper §2.3)
# ----------------------------------------------------------------------------------------------

def singular_values(matrix) -> np.ndarray:
    """Singular values s_1 >= ... >= s_L of ``matrix`` (..., n, p), shape (..., min(n, p))."""
    return np.linalg.svd(np.asarray(matrix, dtype=float), compute_uv=False)


def d_optimality(matrix) -> np.ndarray | float:
    """O1 = (prod_l s_l)^(1/L), the geometric mean of the singular values (paper §2.3)."""
    s = singular_values(matrix)
    with np.errstate(divide="ignore"):
        out = np.exp(np.mean(np.log(s), axis=-1))
    return _scalar(out)


def inverse_condition(matrix) -> np.ndarray | float:
    """O2 = s_L / s_1, the inverse condition number, in [0, 1] (0 for a zero matrix)."""
    s = singular_values(matrix)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(s[..., 0] > 0, s[..., -1] / s[..., 0], 0.0)
    return _scalar(out)


def e_optimality(matrix) -> np.ndarray | float:
    """O3 = s_L, the smallest singular value."""
    return _scalar(singular_values(matrix)[..., -1])


def largest_singular_value(matrix) -> np.ndarray | float:
    """s_1, the largest singular value (E-criterion of a covariance factor such as U)."""
    return _scalar(singular_values(matrix)[..., 0])


def a_optimality(matrix) -> np.ndarray | float:
    """A = tr((M^T M)^-1) = sum_l s_l^-2 for an information factor M (inf if rank deficient)."""
    s = singular_values(matrix)
    with np.errstate(divide="ignore"):
        out = np.sum(1.0 / (s * s), axis=-1)
    return _scalar(out)


def singular_value_criteria(matrix) -> dict[str, np.ndarray | float]:
    """All four information-sense criteria of ``matrix``: {"d", "cond", "e", "a"}.

    Use for the identification family (M = J_x). For covariance factors (U) use
    :func:`covariance_factor_criteria`.
    """
    return {"d": d_optimality(matrix), "cond": inverse_condition(matrix),
            "e": e_optimality(matrix), "a": a_optimality(matrix)}


def covariance_factor_criteria(matrix) -> dict[str, np.ndarray | float]:
    """Covariance-sense criteria of a factor M with Cov = M M^T (uncertainty family).

    ``d`` = (prod s)^(1/L), ``cond`` = s_L/s_1, ``e`` = s_1 (largest), ``a`` = sum s^2 = tr(Cov).
    L = number of rows of M (2 for the source).
    """
    s = singular_values(matrix)
    return {"d": d_optimality(matrix), "cond": inverse_condition(matrix),
            "e": _scalar(s[..., 0]), "a": _scalar(np.sum(s * s, axis=-1))}


def covariance_criteria(cov) -> dict[str, np.ndarray | float]:
    """Covariance-sense criteria of a (..., L, L) covariance, sigma_l = sqrt(eig Cov).

    Equal to :func:`covariance_factor_criteria` of any factor U with U U^T = Cov.
    """
    c = _finite_array(cov, "covariance")
    lam = np.clip(np.linalg.eigvalsh(c)[..., ::-1], 0.0, None)   # descending
    sig = np.sqrt(lam)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.exp(np.mean(np.log(sig), axis=-1))
        cond = np.where(sig[..., 0] > 0, sig[..., -1] / sig[..., 0], 0.0)
    return {"d": _scalar(d), "cond": _scalar(cond), "e": _scalar(sig[..., 0]),
            "a": _scalar(np.trace(c, axis1=-2, axis2=-1))}


def _scalar(x):
    x = np.asarray(x)
    return float(x) if x.ndim == 0 else x


# ----------------------------------------------------------------------------------------------
# Criterion names
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Criterion:
    """One planner criterion: a family (identification / uncertainty / posterior) and a name
    (d / cond / e / a). ``maximise`` gives its sense (module docstring)."""

    family: str
    name: str

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise InputError(f"unknown criterion family {self.family!r}; use one of {', '.join(FAMILIES)}")
        if self.name not in NAMES:
            raise InputError(f"unknown criterion {self.name!r}; use one of {', '.join(NAMES)}")

    @property
    def key(self) -> str:
        return f"{self.family}-{self.name}"

    @property
    def maximise(self) -> bool:
        if self.family == "identification":
            return self.name != "a"
        return self.name == "cond"

    def best_index(self, scores) -> int:
        """Index of the best finite score (first one on exact ties: the planner settles
        ties by geometry, :func:`scores_tied`); InputError if none is finite."""
        s = np.asarray(scores, dtype=float)
        finite = np.isfinite(s)
        if not finite.any():
            raise InputError(f"no finite {self.key} score among {s.size} candidates")
        s = np.where(finite, s, -np.inf if self.maximise else np.inf)
        return int(np.argmax(s) if self.maximise else np.argmin(s))

    def better(self, a: float, b: float) -> bool:
        """True when score ``a`` is strictly better than ``b``."""
        return a > b if self.maximise else a < b

    def __str__(self) -> str:
        return self.key


def scores_tied(scores) -> bool:
    """True when no finite score of ``scores`` is measurably better than another: at least
    two are finite and ``max - min <= TIE_RELATIVE_SPREAD * max |s|`` over them (all zero is
    a tie). The sense of the criterion does not matter. Non-finite scores are ignored."""
    s = np.asarray(scores, dtype=float).reshape(-1)
    s = s[np.isfinite(s)]
    if s.size < 2:
        return False
    hi, lo = float(s.max()), float(s.min())
    return hi - lo <= TIE_RELATIVE_SPREAD * max(abs(hi), abs(lo))


def all_criteria() -> tuple[Criterion, ...]:
    return tuple(Criterion(f, n) for f in FAMILIES for n in NAMES)


def parse_criterion(text) -> Criterion:
    """``"uncertainty-d"`` -> Criterion("uncertainty", "d"); a Criterion passes through.

    Also accepts ``"o1"/"o2"/"o3"`` for d/cond/e and ``"inverse_condition"``-style aliases.
    Raises InputError on anything else.
    """
    if isinstance(text, Criterion):
        return text
    if not isinstance(text, str) or "-" not in text:
        raise InputError(f"criterion must look like 'uncertainty-d', got {text!r}")
    family, _, name = text.strip().lower().partition("-")
    aliases = {"o1": "d", "o2": "cond", "o3": "e", "det": "d", "trace": "a",
               "inverse_condition": "cond", "inverse-condition": "cond"}
    return Criterion(family, aliases.get(name, name))


# ----------------------------------------------------------------------------------------------
# Identification and uncertainty matrices (paper eqs. 10, 13-15)
# ----------------------------------------------------------------------------------------------

def identification_matrix(azimuths) -> np.ndarray:
    """J_x (K, 2), rows ``[sin m_k, -cos m_k]`` (eq. 14)."""
    return identification_row(_finite_array(azimuths, "azimuths", ndim=1))


def step_covariances(positions, motion: MotionNoise) -> np.ndarray:
    """Per-position step covariances Q_k (K, 2, 2), world frame, m^2.

    Q_1 = 0 (u_1 exact); Q_k = motion.step_covariance of the step u_{k-1} -> u_k (its heading
    and length read from the believed positions).
    """
    u = _finite_array(positions, "positions", shape_tail=(2,), ndim=2)
    kernel = _compiled()
    if kernel is not None and u.shape[0] > 1:
        # the same terms in one pass of the compiled kernel (its cosines and sines numpy's)
        d = np.diff(u, axis=0)
        a = np.arctan2(d[:, 1], d[:, 0])
        q = np.empty((u.shape[0], 2, 2))
        kernel.steps(np.cos(a), np.sin(a), np.hypot(d[:, 0], d[:, 1]), float(motion.along_rel_std),
                     float(motion.cross_rel_std), q)
        return q
    q = np.zeros((u.shape[0], 2, 2))
    if u.shape[0] > 1:
        d = np.diff(u, axis=0)
        q[1:] = motion.step_covariance(np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1]))
    return q


def position_covariance(step_covs) -> np.ndarray:
    """Sigma_u (2K, 2K) of dead-reckoned positions: cov(u_j, u_k) = sum_{i <= min(j,k)} Q_i."""
    q = np.asarray(step_covs, dtype=float)
    cum = np.cumsum(q, axis=0)                                # S_k
    k = q.shape[0]
    idx = np.minimum.outer(np.arange(k), np.arange(k))       # min(j, k)
    blocks = cum[idx]                                         # (K, K, 2, 2)
    return blocks.transpose(0, 2, 1, 3).reshape(2 * k, 2 * k)


def _psd_sqrt(q: np.ndarray) -> np.ndarray:
    """Symmetric square root of PSD 2x2 blocks (..., 2, 2)."""
    lam, vec = np.linalg.eigh(q)
    return (vec * np.sqrt(np.clip(lam, 0.0, None))[..., None, :]) @ np.swapaxes(vec, -1, -2)


def position_covariance_factor(step_covs) -> np.ndarray:
    """L_u (2K, 2K) with L_u L_u^T = Sigma_u.

    Built as block-lower-triangular ones times blkdiag(sqrt(Q_i)) (u_k = u_1 + sum_{i<=k} d_i).
    A Cholesky factor does not exist in general since u_1 is exact (Sigma_u is singular).
    """
    q = np.asarray(step_covs, dtype=float)
    k = q.shape[0]
    roots = _psd_sqrt(q)                                      # (K, 2, 2)
    lower = np.tril(np.ones((k, k)))                          # u_k = sum_{i<=k} d_i
    blocks = lower[:, :, None, None] * roots[None, :, :, :]   # (K, K, 2, 2): block (k, i) = sqrt(Q_i)
    return blocks.transpose(0, 2, 1, 3).reshape(2 * k, 2 * k)


def _ranges(source, positions, azimuths) -> np.ndarray:
    """J_m entries rho_k = [cos m_k, sin m_k] . (x - u_k) (eq. 13), m."""
    d = np.asarray(source, dtype=float) - positions
    return np.cos(azimuths) * d[:, 0] + np.sin(azimuths) * d[:, 1]


def uncertainty_matrix(source, positions, azimuths, motion: MotionNoise, bearing_std: float,
                       model_sigma: float = 0.0, step_covs=None) -> np.ndarray:
    """U (2, 4K) of eqs. (10)/(15), built explicitly (reference implementation).

    ``U = -J_x^+ [J_u L_u, J_m sigma_m, -sigma_f I]`` at the estimate ``source`` (2,), with
    J_u = blkdiag(-[sin m_k, -cos m_k]) (K, 2K), J_m = diag(rho_k) (K, K), L_u L_u^T = Sigma_u.
    ``delta x = U . xi`` with xi standard white noise (2K + K + K), so U U^T = Cov(x_hat).
    ``step_covs`` (K, 2, 2) overrides the Q_k derived from ``positions`` and ``motion``.
    """
    u, m = _bearing_set(positions, azimuths)
    s = np.asarray(source, dtype=float)
    k = m.shape[0]
    jx = identification_row(m)
    ju = np.zeros((k, 2 * k))
    rows = np.arange(k)
    ju[rows, 2 * rows] = -jx[:, 0]
    ju[rows, 2 * rows + 1] = -jx[:, 1]
    q = step_covariances(u, motion) if step_covs is None else np.asarray(step_covs, dtype=float)
    n = np.hstack([ju @ position_covariance_factor(q), np.diag(_ranges(s, u, m)) * bearing_std,
                   -model_sigma * np.eye(k)])
    return -np.linalg.pinv(jx) @ n


def uncertainty_covariance(source, positions, azimuths, motion: MotionNoise, bearing_std: float,
                           model_sigma: float = 0.0, step_covs=None, vehicles=None) -> np.ndarray:
    """U U^T in closed form, O(K): ``Cov = A^-1 B A^-1`` (2, 2), m^2.

    A = J_x^T J_x; B = J_x^T W J_x with W = J_u Sigma_u J_u^T + sigma_m^2 diag(rho^2) + sigma_f^2 I,
    W_jk = j_j^T S_min(j,k) j_k (S_k = sum_{i<=k} Q_i). B is accumulated without forming W:
    B = sum_k [ (T_{k-1} j_k) j_k^T + j_k (T_{k-1} j_k)^T + W_kk j_k j_k^T ] with
    T_k = sum_{i<=k} j_i j_i^T S_i -- the same recursion the planner uses for one new row.

    ``vehicles`` (K,): the vehicle of each bearing, for a fleet. Each vehicle's positions are
    its own random walk from its own start, independent of the others', so W is block
    diagonal by vehicle and B is the sum of each vehicle's B over its own bearings (in
    order); the steps are then read per vehicle (not with ``step_covs``). None: one vehicle.
    """
    u, m = _bearing_set(positions, azimuths)
    if vehicles is not None:
        if step_covs is not None:
            raise InputError("step_covs and vehicles exclude each other: the steps are read per vehicle")
        ids = walk_labels(vehicles, m.shape[0])
        if np.unique(ids).size > 1:
            parts = walk_uncertainty_parts(source, u, m, motion, bearing_std, model_sigma, ids)
            a_inv = np.linalg.inv(parts.normal)
            return a_inv @ parts.b @ a_inv
    q = step_covariances(u, motion) if step_covs is None else np.asarray(step_covs, dtype=float)
    parts = uncertainty_parts(source, u, m, q, bearing_std, model_sigma)
    a_inv = np.linalg.inv(parts.normal)
    return a_inv @ parts.b @ a_inv


@dataclass(frozen=True)
class UncertaintyParts:
    """Sufficient statistics of U U^T after K bearings (all 2x2, world frame).

    normal = J_x^T J_x; b = J_x^T W J_x; t = sum_i j_i j_i^T S_i (not symmetric);
    s_last = S_K, the covariance of the last dead-reckoned position.
    """

    normal: np.ndarray
    b: np.ndarray
    t: np.ndarray
    s_last: np.ndarray


def uncertainty_parts(source, positions, azimuths, step_covs, bearing_std: float,
                      model_sigma: float = 0.0) -> UncertaintyParts:
    """O(K) vectorised statistics behind :func:`uncertainty_covariance` and the planner."""
    u = np.asarray(positions, dtype=float)
    m = np.asarray(azimuths, dtype=float)
    j = identification_row(m)                                   # (K, 2)
    sums = _compiled_uncertainty_sums(j, step_covs, source, u, bearing_std, model_sigma)
    if sums is not None:
        return UncertaintyParts(normal=j.T @ j, b=sums[0:2], t=sums[2:4], s_last=sums[4:6])
    cum = np.cumsum(np.asarray(step_covs, dtype=float), axis=0)  # S_k (K, 2, 2)
    sj = np.einsum("kab,kb->ka", cum, j)                        # S_k j_k
    # T_k (prefix sums of j_i (S_i j_i)^T ... ) -- we need T_{k-1} j_k for k = 1..K
    outer = j[:, :, None] * sj[:, None, :]                      # j_i (S_i j_i)^T = j_i j_i^T S_i
    t_cum = np.cumsum(outer, axis=0)
    t_prev = np.concatenate([np.zeros((1, 2, 2)), t_cum[:-1]], axis=0)
    tj = np.einsum("kab,kb->ka", t_prev, j)                     # T_{k-1} j_k = sum_{i<k} j_i W_ik
    rho = _ranges(source, u, m)
    w_kk = np.sum(j * sj, axis=1) + (rho * bearing_std) ** 2 + model_sigma ** 2
    cross = tj[:, :, None] * j[:, None, :]                      # (T j) j^T
    b = np.sum(cross + np.swapaxes(cross, 1, 2) + w_kk[:, None, None] * (j[:, :, None] * j[:, None, :]), axis=0)
    return UncertaintyParts(normal=j.T @ j, b=b, t=t_cum[-1], s_last=cum[-1])


def walk_labels(walks, k: int) -> np.ndarray:
    """``walks`` as the (k,) integer array naming each bearing's vehicle (its random walk),
    or InputError."""
    ids = np.asarray(walks)
    if ids.shape != (k,):
        raise InputError(f"vehicles ({ids.shape[0] if ids.ndim else 0}) and azimuths ({k}) differ in length")
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        raise InputError(f"vehicles must be integers, got {ids.dtype}")
    return ids


def walk_uncertainty_parts(source, positions, azimuths, motion: MotionNoise, bearing_std: float,
                           model_sigma: float, walks, own: int | None = None) -> UncertaintyParts:
    """:func:`uncertainty_parts` of a fleet's bearings: ``walks`` (K,) names the vehicle of
    each. Each vehicle's positions are its own random walk from its own start, independent of
    the others', so W is block diagonal by vehicle: ``normal`` and ``b`` are the sums of each
    vehicle's parts over its own bearings (in order, its steps read from its own positions),
    and ``t`` and ``s_last`` are vehicle ``own``'s (the one whose next bearing the planner
    adds; zeros when it has none, or ``own`` is None). One vehicle: its parts, bit for bit."""
    u = np.asarray(positions, dtype=float)
    m = np.asarray(azimuths, dtype=float)
    ids = walk_labels(walks, m.shape[0])
    normal = b = None
    t, s_last = np.zeros((2, 2)), np.zeros((2, 2))
    for v in np.unique(ids):
        rows = ids == v
        parts = uncertainty_parts(source, u[rows], m[rows], step_covariances(u[rows], motion), bearing_std,
                                  model_sigma)
        normal = parts.normal if normal is None else normal + parts.normal
        b = parts.b if b is None else b + parts.b
        if own is not None and v == own:
            t, s_last = parts.t, parts.s_last
    if normal is None:
        normal, b = np.zeros((2, 2)), np.zeros((2, 2))
    return UncertaintyParts(normal=normal, b=b, t=t, s_last=s_last)


def _compiled():
    """The planner's compiled kernel (graphs/_plankernel.c), or None: its numpy paths run."""
    from robustloc.graphs import planner      # the kernel's one home (planner imports this module)

    return planner._kernel


def _compiled_uncertainty_sums(j, step_covs, source, u, bearing_std, model_sigma) -> np.ndarray | None:
    """b, t and s_last of :func:`uncertainty_parts` stacked (6, 2), from the compiled kernel
    (graphs/_plankernel.c ``uncertainty``: the numpy expressions below, operation for
    operation); None when the numpy path runs (no kernel, K = 0, other shapes, an array
    ``bearing_std``)."""
    kernel = _compiled()
    if kernel is None or j.ndim != 2 or j.shape[0] == 0 or np.ndim(bearing_std) or np.ndim(model_sigma):
        return None
    q = np.ascontiguousarray(step_covs, dtype=float)
    u = np.ascontiguousarray(u, dtype=float)
    s = np.ascontiguousarray(source, dtype=float)
    if q.shape != (len(j), 2, 2) or u.shape != j.shape or s.shape != (2,):
        return None
    out = np.empty((6, 2))
    kernel.uncertainty(j, q, s, u, float(bearing_std), float(model_sigma ** 2), out)
    return out


# ----------------------------------------------------------------------------------------------
# 2x2 closed forms on arrays of (a, b, c) = [[a, b], [b, c]] (the planner's fast paths)
# ----------------------------------------------------------------------------------------------

def eig2x2(a, b, c):
    """(lambda_max, lambda_min, det, trace) of symmetric 2x2 arrays."""
    tr = a + c
    det = a * c - b * b
    half = 0.5 * (a - c)
    lam_max = 0.5 * tr + np.sqrt(half * half + b * b)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_min = np.where(lam_max > 0, det / lam_max, 0.0)
    return lam_max, lam_min, det, tr


def root_det2x2(a, b, c, det=None):
    """The "d" criterion of [[a, b], [b, c]]: det^(1/4) (clipped at 0)."""
    return np.sqrt(np.sqrt(np.maximum(a * c - b * b if det is None else det, 0.0)))


def check_criterion_names(names) -> tuple[str, ...]:
    names = tuple(names)
    if not names or any(n not in NAMES for n in names):
        raise InputError(f"criterion names must be some of {NAMES}, got {names!r}")
    return names


def information_criteria_2x2(a, b, c, names=NAMES) -> dict[str, np.ndarray]:
    """Criteria ``names`` of J with J^T J = [[a, b], [b, c]] (identification sense).
    "d" alone needs only the determinant (the planner asks for one criterion)."""
    if names == ("d",):
        return {"d": root_det2x2(a, b, c)}
    lam_max, lam_min, det, tr = eig2x2(a, b, c)
    lam_min = np.maximum(lam_min, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = {"d": root_det2x2(a, b, c, det), "cond": np.sqrt(lam_min / lam_max),
               "e": np.sqrt(lam_min), "a": np.where(det > 0, tr / det, np.inf)}
    return {n: out[n] for n in names}


def covariance_criteria_2x2(a, b, c, names=NAMES) -> dict[str, np.ndarray]:
    """Criteria ``names`` of a covariance [[a, b], [b, c]] (uncertainty / posterior sense).
    "d" and "a" alone need no eigenvalues."""
    if names == ("d",):
        return {"d": root_det2x2(a, b, c)}
    if names == ("a",):
        return {"a": a + c}
    lam_max, lam_min, det, tr = eig2x2(a, b, c)
    lam_min = np.maximum(lam_min, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = {"d": root_det2x2(a, b, c, det),
               "cond": np.where(lam_max > 0, np.sqrt(lam_min / lam_max), 0.0),
               "e": np.sqrt(lam_max), "a": tr}
    return {n: out[n] for n in names}
