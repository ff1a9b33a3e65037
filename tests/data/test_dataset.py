"""ScanDataset bookkeeping and the label-free adaptation view (poisoned-poses controls)."""

import gc
import pickle

import numpy as np
import pytest

from geoadapt_jax.data import LabelAccessError, ScanDataset, UnlabeledView
from geoadapt_jax.data.dataset import Reader

POISON = 98765.4321  # a value no real pose holds: easy to find in memory or in bytes


def _read_npy(path):
    return np.load(path)


def _dataset(tmp_path, s=12):
    rng = np.random.default_rng(0)
    paths = []
    for i in range(s):
        p = tmp_path / f"{i:03d}.npy"
        np.save(p, rng.normal(size=(50 + i, 3)).astype(np.float32))
        paths.append(str(p))
    poses = np.tile(np.eye(4), (s, 1, 1))
    poses[:, 0, 3] = POISON + np.arange(s)
    return ScanDataset(
        name="toy",
        paths=paths,
        timestamps=np.arange(s) * 0.1,
        sequence=np.repeat([0, 1, 2], s // 3),
        names=("a", "b", "c"),
        reader=Reader(_read_npy),
        splits={"train": np.arange(0, s, 2), "query": np.arange(s), "database": np.arange(s)},
        poses=poses,
        meta={"eval_radius": 3.0, "leak": poses},
    )


def _arrays_reachable(obj, depth=6):
    """Every numpy array reachable from obj through gc referents (bounded depth)."""
    seen, out, frontier = set(), [], [obj]
    for _ in range(depth):
        nxt = []
        for o in frontier:
            if id(o) in seen or isinstance(o, type):
                continue
            seen.add(id(o))
            if isinstance(o, np.ndarray):
                out.append(o)
            nxt.extend(gc.get_referents(o))
        frontier = nxt
    return out


def _holds_poses(obj, poses):
    for a in _arrays_reachable(obj):
        if np.shares_memory(a, poses) or (a.dtype.kind == "f" and np.any(np.isclose(a, POISON, atol=100))):
            return True
    return False


def test_view_has_no_poses_in_memory_or_pickle(tmp_path):
    ds = _dataset(tmp_path)
    view = ds.without_poses()
    # Controls: the labelled dataset does hold them, in memory and in its pickle.
    assert _holds_poses(ds, ds.poses)
    assert np.float64(POISON).tobytes() in pickle.dumps(ds)
    assert not _holds_poses(view, ds.poses)
    blob = pickle.dumps(view)
    assert np.float64(POISON).tobytes() not in blob and np.float64(POISON + 3).tobytes() not in blob
    assert "leak" not in view.meta and view.meta["eval_radius"] == 3.0
    again = pickle.loads(blob)
    assert isinstance(again, UnlabeledView) and len(again) == len(ds)
    np.testing.assert_array_equal(again.load(3), ds.load(3))


def test_asking_the_view_for_labels_fails_loudly(tmp_path):
    view = _dataset(tmp_path).without_poses()
    with pytest.raises(LabelAccessError, match="target labels are not available to adaptation"):
        view.poses
    with pytest.raises(LabelAccessError, match="not available"):
        view.positions()
    with pytest.raises(AttributeError):
        view.anything = 1  # __slots__: nothing can be attached to it later
    assert view.has_poses is False
    sub = view.subset("train")
    assert isinstance(sub, UnlabeledView) and len(sub) == 6
    with pytest.raises(LabelAccessError):
        sub.poses


def test_subset_and_splits(tmp_path):
    ds = _dataset(tmp_path)
    sub = ds.subset("train")
    assert len(sub) == 6 and sub.paths == ds.paths[::2]
    np.testing.assert_array_equal(sub.positions(), ds.positions()[::2])
    np.testing.assert_array_equal(sub.splits["query"], np.arange(6))
    sub2 = ds.subset([1, 2, 3])
    np.testing.assert_array_equal(sub2.splits["train"], [1])  # index 2 -> position 1
    assert ds.load(5).shape == (55, 4) and ds.load(5).dtype == np.float32  # reader pads intensity
    with pytest.raises(KeyError, match="no split 'val'"):
        ds.subset("val")
    with pytest.raises(IndexError):
        ds.subset([100])


def test_eval_pairs_are_ordered_run_pairs(tmp_path):
    ds = _dataset(tmp_path)
    pairs = ds.eval_pairs()
    assert [(p.database_run, p.query_run) for p in pairs] == [(i, j) for i in range(3) for j in range(3) if i != j]
    for p in pairs:
        assert set(ds.sequence[p.query]) == {p.query_run} and set(ds.sequence[p.database]) == {p.database_run}
    assert len(ds.without_poses().eval_pairs()) == 6


def test_bad_construction(tmp_path):
    ds = _dataset(tmp_path)
    with pytest.raises(ValueError, match="poses shape"):
        ScanDataset("x", ds.paths, ds.timestamps, ds.sequence, ds.names, ds.reader, {}, poses=np.zeros((3, 4, 4)))
    with pytest.raises(ValueError, match="expected \\(12,\\)"):
        ScanDataset("x", ds.paths, ds.timestamps[:3], ds.sequence, ds.names, ds.reader, {})
    with pytest.raises(ValueError, match="index names"):
        ScanDataset("x", ds.paths, ds.timestamps, ds.sequence + 5, ds.names, ds.reader, {})
    no_pose = ScanDataset("x", ds.paths, ds.timestamps, ds.sequence, ds.names, ds.reader, {})
    with pytest.raises(LabelAccessError):
        no_pose.positions()


def test_package_import_does_not_load_the_simulator():
    import subprocess
    import sys

    code = "import sys, geoadapt_jax.data; print(any(m.startswith('geoadapt_jax.data.synthetic') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env={"JAX_PLATFORMS": "cpu", "PATH": ""})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
