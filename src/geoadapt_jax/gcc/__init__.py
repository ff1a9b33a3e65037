"""Geometric Consistency Classifier (GCC): spectral geometric verification as a JAX library.

Pure functions, each usable under `jit`, `vmap` and `grad`; docs/gcc.md documents every name
below with an example. `verify` / `verify_batch` verify retrieval candidates in other
pipelines (the fast path); `pair_correspondences` is the one-pair chain (correspondences,
leading eigenvector, SGV score) that every route computes; `score_pairs` and
`score_candidate_sets` score many pairs. Host tuning (chunking, the matrix-free route) is a
`GCCTuning`, kept out of `GCCConfig`.

Only the names here are the supported API. The primitives of the chain (`match_features`,
`select_correspondences`, `consistency_matrix`, `leading_eigenvector`, `sgv_score`,
`inlier_profile`) are public in `geoadapt_jax.gcc.core`, for research. The modules
`classifier`, `batched` and `verification` hold the classifier's internals and the chunking
helpers the library's own training code uses. Test oracles and the kernels' documented names
for benchmarks live in `geoadapt_jax.testing`.
"""

from geoadapt_jax.gcc import core  # noqa: F401  (gcc.core: the primitives, for research)
from geoadapt_jax.gcc.batched import score_candidate_sets, score_pairs
from geoadapt_jax.gcc.classifier import (
    Correspondences,
    GCCConfig,
    GCCTuning,
    from_config,
    init_gcc,
    pair_correspondences,
    pair_likelihood,
)
from geoadapt_jax.gcc.core import power_iteration
from geoadapt_jax.gcc.verification import Inliers, Verification, verify, verify_batch

__all__ = [
    # configuration and parameters
    "GCCConfig",
    "GCCTuning",
    "from_config",
    "init_gcc",
    # one pair
    "Correspondences",
    "pair_correspondences",
    "pair_likelihood",
    "power_iteration",
    # many pairs
    "score_pairs",
    "score_candidate_sets",
    # verification of retrieval candidates
    "Inliers",
    "Verification",
    "verify",
    "verify_batch",
]
