"""A full or read-only file system: the write fails with a clear message and every earlier output is intact.

Where this machine lets the tests mount (root with CAP_SYS_ADMIN), the cases run on a real
size-limited tmpfs (and the same tmpfs remounted read-only); elsewhere those cases skip and the
same checks run through a write wrapper that fails like a full disk (``atomic`` only: orbax's
writes cannot be wrapped, so the checkpoint case needs the tmpfs).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import pathlib
import shutil
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from geoadapt_jax import atomic, pipeline
from geoadapt_jax.train import CheckpointManager, create_train_state
from test_crash_resume import comparable, smoke_config, temp_files


def _snapshot(folder: pathlib.Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def tmpfs(tmp_path):
    """mount(size_kib) -> a fresh tmpfs of that size (skips where mounting is not permitted);
    remount_ro() makes it read-only."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    mounted = []

    def mount(size_kib: int) -> pathlib.Path:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kib}k", "tmpfs", str(mnt)], capture_output=True,
                           text=True)
        if r.returncode:
            pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()[:120]}); the wrapper tests cover atomic writes")
        mounted.append(mnt)
        return mnt

    def remount_ro():
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)

    mount.remount_ro = remount_ro
    yield mount
    for m in mounted:
        subprocess.run(["umount", "-l", str(m)], check=False)


def _fill(folder: pathlib.Path, leave: int = 0) -> pathlib.Path:
    """Fills the file system of folder up to ``leave`` bytes."""
    filler = folder / "filler"
    with open(filler, "wb", buffering=0) as f:
        with contextlib.suppress(OSError):
            while True:
                f.write(b"\0" * 4096)
    if leave:
        with open(filler, "r+b") as f:
            f.truncate(max(filler.stat().st_size - leave, 0))
    return filler


# ------------------------------------------------------------------ atomic writes, any machine
class _FailingFile:
    def __init__(self, f, budget, code):
        self._f, self._budget, self._code = f, budget, code

    def write(self, data):
        if len(data) > self._budget:
            raise OSError(self._code, os.strerror(self._code))
        self._budget -= len(data)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self._f.__exit__(*exc)


class _OsWithFailingWrites:
    """os, except that files opened by atomic fail once ``budget`` bytes are written."""

    def __init__(self, budget, code):
        self._budget, self._code = budget, code

    def fdopen(self, fd, *a, **k):
        return _FailingFile(os.fdopen(fd, *a, **k), self._budget, self._code)

    def __getattr__(self, name):
        return getattr(os, name)


@pytest.mark.parametrize("code, words", [(errno.ENOSPC, "no space left on the device"),
                                         (errno.EROFS, "the file system is read-only"),
                                         (errno.EACCES, "permission denied")])
def test_failing_write_keeps_the_old_file_and_says_why(tmp_path, monkeypatch, code, words):
    target = tmp_path / "results.json"
    atomic.write_text(target, "old content\n")
    monkeypatch.setattr(atomic, "os", _OsWithFailingWrites(budget=4, code=code))
    with pytest.raises(atomic.WriteError) as e:
        atomic.write_text(target, "new content that does not fit\n")
    assert str(e.value) == (f"could not write {target}: {words} (errno {errno.errorcode[code]}); the previous "
                            f"results.json, if there was one, is unchanged")
    assert e.value.errno == code and isinstance(e.value, OSError)
    monkeypatch.undo()
    assert target.read_text() == "old content\n"
    assert not temp_files(tmp_path)


def test_control_a_plain_write_loses_the_old_file(tmp_path, monkeypatch):
    """What the atomic writer prevents: writing in place truncates first, and a failed write leaves a stub."""
    target = tmp_path / "results.json"
    target.write_text("old content\n")
    with open(target, "w") as f:
        ff = _FailingFile(f, 4, errno.ENOSPC)
        with pytest.raises(OSError):
            ff.write("new content that does not fit\n")
    assert target.read_text() == ""


def test_atomic_write_files_have_the_usual_permissions_and_killed_temporaries_are_removed(tmp_path):
    atomic.write_bytes(tmp_path / "a.bin", b"x")
    assert (tmp_path / "a.bin").stat().st_mode & 0o777 == 0o666 & ~_umask()
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = tmp_path / f".a.bin.{dead.pid}.abc123.tmp"
    live = tmp_path / f".a.bin.{os.getpid()}.def456.tmp"
    stale.write_bytes(b"half")
    live.write_bytes(b"being written")
    assert atomic.remove_stale_temps(tmp_path) == [stale]
    assert live.exists() and (tmp_path / "a.bin").read_bytes() == b"x"


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


# ------------------------------------------------------------------ a real small file system
def _workdir_on(tmpfs, ref, kib: int = 8 * 1024):
    """A copy of the smoke workdir on a fresh small tmpfs: (mount, workdir, its snapshot)."""
    mnt = tmpfs(kib)
    work = mnt / "work"
    shutil.copytree(ref, work, ignore=shutil.ignore_patterns(".lock"))
    return mnt, work, _snapshot(work)


def test_pipeline_on_a_full_disk_fails_clearly_and_keeps_every_earlier_output(smoke_run, tmpfs):
    c, ref, _ = smoke_run
    mnt, work, before = _workdir_on(tmpfs, ref)
    filler = _fill(mnt, leave=16 * 1024)  # room for a few small files, not for the plots
    with pytest.raises(atomic.WriteError) as e:
        pipeline.run_experiment(smoke_config(c.source.root), work, stages=["evaluate"])
    msg = str(e.value)
    assert msg.startswith(f"could not write {work}") and "no space left on the device" in msg
    filler.unlink()
    after = _snapshot(work)
    for k in before:
        if k != ".lock":
            assert after.get(k) == before[k], f"{k} changed"
    assert not temp_files(work)
    # With space again, a plain re-run completes to the same results.
    pipeline.run_experiment(smoke_config(c.source.root), work, stages=["evaluate"])
    assert comparable(json.loads((work / "results.json").read_text())) == \
        comparable(json.loads((ref / "results.json").read_text()))


def test_checkpoint_save_on_a_full_disk_fails_clearly_and_keeps_earlier_steps(tmpfs):
    mnt = tmpfs(4 * 1024)
    state = create_train_state({"w": jnp.ones((256, 256), jnp.float32)}, optax.adam(1e-3), jax.random.key(0))
    with CheckpointManager(mnt / "ck", meta={"stage": "test"}) as mgr:
        mgr.save(1, state, extra={"epoch": 1})
        filler = _fill(mnt)
        with pytest.raises(atomic.WriteError) as e:
            mgr.save(2, state.replace(step=jnp.asarray(2)), extra={"epoch": 2})
    assert f"could not write {mnt / 'ck' / '2'}" in str(e.value)
    filler.unlink()
    with CheckpointManager(mnt / "ck", meta={"stage": "test"}) as mgr:
        got, extra = mgr.restore_latest(state)
    assert extra == {"epoch": 1} and np.array_equal(np.asarray(got.params["w"]), np.ones((256, 256)))


def test_read_only_workdir_fails_clearly_and_changes_nothing(smoke_run, tmpfs):
    c, ref, _ = smoke_run
    mnt, work, before = _workdir_on(tmpfs, ref)
    tmpfs.remount_ro()
    with pytest.raises(atomic.WriteError) as e:
        pipeline.run_experiment(smoke_config(c.source.root), work, stages=["evaluate"])
    assert str(e.value).startswith(f"could not write {work}") and "the file system is read-only" in str(e.value)
    assert _snapshot(work) == before
