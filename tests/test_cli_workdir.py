"""Every documented ``--checkpoint`` form of the ``geoadapt`` commands, on a workdir written by the
real pipeline (the session's ``:smoke`` run): the workdir itself, its ``checkpoints/<stage>``
folders and the bundle ``geoadapt adapt`` writes."""

from __future__ import annotations

import json
import shutil

import jax
import numpy as np
import pytest

from geoadapt_jax import cli
from geoadapt_jax.checkpoints import load_bundle


@pytest.fixture(scope="module")
def folder(smoke_run, tmp_path_factory):
    """One run of the smoke target as a plain folder of scans, with its pose CSV beside it."""
    c, work, _ = smoke_run
    run = next(p for p in sorted((work.parent / "data").glob("forest_*/Forest/*")) if p.is_dir())
    d = tmp_path_factory.mktemp("folder")
    scans = d / "scans"
    shutil.copytree(run / "Clouds_downsampled", scans)
    shutil.copy(run / "poses_aligned.csv", d / "poses.csv")
    return {"dir": scans, "poses": d / "poses.csv", "n": len(list(scans.glob("*.pcd")))}


def _embed(ckpt, folder, out) -> np.ndarray:
    assert cli.main(["embed", "--checkpoint", str(ckpt), "--data", str(folder["dir"]), "--out", str(out)]) == 0
    with np.load(out) as z:
        return z["descriptors"]


def test_workdir_root_config_is_not_checkpoint_metadata(smoke_run):
    _, work, _ = smoke_run
    cfg = json.loads((work / "config.json").read_text())
    assert "experiment" in cfg and "kind" not in cfg  # the experiment's config sits at the root
    b = load_bundle(work)
    assert b.path == str(work / "bundles" / "adapt") and b.gcc_params is not None  # adapt, plus the GCC
    assert b.meta["meta"]["stage"] == "adapt"
    # Every stage's bundle: gcc's is the pre-trained model with its classifier, pretrain's has none.
    pre, gcc_b = load_bundle(work / "bundles" / "pretrain"), load_bundle(work / "bundles" / "gcc")
    assert pre.gcc_params is None and gcc_b.gcc_cfg == b.gcc_cfg
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(pre.params), jax.tree.leaves(gcc_b.params)))
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(gcc_b.gcc_params), jax.tree.leaves(b.gcc_params)))
    assert load_bundle(work / "checkpoints" / "pretrain").meta["stage"] == "pretrain"
    assert load_bundle(work / "checkpoints" / "supervised").meta["stage"] == "supervised"
    # A stage folder takes the GCC beside it.
    assert load_bundle(work / "checkpoints" / "pretrain").gcc_cfg == b.gcc_cfg
    with pytest.raises(FileNotFoundError, match="GCC checkpoint holds no place-recognition model"):
        load_bundle(work / "checkpoints" / "gcc")


def test_non_checkpoint_config_names_the_folder(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"experiment": "x", "seed": 0}))
    with pytest.raises(FileNotFoundError) as e:
        load_bundle(tmp_path)
    assert str(tmp_path) in str(e.value) and "neither a bundle" in str(e.value) and "'experiment'" in str(e.value)


def test_embed_evaluate_index_with_every_checkpoint_form(smoke_run, folder, tmp_path, capsys):
    _, work, _ = smoke_run
    d_work = _embed(work, folder, tmp_path / "w.npz")
    d_adapt = _embed(work / "bundles" / "adapt", folder, tmp_path / "a.npz")
    d_pre = _embed(work / "bundles" / "pretrain", folder, tmp_path / "p.npz")
    d_sup = _embed(work / "bundles" / "supervised", folder, tmp_path / "s.npz")
    assert d_work.shape == (folder["n"], 64) and np.isfinite(d_work).all()
    np.testing.assert_array_equal(d_work, d_adapt)  # the workdir is its adapted model
    assert np.abs(d_work - d_pre).max() > 1e-4 and np.abs(d_sup - d_pre).max() > 1e-4  # control: other weights
    # The training checkpoints hold the same weights as the bundles.
    np.testing.assert_array_equal(_embed(work / "checkpoints" / "adapt", folder, tmp_path / "ca.npz"), d_adapt)
    np.testing.assert_array_equal(_embed(work / "checkpoints" / "pretrain", folder, tmp_path / "cp.npz"), d_pre)
    for ckpt in (work, work / "bundles" / "gcc", work / "checkpoints" / "pretrain"):
        assert cli.main(["evaluate", "--checkpoint", str(ckpt), "--data", str(folder["dir"]),
                         "--poses", str(folder["poses"]), "--time-window", "5"]) == 0
        out = capsys.readouterr().out
        assert "F1max" in out and "R@1" in out and str(folder["poses"]) in out
        edges = tmp_path / f"{ckpt.name}.g2o"
        assert cli.main(["index", "--checkpoint", str(ckpt), "--data", str(folder["dir"]), "--out", str(edges),
                         "--top-k", "3", "--time-window", "5"]) == 0
        assert edges.is_file() and "loop closures" in capsys.readouterr().out


def test_adapt_from_a_workdir_writes_a_bundle_the_other_commands_take(smoke_run, folder, tmp_path, capsys):
    _, work, _ = smoke_run
    out = tmp_path / "robot"
    argv = ["adapt", "--checkpoint", str(work), "--data", str(folder["dir"]), "--workdir", str(out), "--epochs", "1",
            "--steps-per-epoch", "1", "--tuples-per-batch", "2", "--k", "4", "--alpha-pos", "0.28",
            "--alpha-neg", "0.25", "--pair-chunk", "8", "--decay-epochs"]
    assert cli.main(argv) == 0
    said = capsys.readouterr().out
    assert "wrote adapted bundle" in said and "no ground truth read" in said
    bundle = out / "bundle"
    assert load_bundle(bundle).meta["meta"]["adapted_from"] == str(work / "bundles" / "adapt")
    d = _embed(bundle, folder, tmp_path / "b.npz")
    assert d.shape == (folder["n"], 64) and np.isfinite(d).all()
    # geoadapt adapt's own workdir loads too (its final bundle), and its adapt stage's bundle and
    # training checkpoint hold the same weights, with the GCC.
    assert load_bundle(out).path == str(bundle)
    assert load_bundle(out / "bundles" / "adapt").gcc_params is not None
    for form in (out, out / "bundles" / "adapt", out / "checkpoints" / "adapt"):
        np.testing.assert_array_equal(_embed(form, folder, tmp_path / "o.npz"), d)
