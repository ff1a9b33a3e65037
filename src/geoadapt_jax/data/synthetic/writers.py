"""Writers of the on-disk layouts the synthetic datasets use (KITTI odometry, Wild-Places v2).

Every file is written atomically (a hidden temporary beside it, then a rename), so an
interrupted generation never leaves a truncated file under a final name and can resume by
skipping the files that exist. Readers live in `geoadapt_jax.io`; this module only writes.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np
from scipy.spatial.transform import Rotation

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
    """Writes `data` to `path` through a temporary file in the same directory and a rename."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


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


def write_wild_places_poses(path: pathlib.Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """poses: [S, 4, 4] float64 T_world_sensor -> poses_aligned.csv (scalar-last quaternions)."""
    poses = np.asarray(poses, np.float64)
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    lines = ["timestamp,x,y,z,qx,qy,qz,qw"]
    for t, p, q in zip(timestamps, poses[:, :3, 3], quat):
        lines.append("%.6f,%.6f,%.6f,%.6f,%.9f,%.9f,%.9f,%.9f" % (t, *p, *q))
    atomic_write(path, ("\n".join(lines) + "\n").encode("ascii"))


def wild_places_scan_name(timestamp: float) -> str:
    return "%.6f.pcd" % timestamp
