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


def test_memo_scores_a_shared_pair_once_and_changes_no_result():
    # Two rankings of the same clouds (as source only and GeoAdapt are re-ranked on the same
    # local features): with a shared memo the second scores only the pairs the first did not,
    # and both results equal those without the memo bit for bit (real SGV scores, chunks of 4,
    # so a memoised pair is scored in other company than it would be without the memo).
    rng = np.random.default_rng(1)
    q, b, n, c = 5, 12, 48, 6
    qx, dx = np.stack([_cloud(rng, n) for _ in range(q)]), np.stack([_cloud(rng, n) for _ in range(b)])
    dx[4] = qx[0] + np.float32(0.05)
    qf, df = rng.normal(size=(q, n, c)).astype(np.float32), rng.normal(size=(b, n, c)).astype(np.float32)
    df[4] = qf[0]
    qm, dm = np.ones((q, n), bool), np.ones((b, n), bool)
    first = np.stack([rng.permutation(b)[:6] for _ in range(q)])
    first[0] = [0, 1, 2, 3, 5, 4]  # the copy of query 0, last by descriptor
    second = np.concatenate([first[:, 3:], np.stack([rng.permutation(b)[:3] for _ in range(q)])], axis=1)
    scored = []

    def counting(*args):
        scored.append(int(args[0].shape[0]))
        return rerank.pair_sgv_scores(*args, d_thr=0.4, num_iters=5)

    kw = dict(k=6, pair_chunk=4, d_thr=0.4)
    plain = [rerank.sgv_rerank(r, qx, qf, qm, dx, df, dm, **kw) for r in (first, second)]
    memo, ids = {}, dict(query_ids=np.arange(q) + 100, db_ids=np.arange(b))
    with_memo = [rerank.sgv_rerank(r, qx, qf, qm, dx, df, dm, score_fn=counting, memo=memo, **ids, **kw)
                 for r in (first, second)]
    for a, m in zip(plain, with_memo):
        np.testing.assert_array_equal(a.rankings, m.rankings)
        np.testing.assert_array_equal(a.scores, m.scores)
    fresh = sum(len(set(second[i].tolist()) - set(first[i].tolist())) for i in range(q))
    assert len(memo) == q * 6 + fresh
    assert sum(scored) == 4 * (-(-q * 6 // 4)) + 4 * (-(-fresh // 4))  # whole chunks, the last padded
    assert plain[0].rankings[0, 0] == 4
    # Control: the memo is read, so a wrong score in it changes the ranking.
    wrong = {key: (-1.0 if key == (100, 4) else s) for key, s in memo.items()}
    bad = rerank.sgv_rerank(first, qx, qf, qm, dx, df, dm, memo=wrong, **ids, **kw)
    assert bad.rankings[0, 0] != 4
    with pytest.raises(ValueError, match="query_ids and db_ids"):
        rerank.sgv_rerank(first, qx, qf, qm, dx, df, dm, memo={}, **kw)
    with pytest.raises(ValueError, match=r"query_ids must be \[5\]"):
        rerank.sgv_rerank(first, qx, qf, qm, dx, df, dm, memo={}, query_ids=np.arange(4), db_ids=np.arange(b), **kw)
