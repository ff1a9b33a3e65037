"""GCC throughput: pairs per second of `gcc.score_pairs` against baselines, same run, same inputs.

Measured per N (points per cloud = correspondences per pair) and power-iteration count, on
one query against 50 candidates (the paper's K; `make_query_inputs`), given to every method as
the same 50 pairs:
  * jax: `score_pairs` (matching + M + leading eigenvector + sort/scale + MLP), jitted, float32;
    it treats the 50 pairs as independent (the query's work is redone for each).
  * jax per query: `score_candidate_sets` on the same query and candidates, which does the
    query's share of the work once (its kept rows, pairwise lengths; one matching product).
  * ref: `gcc.batched._score_pairs_reference`, the plain chunked vmap of the one-pair functions
    (the former `score_pairs`); same inputs, beta difference reported.
  * torch: an SGV-style batched formulation in PyTorch (CPU): matching by mm + argmin, lengths by
    broadcast norms, power iteration with bmm, same sort/scale/MLP; chunked to ~1 GiB. Skipped
    with a message when torch is absent (optional `bench` extra).
  * eigh: numpy.linalg.eigh on the same consistency matrices vs our `leading_eigenvector`
    (eigenvector step only; at large N on a subset of the matrices, rate scaled per pair).
Memory: XLA's temporary-buffer size of the compiled `score_pairs` call and the process's peak
RSS growth over the run.

    .venv/bin/python benchmarks/gcc_throughput.py [--sizes 128,256,512,1024,4096] [--iters 5,10]
        [--pairs 50] [--out benchmarks/results/gcc_throughput.md]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax import gcc


def _rss_peak_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_inputs(p, n, c=16, seed=0):
    """Pairs of clouds: half of each pair's points are a rigid motion of the other cloud."""
    rng = np.random.default_rng(seed)
    xa = rng.uniform(-40, 40, size=(p, n, 3)).astype(np.float32)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    xb = (xa @ q.T + 3.0 + rng.normal(size=(p, n, 3)) * 0.05).astype(np.float32)
    xb[:, n // 2 :] = rng.uniform(-40, 40, size=(p, n - n // 2, 3))
    fa = rng.normal(size=(p, n, c)).astype(np.float32)
    fb = (fa + 0.2 * rng.normal(size=(p, n, c))).astype(np.float32)
    mask = np.ones((p, n), bool)
    return {"xyz": xa, "feat": fa, "mask": mask}, {"xyz": xb, "feat": fb, "mask": mask}


def make_query_inputs(k, n, c=16, seed=0):
    """One query against k candidates, as k pairs (the query repeated in batch_a).

    Each candidate sees the query from its own rigid motion; a share of its points that
    falls from 90% (the first candidate) to 0% (the last) are the query's, the rest are new.
    """
    rng = np.random.default_rng(seed)
    xa = rng.uniform(-40, 40, size=(n, 3)).astype(np.float32)
    fa = rng.normal(size=(n, c)).astype(np.float32)
    xb = np.empty((k, n, 3), np.float32)
    fb = np.empty((k, n, c), np.float32)
    for j in range(k):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        xb[j] = xa @ q.T + rng.normal(size=3) * 5.0 + rng.normal(size=(n, 3)) * 0.05
        fb[j] = fa + 0.2 * rng.normal(size=(n, c))
        new = rng.uniform(size=n) >= 0.9 * (1.0 - j / max(k - 1, 1))
        xb[j, new] = rng.uniform(-40, 40, size=(int(new.sum()), 3))
        fb[j, new] = rng.normal(size=(int(new.sum()), c))
    mask = np.ones((k, n), bool)
    return ({"xyz": np.repeat(xa[None], k, 0), "feat": np.repeat(fa[None], k, 0), "mask": mask},
            {"xyz": xb, "feat": fb, "mask": mask})


def timeit(fn, min_reps=3, budget_s=3.0):
    """Best wall time of fn() (min over repeats: the machine is shared and noisy)."""
    fn()
    best, spent, reps = float("inf"), 0.0, 0
    while reps < min_reps or (spent < budget_s and reps < 50):
        t = time.perf_counter()
        fn()
        dt = time.perf_counter() - t
        best, spent, reps = min(best, dt), spent + dt, reps + 1
    return best


def torch_scorer(torch, params, cfg):
    w = [(torch.from_numpy(np.asarray(params[f"dense_{k}"]["kernel"])),
          torch.from_numpy(np.asarray(params[f"dense_{k}"]["bias"]))) for k in range(len(params))]

    def score(xa, fa, xb, fb):
        # Matching: nearest neighbour of each a in b's feature space.
        d = (fb * fb).sum(-1)[:, None, :] - 2.0 * torch.bmm(fa, fb.transpose(1, 2))
        idx = d.argmin(-1)
        cb = torch.gather(xb, 1, idx[..., None].expand(-1, -1, 3))
        # SGV-style compatibility from broadcast lengths.
        da = torch.norm(xa[:, :, None, :] - xa[:, None, :, :], dim=-1)
        db = torch.norm(cb[:, :, None, :] - cb[:, None, :, :], dim=-1)
        m = torch.clamp(1.0 - (da - db) ** 2 / cfg.d_thr**2, min=0.0)
        eye = torch.eye(m.shape[1], dtype=torch.bool)[None]
        m = torch.where(eye, torch.ones_like(m), m)
        v = torch.ones(m.shape[0], m.shape[1], 1)
        for _ in range(cfg.num_iters):
            v = torch.bmm(m, v)
            v = v / (torch.norm(v, dim=1, keepdim=True) + 1e-6)
        e = v[..., 0]
        e = e / e.max(-1, keepdim=True).values
        e = torch.sort(e, dim=-1, descending=True).values
        h = e
        for k, (wk, bk) in enumerate(w):
            h = h @ wk + bk
            if k < len(w) - 1:
                h = torch.relu(h)
        return torch.sigmoid(h[..., 0])

    def run(ba, bb):
        n = ba["xyz"].shape[1]
        chunk = max(1, (1 << 30) // (4 * n * n * 8))  # the [c, N, N, 3] broadcasts dominate
        out = []
        with torch.no_grad():
            for s in range(0, ba["xyz"].shape[0], chunk):
                sl = slice(s, s + chunk)
                out.append(score(torch.from_numpy(ba["xyz"][sl]), torch.from_numpy(ba["feat"][sl]),
                                 torch.from_numpy(bb["xyz"][sl]), torch.from_numpy(bb["feat"][sl])))
        return torch.cat(out).numpy()

    return run


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="128,256,512,1024,4096")
    ap.add_argument("--iters", default="5,10")
    ap.add_argument("--pairs", type=int, default=50)
    ap.add_argument("--out", default=None, help="write the markdown table here")
    ap.add_argument("--torch-max-n", type=int, default=1024, help="skip the (slow) torch baseline above this N")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    iters = [int(s) for s in args.iters.split(",")]
    p = args.pairs
    try:
        import torch

        torch.set_num_threads(os.cpu_count() or 1)  # same cores as XLA's CPU thread pool
    except ImportError:
        torch = None
        print("torch not installed: skipping the PyTorch baseline (pip install '.[bench]')", file=sys.stderr)

    rss0 = _rss_peak_mib()
    rows = []
    for n in sizes:
        ba, bb = make_query_inputs(p, n)
        jba = jax.tree_util.tree_map(jnp.asarray, ba)
        jbb = jax.tree_util.tree_map(jnp.asarray, bb)
        query = {k: v[:1] for k, v in jba.items()}
        cands = {k: v[None] for k, v in jbb.items()}
        for it in iters:
            cfg = gcc.GCCConfig(num_corr=n, num_iters=it)
            params = gcc.init_gcc(jax.random.key(0), cfg)
            f = jax.jit(gcc.score_pairs, static_argnames="config")
            temp = f.lower(params, jba, jbb, config=cfg).compile().memory_analysis().temp_size_in_bytes
            budget = 3.0 if n <= 1024 else 0.0
            reps = 3 if n <= 1024 else 1
            f_ref = jax.jit(gcc.batched._score_pairs_reference, static_argnames="config")
            got = np.asarray(f(params, jba, jbb, config=cfg))
            want = np.asarray(f_ref(params, jba, jbb, config=cfg))
            # Interleave fast and reference timings so both see the same machine load.
            t_jax, t_ref = float("inf"), float("inf")
            for _ in range(2):
                t_jax = min(t_jax, timeit(lambda: f(params, jba, jbb, config=cfg).block_until_ready(), reps, budget / 2))
                t_ref = min(t_ref, timeit(lambda: f_ref(params, jba, jbb, config=cfg).block_until_ready(), reps, budget / 2))
            f_q = jax.jit(gcc.score_candidate_sets, static_argnames="config")
            temp_q = f_q.lower(params, query, cands, config=cfg).compile().memory_analysis().temp_size_in_bytes
            got_q = np.asarray(f_q(params, query, cands, config=cfg))[0]
            t_q = float("inf")
            for _ in range(2):
                t_q = min(t_q, timeit(lambda: f_q(params, query, cands, config=cfg).block_until_ready(), reps, budget / 2))
            row = {"N": n, "iters": it, "jax_pairs_s": p / t_jax, "xla_temp_mib": temp / 2**20,
                   "chunk": gcc.auto_chunk_size(p, n, n, cfg), "ref_pairs_s": p / t_ref,
                   "speedup_vs_ref": t_ref / t_jax, "ref_diff": float(np.abs(got - want).max()),
                   "query_pairs_s": p / t_q, "query_temp_mib": temp_q / 2**20,
                   "query_diff": float(np.abs(got_q - got).max())}
            if torch is not None and n <= args.torch_max_n:
                run_t = torch_scorer(torch, params, cfg)
                ref = run_t(ba, bb)
                got = np.asarray(f(params, jba, jbb, config=cfg))
                row["max_abs_diff"] = float(np.abs(ref - got).max())
                t_t = timeit(lambda: run_t(ba, bb), 2 if n <= 1024 else 1, budget)
                row["torch_pairs_s"] = p / t_t
                row["speedup_vs_torch"] = t_t / t_jax
                row["query_vs_torch"] = t_t / t_q
            # Eigenvector step alone: ours vs numpy eigh on the same matrices.
            k = p if n <= 512 else (8 if n <= 1024 else 2)
            mats = jax.jit(jax.vmap(lambda a, b: gcc.consistency_matrix(a, b, cfg.d_thr)))(jba["xyz"][:k], jbb["xyz"][:k])
            mats.block_until_ready()
            ev = jax.jit(jax.vmap(lambda m: gcc.leading_eigenvector(m, it)))
            t_ev = timeit(lambda: ev(mats).block_until_ready(), 3 if n <= 1024 else 1, budget)
            mats_np = np.asarray(mats)
            t_eigh = timeit(lambda: [np.linalg.eigh(m) for m in mats_np], 1, budget)
            row["eig_speedup_vs_eigh"] = t_eigh / t_ev
            rows.append(row)
            print({k2: (round(v, 3) if isinstance(v, float) else v) for k2, v in row.items()}, flush=True)
    rss = _rss_peak_mib() - rss0

    lines = [
        "| N | iters | chunk | jax pairs/s | reference pairs/s | jax / reference | per query pairs/s | torch pairs/s "
        "| jax / torch | per query / torch | eigvec step: jax / eigh | XLA temp MiB (per query) "
        "| max abs beta diff vs reference | per query | vs torch |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    nan = float("nan")
    for r in rows:
        lines.append(
            f"| {r['N']} | {r['iters']} | {r['chunk']} | {r['jax_pairs_s']:.0f} | {r['ref_pairs_s']:.0f} | "
            f"{r['speedup_vs_ref']:.1f}x | {r['query_pairs_s']:.0f} | "
            f"{r.get('torch_pairs_s', nan):.0f} | {r.get('speedup_vs_torch', nan):.1f}x | "
            f"{r.get('query_vs_torch', nan):.1f}x | "
            f"{r['eig_speedup_vs_eigh']:.0f}x | {r['xla_temp_mib']:.0f} ({r['query_temp_mib']:.0f}) | "
            f"{r['ref_diff']:.1e} | {r['query_diff']:.1e} | {r.get('max_abs_diff', nan):.1e} |"
        )
    table = "\n".join(lines)
    print(table)
    print(f"peak RSS growth over the run: {rss:.0f} MiB (torch baseline included)")
    if args.out:
        cmd = "  ".join(["", ".venv/bin/python benchmarks/gcc_throughput.py", *(argv if argv is not None else sys.argv[1:])])
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.write("# GCC throughput (`gcc.score_pairs`)\n\n")
            fh.write(f"Command:\n\n```\n{cmd.strip()}\n```\n\n")
            fh.write(f"{p} candidate pairs per call, N points per cloud = N correspondences, 16-d features; "
                     f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} cores (shared).\n\n")
            fh.write(f"Load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other jobs share them).\n\n")
            fh.write(table + "\n\n")
            fh.write(f"Peak RSS growth over the whole run: {rss:.0f} MiB (includes the torch baseline).\n")
    return rows


if __name__ == "__main__":
    main()
