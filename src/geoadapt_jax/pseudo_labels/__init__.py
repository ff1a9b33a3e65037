"""Pseudo-labels on the target domain: retrieval by global descriptor, GCC scoring, thresholds.

For every target cloud a (the *anchor*), its K (50) nearest clouds by L2 distance between
global descriptors are the candidates; the Geometric Consistency Classifier gives each pair
(a, b) a likelihood beta; ``beta >= alpha_pos`` (0.95) makes b a positive of a,
``beta <= alpha_neg`` (0.2) a negative, anything between neither (both bounds inclusive). An
anchor without at least one positive *and* one negative is excluded from re-training. Labels
are directional: b being a positive of a says nothing about a's own list.

Ground truth is never used here except by ``statistics``, which measures the labels' precision
against poses when they are given (a diagnostic that is reported, never trained on).

Retrieval runs jitted on the device in fixed-size chunks of anchors (the last chunk padded), so
memory is O(chunk x S) and there is one compilation per (chunk, S, D, K).

With ``mesh`` (a ``distributed.make_mesh`` mesh) the same jitted functions run data-parallel:
retrieval splits each chunk of queries over the devices (database replicated) and GCC scoring
splits each call's anchors (parameters replicated; each device scores its anchors against all
their candidates); chunks are rounded up to a multiple of the device count. ``mesh=None`` keeps
the single-device path.

Modules, by concern:
  retrieval  ``retrieve_topk``: the K candidates of every cloud.
  scoring    ``score_candidates``: GCC likelihood of every (anchor, candidate) pair.
  labels     ``PseudoLabels`` (file, lists, ``data.PairLabels``), ``label_pairs``, ``statistics``.
  generate   ``generate_pseudo_labels``: the three above in one call.
  parts      ``pseudo_label_shard`` / ``merge_pseudo_label_parts``: one part file per process.
"""

from geoadapt_jax.pseudo_labels.generate import generate_pseudo_labels
from geoadapt_jax.pseudo_labels.labels import PseudoLabels, label_pairs, statistics
from geoadapt_jax.pseudo_labels.parts import (
    PART_PATTERN,
    merge_pseudo_label_parts,
    pseudo_label_part_path,
    pseudo_label_shard,
)
from geoadapt_jax.pseudo_labels.retrieval import retrieve_topk
from geoadapt_jax.pseudo_labels.scoring import default_workers, score_candidates

__all__ = [
    "PART_PATTERN",
    "PseudoLabels",
    "default_workers",
    "generate_pseudo_labels",
    "label_pairs",
    "merge_pseudo_label_parts",
    "pseudo_label_part_path",
    "pseudo_label_shard",
    "retrieve_topk",
    "score_candidates",
    "statistics",
]
