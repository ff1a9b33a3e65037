"""Exact k-nearest-neighbour and ball queries against one padded cloud, inside jit.

Brute force over all N points (a [Q, N] squared-distance block, optionally in query chunks to
bound memory): exact, fixed-shape and fast at the encoder's sizes. Padded points are never
returned as valid neighbours.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["knn", "ball_query"]


def _knn_block(query, points, mask, k):
    # Differences then squares (not |q|^2 + |p|^2 - 2 q.p): no cancellation for close points far
    # from the origin; XLA fuses the difference into the reduction.
    d2 = jnp.sum(jnp.square(query[:, None, :] - points[None, :, :]), axis=-1)
    big = jnp.finfo(d2.dtype).max
    neg, idx = lax.top_k(-jnp.where(mask[None, :], d2, big), k)
    idx = idx.astype(jnp.int32)
    valid = mask[idx]
    dist2 = -neg
    # Slots past the last valid neighbour repeat the nearest valid one (whose distance is true);
    # with no valid point at all they hold index 0 at distance 0.
    any_valid = jnp.any(mask)
    first_idx = jnp.where(any_valid, idx[:, :1], 0)
    first_d2 = jnp.where(any_valid, dist2[:, :1], jnp.zeros((), d2.dtype))
    idx = jnp.where(valid, idx, first_idx)
    dist2 = jnp.where(valid, dist2, first_d2)
    return idx, dist2, valid


@functools.partial(jax.jit, static_argnames=("k", "query_chunk"))
def _knn(query, points, mask, k, query_chunk):
    q = query.shape[0]
    if query_chunk is None or q <= query_chunk:
        return _knn_block(query, points, mask, k)
    nb = -(-q // query_chunk)
    pad = nb * query_chunk - q
    qp = jnp.concatenate([query, jnp.zeros((pad, 3), query.dtype)]).reshape(nb, query_chunk, 3)
    idx, d2, valid = lax.map(lambda blk: _knn_block(blk, points, mask, k), qp)
    return idx.reshape(-1, k)[:q], d2.reshape(-1, k)[:q], valid.reshape(-1, k)[:q]


def _check(name, query, points, mask, k):
    if query.ndim != 2 or query.shape[-1] != 3:
        raise ValueError(f"{name}: query must be [Q, 3], got shape {query.shape}")
    if points.ndim != 2 or points.shape[-1] != 3 or mask.shape != points.shape[:1]:
        raise ValueError(f"{name}: expected points [N, 3] and mask [N], got {points.shape} and {mask.shape}")
    if not 1 <= int(k) <= points.shape[0]:
        raise ValueError(f"{name}: k must be in [1, N={points.shape[0]}], got {k}")


def _as_float(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def knn(query, points, mask, k: int, *, query_chunk: int | None = None):
    """The k nearest valid points of each query point.

    Args:
      query: [Q, 3] float, metres.
      points: [N, 3] float, metres (same frame).
      mask: [N] bool, True = real point.
      k: static, 1 <= k <= N.
      query_chunk: static; if set, queries are processed in blocks of this many rows so that
        the distance block is [query_chunk, N] instead of [Q, N].

    Returns:
      idx: [Q, k] int32 into ``points``; valid neighbours sorted by ascending distance.
      dist2: [Q, k] squared distances, m^2, equal to |query - points[idx]|^2.
      valid: [Q, k] bool. With fewer than k valid points the trailing slots are False and
        repeat the nearest valid index (index 0, distance 0 if no point is valid).
    """
    query, points = _as_float(query), _as_float(points)
    mask = jnp.asarray(mask, bool)
    _check("knn", query, points, mask, k)
    dtype = jnp.promote_types(query.dtype, points.dtype)
    return _knn(query.astype(dtype), points.astype(dtype), mask, int(k), query_chunk)


@functools.partial(jax.jit, static_argnames=("k", "query_chunk"))
def _ball_query(query, points, mask, radius, k, query_chunk):
    idx, d2, valid = _knn(query, points, mask, k, query_chunk)
    within = valid & (d2 <= jnp.square(jnp.asarray(radius, d2.dtype)))
    # Neighbours are sorted, so the in-radius ones are a prefix; the rest repeat the first.
    return jnp.where(within, idx, idx[:, :1]), within


def ball_query(query, points, mask, radius, k: int, *, query_chunk: int | None = None):
    """Up to k valid points within ``radius`` of each query point, nearest first.

    Args:
      query: [Q, 3] float, metres.
      points: [N, 3] float, metres.
      mask: [N] bool, True = real point.
      radius: scalar, metres (inclusive; may be traced).
      k: static, 1 <= k <= N.
      query_chunk: static, as in ``knn``.

    Returns:
      idx: [Q, k] int32; the in-radius neighbours first (ascending distance), empty slots repeat
        the first found index. A query with no neighbour in radius has every slot equal to its
        nearest valid point (0 if none is valid).
      valid: [Q, k] bool.
    """
    query, points = _as_float(query), _as_float(points)
    mask = jnp.asarray(mask, bool)
    _check("ball_query", query, points, mask, k)
    dtype = jnp.promote_types(query.dtype, points.dtype)
    return _ball_query(query.astype(dtype), points.astype(dtype), mask, radius, int(k), query_chunk)
