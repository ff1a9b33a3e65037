"""Loop-closure index latency: add and query (GCC verification of the top-k included) per scan.

  .venv/bin/python benchmarks/index_latency.py [--sizes 100 1000 5000] [--queries 10] [--top-k 20]

Model: ModelConfig.demo() (1024 points, 16-d local features, 256-d descriptor), randomly
initialised (latency does not depend on the weights); GCC: GCCConfig() defaults (256
correspondences). The index is filled to each size with copies of encoded random clouds
(`_append`; encoding 5k scans would only measure `add` 5k times). Baseline, same run: brute-force
L2 retrieval of the top-k without verification (numpy), to show what verification costs.
Peak memory: the process's maximum resident set size (ru_maxrss) after each size.
"""

from __future__ import annotations

import argparse
import resource
import time

import jax
import numpy as np

from geoadapt_jax.checkpoints import Bundle
from geoadapt_jax.data import PreprocessConfig
from geoadapt_jax.gcc import GCCConfig, init_gcc
from geoadapt_jax.index import LoopClosureIndex
from geoadapt_jax.models import ModelConfig, init_model


def _scan(rng, n=20000):
    # A ground plane plus boxes-worth of clutter within 50 m: enough structure for voxels.
    xy = rng.uniform(-50, 50, (n, 2))
    z = np.where(rng.uniform(size=n) < 0.5, -1.7, rng.uniform(-1.7, 5.0, n))
    return np.concatenate([xy, z[:, None], np.zeros((n, 1))], axis=1).astype(np.float32)


def _ms(fn, reps):
    fn()  # compile / warm
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return 1e3 * (time.perf_counter() - t) / reps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 5000])
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--top-k", type=int, default=20)
    args = ap.parse_args()
    mc = ModelConfig.demo()
    pc = PreprocessConfig.for_dataset("synthetic", num_points=mc.num_points)
    gc = GCCConfig()
    b = Bundle(mc, pc, init_model(jax.random.key(0), mc), gc, init_gcc(jax.random.key(1), gc), {})
    rng = np.random.default_rng(0)
    scans = [_scan(rng) for _ in range(4)]
    idx = LoopClosureIndex(b, time_window=0.0, top_k=args.top_k, beta_threshold=2.0)
    enc = [idx.encode(s, i) for i, s in enumerate(scans)]
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}; {idx.bytes_per_scan:,} bytes a stored scan")
    rows = []
    for size in args.sizes:
        while len(idx) < size:
            k = min(512, size - len(idx))
            e = enc[len(idx) % len(enc)]
            idx._append(np.repeat(e[0][None], k, 0) + rng.normal(0, 1e-3, (k, e[0].shape[0])).astype(np.float32),
                        np.repeat(e[1][None], k, 0), np.repeat(e[2][None], k, 0), np.repeat(e[3][None], k, 0),
                        np.arange(len(idx), len(idx) + k, dtype=np.float64))
        q = scans[0]
        encode_ms = _ms(lambda: idx.encode(q, 0), args.queries)
        query_ms = _ms(lambda: idx.query(q), args.queries)
        desc = enc[0][0]
        l2_ms = _ms(lambda: idx._retrieve(desc, None, args.top_k), args.queries * 10)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        rows.append((size, encode_ms, query_ms, l2_ms, query_ms - encode_ms - l2_ms, peak))
        print(f"size {size}: add (encode) {encode_ms:.1f} ms, query {query_ms:.1f} ms, L2 top-{args.top_k} {l2_ms:.3f} ms, "
              f"peak RSS {peak:.0f} MiB", flush=True)
    print("\n| index size | add ms/scan | query ms/scan (incl. verification of top-%d) | brute-force L2 top-%d ms | verification ms (query - encode - L2) | query / L2 | peak RSS MiB |" % (args.top_k, args.top_k))
    print("|---|---|---|---|---|---|---|")
    for size, e, qm, l2, v, peak in rows:
        print(f"| {size} | {e:.1f} | {qm:.1f} | {l2:.3f} | {v:.1f} | {qm / l2:.0f}x | {peak:.0f} |")


if __name__ == "__main__":
    main()
