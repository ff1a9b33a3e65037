"""Numerics of geoadapt_jax.gcc.core against float64 numpy oracles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax.gcc import core


def _np_consistency(xa, xb, d_thr, mask):
    xa = np.asarray(xa, np.float64)
    xb = np.asarray(xb, np.float64)
    da = np.linalg.norm(xa[:, None] - xa[None], axis=-1)
    db = np.linalg.norm(xb[:, None] - xb[None], axis=-1)
    m = np.maximum(0.0, 1.0 - (da - db) ** 2 / d_thr**2)
    np.fill_diagonal(m, 1.0)
    m[~mask] = 0.0
    m[:, ~mask] = 0.0
    return m


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _pair(rng, n, inlier_frac=0.5, noise=0.05, extent=20.0):
    """Correspondences: an inlier cluster related by a rigid motion, the rest random."""
    xa = rng.uniform(-extent, extent, size=(n, 3))
    r, t = _rotation(rng), rng.normal(size=3) * 5
    xb = xa @ r.T + t + rng.normal(size=(n, 3)) * noise
    k = int(n * inlier_frac)
    xb[k:] = rng.uniform(-extent, extent, size=(n - k, 3))
    return xa.astype(np.float32), xb.astype(np.float32)


def test_consistency_matrix_matches_numpy_float64():
    rng = np.random.default_rng(0)
    xa, xb = _pair(rng, 96)
    mask = rng.uniform(size=96) > 0.2
    got = np.asarray(core.consistency_matrix(xa, xb, 1.2, mask))
    want = _np_consistency(xa, xb, 1.2, mask)
    assert (want[mask][:, mask] > 0).mean() > 0.2  # the test exercises non-trivial entries
    np.testing.assert_allclose(got, want, atol=2e-5)
    np.testing.assert_array_equal(got, got.T)


def test_consistency_matrix_accurate_far_from_origin():
    # Nearby points 80 m away: the Gram-matrix form would lose ~1e-2 m here.
    rng = np.random.default_rng(1)
    xa = (np.array([80.0, 0.0, 0.0]) + rng.normal(size=(32, 3)) * 0.3).astype(np.float32)
    xb = (xa + rng.normal(size=(32, 3)) * 0.2).astype(np.float32)
    got = np.asarray(core.consistency_matrix(xa, xb, 0.4, None))
    np.testing.assert_allclose(got, _np_consistency(xa, xb, 0.4, np.ones(32, bool)), atol=1e-3)


@pytest.mark.allow_nonfinite  # inf in padded rows on purpose
def test_consistency_matrix_masked_values_have_no_effect():
    rng = np.random.default_rng(2)
    xa, xb = _pair(rng, 40)
    mask = np.arange(40) < 30
    xa2, xb2 = xa.copy(), xb.copy()
    xa2[30:] = 1e6
    xb2[30:] = np.inf
    a = core.consistency_matrix(xa, xb, 1.0, mask)
    b = core.consistency_matrix(xa2, xb2, 1.0, mask)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.isfinite(np.asarray(b)))


def test_consistency_matrix_grad_finite_on_duplicates_and_masked():
    rng = np.random.default_rng(3)
    xa, xb = _pair(rng, 16)
    xa[3] = xa[4]  # coincident points: the length is 0, sqrt must not blow up
    xb[3] = xb[4]
    mask = np.arange(16) < 12

    def f(a, b, m):
        return jnp.sum(core.consistency_matrix(a, b, 1.0, m) ** 2)

    for m in (mask, np.zeros(16, bool)):
        ga, gb = jax.grad(f, argnums=(0, 1))(jnp.asarray(xa), jnp.asarray(xb), m)
        assert np.all(np.isfinite(np.asarray(ga))) and np.all(np.isfinite(np.asarray(gb)))
        assert np.all(np.asarray(ga)[~m] == 0)


def test_consistency_matrix_bad_shapes():
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        core.consistency_matrix(np.zeros((5, 3)), np.zeros((4, 3)), 1.0)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        core.consistency_matrix(np.zeros((5, 2)), np.zeros((5, 2)), 1.0)


def test_leading_eigenvector_matches_eigh():
    rng = np.random.default_rng(4)
    xa, xb = _pair(rng, 128, inlier_frac=0.4)
    mask = rng.uniform(size=128) > 0.1
    m64 = _np_consistency(xa, xb, 1.2, mask)
    w, vecs = np.linalg.eigh(m64[mask][:, mask])
    assert w[-2] / w[-1] < 0.5  # a spectral gap, so 10 iterations converge
    v = np.asarray(core.leading_eigenvector(jnp.asarray(m64, jnp.float32), num_iters=10, mask=mask))
    assert np.all(v >= 0) and np.all(v[~mask] == 0)
    assert abs(np.linalg.norm(v) - 1.0) < 1e-4
    cos = abs(v[mask] @ vecs[:, -1])
    assert cos >= 0.999
    # Control: the start vector (no iteration) is not the eigenvector.
    v0 = np.asarray(core.leading_eigenvector(jnp.asarray(m64, jnp.float32), num_iters=0, mask=mask))
    assert abs(v0[mask] @ vecs[:, -1]) < 0.99


def test_leading_eigenvector_zero_and_fully_masked():
    z = core.leading_eigenvector(jnp.zeros((8, 8)), 10)
    np.testing.assert_array_equal(np.asarray(z), 0.0)
    m = jnp.ones((8, 8))
    f = core.leading_eigenvector(m, 10, mask=jnp.zeros(8, bool))
    np.testing.assert_array_equal(np.asarray(f), 0.0)
    g = jax.grad(lambda m: jnp.sum(core.leading_eigenvector(m, 10, mask=jnp.zeros(8, bool))))(m)
    assert np.all(np.isfinite(np.asarray(g)))
    g0 = jax.grad(lambda m: jnp.sum(core.leading_eigenvector(m, 10)))(jnp.zeros((8, 8)))
    assert np.all(np.isfinite(np.asarray(g0)))


def test_leading_eigenvector_rejects_non_square():
    with pytest.raises(ValueError, match="square"):
        core.leading_eigenvector(jnp.zeros((3, 4)))


def test_blockwise_matches_dense():
    rng = np.random.default_rng(5)
    xa, xb = _pair(rng, 100)
    mask = rng.uniform(size=100) > 0.2
    v = jnp.asarray(rng.uniform(size=100), jnp.float32)
    m = core.consistency_matrix(xa, xb, 1.2, mask)
    mv = core.consistency_matvec(xa, xb, v, 1.2, mask, block_size=32)  # 100 = 3 full blocks + 4
    np.testing.assert_allclose(np.asarray(mv), np.asarray(m @ v), rtol=1e-5, atol=1e-5)
    e_dense = core.leading_eigenvector(m, 10, mask)
    e_block = core.leading_eigenvector_blockwise(xa, xb, 1.2, 10, mask, block_size=32)
    np.testing.assert_allclose(np.asarray(e_block), np.asarray(e_dense), atol=1e-5)
    s_dense = core.sgv_score(xa, xb, mask, 1.2, 5)
    s_block = core.sgv_score(xa, xb, mask, 1.2, 5, block_size=32)
    np.testing.assert_allclose(float(s_block), float(s_dense), rtol=1e-5)


def test_inlier_profile_oracle_and_switches():
    e = np.array([0.1, 0.5, 0.0, 0.3, 0.9, 0.2], np.float32)
    mask = np.array([1, 1, 1, 1, 0, 1], bool)
    got = np.asarray(core.inlier_profile(e, mask))
    valid = e[mask]
    want = np.concatenate([np.sort(np.maximum(valid / valid.max(), core.PROFILE_FLOOR))[::-1], [0.0]])
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[0] == 1.0 and np.all(got[:5] > 0) and got[5] == 0
    np.testing.assert_allclose(np.asarray(core.inlier_profile(e, mask, sort=False, scale=False)), np.where(mask, e, 0))
    np.testing.assert_allclose(
        np.asarray(core.inlier_profile(e, mask, sort=True, scale=False)), np.sort(np.where(mask, e, 0))[::-1]
    )
    np.testing.assert_array_equal(np.asarray(core.inlier_profile(e, np.zeros(6, bool))), 0.0)


def _np_match(fa, fb, ma, mb, mutual):
    d = ((fa[:, None].astype(np.float64) - fb[None]) ** 2).sum(-1)
    d[:, ~mb] = np.inf
    idx = np.argmin(d, 1)
    valid = ma & mb.any()
    if mutual:
        d2 = d.copy()
        d2[~ma] = np.inf
        back = np.argmin(d2, 0)
        valid &= back[idx] == np.arange(len(fa))
    return np.where(valid, idx, 0), valid


@pytest.mark.parametrize("mutual", [False, True])
@pytest.mark.parametrize("block_size", [None, 16])
def test_match_features_brute_force(mutual, block_size):
    rng = np.random.default_rng(6)
    fa = rng.normal(size=(50, 8)).astype(np.float32)
    fb = rng.normal(size=(40, 8)).astype(np.float32)
    fb[:10] = fa[:10] + 0.01 * rng.normal(size=(10, 8))  # some clear mutual matches
    ma = rng.uniform(size=50) > 0.2
    mb = rng.uniform(size=40) > 0.2
    idx, valid, d2 = core.match_features(fa, fb, ma, mb, mutual=mutual, block_size=block_size)
    want_idx, want_valid = _np_match(fa, fb, ma, mb, mutual)
    np.testing.assert_array_equal(np.asarray(valid), want_valid)
    np.testing.assert_array_equal(np.asarray(idx), want_idx)
    assert np.all(mb[np.asarray(idx)[want_valid]])  # masked b never matched
    dd = ((fa - fb[want_idx]) ** 2).sum(-1)
    np.testing.assert_allclose(np.asarray(d2)[want_valid], dd[want_valid], rtol=1e-3, atol=1e-4)
    if mutual:
        assert want_valid.sum() < (ma & True).sum()  # the mutual check removed something


def test_match_features_no_valid_b():
    fa = np.ones((5, 4), np.float32)
    idx, valid, _ = core.match_features(fa, fa, None, np.zeros(5, bool))
    assert not np.asarray(valid).any() and np.all(np.asarray(idx) == 0)


def test_select_correspondences():
    valid = np.array([0, 1, 1, 0, 1, 1, 1], bool)
    idx = np.arange(7, dtype=np.int32)[::-1].copy()
    ra, rb, cm = core.select_correspondences(idx, valid, 3)
    np.testing.assert_array_equal(np.asarray(ra), [1, 2, 4])
    np.testing.assert_array_equal(np.asarray(rb), idx[[1, 2, 4]])
    assert np.asarray(cm).all()
    ra, rb, cm = core.select_correspondences(idx, valid, 9)
    np.testing.assert_array_equal(np.asarray(cm), np.arange(9) < 5)
    np.testing.assert_array_equal(np.asarray(ra)[:5], [1, 2, 4, 5, 6])
    assert np.all(np.asarray(ra)[5:] == 0)
    d2 = np.array([0, 5, 1, 0, 3, 2, 9], np.float32)
    ra, _, _ = core.select_correspondences(idx, valid, 3, dist2=d2, method="best")
    np.testing.assert_array_equal(np.asarray(ra), [2, 5, 4])
    with pytest.raises(ValueError, match="dist2"):
        core.select_correspondences(idx, valid, 3, method="best")
    with pytest.raises(ValueError, match="method"):
        core.select_correspondences(idx, valid, 3, method="random")


def test_sgv_score_matches_numpy():
    rng = np.random.default_rng(7)
    xa, xb = _pair(rng, 64)
    mask = rng.uniform(size=64) > 0.1
    m = _np_consistency(xa, xb, 0.4, mask)
    v = mask.astype(np.float64)
    for _ in range(5):
        w = m @ v
        v = w / (np.linalg.norm(w) + 1e-6)
    want = v @ m @ v / mask.sum()
    got = float(core.sgv_score(xa, xb, mask, 0.4, 5))
    np.testing.assert_allclose(got, want, rtol=1e-4)
    assert float(core.sgv_score(xa, xb, np.zeros(64, bool), 0.4, 5)) == 0.0
    # Control: random correspondences score far lower than a half-inlier set.
    xr = rng.uniform(-20, 20, size=(64, 3)).astype(np.float32)
    assert float(core.sgv_score(xa, xr, mask, 0.4, 5)) < 0.5 * got
