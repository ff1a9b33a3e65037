"""The benchmarks' evaluation protocols on top of recall@N and precision-recall.

* ``evaluate_query_database``: one query set against one database (ALITA, NCLT; radius 5 m for
  ALITA, 3 m otherwise); with several (query, database) sets the recalls are averaged over
  the sets (``average_results``).
* ``evaluate_inter_sequence``: Wild-Places. For every ordered pair of runs (i, j), i != j,
  of the same environment, the queries are run j's clouds inside the test regions and the
  database is every cloud of run i; recalls are averaged over the pairs of an environment
  (pairs without any evaluable query left out), then over environments.
* ``evaluate_intra_sequence``: LoGG3D-Net's protocol for a single sequence (users' own data).
  Query i counts only if at least ``time_window`` seconds of its sequence precede it; its
  database is every scan at least ``time_window`` seconds older; it is a revisit if that
  database holds a scan within ``revisit_radius``; the top-1 is a true positive within
  ``revisit_radius`` and a false positive beyond ``t_neg`` (in between ignored); F1-max over
  1000 thresholds on the top-1 descriptor distance.

See docs/evaluation.md for the exact statement. Host-side numpy.
"""

from __future__ import annotations

import numpy as np

from geoadapt_jax.eval.pr import f1_max, retrieval_precision_recall
from geoadapt_jax.eval.recall import evaluate_rankings, retrieval_result, topk_neighbours

__all__ = [
    "RADIUS",
    "average_results",
    "evaluate_inter_sequence",
    "evaluate_intra_sequence",
    "evaluate_query_database",
    "run_pairs",
]

# True-match radius per target benchmark (metres), as in the paper.
RADIUS = {"alita": 5.0, "nclt": 3.0, "wild_places": 3.0, "kitti": 3.0, "mulran": 3.0, "synthetic": 3.0}


def evaluate_query_database(query_desc, db_desc, query_pos, db_pos, radius: float = 3.0, ns=(1, 5), *,
                            rankings=None, chunk: int = 1024) -> dict:
    """Recall@N of one query set against one database.

    Args:
      query_desc: [Q, D], db_desc: [B, D] float global descriptors.
      query_pos: [Q, 2|3], db_pos: [B, 2|3] float positions (metres).
      radius: true-match radius (``RADIUS["alita"]`` = 5 m, else 3 m).
      rankings: optional [Q, K] precomputed rankings (re-ranked, ScanContext); the descriptors
        are then unused and may be None.

    Returns:
      {"R@1", "R@5", "R@1%"} in percent plus "num_queries" and "num_evaluated".
    """
    if rankings is None:
        res = retrieval_result(query_desc, db_desc, query_pos, db_pos, radius, ns, chunk=chunk)
    else:
        res = evaluate_rankings(rankings, query_pos, db_pos, radius, ns)
    return {**res.recalls, "num_queries": res.num_queries, "num_evaluated": res.num_evaluated}


def average_results(results) -> dict:
    """Mean of recall dicts, key by key (counts are summed); sets with nothing evaluated are
    left out of the means."""
    results = [r for r in results if r.get("num_evaluated", 1) > 0]
    if not results:
        return {}
    out = {}
    for key in results[0]:
        vals = [r[key] for r in results]
        out[key] = int(sum(vals)) if key.startswith("num_") else float(np.mean(vals))
    out["num_sets"] = len(results)
    return out


def run_pairs(run_ids, query_mask, database_mask=None, environment_ids=None):
    """The ordered run pairs of the inter-sequence protocol, in evaluation order.

    Args:
      run_ids: [S] int or str, run of each cloud.
      query_mask: [S] bool, the cloud may be a query.
      database_mask: optional [S] bool, the cloud may be in a database (default: every cloud).
      environment_ids: optional [S]; runs are paired within an environment (default: one).

    Yields:
      (env, i, j, q_rows, db_rows) for every environment and every database run i and query run
      j != i of it that has database clouds and query clouds: q_rows [Q] and db_rows [B] int64
      cloud indices (run j's queries, run i's database clouds).
    """
    runs = np.asarray(run_ids)
    qmask = np.asarray(query_mask, bool)
    dbmask = np.ones(runs.shape[0], bool) if database_mask is None else np.asarray(database_mask, bool)
    envs = np.zeros(runs.shape[0], np.int64) if environment_ids is None else np.asarray(environment_ids)
    for env in np.unique(envs):
        env_runs = np.unique(runs[envs == env])
        for i in env_runs:  # database run
            db_rows = np.flatnonzero((envs == env) & (runs == i) & dbmask)
            if db_rows.size == 0:
                continue
            for j in env_runs:  # query run
                if i == j:
                    continue
                q_rows = np.flatnonzero((envs == env) & (runs == j) & qmask)
                if q_rows.size:
                    yield env, i, j, q_rows, db_rows


def evaluate_inter_sequence(desc, positions, run_ids, query_mask, *, environment_ids=None, radius: float = 3.0,
                            ns=(1, 5), rank_fn=None, chunk: int = 1024, database_mask=None) -> dict:
    """Inter-sequence evaluation over ordered run pairs (Wild-Places; NCLT and ALITA through
    ``database_mask``).

    Args:
      desc: [S, D] float, descriptors of every cloud of every run.
      positions: [S, 2|3] float, positions in one world frame per environment (metres).
      run_ids: [S] int or str, run of each cloud.
      query_mask: [S] bool, the cloud lies in a test region (a query candidate).
      database_mask: optional [S] bool, the cloud belongs to the database split; a run pair's
        database is the database clouds of run i (default: every cloud, as Wild-Places). With
        NCLT's or ALITA's splits (database runs and query runs) this is their query / database
        protocol, averaged over (database run, query run) pairs.
      environment_ids: optional [S], environment of each cloud (runs are only paired within an
        environment); default: one environment.
      radius: true-match radius (3 m).
      rank_fn: optional ``rank_fn(query_rows, db_rows, depth) -> [len(query_rows), depth]``
        rankings (indices into db_rows), to evaluate a non-descriptor method such as ScanContext;
        default L2 retrieval on ``desc``.

    Returns:
      {"R@1", "R@5", "R@1%" (mean over environments of the mean over pairs), "pairs": {"<env>:<i>-><j>":
      recalls}, "environments": {env: mean recalls}}; "<i>-><j>" means database run i, queries
      run j.
    """
    desc = None if desc is None else np.asarray(desc)
    pos = np.asarray(positions, np.float64)
    runs = np.asarray(run_ids)
    qmask = np.asarray(query_mask, bool)
    dbmask = np.ones(runs.shape[0], bool) if database_mask is None else np.asarray(database_mask, bool)
    envs = np.zeros(runs.shape[0], np.int64) if environment_ids is None else np.asarray(environment_ids)
    if not (pos.shape[0] == runs.shape[0] == qmask.shape[0] == envs.shape[0] == dbmask.shape[0]):
        raise ValueError(f"evaluate_inter_sequence: per-cloud arrays differ in length: positions {pos.shape[0]},"
                         f" run_ids {runs.shape[0]}, query_mask {qmask.shape[0]}, environment_ids {envs.shape[0]},"
                         f" database_mask {dbmask.shape[0]}")
    pairs, per_env = {}, {}
    env_results: dict = {}
    for env, i, j, q_rows, db_rows in run_pairs(runs, qmask, dbmask, envs):
        if rank_fn is None:
            res = evaluate_query_database(desc[q_rows], desc[db_rows], pos[q_rows], pos[db_rows], radius, ns,
                                          chunk=chunk)
        else:
            depth = max([int(n) for n in ns] + [max(int(round(db_rows.size / 100.0)), 1)])
            ranks = np.asarray(rank_fn(q_rows, db_rows, depth))
            res = evaluate_query_database(None, None, pos[q_rows], pos[db_rows], radius, ns, rankings=ranks)
        pairs[f"{env}:{i}->{j}"] = res
        env_results.setdefault(env, []).append(res)
    for env in np.unique(envs):
        mean = average_results(env_results.get(env, []))
        if mean:
            per_env[str(env)] = mean
    overall = average_results(list(per_env.values()))
    recalls = {k: v for k, v in overall.items() if k.startswith("R@")}
    return {**recalls, "pairs": pairs, "environments": per_env}


def evaluate_intra_sequence(desc, positions, timestamps, *, time_window: float = 30.0, revisit_radius: float = 3.0,
                            t_neg: float = 20.0, num_thresholds: int = 1000, chunk: int = 1024, ns=(1, 5),
                            rank_fn=None) -> dict:
    """LoGG3D-Net intra-sequence evaluation of one sequence.

    Args:
      desc: [S, D] float descriptors (may be None with ``rank_fn``); positions: [S, 2|3] float
        metres; timestamps: [S] float seconds (any order).
      time_window: seconds of exclusion (KITTI 30, MulRan 90).
      revisit_radius: a revisit / true positive within this distance (3 m, inclusive).
      t_neg: a false positive beyond this distance (20 m); between the two: ignored.
      num_thresholds: thresholds on the top-1 distance for F1-max.
      ns: the N of Recall@N reported besides R@1 (and 1%: the top max(round(S/100), 1)).
      rank_fn: optional ``rank_fn(query_rows, db_valid, depth) -> (rankings [Q, depth] int,
        top1_distance [Q] float)`` for a method that is not L2 on ``desc`` (re-ranking,
        ScanContext): rankings index all S scans best first (-1 empty), ``db_valid`` is the
        ``recall.topk_neighbours`` argument restricting each query to its database, and the
        distance (lower is more confident) is what the precision-recall thresholds sweep.

    Returns:
      {"F1max", "threshold", "R@1" (percent of revisit queries whose top-1 lies within
      revisit_radius), "R@<n>" for n in ns and "R@1%" (a revisit query counts if one of its
      top n lies within revisit_radius), "num_queries", "num_revisits", "curve": PRCurve}.
    """
    pos = np.asarray(positions, np.float64)
    t = np.asarray(timestamps, np.float64)
    d = None if desc is None else np.asarray(desc, np.float64)
    if (d is not None and d.shape[0] != pos.shape[0]) or pos.shape[0] != t.shape[0]:
        raise ValueError(f"evaluate_intra_sequence: lengths differ: desc {None if d is None else d.shape[0]}, "
                         f"positions {pos.shape[0]}, timestamps {t.shape[0]}")
    if d is None and rank_fn is None:
        raise ValueError("evaluate_intra_sequence: pass descriptors or a rank_fn")
    qrows = np.flatnonzero(t - t.min() >= time_window) if t.size else np.zeros(0, np.int64)
    pct = max(int(round(pos.shape[0] / 100.0)), 1)
    depth = max([1, pct] + [int(n) for n in ns])

    def allowed(a, b, rows=qrows):
        # A query's database: scans at least time_window seconds older than it.
        return t[None, :] <= (t[rows[a:b]] - time_window)[:, None]

    if rank_fn is None:
        idx, dist = topk_neighbours(d[qrows], d, depth, chunk=chunk, db_valid=allowed)
        top1 = dist[:, 0] if dist.size else np.zeros(0)
    else:
        idx, top1 = rank_fn(qrows, allowed, depth)
        idx, top1 = np.asarray(idx, np.int64).reshape(qrows.size, -1), np.asarray(top1, np.float64).reshape(-1)
    has_db = idx[:, 0] >= 0 if idx.size else np.zeros(qrows.size, bool)
    qrows, idx, top1 = qrows[has_db], idx[has_db], top1[has_db]
    if qrows.size == 0:
        nan = float("nan")
        return {"F1max": nan, "threshold": nan, "R@1": nan, **{f"R@{int(n)}": nan for n in ns}, "R@1%": nan,
                "num_queries": 0, "num_revisits": 0, "curve": None}
    geo = np.where(idx >= 0, np.linalg.norm(pos[qrows, None] - pos[np.maximum(idx, 0)], axis=-1), np.inf)
    geo_top1 = geo[:, 0]
    is_revisit = np.zeros(qrows.size, bool)
    for start in range(0, qrows.size, chunk):
        rows = qrows[start:start + chunk]
        g = np.linalg.norm(pos[rows][:, None, :] - pos[None, :, :], axis=-1)
        ok = t[None, :] <= (t[rows] - time_window)[:, None]
        is_revisit[start:start + chunk] = ((g <= revisit_radius) & ok).any(axis=1)
    curve = retrieval_precision_recall(top1, geo_top1, is_revisit, t_pos=revisit_radius, t_neg=t_neg,
                                       num_thresholds=num_thresholds)
    f1, thr = f1_max(curve)
    n_rev = int(is_revisit.sum())

    def recall(n):
        hit = (geo[:, :n] <= revisit_radius).any(axis=1)
        return 100.0 * float((is_revisit & hit).sum()) / n_rev if n_rev else float("nan")

    return {"F1max": f1, "threshold": thr, "R@1": recall(1), **{f"R@{int(n)}": recall(int(n)) for n in ns},
            "R@1%": recall(pct), "num_queries": int(qrows.size), "num_revisits": n_rev, "curve": curve}
