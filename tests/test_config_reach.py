"""Every config section reaches the stage that reads it, from the command line.

One ``python -m experiments.run`` of the ``:smoke`` config, as a user types it, with one field of
every section overridden; each override must change what its stage did (steps taken, candidate
sets, descriptor width, ...) and be recorded in that stage's marker or checkpoint. The smoke
values it departs from are read from the config itself, so the test fails if an override is
ignored. Plus the table of defaults: one copy, every stage reads it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from experiments import common, synthetic_urban_to_forest
from geoadapt_jax.train import config as tc

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

OVERRIDES = {
    "pretrain.steps_per_epoch": 2,
    "gcc.epochs": 2,
    "pseudo.k": 4,
    "pseudo.alpha_pos_fpr": 0.3,
    "pseudo.alpha_neg": 0.1,  # the smoke GCC's held-out betas lie below 0.2
    "adapt.steps_per_epoch": 1,
    "adapt.fill_epochs": False,  # the demo's (and smoke's) True, as benchmarks/results/demo.md turns it off
    "eval.sgv_top_k": 3,
    "eval.sgv_num_corr": 32,  # the smoke GCC's num_corr is 64
    "model.global_dim": 48,
    "preprocess.target.capacity": 20000,
    "augment.translation": 0.005,
    "target.name": "renamed-target",
    "preprocess_cache_mb": 0,  # README: 0 switches the reduced-cloud cache off
}


@pytest.fixture(scope="module")
def overridden(smoke_run, tmp_path_factory):
    c, work, _ = smoke_run
    smoke = synthetic_urban_to_forest.get_config("smoke")
    for dotted, value in OVERRIDES.items():  # every override departs from the smoke value
        node = smoke
        for part in dotted.split("."):
            node = node[part]
        assert node != value, dotted
    out = tmp_path_factory.mktemp("overridden") / "work"
    argv = [sys.executable, "-m", "experiments.run", "--config=experiments/synthetic_urban_to_forest.py:smoke",
            f"--config.source.root={c.source.root}", f"--config.target.root={c.target.root}",
            "--config.distributed.data_parallel=False", f"--workdir={out}"]
    argv += [f"--config.{k}={v}" for k, v in OVERRIDES.items()]
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    proc = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    # The cache was off: the run says nothing of reused clouds (with the default it does).
    assert "preprocessing cache" not in proc.stdout
    assert json.loads((out / "config.json").read_text())["preprocess_cache_mb"] == 0
    return out


def smoke_alpha_pos():
    return synthetic_urban_to_forest.get_config("smoke").pseudo.alpha_pos


def _marker(work, stage):
    return json.loads((work / "stages" / f"{stage}.json").read_text())


def _epoch_ends(work, stage):
    recs = [json.loads(line) for line in (work / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [r for r in recs if r.get("stage") == stage and r.get("event") == "epoch_end"]


def test_each_section_changes_its_stage(overridden):
    work = overridden
    # pretrain: two steps an epoch, recorded.
    assert [r["steps"] for r in _epoch_ends(work, "pretrain")] == [2]
    assert _marker(work, "pretrain")["config"]["pretrain"]["steps_per_epoch"] == 2
    # model: the descriptor width of every method.
    assert _marker(work, "pretrain")["config"]["model"]["global_dim"] == 48
    from geoadapt_jax.checkpoints import load_bundle

    assert load_bundle(work).model_cfg.global_dim == 48
    # augment: reaches the step configuration.
    assert _marker(work, "pretrain")["config"]["augment"]["translation"] == 0.005
    # gcc: two epochs of the classifier.
    gcc_epochs = [json.loads(line) for line in (work / "metrics.jsonl").read_text().splitlines()
                  if '"stage": "gcc"' in line]
    assert len(gcc_epochs) == 2 and _marker(work, "gcc")["config"]["gcc"]["epochs"] == 2
    # pseudo.k: the candidate sets the GCC trains on AND the ones pseudo-labelling scores.
    assert _marker(work, "gcc")["candidates"] == 4
    assert json.loads((work / "gcc_val.json").read_text())["candidates"] == 4
    with np.load(work / "pseudo_labels.npz") as z:
        assert z["betas"].shape[1] == 4
    assert _marker(work, "pseudo_label")["config"]["pseudo"]["k"] == 4
    # pseudo.alpha_pos_fpr: the gcc stage calibrates alpha_pos on its held-out pairs and
    # pseudo-labelling uses that threshold instead of the configured one.
    cal = json.loads((work / "gcc_val.json").read_text())["calibrated"]
    assert cal["alpha_pos_fpr"] == 0.3 and cal["fpr"] <= 0.3
    with np.load(work / "pseudo_labels.npz") as z:
        assert float(z["alpha_pos"]) == cal["alpha_pos"] != smoke_alpha_pos()
    assert _marker(work, "pseudo_label")["config"]["pseudo"]["alpha_pos"] == cal["alpha_pos"]
    # adapt: one step an epoch for the supervised bound (and GeoAdapt when it adapts).
    assert [r["steps"] for r in _epoch_ends(work, "supervised")] == [1]
    assert _marker(work, "supervised")["config"]["adapt"]["steps_per_epoch"] == 1
    # preprocess (target): the adaptation stages' checkpoints carry it.
    from geoadapt_jax.train import read_checkpoint_meta

    assert read_checkpoint_meta(work / "checkpoints" / "supervised")["preprocess"]["capacity"] == 20000
    # adapt.fill_epochs: the section the re-training ran with (tests/train/test_pretrain_run.py
    # checks what it does to the steps).
    assert read_checkpoint_meta(work / "checkpoints" / "supervised")["adapt"]["fill_epochs"] is False
    # eval: the re-ranking depth, recorded and stated in the report's protocol.
    assert _marker(work, "evaluate")["config"]["eval"]["sgv_top_k"] == 3
    report = (work / "report.md").read_text()
    assert "re-ranks the top 3 " in report
    assert "the first 32 points of the query matched" in report
    # target section: the name in the results.
    results = json.loads((work / "results.json").read_text())
    assert results["target"] == "renamed-target"
    assert results["config"]["pseudo"]["k"] == 4 and results["config"]["eval"]["sgv_top_k"] == 3


def test_defaults_live_in_one_table():
    from geoadapt_jax.train import adapt, gcc_stage, pretrain

    # The stage modules hold the table's own dicts, not copies that could drift.
    assert pretrain.DEFAULTS is tc.DEFAULTS["pretrain"]
    assert adapt.ADAPT_DEFAULTS is tc.DEFAULTS["adapt"]
    assert gcc_stage.GCC_TRAIN_DEFAULTS is tc.DEFAULTS["gcc"]
    # The experiments' base config lists every field of the table with its value.
    base = common.base_config()
    for name, defaults in tc.DEFAULTS.items():
        sec = base[name].to_dict()
        for k, v in defaults.items():
            if name == "gcc" and k in ("num_corr", "d_thr"):
                continue
            assert sec[k] == v, (name, k)
    # StepConfig's defaults are the table's too.
    step = pretrain.StepConfig()
    assert (step.margin, step.num_neg, step.m_p) == tuple(tc.DEFAULTS["pretrain"][k] for k in ("margin", "num_neg", "m_p"))


def test_resolve_fills_defaults_and_rejects_unknown_fields():
    import ml_collections

    cd = ml_collections.ConfigDict({"pseudo": {"k": 7}, "adapt": {"epochz": 3}})
    assert tc.resolve(cd, "pseudo") == {**tc.DEFAULTS["pseudo"], "k": 7}
    with pytest.raises(ValueError, match=r"section 'adapt'.*unknown config fields \['epochz'\]"):
        tc.resolve(cd, "adapt")
    assert tc.resolve(None, "eval") == tc.DEFAULTS["eval"]
    # A resolved section is a copy: changing it leaves the table alone.
    r = tc.resolve(None, "pretrain")
    r["decay_epochs"] = (1,)
    assert tc.DEFAULTS["pretrain"]["decay_epochs"] == (30, 60)
