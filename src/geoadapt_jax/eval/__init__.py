"""Evaluation: recall@N, precision-recall and F1, the benchmark protocols, SGV re-ranking and
the ScanContext baseline. Host-side metrics on plain arrays; the device work (SGV scoring) is
jitted in ``rerank``."""

from geoadapt_jax.eval import scancontext
from geoadapt_jax.eval.pr import PRCurve, f1_max, precision_recall, retrieval_precision_recall
from geoadapt_jax.eval.protocols import (
    RADIUS,
    average_results,
    evaluate_inter_sequence,
    evaluate_intra_sequence,
    evaluate_query_database,
    run_pairs,
)
from geoadapt_jax.eval.recall import (
    RecallResult,
    evaluate_rankings,
    one_percent,
    recall_at_n,
    recall_from_rankings,
    retrieval_result,
    topk_neighbours,
)
from geoadapt_jax.eval.rerank import RerankResult, pair_sgv_scores, sgv_rerank

__all__ = [
    "PRCurve",
    "RADIUS",
    "RecallResult",
    "RerankResult",
    "average_results",
    "evaluate_inter_sequence",
    "evaluate_intra_sequence",
    "evaluate_query_database",
    "evaluate_rankings",
    "f1_max",
    "one_percent",
    "pair_sgv_scores",
    "precision_recall",
    "recall_at_n",
    "recall_from_rankings",
    "run_pairs",
    "retrieval_precision_recall",
    "retrieval_result",
    "scancontext",
    "sgv_rerank",
    "topk_neighbours",
]
