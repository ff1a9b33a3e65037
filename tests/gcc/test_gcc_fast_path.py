"""The fast route of `score_pairs` against the plain composition of the one-pair functions."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax import gcc, testing
from geoadapt_jax.gcc import batched, core


def _batches(rng, p, na, nb, c=8, poison=False):
    xa = rng.uniform(-40, 40, size=(p, na, 3))
    fa = rng.normal(size=(p, na, c))
    xb = rng.uniform(-40, 40, size=(p, nb, 3))
    fb = rng.normal(size=(p, nb, c))
    k = min(na, nb)
    xb[:, :k] = xa[:, :k] + rng.normal(size=(p, k, 3)) * 0.05
    fb[:, :k] = fa[:, :k] + 0.1 * rng.normal(size=(p, k, c))
    xb[::3, k // 2 : k] = rng.uniform(-40, 40, size=xb[::3, k // 2 : k].shape)
    ma = rng.uniform(size=(p, na)) > 0.15
    mb = rng.uniform(size=(p, nb)) > 0.15
    ma[-1] = False  # a fully masked pair
    if poison:  # padded slots may hold anything
        xa[~ma] = np.nan
        fa[~ma] = np.inf
        xb[~mb] = -np.inf
        fb[~mb] = np.nan
    f32 = lambda x: jnp.asarray(np.asarray(x, np.float32))  # noqa: E731  (host cast: no NaN-checked op)
    return ({"xyz": f32(xa), "feat": f32(fa), "mask": jnp.asarray(ma)},
            {"xyz": f32(xb), "feat": f32(fb), "mask": jnp.asarray(mb)})


_fast = jax.jit(gcc.score_pairs, static_argnames=("config", "tuning"))
_ref = jax.jit(testing.score_pairs_reference, static_argnames=("config", "tuning"))

BASE = gcc.GCCConfig(num_corr=48, d_thr=1.2, num_iters=10)


@pytest.mark.parametrize(
    "cfg, tuning, na, nb",
    [
        (BASE, None, 48, 48),
        (BASE, None, 80, 64),  # num_corr < Na: only the kept rows are matched
        (BASE, None, 32, 40),  # num_corr > Na: empty slots
        (BASE, gcc.GCCTuning(chunk_size=3), 48, 48),  # 7 pairs = 3 + 3 + 1 (padded)
        (dataclasses.replace(BASE, selection="best"), None, 64, 48),
        (dataclasses.replace(BASE, mutual=True), None, 48, 56),
        (dataclasses.replace(BASE, sort=False, scale=False, num_iters=3), None, 48, 48),
        (dataclasses.replace(BASE, num_iters=0), None, 48, 48),
    ],
)
def test_fast_matches_reference(cfg, tuning, na, nb):
    ba, bb = _batches(np.random.default_rng(na + nb), 7, na, nb)
    params = gcc.init_gcc(jax.random.key(1), cfg)
    want = np.asarray(_ref(params, ba, bb, config=cfg, tuning=tuning))
    got = np.asarray(_fast(params, ba, bb, config=cfg, tuning=tuning))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    pf, mf = batched.pair_profiles(ba, bb, cfg, tuning)
    pr, mr = testing.pair_profiles_reference(ba, bb, cfg, tuning)
    np.testing.assert_array_equal(np.asarray(mf), np.asarray(mr))
    np.testing.assert_allclose(np.asarray(pf), np.asarray(pr), rtol=1e-5, atol=1e-6)
    if cfg.num_iters > 0:
        assert np.ptp(np.asarray(pr)[:, : cfg.num_corr // 4]) > 1e-3  # profiles really differ


def test_fast_padded_values_have_no_effect():
    rng_seed = 5
    clean = _batches(np.random.default_rng(rng_seed), 6, 56, 48)
    params = gcc.init_gcc(jax.random.key(2), BASE)
    a = np.asarray(_fast(params, *clean, config=BASE))
    with jax.debug_nans(False), jax.debug_infs(False):  # the NaN/inf inputs are the point here
        dirty = _batches(np.random.default_rng(rng_seed), 6, 56, 48, poison=True)
        b = np.asarray(_fast(params, *dirty, config=BASE))
    assert np.all(np.isfinite(b))
    np.testing.assert_array_equal(a, b)
    # Control: flipping one mask entry does change a beta.
    ba, bb = clean
    ma = np.asarray(ba["mask"]).copy()
    ma[0, np.argmax(ma[0])] = False
    c = np.asarray(_fast(params, {**ba, "mask": jnp.asarray(ma)}, bb, config=BASE))
    assert abs(c[0] - a[0]) > 1e-7


def test_fast_gradients_match_reference():
    ba, bb = _batches(np.random.default_rng(7), 4, 40, 40)
    cfg = dataclasses.replace(BASE, num_corr=40)
    params = gcc.init_gcc(jax.random.key(3), cfg)

    def loss(fn, xyz_a, p):
        return jnp.sum(fn(p, {**ba, "xyz": xyz_a}, bb, cfg) ** 2)

    g_fast = jax.jit(jax.grad(lambda x, p: loss(gcc.score_pairs, x, p), argnums=(0, 1)))(ba["xyz"], params)
    g_ref = jax.jit(jax.grad(lambda x, p: loss(testing.score_pairs_reference, x, p), argnums=(0, 1)))(ba["xyz"], params)
    gx_f, gx_r = np.asarray(g_fast[0]), np.asarray(g_ref[0])
    assert np.all(np.isfinite(gx_f)) and np.abs(gx_r).max() > 1e-6
    np.testing.assert_allclose(gx_f, gx_r, rtol=1e-3, atol=1e-6 * np.abs(gx_r).max())
    for lf, lr in zip(jax.tree_util.tree_leaves(g_fast[1]), jax.tree_util.tree_leaves(g_ref[1])):
        np.testing.assert_allclose(np.asarray(lf), np.asarray(lr), rtol=1e-4, atol=1e-6)


def test_int_sort_equals_float_sort_with_its_derivative():
    rng = np.random.default_rng(8)
    e = rng.uniform(size=64).astype(np.float32)
    e[[3, 9, 20]] = 0.5  # ties
    e[40:] = 0.0
    e = jnp.asarray(e)
    ref = lambda x: -jnp.sort(-x)  # noqa: E731
    np.testing.assert_array_equal(np.asarray(testing.sort_desc_nonneg(e)), np.asarray(ref(e)))
    assert np.all(np.diff(np.asarray(testing.sort_desc_nonneg(e))) <= 0)
    w = jnp.asarray(rng.normal(size=64).astype(np.float32))
    g = jax.grad(lambda x: jnp.dot(w, testing.sort_desc_nonneg(x) ** 2))(e)
    g_ref = jax.grad(lambda x: jnp.dot(w, ref(x) ** 2))(e)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-6)


@pytest.mark.parametrize("num_corr", [5, 30, 50])
def test_first_rows_equal_select_correspondences(num_corr):
    valid = jnp.asarray(np.random.default_rng(num_corr).uniform(size=30) > 0.4)
    idx = jnp.arange(30, dtype=jnp.int32)[::-1]
    rows, mask = testing.first_rows(valid, num_corr)
    rows_ref, _, mask_ref = core.select_correspondences(idx, valid, num_corr)
    np.testing.assert_array_equal(np.asarray(rows), np.asarray(rows_ref))
    np.testing.assert_array_equal(np.asarray(mask), np.asarray(mask_ref))


def test_default_chunks_are_cache_sized_and_no_recompile():
    cfg = gcc.GCCConfig(num_corr=256)
    assert testing.auto_chunk_size(50, 256, 256, cfg) == 4  # 4 x 256 KiB of M
    assert testing.auto_chunk_size(50, 1024, 1024, dataclasses.replace(cfg, num_corr=1024)) == 1
    assert testing.auto_chunk_size(50, 256, 256, cfg, gcc.GCCTuning(chunk_size=50)) == 50
    # The matrix-free path keeps the memory-budget chunking.
    blk = gcc.GCCTuning(block_size=64)
    assert testing.auto_chunk_size(50, 256, 256, cfg, blk) == testing.budget_chunk_size(50, 256, 256, cfg, blk) > 4
    ba, bb = _batches(np.random.default_rng(9), 5, 48, 48)
    params = gcc.init_gcc(jax.random.key(0), BASE)
    traces = []

    def counted(p, a, b):
        traces.append(1)
        return gcc.score_pairs(p, a, b, BASE)

    f = jax.jit(counted)
    f(params, ba, bb)
    f(params, *_batches(np.random.default_rng(10), 5, 48, 48))
    assert len(traces) == 1


def test_fast_matching_breaks_ties_like_match_features():
    # Duplicated rows of b (exact ties) and masked rows: the fast route's nearest neighbour
    # must pick the same, lowest, index as match_features' first-index argmin.
    from geoadapt_jax.gcc import batched

    rng = np.random.default_rng(11)
    fa = rng.normal(size=(32, 4)).astype(np.float32)
    fb = rng.normal(size=(20, 4)).astype(np.float32)
    fb[7] = fb[3]
    fb[15] = fb[3]
    fb[12] = fa[5]  # a perfect match ...
    fb[2] = fa[5]   # ... duplicated at a lower index
    mb = np.ones(20, bool)
    mb[2] = False   # masked: never matched, so 12 must win
    want, _, _ = core.match_features(fa, fb, None, mb)
    fbz = np.where(mb[:, None], fb, 0.0).astype(np.float32)
    got = jax.jit(testing.nearest_in_b)(fa, fbz, mb)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert int(got[5]) == 12


@pytest.mark.parametrize("m", [1, 2, 5, 64, 100])
def test_tournament_argmin_equals_numpy_first_index(m):
    # Exact ties, including between the first and last row and in padded sizes (m not a power
    # of two): the tournament must return numpy's first index of the minimum in every column.
    rng = np.random.default_rng(m)
    s = rng.integers(0, 4, size=(m, 37)).astype(np.float32)  # many ties
    s[:, 0] = 7.0  # a whole column tied
    s[-1, 1] = -1.0
    s[0, 2] = s[-1, 2] = -2.0
    got = np.asarray(jax.jit(testing.first_argmin_rows)(jnp.asarray(s)))
    np.testing.assert_array_equal(got, np.argmin(s, axis=0))
    # Control: the last index among ties is a different answer on these inputs.
    if m > 1:
        last = m - 1 - np.argmin(s[::-1], axis=0)
        assert not np.array_equal(got, last)


@pytest.mark.parametrize(
    "cfg, na, nb",
    [
        (BASE, 48, 48),
        (BASE, 80, 64),  # num_corr < Na
        (BASE, 32, 40),  # num_corr > Na: empty slots
        (dataclasses.replace(BASE, sort=False, scale=False, num_iters=3), 48, 48),
        (dataclasses.replace(BASE, selection="best"), 64, 48),  # anchors repeated (rows depend on b)
    ],
)
def test_candidate_sets_share_the_anchor_exactly(cfg, na, nb):
    # Shared-anchor route (one product for all of an anchor's candidates, lengths of a once)
    # against pair_profiles_and_scores of the repeated (anchor, candidate) pairs; padded slots
    # hold NaN/inf, one candidate has no valid point and one anchor has none.
    with jax.debug_nans(False), jax.debug_infs(False):  # the NaN/inf padding is the point here
        rng = np.random.default_rng(na * nb)
        a_n, k_n = 3, 5
        ba, _ = _batches(rng, a_n, na, nb, poison=True)
        _, bb = _batches(rng, a_n * k_n, na, nb, poison=True)
        mb = np.asarray(bb["mask"]).copy()
        mb[1] = False  # anchor 0's second candidate: no valid point
        bb = dict(bb, mask=jnp.asarray(mb))
        cands = {k: v.reshape((a_n, k_n) + v.shape[1:]) for k, v in bb.items()}  # anchor 2 fully masked (_batches)
        prof, score = jax.jit(batched.candidate_set_profiles, static_argnums=2)(ba, cands, cfg)
        rep = {k: jnp.repeat(v, k_n, axis=0) for k, v in ba.items()}
        want_prof, want_cm, want_score = jax.jit(batched.pair_profiles_and_scores, static_argnums=2)(rep, bb, cfg)
        np.testing.assert_allclose(np.asarray(prof).reshape(a_n * k_n, -1), np.asarray(want_prof), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(score).reshape(-1), np.asarray(want_score), rtol=1e-5, atol=1e-7)
        assert np.all(np.isfinite(np.asarray(prof)))
        assert not np.any(np.asarray(prof)[0, 1]) and not np.any(np.asarray(prof)[2])
        # Control: candidates swapped between anchors give other profiles (the anchor matters).
        swapped = {k: v[::-1] for k, v in cands.items()}
        other, _ = batched.candidate_set_profiles(ba, swapped, cfg)
        assert np.abs(np.asarray(other)[0] - np.asarray(prof)[0]).max() > 1e-2


def test_candidate_set_betas_equal_score_pairs_on_the_fast_route():
    rng = np.random.default_rng(21)
    ba, _ = _batches(rng, 2, 48, 48)
    _, bb = _batches(rng, 8, 48, 48)
    cands = {k: v.reshape((2, 4) + v.shape[1:]) for k, v in bb.items()}
    params = gcc.init_gcc(jax.random.key(3), BASE)
    got = np.asarray(jax.jit(gcc.score_candidate_sets, static_argnums=3)(params, ba, cands, BASE))
    rep = {k: jnp.repeat(v, 4, axis=0) for k, v in ba.items()}
    want = np.asarray(_fast(params, rep, bb, config=BASE)).reshape(2, 4)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
