"""Which scans go together: pose-based positives / negatives, pseudo-labels, revisit flags.

``mine_pairs`` turns positions into ``PairLabels`` with a k-d tree (scipy), following the
paper's rule: positive if within ``t_pos`` metres (3 m), negative if beyond ``t_neg`` (20 m),
neither in between. Negatives are implicit (everything that is not a "non-negative"), so the
memory is O(pairs within t_neg), not O(S^2). ``PairLabels.from_explicit`` holds pseudo-labels,
whose negatives are listed explicitly (GCC scored them), and everything unlisted is "neither".

Both kinds answer the same questions: ``positives(i)``, ``negatives(i)``, random draws for tuple
building, and vectorised ``pos_mask(rows)`` / ``neg_mask(rows)`` over a batch's rows (used by
batch-hard mining). Pairs are stored as sorted int64 keys ``i * S + j`` so a [B, B] mask is one
``searchsorted``.

Host-side numpy only; nothing here touches jax.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["PairLabels", "RevisitFlags", "mine_pairs", "revisit_flags"]


def _csr(num: int, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows/cols of a pair list -> (indptr [num+1], indices) with each row's columns sorted, unique."""
    keys = np.unique(rows.astype(np.int64) * num + cols.astype(np.int64))
    r = keys // num
    indptr = np.zeros(num + 1, np.int64)
    np.cumsum(np.bincount(r, minlength=num), out=indptr[1:])
    return indptr, keys % num


def _keys(num: int, indptr: np.ndarray, indices: np.ndarray) -> np.ndarray:
    rows = np.repeat(np.arange(num, dtype=np.int64), np.diff(indptr))
    return rows * num + indices  # sorted: rows ascending, columns sorted within a row


def _lookup(keys: np.ndarray, q: np.ndarray) -> np.ndarray:
    if keys.size == 0:
        return np.zeros(q.shape, bool)
    pos = np.searchsorted(keys, q)
    return keys[np.minimum(pos, keys.size - 1)] == q


class PairLabels:
    """Pair labels over ``num`` scans (dataset indices 0..num-1).

    Build with ``mine_pairs`` (ground truth; negatives implicit = beyond t_neg),
    ``PairLabels.from_explicit`` (pseudo-labels; negatives listed per anchor) or
    ``PairLabels.from_pairs`` (either kind from (rows, cols) pair lists). Attributes:
      num: number of scans.
      explicit: True when negatives are listed explicitly.
    A scan is never its own positive or negative. Labels are directed (row i lists the labels
    of anchor i); mined labels are symmetric, pseudo-labels need not be.
    """

    def __init__(self, num: int, pos: tuple[np.ndarray, np.ndarray], other: tuple[np.ndarray, np.ndarray], explicit: bool):
        self.num = int(num)
        self.explicit = bool(explicit)
        self._pos_ptr, self._pos_idx = pos
        # implicit: "non-negatives" (within t_neg, self excluded); explicit: the negatives.
        self._oth_ptr, self._oth_idx = other
        self._pos_keys = _keys(self.num, *pos)
        self._oth_keys = _keys(self.num, *other)

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_pairs(cls, num: int, positives: tuple[np.ndarray, np.ndarray], others: tuple[np.ndarray, np.ndarray],
                   *, explicit: bool) -> "PairLabels":
        """Labels from pair lists: ``positives`` / ``others`` are (rows [P] int, cols [P] int).

        Pair (rows[p], cols[p]) says cols[p] relates to anchor rows[p]; indices in [0, num).
        ``others`` are the negatives with ``explicit=True`` (everything unlisted is neither), the
        non-negatives with ``explicit=False`` (everything unlisted is a negative). Duplicate
        pairs count once; pairs are kept as given otherwise (the caller drops self-pairs).
        """
        num = int(num)
        return cls(num, _csr(num, *positives), _csr(num, *others), explicit=explicit)

    @classmethod
    def from_explicit(cls, num: int, positives: Sequence[np.ndarray], negatives: Sequence[np.ndarray]) -> "PairLabels":
        """Pseudo-labels: ``positives[i]`` / ``negatives[i]`` are int arrays of scan indices.

        Self-pairs are dropped; a scan listed as both positive and negative of one anchor is an
        error (the pseudo-label thresholds cannot produce it, so it signals a bug upstream).
        """
        num = int(num)
        if len(positives) != num or len(negatives) != num:
            raise ValueError(
                f"from_explicit: expected {num} positive and negative lists, got {len(positives)} and {len(negatives)}"
            )

        def flat(lists, what):
            rows, cols = [], []
            for i, c in enumerate(lists):
                c = np.asarray(c, np.int64).reshape(-1)
                if c.size and (c.min() < 0 or c.max() >= num):
                    raise IndexError(f"from_explicit: {what}[{i}] has indices outside [0, {num}): {c.min()}..{c.max()}")
                c = c[c != i]
                rows.append(np.full(c.size, i, np.int64))
                cols.append(c)
            if not rows:
                return np.zeros(0, np.int64), np.zeros(0, np.int64)
            return np.concatenate(rows), np.concatenate(cols)

        pos = _csr(num, *flat(positives, "positives"))
        neg = _csr(num, *flat(negatives, "negatives"))
        out = cls(num, pos, neg, explicit=True)
        both = np.intersect1d(out._pos_keys, out._oth_keys)
        if both.size:
            i, j = divmod(int(both[0]), num)
            raise ValueError(f"from_explicit: scan {j} is both a positive and a negative of anchor {i} ({both.size} such pairs)")
        return out

    def fingerprint(self) -> str:
        """sha256 of the labels (size, kind and both index sets): equal labels, equal fingerprints."""
        import hashlib

        h = hashlib.sha256(f"{self.num}|{self.explicit}|".encode())
        for a in (self._pos_ptr, self._pos_idx, self._oth_ptr, self._oth_idx):
            a = np.ascontiguousarray(a, np.int64)
            h.update(f"{a.shape}|".encode())
            h.update(a.tobytes())
        return h.hexdigest()

    # -- per-anchor queries ---------------------------------------------------------------
    def positives(self, i: int) -> np.ndarray:
        """[k] int64 sorted positives of anchor ``i``."""
        return self._pos_idx[self._pos_ptr[i] : self._pos_ptr[i + 1]]

    def non_negatives(self, i: int) -> np.ndarray:
        """Implicit labels only: [k] int64 scans within t_neg of ``i`` (self excluded)."""
        if self.explicit:
            raise ValueError("non_negatives is defined for mined (implicit) labels only")
        return self._oth_idx[self._oth_ptr[i] : self._oth_ptr[i + 1]]

    def negatives(self, i: int) -> np.ndarray:
        """[k] int64 sorted negatives of anchor ``i`` (implicit: every scan beyond t_neg)."""
        seg = self._oth_idx[self._oth_ptr[i] : self._oth_ptr[i + 1]]
        if self.explicit:
            return seg
        keep = np.ones(self.num, bool)
        keep[seg] = False
        keep[i] = False
        return np.flatnonzero(keep).astype(np.int64)

    def num_positives(self) -> np.ndarray:
        """[S] int64."""
        return np.diff(self._pos_ptr)

    def num_negatives(self) -> np.ndarray:
        """[S] int64."""
        n = np.diff(self._oth_ptr)
        return n if self.explicit else self.num - 1 - n

    def valid_anchors(self) -> np.ndarray:
        """Indices with at least one positive and one negative (the paper's anchor rule)."""
        return np.flatnonzero((self.num_positives() > 0) & (self.num_negatives() > 0)).astype(np.int64)

    def sample_positive(self, i: int, rng: np.random.Generator) -> int:
        p = self.positives(i)
        if p.size == 0:
            raise ValueError(f"anchor {i} has no positive")
        return int(p[rng.integers(p.size)])

    def sample_negative(self, i: int, rng: np.random.Generator, tries: int = 32) -> int:
        if self.explicit:
            n = self.negatives(i)
            if n.size == 0:
                raise ValueError(f"anchor {i} has no negative")
            return int(n[rng.integers(n.size)])
        # Implicit negatives are most of the dataset: rejection sampling avoids materialising
        # the complement for every draw; the exact set is the fallback for crowded anchors.
        seg = self.non_negatives(i)
        for _ in range(tries):
            j = int(rng.integers(self.num))
            if j != i and not _lookup(seg, np.asarray(j)):
                return j
        n = self.negatives(i)
        if n.size == 0:
            raise ValueError(f"anchor {i} has no negative")
        return int(n[rng.integers(n.size)])

    # -- batch masks -------------------------------------------------------------------------
    def _grid(self, rows) -> np.ndarray:
        rows = np.asarray(rows, np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self.num):
            raise IndexError(f"rows must lie in [0, {self.num}), got {rows.min()}..{rows.max()}")
        return rows[:, None] * self.num + rows[None, :], rows

    def pos_mask(self, rows) -> np.ndarray:
        """rows: [B] dataset indices -> [B, B] bool, (a, b) True iff rows[b] is a positive of rows[a]."""
        q, rows = self._grid(rows)
        return _lookup(self._pos_keys, q)

    def neg_mask(self, rows) -> np.ndarray:
        """rows: [B] dataset indices -> [B, B] bool, (a, b) True iff rows[b] is a negative of rows[a]."""
        q, rows = self._grid(rows)
        if self.explicit:
            return _lookup(self._oth_keys, q)
        return ~_lookup(self._oth_keys, q) & (rows[:, None] != rows[None, :])

    def __repr__(self) -> str:
        kind = "explicit" if self.explicit else "mined"
        return (
            f"PairLabels({kind}, {self.num} scans, {self._pos_keys.size} positive pairs, "
            f"{self.valid_anchors().size} valid anchors)"
        )


def mine_pairs(
    positions: np.ndarray,
    t_pos: float = 3.0,
    t_neg: float = 20.0,
    timestamps: np.ndarray | None = None,
    time_window: float | None = None,
    sequence: np.ndarray | None = None,
    same_sequence: bool = True,
) -> PairLabels:
    """Positives / negatives from positions (ground truth, or anything metric).

    Args:
      positions: [S, 2|3] float, metres (world frame).
      t_pos: positives are within this distance (inclusive), self excluded.
      t_neg: negatives are beyond this distance (strictly); between t_pos and t_neg: neither.
      timestamps: [S] float64 seconds, needed with ``time_window``.
      time_window: if given, pairs of the same sequence closer in time than this many seconds
        are not positives (consecutive frames are trivially similar); they stay non-negatives.
      sequence: [S] int run ids; None = one run.
      same_sequence: if False, only pairs from different runs can be positives (inter-sequence
        training); negatives are unaffected.

    Returns:
      PairLabels with implicit negatives.
    """
    pos = np.asarray(positions, np.float64)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ValueError(f"mine_pairs: positions must be [S, 2|3], got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError(f"mine_pairs: positions contain {np.count_nonzero(~np.isfinite(pos))} non-finite values")
    if not 0 <= t_pos <= t_neg:
        raise ValueError(f"mine_pairs: need 0 <= t_pos <= t_neg, got t_pos={t_pos}, t_neg={t_neg}")
    s = pos.shape[0]
    seq = np.zeros(s, np.int64) if sequence is None else np.asarray(sequence, np.int64).reshape(-1)
    if seq.shape != (s,):
        raise ValueError(f"mine_pairs: sequence must be [{s}], got {seq.shape}")
    if time_window is not None:
        if timestamps is None:
            raise ValueError("mine_pairs: time_window needs timestamps")
        ts = np.asarray(timestamps, np.float64).reshape(-1)
        if ts.shape != (s,):
            raise ValueError(f"mine_pairs: timestamps must be [{s}], got {ts.shape}")

    tree = cKDTree(pos)
    p = tree.query_pairs(t_pos, output_type="ndarray").astype(np.int64)
    i, j = p[:, 0], p[:, 1]
    keep = np.ones(i.size, bool)
    if not same_sequence:
        keep &= seq[i] != seq[j]
    if time_window is not None:
        keep &= ~((seq[i] == seq[j]) & (np.abs(ts[i] - ts[j]) < time_window))
    i, j = i[keep], j[keep]
    positives = (np.concatenate([i, j]), np.concatenate([j, i]))

    # Negatives are strictly beyond t_neg, so everything at distance <= t_neg is a non-negative:
    # query_pairs is inclusive, which is exactly that set.
    nn = tree.query_pairs(t_neg, output_type="ndarray").astype(np.int64)
    non_negatives = (np.concatenate([nn[:, 0], nn[:, 1]]), np.concatenate([nn[:, 1], nn[:, 0]]))
    return PairLabels.from_pairs(s, positives, non_negatives, explicit=False)


class RevisitFlags(NamedTuple):
    """Intra-sequence protocol flags (LoGG3D-Net).

    query: [S] bool, at least ``time_window`` seconds of the scan's run precede it (it counts).
    revisit: [S] bool, a query with a true match: some scan of the same run older than
      ``t - time_window`` lies within ``radius``.
    """

    query: np.ndarray
    revisit: np.ndarray


def revisit_flags(
    positions: np.ndarray,
    timestamps: np.ndarray,
    time_window: float,
    radius: float = 3.0,
    sequence: np.ndarray | None = None,
) -> RevisitFlags:
    """Which scans are eligible queries and which of those revisit an earlier place.

    Args:
      positions: [S, 2|3] metres; timestamps: [S] float64 seconds; sequence: [S] run ids.
      time_window: 30 s for KITTI, 90 s for MulRan (LoGG3D-Net's protocol).
      radius: revisit distance, metres (3 m).
    """
    pos = np.asarray(positions, np.float64)
    ts = np.asarray(timestamps, np.float64).reshape(-1)
    s = pos.shape[0]
    seq = np.zeros(s, np.int64) if sequence is None else np.asarray(sequence, np.int64).reshape(-1)
    if ts.shape != (s,) or seq.shape != (s,):
        raise ValueError(f"revisit_flags: timestamps and sequence must be [{s}], got {ts.shape}, {seq.shape}")
    start = np.full(seq.max() + 1 if s else 0, np.inf)
    np.minimum.at(start, seq, ts)
    query = ts - start[seq] >= time_window
    pairs = cKDTree(pos).query_pairs(radius, output_type="ndarray").astype(np.int64)
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    same = seq[a] == seq[b]
    a, b = a[same], b[same]
    # Oldest neighbour of each scan within the radius; a revisit if it is older than the window.
    oldest = np.full(s, np.inf)
    np.minimum.at(oldest, a, ts[b])
    revisit = query & (oldest < ts - time_window)
    return RevisitFlags(query, revisit)
