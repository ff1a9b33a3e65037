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

The reuse table (`--tables reuse`) times what a user of the library writes against the internal
path, on the same query and 50 candidates, interleaved:
  * internal: `gcc.candidate_set_profiles` (the pipeline's per-query call; profiles + scores);
  * reuse example: docs/gcc.md's `rerank` (section "Reuse"), executed from the Markdown as
    written: top-k retrieval by a global descriptor, gather, `gcc.verify`, SGV re-ranking;
  * primitives: docs/gcc.md's `sgv_one` (`match_features` -> `select_correspondences` ->
    `sgv_score`) under `jit(vmap)`, the composition the documentation calls the research path.
Per method: pairs/s, XLA temporary bytes of the compiled call and peak RSS growth while timing.

    .venv/bin/python benchmarks/gcc_throughput.py [--sizes 128,256,512,1024,4096] [--iters 5,10]
        [--pairs 50] [--tables main,reuse] [--out benchmarks/results/gcc_throughput.md]
"""

from __future__ import annotations

import argparse
import functools
import os
import pathlib
import re
import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax import gcc

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _memory import PeakRSS  # noqa: E402  (benchmarks/ is on sys.path)

DOCS_GCC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "gcc.md"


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


def doc_reuse_namespace(names):
    """Runs the Python blocks of docs/gcc.md's "Reuse" section, in order, on `names`.

    Returns their namespace (with `rerank`, `verify_topk`, `sgv_one`, `SGV`): the benchmark times
    the documented code itself, not a copy of it.
    """
    text = DOCS_GCC.read_text(encoding="utf-8")
    m = re.search(r"^## Reuse\b.*?(?=^## )", text, flags=re.S | re.M)
    if m is None:
        raise SystemExit(f"no '## Reuse' section in {DOCS_GCC}")
    blocks = re.findall(r"^```python\n(.*?)^```", m.group(0), flags=re.S | re.M)
    ns = dict(names)
    for b in blocks:
        exec(compile(b, f"{DOCS_GCC}#Reuse", "exec"), ns)  # noqa: S102  (the documentation's own code)
    for need in ("rerank", "sgv_one"):
        if need not in ns:
            raise SystemExit(f"docs/gcc.md 'Reuse' no longer defines {need!r}; update the benchmark")
    return ns


def _temp_mib(jitted, *args, **kw):
    return jitted.lower(*args, **kw).compile().memory_analysis().temp_size_in_bytes / 2**20


def reuse_rows(sizes, iters, p, rounds=3, budget_s=1.0):
    """The reuse example and the primitives against the internal fast path, interleaved per N."""
    rows = []
    for n in sizes:
        ba, bb = make_query_inputs(p, n)
        qx, qf, qm = (jnp.asarray(ba[k][0]) for k in ("xyz", "feat", "mask"))
        dx, df, dm = (jnp.asarray(bb[k]) for k in ("xyz", "feat", "mask"))
        rng = np.random.default_rng(n)
        db_global = jnp.asarray(rng.normal(size=(p, 8)), jnp.float32)
        query_global = db_global[0] + 0.01
        ns = doc_reuse_namespace({"query_xyz": qx, "query_feat": qf, "query_mask": qm, "db_xyz": dx, "db_feat": df,
                                  "db_mask": dm, "query_global": query_global, "db_global": db_global})
        query = {"xyz": qx[None], "feat": qf[None], "mask": qm[None]}
        cands = {"xyz": dx[None], "feat": df[None], "mask": dm[None]}
        for it in iters:
            cfg = gcc.GCCConfig(num_corr=n, num_iters=it)
            f_int = jax.jit(gcc.candidate_set_profiles, static_argnames="config")
            f_reuse = ns["rerank"]
            f_prim = jax.jit(jax.vmap(functools.partial(ns["sgv_one"], config=cfg), in_axes=(None, None, None, 0, 0, 0)))
            methods = {
                "internal": (lambda: f_int(query, cands, config=cfg)[1],
                             _temp_mib(f_int, query, cands, config=cfg)),
                "reuse": (lambda: f_reuse(qx, qf, qm, dx, df, dm, query_global, db_global, k=p, config=cfg)[1],
                          _temp_mib(f_reuse, qx, qf, qm, dx, df, dm, query_global, db_global, k=p, config=cfg)),
                "primitives": (lambda: f_prim(qx, qf, qm, dx, df, dm), _temp_mib(f_prim, qx, qf, qm, dx, df, dm)),
            }
            s_int = np.asarray(methods["internal"][0]())[0]
            ranked, s_reuse = f_reuse(qx, qf, qm, dx, df, dm, query_global, db_global, k=p, config=cfg)
            s_prim = np.asarray(methods["primitives"][0]())
            back = np.empty(p, np.float32)
            back[np.asarray(ranked)] = np.asarray(s_reuse)  # the reuse example returns scores in its ranked order
            best = {k: float("inf") for k in methods}
            rss = {k: 0.0 for k in methods}
            for _ in range(rounds):  # interleaved: every method sees the same machine load
                for k, (fn, _) in methods.items():
                    with PeakRSS() as mem:
                        best[k] = min(best[k], timeit(lambda: fn().block_until_ready(), 3, budget_s))
                    rss[k] = max(rss[k], mem.delta)
            row = {"N": n, "iters": it, **{f"{k}_pairs_s": p / best[k] for k in methods},
                   **{f"{k}_temp_mib": methods[k][1] for k in methods}, **{f"{k}_rss_mib": rss[k] for k in methods},
                   "reuse_vs_internal": best["internal"] / best["reuse"],
                   "primitives_vs_internal": best["internal"] / best["primitives"],
                   "reuse_diff": float(np.abs(back - s_int).max()), "primitives_diff": float(np.abs(s_prim - s_int).max())}
            rows.append(row)
            print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    return rows


def reuse_table(rows):
    lines = [
        "| N | iters | internal pairs/s | reuse example pairs/s | reuse / internal | primitives pairs/s "
        "| primitives / internal | XLA temp MiB: internal / reuse / primitives "
        "| peak RSS growth MiB: internal / reuse / primitives | max abs score diff vs internal: reuse / primitives |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['N']} | {r['iters']} | {r['internal_pairs_s']:.0f} | {r['reuse_pairs_s']:.0f} | "
            f"{r['reuse_vs_internal']:.2f}x | {r['primitives_pairs_s']:.0f} | {r['primitives_vs_internal']:.2f}x | "
            f"{r['internal_temp_mib']:.1f} / {r['reuse_temp_mib']:.1f} / {r['primitives_temp_mib']:.1f} | "
            f"{r['internal_rss_mib']:.0f} / {r['reuse_rss_mib']:.0f} / {r['primitives_rss_mib']:.0f} | "
            f"{r['reuse_diff']:.1e} / {r['primitives_diff']:.1e} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="128,256,512,1024,4096")
    ap.add_argument("--iters", default="5,10")
    ap.add_argument("--pairs", type=int, default=50)
    ap.add_argument("--out", default=None, help="write the markdown table here")
    ap.add_argument("--torch-max-n", type=int, default=1024, help="skip the (slow) torch baseline above this N")
    ap.add_argument("--tables", default="main,reuse", help="main (all methods), reuse (docs' reuse example)")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    iters = [int(s) for s in args.iters.split(",")]
    tables = set(args.tables.split(","))
    p = args.pairs
    if not tables <= {"main", "reuse"}:
        raise SystemExit(f"--tables: expected a subset of main,reuse, got {args.tables}")
    cmd = "  ".join(["", ".venv/bin/python benchmarks/gcc_throughput.py", *(argv if argv is not None else sys.argv[1:])])
    if "main" not in tables:
        rss0 = _rss_peak_mib()
        rows = reuse_rows(sizes, iters, p)
        table = reuse_table(rows)
        print(table)
        rss = _rss_peak_mib() - rss0
        print(f"peak RSS growth over the run: {rss:.0f} MiB")
        if args.out:
            with open(args.out, "w", encoding="utf-8") as fh:
                fh.write("# GCC throughput: the documented reuse example against the internal path\n\n")
                fh.write(f"Command:\n\n```\n{cmd.strip()}\n```\n\n")
                fh.write(f"One query against {p} candidates, N points per cloud = N correspondences, 16-d features; "
                         f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} cores (shared); "
                         f"load average at the end {os.getloadavg()[0]:.1f}.\n\n")
                fh.write(table + "\n\n")
                fh.write(f"Peak RSS growth over the whole run: {rss:.0f} MiB.\n")
        return rows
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
    reuse = reuse_rows(sizes, iters, p) if "reuse" in tables else []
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
    if reuse:
        table += "\n\nThe documented reuse example (docs/gcc.md) against the internal path:\n\n" + reuse_table(reuse)
    print(table)
    print(f"peak RSS growth over the run: {rss:.0f} MiB (torch baseline included)")
    if args.out:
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
