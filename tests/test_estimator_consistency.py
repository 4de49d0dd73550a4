"""GraphEstimator against the batch optimum, its NEES at every step, its robust bearings.

Runs are simulated with the grid benchmark's own driver (benchmarks/estimator_grid.py:
circle at the initial range, commanded odometry, noisy truth), seeded, CI-sized.
"""

import functools
import importlib.util
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from robustloc.errors import InputError, RobustlocError
from robustloc.graphs import estimator as E
from robustloc.graphs.batch import batch_optimum
from robustloc.graphs.models import MotionNoise, azimuth, motion_step, uniform_std, wrap_angle

_spec = importlib.util.spec_from_file_location(
    "estimator_grid", Path(__file__).resolve().parents[1] / "benchmarks" / "estimator_grid.py")
grid = importlib.util.module_from_spec(_spec)
sys.modules["estimator_grid"] = grid           # dataclasses look their module up
_spec.loader.exec_module(grid)

SIGMA = uniform_std(math.radians(10.0))


def _no_bound(*_args, **_kwargs):
    raise RobustlocError("not computed here")


def _simulate(case, seed, config=None, batch=True) -> dict:
    """``grid.simulate`` without the bound it computes after the run (``marginal_at``: the
    whole graph's marginal at the truth, 4-5 % of a run's CPU), which no test here reads: the
    driver's own fallback (``crlb`` nan) in its place. The run and its estimator are as they were."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(grid, "marginal_at", _no_bound)
        return grid.simulate(case, seed, config or E.EstimatorConfig(), batch=batch)


def _runs(case, seeds, config=None, batch=True):
    return [_simulate(case, s, config, batch=batch) for s in seeds]


@pytest.mark.parametrize("name,per_run", [
    ("far-5x-paper", 0.25),      # the users' case: source 5 m, 120 steps of 0.01 m
    ("student-t", 0.25),         # heavy-tailed bearings (nu = 3)
    ("odometry-100x", 0.25),     # odometry errors 100x the paper's
])
def test_incremental_matches_the_batch_optimum(name, per_run):
    """Over 12 seeded runs: median final error within 1.1x the batch optimum's on the same
    records, and in every run the two estimates within ``per_run`` batch sigmas (the
    smoother and the batch solve the same problem; what is left is the linearisation of
    the marginalised window and the archive's bridge approximation)."""
    case = grid.CASES[name]
    src = case.distance * np.array([math.cos(math.radians(case.direction)), math.sin(math.radians(case.direction))])
    errs, berrs, gaps = [], [], []
    for seed in range(12):
        est = _final_estimator(name, seed)
        ref = batch_optimum(est)
        s = est.source_estimate()
        errs.append(np.linalg.norm(s - src))
        berrs.append(np.linalg.norm(ref.source - src))
        gaps.append(np.linalg.norm(s - ref.source) / math.sqrt(np.linalg.eigvalsh(ref.source_cov)[-1]))
    assert np.median(errs) <= 1.1 * np.median(berrs)
    assert max(gaps) < per_run, np.round(gaps, 3)


def _estimator_after(case, seed, config=None):
    """The estimator of one simulated run, at its last step."""
    holder = {}
    real = E.GraphEstimator.__init__

    def spy(self, cfg=None):
        real(self, cfg)
        holder["est"] = self

    E.GraphEstimator.__init__ = spy
    try:
        _simulate(case, seed, config, batch=False)
    finally:
        E.GraphEstimator.__init__ = real
    return holder["est"]


@functools.lru_cache(maxsize=None)
def _final_estimator(name: str, seed: int):
    """``_estimator_after(grid.CASES[name], seed)``, simulated once for the module, for the
    tests that only read it: test_far_source_enters_without_short_range_bias reads six of
    the far case's runs that test_incremental_matches_the_batch_optimum reads too."""
    return _estimator_after(grid.CASES[name], seed)


@pytest.mark.parametrize("name,n", [("gaussian", 48), ("odometry-50x", 40)])
def test_nees_band_at_every_checkpoint(name, n):
    """Mean NEES over ``n`` seeded runs at every 10th step once half the runs have entered.

    For a consistent estimator NEES ~ chi^2(2): the mean of n has std 2/sqrt(n) (0.29 for
    n = 48, 0.32 for n = 40), so the band [1, 4] lies more than 3 std from 2 on either
    side. ``odometry-50x`` is where archiving bearings as independent failed (NEES 5-22):
    there the position random walk dominates the error."""
    case = grid.CASES[name]
    runs = _runs(case, range(1000, 1000 + n), batch=False)
    nees = np.array([r["nees"] for r in runs])
    entered = np.isfinite(nees)
    first = int(np.argmax(entered.mean(axis=0) >= 0.5))
    assert entered[:, -1].all()
    means = [np.mean(nees[entered[:, j], j]) for j in range(first, nees.shape[1], 10)] + [np.mean(nees[:, -1])]
    assert len(means) >= 5
    assert all(1.0 <= m <= 4.0 for m in means), np.round(means, 2)


def drive(est, steps, seed=0, inject=None, source=np.array([0.0, 1.0]), each=None):
    """Paper circle; ``inject = (step, offset)`` adds one extra bearing ``offset`` rad off;
    ``each(est, snapshot)`` after every update."""
    rng = np.random.default_rng(seed)
    u = np.zeros(2)
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    snaps = []
    for k in range(steps + 1):
        if k:
            a = azimuth(source, u) + math.pi / 2
            r, at = MotionNoise().sample(rng, a, 0.01)
            u = motion_step(u, at, r)
            est.add_odometry(1, 0.01 * np.array([math.cos(a), math.sin(a)]), a)
        est.add_bearing(1, wrap_angle(azimuth(source, u) + rng.uniform(-math.radians(10), math.radians(10))))
        if inject is not None and k == inject[0]:
            est.add_bearing(1, wrap_angle(azimuth(source, u) + inject[1]))
        snaps.append(est.update())
        if each is not None:
            each(est, snaps[-1])
    return snaps


@pytest.mark.parametrize("at", [5, 80])     # before the source enters, and after
def test_injected_outlier_is_counted_kept_and_does_not_drag(at):
    clean = drive(E.GraphEstimator(), 120, seed=3)
    est = E.GraphEstimator()
    dirty = drive(est, 120, seed=3, inject=(at, math.radians(120.0)))
    sig = math.sqrt(np.linalg.eigvalsh(clean[-1].source_cov)[-1])
    assert np.linalg.norm(dirty[-1].source - clean[-1].source) < sig
    assert est.outliers == 1
    assert len(est.bearings) == len(clean) + 1           # kept in the records
    idx = est.outlier_indices[0]
    assert abs(wrap_angle(est.bearings[idx].azimuth - est.bearings[idx - 1].azimuth)) > math.radians(90)


def test_a_bearing_let_in_while_the_estimate_was_uncertain_is_refused_once_it_has_converged(monkeypatch):
    """A bearing 31.5 deg off (5.5 sigma) one step after the source entered is within its
    predicted spread then (the source still uncertain), so the online gate lets it in; at
    the converged estimate it fails the gate (``_regate``), and the estimator restarts from
    its records without it: the final estimate is the clean run's, and the bearing is the
    one counted. Without the re-gate it stays in the graph and the estimate is 0.28 sigma
    away (measured)."""
    clean = drive(E.GraphEstimator(), 120, seed=3)
    first = next(i for i, s in enumerate(clean) if s.observable)
    inject = (first + 1, math.radians(31.5))
    est = E.GraphEstimator()
    dirty = drive(est, 120, seed=3, inject=inject)
    assert est.regates == 1 and est.outliers == 1
    idx = est.outlier_indices[0]
    assert abs(wrap_angle(est.bearings[idx].azimuth - est.bearings[idx - 1].azimuth)) > math.radians(25)
    sig = math.sqrt(np.linalg.eigvalsh(clean[-1].source_cov)[-1])
    # the restart relinearises elsewhere than the clean run: measured 6e-6 sigma, 5e-5 relative
    assert np.linalg.norm(dirty[-1].source - clean[-1].source) < 1e-3 * sig
    assert np.allclose(dirty[-1].source_cov, clean[-1].source_cov, rtol=1e-3)
    assert all(s.observable for s in dirty[first:])          # the restart re-entered at once
    monkeypatch.setattr(E.GraphEstimator, "_regate", lambda self: False)
    kept = E.GraphEstimator()
    stale = drive(kept, 120, seed=3, inject=inject)
    assert kept.outliers == 0 and np.linalg.norm(stale[-1].source - clean[-1].source) > 0.1 * sig


def test_outlier_handling_is_deterministic():
    """Same input, same bits: the service replays journals."""
    a, b = E.GraphEstimator(), E.GraphEstimator()
    sa = drive(a, 100, seed=8, inject=(60, 2.0))
    sb = drive(b, 100, seed=8, inject=(60, 2.0))
    assert a.outlier_indices == b.outlier_indices == [61]
    for x, y in zip(sa, sb):
        assert (x.source is None) == (y.source is None)
        if x.source is not None:
            assert np.array_equal(x.source, y.source) and np.array_equal(x.source_cov, y.source_cov)


def test_stuck_solution_is_re_solved():
    """Put the smoother at a wrong source (what a biased entry used to do); the next
    re-solve check finds the lower chi^2 and rebuilds there."""
    est = E.GraphEstimator()
    snaps = drive(est, 60, seed=2)
    good = snaps[-1].source.copy()
    est._rebuild(np.array([0.0, 0.25]))              # far from the optimum near (0, 1)
    est._check_mark = 0                              # check at the next update
    s = drive_more(est, 1, seed=2)
    assert est.resolves >= 1
    assert np.linalg.norm(s.source - good) < math.sqrt(np.linalg.eigvalsh(s.source_cov)[-1])


def drive_more(est, steps, seed):
    rng = np.random.default_rng(seed + 99)
    src = np.array([0.0, 1.0])
    for _ in range(steps):
        u = est.pose(1)[:2]
        a = azimuth(src, u) + math.pi / 2
        est.add_odometry(1, 0.01 * np.array([math.cos(a), math.sin(a)]), a)
        est.add_bearing(1, wrap_angle(azimuth(src, u + 0.01 * np.array([math.cos(a), math.sin(a)]))
                                      + rng.uniform(-0.1, 0.1)))
        s = est.update()
    return s


def test_rebuild_at_the_same_source_keeps_the_solution():
    """The window prior of a rebuild is the exact marginal of the dropped chain."""
    est = E.GraphEstimator(E.EstimatorConfig(motion=MotionNoise(0.5, math.radians(5.0))))
    snaps = drive(est, 80, seed=4)
    before, cov = snaps[-1].source.copy(), snaps[-1].source_cov.copy()
    est._rebuild(before)
    assert np.linalg.norm(est._source - before) < 1e-2 * math.sqrt(np.trace(cov))
    assert np.allclose(est._source_cov, cov, rtol=0.05)   # the chain marginal, relinearised in Pose2


@pytest.mark.parametrize("scale", [1.0, 100.0])
def test_short_window_matches_full_smoothing_when_odometry_dominates(scale):
    """The archive conditioned on the oldest window pose keeps the random walk's
    correlation: a window of 5 gives the full smoother's covariance within 5 % and its
    estimate within 0.15 sigma, also at 100x the paper's odometry errors (100 % step and
    10 deg heading bounds: what is left is the linearisation of the marginalised window).
    Archived bearings treated as independent gave 0.73x the variance along track here."""
    motion = MotionNoise(0.01 * scale, math.radians(0.1) * scale)
    short = drive(E.GraphEstimator(E.EstimatorConfig(lag=5, motion=motion)), 120, seed=6)
    full = drive(E.GraphEstimator(E.EstimatorConfig(lag=100_000, motion=motion)), 120, seed=6)
    sig = math.sqrt(np.linalg.eigvalsh(full[-1].source_cov)[-1])
    assert np.linalg.norm(short[-1].source - full[-1].source) < 0.15 * sig
    assert np.allclose(short[-1].source_cov, full[-1].source_cov, rtol=0.05)


def test_far_source_enters_without_short_range_bias():
    """The users' far case: wherever the source enters, its range at entry is not the
    pseudo-linear estimate's short range (0.02-0.4 m for a source 5 m away)."""
    for seed in range(6):
        est = _final_estimator("far-5x-paper", seed)
        assert est.observable
        rng = float(np.linalg.norm(est._source_prior[0]))
        assert rng > 1.5, rng


def test_before_entry_the_estimate_is_the_maximum_likelihood_not_the_short_pseudo_linear():
    """Before the source enters (far source, step 60 of the users' case), what an update
    reports -- and the planner plans on -- is the entry test's source-only maximum
    likelihood once its range is bounded at 1 sigma, not the pseudo-linear estimate biased
    short. Over 24 seeded runs, where the two differ (13 runs measured) the maximum
    likelihood is the closer in all but at most one (a sign test, p < 0.002 under no
    difference), and the median error reported is below 0.6x the pseudo-linear one's
    (measured 1.44 m vs 4.51 m)."""
    case = replace(grid.CASES["far-5x-paper"], steps=60)
    src = np.array([0.0, 5.0])
    ml, pl = [], []
    for seed in range(24):
        est = _estimator_after(case, seed)
        snap = est.update()
        if snap.observable:
            continue
        x_pl, _cov, _why = est.observability()
        assert snap.source is not None and snap.source_cov is not None
        ml.append(np.linalg.norm(snap.source - src))
        pl.append(np.linalg.norm(x_pl - src))
    ml, pl = np.array(ml), np.array(pl)
    differ = ml != pl
    assert differ.sum() >= 10, differ.sum()
    assert (ml[differ] < pl[differ]).sum() >= differ.sum() - 1
    assert np.median(ml) < 0.6 * np.median(pl), (np.median(ml), np.median(pl))


@pytest.mark.parametrize("field,value", [("robust_loss", "tukey"), ("robust_k", 0.0), ("outlier_gate", -1.0),
                                         ("resolve_chi2", float("nan")), ("resolve_growth", 0.0)])
def test_config_rejects_bad_robust_settings(field, value):
    with pytest.raises(InputError):
        replace(E.EstimatorConfig(), **{field: value})


def _drive(seed, emit, odometry=0.5, start_std=None, heading_std=None):
    """60 steps of 0.2 m on a widening curve (heading 0.1 k at step k), odometry of
    ``odometry`` times the step and 5 deg, lag 5; after each step ``emit(est, rng,
    positions, heading)`` adds its bearings (``positions``: the true ones so far). With
    ``start_std`` the start prior has that std and the true start is drawn from it.
    Returns the last snapshot and the batch optimum on the same records."""
    rng = np.random.default_rng(seed)
    extra = {} if start_std is None else {"start_position_std": start_std}
    est = E.GraphEstimator(E.EstimatorConfig(lag=5, motion=MotionNoise(odometry, math.radians(5.0)), bearing_std=0.01,
                                             heading_std=heading_std, **extra))
    pos = [np.zeros(2) if start_std is None else rng.normal(0.0, start_std, 2)]
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    for k in range(60):
        h = 0.1 * k
        d = 0.2 * np.array([math.cos(h), math.sin(h)])
        est.add_odometry(1, d, h)
        pos.append(pos[-1] + d * (1 + rng.uniform(-odometry, odometry)))
        emit(est, rng, pos, h)
        snap = est.update()
    return snap, batch_optimum(est)


#: the source of :func:`_drive`'s runs
STREAM_SOURCE = np.array([6.0, 4.0])


def _streamed(per_pose, seed, frame):
    """:func:`_drive` with ``per_pose`` bearings of sigma 0.01 rad at every pose."""
    def emit(est, rng, pos, h):
        for _ in range(per_pose):
            z = azimuth(STREAM_SOURCE, pos[-1]) + rng.normal(0.0, 0.01)
            est.add_bearing(1, z if frame == "world" else wrap_angle(z - h), sigma=0.01, frame=frame)
    return _drive(seed, emit)


def _within_the_batch(snap, best, gap, low=0.85, high=1.2, label=None):
    """The source covariance's determinant within [low, high] of the batch optimum's, and
    the estimate within ``gap`` batch standard deviations of it."""
    ratio = np.linalg.det(snap.source_cov) / np.linalg.det(best.source_cov)
    assert low < ratio < high, (label, ratio)
    d = snap.source - best.source
    assert float(np.sqrt(d @ np.linalg.solve(best.source_cov, d))) < gap, label


def _tagged_earlier(seed, back, heading_std):
    """:func:`_drive`; each step, three body-frame bearings of sigma 0.01 rad on the pose
    ``back`` poses before the latest (the start pose while there is none), as a sensor
    whose readings arrive late would tag them."""
    def emit(est, rng, pos, h):
        j = max(0, len(pos) - 1 - back)
        heading = 0.1 * (j - 1) if j else 0.0     # the heading measured after the step that reached pose j
        for _ in range(3):
            z = azimuth(STREAM_SOURCE, pos[j]) + rng.normal(0.0, 0.01)
            est.add_bearing(1, wrap_angle(z - heading), sigma=0.01, frame="body", pose_index=j)
    return _drive(seed, emit, heading_std=heading_std)


@pytest.mark.parametrize("heading_std", [1e-3, None])
def test_body_frame_bearings_on_earlier_poses_keep_the_batch_covariance(heading_std):
    """Bearings on the start pose are turned to the world frame with the start prior's
    heading and variance, not the odometry's nor the estimate they moved (the determinant
    ratio was 0.48 with a 1e-3 rad heading std and 1.52 with the default)."""
    for seed, back in ((0, 1), (1, 3)):
        snap, best = _tagged_earlier(seed, back, heading_std)
        _within_the_batch(snap, best, 0.7, label=(seed, back))


def test_a_pose_with_both_frames_keeps_the_batch_covariance():
    """One world-frame and three body-frame bearings a pose, 50x odometry and the default
    5 deg heading: all share the position's error, only the body-frame ones the heading's
    (the archive took one shared variance for the pose: determinant ratio 0.62-0.69)."""
    def emit(est, rng, pos, h):
        est.add_bearing(1, azimuth(STREAM_SOURCE, pos[-1]) + rng.normal(0.0, 0.01), sigma=0.01)
        for _ in range(3):
            z = azimuth(STREAM_SOURCE, pos[-1]) + rng.normal(0.0, 0.01)
            est.add_bearing(1, wrap_angle(z - h), sigma=0.01, frame="body")
    for seed in (0, 1):
        snap, best = _drive(seed, emit)
        _within_the_batch(snap, best, 0.3, label=seed)


def test_an_uncertain_start_is_a_free_keyframe_of_the_archive():
    """A start prior of 3 cm with 1 % odometry: the archive keeps the start's spread given
    the anchor (it fixed it, and the determinant ratio to the batch was 0.76-0.80)."""
    def emit(est, rng, pos, h):
        est.add_bearing(1, azimuth(STREAM_SOURCE, pos[-1]) + rng.normal(0.0, 0.01), sigma=0.01)
    for seed in (0, 1):
        snap, best = _drive(seed, emit, odometry=0.01, start_std=0.03)
        _within_the_batch(snap, best, 0.1, low=0.9, high=1.1, label=seed)


@pytest.mark.parametrize("per_pose,frame,gap", [(4, "world", 0.6), (20, "world", 0.7), (20, "body", 0.7)])
def test_several_bearings_a_pose_keep_the_batch_covariance_when_odometry_dominates(per_pose, frame, gap):
    """A streaming sensor with dominant odometry: the bearings of one pose share its
    error (and, in the body frame, its heading's). The source covariance stays the batch
    optimum's (determinant ratio within [0.85, 1.2]; it was 0.65 at 4 bearings a pose and
    0.21 at 20 when the archive treated them as independent) and the estimate within
    ``gap`` batch standard deviations of the optimum (measured at most 0.25 / 0.34 / 0.38
    over 10 seeds)."""
    for seed in (0, 1):
        snap, best = _streamed(per_pose, seed, frame)
        _within_the_batch(snap, best, gap, label=seed)


def test_archive_relinearises_when_the_robot_closes_in_on_the_source(monkeypatch):
    """A robot that closes in to a few mm of the source (adaptive-d, 10 % outliers, paper
    geometry): the archived bearings' Jacobians change by about shift / range, so the archive
    must be relinearised on shifts small against the source's sigma but not against the range
    (archive.RELINEARIZE_RANGE). Over 4 comparison runs, the lag-5 estimate stays within 0.5
    batch sigma of the batch optimum on its own records (with the Mahalanobis rule alone, run 1
    ends 0.94 sigma away with NEES 48 against the batch's 3)."""
    from robustloc.sim import compare_run
    from robustloc.sim.scenarios import Case

    made = []
    real = compare_run.make_estimator
    monkeypatch.setattr(compare_run, "make_estimator", lambda kind, cfg: made.append(real(kind, cfg)) or made[-1])
    scn = Case("outliers-10pc", outlier_rate=0.10).scenario
    gaps, closest = [], []
    for run in range(4):
        made.clear()
        res = compare_run.simulate_run(compare_run.RunSpec(scn, "adaptive-d", "graph", run, 0, scn.steps))
        est, last = made[0], res.rows[-1]
        b = batch_optimum(est)
        d = np.array([last[7], last[8]]) - b.source
        gaps.append(float(d @ np.linalg.solve(b.source_cov, d)))
        closest.append(min(row[13] for row in res.rows))
    assert sorted(closest)[2] < 0.01                  # three of the four closed in to within 1 cm
    assert max(gaps) < 0.25, gaps                     # within 0.5 batch sigma


def test_before_entry_the_range_floor_is_nearer_the_truth_than_the_short_pseudo_linear_range():
    """Before a far source enters (10 m, step 60 of the users' case) the pseudo-linear
    estimate is biased short (a median 0.035 of the true range measured); while the range
    is not bounded at 1 sigma the estimator's ``range_floor`` (the near end of the entry
    test's range-profile interval) is what the adaptive approach plans on. It lies beyond
    the pseudo-linear range (else it is not reported), and nearer the truth than it in log
    range in all but at most one of the runs that have one (a sign test: p < 1e-5 for 20
    runs under "no nearer"; measured 29 of 29 of 40), at a median 0.3-1.5 of the truth
    (measured 0.53)."""
    case = replace(grid.CASES["far-5x-paper"], steps=60, distance=10.0)
    src = np.array([0.0, 10.0])
    nearer, ratio = [], []
    for seed in range(40):
        est = _estimator_after(case, seed)
        if est.update().observable:
            continue
        pos = est.pose(1)[:2]
        floor = est.range_floor(pos)
        if floor is None:
            continue
        x_pl, _cov, _why = est.observability()
        pl = float(np.linalg.norm(x_pl - pos))
        true = float(np.linalg.norm(src - pos))
        assert floor > pl
        nearer.append(abs(math.log(floor / true)) < abs(math.log(pl / true)))
        ratio.append(floor / true)
    assert len(nearer) >= 20, len(nearer)
    assert sum(nearer) >= len(nearer) - 1, (sum(nearer), len(nearer))
    assert 0.3 <= np.median(ratio) <= 1.5, np.median(ratio)
    # once entered there is no floor
    entered = _estimator_after(grid.CASES["paper"], 0)
    assert entered.update().observable and entered.range_floor(entered.pose(1)[:2]) is None


def test_with_30_percent_outliers_the_source_enters_gated_at_its_own_optimum(monkeypatch):
    """30 % of the bearings uniformly wrong (identification-d, paper geometry): the entry
    test gates the source-only maximum likelihood at its own optimum and re-solves on the
    bearings it keeps (``batch.solve_source_gated``). Gated once at the one-shot robust
    solution, 4 of 24 comparison runs never entered (runs 10 and 14 among the 8 here): the
    kept bearings' chi^2 there was far above their own minimum, so the range profile
    "rose" by -33 to +1. Over these 8 runs every source enters and ends within 0.5 of the
    initial range of the truth (not divergent) and within 0.06 of it of the batch optimum
    on the same records."""
    from robustloc.sim import compare_run
    from robustloc.sim.scenarios import load_scenario

    made = []
    real = compare_run.make_estimator
    monkeypatch.setattr(compare_run, "make_estimator", lambda kind, cfg: made.append(real(kind, cfg)) or made[-1])
    scn = load_scenario(str(Path(__file__).resolve().parents[1] / "examples/scenarios/off-paper/outliers-30.toml"))
    rho0 = float(np.hypot(*(scn.source_array - scn.starts[0])))
    for run in range(10, 18):
        made.clear()
        compare_run.simulate_run(compare_run.RunSpec(scn, "identification-d", "graph", run, 0, scn.steps))
        snap = made[0].update()
        assert snap.observable, (run, snap.reason)
        err = float(np.linalg.norm(snap.source - scn.source_array))
        b = batch_optimum(made[0])
        assert err < 0.5 * rho0, (run, err)
        assert np.linalg.norm(snap.source - b.source) < 0.06 * rho0, (run, snap.source, b.source)


@pytest.mark.parametrize("scale", [1e-5, 1e-7])
def test_bearings_far_more_precise_than_the_odometry_enter_the_source_early(scale):
    """Bearings 1e-5 and 1e-7 x the paper's std (1e-4 and 1e-6 deg; the odometry the
    paper's): the entry gate adds each bearing's dead-reckoning position error (``g S g^T``)
    to its sigma, so bearings that agree up to where they were taken from are not gated
    (with sigma alone every bearing but the nearest few failed it: entry at step 32, and
    never at 1e-6 deg); a std below ``BEARING_STD_FLOOR`` is modelled at it (at 1e-8 rad
    iSAM2's Cholesky was indeterminate). In 4 comparison runs the source enters by step
    10 and every later update is finite and observable."""
    from robustloc.sim import compare_run
    from robustloc.sim.scenarios import Case

    scn = Case("precise", noise_scale=scale).scenario
    io = compare_run.COLUMNS.index("observable")
    ie = compare_run.COLUMNS.index("error")
    for run in range(4):
        rows = compare_run.simulate_run(compare_run.RunSpec(scn, "identification-d", "graph", run, 0, 40)).rows
        first = next((k for k, row in enumerate(rows) if row[io]), None)
        assert first is not None and first < 10, (run, first)
        assert all(row[io] and math.isfinite(row[ie]) for row in rows[first:]), run


def test_before_entry_the_published_covariance_is_unknown_unless_the_range_is_bounded():
    """A source 10 times the paper's range: for many steps the provisional estimate (the
    pseudo-linear one, biased short) is metres off. Its covariance is then unknown
    (infinite), not the paper's U U^T at that estimate, which claims centimetres there
    (negative control: the Mahalanobis distance of the error under it, measured above 1e5);
    a finite covariance before entry is the maximum likelihood's once its range profile
    bounds the range at 1 sigma."""
    src = np.array([0.0, 10.0])
    seen = {"provisional": 0, "bounded": 0, "worst_paper": 0.0}

    def check(est, s):
        if s.observable or s.source is None:
            return
        seen["provisional"] += 1
        if np.all(np.isfinite(s.source_cov)):   # only the bounded maximum likelihood, with its own covariance
            assert est._entry_try is not None and est._entry_try[4], s.reason
            assert np.array_equal(s.source, est._entry_try[1]) and np.array_equal(s.source_cov, est._entry_try[2])
            seen["bounded"] += 1
        _x, paper, _why = est.observability()
        if paper is not None and np.all(np.isfinite(paper)):
            e = s.source - src
            seen["worst_paper"] = max(seen["worst_paper"], float(e @ np.linalg.solve(paper, e)))

    for seed in range(3):
        drive(E.GraphEstimator(), 60, seed=seed, source=src, each=check)
    assert seen["provisional"] > 30 and seen["provisional"] > seen["bounded"]
    assert seen["worst_paper"] > 1e5, seen


def _with_a_parked_vehicle(seed, steps, moving=True):
    """Vehicle 1 on the paper circle (as :func:`drive`) and vehicle 2 parked at (1, 1), which
    never moves and takes a bearing at every update (a stalled rover whose goniometer streams:
    every bearing on its start pose). Returns the last snapshot."""
    rng = np.random.default_rng(seed)
    src, parked, u = np.array([0.0, 1.0]), np.array([1.0, 1.0]), np.zeros(2)
    est = E.GraphEstimator()
    if moving:
        est.add_vehicle(1, (0.0, 0.0, 0.0))
    est.add_vehicle(2, (*parked, 0.0))
    bound = math.radians(10)
    for k in range(steps + 1):
        if moving:
            if k:
                a = azimuth(src, u) + math.pi / 2
                r, at = MotionNoise().sample(rng, a, 0.01)
                u = motion_step(u, at, r)
                est.add_odometry(1, 0.01 * np.array([math.cos(a), math.sin(a)]), a)
            est.add_bearing(1, wrap_angle(azimuth(src, u) + rng.uniform(-bound, bound)))
        est.add_bearing(2, wrap_angle(azimuth(src, parked) + rng.uniform(-bound, bound)))
        snap = est.update()
    return snap


def test_a_parked_vehicle_streaming_bearings_keeps_the_fleet_consistent():
    """A vehicle that never moves adds one line's information however many bearings it
    streams (they share its one pose, MergedBearings): with a moving vehicle beside it the
    fleet's mean NEES over 16 runs of 80 steps stays in [1, 4] (2 ideal; measured 2.35, and
    1.80 over 20 runs of 120 steps); alone it never makes the source observable and says why."""
    src = np.array([0.0, 1.0])
    nees = []
    for seed in range(16):
        snap = _with_a_parked_vehicle(2000 + seed, 80)
        assert snap.observable, snap.reason
        e = snap.source - src
        nees.append(float(e @ np.linalg.solve(snap.source_cov, e)))
    assert 1.0 <= np.mean(nees) <= 4.0, np.round(nees, 2)
    alone = _with_a_parked_vehicle(7, 80, moving=False)
    assert not alone.observable and "one position" in alone.reason


def _straight_past(offset, seed, steps=60, along=0.3, config=None):
    """A robot driven straight along +x from the origin (commanded odometry, paper noise:
    0.01 m steps, bearings uniform in +-10 deg) past a source at (``along``, ``offset``) m:
    it passes the source at step ``along`` / 0.01. Returns (source, estimator, last snapshot)."""
    rng = np.random.default_rng(seed)
    src, u = np.array([along, offset]), np.zeros(2)
    est = E.GraphEstimator(config)
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    for k in range(steps + 1):
        if k:
            r, at = MotionNoise().sample(rng, 0.0, 0.01)
            u = motion_step(u, at, r)
            est.add_odometry(1, np.array([0.01, 0.0]), 0.0)
        est.add_bearing(1, wrap_angle(azimuth(src, u) + rng.uniform(-math.radians(10), math.radians(10))))
        snap = est.update()
    return src, est, snap


def test_a_straight_path_a_fifth_of_a_step_from_the_source_stays_consistent():
    """The near side of the limit in docs/science.md (a path through the source): with the
    source 2 mm (a fifth of a step) off a straight path, the bearings swing through 180 deg
    in a few steps and the graph stays consistent (mean NEES over 24 runs in [1, 4], 2 ideal,
    its std 2/sqrt(24) = 0.41; measured 1.96) and at the batch optimum of its own records in
    the runs checked against it (within 0.05 batch sigmas; measured 4e-4). On the path itself
    (offset 0) the same runs give a mean NEES of 3000: the floor that section describes."""
    nees, gaps = [], []
    for seed in range(24):
        src, est, snap = _straight_past(0.002, 100 + seed)
        assert snap.observable, snap.reason
        e = snap.source - src
        nees.append(float(e @ np.linalg.solve(snap.source_cov, e)))
        if seed % 6 == 0:
            ref = batch_optimum(est)
            d = snap.source - ref.source
            gaps.append(math.sqrt(float(d @ np.linalg.solve(ref.source_cov, d))))
    assert 1.0 <= np.mean(nees) <= 4.0, np.round(nees, 2)
    assert max(gaps) < 0.05, np.round(gaps, 4)
