"""Building blocks of the padded-point encoder/decoders: pure per-cloud geometry + thin modules.

The geometry (sampling, grouping, interpolation weights) is written for one cloud and vmapped
over the batch; the Flax modules only hold Dense weights, which act on the last axis and so
need no vmap. Every function takes the validity masks and guarantees that masked rows never
reach an unmasked output: neighbours are chosen among valid points only, pooling and
interpolation weight invalid entries by zero, and invalid output rows are set to zero.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from geoadapt_jax import ops


def canonical_fps(xyz: jax.Array, mask: jax.Array, num_samples: int):
    """Farthest-point sampling started from a point chosen by geometry, not by storage order.

    FPS is permutation-invariant except for its first pick; starting from the valid point
    farthest from the valid centroid (ties have measure zero) makes the chosen set independent
    of the order of the input rows, so the global descriptor is too.

    xyz: [N, 3] float32 metres; mask: [N] bool. Returns (idx [S] int32 into xyz, valid [S] bool).
    """
    m = mask.astype(xyz.dtype)
    centroid = jnp.sum(xyz * m[:, None], axis=0) / jnp.maximum(jnp.sum(m), 1.0)
    d2 = jnp.sum((xyz - centroid) ** 2, axis=-1)
    start = jnp.argmax(jnp.where(mask, d2, -1.0))
    # Rotate the rows so that `start` comes first: ops.farthest_point_sampling begins with the
    # first valid row; map the picks back through the same rotation.
    order = (jnp.arange(xyz.shape[0]) + start) % xyz.shape[0]
    idx, valid = ops.farthest_point_sampling(xyz[order], mask[order], num_samples)
    return order[idx].astype(jnp.int32), valid


def group(xyz: jax.Array, mask: jax.Array, centres: jax.Array, k: int, radius):
    """Neighbours of each centre among the valid points: kNN (radius None) or ball query.

    xyz: [N, 3]; mask: [N] bool; centres: [S, 3]. Returns (idx [S, k] int32, valid [S, k] bool).
    """
    if radius is None:
        idx, _, valid = ops.knn(centres, xyz, mask, k)
    else:
        idx, valid = ops.ball_query(centres, xyz, mask, float(radius), k)
    return idx, valid


def interpolation_weights(fine: jax.Array, coarse: jax.Array, coarse_mask: jax.Array, k: int):
    """Inverse-distance weights of the k nearest valid coarse points of every fine point.

    fine: [N, 3]; coarse: [S, 3]; coarse_mask: [S] bool.
    Returns (idx [N, k] int32, w [N, k] float32): rows sum to 1, or to 0 where no coarse point is valid.
    """
    k = min(k, coarse.shape[0])
    idx, d2, valid = ops.knn(fine, coarse, coarse_mask, k)
    w = jnp.where(valid, 1.0 / (jnp.sqrt(jnp.maximum(d2, 0.0)) + 1e-8), 0.0)
    return idx, w / jnp.maximum(jnp.sum(w, axis=-1, keepdims=True), 1e-12)


def masked_max(x: jax.Array, valid: jax.Array, axis: int) -> jax.Array:
    """Max over `axis` of the valid entries; 0 where none is valid. x: [..., K, C], valid: [..., K]."""
    neg = jnp.finfo(x.dtype).min
    out = jnp.max(jnp.where(valid[..., None], x, neg), axis=axis)
    return jnp.where(jnp.any(valid, axis=axis)[..., None], out, 0.0)


class SharedMLP(nn.Module):
    """Dense layers applied to every point independently (ReLU, optional LayerNorm).

    dtype: None (float32, as the inputs) or a compute dtype such as bfloat16 for the layers'
    arithmetic (parameters stay float32; the output is cast back to float32).
    """

    widths: Sequence[int]
    layer_norm: bool = True
    final_activation: bool = True
    dtype: Any = None

    @nn.compact
    def __call__(self, x):
        for i, w in enumerate(self.widths):
            x = nn.Dense(w, dtype=self.dtype, name=f"dense_{i}")(x)
            last = i == len(self.widths) - 1
            if not last or self.final_activation:
                if self.layer_norm:
                    x = nn.LayerNorm(dtype=self.dtype, name=f"norm_{i}")(x)
                x = nn.relu(x)
        return x if self.dtype is None else x.astype(jnp.float32)


def yaw_invariant_offsets(rel: jax.Array, centres: jax.Array) -> jax.Array:
    """Neighbour offsets in each centre's radial/tangential frame about the sensor's z axis.

    rel: [..., S, k, 3] offsets of neighbours from their centre; centres: [..., S, 3] (sensor
    frame, the sensor at the origin). Returns [..., S, k, 3]: (radial, tangential, dz), which a
    rotation of the whole cloud about z leaves unchanged. A centre on the z axis (no radial
    direction) falls back to the x axis.
    """
    cx, cy = centres[..., 0], centres[..., 1]
    r = jnp.sqrt(cx * cx + cy * cy)
    ok = r > 1e-6
    ux = jnp.where(ok, cx / jnp.where(ok, r, 1.0), 1.0)[..., None]
    uy = jnp.where(ok, cy / jnp.where(ok, r, 1.0), 0.0)[..., None]
    dx, dy, dz = rel[..., 0], rel[..., 1], rel[..., 2]
    return jnp.stack([dx * ux + dy * uy, dy * ux - dx * uy, dz], axis=-1)


def yaw_invariant_point_features(xyz: jax.Array) -> jax.Array:
    """Per-point input features unchanged by rotation about z: (horizontal range, z). [..., 2]."""
    return jnp.stack([jnp.sqrt(xyz[..., 0] ** 2 + xyz[..., 1] ** 2 + 1e-12), xyz[..., 2]], axis=-1)


def kernel_points() -> jax.Array:
    """The 15 fixed kernel points of :class:`KPConv` in the unit ball: the centre, the 6 axis
    points and the 8 cube corners, all but the centre at radius 2/3. [15, 3] float32."""
    axes = jnp.concatenate([jnp.eye(3), -jnp.eye(3)])
    corners = jnp.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], jnp.float32) / jnp.sqrt(3.0)
    return (jnp.concatenate([jnp.zeros((1, 3)), axes, corners]) * (2.0 / 3.0)).astype(jnp.float32)


class KPConv(nn.Module):
    """Kernel-point convolution on padded neighbourhoods (Thomas et al., KPConv, rigid kernel).

    Each neighbour's offset is scaled into the unit ball by its neighbourhood's extent (the
    farthest valid neighbour: kNN neighbourhoods have no fixed radius) and correlated with the
    fixed kernel points by the linear influence max(0, 1 - |y - x_p| / sigma); the features
    weighted by each kernel point's influence are averaged over the valid neighbours, and one
    weight matrix per kernel point (a Dense on the [P * C] stack) maps them to ``features``.

    rel: [B, S, k, 3] neighbour offsets from their centre; feat: [B, S, k, C]; valid: [B, S, k]
    -> [B, S, features] (0 where a centre has no valid neighbour).
    """

    features: int
    sigma: float = 0.4
    dtype: Any = None

    @nn.compact
    def __call__(self, rel, feat, valid):
        kp = kernel_points()  # [P, 3]
        v = valid[..., None].astype(rel.dtype)
        d = jnp.sqrt(jnp.sum(rel * rel, axis=-1) + 1e-12) * valid  # [B, S, k]
        extent = jnp.maximum(jnp.max(d, axis=-1), 1e-6)[..., None, None]  # [B, S, 1, 1]
        y = rel / extent
        dist = jnp.sqrt(jnp.sum((y[..., None, :] - kp) ** 2, axis=-1) + 1e-12)  # [B, S, k, P]
        infl = jnp.maximum(0.0, 1.0 - dist / self.sigma) * v
        agg = jnp.einsum("bskp,bskc->bspc", infl, feat)
        count = jnp.maximum(jnp.sum(v, axis=2), 1.0)[..., None]  # [B, S, 1, 1]
        agg = (agg / count).reshape(agg.shape[:2] + (-1,))
        out = nn.Dense(self.features, dtype=self.dtype, name="weights")(agg).astype(jnp.float32)
        return jnp.where(jnp.any(valid, axis=-1)[..., None], out, 0.0)


class SetAbstraction(nn.Module):
    """One PointNet++ level: FPS centres, group neighbours, shared MLP, masked max-pool.

    With ``conv="kpconv"`` the shared MLP and max-pool over each neighbourhood are replaced by a
    kernel-point convolution (:class:`KPConv`) to widths[0], then the rest of the widths as a
    per-centre MLP.

    Inputs (batched): xyz [B, N, 3], mask [B, N], feat [B, N, C].
    Outputs: centres [B, S, 3], centre mask [B, S], features [B, S, widths[-1]] (0 where masked).
    With ``yaw_invariant`` the neighbour offsets are expressed in each centre's radial /
    tangential frame, so (with yaw-invariant input features) the level's features do not change
    when the cloud is rotated about the sensor's z axis.
    """

    num_centres: int
    k: int
    radius: float | None
    widths: Sequence[int]
    coord_scale: float
    layer_norm: bool = True
    yaw_invariant: bool = False
    conv: str = "pointnet"
    kp_sigma: float = 0.4
    dtype: Any = None

    @nn.compact
    def __call__(self, xyz, mask, feat):
        k = min(self.k, xyz.shape[1])
        cidx, cvalid = jax.vmap(functools.partial(canonical_fps, num_samples=self.num_centres))(xyz, mask)
        take = jax.vmap(lambda a, i: a[i])
        centres = take(xyz, cidx)
        nidx, nvalid = jax.vmap(functools.partial(group, k=k, radius=self.radius))(xyz, mask, centres)
        rel = (take(xyz, nidx) - centres[:, :, None, :]) / self.coord_scale  # [B, S, k, 3]
        if self.yaw_invariant:
            rel = yaw_invariant_offsets(rel, centres)
        h = jnp.concatenate([rel, take(feat, nidx)], axis=-1)
        cmask = cvalid & jnp.any(nvalid, axis=-1)
        if self.conv == "kpconv":
            out = KPConv(self.widths[0], self.kp_sigma, dtype=self.dtype, name="kpconv")(rel, h, nvalid)
            if self.layer_norm:
                out = nn.LayerNorm(name="kpconv_norm")(out)
            out = nn.relu(out)
            if len(self.widths) > 1:
                out = SharedMLP(self.widths[1:], self.layer_norm, dtype=self.dtype, name="mlp")(out)
        else:
            h = SharedMLP(self.widths, self.layer_norm, dtype=self.dtype, name="mlp")(h)
            out = masked_max(h, nvalid, axis=2)
        centres = jnp.where(cmask[..., None], centres, 0.0)
        return centres, cmask, jnp.where(cmask[..., None], out, 0.0)


class FeaturePropagation(nn.Module):
    """Bring coarse features to finer points (inverse-distance kNN) and fuse the skip features.

    fine_xyz [B, N, 3], fine_mask [B, N], skip [B, N, Cs], coarse_xyz [B, S, 3],
    coarse_mask [B, S], coarse_feat [B, S, Cc] -> [B, N, widths[-1]] (0 where fine_mask is False).
    """

    widths: Sequence[int]
    k: int = 3
    layer_norm: bool = True
    dtype: Any = None

    @nn.compact
    def __call__(self, fine_xyz, fine_mask, skip, coarse_xyz, coarse_mask, coarse_feat):
        idx, w = jax.vmap(functools.partial(interpolation_weights, k=self.k))(fine_xyz, coarse_xyz, coarse_mask)
        gathered = jax.vmap(lambda a, i: a[i])(coarse_feat, idx)  # [B, N, k, Cc]
        interp = jnp.sum(gathered * w[..., None], axis=2)
        h = SharedMLP(self.widths, self.layer_norm, dtype=self.dtype, name="mlp")(
            jnp.concatenate([interp, skip], axis=-1))
        return jnp.where(fine_mask[..., None], h, 0.0)


class GeM(nn.Module):
    """Generalised-mean pooling over the valid rows, learnable p (MinkLoc3D / Radenovic et al.).

    g = (mean_valid clamp(x, eps)^p)^(1/p), computed in log space (logsumexp) so that large p or
    small activations neither overflow nor underflow. x: [B, S, C], mask: [B, S] -> [B, C];
    a cloud without valid rows gives eps.
    """

    p_init: float = 3.0
    eps: float = 1e-6

    @nn.compact
    def __call__(self, x, mask):
        p = self.param("p", lambda _: jnp.full((1,), self.p_init, jnp.float32))
        # p below 1 stops being a mean-like pooling and p -> 0 divides by zero.
        p = jnp.maximum(p, 1.0)
        logx = jnp.log(jnp.maximum(x, self.eps))
        count = jnp.maximum(jnp.sum(mask, axis=1), 1).astype(x.dtype)[:, None]  # [B, 1]
        z = jnp.where(mask[..., None], p * logx, jnp.finfo(x.dtype).min)
        lse = jax.nn.logsumexp(z, axis=1)
        lse = jnp.where(jnp.any(mask, axis=1)[:, None], lse, p * jnp.log(self.eps))
        return jnp.exp((lse - jnp.log(count)) / p)


class NetVLAD(nn.Module):
    """NetVLAD pooling over the valid rows (Arandjelovic et al.; PointNetVLAD's head for clouds).

    Soft-assigns every row to ``clusters`` learned centres (softmax of a linear map), sums the
    residuals to each centre weighted by the assignment, L2-normalises each centre's residual
    sum (intra-normalisation) and then the flattened [clusters * C] vector. Invalid rows get
    zero assignment, so padding cannot leak in. x: [B, S, C], mask: [B, S] -> [B, clusters * C];
    a cloud without valid rows gives zeros.
    """

    clusters: int = 16
    eps: float = 1e-12

    @nn.compact
    def __call__(self, x, mask):
        c = x.shape[-1]
        centres = self.param("centres", nn.initializers.normal(stddev=1.0 / jnp.sqrt(c)), (self.clusters, c))
        logits = nn.Dense(self.clusters, name="assign")(x)  # [B, S, K]
        a = jax.nn.softmax(logits, axis=-1) * mask[..., None].astype(x.dtype)
        # sum_i a_ik (x_i - c_k) = (a^T x)_k - (sum_i a_ik) c_k
        v = jnp.einsum("bsk,bsc->bkc", a, x) - jnp.sum(a, axis=1)[..., None] * centres[None]
        v = v * jax.lax.rsqrt(jnp.sum(v * v, axis=-1, keepdims=True) + self.eps)
        v = v.reshape(v.shape[0], -1)
        return v * jax.lax.rsqrt(jnp.sum(v * v, axis=-1, keepdims=True) + self.eps)
