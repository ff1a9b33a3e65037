"""Generation of synthetic datasets on disk: worlds + runs + ray-cast scans, in real layouts.

`generate_dataset` writes one dataset directory ``OUT/<world>_<sensor>/``: the KITTI odometry
layout for urban and campus worlds, the Wild-Places v2 layout for the forest, plus meta.json.
It is deterministic for a seed (same bytes), and resumable: meta.json carries a hash of every
parameter; a complete dataset with the same hash is skipped, a partial one continues with the
scans whose files are missing (files are written atomically, so an existing file is whole).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import shutil

import jax
import numpy as np
from tqdm.auto import tqdm

from geoadapt_jax.data.synthetic import writers
from geoadapt_jax.data.synthetic.raycast import CastConfig, ScanCaster
from geoadapt_jax.data.synthetic.sensors import Sensor, get_sensor
from geoadapt_jax.data.synthetic.trajectory import Run, held_out_regions, make_runs
from geoadapt_jax.data.synthetic.worlds import DEFAULT_ROUTE_LENGTH, WORLDS, make_world

GENERATOR_VERSION = 1
LAYOUTS = {"urban": "kitti", "campus": "kitti", "forest": "wild_places"}
DEMO = {"source": ("urban", "hdl64", 4, 500), "target": ("forest", "vlp16", 4, 500)}


def route_length_for(scans_per_run: int) -> float:
    """Route length (m) of the world generated for runs of `scans_per_run` scans (~1.5 m apart)."""
    return max(DEFAULT_ROUTE_LENGTH, 2.0 * scans_per_run + 100.0)


def params_hash(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]


class _KittiWriter:
    def __init__(self, root: pathlib.Path):
        self.root = root

    def seq(self, run: int) -> pathlib.Path:
        return self.root / "sequences" / f"{run:02d}"

    def scan_path(self, run: int, i: int, r: Run) -> pathlib.Path:
        return self.seq(run) / "velodyne" / f"{i:06d}.bin"

    def write_scan(self, path, points):
        writers.write_bin(path, points)

    def finish_run(self, run: int, r: Run):
        writers.write_kitti_calib(self.seq(run) / "calib.txt")
        writers.write_kitti_poses(self.seq(run) / "poses.txt", r.poses)
        writers.write_kitti_times(self.seq(run) / "times.txt", r.timestamps - r.timestamps[0])

    @staticmethod
    def count_points(path: pathlib.Path) -> int:
        return path.stat().st_size // 16


class _WildPlacesWriter:
    def __init__(self, root: pathlib.Path):
        self.root = root

    def run_dir(self, run: int) -> pathlib.Path:
        return self.root / "Forest" / f"{run + 1:02d}"

    def scan_path(self, run: int, i: int, r: Run) -> pathlib.Path:
        return self.run_dir(run) / "Clouds_downsampled" / writers.wild_places_scan_name(r.timestamps[i])

    def write_scan(self, path, points):
        writers.write_pcd(path, points)

    def finish_run(self, run: int, r: Run):
        writers.write_wild_places_poses(self.run_dir(run) / "poses_aligned.csv", r.timestamps, r.poses)

    @staticmethod
    def count_points(path: pathlib.Path) -> int:
        with open(path, "rb") as f:
            head = f.read(512)
        n = int(head.split(b"\nPOINTS ")[1].split(b"\n")[0])
        return n


def generate_dataset(world: str, sensor: str | Sensor, runs: int, scans_per_run: int, seed: int,
                     out: str | pathlib.Path, *, layout: str | None = None, config: CastConfig = CastConfig(),
                     route_length: float | None = None, overwrite: bool = False,
                     progress: bool = True) -> pathlib.Path:
    """Writes ``out/<world>_<sensor>/`` and returns that path.

    Args:
      world: "urban", "forest" or "campus".
      sensor: a key of SENSORS or a `Sensor` (e.g. a noise-free variant for tests).
      runs, scans_per_run: traversals of the same route and scans in each (~1.5 m apart).
      seed: world, trajectories and sensor noise all derive from it.
      out: parent directory.
      layout: "kitti" or "wild_places"; defaults to KITTI for urban/campus, Wild-Places for forest.
      config: ray-caster sizes.
      route_length: metres of route in the generated world (default `route_length_for`).
      overwrite: replace a dataset written with other parameters (otherwise that is an error).
      progress: show a tqdm bar.
    """
    if world not in WORLDS:
        raise ValueError(f"unknown world {world!r}; expected one of {WORLDS}")
    sensor = get_sensor(sensor)
    layout = LAYOUTS[world] if layout is None else layout
    if layout not in ("kitti", "wild_places"):
        raise ValueError(f"unknown layout {layout!r}; expected 'kitti' or 'wild_places'")
    root = pathlib.Path(out) / f"{world}_{sensor.name}"
    route_length = float(route_length_for(scans_per_run) if route_length is None else route_length)
    params = {"version": GENERATOR_VERSION, "world": world, "sensor": dataclasses.asdict(sensor),
              "runs": int(runs), "scans_per_run": int(scans_per_run), "seed": int(seed), "layout": layout,
              "config": dataclasses.asdict(config), "route_length": route_length}
    digest = params_hash(params)
    meta_path = root / "meta.json"
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("params_hash") == digest and old.get("complete"):
            return root
        if old.get("params_hash") != digest:
            if not overwrite:
                raise FileExistsError(
                    f"{root} holds a synthetic dataset made with other parameters (params_hash "
                    f"{old.get('params_hash')}, wanted {digest}); pass overwrite=True (--overwrite) to replace it")
            shutil.rmtree(root)
    elif root.exists() and any(root.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{root} exists, is not empty and has no meta.json; refusing to write into it")
        shutil.rmtree(root)

    w = make_world(world, seed, route_length=route_length)
    trajectories = make_runs(w, runs, scans_per_run, seed, sensor)
    meta = {"world": world, "sensor": sensor.name, "seed": int(seed), "runs": int(runs),
            "scans_per_run": int(scans_per_run), "test_regions": held_out_regions(w, scans_per_run),
            "params_hash": digest, "layout": layout, "generator_version": GENERATOR_VERSION, "complete": False}
    writers.atomic_write(meta_path, json.dumps(meta, indent=1).encode())
    writer = _KittiWriter(root) if layout == "kitti" else _WildPlacesWriter(root)
    base_key = jax.random.key(seed)
    counts = []
    with tqdm(total=runs * scans_per_run, disable=not progress, desc=root.name, unit="scan") as bar:
        for r, run in enumerate(trajectories):
            paths = [writer.scan_path(r, i, run) for i in range(scans_per_run)]
            todo = [i for i, p in enumerate(paths) if not p.exists()]
            bar.update(scans_per_run - len(todo))
            if todo:
                prims, valid = w.primitives_for_run(r)
                caster = ScanCaster(prims, valid, w.terrain, sensor, config)
                run_key = jax.random.fold_in(base_key, r)
                keys = (jax.random.fold_in(run_key, i) for i in todo)
                for i, scan in zip(todo, caster.cast_many((run.poses[i] for i in todo), keys)):
                    writer.write_scan(paths[i], scan.points())
                    bar.update(1)
            writer.finish_run(r, run)
            counts.extend(writer.count_points(p) for p in paths)
    counts = np.asarray(counts)
    meta["complete"] = True
    meta["points_per_scan"] = {"mean": float(counts.mean()), "min": int(counts.min()), "max": int(counts.max())}
    writers.atomic_write(meta_path, json.dumps(meta, indent=1).encode())
    return root


def generate_demo(out: str | pathlib.Path, *, seed: int = 0, progress: bool = True) -> dict[str, pathlib.Path]:
    """The embedded default: urban HDL-64E source (4 x 500 scans) and forest VLP-16 target (4 x 500).

    Returns {"source": path, "target": path}.
    """
    return {role: generate_dataset(w, s, r, n, seed, out, progress=progress) for role, (w, s, r, n) in DEMO.items()}
