"""voxel_downsample / range_crop / sample_or_pad / pad_points against float64 numpy oracles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax import ops
from geoadapt_jax.ops import voxel as voxel_mod


def _voxel_oracle(xyz, voxel_size):
    """float64 per-voxel centroids, rows in lexicographic voxel-key order (np.unique)."""
    keys = np.floor(xyz.astype(np.float64) / voxel_size).astype(np.int64)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    sums = np.zeros((len(uniq), 3))
    np.add.at(sums, inv, xyz.astype(np.float64))
    counts = np.bincount(inv, minlength=len(uniq))
    return sums / counts[:, None]


def _cloud(rng, n, extent=20.0):
    # Snap to a 1/64 m lattice offset from voxel borders so float32 and float64 floor agree.
    pts = rng.uniform(-extent, extent, size=(n, 3))
    return (np.round(pts * 64) / 64 + 1 / 256).astype(np.float32)


@pytest.mark.parametrize("voxel_size", [0.5, 2.0])
def test_voxel_centroids_match_numpy(voxel_size):
    rng = np.random.default_rng(0)
    n_valid, n = 3000, 4096
    xyz = np.zeros((n, 3), np.float32)
    xyz[:n_valid] = _cloud(rng, n_valid, extent=10.0)
    # Control: padded rows sit on top of real points (and at a new voxel); they must not count.
    xyz[n_valid:] = np.array([100.0, 100.0, 100.0], np.float32)
    xyz[n_valid::2] = xyz[0]
    mask = np.arange(n) < n_valid
    perm = rng.permutation(n)
    out, out_mask = ops.voxel_downsample(xyz[perm], mask[perm], voxel_size)
    want = _voxel_oracle(xyz[:n_valid], voxel_size)
    out, out_mask = np.asarray(out), np.asarray(out_mask)
    assert out_mask.sum() == len(want)
    assert out_mask[: len(want)].all() and not out_mask[len(want):].any()
    np.testing.assert_allclose(out[: len(want)], want, atol=2e-5)
    assert np.all(out[len(want):] == 0)
    # Failing control: counting the padded rows changes the centroids.
    wrong = _voxel_oracle(xyz, voxel_size)
    assert len(wrong) != len(want) or not np.allclose(wrong, want, atol=2e-5)


def test_voxel_far_from_origin_precise_and_permutation_invariant():
    rng = np.random.default_rng(1)
    xyz = (_cloud(rng, 2000, extent=2.0) + np.float32(5000.0)).astype(np.float32)
    mask = np.ones(2000, bool)
    out1, m1 = ops.voxel_downsample(xyz, mask, 0.25)
    p = rng.permutation(2000)
    out2, m2 = ops.voxel_downsample(xyz[p], mask[p], 0.25)
    np.testing.assert_array_equal(np.asarray(m1), np.asarray(m2))
    # Offsets from the voxel corner keep precision at 5 km (float32 ulp there is ~5e-4 m).
    want = _voxel_oracle(xyz, 0.25)
    np.testing.assert_allclose(np.asarray(out1)[: len(want)], want, atol=1.5e-3, rtol=0)
    np.testing.assert_allclose(np.asarray(out1), np.asarray(out2), atol=1e-3)


def test_voxel_key_clamp_and_bad_inputs():
    xyz = np.array([[0.05, 0.05, 0.05], [0.06, 0.06, 0.06], [1e9, 0, 0], [1.1e9, 0, 0]], np.float32)
    out, m = ops.voxel_downsample(xyz, np.ones(4, bool), 0.1)
    # Both points beyond the supported extent land in one clamped edge voxel (no int32 wrap).
    assert int(np.asarray(m).sum()) == 2
    np.testing.assert_allclose(np.asarray(out)[0], [0.055, 0.055, 0.055], atol=1e-6)
    with pytest.raises(ValueError, match="voxel_size must be > 0"):
        ops.voxel_downsample(xyz, np.ones(4, bool), 0.0)
    with pytest.raises(ValueError, match=r"xyz must be \[N, 3\]"):
        ops.voxel_downsample(xyz[:, :2], np.ones(4, bool), 0.1)
    with pytest.raises(ValueError, match="mask must be"):
        ops.voxel_downsample(xyz, np.ones(3, bool), 0.1)


def test_voxel_all_masked():
    rng = np.random.default_rng(2)
    xyz = _cloud(rng, 512)
    out, m = ops.voxel_downsample(xyz, np.zeros(512, bool), 0.5)
    assert not np.asarray(m).any() and np.all(np.asarray(out) == 0)


@pytest.mark.slow  # compiles the non-default associative-scan reduction (slow to compile)
def test_voxel_reduce_variants_agree():
    rng = np.random.default_rng(2)
    xyz = _cloud(rng, 512)
    out, m = ops.voxel_downsample(xyz, np.zeros(512, bool), 0.5)
    assert not np.asarray(m).any() and np.all(np.asarray(out) == 0)
    mask = rng.random(512) < 0.7
    a = voxel_mod.voxel_downsample_unchecked(jnp.asarray(xyz), jnp.asarray(mask), 1.0, reduce="scan")
    b = voxel_mod.voxel_downsample_unchecked(jnp.asarray(xyz), jnp.asarray(mask), 1.0, reduce="segment")
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), atol=1e-5)


def test_voxel_jit_nojit_agree_and_no_recompile():
    rng = np.random.default_rng(3)
    xyz, mask = _cloud(rng, 128, extent=3.0), rng.random(128) < 0.8
    f = jax.jit(ops.voxel_downsample)
    a = f(xyz, mask, 0.5)
    with jax.disable_jit():
        b = ops.voxel_downsample(xyz, mask, 0.5)
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), atol=1e-6)
    # New data and a new voxel size, same shapes: no new compilation.
    f(_cloud(rng, 128), rng.random(128) < 0.5, 0.7)
    assert f._cache_size() == 1
    before = voxel_mod._voxel_downsample._cache_size()
    ops.voxel_downsample(_cloud(rng, 128), mask, 0.3)
    ops.voxel_downsample(_cloud(rng, 128), mask, 0.9)
    assert voxel_mod._voxel_downsample._cache_size() - before <= 1


def test_range_crop_3d():
    xyz = np.array([[0.5, 0, 0], [3, 4, 0], [3, 0, 4], [0, 0, 10], [60, 80, 0], [1, 1, 1]], np.float32)
    mask = np.array([True, True, True, True, True, False])
    got = np.asarray(ops.range_crop(xyz, mask, 1.0, 99.0))
    want = mask & (np.linalg.norm(xyz, axis=1) >= 1.0) & (np.linalg.norm(xyz, axis=1) <= 99.0)
    np.testing.assert_array_equal(got, want)
    # 3-D, not horizontal: (0, 0, 10) has horizontal range 0 but 3-D range 10.
    assert got[3]
    assert not got[4]  # range 100 > 99
    batched = np.asarray(jax.jit(ops.range_crop)(np.stack([xyz, xyz]), np.stack([mask, ~mask]), 1.0, 99.0))
    np.testing.assert_array_equal(batched[0], want)


def test_sample_or_pad_subset_uniform_and_deterministic(make_key):
    m, n = 200, 50
    feats = np.arange(m * 2, dtype=np.float32).reshape(m, 2) + 1
    mask = np.zeros(m, bool)
    mask[::2] = True  # 100 valid rows
    k1 = make_key()
    out, om = ops.sample_or_pad(k1, feats, mask, n)
    out, om = np.asarray(out), np.asarray(om)
    assert om.all()
    rows = (out[:, 0] - 1).astype(int) // 2
    assert len(set(rows)) == n and mask[rows].all()  # without replacement, never a padded row
    assert np.all(np.diff(rows) > 0)  # input order kept
    out2, _ = ops.sample_or_pad(k1, feats, mask, n)
    np.testing.assert_array_equal(out, np.asarray(out2))
    out3, _ = ops.sample_or_pad(make_key(), feats, mask, n)
    assert not np.array_equal(out, np.asarray(out3))
    # Uniformity: each valid row is chosen with probability n / 100 = 0.5.
    keys = jax.random.split(make_key(), 400)
    sel = jax.vmap(lambda k: ops.sample_or_pad(k, feats, mask, n)[0][:, 0])(keys)
    counts = np.bincount(((np.asarray(sel) - 1) // 2).astype(int).ravel(), minlength=m)
    freq = counts[::2] / 400
    assert counts[1::2].sum() == 0
    assert abs(freq.mean() - 0.5) < 1e-6 and np.all(np.abs(freq - 0.5) < 0.12)


def test_sample_or_pad_pads_when_few(key):
    xyz = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    mask = np.array([1, 0, 1, 1, 0, 0, 1, 1, 1, 0], bool)
    out, om = ops.sample_or_pad(key, xyz, mask, 16)
    out, om = np.asarray(out), np.asarray(om)
    np.testing.assert_array_equal(om, np.arange(16) < 6)
    np.testing.assert_array_equal(out[:6], xyz[mask])
    assert np.all(out[6:] == 0)
    f = jax.jit(ops.sample_or_pad, static_argnames="num_points")
    f(key, xyz, mask, 16)
    f(jax.random.fold_in(key, 1), xyz * 2, ~mask, 16)
    assert f._cache_size() == 1
    with pytest.raises(ValueError, match="num_points must be >= 1"):
        ops.sample_or_pad(key, xyz, mask, 0)


def test_pad_points_host():
    pts = np.arange(40, dtype=np.float32).reshape(10, 4)
    padded, mask, dropped = ops.pad_points(pts, 16)
    assert padded.shape == (16, 4) and padded.dtype == np.float32 and dropped == 0
    np.testing.assert_array_equal(padded[:10], pts)
    assert np.all(padded[10:] == 0) and mask.sum() == 10
    sub, mask, dropped = ops.pad_points(pts, 4, rng=np.random.default_rng(5))
    assert dropped == 6 and mask.all()
    rows = sub[:, 0].astype(int) // 4
    assert len(set(rows)) == 4 and np.all(np.diff(rows) > 0)
    again, _, _ = ops.pad_points(pts, 4, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(sub, again)
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        ops.pad_points(pts, 0)
    with pytest.raises(ValueError, match=r"points must be \[n, C\]"):
        ops.pad_points(pts.ravel(), 4)
