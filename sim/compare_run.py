"""One Monte Carlo run of the criterion comparison, in-process (no Zenoh).

Simulated robot (paper §3.3, DESIGN §3):

- truth: ``u_{k+1} = u_k + r_true (cos a_true, sin a_true)`` with ``(r_true, a_true) =
  MotionNoise.sample(commanded alpha, r)`` (bounded uniform);
- odometry believes the *commanded* step: the estimator gets the world displacement
  ``r (cos alpha, sin alpha)`` and heading ``alpha``;
- bearings: the SITL's goniometer (sim.sensors.Goniometer) with the scenario's bearing
  noise, ``m = wrap(atan2(s - u_true) + e)``, in the world frame, or in the body frame of
  the true heading for ``sensor_frame = "body"``; one at the start, one after each step;
- a compass bias (the scenario's ``compass_bias_deg``, unmodelled: sim.sensors.Compass):
  the robot steers by its compass, so its true heading is ``a_true - b``, its start pose
  is given at the heading the compass reads, and a world-frame bearing is turned by it;
- the scenario's unmodelled errors (``Scenario.model_errors``; none by default): the
  goniometer's (sim.sensors.SensorErrors: a true std other than the model's, a bearing
  offset, outliers in bursts), a true step ``1 + step_scale_error`` times the commanded one,
  a compass bias growing by ``heading_drift_deg`` a step, and each bearing taken at the true
  pose ``bearing_lag_steps`` steps of travel back along the path (at the start while the
  path is shorter; the heading of the leg it is on), given to the estimator at the pose of
  its step; the bounds (CRLB, info bound, graph at truth) stay those of the stamped poses;
- headings: the service's decision rule, ``graphs.policy.next_heading``, on the knowledge
  ``graphs.policy.knowledge_from_estimator`` reads off the estimator; an oracle strategy
  (:mod:`robustloc.sim.oracle`) plans on the truth instead (the true source, the true
  positions' Fisher information) and drives the same estimator.

A fleet (a scenario with ``vehicles``, N > 1) runs in lockstep rounds, as the service's
flush plans its idle vehicles: in round k every vehicle decides in turn, vehicle 1 first,
with ``knowledge_from_estimator(..., pending=...)`` given the targets (believed position plus
a step along the heading, as the service takes them) of the vehicles that decided before
it this round; an oracle plans each vehicle in turn on the truth's information plus the
bearings at the earlier vehicles' expected targets. Then every vehicle moves (its own
motion draw) and takes its bearing, and the estimator gets every vehicle's odometry and
bearing and makes **one** update. A row is a round: the fleet's source estimate, error,
NEES and the bounds (CRLB and info bound over every vehicle's true positions); its robot
columns are vehicle 1's; :attr:`RunResult.paths` has every vehicle's (:data:`PATH_COLUMNS`).
With one vehicle the loop is the one-robot run, row for row (tests/compare_reference.py).

Randomness: the run's :class:`numpy.random.SeedSequence` is ``SeedSequence([seed, run])``;
``sim.sensors.noise_streams`` spawns three independent streams from it (motion, bearing,
strategy), as it does for a SITL rover seeded ``[seed, run]``. Vehicle v > 1 of a fleet has
its own, from ``SeedSequence([seed, run, v])`` (:func:`vehicle_seed`). The streams of run i
are the same for every strategy, so strategies see the same noise draws step by step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from robustloc.errors import RobustlocError
from robustloc.graphs.batch import marginal_at
from robustloc.graphs.estimator import EstimatorConfig, gate_restarts_counted, make_estimator
from robustloc.graphs.models import azimuth_gradient
from robustloc.graphs.policy import Decision, knowledge_from_estimator, next_heading, parse_rule, planner_error_decision
from robustloc.graphs.records import model_floors
from robustloc.sim.oracle import info_bound, information_det, is_oracle, oracle_heading, oracle_horizon
from robustloc.sim.scenarios import Scenario
from robustloc.sim.sensors import Compass, Goniometer, SensorErrors, fleet_seed, noise_streams

#: runs.csv columns, in order. Units: m, rad; ``crlb`` = sqrt(tr(J^-1)) m and ``info_bound`` =
#: det(J)^(-1/4) m (sim.oracle.info_bound) of the known-position Fisher information J of the
#: path so far at the truth; nan when undefined. ``seed`` is the run's seed word,
#: ``run_seed(seed, run).generate_state(1)[0]`` (32 bits), not the comparison's seed.
COLUMNS = ("strategy", "estimator", "run", "seed", "step", "true_x", "true_y", "est_x", "est_y", "error",
           "observable", "robot_x", "robot_y", "distance", "heading", "criterion", "criterion_value",
           "mode", "crlb", "nees", "info_bound")
#: paths.csv columns (a fleet's comparison, sim.compare): every vehicle's robot_x ... mode of
#: runs.csv, one row per (strategy, run, step, vehicle)
VEHICLE_COLUMNS = ("robot_x", "robot_y", "distance", "heading", "criterion", "criterion_value", "mode")
PATH_COLUMNS = ("strategy", "run", "step", "vehicle") + VEHICLE_COLUMNS


@dataclass(frozen=True)
class RunSpec:
    """One (strategy, run) of a comparison. ``seed``: base seed; ``run``: run index."""

    scenario: Scenario
    strategy: str
    estimator: str
    run: int
    seed: int
    steps: int
    guard: bool = True
    candidates: int = 360
    #: a fleet's vehicles see the targets decided before them in the round (the service's
    #: rule); False ignores them, each vehicle planning as if alone: a measurement of what the
    #: fleet rule is worth (benchmarks/fleet_rule.py), no rule the service runs
    share_targets: bool = True
    #: the rule's horizon (graphs.policy.Rule.horizon; None: the rule name's): a diagnostic
    #: (benchmarks/horizon.py), no setting of the comparison
    horizon: int | None = None
    #: the estimator's published source covariance (EstimatorConfig.covariance_scale): it
    #: moves only runs.csv's nees column, never a decision (the planner reads the model's)
    covariance_scale: str = "model"


@dataclass(frozen=True)
class RunResult:
    """Rows (tuples in COLUMNS order, floats unformatted), wall and CPU time of the run (s),
    estimator failures (GTSAM updates rolled back)."""

    spec: RunSpec
    rows: tuple
    seconds: float
    failures: int
    cpu_seconds: float = 0.0
    crash: str = ""            # "step k: Type: message" when the estimator raised, "step k, vehicle v:
                               # planner Type: message" when the planner raised an error not the
                               # project's own; the run then drives on blind (no new estimate) so
                               # every run has ``steps`` rows, and counts as an exception
    planner_errors: int = 0    # plans that raised; the fallback heading was used instead
    paths: tuple = ()          # one row per (step, vehicle), in PATH_COLUMNS order
    #: m, the CRLB with uncertain positions after the last step: the source marginal of the
    #: run's whole graph at the true source and poses (:func:`graph_bound`), or, when the
    #: scenario's noise is below the estimator's floors (graphs.records.model_floors), the
    #: same bound under the scenario's own noise (:func:`true_noise_bound`)
    graph_bound: float = math.nan
    #: m, :func:`graph_bound` (the estimator's model, floors applied) whatever the floors
    model_bound: float = math.nan
    #: restarts from the records because the gate refused most new bearings (the graph
    #: estimator's ``restarts``; 0 for the implicit one)
    gate_restarts: int = 0
    #: the bearings' variance factor at the last update, the one the service's health shows
    #: (graphs.records.EstimatorBase.variance_test: the graph's normalised innovations, the
    #: implicit's residuals; about 1 when the bearing noise model is right; no truth needed);
    #: nan unless the source is observable at the last step
    residual_ms: float = math.nan


def run_seed(seed: int, run: int) -> np.random.SeedSequence:
    """The run's seed sequence: ``SeedSequence([seed, run])`` (same for every strategy)."""
    return np.random.SeedSequence([int(seed), int(run)])


def vehicle_seed(seed: int, run: int, vehicle: int) -> np.random.SeedSequence:
    """Vehicle ``vehicle``'s seed sequence in run ``run``: the run's (:func:`run_seed`) for
    vehicle 1, ``SeedSequence([seed, run, vehicle])`` for the others (a SITL rover seeded so
    meets the same noise)."""
    return fleet_seed([int(seed), int(run)], vehicle)


class CrlbAccumulator:
    """Cramér-Rao bound of a driven path with known positions (DESIGN §4).

    ``J = sum_k g_k g_k^T / sigma_m^2``, ``g_k = azimuth_gradient(s*, u_k)`` at the true source
    and true positions; :meth:`sqrt_trace` = sqrt(tr(J^-1)) in m, inf while J has rank < 2.
    """

    def __init__(self, source, bearing_std: float) -> None:
        self.source = np.asarray(source, dtype=float)
        self.inv_var = 1.0 / float(bearing_std) ** 2
        self.info = np.zeros((2, 2))

    def bearing_info(self, position) -> np.ndarray:
        """g g^T / sigma_m^2 of one bearing from ``position`` (m) at the true source."""
        g = azimuth_gradient(self.source, np.asarray(position, dtype=float))
        return np.outer(g, g) * self.inv_var

    def add(self, position) -> None:
        self.info += self.bearing_info(position)

    def sqrt_trace(self) -> float:
        return crlb_sqrt_trace(self.info)

    def with_bearings(self, positions) -> np.ndarray:
        """J plus the information of bearings from ``positions`` (P, 2) (a copy; J unchanged)."""
        info = self.info.copy()
        for p in positions:
            info += self.bearing_info(p)
        return info


def crlb_sqrt_trace(info) -> float:
    """sqrt(tr(J^-1)) of a 2x2 information matrix; inf when J is (numerically) singular."""
    j = np.asarray(info, dtype=float)
    det = information_det(j)
    if det == 0.0:
        return math.inf
    return math.sqrt((j[0, 0] + j[1, 1]) / det)          # tr(J^-1) = tr(J) / det(J) for 2x2


def crlb_of_path(source, positions, bearing_std: float) -> float:
    """sqrt(tr(J^-1)) for bearings from ``positions`` (K, 2) to ``source`` with std sigma_m (rad)."""
    acc = CrlbAccumulator(source, bearing_std)
    for p in np.asarray(positions, dtype=float).reshape(-1, 2):
        acc.add(p)
    return acc.sqrt_trace()


def lagged_pose(path, lag: float) -> tuple[np.ndarray, float]:
    """(position (2,) m, heading rad) ``lag`` steps of travel back from the last pose of
    ``path`` (true (x, y, heading) after each step, the start first), linear along the leg it
    falls on, with that leg's heading; the start pose when the path is shorter."""
    j = len(path) - 1 - lag
    if j <= 0:
        return np.array(path[0][:2], dtype=float), float(path[0][2])
    i = int(math.floor(j))
    f = j - i
    a = np.array(path[i][:2], dtype=float)
    if f == 0.0:
        return a, float(path[i][2])
    b = np.array(path[i + 1][:2], dtype=float)
    return a + f * (b - a), float(path[i + 1][2])


def _nees(err: np.ndarray, cov) -> float:
    if cov is None:
        return math.nan
    c = np.asarray(cov, dtype=float)
    if c.shape != (2, 2):
        return math.nan
    # on Python floats: the same IEEE operations as on numpy's scalars, without their overhead
    (c00, c01), (c10, c11) = c.tolist()
    if not (math.isfinite(c00) and math.isfinite(c01) and math.isfinite(c10) and math.isfinite(c11)):
        return math.nan
    det = c00 * c11 - c01 * c10
    if not det > 0:
        return math.nan
    x, y = np.asarray(err, dtype=float).tolist()
    return (c11 * x * x - 2.0 * c01 * x * y + c00 * y * y) / det


def graph_bound(est, source, poses: dict) -> float:
    """sqrt(tr) (m) of the source marginal of ``est``'s full Gaussian graph (start priors,
    odometry, every bearing) linearised at the true ``source`` and ``poses`` (vehicle ->
    (N, 3) true x, y, heading): the Cramer-Rao bound with uncertain positions, the one
    matching the graph's model (DESIGN §4, graphs.batch.marginal_at); nan when the source is
    unconstrained there."""
    try:
        cov = marginal_at(est, source, {v: np.asarray(p, dtype=float) for v, p in poses.items()})
    except RobustlocError:
        return math.nan
    tr = float(np.trace(cov))
    return math.sqrt(tr) if math.isfinite(tr) and tr > 0 else math.nan


def true_noise_bound(scn: Scenario, est, source, poses: dict) -> float:
    """sqrt(tr) (m) of the Cramer-Rao bound with uncertain positions under the scenario's
    own noise, none of the estimator's floors applied (records.model_floors): what
    :func:`graph_bound` is when the model is the truth's, for a truth quieter than the
    floors. Gaussian-equivalent, linearised at the true ``source`` and ``poses`` (vehicle ->
    (N, 3)), with the sim's truth: an exact start; step i (as recorded, length r) has a
    relative length error (std sigma_rel, along-track r times it) and a heading error e_i
    (std sigma_a) that turns the step (cross-track r e_i) and is the heading of pose i + 1; each bearing of std ``scn.bearing_std``. With
    bearing k = g_k . s - g_k . u_k (- theta_k, body frame) + n_k and the step errors as
    nuisance, ``J = G^T C^-1 G``, ``C = sigma_m^2 I + L diag(var) L^T`` (L: the bearings'
    derivatives in the step errors); finite when the odometry is exact (then the
    known-position CRLB); nan when the source is unconstrained."""
    rows = np.asarray(est.bearings.array, dtype=float)
    src = np.asarray(source, dtype=float)
    motion = scn.motion_noise
    offsets, along, cross, col = {}, {}, {}, 0
    for v, tr in est.tracks.items():                   # two error columns per step of each vehicle
        d = np.array([np.asarray(dv, dtype=float) for dv, _h in tr.steps]).reshape(-1, 2)   # as recorded
        offsets[v], along[v], cross[v] = col, d, np.column_stack([-d[:, 1], d[:, 0]])   # r a_hat, r t_hat
        col += 2 * len(d)
    g = np.empty((len(rows), 2))
    lmat = np.zeros((len(rows), col))
    for j, (v, k, _m, body, _s) in enumerate(rows.tolist()):
        v, k = int(v), int(k)
        g[j] = azimuth_gradient(src, np.asarray(poses[v], dtype=float)[k, :2])
        o = offsets[v]
        # the steps before pose k move u_k: d m / d (relative length error), d m / d e_i
        lmat[j, o:o + 2 * k:2] = -(along[v][:k] @ g[j])
        lmat[j, o + 1:o + 2 * k:2] = -(cross[v][:k] @ g[j])
        if body and k > 0:
            lmat[j, o + 2 * (k - 1) + 1] -= 1.0                # the heading of pose k is step k-1's
    var = np.tile([motion.along_rel_std ** 2, motion.cross_rel_std ** 2], col // 2)   # the exact moments
    c = scn.bearing_std ** 2 * np.eye(len(rows)) + (lmat * var) @ lmat.T
    try:
        info = g.T @ np.linalg.solve(c, g)
        tr = float(np.trace(np.linalg.inv(info)))
    except np.linalg.LinAlgError:
        return math.nan
    return math.sqrt(tr) if math.isfinite(tr) and tr > 0 else math.nan


def _decide(est, snap, vehicle: int, rule, spec: RunSpec, k: int, pending, rng,
            reference_range: float) -> tuple[Decision, int, str]:
    """The service's decision for ``vehicle`` at round ``k`` (graphs.policy), 1 when the
    planner refused with one of the project's errors (the fallback heading, perpendicular to
    its latest bearing, is used: graphs.policy.planner_error_decision, as the service), and
    the one-line reason of any other error it raised (a numeric failure, a bug: the same
    fallback, and the run records it as its crash, :func:`_simulate_run`), else ""."""
    scn = spec.scenario
    know = knowledge_from_estimator(est, snap, vehicle, rule, step=scn.step, motion=scn.motion_noise,
                                    bearing_std=scn.bearing_std, model_sigma=scn.model_sigma, pending=pending,
                                    pending_vehicles=range(1, len(pending) + 1),
                                    reference_range=reference_range, steps_left=spec.steps - k + 1)
    try:
        return next_heading(know, rule, rng), 0, ""
    except RobustlocError:
        return planner_error_decision(know), 1, ""
    except Exception as exc:  # noqa: BLE001 - one run's bug must not lose the comparison's other runs
        first = (str(exc).strip().splitlines() or [""])[0]
        return planner_error_decision(know), 1, f"step {k}, vehicle {vehicle}: planner {type(exc).__name__}: {first}"


def simulate_run(spec: RunSpec) -> RunResult:
    """Drive one run of ``spec.steps`` rounds and return one row per round (1..steps) and one
    path row per (round, vehicle) (module docstring: the fleet's lockstep rounds). The
    estimator's gate restarts are counted in the result (:attr:`RunResult.gate_restarts`) and
    said once for the scenario (:func:`robustloc.sim.compare.gate_restart_lines`), not logged one by one."""
    with gate_restarts_counted():
        return _simulate_run(spec)


def _simulate_run(spec: RunSpec) -> RunResult:
    t0, c0 = time.perf_counter(), time.process_time()
    scn = spec.scenario
    n = scn.n_vehicles
    ids = range(1, n + 1)
    streams = [noise_streams(vehicle_seed(spec.seed, spec.run, v)) for v in ids]   # (motion, bearing, strategy)
    seed_word = int(run_seed(spec.seed, spec.run).generate_state(1)[0])
    src = scn.source_array
    u_true = [p.copy() for p in scn.starts]
    believed = [p.copy() for p in scn.starts]      # what each rover's odometry says (its telemetry)
    th_true = list(scn.start_headings)
    motion, step, noise = scn.motion_noise, scn.step, scn.bearing_noise_model
    frame = scn.sensor_frame
    compasses = [Compass(b) for b in scn.compass_biases]       # truth: the estimator never knows them
    drift, lag, stretch = math.radians(scn.heading_drift_deg), scn.bearing_lag_steps, 1.0 + scn.step_scale_error
    errors = SensorErrors.of(scn)
    gonio = [Goniometer(src, frame, st[1], c, errors) for st, c in zip(streams, compasses)]
    oracle = is_oracle(spec.strategy)
    rule = None if oracle else parse_rule(spec.strategy, guard=spec.guard, candidates=spec.candidates,
                                           horizon=spec.horizon)
    initial_range = [float(np.hypot(*(src - u))) for u in u_true]
    est = make_estimator(spec.estimator, EstimatorConfig(bearing_std=scn.bearing_std, motion=motion,
                                                         covariance_scale=spec.covariance_scale))
    for v in ids:      # at the start heading its compass reads (its ATTITUDE, for the service)
        est.add_vehicle(v, (u_true[v - 1][0], u_true[v - 1][1], compasses[v - 1].reads(th_true[v - 1])))
    crlb = CrlbAccumulator(src, scn.bearing_std)
    true_poses = {v: [(*u_true[v - 1], th_true[v - 1])] for v in ids}     # for graph_bound at the end

    def bearing(i: int) -> float:
        if not lag:
            return gonio[i].measure(i + 1, 0.0, u_true[i], th_true[i], noise).azimuth
        return gonio[i].measure(i + 1, 0.0, *lagged_pose(true_poses[i + 1], lag), noise).azimuth

    for i in range(n):
        est.add_bearing(i + 1, bearing(i), frame=frame)
        crlb.add(u_true[i])
    snap = est.update()
    rows, paths = [], []
    failures = planner_errors = 0
    crash = ""
    alpha = [float(est.pose(v)[2]) for v in ids]
    for k in range(1, spec.steps + 1):
        decisions, pending, moves = [], [], []
        for i in range(n):        # each vehicle in turn, seeing the targets decided before it this round
            if oracle:
                info = crlb.with_bearings([u_true[j] + moves[j] for j in range(i)] if spec.share_targets else ())
                dec = oracle_heading(info, src, u_true[i], step=step, bearing_std=scn.bearing_std,
                                     initial_range=initial_range[i],
                                     horizon=oracle_horizon(spec.strategy, spec.steps - k + 1),
                                     candidates=spec.candidates)
            elif not crash:
                dec, failed, crash = _decide(est, snap, i + 1, rule, spec, k, pending if spec.share_targets else (),
                                             streams[i][2], initial_range[i])
                planner_errors += failed
            else:
                # after an exception the run drives on blind (as it did; its crash says which)
                dec = Decision(alpha[i], math.nan, "", "planner-crash" if ": planner " in crash else "estimator-crash")
            alpha[i] = dec.heading
            decisions.append(dec)
            moves.append(step * np.array([math.cos(alpha[i]), math.sin(alpha[i])]))   # the commanded step
            # its target, as the service takes it: the believed (dead-reckoned) position plus the step
            pending.append(believed[i] + moves[i])
        measured = []
        if drift:         # the compass bias of step k, by which each vehicle steers and reads
            compasses = [Compass(b + k * drift) for b in scn.compass_biases]
            for g, c in zip(gonio, compasses):
                g.compass = c
        for i in range(n):        # every vehicle moves (its own motion draw), then takes its bearing
            r_true, a_true = motion.sample(streams[i][0], alpha[i], step)
            a_true = compasses[i].steers(a_true)      # it steers by its compass
            if stretch != 1.0:
                r_true *= stretch
            u_true[i] = u_true[i] + r_true * np.array([math.cos(a_true), math.sin(a_true)])
            th_true[i] = a_true
            true_poses[i + 1].append((*u_true[i], th_true[i]))
            measured.append(bearing(i))
            believed[i] = pending[i]
            crlb.add(u_true[i])
        if not crash:
            try:
                for i in range(n):
                    est.add_odometry(i + 1, moves[i], alpha[i])
                    est.add_bearing(i + 1, measured[i], frame=frame)
                snap = est.update()       # one update per round, as the service's flush
            except (RobustlocError, RuntimeError, IndexError, ValueError) as exc:
                # an estimator bug must not kill a whole comparison: record it, count the run
                first = (str(exc).strip().splitlines() or [""])[0]
                crash = f"step {k}: {type(exc).__name__}: {first}"
                snap = None
        if snap is not None and snap.failure:
            failures += 1
        if snap is not None and snap.source is not None:
            e = snap.source - src
            ex, ey, err = float(snap.source[0]), float(snap.source[1]), float(np.hypot(*e))
            nees = _nees(e, snap.source_cov) if snap.observable else math.nan
        else:
            ex = ey = err = nees = math.nan
        vehicle_cols = [(float(u_true[i][0]), float(u_true[i][1]), float(np.hypot(*(src - u_true[i]))), alpha[i],
                         decisions[i].used, decisions[i].score, decisions[i].mode) for i in range(n)]
        rows.append((spec.strategy, spec.estimator, spec.run, seed_word, k, float(src[0]), float(src[1]),
                     ex, ey, err, int(bool(snap is not None and snap.observable)), *vehicle_cols[0],
                     crlb.sqrt_trace(), nees, info_bound(crlb.info)))
        paths.extend((spec.strategy, spec.run, k, i + 1, *vehicle_cols[i]) for i in range(n))
    model = bound = residual = math.nan
    if not crash:
        model = bound = graph_bound(est, src, true_poses)
        if model_floors(scn.bearing_std, motion, step):
            bound = true_noise_bound(scn, est, src, true_poses)
        if snap is not None and snap.source is not None and snap.observable:    # not at a placeholder
            vt = est.variance_test
            residual = vt.factor if vt is not None else math.nan
    return RunResult(spec, tuple(rows), time.perf_counter() - t0, failures, time.process_time() - c0, crash,
                     planner_errors, tuple(paths), bound, model, int(getattr(est, "restarts", 0)), residual)
