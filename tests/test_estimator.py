"""graphs.estimator: iSAM2 fixed-lag graph and the pseudo-linear estimator."""

import math

import gtsam
import numpy as np
import pytest

from robustloc.errors import EstimationError, InputError, ObservabilityError
from robustloc.graphs import estimator as E
from robustloc.graphs.models import MotionNoise, azimuth, body_bearing, motion_step, wrap_angle

SOURCE = np.array([0.0, 1.0])
BOUND = math.radians(10.0)


def drive(est, steps, seed=0, heading=lambda u, k: azimuth(SOURCE, u) + math.pi / 2, frame="world",
          motion=MotionNoise()):
    """Paper scenario: circle-ish path, noisy motion, uniform +-10 deg bearings."""
    rng = np.random.default_rng(seed)
    u, th = np.zeros(2), 0.0
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    snaps = []
    for k in range(steps + 1):
        if k:
            a = heading(u, k)
            r, a_true = motion.sample(rng, a, 0.01)
            u = motion_step(u, a_true, r)
            th = a_true
            est.add_odometry(1, 0.01 * np.array([math.cos(a), math.sin(a)]), a)
        noise = rng.uniform(-BOUND, BOUND)
        z = azimuth(SOURCE, u) if frame == "world" else body_bearing(SOURCE, np.r_[u, th])
        est.add_bearing(1, wrap_angle(z + noise), frame=frame)
        snaps.append(est.update())
    return snaps, u


@pytest.mark.parametrize("kind", ["graph", "implicit"])
def test_converges_on_paper_circle(kind):
    est = E.make_estimator(kind)
    snaps, _ = drive(est, 120, seed=4)
    last = snaps[-1]
    assert last.observable and last.reason == ""
    err = np.linalg.norm(last.source - SOURCE)
    assert err < (0.05 if kind == "graph" else 0.2)
    # covariance is a real covariance
    assert np.allclose(last.source_cov, last.source_cov.T)
    assert np.all(np.linalg.eigvalsh(last.source_cov) > 0)


def test_source_enters_only_when_observable():
    est = E.GraphEstimator()
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    est.add_bearing(1, math.pi / 2)
    s = est.update()
    assert not s.observable and "two bearings" in s.reason
    with pytest.raises(ObservabilityError):
        est.source_estimate()
    snaps, _ = drive(E.GraphEstimator(), 60, seed=1)
    first = next(i for i, s in enumerate(snaps) if s.observable)
    assert first > 1
    assert all(s.observable for s in snaps[first:])
    assert all(s.reason for s in snaps[:first])


def test_all_bearings_from_one_point_reports_no_baseline():
    est = E.GraphEstimator()
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    for _ in range(30):
        est.add_bearing(1, math.pi / 2 + rng.uniform(-BOUND, BOUND))
        s = est.update()
    assert not s.observable and "baseline" in s.reason


def test_bearings_streamed_from_one_place_enter_the_window_capped():
    """A robot streams 300 bearings from where it stands (not observable from one point),
    moves a little and streams 300 more: when the source enters, each of the two poses
    brings at most MAX_WINDOW_BEARINGS_PER_POSE factors into the window and one merged
    factor of the rest (as for bearings that arrive later), none is lost, and the estimate is
    right."""
    est = E.GraphEstimator()
    est.add_vehicle(1, (0.5, 0.0, 0.0))
    rng = np.random.default_rng(3)

    def stream(n):
        u = est.pose(1)[:2]
        for _ in range(n):
            est.add_bearing(1, azimuth(SOURCE, u) + rng.uniform(-BOUND, BOUND))

    stream(300)
    assert not est.update().observable
    est.add_odometry(1, (-1.0, 0.0))
    stream(300)
    snap = est.update()
    assert snap.observable
    assert max(len(v) for v in est._window.values()) <= E.MAX_WINDOW_BEARINGS_PER_POSE
    factors = est._smoother.getFactors()
    on_source = sum(1 for i in range(factors.size()) if factors.exists(i) and len(factors.at(i).keys()) == 2
                    and E.SOURCE_KEY in factors.at(i).keys() and i not in est._chunks.values())
    # per pose: its own factors up to the cap, then one factor of those merged past it
    assert on_source <= 2 * (E.MAX_WINDOW_BEARINGS_PER_POSE + 1)
    assert est.archived_bearings + est.window_bearings == len(est.bearings) == 600
    err = np.linalg.norm(snap.source - SOURCE)
    assert err < 3 * math.sqrt(np.linalg.eigvalsh(snap.source_cov)[-1])


def test_a_stationary_stream_checks_only_its_new_bearings(monkeypatch):
    """While every bearing is from one position, the observability check looks only at
    the new ones (no O(K) pass): the count in the reason stays right, and a batch from
    another (existing) pose is seen at once."""
    est = E.GraphEstimator()
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    est.add_odometry(1, (1.0, 0.0))                    # pose 1 at (1, 0); pose 0 at (0, 0)
    full = []
    real = E.GraphEstimator._observability
    monkeypatch.setattr(E.GraphEstimator, "_observability", lambda self: full.append(1) or real(self))
    n = 0
    for _ in range(40):
        for _ in range(100):
            n += 1
            est.add_bearing(1, math.pi / 2 + 1e-6 * n)   # all at pose 1
        s = est.update()
        assert not s.observable and s.reason == f"no baseline: all {n} bearings from one position"
    assert len(full) == 1                               # one full pass, then only the new rows
    for k in range(500):                                # > 10 % more, from pose 0
        est.add_bearing(1, math.pi / 2 + 0.3 + 1e-6 * k, pose_index=0)
    s = est.update()
    assert len(full) == 2 and "no baseline" not in s.reason


def test_collinear_path_along_line_of_sight_never_crashes():
    est = E.GraphEstimator()
    snaps, _ = drive(est, 80, seed=2, heading=lambda u, k: azimuth(SOURCE, u))
    # no exception; whatever the state, it says why when not observable
    assert all(s.observable or s.reason for s in snaps)
    assert est.failures == 0 or est.last_failure


@pytest.mark.parametrize("seed", [2, 7])
@pytest.mark.parametrize("lag", [3, 5, 30])
def test_lag_window_matches_full_smoothing(lag, seed):
    # archiving bearings before their pose leaves the window keeps them exact: a short
    # window matches a full smoother (seed 2 enters the source exactly at step 10)
    short, _ = drive(E.GraphEstimator(E.EstimatorConfig(lag=lag)), 150, seed=seed)
    full, _ = drive(E.GraphEstimator(E.EstimatorConfig(lag=10_000)), 150, seed=seed)
    a, b = short[-1].source, full[-1].source
    sig = math.sqrt(np.linalg.eigvalsh(full[-1].source_cov)[-1])
    assert np.linalg.norm(a - b) < 0.01 * sig
    assert np.allclose(short[-1].source_cov, full[-1].source_cov, rtol=0.05)


def test_joint_covariance_consistent_with_marginal():
    est = E.GraphEstimator()
    snaps, _ = drive(est, 50, seed=3)
    j = est.joint_covariance(1)
    assert j.shape == (4, 4)
    assert np.allclose(j, j.T, atol=1e-15)
    assert np.allclose(j[2:, 2:], snaps[-1].source_cov, rtol=1e-9, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(j) > 0)
    # position block in the world frame: the dead-reckoning covariance of 50 steps along
    # the path is larger across than along track, never larger than the summed step covs
    q = sum(MotionNoise().step_covariance(0.0, 0.01) for _ in range(50))
    assert np.trace(j[:2, :2]) <= 1.5 * np.trace(q)


def test_body_frame_bearings_converge():
    est = E.GraphEstimator()
    snaps, _ = drive(est, 120, seed=5, frame="body")
    assert snaps[-1].observable
    assert np.linalg.norm(snaps[-1].source - SOURCE) < 0.1


@pytest.mark.parametrize("call", [
    lambda e: e.add_bearing(1, float("nan")),
    lambda e: e.add_bearing(1, float("inf")),
    lambda e: e.add_bearing(2, 0.1),
    lambda e: e.add_bearing(1, 0.1, frame="camera"),
    lambda e: e.add_bearing(1, 0.1, sigma=-1.0),
    lambda e: e.add_bearing(1, 0.1, pose_index=99),
    lambda e: e.add_odometry(1, [0.0, 0.0]),
    lambda e: e.add_odometry(1, [float("nan"), 0.01]),
    lambda e: e.add_odometry(1, [0.01, 0.0], heading=float("inf")),
    lambda e: e.add_vehicle(1, (0.0, 0.0, 0.0)),
    lambda e: e.add_vehicle(3, (float("nan"), 0.0, 0.0)),
])
@pytest.mark.parametrize("kind", ["graph", "implicit"])
def test_bad_input_raises_and_changes_nothing(kind, call):
    est, twin = E.make_estimator(kind), E.make_estimator(kind)
    snaps, _ = drive(est, 30, seed=9)
    drive(twin, 30, seed=9)
    before = (len(est.bearings), {v: len(t.poses) for v, t in est.tracks.items()})
    with pytest.raises(InputError):
        call(est)
    assert (len(est.bearings), {v: len(t.poses) for v, t in est.tracks.items()}) == before
    # the refused input left no trace: the next update equals the twin's, bit for bit
    s, t = est.update(), twin.update()
    assert s.bearings == t.bearings == snaps[-1].bearings
    assert np.array_equal(s.source, t.source)
    assert np.array_equal(s.source_cov, t.source_cov)


def test_duplicate_bearing_refused():
    est = E.GraphEstimator()
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    est.add_bearing(1, 0.5)
    with pytest.raises(InputError, match="duplicate"):
        est.add_bearing(1, 0.5)


def test_gtsam_failure_is_caught_named_and_rolled_back():
    est = E.GraphEstimator()
    snaps, u = drive(est, 40, seed=6)
    good = snaps[-1]

    class FailOnce:
        """The real smoother, except that its next update raises GTSAM's error."""

        def __init__(self, real):
            self.real = real

        def update(self, *args):
            raise RuntimeError(f"\nIndeterminate linear system detected while working near variable\n"
                               f"{E.SOURCE_KEY} (Symbol: s0).\n")

        def __getattr__(self, name):
            return getattr(self.real, name)

    est._smoother = FailOnce(est._smoother)
    est._factorization = "QR"       # as after a switch: indeterminate under QR is a failure
    est.add_odometry(1, [0.01, 0.0])
    est.add_bearing(1, 1.2)
    s = est.update()
    assert s.failure and "near source" in s.failure
    assert est.failures == 1 and not s.observable
    assert s.bearings == good.bearings + 1          # nothing accepted was lost
    # the rollback rebuilt a working smoother from the records; the source re-enters
    for k in range(3):
        est.add_odometry(1, [0.0, 0.01])
        est.add_bearing(1, azimuth(SOURCE, u + [0.01, 0.01 * (k + 1)]))
        s2 = est.update()
    assert s2.failure == ""
    assert s2.observable
    assert np.linalg.norm(s2.source - good.source) < 0.2


def test_a_wide_start_prior_beside_precise_odometry_switches_to_qr_and_converges():
    """GTSAM's Cholesky calls this well-posed system indeterminate (its frontal block's
    last diagonal 2^12 below the one before): the estimator rebuilds with QR, loses
    nothing, and its source carries the start prior's 5 cm."""
    est = E.GraphEstimator(E.EstimatorConfig(start_position_std=0.05))
    snaps, _u = drive(est, 120, seed=4)
    last = snaps[-1]
    assert est.qr_switches == 1 and est.failures == 0
    assert all(s.failure == "" for s in snaps)
    assert last.observable and last.bearings == 121
    err = last.source - SOURCE
    assert err @ np.linalg.solve(last.source_cov, err) < 13.8     # chi2(2) at 0.999
    assert np.linalg.eigvalsh(last.source_cov)[0] > 0.8 * 0.05 ** 2   # the whole frame's 5 cm
    control = E.GraphEstimator()
    drive(control, 120, seed=4)
    assert control.qr_switches == 0


def test_estimation_error_carries_variable():
    err = EstimationError("x", variable="source")
    assert err.variable == "source"
    assert E.describe_key(E.pose_key(3, 17)) == "pose v3#17"


@pytest.mark.parametrize("frame", ["world", "body"])
def test_bearing_arrays_cache_equals_naive_gather(frame):
    est = E.GraphEstimator()
    rng = np.random.default_rng(0)
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    u = np.zeros(2)
    for k in range(60):
        if k:
            a = azimuth(SOURCE, u) + math.pi / 2
            u = motion_step(u, a, 0.01)
            est.add_odometry(1, 0.01 * np.array([math.cos(a), math.sin(a)]), a)
        est.add_bearing(1, wrap_angle(azimuth(SOURCE, u) + rng.uniform(-BOUND, BOUND)), frame=frame)
        if k % 7 == 3:   # a late bearing on an older pose still in the window
            est.add_bearing(1, wrap_angle(azimuth(SOURCE, u) + 0.01), frame=frame, pose_index=max(0, k - 3))
        est.update()
        pos, m = est.bearing_arrays()
        naive_u = np.array([est.tracks[b.vehicle].poses[b.pose_index][:2] for b in est.bearings])
        naive_m = np.array([est.world_azimuth(b) for b in est.bearings])
        assert np.array_equal(pos, naive_u)
        assert np.allclose(np.cos(m), np.cos(naive_m), atol=1e-12) and np.allclose(np.sin(m), np.sin(naive_m), atol=1e-12)


def test_idle_vehicle_keeps_its_latest_pose_while_another_moves():
    # vehicle 2 stands still for many more updates than the window; its current pose must
    # stay in the graph (it used to be marginalised, then its next odometry step failed)
    est = E.GraphEstimator(E.EstimatorConfig(lag=5))
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    est.add_vehicle(2, (0.5, -0.5, 0.0))
    rng = np.random.default_rng(4)
    u = np.zeros(2)
    est.add_bearing(2, azimuth(SOURCE, [0.5, -0.5]))
    for k in range(40):
        a = azimuth(SOURCE, u) + math.pi / 2
        u = motion_step(u, a, 0.01)
        est.add_odometry(1, 0.01 * np.array([math.cos(a), math.sin(a)]), a)
        est.add_bearing(1, wrap_angle(azimuth(SOURCE, u) + rng.uniform(-BOUND, BOUND)))
        s = est.update()
        assert s.failure == ""
    assert est.joint_covariance(2) is not None
    est.add_odometry(2, (0.0, 0.01))
    est.add_bearing(2, azimuth(SOURCE, [0.5, -0.49]))
    s = est.update()
    assert s.failure == "" and s.observable
    assert est.joint_covariance(2) is not None


def _archive_fixture(n_rows: int, seed: int = 0):
    """A random walk of 40 steps and an archive of ``n_rows`` bearings on its poses."""
    from robustloc.graphs.archive import BearingArchive, RandomWalk, floored_step_covariance

    rng = np.random.default_rng(seed)
    motion = MotionNoise(0.01, math.radians(1.0))
    walk = RandomWalk((0.0, 0.0), 1e-3)
    for k in range(40):
        d = 0.05 * np.array([math.cos(0.1 * k), math.sin(0.1 * k)])
        walk.add_step(d, floored_step_covariance(motion, d))
    arc = BearingArchive()
    for _ in range(n_rows):
        i = int(rng.integers(0, 41))
        arc.add(walk, i, azimuth(SOURCE, walk.dr[i]) + rng.normal(0.0, 0.02), 0.02)
    return walk, arc, rng


def _information(factor, source, pose):
    lin = gtsam.Values()
    lin.insert(E.SOURCE_KEY, np.asarray(source, dtype=float))
    lin.insert(E.pose_key(1, 30), gtsam.Pose2(*pose))
    return factor.linearize(lin).augmentedInformation()


def test_archive_rows_folded_in_equal_a_rebuild():
    """Rows folded into a frame's normal equations in two batches equal one fold of them
    all (to rounding), also when the second batch adds rows to poses that already hold
    some: their per-pose contributions are replaced, not added."""
    from robustloc.graphs.archive import _Frame

    walk, arc, rng = _archive_fixture(200)
    pose, src = np.array([0.6, 1.1, 0.3]), SOURCE + 0.01
    for _ in range(50):
        i = int(rng.integers(0, 41))
        arc.add(walk, i, azimuth(SOURCE, walk.dr[i]) + rng.normal(0.0, 0.02), 0.02)
    rows = arc.rows.array
    two = _Frame(walk, 30, pose, src, "huber", 3.0, rows)
    two.fold(rows[:200])
    two.fold(rows[200:])
    one = _Frame(walk, 30, pose, src, "huber", 3.0, rows)
    one.fold(rows)
    for x, y in zip(two.reduced(), one.reduced()):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9 * np.abs(y).max())


def test_archive_carried_along_the_walk_equals_a_full_build():
    """Moving the anchor on integrates the old one out through the walk's backward
    conditional: with rows on two poses (each alone in its keyframe segment, where the
    full build is exact too) and the same linearisation points, the factor carried from
    anchor 30 to 35 equals one built from scratch at 35; and with nothing new and the
    estimate unchanged, no factor is emitted at all."""
    from robustloc.graphs.archive import BearingArchive

    walk, _arc, rng = _archive_fixture(0)
    arc = BearingArchive()
    for p in (10, 30):
        for _ in range(5):
            arc.add(walk, p, azimuth(SOURCE, walk.dr[p]) + rng.normal(0.0, 0.02), 0.02)
    src, cov = SOURCE + 0.01, np.eye(2) * 1e-2
    at = {a: np.r_[walk.dr[a], 0.3] for a in (30, 35)}
    arc.factor(walk, 30, at[30], src, E.SOURCE_KEY, E.pose_key(1, 30), source_cov=cov, force=True)
    assert arc.factor(walk, 30, at[30], src, E.SOURCE_KEY, E.pose_key(1, 30), source_cov=cov, force=False) is None
    carried = arc.factor(walk, 35, at[35], src, E.SOURCE_KEY, E.pose_key(1, 35), source_cov=cov, force=False)
    assert arc.frame.anchor == 30 and arc.chain.anchor == 35      # no full build
    fresh = BearingArchive()
    fresh.rows = arc.rows
    built = fresh.factor(walk, 35, at[35], src, E.SOURCE_KEY, E.pose_key(1, 35), source_cov=cov, force=True)
    lin = gtsam.Values()
    lin.insert(E.SOURCE_KEY, src)
    lin.insert(E.pose_key(1, 35), gtsam.Pose2(*at[35]))
    a, b = (f.linearize(lin).augmentedInformation()[:-1, :-1] for f in (carried, built))
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9 * np.abs(b).max())


def test_archive_frame_moves_with_the_anchor_and_the_estimate():
    """A new anchor, or an estimate more than half a standard deviation from the
    linearisation point, rebuilds the frame (a factor linearised at the new point)."""
    walk, arc, _rng = _archive_fixture(100, seed=1)
    pose, src, cov = np.array([0.6, 1.1, 0.3]), SOURCE.copy(), np.eye(2) * 1e-4   # sigma 0.01
    key = E.pose_key(1, 30)
    arc.factor(walk, 30, pose, src, E.SOURCE_KEY, key, source_cov=cov, force=True)
    assert arc.factor(walk, 30, pose, src + [0.004, 0.0], E.SOURCE_KEY, key, source_cov=cov, force=False) is None
    moved = arc.factor(walk, 30, pose, src + [0.006, 0.0], E.SOURCE_KEY, key, source_cov=cov, force=False)
    assert moved is not None and np.allclose(arc.frame.src, src + [0.006, 0.0])
    anchor = arc.factor(walk, 31, pose, src + [0.006, 0.0], E.SOURCE_KEY, E.pose_key(1, 31), source_cov=cov,
                        force=False)
    assert anchor is not None and anchor.keys()[1] == E.pose_key(1, 31)


def test_a_streaming_robot_rebuilds_its_archive_once_a_step(monkeypatch):
    """Three robots each stream 20 bearings a pose, an update after every round: the
    archive's O(K) frame build runs about once a step per robot (the anchor moves), not
    once an update, while every bearing is kept."""
    from robustloc.graphs import archive

    builds = []
    real = archive._Frame.__init__

    def counting(self, *a, **kw):
        builds.append(1)
        real(self, *a, **kw)

    monkeypatch.setattr(archive._Frame, "__init__", counting)
    est = E.GraphEstimator()
    rng = np.random.default_rng(5)
    pos = {v: np.array([0.3 * v, -0.2 * v]) for v in (1, 2, 3)}
    for v in pos:
        est.add_vehicle(v, (*pos[v], 0.0))
    steps, per_pose, updates_after_entry = 40, 20, 0
    for _ in range(steps):
        for v in pos:
            h = rng.uniform(-math.pi, math.pi)
            d = 0.1 * np.array([math.cos(h), math.sin(h)])
            pos[v] = pos[v] + d
            est.add_odometry(v, tuple(d), h)
        for _ in range(per_pose):
            for v in pos:
                est.add_bearing(v, azimuth(SOURCE, pos[v]) + rng.uniform(-BOUND, BOUND))
            updates_after_entry += est.update().observable
    assert updates_after_entry > 0.6 * steps * per_pose
    assert len(builds) <= 3 * steps + 0.25 * updates_after_entry, (len(builds), updates_after_entry)
    assert est.archived_bearings + est.window_bearings + est.outliers == len(est.bearings)
    assert np.linalg.norm(est.source_estimate() - SOURCE) < 0.05


def test_archive_rows_on_one_pose_carry_their_shared_error_exactly():
    """n bearings archived on one pose share that pose's error given the anchor: the
    archive factor's information on (source, anchor) equals the dense generalised least
    squares with the covariance sigma^2 I + (g^T B g) 1 1^T (B the walk's bridge at the
    pose), not n times one row's (which is what treating the rows as independent gives)."""
    from robustloc.graphs.archive import BearingArchive, RandomWalk, floored_step_covariance

    motion = MotionNoise(0.5, math.radians(5.0))          # odometry far above the sensor
    walk = RandomWalk((0.0, 0.0), 1e-3)
    for k in range(40):
        d = 0.2 * np.array([math.cos(0.1 * k), math.sin(0.1 * k)])
        walk.add_step(d, floored_step_covariance(motion, d))
    src, sigma, p, anchor, n = np.array([6.0, 4.0]), 0.01, 12, 30, 20
    rng = np.random.default_rng(0)
    arc = BearingArchive()
    for _ in range(n):
        arc.add(walk, p, azimuth(src, walk.dr[p]) + rng.normal(0.0, sigma), sigma)
    pose = np.r_[walk.dr[anchor], 0.4]
    key = E.pose_key(1, anchor)
    f = arc.factor(walk, anchor, pose, src, E.SOURCE_KEY, key, force=True)
    lin = gtsam.Values()
    lin.insert(E.SOURCE_KEY, src)
    lin.insert(key, gtsam.Pose2(*pose))
    got = f.linearize(lin).augmentedInformation()[:4, :4]
    # dense: u_p = DR_p + C (u_A - DR_A) + xi, C = S_p S_A^-1, xi ~ N(0, S_p - S_p S_A^-1 S_p)
    s_p, s_a = walk.covariance(p), walk.covariance(anchor)
    c_p = s_p @ np.linalg.inv(s_a)
    bridge = s_p - c_p @ s_p
    dv = src - walk.dr[p]
    g = np.array([-dv[1], dv[0]]) / (dv @ dv)
    rot = np.array([[math.cos(pose[2]), -math.sin(pose[2])], [math.sin(pose[2]), math.cos(pose[2])]])
    row = np.r_[g, -(g @ c_p @ rot)]                     # d residual / d (source, anchor body xy)
    jac = np.tile(row, (n, 1))
    cov = sigma**2 * np.eye(n) + float(g @ bridge @ g) * np.ones((n, n))
    want = jac.T @ np.linalg.solve(cov, jac)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9 * np.abs(want).max())
    independent = jac.T @ jac / (sigma**2 + float(g @ bridge @ g))
    assert np.trace(independent) > 5 * np.trace(want)    # the error this guards against


def test_bearings_past_the_cap_merge_into_one_exact_factor():
    """Bearings past MAX_WINDOW_BEARINGS_PER_POSE on one window pose are one factor whose
    Gaussian information and gradient equal those of the separate factors."""
    rng = np.random.default_rng(4)
    pose, src, sigma = gtsam.Pose2(0.3, -0.2, 0.5), np.array([2.0, 1.5]), 0.02
    key = E.pose_key(1, 3)
    for frame in ("world", "body"):
        recs = []
        for i in range(12):
            z = math.atan2(src[1] - pose.y(), src[0] - pose.x()) + rng.normal(0.0, sigma)
            if frame == "body":
                z = wrap_angle(z - pose.theta())
            recs.append(E.BearingRecord(vehicle=1, pose_index=3, azimuth=z, frame=frame,
                                        sigma=sigma * (1 + i % 3)))
        merged = E.MergedBearings.start([], recs[0])
        for r in recs:
            merged.add(r, "none", 3.0)
        one = E.GraphEstimator._merged_factor(key, frame, merged)
        make = E.azimuth_factor if frame == "world" else E.body_bearing_factor
        at = gtsam.Values()
        at.insert(key, gtsam.Pose2(0.31, -0.18, 0.49))        # away from the data: gradients too
        at.insert(E.SOURCE_KEY, src + [0.05, -0.03])
        want = sum(make(key, E.SOURCE_KEY, r.azimuth, r.sigma).linearize(at).augmentedInformation()
                   for r in recs)
        got = one.linearize(at).augmentedInformation()
        # the constant term (last diagonal entry) differs by the spread of the bearings
        np.testing.assert_allclose(got[:-1, :], want[:-1, :], rtol=1e-6, atol=1e-9 * np.abs(want).max())


def test_importing_robustloc_limits_blas_to_one_thread():
    """A script that imports numpy first and robustloc after runs its BLAS on one thread
    (the estimator's matrices are small; threads only contend); a BLAS thread count set
    in the environment wins."""
    import os
    import subprocess
    import sys

    import robustloc

    code = ("import numpy, robustloc; from threadpoolctl import threadpool_info; "
            "print(max(i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'))")
    env = {k: v for k, v in os.environ.items() if k not in robustloc._BLAS_VARS}
    got = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         check=True)
    assert got.stdout.strip() == "1"
    env["OPENBLAS_NUM_THREADS"] = "2"
    got = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         check=True)
    assert got.stdout.strip() == "2"


def test_stored_factor_indices_name_their_factors_while_slots_are_reused():
    """iSAM2 reuses removed factors' slots (findUnusedFactorSlots): every index the
    estimator keeps (window bearings, merged groups, archive factors) must still name a
    factor on the keys it was stored for, or a later removal would drop another factor.
    Streaming 0-6 bearings a step, late bearings on earlier poses, 120 steps, lag 5."""
    from robustloc.graphs.keys import SOURCE_KEY
    rng = np.random.default_rng(0)
    est = E.GraphEstimator(E.EstimatorConfig(lag=5, motion=MotionNoise(0.5, math.radians(5.0)), bearing_std=0.01))
    src, pos = np.array([6.0, 4.0]), [np.zeros(2)]
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    checked = 0
    for k in range(120):
        h = 0.1 * k
        d = 0.2 * np.array([math.cos(h), math.sin(h)])
        est.add_odometry(1, d, h)
        pos.append(pos[-1] + d * (1 + rng.uniform(-0.5, 0.5)))
        for _ in range(int(rng.integers(0, 7))):
            est.add_bearing(1, azimuth(src, pos[-1]) + rng.normal(0.0, 0.01), sigma=0.01)
        if k > 3 and rng.random() < 0.5:
            j = len(pos) - 1 - int(rng.integers(1, 4))
            est.add_bearing(1, azimuth(src, pos[j]) + rng.normal(0.0, 0.01), sigma=0.01, pose_index=j)
        est.update()
        graph = est._smoother.getFactors()
        for key, entries in est._window.items():
            for _rec, idx in entries:
                assert set(graph.at(idx).keys()) == {key, SOURCE_KEY}, (k, idx)
                checked += 1
        for key, groups in est._merged.items():
            for m in groups.values():
                assert m.index is None or set(graph.at(m.index).keys()) == {key, SOURCE_KEY}, k
        for idx in est._chunks.values():
            assert SOURCE_KEY in set(graph.at(idx).keys()), k
    assert checked > 500 and est.archived_bearings > 200


def test_the_implicit_estimate_is_observable_only_once_the_data_bound_its_range(monkeypatch):
    """The pseudo-linear estimate is biased short at long range, and its U U^T is evaluated
    there: for a source 1.4 km away its std/range test alone passes with the estimate a
    metre from the robot (negative control: the range test switched off). With the range
    profile test it never claims observability there; at the paper's range it does."""
    from test_estimator_consistency import drive

    def observable_steps(source):
        est = E.PseudoLinearEstimator()
        return [s.step for s in drive(est, 120, seed=2, source=np.asarray(source, dtype=float)) if s.observable]

    assert observable_steps([1000.0, 1000.0]) == []
    near = observable_steps([0.0, 1.0])
    assert near and near[-1] == 121 and near == list(range(near[0], 122))   # and it stays so
    monkeypatch.setattr(E.PseudoLinearEstimator, "_range_resolved", lambda self, x: "")
    assert observable_steps([1000.0, 1000.0])


def test_a_bearing_wider_than_the_model_can_use_is_refused():
    """Bearings of std above BEARING_STD_MAX (45 deg) are refused by the estimator, the wire
    and the mission model alike (bridges cannot import graphs: the constants must agree)."""
    from robustloc.bridges.messages import MAX_SIGMA
    from robustloc.graphs.mission import MAX_BEARING_BOUND_DEG, MissionModel
    from robustloc.graphs.records import BEARING_STD_MAX
    from robustloc.errors import ConfigError

    assert MAX_SIGMA == BEARING_STD_MAX
    est = E.GraphEstimator()
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    est.add_bearing(1, 0.5, sigma=BEARING_STD_MAX)
    with pytest.raises(InputError, match="pi/4"):
        est.add_bearing(1, 0.6, sigma=1.0)
    assert len(est.bearings) == 1
    with pytest.raises(InputError, match="bearing_std"):
        E.EstimatorConfig(bearing_std=1.0)
    MissionModel(name="widest", bearing_bound_deg=MAX_BEARING_BOUND_DEG)
    with pytest.raises(ConfigError, match="bearing_bound_deg"):
        MissionModel(name="too-wide", bearing_bound_deg=90.0)


def test_the_implicit_estimators_covariance_is_unknown_until_its_range_is_bounded():
    """U U^T at a pseudo-linear estimate biased short says nothing of a far source: the
    snapshot keeps it for planning, and publishes no covariance (known_cov None) until the
    range profile bounds the range at 1 sigma; the reason says when the data prefer
    another range (a negative rise)."""
    far = np.array([50.0, -30.0])
    est = E.make_estimator("implicit")
    est.add_vehicle(1, (0.0, 0.0, 0.0))
    rng = np.random.default_rng(3)
    u = np.zeros(2)
    snaps = []
    for k in range(40):
        if k:
            step = 0.01 * np.array([math.cos(0.3 * k), math.sin(0.3 * k)])
            u = u + step
            est.add_odometry(1, step)
        est.add_bearing(1, wrap_angle(azimuth(far, u) + rng.uniform(-BOUND, BOUND)))
        snaps.append(est.update())
    last = snaps[-1]
    assert not last.observable and last.source_cov is not None and last.known_cov is None
    assert "range not yet resolved" in last.reason
    assert any("chi2 falls by" in s.reason and "fit another range better" in s.reason for s in snaps)
    near = E.make_estimator("implicit")
    s, _ = drive(near, 120, seed=4)
    assert s[-1].observable and s[-1].known_cov is not None


def test_an_indeterminate_system_qr_also_refuses_is_a_named_failure_rolled_back():
    """Cholesky calls the system indeterminate, the estimator switches to QR, and QR's
    smoother refuses it too: the update is a failure as before (named, rolled back,
    nothing lost), QR is kept, and the estimator goes on."""
    est = E.GraphEstimator()
    snaps, u = drive(est, 40, seed=6)
    good = snaps[-1]
    message = f"\nIndeterminate linear system detected while working near variable\n{E.SOURCE_KEY} (Symbol: s0).\n"

    class Fails:
        """The real smoother, except that its first update (with the source entering, when
        ``entry_only``) raises GTSAM's error."""

        def __init__(self, real, entry_only=True):
            self.real, self.failed, self.entry_only = real, False, entry_only

        def update(self, graph, values, *args):
            if not self.failed and (values.exists(E.SOURCE_KEY) or not self.entry_only):
                self.failed = True
                raise RuntimeError(message)
            return self.real.update(graph, values, *args)

        def __getattr__(self, name):
            return getattr(self.real, name)

    real_new = est._new_smoother
    made = []

    def new_smoother():           # the first smoother QR builds refuses the source's entry too
        s = real_new()
        made.append(s)
        return Fails(s) if len(made) == 1 else s

    est._smoother = Fails(est._smoother, entry_only=False)   # Cholesky's: this update
    est._new_smoother = new_smoother
    est.add_odometry(1, [0.01, 0.0])
    est.add_bearing(1, 1.2)
    s = est.update()
    assert est.qr_switches == 1 and est._factorization == "QR" and est.failures == 1
    assert s.failure and "near source" in s.failure and not s.observable
    assert s.bearings == good.bearings + 1
    for k in range(3):
        est.add_odometry(1, [0.0, 0.01])
        est.add_bearing(1, azimuth(SOURCE, u + [0.01, 0.01 * (k + 1)]))
        s2 = est.update()
    assert s2.failure == "" and s2.observable and est.qr_switches == 1


def test_a_source_marginal_gtsam_cannot_factor_after_an_update_it_took_switches_to_qr():
    """iSAM2 takes the update, then calls the source's marginal indeterminate (the joint one
    too): update() must not raise GTSAM's RuntimeError (the service's worker died of it);
    the estimator rebuilds with QR, loses nothing and goes on."""
    est = E.GraphEstimator()
    snaps, u = drive(est, 40, seed=6)
    good = snaps[-1]
    message = f"\nIndeterminate linear system detected while working near variable\n{E.SOURCE_KEY} (Symbol: s0).\n"

    class MarginalFails:
        """The real smoother, except that its next source marginals raise GTSAM's error."""

        def __init__(self, real):
            self.real = real

        def marginalCovariance(self, key):
            raise RuntimeError(message)

        def getISAM2(self):
            real = self.real.getISAM2()

            class Joint:
                def jointMarginalCovariance(self, keys):
                    raise RuntimeError(message)

                def __getattr__(self, name):
                    return getattr(real, name)
            return Joint()

        def __getattr__(self, name):
            return getattr(self.real, name)

    est._smoother = MarginalFails(est._smoother)
    est.add_odometry(1, [0.01, 0.0])
    est.add_bearing(1, 1.2)
    s = est.update()
    assert est.qr_switches == 1 and est._factorization == "QR" and est.failures == 0
    assert s.failure == "" and s.bearings == good.bearings + 1
    assert s.observable and np.linalg.norm(s.source - good.source) < 0.2


def test_steps_far_longer_than_the_range_never_raise_out_of_the_estimator(monkeypatch):
    """A valid scenario (10 km steps, the source 1 m away): iSAM2 took step 98's update of
    this run and then could not factor the source's marginal; the run's estimator raised
    GTSAM's RuntimeError (the comparison counted an estimator exception, the service's worker
    would have died). Now it rebuilds with QR and the run goes on."""
    from dataclasses import replace

    import robustloc.sim.compare_run as cr
    from robustloc.sim.scenarios import PRESETS

    made = []
    real_make = cr.make_estimator
    monkeypatch.setattr(cr, "make_estimator", lambda *a, **k: made.append(real_make(*a, **k)) or made[-1])
    scn = replace(PRESETS["paper-2016"], name="huge-step", step=10000.0)
    res = cr.simulate_run(cr.RunSpec(scn, "posterior-d", "graph", 1, 0, 98))
    assert res.crash == ""
    assert made[0].qr_switches == 1          # the path taken: the marginal's indeterminate system
    assert np.isfinite(res.rows[-1][9])


def _two_robot_records(est, order: str, steps: int = 60, seed: int = 5):
    """Two robots 1 m either side of the source circling it with paper noise, their
    bearings given round by round (a fleet's order) or robot by robot; one update at the end."""
    rng = np.random.default_rng(seed)
    starts = {1: np.array([0.0, 0.0]), 2: np.array([0.0, 2.0])}
    moves = {}
    for v, s in starts.items():
        u, rows = s.copy(), []
        for k in range(steps + 1):
            if k:
                a = azimuth(SOURCE, u) + math.pi / 2
                r, a_true = MotionNoise().sample(rng, a, 0.01)
                u = motion_step(u, a_true, r)
                rows.append((0.01 * np.array([math.cos(a), math.sin(a)]), a, None))
            rows.append((None, None, wrap_angle(azimuth(SOURCE, u) + rng.uniform(-BOUND, BOUND))))
        moves[v] = rows
    for v, s in starts.items():
        est.add_vehicle(v, (s[0], s[1], 0.0))
    sequence = ([(v, row) for pair in zip(moves[1], moves[2]) for v, row in zip((1, 2), pair)]
                if order == "rounds" else [(v, row) for v in (1, 2) for row in moves[v]])
    for v, (d, a, z) in sequence:
        if d is not None:
            est.add_odometry(v, d, a)
        else:
            est.add_bearing(v, z)
    return est.update()


def test_the_implicit_covariance_of_a_fleet_does_not_depend_on_the_order_its_bearings_came():
    """A fleet's bearings interleave in the log. Read as one random walk through them, each
    jump between the robots (2 m apart) counted as a step with the step's error, U U^T gave
    these records in round order a largest std twice the robot-by-robot one (0.093 against
    0.045 m). Each robot's walk is its own, so the order the bearings came in changes nothing."""
    snaps = {o: _two_robot_records(E.PseudoLinearEstimator(E.EstimatorConfig()), o) for o in ("rounds", "robots")}
    assert all(s.observable and s.cov_known for s in snaps.values())
    np.testing.assert_allclose(snaps["rounds"].source, snaps["robots"].source, rtol=1e-12)
    np.testing.assert_allclose(snaps["rounds"].source_cov, snaps["robots"].source_cov, rtol=1e-9)
