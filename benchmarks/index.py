"""Loop-closure index benchmarks: add and query latency per scan (GCC verification of the top-k
included), before and after the false-closure guards.

  .venv/bin/python -m benchmarks.index latency [--sizes 100 1000 5000] [--queries 10] [--top-k 20] [--write]
  .venv/bin/python -m benchmarks.index latency --smoke          # the smallest sizes (checks that it runs)

Model: ModelConfig.demo() (1024 points, 16-d local features, 256-d descriptor), randomly
initialised (latency does not depend on the weights); GCC: GCCConfig() defaults (256
correspondences). The index is filled to each size with copies of encoded random clouds
(`LoopClosureIndex.add_encoded_rows`; encoding 5k scans would only measure `add` 5k times). Baseline, same run: brute-force
L2 retrieval of the top-k without verification (numpy), to show what verification costs.

Three settings of the same index, measured on the same stored scans:
  previous path: as "before", with the verification the index ran before the guards (the direct
          vmap of the one-pair GCC functions, `testing.verify_candidates_reference`);
  before: `GuardConfig.off()`, no ICP (beta alone decides, what the index did before the guards),
          on the GCC's shared-query fast path (`gcc.verify`) the index uses now;
  after:  `GuardConfig()` (every guard on) with ICP, and the measuring floor at 0 so that every
          one of the top-k candidates is refined and scored (the worst case: on real data only
          the candidates at or above the beta threshold are, usually a few).
add ms: storing one scan, with the odometry ICP to the previous scan in "after".
decide ms: `decide` over the records of as many queries as the index holds (top-k records each,
a run of true closures every 50 queries), the one host step that grows with the index.
Peak memory: the process's maximum resident set size (ru_maxrss) after each size.
"""

from __future__ import annotations

import argparse
import contextlib

import jax
import numpy as np

from benchmarks import harness

from geoadapt_jax.checkpoints import Bundle
from geoadapt_jax.data import PreprocessConfig
from geoadapt_jax.gcc import GCCConfig, init_gcc
from geoadapt_jax import index as index_lib
from geoadapt_jax import testing
from geoadapt_jax.index import GuardConfig, LoopClosure, LoopClosureIndex, decide
from geoadapt_jax.models import ModelConfig, init_model


def _scan(rng, n=20000):
    # A ground plane plus boxes-worth of clutter within 50 m: enough structure for voxels.
    xy = rng.uniform(-50, 50, (n, 2))
    z = np.where(rng.uniform(size=n) < 0.5, -1.7, rng.uniform(-1.7, 5.0, n))
    return np.concatenate([xy, z[:, None], np.zeros((n, 1))], axis=1).astype(np.float32)


def _ms(fn, reps):
    return 1e3 * harness.mean_time(fn, reps)  # after one call that compiles / warms


@contextlib.contextmanager
def _previous_path():
    ref = jax.jit(testing.verify_candidates_reference, static_argnames=("gcc_cfg", "reg_cfg"))
    fast = index_lib.measure_candidates
    index_lib.measure_candidates = lambda *a, gcc_cfg, reg_cfg: ref(*a, gcc_cfg=gcc_cfg, reg_cfg=reg_cfg)
    try:
        yield
    finally:
        index_lib.measure_candidates = fast


def _records(n_queries, top_k, rng):
    """Records shaped like a stream's: top_k per query, every 50th query opening a 10-query run of
    consistent closures (identity transforms on a straight odometry)."""
    out = []
    for q in range(n_queries):
        for j in range(top_k):
            true = (q % 50) < 10 and j == 0
            c = max(0, q - 400) if true else int(rng.integers(0, max(q, 1)))
            out.append(LoopClosure(q, c, 0.1 * q, 0.1 * c, np.eye(4), 0.99 if true else float(rng.uniform(0, 0.9)), 0.5, 40,
                                   0.3, 5.0, 0.8, 0.2))
    return out


def latency(args):
    mc = ModelConfig.demo()
    pc = PreprocessConfig.for_dataset("synthetic", num_points=mc.num_points)
    gc = GCCConfig()
    b = Bundle(mc, pc, init_model(jax.random.key(0), mc), gc, init_gcc(jax.random.key(1), gc), {})
    rng = np.random.default_rng(0)
    scans = [_scan(rng) for _ in range(4)]
    previous = LoopClosureIndex(b, time_window=0.0, top_k=args.top_k, beta_threshold=0.95, guards=GuardConfig.off())
    before = LoopClosureIndex(b, time_window=0.0, top_k=args.top_k, beta_threshold=0.95, guards=GuardConfig.off())
    after = LoopClosureIndex(b, time_window=0.0, top_k=args.top_k, beta_threshold=0.95, guards=GuardConfig(), icp=True,
                             measure_floor=0.0)
    enc = [before.encode(s, i) for i, s in enumerate(scans)]
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}; {before.bytes_per_scan:,} bytes a stored scan")
    rows = []
    for size in args.sizes:
        while len(before) < size:
            k = min(512, size - len(before))
            e = enc[len(before) % len(enc)]
            arrays = (np.repeat(e[0][None], k, 0) + rng.normal(0, 1e-3, (k, e[0].shape[0])).astype(np.float32),
                      np.repeat(e[1][None], k, 0), np.repeat(e[2][None], k, 0), np.repeat(e[3][None], k, 0),
                      np.arange(len(before), len(before) + k, dtype=np.float64))
            for idx in (previous, before, after):
                idx.add_encoded_rows(*arrays)
        q = scans[0]
        encode_ms = _ms(lambda: before.encode(q, 0), args.queries)
        desc = enc[0][0]
        l2_ms = _ms(lambda: before.retrieve(desc, None, args.top_k), args.queries * 10)
        recs = _records(size, args.top_k, rng)
        odo = after.odometry
        odo = odo._replace(ok=np.ones_like(odo.ok))
        for name, idx in (("previous path", previous), ("before", before), ("after", after)):
            if name == "previous path":
                # The verification as it was before the guards: the direct vmap of the one-pair
                # functions, not the GCC's shared-query fast path.
                with _previous_path():
                    query_ms = _ms(lambda: idx.query(q), args.queries)
            else:
                query_ms = _ms(lambda: idx.query(q), args.queries)
            # add: the odometry step against the last stored scan (a copy of another cloud), then
            # the row is dropped again so that every size is measured on the same stored scans.
            e1 = enc[1]
            t_next = float(idx.timestamps[-1]) + 0.1  # the same for every call: each drops its row again

            def add_once():
                idx.add_encoded(e1, t_next)
                testing.forget_last_row(idx)

            add_ms = _ms(add_once, args.queries)
            g = idx.guards
            decide_ms = _ms(lambda: decide(recs, 0.95, g, odo if g.consistency else None), 2)
            peak = harness.maxrss_mib()
            rows.append((size, name, encode_ms, query_ms, l2_ms, query_ms - encode_ms - l2_ms, add_ms, decide_ms, peak))
            print(f"size {size} {name}: encode {encode_ms:.1f} ms, query {query_ms:.1f} ms, L2 top-{args.top_k} {l2_ms:.3f} ms, "
                  f"add {add_ms:.1f} ms, decide {decide_ms:.1f} ms, peak RSS {peak:.0f} MiB", flush=True)
    lines = [f"| index size | guards | encode ms/scan | query ms/scan (verification of top-{args.top_k}, and in 'after' ICP + "
          f"fitness of all {args.top_k}) | brute-force L2 top-{args.top_k} ms | verification ms (query - encode - L2) | "
          f"add ms/scan (after: + odometry ICP) | decide ms over {args.top_k} records x size | peak RSS MiB |",
             "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {size} | {name} | {e:.1f} | {qm:.1f} | {l2:.3f} | {v:.1f} | {add:.1f} | {dec:.1f} | {peak:.0f} |"
              for size, name, e, qm, l2, v, add, dec, peak in rows]
    text = "\n".join(lines)
    print("\n" + text)
    if args.write:
        harness.write_table("index_latency", "latency", text, args.cmd)
    return rows



SMOKE = {"latency": dict(sizes=[8], queries=1, top_k=4)}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.index", description=__doc__.splitlines()[0])
    sub = harness.measurements(ap)
    p = sub.add_parser("latency", help="add, query and decide per scan, before and after the guards")
    p.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 5000])
    p.add_argument("--queries", type=int, default=10)
    p.add_argument("--top-k", type=int, default=20)
    p.set_defaults(run=latency)
    return ap


def main(argv=None):
    return harness.run_measurement(parser(), "benchmarks.index", SMOKE, argv)


if __name__ == "__main__":
    main()
