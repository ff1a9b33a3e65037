"""Weighted Kabsch against a float64 numpy oracle, and GCC-based relative transforms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoadapt_jax import gcc, registration as reg
from geoadapt_jax.gcc import core


def _oracle_kabsch(src, dst, w):
    """Umeyama / Kabsch in float64 numpy (independent implementation: via the 4x4 quaternion
    matrix of Horn's method)."""
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    s, d = src - cs, dst - cd
    h = (s * w[:, None]).T @ d
    sxx, sxy, sxz, syx, syy, syz, szx, szy, szz = h.ravel()
    n = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ])
    vals, vecs = np.linalg.eigh(n)
    q = vecs[:, -1]  # w, x, y, z
    r = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, cd - r @ cs
    return t


def _random_motion(rng):
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = rng.normal(0, 5, 3)
    return t


def test_exact_recovery_matches_oracle():
    rng = np.random.default_rng(0)
    src = rng.normal(0, 10, (200, 3))
    t_true = _random_motion(rng)
    dst = src @ t_true[:3, :3].T + t_true[:3, 3]
    w = rng.uniform(0.1, 1.0, 200)
    t = np.asarray(reg.weighted_kabsch(src.astype(np.float32), dst.astype(np.float32), w.astype(np.float32)), np.float64)
    np.testing.assert_allclose(t, t_true, atol=2e-4)
    # With noise the weighted optimum is not the true motion: compare with the oracle.
    noisy = dst + rng.normal(0, 0.3, dst.shape)
    t = np.asarray(reg.weighted_kabsch(src.astype(np.float32), noisy.astype(np.float32), w.astype(np.float32)), np.float64)
    np.testing.assert_allclose(t, _oracle_kabsch(src, noisy, w), atol=5e-4)


def test_zero_weight_outliers_are_ignored_and_may_be_nonfinite():
    rng = np.random.default_rng(1)
    src = rng.normal(0, 10, (100, 3)).astype(np.float32)
    t_true = _random_motion(rng)
    dst = (src @ t_true[:3, :3].T + t_true[:3, 3]).astype(np.float32)
    bad = dst.copy()
    bad[:30] = rng.normal(0, 50, (30, 3))
    w = np.ones(100, np.float32)
    w[:30] = 0.0
    np.testing.assert_allclose(np.asarray(reg.weighted_kabsch(src, bad, w)), t_true, atol=2e-4)
    # Control: the same outliers with weight 1 spoil the fit.
    t_spoilt = np.asarray(reg.weighted_kabsch(src, bad, np.ones(100, np.float32)))
    assert np.abs(t_spoilt - t_true).max() > 0.05


@pytest.mark.allow_nonfinite
def test_masked_rows_may_hold_nan():
    rng = np.random.default_rng(2)
    src = rng.normal(0, 10, (50, 3)).astype(np.float32)
    t_true = _random_motion(rng)
    dst = (src @ t_true[:3, :3].T + t_true[:3, 3]).astype(np.float32)
    src[:5] = np.nan
    w = np.ones(50, np.float32)
    w[:5] = 0
    t = np.asarray(reg.weighted_kabsch(src, dst, w))
    assert np.isfinite(t).all()
    np.testing.assert_allclose(t, t_true, atol=2e-4)


def test_reflection_safe():
    rng = np.random.default_rng(3)
    src = rng.normal(0, 5, (60, 3))
    mirror = np.diag([1.0, 1.0, -1.0])
    dst = src @ mirror.T  # a pure reflection: the best proper rotation has det +1
    t = np.asarray(reg.weighted_kabsch(src.astype(np.float32), dst.astype(np.float32), np.ones(60, np.float32)), np.float64)
    assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0, abs=1e-4)
    np.testing.assert_allclose(t, _oracle_kabsch(src, dst, np.ones(60)), atol=5e-4)
    # Control: the unconstrained least-squares linear map is the reflection (det -1).
    a, *_ = np.linalg.lstsq(src - src.mean(0), dst - dst.mean(0), rcond=None)
    assert np.linalg.det(a) < 0


def test_all_zero_weights_identity_and_jit_agrees():
    src = np.ones((8, 3), np.float32)
    assert np.array_equal(np.asarray(reg.weighted_kabsch(src, src + 1, np.zeros(8, np.float32))), np.eye(4, dtype=np.float32))
    rng = np.random.default_rng(4)
    s = rng.normal(size=(40, 3)).astype(np.float32)
    d = rng.normal(size=(40, 3)).astype(np.float32)
    w = rng.uniform(size=40).astype(np.float32)
    f = jax.jit(reg.weighted_kabsch)
    np.testing.assert_allclose(np.asarray(f(s, d, w)), np.asarray(reg.weighted_kabsch(s, d, w)), atol=1e-5)
    f(s + 1, d, w)
    assert f._cache_size() == 1


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="src \\[N, 3\\]"):
        reg.weighted_kabsch(np.zeros((4, 2)), np.zeros((4, 2)), np.ones(4))


def test_inlier_weights_threshold_and_top_fraction():
    e = jnp.array([0.9, 0.1, 0.5, 0.3, 0.45, 0.0])
    m = jnp.array([True, True, True, True, True, False])
    w = np.asarray(reg.inlier_weights(e, m, 0.5))
    np.testing.assert_allclose(w, [1.0, 0, 0.5 / 0.9, 0, 0.5, 0], atol=1e-6)
    w = np.asarray(reg.inlier_weights(e, m, 0.0, top_fraction=0.4))  # ceil(0.4 * 5) = 2 survive
    assert (w > 0).sum() == 2 and w[0] == 1.0 and w[2] > 0


def test_estimate_relative_transform_with_exact_features():
    # Features that identify each point exactly (one-hot rows): every correspondence is right
    # except the 20% we scramble; the GCC's eigenvector must down-weight those.
    rng = np.random.default_rng(5)
    n = 128
    xyz_b = rng.uniform(-20, 20, (n, 3)).astype(np.float32)
    t_true = _random_motion(rng)
    xyz_a = (xyz_b @ t_true[:3, :3].T + t_true[:3, 3]).astype(np.float32)
    feat_a = np.eye(n, dtype=np.float32)
    perm = np.arange(n)
    perm[:25] = rng.permutation(perm[:25])
    feat_b = np.eye(n, dtype=np.float32)[np.argsort(perm)]  # b's row j looks like a's row perm^-1(j)
    mask = np.ones(n, bool)
    cfg = gcc.GCCConfig(num_corr=n, d_thr=0.5)
    t, w, k = jax.jit(reg.estimate_relative_transform, static_argnums=(6, 7))(xyz_a, feat_a, mask, xyz_b, feat_b, mask, cfg)
    np.testing.assert_allclose(np.asarray(t), t_true, atol=1e-3)
    assert 90 <= int(k) <= n
    # Control: plain (unweighted) Kabsch on the same correspondences is far off.
    idx, valid, _ = core.match_features(feat_a, feat_b)
    t_plain = np.asarray(reg.weighted_kabsch(xyz_b[np.asarray(idx)], xyz_a, np.ones(n, np.float32)))
    assert np.abs(t_plain - t_true).max() > 0.1


def _rot_err_deg(a, b):
    e = np.linalg.inv(a) @ b
    return float(np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1))))


@pytest.mark.real_data
@pytest.mark.slow
def test_real_kitti_pair_with_fpfh_and_icp(real_data):
    """KITTI frames 94 and 95 (0.5 m apart): FPFH + GCC correspondences + ICP recover the
    ground-truth relative pose (from poses.txt and Tr) to a few centimetres."""
    from geoadapt_jax import io
    from geoadapt_jax.data import PreprocessConfig, preprocess_scan

    seq = real_data / "kitti" / "sequences" / "00"
    poses = io.read_kitti_poses(seq / "poses.txt", seq / "calib.txt")
    t_true = np.linalg.inv(poses[94]) @ poses[95]  # x_94 = T x_95
    cfg = PreprocessConfig.for_dataset("kitti", voxel_size=0.5, num_points=2048)
    xa, ma = map(np.asarray, preprocess_scan(io.read_kitti_bin(seq / "velodyne" / "000094.bin"), cfg, 0))
    xb, mb = map(np.asarray, preprocess_scan(io.read_kitti_bin(seq / "velodyne" / "000095.bin"), cfg, 1))
    fa, fb = reg.fpfh_features(xa, ma, 6.0), reg.fpfh_features(xb, mb, 6.0)
    t, _, k = reg.estimate_relative_transform(xa, fa, ma, xb, fb, mb, gcc.GCCConfig(num_corr=1024))
    t = reg.refine_icp(np.asarray(t), xa, ma, xb, mb, 1.0)
    assert np.linalg.norm(t[:3, 3] - t_true[:3, 3]) < 0.2
    assert _rot_err_deg(t, t_true) < 1.0
