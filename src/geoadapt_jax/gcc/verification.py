"""Verifying retrieval candidates: the GCC's fast path as a small public API for other pipelines.

`verify` checks one query against K candidates, `verify_batch` A queries against K candidates
each, with the caller's own local features (any width C) and masks. Both return a
`Verification`: the SGV scores, the GCC's betas when parameters are given, and, on request, the
inlier correspondences behind each score. They run the code the pipeline itself runs
(`batched.candidate_set_outputs`: each query's kept rows, pairwise lengths and feature matching
are shared by all its candidates), so the call a user writes is the fast one. Composing
`match_features`, `select_correspondences` and `sgv_score` under `vmap` gives the same scores
at a fraction of the speed (docs/gcc.md, "Reuse"); those primitives stay for research.

Both are jitted (`config` and `with_inliers` static; arguments are checked before tracing) and
can be called inside another jitted, vmapped or differentiated function. Gradients reach the coordinates and the GCC
parameters; nearest-neighbour matching is discrete, so the features get none.

This module checks arguments and arranges results; the numerics live in `batched.py`.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from geoadapt_jax.gcc import batched, classifier
from geoadapt_jax.gcc.classifier import GCCConfig, GCCTuning, tuning_or_default

__all__ = ["Inliers", "Verification", "verify", "verify_batch"]


class Inliers(NamedTuple):
    """The correspondences behind each score; leading axes as `Verification.scores` ([K] or [A, K]).

    Correspondence slot j of a candidate pairs point `rows_query[..., j]` of the query with point
    `rows_candidate[..., j]` of the candidate (their nearest neighbour in feature space).
    """

    rows_query: jax.Array  # [..., K, num_corr] int32 rows of the query cloud (0 in empty slots)
    rows_candidate: jax.Array  # [..., K, num_corr] int32 matched rows of the candidate (0 in empty slots)
    weights: jax.Array  # [..., K, num_corr] float32 leading eigenvector of M: >= 0, unit norm, 0 in empty slots
    mask: jax.Array  # [..., K, num_corr] bool, filled slots (and valid candidates)


class Verification(NamedTuple):
    """Result of `verify` ([K] per field) or `verify_batch` ([A, K])."""

    scores: jax.Array  # [..., K] float32 SGV score v^T M v / N_valid in [0, 1]; 0 for invalid candidates
    betas: Optional[jax.Array] = None  # [..., K] float32 GCC pair likelihood in (0, 1); None without params
    inliers: Optional[Inliers] = None  # with with_inliers=True


def _shape(x):
    return tuple(jnp.shape(x))


def _check(name, nlead, query, cands, valid, params, config):
    """Shapes of the arguments -> (lead, N, C, K, M); clear errors naming what was seen."""
    a = "A, " if nlead else ""
    qx, qf, qm = (_shape(x) if x is not None else None for x in query)
    cx, cf, cm = (_shape(x) if x is not None else None for x in cands)
    if len(qx) != nlead + 2 or qx[-1] != 3:
        raise ValueError(f"{name}: query_xyz must be [{a}N, 3] float32 metres, got shape {qx}")
    lead, n = qx[:nlead], qx[nlead]
    if len(qf) != nlead + 2 or qf[:-1] != lead + (n,):
        raise ValueError(f"{name}: query_feat must be [{a}N, C] with {a}N = {lead + (n,)} from query_xyz, got shape {qf}")
    c = qf[-1]
    if qm is not None and qm != lead + (n,):
        raise ValueError(f"{name}: query_mask must be [{a}N] = {lead + (n,)} bool, got shape {qm}")
    if len(cx) != nlead + 3 or cx[:nlead] != lead or cx[-1] != 3:
        want = f"{lead + ('K', 'M', 3)}" if nlead else "[K, M, 3]"
        raise ValueError(f"{name}: cand_xyz must be {want} float32 metres (K candidates of M points), got shape {cx}")
    k, m = cx[nlead], cx[nlead + 1]
    if cf != lead + (k, m, c):
        raise ValueError(f"{name}: cand_feat must be [{a}K, M, C] = {lead + (k, m, c)} (K, M from cand_xyz, C from "
                         f"query_feat), got shape {cf}")
    if cm is not None and cm != lead + (k, m):
        raise ValueError(f"{name}: cand_mask must be [{a}K, M] = {lead + (k, m)} bool, got shape {cm}")
    if valid is not None and _shape(valid) != lead + (k,):
        raise ValueError(f"{name}: valid must be [{a}K] = {lead + (k,)} bool (real candidates), got shape {_shape(valid)}")
    if params is not None:
        try:
            width = _shape(params["dense_0"]["kernel"])[0]
        except (KeyError, TypeError, IndexError):
            raise ValueError(f"{name}: params must come from gcc.init_gcc (a dict with 'dense_0' ... layers), "
                             f"got {type(params).__name__}") from None
        if width != classifier.input_width(config):
            raise ValueError(f"{name}: params take profiles of width {width} but config gives "
                             f"{classifier.input_width(config)} (num_corr={config.num_corr}, "
                             f"context={config.context!r}); pass the GCCConfig the parameters were made for")
    return lead, n, c, k, m


def _run(name, nlead, query_xyz, query_feat, query_mask, cand_xyz, cand_feat, cand_mask, params, valid, config,
         tuning, with_inliers):
    lead, n, _, k, m = _check(name, nlead, (query_xyz, query_feat, query_mask), (cand_xyz, cand_feat, cand_mask),
                              valid, params, config)
    qm = jnp.ones(lead + (n,), bool) if query_mask is None else jnp.asarray(query_mask, bool)
    cm = jnp.ones(lead + (k, m), bool) if cand_mask is None else jnp.asarray(cand_mask, bool)
    anchors = {"xyz": jnp.asarray(query_xyz, jnp.float32), "feat": jnp.asarray(query_feat, jnp.float32), "mask": qm}
    cands = {"xyz": jnp.asarray(cand_xyz, jnp.float32), "feat": jnp.asarray(cand_feat, jnp.float32), "mask": cm}
    if not nlead:  # one query: a batch of one
        anchors = {f: x[None] for f, x in anchors.items()}
        cands = {f: x[None] for f, x in cands.items()}
        valid = None if valid is None else jnp.asarray(valid, bool)[None]
    elif valid is not None:
        valid = jnp.asarray(valid, bool)
    out = batched.candidate_set_outputs(anchors, cands, config, tuning, with_profile=params is not None)
    scores = out["scores"]
    betas = None
    if params is not None:
        betas = jax.nn.sigmoid(classifier.candidate_logits(params, out["profiles"], scores, config, valid))
    inliers = None
    if with_inliers:
        mask = out["corr_mask"] if valid is None else out["corr_mask"] & valid[..., None]
        inliers = Inliers(jnp.where(mask, out["rows_a"], 0), jnp.where(mask, out["rows_b"], 0),
                          jnp.where(mask, out["weights"], 0.0), mask)
    if valid is not None:
        scores = jnp.where(valid, scores, 0.0)
        betas = None if betas is None else jnp.where(valid, betas, 0.0)
    res = Verification(scores, betas, inliers)
    if not nlead:
        res = jax.tree_util.tree_map(lambda x: x[0], res)
    return res


_run_jit = jax.jit(_run, static_argnames=("name", "nlead", "config", "tuning", "with_inliers"))


def _call(name, nlead, args, params, valid, config, tuning, with_inliers):
    # Checked before jit: a non-GCCConfig would otherwise fail as an unhashable static argument.
    if not isinstance(config, GCCConfig):
        raise TypeError(f"{name}: config must be a gcc.GCCConfig, got {type(config).__name__}")
    return _run_jit(name, nlead, *args, params, valid, config, tuning_or_default(tuning), bool(with_inliers))


def verify(query_xyz, query_feat, query_mask, cand_xyz, cand_feat, cand_mask, params=None, valid=None, *,
           config: GCCConfig = GCCConfig(), tuning: GCCTuning | None = None,
           with_inliers: bool = False) -> Verification:
    """Geometric verification of one query against K candidates -> `Verification` of [K] arrays.

    Args:
      query_xyz: [N, 3] float32, metres; query_feat: [N, C] float32 local features (any C);
        query_mask: [N] bool real points, or None (all real).
      cand_xyz: [K, M, 3] float32, metres; cand_feat: [K, M, C] float32; cand_mask: [K, M] bool
        or None. M may differ from N.
      params: GCC parameters from `init_gcc` (or a trained GCC) for betas; None: scores only.
      valid: [K] bool or None; invalid candidates (padding) get score, beta and inliers 0 and
        stay out of the anchor context (`context="anchor"`).
      config: GCCConfig (static: one compilation per config and shapes). Read here: num_corr
        (correspondence slots: the first num_corr real points of the query, so shuffle or
        subsample clouds first), d_thr (metres; ~4 voxels: 1.2 m at 0.3-0.5 m voxels, 0.4 m at
        0.1 m), num_iters, selection, mutual, and for betas sort, scale, context.
        With params it must be the config the parameters were made for.
      tuning: GCCTuning or None (static); block_size takes the matrix-free route.
      with_inliers: static; also return the correspondences and their eigenvector weights.

    Returns:
      Verification(scores [K], betas [K] or None, inliers `Inliers` of [K, num_corr] or None).
      Scores are SGV's v^T M v / N_valid: m_ij = max(0, 1 - d_ij^2 / d_thr^2) on the lengths
      between correspondences, v the power-iteration eigenvector from ones.

    Jitted; works inside a caller's jit, vmap and grad. Each candidate's score equals the
    composition `match_features` -> `select_correspondences` -> `sgv_score` with the config's
    settings (float32 rounding); the query's share of the work is done once for all K.
    """
    return _call("gcc.verify", 0, (query_xyz, query_feat, query_mask, cand_xyz, cand_feat, cand_mask), params,
                 valid, config, tuning, with_inliers)


def verify_batch(query_xyz, query_feat, query_mask, cand_xyz, cand_feat, cand_mask, params=None, valid=None, *,
                 config: GCCConfig = GCCConfig(), tuning: GCCTuning | None = None,
           with_inliers: bool = False) -> Verification:
    """`verify` for A queries, each against its own K candidates -> `Verification` of [A, K] arrays.

    Args:
      query_xyz [A, N, 3], query_feat [A, N, C], query_mask [A, N] or None;
      cand_xyz [A, K, M, 3], cand_feat [A, K, M, C], cand_mask [A, K, M] or None;
      params, valid ([A, K]), config, with_inliers: as `verify`.

    Queries run one after another (each against all its candidates), so the working set is one
    query's, whatever A; the same numbers as `verify` per query.
    """
    return _call("gcc.verify_batch", 1, (query_xyz, query_feat, query_mask, cand_xyz, cand_feat, cand_mask), params,
                 valid, config, tuning, with_inliers)
