"""Hyperparameters of the place-recognition network, as a frozen (hashable) dataclass.

A `ModelConfig` is passed to jitted functions as a static argument; experiment configs hold the
same fields in an ml-collections `ConfigDict` and convert with `ModelConfig.from_config`.
"""

from __future__ import annotations

import dataclasses
from typing import Any


def _tuplify(x):
    if isinstance(x, (list, tuple)):
        return tuple(_tuplify(v) for v in x)
    return x


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Padded-point PointNet++-style multi-headed model.

    num_points: N, the padded capacity of every input cloud.
    sa_centres: centres kept by farthest-point sampling at each set-abstraction level.
    sa_k: neighbours grouped around each centre, per level.
    sa_radius: per level, a ball-query radius in metres, or None for plain kNN grouping
      (kNN adapts to the sparse, range-dependent density of LiDAR scans; a ball needs tuning).
    sa_mlps: per level, widths of the shared point MLP applied to (relative xyz, features).
    fp_mlps: per level, coarsest first, widths of the feature-propagation MLP that brings
      features one level finer (len == len(sa_centres)); the last one ends at input resolution.
    interp_k: neighbours of the inverse-distance interpolation in feature propagation.
    local_dim: dimension of the dense per-point local features l (paper: 16).
    local_normalize: L2-normalise l. Off by default: the paper's hardest-contrastive loss puts
      absolute margins (m_p = 0.1, m_n = 2.0) on squared distances of raw features, and unit-norm
      16-d features cannot keep every sampled negative 2.0 (squared) away, so the loss stalls.
    global_mlp: hidden widths of the shallow global decoder before its last layer.
    global_dim: dimension of the global descriptor g (paper: 256).
    global_normalize: L2-normalise g (off by default: the paper retrieves by plain L2 of g).
    gem_p_init, gem_eps: GeM pooling's learnable exponent's initial value and clamp floor.
    coord_scale: metres per unit of the coordinates fed to the MLPs (keeps inputs O(1)).
    layer_norm: LayerNorm after each hidden Dense (per point, so padding cannot leak in).
    yaw_invariant: describe points by (horizontal range, z) and neighbour offsets in each
      centre's radial/tangential frame, so every output is unchanged by a rotation of the cloud
      about the sensor's z axis (reverse traversals then look alike without learning rotation
      invariance from augmentation).
    global_projection: ReLU point features -> GeM -> a linear layer on the pooled vector
      (instead of GeM of the MLP's linear output).
    global_pool: "gem" (the paper's) or "netvlad": the point MLP ends at netvlad_dim channels,
      NetVLAD with netvlad_clusters centres pools them and a linear layer maps the
      [netvlad_clusters * netvlad_dim] vector to global_dim (global_projection is then unused).
    sa_conv: "pointnet" (shared MLP on each neighbour, then max-pool) or "kpconv": a
      kernel-point convolution (15 rigid kernel points, linear influence of width kp_sigma in
      units of each neighbourhood's extent) to the level's first width, then the rest of its
      widths as a per-centre MLP (models.layers.KPConv).
    global_levels: the set-abstraction levels whose features the global head reads, as indices
      into sa_centres (default: the coarsest only). Several levels are pooled one by one (each
      with its own point MLP and pooling) and their pooled vectors concatenated before the last
      linear layer: multi-scale context for the descriptor.
    level_ground: fit each cloud's ground plane and feed the network the cloud rotated so that
      the plane is horizontal and shifted so that it is at z = 0 (``ops.level_ground``): with
      yaw_invariant, the inputs no longer change with the sensor's roll, pitch and mounting
      height either. Distances between points are kept, so the neighbourhoods are the same and
      every output row still belongs to the same input point.
    compute_dtype: "float32" (default) or "bfloat16": the arithmetic of every point MLP (the
      set-abstraction, feature-propagation and global-head MLPs, KPConv's weights) in that
      dtype, parameters and everything else (geometry, pooling, losses) in float32: mixed
      precision.
    """

    num_points: int = 1024
    sa_centres: tuple = (256, 64)
    sa_k: tuple = (16, 16)
    sa_radius: tuple = (None, None)
    sa_mlps: tuple = ((32, 64), (64, 128))
    fp_mlps: tuple = ((64,), (32,))
    interp_k: int = 3
    local_dim: int = 16
    local_normalize: bool = False
    global_mlp: tuple = (256,)
    global_dim: int = 256
    global_normalize: bool = False
    gem_p_init: float = 3.0
    gem_eps: float = 1e-6
    coord_scale: float = 10.0
    layer_norm: bool = True
    yaw_invariant: bool = False
    global_projection: bool = False
    global_pool: str = "gem"
    netvlad_clusters: int = 16
    netvlad_dim: int = 64
    global_levels: tuple = (-1,)
    sa_conv: str = "pointnet"
    kp_sigma: float = 0.4
    level_ground: bool = False
    compute_dtype: str = "float32"

    def __post_init__(self):
        for name in ("sa_centres", "sa_k", "sa_radius", "sa_mlps", "fp_mlps", "global_mlp", "global_levels"):
            object.__setattr__(self, name, _tuplify(getattr(self, name)))
        levels = len(self.sa_centres)
        if not (len(self.sa_k) == len(self.sa_radius) == len(self.sa_mlps) == len(self.fp_mlps) == levels):
            raise ValueError(
                "ModelConfig: sa_centres, sa_k, sa_radius, sa_mlps and fp_mlps must have one entry per "
                f"level; got lengths {len(self.sa_centres)}, {len(self.sa_k)}, {len(self.sa_radius)}, "
                f"{len(self.sa_mlps)}, {len(self.fp_mlps)}"
            )
        if self.sa_conv not in ("pointnet", "kpconv"):
            raise ValueError(f"ModelConfig: sa_conv must be 'pointnet' or 'kpconv'; got {self.sa_conv!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"ModelConfig: compute_dtype must be 'float32' or 'bfloat16'; got {self.compute_dtype!r}")
        if self.global_pool not in ("gem", "netvlad"):
            raise ValueError(f"ModelConfig: global_pool must be 'gem' or 'netvlad'; got {self.global_pool!r}")
        if not self.global_levels or any(not -levels <= int(i) < levels for i in self.global_levels):
            raise ValueError(f"ModelConfig: global_levels must index the {levels} set-abstraction levels "
                             f"(-{levels} .. {levels - 1}); got {self.global_levels}")
        if len({int(i) % levels for i in self.global_levels}) != len(self.global_levels):
            raise ValueError(f"ModelConfig: global_levels names a level twice: {self.global_levels}")
        sizes = (self.num_points,) + tuple(self.sa_centres)
        if any(b > a for a, b in zip(sizes, sizes[1:])):
            raise ValueError(f"ModelConfig: centres must not grow from level to level; got num_points then {sizes[1:]}")

    @property
    def mlp_dtype(self):
        """The point MLPs' compute dtype for Flax (None: float32, as their inputs)."""
        import jax.numpy as jnp

        return None if self.compute_dtype == "float32" else jnp.dtype(self.compute_dtype)

    @classmethod
    def from_config(cls, cd: Any) -> "ModelConfig":
        """From an ml-collections ConfigDict (or a plain dict); unknown keys are an error."""
        d = dict(cd.to_dict() if hasattr(cd, "to_dict") else cd)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"ModelConfig.from_config: unknown fields {unknown}; known: {sorted(names)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def tiny(cls, num_points: int = 128) -> "ModelConfig":
        """A few-thousand-parameter model for tests."""
        return cls(
            num_points=num_points, sa_centres=(32, 8), sa_k=(8, 8), sa_radius=(None, None),
            sa_mlps=((16,), (32,)), fp_mlps=((16,), (16,)), global_mlp=(32,), global_dim=32,
        )

    @classmethod
    def demo(cls) -> "ModelConfig":
        """The library's default cheap model (~1024 points a cloud, one-level GeM head); the demo's
        experiment config (experiments/synthetic_urban_to_forest.py) changes a few fields of it."""
        return cls()
