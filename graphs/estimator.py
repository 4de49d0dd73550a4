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
rising by ``ENTRY_CHI2`` at (1 + 2 entry_rel_range_std) and 1 / (1 + 2 entry_rel_range_std)
times that range, x2 and x0.5 by default). The source is initialised there, not at the
pseudo-linear estimate (biased short for a far source). Until then the snapshot carries
that maximum likelihood once its profile rises by ``REPORT_CHI2`` (1 sigma) on both
sides, else the pseudo-linear estimate, with ``observable=False`` and the entry test's
reason.
Bearings carry a robust loss (``EstimatorConfig.robust_loss``); a gate on the predicted
residual keeps outliers out of the graph (``GraphEstimator.outliers``) while they stay in
``bearings``; a periodic re-solve rebuilds the smoother if its solution is stuck away
from the optimum. A GTSAM
indeterminant-system error is caught, the graph is rolled back to its last good state,
and the snapshot reports which variable was unconstrained; nothing is raised for a valid
measurement sequence. Invalid input raises :class:`robustloc.errors.InputError` and
changes nothing.

Where the parts live: the configuration, the records and the input checks both estimators
share in :mod:`robustloc.graphs.records`; the graph estimator's entry, gate and recovery in
:mod:`robustloc.graphs.graph_recovery`; its archive in :mod:`robustloc.graphs.archive`.
"""

from __future__ import annotations

import collections
import contextlib
import contextvars
import logging
import math
import time

import gtsam
import numpy as np

from robustloc.errors import EstimationError, InputError, ObservabilityError
from robustloc.graphs.archive import BearingArchive, RandomWalk
from robustloc.graphs.criteria import uncertainty_covariance
from robustloc.graphs.factors import (
    azimuth_factor,
    bearing_noise,
    body_bearing_factor,
    floored_odometry_covariance,
    odometry_factor,
    robust_weight,
)
from robustloc.graphs.batch import range_profile, source_chi2
from robustloc.graphs.graph_recovery import REPORT_CHI2, GraphEstimatorRecovery, gtsam_error, range_unresolved
from robustloc.graphs.keys import SOURCE_KEY, describe_key, pose_key  # noqa: F401 (public here too)
from robustloc.graphs.models import wrap_angle
from robustloc.graphs.variance import InnovationSum
from robustloc.graphs.records import (  # noqa: F401  (the estimators' public records, importable from here)
    BearingLog,
    BearingRecord,
    EstimateSnapshot,
    EstimatorBase,
    EstimatorConfig,
)

log = logging.getLogger(__name__)

#: a pose keeps at most this many bearings as window factors; more (a goniometer
#: streaming while the robot stands) go straight to the archive, with the pose fixed at
#: its estimate, so the window's size does not grow with the bearing rate
MAX_WINDOW_BEARINGS_PER_POSE = 4
#: if the gate refuses at least LOCKOUT_REFUSED of the last LOCKOUT_WINDOW bearings, the
#: estimate is what is wrong: the estimator restarts from its records (re-entry, gate reset)
LOCKOUT_WINDOW = 10
LOCKOUT_REFUSED = 5
#: set (:func:`gate_restarts_counted`) by a caller that counts those restarts itself (``restarts``)
#: and says them its own way: a comparison once per strategy, ``robustloc serve`` at most once
#: a minute; the warning of each is then not logged (any other caller keeps it)
_GATE_RESTARTS_COUNTED: contextvars.ContextVar[bool] = contextvars.ContextVar("gate_restarts_counted",
                                                                              default=False)


@contextlib.contextmanager
def gate_restarts_counted():
    """Within it (in this thread or task), an estimator restarting because the gate refused
    most new bearings does not warn of it: the caller reads ``restarts`` and says them."""
    token = _GATE_RESTARTS_COUNTED.set(True)
    try:
        yield
    finally:
        _GATE_RESTARTS_COUNTED.reset(token)


class MergedBearings:
    """The bearings of one window pose (one frame kind) past ``MAX_WINDOW_BEARINGS_PER_POSE``,
    as one bearing factor on (that pose, the source).

    Bearings on one pose have one measurement function, so their squared residuals sum to
    ``W (h - z_bar)^2 + const`` with ``W = sum rho_i / sigma_i^2`` and ``z_bar`` the
    weighted mean: one factor with the measurement ``z_bar`` and the sigma ``W^-1/2`` holds
    exactly their information. The robust weights ``rho_i`` come from each bearing's
    deviation from the pose's running mean (the window's bearings of the pose included),
    which carries only sensor noise. Unlike archiving them (conditioned on the oldest
    window pose, as if their pose's own error were independent of the window's factors on
    the same pose), this keeps them on the pose they were taken from. O(1) a bearing; the
    records are kept for the archive, which takes them when the pose leaves the window."""

    __slots__ = ("ref", "ref_w", "w", "t", "recs", "index")

    def __init__(self, ref: float, ref_w: float = 0.0) -> None:
        self.ref = float(ref)          # the pose's window bearings' mean (rad), deviations from it
        self.ref_w = float(ref_w)      # their sum 1 / sigma^2
        self.w = 0.0                   # sum rho / sigma^2 of the merged bearings
        self.t = 0.0                   # sum rho wrap(z - ref) / sigma^2
        self.recs: list[BearingRecord] = []
        self.index: int | None = None  # the factor's index in the smoother

    @classmethod
    def start(cls, window: list[BearingRecord], first: BearingRecord) -> "MergedBearings":
        """A group on a pose whose window bearings (same frame) are ``window``."""
        if not window:
            return cls(first.azimuth)
        ref, w = window[0].azimuth, 0.0
        dev = 0.0
        for r in window:
            w += 1.0 / r.sigma**2
            dev += wrap_angle(r.azimuth - ref) / r.sigma**2
        return cls(wrap_angle(ref + dev / w), w)

    def copy(self) -> "MergedBearings":
        m = MergedBearings(self.ref, self.ref_w)
        m.w, m.t, m.recs, m.index = self.w, self.t, list(self.recs), self.index
        return m

    def mean(self) -> float:
        """The merged bearings' weighted mean (rad): the factor's measurement."""
        return wrap_angle(self.ref + self.t / self.w)

    def add(self, rec: BearingRecord, loss: str, k: float) -> None:
        w_all = self.w + self.ref_w
        rho = 1.0
        if w_all > 0 and loss != "none":
            dev = wrap_angle(rec.azimuth - self.ref) - self.t / w_all
            rho = float(robust_weight(dev / rec.sigma, loss, k))
        self.w += rho / rec.sigma**2
        self.t += rho * wrap_angle(rec.azimuth - self.ref) / rec.sigma**2
        self.recs.append(rec)


class PseudoLinearEstimator(EstimatorBase):
    """The paper's implicit regression (eq. 12) on dead-reckoned positions.

    The estimate is the pseudo-linear least-squares solution, its covariance the
    first-order ``U U^T`` (eq. 10) with random-walk position errors.
    """

    name = "implicit"

    def __init__(self, config: EstimatorConfig | None = None, store=None) -> None:
        super().__init__(config, store)
        #: (bearings, reason, bounded at 1 sigma) of the last range test
        self._range_test: tuple[int, str, bool] | None = None

    def update(self) -> EstimateSnapshot:
        t0 = time.perf_counter()
        self.step += 1
        self._update_marks.append(len(self.bearings))
        x, cov, reason = self._observability()   # never cached: this *is* the estimate
        if reason == "":
            reason = self._range_resolved(x)
        if x is not None and cov is None:
            u, m = self.bearing_arrays()
            rows = self.bearings.array
            sig = float(np.sqrt(np.mean(rows[:, 4] ** 2)))
            cov = uncertainty_covariance(x, u, m, self.config.motion, sig, vehicles=self.bearing_vehicles(rows))
        if reason == "" and cov is not None:
            scale = self._read_variance(x)   # 1 unless covariance_scale = "residual"
            if scale != 1.0:
                cov = scale * cov
        poses = {v: tuple(float(c) for c in tr.poses[-1]) for v, tr in self.tracks.items()}
        # U U^T plans the next heading either way; it is the estimate's uncertainty only once
        # the range profile bounds the range at 1 sigma (as the graph's pre-entry covariance)
        known = reason == "" or (reason.startswith("range not yet resolved") and self._range_test is not None
                                 and self._range_test[2])
        return EstimateSnapshot(self.step, x, cov, poses, reason == "", reason, len(self.bearings),
                                1e3 * (time.perf_counter() - t0), cov_known=known)

    def _range_resolved(self, x: np.ndarray) -> str:
        """"" when the data bound the estimate's range: the bearings' chi^2 (positions at
        dead reckoning, the configured loss) at the estimate rises by ENTRY_CHI2 at (1 + 2 r)
        and 1 / (1 + 2 r) times its range from the latest position (the range profile, r =
        ``entry_rel_range_std``), as the graph's entry test asks of its maximum likelihood;
        else why. U U^T is evaluated at the estimate, which is biased short at long range,
        where it is small: a std/range test on it alone let an estimate 0.65 m from the robot
        pass for a source 1.4 km away. Re-run when the bearings have grown by
        ``resolve_growth`` (amortised O(1) a bearing); once passed, it stays passed."""
        n = len(self.bearings)
        c = self.config
        last = self._range_test
        if last is not None and (last[1] == "" or n - last[0] < max(1.0, c.resolve_growth * last[0])):
            return last[1]
        u, m = self.bearing_arrays()
        sig = self.bearings.array[:, 4]
        f = (1.0 + 2.0 * c.entry_rel_range_std, 1.0 / (1.0 + 2.0 * c.entry_rel_range_std))
        prof = range_profile(u, m, sig, u[-1], x, f, c.robust_loss, c.robust_k)
        rise = float(np.min(prof) - source_chi2(x, u, m, sig, c.robust_loss, c.robust_k))
        why = range_unresolved(rise, f)
        self._range_test = (n, why, rise >= REPORT_CHI2)
        return why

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


class GraphEstimator(GraphEstimatorRecovery, EstimatorBase):
    """iSAM2 fixed-lag factor graph of robot poses and the source.

    Window: poses younger than ``lag`` updates are variables of an
    ``IncrementalFixedLagSmoother``; the source is re-stamped every update so it never
    leaves. Before a pose leaves the window its bearing factors are *archived*: removed
    from the window and kept as rows of the vehicle's :class:`BearingArchive`, one
    Gaussian factor on (source, the vehicle's oldest window pose), rebuilt when that
    anchor moves or the estimate leaves its linearisation point and otherwise kept (new
    rows folded in); it keeps the correlation the random walk of the positions creates
    between archived bearings and the window (see :mod:`robustloc.graphs.archive`).
    The marginalised poses then carry only odometry (linear in the translations), so
    marginalisation bakes in no stale linearisation of the bearings. Per-update cost: the
    window's, plus O(new rows) for the archive, O(K) once a step when the anchor moves.
    """

    name = "graph"

    def __init__(self, config: EstimatorConfig | None = None, store=None) -> None:
        super().__init__(config, store)
        #: GTSAM's elimination: Cholesky, or QR for the rest of the estimator's life once
        #: Cholesky called a system indeterminate (``qr_switches`` counts it: 0 or 1)
        self._factorization = "CHOLESKY"
        self.qr_switches = 0
        self._smoother = self._new_smoother()
        self._tick = 0.0
        self._pending: list[tuple[object, tuple]] = []   # (factor, tag) not yet committed
        self._values = gtsam.Values()                    # pending initial values
        self._pending_from: int | None = 0                # before the source enters: bearings[0:] wait
        self._pending_on: dict[int, int] = {}             # pose key -> pending window bearings
        self._entered = False
        self._pose_tick: dict[int, float] = {}            # keys in the window -> insertion tick
        self._window: dict[int, list[tuple[BearingRecord, int]]] = {}  # pose key -> (rec, factor index)
        #: pose key -> frame kind -> the pose's bearings past the per-pose cap, one factor
        self._merged: dict[int, dict[str, MergedBearings]] = {}
        self._merge_pending: list[BearingRecord] = []      # bearings for _merged at the next update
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
        #: the squared normalised innovations of the bearings let in since the source entered
        #: (graphs.variance: the bearings' variance test reads them)
        self._innovations = InnovationSum()
        #: restarts from the records because the gate refused most new bearings (the
        #: estimate, not the data, was wrong)
        self.restarts = 0
        #: smoother rebuilds at a re-solved source (the incremental solution was stuck)
        self.resolves = 0
        #: bearings in the graph refused later, at a converged estimate (``_regate``): log
        #: indices, kept out of the graph across restarts; ``regates`` restarts it caused
        self._regated: set[int] = set()
        self.regates = 0
        self._regate_mark = 0                     # in-graph bearings at entry or the last re-gate
        self._entry_try: tuple | None = None      # (bearings, estimate, cov, reason, bounded) of the last entry test
        self._entry_mark = 0                      # bearings at the last entry test
        self._range_floor: tuple | None = None    # the last entry test's range floor: its inputs, or (origin, rho_low)
        self._check_mark = 0                      # in-graph bearings at the last re-solve check
        self._gate_covs: dict[int, tuple[int, np.ndarray]] = {}   # vehicle -> (pose index, joint cov)
        self._last_vehicle: int | None = None     # the vehicle of the latest odometry step
        self._source_prior: tuple[np.ndarray, float] | None = None
        self._noises: dict[float, object] = {}    # sigma -> the bearings' noise model (_bearing_noise)

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.config.relinearize_threshold)
        p.relinearizeSkip = 1
        # new factors take the slots of removed ones (the window's archived bearings, the
        # archive factor replaced each step): otherwise iSAM2 keeps an empty slot for every
        # factor ever removed, memory that grows with the mission (GTSAM's own default for
        # the fixed-lag smoother; the indices come back in getNewFactorsIndices either way)
        p.findUnusedFactorSlots = True
        if self._factorization != "CHOLESKY":
            p.setFactorization(self._factorization)
        if self.config.optimizer == "dogleg":
            p.setOptimizationParams(gtsam.ISAM2DoglegParams())
        return gtsam.IncrementalFixedLagSmoother(float(self.config.lag), p)

    # -- factor construction -------------------------------------------------------------
    def _on_vehicle(self, vehicle: int) -> None:
        start = self.tracks[vehicle].poses[0]
        key = pose_key(vehicle, 0)
        c = self.config
        self._walks[vehicle] = RandomWalk(start[:2], c.start_position_std, self.store)
        self._archives[vehicle] = BearingArchive(self.store)
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([c.start_position_std, c.start_position_std,
                                                            c.start_heading_std]))
        self._pending.append((gtsam.PriorFactorPose2(key, gtsam.Pose2(*start), noise), ("prior",)))
        self._values.insert(key, gtsam.Pose2(*start))

    def _on_odometry(self, vehicle: int, index: int, d: np.ndarray, heading: float) -> None:
        self._last_vehicle = vehicle
        a, b = pose_key(vehicle, index - 1), pose_key(vehicle, index)
        c = self.config
        hstd = c.odometry_heading_std
        cov = floored_odometry_covariance(c.motion, d, hstd)     # the factor's, and the walk's step
        f = odometry_factor(a, b, d, heading, c.motion, hstd, covariance=cov)
        self._walks[vehicle].add_step(c.motion.mean_step(d), cov[:2, :2])   # the factor's mean step
        self._pending.append((f, ("odometry",)))
        x, y, th = self.tracks[vehicle].poses[index].tolist()
        self._values.insert(b, gtsam.Pose2(x, y, th))

    def _bearing_noise(self, sigma: float):
        """:func:`bearing_noise` of ``sigma`` with the configured loss, one per sigma (GTSAM's
        noise models are immutable; the bearings of one sensor share a few sigmas)."""
        noise = self._noises.get(sigma)
        if noise is None:
            if len(self._noises) >= 64:      # a sensor reporting many sigmas: bounded memory
                self._noises.clear()
            noise = self._noises[sigma] = bearing_noise(sigma, self.config.robust_loss, self.config.robust_k)
        return noise

    def _bearing_factor(self, rec: BearingRecord):
        key = pose_key(rec.vehicle, rec.pose_index)
        noise = self._bearing_noise(rec.sigma)
        if rec.frame == "world":
            return azimuth_factor(key, SOURCE_KEY, rec.azimuth, rec.sigma, noise)
        return body_bearing_factor(key, SOURCE_KEY, rec.azimuth, rec.sigma, noise)

    @staticmethod
    def _merged_factor(key: int, frame: str, merged: MergedBearings):
        """The factor of ``merged``: its weighted mean, sigma ``W^-1/2``, Gaussian (its
        robust weights are already in ``W``)."""
        make = azimuth_factor if frame == "world" else body_bearing_factor
        return make(key, SOURCE_KEY, merged.mean(), 1.0 / math.sqrt(merged.w))

    def _merge_updates(self, entering: dict[int, list[BearingRecord]]) -> list[tuple[int, str, MergedBearings]]:
        """The pending bearings past the cap folded into copies of their poses' merged
        groups: (key, frame, group) to put in the graph in place of the old factor. A new
        group's running mean starts from the pose's window bearings (committed, pending,
        and ``entering``: those the source enters with)."""
        c = self.config
        out: dict[tuple[int, str], MergedBearings] = {}
        for rec in self._merge_pending:
            key = pose_key(rec.vehicle, rec.pose_index)
            m = out.get((key, rec.frame))
            if m is None:
                old = self._merged.get(key, {}).get(rec.frame)
                if old is not None:
                    m = old.copy()
                else:
                    on = [r for r, _i in self._window.get(key, ())] + entering.get(key, []) + \
                        [t[1] for _f, t in self._pending
                         if t[0] == "bearing" and pose_key(t[1].vehicle, t[1].pose_index) == key]
                    m = MergedBearings.start([r for r in on if r.frame == rec.frame], rec)
                out[(key, rec.frame)] = m
            m.add(rec, c.robust_loss, c.robust_k)
        return [(key, frame, m) for (key, frame), m in out.items()]

    def _on_bearing(self, rec: BearingRecord) -> None:
        if not self._entered:
            return   # waits in the log (bearings[_pending_from:]) until the source enters
        e, var, rel = self._innovation(rec)
        refused = self._is_outlier(e, var)
        self._gate_recent.append(refused)
        if refused:
            self._count_outlier(len(self.bearings))
            return
        self._innovations.add(e, var, rel)
        key = pose_key(rec.vehicle, rec.pose_index)
        in_window = len(self._window.get(key, ())) + self._pending_on.get(key, 0)
        if not self._stays_in_window(key, self._tick + 1.0):
            self._archive_record(rec)     # its pose already left the window: straight into the archive
        elif in_window < MAX_WINDOW_BEARINGS_PER_POSE:
            self._pending.append((self._bearing_factor(rec), ("bearing", rec)))
            self._pending_on[key] = self._pending_on.get(key, 0) + 1
        else:
            self._merge_pending.append(rec)

    def _stays_in_window(self, key: int, tick: float) -> bool:
        """True when pose ``key`` is still in the window after the update at ``tick`` (a
        bearing on a pose about to leave goes straight to the archive instead)."""
        if self._values.exists(key):
            return True
        t = self._pose_tick.get(key)
        return t is not None and t > tick - self.config.lag + 1.0

    # -- archive -------------------------------------------------------------------------
    def _archive_record(self, rec: BearingRecord) -> None:
        azimuth, heading_var = rec.azimuth, 0.0
        if rec.frame == "body":
            heading, heading_var = self.measured_heading(rec.vehicle, rec.pose_index)
            azimuth = wrap_angle(azimuth + heading)
        self._archives[rec.vehicle].add(self._walks[rec.vehicle], rec.pose_index, azimuth, rec.sigma, heading_var)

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

    def _archive_factors(self, source: np.ndarray, values: gtsam.Values | None = None,
                         force: bool = False) -> list[tuple[int, object]]:
        """(vehicle, factor) of every non-empty archive whose factor must be (re)built, at
        ``source`` and its anchor's current estimate (from ``values`` when the anchor is
        new, else the smoother). Without ``force``, an archive whose factor still holds
        (:meth:`BearingArchive.factor`) is left out: its factor stays in the graph."""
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
            f = arc.factor(self._walks[v], a, pose, source, SOURCE_KEY, key, self.config.robust_loss,
                           self.config.robust_k, source_cov=self._source_cov,
                           force=force or v not in self._chunks, poses=self.tracks[v].poses)
            if f is not None:
                out.append((v, f))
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
            for m in self._merged.pop(key, {}).values():
                for rec in m.recs:
                    self._archive_record(rec)
                if m.index is not None:
                    removals.append(m.index)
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
                if not _GATE_RESTARTS_COUNTED.get():
                    log.warning("the gate refused %d of the last %d bearings: restarting from the records",
                                sum(self._gate_recent), len(self._gate_recent), extra={"gate_restart": True})
                self.restarts += 1
                self._regated = set()      # the estimate was wrong: its re-gate verdicts too
                reason = self._restart()
            if self._entered:
                self._check_stuck()
            if self._entered and self._regate():
                self.regates += 1
                reason = self._restart()
        except EstimationError as exc:
            if exc.indeterminate and self._factorization == "CHOLESKY":
                reason, failure = self._switch_to_qr(exc)
            else:
                failure = str(exc)
        if failure:
            self.failures += 1
            self.last_failure = failure
            log.warning("estimator update failed, rolled back: %s", failure)
            self._rollback()
            reason = failure
        return self._snapshot(reason, failure, 1e3 * (time.perf_counter() - t0))

    def _switch_to_qr(self, exc: EstimationError) -> tuple[str, str]:
        """GTSAM's Cholesky (``choleskyPartial``) calls a frontal block indeterminate when
        its last diagonal entry is 2^12 below the one before it (or below 2^-12 alone): a
        well-posed but badly scaled system meets that test (a wide start prior beside very
        precise odometry, eigenvalues 1e8 apart). QR has no such test: the smoother is
        rebuilt from the records with QR for the rest of this estimator's life, and the
        update made again. Returns (reason, failure) of that update."""
        log.warning("GTSAM's Cholesky called the system indeterminate (%s): rebuilding with QR", exc)
        self._factorization = "QR"
        self.qr_switches = 1
        try:
            return self._restart(), ""
        except EstimationError as again:
            return str(again), str(again)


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
        # GTSAM reads the values (const): a copy only when the source is inserted beside them
        values = gtsam.Values(self._values) if entering else self._values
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
            per_pose: dict[int, list[BearingRecord]] = {}
            skip = set(gated)
            first = self._pending_from or 0
            for i, rec in enumerate(self.bearings[first:], start=first):
                if i in skip:
                    continue
                key = pose_key(rec.vehicle, rec.pose_index)
                # the same cap as for later bearings: a robot that streamed bearings from
                # one place before the source was observable must not bring thousands of
                # factors into the window (each relinearised with the source)
                if not self._stays_in_window(key, self._tick):
                    self._archive_record(rec)
                elif len(per_pose.get(key, ())) < MAX_WINDOW_BEARINGS_PER_POSE:
                    per_pose.setdefault(key, []).append(rec)
                    graph.add(self._bearing_factor(rec))
                    tags.append(("bearing", rec))
                else:
                    self._merge_pending.append(rec)
        if self._entered or entering:
            stamps[SOURCE_KEY] = self._tick
            # bearings past the cap on window poses: each pose's group replaces its factor
            for key, frame, m in self._merge_updates(per_pose if entering else {}):
                if m.index is not None:
                    removals.append(m.index)
                graph.add(self._merged_factor(key, frame, m))
                tags.append(("merged", key, frame, m))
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
            raise gtsam_error(exc) from exc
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
            elif tag[0] == "merged":
                tag[3].index = idx
                self._merged.setdefault(tag[1], {})[tag[2]] = tag[3]
        self._pending_on = {}
        self._merge_pending = []
        self._pending, self._values = [], gtsam.Values()
        if entering:
            self._entered = True
            self._pending_from = None
            self._regate_mark = self.archived_bearings + self.window_bearings   # the first re-gate 10 % on
            for i in gated:
                self._count_outlier(i)
        self._gate_covs = {}
        self._refresh_estimates()
        if self._entered:
            self._source = np.asarray(self._smoother.calculateEstimatePoint2(SOURCE_KEY), dtype=float).copy()
            self._source_cov = self._source_marginal()

    def _update_variance_test(self, source) -> None:
        """The bearings' variance test on the innovations let in since the source entered
        (graphs.variance.InnovationSum; ``source`` unused: each was taken at its prediction)."""
        self.variance_test = self._innovations.test()

    # -- re-solve ------------------------------------------------------------------------
    def _graph_bearings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every bearing in the graph as (u (K, 2), world azimuth (K,), sigma (K,)): the
        archive's rows (poses fixed, effective sigmas) and the window's at their estimates."""
        parts_u, parts_m, parts_s = [], [], []
        for v, arc in self._archives.items():
            u, m, sig = arc.rows_at_frame(self.tracks[v].poses)
            parts_u.append(u)
            parts_m.append(m)
            parts_s.append(sig)
        recs = [rec for entries in self._window.values() for rec, _idx in entries]
        recs += [rec for groups in self._merged.values() for m in groups.values() for rec in m.recs]
        if recs:
            parts_u.append(np.array([self.tracks[r.vehicle].poses[r.pose_index][:2] for r in recs]))
            parts_m.append(np.array([self.world_azimuth(r) for r in recs]))
            parts_s.append(np.array([math.sqrt(r.sigma**2 + (self.measured_heading(r.vehicle, r.pose_index)[1]
                                                            if r.frame == "body" else 0.0)) for r in recs]))
        if not parts_m:
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0)
        return np.concatenate(parts_u), np.concatenate(parts_m), np.concatenate(parts_s)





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
                    tr.poses[k] = (p.x(), p.y(), p.theta())

    def _snapshot(self, reason: str, failure: str, ms: float) -> EstimateSnapshot:
        poses = {v: tuple(tr.poses[-1].tolist()) for v, tr in self.tracks.items()}
        if self._entered and self._source is not None:
            scale = self._read_variance(self._source)   # 1 unless covariance_scale = "residual"
            cov = self._source_cov.copy() if scale == 1.0 else scale * self._source_cov
            return EstimateSnapshot(self.step, self._source.copy(), cov, poses, True, "",
                                    len(self.bearings), ms, failure)
        # before entry: the last source-only maximum likelihood of the entry test once its
        # range is bounded on both sides at 1 sigma (poses at dead reckoning; the
        # pseudo-linear estimate is biased short at long range), with its covariance; else
        # the pseudo-linear estimate, which unlike the best of several range hypotheses
        # moves continuously with the data, with an unknown (infinite) covariance: U U^T at
        # that estimate, or the information of a few bearings at a short maximum
        # likelihood, is evaluated where the bearings' information is overstated (a
        # centimetre ellipse ten metres from the source). Either estimate is what the
        # planner plans on; it reads no covariance before entry
        x, cov, why = self.observability()
        t = self._entry_try
        if t is not None and t[4]:
            x, cov = np.asarray(t[1], dtype=float).copy(), np.asarray(t[2], dtype=float).copy()
        elif x is not None:
            cov = np.full((2, 2), np.inf)
        return EstimateSnapshot(self.step, x, cov, poses, False, reason or why, len(self.bearings), ms, failure)

    # -- queries -------------------------------------------------------------------------
    @property
    def observable(self) -> bool:
        return self._entered

    @property
    def archived_bearings(self) -> int:
        """Bearings in the archive (their poses left the window)."""
        return sum(len(a) for a in self._archives.values())

    @property
    def window_bearings(self) -> int:
        """Bearings on window poses: their own factors, and those merged past the cap."""
        return sum(len(v) for v in self._window.values()) + \
            sum(len(m.recs) for groups in self._merged.values() for m in groups.values())

    def joint_covariance(self, vehicle: int) -> np.ndarray | None:
        """(4, 4) joint covariance of (u_K, s) in the world frame, from iSAM2.

        ``u_K`` is the translation of the vehicle's latest committed pose; GTSAM's Pose2
        covariance is in the body tangent frame, so its translation block is rotated into
        the world frame. None while the source is not in the graph.
        """
        if not self._entered:
            return None
        tr = self._track(vehicle)
        if pose_key(vehicle, tr.last) not in self._pose_tick:
            return None
        got = self._committed_joint(vehicle)
        if got is None or got[0] != tr.last:
            return None
        return got[1].copy()

    def source_estimate(self) -> np.ndarray:
        """The source estimate (2,), or ObservabilityError saying why there is none yet."""
        if not self._entered or self._source is None:
            _x, _c, why = self.observability()
            raise ObservabilityError(f"source not yet observable: {why or 'awaiting update()'}")
        return self._source.copy()


def make_estimator(kind: str, config: EstimatorConfig | None = None, store=None):
    """``"graph"`` -> :class:`GraphEstimator`, ``"implicit"`` -> :class:`PseudoLinearEstimator`;
    ``store``: where their records' older rows go (:class:`EstimatorBase`)."""
    if kind == "graph":
        return GraphEstimator(config, store)
    if kind == "implicit":
        return PseudoLinearEstimator(config, store)
    raise InputError(f"unknown estimator {kind!r}: use 'graph' or 'implicit'")
