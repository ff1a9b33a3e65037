"""Voxel-grid downsampling and range cropping of one padded cloud, inside jit.

A cloud is ``xyz: [N, 3]`` plus ``mask: [N] bool``; both functions keep N fixed and express the
result as a new mask (and, for the voxel grid, new packed rows), so one compilation serves every
scan of a configured capacity. Nothing here touches the host or reads files.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["voxel_downsample", "voxel_downsample_unchecked", "range_crop", "VOXEL_KEY_LIMIT", "VOXEL_REDUCTIONS"]

# Voxel indices are computed as float32 ``floor(x / voxel_size)`` and stored as int32. float32
# represents every integer below 2**24 exactly, so cell indices are exact for
# |x / voxel_size| < 2**24 (0.1 m voxels: +-1,677 km; 0.5 m: +-8,388 km). Beyond that the index
# is clamped to the edge cell, so far-away points merge into one boundary voxel instead of
# wrapping around int32 and landing in an arbitrary voxel.
VOXEL_KEY_LIMIT = 2**24
# In-jit reductions of the voxel runs: "segment" (segment_sum over the sorted runs, the one
# `voxel_downsample` uses) and "scan" (a segmented associative scan, no scatter-add).
VOXEL_REDUCTIONS = ("segment", "scan")


def _segment_scan_add(starts: jax.Array, values: jax.Array) -> jax.Array:
    """Inclusive prefix sums of ``values: [N, C]`` that restart wherever ``starts: [N] bool``."""

    def combine(a, b):
        flag_a, val_a = a
        flag_b, val_b = b
        # A segment start on the right discards everything accumulated on the left.
        return flag_a | flag_b, jnp.where(flag_b[..., None], val_b, val_a + val_b)

    _, sums = lax.associative_scan(combine, (starts, values))
    return sums


@functools.partial(jax.jit, static_argnames=("reduce",))
def _voxel_downsample(xyz, mask, voxel_size, reduce="segment"):
    n = xyz.shape[0]
    dtype = xyz.dtype
    valid = mask & jnp.all(jnp.isfinite(xyz), axis=-1)
    # Padded / non-finite rows are zeroed before the float->int conversion (NaN -> int is undefined).
    safe = jnp.where(valid[:, None], xyz, jnp.zeros((), dtype))
    lim = jnp.asarray(VOXEL_KEY_LIMIT, dtype)
    cell_f = jnp.floor(jnp.clip(safe / voxel_size, -lim, lim - 1))
    cell = cell_f.astype(jnp.int32)
    # Offsets inside the voxel are small, so float32 sums of them stay exact to ~1e-7 m even for
    # points far from the origin; the centroid is corner + mean offset.
    offset = safe - cell_f * voxel_size
    invalid = (~valid).astype(jnp.int32)
    # One lexicographic sort (invalid last, then x, y, z cell) groups each voxel into a contiguous
    # run; the offsets ride along as extra operands so no gather is needed afterwards.
    inv_s, cx, cy, cz, ox, oy, oz = lax.sort(
        (invalid, cell[:, 0], cell[:, 1], cell[:, 2], offset[:, 0], offset[:, 1], offset[:, 2]),
        num_keys=4,
        is_stable=False,
    )
    valid_s = inv_s == 0
    keys = jnp.stack([inv_s, cx, cy, cz], axis=-1)
    changed = jnp.any(keys[1:] != keys[:-1], axis=-1)
    starts = jnp.concatenate([jnp.ones((1,), bool), changed])
    ends = jnp.concatenate([changed, jnp.ones((1,), bool)]) & valid_s
    seg_id = jnp.cumsum((starts & valid_s).astype(jnp.int32)) - 1
    num_voxels = jnp.sum(starts & valid_s)
    cells_s = jnp.stack([cx, cy, cz], axis=-1)
    vals = jnp.stack([ox, oy, oz, jnp.ones_like(ox)], axis=-1)
    if reduce == "scan":
        sums = _segment_scan_add(starts, vals)
        centroid = cells_s.astype(dtype) * voxel_size + sums[:, :3] / sums[:, 3:]
        # Only the last row of each voxel run holds the full sum; write it to slot seg_id.
        target = jnp.where(ends, seg_id, n)
        out = jnp.zeros((n, 3), dtype).at[target].set(
            centroid, mode="drop", indices_are_sorted=True, unique_indices=True
        )
    elif reduce == "segment":
        seg = jnp.where(valid_s, seg_id, n)
        sums = jax.ops.segment_sum(vals, seg, num_segments=n, indices_are_sorted=True)
        corner = jnp.zeros((n, 3), jnp.int32).at[jnp.where(ends, seg_id, n)].set(
            cells_s, mode="drop", unique_indices=True, indices_are_sorted=True
        )
        count = jnp.maximum(sums[:, 3:], 1)
        out = corner.astype(dtype) * voxel_size + sums[:, :3] / count
    else:  # pragma: no cover - checked by voxel_downsample_unchecked
        raise ValueError(f"reduce must be 'scan' or 'segment', got {reduce!r}")
    out_mask = jnp.arange(n) < num_voxels
    out = jnp.where(out_mask[:, None], out, jnp.zeros((), dtype))
    return out, out_mask


def voxel_downsample(xyz: jax.Array, mask: jax.Array, voxel_size) -> tuple[jax.Array, jax.Array]:
    """Replaces the valid points of each occupied voxel by their centroid.

    Args:
      xyz: [N, 3] float, metres. Rows where ``mask`` is False (and non-finite rows) are ignored.
      mask: [N] bool, True = real point.
      voxel_size: scalar > 0, metres (may be traced: changing it does not recompile).

    Returns:
      xyz_out: [N, 3] same dtype; the centroids packed at the front in ascending lexicographic
        order of the integer voxel index (floor(x/s), floor(y/s), floor(z/s)); rows after the
        last voxel are zero.
      mask_out: [N] bool, True for the first (number of occupied voxels) rows.

    Supported extent: |coordinate| / voxel_size < 2**24 (``VOXEL_KEY_LIMIT``); coordinates
    beyond it are clamped into the edge voxel. Implementation: one multi-key sort, then a
    segment_sum over the already sorted voxel runs. The alternative reduction without any
    scatter (a segmented associative scan, ``reduce="scan"``) measured no faster on CPU and
    compiles ~4x slower (`python -m benchmarks.data voxel-pad`); `voxel_downsample_unchecked`
    runs either.
    """
    xyz = jnp.asarray(xyz)
    mask = jnp.asarray(mask)
    if xyz.ndim != 2 or xyz.shape[-1] != 3:
        raise ValueError(f"voxel_downsample: xyz must be [N, 3], got shape {xyz.shape}")
    if mask.shape != xyz.shape[:1]:
        raise ValueError(f"voxel_downsample: mask must be [{xyz.shape[0]}], got shape {mask.shape}")
    if not jnp.issubdtype(xyz.dtype, jnp.floating):
        xyz = xyz.astype(jnp.float32)
    if not isinstance(voxel_size, jax.core.Tracer) and float(voxel_size) <= 0:
        raise ValueError(f"voxel_downsample: voxel_size must be > 0 metres, got {voxel_size}")
    return _voxel_downsample(xyz, mask.astype(bool), voxel_size)


def voxel_downsample_unchecked(xyz: jax.Array, mask: jax.Array, voxel_size, reduce: str = "segment"):
    """`voxel_downsample`'s jitted body without its argument checks, with the in-jit reduction
    to use (one of VOXEL_REDUCTIONS; "segment" is `voxel_downsample`'s, "scan" gives the same
    voxels without a scatter-add).

    xyz: [N, 3] float, metres; mask: [N] bool; voxel_size: scalar > 0, metres (may be traced).
    Returns (xyz_out [N, 3], mask_out [N]) as `voxel_downsample`. For the benchmark of the two
    reductions and its tests (`testing.voxel_downsample`); callers use `voxel_downsample`.
    """
    if reduce not in VOXEL_REDUCTIONS:
        raise ValueError(f"voxel_downsample_unchecked: reduce must be one of {VOXEL_REDUCTIONS}, got {reduce!r}")
    return _voxel_downsample(xyz, mask, voxel_size, reduce=reduce)


def range_crop(xyz: jax.Array, mask: jax.Array, min_range, max_range) -> jax.Array:
    """Keeps points whose 3-D distance from the sensor origin lies in [min_range, max_range].

    3-D (not horizontal) range, because the near-field returns to drop (vehicle body, the
    operator) and the far-field sparsity both depend on the full distance from the sensor.

    Args:
      xyz: [..., N, 3] float, metres, sensor frame.
      mask: [..., N] bool, True = real point.
      min_range, max_range: scalars, metres (inclusive bounds; may be traced).

    Returns:
      [..., N] bool: ``mask`` and finite and within range.
    """
    xyz = jnp.asarray(xyz)
    r2 = jnp.sum(jnp.square(xyz), axis=-1)
    # Compare squared ranges: no sqrt, and the bounds squared are exact enough for metres.
    lo = jnp.square(jnp.asarray(min_range, xyz.dtype))
    hi = jnp.square(jnp.asarray(max_range, xyz.dtype))
    finite = jnp.all(jnp.isfinite(xyz), axis=-1)
    return jnp.asarray(mask, bool) & finite & (r2 >= lo) & (r2 <= hi)
