"""Target re-training (paper: "Target Re-Training"): fine-tune encoder + global head with the
triplet loss on pair labels (GCC pseudo-labels, or ground truth for the supervised bound).

The local decoder is frozen: the forward pass skips it and its parameters get zero updates
(optax.multi_transform with set_to_zero), so the returned params still hold the source local
decoder unchanged. Anchors without a positive and a negative are skipped by the batcher.

Config (`config.adapt`, defaults in `train.config.DEFAULTS["adapt"]`): epochs (40), lr (1e-4), decay_epochs
((25,)), decay_factor, weight_decay, tuples_per_batch, steps_per_epoch (optional cap), margin,
seed, keep_checkpoints, log_every. config.model / preprocess / augment as in pre-training.
"""

from __future__ import annotations

import dataclasses
import os

import jax

from geoadapt_jax.train.config import DEFAULTS, augment_config_of, model_config_of, preprocess_config_of, resolve
from geoadapt_jax.train.pretrain import OptimizerConfig, StepConfig, compiled_step, local_decoder_frozen, run_epochs
from geoadapt_jax.train.state import create_train_state

__all__ = ["ADAPT_DEFAULTS", "ADAPT_DEVICE_KEYS", "local_decoder_frozen", "run_adapt"]

ADAPT_DEFAULTS = DEFAULTS["adapt"]  # the one table of defaults is train.config.DEFAULTS

ADAPT_DEVICE_KEYS = ("xyz", "mask", "pos_mask", "neg_mask")


def run_adapt(config, target_train_view, labels, init_params, workdir: str, name: str = "adapt", mesh=None):
    """Fine-tune `init_params` on the target with triplet loss on `labels`; returns new params.

    target_train_view: data.UnlabeledView (or ScanDataset) of the target's training scans.
    labels: data.PairLabels over the view's indices.
    Checkpoints under workdir/checkpoints/<name> (resumable), metrics in workdir/metrics.jsonl.
    mesh: optional device mesh for data-parallel steps (see `pretrain.run_epochs`);
      tuples_per_batch must be a multiple of its device count.
    """
    from geoadapt_jax import distributed
    from geoadapt_jax.data.batching import TupleBatcher

    p = resolve(config, "adapt")
    model_cfg = model_config_of(config)
    pre_cfg = preprocess_config_of(config, model_cfg, target_train_view.name)
    aug_cfg = augment_config_of(config)
    distributed.check_divisible(int(p["tuples_per_batch"]), mesh, "adapt.tuples_per_batch")
    os.makedirs(workdir, exist_ok=True)
    batcher = TupleBatcher(target_train_view, labels, p["tuples_per_batch"], pre_cfg, augment=None, seed=p["seed"])
    steps = len(batcher) if p["steps_per_epoch"] is None else min(int(p["steps_per_epoch"]), len(batcher))
    opt = OptimizerConfig(float(p["lr"]), steps, tuple(p["decay_epochs"]), float(p["decay_factor"]),
                          float(p["weight_decay"]), freeze_local=True)
    step_cfg = StepConfig(margin=p["margin"], local_weight=0.0, augment=aug_cfg)
    tx, _, train_step = compiled_step(model_cfg, step_cfg, opt)
    state = create_train_state(init_params, tx, jax.random.fold_in(jax.random.key(p["seed"]), 2))
    meta = {"stage": name, "model": model_cfg.to_dict(), "preprocess": dataclasses.asdict(pre_cfg),
            "augment": None if aug_cfg is None else dataclasses.asdict(aug_cfg), "adapt": p,
            "num_anchors": int(batcher.anchors.size), "skipped_anchors": int(batcher.skipped)}
    state = run_epochs(
        name=name, workdir=workdir, state=state, train_step=train_step, batcher=batcher,
        epochs=int(p["epochs"]), steps_per_epoch=steps, clouds_per_step=3 * p["tuples_per_batch"], meta=meta,
        keep=int(p["keep_checkpoints"]), log_every=int(p["log_every"]),
        to_device=lambda b: {k: b[k] for k in ADAPT_DEVICE_KEYS}, mesh=mesh,
    )
    return state.params
