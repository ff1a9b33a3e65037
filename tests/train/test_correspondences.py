"""find_correspondences against known matches, ICP recovery with a failing control, real KITTI pair."""

import numpy as np
import pytest

from geoadapt_jax.train import CorrespondenceConfig, batch_correspondences, find_correspondences


def _se3(yaw, t):
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m[:3, 3] = t
    return m


def _pair(rng, n=400):
    # Structured scene (walls and ground) so ICP has something to lock on to.
    u = rng.uniform(-20, 20, n)
    kind = rng.integers(0, 3, n)
    z = rng.uniform(0, 4, n)
    pts = np.where(kind[:, None] == 0, np.c_[u, np.full(n, 8.0), z],
                   np.where(kind[:, None] == 1, np.c_[np.full(n, -6.0), u, z], np.c_[u, rng.uniform(-20, 20, n), np.zeros(n)]))
    T_ab = _se3(0.3, (1.0, -0.5, 0.0))
    perm = rng.permutation(n)
    # b sees the same points (in its own frame), shuffled, plus padding rows.
    b_pts = (pts[perm] - T_ab[:3, 3]) @ T_ab[:3, :3]
    xyz_a = np.zeros((n + 20, 3), np.float32)
    xyz_a[:n] = pts
    xyz_b = np.zeros((n + 20, 3), np.float32)
    xyz_b[:n] = b_pts
    mask = np.arange(n + 20) < n
    return xyz_a, xyz_b, mask, T_ab, perm


def test_exact_pose_gives_true_matches():
    rng = np.random.default_rng(0)
    xa, xb, mask, T_ab, perm = _pair(rng)
    ia, ib, v = find_correspondences(xa, mask, xb, mask, T_ab, max_dist=0.05, icp=False, num=128, rng=0)
    assert v.sum() == 128 and ia.dtype == np.int32
    np.testing.assert_array_equal(ia[v], perm[ib[v]])  # b row j is a row perm[j]
    assert mask[ia[v]].all() and mask[ib[v]].all()
    # Fewer matches than C: padded slots are invalid.
    ia2, ib2, v2 = find_correspondences(xa, mask, xb, mask, T_ab, max_dist=0.05, icp=False, num=1000)
    assert v2.sum() == 400 and not v2[400:].any()


def test_icp_recovers_perturbed_pose_control_without():
    rng = np.random.default_rng(1)
    xa, xb, mask, T_ab, perm = _pair(rng)
    noisy = _se3(0.02, (0.25, 0.2, 0.0)) @ T_ab
    _, _, v_raw = find_correspondences(xa, mask, xb, mask, noisy, max_dist=0.05, icp=False, num=400)
    ia, ib, v = find_correspondences(xa, mask, xb, mask, noisy, max_dist=0.05, icp=True, icp_dist=1.0, icp_iters=100, num=400)
    assert v.sum() >= 380 and v_raw.sum() < 100
    assert np.mean(ia[v] == perm[ib[v]]) > 0.98


def test_empty_and_bad_inputs():
    z = np.zeros((10, 3), np.float32)
    ia, ib, v = find_correspondences(z, np.zeros(10, bool), z, np.ones(10, bool), np.eye(4), num=5)
    assert not v.any() and ia.shape == (5,)
    with pytest.raises(ValueError, match="T_ab"):
        find_correspondences(z, np.ones(10, bool), z, np.ones(10, bool), np.eye(3))


def test_batch_map_fn_deterministic():
    rng = np.random.default_rng(2)
    xa, xb, mask, T_ab, _ = _pair(rng)
    batch = {"xyz": np.stack([xa, xb]), "mask": np.stack([mask, mask]), "pairs": np.array([[0, 1]], np.int32),
             "pose": np.stack([np.eye(4), T_ab]), "index": np.array([5, 9])}
    cfg = CorrespondenceConfig(num=64, max_dist=0.05, icp=False)
    a = batch_correspondences(batch, cfg)
    b = batch_correspondences(batch, cfg)
    assert a["corr"].shape == (1, 64, 2) and a["corr_valid"].all()
    np.testing.assert_array_equal(a["corr"], b["corr"])
    with pytest.raises(KeyError, match="pose"):
        batch_correspondences({k: v for k, v in batch.items() if k != "pose"}, cfg)


def test_real_kitti_pair(real_data):
    seq = real_data / "kitti" / "sequences" / "00"
    poses = np.loadtxt(seq / "poses.txt").reshape(-1, 3, 4)
    tr = next(l for l in open(seq / "calib.txt") if l.startswith("Tr:")).split()[1:]
    Tr = np.eye(4)
    Tr[:3] = np.array(tr, float).reshape(3, 4)

    def pose(i):
        m = np.eye(4)
        m[:3] = poses[i]
        return m @ Tr

    rng = np.random.default_rng(0)
    clouds = []
    for i in (94, 95):
        pts = np.fromfile(seq / "velodyne" / f"{i:06d}.bin", np.float32).reshape(-1, 4)[:, :3]
        pts = pts[np.linalg.norm(pts, axis=1) < 30]
        clouds.append(pts[rng.choice(len(pts), 8000, replace=False)])
    mask = np.ones(8000, bool)
    T_ab = np.linalg.solve(pose(94), pose(95))
    ia, ib, v = find_correspondences(clouds[0], mask, clouds[1], mask, T_ab, max_dist=0.2, num=2000, rng=0)
    assert v.sum() > 1000
    d = np.linalg.norm(clouds[0][ia[v]] - (clouds[1][ib[v]] @ T_ab[:3, :3].T + T_ab[:3, 3]), axis=1)
    assert np.median(d) < 0.15
    # Control: the identity pose (ignoring 0.5 m of motion) finds far fewer pairs without ICP.
    _, _, v_all = find_correspondences(clouds[0], mask, clouds[1], mask, T_ab, max_dist=0.1, num=8000)
    _, _, v_id = find_correspondences(clouds[0], mask, clouds[1], mask, np.eye(4), max_dist=0.1, icp=False, num=8000)
    assert v_id.sum() < 0.8 * v_all.sum(), (v_id.sum(), v_all.sum())
