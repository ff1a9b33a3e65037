"""Data-loading throughput: real KITTI scans from disk to padded, augmented tuple batches.

Measures, in one run (ratios are what to compare; the machine is shared and noisy):
  read      io.read_kitti_bin only (disk + decode), scans/s
  batches   TupleBatcher on the main thread (read + preprocess + augment), scans/s
  serial    batches consumed by a simulated train step of --step-ms (sleep: releases the GIL
            like a device step does), all on one thread
  prefetch  the same through Prefetcher(depth=2): loading overlaps the step
and the peak resident memory of the process. The model's training-step rate (clouds/s) can be
set against the "batches" line: loading keeps up if its scans/s exceeds the step's clouds/s.

    python benchmarks/data_loading.py [--real ../shared/data/real] [--epochs 6] [--step-ms 0]
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import sys
import time


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv=None) -> int:
    here = pathlib.Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", default=str(here.parent / "shared" / "data" / "real"))
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--tuples", type=int, default=2, help="tuples per batch T (B = 3T)")
    ap.add_argument("--voxel", type=float, default=0.1)
    ap.add_argument("--num-points", type=int, default=4096)
    ap.add_argument("--step-ms", type=float, default=None, help="simulated step; default = measured batch time")
    ap.add_argument("--backend", default="host", choices=("host", "jax"), help="PreprocessConfig.backend")
    args = ap.parse_args(argv)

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
    print(f"first epoch (compile): {compile_s:.1f} s")
    print("| measurement | scans/s | note |\n|---|---|---|")
    for name, rate, note in rows:
        print(f"| {name} | {rate:.1f} | {note} |")
    print(f"peak RSS: {_peak_rss_mb():.0f} MB")
    print(f"DATA_LOADING_SCANS_PER_S={batch_rate:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
