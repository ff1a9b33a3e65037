"""Self-describing model bundles: weights + everything needed to use them on new data.

A bundle is one folder written by `train.CheckpointManager` (orbax, atomic per step, with a
sha256 manifest per step that loading verifies: a damaged step is reported and an older intact
one loaded, or loading stops with a message naming the damaged file):

    BUNDLE/config.json      {"kind": "geoadapt_bundle", "model": ModelConfig fields,
                             "preprocess": PreprocessConfig fields, "gcc": GCCConfig fields or
                             null, "package_version", "meta": free-form provenance}
    BUNDLE/0/state/...      {"model": model params, "gcc": GCC params or {}}
    BUNDLE/checksums/0.json sha256 of every file of step 0

`load_bundle` rebuilds the configs from config.json, derives the parameter template from them
with `jax.eval_shape` (nothing is allocated before the restore) and returns a `Bundle`. It also
reads the checkpoints a training run leaves in its workdir (``W/checkpoints/{pretrain,adapt}``
hold a `TrainState`, ``W/checkpoints/gcc`` the classifier) and the bundles a pipeline run writes
per stage (``W/bundles/<stage>``), so ``load_bundle(W)`` works on the output of ``make demo`` or
of ``geoadapt adapt`` directly.

`check_preprocessing` compares the preprocessing a bundle was trained with against a dataset's
(or a config's) before any work starts, and names both values of every field that differs.

This module writes no second checkpoint format: arrays go through orbax, configs through the
JSON that `CheckpointManager` already writes.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, NamedTuple

import jax
import numpy as np

import geoadapt_jax
from geoadapt_jax.data.preprocess import PreprocessConfig
from geoadapt_jax.gcc import GCCConfig, init_gcc
from geoadapt_jax.gcc import from_config as gcc_from_config
from geoadapt_jax.models import ModelConfig, init_model
from geoadapt_jax.train.checkpoint import META_FILE, CheckpointManager, read_checkpoint_meta

__all__ = [
    "BUNDLE_KIND",
    "Bundle",
    "PreprocessingMismatchError",
    "check_preprocessing",
    "load_bundle",
    "save_bundle",
]

BUNDLE_KIND = "geoadapt_bundle"
# Fields whose difference changes what the model sees. `capacity` only bounds the host buffer
# (scans beyond it are subsampled before voxelisation), so it is reported but never an error.
_SEMANTIC_FIELDS = ("voxel_size", "min_range", "max_range", "num_points")


class PreprocessingMismatchError(ValueError):
    """A bundle is being used on data preprocessed differently from its training data."""


class Bundle(NamedTuple):
    """Everything needed to embed and verify clouds with a trained model.

    model_cfg: ModelConfig; preprocess_cfg: PreprocessConfig (what the model was trained on).
    params: model parameters pytree (encoder, global head, local decoder).
    gcc_cfg: GCCConfig or None; gcc_params: GCC MLP parameters pytree or None.
    meta: dict, the bundle's config.json (provenance, package version, "path").
    """

    model_cfg: ModelConfig
    preprocess_cfg: PreprocessConfig
    params: Any
    gcc_cfg: GCCConfig | None
    gcc_params: Any
    meta: dict

    @property
    def path(self) -> str | None:
        return self.meta.get("path")


def _gcc_cfg_from(d: dict | None) -> GCCConfig | None:
    if d is None:
        return None
    return gcc_from_config(d)  # tuples "hidden"; drops host-tuning keys of older bundles


def _preprocess_from(d: dict) -> PreprocessConfig:
    return PreprocessConfig(**d)


def save_bundle(path, model_cfg: ModelConfig, preprocess_cfg: PreprocessConfig, params, gcc_cfg: GCCConfig | None = None,
                gcc_params=None, meta: dict | None = None) -> str:
    """Write a bundle folder (see the module docstring); returns its absolute path.

    Args:
      path: folder to create; an existing bundle there is replaced by a new step (the previous
        one is kept by orbax until the new one is complete).
      model_cfg, preprocess_cfg: the configs the params were trained with.
      params: model parameters pytree; gcc_cfg / gcc_params: optional classifier (both or none).
      meta: JSON-able provenance (source dataset, training run, ...).
    """
    if (gcc_cfg is None) != (gcc_params is None):
        raise ValueError("save_bundle: pass both gcc_cfg and gcc_params, or neither")
    if preprocess_cfg.num_points != model_cfg.num_points:
        raise ValueError(
            f"save_bundle: preprocess num_points ({preprocess_cfg.num_points}) must equal model num_points "
            f"({model_cfg.num_points})"
        )
    path = os.path.abspath(os.fspath(path))
    config = {
        "kind": BUNDLE_KIND,
        "model": model_cfg.to_dict(),
        "preprocess": dataclasses.asdict(preprocess_cfg),
        "gcc": None if gcc_cfg is None else dataclasses.asdict(gcc_cfg),
        "meta": dict(meta or {}),
    }
    with CheckpointManager(path, meta=config, max_to_keep=1, label=f"bundle:{os.path.basename(path)}") as mgr:
        step = (mgr.latest_step() or 0) + 1 if mgr.latest_step() is not None else 0
        mgr.save(step, {"model": params, "gcc": {} if gcc_params is None else gcc_params}, force=True)
        mgr.wait_until_finished()
    return path


def _abstract_model(model_cfg: ModelConfig):
    return jax.eval_shape(lambda k: init_model(k, model_cfg), jax.random.key(0))


def _abstract_gcc(gcc_cfg: GCCConfig):
    return jax.eval_shape(lambda k: init_gcc(k, gcc_cfg), jax.random.key(0))


def _restore(directory: str, template):
    # A reader: a damaged newest step is reported and an older intact one used; nothing is moved.
    mgr = CheckpointManager(directory)
    try:
        out = mgr.restore_latest(template)
    finally:
        mgr.close()
    if out is None and mgr.damaged:
        from geoadapt_jax.io import DataFormatError

        raise DataFormatError(f"checkpoint {directory}: no intact step to load; "
                              + "; ".join(f"step {s}: {why}" for s, why in mgr.damaged))
    if out is None:
        raise FileNotFoundError(f"{directory}: {META_FILE} is there but no complete checkpoint step (interrupted save?)")
    return out[0]


def _load_bundle_dir(path: str, meta: dict) -> Bundle:
    model_cfg = ModelConfig.from_config(meta["model"])
    pre_cfg = _preprocess_from(meta["preprocess"])
    gcc_cfg = _gcc_cfg_from(meta.get("gcc"))
    template = {"model": _abstract_model(model_cfg), "gcc": {} if gcc_cfg is None else _abstract_gcc(gcc_cfg)}
    state = _restore(path, template)
    return Bundle(model_cfg, pre_cfg, state["model"], gcc_cfg, state["gcc"] if gcc_cfg is not None else None,
                  {**meta, "path": path})


def _train_state_params(directory: str, template):
    # Training checkpoints hold a TrainState whose optimizer state depends on the run's
    # optimizer; restoring without a template gives the saved tree, of which only params matter.
    raw = _restore(directory, None)
    params = raw["params"] if isinstance(raw, dict) else raw.params
    # Cast the saved tree onto the model's structure (raises if the shapes do not fit).
    leaves, treedef = jax.tree.flatten(template)
    got = jax.tree.leaves(params)
    if len(got) != len(leaves) or any(tuple(np.shape(g)) != tuple(t.shape) for g, t in zip(got, leaves)):
        raise ValueError(f"{directory}: saved parameters do not fit the model config in its {META_FILE}")
    return jax.tree.unflatten(treedef, [np.asarray(g) for g in got])


def _load_training_run(path: str) -> Bundle:
    # The bundle `geoadapt adapt` ends with, else the newest one a pipeline run wrote (adapt's
    # carries the GCC, the GCC stage's is the pre-trained model with its classifier); workdirs of
    # earlier versions have none and are read from their training checkpoints.
    for rel in ("bundle", "bundles/adapt", "bundles/gcc", "bundles/pretrain"):
        b = os.path.join(path, rel)
        if os.path.isfile(os.path.join(b, META_FILE)):
            return _load_bundle_dir(b, read_checkpoint_meta(b))
    ck = os.path.join(path, "checkpoints")
    stage = next((s for s in ("adapt", "pretrain") if os.path.isfile(os.path.join(ck, s, META_FILE))), None)
    if stage is None:
        raise FileNotFoundError(
            f"{path}: neither a bundle ({META_FILE} with kind {BUNDLE_KIND!r}) nor a training workdir "
            f"(bundles/adapt, bundles/gcc or bundles/pretrain, or checkpoints/adapt or checkpoints/pretrain with "
            f"{META_FILE})"
        )
    return _load_stage(os.path.join(ck, stage), gcc_dir=os.path.join(ck, "gcc"))


def _load_stage(stage_dir: str, gcc_dir: str | None = None) -> Bundle:
    meta = read_checkpoint_meta(stage_dir)
    if "model" not in meta or "preprocess" not in meta:
        raise ValueError(f"{stage_dir}/{META_FILE}: expected 'model' and 'preprocess' entries, got keys {sorted(meta)}")
    model_cfg = ModelConfig.from_config(meta["model"])
    pre_cfg = _preprocess_from(meta["preprocess"])
    params = _train_state_params(stage_dir, _abstract_model(model_cfg))
    gcc_cfg = gcc_params = None
    if gcc_dir and os.path.isfile(os.path.join(gcc_dir, META_FILE)):
        gmeta = read_checkpoint_meta(gcc_dir)
        gcc_cfg = _gcc_cfg_from(gmeta.get("gcc"))
        if gcc_cfg is not None:
            gcc_params = _train_state_params(gcc_dir, _abstract_gcc(gcc_cfg))
    return Bundle(model_cfg, pre_cfg, params, gcc_cfg, gcc_params,
                  {"kind": "training_checkpoint", "stage": meta.get("stage"), "path": stage_dir,
                   "package_version": meta.get("package_version"), "meta": {}})


def load_bundle(path) -> Bundle:
    """Load a bundle folder, a training stage folder or a whole training workdir.

    Args:
      path: a folder written by `save_bundle` (e.g. ``W/bundles/<stage>`` of a pipeline run,
        ``W/bundle`` of ``geoadapt adapt``); or ``W/checkpoints/<stage>`` of a training run
        (pretrain, adapt or supervised, plus checkpoints/gcc beside it when present); or a
        workdir ``W`` (takes ``W/bundle``, which ``geoadapt adapt`` ends with, else bundles/adapt,
        else bundles/gcc, else bundles/pretrain; a workdir of an earlier version, which has
        none, from checkpoints/adapt, else checkpoints/pretrain, plus checkpoints/gcc). The
        experiment config at a workdir's root is never read as checkpoint metadata.

    Returns:
      Bundle. Raises FileNotFoundError naming the folder and what was looked for.
    """
    path = os.path.abspath(os.fspath(path))
    if not os.path.isdir(path):
        raise FileNotFoundError(f"checkpoint {path}: no such folder (expected a bundle from save_bundle / `geoadapt adapt`, or a training workdir)")
    meta = read_checkpoint_meta(path) if os.path.isfile(os.path.join(path, META_FILE)) else None
    kind = _folder_kind(path, meta)
    if kind == "bundle":
        return _load_bundle_dir(path, meta)
    if kind == "stage":
        if meta.get("stage") == "gcc":
            raise FileNotFoundError(
                f"checkpoint {path}: a GCC checkpoint holds no place-recognition model; pass its workdir, or "
                f"checkpoints/pretrain or checkpoints/adapt beside it")
        return _load_stage(path, gcc_dir=os.path.join(os.path.dirname(path), "gcc"))
    return _load_training_run(path)


def _folder_kind(path: str, meta: dict | None) -> str:
    """"bundle", "stage" (a training stage's checkpoint folder) or "workdir", from what the folder holds.

    A folder's ``config.json`` is a checkpoint's metadata only if it says so (a bundle's kind, or a
    training stage's "stage" / "model" / "preprocess" entries beside orbax step folders); the
    experiment config a pipeline run writes at its workdir's root is neither, and the workdir's
    checkpoints/ are read instead.
    """
    if meta is not None and meta.get("kind") == BUNDLE_KIND:
        return "bundle"
    if meta is not None and "stage" in meta and ("model" in meta or meta.get("stage") == "gcc"):
        return "stage"
    if os.path.isdir(os.path.join(path, "checkpoints")) or os.path.isdir(os.path.join(path, "bundles")):
        return "workdir"
    if meta is not None:
        raise FileNotFoundError(
            f"checkpoint {path}: its {META_FILE} is neither a bundle's (kind {BUNDLE_KIND!r}) nor a training "
            f"checkpoint's (a 'stage' and a 'model' entry); it has keys {sorted(meta)[:8]}, and there is no "
            f"checkpoints/ folder beside it")
    return "workdir"


def _expected_preprocessing(dataset_or_cfg) -> tuple[PreprocessConfig | None, str]:
    if isinstance(dataset_or_cfg, PreprocessConfig):
        return dataset_or_cfg, "the given preprocessing"
    meta = getattr(dataset_or_cfg, "meta", None) or {}
    name = getattr(dataset_or_cfg, "name", "?")
    pre = meta.get("preprocess")
    if isinstance(pre, PreprocessConfig):
        return pre, f"dataset {name!r}"
    if isinstance(pre, dict):
        return PreprocessConfig.from_config(pre), f"dataset {name!r}"
    preset = meta.get("preset") or meta.get("preprocess_preset")
    if isinstance(preset, str):
        return PreprocessConfig.for_dataset(preset), f"dataset {name!r} (preset {preset!r})"
    return None, f"dataset {name!r}"


def check_preprocessing(bundle: Bundle, dataset_or_cfg, *, raise_error: bool = True) -> list[str]:
    """Compare the bundle's preprocessing with a dataset's (or a PreprocessConfig).

    Args:
      bundle: the loaded bundle.
      dataset_or_cfg: a PreprocessConfig, or a dataset whose ``meta`` names its preprocessing
        (``meta["preprocess"]`` as a config or dict, or a preset name in ``meta["preset"]``).
        A dataset that states none (a plain folder) is accepted: it will be preprocessed with
        the bundle's own settings, which is exactly what the bundle expects.
      raise_error: raise PreprocessingMismatchError on a mismatch (else return the messages).

    Returns:
      list of messages, one per differing field ("voxel_size: bundle 0.5, dataset 'x' 0.1");
      empty when everything that changes the model's input agrees. ``capacity`` differences
      are listed with a "note:" prefix and never raise.
    """
    expected, what = _expected_preprocessing(dataset_or_cfg)
    if expected is None:
        return []
    have = bundle.preprocess_cfg
    msgs = []
    for f in _SEMANTIC_FIELDS:
        a, b = getattr(have, f), getattr(expected, f)
        if a != b:
            msgs.append(f"{f}: bundle {a}, {what} {b}")
    if bundle.model_cfg.num_points != expected.num_points and have.num_points == expected.num_points:
        msgs.append(f"num_points: model {bundle.model_cfg.num_points}, {what} {expected.num_points}")
    errors = list(msgs)
    if have.capacity != expected.capacity:
        msgs.append(f"note: capacity: bundle {have.capacity}, {what} {expected.capacity} (raw-point buffer only)")
    if errors and raise_error:
        where = bundle.path or "the bundle"
        raise PreprocessingMismatchError(
            f"preprocessing mismatch between {where} and {what}: " + "; ".join(errors)
            + ". Preprocess the data with the bundle's settings (the default of every geoadapt command), or "
            "re-train / adapt a bundle for this preprocessing."
        )
    return msgs


def bundle_summary(bundle: Bundle) -> str:
    """One line describing a bundle (for command-line output)."""
    n = sum(int(np.prod(np.shape(x))) for x in jax.tree.leaves(bundle.params))
    p = bundle.preprocess_cfg
    g = "no GCC" if bundle.gcc_cfg is None else f"GCC num_corr={bundle.gcc_cfg.num_corr} d_thr={bundle.gcc_cfg.d_thr}"
    return (f"{bundle.path}: {n:,} model parameters, {bundle.model_cfg.num_points} points a cloud, voxel "
            f"{p.voxel_size} m, range {p.min_range}-{p.max_range} m, global dim {bundle.model_cfg.global_dim}, {g}; "
            f"written by geoadapt-jax {bundle.meta.get('package_version', '?')} (now {geoadapt_jax.__version__})")
