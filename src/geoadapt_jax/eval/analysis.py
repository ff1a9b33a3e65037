"""What the evaluate stage measures, as functions of a protocol and descriptors.

``eval_protocol`` chooses, once per target, the protocol (inter-sequence over ordered run pairs,
or intra-sequence for a single run) and its rows; ``evaluate_method`` scores one method on it;
``top1_pr`` and ``pair_distances`` give the report its precision-recall curves and descriptor
distance histograms; ``pseudo_label_distances`` the ground-truth distances of pseudo-labelled
pairs. Host-side numpy on plain arrays, no stage logic.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from geoadapt_jax.eval.pr import retrieval_precision_recall
from geoadapt_jax.eval.protocols import run_pairs
from geoadapt_jax.eval.recall import topk_neighbours

__all__ = ["EvalProtocol", "eval_protocol", "evaluate_method", "finite_distance", "pair_distances",
           "pseudo_label_distances", "scancontext_rank_fns", "sgv_description", "sgv_rank_fns", "top1_pr"]


@dataclasses.dataclass(frozen=True)
class EvalProtocol:
    """What the evaluate stage measures on a target, chosen once from its runs and splits.

    kind: "inter_sequence" (queries of one run against the database clouds of another, every
      ordered pair of runs; Wild-Places test regions, NCLT's and ALITA's query / database splits)
      or "intra_sequence" (one run: LoGG3D-Net's protocol, a query against every scan at least
      ``time_window`` seconds older).
    rows: [R] target indices evaluated; per row: positions [R, 3] m, run_ids [R], times [R] s,
      query [R] bool, database [R] bool.
    radius: a retrieval is correct within it (m); t_pos / t_neg: precision-recall thresholds (m);
    time_window: seconds (intra-sequence only).
    """

    kind: str
    rows: np.ndarray
    positions: np.ndarray
    run_ids: np.ndarray
    times: np.ndarray
    query: np.ndarray
    database: np.ndarray
    radius: float
    t_pos: float
    t_neg: float
    time_window: float

    def separated(self, i, j) -> np.ndarray:
        """Row pairs that may be a query and its match: other runs (inter-sequence), or at least
        time_window seconds apart (intra-sequence)."""
        if self.kind == "inter_sequence":
            return self.run_ids[i] != self.run_ids[j]
        return np.abs(self.times[i] - self.times[j]) >= self.time_window

    def describe(self, sgv_top_k: int) -> str:
        r = f"{self.radius:g}"
        if self.kind == "intra_sequence":
            return (
                f"Intra-sequence (LoGG3D-Net's protocol; the target has a single run): a query counts only with at "
                f"least {self.time_window:g} s of the run before it, and its database is every scan at least "
                f"{self.time_window:g} s older; it is a revisit if that database holds a scan within {r} m. R@N: of "
                f"the revisit queries, those with a scan within {r} m among their top N (R@1% uses the top "
                f"max(round(S/100), 1) of the S scans). F1-max over 1000 thresholds on the top-1 distance: true "
                f"positive within {self.t_pos:g} m, false positive beyond {self.t_neg:g} m, in between ignored. SGV "
                f"re-ranks the top {sgv_top_k} by v^T M v / N.")
        db_all = bool(self.database.all())
        db = "all of run i" if db_all else "run i's clouds of the database split"
        q = "run j's clouds inside the test regions" if db_all else "run j's clouds of the query split"
        return (
            f"Inter-sequence: every ordered pair of runs (i, j), i != j, that has database and query clouds; "
            f"queries are {q}, the database is {db}; a query is correct if a retrieved database cloud lies within "
            f"{r} m; R@1% uses the top max(round(N_db/100), 1). Recalls are averaged over run pairs. SGV re-ranks "
            f"the top {sgv_top_k} by v^T M v / N.")


def eval_protocol(target, e) -> EvalProtocol:
    """The evaluation protocol of a labelled target.

    Args:
      target: a labelled dataset (``data.ScanDataset``): runs (``sequence``), ``splits``,
        ``timestamps``, ``positions()``.
      e: the experiment's eval section with its defaults filled in (``train.config.EvalSection``,
        or the mapping ``train.config.resolve(config, "eval")``): ``protocol``, ``radius``,
        ``t_pos``, ``t_neg``, ``time_window``.

    Raises ValueError, before any work, when the target has nothing to evaluate: no query or
    no database cloud, or an inter-sequence protocol asked of a single run.
    """
    if dataclasses.is_dataclass(e):
        e = dataclasses.asdict(e)
    kind = e["protocol"]
    if kind not in ("auto", "inter_sequence", "intra_sequence"):
        raise ValueError(f"eval.protocol must be 'auto', 'inter_sequence' or 'intra_sequence', got {kind!r}")
    seq = np.asarray(target.sequence)
    if kind == "auto":
        kind = "intra_sequence" if len(np.unique(seq)) == 1 else "inter_sequence"
    splits = target.splits
    name = getattr(target, "name", "target")
    if kind == "inter_sequence":
        q = np.asarray(splits.get("query", np.zeros(0, np.int64)), np.int64)
        db = np.asarray(splits.get("database", np.arange(len(target))), np.int64)
        rows = np.union1d(q, db)
        query, database = np.isin(rows, q), np.isin(rows, db)
        if not query.any():
            raise ValueError(
                f"evaluate: target {name!r} has no query clouds (split 'query' is empty or missing; "
                f"splits: { {k: len(v) for k, v in splits.items()} }). Wild-Places needs its test regions "
                f"(ROOT/<Env>/test_regions.json or the dataset's test_regions argument); NCLT and ALITA name "
                f"their query runs. A single-run target takes --config.eval.protocol=intra_sequence.")
        if len(np.unique(seq[rows])) < 2:
            raise ValueError(f"evaluate: the inter-sequence protocol needs two runs, target {name!r} has one "
                             f"(use --config.eval.protocol=intra_sequence or auto)")
    else:
        rows = np.arange(len(target))
        query = database = np.ones(rows.size, bool)
    tw = e["time_window"]
    if tw is None:
        tw = float((getattr(target, "meta", None) or {}).get("time_window") or 30.0)
    times = np.asarray(target.timestamps, np.float64)[rows]
    if kind == "intra_sequence":
        if len(np.unique(seq)) > 1:
            raise ValueError(f"evaluate: the intra-sequence protocol reads one run, target {name!r} has "
                             f"{len(np.unique(seq))} (use eval.protocol=inter_sequence or auto)")
        query = times - times.min() >= float(tw)
        if not query.any():
            raise ValueError(f"evaluate: target {name!r} spans {np.ptp(times):.1f} s, less than the "
                             f"intra-sequence time window of {float(tw):g} s: no scan can be a query")
    return EvalProtocol(kind, rows, target.positions()[rows], seq[rows], times, query, database,
                        float(e["radius"]), float(e["t_pos"]), float(e["t_neg"]), float(tw))


def pair_distances(desc, proto: EvalProtocol, rng, max_pairs=20000):
    """L2 descriptor distances of ground-truth positive and negative pairs (Fig. 2): positives
    within t_pos, negatives beyond t_neg, both separated as the protocol's queries and matches."""
    from scipy.spatial import cKDTree

    pos = proto.positions
    qi = np.flatnonzero(proto.query)
    tree = cKDTree(pos[:, :2])
    pos_pairs = []
    for i in qi:
        for j in tree.query_ball_point(pos[i, :2], proto.t_pos):
            if proto.separated(i, j):
                pos_pairs.append((i, j))
    pos_pairs = np.asarray(pos_pairs, np.int64).reshape(-1, 2)
    if len(pos_pairs) > max_pairs:
        pos_pairs = pos_pairs[rng.choice(len(pos_pairs), max_pairs, replace=False)]
    a = rng.choice(qi, size=max(len(pos_pairs), 1) * 2)
    b = rng.integers(0, len(pos), size=a.size)
    far = np.linalg.norm(pos[a, :2] - pos[b, :2], axis=1) >= proto.t_neg
    neg_pairs = np.stack([a[far], b[far]], 1)[: max(len(pos_pairs), 1)]
    d = lambda pp: np.linalg.norm(desc[pp[:, 0]] - desc[pp[:, 1]], axis=1) if len(pp) else np.zeros(0)  # noqa: E731
    return d(pos_pairs), d(neg_pairs)


def top1_pr(desc, proto: EvalProtocol, top1=None):
    """Precision-recall of top-1 retrieval over every ordered (database run, query run) pair,
    queries pooled (inter-sequence).

    top1: for a method that ranks rather than compares descriptors (SGV, ScanContext), the
    list of (q_rows [Q], db_rows [B], idx [Q] into db_rows, dist [Q]) its rank function saw, one
    per run pair, with dist its top-1 distance (smaller = more alike; -score for SGV); default
    L2 retrieval on ``desc``.
    """
    if top1 is None:
        top1 = []
        for _, _, _, q, db in run_pairs(proto.run_ids, proto.query, proto.database):
            idx, dist = topk_neighbours(desc[q], desc[db], 1)
            top1.append((q, db, idx[:, 0], dist[:, 0]))
    d1, g1, rev = [], [], []
    pos = proto.positions
    for q, db, idx, dist in top1:
        geo = np.linalg.norm(pos[q, None, :2] - pos[None, db, :2], axis=-1)
        d1.append(np.asarray(dist, np.float64))  # inf (an empty slot): never predicted positive
        g1.append(geo[np.arange(q.size), np.maximum(np.asarray(idx), 0)])
        rev.append(geo.min(axis=1) <= proto.t_pos)
    return retrieval_precision_recall(np.concatenate(d1), np.concatenate(g1), np.concatenate(rev), t_pos=proto.t_pos,
                                      t_neg=proto.t_neg)


def finite_distance(d) -> np.ndarray:
    """Top-1 distances with empty slots (inf) put just beyond the largest finite one."""
    d = np.asarray(d, np.float64)
    fin = np.isfinite(d)
    return np.where(fin, d, (d[fin].max() + 1.0) if fin.any() else 1.0)


def evaluate_method(proto: EvalProtocol, desc=None, inter_rank=None, intra_rank=None) -> dict:
    """One method on the protocol: {"R@1", "R@5", "R@1%", ["F1max"], "curve" (intra only)}.

    desc: [R, D] descriptors of the protocol's rows; inter_rank / intra_rank: the rank functions
    of a method that ranks rather than compares descriptors (``protocols.evaluate_inter_sequence``'s
    and ``evaluate_intra_sequence``'s ``rank_fn``).
    """
    from geoadapt_jax import eval as ev

    if proto.kind == "inter_sequence":
        r = ev.evaluate_inter_sequence(desc, proto.positions, proto.run_ids, proto.query, radius=proto.radius,
                                       rank_fn=inter_rank, database_mask=None if proto.database.all() else proto.database)
        return {k: float(r[k]) for k in ("R@1", "R@5", "R@1%")}
    r = ev.evaluate_intra_sequence(desc, proto.positions, proto.times, time_window=proto.time_window,
                                   revisit_radius=proto.radius, t_neg=proto.t_neg, rank_fn=intra_rank)
    out = {k: float(r[k]) for k in ("R@1", "R@5", "R@1%", "F1max")}
    out["num_queries"], out["num_revisits"] = int(r["num_queries"]), int(r["num_revisits"])
    return {**out, "curve": r["curve"]}


def pseudo_label_distances(labels, positions):
    """Ground-truth distances of the pseudo-labelled pairs of the anchors kept for training.

    Args:
      labels: ``pseudo_labels.PseudoLabels``.
      positions: [num_clouds, 2|3] float, metres, indexed by cloud id.

    Returns:
      (positives [P], negatives [M]) float64 metres, anchor to candidate (the listed,
      scored negatives), the pairs and distances ``pseudo_labels.statistics`` counts.
    """
    p = np.asarray(positions, np.float64)
    keep = ~np.asarray(labels.excluded, bool)
    d = np.linalg.norm(p[np.asarray(labels.anchors)][:, None, :] - p[np.asarray(labels.candidates)], axis=-1)
    return d[np.asarray(labels.positive, bool) & keep[:, None]], d[np.asarray(labels.negative, bool) & keep[:, None]]


def sgv_description(sgv: dict) -> str:
    """One sentence of the report's protocol note on SGV re-ranking (``sgv``: the keyword
    arguments of ``rerank.sgv_rerank``)."""
    return (f"SGV: {sgv['num_iters']} power iterations, d_thr {sgv['d_thr']:g} m, the first {sgv['num_corr']} points "
            f"of the query matched to their nearest neighbours in the candidate's local features, "
            + ("each feature channel L2-normalised over its cloud's points first (SpectralGV)."
               if sgv["normalize"] == "channels" else "features as given (no normalisation)."))


def sgv_rank_fns(desc, src: dict, sgv: dict, seen: list, memo: dict | None = None):
    """(inter_rank, intra_rank) of SGV re-ranking for :func:`evaluate_method`.

    Args:
      desc: [R, D] global descriptors of the protocol's rows (the first retrieval).
      src: {"xyz" [R, N, 3], "local" [R, N, C], "mask" [R, N]} of the rows (local features of the
        source model's decoder, which adaptation leaves untouched).
      sgv: keyword arguments of ``rerank.sgv_rerank`` (``k`` re-ranked, ``d_thr``, ...).
      seen: receives the top-1 (q_rows, db_rows, idx, -score) of every inter-sequence run pair,
        for :func:`top1_pr`.
      memo: optional dict of SGV pair scores keyed by (query row, database row), shared by the
        rank functions of several descriptors re-ranked on the same ``src`` and ``sgv``: a pair
        that two rankings both retrieve is scored once (``rerank.sgv_rerank``'s memo).
    """
    from geoadapt_jax.eval import rerank

    k = int(sgv["k"])

    def ids(q_rows, db_rows):
        if memo is None:
            return {}
        return {"memo": memo, "query_ids": np.asarray(q_rows).reshape(-1), "db_ids": np.asarray(db_rows).reshape(-1)}

    def inter_rank(q_rows, db_rows, depth):
        idx, _ = topk_neighbours(desc[q_rows], desc[db_rows], max(depth, k))
        rr = rerank.sgv_rerank(idx, src["xyz"][q_rows], src["local"][q_rows], src["mask"][q_rows],
                               src["xyz"][db_rows], src["local"][db_rows], src["mask"][db_rows], **sgv,
                               **ids(q_rows, db_rows))
        seen.append((q_rows, db_rows, rr.rankings[:, 0], -rr.scores[:, 0].astype(np.float64)))
        return rr.rankings[:, :depth]

    def intra_rank(q_rows, db_valid, depth):
        idx, _ = topk_neighbours(desc[q_rows], desc, max(depth, k), db_valid=db_valid)
        rr = rerank.sgv_rerank(idx, src["xyz"][q_rows], src["local"][q_rows], src["mask"][q_rows],
                               src["xyz"], src["local"], src["mask"], **sgv,
                               **ids(q_rows, np.arange(len(src["xyz"]))))
        return rr.rankings[:, :depth], finite_distance(-rr.scores[:, 0])

    return inter_rank, intra_rank


def scancontext_rank_fns(scs, sc_cfg, seen: list):
    """(inter_rank, intra_rank) of ScanContext retrieval for :func:`evaluate_method`.

    scs: [R, rings, sectors] ScanContext descriptors of the protocol's rows
    (``scancontext.describe_many``); sc_cfg: its ``ScanContextConfig``; seen: receives the top-1
    of every inter-sequence run pair, for :func:`top1_pr`.
    """
    from geoadapt_jax.eval import scancontext as sc

    def inter_rank(q_rows, db_rows, depth):
        m = sc.retrieve(scs[q_rows], scs[db_rows], sc_cfg, num_candidates=max(depth, sc_cfg.num_candidates))
        seen.append((q_rows, db_rows, np.asarray(m.idx)[:, 0], np.asarray(m.dist, np.float64)[:, 0]))
        return np.asarray(m.idx)[:, :depth]

    def intra_rank(q_rows, db_valid, depth):
        m = sc.retrieve(scs[q_rows], scs, sc_cfg, num_candidates=max(depth, sc_cfg.num_candidates), db_valid=db_valid)
        return np.asarray(m.idx)[:, :depth], finite_distance(np.asarray(m.dist)[:, 0])

    return inter_rank, intra_rank
