"""gcc.inspection: the report's pair details, jitted, against the GCC's own functions called eagerly."""

import jax
import numpy as np
import pytest

from geoadapt_jax import gcc
from geoadapt_jax.gcc.inspection import correspondence_details


def _pair(rng, n=64, c=8, noise=0.02):
    xyz_a = rng.uniform(-15, 15, (n, 3)).astype(np.float32)
    feat_a = rng.normal(size=(n, c)).astype(np.float32)
    perm = rng.permutation(n)
    xyz_b = (xyz_a + np.float32([1.0, -0.5, 0.0]))[perm]
    feat_b = feat_a[perm] + rng.normal(0, noise, (n, c)).astype(np.float32)
    mask = np.ones(n, bool)
    mask[-5:] = False
    return xyz_a, feat_a, mask, xyz_b, feat_b, mask.copy()


@pytest.mark.parametrize("context", [None, "anchor"])
def test_details_equal_the_eager_chain_control_other_pair(context):
    rng = np.random.default_rng(0)
    kw = {} if context is None else {"context": context}
    cfg = gcc.GCCConfig(num_corr=32, hidden=(8,), d_thr=0.5, **kw)
    params = gcc.init_gcc(jax.random.key(0), cfg)
    a = _pair(rng)
    others = None
    if context == "anchor":
        others = tuple(np.stack(x) for x in zip(*[_pair(rng)[3:] for _ in range(4)]))
    got = correspondence_details(params, *a, cfg, others)
    with jax.disable_jit():
        c = gcc.pair_correspondences(*a, cfg)
        if context == "anchor":
            cand = {k: np.concatenate([a[3 + i][None], others[i]])[None] for i, k in enumerate(("xyz", "feat", "mask"))}
            anchor = {"xyz": a[0][None], "feat": a[1][None], "mask": a[2][None]}
            beta = float(gcc.score_candidate_sets(params, anchor, cand, cfg)[0, 0])
        else:
            beta = float(gcc.pair_likelihood(params, *a, cfg))
    e = np.asarray(c.eigenvector)
    np.testing.assert_array_equal(got["valid"], np.asarray(c.mask))
    np.testing.assert_array_equal(got["corr_a"], a[0][np.asarray(c.rows_a)])
    np.testing.assert_array_equal(got["corr_b"], a[3][np.asarray(c.rows_b)])
    np.testing.assert_allclose(got["eigenvector"], e / max(e.max(), 1e-12), rtol=1e-5, atol=1e-6)
    assert got["beta"] == pytest.approx(beta, abs=1e-6)
    assert got["eigenvector"].max() == pytest.approx(1.0)
    # Control: an unrelated second cloud gives other correspondences.
    b = _pair(np.random.default_rng(9))
    other = correspondence_details(params, *a[:3], *b[3:], cfg, others)
    assert not np.array_equal(other["corr_b"], got["corr_b"])


def test_anchor_context_needs_the_other_candidates():
    cfg = gcc.GCCConfig(num_corr=32, hidden=(8,), context="anchor")
    params = gcc.init_gcc(jax.random.key(0), cfg)
    with pytest.raises(ValueError, match="other candidates"):
        correspondence_details(params, *_pair(np.random.default_rng(0)), cfg)
