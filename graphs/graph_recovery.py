"""The graph estimator's entry, gate and recovery (a part of GraphEstimator).

- entry: the source-only maximum likelihood from range hypotheses and its range-profile
  test (:meth:`GraphEstimatorRecovery._entry_test`);
- the gate on a new bearing's predicted residual (outliers counted, never in the graph);
- recovery: a re-solve when the incremental solution is stuck far from the optimum, and
  the rebuild of a working smoother from the records after GTSAM refused an update or the
  gate locked the estimate out.
"""

from __future__ import annotations

import logging
import math
import re

import gtsam
import numpy as np

from robustloc.errors import EstimationError, ObservabilityError
from robustloc.graphs.archive import BearingArchive
from robustloc.graphs.batch import range_profile, solve_source, solve_source_gated, source_chi2
from robustloc.graphs.factors import odometry_factor
from robustloc.graphs.keys import SOURCE_KEY, describe_key, pose_key
from robustloc.graphs.models import azimuth, azimuth_gradient, wrap_angle
from robustloc.graphs.records import BearingRecord
from robustloc.graphs.variance import InnovationSum

log = logging.getLogger(__name__)

#: the source enters when the range profile's chi^2 rises by this much at (1 + 2 r) and
#: 1 / (1 + 2 r) times the maximum-likelihood range, r = entry_rel_range_std (x2 and x0.5
#: by default; about 2 sigma each side)
ENTRY_CHI2 = 4.0
#: before entry, the maximum likelihood is the estimate reported (and planned on) once the
#: same profile rises by this much (1 sigma each side); below, the pseudo-linear estimate
REPORT_CHI2 = 1.0


def range_unresolved(rise: float, factors: tuple[float, float]) -> str:
    """The entry test's reason when the range profile's chi^2 ``rise`` (the least of its
    values at ``factors`` x the range, minus the estimate's) is below ENTRY_CHI2, else "".
    A negative rise is an estimate the data do not support: another range fits better."""
    if rise >= ENTRY_CHI2:
        return ""
    at = f"at x{factors[0]:.2f} / x{factors[1]:.2f} of the range"
    if rise < 0:
        return f"range not yet resolved: chi2 falls by {-rise:.2f} {at} (the bearings fit another range better)"
    return f"range not yet resolved: chi2 rises {rise:.2f} < {ENTRY_CHI2:g} {at}"


def gtsam_error(exc: RuntimeError, what: str = "GTSAM") -> EstimationError:
    """GTSAM's RuntimeError as an EstimationError: its first line, the variable it names
    (``source``, ``pose v1#12``) and whether it called the linear system indeterminate."""
    msg = str(exc)
    mt = re.search(r"variable\s+(\d+)", msg)
    var = describe_key(int(mt.group(1))) if mt else None
    first = msg.strip().splitlines()[0] if msg.strip() else type(exc).__name__
    return EstimationError(f"{what}: {first}" + (f" (near {var})" if var else ""), variable=var,
                           indeterminate="Indeterminant" in msg or "Indeterminate" in msg)


#: bisection steps of the range floor's search (``GraphEstimatorRecovery._near_range``)
RANGE_FLOOR_STEPS = 4
#: directions of the range floor's first profile grid (within +-60 deg; the entry test's: 241)
RANGE_FLOOR_DIRECTIONS = 61

#: a re-solved source replaces the incremental one only this many sigmas away (and with
#: a chi^2 lower by ``resolve_chi2``): nearer, the incremental solution is not stuck, and
#: the check's rows (poses fixed at their estimates) are cruder than the graph's
RESOLVE_SIGMAS = 3.0

#: a re-gate that would refuse more than this fraction of the graph's bearings refuses none:
#: so many far off says the estimate is what is wrong (the lockout restart's case)
REGATE_MAX_FRACTION = 0.1

#: fewest bearings (after the gate) the source enters with: at least 3 degrees of freedom
#: left in its fit, so one early bearing cannot place it alone
MIN_ENTRY_BEARINGS = 5


class GraphEstimatorRecovery:
    """Entry, gate and recovery of :class:`~robustloc.graphs.estimator.GraphEstimator` (its state)."""

    def _committed_joint(self, vehicle: int) -> tuple[int, np.ndarray] | None:
        """(j, (4, 4) world-frame covariance of (u_j, s)) for the vehicle's latest committed
        pose j: one iSAM2 joint marginal per vehicle and update, shared by the gate, the
        source marginal and :meth:`joint_covariance`; None when there is none."""
        cached = self._gate_covs.get(vehicle)
        if cached is None:
            tr = self.tracks[vehicle]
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
        return cached

    def _gate_joint(self, vehicle: int, index: int) -> np.ndarray | None:
        """(4, 4) covariance of (u_index, s): the latest committed pose's joint marginal
        (:meth:`_committed_joint`) plus the commanded steps since, or None."""
        cached = self._committed_joint(vehicle)
        if cached is None:
            return None
        j, joint = cached
        if index < j:
            return None
        joint = joint.copy()
        for d, _h in self.tracks[vehicle].steps[j:index]:
            joint[:2, :2] += self.config.motion.step_covariance(math.atan2(d[1], d[0]), float(np.hypot(*d)))
        return joint

    def _source_marginal(self) -> np.ndarray:
        """The source's marginal covariance: the source block of the joint the gate and
        the planner read next (the vehicle that took the latest step), so that one joint
        query serves all three."""
        v = self._last_vehicle if self._last_vehicle in self.tracks else next(iter(self.tracks), None)
        got = self._committed_joint(v) if v is not None else None
        if got is not None:
            return got[1][2:, 2:].copy()
        try:
            return np.asarray(self._smoother.marginalCovariance(SOURCE_KEY), dtype=float).copy()
        except RuntimeError as exc:   # an update GTSAM took whose marginal it cannot factor
            raise gtsam_error(exc, "GTSAM source marginal") from exc

    def _innovation(self, rec: BearingRecord) -> tuple[float, float, float]:
        """(innovation, its predicted variance, the linearisation's relative std) of a new
        bearing at the current estimate: the residual ``e`` before the bearing is used;
        ``sigma^2`` [+ the heading's for a body-frame one] ``+ h P h^T`` with P the joint
        covariance of its pose and the source (:meth:`_gate_joint`; the source's alone when
        the pose is older than the committed one); and ``sqrt(tr cov(s - u)) / range``, the
        std of the source relative to the pose over their distance, below which the
        azimuth is close to linear over P."""
        pose = self.tracks[rec.vehicle].poses[rec.pose_index]
        m = self.world_azimuth(rec)
        e = wrap_angle(math.atan2(self._source[1] - pose[1], self._source[0] - pose[0]) - m)
        g = azimuth_gradient(self._source, pose[:2])
        var = rec.sigma**2 + (self.measured_heading(rec.vehicle, rec.pose_index)[1] if rec.frame == "body" else 0.0)
        joint = self._gate_joint(rec.vehicle, rec.pose_index)
        if joint is not None:
            h = np.concatenate((-g, g))
            var += float(h @ joint @ h)
            rel_var = float(np.trace(joint[:2, :2] + joint[2:, 2:] - joint[:2, 2:] - joint[2:, :2]))
        else:
            var += float(g @ self._source_cov @ g)
            rel_var = float(np.trace(self._source_cov))
        rho = math.hypot(self._source[0] - pose[0], self._source[1] - pose[1])
        return e, var, math.sqrt(max(rel_var, 0.0)) / rho if rho > 0.0 else math.inf

    def _is_outlier(self, e: float, var: float) -> bool:
        """The gate: |innovation ``e``| > outlier_gate x its predicted std."""
        return self.config.outlier_gate > 0 and abs(e) > self.config.outlier_gate * math.sqrt(var)

    def _bearing_variances(self, rows: np.ndarray) -> np.ndarray:
        """Each bearing's variance in the world frame (K,): its sigma^2, plus for a body-frame
        one the heading's (records.measured_heading's: the start prior's on pose 0)."""
        c = self.config
        heading_var = np.where(rows[:, 1] == 0, c.start_heading_std**2, c.odometry_heading_std**2)
        return rows[:, 4] ** 2 + np.where(rows[:, 3] > 0, heading_var, 0.0)

    def _dead_reckoning_covs(self, rows: np.ndarray) -> np.ndarray:
        """(K, 2, 2): each bearing's pose's dead-reckoning (random-walk) covariance."""
        out = np.empty((len(rows), 2, 2))
        vehicles = rows[:, 0].astype(np.int64)
        for v in np.unique(vehicles):
            sel = vehicles == v
            out[sel] = self._walks[int(v)].cum.array[rows[sel, 1].astype(np.int64)].reshape(-1, 2, 2)
        return out

    def _regate(self) -> bool:
        """Gate the graph's bearings again at the current estimate, at the cadence of the
        re-solve check (the bearings in the graph grown by ``resolve_growth``; amortised
        O(1) a bearing). A bearing let in while the estimate was uncertain (its predicted
        spread then wide) but whose residual now exceeds ``outlier_gate`` times its
        predicted std at the current estimate (its sigma, the heading's for a body-frame
        one, and ``h P h^T`` with P the joint covariance of its vehicle's latest committed
        pose and the source, and ``g S g^T`` with S its own pose's dead-reckoning
        covariance (a pose that left the window keeps the estimate it had then): the test
        errs on keeping) is an outlier after all: it joins ``_regated`` (kept out of the graph from
        then on, across restarts; still in ``bearings``) and True is returned, for the
        caller to restart from the records without it. This is the batch reference's
        gate at its optimum, applied online once the estimate has converged."""
        c = self.config
        if c.outlier_gate <= 0 or self._source is None:
            return False
        n = self.archived_bearings + self.window_bearings
        if not self._check_mark or n - self._regate_mark < max(1.0, c.resolve_growth * self._regate_mark):
            return False
        self._regate_mark = n
        u, m = self.bearing_arrays()
        rows = self.bearings.array
        e = wrap_angle(azimuth(self._source, u) - m)
        g = azimuth_gradient(self._source, u)
        h = np.concatenate([-g, g], axis=1)
        # the bearing's own pose's dead-reckoning covariance too: a pose that left the window
        # keeps the estimate it had then, which later bearings on the source do not move
        var = self._bearing_variances(rows) + np.einsum("ki,kij,kj->k", g, self._dead_reckoning_covs(rows), g)
        vehicles = rows[:, 0].astype(np.int64)
        for v in np.unique(vehicles):
            got = self._committed_joint(int(v))
            sel = vehicles == v
            p = got[1] if got is not None else np.pad(self._source_cov, ((2, 0), (2, 0)))
            var[sel] += np.einsum("ij,jk,ik->i", h[sel], p, h[sel])
        bad = np.abs(e) > c.outlier_gate * np.sqrt(var)
        new = [int(i) for i in np.flatnonzero(bad) if int(i) not in self._outlier_set and int(i) not in self._regated]
        if not new:
            return False
        if len(new) > REGATE_MAX_FRACTION * n:
            log.info("%d of %d bearings in the graph fail the gate at the estimate: the estimate, not they, "
                     "is suspect; none refused", len(new), n)
            return False
        log.info("%d bearings in the graph fail the gate at the converged estimate: restarting without them",
                 len(new))
        self._regated.update(new)
        return True

    def _restart(self) -> str:
        """Restart from the records (:meth:`_rollback`) and re-enter the source at once when
        the entry test passes; the entry test's reason ("" when it entered). The bearings'
        variance test is re-read at the next snapshot: it was read at the estimate restarted from."""
        self._rollback()
        self._variance_read_at = 0
        entry = self._entry_test()
        if entry[2] == "":
            self._commit(True, entry[0], entry[3])
        return entry[2]

    def _count_outlier(self, index: int) -> None:
        if index in self._outlier_set:    # re-gated after a rollback: counted once
            return
        self._outlier_set.add(index)
        self.outliers += 1
        self.outlier_indices.append(index)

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
            self._range_floor = None
            return x, cov, reason, ()
        n = len(self.bearings)
        if self._entry_try is not None and n - self._entry_mark < max(1.0, self.config.resolve_growth * self._entry_mark):
            t = self._entry_try
            return t[1], t[2], t[3] or "awaiting more bearings", ()
        self._entry_mark = n
        u, m = self.bearing_arrays()
        rows = self.bearings.array
        c = self.config
        sig = np.sqrt(self._bearing_variances(rows))
        # bearings refused at a converged estimate (_regate) stay out
        idx = np.setdiff1d(np.arange(n), np.fromiter(self._regated, dtype=np.int64), assume_unique=True)
        # the gate's position term: each bearing's pose's dead-reckoning covariance
        pcov = self._dead_reckoning_covs(rows)
        try:
            starts = tuple(p for p in (x, self._entry_try[1] if self._entry_try else None) if p is not None)
            sol, kept = solve_source_gated(u[idx], m[idx], sig[idx], c.robust_loss, c.robust_k, c.outlier_gate,
                                           extra=starts, refine=2, position_cov=pcov[idx])
            keep = np.zeros(n, dtype=bool)
            keep[idx[kept]] = True
        except ObservabilityError as exc:
            self._entry_try = (n, x, cov, str(exc), False)
            self._range_floor = None
            return x, cov, str(exc), ()
        gated = ~keep
        d = sol.source - u[keep]
        ahead = np.sum(d * np.stack([np.cos(m[keep]), np.sin(m[keep])], axis=1), axis=1) > 0
        try:
            cov_ml = np.linalg.inv(sol.info)
        except np.linalg.LinAlgError:
            cov_ml = None
        rng = float(np.linalg.norm(sol.source - u[-1]))
        lam = np.linalg.eigvalsh(cov_ml)[-1] if cov_ml is not None else math.inf
        rel = math.sqrt(lam) / max(rng, 1e-12) if lam >= 0 else math.inf
        bounded = False   # the range bounded on both sides at 1 sigma (REPORT_CHI2): worth reporting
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
            bounded = rise >= REPORT_CHI2
            why = range_unresolved(rise, f)
        self._entry_try = (n, sol.source, cov_ml, why, bounded)
        # the range floor's inputs, evaluated only when a rule asks for it (range_floor);
        # none when the range is bounded at 1 sigma: the maximum likelihood is then the
        # estimate, and the floor could not exceed its range
        self._range_floor = None
        if why.startswith("range not yet resolved") and not bounded and x is not None:
            self._range_floor = ("pending", u[keep], m[keep], sig[keep], u[-1].copy(),
                                 np.array(sol.source, dtype=float), np.array(x, dtype=float))
        return sol.source, cov_ml, why, tuple(int(i) for i in np.flatnonzero(gated))

    def _near_range(self, u, m, sig, origin, ml, estimate) -> tuple[np.ndarray, float] | None:
        """(origin, rho_low) when the range profile of the source-only maximum likelihood
        ``ml`` from ``origin`` rises by REPORT_CHI2 at the range of ``estimate`` (the
        pseudo-linear one, biased short at long range): rho_low is then a range from
        ``origin`` at which that profile still rises by REPORT_CHI2, found by bisection in
        log range between the estimate's range and the maximum likelihood's (1 +
        RANGE_FLOOR_STEPS profile evaluations; the near end of the one-sided 1-sigma
        interval, kept on its near side: conservative); else None. The poses are held at
        dead reckoning, as in the entry test."""
        c = self.config
        rho = float(np.hypot(*(np.asarray(ml, dtype=float) - origin)))
        lo = float(np.hypot(*(np.asarray(estimate, dtype=float) - origin))) / max(rho, 1e-12)
        if not (0.0 < lo < 1.0):
            return None
        base = float(source_chi2(np.asarray(ml, dtype=float), u, m, sig, c.robust_loss, c.robust_k))

        def above(f: float) -> bool:
            prof = range_profile(u, m, sig, origin, ml, (f,), c.robust_loss, c.robust_k, RANGE_FLOOR_DIRECTIONS)
            return float(prof[0]) - base >= REPORT_CHI2

        if not above(lo):
            return None
        hi = 1.0
        for _ in range(RANGE_FLOOR_STEPS):
            mid = math.sqrt(lo * hi)
            if above(mid):
                lo = mid
            else:
                hi = mid
        return np.asarray(origin, dtype=float).copy(), lo * rho

    def range_floor(self, position) -> float | None:
        """Before the source enters: a distance from ``position`` the source is beyond at
        one-sided 1 sigma (the last entry test's range profile), when that profile says the
        pseudo-linear estimate is too near; None otherwise (entered, no profile, the range
        bounded, or the pseudo-linear range plausible). From the profile's origin ``o``:
        ``rho_low - |position - o|`` (the triangle inequality). Computed on the first call
        after an entry test and kept (its value depends only on that test's data)."""
        f = self._range_floor
        if self._entered or f is None:
            return None
        if f[0] == "pending":
            f = self._range_floor = ("done", self._near_range(*f[1:]))
        if f[1] is None:
            return None
        o, rho_low = f[1]
        return max(0.0, rho_low - float(np.hypot(*(np.asarray(position, dtype=float)[:2] - o))))

    def _check_stuck(self) -> None:
        """Re-solve the source from range hypotheses (poses held at their estimates) each
        time the bearings in the graph have grown by ``resolve_growth``; when that lowers
        their chi^2 by more than ``resolve_chi2`` and lies more than RESOLVE_SIGMAS from the
        estimate (under its covariance: a stuck solution is far, not a nudge that the
        approximate rows of the check would prefer), rebuild the smoother there. Amortised
        O(1) a bearing; a rebuild is O(window + archive)."""
        c = self.config
        n = self.archived_bearings + self.window_bearings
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
        d = np.asarray(sol.source, dtype=float) - self._source
        try:
            far = float(d @ np.linalg.solve(self._source_cov, d)) > RESOLVE_SIGMAS**2
        except (np.linalg.LinAlgError, TypeError, ValueError):
            far = True
        if now - sol.chi2 > c.resolve_chi2 and far:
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
            rows = tr.steps.rows[:index]
            d = np.ascontiguousarray(rows[:, :2])
            pose[:2] = start[:2] + c.motion.mean_step(d.sum(axis=0))    # the odometry factors' mean steps
            pose[2] = float(rows[-1, 2])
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
        for key, groups in self._merged.items():
            for frame, m in groups.items():
                graph.add(self._merged_factor(key, frame, m))
                tags.append(("merged", m))
        s0 = np.asarray(source, dtype=float)
        frames = {v: (arc.frame, arc.chain) for v, arc in self._archives.items()}   # restored if GTSAM refuses
        for v, f in self._archive_factors(s0, values, force=True):
            graph.add(f)
            tags.append(("chunk", v))
        try:
            smoother.update(graph, values, stamps)
            indices = list(smoother.getISAM2Result().getNewFactorsIndices())
        except RuntimeError as exc:
            for v, (fr, ch) in frames.items():
                self._archives[v].frame, self._archives[v].chain = fr, ch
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
            elif tag[0] == "merged":
                tag[1].index = i
        self._window = window
        self._refresh_estimates(full=True)
        self._gate_covs = {}
        self._source = np.asarray(self._smoother.calculateEstimatePoint2(SOURCE_KEY), dtype=float).copy()
        self._source_cov = self._source_marginal()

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
        self._merged, self._merge_pending = {}, []
        self._gate_covs = {}
        self._archives = {v: BearingArchive(self.store) for v in self.tracks}
        self._chunks = {}
        self._pending_on = {}
        self._entered = False
        self._source = self._source_cov = None
        self._pending_from = 0
        self._outlier_set, self.outlier_indices, self.outliers = set(), [], 0
        self._gate_recent.clear()
        self._innovations = InnovationSum()   # the variance test restarts with the estimate
        self._entry_try, self._entry_mark, self._check_mark = None, 0, 0
        self._range_floor = None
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
