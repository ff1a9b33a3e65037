"""Target re-training (paper: "Target Re-Training"): fine-tune encoder + global head with the
triplet loss on pair labels (GCC pseudo-labels, or ground truth for the supervised bound).

The local decoder is frozen: the forward pass skips it and its parameters get zero updates
(train.optim: the frozen parameter group models.LOCAL_DECODER), so the returned params still
hold the source local decoder unchanged. Anchors without a positive and a negative are skipped
by the batcher.

Config (`train.config.AdaptStageConfig`, or an experiment config it is built from; the "adapt"
section's defaults are `train.config.DEFAULTS["adapt"]`): epochs (40), lr (1e-4), decay_epochs
((25,)), decay_factor, weight_decay, tuples_per_batch, steps_per_epoch (optional cap), margin,
seed, keep_checkpoints, log_every, fill_epochs (False; True: an epoch runs steps_per_epoch steps
even with fewer anchors, see `RepeatedPasses`). config.model / preprocess / augment as in pre-training.
"""

from __future__ import annotations

import dataclasses
import os

import jax

from geoadapt_jax.models import LOCAL_DECODER
from geoadapt_jax.train.config import DEFAULTS, AdaptSection, adapt_stage_config, check_preprocess
from geoadapt_jax.train.loop import run_epochs
from geoadapt_jax.train.optim import OptimizerConfig, local_decoder_frozen
from geoadapt_jax.train.state import create_train_state
from geoadapt_jax.train.step import TRIPLET_DEVICE_KEYS, StepConfig, compiled_step

__all__ = ["ADAPT_DEFAULTS", "ADAPT_DEVICE_KEYS", "RepeatedPasses", "adapt_optimizer_config", "adapt_step_config",
           "local_decoder_frozen", "run_adapt"]

ADAPT_DEFAULTS = DEFAULTS["adapt"]  # the one table of defaults is train.config.DEFAULTS

ADAPT_DEVICE_KEYS = TRIPLET_DEVICE_KEYS


def adapt_step_config(sec: AdaptSection, augment=None) -> StepConfig:
    """Triplet-only step (local_weight 0) with the section's margin; the other fields are
    StepConfig's defaults (unused without the local loss)."""
    return StepConfig(margin=sec.margin, local_weight=0.0, augment=augment)


def adapt_optimizer_config(sec: AdaptSection, steps_per_epoch: int) -> OptimizerConfig:
    """The section's Adam(W) with step decay, the local decoder frozen."""
    return OptimizerConfig(float(sec.lr), steps_per_epoch, tuple(sec.decay_epochs), float(sec.decay_factor),
                           float(sec.weight_decay), frozen=(LOCAL_DECODER,))


class RepeatedPasses:
    """Epochs of exactly ``steps`` batches from a batcher that has fewer: epoch e chains the
    batcher's epochs e * P, e * P + 1, ... (P = ceil(steps / len(batcher)) passes, each shuffled
    by its own epoch number) and stops after ``steps`` batches. Deterministic for the batcher's
    seed, so a resumed run sees the same batches."""

    def __init__(self, batcher, steps: int):
        if len(batcher) < 1:
            raise ValueError("RepeatedPasses: the batcher yields no batch")
        self.batcher, self.steps = batcher, int(steps)
        self.passes = -(-self.steps // len(batcher))

    def __len__(self) -> int:
        return self.steps

    def epoch(self, epoch: int):
        n = 0
        for r in range(self.passes):
            for batch in self.batcher.epoch(int(epoch) * self.passes + r):
                if n == self.steps:
                    return
                yield batch
                n += 1


def run_adapt(config, target_train_view, labels, init_params, workdir: str, name: str = "adapt", mesh=None):
    """Fine-tune `init_params` on the target with triplet loss on `labels`; returns new params.

    config: a train.config.AdaptStageConfig, or an experiment config (a view of one) it is built
      from (`train.config.adapt_stage_config`).
    target_train_view: data.UnlabeledView (or ScanDataset) of the target's training scans.
    labels: data.PairLabels over the view's indices.
    Checkpoints under workdir/checkpoints/<name> (resumable), metrics in workdir/metrics.jsonl.
    mesh: optional device mesh for data-parallel steps (see `loop.run_epochs`);
      tuples_per_batch must be a multiple of its device count.
    """
    from geoadapt_jax import distributed
    from geoadapt_jax.data.batching import TupleBatcher
    from geoadapt_jax.data.preprocess import PreprocessConfig

    cfg = adapt_stage_config(config)
    p, model_cfg, aug_cfg = cfg.adapt, cfg.model, cfg.augment
    pre_cfg = check_preprocess(cfg.preprocess or PreprocessConfig.for_dataset(target_train_view.name), model_cfg)
    distributed.check_divisible(int(p.tuples_per_batch), mesh, "adapt.tuples_per_batch")
    os.makedirs(workdir, exist_ok=True)
    batcher = TupleBatcher(target_train_view, labels, p.tuples_per_batch, pre_cfg, augment=None, seed=p.seed)
    steps = len(batcher) if p.steps_per_epoch is None else min(int(p.steps_per_epoch), len(batcher))
    source = batcher
    if p.fill_epochs and p.steps_per_epoch is not None and len(batcher) < int(p.steps_per_epoch):
        source, steps = RepeatedPasses(batcher, int(p.steps_per_epoch)), int(p.steps_per_epoch)
    tx, _, train_step = compiled_step(model_cfg, adapt_step_config(p, aug_cfg), adapt_optimizer_config(p, steps))
    state = create_train_state(init_params, tx, jax.random.fold_in(jax.random.key(p.seed), 2))
    meta = {"stage": name, "model": model_cfg.to_dict(), "preprocess": dataclasses.asdict(pre_cfg),
            "augment": None if aug_cfg is None else dataclasses.asdict(aug_cfg), "adapt": dataclasses.asdict(p),
            "num_anchors": int(batcher.anchors.size), "skipped_anchors": int(batcher.skipped)}
    state = run_epochs(
        name=name, workdir=workdir, state=state, train_step=train_step, batcher=source,
        epochs=int(p.epochs), steps_per_epoch=steps, clouds_per_step=3 * p.tuples_per_batch, meta=meta,
        keep=int(p.keep_checkpoints), log_every=int(p.log_every),
        to_device=lambda b: {k: b[k] for k in ADAPT_DEVICE_KEYS}, mesh=mesh,
    )
    return state.params
