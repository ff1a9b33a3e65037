"""GCC throughput with the pair axis split over host (CPU) devices, against one device.

XLA on CPU runs each of the GCC's small fused loops on one thread, so one process uses one
core. Splitting the pairs of a `score_pairs` call over D host devices
(`--xla_force_host_platform_device_count=D`, a mesh over the pair axis) puts D cores to work.
Each (D, N) runs in its own process (the device count is fixed at JAX start-up); baseline =
D = 1 in the same run.

    .venv/bin/python benchmarks/gcc_host_devices.py [--sizes 128,256,512,1024] [--devices 1,2]
        [--pairs 50] [--iters 10]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def _worker(devices: int, n: int, pairs: int, iters: int) -> dict:
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from geoadapt_jax import gcc

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from gcc_throughput import make_inputs, timeit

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
    dt = timeit(lambda: f(params, a, b, config=cfg).block_until_ready())
    return {"devices": devices, "N": n, "pairs_s": pairs / dt, "beta_sum": float(beta.sum())}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="128,256,512,1024")
    ap.add_argument("--devices", default="1,2")
    ap.add_argument("--pairs", type=int, default=50)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        d, n = (int(x) for x in args.worker.split(","))
        print(json.dumps(_worker(d, n, args.pairs, args.iters)))
        return
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        base = None
        for d in (int(s) for s in args.devices.split(",")):
            if args.pairs % d:
                print(f"skip D={d}: {args.pairs} pairs do not split evenly", file=sys.stderr)
                continue
            env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={d}")
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, __file__, "--worker", f"{d},{n}", "--pairs", str(args.pairs),
                                  "--iters", str(args.iters)], env=env, capture_output=True, text=True, check=True)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            base = r if base is None else base
            same = abs(r["beta_sum"] - base["beta_sum"]) <= 1e-4 * max(1.0, abs(base["beta_sum"]))
            rows.append((n, d, r["pairs_s"], r["pairs_s"] / base["pairs_s"], same))
            print(f"N={n:5d} D={d}: {r['pairs_s']:8.0f} pairs/s  {r['pairs_s'] / base['pairs_s']:4.2f}x one device  "
                  f"same betas: {same}  ({time.perf_counter() - t0:.0f} s)", flush=True)
    print("\n| N | host devices | pairs/s | vs 1 device | same betas |\n|---|---|---|---|---|")
    for n, d, p, x, s in rows:
        print(f"| {n} | {d} | {p:.0f} | {x:.2f}x | {'yes' if s else 'no'} |")


if __name__ == "__main__":
    main()
