"""Learning-rate schedules of the paper's stages, as optax schedules of the optimizer step.

Source pre-training: 1e-3, /10 at epochs 30 and 60 (step decay); GCC: 0.01 with cosine decay;
target re-training: 1e-4, /10 at epoch 25. Epoch boundaries become step boundaries with the
number of optimizer steps per epoch, which the loops know.
"""

from __future__ import annotations

from typing import Sequence

import optax


def step_decay(base_lr: float, steps_per_epoch: int, decay_epochs: Sequence[int], factor: float = 0.1):
    """lr = base_lr * factor^(number of decay epochs passed); boundaries at epoch*steps_per_epoch."""
    if steps_per_epoch < 1:
        raise ValueError(f"step_decay: steps_per_epoch must be >= 1, got {steps_per_epoch}")
    bounds = {}
    for e in sorted(int(e) for e in decay_epochs):
        s = e * steps_per_epoch
        bounds[s] = bounds.get(s, 1.0) * factor
    return optax.piecewise_constant_schedule(base_lr, bounds)


def cosine(base_lr: float, total_steps: int, alpha: float = 0.0):
    """Cosine decay from base_lr to alpha*base_lr over total_steps optimizer steps."""
    return optax.cosine_decay_schedule(base_lr, max(int(total_steps), 1), alpha)
