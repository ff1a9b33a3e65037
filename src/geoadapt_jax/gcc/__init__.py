"""Geometric Consistency Classifier (GCC): spectral geometric verification as a JAX library.

Pure functions, each usable under `jit`, `vmap` and `grad`; docs/gcc.md documents every name
below with an example. `verify` / `verify_batch` verify retrieval candidates in other
pipelines (the fast path); `pair_correspondences` is the one-pair chain (correspondences,
leading eigenvector, SGV score) that every route computes; the `core` primitives under it stay
available for research. Host tuning (chunking, the matrix-free route) is a `GCCTuning`, kept
out of `GCCConfig`.

The modules `core`, `classifier`, `batched` and `verification` hold more (one-pair variants,
chunking helpers); only the names here are the supported API. Test oracles and the kernels'
documented names for benchmarks live in `geoadapt_jax.testing`.
"""

from geoadapt_jax.gcc.batched import candidate_set_profiles, pair_profiles, score_candidate_sets, score_pairs
from geoadapt_jax.gcc.classifier import (
    Correspondences,
    GCCConfig,
    GCCTuning,
    candidate_logits,
    context_features,
    from_config,
    gcc_logit,
    init_gcc,
    input_width,
    pair_correspondences,
    pair_likelihood,
    tuning_from_config,
)
from geoadapt_jax.gcc.core import (
    consistency_matrix,
    inlier_profile,
    leading_eigenvector,
    match_features,
    power_iteration,
    select_correspondences,
    sgv_score,
)
from geoadapt_jax.gcc.verification import Inliers, Verification, verify, verify_batch

__all__ = [
    # configuration and parameters
    "GCCConfig",
    "GCCTuning",
    "from_config",
    "tuning_from_config",
    "init_gcc",
    # one pair
    "Correspondences",
    "pair_correspondences",
    "pair_likelihood",
    # primitives of the chain
    "match_features",
    "select_correspondences",
    "consistency_matrix",
    "power_iteration",
    "leading_eigenvector",
    "sgv_score",
    "inlier_profile",
    # the classifier's MLP and its anchor context
    "gcc_logit",
    "input_width",
    "context_features",
    "candidate_logits",
    # many pairs
    "score_pairs",
    "pair_profiles",
    "score_candidate_sets",
    "candidate_set_profiles",
    # verification of retrieval candidates
    "Inliers",
    "Verification",
    "verify",
    "verify_batch",
]
