"""Where the pre-training step's time goes at 4,096 points (batch 8 tuples = 24 clouds).

The setting of benchmarks/train_throughput.py's 4,096-point row (the demo encoder at 4,096
points, C = 256 correspondences, M = 256 negatives), and for reference the real configs'
encoder (`experiments/common.py`: three levels, 1,024 / 256 / 64 centres). Each part is jitted
on its own, on the same batch, and timed interleaved with the others (best of `--rounds`):
  * the whole train step (loss, gradients, Adam) and the step without the local decoder and
    loss (triplet only, as target re-training runs it);
  * the forward pass with and without the local decoder;
  * the neighbour searches inside the model (farthest-point sampling of every level's centres,
    the kNN grouping, the feature propagation's 3-NN), vmapped over the batch as the model
    calls them;
plus XLA's cost analysis of the compiled step (flops, bytes accessed) against its measured
time: the achieved GFLOP/s and GB/s say whether the step runs near the arithmetic or the
memory bound of this CPU, or neither (many small, dependent operations).

    .venv/bin/python benchmarks/train_profile.py [--points 4096] [--tuples 8] [--rounds 3]
        [--models demo,real] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _model_config(name: str, points: int):
    from geoadapt_jax.models import ModelConfig

    if name == "demo":
        return dataclasses.replace(ModelConfig.demo(), num_points=points)
    sys.path.insert(0, ROOT)
    from experiments.common import base_config

    return dataclasses.replace(ModelConfig.from_config(base_config().model), num_points=points)


def _batch(points: int, tuples: int):
    import jax.numpy as jnp

    b, c = 3 * tuples, 256
    rng = np.random.default_rng(0)
    xyz = jnp.asarray(rng.normal(size=(b, points, 3)).astype(np.float32) * [20, 20, 2])
    mask = jnp.asarray(np.arange(points)[None] < int(points * 0.9)).repeat(b, 0)
    pos = np.zeros((b, b), bool)
    pos[np.arange(tuples), tuples + np.arange(tuples)] = True
    return {
        "xyz": xyz, "mask": mask, "pos_mask": jnp.asarray(pos), "neg_mask": jnp.asarray(~pos & ~np.eye(b, dtype=bool)),
        "pairs": jnp.asarray(np.stack([np.arange(tuples), tuples + np.arange(tuples)], 1), jnp.int32),
        "corr": jnp.asarray(rng.integers(0, int(points * 0.9), (tuples, c, 2)), jnp.int32),
        "corr_valid": jnp.ones((tuples, c), bool),
    }


def _best(fns, rounds):
    """Best wall time of each thunk, interleaved over rounds (each compiled and warmed first)."""
    for f in fns.values():
        f()
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for name, f in fns.items():
            t = time.perf_counter()
            f()
            best[name] = min(best[name], time.perf_counter() - t)
    return best


def profile(model: str, points: int, tuples: int, rounds: int) -> dict:
    import jax
    import jax.numpy as jnp
    import optax

    from geoadapt_jax.models import PlaceRecognitionNet, init_model
    from geoadapt_jax.models.layers import canonical_fps, group, interpolation_weights
    from geoadapt_jax.train import StepConfig, create_train_state, make_train_step

    cfg = _model_config(model, points)
    batch = _batch(points, tuples)
    b = batch["xyz"].shape[0]
    tx = optax.adam(1e-3)
    params = init_model(jax.random.key(0), cfg)
    steps = {"train step (triplet + local)": make_train_step(cfg, StepConfig(num_neg=256), tx),
             "train step (triplet only)": make_train_step(cfg, StepConfig(num_neg=256, local_weight=0.0), tx)}
    # Each step donates its state: every state (and the forward passes) gets its own parameters.
    states = {n: create_train_state(jax.tree.map(jnp.copy, params), tx, jax.random.key(1)) for n in steps}
    compiled = steps["train step (triplet + local)"].lower(states["train step (triplet + local)"], batch).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost

    def run_step(name):
        states[name], m = steps[name](states[name], batch)
        jax.block_until_ready(m)

    net = PlaceRecognitionNet(cfg)
    fwd = {w: jax.jit(functools.partial(net.apply, with_local=w)) for w in (True, False)}
    fns = {n: functools.partial(run_step, n) for n in steps}
    fns["forward (global + local)"] = lambda: jax.block_until_ready(fwd[True]({"params": params}, batch["xyz"], batch["mask"]))
    fns["forward (global only)"] = lambda: jax.block_until_ready(fwd[False]({"params": params}, batch["xyz"], batch["mask"]))
    # The neighbour searches of every level, on the level's real inputs (centres of the level above).
    xyz, mask = batch["xyz"], batch["mask"]
    sizes = (points,) + tuple(cfg.sa_centres)
    for lvl, (s, k) in enumerate(zip(cfg.sa_centres, cfg.sa_k)):
        fps = jax.jit(jax.vmap(functools.partial(canonical_fps, num_samples=s)))
        cidx, cvalid = fps(xyz, mask)
        centres = jax.vmap(lambda a, i: a[i])(xyz, cidx)
        knn = jax.jit(jax.vmap(functools.partial(group, k=min(k, xyz.shape[1]), radius=None)))
        interp = jax.jit(jax.vmap(functools.partial(interpolation_weights, k=cfg.interp_k)))
        fns[f"level {lvl}: FPS {s} of {sizes[lvl]}"] = functools.partial(
            lambda f, x, m: jax.block_until_ready(f(x, m)), fps, xyz, mask)
        fns[f"level {lvl}: kNN {k} of {sizes[lvl]} for {s} centres"] = functools.partial(
            lambda f, x, m, c: jax.block_until_ready(f(x, m, c)), knn, xyz, mask, centres)
        fns[f"level {lvl}: 3-NN of {sizes[lvl]} points among {s}"] = functools.partial(
            lambda f, x, c, m: jax.block_until_ready(f(x, c, m)), interp, xyz, centres, cvalid)
        xyz, mask = centres, cvalid
    best = _best(fns, rounds)
    step_s = best["train step (triplet + local)"]
    return {"model": model, "points": points, "batch": b, "times": best, "flops": float(cost.get("flops", 0.0)),
            "bytes": float(cost.get("bytes accessed", 0.0)), "step_s": step_s, "clouds_per_s": b / step_s,
            "platform": jax.devices()[0].platform}


def report(results) -> str:
    out = []
    for r in results:
        out.append(f"### {r['model']} encoder, {r['points']:,} points, batch {r['batch']} clouds\n")
        out.append("| part (jitted alone) | ms | share of the train step |")
        out.append("|---|---:|---:|")
        for name, t in r["times"].items():
            out.append(f"| {name} | {1e3 * t:,.1f} | {100 * t / r['step_s']:.0f}% |")
        out.append("")
        out.append(f"Train step: {r['clouds_per_s']:.1f} clouds/s. XLA cost analysis of the compiled step: "
                   f"{r['flops'] / 1e9:,.1f} GFLOP and {r['bytes'] / 1e9:,.2f} GB accessed, i.e. "
                   f"{r['flops'] / 1e9 / r['step_s']:,.1f} GFLOP/s and {r['bytes'] / 1e9 / r['step_s']:,.1f} GB/s "
                   f"achieved.\n")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--tuples", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--models", default="demo,real")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    results = [profile(m, args.points, args.tuples, args.rounds) for m in args.models.split(",") if m]
    text = report(results)
    print(text)
    if args.out:
        from geoadapt_jax import atomic

        cmd = " ".join([".venv/bin/python benchmarks/train_profile.py", *(argv if argv is not None else sys.argv[1:])])
        atomic.write_text(args.out, f"Command:\n\n    {cmd}\n\n{text}\n")
    return results


if __name__ == "__main__":
    main()
