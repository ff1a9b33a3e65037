"""Shared defaults of every experiment config; each experiment file overrides what differs.

The numbers follow the paper (Knights et al., RA-L 2023, "Training and Implementation
Details") where it fixes them: source 80 epochs, lr 1e-3, /10 at 30 and 60; GCC 5 epochs,
lr 0.01, cosine; re-training 40 epochs, lr 1e-4, /10 at 25; K = 50, alpha_pos = 0.95,
alpha_neg = 0.2; T_pos = 3 m, T_neg = 20 m. The encoder is a padded-point PointNet++-style
network (the paper uses a sparse-convolutional one).
"""

from __future__ import annotations

import ml_collections


def dataset(kind: str, root: str, name: str, **args) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict({"kind": kind, "root": root, "name": name, "args": args,
                                      "holdout_runs": [], "generate": None})


def base_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.experiment = "experiment"
    c.seed = 0
    c.stages = "pretrain,gcc,pseudo_label,adapt,supervised,evaluate"
    c.embed_batch = 16
    c.source = dataset("kitti", "", "KITTI")
    c.target = dataset("wild_places", "", "Wild-Places")

    # Padded-point encoder; see geoadapt_jax.models.ModelConfig for every field.
    c.model = ml_collections.ConfigDict(dict(
        num_points=4096, sa_centres=(1024, 256, 64), sa_k=(16, 16, 16), sa_radius=(None, None, None),
        sa_mlps=((32, 64), (64, 128), (128, 256)), fp_mlps=((128,), (64,), (32,)), interp_k=3, local_dim=16,
        local_normalize=False, global_mlp=(256,), global_dim=256, global_normalize=False, gem_p_init=3.0,
        gem_eps=1e-6, coord_scale=10.0, layer_norm=True,
    ))
    # Per-domain preprocessing (geoadapt_jax.data.PreprocessConfig, a preset plus overrides).
    c.preprocess = ml_collections.ConfigDict(dict(
        source=dict(preset="kitti", num_points=4096),
        target=dict(preset="wild_places", num_points=4096),
    ))
    c.augment = ml_collections.ConfigDict(dict(enabled=True))
    c.pretrain = ml_collections.ConfigDict(dict(
        epochs=80, lr=1e-3, decay_epochs=(30, 60), decay_factor=0.1, tuples_per_batch=8, steps_per_epoch=None,
        margin=0.5, m_p=0.1, m_n=2.0, lambda_n=1.0, num_corr=1024, num_neg=2048, corr_max_dist=0.1,
        corr_icp=True, corr_icp_dist=0.2, corr_icp_iters=200, seed=0, val_max_queries=None,
    ))
    c.gcc = ml_collections.ConfigDict(dict(
        num_corr=256, d_thr=0.4, num_iters=10, sort=True, scale=True, hidden=(64, 32),
        epochs=5, lr=0.01, schedule="cosine", pairs_per_anchor=2, max_anchors=None, seed=0,
    ))
    # negatives: "listed" (the paper: candidates with beta <= alpha_neg) or "unretrieved" (also
    # every cloud outside an anchor's top-k); see pseudo_labels.PseudoLabels.to_pair_labels.
    c.pseudo = ml_collections.ConfigDict(dict(k=50, alpha_pos=0.95, alpha_neg=0.2, pair_chunk=256, negatives="listed"))
    c.adapt = ml_collections.ConfigDict(dict(
        epochs=40, lr=1e-4, decay_epochs=(25,), decay_factor=0.1, tuples_per_batch=8, steps_per_epoch=None,
        margin=0.5, seed=0,
    ))
    c.eval = ml_collections.ConfigDict(dict(
        radius=3.0, sgv=True, sgv_top_k=20, scancontext=True, scancontext_max_range=80.0,
    ))
    c.distributed = ml_collections.ConfigDict(dict(
        coordinator_address="", num_processes=1, process_id=0, local_device_ids=(), data_parallel=True,
    ))
    return c
