"""Pseudo-labels from GCC likelihoods: thresholds, the labels' file, lists for training, statistics.

``beta >= alpha_pos`` (0.95) makes a candidate a positive of its anchor, ``beta <= alpha_neg``
(0.2) a negative, anything between neither (both bounds inclusive). An anchor without at least
one positive *and* one negative is excluded from re-training. Labels are directional.

Ground truth is never used here except by ``statistics``, which measures the labels' precision
against poses when they are given (a diagnostic that is reported, never trained on).
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

__all__ = ["PseudoLabels", "label_pairs", "statistics"]


@dataclasses.dataclass(frozen=True)
class PseudoLabels:
    """Pseudo-labels of S target clouds with K candidates each.

    Fields:
      anchors: [S] int64, the cloud id of each row (row i labels cloud ``anchors[i]``).
      candidates: [S, K] int64, candidate cloud ids (same id space as ``anchors``).
      betas: [S, K] float32, GCC pair likelihoods.
      positive: [S, K] bool, beta >= alpha_pos.
      negative: [S, K] bool, beta <= alpha_neg.
      excluded: [S] bool, row has no positive or no negative; not used as an anchor.
      alpha_pos, alpha_neg: the thresholds used.
    """

    anchors: np.ndarray
    candidates: np.ndarray
    betas: np.ndarray
    positive: np.ndarray
    negative: np.ndarray
    excluded: np.ndarray
    alpha_pos: float = 0.95
    alpha_neg: float = 0.2

    @property
    def num_clouds(self) -> int:
        return int(self.anchors.shape[0])

    def save(self, path) -> None:
        """Write an .npz atomically (``atomic.write_bytes``: a temporary file beside it, then a rename)."""
        import io

        from geoadapt_jax import atomic

        buf = io.BytesIO()
        np.savez(buf, anchors=self.anchors, candidates=self.candidates, betas=self.betas,
                 positive=self.positive, negative=self.negative, excluded=self.excluded,
                 alpha_pos=np.float64(self.alpha_pos), alpha_neg=np.float64(self.alpha_neg))
        atomic.write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path) -> "PseudoLabels":
        """Read labels written by ``save``.

        Raises DataFormatError naming the file when it is not such a file: truncated or damaged
        (the zip's CRC-32 of every member is checked as it is read), a field missing, or fields
        whose shapes disagree.
        """
        import zipfile

        from geoadapt_jax.io import DataFormatError

        need = ("anchors", "candidates", "betas", "positive", "negative", "excluded", "alpha_pos", "alpha_neg")
        try:
            with np.load(os.fspath(path), allow_pickle=False) as z:
                missing = [n for n in need if n not in z.files]
                if missing:
                    raise DataFormatError(f"{path}: not a pseudo-label file, missing {missing} (has {z.files})")
                arrays = {n: z[n] for n in need}
        except DataFormatError:
            raise
        except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
            if isinstance(e, FileNotFoundError):
                raise
            raise DataFormatError(f"{path}: expected a pseudo-label .npz written by PseudoLabels.save, could not read "
                                  f"it (truncated or damaged: {type(e).__name__}: {e})") from e
        s, k = arrays["candidates"].shape if arrays["candidates"].ndim == 2 else (-1, -1)
        if s < 0 or any(arrays[n].shape != (s, k) for n in ("betas", "positive", "negative")) \
                or arrays["anchors"].shape != (s,) or arrays["excluded"].shape != (s,):
            raise DataFormatError(f"{path}: pseudo-label fields disagree in shape "
                                  f"({ {n: arrays[n].shape for n in need[:6]} })")
        return cls(anchors=arrays["anchors"], candidates=arrays["candidates"], betas=arrays["betas"],
                   positive=arrays["positive"], negative=arrays["negative"], excluded=arrays["excluded"],
                   alpha_pos=float(arrays["alpha_pos"]), alpha_neg=float(arrays["alpha_neg"]))

    def to_lists(self, num: int | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Positives and negatives of every anchor for training.

        Args:
          num: number of clouds in the id space (default: largest id + 1).

        Returns ``(positives, negatives)``: two lists of length ``num`` indexed by cloud id, each
        an int64 array of candidate ids; excluded anchors (and ids without a row) get empty arrays.
        """
        top = int(max(self.anchors.max(initial=-1), self.candidates.max(initial=-1))) + 1
        num = top if num is None else int(num)
        if num < top:
            raise ValueError(f"to_lists: num={num} is smaller than the largest cloud id + 1 ({top})")
        empty = np.zeros(0, np.int64)
        positives, negatives = [empty] * num, [empty] * num
        for row in np.flatnonzero(~self.excluded):
            a = int(self.anchors[row])
            positives[a] = self.candidates[row][self.positive[row]].astype(np.int64)
            negatives[a] = self.candidates[row][self.negative[row]].astype(np.int64)
        return positives, negatives

    def to_pair_labels(self, num: int | None = None, negatives: str = "listed"):
        """The labels as ``data.PairLabels`` for the tuple batcher.

        Args:
          num: number of clouds in the id space (default: largest id + 1).
          negatives: "listed" (the paper): an anchor's negatives are its candidates with
            beta <= alpha_neg, every other cloud is neither. "unretrieved": in addition, every
            cloud outside the anchor's K candidates is a negative (the descriptor did not even
            retrieve it), so only the anchor's positives and its undecided candidates are not
            negatives. Either way only non-excluded anchors have positives.
        """
        from geoadapt_jax.data.mining import PairLabels

        positives, negs = self.to_lists(num)
        if negatives == "listed":
            return PairLabels.from_explicit(len(positives), positives, negs)
        if negatives != "unretrieved":
            raise ValueError(f"to_pair_labels: negatives must be 'listed' or 'unretrieved', got {negatives!r}")
        n = len(positives)
        rows_p = np.concatenate([np.full(len(p), i, np.int64) for i, p in enumerate(positives)] + [np.zeros(0, np.int64)])
        cols_p = np.concatenate(list(positives) + [np.zeros(0, np.int64)])
        # Non-negatives: every candidate that is not a listed negative (positives and undecided).
        keep = ~np.asarray(self.negative, bool)
        r, c = np.nonzero(keep)
        rows_o = np.asarray(self.anchors, np.int64)[r]
        cols_o = np.asarray(self.candidates, np.int64)[r, c]
        off = rows_o != cols_o
        return PairLabels.from_pairs(n, (rows_p, cols_p), (rows_o[off], cols_o[off]), explicit=False)


def label_pairs(idx, beta, alpha_pos: float = 0.95, alpha_neg: float = 0.2, *, ids=None) -> PseudoLabels:
    """Threshold GCC likelihoods into pseudo-labels.

    Args:
      idx: [S, K] int, candidate rows of each anchor row.
      beta: [S, K] float, GCC likelihood of each (anchor, candidate) pair.
      alpha_pos: positive when beta >= alpha_pos. alpha_neg: negative when beta <= alpha_neg.
      ids: optional [S] int, cloud id of each row (default 0..S-1); rows and candidates are
        mapped through it.
    """
    idx = np.asarray(idx, np.int64)
    beta = np.asarray(beta, np.float32)
    if idx.ndim != 2 or beta.shape != idx.shape:
        raise ValueError(f"label_pairs: expected idx and beta of one shape [S, K], got {idx.shape} and {beta.shape}")
    if not alpha_neg < alpha_pos:
        raise ValueError(f"label_pairs: need alpha_neg < alpha_pos, got {alpha_neg} and {alpha_pos}")
    ids = np.arange(idx.shape[0], dtype=np.int64) if ids is None else np.asarray(ids, np.int64)
    positive = beta >= np.float32(alpha_pos)
    negative = beta <= np.float32(alpha_neg)
    excluded = ~(positive.any(axis=1) & negative.any(axis=1))
    return PseudoLabels(anchors=ids, candidates=ids[idx], betas=beta, positive=positive, negative=negative,
                        excluded=excluded, alpha_pos=float(alpha_pos), alpha_neg=float(alpha_neg))


def statistics(labels: PseudoLabels, positions=None, t_pos: float = 3.0, t_neg: float = 20.0) -> dict:
    """Counts and (with ground truth) precisions of pseudo-labels.

    Counts are over the anchors kept for training (excluded rows contribute nothing).

    Args:
      labels: the pseudo-labels.
      positions: optional [num_clouds, 2|3] float, ground-truth positions indexed by cloud id.
      t_pos: a positive is correct if the two clouds are within t_pos metres (inclusive).
      t_neg: a negative is correct if they are at least t_neg metres apart.

    Returns:
      {"anchors", "positives", "negatives", "excluded_anchors", "positive_precision",
      "negative_precision"}; precisions in [0, 1], None without positions or without pairs.
    """
    keep = ~labels.excluded
    pos = labels.positive & keep[:, None]
    neg = labels.negative & keep[:, None]
    out = {"anchors": int(keep.sum()), "positives": int(pos.sum()), "negatives": int(neg.sum()),
           "excluded_anchors": int(labels.excluded.sum()), "positive_precision": None, "negative_precision": None}
    if positions is None:
        return out
    p = np.asarray(positions, np.float64)
    d = np.linalg.norm(p[labels.anchors][:, None, :] - p[labels.candidates], axis=-1)
    if pos.any():
        out["positive_precision"] = float((d[pos] <= t_pos).mean())
    if neg.any():
        out["negative_precision"] = float((d[neg] >= t_neg).mean())
    return out
