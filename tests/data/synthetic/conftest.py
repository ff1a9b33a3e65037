"""Shared fixtures of the synthetic-world tests: tiny worlds and one small noise-free sensor.

The caster compiles once per (sensor, config, terrain kind); the fixtures are session-scoped and
reused so the whole set pays for only a handful of compilations.
"""

import dataclasses

import numpy as np
import pytest

from geoadapt_jax.data.synthetic import SENSORS, CastConfig, make_world


@pytest.fixture(scope="session")
def tiny_sensor():
    """VLP-16 beams, 90 columns, no range noise and no dropout (exact returns)."""
    return dataclasses.replace(SENSORS["vlp16"], name="vlp16_tiny", azimuth_steps=90, range_noise=0.0, dropout=0.0)


@pytest.fixture(scope="session")
def tiny_config():
    return CastConfig(capacity=256)


@pytest.fixture(scope="session")
def urban_world():
    return make_world("urban", 3, route_length=250.0)


@pytest.fixture(scope="session")
def forest_world():
    return make_world("forest", 3, route_length=250.0)


def residual_to_primitive(prims, idx, points):
    """Independent float64 oracle: |N(u) - 1| * min(half) for the unit-ball norm N of each kind.

    points: [n, 3] world metres; idx: [n] primitive indices. Zero exactly on the surface.
    """
    u = np.einsum("nji,nj->ni", prims.rot[idx], points - prims.center[idx]) / prims.half[idx]
    box = np.abs(u).max(1)
    cyl = np.maximum(np.hypot(u[:, 0], u[:, 1]), np.abs(u[:, 2]))
    ell = np.linalg.norm(u, axis=1)
    norm = np.select([prims.kind[idx] == 0, prims.kind[idx] == 1], [box, cyl], ell)
    return np.abs(norm - 1.0) * prims.half[idx].min(1)


def world_points(scan, pose):
    """[n, 3] world coordinates of the scan's valid returns under T_world_sensor `pose`."""
    xyz = scan.xyz[scan.valid].astype(np.float64)
    return xyz @ pose[:3, :3].T + pose[:3, 3]


@pytest.fixture(scope="session")
def surface_residual():
    return residual_to_primitive


@pytest.fixture(scope="session")
def to_world():
    return world_points
