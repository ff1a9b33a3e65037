"""The switches of geoadapt_jax.testing that benchmarks use: each gives the numbers of the route
it switches to, and the library's own route is back once the context exits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax import ops, testing
from geoadapt_jax.gcc import classifier
from geoadapt_jax.ops import neighbors, sampling


def _cloud(seed, n, scale=5.0):
    return np.random.default_rng(seed).uniform(-scale, scale, size=(n, 3)).astype(np.float32)


def _jaxpr(fn, *args):
    # A new function each time: JAX caches a trace per function, and the switches are read when
    # a call is traced.
    return str(jax.make_jaxpr(lambda *a: fn(*a))(*args))


def test_reference_neighbour_ops_same_neighbours_and_restored_on_exit():
    pts, q = _cloud(0, 200), _cloud(1, 40)
    mask = np.random.default_rng(2).random(200) < 0.7
    knn = lambda a, b, m: ops.knn(a, b, m, 8)  # noqa: E731
    fps = lambda x, m: ops.farthest_point_sampling(x, m, 16)  # noqa: E731
    ball = lambda a, b, m: ops.ball_query(a, b, m, 2.0, 8)  # noqa: E731
    fast = knn(q, pts, mask), fps(pts, mask), ball(q, pts, mask)
    assert "_knn_reference_jit" not in _jaxpr(knn, q, pts, mask)
    with testing.reference_neighbour_ops():
        # Traced inside the context: the first implementations run, with the same results.
        assert "_knn_reference_jit" in _jaxpr(knn, q, pts, mask)
        assert "_fps_reference" in _jaxpr(fps, pts, mask)
        assert "_knn_reference_jit" in _jaxpr(ball, q, pts, mask)
        ref = knn(q, pts, mask), fps(pts, mask), ball(q, pts, mask)
    for a, b in zip(jax.tree_util.tree_leaves(fast), jax.tree_util.tree_leaves(ref)):
        if a.dtype == np.float32:
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Restored: the fast kernels trace again, and the switches read False.
    assert "_knn_reference_jit" not in _jaxpr(knn, q, pts, mask)
    assert "_fps_reference" not in _jaxpr(fps, pts, mask)
    assert "_knn_reference_jit" not in _jaxpr(ball, q, pts, mask)
    assert neighbors.set_reference_kernel(False) is False and sampling.set_reference_kernel(False) is False


def test_reference_neighbour_ops_restored_after_an_error():
    with pytest.raises(RuntimeError), testing.reference_neighbour_ops():
        raise RuntimeError("inside")
    pts = _cloud(3, 50)
    assert "_knn_reference_jit" not in _jaxpr(lambda p: ops.knn(p, p, jnp.ones(50, bool), 4), pts)


def test_context_median_replaces_the_median_and_restores_it():
    rng = np.random.default_rng(0)
    prof = rng.uniform(size=(2, 6, 4)).astype(np.float32)
    score = rng.uniform(0.01, 0.5, size=(2, 6)).astype(np.float32)
    valid = np.ones((2, 6), bool)
    valid[1, 3:] = False
    want = np.asarray(classifier.context_features(prof, score, valid))
    with testing.context_median(testing.sorted_median):
        same = np.asarray(classifier.context_features(prof, score, valid))
    np.testing.assert_allclose(same, want, rtol=1e-6, atol=1e-6)  # another route to the same medians
    # Control: a median of 0 makes the relative halves equal the absolute ones.
    with testing.context_median(lambda x, v: jnp.zeros(x.shape[:-1], x.dtype)):
        zero = np.asarray(classifier.context_features(prof, score, valid))
    n = prof.shape[-1]
    np.testing.assert_array_equal(zero[..., n:2 * n], zero[..., :n])
    assert np.abs(zero - want).max() > 1e-2
    np.testing.assert_array_equal(np.asarray(classifier.context_features(prof, score, valid)), want)
    assert classifier.set_context_median(None) is classifier.masked_median


def test_voxel_downsample_segment_is_the_library_route():
    rng = np.random.default_rng(1)
    xyz = _cloud(4, 256, scale=4.0)
    mask = rng.random(256) < 0.8
    got = jax.jit(testing.voxel_downsample, static_argnames="reduce")(xyz, mask, 0.5, reduce="segment")
    want = ops.voxel_downsample(xyz, mask, 0.5)
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(want[1]))
    np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(want[0]))
    with pytest.raises(ValueError, match="reduce must be one of"):
        testing.voxel_downsample(xyz, mask, 0.5, reduce="sort")


@pytest.mark.slow  # compiles the associative-scan reduction (slow to compile)
def test_voxel_downsample_scan_gives_the_same_voxels():
    rng = np.random.default_rng(2)
    xyz = _cloud(5, 512, scale=6.0)
    mask = rng.random(512) < 0.7
    a = testing.voxel_downsample(jnp.asarray(xyz), jnp.asarray(mask), 1.0, reduce="scan")
    b = ops.voxel_downsample(xyz, mask, 1.0)
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), atol=1e-5)


def test_sorted_median_and_the_library_median_against_numpy():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(7, 9)).astype(np.float32)
    valid = rng.uniform(size=(7, 9)) < 0.6
    valid[0] = False  # no valid value: 0
    valid[1] = True
    want = np.array([np.median(r[v].astype(np.float64)) if v.any() else 0.0 for r, v in zip(x, valid)])
    np.testing.assert_allclose(np.asarray(testing.sorted_median(jnp.asarray(x), jnp.asarray(valid))), want, rtol=1e-6)
    # The library's median sums the two middles before halving, which overflows (to a discarded
    # inf) on a row with nothing valid; this suite runs with jax_debug_infs, so that row is left out.
    got = classifier.masked_median(jnp.asarray(x[1:]), jnp.asarray(valid[1:]))
    np.testing.assert_allclose(np.asarray(got), want[1:], rtol=1e-6)
