"""Loop closures scored against ground-truth poses: precision by distance band, recall over the
revisit queries, transform errors of the true closures, and a precision-recall curve.

    closures (query_id, candidate_id, T_query_candidate) + poses [S, 4, 4] T_world_sensor
      -> distance |p_query - p_candidate|: within `radius` (true), radius..far, beyond `far`
      -> revisit queries: scans with another scan within `radius` m at least `time_window` s
         older; recall = revisit queries whose closure is true / revisit queries
      -> error of a true closure against T_gt = inv(P_query) @ P_candidate: translation
         |t - t_gt| (metres) and rotation angle of R^T R_gt (degrees)

This is the only place poses meet closures. The index (`geoadapt_jax.index`) never imports it
and never sees a pose; evaluation runs after the closures are decided.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

__all__ = ["closure_errors", "ground_truth_check", "planar_errors", "plot_pr_curves", "pr_curve", "refine_reference",
           "revisit_queries", "score_closures", "structure_xy"]


def revisit_queries(positions, timestamps, radius: float = 3.0, time_window: float = 30.0) -> np.ndarray:
    """[S] bool: scan i has another scan j within `radius` metres with t_i - t_j >= time_window.

    Args:
      positions: [S, 3] float metres; timestamps: [S] float seconds.
    """
    from scipy.spatial import cKDTree

    pos = np.asarray(positions, np.float64)
    t = np.asarray(timestamps, np.float64)
    out = np.zeros(pos.shape[0], bool)
    for i, nb in enumerate(cKDTree(pos).query_ball_point(pos, r=float(radius))):
        nb = np.asarray(nb, np.int64)
        out[i] = bool(np.any(t[i] - t[nb] >= time_window))
    return out


def _rot_deg(r):
    return np.degrees(np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)))


def closure_errors(closures: Sequence, poses, planar: bool = False,
                   horizontal: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground-truth distance and transform errors of closures.

    Args:
      closures: rows with query_id, candidate_id and T_query_candidate [4, 4] (x_q = T x_c).
      poses: [S, 4, 4] float T_world_sensor.
      planar: errors of the horizontal part only: |(x, y) - (x, y)_gt| and the heading (yaw)
        difference, leaving out height, roll and pitch (which 2.5D clouds such as BEV images do
        not hold).
      horizontal: the distance between the two scans in x, y only.

    Returns:
      dist [C] metres between the two scans, t_err [C] metres, r_err [C] degrees.
    """
    p = np.asarray(poses, np.float64)
    if not closures:
        z = np.zeros(0)
        return z, z, z
    q = np.array([c.query_id for c in closures], np.int64)
    k = np.array([c.candidate_id for c in closures], np.int64)
    t = np.stack([np.asarray(c.T_query_candidate, np.float64) for c in closures])
    gt = np.linalg.inv(p[q]) @ p[k]
    dist = np.linalg.norm(p[q, : 2 if horizontal else 3, 3] - p[k, : 2 if horizontal else 3, 3], axis=1)
    if planar:
        t_err, r_err = planar_errors(t, gt)
        return dist, t_err, r_err
    t_err = np.linalg.norm(t[:, :3, 3] - gt[:, :3, 3], axis=1)
    r_err = _rot_deg(np.swapaxes(t[:, :3, :3], 1, 2) @ gt[:, :3, :3])
    return dist, t_err, r_err


def _planar(t):
    yaw = np.arctan2(t[1, 0], t[0, 0])
    out = np.eye(4)
    out[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    out[:2, 3] = t[:2, 3]
    return out


def ground_truth_check(closures: Sequence, poses, cloud, max_dist: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Which transform puts the two clouds of a closure on each other better: the estimate or the
    ground truth? A diagnostic for ground truth that disagrees between visits.

    Both transforms are reduced to their horizontal part (x, y, yaw) and the clouds flattened to
    z = 0, so that heights the clouds may not hold (2.5D) do not count.

    Args:
      closures: rows with query_id, candidate_id, T_query_candidate.
      poses: [S, 4, 4] T_world_sensor.
      cloud: scan id -> (xyz [N, 3] metres, mask [N] bool), e.g. the index's stored clouds.
      max_dist: metres, the inlier distance of the fitness compared.

    Returns:
      fitness_estimate [C], fitness_ground_truth [C] (`registration.alignment_quality` fitness).
    """
    from geoadapt_jax.registration import alignment_quality

    p = np.asarray(poses, np.float64)
    fe, fg = np.zeros(len(closures)), np.zeros(len(closures))
    for i, c in enumerate(closures):
        (xa, ma), (xb, mb) = cloud(c.query_id), cloud(c.candidate_id)
        xa, xb = np.array(xa, np.float64), np.array(xb, np.float64)
        xa[:, 2] = 0.0
        xb[:, 2] = 0.0
        gt = np.linalg.solve(p[c.query_id], p[c.candidate_id])
        fe[i] = alignment_quality(_planar(np.asarray(c.T_query_candidate, np.float64)), xa, ma, xb, mb, max_dist)[0]
        fg[i] = alignment_quality(_planar(gt), xa, ma, xb, mb, max_dist)[0]
    return fe, fg


def _frac(n, d):
    return float(n) / d if d else float("nan")


def score_closures(closures: Sequence, poses, timestamps, radius: float = 3.0, time_window: float = 30.0,
                   far: float = 20.0, t_tol: float = 0.3, r_tol_deg: float = 2.0, revisits: np.ndarray | None = None,
                   horizontal: bool = False) -> dict:
    """Precision, recall and transform errors of loop closures (at most one per query scan).

    Args:
      closures: rows with query_id, candidate_id, T_query_candidate (e.g. index.LoopClosure).
      poses: [S, 4, 4] T_world_sensor; timestamps: [S] seconds (both indexed by scan id).
      radius: metres, a closure this close is true, and the revisit radius; far: metres, a
        closure beyond it is false; time_window: seconds of the revisit definition.
      t_tol, r_tol_deg: what an accurate true closure is (metres, degrees; both must hold).
      revisits: optional precomputed `revisit_queries` mask [S].
      horizontal: distances (closures and revisits) in x, y only: for 2.5D clouds, or a ground
        truth whose height drifts between visits (KITTI 02's does by metres).

    Returns:
      dict: closures, true (within radius), between (radius..far), false (beyond far) and the
      fractions precision / frac_between / frac_false; revisit_queries, recalled, recall;
      t_err_median, t_err_p90 (m), r_err_median, r_err_p90 (deg), accurate (count within
      t_tol and r_tol_deg) and frac_accurate, all over the true closures; "planar": the same
      five numbers for the horizontal part (x, y and yaw; `closure_errors(planar=True)`).
    """
    p = np.asarray(poses, np.float64)
    dims = 2 if horizontal else 3
    rev = revisit_queries(p[:, :dims, 3], timestamps, radius, time_window) if revisits is None else np.asarray(revisits, bool)
    qids = [int(c.query_id) for c in closures]
    if len(set(qids)) != len(qids):
        raise ValueError("score_closures: more than one closure per query scan; pass index.best_per_query(closures)")
    dist, t_err, r_err = closure_errors(closures, p, horizontal=horizontal)
    true = dist <= radius
    false = dist > far
    n = len(closures)
    recalled = int(np.sum(rev[np.asarray(qids, np.int64)[true]])) if n else 0
    te, re = t_err[true], r_err[true]
    acc = int(np.sum((te <= t_tol) & (re <= r_tol_deg)))
    _, pt_err, pr_err = closure_errors(closures, p, planar=True)
    pte, pre = pt_err[true], pr_err[true]
    pacc = int(np.sum((pte <= t_tol) & (pre <= r_tol_deg)))

    def pct(x, q):
        return float(np.percentile(x, q)) if x.size else float("nan")

    return {
        "closures": n, "true": int(true.sum()), "between": int(n - true.sum() - false.sum()), "false": int(false.sum()),
        "precision": _frac(true.sum(), n), "frac_between": _frac(n - true.sum() - false.sum(), n),
        "frac_false": _frac(false.sum(), n),
        "revisit_queries": int(rev.sum()), "recalled": recalled, "recall": _frac(recalled, rev.sum()),
        "t_err_median": pct(te, 50), "t_err_p90": pct(te, 90), "r_err_median": pct(re, 50), "r_err_p90": pct(re, 90),
        "accurate": acc, "frac_accurate": _frac(acc, true.sum()),
        "planar": {"t_err_median": pct(pte, 50), "t_err_p90": pct(pte, 90), "r_err_median": pct(pre, 50),
                   "r_err_p90": pct(pre, 90), "accurate": pacc, "frac_accurate": _frac(pacc, true.sum())},
        "protocol": {"radius": radius, "far": far, "time_window": time_window, "t_tol": t_tol, "r_tol_deg": r_tol_deg,
                     "distance": "horizontal" if horizontal else "3d"},
    }


def pr_curve(closures_at: Callable[[float], Sequence], thresholds, poses, timestamps, radius: float = 3.0,
             time_window: float = 30.0, far: float = 20.0, horizontal: bool = False) -> list[dict]:
    """Precision and recall as the acceptance threshold moves.

    Args:
      closures_at: threshold -> the closures accepted at it (one per query scan).
      thresholds: the thresholds to evaluate.
      poses, timestamps, radius, time_window, far, horizontal: as `score_closures`.

    Returns:
      one dict per threshold: threshold, closures, precision (true / accepted), recall,
      frac_false (beyond far / accepted).
    """
    p = np.asarray(poses, np.float64)
    rev = revisit_queries(p[:, : 2 if horizontal else 3, 3], timestamps, radius, time_window)
    out = []
    for thr in thresholds:
        s = score_closures(closures_at(float(thr)), p, timestamps, radius, time_window, far, revisits=rev,
                           horizontal=horizontal)
        out.append({"threshold": float(thr), "closures": s["closures"], "precision": s["precision"], "recall": s["recall"],
                    "frac_false": s["frac_false"], "false": s["false"]})
    return out


def plot_pr_curves(curves: dict[str, list[dict]], path, title: str = "", mark: float | None = None) -> str:
    """Write precision-recall curves (one line per name, the end points labelled by threshold, the
    point at threshold ``mark`` circled) as a PNG, atomically; returns the path."""
    import io as _io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from geoadapt_jax import atomic

    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=110)
    for k, (name, rows) in enumerate(curves.items()):
        r = np.array([x["recall"] for x in rows], float)
        pr = np.array([x["precision"] for x in rows], float)
        ok = np.isfinite(r) & np.isfinite(pr)
        ax.plot(100 * r[ok], 100 * pr[ok], marker="o", ms=3, label=name, color=f"C{k}")
        for x, y, row in zip(100 * r[ok], 100 * pr[ok], [rows[i] for i in np.flatnonzero(ok)]):
            if row is rows[0] or row is rows[-1]:
                ax.annotate(f"{row['threshold']:.3g}", (x, y), fontsize=7, textcoords="offset points", xytext=(3, 3))
            if mark is not None and abs(row["threshold"] - mark) < 1e-9:
                ax.plot([x], [y], "o", ms=9, mfc="none", mec="k")
                ax.annotate(f"beta {mark:g}", (x, y), fontsize=7, textcoords="offset points", xytext=(-10, -12))
    ax.set_xlabel("recall of revisit queries (%)")
    ax.set_ylabel("precision: closures within 3 m (%)")
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title(title or "loop closures over the beta threshold", fontsize=9)
    fig.tight_layout()
    buf = _io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic.write_bytes(path, buf.getvalue())
    return str(path)


# ----------------------------------------------------------------------------- refined reference
#
# Ground truth from GNSS/INS (KITTI's) is good to decimetres along a drive but can disagree with
# itself by a metre between two passes of the same place, more than the 0.3 m a closure's
# transform is scored against. The refined reference re-measures the relative transform of a
# true closure from the clouds themselves, independently of the closure's estimate:
#   1. a submap around each of the two scans: its neighbours within `window` seconds, placed with
#      the ground truth's local motion (good to centimetres over a second);
#   2. a correlative search around the ground truth's transform: every shift within `search` m
#      and heading within `search_deg`, scored by the fraction of one submap's structure cells
#      that land on the other's (FFT cross-correlation of occupancy grids);
#   3. point-to-point ICP in x, y, heading from the best of the search.
# The search never sees the closure's estimate, so the estimate cannot pull its own reference.
# A reference is `determined` when the search's best is distinct: no shift more than `distinct` m
# away (at any heading) scores within `ambiguity` of it (a corridor that slides along itself is not).


def structure_xy(points, cell: float = 0.2, min_extent: float = 0.3) -> np.ndarray:
    """The horizontal positions of a cloud's vertical structure: [M, 2] float64 metres.

    A ``cell`` x ``cell`` column holds structure when its points span at least ``min_extent``
    metres in height (walls, trunks, poles; a BEV image's stacked columns); flat ground does not.
    Each such column gives the mean x, y of its points.

    Args:
      points: [N, >=3] metres.
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"structure_xy: expected points [N, >=3], saw shape {p.shape}")
    p = p[np.all(np.isfinite(p[:, :3]), axis=1)]
    if p.shape[0] == 0:
        return np.zeros((0, 2))
    key = np.floor(p[:, :2] / cell).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    m = int(inv.max()) + 1
    zmax = np.full(m, -np.inf)
    zmin = np.full(m, np.inf)
    np.maximum.at(zmax, inv, p[:, 2])
    np.minimum.at(zmin, inv, p[:, 2])
    cnt = np.bincount(inv, minlength=m)
    xy = np.stack([np.bincount(inv, p[:, 0], m), np.bincount(inv, p[:, 1], m)], axis=1) / cnt[:, None]
    return xy[zmax - zmin >= min_extent - 1e-9]


def _se2(x, y, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def _se2_of(t4):
    t4 = np.asarray(t4, np.float64)
    return _se2(t4[0, 3], t4[1, 3], np.arctan2(t4[1, 0], t4[0, 0]))


def _se3_of(t3):
    """[3, 3] SE(2) -> [4, 4] (z, roll and pitch zero)."""
    out = np.eye(4)
    out[:2, :2] = t3[:2, :2]
    out[:2, 3] = t3[:2, 2]
    return out


def _move(t3, xy):
    return xy @ t3[:2, :2].T + t3[:2, 2]


def _thin(xy, cell):
    if xy.shape[0] == 0:
        return xy
    _, u = np.unique(np.floor(xy / cell).astype(np.int64), axis=0, return_index=True)
    return xy[np.sort(u)]


def _submap(i, poses, timestamps, structure, window):
    """Structure of scan i and its neighbours within `window` s, in scan i's frame: [M, 2]."""
    near = np.flatnonzero(np.abs(timestamps - timestamps[i]) <= window)
    parts = [_move(_se2_of(np.linalg.solve(poses[i], poses[j])), structure(int(j))) for j in near]
    return _thin(np.concatenate(parts), 0.05)


def _correlate(a, b, t0, search, search_deg, res, yaw_step_deg):
    """Correlative search: the SE(2) pose near t0 that lands most of b's cells on a's.

    a, b: [Ma, 2], [Mb, 2] metres; t0: [3, 3]. Returns (t3 best [3, 3], its score (the fraction of
    b on a's occupied cells), rows: one (heading change, shifts x [K], shifts y [K], scores [K])
    per heading searched, for the ambiguity test, (dx, dy, dyaw) of the best).
    """
    yaws = np.deg2rad(np.arange(-search_deg, search_deg + 1e-9, yaw_step_deg))
    pad = int(np.ceil(search / res)) + 1
    lo = a.min(0) - (pad + 1) * res
    shape = tuple((np.ceil((a.max(0) - lo) / res).astype(int) + pad + 2).tolist())
    occ = np.zeros(shape)
    ia = np.floor((a - lo) / res).astype(int)
    occ[ia[:, 0], ia[:, 1]] = 1.0
    # One cell of tolerance: a point lands on structure within about a cell.
    from scipy.ndimage import maximum_filter

    occ = maximum_filter(occ, size=3)
    fa = np.fft.rfft2(occ)
    rows = []
    for dyaw in yaws:
        t = t0 @ _se2(0.0, 0.0, dyaw)
        bb = _move(t, b)
        ib = np.floor((bb - lo) / res).astype(int)
        ok = np.all((ib >= 0) & (ib < np.array(shape)), axis=1)
        grid = np.zeros(shape)
        np.add.at(grid, (ib[ok, 0], ib[ok, 1]), 1.0)
        # corr[s] = sum_x occ[x + s] grid[x], shifts s wrapped; keep |s| <= pad cells.
        corr = np.fft.irfft2(fa * np.conj(np.fft.rfft2(grid)), s=shape) / max(b.shape[0], 1)
        sx = np.r_[np.arange(0, pad + 1), np.arange(-pad, 0)]
        sub = corr[np.ix_(sx % shape[0], sx % shape[1])]
        gx, gy = np.meshgrid(sx * res, sx * res, indexing="ij")
        inside = np.hypot(gx, gy) <= search
        rows.append((dyaw, gx[inside], gy[inside], sub[inside]))
    best = max(rows, key=lambda r: r[3].max())
    k = int(np.argmax(best[3]))
    dyaw, dx, dy = best[0], best[1][k], best[2][k]
    t_best = _se2(dx, dy, 0.0) @ t0 @ _se2(0.0, 0.0, dyaw)
    return t_best, float(best[3][k]), rows, (dx, dy, dyaw)


def _icp_se2(a, b, t, dists=(0.6, 0.4, 0.3, 0.2), iters=20):
    from scipy.spatial import cKDTree

    tree = cKDTree(a)
    for md in dists:
        for _ in range(iters):
            bb = _move(t, b)
            d, j = tree.query(bb, distance_upper_bound=md)
            h = np.isfinite(d)
            if h.sum() < 10:
                return t
            x, y = bb[h], a[j[h]]
            mx, my = x.mean(0), y.mean(0)
            u, _, vt = np.linalg.svd((x - mx).T @ (y - my))
            r = vt.T @ u.T
            if np.linalg.det(r) < 0:
                vt[1] *= -1
                r = vt.T @ u.T
            step = np.eye(3)
            step[:2, :2] = r
            step[:2, 2] = my - r @ mx
            t = step @ t
            if np.linalg.norm(step[:2, 2]) < 1e-5 and abs(np.arctan2(r[1, 0], r[0, 0])) < 1e-6:
                break
    return t


def _fitness(a, b, t, max_dist):
    """registration.alignment_quality's fitness of submap b on submap a ([M, 2]) under t [3, 3]."""
    from geoadapt_jax.registration import alignment_quality

    flat = lambda xy: np.c_[xy, np.zeros(xy.shape[0])]  # noqa: E731
    return alignment_quality(_se3_of(t), flat(a), np.ones(a.shape[0], bool), flat(b), np.ones(b.shape[0], bool),
                             max_dist)[0]


def refine_reference(pairs, poses, timestamps, points: Callable[[int], np.ndarray], *, window: float = 1.0,
                     search: float = 2.5, search_deg: float = 3.0, res: float = 0.2, yaw_step_deg: float = 0.5,
                     distinct: float = 1.0, ambiguity: float = 0.97, max_dist: float = 0.2,
                     cell: float = 0.2, min_extent: float = 0.3, progress: Callable | None = None) -> dict:
    """Re-measure the horizontal relative transforms of scan pairs from their clouds.

    Args:
      pairs: [C, 2] int (query, candidate) scan ids.
      poses: [S, 4, 4] T_world_sensor (the ground truth to refine); timestamps: [S] seconds.
      points: scan id -> [N, >=3] cloud (metres, the sensor's frame).
      window: seconds; a submap holds the scans within it of the pair's scan.
      search, search_deg: metres / degrees around the ground truth searched; res: metres, the
        search's grid; yaw_step_deg: its heading step.
      distinct, ambiguity: a reference is undetermined when a shift more than `distinct` m from
        the best (at any heading searched) scores at least `ambiguity` x the best.
      max_dist: metres, the inlier distance of the fitness reported.
      cell, min_extent: `structure_xy`.
      progress: optional callable(done, total).

    Returns:
      dict of arrays: T [C, 4, 4] planar transforms (x, y, heading; x_query = T x_candidate),
      T_ground_truth [C, 4, 4] the ground truth's planar part, fitness [C] and
      fitness_ground_truth [C] (the submaps' fraction of structure within max_dist under each),
      determined [C] bool, runner_up [C] (the best score away from the peak / the peak's; 1 when
      the search holds no shift that far, or a submap has fewer than 10 structure cells).
    """
    p = np.asarray(poses, np.float64)
    ts = np.asarray(timestamps, np.float64)
    pr = np.asarray(pairs, np.int64).reshape(-1, 2)
    if p.ndim != 3 or p.shape[1:] != (4, 4) or ts.shape != (p.shape[0],):
        raise ValueError(f"refine_reference: expected poses [S, 4, 4] and timestamps [S], saw {p.shape} and {ts.shape}")
    if not (np.isfinite(window) and window >= 0 and search >= 0 and search_deg >= 0 and res > 0 and yaw_step_deg > 0):
        raise ValueError(f"refine_reference: expected window, search, search_deg >= 0 and res, yaw_step_deg > 0; saw "
                         f"{window}, {search}, {search_deg}, {res}, {yaw_step_deg}")
    if pr.size and (pr.min() < 0 or pr.max() >= p.shape[0]):
        raise ValueError(f"refine_reference: scan ids must lie in 0..{p.shape[0] - 1}, saw {pr.min()}..{pr.max()}")
    cache: dict[int, np.ndarray] = {}

    def structure(i):
        if i not in cache:
            cache[i] = structure_xy(points(i), cell, min_extent)
        return cache[i]

    c = pr.shape[0]
    out = {"T": np.zeros((c, 4, 4)), "T_ground_truth": np.zeros((c, 4, 4)), "fitness": np.zeros(c),
           "fitness_ground_truth": np.zeros(c), "determined": np.zeros(c, bool), "runner_up": np.zeros(c)}
    for n, (q, k) in enumerate(pr):
        a = _submap(int(q), p, ts, structure, window)
        b = _submap(int(k), p, ts, structure, window)
        t0 = _se2_of(np.linalg.solve(p[q], p[k]))
        if a.shape[0] < 10 or b.shape[0] < 10:
            t, ratio, det = t0, 1.0, False
        else:
            t_best, score, rows, (dx, dy, dyaw) = _correlate(a, b, t0, search, search_deg, res, yaw_step_deg)
            away = None  # the best score of a shift farther than `distinct` from the best (none: cannot tell)
            for yaw_r, gx, gy, sc in rows:
                far = np.hypot(gx - dx, gy - dy) > distinct
                if far.any():
                    away = max(away or 0.0, float(sc[far].max()))
            ratio = away / score if (score > 0 and away is not None) else 1.0
            det = ratio < ambiguity
            t = _icp_se2(a, b, t_best)
        out["T"][n], out["T_ground_truth"][n] = _se3_of(t), _se3_of(t0)
        out["fitness"][n] = _fitness(a, b, t, max_dist)
        out["fitness_ground_truth"][n] = _fitness(a, b, t0, max_dist)
        out["determined"][n] = det
        out["runner_up"][n] = ratio
        if progress is not None:
            progress(n + 1, c)
    return out


def planar_errors(t_est, t_ref) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal errors of transforms against references: |(x, y) - (x, y)_ref| metres and the
    heading difference in degrees, [C] each. Args: t_est, t_ref [C, 4, 4]."""
    a = np.asarray(t_est, np.float64).reshape(-1, 4, 4)
    b = np.asarray(t_ref, np.float64).reshape(-1, 4, 4)
    te = np.linalg.norm(a[:, :2, 3] - b[:, :2, 3], axis=1)
    yaw = np.arctan2(a[:, 1, 0], a[:, 0, 0]) - np.arctan2(b[:, 1, 0], b[:, 0, 0])
    return te, np.degrees(np.abs(np.angle(np.exp(1j * yaw))))
