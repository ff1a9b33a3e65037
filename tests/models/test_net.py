"""PlaceRecognitionNet: masking, permutation invariance (with failing controls), GeM, jit cache."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax.models import ModelConfig, PlaceRecognitionNet, embed, init_model
from geoadapt_jax.models.layers import GeM

# local_normalize on to exercise that path (the default is off).
CFG = dataclasses.replace(ModelConfig.tiny(num_points=96), local_normalize=True)


def _cloud(rng, n_valid, n=CFG.num_points):
    xyz = np.zeros((n, 3), np.float32)
    xyz[:n_valid] = rng.normal(size=(n_valid, 3)).astype(np.float32) * np.array([10, 10, 1], np.float32)
    mask = np.arange(n) < n_valid
    return xyz, mask


@pytest.fixture(scope="module")
def params():
    return init_model(jax.random.key(0), CFG)


def test_shapes_and_padded_rows_zero(params):
    rng = np.random.default_rng(0)
    xyz, mask = _cloud(rng, 70)
    out = embed(params, CFG, xyz[None], mask[None])
    assert out["global"].shape == (1, CFG.global_dim)
    assert out["local"].shape == (1, CFG.num_points, CFG.local_dim)
    assert np.all(np.asarray(out["local"])[0, ~mask] == 0)
    norms = np.linalg.norm(np.asarray(out["local"])[0, mask], axis=-1)
    np.testing.assert_allclose(norms, 1.0, rtol=1e-4)


def test_padded_values_never_matter_control_real_point_does(params):
    rng = np.random.default_rng(1)
    xyz, mask = _cloud(rng, 60)
    base = embed(params, CFG, xyz[None], mask[None])
    junk = xyz.copy()
    junk[~mask] = rng.normal(size=(int((~mask).sum()), 3)) * 1e4  # far away, huge values
    out = embed(params, CFG, junk[None], mask[None])
    np.testing.assert_array_equal(np.asarray(out["global"]), np.asarray(base["global"]))
    np.testing.assert_array_equal(np.asarray(out["local"]), np.asarray(base["local"]))
    moved = xyz.copy()
    moved[5] += np.array([3.0, -2.0, 0.5], np.float32)
    ctl = embed(params, CFG, moved[None], mask[None])
    assert np.abs(np.asarray(ctl["global"]) - np.asarray(base["global"])).max() > 1e-4


def test_permutation_invariance_with_control(params):
    rng = np.random.default_rng(2)
    xyz, mask = _cloud(rng, 80)
    perm = rng.permutation(CFG.num_points)  # mixes padded and real rows too
    a = embed(params, CFG, xyz[None], mask[None])
    b = embed(params, CFG, xyz[perm][None], mask[perm][None])
    np.testing.assert_allclose(np.asarray(b["global"]), np.asarray(a["global"]), rtol=1e-5, atol=1e-6)
    # Local features are equivariant: row i of the permuted cloud is row perm[i] of the original.
    np.testing.assert_allclose(np.asarray(b["local"])[0], np.asarray(a["local"])[0, perm], rtol=1e-4, atol=1e-5)
    # Control: plain FPS from the first row (what canonical_fps replaces) is order-dependent,
    # so the canonical start is what the invariance above rests on.
    from geoadapt_jax import ops

    first_a = set(np.asarray(ops.farthest_point_sampling(xyz, mask, 16)[0]).tolist())
    first_b = set(perm[np.asarray(ops.farthest_point_sampling(xyz[perm], mask[perm], 16)[0])].tolist())
    assert first_a != first_b


def test_batch_rows_independent(params):
    rng = np.random.default_rng(3)
    c1, m1 = _cloud(rng, 90)
    c2, m2 = _cloud(rng, 40)
    both = embed(params, CFG, np.stack([c1, c2]), np.stack([m1, m2]))
    one = embed(params, CFG, c2[None], m2[None])
    np.testing.assert_allclose(np.asarray(both["global"][1]), np.asarray(one["global"][0]), rtol=1e-5, atol=1e-6)


def test_empty_and_tiny_clouds_finite(params):
    rng = np.random.default_rng(4)
    for n_valid in (0, 1, 5):
        xyz, mask = _cloud(rng, n_valid)
        out = embed(params, CFG, xyz[None], mask[None])
        assert np.all(np.isfinite(np.asarray(out["global"])))
        assert np.all(np.isfinite(np.asarray(out["local"])))


def test_jit_matches_nojit_and_no_recompile(params):
    rng = np.random.default_rng(5)
    xyz, mask = _cloud(rng, 64)
    net = PlaceRecognitionNet(CFG)
    eager = net.apply({"params": params}, jnp.asarray(xyz[None]), jnp.asarray(mask[None]))
    jitted = embed(params, CFG, xyz[None], mask[None])
    np.testing.assert_allclose(np.asarray(jitted["global"]), np.asarray(eager["global"]), rtol=1e-5, atol=1e-6)
    n0 = embed._cache_size()
    xyz2, mask2 = _cloud(rng, 33)
    embed(params, CFG, xyz2[None], mask2[None])
    assert embed._cache_size() == n0


def test_gem_matches_numpy_and_grad_p():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(2, 7, 4)).astype(np.float32)
    mask = np.array([[1, 1, 0, 1, 1, 0, 1], [0, 0, 1, 0, 0, 0, 0]], bool)
    gem = GeM(p_init=3.0, eps=1e-6)
    v = gem.init(jax.random.key(0), x, mask)
    got = np.asarray(gem.apply(v, x, mask))
    xc = np.maximum(x.astype(np.float64), 1e-6)
    want = np.stack([np.mean(xc[b][mask[b]] ** 3, axis=0) ** (1 / 3) for b in range(2)])
    np.testing.assert_allclose(got, want, rtol=1e-4)
    g = jax.grad(lambda vv: gem.apply(vv, x, mask).sum())(v)
    assert np.isfinite(float(g["params"]["p"][0])) and float(g["params"]["p"][0]) != 0.0


def test_ball_query_config_and_bad_inputs():
    cfg = dataclasses.replace(CFG, sa_radius=(3.0, 8.0))
    p = init_model(jax.random.key(1), cfg)
    xyz, mask = _cloud(np.random.default_rng(7), 50)
    out = embed(p, cfg, xyz[None], mask[None])
    assert np.all(np.isfinite(np.asarray(out["global"])))
    with pytest.raises(ValueError, match="one entry per level"):
        ModelConfig(sa_centres=(8,), sa_k=(4, 4))
    with pytest.raises(ValueError, match="expected xyz"):
        embed(p, cfg, xyz, mask)
    with pytest.raises(ValueError, match="unknown fields"):
        ModelConfig.from_config({"num_point": 3})
    assert ModelConfig.from_config({"sa_mlps": [[4], [8]], "fp_mlps": [[4], [4]]}).sa_mlps == ((4,), (8,))


@pytest.mark.parametrize("projection", [False, True])
def test_yaw_invariant_model_is_invariant_to_rotation_about_z(projection):
    """With yaw_invariant=True every output is unchanged by rotating the cloud about the sensor's
    z axis (float32 rounding only); the default model is not (control)."""
    base = dataclasses.replace(ModelConfig.tiny(num_points=128), global_projection=projection)
    rng = np.random.default_rng(3)
    xyz = (rng.normal(size=(2, 128, 3)) * np.array([15.0, 15.0, 2.0])).astype(np.float32)
    mask = np.ones((2, 128), bool)
    mask[1, 100:] = False
    a = 2.3
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], np.float32)
    for inv, expect_equal in ((True, True), (False, False)):
        cfg = dataclasses.replace(base, yaw_invariant=inv)
        p = init_model(jax.random.key(1), cfg)
        o1 = embed(p, cfg, jnp.asarray(xyz), jnp.asarray(mask))
        o2 = embed(p, cfg, jnp.asarray(xyz @ rot.T), jnp.asarray(mask))
        g_diff = float(jnp.max(jnp.abs(o1["global"] - o2["global"])))
        scale = float(jnp.max(jnp.abs(o1["global"])))
        if expect_equal:
            assert g_diff <= 1e-4 * max(scale, 1.0)
            np.testing.assert_allclose(np.asarray(o1["local"])[mask], np.asarray(o2["local"])[mask], atol=1e-4)
        else:
            assert g_diff > 1e-3 * scale


@pytest.mark.parametrize("cfg", [CFG, dataclasses.replace(CFG, global_levels=(0, 1), global_pool="netvlad")],
                         ids=["gem", "multiscale_netvlad"])
def test_jitted_init_equals_eager_init_control_other_key(cfg):
    # init_model is jitted (one compilation instead of one per operation); the parameters must be
    # those the eager init gives, bit for bit, or every trained number of the project would move.
    key = jax.random.key(3)
    jitted = jax.tree.leaves(init_model(key, cfg))
    eager = jax.tree.leaves(init_model.__wrapped__(key, cfg))
    assert len(jitted) == len(eager) > 0
    for a, b in zip(jitted, eager):
        assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b))
    other = jax.tree.leaves(init_model(jax.random.key(4), cfg))
    assert not all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(jitted, other))
