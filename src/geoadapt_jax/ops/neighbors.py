"""Exact k-nearest-neighbour and ball queries against one padded cloud, inside jit.

Brute force over all N points (a [Q, N] squared-distance block, optionally in query chunks to
bound memory): exact, fixed-shape and fast at the encoder's sizes. Padded points are never
returned as valid neighbours.

Speed on CPU: the distance block is built one coordinate plane at a time
(sum_c (q_c[:, None] - p_c[None, :])^2, three elementwise [Q, N] passes that XLA fuses and
vectorises, instead of a reduction over a trailing axis of length 3), and everything after
`lax.top_k` reads only its [Q, k] outputs, behind an optimization barrier so that XLA keeps its
TopK kernel (see `_knn_block`): validity comes from the selected values (padded points carry
the largest float) rather than from a gather of the mask. On the encoder's [256, 1024] query
under a batch vmap this is ~30x faster than the first implementation, `_knn_reference` (see
`python -m benchmarks.train throughput`). `set_reference_kernel(True)` makes `knn` and
`ball_query` use that first implementation (same contract) until it is switched off again:
the benchmark's baseline, reached through `testing.reference_neighbour_ops()`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["knn", "ball_query", "set_reference_kernel"]

# True: `knn` and `ball_query` run the first implementation (`_knn_block_reference`). Read
# when they are called, so inside a jit when that jit is traced.
_USE_REFERENCE = False


def _sq_dist(query, points):
    # Differences then squares (not |q|^2 + |p|^2 - 2 q.p): no cancellation for close points far
    # from the origin, so the ranking matches a float64 oracle. One [Q, N] plane per coordinate:
    # XLA CPU vectorises these fused elementwise passes, but not a reduce over a length-3 axis.
    d2 = jnp.square(query[:, 0, None] - points[None, :, 0])
    for c in (1, 2):
        d2 = d2 + jnp.square(query[:, c, None] - points[None, :, c])
    return d2


def _knn_block(query, points, mask, k):
    """[Q, 3], [N, 3], [N] -> idx [Q, k] int32, dist2 [Q, k], valid [Q, k] (see `knn`)."""
    d2 = _sq_dist(query, points)
    big = jnp.finfo(d2.dtype).max
    # Padded columns get the largest finite value, so every valid point (finite distance) ranks
    # ahead of them; top_k of the negation is the k smallest, ties broken by lower index.
    # The barrier keeps XLA from folding the column-0 slices below into top_k's own slice: with
    # two slices of different widths it can no longer match its fast TopK kernel and falls
    # back to a full sort of every row (~25x slower at [256, 1024]).
    neg, idx = lax.optimization_barrier(lax.top_k(-jnp.where(mask[None, :], d2, big), k))
    valid = neg > -big
    dist2 = -neg
    # Slots past the last valid neighbour repeat the nearest valid one (whose distance is true);
    # with no valid point at all they hold index 0 at distance 0. Slot 0 is valid iff any point
    # is, so this is a where against column 0: no gather.
    any_valid = valid[:, :1]
    first_idx = jnp.where(any_valid, idx[:, :1], 0)
    first_d2 = jnp.where(any_valid, dist2[:, :1], jnp.zeros((), d2.dtype))
    return jnp.where(valid, idx, first_idx).astype(jnp.int32), jnp.where(valid, dist2, first_d2), valid


def _knn_block_reference(query, points, mask, k):
    """The first implementation (mask gathered back through the indices); a baseline for the
    benchmark and an oracle for the tests only."""
    d2 = jnp.sum(jnp.square(query[:, None, :] - points[None, :, :]), axis=-1)
    big = jnp.finfo(d2.dtype).max
    neg, idx = lax.top_k(-jnp.where(mask[None, :], d2, big), k)
    idx = idx.astype(jnp.int32)
    valid = mask[idx]
    dist2 = -neg
    any_valid = jnp.any(mask)
    first_idx = jnp.where(any_valid, idx[:, :1], 0)
    first_d2 = jnp.where(any_valid, dist2[:, :1], jnp.zeros((), d2.dtype))
    idx = jnp.where(valid, idx, first_idx)
    dist2 = jnp.where(valid, dist2, first_d2)
    return idx, dist2, valid


def _chunked(block, query, points, mask, k, query_chunk):
    q = query.shape[0]
    if query_chunk is None or q <= query_chunk:
        return block(query, points, mask, k)
    nb = -(-q // query_chunk)
    pad = nb * query_chunk - q
    qp = jnp.concatenate([query, jnp.zeros((pad, 3), query.dtype)]).reshape(nb, query_chunk, 3)
    idx, d2, valid = lax.map(lambda blk: block(blk, points, mask, k), qp)
    return idx.reshape(-1, k)[:q], d2.reshape(-1, k)[:q], valid.reshape(-1, k)[:q]


@functools.partial(jax.jit, static_argnames=("k", "query_chunk"))
def _knn(query, points, mask, k, query_chunk):
    return _chunked(_knn_block, query, points, mask, k, query_chunk)


@functools.partial(jax.jit, static_argnames=("k", "query_chunk"))
def _knn_reference_jit(query, points, mask, k, query_chunk):
    return _chunked(_knn_block_reference, query, points, mask, k, query_chunk)


def _knn_kernel(reference: bool):
    return _knn_reference_jit if reference else _knn


def set_reference_kernel(reference: bool) -> bool:
    """Makes `knn` and `ball_query` run the first kNN implementation (True) or the fast one
    (False, the default); returns the previous setting.

    The two give the same neighbours (tests/ops); the first is ~30x slower under vmap on CPU and
    is the benchmarks' baseline. Read when `knn` / `ball_query` are called, so a jitted caller
    keeps the kernel it was traced with: trace (call a fresh jit) after switching. For a scoped
    switch use `testing.reference_neighbour_ops()`.
    """
    global _USE_REFERENCE
    old = _USE_REFERENCE
    _USE_REFERENCE = bool(reference)
    return old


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


def _prepare(name, query, points, mask, k):
    query, points = _as_float(query), _as_float(points)
    mask = jnp.asarray(mask, bool)
    _check(name, query, points, mask, k)
    dtype = jnp.promote_types(query.dtype, points.dtype)
    return query.astype(dtype), points.astype(dtype), mask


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
      idx: [Q, k] int32 into ``points``; valid neighbours sorted by ascending distance (ties:
        lower index first).
      dist2: [Q, k] squared distances, m^2, equal to |query - points[idx]|^2.
      valid: [Q, k] bool. With fewer than k valid points the trailing slots are False and
        repeat the nearest valid index (index 0, distance 0 if no point is valid).
    """
    query, points, mask = _prepare("knn", query, points, mask, k)
    return _knn_kernel(_USE_REFERENCE)(query, points, mask, int(k), query_chunk)


def _knn_reference(query, points, mask, k: int, *, query_chunk: int | None = None):
    """`knn` as first written (same contract, ~30x slower under vmap on CPU): the benchmark's
    baseline and a second oracle in the tests; not for use in the model."""
    query, points, mask = _prepare("knn", query, points, mask, k)
    return _knn_reference_jit(query, points, mask, int(k), query_chunk)


def _ball_from_knn(idx, d2, valid, radius):
    within = valid & (d2 <= jnp.square(jnp.asarray(radius, d2.dtype)))
    # Neighbours are sorted, so the in-radius ones are a prefix; the rest repeat the first.
    return jnp.where(within, idx, idx[:, :1]), within


@functools.partial(jax.jit, static_argnames=("k", "query_chunk", "reference"))
def _ball_query(query, points, mask, radius, k, query_chunk, reference=False):
    # `reference` is static so that each kernel has its own compiled ball query.
    return _ball_from_knn(*_knn_kernel(reference)(query, points, mask, k, query_chunk), radius)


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
    query, points, mask = _prepare("ball_query", query, points, mask, k)
    return _ball_query(query, points, mask, radius, int(k), query_chunk, reference=_USE_REFERENCE)
