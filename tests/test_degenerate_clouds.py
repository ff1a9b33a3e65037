"""Non-finite points are dropped and reported; degenerate clouds still give finite descriptors.

Reported: each file with NaN / inf points is named once with its count (a warning line on the
command line), the command ends with the total, and each stage's marker records the count
(``nonfinite_points``; results.json holds the evaluate stage's). Degenerate clouds: fewer points
than the model samples, every point at one spot, a single point, and a scan far from the sensor
origin (nothing within range: said so, embedded as an empty cloud).
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from _own_data_scenes import make_bundle
from geoadapt_jax import cli, gcc, io, models
from geoadapt_jax.checkpoints import load_bundle
from geoadapt_jax.data import PreprocessConfig, load_folder, preprocess_batch
from geoadapt_jax.embedding import embed_clouds


def _scan(seed, n=600):
    pts = np.random.default_rng(seed).normal(0, 8, (n, 4)).astype(np.float32)
    pts[:, 2] *= 0.2
    return pts


@pytest.fixture(scope="module")
def nan_folder(tmp_path_factory):
    """Four scans; two with NaN / inf points (3 and 2 of them)."""
    d = tmp_path_factory.mktemp("nan_scans")
    for i in range(4):
        pts = _scan(i)
        if i == 1:
            pts[[3, 50, 70], 0] = np.nan
        if i == 2:
            pts[5, 1], pts[9, 2] = np.inf, -np.inf
        io.write_kitti_bin(d / f"{i:06d}.bin", pts)
    return d


@pytest.fixture(scope="module")
def tiny_bundle(tmp_path_factory):
    return make_bundle(tmp_path_factory.mktemp("b") / "tiny", num_corr=64, num_points=256)


def test_cli_names_each_file_with_dropped_points_and_the_total(nan_folder, tiny_bundle, tmp_path, capsys):
    out = tmp_path / "desc.npz"
    assert cli.main(["embed", "--checkpoint", str(tiny_bundle), "--data", str(nan_folder), "--out", str(out)]) == 0
    err = capsys.readouterr().err  # the progress bar shares stderr (carriage returns)
    assert f"geoadapt embed: warning: {nan_folder / '000001.bin'}: dropped 3 non-finite points of 600\n" in err
    assert f"geoadapt embed: warning: {nan_folder / '000002.bin'}: dropped 2 non-finite points of 600\n" in err
    assert "000000.bin" not in err and "000003.bin" not in err
    assert err.endswith("geoadapt embed: warning: dropped 5 non-finite points (NaN or inf) in 2 scan files, each named "
                        "above; the rest of each scan was used\n")
    with np.load(out) as z:
        assert np.isfinite(z["descriptors"]).all() and z["descriptors"].shape[0] == 4


def test_stage_marker_counts_dropped_points(nan_folder, tiny_bundle, tmp_path, capsys):
    work = tmp_path / "w"
    argv = ["adapt", "--checkpoint", str(tiny_bundle), "--data", str(nan_folder), "--workdir", str(work), "--k", "2",
            "--epochs", "1", "--steps-per-epoch", "1", "--tuples-per-batch", "1"]
    assert cli.main(argv) == 0
    marker = json.loads((work / "stages" / "pseudo_label.json").read_text())
    assert marker["nonfinite_points"] == {"files": 2, "points": 5}
    assert "WARNING stage pseudo_label: dropped 5 non-finite points in 2 scan files" in capsys.readouterr().out


def test_tally_counts_each_file_once_from_any_thread(nan_folder):
    import threading

    with io.count_nonfinite() as t:
        threads = [threading.Thread(target=io.read_kitti_bin, args=(nan_folder / "000001.bin",)) for _ in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        io.read_kitti_bin(nan_folder / "000002.bin")
    assert t.summary() == {"files": 2, "points": 5}
    io.read_kitti_bin(nan_folder / "000002.bin")  # after the tally closed: not counted
    assert t.summary() == {"files": 2, "points": 5}


DEGENERATE = {
    "fewer points than sampled": lambda: _scan(7, n=5),
    "every point at one spot": lambda: np.tile(np.array([[3.0, 4.0, 0.5, 1.0]], np.float32), (1000, 1)),
    "a single point": lambda: np.array([[1.0, 2.0, 0.0, 0.0]], np.float32),
    "far from the sensor origin": lambda: _scan(8) + np.array([5e5, 5e6, 100.0, 0.0], np.float32),
}
EXPECTED_POINTS = {"fewer points than sampled": 5, "every point at one spot": 1, "a single point": 1,
                   "far from the sensor origin": 0}


def test_degenerate_clouds_give_finite_descriptors_and_verifications(tiny_bundle, tmp_path, caplog):
    b = load_bundle(tiny_bundle)
    d = tmp_path / "scans"
    names = list(DEGENERATE)
    for i, name in enumerate(names):
        io.write_kitti_bin(d / f"{i:06d}.bin", DEGENERATE[name]())
    io.write_kitti_bin(d / f"{len(names):06d}.bin", _scan(9))  # and an ordinary scan
    ds = load_folder(d)
    with caplog.at_level("WARNING", logger="geoadapt_jax.data.batching"):
        emb = embed_clouds(b.params, b.model_cfg, ds, np.arange(len(ds)), b.preprocess_cfg, batch_size=8)
    for i, name in enumerate(names):
        assert int(emb["mask"][i].sum()) == EXPECTED_POINTS[name], name
    assert np.isfinite(emb["global"]).all() and np.isfinite(emb["local"]).all()
    far = str(d / f"{names.index('far from the sensor origin'):06d}.bin")
    assert f"{far}: no point lies within" in caplog.text and "embedded as an empty cloud" in caplog.text
    assert caplog.text.count("no point lies within") == 1
    # GCC verification of every degenerate cloud against all of them: finite betas and scores.
    res = gcc.verify(emb["xyz"][0], emb["local"][0], emb["mask"][0], emb["xyz"], emb["local"], emb["mask"],
                     b.gcc_params, config=b.gcc_cfg)
    assert np.isfinite(np.asarray(res.betas)).all() and np.isfinite(np.asarray(res.scores)).all()
    for i in range(len(names)):
        r = gcc.verify(emb["xyz"][i], emb["local"][i], emb["mask"][i], emb["xyz"], emb["local"], emb["mask"],
                       b.gcc_params, config=b.gcc_cfg)
        assert np.isfinite(np.asarray(r.betas)).all(), names[i]


@pytest.mark.allow_nonfinite
def test_control_a_nan_point_reaching_the_model_ruins_the_descriptor(tiny_bundle):
    """Why dropping matters: the same cloud with one NaN coordinate left in collapses to a
    constant descriptor (finite, so nothing downstream would notice)."""
    b = load_bundle(tiny_bundle)
    pc = PreprocessConfig.for_dataset("synthetic", num_points=b.model_cfg.num_points)
    xyz, mask = preprocess_batch([_scan(1)], pc, key=0)
    xyz = np.array(xyz)
    clean = models.embed(b.params, b.model_cfg, jnp.asarray(xyz), jnp.asarray(mask))["global"]
    xyz[0, 0, 0] = np.nan
    dirty = models.embed(b.params, b.model_cfg, jnp.asarray(xyz), jnp.asarray(mask))["global"]
    clean, dirty = np.asarray(clean), np.asarray(dirty)
    assert np.isfinite(clean).all() and np.ptp(clean) > 0.1
    assert not np.isfinite(dirty).all() or np.ptp(dirty) < 1e-3  # NaN, or collapsed to a constant
