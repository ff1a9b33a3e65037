"""A workdir written before stages wrote bundles (``params/<stage>.msgpack`` beside the training
checkpoints) still loads, resumes without training again, and is taken by ``--checkpoint``.

The old layout is rebuilt from the session's smoke run exactly as earlier versions wrote it: each
stage's parameter tree in flax msgpack, its marker recording that file's sha256, no bundles/.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from flax import serialization

from geoadapt_jax import atomic, pipeline
from geoadapt_jax.checkpoints import load_bundle
from geoadapt_jax.workdir import STAGE_PARTS, stage_params, tree_digest
from test_crash_resume import comparable, smoke_config


@pytest.fixture(scope="module")
def legacy(smoke_run, tmp_path_factory):
    c, ref, _ = smoke_run
    work = tmp_path_factory.mktemp("legacy") / "work"
    shutil.copytree(ref, work, ignore=shutil.ignore_patterns(".lock"))
    (work / "params").mkdir()
    for stage in STAGE_PARTS:
        p = work / "params" / f"{stage}.msgpack"
        p.write_bytes(serialization.msgpack_serialize(stage_params(ref, stage)))
        marker_path = work / "stages" / f"{stage}.json"
        marker = json.loads(marker_path.read_text())
        outputs = {k: v for k, v in marker["outputs"].items() if not k.startswith(f"bundles/{stage}/")}
        assert len(outputs) < len(marker["outputs"])  # the marker did record the bundle's files
        marker["outputs"] = {f"params/{stage}.msgpack": atomic.sha256_file(p), **outputs}
        marker_path.write_text(json.dumps(marker))
    shutil.rmtree(work / "bundles")
    return c, ref, work


def test_old_workdir_resumes_without_training_and_evaluates_identically(legacy, capsys):
    c, ref, work = legacy
    (work / "stages" / "evaluate.json").unlink()
    pipeline.run_experiment(smoke_config(c.source.root), work)
    out = capsys.readouterr().out
    for stage in ("pretrain", "gcc", "pseudo_label", "adapt", "supervised"):
        assert f"stage {stage}:" not in out, f"{stage} ran again on an old workdir"
    assert "stage evaluate:" in out
    assert not (work / "bundles").exists()  # nothing rewritten in the new format behind the user's back
    got = json.loads((work / "results.json").read_text())
    assert comparable(got) == comparable(json.loads((ref / "results.json").read_text()))
    for stage in STAGE_PARTS:
        assert tree_digest(stage_params(work, stage)) == tree_digest(stage_params(ref, stage)), stage


def test_old_workdir_is_a_checkpoint_and_a_damaged_old_file_reruns_its_stage(legacy, capsys):
    c, ref, work = legacy
    b = load_bundle(work)  # from its training checkpoints, as before
    assert b.meta["stage"] == "adapt" and b.gcc_params is not None
    want = stage_params(ref, "adapt")
    import jax

    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(b.params), jax.tree.leaves(want)))
    # Control: a damaged msgpack is caught by its marker, and the stage writes a bundle now.
    p = work / "params" / "supervised.msgpack"
    p.write_bytes(p.read_bytes()[:-7])
    pipeline.run_experiment(smoke_config(c.source.root), work, stages=["supervised"])
    out = capsys.readouterr().out
    assert f"its output {p} does not match the checksum" in out and "stage supervised:" in out
    assert (work / "bundles" / "supervised" / "config.json").is_file()
    assert tree_digest(stage_params(work, "supervised")) == tree_digest(stage_params(ref, "supervised"))
