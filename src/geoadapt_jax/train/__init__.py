"""Training machinery: train state, jitted steps, resumable loops, orbax checkpoints, logging.

Modules by concern: config (sections, defaults, typed stage configs), optim (optimisers, frozen
parameter groups), step (losses to the jitted step), loop (the shared epoch loop), and the stage
drivers pretrain, gcc_stage and adapt, which import those and not each other.
"""

from geoadapt_jax.train.adapt import run_adapt
from geoadapt_jax.train.checkpoint import CheckpointManager, read_checkpoint_meta
from geoadapt_jax.train.gcc_stage import run_gcc_training
from geoadapt_jax.train.correspondences import CorrespondenceConfig, batch_correspondences, find_correspondences
from geoadapt_jax.train.metrics import MetricsWriter, Progress, read_metrics
from geoadapt_jax.train.pretrain import run_pretrain
from geoadapt_jax.train.schedules import cosine, step_decay
from geoadapt_jax.train.state import TrainState, create_train_state, step_key
from geoadapt_jax.train.step import StepConfig, make_pretrain_step, make_train_step, pretrain_loss

__all__ = [
    "CheckpointManager", "CorrespondenceConfig", "MetricsWriter", "Progress", "StepConfig", "TrainState",
    "batch_correspondences", "cosine", "create_train_state", "find_correspondences", "make_pretrain_step",
    "make_train_step", "pretrain_loss", "read_checkpoint_meta", "read_metrics", "run_adapt", "run_gcc_training",
    "run_pretrain",
    "step_decay", "step_key",
]
