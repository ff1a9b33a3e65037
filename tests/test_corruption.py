"""Damaged files are detected, never loaded: checkpoints, bundles, pseudo-labels, params, markers.

Checkpoint steps carry a sha256 manifest (orbax alone restores a flipped bit in the array data
without complaint: the control below). A damaged newest step is reported and the previous one
restored; a bundle with no intact step stops with a message naming the damaged file. In a
workdir, each stage marker records the checksums of its outputs: a damaged, missing or
unmarked output makes its stage run again (saying why), and the run ends with the same results.
"""

from __future__ import annotations

import json
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest

from geoadapt_jax import checkpoints as ck
from geoadapt_jax import pipeline
from geoadapt_jax import pseudo_labels as pl
from geoadapt_jax.cli import main as cli_main
from geoadapt_jax.data import PreprocessConfig
from geoadapt_jax.io import DataFormatError
from geoadapt_jax.models import ModelConfig, init_model
from geoadapt_jax.train import CheckpointManager, create_train_state, read_checkpoint_meta
from geoadapt_jax.workdir import stage_params, tree_digest
from test_crash_resume import smoke_config


def _state(offset=0.0):
    params = {"w": jnp.asarray(np.random.default_rng(0).normal(size=(64, 16)), jnp.float32) + offset,
              "b": jnp.arange(4, dtype=jnp.int32)}
    return create_train_state(params, optax.adam(1e-3), jax.random.key(7))


def _largest_file(step_dir: pathlib.Path) -> pathlib.Path:
    return max((p for p in step_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def _flip(path: pathlib.Path, frac: float = 0.5, bit: int = 4) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * frac)] ^= 1 << bit
    path.write_bytes(bytes(data))


def _three_steps(folder):
    with CheckpointManager(folder, meta={"stage": "test"}, max_to_keep=3) as mgr:
        for step in (1, 2, 3):
            mgr.save(step, _state(float(step)), extra={"epoch": step})
    return folder


def test_control_orbax_alone_restores_a_flipped_bit_silently(tmp_path):
    """Why the manifests exist: the same flip, restored through orbax directly, gives other weights."""
    folder = _three_steps(tmp_path / "ck")
    _flip(_largest_file(folder / "3" / "state"))
    raw = ocp.CheckpointManager(folder, item_names=("state", "extra"))
    tmpl = jax.tree.map(ocp.utils.to_shape_dtype_struct, _state())
    got = raw.restore(3, args=ocp.args.Composite(state=ocp.args.StandardRestore(tmpl), extra=ocp.args.JsonRestore()))
    raw.close()
    want = np.asarray(_state(3.0).params["w"])
    assert np.sum(np.asarray(got["state"].params["w"]) != want) >= 1  # silently different


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete"])
def test_damaged_newest_step_falls_back_to_the_previous_one(tmp_path, damage, caplog):
    folder = _three_steps(tmp_path / "ck")
    victim = _largest_file(folder / "3" / "state")
    if damage == "flip":
        _flip(victim)
    elif damage == "truncate":
        victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    else:
        victim.unlink()
    with caplog.at_level("WARNING"):
        mgr = CheckpointManager(folder, meta={"stage": "test"})  # a writer, as a resuming run is
        state, extra = mgr.restore_latest(_state())
        mgr.close()
    assert extra == {"epoch": 2}
    np.testing.assert_array_equal(np.asarray(state.params["w"]), np.asarray(_state(2.0).params["w"]))
    msg = caplog.text
    assert "checkpoint step 3 is damaged" in msg and "falling back to step 2" in msg and victim.name in msg
    assert ("is missing" if damage == "delete" else "does not match its recorded sha256") in msg
    # Moved aside, so the resumed run can save step 3 again.
    assert not (folder / "3").exists() and any((tmp_path / "ck.damaged").iterdir())
    with CheckpointManager(folder, meta={"stage": "test"}) as mgr:
        mgr.save(3, _state(3.0), extra={"epoch": 3})
        assert mgr.restore_latest(_state())[1] == {"epoch": 3}


def test_no_intact_step_restarts_a_run_and_a_bundle_stops_naming_the_file(tmp_path, caplog):
    folder = _three_steps(tmp_path / "ck")
    for s in (1, 2, 3):
        _flip(_largest_file(folder / str(s) / "state"))
    with caplog.at_level("WARNING"):
        mgr = CheckpointManager(folder)  # a reader: nothing is moved
        assert mgr.restore_latest(_state()) is None
    assert [s for s, _ in mgr.damaged] == [3, 2, 1] and "no earlier step to fall back to" in caplog.text
    assert (folder / "3").is_dir()

    mc = ModelConfig.tiny()
    pc = PreprocessConfig.for_dataset("synthetic", num_points=mc.num_points)
    path = pathlib.Path(ck.save_bundle(tmp_path / "bundle", mc, pc, init_model(jax.random.key(0), mc)))
    ck.load_bundle(path)  # intact: loads
    victim = _largest_file(path / "0" / "state")
    _flip(victim)
    with pytest.raises(DataFormatError, match=f"no intact step.*{victim.name}"):
        ck.load_bundle(path)
    # The command line says the same in one line.
    assert cli_main(["embed", "--checkpoint", str(path), "--data", str(tmp_path), "--out", str(tmp_path / "d.npz")]) == 2


def test_damaged_checkpoint_metadata_names_the_file(tmp_path):
    folder = _three_steps(tmp_path / "ck")
    (folder / "config.json").write_text('{"stage": "te')
    with pytest.raises(DataFormatError, match=r"ck/config.json: expected the checkpoint's JSON metadata"):
        read_checkpoint_meta(folder)


def test_damaged_pseudo_label_file_names_the_file(tmp_path):
    labels = pl.label_pairs(np.array([[1, 2], [0, 2], [0, 1]]), np.array([[0.9, 0.1], [0.5, 0.99], [0.2, 0.3]], np.float32),
                            0.95, 0.2)
    path = tmp_path / "pseudo_labels.npz"
    labels.save(path)
    assert np.array_equal(pl.PseudoLabels.load(path).betas, labels.betas)
    good = path.read_bytes()
    for name, data in (("truncated", good[: len(good) // 2]), ("flipped", None), ("garbage", b"PK\x03\x04" + b"\0" * 40)):
        if data is None:
            b = bytearray(good)
            b[b.find(labels.betas.tobytes())] ^= 0x40  # a bit of the betas' data: the zip CRC-32 catches it
            data = bytes(b)
        path.write_bytes(data)
        with pytest.raises(DataFormatError, match=str(path)):
            pl.PseudoLabels.load(path)


def test_damaged_params_file_of_an_earlier_workdir_names_the_file(tmp_path):
    from flax import serialization

    from geoadapt_jax.workdir import load_params

    p = tmp_path / "params" / "x.msgpack"  # the parameter file earlier versions wrote per stage
    p.parent.mkdir()
    p.write_bytes(serialization.msgpack_serialize({"a": np.arange(3.0)}))
    np.testing.assert_array_equal(load_params(p)["a"], np.arange(3.0))
    p.write_bytes(p.read_bytes()[:-5])
    with pytest.raises(DataFormatError, match=f"{p}: expected a parameter tree"):
        load_params(p)


# ------------------------------------------------------------------ in a workdir
def test_damaged_or_unmarked_outputs_make_their_stage_run_again(smoke_run, tmp_path, capsys):
    """pseudo_labels.npz with a flipped bit, a file of the GCC's bundle deleted (a marker without
    its output), the pretrain marker garbled, the pseudo_label marker gone (an output without its
    marker): each stage says why it runs again, and the outputs come back identical (the labels
    to the byte, the bundles' parameters to the bit)."""
    c, ref, _ = smoke_run
    work = tmp_path / "work"
    shutil.copytree(ref, work, ignore=shutil.ignore_patterns(".lock"))
    _flip(work / "pseudo_labels.npz", 0.6)
    gone = work / "bundles" / "gcc" / "config.json"
    gone.unlink()
    (work / "stages" / "pretrain.json").write_text("{not json")
    pipeline.run_experiment(smoke_config(c.source.root), work, stages=["pretrain", "gcc", "pseudo_label"])
    out = capsys.readouterr().out
    assert "stage pretrain: its marker" in out and "unreadable" in out
    assert f"stage gcc: its output {gone} is missing; running the stage again" in out
    assert (f"stage pseudo_label: its output {work / 'pseudo_labels.npz'} does not match the checksum its stage "
            f"recorded") in out
    for stage in ("pretrain", "gcc"):
        assert tree_digest(stage_params(work, stage)) == tree_digest(stage_params(ref, stage)), stage
    assert (work / "pseudo_labels.npz").read_bytes() == (ref / "pseudo_labels.npz").read_bytes()
    # Unchanged upstream outputs leave later stages alone: adapt's marker still holds.
    assert "stage adapt" not in out
    (work / "stages" / "pseudo_label.json").unlink()  # the labels are there, their marker is not
    pipeline.run_experiment(smoke_config(c.source.root), work, stages=["pseudo_label"])
    assert "stage pseudo_label:" in capsys.readouterr().out
    assert (work / "pseudo_labels.npz").read_bytes() == (ref / "pseudo_labels.npz").read_bytes()
    marker = json.loads((work / "stages" / "pseudo_label.json").read_text())
    assert set(marker["outputs"]) == {"pseudo_labels.npz"} and set(marker["inputs"]) == {"model params", "gcc params"}


def test_stage_marker_of_other_inputs_is_not_trusted(tmp_path, capsys):
    run = pipeline.Run(tmp_path / "w")
    out = tmp_path / "w" / "thing.txt"
    out.write_text("x")
    run.mark("thing", 1.0, outputs=[out], inputs={"params": "aaa"})
    assert run.done("thing", {"params": "aaa"}) is not None
    (tmp_path / "w" / "checkpoints" / "thing").mkdir(parents=True)
    assert run.done("thing", {"params": "bbb"}) is None
    assert "computed from another params" in capsys.readouterr().out
    assert not (tmp_path / "w" / "checkpoints" / "thing").exists()  # its checkpoints were of the old inputs
    run.close()


def test_resuming_stage_with_a_damaged_checkpoint_says_so_and_ends_identically(smoke_run, tmp_path, caplog):
    """The pretrain stage is to be resumed (its params and marker gone) from a checkpoint whose
    only step has a flipped bit: it says so, moves the step aside, trains again from the start and
    writes the same parameters."""
    c, ref, _ = smoke_run
    work = tmp_path / "work"
    shutil.copytree(ref, work, ignore=shutil.ignore_patterns(".lock"))
    (work / "stages" / "pretrain.json").unlink()
    shutil.rmtree(work / "bundles" / "pretrain")
    ckdir = work / "checkpoints" / "pretrain"
    (step,) = [p for p in ckdir.iterdir() if p.name.isdigit()]
    victim = _largest_file(step / "state")
    _flip(victim)
    with caplog.at_level("WARNING", logger="geoadapt_jax.train.checkpoint"):
        pipeline.run_experiment(smoke_config(c.source.root), work, stages=["pretrain"])
    assert f"checkpoint step {step.name} is damaged ({victim}" in caplog.text
    assert "no earlier step to fall back to" in caplog.text
    assert tree_digest(stage_params(work, "pretrain")) == tree_digest(stage_params(ref, "pretrain"))
    assert any((work / "checkpoints" / "pretrain.damaged").iterdir())
