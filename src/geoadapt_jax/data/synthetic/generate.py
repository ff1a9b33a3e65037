"""Generation of synthetic datasets on disk: worlds + runs + ray-cast scans, in real layouts.

`generate_dataset` writes one dataset directory ``OUT/<world>_<sensor>/``: by default the KITTI
odometry layout for urban and campus worlds and the Wild-Places v2 layout (environment
"Forest") for the forest; on request the MulRan, NCLT, ALITA or Wild-Places (v2 / v3, Venman /
Karawatha) layout (`layouts.py`), plus meta.json. It is deterministic for a seed (same bytes),
and resumable: meta.json carries a hash of every parameter; a complete dataset with the same
hash is skipped, a partial one continues with the scans whose files are missing (files are
written atomically, so an existing file is whole).

What differs between the runs of a world is `revisit_changes` (`revisits`): "realistic" (the
default, generator version 2) or "v1", which writes generator version 1's datasets byte for
byte under their old parameter hash, so datasets and results made before stay reproducible.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import pathlib
import shutil

import jax
import numpy as np
from tqdm.auto import tqdm

from geoadapt_jax import atomic, faults
from geoadapt_jax.data.synthetic import writers
from geoadapt_jax.data.synthetic.layouts import (
    DATASET_SENSORS, LAYOUT_NAMES, WILD_PLACES_ENVS, WILD_PLACES_VERSIONS, make_layout,
)
from geoadapt_jax.data.synthetic.raycast import CastConfig, ScanCaster
from geoadapt_jax.data.synthetic import revisits
from geoadapt_jax.data.synthetic.revisits import RevisitChanges, get_revisit_changes
from geoadapt_jax.data.synthetic.sensors import SENSORS, Sensor, get_sensor
from geoadapt_jax.data.synthetic.trajectory import held_out_regions, make_runs
from geoadapt_jax.data.synthetic.worlds import DEFAULT_ROUTE_LENGTH, WORLDS, make_world
from geoadapt_jax.locking import FolderLock

log = logging.getLogger(__name__)

GENERATOR_VERSION = 2  # 2: changes between runs (revisits); revisit_changes="v1" writes version 1
# Version of the writers of the layouts added after the first two (MulRan, NCLT, ALITA, the
# real Wild-Places names); hashed only for those, so the default datasets keep their hashes.
LAYOUT_VERSION = 1
LAYOUTS = {"urban": "kitti", "campus": "kitti", "forest": "wild_places"}
LAYOUT_CHOICES = LAYOUT_NAMES + ("wild_places_v3",)  # the last: wild_places with version v3
DEMO = {"source": ("urban", "hdl64", 4, 500), "target": ("forest", "vlp16", 4, 500)}


def route_length_for(scans_per_run: int) -> float:
    """Route length (m) of the world generated for runs of `scans_per_run` scans (~1.5 m apart)."""
    return max(DEFAULT_ROUTE_LENGTH, 2.0 * scans_per_run + 100.0)


def params_hash(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()[:16]


def _layout_options(layout, env, version) -> tuple[str, str, str]:
    """Checks and normalises (layout, Wild-Places env, Wild-Places version)."""
    if layout == "wild_places_v3":
        if version not in (None, "v3"):
            raise ValueError(f"layout 'wild_places_v3' is version v3, but wild_places_version={version!r} was given")
        layout, version = "wild_places", "v3"
    if layout not in LAYOUT_NAMES:
        raise ValueError(f"unknown layout {layout!r}; expected one of {LAYOUT_CHOICES}")
    if layout != "wild_places":
        for what, value in (("env", env), ("wild_places_version", version)):
            if value is not None:
                raise ValueError(f"{what}={value!r} applies to the wild_places layout only, not {layout!r} "
                                 "(MulRan's environments come from its sequence names)")
        return layout, "Forest", "v2"
    env = "Forest" if env is None else str(env).capitalize()
    if env not in WILD_PLACES_ENVS:
        raise ValueError(f"unknown Wild-Places environment {env!r}; expected one of {WILD_PLACES_ENVS}")
    version = "v2" if version is None else version
    if version not in WILD_PLACES_VERSIONS:
        raise ValueError(f"unknown Wild-Places version {version!r}; expected one of {WILD_PLACES_VERSIONS}")
    return layout, env, version


def generate_dataset(world: str, sensor: str | Sensor, runs: int, scans_per_run: int, seed: int,
                     out: str | pathlib.Path, *, layout: str | None = None, env: str | None = None,
                     wild_places_version: str | None = None, config: CastConfig = CastConfig(),
                     route_length: float | None = None, overwrite: bool = False,
                     progress: bool = True, revisit_changes: str | RevisitChanges | None = None) -> pathlib.Path:
    """Writes ``out/<world>_<sensor>/`` and returns that path.

    Args:
      world: "urban", "forest" or "campus".
      sensor: a key of SENSORS or a `Sensor` (e.g. a noise-free variant for tests). A layout made
        with another dataset's sensor (e.g. MulRan with hdl64) is logged as a warning.
      runs, scans_per_run: traversals of the same route and scans in each (~1.5 m apart).
      seed: world, trajectories and sensor noise all derive from it.
      out: parent directory.
      layout: "kitti", "mulran", "nclt", "alita", "wild_places" or "wild_places_v3"; defaults to
        KITTI for urban/campus, Wild-Places for forest. Run counts: ALITA >= 3 (the last two
        are DATABASE/val_5 and QUERY/val_5), NCLT 3..8 (see `layouts.nclt_dates`).
      env: Wild-Places environment, "Venman" or "Karawatha" (default "Forest", the demo's).
      wild_places_version: "v2" (default) or "v3".
      config: ray-caster sizes.
      route_length: metres of route in the generated world (default `route_length_for`).
      overwrite: replace a dataset written with other parameters (otherwise that is an error).
      progress: show a tqdm bar.
      revisit_changes: what differs between runs (`revisits.get_revisit_changes`): "realistic"
        (default), "v1" / "none" (generator version 1's datasets, byte for byte and under their
        old hash), or groups joined by "+" ("trees+sensor"). Recorded in meta.json.
    """
    changes = get_revisit_changes(revisit_changes)
    if world not in WORLDS:
        raise ValueError(f"unknown world {world!r}; expected one of {WORLDS}")
    sensor = get_sensor(sensor)
    layout, env, version = _layout_options(LAYOUTS[world] if layout is None else layout, env, wild_places_version)
    root = pathlib.Path(out) / f"{world}_{sensor.name}"
    # Options beyond the two original layouts enter the hash (and meta.json) only when chosen.
    extra = {}
    if layout == "wild_places":
        extra.update({"env": env} if env != "Forest" else {})
        extra.update({"wild_places_version": version} if version != "v2" else {})
    if extra or layout not in ("kitti", "wild_places"):
        extra["layout_version"] = LAYOUT_VERSION
    writer = make_layout(layout, root, runs, env=env, version=version, regions_file=bool(extra))
    own = DATASET_SENSORS[layout]
    if sensor.name in SENSORS and sensor.name != own:
        log.warning("%s layout written with the %s sensor; the real dataset was recorded with %s", layout,
                    sensor.name, own)
    route_length = float(route_length_for(scans_per_run) if route_length is None else route_length)
    # Version 1's parameters are hashed as they were, so its datasets keep their hashes.
    version = GENERATOR_VERSION if changes.groups else 1
    if changes.groups:
        extra["revisit_changes"] = changes.name
    params = {"version": version, "world": world, "sensor": dataclasses.asdict(sensor),
              "runs": int(runs), "scans_per_run": int(scans_per_run), "seed": int(seed), "layout": layout,
              "config": dataclasses.asdict(config), "route_length": route_length, **extra}
    digest = params_hash(params)
    if _complete(root, digest):
        return root  # nothing to write: no lock needed (the dataset may lie on a read-only mount)
    # One generator per dataset folder; another process asking for the same one waits for it. The
    # lock file lies beside the folder, which holds nothing but the dataset.
    with FolderLock(root, "dataset folder", lock_file=root.parent / f".{root.name}.lock").acquire(wait=True):
        return _generate_locked(root, world=world, seed=seed, route_length=route_length, layout=layout, runs=runs,
                                scans_per_run=scans_per_run, sensor=sensor, config=config, writer=writer,
                                digest=digest, extra=extra, overwrite=overwrite, progress=progress,
                                changes=changes, version=version)


def _complete(root: pathlib.Path, digest: str) -> bool:
    try:
        meta = json.loads((root / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("params_hash") == digest and meta.get("complete") is True


def _temps_only(folder: pathlib.Path) -> bool:
    """Whether a folder holds nothing but the temporaries of killed writers (or nothing)."""
    return all(atomic.is_temp_name(p.name) for p in folder.iterdir())


def _describe(meta: dict) -> str:
    """The parameters a meta.json names, for an error message."""
    keys = ("world", "sensor", "seed", "runs", "scans_per_run", "layout", "generator_version", "revisit_changes")
    return ", ".join(f"{k}={meta[k]}" for k in keys if k in meta) or "unreadable meta.json"


def _generate_locked(root: pathlib.Path, *, world, seed, route_length, layout, runs, scans_per_run, sensor, config,
                     writer, digest, extra, overwrite, progress, changes, version) -> pathlib.Path:
    meta_path = root / "meta.json"
    if root.is_dir():
        for d in [root, *(q for q in root.rglob("*") if q.is_dir())]:
            atomic.remove_stale_temps(d)  # half-written files of a killed generator
    if meta_path.exists():
        try:
            old = json.loads(meta_path.read_text())
        except ValueError:
            old = {}  # written atomically, so only a damaged disk gets here: regenerate
        if old.get("params_hash") == digest and old.get("complete"):
            return root
        if old.get("params_hash") != digest:
            if not overwrite:
                was = _describe(old) + ("" if "revisit_changes" in old else ", revisit_changes=v1")
                want = (f"world={world}, sensor={sensor.name}, seed={seed}, runs={runs}, scans_per_run={scans_per_run}, "
                        f"layout={layout}, generator_version={version}, revisit_changes={changes.name}")
                raise FileExistsError(
                    f"{root} holds a synthetic dataset made with other parameters (params_hash "
                    f"{old.get('params_hash')}: {was}; wanted {digest}: {want}). To keep it, write the new one "
                    f"to another --out folder, or ask for the same parameters (a dataset of generator version 1 "
                    f"is revisit_changes='v1', --revisit-changes v1); to replace it, pass overwrite=True "
                    f"(--overwrite)")
            shutil.rmtree(root)
    elif root.exists() and not _temps_only(root):
        if not overwrite:
            raise FileExistsError(f"{root} exists, is not empty and has no meta.json; refusing to write into it")
        shutil.rmtree(root)

    w = make_world(world, seed, route_length=route_length, revisit_changes=changes)
    trajectories = make_runs(w, runs, scans_per_run, seed, sensor)
    meta = {"world": world, "sensor": sensor.name, "seed": int(seed), "runs": int(runs),
            "scans_per_run": int(scans_per_run), "test_regions": held_out_regions(w, scans_per_run),
            "params_hash": digest, "layout": layout, "generator_version": version, "complete": False}
    layout_extra = {k: v for k, v in extra.items() if k != "revisit_changes"}
    if layout_extra:
        meta.update(layout_extra, run_names=writer.run_names)
    if changes.groups:
        meta["revisit_changes"] = changes.name
        meta["revisits"] = [_run_record(w, r, run) for r, run in enumerate(trajectories)]
    atomic.write_bytes(meta_path, json.dumps(meta, indent=1).encode())
    base_key = jax.random.key(seed)
    counts = []
    with tqdm(total=runs * scans_per_run, disable=not progress, desc=root.name, unit="scan") as bar:
        for r, run in enumerate(trajectories):
            paths = [writer.scan_path(r, i, run) for i in range(scans_per_run)]
            todo = [i for i, p in enumerate(paths) if not p.exists()]
            bar.update(scans_per_run - len(todo))
            if todo:
                prims, valid = w.primitives_for_run(r)
                caster = ScanCaster(prims, valid, w.terrain_for_run(r), sensor, config, effects=run.sensor,
                                    porosity=revisits.porosity_for_run(w, r, prims))
                run_key = jax.random.fold_in(base_key, r)
                keys = (jax.random.fold_in(run_key, i) for i in todo)
                for i, scan in zip(todo, caster.cast_many((run.poses[i] for i in todo), keys)):
                    writer.write_scan(paths[i], scan)
                    bar.update(1)
                    faults.point("generate:scan")
            writer.finish_run(r, run)
            faults.point("generate:run")
            counts.extend(writer.count_points(p) for p in paths)
    writer.finish(meta["test_regions"])
    counts = np.asarray(counts)
    # Scans are renamed into place without an fsync each; one sync makes them durable before
    # meta.json says the dataset is complete.
    os.sync()
    meta["complete"] = True
    meta["points_per_scan"] = {"mean": float(counts.mean()), "min": int(counts.min()), "max": int(counts.max())}
    atomic.write_bytes(meta_path, json.dumps(meta, indent=1).encode())
    return root


def _run_record(world, r: int, run) -> dict:
    """What run `r` changed, for meta.json: its sensor's offsets and the scene's changed counts."""
    from geoadapt_jax.data.synthetic.primitives import CLUTTER, FERN, PEDESTRIAN, TRAFFIC, TREE_NEW

    prims, valid = world.primitives_for_run(r)
    base = world.primitives.count
    e = run.sensor
    return {"mount_offset_m": round(e.mount_offset, 6), "tilt_deg": [round(v, 6) for v in e.tilt_deg],
            "range_noise_scale": round(e.range_noise_scale, 6), "extra_dropout": round(e.extra_dropout, 6),
            "lateral_offset_m": {"mean": round(float(np.mean(run.offset)), 4),
                                 "min": round(float(np.min(run.offset)), 4), "max": round(float(np.max(run.offset)), 4)},
            "absent_base_primitives": int(np.sum(~valid[:base])),
            "added": {name: int(np.sum(valid[base:] & (prims.change[base:] == c)))
                      for name, c in (("saplings", TREE_NEW), ("traffic", TRAFFIC), ("pedestrians", PEDESTRIAN),
                                      ("branches", CLUTTER), ("ferns", FERN))}}


def generate_demo(out: str | pathlib.Path, *, seed: int = 0, progress: bool = True,
                  revisit_changes: str | RevisitChanges | None = None) -> dict[str, pathlib.Path]:
    """The embedded default: urban HDL-64E source (4 x 500 scans) and forest VLP-16 target (4 x 500).

    revisit_changes: as in `generate_dataset` ("realistic" by default; "v1" for version 1's).
    Returns {"source": path, "target": path}.
    """
    return {role: generate_dataset(w, s, r, n, seed, out, progress=progress, revisit_changes=revisit_changes)
            for role, (w, s, r, n) in DEMO.items()}
