"""A streaming loop-closure index: add scans as they arrive, query for revisits, verify with the GCC,
and accept a closure only when it passes the guards a pose-graph back-end needs.

    scan [n, 3|4] --bundle's preprocessing--> xyz [N, 3] + mask --model--> g [D], l [N, C]
    add: store the scan and register it to the previous stored scan by ICP (the index's own
         odometry, T_prev_this, with the alignment's fitness and RMSE), unless no guard reads it
    query: L2 on g over the stored scans (excluding those within `time_window` seconds)
      -> top_k candidates -> one jitted, fixed-size call: GCC beta, SGV score, the relative
         transform T_query_candidate (weighted Kabsch on the GCC's inliers), the inlier count
         and the inliers' horizontal spread per candidate
      -> for candidates with beta >= the measuring floor: ICP refinement (``icp=True``) and
         the alignment's fitness and inlier RMSE
      -> every candidate is recorded; `decide` turns the records into loop closures

A candidate becomes a loop closure when beta >= beta_threshold and it passes every guard of
`GuardConfig` (each measured on the candidate, thresholds in the config, each switched off by
None):

  * ICP fitness >= min_fitness and inlier RMSE <= max_rmse (after refinement when icp=True;
    of the GCC's own transform otherwise), at the distance icp_max_dist, both relative to the
    median fitness and RMSE of the index's own odometry by default (a closure must align
    nearly as well as consecutive scans of the run do; what that is depends on the sensor);
  * at least min_inliers GCC correspondences support the transform, spread at least
    min_spread metres across the ground (`registration.inlier_spread`);
  * support: at least min_support closures of other queries within support_window seconds,
    to candidates within 2 x support_window seconds of this one, agree with its transform
    through the index's odometry (a true revisit is a run of consecutive closures with
    consistent transforms; an isolated match is not trusted), at least min_support_fraction
    of the neighbours linked by odometry, and spanning with the query at least
    min_support_span seconds. A closure can be confirmed by a later query, so
    `loop_closures()` may grow for scans already past;
  * optionally (``ratio``) no candidate of another place (more than time_window seconds from
    this candidate) aligns nearly as well: its fitness must stay below ratio x this one's.

`decide` is a pure function of the records, the odometry and the configs: no pose, no ground
truth, nothing else reaches a decision (evaluation against poses lives in `closure_eval`, which
this module never imports). Re-deciding with other thresholds needs no new measurement.

Shapes are fixed everywhere a compilation happens: raw scans of any size are padded to the
preprocessing capacity on the host, the model always sees [1, N, 3], and the candidate list is
padded to `top_k` rows (padding rows are masked out of the result), so a stream of scans of
different sizes compiles each program once.

Storage is host memory in growable arrays (capacity doubles when full, so appends are amortised
O(1)). Per stored scan: D*4 (descriptor) + N*(3*4 + C*4 + 1) (xyz, local features, mask) + 8
(timestamp) + 145 (odometry step, 4x4 float64, its flag, its fitness and RMSE) bytes;
`LoopClosureIndex.bytes_per_scan` gives the number for an index (the demo model, N = 1024,
C = 16, D = 256: 80,025 bytes, so about 80 MB per thousand scans). The records add top_k
small rows per query.

Local features: "model" uses the bundle's local decoder (what the GCC was trained on);
"fpfh" uses FPFH histograms computed on the host (`registration.fpfh_features`), which need no
training and register well where the learned features are not yet good. Beta is only as good
as the classifier: an untrained GCC gives beta near 0.5 for every pair, so train it on a
labelled source first (the main job does).

`save(dir)` / `LoopClosureIndex.load(dir)` write and read the arrays (npz) plus a JSON that
refers to the bundle (by path when it has one; an in-memory bundle is saved inside dir) and
holds every setting, the guards' thresholds included.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax import atomic
from geoadapt_jax import gcc as gcc_lib
from geoadapt_jax.checkpoints import Bundle, load_bundle, save_bundle
from geoadapt_jax.data.preprocess import preprocess_scan
from geoadapt_jax.models import embed
from geoadapt_jax.registration import (RegistrationConfig, alignment_quality, fit_transform, fitness_landscape,
                                       fpfh_features, grid_search, inlier_spread, refine_icp, shift_covariance)

__all__ = [
    "Candidate",
    "Decision",
    "GUARD_NAMES",
    "GuardConfig",
    "LoopClosure",
    "LoopClosureIndex",
    "Odometry",
    "best_per_query",
    "closure_covariance",
    "decide",
    "measure_candidates",
    "pair_reasons",
    "search_closures",
    "translation_information",
    "verify_candidates",
    "write_g2o",
]

_FORMAT = "geoadapt_loop_closure_index/2"
GUARD_NAMES = ("inliers", "spread", "fitness", "rmse", "ratio", "support")
_READABLE = ("geoadapt_loop_closure_index/1", _FORMAT)


@dataclasses.dataclass(frozen=True)
class GuardConfig:
    """Thresholds of the checks a candidate must pass, beyond beta >= beta_threshold, to be a
    loop closure (see the module docstring). None switches a check off; `GuardConfig.off()`
    switches all of them off (beta alone decides).

    min_fitness: ICP's fitness, the fraction of the candidate's points within icp_max_dist of a
      query point after alignment; with ``relative``, as a fraction of the odometry's typical
      fitness (below).
    max_rmse: the root-mean-square distance of those points (metres); with ``relative``, as a
      multiple of the odometry's typical RMSE.
    relative: measure fitness and RMSE against the index's own odometry: the median fitness and
      RMSE of its consecutive-scan registrations (no pose read). What a good alignment scores
      depends on the sensor, the scene and the sampling (1,024 points of a KITTI BEV image align
      to 0.92, of a VLP-16 forest scan to 0.51), so a closure is asked to align nearly as well as
      consecutive scans of the same run do. False: the thresholds are absolute.
    min_inliers: GCC correspondences with non-zero weight in the transform's final fit.
    min_spread: metres, spread of those inliers across the ground (minor-axis std of x-y).
    min_support: agreeing closures of other queries needed (0 or None: no consistency check).
    min_support_fraction: and at least this fraction of the neighbour closures linked to it by
      odometry must agree (a true revisit's neighbours agree; a query sliding along a featureless
      road matches neighbours whose candidates do not move with it).
    support_window: seconds; supporting queries lie within this time of the query, their
      candidates within twice this time of the candidate.
    min_support_span: seconds, or None (off): the query and its agreeing neighbours' queries
      must span at least this time. A true revisit is a run of consecutive closures, and a run
      is measured in time whatever the scan rate, where a count of agreeing neighbours means
      something else at 10 Hz (KITTI) than at a scan every 1.5 s (the simulated forest).
    support_t: metres, translation residual allowed around the loop query -> candidate ->
      neighbour candidate -> neighbour query, plus support_t_per_m per metre of odometry on it.
    support_r_deg: degrees, rotation residual allowed around that loop.
    support_planar: compare the loop's horizontal translation (x, y) and heading (yaw) only:
      the height and tilt of scan-to-scan odometry drift fastest (on 2.5D clouds they are not
      observed at all) and are left to the alignment guards. False: the full SE(3) residual.
    ratio: None, or in (0, 1]: reject when a candidate of another place (more than time_window
      from this candidate) has fitness > ratio x this candidate's.
    odom_max_gap: seconds; consecutive scans further apart are not chained by odometry.
    odom_min_fitness: an odometry step aligning fewer of the new scan's points is not chained.
    odom_coarse_dist: metres, ICP distance of the first odometry round (the second uses
      icp_max_dist).
    """

    min_fitness: float | None = 0.8
    max_rmse: float | None = 1.1
    relative: bool = True
    min_inliers: int | None = 12
    min_spread: float | None = 1.5
    min_support: int | None = 1
    min_support_fraction: float = 0.3
    support_window: float = 3.0
    min_support_span: float | None = 0.5
    support_t: float = 1.0
    support_t_per_m: float = 0.03
    support_r_deg: float = 3.0
    support_planar: bool = True
    ratio: float | None = None
    odom_max_gap: float = 2.0
    odom_min_fitness: float = 0.3
    odom_coarse_dist: float = 3.0

    def __post_init__(self):
        bad = []
        if self.min_fitness is not None and not 0.0 <= self.min_fitness <= 1.0:
            bad.append(f"min_fitness {self.min_fitness} (expected within [0, 1], relative or not)")
        if self.max_rmse is not None and not self.max_rmse > 0:
            bad.append(f"max_rmse {self.max_rmse} (expected > 0 m)")
        if self.min_inliers is not None and self.min_inliers < 0:
            bad.append(f"min_inliers {self.min_inliers} (expected >= 0)")
        if self.min_spread is not None and self.min_spread < 0:
            bad.append(f"min_spread {self.min_spread} (expected >= 0 m)")
        if self.min_support is not None and self.min_support < 0:
            bad.append(f"min_support {self.min_support} (expected >= 0)")
        if self.ratio is not None and not 0.0 < self.ratio <= 1.0:
            bad.append(f"ratio {self.ratio} (expected within (0, 1])")
        if self.min_support_span is not None and not 0.0 <= self.min_support_span <= 2.0 * self.support_window:
            bad.append(f"min_support_span {self.min_support_span} (expected within [0, 2 x support_window "
                       f"= {2.0 * self.support_window}] s)")
        for name in ("support_window", "support_t", "support_r_deg", "odom_max_gap", "odom_coarse_dist"):
            if not getattr(self, name) > 0:
                bad.append(f"{name} {getattr(self, name)} (expected > 0)")
        if not 0.0 <= self.min_support_fraction <= 1.0:
            bad.append(f"min_support_fraction {self.min_support_fraction} (expected within [0, 1])")
        if self.support_t_per_m < 0 or not 0.0 <= self.odom_min_fitness <= 1.0:
            bad.append(f"support_t_per_m {self.support_t_per_m} / odom_min_fitness {self.odom_min_fitness} "
                       "(expected >= 0 / within [0, 1])")
        if bad:
            raise ValueError("GuardConfig: " + "; ".join(bad))

    @classmethod
    def off(cls) -> "GuardConfig":
        """Every guard off: a candidate with beta >= beta_threshold is a closure."""
        return cls(min_fitness=None, max_rmse=None, min_inliers=None, min_spread=None, min_support=None, ratio=None)

    @property
    def consistency(self) -> bool:
        """Whether the support check is on."""
        return bool(self.min_support)

    @property
    def needs_odometry(self) -> bool:
        """Whether a decision reads the index's odometry (support, or relative fitness/RMSE)."""
        return self.consistency or (self.relative and (self.min_fitness is not None or self.max_rmse is not None))


class Candidate(NamedTuple):
    """One verified candidate of a query.

    id: stored scan id; timestamp: its time (s); l2: descriptor distance to the query;
    beta: GCC pair likelihood in (0, 1); sgv: spectral score e^T M e / K of the GCC's
    correspondences (SGV's score, with the GCC's d_thr); T_query_candidate: [4, 4] float64,
    x_query = T @ x_candidate (ICP-refined when the index refines and beta >= its measuring
    floor); num_inliers: correspondences with non-zero inlier weight; inlier_spread: metres,
    their spread across the ground; fitness, rmse: the alignment's ICP fitness and inlier RMSE
    (metres), NaN when beta is below the measuring floor; reason: "" when the candidate passes
    the per-pair guards at beta_threshold, else why not (support is decided later, by `decide`).
    """

    id: int
    timestamp: float
    l2: float
    beta: float
    sgv: float
    T_query_candidate: np.ndarray
    num_inliers: int
    inlier_spread: float = float("nan")
    fitness: float = float("nan")
    rmse: float = float("nan")
    reason: str = ""


class LoopClosure(NamedTuple):
    """A constraint between scan `query_id` (newer) and `candidate_id` (older): a record of one
    verified candidate, and an accepted closure when `decide` keeps it.

    T_query_candidate: [4, 4] float64 relative pose (pose of the candidate in the query's frame).
    beta, sgv, num_inliers, l2: as `Candidate`; inlier_spread, fitness, rmse: as `Candidate`;
    support: agreeing closures of neighbouring queries (set by `decide`; 0 in raw records).
    """

    query_id: int
    candidate_id: int
    query_timestamp: float
    candidate_timestamp: float
    T_query_candidate: np.ndarray
    beta: float
    sgv: float
    num_inliers: int
    l2: float
    inlier_spread: float = float("nan")
    fitness: float = float("nan")
    rmse: float = float("nan")
    support: int = 0


class Decision(NamedTuple):
    """`decide`'s verdict on one record with beta >= beta_threshold.

    closure: the record (its `support` filled in); accepted: bool; reason: "" when accepted,
    else every check it failed, "; "-separated (e.g. "icp fitness 0.31 < 0.5"); failed: the
    names of those checks, from GUARD_NAMES.
    """

    closure: LoopClosure
    accepted: bool
    reason: str
    failed: tuple = ()


class Odometry(NamedTuple):
    """The index's own odometry: consecutive stored scans registered by ICP (no poses read).

    T_prev_this: [S, 4, 4] float64, pose of scan i in scan i-1's frame (row 0 unused).
    ok: [S] bool, whether step i links scan i to scan i-1 (False for scan 0, time gaps, failed
      registrations and scans stored without odometry).
    quality: [S, 2] float64 or None: fitness and RMSE (metres) of step i's alignment at the
      index's icp_max_dist (NaN where none was computed).
    """

    T_prev_this: np.ndarray
    ok: np.ndarray
    quality: np.ndarray | None = None

    def reference(self) -> tuple[float, float]:
        """(median fitness, median RMSE) of the chained steps: what a good alignment scores on
        this sensor and scene; (nan, nan) when no step has both."""
        if self.quality is None:
            return float("nan"), float("nan")
        return _quality_reference(self.ok, self.quality)

    def chain(self):
        """Cumulative odometry -> (poses [S, 4, 4] in each chained segment's first frame,
        segment id [S] int64, path length [S] metres from the segment start)."""
        s = self.ok.shape[0]
        poses = np.tile(np.eye(4), (s, 1, 1))
        seg = np.zeros(s, np.int64)
        path = np.zeros(s, np.float64)
        for i in range(1, s):
            if self.ok[i]:
                poses[i] = poses[i - 1] @ self.T_prev_this[i]
                seg[i] = seg[i - 1]
                path[i] = path[i - 1] + float(np.linalg.norm(self.T_prev_this[i][:3, 3]))
            else:
                seg[i] = seg[i - 1] + 1
        return poses, seg, path


def _quality_reference(ok, quality) -> tuple[float, float]:
    q = np.asarray(quality, np.float64)[np.asarray(ok, bool)]
    q = q[np.isfinite(q).all(axis=1)]
    if q.shape[0] == 0:
        return float("nan"), float("nan")
    return float(np.median(q[:, 0])), float(np.median(q[:, 1]))


# ----------------------------------------------------------------------------- verification (jitted)
def _verify(gcc_params, q_xyz, q_feat, q_mask, c_xyz, c_feat, c_mask, c_valid, gcc_cfg, reg_cfg):
    # The GCC's own fast path (gcc.verify: the query's kept rows, lengths and feature matching
    # are shared by all K candidates) returns the correspondences and their eigenvector; the
    # transform is fitted on those, as `geoadapt_jax.testing.verify_candidates_reference` does on
    # its own.
    v = gcc_lib.verify(q_xyz, q_feat, q_mask, c_xyz, c_feat, c_mask, gcc_params, c_valid, config=gcc_cfg,
                       with_inliers=True)
    inl = v.inliers
    qx = jnp.where(jnp.asarray(q_mask, bool)[:, None], jnp.asarray(q_xyz, jnp.float32), 0.0)
    cx = jnp.where(jnp.asarray(c_mask, bool)[..., None], jnp.asarray(c_xyz, jnp.float32), 0.0)
    ca = qx[inl.rows_query]  # [K, num_corr, 3]
    cb = jnp.take_along_axis(cx, inl.rows_candidate[..., None], axis=1)

    def fit(a, b, m, e):
        t, w, n_in = fit_transform(a, b, m, e, reg_cfg)
        return t, n_in, inlier_spread(a, w)

    t, n_in, spread = jax.vmap(fit)(ca, cb, inl.mask, inl.weights)
    return v.betas, v.scores, t, n_in, spread


@functools.partial(jax.jit, static_argnames=("gcc_cfg", "reg_cfg"))
def verify_candidates(gcc_params, q_xyz, q_feat, q_mask, c_xyz, c_feat, c_mask, c_valid=None, *, gcc_cfg, reg_cfg):
    """GCC verification and registration of one query against K candidates (one compilation
    per K, N, C and configs).

    Args:
      gcc_params: GCC parameters; gcc_cfg: GCCConfig; reg_cfg: RegistrationConfig (static).
      q_xyz: [N, 3] float32 metres; q_feat: [N, C] float32; q_mask: [N] bool (the query).
      c_xyz: [K, N, 3]; c_feat: [K, N, C]; c_mask: [K, N] (the candidates).
      c_valid: [K] bool or None: real candidates (padding slots are left out of the anchor
        context of GCCConfig.context="anchor"; their results are meaningless).

    Returns:
      beta [K] float32, sgv [K] float32, T [K, 4, 4] float32 (x_query = T x_candidate),
      num_inliers [K] int32.
    """
    return _verify(gcc_params, q_xyz, q_feat, q_mask, c_xyz, c_feat, c_mask, c_valid, gcc_cfg, reg_cfg)[:4]


@functools.partial(jax.jit, static_argnames=("gcc_cfg", "reg_cfg"))
def measure_candidates(gcc_params, q_xyz, q_feat, q_mask, c_xyz, c_feat, c_mask, c_valid=None, *, gcc_cfg, reg_cfg):
    """`verify_candidates` plus the inliers' spread: what the index measures per candidate.

    Returns:
      beta [K], sgv [K], T [K, 4, 4], num_inliers [K] int32, inlier_spread [K] float32 metres
      (`registration.inlier_spread` of the query-side inlier points).
    """
    return _verify(gcc_params, q_xyz, q_feat, q_mask, c_xyz, c_feat, c_mask, c_valid, gcc_cfg, reg_cfg)


# ----------------------------------------------------------------------------- decisions (pure, host)
def _rot_deg(r):
    """[..., 3, 3] rotations -> [...] angle in degrees."""
    tr = np.trace(r, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def pair_reasons(c: LoopClosure, guards: GuardConfig, reference: tuple[float, float] = (1.0, 1.0)) -> list[tuple[str, str]]:
    """Per-pair guards failed by one record -> [(guard name, reason)] (empty: it passes them).

    reference: (fitness, RMSE) the relative thresholds multiply (`Odometry.reference`); ignored
    when guards.relative is False. A guard whose measurement or reference is missing (NaN) fails.
    """
    out = []
    if guards.min_inliers is not None and not c.num_inliers >= guards.min_inliers:
        out.append(("inliers", f"inliers {c.num_inliers} < {guards.min_inliers}"))
    if guards.min_spread is not None and not c.inlier_spread >= guards.min_spread:
        out.append(("spread", f"inlier spread {c.inlier_spread:.2f} m < {guards.min_spread} m"))
    rf, rr = reference if guards.relative else (1.0, 1.0)
    if guards.min_fitness is not None:
        thr = guards.min_fitness * rf
        of = f" ({guards.min_fitness} x odometry's {rf:.3f})" if guards.relative else ""
        if np.isnan(c.fitness):
            out.append(("fitness", "icp fitness not measured"))
        elif not c.fitness >= thr:
            out.append(("fitness", f"icp fitness {c.fitness:.3f} < {thr:.3f}{of}"))
    if guards.max_rmse is not None:
        thr = guards.max_rmse * rr
        of = f" ({guards.max_rmse} x odometry's {rr:.3f} m)" if guards.relative else ""
        if np.isnan(c.rmse):
            out.append(("rmse", "icp rmse not measured"))
        elif not c.rmse <= thr:
            out.append(("rmse", f"icp rmse {c.rmse:.3f} m > {thr:.3f} m{of}"))
    return out


def _ratio_reasons(recs: Sequence[LoopClosure], cand: np.ndarray, keep: np.ndarray, ratio: float,
                   time_window: float) -> dict[int, str]:
    """For the kept records: a candidate of the same query at another place (also at or above
    beta_threshold, so that the measuring floor cannot change a decision) aligning nearly as well."""
    out: dict[int, str] = {}
    by_query: dict[int, list[int]] = {}
    for i in np.flatnonzero(cand):
        by_query.setdefault(recs[i].query_id, []).append(int(i))
    for i in np.flatnonzero(keep):
        a = recs[i]
        rivals = [recs[j].fitness for j in by_query[a.query_id]
                  if j != i and abs(recs[j].candidate_timestamp - a.candidate_timestamp) > time_window
                  and np.isfinite(recs[j].fitness)]
        if rivals and max(rivals) > ratio * a.fitness:
            out[int(i)] = f"runner-up of another place fits {max(rivals):.3f} > {ratio} x {a.fitness:.3f}"
    return out


def _support(recs: Sequence[LoopClosure], keep: np.ndarray, odometry: Odometry, guards: GuardConfig):
    """Agreeing neighbours of each kept record -> (support [R] int, linked [R] int: neighbours
    linked by odometry, detail [R] str: why the record is not supported, "" when it is)."""
    n = len(recs)
    support = np.zeros(n, np.int64)
    linked_out = np.zeros(n, np.int64)
    detail = [""] * n
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return support, linked_out, detail
    poses, seg, path = odometry.chain()
    q = np.array([recs[i].query_id for i in idx])
    c = np.array([recs[i].candidate_id for i in idx])
    tq = np.array([recs[i].query_timestamp for i in idx])
    tc = np.array([recs[i].candidate_timestamp for i in idx])
    t = np.stack([np.asarray(recs[i].T_query_candidate, np.float64) for i in idx])
    order = np.argsort(tq, kind="stable")
    lo = np.searchsorted(tq[order], tq - guards.support_window, side="left")
    hi = np.searchsorted(tq[order], tq + guards.support_window, side="right")
    a_list, b_list = [], []
    for k in range(idx.size):
        nb = order[lo[k]:hi[k]]
        nb = nb[(q[nb] != q[k]) & (np.abs(tc[nb] - tc[k]) <= 2.0 * guards.support_window)]
        a_list.append(np.full(nb.size, k))
        b_list.append(nb)
    a, b = np.concatenate(a_list), np.concatenate(b_list)
    near = np.bincount(a, minlength=idx.size)
    chained = (seg[q[a]] == seg[q[b]]) & (seg[c[a]] == seg[c[b]])
    a, b = a[chained], b[chained]
    linked = np.bincount(a, minlength=idx.size)
    best = np.full((idx.size, 2), np.inf)
    if a.size:
        inv = np.linalg.inv
        t_qq = inv(poses[q[a]]) @ poses[q[b]]
        t_cc = inv(poses[c[a]]) @ poses[c[b]]
        e = inv(t_qq @ t[b]) @ t[a] @ t_cc
        if guards.support_planar:
            err_t = np.linalg.norm(e[:, :2, 3], axis=1)
            err_r = np.abs(np.degrees(np.arctan2(e[:, 1, 0], e[:, 0, 0])))
        else:
            err_t = np.linalg.norm(e[:, :3, 3], axis=1)
            err_r = _rot_deg(e[:, :3, :3])
        tol_t = guards.support_t + guards.support_t_per_m * (np.abs(path[q[b]] - path[q[a]]) + np.abs(path[c[b]] - path[c[a]]))
        agree = (err_t <= tol_t) & (err_r <= guards.support_r_deg)
        support_k = np.bincount(a[agree], minlength=idx.size)
        # Time spanned by each record's query and its agreeing neighbours' queries.
        t_lo, t_hi = tq.copy(), tq.copy()
        np.minimum.at(t_lo, a[agree], tq[b[agree]])
        np.maximum.at(t_hi, a[agree], tq[b[agree]])
        span = t_hi - t_lo
        # The closest neighbour of each record (smallest normalised residual), for the reason text.
        score = err_t / tol_t + err_r / guards.support_r_deg
        o = np.lexsort((score, a))
        first = o[np.r_[True, a[o][1:] != a[o][:-1]]]
        best[a[first]] = np.stack([err_t[first], err_r[first]], axis=1)
    else:
        support_k = np.zeros(idx.size, np.int64)
        span = np.zeros(idx.size)
    min_span = guards.min_support_span
    for k, i in enumerate(idx):
        support[i], linked_out[i] = support_k[k], linked[k]
        enough = support_k[k] >= guards.min_support and support_k[k] >= guards.min_support_fraction * linked[k]
        if enough and min_span is not None and span[k] < min_span:
            detail[i] = (f"{support_k[k]} agreeing neighbour closure(s) span {span[k]:.2f} s with the query, "
                         f"at least {min_span} s needed")
        elif not enough:
            if near[k] == 0:
                detail[i] = f"no neighbour closure within {guards.support_window} s"
            elif linked[k] == 0:
                detail[i] = f"{near[k]} neighbour closure(s), none linked by odometry"
            else:
                detail[i] = (f"{support_k[k]} of {linked[k]} neighbour closure(s) agree, at least {guards.min_support} and "
                             f"{guards.min_support_fraction:.0%} needed (closest {best[k, 0]:.2f} m / {best[k, 1]:.2f} deg)")
    return support, linked_out, detail


def decide(records: Sequence[LoopClosure], beta_threshold: float, guards: GuardConfig, odometry: Odometry | None = None,
           time_window: float = 30.0) -> list[Decision]:
    """The loop closures among verified candidates: a pure function of what the index measured.

    Args:
      records: every verified candidate (`LoopClosure` rows as the index records them).
      beta_threshold: a record below it is not a candidate closure and gets no Decision.
      guards: GuardConfig. Support is counted among the records that pass beta and the
        per-pair guards (fitness, RMSE, inliers, spread, ratio).
      odometry: the index's Odometry, required when guards.needs_odometry (support, or fitness
        and RMSE relative to the odometry's).
      time_window: seconds, what "another place" means for the ratio test.

    Returns:
      one Decision per record with beta >= beta_threshold, in record order.
    """
    recs = list(records)
    if guards.needs_odometry and odometry is None:
        raise ValueError("decide: these guards read the index's odometry (support, relative fitness/RMSE); pass it, "
                         "or use GuardConfig(min_support=None, relative=False)")
    ref = odometry.reference() if odometry is not None else (float("nan"), float("nan"))
    cand = np.array([r.beta >= beta_threshold for r in recs], bool)
    failed = [pair_reasons(r, guards, ref) if cand[i] else [] for i, r in enumerate(recs)]
    keep = cand & np.array([not x for x in failed], bool)
    if guards.ratio is not None:
        for i, why in _ratio_reasons(recs, cand, keep, guards.ratio, time_window).items():
            failed[i].append(("ratio", why))
            keep[i] = False
    support = np.zeros(len(recs), np.int64)
    if guards.consistency:
        support, _, detail = _support(recs, keep, odometry, guards)
        for i in np.flatnonzero(keep):
            if detail[i]:
                failed[i].append(("support", f"support: {detail[i]}"))
    return [Decision(r._replace(support=int(support[i])), not failed[i], "; ".join(w for _, w in failed[i]),
                     tuple(g for g, _ in failed[i]))
            for i, r in enumerate(recs) if cand[i]]


def best_per_query(closures: Sequence[LoopClosure]) -> list[LoopClosure]:
    """The highest-beta closure of each query scan (ties: the first), sorted by query id."""
    best: dict[int, LoopClosure] = {}
    for c in closures:
        if c.query_id not in best or c.beta > best[c.query_id].beta:
            best[c.query_id] = c
    return sorted(best.values(), key=lambda c: c.query_id)


def search_closures(index: "LoopClosureIndex", closures: Sequence[LoopClosure], search: float = 1.5,
                    search_deg: float = 2.0, step: float = 0.2, num_points: int = 512,
                    progress=None) -> list[LoopClosure]:
    """Re-align decided closures: a search around each transform on the two stored clouds, then ICP.

    For roads whose structure repeats or barely changes along them, where ICP from the GCC's
    transform can settle a repetition away: `registration.grid_search` within ``search`` metres
    and ``search_deg`` degrees (fitness at one voxel of the bundle, ``num_points`` of the
    candidate's points), then `registration.refine_icp` at the index's icp_max_dist. Changes the
    transforms only, never which closures there are; fitness and rmse are re-measured for the new
    transform. No poses are read.

    Args:
      index: the index whose stored clouds the closures join.
      closures: decided closures (e.g. `best_per_query` of the accepted ones).
      progress: optional callable(done, total).

    Returns:
      the closures, in order, with T_query_candidate, fitness and rmse replaced.
    """
    if not (np.isfinite(search) and search > 0 and np.isfinite(search_deg) and search_deg >= 0 and step > 0):
        raise ValueError(f"search_closures: expected search > 0 m, search_deg >= 0, step > 0; saw {search}, {search_deg}, {step}")
    vox = float(index.bundle.preprocess_cfg.voxel_size)
    out = []
    for n, c in enumerate(closures):
        xa, ma = index.stored_cloud(c.query_id)
        xb, mb = index.stored_cloud(c.candidate_id)
        t, _ = grid_search(c.T_query_candidate, xa, ma, xb, mb, search=search, step=step, search_deg=search_deg,
                           max_dist=vox, num_points=num_points, seed=int(c.query_id))
        t = refine_icp(t, xa, ma, xb, mb, index.icp_max_dist)
        fit, rmse = alignment_quality(t, xa, ma, xb, mb, index.icp_max_dist)
        out.append(c._replace(T_query_candidate=t, fitness=fit, rmse=rmse))
        if progress is not None:
            progress(n + 1, len(closures))
    return out


def closure_covariance(index: "LoopClosureIndex", closures: Sequence[LoopClosure], search: float = 2.0,
                       step: float = 0.2, kappa: float = 0.95, num_points: int = 512) -> np.ndarray:
    """How far each closure can slide across the ground at almost no cost: [C, 2, 2] metres^2.

    `registration.fitness_landscape` around the closure's transform on the two stored clouds
    (fitness at one voxel of the bundle, shifts within ``search`` m on a ``step`` m grid), and
    `registration.shift_covariance` of the shifts within ``kappa`` of the best, in the query's
    x, y. On a road whose clouds look the same along it the covariance is long along the road;
    `write_g2o(translation_cov=...)` turns it into the edge's information. No poses are read.
    """
    vox = float(index.bundle.preprocess_cfg.voxel_size)
    out = np.zeros((len(closures), 2, 2))
    for n, c in enumerate(closures):
        xa, ma = index.stored_cloud(c.query_id)
        xb, mb = index.stored_cloud(c.candidate_id)
        shifts, fit = fitness_landscape(c.T_query_candidate, xa, ma, xb, mb, search=search, step=step, max_dist=vox,
                                        num_points=num_points, seed=int(c.query_id))
        out[n] = shift_covariance(shifts, fit, kappa) if fit.max() > 0 else np.eye(2) * search ** 2
    return out


# ----------------------------------------------------------------------------- storage
class _Store:
    """Growable host arrays (capacity doubles when full)."""

    _FIELDS = ("desc", "xyz", "feat", "mask", "timestamps", "odom", "odom_ok", "odom_q")

    def __init__(self, n: int, c: int, d: int, capacity: int = 64):
        self.size = 0
        cap = max(1, int(capacity))
        self.desc = np.zeros((cap, d), np.float32)
        self.xyz = np.zeros((cap, n, 3), np.float32)
        self.feat = np.zeros((cap, n, c), np.float32)
        self.mask = np.zeros((cap, n), bool)
        self.timestamps = np.zeros((cap,), np.float64)
        self.odom = np.tile(np.eye(4), (cap, 1, 1))
        self.odom_ok = np.zeros((cap,), bool)
        self.odom_q = np.full((cap, 2), np.nan)

    @property
    def capacity(self) -> int:
        return self.desc.shape[0]

    def _grow(self, need: int):
        cap = self.capacity
        while cap < need:
            cap *= 2
        for name in self._FIELDS:
            old = getattr(self, name)
            new = np.zeros((cap,) + old.shape[1:], old.dtype)
            new[: self.size] = old[: self.size]
            setattr(self, name, new)

    def append(self, desc, xyz, feat, mask, timestamps, odom=None, odom_ok=None, odom_q=None) -> np.ndarray:
        k = np.asarray(desc).shape[0]
        if self.size + k > self.capacity:
            self._grow(self.size + k)
        s = slice(self.size, self.size + k)
        self.desc[s], self.xyz[s], self.feat[s], self.mask[s], self.timestamps[s] = desc, xyz, feat, mask, timestamps
        self.odom[s] = np.eye(4) if odom is None else odom
        self.odom_ok[s] = False if odom_ok is None else odom_ok
        self.odom_q[s] = np.nan if odom_q is None else odom_q
        ids = np.arange(self.size, self.size + k)
        self.size += k
        return ids


def _as_bundle(model) -> Bundle:
    if isinstance(model, Bundle):
        return model
    if isinstance(model, (tuple, list)) and len(model) == 5:
        params, model_cfg, pre_cfg, gcc_params, gcc_cfg = model
        return Bundle(model_cfg, pre_cfg, params, gcc_cfg, gcc_params, {})
    raise TypeError(
        "LoopClosureIndex: expected a checkpoints.Bundle or a tuple (params, model_cfg, preprocess_cfg, "
        f"gcc_params, gcc_cfg), got {type(model).__name__}"
    )


_REC_FIELDS = ("inlier_spread", "fitness", "rmse")


class LoopClosureIndex:
    """Streaming place-recognition index with GCC verification and guarded closures (see the
    module docstring).

    Args:
      model: a `checkpoints.Bundle`, or (params, model_cfg, preprocess_cfg, gcc_params, gcc_cfg).
        Without a GCC in the bundle pass `gcc=(GCCConfig, params)`.
      time_window: seconds; stored scans within this time of the query are never candidates
        (they are the same place because the robot has not moved far yet).
      top_k: candidates retrieved by L2 and verified per query (fixed: one compilation).
      beta_threshold: a candidate needs beta >= threshold (and the guards) to be a closure. With
        the guards on, beta picks the candidates worth checking and the guards decide; 0.7 is
        where they keep every measured run free of false closures (docs/own_data.md). With
        `GuardConfig.off()` beta alone decides: use 0.95 (the paper's positive threshold).
      features: "model" (the bundle's local features) or "fpfh" (host FPFH, no training needed).
      fpfh_radius: metres (default 12 voxels of the preprocessing).
      gcc: optional (GCCConfig, params) replacing the bundle's classifier.
      registration: RegistrationConfig of the relative transforms.
      icp: refine the transforms of candidates at or above the measuring floor with open3d
        point-to-point ICP on the padded clouds.
      icp_max_dist: metres (default 2 voxels, at least 0.5 m): ICP's correspondence distance and
        the inlier distance of the fitness and RMSE guards.
      guards: GuardConfig (default: every guard on; `GuardConfig.off()`: beta alone).
      measure_floor: candidates with beta at or above it get ICP and fitness/RMSE (default:
        beta_threshold); a lower floor costs time and lets `decide` replay lower thresholds
        (a precision-recall curve), never changes a decision at beta_threshold.
      seed: preprocessing of scan i uses fold_in(key(seed), i).
      initial_capacity: rows allocated before the first doubling.
    """

    def __init__(self, model, time_window: float = 30.0, top_k: int = 20, beta_threshold: float = 0.7, *,
                 features: str = "model", fpfh_radius: float | None = None, gcc=None,
                 registration: RegistrationConfig = RegistrationConfig(), icp: bool = False,
                 icp_max_dist: float | None = None, guards: GuardConfig = GuardConfig(),
                 measure_floor: float | None = None, seed: int = 0, initial_capacity: int = 64):
        self.bundle = _as_bundle(model)
        if gcc is not None:
            self.gcc_cfg, self.gcc_params = gcc
        else:
            self.gcc_cfg, self.gcc_params = self.bundle.gcc_cfg, self.bundle.gcc_params
        if self.gcc_cfg is None or self.gcc_params is None:
            raise ValueError(
                "LoopClosureIndex: the bundle has no GCC (classifier) and none was given; train one on a "
                "labelled source (train.run_gcc_training) or pass gcc=(GCCConfig, params)"
            )
        if features not in ("model", "fpfh"):
            raise ValueError(f"LoopClosureIndex: features must be 'model' or 'fpfh', got {features!r}")
        if top_k < 1 or time_window < 0:
            raise ValueError(f"LoopClosureIndex: need top_k >= 1 and time_window >= 0, got {top_k}, {time_window}")
        if not isinstance(guards, GuardConfig):
            raise TypeError(f"LoopClosureIndex: guards must be a GuardConfig, got {type(guards).__name__}")
        self.time_window, self.top_k, self.beta_threshold = float(time_window), int(top_k), float(beta_threshold)
        self.features, self.registration, self.icp, self.seed = features, registration, bool(icp), int(seed)
        self.guards = guards
        self.measure_floor = self.beta_threshold if measure_floor is None else min(float(measure_floor), self.beta_threshold)
        vox = self.bundle.preprocess_cfg.voxel_size or 0.25
        self.fpfh_radius = float(fpfh_radius) if fpfh_radius is not None else 12.0 * vox
        self.icp_max_dist = float(icp_max_dist) if icp_max_dist is not None else max(0.5, 2.0 * vox)
        mc = self.bundle.model_cfg
        c = mc.local_dim if features == "model" else 33
        self._store = _Store(mc.num_points, c, mc.global_dim, initial_capacity)
        self._records: list[LoopClosure] = []
        self._key = jax.random.key(self.seed)

    # ------------------------------------------------------------------ properties
    def __len__(self) -> int:
        return self._store.size

    def stored_cloud(self, i: int):
        """(xyz [N, 3] float32, mask [N] bool) of stored scan ``i`` (0-based, in the order added):
        the preprocessed points the index verified it with (views, not copies)."""
        if not 0 <= int(i) < self._store.size:
            raise IndexError(f"stored scan {i}: the index holds {self._store.size}")
        return self._store.xyz[int(i)], self._store.mask[int(i)]

    @property
    def bytes_per_scan(self) -> int:
        s = self._store
        return int(sum(getattr(s, f)[0].nbytes for f in _Store._FIELDS))

    @property
    def timestamps(self) -> np.ndarray:
        return self._store.timestamps[: len(self)].copy()

    @property
    def descriptors(self) -> np.ndarray:
        return self._store.desc[: len(self)].copy()

    @property
    def odometry(self) -> Odometry:
        """The index's odometry over the stored scans (copies)."""
        n = len(self)
        return Odometry(self._store.odom[:n].copy(), self._store.odom_ok[:n].copy(), self._store.odom_q[:n].copy())

    @property
    def records(self) -> list[LoopClosure]:
        """Every candidate verified by `add_and_query`, in query order (what `decide` reads)."""
        return list(self._records)

    # ------------------------------------------------------------------ encoding
    def encode(self, scan, scan_id: int):
        """Preprocess and embed one raw scan -> (desc [D], xyz [N, 3], feat [N, C], mask [N])."""
        pts = np.asarray(scan, np.float32)
        if pts.ndim != 2 or pts.shape[1] not in (3, 4):
            raise ValueError(f"LoopClosureIndex: a scan must be [n, 3] or [n, 4] (x, y, z[, intensity]), got shape {pts.shape}")
        b = self.bundle
        xyz, mask = preprocess_scan(pts, b.preprocess_cfg, jax.random.fold_in(self._key, int(scan_id)))
        out = embed(b.params, b.model_cfg, xyz[None], mask[None], with_local=self.features == "model")
        xyz, mask = np.asarray(xyz), np.asarray(mask)
        if self.features == "model":
            feat = np.asarray(out["local"][0])
        else:
            feat = fpfh_features(xyz, mask, self.fpfh_radius)
        return np.asarray(out["global"][0]), xyz, feat, mask

    def _odometry_step(self, xyz, mask, timestamp) -> tuple[np.ndarray, bool, np.ndarray]:
        """ICP of a new scan onto the last stored one -> (T_prev_this [4, 4] float64, chained?,
        [fitness, RMSE] of the alignment at icp_max_dist).

        Started from the previous step (constant velocity) when that one chained, else from the
        identity; a coarse round at odom_coarse_dist, then one at icp_max_dist."""
        s, g = self._store, self.guards
        n = s.size
        if n == 0 or not 0.0 < float(timestamp) - s.timestamps[n - 1] <= g.odom_max_gap:
            return np.eye(4), False, np.full(2, np.nan)
        prev_xyz, prev_mask = s.xyz[n - 1], s.mask[n - 1]
        t0 = s.odom[n - 1] if s.odom_ok[n - 1] else np.eye(4)
        t = refine_icp(t0, prev_xyz, prev_mask, xyz, mask, g.odom_coarse_dist)
        t = refine_icp(t, prev_xyz, prev_mask, xyz, mask, self.icp_max_dist)
        fit, rmse = alignment_quality(t, prev_xyz, prev_mask, xyz, mask, self.icp_max_dist)
        return t, bool(fit >= g.odom_min_fitness), np.array([fit, rmse])

    def add_encoded_rows(self, desc, xyz, feat, mask, timestamps, odom=None, odom_ok=None, odom_q=None) -> np.ndarray:
        """Store k already-encoded scans as given, with no odometry step; returns their ids [k] int64.

        Args:
          desc: [k, D] float32 global descriptors; xyz: [k, N, 3] float32 metres; feat:
            [k, N, C] float32 local features; mask: [k, N] bool (the layout `encode` returns,
            stacked); timestamps: [k] seconds.
          odom, odom_ok, odom_q: optional odometry of each row to its predecessor, [k, 4, 4]
            float64, [k] bool (chained) and [k, 2] (fitness, RMSE); default: unchained.
        """
        return self._store.append(desc, xyz, feat, mask, np.asarray(timestamps, np.float64), odom, odom_ok, odom_q)

    def add_encoded(self, enc, timestamp: float) -> int:
        """Store one scan already encoded by `encode`, ``enc = (desc [D], xyz [N, 3], feat [N, C],
        mask [N])``, at ``timestamp`` seconds; returns its id. As `add` after its encoding: with
        a guard that reads the odometry, the scan is first registered to the last stored one."""
        desc, xyz, feat, mask = enc
        if self.guards.needs_odometry:
            odom, ok, q = self._odometry_step(xyz, mask, timestamp)
        else:
            odom, ok, q = np.eye(4), False, np.full(2, np.nan)
        return int(self.add_encoded_rows(desc[None], xyz[None], feat[None], mask[None], [float(timestamp)], odom[None],
                                         [ok], q[None])[0])

    def add(self, scan, timestamp: float) -> int:
        """Preprocess, embed and store one scan ([n, 3|4] float, sensor frame); returns its id."""
        return self.add_encoded(self.encode(scan, len(self)), timestamp)

    def truncate(self, size: int) -> None:
        """Forget the stored scans with ids >= ``size`` (the next `add` reuses the ids).

        Refused while a record (from `add_and_query`) refers to one of them. For measurements
        that store a scan and take it back out, so every run sees the same stored scans
        (`testing.forget_last_row`)."""
        size = int(size)
        if not 0 <= size <= len(self):
            raise ValueError(f"truncate: size must lie in [0, {len(self)}], got {size}")
        used = [r for r in self._records if r.query_id >= size or r.candidate_id >= size]
        if used:
            raise ValueError(f"truncate: {len(used)} records refer to scans with ids >= {size} "
                             f"(first: query {used[0].query_id}, candidate {used[0].candidate_id})")
        self._store.size = size

    # ------------------------------------------------------------------ querying
    def retrieve(self, desc, timestamp: float | None = None, k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The brute-force L2 top-k of a global descriptor among the stored scans, unverified.

        Args:
          desc: [D] float32, a global descriptor (`encode(...)[0]`).
          timestamp: seconds; stored scans within time_window of it are left out (None: none).
          k: at most this many (default top_k).

        Returns:
          ids: [k'] int64 stored ids, nearest first (ties: lower id), k' = min(k, eligible scans).
          l2: [k'] float32, their descriptor distances.
        """
        k = self.top_k if k is None else int(k)
        s = self._store
        n = s.size
        if n == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        diff = s.desc[:n] - desc[None, :]
        d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        if timestamp is not None:
            d = np.where(np.abs(s.timestamps[:n] - float(timestamp)) < self.time_window, np.inf, d)
        eligible = int(np.isfinite(d).sum())
        k = min(k, eligible)
        if k == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        part = np.argpartition(d, k - 1)[:k] if k < n else np.arange(n)
        part = part[np.isfinite(d[part])]
        order = part[np.lexsort((part, d[part]))]
        return order.astype(np.int64), d[order].astype(np.float32)

    def _query_encoded(self, desc, xyz, feat, mask, timestamp, k) -> list[Candidate]:
        ids, l2 = self.retrieve(desc, timestamp, k)
        if ids.size == 0:
            return []
        s = self._store
        rows = np.concatenate([ids, np.full(self.top_k - ids.size, ids[0])]) if ids.size < self.top_k else ids[: self.top_k]
        beta, sgv, t, n_in, spread = measure_candidates(
            self.gcc_params, xyz, feat, mask, s.xyz[rows], s.feat[rows], s.mask[rows],
            np.arange(rows.size) < ids.size, gcc_cfg=self.gcc_cfg, reg_cfg=self.registration,
        )
        beta, sgv, t, n_in, spread = (np.asarray(x) for x in (beta, sgv, t, n_in, spread))
        ref = _quality_reference(s.odom_ok[: len(self)], s.odom_q[: len(self)]) if self.guards.relative else (1.0, 1.0)
        out = []
        for j, cid in enumerate(ids):
            tj = t[j].astype(np.float64)
            fit = rmse = float("nan")
            if beta[j] >= self.measure_floor:
                if self.icp:
                    tj = refine_icp(tj, xyz, mask, s.xyz[cid], s.mask[cid], self.icp_max_dist)
                fit, rmse = alignment_quality(tj, xyz, mask, s.xyz[cid], s.mask[cid], self.icp_max_dist)
            c = Candidate(int(cid), float(s.timestamps[cid]), float(l2[j]), float(beta[j]), float(sgv[j]), tj,
                          int(n_in[j]), float(spread[j]), fit, rmse)
            why = [w for _, w in pair_reasons(_record(-1, 0.0, c), self.guards, ref)] if c.beta >= self.beta_threshold else [
                f"beta {c.beta:.3f} < {self.beta_threshold}"]
            out.append(c._replace(reason="; ".join(why)))
        out.sort(key=lambda c: (-c.beta, -c.sgv, c.l2))
        return out

    def query(self, scan, k: int | None = None, timestamp: float | None = None) -> list[Candidate]:
        """Candidates of a scan among the stored ones, verified; sorted by beta, then SGV.

        Args:
          scan: [n, 3|4] raw points (sensor frame).
          k: candidates to return, at most top_k (default top_k); verification always runs on a
            top_k-sized (padded) batch.
          timestamp: seconds; stored scans within time_window of it are left out (None: none).
        """
        k = self.top_k if k is None else int(k)
        if not 1 <= k <= self.top_k:
            raise ValueError(f"query: k must lie in [1, top_k={self.top_k}], got {k}")
        desc, xyz, feat, mask = self.encode(scan, len(self))
        return self._query_encoded(desc, xyz, feat, mask, timestamp, k)

    def add_and_query(self, scan, timestamp: float) -> tuple[int, list[Candidate]]:
        """The live loop: query the stored scans with this one, then store it (encoded once).

        Returns (new id, candidates). Every candidate is recorded; `loop_closures()` decides
        which are closures (a candidate passing the per-pair guards has reason "", and becomes
        a closure once a neighbouring query supports it).
        """
        enc = self.encode(scan, len(self))
        cands = self._query_encoded(*enc, float(timestamp), self.top_k)
        new_id = self.add_encoded(enc, float(timestamp))
        self._records.extend(_record(new_id, float(timestamp), c) for c in cands)
        return new_id, cands

    def decisions(self, beta_threshold: float | None = None, guards: GuardConfig | None = None) -> list[Decision]:
        """`decide` over this index's records and odometry (default: its own threshold and guards).

        A beta_threshold below the measuring floor leaves fitness/RMSE unmeasured (NaN) for the
        candidates below the floor, which then fail those guards."""
        thr = self.beta_threshold if beta_threshold is None else float(beta_threshold)
        return decide(self._records, thr, self.guards if guards is None else guards, self.odometry, self.time_window)

    def loop_closures(self, min_beta: float | None = None, best_only: bool = True,
                      guards: GuardConfig | None = None) -> list[LoopClosure]:
        """Accepted loop closures so far (`decide` over the records).

        Args:
          min_beta: a stricter threshold than beta_threshold (None: beta_threshold).
          best_only: keep only the highest-beta closure of each query scan.
          guards: other thresholds to decide with (default: the index's).
        """
        thr = self.beta_threshold if min_beta is None else max(float(min_beta), self.beta_threshold)
        kept = [d.closure for d in self.decisions(thr, guards) if d.accepted]
        return best_per_query(kept) if best_only else kept

    # ------------------------------------------------------------------ persistence
    def _settings(self) -> dict:
        return {"time_window": self.time_window, "top_k": self.top_k, "beta_threshold": self.beta_threshold,
                "features": self.features, "fpfh_radius": self.fpfh_radius, "registration": dataclasses.asdict(self.registration),
                "icp": self.icp, "icp_max_dist": self.icp_max_dist, "guards": dataclasses.asdict(self.guards),
                "measure_floor": self.measure_floor, "seed": self.seed}

    def save(self, directory) -> str:
        """Write the index to `directory` atomically (`atomic.open_dir_for_write`: a sibling temporary
        folder renamed into place).

        Contents: arrays.npz (descriptors, clouds, features, masks, timestamps, odometry,
        records), index.json (settings with the guards, GCC, bundle reference); bundle/ when the
        bundle has no path.
        """
        directory = os.path.abspath(os.fspath(directory))
        with atomic.open_dir_for_write(directory) as folder:
            tmp = os.fspath(folder)
            s, n = self._store, len(self)
            cl = self._records
            with atomic.open_for_write(os.path.join(tmp, "arrays.npz")) as f:
                np.savez(f, desc=s.desc[:n], xyz=s.xyz[:n], feat=s.feat[:n], mask=s.mask[:n],
                         timestamps=s.timestamps[:n], odom=s.odom[:n], odom_ok=s.odom_ok[:n], odom_q=s.odom_q[:n],
                         closure_ids=np.array([[c.query_id, c.candidate_id] for c in cl], np.int64).reshape(-1, 2),
                         closure_times=np.array([[c.query_timestamp, c.candidate_timestamp] for c in cl], np.float64).reshape(-1, 2),
                         closure_T=np.array([c.T_query_candidate for c in cl], np.float64).reshape(-1, 4, 4),
                         closure_scores=np.array([[c.beta, c.sgv, c.num_inliers, c.l2] for c in cl], np.float64).reshape(-1, 4),
                         closure_quality=np.array([[getattr(c, f) for f in _REC_FIELDS] for c in cl], np.float64).reshape(-1, 3))
            bundle_ref = self.bundle.path
            if bundle_ref is None:
                save_bundle(os.path.join(tmp, "bundle"), self.bundle.model_cfg, self.bundle.preprocess_cfg, self.bundle.params,
                            self.bundle.gcc_cfg, self.bundle.gcc_params, meta={"saved_with": "LoopClosureIndex"})
                bundle_ref = "bundle"
            gcc_own = self.gcc_params is not self.bundle.gcc_params
            if gcc_own:
                with atomic.open_for_write(os.path.join(tmp, "gcc_params.npz")) as f:
                    np.savez(f, **{"/".join(str(getattr(k, "key", k)) for k in path): np.asarray(v)
                                   for path, v in jax.tree_util.tree_flatten_with_path(self.gcc_params)[0]})
            info = {"format": _FORMAT, "size": n, "bundle": bundle_ref, "settings": self._settings(),
                    "gcc": dataclasses.asdict(self.gcc_cfg) if gcc_own else None}
            atomic.write_json(os.path.join(tmp, "index.json"), info, indent=2)
        return directory

    @classmethod
    def load(cls, directory, bundle: Bundle | None = None) -> "LoopClosureIndex":
        """Read an index written by `save` (its bundle from the stored reference unless given).

        An index of the first format (no guards, odometry or measurements) loads with the guards
        off, as it was written."""
        directory = os.path.abspath(os.fspath(directory))
        path = os.path.join(directory, "index.json")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{directory}: no index.json; not a folder written by LoopClosureIndex.save")
        with open(path, encoding="utf-8") as f:
            info = json.load(f)
        if info.get("format") not in _READABLE:
            raise ValueError(f"{path}: format {info.get('format')!r}, expected one of {list(_READABLE)}")
        if bundle is None:
            ref = info["bundle"]
            bundle = load_bundle(ref if os.path.isabs(ref) else os.path.join(directory, ref))
        st = dict(info["settings"])
        st["registration"] = RegistrationConfig(**st["registration"])
        st["guards"] = GuardConfig(**st["guards"]) if "guards" in st else GuardConfig.off()
        gcc = None
        if info.get("gcc") is not None:
            g = dict(info["gcc"])
            g["hidden"] = tuple(g["hidden"])
            with np.load(os.path.join(directory, "gcc_params.npz")) as z:
                params: dict = {}
                for name in z.files:
                    layer, leaf = name.split("/")
                    params.setdefault(layer, {})[leaf] = jnp.asarray(z[name])
            gcc = (gcc_lib.from_config(g), params)  # drops host-tuning keys of older indexes
        idx = cls(bundle, gcc=gcc, **st)
        with np.load(os.path.join(directory, "arrays.npz")) as z:
            if z["feat"].shape[2:] != idx._store.feat.shape[2:] or z["xyz"].shape[1:2] != idx._store.xyz.shape[1:2]:
                raise ValueError(f"{directory}: stored arrays ({z['xyz'].shape}, {z['feat'].shape}) do not fit the bundle "
                                 f"(N={bundle.model_cfg.num_points}, features {idx.features})")
            has_odom = "odom" in z.files
            idx.add_encoded_rows(z["desc"], z["xyz"], z["feat"], z["mask"], z["timestamps"],
                                 z["odom"] if has_odom else None, z["odom_ok"] if has_odom else None,
                                 z["odom_q"] if "odom_q" in z.files else None)
            quality = z["closure_quality"] if "closure_quality" in z.files else np.full((len(z["closure_ids"]), 3), np.nan)
            for (q, c), (tq, tc), t, (b, sg, ni, l2), qual in zip(z["closure_ids"], z["closure_times"], z["closure_T"],
                                                                   z["closure_scores"], quality):
                idx._records.append(LoopClosure(int(q), int(c), float(tq), float(tc), t, float(b), float(sg), int(ni), float(l2),
                                                *(float(x) for x in qual)))
        return idx


def _record(query_id: int, query_timestamp: float, c: Candidate) -> LoopClosure:
    return LoopClosure(int(query_id), c.id, float(query_timestamp), c.timestamp, c.T_query_candidate, c.beta, c.sgv,
                       c.num_inliers, c.l2, c.inlier_spread, c.fitness, c.rmse)


def translation_information(translation_cov, sigma_t: float) -> np.ndarray:
    """[C, 2, 2] x, y information of edges: the inverse of each covariance [C, 2, 2] (metres^2)
    with every principal variance raised to at least sigma_t^2 (what `write_g2o` writes)."""
    cov = np.asarray(translation_cov, np.float64).reshape(-1, 2, 2)
    w, u = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    return np.einsum("nij,nj,nkj->nik", u, 1.0 / np.maximum(w, sigma_t ** 2), u)


def write_g2o(path, closures: Sequence[LoopClosure], sigma_t: float = 0.2, sigma_r_deg: float = 2.0,
              translation_cov=None) -> int:
    """Write loop closures as g2o edges, one line each (atomically); returns the number written.

    Line: ``EDGE_SE3:QUAT id_a id_b x y z qx qy qz qw`` + the 21 upper-triangle entries of the
    6x6 information matrix (order x, y, z, roll, pitch, yaw), with id_a = the query (newer)
    scan, id_b = the candidate, and the measurement = pose of b in a's frame
    (T_query_candidate), the g2o convention for an edge a -> b. The information is diagonal,
    1/sigma_t^2 on translation (metres) and 1/sigma_r^2 on rotation (radians); with
    ``translation_cov`` [C, 2, 2] (e.g. `closure_covariance`) its x, y block is instead the
    inverse of each closure's covariance with every principal variance raised to at least
    sigma_t^2.
    """
    from scipy.spatial.transform import Rotation

    info = np.diag([1.0 / sigma_t ** 2] * 3 + [1.0 / np.deg2rad(sigma_r_deg) ** 2] * 3)
    upper = info[np.triu_indices(6)]
    if translation_cov is not None:
        cov = np.asarray(translation_cov, np.float64)
        if cov.shape != (len(closures), 2, 2) or not np.all(np.isfinite(cov)):
            raise ValueError(f"write_g2o: expected a finite translation_cov [{len(closures)}, 2, 2], saw {cov.shape}")
        xy_info = translation_information(cov, sigma_t)
    lines = []
    for i, c in enumerate(closures):
        if translation_cov is not None:
            e = info.copy()
            e[:2, :2] = xy_info[i]
            upper = e[np.triu_indices(6)]
        t = np.asarray(c.T_query_candidate, np.float64)
        q = Rotation.from_matrix(t[:3, :3]).as_quat()  # x, y, z, w
        vals = list(t[:3, 3]) + list(q) + list(upper)
        lines.append(f"EDGE_SE3:QUAT {int(c.query_id)} {int(c.candidate_id)} " + " ".join(f"{v:.9g}" for v in vals))
    atomic.write_text(os.fspath(path), "".join(ln + "\n" for ln in lines))
    return len(lines)
