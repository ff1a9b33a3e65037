"""Point correspondences between two positive clouds from the ground-truth pose + ICP (host side).

Used by source pre-training's local loss (LoGG3D-Net recipe): move cloud b into a's frame with
the ground-truth relative pose, refine with point-to-point ICP, keep each b point's nearest a
point if it lies within `max_dist`, and return a fixed number of pairs with a validity mask.

Runs in numpy/scipy/open3d on the batcher's background thread, never under jit.

On `max_dist`: 0.1 m (the recipe's value) suits 0.1 m voxels. After coarser voxelisation
(0.3-0.5 m, as the demo and Wild-Places use) two scans of one surface rarely keep points within
0.1 m of each other, so use about half the voxel size or more (e.g. 0.2-0.3 m), and an ICP
distance of a voxel or two.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from geoadapt_jax.train.config import DEFAULTS

_PRE = DEFAULTS["pretrain"]  # the defaults are the "pretrain" section's (num_corr, corr_*, seed)


@dataclasses.dataclass(frozen=True)
class CorrespondenceConfig:
    """num: C, pairs per cloud pair (fixed); max_dist: metres; icp: refine the pose;
    icp_dist: ICP's max correspondence distance (m); icp_iters: ICP iterations; seed: subset choice.
    Defaults: the "pretrain" section's num_corr, corr_max_dist, corr_icp, corr_icp_dist,
    corr_icp_iters and seed in train.config.DEFAULTS (pre-training builds it from its section)."""

    num: int = _PRE["num_corr"]
    max_dist: float = _PRE["corr_max_dist"]
    icp: bool = _PRE["corr_icp"]
    icp_dist: float = _PRE["corr_icp_dist"]
    icp_iters: int = _PRE["corr_icp_iters"]
    seed: int = _PRE["seed"]


def refine_icp(src: np.ndarray, dst: np.ndarray, init: np.ndarray, max_dist: float, iters: int) -> np.ndarray:
    """Point-to-point ICP (open3d) of src [n, 3] onto dst [m, 3] from init [4, 4]; returns [4, 4] float64."""
    import open3d as o3d  # imported lazily: it is slow to import and only the host loop needs it

    ps, pd = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    ps.points = o3d.utility.Vector3dVector(np.asarray(src, np.float64))
    pd.points = o3d.utility.Vector3dVector(np.asarray(dst, np.float64))
    res = o3d.pipelines.registration.registration_icp(
        ps, pd, max_dist, np.asarray(init, np.float64),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=int(iters)),
    )
    # ICP that found (almost) nothing to align keeps the ground-truth pose.
    return np.asarray(res.transformation) if res.fitness > 0 else np.asarray(init, np.float64)


def find_correspondences(
    xyz_a, mask_a, xyz_b, mask_b, T_ab, max_dist: float = _PRE["corr_max_dist"], icp: bool = _PRE["corr_icp"],
    icp_dist: float = _PRE["corr_icp_dist"], icp_iters: int = _PRE["corr_icp_iters"], num: int = _PRE["num_corr"],
    rng: np.random.Generator | int | None = None,
):
    """Fixed-size correspondences between two padded clouds.

    xyz_a: [N, 3] float32 metres (frame a); mask_a: [N] bool. xyz_b, mask_b: likewise, frame b.
    T_ab: [4, 4] float64, maps b's coordinates into a's (T_ab = inv(T_world_a) @ T_world_b).
    max_dist: metres, largest a-b distance kept after alignment; icp/icp_dist/icp_iters: ICP refinement.
    num: C; rng: Generator or seed choosing the subset when more than C pairs exist.
    Returns idx_a [C] int32, idx_b [C] int32 (rows of the padded arrays), valid [C] bool;
    invalid slots hold index 0. Each b point pairs with its nearest a point (several b points
    may share one a point).
    """
    xyz_a, xyz_b = np.asarray(xyz_a, np.float64), np.asarray(xyz_b, np.float64)
    mask_a, mask_b = np.asarray(mask_a, bool), np.asarray(mask_b, bool)
    T_ab = np.asarray(T_ab, np.float64)
    if xyz_a.shape[-1] != 3 or xyz_b.shape[-1] != 3 or mask_a.shape != xyz_a.shape[:1] or mask_b.shape != xyz_b.shape[:1]:
        raise ValueError(
            f"find_correspondences: expected xyz [N, 3] with mask [N]; got {xyz_a.shape}/{mask_a.shape} and "
            f"{xyz_b.shape}/{mask_b.shape}"
        )
    if T_ab.shape != (4, 4):
        raise ValueError(f"find_correspondences: T_ab must be [4, 4], got {T_ab.shape}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    idx_a = np.zeros(num, np.int32)
    idx_b = np.zeros(num, np.int32)
    valid = np.zeros(num, bool)
    ia, ib = np.flatnonzero(mask_a), np.flatnonzero(mask_b)
    if len(ia) == 0 or len(ib) == 0:
        return idx_a, idx_b, valid
    pa, pb = xyz_a[ia], xyz_b[ib]
    T = refine_icp(pb, pa, T_ab, icp_dist, icp_iters) if icp else T_ab
    pb_in_a = pb @ T[:3, :3].T + T[:3, 3]
    d, j = cKDTree(pa).query(pb_in_a, k=1, distance_upper_bound=max_dist)
    keep = np.flatnonzero(np.isfinite(d))
    if len(keep) > num:
        keep = np.sort(rng.choice(keep, num, replace=False))
    c = len(keep)
    idx_a[:c] = ia[j[keep]]
    idx_b[:c] = ib[keep]
    valid[:c] = True
    return idx_a, idx_b, valid


def batch_correspondences(batch: dict, cfg: CorrespondenceConfig) -> dict:
    """Batcher map_fn: add batch["corr"] [T, C, 2] int32 and batch["corr_valid"] [T, C] bool.

    Needs batch["xyz"], ["mask"], ["pairs"] [T, 2] and ["pose"] [B, 4, 4] (T_world_sensor).
    The subset of pairs is seeded by (cfg.seed, dataset index of a, of b), so it is the same
    whenever the same pair comes round (a resumed run reproduces it).
    """
    if "pose" not in batch:
        raise KeyError("batch_correspondences: the batch has no 'pose' (correspondences need a labelled dataset)")
    pairs = np.asarray(batch["pairs"])
    pose = np.asarray(batch["pose"], np.float64)
    index = np.asarray(batch.get("index", np.arange(len(pose))))
    corr = np.zeros((len(pairs), cfg.num, 2), np.int32)
    cval = np.zeros((len(pairs), cfg.num), bool)
    for t, (a, b) in enumerate(pairs):
        T_ab = np.linalg.solve(pose[a], pose[b])
        rng = np.random.default_rng((cfg.seed, int(index[a]) & 0x7FFFFFFF, int(index[b]) & 0x7FFFFFFF))
        ia, ib, v = find_correspondences(
            batch["xyz"][a], batch["mask"][a], batch["xyz"][b], batch["mask"][b], T_ab,
            cfg.max_dist, cfg.icp, cfg.icp_dist, cfg.icp_iters, cfg.num, rng,
        )
        corr[t, :, 0], corr[t, :, 1], cval[t] = ia, ib, v
    return {**batch, "corr": corr, "corr_valid": cval}
