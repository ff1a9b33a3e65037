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

__all__ = ["closure_errors", "ground_truth_check", "plot_pr_curves", "pr_curve", "revisit_queries", "score_closures"]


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
        t_err = np.linalg.norm(t[:, :2, 3] - gt[:, :2, 3], axis=1)
        yaw = np.arctan2(t[:, 1, 0], t[:, 0, 0]) - np.arctan2(gt[:, 1, 0], gt[:, 0, 0])
        r_err = np.degrees(np.abs(np.angle(np.exp(1j * yaw))))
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
