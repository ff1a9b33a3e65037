"""A target with a single run (one KITTI sequence, one robot log) is evaluated with the
intra-sequence protocol, every method gets numbers, and the report says which protocol it used.

The one run is the smoke target's two traversals recorded back to back as one folder of scans
(times of the second shifted to start 60 s after the first ends), so it revisits its own route
in reverse. The source stages are taken from the session's smoke workdir (copied), so only the
target's stages run here.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from experiments.common import dataset
from geoadapt_jax import pipeline
from geoadapt_jax.io import read_wild_places_poses, write_wild_places_poses

METHODS = {"scancontext", "source_only", "source_only_sgv", "geoadapt", "geoadapt_sgv", "supervised"}


def _one_run_folder(runs_dir, out):
    out.mkdir()
    times, poses, shift = [], [], 0.0
    for run in sorted(p for p in runs_dir.iterdir() if p.is_dir()):
        t, T = read_wild_places_poses(run / "poses_aligned.csv")
        if times:
            shift = times[-1][-1] + 60.0 - t[0]
        for ti in t:
            shutil.copy(run / "Clouds_downsampled" / f"{ti:.6f}.pcd", out / f"{ti + shift:.6f}.pcd")
        times.append(t + shift)
        poses.append(T)
    t, T = np.concatenate(times), np.concatenate(poses)
    write_wild_places_poses(out.parent / "poses.csv", t, T)
    return out, out.parent / "poses.csv", t


@pytest.fixture(scope="module")
def single_run(smoke_run, tmp_path_factory):
    c, work, _ = smoke_run
    tmp = tmp_path_factory.mktemp("single_run")
    runs = next((work.parent / "data").glob("forest_*/Forest"))
    scans, poses, times = _one_run_folder(runs, tmp / "scans")
    cfg = c.copy_and_resolve_references()
    cfg.target = dataset("folder", str(scans), "one-run forest", poses=str(poses))
    w = tmp / "work"
    for part in ("stages/pretrain.json", "stages/gcc.json"):
        (w / part).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(work / part, w / part)
    for stage in ("pretrain", "gcc"):
        shutil.copytree(work / "checkpoints" / stage, w / "checkpoints" / stage)
        shutil.copytree(work / "bundles" / stage, w / "bundles" / stage)
    results = pipeline.run_experiment(cfg, w)
    return cfg, w, results, times


def test_single_run_target_uses_the_intra_sequence_protocol(single_run, capsys):
    cfg, w, results, times = single_run
    assert results["protocol"]["kind"] == "intra_sequence" and results["protocol"]["runs"] == 1
    assert results["protocol"]["time_window_s"] == 30.0
    assert results["protocol"]["queries"] == int(np.sum(times - times.min() >= 30.0))
    assert set(results["methods"]) == METHODS
    for m, rec in results["methods"].items():
        for k in ("R@1", "R@5", "R@1%", "F1max"):
            assert np.isfinite(rec[k]) and 0.0 <= rec[k] <= (100.0 if k != "F1max" else 1.0), (m, k, rec)
        assert rec["num_revisits"] > 0
    report = (w / "report.md").read_text()
    assert "Intra-sequence (LoGG3D-Net's protocol; the target has a single run)" in report
    assert f"{results['methods']['scancontext']['R@1']:.2f}" in report
    # The reverse traversal is a revisit of the forward one: ScanContext (rotation-invariant)
    # finds most of them, so the numbers are not an empty table of zeros.
    assert results["methods"]["scancontext"]["R@1"] > 50.0
    on_disk = json.loads((w / "stages" / "evaluate.json").read_text())
    assert on_disk["protocol"] == "intra_sequence"
    assert "stage pretrain" not in capsys.readouterr().out  # the copied source stages were reused


def test_intra_sequence_revisits_match_a_brute_force_count(single_run):
    _, _, results, times = single_run
    from geoadapt_jax.data import load_folder

    cfg = single_run[0]
    ds = load_folder(cfg.target.root, poses=cfg.target.args.poses)
    pos, t = ds.positions(), ds.timestamps
    want = 0
    for i in range(len(t)):
        if t[i] - t.min() < 30.0:
            continue
        older = t <= t[i] - 30.0
        want += bool(np.any(older & (np.linalg.norm(pos[:, :2] - pos[i, :2], axis=1) <= 3.0)))
    assert results["methods"]["source_only"]["num_revisits"] == want > 0


def test_protocol_errors_name_the_target(smoke_run):
    c, _, _ = smoke_run
    from geoadapt_jax.data import load_synthetic

    target = load_synthetic(next((smoke_run[1].parent / "data").glob("forest_*")))
    cfg = c.copy_and_resolve_references()
    cfg.eval.protocol = "intra_sequence"
    with pytest.raises(ValueError, match="intra-sequence protocol reads one run"):
        pipeline.eval_protocol(target, cfg)
    target.splits = {"train": target.splits["train"], "database": target.splits["database"]}
    cfg.eval.protocol = "auto"
    with pytest.raises(ValueError, match="has no query clouds.*test_regions"):
        pipeline.eval_protocol(target, cfg)
