"""The base of every experiment config; each experiment file overrides what differs.

The training, GCC, pseudo-labelling, adaptation and evaluation sections are built from the
library's one table of defaults (``geoadapt_jax.train.config.DEFAULTS``), which follows the
paper (Knights et al., RA-L 2023, "Training and Implementation Details") where it fixes a
number: source 80 epochs, lr 1e-3, /10 at 30 and 60; GCC 5 epochs, lr 0.01, cosine;
re-training 40 epochs, lr 1e-4, /10 at 25; K = 50, alpha_pos = 0.95, alpha_neg = 0.2;
T_pos = 3 m, T_neg = 20 m. So every field is listed in a run's config.json with the value its
stage used, and a default is written in one place only. What is set here on top of that table
is a choice of these experiments: the paper-scale encoder (a padded-point PointNet++-style
network; the paper uses a sparse-convolutional one), the preprocessing presets and SGV's
d_thr = 0.4 m.
"""

from __future__ import annotations

import ml_collections

from geoadapt_jax.train.config import DEFAULTS


def dataset(kind: str, root: str, name: str, **args) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict({"kind": kind, "root": root, "name": name, "args": args,
                                      "holdout_runs": [], "generate": None})


# Fields whose default is None ("not set"), with the type a command-line override gives them:
# ml-collections cannot override a None-valued field, so these are typed placeholders.
_OPTIONAL = {"steps_per_epoch": int, "val_max_queries": int, "max_anchors": int, "candidates": int,
             "time_window": float, "alpha_pos_fpr": float,
             "sgv_num_corr": int}


def _section(defaults: dict) -> ml_collections.ConfigDict:
    d = {}
    for k, v in defaults.items():
        if v is None:
            if k not in _OPTIONAL:
                raise TypeError(f"experiments.common: default of {k!r} is None but its type is not listed in _OPTIONAL")
            v = ml_collections.config_dict.placeholder(_OPTIONAL[k])
        d[k] = v
    return ml_collections.ConfigDict(d)


def base_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.experiment = "experiment"
    c.seed = 0
    c.stages = "pretrain,gcc,pseudo_label,adapt,supervised,evaluate"
    c.embed_batch = 16
    # MiB of reduced clouds (range crop + voxel grid, deterministic) kept for reuse between
    # epochs and stages (geoadapt_jax.data.cache; results are the same with 0, which switches it off).
    c.preprocess_cache_mb = 1024
    c.source = dataset("kitti", "", "KITTI")
    c.target = dataset("wild_places", "", "Wild-Places")

    # Padded-point encoder; see geoadapt_jax.models.ModelConfig for every field.
    c.model = ml_collections.ConfigDict(dict(
        num_points=4096, sa_centres=(1024, 256, 64), sa_k=(16, 16, 16), sa_radius=(None, None, None),
        sa_mlps=((32, 64), (64, 128), (128, 256)), fp_mlps=((128,), (64,), (32,)), interp_k=3, local_dim=16,
        local_normalize=False, global_mlp=(256,), global_dim=256, global_normalize=False, gem_p_init=3.0,
        gem_eps=1e-6, coord_scale=10.0, layer_norm=True, yaw_invariant=False, global_projection=False,
        # Encoder options measured in docs/encoder.md (the defaults are the paper's design).
        global_pool="gem", netvlad_clusters=16, netvlad_dim=64, global_levels=(-1,), sa_conv="pointnet",
        kp_sigma=0.4, level_ground=False, compute_dtype="float32",
    ))
    # Per-domain preprocessing (geoadapt_jax.data.PreprocessConfig, a preset plus overrides).
    c.preprocess = ml_collections.ConfigDict(dict(
        source=dict(preset="kitti", num_points=4096),
        target=dict(preset="wild_places", num_points=4096),
    ))
    c.augment = ml_collections.ConfigDict(dict(enabled=True))
    for name in ("pretrain", "gcc", "pseudo", "adapt", "eval"):
        c[name] = _section(DEFAULTS[name])
    # The classifier's own fields (geoadapt_jax.gcc.GCCConfig); d_thr as SGV's evaluations.
    c.gcc.update(dict(num_corr=256, d_thr=0.4, num_iters=10, sort=True, scale=True, hidden=(64, 32)))
    c.distributed = ml_collections.ConfigDict(dict(
        coordinator_address="", num_processes=1, process_id=0, local_device_ids=(), data_parallel=True,
    ))
    return c
