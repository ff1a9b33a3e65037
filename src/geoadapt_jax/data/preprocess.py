"""From a raw scan of any size to the fixed-size padded cloud the model sees.

    raw [n, 4] --host: drop non-finite, pad/subsample to cfg.capacity--> [capacity, 3] + mask
      --jit: range_crop -> voxel_downsample -> sample_or_pad--> xyz [num_points, 3] + mask

The host step gives every scan the same shape, so the jitted program compiles once per
``PreprocessConfig`` (and batch size), whatever the scan sizes. A scan with more raw points than
``capacity`` is randomly subsampled on the host (before voxelisation) rather than growing the
buffer; pick a capacity above the sensor's points per scan (the presets do).

Per-dataset presets (``PreprocessConfig.for_dataset``), voxel size and ranges in metres:

| preset | voxel | range | num_points | capacity | why |
|---|---|---|---|---|---|
| kitti | 0.1 | 1-80 | 4096 | 131072 | LoGG3D-Net voxel; HDL-64E ~124k points, reaches ~80 m |
| mulran | 0.1 | 1-100 | 4096 | 65536 | OS1-64 is 64 x 1024 points |
| nclt | 0.1 | 1-100 | 4096 | 65536 | HDL-32E |
| alita | 0.1 | 0.5-100 | 4096 | 65536 | VLP-16 |
| wild_places | 0.5 | 0.1-180 | 4096 | 131072 | the Wild-Places/LoGG3D-Net setting; submaps are dense |
| synthetic | 0.5 | 0.1-100 | 1024 | 65536 | the simulated demo (~1-4k voxels a scan) |
| kitti_bev | 0.4 | 0.1-45 | 4096 | 16384 | BEV images lifted by io.read_bev_png: already on a 0.4 m grid, ~5k points, +-30 m |

The 1 m minimum range drops returns from the vehicle itself; 4096 points (not LoGG3D-Net's
35,000 voxels) is what a padded-point encoder can afford. Intensity is ignored everywhere
(REFERENCE: Wild-Places ignores it, and the sources' intensities are not comparable).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax.ops import pad_points, range_crop, sample_or_pad, voxel_downsample

__all__ = ["PreprocessConfig", "host_finish", "host_reduce", "pad_raw", "preprocess_batch", "preprocess_scan",
           "voxel_downsample_np"]


@dataclasses.dataclass(frozen=True)
class PreprocessConfig:
    """Static preprocessing hyperparameters (hashable; one compiled program per config).

    voxel_size: metres; 0 disables voxelisation.
    min_range, max_range: 3-D range crop, metres (inclusive).
    num_points: N, points per output cloud.
    capacity: raw-point buffer; scans with more points are subsampled on the host.
    use_intensity: must be False: the voxel op averages coordinates only, and every protocol
      here ignores intensity.
    backend: "host" (numpy on the loading thread; the default for data pipelines, since a
      sort-based voxel grid in numpy is several times faster than the jitted one on CPU) or
      "jax" (one jitted program; use it where the cloud is already on an accelerator). Both
      give the same voxel centroids; the random subsample to num_points differs between them
      but each is a deterministic function of (scan, key).
    """

    voxel_size: float = 0.1
    min_range: float = 1.0
    max_range: float = 100.0
    num_points: int = 4096
    capacity: int = 131072
    use_intensity: bool = False
    backend: str = "host"

    def __post_init__(self):
        if self.use_intensity:
            raise NotImplementedError(
                "PreprocessConfig(use_intensity=True): intensity is not carried through voxelisation "
                "(voxel_downsample averages xyz only) and no protocol of this project uses it"
            )
        if self.voxel_size < 0 or not 0 <= self.min_range < self.max_range:
            raise ValueError(
                f"PreprocessConfig: need voxel_size >= 0 and 0 <= min_range < max_range, got "
                f"voxel_size={self.voxel_size}, range=({self.min_range}, {self.max_range})"
            )
        if self.backend not in ("host", "jax"):
            raise ValueError(f"PreprocessConfig.backend must be 'host' or 'jax', got {self.backend!r}")
        if self.num_points < 1 or self.capacity < 1:
            raise ValueError(f"PreprocessConfig: num_points and capacity must be >= 1, got {self.num_points}, {self.capacity}")

    @classmethod
    def for_dataset(cls, name: str, **overrides) -> "PreprocessConfig":
        """The preset of a dataset (table in the module docstring), with overrides."""
        key = name.lower().replace("-", "_")
        if key.startswith("wild_places"):
            key = "wild_places"
        elif key.startswith("synthetic"):
            key = "synthetic"
        if key not in _PRESETS:
            raise KeyError(f"no preprocessing preset for {name!r}; known: {sorted(_PRESETS)}")
        return dataclasses.replace(_PRESETS[key], **overrides)

    @classmethod
    def from_config(cls, cd) -> "PreprocessConfig":
        """From an ml-collections ConfigDict (or dict); a ``preset`` key selects the base."""
        d = dict(cd)
        preset = d.pop("preset", None)
        return cls.for_dataset(preset, **d) if preset else cls(**d)


_PRESETS = {
    "kitti": PreprocessConfig(0.1, 1.0, 80.0, 4096, 131072),
    "mulran": PreprocessConfig(0.1, 1.0, 100.0, 4096, 65536),
    "nclt": PreprocessConfig(0.1, 1.0, 100.0, 4096, 65536),
    "alita": PreprocessConfig(0.1, 0.5, 100.0, 4096, 65536),
    "wild_places": PreprocessConfig(0.5, 0.1, 180.0, 4096, 131072),
    "synthetic": PreprocessConfig(0.5, 0.1, 100.0, 1024, 65536),
    "kitti_bev": PreprocessConfig(0.4, 0.1, 45.0, 4096, 16384),
}


def _one(cfg: PreprocessConfig, key, pts, mask):
    m = range_crop(pts, mask, cfg.min_range, cfg.max_range)
    if cfg.voxel_size > 0:
        pts, m = voxel_downsample(pts, m, cfg.voxel_size)
    return sample_or_pad(key, pts, m, cfg.num_points)


@functools.lru_cache(maxsize=None)
def _program(cfg: PreprocessConfig):
    return jax.jit(functools.partial(_one, cfg))


@functools.lru_cache(maxsize=None)
def _batch_program(cfg: PreprocessConfig):
    return jax.jit(jax.vmap(functools.partial(_one, cfg)))


def _as_key(key_or_seed):
    if isinstance(key_or_seed, (int, np.integer)):
        return jax.random.key(int(key_or_seed))
    return key_or_seed


def _host_rng(key) -> np.random.Generator:
    # Only used when a scan overflows the capacity: derive the host subsample from the same key
    # so the whole pipeline stays a function of (scan, key).
    return np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())


def pad_raw(points: np.ndarray, capacity: int, key=None) -> tuple[np.ndarray, np.ndarray, int]:
    """Host step: [n, >=3] raw points -> ([capacity, 3] float32, [capacity] bool, dropped).

    Non-finite rows are removed first (they would poison every reduction in jit); ``dropped``
    counts rows left out because the scan exceeded ``capacity``.
    """
    pts = np.asarray(points, np.float32)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"preprocess: points must be [n, 3|4], got shape {pts.shape}")
    pts = pts[:, :3]
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        pts = pts[finite]
    rng = _host_rng(key) if (key is not None and pts.shape[0] > capacity) else None
    return pad_points(pts, capacity, rng)


def voxel_downsample_np(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """Per-voxel centroids of ``xyz`` [n, 3] (numpy), in lexicographic voxel-key order.

    The host twin of ``ops.voxel_downsample`` (same voxels, same order), computed with one
    ``np.unique`` over packed integer keys and ``np.bincount`` sums in float64.
    """
    if xyz.shape[0] == 0:
        return np.zeros((0, 3), np.float32)
    cells = np.floor(xyz.astype(np.float64) / voxel_size).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    lin = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, inv, counts = np.unique(lin, return_inverse=True, return_counts=True)
    out = np.stack([np.bincount(inv, weights=xyz[:, d].astype(np.float64), minlength=counts.size)
                    for d in range(3)], axis=1)
    return (out / counts[:, None]).astype(np.float32)


def host_reduce(points: np.ndarray, cfg: PreprocessConfig) -> np.ndarray | None:
    """The deterministic part of host preprocessing: [m, 3] float32 finite points within
    min_range..max_range, voxel-downsampled; None when the scan has more finite points than
    ``capacity`` (its random cap to the buffer comes first, so there is nothing key-free to keep).

    ``host_finish(host_reduce(p, cfg), cfg, key)`` equals ``preprocess_scan(p, cfg, key)`` with the
    host backend whenever the first is not None (tests/data/test_preprocess_cache.py).
    """
    pts = _host_points(points)
    if pts.shape[0] > cfg.capacity:
        return None
    return _host_crop_voxel(pts, cfg)


def host_finish(reduced: np.ndarray, cfg: PreprocessConfig, key, rng=None) -> tuple[np.ndarray, np.ndarray]:
    """The random part of host preprocessing: reduced points [m, 3] (from `host_reduce`) ->
    (xyz [num_points, 3] float32, mask [num_points] bool), a subsample of num_points drawn with
    `key` when m > num_points, zero-padded otherwise."""
    pts, n = reduced, cfg.num_points
    if pts.shape[0] > n:
        rng = rng or _host_rng(key)
        pts = pts[np.sort(rng.choice(pts.shape[0], n, replace=False))]
    xyz = np.zeros((n, 3), np.float32)
    mask = np.zeros(n, bool)
    xyz[: pts.shape[0]] = pts
    mask[: pts.shape[0]] = True
    return xyz, mask


def _host_points(points) -> np.ndarray:
    pts = np.asarray(points, np.float32)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"preprocess: points must be [n, 3|4], got shape {pts.shape}")
    pts = pts[:, :3]
    return pts[np.isfinite(pts).all(axis=1)]


def _host_crop_voxel(pts: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    r = np.linalg.norm(pts, axis=1)
    pts = pts[(r >= cfg.min_range) & (r <= cfg.max_range)]
    if cfg.voxel_size > 0:
        pts = voxel_downsample_np(pts, cfg.voxel_size)
    return pts


def _host_one(points: np.ndarray, cfg: PreprocessConfig, key, reduced: np.ndarray | None = None):
    if reduced is not None:
        return host_finish(reduced, cfg, key)
    pts = _host_points(points)
    rng = None
    if pts.shape[0] > cfg.capacity:  # same contract as the jax path: cap the raw buffer first
        rng = _host_rng(key)
        pts = pts[np.sort(rng.choice(pts.shape[0], cfg.capacity, replace=False))]
    return host_finish(_host_crop_voxel(pts, cfg), cfg, key, rng)


def preprocess_scan(points: np.ndarray, cfg: PreprocessConfig, key=0) -> tuple[jax.Array, jax.Array]:
    """One raw scan -> fixed-size cloud.

    Args:
      points: [n, 3|4] float (x, y, z metres, sensor frame; intensity ignored).
      cfg: PreprocessConfig.
      key: PRNG key or int seed, consumed by the random subsample to ``num_points``.

    Returns:
      xyz: [num_points, 3] float32 metres, valid rows first, padded rows zero.
      mask: [num_points] bool.
      (numpy arrays with the host backend, jax arrays with the jax backend.)
    """
    key = _as_key(key)
    if cfg.backend == "host":
        return _host_one(points, cfg, key)
    padded, mask, _ = pad_raw(points, cfg.capacity, key)
    return _program(cfg)(key, padded, mask)


def preprocess_batch(
    scans: Sequence[np.ndarray], cfg: PreprocessConfig, key=0, ids: Sequence[int] | None = None,
    reduced: Sequence[np.ndarray | None] | None = None,
) -> tuple[jax.Array, jax.Array]:
    """A list of raw scans -> ([B, num_points, 3], [B, num_points]) in one jitted call.

    Row i uses the key ``fold_in(key, ids[i])`` (ids default 0..B-1), so it equals
    ``preprocess_scan(scans[i], cfg, fold_in(key, ids[i]))``: a cloud's result does not depend
    on which batch it travels in when ids are dataset indices.

    reduced: optional, one entry per scan: `host_reduce(scans[i], cfg)` computed earlier (a
      cache's), or None to compute it; the host backend only. Where an entry is given, its scan
      is not read (it may be None).
    """
    if reduced is not None and cfg.backend != "host":
        raise ValueError(f"preprocess_batch: reduced clouds are for the host backend, the config's is {cfg.backend!r}")
    key = _as_key(key)
    ids = np.arange(len(scans)) if ids is None else np.asarray(ids, np.int64)
    if len(ids) != len(scans) or len(scans) == 0:
        raise ValueError(f"preprocess_batch: need >= 1 scan and one id per scan, got {len(scans)} scans, {len(ids)} ids")
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(ids, jnp.uint32))
    if cfg.backend == "host":
        red = [None] * len(scans) if reduced is None else list(reduced)
        if len(red) != len(scans):
            raise ValueError(f"preprocess_batch: {len(red)} reduced entries for {len(scans)} scans (expected one per scan)")
        rows = [_host_one(s, cfg, keys[i], red[i]) for i, s in enumerate(scans)]
        return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])
    pads, masks = [], []
    for i, s in enumerate(scans):
        p, m, _ = pad_raw(s, cfg.capacity, keys[i] if np.asarray(s).shape[0] > cfg.capacity else None)
        pads.append(p)
        masks.append(m)
    return _batch_program(cfg)(keys, np.stack(pads), np.stack(masks))
