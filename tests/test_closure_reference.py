"""The refined reference (closure_eval.refine_reference): a relative transform re-measured from the
clouds, for ground truth that disagrees with itself between two passes.

Oracle: a synthetic world whose true poses are known; the "ground truth" handed to the function is
the true trajectory with the second pass displaced (what GNSS drift does), so its transform between
the passes is wrong by a known amount, while its local motion stays exact."""

from __future__ import annotations

import numpy as np
import pytest

from geoadapt_jax.closure_eval import planar_errors, refine_reference, structure_xy


def _pose(x, y, yaw):
    t = np.eye(4)
    t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t[:2, 3] = x, y
    return t


def _columns(xy, rng):
    """Vertical structure at world xy: each column as points from z=-1.5 to 0.5 m."""
    z = np.linspace(-1.5, 0.5, 5)
    cols = np.repeat(xy, z.size, axis=0)
    return np.c_[cols, np.tile(z, xy.shape[0])]


def _rich_world(rng):
    """Walls at many headings and poles along a 100 m road."""
    parts = []
    for _ in range(40):
        c = rng.uniform([-10, -25], [110, 25])
        a = rng.uniform(0, np.pi)
        s = np.linspace(-rng.uniform(1, 6), rng.uniform(1, 6), 40)
        parts.append(c + s[:, None] * [np.cos(a), np.sin(a)])
    parts.append(rng.uniform([-10, -25], [110, 25], (150, 2)))
    return _columns(np.concatenate(parts), rng)


def _corridor_world(rng):
    """Two straight, featureless walls 8 m apart: the position along them is not in the geometry."""
    x = np.arange(-60, 170, 0.1)
    xy = np.r_[np.c_[x, np.full_like(x, 4.0)], np.c_[x, np.full_like(x, -4.0)]]
    return _columns(xy, rng)


def _scans(world, poses, rng, reach=30.0):
    """Each scan: the structure within reach, and flat ground sampled afresh (as a LiDAR does)."""
    out = []
    for p in poses:
        local = (world[:, :3] - p[:3, 3]) @ p[:3, :3]
        keep = np.linalg.norm(local[:, :2], axis=1) < reach
        ground = np.c_[rng.uniform(-reach, reach, (1500, 2)), np.full(1500, -1.7)]
        out.append(np.r_[local[keep] + rng.normal(0, 0.01, (int(keep.sum()), 3)), ground])
    return out


def _two_passes(world_fn, offset=(0.9, -0.7, np.deg2rad(1.2)), seed=0):
    """Scans 0..39 drive x = 0..78 m; scans 40..79 drive it again 0.4 m to the side, 60 s later.
    Returns true poses, the displaced ground truth, timestamps and the scans."""
    rng = np.random.default_rng(seed)
    world = world_fn(rng)
    xs = np.arange(40) * 2.0
    true = np.array([_pose(x, 0.0, 0.02 * np.sin(x / 9)) for x in xs]
                    + [_pose(x + 0.7, 0.4, 0.03 * np.cos(x / 7)) for x in xs])
    ts = np.r_[np.arange(40) * 0.2, 60.0 + np.arange(40) * 0.2]
    shift = _pose(*offset)
    gt = true.copy()
    gt[40:] = shift @ true[40:]  # the second pass displaced as a whole: local motion stays exact
    return true, gt, ts, _scans(world, true, rng)


PAIRS = np.array([(40 + i, i) for i in (5, 12, 20, 28, 33)])


def test_structure_xy_against_brute_force():
    rng = np.random.default_rng(3)
    pts = np.r_[np.c_[rng.uniform(0, 4, (300, 2)), rng.uniform(-2, 2, 300)],    # tall: kept
                np.c_[rng.uniform(10, 14, (300, 2)), rng.uniform(0, 0.1, 300)]]  # flat: dropped
    got = structure_xy(pts, cell=0.5, min_extent=0.3)
    want = []
    keys = np.floor(pts[:, :2] / 0.5).astype(int)
    for k in {tuple(k) for k in keys}:
        m = np.all(keys == k, axis=1)
        if pts[m, 2].max() - pts[m, 2].min() >= 0.3:
            want.append(pts[m, :2].mean(0))
    want = np.array(sorted(map(tuple, want)))
    got = np.array(sorted(map(tuple, got)))
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.all(got[:, 0] < 5)  # only the tall patch
    flat = pts.copy()
    flat[:, 2] = 0.0
    assert structure_xy(flat).shape == (0, 2)  # control: the same cloud without heights holds no structure


def test_refined_reference_recovers_the_true_transform():
    true, gt, ts, scans = _two_passes(_rich_world)
    ref = refine_reference(PAIRS, gt, ts, lambda i: scans[i], window=0.5)
    want = np.stack([np.linalg.solve(true[q], true[k]) for q, k in PAIRS])
    te, re = planar_errors(ref["T"], want)
    assert te.max() < 0.05 and re.max() < 0.1, (te, re)
    # Control: the displaced ground truth is off by the displacement, which the refinement removed.
    te0, re0 = planar_errors(ref["T_ground_truth"], want)
    assert te0.min() > 0.5 and re0.min() > 1.0
    assert ref["determined"].all()
    assert np.all(ref["fitness"] > ref["fitness_ground_truth"])


def _periodic_world(rng):
    """Poles every 1.5 m along both sides of the road and a few walls: ICP alone snaps to the
    wrong period."""
    x = np.arange(-60, 170, 1.5)
    poles = np.r_[np.c_[x, np.full_like(x, 6.0)], np.c_[x, np.full_like(x, -6.0)]]
    s = np.linspace(-3, 3, 30)
    walls = [c + np.c_[s, 0.3 * s] for c in rng.uniform([-10, 8], [110, 20], (6, 2))]
    return _columns(np.r_[poles, np.concatenate(walls)], rng)


def test_the_search_escapes_a_repeating_pattern():
    true, gt, ts, scans = _two_passes(_periodic_world, offset=(1.0, 0.0, 0.0))
    want = np.stack([np.linalg.solve(true[q], true[k]) for q, k in PAIRS])
    ref = refine_reference(PAIRS, gt, ts, lambda i: scans[i], window=0.5)
    te, _ = planar_errors(ref["T"], want)
    assert te.max() < 0.05 and ref["determined"].all()
    # Control: ICP from the ground truth alone (no search) lands a period off, and says it cannot tell.
    icp = refine_reference(PAIRS, gt, ts, lambda i: scans[i], window=0.5, search=0.0, search_deg=0.0)
    te0, _ = planar_errors(icp["T"], want)
    assert np.all(te0 > 1.0) and not icp["determined"].any()


def test_a_corridor_is_undetermined():
    _, gt, ts, scans = _two_passes(_corridor_world, offset=(0.0, 0.0, 0.0))
    ref = refine_reference(PAIRS, gt, ts, lambda i: scans[i], window=0.5)
    assert not ref["determined"].any() and np.all(ref["runner_up"] > 0.97)
    # Control: the rich world's references are determined, well below the ambiguity bound.
    _, gt2, ts2, scans2 = _two_passes(_rich_world, offset=(0.0, 0.0, 0.0))
    ref2 = refine_reference(PAIRS, gt2, ts2, lambda i: scans2[i], window=0.5)
    assert ref2["determined"].all() and np.all(ref2["runner_up"] < 0.9)


def test_the_reference_never_sees_an_estimate():
    """Same reference whatever was estimated: the function takes no estimate; and its result for
    a pair does not depend on which other pairs are refined with it."""
    _, gt, ts, scans = _two_passes(_rich_world)
    one = refine_reference(PAIRS[2:3], gt, ts, lambda i: scans[i], window=0.5)
    many = refine_reference(PAIRS, gt, ts, lambda i: scans[i], window=0.5)
    np.testing.assert_allclose(one["T"][0], many["T"][2], atol=1e-12)


def test_bad_input():
    _, gt, ts, scans = _two_passes(_rich_world)
    with pytest.raises(ValueError, match=r"scan ids must lie in 0..79, saw 0..80"):
        refine_reference([(80, 0)], gt, ts, lambda i: scans[i])
    with pytest.raises(ValueError, match=r"expected poses \[S, 4, 4\] and timestamps \[S\]"):
        refine_reference([(1, 0)], gt, ts[:-1], lambda i: scans[i])
    with pytest.raises(ValueError, match=r"structure_xy: expected points \[N, >=3\], saw shape \(5, 2\)"):
        structure_xy(np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"expected window, search, search_deg >= 0 and res, yaw_step_deg > 0; saw -1"):
        refine_reference([(1, 0)], gt, ts, lambda i: scans[i], window=-1.0)
    empty = refine_reference(np.zeros((0, 2), int), gt, ts, lambda i: scans[i])
    assert empty["T"].shape == (0, 4, 4)


# ----------------------------------------------------------------------------- the index's own search
def test_grid_search_escapes_a_repeating_pattern():
    """registration.grid_search then ICP on two single scans of the periodic road: the true
    transform, where ICP alone from the same start settles a period (1.5 m) away."""
    from geoadapt_jax.registration import grid_search, refine_icp

    true, _, _, scans = _two_passes(_periodic_world, offset=(0.0, 0.0, 0.0))
    q, k = 52, 12
    want = np.linalg.solve(true[q], true[k])
    start = _pose(1.0, 0.1, np.deg2rad(0.8)) @ want  # 1 m along the road and a little heading off
    a, b = scans[q][:, :3], scans[k][:, :3]
    ma, mb = np.ones(len(a), bool), np.ones(len(b), bool)
    t, fit = grid_search(start, a, ma, b, mb, search=1.5, step=0.2, max_dist=0.3)
    t = refine_icp(t, a, ma, b, mb, 0.5)
    te, re = planar_errors(t[None], want[None])
    assert te[0] < 0.05 and re[0] < 0.2
    from geoadapt_jax.registration import alignment_quality

    assert fit > alignment_quality(start, a, ma, b, mb, 0.3)[0]  # the search's pose aligns more than the start
    t0 = refine_icp(start, a, ma, b, mb, 0.5)  # control
    te0, _ = planar_errors(t0[None], want[None])
    assert te0[0] > 1.0
    # Empty clouds: the start comes back, with no fitness.
    t_e, f_e = grid_search(start, a, np.zeros(len(a), bool), b, mb)
    np.testing.assert_array_equal(t_e, start)
    assert f_e == 0.0


def test_search_closures_bad_input():
    from geoadapt_jax.index import search_closures

    for kw in ({"search": 0.0}, {"search": float("nan")}, {"search_deg": -1.0}, {"step": 0.0}):
        with pytest.raises(ValueError, match="search_closures: expected search > 0 m"):
            search_closures(None, [], **kw)


def test_shift_covariance_against_a_loop():
    from geoadapt_jax.registration import shift_covariance

    g = np.arange(-10, 11) * 0.1
    gx, gy = np.meshgrid(g, g, indexing="ij")
    shifts = np.c_[gx.ravel(), gy.ravel()]
    fit = np.where((np.abs(shifts[:, 0] - 0.3) <= 0.6) & (np.abs(shifts[:, 1]) <= 0.1), 0.9, 0.5)
    fit[np.flatnonzero((np.abs(shifts[:, 0] - 0.3) < 1e-9) & (np.abs(shifts[:, 1]) < 1e-9))] = 0.92  # the best
    want = np.zeros((2, 2))
    best = np.array([0.3, 0.0])
    near = [s for s, f in zip(shifts, fit) if f >= 0.95 * 0.92]
    for s in near:
        want += np.outer(s - best, s - best) / len(near)
    np.testing.assert_allclose(shift_covariance(shifts, fit, 0.95), want, atol=1e-12)
    assert want[0, 0] > 10 * want[1, 1]  # a ridge along x
    with pytest.raises(ValueError, match=r"shift_covariance: expected shifts \[K, 2\] and fitness \[K\]"):
        shift_covariance(shifts, fit[:-1])


def test_fitness_landscape_finds_the_corridor():
    """The landscape of one scan on another slides along a featureless corridor, not across it; in
    the rich world it does not slide (control)."""
    from geoadapt_jax.registration import fitness_landscape, shift_covariance

    for world, slides in ((_corridor_world, True), (_rich_world, False)):
        true, _, _, scans = _two_passes(world, offset=(0.0, 0.0, 0.0))
        q, k = 52, 12
        t = np.linalg.solve(true[q], true[k])
        a, b = scans[q][:, :3], scans[k][:, :3]
        shifts, fit = fitness_landscape(t, a, np.ones(len(a), bool), b, np.ones(len(b), bool), search=2.0, step=0.2,
                                        max_dist=0.3, num_points=512)
        cov = shift_covariance(shifts, fit, 0.95)
        sd = np.sqrt(np.diag(cov))
        if slides:
            assert sd[0] > 0.8 and sd[0] > 3 * sd[1], sd  # along x, the corridor's axis
        else:
            assert sd.max() < 0.3, sd
