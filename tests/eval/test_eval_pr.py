"""precision_recall / retrieval_precision_recall / f1_max against a brute-force threshold sweep."""

import numpy as np
import pytest

from geoadapt_jax.eval import pr


def _brute_binary(s, y, t, greater):
    out = []
    for th in t:
        pred = [(v >= th) if greater else (v <= th) for v in s]
        tp = sum(p and l for p, l in zip(pred, y))
        fp = sum(p and not l for p, l in zip(pred, y))
        fn = sum((not p) and l for p, l in zip(pred, y))
        prec = tp / (tp + fp) if tp + fp else 1.0
        rec = tp / (tp + fn) if tp + fn else 0.0
        f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
        out.append((prec, rec, f1))
    return np.array(out)


@pytest.mark.parametrize("greater", [True, False])
def test_binary_pr_matches_brute_force(greater):
    rng = np.random.default_rng(3)
    y = rng.random(200) < 0.3
    s = np.round(np.where(y, rng.normal(0.7, 0.2, 200), rng.normal(0.4, 0.2, 200)), 2)  # ties
    if not greater:
        s = -s
    curve = pr.precision_recall(s, y, greater_is_positive=greater)
    np.testing.assert_array_equal(curve.thresholds, np.unique(s))
    want = _brute_binary(s, y, curve.thresholds, greater)
    np.testing.assert_allclose(np.stack([curve.precision, curve.recall, curve.f1], 1), want, atol=1e-12)
    f1, thr = pr.f1_max(curve)
    i = int(np.argmax(want[:, 2]))
    assert f1 == pytest.approx(want[i, 2]) and thr == curve.thresholds[i]
    # Failing control: sweeping in the wrong direction does no better than "all positive".
    wrong = pr.f1_max(pr.precision_recall(s, y, greater_is_positive=not greater))[0]
    assert wrong < f1 - 0.1


def test_binary_pr_perfect_and_linspace():
    s = np.array([0.1, 0.2, 0.9, 0.95])
    y = np.array([False, False, True, True])
    assert pr.f1_max(pr.precision_recall(s, y))[0] == 1.0
    c = pr.precision_recall(s, y, num_thresholds=5)
    np.testing.assert_allclose(c.thresholds, np.linspace(0.1, 0.95, 5))
    with pytest.raises(ValueError, match="shape"):
        pr.precision_recall(s, y[:3])


def test_retrieval_pr_matches_brute_force():
    rng = np.random.default_rng(4)
    q = 300
    d = rng.uniform(0, 2, q)
    g = rng.choice([1.0, 2.9, 3.0, 3.1, 10.0, 20.0, 20.1, 50.0], q)  # boundaries at 3 and 20
    rev = rng.random(q) < 0.5
    curve = pr.retrieval_precision_recall(d, g, rev, num_thresholds=50)
    t = np.linspace(d.min(), d.max(), 50)
    np.testing.assert_allclose(curve.thresholds, t)
    for ti, th in enumerate(t):
        tp = fp = fn = 0
        for i in range(q):
            if d[i] <= th:
                tp += g[i] <= 3.0
                fp += g[i] > 20.0
            else:
                fn += bool(rev[i])
        p = tp / (tp + fp) if tp + fp else 1.0
        r = tp / (tp + fn) if tp + fn else 0.0
        assert curve.precision[ti] == pytest.approx(p) and curve.recall[ti] == pytest.approx(r)
