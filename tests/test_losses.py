"""Losses against float64 numpy loops of the paper's formulas, masks, jit and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax import losses


def _np_triplet(desc, pos, neg, margin):
    desc = desc.astype(np.float64)
    total, count = 0.0, 0
    for i in range(len(desc)):
        if not pos[i].any() or not neg[i].any():
            continue
        d = np.linalg.norm(desc - desc[i], axis=1)
        total += max(d[pos[i]].max() - d[neg[i]].min() + margin, 0.0)
        count += 1
    return total / count if count else 0.0


def _np_hc(fa, fb, valid, na, nb, nva, nvb, m_p, m_n, lam, exa, exb):
    fa, fb, na, nb = (x.astype(np.float64) for x in (fa, fb, na, nb))
    c = valid.sum()
    out = 0.0
    for i in np.flatnonzero(valid):
        out += max(np.sum((fa[i] - fb[i]) ** 2) - m_p, 0.0) / c
        for f, negs, nv, ex in ((fa[i], nb, nvb, exa[i]), (fb[i], na, nva, exb[i])):
            ks = [k for k in range(len(negs)) if nv[k] and not ex[k]]
            if ks:
                dmin = min(np.sum((f - negs[k]) ** 2) for k in ks)
                out += lam * max(m_n - dmin, 0.0) / c
    return out


def test_triplet_matches_numpy_with_masks():
    rng = np.random.default_rng(0)
    b, d = 12, 8
    desc = rng.normal(size=(b, d)).astype(np.float32)
    pos = rng.random((b, b)) < 0.25
    neg = (rng.random((b, b)) < 0.5) & ~pos
    np.fill_diagonal(pos, False)
    np.fill_diagonal(neg, False)
    pos[3] = False  # an anchor without positives must be left out of the mean
    neg[5] = False
    for margin in (0.2, 5.0):
        got, stats = jax.jit(losses.triplet_loss, static_argnums=3)(desc, pos, neg, margin)
        np.testing.assert_allclose(float(got), _np_triplet(desc, pos, neg, margin), rtol=1e-5, atol=1e-6)
        want_n = int(np.sum(pos.any(1) & neg.any(1)))
        assert int(stats["num_anchors"]) == want_n


def test_triplet_zero_safe_and_grad_finite():
    desc = jnp.zeros((4, 3))  # identical descriptors: sqrt(0) everywhere
    pos = jnp.zeros((4, 4), bool)
    neg = jnp.zeros((4, 4), bool)
    loss, _ = losses.triplet_loss(desc, pos, neg, 0.5)
    assert float(loss) == 0.0
    pos = pos.at[0, 1].set(True)
    neg = neg.at[0, 2].set(True)
    g = jax.grad(lambda x: losses.triplet_loss(x, pos, neg, 0.5)[0])(desc)
    assert np.all(np.isfinite(np.asarray(g)))


def test_triplet_bad_shapes():
    with pytest.raises(ValueError, match="pos_mask"):
        losses.triplet_loss(jnp.zeros((4, 3)), jnp.zeros((3, 3), bool), jnp.zeros((4, 4), bool), 0.1)


def test_triplet_tuples_matches_numpy():
    rng = np.random.default_rng(1)
    a, p, n = (rng.normal(size=(9, 5)).astype(np.float32) for _ in range(3))
    mask = rng.random(9) < 0.7
    got, _ = losses.triplet_loss_tuples(a, p, n, 0.4, mask)
    per = np.maximum(np.linalg.norm(a - p, axis=1) - np.linalg.norm(a - n, axis=1) + 0.4, 0)
    np.testing.assert_allclose(float(got), per[mask].mean(), rtol=1e-5)
    # Batch-hard with one positive and one negative per anchor equals the tuple form.
    desc = np.concatenate([a, p, n])
    t = len(a)
    posm = np.zeros((3 * t, 3 * t), bool)
    negm = np.zeros_like(posm)
    posm[np.arange(t), t + np.arange(t)] = True
    negm[np.arange(t), 2 * t + np.arange(t)] = True
    bh, _ = losses.triplet_loss(desc, posm, negm, 0.4)
    np.testing.assert_allclose(float(bh), per.mean(), rtol=1e-5)


@pytest.mark.parametrize("with_exclude", [False, True])
def test_hardest_contrastive_matches_numpy(with_exclude):
    rng = np.random.default_rng(2)
    c, m, f = 20, 15, 4
    fa, fb = (rng.normal(size=(c, f)).astype(np.float32) * 0.7 for _ in range(2))
    na, nb = (rng.normal(size=(m, f)).astype(np.float32) * 0.7 for _ in range(2))
    valid = rng.random(c) < 0.8
    nva, nvb = rng.random(m) < 0.8, rng.random(m) < 0.8
    if with_exclude:
        exa, exb = rng.random((c, m)) < 0.3, rng.random((c, m)) < 0.3
        exa[0] = True  # a correspondence with all negatives excluded
    else:
        exa = exb = np.zeros((c, m), bool)
    args = (fa, fb, valid, na, nb, nva, nvb, 0.1, 2.0, 0.7)
    kw = dict(exclude_a=exa, exclude_b=exb) if with_exclude else {}
    got, stats = jax.jit(losses.hardest_contrastive_loss, static_argnums=(7, 8, 9))(*args, **kw)
    want = _np_hc(*args, exa, exb)
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
    assert int(stats["num_corr"]) == valid.sum()
    # Control: the loss depends on the exclusion (else the test above could not fail on it).
    if with_exclude:
        assert abs(want - _np_hc(*args, np.zeros_like(exa), np.zeros_like(exb))) > 1e-4


def test_hardest_contrastive_no_valid_is_zero():
    z = jnp.zeros((5, 3))
    loss, _ = losses.hardest_contrastive_loss(
        z, z + 1, jnp.zeros(5, bool), z[:4], z[:4], jnp.ones(4, bool), jnp.ones(4, bool)
    )
    assert float(loss) == 0.0


def test_exclusion_mask():
    partner = np.array([[0, 0, 0], [5, 0, 0]], np.float32)
    negs = np.array([[0.05, 0, 0], [5.5, 0, 0], [4.95, 0, 0]], np.float32)
    ex = np.asarray(losses.exclusion_mask(partner, negs, 0.1))
    np.testing.assert_array_equal(ex, [[True, False, False], [False, False, True]])


def test_bce_matches_numpy_and_is_stable():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(30,)) * 4
    y = (rng.random(30) < 0.5).astype(np.float64)
    mask = rng.random(30) < 0.6
    s = 1 / (1 + np.exp(-x))
    per = -(y * np.log(s) + (1 - y) * np.log(1 - s))
    np.testing.assert_allclose(float(losses.binary_cross_entropy(x.astype(np.float32), y)), per.mean(), rtol=1e-5)
    np.testing.assert_allclose(
        float(losses.binary_cross_entropy(x.astype(np.float32), y, mask)), per[mask].mean(), rtol=1e-5
    )
    # Large logits: the naive log(sigmoid) form gives inf here; this one the exact |x|.
    big = losses.binary_cross_entropy(jnp.array([200.0, -200.0]), jnp.array([0.0, 1.0]))
    np.testing.assert_allclose(float(big), 200.0, rtol=1e-6)
    with pytest.raises(ValueError, match="same shape"):
        losses.binary_cross_entropy(jnp.zeros(3), jnp.zeros(4))
