"""Anchor-context GCC (GCCConfig.context="anchor"): features, scores, candidate sets, callers."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax import gcc
from geoadapt_jax.gcc import batched, classifier, core
from geoadapt_jax import pseudo_labels as pl

CFG = gcc.GCCConfig(num_corr=40, d_thr=1.0, num_iters=10)
CTX = dataclasses.replace(CFG, context="anchor")


def _clouds(rng, s, n=48, c=8):
    """s clouds: the first half are noisy copies of one scene (good matches), the rest random."""
    base = rng.uniform(-20, 20, size=(n, 3))
    feat = rng.normal(size=(n, c))
    xyz = np.empty((s, n, 3))
    f = np.empty((s, n, c))
    for i in range(s):
        if i % 2 == 0:
            xyz[i] = base + rng.normal(size=(n, 3)) * 0.05
            f[i] = feat + 0.1 * rng.normal(size=(n, c))
        else:
            xyz[i] = rng.uniform(-20, 20, size=(n, 3))
            f[i] = rng.normal(size=(n, c))
    mask = rng.uniform(size=(s, n)) > 0.1
    return xyz.astype(np.float32), f.astype(np.float32), mask


def _np_context(prof, score, valid):
    """float64 numpy oracle of context_features."""
    prof = np.asarray(prof, np.float64)
    ls = np.log(np.asarray(score, np.float64) + 1e-4)
    n = prof.shape[2]
    out = np.empty(prof.shape[:2] + (2 * n + 2,))
    for a in range(prof.shape[0]):
        v = valid[a]
        med_p = np.median(prof[a][v], axis=0)
        med_s = np.median(ls[a][v])
        out[a, :, :n] = prof[a]
        out[a, :, n:2 * n] = prof[a] - med_p
        out[a, :, 2 * n] = ls[a]
        out[a, :, 2 * n + 1] = ls[a] - med_s
    return out


def test_context_features_match_numpy_median_with_padding():
    rng = np.random.default_rng(0)
    prof = rng.uniform(size=(3, 7, 5)).astype(np.float32)
    score = rng.uniform(0.01, 0.5, size=(3, 7)).astype(np.float32)
    valid = np.ones((3, 7), bool)
    valid[1, 5:] = False  # even count of valid candidates: mean of the middle two
    valid[2, 2:] = False
    got = np.asarray(classifier.context_features(prof, score, valid))
    np.testing.assert_allclose(got, _np_context(prof, score, valid), rtol=1e-5, atol=1e-5)
    # Padding slots hold garbage: the valid rows' features do not move.
    prof2, score2 = prof.copy(), score.copy()
    prof2[~valid] = 1e3
    score2[~valid] = 0.9
    got2 = np.asarray(classifier.context_features(prof2, score2, valid))
    np.testing.assert_allclose(got2[valid], got[valid], rtol=1e-6, atol=1e-6)
    # Control: without the mask, the garbage does move them.
    got3 = np.asarray(classifier.context_features(prof2, score2))
    assert np.abs(got3[valid] - got[valid]).max() > 1e-2
    with pytest.raises(ValueError, match=r"\[A, K, N\]"):
        classifier.context_features(prof[0], score[0])


def test_context_features_cancel_a_shift_shared_by_the_anchor():
    # A domain shift that lowers every candidate of an anchor alike (scores times c, profiles
    # minus an offset) leaves the relative halves of the input unchanged, while the absolute
    # halves (the paper's input) move: the control.
    rng = np.random.default_rng(1)
    n = CFG.num_corr
    prof = rng.uniform(size=(2, 6, n)).astype(np.float32)
    score = rng.uniform(0.05, 0.5, size=(2, 6)).astype(np.float32)
    before = np.asarray(classifier.context_features(prof, score))
    after = np.asarray(classifier.context_features(prof - 0.1, score * 0.5))
    rel = np.r_[n:2 * n, 2 * n + 1]
    absolute = np.r_[0:n, 2 * n]
    np.testing.assert_allclose(after[..., rel], before[..., rel], atol=5e-3)
    assert np.abs(after[..., absolute] - before[..., absolute]).min() > 5e-2


def test_profiles_and_scores_equal_one_pair_functions():
    rng = np.random.default_rng(2)
    xyz, feat, mask = _clouds(rng, 6)
    a = {"xyz": jnp.asarray(xyz[[0, 0, 2, 4, 1, 3]]), "feat": jnp.asarray(feat[[0, 0, 2, 4, 1, 3]]),
         "mask": jnp.asarray(mask[[0, 0, 2, 4, 1, 3]])}
    b = {"xyz": jnp.asarray(xyz[[2, 1, 4, 0, 3, 5]]), "feat": jnp.asarray(feat[[2, 1, 4, 0, 3, 5]]),
         "mask": jnp.asarray(mask[[2, 1, 4, 0, 3, 5]])}
    prof, cm, score = jax.jit(batched.pair_profiles_and_scores, static_argnums=2)(a, b, CFG)
    want_prof, _ = batched.pair_profiles(a, b, CFG)
    np.testing.assert_allclose(np.asarray(prof), np.asarray(want_prof), rtol=1e-4, atol=1e-5)
    for i in range(6):
        idx, valid, d2 = core.match_features(a["feat"][i], b["feat"][i], a["mask"][i], b["mask"][i])
        ra, rb, m = core.select_correspondences(idx, valid, CFG.num_corr)
        want = core.sgv_score(a["xyz"][i][ra], b["xyz"][i][rb], m, CFG.d_thr, CFG.num_iters)
        np.testing.assert_allclose(float(score[i]), float(want), rtol=1e-5)
        _, _, ref = classifier.pair_profile_and_score(a["xyz"][i], a["feat"][i], a["mask"][i], b["xyz"][i], b["feat"][i],
                                               b["mask"][i], CFG)
        np.testing.assert_allclose(float(ref), float(want), rtol=1e-5)
    s = np.asarray(score)
    assert s[[0, 2, 3]].min() > 3 * s[[1, 4, 5]].max()  # matching scenes score far higher


def test_score_candidate_sets_equals_score_pairs_without_context():
    rng = np.random.default_rng(3)
    xyz, feat, mask = _clouds(rng, 8)
    params = gcc.init_gcc(jax.random.key(1), CFG)
    anchors = np.array([0, 1, 2])
    cand = np.array([[2, 3, 4], [0, 5, 6], [4, 7, 1]])
    an = {"xyz": xyz[anchors], "feat": feat[anchors], "mask": mask[anchors]}
    cs = {"xyz": xyz[cand], "feat": feat[cand], "mask": mask[cand]}
    got = np.asarray(gcc.score_candidate_sets(params, an, cs, CFG))
    flat_a = {k: np.repeat(v, 3, axis=0) for k, v in an.items()}
    flat_b = {k: v.reshape((9,) + v.shape[2:]) for k, v in cs.items()}
    want = np.asarray(gcc.score_pairs(params, flat_a, flat_b, CFG)).reshape(3, 3)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"\[A=3, K, N\]"):
        gcc.score_candidate_sets(params, an, flat_b, CFG)


def test_a_pair_alone_has_no_context():
    rng = np.random.default_rng(4)
    xyz, feat, mask = _clouds(rng, 2)
    params = gcc.init_gcc(jax.random.key(0), CTX)
    assert params["dense_0"]["kernel"].shape[0] == 2 * CTX.num_corr + 2 == classifier.input_width(CTX)
    batch = {"xyz": xyz, "feat": feat, "mask": mask}
    with pytest.raises(ValueError, match="score_candidate_sets"):
        gcc.score_pairs(params, batch, batch, CTX)
    with pytest.raises(ValueError, match="score_candidate_sets"):
        gcc.pair_likelihood(params, xyz[0], feat[0], mask[0], xyz[1], feat[1], mask[1], CTX)
    with pytest.raises(ValueError, match="context"):
        gcc.GCCConfig(context="query")


def test_score_candidates_with_context_scores_whole_anchors():
    # 5 anchors x 3 candidates with chunk 7: two anchors a call, the last call padded; every
    # anchor's betas equal a direct score_candidate_sets call on its own candidate set.
    rng = np.random.default_rng(5)
    xyz, feat, mask = _clouds(rng, 9)
    params = gcc.init_gcc(jax.random.key(2), CTX)
    idx = np.array([[2, 4, 1], [3, 5, 0], [0, 6, 8], [1, 2, 7], [6, 0, 3]])
    got = pl.score_candidates(params, CTX, xyz, feat, mask, idx, chunk=7,
                              progress=False, anchors=np.arange(5))
    for a in range(5):
        want = gcc.score_candidate_sets(params, {"xyz": xyz[a:a + 1], "feat": feat[a:a + 1], "mask": mask[a:a + 1]},
                                        {"xyz": xyz[idx[a]][None], "feat": feat[idx[a]][None],
                                         "mask": mask[idx[a]][None]}, CTX)
        np.testing.assert_allclose(got[a], np.asarray(want)[0], rtol=1e-5, atol=1e-6)
    # Context matters: the same pair (anchor 0, cloud 2) scored inside another candidate set
    # gets another beta.
    other = gcc.score_candidate_sets(params, {"xyz": xyz[:1], "feat": feat[:1], "mask": mask[:1]},
                                     {"xyz": xyz[[2, 3, 5]][None], "feat": feat[[2, 3, 5]][None],
                                      "mask": mask[[2, 3, 5]][None]}, CTX)
    assert abs(float(np.asarray(other)[0, 0]) - float(got[0, 0])) > 1e-4


def test_context_gcc_trained_on_one_scale_transfers_to_another():
    # The transfer property in miniature: a logistic read-out trained on anchors whose scores
    # live at one scale keeps separating true from false candidates when every score of the
    # target is halved; thresholding the raw score learnt on the source does not.
    rng = np.random.default_rng(6)
    a, k = 200, 10
    true = np.zeros((a, k), bool)
    true[np.arange(a), rng.integers(0, k, a)] = True
    src = np.where(true, rng.uniform(0.25, 0.4, (a, k)), rng.uniform(0.08, 0.15, (a, k)))
    tgt = 0.5 * np.where(true, rng.uniform(0.25, 0.4, (a, k)), rng.uniform(0.08, 0.15, (a, k)))
    prof = np.zeros((a, k, 1), np.float32)
    rel_src = np.asarray(classifier.context_features(prof, src.astype(np.float32)))[..., -1]  # log s - median
    rel_tgt = np.asarray(classifier.context_features(prof, tgt.astype(np.float32)))[..., -1]
    thr_rel = 0.5 * (rel_src[true].min() + rel_src[~true].max())
    thr_raw = 0.5 * (src[true].min() + src[~true].max())
    assert np.all((rel_tgt > thr_rel) == true)
    assert not np.any(tgt > thr_raw)  # control: the raw threshold finds no target positive


def test_loop_closure_verification_uses_the_candidate_set_as_context():
    # index.verify_candidates with context="anchor": betas equal score_candidate_sets over the
    # real candidates, and padding slots (repeats, as the index pads) change nothing.
    from geoadapt_jax import index as index_lib
    from geoadapt_jax.registration import RegistrationConfig

    rng = np.random.default_rng(7)
    xyz, feat, mask = _clouds(rng, 6)
    params = gcc.init_gcc(jax.random.key(3), CTX)
    real = [2, 1, 4, 3]
    rows = real + [real[0], real[0]]  # two padding slots
    valid = np.arange(len(rows)) < len(real)
    beta, sgv, _, _ = index_lib.verify_candidates(params, xyz[0], feat[0], mask[0], xyz[rows], feat[rows], mask[rows],
                                                  valid, gcc_cfg=CTX, reg_cfg=RegistrationConfig())
    want = gcc.score_candidate_sets(params, {"xyz": xyz[:1], "feat": feat[:1], "mask": mask[:1]},
                                    {"xyz": xyz[real][None], "feat": feat[real][None], "mask": mask[real][None]}, CTX)
    np.testing.assert_allclose(np.asarray(beta)[:4], np.asarray(want)[0], rtol=1e-5, atol=1e-6)
    # Control: counting the padding as real candidates shifts the context.
    beta_pad, _, _, _ = index_lib.verify_candidates(params, xyz[0], feat[0], mask[0], xyz[rows], feat[rows], mask[rows],
                                                    None, gcc_cfg=CTX, reg_cfg=RegistrationConfig())
    assert np.abs(np.asarray(beta_pad)[:4] - np.asarray(beta)[:4]).max() > 1e-4
