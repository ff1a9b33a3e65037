"""Training benchmarks: train-step and forward throughput per cloud size, and where the step's time goes.

    .venv/bin/python -m benchmarks.train throughput [--points 1024 4096 8192] [--tuples 8] [--steps 5]
        [--no-reference] [--write]
    .venv/bin/python -m benchmarks.train profile [--points 4096] [--tuples 8] [--rounds 3]
        [--models demo,real] [--write]
    .venv/bin/python -m benchmarks.train allocator [--points 1024 4096] [--tuples 8] [--steps 10]
        [--rounds 2] [--write]
    .venv/bin/python -m benchmarks.train precision [--points 1024 4096] [--tuples 8] [--steps 10]
        [--rounds 2] [--write]
    ... --smoke                                   # the smallest sizes (checks that it runs)

throughput: train-step and forward throughput (clouds/s) and peak memory of the demo model, per
cloud size. Each (implementation, point count) runs in its own process so that its peak resident
memory (ru_maxrss) is its own; XLA's compiled temp-buffer size is reported too. The baseline row
is the first point count with the reference neighbour ops (the first kNN and FPS
implementations, swapped in for the whole model: `testing.reference_neighbour_ops`);
every other row gives its throughput as a ratio to it, measured in the same run.

profile: where the pre-training step's time goes at 4,096 points (batch 8 tuples = 24 clouds),
the setting of `throughput`'s 4,096-point row (the demo encoder, C = 256 correspondences,
M = 256 negatives), and for reference the real configs' encoder (`experiments/common.py`: three
levels, 1,024 / 256 / 64 centres). Each part is jitted on its own, on the same batch, and timed
interleaved with the others (best of `--rounds`):
  * the whole train step (loss, gradients, Adam) and the step without the local decoder and
    loss (triplet only, as target re-training runs it);
  * the forward pass with and without the local decoder;
  * the neighbour searches inside the model (farthest-point sampling of every level's centres,
    the kNN grouping, the feature propagation's 3-NN), vmapped over the batch as the model
    calls them;
plus XLA's cost analysis of the compiled step (flops, bytes accessed) against its measured
time: the achieved GFLOP/s and GB/s say whether the step runs near the arithmetic or the
memory bound of this CPU, or neither (many small, dependent operations).

allocator: the pre-training step of the demo model (batch 8 tuples = 24 clouds, the setting of
`throughput`) with glibc's allocator as it comes (GEOADAPT_ALLOCATOR=system, the baseline) and
as `geoadapt_jax.allocator.tune_allocator` sets it, each in its own fresh process, the two
alternating for `--rounds` rounds: wall and kernel (system) time a step, minor page faults a
step, peak resident memory, the tuned step's time as a ratio to the baseline's of the same
round, and the loss after the last step (equal: the allocator changes no result).

precision: the same step (tuned allocator) with the point MLPs in float32 (the baseline) and in
bfloat16 (`ModelConfig.compute_dtype`, mixed precision), fresh processes alternating per round.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import time

import numpy as np

from benchmarks import harness

MODULE = "benchmarks.train"


# ------------------------------------------------------------------------------------------ profile
def _model_config(name: str, points: int):
    from geoadapt_jax.models import ModelConfig

    if name == "demo":
        return dataclasses.replace(ModelConfig.demo(), num_points=points)
    from experiments.common import base_config

    return dataclasses.replace(ModelConfig.from_config(base_config().model), num_points=points)


def synthetic_batch(points: int, tuples: int):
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


def profile(model: str, points: int, tuples: int, rounds: int) -> dict:
    import jax
    import jax.numpy as jnp
    import optax

    from geoadapt_jax.models import PlaceRecognitionNet, init_model
    from geoadapt_jax.models.layers import canonical_fps, group, interpolation_weights
    from geoadapt_jax.train import StepConfig, create_train_state, make_train_step

    cfg = _model_config(model, points)
    batch = synthetic_batch(points, tuples)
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
    best = harness.best_of(fns, rounds)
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


# ------------------------------------------------------------------------------------------ throughput
def throughput_setting(points: int, tuples: int, steps: int, impl: str) -> dict:
    """One (implementation, point count) in this process: train and forward clouds/s, compile time, memory."""
    from geoadapt_jax import testing

    with testing.reference_neighbour_ops() if impl == "reference" else contextlib.nullcontext():
        return _measure_setting(points, tuples, steps, impl)


def _measure_setting(points: int, tuples: int, steps: int, impl: str) -> dict:
    import jax
    import optax

    from geoadapt_jax.models import ModelConfig, embed, init_model
    from geoadapt_jax.train import StepConfig, create_train_state, make_pretrain_step

    cfg = dataclasses.replace(ModelConfig.demo(), num_points=points)
    batch = synthetic_batch(points, tuples)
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
        "peak_rss_mib": harness.maxrss_mib(), "backend": jax.default_backend(),
    }


def throughput(args):
    runs = ([] if args.no_reference else [("reference", args.points[0])]) + [("fast", n) for n in args.points]
    rows = []
    for impl, n in runs:
        rows.append(harness.isolated(throughput_setting, points=n, tuples=args.tuples, steps=args.steps, impl=impl))
        print(rows[-1], flush=True)
    base = rows[0]
    lines = [
        "| ops | points | batch | train clouds/s | x base | forward clouds/s | x base | train/forward | compile s | XLA temp MiB | peak RSS MiB |",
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
    if args.write:
        harness.write_table("train_throughput", "throughput", table, args.cmd)
    return rows


def profile_cmd(args):
    results = [profile(m, args.points, args.tuples, args.rounds) for m in args.models.split(",") if m]
    text = report(results)
    print(text)
    if args.write:
        harness.write_table("train_profile", "profile", text, args.cmd)
    return results


# ------------------------------------------------------------------------------------------ allocator
def allocator_setting(points: int, tuples: int, steps: int, mode: str, compute_dtype: str = "float32") -> dict:
    """One fresh process: the demo model's pre-training step under ``mode`` ("system" / "tuned"),
    its point MLPs in ``compute_dtype``."""
    import os
    import resource

    os.environ["GEOADAPT_ALLOCATOR"] = mode
    from geoadapt_jax.allocator import tune_allocator

    applied = tune_allocator()  # before JAX runs anything
    import jax
    import optax

    from geoadapt_jax.models import ModelConfig, init_model
    from geoadapt_jax.train import StepConfig, create_train_state, make_pretrain_step

    cfg = dataclasses.replace(ModelConfig.demo(), num_points=points, compute_dtype=compute_dtype)
    batch = synthetic_batch(points, tuples)
    tx = optax.adam(1e-3)
    state = create_train_state(init_model(jax.random.key(0), cfg), tx, jax.random.key(1))
    step = make_pretrain_step(cfg, StepConfig(num_neg=256), tx)
    for _ in range(2):
        state, m = step(state, batch)
    jax.block_until_ready(m)
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(steps):
        state, m = step(state, batch)
    jax.block_until_ready(m)
    wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
    return {"mode": mode, "compute_dtype": compute_dtype, "applied": applied is not None, "points": points,
            "batch": 3 * tuples,
            "step_ms": 1e3 * wall / steps, "user_ms": 1e3 * (r1.ru_utime - r0.ru_utime) / steps,
            "sys_ms": 1e3 * (r1.ru_stime - r0.ru_stime) / steps, "faults": (r1.ru_minflt - r0.ru_minflt) / steps,
            "peak_rss_mib": harness.maxrss_mib(), "loss": float(m["loss"])}


def _alternating_rows(args, settings: dict) -> list:
    """Rows of `allocator_setting` over args.points x args.rounds, each of the two ``settings``
    ({label: keyword arguments}, the baseline first) in its own fresh process, alternating; a
    row's "ratio" is the baseline's step time over its own in the same round."""
    rows = []
    base = next(iter(settings))
    for n in args.points:
        for r in range(args.rounds):
            pair = {label: harness.isolated(allocator_setting, points=n, tuples=args.tuples, steps=args.steps, **kw)
                    for label, kw in settings.items()}
            for label in settings:
                rows.append({**pair[label], "label": label, "round": r,
                             "ratio": pair[base]["step_ms"] / pair[label]["step_ms"]})
                print(rows[-1], flush=True)
    return rows


def _emit_rows(args, marker: str, header: str, cells, rows) -> list:
    lines = [header, "|" + "---|" + "---:|" * (header.count("|") - 2)]
    lines += [f"| {r['label']} | {r['points']} | {r['round']} | {r['step_ms']:.0f} | {r['ratio']:.2f} | {cells(r)} |"
              for r in rows]
    table = "\n".join(lines)
    print(table)
    if args.write:
        harness.write_table("train_allocator", marker, table, args.cmd)
    return rows


def allocator_cmd(args):
    rows = _alternating_rows(args, {"glibc as it comes (baseline)": dict(mode="system"),
                                    "tune_allocator()": dict(mode="tuned")})
    header = ("| allocator | points | round | step ms | speed-up (baseline step / this step, same round) | user ms | "
              "kernel ms | page faults a step | peak RSS MiB | loss |")
    return _emit_rows(args, "allocator", header, lambda r: f"{r['user_ms']:.0f} | {r['sys_ms']:.0f} | "
                      f"{r['faults']:,.0f} | {r['peak_rss_mib']:.0f} | {r['loss']:.6f}", rows)


def precision_cmd(args):
    rows = _alternating_rows(args, {"float32 (baseline)": dict(mode="tuned", compute_dtype="float32"),
                                    "bfloat16 (`compute_dtype`)": dict(mode="tuned", compute_dtype="bfloat16")})
    header = ("| point MLPs in | points | round | step ms | speed-up (float32 step / this step, same round) | user ms | "
              "peak RSS MiB | loss after the steps |")
    return _emit_rows(args, "precision", header,
                      lambda r: f"{r['user_ms']:.0f} | {r['peak_rss_mib']:.0f} | {r['loss']:.6f}", rows)


# ------------------------------------------------------------------------------------------ command line
def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.train", description=__doc__.splitlines()[0])
    sub = harness.measurements(ap)
    p = sub.add_parser("throughput", help="train-step and forward clouds/s per cloud size")
    p.add_argument("--points", type=int, nargs="+", default=[1024, 4096, 8192])
    p.add_argument("--tuples", type=int, default=8, help="T; the batch holds 3T clouds")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--no-reference", action="store_true", help="skip the reference baseline row")
    p.set_defaults(run=throughput)
    p = sub.add_parser("profile", help="where the train step's time goes")
    p.add_argument("--points", type=int, default=4096)
    p.add_argument("--tuples", type=int, default=8)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--models", default="demo,real")
    p.set_defaults(run=profile_cmd)
    for name, run, text in (("allocator", allocator_cmd, "the train step with glibc's allocator as it comes and tuned"),
                            ("precision", precision_cmd, "the train step with its point MLPs in float32 and in bfloat16")):
        p = sub.add_parser(name, help=text)
        p.add_argument("--points", type=int, nargs="+", default=[1024, 4096])
        p.add_argument("--tuples", type=int, default=8)
        p.add_argument("--steps", type=int, default=10)
        p.add_argument("--rounds", type=int, default=2)
        p.set_defaults(run=run)
    return ap


# The smallest sizes of each measurement (--smoke: checks that it runs, measures nothing).
SMOKE = {
    "throughput": dict(points=[256], tuples=2, steps=1, no_reference=True),
    "profile": dict(points=256, tuples=2, rounds=1, models="demo"),
    "allocator": dict(points=[256], tuples=2, steps=1, rounds=1),
    "precision": dict(points=[256], tuples=2, steps=1, rounds=1),
}


def main(argv=None):
    return harness.run_measurement(parser(), MODULE, SMOKE, argv)


if __name__ == "__main__":
    main()
