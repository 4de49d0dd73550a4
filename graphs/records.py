"""What the estimators share: their configuration, records and input checks.

:class:`EstimatorConfig` (noise model and policy), the records of what was accepted
(:class:`BearingRecord`, :class:`BearingLog`, each vehicle's track of poses and steps),
the :class:`EstimateSnapshot` an update returns, and :class:`EstimatorBase`: vehicles,
odometry and bearings in, validated (InputError, nothing changed), the bearing arrays and
the pseudo-linear observability test both estimators of :mod:`robustloc.graphs.estimator`
build on.
"""

from __future__ import annotations

import collections
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from robustloc.errors import InputError, ObservabilityError
from robustloc.graphs.archive import Rows
from robustloc.graphs.criteria import angular_spread, pseudo_linear_estimate, uncertainty_covariance
from robustloc.graphs.factors import ODOMETRY_STD_FLOOR, ROBUST_LOSSES
from robustloc.graphs.models import MotionNoise, azimuth, check_angle, check_point, wrap_angle
from robustloc.graphs.variance import VarianceTest, bearing_variance_test


#: what the published source covariance is (EstimatorConfig.covariance_scale)
COVARIANCE_SCALES = ("model", "residual")
#: the bearings' variance test is re-read when they have grown by this much (relative)
#: since it was last read: amortised O(1) a bearing (it is O(K))
VARIANCE_REFRESH_GROWTH = 0.1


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
    lag: int = 5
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
    covariance_scale: str = "model"

    def __post_init__(self) -> None:
        for name in ("bearing_std", "start_position_std", "start_heading_std", "entry_rel_range_std",
                     "relinearize_threshold"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"EstimatorConfig.{name} must be a finite positive number, got {v!r}")
        if self.bearing_std > BEARING_STD_MAX:
            raise InputError(f"EstimatorConfig.bearing_std must be at most pi/4 rad, got {self.bearing_std!r}")
        if self.heading_std is not None and not (math.isfinite(self.heading_std) and self.heading_std > 0):
            raise InputError(f"EstimatorConfig.heading_std must be positive, got {self.heading_std!r}")
        if not (isinstance(self.lag, int) and self.lag >= 3):
            raise InputError(f"EstimatorConfig.lag must be an integer >= 3 (with 2 a vehicle standing still would lose its latest pose), got {self.lag!r}")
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
        if self.covariance_scale not in COVARIANCE_SCALES:
            raise InputError(f"EstimatorConfig.covariance_scale must be one of {', '.join(COVARIANCE_SCALES)}, "
                             f"got {self.covariance_scale!r}")
        if not (math.isfinite(self.min_spread) and 0 <= self.min_spread < math.pi):
            raise InputError(f"EstimatorConfig.min_spread must be in [0, pi), got {self.min_spread!r}")

    @functools.cached_property      # once (read by every odometry step); the config stays immutable
    def odometry_heading_std(self) -> float:
        return self.heading_std if self.heading_std is not None else max(self.motion.heading_std, ODOMETRY_STD_FLOOR)


#: least bearing std the estimators model (rad; 0.2 arcsec, below any goniometer): a
#: bearing claimed more precise is taken at this std, which keeps its information (1 /
#: sigma^2) within what iSAM2's Cholesky factors beside the odometry's std floor
#: (factors.ODOMETRY_STD_FLOOR)
BEARING_STD_FLOOR = 1e-6


def model_floors(bearing_std: float, motion: MotionNoise, step: float,
                 start_position_std: float = EstimatorConfig.start_position_std,
                 start_heading_std: float = EstimatorConfig.start_heading_std) -> tuple[str, ...]:
    """The floors the estimators apply to a mission model with this noise (bearing std, rad;
    one step of ``step`` m under ``motion``), one sentence each; () when none binds (the
    model is then the mission's own, Gaussian-equivalent). The floors (docs/estimator.md):
    BEARING_STD_FLOOR on a bearing's std; ODOMETRY_STD_FLOOR on a step's along- and
    cross-track std (m; factors.floored_odometry_covariance) and on the heading's std (rad);
    and, whenever another binds, the start
    priors ``start_position_std`` (m) and ``start_heading_std`` (rad) on a start the truth
    knows exactly, which are then no longer negligible beside the rest."""
    out = []
    if bearing_std < BEARING_STD_FLOOR:
        out.append(f"bearing std {bearing_std:.3g} rad modelled as {BEARING_STD_FLOOR:g} rad (BEARING_STD_FLOOR)")
    for what, v, unit in (("step-length std", step * motion.along_rel_std, "m"),
                          ("cross-track step std", step * motion.cross_rel_std, "m"),
                          ("heading std", motion.heading_std, "rad")):
        if v < ODOMETRY_STD_FLOOR:
            out.append(f"{what} {v:.3g} {unit} modelled as {ODOMETRY_STD_FLOOR:g} {unit} per step (ODOMETRY_STD_FLOOR)")
    if out:
        out.append(f"start position known to {start_position_std:g} m (EstimatorConfig.start_position_std; "
                   f"the truth's start is exact)")
        out.append(f"start heading known to {math.degrees(start_heading_std):.3g} deg "
                   f"(EstimatorConfig.start_heading_std; the truth's start is exact)")
    return tuple(out)


#: widest bearing std the estimators model (rad, 45 deg): wider, a Gaussian on the circle is
#: nearly uniform yet still "prefers" some directions, and noise alone can place an
#: "observable" source among the robot's own positions (paper-2016 with bearings uniform
#: within +-180 deg, std 104 deg: 4 runs of 12; +-150 deg: 1 of 12; +-103.9 deg, std 60 deg:
#: 1 of 72; none of 48 at +-90 or +-100 deg)
BEARING_STD_MAX = math.pi / 4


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
    cov_known: False when ``source_cov`` is only a planning figure, not the estimate's
    uncertainty (the implicit estimator's U U^T before its range is bounded at 1 sigma).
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
    cov_known: bool = True

    @property
    def known_cov(self) -> np.ndarray | None:
        """``source_cov`` when it is known (present, finite, ``cov_known``), else None: before
        the source enters, the graph's is infinite until its range is bounded, and the
        implicit estimator's U U^T is no uncertainty until its range is bounded at 1 sigma."""
        c = self.source_cov
        return c if self.cov_known and c is not None and np.all(np.isfinite(c)) else None


def _no_baseline(n: int) -> str:
    return f"no baseline: all {n} bearings from one position"


class _RowLog:
    """Records as rows of one growable float array (:class:`Rows`, its older rows in
    ``store`` when given), ``WIDTH`` columns; indexing, slicing and iteration give the
    records :meth:`_item` builds on demand."""

    WIDTH = 0

    def __init__(self, store=None) -> None:
        self._rows = Rows.empty(self.WIDTH, store)

    @property
    def array(self) -> np.ndarray:
        """Every row (read back from the store when some left memory: O(n))."""
        return self._rows.array

    @property
    def rows(self) -> Rows:
        """The rows themselves: indexing the recent ones is O(1)."""
        return self._rows

    def __len__(self) -> int:
        return len(self._rows)

    @staticmethod
    def _item(row):
        raise NotImplementedError

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self._item(r) for r in self._rows[k]]
        return self._item(self._rows[k])

    def __iter__(self):
        return (self._item(r) for r in self.array)


class BearingLog(_RowLog):
    """Every accepted bearing, stored compactly as rows (vehicle, pose index, azimuth,
    body?, sigma): 40 bytes a bearing instead of a Python object, so a service taking
    thousands of bearings a second for hours keeps a bounded per-bearing cost. Indexing
    and iteration give :class:`BearingRecord` objects built on demand."""

    #: rows: vehicle, pose index, azimuth (rad), 1.0 if body frame, sigma (rad)
    WIDTH = 5
    #: a bearing equal (vehicle, pose, azimuth, frame) to one of the last RECENT is a duplicate
    RECENT = 64

    def __init__(self, store=None) -> None:
        super().__init__(store)
        self._own: dict[int, list[int]] = {}    # vehicle -> [first, latest] bearing index
        # the last RECENT bearings' (vehicle, pose index, azimuth, body?) and how many of
        # them have each: the duplicate test in O(1), without reading rows back
        self._recent: collections.deque = collections.deque()
        self._recent_count: dict[tuple, int] = {}

    def append(self, rec: BearingRecord) -> None:
        k = len(self)
        body = rec.frame == "body"
        self._rows.append((rec.vehicle, rec.pose_index, rec.azimuth, 1.0 if body else 0.0, rec.sigma))
        self._own.setdefault(rec.vehicle, [k, k])[1] = k    # after the row is in (a spill may fail)
        key = (rec.vehicle, rec.pose_index, rec.azimuth, body)
        self._recent.append(key)
        self._recent_count[key] = self._recent_count.get(key, 0) + 1
        if len(self._recent) > self.RECENT:
            old = self._recent.popleft()
            left = self._recent_count[old] - 1
            if left:
                self._recent_count[old] = left
            else:
                del self._recent_count[old]

    def recent_duplicate(self, vehicle: int, pose_index: int, azimuth: float, body: bool) -> bool:
        """True if one of the last RECENT bearings has this vehicle, pose, azimuth and frame."""
        return (vehicle, pose_index, azimuth, body) in self._recent_count

    def own(self, vehicle: int) -> tuple[int | None, int | None]:
        """Indices of ``vehicle``'s first and latest bearing, or (None, None); O(1)."""
        got = self._own.get(vehicle)
        return (None, None) if got is None else (got[0], got[1])

    @staticmethod
    def _item(row) -> BearingRecord:
        return BearingRecord(int(row[0]), int(row[1]), float(row[2]), "body" if row[3] > 0 else "world", float(row[4]))


class StepLog(_RowLog):
    """Every odometry step of a vehicle as rows (dx, dy, heading): 24 bytes a step in one
    growable array instead of a tuple of an ndarray and a float (about 200 bytes).
    Indexing gives ``(displacement (2,), heading)``, a slice a list of them, as before."""

    #: rows: displacement x, y (m, world), heading after the step (rad)
    WIDTH = 3

    def append(self, d: np.ndarray, heading: float) -> None:
        self._rows.append((d[0], d[1], heading))

    @staticmethod
    def _item(row) -> tuple[np.ndarray, float]:
        return row[:2].copy(), float(row[2])


class VehicleTrack:
    def __init__(self, start: np.ndarray, store=None) -> None:
        self.start = np.array(start, dtype=float)   # the pose given to add_vehicle
        self.poses = Rows(start, store)   # latest estimate of each pose (x, y, theta)
        self.steps = StepLog(store)       # (displacement, heading) per step

    @property
    def last(self) -> int:
        return len(self.poses) - 1


class EstimatorBase:
    """Records shared by both estimators: vehicles, odometry, bearings; input checks.

    ``store``: where the records' older rows go (a :class:`Rows` store factory; the
    service's is :func:`robustloc.service.history.spill_beside`), so that a long mission's
    history leaves memory; None keeps every row in memory. Either way the estimates are
    the same: the rows read back are the rows written."""

    def __init__(self, config: EstimatorConfig | None = None, store=None) -> None:
        self.config = config or EstimatorConfig()
        self.store = store
        self.tracks: dict[int, VehicleTrack] = {}
        self.bearings = BearingLog(store)
        self.step = 0
        # number of bearings at each of the last lag + 1 updates (all bearing_arrays needs;
        # the journal holds every update)
        self._update_marks: collections.deque = collections.deque(maxlen=self.config.lag + 1)
        self._ba_pos = Rows.empty(2, store)     # bearing_arrays cache: positions (x, y)
        self._ba_m = Rows.empty(1, store)       # and world azimuths (rad)
        #: the bearings' global test at the latest source estimate (graphs.variance), None
        #: before the source is estimated with a degree of freedom left; re-read by
        #: :meth:`_read_variance` at the bearing count ``_variance_read_at``
        self.variance_test: VarianceTest | None = None
        self._variance_read_at = 0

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
        self.tracks[vehicle] = VehicleTrack(np.r_[xy, th], self.store)
        self._on_vehicle(vehicle)

    def _track(self, vehicle: int) -> VehicleTrack:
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
        r = float(np.hypot(d[0], d[1]))
        if r < 1e-9:
            raise InputError(f"zero-length step for vehicle {vehicle}: {r:.3g} m")
        h = math.atan2(d[1], d[0]) if heading is None else check_angle(heading, "heading")
        tr.steps.append(d, h)         # as reported: the commanded (believed) step
        x, y = tr.poses[-1][:2].tolist()
        dx, dy = self.config.motion.mean_step(tuple(d.tolist()))   # dead reckoning: the true step's mean
        tr.poses.append((x + dx, y + dy, h))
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
        if not (math.isfinite(s) and 0.0 < s <= BEARING_STD_MAX):
            raise InputError(f"bearing sigma must be in (0, pi/4] rad, got {sigma!r}")
        s = max(s, BEARING_STD_FLOOR)
        k = tr.last if pose_index is None else pose_index
        if not isinstance(k, int) or not 0 <= k <= tr.last:
            raise InputError(f"pose index {pose_index!r} out of range for vehicle {vehicle} (0..{tr.last})")
        rec = BearingRecord(vehicle, k, a, frame, s)
        if self.bearings.recent_duplicate(vehicle, k, a, frame == "body"):
            raise InputError(f"duplicate bearing {a:.6f} rad at pose {k} of vehicle {vehicle}")
        self._on_bearing(rec)
        self.bearings.append(rec)
        return rec

    # -- helpers -------------------------------------------------------------------------
    def world_azimuth(self, rec: BearingRecord) -> float:
        """``rec`` in the world frame, turned by its pose's latest heading estimate."""
        if rec.frame == "world":
            return rec.azimuth
        return wrap_angle(rec.azimuth + self.tracks[rec.vehicle].poses[rec.pose_index][2])

    def measured_heading(self, vehicle: int, pose_index: int) -> tuple[float, float]:
        """The heading measured at a pose and its variance (rad, rad^2): the start pose's
        given heading with ``start_heading_std``, else the heading measured after the step
        that reached the pose with the odometry's heading std.

        It is the only factor on a pose's heading besides the pose's body-frame bearings
        (the odometry's translation is in the world frame), so integrating the heading out
        turns a body-frame bearing ``b`` into the world-frame bearing ``b + heading`` whose
        error shares this variance with the pose's other body-frame bearings. The heading
        *estimate* would count those bearings twice: they moved it."""
        tr = self.tracks[vehicle]
        if pose_index == 0:
            return float(tr.start[2]), self.config.start_heading_std**2
        return float(tr.steps[pose_index - 1][1]), self.config.odometry_heading_std**2

    def bearing_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (K, 2) of every bearing (latest pose estimates) and world azimuths (K,).

        Cached: only bearings appended in the last ``lag`` updates can sit on a pose the
        smoother still moves, so only those are re-gathered (vectorised); the rest keep
        their final values. O(lag) per call after the first.
        """
        n = len(self.bearings)
        if n == 0:
            return np.zeros((0, 2)), np.zeros(0)
        lag = self.config.lag
        marks = self._update_marks
        fresh_from = marks[-lag - 1] if len(marks) > lag else 0
        pos, az_w = self._ba_pos, self._ba_m
        start = min(fresh_from, len(pos))
        rows = self.bearings.rows[start:n]
        az, body = rows[:, 2], rows[:, 3] > 0
        poses = self._poses_at(start, n)
        w = np.where(body, az + poses[:, 2], az) if body.any() else az
        m = (np.pi - np.mod(np.pi - w, 2.0 * np.pi))[:, None]
        have = len(pos) - start
        if have:
            pos[start:start + have] = poses[:have, :2]
            az_w[start:start + have] = m[:have]
        for i in range(have, n - start):
            pos.append(poses[i, :2])
            az_w.append(m[i])
        return pos.array.copy(), az_w.array[:, 0].copy()

    def _bearing_sum_sq(self, source) -> tuple[float, int]:
        """(sum of ``z_k^2``, bearings counted): the normalised residuals
        ``z_k = wrap(azimuth(source, u_k) - m_k) / sigma_k`` at ``source`` (m) and the latest
        pose estimates, over the bearings not refused as outliers (``outlier_indices``). The
        implicit estimator's variance statistic: its positions are dead reckoning, never
        moved, and it has no prediction to take innovations at."""
        u, m = self.bearing_arrays()
        keep = np.ones(len(m), dtype=bool)
        refused = [i for i in getattr(self, "outlier_indices", ()) if i < len(m)]
        keep[refused] = False
        if not keep.any():
            return 0.0, 0
        s = check_point(source, "source")
        z = wrap_angle(azimuth(s, u[keep]) - m[keep]) / self.bearings.array[keep, 4]
        return float(np.dot(z, z)), int(keep.sum())

    def _update_variance_test(self, source) -> None:
        """Re-read :attr:`variance_test` at the source estimate ``source``: the residuals'
        test when the bearings have grown by VARIANCE_REFRESH_GROWTH since it was last read
        (O(K) a read; the graph estimator reads its innovations instead, at every update)."""
        n = len(self.bearings)
        last = self._variance_read_at
        if last == 0 or n >= last + max(1.0, VARIANCE_REFRESH_GROWTH * last):
            total, used = self._bearing_sum_sq(source)
            self.variance_test = bearing_variance_test(total, used)
            self._variance_read_at = n

    def _read_variance(self, source) -> float:
        """Update the bearings' variance test (called by ``update()`` only, so a live service
        and its replay read it at the same updates); returns the factor the published source
        covariance is multiplied by (``covariance_scale``: 1 with "model")."""
        self._update_variance_test(source)
        vt = self.variance_test
        return vt.covariance_factor if vt is not None and self.config.covariance_scale == "residual" else 1.0

    def pose(self, vehicle: int) -> np.ndarray:
        """Latest pose estimate (x, y, theta) of ``vehicle``."""
        return self._track(vehicle).poses[-1].copy()

    def range_floor(self, position) -> float | None:
        """Before the source is estimated, a distance (m) from ``position`` the source is
        beyond at one-sided 1 sigma, or None (this estimator has no range profile)."""
        return None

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

    def bearing_vehicles(self, rows=None) -> np.ndarray | None:
        """The vehicle of every bearing (K,), in the order of :meth:`bearing_arrays`, for a
        fleet's U U^T (each vehicle its own random walk); None with one vehicle."""
        if len(self.tracks) < 2:
            return None
        return (self.bearings.array if rows is None else rows)[:, 0].astype(np.int64)

    def _poses_at(self, start: int, stop: int) -> np.ndarray:
        """Latest pose estimates (stop - start, 3) of bearings start..stop-1 (vectorised)."""
        rows = self.bearings.rows[start:stop]
        idx = rows[:, 1].astype(int)
        if len(self.tracks) == 1:       # every bearing is of the one vehicle (none is ever removed)
            return next(iter(self.tracks.values())).poses[idx]
        veh = rows[:, 0].astype(int)
        out = np.empty((len(rows), 3))
        for v, tr in self.tracks.items():
            mask = veh == v
            if mask.any():
                out[mask] = tr.poses[idx[mask]]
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
        rows = self.bearings.array
        cov = uncertainty_covariance(x, u, m, self.config.motion, float(np.sqrt(np.mean(rows[:, 4]**2))),
                                     vehicles=self.bearing_vehicles(rows))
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
