"""Train-step and forward throughput (clouds/s) and peak memory of the demo model, per cloud size.

Each (implementation, point count) runs in its own subprocess so that its peak resident memory
(ru_maxrss) is its own; XLA's compiled temp-buffer size is reported too. The baseline row is the
first point count with the reference neighbour ops (`ops.neighbors._knn_reference`,
`ops.sampling._farthest_point_sampling_reference`: the first implementations, swapped in for
the whole model); every other row gives its throughput as a ratio to it, measured in the same
run (the machine is noisy).

    .venv/bin/python benchmarks/train_throughput.py [--points 1024 4096 8192] [--tuples 8] [--steps 5]
        [--no-reference] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time


def _use_reference_ops():
    """Swap the fast kNN / FPS kernels for the first implementations, model-wide (baseline)."""
    from geoadapt_jax.ops import neighbors, sampling

    neighbors._knn = neighbors._knn_reference_jit
    sampling._fps = sampling._fps_reference


def _measure(points: int, tuples: int, steps: int, impl: str) -> dict:
    import dataclasses
    import resource

    import jax
    import optax

    if impl == "reference":
        _use_reference_ops()
    from geoadapt_jax.models import ModelConfig, embed, init_model
    from geoadapt_jax.train import StepConfig, create_train_state, make_pretrain_step

    from train_profile import _batch  # benchmarks/ is on sys.path when a script there runs

    cfg = dataclasses.replace(ModelConfig.demo(), num_points=points)
    batch = _batch(points, tuples)
    b = 3 * tuples  # clouds in the batch
    tx = optax.adam(1e-3)
    state = create_train_state(init_model(jax.random.key(0), cfg), tx, jax.random.key(1))
    step = make_pretrain_step(cfg, StepConfig(num_neg=256), tx)
    t0 = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    state, m = step(state, batch)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, batch)
    jax.block_until_ready(m)
    train_cps = steps * b / (time.perf_counter() - t0)

    params = state.params
    out = embed(params, cfg, batch["xyz"], batch["mask"])
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(steps):
        out = embed(params, cfg, batch["xyz"], batch["mask"])
    jax.block_until_ready(out)
    fwd_cps = steps * b / (time.perf_counter() - t0)
    return {
        "impl": impl, "points": points, "batch": b, "train_clouds_s": train_cps, "forward_clouds_s": fwd_cps,
        "compile_s": compile_s, "xla_temp_mib": (mem.temp_size_in_bytes if mem else 0) / 2**20,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "backend": jax.default_backend(),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[1024, 4096, 8192])
    ap.add_argument("--tuples", type=int, default=8, help="T; the batch holds 3T clouds")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--no-reference", action="store_true", help="skip the reference baseline row")
    ap.add_argument("--out", default=None, help="also write the markdown table here")
    ap.add_argument("--_child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_impl", default="fast", choices=("fast", "reference"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._child is not None:
        print(json.dumps(_measure(a._child, a.tuples, a.steps, a._impl)))
        return
    runs = ([] if a.no_reference else [("reference", a.points[0])]) + [("fast", n) for n in a.points]
    rows = []
    for impl, n in runs:
        cmd = [sys.executable, __file__, "--_child", str(n), "--_impl", impl, "--tuples", str(a.tuples), "--steps", str(a.steps)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
    base = rows[0]
    lines = [
        f"| ops | points | batch | train clouds/s | x base | forward clouds/s | x base | train/forward | compile s | XLA temp MiB | peak RSS MiB |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['impl']} | {r['points']} | {r['batch']} | {r['train_clouds_s']:.1f} | {r['train_clouds_s'] / base['train_clouds_s']:.2f} | "
            f"{r['forward_clouds_s']:.1f} | {r['forward_clouds_s'] / base['forward_clouds_s']:.2f} | "
            f"{r['train_clouds_s'] / r['forward_clouds_s']:.2f} | {r['compile_s']:.1f} | {r['xla_temp_mib']:.0f} | {r['peak_rss_mib']:.0f} |"
        )
    table = "\n".join(lines)
    print(table)
    if a.out:
        with open(a.out, "w", encoding="utf-8") as f:
            f.write(table + "\n")


if __name__ == "__main__":
    main()
