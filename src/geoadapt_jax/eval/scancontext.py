"""ScanContext (Kim & Kim, IROS 2018): the handcrafted place-recognition baseline.

Descriptor: a polar grid around the sensor of ``num_rings`` rings (equal width out to
``max_range``) x ``num_sectors`` sectors (equal angle, sector 0 starting at azimuth 0 and
counting counter-clockwise); each bin holds the maximum height of its points. Heights are
shifted by ``lidar_height`` (the sensor's height above the ground, 2 m by default; KITTI's
ground sits at about -1.7 m in the sensor frame) so that the ground is positive; heights still
below zero are clipped to 0, so 0 always means "empty bin". Points beyond ``max_range`` are
dropped.

Retrieval, two stages as in the paper:
1. ring key (rotation invariant): the row-wise *mean* of the descriptor, [num_rings]. The paper
   uses each ring's occupancy ratio; the mean keeps the height information and is what the
   authors' public implementations use. The ``num_candidates`` (10) nearest ring keys by L2
   are the candidates.
2. each candidate is compared with the column-shift distance
   ``d(q, c) = min_n [1 - mean_j cos(q_j, c_{j-n})]`` over all ``num_sectors`` shifts n, where
   q_j is column j of the query and the mean runs over the columns that are non-empty in both
   (distance 1 when none is); ``n`` is returned as the shift: the query looks like the candidate
   rotated counter-clockwise by ``n * 360 / num_sectors`` degrees (``np.roll(c, n, axis=1)``).
   Optionally (``sector_search``) only shifts within that many sectors of the sector-key
   alignment (column-wise means, best L2 match over shifts) are tried.

Host-side numpy, vectorised over points, candidates and shifts; no jit.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from geoadapt_jax.eval.recall import topk_neighbours

__all__ = [
    "ScanContextConfig",
    "ScanContextMatches",
    "column_shift_distance",
    "describe",
    "describe_many",
    "ring_key",
    "retrieve",
    "sector_key",
]


@dataclasses.dataclass(frozen=True)
class ScanContextConfig:
    """ScanContext hyperparameters (paper defaults)."""

    num_rings: int = 20
    num_sectors: int = 60
    max_range: float = 80.0  # metres
    lidar_height: float = 2.0  # metres added to z so the ground is positive
    num_candidates: int = 10  # ring-key nearest neighbours re-ranked by the full distance
    sector_search: int | None = None  # None: all shifts; else +- this many around the sector-key shift


def describe(points, config: ScanContextConfig = ScanContextConfig()) -> np.ndarray:
    """ScanContext of one scan.

    Args:
      points: [n, 3 or 4] float, sensor frame, metres (a 4th column is ignored).

    Returns:
      [num_rings, num_sectors] float32, max shifted height per bin (0 = empty).
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"scancontext.describe: expected points [n, 3 or 4], got shape {p.shape}")
    x, y, z = (p[:, i].astype(np.float64) for i in range(3))
    r = np.hypot(x, y)
    keep = r < config.max_range
    x, y, z, r = x[keep], y[keep], z[keep], r[keep]
    theta = np.mod(np.arctan2(y, x), 2.0 * np.pi)
    ring = np.minimum((r / config.max_range * config.num_rings).astype(np.int64), config.num_rings - 1)
    sector = np.minimum((theta / (2.0 * np.pi) * config.num_sectors).astype(np.int64), config.num_sectors - 1)
    flat = np.zeros(config.num_rings * config.num_sectors, np.float64)
    # Starting from zeros makes empty bins 0 and clips heights below the shifted ground.
    np.maximum.at(flat, ring * config.num_sectors + sector, z + config.lidar_height)
    return flat.reshape(config.num_rings, config.num_sectors).astype(np.float32)


def describe_many(clouds, config: ScanContextConfig = ScanContextConfig()) -> np.ndarray:
    """ScanContexts of many scans: a sequence of [n_i, 3|4] arrays -> [S, num_rings, num_sectors]."""
    return np.stack([describe(c, config) for c in clouds]) if len(clouds) else np.zeros(
        (0, config.num_rings, config.num_sectors), np.float32)


def ring_key(desc) -> np.ndarray:
    """Rotation-invariant ring key: [..., R, S] -> [..., R], the mean of each ring."""
    return np.asarray(desc, np.float64).mean(axis=-1)


def sector_key(desc) -> np.ndarray:
    """Sector key for coarse yaw alignment: [..., R, S] -> [..., S], the mean of each sector."""
    return np.asarray(desc, np.float64).mean(axis=-2)


def _shift_index(num_sectors: int) -> np.ndarray:
    # m[n, j] = (j - n) mod S: the candidate column compared with query column j at shift n.
    j = np.arange(num_sectors)
    return np.mod(j[None, :] - j[:, None], num_sectors)


def _all_shift_distances(dq: np.ndarray, dc: np.ndarray) -> np.ndarray:
    """dq: [Qc, R, S], dc: [Qc, C, R, S] -> [Qc, C, S] distance at every shift."""
    s = dq.shape[-1]
    nq = np.linalg.norm(dq, axis=-2)  # [Qc, S]
    nc = np.linalg.norm(dc, axis=-2)  # [Qc, C, S]
    vq, vc = nq > 0, nc > 0
    qh = dq / np.where(vq, nq, 1.0)[:, None, :]
    ch = dc / np.where(vc, nc, 1.0)[:, :, None, :]
    gram = np.einsum("qrj,qcrm->qcjm", qh, ch)  # cos(q_j, c_m); 0 for empty columns
    m = _shift_index(s)
    j = np.broadcast_to(np.arange(s)[None, :], (s, s))
    sims = gram[:, :, j, m].sum(-1)  # [Qc, C, S(n)]
    count = (vc[:, :, m] & vq[:, None, None, :]).sum(-1)
    return np.where(count > 0, 1.0 - sims / np.maximum(count, 1), 1.0)


def _sector_window(dq: np.ndarray, dc: np.ndarray, radius: int) -> np.ndarray:
    """[Qc, C, S] bool: shifts within ``radius`` of the best sector-key alignment."""
    s = dq.shape[-1]
    kq, kc = sector_key(dq), sector_key(dc)  # [Qc, S], [Qc, C, S]
    m = _shift_index(s)
    err = ((kc[:, :, m] - kq[:, None, None, :]) ** 2).sum(-1)  # [Qc, C, S(n)]
    best = np.argmin(err, axis=-1)
    n = np.arange(s)
    circ = np.abs(np.mod(n[None, None, :] - best[..., None] + s // 2, s) - s // 2)
    return circ <= radius


def column_shift_distance(desc_q, desc_c, sector_search: int | None = None) -> tuple[float, int]:
    """Column-shift distance between two ScanContexts and the minimising shift.

    Args:
      desc_q, desc_c: [R, S] float, query and candidate descriptors.
      sector_search: restrict to shifts within this many sectors of the sector-key alignment.

    Returns:
      (distance in [0, 2], shift n in [0, S)); ties go to the smallest shift.
    """
    dq = np.asarray(desc_q, np.float64)[None]
    dc = np.asarray(desc_c, np.float64)[None, None]
    if dq.shape[1:] != dc.shape[2:]:
        raise ValueError(f"column_shift_distance: shapes differ: {dq.shape[1:]} vs {dc.shape[2:]}")
    d = _all_shift_distances(dq, dc)
    if sector_search is not None:
        d = np.where(_sector_window(dq, dc, sector_search), d, np.inf)
    n = int(np.argmin(d[0, 0]))
    return float(d[0, 0, n]), n


@dataclasses.dataclass(frozen=True)
class ScanContextMatches:
    """Candidates of each query, best first by column-shift distance.

    Fields: idx [Q, C] int64 database indices (-1: no candidate); dist [Q, C] float64 distances
    (inf for -1); shift [Q, C] int64 best shift. ``idx[:, 0]`` / ``dist[:, 0]`` are the matches.
    """

    idx: np.ndarray
    dist: np.ndarray
    shift: np.ndarray


def retrieve(query_desc, db_desc, config: ScanContextConfig = ScanContextConfig(), *,
             num_candidates: int | None = None, chunk: int = 256, db_valid=None) -> ScanContextMatches:
    """Two-stage ScanContext retrieval of every query against a database.

    Args:
      query_desc: [Q, R, S] float ScanContexts of the queries.
      db_desc: [B, R, S] float ScanContexts of the database.
      num_candidates: ring-key candidates re-ranked (default config.num_candidates); pass a
        larger number when R@N is wanted for N above it.
      chunk: queries per vectorised block (memory O(chunk x C x S x S)).
      db_valid: as in ``recall.topk_neighbours`` (restricts which database entries a query sees).
    """
    q = np.asarray(query_desc, np.float64)
    b = np.asarray(db_desc, np.float64)
    if q.ndim != 3 or b.ndim != 3 or q.shape[1:] != b.shape[1:]:
        raise ValueError(f"scancontext.retrieve: expected [Q, R, S] and [B, R, S], got {q.shape} and {b.shape}")
    c = config.num_candidates if num_candidates is None else int(num_candidates)
    cand, _ = topk_neighbours(ring_key(q), ring_key(b), c, db_valid=db_valid)
    c = cand.shape[1]
    dist = np.full(cand.shape, np.inf)
    shift = np.zeros(cand.shape, np.int64)
    for start in range(0, q.shape[0], chunk):
        stop = min(start + chunk, q.shape[0])
        ci = cand[start:stop]
        dq, dc = q[start:stop], b[np.maximum(ci, 0)]
        d = _all_shift_distances(dq, dc)
        if config.sector_search is not None:
            d = np.where(_sector_window(dq, dc, config.sector_search), d, np.inf)
        n = np.argmin(d, axis=-1)
        best = np.take_along_axis(d, n[..., None], axis=-1)[..., 0]
        dist[start:stop] = np.where(ci >= 0, best, np.inf)
        shift[start:stop] = n
    # Stable sort keeps ring-key order among equal distances: deterministic.
    order = np.argsort(dist, axis=1, kind="stable")
    return ScanContextMatches(np.take_along_axis(cand, order, 1), np.take_along_axis(dist, order, 1),
                              np.take_along_axis(shift, order, 1))
