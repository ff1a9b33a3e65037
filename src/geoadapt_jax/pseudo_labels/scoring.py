"""GCC likelihood of every (anchor, candidate) pair from retrieval.

The default route scores whole anchors per call (``gcc.score_candidate_sets``: an anchor's
share of the work is done once for its K candidates), pipelined or spread over worker threads;
with a ``score_fn`` (tests, context "none") independent pairs are scored in fixed-size chunks
(``host.map_chunks``). With a ``mesh`` every call's anchors are split over its devices
(parameters replicated); the anchors per call are rounded up to a multiple of the device count.
"""

from __future__ import annotations

import functools
import os
import time

import jax
import numpy as np

from geoadapt_jax import distributed, faults, host

__all__ = ["default_workers", "score_candidates"]


@functools.lru_cache(maxsize=None)
def _jitted_score_candidate_sets(mesh=None):
    """`gcc.score_candidate_sets` jitted (config static); with a mesh, every device scores its
    own anchors (`jax.shard_map` over the anchor axis: an anchor's candidates, and its context,
    stay on one device, so nothing is gathered)."""
    from geoadapt_jax import gcc

    if mesh is None:
        return jax.jit(gcc.score_candidate_sets, static_argnums=(3,))
    from jax.sharding import PartitionSpec as P

    DATA_AXIS = distributed.DATA_AXIS

    def sharded(params, anchors, cands, cfg):
        def local(p, a, c):
            return gcc.score_candidate_sets(p, a, c, cfg)

        return jax.shard_map(local, mesh=mesh, in_specs=(P(), P(DATA_AXIS), P(DATA_AXIS)),
                             out_specs=P(DATA_AXIS))(params, anchors, cands)

    return jax.jit(sharded, static_argnums=(3,))


def default_workers(mesh=None) -> int:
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
            sel = host.pad_rows(np.arange(start, stop), per_call, "first")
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
        gcc_params = distributed.replicate(gcc_params, mesh)
        place, devices = (lambda x: distributed.shard_batch(x, mesh)), mesh.devices.size  # noqa: E731
    else:
        # device_put, not jnp.asarray: the same copy in a third to half of the time on CPU.
        place, devices = jax.device_put, 1
    if score_fn is None or getattr(gcc_cfg, "context", "none") == "anchor":
        workers = default_workers(mesh) if workers is None else int(workers)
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
    if total == 0:
        return np.empty((a_rows, k), np.float32)

    def call(_, a, b):
        t0 = time.perf_counter()
        batch_a = {"xyz": place(xyz[a]), "feat": place(local[a]), "mask": place(mask[a])}
        batch_b = {"xyz": place(xyz[b, cand_rows]), "feat": place(local[b, cand_rows]),
                   "mask": place(mask[b, cand_rows])}
        t1 = time.perf_counter()
        clock["gather"] += t1 - t0
        out = np.asarray(fn(gcc_params, batch_a, batch_b, gcc_cfg), np.float32)
        clock["gcc"] += time.perf_counter() - t1
        return out

    with tqdm(total=total, desc="GCC pairs", unit="pair", disable=not progress) as bar:
        def done(start, stop):
            bar.update(stop - start)
            faults.point("pseudo-label:chunk")

        # Filler pairs repeat the chunk's first pair, so every gathered index stays in range.
        beta = host.map_chunks(call, (anchors, cands), chunk, pad="first", on_chunk=done)
    return beta.reshape(a_rows, k)
