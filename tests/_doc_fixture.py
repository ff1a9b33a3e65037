"""The names the documentation's Python blocks may use without defining them (docs/snippets.md).

Built from the real KITTI scans of sequence 00 in ../shared/data/real; `build(real_root, workdir)`
returns a fresh dict of the names per call (arrays are shared, read-only use is expected) and
`prepare_workdir(workdir)` fills a folder for a Markdown file's blocks to run in.
"""

from __future__ import annotations

import functools
import os
import pathlib

import numpy as np

QUERY = 94
DATABASE = (95, 0, 20, 30, 198, 199)
FRAMES = (QUERY,) + DATABASE
# 8 (a, b) frame pairs for batch_a / batch_b: two revisits (0.5 m apart), six distinct places.
PAIRS = ((94, 95), (198, 199), (0, 94), (94, 198), (0, 199), (20, 198), (30, 95), (0, 30))
NUM_POINTS = 1024
VOXEL = 0.5
GLOBAL_BINS = 32


def _kitti(real_root):
    return pathlib.Path(real_root) / "kitti" / "sequences"


@functools.lru_cache(maxsize=1)
def _arrays(real_root: str):
    """Clouds, FPFH features and range histograms of FRAMES (computed once per process).

    Every scan is voxelised at 0.5 m (the kitti preset's range), FPFH is computed on all its
    voxels (the features need the dense neighbourhoods), then NUM_POINTS random voxels are kept.
    """
    from geoadapt_jax import data, io, registration

    seq = _kitti(real_root) / "00"
    scans = {i: io.read_kitti_bin(seq / "velodyne" / f"{i:06d}.bin") for i in FRAMES}
    cfg = data.PreprocessConfig.for_dataset("kitti", voxel_size=VOXEL, num_points=16384)
    dense, dmask = data.preprocess_batch([scans[i] for i in FRAMES], cfg, key=0, ids=list(FRAMES))
    dense, dmask = np.asarray(dense, np.float32), np.asarray(dmask, bool)
    xyz = np.zeros((len(FRAMES), NUM_POINTS, 3), np.float32)
    feat = np.zeros((len(FRAMES), NUM_POINTS, 33), np.float32)
    mask = np.zeros((len(FRAMES), NUM_POINTS), bool)
    for k, (f, x, m) in enumerate(zip(FRAMES, dense, dmask)):
        fp = registration.fpfh_features(x, m, radius=5 * VOXEL)
        keep = np.random.default_rng(f).permutation(np.flatnonzero(m))[:NUM_POINTS]
        xyz[k, : len(keep)], feat[k, : len(keep)], mask[k, : len(keep)] = x[keep], fp[keep], True
    r = np.linalg.norm(xyz, axis=-1)
    glob = np.stack([np.histogram(ri[m], bins=GLOBAL_BINS, range=(0.0, 80.0))[0] for ri, m in zip(r, mask)])
    glob = (glob / np.linalg.norm(glob, axis=1, keepdims=True)).astype(np.float32)
    row = {f: k for k, f in enumerate(FRAMES)}
    return scans, xyz, feat, mask, glob, row


def build(real_root) -> dict:
    """The fixture namespace (docs/snippets.md, "The fixture")."""
    scans, xyz, feat, mask, glob, row = _arrays(str(real_root))
    q, db = row[QUERY], [row[f] for f in DATABASE]
    ia = [row[a] for a, _ in PAIRS]
    ib = [row[b] for _, b in PAIRS]
    ns = {
        "query_xyz": xyz[q], "query_feat": feat[q], "query_mask": mask[q],
        "db_xyz": xyz[db], "db_feat": feat[db], "db_mask": mask[db],
        "query_global": glob[q], "db_global": glob[db],
        "xyz_a": xyz[row[94]], "feat_a": feat[row[94]], "mask_a": mask[row[94]],
        "xyz_b": xyz[row[95]], "feat_b": feat[row[95]], "mask_b": mask[row[95]],
        "batch_a": {"xyz": xyz[ia], "feat": feat[ia], "mask": mask[ia]},
        "batch_b": {"xyz": xyz[ib], "feat": feat[ib], "mask": mask[ib]},
        "stream": [(scans[f], f / 10.0) for f in sorted(FRAMES)],
    }
    return ns


@functools.lru_cache(maxsize=1)
def _bundle(folder: str) -> str:
    """A tiny randomly initialised bundle with a GCC (0.5 m voxels, 1,024 points, num_corr 256)."""
    import jax

    from geoadapt_jax.checkpoints import save_bundle
    from geoadapt_jax.data import PreprocessConfig
    from geoadapt_jax.gcc import GCCConfig, init_gcc
    from geoadapt_jax.models import ModelConfig, init_model

    mc = ModelConfig.tiny(num_points=NUM_POINTS)
    gc = GCCConfig(num_corr=256)
    key = jax.random.key(0)
    # jit: one compilation instead of one per operation (several times faster here).
    params = jax.jit(init_model, static_argnums=1)(jax.random.fold_in(key, 0), mc)
    return save_bundle(pathlib.Path(folder) / "bundle", mc, PreprocessConfig.for_dataset("synthetic", num_points=NUM_POINTS),
                       params, gc, init_gcc(jax.random.fold_in(key, 1), gc), meta={"made_by": "tests/_doc_fixture.py"})


def prepare_workdir(workdir, real_root, bundle_root, with_bundle: bool) -> pathlib.Path:
    """workdir/sequences -> KITTI sequence 00's folder; with_bundle: workdir/runs/robot/bundle ->
    a tiny bundle (made once per process, on first use)."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    os.symlink(_kitti(real_root), workdir / "sequences", target_is_directory=True)
    if with_bundle:
        (workdir / "runs" / "robot").mkdir(parents=True)
        os.symlink(_bundle(str(bundle_root)), workdir / "runs" / "robot" / "bundle", target_is_directory=True)
    return workdir
