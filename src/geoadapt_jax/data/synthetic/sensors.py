"""Simulated spinning LiDAR sensors: beam tables, resolution, range, noise and mounting.

A `Sensor` is a frozen (hashable) dataclass so that it can be a static argument of the jitted
ray caster: one compilation per sensor and buffer capacity. The vertical beam tables follow the
published fields of view; the horizontal resolutions are demo values chosen so that a scan
voxelised at 0.3-0.5 m keeps a few thousand points (the downstream models use 1-4k), not the
sensors' native rates. Use `dataclasses.replace` to change any of them.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Sensor:
    """One spinning LiDAR.

    Attributes:
      name: short key, also used in dataset directory names (``urban_hdl64``).
      elevations_deg: beam elevations in degrees, top beam first (ring 0).
      azimuth_steps: firings per revolution; column ``a`` looks at azimuth
        ``-pi + (a + 0.5) * 2 pi / azimuth_steps`` in the sensor frame (x forward, z up).
      max_range: metres; returns beyond it are dropped.
      min_range: metres; returns closer than it are dropped (the sensor's own housing).
      range_noise: metres, standard deviation of the Gaussian range error.
      dropout: probability that a valid return is lost.
      mount_height: metres of the sensor origin above the ground under the platform.
    """

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_steps: int
    max_range: float
    min_range: float
    range_noise: float
    dropout: float
    mount_height: float

    def __post_init__(self):
        if len(self.elevations_deg) < 1 or self.azimuth_steps < 1:
            raise ValueError(
                f"sensor {self.name!r}: need at least one beam and one azimuth step, got "
                f"{len(self.elevations_deg)} beams and {self.azimuth_steps} steps"
            )
        if not 0.0 < self.min_range < self.max_range:
            raise ValueError(
                f"sensor {self.name!r}: expected 0 < min_range < max_range, got "
                f"min_range={self.min_range}, max_range={self.max_range}"
            )

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def rays(self) -> int:
        return self.beams * self.azimuth_steps

    def azimuths(self) -> np.ndarray:
        """[A] float64 radians, the column azimuths in the sensor frame."""
        return -np.pi + (np.arange(self.azimuth_steps) + 0.5) * (2.0 * np.pi / self.azimuth_steps)

    def directions(self) -> np.ndarray:
        """[E, A, 3] float64 unit ray directions in the sensor frame (beam-major)."""
        el = np.deg2rad(np.asarray(self.elevations_deg, np.float64))[:, None]
        az = self.azimuths()[None, :]
        return np.stack(
            np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1
        )


def _hdl64_elevations() -> tuple[float, ...]:
    # Two laser blocks: the upper 32 beams are packed about 1/3 degree apart, the lower 32 about
    # 1/2 degree apart, spanning +2.0 to -24.9 degrees as on the HDL-64E.
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.9, 32)
    return tuple(float(round(v, 4)) for v in np.concatenate([upper, lower]))


def _uniform(top: float, bottom: float, n: int) -> tuple[float, ...]:
    return tuple(float(round(v, 4)) for v in np.linspace(top, bottom, n))


SENSORS: dict[str, Sensor] = {
    "hdl64": Sensor("hdl64", _hdl64_elevations(), azimuth_steps=450, max_range=120.0, min_range=2.5,
                    range_noise=0.02, dropout=0.02, mount_height=1.73),
    "os1_64": Sensor("os1_64", _uniform(16.6, -16.6, 64), azimuth_steps=512, max_range=120.0,
                     min_range=0.8, range_noise=0.03, dropout=0.02, mount_height=1.8),
    "hdl32": Sensor("hdl32", _uniform(10.67, -30.67, 32), azimuth_steps=720, max_range=100.0,
                    min_range=1.0, range_noise=0.02, dropout=0.02, mount_height=1.2),
    "vlp16": Sensor("vlp16", _uniform(15.0, -15.0, 16), azimuth_steps=900, max_range=100.0,
                    min_range=0.5, range_noise=0.03, dropout=0.03, mount_height=1.6),
}


def get_sensor(sensor: str | Sensor) -> Sensor:
    """Looks a sensor up by name (or passes a `Sensor` through)."""
    if isinstance(sensor, Sensor):
        return sensor
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; expected one of {sorted(SENSORS)}")
    return SENSORS[sensor]
