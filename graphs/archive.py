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
estimate every update in O(K) vectorised numpy (the anchor moves with the window).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from robustloc.graphs.factors import ODOMETRY_STD_FLOOR, robust_weight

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


class BearingArchive:
    """Archived bearings of one vehicle: rows (pose index, world azimuth rad, sigma rad,
    DR_x, DR_y, S_xx, S_xy, S_yy) -- the pose's dead reckoning and walk covariance are
    copied in at archiving, so a factor build touches only these rows."""

    def __init__(self) -> None:
        self.rows: Rows | None = None
        #: (positions (K, 2), azimuths (K,), effective sigmas (K,)) at the last factor build
        self.last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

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
               loss: str = "none", k: float = 3.0) -> gtsam.LinearContainerFactor:
        """The archive as one Gaussian factor on (source, anchor pose), linearised at
        ``source`` (2,) and ``anchor_pose`` (x, y, theta); robust IRLS weights at that
        point. Anchor columns are in the Pose2 tangent (body frame). With y = S_k g:
        ``E[u_k | u_A] = DR_k + S_k S_A^-1 (u_A - DR_A)``, ``g^T B_k g = g.y - y^T S_A^-1 y``,
        d residual / d u_A = ``-y^T S_A^-1`` (k <= A; for k > A: ``u_A - DR_A``,
        ``g.y - g^T S_A g`` and ``-g``)."""
        a = self.rows.array
        z, sig0 = a[:, 1], a[:, 2]
        s00, s01, s11 = a[:, 5], a[:, 6], a[:, 7]
        before = a[:, 0] <= anchor
        s_a = walk.covariance(anchor)
        s_a_inv = np.linalg.inv(s_a)
        ua = np.asarray(anchor_pose, dtype=float)
        shift = ua[:2] - walk.dr[anchor]
        v = s_a_inv @ shift
        ux = a[:, 3] + np.where(before, s00 * v[0] + s01 * v[1], shift[0])
        uy = a[:, 4] + np.where(before, s01 * v[0] + s11 * v[1], shift[1])
        src = np.asarray(source, dtype=float)
        dx, dy = src[0] - ux, src[1] - uy
        rho2 = np.maximum(dx * dx + dy * dy, 1e-300)
        gx, gy = -dy / rho2, dx / rho2
        yx, yy = s00 * gx + s01 * gy, s01 * gx + s11 * gy
        gsg = gx * yx + gy * yy
        i00, i01, i11 = s_a_inv[0, 0], s_a_inv[0, 1], s_a_inv[1, 1]
        ysy = i00 * yx * yx + 2.0 * i01 * yx * yy + i11 * yy * yy
        gag = s_a[0, 0] * gx * gx + 2.0 * s_a[0, 1] * gx * gy + s_a[1, 1] * gy * gy
        bridge = np.maximum(np.where(before, gsg - ysy, gsg - gag), 0.0)
        sig = np.sqrt(sig0 * sig0 + bridge)
        e = np.arctan2(dy, dx) - z
        e = (e - 2.0 * np.pi * np.floor((e + np.pi) / (2.0 * np.pi))) / sig
        jux = np.where(before, -(i00 * yx + i01 * yy), -gx)           # d e / d u_A (world), unwhitened
        juy = np.where(before, -(i01 * yx + i11 * yy), -gy)
        c, s = math.cos(ua[2]), math.sin(ua[2])
        jac = np.empty((4, len(z)))                                    # columns: s_x, s_y, anchor tangent x, y
        jac[0], jac[1] = gx / sig, gy / sig
        jac[2] = (jux * c + juy * s) / sig                             # world -> body tangent: J R
        jac[3] = (-jux * s + juy * c) / sig
        if loss != "none":
            w = np.sqrt(robust_weight(e, loss, k))
            e, jac = e * w, jac * w
        # |J d + e|^2 = d^T H d + 2 (J^T e)^T d + const; its square root R (R^T R = H,
        # eigen-decomposition: H may be rank deficient) carries the same normal equations
        h = jac @ jac.T
        lam, vec = np.linalg.eigh(h)
        ok = lam > 1e-12 * max(lam[-1], 1e-300)
        r4 = np.sqrt(lam[ok])[:, None] * vec[:, ok].T
        b = -(vec[:, ok].T @ (jac @ e)) / np.sqrt(lam[ok])
        r = np.zeros((r4.shape[0], 5))
        r[:, :4] = r4
        jf = gtsam.JacobianFactor(source_key, r[:, :2], anchor_key, r[:, 2:], b,
                                  gtsam.noiseModel.Unit.Create(r.shape[0]))
        lin = gtsam.Values()
        lin.insert(source_key, src)
        lin.insert(anchor_key, gtsam.Pose2(*ua))
        self.last = (np.stack([ux, uy], axis=1), z.copy(), sig)
        return gtsam.LinearContainerFactor(jf, lin)
