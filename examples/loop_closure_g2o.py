"""Stream a folder of LiDAR scans through a loop-closure index and write a g2o edge list.

Usage:
  .venv/bin/python examples/loop_closure_g2o.py --checkpoint BUNDLE --data DIR --out loops.g2o \
      [--time-window 30] [--top-k 20] [--beta-threshold 0.7] [--features model|fpfh] [--icp]

BUNDLE is a model bundle (geoadapt_jax.checkpoints.save_bundle, W/bundle of `geoadapt adapt`)
or a training workdir. DIR is a folder of .bin/.pcd/.ply/.npy scans whose file names are times
(or pass --times FILE). Each scan is preprocessed with the bundle's settings, embedded, checked
against every stored scan older than --time-window seconds (top-k by descriptor distance,
verified by the GCC), and then stored. Accepted loop closures (beta >= threshold and the index's
default guards, index.GuardConfig; the best one per scan) are written one per line:

  EDGE_SE3:QUAT id_query id_candidate x y z qx qy qz qw  <21 upper-triangle information entries>

where ids are scan positions in time order and (x, y, z, q) is the candidate's pose in the
query's frame. Add these edges to your odometry graph (VERTEX_SE3:QUAT per scan, EDGE_SE3:QUAT
between consecutive scans) and optimise it with g2o, GTSAM or any SE(3) pose-graph solver.
`geoadapt index` does the same from the command line.
"""

from __future__ import annotations

import argparse

from tqdm.auto import tqdm

from geoadapt_jax.checkpoints import load_bundle
from geoadapt_jax.data import load_folder
from geoadapt_jax.index import LoopClosureIndex, write_g2o


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--times", default=None)
    p.add_argument("--out", required=True)
    p.add_argument("--time-window", type=float, default=30.0)
    p.add_argument("--top-k", type=int, default=20)
    p.add_argument("--beta-threshold", type=float, default=0.7)
    p.add_argument("--features", choices=("model", "fpfh"), default="model")
    p.add_argument("--icp", action="store_true")
    args = p.parse_args(argv)

    bundle = load_bundle(args.checkpoint)
    scans = load_folder(args.data, poses=None, times=args.times)  # poses are not needed here
    index = LoopClosureIndex(bundle, time_window=args.time_window, top_k=args.top_k,
                             beta_threshold=args.beta_threshold, features=args.features, icp=args.icp)
    for i in tqdm(range(len(scans)), desc="scans", unit="scan"):
        # The live loop: look for revisits of this scan, then store it.
        new_id, candidates = index.add_and_query(scans.load(i), float(scans.timestamps[i]))
    closures = index.loop_closures(best_only=True)
    n = write_g2o(args.out, closures)
    print(f"{n} loop closures from {len(scans)} scans -> {args.out} [protocol: top-{args.top_k} by L2, scans within "
          f"{args.time_window} s excluded, accepted at beta >= {args.beta_threshold} and the default guards]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
