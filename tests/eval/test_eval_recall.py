"""recall_at_n and topk_neighbours against brute-force python-loop oracles."""

import math

import numpy as np
import pytest

from geoadapt_jax.eval import recall as R


def _oracle(qd, dd, qp, dp, radius, ns):
    """Python loops, float64, ties by lower index."""
    out_hits = {f"R@{n}": 0 for n in ns}
    out_hits["R@1%"] = 0
    depth = {f"R@{n}": n for n in ns}
    depth["R@1%"] = max(int(round(len(dd) / 100.0)), 1)
    evaluated = 0
    for i in range(len(qd)):
        geo = [math.dist(qp[i], dp[j]) for j in range(len(dd))]
        if min(geo) > radius:
            continue
        evaluated += 1
        dist = [math.dist(qd[i], dd[j]) for j in range(len(dd))]
        order = sorted(range(len(dd)), key=lambda j: (dist[j], j))
        for key, n in depth.items():
            if any(geo[j] <= radius for j in order[:n]):
                out_hits[key] += 1
    return {k: 100.0 * v / evaluated for k, v in out_hits.items()}, evaluated


@pytest.mark.parametrize("num_db", [150, 250, 349])  # 1% -> round(1.5)=2, round(2.5)=2 (half to even), 3
def test_recall_matches_oracle(num_db):
    rng = np.random.default_rng(num_db)
    qd = rng.integers(0, 4, size=(60, 3)).astype(np.float64)  # small integers: many exact ties
    dd = rng.integers(0, 4, size=(num_db, 3)).astype(np.float64)
    dp = rng.uniform(0, 40, size=(num_db, 2))
    qp = rng.uniform(-10, 50, size=(60, 2))  # some queries fall outside every radius
    want, n_eval = _oracle(qd, dd, qp, dp, 3.0, (1, 5))
    res = R.retrieval_result(qd, dd, qp, dp, 3.0, (1, 5), chunk=7)
    assert 0 < n_eval < 60, "test data should leave some queries out"
    assert res.num_evaluated == n_eval and res.num_queries == 60
    for k in want:
        assert res.recalls[k] == pytest.approx(want[k], abs=1e-9), k
    assert R.recall_at_n(qd, dd, qp, dp, 3.0) == res.recalls


def test_one_percent_rounding():
    assert [R.one_percent(b) for b in (1, 49, 50, 150, 250, 251, 1000)] == [1, 1, 1, 2, 2, 3, 10]


def test_recall_handmade_values():
    # db at x = 0, 10, 20; descriptors chosen so the query at x=10 ranks db 0 first, db 1 second.
    dd = np.array([[0.0], [1.0], [5.0]])
    dp = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    qd = np.array([[0.4], [5.0], [9.0]])
    qp = np.array([[10.0, 0.0], [20.5, 0.0], [100.0, 0.0]])  # last query: no true match
    res = R.retrieval_result(qd, dd, qp, dp, 3.0, ns=(1, 2))
    assert res.num_evaluated == 2
    assert res.recalls == {"R@1": 50.0, "R@2": 100.0, "R@1%": 50.0}
    assert res.first_correct.tolist() == [1, 0, -1]


def test_radius_is_inclusive():
    dd, dp = np.zeros((1, 2)), np.array([[3.0, 0.0]])
    assert R.recall_at_n(np.zeros((1, 2)), dd, np.zeros((1, 2)), dp, 3.0)["R@1"] == 100.0
    res = R.retrieval_result(np.zeros((1, 2)), dd, np.zeros((1, 2)), dp, 2.999)
    assert res.num_evaluated == 0 and math.isnan(res.recalls["R@1"])


@pytest.mark.parametrize("chunk", [1, 5, 64])
def test_topk_matches_argsort(chunk):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(23, 8))
    b = np.concatenate([rng.normal(size=(40, 8)), rng.normal(size=(1, 8)).repeat(10, 0)])  # duplicates tie
    q[3] = b[45]
    idx, dist = R.topk_neighbours(q, b, 12, chunk=chunk)
    full = np.linalg.norm(q[:, None] - b[None], axis=-1)
    for i in range(len(q)):
        want = sorted(range(len(b)), key=lambda j: (float(((q[i] - b[j]) ** 2).sum()), j))[:12]
        assert idx[i].tolist() == want
        np.testing.assert_allclose(dist[i], full[i, want], atol=1e-6)
    assert idx[3, :10].tolist() == list(range(40, 50))  # ties to the lower index


def test_topk_db_valid_and_bad_input():
    b = np.arange(5.0)[:, None]
    idx, dist = R.topk_neighbours(np.array([[0.0]]), b, 4, db_valid=lambda s, e: np.array([[False, True, True, False, False]]))
    assert idx.tolist() == [[1, 2, -1, -1]] and np.isinf(dist[0, 2:]).all()
    with pytest.raises(ValueError, match="query_desc"):
        R.topk_neighbours(np.zeros(3), b, 1)
    with pytest.raises(ValueError, match="db_desc"):
        R.topk_neighbours(np.zeros((2, 2)), b, 1)
    with pytest.raises(ValueError, match="rankings"):
        R.evaluate_rankings(np.zeros((2, 1), int), np.zeros((3, 2)), np.zeros((4, 2)), 3.0)


def test_rankings_path_agrees():
    rng = np.random.default_rng(1)
    qp, dp = rng.uniform(0, 30, (30, 3)), rng.uniform(0, 30, (200, 3))
    qd, dd = qp + rng.normal(0, 0.5, qp.shape), dp + rng.normal(0, 0.5, dp.shape)  # informative
    idx, _ = R.topk_neighbours(qd, dd, 10)
    assert R.recall_from_rankings(idx, qp, dp, 4.0) == R.recall_at_n(qd, dd, qp, dp, 4.0)
    # A failing control: reversing the ranking changes R@1.
    assert R.recall_from_rankings(idx[:, ::-1], qp, dp, 4.0)["R@1"] != R.recall_at_n(qd, dd, qp, dp, 4.0)["R@1"]
