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
    ("train", "throughput"), ("train", "profile"),
    ("data", "voxel-pad"), ("data", "loading"), ("data", "synthetic"),
    ("index", "latency"),
    ("revisit_changes", None),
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
    if measurement != "per-query":  # a sentence; every other benchmark prints a Markdown table
        assert "|---" in res.stdout, res.stdout[-2000:]
