"""Training-time augmentation of padded clouds (MinkLoc3D's recipe, in metres).

Every function takes ``(key, xyz [N, 3] float32 metres, mask [N] bool, ...)`` and returns a new
``(xyz, mask)`` of the same shapes: pure, jitted (hyperparameters static), written for one cloud
and vmapped by the caller. Removal ops only clear mask bits (shapes never change); geometric ops move every row,
and padded rows may hold anything afterwards (no valid output ever depends on them).

Scale. MinkLoc3D works on clouds normalised into roughly [-1, 1]; its constants (jitter sigma
0.001 clipped at 0.002, translation 0.01) are in those units. ``AugmentConfig.unit_m`` says how
many metres one such unit is, and the metric constants are derived from it (default 25 m, about
the half-width of the 20 m-trajectory submaps MinkLoc3D was tuned on): jitter sigma 2.5 cm,
clip 5 cm, translation sigma 25 cm. Block removal is relative to the cloud's own xy extent, so
it needs no scale.

Keys: ``augment`` splits its key into one per op; each op consumes the key it is given.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp

__all__ = [
    "AugmentConfig",
    "augment",
    "augment_batch",
    "flip",
    "jitter",
    "remove_block",
    "remove_points",
    "rotate_z",
    "translate",
]


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Augmentation hyperparameters (hashable: passed to jit as a static argument).

    unit_m: metres per MinkLoc3D normalised unit (scales jitter and translation).
    jitter_sigma, jitter_clip: per-point Gaussian noise, normalised units (0.001, 0.002).
    remove_max: remove a uniform random fraction in [0, remove_max) of the valid points (0.1).
    translation: std of a random global shift, normalised units (0.01).
    block_p: probability of erasing one random xy rectangle (0.4).
    block_scale: its area as a fraction of the cloud's xy bounding box (0.02, 0.33).
    block_ratio: its aspect-ratio range (0.3, 3.3).
    rotation_max: yaw drawn uniformly in [-rotation_max, rotation_max] radians; default pi
      (loops are revisited in either direction, so full yaw invariance is wanted).
    flip_x, flip_y: probabilities of mirroring x -> -x and y -> -y (MinkLoc3D: 0.25 each).
    """

    unit_m: float = 25.0
    jitter_sigma: float = 0.001
    jitter_clip: float = 0.002
    remove_max: float = 0.1
    translation: float = 0.01
    block_p: float = 0.4
    block_scale: tuple[float, float] = (0.02, 0.33)
    block_ratio: tuple[float, float] = (0.3, 3.3)
    rotation_max: float = math.pi
    flip_x: float = 0.25
    flip_y: float = 0.25

    @classmethod
    def from_config(cls, cd) -> "AugmentConfig":
        d = dict(cd)
        for k in ("block_scale", "block_ratio"):
            if k in d:
                d[k] = tuple(float(v) for v in d[k])
        return cls(**d)


@functools.partial(jax.jit, static_argnames=("sigma", "clip"))
def jitter(key, xyz, mask, sigma: float, clip: float):
    """Adds N(0, sigma^2) noise clipped to [-clip, clip] (metres) to every coordinate."""
    noise = jnp.clip(sigma * jax.random.normal(key, xyz.shape, xyz.dtype), -clip, clip)
    return xyz + noise, mask


@functools.partial(jax.jit, static_argnames=("max_fraction",))
def remove_points(key, xyz, mask, max_fraction: float):
    """Drops floor(r * n_valid) uniformly chosen valid points, r ~ U(0, max_fraction)."""
    k_r, k_p = jax.random.split(key)
    n_valid = jnp.sum(mask)
    r = jax.random.uniform(k_r, (), minval=0.0, maxval=max_fraction)
    k = jnp.floor(r * n_valid).astype(jnp.int32)
    # Rank the valid points by a random priority (padded rows last) and drop the k first.
    prio = jnp.where(mask, jax.random.uniform(k_p, mask.shape), 2.0)
    rank = jnp.argsort(jnp.argsort(prio))
    return xyz, mask & (rank >= k)


@functools.partial(jax.jit, static_argnames=("sigma",))
def translate(key, xyz, mask, sigma: float):
    """Shifts the whole cloud by t ~ N(0, sigma^2 I) metres."""
    t = sigma * jax.random.normal(key, (3,), xyz.dtype)
    return xyz + t, mask


@functools.partial(jax.jit, static_argnames=("max_angle",))
def rotate_z(key, xyz, mask, max_angle: float):
    """Rotates about the sensor's z axis by a yaw ~ U(-max_angle, max_angle)."""
    a = jax.random.uniform(key, (), xyz.dtype, minval=-max_angle, maxval=max_angle)
    c, s = jnp.cos(a), jnp.sin(a)
    rot = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], xyz.dtype)
    return xyz @ rot.T, mask


@functools.partial(jax.jit, static_argnames=("p_x", "p_y"))
def flip(key, xyz, mask, p_x: float, p_y: float):
    """Mirrors x (probability p_x) and y (probability p_y) independently."""
    u = jax.random.uniform(key, (2,))
    sx = jnp.where(u[0] < p_x, -1.0, 1.0)
    sy = jnp.where(u[1] < p_y, -1.0, 1.0)
    return xyz * jnp.stack([sx, sy, 1.0]).astype(xyz.dtype), mask


@functools.partial(jax.jit, static_argnames=("p", "scale", "ratio"))
def remove_block(key, xyz, mask, p: float, scale=(0.02, 0.33), ratio=(0.3, 3.3)):
    """With probability p, clears the mask of the valid points inside one random xy rectangle.

    The rectangle's area is U(scale) times the xy bounding box of the valid points, its aspect
    ratio log-uniform in ``ratio``; it is placed uniformly so that it fits inside the box.
    """
    k_on, k_s, k_r, k_x, k_y = jax.random.split(key, 5)
    big = jnp.finfo(xyz.dtype).max
    xy = xyz[:, :2]
    lo = jnp.min(jnp.where(mask[:, None], xy, big), axis=0)
    hi = jnp.max(jnp.where(mask[:, None], xy, -big), axis=0)
    any_valid = jnp.any(mask)
    # An empty cloud has an inverted box; make it a point so nothing below overflows.
    lo = jnp.where(any_valid, lo, 0.0)
    hi = jnp.where(any_valid, hi, 0.0)
    size = hi - lo
    area = jax.random.uniform(k_s, (), minval=scale[0], maxval=scale[1]) * size[0] * size[1]
    log_r = jax.random.uniform(k_r, (), minval=math.log(ratio[0]), maxval=math.log(ratio[1]))
    aspect = jnp.exp(log_r)
    w = jnp.minimum(jnp.sqrt(area * aspect), size[0])
    h = jnp.minimum(jnp.sqrt(area / aspect), size[1])
    x0 = lo[0] + jax.random.uniform(k_x, ()) * (size[0] - w)
    y0 = lo[1] + jax.random.uniform(k_y, ()) * (size[1] - h)
    inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x0 + w) & (xy[:, 1] >= y0) & (xy[:, 1] <= y0 + h)
    on = jax.random.uniform(k_on, ()) < p
    return xyz, mask & ~(inside & on)


@functools.partial(jax.jit, static_argnames=("cfg",))
def augment(key, xyz, mask, cfg: AugmentConfig):
    """The full recipe for one cloud: remove points, remove a block, jitter, rotate, flip, shift.

    Args:
      key: PRNG key, consumed (split into one key per op).
      xyz: [N, 3] float32 metres; mask: [N] bool.
      cfg: AugmentConfig (static).

    Returns:
      (xyz [N, 3], mask [N]): mask is a subset of the input mask.
    """
    k = jax.random.split(key, 6)
    mask = jnp.asarray(mask, bool)
    # Removal first, on the clean geometry, so the block is placed in the cloud's own frame.
    xyz, mask = remove_points(k[0], xyz, mask, cfg.remove_max)
    xyz, mask = remove_block(k[1], xyz, mask, cfg.block_p, cfg.block_scale, cfg.block_ratio)
    xyz, mask = jitter(k[2], xyz, mask, cfg.jitter_sigma * cfg.unit_m, cfg.jitter_clip * cfg.unit_m)
    xyz, mask = rotate_z(k[3], xyz, mask, cfg.rotation_max)
    xyz, mask = flip(k[4], xyz, mask, cfg.flip_x, cfg.flip_y)
    xyz, mask = translate(k[5], xyz, mask, cfg.translation * cfg.unit_m)
    return xyz, mask


def _augment_batch(key, xyz, mask, cfg):
    keys = jax.random.split(key, xyz.shape[0])
    return jax.vmap(lambda k, x, m: augment(k, x, m, cfg))(keys, xyz, mask)


_augment_batch_jit = jax.jit(_augment_batch, static_argnames=("cfg",))


def augment_batch(key, xyz, mask, cfg: AugmentConfig):
    """Jitted, vmapped ``augment``: key consumed (split per cloud); xyz [B, N, 3], mask [B, N]."""
    return _augment_batch_jit(key, jnp.asarray(xyz), jnp.asarray(mask, bool), cfg)
