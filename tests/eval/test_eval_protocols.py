"""The evaluation protocols on tiny hand-made cases and against brute-force loops."""

import math

import numpy as np
import pytest

from geoadapt_jax.eval import protocols as P


def _inter_case():
    # Environment A: runs 0 and 1 along x; environment B: three runs of one perfect cloud each.
    desc = [[0.0], [10.0], [20.0], [0.5], [20.4], [10.6], [100.0], [100.0], [100.0]]
    pos = [[0, 0], [10, 0], [20, 0], [0.5, 0], [10.5, 0], [20.5, 0], [100, 100], [100.5, 100], [100, 100.5]]
    runs = [0, 0, 0, 1, 1, 1, 0, 1, 2]
    env = ["A"] * 6 + ["B"] * 3
    qmask = [True, True, True, True, True, False, True, True, True]  # run 1's last cloud outside the test region
    return (np.array(desc), np.array(pos, float), np.array(runs), np.array(qmask), np.array(env))


def test_inter_sequence_hand_made():
    desc, pos, runs, qmask, env = _inter_case()
    out = P.evaluate_inter_sequence(desc, pos, runs, qmask, environment_ids=env, radius=3.0)
    # db run 0, queries run 1 (two test-region clouds): desc 0.5 -> x=0 right; 20.4 -> x=20 wrong.
    assert out["pairs"]["A:0->1"]["R@1"] == pytest.approx(50.0)
    assert out["pairs"]["A:0->1"]["num_evaluated"] == 2
    # db run 1, queries run 0: 0 -> 0.5 right; 10 -> 10.6 (x=20.5) wrong; 20 -> 20.4 (x=10.5) wrong.
    assert out["pairs"]["A:1->0"]["R@1"] == pytest.approx(100.0 / 3)
    assert out["pairs"]["A:1->0"]["R@5"] == pytest.approx(100.0)
    assert len([k for k in out["pairs"] if k.startswith("B:")]) == 6
    assert out["environments"]["A"]["R@1"] == pytest.approx((50.0 + 100.0 / 3) / 2)
    assert out["environments"]["B"]["R@1"] == 100.0
    # Mean over environments, not over the 8 pairs pooled (that would be 85.4).
    assert out["R@1"] == pytest.approx(((50.0 + 100.0 / 3) / 2 + 100.0) / 2)
    # Control: with every cloud a query, pair 0->1 sees the third (wrong) query too.
    all_q = P.evaluate_inter_sequence(desc, pos, runs, np.ones(9, bool), environment_ids=env)
    assert all_q["pairs"]["A:0->1"]["R@1"] == pytest.approx(100.0 / 3)


def test_inter_sequence_rank_fn_and_errors():
    desc, pos, runs, qmask, env = _inter_case()
    # A rank_fn that returns perfect rankings (nearest position) makes every pair 100 %.
    def oracle_rank(q_rows, db_rows, depth):
        d = np.linalg.norm(pos[q_rows][:, None] - pos[db_rows][None], axis=-1)
        return np.argsort(d, axis=1, kind="stable")[:, :depth]
    out = P.evaluate_inter_sequence(None, pos, runs, qmask, environment_ids=env, rank_fn=oracle_rank)
    assert out["R@1"] == 100.0
    with pytest.raises(ValueError, match="length"):
        P.evaluate_inter_sequence(desc, pos, runs[:3], qmask)


def test_query_database_counts_and_average():
    qd, dd = np.array([[0.0], [5.0], [50.0]]), np.array([[0.0], [5.0]])
    qp, dp = np.array([[0.0, 0], [9.0, 0], [99.0, 0]]), np.array([[0.0, 0], [5.0, 0]])
    r3 = P.evaluate_query_database(qd, dd, qp, dp, radius=3.0)
    r5 = P.evaluate_query_database(qd, dd, qp, dp, radius=P.RADIUS["alita"])
    assert (r3["num_evaluated"], r3["R@1"]) == (1, 100.0)
    assert (r5["num_evaluated"], r5["R@1"]) == (2, 100.0)
    avg = P.average_results([r3, {"R@1": 50.0, "R@5": 50.0, "R@1%": 50.0, "num_queries": 4, "num_evaluated": 4}])
    assert avg["R@1"] == 75.0 and avg["num_evaluated"] == 5 and avg["num_sets"] == 2


def _intra_brute(desc, pos, t, window, num_thr, t_pos=3.0, t_neg=20.0):
    rows, top_d, top_g, rev = [], [], [], []
    for i in range(len(t)):
        if t[i] - t.min() < window:
            continue
        db = [j for j in range(len(t)) if t[j] <= t[i] - window]
        if not db:
            continue
        dd = [(math.dist(desc[i], desc[j]), j) for j in db]
        _, j = min(dd)
        rows.append(i)
        top_d.append(min(dd)[0])
        top_g.append(math.dist(pos[i], pos[j]))
        rev.append(any(math.dist(pos[i], pos[j]) <= t_pos for j in db))
    best = 0.0
    for th in np.linspace(min(top_d), max(top_d), num_thr):
        tp = sum(d <= th and g <= t_pos for d, g in zip(top_d, top_g))
        fp = sum(d <= th and g > t_neg for d, g in zip(top_d, top_g))
        fn = sum(d > th and r for d, r in zip(top_d, rev))
        p = tp / (tp + fp) if tp + fp else 1.0
        r = tp / (tp + fn) if tp + fn else 0.0
        best = max(best, 2 * p * r / (p + r) if p + r else 0.0)
    return best, len(rows), sum(rev)


def test_intra_sequence_matches_brute_force():
    rng = np.random.default_rng(5)
    s = 120
    t = np.arange(s) * 1.0
    ang = np.linspace(0, 3 * np.pi, s)  # a loop driven 1.5 times: revisits late in the sequence
    pos = np.stack([30 * np.cos(ang), 30 * np.sin(ang)], 1)
    desc = np.concatenate([pos / 10 + rng.normal(0, 0.3, pos.shape), rng.normal(size=(s, 2))], 1)
    out = P.evaluate_intra_sequence(desc, pos, t, time_window=20.0, num_thresholds=60)
    f1, nq, nrev = _intra_brute(desc, pos, t, 20.0, 60)
    assert out["num_queries"] == nq and out["num_revisits"] == nrev and nrev > 10
    assert out["F1max"] == pytest.approx(f1, abs=1e-12)
    # Control: shuffled descriptors lose the structure.
    shuffled = P.evaluate_intra_sequence(rng.permutation(desc), pos, t, time_window=20.0, num_thresholds=60)
    assert shuffled["F1max"] < out["F1max"]
