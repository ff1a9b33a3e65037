"""Synthetic demo generation: wall time, peak memory, and the culling speed-up over an un-culled cast.

  .venv/bin/python benchmarks/synthetic_generation.py            # baseline + the full demo pair
  .venv/bin/python benchmarks/synthetic_generation.py --no-demo  # baseline only

Baseline (same run, same machine): the same scans cast with every in-range primitive against
every ray (`ScanCaster.cast(..., brute=True)`), timed per scan after compilation. Prints a
markdown table; the machine is shared, so compare ratios, not absolute times.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time

import jax
import numpy as np

from geoadapt_jax.data.synthetic import DEMO, ScanCaster, generate_dataset, get_sensor, make_runs, make_world
from geoadapt_jax.data.synthetic.generate import route_length_for


def _peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # ru_maxrss is KiB on Linux


def culling_ratio(world_name: str, sensor_name: str, scans: int = 3) -> dict:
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-demo", action="store_true")
    ap.add_argument("--out", default=None, help="where to write the demo (default: a temporary directory)")
    a = ap.parse_args()
    print("| world | sensor | culled ms/scan | un-culled ms/scan | speed-up | in-range primitives | returns kept vs un-culled | kept returns identical |")
    print("|---|---|---|---|---|---|---|---|")
    for role, (w, s, _, _) in DEMO.items():
        r = culling_ratio(w, s)
        print(f"| {w} | {s} | {r['culled_ms']:.0f} | {r['brute_ms']:.0f} | {r['speedup']:.1f}x | {r['candidates']:.0f} | "
              f"{100 * r['kept']:.1f}% | {r['exact']} |")
    print(f"\npeak RSS after baseline: {_peak_rss_gib():.2f} GiB")
    if a.no_demo:
        return
    with tempfile.TemporaryDirectory() as tmp:
        out = a.out or tmp
        print("\n| dataset | scans | wall s | s/scan |\n|---|---|---|---|")
        total = 0.0
        for role, (w, s, runs, n) in DEMO.items():
            t = time.perf_counter()
            generate_dataset(w, s, runs, n, 0, out, progress=False)
            dt = time.perf_counter() - t
            total += dt
            print(f"| {w}_{s} ({role}) | {runs * n} | {dt:.0f} | {dt / (runs * n):.3f} |")
        print(f"| total | {sum(r * n for _, _, r, n in DEMO.values())} | {total:.0f} | |")
        print(f"\npeak RSS: {_peak_rss_gib():.2f} GiB")


if __name__ == "__main__":
    main()
