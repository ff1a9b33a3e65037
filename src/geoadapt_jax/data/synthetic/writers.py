"""Writers of the on-disk formats the synthetic datasets use (KITTI, MulRan, NCLT, ALITA, Wild-Places).

Every file is written atomically (a hidden temporary beside it, then a rename), so an
interrupted generation never leaves a truncated file under a final name and can resume by
skipping the files that exist; the temporaries of a killed generator are removed when it resumes. Readers live in `geoadapt_jax.io`; this module only writes.
"""

from __future__ import annotations

import io
import json
import pathlib

import numpy as np
from scipy.spatial.transform import Rotation

from geoadapt_jax import atomic

# Velodyne-to-cam0 extrinsic written to calib.txt: the usual axis swap (cam x = -velo y,
# cam y = -velo z, cam z = velo x) and a small offset, so that readers must apply it.
KITTI_TR = np.array([
    [0.0, -1.0, 0.0, -0.01],
    [0.0, 0.0, -1.0, -0.06],
    [1.0, 0.0, 0.0, -0.27],
    [0.0, 0.0, 0.0, 1.0],
])
# Projection matrices of KITTI sequence 00, written only so that calib.txt looks like KITTI's.
_KITTI_P0 = [718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0]


def atomic_write(path: pathlib.Path, data: bytes) -> None:
    """Writes `data` to `path` through a temporary file in the same directory and a rename
    (``geoadapt_jax.atomic``; without an fsync per file: the generator syncs once at the end)."""
    atomic.write_bytes(path, data, durable=False)


def write_bin(path: pathlib.Path, points: np.ndarray) -> None:
    """points: [n, 4] float32 (x, y, z, intensity) -> KITTI .bin (raw little-endian float32)."""
    points = np.ascontiguousarray(points, "<f4")
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"{path}: expected points of shape [n, 4], got {points.shape}")
    atomic_write(path, points.tobytes())


def write_pcd(path: pathlib.Path, points: np.ndarray) -> None:
    """points: [n, 4] float32 (x, y, z, intensity) -> PCD v0.7, DATA binary."""
    points = np.ascontiguousarray(points, "<f4")
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"{path}: expected points of shape [n, 4], got {points.shape}")
    n = points.shape[0]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
        "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    atomic_write(path, header.encode("ascii") + points.tobytes())


def _rows(values: np.ndarray, fmt: str) -> bytes:
    return "".join(" ".join(fmt % v for v in row) + "\n" for row in values).encode("ascii")


def write_kitti_poses(path: pathlib.Path, poses: np.ndarray, tr: np.ndarray = KITTI_TR) -> None:
    """poses: [S, 4, 4] float64 T_world_velo -> poses.txt of T_world_cam0 = T_world_velo @ inv(Tr).

    The world frame is the synthetic world's (z up), not KITTI's first-camera frame.
    """
    cam = np.asarray(poses, np.float64) @ np.linalg.inv(tr)
    atomic_write(path, _rows(cam[:, :3, :4].reshape(len(cam), 12), "%.12e"))


def write_kitti_calib(path: pathlib.Path, tr: np.ndarray = KITTI_TR) -> None:
    lines = [f"P{i}: " + " ".join("%.12e" % v for v in _KITTI_P0) for i in range(4)]
    lines.append("Tr: " + " ".join("%.12e" % v for v in np.asarray(tr)[:3, :4].ravel()))
    atomic_write(path, ("\n".join(lines) + "\n").encode("ascii"))


def write_kitti_times(path: pathlib.Path, times: np.ndarray) -> None:
    """times: [S] float64 seconds since the start of the sequence."""
    atomic_write(path, "".join("%.6e\n" % t for t in times).encode("ascii"))


def write_wild_places_poses(path: pathlib.Path, timestamps: np.ndarray, poses: np.ndarray,
                            time_column: str = "timestamp") -> None:
    """poses: [S, 4, 4] float64 T_world_sensor, timestamps: [S] float64 seconds -> a pose CSV.

    v2 ``poses_aligned.csv`` (``time_column="timestamp"``) or v3 ``submap_poses.csv``
    (``time_column="%time"``): a header, then timestamp, x, y, z, qx, qy, qz, qw (scalar-last).
    """
    poses = np.asarray(poses, np.float64)
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    lines = [f"{time_column},x,y,z,qx,qy,qz,qw"]
    for t, p, q in zip(timestamps, poses[:, :3, 3], quat):
        lines.append("%.6f,%.6f,%.6f,%.6f,%.9f,%.9f,%.9f,%.9f" % (t, *p, *q))
    atomic_write(path, ("\n".join(lines) + "\n").encode("ascii"))


def wild_places_scan_name(timestamp: float) -> str:
    return "%.6f.pcd" % timestamp


def wild_places_v3_scan_name(timestamp: float) -> str:
    return "%.6f.bin" % timestamp


def write_json(path: pathlib.Path, value) -> None:
    """Any JSON-serialisable value, indented, atomically."""
    atomic_write(path, (json.dumps(value, indent=1) + "\n").encode("ascii"))


def write_mulran_poses(path: pathlib.Path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    """MulRan ``global_pose.csv``: no header, 13 comma-separated columns a line.

    stamps_ns: [S] int64 nanoseconds (written as integers: float64 cannot hold them exactly);
    poses: [S, 4, 4] float64 T_world_base, written as the row-major 3x4 [R | t] (metres).
    """
    stamps_ns = np.asarray(stamps_ns)
    poses = np.asarray(poses, np.float64)
    if stamps_ns.dtype.kind not in "iu" or stamps_ns.ndim != 1 or poses.shape != (len(stamps_ns), 4, 4):
        raise ValueError(f"{path}: expected integer stamps [S] and poses [S, 4, 4], got "
                         f"{stamps_ns.dtype} {stamps_ns.shape} and {poses.shape}")
    rows = poses[:, :3, :4].reshape(len(poses), 12)
    lines = ["%d," % t + ",".join("%.9f" % v for v in row) for t, row in zip(stamps_ns.tolist(), rows)]
    atomic_write(path, ("\n".join(lines) + "\n").encode("ascii"))


NCLT_SCALE, NCLT_OFFSET = 0.005, 100.0  # metres = raw * 0.005 - 100 (velodyne_sync records)
NCLT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])


def write_nclt_bin(path: pathlib.Path, xyz: np.ndarray, intensity: np.ndarray, laser: np.ndarray) -> int:
    """NCLT ``velodyne_sync`` ``.bin``: 8-byte ``<HHHBB`` records (x, y, z, intensity, laser id).

    xyz: [n, 3] metres in the Velodyne frame, quantised to 5 mm (raw = round((v + 100) / 0.005));
    intensity: [n] in [0, 1], stored as round(255 * i); laser: [n] beam index 0..255.
    Points outside the representable box [-100, 227.675] m on any axis are dropped.
    Returns the number of points written.
    """
    xyz = np.asarray(xyz, np.float64)
    intensity, laser = np.asarray(intensity, np.float64), np.asarray(laser)
    n = xyz.shape[0] if xyz.ndim == 2 else -1
    if xyz.ndim != 2 or xyz.shape[1] != 3 or intensity.shape != (n,) or laser.shape != (n,):
        raise ValueError(f"{path}: expected xyz [n, 3], intensity [n], laser [n], got "
                         f"{xyz.shape}, {intensity.shape}, {laser.shape}")
    if n and (laser.min() < 0 or laser.max() > 255):
        raise ValueError(f"{path}: laser ids must fit a byte (0..255), saw {laser.min()}..{laser.max()}")
    raw = np.round((xyz + NCLT_OFFSET) / NCLT_SCALE)
    keep = np.all((raw >= 0) & (raw <= 65535), axis=1)
    rec = np.zeros(int(keep.sum()), NCLT_DTYPE)
    for c, name in enumerate("xyz"):
        rec[name] = raw[keep, c].astype(np.uint16)
    rec["i"] = np.clip(np.round(255.0 * intensity[keep]), 0, 255).astype(np.uint8)
    rec["l"] = laser[keep].astype(np.uint8)
    atomic_write(path, rec.tobytes())
    return int(keep.sum())


def write_nclt_groundtruth(path: pathlib.Path, utime: np.ndarray, xyz: np.ndarray, rpy: np.ndarray) -> None:
    """NCLT ``groundtruth_<date>.csv``: no header; utime, x, y, z, roll, pitch, heading a line.

    utime: [S] int64 microseconds; xyz: [S, 3] metres (NED); rpy: [S, 3] radians with
    R = Rz(heading) Ry(pitch) Rx(roll). Non-finite rows are written as ``nan``, as in the real files.
    """
    utime = np.asarray(utime)
    xyz, rpy = np.asarray(xyz, np.float64), np.asarray(rpy, np.float64)
    if utime.dtype.kind not in "iu" or xyz.shape != (len(utime), 3) or rpy.shape != (len(utime), 3):
        raise ValueError(f"{path}: expected integer utime [S], xyz [S, 3], rpy [S, 3], got "
                         f"{utime.dtype} {utime.shape}, {xyz.shape}, {rpy.shape}")
    vals = np.concatenate([xyz, rpy], axis=1)
    lines = ["%d," % u + ",".join("%.9f" % v for v in row) for u, row in zip(utime.tolist(), vals)]
    atomic_write(path, ("\n".join(lines) + "\n").encode("ascii"))


def write_alita_pose(path: pathlib.Path, pose: np.ndarray, timestamp: float) -> None:
    """ALITA per-scan pose ``.npy``: [7] float64 x, y, z, roll, pitch, yaw, timestamp.

    pose: [4, 4] float64 T_world_sensor; the angles are scipy's ``as_euler('xyz')`` (radians,
    R = Rz(yaw) Ry(pitch) Rx(roll)); timestamp in seconds.
    """
    pose = np.asarray(pose, np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"{path}: expected a [4, 4] pose, got {pose.shape}")
    rpy = Rotation.from_matrix(pose[:3, :3]).as_euler("xyz")
    buf = io.BytesIO()
    np.save(buf, np.concatenate([pose[:3, 3], rpy, [float(timestamp)]]).astype(np.float64), allow_pickle=False)
    atomic_write(path, buf.getvalue())
