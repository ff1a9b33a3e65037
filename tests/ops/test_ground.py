"""ops.level_ground / ground_plane: the plane against a float64 numpy least-squares oracle, tilt and
mounting-height invariance (with a control that changes), padding, and the model option."""

import dataclasses

import jax
import numpy as np
import pytest

from geoadapt_jax import ops
from geoadapt_jax.models import ModelConfig, embed, init_model


def _scene(rng, n=1500, n_pad=100):
    """Ground plane z = 0 with 2 cm noise (60% of points) and trunks / boxes above it; the
    sensor 1.8 m above the ground at the origin. Returns xyz [n + n_pad, 3] float32, mask."""
    g = int(0.6 * n)
    ground = np.c_[rng.uniform(-25, 25, (g, 2)), rng.normal(0, 0.02, g)]
    above = np.c_[rng.uniform(-25, 25, (n - g, 2)), rng.uniform(0.5, 8.0, n - g)]
    pts = np.concatenate([ground, above]) - [0, 0, 1.8]
    xyz = np.concatenate([pts, rng.uniform(-1e3, 1e3, (n_pad, 3))]).astype(np.float32)
    mask = np.arange(n + n_pad) < n
    return xyz, mask


def _rot(roll, pitch, yaw=0.0):
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_plane_equals_float64_least_squares_on_the_same_inliers():
    rng = np.random.default_rng(0)
    xyz, mask = _scene(rng)
    tilted = (xyz.astype(np.float64) @ _rot(0.05, -0.03).T).astype(np.float32)
    coef, support = ops.ground_plane(tilted, mask)
    # Oracle: the same selection (lowest band, then the near points within 0.25 m of the fitted
    # plane, twice) in float64.
    x = tilted.astype(np.float64)
    near = mask & (np.sum(x[:, :2] ** 2, 1) <= 400.0)
    zs = np.sort(x[near, 2])
    cand = near & (x[:, 2] <= zs[int(np.floor(0.1 * (near.sum() - 1)))] + 0.5)
    a = np.c_[x[:, :2], np.ones(len(x))]
    w = cand
    for _ in range(3):
        sol = np.linalg.lstsq(a[w], x[w, 2], rcond=None)[0]
        w = near & (np.abs(x[:, 2] - a @ sol) <= 0.25)
    np.testing.assert_allclose(np.asarray(coef), sol, atol=2e-4)
    assert int(support) == int(w.sum()) > 400  # about the 450 ground points within 20 m


def test_levelled_cloud_is_invariant_to_tilt_and_height_control_unlevelled():
    rng = np.random.default_rng(1)
    xyz, mask = _scene(rng)
    ref = np.asarray(ops.level_ground(xyz, mask))
    # The same scene from a sensor mounted 0.3 m higher and tilted 4 and 3 degrees.
    moved = ((xyz.astype(np.float64) - [0, 0, 0.3]) @ _rot(0.07, -0.05).T).astype(np.float32)
    lev = np.asarray(ops.level_ground(moved, mask))
    # Levelling leaves a rotation about z (the minimal rotation); compare what yaw-invariant
    # features read: horizontal range and height.
    feat = lambda p: np.c_[np.linalg.norm(p[:, :2], axis=1), p[:, 2]]  # noqa: E731
    err = np.abs(feat(lev[mask]) - feat(ref[mask]))
    assert np.median(err) < 0.01 and err.max() < 0.08
    assert np.abs(np.median(ref[mask][:900, 2])) < 0.01  # the ground is at z = 0
    # Control: without levelling, the tilt and the height change those features by decimetres.
    raw = np.abs(feat(moved[mask]) - feat(xyz[mask]))
    assert np.median(raw) > 0.2
    # Distances are kept, padded rows are returned as given.
    i, j = rng.integers(0, mask.sum(), (2, 200))
    np.testing.assert_allclose(np.linalg.norm(lev[i] - lev[j], axis=1), np.linalg.norm(moved[i] - moved[j], axis=1),
                               rtol=1e-4, atol=1e-3)
    np.testing.assert_array_equal(lev[~mask], moved[~mask])


def test_cloud_without_ground_points_keeps_its_shape():
    xyz = np.zeros((16, 3), np.float32)
    mask = np.zeros(16, bool)
    out = np.asarray(ops.level_ground(xyz, mask))
    assert np.all(np.isfinite(out)) and np.array_equal(out, xyz)


def test_model_option_makes_embedding_tilt_invariant_control_option_off():
    rng = np.random.default_rng(2)
    xyz, mask = _scene(rng, n=900, n_pad=124)
    moved = ((xyz.astype(np.float64) - [0, 0, 0.3]) @ _rot(0.06, 0.04).T).astype(np.float32)
    moved[~mask] = xyz[~mask]
    base = dataclasses.replace(ModelConfig.tiny(num_points=1024), yaw_invariant=True)
    out = {}
    for level in (False, True):
        cfg = dataclasses.replace(base, level_ground=level)
        params = init_model(jax.random.key(0), cfg)
        e = embed(params, cfg, np.stack([xyz, moved]), np.stack([mask, mask]))
        g = np.asarray(e["global"])
        out[level] = np.linalg.norm(g[0] - g[1]) / np.linalg.norm(g[0])
        assert np.asarray(e["local"]).shape == (2, 1024, cfg.local_dim)
    assert out[True] < 0.25 * out[False]
