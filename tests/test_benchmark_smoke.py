"""Every benchmark runs, at its smallest sizes (`--smoke`), as `python -m benchmarks.<topic>` from the
repository root. Measures nothing; about half a minute to a few minutes each on a loaded 2-core CPU.
`make bench` runs these."""

import os
import subprocess
import sys

import pytest

from _paths import REAL_DATA, REPO_ROOT

RUNS = [
    ("gcc", "throughput"), ("gcc", "floor"), ("gcc", "per-query"), ("gcc", "candidate-sets"), ("gcc", "host-devices"),
    ("pseudo_labels", "scale"), ("pseudo_labels", "throughput"), ("pseudo_labels", "distributed"),
    ("train", "throughput"), ("train", "profile"), ("train", "allocator"), ("train", "precision"),
    ("data", "voxel-pad"), ("data", "loading"), ("data", "synthetic"),
    ("index", "latency"),
    ("revisit_changes", None), ("encoder", "study"),
]
NEEDS_REAL = {("data", "voxel-pad"), ("data", "loading")}


@pytest.mark.slow
@pytest.mark.parametrize("topic,measurement", RUNS, ids=[f"{t}-{m}" if m else t for t, m in RUNS])
def test_smoke(topic, measurement):
    if (topic, measurement) in NEEDS_REAL and not (REAL_DATA / "kitti").is_dir():
        pytest.skip(f"needs the real KITTI scans under {REAL_DATA}")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    cmd = [sys.executable, "-m", f"benchmarks.{topic}", *([measurement] if measurement else []), "--smoke"]
    res = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    if measurement == "per-query":  # a sentence
        assert "pairs/s" in res.stdout, res.stdout[-2000:]
    elif (topic, measurement) == ("encoder", "study"):  # the combination, after the lever it builds on
        rows = [[c.strip() for c in line.split("|")[1:-1]] for line in res.stdout.splitlines() if line.startswith("| ")]
        assert [r[0] for r in rows[-3:]] == ["base", "multiscale", "multiscale_adapt_x4"], res.stdout[-2000:]
        # Pre-training ran for base and multiscale only: the combination reused multiscale's.
        assert res.stdout.count("stage pretrain:") == 2, res.stdout[-2000:]
    elif (topic, measurement) == ("pseudo_labels", "throughput"):  # indented lines, recorded as a code block
        assert "end-to-end pseudo-labelling" in res.stdout and "clouds/s" in res.stdout, res.stdout[-2000:]
    else:  # every other benchmark prints a Markdown table
        assert "|---" in res.stdout, res.stdout[-2000:]


def test_assemble_results_reproduces_the_committed_file(tmp_path):
    # The README's command, written elsewhere: RESULTS.md is what the recorded tables assemble to.
    out = tmp_path / "RESULTS.md"
    res = subprocess.run([sys.executable, "-m", "benchmarks.assemble_results", "--out", str(out)], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    text = out.read_text()
    assert text == (REPO_ROOT / "benchmarks" / "RESULTS.md").read_text()
    for topic in ("pseudo_label_scale", "demo", "kitti_bev"):
        first = (REPO_ROOT / "benchmarks" / "results" / f"{topic}.md").read_text().strip().splitlines()[0]
        assert first in text


@pytest.mark.slow
def test_pseudo_label_options_on_a_pipeline_workdir(smoke_run):
    # The one measurement that needs a finished workdir: the smoke run's, as the pipeline wrote it.
    _, work, _ = smoke_run
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    cmd = [sys.executable, "-m", "benchmarks.pseudo_labels", "options", "--smoke", "--workdir", str(work),
           "--options", "iters5"]
    res = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    assert "| iters5 |" in res.stdout and "reproduces the workdir's betas exactly: True" in res.stdout, res.stdout[-2000:]


@pytest.mark.slow
def test_revisit_changes_with_a_pipeline_model(smoke_run):
    # The learned columns need a trained model of the config's shape: the smoke run's workdir.
    _, work, _ = smoke_run
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    cmd = [sys.executable, "-m", "benchmarks.revisit_changes", "--smoke", "--variant", "smoke",
           "--checkpoint", str(work / "bundles" / "gcc")]
    res = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    row = next(line for line in res.stdout.splitlines() if line.startswith("| forest | vlp16 | v1 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert len(cells) == 11 and all(0.0 <= float(c) <= 100.0 for c in cells[8:]), row
    # A model of another shape is refused, naming the checkpoint.
    demo_config = [c for c in cmd if c not in ("--variant", "smoke")]
    bad = subprocess.run(demo_config, cwd=REPO_ROOT, env=env,
                         capture_output=True, text=True, timeout=900)
    assert bad.returncode != 0 and "is not the one of the config" in bad.stderr, bad.stderr[-2000:]
