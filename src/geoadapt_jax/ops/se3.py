"""Rigid transforms as homogeneous [..., 4, 4] matrices, for numpy on the host and jnp in jit.

Every function dispatches on its inputs: numpy (or Python numbers) in -> numpy out, keeping
float64 as float64 (pose bookkeeping, ground truth); any jax array or tracer in -> jnp out (the
data pipeline and losses inside jit). Leading batch dimensions broadcast.

Conventions: ``T_a_b`` maps coordinates in frame b to frame a (``x_a = T_a_b @ x_b``), so a
scan pose is ``T_world_sensor``.
"""

from __future__ import annotations

import jax
import numpy as np
import jax.numpy as jnp

__all__ = ["se3_compose", "se3_invert", "se3_apply", "se3_from_quaternion", "se3_from_rpy", "se3_relative"]


def _xp(*args):
    return jnp if any(isinstance(a, jax.Array) for a in args) else np


def _float(xp, x):
    x = xp.asarray(x)
    if not xp.issubdtype(x.dtype, xp.floating):
        x = x.astype(xp.float64 if xp is np else jnp.float32)
    return x


def _check_T(name, T):
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected a [..., 4, 4] transform, got shape {T.shape}")


def se3_compose(a, b):
    """``a @ b``: a [..., 4, 4] (T_x_y), b [..., 4, 4] (T_y_z) -> T_x_z [..., 4, 4]."""
    xp = _xp(a, b)
    a, b = _float(xp, a), _float(xp, b)
    _check_T("se3_compose", a)
    _check_T("se3_compose", b)
    return a @ b


def se3_invert(T):
    """Closed-form inverse of a rigid transform: T [..., 4, 4] -> [..., 4, 4] (R^T, -R^T t).

    Exact for proper rigid transforms (cheaper and better conditioned than a general inverse);
    the bottom row is rebuilt as (0, 0, 0, 1).
    """
    xp = _xp(T)
    T = _float(xp, T)
    _check_T("se3_invert", T)
    rt = xp.swapaxes(T[..., :3, :3], -1, -2)
    t = -(rt @ T[..., :3, 3:4])
    top = xp.concatenate([rt, t], axis=-1)
    bottom = xp.broadcast_to(xp.asarray([0.0, 0.0, 0.0, 1.0], T.dtype), T.shape[:-2] + (1, 4))
    return xp.concatenate([top, bottom], axis=-2)


def se3_apply(T, xyz):
    """Applies a transform to points.

    Args:
      T: [4, 4], or [..., 4, 4] batched (then ``xyz`` is [..., N, 3] with the same batch dims).
      xyz: [..., 3] points in T's source frame (with an unbatched T: any leading dims).

    Returns:
      [..., 3] points in T's target frame: R x + t.
    """
    xp = _xp(T, xyz)
    T, xyz = _float(xp, T), _float(xp, xyz)
    _check_T("se3_apply", T)
    if xyz.shape[-1:] != (3,):
        raise ValueError(f"se3_apply: xyz must be [..., 3], got shape {xyz.shape}")
    R, t = T[..., :3, :3], T[..., :3, 3]
    if T.ndim == 2:
        return xyz @ R.T + t
    if xyz.ndim != T.ndim:
        raise ValueError(f"se3_apply: batched T {T.shape} needs xyz [..., N, 3] with the same batch dims, got {xyz.shape}")
    return xyz @ xp.swapaxes(R, -1, -2) + t[..., None, :]


def _assemble(xp, R, t):
    t = xp.broadcast_to(t, R.shape[:-2] + (3,)).astype(R.dtype)
    top = xp.concatenate([R, t[..., :, None]], axis=-1)
    bottom = xp.broadcast_to(xp.asarray([0.0, 0.0, 0.0, 1.0], R.dtype), R.shape[:-2] + (1, 4))
    return xp.concatenate([top, bottom], axis=-2)


def se3_from_quaternion(q_xyzw, t):
    """Transform from a scalar-last unit quaternion and a translation.

    Args:
      q_xyzw: [..., 4] (qx, qy, qz, qw); normalised here, so any non-zero scale is accepted.
      t: [..., 3] translation, metres.

    Returns:
      [..., 4, 4].
    """
    xp = _xp(q_xyzw, t)
    q, t = _float(xp, q_xyzw), _float(xp, t)
    if q.shape[-1:] != (4,) or t.shape[-1:] != (3,):
        raise ValueError(f"se3_from_quaternion: expected q [..., 4] and t [..., 3], got {q.shape} and {t.shape}")
    dtype = xp.result_type(q.dtype, t.dtype)
    q = q.astype(dtype)
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = xp.stack(
        [
            xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            xp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            xp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )
    return _assemble(xp, R, t.astype(dtype))


def se3_from_rpy(roll, pitch, yaw, t):
    """Transform from roll, pitch, yaw (radians) and a translation.

    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``: rotations about the fixed x, then y, then z axes
    (scipy ``Rotation.from_euler('xyz', [roll, pitch, yaw])``, the ALITA and NCLT convention).

    Args:
      roll, pitch, yaw: scalars or [...] arrays, radians.
      t: [..., 3] translation, metres.

    Returns:
      [..., 4, 4].
    """
    xp = _xp(roll, pitch, yaw, t)
    r, p, y, t = (_float(xp, v) for v in (roll, pitch, yaw, t))
    if t.shape[-1:] != (3,):
        raise ValueError(f"se3_from_rpy: t must be [..., 3], got shape {t.shape}")
    dtype = xp.result_type(r.dtype, p.dtype, y.dtype, t.dtype)
    r, p, y = xp.broadcast_arrays(r.astype(dtype), p.astype(dtype), y.astype(dtype))
    cr, sr, cp, sp, cy, sy = xp.cos(r), xp.sin(r), xp.cos(p), xp.sin(p), xp.cos(y), xp.sin(y)
    R = xp.stack(
        [
            xp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=-1),
            xp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=-1),
            xp.stack([-sp, cp * sr, cp * cr], axis=-1),
        ],
        axis=-2,
    )
    return _assemble(xp, R, t.astype(dtype))


def se3_relative(T_a, T_b):
    """Pose of b in a's frame: ``inv(T_a) @ T_b``; T_a, T_b [..., 4, 4] (T_world_a, T_world_b)."""
    return se3_compose(se3_invert(T_a), T_b)
