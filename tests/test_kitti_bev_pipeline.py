"""The real-target config ``experiments/synthetic_urban_to_kitti_bev.py`` from the command line.

Its ``:smoke`` variant (the default's smoke-sized training, every 10th BEV image of KITTI 05) runs
through ``python -m experiments.run`` on a workdir whose source stages are copied from the
session's smoke run (same source, model and training settings), so only the target's stages run.
Checks: the dataset kind reaches the loader, the intra-sequence protocol counts the revisits a
brute-force search over pose.txt finds, every method is evaluated, ScanContext works on the
lifted clouds.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from _paths import REAL_DATA, REPO_ROOT
from geoadapt_jax import io

BEV05 = REAL_DATA / "kitti_bev" / "05"
METHODS = {"scancontext", "source_only", "source_only_sgv", "geoadapt", "geoadapt_sgv", "supervised"}

pytestmark = pytest.mark.skipif(not (BEV05 / "pose.txt").is_file(), reason=f"real KITTI BEV images not found at {BEV05}")


@pytest.fixture(scope="module")
def bev_smoke(smoke_run, tmp_path_factory):
    _, work, _ = smoke_run
    w = tmp_path_factory.mktemp("bev_smoke") / "work"
    for part in ("stages/pretrain.json", "stages/gcc.json",
                 "pretrain_val.json", "gcc_val.json"):
        if (work / part).is_file():  # the stage markers record the validation files among their outputs
            (w / part).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(work / part, w / part)
    for stage in ("pretrain", "gcc"):
        shutil.copytree(work / "checkpoints" / stage, w / "checkpoints" / stage)
        shutil.copytree(work / "bundles" / stage, w / "bundles" / stage)
    cmd = [sys.executable, "-m", "experiments.run", "--config=experiments/synthetic_urban_to_kitti_bev.py:smoke",
           f"--config.source.root={work.parent / 'data'}", f"--config.target.root={BEV05}",
           "--config.distributed.data_parallel=False", f"--workdir={w}"]
    out = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=1200)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return w, json.loads((w / "results.json").read_text()), out.stdout


def test_bev_target_runs_every_method_on_the_intra_sequence_protocol(bev_smoke):
    w, results, stdout = bev_smoke
    assert "stage pretrain" not in stdout  # the copied source stages were reused
    assert results["protocol"]["kind"] == "intra_sequence" and results["protocol"]["runs"] == 1
    assert set(results["methods"]) == METHODS
    # Brute force over the strided frames: a revisit is a frame with another within 3 m at least 30 s older.
    T = io.read_bev_poses(BEV05 / "pose.txt")[::10]
    xy, t = T[:, :2, 3], np.arange(0, 2761, 10) * 0.1
    revisits = sum(bool(np.any(np.linalg.norm(xy[t <= t[i] - 30.0] - xy[i], axis=1) <= 3.0)) for i in range(len(t)))
    for m, rec in results["methods"].items():
        assert rec["num_revisits"] == revisits, (m, rec)
        assert 0.0 <= rec["R@1"] <= 100.0
    # The lifted clouds keep the place's layout: ScanContext finds many of the revisits even at
    # every 10th frame (no stand-in of random points would).
    assert results["methods"]["scancontext"]["R@1"] > 30.0, results["methods"]["scancontext"]
    assert "KITTI 05 (BEV images)" in (w / "report.md").read_text()


def test_bad_sequence_argument_is_refused():
    from experiments import synthetic_urban_to_kitti_bev

    with pytest.raises(ValueError, match="must be one of"):
        synthetic_urban_to_kitti_bev.get_config("07")
