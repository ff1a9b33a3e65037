"""Pair mining against a brute-force float64 oracle, pseudo-label containers, revisit flags."""

import numpy as np
import pytest

from geoadapt_jax.data import PairLabels, mine_pairs, revisit_flags


def _world(seed=0, s=300):
    rng = np.random.default_rng(seed)
    # Two runs around the same loop (radius 30 m, two laps, ~2.5 m spacing), the second one noisy, so that
    # positives, neithers and negatives all occur within and across runs.
    ang = np.linspace(0, 4 * np.pi, s // 2, endpoint=False)  # two laps
    loop = np.stack([30 * np.cos(ang), 30 * np.sin(ang), np.zeros_like(ang)], axis=1)
    pos = np.concatenate([loop, loop[: s - s // 2] + rng.normal(0, 1.5, (s - s // 2, 3)) * [1, 1, 0.1]])
    seq = (np.arange(s) >= s // 2).astype(np.int64)
    ts = np.where(seq == 0, np.arange(s), np.arange(s) - s // 2) * 0.5
    return pos, ts, seq


def _brute(pos, t_pos, t_neg, ts=None, window=None, seq=None, same_sequence=True):
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    eye = np.eye(len(pos), dtype=bool)
    p = (d <= t_pos) & ~eye
    if seq is not None and not same_sequence:
        p &= seq[:, None] != seq[None]
    if window is not None:
        p &= ~((seq[:, None] == seq[None]) & (np.abs(ts[:, None] - ts[None]) < window))
    n = (d > t_neg) & ~eye
    return p, n


@pytest.mark.parametrize("same_sequence,window", [(True, None), (False, None), (True, 3.0)])
def test_mine_pairs_matches_brute_force(same_sequence, window):
    pos, ts, seq = _world()
    labels = mine_pairs(pos, 3.0, 20.0, timestamps=ts, time_window=window, sequence=seq, same_sequence=same_sequence)
    p, n = _brute(pos, 3.0, 20.0, ts, window, seq, same_sequence)
    assert p.sum() > 50 and n.sum() > 1000  # the world has both kinds
    for i in range(len(pos)):
        np.testing.assert_array_equal(labels.positives(i), np.flatnonzero(p[i]))
        np.testing.assert_array_equal(labels.negatives(i), np.flatnonzero(n[i]))
    rows = np.random.default_rng(1).integers(0, len(pos), 40)
    np.testing.assert_array_equal(labels.pos_mask(rows), p[np.ix_(rows, rows)] & (rows[:, None] != rows[None]))
    np.testing.assert_array_equal(labels.neg_mask(rows), n[np.ix_(rows, rows)])
    np.testing.assert_array_equal(labels.num_positives(), p.sum(1))
    np.testing.assert_array_equal(labels.num_negatives(), n.sum(1))
    np.testing.assert_array_equal(labels.valid_anchors(), np.flatnonzero(p.any(1) & n.any(1)))


def test_time_window_and_same_sequence_change_the_result():
    # Control for the parametrised test above: the options must actually remove pairs.
    pos, ts, seq = _world()
    base = mine_pairs(pos).num_positives().sum()
    assert mine_pairs(pos, timestamps=ts, time_window=3.0, sequence=seq).num_positives().sum() < base
    assert mine_pairs(pos, sequence=seq, same_sequence=False).num_positives().sum() < base


def test_thresholds_inclusive_and_strict_at_the_boundary():
    pos = np.array([[0.0, 0, 0], [3.0, 0, 0], [20.0, 0, 0], [23.0, 0, 0], [50.0, 0, 0]])
    lab = mine_pairs(pos, 3.0, 20.0)
    assert lab.positives(0).tolist() == [1]  # exactly 3 m is positive
    assert 2 not in lab.negatives(0) and 3 in lab.negatives(0)  # exactly 20 m is not negative
    assert lab.negatives(1).tolist() == [4]  # 17 m (neither), 20 m (not negative), 47 m


def test_sampling_draws_only_labelled_partners():
    pos, _, _ = _world(3)
    lab = mine_pairs(pos)
    rng = np.random.default_rng(0)
    for i in lab.valid_anchors()[:50]:
        assert lab.sample_positive(i, rng) in set(lab.positives(i))
        assert lab.sample_negative(i, rng) in set(lab.negatives(i))


def test_sample_negative_falls_back_when_negatives_are_rare():
    # All but one scan lie within t_neg of scan 0: rejection sampling must fall back.
    pos = np.zeros((200, 3))
    pos[:, 0] = np.linspace(0, 5, 200)
    pos[-1, 0] = 100.0
    lab = mine_pairs(pos)
    rng = np.random.default_rng(0)
    assert {lab.sample_negative(0, rng) for _ in range(5)} == {199}


def test_explicit_labels():
    pos = [np.array([1, 2]), np.array([0]), np.array([], int), np.array([3, 1])]
    neg = [np.array([3]), np.array([2, 3]), np.array([0]), np.array([])]
    lab = PairLabels.from_explicit(4, pos, neg)
    assert lab.explicit
    assert lab.positives(0).tolist() == [1, 2] and lab.positives(3).tolist() == [1]  # self dropped
    assert lab.negatives(1).tolist() == [2, 3] and lab.negatives(3).tolist() == []
    assert lab.valid_anchors().tolist() == [0, 1]
    rows = np.array([0, 1, 2, 3])
    pm = lab.pos_mask(rows)
    assert pm[0, 1] and pm[0, 2] and pm[1, 0] and not pm[2, 0] and not pm.diagonal().any()
    nm = lab.neg_mask(rows)
    assert nm[0, 3] and not nm[3, 0] and nm[2, 0] and nm.sum() == 4
    with pytest.raises(ValueError, match="both a positive and a negative"):
        PairLabels.from_explicit(3, [np.array([1]), [], []], [np.array([1]), [], []])
    with pytest.raises(IndexError, match="outside"):
        PairLabels.from_explicit(2, [np.array([5]), []], [[], []])
    with pytest.raises(ValueError, match="expected 3"):
        PairLabels.from_explicit(3, [[]], [[]])


def test_from_pairs_builds_both_kinds_from_pair_lists():
    pos, _, _ = _world(3, s=80)
    mined = mine_pairs(pos, 3.0, 20.0)
    p, n = _brute(pos, 3.0, 20.0)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    nn = (d <= 20.0) & ~np.eye(len(pos), dtype=bool)
    # Implicit: positives and non-negatives; pairs given twice, unsorted, count once.
    rows_p, cols_p = np.nonzero(p)
    rows_o, cols_o = np.nonzero(nn)
    twice = lambda a: np.concatenate([a, a])[::-1]  # noqa: E731
    built = PairLabels.from_pairs(len(pos), (twice(rows_p), twice(cols_p)), (twice(rows_o), twice(cols_o)),
                                  explicit=False)
    assert built.fingerprint() == mined.fingerprint()
    np.testing.assert_array_equal(built.neg_mask(np.arange(len(pos))), n)
    # Explicit: the same lists as from_explicit gives.
    positives = [np.flatnonzero(p[i]) for i in range(len(pos))]
    negatives = [np.flatnonzero(n[i])[:3] for i in range(len(pos))]
    ex = PairLabels.from_explicit(len(pos), positives, negatives)
    r_n = np.concatenate([np.full(len(c), i) for i, c in enumerate(negatives)])
    built = PairLabels.from_pairs(len(pos), (rows_p, cols_p), (r_n, np.concatenate(negatives)), explicit=True)
    assert built.explicit and built.fingerprint() == ex.fingerprint()
    # Control: one pair fewer changes the labels.
    fewer = PairLabels.from_pairs(len(pos), (rows_p[1:], cols_p[1:]), (rows_o, cols_o), explicit=False)
    assert fewer.fingerprint() != mined.fingerprint()


def test_bad_inputs():
    with pytest.raises(ValueError, match="non-finite"):
        mine_pairs(np.array([[0.0, 0, 0], [np.nan, 0, 0]]))
    with pytest.raises(ValueError, match="t_pos <= t_neg"):
        mine_pairs(np.zeros((3, 3)), t_pos=30.0, t_neg=20.0)
    with pytest.raises(ValueError, match=r"\[S, 2\|3\]"):
        mine_pairs(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="needs timestamps"):
        mine_pairs(np.zeros((3, 3)), time_window=1.0)
    with pytest.raises(IndexError):
        mine_pairs(np.zeros((3, 3))).pos_mask([0, 3])


def test_revisit_flags_match_brute_force():
    pos, ts, seq = _world(5)
    flags = revisit_flags(pos, ts, time_window=10.0, radius=3.0, sequence=seq)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    for i in range(len(pos)):
        same = seq == seq[i]
        start = ts[same].min()
        q = ts[i] - start >= 10.0
        db = same & (ts < ts[i] - 10.0)
        assert flags.query[i] == q
        assert flags.revisit[i] == (q and bool(np.any(d[i, db] <= 3.0)))
    assert flags.revisit.sum() > 5 and (flags.query & ~flags.revisit).sum() > 5


def test_kitti_00_pairs_from_real_poses(real_data):
    io = pytest.importorskip("geoadapt_jax.io")
    seq = real_data / "kitti" / "sequences" / "00"
    poses = io.read_kitti_poses(seq / "poses.txt", seq / "calib.txt")
    assert poses.shape == (4541, 4, 4)
    lab = mine_pairs(poses[:, :3, 3], t_pos=3.0, t_neg=20.0)
    pm = lab.pos_mask([0, 20, 30, 94, 95, 198, 199])
    nm = lab.neg_mask([0, 20, 30, 94, 95, 198, 199])
    r = {f: k for k, f in enumerate([0, 20, 30, 94, 95, 198, 199])}
    for a, b in [(94, 95), (198, 199)]:
        assert pm[r[a], r[b]] and pm[r[b], r[a]] and not nm[r[a], r[b]]
    for a, b in [(0, 94), (0, 198), (94, 198), (0, 199), (0, 30)]:  # 81.8, ?, 58.3, 104.2, 26.6 m
        assert nm[r[a], r[b]] and not pm[r[a], r[b]]
    for a, b in [(0, 20), (20, 30)]:  # 17.3 m and 9.3 m: neither
        assert not nm[r[a], r[b]] and not pm[r[a], r[b]]
    # Frame 0 is revisited at the end of sequence 00 (the loop closes): LoGG3D's flags see it.
    flags = revisit_flags(poses[:, :3, 3], np.arange(4541) * 0.1, time_window=30.0)
    assert flags.revisit.sum() > 100 and not flags.revisit[:300].any()
