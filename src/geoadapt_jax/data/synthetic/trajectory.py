"""Runs (traversals) along a world's route: poses and timestamps of every scan.

Every run covers the same stretch of route, so every place is revisited in every run. Odd runs
drive it in reverse; each run keeps to its own side (the world's lane offset, mirrored when
reversed) with a per-run wobble, and its own speed profile, so scans of two runs never sit at
the same spots. Poses are T_world_sensor (x forward along the motion, z up, tilted with the
terrain on slopes). With the world's "lateral" revisit change each run also keeps to its own
line within the lane or track; with "sensor" its sensor sits a few centimetres higher or lower
and a degree tilted against the platform, and the poses are those of the sensor as mounted, so
ground truth stays exact (`revisits`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from geoadapt_jax.data.synthetic import revisits
from geoadapt_jax.data.synthetic.revisits import SensorEffects
from geoadapt_jax.data.synthetic.sensors import Sensor, get_sensor

_EPOCH = 1.6e9  # seconds; run r starts about r weeks after this


@dataclasses.dataclass
class Run:
    """One traversal.

    poses: [S, 4, 4] float64 T_world_sensor; timestamps: [S] float64 seconds;
    arc: [S] float64 metres along the route; reverse: driven against the route direction;
    offset: [S] float64 metres left of the route centreline.
    sensor: the run's `revisits.SensorEffects` (mounting offsets, already in `poses`; extra
      range noise and dropout, applied when its scans are cast).
    """

    poses: np.ndarray
    timestamps: np.ndarray
    arc: np.ndarray
    reverse: bool
    offset: np.ndarray
    sensor: SensorEffects = SensorEffects()


class Polyline:
    """Arc-length parametrisation of a [M, 2] polyline."""

    def __init__(self, pts: np.ndarray):
        self.pts = np.asarray(pts, np.float64)
        seg = np.linalg.norm(np.diff(self.pts, axis=0), axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.cum[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points [n, 2] and unit tangents [n, 2] at arc lengths s [n] (clipped to the line)."""
        s = np.clip(np.asarray(s, np.float64), 0.0, self.length)
        k = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.pts) - 2)
        a, b = self.pts[k], self.pts[k + 1]
        seg = self.cum[k + 1] - self.cum[k]
        frac = ((s - self.cum[k]) / np.where(seg > 0, seg, 1.0))[:, None]
        tangent = (b - a) / np.where(seg > 0, seg, 1.0)[:, None]
        return a + frac * (b - a), tangent


def covered_length(world, scans_per_run: int) -> float:
    """Metres of route that runs of `scans_per_run` scans cover."""
    return scans_per_run * world.spacing


def _smooth_noise(rng, n: int, corr: float) -> np.ndarray:
    """[n] zero-mean, unit-ish variance noise correlated over about `corr` samples."""
    x = rng.normal(0, 1, n + 4 * int(corr) + 1)
    k = np.exp(-0.5 * (np.arange(-2 * int(corr), 2 * int(corr) + 1) / max(corr, 1e-3)) ** 2)
    y = np.convolve(x, k / np.sqrt(np.sum(k ** 2)), mode="valid")
    return y[:n]


def _orientation(world, xy: np.ndarray, heading: np.ndarray, rng, tilt_jitter: float) -> np.ndarray:
    """[n, 3, 3] sensor-to-world rotations: x along `heading`, z between vertical and the ground normal."""
    n = len(xy)
    grad = world.terrain.gradient(xy) if len(world.terrain.amp) else np.zeros((n, 2))
    normal = np.concatenate([-grad, np.ones((n, 1))], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    z = 0.6 * normal + 0.4 * np.array([0.0, 0.0, 1.0])  # the platform follows the slope in part
    z += rng.normal(0, tilt_jitter, (n, 3))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    fwd = np.stack([np.cos(heading), np.sin(heading), np.zeros(n)], 1)
    x = fwd - np.sum(fwd * z, 1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def make_runs(world, runs: int, scans_per_run: int, seed: int, sensor: Sensor | str) -> list[Run]:
    """`runs` traversals of `scans_per_run` scans each over the first `covered_length` m of the route.

    The world's `changes` ("lateral", "sensor") shape the runs; each draws from its own stream of
    `seed` and the run, so under "v1" the runs are generator version 1's.
    """
    sensor = get_sensor(sensor)
    if runs < 1 or scans_per_run < 2:
        raise ValueError(f"need runs >= 1 and scans_per_run >= 2, got runs={runs}, scans_per_run={scans_per_run}")
    line = Polyline(world.route)
    length = covered_length(world, scans_per_run)
    if length > line.length:
        raise ValueError(
            f"{world.name} route is {line.length:.0f} m but {scans_per_run} scans at {world.spacing} m need "
            f"{length:.0f} m; make the world with a longer route_length"
        )
    out = []
    for r in range(runs):
        rng = np.random.default_rng([seed, 31, r])
        reverse = r % 2 == 1
        # Scan spacing varies smoothly (speed changes) between about 0.7x and 1.3x the mean.
        inc = np.clip(1.0 + 0.25 * _smooth_noise(rng, scans_per_run - 1, 8.0), 0.7, 1.3)
        start = rng.uniform(0.0, 0.6 * world.spacing)
        end = rng.uniform(0.0, 0.6 * world.spacing)
        s = start + np.concatenate([[0.0], np.cumsum(inc)]) * ((length - start - end) / np.sum(inc))
        if reverse:
            s = length - s
        xy, tangent = line.at(s)
        left = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
        side = 1.0 if reverse else -1.0  # keep right of the direction of travel
        offset = side * world.lane_offset + rng.normal(0, 0.1) + 0.15 * _smooth_noise(rng, scans_per_run, 20.0)
        offset = revisits.lateral_offset(world.changes, world.name, seed, r, side, offset, _smooth_noise)
        xy = xy + left * offset[:, None]
        heading = np.arctan2(tangent[:, 1], tangent[:, 0]) + (np.pi if reverse else 0.0)
        heading = heading + np.deg2rad(1.0) * _smooth_noise(rng, scans_per_run, 5.0)
        jitter = np.deg2rad(1.5 if len(world.terrain.amp) else 0.3)
        rot = _orientation(world, xy, heading, rng, jitter)
        effects = revisits.sensor_effects(world.changes, seed, r)
        if effects != SensorEffects():
            rot = rot @ revisits.tilt_rotation(effects.tilt_deg)  # the sensor tilted on its mount
        ground = world.terrain_for_run(r).height(xy)
        poses = np.tile(np.eye(4), (scans_per_run, 1, 1))
        poses[:, :3, :3] = rot
        poses[:, :3, 3] = np.concatenate([xy, (ground + sensor.mount_height + effects.mount_offset)[:, None]], 1)
        speed = world.speed * rng.uniform(0.85, 1.15)
        travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        t0 = _EPOCH + revisits.run_day(world.changes, r) * 86400.0 + rng.uniform(8, 16) * 3600.0
        out.append(Run(poses, t0 + travelled / speed, s, reverse, offset, effects))
    return out


def held_out_regions(world, scans_per_run: int, fractions=(0.2, 0.5, 0.8), radius: float | None = None):
    """Held-out discs [[x, y, radius], ...] (world metres) centred on the covered route."""
    length = covered_length(world, scans_per_run)
    radius = float(min(30.0, 0.08 * length)) if radius is None else float(radius)
    xy, _ = Polyline(world.route).at(np.asarray(fractions) * length)
    return [[float(x), float(y), radius] for x, y in xy]
