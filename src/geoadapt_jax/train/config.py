"""Sections of an experiment config: the one table of their defaults, and how stages read them.

An experiment config (``experiments/*.py``, an ml-collections ``ConfigDict``) has one section
per concern. Every stage reads its sections through :func:`resolve`, which lays the section
over ``DEFAULTS[name]`` and rejects keys it does not know, so a misspelt override stops the run
instead of being ignored, and a field the config leaves out takes the value written here and
nowhere else. ``experiments/common.py`` builds its sections from this table (so a run's
``config.json`` lists every field with the value the stage used) and overrides only what the
paper's experiments choose differently.

Sections and who reads them:
  pretrain  train.pretrain.run_pretrain         source pre-training (schedule, losses, ICP correspondences)
  gcc       train.gcc_stage.run_gcc_training    the GCC's training loop (the GCCConfig fields of the
                                                section are the classifier's own, see gcc.GCCConfig)
  pseudo    pipeline pseudo_label stage, and    K, alpha_pos / alpha_neg, the negatives rule; the GCC
            the GCC stage (K of its context)    stage trains on candidate sets of this K and reports
                                                its precisions at these thresholds
  adapt     train.adapt.run_adapt               re-training (GeoAdapt and the supervised bound)
  eval      pipeline evaluate stage             protocol, radius, thresholds, re-ranking, ScanContext
The dataclass-typed sections (model, preprocess, augment) keep their defaults in
``models.ModelConfig``, ``data.PreprocessConfig`` and ``data.AugmentConfig``.
"""

from __future__ import annotations

import copy
from typing import Any

__all__ = [
    "DEFAULTS",
    "augment_config_of",
    "merged",
    "model_config_of",
    "preprocess_config_of",
    "resolve",
    "section",
]

DEFAULTS: dict[str, dict[str, Any]] = {
    # Paper: 80 epochs, lr 1e-3, /10 at 30 and 60; LoGG3D-Net's local loss (m_p 0.1, m_n 2.0,
    # lambda_n 1.0, 2,048 negatives) on ICP-refined correspondences (0.2 m, 200 iterations,
    # pairs within 0.1 m); tuples: positives within 3 m, negatives beyond 20 m.
    "pretrain": dict(
        epochs=80, lr=1e-3, decay_epochs=(30, 60), decay_factor=0.1, weight_decay=0.0,
        tuples_per_batch=8, steps_per_epoch=None,
        margin=0.5, m_p=0.1, m_n=2.0, lambda_n=1.0, local_weight=1.0,
        num_corr=1024, num_neg=2048, neg_exclude_radius=0.5,
        corr_max_dist=0.1, corr_icp=True, corr_icp_dist=0.2, corr_icp_iters=200,
        pos_radius=3.0, neg_radius=20.0, val_radius=3.0,
        seed=0, keep_checkpoints=3, log_every=10, val_max_queries=None,
    ),
    # Paper: 5 epochs, lr 0.01, cosine. Only the training loop's fields: the classifier's own
    # (num_corr, d_thr, num_iters, sort, scale, hidden, context, ...) are gcc.GCCConfig's.
    "gcc": dict(
        epochs=5, lr=0.01, schedule="cosine", optimizer="adam", batch_pairs=64,
        pairs_per_anchor=2,  # positives per anchor, and as many negatives (balanced)
        max_anchors=None, val_fraction=0.15,
        pos_radius=3.0, neg_radius=20.0,
        embed_batch=8, profile_chunk=64,
        candidates=None,  # context="anchor": candidates per anchor; None: the pseudo section's k
        context_neg_radius=3.0,  # context="anchor": retrieved candidates beyond this are negatives
        seed=0, keep_checkpoints=2,
    ),
    # Paper: K = 50, alpha_pos = 0.95, alpha_neg = 0.2. negatives: "listed" (the paper:
    # candidates with beta <= alpha_neg) or "unretrieved" (also every cloud outside an anchor's
    # top-k; pseudo_labels.PseudoLabels.to_pair_labels).
    "pseudo": dict(k=50, alpha_pos=0.95, alpha_neg=0.2, pair_chunk=256, negatives="listed"),
    # Paper: 40 epochs, lr 1e-4, /10 at 25.
    "adapt": dict(
        epochs=40, lr=1e-4, decay_epochs=(25,), decay_factor=0.1, weight_decay=0.0,
        tuples_per_batch=8, steps_per_epoch=None, margin=0.5, seed=0, keep_checkpoints=3, log_every=10,
    ),
    # protocol: "auto" = inter-sequence over the target's query / database splits when it has
    # two runs or more, intra-sequence (LoGG3D-Net's) when it has one; or name one.
    # radius: a retrieval is correct within it (5 m ALITA, 3 m otherwise). t_pos / t_neg: the
    # thresholds of precision-recall, pseudo-label precision and the supervised bound's labels.
    # time_window: intra-sequence exclusion in seconds (None: the dataset's, else 30).
    # SGV re-ranking as SpectralGV: top 20, 5 power iterations, each local-feature channel of
    # each cloud L2-normalised over its points before matching (sgv_normalize "channels";
    # "none" matches the features as given); d_thr and num_corr are the GCC's.
    "eval": dict(
        protocol="auto", radius=3.0, t_pos=3.0, t_neg=20.0, time_window=None,
        sgv=True, sgv_top_k=20, sgv_num_iters=5, sgv_normalize="channels", scancontext=True,
        scancontext_max_range=80.0,
    ),
}


def section(config, name: str):
    """The ``name`` section of a config (ConfigDict or dict), or None where it has none."""
    if config is None:
        return None
    try:
        return config[name]
    except (KeyError, AttributeError, TypeError):
        return None


def merged(sec, defaults: dict) -> dict:
    """A config section (ConfigDict, dict or None) over ``defaults``; unknown keys are an error."""
    d = {} if sec is None else dict(sec.to_dict() if hasattr(sec, "to_dict") else sec)
    unknown = sorted(set(d) - set(defaults))
    if unknown:
        raise ValueError(f"unknown config fields {unknown}; known: {sorted(defaults)}")
    return {**copy.deepcopy(defaults), **d}


def resolve(config, name: str) -> dict:
    """Section ``name`` of ``config`` over ``DEFAULTS[name]`` (a plain dict; unknown keys raise).

    For "gcc", only the training-loop keys are resolved here (the GCCConfig fields of the
    section are left to ``gcc.from_config``).
    """
    if name not in DEFAULTS:
        raise KeyError(f"no defaults for config section {name!r}; sections: {sorted(DEFAULTS)}")
    sec = section(config, name)
    if name == "gcc" and sec is not None:
        import dataclasses

        from geoadapt_jax.gcc import GCCConfig
        from geoadapt_jax.gcc.classifier import TUNING_KEYS

        d = dict(sec.to_dict() if hasattr(sec, "to_dict") else sec)
        model_keys = {f.name for f in dataclasses.fields(GCCConfig)} | TUNING_KEYS
        sec = {k: v for k, v in d.items() if k not in model_keys}
    try:
        return merged(sec, DEFAULTS[name])
    except ValueError as e:
        raise ValueError(f"config section {name!r}: {e}") from None


def model_config_of(config):
    """models.ModelConfig of the config's "model" section (the demo model where it has none)."""
    from geoadapt_jax.models import ModelConfig

    sec = section(config, "model")
    return ModelConfig.from_config(sec) if sec else ModelConfig.demo()


def preprocess_config_of(config, model_cfg, dataset_name: str = "synthetic"):
    """data.PreprocessConfig of the config's "preprocess" section (the dataset's preset where it
    has none); its num_points must equal the model's."""
    from geoadapt_jax.data.preprocess import PreprocessConfig

    sec = section(config, "preprocess")
    pc = PreprocessConfig.from_config(sec) if sec else PreprocessConfig.for_dataset(dataset_name)
    if pc.num_points != model_cfg.num_points:
        raise ValueError(
            f"config: preprocess.num_points ({pc.num_points}) must equal model.num_points ({model_cfg.num_points})"
        )
    return pc


def augment_config_of(config):
    """data.AugmentConfig of the "augment" section; None when it says enabled=False."""
    from geoadapt_jax.data.augment import AugmentConfig

    sec = section(config, "augment")
    if sec is None:
        return AugmentConfig()
    d = dict(sec.to_dict() if hasattr(sec, "to_dict") else sec)
    if d.pop("enabled", True) is False:
        return None
    return AugmentConfig(**d)
