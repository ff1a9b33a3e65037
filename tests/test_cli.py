"""The `geoadapt` command line, in-process, on a tiny simulated folder and a tiny random bundle."""

import shutil

import numpy as np
import pytest

from _own_data_scenes import bundle_dir, scene  # noqa: F401  (fixtures)
from geoadapt_jax import cli


def test_describe_reports_layout_and_revisits(scene, capsys):
    assert cli.main(["describe", str(scene["dir"]), "--poses", str(scene["poses_file"])]) == 0
    out = capsys.readouterr().out
    assert "9 scans" in out and "points per scan: min" in out
    assert "64 beams" in out and "Velodyne HDL-64E" in out  # the simulated HDL-64E
    # Revisit pairs: the planted scan (t = 100) lies within 3 m of scans 4..6 (brute force).
    p, t = scene["poses"][:, :3, 3], scene["times"]
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    want = int(sum((d[i, j] <= 3.0) and abs(t[i] - t[j]) > 30 for i in range(9) for j in range(i)))
    assert want >= 2 and f"revisits: {want} pairs, 1 scans" in out
    assert "radius 3.0 m" in out and "30.0 s" in out and str(scene["poses_file"]) in out


def test_describe_real_kitti_and_sensor_table(real_data, tmp_path, capsys):
    src = real_data / "kitti" / "sequences" / "00" / "velodyne"
    for f in ("000000.bin", "000020.bin", "000030.bin"):
        shutil.copy(src / f, tmp_path / f)
    assert cli.main(["describe", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "64 beams by ring order" in out and "Velodyne HDL-64E" in out
    assert "no poses given" in out


def test_evaluate_and_embed(scene, bundle_dir, tmp_path, capsys):
    argv = ["evaluate", "--checkpoint", str(bundle_dir), "--data", str(scene["dir"]), "--poses", str(scene["poses_file"])]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "F1max" in out and "R@1" in out and "1 queries, 1 revisits" in out
    assert "at least 30.0 s older" in out and "revisit radius 3.0 m" in out and str(scene["poses_file"]) in out
    assert cli.main(["evaluate", "--checkpoint", str(bundle_dir), "--data", str(scene["dir"])]) == 2
    npz = tmp_path / "d.npz"
    assert cli.main(["embed", "--checkpoint", str(bundle_dir), "--data", str(scene["dir"]), "--out", str(npz)]) == 0
    z = np.load(npz)
    assert z["descriptors"].shape == (9, 32) and np.isfinite(z["descriptors"]).all()
    np.testing.assert_allclose(z["timestamps"], scene["times"])
    assert z["files"][0] == "000000.000.bin"


def test_preprocessing_mismatch_stops_before_work(scene, bundle_dir, tmp_path, capsys):
    out = tmp_path / "never.npz"
    code = cli.main(["embed", "--checkpoint", str(bundle_dir), "--data", str(scene["dir"]), "--out", str(out),
                     "--voxel-size", "0.1"])
    assert code == 2 and not out.exists()
    err = capsys.readouterr().err
    assert "voxel_size: bundle 0.5" in err and "0.1" in err


@pytest.mark.slow
def test_adapt_without_poses_then_index(scene, bundle_dir, tmp_path, capsys):
    # The folder the adaptation sees has its pose file removed; a second copy keeps it for evaluation.
    data = tmp_path / "unlabelled"
    shutil.copytree(scene["dir"], data)
    work = tmp_path / "w"
    argv = ["adapt", "--checkpoint", str(bundle_dir), "--data", str(data), "--workdir", str(work), "--epochs", "1",
            "--steps-per-epoch", "1", "--tuples-per-batch", "1", "--k", "4", "--alpha-pos", "0.5", "--alpha-neg", "0.49",
            "--pair-chunk", "8", "--decay-epochs"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "pseudo-labels:" in out and "no ground truth read" in out and "wrote adapted bundle" in out
    assert (work / "pseudo_labels.npz").is_file()
    from geoadapt_jax.checkpoints import load_bundle

    adapted = load_bundle(work / "bundle")
    assert adapted.meta["meta"]["adapted_from"] == str(bundle_dir)
    # The adapted bundle is evaluated on the labelled copy, and streamed through the index.
    assert cli.main(["evaluate", "--checkpoint", str(work / "bundle"), "--data", str(scene["dir"]),
                     "--poses", str(scene["poses_file"])]) == 0
    edges = tmp_path / "edges.g2o"
    assert cli.main(["index", "--checkpoint", str(work / "bundle"), "--data", str(scene["dir"]), "--out", str(edges),
                     "--top-k", "4", "--beta-threshold", "0.0", "--no-guards", "--save-index", str(tmp_path / "idx")]) == 0
    out = capsys.readouterr().out
    lines = edges.read_text().splitlines()
    assert len(lines) == 1 and lines[0].startswith("EDGE_SE3:QUAT 8 ")
    assert "top-4 by L2 excluding scans within 30.0 s" in out and (tmp_path / "idx" / "index.json").is_file()


def test_adapt_to_the_targets_preprocessing(scene, bundle_dir, tmp_path, capsys):
    """`geoadapt adapt --voxel-size V --max-range R` adapts to the target's preprocessing and the
    adapted bundle records it (the index then takes it, and refuses the source's); the number of
    points, the model's input size, cannot change; a bad range is refused."""
    from geoadapt_jax.checkpoints import load_bundle

    src = load_bundle(bundle_dir).preprocess_cfg
    voxel, max_range = src.voxel_size * 0.8, src.max_range * 0.5
    work = tmp_path / "w"
    argv = ["adapt", "--checkpoint", str(bundle_dir), "--data", str(scene["dir"]), "--workdir", str(work), "--epochs", "1",
            "--steps-per-epoch", "1", "--tuples-per-batch", "1", "--k", "4", "--alpha-pos", "0.5", "--alpha-neg", "0.49",
            "--pair-chunk", "8", "--decay-epochs", "--voxel-size", str(voxel), "--max-range", str(max_range)]
    assert cli.main(argv) == 0
    assert "target preprocessing: voxel" in capsys.readouterr().out
    got = load_bundle(work / "bundle").preprocess_cfg
    assert (got.voxel_size, got.max_range, got.min_range, got.num_points) == (voxel, max_range, src.min_range,
                                                                               src.num_points)
    assert load_bundle(bundle_dir).preprocess_cfg.voxel_size == src.voxel_size  # control: the source bundle unchanged
    # The index checks against the adapted bundle's values.
    assert cli.main(["index", "--checkpoint", str(work / "bundle"), "--data", str(scene["dir"]), "--out",
                     str(tmp_path / "e.g2o"), "--voxel-size", str(src.voxel_size)]) == 2
    assert f"voxel_size: bundle {voxel}" in capsys.readouterr().err
    assert cli.main(argv[:-4] + ["--workdir", str(tmp_path / "w2"), "--num-points", str(src.num_points * 2)]) == 2
    assert "num_points" in capsys.readouterr().err
    assert cli.main(argv[:-4] + ["--workdir", str(tmp_path / "w3"), "--min-range", "5", "--max-range", "2"]) == 2
    assert "min range < max range" in capsys.readouterr().err


def test_index_support_span_flag_reaches_the_guards():
    base = ["index", "--checkpoint", "b", "--data", "d", "--out", "o.g2o"]
    guards = lambda extra: cli._guards_from_args(cli.build_parser().parse_args(base + extra))  # noqa: E731
    assert guards([]).min_support_span == 0.5
    assert guards(["--min-support-span", "1.2"]).min_support_span == 1.2
    assert guards(["--min-support-span", "off"]).min_support_span is None
    assert "spanning >= 1.2 s" in cli._guards_text(guards(["--min-support-span", "1.2"]))


def test_bad_folder_message(tmp_path, capsys):
    assert cli.main(["describe", str(tmp_path / "nope")]) == 2
    assert "nope" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["frobnicate"])
