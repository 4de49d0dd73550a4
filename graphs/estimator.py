"""Estimators of the source and the robot poses (DESIGN §3).

Two estimators with one interface, so the planner, the Monte Carlo harness and the
service can swap them:

* :class:`GraphEstimator` — the service's estimator: a GTSAM factor graph of robot poses
  (``Pose2``) and the source (``Point2``), solved incrementally with iSAM2 inside a
  fixed-lag window (``IncrementalFixedLagSmoother``) that keeps the source forever and
  marginalises poses older than ``lag`` updates, so one update costs the same at step 100
  and step 10 000 (``benchmarks/estimator.py``).
* :class:`PseudoLinearEstimator` — the paper's implicit regression (eq. 12) on the
  dead-reckoned positions, with the first-order covariance ``U U^T`` (eq. 10).

Both are fed the same way::

    est.add_vehicle(1, start_pose)          # (x, y, theta), world frame
    est.add_odometry(1, displacement, heading)   # one motion step, world frame
    est.add_bearing(1, azimuth, frame="world")   # at the vehicle's latest pose
    snap = est.update()                     # -> EstimateSnapshot

Observability: the source variable enters the graph only once the bearings constrain it
(bearings from distinct positions with enough angular spread, then the source-only
maximum likelihood from range hypotheses, :func:`robustloc.graphs.batch.solve_source`,
whose range is bounded: its std/range below ``entry_rel_range_std`` and its range profile
rising by ``ENTRY_CHI2`` at (1 +- 2 entry_rel_range_std) times that range). The source
is initialised there, not at the pseudo-linear estimate (biased short for a far source).
Until then the snapshot carries the pseudo-linear estimate, ``observable=False`` and the
entry test's reason.
Bearings carry a robust loss (``EstimatorConfig.robust_loss``); a gate on the predicted
residual keeps outliers out of the graph (``GraphEstimator.outliers``) while they stay in
``bearings``; a periodic re-solve rebuilds the smoother if its solution is stuck away
from the optimum. A GTSAM
indeterminant-system error is caught, the graph is rolled back to its last good state,
and the snapshot reports which variable was unconstrained; nothing is raised for a valid
measurement sequence. Invalid input raises :class:`robustloc.errors.InputError` and
changes nothing.
"""

from __future__ import annotations

import collections
import logging
import math
import re
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from robustloc.errors import EstimationError, InputError, ObservabilityError
from robustloc.graphs.criteria import angular_spread, pseudo_linear_estimate, uncertainty_covariance
from robustloc.graphs.archive import GROWTH, BearingArchive, RandomWalk, Rows, floored_step_covariance
from robustloc.graphs.batch import range_profile, solve_source, source_chi2
from robustloc.graphs.keys import SOURCE_KEY, describe_key, pose_key  # noqa: F401 (public here too)
from robustloc.graphs.factors import (ROBUST_LOSSES, azimuth_factor, bearing_noise, body_bearing_factor,
                                      odometry_factor)
from robustloc.graphs.models import MotionNoise, azimuth_gradient, check_angle, check_point, wrap_angle

log = logging.getLogger(__name__)

#: a pose keeps at most this many bearings as window factors; more (a goniometer
#: streaming while the robot stands) go straight to the archive, with the pose fixed at
#: its estimate, so the window's size does not grow with the bearing rate
MAX_WINDOW_BEARINGS_PER_POSE = 4
#: the source enters when the range profile's chi^2 rises by this much at
#: (1 +- entry_rel_range_std) times the maximum-likelihood range (about 2 sigma each side)
ENTRY_CHI2 = 4.0
#: if the gate refuses at least LOCKOUT_REFUSED of the last LOCKOUT_WINDOW bearings, the
#: estimate is what is wrong: the estimator restarts from its records (re-entry, gate reset)
LOCKOUT_WINDOW = 10
#: fewest bearings (after the gate) the source enters with: at least 3 degrees of freedom
#: left in its fit, so one early bearing cannot place it alone
MIN_ENTRY_BEARINGS = 5
LOCKOUT_REFUSED = 5
@dataclass(frozen=True)
class EstimatorConfig:
    """Noise model and policy of an estimator.

    bearing_std: default bearing std, rad (bound/sqrt(3) for a uniform error).
    motion: motion-noise model of one step (eq. 11).
    heading_std: std of the heading measured after each step, rad (default: motion's).
    start_position_std / start_heading_std: prior on each vehicle's first pose (m, rad).
    lag: fixed-lag window, in updates; poses older than this are marginalised.
    entry_rel_range_std: the source enters the graph when the source-only maximum
        likelihood's largest std / range is below this and its range profile rises by
        ENTRY_CHI2 at (1 +- 2 x this) times its range.
    min_spread: minimum angular spread of the bearing lines before entry, rad.
    relinearize_threshold: iSAM2 relinearisation threshold.
    source_prior_scale: when the source enters, a diffuse Gaussian prior centred on the
        pseudo-linear initial estimate with std ``source_prior_scale x`` its range is added
        (0 disables it). It keeps the system determinate while the range is still weakly
        observed (Gauss-Newton otherwise runs the source off to infinity); its pull on a
        converged estimate is negligible (information 1/(10 rho)^2 against the bearings').
    optimizer: iSAM2 step, "gauss-newton" (default: the entry check hands it a
        well-conditioned start) or "dogleg" (trust region; evaluates the nonlinear error of
        the whole window each update, several times slower in Python factors).
    robust_loss: M-estimator on every bearing factor, "huber" (default), "cauchy" or
        "none" (Gaussian); ``robust_k`` its threshold in sigmas of the bearing.
    outlier_gate: a bearing whose predicted residual exceeds this many standard deviations
        of its prediction (bearing noise plus the pose's and source's uncertainty) is an
        outlier: counted in ``GraphEstimator.outliers``, kept in ``bearings``, never put in
        the graph (0 disables the gate).
    resolve_chi2: when the bearings have grown by ``resolve_growth`` (relative) since the
        last check, the source is re-solved from range hypotheses with the poses held at
        their estimates; if that lowers the bearings' chi^2 by more than this, the
        smoother is rebuilt at the re-solved source (the incremental solution was stuck).
    """

    bearing_std: float = math.radians(10.0) / math.sqrt(3.0)
    motion: MotionNoise = field(default_factory=MotionNoise)
    heading_std: float | None = None
    start_position_std: float = 1e-6
    start_heading_std: float = math.radians(1.0)
    lag: int = 10
    entry_rel_range_std: float = 0.5
    min_spread: float = math.radians(2.0)
    relinearize_threshold: float = 1e-3
    optimizer: str = "gauss-newton"
    source_prior_scale: float = 10.0
    robust_loss: str = "huber"
    robust_k: float = 3.0
    outlier_gate: float = 5.0
    resolve_chi2: float = 4.0
    resolve_growth: float = 0.1

    def __post_init__(self) -> None:
        for name in ("bearing_std", "start_position_std", "start_heading_std", "entry_rel_range_std",
                     "relinearize_threshold"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"EstimatorConfig.{name} must be a finite positive number, got {v!r}")
        if self.heading_std is not None and not (math.isfinite(self.heading_std) and self.heading_std > 0):
            raise InputError(f"EstimatorConfig.heading_std must be positive, got {self.heading_std!r}")
        if not (isinstance(self.lag, int) and self.lag >= 2):
            raise InputError(f"EstimatorConfig.lag must be an integer >= 2, got {self.lag!r}")
        if not (math.isfinite(self.source_prior_scale) and self.source_prior_scale >= 0):
            raise InputError(f"EstimatorConfig.source_prior_scale must be >= 0, got {self.source_prior_scale!r}")
        if self.optimizer not in ("gauss-newton", "dogleg"):
            raise InputError(f"EstimatorConfig.optimizer must be 'gauss-newton' or 'dogleg', got {self.optimizer!r}")
        if self.robust_loss not in ROBUST_LOSSES:
            raise InputError(f"EstimatorConfig.robust_loss must be one of {', '.join(ROBUST_LOSSES)}, "
                             f"got {self.robust_loss!r}")
        for name in ("robust_k", "resolve_chi2", "resolve_growth"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"EstimatorConfig.{name} must be a finite positive number, got {v!r}")
        if not (isinstance(self.outlier_gate, (int, float)) and math.isfinite(self.outlier_gate)
                and self.outlier_gate >= 0):
            raise InputError(f"EstimatorConfig.outlier_gate must be >= 0 (0: off), got {self.outlier_gate!r}")
        if not (math.isfinite(self.min_spread) and 0 <= self.min_spread < math.pi):
            raise InputError(f"EstimatorConfig.min_spread must be in [0, pi), got {self.min_spread!r}")

    @property
    def odometry_heading_std(self) -> float:
        return self.heading_std if self.heading_std is not None else max(self.motion.heading_std, 1e-6)


@dataclass(frozen=True, slots=True)
class BearingRecord:
    """One accepted bearing: ``azimuth`` in its ``frame``; ``world_azimuth`` at acceptance."""

    vehicle: int
    pose_index: int
    azimuth: float
    frame: str
    sigma: float


@dataclass(frozen=True)
class EstimateSnapshot:
    """What an update produced. Source fields are None before any estimate exists.

    source: (2,) m, world; source_cov: (2, 2) m^2; poses: vehicle -> (x, y, theta);
    observable: the source is in the graph; reason: why not, or "".
    """

    step: int
    source: np.ndarray | None
    source_cov: np.ndarray | None
    poses: dict[int, tuple[float, float, float]]
    observable: bool
    reason: str
    bearings: int
    update_ms: float
    failure: str = ""


_Rows = Rows


def _no_baseline(n: int) -> str:
    return f"no baseline: all {n} bearings from one position"


class _Rows:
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


class BearingLog:
    """Every accepted bearing, stored compactly as rows (vehicle, pose index, azimuth,
    body?, sigma): 40 bytes a bearing instead of a Python object, so a service taking
    thousands of bearings a second for hours keeps a bounded per-bearing cost. Indexing
    and iteration give :class:`BearingRecord` objects built on demand."""

    def __init__(self) -> None:
        self._rows: _Rows | None = None

    def append(self, rec: BearingRecord) -> None:
        row = (rec.vehicle, rec.pose_index, rec.azimuth, 1.0 if rec.frame == "body" else 0.0, rec.sigma)
        if self._rows is None:
            self._rows = _Rows(np.array(row, dtype=float))
        else:
            self._rows.append(row)

    @property
    def array(self) -> np.ndarray:
        """(K, 5) rows: vehicle, pose index, azimuth (rad), 1.0 if body frame, sigma (rad)."""
        return self._rows.array if self._rows is not None else np.zeros((0, 5))

    def __len__(self) -> int:
        return 0 if self._rows is None else len(self._rows)

    @staticmethod
    def _record(row) -> BearingRecord:
        return BearingRecord(int(row[0]), int(row[1]), float(row[2]), "body" if row[3] > 0 else "world", float(row[4]))

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self._record(r) for r in self.array[k]]
        return self._record(self.array[k])

    def __iter__(self):
        return (self._record(r) for r in self.array)


class _VehicleTrack:
    def __init__(self, start: np.ndarray) -> None:
        self.start = np.array(start, dtype=float)   # the pose given to add_vehicle
        self.poses = _Rows(start)       # latest estimate of each pose (x, y, theta)
        self.steps: list[tuple[np.ndarray, float]] = []  # (displacement, heading) per step

    @property
    def last(self) -> int:
        return len(self.poses) - 1


class _EstimatorBase:
    """Records shared by both estimators: vehicles, odometry, bearings; input checks."""

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config or EstimatorConfig()
        self.tracks: dict[int, _VehicleTrack] = {}
        self.bearings = BearingLog()
        self.step = 0
        self._update_marks: list[int] = []     # number of bearings at each update()
        self._ba_pos: np.ndarray | None = None  # bearing_arrays cache
        self._ba_m: np.ndarray | None = None
        self._ba_n = 0

    # -- input ---------------------------------------------------------------------------
    def add_vehicle(self, vehicle: int, start_pose) -> None:
        """Register ``vehicle`` at ``start_pose = (x, y, theta)`` (m, m, rad; world frame)."""
        if not isinstance(vehicle, int) or isinstance(vehicle, bool) or not 0 <= vehicle < 2**20:
            raise InputError(f"vehicle id must be an integer in [0, 2^20), got {vehicle!r}")
        if vehicle in self.tracks:
            raise InputError(f"vehicle {vehicle} is already registered")
        p = np.asarray(start_pose, dtype=float).reshape(-1)
        if p.shape == (2,):
            p = np.r_[p, 0.0]
        xy = check_point(p[:2], "start position")
        th = check_angle(p[2], "start heading")
        self.tracks[vehicle] = _VehicleTrack(np.r_[xy, th])
        self._on_vehicle(vehicle)

    def _track(self, vehicle: int) -> _VehicleTrack:
        try:
            return self.tracks[vehicle]
        except KeyError:
            raise InputError(f"unknown vehicle {vehicle!r}; add_vehicle() it first") from None

    def add_odometry(self, vehicle: int, displacement, heading: float | None = None) -> int:
        """One motion step of ``vehicle``: world-frame ``displacement`` (m) and heading after it.

        ``heading`` defaults to the direction of the displacement (eq. 11). Returns the new
        pose index. A zero-length or non-finite step raises InputError.
        """
        tr = self._track(vehicle)
        d = check_point(displacement, "displacement")
        r = float(np.hypot(*d))
        if r < 1e-9:
            raise InputError(f"zero-length step for vehicle {vehicle}: {r:.3g} m")
        h = math.atan2(d[1], d[0]) if heading is None else check_angle(heading, "heading")
        tr.steps.append((d, h))
        prev = tr.poses[-1]
        tr.poses.append(np.r_[prev[:2] + d, h])
        self._on_odometry(vehicle, tr.last, d, h)
        return tr.last

    def add_bearing(self, vehicle: int, azimuth: float, *, frame: str = "world", sigma: float | None = None,
                    pose_index: int | None = None) -> BearingRecord:
        """A bearing (rad) taken at pose ``pose_index`` (default: latest) of ``vehicle``.

        ``frame``: "world" (azimuth from +x toward +y) or "body" (from the robot's heading).
        A bearing identical to one already at that pose is refused as a duplicate.
        """
        tr = self._track(vehicle)
        a = check_angle(azimuth, "azimuth")
        if frame not in ("world", "body"):
            raise InputError(f"bearing frame must be 'world' or 'body', got {frame!r}")
        s = self.config.bearing_std if sigma is None else float(sigma)
        if not (math.isfinite(s) and 0.0 < s < math.pi):
            raise InputError(f"bearing sigma must be in (0, pi) rad, got {sigma!r}")
        k = tr.last if pose_index is None else pose_index
        if not isinstance(k, int) or not 0 <= k <= tr.last:
            raise InputError(f"pose index {pose_index!r} out of range for vehicle {vehicle} (0..{tr.last})")
        rec = BearingRecord(vehicle, k, a, frame, s)
        recent = self.bearings.array[-64:]
        body = 1.0 if frame == "body" else 0.0
        if np.any((recent[:, 0] == vehicle) & (recent[:, 1] == k) & (recent[:, 2] == a) & (recent[:, 3] == body)):
            raise InputError(f"duplicate bearing {a:.6f} rad at pose {k} of vehicle {vehicle}")
        self._on_bearing(rec)
        self.bearings.append(rec)
        return rec

    # -- helpers -------------------------------------------------------------------------
    def world_azimuth(self, rec: BearingRecord) -> float:
        if rec.frame == "world":
            return rec.azimuth
        return wrap_angle(rec.azimuth + self.tracks[rec.vehicle].poses[rec.pose_index][2])

    def bearing_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (K, 2) of every bearing (latest pose estimates) and world azimuths (K,).

        Cached: only bearings appended in the last ``lag`` updates can sit on a pose the
        smoother still moves, so only those are re-gathered (vectorised); the rest keep
        their final values. O(lag) per call after the first.
        """
        n = len(self.bearings)
        if n == 0:
            return np.zeros((0, 2)), np.zeros(0)
        lag = getattr(self.config, "lag", 10)
        marks = self._update_marks
        fresh_from = marks[-lag - 1] if len(marks) > lag else 0
        start = min(fresh_from, self._ba_n)
        if self._ba_pos is None or len(self._ba_pos) < n:
            cap = max(64, n + int(GROWTH * n))
            pos, m = np.empty((cap, 2)), np.empty(cap)
            if self._ba_pos is not None:
                pos[:self._ba_n], m[:self._ba_n] = self._ba_pos[:self._ba_n], self._ba_m[:self._ba_n]
            self._ba_pos, self._ba_m = pos, m
        rows = self.bearings.array[start:n]
        az, body = rows[:, 2], rows[:, 3] > 0
        poses = self._poses_at(start, n)
        w = np.where(body, az + poses[:, 2], az)
        self._ba_pos[start:n] = poses[:, :2]
        self._ba_m[start:n] = np.pi - np.mod(np.pi - w, 2.0 * np.pi)
        self._ba_n = n
        return self._ba_pos[:n].copy(), self._ba_m[:n].copy()

    def pose(self, vehicle: int) -> np.ndarray:
        """Latest pose estimate (x, y, theta) of ``vehicle``."""
        return self._track(vehicle).poses[-1].copy()

    def observability(self) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        """Pseudo-linear estimate, its first-order covariance, and "" or why it is not usable.

        O(K); while no pose was added, the answer is reused until the bearings grow by
        more than 10 % (bearings from the same poses add no baseline), so a goniometer
        streaming at a standstill does not cost O(K) per update; and while every bearing
        is from one position, only the new ones are checked (a stationary goniometer
        never builds O(K) temporaries).
        """
        key = (sum(len(tr.poses) for tr in self.tracks.values()), len(self.bearings))
        cached = getattr(self, "_obs_cache", None)
        if cached is not None and cached[0][0] == key[0]:
            if cached[2] is not None and self._from_position(cached[0][1], cached[2]):
                # still all from one place: O(new bearings), no O(K) temporaries
                result = (None, None, _no_baseline(key[1]))
                self._obs_cache = (key, result, cached[2])
                return result
            if cached[2] is None and key[1] <= 1.1 * cached[0][1] + 1:
                return cached[1]
        result = self._observability()
        one = None
        if result[2].startswith("no baseline") and len(self.bearings):
            one = self._poses_at(0, 1)[0, :2]
        self._obs_cache = (key, result, one)
        return result

    def _poses_at(self, start: int, stop: int) -> np.ndarray:
        """Latest pose estimates (stop - start, 3) of bearings start..stop-1 (vectorised)."""
        rows = self.bearings.array[start:stop]
        veh, idx = rows[:, 0].astype(int), rows[:, 1].astype(int)
        out = np.empty((len(rows), 3))
        for v, tr in self.tracks.items():
            mask = veh == v
            if mask.any():
                out[mask] = tr.poses.array[idx[mask]]
        return out

    def _from_position(self, start: int, where: np.ndarray) -> bool:
        """True if every bearing from ``start`` on was taken at ``where`` (1 nm)."""
        for lo in range(start, len(self.bearings), 65536):   # bounded temporaries
            u = self._poses_at(lo, min(lo + 65536, len(self.bearings)))
            if np.max(np.hypot(u[:, 0] - where[0], u[:, 1] - where[1])) >= 1e-9:
                return False
        return True

    def _observability(self) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        u, m = self.bearing_arrays()
        if len(m) < 2:
            return None, None, f"need two bearings, have {len(m)}"
        if np.max(np.linalg.norm(u - u[0], axis=1)) < 1e-9:
            return None, None, _no_baseline(len(m))
        spread = angular_spread(m)
        if spread < self.config.min_spread:
            return None, None, (f"bearing spread {math.degrees(spread):.2f} deg < "
                                f"{math.degrees(self.config.min_spread):.2f} deg")
        try:
            x = pseudo_linear_estimate(u, m)
        except ObservabilityError as exc:
            return None, None, str(exc)
        ahead = np.sum((x - u) * np.stack([np.cos(m), np.sin(m)], axis=1), axis=1) > 0
        if ahead.mean() < 0.5:
            return x, None, "estimate lies behind the bearings"
        sigmas = self.bearings.array[:, 4]
        cov = uncertainty_covariance(x, u, m, self.config.motion, float(np.sqrt(np.mean(sigmas**2))))
        rng = float(np.linalg.norm(x - u[-1]))
        rel = math.sqrt(max(np.linalg.eigvalsh(cov)[-1], 0.0)) / max(rng, 1e-12)
        if not math.isfinite(rel) or rel > self.config.entry_rel_range_std:
            return x, cov, (f"range not yet resolved: std/range {rel:.2f} > "
                            f"{self.config.entry_rel_range_std:.2f}")
        return x, cov, ""

    # -- hooks ---------------------------------------------------------------------------
    def _on_vehicle(self, vehicle: int) -> None: ...
    def _on_odometry(self, vehicle: int, index: int, d: np.ndarray, heading: float) -> None: ...
    def _on_bearing(self, rec: BearingRecord) -> None: ...


class PseudoLinearEstimator(_EstimatorBase):
    """The paper's implicit regression (eq. 12) on dead-reckoned positions.

    The estimate is the pseudo-linear least-squares solution, its covariance the
    first-order ``U U^T`` (eq. 10) with random-walk position errors.
    """

    name = "implicit"

    def update(self) -> EstimateSnapshot:
        t0 = time.perf_counter()
        self.step += 1
        self._update_marks.append(len(self.bearings))
        x, cov, reason = self._observability()   # never cached: this *is* the estimate
        if x is not None and cov is None:
            u, m = self.bearing_arrays()
            sig = float(np.sqrt(np.mean(self.bearings.array[:, 4] ** 2)))
            cov = uncertainty_covariance(x, u, m, self.config.motion, sig)
        poses = {v: tuple(float(c) for c in tr.poses[-1]) for v, tr in self.tracks.items()}
        return EstimateSnapshot(self.step, x, cov, poses, reason == "", reason, len(self.bearings),
                                1e3 * (time.perf_counter() - t0))

    def joint_covariance(self, vehicle: int) -> np.ndarray | None:
        """(4, 4) covariance of (u_K, s): dead-reckoning random walk and U U^T, uncorrelated."""
        x, cov, _ = self.observability()
        if cov is None:
            return None
        tr = self._track(vehicle)
        q = np.zeros((2, 2))
        for d, h in tr.steps:
            q += self.config.motion.step_covariance(math.atan2(d[1], d[0]), float(np.hypot(*d)))
        j = np.zeros((4, 4))
        j[:2, :2] = q
        j[2:, 2:] = cov
        return j


class GraphEstimator(_EstimatorBase):
    """iSAM2 fixed-lag factor graph of robot poses and the source.

    Window: poses younger than ``lag`` updates are variables of an
    ``IncrementalFixedLagSmoother``; the source is re-stamped every update so it never
    leaves. Before a pose leaves the window its bearing factors are *archived*: removed
    from the window and kept as rows of the vehicle's :class:`BearingArchive`, one
    Gaussian factor on (source, the vehicle's oldest window pose) rebuilt at the current
    estimate every update; it keeps the correlation the random walk of the positions
    creates between archived bearings and the window (see :mod:`robustloc.graphs.archive`).
    The marginalised poses then carry only odometry (linear in the translations), so
    marginalisation bakes in no stale linearisation of the bearings. Per-update cost: the
    window's, plus O(K) vectorised numpy for the archive factor.
    """

    name = "graph"

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        super().__init__(config)
        self._smoother = self._new_smoother()
        self._tick = 0.0
        self._pending: list[tuple[object, tuple]] = []   # (factor, tag) not yet committed
        self._values = gtsam.Values()                    # pending initial values
        self._pending_from: int | None = 0                # before the source enters: bearings[0:] wait
        self._pending_on: dict[int, int] = {}             # pose key -> pending window bearings
        self._entered = False
        self._pose_tick: dict[int, float] = {}            # keys in the window -> insertion tick
        self._window: dict[int, list[tuple[BearingRecord, int]]] = {}  # pose key -> (rec, factor index)
        self._walks: dict[int, RandomWalk] = {}           # vehicle -> dead reckoning, S_k
        self._archives: dict[int, BearingArchive] = {}    # vehicle -> archived bearings
        self._chunks: dict[int, int] = {}                 # vehicle -> factor index of its archive factor
        self._source: np.ndarray | None = None
        self._source_cov: np.ndarray | None = None
        self.last_failure = ""
        self.failures = 0
        #: bearings the gate refused (kept in ``bearings``, never in the graph); their log indices
        self.outliers = 0
        self.outlier_indices: list[int] = []
        self._outlier_set: set[int] = set()
        self._gate_recent: collections.deque = collections.deque(maxlen=LOCKOUT_WINDOW)
        #: restarts from the records because the gate refused most new bearings (the
        #: estimate, not the data, was wrong)
        self.restarts = 0
        #: smoother rebuilds at a re-solved source (the incremental solution was stuck)
        self.resolves = 0
        self._entry_try: tuple | None = None      # (bearings, estimate, cov, reason) of the last entry test
        self._entry_mark = 0                      # bearings at the last entry test
        self._check_mark = 0                      # in-graph bearings at the last re-solve check
        self._gate_covs: dict[int, tuple[int, np.ndarray]] = {}   # vehicle -> (pose index, joint cov)
        self._source_prior: tuple[np.ndarray, float] | None = None

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.config.relinearize_threshold)
        p.relinearizeSkip = 1
        if self.config.optimizer == "dogleg":
            p.setOptimizationParams(gtsam.ISAM2DoglegParams())
        return gtsam.IncrementalFixedLagSmoother(float(self.config.lag), p)

    # -- factor construction -------------------------------------------------------------
    def _on_vehicle(self, vehicle: int) -> None:
        start = self.tracks[vehicle].poses[0]
        key = pose_key(vehicle, 0)
        c = self.config
        self._walks[vehicle] = RandomWalk(start[:2], c.start_position_std)
        self._archives[vehicle] = BearingArchive()
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([c.start_position_std, c.start_position_std,
                                                            c.start_heading_std]))
        self._pending.append((gtsam.PriorFactorPose2(key, gtsam.Pose2(*start), noise), ("prior",)))
        self._values.insert(key, gtsam.Pose2(*start))

    def _on_odometry(self, vehicle: int, index: int, d: np.ndarray, heading: float) -> None:
        a, b = pose_key(vehicle, index - 1), pose_key(vehicle, index)
        f = odometry_factor(a, b, d, heading, self.config.motion, self.config.odometry_heading_std)
        self._walks[vehicle].add_step(d, floored_step_covariance(self.config.motion, d))
        self._pending.append((f, ("odometry",)))
        self._values.insert(b, gtsam.Pose2(*self.tracks[vehicle].poses[index]))

    def _bearing_factor(self, rec: BearingRecord):
        key = pose_key(rec.vehicle, rec.pose_index)
        noise = bearing_noise(rec.sigma, self.config.robust_loss, self.config.robust_k)
        if rec.frame == "world":
            return azimuth_factor(key, SOURCE_KEY, rec.azimuth, rec.sigma, noise)
        return body_bearing_factor(key, SOURCE_KEY, rec.azimuth, rec.sigma, noise)

    def _gate_joint(self, vehicle: int, index: int) -> np.ndarray | None:
        """(4, 4) covariance of (u_index, s): the latest committed pose's joint marginal (one
        per vehicle and update) plus the commanded steps since, or None."""
        tr = self.tracks[vehicle]
        cached = self._gate_covs.get(vehicle)
        if cached is None:
            j = tr.last
            while j > 0 and pose_key(vehicle, j) not in self._pose_tick:
                j -= 1
            if pose_key(vehicle, j) not in self._pose_tick:
                return None
            try:
                full = self._smoother.getISAM2().jointMarginalCovariance(
                    gtsam.KeyVector([pose_key(vehicle, j), SOURCE_KEY])).fullMatrix()
            except RuntimeError:
                return None
            th = tr.poses[j][2]
            c, sn = math.cos(th), math.sin(th)
            t = np.zeros((4, 5))
            t[:2, :2] = [[c, -sn], [sn, c]]
            t[2:, 3:] = np.eye(2)
            cached = (j, t @ full @ t.T)
            self._gate_covs[vehicle] = cached
        j, joint = cached
        if index < j:
            return None
        joint = joint.copy()
        for d, _h in tr.steps[j:index]:
            joint[:2, :2] += self.config.motion.step_covariance(math.atan2(d[1], d[0]), float(np.hypot(*d)))
        return joint

    def _is_outlier(self, rec: BearingRecord) -> bool:
        """The gate: |predicted residual| > outlier_gate x its predicted std."""
        if self.config.outlier_gate <= 0 or self._source is None:
            return False
        pose = self.tracks[rec.vehicle].poses[rec.pose_index]
        m = self.world_azimuth(rec)
        e = wrap_angle(math.atan2(self._source[1] - pose[1], self._source[0] - pose[0]) - m)
        g = azimuth_gradient(self._source, pose[:2])
        var = rec.sigma**2 + (self.config.odometry_heading_std**2 if rec.frame == "body" else 0.0)
        joint = self._gate_joint(rec.vehicle, rec.pose_index)
        if joint is not None:
            h = np.r_[-g, g]
            var += float(h @ joint @ h)
        else:
            var += float(g @ self._source_cov @ g)
        return abs(e) > self.config.outlier_gate * math.sqrt(var)

    def _count_outlier(self, index: int) -> None:
        if index in self._outlier_set:    # re-gated after a rollback: counted once
            return
        self._outlier_set.add(index)
        self.outliers += 1
        self.outlier_indices.append(index)

    def _on_bearing(self, rec: BearingRecord) -> None:
        if not self._entered:
            return   # waits in the log (bearings[_pending_from:]) until the source enters
        refused = self._is_outlier(rec)
        self._gate_recent.append(refused)
        if refused:
            self._count_outlier(len(self.bearings))
            return
        key = pose_key(rec.vehicle, rec.pose_index)
        in_window = len(self._window.get(key, ())) + self._pending_on.get(key, 0)
        if self._stays_in_window(key, self._tick + 1.0) and in_window < MAX_WINDOW_BEARINGS_PER_POSE:
            self._pending.append((self._bearing_factor(rec), ("bearing", rec)))
            self._pending_on[key] = self._pending_on.get(key, 0) + 1
        else:  # its pose already left the window: straight into the archive
            self._archive_record(rec)

    def _stays_in_window(self, key: int, tick: float) -> bool:
        """True when pose ``key`` is still in the window after the update at ``tick`` (a
        bearing on a pose about to leave goes straight to the archive instead)."""
        if self._values.exists(key):
            return True
        t = self._pose_tick.get(key)
        return t is not None and t > tick - self.config.lag + 1.0

    # -- archive -------------------------------------------------------------------------
    def _archive_record(self, rec: BearingRecord) -> None:
        var = rec.sigma**2 + (self.config.odometry_heading_std**2 if rec.frame == "body" else 0.0)
        self._archives[rec.vehicle].add(self._walks[rec.vehicle], rec.pose_index, self.world_azimuth(rec), math.sqrt(var))

    def _anchors(self) -> dict[int, int]:
        """Each vehicle's oldest pose in the window after this update (window keys and
        pending values)."""
        out: dict[int, int] = {}
        keys = list(self._pose_tick) + list(self._values.keys())
        mask = (1 << 32) - 1
        for key in keys:
            idx = gtsam.Symbol(key).index()
            v, i = idx >> 32, idx & mask
            if i < out.get(v, 1 << 62):
                out[v] = i
        return out

    def _archive_factors(self, source: np.ndarray, values: gtsam.Values | None = None) -> list[tuple[int, object]]:
        """(vehicle, factor) of every non-empty archive at ``source`` and its anchor's
        current estimate (from ``values`` when the anchor is new, else the smoother)."""
        out = []
        anchors = self._anchors()
        for v, arc in self._archives.items():
            if not len(arc) or v not in anchors:
                continue
            a = anchors[v]
            key = pose_key(v, a)
            if values is not None and values.exists(key):
                p = values.atPose2(key)
            elif self._values.exists(key):
                p = self._values.atPose2(key)
            else:
                p = self._smoother.calculateEstimatePose2(key)
            pose = np.array([p.x(), p.y(), p.theta()])
            out.append((v, arc.factor(self._walks[v], a, pose, source, SOURCE_KEY, key,
                                      self.config.robust_loss, self.config.robust_k)))
        return out

    def _archive_leaving(self, removals: list[int]) -> bool:
        """Move bearings of poses about to leave the window into the archive."""
        horizon = self._tick - self.config.lag + 1.0
        leaving = [k for k, t in self._pose_tick.items() if t <= horizon]
        changed = False
        for key in leaving:
            entries = self._window.pop(key, [])
            if entries:
                for rec, idx in entries:
                    self._archive_record(rec)
                    removals.append(idx)
                changed = True
            del self._pose_tick[key]
        return changed

    # -- update --------------------------------------------------------------------------
    def update(self) -> EstimateSnapshot:
        """Flush pending factors into iSAM2 and return the new estimate."""
        t0 = time.perf_counter()
        self.step += 1
        self._update_marks.append(len(self.bearings))
        self._tick += 1.0
        reason = failure = ""
        entering = False
        entry = None
        if not self._entered:
            entry = self._entry_test()
            reason = entry[2]
            entering = reason == ""
        try:
            self._commit(entering, entry[0] if entering else None, entry[3] if entering else ())
            if self._entered and sum(self._gate_recent) >= LOCKOUT_REFUSED:
                log.warning("the gate refused %d of the last %d bearings: restarting from the records",
                            sum(self._gate_recent), len(self._gate_recent))
                self.restarts += 1
                self._rollback()
                entry = self._entry_test()
                reason = entry[2]
                if reason == "":
                    self._commit(True, entry[0], entry[3])
            if self._entered:
                self._check_stuck()
        except EstimationError as exc:
            failure = str(exc)
            self.failures += 1
            self.last_failure = failure
            log.warning("estimator update failed, rolled back: %s", failure)
            self._rollback()
            reason = failure
        return self._snapshot(reason, failure, 1e3 * (time.perf_counter() - t0))

    def _entry_test(self) -> tuple[np.ndarray | None, np.ndarray | None, str, tuple]:
        """(estimate, cov, reason, outlier indices) of the source before it enters.

        The pseudo-linear checks (two bearings, a baseline, angular spread) first; then the
        source-only maximum likelihood from range hypotheses (:func:`solve_source`, poses at
        dead reckoning, the configured robust loss), whose fixed-pose covariance must have
        std/range below ``entry_rel_range_std``: the pseudo-linear estimate's short-range
        bias cannot pass it. Re-run only when the bearings have grown by
        ``resolve_growth`` (amortised O(1) a bearing); otherwise the last answer stands.
        """
        x, cov, reason = self.observability()
        if reason and not (reason.startswith("range not yet resolved") or reason.startswith("estimate lies behind")):
            self._entry_try = None
            return x, cov, reason, ()
        n = len(self.bearings)
        if self._entry_try is not None and n - self._entry_mark < max(1.0, self.config.resolve_growth * self._entry_mark):
            t = self._entry_try
            return t[1], t[2], t[3] or "awaiting more bearings", ()
        self._entry_mark = n
        u, m = self.bearing_arrays()
        rows = self.bearings.array
        sig = np.sqrt(rows[:, 4] ** 2 + np.where(rows[:, 3] > 0, self.config.odometry_heading_std**2, 0.0))
        c = self.config
        try:
            starts = tuple(p for p in (x, self._entry_try[1] if self._entry_try else None) if p is not None)
            sol = solve_source(u, m, sig, c.robust_loss, c.robust_k, extra=starts, refine=2)
        except ObservabilityError as exc:
            self._entry_try = (n, x, cov, str(exc))
            return x, cov, str(exc), ()
        gated = np.abs(sol.z) > c.outlier_gate if c.outlier_gate > 0 else np.zeros(n, dtype=bool)
        keep = ~gated
        d = sol.source - u[keep]
        ahead = np.sum(d * np.stack([np.cos(m[keep]), np.sin(m[keep])], axis=1), axis=1) > 0
        try:
            cov_ml = np.linalg.inv(sol.info)
        except np.linalg.LinAlgError:
            cov_ml = None
        rng = float(np.linalg.norm(sol.source - u[-1]))
        lam = np.linalg.eigvalsh(cov_ml)[-1] if cov_ml is not None else math.inf
        rel = math.sqrt(lam) / max(rng, 1e-12) if lam >= 0 else math.inf
        if keep.sum() < MIN_ENTRY_BEARINGS:
            why = f"need {MIN_ENTRY_BEARINGS} bearings that agree to enter the source, have {int(keep.sum())}"
        elif ahead.mean() < 0.5:
            why = "estimate lies behind the bearings"
        elif not (math.isfinite(rel) and rel <= c.entry_rel_range_std):
            why = f"range not yet resolved: std/range {rel:.2f} > {c.entry_rel_range_std:.2f}"
        else:
            # the range must be bounded on both sides: chi^2 at (1 +- entry_rel_range_std)
            # times the range (from the latest position) at least ENTRY_CHI2 above the optimum
            f = (1.0 + 2.0 * c.entry_rel_range_std, 1.0 / (1.0 + 2.0 * c.entry_rel_range_std))
            prof = range_profile(u[keep], m[keep], sig[keep], u[-1], sol.source, f, c.robust_loss, c.robust_k)
            rise = float(np.min(prof) - source_chi2(sol.source, u[keep], m[keep], sig[keep], c.robust_loss,
                                                    c.robust_k))
            why = "" if rise >= ENTRY_CHI2 else (f"range not yet resolved: chi2 rises {rise:.2f} < {ENTRY_CHI2:g} "
                                                 f"at x{f[0]:.2f} / x{f[1]:.2f} of the range")
        self._entry_try = (n, sol.source, cov_ml, why)
        return sol.source, cov_ml, why, tuple(int(i) for i in np.flatnonzero(gated))

    def _commit(self, entering: bool, initial: np.ndarray | None, gated: tuple = ()) -> None:
        graph = gtsam.NonlinearFactorGraph()
        tags: list[tuple] = []
        removals: list[int] = []
        stamps: dict[int, float] = {k: self._tick for k in self._values.keys()}
        # each vehicle's latest pose stays in the window while it is the latest (a vehicle
        # standing still while others move must not have its current pose marginalised)
        latest = [pose_key(v, tr.last) for v, tr in self.tracks.items()]
        for key in latest:
            if key in self._pose_tick:
                stamps[key] = self._tick
        values = gtsam.Values(self._values)
        for f, tag in self._pending:
            if f is not None:
                graph.add(f)
                tags.append(tag)
        if entering:
            x0 = np.asarray(initial, dtype=float)
            values.insert(SOURCE_KEY, x0)
            if self.config.source_prior_scale > 0:
                rho = min(float(np.linalg.norm(x0 - tr.poses[-1][:2])) for tr in self.tracks.values())
                sigma = self.config.source_prior_scale * max(rho, 1e-9)
                self._source_prior = (x0.copy(), sigma)
                graph.add(gtsam.PriorFactorPoint2(SOURCE_KEY, x0, gtsam.noiseModel.Isotropic.Sigma(2, sigma)))
                tags.append(("source-prior",))
            per_pose: dict[int, int] = {}
            skip = set(gated)
            first = self._pending_from or 0
            for i, rec in enumerate(self.bearings[first:], start=first):
                if i in skip:
                    continue
                key = pose_key(rec.vehicle, rec.pose_index)
                # the same cap as for later bearings: a robot that streamed bearings from
                # one place before the source was observable must not bring thousands of
                # factors into the window (each relinearised with the source)
                if self._stays_in_window(key, self._tick) and per_pose.get(key, 0) < MAX_WINDOW_BEARINGS_PER_POSE:
                    per_pose[key] = per_pose.get(key, 0) + 1
                    graph.add(self._bearing_factor(rec))
                    tags.append(("bearing", rec))
                else:
                    self._archive_record(rec)
        if self._entered or entering:
            stamps[SOURCE_KEY] = self._tick
            self._archive_leaving(removals)
        else:  # no bearing factors yet: poses leaving the window just leave the bookkeeping
            horizon = self._tick - self.config.lag + 1.0
            for k in [k for k, t in self._pose_tick.items() if t <= horizon]:
                del self._pose_tick[k]
        if self._entered or entering:
            # the archive factors move with the anchors: rebuilt at the current estimate
            s_now = self._source if self._source is not None else np.asarray(initial, dtype=float)
            for v, f in self._archive_factors(s_now, values):
                if v in self._chunks:
                    removals.append(self._chunks[v])
                graph.add(f)
                tags.append(("chunk", v))
        try:
            self._smoother.update(graph, values, stamps, removals)
            result = self._smoother.getISAM2Result()
            indices = list(result.getNewFactorsIndices())
        except RuntimeError as exc:
            msg = str(exc)
            mt = re.search(r"variable\s+(\d+)", msg)
            var = describe_key(int(mt.group(1))) if mt else None
            first = msg.strip().splitlines()[0] if msg.strip() else type(exc).__name__
            raise EstimationError(f"GTSAM: {first}" + (f" (near {var})" if var else ""), variable=var) from exc
        # bookkeeping only after GTSAM accepted the update
        for key in latest:
            if key in self._pose_tick:
                self._pose_tick[key] = self._tick
        for k in self._values.keys():
            self._pose_tick[k] = self._tick
        for tag, idx in zip(tags, indices):
            if tag[0] == "bearing":
                rec = tag[1]
                self._window.setdefault(pose_key(rec.vehicle, rec.pose_index), []).append((rec, idx))
            elif tag[0] == "chunk":
                self._chunks[tag[1]] = idx
        self._pending_on = {}
        self._pending, self._values = [], gtsam.Values()
        if entering:
            self._entered = True
            self._pending_from = None
            for i in gated:
                self._count_outlier(i)
        self._gate_covs = {}
        self._refresh_estimates()
        if self._entered:
            self._source = np.asarray(self._smoother.calculateEstimatePoint2(SOURCE_KEY), dtype=float).copy()
            self._source_cov = np.asarray(self._smoother.marginalCovariance(SOURCE_KEY), dtype=float).copy()

    # -- re-solve ------------------------------------------------------------------------
    def _graph_bearings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every bearing in the graph as (u (K, 2), world azimuth (K,), sigma (K,)): the
        archive's rows (poses fixed, effective sigmas) and the window's at their estimates."""
        parts_u, parts_m, parts_s = [], [], []
        for arc in self._archives.values():
            if len(arc) and arc.last is not None:
                parts_u.append(arc.last[0])
                parts_m.append(arc.last[1])
                parts_s.append(arc.last[2])
        recs = [rec for entries in self._window.values() for rec, _idx in entries]
        if recs:
            parts_u.append(np.array([self.tracks[r.vehicle].poses[r.pose_index][:2] for r in recs]))
            parts_m.append(np.array([self.world_azimuth(r) for r in recs]))
            parts_s.append(np.array([math.sqrt(r.sigma**2 + (self.config.odometry_heading_std**2
                                                            if r.frame == "body" else 0.0)) for r in recs]))
        if not parts_m:
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0)
        return np.concatenate(parts_u), np.concatenate(parts_m), np.concatenate(parts_s)

    def _check_stuck(self) -> None:
        """Re-solve the source from range hypotheses (poses held at their estimates) each
        time the bearings in the graph have grown by ``resolve_growth``; when that lowers
        their chi^2 by more than ``resolve_chi2``, rebuild the smoother there. Amortised
        O(1) a bearing; a rebuild is O(window + archive)."""
        c = self.config
        n = self.archived_bearings + sum(len(v) for v in self._window.values())
        if n - self._check_mark < max(1.0, c.resolve_growth * self._check_mark):
            return
        self._check_mark = n
        self._refresh_estimates(full=True)
        u, m, sig = self._graph_bearings()
        if len(m) < 2:
            return
        try:
            sol = solve_source(u, m, sig, c.robust_loss, c.robust_k, extra=(self._source,))
        except ObservabilityError:
            return
        now = float(source_chi2(self._source, u, m, sig, c.robust_loss, c.robust_k))
        if now - sol.chi2 > c.resolve_chi2:
            log.info("source re-solved: chi2 %.1f -> %.1f; rebuilding the smoother", now, sol.chi2)
            self._rebuild(sol.source)
            self.resolves += 1

    def _window_prior(self, vehicle: int, index: int) -> gtsam.PriorFactorPose2:
        """Prior on pose ``index`` equal to what the marginalised older poses leave on it:
        start prior plus the odometry up to it (dead reckoning, random-walk covariance
        ``S = Sigma_start + sum_i Q_i``; heading from its own step). Exact in the world-frame
        translation, since archived bearings do not touch the poses."""
        c = self.config
        tr = self.tracks[vehicle]
        start = tr.start
        cov = np.zeros((3, 3))
        cov[:2, :2] = np.eye(2) * c.start_position_std**2
        pose = start.copy()
        if index > 0:
            d = np.array([st[0] for st in tr.steps[:index]], dtype=float)
            pose[:2] = start[:2] + d.sum(axis=0)
            pose[2] = tr.steps[index - 1][1]
            q = c.motion.step_covariance(np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1]))
            cov[:2, :2] += q.sum(axis=0)
            cov[2, 2] = c.odometry_heading_std**2
        else:
            cov[2, 2] = c.start_heading_std**2
        cth, sth = math.cos(pose[2]), math.sin(pose[2])
        r = np.array([[cth, -sth], [sth, cth]])
        cov[:2, :2] = r.T @ cov[:2, :2] @ r          # Pose2 tangent is body-frame
        cov[:2, :2] += np.eye(2) * 1e-18
        return gtsam.PriorFactorPose2(pose_key(vehicle, index), gtsam.Pose2(*pose),
                                      gtsam.noiseModel.Gaussian.Covariance(cov))

    def _rebuild(self, source: np.ndarray) -> None:
        """A new smoother holding the same information at ``source``: per vehicle the prior
        of :meth:`_window_prior` on its oldest window pose, the window's odometry and
        bearings, and the archive as one linear chunk at ``source``. Window poses keep
        their insertion ticks, so they leave the window when they would have."""
        c = self.config
        smoother = self._new_smoother()
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps: dict[int, float] = {}
        tags: list[tuple] = []
        for v, tr in self.tracks.items():
            idx = [k for k in range(tr.last + 1) if pose_key(v, k) in self._pose_tick]
            if not idx:
                continue
            first = idx[0]
            graph.add(self._window_prior(v, first))
            tags.append(("prior",))
            for k in range(first, tr.last + 1):
                key = pose_key(v, k)
                values.insert(key, gtsam.Pose2(*tr.poses[k]))
                stamps[key] = self._pose_tick.get(key, self._tick)
                if k > first:
                    d, h = tr.steps[k - 1]
                    graph.add(odometry_factor(pose_key(v, k - 1), key, d, h, c.motion, c.odometry_heading_std))
                    tags.append(("odometry",))
        values.insert(SOURCE_KEY, np.asarray(source, dtype=float))
        stamps[SOURCE_KEY] = self._tick
        if self._source_prior is not None and c.source_prior_scale > 0:
            graph.add(gtsam.PriorFactorPoint2(SOURCE_KEY, self._source_prior[0],
                                              gtsam.noiseModel.Isotropic.Sigma(2, self._source_prior[1])))
            tags.append(("source-prior",))
        for key, entries in self._window.items():
            for rec, _idx in entries:
                graph.add(self._bearing_factor(rec))
                tags.append(("bearing", rec))
        s0 = np.asarray(source, dtype=float)
        for v, f in self._archive_factors(s0, values):
            graph.add(f)
            tags.append(("chunk", v))
        try:
            smoother.update(graph, values, stamps)
            indices = list(smoother.getISAM2Result().getNewFactorsIndices())
        except RuntimeError as exc:
            log.warning("rebuild at the re-solved source failed (%s); keeping the incremental solution",
                        str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__)
            return
        self._smoother = smoother
        self._chunks = {}
        window: dict[int, list] = {}
        for tag, i in zip(tags, indices):
            if tag[0] == "bearing":
                rec = tag[1]
                window.setdefault(pose_key(rec.vehicle, rec.pose_index), []).append((rec, i))
            elif tag[0] == "chunk":
                self._chunks[tag[1]] = i
        self._window = window
        self._refresh_estimates(full=True)
        self._source = np.asarray(self._smoother.calculateEstimatePoint2(SOURCE_KEY), dtype=float).copy()
        self._source_cov = np.asarray(self._smoother.marginalCovariance(SOURCE_KEY), dtype=float).copy()
        self._gate_covs = {}

    def _rollback(self) -> None:
        """Rebuild a working smoother from the records after GTSAM refused an update.

        Window poses are re-added from their estimates (on each vehicle's oldest window
        pose the exact marginal of the older chain, :meth:`_window_prior`, then the
        odometry); every bearing is kept in the records (nothing accepted is lost) and goes
        back to the pending list with the source out of the graph, so they re-enter
        through the entry test, the gate's earlier verdicts forgotten.
        """
        c = self.config
        self._smoother = self._new_smoother()
        self._pending, self._values = [], gtsam.Values()
        self._window, self._pose_tick = {}, {}
        self._archives = {v: BearingArchive() for v in self.tracks}
        self._chunks = {}
        self._pending_on = {}
        self._entered = False
        self._source = self._source_cov = None
        self._pending_from = 0
        self._outlier_set, self.outlier_indices, self.outliers = set(), [], 0
        self._gate_recent.clear()
        self._entry_try, self._entry_mark, self._check_mark = None, 0, 0
        self._source_prior = None
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        lo = max(0, int(self.config.lag) - 2)
        for v, tr in self.tracks.items():
            first = max(0, tr.last - lo)
            key = pose_key(v, first)
            graph.add(self._window_prior(v, first))
            values.insert(key, gtsam.Pose2(*tr.poses[first]))
            for k in range(first + 1, tr.last + 1):
                d, h = tr.steps[k - 1]
                graph.add(odometry_factor(pose_key(v, k - 1), pose_key(v, k), d, h, c.motion,
                                          c.odometry_heading_std))
                values.insert(pose_key(v, k), gtsam.Pose2(*tr.poses[k]))
        stamps = {k: self._tick for k in values.keys()}
        try:
            self._smoother.update(graph, values, stamps)
        except RuntimeError as exc:  # the odometry alone is ill-posed: keep only the latest poses
            log.warning("rebuilding the window failed (%s); restarting from each vehicle's latest pose",
                        str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__)
            self._smoother = self._new_smoother()
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            for v, tr in self.tracks.items():
                key = pose_key(v, tr.last)
                graph.add(self._window_prior(v, tr.last))
                values.insert(key, gtsam.Pose2(*tr.poses[tr.last]))
            stamps = {k: self._tick for k in values.keys()}
            self._smoother.update(graph, values, stamps)
        for k in values.keys():
            self._pose_tick[k] = self._tick
        self._refresh_estimates(full=True)

    def _refresh_estimates(self, full: bool = False) -> None:
        """Copy pose estimates out of iSAM2: each vehicle's latest pose every update, and
        the whole window when ``full`` or when a pose is about to leave it (its final
        estimate is the one the archive and the planner keep)."""
        horizon = self._tick - self.config.lag + 2.0
        for v, tr in self.tracks.items():
            for k in range(tr.last, -1, -1):
                key = pose_key(v, k)
                t = self._pose_tick.get(key)
                if t is None:
                    break
                if full or k == tr.last or t <= horizon:
                    p = self._smoother.calculateEstimatePose2(key)
                    tr.poses[k] = np.array([p.x(), p.y(), p.theta()])

    def _snapshot(self, reason: str, failure: str, ms: float) -> EstimateSnapshot:
        poses = {v: tuple(float(c) for c in tr.poses[-1]) for v, tr in self.tracks.items()}
        if self._entered and self._source is not None:
            return EstimateSnapshot(self.step, self._source.copy(), self._source_cov.copy(), poses, True, "",
                                    len(self.bearings), ms, failure)
        x, cov, why = self.observability()   # before entry: the pseudo-linear estimate, as planned on
        return EstimateSnapshot(self.step, x, cov, poses, False, reason or why, len(self.bearings), ms, failure)

    # -- queries -------------------------------------------------------------------------
    @property
    def observable(self) -> bool:
        return self._entered

    @property
    def archived_bearings(self) -> int:
        return sum(len(a) for a in self._archives.values())

    def joint_covariance(self, vehicle: int) -> np.ndarray | None:
        """(4, 4) joint covariance of (u_K, s) in the world frame, from iSAM2.

        ``u_K`` is the translation of the vehicle's latest committed pose; GTSAM's Pose2
        covariance is in the body tangent frame, so its translation block is rotated into
        the world frame. None while the source is not in the graph.
        """
        if not self._entered:
            return None
        tr = self._track(vehicle)
        key = pose_key(vehicle, tr.last)
        if key not in self._pose_tick:
            return None
        full = self._smoother.getISAM2().jointMarginalCovariance(gtsam.KeyVector([key, SOURCE_KEY])).fullMatrix()
        th = tr.poses[tr.last][2]
        c, s = math.cos(th), math.sin(th)
        t = np.zeros((4, 5))
        t[:2, :2] = [[c, -s], [s, c]]
        t[2:, 3:] = np.eye(2)
        return t @ full @ t.T

    def source_estimate(self) -> np.ndarray:
        """The source estimate (2,), or ObservabilityError saying why there is none yet."""
        if not self._entered or self._source is None:
            _x, _c, why = self.observability()
            raise ObservabilityError(f"source not yet observable: {why or 'awaiting update()'}")
        return self._source.copy()


def make_estimator(kind: str, config: EstimatorConfig | None = None):
    """``"graph"`` -> :class:`GraphEstimator`, ``"implicit"`` -> :class:`PseudoLinearEstimator`."""
    if kind == "graph":
        return GraphEstimator(config)
    if kind == "implicit":
        return PseudoLinearEstimator(config)
    raise InputError(f"unknown estimator {kind!r}: use 'graph' or 'implicit'")
