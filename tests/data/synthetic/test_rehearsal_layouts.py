"""Simulated datasets in every real layout, read back only through the real loaders.

Each test writes a small dataset with `generate_dataset(..., layout=L)` and opens it with the
loader the experiment configs use (load_kitti, load_mulran, load_nclt, load_alita,
load_wild_places) with default arguments; then checks run names, counts, clocks and splits
against the simulator's own runs, and that the loader's poses move every scan onto the
simulated geometry (a float64 residual to the primitives and terrain). Each has a failing
control: the same scans under poses missing the layout's frame change do not land.
"""

import functools
import hashlib
import json
import logging
import pathlib

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geoadapt_jax import io
from geoadapt_jax.data import load_alita, load_kitti, load_mulran, load_nclt, load_synthetic, load_wild_places
from geoadapt_jax.data.dataset import DatasetNotFoundError
from geoadapt_jax.data.synthetic import generate_dataset, generate_demo, held_out_regions, make_runs, make_world
from geoadapt_jax.data.synthetic import layouts

SEED, SCANS, ROUTE = 5, 6, 150.0
LANDED = 3e-3  # metres, 99.5th percentile residual of a landed scan (noise-free sensor, float32 points)
NCLT_LANDED = 6e-3  # 5 mm quantisation: up to sqrt(3) * 2.5 mm off the surface
MISSED = 0.3  # metres, median residual that a scan under a wrong pose must exceed


@pytest.fixture(scope="module")
def gen(tmp_path_factory, tiny_sensor, tiny_config):
    """generate_dataset with the tiny sensor and cast config, in a fresh folder per call."""

    def run(world, runs, layout, scans=SCANS, **kw):
        out = tmp_path_factory.mktemp(layout)
        return generate_dataset(world, tiny_sensor, runs, scans, SEED, out, layout=layout, config=tiny_config,
                                route_length=ROUTE, progress=False, **kw)

    return run


@functools.lru_cache(maxsize=None)
def _world(name):
    return make_world(name, SEED, route_length=ROUTE)


def _sim_runs(name, runs, sensor, scans=SCANS):
    return make_runs(_world(name), runs, scans, SEED, sensor)


def _residual(world, run, xyz, surface_residual):
    """[n] float64 metres from each world point to the nearest surface of the run (primitives, its ground)."""
    prims, valid = world.primitives_for_run(run)
    keep = np.flatnonzero(valid)
    # Only primitives whose bounding sphere holds a point can have it on their surface.
    near = cKDTree(xyz).query_ball_point(prims.center[keep], prims.bounding_radius()[keep] + 0.01)
    pj = np.repeat(np.arange(len(keep)), [len(v) for v in near])
    pi = np.fromiter((i for v in near for i in v), np.int64, count=len(pj))
    res = np.full(len(xyz), np.inf)
    np.minimum.at(res, pi, surface_residual(prims, keep[pj], xyz[pi]))
    return np.minimum(res, np.abs(xyz[:, 2] - world.terrain_for_run(run).height(xyz[:, :2])))


def _landing(ds, world, run_of, poses, surface_residual, to_sim=np.eye(4)):
    """Per scan of `ds`: (99.5th percentile, median) residual of its points under `poses` [S, 4, 4].

    run_of: [S] simulator run of each scan; to_sim: T_sim-world_dataset-world.
    """
    out = []
    for i in range(len(ds)):
        T = to_sim @ poses[i]
        xyz = ds.load(i)[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        res = _residual(world, int(run_of[i]), xyz, surface_residual)
        out.append((np.percentile(res, 99.5), np.median(res)))
    return np.asarray(out)


def _monotone_per_run(ds):
    return all(np.all(np.diff(ds.timestamps[ds.sequence == k]) > 0) for k in range(len(ds.names)))


def _digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_kitti_layout(gen, tiny_sensor, surface_residual):
    root = gen("urban", 2, "kitti")
    ds = load_kitti(root)
    sim = _sim_runs("urban", 2, tiny_sensor)
    assert ds.names == ("00", "01") and len(ds) == 2 * SCANS
    assert ds.meta["missing_sequences"] == [f"{i:02d}" for i in range(2, 11)]
    assert _monotone_per_run(ds) and ds.splits["train"].tolist() == list(range(2 * SCANS))
    np.testing.assert_allclose(ds.timestamps, np.concatenate([r.timestamps - r.timestamps[0] for r in sim]), atol=1e-5)
    land = _landing(ds, _world("urban"), ds.sequence, ds.poses, surface_residual)
    assert land[:, 0].max() < LANDED, land
    # Control: the cam0 poses of poses.txt without calib.txt's Tr.
    rows = np.concatenate([np.loadtxt(root / "sequences" / s / "poses.txt") for s in ds.names])
    cam0 = np.tile(np.eye(4), (len(rows), 1, 1))
    cam0[:, :3, :] = rows.reshape(-1, 3, 4)
    assert np.median(_landing(ds, _world("urban"), ds.sequence, cam0, surface_residual)[:, 1]) > MISSED


def test_mulran_layout_and_resume(gen, tiny_sensor, tiny_config, surface_residual):
    root = gen("urban", 2, "mulran")
    ds = load_mulran(root)
    sim = _sim_runs("urban", 2, tiny_sensor)
    assert ds.names == ("DCC/01", "DCC/02") and len(ds) == 2 * SCANS
    assert ds.meta["missing_sequences"] == ["Riverside/01", "Riverside/03"] and ds.meta["dropped_without_pose"] == 0
    assert _monotone_per_run(ds)
    np.testing.assert_allclose(ds.timestamps, np.concatenate([r.timestamps for r in sim]), atol=1e-6)
    stamps = [int(pathlib.Path(p).stem) for p in ds.paths]  # integer nanoseconds since the epoch
    assert min(stamps) > 1.5e18 and all(pathlib.Path(p).parent.name == "Ouster" for p in ds.paths)
    csv = root / "DCC" / "01" / "global_pose.csv"
    rows = [ln.split(",") for ln in csv.read_text().splitlines()]
    assert all(len(r) == 13 for r in rows) and rows[0][0].isdigit()  # no header
    offsets_ms = (np.array([int(r[0]) for r in rows]) - np.array(stamps[:SCANS])) * 1e-6
    assert np.all(offsets_ms != 0) and np.all(np.abs(offsets_ms) <= 5)  # associated, not equal
    land = _landing(ds, _world("urban"), ds.sequence, ds.poses, surface_residual)
    assert land[:, 0].max() < LANDED, land
    # Control: the base poses of global_pose.csv without the base-to-lidar extrinsic.
    base = np.concatenate([io.read_mulran_poses(root / s / "global_pose.csv")[1] for s in ds.names])
    assert np.median(_landing(ds, _world("urban"), ds.sequence, base, surface_residual)[:, 1]) > MISSED
    # Resume: a lost scan is cast again, to the same bytes; the rest is left alone.
    before = _digest(root)
    victim, kept = pathlib.Path(ds.paths[SCANS + 2]), pathlib.Path(ds.paths[0])
    mtime = kept.stat().st_mtime_ns
    victim.unlink()
    meta = json.loads((root / "meta.json").read_text())
    assert meta["run_names"] == ["DCC/01", "DCC/02"] and meta["layout"] == "mulran"
    (root / "meta.json").write_text(json.dumps(dict(meta, complete=False)))
    generate_dataset("urban", tiny_sensor, 2, SCANS, SEED, root.parent, layout="mulran", config=tiny_config,
                     route_length=ROUTE, progress=False)
    assert _digest(root) == before and kept.stat().st_mtime_ns == mtime
    assert not list(root.rglob(".*.tmp"))
    assert layouts.mulran_run_names(7) == ["DCC/01", "DCC/02", "Riverside/01", "Riverside/03", "DCC/03",
                                           "Riverside/02", "DCC/04"]


def test_nclt_layout(gen, tiny_sensor, surface_residual, caplog):
    root = gen("campus", 4, "nclt")
    with caplog.at_level(logging.WARNING, logger="geoadapt_jax.io"):
        ds = load_nclt(root)
    assert sum("non-finite" in r.getMessage() for r in caplog.records) == 4  # the leading NaN rows
    sim = _sim_runs("campus", 4, tiny_sensor)
    assert ds.names == ("2012-01-08", "2012-01-15", "2012-11-04", "2012-11-16") and len(ds) == 4 * SCANS
    assert ds.meta["missing_dates"] == ["2012-11-17", "2012-12-01", "2013-02-23", "2013-04-05"]
    assert ds.meta["dropped_without_pose"] == 0 and _monotone_per_run(ds)
    k = np.arange(4 * SCANS)
    assert ds.splits["train"].tolist() == k[: 2 * SCANS].tolist()
    assert ds.splits["database"].tolist() == k[2 * SCANS: 3 * SCANS].tolist()
    assert ds.splits["query"].tolist() == k[3 * SCANS:].tolist()
    np.testing.assert_allclose(ds.timestamps, np.concatenate([r.timestamps for r in sim]), atol=1e-6)
    assert min(int(pathlib.Path(p).stem) for p in ds.paths) > 1.5e15  # microseconds
    # Velodyne frame z down: the ground lies at positive z; laser ids are beam indices.
    raw = np.fromfile(ds.paths[0], [("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
    assert np.median(ds.load(0)[:, 2]) > 0 and set(np.unique(raw["l"])) <= set(range(tiny_sensor.beams))
    gt = np.loadtxt(root / "ground_truth" / "groundtruth_2012-01-08.csv", delimiter=",")
    assert np.isnan(gt[:3, 1:]).all() and np.isfinite(gt[3:]).all()
    assert np.abs(gt[3:, 4:6]).max() < np.deg2rad(5)  # the body stays about level (NED, z down)
    to_sim = np.linalg.inv(layouts.NCLT_T_NED_WORLD)
    land = _landing(ds, _world("campus"), ds.sequence, ds.poses, surface_residual, to_sim)
    assert land[:, 0].max() < NCLT_LANDED, land
    # Control: the body poses of the ground truth, without the body-to-Velodyne calibration.
    body = np.concatenate([io.read_nclt_poses(root / "ground_truth" / f"groundtruth_{d}.csv")[1] for d in ds.names])
    assert np.median(_landing(ds, _world("campus"), ds.sequence, body, surface_residual, to_sim)[:, 1]) > MISSED


def test_alita_layout(gen, tiny_sensor, surface_residual, tmp_path):
    root = gen("urban", 3, "alita")
    ds = load_alita(root)
    sim = _sim_runs("urban", 3, tiny_sensor)
    assert ds.names == ("TRAIN/00", "DATABASE/val_5", "QUERY/val_5") and len(ds) == 3 * SCANS
    k = np.arange(3 * SCANS)
    assert ds.splits["train"].tolist() == k[:SCANS].tolist()
    assert ds.splits["database"].tolist() == k[SCANS: 2 * SCANS].tolist()
    assert ds.splits["query"].tolist() == k[2 * SCANS:].tolist()
    assert _monotone_per_run(ds) and ds.meta["eval_radius"] == 5.0
    np.testing.assert_allclose(ds.timestamps, np.concatenate([r.timestamps for r in sim]), atol=1e-6)
    land = _landing(ds, _world("urban"), ds.sequence, ds.poses, surface_residual)
    assert land[:, 0].max() < LANDED, land
    # Control: the pose files' angles composed in the other order (R = Rx(yaw) Ry(pitch) Rz(roll)).
    wrong = []
    for p in ds.paths:
        v = np.load(pathlib.Path(p).with_suffix(".npy"))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rotation.from_euler("zyx", v[3:6]).as_matrix(), v[:3]
        wrong.append(T)
    assert np.median(_landing(ds, _world("urban"), ds.sequence, np.stack(wrong), surface_residual)[:, 1]) > MISSED
    with pytest.raises(ValueError, match="at least 3 runs"):
        generate_dataset("urban", tiny_sensor, 2, SCANS, SEED, tmp_path, layout="alita")
    assert not any(tmp_path.iterdir())  # refused before writing anything


@pytest.mark.parametrize("env,layout,version", [("Karawatha", "wild_places", "v2"), ("Venman", "wild_places_v3", "v3")])
def test_wild_places_layout(gen, tiny_sensor, surface_residual, env, layout, version):
    scans = 14
    root = gen("forest", 2, layout, scans=scans, env=env)
    ds = load_wild_places(root, env)
    sim = _sim_runs("forest", 2, tiny_sensor, scans)
    names = ("01", "02") if version == "v2" else (f"{env[0]}-01", f"{env[0]}-02")
    assert ds.names == names and ds.meta["version"] == version and len(ds) == 2 * scans
    assert ds.meta["dropped_without_pose"] == 0 and _monotone_per_run(ds)
    np.testing.assert_allclose(ds.timestamps, np.concatenate([r.timestamps for r in sim]), atol=1e-6)
    regions = np.asarray(held_out_regions(_world("forest"), scans))
    np.testing.assert_allclose(ds.meta["test_regions"], regions)
    pos = np.concatenate([r.poses[:, :2, 3] for r in sim])  # the simulator's positions, not the loader's
    inside = np.any(np.linalg.norm(pos[:, None] - regions[None, :, :2], axis=-1) <= regions[:, 2], axis=1)
    assert 0 < inside.sum() < len(ds)
    assert ds.splits["query"].tolist() == np.flatnonzero(inside).tolist()
    assert ds.splits["train"].tolist() == np.flatnonzero(~inside).tolist() and len(ds.eval_pairs()) == 2
    land = _landing(ds, _world("forest"), ds.sequence, ds.poses, surface_residual)
    assert land[:, 0].max() < LANDED, land
    # Control: the CSV's quaternions read scalar-first.
    csv = "poses_aligned.csv" if version == "v2" else "submap_poses.csv"
    base = root / env if version == "v2" else root
    rows = np.concatenate([np.loadtxt(base / n / csv, delimiter=",", skiprows=1) for n in names])
    wrong = np.tile(np.eye(4), (len(rows), 1, 1))
    wrong[:, :3, :3] = Rotation.from_quat(rows[:, [5, 6, 7, 4]]).as_matrix()
    wrong[:, :3, 3] = rows[:, 1:4]
    assert np.median(_landing(ds, _world("forest"), ds.sequence, wrong, surface_residual)[:, 1]) > MISSED
    np.testing.assert_allclose(json.loads((base / "test_regions.json").read_text()), regions)  # where the loader looks
    assert load_synthetic(root).names == names  # meta.json names the environment and version


def test_cli_writes_the_mulran_layout(monkeypatch, tmp_path, capsys, caplog, tiny_sensor, tiny_config):
    from geoadapt_jax.data.synthetic import __main__ as cli
    from geoadapt_jax.data.synthetic import sensors

    monkeypatch.setitem(sensors.SENSORS, tiny_sensor.name, tiny_sensor)
    monkeypatch.setattr(cli, "generate_dataset",
                        functools.partial(generate_dataset, config=tiny_config, route_length=ROUTE))
    argv = ["--world", "urban", "--sensor", tiny_sensor.name, "--layout", "mulran", "--runs", "2",
            "--scans-per-run", "3", "--seed", str(SEED), "--out", str(tmp_path), "--quiet"]
    with caplog.at_level(logging.WARNING):
        assert cli.main(argv) == 0
    root = pathlib.Path(capsys.readouterr().out.strip())
    assert root == tmp_path / f"urban_{tiny_sensor.name}"
    assert any("recorded with os1_64" in r.getMessage() for r in caplog.records)  # not MulRan's sensor
    ds = load_mulran(root)
    assert ds.names == ("DCC/01", "DCC/02") and len(ds) == 6
    with pytest.raises(DatasetNotFoundError, match="load_mulran"):
        load_synthetic(root)
    for bad, message in ((["--layout", "nclt", "--runs", "2"], "needs 3 to 8 runs"),
                         (["--layout", "mulran", "--env", "venman"], "wild_places layout only")):
        with pytest.raises(SystemExit):
            cli.main(["--world", "urban", "--sensor", "vlp16", "--out", str(tmp_path / "bad")] + bad)
        assert message in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_demo_datasets_keep_their_hashes(tmp_path):
    # Folders of the demo written before the other layouts existed (generator version 1) are still
    # complete: no casting. The version-1 worlds are revisit_changes="v1" since generator version 2.
    for name, digest in (("urban_hdl64", "48f953c9431060ba"), ("forest_vlp16", "298d6afbc45016a2")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "meta.json").write_text(json.dumps({"params_hash": digest, "complete": True}))
    assert generate_demo(tmp_path, progress=False, revisit_changes="v1") == {"source": tmp_path / "urban_hdl64",
                                                       "target": tmp_path / "forest_vlp16"}
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["forest_vlp16", "meta.json", "meta.json", "urban_hdl64"]
