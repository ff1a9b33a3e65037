"""A bounded in-memory cache of the deterministic part of preprocessing, shared by every loader.

Host preprocessing is two steps (``data.preprocess``): ``host_reduce`` (finite points, range crop,
voxel grid; a pure function of the scan) and ``host_finish`` (the random subsample to num_points,
a function of the key). Training draws a new subsample of a scan every time it comes round, but
the reduced cloud is the same, and computing it is most of the loading cost (about 4 ms of a
27k-point scan's 4.5 ms at 0.5 m voxels here). ``ReducedCache`` keeps reduced clouds, least
recently used out first, up to a byte budget; with it a loader returns exactly what it returns
without it (tests/data/test_preprocess_cache.py), faster from a scan's second visit on.

    with caching(ReducedCache(max_bytes=1 << 30)):   # what experiments.run does
        ...  # TupleBatcher, iterate_clouds and embed_clouds read through the cache

A scan is identified by its dataset's reader and file path, plus the preprocessing fields that
``host_reduce`` reads: files are assumed not to change while the cache lives (it lives for one
process). Scans beyond the capacity, datasets without file paths and the jax backend are not
cached. Thread-safe: the loaders run on background threads.
"""

from __future__ import annotations

import collections
import contextlib
import threading
from typing import Iterator, Sequence

import numpy as np

from geoadapt_jax.data.preprocess import PreprocessConfig, host_reduce

__all__ = ["ReducedCache", "active", "caching", "load_reduced"]


class ReducedCache:
    """LRU of reduced clouds ([m, 3] float32, read-only), at most ``max_bytes`` of them in all.

    ``stats()``: {"clouds", "bytes", "hits", "misses", "evicted"}.
    """

    def __init__(self, max_bytes: int):
        if int(max_bytes) < 0:
            raise ValueError(f"ReducedCache: max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self._items: collections.OrderedDict = collections.OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = self.evicted = 0

    def get(self, key):
        with self._lock:
            arr = self._items.get(key)
            if arr is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return arr

    def put(self, key, arr: np.ndarray) -> None:
        arr = np.asarray(arr, np.float32)
        if arr.nbytes > self.max_bytes:
            return
        arr.setflags(write=False)  # shared between callers: nobody may change it in place
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= old.nbytes
            self._items[key] = arr
            self._bytes += arr.nbytes
            while self._bytes > self.max_bytes:
                _, out = self._items.popitem(last=False)
                self._bytes -= out.nbytes
                self.evicted += 1

    def stats(self) -> dict:
        with self._lock:
            return {"clouds": len(self._items), "bytes": self._bytes, "hits": self.hits, "misses": self.misses,
                    "evicted": self.evicted}


_active: ReducedCache | None = None
_active_lock = threading.Lock()


def active() -> ReducedCache | None:
    """The cache loaders read through now (None: none)."""
    return _active


@contextlib.contextmanager
def caching(cache: ReducedCache | None) -> Iterator[ReducedCache | None]:
    """Makes ``cache`` the one every loader of this process reads through, for the block (None:
    none); the previous one is restored after it. Process-wide rather than per thread, because
    the loaders run on prefetch threads."""
    global _active
    with _active_lock:
        prev, _active = _active, cache
    try:
        yield cache
    finally:
        with _active_lock:
            _active = prev


def _key(dataset, i: int, cfg: PreprocessConfig):
    return (dataset.reader, dataset.paths[int(i)], float(cfg.min_range), float(cfg.max_range), float(cfg.voxel_size),
            int(cfg.capacity))


def load_reduced(dataset, rows: Sequence[int], cfg: PreprocessConfig,
                 cache: ReducedCache | None = None) -> tuple[list, list | None]:
    """(scans, reduced) for `preprocess_batch(scans, cfg, key, ids, reduced=reduced)`.

    Without a cache (``cache`` None and none active), or for a dataset without ``paths`` and
    ``reader`` or a non-host backend: the raw scans and None. With one: each row's reduced cloud
    from the cache, or read and reduced now and kept; the scans of cached rows are not read (None
    in `scans`); a scan beyond the capacity is returned raw, its `reduced` entry None.
    """
    cache = active() if cache is None else cache
    rows = [int(i) for i in rows]
    if cache is None or cfg.backend != "host" or not (hasattr(dataset, "paths") and hasattr(dataset, "reader")):
        return [dataset.load(i) for i in rows], None
    scans, reduced = [], []
    for i in rows:
        key = _key(dataset, i, cfg)
        red = cache.get(key)
        scan = None
        if red is None:
            scan = dataset.load(i)
            red = host_reduce(scan, cfg)
            if red is not None:
                cache.put(key, red)
        scans.append(scan)
        reduced.append(red)
    return scans, reduced
