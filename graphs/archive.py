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
The rows are stacked, whitened and reduced by a thin QR to one 5-column Gaussian
factor (2 source + 3 pose columns), rebuilt at the current estimate every update in
O(K) numpy (the anchor moves with the window).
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
    """Archived bearings of one vehicle: rows (pose index, world azimuth rad, sigma rad)."""

    def __init__(self) -> None:
        self.rows: Rows | None = None
        #: (positions (K, 2), azimuths (K,), effective sigmas (K,)) at the last factor build
        self.last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return 0 if self.rows is None else len(self.rows)

    def add(self, pose_index: int, azimuth: float, sigma: float) -> None:
        row = (float(pose_index), float(azimuth), float(sigma))
        if self.rows is None:
            self.rows = Rows(np.array(row))
        else:
            self.rows.append(row)

    def factor(self, walk: RandomWalk, anchor: int, anchor_pose, source, source_key: int, anchor_key: int,
               loss: str = "none", k: float = 3.0) -> gtsam.LinearContainerFactor:
        """The archive as one Gaussian factor on (source, anchor pose), linearised at
        ``source`` (2,) and ``anchor_pose`` (x, y, theta); robust IRLS weights at that
        point. Anchor columns are in the Pose2 tangent (body frame)."""
        a = self.rows.array
        idx = a[:, 0].astype(int)
        z, sig0 = a[:, 1], a[:, 2]
        s_all = walk.cum.array.reshape(-1, 2, 2)
        dr_all = walk.dr.array
        s_a = s_all[anchor]
        s_a_inv = np.linalg.inv(s_a)
        sk = s_all[idx]                                              # (K, 2, 2)
        before = (idx <= anchor)[:, None, None]
        ck = np.where(before, sk @ s_a_inv, np.eye(2))               # E[u_k | u_A] slope
        bk = np.where(before, sk - ck @ sk, sk - s_a)                # bridge covariance
        bk = 0.5 * (bk + np.swapaxes(bk, 1, 2))
        ua = np.asarray(anchor_pose, dtype=float)
        ubar = dr_all[idx] + np.einsum("kab,b->ka", ck, ua[:2] - dr_all[anchor])
        d = np.asarray(source, dtype=float) - ubar
        rho2 = np.maximum(np.sum(d * d, axis=1), 1e-300)
        g = np.stack([-d[:, 1], d[:, 0]], axis=1) / rho2[:, None]
        sig = np.sqrt(sig0**2 + np.maximum(np.einsum("ka,kab,kb->k", g, bk, g), 0.0))
        e = np.arctan2(d[:, 1], d[:, 0]) - z
        e = (e - 2.0 * np.pi * np.floor((e + np.pi) / (2.0 * np.pi))) / sig
        c, s = math.cos(ua[2]), math.sin(ua[2])
        rot = np.array([[c, -s], [s, c]])
        jac = np.zeros((len(z), 5))
        jac[:, :2] = g / sig[:, None]
        jac[:, 2:4] = -np.einsum("ka,kab->kb", g, ck) @ rot / sig[:, None]
        if loss != "none":
            w = np.sqrt(robust_weight(e, loss, k))
            e, jac = e * w, jac * w[:, None]
        q, r = np.linalg.qr(jac)
        jf = gtsam.JacobianFactor(source_key, r[:, :2], anchor_key, r[:, 2:], -(q.T @ e),
                                  gtsam.noiseModel.Unit.Create(r.shape[0]))
        lin = gtsam.Values()
        lin.insert(source_key, np.asarray(source, dtype=float))
        lin.insert(anchor_key, gtsam.Pose2(*ua))
        self.last = (ubar, z.copy(), sig)
        return gtsam.LinearContainerFactor(jf, lin)
