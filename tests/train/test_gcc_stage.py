"""GCC training stage end to end on a tiny in-memory labelled dataset (resume included)."""

import json
import os

import jax
import ml_collections
import numpy as np
import pytest

from geoadapt_jax import gcc
from geoadapt_jax.gcc import classifier
from geoadapt_jax.data import ScanDataset
from geoadapt_jax.models import ModelConfig, init_model
from geoadapt_jax.train import gcc_stage


def _world_dataset(num_scans=24, seed=0):
    """Scans of one fixed random 'world' seen from poses along a line, 2 m apart (sensor frame)."""
    rng = np.random.default_rng(seed)
    world = np.concatenate([rng.uniform([-20, -15, -2], [70, 15, 6], size=(3000, 3))])
    poses = np.tile(np.eye(4), (num_scans, 1, 1))
    poses[:, 0, 3] = np.arange(num_scans) * 2.0
    clouds = {}
    for i in range(num_scans):
        local = world - poses[i, :3, 3]
        keep = np.linalg.norm(local, axis=1) < 25.0
        pts = local[keep] + rng.normal(size=(keep.sum(), 3)) * 0.02
        clouds[f"scan_{i}"] = np.concatenate([pts, np.zeros((len(pts), 1))], 1).astype(np.float32)
    return ScanDataset(
        name="toy", paths=list(clouds), timestamps=np.arange(num_scans, dtype=float), sequence=np.zeros(num_scans),
        names=("00",), reader=clouds.__getitem__, splits={"train": np.arange(num_scans)}, poses=poses,
    )


def _config(epochs=3):
    return ml_collections.ConfigDict({
        "preprocess": {"voxel_size": 0.0, "min_range": 0.0, "max_range": 30.0, "num_points": 128, "capacity": 4096},
        "gcc": {"num_corr": 64, "hidden": [16, 8], "d_thr": 1.0, "epochs": epochs, "batch_pairs": 16,
                "pairs_per_anchor": 2, "val_fraction": 0.25, "embed_batch": 8, "profile_chunk": 16},
    })


@pytest.mark.slow  # ~60-80 s on 2 shared cores: embeds, profiles, trains and checkpoints twice
def test_gcc_training_runs_resumes_and_reports(tmp_path):
    model_cfg = ModelConfig.tiny(num_points=128)
    model_params = init_model(jax.random.key(0), model_cfg)
    ds = _world_dataset()
    cfg = _config()
    workdir = str(tmp_path / "run")
    params = gcc_stage.run_gcc_training(cfg, model_params, model_cfg, ds, workdir)
    gcfg, _ = gcc_stage.gcc_config_of(cfg)
    assert gcfg.num_corr == 64 and gcfg.hidden == (16, 8)
    assert params["dense_0"]["kernel"].shape == (64, 16)
    val = json.load(open(os.path.join(workdir, "gcc_val.json")))
    assert val["train"]["pairs"] > 0 and val["val"]["pairs"] > 0
    assert 0.0 <= val["train"]["accuracy"] <= 1.0
    assert val["train"]["positives"] * 2 == val["train"]["pairs"]  # balanced
    steps = sorted(os.listdir(os.path.join(workdir, "checkpoints", "gcc")))
    assert any(s.isdigit() for s in steps)
    log = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
    gcc_lines = [r for r in log if r.get("stage") == "gcc"]
    assert [r["epoch"] for r in gcc_lines] == [0, 1, 2]
    assert gcc_lines[-1]["loss"] < gcc_lines[0]["loss"]  # it learns something
    # Resume: all epochs done, so a rerun restores the same parameters without training.
    again = gcc_stage.run_gcc_training(cfg, model_params, model_cfg, ds, workdir)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len([json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]) == len(log)


def test_train_step_learns_separable_profiles():
    cfg = gcc.GCCConfig(num_corr=32, hidden=(16,))
    rng = np.random.default_rng(0)
    pos = np.sort(rng.uniform(0.6, 1.0, size=(64, 32)), 1)[:, ::-1]  # many strong inliers
    neg = np.sort(rng.uniform(0.0, 0.3, size=(64, 32)), 1)[:, ::-1]
    neg[:, 0] = 1.0  # scaled profiles always start at 1
    x = np.concatenate([pos, neg]).astype(np.float32)
    y = np.r_[np.ones(64), np.zeros(64)].astype(np.float32)
    valid = np.ones(128, bool)
    valid[-8:] = False  # masked rows must not count
    import optax

    tx = optax.adam(0.01)
    from geoadapt_jax.train import create_train_state

    state = create_train_state(gcc.init_gcc(jax.random.key(0), cfg), tx, jax.random.key(1))
    step = gcc_stage.make_gcc_train_step(tx, cfg)
    losses = []
    for _ in range(60):
        state, loss = step(state, x, y, valid)
        losses.append(float(loss))
    assert losses[-1] < 0.1 * losses[0]
    assert int(state.step) == 60
    beta = jax.nn.sigmoid(classifier.gcc_logit(state.params, x, cfg))
    assert gcc_stage.pair_metrics(np.asarray(beta), y)["accuracy"] == 1.0


def test_pair_metrics_oracle():
    beta = np.array([0.99, 0.96, 0.5, 0.1, 0.97, 0.05])
    y = np.array([1, 1, 1, 0, 0, 0])
    m = gcc_stage.pair_metrics(beta, y, 0.95, 0.2)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)
    assert m["accuracy"] == pytest.approx(5 / 6)  # 0.5 counts as positive; 0.97 (a negative) is wrong
    assert m["neg_precision"] == 1.0 and m["neg_recall"] == pytest.approx(2 / 3)
    assert gcc_stage.pair_metrics(np.array([0.1]), np.array([0]))["precision"] is None


def test_bad_gcc_section():
    with pytest.raises(ValueError, match="unknown config fields"):
        gcc_stage.gcc_config_of(ml_collections.ConfigDict({"gcc": {"epoch": 3}}))
    cfg, train = gcc_stage.gcc_config_of(None)
    assert cfg == gcc.GCCConfig() and train["epochs"] == 5 and train["lr"] == 0.01


def test_context_rows_one_pass_equal_descriptor_then_local_passes():
    # The anchor-context rows come from one embedding pass over every cloud. Oracle: the two
    # passes they replace (descriptors of every cloud without the local decoder, then local
    # features of the anchors and their candidates only, in batches of their own), which must
    # give the same rows bit for bit; control: another seed's preprocessing gives other rows.
    from geoadapt_jax import pseudo_labels as pl
    from geoadapt_jax.data.preprocess import PreprocessConfig
    from geoadapt_jax.embedding import embed_clouds
    from geoadapt_jax.gcc import batched

    model_cfg = ModelConfig.tiny(num_points=128)
    params = init_model(jax.random.key(0), model_cfg)
    ds = _world_dataset(num_scans=20)
    gcc_cfg = gcc.GCCConfig(num_corr=32, hidden=(8,), d_thr=1.0, context="anchor")
    pre = PreprocessConfig(voxel_size=0.0, min_range=0.0, max_range=30.0, num_points=128, capacity=4096)
    t = {"embed_batch": 8, "seed": 0, "profile_chunk": 12, "pos_radius": 3.0, "context_neg_radius": 3.0}
    anchors, k = np.array([0, 5, 11, 17, 2]), 3  # 5 x (1 + 3) >= 20 clouds: the one-pass route
    feats, labels, kept = gcc_stage._context_rows(params, model_cfg, ds, anchors, gcc_cfg, t, pre, k)
    few, few_labels, _ = gcc_stage._context_rows(params, model_cfg, ds, anchors[:4], gcc_cfg, t, pre, k)
    np.testing.assert_array_equal(few, feats[: 4 * k])  # the two-pass route, on four of them
    np.testing.assert_array_equal(few_labels, labels[: 4 * k])

    glob = embed_clouds(params, model_cfg, ds, np.arange(len(ds)), pre, batch_size=8, seed=0, with_local=False,
                        keep_clouds=False)["global"]
    cand = np.asarray(pl.retrieve_topk(glob, k=k)[0])[anchors]
    needed = np.unique(np.concatenate([anchors, cand.ravel()]))
    assert needed.size < len(ds)  # the local pass of the oracle batches a strict subset
    e = embed_clouds(params, model_cfg, ds, needed, pre, batch_size=8, seed=0, with_local=True, keep_clouds=True)
    where = {int(i): j for j, i in enumerate(needed)}
    a = [where[int(i)] for i in anchors]
    c = np.vectorize(where.__getitem__)(cand)
    prof, score = batched.candidate_set_profiles({"xyz": e["xyz"][a], "feat": e["local"][a], "mask": e["mask"][a]},
                                                 {"xyz": e["xyz"][c], "feat": e["local"][c], "mask": e["mask"][c]},
                                                 gcc_cfg)
    want = np.asarray(classifier.context_features(prof, score)).reshape(len(anchors) * k, -1)
    np.testing.assert_array_equal(feats, want)
    dist = np.linalg.norm(ds.positions()[np.repeat(anchors, k)] - ds.positions()[cand.ravel()], axis=-1)
    np.testing.assert_array_equal(labels, (dist <= 3.0).astype(np.int64))
    other, _, _ = gcc_stage._context_rows(params, model_cfg, ds, anchors, gcc_cfg, {**t, "seed": 1}, pre, k)
    assert not np.array_equal(other, feats)
