"""Pseudo-labelling benchmarks: dataset scale, the speed options on a demo workdir, retrieval and
GCC throughput against naive baselines, and one device against two simulated devices.

    .venv/bin/python -m benchmarks.pseudo_labels scale --clouds 5000,10000,20000,40000 --k 50 \
        [--models demo,real] [--real-anchors 200] [--baseline 5000] [--per-query 8] [--write]
    .venv/bin/python -m benchmarks.pseudo_labels options --workdir workdir/demo \
        [--options match512,match256,iters5] [--time-anchors 100] [--repeats 3] [--write]
    .venv/bin/python -m benchmarks.pseudo_labels throughput [--quick] [--points 1024] [--write]
    .venv/bin/python -m benchmarks.pseudo_labels distributed [--clouds 96] [--points 512] [--write]
    ... --smoke                                   # the smallest sizes (options: still needs a workdir)

scale: for S target clouds with K candidates each (default S = 5,000 .. 40,000, K = 50:
Wild-Places Karawatha has 39,847 database clouds, about 2M GCC pairs) this runs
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
    (as `distributed.pseudo_label_shard` gathers a compact set); retrieval runs over all S,
    and the gathering and GCC times are scaled by S / anchors (the per-anchor work does not
    depend on S). Its rows say so.
  Each (model, S) runs in its own process, so its peak RSS (ru_maxrss: everything the process
  held, data included) is its own; compilation is done before the timed run. Each row also gives
  the CPU seconds the timed part used (all threads) and the load average while it ran: on a
  machine shared with other jobs the wall time depends on their load, the CPU seconds much less,
  so pairs per CPU second is the rate an otherwise idle core would give. Simulated data:
  descriptors of places along 4 traversals of one route (each cloud's nearest descriptors are the
  same stretch of the route in every traversal, as in real revisits), features N(0, 1), points
  uniform in a 80 m box, 80-100% of each cloud's rows valid. The GCC parameters are random
  (`init_gcc`): the labels are meaningless, the work is the pipeline's.
  `--baseline S` also runs the demo model at S with the settings before this benchmark was
  written (tournament argmin, 4 MiB matching steps, the context median by a full sort, one call
  at a time), right after the current settings at that size, as a same-run reference.
  `--per-query R` adds `benchmarks.gcc per-query` (one query against 50 candidates at N = 256
  points, num_corr 256, 10 iterations), current settings against the previous ones, best of R.
  The last line printed is `pairs_per_s=<x> peak_rss_mib=<y> exponent=<z>` for the largest size
  of the first model (the demo model by default).

options: what each pseudo-labelling speed option does to the demo's labels, and what it saves.
Reads a finished demo workdir (`make demo`: `workdir/demo`; only read, never written): the
pre-trained encoder and the GCC of its params/, and its pseudo_labels.npz. Embeds the target's
unlabelled clouds as the pseudo_label stage does (same preprocessing seed), checks that the
default route reproduces the workdir's labels, then labels them again with each option and
reports, against the workdir's labels and the target ground truth (read only here, as the
report does): the anchors kept, positives and negatives, how many of the workdir's positive and
negative pairs each keeps, positive precision within 3 m, negative precision beyond 20 m, and the
GCC scoring time of each option against the default, interleaved in this one process (best of
`--repeats` on a sample of `--time-anchors` anchors). Options (`pseudo_labels.score_candidates`
arguments or GCCConfig fields): match_points M (each anchor's rows matched against only the first
M of a candidate's points); num_iters I (I power-iteration steps instead of the GCC's 10). Also
prints the share of candidate pairs whose reverse pair is a candidate too (what scoring each
unordered pair once could save at most).

throughput: retrieval (``pseudo_labels.retrieve_topk``: jitted, chunked, memory O(chunk x S))
against an unchunked numpy baseline (full [S, S] float32 distance matrix + full argsort), for S
target clouds with 256-d descriptors and K = 50; how both grow with S. GCC scoring:
``pseudo_labels.score_candidates`` as the experiments call it (256 pairs per call, the GCC of
experiments/common.py) on its default route (whole anchors per ``gcc.score_candidate_sets``
call, each anchor's share done once) against the same pairs scored as independent pairs
(``gcc.score_pairs`` passed as ``score_fn``) and one by one with a jitted ``gcc.pair_likelihood``
(timed on 100 pairs, scaled to S x K); the cost per cloud does not depend on S (K pairs per
cloud), so it is measured at S = 8 and 16 (best of 5) and the end-to-end rate at larger S
combines it with the retrieval. Every measurement runs in its own process so its peak RSS (minus
the RSS just before the timed call) is its own.

distributed: pseudo-labelling (retrieval + GCC scoring, K = 50) on 1 device against 2 simulated
CPU devices. Both settings label the same S random target clouds (same seed) with the same GCC,
each in its own process (the number of simulated devices is fixed when JAX starts). "1 device"
is the plain single-device path (``mesh=None``); "2 devices" is
``generate_pseudo_labels(..., mesh=make_mesh())`` with every chunk of pairs split over both.
Each process runs the whole labelling twice and times the second run (the first compiles); peak
RSS is sampled during the timed run. Both return their betas, so the benchmark checks that both
settings give the same labels. Simulated devices share this machine's cores: the ratio shows the
overhead (or not) of the sharded code path, not a real speed-up.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import pathlib
import time

import numpy as np

from benchmarks import harness

MODULE = "benchmarks.pseudo_labels"
MODELS = {"demo": ("synthetic_urban_to_forest", None), "real": ("mulran_to_wild", "karawatha")}
RUNS = 4  # traversals of the simulated route


# ------------------------------------------------------------------------------------------ scale
def _experiment(model: str):
    """(points, local_dim, global_dim, GCCConfig, pseudo section) of a model's experiment config."""
    import importlib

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


@contextlib.contextmanager
def _previous_settings():
    """The GCC as it ran before this benchmark: the matching's tournament over all rows in 4 MiB
    steps and the context's median by a full sort (the same numbers, computed the old way)."""
    from geoadapt_jax import testing

    with testing.kernel_settings(argmin_block=1, match_bytes=4 << 20), testing.context_median(testing.sorted_median):
        yield


def run_size(model: str, s: int, k: int, real_anchors: int, previous: bool = False) -> dict:
    """One (model, S) measurement in this process -> dict of seconds, pairs/s and peak RSS."""
    with _previous_settings() if previous else contextlib.nullcontext():
        return _measure_size(model, s, k, real_anchors, previous)


def _measure_size(model: str, s: int, k: int, real_anchors: int, previous: bool) -> dict:
    import jax

    from geoadapt_jax import gcc
    from geoadapt_jax import pseudo_labels as pl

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
        c1, load1 = harness.cpu_seconds(), os.getloadavg()[0]
        t1 = time.perf_counter()
        labels = pl.generate_pseudo_labels(desc, xyz, feat, mask, params, gcc_cfg, k=k, pair_chunk=chunk,
                                           progress=False, timings=times, workers=workers)
        wall = time.perf_counter() - t1
        cpu = harness.cpu_seconds() - c1
        scored = s
        assert labels.betas.shape == (s, k)
    else:
        times = {}
        c1, load1 = harness.cpu_seconds(), os.getloadavg()[0]
        t1 = time.perf_counter()
        idx, _ = pl.retrieve_topk(desc, k=k, chunk=1024)
        times["retrieval"] = time.perf_counter() - t1
        c_ret = harness.cpu_seconds() - c1
        scored = min(s, int(real_anchors))
        rows = np.unique(np.linspace(0, s - 1, scored).astype(np.int64))
        scored = rows.size
        needed = np.unique(np.concatenate([rows, idx[rows].reshape(-1)]))
        pos = np.searchsorted(needed, np.arange(s))
        tg = time.perf_counter()
        xyz, feat, mask = simulated_clouds(needed, n, c)
        gen += time.perf_counter() - tg
        part: dict = {}
        c2 = harness.cpu_seconds()
        beta = pl.score_candidates(params, gcc_cfg, xyz, feat, mask, pos[idx[rows]], chunk=chunk, progress=False,
                                   anchors=pos[rows], timings=part, workers=workers)
        scale = s / scored
        cpu = c_ret + (harness.cpu_seconds() - c2) * scale
        times["gather"] = part["gather"] * scale
        times["gcc"] = part["gcc"] * scale
        t2 = time.perf_counter()
        pl.label_pairs(idx, np.resize(beta, idx.shape))
        times["labelling"] = time.perf_counter() - t2
        wall = sum(times.values())
    peak = harness.maxrss_mib()
    return {"model": model, "clouds": s, "k": k, "points": n, "scored_anchors": scored, "previous": previous,
            "generate_s": gen, **{p: float(times.get(p, 0.0)) for p in ("retrieval", "gather", "gcc", "labelling")},
            "wall_s": wall, "pairs_per_s": s * k / wall, "peak_rss_mib": peak, "cpu_s": cpu,
            "load": (load1 + os.getloadavg()[0]) / 2,
            "platform": jax.devices()[0].platform, "workers": workers or pl.default_workers(None)}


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



def scale(args):
    sizes = [int(x) for x in args.clouds.split(",") if x]
    models = [m for m in args.models.split(",") if m]
    for m in models:
        if m not in MODELS:
            raise SystemExit(f"pseudo_labels scale: unknown model {m!r}; expected some of {sorted(MODELS)}")
    rows, exps = [], {}
    for m in models:
        for s in sizes:
            r = harness.isolated(run_size, model=m, s=s, k=args.k, real_anchors=args.real_anchors)
            rows.append(r)
            print(table([r]).splitlines()[-1], flush=True)
            if m == "demo" and s == args.baseline:
                b = harness.isolated(run_size, model=m, s=s, k=args.k, real_anchors=args.real_anchors, previous=True)
                rows.append(b)
                print(table([b]).splitlines()[-1], flush=True)
        cur = [r for r in rows if r["model"] == m and not r["previous"]]
        exps[m] = growth_exponent([r["clouds"] for r in cur], [r["wall_s"] for r in cur])
    body = [table(rows), ""]
    body.append("Growth exponent z of wall ~ S^z (least squares over the sizes): "
                + ", ".join(f"{m} {z:.3f}" for m, z in exps.items()) + ".")
    if args.per_query:  # `benchmarks.gcc per-query`, in its own process like every row
        from benchmarks import gcc as gcc_bench

        pq = harness.isolated(gcc_bench.per_query_rates, rounds=args.per_query)
        body.append("")
        body.append(gcc_bench.per_query_text(pq))
    text = "\n".join(body)
    print(text)
    if args.write:
        harness.write_table("pseudo_label_scale", "scale", f"platform {rows[0]['platform']}, {os.cpu_count()} cores, "
                            f"{rows[0]['workers']} worker(s)\n\n{text}", args.cmd)
    last = [r for r in rows if r["model"] == models[0] and not r["previous"]][-1]
    print(summary_line(last, exps[models[0]]))
    return rows


# ------------------------------------------------------------------------------------------ options
OPTIONS = {"default": {}, "match512": {"match_points": 512}, "match256": {"match_points": 256},
           "iters5": {"num_iters": 5}, "iters7": {"num_iters": 7}}


def _load(workdir: pathlib.Path):
    """(config, target train subset, model params, model cfg, GCC params, GCC cfg, preprocess cfg)."""
    import json

    import ml_collections

    from geoadapt_jax import data, pipeline
    from geoadapt_jax import workdir as workdir_lib

    config = ml_collections.ConfigDict(json.loads((workdir / "config.json").read_text()))
    model_cfg, pre, gcc_cfg = pipeline.model_configs(config)
    # Read the simulated target where the demo generated it; never regenerate it from here.
    sec = config.target
    root = sec.root if sec.get("generate") is None else os.path.join(sec.root, f"{sec.generate.world}_{sec.generate.sensor}")
    target = data.loader(sec.kind)(root, **dict(sec.get("args") or {})).subset("train")
    model = workdir_lib.stage_params(workdir, "pretrain")
    gparams = workdir_lib.stage_params(workdir, "gcc")
    return config, target, model, model_cfg, gparams, gcc_cfg, pre["target"]


def _label(emb, gparams, gcc_cfg, k, p, option, anchors=None):
    from geoadapt_jax import pseudo_labels as pl

    kw = dict(OPTIONS[option])
    cfg = dataclasses.replace(gcc_cfg, num_iters=kw.pop("num_iters")) if "num_iters" in kw else gcc_cfg
    idx, _ = pl.retrieve_topk(emb["global"], k=k)
    rows = np.arange(idx.shape[0]) if anchors is None else anchors
    t0 = time.perf_counter()
    beta = pl.score_candidates(gparams, cfg, emb["xyz"], emb["local"], emb["mask"], idx[rows], chunk=int(p["pair_chunk"]),
                               progress=False, anchors=rows, **kw)
    dt = time.perf_counter() - t0
    return pl.label_pairs(idx[rows], beta, float(p["alpha_pos"]), float(p["alpha_neg"]), ids=np.arange(idx.shape[0])), dt


def _pairs(labels, which):
    m = getattr(labels, which) & ~labels.excluded[:, None]
    r, c = np.nonzero(m)
    return set(zip(labels.anchors[r].tolist(), labels.candidates[r, c].tolist()))



def options(args):
    from geoadapt_jax import pseudo_labels as pl
    from geoadapt_jax.embedding import embed_clouds
    from geoadapt_jax.train.config import resolve

    workdir = pathlib.Path(args.workdir)
    config, target, model, model_cfg, gparams, gcc_cfg, pre = _load(workdir)
    p = resolve(config, "pseudo")
    k = int(p["k"])
    view = target.without_poses()
    emb = embed_clouds(model, model_cfg, view, np.arange(len(view)), pre, batch_size=int(config.embed_batch),
                       seed=int(config.seed))
    ref = pl.PseudoLabels.load(workdir / "pseudo_labels.npz")
    positions = target.positions()
    options = ["default"] + [o for o in args.options.split(",") if o]
    for o in options:
        if o not in OPTIONS:
            raise SystemExit(f"pseudo_labels options: unknown option {o!r}; expected some of {sorted(OPTIONS)}")
    ref_pos, ref_neg = _pairs(ref, "positive"), _pairs(ref, "negative")
    cand = set(zip(np.repeat(ref.anchors, k).tolist(), ref.candidates.reshape(-1).tolist()))
    mutual = np.mean([(b, a) in cand for a, b in cand])
    rows = []
    for o in options:
        lab, _ = _label(emb, gparams, gcc_cfg, k, p, o)
        st = pl.statistics(lab, positions)
        pos, neg = _pairs(lab, "positive"), _pairs(lab, "negative")
        rows.append({"option": o, **st, "same_betas": bool(np.array_equal(lab.betas, ref.betas)),
                     "pos_kept": len(pos & ref_pos) / max(len(ref_pos), 1),
                     "neg_kept": len(neg & ref_neg) / max(len(ref_neg), 1),
                     "max_beta_diff": float(np.abs(lab.betas - ref.betas).max())})
    # Timing: the options interleaved on one sample of anchors, best of repeats.
    sample = np.linspace(0, len(view) - 1, min(args.time_anchors, len(view))).astype(np.int64)
    best = dict.fromkeys(options, float("inf"))
    for o in options:  # compile each option's call shape
        _label(emb, gparams, gcc_cfg, k, p, o, anchors=sample[:8])
    for _ in range(args.repeats):
        for o in options:
            best[o] = min(best[o], _label(emb, gparams, gcc_cfg, k, p, o, anchors=sample)[1])
    lines = ["| option | anchors kept | positives | negatives | workdir's positives kept | workdir's negatives kept | "
             "positive precision (3 m) | negative precision (20 m) | max beta change | GCC pairs/s | vs default |",
             "|" + "---|" * 11]
    for r in rows:
        rate = sample.size * k / best[r["option"]]
        lines.append(f"| {r['option']} | {r['anchors']} | {r['positives']} | {r['negatives']} | {100 * r['pos_kept']:.1f}% | "
                     f"{100 * r['neg_kept']:.1f}% | {100 * (r['positive_precision'] or 0):.1f}% | "
                     f"{100 * (r['negative_precision'] or 0):.1f}% | {r['max_beta_diff']:.2e} | {rate:,.0f} | "
                     f"{best['default'] / best[r['option']]:.2f}x |")
    text = "\n".join(lines) + (f"\n\nDefault route reproduces the workdir's betas exactly: {rows[0]['same_betas']} "
                               f"(max difference {rows[0]['max_beta_diff']:.1e}). Candidate pairs whose reverse is a "
                               f"candidate too: {100 * mutual:.1f}%.")
    print(text)
    if args.write:
        harness.write_table("pseudo_label_scale", "options", text, args.cmd)
    return rows



# ------------------------------------------------------------------------------------------ throughput
K = 50
D = 256
PAIR_CHUNK = 256  # the experiments' pseudo.pair_chunk
REPEATS = 5


def _descs(s: int) -> np.ndarray:
    d = np.random.default_rng(s).normal(size=(s, D)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def retrieval_ours(s: int) -> dict:
    from geoadapt_jax import pseudo_labels as pl

    desc = _descs(s)
    pl.retrieve_topk(desc[: min(s, 2048)], k=K, chunk=1024)  # compile the chunk shape (other S: small)
    pl.retrieve_topk(desc, k=K, chunk=min(1024, s))  # warm-up at this S (compilation)
    with harness.PeakRSS() as mem:
        t = time.perf_counter()
        idx, _ = pl.retrieve_topk(desc, k=K, chunk=min(1024, s))
        dt = time.perf_counter() - t
    return {"seconds": dt, "rss_growth_mib": mem.delta, "rows": idx[:4].tolist()}


def retrieval_naive(s: int) -> dict:
    desc = _descs(s)
    with harness.PeakRSS() as mem:
        t = time.perf_counter()
        sq = (desc * desc).sum(1)
        d2 = sq[:, None] + sq[None, :] - 2.0 * desc @ desc.T
        np.fill_diagonal(d2, np.inf)
        idx = np.argsort(d2, axis=1)[:, :K]
        dt = time.perf_counter() - t
    return {"seconds": dt, "rss_growth_mib": mem.delta, "rows": idx[:4].tolist()}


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


def gcc_ours(s: int, n: int, route: str) -> dict:
    import jax

    from geoadapt_jax import pseudo_labels as pl

    gcc, cfg, params, xyz, feat, mask, idx = _gcc_setup(s, n)
    # route "anchors": the default (whole anchors per gcc.score_candidate_sets call);
    # "pairs": the same pairs as independent pairs, PAIR_CHUNK per gcc.score_pairs call.
    score_fn = jax.jit(gcc.score_pairs, static_argnums=(3,)) if route == "pairs" else None
    kw = dict(chunk=PAIR_CHUNK, progress=False, score_fn=score_fn)
    beta = pl.score_candidates(params, cfg, xyz, feat, mask, idx, **kw)  # compiles the call shapes
    with harness.PeakRSS() as mem:
        dt = harness.best_of({"": lambda: pl.score_candidates(params, cfg, xyz, feat, mask, idx, **kw)}, REPEATS,
                             warm=False)[""]  # the machine is shared: best of a few
    return {"seconds": dt, "rss_growth_mib": mem.delta, "betas": np.asarray(beta).tolist()}


def gcc_naive(s: int, n: int) -> dict:
    import jax

    gcc, cfg, params, xyz, feat, mask, idx = _gcc_setup(s, n)
    one = jax.jit(gcc.pair_likelihood, static_argnums=(7,))
    one(params, xyz[0], feat[0], mask[0], xyz[1], feat[1], mask[1], cfg).block_until_ready()
    pairs = [(a, b) for a in range(s) for b in idx[a]][:100]  # timed on 100 pairs, scaled to S*K
    with harness.PeakRSS() as mem:
        t = time.perf_counter()
        for a, b in pairs:
            one(params, xyz[a], feat[a], mask[a], xyz[b], feat[b], mask[b], cfg).block_until_ready()
        dt = (time.perf_counter() - t) * (s * K) / len(pairs)
    return {"seconds": dt, "rss_growth_mib": mem.delta}


def throughput(args):
    sizes = [int(x) for x in args.clouds.split(",")]
    lines = []

    def say(line):
        lines.append(line)
        print(line, flush=True)

    say(f"retrieval, D={D}, K={K}")
    rows = []
    for s in sizes:
        ours, naive = harness.isolated(retrieval_ours, s=s), harness.isolated(retrieval_naive, s=s)
        t_ours, m_ours, t_naive, m_naive = ours["seconds"], ours["rss_growth_mib"], naive["seconds"], naive["rss_growth_mib"]
        agree = ours["rows"] == naive["rows"]
        rows.append((s, t_ours))
        say(f"S={s:6d}  chunked jit {t_ours:7.3f} s ({s / t_ours:9.0f} clouds/s, peak +{m_ours:7.1f} MiB)  "
            f"naive numpy {t_naive:7.3f} s (peak +{m_naive:7.1f} MiB)  speed-up {t_naive / t_ours:5.2f}x  "
            f"top-4 rows agree: {agree}")
    say(f"GCC scoring, N={args.points} points, C=16, num_corr=256, 10 iterations, K={K}, {PAIR_CHUNK} pairs per call")
    gcc_rows = []
    for s in (int(x) for x in args.gcc_clouds.split(",")):
        ours = harness.isolated(gcc_ours, s=s, n=args.points, route="anchors")
        pairs = harness.isolated(gcc_ours, s=s, n=args.points, route="pairs")
        t_naive = harness.isolated(gcc_naive, s=s, n=args.points)["seconds"]
        t_ours, m_ours, t_pairs, m_pairs = ours["seconds"], ours["rss_growth_mib"], pairs["seconds"], pairs["rss_growth_mib"]
        diff = float(np.abs(np.asarray(ours["betas"]) - np.asarray(pairs["betas"])).max())
        gcc_rows.append((s, t_ours))
        say(f"S={s:3d} ({s * K} pairs)  anchors {t_ours:6.2f} s ({s * K / t_ours:5.0f} pairs/s, {t_ours / s * 1e3:6.1f} "
            f"ms/cloud, peak +{m_ours:6.1f} MiB)  pairs {t_pairs:6.2f} s ({s * K / t_pairs:5.0f} pairs/s, peak "
            f"+{m_pairs:6.1f} MiB)  one pair per call {t_naive:6.2f} s  anchors/pairs {t_pairs / t_ours:4.2f}x  "
            f"anchors/one {t_naive / t_ours:5.2f}x  max beta diff {diff:.1e}")
    per_cloud = gcc_rows[-1][1] / gcc_rows[-1][0]
    say("end-to-end pseudo-labelling (retrieval at S + GCC per cloud):")
    for s, t_ours in rows:
        total = t_ours + per_cloud * s
        say(f"S={s:6d}  {s / total:7.2f} clouds/s  (retrieval {100 * t_ours / total:4.1f}% of the time)")
    if args.write:
        harness.write_table("pseudo_labels", "throughput", "\n".join("    " + ln for ln in lines), args.cmd)
    return rows


# ------------------------------------------------------------------------------------------ distributed
def distributed_setting(devices: int, clouds: int, points: int, feat: int, pair_chunk: int) -> dict:
    """One setting in this process, started with ``devices`` simulated CPU devices (XLA_FLAGS)."""
    import jax

    from geoadapt_jax import distributed, gcc
    from geoadapt_jax import pseudo_labels as pl

    assert len(jax.devices()) == devices, jax.devices()
    rng = np.random.default_rng(0)
    xyz = (rng.normal(size=(clouds, points, 3)) * [20, 20, 2]).astype(np.float32)
    local = rng.normal(size=(clouds, points, feat)).astype(np.float32)
    mask = np.ones((clouds, points), bool)
    mask[:, int(0.9 * points):] = False  # some padding, as real clouds have
    desc = rng.normal(size=(clouds, 256)).astype(np.float32)
    cfg = gcc.GCCConfig()  # paper defaults: 256 correspondences
    params = gcc.init_gcc(jax.random.key(0), cfg)
    mesh = None if devices == 1 else distributed.make_mesh()

    def run():
        return pl.generate_pseudo_labels(desc, xyz, local, mask, params, cfg, k=K, pair_chunk=pair_chunk,
                                         progress=False, mesh=mesh)

    run()  # compile
    with harness.PeakRSS() as mem:
        t0 = time.perf_counter()
        labels = run()
        seconds = time.perf_counter() - t0
    return {"devices": devices, "seconds": seconds, "clouds_per_s": clouds / seconds,
            "pairs_per_s": clouds * K / seconds, "peak_rss_mb": mem.peak, "rss_growth_mb": mem.peak - mem.base,
            "maxrss_mb": harness.maxrss_mib(), "betas": np.asarray(labels.betas).tolist()}


def distributed(args):
    rows = []
    for devices in (1, 2):
        env = {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
        rows.append(harness.isolated(distributed_setting, env=env, devices=devices, clouds=args.clouds,
                                     points=args.points, feat=args.feat, pair_chunk=args.pair_chunk))
        rows[-1]["betas"] = np.asarray(rows[-1]["betas"], np.float32)
    same = np.allclose(rows[0]["betas"], rows[1]["betas"], rtol=1e-6, atol=1e-6)
    max_diff = float(np.max(np.abs(rows[0]["betas"] - rows[1]["betas"])))
    lines = [f"S = {args.clouds} clouds, N = {args.points} points, C = {args.feat}, K = {K}, pair_chunk = "
             f"{args.pair_chunk}, GCCConfig() defaults (256 correspondences)",
             "| setting | seconds | clouds / s | pairs / s | ratio vs 1 device | peak RSS MiB | RSS growth MiB |",
             "|---|---|---|---|---|---|---|"]
    base = rows[0]["clouds_per_s"]
    for r in rows:
        name = "1 device (mesh=None)" if r["devices"] == 1 else f"{r['devices']} simulated CPU devices (mesh)"
        lines.append(f"| {name} | {r['seconds']:.2f} | {r['clouds_per_s']:.2f} | {r['pairs_per_s']:.0f} | "
                     f"{r['clouds_per_s'] / base:.2f} | {r['peak_rss_mb']:.0f} | {r['rss_growth_mb']:.0f} |")
    lines.append(f"betas equal (allclose 1e-6): {same}; max |diff| = {max_diff:.2e}")
    harness.emit(args, "distributed", "distributed", lines)
    return rows

# ------------------------------------------------------------------------------------------ command line
def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.pseudo_labels", description=__doc__.splitlines()[0])
    sub = harness.measurements(ap)
    p = sub.add_parser("scale", help="wall time per part, pairs/s, peak RSS and growth with S")
    p.add_argument("--clouds", default="5000,10000,20000,40000", help="comma-separated S")
    p.add_argument("--k", type=int, default=50)
    p.add_argument("--models", default="demo,real", help="comma-separated, of: " + ",".join(MODELS))
    p.add_argument("--real-anchors", type=int, default=200, help="anchors scored per size for the real model")
    p.add_argument("--baseline", type=int, default=0, help="also run the demo model at this S with the previous settings")
    p.add_argument("--per-query", type=int, default=0, help="rounds of the per-query GCC comparison (0: skip)")
    p.set_defaults(run=scale)
    p = sub.add_parser("options", help="the speed options on a finished demo workdir")
    p.add_argument("--workdir", default="workdir/demo")
    p.add_argument("--options", default="match512,match256,iters5")
    p.add_argument("--time-anchors", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.set_defaults(run=options)
    p = sub.add_parser("throughput", help="retrieval and GCC scoring against naive baselines")
    p.add_argument("--quick", action="store_true", help="retrieval at 1k and 4k clouds only")
    p.add_argument("--clouds", default="1000,4000,16000", help="S of the retrieval (comma-separated)")
    p.add_argument("--gcc-clouds", default="8,16", help="S of the GCC scoring (comma-separated)")
    p.add_argument("--points", type=int, default=1024, help="points per cloud for GCC scoring")
    p.set_defaults(run=throughput)
    p = sub.add_parser("distributed", help="1 device against 2 simulated CPU devices")
    p.add_argument("--clouds", type=int, default=96, help="S target clouds (K = 50 candidates each)")
    p.add_argument("--points", type=int, default=512, help="N points per padded cloud")
    p.add_argument("--feat", type=int, default=16, help="C local feature channels")
    p.add_argument("--pair-chunk", type=int, default=256)
    p.set_defaults(run=distributed)
    return ap


def _quick(args):
    if getattr(args, "quick", False):
        args.clouds = "1000,4000"


# The smallest sizes of each measurement (--smoke: checks that it runs, measures nothing).
SMOKE = {
    "scale": dict(clouds="60,120", k=5, models="demo", baseline=60, per_query=0),
    "options": dict(time_anchors=8, repeats=1),
    "throughput": dict(clouds="200", gcc_clouds="6", points=256),
    "distributed": dict(clouds=56, points=64),
}


def main(argv=None):
    return harness.run_measurement(parser(), MODULE, SMOKE, argv, adjust=_quick)


if __name__ == "__main__":
    main()
