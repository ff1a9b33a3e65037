"""Datasets, splits, pose-based tuple mining, preprocessing, augmentation and batching.

The simulated worlds live in ``geoadapt_jax.data.synthetic`` and are imported only on demand
(``import geoadapt_jax.data.synthetic``), so loading real datasets never pays for them.
"""

from geoadapt_jax.data.adapters import (
    KITTI_SEQUENCES,
    MULRAN_SEQUENCES,
    NCLT_EVAL,
    NCLT_TRAIN,
    load_alita,
    load_folder,
    load_kitti,
    load_kitti_bev,
    load_mulran,
    load_nclt,
    load_synthetic,
    load_wild_places,
    test_region_splits,
)
from geoadapt_jax.data.augment import (
    AugmentConfig,
    augment,
    augment_batch,
    flip,
    jitter,
    remove_block,
    remove_points,
    rotate_z,
    translate,
)
from geoadapt_jax.data.batching import EvalLoader, Prefetcher, TupleBatcher, iterate_clouds
from geoadapt_jax.data.dataset import (
    DatasetNotFoundError,
    EvalPair,
    LabelAccessError,
    Reader,
    ScanDataset,
    UnlabeledView,
)
from geoadapt_jax.data.mining import PairLabels, RevisitFlags, mine_pairs, revisit_flags
from geoadapt_jax.data.preprocess import PreprocessConfig, pad_raw, preprocess_batch, preprocess_scan
from geoadapt_jax.data.registry import KINDS, holdout_split, loader, open_dataset
from geoadapt_jax.data import safe_pickle

__all__ = [
    "AugmentConfig",
    "DatasetNotFoundError",
    "EvalLoader",
    "EvalPair",
    "KINDS",
    "KITTI_SEQUENCES",
    "LabelAccessError",
    "MULRAN_SEQUENCES",
    "NCLT_EVAL",
    "NCLT_TRAIN",
    "PairLabels",
    "Prefetcher",
    "PreprocessConfig",
    "Reader",
    "RevisitFlags",
    "ScanDataset",
    "TupleBatcher",
    "UnlabeledView",
    "augment",
    "augment_batch",
    "flip",
    "holdout_split",
    "iterate_clouds",
    "jitter",
    "load_alita",
    "load_folder",
    "load_kitti",
    "load_kitti_bev",
    "load_mulran",
    "load_nclt",
    "load_synthetic",
    "load_wild_places",
    "loader",
    "mine_pairs",
    "open_dataset",
    "pad_raw",
    "preprocess_batch",
    "preprocess_scan",
    "remove_block",
    "remove_points",
    "revisit_flags",
    "rotate_z",
    "safe_pickle",
    "test_region_splits",
    "translate",
]
