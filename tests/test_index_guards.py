"""Guards against false loop closures, each on a constructed case: a known false closure rejected
for the right reason, a true one kept, and a control with the guard off that accepts the false
one. Also the measurements behind the guards (inlier spread, alignment fitness/RMSE, the index's
odometry chain) against numpy/scipy oracles."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from _own_data_scenes import bundle_dir  # noqa: F401  (fixture)
from geoadapt_jax import index as index_lib
from geoadapt_jax.index import Decision, GuardConfig, LoopClosure, Odometry, decide
from geoadapt_jax.registration import alignment_quality, inlier_spread


def _pose(x, y, yaw_deg, z=0.0):
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    t[:3, 3] = [x, y, z]
    return t


# A first pass along x (100 scans, 1 m and 0.1 s apart) and, 100 s later, a second pass over
# x = 20..69, 1 m to the side and turned by 4 degrees: each second-pass scan j revisits scan j - 80.
FIRST = [_pose(i, 0.0, 0.0) for i in range(100)]
SECOND = [_pose(j - 80, 1.0, 4.0) for j in range(100, 150)]
POSES = np.stack(FIRST + SECOND)
TIMES = np.concatenate([0.1 * np.arange(100), 100.0 + 0.1 * np.arange(50)])


def _odometry(noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    steps = np.linalg.inv(POSES[:-1]) @ POSES[1:]
    steps[:, :2, 3] += rng.normal(0, noise, (steps.shape[0], 2))
    t = np.concatenate([np.eye(4)[None], steps])
    ok = np.ones(len(POSES), bool)
    ok[0] = ok[100] = False  # the time gap between the passes is not chained
    # Consecutive scans align with fitness 0.9 and RMSE 0.4 m: the reference of the relative guards.
    quality = np.tile([0.9, 0.4], (len(POSES), 1))
    quality[0] = quality[100] = np.nan
    return Odometry(t, ok, quality)


GOOD = dict(beta=0.99, sgv=0.5, num_inliers=60, l2=0.3, inlier_spread=6.0, fitness=0.85, rmse=0.2)


def _rec(q, c, t=None, **kw):
    m = {**GOOD, **kw}
    t = np.linalg.inv(POSES[q]) @ POSES[c] if t is None else t
    return LoopClosure(q, c, float(TIMES[q]), float(TIMES[c]), t, m["beta"], m["sgv"], m["num_inliers"], m["l2"],
                       m["inlier_spread"], m["fitness"], m["rmse"])


def _true_run(queries=range(110, 130)):
    return [_rec(j, j - 80) for j in queries]


def _by_pair(decisions: list[Decision]):
    return {(d.closure.query_id, d.closure.candidate_id): d for d in decisions}


FALSE_T = _pose(0.6, -0.4, 3.0)  # a plausible small transform, to a place 50 m away


def test_support_rejects_an_isolated_false_closure_and_keeps_the_true_run():
    recs = _true_run() + [_rec(120, 90, FALSE_T)]
    d = _by_pair(decide(recs, 0.95, GuardConfig(), _odometry(noise=0.02), time_window=30.0))
    false = d[(120, 90)]
    assert not false.accepted and false.failed == ("support",) and "agree" in false.reason
    assert all(d[(j, j - 80)].accepted for j in range(110, 130))
    # Each true closure is supported by its neighbours within 3 s (up to 30 queries each side).
    assert min(d[(j, j - 80)].closure.support for j in range(110, 130)) >= 10
    # Control: without the support guard the false closure is accepted.
    off = _by_pair(decide(recs, 0.95, GuardConfig(min_support=None), _odometry()))
    assert off[(120, 90)].accepted


def test_support_fraction_rejects_a_query_sliding_along_a_featureless_road():
    """Queries 130-139 (x = 50..59) all match scan 40 (x = 40) with the identity, as on a road
    that looks the same everywhere: each agrees with its immediate neighbours (1 m apart, inside
    the tolerance) but not with the rest of the run. The true run keeps every neighbour."""
    slide = [_rec(j, 40, np.eye(4)) for j in range(130, 140)]
    recs = _true_run() + slide
    odo = _odometry()
    weak = _by_pair(decide(recs, 0.95, GuardConfig(min_support_fraction=0.0, min_support_span=None), odo))
    assert all(weak[(j, 40)].accepted for j in range(131, 139))  # the failure mode, with the fraction off
    # The span check alone rejects it too: each query agrees with neighbours 0.1 s away only.
    span = _by_pair(decide(recs, 0.95, GuardConfig(min_support_fraction=0.0), odo))
    assert not any(span[(j, 40)].accepted for j in range(130, 140))
    assert all(span[(j, j - 80)].accepted for j in range(110, 130))
    strict = _by_pair(decide(recs, 0.95, GuardConfig(min_support_fraction=0.5), odo))
    assert not any(strict[(j, 40)].accepted for j in range(130, 140))
    assert all("50% needed" in strict[(j, 40)].reason for j in range(130, 140))
    assert all(strict[(j, j - 80)].accepted for j in range(110, 130))


def _consistent_pair(q0, c0, t0, dt=None):
    """Queries q0, q0 + 1 matching scans c0, c0 + 1 with transforms that agree with each other
    through the odometry (the loop residual is zero), starting from t0; with dt, the second
    query's timestamp is dt after the first's (another scan rate)."""
    t1 = np.linalg.inv(POSES[q0 + 1]) @ POSES[q0] @ t0 @ np.linalg.inv(POSES[c0]) @ POSES[c0 + 1]
    a, b = _rec(q0, c0, t0), _rec(q0 + 1, c0 + 1, t1)
    if dt is not None:
        b = b._replace(query_timestamp=a.query_timestamp + dt)
    return [a, b]


def test_support_span_rejects_two_agreeing_queries_a_tenth_of_a_second_apart():
    """Two consecutive 10 Hz queries that agree with each other on a place 80 m away (as on
    KITTI 02's one false closure) support each other; their run spans 0.1 s. The span guard
    rejects them; a true run of 20 queries (1.9 s) passes it, and so does the same pair at a
    scan every 1.5 s (the simulated forest's rate)."""
    pair = _consistent_pair(140, 10, FALSE_T)
    odo = _odometry()
    d = decide(pair, 0.95, GuardConfig(), odo)
    assert [x.closure.support for x in d] == [1, 1]
    assert not any(x.accepted for x in d)
    assert all(x.failed == ("support",) and "span 0.10 s" in x.reason and "0.5 s needed" in x.reason for x in d)
    # Control: without the span check the count and fraction checks accept the pair.
    off = decide(pair, 0.95, GuardConfig(min_support_span=None), odo)
    assert all(x.accepted for x in off)
    assert all(x.accepted for x in decide(_true_run(), 0.95, GuardConfig(), odo))
    slow = decide(_consistent_pair(140, 10, FALSE_T, dt=1.5), 0.95, GuardConfig(), odo)
    assert all(x.accepted for x in slow)
    with pytest.raises(ValueError, match="min_support_span"):
        GuardConfig(min_support_span=7.0)


def test_support_rejects_a_lone_query_and_needs_odometry_links():
    lone = [_rec(140, 60)]  # a true closure, but no neighbouring query matched anything
    d = decide(lone, 0.95, GuardConfig(), _odometry())
    assert not d[0].accepted and "no neighbour closure within 3.0 s" in d[0].reason
    # Neighbours exist but the odometry does not link them (every step unchained).
    odo = _odometry()
    unchained = Odometry(odo.T_prev_this, np.zeros_like(odo.ok))
    d = decide(_true_run(range(110, 113)), 0.95, GuardConfig(relative=False), unchained)
    assert not any(x.accepted for x in d) and all("none linked by odometry" in x.reason for x in d)
    with pytest.raises(ValueError, match="odometry"):
        decide(lone, 0.95, GuardConfig(), None)


def test_support_residual_is_the_loop_through_the_odometry():
    """A true closure whose transform is off by 2 m (beyond support_t + drift allowance) loses its
    support; the same closure exact keeps it. The residual is measured, not the candidate ids."""
    recs = _true_run(range(110, 116))
    bad = recs[3]._replace(T_query_candidate=recs[3].T_query_candidate @ _pose(2.0, 0.0, 0.0))
    d = _by_pair(decide(recs[:3] + [bad] + recs[4:], 0.95, GuardConfig(), _odometry()))
    assert not d[(113, 33)].accepted and "0 of 5" in d[(113, 33)].reason and "(closest 2.00 m" in d[(113, 33)].reason
    assert d[(112, 32)].accepted and d[(112, 32)].closure.support == 4
    # The full SE(3) residual sees a height error that the planar one leaves to the ICP guards.
    up = recs[3]._replace(T_query_candidate=recs[3].T_query_candidate @ _pose(0.0, 0.0, 0.0, z=2.0))
    mixed = recs[:3] + [up] + recs[4:]
    assert _by_pair(decide(mixed, 0.95, GuardConfig(), _odometry()))[(113, 33)].accepted
    assert not _by_pair(decide(mixed, 0.95, GuardConfig(support_planar=False), _odometry()))[(113, 33)].accepted


@pytest.mark.parametrize("guard, bad, off", [
    ("fitness", dict(fitness=0.2), dict(min_fitness=None)),
    ("rmse", dict(rmse=0.9), dict(max_rmse=None)),
    ("inliers", dict(num_inliers=5), dict(min_inliers=None)),
    ("spread", dict(inlier_spread=0.4), dict(min_spread=None)),
    ("fitness", dict(fitness=float("nan")), dict(min_fitness=None)),  # not measured: never trusted
])
def test_each_pair_guard_rejects_for_its_own_reason(guard, bad, off):
    recs = _true_run() + [_rec(120, 90, FALSE_T, **bad)]
    odo = _odometry()
    d = _by_pair(decide(recs, 0.95, GuardConfig(min_support=None), odo))
    assert d[(120, 90)].failed == (guard,) and not d[(120, 90)].accepted
    assert all(d[(j, j - 80)].accepted for j in range(110, 130))
    ctrl = _by_pair(decide(recs, 0.95, GuardConfig(min_support=None, **off), odo))
    assert ctrl[(120, 90)].accepted


def test_fitness_and_rmse_are_relative_to_the_odometry():
    """The same alignment (fitness 0.5, RMSE 0.45 m) is good on a sensor whose consecutive scans
    align to 0.55 / 0.42 m and poor on one whose align to 0.9 / 0.3 m; relative=False reads the
    thresholds as absolute numbers."""
    recs = [_rec(120, 40, fitness=0.5, rmse=0.45)]
    g = GuardConfig(min_support=None)  # min_fitness 0.8 x reference, max_rmse 1.1 x reference
    odo = _odometry()

    def with_ref(fit, rmse):
        return odo._replace(quality=np.where(np.isnan(odo.quality), np.nan, [fit, rmse]))

    assert odo.reference() == (0.9, 0.4)
    assert decide(recs, 0.95, g, with_ref(0.55, 0.42))[0].accepted
    d = decide(recs, 0.95, g, with_ref(0.9, 0.3))[0]
    assert d.failed == ("fitness", "rmse") and "0.8 x odometry's 0.900" in d.reason and "0.330 m" in d.reason
    absolute = GuardConfig(min_support=None, relative=False, min_fitness=0.45, max_rmse=0.5)
    assert decide(recs, 0.95, absolute, with_ref(0.9, 0.3))[0].accepted
    assert not decide(recs, 0.95, GuardConfig(min_support=None, relative=False, min_fitness=0.6, max_rmse=0.5),
                      None)[0].accepted
    # No odometry reference (no chained step): the relative guards cannot pass anything.
    blank = odo._replace(quality=np.full_like(odo.quality, np.nan))
    assert decide(recs, 0.95, g, blank)[0].failed == ("fitness", "rmse")
    with pytest.raises(ValueError, match="odometry"):
        decide(recs, 0.95, g, None)


def test_ratio_test_rejects_an_ambiguous_query():
    # Query 120 matches its true place (scan 40) and, almost as well, a scan 5 s away in time.
    recs = _true_run() + [_rec(120, 90, FALSE_T, fitness=0.83)]
    g = GuardConfig(min_support=None, ratio=0.9)
    d = _by_pair(decide(recs, 0.95, g, _odometry(), time_window=2.0))
    assert {d[(120, 40)].failed, d[(120, 90)].failed} == {("ratio",)}
    assert "runner-up of another place" in d[(120, 40)].reason
    assert d[(119, 39)].accepted and d[(121, 41)].accepted
    # A rival within time_window of the candidate is the same place: no rejection.
    assert _by_pair(decide(recs, 0.95, g, _odometry(), time_window=30.0))[(120, 40)].accepted
    # Off (the default): both accepted.
    d = _by_pair(decide(recs, 0.95, GuardConfig(min_support=None), _odometry(), time_window=2.0))
    assert d[(120, 40)].accepted and d[(120, 90)].accepted


def test_decisions_do_not_depend_on_the_measuring_floor():
    """Candidates below beta_threshold are measured (fitness) only with a lower floor; they may
    never change a decision at the threshold (rival of the ratio test, supporter)."""
    recs = _true_run() + [_rec(120, 90, FALSE_T, fitness=0.84, beta=0.6)]
    unmeasured = recs[:-1] + [recs[-1]._replace(fitness=float("nan"), rmse=float("nan"))]
    g = GuardConfig(ratio=0.9)
    a = decide(recs, 0.95, g, _odometry(), time_window=2.0)
    b = decide(unmeasured, 0.95, g, _odometry(), time_window=2.0)
    assert [(x.closure.query_id, x.closure.candidate_id, x.accepted, x.closure.support) for x in a] == \
           [(x.closure.query_id, x.closure.candidate_id, x.accepted, x.closure.support) for x in b]
    assert len(a) == 20 and all(x.accepted for x in a)


def test_guard_config_checks_and_off():
    off = GuardConfig.off()
    assert not off.consistency and all(getattr(off, f) is None for f in ("min_fitness", "max_rmse", "min_inliers",
                                                                          "min_spread", "ratio"))
    recs = [_rec(120, 90, FALSE_T, fitness=0.0, num_inliers=0, inlier_spread=0.0, rmse=9.0)]
    assert not off.needs_odometry and decide(recs, 0.95, off)[0].accepted
    assert decide(recs, 0.999, off) == []  # below the beta threshold: not a candidate at all
    with pytest.raises(ValueError, match="min_fitness 1.5"):
        GuardConfig(min_fitness=1.5)
    with pytest.raises(ValueError, match="ratio 0"):
        GuardConfig(ratio=0.0)


def test_index_takes_only_a_guard_config(bundle_dir):
    from geoadapt_jax.checkpoints import load_bundle

    with pytest.raises(TypeError, match="guards must be a GuardConfig, got dict"):
        index_lib.LoopClosureIndex(load_bundle(bundle_dir), guards={"min_fitness": 0.5})


def test_best_per_query_keeps_the_highest_beta():
    recs = [_rec(120, 40, beta=0.97), _rec(120, 41, beta=0.99), _rec(121, 41, beta=0.96)]
    best = index_lib.best_per_query(recs)
    assert [(c.query_id, c.candidate_id) for c in best] == [(120, 41), (121, 41)]


# ----------------------------------------------------------------------------- measurements
def test_odometry_chain_matches_products_and_breaks_at_gaps():
    odo = _odometry(noise=0.05, seed=3)
    poses, seg, path = odo.chain()
    assert seg[0] == 0 and seg[99] == 0 and seg[100] == 1 and seg[149] == 1
    ref = np.eye(4)
    for i in range(101, 150):
        ref = ref @ odo.T_prev_this[i]
    np.testing.assert_allclose(poses[149], ref, atol=1e-9)
    np.testing.assert_allclose(path[99], np.sum(np.linalg.norm(odo.T_prev_this[1:100, :3, 3], axis=1)))
    assert path[100] == 0.0


def test_inlier_spread_matches_numpy_eigenvalues():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(64, 3)) * [5.0, 1.5, 3.0]
    pts = pts @ Rotation.from_euler("z", 30, degrees=True).as_matrix().T
    w = (rng.uniform(size=64) > 0.3) * rng.uniform(0.5, 1.0, 64)
    xy = pts[w > 0, :2].astype(np.float64)
    ref = np.sqrt(np.linalg.eigvalsh(np.cov(xy.T, bias=True))[0])
    np.testing.assert_allclose(float(inlier_spread(pts.astype(np.float32), w.astype(np.float32))), ref, rtol=1e-4)
    assert 1.2 < ref < 1.8  # the minor axis (1.5 m), not the major one (5 m)
    # Inliers on one line (a wall) have no spread across it, however many there are.
    line = np.stack([np.linspace(-20, 20, 64), 0.5 * np.linspace(-20, 20, 64), rng.normal(size=64)], 1)
    assert float(inlier_spread(line.astype(np.float32), np.ones(64, np.float32))) < 0.05  # float32 rounding
    assert float(inlier_spread(pts.astype(np.float32), np.zeros(64, np.float32))) == 0.0


def test_alignment_quality_matches_brute_force():
    rng = np.random.default_rng(1)
    a = rng.uniform(-10, 10, (300, 3))
    t = _pose(1.0, -0.5, 10.0)
    b = (a[:200] - t[:3, 3]) @ t[:3, :3] + rng.normal(0, 0.05, (200, 3))  # b = T^-1 a, plus noise
    b = np.concatenate([b, rng.uniform(30, 40, (50, 3))])  # 50 points with no counterpart
    mb = np.ones(250, bool)
    mb[-5:] = False
    ma = np.ones(300, bool)

    def brute(tt, dmax):
        moved = b[mb] @ tt[:3, :3].T + tt[:3, 3]
        d = np.sqrt(((moved[:, None, :] - a[ma][None]) ** 2).sum(-1)).min(1)
        hit = d <= dmax
        return hit.mean(), np.sqrt(np.mean(d[hit] ** 2))

    for tt in (t, np.eye(4)):
        fit, rmse = alignment_quality(tt, a, ma, b, mb, 0.7)
        ref = brute(tt, 0.7)
        np.testing.assert_allclose([fit, rmse], ref, rtol=1e-9)
    good, _ = alignment_quality(t, a, ma, b, mb, 0.7)
    wrong, _ = alignment_quality(np.eye(4), a, ma, b, mb, 0.7)
    assert good > 0.75 and wrong < 0.3  # the control: a wrong transform aligns few points
    assert alignment_quality(t, a, np.zeros(300, bool), b, mb, 0.7)[0] == 0.0


def test_the_index_module_cannot_reach_ground_truth():
    """Structurally: index.py imports neither the scoring module nor any dataset loader, and
    `decide` takes no pose argument; poses meet closures only in closure_eval."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(index_lib))
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | {
        a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert "geoadapt_jax.closure_eval" not in imported
    assert not any(m and (m.startswith("geoadapt_jax.data.adapters") or m.startswith("geoadapt_jax.data.dataset")
                          or m == "geoadapt_jax.data") for m in imported), imported
    assert "geoadapt_jax.data.preprocess" in imported  # the control: the walk does see its imports
    assert not any("pose" in p for p in inspect.signature(decide).parameters)
