"""Runs a GeoAdapt experiment: pre-train, GCC, pseudo-label, adapt, evaluate, report.

Usage:
  python -m experiments.run --config=experiments/synthetic_urban_to_forest.py --workdir=workdir/demo
  python -m experiments.run --config=experiments/mulran_to_wild.py:karawatha \
      --config.target.root=/data/wild_places --config.source.root=/data/mulran --workdir=runs/m2k
  python -m experiments.run --config=experiments/synthetic_urban_to_forest.py:smoke --stages=pretrain,gcc

Every stage is skipped when its output exists in the workdir and resumes from its last
checkpoint after a kill. This file only parses flags; the work is in
:func:`geoadapt_jax.pipeline.run_experiment`, which tests call directly.
"""

from __future__ import annotations

import sys

from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", None, "Experiment config file.", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Where checkpoints, pseudo-labels and the report go.")
_STAGES = flags.DEFINE_string(
    "stages", None,
    "Comma-separated stages to run (pretrain,gcc,pseudo_label,adapt,supervised,evaluate); default: the config's.",
)
flags.mark_flags_as_required(["config"])


def main(argv):
    del argv
    from geoadapt_jax.allocator import tune_allocator

    tune_allocator()  # before JAX runs anything: XLA's step buffers stay mapped (geoadapt_jax.allocator)
    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
    from geoadapt_jax import pipeline
    from geoadapt_jax.atomic import WriteError
    from geoadapt_jax.locking import FolderBusyError

    config = _CONFIG.value
    workdir = _WORKDIR.value or f"workdir/{config.experiment}"
    stages = _STAGES.value.split(",") if _STAGES.value else None
    try:
        pipeline.run_experiment(config, workdir, stages=stages)
    except (FolderBusyError, WriteError) as exc:
        # A workdir in use, a full or read-only disk: one line, no traceback (earlier outputs stand).
        print(f"experiments.run: {exc}", file=sys.stderr, flush=True)
        sys.exit(2)


if __name__ == "__main__":
    app.run(main)
