"""Pseudo-labelling's GCC call: `score_candidate_sets` with and without the shared-anchor route.

The pipeline scores whole anchors (each against its K retrieved candidates) in calls of a few
anchors. This times one such call as the demo makes it (anchor-context GCC, num_corr 256,
clouds of 1024 points, 16-d features, 5 anchors x 50 candidates) on the shared-anchor route and
on the repeated-anchor route it replaced (`pair_profiles_and_scores` of the A*K pairs), same
process, same inputs, interleaved, best of repeats.

    .venv/bin/python benchmarks/gcc_candidate_sets.py [--anchors 5] [--k 50] [--points 1024]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax import gcc
from geoadapt_jax.gcc import batched, classifier

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from gcc_throughput import make_query_inputs  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--anchors", type=int, default=5)
    ap.add_argument("--k", type=int, default=50)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--num-corr", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args(argv)
    a_n, k, n = args.anchors, args.k, args.points
    qs = [make_query_inputs(k, n, seed=s) for s in range(a_n)]
    anchors = {f: jnp.asarray(np.stack([q[0][f][0] for q in qs])) for f in ("xyz", "feat", "mask")}
    cands = {f: jnp.asarray(np.stack([q[1][f] for q in qs])) for f in ("xyz", "feat", "mask")}
    cfg = gcc.GCCConfig(num_corr=args.num_corr, context="anchor")
    params = gcc.init_gcc(jax.random.key(0), cfg)

    def repeated(p, an, cs):  # the route before: every pair on its own
        rep = {f: jnp.repeat(an[f], k, axis=0) for f in an}
        flat = {f: cs[f].reshape((a_n * k,) + cs[f].shape[2:]) for f in cs}
        prof, _, score = gcc.pair_profiles_and_scores(rep, flat, cfg)
        logits = classifier.candidate_logits(p, prof.reshape(a_n, k, -1), score.reshape(a_n, k), cfg)
        return jax.nn.sigmoid(logits)

    fns = {"shared anchor": jax.jit(lambda p, an, cs: gcc.score_candidate_sets(p, an, cs, cfg)),
           "repeated anchor": jax.jit(repeated)}
    outs = {name: np.asarray(f(params, anchors, cands)) for name, f in fns.items()}
    best = {name: float("inf") for name in fns}
    for _ in range(args.repeats):
        for name, f in fns.items():
            t = time.perf_counter()
            f(params, anchors, cands).block_until_ready()
            best[name] = min(best[name], time.perf_counter() - t)
    pairs = a_n * k
    print(f"{a_n} anchors x {k} candidates, {n} points, num_corr {args.num_corr}, context=anchor, "
          f"matching step {batched._MATCH_BYTES >> 20} MiB")
    print("| route | s per call | pairs/s |\n|---|---|---|")
    for name in fns:
        print(f"| {name} | {best[name]:.3f} | {pairs / best[name]:.0f} |")
    print(f"shared / repeated: {best['repeated anchor'] / best['shared anchor']:.2f}x; "
          f"max abs beta difference {np.abs(outs['shared anchor'] - outs['repeated anchor']).max():.1e}")


if __name__ == "__main__":
    main()
