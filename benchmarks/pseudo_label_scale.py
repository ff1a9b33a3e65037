"""Pseudo-labelling at dataset scale: wall time per part, pairs/s, peak RSS and growth with S.

For S target clouds with K candidates each (default S = 5,000 .. 40,000, K = 50: Wild-Places
Karawatha has 39,847 database clouds, about 2M GCC pairs) this runs
`pseudo_labels.generate_pseudo_labels` as the pipeline's pseudo_label stage does, on simulated
descriptors and local features, and reports per size the wall time of its four parts
(retrieval, gathering each call's clouds on the host, the GCC, thresholding into labels),
pairs/s end to end, the process's peak resident memory and, over the sizes, the fitted growth
exponent z of wall ~ S^z.

Models (`--models`; sizes, GCC and K from the experiment configs):
  * demo: `experiments/synthetic_urban_to_forest.py` (1,024 points, 16-d local features,
    256-d descriptors; GCC with 256 correspondences, 10 iterations, anchor context). Every
    anchor of every size is scored.
  * real: `experiments/mulran_to_wild.py:karawatha` (4,096 points, its GCC). Holding its
    features takes 330 KB a cloud (13 GB at 40k), so only `--real-anchors` anchors, spread
    evenly over the S clouds, are scored, with the features of just the clouds they touch
    (as `pseudo_labels.pseudo_label_shard` gathers a compact set); retrieval runs over all S,
    and the gathering and GCC times are scaled by S / anchors (the per-anchor work does not
    depend on S). Its rows say so.

Each (model, S) runs in its own process, so its peak RSS (ru_maxrss: everything the process held,
data included) is its own; compilation is done before the timed run. Each row also gives the
CPU seconds the timed part used (all threads) and the load average while it ran: on a machine
shared with other jobs the wall time depends on their load, the CPU seconds much less, so
pairs per CPU second is the rate an otherwise idle core would give. Simulated data:
descriptors of places along 4 traversals of one route (each cloud's nearest descriptors are the
same stretch of the route in every traversal, as in real revisits), features N(0, 1), points
uniform in a 80 m box, 80-100% of each cloud's rows valid. The GCC parameters are random
(`init_gcc`): the labels are meaningless, the work is the pipeline's.

`--baseline S` also runs the demo model at S with the settings before this benchmark was written
(tournament argmin, 4 MiB matching steps, the context median by a full sort, one call at a
time), right after the current settings at that size, as a same-run reference. `--per-query R` times the bare per-query GCC call
(one query against 50 candidates at N = 256 points, num_corr 256, 10 iterations,
`gcc_throughput.make_query_inputs`), current settings against the previous ones, interleaved,
best of R rounds.

    .venv/bin/python benchmarks/pseudo_label_scale.py --clouds 5000,10000,20000,40000 --k 50 \
        [--models demo,real] [--real-anchors 200] [--baseline 5000] [--per-query 8] [--out FILE]

The last line printed is `pairs_per_s=<x> peak_rss_mib=<y> exponent=<z>` for the largest size
of the first model (the demo model by default).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
MODELS = {"demo": ("synthetic_urban_to_forest", None), "real": ("mulran_to_wild", "karawatha")}
RUNS = 4  # traversals of the simulated route


def _experiment(model: str):
    """(points, local_dim, global_dim, GCCConfig, pseudo section) of a model's experiment config."""
    import importlib

    sys.path.insert(0, ROOT)
    from geoadapt_jax.train.config import resolve
    from geoadapt_jax.train.gcc_stage import gcc_config_of

    name, arg = MODELS[model]
    cfg = importlib.import_module(f"experiments.{name}").get_config(arg)
    return (int(cfg.model.num_points), int(cfg.model.local_dim), int(cfg.model.global_dim), gcc_config_of(cfg)[0],
            resolve(cfg, "pseudo"))


def simulated_descriptors(s: int, d: int, seed: int = 0) -> np.ndarray:
    """[S, D] float32 unit descriptors of S clouds: RUNS traversals of one route of S / RUNS places.

    The route is a random walk in descriptor space; cloud i sits at place i // RUNS (traversal
    i % RUNS) with its own noise, so its nearest descriptors are nearby places of every traversal.
    """
    rng = np.random.default_rng(seed)
    places = -(-s // RUNS)
    route = np.cumsum(rng.normal(size=(places, d)).astype(np.float32) * 0.05, axis=0)
    desc = route[np.arange(s) // RUNS] + rng.normal(size=(s, d)).astype(np.float32) * 0.02
    return (desc / np.linalg.norm(desc, axis=1, keepdims=True)).astype(np.float32)


def simulated_clouds(ids, n: int, c: int, seed: int = 0):
    """Points, local features and masks of the clouds `ids` (deterministic per cloud id).

    Returns xyz [len(ids), n, 3] float32 (metres, uniform in a 80 m box), feat [len(ids), n, c]
    float32 (N(0, 1)) and mask [len(ids), n] bool (the first 80-100% of the rows valid).
    """
    ids = np.asarray(ids, np.int64)
    xyz = np.empty((ids.size, n, 3), np.float32)
    feat = np.empty((ids.size, n, c), np.float32)
    count = np.empty(ids.size, np.int64)
    for row, i in enumerate(ids):
        rng = np.random.default_rng((seed, int(i)))
        xyz[row] = rng.uniform(-40.0, 40.0, size=(n, 3)).astype(np.float32)
        feat[row] = rng.standard_normal(size=(n, c), dtype=np.float32)
        count[row] = rng.integers(int(0.8 * n), n + 1)
    return xyz, feat, np.arange(n)[None, :] < count[:, None]


def _cpu_s() -> float:
    """CPU seconds (user + system) this process has used, all its threads together."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _sorted_median(x, valid):
    """The anchor context's masked median as it was computed before: a full sort of the K values."""
    import jax.numpy as jnp

    big = jnp.finfo(x.dtype).max
    srt = jnp.sort(jnp.where(valid, x, big), axis=-1)
    n = jnp.sum(valid, axis=-1)
    take = lambda i: jnp.take_along_axis(srt, i[..., None], axis=-1)[..., 0]  # noqa: E731
    return jnp.where(n > 0, 0.5 * (take(jnp.maximum((n - 1) // 2, 0)) + take(jnp.maximum(n // 2, 0))), 0.0)


def _use_previous_settings():
    """The GCC as it ran before this benchmark: the matching's tournament over all rows in 4 MiB
    steps and the context's median by a full sort (the same numbers, computed the old way)."""
    from geoadapt_jax.gcc import batched, classifier

    batched._ARGMIN_BLOCK = 1
    batched._MATCH_BYTES = 4 << 20
    classifier._masked_median = _sorted_median


def run_size(model: str, s: int, k: int, real_anchors: int, previous: bool = False) -> dict:
    """One (model, S) measurement in this process -> dict of seconds, pairs/s and peak RSS."""
    import resource

    import jax

    from geoadapt_jax import gcc
    from geoadapt_jax import pseudo_labels as pl

    if previous:
        _use_previous_settings()
    n, c, d, gcc_cfg, pseudo = _experiment(model)
    params = gcc.init_gcc(jax.random.key(0), gcc_cfg)
    t0 = time.perf_counter()
    desc = simulated_descriptors(s, d)
    gen = time.perf_counter() - t0
    workers = 1 if previous else None
    chunk = int(pseudo["pair_chunk"])
    # Compile the retrieval block and the GCC call before timing (a few anchors).
    pl.retrieve_topk(desc[: min(s, 2048)], k=k, chunk=1024)
    warm = simulated_clouds(np.arange(min(s, k + 8)), n, c)
    w_idx, _ = pl.retrieve_topk(desc[: warm[0].shape[0]], k=k)
    pl.score_candidates(params, gcc_cfg, *warm, w_idx[:8], chunk=chunk, progress=False, workers=workers,
                        anchors=np.arange(8))
    del warm
    if model == "demo":
        tg = time.perf_counter()
        xyz, feat, mask = simulated_clouds(np.arange(s), n, c)
        gen += time.perf_counter() - tg
        times: dict = {}
        c1, load1 = _cpu_s(), os.getloadavg()[0]
        t1 = time.perf_counter()
        labels = pl.generate_pseudo_labels(desc, xyz, feat, mask, params, gcc_cfg, k=k, pair_chunk=chunk,
                                           progress=False, timings=times, workers=workers)
        wall = time.perf_counter() - t1
        cpu = _cpu_s() - c1
        scored = s
        assert labels.betas.shape == (s, k)
    else:
        times = {}
        c1, load1 = _cpu_s(), os.getloadavg()[0]
        t1 = time.perf_counter()
        idx, _ = pl.retrieve_topk(desc, k=k, chunk=1024)
        times["retrieval"] = time.perf_counter() - t1
        c_ret = _cpu_s() - c1
        scored = min(s, int(real_anchors))
        rows = np.unique(np.linspace(0, s - 1, scored).astype(np.int64))
        scored = rows.size
        needed = np.unique(np.concatenate([rows, idx[rows].reshape(-1)]))
        pos = np.searchsorted(needed, np.arange(s))
        tg = time.perf_counter()
        xyz, feat, mask = simulated_clouds(needed, n, c)
        gen += time.perf_counter() - tg
        part: dict = {}
        c2 = _cpu_s()
        beta = pl.score_candidates(params, gcc_cfg, xyz, feat, mask, pos[idx[rows]], chunk=chunk, progress=False,
                                   anchors=pos[rows], timings=part, workers=workers)
        scale = s / scored
        cpu = c_ret + (_cpu_s() - c2) * scale
        times["gather"] = part["gather"] * scale
        times["gcc"] = part["gcc"] * scale
        t2 = time.perf_counter()
        pl.label_pairs(idx, np.resize(beta, idx.shape))
        times["labelling"] = time.perf_counter() - t2
        wall = sum(times.values())
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"model": model, "clouds": s, "k": k, "points": n, "scored_anchors": scored, "previous": previous,
            "generate_s": gen, **{p: float(times.get(p, 0.0)) for p in ("retrieval", "gather", "gcc", "labelling")},
            "wall_s": wall, "pairs_per_s": s * k / wall, "peak_rss_mib": peak, "cpu_s": cpu,
            "load": (load1 + os.getloadavg()[0]) / 2,
            "platform": jax.devices()[0].platform, "workers": workers or pl.default_workers(None)}


def per_query_rates(rounds: int, n: int = 256, iters: int = 10) -> dict:
    """Pairs/s of one query against 50 candidates (`score_candidate_sets`), current settings and
    the previous ones, interleaved in this process, best of `rounds`."""
    import jax
    import jax.numpy as jnp

    from geoadapt_jax import gcc
    from geoadapt_jax.gcc import batched

    sys.path.insert(0, HERE)
    from gcc_throughput import make_query_inputs

    ba, bb = make_query_inputs(50, n)
    query = {f: jnp.asarray(v[:1]) for f, v in ba.items()}
    cands = {f: jnp.asarray(v[None]) for f, v in bb.items()}
    cfg = gcc.GCCConfig(num_corr=n, num_iters=iters)
    params = gcc.init_gcc(jax.random.key(0), cfg)
    saved = batched._ARGMIN_BLOCK, batched._MATCH_BYTES
    fns, outs = {}, {}
    for name, (block, step) in {"current": saved, "previous": (1, 4 << 20)}.items():
        batched._ARGMIN_BLOCK, batched._MATCH_BYTES = block, step  # read when the call is traced
        fns[name] = jax.jit(lambda p, q, c: gcc.score_candidate_sets(p, q, c, cfg))
        outs[name] = np.asarray(fns[name](params, query, cands))
    batched._ARGMIN_BLOCK, batched._MATCH_BYTES = saved
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for name, f in fns.items():
            for _ in range(5):
                t = time.perf_counter()
                f(params, query, cands).block_until_ready()
                best[name] = min(best[name], time.perf_counter() - t)
    return {"n": n, "iters": iters, **{f"{m}_pairs_per_s": 50 / t for m, t in best.items()},
            "max_beta_diff": float(np.abs(outs["current"] - outs["previous"]).max())}


def _child(args) -> dict:
    """Runs one measurement in a fresh process and returns its JSON result."""
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(args)]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:
        raise RuntimeError(f"pseudo_label_scale: measurement {args} failed (exit {out.returncode}):\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def growth_exponent(sizes, walls) -> float:
    """z of wall ~ S^z, least squares in log-log (nan for fewer than two sizes)."""
    if len(sizes) < 2:
        return float("nan")
    return float(np.polyfit(np.log(np.asarray(sizes, float)), np.log(np.asarray(walls, float)), 1)[0])


def summary_line(row, exponent) -> str:
    """The benchmark's last line for one result row and the fitted exponent."""
    return f"pairs_per_s={row['pairs_per_s']:.0f} peak_rss_mib={row['peak_rss_mib']:.0f} exponent={exponent:.3f}"


def table(rows) -> str:
    head = ("| model | points | S clouds | pairs | anchors scored | settings | retrieval s | gathering s | GCC s | "
            "labelling s | wall s | pairs/s | peak RSS MiB | CPU s | pairs per CPU s | load |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        note = "all" if r["scored_anchors"] == r["clouds"] else f"{r['scored_anchors']:,} (scaled)"
        lines.append(f"| {r['model']} | {r['points']:,} | {r['clouds']:,} | {r['clouds'] * r['k']:,} | {note} | "
                     f"{'previous' if r['previous'] else 'current'} | {r['retrieval']:.1f} | {r['gather']:.1f} | "
                     f"{r['gcc']:.1f} | {r['labelling']:.2f} | {r['wall_s']:.1f} | {r['pairs_per_s']:,.0f} | "
                     f"{r['peak_rss_mib']:,.0f} | {r['cpu_s']:.0f} | {r['clouds'] * r['k'] / r['cpu_s']:,.0f} | "
                     f"{r['load']:.1f} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clouds", default="5000,10000,20000,40000", help="comma-separated S")
    ap.add_argument("--k", type=int, default=50)
    ap.add_argument("--models", default="demo,real", help="comma-separated, of: " + ",".join(MODELS))
    ap.add_argument("--real-anchors", type=int, default=200, help="anchors scored per size for the real model")
    ap.add_argument("--baseline", type=int, default=0, help="also run the demo model at this S with the previous settings")
    ap.add_argument("--per-query", type=int, default=0, help="rounds of the per-query GCC comparison (0: skip)")
    ap.add_argument("--out", default=None, help="write the tables as Markdown here")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        spec = json.loads(args.child)
        res = per_query_rates(spec["rounds"]) if spec.get("per_query") else run_size(**spec)
        print(json.dumps(res))
        return res
    sizes = [int(x) for x in args.clouds.split(",") if x]
    models = [m for m in args.models.split(",") if m]
    for m in models:
        if m not in MODELS:
            raise SystemExit(f"pseudo_label_scale: unknown model {m!r}; expected some of {sorted(MODELS)}")
    rows, exps = [], {}
    for m in models:
        for s in sizes:
            r = _child({"model": m, "s": s, "k": args.k, "real_anchors": args.real_anchors})
            rows.append(r)
            print(table([r]).splitlines()[-1], flush=True)
            if m == "demo" and s == args.baseline:
                b = _child({"model": m, "s": s, "k": args.k, "real_anchors": args.real_anchors, "previous": True})
                rows.append(b)
                print(table([b]).splitlines()[-1], flush=True)
        cur = [r for r in rows if r["model"] == m and not r["previous"]]
        exps[m] = growth_exponent([r["clouds"] for r in cur], [r["wall_s"] for r in cur])
    pq = _child({"per_query": True, "rounds": args.per_query}) if args.per_query else None
    body = [table(rows), ""]
    body.append("Growth exponent z of wall ~ S^z (least squares over the sizes): "
                + ", ".join(f"{m} {z:.3f}" for m, z in exps.items()) + ".")
    if pq:
        body.append("")
        body.append(f"Per-query GCC call, N = {pq['n']}, {pq['iters']} iterations, one query against 50 candidates, "
                    f"interleaved: current {pq['current_pairs_per_s']:,.0f} pairs/s, previous settings "
                    f"{pq['previous_pairs_per_s']:,.0f} pairs/s "
                    f"({pq['current_pairs_per_s'] / pq['previous_pairs_per_s']:.2f}x), max beta difference "
                    f"{pq['max_beta_diff']:.1e}.")
    text = "\n".join(body)
    print(text)
    if args.out:
        from geoadapt_jax import atomic

        cmd = " ".join([".venv/bin/python benchmarks/pseudo_label_scale.py", *(argv if argv is not None else sys.argv[1:])])
        atomic.write_text(args.out, f"Command:\n\n    {cmd}\n\nplatform {rows[0]['platform']}, {os.cpu_count()} cores, "
                                    f"{rows[0]['workers']} worker(s)\n\n{text}\n")
    last = [r for r in rows if r["model"] == models[0] and not r["previous"]][-1]
    print(summary_line(last, exps[models[0]]))
    return rows


if __name__ == "__main__":
    main()
