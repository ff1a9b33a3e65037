"""Shared fixtures of the own-data tests: a tiny folder of simulated scans with a planted revisit,
and a tiny randomly initialised bundle.

The folder holds 8 scans along a forest route (HDL-64E, 1 s apart, about 1.5 m apart) and, 100 s
later, one more scan from scan 5's place, offset by (1.5, -1.0) m and turned by 15 degrees: the
planted revisit. `poses.txt` (KITTI rows of T_world_sensor) lies beside the scans.
"""

import pathlib

import jax
import numpy as np
import pytest

REVISIT_OF = 5
TIMES = [float(t) for t in range(8)] + [100.0]


def _yaw(deg, t=(0.0, 0.0, 0.0)):
    a = np.deg2rad(deg)
    m = np.eye(4)
    m[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    m[:3, 3] = t
    return m


@pytest.fixture(scope="session")
def scene(tmp_path_factory):
    """{"dir": folder of .bin scans, "poses": [9, 4, 4] T_world_sensor, "poses_file", "times"}."""
    from geoadapt_jax import io
    from geoadapt_jax.data import synthetic as syn

    root = tmp_path_factory.mktemp("own_data")
    scans = root / "scans"
    scans.mkdir()
    world = syn.make_world("forest", 0, route_length=200.0)
    run = syn.make_runs(world, 1, 12, 0, "hdl64")[0]
    poses = [run.poses[i] for i in range(8)] + [run.poses[REVISIT_OF] @ _yaw(15.0, (1.5, -1.0, 0.0))]
    caster = syn.ScanCaster(*world.primitives_for_run(0), world.terrain, "hdl64")
    for i, (p, t) in enumerate(zip(poses, TIMES)):
        pts = caster.cast(p, jax.random.key(100 + i)).points()
        io.write_kitti_bin(scans / f"{t:010.3f}.bin", pts)
    poses = np.stack(poses)
    pf = root / "poses.txt"
    np.savetxt(pf, poses[:, :3, :].reshape(-1, 12))
    return {"dir": scans, "poses": poses, "poses_file": pf, "times": np.array(TIMES), "root": root}


def make_bundle(path, num_corr=1024, seed=0, num_points=1024):
    from geoadapt_jax.checkpoints import save_bundle
    from geoadapt_jax.data import PreprocessConfig
    from geoadapt_jax.gcc import GCCConfig, init_gcc
    from geoadapt_jax.models import ModelConfig, init_model

    mc = ModelConfig.tiny(num_points=num_points)
    pc = PreprocessConfig.for_dataset("synthetic", num_points=num_points)
    gc = GCCConfig(num_corr=num_corr)
    key = jax.random.key(seed)
    save_bundle(path, mc, pc, init_model(jax.random.fold_in(key, 0), mc), gc, init_gcc(jax.random.fold_in(key, 1), gc),
                meta={"made_by": "tests"})
    return pathlib.Path(path)


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory):
    return make_bundle(tmp_path_factory.mktemp("bundle") / "tiny")


def rot_err_deg(a, b):
    e = np.linalg.inv(a) @ b
    return float(np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1))))
