"""Pseudo-labelling (retrieval + GCC scoring, K = 50) on 1 device against 2 simulated CPU devices.

Both settings label the same S random target clouds (same seed) with the same GCC; each runs in
its own subprocess, because the number of simulated devices is fixed when JAX starts
(``--xla_force_host_platform_device_count`` is set in the child before it imports jax). Setting
"1 device" is the plain single-device path (``mesh=None``); "2 devices" is
``generate_pseudo_labels(..., mesh=make_mesh())`` with every chunk of pairs split over both.
Each child runs the whole labelling twice and times the second run (the first compiles);
peak RSS is sampled during the timed run. The children also return their betas, so the script
checks that both settings give the same labels.

Simulated devices share this machine's cores: the ratio shows the overhead (or not) of the
sharded code path, not a real speed-up, which needs real accelerators or hosts.

    .venv/bin/python benchmarks/distributed_pseudo_labels.py              # S = 96, N = 512
    .venv/bin/python benchmarks/distributed_pseudo_labels.py --clouds 64  # quicker
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

K = 50


from _memory import PeakRSS as _PeakRSS  # noqa: E402  (benchmarks/ is on sys.path)



def child(devices: int, clouds: int, points: int, feat: int, pair_chunk: int, out_path: str) -> None:
    os.environ["JAX_PLATFORMS"] = "cpu"
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               f" --xla_force_host_platform_device_count={devices}").strip()
    import jax
    import numpy as np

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
    with _PeakRSS() as mem:
        t0 = time.perf_counter()
        labels = run()
        seconds = time.perf_counter() - t0
    np.save(out_path + ".betas.npy", labels.betas)
    with open(out_path, "w") as f:
        json.dump({"devices": devices, "seconds": seconds, "clouds_per_s": clouds / seconds,
                   "pairs_per_s": clouds * K / seconds, "peak_rss_mb": mem.peak,
                   "rss_growth_mb": mem.peak - mem.base,
                   "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}, f)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clouds", type=int, default=96, help="S target clouds (K = 50 candidates each)")
    ap.add_argument("--points", type=int, default=512, help="N points per padded cloud")
    ap.add_argument("--feat", type=int, default=16, help="C local feature channels")
    ap.add_argument("--pair-chunk", type=int, default=256)
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child is not None:
        child(a.child, a.clouds, a.points, a.feat, a.pair_chunk, a.out)
        return
    import numpy as np

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for devices in (1, 2):
            out = os.path.join(tmp, f"{devices}.json")
            env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
            subprocess.run([sys.executable, __file__, "--child", str(devices), "--out", out, "--clouds", str(a.clouds),
                            "--points", str(a.points), "--feat", str(a.feat), "--pair-chunk", str(a.pair_chunk)],
                           check=True, env=env)
            with open(out) as f:
                rows.append(json.load(f))
            rows[-1]["betas"] = np.load(out + ".betas.npy")
    same = np.allclose(rows[0]["betas"], rows[1]["betas"], rtol=1e-6, atol=1e-6)
    max_diff = float(np.max(np.abs(rows[0]["betas"] - rows[1]["betas"])))
    print(f"S = {a.clouds} clouds, N = {a.points} points, C = {a.feat}, K = {K}, pair_chunk = {a.pair_chunk}, "
          f"GCCConfig() defaults (256 correspondences)")
    print("| setting | seconds | clouds / s | pairs / s | ratio vs 1 device | peak RSS MiB | RSS growth MiB |")
    print("|---|---|---|---|---|---|---|")
    base = rows[0]["clouds_per_s"]
    for r in rows:
        name = "1 device (mesh=None)" if r["devices"] == 1 else f"{r['devices']} simulated CPU devices (mesh)"
        print(f"| {name} | {r['seconds']:.2f} | {r['clouds_per_s']:.2f} | {r['pairs_per_s']:.0f} | "
              f"{r['clouds_per_s'] / base:.2f} | {r['peak_rss_mb']:.0f} | {r['rss_growth_mb']:.0f} |")
    print(f"betas equal (allclose 1e-6): {same}; max |diff| = {max_diff:.2e}")


if __name__ == "__main__":
    main()
