"""Preprocessing against a float64 numpy oracle (range crop + voxel centroids), compile counts."""

import dataclasses

import jax
import numpy as np
import pytest
from scipy.spatial import cKDTree

from geoadapt_jax.data import PreprocessConfig, preprocess_batch, preprocess_scan
from geoadapt_jax.data.preprocess import _batch_program, _one, _program

SMALL = PreprocessConfig(voxel_size=1.0, min_range=1.0, max_range=40.0, num_points=512, capacity=4096, backend="jax")
SMALL_HOST = dataclasses.replace(SMALL, backend="host")


def _scan(rng, n):
    xyz = rng.uniform(-50, 50, (n, 3)).astype(np.float32)
    return np.concatenate([xyz, rng.uniform(0, 1, (n, 1)).astype(np.float32)], axis=1)


def _oracle(points, cfg):
    """float64: 3-D range crop, then one centroid per occupied voxel."""
    p = points[:, :3].astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    p = p[(r >= cfg.min_range) & (r <= cfg.max_range)]
    keys = np.floor(p / cfg.voxel_size).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    sums = np.zeros((inv.max() + 1, 3))
    np.add.at(sums, inv.ravel(), p)
    return sums / np.bincount(inv.ravel())[:, None]


def test_matches_oracle_when_all_voxels_fit():
    rng = np.random.default_rng(0)
    pts = _scan(rng, 600)
    cents = _oracle(pts, SMALL)
    xyz, mask = preprocess_scan(pts, SMALL, 0)
    xyz, mask = np.asarray(xyz), np.asarray(mask)
    assert mask.sum() == len(cents) < SMALL.num_points
    d, _ = cKDTree(cents).query(xyz[mask])
    assert d.max() < 1e-4
    assert not xyz[~mask].any()


def test_subsamples_distinct_voxels_when_too_many(make_key):
    rng = np.random.default_rng(1)
    pts = _scan(rng, 4000)
    cents = _oracle(pts, SMALL)
    assert len(cents) > 800
    xyz, mask = preprocess_scan(pts, SMALL, make_key())
    xyz = np.asarray(xyz)
    assert np.asarray(mask).all()
    d, idx = cKDTree(cents).query(xyz)
    assert d.max() < 1e-4 and len(set(idx)) == SMALL.num_points  # distinct voxel centroids
    other, _ = preprocess_scan(pts, SMALL, make_key())
    assert not np.allclose(other, xyz)  # the key picks the subset


def test_one_compilation_for_many_scan_sizes():
    rng = np.random.default_rng(2)
    prog = _program(SMALL)
    for n in (10, 999, 4096, 5000, 7777):  # two overflow the capacity
        xyz, mask = preprocess_scan(_scan(rng, n), SMALL, n)
        assert xyz.shape == (512, 3) and mask.shape == (512,)
    assert prog._cache_size() == 1
    # Control: the counter does see a new compilation when the buffer shape changes.
    prog(jax.random.key(0), np.zeros((8, 3), np.float32), np.ones(8, bool))
    assert prog._cache_size() == 2


def test_nonfinite_rows_are_dropped_before_jit():
    rng = np.random.default_rng(3)
    pts = _scan(rng, 500)
    bad = pts.copy()
    bad[::7, 1] = np.nan
    bad[3, 0] = np.inf
    clean = bad[np.isfinite(bad).all(1)]
    a = preprocess_scan(bad, SMALL, 5)
    b = preprocess_scan(clean, SMALL, 5)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_overflow_is_deterministic_per_key():
    rng = np.random.default_rng(4)
    pts = _scan(rng, 9000)  # > capacity: host subsample derived from the key
    a = preprocess_scan(pts, SMALL, 11)
    b = preprocess_scan(pts, SMALL, 11)
    c = preprocess_scan(pts, SMALL, 12)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])


def test_batch_equals_single_and_jit_equals_eager(key):
    rng = np.random.default_rng(5)
    scans = [_scan(rng, n) for n in (300, 2000, 50)]
    ids = [7, 3, 1000]
    bx, bm = preprocess_batch(scans, SMALL, key, ids=ids)
    for i, s in enumerate(scans):
        x, m = preprocess_scan(s, SMALL, jax.random.fold_in(key, ids[i]))
        np.testing.assert_array_equal(bx[i], x)
        np.testing.assert_array_equal(bm[i], m)
    prog = _batch_program(SMALL)
    n = prog._cache_size()  # other test files may have compiled other batch sizes already
    preprocess_batch(scans[::-1], SMALL, jax.random.fold_in(key, 1))
    assert prog._cache_size() == n
    # Eagerly (no jit) on a small buffer, against the jitted program of the same config.
    tiny = PreprocessConfig(voxel_size=1.0, min_range=1.0, max_range=40.0, num_points=16, capacity=32)
    from geoadapt_jax.data.preprocess import pad_raw

    p, m, _ = pad_raw(scans[2][:30], 32)
    j = _program(tiny)(key, p, m)
    with jax.disable_jit():
        e = _one(tiny, key, p, m)
    np.testing.assert_allclose(j[0], e[0], atol=1e-5)
    np.testing.assert_array_equal(j[1], e[1])


def test_real_kitti_scan(real_data):
    io = pytest.importorskip("geoadapt_jax.io")
    pts = io.read_kitti_bin(real_data / "kitti/sequences/00/velodyne/000000.bin")
    cfg = PreprocessConfig.for_dataset("kitti", voxel_size=0.5, num_points=4096)
    cents = _oracle(pts, cfg)
    xyz, mask = preprocess_scan(pts, cfg, 0)
    xyz = np.asarray(xyz)
    assert np.asarray(mask).all()  # far more than 4096 voxels of 0.5 m in a KITTI scan
    d, _ = cKDTree(cents).query(xyz)
    # float32 voxel keys may put a boundary point in the neighbouring voxel: allow a few.
    assert np.mean(d < 1e-3) > 0.99
    r = np.linalg.norm(xyz, axis=1)
    assert r.min() >= 1.0 - 1e-3 and r.max() <= 80.0 + 1e-3
    assert np.median(xyz[:, 2]) < 0.0  # mostly ground / near-ground returns below the sensor


def test_presets_and_bad_input():
    wp = PreprocessConfig.for_dataset("Wild-Places")
    assert (wp.voxel_size, wp.min_range, wp.max_range) == (0.5, 0.1, 180.0)
    assert PreprocessConfig.for_dataset("synthetic_forest_vlp16").num_points == 1024
    assert PreprocessConfig.from_config({"preset": "kitti", "num_points": 64}).num_points == 64
    with pytest.raises(KeyError, match="no preprocessing preset"):
        PreprocessConfig.for_dataset("oxford")
    with pytest.raises(NotImplementedError, match="intensity"):
        PreprocessConfig(use_intensity=True)
    with pytest.raises(ValueError, match="min_range < max_range"):
        PreprocessConfig(min_range=10.0, max_range=5.0)
    with pytest.raises(ValueError, match=r"\[n, 3\|4\]"):
        preprocess_scan(np.zeros((10, 2), np.float32), SMALL)


@pytest.mark.parametrize("n", [600, 4000, 6000])
def test_host_backend_matches_oracle_and_jax_voxels(n, key):
    """The numpy path gives the float64 oracle's voxels (all of them when they fit, a subset of
    distinct ones otherwise) and the same voxel set as the jitted path."""
    rng = np.random.default_rng(n)
    pts = _scan(rng, n)
    cents = _oracle(pts[: SMALL.capacity] if n <= SMALL.capacity else pts, SMALL)
    xh, mh = preprocess_scan(pts, SMALL_HOST, key)
    assert isinstance(xh, np.ndarray) and xh.shape == (512, 3)
    d, idx = cKDTree(cents).query(xh[mh])
    if n <= SMALL.capacity:
        assert d.max() < 1e-4
        assert mh.sum() == min(len(cents), 512) and len(set(idx)) == mh.sum()
    assert not xh[~mh].any()
    # Same voxels as the jitted op when nothing is subsampled.
    big = dataclasses.replace(SMALL, num_points=4096)
    if n <= big.capacity:
        xj, mj = preprocess_scan(pts, big, key)
        xh2, mh2 = preprocess_scan(pts, dataclasses.replace(big, backend="host"), key)
        xj, mj = np.asarray(xj), np.asarray(mj)
        assert mj.sum() == mh2.sum()
        np.testing.assert_allclose(xh2[mh2], xj[mj], atol=1e-4)
    # Deterministic per key; another key picks another subset when there is one to pick.
    again, _ = preprocess_scan(pts, SMALL_HOST, key)
    np.testing.assert_array_equal(again, xh)
    if len(cents) > 512:
        other, _ = preprocess_scan(pts, SMALL_HOST, jax.random.fold_in(key, 1))
        assert not np.allclose(other, xh)


def test_host_batch_equals_single(key):
    rng = np.random.default_rng(9)
    scans = [_scan(rng, n) for n in (50, 700, 5000)]
    xb, mb = preprocess_batch(scans, SMALL_HOST, key, ids=[4, 5, 6])
    for i, s in enumerate(scans):
        x1, m1 = preprocess_scan(s, SMALL_HOST, jax.random.fold_in(key, 4 + i))
        np.testing.assert_array_equal(xb[i], x1)
        np.testing.assert_array_equal(mb[i], m1)
