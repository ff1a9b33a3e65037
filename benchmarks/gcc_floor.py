"""Where the time of one query's GCC call goes, and what each step costs on its own.

For one query against 50 candidates (`gcc_throughput.make_query_inputs`) at N points =
N correspondences, this times, in the same run and each jitted on its own:
  * the whole per-query call (`gcc.score_candidate_sets`, as in `gcc_throughput.py`);
  * the power iteration alone on one chunk of consistency matrices (the library's chunk, about
    1 MiB, which stays in cache as in the real call), `num_iters` matrix-vector products and
    normalisations, and the bare products without normalisation; scaled to 50 pairs;
  * building the 50 consistency matrices from the query's pairwise lengths and the candidates'
    matched coordinates;
  * the matching product alone ([50 N, C+1] x [C+1, N], in the library's 4 MiB steps) and the
    cheapest possible reduction of it (a min over b without the index);
  * the PyTorch baseline of `gcc_throughput.py` (same inputs), which sets the "30x" budget.
Each is reported in microseconds per pair, next to the budgets the throughput targets allow
(1e6 / 10,000 us for 10,000 pairs/s; 1e6 / (30 x torch pairs/s) for 30x torch). The steps run
one after another inside the real call, so their floors add up to a lower bound of it (within
the noise of a shared machine: every number is the minimum over repeats).

    .venv/bin/python benchmarks/gcc_floor.py [--sizes 256] [--iters 5,10] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from gcc_throughput import make_query_inputs, timeit, torch_scorer  # noqa: E402

from geoadapt_jax import gcc  # noqa: E402
from geoadapt_jax.gcc import batched, core  # noqa: E402


def _inputs(n, k):
    ba, bb = make_query_inputs(k, n)
    jba = jax.tree_util.tree_map(jnp.asarray, ba)
    jbb = jax.tree_util.tree_map(jnp.asarray, bb)
    return ba, bb, jba, jbb


def measure(n, it, k=50, torch=None, rounds=4):
    ba, bb, jba, jbb = _inputs(n, k)
    query = {kk: v[:1] for kk, v in jba.items()}
    cands = {kk: v[None] for kk, v in jbb.items()}
    cfg = gcc.GCCConfig(num_corr=n, num_iters=it)
    params = gcc.init_gcc(jax.random.key(0), cfg)
    rows = {}

    whole = jax.jit(gcc.score_candidate_sets, static_argnames="config")
    fns = {}  # name -> (callable, pairs it scores per call)
    fns["whole per-query call"] = (lambda: whole(params, query, cands, config=cfg).block_until_ready(), k)

    # Matched coordinates as the route computes them (first num_corr rows of the query).
    xa = jba["xyz"][0]
    fa = jba["feat"][0]
    rhs = batched._match_rhs(fa[:n])
    lhs = jax.vmap(batched._match_lhs)(jbb["feat"], jbb["mask"])  # [k, N, C+1]
    rows_b = jax.jit(lambda l: jax.vmap(lambda li: batched._first_argmin_rows(li @ rhs.T))(l))(lhs)
    len_a = batched._lengths(xa.T)
    cb = jax.vmap(lambda x, r: x.T[:, r])(jbb["xyz"], rows_b)  # [k, 3, N]
    inv = 1.0 / (cfg.d_thr * cfg.d_thr)

    def build(c):
        diff = len_a - batched._lengths(c)
        return jnp.maximum(0.0, 1.0 - diff * diff * inv)

    build_j = jax.jit(jax.vmap(build))
    fns["build M (50 matrices)"] = (lambda: build_j(cb).block_until_ready(), k)
    mats = build_j(cb)
    chunk = batched.auto_chunk_size(k, n, n, cfg)
    ones = jnp.ones((n,), jnp.float32)

    def pi(m):
        def body(_, v):
            w = (m @ v[:, None])[:, 0] * ones
            return w / (core._safe_norm(w) + core._POWER_EPS)

        return lax.fori_loop(0, it, body, ones)

    def bare(m):
        return lax.fori_loop(0, it, lambda _, v: (m @ v[:, None])[:, 0] * (1.0 / n), ones)

    # One chunk's matrices, as in the real call, where each chunk's M is built just before its
    # power iteration and stays in cache; timed per chunk and scaled to the 50 pairs.
    block = mats[:chunk]
    pi_j = jax.jit(jax.vmap(pi))
    bare_j = jax.jit(jax.vmap(bare))
    fns[f"power iteration ({it} products + normalise)"] = (lambda: pi_j(block).block_until_ready(), chunk)
    fns[f"  of which the {it} bare products"] = (lambda: bare_j(block).block_until_ready(), chunk)

    step = max(1, batched._MATCH_BYTES // (4 * n * n))

    def product(l):
        return (l.reshape(-1, l.shape[-1]) @ rhs.T).reshape(l.shape[0], n, n)

    def tournament_free_min(l):  # values only: the cheapest reduction over b
        s = product(l)
        while s.shape[1] > 1:
            s = jnp.minimum(lax.slice_in_dim(s, 0, None, 2, 1), lax.slice_in_dim(s, 1, None, 2, 1))
        return s[:, 0]

    prod_j = jax.jit(lambda l: batched._chunked(lambda x: jnp.sum(product(x), axis=(1, 2)), (l,), step))
    vmin_j = jax.jit(lambda l: batched._chunked(tournament_free_min, (l,), step))
    match_j = jax.jit(lambda l: batched._chunked(lambda x: batched._first_argmin_rows(product(x), axis=1), (l,), step))
    fns["matching product (+ a sum)"] = (lambda: prod_j(lhs).block_until_ready(), k)
    fns["matching product + min over b (no index)"] = (lambda: vmin_j(lhs).block_until_ready(), k)
    fns["matching product + first-index argmin"] = (lambda: match_j(lhs).block_until_ready(), k)
    assert np.array_equal(np.asarray(match_j(lhs)), np.asarray(rows_b))
    if torch is not None:
        run_t = torch_scorer(torch, params, cfg)
        fns["torch baseline"] = (lambda: run_t(ba, bb), k)
    # Rounds over all steps, best of each: every step sees the same spread of machine load.
    for _ in range(rounds):
        for name, (fn, pairs) in fns.items():
            us = timeit(fn, 2, 0.5) / pairs * 1e6
            rows[name] = min(rows.get(name, float("inf")), us)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="256")
    ap.add_argument("--iters", default="5,10")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    try:
        import torch

        torch.set_num_threads(os.cpu_count() or 1)
    except ImportError:
        torch = None
    lines = []
    for n in (int(s) for s in args.sizes.split(",")):
        for it in (int(s) for s in args.iters.split(",")):
            res = measure(n, it, torch=torch)
            t_torch = res.get("torch baseline")
            lines.append(f"\n### N = {n}, {it} iterations\n")
            lines.append("| step (timed alone) | us / pair | pairs/s if it were all |")
            lines.append("|---|---:|---:|")
            for name, us in res.items():
                lines.append(f"| {name} | {us:.1f} | {1e6 / us:,.0f} |")
            floor = (res[f"power iteration ({it} products + normalise)"] + res["build M (50 matrices)"]
                     + res["matching product + min over b (no index)"])
            lines.append(f"| floor: power iteration + build M + product with min | {floor:.1f} | {1e6 / floor:,.0f} |")
            lines.append("| budget for 10,000 pairs/s | 100.0 | 10,000 |")
            if t_torch:
                lines.append(f"| budget for 30x torch | {t_torch / 30:.1f} | {30e6 / t_torch:,.0f} |")
            print("\n".join(lines[-(len(res) + 6):]), flush=True)
    if args.out:
        cmd = " ".join([".venv/bin/python benchmarks/gcc_floor.py", *(argv if argv is not None else sys.argv[1:])])
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.write("# GCC per-query call: time per step\n\n")
            fh.write(f"Command:\n\n```\n{cmd}\n```\n\n")
            fh.write(f"One query against 50 candidates, 16-d features; jax {jax.__version__} on "
                     f"{jax.devices()[0].platform}, {os.cpu_count()} cores; minimum over repeats.\n")
            fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
