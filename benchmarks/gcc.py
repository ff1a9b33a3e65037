"""GCC benchmarks: throughput against baselines, the per-step floor of one query's call, the
per-query call's settings, the pseudo-labelling call's routes and the host-device split.

    .venv/bin/python -m benchmarks.gcc throughput [--sizes 128,256,512,1024,4096] [--iters 5,10]
        [--pairs 50] [--tables main,reuse] [--torch-max-n 1024] [--write]
    .venv/bin/python -m benchmarks.gcc floor [--sizes 256] [--iters 5,10] [--write]
    .venv/bin/python -m benchmarks.gcc per-query [--rounds 8] [--points 256] [--iters 10] [--write]
    .venv/bin/python -m benchmarks.gcc candidate-sets [--anchors 5] [--k 50] [--points 1024] [--write]
    .venv/bin/python -m benchmarks.gcc host-devices [--sizes 128,256,512,1024] [--devices 1,2] [--write]
    ... --smoke                                   # every measurement at its smallest sizes

throughput: pairs per second of `gcc.score_pairs` against baselines, same run, same inputs, per
N (points per cloud = correspondences per pair) and power-iteration count, on one query against
50 candidates (the paper's K; `make_query_inputs`), given to every method as the same 50 pairs:
  * jax: `score_pairs` (matching + M + leading eigenvector + sort/scale + MLP), jitted, float32;
    it treats the 50 pairs as independent (the query's work is redone for each).
  * jax per query: `score_candidate_sets` on the same query and candidates, which does the
    query's share of the work once (its kept rows, pairwise lengths; one matching product).
  * ref: the plain chunked vmap of the one-pair functions (the former `score_pairs`,
    `testing.score_pairs_reference`); same inputs, beta difference reported.
  * torch: an SGV-style batched formulation in PyTorch (CPU): matching by mm + argmin, lengths by
    broadcast norms, power iteration with bmm, same sort/scale/MLP; chunked to ~1 GiB. Skipped
    with a message when torch is absent (optional `bench` extra).
  * eigh: numpy.linalg.eigh on the same consistency matrices vs our `leading_eigenvector`
    (eigenvector step only; at large N on a subset of the matrices, rate scaled per pair).
  Memory: XLA's temporary-buffer size of the compiled `score_pairs` call and the process's peak
  RSS growth over the run.
  The reuse table (`--tables reuse`) times what a user of the library writes against the internal
  path, on the same query and 50 candidates, interleaved:
  * internal: `batched.candidate_set_profiles` (the pipeline's per-query call; profiles + scores);
  * reuse example: docs/gcc.md's `rerank` (section "Reuse"), executed from the Markdown as
    written: top-k retrieval by a global descriptor, gather, `gcc.verify`, SGV re-ranking;
  * primitives: docs/gcc.md's `sgv_one` (`match_features` -> `select_correspondences` ->
    `sgv_score`) under `jit(vmap)`, the composition the documentation calls the research path.
  Per method: pairs/s, XLA temporary bytes of the compiled call and peak RSS growth while timing.

floor: where the time of one query's GCC call goes, and what each step costs on its own. For one
query against 50 candidates at N points = N correspondences, in the same run, each jitted alone:
  * the whole per-query call (`gcc.score_candidate_sets`, as in `throughput`);
  * the power iteration alone on one chunk of consistency matrices (the library's chunk, about
    1 MiB, which stays in cache as in the real call), `num_iters` matrix-vector products and
    normalisations, and the bare products without normalisation; scaled to 50 pairs;
  * building the 50 consistency matrices from the query's pairwise lengths and the candidates'
    matched coordinates;
  * the matching product alone ([50 N, C+1] x [C+1, N], in the library's 4 MiB steps) and the
    cheapest possible reduction of it (a min over b without the index);
  * the PyTorch baseline of `throughput` (same inputs), which sets the "30x" budget.
  Each is reported in microseconds per pair, next to the budgets the throughput targets allow
  (1e6 / 10,000 us for 10,000 pairs/s; 1e6 / (30 x torch pairs/s) for 30x torch). The steps run
  one after another inside the real call, so their floors add up to a lower bound of it (within
  the noise of a shared machine: every number is the minimum over repeats).

per-query: pairs/s of the bare per-query call (`score_candidate_sets`, one query against 50
candidates, `make_query_inputs`), the current matching settings against the previous ones
(tournament argmin over all rows, 4 MiB matching steps), interleaved, best of the rounds.

candidate-sets: pseudo-labelling's GCC call, `score_candidate_sets` with and without the
shared-anchor route. The pipeline scores whole anchors (each against its K retrieved
candidates) in calls of a few anchors; this times one such call as the demo makes it
(anchor-context GCC, num_corr 256, clouds of 1024 points, 16-d features, 5 anchors x 50
candidates) on the shared-anchor route and on the repeated-anchor route it replaced
(`pair_profiles_and_scores` of the A*K pairs), same process, same inputs, interleaved.

host-devices: `score_pairs` with the pair axis split over D host (CPU) devices against one
device. XLA on CPU runs each of the GCC's small fused loops on one thread, so one process uses
one core; splitting the pairs over D host devices (`--xla_force_host_platform_device_count=D`,
a mesh over the pair axis) puts D cores to work. Each (D, N) runs in its own process (the
device count is fixed at JAX start-up); baseline = D = 1 in the same run.
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from benchmarks import harness
from geoadapt_jax import gcc, testing
from geoadapt_jax.gcc import batched, core

DOCS_GCC = harness.ROOT / "docs" / "gcc.md"
MODULE = "benchmarks.gcc"


# ------------------------------------------------------------------------------------------ inputs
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



# ------------------------------------------------------------------------------------------ throughput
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
            f_int = jax.jit(batched.candidate_set_profiles, static_argnames="config")
            f_reuse = ns["rerank"]
            f_prim = jax.jit(jax.vmap(functools.partial(ns["sgv_one"], config=cfg), in_axes=(None, None, None, 0, 0, 0)))
            methods = {
                "internal": (lambda: f_int(query, cands, config=cfg)[1],
                             harness.xla_temp_mib(f_int, query, cands, config=cfg)),
                "reuse": (lambda: f_reuse(qx, qf, qm, dx, df, dm, query_global, db_global, k=p, config=cfg)[1],
                          harness.xla_temp_mib(f_reuse, qx, qf, qm, dx, df, dm, query_global, db_global, k=p, config=cfg)),
                "primitives": (lambda: f_prim(qx, qf, qm, dx, df, dm), harness.xla_temp_mib(f_prim, qx, qf, qm, dx, df, dm)),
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
                    with harness.PeakRSS() as mem:
                        best[k] = min(best[k], harness.timeit(lambda: fn().block_until_ready(), 3, budget_s))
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




def _torch():
    try:
        import torch

        torch.set_num_threads(os.cpu_count() or 1)  # same cores as XLA's CPU thread pool
        return torch
    except ImportError:
        print("torch not installed: skipping the PyTorch baseline (pip install '.[bench]')", file=sys.stderr)
        return None


def throughput(args):
    sizes = [int(s) for s in args.sizes.split(",")]
    iters = [int(s) for s in args.iters.split(",")]
    tables = set(args.tables.split(","))
    p = args.pairs
    if not tables <= {"main", "reuse"}:
        raise SystemExit(f"--tables: expected a subset of main,reuse, got {args.tables}")
    setting = (f"N points per cloud = N correspondences, 16-d features; jax {jax.__version__} on "
               f"{jax.devices()[0].platform}, {os.cpu_count()} cores (shared)")
    if "main" not in tables:
        rss0 = harness.maxrss_mib()
        rows = reuse_rows(sizes, iters, p)
        table = reuse_table(rows)
        print(table)
        rss = harness.maxrss_mib() - rss0
        print(f"peak RSS growth over the run: {rss:.0f} MiB")
        if args.write:
            harness.write_table("gcc_throughput", "reuse", f"One query against {p} candidates, {setting}; load average "
                                f"at the end {os.getloadavg()[0]:.1f}.\n\n{table}\n\nPeak RSS growth over the whole "
                                f"run: {rss:.0f} MiB.", args.cmd)
        return rows
    torch = _torch()

    rss0 = harness.maxrss_mib()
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
            f_ref = jax.jit(testing.score_pairs_reference, static_argnames="config")
            got = np.asarray(f(params, jba, jbb, config=cfg))
            want = np.asarray(f_ref(params, jba, jbb, config=cfg))
            # Interleave fast and reference timings so both see the same machine load.
            t_jax, t_ref = float("inf"), float("inf")
            for _ in range(2):
                t_jax = min(t_jax, harness.timeit(lambda: f(params, jba, jbb, config=cfg).block_until_ready(), reps, budget / 2))
                t_ref = min(t_ref, harness.timeit(lambda: f_ref(params, jba, jbb, config=cfg).block_until_ready(), reps, budget / 2))
            f_q = jax.jit(gcc.score_candidate_sets, static_argnames="config")
            temp_q = f_q.lower(params, query, cands, config=cfg).compile().memory_analysis().temp_size_in_bytes
            got_q = np.asarray(f_q(params, query, cands, config=cfg))[0]
            t_q = float("inf")
            for _ in range(2):
                t_q = min(t_q, harness.timeit(lambda: f_q(params, query, cands, config=cfg).block_until_ready(), reps, budget / 2))
            row = {"N": n, "iters": it, "jax_pairs_s": p / t_jax, "xla_temp_mib": temp / 2**20,
                   "chunk": testing.auto_chunk_size(p, n, n, cfg), "ref_pairs_s": p / t_ref,
                   "speedup_vs_ref": t_ref / t_jax, "ref_diff": float(np.abs(got - want).max()),
                   "query_pairs_s": p / t_q, "query_temp_mib": temp_q / 2**20,
                   "query_diff": float(np.abs(got_q - got).max())}
            if torch is not None and n <= args.torch_max_n:
                run_t = torch_scorer(torch, params, cfg)
                ref = run_t(ba, bb)
                got = np.asarray(f(params, jba, jbb, config=cfg))
                row["max_abs_diff"] = float(np.abs(ref - got).max())
                t_t = harness.timeit(lambda: run_t(ba, bb), 2 if n <= 1024 else 1, budget)
                row["torch_pairs_s"] = p / t_t
                row["speedup_vs_torch"] = t_t / t_jax
                row["query_vs_torch"] = t_t / t_q
            # Eigenvector step alone: ours vs numpy eigh on the same matrices.
            k = p if n <= 512 else (8 if n <= 1024 else 2)
            mats = jax.jit(jax.vmap(lambda a, b: core.consistency_matrix(a, b, cfg.d_thr)))(jba["xyz"][:k], jbb["xyz"][:k])
            mats.block_until_ready()
            ev = jax.jit(jax.vmap(lambda m: core.leading_eigenvector(m, it)))
            t_ev = harness.timeit(lambda: ev(mats).block_until_ready(), 3 if n <= 1024 else 1, budget)
            mats_np = np.asarray(mats)
            t_eigh = harness.timeit(lambda: [np.linalg.eigh(m) for m in mats_np], 1, budget)
            row["eig_speedup_vs_eigh"] = t_eigh / t_ev
            rows.append(row)
            print({k2: (round(v, 3) if isinstance(v, float) else v) for k2, v in row.items()}, flush=True)
    reuse = reuse_rows(sizes, iters, p) if "reuse" in tables else []
    rss = harness.maxrss_mib() - rss0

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
    if args.write:
        harness.write_table("gcc_throughput", "main", f"{p} candidate pairs per call, {setting}. Load average at the "
                            f"end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (other jobs share them).\n\n"
                            f"{table}\n\nPeak RSS growth over the whole run: {rss:.0f} MiB (includes the torch "
                            f"baseline).", args.cmd)
    return rows


# ------------------------------------------------------------------------------------------ floor
def _floor_inputs(n, k):
    ba, bb = make_query_inputs(k, n)
    jba = jax.tree_util.tree_map(jnp.asarray, ba)
    jbb = jax.tree_util.tree_map(jnp.asarray, bb)
    return ba, bb, jba, jbb


def floor_steps(n, it, k=50, torch=None, rounds=4):
    ba, bb, jba, jbb = _floor_inputs(n, k)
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
    rhs = testing.match_rhs(fa[:n])
    lhs = jax.vmap(testing.match_lhs)(jbb["feat"], jbb["mask"])  # [k, N, C+1]
    rows_b = jax.jit(lambda l: jax.vmap(lambda li: testing.first_argmin_rows(li @ rhs.T))(l))(lhs)
    len_a = testing.pairwise_lengths(xa.T)
    cb = jax.vmap(lambda x, r: x.T[:, r])(jbb["xyz"], rows_b)  # [k, 3, N]
    inv = 1.0 / (cfg.d_thr * cfg.d_thr)

    def build(c):
        diff = len_a - testing.pairwise_lengths(c)
        return jnp.maximum(0.0, 1.0 - diff * diff * inv)

    build_j = jax.jit(jax.vmap(build))
    fns["build M (50 matrices)"] = (lambda: build_j(cb).block_until_ready(), k)
    mats = build_j(cb)
    chunk = testing.auto_chunk_size(k, n, n, cfg)
    ones = jnp.ones((n,), jnp.float32)

    def pi(m):
        def body(_, v):
            w = (m @ v[:, None])[:, 0] * ones
            return w / (testing.safe_norm(w) + testing.POWER_EPS)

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

    step = max(1, testing.kernel_sizes()[1] // (4 * n * n))

    def product(l):
        return (l.reshape(-1, l.shape[-1]) @ rhs.T).reshape(l.shape[0], n, n)

    def tournament_free_min(l):  # values only: the cheapest reduction over b
        s = product(l)
        while s.shape[1] > 1:
            s = jnp.minimum(lax.slice_in_dim(s, 0, None, 2, 1), lax.slice_in_dim(s, 1, None, 2, 1))
        return s[:, 0]

    prod_j = jax.jit(lambda l: testing.chunked(lambda x: jnp.sum(product(x), axis=(1, 2)), (l,), step))
    vmin_j = jax.jit(lambda l: testing.chunked(tournament_free_min, (l,), step))
    match_j = jax.jit(lambda l: testing.chunked(lambda x: testing.first_argmin_rows(product(x), axis=1), (l,), step))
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
            us = harness.timeit(fn, 2, 0.5) / pairs * 1e6
            rows[name] = min(rows.get(name, float("inf")), us)
    return rows


def floor(args):
    torch = _torch()
    lines = []
    for n in (int(s) for s in args.sizes.split(",")):
        for it in (int(s) for s in args.iters.split(",")):
            res = floor_steps(n, it, torch=torch, rounds=args.rounds)
            t_torch = res.get("torch baseline")
            lines.append(f"\n### N = {n}, {it} iterations\n")
            lines.append("| step (timed alone) | us / pair | pairs/s if it were all |")
            lines.append("|---|---:|---:|")
            for name, us in res.items():
                lines.append(f"| {name} | {us:.1f} | {1e6 / us:,.0f} |")
            floor_us = (res[f"power iteration ({it} products + normalise)"] + res["build M (50 matrices)"]
                        + res["matching product + min over b (no index)"])
            lines.append(f"| floor: power iteration + build M + product with min | {floor_us:.1f} | {1e6 / floor_us:,.0f} |")
            lines.append("| budget for 10,000 pairs/s | 100.0 | 10,000 |")
            if t_torch:
                lines.append(f"| budget for 30x torch | {t_torch / 30:.1f} | {30e6 / t_torch:,.0f} |")
            print("\n".join(lines[-(len(res) + 6):]), flush=True)
    if args.write:
        harness.write_table("gcc_floor", "floor", f"One query against 50 candidates, 16-d features; jax {jax.__version__} "
                            f"on {jax.devices()[0].platform}, {os.cpu_count()} cores; minimum over repeats.\n"
                            + "\n".join(lines), args.cmd)
    return lines


# ------------------------------------------------------------------------------------------ per query
def per_query_rates(rounds: int, n: int = 256, iters: int = 10) -> dict:
    """Pairs/s of one query against 50 candidates (`score_candidate_sets`), current settings and
    the previous ones (tournament argmin, 4 MiB matching steps), interleaved in this process, best
    of `rounds` (each round: 5 calls of each)."""
    ba, bb = make_query_inputs(50, n)
    query = {f: jnp.asarray(v[:1]) for f, v in ba.items()}
    cands = {f: jnp.asarray(v[None]) for f, v in bb.items()}
    cfg = gcc.GCCConfig(num_corr=n, num_iters=iters)
    params = gcc.init_gcc(jax.random.key(0), cfg)
    current = testing.kernel_sizes()
    fns, outs = {}, {}
    for name, (block, step) in {"current": current, "previous": (1, 4 << 20)}.items():
        with testing.kernel_settings(argmin_block=block, match_bytes=step):  # read when the call is traced
            fns[name] = jax.jit(lambda p, q, c: gcc.score_candidate_sets(p, q, c, cfg))
            outs[name] = np.asarray(fns[name](params, query, cands))

    def five(f):
        return min(harness.best_of({"": lambda: f(params, query, cands).block_until_ready()}, 5, warm=False).values())

    best = harness.best_of(fns, rounds, timer=five, warm=False)
    return {"n": n, "iters": iters, **{f"{m}_pairs_per_s": 50 / t for m, t in best.items()},
            "max_beta_diff": float(np.abs(outs["current"] - outs["previous"]).max())}


def per_query_text(pq: dict) -> str:
    return (f"Per-query GCC call, N = {pq['n']}, {pq['iters']} iterations, one query against 50 candidates, "
            f"interleaved: current {pq['current_pairs_per_s']:,.0f} pairs/s, previous settings "
            f"{pq['previous_pairs_per_s']:,.0f} pairs/s "
            f"({pq['current_pairs_per_s'] / pq['previous_pairs_per_s']:.2f}x), max beta difference "
            f"{pq['max_beta_diff']:.1e}.")


def per_query(args):
    pq = harness.isolated(per_query_rates, rounds=args.rounds, n=args.points, iters=args.iters)
    text = per_query_text(pq)
    print(text)
    if args.write:
        harness.write_table("gcc_throughput", "per_query", text, args.cmd)
    return pq


# ------------------------------------------------------------------------------------------ candidate sets
def candidate_sets(args):
    from geoadapt_jax.gcc import classifier

    a_n, k, n = args.anchors, args.k, args.points
    qs = [make_query_inputs(k, n, seed=s) for s in range(a_n)]
    anchors = {f: jnp.asarray(np.stack([q[0][f][0] for q in qs])) for f in ("xyz", "feat", "mask")}
    cands = {f: jnp.asarray(np.stack([q[1][f] for q in qs])) for f in ("xyz", "feat", "mask")}
    cfg = gcc.GCCConfig(num_corr=args.num_corr, context="anchor")
    params = gcc.init_gcc(jax.random.key(0), cfg)

    def repeated(p, an, cs):  # the route before: every pair on its own
        rep = {f: jnp.repeat(an[f], k, axis=0) for f in an}
        flat = {f: cs[f].reshape((a_n * k,) + cs[f].shape[2:]) for f in cs}
        prof, _, score = batched.pair_profiles_and_scores(rep, flat, cfg)
        logits = classifier.candidate_logits(p, prof.reshape(a_n, k, -1), score.reshape(a_n, k), cfg)
        return jax.nn.sigmoid(logits)

    fns = {"shared anchor": jax.jit(lambda p, an, cs: gcc.score_candidate_sets(p, an, cs, cfg)),
           "repeated anchor": jax.jit(repeated)}
    outs = {name: np.asarray(f(params, anchors, cands)) for name, f in fns.items()}
    best = harness.best_of({name: functools.partial(lambda f: f(params, anchors, cands).block_until_ready(), f)
                            for name, f in fns.items()}, args.repeats, warm=False)
    pairs = a_n * k
    lines = [f"{a_n} anchors x {k} candidates, {n} points, num_corr {args.num_corr}, context=anchor, "
             f"matching step {testing.kernel_sizes()[1] >> 20} MiB", "| route | s per call | pairs/s |", "|---|---|---|"]
    for name in fns:
        lines.append(f"| {name} | {best[name]:.3f} | {pairs / best[name]:.0f} |")
    lines.append(f"shared / repeated: {best['repeated anchor'] / best['shared anchor']:.2f}x; "
                 f"max abs beta difference {np.abs(outs['shared anchor'] - outs['repeated anchor']).max():.1e}")
    harness.emit(args, "pseudo_labels", "candidate_sets", lines)
    return best


# ------------------------------------------------------------------------------------------ host devices
def host_devices_worker(devices: int, n: int, pairs: int, iters: int) -> dict:
    """One (D, N) setting in this process, started with D host devices (XLA_FLAGS)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    cfg = gcc.GCCConfig(num_corr=n, num_iters=iters)
    params = gcc.init_gcc(jax.random.key(0), cfg)
    a, b = make_inputs(pairs, n)
    if devices > 1:
        shard = NamedSharding(Mesh(np.array(jax.devices()[:devices]), ("pairs",)), PartitionSpec("pairs"))
        a, b = jax.device_put(a, shard), jax.device_put(b, shard)
        f = jax.jit(gcc.score_pairs, static_argnames="config", out_shardings=shard)
    else:
        f = jax.jit(gcc.score_pairs, static_argnames="config")
    beta = np.asarray(f(params, a, b, config=cfg))
    dt = harness.timeit(lambda: f(params, a, b, config=cfg).block_until_ready())
    return {"devices": devices, "N": n, "pairs_s": pairs / dt, "beta_sum": float(beta.sum())}


def host_devices(args):
    import time

    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        base = None
        for d in (int(s) for s in args.devices.split(",")):
            if args.pairs % d:
                print(f"skip D={d}: {args.pairs} pairs do not split evenly", file=sys.stderr)
                continue
            t0 = time.perf_counter()
            r = harness.isolated(host_devices_worker, env={"XLA_FLAGS": f"--xla_force_host_platform_device_count={d}"},
                                 devices=d, n=n, pairs=args.pairs, iters=args.iters)
            base = r if base is None else base
            same = abs(r["beta_sum"] - base["beta_sum"]) <= 1e-4 * max(1.0, abs(base["beta_sum"]))
            rows.append((n, d, r["pairs_s"], r["pairs_s"] / base["pairs_s"], same))
            print(f"N={n:5d} D={d}: {r['pairs_s']:8.0f} pairs/s  {r['pairs_s'] / base['pairs_s']:4.2f}x one device  "
                  f"same betas: {same}  ({time.perf_counter() - t0:.0f} s)", flush=True)
    lines = ["| N | host devices | pairs/s | vs 1 device | same betas |", "|---|---|---|---|---|"]
    lines += [f"| {n} | {d} | {p:.0f} | {x:.2f}x | {'yes' if s else 'no'} |" for n, d, p, x, s in rows]
    text = "\n".join(lines)
    print("\n" + text)
    if args.write:
        harness.write_table("gcc_throughput", "host_devices", text, args.cmd)
    return rows


# ------------------------------------------------------------------------------------------ command line
def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.gcc", description=__doc__.splitlines()[0])
    sub = harness.measurements(ap)
    p = sub.add_parser("throughput", help="score_pairs and the per-query call against baselines")
    p.add_argument("--sizes", default="128,256,512,1024,4096")
    p.add_argument("--iters", default="5,10")
    p.add_argument("--pairs", type=int, default=50)
    p.add_argument("--torch-max-n", type=int, default=1024, help="skip the (slow) torch baseline above this N")
    p.add_argument("--tables", default="main,reuse", help="main (all methods), reuse (docs' reuse example)")
    p.set_defaults(run=throughput)
    p = sub.add_parser("floor", help="time per step of one query's call")
    p.add_argument("--sizes", default="256")
    p.add_argument("--iters", default="5,10")
    p.add_argument("--rounds", type=int, default=4)
    p.set_defaults(run=floor)
    p = sub.add_parser("per-query", help="the per-query call, current matching settings against the previous")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--points", type=int, default=256)
    p.add_argument("--iters", type=int, default=10)
    p.set_defaults(run=per_query)
    p = sub.add_parser("candidate-sets", help="pseudo-labelling's call: shared against repeated anchors")
    p.add_argument("--anchors", type=int, default=5)
    p.add_argument("--k", type=int, default=50)
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--num-corr", type=int, default=256)
    p.add_argument("--repeats", type=int, default=10)
    p.set_defaults(run=candidate_sets)
    p = sub.add_parser("host-devices", help="score_pairs split over host devices against one device")
    p.add_argument("--sizes", default="128,256,512,1024")
    p.add_argument("--devices", default="1,2")
    p.add_argument("--pairs", type=int, default=50)
    p.add_argument("--iters", type=int, default=10)
    p.set_defaults(run=host_devices)
    return ap


# The smallest sizes of each measurement (--smoke: checks that it runs, measures nothing).
SMOKE = {
    "throughput": dict(sizes="64", iters="3", pairs=8, torch_max_n=0),
    "floor": dict(sizes="64", iters="3", rounds=1),
    "per-query": dict(rounds=1, points=64, iters=3),
    "candidate-sets": dict(anchors=2, k=4, points=128, num_corr=32, repeats=1),
    "host-devices": dict(sizes="64", devices="1,2", pairs=4, iters=3),
}


def main(argv=None):
    return harness.run_measurement(parser(), MODULE, SMOKE, argv)


if __name__ == "__main__":
    main()
