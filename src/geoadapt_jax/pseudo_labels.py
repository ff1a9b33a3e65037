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
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax import faults

__all__ = [
    "PseudoLabels",
    "generate_pseudo_labels",
    "label_pairs",
    "retrieve_topk",
    "score_candidates",
    "statistics",
]


@functools.partial(jax.jit, static_argnames=("k", "exclude_self"))
def _topk_chunk(queries, db, db_sq, offset, *, k: int, exclude_self: bool):
    """queries [C, D] rows offset..offset+C-1 of db [S, D]; db_sq [S] squared norms."""
    q = queries.astype(jnp.float32)
    d2 = jnp.sum(q * q, axis=1)[:, None] + db_sq[None, :] - 2.0 * (q @ db.T)
    d2 = jnp.maximum(d2, 0.0)
    if exclude_self:
        rows = offset + jnp.arange(q.shape[0])
        cols = jnp.arange(db.shape[0])
        # finfo.max, not inf, keeps NaN/Inf debugging quiet and sorts self last.
        d2 = jnp.where(rows[:, None] == cols[None, :], jnp.finfo(d2.dtype).max, d2)
    # lax.top_k returns the lower index first among equal values: deterministic ties.
    _, idx = jax.lax.top_k(-d2, k)
    # The expanded form loses precision for near-identical descriptors (cancellation), so the
    # K returned distances are recomputed from differences: O(chunk x K x D), cheap.
    diff = q[:, None, :] - db[idx]
    return idx.astype(jnp.int32), jnp.sqrt(jnp.sum(diff * diff, axis=-1))


def retrieve_topk(desc, k: int = 50, chunk: int = 1024, exclude_self: bool = True, *, mesh=None):
    """The K nearest clouds of every cloud by L2 distance between global descriptors.

    Args:
      desc: [S, D] float, global descriptors of the S target clouds.
      k: candidates per cloud (K); needs K <= S - 1 with exclude_self, else K <= S.
      chunk: anchors per jitted block; memory O(chunk x S). The last block is padded to
        ``chunk`` rows so every block reuses one compilation.
      exclude_self: leave each cloud out of its own list.
      mesh: optional device mesh; each chunk's queries are split over its devices (chunk
        rounded up to a multiple of the device count), the database is replicated.

    Returns:
      idx: [S, K] int32 candidate indices, nearest first (ties: lower index first).
      dist: [S, K] float32 L2 distances.
    """
    desc = np.asarray(desc, np.float32)
    if desc.ndim != 2:
        raise ValueError(f"retrieve_topk: expected desc [S, D], got shape {desc.shape}")
    s = desc.shape[0]
    limit = s - 1 if exclude_self else s
    if not 1 <= k <= limit:
        raise ValueError(f"retrieve_topk: k={k} must lie in [1, {limit}] for {s} clouds"
                         f" (exclude_self={exclude_self})")
    chunk = int(min(chunk, s))
    if mesh is not None:
        from geoadapt_jax import distributed

        chunk = -(-chunk // mesh.devices.size) * mesh.devices.size
        db = distributed.replicate(jnp.asarray(desc), mesh)
        place = lambda x: distributed.shard_batch(x, mesh)  # noqa: E731
    else:
        db = jnp.asarray(desc)
        place = jnp.asarray
    db_sq = jnp.sum(db * db, axis=1)
    idx_out = np.empty((s, k), np.int32)
    dist_out = np.empty((s, k), np.float32)
    for start in range(0, s, chunk):
        stop = min(start + chunk, s)
        block = desc[start:stop]
        if stop - start < chunk:
            block = np.concatenate([block, np.zeros((chunk - (stop - start), desc.shape[1]), np.float32)])
        idx, dist = _topk_chunk(place(block), db, db_sq, jnp.int32(start), k=k, exclude_self=exclude_self)
        idx_out[start:stop] = np.asarray(idx)[: stop - start]
        dist_out[start:stop] = np.asarray(dist)[: stop - start]
    return idx_out, dist_out


@functools.lru_cache(maxsize=None)
def _jitted_score_candidate_sets(mesh=None):
    """`gcc.score_candidate_sets` jitted (config static); with a mesh, every device scores its
    own anchors (`jax.shard_map` over the anchor axis: an anchor's candidates, and its context,
    stay on one device, so nothing is gathered)."""
    from geoadapt_jax import gcc

    if mesh is None:
        return jax.jit(gcc.score_candidate_sets, static_argnums=(3,))
    from jax.sharding import PartitionSpec as P

    from geoadapt_jax.distributed import DATA_AXIS

    def sharded(params, anchors, cands, cfg):
        def local(p, a, c):
            return gcc.score_candidate_sets(p, a, c, cfg)

        return jax.shard_map(local, mesh=mesh, in_specs=(P(), P(DATA_AXIS), P(DATA_AXIS)),
                             out_specs=P(DATA_AXIS))(params, anchors, cands)

    return jax.jit(sharded, static_argnums=(3,))


def _default_workers(mesh) -> int:
    """Calls in flight at once: one per CPU core when the GCC runs on the CPU (each call keeps
    about one core busy; calls from different threads run side by side), two otherwise (one
    gathers while the other computes); one with a mesh (its devices already split each call)."""
    if mesh is not None:
        return 1
    if jax.default_backend() == "cpu":
        return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    return 2


def _score_candidate_rows(gcc_params, gcc_cfg, xyz, local, mask, idx, rows, chunk, progress, place, mesh, clock,
                          workers, cand_rows=slice(None)):
    """score_candidates' default route: whole anchors (all K candidates) per call.

    With one worker the calls are pipelined: the next call's clouds are gathered on the host and
    dispatched while the one before still runs, and a call's betas are read back only after its
    successor is queued. With several, each worker thread gathers and runs its own calls, so
    that many calls run at once (the work of one call does not depend on the others, so the
    betas are the same whatever the number of workers).
    """
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from tqdm.auto import tqdm

    a_rows, k = idx.shape
    devices = 1 if mesh is None else mesh.devices.size
    per_call = max(1, chunk // max(k, 1))
    per_call = -(-per_call // devices) * devices
    fn = _jitted_score_candidate_sets(mesh)
    beta = np.empty((a_rows, k), np.float32)
    lock = threading.Lock()
    starts = range(0, a_rows, per_call)

    with tqdm(total=a_rows * k, desc="GCC pairs", unit="pair", disable=not progress) as bar:
        def dispatch(start):
            t0 = time.perf_counter()
            stop = min(start + per_call, a_rows)
            sel = np.arange(start, stop)
            if stop - start < per_call:
                sel = np.concatenate([sel, np.full(per_call - (stop - start), start)])
            an, cd = rows[sel], idx[sel]
            anchors = {"xyz": place(xyz[an]), "feat": place(local[an]), "mask": place(mask[an])}
            cands = {"xyz": place(xyz[cd, cand_rows]), "feat": place(local[cd, cand_rows]),
                     "mask": place(mask[cd, cand_rows])}
            t1 = time.perf_counter()
            out = fn(gcc_params, anchors, cands, gcc_cfg)
            with lock:
                clock["gather"] += t1 - t0
                clock["gcc"] += time.perf_counter() - t1
            return start, stop, out

        def finish(start, stop, out):
            t0 = time.perf_counter()
            beta[start:stop] = np.asarray(out, np.float32)[: stop - start]
            with lock:
                clock["gcc"] += time.perf_counter() - t0
                bar.update((stop - start) * k)
            faults.point("pseudo-label:chunk")

        if workers <= 1 or len(starts) <= 1:
            pending = None
            for start in starts:
                call = dispatch(start)
                if pending is not None:
                    finish(*pending)
                pending = call
            if pending is not None:
                finish(*pending)
        else:
            pool = ThreadPoolExecutor(max_workers=min(int(workers), len(starts)))
            try:
                for f in [pool.submit(lambda st: finish(*dispatch(st)), st) for st in starts]:
                    f.result()
            finally:  # on an error, drop the calls not started yet
                pool.shutdown(wait=True, cancel_futures=True)
    return beta


def score_candidates(gcc_params, gcc_cfg, xyz, local, mask, idx, chunk: int = 256, *,
                     progress: bool = True, score_fn=None, mesh=None, anchors=None, timings=None,
                     workers: int | None = None, match_points: int | None = None) -> np.ndarray:
    """GCC pair likelihood of every (anchor, candidate) pair.

    Args:
      gcc_params: GCC parameters (pytree from ``gcc.init_gcc`` / training).
      gcc_cfg: ``gcc.GCCConfig`` (hashable; static under jit).
      xyz: [S, N, 3] float32, padded clouds (metres, sensor frame).
      local: [S, N, C] float32, per-point local features of the frozen encoder.
      mask: [S, N] bool, True for real points.
      idx: [A, K] int, candidates of each anchor (from ``retrieve_topk``); rows of xyz.
      chunk: about this many pairs per call: whole anchors, max(1, chunk // K) of them with all
        their K candidates (fixed; the last call is padded with copies of its first anchor so it
        compiles once). With ``mesh`` the anchors per call are rounded up to a multiple of the
        device count.
      progress: show a tqdm progress bar.
      score_fn: replaces the GCC by a pair scorer with ``gcc.score_pairs``' signature, e.g. in
        tests; it then gets ``chunk`` independent pairs per call (context "none" only).
      mesh: optional device mesh; every call's anchors are split over its devices and the GCC
        parameters are replicated (same jitted function, one compilation per mesh).
      anchors: optional [A] int, the xyz row of each idx row (default: row i is anchor i, A = S);
        lets a process score its own anchors against clouds gathered into compact arrays.
      timings: optional dict; the wall time of this function is added to its "gather" and
        "gcc" entries, split in proportion to the time the workers spent gathering each call's
        clouds and handing them to the device, and running calls and reading their betas back
        (with several workers, or the pipelined single worker, the two overlap).
      workers: calls of the default route in flight at once, each gathered and run by its own
        thread (None: one per CPU core on the CPU backend, 2 on an accelerator, 1 with a mesh).
        The betas do not depend on it.
      match_points: an option, off by default (None): match each anchor's kept rows against
        only the first `match_points` rows of every candidate (preprocessing shuffles a
        cloud's points, so they are a uniform sample of it) instead of all N. The matching,
        most of the GCC's time at N = 1024, shrinks in proportion, but the correspondences are
        found among fewer points and the betas change (measured on the demo in
        benchmarks/RESULTS.md, "Pseudo-labelling at scale"). Anchors keep all their rows.

    Every call scores whole anchors through ``gcc.score_candidate_sets``, which does each
    anchor's share of the work once for its K candidates (with the default configuration), and
    with ``gcc_cfg.context == "anchor"`` scores each pair relative to its anchor's candidate
    set; ``score_fn`` is ignored then. With context "none" the betas equal ``gcc.score_pairs``
    of the A*K pairs (float32 rounding).

    Returns:
      beta: [A, K] float32 in (0, 1).
    """
    from tqdm.auto import tqdm

    xyz, local, mask = np.asarray(xyz), np.asarray(local), np.asarray(mask, bool)
    idx = np.asarray(idx, np.int64)
    a_rows, k = idx.shape
    s = a_rows if anchors is None else xyz.shape[0]
    if xyz.shape[0] != s or local.shape[:2] != xyz.shape[:2] or mask.shape != xyz.shape[:2]:
        raise ValueError(f"score_candidates: expected xyz [S={s}, N, 3], local [S, N, C], mask [S, N];"
                         f" got {xyz.shape}, {local.shape}, {mask.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= s):
        raise ValueError(f"score_candidates: candidate index out of range [0, {s}): {idx.min()}..{idx.max()}")
    if match_points is not None and not 1 <= int(match_points):
        raise ValueError(f"score_candidates: match_points must be >= 1 or None, got {match_points}")
    cand_rows = slice(None) if match_points is None else slice(0, int(match_points))
    rows = np.arange(s) if anchors is None else np.asarray(anchors, np.int64)
    if rows.shape != (a_rows,) or (rows.size and (rows.min() < 0 or rows.max() >= s)):
        raise ValueError(f"score_candidates: anchors must be [A={a_rows}] rows in [0, {s}), got shape {rows.shape}")
    t_start = time.perf_counter()
    clock = {"gather": 0.0, "gcc": 0.0}
    if mesh is not None:
        from geoadapt_jax import distributed

        gcc_params = distributed.replicate(gcc_params, mesh)
        place, devices = (lambda x: distributed.shard_batch(x, mesh)), mesh.devices.size  # noqa: E731
    else:
        # device_put, not jnp.asarray: the same copy in a third to half of the time on CPU.
        place, devices = jax.device_put, 1
    if score_fn is None or getattr(gcc_cfg, "context", "none") == "anchor":
        workers = _default_workers(mesh) if workers is None else int(workers)
        beta = _score_candidate_rows(gcc_params, gcc_cfg, xyz, local, mask, idx, rows, int(chunk), progress, place,
                                     mesh, clock, workers, cand_rows)
    else:
        beta = _score_independent_pairs(gcc_params, gcc_cfg, xyz, local, mask, idx, rows, int(chunk), progress,
                                        place, devices, score_fn, clock, cand_rows)
    if timings is not None:
        wall = time.perf_counter() - t_start
        share = clock["gather"] / max(clock["gather"] + clock["gcc"], 1e-12)
        timings["gather"] = timings.get("gather", 0.0) + wall * share
        timings["gcc"] = timings.get("gcc", 0.0) + wall * (1.0 - share)
    return beta


def _score_independent_pairs(gcc_params, gcc_cfg, xyz, local, mask, idx, rows, chunk, progress, place, devices,
                             score_fn, clock, cand_rows=slice(None)):
    """score_candidates' route with a ``score_fn``: ``chunk`` independent pairs per call."""
    from tqdm.auto import tqdm

    a_rows, k = idx.shape
    fn = score_fn
    anchors = np.repeat(rows, k)
    cands = idx.reshape(-1)
    total = anchors.size
    chunk = int(max(1, min(chunk, total)))
    chunk = -(-chunk // devices) * devices
    beta = np.empty(total, np.float32)
    with tqdm(total=total, desc="GCC pairs", unit="pair", disable=not progress) as bar:
        for start in range(0, total, chunk):
            stop = min(start + chunk, total)
            a, b = anchors[start:stop], cands[start:stop]
            pad = chunk - (stop - start)
            if pad:
                a = np.concatenate([a, np.full(pad, a[0])])
                b = np.concatenate([b, np.full(pad, b[0])])
            t0 = time.perf_counter()
            batch_a = {"xyz": place(xyz[a]), "feat": place(local[a]), "mask": place(mask[a])}
            batch_b = {"xyz": place(xyz[b, cand_rows]), "feat": place(local[b, cand_rows]),
                       "mask": place(mask[b, cand_rows])}
            t1 = time.perf_counter()
            clock["gather"] += t1 - t0
            out = np.asarray(fn(gcc_params, batch_a, batch_b, gcc_cfg), np.float32)
            clock["gcc"] += time.perf_counter() - t1
            beta[start:stop] = out[: stop - start]
            bar.update(stop - start)
            faults.point("pseudo-label:chunk")
    return beta.reshape(a_rows, k)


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
        from geoadapt_jax.data.mining import PairLabels, _csr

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
        return PairLabels(n, _csr(n, rows_p, cols_p), _csr(n, rows_o[off], cols_o[off]), explicit=False)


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
