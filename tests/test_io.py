"""Readers on the real scans (via ``real_data``) and on synthetic files for every error path."""

import logging

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geoadapt_jax import io, ops

KITTI = "kitti/sequences/00"
NCLT_SCAN = "nclt/2012-01-15/velodyne_sync/1326652795280148.bin"
KARAWATHA = "wild_places_submap/karawatha_submap_gnd_2.pcd"


# ---------------------------------------------------------------------------- real files


@pytest.mark.parametrize("frame,count", [(0, 124_668), (20, 124_553), (94, 121_618), (199, 122_914)])
def test_kitti_counts_and_ground(real_data, frame, count):
    pts = io.read_kitti_bin(real_data / KITTI / "velodyne" / f"{frame:06d}.bin")
    assert pts.shape == (count, 4) and pts.dtype == np.float32
    r = np.linalg.norm(pts[:, :2], axis=1)
    assert 70 < r.max() < 130  # the HDL-64E reaches about 80 m
    near = pts[(r > 3) & (r < 20), 2]
    hist, edges = np.histogram(near, bins=np.arange(-3.0, 1.0, 0.05))
    ground = edges[np.argmax(hist)] + 0.025
    assert -1.9 < ground < -1.5


def test_kitti_poses_align_consecutive_scans(real_data):
    seq = real_data / KITTI
    poses = io.read_kitti_poses(seq / "poses.txt", seq / "calib.txt", expected_count=4541)
    assert poses.shape == (4541, 4, 4) and poses.dtype == np.float64
    a = io.read_kitti_bin(seq / "velodyne" / "000094.bin")[:, :3].astype(np.float64)
    b = io.read_kitti_bin(seq / "velodyne" / "000095.bin")[:, :3].astype(np.float64)
    tree = cKDTree(a)
    moved = ops.se3_apply(ops.se3_relative(poses[94], poses[95]), b)
    med = np.median(tree.query(moved)[0])
    assert med <= 0.06
    # Control: the cam0 poses without Tr put the scans visibly apart.
    cam = np.tile(np.eye(4), (2, 1, 1))
    cam[:, :3, :] = np.loadtxt(seq / "poses.txt")[[94, 95]].reshape(2, 3, 4)
    med_bad = np.median(tree.query(ops.se3_apply(ops.se3_relative(cam[0], cam[1]), b))[0])
    assert med_bad > 0.25 and med_bad > 4 * med
    # Documented distances between scan positions.
    assert abs(np.linalg.norm(poses[94, :3, 3] - poses[95, :3, 3]) - 0.5) < 0.1
    assert abs(np.linalg.norm(poses[0, :3, 3] - poses[94, :3, 3]) - 81.8) < 0.3
    with pytest.raises(io.DataFormatError, match="expected 4540 poses"):
        io.read_kitti_poses(seq / "poses.txt", seq / "calib.txt", expected_count=4540)


def test_nclt_metres(real_data):
    pts = io.read_nclt_bin(real_data / NCLT_SCAN)
    assert pts.shape == (23_546, 4)
    assert np.abs(pts[:, :3]).max() < 130
    med = np.median(np.linalg.norm(pts[:, :3], axis=1))
    assert 3 < med < 50
    assert 0 <= pts[:, 3].min() and pts[:, 3].max() <= 255
    # Control: a KITTI reader on the same bytes gives garbage, not plausible metres.
    wrong = io.read_kitti_bin(real_data / NCLT_SCAN, on_nonfinite="drop")
    assert not (np.abs(wrong[:, :3]).max() < 130 and 3 < np.median(np.linalg.norm(wrong[:, :3], axis=1)) < 50)


def test_read_pcd_compressed_agrees_with_open3d(real_data):
    o3d = pytest.importorskip("open3d")
    path = real_data / KARAWATHA
    pts = io.read_pcd(path)
    assert pts.shape == (293_430, 3)
    ref = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    np.testing.assert_array_equal(pts, ref.astype(np.float32))
    assert np.abs(pts[:, :2]).max() < 31 and -3 < pts[:, 2].min() and pts[:, 2].max() < 21
    scan = io.read_scan(path)
    assert scan.shape == (293_430, 4) and np.all(scan[:, 3] == 0)


# ---------------------------------------------------------------------------- synthetic files


def _lzf_literal_only(raw: bytes) -> bytes:
    """A valid LZF stream made of literal runs only (control byte = run length - 1)."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i : i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def _write_compressed_pcd(path, pts, fields=("x", "y", "z", "intensity"), stream=None):
    n = pts.shape[0]
    raw = b"".join(np.ascontiguousarray(pts[:, c]).astype("<f4").tobytes() for c in range(pts.shape[1]))
    comp = _lzf_literal_only(raw) if stream is None else stream
    k = len(fields)
    header = (
        f"VERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\n"
        f"COUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary_compressed\n"
    )
    path.write_bytes(header.encode() + np.array([len(comp), len(raw)], "<u4").tobytes() + comp)


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    pts = rng.normal(scale=10, size=(257, 4)).astype(np.float32)
    pts[:, 3] = rng.uniform(0, 1, 257)
    return pts


def test_pcd_round_trips(tmp_path, cloud):
    for binary in (True, False):
        p = tmp_path / f"c_{binary}.pcd"
        io.write_pcd(p, cloud, binary=binary)
        got = io.read_pcd(p)
        np.testing.assert_allclose(got, cloud, rtol=0 if binary else 1e-7, atol=0 if binary else 1e-6)
    io.write_pcd(tmp_path / "xyz.pcd", cloud[:, :3])
    assert io.read_pcd(tmp_path / "xyz.pcd").shape == (257, 3)
    _write_compressed_pcd(tmp_path / "c.pcd", cloud)
    np.testing.assert_array_equal(io.read_pcd(tmp_path / "c.pcd"), cloud)
    # Field order does not matter; extra fields are ignored.
    shuffled = cloud[:, [3, 1, 0, 2]]
    _write_compressed_pcd(tmp_path / "s.pcd", shuffled, fields=("rgb", "y", "x", "z"))
    np.testing.assert_array_equal(io.read_pcd(tmp_path / "s.pcd"), cloud[:, :3])


def test_lzf_back_references():
    # "ab" literal, then a 6-byte back reference at distance 2 (overlapping: repeats "ab"),
    # then a non-overlapping reference of 9 (7 + extra byte 0, + 2) at distance 8.
    stream = bytes([1, ord("a"), ord("b"), (4 << 5) | 0, 1, (7 << 5) | 0, 0, 7])
    assert io.lzf_decompress(stream, 17) == b"abababab" + b"abababab" + b"a"
    with pytest.raises(io.DataFormatError, match="truncated"):
        io.lzf_decompress(stream[:-1], 17)
    with pytest.raises(io.DataFormatError, match="decodes to 8 bytes"):
        io.lzf_decompress(stream[:5], 17)
    with pytest.raises(io.DataFormatError, match="out of range"):
        io.lzf_decompress(bytes([(1 << 5), 5]), 3)


def test_pcd_errors(tmp_path, cloud):
    with pytest.raises(io.DataFormatError, match="not found"):
        io.read_pcd(tmp_path / "missing.pcd")
    p = tmp_path / "t.pcd"
    io.write_pcd(p, cloud)
    full = p.read_bytes()
    p.write_bytes(full[:-10])
    with pytest.raises(io.DataFormatError, match=r"t.pcd: expected \d+ bytes of binary PCD data"):
        io.read_pcd(p)
    p.write_bytes(full.replace(b"DATA binary", b"DATA zipped"))
    with pytest.raises(io.DataFormatError, match="expected DATA ascii, binary or binary_compressed"):
        io.read_pcd(p)
    p.write_bytes(full[:60])
    with pytest.raises(io.DataFormatError, match="header ends before a DATA line"):
        io.read_pcd(p)
    p.write_bytes(full.replace(b"FIELDS x y z", b"FIELDS a b c"))
    with pytest.raises(io.DataFormatError, match="expected PCD fields x, y, z"):
        io.read_pcd(p)
    p.write_bytes(full.replace(b"SIZE 4 4 4 4", b"SIZE 4 4 4 3"))
    with pytest.raises(io.DataFormatError, match="bad PCD header values"):
        io.read_pcd(p)
    _write_compressed_pcd(p, cloud, stream=_lzf_literal_only(b"\0" * 100))
    with pytest.raises(io.DataFormatError, match="bad binary_compressed data"):
        io.read_pcd(p)
    io.write_pcd(p, cloud, binary=False)
    p.write_text(p.read_text().rsplit("\n", 3)[0] + "\n")
    with pytest.raises(io.DataFormatError, match="values of ascii data"):
        io.read_pcd(p)


def test_bin_errors_and_nonfinite(tmp_path, cloud, caplog):
    p = tmp_path / "000000.bin"
    io.write_kitti_bin(p, cloud)
    np.testing.assert_array_equal(io.read_scan(p), cloud)
    p.write_bytes(p.read_bytes()[:-3])
    with pytest.raises(io.DataFormatError, match=r"000000.bin: expected a whole number of 16-byte records.*4109 bytes"):
        io.read_kitti_bin(p)
    p.write_bytes(p.read_bytes()[:-5])  # 4104 bytes: whole float32s, not whole records
    with pytest.raises(io.DataFormatError, match="16-byte records"):
        io.read_kitti_bin(p)
    p.write_bytes(b"")
    with pytest.raises(io.DataFormatError, match="scan is empty"):
        io.read_mulran_bin(p)
    bad = cloud.copy()
    bad[[3, 7], 1] = np.nan
    bad[11, 0] = np.inf
    io.write_kitti_bin(p, bad)
    before = io.nonfinite_dropped_count()
    with caplog.at_level(logging.WARNING, logger="geoadapt_jax.io"):
        got = io.read_kitti_bin(p)
    assert got.shape == (254, 4) and np.isfinite(got).all()
    assert io.nonfinite_dropped_count() - before == 3 and "dropped 3 non-finite" in caplog.text
    with pytest.raises(io.DataFormatError, match="found 3 non-finite of 257"):
        io.read_kitti_bin(p, on_nonfinite="raise")
    q = tmp_path / "n.bin"
    q.write_bytes(b"\0" * 12)
    with pytest.raises(io.DataFormatError, match="8-byte records"):
        io.read_nclt_bin(q)
    with pytest.raises(io.DataFormatError, match="suffix"):
        io.read_scan(tmp_path / "x.las")


def test_nclt_decoding_synthetic(tmp_path):
    raw = np.zeros(3, dtype=[("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
    raw["x"] = [20000, 0, 65535]
    raw["y"] = [20200, 20000, 20000]
    raw["z"] = [19000, 20000, 20000]
    raw["i"] = [7, 0, 255]
    p = tmp_path / "1.bin"
    raw.tofile(p)
    got = io.read_scan(p, bin_format="nclt")
    np.testing.assert_allclose(got, [[0, 1, -5, 7], [-100, 0, 0, 0], [227.675, 0, 0, 255]], atol=1e-4)


def test_ply_and_npy(tmp_path, cloud):
    p = tmp_path / "c.ply"
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 257\nproperty float x\nproperty float y\n"
    header += "property float z\nproperty float intensity\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
    p.write_bytes(header.encode() + cloud.astype("<f4").tobytes())
    np.testing.assert_array_equal(io.read_ply(p), cloud)
    a = tmp_path / "a.ply"
    a.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nend_header\n1 2 3\n4 5 6\n")
    np.testing.assert_array_equal(io.read_scan(a), [[1, 2, 3, 0], [4, 5, 6, 0]])
    o3d = pytest.importorskip("open3d")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud[:, :3].astype(np.float64)))
    o3d.io.write_point_cloud(str(tmp_path / "o.ply"), pc)
    np.testing.assert_allclose(io.read_ply(tmp_path / "o.ply"), cloud[:, :3], atol=1e-6)
    a.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n1 2\n3 4\n")
    with pytest.raises(io.DataFormatError, match="with x, y, z"):
        io.read_ply(a)
    n = tmp_path / "c.npy"
    np.save(n, cloud.astype(np.float64))
    np.testing.assert_array_equal(io.read_scan(n), cloud)
    np.save(n, cloud[:, :2])
    with pytest.raises(io.DataFormatError, match=r"expected an \[n, 3\+\] point array"):
        io.read_npy_scan(n)


def _random_poses(rng, s):
    T = np.tile(np.eye(4), (s, 1, 1))
    T[:, :3, :3] = Rotation.random(s, random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:, :3, 3] = rng.normal(scale=30, size=(s, 3))
    return T


def test_kitti_pose_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(1)
    poses, tr = _random_poses(rng, 5), _random_poses(rng, 1)[0]
    io.write_kitti_poses(tmp_path / "poses.txt", tmp_path / "calib.txt", poses, tr)
    got = io.read_kitti_poses(tmp_path / "poses.txt", tmp_path / "calib.txt", expected_count=5)
    np.testing.assert_allclose(got, poses, atol=1e-9)
    # Control: the file holds cam0 poses, which differ from T_world_velo unless Tr is identity.
    assert not np.allclose(np.loadtxt(tmp_path / "poses.txt").reshape(5, 3, 4), poses[:, :3], atol=1e-3)
    io.write_kitti_times(tmp_path / "times.txt", np.arange(5) * 0.1)
    np.testing.assert_allclose(io.read_kitti_times(tmp_path / "times.txt", expected_count=5), np.arange(5) * 0.1)
    with pytest.raises(io.DataFormatError, match=r"times.txt: expected 6 timestamps"):
        io.read_kitti_times(tmp_path / "times.txt", expected_count=6)
    (tmp_path / "bad_calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(io.DataFormatError, match="bad_calib.txt: expected a 'Tr:' line"):
        io.read_kitti_poses(tmp_path / "poses.txt", tmp_path / "bad_calib.txt")
    (tmp_path / "bad_calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(io.DataFormatError, match="12 finite numbers on the Tr: line, saw 11"):
        io.read_kitti_poses(tmp_path / "poses.txt", tmp_path / "bad_calib.txt")
    (tmp_path / "short.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0\n")
    with pytest.raises(io.DataFormatError, match=r"short.txt:2: expected 12 numbers per line.*saw 3"):
        io.read_kitti_poses(tmp_path / "short.txt", tmp_path / "calib.txt")
    with pytest.raises(io.DataFormatError, match="not found"):
        io.read_kitti_poses(tmp_path / "nope.txt", tmp_path / "calib.txt")


def test_wild_places_poses_v2_v3_and_headerless(tmp_path):
    rng = np.random.default_rng(2)
    poses, ts = _random_poses(rng, 6), 1600000000.0 + np.arange(6) * 0.5
    io.write_wild_places_poses(tmp_path / "poses_aligned.csv", ts, poses)
    got_ts, got = io.read_wild_places_poses(tmp_path / "poses_aligned.csv", expected_count=6)
    np.testing.assert_allclose(got_ts, ts, atol=1e-6)
    np.testing.assert_allclose(got, poses, atol=1e-7)
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    body = "\n".join(",".join(f"{v:.12g}" for v in [t, *p[:3, 3], *qq]) for t, p, qq in zip(ts, poses, q))
    (tmp_path / "submap_poses.csv").write_text("%time,x,y,z,qx,qy,qz,qw\n" + body + "\n")
    np.testing.assert_allclose(io.read_wild_places_poses(tmp_path / "submap_poses.csv")[1], poses, atol=1e-7)
    (tmp_path / "nohead.csv").write_text(body + "\n")
    np.testing.assert_allclose(io.read_wild_places_poses(tmp_path / "nohead.csv")[1], poses, atol=1e-7)
    # Header names locate the columns, whatever their order.
    (tmp_path / "reord.csv").write_text(
        "qw,qx,qy,qz,x,y,z,timestamp\n"
        + "\n".join(",".join(f"{v:.12g}" for v in [qq[3], *qq[:3], *p[:3, 3], t]) for t, p, qq in zip(ts, poses, q))
    )
    np.testing.assert_allclose(io.read_wild_places_poses(tmp_path / "reord.csv")[1], poses, atol=1e-7)
    with pytest.raises(io.DataFormatError, match="expected 7 poses, found 6"):
        io.read_wild_places_poses(tmp_path / "poses_aligned.csv", expected_count=7)
    (tmp_path / "badhead.csv").write_text("time_s,px,py,pz\n1,2,3,4\n")
    with pytest.raises(io.DataFormatError, match="expected header columns"):
        io.read_wild_places_poses(tmp_path / "badhead.csv")


def test_mulran_nclt_alita_poses(tmp_path):
    rng = np.random.default_rng(3)
    poses = _random_poses(rng, 4)
    ts = np.array([1566279123456789012, 1566279123556789012, 1566279123656789013, 1566279123756789014])
    lines = [f"{t}," + ",".join(f"{v:.15g}" for v in p[:3].ravel()) for t, p in zip(ts, poses)]
    (tmp_path / "global_pose.csv").write_text("\n".join(lines) + "\n")
    got_ts, got = io.read_mulran_poses(tmp_path / "global_pose.csv", expected_count=4)
    assert got_ts.dtype == np.int64 and np.array_equal(got_ts, ts)  # nanoseconds kept exactly
    np.testing.assert_allclose(got, poses, atol=1e-12)
    _, lidar = io.read_mulran_poses(tmp_path / "global_pose.csv", to_lidar=True)
    np.testing.assert_allclose(lidar, poses @ io.MULRAN_T_BASE_LIDAR, atol=1e-12)
    (tmp_path / "bad.csv").write_text("123,1,2,3\n")
    with pytest.raises(io.DataFormatError, match="expected 13 columns"):
        io.read_mulran_poses(tmp_path / "bad.csv")

    idx, ok = io.associate_nearest(ts[[2, 0]] + np.array([40_000_000, -60_000_000]), ts[::-1], max_dt=50_000_000)
    np.testing.assert_array_equal(idx, [1, 3])
    np.testing.assert_array_equal(ok, [True, False])

    rpy = rng.uniform(-1, 1, size=(3, 3))
    xyz = rng.normal(size=(3, 3))
    rows = np.concatenate([[[1326652795280148], [1326652795380148], [1326652795480148]], xyz, rpy], axis=1)
    text = "\n".join(",".join(repr(float(v)) for v in r) for r in rows)
    (tmp_path / "gt.csv").write_text("1326652795180148,nan,nan,nan,nan,nan,nan\n" + text + "\n")
    ut, T = io.read_nclt_poses(tmp_path / "gt.csv", expected_count=3)
    np.testing.assert_array_equal(ut, rows[:, 0].astype(np.int64))
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(T[:, :3, 3], xyz, atol=1e-12)

    v = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 1234.5])
    np.save(tmp_path / "pose.npy", v)
    T, t = io.read_alita_pose(tmp_path / "pose.npy")
    assert t == 1234.5
    np.testing.assert_allclose(T[:3, :3], Rotation.from_euler("xyz", v[3:6]).as_matrix(), atol=1e-12)
    np.save(tmp_path / "pose.npy", v[:6])
    with pytest.raises(io.DataFormatError, match="expected 7 finite values"):
        io.read_alita_pose(tmp_path / "pose.npy")
