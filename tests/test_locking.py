"""One writer per workdir: a second run stops at once naming the holder; a dead holder's lock is taken over."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from _own_data_scenes import make_bundle
from _paths import REPO_ROOT
from geoadapt_jax import io, locking
from test_crash_resume import experiment_cmd, subprocess_env

_HOLDER = ("import sys, time; from geoadapt_jax.locking import FolderLock; FolderLock(sys.argv[1]).acquire(); "
           "print('held', flush=True); time.sleep(600)")


@pytest.fixture
def holder(tmp_path):
    """A process holding the lock of tmp_path/'work' (as a running experiment does), and its pid."""
    work = tmp_path / "work"
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(work)], cwd=REPO_ROOT, env=subprocess_env(),
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    yield work, proc
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_in_process_lock_names_the_holder_and_takes_over_a_dead_one(holder, caplog):
    work, proc = holder
    with pytest.raises(locking.FolderBusyError) as e:
        locking.FolderLock(work).acquire()
    msg = str(e.value)
    assert f"workdir {work} is in use by pid {proc.pid} on host {socket.gethostname()}" in msg
    assert "started 20" in msg and "(lock file" in msg
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # The dead holder's record is still in the file: recognised, reported, replaced.
    assert locking.read_holder(work)["pid"] == proc.pid
    with caplog.at_level("WARNING", logger="geoadapt_jax.locking"):
        lock = locking.FolderLock(work).acquire()
    assert f"taking over the lock of pid {proc.pid}" in caplog.text and "no longer runs" in caplog.text
    assert locking.read_holder(work)["pid"] == os.getpid()
    # Re-entrant within a process; released for good when the last hold goes.
    again = locking.FolderLock(work).acquire()
    again.release()
    assert locking.read_holder(work)["pid"] == os.getpid()
    lock.release()
    assert locking.read_holder(work) is None


def test_a_second_experiment_or_adapt_on_a_busy_workdir_stops_at_once(holder, tmp_path):
    work, proc = holder
    data = tmp_path / "data"
    t0 = time.perf_counter()
    out = subprocess.run(experiment_cmd(data, work), cwd=REPO_ROOT, env=subprocess_env(), capture_output=True,
                         text=True, timeout=300)
    seconds = time.perf_counter() - t0
    assert out.returncode == 2, out.stderr[-2000:]
    line = out.stderr.strip().splitlines()[-1]
    assert line.startswith(f"experiments.run: workdir {work} is in use by pid {proc.pid} on host ")
    assert "Traceback" not in out.stderr
    assert not data.exists() and not (work / "config.json").exists(), "it did work before checking the lock"
    print(f"second experiments.run stopped after {seconds:.1f} s (interpreter and imports included)")

    scans = tmp_path / "scans"
    for i in range(3):
        io.write_kitti_bin(scans / f"{i:06d}.bin", np.random.default_rng(i).normal(0, 10, (500, 4)).astype(np.float32))
    bundle = make_bundle(tmp_path / "bundle", num_corr=64, num_points=256)
    out = subprocess.run([sys.executable, "-m", "geoadapt_jax.cli", "adapt", "--checkpoint", str(bundle), "--data",
                          str(scans), "--workdir", str(work)], cwd=REPO_ROOT, env=subprocess_env(), capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 2, out.stderr[-2000:]
    assert f"geoadapt adapt: workdir {work} is in use by pid {proc.pid}" in out.stderr
    assert not (work / "pseudo_labels.npz").exists()


def test_generation_of_one_dataset_folder_waits_for_the_other_generator(tmp_path, caplog):
    folder = tmp_path / "forest_vlp16"
    lock_file = tmp_path / ".forest_vlp16.lock"
    code = ("import sys, time; from geoadapt_jax.locking import FolderLock; "
            "FolderLock(sys.argv[1], 'dataset folder', lock_file=sys.argv[2]).acquire(); print('held', flush=True); "
            "time.sleep(3)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(folder), str(lock_file)], cwd=REPO_ROOT,
                            env=subprocess_env(), stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    t0 = time.perf_counter()
    with caplog.at_level("WARNING", logger="geoadapt_jax.locking"):
        with locking.FolderLock(folder, "dataset folder", lock_file=lock_file).acquire(wait=True, poll_s=0.2):
            waited = time.perf_counter() - t0
    proc.wait()
    assert waited > 0.5 and f"waiting for pid {proc.pid}" in caplog.text
    assert not folder.exists()  # the lock lives beside the dataset folder, which it leaves untouched
