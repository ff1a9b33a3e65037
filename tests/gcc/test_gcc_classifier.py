"""GCC classifier: invariances with failing controls, masking, jit, gradients, config."""

import dataclasses

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from geoadapt_jax import gcc
from geoadapt_jax.gcc import batched, classifier


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _clouds(rng, n=48, n_valid=40, c=8, overlap=0.6):
    """Cloud b is a rigid motion of a (plus noise) with matching features on an overlap."""
    xa = rng.uniform(-20, 20, size=(n, 3))
    fa = rng.normal(size=(n, c))
    r, t = _rotation(rng), rng.normal(size=3) * 4
    xb = xa @ r.T + t + rng.normal(size=(n, 3)) * 0.05
    fb = fa + 0.05 * rng.normal(size=(n, c))
    k = int(n * overlap)
    xb[k:] = rng.uniform(-20, 20, size=(n - k, 3))
    fb[k:] = rng.normal(size=(n - k, c))
    mask = np.arange(n) < n_valid
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return f32(xa), f32(fa), jnp.asarray(mask), f32(xb), f32(fb), jnp.asarray(mask)


CFG = gcc.GCCConfig(num_corr=48, d_thr=1.0, num_iters=10)

# Jitted once for the module: eager op-by-op dispatch (with NaN checks on) is slow.
_likelihood = jax.jit(gcc.pair_likelihood, static_argnames="config")
_profile = jax.jit(classifier.pair_profile, static_argnames="config")


@pytest.fixture
def params(key):
    return gcc.init_gcc(key, CFG)


def test_rigid_motion_and_permutation_invariance(params):
    rng = np.random.default_rng(0)
    xa, fa, ma, xb, fb, mb = _clouds(rng)
    base_profile, _ = _profile(xa, fa, ma, xb, fb, mb, CFG)
    beta = _likelihood(params, xa, fa, ma, xb, fb, mb, CFG)
    assert 0 < float(beta) < 1
    # Rigid motion of either cloud.
    r, t = jnp.asarray(_rotation(rng), jnp.float32), jnp.asarray([30.0, -5.0, 2.0])
    b1 = _likelihood(params, xa @ r.T + t, fa, ma, xb, fb, mb, CFG)
    b2 = _likelihood(params, xa, fa, ma, xb @ r.T - t, fb, mb, CFG)
    np.testing.assert_allclose([float(b1), float(b2)], float(beta), atol=1e-5)
    # Permutation of the points (all valid points fit into num_corr, so the correspondence set
    # is the same, only reordered).
    pa, pb = rng.permutation(48), rng.permutation(48)
    p_profile, _ = _profile(xa[pa], fa[pa], ma[pa], xb[pb], fb[pb], mb[pb], CFG)
    np.testing.assert_allclose(np.asarray(p_profile), np.asarray(base_profile), atol=1e-5)
    b3 = _likelihood(params, xa[pa], fa[pa], ma[pa], xb[pb], fb[pb], mb[pb], CFG)
    np.testing.assert_allclose(float(b3), float(beta), atol=1e-5)
    # Control 1: breaking the geometry (shuffling b's points, features kept) changes beta.
    shuffled = xb[rng.permutation(48)]
    s_profile, _ = _profile(xa, fa, ma, shuffled, fb, mb, CFG)
    assert np.abs(np.asarray(s_profile) - np.asarray(base_profile)).max() > 0.1
    b4 = _likelihood(params, xa, fa, ma, shuffled, fb, mb, CFG)
    assert abs(float(b4) - float(beta)) > 1e-4
    # Control 2: without sorting, a permutation does change the profile.
    unsorted = dataclasses.replace(CFG, sort=False)
    u0, _ = _profile(xa, fa, ma, xb, fb, mb, unsorted)
    u1, _ = _profile(xa[pa], fa[pa], ma[pa], xb[pb], fb[pb], mb[pb], unsorted)
    assert np.abs(np.asarray(u0) - np.asarray(u1)).max() > 0.1


def test_positive_pair_profile_dominates_negative():
    rng = np.random.default_rng(1)
    xa, fa, ma, xb, fb, mb = _clouds(rng, overlap=0.8)
    xn = jnp.asarray(rng.uniform(-20, 20, size=(48, 3)), jnp.float32)
    fn = jnp.asarray(rng.normal(size=(48, 8)), jnp.float32)
    pos, _ = _profile(xa, fa, ma, xb, fb, mb, CFG)
    neg, _ = _profile(xa, fa, ma, xn, fn, mb, CFG)
    assert float(jnp.sum(pos)) > 2 * float(jnp.sum(neg))


def test_masked_points_have_no_effect(params):
    rng = np.random.default_rng(2)
    xa, fa, ma, xb, fb, mb = _clouds(rng)
    beta = _likelihood(params, xa, fa, ma, xb, fb, mb, CFG)
    junk = lambda x, v: x.at[40:].set(v)  # noqa: E731
    beta2 = _likelihood(params, junk(xa, 1e5), junk(fa, -3e3), ma, junk(xb, -7e4), junk(fb, 0.0), mb, CFG)
    assert float(beta2) == float(beta)
    # Control: the same change on unmasked points does matter.
    all_valid = jnp.ones(48, bool)
    b_all = _likelihood(params, xa, fa, all_valid, xb, fb, all_valid, CFG)
    b_all2 = _likelihood(
        params, junk(xa, 1e5), junk(fa, -3e3), all_valid, junk(xb, -7e4), junk(fb, 0.0), all_valid, CFG
    )
    assert float(b_all) != float(b_all2)


def test_jit_matches_eager_and_does_not_recompile(params):
    rng = np.random.default_rng(3)
    args = _clouds(rng)
    eager = gcc.pair_likelihood(params, *args, CFG)
    traces = []

    def counted(p, *a):
        traces.append(1)  # runs once per trace, not per call
        return gcc.pair_likelihood(p, *a, CFG)

    jitted = jax.jit(counted)
    np.testing.assert_allclose(float(jitted(params, *args)), float(eager), rtol=1e-5)
    args2 = _clouds(np.random.default_rng(4))
    jitted(params, *args2)
    assert len(traces) == 1


def test_gradients_finite_also_fully_masked(params):
    rng = np.random.default_rng(5)
    xa, fa, ma, xb, fb, mb = _clouds(rng)

    def loss(p, xa, xb, ma, mb):
        return classifier.pair_logit(p, xa, fa, ma, xb, fb, mb, CFG)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
    for m in (ma, jnp.zeros(48, bool)):
        gp, gxa, gxb = grad(params, xa, xb, m, m)
        leaves = jax.tree_util.tree_leaves(gp) + [gxa, gxb]
        assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    gp, gxa, _ = grad(params, xa, xb, ma, mb)
    assert float(jnp.abs(gxa).sum()) > 0  # the geometry really is differentiated
    assert float(jnp.abs(gp["dense_0"]["kernel"]).sum()) > 0
    # Fully masked pair: the profile is all zeros, so beta comes from the biases alone.
    z = jnp.zeros(48, bool)
    zp, zm = _profile(xa, fa, z, xb, fb, z, CFG)
    assert not np.asarray(zm).any() and np.all(np.asarray(zp) == 0)


def test_vmap_matches_loop(params):
    rng = np.random.default_rng(6)
    pairs = [_clouds(rng) for _ in range(3)]
    stacked = [jnp.stack(x) for x in zip(*pairs)]
    v = jax.vmap(lambda *a: _likelihood(params, *a, CFG))(*stacked)
    loop = [float(_likelihood(params, *p, CFG)) for p in pairs]
    np.testing.assert_allclose(np.asarray(v), loop, rtol=1e-5)


def test_num_corr_smaller_than_cloud_and_best_selection(params):
    rng = np.random.default_rng(7)
    xa, fa, ma, xb, fb, mb = _clouds(rng, n=96, n_valid=90)
    for sel in ("first", "best"):
        cfg = dataclasses.replace(CFG, selection=sel)
        prof, cm = _profile(xa, fa, ma, xb, fb, mb, cfg)
        assert prof.shape == (48,) and bool(np.asarray(cm).all())
    # "best" picks the closest feature matches, which here are the overlap's true matches.
    best, _ = _profile(xa, fa, ma, xb, fb, mb, dataclasses.replace(CFG, selection="best"))
    first, _ = _profile(xa, fa, ma, xb, fb, mb, CFG)
    assert float(best.sum()) > float(first.sum())


def test_config_validation_and_from_config():
    cd = ml_collections.ConfigDict({"num_corr": 64, "d_thr": 0.8, "hidden": [16, 8], "num_iters": 5})
    cfg = gcc.from_config(cd)
    assert cfg == gcc.GCCConfig(num_corr=64, d_thr=0.8, hidden=(16, 8), num_iters=5)
    hash(cfg)
    assert gcc.from_config(None) == gcc.GCCConfig()
    with pytest.raises(ValueError, match="unknown keys"):
        gcc.from_config({"num_cor": 3})
    with pytest.raises(ValueError, match="d_thr"):
        gcc.GCCConfig(d_thr=0.0)
    with pytest.raises(ValueError, match="selection"):
        gcc.GCCConfig(selection="random")
    p = gcc.init_gcc(jax.random.key(0), cfg)
    assert p["dense_0"]["kernel"].shape == (64, 16) and p["dense_2"]["kernel"].shape == (8, 1)


def test_host_tuning_keys_of_older_sections_are_accepted_and_routed():
    # Bundles and config.json files written before GCCTuning carry these keys in their GCC section.
    old = {"num_corr": 64, "hidden": [16], "chunk_size": 8, "block_size": 32, "memory_budget_mb": 64}
    assert gcc.from_config(old) == gcc.GCCConfig(num_corr=64, hidden=(16,))
    assert classifier.tuning_from_config(old) == gcc.GCCTuning(chunk_size=8, block_size=32, memory_budget_mb=64)
    assert classifier.tuning_from_config(None) == gcc.GCCTuning()
    # Control: a key that is neither still fails.
    with pytest.raises(ValueError, match="unknown keys"):
        gcc.from_config({"num_corr": 64, "chunk": 8})
    # The tuning is not part of the config's identity (nor of the jit cache key of the math).
    assert not any(f in ("chunk_size", "block_size", "memory_budget_mb") for f in gcc.GCCConfig.__dataclass_fields__)


def test_bundle_written_with_tuning_keys_in_its_gcc_section_loads(tmp_path):
    import json

    from geoadapt_jax import checkpoints as ck
    from geoadapt_jax.data.preprocess import PreprocessConfig
    from geoadapt_jax.models import ModelConfig, init_model

    mc = ModelConfig.tiny()
    pc, gc = PreprocessConfig.for_dataset("synthetic", num_points=mc.num_points), gcc.GCCConfig(num_corr=64)
    path = ck.save_bundle(tmp_path / "b", mc, pc, init_model(jax.random.key(0), mc), gc, gcc.init_gcc(jax.random.key(1), gc))
    meta_file = tmp_path / "b" / "config.json"
    meta = json.loads(meta_file.read_text())
    assert "chunk_size" not in meta["gcc"]  # new bundles do not save host tuning
    meta["gcc"].update(chunk_size=None, block_size=None, memory_budget_mb=256)  # as written before GCCTuning
    meta_file.write_text(json.dumps(meta))
    assert ck.load_bundle(path).gcc_cfg == gc
