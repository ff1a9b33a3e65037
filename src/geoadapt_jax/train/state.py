"""The train state: a plain pytree of (step, params, opt_state, rng), and its constructor.

The optimizer (an optax GradientTransformation) is not part of the state: it is rebuilt from
the config, so checkpoints hold arrays only. `rng` is the run's base key as raw uint32 key data
(orbax stores plain arrays); each step derives its own key with `step_key(state)`.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
    """step: [] int32 optimizer steps taken; params: model parameters pytree;
    opt_state: optax state pytree; rng: [2] uint32 raw key data of the run's base key."""

    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array


def create_train_state(params, tx: optax.GradientTransformation, key: jax.Array) -> TrainState:
    """A fresh state at step 0; `key` (a typed key) is stored, not consumed."""
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params),
        rng=jax.random.key_data(key),
    )


def step_key(state: TrainState) -> jax.Array:
    """The key of the current step: fold_in(base key, step). Pure in (rng, step), so a resumed
    run draws exactly the keys an uninterrupted run would."""
    return jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)
