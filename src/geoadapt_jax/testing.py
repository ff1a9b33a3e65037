"""Test oracles and references, and the documented names benchmarks may use.

Nothing in the library calls this module: it holds what tests compare the fast routes against
(the direct compositions of the one-pair functions) and gives the internals that tests and
benchmarks measure stable, public names, so no caller has to reach into a private module.
Benchmarks use only the public API and this module (tests/test_architecture.py checks that).

References (slow, plain compositions; the same numbers as the fast routes within float32
rounding, asserted by tests/gcc):
  score_pairs_reference            `gcc.score_pairs` as a chunked vmap of `pair_profile`
  pair_profiles_reference          its profiles (and scores)
  chunked_vmap_reference           the former transpose-then-`lax.map` chunking
  verify_candidates_reference      `index.verify_candidates` / `measure_candidates` from
                                   `registration.correspondences` per candidate
Kernels of the fast route (what the benchmarks time and the tests check against brute force):
  first_argmin_rows, first_argmin_blocked, first_rows, nearest_in_b, match_lhs, match_rhs,
  pairwise_lengths, sort_desc_nonneg, chunked, safe_norm, masked_median, budget_chunk_size,
  auto_chunk_size, POWER_EPS, SQRT_EPS, kernel_settings (ARGMIN_BLOCK / MATCH_BYTES).
The routes the benchmarks measure against (the two contexts restore the library's on exit):
  reference_neighbour_ops   context: kNN, ball query and FPS by their first implementations
  context_median            context: another masked median in the anchor context
  voxel_downsample          `ops.voxel_downsample` with the choice of its in-jit reduction
  forget_last_row           takes the last stored scan out of a `LoopClosureIndex` again
"""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
from jax import lax

from geoadapt_jax.gcc import batched, classifier, core
from geoadapt_jax.gcc.batched import (  # noqa: F401  (re-exported under documented names)
    auto_chunk_size,
    budget_chunk_size,
    chunked,
    first_argmin_blocked,
    first_argmin_rows,
    first_rows,
    match_lhs,
    match_rhs,
    nearest_in_b,
    sort_desc_nonneg,
)
from geoadapt_jax.gcc.batched import lengths as pairwise_lengths  # noqa: F401
from geoadapt_jax.gcc.classifier import GCCConfig, GCCTuning, masked_median  # noqa: F401
from geoadapt_jax.gcc.core import POWER_EPS, SQRT_EPS, safe_norm  # noqa: F401
from geoadapt_jax.ops import neighbors, sampling, voxel

__all__ = [
    "POWER_EPS",
    "SQRT_EPS",
    "auto_chunk_size",
    "budget_chunk_size",
    "chunked",
    "chunked_vmap_reference",
    "context_median",
    "first_argmin_blocked",
    "first_argmin_rows",
    "first_rows",
    "forget_last_row",
    "kernel_settings",
    "kernel_sizes",
    "masked_median",
    "match_lhs",
    "match_rhs",
    "nearest_in_b",
    "pair_profiles_reference",
    "pairwise_lengths",
    "reference_neighbour_ops",
    "safe_norm",
    "score_pairs_reference",
    "sort_desc_nonneg",
    "sorted_median",
    "verify_candidates_reference",
    "voxel_downsample",
]


def kernel_sizes():
    """(ARGMIN_BLOCK, MATCH_BYTES) of the fast route now in force: rows per block of the
    blocked argmin, and bytes of one matching product per loop step of the shared-anchor route."""
    return batched.kernel_sizes()


@contextlib.contextmanager
def kernel_settings(argmin_block: int | None = None, match_bytes: int | None = None):
    """Context in which the fast route uses other ARGMIN_BLOCK / MATCH_BYTES (None keeps one).

    Both are read when a call is traced, so trace (call a fresh jit) inside the context.
    """
    saved = batched.set_kernel_sizes(argmin_block, match_bytes)
    try:
        yield
    finally:
        batched.set_kernel_sizes(*saved)


@contextlib.contextmanager
def reference_neighbour_ops():
    """Context in which `ops.knn`, `ops.ball_query` and `ops.farthest_point_sampling` (and so
    the encoder) run their first implementations: the same neighbours and samples, ~30x (kNN)
    and ~7x (FPS) slower under vmap on CPU. The fast kernels are back on exit.

    Read when those functions are called, so inside a jit when it is traced: trace (call a
    fresh jit) inside the context, and do not reuse that jit outside it.
    """
    old_knn = neighbors.set_reference_kernel(True)
    old_fps = sampling.set_reference_kernel(True)
    try:
        yield
    finally:
        sampling.set_reference_kernel(old_fps)
        neighbors.set_reference_kernel(old_knn)


@contextlib.contextmanager
def context_median(median_fn):
    """Context in which the anchor context (`gcc.classifier.context_features`, so
    `score_candidate_sets` with ``context="anchor"``) takes its medians with
    ``median_fn(x [..., K], valid [..., K]) -> [...]`` instead of `masked_median`; restored on
    exit. Read when a call is traced: trace (call a fresh jit) inside the context."""
    old = classifier.set_context_median(median_fn)
    try:
        yield
    finally:
        classifier.set_context_median(old)


def sorted_median(x, valid):
    """Reference of the anchor context's masked median by a full sort of the K values (how it
    was computed before the TopK route of `masked_median`).

    x: [..., K] float; valid: [..., K] bool. Returns [...]: the median of the valid values (the
    mean of the two middle ones for an even count), 0 where none is valid.
    """
    import jax.numpy as jnp

    big = jnp.finfo(x.dtype).max
    srt = jnp.sort(jnp.where(valid, x, big), axis=-1)
    n = jnp.sum(valid, axis=-1)

    def take(i):
        return jnp.take_along_axis(srt, i[..., None], axis=-1)[..., 0]

    # Halves first: with no valid value both middles are the float's maximum, whose sum overflows.
    return jnp.where(n > 0, 0.5 * take(jnp.maximum((n - 1) // 2, 0)) + 0.5 * take(jnp.maximum(n // 2, 0)), 0.0)


def voxel_downsample(xyz, mask, voxel_size, reduce: str = "segment"):
    """`ops.voxel_downsample` without its argument checks, with the in-jit reduction to use:
    "segment" (the library's, a segment_sum over the sorted voxel runs) or "scan" (a segmented
    associative scan, no scatter-add; the same voxels).

    xyz: [N, 3] float, metres; mask: [N] bool; voxel_size: scalar > 0, metres (may be traced).
    Returns (xyz_out [N, 3] centroids packed at the front, mask_out [N] bool).
    """
    return voxel.voxel_downsample_unchecked(xyz, mask, voxel_size, reduce=reduce)


def forget_last_row(index) -> None:
    """Takes the last stored scan out of a `LoopClosureIndex` again (`index.truncate(len - 1)`),
    so a measurement of `add` leaves the stored scans as they were."""
    if len(index) == 0:
        raise ValueError("forget_last_row: the index stores no scan")
    index.truncate(len(index) - 1)


def chunked_vmap_reference(fn, args, chunk_size):
    """`jax.vmap(fn)(*args)` with chunks moved to the front by a transpose, then `lax.map`."""
    p = jax.tree_util.tree_leaves(args)[0].shape[0]
    c = max(1, min(int(chunk_size), p))
    vfn = jax.vmap(fn)
    if c >= p:
        return vfn(*args)
    n_chunks = -(-p // c)
    pad = n_chunks * c - p

    def to_chunks(x):
        x = jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))
        return jnp.swapaxes(x.reshape((c, n_chunks) + x.shape[1:]), 0, 1)

    def from_chunks(y):
        y = jnp.swapaxes(y, 0, 1)
        return y.reshape((n_chunks * c,) + y.shape[2:])[:p]

    out = lax.map(lambda xs: vfn(*xs), jax.tree_util.tree_map(to_chunks, args))
    return jax.tree_util.tree_map(from_chunks, out)


def pair_profiles_reference(batch_a, batch_b, config: GCCConfig, tuning: GCCTuning | None = None,
                            with_score: bool = False):
    """`batched.pair_profiles` (with_score: `batched.pair_profiles_and_scores`) as the chunked vmap
    of `classifier.pair_profile(_and_score)` (the reference route of `pair_correspondences`)."""
    pa, na = batch_a["mask"].shape
    nb = batch_b["mask"].shape[1]
    args = (batch_a["xyz"], batch_a["feat"], batch_a["mask"], batch_b["xyz"], batch_b["feat"], batch_b["mask"])
    ref = classifier.pair_profile_and_score if with_score else classifier.pair_profile

    def one(xa, fa, ma, xb, fb, mb):
        return ref(xa, fa, ma, xb, fb, mb, config, tuning)

    return chunked_vmap_reference(one, args, budget_chunk_size(pa, na, nb, config, tuning))


def score_pairs_reference(params, batch_a, batch_b, config: GCCConfig, tuning: GCCTuning | None = None):
    """`gcc.score_pairs` as the plain chunked vmap of `classifier.pair_profile` -> [P] float32."""
    profiles, _ = pair_profiles_reference(batch_a, batch_b, config, tuning)
    return jax.nn.sigmoid(classifier.gcc_logit(params, profiles, config))


def _verify_one(qx, qf, qm, cx, cf, cm, gcc_cfg, reg_cfg):
    from geoadapt_jax.registration import correspondences, fit_transform, inlier_spread

    ca, cb, corr_mask, e, m = correspondences(qx, qf, qm, cx, cf, cm, gcc_cfg)
    profile = core.inlier_profile(e, corr_mask, sort=gcc_cfg.sort, scale=gcc_cfg.scale)
    sgv = core.spectral_score(e, m @ e, corr_mask)
    # x_query = T x_candidate: the candidate is cloud b of the registration.
    t, w, n_in = fit_transform(ca, cb, corr_mask, e, reg_cfg)
    return profile, sgv, t, n_in, inlier_spread(ca, w)


def verify_candidates_reference(gcc_params, q_xyz, q_feat, q_mask, c_xyz, c_feat, c_mask, c_valid, gcc_cfg, reg_cfg):
    """What `index.measure_candidates` computes, as the direct composition of the one-pair
    functions (correspondences -> profile -> fit) under vmap -> (beta [K], sgv [K],
    T [K, 4, 4], num_inliers [K], inlier_spread [K]). Jit it with gcc_cfg, reg_cfg static."""
    one = functools.partial(_verify_one, q_xyz, q_feat, q_mask, gcc_cfg=gcc_cfg, reg_cfg=reg_cfg)
    profile, sgv, t, n_in, spread = jax.vmap(one)(c_xyz, c_feat, c_mask)
    valid = None if c_valid is None else jnp.asarray(c_valid, bool)[None]
    beta = jax.nn.sigmoid(classifier.candidate_logits(gcc_params, profile[None], sgv[None], gcc_cfg, valid))[0]
    return beta, sgv, t, n_in, spread
