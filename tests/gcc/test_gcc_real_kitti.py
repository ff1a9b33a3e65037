"""Geometric verification on real KITTI scans (sequence 00; facts in ../shared/data/real/README.md).

Positives: (94, 95) and (198, 199), 0.5 m apart. Negatives: pairs at least 20 m apart.
"""

import json
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax import gcc, io
from geoadapt_jax.gcc import core

POSITIVES = [(94, 95), (198, 199)]
NEGATIVES = [(0, 94), (0, 198), (94, 198), (0, 199), (0, 30), (95, 198), (94, 199)]
FRAMES = sorted({i for p in POSITIVES + NEGATIVES for i in p})


def _kitti(real_data):
    root = pathlib.Path(real_data) / "kitti" / "sequences" / "00"
    poses = io.read_kitti_poses(root / "poses.txt", root / "calib.txt")
    return root, poses


@pytest.fixture(scope="module")
def fpfh_clouds(real_data):
    """0.5 m voxels, 1-60 m, 1024 random points each, with unit-norm FPFH features (open3d):
    a hand-made local descriptor standing in for learned local features."""
    o3d = pytest.importorskip("open3d")
    root, poses = _kitti(real_data)
    out = {}
    for i in FRAMES:
        x = io.read_kitti_bin(root / "velodyne" / f"{i:06d}.bin")[:, :3]
        r = np.linalg.norm(x, axis=1)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x[(r > 1) & (r < 60)].astype(np.float64)))
        pc = pc.voxel_down_sample(0.5)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.5, max_nn=30))
        f = o3d.pipelines.registration.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=3.0, max_nn=100))
        p = np.asarray(pc.points, np.float32)
        f = np.asarray(f.data).T.astype(np.float32)
        sel = np.random.default_rng(i).permutation(len(p))[:1024]
        f = f[sel] / (np.linalg.norm(f[sel], axis=1, keepdims=True) + 1e-9)
        out[i] = (p[sel], f)
    return out, poses


@jax.jit
def _sgv_from_features(xa, fa, xb, fb):
    idx, valid, _ = core.match_features(fa, fb)
    ra, rb, cm = core.select_correspondences(idx, valid, xa.shape[0])
    return core.sgv_score(xa[ra], xb[rb], cm, 1.2, 10)


@pytest.mark.real_data
def test_sgv_with_feature_matches_separates_real_pairs(fpfh_clouds):
    clouds, _ = fpfh_clouds
    score = lambda a, b: float(_sgv_from_features(*clouds[a], *clouds[b]))  # noqa: E731
    pos = [score(*p) for p in POSITIVES]
    neg = [score(*p) for p in NEGATIVES]
    assert min(pos) > 2.5 * max(neg), (pos, neg)  # measured: ~0.18-0.21 vs <= 0.04


@pytest.mark.real_data
def test_ground_truth_correspondences_are_consistent(fpfh_clouds):
    from scipy.spatial import cKDTree

    clouds, poses = fpfh_clouds
    for a, b in POSITIVES:
        xa, _ = clouds[a]
        xb, _ = clouds[b]
        t_ab = np.linalg.inv(poses[a]) @ poses[b]  # b's sensor frame -> a's
        xb_in_a = xb @ t_ab[:3, :3].T + t_ab[:3, 3]
        d, j = cKDTree(xb_in_a).query(xa)
        keep = d < 0.5
        assert keep.sum() > 300
        n = int(keep.sum())
        # Exact correspondences (b's points in b's own frame), padded to 1024 slots + mask.
        xa_c = np.zeros((1024, 3), np.float32)
        xb_c = np.zeros((1024, 3), np.float32)
        xa_c[:n], xb_c[:n] = xa[keep], xb[j[keep]]
        cm = np.arange(1024) < n
        good, median = _gt_stats(xa_c, xb_c, cm)
        # Most correspondences sit in the main cluster of M.
        assert float(median) > 0.5
        # Control: the same points with b's rows shuffled are inconsistent.
        shuffled = xb_c.copy()
        shuffled[:n] = xb_c[np.random.default_rng(0).permutation(n)]
        bad, _ = _gt_stats(xa_c, shuffled, cm)
        assert float(good) > 0.5 and float(good) > 10 * float(bad), (good, bad)


@jax.jit
def _gt_stats(xa, xb, cm):
    m = core.consistency_matrix(xa, xb, 1.2, cm)
    prof = core.inlier_profile(core.leading_eigenvector(m, 10, cm), cm)
    return core.sgv_score(xa, xb, cm, 1.2, 10), prof[jnp.sum(cm) // 2]


@pytest.mark.slow
@pytest.mark.real_data
def test_trained_gcc_ranks_real_positives_above_negatives(real_data):
    """Needs a finished run on the simulated urban source: set GEOADAPT_GCC_RUN to its workdir
    (holding checkpoints/pretrain and checkpoints/gcc, e.g. from `make demo`)."""
    workdir = os.environ.get("GEOADAPT_GCC_RUN")
    if not workdir or not os.path.isdir(os.path.join(workdir, "checkpoints", "gcc")):
        pytest.skip("set GEOADAPT_GCC_RUN to a workdir with checkpoints/pretrain and checkpoints/gcc")
    import orbax.checkpoint as ocp

    from geoadapt_jax.data import PreprocessConfig, preprocess_batch
    from geoadapt_jax.models import ModelConfig, embed
    from geoadapt_jax.train import read_checkpoint_meta

    def latest_state(stage):
        d = os.path.join(workdir, "checkpoints", stage)
        step = max(int(s) for s in os.listdir(d) if s.isdigit())
        return ocp.StandardCheckpointer().restore(os.path.abspath(os.path.join(d, str(step), "state")))

    pre_meta = read_checkpoint_meta(os.path.join(workdir, "checkpoints", "pretrain"))
    gcc_meta = read_checkpoint_meta(os.path.join(workdir, "checkpoints", "gcc"))
    model_cfg = ModelConfig.from_config(pre_meta["model"])
    gcc_cfg = gcc.from_config(gcc_meta["gcc"])
    model_params = latest_state("pretrain")["params"]
    gcc_params = latest_state("gcc")["params"]
    pre_cfg = PreprocessConfig.from_config(pre_meta.get("preprocess", {"preset": "kitti", "num_points": model_cfg.num_points}))
    root, _ = _kitti(real_data)
    scans = [io.read_kitti_bin(root / "velodyne" / f"{i:06d}.bin") for i in FRAMES]
    xyz, mask = preprocess_batch(scans, pre_cfg, jax.random.key(0), ids=np.asarray(FRAMES))
    local = embed(model_params, model_cfg, jnp.asarray(xyz), jnp.asarray(mask))["local"]
    row = {f: k for k, f in enumerate(FRAMES)}

    local = np.asarray(local)

    def beta(a, b):
        i, j = row[a], row[b]
        if gcc_cfg.context == "anchor":
            # The anchor-context classifier reads a pair against the anchor's candidate set:
            # here every other listed frame.
            others = [row[f] for f in FRAMES if f != a]
            anchor = {"xyz": xyz[i][None], "feat": local[i][None], "mask": mask[i][None]}
            cands = {"xyz": xyz[others][None], "feat": local[others][None], "mask": mask[others][None]}
            return float(gcc.score_candidate_sets(gcc_params, anchor, cands, gcc_cfg)[0, others.index(j)])
        return float(gcc.pair_likelihood(gcc_params, xyz[i], local[i], mask[i], xyz[j], local[j], mask[j], gcc_cfg))

    pos = [beta(*p) for p in POSITIVES]
    neg = [beta(*p) for p in NEGATIVES]
    print(json.dumps({"positives": pos, "negatives": neg}))
    assert min(pos) > max(neg), (pos, neg)
