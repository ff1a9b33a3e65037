"""Pure, jittable geometry on padded clouds: voxel grid, range crop, fixed-size sampling and
padding, farthest point sampling, neighbour queries, ground levelling, and SE(3) helpers
(numpy or jnp)."""

from geoadapt_jax.ops.ground import ground_plane, level_ground
from geoadapt_jax.ops.neighbors import ball_query, knn
from geoadapt_jax.ops.padding import pad_points, sample_or_pad
from geoadapt_jax.ops.sampling import farthest_point_sampling
from geoadapt_jax.ops.se3 import (
    se3_apply,
    se3_compose,
    se3_from_quaternion,
    se3_from_rpy,
    se3_invert,
    se3_relative,
)
from geoadapt_jax.ops.voxel import VOXEL_KEY_LIMIT, range_crop, voxel_downsample

__all__ = [
    "VOXEL_KEY_LIMIT",
    "ball_query",
    "farthest_point_sampling",
    "ground_plane",
    "knn",
    "level_ground",
    "pad_points",
    "range_crop",
    "sample_or_pad",
    "se3_apply",
    "se3_compose",
    "se3_from_quaternion",
    "se3_from_rpy",
    "se3_invert",
    "se3_relative",
    "voxel_downsample",
]
