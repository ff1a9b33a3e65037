"""Tuple batches in the shared format, determinism, streaming, prefetching, eval batches."""

import threading
import time

import jax
import numpy as np
import pytest

from geoadapt_jax.data import (
    AugmentConfig,
    EvalLoader,
    PairLabels,
    Prefetcher,
    PreprocessConfig,
    ScanDataset,
    TupleBatcher,
    iterate_clouds,
    mine_pairs,
    preprocess_scan,
)
from geoadapt_jax.data.preprocess import _batch_program

# Same config and shapes as tests/data/test_preprocess.py and test_augment.py (compile once).
CFG = PreprocessConfig(voxel_size=1.0, min_range=1.0, max_range=40.0, num_points=512, capacity=4096)


class CountingReader:
    def __init__(self):
        self.calls = 0

    def __call__(self, path):
        self.calls += 1
        return np.load(path)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    d = tmp_path_factory.mktemp("toy")
    rng = np.random.default_rng(0)
    s = 31
    paths = []
    for i in range(s):
        p = d / f"{i:03d}.npy"
        np.save(p, np.concatenate([rng.uniform(-30, 30, (300 + 10 * i, 3)), np.zeros((300 + 10 * i, 1))], 1).astype(np.float32))
        paths.append(str(p))
    poses = np.tile(np.eye(4), (s, 1, 1))
    poses[:15, 0, 3] = np.arange(15) * 1.0  # run 0 along x
    poses[15:30, 0, 3] = np.arange(15) * 1.0 + 0.3  # run 1 revisits it
    poses[30, 0, 3] = 1000.0  # isolated: no positive
    return ScanDataset(
        "toy", paths, np.arange(s) * 0.1, np.r_[np.zeros(15), np.ones(15), [2]].astype(int),
        ("r0", "r1", "r2"), CountingReader(), {"train": np.arange(s)}, poses,
    )


def _labels(ds):
    return mine_pairs(ds.positions(), t_pos=3.0, t_neg=10.0)


def test_batch_format_and_labels(toy):
    labels = _labels(toy)
    b = TupleBatcher(toy, labels, 4, CFG, None, seed=1)
    assert len(b) == 30 // 4 and 30 not in b.anchors and b.skipped == 1
    batch = next(b.epoch(0))
    t = 4
    assert batch["xyz"].shape == (12, 512, 3) and batch["xyz"].dtype == np.float32
    assert batch["mask"].shape == (12, 512) and batch["mask"].dtype == bool
    assert batch["pairs"].dtype == np.int32 and batch["pairs"].tolist() == [[i, t + i] for i in range(t)]
    idx = batch["index"]
    assert idx.dtype == np.int64 and batch["pos_mask"].shape == (12, 12)
    np.testing.assert_array_equal(batch["pos_mask"], labels.pos_mask(idx))
    np.testing.assert_array_equal(batch["neg_mask"], labels.neg_mask(idx))
    for i in range(t):
        assert batch["pos_mask"][i, t + i] and batch["neg_mask"][i, 2 * t + i]
    assert not batch["pos_mask"].diagonal().any() and not batch["neg_mask"].diagonal().any()
    np.testing.assert_array_equal(batch["pose"], toy.poses[idx])
    # The clouds are the preprocessed scans of those rows (no augmentation here).
    assert np.asarray(batch["mask"]).sum(1).min() > 0
    assert 30 not in idx[:t]


def test_streams_from_disk(toy):
    b = TupleBatcher(toy, _labels(toy), 4, CFG, None, seed=1)
    toy.reader.calls = 0
    it = b.epoch(0)
    next(it)
    assert toy.reader.calls == 12  # only the first batch's scans were read
    next(it)
    assert toy.reader.calls == 24


def test_deterministic_per_seed_and_epoch(toy):
    labels = _labels(toy)
    aug = AugmentConfig()
    a = [x for x in TupleBatcher(toy, labels, 1, CFG, aug, seed=3).epoch(2)][:3]
    b = [x for x in TupleBatcher(toy, labels, 1, CFG, aug, seed=3).epoch(2)][:3]
    c = next(TupleBatcher(toy, labels, 1, CFG, aug, seed=3).epoch(3))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["index"], y["index"])
        np.testing.assert_array_equal(x["xyz"], y["xyz"])
        np.testing.assert_array_equal(x["mask"], y["mask"])
    assert not np.array_equal(c["index"], a[0]["index"]) or not np.array_equal(c["xyz"], a[0]["xyz"])
    tb = TupleBatcher(toy, labels, 1, CFG, aug, seed=3)
    assert not np.array_equal(tb.tuples(0), tb.tuples(1))
    # Iterating the batcher runs epoch 0, then epoch 1.
    first = next(iter(tb))
    np.testing.assert_array_equal(first["index"], tb.tuples(0)[0].reshape(-1))
    assert tb._next_epoch == 1
    # Augmentation changed the clouds relative to the plain preprocessing of the same rows.
    plain = next(TupleBatcher(toy, labels, 1, CFG, None, seed=3).epoch(2))
    np.testing.assert_array_equal(plain["index"], a[0]["index"])
    assert not np.allclose(plain["xyz"], a[0]["xyz"])


def test_no_recompilation_across_epochs(toy, capsys):
    b = TupleBatcher(toy, _labels(toy), 4, CFG, None, seed=0, progress=True)
    for _ in b.epoch(0):
        pass
    n = _batch_program(CFG)._cache_size()
    for _ in b.epoch(1):
        pass
    assert _batch_program(CFG)._cache_size() == n
    assert "epoch 1" in capsys.readouterr().err  # the tqdm bar


def test_unlabeled_view_with_pseudo_labels(toy):
    view = toy.without_poses()
    s = len(view)
    pos = [np.array([(i + 1) % s]) for i in range(s)]
    neg = [np.array([(i + 10) % s]) for i in range(s)]
    labels = PairLabels.from_explicit(s, pos, neg)
    b = TupleBatcher(view, labels, 4, CFG, None, seed=0, anchors=np.arange(8))
    batches = list(b.epoch(0))
    assert len(batches) == 2 and "pose" not in batches[0]
    for batch in batches:
        a, p, n = batch["index"].reshape(3, 4)
        np.testing.assert_array_equal(p, (a + 1) % s)
        np.testing.assert_array_equal(n, (a + 10) % s)
        assert set(a) <= set(range(8))


def test_bad_configurations(toy):
    labels = _labels(toy)
    with pytest.raises(ValueError, match="labels cover"):
        TupleBatcher(toy.subset([0, 1, 2]), labels, 1, CFG)
    with pytest.raises(ValueError, match="fewer than one batch"):
        TupleBatcher(toy, labels, 100, CFG)
    with pytest.raises(ValueError, match="fewer than one batch"):
        TupleBatcher(toy, labels, 1, CFG, anchors=[30])  # the isolated scan is skipped


def test_prefetcher_order_errors_map_and_overlap():
    assert list(Prefetcher(range(10), depth=3, map_fn=lambda x: x * 2)) == list(range(0, 20, 2))

    def broken():
        yield 1
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        list(Prefetcher(broken()))

    def slow(n):
        for i in range(n):
            time.sleep(0.05)
            yield i

    t0 = time.perf_counter()
    for _ in slow(8):
        time.sleep(0.05)
    serial = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in Prefetcher(slow(8), depth=2):
        time.sleep(0.05)
    overlapped = time.perf_counter() - t0
    assert overlapped < 0.8 * serial, (overlapped, serial)


def test_prefetcher_stops_when_abandoned():
    def endless():
        i = 0
        while True:
            yield i
            i += 1

    pf = Prefetcher(endless(), depth=2)
    it = iter(pf)
    assert next(it) == 0
    it.close()
    assert not pf._thread.is_alive()
    with Prefetcher(endless()) as pf2:
        next(iter(pf2))
    pf2._thread.join(1.0)
    assert not pf2._thread.is_alive()
    assert not any(t.name == "geoadapt-prefetch" and t.is_alive() for t in threading.enumerate())


def test_iterate_clouds_fixed_size_and_batch_independent(toy):
    idx = np.arange(0, 7)
    b3 = list(iterate_clouds(toy, idx, CFG, 3, seed=4))
    assert len(b3) == 3 and all(b["xyz"].shape == (3, 512, 3) for b in b3)
    assert b3[-1]["valid"].tolist() == [True, False, False] and b3[-1]["index"].tolist() == [6, -1, -1]
    assert not np.asarray(b3[-1]["mask"])[1:].any()
    # Cloud 4 is the same whether it travels in batch 1 of 3 or as the only row of a batch.
    x4, m4 = preprocess_scan(toy.load(4), CFG, jax.random.fold_in(jax.random.key(4), 4))
    np.testing.assert_array_equal(b3[1]["xyz"][1], x4)
    np.testing.assert_array_equal(b3[1]["mask"][1], m4)
    loader = EvalLoader(toy.without_poses(), idx, CFG, 3, seed=4)
    got = list(loader)
    assert len(loader) == 3 == len(got)
    np.testing.assert_array_equal(got[1]["xyz"], b3[1]["xyz"])
