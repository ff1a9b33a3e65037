"""A main job killed at any moment resumes, on a plain re-run, to the results of an uninterrupted run.

The kills are SIGKILLs at exact, repeatable moments: ``GEOADAPT_KILL_AT=NAME@N`` makes the process
kill itself at the N-th time it reaches the named point (``geoadapt_jax.faults``): a temporary
file half written or complete but not renamed, a scan of the simulated dataset written, a train
step, a checkpoint saved, a stage marker written, a plot drawn, ... A few slow cases kill from
outside instead, at seeded random moments between those points.

What "the same results" means: results.json equal in every entry but ``timings_s`` (wall-clock
seconds, which a resumed run measures differently); the plots byte-identical; report.md equal
outside its Timings table. Nothing else legitimately differs: the data, the parameters and every
metric are deterministic functions of the config, whichever process computed which part.

Fast cases start from copies of the session's reference run (``smoke_run``) with the outputs of
the stages to be redone removed, so only those stages run; the slow test kills 20+ moments of a
whole run from scratch, data generation included.
"""

from __future__ import annotations

import json
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import time

import pytest

from _paths import REPO_ROOT
from experiments import synthetic_urban_to_forest
from geoadapt_jax import atomic, faults, pipeline
from geoadapt_jax.data import DatasetNotFoundError, load_synthetic
from geoadapt_jax.workdir import stage_params, tree_digest

# Stages in order, with the workdir paths each one writes (what a run killed inside a stage has
# not yet written, and what a copy of a finished run loses to start there).
STAGE_OUTPUTS = {
    "pretrain": ["bundles/pretrain", "pretrain_val.json", "pretrain_val.json.untrained", "checkpoints/pretrain"],
    "gcc": ["bundles/gcc", "gcc_val.json", "checkpoints/gcc"],
    "pseudo_label": ["pseudo_labels.npz"],
    "adapt": ["bundles/adapt", "checkpoints/adapt"],
    "supervised": ["bundles/supervised", "checkpoints/supervised"],
    "evaluate": ["results.json", "report.md", "plots"],
}


def smoke_config(data):
    c = synthetic_urban_to_forest.get_config("smoke")
    c.source.root = c.target.root = str(data)
    c.distributed.data_parallel = False
    return c


def experiment_cmd(data, work) -> list[str]:
    return [sys.executable, "-m", "experiments.run", "--config=experiments/synthetic_urban_to_forest.py:smoke",
            f"--config.source.root={data}", f"--config.target.root={data}", "--config.distributed.data_parallel=False",
            f"--workdir={work}"]


def subprocess_env(cache: pathlib.Path | None = None, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in (faults.KILL_ENV, faults.TRACE_ENV)}
    if cache is not None:
        # Compiled programs shared by the subprocesses of one test (the same executables).
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env.update({k: str(v) for k, v in extra.items()})
    return env


def run_killed_at(cmd, point: str, *, cache=None, timeout=900) -> subprocess.CompletedProcess:
    """Runs cmd until it SIGKILLs itself at ``point`` (NAME@N); fails if it never got there."""
    out = subprocess.run(cmd, cwd=REPO_ROOT, env=subprocess_env(cache, **{faults.KILL_ENV: point}),
                         capture_output=True, text=True, timeout=timeout)
    assert out.returncode == -signal.SIGKILL, (
        f"the run was to be killed at {point} but ended with status {out.returncode}:\n{out.stderr[-3000:]}")
    return out


def run_plain(cmd, *, cache=None, timeout=900) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, cwd=REPO_ROOT, env=subprocess_env(cache), capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"the re-run failed ({out.returncode}):\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}"
    return out


def comparable(results: dict) -> dict:
    """results.json without what legitimately differs between runs: the wall-clock timings."""
    return {k: v for k, v in results.items() if k != "timings_s"}


def report_without_timings(text: str) -> str:
    out, skip = [], False
    for line in text.splitlines():
        if line.startswith("## "):
            skip = line.strip() == "## Timings"
        if not skip:
            out.append(line)
    return "\n".join(out)


def temp_files(folder: pathlib.Path) -> list[pathlib.Path]:
    return [p for p in folder.rglob("*") if p.is_file() and atomic.is_temp_name(p.name)]


def assert_same_outputs(work: pathlib.Path, ref: pathlib.Path):
    got = json.loads((work / "results.json").read_text())
    want = json.loads((ref / "results.json").read_text())
    assert comparable(got) == comparable(want)
    assert report_without_timings((work / "report.md").read_text()) == report_without_timings((ref / "report.md").read_text())
    plots = sorted(p.name for p in (ref / "plots").glob("*.png"))
    assert sorted(p.name for p in (work / "plots").glob("*.png")) == plots
    for name in plots:
        assert (work / "plots" / name).read_bytes() == (ref / "plots" / name).read_bytes(), name
    for name in ("pretrain", "gcc", "adapt", "supervised"):
        # Bundles carry orbax's save times, so their parameters, not their bytes, are compared.
        assert tree_digest(stage_params(work, name)) == tree_digest(stage_params(ref, name)), name
    assert (work / "pseudo_labels.npz").read_bytes() == (ref / "pseudo_labels.npz").read_bytes()
    assert not temp_files(work), f"temporaries left behind: {temp_files(work)}"


def copy_before(ref_work: pathlib.Path, dest: pathlib.Path, stage: str) -> pathlib.Path:
    """A copy of a finished workdir as it stood when ``stage`` began: the markers and outputs of
    ``stage`` and every later stage removed."""
    shutil.copytree(ref_work, dest, ignore=shutil.ignore_patterns(".lock"))
    names = list(STAGE_OUTPUTS)
    for s in names[names.index(stage):]:
        (dest / "stages" / f"{s}.json").unlink(missing_ok=True)
        for rel in STAGE_OUTPUTS[s]:
            p = dest / rel
            shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
    return dest


# ------------------------------------------------------------------ fast cases
def test_generation_killed_mid_scan_is_never_read_and_completes_identically(smoke_run, tmp_path):
    c, _, _ = smoke_run
    ref = pathlib.Path(c.target.root) / "forest_vlp16"
    data = tmp_path / "data"
    code = ("from geoadapt_jax.data.synthetic import generate_dataset; "
            f"generate_dataset('forest', 'vlp16', 2, 40, 0, {str(data)!r}, progress=False)")
    # Killed with the 10th scan file half written under its temporary name.
    run_killed_at([sys.executable, "-c", code], "write-half:*.pcd@10")
    root = data / "forest_vlp16"
    half = temp_files(root)
    assert len(half) == 1 and 0 < half[0].stat().st_size
    assert json.loads((root / "meta.json").read_text())["complete"] is False
    with pytest.raises(DatasetNotFoundError, match="generation has not finished"):
        load_synthetic(root)
    # A plain re-run (what open_dataset does) completes it, identical to the uninterrupted one.
    from geoadapt_jax.data.synthetic import generate_dataset

    generate_dataset("forest", "vlp16", 2, 40, 0, data, progress=False)
    files = sorted(p.relative_to(ref) for p in ref.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    for rel in files:
        assert (root / rel).read_bytes() == (ref / rel).read_bytes(), rel
    assert len(load_synthetic(root)) == 80


@pytest.mark.parametrize("stage, point", [
    ("pseudo_label", "write-half:pseudo_labels.npz"),  # half of the labels written, under a temporary name
    ("evaluate", "report-plot:precision_recall.png"),  # some plots written, report.md and results.json not
])
def test_killed_stage_resumes_to_identical_results(smoke_run, tmp_path, stage, point, caplog):
    c, ref, _ = smoke_run
    work = copy_before(ref, tmp_path / "work", stage)
    run_killed_at(experiment_cmd(c.source.root, work), point)
    assert not (work / "results.json").exists()
    if point.startswith("write-half"):
        assert temp_files(work), "the kill was to leave a half-written temporary"
    with caplog.at_level("WARNING", logger="geoadapt_jax.locking"):
        pipeline.run_experiment(smoke_config(c.source.root), work)  # the plain re-run
    assert "which no longer runs" in caplog.text  # the killed run's lock was recognised and taken over
    assert_same_outputs(work, ref)


def test_adapt_killed_while_saving_its_bundle_leaves_no_loadable_half_and_resumes(tmp_path):
    import jax
    import numpy as np

    from _own_data_scenes import make_bundle
    from geoadapt_jax import cli, io
    from geoadapt_jax.checkpoints import load_bundle

    scans = tmp_path / "scans"
    for i in range(4):
        io.write_kitti_bin(scans / f"{i:06d}.bin", np.random.default_rng(i).normal(0, 10, (800, 4)).astype(np.float32))
    source = make_bundle(tmp_path / "source", num_corr=64, num_points=256)

    def argv(work):
        return ["adapt", "--checkpoint", str(source), "--data", str(scans), "--workdir", str(work), "--k", "2",
                "--epochs", "1", "--steps-per-epoch", "1", "--tuples-per-batch", "1"]

    assert cli.main(argv(tmp_path / "uninterrupted")) == 0
    work = tmp_path / "work"
    run_killed_at([sys.executable, "-m", "geoadapt_jax.cli", *argv(work)], "checkpoint-save:bundle:bundle")
    with pytest.raises(FileNotFoundError, match="no complete checkpoint step"):
        load_bundle(work / "bundle")  # its config.json is there, its weights are not: never loaded
    assert cli.main(argv(work)) == 0  # the plain re-run
    got, want = load_bundle(work / "bundle"), load_bundle(tmp_path / "uninterrupted" / "bundle")
    assert jax.tree.all(jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)), got.params, want.params))
    assert (work / "pseudo_labels.npz").read_bytes() == (tmp_path / "uninterrupted" / "pseudo_labels.npz").read_bytes()
    assert not temp_files(work)


# ------------------------------------------------------------------ slow: every stage, from scratch
# Moments of a whole smoke run (names of geoadapt_jax.faults points, @N: the N-th time a point is
# reached). Those before "config" kill during data generation and start without data.
GENERATION_KILLS = [
    "generate:scan@5",                      # 5 scans of the urban source written
    "write-half:*.bin@12",                  # an urban scan half written
    "write-tmp:meta.json@2",                # the urban source's final meta.json written, not renamed
    "generate:run@3",                       # the forest target's first run written
    "write-half:*.pcd@61",                  # a forest scan of the second run half written
]
STAGE_KILLS = [
    "write-done:config.json@1",             # the experiment config written, nothing else
    "stage-start:pretrain",
    "write-half:pretrain_val.json.untrained",
    "train-step:pretrain@2",
    "checkpoint-saved:pretrain",            # the last epoch's checkpoint, before params and marker
    "checkpoint-saved:bundle:pretrain",     # the pre-trained bundle written, its marker not
    "write-tmp:pretrain.json",              # the marker written, not renamed: an output without its marker
    "train-epoch:gcc",
    "write-half:gcc_val.json",
    "stage-done:gcc",
    "pseudo-label:chunk@2",
    "write-tmp:pseudo_labels.npz",
    "train-step:adapt@1",
    "checkpoint-saved:adapt",
    "checkpoint-save:bundle:adapt",         # adaptation trained, its bundle not yet written
    "stage-start:supervised",
    "checkpoint-saved:supervised",
    "evaluate:geoadapt",
    "report-plot:pseudo_label_distances.png",
    "write-half:report.md",
    "write-tmp:results.json",
    "write-done:results.json",              # results written, the evaluate marker not
]


@pytest.fixture(scope="module")
def reference_run(smoke_run, tmp_path_factory):
    """An uninterrupted subprocess run in the tests' environment (it also fills the compilation
    cache the killed and resumed runs share); its results equal the in-process smoke_run's."""
    c, ref_inproc, _ = smoke_run
    root = tmp_path_factory.mktemp("crash_ref")
    cache, work = root / "jax_cache", root / "work"
    t0 = time.perf_counter()
    run_plain(experiment_cmd(c.source.root, work), cache=cache)
    seconds = time.perf_counter() - t0
    assert comparable(json.loads((work / "results.json").read_text())) == \
        comparable(json.loads((ref_inproc / "results.json").read_text()))
    return c.source.root, work, cache, seconds


@pytest.mark.slow
@pytest.mark.parametrize("point", GENERATION_KILLS + STAGE_KILLS)
def test_killed_anywhere_resumes_to_identical_results(reference_run, tmp_path, point):
    data, ref, cache, _ = reference_run
    if point in GENERATION_KILLS:
        data = tmp_path / "data"  # generation starts from nothing
    work = tmp_path / "work"
    run_killed_at(experiment_cmd(data, work), point, cache=cache)
    run_plain(experiment_cmd(data, work), cache=cache)
    assert_same_outputs(work, ref)
    if point in GENERATION_KILLS:
        for name in ("urban_hdl64", "forest_vlp16"):
            a, b = pathlib.Path(reference_run[0]) / name, data / name
            for p in a.rglob("*"):
                if p.is_file():
                    assert (b / p.relative_to(a)).read_bytes() == p.read_bytes(), p


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_killed_from_outside_at_a_random_moment_resumes_to_identical_results(reference_run, tmp_path, seed):
    """SIGKILL from outside, at a seeded random moment of a run from scratch (data generation
    included): after the run has passed a random number of its named points, plus a random
    fraction of a second, so the kill lands between them."""
    _, ref, cache, _ = reference_run
    data, work, trace = tmp_path / "data", tmp_path / "work", tmp_path / "trace.txt"
    rng = random.Random(seed)
    # A run from scratch passes ~680 points generating its data, then ~200 in its stages: even
    # seeds kill during generation, odd ones during the stages.
    after_points = rng.randint(1, 600) if seed % 2 == 0 else rng.randint(690, 850)
    extra_s = rng.uniform(0.0, 1.0)
    proc = subprocess.Popen(experiment_cmd(data, work), cwd=REPO_ROOT, env=subprocess_env(cache, **{faults.TRACE_ENV: trace}),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 900
        while proc.poll() is None and time.monotonic() < deadline:
            if trace.is_file() and len(trace.read_text().splitlines()) >= after_points:
                break
            time.sleep(0.02)
        time.sleep(extra_s)
        assert proc.poll() is None, f"the run ended before point {after_points}"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    passed = trace.read_text().splitlines()
    print(f"random kill {seed}: after {len(passed)} points (last {passed[-1]!r}) + {extra_s:.2f} s")
    run_plain(experiment_cmd(data, work), cache=cache)
    assert_same_outputs(work, ref)
