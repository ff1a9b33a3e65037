"""Relative transforms between two clouds from the GCC's inlier correspondences.

The Geometric Consistency Classifier already finds what a registration needs: nearest-neighbour
correspondences of local features and, in the leading eigenvector e of the consistency matrix,
a confidence that each correspondence is an inlier (spectral matching). This module turns those
into a rigid transform:

    feat match -> N correspondence slots -> M -> e -> weights w = inlier confidence
      -> weighted Kabsch -> T_ab -> (optional) a few re-weighting rounds on the residuals

Conventions: ``T_ab`` maps points of cloud b into cloud a's frame (``x_a = T_ab @ x_b``), so
for a query a and a database candidate b it is ``T_query_candidate``.

Inlier weights: e is scaled by its largest valid entry into [0, 1]; a correspondence keeps its
scaled confidence as weight if it is at least ``inlier_threshold`` (default 0.5, i.e. at least
half as consistent as the most consistent correspondence) *and* among the ``top_fraction``
most confident ones; every other weight is 0. Inliers of a true match form one large mutually
consistent cluster, which the eigenvector concentrates on, so outliers fall well below half of
its maximum.

Everything jitted here is pure and works on fixed shapes with masks; the host steps are
``refine_icp`` (open3d point-to-point ICP, for callers that want centimetres), ``grid_search``
(an exhaustive search around a transform, for structure that repeats) and ``alignment_quality``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax.gcc import GCCConfig, pair_correspondences
from geoadapt_jax.gcc.core import consistency_matrix

__all__ = [
    "RegistrationConfig",
    "alignment_quality",
    "correspondences",
    "estimate_relative_transform",
    "fit_transform",
    "fitness_landscape",
    "fpfh_features",
    "grid_search",
    "inlier_spread",
    "inlier_weights",
    "refine_icp",
    "shift_covariance",
    "weighted_kabsch",
]


@dataclasses.dataclass(frozen=True)
class RegistrationConfig:
    """Static settings of `estimate_relative_transform` (hashable).

    inlier_threshold: minimum eigenvector confidence, scaled into [0, 1] by its maximum.
    top_fraction: at most this fraction of the filled correspondence slots count as inliers.
    reweight_iters: rounds of re-weighting after the first fit: weights are multiplied by
      ``max(0, 1 - r^2 / reweight_dist^2)`` of the residual r of each correspondence.
    reweight_dist: metres; residual at which a correspondence loses its weight in re-weighting.
    """

    inlier_threshold: float = 0.5
    top_fraction: float = 1.0
    reweight_iters: int = 3
    reweight_dist: float = 1.0

    def __post_init__(self):
        if not 0.0 <= self.inlier_threshold <= 1.0:
            raise ValueError(f"RegistrationConfig.inlier_threshold must lie in [0, 1], got {self.inlier_threshold}")
        if not 0.0 < self.top_fraction <= 1.0:
            raise ValueError(f"RegistrationConfig.top_fraction must lie in (0, 1], got {self.top_fraction}")
        if self.reweight_iters < 0 or not self.reweight_dist > 0:
            raise ValueError(
                f"RegistrationConfig: need reweight_iters >= 0 and reweight_dist > 0, got "
                f"{self.reweight_iters}, {self.reweight_dist}"
            )


def weighted_kabsch(src, dst, w):
    """Rigid transform T minimising sum_i w_i ||R src_i + t - dst_i||^2 (jittable).

    Args:
      src: [N, 3] float32, metres, points to be moved.
      dst: [N, 3] float32, metres, their targets (row i of both = correspondence i).
      w: [N] float32 non-negative weights; w = 0 removes a row entirely (its values may be
        anything, even non-finite). Weights need not sum to one.

    Returns:
      T: [4, 4] float32 with det(R) = +1 (a reflection is never returned: the SVD's sign is
      fixed as in Umeyama's method). The identity when the weights sum to 0; a degenerate
      (collinear) configuration gives some rotation about the line.
    """
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    w = jnp.maximum(jnp.asarray(w, jnp.float32), 0.0)
    if src.ndim != 2 or src.shape[-1] != 3 or src.shape != dst.shape or w.shape != src.shape[:1]:
        raise ValueError(f"weighted_kabsch: expected src [N, 3], dst [N, 3], w [N]; got {src.shape}, {dst.shape}, {w.shape}")
    keep = w > 0
    # Zero the dropped rows so that non-finite values there cannot reach the sums.
    src = jnp.where(keep[:, None], src, 0.0)
    dst = jnp.where(keep[:, None], dst, 0.0)
    total = jnp.sum(w)
    safe_total = jnp.where(total > 0, total, 1.0)
    cs = jnp.sum(w[:, None] * src, axis=0) / safe_total
    cd = jnp.sum(w[:, None] * dst, axis=0) / safe_total
    h = ((src - cs) * w[:, None]).T @ (dst - cd)  # [3, 3] cross-covariance
    u, _, vt = jnp.linalg.svd(h)
    d = jnp.sign(jnp.linalg.det(vt.T @ u.T))
    d = jnp.where(d == 0, 1.0, d)
    r = vt.T @ jnp.diag(jnp.array([1.0, 1.0, 1.0], jnp.float32).at[2].set(d)) @ u.T
    t = cd - r @ cs
    ok = total > 0
    r = jnp.where(ok, r, jnp.eye(3, dtype=jnp.float32))
    t = jnp.where(ok, t, 0.0)
    return jnp.eye(4, dtype=jnp.float32).at[:3, :3].set(r).at[:3, 3].set(t)


def correspondences(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, gcc_cfg: GCCConfig):
    """The GCC's correspondences of one pair and their eigenvector confidences.

    Args:
      xyz_a: [Na, 3] float32 metres; feat_a: [Na, C] float32 local features; mask_a: [Na] bool.
      xyz_b: [Nb, 3] float32 metres; feat_b: [Nb, C] float32; mask_b: [Nb] bool.
      gcc_cfg: GCCConfig (num_corr slots, selection, d_thr, num_iters, mutual).

    Returns:
      ca: [K, 3] float32 points of a (K = num_corr, 0 in empty slots).
      cb: [K, 3] float32 their matched points of b.
      corr_mask: [K] bool, filled slots.
      e: [K] float32 leading eigenvector of the consistency matrix (0 in empty slots).
      m: [K, K] float32 consistency matrix (the SGV score e^T M e / K_valid is
        `gcc.pair_correspondences(...).score`).
    """
    c = pair_correspondences(jnp.asarray(xyz_a, jnp.float32), feat_a, mask_a, jnp.asarray(xyz_b, jnp.float32),
                             feat_b, mask_b, gcc_cfg)
    m = consistency_matrix(c.xyz_a, c.xyz_b, gcc_cfg.d_thr, c.mask)
    return c.xyz_a, c.xyz_b, c.mask, c.eigenvector, m


def inlier_weights(e, corr_mask, inlier_threshold: float = 0.5, top_fraction: float = 1.0):
    """Inlier weights from eigenvector confidences (see the module docstring).

    Args:
      e: [K] float32 non-negative eigenvector; corr_mask: [K] bool filled slots.
      inlier_threshold: minimum of e / max(e) to count as an inlier.
      top_fraction: static float, at most ceil(top_fraction * filled) slots survive.

    Returns:
      [K] float32 weights in [0, 1] (e / max(e) on inliers, 0 elsewhere).
    """
    e = jnp.where(corr_mask, e, 0.0)
    top = jnp.max(e)
    s = e / jnp.where(top > 0, top, 1.0)
    keep = corr_mask & (s >= inlier_threshold) & (top > 0)
    if top_fraction < 1.0:
        count = jnp.sum(corr_mask)
        limit = jnp.ceil(top_fraction * count).astype(jnp.int32)
        rank = jnp.argsort(jnp.argsort(-s, stable=True), stable=True)  # 0 = most confident
        keep = keep & (rank < limit)
    return jnp.where(keep, s, 0.0)


def inlier_spread(points, weights):
    """How widely the inliers of a fit spread across the ground: the standard deviation (metres)
    of their horizontal positions along the minor axis of their x-y covariance (jittable).

    A transform held by inliers in one small cluster, or along one line (a wall, a kerb), is
    weakly determined across it: the spread is then near 0 even with many inliers.

    Args:
      points: [K, 3] float32 metres (e.g. the query-side correspondence points).
      weights: [K] float32; rows with weight > 0 are the inliers (counted once each, unweighted).

    Returns:
      [] float32 metres, sqrt of the smaller eigenvalue of the inliers' 2x2 x-y covariance
      (population covariance); 0 with fewer than 2 inliers.
    """
    keep = jnp.asarray(weights) > 0
    n = jnp.sum(keep)
    safe_n = jnp.maximum(n, 1).astype(jnp.float32)
    xy = jnp.where(keep[:, None], jnp.asarray(points, jnp.float32)[:, :2], 0.0)
    mean = jnp.sum(xy, axis=0) / safe_n
    d = jnp.where(keep[:, None], xy - mean, 0.0)
    cov = d.T @ d / safe_n  # [2, 2]
    a, b, c = cov[0, 0], cov[0, 1], cov[1, 1]
    lam_min = 0.5 * (a + c) - jnp.sqrt(0.25 * (a - c) ** 2 + b * b)
    return jnp.where(n >= 2, jnp.sqrt(jnp.maximum(lam_min, 0.0)), 0.0)


def alignment_quality(t_ab, xyz_a, mask_a, xyz_b, mask_b, max_dist: float) -> tuple[float, float]:
    """Host step: how well cloud b lies on cloud a under ``t_ab`` (ICP's fitness and inlier RMSE).

    Args:
      t_ab: [4, 4] transform (x_a = T x_b).
      xyz_a, mask_a: [Na, 3] metres and [Na] bool (padded rows are dropped).
      xyz_b, mask_b: [Nb, 3] and [Nb] bool.
      max_dist: metres; a point of b whose nearest point of a is within this distance is an inlier.

    Returns:
      (fitness, rmse): the fraction of b's valid points that are inliers, in [0, 1], and the
      root-mean-square distance (metres) of the inliers to their nearest point of a (NaN when
      there is none); (0.0, nan) when either cloud is empty.
    """
    from scipy.spatial import cKDTree

    a = np.asarray(xyz_a, np.float64)[np.asarray(mask_a, bool)]
    b = np.asarray(xyz_b, np.float64)[np.asarray(mask_b, bool)]
    if a.shape[0] == 0 or b.shape[0] == 0:
        return 0.0, float("nan")
    t = np.asarray(t_ab, np.float64)
    d, _ = cKDTree(a).query(b @ t[:3, :3].T + t[:3, 3], k=1, distance_upper_bound=float(max_dist))
    hit = np.isfinite(d)
    if not hit.any():
        return 0.0, float("nan")
    return float(hit.mean()), float(np.sqrt(np.mean(d[hit] ** 2)))


def _apply(t, x):
    return x @ t[:3, :3].T + t[:3, 3]


def estimate_relative_transform(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, gcc_cfg: GCCConfig,
                                reg_cfg: RegistrationConfig = RegistrationConfig()):
    """T_ab (x_a = T_ab x_b) from the GCC's correspondences, weighted by inlier confidence.

    Args:
      xyz_a, feat_a, mask_a: cloud a, [Na, 3] float32 metres, [Na, C] float32, [Na] bool.
      xyz_b, feat_b, mask_b: cloud b, [Nb, 3], [Nb, C], [Nb].
      gcc_cfg: GCCConfig (static), as used for verification.
      reg_cfg: RegistrationConfig (static): inlier threshold / top fraction / re-weighting.

    Returns:
      T_ab: [4, 4] float32.
      weights: [num_corr] float32 final inlier weights of the correspondence slots (0 = outlier).
      num_inliers: [] int32, number of slots with weight > 0 (after re-weighting).
    """
    c = pair_correspondences(jnp.asarray(xyz_a, jnp.float32), feat_a, mask_a, jnp.asarray(xyz_b, jnp.float32),
                             feat_b, mask_b, gcc_cfg)
    return fit_transform(c.xyz_a, c.xyz_b, c.mask, c.eigenvector, reg_cfg)


def fit_transform(ca, cb, corr_mask, e, reg_cfg: RegistrationConfig = RegistrationConfig()):
    """T_ab from correspondences (x_a = T_ab x_b) weighted by eigenvector confidence.

    Args:
      ca: [K, 3] float32 points of a; cb: [K, 3] matched points of b (metres).
      corr_mask: [K] bool filled slots; e: [K] float32 leading eigenvector.
      reg_cfg: RegistrationConfig (static).

    Returns:
      (T_ab [4, 4] float32, weights [K] float32, num_inliers [] int32), as
      `estimate_relative_transform`.
    """
    w0 = inlier_weights(e, corr_mask, reg_cfg.inlier_threshold, reg_cfg.top_fraction)
    t = weighted_kabsch(cb, ca, w0)
    w = w0
    inv_d2 = 1.0 / (reg_cfg.reweight_dist * reg_cfg.reweight_dist)
    for _ in range(reg_cfg.reweight_iters):
        r2 = jnp.sum((_apply(t, cb) - ca) ** 2, axis=-1)
        w_new = w0 * jnp.maximum(0.0, 1.0 - r2 * inv_d2)
        # Keep the previous fit when re-weighting would leave fewer than 3 points (no rotation).
        enough = jnp.sum(w_new > 0) >= 3
        w = jnp.where(enough, w_new, w)
        t = jnp.where(enough, weighted_kabsch(cb, ca, w), t)
    return t, w, jnp.sum(w > 0).astype(jnp.int32)


def refine_icp(t_ab, xyz_a, mask_a, xyz_b, mask_b, max_dist: float = 1.0, max_iters: int = 30) -> np.ndarray:
    """Host step: point-to-point ICP (open3d) of cloud b onto cloud a, started from ``t_ab``.

    Args:
      t_ab: [4, 4] initial transform (x_a = T x_b).
      xyz_a, mask_a: [Na, 3] metres and [Na] bool (padded rows are dropped here).
      xyz_b, mask_b: [Nb, 3] and [Nb] bool.
      max_dist: metres, correspondence distance of ICP; max_iters: its iteration cap.

    Returns:
      [4, 4] float64 refined T_ab; the initial transform when either cloud has < 3 points.
    """
    import open3d as o3d

    a = np.asarray(xyz_a, np.float64)[np.asarray(mask_a, bool)]
    b = np.asarray(xyz_b, np.float64)[np.asarray(mask_b, bool)]
    t0 = np.asarray(t_ab, np.float64)
    if a.shape[0] < 3 or b.shape[0] < 3:
        return t0
    pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    res = o3d.pipelines.registration.registration_icp(
        pb, pa, float(max_dist), t0,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=int(max_iters)),
    )
    return np.asarray(res.transformation, np.float64)


def fitness_landscape(t_ab, xyz_a, mask_a, xyz_b, mask_b, search: float = 1.5, step: float = 0.25,
                      max_dist: float = 0.4, num_points: int = 256, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Host step: the fitness of cloud b on cloud a under ``t_ab`` shifted across the ground.

    Every shift on a grid of ``step`` metres within ``search`` metres (in a's x, y) is scored by
    the fraction of (a subsample of ``num_points`` of) b's points within ``max_dist`` of a point
    of a. A well-held alignment has one narrow peak; one along a road that looks the same along
    itself a ridge.

    Args:
      t_ab: [4, 4] transform (x_a = T x_b).
      xyz_a, mask_a: [Na, 3] metres, [Na] bool; xyz_b, mask_b: [Nb, 3], [Nb] bool.

    Returns:
      shifts [K, 2] metres, fitness [K] in [0, 1] (all zero when either cloud is empty).
    """
    from scipy.spatial import cKDTree

    g = np.arange(-np.floor(search / step), np.floor(search / step) + 1) * step
    gx, gy = np.meshgrid(g, g, indexing="ij")
    keep = np.hypot(gx, gy) <= search + 1e-9
    shifts = np.c_[gx[keep], gy[keep]]
    a = np.asarray(xyz_a, np.float64)[np.asarray(mask_a, bool)]
    b = np.asarray(xyz_b, np.float64)[np.asarray(mask_b, bool)]
    if a.shape[0] == 0 or b.shape[0] == 0:
        return shifts, np.zeros(shifts.shape[0])
    if b.shape[0] > num_points:
        b = b[np.random.default_rng(seed).choice(b.shape[0], num_points, replace=False)]
    t = np.asarray(t_ab, np.float64)
    bb = b @ t[:3, :3].T + t[:3, 3]
    off = np.c_[shifts, np.zeros(shifts.shape[0])]
    d, _ = cKDTree(a).query((bb[None] + off[:, None]).reshape(-1, 3), distance_upper_bound=float(max_dist))
    return shifts, np.isfinite(d).reshape(shifts.shape[0], -1).mean(axis=1)


def shift_covariance(shifts, fitness, kappa: float = 0.95) -> np.ndarray:
    """[2, 2] second moment (metres^2), about the best shift, of the shifts that score at least
    ``kappa`` x the best: how far the alignment can slide, and in which direction, at almost no
    cost in fitness. Args: shifts [K, 2], fitness [K] (`fitness_landscape`)."""
    s = np.asarray(shifts, np.float64)
    f = np.asarray(fitness, np.float64)
    if s.ndim != 2 or s.shape[1] != 2 or f.shape != (s.shape[0],) or s.shape[0] == 0:
        raise ValueError(f"shift_covariance: expected shifts [K, 2] and fitness [K], saw {s.shape} and {f.shape}")
    near = s[f >= kappa * f.max()] - s[int(np.argmax(f))]
    return near.T @ near / near.shape[0]


def grid_search(t_ab, xyz_a, mask_a, xyz_b, mask_b, search: float = 1.5, step: float = 0.25,
                search_deg: float = 2.0, yaw_step_deg: float = 0.5, max_dist: float = 0.4,
                num_points: int = 256, seed: int = 0) -> tuple[np.ndarray, float]:
    """Host step: the best horizontal pose of cloud b on cloud a near ``t_ab``, by exhaustive search.

    Every shift of `fitness_landscape` (``step`` metres, within ``search``) at every heading
    change of ``yaw_step_deg`` within ``search_deg`` (about b's origin) is scored by its fitness.
    Unlike ICP it cannot stop in the nearest local optimum: along a road whose structure repeats,
    ICP settles on the nearest repetition, the search on the best one within reach. Follow it
    with `refine_icp` for centimetres.

    Args:
      t_ab: [4, 4] transform to search around (x_a = T x_b).
      xyz_a, mask_a: [Na, 3] metres, [Na] bool; xyz_b, mask_b: [Nb, 3], [Nb] bool.

    Returns:
      (T [4, 4] float64 the best pose, its fitness); (t_ab, 0.0) when either cloud is empty.
    """
    t0 = np.asarray(t_ab, np.float64)
    if not np.any(mask_a) or not np.any(mask_b):
        return t0, 0.0
    best_fit, best = -1.0, t0
    for dyaw in np.deg2rad(np.arange(-search_deg, search_deg + 1e-9, yaw_step_deg)):
        c, s = np.cos(dyaw), np.sin(dyaw)
        t = t0.copy()
        t[:3, :3] = t0[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        shifts, fit = fitness_landscape(t, xyz_a, mask_a, xyz_b, mask_b, search, step, max_dist, num_points, seed)
        k = int(np.argmax(fit))
        if fit[k] > best_fit:
            best_fit, best = float(fit[k]), t.copy()
            best[:2, 3] += shifts[k]
    return best, best_fit


def fpfh_features(xyz, mask, radius: float = 2.5, normal_radius: float | None = None, max_nn: int = 64) -> np.ndarray:
    """Host step: FPFH descriptors (open3d), learned-feature-free local features for the GCC.

    Rotation-invariant histograms of the surface normals around each point: a way to match and
    register clouds without any trained model (e.g. to check a pipeline before training, or as
    the geometric fallback of a loop-closure index).

    Args:
      xyz: [N, 3] float32 metres; mask: [N] bool (padded rows get all-zero features).
      radius: metres, feature neighbourhood (about 5 voxels works well).
      normal_radius: metres, normal-estimation neighbourhood (default radius / 2).
      max_nn: neighbour cap of both searches.

    Returns:
      [N, 33] float32 features, L2-normalised per valid row, zero on padded rows.
    """
    import open3d as o3d

    x = np.asarray(xyz, np.float64)
    m = np.asarray(mask, bool)
    out = np.zeros((x.shape[0], 33), np.float32)
    pts = x[m]
    if pts.shape[0] < 5:
        return out
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    nr = radius / 2 if normal_radius is None else normal_radius
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(nr), max_nn=int(max_nn)))
    f = o3d.pipelines.registration.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    feat = np.asarray(f.data, np.float32).T
    feat /= np.maximum(np.linalg.norm(feat, axis=1, keepdims=True), 1e-12)
    out[m] = feat
    return out
