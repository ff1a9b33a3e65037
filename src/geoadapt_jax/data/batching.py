"""Batches for training and for embedding: tuple batches, background prefetch, eval loader.

``TupleBatcher`` streams training batches in the shared format (below) from disk: each batch
reads its 3T scans, preprocesses them in one jitted call and augments them in another. Only the
deterministic part of preprocessing is ever cached, and only inside ``data.cache.caching`` (a
byte-bounded cache the pipeline opens; the batches are the same with it or without).

    batch = {"xyz": [B, N, 3] float32 (jax), "mask": [B, N] bool (jax),
             "pos_mask": [B, B] bool, "neg_mask": [B, B] bool, "pairs": [T, 2] int32,
             "index": [B] int64 dataset indices (host), "pose": [B, 4, 4] float64 (host; only
             for labelled datasets)}

with B = 3T: rows 0..T-1 anchors, T..2T-1 their positives (row T+t belongs to anchor t),
2T..3T-1 one negative each. pos_mask / neg_mask come from the labels for every pair of rows
(diagonal False), so batch-hard mining can use the whole batch. Arrays other than xyz/mask are
numpy.

Determinism: epoch e draws its anchor order and partners from ``numpy.random.default_rng((seed,
e))`` and its preprocessing / augmentation keys from ``fold_in(fold_in(key(seed), e), b)`` for
batch b, so a (seed, epoch) pair always yields the same batches, on any thread.

``Prefetcher`` runs any iterable on a background thread (file reads and XLA both release the
GIL), optionally applying ``map_fn`` there too. ``iterate_clouds`` / ``EvalLoader`` yield fixed-
size batches of a split with a ``valid`` row mask for the last, partial batch.
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any, Callable, Iterable, Iterator

import jax
import numpy as np

from geoadapt_jax.data.augment import AugmentConfig, augment_batch
from geoadapt_jax.data.cache import load_reduced
from geoadapt_jax.data.mining import PairLabels
from geoadapt_jax.data.preprocess import PreprocessConfig, preprocess_batch

log = logging.getLogger(__name__)

__all__ = ["EvalLoader", "Prefetcher", "TupleBatcher", "iterate_clouds"]


class TupleBatcher:
    """Training batches of (anchor, positive, negative) tuples, streamed from disk.

    Args:
      dataset: ScanDataset or UnlabeledView (the labels carry the supervision).
      labels: PairLabels over the dataset's indices (mined, or pseudo-labels).
      tuples_per_batch: T (batch size B = 3T).
      preprocess: PreprocessConfig.
      augment: AugmentConfig, or None for none.
      seed: int, see the module docstring.
      anchors: optional [k] dataset indices to use as anchors (default: all); anchors without
        a positive or a negative are skipped (the paper's rule).
      progress: show a tqdm bar per epoch.
      map_fn: optional ``batch -> batch`` applied after building each batch (e.g. adding
        correspondences); under ``Prefetcher`` it runs on the background thread.
    Iterating the batcher itself runs epochs 0, 1, 2, ... (one per ``iter``); ``epoch(e)``
    gives a specific one. ``len`` is the number of batches per epoch (the last partial one is
    dropped so every batch has the same shape).
    """

    def __init__(
        self,
        dataset,
        labels: PairLabels,
        tuples_per_batch: int,
        preprocess: PreprocessConfig,
        augment: AugmentConfig | None = None,
        seed: int = 0,
        anchors=None,
        progress: bool = False,
        map_fn: Callable[[dict], dict] | None = None,
    ):
        if labels.num != len(dataset):
            raise ValueError(f"TupleBatcher: labels cover {labels.num} scans but the dataset has {len(dataset)}")
        if int(tuples_per_batch) < 1:
            raise ValueError(f"TupleBatcher: tuples_per_batch must be >= 1, got {tuples_per_batch}")
        self.dataset = dataset
        self.labels = labels
        self.tuples_per_batch = int(tuples_per_batch)
        self.preprocess = preprocess
        self.augment = augment
        self.seed = int(seed)
        self.progress = progress
        self.map_fn = map_fn
        valid = labels.valid_anchors()
        if anchors is not None:
            valid = np.intersect1d(valid, np.asarray(anchors, np.int64))
        self.anchors = valid
        self.skipped = (len(dataset) if anchors is None else np.unique(np.asarray(anchors)).size) - valid.size
        if len(self) == 0:
            raise ValueError(
                f"TupleBatcher: {valid.size} anchors with a positive and a negative, fewer than one batch of "
                f"{self.tuples_per_batch} tuples; check the labels (thresholds) or lower tuples_per_batch"
            )
        self._next_epoch = 0
        # has_poses is False on an UnlabeledView (never touch its poses attribute: it raises).
        self._poses = dataset.poses if getattr(dataset, "has_poses", False) else None

    def __len__(self) -> int:
        return self.anchors.size // self.tuples_per_batch

    def __iter__(self) -> Iterator[dict]:
        e = self._next_epoch
        self._next_epoch += 1
        return self.epoch(e)

    def tuples(self, epoch: int) -> np.ndarray:
        """[num_batches, 3, T] int64 dataset indices (anchors, positives, negatives) of an epoch."""
        rng = np.random.default_rng((self.seed, int(epoch)))
        order = rng.permutation(self.anchors)[: len(self) * self.tuples_per_batch]
        pos = np.array([self.labels.sample_positive(i, rng) for i in order], np.int64)
        neg = np.array([self.labels.sample_negative(i, rng) for i in order], np.int64)
        t = self.tuples_per_batch
        return np.stack([order, pos, neg]).reshape(3, -1, t).transpose(1, 0, 2)

    def epoch(self, epoch: int) -> Iterator[dict]:
        tuples = self.tuples(epoch)
        key = jax.random.fold_in(jax.random.key(self.seed), int(epoch))
        it = range(tuples.shape[0])
        if self.progress:
            from tqdm.auto import tqdm

            it = tqdm(it, desc=f"epoch {epoch}", leave=False)
        for b in it:
            yield self._batch(tuples[b].reshape(-1), jax.random.fold_in(key, b))

    def _batch(self, rows: np.ndarray, key) -> dict:
        t = self.tuples_per_batch
        k_pre, k_aug = jax.random.split(key)
        scans, reduced = load_reduced(self.dataset, rows, self.preprocess)
        xyz, mask = preprocess_batch(scans, self.preprocess, k_pre, reduced=reduced)
        if self.augment is not None:
            xyz, mask = augment_batch(k_aug, xyz, mask, self.augment)
        pos_mask = self.labels.pos_mask(rows)
        neg_mask = self.labels.neg_mask(rows)
        batch = {
            "xyz": xyz,
            "mask": mask,
            "pos_mask": pos_mask,
            "neg_mask": neg_mask,
            "pairs": np.stack([np.arange(t), np.arange(t, 2 * t)], axis=1).astype(np.int32),
            "index": rows.astype(np.int64),
        }
        if self._poses is not None:
            batch["pose"] = self._poses[rows]
        return self.map_fn(batch) if self.map_fn is not None else batch


_END = object()


class _Raised:
    def __init__(self, exc: BaseException):
        self.exc = exc


class Prefetcher:
    """Runs ``iterable`` (and ``map_fn`` on each item) on a background thread, ``depth`` ahead.

    Exceptions on the thread are re-raised in the consumer. ``close()`` (or leaving a ``with``
    block, or abandoning the iterator) stops the thread without draining the source.
    """

    def __init__(self, iterable: Iterable, depth: int = 2, map_fn: Callable[[Any], Any] | None = None):
        if depth < 1:
            raise ValueError(f"Prefetcher: depth must be >= 1, got {depth}")
        self._iterable = iterable
        self._depth = depth
        self._map_fn = map_fn
        self._queue: queue.Queue | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _work(self):
        try:
            for item in self._iterable:
                if self._map_fn is not None:
                    item = self._map_fn(item)
                if not self._put(item):
                    return
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            self._put(_Raised(e))
            return
        self._put(_END)

    def __iter__(self):
        if self._thread is not None:
            raise RuntimeError("Prefetcher can be iterated once; make a new one per pass")
        self._queue = queue.Queue(maxsize=self._depth)
        self._thread = threading.Thread(target=self._work, name="geoadapt-prefetch", daemon=True)
        self._thread.start()
        try:
            while True:
                item = self._queue.get()
                if item is _END:
                    return
                if isinstance(item, _Raised):
                    raise item.exc
                yield item
        finally:
            self.close()

    def close(self):
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_empty_warned: set[str] = set()


def _warn_empty(dataset, rows, mask, cfg: PreprocessConfig) -> None:
    """Says (once per scan) when a scan has no point left after preprocessing: every point lay
    outside min_range..max_range of the sensor (a scan in world coordinates, far from its sensor
    origin, looks like this). It is embedded as an empty cloud, which matches nothing."""
    paths = getattr(dataset, "paths", None)
    for i, m in zip(rows, mask):
        if m.any():
            continue
        where = str(paths[int(i)]) if paths is not None else f"{getattr(dataset, 'name', 'dataset')}[{int(i)}]"
        if where in _empty_warned:
            continue
        _empty_warned.add(where)
        log.warning("%s: no point lies within %g-%g m of the sensor origin after preprocessing (is the scan in the "
                    "sensor frame?); it is embedded as an empty cloud", where, cfg.min_range, cfg.max_range)


def iterate_clouds(dataset, indices, cfg: PreprocessConfig, batch_size: int, seed: int = 0) -> Iterator[dict]:
    """Fixed-size batches of preprocessed clouds, for embedding a split.

    Args:
      dataset: ScanDataset or UnlabeledView.
      indices: [k] dataset indices, in the order wanted.
      cfg: PreprocessConfig; batch_size: rows per batch (every batch has exactly this many).
      seed: cloud i is preprocessed with ``fold_in(key(seed), i)``, independent of batching.

    Yields:
      {"xyz": [b, N, 3], "mask": [b, N], "valid": [b] bool (False on filler rows of the last
       batch; their clouds are empty), "index": [b] int64 (-1 on filler rows)}.
    """
    idx = np.asarray(indices, np.int64).reshape(-1)
    if batch_size < 1:
        raise ValueError(f"iterate_clouds: batch_size must be >= 1, got {batch_size}")
    key = jax.random.key(seed)
    empty = np.zeros((0, 4), np.float32)
    for start in range(0, idx.size, batch_size):
        rows = idx[start : start + batch_size]
        n = rows.size
        scans, reduced = load_reduced(dataset, rows, cfg)
        scans += [empty] * (batch_size - n)
        if reduced is not None:
            reduced += [None] * (batch_size - n)
        ids = np.concatenate([rows, np.zeros(batch_size - n, np.int64)])
        xyz, mask = preprocess_batch(scans, cfg, key, ids=ids, reduced=reduced)
        valid = np.arange(batch_size) < n
        _warn_empty(dataset, rows, np.asarray(mask)[:n], cfg)
        yield {
            "xyz": xyz,
            "mask": mask,
            "valid": valid,
            "index": np.where(valid, ids, -1),
        }


class EvalLoader:
    """``iterate_clouds`` as a re-iterable object with a length, optionally prefetched."""

    def __init__(self, dataset, indices, cfg: PreprocessConfig, batch_size: int, seed: int = 0, prefetch: int = 2):
        self.dataset, self.indices, self.cfg = dataset, np.asarray(indices, np.int64), cfg
        self.batch_size, self.seed, self.prefetch = int(batch_size), int(seed), int(prefetch)

    def __len__(self) -> int:
        return -(-self.indices.size // self.batch_size)

    def __iter__(self):
        it = iterate_clouds(self.dataset, self.indices, self.cfg, self.batch_size, self.seed)
        return iter(Prefetcher(it, self.prefetch)) if self.prefetch > 0 else it
