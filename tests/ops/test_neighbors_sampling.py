"""knn / ball_query against scipy cKDTree, farthest point sampling against a float64 greedy."""

import jax
import numpy as np
import pytest
from scipy.spatial import cKDTree

from geoadapt_jax import ops


def _points(seed, n, scale=5.0):
    return np.random.default_rng(seed).uniform(-scale, scale, size=(n, 3)).astype(np.float32)


def test_knn_matches_kdtree_and_ignores_padding():
    pts, q = _points(0, 600), _points(1, 80)
    mask = np.random.default_rng(2).random(600) < 0.6
    # Control: every padded point is moved onto a query, where it would be the nearest.
    pts[~mask] = q[np.arange((~mask).sum()) % 80]
    idx, d2, valid = (np.asarray(a) for a in ops.knn(q, pts, mask, 8))
    vidx = np.flatnonzero(mask)
    dd, ii = cKDTree(pts[mask].astype(np.float64)).query(q.astype(np.float64), k=8)
    assert valid.all() and mask[idx].all()
    np.testing.assert_array_equal(idx, vidx[ii])
    np.testing.assert_allclose(d2, dd**2, rtol=1e-4, atol=1e-6)
    assert np.all(np.diff(d2, axis=1) >= 0)
    # The control bites: without the mask the padded points win.
    idx_nomask = np.asarray(ops.knn(q, pts, np.ones(600, bool), 8)[0])
    assert not mask[idx_nomask[:, 0]].all()


def test_knn_fewer_valid_than_k_and_none_valid():
    pts, q = _points(3, 20), _points(4, 5)
    mask = np.zeros(20, bool)
    mask[[3, 11, 17]] = True
    idx, d2, valid = (np.asarray(a) for a in ops.knn(q, pts, mask, 6))
    np.testing.assert_array_equal(valid, np.tile(np.arange(6) < 3, (5, 1)))
    assert set(idx[:, :3].ravel()) <= {3, 11, 17}
    np.testing.assert_array_equal(idx[:, 3:], np.repeat(idx[:, :1], 3, axis=1))
    np.testing.assert_allclose(d2, ((q[:, None] - pts[idx]) ** 2).sum(-1), rtol=1e-5)
    idx, d2, valid = (np.asarray(a) for a in ops.knn(q, pts, np.zeros(20, bool), 4))
    assert not valid.any() and np.all(idx == 0) and np.all(d2 == 0)


def test_knn_query_chunk_jit_nojit_no_recompile():
    pts, q = _points(5, 300), _points(6, 70)
    mask = np.random.default_rng(7).random(300) < 0.9
    full = ops.knn(q, pts, mask, 5)
    chunked = ops.knn(q, pts, mask, 5, query_chunk=16)
    for a, b in zip(full, chunked):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with jax.disable_jit():
        eager = ops.knn(q[:10], pts, mask, 5)
    for a, b in zip(full, eager):
        np.testing.assert_allclose(np.asarray(a)[:10], np.asarray(b), rtol=1e-6)
    f = jax.jit(ops.knn, static_argnames="k")
    f(q, pts, mask, k=5)
    f(q + 1, pts * 2, ~mask, k=5)
    assert f._cache_size() == 1
    with pytest.raises(ValueError, match=r"k must be in \[1, N=300\]"):
        ops.knn(q, pts, mask, 301)
    with pytest.raises(ValueError, match=r"query must be \[Q, 3\]"):
        ops.knn(q[:, :2], pts, mask, 3)


def test_ball_query_matches_kdtree():
    pts, q = _points(8, 500, scale=3.0), _points(9, 60, scale=5.0)
    mask = np.random.default_rng(10).random(500) < 0.7
    pts[~mask] = q[np.arange((~mask).sum()) % 60]  # control, as for knn
    radius, k = 1.2, 16
    idx, valid = (np.asarray(a) for a in ops.ball_query(q, pts, mask, radius, k))
    tree = cKDTree(pts[mask].astype(np.float64))
    vidx = np.flatnonzero(mask)
    for i in range(len(q)):
        found = sorted(tree.query_ball_point(q[i].astype(np.float64), radius))
        d = np.linalg.norm(pts[mask][found] - q[i], axis=1)
        want = vidx[np.array(found, int)[np.argsort(d)]][:k]
        n = len(want)
        assert valid[i].sum() == n and valid[i, :n].all()
        np.testing.assert_array_equal(idx[i, :n], want)
        if n:
            assert np.all(idx[i, n:] == idx[i, 0])
        else:  # no neighbour in radius: the nearest valid point, never a padded one
            assert mask[idx[i]].all() and len(set(idx[i])) == 1
    assert (valid.sum(1) == 0).any() and (valid.sum(1) == k).any()  # both regimes exercised
    f = jax.jit(ops.ball_query, static_argnames="k")
    f(q, pts, mask, 0.5, k=4)
    f(q, pts, mask, 0.9, k=4)  # a new radius is data, not a new program
    assert f._cache_size() == 1


def _fps_oracle(xyz, mask, s):
    xyz = xyz.astype(np.float64)
    valid_idx = np.flatnonzero(mask)
    chosen = [valid_idx[0]]
    dmin = np.full(len(xyz), np.inf)
    dmin[~mask] = -np.inf
    for _ in range(1, min(s, len(valid_idx))):
        dmin = np.minimum(dmin, ((xyz - xyz[chosen[-1]]) ** 2).sum(1))
        dmin[chosen] = -1
        chosen.append(int(np.argmax(dmin)))
    return np.array(chosen)


def test_fps_matches_greedy_and_never_picks_padding():
    xyz = _points(11, 400)
    mask = np.random.default_rng(12).random(400) < 0.5
    mask[0] = False  # start must be the first *valid* row
    # Control: padded rows far away would be the farthest points of all.
    xyz[~mask] = np.float32(1000.0) * np.sign(_points(13, (~mask).sum()))
    idx, valid = (np.asarray(a) for a in ops.farthest_point_sampling(xyz, mask, 32))
    want = _fps_oracle(xyz, mask, 32)
    np.testing.assert_array_equal(idx, want)
    assert valid.all() and idx[0] == np.flatnonzero(mask)[0]
    idx_nomask = np.asarray(ops.farthest_point_sampling(xyz, np.ones(400, bool), 32)[0])
    assert not mask[idx_nomask].all()


def test_fps_fewer_valid_than_samples():
    xyz = _points(14, 50)
    mask = np.zeros(50, bool)
    mask[[5, 9, 20, 33]] = True
    idx, valid = (np.asarray(a) for a in ops.farthest_point_sampling(xyz, mask, 8))
    np.testing.assert_array_equal(valid, np.arange(8) < 4)
    assert sorted(idx[:4]) == [5, 9, 20, 33] and mask[idx].all()
    idx, valid = (np.asarray(a) for a in ops.farthest_point_sampling(xyz, np.zeros(50, bool), 3))
    assert not valid.any() and np.all(idx == 0)


def test_fps_jit_nojit_no_recompile():
    xyz, mask = _points(15, 64), np.random.default_rng(16).random(64) < 0.8
    a = ops.farthest_point_sampling(xyz, mask, 10)
    with jax.disable_jit():
        b = ops.farthest_point_sampling(xyz, mask, 10)
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))
    f = jax.jit(ops.farthest_point_sampling, static_argnames="num_samples")
    f(xyz, mask, num_samples=10)
    f(xyz * 3, ~mask, num_samples=10)
    assert f._cache_size() == 1
    with pytest.raises(ValueError, match="num_samples must be >= 1"):
        ops.farthest_point_sampling(xyz, mask, 0)


# --- The fast paths against the first implementations (kept private as baselines) -------------

from geoadapt_jax.ops import neighbors as _nb  # noqa: E402
from geoadapt_jax.ops import sampling as _smp  # noqa: E402


def _tie_cloud(seed, n):
    """Points on a coarse integer grid: many exactly tied distances, to pin the tie order."""
    return np.random.default_rng(seed).integers(-3, 4, size=(n, 3)).astype(np.float32)


@pytest.mark.parametrize("k", [1, 3, 16])
def test_knn_fast_path_equals_reference_batched(k):
    rng = np.random.default_rng(20 + k)
    pts = np.stack([_points(21, 300), _tie_cloud(22, 300), _points(23, 300), _points(24, 300)])
    q = np.stack([_points(25, 40), _tie_cloud(26, 40), _points(27, 40), _points(28, 40)])
    mask = rng.random((4, 300)) < 0.7
    mask[2] = False
    mask[2, [4, 7]] = True  # fewer valid points than k (for k > 2)
    mask[3] = False  # none valid
    fast = jax.vmap(lambda a, b, c: ops.knn(a, b, c, k))(q, pts, mask)
    ref = jax.vmap(lambda a, b, c: _nb._knn_reference(a, b, c, k))(q, pts, mask)
    np.testing.assert_array_equal(np.asarray(fast[0]), np.asarray(ref[0]))
    np.testing.assert_array_equal(np.asarray(fast[2]), np.asarray(ref[2]))
    np.testing.assert_allclose(np.asarray(fast[1]), np.asarray(ref[1]), rtol=1e-6, atol=1e-6)
    idx, valid = np.asarray(fast[0]), np.asarray(fast[2])
    assert not valid[3].any() and np.all(idx[3] == 0)
    for b in range(3):  # a valid slot never points at a padded row
        assert mask[b][idx[b][valid[b]]].all()
    # Ties on the grid go to the lower row, as in a stable float64 argsort of the valid points.
    d = ((q[1][:, None].astype(np.float64) - pts[1][None]) ** 2).sum(-1)
    d[:, ~mask[1]] = np.inf
    np.testing.assert_array_equal(idx[1], np.argsort(d, axis=1, kind="stable")[:, :k])


def test_knn_uses_xla_topk_kernel_not_a_sort():
    # Regression guard: slicing top_k's outputs (the column-0 fix-up) once made XLA fall back to
    # sorting every [N] row, ~25x slower; the compiled program must call the TopK kernel.
    f = jax.jit(jax.vmap(lambda a, b, c: ops.knn(a, b, c, 16)))
    hlo = f.lower(np.zeros((2, 64, 3), np.float32), np.zeros((2, 256, 3), np.float32), np.ones((2, 256), bool))
    txt = hlo.compile().as_text()
    assert 'custom_call_target="TopK"' in txt and " sort(" not in txt
    # Control: the reference implementation shows the slow pattern, so the check can fail.
    g = jax.jit(jax.vmap(lambda a, b, c: _nb._knn_reference(a, b, c, 16)))
    ref_txt = g.lower(np.zeros((2, 64, 3), np.float32), np.zeros((2, 256, 3), np.float32), np.ones((2, 256), bool))
    assert " sort(" in ref_txt.compile().as_text()


def test_fps_fast_path_equals_reference_batched():
    rng = np.random.default_rng(30)
    xyz = np.stack([_points(31, 200), _tie_cloud(32, 200), _points(33, 200), _points(34, 200)])
    mask = rng.random((4, 200)) < 0.8
    mask[2] = False
    mask[2, [3, 50, 51]] = True  # fewer valid than samples
    mask[3] = False  # none valid
    for s in (1, 2, 40):
        fast = jax.vmap(lambda a, m: ops.farthest_point_sampling(a, m, s))(xyz, mask)
        ref = jax.vmap(lambda a, m: _smp._farthest_point_sampling_reference(a, m, s))(xyz, mask)
        np.testing.assert_array_equal(np.asarray(fast[0]), np.asarray(ref[0]))
        np.testing.assert_array_equal(np.asarray(fast[1]), np.asarray(ref[1]))
    idx, valid = (np.asarray(a) for a in fast)
    np.testing.assert_array_equal(idx[0], _fps_oracle(xyz[0], mask[0], 40))
    assert mask[1][idx[1]].all() and len(set(idx[1])) == 40  # grid duplicates are distinct picks
    assert valid[2].sum() == 3 and not valid[3].any() and np.all(idx[3] == 0)


def test_knn_distances_differentiable_through_fast_path():
    # interpolation weights use dist2; a gradient w.r.t. the queries must still flow.
    pts, q = _points(40, 50), _points(41, 6)
    g = jax.grad(lambda qq: ops.knn(qq, pts, np.ones(50, bool), 4)[1].sum())(q)
    idx = np.asarray(ops.knn(q, pts, np.ones(50, bool), 4)[0])
    want = 2 * (q[:, None] - pts[idx]).sum(1)
    np.testing.assert_allclose(np.asarray(g), want, rtol=1e-4, atol=1e-4)
