"""geoadapt-jax: GeoAdapt self-supervised test-time adaptation for LiDAR place recognition, in JAX.

Submodules load on first use (``geoadapt_jax.gcc``, ``geoadapt_jax.io``, ...), so importing the
package stays cheap; the most used public functions are also reachable from here.
"""

import importlib

__version__ = "0.1.0"

_SUBMODULES = (
    "io", "ops", "data", "models", "losses", "gcc", "train", "pseudo_labels", "eval", "distributed",
    "report", "pipeline", "embedding", "checkpoints", "registration", "index", "cli", "atomic", "locking", "faults",
    "host", "workdir", "closure_eval", "testing",
)
_API = {
    "read_kitti_bin": "io", "read_mulran_bin": "io", "read_nclt_bin": "io", "read_pcd": "io",
    "read_kitti_poses": "io", "read_mulran_poses": "io", "read_wild_places_poses": "io", "read_nclt_poses": "io",
    "match_features": "gcc.core", "consistency_matrix": "gcc.core", "leading_eigenvector": "gcc.core",
    "inlier_profile": "gcc.core", "sgv_score": "gcc.core",
    "init_gcc": "gcc", "pair_likelihood": "gcc", "score_pairs": "gcc", "GCCConfig": "gcc",
    "recall_at_n": "eval", "ModelConfig": "models", "init_model": "models", "embed": "models",
    "run_experiment": "pipeline", "load_bundle": "checkpoints", "LoopClosureIndex": "index",
}
__all__ = list(_SUBMODULES) + list(_API)


def __getattr__(name):
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _API:
        return getattr(importlib.import_module(f"{__name__}.{_API[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
