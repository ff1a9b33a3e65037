"""Candidates of every target cloud: its K nearest clouds by L2 distance between global descriptors.

Runs jitted on the device in fixed-size chunks of anchors (``host.map_chunks``, the last chunk
padded), so memory is O(chunk x S) and there is one compilation per (chunk, S, D, K). With a
``mesh`` each chunk's queries are split over its devices and the database is replicated.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax import distributed, host

__all__ = ["retrieve_topk"]


@functools.partial(jax.jit, static_argnames=("k", "exclude_self"))
def _topk_chunk(queries, db, db_sq, offset, *, k: int, exclude_self: bool):
    """queries [C, D] rows offset..offset+C-1 of db [S, D]; db_sq [S] squared norms."""
    q = queries.astype(jnp.float32)
    d2 = jnp.sum(q * q, axis=1)[:, None] + db_sq[None, :] - 2.0 * (q @ db.T)
    d2 = jnp.maximum(d2, 0.0)
    if exclude_self:
        rows = offset + jnp.arange(q.shape[0])
        cols = jnp.arange(db.shape[0])
        # finfo.max, not inf, keeps NaN/Inf debugging quiet and sorts self last.
        d2 = jnp.where(rows[:, None] == cols[None, :], jnp.finfo(d2.dtype).max, d2)
    # lax.top_k returns the lower index first among equal values: deterministic ties.
    _, idx = jax.lax.top_k(-d2, k)
    # The expanded form loses precision for near-identical descriptors (cancellation), so the
    # K returned distances are recomputed from differences: O(chunk x K x D), cheap.
    diff = q[:, None, :] - db[idx]
    return idx.astype(jnp.int32), jnp.sqrt(jnp.sum(diff * diff, axis=-1))


def retrieve_topk(desc, k: int = 50, chunk: int = 1024, exclude_self: bool = True, *, mesh=None):
    """The K nearest clouds of every cloud by L2 distance between global descriptors.

    Args:
      desc: [S, D] float, global descriptors of the S target clouds.
      k: candidates per cloud (K); needs K <= S - 1 with exclude_self, else K <= S.
      chunk: anchors per jitted block; memory O(chunk x S). The last block is padded to
        ``chunk`` rows so every block reuses one compilation.
      exclude_self: leave each cloud out of its own list.
      mesh: optional device mesh; each chunk's queries are split over its devices (chunk
        rounded up to a multiple of the device count), the database is replicated.

    Returns:
      idx: [S, K] int32 candidate indices, nearest first (ties: lower index first).
      dist: [S, K] float32 L2 distances.
    """
    desc = np.asarray(desc, np.float32)
    if desc.ndim != 2:
        raise ValueError(f"retrieve_topk: expected desc [S, D], got shape {desc.shape}")
    s = desc.shape[0]
    limit = s - 1 if exclude_self else s
    if not 1 <= k <= limit:
        raise ValueError(f"retrieve_topk: k={k} must lie in [1, {limit}] for {s} clouds"
                         f" (exclude_self={exclude_self})")
    chunk = int(min(chunk, s))
    if mesh is not None:
        chunk = -(-chunk // mesh.devices.size) * mesh.devices.size
        db = distributed.replicate(jnp.asarray(desc), mesh)
        place = lambda x: distributed.shard_batch(x, mesh)  # noqa: E731
    else:
        db = jnp.asarray(desc)
        place = jnp.asarray
    db_sq = jnp.sum(db * db, axis=1)

    def block(start, queries):
        return _topk_chunk(place(queries), db, db_sq, jnp.int32(start), k=k, exclude_self=exclude_self)

    idx, dist = host.map_chunks(block, (desc,), chunk, pad="zeros")
    return idx, dist
