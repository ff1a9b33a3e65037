"""The train step: losses to a jitted, state-donating step (pre-training and re-training).

Loss = batch-hard triplet on the global descriptors (pose labels) + local_weight *
hardest-contrastive on the local features of each (anchor, positive) pair's correspondences
(local_weight 0: triplet only, as in target re-training). Everything random in a step derives
from `state.step_key(state)` = fold_in(run key, step), so a resumed run draws the same keys.

StepConfig's defaults are `train.config.DEFAULTS["pretrain"]`'s; the stages always build it
from their typed section (re-training passes margin and local_weight=0 only).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax

from geoadapt_jax import losses
from geoadapt_jax.models import ModelConfig, PlaceRecognitionNet
from geoadapt_jax.train.config import DEFAULTS as DEFAULTS_TABLE
from geoadapt_jax.train.optim import OptimizerConfig, optimizer_of
from geoadapt_jax.train.state import TrainState, step_key

__all__ = ["DEVICE_KEYS", "TRIPLET_DEVICE_KEYS", "StepConfig", "compiled_step", "device_keys", "make_pretrain_step",
           "make_train_step", "pretrain_loss"]

# Arrays of a batch that go to the device; "index" and "pose" stay on the host.
DEVICE_KEYS = ("xyz", "mask", "pos_mask", "neg_mask", "pairs", "corr", "corr_valid")
# Those of a triplet-only step (local_weight 0: no pairs, no correspondences).
TRIPLET_DEVICE_KEYS = ("xyz", "mask", "pos_mask", "neg_mask")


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


@functools.lru_cache(maxsize=8)
def compiled_step(model_cfg: ModelConfig, step_cfg: StepConfig, opt: OptimizerConfig):
    """(tx, schedule, jitted step) for hashable configs, cached: a second run in the same process
    (a resumed run, a sweep, the tests) reuses the compiled step instead of compiling again."""
    tx, schedule = optimizer_of(opt)
    return tx, schedule, make_train_step(model_cfg, step_cfg, tx, schedule)


def device_keys(cfg: StepConfig) -> tuple:
    """The batch arrays a step of `cfg` reads (DEVICE_KEYS, or TRIPLET_DEVICE_KEYS without the local loss)."""
    return DEVICE_KEYS if cfg.local_weight > 0 else TRIPLET_DEVICE_KEYS
