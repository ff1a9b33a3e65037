"""Recall@N for place-recognition retrieval (host-side numpy, float64).

A query is *evaluated* only if the database holds at least one cloud within ``radius`` of it
(the benchmarks leave the others out); it is *correct at N* if one of its N nearest database
descriptors (L2) lies within ``radius``. ``R@1%`` uses the top ``max(round(B / 100), 1)``
candidates, with Python's ``round`` (half to even), as the Wild-Places evaluation does.

Distances are computed in chunks of queries so memory stays ``O(chunk x B)``; ties in
descriptor distance are broken towards the lower database index, so rankings are
deterministic. This module must not know about models or datasets: it takes plain arrays.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "RecallResult",
    "evaluate_rankings",
    "one_percent",
    "recall_at_n",
    "recall_from_rankings",
    "retrieval_result",
    "topk_neighbours",
]


def one_percent(num_db: int) -> int:
    """Number of candidates that R@1% looks at for a database of ``num_db`` clouds."""
    return max(int(round(num_db / 100.0)), 1)


def _check_2d(name: str, x, dim: int | None = None) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 2 or (dim is not None and x.shape[1] != dim):
        want = f"[n, {dim}]" if dim is not None else "[n, d]"
        raise ValueError(f"{name}: expected a {want} array, got shape {x.shape}")
    return x


def topk_neighbours(query_desc, db_desc, k: int, *, chunk: int = 1024, db_valid=None):
    """The ``k`` nearest database descriptors of every query, by L2 distance.

    Args:
      query_desc: [Q, D] float, query descriptors.
      db_desc: [B, D] float, database descriptors.
      k: number of neighbours (clipped to B).
      chunk: queries per distance block; peak memory is O(chunk x B) float64.
      db_valid: optional function ``db_valid(q_start, q_stop) -> [q_stop - q_start, B] bool``
        saying which database entries each query of the chunk may retrieve (None: all); a
        function rather than a [Q, B] mask so memory stays per chunk. Used by the
        intra-sequence protocol.

    Returns:
      idx: [Q, k] int64 database indices, nearest first; ties go to the lower index. Entries
        beyond a query's number of allowed candidates are -1.
      dist: [Q, k] float64 L2 distances (inf where idx is -1).
    """
    q = _check_2d("query_desc", query_desc).astype(np.float64)
    b = _check_2d("db_desc", db_desc, q.shape[1]).astype(np.float64)
    num_q, num_b = q.shape[0], b.shape[0]
    k = int(min(k, num_b))
    if k < 1:
        raise ValueError(f"topk_neighbours: need k >= 1 and a non-empty database, got k={k}, B={num_b}")
    idx_out = np.full((num_q, k), -1, np.int64)
    dist_out = np.full((num_q, k), np.inf, np.float64)
    b_sq = np.einsum("bd,bd->b", b, b)
    cols = np.arange(num_b)
    for start in range(0, num_q, chunk):
        stop = min(start + chunk, num_q)
        qc = q[start:stop]
        d2 = np.einsum("qd,qd->q", qc, qc)[:, None] + b_sq[None, :] - 2.0 * qc @ b.T
        np.maximum(d2, 0.0, out=d2)
        if db_valid is not None:
            allowed = np.asarray(db_valid(start, stop), bool)
            d2[~allowed] = np.inf
        # argpartition is fast but picks arbitrarily among ties at the k-th value, and the
        # expanded |q|^2 + |b|^2 - 2 q.b can differ in the last bits for identical database
        # rows. So: rows with (near-)ties at the k-th value are ranked over the whole database,
        # the others over their k candidates, both on exact |q - b| and then the index.
        part = np.argpartition(d2, k - 1, axis=1)[:, :k]
        kth = np.take_along_axis(d2, part, axis=1).max(axis=1)
        slack = 1e-9 * np.maximum(kth, 1.0)
        tied = (d2 <= (kth + slack)[:, None]).sum(axis=1) > k
        exact = np.square(qc[:, None, :] - b[part]).sum(-1)
        exact = np.where(np.isfinite(np.take_along_axis(d2, part, axis=1)), exact, np.inf)
        order = np.lexsort((part, exact), axis=1)
        sel = np.take_along_axis(part, order, axis=1)
        sd = np.take_along_axis(exact, order, axis=1)
        for r in np.flatnonzero(tied):
            ex = np.where(np.isfinite(d2[r]), np.square(qc[r][None, :] - b).sum(-1), np.inf)
            sel[r] = np.lexsort((cols, ex))[:k]
            sd[r] = ex[sel[r]]
        finite = np.isfinite(sd)
        idx_out[start:stop] = np.where(finite, sel, -1)
        dist_out[start:stop] = np.where(finite, np.sqrt(sd), np.inf)
    return idx_out, dist_out


@dataclasses.dataclass(frozen=True)
class RecallResult:
    """Recall@N and what it was computed from.

    Fields:
      recalls: {"R@1": .., "R@5": .., "R@1%": ..} in percent (nan where nothing was evaluated).
      num_queries: Q, queries given.
      num_evaluated: queries that had a true match within the radius.
      evaluated: [Q] bool, which queries were evaluated.
      first_correct: [Q] int64, 0-based rank of the first correct candidate among those
        examined, -1 if none (or not evaluated).
      top1_idx: [Q] int64 top-1 database index; top1_desc_dist: [Q] float64 its descriptor
        distance (inf if unknown); top1_geo_dist: [Q] float64 its distance in position.
    """

    recalls: dict
    num_queries: int
    num_evaluated: int
    evaluated: np.ndarray
    first_correct: np.ndarray
    top1_idx: np.ndarray
    top1_desc_dist: np.ndarray
    top1_geo_dist: np.ndarray


def _ns_and_depth(ns, num_db: int):
    labels = [f"R@{int(n)}" for n in ns] + ["R@1%"]
    depths = [int(n) for n in ns] + [one_percent(num_db)]
    if any(d < 1 for d in depths):
        raise ValueError(f"recall ns must be positive integers, got {tuple(ns)}")
    return labels, depths


def evaluate_rankings(rankings, query_pos, db_pos, radius: float, ns=(1, 5), *, num_db=None,
                      top1_desc_dist=None) -> RecallResult:
    """Recall@N from precomputed rankings (e.g. after re-ranking, or ScanContext).

    Args:
      rankings: [Q, K] int, database indices best first; -1 marks an empty slot. Depths larger
        than K examine only the K given (say so when reporting).
      query_pos: [Q, 2|3] float, query positions (metres). db_pos: [B, 2|3] same dimension.
      radius: a retrieved cloud within this distance (inclusive) is a true match.
      ns: the N of R@N; R@1% is always added.
      num_db: database size for the 1% depth (default: len(db_pos)).
      top1_desc_dist: optional [Q] descriptor distance of the top-1 (kept for PR curves).
    """
    rankings = np.asarray(rankings, np.int64)
    qp = _check_2d("query_pos", query_pos).astype(np.float64)
    dp = _check_2d("db_pos", db_pos, qp.shape[1]).astype(np.float64)
    if rankings.ndim != 2 or rankings.shape[0] != qp.shape[0]:
        raise ValueError(f"rankings: expected [Q={qp.shape[0]}, K], got shape {rankings.shape}")
    if rankings.size and rankings.max() >= dp.shape[0]:
        raise ValueError(f"rankings: index {rankings.max()} out of range for a database of {dp.shape[0]}")
    num_db = dp.shape[0] if num_db is None else int(num_db)
    labels, depths = _ns_and_depth(ns, num_db)
    nearest, _ = cKDTree(dp).query(qp, k=1)
    evaluated = nearest <= radius
    valid = rankings >= 0
    geo = np.linalg.norm(qp[:, None, :] - dp[np.maximum(rankings, 0)], axis=-1)
    hit = valid & (geo <= radius) & evaluated[:, None]
    any_hit = hit.any(axis=1)
    first = np.where(any_hit, np.argmax(hit, axis=1), -1)
    n_eval = int(evaluated.sum())
    recalls = {}
    for label, depth in zip(labels, depths):
        ok = (first >= 0) & (first < depth)
        recalls[label] = 100.0 * ok.sum() / n_eval if n_eval else float("nan")
    top1 = rankings[:, 0] if rankings.shape[1] else np.full(qp.shape[0], -1)
    top1_geo = np.where(top1 >= 0, geo[:, 0] if rankings.shape[1] else np.inf, np.inf)
    t1d = np.full(qp.shape[0], np.inf) if top1_desc_dist is None else np.asarray(top1_desc_dist, np.float64)
    return RecallResult(recalls={k: float(v) for k, v in recalls.items()}, num_queries=int(qp.shape[0]),
                        num_evaluated=n_eval, evaluated=evaluated, first_correct=first,
                        top1_idx=top1, top1_desc_dist=t1d, top1_geo_dist=top1_geo)


def retrieval_result(query_desc, db_desc, query_pos, db_pos, radius: float, ns=(1, 5), *,
                     chunk: int = 1024) -> RecallResult:
    """L2 retrieval then Recall@N, with counts and the top-1 details (see ``RecallResult``).

    Args as ``recall_at_n``; ``chunk`` bounds the distance block to ``chunk x B`` float64.
    """
    db = _check_2d("db_desc", db_desc)
    _, depths = _ns_and_depth(ns, db.shape[0])
    idx, dist = topk_neighbours(query_desc, db, max(depths), chunk=chunk)
    return evaluate_rankings(idx, query_pos, db_pos, radius, ns, num_db=db.shape[0], top1_desc_dist=dist[:, 0])


def recall_at_n(query_desc, db_desc, query_pos, db_pos, radius: float, ns=(1, 5), *,
                chunk: int = 1024) -> dict:
    """Recall@N in percent for L2 retrieval of queries against a database.

    Args:
      query_desc: [Q, D] float, query global descriptors.
      db_desc: [B, D] float, database global descriptors.
      query_pos: [Q, 2|3] float, query positions in metres (same frame as db_pos).
      db_pos: [B, 2|3] float, database positions.
      radius: true-match radius in metres (inclusive); 3 m for most benchmarks, 5 m ALITA.
      ns: the N of R@N (R@1% is always added).
      chunk: queries per distance block (memory O(chunk x B)).

    Returns:
      {"R@1": .., "R@5": .., "R@1%": ..} in percent over the queries that have a true match;
      ``retrieval_result`` returns the same plus the number of queries evaluated.
    """
    return retrieval_result(query_desc, db_desc, query_pos, db_pos, radius, ns, chunk=chunk).recalls


def recall_from_rankings(rankings, query_pos, db_pos, radius: float, ns=(1, 5), *, num_db=None) -> dict:
    """Recall@N in percent from rankings [Q, K] (see ``evaluate_rankings``)."""
    return evaluate_rankings(rankings, query_pos, db_pos, radius, ns, num_db=num_db).recalls
