"""Optimisers of the train steps: Adam(W) with step decay, and parameter groups kept frozen.

A frozen group is a top-level entry of the params dict, named (e.g. ``models.LOCAL_DECODER``):
``optax.multi_transform`` gives its leaves zero updates, so they come out of training exactly as
they went in. Target re-training freezes the local decoder this way.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import optax

from geoadapt_jax.models import LOCAL_DECODER
from geoadapt_jax.train import schedules

__all__ = ["OptimizerConfig", "frozen_groups", "local_decoder_frozen", "make_optimizer", "optimizer_of"]


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """Adam with step decay (hashable, a key of `step.compiled_step`'s cache).

    lr: initial learning rate; steps_per_epoch: optimizer steps per epoch; decay_epochs: epochs
    at which lr *= decay_factor; weight_decay: decoupled (0 = plain Adam).
    frozen: names of top-level parameter groups that get zero updates.
    freeze_local: shorthand for frozen=(models.LOCAL_DECODER,); either way both fields agree
      after construction (frozen holds the local decoder, freeze_local is True).
    """

    lr: float
    steps_per_epoch: int
    decay_epochs: tuple = ()
    decay_factor: float = 0.1
    weight_decay: float = 0.0
    freeze_local: bool = False
    frozen: tuple = ()

    def __post_init__(self):
        frozen = tuple(self.frozen)
        if self.freeze_local and LOCAL_DECODER not in frozen:
            frozen = frozen + (LOCAL_DECODER,)
        object.__setattr__(self, "frozen", frozen)
        object.__setattr__(self, "freeze_local", LOCAL_DECODER in frozen)


def frozen_groups(params, names) -> dict:
    """Pytree of bools over params (a dict of groups): True on every leaf of the groups `names`."""
    names = tuple(names)
    return {k: jax.tree.map(lambda _: k in names, v) for k, v in params.items()}


def local_decoder_frozen(params):
    """Pytree of bools over params: True on every leaf of the local decoder."""
    return frozen_groups(params, (LOCAL_DECODER,))


def make_optimizer(lr: float, steps_per_epoch: int, decay_epochs, decay_factor: float, weight_decay: float,
                   frozen: Callable | None = None):
    """(tx, schedule): Adam(W) with step decay; `frozen(params) -> pytree of bool` marks leaves kept fixed."""
    schedule = schedules.step_decay(lr, steps_per_epoch, decay_epochs, decay_factor)
    tx = optax.adamw(schedule, weight_decay=weight_decay) if weight_decay else optax.adam(schedule)
    if frozen is not None:
        tx = optax.multi_transform(
            {"train": tx, "frozen": optax.set_to_zero()},
            lambda p: jax.tree.map(lambda f: "frozen" if f else "train", frozen(p)),
        )
    return tx, schedule


def optimizer_of(opt: OptimizerConfig):
    """(tx, schedule) of an OptimizerConfig."""
    if not opt.frozen:
        frozen = None
    elif opt.frozen == (LOCAL_DECODER,):
        frozen = local_decoder_frozen
    else:
        names = opt.frozen
        frozen = lambda p: frozen_groups(p, names)  # noqa: E731
    return make_optimizer(opt.lr, opt.steps_per_epoch, opt.decay_epochs, opt.decay_factor, opt.weight_decay,
                          frozen=frozen)
