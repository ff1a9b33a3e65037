"""SGV re-ranking: sorting logic with hand-set scores, and real gcc scores on rigid copies."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax.eval import rerank


def test_rerank_sorting_with_fixed_scores():
    # Score of a pair = the candidate's id read from its first coordinate; descending order wins.
    def score_fn(xq, fq, mq, xc, fc, mc):
        return xc[:, 0, 0]
    q = 3
    db_xyz = np.zeros((30, 4, 3), np.float32)
    db_xyz[:, 0, 0] = np.array([(7 * i) % 30 for i in range(30)], np.float32)  # arbitrary scores
    rankings = np.array([[5, 6, 7, 8, 9, 1], [2, 3, -1, -1, -1, -1], [10, 11, 12, 13, 14, 15]])
    zq = np.zeros((q, 4, 3), np.float32)
    res = rerank.sgv_rerank(rankings, zq, np.zeros((q, 4, 2)), np.ones((q, 4), bool), db_xyz,
                            np.zeros((30, 4, 2)), np.ones((30, 4), bool), k=4, score_fn=score_fn, pair_chunk=3)
    for r in range(q):
        top = [c for c in rankings[r, :4] if c >= 0]
        want = sorted(top, key=lambda c: -db_xyz[c, 0, 0])
        assert res.rankings[r, : len(want)].tolist() == want
        assert res.rankings[r, 4:].tolist() == rankings[r, 4:].tolist()  # below k: untouched
    assert res.rankings[1, 2:4].tolist() == [-1, -1] and np.isneginf(res.scores[1, 2:]).all()


def _cloud(rng, n):
    return rng.uniform(-20, 20, (n, 3)).astype(np.float32)


def test_rerank_with_gcc_puts_rigid_copy_first():
    pytest.importorskip("geoadapt_jax.gcc")
    rng = np.random.default_rng(0)
    n, c, b = 96, 8, 6
    q_xyz = _cloud(rng, n)
    q_feat = rng.normal(size=(n, c)).astype(np.float32)
    a = 0.7
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], np.float32)
    perm = rng.permutation(n)
    db_xyz = np.stack([_cloud(rng, n) for _ in range(b)])
    db_feat = rng.normal(size=(b, n, c)).astype(np.float32)
    db_xyz[3] = (q_xyz @ rot.T + np.array([2.0, -1.0, 0.3], np.float32))[perm]  # same place, moved
    db_feat[3] = q_feat[perm] + rng.normal(0, 0.01, (n, c)).astype(np.float32)
    mask = np.ones((b, n), bool)
    rankings = np.array([[0, 1, 2, 3, 4, 5]])
    res = rerank.sgv_rerank(rankings, q_xyz[None], q_feat[None], np.ones((1, n), bool), db_xyz, db_feat, mask,
                            k=5, d_thr=0.4, pair_chunk=4)
    assert res.rankings[0, 0] == 3 and res.rankings[0, 5] == 5
    assert res.scores[0, 0] > 5 * res.scores[0, 1]
    # Oracle for the top score: all correspondences are inliers, so M is all ones, its leading
    # eigenvalue v^T M v is N (v = ones / sqrt(N)) and the score v^T M v / N is 1.
    assert res.scores[0, 0] == pytest.approx(1.0, rel=1e-4)
    # Masking every point of the copy removes its advantage (score 0).
    mask2 = mask.copy()
    mask2[3] = False
    res2 = rerank.sgv_rerank(rankings, q_xyz[None], q_feat[None], np.ones((1, n), bool), db_xyz, db_feat, mask2,
                             k=5, d_thr=0.4, pair_chunk=4)
    assert res2.rankings[0, 0] != 3


def test_pair_scores_jit_matches_eager_and_no_recompile():
    pytest.importorskip("geoadapt_jax.gcc")
    rng = np.random.default_rng(1)
    p, n, c = 2, 16, 4
    args = [_cloud(rng, n)[None].repeat(p, 0), rng.normal(size=(p, n, c)).astype(np.float32),
            np.ones((p, n), bool), np.stack([_cloud(rng, n) for _ in range(p)]),
            rng.normal(size=(p, n, c)).astype(np.float32), np.ones((p, n), bool)]
    args = [jnp.asarray(x) for x in args]
    jitted = rerank.pair_sgv_scores(*args, d_thr=1.0, num_iters=5)
    before = rerank.pair_sgv_scores._cache_size()
    rerank.pair_sgv_scores(*[jnp.array(x, copy=True) for x in args], d_thr=1.0, num_iters=5)
    assert rerank.pair_sgv_scores._cache_size() == before
    with jax.disable_jit():
        eager = rerank.pair_sgv_scores(*args, d_thr=1.0, num_iters=5)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), rtol=1e-5, atol=1e-6)


def test_pair_scores_with_num_corr_equal_the_reference_composition():
    # With num_corr set the scores take the GCC's fast dense route; the oracle is the direct
    # composition match_features -> select_correspondences("first") -> sgv_score per pair.
    from geoadapt_jax.gcc import core

    rng = np.random.default_rng(2)
    p, n, c, k = 5, 40, 6, 24
    xq = np.stack([_cloud(rng, n) for _ in range(p)])
    fq = rng.normal(size=(p, n, c)).astype(np.float32)
    xc = xq + rng.normal(0, 0.05, xq.shape).astype(np.float32)
    xc[1::2] = np.stack([_cloud(rng, n) for _ in range(xc[1::2].shape[0])])
    fc = fq + rng.normal(0, 0.1, fq.shape).astype(np.float32)
    mq = rng.uniform(size=(p, n)) > 0.2
    mc = rng.uniform(size=(p, n)) > 0.2
    got = np.asarray(rerank.pair_sgv_scores(xq, fq, mq, xc, fc, mc, d_thr=1.0, num_iters=5, num_corr=k))
    want = []
    for i in range(p):
        idx, valid, _ = core.match_features(fq[i], fc[i], mq[i], mc[i], normalize="channels")
        ra, rb, cm = core.select_correspondences(idx, valid, k)
        want.append(float(core.sgv_score(xq[i][np.asarray(ra)], xc[i][np.asarray(rb)], cm, 1.0, 5)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert min(got[0::2]) > 3 * max(got[1::2])  # the noisy copies beat the random clouds
