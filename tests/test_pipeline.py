"""End-to-end runs of the main job on the tiny simulated worlds (the ``:smoke`` config)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import kitti_to_wild, synthetic_urban_to_forest
from geoadapt_jax import pipeline
from geoadapt_jax.data import DatasetNotFoundError, LabelAccessError, UnlabeledView

METHODS = {"scancontext", "source_only", "source_only_sgv", "geoadapt", "geoadapt_sgv", "supervised"}


def _smoke(tmp_path):
    c = synthetic_urban_to_forest.get_config("smoke")
    c.source.root = c.target.root = str(tmp_path / "data")
    # The suite runs with 4 simulated devices; the mesh path is covered by test_distributed.py.
    c.distributed.data_parallel = False
    return c


def test_every_stage_writes_its_outputs(smoke_run):
    _, work, results = smoke_run
    assert set(results["methods"]) == METHODS
    for m in results["methods"].values():
        for k in ("R@1", "R@5", "R@1%"):
            assert 0.0 <= m[k] <= 100.0
    on_disk = json.loads((work / "results.json").read_text())
    assert on_disk["methods"].keys() == results["methods"].keys()
    assert {"pretrain", "gcc", "pseudo_label", "supervised", "evaluate"} <= set(on_disk["timings_s"])
    for k in ("anchors", "positives", "negatives", "excluded_anchors", "positive_precision", "negative_precision"):
        assert k in on_disk["pseudo_labels"]
    report = (work / "report.md").read_text()
    assert "Source only" in report and "ScanContext" in report
    assert f"{results['methods']['source_only']['R@1']:.2f}" in report
    assert len(list((work / "plots").glob("*.png"))) >= 3
    with np.load(work / "pseudo_labels.npz") as z:
        assert z["betas"].shape[1] == 5  # K of the smoke config
        assert np.all((z["betas"] > 0) & (z["betas"] < 1))
    assert (work / "metrics.jsonl").stat().st_size > 0


def test_rerun_skips_finished_stages_and_gives_the_same_results(smoke_run, capsys):
    c, work, results = smoke_run
    before = {p.name: p.stat().st_mtime_ns for p in (work / "stages").glob("*.json") if p.stem != "evaluate"}
    again = pipeline.run_experiment(c, work, stages=["pretrain", "gcc", "pseudo_label", "evaluate"])
    after = {p.name: p.stat().st_mtime_ns for p in (work / "stages").glob("*.json") if p.stem != "evaluate"}
    assert before == after  # nothing but evaluate re-ran
    out = capsys.readouterr().out
    assert "stage pretrain" not in out and "stage gcc" not in out
    for m in ("source_only", "scancontext"):
        assert again["methods"][m] == results["methods"][m]


def test_adaptation_stages_only_see_an_unlabelled_view(smoke_run, monkeypatch):
    c, work, _ = smoke_run
    seen = []
    real = pipeline.pseudo_label_stage

    def spy(config, run, params, model_cfg, gcc_params, gcc_cfg, view, pre_cfg, mesh=None, section=None):
        seen.append(view)
        raise SystemExit("stop after checking the view")

    monkeypatch.setattr(pipeline, "pseudo_label_stage", spy)
    with pytest.raises(SystemExit):
        pipeline.run_experiment(c, work, stages=["pseudo_label"])
    assert real is not spy and len(seen) == 1
    assert isinstance(seen[0], UnlabeledView)
    with pytest.raises(LabelAccessError):
        seen[0].positions()


def test_missing_dataset_stops_before_any_work(tmp_path):
    c = kitti_to_wild.get_config("karawatha")
    c.source.root = str(tmp_path / "no_kitti_here")
    c.target.root = str(tmp_path / "no_wild_places_here")
    work = tmp_path / "work"
    with pytest.raises(DatasetNotFoundError) as e:
        pipeline.run_experiment(c, work)
    msg = str(e.value)
    assert "no_kitti_here" in msg and "velodyne" in msg  # names the path and the expected layout
    assert not (work / "checkpoints").exists() and not any((work / "stages").iterdir())


def test_unknown_stage_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown stages"):
        pipeline.run_experiment(_smoke(tmp_path), tmp_path / "w", stages=["pretrain", "fly"])
    assert not (tmp_path / "data").exists()  # rejected before generating anything


def test_preprocess_cache_changes_no_result(smoke_run, tmp_path, capsys):
    # The shared smoke run reads through the default cache; the same stages without it must give
    # the same pseudo-labels bit for bit (pre-training, the GCC and the target embedding included).
    c, work, _ = smoke_run
    assert c.preprocess_cache_mb > 0
    off = c.copy_and_resolve_references()
    off.preprocess_cache_mb = 0
    capsys.readouterr()
    pipeline.run_experiment(off, tmp_path / "w", stages=["pretrain", "gcc", "pseudo_label"])
    assert "preprocessing cache" not in capsys.readouterr().out
    with np.load(work / "pseudo_labels.npz") as a, np.load(tmp_path / "w" / "pseudo_labels.npz") as b:
        assert set(a.files) == set(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    off.preprocess_cache_mb = -1
    with pytest.raises(ValueError, match="preprocess_cache_mb must be >= 0"):
        pipeline.run_experiment(off, tmp_path / "w2", stages=["pretrain"])
