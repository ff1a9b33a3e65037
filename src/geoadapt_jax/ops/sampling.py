"""Farthest point sampling of one padded cloud, inside jit (keypoints / set-abstraction centres).

Deterministic: it starts from the first valid row and never picks a padded row, so the same
cloud always gives the same centres and padding cannot leak into the encoder.

Cost: O(S * N) per cloud, as S - 1 steps of a `lax.scan` whose body only does fused
elementwise passes and plain reductions over [N]: the distance update works on the three
coordinate planes, the argmax is a max followed by a min over the indices that reach it
(XLA CPU's variadic argmax reduce is several times slower), the picked point is marked with a
`where` against an iota rather than a scatter, and the chosen indices are the scan's stacked
outputs rather than a carried [S] buffer updated in place. `set_reference_kernel(True)` makes
`farthest_point_sampling` run the first implementation (same results, ~7x slower under vmap):
the benchmark's baseline, reached through `testing.reference_neighbour_ops()`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["farthest_point_sampling", "set_reference_kernel"]

# Sentinels in the running min-distance array; real distances are >= 0.
_PICKED = -1.0
_PADDED = -2.0

# True: `farthest_point_sampling` runs the first implementation (`_fps_reference`). Read when it
# is called, so inside a jit when that jit is traced.
_USE_REFERENCE = False


@functools.partial(jax.jit, static_argnames=("num_samples",))
def _fps(xyz, mask, num_samples):
    dtype = xyz.dtype
    n = xyz.shape[0]
    iota = jnp.arange(n, dtype=jnp.int32)
    first = jnp.argmax(mask).astype(jnp.int32)
    any_valid = jnp.any(mask)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    dmin = jnp.where(mask, jnp.finfo(dtype).max, jnp.asarray(_PADDED, dtype))
    dmin = jnp.where((iota == first) & any_valid, jnp.asarray(_PICKED, dtype), dmin)

    def body(carry, _):
        dmin, last = carry
        d = jnp.square(x - last[0]) + jnp.square(y - last[1]) + jnp.square(z - last[2])
        # Sentinels (picked / padded) stay below every real distance, so the maximum is only a
        # sentinel once every valid point has been picked; then it repeats a picked (valid) index.
        dmin = jnp.where(dmin >= 0, jnp.minimum(dmin, d), dmin)
        best = jnp.max(dmin)
        nxt = jnp.min(jnp.where(dmin == best, iota, n))  # first index reaching the max, as argmax
        ok = best >= 0
        dmin = jnp.where((iota == nxt) & ok, jnp.asarray(_PICKED, dtype), dmin)
        return (dmin, xyz[nxt]), (nxt, ok)

    _, (idx, valid) = lax.scan(body, (dmin, xyz[first]), None, length=num_samples - 1)
    return jnp.concatenate([first[None], idx]), jnp.concatenate([any_valid[None], valid])


@functools.partial(jax.jit, static_argnames=("num_samples",))
def _fps_reference(xyz, mask, num_samples):
    """The first implementation (fori_loop, argmax, scatters); same results, ~7x slower under a
    batch vmap on CPU. The benchmark's baseline and a second oracle in the tests only."""
    dtype = xyz.dtype
    first = jnp.argmax(mask).astype(jnp.int32)
    any_valid = jnp.any(mask)
    dmin = jnp.where(mask, jnp.finfo(dtype).max, jnp.asarray(_PADDED, dtype))
    dmin = dmin.at[first].set(jnp.where(any_valid, _PICKED, _PADDED))
    idx = jnp.zeros((num_samples,), jnp.int32).at[0].set(first)
    valid = jnp.zeros((num_samples,), bool).at[0].set(any_valid)

    def body(s, carry):
        idx, valid, dmin, last = carry
        d = jnp.sum(jnp.square(xyz - xyz[last]), axis=-1)
        dmin = jnp.where(dmin >= 0, jnp.minimum(dmin, d), dmin)
        nxt = jnp.argmax(dmin).astype(jnp.int32)
        ok = dmin[nxt] >= 0
        dmin = dmin.at[nxt].set(jnp.where(ok, jnp.asarray(_PICKED, dtype), dmin[nxt]))
        return idx.at[s].set(nxt), valid.at[s].set(ok), dmin, nxt

    idx, valid, _, _ = lax.fori_loop(1, num_samples, body, (idx, valid, dmin, first))
    return idx, valid


def set_reference_kernel(reference: bool) -> bool:
    """Makes `farthest_point_sampling` run the first implementation (True) or the fast one
    (False, the default); returns the previous setting.

    Both pick the same points (tests/ops). Read when `farthest_point_sampling` is called, so a
    jitted caller keeps the kernel it was traced with: trace (call a fresh jit) after switching.
    For a scoped switch use `testing.reference_neighbour_ops()`.
    """
    global _USE_REFERENCE
    old = _USE_REFERENCE
    _USE_REFERENCE = bool(reference)
    return old


def _prepare(xyz, mask, num_samples):
    xyz = jnp.asarray(xyz)
    mask = jnp.asarray(mask, bool)
    if xyz.ndim != 2 or xyz.shape[-1] != 3 or mask.shape != xyz.shape[:1]:
        raise ValueError(f"farthest_point_sampling: expected xyz [N, 3] and mask [N], got {xyz.shape} and {mask.shape}")
    if int(num_samples) < 1:
        raise ValueError(f"farthest_point_sampling: num_samples must be >= 1, got {num_samples}")
    if not jnp.issubdtype(xyz.dtype, jnp.floating):
        xyz = xyz.astype(jnp.float32)
    return xyz, mask, int(num_samples)


def farthest_point_sampling(xyz: jax.Array, mask: jax.Array, num_samples: int) -> tuple[jax.Array, jax.Array]:
    """Greedy farthest point sampling over the valid points.

    Args:
      xyz: [N, 3] float, metres.
      mask: [N] bool, True = real point; padded rows are never selected.
      num_samples: static S >= 1.

    Returns:
      idx: [S] int32 row indices into ``xyz``; idx[0] is the first valid row, each next one the
        valid point farthest (squared Euclidean) from those already chosen (ties: lowest row).
      valid: [S] bool. If fewer than S points are valid, the extra slots repeat an already chosen
        valid index with valid False (all False, idx 0, if no point is valid).
    """
    return (_fps_reference if _USE_REFERENCE else _fps)(*_prepare(xyz, mask, num_samples))


def _farthest_point_sampling_reference(xyz, mask, num_samples: int):
    """`farthest_point_sampling` as first written (same contract): benchmark baseline / test oracle."""
    return _fps_reference(*_prepare(xyz, mask, num_samples))
