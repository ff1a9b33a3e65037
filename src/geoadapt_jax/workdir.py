"""A workdir on disk: its lock, stage markers, parameter files and JSON outputs.

A run of the main job (``pipeline.run_experiment``) keeps everything in one folder:

    W/config.json             the experiment config as run
    W/stages/<stage>.json     a completed stage's marker (sha256 of its outputs and inputs)
    W/bundles/<stage>/        a stage's parameters as a model bundle (``checkpoints.save_bundle``:
                              the model, its preprocessing, and the GCC once there is one)
    W/checkpoints/<stage>/    its orbax training checkpoints (resume)

Bundles are the one parameter format: each is what ``geoadapt embed / evaluate / index --checkpoint``
takes, and ``checkpoints.load_bundle(W)`` picks the newest of them. Workdirs of earlier versions
hold ``W/params/<stage>.msgpack`` instead (flax msgpack of the parameter tree); ``stage_params``
and ``Run.load_stage`` still read those, and nothing writes them any more.

This module owns that layout and nothing else: no stage logic, no datasets.
"""

from __future__ import annotations

import json
import os
import pathlib
import time
from typing import Any

import numpy as np

from geoadapt_jax import atomic, faults

__all__ = ["STAGE_PARTS", "Run", "jax_to_numpy", "load_params", "read_json", "stage_params", "tree_digest", "write_json"]

# Which part of a stage's bundle is the stage's own output: the GCC stage's bundle holds the
# pre-trained model it was trained on, and its own parameters are the classifier's.
STAGE_PARTS = {"pretrain": "model", "gcc": "gcc", "adapt": "model", "supervised": "model"}


def write_json(path: pathlib.Path, obj: Any) -> None:
    """Replaces ``path`` with ``obj`` as indented JSON (numpy scalars and arrays as numbers and lists), atomically."""
    atomic.write_json(path, obj, indent=2, default=_jsonable)


def _jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x)}")


def _say(msg: str) -> None:
    print(f"[geoadapt] {msg}", flush=True)


def load_params(path: pathlib.Path):
    """Reads a parameter pytree from a ``params/<stage>.msgpack`` of an earlier version's workdir
    (flax msgpack; nested dicts of numpy arrays).

    Raises DataFormatError naming the file when it does not decode (truncated, damaged).
    """
    from flax import serialization

    from geoadapt_jax.io import DataFormatError

    with open(path, "rb") as f:
        data = f.read()
    try:
        tree = serialization.msgpack_restore(data)
    except Exception as e:  # msgpack raises several unrelated types on damaged input
        raise DataFormatError(f"{path}: expected a parameter tree in flax msgpack, could not decode "
                              f"{len(data)} bytes ({type(e).__name__}: {e})") from e
    if not isinstance(tree, dict):
        raise DataFormatError(f"{path}: expected a parameter tree (a mapping), decoded a {type(tree).__name__}")
    return tree


def stage_params(workdir, stage: str):
    """The parameters a completed stage of a workdir wrote: its bundle's model (pretrain, adapt,
    supervised) or GCC (gcc) parameters, from ``W/bundles/<stage>``, or from the
    ``W/params/<stage>.msgpack`` of a workdir written by an earlier version.

    Raises FileNotFoundError naming both places when the stage wrote neither.
    """
    from geoadapt_jax.checkpoints import load_bundle

    workdir = pathlib.Path(workdir)
    if stage not in STAGE_PARTS:
        raise ValueError(f"stage {stage!r} writes no parameters; those that do: {sorted(STAGE_PARTS)}")
    bundle, legacy = workdir / "bundles" / stage, workdir / "params" / f"{stage}.msgpack"
    if bundle.is_dir():
        b = load_bundle(bundle)
        return b.params if STAGE_PARTS[stage] == "model" else b.gcc_params
    if legacy.is_file():
        return load_params(legacy)
    raise FileNotFoundError(f"{workdir}: stage {stage!r} wrote no parameters (neither {bundle} nor {legacy})")


def jax_to_numpy(tree):
    import jax

    return jax.tree.map(lambda x: np.array(x, copy=True), tree)


class Run:
    """Book-keeping of one experiment run in a workdir: the lock, markers, timings, params files.

    Taking a ``Run`` takes the workdir's lock (``locking.FolderLock``): a second process on the
    same workdir stops with ``locking.FolderBusyError`` naming the holder; the lock of a killed
    process is taken over. Release it with ``close()`` (or use the Run as a context manager).
    ``lock=False`` is for the processes of a multi-host run other than the first, which write
    their own files under the lock process 0 holds.

    A stage marker ``stages/<stage>.json`` is written after the stage's outputs and records the
    sha256 of each of them and of the files it was computed from. ``done(stage)`` trusts a marker
    only while every one of those files still has its recorded checksum; otherwise it says which
    file is missing, damaged or changed, and the stage runs again (resuming from its newest
    intact checkpoint, so a completed stage recomputes its outputs in seconds).
    """

    def __init__(self, workdir, lock: bool = True):
        from geoadapt_jax import locking

        self.workdir = pathlib.Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._lock = locking.FolderLock(self.workdir, "workdir").acquire() if lock else None
        (self.workdir / "stages").mkdir(exist_ok=True)
        if lock:
            # Half-written files of a killed run (never under a final name): safe to remove under the lock.
            for d in [self.workdir, *(q for q in self.workdir.rglob("*") if q.is_dir())]:
                atomic.remove_stale_temps(d)

    def close(self) -> None:
        """Releases the workdir's lock."""
        if self._lock is not None:
            self._lock.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _rel(self, path) -> str:
        path = pathlib.Path(path)
        try:
            return str(path.resolve().relative_to(self.workdir.resolve()))
        except ValueError:
            return str(path)

    def digest(self, path) -> str | None:
        """sha256 of a file (relative paths are under the workdir); None when it does not exist."""
        path = self.workdir / path
        return atomic.sha256_file(path) if path.is_file() else None

    def done(self, stage: str, inputs: dict | None = None) -> dict | None:
        """The stage's marker if the stage completed and its outputs are intact, else None.

        inputs: {name: sha256} of what the stage is computed from now (see ``mark``); a marker
        recorded from other inputs is not trusted either.
        """
        p = self.workdir / "stages" / f"{stage}.json"
        if not p.is_file():
            return None
        try:
            marker = json.loads(p.read_text())
            if not isinstance(marker, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as e:
            _say(f"WARNING stage {stage}: its marker {p} is unreadable ({e}); running the stage again")
            return None
        outputs = marker.get("outputs")
        if outputs is None:
            return marker  # a marker written before outputs were recorded: trusted as it was then
        for rel, digest in outputs.items():
            f = self.workdir / rel
            problem = None
            if not f.is_file():
                problem = "is missing"
            elif atomic.sha256_file(f) != digest:
                problem = "does not match the checksum its stage recorded (damaged or changed since)"
            if problem:
                _say(f"WARNING stage {stage}: its output {f} {problem}; running the stage again")
                return None
        for name, digest in (inputs or {}).items():
            was = (marker.get("inputs") or {}).get(name)
            if was is not None and was != digest:
                _say(f"WARNING stage {stage}: it was computed from another {name} than the one there now; "
                     f"running the stage again")
                self.discard_checkpoints(stage)
                return None
        return marker

    def marked(self, stage: str) -> bool:
        """Whether the stage has a marker file (it completed once; ``done`` says if it still holds)."""
        return (self.workdir / "stages" / f"{stage}.json").is_file()

    def discard_checkpoints(self, stage: str) -> None:
        """Moves checkpoints/<stage> aside (its steps were trained from other inputs)."""
        ck = self.workdir / "checkpoints" / stage
        if ck.is_dir():
            aside = ck.with_name(f"{stage}.stale.{int(time.time())}")
            os.replace(ck, aside)
            _say(f"  its checkpoints were moved to {aside}")

    def mark(self, stage: str, seconds: float, outputs=(), inputs: dict | None = None, **info) -> None:
        """Writes the stage's marker, with the sha256 of each output file (paths) and the inputs
        ({name: sha256}) it was computed from."""
        digests = {self._rel(o): atomic.sha256_file(o) for o in outputs}
        write_json(self.workdir / "stages" / f"{stage}.json",
                    {"stage": stage, "seconds": seconds, **info, "outputs": digests, "inputs": dict(inputs or {})})
        faults.point(f"stage-done:{stage}")

    def bundle_path(self, stage: str) -> pathlib.Path:
        """``W/bundles/<stage>``: where the stage writes its parameters."""
        return self.workdir / "bundles" / stage

    def save_stage(self, stage: str, model_cfg, preprocess_cfg, params, gcc_cfg=None, gcc_params=None) -> list:
        """Writes the stage's bundle (``checkpoints.save_bundle``; a bundle of an earlier attempt
        of the stage is replaced) and returns its files, for the stage's marker. Every process of
        a multi-host run calls it (orbax saves collectively); only the first removes the old one."""
        import shutil

        from geoadapt_jax import distributed
        from geoadapt_jax.checkpoints import save_bundle

        path = self.bundle_path(stage)
        if path.exists() and distributed.is_main_process():
            shutil.rmtree(path)  # an earlier attempt's, which its marker no longer vouches for
        distributed.sync(f"bundle-cleared:{stage}")
        path.parent.mkdir(exist_ok=True)
        save_bundle(path, model_cfg, preprocess_cfg, params, gcc_cfg, gcc_params,
                    meta={"stage": stage})
        return self.stage_files(stage)

    def stage_files(self, stage: str) -> list:
        """Every file of the stage's bundle, sorted (what its marker records checksums of)."""
        return sorted(p for p in self.bundle_path(stage).rglob("*") if p.is_file())

    def load_stage(self, stage: str):
        """The parameters the stage wrote (see :func:`stage_params`)."""
        return stage_params(self.workdir, stage)

    def timings(self) -> dict:
        out = {}
        for p in sorted((self.workdir / "stages").glob("*.json")):
            try:
                d = json.loads(p.read_text())
                out[d["stage"]] = round(float(d["seconds"]), 1)
            except (OSError, ValueError, KeyError, TypeError):
                continue  # an unreadable marker is reported by done()
        return out


def tree_digest(tree) -> str:
    """sha256 of a pytree's structure and leaf values (dtype, shape and bytes of every leaf, in
    path order): what a stage marker records of the parameters a stage was computed from."""
    import hashlib

    import jax

    h = hashlib.sha256()
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    for path, leaf in leaves:
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def read_json(path: pathlib.Path) -> dict:
    """A JSON object written by a stage, or {} when the file is missing or unreadable."""
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except ValueError:
        return {}
