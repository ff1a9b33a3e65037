"""Retrieval + GCC scoring + thresholds in one call: the pseudo-labels of a target split."""

from __future__ import annotations

import time

from geoadapt_jax.pseudo_labels.labels import PseudoLabels, label_pairs
from geoadapt_jax.pseudo_labels.retrieval import retrieve_topk
from geoadapt_jax.pseudo_labels.scoring import score_candidates

__all__ = ["generate_pseudo_labels"]


def generate_pseudo_labels(global_desc, xyz, local, mask, gcc_params, gcc_cfg, *, k: int = 50,
                           alpha_pos: float = 0.95, alpha_neg: float = 0.2, retrieval_chunk: int = 1024,
                           pair_chunk: int = 256, progress: bool = True, score_fn=None,
                           mesh=None, timings=None, workers: int | None = None,
                           match_points: int | None = None) -> PseudoLabels:
    """Retrieval + GCC scoring + thresholds in one call (arrays as in the functions above;
    ``mesh``: optional device mesh for both, see ``retrieve_topk`` / ``score_candidates``;
    ``workers`` and ``match_points`` as ``score_candidates``).

    ``timings``: optional dict; the wall seconds of each part are added to its "retrieval",
    "gather", "gcc" and "labelling" entries (``score_candidates`` splits gather / gcc).
    """
    clock = {} if timings is None else timings
    t0 = time.perf_counter()
    idx, _ = retrieve_topk(global_desc, k=k, chunk=retrieval_chunk, exclude_self=True, mesh=mesh)
    clock["retrieval"] = clock.get("retrieval", 0.0) + time.perf_counter() - t0
    beta = score_candidates(gcc_params, gcc_cfg, xyz, local, mask, idx, chunk=pair_chunk, progress=progress,
                            score_fn=score_fn, mesh=mesh, timings=clock, workers=workers,
                            match_points=match_points)
    t0 = time.perf_counter()
    labels = label_pairs(idx, beta, alpha_pos, alpha_neg)
    clock["labelling"] = clock.get("labelling", 0.0) + time.perf_counter() - t0
    return labels
