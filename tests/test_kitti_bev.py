"""The KITTI BEV reader and dataset kind: ``io.read_bev_png``, ``io.read_bev_poses``, ``data.load_kitti_bev``.

Oracles: a float64 double loop over pixels and voxels (the documented convention), the real
images of KITTI 05 and 02 aligned by their own poses (the measured facts of
../shared/data/real/README.md), with a transposed-image control that must fail the alignment.
"""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree

from _paths import REAL_DATA
from geoadapt_jax import data, io

BEV = REAL_DATA / "kitti_bev"
needs_bev = pytest.mark.skipif(not (BEV / "05" / "pose.txt").is_file(), reason=f"real KITTI BEV images not found at {BEV}")


def _oracle(counts: np.ndarray, cap: int, ground=io.BEV_GROUND_Z, grid=0.4) -> np.ndarray:
    """Points of a count image by the documented convention, one pixel and voxel at a time (float64)."""
    m = counts.shape[0] // 2
    rows = []
    for r in range(counts.shape[0]):
        for c in range(counts.shape[1]):
            k = int(counts[r, c])
            v = round(k * 255 / cap)
            for j in range(k):
                rows.append(((m - r + 0.5) * grid, (m - c + 0.5) * grid, ground + (j + 0.5) * grid, v / 255))
    return np.asarray(rows, np.float64)


def _write_counts(path: pathlib.Path, counts: np.ndarray, cap: int) -> None:
    img = np.round(counts.astype(np.float64) * 255 / cap).astype(np.uint8)
    Image.fromarray(img, mode="L").save(path)


@pytest.mark.parametrize("cap", [10, 8, 3])
def test_read_bev_png_matches_the_pixel_loop(tmp_path, cap):
    rng = np.random.default_rng(cap)
    counts = rng.integers(0, cap + 1, (21, 21))
    counts[0, 0] = cap  # the fullest column reads 255
    p = tmp_path / "000000.png"
    _write_counts(p, counts, cap)
    got = io.read_bev_png(p)
    want = _oracle(counts, cap)
    assert got.dtype == np.float32 and got.shape == want.shape == (counts.sum(), 4)
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_read_bev_png_convention_forward_is_up_left_is_plus_y(tmp_path):
    counts = np.zeros((5, 5), np.int64)
    counts[0, 2] = 3  # top row, centre column: ahead of the sensor
    counts[2, 0] = 10  # centre row, left column: to the sensor's left
    p = tmp_path / "x.png"
    _write_counts(p, counts, 10)
    pts = io.read_bev_png(p)
    ahead, left = pts[:3], pts[3:]
    np.testing.assert_allclose(ahead[:, :2], [[1.0, 0.2]] * 3, atol=1e-6)
    np.testing.assert_allclose(left[:, 0], 0.2, atol=1e-6)
    np.testing.assert_allclose(left[:, 1], 1.0, atol=1e-6)
    np.testing.assert_allclose(left[:, 2], io.BEV_GROUND_Z + 0.2 + 0.4 * np.arange(10), atol=1e-6)


@pytest.mark.parametrize("what", ["not_png", "rgb", "even", "levels", "empty", "truncated", "missing"])
def test_read_bev_png_bad_input_names_the_file(tmp_path, what):
    p = tmp_path / f"{what}.png"
    if what == "not_png":
        p.write_bytes(b"P5 151 151 255\n" + bytes(100))
        match = "expected a PNG"
    elif what == "rgb":
        Image.fromarray(np.full((5, 5, 3), 255, np.uint8), mode="RGB").save(p)
        match = "8-bit greyscale"
    elif what == "even":
        Image.fromarray(np.full((4, 4), 255, np.uint8), mode="L").save(p)
        match = "odd side"
    elif what == "levels":
        img = np.zeros((5, 5), np.uint8)
        img[0, 0], img[0, 1] = 255, 7  # 7 is no multiple of 255 / c for any cap up to 10
        Image.fromarray(img, mode="L").save(p)
        match = "grey levels"
    elif what == "empty":
        Image.fromarray(np.zeros((5, 5), np.uint8), mode="L").save(p)
        match = "all zero"
    elif what == "truncated":
        good = tmp_path / "good.png"
        _write_counts(good, np.random.default_rng(0).integers(0, 11, (31, 31)), 10)
        p.write_bytes(good.read_bytes()[:60])
        match = "damaged or truncated"
    else:
        match = "not found"
    with pytest.raises(io.DataFormatError, match=match) as e:
        io.read_bev_png(p)
    assert str(p) in str(e.value)


def test_read_bev_poses_bad_input(tmp_path):
    p = tmp_path / "pose.txt"
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(io.DataFormatError, match="orthonormal") as e:
        io.read_bev_poses(p)
    assert str(p) in str(e.value)
    p.write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(io.DataFormatError, match=str(p)):
        io.read_bev_poses(p)


def _median_2d_nn(a, b):
    return float(np.median(cKDTree(a[:, :2]).query(b[:, :2])[0]))


@needs_bev
@pytest.mark.parametrize("frame", [100, 1000, 2000])
def test_frames_five_apart_align_by_pose_txt(frame):
    T = io.read_bev_poses(BEV / "05" / "pose.txt", expected_count=2761)
    a = io.read_bev_png(BEV / "05" / "imgs" / f"{frame:06d}.png")
    b = io.read_bev_png(BEV / "05" / "imgs" / f"{frame + 5:06d}.png")
    assert 3000 < len(a) < 8000  # "about 5,000 lifted points a frame"
    rel = np.linalg.inv(T[frame]) @ T[frame + 5]
    moved = b[:, :3].astype(np.float64) @ rel[:3, :3].T + rel[:3, 3]
    aligned, raw = _median_2d_nn(a, moved), _median_2d_nn(a, b)
    assert aligned <= 0.7 * raw, (aligned, raw)
    assert 0.08 <= aligned <= 0.22 and 0.35 <= raw <= 0.62, (aligned, raw)


@needs_bev
def test_transposed_image_control_fails_to_align():
    """Reading rows as y and columns as x (a transposed convention) breaks the alignment on a turn."""
    T = io.read_bev_poses(BEV / "05" / "pose.txt")
    ratios = []
    for frame in (100, 1000, 2000):
        a = io.read_bev_png(BEV / "05" / "imgs" / f"{frame:06d}.png")[:, [1, 0, 2]]
        b = io.read_bev_png(BEV / "05" / "imgs" / f"{frame + 5:06d}.png")[:, [1, 0, 2]]
        rel = np.linalg.inv(T[frame]) @ T[frame + 5]
        moved = b.astype(np.float64) @ rel[:3, :3].T + rel[:3, 3]
        ratios.append(_median_2d_nn(a, moved) / _median_2d_nn(a, b))
    assert max(ratios) > 1.0, ratios


def _revisit_queries(xy: np.ndarray, t: np.ndarray, radius=3.0, window=30.0) -> int:
    """Brute force: frames with another frame within `radius` m that is at least `window` s older."""
    n = 0
    for i in range(len(xy)):
        old = t <= t[i] - window
        if old.any() and np.min(np.linalg.norm(xy[old] - xy[i], axis=1)) <= radius:
            n += 1
    return n


@needs_bev
@pytest.mark.parametrize("seq, frames, revisits", [("05", 2761, 424), ("02", 4661, 299)])
def test_load_kitti_bev_real_sequences(seq, frames, revisits):
    ds = data.load_kitti_bev(BEV / seq)
    assert len(ds) == frames and ds.names == (seq,) and ds.name == f"kitti_bev_{seq}"
    assert np.all(np.diff(ds.timestamps) > 0) and ds.timestamps[1] == pytest.approx(0.1)
    assert ds.meta["preset"] == "kitti_bev" and ds.meta["time_window"] == 30.0
    xy = ds.positions()[:, :2]
    assert _revisit_queries(xy, ds.timestamps) == revisits
    pts = ds.reader(ds.paths[7])
    assert pts.shape[1] == 4 and pts.dtype == np.float32


def test_load_kitti_bev_some_frames_and_errors(tmp_path):
    (tmp_path / "imgs").mkdir()
    counts = np.zeros((5, 5), np.int64)
    counts[1, 1] = 10
    for f in (3, 7):
        _write_counts(tmp_path / "imgs" / f"{f:06d}.png", counts, 10)
    rows = [np.c_[np.eye(3), [float(i), 0.0, 0.0]] for i in range(8)]
    (tmp_path / "pose.txt").write_text("".join(" ".join(f"{v:.6f}" for v in r.reshape(-1)) + "\n" for r in rows))
    ds = data.load_kitti_bev(tmp_path)
    np.testing.assert_allclose(ds.positions()[:, 0], [3.0, 7.0])
    np.testing.assert_allclose(ds.timestamps, [0.3, 0.7])
    (tmp_path / "pose.txt").write_text("".join(" ".join(f"{v:.6f}" for v in r.reshape(-1)) + "\n" for r in rows[:5]))
    with pytest.raises(io.DataFormatError, match="5 poses, but image frame 7"):
        data.load_kitti_bev(tmp_path)
    with pytest.raises(data.DatasetNotFoundError, match="no .png images"):
        data.load_kitti_bev(tmp_path / "nothing")


@needs_bev
def test_a_bev_sequence_folder_opens_as_a_folder_without_its_poses_unless_asked():
    ds = data.load_folder(BEV / "05")
    assert len(ds) == 2761 and ds.poses is None and ds.reader is io.read_bev_png
    with_poses = data.load_folder(BEV / "05", poses=BEV / "05" / "pose.txt")
    np.testing.assert_allclose(with_poses.poses, io.read_bev_poses(BEV / "05" / "pose.txt"))
    assert data.load_kitti_bev(BEV / "05", poses=False).poses is None


@needs_bev
def test_load_kitti_bev_stride_keeps_frames_poses_and_times():
    full = data.load_kitti_bev(BEV / "05")
    sub = data.load_kitti_bev(BEV / "05", stride=10)
    assert len(sub) == 277 and sub.paths == full.paths[::10]
    np.testing.assert_array_equal(sub.poses, full.poses[::10])
    np.testing.assert_allclose(sub.timestamps, full.timestamps[::10])
    with pytest.raises(ValueError, match="stride"):
        data.load_kitti_bev(BEV / "05", stride=0)
