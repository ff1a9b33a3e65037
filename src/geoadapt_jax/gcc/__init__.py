"""Geometric Consistency Classifier (GCC): spectral geometric verification as a JAX library.

Pure functions, each usable under `jit`, `vmap` and `grad`; see docs/gcc.md for a guide.
`verify` / `verify_batch` are the entry points for verifying candidates in other pipelines (the
fast path); the one-pair primitives below them stay available for research.
"""

from geoadapt_jax.gcc.batched import (
    auto_chunk_size,
    candidate_set_profiles,
    chunked_vmap,
    pair_profiles,
    pair_profiles_and_scores,
    score_candidate_sets,
    score_pairs,
    score_pairs_logits,
    sgv_scores,
)
from geoadapt_jax.gcc.classifier import (
    GCCConfig,
    candidate_logits,
    context_features,
    from_config,
    gcc_logit,
    init_gcc,
    input_width,
    pair_likelihood,
    pair_logit,
    pair_profile,
    pair_profile_and_score,
)
from geoadapt_jax.gcc.core import (
    consistency_matrix,
    consistency_matvec,
    inlier_profile,
    leading_eigenvector,
    leading_eigenvector_blockwise,
    match_features,
    select_correspondences,
    sgv_score,
)
from geoadapt_jax.gcc.verification import Inliers, Verification, verify, verify_batch

__all__ = [
    "GCCConfig",
    "Inliers",
    "Verification",
    "auto_chunk_size",
    "candidate_logits",
    "candidate_set_profiles",
    "chunked_vmap",
    "consistency_matrix",
    "consistency_matvec",
    "context_features",
    "from_config",
    "gcc_logit",
    "init_gcc",
    "input_width",
    "inlier_profile",
    "leading_eigenvector",
    "leading_eigenvector_blockwise",
    "match_features",
    "pair_likelihood",
    "pair_logit",
    "pair_profile",
    "pair_profile_and_score",
    "pair_profiles",
    "pair_profiles_and_scores",
    "score_candidate_sets",
    "score_pairs",
    "score_pairs_logits",
    "select_correspondences",
    "sgv_score",
    "sgv_scores",
    "verify",
    "verify_batch",
]
