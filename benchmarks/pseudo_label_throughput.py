"""Pseudo-labelling throughput: retrieval (top-K by L2) and GCC scoring, against naive baselines.

Retrieval: ``pseudo_labels.retrieve_topk`` (jitted, chunked, memory O(chunk x S)) against an
unchunked numpy baseline (full [S, S] float32 distance matrix + full argsort), for S target
clouds with 256-d descriptors and K = 50; how both grow with S.
GCC scoring: ``pseudo_labels.score_candidates`` as the experiments call it (256 pairs per call,
the GCC of experiments/common.py) on its default route (whole anchors per
``gcc.score_candidate_sets`` call, each anchor's share done once) against the same pairs
scored as independent pairs (``gcc.score_pairs`` passed as ``score_fn``) and one by one with a
jitted ``gcc.pair_likelihood`` (timed on 100 pairs, scaled to S x K); the cost per cloud does
not depend on S (K pairs per cloud), so it is measured at S = 8 and 16 (best of 5) and the end-to-end rate
at larger S combines it with the retrieval.

Every measurement runs in its own subprocess so its peak RSS (minus the RSS just before the
timed call) is its own. Ratios are taken within this one run; the machine is noisy.

    .venv/bin/python benchmarks/pseudo_label_throughput.py            # 1k, 4k, 16k
    .venv/bin/python benchmarks/pseudo_label_throughput.py --quick    # 1k, 4k only
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import queue
import time

import numpy as np

K = 50
D = 256
PAIR_CHUNK = 256  # the experiments' pseudo.pair_chunk
REPEATS = 5

from _memory import PeakRSS as _PeakRSS  # noqa: E402  (benchmarks/ is on sys.path)


def _descs(s: int) -> np.ndarray:
    d = np.random.default_rng(s).normal(size=(s, D)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _retrieval_ours(s: int, q):
    from geoadapt_jax import pseudo_labels as pl

    desc = _descs(s)
    pl.retrieve_topk(desc[: min(s, 2048)], k=K, chunk=1024)  # compile the chunk shape (other S: small)
    pl.retrieve_topk(desc, k=K, chunk=min(1024, s))  # warm-up at this S (compilation)
    with _PeakRSS() as mem:
        t = time.perf_counter()
        idx, _ = pl.retrieve_topk(desc, k=K, chunk=min(1024, s))
        dt = time.perf_counter() - t
    q.put((dt, mem.delta, idx[:4].copy()))


def _retrieval_naive(s: int, q):
    desc = _descs(s)
    with _PeakRSS() as mem:
        t = time.perf_counter()
        sq = (desc * desc).sum(1)
        d2 = sq[:, None] + sq[None, :] - 2.0 * desc @ desc.T
        np.fill_diagonal(d2, np.inf)
        idx = np.argsort(d2, axis=1)[:, :K]
        dt = time.perf_counter() - t
    q.put((dt, mem.delta, idx[:4].copy()))


def _gcc_setup(s: int, n: int):
    import jax

    from geoadapt_jax import gcc

    cfg = gcc.GCCConfig(num_corr=256)  # the experiments' GCC: 10 iterations, context "none"
    params = gcc.init_gcc(jax.random.key(0), cfg)
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-30, 30, (s, n, 3)).astype(np.float32)
    feat = rng.normal(size=(s, n, 16)).astype(np.float32)
    mask = np.ones((s, n), bool)
    idx = np.stack([rng.choice(np.delete(np.arange(s), i), K, replace=s - 1 < K) for i in range(s)])
    return gcc, cfg, params, xyz, feat, mask, idx


def _gcc_ours(s: int, n: int, route: str, q):
    import jax

    from geoadapt_jax import pseudo_labels as pl

    gcc, cfg, params, xyz, feat, mask, idx = _gcc_setup(s, n)
    # route "anchors": the default (whole anchors per gcc.score_candidate_sets call);
    # "pairs": the same pairs as independent pairs, PAIR_CHUNK per gcc.score_pairs call.
    score_fn = jax.jit(gcc.score_pairs, static_argnums=(3,)) if route == "pairs" else None
    kw = dict(chunk=PAIR_CHUNK, progress=False, score_fn=score_fn)
    beta = pl.score_candidates(params, cfg, xyz, feat, mask, idx, **kw)  # compiles the call shapes
    with _PeakRSS() as mem:
        dt = float("inf")
        for _ in range(REPEATS):  # the machine is shared: best of a few
            t = time.perf_counter()
            pl.score_candidates(params, cfg, xyz, feat, mask, idx, **kw)
            dt = min(dt, time.perf_counter() - t)
    q.put((dt, mem.delta, beta))


def _gcc_naive(s: int, n: int, q):
    import jax

    gcc, cfg, params, xyz, feat, mask, idx = _gcc_setup(s, n)
    one = jax.jit(gcc.pair_likelihood, static_argnums=(7,))
    one(params, xyz[0], feat[0], mask[0], xyz[1], feat[1], mask[1], cfg).block_until_ready()
    pairs = [(a, b) for a in range(s) for b in idx[a]][:100]  # timed on 100 pairs, scaled to S*K
    with _PeakRSS() as mem:
        t = time.perf_counter()
        for a, b in pairs:
            one(params, xyz[a], feat[a], mask[a], xyz[b], feat[b], mask[b], cfg).block_until_ready()
        dt = (time.perf_counter() - t) * (s * K) / len(pairs)
    q.put((dt, mem.delta, None))


def _run(fn, *args):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=fn, args=(*args, q))
    p.start()
    while True:  # a child that dies before reporting must not leave us waiting forever
        try:
            out = q.get(timeout=5)
            break
        except queue.Empty:
            if not p.is_alive():
                raise RuntimeError(f"{fn.__name__}{args}: the measuring process exited with code {p.exitcode}")
    p.join()
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="retrieval at 1k and 4k clouds only")
    ap.add_argument("--points", type=int, default=1024, help="points per cloud for GCC scoring")
    args = ap.parse_args()
    sizes = [1000, 4000] if args.quick else [1000, 4000, 16000]
    rows = []
    print(f"retrieval, D={D}, K={K}")
    for s in sizes:
        t_ours, m_ours, i_ours = _run(_retrieval_ours, s)
        t_naive, m_naive, i_naive = _run(_retrieval_naive, s)
        agree = bool((i_ours == i_naive).all())
        rows.append((s, t_ours, m_ours, t_naive, m_naive, agree))
        print(f"S={s:6d}  chunked jit {t_ours:7.3f} s ({s / t_ours:9.0f} clouds/s, peak +{m_ours:7.1f} MiB)  "
              f"naive numpy {t_naive:7.3f} s (peak +{m_naive:7.1f} MiB)  speed-up {t_naive / t_ours:5.2f}x  "
              f"top-4 rows agree: {agree}")
    print(f"GCC scoring, N={args.points} points, C=16, num_corr=256, 10 iterations, K={K}, {PAIR_CHUNK} pairs per call")
    gcc_rows = []
    for s in (8, 16):
        t_ours, m_ours, b_ours = _run(_gcc_ours, s, args.points, "anchors")
        t_pairs, m_pairs, b_pairs = _run(_gcc_ours, s, args.points, "pairs")
        t_naive, m_naive, _ = _run(_gcc_naive, s, args.points)
        diff = float(np.abs(b_ours - b_pairs).max())
        gcc_rows.append((s, t_ours, m_ours, t_pairs, m_pairs, t_naive, diff))
        print(f"S={s:3d} ({s * K} pairs)  anchors {t_ours:6.2f} s ({s * K / t_ours:5.0f} pairs/s, {t_ours / s * 1e3:6.1f} "
              f"ms/cloud, peak +{m_ours:6.1f} MiB)  pairs {t_pairs:6.2f} s ({s * K / t_pairs:5.0f} pairs/s, peak "
              f"+{m_pairs:6.1f} MiB)  one pair per call {t_naive:6.2f} s  anchors/pairs {t_pairs / t_ours:4.2f}x  "
              f"anchors/one {t_naive / t_ours:5.2f}x  max beta diff {diff:.1e}")
    per_cloud = gcc_rows[-1][1] / gcc_rows[-1][0]
    print("end-to-end pseudo-labelling (retrieval at S + GCC per cloud):")
    for s, t_ours, *_ in rows:
        total = t_ours + per_cloud * s
        print(f"S={s:6d}  {s / total:7.2f} clouds/s  (retrieval {100 * t_ours / total:4.1f}% of the time)")


if __name__ == "__main__":
    main()
