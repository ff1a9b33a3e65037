"""Every dataset layout, written small by the tests themselves (plus the real KITTI files).

The fixtures are written with plain numpy here (not with geoadapt_jax.io's writers) so that the
readers and adapters are checked against an independent description of each format.
"""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoadapt_jax.data import (
    DatasetNotFoundError,
    load_alita,
    load_folder,
    load_kitti,
    load_mulran,
    load_nclt,
    load_synthetic,
    load_wild_places,
)

RNG = np.random.default_rng(0)


def _T(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _bin(path, n=64):
    path.parent.mkdir(parents=True, exist_ok=True)
    pts = RNG.normal(0, 10, (n, 4)).astype("<f4")
    pts.tofile(path)
    return pts


def _pcd(path, pts):
    path.parent.mkdir(parents=True, exist_ok=True)
    pts = np.asarray(pts, "<f4")
    k = pts.shape[1]
    names = "x y z intensity".split()[:k]
    head = (
        f"VERSION 0.7\nFIELDS {' '.join(names)}\nSIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\n"
        f"COUNT {' '.join(['1'] * k)}\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\nDATA binary\n"
    )
    path.write_bytes(head.encode() + pts.tobytes())


def _quat_rows(ts, poses):
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # scalar-last
    return np.concatenate([ts[:, None], poses[:, :3, 3], q], axis=1)


# ------------------------------------------------------------------------------------ KITTI
TR = _T([0.01, -1.2, 1.2], [0.27, -0.08, -0.01])


def _kitti(root, seq, frames, pose_in_poses_dir=False, times=True):
    d = root / "sequences" / seq
    for f in frames:
        _bin(d / "velodyne" / f"{f:06d}.bin")
    n = max(frames) + 1
    cam = np.stack([_T([0, 0.1 * i, 0], [i * 2.0, 0, i * 0.5]) for i in range(n)])
    pose_file = root / "poses" / f"{seq}.txt" if pose_in_poses_dir else d / "poses.txt"
    pose_file.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(pose_file, cam[:, :3, :].reshape(n, 12))
    (d / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(f"{v:.17g}" for v in TR[:3].ravel()) + "\n")
    if times:
        np.savetxt(d / "times.txt", np.arange(n) * 0.1037)
    return cam @ TR  # T_world_velo, the oracle


def test_kitti_layouts(tmp_path):
    p00 = _kitti(tmp_path, "00", [0, 1, 2, 5])
    p01 = _kitti(tmp_path, "01", [0, 1, 2], pose_in_poses_dir=True, times=False)
    ds = load_kitti(tmp_path, sequences=["00", 1])
    assert len(ds) == 7 and ds.names == ("00", "01") and ds.sequence.tolist() == [0, 0, 0, 0, 1, 1, 1]
    np.testing.assert_allclose(ds.poses[:4], p00[[0, 1, 2, 5]], atol=1e-9)
    np.testing.assert_allclose(ds.poses[4:], p01, atol=1e-9)
    np.testing.assert_allclose(ds.timestamps[:4], np.array([0, 1, 2, 5]) * 0.1037)
    np.testing.assert_allclose(ds.timestamps[4:], [0.0, 0.1, 0.2])  # no times.txt: 10 Hz
    assert ds.paths[3].endswith("000005.bin") and ds.load(3).shape == (64, 4)
    assert ds.splits["train"].tolist() == list(range(7))
    dflt = load_kitti(tmp_path)  # the sequences of 00..10 that are present
    assert dflt.names == ("00", "01") and len(dflt) == 7
    assert dflt.meta["missing_sequences"] == [f"{i:02d}" for i in range(2, 11)]


def test_kitti_errors(tmp_path):
    with pytest.raises(DatasetNotFoundError) as e:
        load_kitti(tmp_path / "nowhere")
    msg = str(e.value)
    assert "nowhere/sequences/00/velodyne" in msg and "Expected layout" in msg and "KITTI Vision Benchmark" in msg
    _kitti(tmp_path, "00", [0, 1])
    (tmp_path / "sequences" / "01" / "velodyne").mkdir(parents=True)
    _bin(tmp_path / "sequences" / "01" / "velodyne" / "000000.bin")
    with pytest.raises(DatasetNotFoundError, match="have no poses while others do"):
        load_kitti(tmp_path, ["00", "01"])
    _bin(tmp_path / "sequences" / "00" / "velodyne" / "scan_a.bin")
    with pytest.raises(DatasetNotFoundError, match="frame numbers"):
        load_kitti(tmp_path, ["00"])


def test_real_kitti_sequence_00(real_data):
    ds = load_kitti(real_data / "kitti", sequences=["00"])
    frames = [int(p[-10:-4]) for p in ds.paths]
    assert frames == [0, 20, 30, 94, 95, 198, 199]
    np.testing.assert_allclose(ds.timestamps, np.array(frames) * 0.1)
    pos = ds.positions()
    d = lambda a, b: np.linalg.norm(pos[frames.index(a)] - pos[frames.index(b)])  # noqa: E731
    assert d(94, 95) == pytest.approx(0.5, abs=0.1) and d(0, 20) == pytest.approx(17.3, abs=0.2)
    assert d(0, 199) == pytest.approx(104.2, abs=0.3)
    assert ds.load(0).shape == (124668, 4)


# ----------------------------------------------------------------------------------- MulRan
def _mulran_extrinsic():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    T[:3, 3] = [1.7042, -0.0210, 1.8047]
    return T


def test_mulran(tmp_path):
    base = np.stack([_T([0, 0, 0.05 * i], [3.0 * i, 1.0, 0]) for i in range(6)])
    pose_ns = 1_566_000_000_000_000_000 + np.arange(6, dtype=np.int64) * 100_000_000
    for seq_dir, scan_dir in ((tmp_path / "DCC" / "01", "Ouster"), (tmp_path / "Riverside" / "Riverside_01", "sensor_data/Ouster")):
        seq_dir.mkdir(parents=True)
        with open(seq_dir / "global_pose.csv", "w") as f:
            for t, T in zip(pose_ns, base):
                f.write(f"{t}," + ",".join(f"{v:.17g}" for v in T[:3].ravel()) + "\n")
        for k in (0, 2, 4):
            _bin(seq_dir / scan_dir / f"{pose_ns[k] + 3_000_000}.bin")  # 3 ms after its pose
        _bin(seq_dir / scan_dir / f"{pose_ns[-1] + 5_000_000_000}.bin")  # 5 s past the last pose
    ds = load_mulran(tmp_path, sequences=("DCC/01", "Riverside/01"))
    assert len(ds) == 6 and ds.meta["dropped_without_pose"] == 2
    expect = base[[0, 2, 4]] @ _mulran_extrinsic()
    np.testing.assert_allclose(ds.poses[:3], expect, atol=1e-6)
    np.testing.assert_allclose(ds.poses[3:], expect, atol=1e-6)
    np.testing.assert_allclose(ds.timestamps[1] - ds.timestamps[0], 0.2, atol=1e-6)
    with pytest.raises(DatasetNotFoundError, match="MulRan dataset"):
        load_mulran(tmp_path, sequences=("DCC/02",))
    dflt = load_mulran(tmp_path)  # the standard sequences that are present
    assert dflt.names == ("DCC/01", "Riverside/01") and dflt.meta["missing_sequences"] == ["DCC/02", "Riverside/03"]
    np.testing.assert_allclose(dflt.poses, ds.poses)
    with pytest.raises(DatasetNotFoundError, match="none of the standard sequences"):
        load_mulran(tmp_path / "DCC")


# ------------------------------------------------------------------------------------- NCLT
def _nclt_scan(path, xyz):
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = np.zeros(len(xyz), dtype=[("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
    raw = np.round((np.asarray(xyz) + 100.0) / 0.005).astype(np.uint16)
    rec["x"], rec["y"], rec["z"], rec["i"] = raw[:, 0], raw[:, 1], raw[:, 2], 7
    rec.tofile(path)


def test_nclt(tmp_path):
    dates = ("2012-01-08", "2012-11-04", "2012-11-16")
    for k, date in enumerate(dates):
        ut = 1_326_000_000_000_000 + k * 10**9 + np.arange(5) * 100_000
        gt = np.column_stack([ut, np.arange(5) * 2.0, np.full(5, k), np.zeros(5), np.zeros(5), np.zeros(5), np.full(5, 0.3)])
        gt_dir = tmp_path / ("ground_truth" if k == 0 else date)
        gt_dir.mkdir(parents=True, exist_ok=True)
        np.savetxt(gt_dir / f"groundtruth_{date}.csv", np.vstack([[np.nan] * 7, gt]), delimiter=",", fmt="%.17g")
        for u in ut[[1, 3]]:
            _nclt_scan(tmp_path / date / "velodyne_sync" / f"{u + 2000}.bin", [[1.0, 2.0, -1.5], [10.0, -5.0, 0.25]])
    ds = load_nclt(tmp_path, train=dates[:1], eval=dates[1:])
    assert len(ds) == 6 and ds.names == dates
    assert ds.splits["train"].tolist() == [0, 1] and ds.splits["database"].tolist() == [2, 3]
    assert ds.splits["query"].tolist() == [4, 5] and ds.splits["eval"].tolist() == [2, 3, 4, 5]
    # Poses are the Velodyne's: the body's ground truth composed with NCLT's published
    # body-to-Velodyne calibration (x, y, z m; roll, pitch, yaw deg; R = Rz Ry Rx).
    body_velo = np.eye(4)
    body_velo[:3, :3] = Rotation.from_euler("xyz", [0.807, 0.166, -90.703], degrees=True).as_matrix()
    body_velo[:3, 3] = [0.002, -0.004, -0.957]
    body = np.eye(4)
    body[:3, :3] = Rotation.from_euler("z", 0.3).as_matrix()
    for j, (x, y) in enumerate([[2, 0], [6, 0], [2, 1], [6, 1], [2, 2], [6, 2]]):
        body[:3, 3] = [x, y, 0.0]
        np.testing.assert_allclose(ds.poses[j], body @ body_velo, atol=1e-9)
    np.testing.assert_allclose(ds.load(0)[:, :3], [[1.0, 2.0, -1.5], [10.0, -5.0, 0.25]], atol=0.003)
    assert [(p.database_run, p.query_run) for p in ds.eval_pairs()] == [(1, 2)]
    # Default dates: those of the standard lists that are present.
    dflt = load_nclt(tmp_path)
    assert dflt.names == dates and dflt.meta["missing_dates"] == ["2012-01-15", "2012-11-17", "2012-12-01", "2013-02-23", "2013-04-05"]
    assert {k: v.tolist() for k, v in dflt.splits.items()} == {k: v.tolist() for k, v in ds.splits.items()}
    with pytest.raises(DatasetNotFoundError, match="North Campus Long-Term"):
        load_nclt(tmp_path, train=("2012-01-15",))  # a named date that is not there
    for u in (tmp_path / "2012-11-16" / "velodyne_sync").iterdir():
        u.unlink()
    (tmp_path / "2012-11-16" / "velodyne_sync").rmdir()
    with pytest.raises(DatasetNotFoundError, match="only one evaluation date present"):
        load_nclt(tmp_path)  # a database but no query


# ------------------------------------------------------------------------------------ ALITA
def test_alita(tmp_path):
    def write(scan_dir, pose_dir, times):
        out = []
        for k, t in enumerate(times):
            v = np.array([k * 4.0, 1.0, 0.5, 0.1, -0.05, 0.3 * k, t])
            _pcd(scan_dir / f"{k:03d}.pcd", RNG.normal(0, 5, (30, 3)))
            pose_dir.mkdir(parents=True, exist_ok=True)
            np.save(pose_dir / f"{k:03d}.npy", v)
            out.append(v)
        return out

    write(tmp_path / "TRAIN" / "run_b", tmp_path / "TRAIN" / "run_b", [30.0, 10.0, 20.0])  # names out of time order
    write(tmp_path / "TRAIN" / "run_a" / "pcd", tmp_path / "TRAIN" / "run_a" / "poses", [1.0, 2.0])
    db = write(tmp_path / "DATABASE" / "val_5", tmp_path / "DATABASE" / "val_5", [5.0, 6.0])
    write(tmp_path / "QUERY" / "val_5", tmp_path / "QUERY" / "val_5", [7.0])
    ds = load_alita(tmp_path)
    assert ds.names == ("TRAIN/run_a", "TRAIN/run_b", "DATABASE/val_5", "QUERY/val_5")
    assert ds.splits["train"].tolist() == [0, 1, 2, 3, 4]
    assert ds.splits["database"].tolist() == [5, 6] and ds.splits["query"].tolist() == [7]
    np.testing.assert_allclose(ds.timestamps[2:5], [10.0, 20.0, 30.0])
    assert ds.paths[2].endswith("run_b/001.pcd")
    expect = np.eye(4)
    expect[:3, :3] = Rotation.from_euler("xyz", db[1][3:6]).as_matrix()
    expect[:3, 3] = db[1][:3]
    np.testing.assert_allclose(ds.poses[6], expect, atol=1e-9)
    assert ds.meta["eval_radius"] == 5.0 and ds.load(0).shape == (30, 4)
    (tmp_path / "QUERY" / "val_5" / "000.npy").unlink()
    with pytest.raises(DatasetNotFoundError, match="no pose file for scan 000.pcd"):
        load_alita(tmp_path)


# ------------------------------------------------------------------------------ Wild-Places
def _wp_run(run_dir, version, offset, n=10):
    ts = 1_600_000_000.0 + offset + np.arange(n) * 1.5
    poses = np.stack([_T([0, 0, 0.2 * i], [i * 1.0, offset * 0.001, 0]) for i in range(n)])
    for t in ts:
        if version == "v2":
            _pcd(run_dir / "Clouds_downsampled" / f"{t:.6f}.pcd", RNG.normal(0, 5, (20, 4)))
        else:
            _bin(run_dir / "Clouds_downsampled" / f"{t:.6f}.bin", 20)
    header, name = ("timestamp", "poses_aligned.csv") if version == "v2" else ("%time", "submap_poses.csv")
    np.savetxt(run_dir / name, _quat_rows(ts, poses), delimiter=",", header=f"{header},x,y,z,qx,qy,qz,qw", comments="", fmt="%.6f")
    return ts, poses


def test_wild_places_v2_splits_and_pairs(tmp_path):
    _, p1 = _wp_run(tmp_path / "Venman" / "V-01", "v2", 0.0)
    _wp_run(tmp_path / "Venman" / "V-02", "v2", 100.0)
    _wp_run(tmp_path / "Karawatha" / "K-01", "v2", 0.0)
    ds = load_wild_places(tmp_path, "Venman", test_regions=[[5.0, 0.0, 1.2]])
    assert ds.meta["version"] == "v2" and ds.names == ("V-01", "V-02") and len(ds) == 20
    np.testing.assert_allclose(ds.poses[:10], p1, atol=1e-5)
    x = ds.positions()[:, 0]
    np.testing.assert_array_equal(ds.splits["query"], np.flatnonzero(np.hypot(x - 5.0, ds.positions()[:, 1]) <= 1.2))
    assert ds.splits["query"].size == 6 and ds.splits["train"].size == 14 and ds.splits["database"].size == 20
    pairs = ds.eval_pairs()
    assert [(p.database_run, p.query_run) for p in pairs] == [(0, 1), (1, 0)]
    assert set(pairs[0].query) == {14, 15, 16} and set(pairs[0].database) == set(range(10))
    buffered = load_wild_places(tmp_path, "Venman", test_regions=[[5.0, 0.0, 1.2]], train_buffer=1.0)
    assert buffered.splits["train"].size == 10
    none = load_wild_places(tmp_path, "Venman")
    assert "query" not in none.splits and none.meta["test_regions"] is None
    assert load_wild_places(tmp_path, "Karawatha").names == ("K-01",)


def test_wild_places_v3_and_regions_file(tmp_path):
    _wp_run(tmp_path / "V-01", "v3", 0.0)
    _wp_run(tmp_path / "V-02", "v3", 50.0)
    _wp_run(tmp_path / "K-01", "v3", 0.0)
    (tmp_path / "test_regions.json").write_text(json.dumps([[2.0, 0.0, 0.5]]))
    ds = load_wild_places(tmp_path, "Venman")
    assert ds.meta["version"] == "v3" and ds.names == ("V-01", "V-02")
    assert ds.splits["query"].tolist() == [2, 12] and ds.load(0).shape == (20, 4)
    with pytest.raises(DatasetNotFoundError, match="no Venman runs"):
        load_wild_places(tmp_path, "Venman", version="v2")
    (tmp_path / "V-02" / "submap_poses.csv").unlink()
    with pytest.raises(DatasetNotFoundError, match="Wild-Places"):
        load_wild_places(tmp_path, "Venman")


# -------------------------------------------------------------------------------- synthetic
def test_synthetic_layouts(tmp_path):
    forest = tmp_path / "forest_vlp16"
    _wp_run(forest / "Forest" / "00", "v2", 0.0)
    _wp_run(forest / "Forest" / "01", "v2", 30.0)
    (forest / "meta.json").write_text(json.dumps({"world": "forest", "sensor": "vlp16", "seed": 0, "runs": 2, "scans_per_run": 10, "test_regions": [[7.0, 0.0, 1.1]], "params_hash": "x"}))
    ds = load_synthetic(forest)
    assert ds.name == "synthetic_forest_vlp16" and ds.names == ("00", "01")
    assert ds.splits["query"].size == 6 and ds.splits["train"].size == 14 and len(ds.eval_pairs()) == 2
    assert ds.meta["preset"] == "synthetic"
    urban = tmp_path / "urban_hdl64"
    _kitti(urban, "00", [0, 1, 2])
    _kitti(urban, "01", [0, 1])
    (urban / "meta.json").write_text(json.dumps({"world": "urban", "sensor": "hdl64", "test_regions": []}))
    du = load_synthetic(urban)
    assert len(du) == 5 and du.names == ("00", "01") and du.splits["train"].tolist() == list(range(5))
    assert "query" not in du.splits and du.meta["time_window"] == 30.0
    with pytest.raises(DatasetNotFoundError, match=r"datasets found below it: \['forest_vlp16', 'urban_hdl64'\]"):
        load_synthetic(tmp_path)
    (urban / "meta.json").write_text("{not json")
    with pytest.raises(DatasetNotFoundError, match="malformed meta.json"):
        load_synthetic(urban)


# ----------------------------------------------------------------------------------- folder
def test_folder(tmp_path):
    d = tmp_path / "scans"
    d.mkdir()
    t = np.array([100.0, 100.5, 101.0, 101.5])
    for k, ti in enumerate(t):
        np.save(d / f"{ti:.1f}.npy", RNG.normal(0, 3, (10 + k, 3)).astype(np.float32))
    poses = np.stack([_T([0, 0, 0.1 * k], [k, 2 * k, 0]) for k in range(4)])
    np.savetxt(tmp_path / "poses.csv", _quat_rows(t + 0.01, poses), delimiter=",", header="t,x,y,z,qx,qy,qz,qw", comments="")
    ds = load_folder(d, poses=tmp_path / "poses.csv")
    np.testing.assert_allclose(ds.timestamps, t)
    np.testing.assert_allclose(ds.poses, poses, atol=1e-9)
    assert ds.load(2).shape == (12, 4)
    np.savetxt(tmp_path / "kitti_rows.txt", poses[:, :3].reshape(4, 12))
    np.savetxt(tmp_path / "times.txt", np.arange(4) * 0.1)
    ds2 = load_folder(d, poses=tmp_path / "kitti_rows.txt", times=tmp_path / "times.txt")
    np.testing.assert_allclose(ds2.poses, poses)
    np.testing.assert_allclose(ds2.timestamps, np.arange(4) * 0.1)
    ns = tmp_path / "ns"
    for k in range(3):
        _bin(ns / f"{1_600_000_000_000_000_000 + k * 10**8}.bin")
    np.testing.assert_allclose(np.diff(load_folder(ns).timestamps), [0.1, 0.1], atol=1e-6)
    with pytest.raises(DatasetNotFoundError, match="your own recordings"):
        load_folder(tmp_path / "empty_or_missing")
    np.save(ns / "extra.npy", np.zeros((3, 3), np.float32))
    with pytest.raises(DatasetNotFoundError, match="several scan types"):
        load_folder(ns)
    assert len(load_folder(ns, suffix="bin")) == 3
    np.savetxt(tmp_path / "bad.txt", np.zeros((4, 5)))
    from geoadapt_jax.io import DataFormatError

    np.savetxt(tmp_path / "late.csv", _quat_rows(t + 50.0, poses), delimiter=",")
    with pytest.raises(DataFormatError, match="no pose within 0.05 s of any of its 4 scans"):
        load_folder(d, poses=tmp_path / "late.csv")

    with pytest.raises(DataFormatError, match="12 floats"):
        load_folder(d, poses=tmp_path / "bad.txt")
