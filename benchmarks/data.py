"""Data benchmarks: voxelise-and-pad, loading real scans into batches, and synthetic generation.

    .venv/bin/python -m benchmarks.data voxel-pad [--repeats 10] [--capacity 32768] [--voxels 0.1,0.5] [--write]
    .venv/bin/python -m benchmarks.data loading [--real ../shared/data/real] [--epochs 6] [--step-ms MS]
        [--backend host|jax] [--cache-mb MB] [--write]
    .venv/bin/python -m benchmarks.data synthetic [--no-demo] [--out DIR] [--write]
    ... --smoke                                   # the smallest sizes (checks that it runs)

voxel-pad: voxelise-and-pad throughput on real KITTI scans, jitted ``ops`` against open3d +
numpy. Pipeline per scan: [n, 4] float32 from ``io.read_kitti_bin`` -> voxel grid (centroids) ->
fixed capacity (random subset if more voxels, else padding). The JAX path is host ``pad_points``
to the raw capacity, then one jitted ``voxel_downsample`` + ``sample_or_pad``; the baseline is
open3d ``voxel_down_sample`` + numpy ``pad_points``. Both run in the same process on the same
scans, so the ratio is meaningful on a noisy machine. Also times the two in-jit reductions of
``voxel_downsample`` (segmented scan vs sorted segment_sum) and a vmapped batch. Median of
``--repeats`` after one warm-up call.

loading: data-loading throughput, real KITTI scans from disk to padded, augmented tuple batches,
in one run (ratios are what to compare; the machine is shared and noisy):
  read      io.read_kitti_bin only (disk + decode), scans/s
  batches   TupleBatcher on the main thread (read + preprocess + augment), scans/s
  serial    batches consumed by a simulated train step of --step-ms (sleep: releases the GIL
            like a device step does), all on one thread
  prefetch  the same through Prefetcher(depth=2): loading overlaps the step
  cached    (--cache-mb > 0) the batches line again inside data.cache.caching, after one epoch
            has filled the cache: what every later epoch of a run costs (same batches)
and the peak resident memory of the process. The model's training-step rate (clouds/s) can be
set against the "batches" line: loading keeps up if its scans/s exceeds the step's clouds/s.

synthetic: synthetic demo generation, wall time, peak memory, and the culling speed-up over an
un-culled cast. Baseline (same run, same machine): the same scans cast with every in-range
primitive against every ray (`ScanCaster.cast(..., brute=True)`), timed per scan after
compilation. `--no-demo` stops after the baseline; otherwise the full demo pair is generated.
"""

from __future__ import annotations

import argparse
import functools
import platform
import tempfile
import time

import jax
import numpy as np

from benchmarks import harness
from geoadapt_jax import ops, testing

MODULE = "benchmarks.data"
REAL = harness.ROOT.parent / "shared" / "data" / "real"
KITTI_00 = REAL / "kitti" / "sequences" / "00" / "velodyne"
RAW_CAPACITY = 131072  # >= every KITTI scan (~125k points)


# ------------------------------------------------------------------------------------------ voxel-pad
@functools.partial(jax.jit, static_argnames=("capacity", "reduce"))
def _jax_pipeline(key, xyz, mask, voxel_size, capacity, reduce):
    v, vm = testing.voxel_downsample(xyz, mask, voxel_size, reduce=reduce)
    return ops.sample_or_pad(key, v, vm, capacity)


def voxel_pad(args):
    import jax
    import jax.numpy as jnp
    import open3d as o3d

    from geoadapt_jax import io, ops

    _time = harness.median_time

    scans = [io.read_kitti_bin(KITTI_00 / f"{i:06d}.bin") for i in (0, 20, 94, 198)]
    key = jax.random.key(0)
    rows = []
    for vs in (float(v) for v in args.voxels.split(",")):
        def o3d_one(scan=scans[0]):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan[:, :3].astype(np.float64)))
            down = np.asarray(pc.voxel_down_sample(vs).points, np.float32)
            return ops.pad_points(down, args.capacity)

        t_o3d = _time(o3d_one, args.repeats)
        n_o3d = len(o3d_one()[0]) - 0
        vox_o3d = int(o3d_one()[1].sum())
        for reduce in ("scan", "segment"):
            def jax_one(scan=scans[0], reduce=reduce):
                p, m, _ = ops.pad_points(scan[:, :3], RAW_CAPACITY)
                out = _jax_pipeline(key, jnp.asarray(p), jnp.asarray(m), vs, args.capacity, reduce)
                return jax.block_until_ready(out)

            t_compile0 = time.perf_counter()
            _, m_out = jax_one()
            t_first = time.perf_counter() - t_compile0
            t_jax = _time(jax_one, args.repeats)
            rows.append((vs, f"jax ({reduce}), 1 scan", t_jax, t_o3d / t_jax, int(np.asarray(m_out).sum()), t_first))
        # A vmapped batch of 4 scans against 4 sequential open3d calls.
        padded = [ops.pad_points(s[:, :3], RAW_CAPACITY) for s in scans]
        xb = jnp.asarray(np.stack([p for p, _, _ in padded]))
        mb = jnp.asarray(np.stack([m for _, m, _ in padded]))
        batched = jax.jit(jax.vmap(lambda k, x, m: _jax_pipeline(k, x, m, vs, args.capacity, "scan")))
        keys = jax.random.split(key, 4)
        t_b = _time(lambda: jax.block_until_ready(batched(keys, xb, mb)), args.repeats) / 4
        t_o3d4 = _time(lambda: [o3d_one(s) for s in scans], args.repeats) / 4
        rows.append((vs, "jax (scan), vmap 4 scans, per scan", t_b, t_o3d4 / t_b, None, None))
        # The numpy path the data pipeline uses by default (PreprocessConfig.backend="host").
        from geoadapt_jax.data.preprocess import voxel_downsample_np

        def host_one(scan=scans[0]):
            return ops.pad_points(voxel_downsample_np(scan[:, :3], vs), args.capacity)

        t_host = _time(host_one, args.repeats)
        rows.append((vs, "numpy host (data pipeline default), 1 scan", t_host, t_o3d / t_host,
                     int(host_one()[1].sum()), None))
        rows.append((vs, "open3d + numpy pad, 1 scan", t_o3d, 1.0, vox_o3d, None))
        del n_o3d

    lines = []
    lines.append(f"# voxelise-and-pad, KITTI 00 scans (~124k points), capacity {args.capacity}, "
          f"jax {jax.__version__} on {jax.devices()[0].platform}, {platform.processor() or platform.machine()}")
    lines.append("| voxel (m) | path | ms / scan | scans/s | speed-up vs open3d | valid out (voxels) | first call incl. compile (s) |")
    lines.append("|---|---|---|---|---|---|---|")
    for vs, name, t, ratio, nvox, first in rows:
        lines.append(f"| {vs} | {name} | {t * 1e3:.1f} | {1 / t:.1f} | {ratio:.2f}x | {'' if nvox is None else nvox} | "
              f"{'' if first is None else f'{first:.2f}'} |")
    lines.append(f"\npeak RSS of the process: {harness.maxrss_mib():.0f} MB")
    harness.emit(args, "voxel_pad", "voxel_pad", lines)
    return rows


# ------------------------------------------------------------------------------------------ loading
def loading(args):
    import pathlib

    from geoadapt_jax import io
    from geoadapt_jax.data import AugmentConfig, Prefetcher, PreprocessConfig, TupleBatcher, load_kitti, mine_pairs

    ds = load_kitti(pathlib.Path(args.real) / "kitti", sequences=["00"])
    labels = mine_pairs(ds.positions(), 3.0, 20.0)
    cfg = PreprocessConfig.for_dataset("kitti", voxel_size=args.voxel, num_points=args.num_points, backend=args.backend)
    aug = AugmentConfig()
    batcher = TupleBatcher(ds, labels, args.tuples, cfg, aug, seed=0)
    b = 3 * args.tuples
    per_epoch = len(batcher) * b
    print(f"dataset: {len(ds)} real KITTI 00 scans, {batcher.anchors.size} anchors, batch B={b}, "
          f"{len(batcher)} batches/epoch; preprocess {cfg}")

    t0 = time.perf_counter()
    for _ in range(3):
        for i in range(len(ds)):
            io.read_kitti_bin(ds.paths[i])
    read_rate = 3 * len(ds) / (time.perf_counter() - t0)

    def run(epochs, start):
        for e in range(start, start + epochs):
            for batch in batcher.epoch(e):
                batch["xyz"].block_until_ready()

    t0 = time.perf_counter()
    run(1, 0)  # compiles
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    run(args.epochs, 1)
    dt = time.perf_counter() - t0
    batch_rate = args.epochs * per_epoch / dt
    batch_ms = dt / (args.epochs * len(batcher)) * 1e3
    step_ms = batch_ms if args.step_ms is None else args.step_ms

    def consume(it):
        t = time.perf_counter()
        n = 0
        for batch in it:
            batch["xyz"].block_until_ready()
            time.sleep(step_ms / 1e3)
            n += b
        return n / (time.perf_counter() - t)

    def epochs_iter(start):
        for e in range(start, start + args.epochs):
            yield from batcher.epoch(e)

    cached = None
    if args.cache_mb > 0:
        from geoadapt_jax.data.cache import ReducedCache, caching

        with caching(ReducedCache(int(args.cache_mb * 2**20))) as cache:
            run(1, 300)  # fills the cache (every scan of the epoch)
            t0 = time.perf_counter()
            run(args.epochs, 301)
            dt_c = time.perf_counter() - t0
            st = cache.stats()
        cached = (args.epochs * per_epoch / dt_c, dt_c / (args.epochs * len(batcher)) * 1e3, st)
    serial = consume(epochs_iter(100))
    prefetched = consume(Prefetcher(epochs_iter(200), depth=2))
    ideal = 1e3 * b / max(step_ms, batch_ms)

    rows = [
        ("read (io.read_kitti_bin)", read_rate, ""),
        ("batches, main thread (read+preprocess+augment)", batch_rate, f"{batch_ms:.1f} ms/batch"),
        (f"serial, + {step_ms:.1f} ms simulated step", serial, "1.00x"),
        (f"Prefetcher(depth=2), + {step_ms:.1f} ms step", prefetched, f"{prefetched / serial:.2f}x vs serial"),
        ("ideal overlap bound", ideal, f"{ideal / serial:.2f}x"),
    ]
    if cached is not None:
        rate, ms, st = cached
        rows.insert(2, ("batches, reduced-cloud cache filled (data.cache)", rate,
                        f"{ms:.1f} ms/batch, {rate / batch_rate:.2f}x the batches line; {st['clouds']} clouds, "
                        f"{st['bytes'] / 2**20:.1f} MiB kept"))
    print(f"first epoch (compile): {compile_s:.1f} s")
    lines = ["| measurement | scans/s | note |", "|---|---|---|"]
    lines += [f"| {name} | {rate:.1f} | {note} |" for name, rate, note in rows]
    lines.append(f"\npeak RSS: {harness.maxrss_mib():.0f} MB")
    print("\n".join(lines))
    print(f"DATA_LOADING_SCANS_PER_S={batch_rate:.1f}")
    if args.write:
        harness.write_table("data_loading", "loading", "\n".join(lines), args.cmd)
    return rows


# ------------------------------------------------------------------------------------------ synthetic
def culling_ratio(world_name: str, sensor_name: str, scans: int = 3) -> dict:
    """Culled against un-culled cast of ``scans`` scans of a world's first run: ms per scan, speed-up,
    in-range primitives, share of returns kept and whether the kept returns are identical."""
    import jax

    from geoadapt_jax.data.synthetic import ScanCaster, get_sensor, make_runs, make_world
    from geoadapt_jax.data.synthetic.generate import route_length_for

    sensor = get_sensor(sensor_name)
    world = make_world(world_name, 0, route_length=route_length_for(500))
    run = make_runs(world, 1, 500, 0, sensor)[0]
    prims, valid = world.primitives_for_run(0)
    caster = ScanCaster(prims, valid, world.terrain, sensor)
    poses = run.poses[::500 // scans][:scans]
    out = {}
    for brute in (False, True):
        caster.cast(poses[0], jax.random.key(0), brute=brute)  # compile
        t = time.perf_counter()
        res = [caster.cast(p, jax.random.key(i), brute=brute) for i, p in enumerate(poses)]
        out["brute" if brute else "culled"] = ((time.perf_counter() - t) / scans, res)
    culled, brute = out["culled"][1], out["brute"][1]
    kept = np.mean([c.valid.sum() / max(b.valid.sum(), 1) for c, b in zip(culled, brute)])
    exact = all(np.array_equal(c.hit[c.valid], b.hit[c.valid]) for c, b in zip(culled, brute))
    return {"world": world_name, "sensor": sensor_name, "culled_ms": 1e3 * out["culled"][0],
            "brute_ms": 1e3 * out["brute"][0], "speedup": out["brute"][0] / out["culled"][0],
            "candidates": np.mean([c.candidates for c in culled]), "kept": kept, "exact": exact}


def synthetic(a):
    from geoadapt_jax.data.synthetic import DEMO, generate_dataset

    roles = [r for r in a.roles.split(",") if r] if a.roles else list(DEMO)
    lines = []

    def say(line):
        lines.append(line)
        print(line, flush=True)

    say("| world | sensor | culled ms/scan | un-culled ms/scan | speed-up | in-range primitives | returns kept vs un-culled | kept returns identical |")
    say("|---|---|---|---|---|---|---|---|")
    for role in roles:
        w, s, _, _ = DEMO[role]
        r = culling_ratio(w, s, a.scans)
        say(f"| {w} | {s} | {r['culled_ms']:.0f} | {r['brute_ms']:.0f} | {r['speedup']:.1f}x | {r['candidates']:.0f} | "
              f"{100 * r['kept']:.1f}% | {r['exact']} |")
    say(f"\npeak RSS after baseline: {harness.maxrss_mib() / 1024:.2f} GiB")
    if a.no_demo:
        if a.write:
            harness.write_table("synthetic", "culling", "\n".join(lines), a.cmd)
        return lines
    with tempfile.TemporaryDirectory() as tmp:
        out = a.out or tmp
        say("\n| dataset | scans | wall s | s/scan |\n|---|---|---|---|")
        total = 0.0
        for role, (w, s, runs, n) in DEMO.items():
            t = time.perf_counter()
            generate_dataset(w, s, runs, n, 0, out, progress=False)
            dt = time.perf_counter() - t
            total += dt
            say(f"| {w}_{s} ({role}) | {runs * n} | {dt:.0f} | {dt / (runs * n):.3f} |")
        say(f"| total | {sum(r * n for _, _, r, n in DEMO.values())} | {total:.0f} | |")
        say(f"\npeak RSS: {harness.maxrss_mib() / 1024:.2f} GiB")
    if a.write:
        harness.write_table("synthetic", "generation", "\n".join(lines), a.cmd)
    return lines


# ------------------------------------------------------------------------------------------ command line
def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.data", description=__doc__.splitlines()[0])
    sub = harness.measurements(ap)
    p = sub.add_parser("voxel-pad", help="voxelise-and-pad: jitted ops against open3d + numpy")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--capacity", type=int, default=32768)
    p.add_argument("--voxels", default="0.1,0.5", help="voxel sizes, metres (comma-separated)")
    p.set_defaults(run=voxel_pad)
    p = sub.add_parser("loading", help="real KITTI scans from disk to padded, augmented batches")
    p.add_argument("--real", default=str(REAL))
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--tuples", type=int, default=2, help="tuples per batch T (B = 3T)")
    p.add_argument("--voxel", type=float, default=0.1)
    p.add_argument("--num-points", type=int, default=4096)
    p.add_argument("--step-ms", type=float, default=None, help="simulated step; default = measured batch time")
    p.add_argument("--backend", default="host", choices=("host", "jax"), help="PreprocessConfig.backend")
    p.add_argument("--cache-mb", type=float, default=0.0,
                   help="also time the batches through a reduced-cloud cache of this many MiB (data.cache)")
    p.set_defaults(run=loading)
    p = sub.add_parser("synthetic", help="synthetic generation and the culling speed-up")
    p.add_argument("--no-demo", action="store_true")
    p.add_argument("--out", default=None, help="where to write the demo (default: a temporary directory)")
    p.add_argument("--scans", type=int, default=3, help="scans per world of the culling baseline")
    p.add_argument("--roles", default="", help="DEMO roles of the culling baseline (default: all)")
    p.set_defaults(run=synthetic)
    return ap


# The smallest sizes of each measurement (--smoke: checks that it runs, measures nothing).
SMOKE = {
    "voxel-pad": dict(repeats=1, capacity=4096, voxels="0.5"),
    "loading": dict(epochs=1, num_points=1024, voxel=0.5, step_ms=0.0, cache_mb=64.0),
    "synthetic": dict(no_demo=True, scans=1, roles="target"),
}


def main(argv=None):
    return harness.run_measurement(parser(), MODULE, SMOKE, argv)


if __name__ == "__main__":
    main()
