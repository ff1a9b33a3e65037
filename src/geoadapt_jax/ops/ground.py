"""Ground levelling of one padded cloud: the sensor's roll, pitch and mounting height taken out.

A ground vehicle's LiDAR sees the ground below it; its mounting tilt and height change between
robots, runs and loads. ``level_ground`` fits the ground plane and returns the cloud rotated so
that the plane is horizontal and shifted so that it is at z = 0, i.e. every point's height above
the ground. With yaw-invariant features (``ModelConfig.yaw_invariant``) the model's inputs are
then unchanged by any rotation of the sensor about the vertical axis and by a tilt and a change
of mounting height (within the plane fit's accuracy).

The fit, all masked and fixed-shape (jittable, vmappable):
  1. ground candidates: valid points within ``radius`` m horizontally whose z is at most
     ``band`` m above the ``quantile`` of those points' z (the lowest returns near the sensor);
  2. weighted least squares z = a x + b y + c on them (a 3 x 3 solve, Tikhonov-regularised so
     that a cloud without ground keeps the identity);
  3. ``iterations`` refits on the points within ``radius`` and within ``inlier`` m of the
     last plane (so a tilted ground, of which the band holds a strip, is taken in whole);
  4. the minimal rotation taking the plane's normal to +z (Rodrigues), then the shift that puts
     the rotated plane at z = 0.
Distances between points are unchanged, so neighbourhoods and farthest-point samples are too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["ground_plane", "level_ground"]


def _masked_quantile(z, w, q):
    """The q-quantile of z over the entries with w > 0 (z [N], w [N] bool); 0 if none."""
    big = jnp.finfo(z.dtype).max
    s = jnp.sort(jnp.where(w, z, big))
    n = jnp.sum(w)
    i = jnp.clip(jnp.floor(q * jnp.maximum(n - 1, 0)).astype(jnp.int32), 0, z.shape[0] - 1)
    return jnp.where(n > 0, s[i], 0.0)


def _fit(xyz, w, reg):
    """Weighted least squares z = a x + b y + c; w [N] float weights. Returns (a, b, c)."""
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    a = jnp.stack([x, y, jnp.ones_like(x)], axis=-1)  # [N, 3]
    ata = jnp.einsum("n,ni,nj->ij", w, a, a) + reg * jnp.eye(3, dtype=xyz.dtype)
    atz = jnp.einsum("n,ni,n->i", w, a, z)
    # Regularised towards a horizontal plane through the candidates' mean height.
    mean_z = jnp.sum(w * z) / jnp.maximum(jnp.sum(w), 1e-6)
    atz = atz + reg * jnp.array([0.0, 0.0, 1.0], xyz.dtype) * mean_z
    return jnp.linalg.solve(ata, atz)


def ground_plane(xyz, mask, *, radius: float = 20.0, quantile: float = 0.1, band: float = 0.5,
                 inlier: float = 0.25, iterations: int = 2, reg: float = 1e-3):
    """The ground plane z = a x + b y + c of one cloud.

    Args:
      xyz: [N, 3] float32, metres, sensor frame (z up, roughly).
      mask: [N] bool, True = real point.
      radius, quantile, band, inlier, iterations, reg: see the module docstring.

    Returns:
      (coef [3] float32 (a, b, c), support [] int32: ground points of the last fit).
    """
    xyz = jnp.asarray(xyz, jnp.float32)
    mask = jnp.asarray(mask, bool)
    near = mask & (jnp.sum(xyz[:, :2] ** 2, axis=-1) <= radius * radius)
    z0 = _masked_quantile(xyz[:, 2], near, quantile)
    cand = near & (xyz[:, 2] <= z0 + band)
    coef = _fit(xyz, cand.astype(xyz.dtype), reg)
    w = cand
    for _ in range(int(iterations)):
        resid = xyz[:, 2] - (coef[0] * xyz[:, 0] + coef[1] * xyz[:, 1] + coef[2])
        w = near & (jnp.abs(resid) <= inlier)
        coef = _fit(xyz, w.astype(xyz.dtype), reg)
    return coef, jnp.sum(w).astype(jnp.int32)


def level_ground(xyz, mask, **kwargs):
    """``xyz`` rotated so that its ground plane is horizontal and shifted so that it is at z = 0.

    Args:
      xyz: [N, 3] float32 metres; mask: [N] bool; kwargs: as :func:`ground_plane`.

    Returns:
      [N, 3] float32: R xyz + t with R the minimal rotation taking the plane's upward normal to
      +z and t = (0, 0, -height of the rotated plane). Padded rows are returned as given.
      Pairwise distances are those of ``xyz``.
    """
    xyz = jnp.asarray(xyz, jnp.float32)
    (a, b, c), _ = ground_plane(xyz, mask, **kwargs)
    n = jnp.stack([-a, -b, jnp.ones_like(a)])
    n = n / jnp.linalg.norm(n)
    # Rodrigues: rotation about k = n x z by the angle between n and z (n is never -z: n_z > 0).
    k = jnp.stack([n[1], -n[0], jnp.zeros_like(a)])  # n x (0, 0, 1)
    s, cos = jnp.linalg.norm(k), n[2]
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], xyz.dtype)
    r = jnp.eye(3, dtype=xyz.dtype) + kx + kx @ kx * ((1.0 - cos) / jnp.maximum(s * s, 1e-12))
    r = jnp.where(s > 1e-9, r, jnp.eye(3, dtype=xyz.dtype))
    # The plane passes through (0, 0, c); after the rotation its height is (R (0, 0, c))_z.
    out = xyz @ r.T - jnp.stack([0.0, 0.0, (r @ jnp.stack([0.0, 0.0, c]))[2]])
    return jnp.where(jnp.asarray(mask, bool)[:, None], out, xyz)
