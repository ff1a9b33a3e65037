"""The reduced-cloud cache: the same batches with it as without, a key that tells configs and scans
apart, a byte bound, and loaders that read a cached scan's file only once."""

import dataclasses

import jax
import numpy as np
import pytest

from geoadapt_jax.data import PreprocessConfig, ScanDataset, TupleBatcher, iterate_clouds, mine_pairs, preprocess_scan
from geoadapt_jax.data.cache import ReducedCache, active, caching, load_reduced
from geoadapt_jax.data.preprocess import host_finish, host_reduce, preprocess_batch

# tests/data/test_batching.py's config (compiled programs are shared).
CFG = PreprocessConfig(voxel_size=1.0, min_range=1.0, max_range=40.0, num_points=512, capacity=4096, backend="host")


def counting_reader():
    """np.load that lists the paths it read (``reader.paths_read``)."""
    def read(path):
        read.paths_read.append(path)
        return np.load(path)

    read.paths_read = []
    return read


def _cloud(rng, n):
    return np.concatenate([rng.uniform(-30, 30, (n, 3)), np.zeros((n, 1))], 1).astype(np.float32)


@pytest.fixture()
def toy(tmp_path):
    rng = np.random.default_rng(0)
    s = 24
    paths = []
    for i in range(s):
        p = tmp_path / f"{i:03d}.npy"
        np.save(p, _cloud(rng, 900 + 40 * i))
        paths.append(str(p))
    poses = np.tile(np.eye(4), (s, 1, 1))
    poses[:12, 0, 3] = np.arange(12) * 1.0
    poses[12:, 0, 3] = np.arange(12) * 1.0 + 0.3
    return ScanDataset("toy", paths, np.arange(s) * 0.1, np.r_[np.zeros(12), np.ones(12)].astype(int), ("r0", "r1"),
                       counting_reader(), {"train": np.arange(s)}, poses)


def test_reduce_then_finish_is_preprocessing():
    rng = np.random.default_rng(1)
    for n in (0, 300, 3000):  # fewer than num_points after voxels, more, and none at all
        pts = _cloud(rng, n)
        pts[:5] = np.nan if n >= 5 else pts[:5]  # non-finite rows are dropped in both
        for seed in range(3):
            key = jax.random.key(seed)
            want = preprocess_scan(pts, CFG, key)
            got = host_finish(host_reduce(pts, CFG), CFG, key)
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
    # Beyond the capacity the random cap comes first: nothing key-free to keep.
    assert host_reduce(_cloud(rng, CFG.capacity + 1), CFG) is None
    # Control: another key's subsample differs, so the comparison above can fail.
    pts = _cloud(rng, 3000)
    a = host_finish(host_reduce(pts, CFG), CFG, jax.random.key(0))[0]
    b = host_finish(host_reduce(pts, CFG), CFG, jax.random.key(1))[0]
    assert not np.array_equal(a, b)


def test_batches_the_same_with_and_without_cache(toy):
    labels = mine_pairs(toy.positions(), t_pos=3.0, t_neg=10.0)
    b = TupleBatcher(toy, labels, 4, CFG, seed=3)
    plain = [[(np.asarray(x["xyz"]), np.asarray(x["mask"])) for x in b.epoch(e)] for e in range(3)]
    emb_plain = [np.asarray(x["xyz"]) for x in iterate_clouds(toy, np.arange(len(toy)), CFG, 5, seed=2)]
    cache = ReducedCache(1 << 26)
    calls = len(toy.reader.paths_read)
    with caching(cache):
        assert active() is cache
        cached = [[(np.asarray(x["xyz"]), np.asarray(x["mask"])) for x in b.epoch(e)] for e in range(3)]
        emb = [np.asarray(x["xyz"]) for x in iterate_clouds(toy, np.arange(len(toy)), CFG, 5, seed=2)]
    assert active() is None
    for ep_plain, ep_cached in zip(plain, cached):
        for (x0, m0), (x1, m1) in zip(ep_plain, ep_cached):
            np.testing.assert_array_equal(x0, x1)
            np.testing.assert_array_equal(m0, m1)
    for x0, x1 in zip(emb_plain, emb):
        np.testing.assert_array_equal(x0, x1)
    # Every scan was read at most once under the cache, though epochs and the embedding revisit them.
    st = cache.stats()
    assert len(toy.reader.paths_read) - calls == st["misses"] == st["clouds"] <= len(toy)
    assert st["hits"] > st["misses"]
    # Control: the epochs do differ from each other (fresh subsamples), so equality above is not vacuous.
    assert not np.array_equal(plain[0][0][0], plain[1][0][0])


def test_key_tells_configs_apart(toy):
    other = dataclasses.replace(CFG, voxel_size=2.0)
    cache = ReducedCache(1 << 26)
    key = jax.random.key(0)
    with caching(cache):
        s, r = load_reduced(toy, [0, 1], CFG)
        first = preprocess_batch(s, CFG, key, reduced=r)
        s, r = load_reduced(toy, [0, 1], other)
        second = preprocess_batch(s, other, key, reduced=r)
    want = preprocess_batch([toy.load(0), toy.load(1)], other, key)
    np.testing.assert_array_equal(second[0], want[0])
    # Control: a cache that served the first config's clouds would give `first` again (same key).
    assert not np.array_equal(first[0], second[0])
    assert cache.stats()["clouds"] == 4


def test_byte_bound_and_read_only():
    cache = ReducedCache(3 * 100 * 12)  # room for three [100, 3] clouds
    for i in range(5):
        cache.put(i, np.full((100, 3), i, np.float32))
    st = cache.stats()
    assert st["clouds"] == 3 and st["bytes"] == 3600 and st["evicted"] == 2
    assert cache.get(0) is None and cache.get(4) is not None  # least recently used went first
    cache.get(2)
    cache.put(5, np.zeros((100, 3), np.float32))
    assert cache.get(3) is None and cache.get(2) is not None  # 2 was used since, so 3 went
    cache.put(9, np.zeros((1000, 3), np.float32))  # larger than the whole budget: not kept
    assert cache.get(9) is None
    with pytest.raises(ValueError, match="read-only"):
        cache.get(2)[0, 0] = 1.0
    with pytest.raises(ValueError, match="max_bytes"):
        ReducedCache(-1)


def test_uncached_paths(toy):
    # No cache active, or the jax backend: raw scans, no reduced entries.
    s, r = load_reduced(toy, [0, 1], CFG)
    assert r is None and len(s) == 2
    with caching(ReducedCache(1 << 20)):
        s, r = load_reduced(toy, [0], dataclasses.replace(CFG, backend="jax"))
    assert r is None
    with pytest.raises(ValueError, match="host backend"):
        preprocess_batch([toy.load(0)], dataclasses.replace(CFG, backend="jax"), 0, reduced=[None])
    with pytest.raises(ValueError, match="one per scan"):
        preprocess_batch([toy.load(0), toy.load(1)], CFG, 0, reduced=[None])
