"""Voxelise-and-pad throughput on real KITTI scans: jitted ``ops`` against open3d + numpy.

Pipeline per scan: [n, 4] float32 from ``io.read_kitti_bin`` -> voxel grid (centroids) -> fixed
capacity (random subset if more voxels, else padding). The JAX path is host ``pad_points`` to
the raw capacity, then one jitted ``voxel_downsample`` + ``sample_or_pad``; the baseline is
open3d ``voxel_down_sample`` + numpy ``pad_points``. Both run in the same process on the same
scans, so the ratio is meaningful on a noisy machine. Also times the two in-jit reductions of
``voxel_downsample`` (segmented scan vs sorted segment_sum) and a vmapped batch.

    python benchmarks/voxel_pad.py [--repeats 10] [--capacity 32768]
"""

from __future__ import annotations

import argparse
import functools
import pathlib
import platform
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax import io, ops
from geoadapt_jax.ops import voxel as voxel_mod

REAL = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "kitti" / "sequences" / "00" / "velodyne"
RAW_CAPACITY = 131072  # >= every KITTI scan (~125k points)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _time(fn, repeats):
    fn()  # warm-up (compilation for the jitted path)
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t))


@functools.partial(jax.jit, static_argnames=("capacity", "reduce"))
def _jax_pipeline(key, xyz, mask, voxel_size, capacity, reduce):
    v, vm = voxel_mod._voxel_downsample(xyz, mask, voxel_size, reduce=reduce)
    return ops.sample_or_pad(key, v, vm, capacity)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--capacity", type=int, default=32768)
    args = ap.parse_args()
    import open3d as o3d

    scans = [io.read_kitti_bin(REAL / f"{i:06d}.bin") for i in (0, 20, 94, 198)]
    key = jax.random.key(0)
    rows = []
    for vs in (0.1, 0.5):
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

    print(f"# voxelise-and-pad, KITTI 00 scans (~124k points), capacity {args.capacity}, "
          f"jax {jax.__version__} on {jax.devices()[0].platform}, {platform.processor() or platform.machine()}")
    print("| voxel (m) | path | ms / scan | scans/s | speed-up vs open3d | valid out (voxels) | first call incl. compile (s) |")
    print("|---|---|---|---|---|---|---|")
    for vs, name, t, ratio, nvox, first in rows:
        print(f"| {vs} | {name} | {t * 1e3:.1f} | {1 / t:.1f} | {ratio:.2f}x | {'' if nvox is None else nvox} | "
              f"{'' if first is None else f'{first:.2f}'} |")
    print(f"\npeak RSS of the process: {_peak_rss_mb():.0f} MB")


if __name__ == "__main__":
    main()
