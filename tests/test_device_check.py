"""benchmarks/device_check.sh on the CPU: its steps and sizes, a real run of one cheap step, the
table it prints, and the hook that records each process's peak memory."""

import json
import os
import subprocess
import sys

import pytest

from _paths import REPO_ROOT

SCRIPT = REPO_ROOT / "benchmarks" / "device_check.sh"
HOOK = REPO_ROOT / "benchmarks" / "device_check_hook"
sys.path.insert(0, str(REPO_ROOT))  # the repository's benchmarks package, ahead of any installed one
from benchmarks import device_check_table as dct  # noqa: E402


def _run(out, env_extra, timeout=120):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "DEVICE_CHECK_PEAKS")}
    env.update({"PYTHON": sys.executable, **env_extra})
    return subprocess.run(["bash", str(SCRIPT), str(out)], capture_output=True, text=True, env=env, timeout=timeout,
                          cwd=REPO_ROOT)


def test_cpu_mode_runs_every_step_at_the_smaller_sizes(tmp_path):
    res = _run(tmp_path, {"JAX_PLATFORMS": "cpu", "DEVICE_CHECK_DRY_RUN": "1"})
    assert res.returncode == 0, res.stderr
    steps = [ln for ln in res.stdout.splitlines() if ln.startswith("== ")]
    assert [s.split()[1] for s in steps] == ["tests", "gcc", "train", "pseudo", "stages"]
    text = "\n".join(steps)
    assert "--clouds 2000 --k 50 --models demo" in text and "--points 1024" in text
    assert "--sizes 128,256 --iters 10" in text and "device_check_config.py:cpu" in text
    assert "40000" not in text and "4096" not in text  # control: the device sizes are not used
    assert not (tmp_path / "steps.tsv").exists() or not (tmp_path / "steps.tsv").read_text()


def test_one_cheap_step_end_to_end_and_its_table(tmp_path):
    res = _run(tmp_path, {"JAX_PLATFORMS": "cpu", "DEVICE_CHECK_STEPS": "tests",
                          "DEVICE_CHECK_TESTS": "tests/test_pseudo_label_scale.py::test_summary_line_format"})
    assert res.returncode == 0, res.stdout + res.stderr
    table = (tmp_path / "table.md").read_text()
    assert "device check (cpu)" in table
    row = [ln for ln in table.splitlines() if ln.startswith("| tests |")]
    assert len(row) == 1 and "| ok |" in row[0] and "1 passed" in row[0], table
    assert [ln.split("\t")[0] for ln in (tmp_path / "steps.tsv").read_text().splitlines()] == ["tests"]


def _write(path, text):
    path.write_text(text, encoding="utf-8")


def test_table_statuses_headlines_and_peaks(tmp_path):
    _write(tmp_path / "steps.tsv", "tests\t0\t100.0\t130.5\t120\ngcc\t124\t130.5\t205.5\t75\n"
                                   "train\t1\t205.5\t210.0\t60\npseudo\t0\t210.0\t300.0\t150\n"
                                   "stages\t137\t300.0\t390.0\t75\n")
    _write(tmp_path / "tests.log", "....\n12 passed, 1 warning in 20.1s\n")
    _write(tmp_path / "gcc.log", "{'N': 128, 'iters': 10, 'query_pairs_s': 27874.2}\nnoise\n"
                                 "{'N': 256, 'iters': 10, 'query_pairs_s': 9066.0}\n")
    _write(tmp_path / "train.log", "Traceback ...\n")
    _write(tmp_path / "pseudo.log", "| demo | ... |\npairs_per_s=7012 peak_rss_mib=4322 exponent=1.031\n")
    _write(tmp_path / "gcc.peaks", json.dumps({"pid": 1, "argv": [], "kind": "cuda", "peak_bytes": 3 << 20}) + "\n"
           + json.dumps({"pid": 2, "argv": [], "kind": "cuda", "peak_bytes": 5 << 20}) + "\n")
    out = dct.table(str(tmp_path), "device")
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]]
            for ln in out.splitlines() if ln.startswith("| ") and not ln.startswith("| step")}
    assert rows["tests"] == ["ok", "30 (120)", "12 passed, 1 warning", "n/a"]
    assert rows["gcc"][0] == "timed out" and rows["gcc"][1] == "75 (75)"
    assert rows["gcc"][2] == "N=128: 27,874 pairs/s per query; N=256: 9,066 pairs/s per query"
    assert rows["gcc"][3] == "5 (cuda)"  # the largest of the step's processes
    assert rows["train"][:3] == ["failed (exit 1)", "4 (60)", "-"]
    assert rows["pseudo"][2] == "pairs_per_s=7012 peak_rss_mib=4322 exponent=1.031"
    assert rows["stages"][0] == "timed out" and rows["stages"][2] == "-"  # no results.json


def test_hook_records_a_process_that_started_a_backend_and_only_that(tmp_path):
    peaks = tmp_path / "p.peaks"
    env = {**os.environ, "PYTHONPATH": str(HOOK), "DEVICE_CHECK_PEAKS": str(peaks), "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    code = "import jax.numpy as jnp, numpy as np; x = jnp.ones((2048, 2048)); print(float(x.sum()))"
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=120)
    subprocess.run([sys.executable, "-c", "import jax"], check=True, env=env, timeout=120)  # control: no backend
    lines = [json.loads(ln) for ln in peaks.read_text().splitlines()]
    assert len(lines) == 1
    assert lines[0]["kind"] == "host-rss" and lines[0]["peak_bytes"] > 16 << 20  # the 16 MiB array at least


@pytest.mark.slow
def test_full_cpu_run(tmp_path):
    res = _run(tmp_path, {"JAX_PLATFORMS": "cpu"}, timeout=3600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    table = (tmp_path / "table.md").read_text()
    for step in ("tests", "gcc", "train", "pseudo", "stages"):
        row = [ln for ln in table.splitlines() if ln.startswith(f"| {step} |")]
        assert row and "| ok |" in row[0], table
    assert "pairs_per_s=" in table
