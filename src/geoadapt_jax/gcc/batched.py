"""Many pairs at once: chunked, shardable GCC scoring and SGV scores.

`score_pairs` vmaps the one-pair route (`classifier.pair_correspondences`, fast form) over
chunks of pairs and runs the chunks one after another, so at most one chunk's [chunk, N, N]
working set is alive at a time. Pairs are laid out as [chunk, n_chunks] before the loop, so
when the pair axis is sharded over devices (in blocks, `jax.jit` with `NamedSharding`) every
device keeps scoring its own pairs: there is no gather and no host callback anywhere.

On the dense path (`GCCTuning.block_size=None`) the pair route is the fused one of
`_kernels.py` (the same numbers as the one-pair functions within float32 rounding); chunks
default to about 1 MiB of consistency matrices, so the ten matrix-vector products of a chunk
read M from cache instead of from memory. `geoadapt_jax.testing.score_pairs_reference` keeps
the direct composition of the one-pair functions; tests check the two against each other.

`score_candidate_sets` / `candidate_set_profiles` take pairs as anchors and their candidates
and, on the same route, do each anchor's share once (`_anchor_outputs`): its kept rows,
features and pairwise lengths, and one matching product for several candidates at a time.
`candidate_set_outputs` returns everything those routes compute (scores, profiles, the
unsorted eigenvector and the kept rows) for `gcc.verify` / `gcc.verify_batch`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from geoadapt_jax.gcc import _kernels, classifier, core
from geoadapt_jax.gcc.classifier import GCCConfig, GCCTuning, blockwise, tuning_or_default

# The fused kernels, under the names `geoadapt_jax.testing` documents for tests and benchmarks.
from geoadapt_jax.gcc._kernels import (  # noqa: F401
    chunked,
    first_argmin_blocked,
    first_argmin_rows,
    first_rows,
    kernel_sizes,
    lengths,
    match_lhs,
    match_rhs,
    nearest_in_b,
    set_kernel_sizes,
    sort_desc_nonneg,
)


def pair_bytes(n_a, n_b, config: GCCConfig, tuning: GCCTuning | None = None) -> int:
    """Rough float32 working set of one pair inside `score_pairs` (bytes)."""
    tuning = tuning_or_default(tuning)
    k = config.num_corr
    if blockwise(config, tuning):
        rows = tuning.block_size
        return 4 * (3 * rows * max(n_b, k) + 16 * (n_a + n_b + k))
    # feature distances [Na, Nb] (+ its transposed argmin input when mutual), M and the two
    # length matrices XLA may keep while building it.
    return 4 * ((2 if config.mutual else 1) * n_a * n_b + 3 * k * k + 16 * (n_a + n_b + k))


# Consistency-matrix bytes per chunk on the fast path: a chunk's M is read num_iters times, so
# it should stay in the per-core L2 cache (2 MiB on the machines this was tuned on).
_CACHE_BYTES = 1 << 20


def budget_chunk_size(num_pairs, n_a, n_b, config: GCCConfig, tuning: GCCTuning | None = None) -> int:
    """Pairs per chunk from tuning.chunk_size or `memory_budget_mb` alone (the reference path)."""
    tuning = tuning_or_default(tuning)
    if tuning.chunk_size is not None:
        return max(1, min(int(tuning.chunk_size), int(num_pairs)))
    budget = int(tuning.memory_budget_mb) * (1 << 20)
    return max(1, min(int(num_pairs), budget // max(pair_bytes(n_a, n_b, config, tuning), 1)))


def auto_chunk_size(num_pairs, n_a, n_b, config: GCCConfig, tuning: GCCTuning | None = None) -> int:
    """Pairs per chunk of `score_pairs`: tuning.chunk_size, else as many as fit both
    `memory_budget_mb` and (dense path) about 1 MiB of consistency matrices (>= 1)."""
    tuning = tuning_or_default(tuning)
    c = budget_chunk_size(num_pairs, n_a, n_b, config, tuning)
    if tuning.chunk_size is None and not blockwise(config, tuning):
        c = max(1, min(c, _CACHE_BYTES // (4 * config.num_corr * config.num_corr)))
    return c


def chunked_vmap(fn, args, chunk_size):
    """`jax.vmap(fn)(*args)` computed `chunk_size` pairs at a time (leading axis P of args).

    The last chunk is padded with copies of zeros whose results are dropped; `fn` must therefore
    be safe on all-zero inputs (a fully masked pair is). Outputs keep the leading axis P.
    """
    return _kernels.chunked(jax.vmap(fn), args, chunk_size)


def _pair_outputs(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig, tuning: GCCTuning,
                  with_profile: bool = True):
    """One pair -> (profile, Correspondences) on the fastest route for `tuning`.

    with_profile=False: the profile is the raw eigenvector (for callers that read only scores).
    """
    c = classifier.pair_correspondences(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config, tuning, fast=True)
    if not with_profile:
        return c.eigenvector, c
    if tuning.block_size is None:
        return _kernels.fast_profile(c.eigenvector, c.mask, config), c
    return core.inlier_profile(c.eigenvector, c.mask, sort=config.sort, scale=config.scale), c


def _shares_anchor_rows(config: GCCConfig, tuning: GCCTuning) -> bool:
    """True when a pair's kept rows of a depend only on a (dense path, one-directional "first")."""
    return tuning.block_size is None and not config.mutual and config.selection == "first"


def _anchor_outputs(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig, tuning: GCCTuning,
                    with_score: bool, with_inliers: bool = False, with_profile: bool = True):
    """Results of one anchor against K candidates, sharing the anchor's work.

    Args:
      xyz_a, feat_a, mask_a: the anchor, [Na, 3], [Na, C], [Na] bool.
      xyz_b, feat_b, mask_b: its candidates, [K, Nb, 3], [K, Nb, C], [K, Nb] bool.
    Returns (profile [K, num_corr], corr_mask [K, num_corr]), then scores [K] with with_score,
    then eigenvectors, rows_a, rows_b ([K, num_corr] each) with with_inliers. Valid only when
    `_shares_anchor_rows`: then the kept rows of the anchor are the same for every candidate
    (a candidate with no valid point keeps none), so the anchor's rows, features and pairwise
    lengths are computed once, and its features meet all the candidates' in one
    [K Nb, C+1] x [C+1, num_corr] product per loop step instead of K small ones.
    """
    k = config.num_corr
    ma = jnp.asarray(mask_a, bool)
    mb = jnp.asarray(mask_b, bool)
    kk, nb = mb.shape
    rows_a, kept = _kernels.first_rows(ma, k)
    corr = kept[None, :] & jnp.any(mb, axis=1)[:, None]  # [K, num_corr]
    rhs = _kernels.match_rhs(jnp.where(ma[:, None], feat_a, 0.0)[rows_a])  # [num_corr, C+1]
    len_a = _kernels.lengths(jnp.where(ma[:, None], xyz_a, 0.0).T[:, rows_a])

    def match(fb, mbc):  # [c, Nb, C], [c, Nb] -> [c, num_corr]; as `nearest_in_b` per candidate
        lhs = _kernels.match_lhs(fb, mbc)
        c = lhs.shape[0]
        prod = (lhs.reshape(c * nb, -1) @ rhs.T).reshape(c, nb, k)
        return _kernels.first_argmin_blocked(prod, axis=1)

    per_cand = 4 * nb * k
    rows_b = _kernels.chunked(match, (feat_b, mb), max(1, _kernels.MATCH_BYTES // per_cand))
    rows_b = jnp.where(corr, rows_b, 0)

    def one(xb, mbi, rb, cm):
        cb = jnp.where(mbi[:, None], xb, 0.0).T[:, rb]
        e, score = _kernels.fast_eigenvector(len_a, cb, cm, config)
        out = (_kernels.fast_profile(e, cm, config) if with_profile else e, cm)
        if with_score:
            out = out + (score,)
        if with_inliers:
            out = out + (e,)
        return out

    out = chunked_vmap(one, (xyz_b, mb, rows_b, corr), auto_chunk_size(kk, k, nb, config, tuning))
    if with_inliers:
        return (*out, jnp.where(corr, rows_a[None, :], 0), rows_b)
    return out


def _check_batch(name, batch):
    for k in ("xyz", "feat", "mask"):
        if k not in batch:
            raise ValueError(f"score_pairs: {name} lacks key {k!r}; expected xyz [P,N,3], feat [P,N,C], mask [P,N]")
    p, n = batch["mask"].shape
    if batch["xyz"].shape != (p, n, 3) or batch["feat"].shape[:2] != (p, n):
        raise ValueError(
            f"score_pairs: {name} shapes disagree: xyz {batch['xyz'].shape}, feat "
            f"{batch['feat'].shape}, mask {batch['mask'].shape} (expected [P,N,3], [P,N,C], [P,N])"
        )
    return p, n


def _profiles(batch_a, batch_b, config: GCCConfig, tuning: GCCTuning | None, with_score: bool = False):
    tuning = tuning_or_default(tuning)
    pa, na = _check_batch("batch_a", batch_a)
    pb, nb = _check_batch("batch_b", batch_b)
    if pa != pb:
        raise ValueError(f"score_pairs: batch_a has {pa} pairs, batch_b {pb}")
    args = (batch_a["xyz"], batch_a["feat"], batch_a["mask"], batch_b["xyz"], batch_b["feat"], batch_b["mask"])

    def one(xa, fa, ma, xb, fb, mb):
        prof, c = _pair_outputs(xa, fa, ma, xb, fb, mb, config, tuning)
        return (prof, c.mask, c.score) if with_score else (prof, c.mask)

    return chunked_vmap(one, args, auto_chunk_size(pa, na, nb, config, tuning))


def pair_profiles(batch_a, batch_b, config: GCCConfig, tuning: GCCTuning | None = None):
    """Inlier profiles of P pairs -> ([P, num_corr] float32, [P, num_corr] bool), chunked.

    Args:
      batch_a, batch_b: {"xyz": [P, N, 3] float32 metres, "feat": [P, N, C] float32,
        "mask": [P, N] bool}; pair p is (batch_a[p], batch_b[p]). Na and Nb may differ.
      config: GCCConfig (static); tuning: GCCTuning or None (static; chunking, matrix-free route).

    Equal to `classifier.pair_profile` per pair up to float32 rounding (fast path on the dense
    route, see the module docstring).
    """
    return _profiles(batch_a, batch_b, config, tuning)


def pair_profiles_and_scores(batch_a, batch_b, config: GCCConfig, tuning: GCCTuning | None = None):
    """`pair_profiles` plus each pair's SGV score -> ([P, num_corr], [P, num_corr] bool, [P]).

    The score v^T M v / N_valid uses the same correspondences and eigenvector as the profile
    (one extra matrix-vector product per pair).
    """
    return _profiles(batch_a, batch_b, config, tuning, with_score=True)


def score_candidate_sets(params, anchors, candidates, config: GCCConfig, valid=None, tuning: GCCTuning | None = None):
    """Pair likelihoods of A anchors against K candidates each -> beta [A, K] float32.

    Args:
      params: GCC parameters (`init_gcc`).
      anchors: {"xyz": [A, N, 3], "feat": [A, N, C], "mask": [A, N]}.
      candidates: {"xyz": [A, K, N', 3], "feat": [A, K, N', C], "mask": [A, K, N']}.
      config: GCCConfig (static). With context="anchor" each pair is scored relative to its
        anchor's other candidates (`classifier.context_features`); with "none" this equals
        `score_pairs` of the A*K pairs.
      valid: [A, K] bool or None; invalid candidates (padding) are left out of the context and
        their betas are meaningless.
      tuning: GCCTuning or None (static).

    Jit- and vmap-friendly like `score_pairs`; anchors run one after another, each against all
    its candidates (`candidate_set_profiles`).
    """
    for k in ("xyz", "feat", "mask"):
        if k not in anchors or k not in candidates:
            raise ValueError(f"score_candidate_sets: anchors and candidates need key {k!r}")
    a = anchors["mask"].shape[0]
    if candidates["mask"].ndim != 3 or candidates["mask"].shape[0] != a:
        raise ValueError(f"score_candidate_sets: candidates' mask must be [A={a}, K, N], got {candidates['mask'].shape}")
    profiles, scores = _candidate_set_profiles(anchors, candidates, config, tuning, config.context == "anchor")
    logits = classifier.candidate_logits(params, profiles, scores, config, valid)
    return jax.nn.sigmoid(logits)


def candidate_set_profiles(anchors, candidates, config: GCCConfig, tuning: GCCTuning | None = None):
    """Inlier profiles and SGV scores of A anchors against K candidates each.

    Args: anchors / candidates / config / tuning as `score_candidate_sets`.
    Returns: ([A, K, num_corr] float32 profiles, [A, K] float32 SGV scores); the same numbers as
    `pair_profiles_and_scores` of the A*K (anchor, candidate) pairs, within float32 rounding.

    On the dense path with one-directional "first" selection (the default) each anchor's own
    work (kept rows, features, pairwise lengths) is done once for its K candidates and the
    feature matching of a loop step is one matrix product; otherwise the anchors are repeated.
    Anchors run one after another (each against all its candidates, chunked), so the working
    set is one anchor's, whatever A.
    """
    return _candidate_set_profiles(anchors, candidates, config, tuning, True)


def _candidate_set_profiles(anchors, candidates, config: GCCConfig, tuning: GCCTuning | None, with_score: bool):
    """`candidate_set_profiles`; with_score=False returns zeros for the scores (not computed)."""
    tuning = tuning_or_default(tuning)
    a = anchors["mask"].shape[0]
    kk = candidates["mask"].shape[1]
    if not _shares_anchor_rows(config, tuning):
        rep = {k: jnp.repeat(jnp.asarray(anchors[k]), kk, axis=0) for k in ("xyz", "feat", "mask")}
        flat = {k: jnp.reshape(jnp.asarray(candidates[k]), (a * kk,) + candidates[k].shape[2:])
                for k in ("xyz", "feat", "mask")}
        out = _profiles(rep, flat, config, tuning, with_score=with_score)
        scores = out[2] if with_score else jnp.zeros(out[0].shape[:1], out[0].dtype)
        return out[0].reshape(a, kk, -1), scores.reshape(a, kk)
    args = tuple(jnp.asarray(d[k]) for d in (anchors, candidates) for k in ("xyz", "feat", "mask"))

    def one_anchor(xa, fa, ma, xb, fb, mb):
        out = _anchor_outputs(xa, fa, ma, xb, fb, mb, config, tuning, with_score)
        return out[0], (out[2] if with_score else jnp.zeros(out[0].shape[:1], out[0].dtype))

    return chunked_vmap(one_anchor, args, 1)


def candidate_set_outputs(anchors, candidates, config: GCCConfig, tuning: GCCTuning | None = None, *,
                          with_profile: bool = True):
    """Everything the GCC computes for A anchors against K candidates each, on the fastest route.

    Args:
      anchors: {"xyz": [A, Na, 3] float32 metres, "feat": [A, Na, C] float32, "mask": [A, Na] bool}.
      candidates: {"xyz": [A, K, Nb, 3], "feat": [A, K, Nb, C], "mask": [A, K, Nb]}.
      config: GCCConfig (static); tuning: GCCTuning or None (static).
      with_profile: False leaves the profiles' scaling and sort out ("profiles" is then the raw
        eigenvector), for callers that read only scores and inliers.

    Returns a dict of [A, K, ...] arrays: "profiles" [.., num_corr] float32, "scores" [..]
    float32 (SGV v^T M v / N_valid), "weights" [.., num_corr] float32 (the unsorted leading
    eigenvector, 0 in empty slots), "rows_a" / "rows_b" [.., num_corr] int32 (kept rows of the
    anchor and their matched rows of the candidate, 0 in empty slots) and "corr_mask"
    [.., num_corr] bool. The rows and the eigenvector exist on every route anyway; returning
    them costs only their copy out of the loop.

    The shared-anchor route of `candidate_set_profiles` where it applies (dense, one-directional
    "first"), the pair route otherwise; the same numbers either way within float32 rounding.
    """
    tuning = tuning_or_default(tuning)
    a = anchors["mask"].shape[0]
    kk = candidates["mask"].shape[1]
    keys = ("profiles", "corr_mask", "scores", "weights", "rows_a", "rows_b")
    if not _shares_anchor_rows(config, tuning):
        rep = [jnp.repeat(jnp.asarray(anchors[k]), kk, axis=0) for k in ("xyz", "feat", "mask")]
        flat = [jnp.reshape(jnp.asarray(candidates[k]), (a * kk,) + candidates[k].shape[2:])
                for k in ("xyz", "feat", "mask")]

        def one(xa, fa, ma, xb, fb, mb):
            prof, c = _pair_outputs(xa, fa, ma, xb, fb, mb, config, tuning, with_profile)
            return prof, c.mask, c.score, c.eigenvector, c.rows_a, c.rows_b

        out = chunked_vmap(one, (*rep, *flat),
                           auto_chunk_size(a * kk, rep[2].shape[1], flat[2].shape[1], config, tuning))
        return {k: v.reshape((a, kk) + v.shape[1:]) for k, v in zip(keys, out)}
    args = tuple(jnp.asarray(d[k]) for d in (anchors, candidates) for k in ("xyz", "feat", "mask"))

    def one_anchor(xa, fa, ma, xb, fb, mb):
        return _anchor_outputs(xa, fa, ma, xb, fb, mb, config, tuning, True, with_inliers=True,
                               with_profile=with_profile)

    return dict(zip(keys, chunked_vmap(one_anchor, args, 1)))


def score_pairs(params, batch_a, batch_b, config: GCCConfig, tuning: GCCTuning | None = None):
    """Pair likelihoods beta of P pairs -> [P] float32 in (0, 1).

    Args:
      params: GCC parameters from `init_gcc`.
      batch_a, batch_b: {"xyz": [P, N, 3] float32 metres, "feat": [P, N, C] float32 local
        features, "mask": [P, N] bool}; pair p = (batch_a[p], batch_b[p]).
      config: GCCConfig (static under jit).
      tuning: GCCTuning or None (static): `chunk_size` / `memory_budget_mb` bound how many
        pairs are in flight; `block_size` switches to the matrix-free path for very large N.

    Works under jit (shapes static), vmap and grad, and with the pair axis sharded over devices.
    """
    classifier.check_no_context(config, "score_pairs")
    profiles, _ = pair_profiles(batch_a, batch_b, config, tuning)
    return jax.nn.sigmoid(classifier.gcc_logit(params, profiles, config))


def sgv_scores(xyz_a, xyz_b, mask=None, d_thr=0.4, num_iters=5, *, chunk_size=None, block_size=None):
    """Batched `core.sgv_score` over P correspondence sets -> [P] float32.

    Args:
      xyz_a, xyz_b: [P, N, 3] float32, metres; row i of pair p = correspondence i.
      mask: [P, N] bool or None.
      d_thr, num_iters: as `core.sgv_score` (static num_iters).
      chunk_size: pairs per chunk (None: as many as fit 256 MiB).
      block_size: rows per block for the matrix-free path (None: dense M).
    """
    xyz_a = jnp.asarray(xyz_a)
    p, n = xyz_a.shape[:2]
    if mask is None:
        mask = jnp.ones((p, n), bool)
    if chunk_size is None:
        chunk_size = max(1, (256 << 20) // (4 * 3 * n * n))

    def one(xa, xb, m):
        return core.sgv_score(xa, xb, m, d_thr, num_iters, block_size=block_size)

    return chunked_vmap(one, (xyz_a, jnp.asarray(xyz_b), jnp.asarray(mask)), chunk_size)
