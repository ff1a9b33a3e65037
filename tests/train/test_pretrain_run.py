"""run_pretrain / run_adapt end to end on a small in-memory world: outputs, exact resume, freezing."""

import json
import os

import jax
import ml_collections
import numpy as np
import pytest

from geoadapt_jax.data.dataset import ScanDataset
from geoadapt_jax.data.mining import mine_pairs
from geoadapt_jax.models import LOCAL_DECODER
from geoadapt_jax.train import read_checkpoint_meta, read_metrics, run_adapt, run_pretrain


def _world_dataset():
    rng = np.random.default_rng(0)
    world = np.c_[rng.uniform(-40, 140, 600), rng.uniform(-30, 30, 600), rng.uniform(0, 5, 600)]
    poses, seq, scans = [], [], {}
    for run, dy in enumerate((0.0, 1.0)):
        for x in np.arange(0.0, 100.1, 2.0):
            t = np.eye(4)
            t[:3, 3] = (x, dy, 0.0)
            poses.append(t)
            seq.append(run)
    for i, t in enumerate(poses):
        local = world - t[:3, 3]
        near = local[np.linalg.norm(local[:, :2], axis=1) < 25]
        scans[f"mem://{i}"] = np.c_[near, np.zeros(len(near))].astype(np.float32)
    paths = list(scans)
    return ScanDataset(
        name="synthetic_test", paths=paths, timestamps=np.arange(len(paths), dtype=float), sequence=np.array(seq),
        names=("00", "01"), reader=scans.__getitem__, splits={"train": np.arange(len(paths))}, poses=np.stack(poses),
    )


def _config(epochs, seed=0):
    cd = ml_collections.ConfigDict()
    cd.model = dict(num_points=64, sa_centres=(32, 8), sa_k=(8, 8), sa_radius=(None, None), sa_mlps=((16,), (32,)),
                    fp_mlps=((16,), (16,)), global_mlp=(32,), global_dim=32)
    cd.preprocess = dict(voxel_size=0.0, min_range=0.1, max_range=100.0, num_points=64, capacity=1024)
    cd.augment = dict(rotation_max=0.1)
    cd.pretrain = dict(epochs=epochs, lr=1e-3, decay_epochs=(1,), tuples_per_batch=2, steps_per_epoch=2, num_corr=32,
                       num_neg=16, corr_icp=False, corr_max_dist=0.5, seed=seed, log_every=1, val_max_queries=8)
    cd.adapt = dict(epochs=1, tuples_per_batch=2, steps_per_epoch=2, lr=1e-3, log_every=1)
    return cd


@pytest.fixture(scope="module")
def dataset():
    return _world_dataset()


def _leaves(p):
    return [np.asarray(x) for x in jax.tree.leaves(p)]


@pytest.mark.slow  # about a minute of CPU: three short runs plus validation
def test_pretrain_outputs_and_exact_resume(dataset, tmp_path):
    full = run_pretrain(_config(2), dataset, dataset, str(tmp_path / "full"))
    # A run stopped after its first epoch's checkpoint, then started again for two epochs.
    part = str(tmp_path / "part")
    run_pretrain(_config(1), dataset, None, part)
    resumed = run_pretrain(_config(2), dataset, None, part)
    for a, b in zip(_leaves(full), _leaves(resumed)):
        np.testing.assert_array_equal(a, b)
    # Control: another seed ends elsewhere (so the equality above is not vacuous).
    other = run_pretrain(_config(1, seed=1), dataset, None, str(tmp_path / "other"))
    assert any(not np.array_equal(a, b) for a, b in zip(_leaves(full), _leaves(other)))

    val = json.load(open(tmp_path / "full" / "pretrain_val.json"))
    assert set(val) >= {"untrained", "trained"} and 0.0 <= val["trained"]["R@1"] <= 100.0
    recs = read_metrics(tmp_path / "full" / "metrics.jsonl")
    steps = [r for r in recs if "loss" in r]
    assert len(steps) == 4 and all(np.isfinite(r["loss"]) and r["local/num_corr"] > 0 for r in steps)
    assert steps[0]["lr"] == pytest.approx(1e-3) and steps[-1]["lr"] == pytest.approx(1e-4)
    meta = read_checkpoint_meta(tmp_path / "full" / "checkpoints" / "pretrain")
    assert meta["model"]["num_points"] == 64 and meta["preprocess"]["num_points"] == 64 and "package_version" in meta
    assert sorted(os.listdir(tmp_path / "full" / "checkpoints" / "pretrain"))[0] in ("2", "4", "config.json")

    # Target re-training from these weights: the local decoder is left exactly as it was.
    view = dataset.without_poses()
    labels = mine_pairs(dataset.positions(), 3.0, 20.0)
    adapted = run_adapt(_config(1), view, labels, full, str(tmp_path / "full"))
    for a, b in zip(_leaves(adapted[LOCAL_DECODER]), _leaves(full[LOCAL_DECODER])):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in zip(_leaves(adapted["encoder"]), _leaves(full["encoder"])))
    assert (tmp_path / "full" / "checkpoints" / "adapt").is_dir()


def test_bad_config_fields(dataset, tmp_path):
    cd = _config(1)
    cd.pretrain.lrr = 1.0
    with pytest.raises(ValueError, match="unknown config fields"):
        run_pretrain(cd, dataset, None, str(tmp_path))
    cd = _config(1)
    cd.preprocess.num_points = 32
    with pytest.raises(ValueError, match="must equal model.num_points"):
        run_pretrain(cd, dataset, None, str(tmp_path))


class _CountingBatcher:
    """len 3; epoch e yields (e, 0), (e, 1), (e, 2)."""

    def __len__(self):
        return 3

    def epoch(self, e):
        yield from ((e, i) for i in range(3))


def test_repeated_passes_fill_an_epoch():
    from geoadapt_jax.train.adapt import RepeatedPasses

    rp = RepeatedPasses(_CountingBatcher(), 7)
    assert len(rp) == 7 and rp.passes == 3
    assert list(rp.epoch(2)) == [(6, 0), (6, 1), (6, 2), (7, 0), (7, 1), (7, 2), (8, 0)]
    # Each epoch its own passes, the first pass of epoch 0 the batcher's own epoch 0.
    assert list(rp.epoch(0))[:3] == list(_CountingBatcher().epoch(0))
    assert set(rp.epoch(1)).isdisjoint(rp.epoch(2))

    class _Empty(_CountingBatcher):
        def __len__(self):
            return 0

    with pytest.raises(ValueError, match="no batch"):
        RepeatedPasses(_Empty(), 4)


def test_fill_epochs_runs_steps_per_epoch(dataset, tmp_path):
    from geoadapt_jax.data.batching import TupleBatcher
    from geoadapt_jax.data.preprocess import PreprocessConfig
    from geoadapt_jax.models import ModelConfig, init_model

    view = dataset.without_poses()
    labels = mine_pairs(dataset.positions(), 3.0, 20.0)
    cd = _config(1)
    one_pass = len(TupleBatcher(view, labels, 2, PreprocessConfig(**cd.preprocess.to_dict())))
    cd.adapt.update(dict(steps_per_epoch=one_pass + 2, fill_epochs=True, log_every=100))
    params = init_model(jax.random.key(0), ModelConfig(**cd.model.to_dict()))
    run_adapt(cd, view, labels, params, str(tmp_path))
    ends = [r for r in read_metrics(str(tmp_path / "metrics.jsonl")) if r.get("event") == "epoch_end"]
    assert [r["steps"] for r in ends] == [one_pass + 2]  # one pass alone is two steps short


def test_validate_embeds_the_shared_database_once(monkeypatch):
    # Three runs, the 2nd and 3rd each queried against the 1st: the database is embedded once,
    # and the numbers are those of embedding it again for every pair (the oracle below, with
    # recall_at_n on separately embedded arrays); control: a model of another seed differs.
    from geoadapt_jax.data.preprocess import PreprocessConfig
    from geoadapt_jax.eval import recall_at_n
    from geoadapt_jax.models import ModelConfig, init_model
    from geoadapt_jax.train import pretrain

    base = _world_dataset()
    n = len(base)
    ds = ScanDataset(name="three_runs", paths=base.paths + base.paths[: n // 2],
                     timestamps=np.arange(n + n // 2, dtype=float),
                     sequence=np.r_[base.sequence, np.full(n // 2, 2)], names=("00", "01", "02"),
                     reader=base.reader, splits={"train": np.arange(n + n // 2)},
                     poses=np.concatenate([base.poses, base.poses[: n // 2]]))
    cfg = ModelConfig.tiny(num_points=64)
    params = init_model(jax.random.key(0), cfg)
    pre = PreprocessConfig(voxel_size=0.0, min_range=0.1, max_range=100.0, num_points=64, capacity=1024)
    calls = []
    real = pretrain.embed_dataset
    monkeypatch.setattr(pretrain, "embed_dataset", lambda *a, **kw: calls.append(np.asarray(a[3])) or real(*a, **kw))
    got = pretrain.validate(params, cfg, ds, pre, radius=3.0)
    db = np.flatnonzero(ds.sequence == 0)
    assert sum(np.array_equal(c, db) for c in calls) == 1 and len(calls) == 3
    pos = ds.positions()
    want = [recall_at_n(real(params, cfg, ds, q, pre), real(params, cfg, ds, db, pre), pos[q], pos[db], 3.0)
            for q in (np.flatnonzero(ds.sequence == 1), np.flatnonzero(ds.sequence == 2))]
    assert got["num_pairs"] == 2
    for key in ("R@1", "R@5", "R@1%"):
        assert got[key] == pytest.approx(np.mean([w[key] for w in want]), abs=1e-12)
    other = pretrain.validate(init_model(jax.random.key(7), cfg), cfg, ds, pre, radius=3.0)
    assert any(other[key] != got[key] for key in ("R@1", "R@5"))
