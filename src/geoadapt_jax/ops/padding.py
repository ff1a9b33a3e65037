"""Fixed-capacity subsampling and padding of clouds: on device (``sample_or_pad``) and on the
host (``pad_points``, used by the data pipeline before anything enters jit).

The contract is the project's cloud convention: rows beyond the valid ones are zero and masked
False, and a cloud that does not fit is randomly subsampled rather than growing the buffer.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["sample_or_pad", "pad_points"]


def _compact(values, mask, num_points):
    """Valid rows moved to the front in input order (first num_points of them), zero after."""
    pos = jnp.cumsum(mask.astype(jnp.int32)) - 1
    target = jnp.where(mask & (pos < num_points), pos, num_points)
    out = jnp.zeros((num_points,) + values.shape[1:], values.dtype).at[target].set(values, mode="drop")
    out_mask = jnp.arange(num_points) < jnp.minimum(jnp.sum(mask), num_points)
    return out, out_mask


def _random_subset(key, values, mask, num_points):
    # A random priority per row, padded rows pushed behind every real one: the num_points
    # smallest priorities are a uniform random subset (without replacement) of the valid rows.
    prio = jnp.where(mask, jax.random.uniform(key, mask.shape), 2.0)
    chosen = jnp.argsort(prio)[:num_points]
    keep = jnp.zeros(mask.shape, bool).at[chosen].set(True, unique_indices=True) & mask
    # Compacting the kept rows keeps their input order, so order-sensitive consumers (voxel
    # order, the FPS start point) see a subsequence of the input.
    return _compact(values, keep, num_points)


@functools.partial(jax.jit, static_argnames=("num_points",))
def _sample_or_pad(key, values, mask, num_points):
    m = values.shape[0]
    if num_points >= m:
        # Nothing to drop: every valid row fits. (No key is needed, but it is still "consumed".)
        return _compact(values, mask, num_points)
    # The sort is only paid for clouds that overflow (under vmap both branches run).
    return jax.lax.cond(
        jnp.sum(mask) <= num_points,
        lambda: _compact(values, mask, num_points),
        lambda: _random_subset(key, values, mask, num_points),
    )


def sample_or_pad(key: jax.Array, xyz: jax.Array, mask: jax.Array, num_points: int) -> tuple[jax.Array, jax.Array]:
    """A fixed-size cloud: a uniform random subset of the valid rows, or all of them plus padding.

    Args:
      key: PRNG key, consumed (the same key gives the same subset).
      xyz: [M, ...] any dtype; usually [M, 3] float32 metres, or [M, C] features.
      mask: [M] bool, True = real row.
      num_points: static output size (may be larger or smaller than M).

    Returns:
      out: [num_points, ...]: if more than ``num_points`` rows are valid, ``num_points`` of them
        drawn uniformly without replacement; otherwise every valid row. Selected rows keep their
        input order and come first; padded rows are zero.
      out_mask: [num_points] bool.
    """
    xyz = jnp.asarray(xyz)
    mask = jnp.asarray(mask, bool)
    if xyz.ndim < 1 or mask.shape != xyz.shape[:1]:
        raise ValueError(f"sample_or_pad: mask must be [M] with M = xyz.shape[0]; got xyz {xyz.shape}, mask {mask.shape}")
    if int(num_points) < 1:
        raise ValueError(f"sample_or_pad: num_points must be >= 1, got {num_points}")
    return _sample_or_pad(key, xyz, mask, int(num_points))


def pad_points(
    points: np.ndarray, capacity: int, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """Host-side: pads ``points`` to ``capacity`` rows, randomly subsampling if there are more.

    Args:
      points: [n, C] array (e.g. [n, 4] float32 x, y, z, intensity).
      capacity: number of output rows, >= 1.
      rng: generator used to pick the subset when n > capacity; None = a fixed seed 0 so that
        the result is reproducible.

    Returns:
      padded: [capacity, C] same dtype, valid rows first (in input order), zeros after.
      mask: [capacity] bool.
      dropped: int, number of input rows left out (max(n - capacity, 0)).
    """
    points = np.asarray(points)
    if points.ndim != 2:
        raise ValueError(f"pad_points: points must be [n, C], got shape {points.shape}")
    capacity = int(capacity)
    if capacity < 1:
        raise ValueError(f"pad_points: capacity must be >= 1, got {capacity}")
    n = points.shape[0]
    dropped = max(n - capacity, 0)
    if dropped:
        rng = np.random.default_rng(0) if rng is None else rng
        keep = np.sort(rng.choice(n, size=capacity, replace=False))
        points = points[keep]
    padded = np.zeros((capacity, points.shape[1]), points.dtype)
    padded[: points.shape[0]] = points
    mask = np.zeros((capacity,), bool)
    mask[: points.shape[0]] = True
    return padded, mask, dropped
