"""Orbax checkpoints of a train state, plus a self-describing `config.json` beside them.

`CheckpointManager(dir, meta)` saves a pytree (usually a `TrainState`) and a small JSON of loop
bookkeeping (epoch, ...) per step, keeps the last few, and restores the latest. Orbax writes
each step to a temporary folder and renames it when complete, so a kill never leaves a
half-written checkpoint that `restore_latest` would pick up. `config.json` records what is
needed to rebuild the model that produced the weights (model config, preprocessing, package
version), written atomically (tmp file + rename).
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import orbax.checkpoint as ocp

import geoadapt_jax

META_FILE = "config.json"


def _write_json_atomic(path: str, obj: Any) -> None:
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2, sort_keys=True, default=str)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_checkpoint_meta(directory: str | os.PathLike) -> dict:
    """The config.json of a checkpoint folder (raises FileNotFoundError naming the path)."""
    path = os.path.join(os.fspath(directory), META_FILE)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no {META_FILE} in checkpoint folder {directory!s}: not written by CheckpointManager?")
    with open(path, encoding="utf-8") as f:
        return json.load(f)


class CheckpointManager:
    """Thin wrapper over `ocp.CheckpointManager` with a state item and a JSON item per step.

    directory: checkpoint folder (created); made absolute, as orbax requires.
    meta: JSON-able dict written to directory/config.json; "package_version" is added.
    max_to_keep: how many of the newest steps survive.
    """

    def __init__(self, directory: str | os.PathLike, meta: dict | None = None, max_to_keep: int = 3):
        self.directory = os.path.abspath(os.fspath(directory))
        os.makedirs(self.directory, exist_ok=True)
        if meta is not None:
            _write_json_atomic(
                os.path.join(self.directory, META_FILE),
                {**meta, "package_version": geoadapt_jax.__version__},
            )
        self._mgr = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
            item_names=("state", "extra"),
        )

    def save(self, step: int, state: Any, extra: dict | None = None, force: bool = False) -> bool:
        """Start saving `state` (a pytree of arrays) and `extra` (JSON) as `step`; asynchronous."""
        return self._mgr.save(
            int(step),
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), extra=ocp.args.JsonSave(extra or {})),
            force=force,
        )

    def latest_step(self) -> int | None:
        return self._mgr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._mgr.all_steps())

    def restore(self, step: int, template: Any) -> tuple[Any, dict]:
        """(state, extra) of `step`; `template` gives the tree structure, shapes and dtypes."""
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        out = self._mgr.restore(
            int(step),
            args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), extra=ocp.args.JsonRestore()),
        )
        return out["state"], dict(out["extra"] or {})

    def restore_latest(self, template: Any) -> tuple[Any, dict] | None:
        """(state, extra) of the newest complete step, or None if there is none."""
        step = self.latest_step()
        return None if step is None else self.restore(step, template)

    def wait_until_finished(self) -> None:
        self._mgr.wait_until_finished()

    def close(self) -> None:
        self._mgr.wait_until_finished()
        self._mgr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
