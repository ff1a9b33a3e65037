"""Self-describing bundles: round trip across processes, training checkpoints, preprocessing checks."""

import dataclasses
import subprocess
import sys

import jax
import numpy as np
import optax
import pytest

from _own_data_scenes import make_bundle
from geoadapt_jax import checkpoints as ck
from geoadapt_jax.data import PreprocessConfig
from geoadapt_jax.gcc import GCCConfig, init_gcc
from geoadapt_jax.models import ModelConfig, embed, init_model
from geoadapt_jax.train import CheckpointManager, create_train_state

_CHILD = r"""
import sys, numpy as np, jax
from geoadapt_jax.checkpoints import load_bundle
from geoadapt_jax.models import embed
b = load_bundle(sys.argv[1])
x = np.random.default_rng(0).normal(0, 10, (2, b.model_cfg.num_points, 3)).astype(np.float32)
m = np.ones(x.shape[:2], bool)
out = embed(b.params, b.model_cfg, x, m)
np.savez(sys.argv[2], g=np.asarray(out["global"]), l=np.asarray(out["local"]))
"""


def _tiny():
    mc = ModelConfig.tiny()
    return mc, PreprocessConfig.for_dataset("synthetic", num_points=mc.num_points)


@pytest.mark.slow
def test_bundle_loaded_in_another_process_gives_identical_descriptors(tmp_path):
    # Written here, loaded and run by a fresh child process, compared here.
    mc, pc = _tiny()
    gc = GCCConfig(num_corr=64)
    path = ck.save_bundle(tmp_path / "b", mc, pc, init_model(jax.random.fold_in(jax.random.key(3), 0), mc), gc,
                          init_gcc(jax.random.key(4), gc), meta={"made_by": "tests"})
    b = ck.load_bundle(path)
    subprocess.run([sys.executable, "-c", _CHILD, str(path), str(tmp_path / "child.npz")], check=True)
    x = np.random.default_rng(0).normal(0, 10, (2, b.model_cfg.num_points, 3)).astype(np.float32)
    out = embed(b.params, b.model_cfg, x, np.ones(x.shape[:2], bool))
    child = np.load(tmp_path / "child.npz")
    np.testing.assert_array_equal(np.asarray(out["global"]), child["g"])
    np.testing.assert_array_equal(np.asarray(out["local"]), child["l"])
    # The weights are those of the seed, and another seed gives other descriptors (control).
    mc = b.model_cfg
    want = init_model(jax.random.fold_in(jax.random.key(3), 0), mc)
    assert jax.tree.all(jax.tree.map(lambda a, c: np.array_equal(np.asarray(a), np.asarray(c)), want, b.params))
    other = embed(init_model(jax.random.key(99), mc), mc, x, np.ones(x.shape[:2], bool))
    assert not np.allclose(np.asarray(other["global"]), child["g"])
    assert b.gcc_cfg == GCCConfig(num_corr=64) and b.meta["meta"] == {"made_by": "tests"}


def test_resave_replaces_and_configs_survive(tmp_path):
    mc, pc = _tiny()
    p0, p1 = init_model(jax.random.key(0), mc), init_model(jax.random.key(1), mc)
    ck.save_bundle(tmp_path / "b", mc, pc, p0)
    ck.save_bundle(tmp_path / "b", mc, pc, p1)
    b = ck.load_bundle(tmp_path / "b")
    assert b.model_cfg == mc and b.preprocess_cfg == pc and b.gcc_cfg is None and b.gcc_params is None
    assert jax.tree.all(jax.tree.map(lambda a, c: np.array_equal(np.asarray(a), np.asarray(c)), p1, b.params))
    with pytest.raises(ValueError, match="both gcc_cfg and gcc_params"):
        ck.save_bundle(tmp_path / "c", mc, pc, p0, gcc_cfg=GCCConfig())
    with pytest.raises(ValueError, match="num_points"):
        ck.save_bundle(tmp_path / "c", mc, dataclasses.replace(pc, num_points=64), p0)


def test_training_workdir_loads_as_bundle(tmp_path):
    mc, pc = _tiny()
    params = init_model(jax.random.key(0), mc)
    gc = GCCConfig(num_corr=32, hidden=(8,))
    gp = init_gcc(jax.random.key(1), gc)
    w = tmp_path / "run"
    meta = {"stage": "pretrain", "model": mc.to_dict(), "preprocess": dataclasses.asdict(pc)}
    with CheckpointManager(w / "checkpoints" / "pretrain", meta=meta) as m:
        m.save(7, create_train_state(params, optax.adam(1e-3), jax.random.key(2)))
    with CheckpointManager(w / "checkpoints" / "gcc", meta={"stage": "gcc", "gcc": dataclasses.asdict(gc)}) as m:
        m.save(1, create_train_state(gp, optax.sgd(0.1), jax.random.key(3)))
    b = ck.load_bundle(w)
    assert b.gcc_cfg == gc and b.model_cfg == mc
    assert jax.tree.all(jax.tree.map(lambda a, c: np.array_equal(np.asarray(a), np.asarray(c)), params, b.params))
    assert jax.tree.all(jax.tree.map(lambda a, c: np.array_equal(np.asarray(a), np.asarray(c)), gp, b.gcc_params))
    with pytest.raises(FileNotFoundError, match="neither a bundle"):
        ck.load_bundle(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such folder"):
        ck.load_bundle(tmp_path / "missing")


def test_preprocessing_mismatch_names_both_values(tmp_path):
    b = ck.load_bundle(make_bundle(tmp_path / "b", num_corr=32, num_points=128))
    assert ck.check_preprocessing(b, b.preprocess_cfg) == []
    other = dataclasses.replace(b.preprocess_cfg, voxel_size=0.1, max_range=80.0)
    with pytest.raises(ck.PreprocessingMismatchError) as exc:
        ck.check_preprocessing(b, other)
    msg = str(exc.value)
    assert "voxel_size: bundle 0.5" in msg and "0.1" in msg and "max_range: bundle 100.0" in msg and "80.0" in msg
    assert str(b.path) in msg
    # A dataset naming its preset (KITTI: 0.1 m voxels, 4096 points) is checked too.
    from geoadapt_jax.data import ScanDataset

    ds = ScanDataset("kitti", [], [], [], ("00",), reader=None, splits={}, meta={"preset": "kitti"})
    msgs = ck.check_preprocessing(b, ds, raise_error=False)
    assert any(m.startswith("num_points: bundle 128") and "4096" in m for m in msgs)
    # Capacity alone is a note, never an error; a plain folder (no stated preprocessing) passes.
    assert ck.check_preprocessing(b, dataclasses.replace(b.preprocess_cfg, capacity=1000))[0].startswith("note:")
    ds.meta = {}
    assert ck.check_preprocessing(b, ds) == []
