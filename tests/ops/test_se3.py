"""SE(3) helpers: float64 numpy against scipy Rotation, jnp inside jit, round trips."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoadapt_jax import ops


def _random_T(rng, n):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    T[:, :3, 3] = rng.normal(scale=50, size=(n, 3))
    return T


def test_quaternion_and_rpy_match_scipy_float64():
    rng = np.random.default_rng(0)
    q = Rotation.random(20, random_state=1).as_quat()  # scalar-last
    t = rng.normal(size=(20, 3))
    T = ops.se3_from_quaternion(q * 3.0, t)  # any scale: normalised inside
    assert isinstance(T, np.ndarray) and T.dtype == np.float64 and T.shape == (20, 4, 4)
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(T[:, :3, 3], t, atol=0)
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (20, 1)))
    rpy = rng.uniform(-np.pi, np.pi, size=(20, 3))
    T = ops.se3_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2], t)
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-12)
    # Control: the intrinsic order would be a different rotation.
    assert not np.allclose(T[:, :3, :3], Rotation.from_euler("XYZ", rpy).as_matrix(), atol=1e-3)
    # Scalars work too (one pose).
    one = ops.se3_from_rpy(0.1, -0.2, 0.3, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(one[:3, :3], Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix(), atol=1e-12)


def test_invert_compose_relative_apply_round_trips():
    rng = np.random.default_rng(2)
    Ta, Tb = _random_T(rng, 8), _random_T(rng, 8)
    Ti = ops.se3_invert(Ta)
    np.testing.assert_allclose(ops.se3_compose(Ta, Ti), np.tile(np.eye(4), (8, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(Ti, np.linalg.inv(Ta), atol=1e-12)
    rel = ops.se3_relative(Ta, Tb)
    np.testing.assert_allclose(ops.se3_compose(Ta, rel), Tb, atol=1e-10)
    x = rng.normal(size=(8, 100, 3))
    y = ops.se3_apply(Tb, x)  # batched T with per-batch points
    want = np.einsum("bij,bnj->bni", Tb[:, :3, :3], x) + Tb[:, None, :3, 3]
    np.testing.assert_allclose(y, want, atol=1e-12)
    np.testing.assert_allclose(ops.se3_apply(ops.se3_invert(Tb), y), x, atol=1e-10)
    # Points of frame b expressed in frame a, two ways.
    np.testing.assert_allclose(ops.se3_apply(rel, x), ops.se3_apply(Ti, y), atol=1e-10)
    # Unbatched T with a single point and with any leading dims.
    p = ops.se3_apply(Ta[0], x[0, 0])
    np.testing.assert_allclose(p, Ta[0, :3, :3] @ x[0, 0] + Ta[0, :3, 3], atol=1e-12)
    assert ops.se3_apply(Ta[0], x).shape == (8, 100, 3)


def test_jnp_inside_jit_matches_numpy():
    rng = np.random.default_rng(3)
    q = Rotation.random(4, random_state=4).as_quat()
    t = rng.normal(size=(4, 3))
    x = rng.normal(size=(4, 50, 3))

    @jax.jit
    def f(q, t, x):
        T = ops.se3_from_quaternion(q, t)
        return ops.se3_apply(ops.se3_relative(T, T[::-1]), x), ops.se3_from_rpy(t[:, 0], t[:, 1], t[:, 2], t)

    y, R = f(jnp.asarray(q, jnp.float32), jnp.asarray(t, jnp.float32), jnp.asarray(x, jnp.float32))
    assert isinstance(y, jax.Array) and y.dtype == jnp.float32
    T = ops.se3_from_quaternion(q, t)
    np.testing.assert_allclose(np.asarray(y), ops.se3_apply(ops.se3_relative(T, T[::-1]), x), atol=1e-4)
    np.testing.assert_allclose(np.asarray(R), ops.se3_from_rpy(t[:, 0], t[:, 1], t[:, 2], t), atol=1e-5)
    f(jnp.asarray(q[::-1], jnp.float32), jnp.asarray(t, jnp.float32), jnp.asarray(x, jnp.float32))
    assert f._cache_size() == 1


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"expected a \[..., 4, 4\] transform, got shape \(3, 4\)"):
        ops.se3_invert(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"xyz must be \[..., 3\]"):
        ops.se3_apply(np.eye(4), np.zeros((5, 4)))
    with pytest.raises(ValueError, match="expected q"):
        ops.se3_from_quaternion(np.zeros(3), np.zeros(3))
