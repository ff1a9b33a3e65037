"""Source pre-training of the multi-headed model (paper: "Multi-Headed Source Pre-Training").

Loss = batch-hard triplet on the global descriptors (pose labels) + hardest-contrastive on the
local features of each (anchor, positive) pair's ICP correspondences (the step: train.step).
`run_pretrain` is the stage the experiment runner calls, on the shared resumable loop
(train.loop.run_epochs); the data order derives from (seed, epoch), so a run resumed from its
last checkpoint ends with exactly the parameters of an uninterrupted run. Also here: the
source validation (R@N over query/database pairs) of the trained and untrained model.

Config (`train.config.PretrainStageConfig`, or an experiment config it is built from; the
"pretrain" section's defaults are `train.config.DEFAULTS["pretrain"]`):
  epochs, lr, decay_epochs, decay_factor, weight_decay: optimisation (paper: 80, 1e-3, (30, 60)).
  tuples_per_batch (T; the batch holds 3T clouds), steps_per_epoch (optional cap).
  margin (triplet delta), m_p, m_n, lambda_n, local_weight: losses.
  num_corr (C), num_neg (M), neg_exclude_radius (m): local loss sampling.
  corr_max_dist, corr_icp, corr_icp_dist, corr_icp_iters: correspondences (see correspondences.py).
  pos_radius, neg_radius: pose-label thresholds in metres (3, 20); val_radius (3).
  seed, keep_checkpoints, log_every, val_max_queries.
Also read: config.model (ModelConfig fields), config.preprocess (PreprocessConfig fields or
{"preset": ...}), config.augment (AugmentConfig fields, or None/empty to disable).
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import numpy as np

from geoadapt_jax import atomic
from geoadapt_jax.models import ModelConfig, init_model
from geoadapt_jax.train.config import DEFAULTS as DEFAULTS_TABLE
from geoadapt_jax.train.config import PretrainSection, PretrainStageConfig, check_preprocess, pretrain_stage_config
from geoadapt_jax.train.correspondences import CorrespondenceConfig, batch_correspondences
from geoadapt_jax.train.loop import run_epochs
from geoadapt_jax.train.optim import OptimizerConfig, local_decoder_frozen, make_optimizer
from geoadapt_jax.train.state import create_train_state
from geoadapt_jax.train.step import (DEVICE_KEYS, StepConfig, compiled_step, make_pretrain_step, make_train_step,
                                     pretrain_loss)

__all__ = ["DEFAULTS", "correspondence_config", "embed_dataset", "pretrain_step_config", "run_pretrain", "validate",
           # the step, optimiser and loop, importable from here as before
           "DEVICE_KEYS", "OptimizerConfig", "StepConfig", "compiled_step", "local_decoder_frozen", "make_optimizer",
           "make_pretrain_step", "make_train_step", "pretrain_loss", "run_epochs"]

# The pretrain section's defaults (the one table of them is train.config.DEFAULTS).
DEFAULTS = DEFAULTS_TABLE["pretrain"]


def pretrain_step_config(sec: PretrainSection, augment=None) -> StepConfig:
    """The step's hyperparameters from the "pretrain" section (augment: data.AugmentConfig or None)."""
    return StepConfig(sec.margin, sec.m_p, sec.m_n, sec.lambda_n, sec.local_weight, sec.num_neg,
                      sec.neg_exclude_radius, augment)


def correspondence_config(sec: PretrainSection) -> CorrespondenceConfig:
    """The ICP correspondences of the "pretrain" section (num_corr, corr_*, seed)."""
    return CorrespondenceConfig(sec.num_corr, sec.corr_max_dist, sec.corr_icp, sec.corr_icp_dist, sec.corr_icp_iters,
                                sec.seed)


def embed_dataset(params, model_cfg: ModelConfig, dataset, indices, preprocess_cfg, batch_size: int = 16,
                  seed: int = 0) -> np.ndarray:
    """Global descriptors [len(indices), D] float32 of dataset scans (deterministic preprocessing:
    cloud i uses fold_in(key(seed), i), see data.iterate_clouds)."""
    from geoadapt_jax.embedding import embed_clouds

    return embed_clouds(params, model_cfg, dataset, indices, preprocess_cfg, batch_size=batch_size, seed=seed,
                        with_local=False, keep_clouds=False)["global"]


def _val_pairs(dataset):
    """(query indices, database indices) pairs: the dataset's own query/database protocol where
    it has one, else every other run queried against the first run."""
    if "query" in dataset.splits and "database" in dataset.splits:
        pairs = [(p.query, p.database) for p in dataset.eval_pairs()]
        if pairs:
            return pairs
    runs = np.unique(dataset.sequence)
    if len(runs) < 2:
        raise ValueError(
            f"validation dataset {dataset.name!r} has a single run and no query/database splits; "
            "need two runs (query one against the other)"
        )
    db = np.flatnonzero(dataset.sequence == runs[0])
    return [(np.flatnonzero(dataset.sequence == r), db) for r in runs[1:]]


def validate(params, model_cfg, dataset, preprocess_cfg, radius: float = 3.0, max_queries=None, batch_size=16) -> dict:
    """Mean R@1 / R@5 / R@1% (percent) over the validation query/database pairs of `dataset`."""
    from geoadapt_jax.eval import recall_at_n

    pos = dataset.positions()
    results = []
    databases = {}  # every run is queried against the same first run: embed that once
    for q, db in _val_pairs(dataset):
        if max_queries is not None:
            q = q[:: max(1, len(q) // int(max_queries))][: int(max_queries)]
        dq = embed_dataset(params, model_cfg, dataset, q, preprocess_cfg, batch_size)
        db_key = np.asarray(db, np.int64).tobytes()
        if db_key not in databases:
            databases[db_key] = embed_dataset(params, model_cfg, dataset, db, preprocess_cfg, batch_size)
        dd = databases[db_key]
        r = recall_at_n(dq, dd, pos[q], pos[db], radius)
        if all(np.isfinite(v) for v in r.values()):
            results.append(r)
    if not results:
        return {"R@1": float("nan"), "R@5": float("nan"), "R@1%": float("nan"), "num_pairs": 0}
    return {**{k: float(np.mean([r[k] for r in results])) for k in results[0]}, "num_pairs": len(results)}


def _write_json(path, obj):
    atomic.write_json(path, obj, indent=2, default=float)


def _untrained_validation(path, params, model_cfg, source_val, pre_cfg, p: PretrainSection) -> dict:
    """The untrained model's validation numbers: computed once and kept in `path` (a resumed run reads them)."""
    if not os.path.exists(path):
        val = validate(params, model_cfg, source_val, pre_cfg, p.val_radius, p.val_max_queries)
        _write_json(path, val)
        return val
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def run_pretrain(config, source_train, source_val, workdir: str, mesh=None):
    """Pre-train encoder + both heads on a labelled source; returns the trained params.

    config: a train.config.PretrainStageConfig, or an experiment config (a view of one) it is
      built from (`train.config.pretrain_stage_config`).
    source_train, source_val: data.ScanDataset with poses (source_val may be None: no validation).
    workdir: checkpoints under workdir/checkpoints/pretrain, metrics in workdir/metrics.jsonl,
      validation numbers (trained and untrained R@1/R@5/R@1%) in workdir/pretrain_val.json.
    Resumes from the newest checkpoint if one exists.
    mesh: optional device mesh for data-parallel steps (see `loop.run_epochs`); the 3 * tuples_per_batch
      clouds and tuples_per_batch pairs of a batch must split evenly over its devices.
    """
    from geoadapt_jax import distributed
    from geoadapt_jax.data.batching import TupleBatcher
    from geoadapt_jax.data.mining import mine_pairs
    from geoadapt_jax.data.preprocess import PreprocessConfig

    cfg = pretrain_stage_config(config)
    p, model_cfg, aug_cfg = cfg.pretrain, cfg.model, cfg.augment
    pre_cfg = check_preprocess(cfg.preprocess or PreprocessConfig.for_dataset(source_train.name), model_cfg)
    distributed.check_divisible(int(p.tuples_per_batch), mesh, "pretrain.tuples_per_batch")
    os.makedirs(workdir, exist_ok=True)
    labels = mine_pairs(source_train.positions(), p.pos_radius, p.neg_radius)
    corr_cfg = correspondence_config(p)
    # augment=None here: augmentation moves each cloud out of its sensor frame, which would break
    # the pose-based correspondences; the step augments on device after they are found.
    batcher = TupleBatcher(source_train, labels, p.tuples_per_batch, pre_cfg, augment=None, seed=p.seed,
                           map_fn=lambda b: batch_correspondences(b, corr_cfg))
    steps = len(batcher) if p.steps_per_epoch is None else min(int(p.steps_per_epoch), len(batcher))
    if steps < 1:
        raise ValueError(f"run_pretrain: no training batches (dataset {source_train.name!r}, {len(source_train)} scans, "
                         f"{len(labels.valid_anchors())} valid anchors, tuples_per_batch {p.tuples_per_batch})")
    step_cfg = pretrain_step_config(p, aug_cfg)
    if step_cfg.local_weight <= 0:
        raise ValueError(f"run_pretrain: pretrain.local_weight must be > 0 (the local decoder is trained here), got {step_cfg.local_weight}")
    opt = OptimizerConfig(float(p.lr), steps, tuple(p.decay_epochs), float(p.decay_factor), float(p.weight_decay))
    tx, schedule, train_step = compiled_step(model_cfg, step_cfg, opt)
    key = jax.random.key(p.seed)
    params = init_model(jax.random.fold_in(key, 0), model_cfg)
    state = create_train_state(params, tx, jax.random.fold_in(key, 1))

    val_path = os.path.join(workdir, "pretrain_val.json")
    val = {} if source_val is None else {"untrained": _untrained_validation(val_path + ".untrained", params, model_cfg,
                                                                           source_val, pre_cfg, p)}

    meta = {"stage": "pretrain", "model": model_cfg.to_dict(), "preprocess": dataclasses.asdict(pre_cfg),
            "augment": None if aug_cfg is None else dataclasses.asdict(aug_cfg), "pretrain": dataclasses.asdict(p)}
    state = run_epochs(
        name="pretrain", workdir=workdir, state=state, train_step=train_step, batcher=batcher,
        epochs=int(p.epochs), steps_per_epoch=steps, clouds_per_step=3 * p.tuples_per_batch, meta=meta,
        keep=int(p.keep_checkpoints), log_every=int(p.log_every),
        to_device=lambda b: {k: b[k] for k in DEVICE_KEYS}, mesh=mesh,
    )
    if source_val is not None:
        val["trained"] = validate(state.params, model_cfg, source_val, pre_cfg, p.val_radius, p.val_max_queries)
        val["radius_m"] = p.val_radius
        _write_json(val_path, val)
    return state.params
