"""Datasets on disk: the io readers load what was written, scans moved by their poses land on the
world geometry, the same seed gives the same bytes, and generation skips / resumes / refuses."""

import hashlib
import json
import pathlib

import numpy as np
import pytest

from geoadapt_jax.data.synthetic import generate_dataset, make_runs, make_world

io = pytest.importorskip("geoadapt_jax.io", reason="geoadapt_jax.io (the readers) is not available yet")

RUNS, SCANS, SEED, ROUTE = 2, 5, 11, 150.0


def _digest(root: pathlib.Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def datasets(tmp_path_factory, tiny_sensor, tiny_config):
    out = tmp_path_factory.mktemp("synthetic")
    paths = {w: generate_dataset(w, tiny_sensor, RUNS, SCANS, SEED, out, config=tiny_config, route_length=ROUTE,
                                 progress=False)
             for w in ("urban", "forest")}
    return out, paths


def _on_geometry(world, run, points_world):
    """Per point: min residual over the run's primitives and its ground (float64 oracle)."""
    prims, valid = world.primitives_for_run(run)
    keep = np.flatnonzero(valid)
    bound = prims.bounding_radius()[keep]
    # Only primitives whose bounding sphere holds the point can have it on their surface.
    near = np.linalg.norm(points_world[:, None, :2] - prims.center[keep, None, :2].swapaxes(0, 1), axis=-1)
    pi, pj = np.nonzero(near <= bound[None] + 0.01)
    idx = keep[pj]
    u = np.einsum("nji,nj->ni", prims.rot[idx], points_world[pi] - prims.center[idx]) / prims.half[idx]
    box = np.abs(u).max(-1)
    cyl = np.maximum(np.hypot(u[:, 0], u[:, 1]), np.abs(u[:, 2]))
    ell = np.linalg.norm(u, axis=-1)
    kind = prims.kind[idx]
    norm = np.where(kind == 0, box, np.where(kind == 1, cyl, ell))
    res = np.full(len(points_world), np.inf)
    np.minimum.at(res, pi, np.abs(norm - 1.0) * prims.half[idx].min(1))
    ground = np.abs(points_world[:, 2] - world.terrain_for_run(run).height(points_world[:, :2]))
    return np.minimum(res, ground)


def test_readers_load_what_was_written_and_scans_land_on_the_world(datasets, tiny_sensor):
    _, paths = datasets
    for name, root in paths.items():
        meta = json.loads((root / "meta.json").read_text())
        assert meta["complete"] and meta["world"] == name and meta["sensor"] == tiny_sensor.name
        assert set(meta) >= {"world", "sensor", "seed", "runs", "scans_per_run", "test_regions", "params_hash"}
        assert len(meta["test_regions"]) == 3 and all(len(r) == 3 for r in meta["test_regions"])
        world = make_world(name, SEED, route_length=ROUTE)
        runs = make_runs(world, RUNS, SCANS, SEED, tiny_sensor)
        for r, run in enumerate(runs):
            if name == "urban":
                seq = root / "sequences" / f"{r:02d}"
                poses = io.read_kitti_poses(seq / "poses.txt", seq / "calib.txt")
                times = io.read_kitti_times(seq / "times.txt")
                np.testing.assert_allclose(times, run.timestamps - run.timestamps[0], rtol=1e-6, atol=1e-6)
                scans = [io.read_kitti_bin(seq / "velodyne" / f"{i:06d}.bin") for i in range(SCANS)]
                cam_only = np.loadtxt(seq / "poses.txt").reshape(-1, 3, 4)  # control: Tr left out
            else:
                rdir = root / "Forest" / f"{r + 1:02d}"
                stamps, poses = io.read_wild_places_poses(rdir / "poses_aligned.csv")
                np.testing.assert_allclose(stamps, run.timestamps, atol=1e-6)
                files = sorted((rdir / "Clouds_downsampled").glob("*.pcd"))
                assert [float(f.stem) for f in files] == pytest.approx(list(stamps), abs=1e-6)
                scans = [io.read_pcd(f) for f in files]
                cam_only = None
            np.testing.assert_allclose(poses, run.poses, atol=1e-6)
            for pose, pts in zip(poses, scans):
                assert pts.dtype == np.float32 and pts.shape[1] == 4 and len(pts) > 200
                assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))
                world_pts = pts[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
                res = _on_geometry(world, r, world_pts)
                assert np.percentile(res, 99.5) < 3e-3, (name, np.percentile(res, 99.5))
            if cam_only is not None:  # the cam0 poses without Tr put the points off the world
                wrong = scans[0][:, :3].astype(np.float64) @ cam_only[0, :, :3].T + cam_only[0, :, 3]
                assert np.median(_on_geometry(world, r, wrong)) > 0.05


def test_same_seed_same_bytes_and_resume(datasets, tmp_path, tiny_sensor, tiny_config):
    out, paths = datasets
    root = paths["forest"]
    before = _digest(root)
    again = generate_dataset("forest", tiny_sensor, RUNS, SCANS, SEED, tmp_path, config=tiny_config, route_length=ROUTE, progress=False)
    assert _digest(again) == before
    # Resume: drop two scans and mark the dataset incomplete; only those are cast again.
    victims = sorted((again / "Forest" / "02" / "Clouds_downsampled").glob("*.pcd"))[1:3]
    for v in victims:
        v.unlink()
    meta = json.loads((again / "meta.json").read_text())
    meta["complete"] = False
    (again / "meta.json").write_text(json.dumps(meta))
    keep = sorted((again / "Forest" / "01" / "Clouds_downsampled").glob("*.pcd"))[0]
    mtime = keep.stat().st_mtime_ns
    generate_dataset("forest", tiny_sensor, RUNS, SCANS, SEED, tmp_path, config=tiny_config, route_length=ROUTE, progress=False)
    assert _digest(again) == before
    assert keep.stat().st_mtime_ns == mtime
    # A complete dataset with the same parameters is skipped outright.
    generate_dataset("forest", tiny_sensor, RUNS, SCANS, SEED, tmp_path, config=tiny_config, route_length=ROUTE, progress=False)
    assert keep.stat().st_mtime_ns == mtime
    # Another seed gives other bytes, and may not silently overwrite.
    with pytest.raises(FileExistsError, match="other parameters"):
        generate_dataset("forest", tiny_sensor, RUNS, SCANS, SEED + 1, tmp_path, config=tiny_config, route_length=ROUTE, progress=False)
    other = generate_dataset("forest", tiny_sensor, RUNS, SCANS, SEED + 1, tmp_path, config=tiny_config,
                             route_length=ROUTE, progress=False, overwrite=True)
    assert _digest(other) != before
    assert not list(tmp_path.rglob(".*.tmp"))  # no temporaries left behind


def test_bad_dataset_requests(tmp_path, tiny_sensor):
    with pytest.raises(ValueError, match="unknown world"):
        generate_dataset("moon", tiny_sensor, 1, 5, 0, tmp_path)
    with pytest.raises(ValueError, match="unknown layout"):
        generate_dataset("urban", tiny_sensor, 1, 5, 0, tmp_path, layout="nuscenes")
    (tmp_path / f"urban_{tiny_sensor.name}").mkdir()
    (tmp_path / f"urban_{tiny_sensor.name}" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="no meta.json"):
        generate_dataset("urban", tiny_sensor, 1, 5, 0, tmp_path)
