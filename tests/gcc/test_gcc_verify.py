"""The public verification API (`gcc.verify`, `gcc.verify_batch`) against a float64 numpy oracle of
the paper's formulas, under jit / vmap / grad, with padding, bad inputs and real KITTI scans."""

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax import gcc, registration
from geoadapt_jax.gcc import classifier, core
from geoadapt_jax.gcc import verification as verify_lib

CFG = gcc.GCCConfig(num_corr=24, d_thr=1.0, num_iters=7)


def _scene(rng, k=5, n=40, m=36, c=5, pad=True):
    """One query and k candidates: even candidates a noisy rigid motion of the query (the same
    features plus noise), odd ones unrelated; ~15% padding, one fully padded candidate."""
    qx = rng.uniform(-15, 15, size=(n, 3))
    qf = rng.normal(size=(n, c))
    cx = rng.uniform(-15, 15, size=(k, m, 3))
    cf = rng.normal(size=(k, m, c))
    for j in range(0, k, 2):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        keep = min(n, m)
        cx[j, :keep] = qx[:keep] @ q.T + rng.normal(size=3) * 4 + rng.normal(size=(keep, 3)) * 0.05
        cf[j, :keep] = qf[:keep] + 0.1 * rng.normal(size=(keep, c))
    qm = rng.uniform(size=n) > (0.15 if pad else -1)
    cm = rng.uniform(size=(k, m)) > (0.15 if pad else -1)
    if pad:
        cm[-1] = False
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return f32(qx), f32(qf), qm, f32(cx), f32(cf), cm


def _oracle(qx, qf, qm, cx, cf, cm, cfg):
    """float64 brute force per candidate: (score, profile [num_corr], rows_a, rows_b, v [num_corr])."""
    qx, qf, cx, cf = (np.asarray(a, np.float64) for a in (qx, qf, cx, cf))
    out = []
    for j in range(cx.shape[0]):
        real_b = np.flatnonzero(cm[j])
        rows_a = np.flatnonzero(qm)[: cfg.num_corr] if real_b.size else np.zeros(0, int)
        d2 = ((qf[rows_a, None, :] - cf[j][None, real_b, :]) ** 2).sum(-1)
        rows_b = real_b[np.argmin(d2, axis=1)] if rows_a.size else np.zeros(0, int)
        xa, xb = qx[rows_a], cx[j][rows_b]
        la = np.linalg.norm(xa[:, None] - xa[None], axis=-1)
        lb = np.linalg.norm(xb[:, None] - xb[None], axis=-1)
        mm = np.maximum(0.0, 1.0 - (la - lb) ** 2 / cfg.d_thr**2)
        v = np.ones(len(rows_a))
        if cfg.num_iters == 0:  # no step: the start vector, normalised like a step would
            v = v / (np.linalg.norm(v) + 1e-6)
        for _ in range(cfg.num_iters):
            w = mm @ v
            v = w / (np.linalg.norm(w) + 1e-6)
        kk = len(rows_a)
        score = float(v @ mm @ v / max(kk, 1))
        prof = np.zeros(cfg.num_corr)
        if kk:
            prof[:kk] = np.sort(np.maximum(v / v.max(), 1e-6))[::-1]
        pad = lambda a: np.concatenate([a, np.zeros(cfg.num_corr - kk, a.dtype)])  # noqa: E731
        out.append((score, prof, pad(rows_a), pad(rows_b), pad(v)))
    return out


def _np_mlp(params, x):
    h = np.asarray(x, np.float64)
    n = len(params)
    for k in range(n):
        h = h @ np.asarray(params[f"dense_{k}"]["kernel"], np.float64) + np.asarray(params[f"dense_{k}"]["bias"])
        if k < n - 1:
            h = np.maximum(h, 0.0)
    return 1.0 / (1.0 + np.exp(-h[..., 0]))


@pytest.mark.parametrize("cfg, n, m", [
    (CFG, 40, 36),  # num_corr < N
    (dataclasses.replace(CFG, num_corr=48), 40, 36),  # more slots than points: empty slots
    (dataclasses.replace(CFG, num_iters=0), 30, 30),
])
def test_scores_betas_inliers_equal_numpy_oracle(cfg, n, m):
    rng = np.random.default_rng(n + m + cfg.num_corr)
    qx, qf, qm, cx, cf, cm = _scene(rng, n=n, m=m)
    params = gcc.init_gcc(jax.random.key(0), cfg)
    res = gcc.verify(qx, qf, qm, cx, cf, cm, params, config=cfg, with_inliers=True)
    want = _oracle(qx, qf, qm, cx, cf, cm, cfg)
    np.testing.assert_allclose(np.asarray(res.scores), [w[0] for w in want], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(res.betas), _np_mlp(params, np.stack([w[1] for w in want])),
                               rtol=1e-4, atol=1e-5)
    inl = res.inliers
    np.testing.assert_array_equal(np.asarray(inl.rows_query), np.stack([w[2] for w in want]))
    np.testing.assert_array_equal(np.asarray(inl.rows_candidate), np.stack([w[3] for w in want]))
    np.testing.assert_allclose(np.asarray(inl.weights), np.stack([w[4] for w in want]), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(inl.mask).sum(1), [np.count_nonzero(w[4] > 0) for w in want])
    s = np.asarray(res.scores)
    assert s[-1] == 0.0 and inl.mask[-1].sum() == 0  # the fully padded candidate
    if cfg.num_iters:
        assert s[0] > 3 * s[1] and s[2] > 3 * s[3]  # the copies of the query stand out


def test_without_params_scores_only_and_same_scores():
    qx, qf, qm, cx, cf, cm = _scene(np.random.default_rng(1))
    a = gcc.verify(qx, qf, qm, cx, cf, cm, config=CFG)
    assert a.betas is None and a.inliers is None
    b = gcc.verify(qx, qf, qm, cx, cf, cm, gcc.init_gcc(jax.random.key(1), CFG), config=CFG)
    np.testing.assert_array_equal(np.asarray(a.scores), np.asarray(b.scores))
    # Control: other parameters give other betas.
    c = gcc.verify(qx, qf, qm, cx, cf, cm, gcc.init_gcc(jax.random.key(2), CFG), config=CFG)
    assert np.abs(np.asarray(b.betas) - np.asarray(c.betas)).max() > 1e-3


def _primitives(qx, qf, qm, cx, cf, cm, cfg, block_size=None):
    """The composition of the one-pair primitives, vmapped over candidates (the research path)."""
    def one(xb, fb, mb):
        idx, valid, d2 = core.match_features(qf, fb, qm, mb, mutual=cfg.mutual)
        ra, rb, cmask = core.select_correspondences(idx, valid, cfg.num_corr, dist2=d2, method=cfg.selection)
        return core.sgv_score(jnp.asarray(qx)[ra], xb[rb], cmask, cfg.d_thr, cfg.num_iters, block_size=block_size)

    return jax.jit(jax.vmap(one))(jnp.asarray(cx), jnp.asarray(cf), jnp.asarray(cm))


@pytest.mark.parametrize("cfg, tuning", [
    (CFG, None),
    (dataclasses.replace(CFG, selection="best"), None),
    (dataclasses.replace(CFG, mutual=True), None),
    (CFG, gcc.GCCTuning(block_size=8)),
], ids=["first", "best", "mutual", "blockwise"])
def test_every_route_equals_the_primitives_composition(cfg, tuning):
    qx, qf, qm, cx, cf, cm = _scene(np.random.default_rng(2))
    params = gcc.init_gcc(jax.random.key(3), cfg)
    res = gcc.verify(qx, qf, qm, cx, cf, cm, params, config=cfg, tuning=tuning, with_inliers=True)
    bs = None if tuning is None else tuning.block_size
    np.testing.assert_allclose(np.asarray(res.scores), np.asarray(_primitives(qx, qf, qm, cx, cf, cm, cfg, bs)),
                               rtol=1e-4, atol=1e-6)
    want = jax.vmap(lambda xb, fb, mb: classifier.pair_likelihood(params, qx, qf, qm, xb, fb, mb, cfg, tuning))(
        cx, cf, cm)
    np.testing.assert_allclose(np.asarray(res.betas), np.asarray(want), rtol=1e-4, atol=1e-6)
    # The inlier rows are real correspondences: each kept query row is a real point matched to a real point.
    inl = res.inliers
    assert np.all(qm[np.asarray(inl.rows_query)[np.asarray(inl.mask)]])
    rb, msk = np.asarray(inl.rows_candidate), np.asarray(inl.mask)
    assert all(np.all(cm[j][rb[j][msk[j]]]) for j in range(cm.shape[0]))


def test_batch_equals_vmap_and_per_query_calls():
    rng = np.random.default_rng(4)
    scenes = [_scene(rng) for _ in range(3)]
    stack = [np.stack([s[i] for s in scenes]) for i in range(6)]
    params = gcc.init_gcc(jax.random.key(4), CFG)
    batch = gcc.verify_batch(*stack, params, config=CFG, with_inliers=True)
    vm = jax.vmap(lambda *a: gcc.verify(*a, params, config=CFG, with_inliers=True))(*stack)
    for a, b in zip(jax.tree_util.tree_leaves(batch), jax.tree_util.tree_leaves(vm)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    for i, s in enumerate(scenes):
        one = gcc.verify(*s, params, config=CFG)
        np.testing.assert_allclose(np.asarray(batch.scores[i]), np.asarray(one.scores), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(np.asarray(batch.betas[i]), np.asarray(one.betas), rtol=1e-6, atol=1e-7)


def test_inside_a_user_jit_with_retrieval_and_no_recompile():
    rng = np.random.default_rng(5)
    qx, qf, qm, cx, cf, cm = _scene(rng, k=8, pad=False)
    glob = rng.normal(size=(8, 4)).astype(np.float32)
    calls = []

    @jax.jit
    def rerank(qx, qf, qm, dx, df, dm, qg, dg):
        calls.append(1)  # counts traces
        _, cand = jax.lax.top_k(-jnp.sum((dg - qg) ** 2, -1), 3)
        res = gcc.verify(qx, qf, qm, dx[cand], df[cand], dm[cand], config=CFG)
        return cand, res.scores

    cand, scores = rerank(qx, qf, qm, cx, cf, cm, glob[2] + 0.01, glob)
    direct = gcc.verify(qx, qf, qm, cx[np.asarray(cand)], cf[np.asarray(cand)], cm[np.asarray(cand)], config=CFG)
    assert int(cand[0]) == 2
    np.testing.assert_allclose(np.asarray(scores), np.asarray(direct.scores), rtol=1e-6)
    rerank(qx + 1.0, qf, qm, cx, cf, cm, glob[0], glob)  # new values, same shapes
    assert len(calls) == 1
    gcc.verify(qx + 1.0, qf, qm, cx, cf, cm, config=CFG)
    size = verify_lib._run_jit._cache_size()
    gcc.verify(qx + 2.0, qf, qm, cx, cf, cm, config=CFG)
    gcc.verify(qx + 3.0, qf, qm, cx, cf, cm, config=dataclasses.replace(CFG))  # an equal config
    assert verify_lib._run_jit._cache_size() == size


def test_rigid_motion_and_candidate_order_invariance_with_control():
    rng = np.random.default_rng(6)
    qx, qf, qm, cx, cf, cm = _scene(rng)
    base = np.asarray(gcc.verify(qx, qf, qm, cx, cf, cm, config=CFG).scores)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    moved = (cx @ q.T + np.array([30.0, -7.0, 2.0])).astype(np.float32)
    np.testing.assert_allclose(np.asarray(gcc.verify(qx, qf, qm, moved, cf, cm, config=CFG).scores), base,
                               rtol=2e-3, atol=1e-4)
    perm = rng.permutation(cx.shape[0])
    np.testing.assert_allclose(np.asarray(gcc.verify(qx, qf, qm, cx[perm], cf[perm], cm[perm], config=CFG).scores),
                               base[perm], rtol=1e-6)
    # Control: a non-rigid change (stretching the candidates by 30%) lowers the copies' scores.
    stretched = (cx * 1.3).astype(np.float32)
    s = np.asarray(gcc.verify(qx, qf, qm, stretched, cf, cm, config=CFG).scores)
    assert s[0] < 0.7 * base[0] and s[2] < 0.7 * base[2]


def test_padded_values_have_no_effect_and_valid_masks_candidates():
    qx, qf, qm, cx, cf, cm = _scene(np.random.default_rng(7))
    cfg = dataclasses.replace(CFG, context="anchor")
    params = gcc.init_gcc(jax.random.key(7), cfg)
    a = gcc.verify(qx, qf, qm, cx, cf, cm, params, config=cfg)
    with jax.debug_nans(False), jax.debug_infs(False):  # the NaN/inf in padding are the point here
        px, pf, pcx, pcf = qx.copy(), qf.copy(), cx.copy(), cf.copy()
        px[~qm], pf[~qm], pcx[~cm], pcf[~cm] = np.nan, np.inf, -np.inf, np.nan
        b = gcc.verify(px, pf, qm, pcx, pcf, cm, params, config=cfg)
    np.testing.assert_array_equal(np.asarray(a.scores), np.asarray(b.scores))
    np.testing.assert_array_equal(np.asarray(a.betas), np.asarray(b.betas))
    # valid: candidate 3 is padding; it gets 0 and leaves the others' anchor context.
    valid = np.array([True, True, True, False, True])
    v = gcc.verify(qx, qf, qm, cx, cf, cm, params, valid, config=cfg, with_inliers=True)
    keep = np.flatnonzero(valid)
    sub = gcc.verify(qx, qf, qm, cx[keep], cf[keep], cm[keep], params, config=cfg)
    assert v.scores[3] == 0 and v.betas[3] == 0 and not np.asarray(v.inliers.mask[3]).any()
    assert not np.asarray(v.inliers.rows_query[3]).any() and not np.asarray(v.inliers.weights[3]).any()
    np.testing.assert_allclose(np.asarray(v.betas)[keep], np.asarray(sub.betas), rtol=1e-5, atol=1e-6)
    # Control: without valid the padding candidate does move the others' context.
    assert np.abs(np.asarray(a.betas)[keep] - np.asarray(sub.betas)).max() > 1e-6


def test_gradients_match_the_one_pair_reference():
    qx, qf, qm, cx, cf, cm = _scene(np.random.default_rng(8), pad=False)
    params = gcc.init_gcc(jax.random.key(8), CFG)

    def loss_fast(cxyz, p):
        r = gcc.verify(qx, qf, qm, cxyz, cf, cm, p, config=CFG)
        return jnp.sum(r.scores ** 2) + jnp.sum(r.betas)

    def loss_ref(cxyz, p):
        def one(xb, fb, mb):
            prof, _, score = classifier.pair_profile_and_score(qx, qf, qm, xb, fb, mb, CFG)
            return score, jax.nn.sigmoid(classifier.gcc_logit(p, prof, CFG))
        s, b = jax.vmap(one)(cxyz, cf, cm)
        return jnp.sum(s ** 2) + jnp.sum(b)

    g_fast = jax.jit(jax.grad(loss_fast, argnums=(0, 1)))(jnp.asarray(cx), params)
    g_ref = jax.jit(jax.grad(loss_ref, argnums=(0, 1)))(jnp.asarray(cx), params)
    gx, gr = np.asarray(g_fast[0]), np.asarray(g_ref[0])
    assert np.all(np.isfinite(gx)) and np.abs(gr).max() > 1e-4
    np.testing.assert_allclose(gx, gr, rtol=1e-3, atol=1e-5 * np.abs(gr).max())
    for a, b in zip(jax.tree_util.tree_leaves(g_fast[1]), jax.tree_util.tree_leaves(g_ref[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    # Oracle check of the coordinate gradient: a central difference of the score of candidate 0.
    f = lambda x: float(gcc.verify(qx, qf, qm, x, cf, cm, config=CFG).scores[0])  # noqa: E731
    g0 = np.asarray(jax.grad(lambda x: gcc.verify(qx, qf, qm, x, cf, cm, config=CFG).scores[0])(jnp.asarray(cx)))
    i = np.unravel_index(np.argmax(np.abs(g0)), g0.shape)
    h = np.zeros_like(cx)
    h[i] = 1e-2
    fd = (f(cx + h) - f(cx - h)) / 2e-2
    assert abs(fd - g0[i]) < 0.05 * abs(g0[i]) + 1e-4


@pytest.mark.parametrize("change, match", [
    (lambda a: {**a, "cand_feat": a["cand_feat"][..., :3]}, r"cand_feat must be \[K, M, C\] = \(5, 36, 5\).*got shape \(5, 36, 3\)"),
    (lambda a: {**a, "query_xyz": a["query_xyz"][:, :2]}, r"query_xyz must be \[N, 3\].*got shape \(40, 2\)"),
    (lambda a: {**a, "query_mask": a["query_mask"][:-1]}, r"query_mask must be \[N\] = \(40,\).*got shape \(39,\)"),
    (lambda a: {**a, "cand_xyz": a["cand_xyz"][0]}, r"cand_xyz must be \[K, M, 3\].*got shape \(36, 3\)"),
    (lambda a: {**a, "cand_mask": a["cand_mask"][:, :-1]}, r"cand_mask must be \[K, M\] = \(5, 36\).*got shape \(5, 35\)"),
    (lambda a: {**a, "valid": np.ones(4, bool)}, r"valid must be \[K\] = \(5,\).*got shape \(4,\)"),
    (lambda a: {**a, "params": gcc.init_gcc(jax.random.key(0), dataclasses.replace(CFG, num_corr=8))},
     r"params take profiles of width 8 but config gives 24"),
    (lambda a: {**a, "config": {"num_corr": 24}}, r"config must be a gcc.GCCConfig, got dict"),
])
def test_bad_inputs_name_what_was_expected_and_seen(change, match):
    qx, qf, qm, cx, cf, cm = _scene(np.random.default_rng(9))
    args = dict(query_xyz=qx, query_feat=qf, query_mask=qm, cand_xyz=cx, cand_feat=cf, cand_mask=cm,
                params=None, valid=None, config=CFG)
    with pytest.raises((ValueError, TypeError), match=match):
        gcc.verify(**change(args))


def test_batch_shape_errors_name_the_query_axis():
    qx, qf, qm, cx, cf, cm = _scene(np.random.default_rng(10))
    with pytest.raises(ValueError, match=r"gcc.verify_batch: cand_xyz must be \(2, 'K', 'M', 3\).*got shape \(5, 36, 3\)"):
        gcc.verify_batch(np.stack([qx, qx]), np.stack([qf, qf]), None, cx, cf, cm, config=CFG)


@pytest.mark.real_data
def test_real_kitti_revisit_ranks_first_and_inliers_register_it(real_data):
    """FPFH features on KITTI 00 (tests/_doc_fixture.py): frame 94's revisit 95 (0.5 m) scores
    highest of six candidates, and a weighted Kabsch on its inliers recovers the relative pose."""
    pytest.importorskip("open3d")
    import _doc_fixture
    from geoadapt_jax import io

    ns = _doc_fixture.build(real_data)
    cfg = gcc.GCCConfig(num_corr=512, d_thr=1.2, num_iters=10)  # 0.5 m voxels
    res = gcc.verify(ns["query_xyz"], ns["query_feat"], ns["query_mask"], ns["db_xyz"], ns["db_feat"],
                     ns["db_mask"], config=cfg, with_inliers=True)
    s = np.asarray(res.scores)
    assert np.argmax(s) == 0 and s[0] > 3 * np.sort(s)[-2], s  # 95 is db row 0 (measured 0.146 vs <= 0.037)
    inl = jax.tree_util.tree_map(lambda x: x[0], res.inliers)
    t, _, n_in = registration.fit_transform(ns["query_xyz"][np.asarray(inl.rows_query)],
                                            ns["db_xyz"][0][np.asarray(inl.rows_candidate)], inl.mask, inl.weights)
    seq = pathlib.Path(real_data) / "kitti" / "sequences" / "00"
    poses = io.read_kitti_poses(seq / "poses.txt", seq / "calib.txt")
    t_true = np.linalg.inv(poses[94]) @ poses[95]  # x_94 = T x_95
    assert np.linalg.norm(np.asarray(t)[:3, 3] - t_true[:3, 3]) < 0.2 and int(n_in) > 20  # measured 0.08 m, 72
    assert np.linalg.norm(t_true[:3, 3]) > 0.4  # control: the identity is off by the 0.5 m between scans
