"""Analytic scene primitives (boxes, capped cylinders, ellipsoids) and the terrain heightfield.

Every primitive is an oriented solid given by a centre, a rotation (local to world) and three
half-extents. In its scaled local frame ``u = R^T (x - c) / half`` each kind is a unit solid:

  box        max(|u_x|, |u_y|, |u_z|) <= 1
  cylinder   max(sqrt(u_x^2 + u_y^2), |u_z|) <= 1    (axis along local z, capped)
  ellipsoid  |u| <= 1

so one ray test (a quadric ``sum_i q_i u_i^2 <= 1`` intersected with slabs ``|u_i| <= 1``) covers
all three; `KIND_QUADRIC` and `KIND_SLAB` say which constraints a kind uses. The terrain is a
height function ``z = base + sum_k amp_k sin(wave_k . (x, y) + phase_k)`` (a flat plane when it
has no terms). This module is host-side numpy (float64); the jitted ray test lives in
`raycast`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

BOX, CYLINDER, ELLIPSOID = 0, 1, 2
KIND_NAMES = ("box", "cylinder", "ellipsoid")
# [kind, axis]: 1 where the quadric / the slab |u_axis| <= 1 constrains that kind.
KIND_QUADRIC = np.array([[0, 0, 0], [1, 1, 0], [1, 1, 1]], np.float32)
KIND_SLAB = np.array([[1, 1, 1], [0, 0, 1], [0, 0, 0]], np.float32)

# Diffuse reflectivity per material, in [0, 1]; the sensor scales it by the incidence cosine.
MATERIALS: dict[str, float] = {
    "asphalt": 0.10, "concrete": 0.40, "brick": 0.30, "glass": 0.08, "metal": 0.55,
    "painted": 0.60, "bark": 0.28, "foliage": 0.45, "wood": 0.33, "rock": 0.30,
    "soil": 0.22, "grass": 0.35, "cloth": 0.35,
}
MATERIAL_IDS = {name: i for i, name in enumerate(MATERIALS)}
REFLECTIVITY = np.array(list(MATERIALS.values()), np.float32)

# Per-run change classes (see `World.primitives_for_run` and `revisits`): the first four are in
# every world; the others are added to a run's scene by the revisit changes.
STATIC, CAR, BUSH, CANOPY = 0, 1, 2, 3
TREE_NEW, TRAFFIC, PEDESTRIAN, CLUTTER, FERN = 4, 5, 6, 7, 8


class Primitives(NamedTuple):
    """A set of P primitives (host numpy).

    center: [P, 3] float64, world metres.
    rot: [P, 3, 3] float64, local-to-world rotation (columns are the local axes).
    half: [P, 3] float64, half-extents (box) / radii (cylinder x, y; half-length z) / semi-axes.
    kind: [P] int32, BOX, CYLINDER or ELLIPSOID.
    material: [P] int32, index into MATERIALS.
    change: [P] int8, per-run change class (STATIC, CAR, BUSH, CANOPY; a run's additions: TREE_NEW,
      TRAFFIC, PEDESTRIAN, CLUTTER, FERN).
    """

    center: np.ndarray
    rot: np.ndarray
    half: np.ndarray
    kind: np.ndarray
    material: np.ndarray
    change: np.ndarray

    @property
    def count(self) -> int:
        return int(self.kind.shape[0])

    def bounding_radius(self) -> np.ndarray:
        """[P] float64, radius of a sphere about `center` that contains the primitive."""
        corner = np.linalg.norm(self.half, axis=1)
        return np.where(self.kind == ELLIPSOID, self.half.max(axis=1), corner)

    def take(self, idx: np.ndarray) -> "Primitives":
        return Primitives(*(a[idx] for a in self))


def rot_z(yaw: np.ndarray) -> np.ndarray:
    """[n, 3, 3] rotations about world z by `yaw` ([n] radians)."""
    yaw = np.asarray(yaw, np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_y(pitch: np.ndarray) -> np.ndarray:
    """[n, 3, 3] rotations about y by `pitch` ([n] radians)."""
    pitch = np.asarray(pitch, np.float64)
    c, s = np.cos(pitch), np.sin(pitch)
    z, o = np.zeros_like(pitch), np.ones_like(pitch)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


class PrimitiveBuilder:
    """Accumulates primitives in vectorised chunks, then freezes them into `Primitives`."""

    def __init__(self):
        self._parts: list[tuple] = []

    def add(self, kind: int, center, half, *, rot=None, yaw=None, material: str, change: int = STATIC):
        """Adds n primitives of one kind: center [n, 3], half [n, 3], rot [n, 3, 3] or yaw [n]."""
        center = np.atleast_2d(np.asarray(center, np.float64))
        n = center.shape[0]
        if n == 0:
            return
        half = np.broadcast_to(np.asarray(half, np.float64), (n, 3))
        if rot is None:
            rot = rot_z(np.zeros(n) if yaw is None else np.broadcast_to(yaw, (n,)))
        rot = np.broadcast_to(np.asarray(rot, np.float64), (n, 3, 3))
        if np.any(half <= 0):
            raise ValueError(f"primitive half-extents must be positive, got min {half.min()}")
        self._parts.append((center, rot, half, np.full(n, kind, np.int32),
                            np.full(n, MATERIAL_IDS[material], np.int32), np.full(n, change, np.int8)))

    def build(self) -> Primitives:
        if not self._parts:
            return Primitives(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.ones((0, 3)),
                              np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.int8))
        return Primitives(*(np.concatenate(cols) for cols in zip(*self._parts)))


@dataclasses.dataclass(frozen=True)
class Terrain:
    """Heightfield ``z = base + sum_k amp[k] sin(wave[k] . xy + phase[k])`` (flat when K = 0).

    amp: [K] float64 metres; wave: [K, 2] float64 rad/m; phase: [K] float64 rad;
    material: index into MATERIALS.
    """

    base: float
    amp: np.ndarray
    wave: np.ndarray
    phase: np.ndarray
    material: int

    def height(self, xy: np.ndarray) -> np.ndarray:
        """xy: [..., 2] float64 world metres -> [...] float64 ground height."""
        xy = np.asarray(xy, np.float64)
        arg = xy @ self.wave.T + self.phase
        return self.base + np.sin(arg) @ self.amp

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        """xy: [..., 2] -> [..., 2] float64, (dz/dx, dz/dy)."""
        xy = np.asarray(xy, np.float64)
        arg = xy @ self.wave.T + self.phase
        return (np.cos(arg) * self.amp) @ self.wave

