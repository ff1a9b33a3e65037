"""Sections of an experiment config: the one table of their defaults, and how stages read them.

An experiment config (``experiments/*.py``, an ml-collections ``ConfigDict``) has one section
per concern. Every stage reads its sections through :func:`resolve`, which lays the section
over ``DEFAULTS[name]`` and rejects keys it does not know, so a misspelt override stops the run
instead of being ignored, and a field the config leaves out takes the value written here and
nowhere else. ``experiments/common.py`` builds its sections from this table (so a run's
``config.json`` lists every field with the value the stage used) and overrides only what the
paper's experiments choose differently.

The train stages take typed, frozen configs built once from an experiment config and validated
(:func:`pretrain_stage_config`, :func:`gcc_stage_config`, :func:`adapt_stage_config`, or all
three with :func:`stage_configs`); each holds its section typed (:class:`PretrainSection`, ...,
fields and order as ``DEFAULTS``, values as the config gives them) plus the model,
preprocessing and augmentation configs the stage reads. :func:`experiment_config` renders typed
sections back as the ConfigDict view an experiment config is.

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
import dataclasses
from typing import Any, Optional

__all__ = [
    "DEFAULTS",
    "AdaptSection",
    "EvalSection",
    "AdaptStageConfig",
    "GCCStageConfig",
    "GCCTrainSection",
    "PretrainSection",
    "PretrainStageConfig",
    "PseudoSection",
    "SECTION_TYPES",
    "adapt_stage_config",
    "augment_config_of",
    "check_preprocess",
    "experiment_config",
    "gcc_model_config_of",
    "gcc_stage_config",
    "merged",
    "model_config_of",
    "plain",
    "preprocess_config_of",
    "preprocess_section",
    "pretrain_stage_config",
    "resolve",
    "section",
    "stage_configs",
    "typed_section",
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
    # top-k; pseudo_labels.PseudoLabels.to_pair_labels). alpha_pos_fpr: None (alpha_pos as
    # given) or a rate in (0, 1): alpha_pos is then the lowest beta threshold that at most this
    # fraction of the GCC's held-out source negative pairs reach (the gcc stage computes it,
    # train.gcc_stage.calibrate_alpha_pos; workdir/gcc_val.json, "calibrated").
    "pseudo": dict(k=50, alpha_pos=0.95, alpha_neg=0.2, pair_chunk=256, negatives="listed", alpha_pos_fpr=None),
    # Paper: 40 epochs, lr 1e-4, /10 at 25.
    "adapt": dict(
        epochs=40, lr=1e-4, decay_epochs=(25,), decay_factor=0.1, weight_decay=0.0,
        tuples_per_batch=8, steps_per_epoch=None, margin=0.5, seed=0, keep_checkpoints=3, log_every=10,
        # fill_epochs: with steps_per_epoch set, an epoch runs that many steps even when the
        # labels give fewer batches (few pseudo-labelled anchors): the passes over the anchors
        # repeat, each reshuffled. False: an epoch is one pass (at most steps_per_epoch steps).
        fill_epochs=False,
    ),
    # protocol: "auto" = inter-sequence over the target's query / database splits when it has
    # two runs or more, intra-sequence (LoGG3D-Net's) when it has one; or name one.
    # radius: a retrieval is correct within it (5 m ALITA, 3 m otherwise). t_pos / t_neg: the
    # thresholds of precision-recall, pseudo-label precision and the supervised bound's labels.
    # time_window: intra-sequence exclusion in seconds (None: the dataset's, else 30).
    # SGV re-ranking as SpectralGV: top 20, 5 power iterations, each local-feature channel of
    # each cloud L2-normalised over its points before matching (sgv_normalize "channels";
    # "none" matches the features as given); d_thr is the GCC's, and so is the number of
    # correspondences unless sgv_num_corr is set (SpectralGV matches every point: set it to the
    # model's num_points or more for that; each pair then costs about (N / num_corr)^2 times more).
    "eval": dict(
        protocol="auto", radius=3.0, t_pos=3.0, t_neg=20.0, time_window=None,
        sgv=True, sgv_top_k=20, sgv_num_iters=5, sgv_normalize="channels", scancontext=True,
        scancontext_max_range=80.0, sgv_num_corr=None,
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


def plain(sec) -> dict:
    """A config section (ConfigDict, dict or None) as a plain dict (None: empty)."""
    return {} if sec is None else dict(sec.to_dict() if hasattr(sec, "to_dict") else sec)


def merged(sec, defaults: dict) -> dict:
    """A config section (ConfigDict, dict or None) over ``defaults``; unknown keys are an error."""
    d = plain(sec)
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
        from geoadapt_jax.gcc import GCCConfig
        from geoadapt_jax.gcc.classifier import TUNING_KEYS

        d = plain(sec)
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


def preprocess_section(config, domain: str | None = None):
    """The config's "preprocess" section; an experiment config's holds one per domain
    ({"source": ..., "target": ...}) and ``domain`` picks one (a section without those keys is
    already one domain's and is returned as it is)."""
    sec = section(config, "preprocess")
    if domain is not None and sec is not None and ("source" in sec or "target" in sec):
        return sec[domain] if domain in sec else None
    return sec


def check_preprocess(pc, model_cfg):
    """``pc`` (a data.PreprocessConfig), after checking that its num_points equals the model's."""
    if pc.num_points != model_cfg.num_points:
        raise ValueError(
            f"config: preprocess.num_points ({pc.num_points}) must equal model.num_points ({model_cfg.num_points})"
        )
    return pc


def preprocess_config_of(config, model_cfg, dataset_name: str = "synthetic", domain: str | None = None):
    """data.PreprocessConfig of the config's "preprocess" section (the dataset's preset where it
    has none; ``domain``: see :func:`preprocess_section`); its num_points must equal the model's."""
    from geoadapt_jax.data.preprocess import PreprocessConfig

    sec = preprocess_section(config, domain)
    pc = PreprocessConfig.from_config(sec) if sec else PreprocessConfig.for_dataset(dataset_name)
    return check_preprocess(pc, model_cfg)


def augment_config_of(config):
    """data.AugmentConfig of the "augment" section; None when it says enabled=False."""
    from geoadapt_jax.data.augment import AugmentConfig

    sec = section(config, "augment")
    if sec is None:
        return AugmentConfig()
    d = plain(sec)
    if d.pop("enabled", True) is False:
        return None
    return AugmentConfig(**d)


# ----------------------------------------------------------------------------------------------
# Typed sections and stage configs. A section's fields are DEFAULTS[name]'s, in its order, and
# have no defaults of their own (the table is the one place of them): build one with
# typed_section (which fills and validates) or pass every field. Values are kept as the config
# gives them, so a run records in its config.json exactly what it read.


@dataclasses.dataclass(frozen=True)
class TripletSchedule:
    """The fields the "pretrain" and "adapt" sections share, in their order: the schedule, the
    batch and the triplet margin."""

    epochs: int
    lr: float
    decay_epochs: tuple
    decay_factor: float
    weight_decay: float
    tuples_per_batch: int
    steps_per_epoch: Optional[int]
    margin: float


@dataclasses.dataclass(frozen=True)
class PretrainSection(TripletSchedule):
    """The "pretrain" section (source pre-training; see train.pretrain for the fields)."""

    m_p: float
    m_n: float
    lambda_n: float
    local_weight: float
    num_corr: int
    num_neg: int
    neg_exclude_radius: float
    corr_max_dist: float
    corr_icp: bool
    corr_icp_dist: float
    corr_icp_iters: int
    pos_radius: float
    neg_radius: float
    val_radius: float
    seed: int
    keep_checkpoints: int
    log_every: int
    val_max_queries: Optional[int]


@dataclasses.dataclass(frozen=True)
class GCCTrainSection:
    """The training-loop fields of the "gcc" section (the classifier's own are gcc.GCCConfig's)."""

    epochs: int
    lr: float
    schedule: str
    optimizer: str
    batch_pairs: int
    pairs_per_anchor: int
    max_anchors: Optional[int]
    val_fraction: float
    pos_radius: float
    neg_radius: float
    embed_batch: int
    profile_chunk: int
    candidates: Optional[int]
    context_neg_radius: float
    seed: int
    keep_checkpoints: int

    def __post_init__(self):
        if self.schedule not in ("cosine", "constant") or self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"gcc: schedule must be cosine|constant and optimizer adam|sgd, got {self.schedule!r}, "
                             f"{self.optimizer!r}")


@dataclasses.dataclass(frozen=True)
class PseudoSection:
    """The "pseudo" section: K, alpha_pos / alpha_neg, pair_chunk, the negatives rule, and
    alpha_pos_fpr (None, or alpha_pos calibrated on the source's held-out pairs)."""

    k: int
    alpha_pos: float
    alpha_neg: float
    pair_chunk: int
    negatives: str
    alpha_pos_fpr: Optional[float] = None

    def __post_init__(self):
        if self.alpha_pos_fpr is not None and not 0.0 < float(self.alpha_pos_fpr) < 1.0:
            raise ValueError(f"pseudo.alpha_pos_fpr must be None or a rate in (0, 1), got {self.alpha_pos_fpr!r}")


@dataclasses.dataclass(frozen=True)
class AdaptSection(TripletSchedule):
    """The "adapt" section (target re-training; see train.adapt for the fields)."""

    seed: int
    keep_checkpoints: int
    log_every: int
    fill_epochs: bool = False


@dataclasses.dataclass(frozen=True)
class EvalSection:
    """The "eval" section: the protocol ("auto", "inter_sequence", "intra_sequence"), its
    radius, t_pos / t_neg and time window (None: the dataset's, else 30 s), and the baselines
    (SGV re-ranking of the top ``sgv_top_k`` with its iterations and feature normalisation,
    "channels" or "none"; ScanContext and its range)."""

    protocol: str
    radius: float
    t_pos: float
    t_neg: float
    time_window: Optional[float]
    sgv: bool
    sgv_top_k: int
    sgv_num_iters: int
    sgv_normalize: Optional[str]
    scancontext: bool
    scancontext_max_range: float
    sgv_num_corr: Optional[int] = None

    def __post_init__(self):
        if self.protocol not in ("auto", "inter_sequence", "intra_sequence"):
            raise ValueError(f"eval.protocol must be 'auto', 'inter_sequence' or 'intra_sequence', got {self.protocol!r}")
        if self.sgv_normalize not in ("channels", "none", None):
            raise ValueError(f"eval.sgv_normalize must be 'channels' or 'none', got {self.sgv_normalize!r}")
        bad = [n for n in ("radius", "t_pos", "t_neg", "sgv_top_k", "sgv_num_iters", "scancontext_max_range")
               if not float(getattr(self, n)) > 0]
        if self.sgv_num_corr is not None and not int(self.sgv_num_corr) >= 1:
            bad.append("sgv_num_corr")
        if bad or (self.time_window is not None and float(self.time_window) < 0):
            raise ValueError(f"eval: {', '.join(bad) or 'time_window'} must be positive, got "
                             f"{ {n: getattr(self, n) for n in bad or ['time_window']} }")


SECTION_TYPES: dict[str, type] = {
    "pretrain": PretrainSection, "gcc": GCCTrainSection, "pseudo": PseudoSection, "adapt": AdaptSection,
    "eval": EvalSection,
}
if any([f.name for f in dataclasses.fields(cls)] != list(DEFAULTS[name]) for name, cls in SECTION_TYPES.items()):
    raise AssertionError("train.config: a typed section does not list exactly its DEFAULTS fields, in order")


def typed_section(config, name: str):
    """Section ``name`` of ``config`` (an experiment config, or {name: {...}}) as its dataclass,
    defaults filled from ``DEFAULTS`` and unknown keys rejected (see :func:`resolve`)."""
    return SECTION_TYPES[name](**resolve(config, name))


@dataclasses.dataclass(frozen=True)
class PretrainStageConfig:
    """What train.pretrain.run_pretrain reads. preprocess: data.PreprocessConfig, or None for the
    source dataset's preset; augment: data.AugmentConfig (applied on device) or None."""

    pretrain: PretrainSection
    model: Any  # models.ModelConfig
    preprocess: Any = None
    augment: Any = None


@dataclasses.dataclass(frozen=True)
class GCCStageConfig:
    """What train.gcc_stage.run_gcc_training reads: the loop's fields, the classifier
    (gcc.GCCConfig), the pseudo-labelling section (K of the candidate sets, the thresholds its
    precisions are reported at) and preprocess (None: the source dataset's preset; its
    num_points is checked against the model the stage is given)."""

    train: GCCTrainSection
    gcc: Any  # gcc.GCCConfig
    pseudo: PseudoSection
    preprocess: Any = None


@dataclasses.dataclass(frozen=True)
class AdaptStageConfig:
    """What train.adapt.run_adapt reads; preprocess None: the target view's preset."""

    adapt: AdaptSection
    model: Any  # models.ModelConfig
    preprocess: Any = None
    augment: Any = None


def _preprocess_of(config, domain, model_cfg=None):
    from geoadapt_jax.data.preprocess import PreprocessConfig

    sec = preprocess_section(config, domain)
    if not sec:
        return None
    pc = PreprocessConfig.from_config(sec)
    return pc if model_cfg is None else check_preprocess(pc, model_cfg)


def _model_stage_config(cls, name: str, config, domain: str):
    """A stage config of the model-training kind (section, model, preprocess, augment)."""
    if isinstance(config, cls):
        return config
    model_cfg = model_config_of(config)
    return cls(typed_section(config, name), model_cfg, _preprocess_of(config, domain, model_cfg),
               augment_config_of(config))


def pretrain_stage_config(config, domain: str = "source") -> PretrainStageConfig:
    """The pre-training stage's config from an experiment config (or a view of one)."""
    return _model_stage_config(PretrainStageConfig, "pretrain", config, domain)


def gcc_model_config_of(config):
    """gcc.GCCConfig of the GCCConfig fields of the config's "gcc" section (defaults where none)."""
    from geoadapt_jax import gcc

    d = plain(section(config, "gcc"))
    model_keys = {f.name for f in dataclasses.fields(gcc.GCCConfig)}
    return gcc.from_config({k: v for k, v in d.items() if k in model_keys})


def gcc_stage_config(config, domain: str = "source") -> GCCStageConfig:
    """The GCC training stage's config from an experiment config (or a view of one)."""
    if isinstance(config, GCCStageConfig):
        return config
    gcc_cfg = gcc_model_config_of(config)
    return GCCStageConfig(typed_section(config, "gcc"), gcc_cfg, typed_section(config, "pseudo"),
                          _preprocess_of(config, domain))


def adapt_stage_config(config, domain: str = "target") -> AdaptStageConfig:
    """The re-training stage's config from an experiment config (or a view of one)."""
    return _model_stage_config(AdaptStageConfig, "adapt", config, domain)


def stage_configs(config) -> dict:
    """{"pretrain", "gcc", "adapt", "pseudo", "eval"}: each stage's typed config from one
    experiment config (pre-training and the GCC read the source's preprocessing, re-training the
    target's; pseudo-labelling reads the "pseudo" section, evaluation the "eval" section)."""
    return {"pretrain": pretrain_stage_config(config), "gcc": gcc_stage_config(config),
            "adapt": adapt_stage_config(config), "pseudo": typed_section(config, "pseudo"),
            "eval": typed_section(config, "eval")}


def _rendered(v):
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return v.to_dict() if hasattr(v, "to_dict") else dataclasses.asdict(v)
    if isinstance(v, dict):
        return {k: _rendered(x) for k, x in v.items()}
    return v


def experiment_config(**sections):
    """An ml-collections ConfigDict holding ``sections`` as an experiment config does: typed
    sections and configs (dataclasses) as their fields, dicts as they are, other values as top
    fields (seed, embed_batch, ...). The builders above read it back to equal configs."""
    import ml_collections

    return ml_collections.ConfigDict({k: _rendered(v) for k, v in sections.items()})
