"""Precision-recall curves and F1-max, for pair classification and for retrieval.

Two kinds of decision are swept over a threshold:
* binary pair classification (``precision_recall``): a pair is predicted positive when its
  score is >= t (GCC betas: higher means "same place") or, with ``greater_is_positive=False``,
  when it is <= t (distances); labels say which pairs truly are positives;
* place-recognition retrieval (``retrieval_precision_recall``, the LoGG3D-Net protocol): a
  query predicts a revisit when its top-1 descriptor distance is <= t; the prediction is a true
  positive if the top-1 lies within ``t_pos`` metres, a false positive if it lies beyond
  ``t_neg`` metres (in between: counted as neither); a query that predicts no revisit although
  it has one within ``t_pos`` is a false negative.

Conventions: precision is 1 where nothing is predicted positive (the curve's end point),
recall is 0 where there is nothing to recall, F1 is 0 where precision + recall is 0.
Host-side numpy float64; counts come from sorted arrays and ``searchsorted`` so a sweep of
T thresholds over P items costs O((P + T) log P).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["PRCurve", "f1_max", "precision_recall", "retrieval_precision_recall"]


@dataclasses.dataclass(frozen=True)
class PRCurve:
    """A precision-recall sweep.

    Fields (all [T] float64, one entry per threshold, thresholds ascending):
      thresholds, precision, recall, f1.
    """

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    f1: np.ndarray


def _count_le(sorted_vals: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.searchsorted(sorted_vals, t, side="right")


def _count_ge(sorted_vals: np.ndarray, t: np.ndarray) -> np.ndarray:
    return sorted_vals.size - np.searchsorted(sorted_vals, t, side="left")


def _curve(thresholds, tp, fp, fn) -> PRCurve:
    tp, fp, fn = (np.asarray(a, np.float64) for a in (tp, fp, fn))
    pred = tp + fp
    precision = np.where(pred > 0, tp / np.maximum(pred, 1.0), 1.0)
    actual = tp + fn
    recall = np.where(actual > 0, tp / np.maximum(actual, 1.0), 0.0)
    denom = precision + recall
    f1 = np.where(denom > 0, 2.0 * precision * recall / np.where(denom > 0, denom, 1.0), 0.0)
    return PRCurve(np.asarray(thresholds, np.float64), precision, recall, f1)


def _thresholds(values: np.ndarray, thresholds, num_thresholds) -> np.ndarray:
    if thresholds is not None:
        return np.sort(np.asarray(thresholds, np.float64).ravel())
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        raise ValueError("precision-recall: no finite scores to place thresholds on")
    if num_thresholds is None:
        return np.unique(finite)
    if num_thresholds < 2:
        raise ValueError(f"num_thresholds must be >= 2, got {num_thresholds}")
    return np.linspace(finite.min(), finite.max(), int(num_thresholds))


def precision_recall(scores, labels, *, greater_is_positive: bool = True, thresholds=None,
                     num_thresholds: int | None = None) -> PRCurve:
    """Precision-recall of a binary classifier swept over a threshold.

    Args:
      scores: [P] float, one score per pair (e.g. GCC beta in (0, 1), or a distance).
      labels: [P] bool, True for true positives (same place).
      greater_is_positive: predict positive when score >= t (True) or score <= t (False).
      thresholds: explicit thresholds; else ``num_thresholds`` evenly spaced between the
        smallest and largest score; else every distinct score (the exact curve).
    """
    s = np.asarray(scores, np.float64).ravel()
    y = np.asarray(labels, bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"precision_recall: scores {s.shape} and labels {y.shape} differ in shape")
    t = _thresholds(s, thresholds, num_thresholds)
    pos, neg = np.sort(s[y]), np.sort(s[~y])
    count = _count_ge if greater_is_positive else _count_le
    tp, fp = count(pos, t), count(neg, t)
    return _curve(t, tp, fp, pos.size - tp)


def retrieval_precision_recall(top1_desc_dist, top1_geo_dist, is_revisit, *, t_pos: float = 3.0,
                               t_neg: float = 20.0, thresholds=None,
                               num_thresholds: int | None = 1000) -> PRCurve:
    """Precision-recall of revisit detection by top-1 descriptor distance (LoGG3D protocol).

    Args:
      top1_desc_dist: [Q] float, descriptor distance of each query's top-1 (inf: no candidate,
        never predicted positive).
      top1_geo_dist: [Q] float, metres between the query and its top-1.
      is_revisit: [Q] bool, the query has a database cloud within ``t_pos``.
      t_pos, t_neg: true positive within t_pos (inclusive); false positive beyond t_neg.
      thresholds / num_thresholds: as in ``precision_recall`` (default 1000 evenly spaced
        between the smallest and largest finite top-1 distance).
    """
    d = np.asarray(top1_desc_dist, np.float64).ravel()
    g = np.asarray(top1_geo_dist, np.float64).ravel()
    r = np.asarray(is_revisit, bool).ravel()
    if not (d.shape == g.shape == r.shape):
        raise ValueError(f"retrieval_precision_recall: shapes differ: {d.shape}, {g.shape}, {r.shape}")
    t = _thresholds(d, thresholds, num_thresholds)
    tp = _count_le(np.sort(d[g <= t_pos]), t)
    fp = _count_le(np.sort(d[g > t_neg]), t)
    rev = np.sort(d[r])
    fn = rev.size - _count_le(rev, t)
    return _curve(t, tp, fp, fn)


def f1_max(curve: PRCurve) -> tuple[float, float]:
    """Largest F1 over the sweep and the threshold reaching it (the first if several)."""
    i = int(np.argmax(curve.f1))
    return float(curve.f1[i]), float(curve.thresholds[i])
