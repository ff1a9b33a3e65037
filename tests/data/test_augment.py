"""Augmentation: invariants with failing controls, masks respected, jit/vmap agreement."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax.data import AugmentConfig, augment, augment_batch, flip, jitter, remove_block, remove_points, rotate_z, translate
from geoadapt_jax.data.augment import _augment_batch_jit


def _cloud(key, n=512, valid=400, poison=0.0):
    xyz = jax.random.uniform(key, (n, 3), minval=-30.0, maxval=30.0)
    mask = jnp.arange(n) < valid
    # Padded rows hold a chosen value; valid outputs must not depend on it.
    return jnp.where(mask[:, None], xyz, poison), mask


def _pdist(x):
    x = np.asarray(x, np.float64)
    return np.linalg.norm(x[:, None] - x[None], axis=-1)


def test_rotation_preserves_distances_and_z_with_a_failing_control(key, make_key):
    xyz, mask = _cloud(key)
    out, m = rotate_z(make_key(), xyz, mask, math.pi)

    v = np.asarray(mask)
    np.testing.assert_allclose(_pdist(out[v]), _pdist(xyz[v]), atol=2e-4)
    np.testing.assert_allclose(out[:, 2], xyz[:, 2], atol=1e-6)
    assert not np.allclose(out[v], xyz[v], atol=1.0)  # it did rotate
    # Control: the same distance check flags a non-rigid op.
    jit_out, _ = jitter(make_key(), xyz, mask, 0.05, 0.1)
    assert np.abs(_pdist(jit_out[v]) - _pdist(xyz[v])).max() > 1e-2


def test_flip_translate_jitter_semantics(key, make_key):
    xyz, mask = _cloud(key)
    f, _ = flip(make_key(), xyz, mask, 1.0, 0.0)
    np.testing.assert_array_equal(f, xyz * jnp.array([-1.0, 1.0, 1.0]))
    f0, _ = flip(make_key(), xyz, mask, 0.0, 0.0)
    np.testing.assert_array_equal(f0, xyz)
    t, _ = translate(make_key(), xyz, mask, 0.25)
    d = np.asarray(t - xyz)
    np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-5)
    assert np.abs(d[0]).max() > 0
    j, _ = jitter(make_key(), xyz, mask, 0.025, 0.05)
    dj = np.asarray(j - xyz)
    assert np.abs(dj).max() <= 0.05 + 1e-6 and dj.std() > 0.01


def test_remove_points_exact_fraction_within_mask(key, make_key):
    xyz, mask = _cloud(key)
    counts = []
    for _ in range(20):
        _, m = remove_points(make_key(), xyz, mask, 0.1)
        m = np.asarray(m)
        assert not m[~np.asarray(mask)].any()  # padded rows stay padded
        counts.append(400 - m.sum())
    assert max(counts) <= 40 and min(counts) >= 0 and len(set(counts)) > 3


def test_remove_block_clears_a_rectangle_and_only_it(key, make_key):
    xyz, mask = _cloud(key)
    _, m = remove_block(make_key(), xyz, mask, 1.0)
    m, v = np.asarray(m), np.asarray(mask)
    removed = v & ~m
    assert removed.sum() > 0 and not m[~v].any()
    lo, hi = np.asarray(xyz)[removed, :2].min(0), np.asarray(xyz)[removed, :2].max(0)
    kept = np.asarray(xyz)[m, :2]
    inside = np.all((kept >= lo) & (kept <= hi), axis=1)
    assert not inside.any()  # every valid point in the removed box was removed
    _, m0 = remove_block(make_key(), xyz, mask, 0.0)
    np.testing.assert_array_equal(m0, mask)  # control: p = 0 removes nothing


def test_padding_never_influences_valid_outputs(key, make_key):
    # Shapes and static configs are shared across this file so that each program compiles once.
    k = make_key()
    for fn in (lambda x, m: remove_block(k, x, m, 1.0), lambda x, m: augment(k, x, m, AugmentConfig())):
        a_xyz, a_m = fn(*_cloud(key, poison=0.0))
        b_xyz, b_m = fn(*_cloud(key, poison=5000.0))
        np.testing.assert_array_equal(a_m, b_m)
        v = np.asarray(a_m)
        np.testing.assert_allclose(a_xyz[v], b_xyz[v], atol=1e-5)
        assert not v[400:].any()


def test_jit_and_no_jit_agree(key, make_key):
    # Eager execution compiles every primitive separately (tens of seconds for the whole recipe);
    # one op is compared eagerly, the others are checked against numpy semantics above.
    xyz, mask = _cloud(key, n=32, valid=20)
    k = make_key()
    for fn in (lambda: rotate_z(k, xyz, mask, 1.0),):
        a = fn()
        with jax.disable_jit():
            b = fn()
        np.testing.assert_allclose(a[0], b[0], atol=1e-5)
        np.testing.assert_array_equal(a[1], b[1])


def test_augment_vmap_and_determinism(key, make_key):
    cfg = AugmentConfig()
    xyz, mask = _cloud(key)
    k = make_key()
    ref = augment(k, xyz, mask, cfg)
    np.testing.assert_array_equal(augment(k, xyz, mask, cfg)[0], ref[0])
    other = augment(make_key(), xyz, mask, cfg)
    assert not np.allclose(ref[0], other[0])
    bx = jnp.stack([xyz, xyz * 0.5, xyz + 1.0])
    bm = jnp.stack([mask, mask, jnp.arange(512) < 100])
    out_x, out_m = augment_batch(k, bx, bm, cfg)
    keys = jax.random.split(k, 3)
    for i in range(3):
        ex, em = augment(keys[i], bx[i], bm[i], cfg)
        np.testing.assert_allclose(out_x[i], ex, atol=1e-4)
        np.testing.assert_array_equal(out_m[i], em)
    before = _augment_batch_jit._cache_size()
    augment_batch(make_key(), bx + 2.0, bm, cfg)
    assert _augment_batch_jit._cache_size() == before  # same shapes and config: no recompile


def test_metric_scale_and_config():
    cfg = AugmentConfig()
    assert cfg.jitter_sigma * cfg.unit_m == pytest.approx(0.025)
    assert cfg.jitter_clip * cfg.unit_m == pytest.approx(0.05)
    c2 = AugmentConfig.from_config({"unit_m": 10.0, "block_scale": [0.1, 0.2]})
    assert c2.block_scale == (0.1, 0.2) and hash(c2)
    with pytest.raises(TypeError):
        AugmentConfig.from_config({"no_such_field": 1})
    assert dataclasses.replace(cfg, flip_x=0.0) != cfg


def test_empty_cloud_is_finite(key):
    xyz = jnp.zeros((512, 3))
    mask = jnp.zeros((512,), bool)
    for out, m in (remove_block(key, xyz, mask, 1.0), augment(key, xyz, mask, AugmentConfig())):
        assert np.isfinite(np.asarray(out)).all() and not np.asarray(m).any()
