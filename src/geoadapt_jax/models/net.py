"""The multi-headed place-recognition network: shared encoder, global head, local decoder.

`PlaceRecognitionNet(cfg)(xyz [B, N, 3], mask [B, N])` returns
  {"global": [B, global_dim] float32, "local": [B, N, local_dim] float32 (0 at padded rows)}.
Parameters are grouped as params["encoder"], params["global_head"], params["local_decoder"]
so that target re-training can freeze or drop the local decoder by name.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from geoadapt_jax import ops
from geoadapt_jax.models.config import ModelConfig
from geoadapt_jax.models.layers import (GeM, FeaturePropagation, NetVLAD, SetAbstraction, SharedMLP,
                                       yaw_invariant_point_features)

ENCODER, GLOBAL_HEAD, LOCAL_DECODER = "encoder", "global_head", "local_decoder"


def _l2_normalize(x, eps=1e-12):
    return x * jax.lax.rsqrt(jnp.sum(x * x, axis=-1, keepdims=True) + eps)


class Encoder(nn.Module):
    """Set-abstraction levels; returns every level's (xyz, mask, features), finest first."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, xyz, mask):
        c = self.cfg
        feat = (yaw_invariant_point_features(xyz) if c.yaw_invariant else xyz) / c.coord_scale
        levels = [(xyz, mask, feat)]
        for i in range(len(c.sa_centres)):
            xyz, mask, feat = SetAbstraction(
                c.sa_centres[i], c.sa_k[i], c.sa_radius[i], c.sa_mlps[i], c.coord_scale, c.layer_norm,
                c.yaw_invariant, c.sa_conv, c.kp_sigma, dtype=c.mlp_dtype, name=f"sa_{i}"
            )(xyz, mask, feat)
            levels.append((xyz, mask, feat))
        return levels


class GlobalHead(nn.Module):
    """Shallow decoder (point MLP) on set-abstraction levels, pooled over their valid points.

    Called with the encoder's set-abstraction levels (coarsest last); reads those in
    cfg.global_levels. One level with GeM is the paper's head (GeM of the MLP's output, or with
    global_projection a linear map of GeM of ReLU features); NetVLAD pooling, or several
    levels (each pooled alone, the pooled vectors concatenated), end in a linear layer to
    global_dim.
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, sa_levels):
        c = self.cfg
        n = len(sa_levels)
        chosen = [int(i) % n for i in c.global_levels]
        single = len(chosen) == 1
        pooled = []
        for i in chosen:
            _, mask, feat = sa_levels[i]
            sfx = "" if single else f"_l{i}"
            if c.global_pool == "netvlad":
                h = SharedMLP(tuple(c.global_mlp) + (c.netvlad_dim,), c.layer_norm, final_activation=False,
                              dtype=c.mlp_dtype, name="mlp" + sfx)(feat)
                pooled.append(NetVLAD(c.netvlad_clusters, name="netvlad" + sfx)(h, mask))
            else:
                # GeM of non-negative (ReLU) point features before a linear map of the pooled
                # vector: the projection can remove the component every cloud shares, which
                # otherwise dominates GeM's output and lets batch-hard triplet training collapse.
                relu = c.global_projection or not single
                h = SharedMLP(tuple(c.global_mlp) + (c.global_dim,), c.layer_norm, final_activation=relu,
                              dtype=c.mlp_dtype, name="mlp" + sfx)(feat)
                pooled.append(GeM(c.gem_p_init, c.gem_eps, name="gem" + sfx)(h, mask))
        g = jnp.concatenate(pooled, axis=-1)
        if c.global_pool == "netvlad" or c.global_projection or not single:
            g = nn.Dense(c.global_dim, name="projection")(g)
        return _l2_normalize(g) if c.global_normalize else g


class LocalDecoder(nn.Module):
    """Feature propagation from the coarsest level back to every input point, then a linear head."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, levels):
        c = self.cfg
        _, _, feat = levels[-1]
        for j, lvl in enumerate(range(len(levels) - 1, 0, -1)):
            cxyz, cmask, _ = levels[lvl]
            fxyz, fmask, skip = levels[lvl - 1]
            feat = FeaturePropagation(c.fp_mlps[j], c.interp_k, c.layer_norm, dtype=c.mlp_dtype, name=f"fp_{j}")(
                fxyz, fmask, skip, cxyz, cmask, feat
            )
        local = nn.Dense(c.local_dim, name="head")(feat)
        if c.local_normalize:
            local = _l2_normalize(local)
        return jnp.where(levels[0][1][..., None], local, 0.0)


class PlaceRecognitionNet(nn.Module):
    """Shared encoder + global head (g) + local decoder (l); see the module docstring."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, xyz, mask, with_local: bool = True):
        """xyz: [B, N, 3] float32 metres (sensor frame); mask: [B, N] bool, True = real point.

        with_local=False skips the local decoder (target re-training discards it).
        """
        if xyz.ndim != 3 or xyz.shape[-1] != 3 or mask.shape != xyz.shape[:2]:
            raise ValueError(f"PlaceRecognitionNet: expected xyz [B, N, 3] and mask [B, N]; got {xyz.shape}, {mask.shape}")
        mask = mask.astype(bool)
        # Padded rows may hold any value (even huge ones); zero them so nothing downstream can
        # overflow on them, although no masked row is ever read into a valid output.
        xyz = jnp.where(mask[..., None], xyz, 0.0).astype(jnp.float32)
        if self.cfg.level_ground:
            xyz = jax.vmap(ops.level_ground)(xyz, mask)
        levels = Encoder(self.cfg, name=ENCODER)(xyz, mask)
        out = {"global": GlobalHead(self.cfg, name=GLOBAL_HEAD)(levels[1:])}
        if with_local:
            out["local"] = LocalDecoder(self.cfg, name=LOCAL_DECODER)(levels)
        return out


@functools.partial(jax.jit, static_argnames=("cfg", "batch_size"))
def init_model(key: jax.Array, cfg: ModelConfig, batch_size: int = 1):
    """Parameters of `PlaceRecognitionNet(cfg)` (the 'params' collection), from key (consumed).

    Jitted: one compilation per config instead of one per operation of an eager init (about
    300 small ones for the demo's model, several seconds); the parameters are bit-identical
    to the eager init's (tests/models).
    """
    xyz = jax.random.normal(jax.random.fold_in(key, 1), (batch_size, cfg.num_points, 3)) * 10.0
    mask = jnp.ones((batch_size, cfg.num_points), bool)
    return PlaceRecognitionNet(cfg).init(key, xyz, mask)["params"]


@functools.partial(jax.jit, static_argnames=("cfg", "with_local"))
def embed(params, cfg: ModelConfig, xyz, mask, with_local: bool = True):
    """Jitted forward pass: xyz [B, N, 3], mask [B, N] -> {"global": [B, D], "local": [B, N, F]}."""
    return PlaceRecognitionNet(cfg).apply({"params": params}, xyz, mask, with_local=with_local)
