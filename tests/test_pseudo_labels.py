"""Pseudo-labels: retrieval vs brute force, thresholds and exclusion, GCC scoring, I/O, statistics."""

import os

import jax
import numpy as np
import pytest

from geoadapt_jax import pseudo_labels as pl
from geoadapt_jax.pseudo_labels import retrieval


def _brute_topk(desc, k, exclude_self):
    d = np.linalg.norm(desc[:, None, :].astype(np.float64) - desc[None, :, :], axis=-1)
    if exclude_self:
        np.fill_diagonal(d, np.inf)
    idx = np.stack([sorted(range(len(desc)), key=lambda j: (d[i, j], j))[:k] for i in range(len(desc))])
    return idx, np.take_along_axis(d, idx, 1)


@pytest.mark.parametrize("chunk,exclude_self", [(8, True), (37, True), (100, False), (5, False)])
def test_retrieve_topk_matches_argsort(chunk, exclude_self):
    rng = np.random.default_rng(chunk)
    desc = rng.normal(size=(37, 6)).astype(np.float32)
    idx, dist = pl.retrieve_topk(desc, k=9, chunk=chunk, exclude_self=exclude_self)
    want_idx, want_dist = _brute_topk(desc, 9, exclude_self)
    assert idx.dtype == np.int32 and idx.shape == (37, 9)
    np.testing.assert_array_equal(idx, want_idx)
    np.testing.assert_allclose(dist, want_dist, rtol=1e-4, atol=1e-4)
    if exclude_self:
        assert not (idx == np.arange(37)[:, None]).any()
    else:
        np.testing.assert_array_equal(idx[:, 0], np.arange(37))


def test_retrieve_topk_ties_no_recompile_and_jit_agreement():
    desc = np.zeros((20, 3), np.float32)
    desc[10:] = 1.0  # two groups of identical descriptors: every distance inside a group ties
    idx, _ = pl.retrieve_topk(desc, k=4, chunk=8)
    assert idx[0].tolist() == [1, 2, 3, 4] and idx[12].tolist() == [10, 11, 13, 14]
    before = retrieval._topk_chunk._cache_size()
    pl.retrieve_topk(desc + 0.5, k=4, chunk=8)  # 3 chunks (the last padded), new values
    assert retrieval._topk_chunk._cache_size() == before
    rng = np.random.default_rng(0)
    d2 = rng.normal(size=(20, 3)).astype(np.float32)
    jitted = pl.retrieve_topk(d2, k=5, chunk=8)
    with jax.disable_jit():
        eager = pl.retrieve_topk(d2, k=5, chunk=8)
    np.testing.assert_array_equal(jitted[0], eager[0])
    np.testing.assert_allclose(jitted[1], eager[1], rtol=1e-5, atol=1e-6)


def test_retrieve_topk_bad_input():
    with pytest.raises(ValueError, match="k=10"):
        pl.retrieve_topk(np.zeros((10, 2)), k=10)
    assert pl.retrieve_topk(np.eye(10, dtype=np.float32), k=10, exclude_self=False)[0].shape == (10, 10)
    with pytest.raises(ValueError, match=r"\[S, D\]"):
        pl.retrieve_topk(np.zeros(10), k=1)


def test_label_pairs_thresholds_and_exclusion():
    idx = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    beta = np.array([
        [0.95, 0.2, 0.5],        # boundaries inclusive: one positive, one negative -> kept
        [0.9499, 0.2001, 0.5],   # just inside the open interval: neither -> excluded
        [0.99, 0.97, 0.5],       # positives only -> excluded
        [0.1, 0.0, 0.96],        # two negatives, one positive -> kept
    ])
    lab = pl.label_pairs(idx, beta)
    assert lab.positive.tolist() == [[True, False, False], [False, False, False], [True, True, False],
                                     [False, False, True]]
    assert lab.negative.tolist() == [[False, True, False], [False, False, False], [False, False, False],
                                     [True, True, False]]
    assert lab.excluded.tolist() == [False, True, True, False]
    # Other thresholds move the boundary.
    assert pl.label_pairs(idx, beta, alpha_pos=0.9, alpha_neg=0.25).excluded.tolist() == [False, False, True, False]
    with pytest.raises(ValueError, match="alpha_neg < alpha_pos"):
        pl.label_pairs(idx, beta, alpha_pos=0.2, alpha_neg=0.5)
    with pytest.raises(ValueError, match="one shape"):
        pl.label_pairs(idx, beta[:, :2])
    pos, neg = lab.to_lists()
    assert [p.tolist() for p in pos] == [[1], [], [], [2]] and [n.tolist() for n in neg] == [[2], [], [], [0, 1]]
    labels = lab.to_pair_labels()
    assert labels.num == 4 and labels.positives(3).tolist() == [2] and sorted(labels.negatives(3).tolist()) == [0, 1]


def test_save_load_roundtrip(tmp_path):
    lab = pl.label_pairs(np.array([[1, 2], [0, 2], [1, 0]]), np.array([[0.99, 0.1], [0.5, 0.5], [0.97, 0.2]]),
                         ids=np.array([10, 11, 12]))
    assert lab.anchors.tolist() == [10, 11, 12] and lab.candidates[0].tolist() == [11, 12]
    path = tmp_path / "out" / "pseudo_labels.npz"
    lab.save(path)
    assert os.listdir(path.parent) == ["pseudo_labels.npz"]  # no temporary left behind
    back = pl.PseudoLabels.load(path)
    for f in ("anchors", "candidates", "betas", "positive", "negative", "excluded"):
        np.testing.assert_array_equal(getattr(back, f), getattr(lab, f))
    assert (back.alpha_pos, back.alpha_neg) == (0.95, 0.2)
    np.savez(tmp_path / "other.npz", x=np.zeros(2))
    with pytest.raises(ValueError, match="other.npz.*missing"):
        pl.PseudoLabels.load(tmp_path / "other.npz")


def test_statistics_against_hand_counts():
    pos_xyz = np.array([[0.0, 0], [2.0, 0], [10.0, 0], [30.0, 0]])
    idx = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    beta = np.array([[0.99, 0.96, 0.1], [0.99, 0.1, 0.5], [0.5, 0.5, 0.5], [0.97, 0.1, 0.15]])
    lab = pl.label_pairs(idx, beta)
    st = pl.statistics(lab)
    assert st == {"anchors": 3, "positives": 4, "negatives": 4, "excluded_anchors": 1,
                  "positive_precision": None, "negative_precision": None}
    st = pl.statistics(lab, pos_xyz)
    # positives: 0-1 (2 m ok), 0-2 (10 m wrong), 1-0 (ok), 3-0 (30 m wrong) -> 0.5
    # negatives: 0-3 (30 ok), 1-2 (8 wrong), 3-1 (28 ok), 3-2 (20 ok, inclusive) -> 0.75
    assert st["positive_precision"] == pytest.approx(0.5) and st["negative_precision"] == pytest.approx(0.75)


def _tiny_clouds(rng, s, n, c):
    xyz = rng.uniform(-10, 10, (s, n, 3)).astype(np.float32)
    feat = rng.normal(size=(s, n, c)).astype(np.float32)
    xyz[1], feat[1] = xyz[0] + np.float32(0.5), feat[0]  # cloud 1 = cloud 0 shifted: same place
    mask = np.ones((s, n), bool)
    mask[2, n // 2:] = False  # a partly padded cloud
    return xyz, feat, mask


def test_score_candidates_matches_per_pair_gcc(key):
    gcc = pytest.importorskip("geoadapt_jax.gcc")
    cfg = gcc.GCCConfig(num_corr=16, hidden=(8,))
    params = gcc.init_gcc(key, cfg)
    rng = np.random.default_rng(0)
    xyz, feat, mask = _tiny_clouds(rng, 5, 24, 4)
    idx = np.array([[1, 2, 3], [0, 4, 2], [3, 4, 0], [2, 1, 0], [0, 1, 2]])
    beta = pl.score_candidates(params, cfg, xyz, feat, mask, idx, chunk=4, progress=False)  # 15 pairs: padded
    assert beta.shape == (5, 3) and beta.dtype == np.float32
    # Oracle: the unbatched per-pair likelihood (jitted once only to keep the test fast).
    one = jax.jit(gcc.pair_likelihood, static_argnums=(7,))
    for a in range(5):
        for j, b in enumerate(idx[a]):
            want = one(params, xyz[a], feat[a], mask[a], xyz[b], feat[b], mask[b], cfg)
            assert beta[a, j] == pytest.approx(float(want), rel=1e-4, abs=1e-6)
    with pytest.raises(ValueError, match="out of range"):
        pl.score_candidates(params, cfg, xyz, feat, mask, idx + 5, progress=False)


def test_generate_pseudo_labels_with_stand_in_scores():
    # Stand-in GCC: beta from the distance between the clouds' first points (same place -> ~1).
    def score_fn(params, a, b, cfg):
        d = np.linalg.norm(np.asarray(a["xyz"][:, 0]) - np.asarray(b["xyz"][:, 0]), axis=-1)
        return np.exp(-d)
    rng = np.random.default_rng(2)
    s, n = 12, 4
    centres = np.repeat(rng.uniform(0, 100, (6, 3)), 2, axis=0)  # pairs of clouds at one place
    xyz = np.broadcast_to(centres[:, None, :], (s, n, 3)).astype(np.float32)
    desc = centres + rng.normal(0, 0.01, centres.shape)
    lab = pl.generate_pseudo_labels(desc, xyz, np.zeros((s, n, 2), np.float32), np.ones((s, n), bool), None, None,
                                    k=3, pair_chunk=5, progress=False, score_fn=score_fn)
    partner = np.arange(s) ^ 1
    assert (lab.candidates[:, 0] == partner).all() and lab.positive[:, 0].all()
    assert not lab.excluded.any() and pl.statistics(lab, centres)["positive_precision"] == 1.0


def test_unretrieved_negatives():
    # 6 clouds; anchor 0 retrieved [1, 2, 3]: 1 positive, 2 undecided, 3 negative; anchor 4
    # retrieved [5, 0, 1]: no positive, so excluded; others have no row.
    idx = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2], [5, 0, 1], [0, 1, 2]])
    beta = np.full((6, 3), 0.5)
    beta[0] = [0.99, 0.5, 0.1]
    beta[4] = [0.5, 0.1, 0.1]
    lab = pl.label_pairs(idx, beta)
    listed = lab.to_pair_labels(6)
    assert listed.negatives(0).tolist() == [3]  # the paper: only the scored candidate
    un = lab.to_pair_labels(6, negatives="unretrieved")
    assert un.positives(0).tolist() == [1]
    assert un.negatives(0).tolist() == [3, 4, 5]  # 3 scored negative, 4 and 5 never retrieved
    assert not un.neg_mask(np.array([0, 2]))[0, 1]  # undecided candidate 2 is not a negative
    assert un.positives(4).tolist() == [] and 4 not in un.valid_anchors().tolist()
    assert un.valid_anchors().tolist() == [0]
    with pytest.raises(ValueError, match="listed' or 'unretrieved"):
        lab.to_pair_labels(6, negatives="all")
