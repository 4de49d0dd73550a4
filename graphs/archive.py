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
equations, one Gaussian factor with 2 source + 3 pose columns, rebuilt at the current
estimate when the anchor moves or the estimate leaves the linearisation point, and
otherwise kept, the rows archived meanwhile folded in at O(new rows).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from robustloc.graphs.factors import ODOMETRY_STD_FLOOR, robust_weight
from robustloc.graphs.models import wrap_angle

#: interior keyframes the archive's random-walk bridge is cut at (quantiles of the walk
#: variance); the correlation left out is that within one segment
KEYFRAMES = 7

#: growth of the append-only arrays when full (amortised O(1) appends; at most a quarter
#: of the memory is slack, not the half to all of it that doubling leaves)
GROWTH = 0.25


class Rows:
    """A growable (n, width) float array: ``append`` amortised O(1), views by index."""

    def __init__(self, first: np.ndarray) -> None:
        first = np.asarray(first, dtype=float)
        self._a = np.empty((16,) + first.shape)
        self._a[0] = first
        self._n = 1

    def append(self, row) -> None:
        if self._n == len(self._a):
            grown = np.empty((len(self._a) + max(16, int(GROWTH * len(self._a))),) + self._a.shape[1:])
            grown[:self._n] = self._a
            self._a = grown
        self._a[self._n] = row
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, k):
        return self.array[k]

    def __setitem__(self, k, value) -> None:
        self.array[k] = value

    @property
    def array(self) -> np.ndarray:
        return self._a[:self._n]


def floored_step_covariance(motion, d) -> np.ndarray:
    """World-frame (2, 2) covariance of one commanded displacement ``d``, with the same
    floor as the odometry factor's (so the walk matches the graph)."""
    q = np.array(motion.step_covariance(math.atan2(d[1], d[0]), float(np.hypot(d[0], d[1]))), dtype=float)
    q[np.diag_indices(2)] = np.maximum(np.diag(q), ODOMETRY_STD_FLOOR**2)
    return q


class RandomWalk:
    """Dead reckoning ``DR_k`` and random-walk covariance ``S_k`` of one vehicle's
    positions (world frame), one row per pose, appended per odometry step (O(1))."""

    def __init__(self, start_xy, start_position_std: float) -> None:
        self.dr = Rows(np.asarray(start_xy, dtype=float))
        self.cum = Rows((np.eye(2) * start_position_std**2).reshape(4))

    def add_step(self, d, q) -> None:
        self.dr.append(self.dr[-1] + np.asarray(d, dtype=float))
        self.cum.append(self.cum[-1] + np.asarray(q, dtype=float).reshape(4))

    def covariance(self, index: int) -> np.ndarray:
        return self.cum[index].reshape(2, 2).copy()


#: the archive factor is relinearised when the source or the anchor's position has moved
#: from its linearisation point by more than this Mahalanobis distance under the source's
#: covariance (or the anchor's heading by more than RELINEARIZE_HEADING rad); below it the
#: linear factor's error is second order in that shift over the range (the relative error
#: of the bearing Jacobians is about sigma_bearing / (2 sqrt K) at K bearings)
RELINEARIZE_MAHALANOBIS = 0.5
RELINEARIZE_HEADING = 1e-2


class _Frame:
    """What one build of the archive factor fixes: the anchor, the linearisation point, the
    keyframes of the bridge, and the normal equations of the rows so far (before the
    bridge's elimination), so that rows archived later under the same frame are added in
    O(new rows)."""

    def __init__(self, walk: RandomWalk, anchor: int, anchor_pose, source, loss: str, k: float) -> None:
        self.anchor, self.loss, self.k = anchor, loss, k
        self.src = np.asarray(source, dtype=float).copy()
        self.ua = np.asarray(anchor_pose, dtype=float).copy()
        cum = walk.cum.array
        self.s_a = walk.covariance(anchor)
        self.s_a_inv = np.linalg.inv(self.s_a)
        self.shift = self.ua[:2] - walk.dr[anchor]
        self.v = self.s_a_inv @ self.shift
        # keyframes: the start, interior quantiles of tr(S), the anchor
        tr_s = cum[:anchor + 1, 0] + cum[:anchor + 1, 3]
        targets = tr_s[0] + (tr_s[-1] - tr_s[0]) * np.arange(1, KEYFRAMES + 1) / (KEYFRAMES + 1)
        inner = np.clip(np.searchsorted(tr_s, targets), 1, max(anchor - 1, 1))   # sorted
        self.inner = inner[np.r_[True, np.diff(inner) > 0] & (inner > 0) & (inner < anchor)]
        self.kf = np.r_[0, self.inner, anchor]
        self.nk = len(self.inner)
        self.cum_kf = cum[self.kf].copy()          # S at the keyframes (rows of 4)
        self.ncol = 4 + 2 * self.nk
        self.h = np.zeros((self.ncol, self.ncol))
        self.b = np.zeros(self.ncol)
        self.n = 0                                  # rows folded into h, b
        self._root: np.ndarray | None = None

    def holds(self, anchor: int, anchor_pose, source, source_cov, loss: str, k: float) -> bool:
        """True when a build at (anchor, anchor_pose, source) may keep this frame."""
        if anchor != self.anchor or loss != self.loss or k != self.k or source_cov is None:
            return False
        ua = np.asarray(anchor_pose, dtype=float)
        if abs(wrap_angle(float(ua[2] - self.ua[2]))) > RELINEARIZE_HEADING:
            return False
        try:
            info = np.linalg.inv(np.asarray(source_cov, dtype=float))
        except np.linalg.LinAlgError:
            return False
        lim = RELINEARIZE_MAHALANOBIS**2
        for d in (np.asarray(source, dtype=float) - self.src, ua[:2] - self.ua[:2]):
            if not float(d @ info @ d) <= lim:
                return False
        return True

    def terms(self, a: np.ndarray, jacobian: bool = True):
        """Rows ``a`` (archive rows) at this frame: (jac (ncol, m) or None, whitened
        residuals e (m,), positions (m, 2), effective sigmas (m,))."""
        p = a[:, 0].astype(int)
        z, sig0 = a[:, 1], a[:, 2]
        s00, s01, s11 = a[:, 5], a[:, 6], a[:, 7]
        before = p <= self.anchor
        shift, v, s_a = self.shift, self.v, self.s_a
        ux = a[:, 3] + np.where(before, s00 * v[0] + s01 * v[1], shift[0])
        uy = a[:, 4] + np.where(before, s01 * v[0] + s11 * v[1], shift[1])
        dx, dy = self.src[0] - ux, self.src[1] - uy
        rho2 = np.maximum(dx * dx + dy * dy, 1e-300)
        gx, gy = -dy / rho2, dx / rho2
        yx, yy = s00 * gx + s01 * gy, s01 * gx + s11 * gy                 # S_k g
        kf, nk, ckf = self.kf, self.nk, self.cum_kf
        seg = np.clip(np.searchsorted(kf, p, side="left"), 1, len(kf) - 1)   # row in (kf[n-1], kf[n]]
        lo, hi = ckf[seg - 1], ckf[seg]
        l00, l01, l11 = lo[:, 0], lo[:, 1], lo[:, 3]
        q00, q01, q11 = s00 - l00, s01 - l01, s11 - l11                     # S_k - S_L
        d00, d01, d11 = hi[:, 0] - l00, hi[:, 1] - l01, hi[:, 3] - l11      # S_R - S_L
        det = np.maximum(d00 * d11 - d01 * d01, 1e-300)
        e00, e01, e11 = d11 / det, -d01 / det, d00 / det                      # (S_R - S_L)^-1
        wx, wy = q00 * gx + q01 * gy, q01 * gx + q11 * gy                   # (S_k - S_L) g
        resid = gx * wx + gy * wy - (e00 * wx * wx + 2.0 * e01 * wx * wy + e11 * wy * wy)
        gag = s_a[0, 0] * gx * gx + 2.0 * s_a[0, 1] * gx * gy + s_a[1, 1] * gy * gy
        var = np.maximum(np.where(before, resid, gx * yx + gy * yy - gag), 0.0)
        sig = np.sqrt(sig0 * sig0 + var)
        e = np.arctan2(dy, dx) - z
        e = wrap_angle(e) / sig
        positions = np.stack([ux, uy], axis=1)
        if not jacobian:
            return None, e, positions, sig
        i00, i01, i11 = self.s_a_inv[0, 0], self.s_a_inv[0, 1], self.s_a_inv[1, 1]
        jux = np.where(before, -(i00 * yx + i01 * yy), -gx)                # d e / d u_A (world)
        juy = np.where(before, -(i01 * yx + i11 * yy), -gy)
        c, s = math.cos(self.ua[2]), math.sin(self.ua[2])
        jac = np.zeros((self.ncol, len(z)))
        jac[0], jac[1] = gx / sig, gy / sig
        jac[2] = (jux * c + juy * s) / sig                                 # world -> body tangent: J R
        jac[3] = (-jux * s + juy * c) / sig
        if nk:
            # M = (S_k - S_L)(S_R - S_L)^-1; the rows' dependence on the keyframes' bridge
            m00, m01 = q00 * e00 + q01 * e01, q00 * e01 + q01 * e11
            m10, m11 = q01 * e00 + q11 * e01, q01 * e01 + q11 * e11
            mgx, mgy = m00 * gx + m10 * gy, m01 * gx + m11 * gy            # M^T g
            rows = np.arange(len(z))
            left = before & (seg - 1 >= 1)                                  # zeta of kf[n-1]
            right = before & (seg <= nk)                                    # zeta of kf[n]
            cl = 4 + 2 * (seg[left] - 2)
            jac[cl, rows[left]] = -(gx - mgx)[left] / sig[left]
            jac[cl + 1, rows[left]] = -(gy - mgy)[left] / sig[left]
            cr = 4 + 2 * (seg[right] - 1)
            jac[cr, rows[right]] = -mgx[right] / sig[right]
            jac[cr + 1, rows[right]] = -mgy[right] / sig[right]
        if self.loss != "none":
            w = np.sqrt(robust_weight(e, self.loss, self.k))
            e, jac = e * w, jac * w
        return jac, e, positions, sig

    def fold(self, a: np.ndarray) -> None:
        """Add rows ``a`` to the normal equations."""
        jac, e, _u, _s = self.terms(a)
        self.h += jac @ jac.T
        self.b += jac @ e
        self.n += len(a)

    def _bridge_root(self) -> np.ndarray:
        """``T`` with ``T[4:, 4:] = L``, ``L L^T`` the bridge of the keyframes given the
        anchor (``zeta = L eta``, ``eta ~ N(0, I)``); computed once a frame."""
        if self._root is None:
            nk = self.nk
            sk = self.cum_kf[1:-1].reshape(-1, 2, 2)
            bridge = np.zeros((2 * nk, 2 * nk))
            for i in range(nk):
                for j in range(i, nk):
                    blk = sk[i] - sk[i] @ self.s_a_inv @ sk[j]
                    bridge[2 * i:2 * i + 2, 2 * j:2 * j + 2] = blk
                    bridge[2 * j:2 * j + 2, 2 * i:2 * i + 2] = blk.T
            lam_b, vec_b = np.linalg.eigh(0.5 * (bridge + bridge.T))
            self._root = np.eye(self.ncol)
            self._root[4:, 4:] = vec_b * np.sqrt(np.maximum(lam_b, 0.0))
        return self._root

    def factor(self, source_key: int, anchor_key: int) -> gtsam.LinearContainerFactor:
        """The normal equations so far, the bridge eliminated, as one Gaussian factor."""
        h, b, nk = self.h, self.b, self.nk
        if nk:
            t = self._bridge_root()
            h = t.T @ h @ t
            b = t.T @ b
            h[4:, 4:] += np.eye(2 * nk)
            hx = np.linalg.solve(h[4:, 4:], np.c_[h[4:, :4], b[4:]])
            b = b[:4] - h[:4, 4:] @ hx[:, 4]
            h = h[:4, :4] - h[:4, 4:] @ hx[:, :4]
        # |J d + e|^2 -> d^T H d + 2 b^T d + const; its square root R (R^T R = H,
        # eigen-decomposition: H may be rank deficient) carries the same normal equations
        lam, vec = np.linalg.eigh(0.5 * (h + h.T))
        ok = lam > 1e-12 * max(lam[-1], 1e-300)
        r4 = np.sqrt(lam[ok])[:, None] * vec[:, ok].T
        rhs = -(vec[:, ok].T @ b) / np.sqrt(lam[ok])
        r = np.zeros((r4.shape[0], 5))              # the anchor's heading column is zero
        r[:, :4] = r4
        jf = gtsam.JacobianFactor(source_key, r[:, :2], anchor_key, r[:, 2:], rhs,
                                  gtsam.noiseModel.Unit.Create(r.shape[0]))
        lin = gtsam.Values()
        lin.insert(source_key, self.src)
        lin.insert(anchor_key, gtsam.Pose2(*self.ua))
        return gtsam.LinearContainerFactor(jf, lin)


class BearingArchive:
    """Archived bearings of one vehicle: rows (pose index, world azimuth rad, sigma rad,
    DR_x, DR_y, S_xx, S_xy, S_yy) -- the pose's dead reckoning and walk covariance are
    copied in at archiving, so a factor build touches only these rows.

    The factor is kept between updates while its frame holds (:meth:`_Frame.holds`: same
    anchor, linearisation point within half a standard deviation); rows archived
    meanwhile are folded in at O(new rows). A robot streaming bearings from one place
    therefore costs O(1) an update, and a full O(K) rebuild happens once a step (when the
    anchor moves) or when the estimate moves."""

    def __init__(self) -> None:
        self.rows: Rows | None = None
        #: the frame of the factor built last (None before the first build)
        self.frame: _Frame | None = None

    def __len__(self) -> int:
        return 0 if self.rows is None else len(self.rows)

    def add(self, walk: RandomWalk, pose_index: int, azimuth: float, sigma: float) -> None:
        dr, cov = walk.dr[pose_index], walk.cum[pose_index]
        row = (float(pose_index), float(azimuth), float(sigma), dr[0], dr[1], cov[0], cov[1], cov[3])
        if self.rows is None:
            self.rows = Rows(np.array(row))
        else:
            self.rows.append(row)

    def factor(self, walk: RandomWalk, anchor: int, anchor_pose, source, source_key: int, anchor_key: int,
               loss: str = "none", k: float = 3.0, source_cov=None,
               force: bool = True) -> gtsam.LinearContainerFactor | None:
        """The archive as one Gaussian factor on (source, anchor pose), linearised at
        ``source`` (2,) and ``anchor_pose`` (x, y, theta); robust IRLS weights at that
        point; anchor columns in the Pose2 tangent (body frame). ``None`` when, with
        ``force`` off, the factor built last still holds and no row was added since.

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
        fr = self.frame
        if force or fr is None or not fr.holds(anchor, anchor_pose, source, source_cov, loss, k):
            fr = self.frame = _Frame(walk, anchor, anchor_pose, source, loss, k)
        elif fr.n == len(self):
            return None
        fr.fold(self.rows.array[fr.n:])
        return fr.factor(source_key, anchor_key)

    def rows_at_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions (K, 2), world azimuths (K,), effective sigmas (K,)) of every row at
        the last build's frame (empty before the first build)."""
        if self.frame is None or not len(self):
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0)
        a = self.rows.array
        _j, _e, u, sig = self.frame.terms(a, jacobian=False)
        return u, a[:, 1].copy(), sig
