"""Orbax checkpoints of a train state, a checksum manifest per step, and a `config.json` beside them.

`CheckpointManager(dir, meta)` saves a pytree (usually a `TrainState`) and a small JSON of loop
bookkeeping (epoch, ...) per step, keeps the last few, and restores the newest intact one.

What holds after a kill, a damaged disk or a full one:
* Orbax writes each step to a temporary folder and renames it when complete, so a kill never
  leaves a half-written step that a restore would pick; a writer's manager removes the
  temporary folders of killed saves.
* After a step is saved, the sha256 of every file in it goes to ``checksums/<step>.json``
  (orbax checks only its own shard index, so a flipped bit in the array data would restore
  silently). ``restore_latest`` verifies the newest step first; a step that is truncated, has a
  flipped bit or lost a file is reported ("step 3 is damaged (...); falling back to step 2"),
  moved aside to ``<dir>.damaged/`` (writers only) and the next older step is tried. A step
  saved before its manifest (killed in between) is trusted as orbax left it.
* A save the file system refuses (full, read-only) raises ``atomic.WriteError`` naming the
  folder; the steps saved before are untouched.

`config.json` records what is needed to rebuild the model that produced the weights (model
config, preprocessing, package version), written atomically.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import pathlib
import shutil
import time
from typing import Any

import jax
import orbax.checkpoint as ocp

import geoadapt_jax
from geoadapt_jax import atomic, faults

META_FILE = "config.json"
MANIFEST_DIR = "checksums"

log = logging.getLogger(__name__)


def read_checkpoint_meta(directory: str | os.PathLike) -> dict:
    """The config.json of a checkpoint folder (FileNotFoundError naming the path when absent,
    io.DataFormatError when it is not a JSON object)."""
    from geoadapt_jax.io import DataFormatError

    path = os.path.join(os.fspath(directory), META_FILE)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no {META_FILE} in checkpoint folder {directory!s}: not written by CheckpointManager?")
    try:
        with open(path, encoding="utf-8") as f:
            meta = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        raise DataFormatError(f"{path}: expected the checkpoint's JSON metadata, could not parse it ({e}); the file "
                              f"is damaged") from e
    if not isinstance(meta, dict):
        raise DataFormatError(f"{path}: expected a JSON object of checkpoint metadata, saw a {type(meta).__name__}")
    return meta


def _step_files(step_dir: pathlib.Path) -> dict[str, str]:
    return {str(p.relative_to(step_dir)): atomic.sha256_file(p) for p in sorted(step_dir.rglob("*")) if p.is_file()}


class CheckpointManager:
    """Thin wrapper over `ocp.CheckpointManager` with a state item and a JSON item per step.

    directory: checkpoint folder (created); made absolute, as orbax requires.
    meta: JSON-able dict written to directory/config.json; "package_version" is added. A manager
      given meta is a writer: it removes temporary folders of killed saves and moves damaged
      steps aside; without meta it only reads.
    max_to_keep: how many of the newest steps survive.
    label: its name in ``faults`` points (``checkpoint-save:<label>``); default the folder's name.
    """

    def __init__(self, directory: str | os.PathLike, meta: dict | None = None, max_to_keep: int = 3,
                 label: str | None = None):
        self.directory = os.path.abspath(os.fspath(directory))
        self.label = label or os.path.basename(self.directory)
        self.writer = meta is not None
        self.damaged: list[tuple[int, str]] = []  # (step, reason) of steps a restore found damaged
        self._save_error: atomic.WriteError | None = None
        try:
            os.makedirs(self.directory, exist_ok=True)
        except OSError as e:
            raise atomic.WriteError(self.directory, e) from e
        if meta is not None:
            atomic.write_json(os.path.join(self.directory, META_FILE),
                              {**meta, "package_version": geoadapt_jax.__version__}, indent=2, sort_keys=True,
                              default=str)
        self._mgr = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                                 cleanup_tmp_directories=self.writer),
            item_names=("state", "extra"),
        )

    # ----------------------------------------------------------------------- saving
    def save(self, step: int, state: Any, extra: dict | None = None, force: bool = False) -> bool:
        """Save `state` (a pytree of arrays) and `extra` (JSON) as `step`, then its checksums.

        Returns whether a step was written. Raises atomic.WriteError when the file system refuses
        the write (earlier steps are untouched).
        """
        step = int(step)
        faults.point(f"checkpoint-save:{self.label}")
        try:
            saved = self._mgr.save(
                step,
                args=ocp.args.Composite(state=ocp.args.StandardSave(state), extra=ocp.args.JsonSave(extra or {})),
                force=force,
            )
            self._mgr.wait_until_finished()
        except Exception as e:  # orbax reports file-system errors under several types
            self._save_error = self._write_error(step, e)
            raise self._save_error from e
        if saved:
            self._write_manifest(step)
            faults.point(f"checkpoint-saved:{self.label}")
        return saved

    def _write_error(self, step: int, e: Exception) -> atomic.WriteError:
        text = str(e)
        code = getattr(e, "errno", None)
        if code is None:
            code = next((c for c, s in ((errno.ENOSPC, "No space left"), (errno.EROFS, "Read-only file system"),
                                        (errno.EACCES, "Permission denied"), (errno.EDQUOT, "quota")) if s in text),
                        None)
        reason = None if code is not None else f"{type(e).__name__}: {text[:300]}"
        return atomic.WriteError(os.path.join(self.directory, str(step)), OSError(code or errno.EIO, text[:300]),
                                 reason=reason)

    def _manifest_path(self, step: int) -> pathlib.Path:
        return pathlib.Path(self.directory) / MANIFEST_DIR / f"{int(step)}.json"

    def _write_manifest(self, step: int) -> None:
        step_dir = pathlib.Path(self.directory) / str(step)
        if not step_dir.is_dir():
            return
        atomic.write_json(self._manifest_path(step), {"step": step, "files": _step_files(step_dir)}, indent=1)
        kept = {str(s) for s in self._mgr.all_steps()}
        for m in (pathlib.Path(self.directory) / MANIFEST_DIR).glob("*.json"):
            if m.stem not in kept:
                m.unlink(missing_ok=True)

    # ----------------------------------------------------------------------- checking
    def verify(self, step: int) -> str | None:
        """Why `step` is damaged, or None when its files match its manifest (or it has none)."""
        mpath = self._manifest_path(step)
        if not mpath.is_file():
            return None  # saved before its manifest was written (killed between), or by an older version
        try:
            files = json.loads(mpath.read_text())["files"]
        except (OSError, ValueError, KeyError, TypeError):
            return f"its checksum manifest {mpath} is unreadable"
        step_dir = pathlib.Path(self.directory) / str(step)
        for rel, digest in files.items():
            f = step_dir / rel
            if not f.is_file():
                return f"{f} is missing"
            if atomic.sha256_file(f) != digest:
                return f"{f} does not match its recorded sha256 (truncated or altered)"
        return None

    def latest_step(self) -> int | None:
        return self._mgr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._mgr.all_steps())

    def restore(self, step: int, template: Any) -> tuple[Any, dict]:
        """(state, extra) of `step`; `template` gives the tree structure, shapes and dtypes."""
        abstract = None if template is None else jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        out = self._mgr.restore(
            int(step),
            args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), extra=ocp.args.JsonRestore()),
        )
        return out["state"], dict(out["extra"] or {})

    def restore_latest(self, template: Any) -> tuple[Any, dict] | None:
        """(state, extra) of the newest intact step, or None if there is none.

        Damaged steps (see the module docstring) are reported with a warning, listed in
        ``self.damaged`` and skipped for the next older one; a writer moves them aside so that
        the run can save those steps again. A step whose checksums match but that does not fit
        ``template`` raises (that is another model, not damage).
        """
        steps = sorted(self.all_steps(), reverse=True)
        for i, step in enumerate(steps):
            problem = self.verify(step)
            if problem is None:
                try:
                    return self.restore(step, template)
                except Exception as e:
                    if self._manifest_path(step).is_file():
                        raise
                    problem = f"orbax could not restore it: {type(e).__name__}: {str(e)[:200]}"
            nxt = steps[i + 1] if i + 1 < len(steps) else None
            log.warning("%s: checkpoint step %d is damaged (%s); %s", self.directory, step, problem,
                        f"falling back to step {nxt}" if nxt is not None else "no earlier step to fall back to")
            self.damaged.append((step, problem))
            if self.writer:
                self._move_aside(step)
        return None

    def _move_aside(self, step: int) -> None:
        src = pathlib.Path(self.directory) / str(step)
        dst = pathlib.Path(f"{self.directory}.damaged") / f"{step}.{int(time.time())}"
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(src), str(dst))
        self._manifest_path(step).unlink(missing_ok=True)
        self._mgr.reload()
        log.warning("%s: moved the damaged step %d to %s", self.directory, step, dst)

    def wait_until_finished(self) -> None:
        self._mgr.wait_until_finished()

    def close(self) -> None:
        try:
            self._mgr.wait_until_finished()
            self._mgr.close()
        except Exception as e:
            if self._save_error is None:
                raise self._write_error(self.latest_step() or 0, e) from e
            # orbax repeats the error of the save that failed, which save() has raised already

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
