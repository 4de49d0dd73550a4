"""The archive of bearings whose poses left the fixed-lag window (DESIGN §3, §4).

Dead-reckoned positions are a random walk: ``u_k = u_0 + sum_{i<=k} d_i + w_k`` with
``cov(w_j, w_k) = S_min(j,k)``, ``S_k = Sigma_start + sum_{i<=k} Q_i``. A bearing's pose
error is therefore shared with every later pose, the window's included; folding each
archived bearing in with its own marginal pose variance (``sigma^2 + g^T S_k g``) as if
the errors were independent divides that common error by the number of bearings and
makes the source covariance overconfident when odometry dominates.

Here the archive of a vehicle is conditioned on its *anchor*, the oldest pose still in
the window (whose marginal the smoother holds exactly: odometry is linear in the
world-frame translation). Given the anchor ``u_A``, an older position is Gaussian with

    E[u_k | u_A] = DR_k + C_k (u_A - DR_A),   C_k = S_k S_A^-1            (k <= A)
    cov[u_k | u_A] = B_k = S_k - S_k S_A^-1 S_k                          (the bridge)

(``C_k = I``, ``B_k = S_k - S_A`` for a bearing archived on a pose after the anchor).
So every archived bearing is one row of a factor on (source, anchor): residual
``wrap(atan2(s - E[u_k | u_A]) - m_k) / sigma_k`` with
``sigma_k^2 = sigma^2 + g_k^T B_k g_k``. The common random walk up to the anchor enters
exactly, through the anchor variable; only the bridge part is treated per bearing.
The rows are stacked, whitened and reduced to the square root of their normal
equations, one Gaussian factor with 2 source + 3 pose columns. A *full build*
(:class:`_Frame`, O(K)) linearises every row at the current estimate; it happens when the
source leaves its linearisation point, the anchor's estimate leaves its own, or the rows
have grown by half since the last one. Between full builds the information is carried
along the walk (:class:`_Chain`, O(1) a step): when the anchor moves on, the old anchor is
integrated out through the walk's backward conditional, and the rows of each pose that
leaves the window fold in exactly on it, at its window estimate.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from robustloc.graphs.factors import floored_odometry_covariance, robust_weight
from robustloc.graphs.models import wrap_angle

try:      # numpy's LAPACK gufuncs, behind np.linalg's inv, eigh, cholesky and solve
    from numpy.linalg import _umath_linalg
except ImportError:     # pragma: no cover (a numpy without the module: its public functions)
    _umath_linalg = None

#: fewest and most interior keyframes the archive's random-walk bridge is cut at; the
#: correlation left out is that within one segment (:func:`keyframes`)
KEYFRAMES = 7
MAX_KEYFRAMES = 40
#: the bound on a segment's left-out correlation: its walk variance across the line of
#: sight (rad^2) times its bearings' information (rad^-2), over 4
SEGMENT_COUPLING = 0.05

#: growth of the append-only arrays when full (amortised O(1) appends; at most a quarter
#: of the memory is slack, not the half to all of it that doubling leaves)
GROWTH = 0.25


def _singular(err, flag):
    raise np.linalg.LinAlgError("Singular matrix")


def _not_positive_definite(err, flag):
    raise np.linalg.LinAlgError("Matrix is not positive definite")


def _no_convergence(err, flag):
    raise np.linalg.LinAlgError("Eigenvalues did not converge")


# np.linalg.inv, eigh, cholesky and solve of float64 matrices, for the small ones of every
# step (2 x 2 to 4 x 4): the same LAPACK gufuncs under the same error state, bit for bit,
# without the public wrappers' type checks and conversions, which cost several times the
# factorisation itself at these sizes (most of it cold-cache time between GTSAM's work)
def _inv(a: np.ndarray) -> np.ndarray:
    if _umath_linalg is None:
        return np.linalg.inv(a)
    with np.errstate(call=_singular, invalid="call", over="ignore", divide="ignore", under="ignore"):
        return _umath_linalg.inv(a, signature="d->d")


def _eigh(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if _umath_linalg is None:
        return np.linalg.eigh(a)
    with np.errstate(call=_no_convergence, invalid="call", over="ignore", divide="ignore", under="ignore"):
        return _umath_linalg.eigh_lo(a, signature="d->dd")


def _cholesky(a: np.ndarray) -> np.ndarray:
    if _umath_linalg is None:
        return np.linalg.cholesky(a)
    with np.errstate(call=_not_positive_definite, invalid="call", over="ignore", divide="ignore", under="ignore"):
        return _umath_linalg.cholesky_lo(a, signature="d->d")


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if _umath_linalg is None:
        return np.linalg.solve(a, b)
    with np.errstate(call=_singular, invalid="call", over="ignore", divide="ignore", under="ignore"):
        return (_umath_linalg.solve1 if b.ndim == 1 else _umath_linalg.solve)(a, b, signature="dd->d")


#: rows a :class:`Rows` with a store keeps in memory: between HOT_ROWS and 2 HOT_ROWS of
#: the newest (every read and write of a step is among the last few updates' rows); older
#: ones go to the store, HOT_ROWS at a time
HOT_ROWS = 4096


class Rows:
    """A growable (n, width) float array: ``append`` amortised O(1), rows by index.

    With ``store`` (a callable, called at the first spill, returning an object with
    ``write(offset, data)`` and ``read(offset, size) -> bytes`` at byte offsets: the
    service's is a file, :class:`robustloc.service.history.SpillFile`), the rows older
    than the newest HOT_ROWS to 2 HOT_ROWS leave memory for the store, so a mission's
    history costs bounded memory: indexing the hot tail is a view as without a
    store; a cold row, a slice or :attr:`array` reaching into the store is read back (a
    copy). Without a store every row stays in memory and :attr:`array` is a view."""

    def __init__(self, first: np.ndarray, store=None) -> None:
        first = np.asarray(first, dtype=float)
        self._a = np.empty((16,) + first.shape)
        self._a[0] = first
        self._n = 1
        self._cold = 0                   # rows in the store: rows [0, _cold); _a holds [_cold, _n)
        self._make_store = store
        self._store = None

    @classmethod
    def empty(cls, width: int, store=None) -> "Rows":
        """No rows yet, of ``width`` columns."""
        rows = cls(np.zeros(width), store)
        rows._n = 0
        return rows

    def append(self, row) -> None:
        hot = self._n - self._cold
        if hot == len(self._a):
            if self._make_store is not None and hot >= 2 * HOT_ROWS:
                self._spill()
            else:
                size = len(self._a) + max(16, int(GROWTH * len(self._a)))
                if self._make_store is not None:
                    size = min(size, 2 * HOT_ROWS)
                grown = np.empty((size,) + self._a.shape[1:])
                grown[:hot] = self._a[:hot]
                self._a = grown
        self._a[self._n - self._cold] = row
        self._n += 1

    def _spill(self) -> None:
        """The oldest HOT_ROWS rows in memory to the store."""
        if self._store is None:
            self._store = self._make_store()
        self._store.write(self._cold * self._row_bytes, self._a[:HOT_ROWS].tobytes())
        self._a[:len(self._a) - HOT_ROWS] = self._a[HOT_ROWS:]
        self._cold += HOT_ROWS

    @property
    def _row_bytes(self) -> int:
        return self._a[0].nbytes

    def _span(self, lo: int, hi: int) -> np.ndarray:
        """Rows [lo, hi) (0 <= lo <= hi <= n): a view when all are in memory, else a copy."""
        c = self._cold
        if lo >= c:
            return self._a[lo - c:hi - c]
        out = np.empty((hi - lo,) + self._a.shape[1:])
        mid = min(hi, c)
        rb = self._row_bytes
        out[:mid - lo] = np.frombuffer(self._store.read(lo * rb, (mid - lo) * rb), dtype=float).reshape(
            (mid - lo,) + self._a.shape[1:])
        if hi > c:
            out[mid - lo:] = self._a[:hi - c]
        return out

    def _index(self, k):
        """``k`` (an int, a slice or an index array over rows) as (lo, hi) of a span and the
        rows to take within it (None: all)."""
        n = self._n
        if isinstance(k, slice):
            lo, hi, step = k.indices(n)
            if step == 1:
                return lo, max(lo, hi), None
            idx = np.arange(lo, hi, step)
        else:
            idx = np.asarray(k)
            if idx.dtype == bool:
                idx = np.flatnonzero(idx)
            idx = np.where(idx < 0, idx + n, idx).astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"row index out of range for {n} rows")
        if not idx.size:
            return 0, 0, idx
        return int(idx.min()), int(idx.max()) + 1, idx

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, k):
        if not self._cold:                 # every row in memory: numpy's own indexing
            return self._a[:self._n][k]
        if isinstance(k, tuple):
            rows = self[k[0]]
            return rows[k[1:]] if np.ndim(k[0]) == 0 and not isinstance(k[0], slice) else rows[(slice(None),) + k[1:]]
        if isinstance(k, (int, np.integer)):
            i = int(k) + self._n if k < 0 else int(k)
            if not 0 <= i < self._n:
                raise IndexError(f"row {k} out of range for {self._n} rows")
            return self._a[i - self._cold] if i >= self._cold else self._span(i, i + 1)[0]
        lo, hi, idx = self._index(k)
        if idx is None:
            return self._span(lo, hi)
        if lo >= self._cold:
            return self._a[idx - self._cold]
        if len(idx) <= 256:        # a few cold rows (keyframes): one read each
            out = np.empty((len(idx),) + self._a.shape[1:])
            for j, i in enumerate(idx):
                out[j] = self[int(i)]
            return out
        return self._span(lo, hi)[idx - lo]

    def __setitem__(self, k, value) -> None:
        if self._cold == 0:
            self._a[:self._n][k] = value
            return
        key, cols = (k[0], k[1:]) if isinstance(k, tuple) else (k, ())
        idx = np.atleast_1d(np.arange(self._n)[key])
        rows = np.array(self[idx], dtype=float)
        rows[(slice(None),) + cols] = value
        hot = idx >= self._cold
        self._a[idx[hot] - self._cold] = rows[hot]           # the hot tail in one assignment
        for i, row in zip(idx[~hot], rows[~hot]):
            self._store.write(int(i) * self._row_bytes, row.tobytes())

    @property
    def array(self) -> np.ndarray:
        """Every row: a view without a store or before the first spill, else a copy."""
        return self._span(0, self._n)


def floored_step_covariance(motion, d) -> np.ndarray:
    """World-frame (2, 2) covariance of one commanded displacement ``d``, with the same
    floor as the odometry factor's (so the walk matches the graph)."""
    return floored_odometry_covariance(motion, d, 1.0)[:2, :2].copy()   # its heading block unused


def keyframes(walk: "RandomWalk", anchor: int, source, rows: np.ndarray | None) -> np.ndarray:
    """Interior keyframes (sorted pose indices in (0, anchor)) of the archive's bridge.

    A segment's rows share the part of their position errors that the keyframes do not
    carry, which the archive treats as independent between poses: the information it
    overstates is about ``G W / 4``, with ``G`` the walk's variance across the line of
    sight accumulated over the segment (rad^2, ``g^T Q g`` per step) and ``W`` the
    segment's bearing information (``sum 1 / sigma^2``). With ``Psi = G / a + a W``
    (cumulative, ``a = sqrt(G_total / W_total)``), ``sqrt(G W) <= dPsi / 2`` on any
    segment, so cuts at equal quantiles of ``Psi`` bound every segment's ``G W / 4`` by
    ``SEGMENT_COUPLING`` with ``sqrt(G_total W_total / (4 SEGMENT_COUPLING))`` segments,
    between ``KEYFRAMES`` and ``MAX_KEYFRAMES`` interior cuts."""
    if anchor < 2:
        return np.zeros(0, dtype=int)
    dr = walk.dr[:anchor + 1]
    dcum = np.diff(walk.cum[:anchor + 1], axis=0)            # Q of each step (rows of 4)
    d = np.asarray(source, dtype=float) - dr[1:]
    rho2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
    gq = (dcum[:, 0] * d[:, 1] ** 2 - 2.0 * dcum[:, 1] * d[:, 0] * d[:, 1] + dcum[:, 3] * d[:, 0] ** 2) / rho2**2
    g_cum = np.concatenate(([0.0], np.cumsum(np.maximum(gq, 0.0))))
    w_pose = np.zeros(anchor + 1)
    if rows is not None and len(rows):
        p = rows[:, 0].astype(np.int64)
        keep = p <= anchor
        np.add.at(w_pose, p[keep], 1.0 / rows[keep, 2] ** 2)
    w_cum = np.cumsum(w_pose)
    g_tot, w_tot = g_cum[-1], w_cum[-1]
    if g_tot > 0.0 and w_tot > 0.0:
        a = math.sqrt(g_tot / w_tot)
        psi = g_cum / a + a * w_cum
        n = int(np.clip(math.ceil(math.sqrt(g_tot * w_tot / (4.0 * SEGMENT_COUPLING))) - 1, KEYFRAMES,
                        MAX_KEYFRAMES))
    else:
        psi, n = g_cum + w_cum, KEYFRAMES
    if not psi[-1] > psi[0]:
        psi = np.arange(anchor + 1, dtype=float)
    targets = psi[0] + (psi[-1] - psi[0]) * np.arange(1, n + 1) / (n + 1)
    return np.clip(np.searchsorted(psi, targets), 1, max(anchor - 1, 1))


class RandomWalk:
    """Dead reckoning ``DR_k`` and random-walk covariance ``S_k`` of one vehicle's
    positions (world frame), one row per pose, appended per odometry step (O(1))."""

    def __init__(self, start_xy, start_position_std: float, store=None) -> None:
        self.dr = Rows(np.asarray(start_xy, dtype=float), store)
        self.cum = Rows((np.eye(2) * start_position_std**2).reshape(4), store)

    def add_step(self, d, q) -> None:
        """One step: displacement ``d`` (2,) and its covariance ``q`` (2, 2), world frame."""
        x, y = self.dr[-1].tolist()
        dx, dy = np.asarray(d, dtype=float).tolist()
        self.dr.append((x + dx, y + dy))
        s00, s01, s10, s11 = self.cum[-1].tolist()
        (q00, q01), (q10, q11) = np.asarray(q, dtype=float).tolist()
        self.cum.append((s00 + q00, s01 + q01, s10 + q10, s11 + q11))

    def covariance(self, index: int) -> np.ndarray:
        return self.cum[index].reshape(2, 2).copy()


#: the archive factor is relinearised when the source or the anchor's position has moved
#: from its linearisation point by more than this Mahalanobis distance under the source's
#: covariance (or the anchor's heading by more than RELINEARIZE_HEADING rad); below it the
#: linear factor's error is second order in that shift over the range (the relative error
#: of the bearing Jacobians is about sigma_bearing / (2 sqrt K) at K bearings)
RELINEARIZE_MAHALANOBIS = 0.5
RELINEARIZE_HEADING = 1e-2
#: ... and when that shift exceeds this fraction of the least range from the linearisation
#: point to an archived row's position: near the source (a robot that closed in within a few
#: of the source's standard deviations) the Jacobian of a bearing changes by about
#: shift / range, far more than the Mahalanobis rule above assumes
RELINEARIZE_RANGE = 0.05
#: a new frame starts its bridge at the last frame's estimate unless that estimate is
#: implausible under the bridge's prior (|eta|^2 above this many times its dimension,
#: e.g. after a re-solve moved the source far): then at the conditional mean, zero
BRIDGE_PLAUSIBLE = 9.0
#: the start pose is a free keyframe of the bridge (its spread given the anchor kept) when
#: its prior covariance's trace is above this fraction of the anchor's walk covariance;
#: below it, a fixed one (the spread it leaves out is below that fraction: the default start
#: std of 1e-6 m against the paper's odometry)
START_KEYFRAME = 1e-3


def _pose_sums(a: np.ndarray, wi: np.ndarray, r: np.ndarray, inv: np.ndarray, n: int) -> np.ndarray:
    """Per pose (``inv``: each row's pose among ``n``), the sums that :func:`_pose_information`
    reads: ``W`` and ``T = sum w_i r_i`` of its world-frame rows and of its body-frame
    rows, and the heading variance the body-frame ones share (rows of 5)."""
    hv = a[:, 8]
    body = hv > 0.0
    out = np.zeros((n, 5))
    out[:, 0] = np.bincount(inv, np.where(body, 0.0, wi), n)
    out[:, 1] = np.bincount(inv, np.where(body, 0.0, wi * r), n)
    out[:, 2] = np.bincount(inv, np.where(body, wi, 0.0), n)
    out[:, 3] = np.bincount(inv, np.where(body, wi * r, 0.0), n)
    np.maximum.at(out[:, 4], inv, hv)
    return out


def _pose_information(sums: np.ndarray, c) -> tuple[np.ndarray, np.ndarray]:
    """The information along a pose's Jacobian and its weighted residual, from its
    :func:`_pose_sums` and the variance ``c`` its rows share through its position.

    Body-frame rows also share their heading's error ``v``: as a group they are one
    measurement of precision ``W_b / (1 + v W_b)`` and residual sum ``T_b / (1 + v W_b)``
    (Sherman-Morrison); beside the world-frame group (``W_a``, ``T_a``), the pose has
    ``P = W_a + W_b / (1 + v W_b)``, and the shared ``c`` makes it ``P / (1 + c P)``.
    Exact for the Gaussian model, for any mix of the two frames on one pose."""
    sums = np.asarray(sums, dtype=float)
    wa, ta, wb, tb, v = (sums[..., i] for i in range(5))
    q = 1.0 / (1.0 + v * wb)
    p = wa + wb * q
    t = ta + tb * q
    d = 1.0 + c * p
    return p / d, t / d


def _one_pose_sums(a: np.ndarray, wi: np.ndarray, r: np.ndarray) -> list[float]:
    """:func:`_pose_sums` of rows ``a`` all on one pose, as five Python floats: the same
    sums in the same order (``np.bincount`` adds row after row from 0.0; a body-frame
    row's 0.0 in the other group's sums changes none of them, which are never -0.0)."""
    if len(a) > 32:
        return _pose_sums(a, wi, r, np.zeros(len(a), dtype=np.int64), 1)[0].tolist()
    wa = ta = wb = tb = v = 0.0
    for h, w, ri in zip(a[:, 8].tolist(), wi.tolist(), r.tolist()):
        if h > 0.0:
            wb += w
            tb += w * ri
        else:
            wa += w
            ta += w * ri
        if h > v:
            v = h
    return [wa, ta, wb, tb, v]


def _one_pose_information(sums: list[float]) -> tuple[float, float]:
    """:func:`_pose_information` of one pose's sums on Python floats, with ``c = 0``."""
    wa, ta, wb, tb, v = sums
    q = 1.0 / (1.0 + v * wb)
    p = wa + wb * q
    t = ta + tb * q
    d = 1.0 + 0.0 * p
    return p / d, t / d


class _Frame:
    """What one build of the archive factor fixes: the anchor, the linearisation point, the
    keyframes of the bridge, and the normal equations of the rows so far (before the
    bridge's elimination), so that rows archived later under the same frame are added in
    O(new rows)."""

    def __init__(self, walk: RandomWalk, anchor: int, anchor_pose, source, loss: str, k: float,
                 rows: np.ndarray | None = None, deviations=None) -> None:
        self.anchor, self.loss, self.k = anchor, loss, k
        self.src = np.asarray(source, dtype=float).copy()
        self.ua = np.asarray(anchor_pose, dtype=float).copy()
        self.s_a = walk.covariance(anchor)
        self.s_a_inv = np.linalg.inv(self.s_a)
        self.shift = self.ua[:2] - walk.dr[anchor]
        self.v = self.s_a_inv @ self.shift
        inner = keyframes(walk, anchor, self.src, rows)
        inner = inner[np.concatenate(([True], np.diff(inner) > 0)) & (inner > 0) & (inner < anchor)]
        if 0 < anchor and np.trace(walk.covariance(0)) > START_KEYFRAME * np.trace(self.s_a):
            # an uncertain start is a keyframe of the bridge like the others, after a fixed
            # point of no variance at the start's mean (index -1: S = 0, deviation 0)
            self.inner = np.concatenate(([0], inner))
            self.kf = np.concatenate(([-1], self.inner, [anchor]))
            self.cum_kf = np.concatenate((np.zeros((1, 4)), walk.cum[self.kf[1:]]))
        else:
            # a start known to within START_KEYFRAME of the anchor's spread: a fixed keyframe
            self.inner = inner
            self.kf = np.concatenate(([0], self.inner, [anchor]))
            self.cum_kf = walk.cum[self.kf]        # S at the keyframes (rows of 4; a copy)
        self.nk = len(self.inner)
        self.ncol = 4 + 2 * self.nk
        self.h = np.zeros((self.ncol, self.ncol))
        self.b = np.zeros(self.ncol)
        self.n = 0                                  # rows folded into h, b
        self._root: np.ndarray | None = None
        # the bridge's linearisation point: zeta0 (keyframe deviations given the anchor,
        # padded with the start's and the anchor's zeros) and its whitened eta0; from
        # ``deviations`` (pose indices -> estimated u - DR), the last frame's estimate
        self.zpad = np.zeros((self.nk + 2, 2))
        self.eta0 = np.zeros(2 * self.nk)
        if deviations is not None and self.nk:
            zeta0 = deviations(self.inner) - (self.cum_kf[1:-1].reshape(-1, 2, 2) @ self.v)
            root = self._bridge_root()[4:, 4:]
            try:
                eta0 = np.linalg.solve(root, zeta0.reshape(-1))
            except np.linalg.LinAlgError:
                eta0 = np.linalg.lstsq(root, zeta0.reshape(-1), rcond=None)[0]
            if np.all(np.isfinite(eta0)) and float(eta0 @ eta0) <= BRIDGE_PLAUSIBLE * len(eta0):
                self.eta0 = eta0
                self.zpad[1:-1] = (self._root[4:, 4:] @ eta0).reshape(-1, 2)
        #: per pose index: the :func:`_pose_sums` of its rows folded so far
        self.sums = np.zeros((0, 5))
        #: least range (m) from the linearisation point to a folded row's position
        self.rho_min = math.inf

    def terms(self, a: np.ndarray, jacobian: bool = True):
        """Rows ``a`` (archive rows) at this frame: (jac (ncol, m) or None, residuals
        r (m,) rad, positions (m, 2), shared variances c (m,) rad^2). ``jac`` is the
        derivative of ``r`` (not whitened); ``c`` is the variance a row shares with every
        other row on its pose (its position's residual given the anchor and keyframes,
        ``g^T B g``, plus the heading's for a body-frame bearing); the row's own is
        ``sigma^2``."""
        p = a[:, 0].astype(int)
        z = a[:, 1]
        s00, s01, s11 = a[:, 5], a[:, 6], a[:, 7]
        before = p <= self.anchor
        shift, v, s_a = self.shift, self.v, self.s_a
        kf, nk, ckf = self.kf, self.nk, self.cum_kf
        seg = np.clip(np.searchsorted(kf, p, side="left"), 1, len(kf) - 1)   # row in (kf[n-1], kf[n]]
        lo, hi = ckf[seg - 1], ckf[seg]
        l00, l01, l11 = lo[:, 0], lo[:, 1], lo[:, 3]
        q00, q01, q11 = s00 - l00, s01 - l01, s11 - l11                     # S_k - S_L
        d00, d01, d11 = hi[:, 0] - l00, hi[:, 1] - l01, hi[:, 3] - l11      # S_R - S_L
        det = np.maximum(d00 * d11 - d01 * d01, 1e-300)
        e00, e01, e11 = d11 / det, -d01 / det, d00 / det                      # (S_R - S_L)^-1
        # M = (S_k - S_L)(S_R - S_L)^-1: a position between keyframes L and R deviates by
        # (I - M) zeta_L + M zeta_R given them (zeta at the linearisation point zpad)
        m00, m01 = q00 * e00 + q01 * e01, q00 * e01 + q01 * e11
        m10, m11 = q01 * e00 + q11 * e01, q01 * e01 + q11 * e11
        zl, zr = self.zpad[seg - 1], self.zpad[seg]
        dzx, dzy = zr[:, 0] - zl[:, 0], zr[:, 1] - zl[:, 1]
        ux = a[:, 3] + np.where(before, s00 * v[0] + s01 * v[1] + zl[:, 0] + m00 * dzx + m01 * dzy, shift[0])
        uy = a[:, 4] + np.where(before, s01 * v[0] + s11 * v[1] + zl[:, 1] + m10 * dzx + m11 * dzy, shift[1])
        dx, dy = self.src[0] - ux, self.src[1] - uy
        rho2 = np.maximum(dx * dx + dy * dy, 1e-300)
        gx, gy = -dy / rho2, dx / rho2
        yx, yy = s00 * gx + s01 * gy, s01 * gx + s11 * gy                 # S_k g
        wx, wy = q00 * gx + q01 * gy, q01 * gx + q11 * gy                   # (S_k - S_L) g
        resid = gx * wx + gy * wy - (e00 * wx * wx + 2.0 * e01 * wx * wy + e11 * wy * wy)
        gag = s_a[0, 0] * gx * gx + 2.0 * s_a[0, 1] * gx * gy + s_a[1, 1] * gy * gy
        c = np.maximum(np.where(before, resid, gx * yx + gy * yy - gag), 0.0) + a[:, 8]
        r = wrap_angle(np.arctan2(dy, dx) - z)
        positions = np.stack([ux, uy], axis=1)
        if not jacobian:
            return None, r, positions, c
        i00, i01, i11 = self.s_a_inv[0, 0], self.s_a_inv[0, 1], self.s_a_inv[1, 1]
        jux = np.where(before, -(i00 * yx + i01 * yy), -gx)                # d e / d u_A (world)
        juy = np.where(before, -(i01 * yx + i11 * yy), -gy)
        ct, st = math.cos(self.ua[2]), math.sin(self.ua[2])
        jac = np.zeros((self.ncol, len(z)))
        jac[0], jac[1] = gx, gy
        jac[2] = jux * ct + juy * st                                       # world -> body tangent: J R
        jac[3] = -jux * st + juy * ct
        if nk:
            # the rows' dependence on the keyframes' bridge
            mgx, mgy = m00 * gx + m10 * gy, m01 * gx + m11 * gy            # M^T g
            rows = np.arange(len(z))
            left = before & (seg - 1 >= 1)                                  # zeta of kf[n-1]
            right = before & (seg <= nk)                                    # zeta of kf[n]
            cl = 4 + 2 * (seg[left] - 2)
            jac[cl, rows[left]] = -(gx - mgx)[left]
            jac[cl + 1, rows[left]] = -(gy - mgy)[left]
            cr = 4 + 2 * (seg[right] - 1)
            jac[cr, rows[right]] = -mgx[right]
            jac[cr + 1, rows[right]] = -mgy[right]
        return jac, r, positions, c

    def fold(self, a: np.ndarray) -> None:
        """Add rows ``a`` to the normal equations, pose by pose.

        The rows of one pose have one Jacobian ``J`` (same position, same source) and
        share the variance ``c``; with their own variances ``sigma_i^2 / rho_i`` (``rho``
        the robust weight at the row's marginal scale) their covariance is
        ``D + c 1 1^T``, whose information is exactly ``W / (1 + c W)`` along ``J`` with
        ``W = sum rho_i / sigma_i^2``, and whose mean is the ``rho_i / sigma_i^2``-weighted
        one (Sherman-Morrison). So a pose contributes ``J J^T W / (1 + c W)`` and
        ``J T / (1 + c W)``, ``T = sum rho_i r_i / sigma_i^2`` (its body-frame rows also
        sharing their heading's error: :func:`_pose_information`); the per-pose sums are
        kept, and a pose that gains rows later has its contribution replaced (O(new rows))."""
        jac, r, u, c = self.terms(a)
        if len(a):
            self.rho_min = min(self.rho_min, float(np.min(np.hypot(self.src[0] - u[:, 0], self.src[1] - u[:, 1]))))
        sig0 = a[:, 2]
        rho = np.ones(len(r)) if self.loss == "none" else \
            robust_weight(r / np.sqrt(sig0 * sig0 + c), self.loss, self.k)
        poses, first, inv = np.unique(a[:, 0].astype(np.int64), return_index=True, return_inverse=True)
        add = _pose_sums(a, rho / (sig0 * sig0), r, inv, len(poses))
        if len(self.sums) <= poses[-1]:
            size = int(poses[-1]) + 1 + max(16, int(GROWTH * len(self.sums)))
            self.sums = np.concatenate((self.sums, np.zeros((size - len(self.sums), 5))))
        old = self.sums[poses]
        new = old + add
        new[:, 4] = np.maximum(old[:, 4], add[:, 4])
        cp = (c - a[:, 8])[first]                   # the part shared through the position
        w_new, t_new = _pose_information(new, cp)
        w_old, t_old = _pose_information(old, cp)
        jp = jac[:, first]
        self.h += (jp * (w_new - w_old)) @ jp.T
        self.b += jp @ (t_new - t_old)
        self.sums[poses] = new
        self.n += len(a)

    def _bridge_root(self) -> np.ndarray:
        """``T`` with ``T[4:, 4:] = L``, ``L L^T`` the bridge of the keyframes given the
        anchor (``zeta = L eta``, ``eta ~ N(0, I)``; ``L`` lower triangular, Cholesky);
        computed once a frame."""
        if self._root is None:
            nk = self.nk
            sk = self.cum_kf[1:-1].reshape(-1, 2, 2)
            # cov(zeta_i, zeta_j) = S_min(i,j) - S_i S_A^-1 S_j (S grows with the index)
            low = np.minimum.outer(np.arange(nk), np.arange(nk))
            bridge = sk[low] - np.einsum("iab,jbc->ijac", sk @ self.s_a_inv, sk)
            bridge = bridge.transpose(0, 2, 1, 3).reshape(2 * nk, 2 * nk)
            bridge = 0.5 * (bridge + bridge.T)
            jitter = 1e-12 * max(float(np.max(np.diag(bridge))), 1e-300)
            try:
                root = np.linalg.cholesky(bridge + jitter * np.eye(2 * nk))
            except np.linalg.LinAlgError:
                lam, vec = np.linalg.eigh(bridge)
                root = vec * np.sqrt(np.maximum(lam, 0.0))
            self._root = np.eye(self.ncol)
            self._root[4:, 4:] = root
        return self._root

    def reduced(self) -> tuple[np.ndarray, np.ndarray]:
        """The normal equations so far with the bridge eliminated: (H (4, 4), b (4,)) on
        (source, the anchor's body-frame translation) at the linearisation point."""
        h, b, nk = self.h, self.b, self.nk
        if nk:
            t = self._bridge_root()
            h = t.T @ h @ t
            b = t.T @ b
            h[4:, 4:] += np.eye(2 * nk)            # the bridge's prior |eta|^2, at eta0
            b[4:] += self.eta0
            hx = np.linalg.solve(h[4:, 4:], np.concatenate((h[4:, :4], b[4:, None]), axis=1))
            b = b[:4] - h[:4, 4:] @ hx[:, 4]
            h = h[:4, :4] - h[:4, 4:] @ hx[:, :4]
        return h, b

    def deviations(self, walk: RandomWalk, poses: np.ndarray, source, anchor_pose) -> np.ndarray:
        """Estimated deviations ``u - DR`` (n, 2) of poses ``poses`` (indices <= the anchor)
        at the estimate (``source``, ``anchor_pose``): the anchor's, carried by ``C_k``, plus
        the bridge's conditional mean given the data (one Gauss-Newton step of the
        keyframe deviations from this frame's linearisation point), interpolated."""
        poses = np.asarray(poses, dtype=np.int64)
        delta_a = np.asarray(anchor_pose, dtype=float)[:2] - walk.dr[self.anchor]
        cum = walk.cum[poses]
        out = (cum.reshape(-1, 2, 2) @ (self.s_a_inv @ delta_a))
        nk = self.nk
        if not nk:
            return out
        t = self._bridge_root()
        h = t.T @ self.h @ t
        b = t.T @ self.b
        h[4:, 4:] += np.eye(2 * nk)
        b[4:] += self.eta0
        c, s = math.cos(self.ua[2]), math.sin(self.ua[2])
        dw = np.asarray(anchor_pose, dtype=float)[:2] - self.ua[:2]
        dx = np.concatenate((np.asarray(source, dtype=float) - self.src, [c * dw[0] + s * dw[1], -s * dw[0] + c * dw[1]]))
        try:
            deta = -np.linalg.solve(h[4:, 4:], h[4:, :4] @ dx + b[4:])
        except np.linalg.LinAlgError:
            return out
        zpad = np.zeros((nk + 2, 2))
        zpad[1:-1] = (t[4:, 4:] @ (self.eta0 + deta)).reshape(-1, 2)
        seg = np.clip(np.searchsorted(self.kf, poses, side="left"), 1, len(self.kf) - 1)
        lo, hi = self.cum_kf[seg - 1], self.cum_kf[seg]
        d00, d01, d11 = hi[:, 0] - lo[:, 0], hi[:, 1] - lo[:, 1], hi[:, 3] - lo[:, 3]
        det = np.maximum(d00 * d11 - d01 * d01, 1e-300)
        inv = np.stack([d11, -d01, -d01, d00], axis=1).reshape(-1, 2, 2) / det[:, None, None]
        m = (cum - lo).reshape(-1, 2, 2) @ inv                 # (S_k - S_L)(S_R - S_L)^-1
        zl = zpad[seg - 1]
        return out + zl + (m @ (zpad[seg] - zl)[:, :, None])[:, :, 0]


def _tangent(theta: float) -> np.ndarray:
    """(4, 4) map from (source, body-frame translation) to (source, world translation)."""
    c, s = math.cos(theta), math.sin(theta)
    m = np.eye(4)
    m[2, 2], m[2, 3], m[3, 2], m[3, 3] = c, -s, s, c
    return m


def _square_root(h: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, r) with ``|R d + r|^2 = d^T h d + 2 b^T d + const`` (eigen-decomposition: h may
    be rank deficient; its null directions are dropped)."""
    lam, vec = _eigh(0.5 * (h + h.T))
    ok = lam > 1e-12 * max(float(lam[-1]), 1e-300)
    root = np.sqrt(lam[ok])
    kept = vec[:, ok]
    return root[:, None] * kept.T, (kept.T @ b) / root


class _Chain:
    """The archive's information as normal equations on (source, the anchor's world
    translation) at a linearisation point, carried along the walk as the anchor moves.

    Given the anchor ``u_a``, the rows archived so far are independent of every later
    position (the walk is Markov), so moving the anchor to a later pose ``u_b`` integrates
    ``u_a`` out through the walk's backward conditional
    ``u_a | u_b ~ N(DR_a + K (u_b - DR_b), S_a - K S_a)``, ``K = S_a S_b^-1``: exact for the
    linear-Gaussian model, O(1), with no keyframe approximation. Rows on the anchor itself
    fold in exactly (their positions are the anchor's). Rows of a pose are folded at that
    pose's estimate when the anchor reaches it, so they keep the window's smoothing."""

    def __init__(self, anchor: int, src, ua, h: np.ndarray, b: np.ndarray, loss: str, k: float,
                 n: int) -> None:
        self.anchor, self.loss, self.k, self.n = anchor, loss, k, n
        self.src = np.asarray(src, dtype=float).copy()
        self.ua = np.asarray(ua, dtype=float)[:2].copy()       # the anchor's linearisation point
        self.h, self.b = h, b
        self.pose = [0.0] * 5                                    # _pose_sums of the anchor pose's rows
        self.built_at = n                                        # rows at the last full build
        self.heading = math.nan                                  # the anchor's heading at the last factor
        self.rho_min = math.inf                                  # least range to a row at linearisation

    @classmethod
    def from_frame(cls, fr: "_Frame") -> "_Chain":
        h, b = fr.reduced()
        m = _tangent(fr.ua[2]).T                                # body = R^T world
        ch = cls(fr.anchor, fr.src, fr.ua, m.T @ h @ m, m.T @ b, fr.loss, fr.k, fr.n)
        if len(fr.sums) > fr.anchor:
            ch.pose = fr.sums[fr.anchor].tolist()
        ch.rho_min = fr.rho_min
        return ch

    def holds(self, source, source_cov, loss: str, k: float) -> bool:
        """True while the source is within RELINEARIZE_MAHALANOBIS of the linearisation point
        and within RELINEARIZE_RANGE of the least range to a row."""
        if loss != self.loss or k != self.k or source_cov is None:
            return False
        try:
            info = _inv(np.asarray(source_cov, dtype=float))
        except np.linalg.LinAlgError:
            return False
        d = np.asarray(source, dtype=float) - self.src
        return bool(float(d @ info @ d) <= RELINEARIZE_MAHALANOBIS**2
                    and math.hypot(d[0], d[1]) <= RELINEARIZE_RANGE * self.rho_min)

    def fold(self, a: np.ndarray) -> None:
        """Add rows ``a`` on the anchor pose (all of one pose), with its shared heading
        variance (:meth:`_Frame.fold`'s per-pose information)."""
        sx, sy = self.src.tolist()
        ux, uy = self.ua.tolist()
        dx, dy = sx - ux, sy - uy
        rho2 = max(dx * dx + dy * dy, 1e-300)
        self.rho_min = min(self.rho_min, math.sqrt(rho2))
        gx, gy = -dy / rho2, dx / rho2
        r = wrap_angle(math.atan2(dy, dx) - a[:, 1])
        sig0 = a[:, 2]
        rho = np.ones(len(r)) if self.loss == "none" else \
            robust_weight(r / np.sqrt(sig0 * sig0 + a[:, 8]), self.loss, self.k)
        add = _one_pose_sums(a, rho / (sig0 * sig0), r)
        old = self.pose
        new = [x + y for x, y in zip(old, add)]
        new[4] = max(old[4], add[4])
        w_new, t_new = _one_pose_information(new)    # on the anchor: no position residual
        w_old, t_old = _one_pose_information(old)
        j = np.array([gx, gy, -gx, -gy])               # [g, -g]
        self.h = self.h + (w_new - w_old) * (j[:, None] * j)
        self.b = self.b + (t_new - t_old) * j
        self.pose = new
        self.n += len(a)

    def advance(self, walk: RandomWalk, to: int, lin) -> None:
        """Move the anchor to pose ``to`` (later), linearised at ``lin`` (its estimate)."""
        a = self.anchor
        lin = np.asarray(lin, dtype=float)[:2]
        s_a, s_b = walk.covariance(a), walk.covariance(to)
        gain = s_a @ _inv(s_b)
        p = s_a - gain @ s_a
        p = 0.5 * (p + p.T)
        off = walk.dr[a] + gain @ (lin - walk.dr[to]) - self.ua   # delta u_a at delta u_b = 0
        r, e = _square_root(self.h, self.b)
        if len(e):
            rs, ru = r[:, :2], r[:, 2:]
            cov = np.eye(len(e)) + ru @ p @ ru.T
            low = _cholesky(0.5 * (cov + cov.T))
            jac = _solve(low, np.concatenate((rs, ru @ gain), axis=1))
            res = _solve(low, e + ru @ off)
            self.h, self.b = jac.T @ jac, jac.T @ res
        self.anchor, self.ua = to, lin.copy()
        self.pose = [0.0] * 5

    def factor(self, source_key: int, anchor_key: int, heading: float) -> gtsam.LinearContainerFactor:
        """The normal equations as one Gaussian factor on (source, anchor pose), the anchor
        in the Pose2 tangent at (its linearisation point, ``heading``)."""
        self.heading = float(heading)
        ux, uy = self.ua.tolist()
        return _emit(self.h, self.b, _tangent(heading), self.src, (ux, uy, self.heading), source_key, anchor_key)


def _emit(h_world: np.ndarray, b_world: np.ndarray, m: np.ndarray, src, pose, source_key: int,
          anchor_key: int) -> gtsam.LinearContainerFactor:
    """Normal equations on (source, world translation) as a factor in the Pose2 tangent
    (``m``: body -> world of the translation); the anchor's heading column is zero."""
    r4, e = _square_root(m.T @ h_world @ m, m.T @ b_world)
    n = r4.shape[0]
    r = np.zeros((n, 5))
    r[:, :4] = r4
    unit = _UNIT.get(n)
    if unit is None:
        unit = _UNIT[n] = gtsam.noiseModel.Unit.Create(n)
    jf = gtsam.JacobianFactor(source_key, r[:, :2], anchor_key, r[:, 2:], -e, unit)
    lin = gtsam.Values()
    lin.insert(source_key, np.asarray(src, dtype=float))
    x, y, th = (float(c) for c in pose)
    lin.insert(anchor_key, gtsam.Pose2(x, y, th))
    return gtsam.LinearContainerFactor(jf, lin)


#: GTSAM's unit noise models by dimension (immutable, shared by the archive factors)
_UNIT: dict[int, object] = {}


#: a full build (new keyframes, every row relinearised) also when the rows have grown by
#: this fraction since the last one: the rows folded along the chain keep the estimates of
#: their poses at the time, and this refreshes them at amortised O(1) a row
REBUILD_GROWTH = 0.5


class BearingArchive:
    """Archived bearings of one vehicle: rows (pose index, world azimuth rad, sigma rad,
    DR_x, DR_y, S_xx, S_xy, S_yy, shared heading variance rad^2) -- the pose's dead
    reckoning and walk covariance are copied in at archiving, so a factor build touches
    only these rows. The last column is the variance of the heading a body-frame bearing
    was turned to the world frame with (zero for a world-frame one): shared by every
    bearing of that pose, like its position's error (:meth:`_Frame.fold`).

    The factor is kept between updates while its frame holds (:meth:`_Frame.holds`: same
    anchor, linearisation point within half a standard deviation); rows archived
    meanwhile are folded in at O(new rows). A robot streaming bearings from one place
    therefore costs O(1) an update, and a full O(K) rebuild happens once a step (when the
    anchor moves) or when the estimate moves."""

    def __init__(self, store=None) -> None:
        self.rows = Rows.empty(9, store)
        #: the frame of the last full build (None before the first build)
        self.frame: _Frame | None = None
        #: the information carried since, along the walk (:class:`_Chain`)
        self.chain: _Chain | None = None

    def __len__(self) -> int:
        return len(self.rows)

    def add(self, walk: RandomWalk, pose_index: int, azimuth: float, sigma: float,
            heading_var: float = 0.0) -> None:
        """Archive one bearing on ``pose_index``: world ``azimuth``, the sensor's own
        ``sigma`` and the variance ``heading_var`` of the heading that turned it to the
        world frame (shared with the pose's other body-frame bearings)."""
        dr, cov = walk.dr[pose_index], walk.cum[pose_index]
        row = (float(pose_index), float(azimuth), float(sigma), dr[0], dr[1], cov[0], cov[1], cov[3],
               float(heading_var))
        self.rows.append(row)

    def factor(self, walk: RandomWalk, anchor: int, anchor_pose, source, source_key: int, anchor_key: int,
               loss: str = "none", k: float = 3.0, source_cov=None,
               force: bool = True, poses=None) -> gtsam.LinearContainerFactor | None:
        """The archive as one Gaussian factor on (source, anchor pose), linearised at
        ``source`` (2,) and ``anchor_pose`` (x, y, theta); robust IRLS weights at that
        point; anchor columns in the Pose2 tangent (body frame). ``None`` when, with
        ``force`` off, the factor built last still holds and no row was added since.
        ``poses``: the vehicle's pose estimates by index (where the rows of a pose that
        left the window are linearised, and the last build's deviations).

        Without ``force``, and while the source and the anchor stay within
        RELINEARIZE_MAHALANOBIS of their linearisation points (and the source's shift within
        RELINEARIZE_RANGE of the least range to a row), the factor is carried
        along the walk (:class:`_Chain`: O(1) an anchor step, O(new rows)); otherwise,
        when a row falls before the carried anchor, or after half again as many rows as at
        the last full build (REBUILD_GROWTH), the full build below runs (O(K)).

        Positions are deviations ``delta = u - DR`` from dead reckoning. The bridge between
        the start and the anchor is cut at up to ``KEYFRAMES`` interior poses (quantiles of
        the walk variance); given the anchor, the keyframes' deviations are
        ``C_n delta_A + zeta`` with ``C_n = S_n S_A^-1`` and ``zeta`` the discrete bridge
        (covariance ``S_min(i,j) - S_i S_A^-1 S_j``), and a position between keyframes L and R
        is their interpolation ``(I - M) delta_L + M delta_R``, ``M = (S_k - S_L)(S_R - S_L)^-1``,
        plus an independent residual ``(S_k - S_L) - (S_k - S_L) (S_R - S_L)^-1 (S_k - S_L)``
        folded into the row's sigma. The bridge coordinates (whitened) are eliminated in
        closed form (Schur complement), which keeps the correlation of archived bearings
        through the walk up to the keyframe spacing. A row on a pose after the anchor uses
        ``u_A - DR_A`` and the variance ``S_k - S_A``."""
        ch = self.chain
        pose = np.asarray(anchor_pose, dtype=float)
        new = self.rows[ch.n:] if ch is not None else None
        full = (force or ch is None or not ch.holds(source, source_cov, loss, k) or anchor < ch.anchor
                or (len(new) and not ch.anchor <= float(new[:, 0].min()) <= float(new[:, 0].max()) <= anchor)
                or len(self) - ch.built_at > REBUILD_GROWTH * max(ch.built_at, 16))
        if not full and anchor == ch.anchor:
            # the same anchor: relinearise when its estimate has left the linearisation point
            full = not ch.holds(ch.src + (pose[:2] - ch.ua), source_cov, loss, k)
            if not full and not len(new) and abs(wrap_angle(float(pose[2]) - ch.heading)) <= RELINEARIZE_HEADING:
                return None      # the factor in the graph still holds
        if full:
            rows = self.rows.array
            fr = self.frame = _Frame(walk, anchor, pose, source, loss, k, rows, self._deviations(walk, source, poses))
            fr.fold(rows)
            ch = self.chain = _Chain.from_frame(fr)
            fr.sums = np.zeros((0, 5))     # per pose index: only the chain's start needed them
            return ch.factor(source_key, anchor_key, float(pose[2]))
        # along the chain: rows pose by pose, each folded when the anchor reaches its pose
        if len(new) > 1 and np.any(new[:, 0] != new[0, 0]):
            new = new[np.argsort(new[:, 0], kind="stable")]
            parts = np.split(new, np.flatnonzero(np.diff(new[:, 0])) + 1)
        else:
            parts = (new,) if len(new) else ()      # the rows of one pose (the usual step)
        for part in parts:
            p = int(part[0, 0])
            if p > ch.anchor:
                ch.advance(walk, p, self._estimate(walk, p, ch, poses))
            ch.fold(part)
        if anchor > ch.anchor:
            ch.advance(walk, anchor, pose[:2])
        return ch.factor(source_key, anchor_key, float(pose[2]))

    @staticmethod
    def _estimate(walk: RandomWalk, p: int, ch: "_Chain", poses) -> np.ndarray:
        """Pose ``p``'s position estimate (its last window estimate from ``poses``), else
        the chain anchor's carried by dead reckoning."""
        if poses is not None and p < len(poses):
            return np.asarray(poses[p], dtype=float)[:2]
        return ch.ua + (walk.dr[p] - walk.dr[ch.anchor])

    def _deviations(self, walk: RandomWalk, source, poses):
        """``u - DR`` at pose indices, at the current estimate: up to the last frame's
        anchor from that frame (:meth:`_Frame.deviations`), after it from ``poses`` (the
        vehicle's pose estimates, (x, y, theta) by index); None without both."""
        old = self.frame
        if old is None or poses is None:
            return None

        def at(ks: np.ndarray) -> np.ndarray:
            ks = np.asarray(ks, dtype=np.int64)
            out = np.empty((len(ks), 2))
            mine = ks <= old.anchor
            if mine.any():
                out[mine] = old.deviations(walk, ks[mine], source, poses[old.anchor])
            for i in np.flatnonzero(~mine):
                out[i] = np.asarray(poses[ks[i]], dtype=float)[:2] - walk.dr[int(ks[i])]
            return out
        return at

    def rows_at_frame(self, poses=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions (K, 2), world azimuths (K,), effective sigmas (K,)) of every row at
        the last build's frame (empty before the first build); rows on poses after that
        frame's anchor (carried along the walk) at ``poses`` (the vehicle's estimates by
        index) when given. Treated as independent,
        the rows carry the information of the archive's Gaussian model: a row of a pose
        with ``W = sum 1 / sigma_j^2`` over its rows and information ``I``
        (:func:`_pose_information`) has the sigma ``sigma_i sqrt(W / I)``; with one frame on
        the pose and shared variance ``c``, ``sigma_i sqrt(1 + c W)`` (``sqrt(sigma^2 + n c)``
        for n equal rows)."""
        if self.frame is None or not len(self):
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0)
        a = self.rows.array
        _j, _r, u, c = self.frame.terms(a, jacobian=False)
        if poses is not None:
            # rows carried along the walk since the full build sit on their poses' estimates
            later = np.flatnonzero(a[:, 0] > self.frame.anchor)
            if len(later):
                u[later] = np.array([np.asarray(poses[int(p)], dtype=float)[:2] for p in a[later, 0]])
                c[later] = a[later, 8]
        sig0 = a[:, 2]
        poses, first, inv = np.unique(a[:, 0].astype(np.int64), return_index=True, return_inverse=True)
        wi = 1.0 / (sig0 * sig0)
        p, _t = _pose_information(_pose_sums(a, wi, np.zeros(len(a)), inv, len(poses)), 0.0)
        w = np.bincount(inv, wi)
        scale = (1.0 + (c - a[:, 8])[first] * p) * (w / np.maximum(p, 1e-300))   # W over the pose's information
        return u, a[:, 1].copy(), sig0 * np.sqrt(scale)[inv]
