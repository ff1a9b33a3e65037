"""The train package by concern: typed stage configs, optimiser groups, the loop's checkpoint
conventions, and stage drivers that import the shared modules, not each other."""

import ast
import dataclasses
import pathlib

import jax
import ml_collections
import numpy as np
import pytest

from experiments import common
from geoadapt_jax.models import LOCAL_DECODER
from geoadapt_jax.train import config as tc
from geoadapt_jax.train.correspondences import CorrespondenceConfig
from geoadapt_jax.train.loop import EPOCH_NUMBERED, STEP_NUMBERED
from geoadapt_jax.train.optim import OptimizerConfig, frozen_groups, local_decoder_frozen
from geoadapt_jax.train.step import StepConfig

TRAIN = pathlib.Path(tc.__file__).parent


def _train_imports(path):
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("geoadapt_jax.train"):
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def test_stage_drivers_do_not_import_each_other():
    drivers = ("pretrain", "adapt", "gcc_stage")
    for d in drivers:
        imported = _train_imports(TRAIN / f"{d}.py")
        for other in drivers:
            if other != d:
                assert not any(n == f"geoadapt_jax.train.{other}" or n.startswith(f"geoadapt_jax.train.{other}.")
                               for n in imported), (d, other)
    for shared in ("config", "optim", "step", "loop"):
        imported = _train_imports(TRAIN / f"{shared}.py")
        assert not any(n.startswith(f"geoadapt_jax.train.{d}") for d in drivers for n in imported), shared


def test_no_private_train_names_imported_across_modules():
    for path in TRAIN.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("geoadapt_jax"):
                assert not [a.name for a in node.names if a.name.startswith("_")], (path.name, node.module)


def test_typed_sections_list_the_table_and_fill_defaults():
    for name, cls in tc.SECTION_TYPES.items():
        assert [f.name for f in dataclasses.fields(cls)] == list(tc.DEFAULTS[name])
        assert dataclasses.asdict(tc.typed_section(None, name)) == tc.DEFAULTS[name]
    with pytest.raises(ValueError, match=r"section 'adapt'.*unknown config fields \['epochz'\]"):
        tc.adapt_stage_config(ml_collections.ConfigDict({"adapt": {"epochz": 3}}))
    with pytest.raises(ValueError, match="schedule must be cosine"):
        tc.gcc_stage_config({"gcc": {"schedule": "linear"}})
    with pytest.raises(ValueError, match="num_points"):
        tc.pretrain_stage_config({"model": {"num_points": 64}, "preprocess": {"num_points": 128}})
    # The eval section is checked when the stage configs are built, before any data is read.
    with pytest.raises(ValueError, match="eval.protocol must be 'auto'.*got 'inter'"):
        tc.stage_configs(ml_collections.ConfigDict({**common.base_config().to_dict(), "eval": {"protocol": "inter"}}))
    with pytest.raises(ValueError, match="sgv_normalize must be 'channels' or 'none', got 'l2'"):
        tc.typed_section({"eval": {"sgv_normalize": "l2"}}, "eval")
    with pytest.raises(ValueError, match=r"eval: radius must be positive.*'radius': -3"):
        tc.typed_section({"eval": {"radius": -3.0}}, "eval")
    assert tc.typed_section({"eval": {"sgv_normalize": "none", "time_window": 5.0}}, "eval").time_window == 5.0


def test_stage_configs_of_the_experiment_base_config():
    base = common.base_config()
    s = tc.stage_configs(base)
    assert dataclasses.asdict(s["pretrain"].pretrain) == tc.resolve(base, "pretrain")
    assert dataclasses.asdict(s["adapt"].adapt) == tc.resolve(base, "adapt")
    assert dataclasses.asdict(s["gcc"].train) == tc.resolve(base, "gcc")
    assert s["gcc"].gcc.num_corr == base.gcc.num_corr and s["gcc"].pseudo.k == base.pseudo.k
    assert s["pseudo"] == s["gcc"].pseudo and dataclasses.asdict(s["eval"]) == tc.resolve(base, "eval")
    # pre-training and the GCC read the source's preprocessing, re-training the target's.
    assert s["pretrain"].preprocess.max_range == 80.0 and s["gcc"].preprocess == s["pretrain"].preprocess
    assert s["adapt"].preprocess.max_range == 180.0
    # A typed config passes through its builder unchanged; rendered back, it builds an equal one.
    assert tc.pretrain_stage_config(s["pretrain"]) is s["pretrain"]
    view = tc.experiment_config(model=s["adapt"].model, preprocess={"target": s["adapt"].preprocess},
                                augment=s["adapt"].augment, adapt=s["adapt"].adapt)
    assert tc.adapt_stage_config(view) == s["adapt"]


def test_library_defaults_agree_with_the_table():
    pre = tc.DEFAULTS["pretrain"]
    step = StepConfig()
    for f in ("margin", "m_p", "m_n", "lambda_n", "local_weight", "num_neg", "neg_exclude_radius"):
        assert getattr(step, f) == pre[f], f
    corr = CorrespondenceConfig()
    assert (corr.num, corr.max_dist, corr.icp, corr.icp_dist, corr.icp_iters, corr.seed) == tuple(
        pre[k] for k in ("num_corr", "corr_max_dist", "corr_icp", "corr_icp_dist", "corr_icp_iters", "seed"))
    assert common.base_config().pretrain.num_corr == pre["num_corr"]


def test_frozen_groups_by_name():
    params = {"encoder": {"w": np.zeros(2)}, LOCAL_DECODER: {"w": np.zeros(2), "b": np.zeros(1)}, "head": {"w": 1.0}}
    f = frozen_groups(params, ("encoder", "head"))
    assert jax.tree.leaves(f["encoder"]) == [True] and jax.tree.leaves(f["head"]) == [True]
    assert jax.tree.leaves(f[LOCAL_DECODER]) == [False, False]
    assert local_decoder_frozen(params) == frozen_groups(params, (LOCAL_DECODER,))
    # freeze_local is the local decoder's group; both spellings make one (hashable) config.
    a = OptimizerConfig(1e-3, 10, freeze_local=True)
    b = OptimizerConfig(1e-3, 10, frozen=(LOCAL_DECODER,))
    assert a == b and hash(a) == hash(b) and a.frozen == (LOCAL_DECODER,) and b.freeze_local
    assert OptimizerConfig(1e-3, 10).frozen == () and not OptimizerConfig(1e-3, 10).freeze_local


def test_checkpoint_schemes_read_what_the_stages_wrote():
    class S:
        step = 12

    # pre-training / re-training: saved as the optimizer step, "epoch" = epochs done.
    assert STEP_NUMBERED.save_args(S, 2) == (12, {"epoch": 3})
    assert STEP_NUMBERED.start_epoch({"epoch": 3}) == 3 and STEP_NUMBERED.start_epoch({}) == 0
    # the GCC: saved as the finished epoch's index, "epoch" = that index.
    assert EPOCH_NUMBERED.save_args(S, 2) == (2, {"epoch": 2})
    assert EPOCH_NUMBERED.start_epoch({"epoch": 2}) == 3 and EPOCH_NUMBERED.start_epoch({}) == 0
