"""SGV re-ranking (spectral geometric verification) of retrieval candidates.

Each query's top-k candidates (k = 20) are re-sorted by descending SGV score: correspondences
from nearest-neighbour matching of local features (every real point of the query takes its
nearest neighbour in the candidate's feature space, one direction; by default, as SpectralGV,
after dividing each feature channel of each cloud by its L2 norm over the cloud's valid points),
the consistency matrix M of those correspondences, its leading eigenvector v by power iteration
(5 steps by default), and the score ``v^T M v / N_valid``. The descriptor distance is *not*
fused into the score; candidates below rank k keep their places. Used for the
``source_only_sgv`` and ``geoadapt_sgv`` methods.

The numerics are ``gcc.pair_correspondences`` (with ``num_corr``: the GCC's fast route) or
``gcc.core.match_features``, ``gcc.core.select_correspondences`` and ``gcc.core.sgv_score``;
this module only gathers pairs on the host, scores them in fixed-size jitted chunks (the last
padded, so one compilation) and re-sorts.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax import host

__all__ = ["RerankResult", "pair_sgv_scores", "sgv_rerank"]


def _one_pair(xyz_q, feat_q, mask_q, xyz_c, feat_c, mask_c, *, d_thr, num_iters, num_corr, block_size, normalize):
    from geoadapt_jax import gcc
    from geoadapt_jax.gcc import core

    if normalize == "channels":
        # Per cloud, before any matching (what match_features(normalize="channels") does), so
        # the fast route below matches the same normalised features.
        feat_q = core.normalize_channels(feat_q, mask_q)
        feat_c = core.normalize_channels(feat_c, mask_c)
    if num_corr is not None and block_size is None:
        # The GCC's fast dense route (only the first num_corr rows of the query are matched);
        # its score equals core.sgv_score on the same correspondences.
        cfg = gcc.GCCConfig(num_corr=int(num_corr), d_thr=float(d_thr), num_iters=int(num_iters), sort=False, scale=False)
        return gcc.pair_correspondences(xyz_q, feat_q, mask_q, xyz_c, feat_c, mask_c, cfg, fast=True).score
    matched = core.match_features(feat_q, feat_c, mask_q, mask_c)
    idx, valid = matched[0], matched[1]
    if num_corr is None:
        rows_a, rows_b, corr_mask = jnp.arange(idx.shape[0]), idx, valid
    else:
        rows_a, rows_b, corr_mask = core.select_correspondences(idx, valid, num_corr)
    return core.sgv_score(xyz_q[rows_a], xyz_c[rows_b], corr_mask, d_thr, num_iters, block_size=block_size)


def _check_normalize(normalize):
    from geoadapt_jax.gcc.core import FEATURE_NORMALIZATIONS

    normalize = None if normalize in (None, "none") else normalize
    if normalize not in FEATURE_NORMALIZATIONS:
        raise ValueError(f"SGV re-ranking: normalize must be 'channels', 'none' or None, got {normalize!r}")
    return normalize


@functools.partial(jax.jit, static_argnames=("d_thr", "num_iters", "num_corr", "block_size", "normalize"))
def pair_sgv_scores(xyz_q, feat_q, mask_q, xyz_c, feat_c, mask_c, *, d_thr: float = 0.4, num_iters: int = 5,
                    num_corr: int | None = None, block_size: int | None = None, normalize: str | None = "channels"):
    """SGV scores of P pairs.

    Args:
      xyz_q, xyz_c: [P, N, 3] float32 clouds (metres) of the queries and the candidates.
      feat_q, feat_c: [P, N, C] float32 local features.
      mask_q, mask_c: [P, N] bool, real points.
      d_thr: metres (SGV 0.4 at 0.1 m voxels; scale with the voxel size).
      num_iters: power-iteration steps (SGV 5).
      num_corr: keep at most this many correspondences (None: all N rows of the query).
      block_size: matrix-free row blocks for large N (see gcc.core.sgv_score).
      normalize: "channels" (SpectralGV: each channel of each cloud divided by its L2 norm over
        the cloud's valid points before matching; ``gcc.core.normalize_channels``) or
        "none" / None (features as given).

    Returns:
      [P] float32 scores, 0 for a pair without valid correspondences.
    """
    fn = functools.partial(_one_pair, d_thr=d_thr, num_iters=num_iters, num_corr=num_corr, block_size=block_size,
                           normalize=_check_normalize(normalize))
    return jax.vmap(fn)(xyz_q, feat_q, mask_q, xyz_c, feat_c, mask_c)


@dataclasses.dataclass(frozen=True)
class RerankResult:
    """Fields: rankings [Q, K] int64 (first k re-sorted); scores [Q, k] float32 SGV score of
    each re-sorted slot (-inf for empty slots, which sort last)."""

    rankings: np.ndarray
    scores: np.ndarray


def sgv_rerank(rankings, query_xyz, query_feat, query_mask, db_xyz, db_feat, db_mask, *, k: int = 20,
               d_thr: float = 0.4, num_iters: int = 5, num_corr: int | None = None,
               block_size: int | None = None, normalize: str | None = "channels", pair_chunk: int = 64,
               score_fn=None, progress: bool = False, memo: dict | None = None, query_ids=None,
               db_ids=None) -> RerankResult:
    """Re-sort each query's top-k candidates by descending SGV score.

    Args:
      rankings: [Q, K] int, database indices best first (e.g. ``recall.topk_neighbours``);
        -1 marks an empty slot.
      query_xyz: [Q, N, 3] float32, query_feat: [Q, N, C] float32, query_mask: [Q, N] bool.
      db_xyz: [B, N, 3] float32, db_feat: [B, N, C] float32, db_mask: [B, N] bool.
      k: how many leading candidates are re-sorted (clipped to K).
      d_thr, num_iters, num_corr, block_size, normalize: as in ``pair_sgv_scores`` (by default
        SpectralGV's: 5 power iterations, channels normalised).
      pair_chunk: pairs per jitted call (memory O(pair_chunk x N^2) on the dense path).
      score_fn: replaces ``pair_sgv_scores`` (same positional arguments, returns [P]).
      progress: show a tqdm progress bar.
      memo: optional dict of pair scores shared between calls that score pairs of the same
        clouds with the same features and settings (two rankings re-ranked on one set of local
        features): {(query id, database id): score}. Pairs found in it are not scored again,
        the others are added. Needs query_ids [Q] and db_ids [B], the clouds' ids (any ints
        that name a cloud the same way in every call). A pair's score does not depend on the
        pairs it is scored beside, so the result is the one without the memo.

    Returns:
      ``RerankResult``; ties in score keep the original (descriptor) order.
    """
    from tqdm.auto import tqdm

    rankings = np.asarray(rankings, np.int64)
    if rankings.ndim != 2 or rankings.shape[0] != np.shape(query_xyz)[0]:
        raise ValueError(f"sgv_rerank: rankings must be [Q={np.shape(query_xyz)[0]}, K], got {rankings.shape}")
    k = int(min(k, rankings.shape[1]))
    top = rankings[:, :k]
    qi, slot = np.nonzero(top >= 0)
    ci = top[qi, slot]
    if score_fn is None:
        score_fn = functools.partial(pair_sgv_scores, d_thr=float(d_thr), num_iters=int(num_iters),
                                     num_corr=num_corr, block_size=block_size, normalize=_check_normalize(normalize))
    qx, qf, qm = np.asarray(query_xyz), np.asarray(query_feat), np.asarray(query_mask, bool)
    bx, bf, bm = np.asarray(db_xyz), np.asarray(db_feat), np.asarray(db_mask, bool)
    scores = np.full(top.shape, -np.inf, np.float32)
    total = qi.size
    chunk = int(max(1, min(pair_chunk, max(total, 1))))

    def call(_, a, b):
        return np.asarray(score_fn(jnp.asarray(qx[a]), jnp.asarray(qf[a]), jnp.asarray(qm[a]),
                                   jnp.asarray(bx[b]), jnp.asarray(bf[b]), jnp.asarray(bm[b])), np.float32)

    todo = np.arange(total)
    if memo is not None:
        if query_ids is None or db_ids is None:
            raise ValueError("sgv_rerank: memo needs query_ids and db_ids (the ids the memo's pairs are keyed by)")
        query_ids, db_ids = np.asarray(query_ids, np.int64), np.asarray(db_ids, np.int64)
        if query_ids.shape != (qx.shape[0],) or db_ids.shape != (bx.shape[0],):
            raise ValueError(f"sgv_rerank: query_ids must be [{qx.shape[0]}] and db_ids [{bx.shape[0]}], "
                             f"got {query_ids.shape} and {db_ids.shape}")
        keys = list(zip(query_ids[qi].tolist(), db_ids[ci].tolist()))
        known = np.array([key in memo for key in keys], bool)
        if known.any():
            scores[qi[known], slot[known]] = np.array([memo[key] for key, hit in zip(keys, known) if hit], np.float32)
        todo = np.flatnonzero(~known)
    with tqdm(total=todo.size, desc="SGV pairs", unit="pair", disable=not progress) as bar:
        out = host.map_chunks(call, (qi[todo], ci[todo]), chunk, pad="first",
                              on_chunk=lambda start, stop: bar.update(stop - start))
    if out is not None:
        scores[qi[todo], slot[todo]] = out
        if memo is not None:
            memo.update(zip((keys[i] for i in todo.tolist()), out.tolist()))
    order = np.argsort(-scores, axis=1, kind="stable")
    new = rankings.copy()
    new[:, :k] = np.take_along_axis(top, order, axis=1)
    return RerankResult(rankings=new, scores=np.take_along_axis(scores, order, axis=1))
