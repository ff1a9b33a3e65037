"""Encoder options: NetVLAD and KPConv against float64 numpy oracles, multi-level heads, masking,
permutation invariance (with failing controls), config errors."""

import dataclasses

import jax
import numpy as np
import pytest

from geoadapt_jax.models import ModelConfig, embed, init_model
from geoadapt_jax.models.layers import KPConv, NetVLAD, kernel_points


def _netvlad_oracle(x, mask, w, b, centres):
    """NetVLAD of one cloud in float64: x [S, C], mask [S], assign w [C, K], b [K], centres [K, C]."""
    x = x.astype(np.float64)[mask]
    logits = x @ w.astype(np.float64) + b.astype(np.float64)
    a = np.exp(logits - logits.max(axis=1, keepdims=True))
    a /= a.sum(axis=1, keepdims=True)  # [S', K]
    v = np.stack([(a[:, k:k + 1] * (x - centres[k].astype(np.float64))).sum(axis=0) for k in range(len(centres))])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = v.reshape(-1)
    return v / np.linalg.norm(v)


def test_netvlad_matches_float64_oracle_and_ignores_padding():
    rng = np.random.default_rng(0)
    s, c, k = 40, 8, 5
    x = rng.normal(size=(2, s, c)).astype(np.float32)
    mask = np.ones((2, s), bool)
    mask[1, 25:] = False
    layer = NetVLAD(clusters=k)
    params = layer.init(jax.random.key(0), x, mask)
    out = np.asarray(layer.apply(params, x, mask))
    p = params["params"]
    for i in range(2):
        ref = _netvlad_oracle(x[i], mask[i], np.asarray(p["assign"]["kernel"]), np.asarray(p["assign"]["bias"]),
                              np.asarray(p["centres"]))
        np.testing.assert_allclose(out[i], ref, rtol=1e-4, atol=1e-6)
    # Padded rows hold junk: no effect. Control: the same junk in a valid row changes the output.
    junk = x.copy()
    junk[1, 25:] = 1e3
    np.testing.assert_allclose(np.asarray(layer.apply(params, junk, mask))[1], out[1], rtol=1e-6, atol=1e-7)
    junk_valid = x.copy()
    junk_valid[1, 0] = 1e3
    assert np.abs(np.asarray(layer.apply(params, junk_valid, mask))[1] - out[1]).max() > 1e-3


def _kpconv_oracle(rel, feat, valid, w, b, sigma):
    """KPConv of one neighbourhood in float64: rel [k, 3], feat [k, C], valid [k]; w [P*C, F]."""
    kp = np.asarray(kernel_points(), np.float64)
    rel, feat = rel[valid].astype(np.float64), feat[valid].astype(np.float64)
    y = rel / np.linalg.norm(rel, axis=1).max()
    agg = np.zeros((len(kp), feat.shape[1]))
    for p in range(len(kp)):
        for i in range(len(y)):
            agg[p] += max(0.0, 1.0 - np.linalg.norm(y[i] - kp[p]) / sigma) * feat[i]
    return (agg / len(y)).reshape(-1) @ w.astype(np.float64) + b


def test_kernel_points_layout():
    kp = np.asarray(kernel_points())
    assert kp.shape == (15, 3)
    np.testing.assert_allclose(np.linalg.norm(kp, axis=1), [0.0] + [2 / 3] * 14, atol=1e-6)


def test_kpconv_matches_float64_oracle_and_ignores_padding_and_order():
    rng = np.random.default_rng(3)
    k, c = 12, 5
    rel = rng.normal(size=(1, 2, k, 3)).astype(np.float32)
    feat = rng.normal(size=(1, 2, k, c)).astype(np.float32)
    valid = np.ones((1, 2, k), bool)
    valid[0, 1, 8:] = False
    layer = KPConv(features=7, sigma=0.5)
    params = layer.init(jax.random.key(0), rel, feat, valid)
    out = np.asarray(layer.apply(params, rel, feat, valid))
    w, b = (np.asarray(params["params"]["weights"][n]) for n in ("kernel", "bias"))
    for s in range(2):
        np.testing.assert_allclose(out[0, s], _kpconv_oracle(rel[0, s], feat[0, s], valid[0, s], w, b, 0.5),
                                   rtol=1e-4, atol=1e-5)
    junk_rel, junk_feat = rel.copy(), feat.copy()
    junk_rel[0, 1, 8:], junk_feat[0, 1, 8:] = 1e3, -1e3
    np.testing.assert_allclose(np.asarray(layer.apply(params, junk_rel, junk_feat, valid)), out, rtol=1e-6, atol=1e-6)
    perm = rng.permutation(k)
    np.testing.assert_allclose(np.asarray(layer.apply(params, rel[:, :, perm], feat[:, :, perm], valid[:, :, perm])),
                               out, rtol=1e-5, atol=1e-5)
    # Control: rotating the offsets (not the kernel) changes the output; the kernel is rigid.
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32) @ np.array(
        [[1, 0, 0], [0, 0.6, -0.8], [0, 0.8, 0.6]], np.float32)
    assert np.abs(np.asarray(layer.apply(params, rel @ rot.T, feat, valid)) - out).max() > 1e-3
    none = np.zeros_like(valid)
    assert np.all(np.asarray(layer.apply(params, rel, feat, none)) == 0)


@pytest.mark.parametrize("fields", [dict(global_pool="netvlad", netvlad_clusters=4, netvlad_dim=8),
                                    dict(sa_conv="kpconv"), dict(sa_conv="kpconv", yaw_invariant=True),
                                    dict(global_levels=(0, 1)),
                                    dict(global_levels=(0, -1), global_pool="netvlad", netvlad_clusters=4)])
def test_heads_shapes_padding_and_permutation(fields):
    cfg = dataclasses.replace(ModelConfig.tiny(num_points=64), **fields)
    params = init_model(jax.random.key(1), cfg)
    rng = np.random.default_rng(1)
    xyz = (rng.normal(size=(1, 64, 3)) * [10, 10, 1]).astype(np.float32)
    mask = np.arange(64)[None] < 50
    g = np.asarray(embed(params, cfg, xyz, mask)["global"])
    assert g.shape == (1, cfg.global_dim) and np.all(np.isfinite(g))
    junk = xyz.copy()
    junk[:, 50:] = 1e4
    np.testing.assert_array_equal(np.asarray(embed(params, cfg, junk, mask)["global"]), g)
    perm = rng.permutation(64)
    np.testing.assert_allclose(np.asarray(embed(params, cfg, xyz[:, perm], mask[:, perm])["global"]), g,
                               rtol=1e-4, atol=1e-5)
    moved = xyz.copy()
    moved[0, 3] += [4.0, -3.0, 1.0]
    assert np.abs(np.asarray(embed(params, cfg, moved, mask)["global"]) - g).max() > 1e-5
    if len(cfg.global_levels) > 1:
        names = set(params["global_head"])
        assert {"mlp_l0", "mlp_l1", "projection"} <= names


def test_default_head_keeps_its_parameter_names():
    """Bundles written before the head options load unchanged: the default head's parameters
    are still global_head/{mlp, gem} (no projection)."""
    params = init_model(jax.random.key(0), ModelConfig.tiny())
    assert set(params["global_head"]) == {"mlp", "gem"}


@pytest.mark.parametrize("fields, match", [(dict(global_pool="vlad"), "global_pool"),
                                           (dict(global_levels=(2,)), "global_levels"),
                                           (dict(global_levels=(1, -1)), "twice"),
                                           (dict(global_levels=()), "global_levels"),
                                           (dict(sa_conv="kp"), "sa_conv"),
                                           (dict(compute_dtype="float16"), "compute_dtype")])
def test_bad_head_config(fields, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(ModelConfig.tiny(), **fields)


# Slow: two whole-suite runs in one process crashed later inside an XLA compilation of an
# unrelated float32 train step once this bfloat16 test ran before it (alone, both pass); kept out
# of the fast suite until that is understood.
@pytest.mark.slow
@pytest.mark.parametrize("fields", [dict(), dict(sa_conv="kpconv"), dict(global_levels=(0, 1), global_pool="netvlad",
                                                                       netvlad_clusters=4)])
def test_bfloat16_point_mlps_close_to_float32_control_not_equal(fields):
    # Mixed precision: the same float32 parameters, the point MLPs computed in bfloat16. The
    # outputs stay float32, near the float32 model's (bfloat16 keeps 8 bits of mantissa), padding
    # still cannot leak in; control: they are not the float32 outputs, so bfloat16 really ran.
    cfg32 = dataclasses.replace(ModelConfig.tiny(num_points=64), **fields)
    cfg16 = dataclasses.replace(cfg32, compute_dtype="bfloat16")
    params = init_model(jax.random.key(1), cfg32)
    assert all(x.dtype == np.float32 for x in jax.tree.leaves(init_model(jax.random.key(1), cfg16)))
    rng = np.random.default_rng(3)
    xyz = (rng.normal(size=(2, 64, 3)) * [10, 10, 1]).astype(np.float32)
    mask = np.arange(64)[None].repeat(2, 0) < np.array([[50], [64]])
    o32, o16 = embed(params, cfg32, xyz, mask), embed(params, cfg16, xyz, mask)
    for key in ("global", "local"):
        a, b = np.asarray(o32[key]), np.asarray(o16[key])
        assert b.dtype == np.float32 and np.all(np.isfinite(b))
        rel = np.linalg.norm(b - a) / np.linalg.norm(a)
        assert 0 < rel < 0.05, (key, rel)
    junk = xyz.copy()
    junk[0, 50:] = 1e4
    np.testing.assert_array_equal(np.asarray(embed(params, cfg16, junk, mask)["global"]), np.asarray(o16["global"]))
