"""The shared resumable epoch loop of every training stage: restore, run epochs, checkpoint, log.

An epoch is ``batcher.epoch(e)`` (a deterministic function of the run's seed and e, built on a
background thread), run through the jitted ``train_step(state, batch) -> (state, metrics)``;
after each epoch the state is checkpointed, so a run resumed from its newest checkpoint ends
with exactly the parameters of an uninterrupted run.

Two on-disk conventions, each kept as the stages have always written it (`CheckpointScheme`):
  STEP_NUMBERED   (pre-training, re-training) a checkpoint is saved as the optimizer step, its
                  extra "epoch" is the number of epochs done;
  EPOCH_NUMBERED  (the GCC) a checkpoint is saved as the index of the epoch just finished, its
                  extra "epoch" is that index.
Two ways of logging to metrics.jsonl (``log``):
  "steps"   every log_every steps a record of the step's metrics (with clouds_per_s), and one
            {"event": "epoch_end", "seconds", "steps"} record an epoch;
  "epochs"  one record an epoch: {"loss": mean of its steps' losses} (each step's loss is read).
Fault points (``faults``): "train-step:<name>" after every step, "train-epoch:<name>" after an
epoch's steps (and its "epochs" record), before its checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable

import jax
import numpy as np

from geoadapt_jax import faults
from geoadapt_jax.data.batching import Prefetcher
from geoadapt_jax.train.checkpoint import CheckpointManager
from geoadapt_jax.train.metrics import MetricsWriter, Progress
from geoadapt_jax.train.state import TrainState

__all__ = ["EPOCH_NUMBERED", "STEP_NUMBERED", "CheckpointScheme", "run_epochs"]


@dataclasses.dataclass(frozen=True)
class CheckpointScheme:
    """How a loop numbers its checkpoints. by_step: saved as the optimizer step with extra
    {"epoch": epochs done}; else saved as the finished epoch's index with {"epoch": that index}."""

    by_step: bool

    def save_args(self, state: TrainState, epoch: int) -> tuple[int, dict]:
        """(checkpoint step, extra) after epoch `epoch` (0-based) is done."""
        if self.by_step:
            return int(state.step), {"epoch": epoch + 1}
        return epoch, {"epoch": epoch}

    def start_epoch(self, extra: dict) -> int:
        """The first epoch to run after a checkpoint with `extra`."""
        if self.by_step:
            return int(extra.get("epoch", 0))
        return int(extra.get("epoch", -1)) + 1


STEP_NUMBERED = CheckpointScheme(by_step=True)
EPOCH_NUMBERED = CheckpointScheme(by_step=False)


def run_epochs(*, name: str, workdir: str, state: TrainState, train_step, batcher, epochs: int,
               steps_per_epoch: int, clouds_per_step: int, meta: dict, keep: int, log_every: int,
               to_device: Callable[[dict], dict], mesh=None, scheme: CheckpointScheme = STEP_NUMBERED,
               log: str = "steps") -> TrainState:
    """Restore the newest checkpoint of workdir/checkpoints/<name>, run the remaining epochs (at
    most steps_per_epoch batches of batcher.epoch(e) each), save after every epoch; returns the
    final state. Metrics go to workdir/metrics.jsonl (``log``, see the module docstring).

    clouds_per_step: what the progress bar counts per step (clouds, or pairs for the GCC).
    meta: the checkpoint folder's config.json; keep: checkpoints kept.
    to_device: batch -> the dict of arrays train_step reads.
    mesh: optional ``distributed.make_mesh`` mesh for data parallelism: the state is replicated
    on its devices and every array of ``to_device(batch)`` is split on its leading (batch) axis,
    so the same jitted ``train_step`` runs partitioned by XLA. None: the default device, as is.
    """
    if log not in ("steps", "epochs"):
        raise ValueError(f"run_epochs: log must be 'steps' or 'epochs', got {log!r}")
    ckpt = CheckpointManager(os.path.join(workdir, "checkpoints", name), meta=meta, max_to_keep=keep)
    restored = ckpt.restore_latest(state)
    start_epoch = 0
    if restored is not None:
        state, extra = restored
        start_epoch = scheme.start_epoch(extra)
    if mesh is not None:
        from geoadapt_jax import distributed

        state = distributed.replicate(state, mesh)
        to_host = to_device
        to_device = lambda b: distributed.shard_batch(to_host(b), mesh)  # noqa: E731
    writer = MetricsWriter(os.path.join(workdir, "metrics.jsonl"))
    try:
        for epoch in range(start_epoch, epochs):
            t0 = time.perf_counter()
            state, n, losses = _run_epoch(name, epoch, epochs, state, train_step, batcher, steps_per_epoch,
                                                   clouds_per_step, log_every, to_device, writer, log)
            if log == "epochs":
                writer.write(int(state.step), {"loss": float(np.mean(losses))}, stage=name, epoch=epoch)
            faults.point(f"train-epoch:{name}")
            step, extra = scheme.save_args(state, epoch)
            ckpt.save(step, state, extra=extra)
            if log == "steps":
                writer.write(int(state.step), {}, stage=name, event="epoch_end", epoch=epoch,
                             seconds=time.perf_counter() - t0, steps=n)
        ckpt.wait_until_finished()
    finally:
        writer.close()
        ckpt.close()
    return state


def _run_epoch(name, epoch, epochs, state, train_step, batcher, steps_per_epoch, clouds_per_step, log_every,
               to_device, writer, log):
    """One epoch's steps -> (state, steps run, per-step losses (log "epochs"; else empty))."""
    bar = Progress(steps_per_epoch, f"{name} {epoch + 1}/{epochs}", clouds_per_step)
    n, losses = 0, []
    # Batches (file reads, preprocessing, ICP in map_fn) are built on a background thread.
    with Prefetcher(batcher.epoch(epoch), depth=2) as batches:
        for i, batch in enumerate(batches):
            if i >= steps_per_epoch:
                break
            state, m = train_step(state, to_device(batch))
            n += 1
            if log == "epochs":
                losses.append(float(m["loss"]))
            faults.point(f"train-step:{name}")
            if n % log_every == 0 or n == steps_per_epoch:
                m = jax.device_get(m)
                rate = bar.update(float(m["loss"]), log_every if n % log_every == 0 else n % log_every)
                if log == "steps":
                    writer.write(int(state.step), m, stage=name, epoch=epoch, clouds_per_s=rate)
    bar.close()
    return state, n, losses
