"""Source pre-training of the multi-headed model (paper: "Multi-Headed Source Pre-Training").

Loss = batch-hard triplet on the global descriptors (pose labels) + hardest-contrastive on the
local features of each (anchor, positive) pair's ICP correspondences. `make_pretrain_step`
returns the jitted, state-donating step; `run_pretrain` is the resumable loop the experiment
runner calls. Everything random in a step derives from fold_in(run key, step), and the data
order from (seed, epoch), so a run resumed from its last checkpoint ends with exactly the
parameters of an uninterrupted run.

Config (`config.pretrain`, ml-collections; defaults in `train.config.DEFAULTS["pretrain"]`):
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
import functools
import json
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from geoadapt_jax import atomic, faults, losses
from geoadapt_jax.data.batching import Prefetcher
from geoadapt_jax.models import LOCAL_DECODER, ModelConfig, PlaceRecognitionNet, init_model
from geoadapt_jax.train import schedules
from geoadapt_jax.train.checkpoint import CheckpointManager
from geoadapt_jax.train.config import DEFAULTS as DEFAULTS_TABLE
from geoadapt_jax.train.config import augment_config_of, merged, model_config_of, preprocess_config_of, resolve, section  # noqa: F401
from geoadapt_jax.train.correspondences import CorrespondenceConfig, batch_correspondences
from geoadapt_jax.train.metrics import MetricsWriter, Progress
from geoadapt_jax.train.state import TrainState, create_train_state, step_key

# Arrays of a batch that go to the device; "index" and "pose" stay on the host.
DEVICE_KEYS = ("xyz", "mask", "pos_mask", "neg_mask", "pairs", "corr", "corr_valid")

# The pretrain section's defaults (the one table of them is train.config.DEFAULTS).
DEFAULTS = DEFAULTS_TABLE["pretrain"]


@dataclasses.dataclass(frozen=True)
class StepConfig:
    """Static hyperparameters of a train step (hashable).

    margin: triplet delta; m_p, m_n, lambda_n: hardest-contrastive margins and weight;
    local_weight: weight of the local loss (0 = triplet only, as in target re-training);
    num_neg: M, random points per cloud for hard-negative mining;
    neg_exclude_radius: metres; a sampled point this close to a correspondence's partner is
      not used as its negative (it is the same place);
    augment: data.AugmentConfig applied on device to every cloud, or None.
    """

    margin: float = DEFAULTS_TABLE["pretrain"]["margin"]
    m_p: float = DEFAULTS_TABLE["pretrain"]["m_p"]
    m_n: float = DEFAULTS_TABLE["pretrain"]["m_n"]
    lambda_n: float = DEFAULTS_TABLE["pretrain"]["lambda_n"]
    local_weight: float = DEFAULTS_TABLE["pretrain"]["local_weight"]
    num_neg: int = DEFAULTS_TABLE["pretrain"]["num_neg"]
    neg_exclude_radius: float = DEFAULTS_TABLE["pretrain"]["neg_exclude_radius"]
    augment: Any = None


def _sample_negatives(key, mask, m):
    """M distinct random valid rows of one cloud (mask [N]); returns (idx [M], valid [M])."""
    m = min(m, mask.shape[0])
    score = jnp.where(mask, jax.random.uniform(key, mask.shape), -1.0)
    _, idx = jax.lax.top_k(score, m)
    return idx, mask[idx]


def _pair_local_loss(key, la, lb, xa, xb, ma, mb, corr, corr_valid, cfg: StepConfig):
    """Local loss of one (anchor, positive) pair: l* [N, F], x* [N, 3], m* [N], corr [C, 2]."""
    ia, ib = corr[:, 0], corr[:, 1]
    # Augmentation may have removed points after the correspondences were found.
    valid = corr_valid & ma[ia] & mb[ib]
    ka, kb = jax.random.split(key)
    na, nva = _sample_negatives(ka, ma, cfg.num_neg)
    nb, nvb = _sample_negatives(kb, mb, cfg.num_neg)
    ex_a = losses.exclusion_mask(xb[ib], xb[nb], cfg.neg_exclude_radius)
    ex_b = losses.exclusion_mask(xa[ia], xa[na], cfg.neg_exclude_radius)
    return losses.hardest_contrastive_loss(
        la[ia], lb[ib], valid, la[na], lb[nb], nva, nvb, cfg.m_p, cfg.m_n, cfg.lambda_n, ex_a, ex_b
    )


def _augment(key, xyz, mask, aug_cfg):
    if aug_cfg is None:
        return xyz, mask
    from geoadapt_jax.data.augment import augment

    keys = jax.random.split(key, xyz.shape[0])
    return jax.vmap(lambda k, x, m: augment(k, x, m, aug_cfg))(keys, xyz, mask)


def pretrain_loss(params, model_cfg: ModelConfig, cfg: StepConfig, batch: dict, key):
    """Total loss (triplet + local_weight * local) of one batch; returns (loss, metrics).

    batch: DEVICE_KEYS arrays (see the shared batch format); corr [T, C, 2], corr_valid [T, C]
    are needed only when cfg.local_weight > 0. key: consumed (augmentation, negative sampling).
    """
    k_aug, k_neg = jax.random.split(key)
    xyz, mask = _augment(k_aug, batch["xyz"], batch["mask"], cfg.augment)
    with_local = cfg.local_weight > 0
    out = PlaceRecognitionNet(model_cfg).apply({"params": params}, xyz, mask, with_local=with_local)
    trip, tstats = losses.triplet_loss(out["global"], batch["pos_mask"], batch["neg_mask"], cfg.margin)
    metrics = {"triplet": trip, **{f"triplet/{k}": v for k, v in tstats.items()}}
    total = trip
    if with_local:
        pairs = batch["pairs"]
        a, b = pairs[:, 0], pairs[:, 1]
        l = out["local"]
        keys = jax.random.split(k_neg, pairs.shape[0])
        per, st = jax.vmap(lambda k, *args: _pair_local_loss(k, *args, cfg=cfg))(
            keys, l[a], l[b], xyz[a], xyz[b], mask[a], mask[b], batch["corr"], batch["corr_valid"]
        )
        has = st["num_corr"] > 0
        denom = jnp.maximum(jnp.sum(has), 1)
        local = jnp.sum(jnp.where(has, per, 0.0)) / denom
        total = total + cfg.local_weight * local
        metrics.update(local=local, **{
            "local/pos": jnp.sum(jnp.where(has, st["pos"], 0.0)) / denom,
            "local/neg": jnp.sum(jnp.where(has, st["neg"], 0.0)) / denom,
            "local/num_corr": jnp.mean(st["num_corr"].astype(jnp.float32)),
        })
    metrics["loss"] = total
    return total, metrics


def make_train_step(model_cfg: ModelConfig, cfg: StepConfig, tx: optax.GradientTransformation, schedule=None):
    """The jitted train step `(state, batch) -> (state, metrics)`; `state` is donated.

    batch: dict of the DEVICE_KEYS arrays (a fixed shape per config, so one compilation).
    metrics: dict of scalars ("loss", "triplet", "local", ..., "lr" if a schedule is given,
    "grad_norm").
    """

    def train_step(state: TrainState, batch: dict):
        (_, metrics), grads = jax.value_and_grad(pretrain_loss, has_aux=True)(
            state.params, model_cfg, cfg, batch, step_key(state)
        )
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics["grad_norm"] = optax.tree.norm(grads)
        if schedule is not None:
            metrics["lr"] = schedule(state.step)
        new = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
        return new, metrics

    return jax.jit(train_step, donate_argnums=(0,))


def make_pretrain_step(model_cfg: ModelConfig, cfg: StepConfig, tx: optax.GradientTransformation, schedule=None):
    """Pre-training step: triplet + local (cfg.local_weight > 0). See `make_train_step`."""
    if cfg.local_weight <= 0:
        raise ValueError(f"make_pretrain_step: local_weight must be > 0 (got {cfg.local_weight}); use make_train_step")
    return make_train_step(model_cfg, cfg, tx, schedule)


# ----------------------------------------------------------------------------------------------
# The loop.


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """Adam with step decay: lr, epochs at which lr *= decay_factor, optimizer steps per epoch,
    decoupled weight decay (0 = plain Adam), freeze_local: zero updates for the local decoder."""

    lr: float
    steps_per_epoch: int
    decay_epochs: tuple = ()
    decay_factor: float = 0.1
    weight_decay: float = 0.0
    freeze_local: bool = False


def local_decoder_frozen(params):
    """Pytree of bools over params: True on every leaf of the local decoder."""
    return {k: jax.tree.map(lambda _: k == LOCAL_DECODER, v) for k, v in params.items()}


@functools.lru_cache(maxsize=8)
def compiled_step(model_cfg: ModelConfig, step_cfg: StepConfig, opt: OptimizerConfig):
    """(tx, schedule, jitted step) for hashable configs, cached: a second run in the same process
    (a resumed run, a sweep, the tests) reuses the compiled step instead of compiling again."""
    tx, schedule = make_optimizer(opt.lr, opt.steps_per_epoch, opt.decay_epochs, opt.decay_factor, opt.weight_decay,
                                  frozen=local_decoder_frozen if opt.freeze_local else None)
    return tx, schedule, make_train_step(model_cfg, step_cfg, tx, schedule)


def make_optimizer(lr: float, steps_per_epoch: int, decay_epochs, decay_factor: float, weight_decay: float,
                   frozen: Callable | None = None):
    """Adam(W) with step decay; `frozen(params) -> pytree of bool` marks leaves kept fixed."""
    schedule = schedules.step_decay(lr, steps_per_epoch, decay_epochs, decay_factor)
    tx = optax.adamw(schedule, weight_decay=weight_decay) if weight_decay else optax.adam(schedule)
    if frozen is not None:
        tx = optax.multi_transform(
            {"train": tx, "frozen": optax.set_to_zero()},
            lambda p: jax.tree.map(lambda f: "frozen" if f else "train", frozen(p)),
        )
    return tx, schedule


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
    for q, db in _val_pairs(dataset):
        if max_queries is not None:
            q = q[:: max(1, len(q) // int(max_queries))][: int(max_queries)]
        dq = embed_dataset(params, model_cfg, dataset, q, preprocess_cfg, batch_size)
        dd = embed_dataset(params, model_cfg, dataset, db, preprocess_cfg, batch_size)
        r = recall_at_n(dq, dd, pos[q], pos[db], radius)
        if all(np.isfinite(v) for v in r.values()):
            results.append(r)
    if not results:
        return {"R@1": float("nan"), "R@5": float("nan"), "R@1%": float("nan"), "num_pairs": 0}
    return {**{k: float(np.mean([r[k] for r in results])) for k in results[0]}, "num_pairs": len(results)}


def _write_json(path, obj):
    atomic.write_json(path, obj, indent=2, default=float)


def run_epochs(*, name: str, workdir: str, state: TrainState, train_step, batcher, epochs: int,
               steps_per_epoch: int, clouds_per_step: int, meta: dict, keep: int, log_every: int,
               to_device: Callable[[dict], dict], mesh=None) -> TrainState:
    """Shared resumable epoch loop: restore the newest checkpoint of workdir/checkpoints/<name>,
    run the remaining epochs (data order = batcher.epoch(e)), save after every epoch.

    mesh: optional ``distributed.make_mesh`` mesh for data parallelism: the state is replicated
    on its devices and every array of ``to_device(batch)`` is split on its leading (batch) axis,
    so the same jitted ``train_step`` runs partitioned by XLA. None: the default device, as is.
    """
    ckpt = CheckpointManager(os.path.join(workdir, "checkpoints", name), meta=meta, max_to_keep=keep)
    restored = ckpt.restore_latest(state)
    start_epoch = 0
    if restored is not None:
        state, extra = restored
        start_epoch = int(extra.get("epoch", 0))
    if mesh is not None:
        from geoadapt_jax import distributed

        state = distributed.replicate(state, mesh)
        to_host = to_device
        to_device = lambda b: distributed.shard_batch(to_host(b), mesh)  # noqa: E731
    writer = MetricsWriter(os.path.join(workdir, "metrics.jsonl"))
    try:
        for epoch in range(start_epoch, epochs):
            bar = Progress(steps_per_epoch, f"{name} {epoch + 1}/{epochs}", clouds_per_step)
            n, t0 = 0, time.perf_counter()
            # Batches (file reads, preprocessing, ICP in map_fn) are built on a background thread.
            with Prefetcher(batcher.epoch(epoch), depth=2) as batches:
                for i, batch in enumerate(batches):
                    if i >= steps_per_epoch:
                        break
                    state, m = train_step(state, to_device(batch))
                    n += 1
                    faults.point(f"train-step:{name}")
                    if n % log_every == 0 or n == steps_per_epoch:
                        m = jax.device_get(m)
                        rate = bar.update(float(m["loss"]), log_every if n % log_every == 0 else n % log_every)
                        writer.write(int(state.step), m, stage=name, epoch=epoch, clouds_per_s=rate)
            bar.close()
            ckpt.save(int(state.step), state, extra={"epoch": epoch + 1})
            writer.write(int(state.step), {}, stage=name, event="epoch_end", epoch=epoch,
                         seconds=time.perf_counter() - t0, steps=n)
        ckpt.wait_until_finished()
    finally:
        writer.close()
        ckpt.close()
    return state


def run_pretrain(config, source_train, source_val, workdir: str, mesh=None):
    """Pre-train encoder + both heads on a labelled source; returns the trained params.

    source_train, source_val: data.ScanDataset with poses (source_val may be None: no validation).
    workdir: checkpoints under workdir/checkpoints/pretrain, metrics in workdir/metrics.jsonl,
      validation numbers (trained and untrained R@1/R@5/R@1%) in workdir/pretrain_val.json.
    Resumes from the newest checkpoint if one exists.
    mesh: optional device mesh for data-parallel steps (see `run_epochs`); the 3 * tuples_per_batch
      clouds and tuples_per_batch pairs of a batch must split evenly over its devices.
    """
    from geoadapt_jax import distributed
    from geoadapt_jax.data.batching import TupleBatcher
    from geoadapt_jax.data.mining import mine_pairs

    p = resolve(config, "pretrain")
    model_cfg = model_config_of(config)
    pre_cfg = preprocess_config_of(config, model_cfg, source_train.name)
    aug_cfg = augment_config_of(config)
    distributed.check_divisible(int(p["tuples_per_batch"]), mesh, "pretrain.tuples_per_batch")
    os.makedirs(workdir, exist_ok=True)
    labels = mine_pairs(source_train.positions(), p["pos_radius"], p["neg_radius"])
    corr_cfg = CorrespondenceConfig(p["num_corr"], p["corr_max_dist"], p["corr_icp"], p["corr_icp_dist"],
                                    p["corr_icp_iters"], p["seed"])
    # augment=None here: augmentation moves each cloud out of its sensor frame, which would break
    # the pose-based correspondences; the step augments on device after they are found.
    batcher = TupleBatcher(source_train, labels, p["tuples_per_batch"], pre_cfg, augment=None, seed=p["seed"],
                           map_fn=lambda b: batch_correspondences(b, corr_cfg))
    steps = len(batcher) if p["steps_per_epoch"] is None else min(int(p["steps_per_epoch"]), len(batcher))
    if steps < 1:
        raise ValueError(f"run_pretrain: no training batches (dataset {source_train.name!r}, {len(source_train)} scans, "
                         f"{len(labels.valid_anchors())} valid anchors, tuples_per_batch {p['tuples_per_batch']})")
    step_cfg = StepConfig(p["margin"], p["m_p"], p["m_n"], p["lambda_n"], p["local_weight"], p["num_neg"],
                          p["neg_exclude_radius"], aug_cfg)
    if step_cfg.local_weight <= 0:
        raise ValueError(f"run_pretrain: pretrain.local_weight must be > 0 (the local decoder is trained here), got {step_cfg.local_weight}")
    opt = OptimizerConfig(float(p["lr"]), steps, tuple(p["decay_epochs"]), float(p["decay_factor"]), float(p["weight_decay"]))
    tx, schedule, train_step = compiled_step(model_cfg, step_cfg, opt)
    key = jax.random.key(p["seed"])
    params = init_model(jax.random.fold_in(key, 0), model_cfg)
    state = create_train_state(params, tx, jax.random.fold_in(key, 1))

    val_path = os.path.join(workdir, "pretrain_val.json")
    val = {}
    if source_val is not None and not os.path.exists(val_path + ".untrained"):
        val["untrained"] = validate(params, model_cfg, source_val, pre_cfg, p["val_radius"], p["val_max_queries"])
        _write_json(val_path + ".untrained", val["untrained"])
    elif source_val is not None:
        with open(val_path + ".untrained", encoding="utf-8") as f:
            val["untrained"] = json.load(f)

    meta = {"stage": "pretrain", "model": model_cfg.to_dict(), "preprocess": dataclasses.asdict(pre_cfg),
            "augment": None if aug_cfg is None else dataclasses.asdict(aug_cfg), "pretrain": p}
    state = run_epochs(
        name="pretrain", workdir=workdir, state=state, train_step=train_step, batcher=batcher,
        epochs=int(p["epochs"]), steps_per_epoch=steps, clouds_per_step=3 * p["tuples_per_batch"], meta=meta,
        keep=int(p["keep_checkpoints"]), log_every=int(p["log_every"]),
        to_device=lambda b: {k: b[k] for k in DEVICE_KEYS}, mesh=mesh,
    )
    if source_val is not None:
        val["trained"] = validate(state.params, model_cfg, source_val, pre_cfg, p["val_radius"], p["val_max_queries"])
        val["radius_m"] = p["val_radius"]
        _write_json(val_path, val)
    return state.params
