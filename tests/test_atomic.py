"""atomic.open_dir_for_write and atomic.write_figure: whole folders and figures, with controls.

The file writers themselves are exercised in test_disk_full.py (full / read-only file systems)
and test_crash_resume.py (killed writers).
"""

import os
import subprocess

import pytest

from geoadapt_jax import atomic


def _tree(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_folder_replaced_whole_with_one_temp_naming(tmp_path):
    target = tmp_path / "index"
    with atomic.open_dir_for_write(target) as d:
        assert atomic.is_temp_name(d.name) and d.parent == tmp_path and f".{os.getpid()}." in d.name
        atomic.write_text(d / "a.txt", "one\n")
        assert not target.exists()  # nothing under the final name until the block ends
    assert _tree(target) == {"a.txt": b"one\n"}
    m = os.umask(0)
    os.umask(m)
    assert target.stat().st_mode & 0o777 == 0o777 & ~m  # as os.makedirs would give
    with atomic.open_dir_for_write(target) as d:
        atomic.write_text(d / "b.txt", "two\n")
    assert _tree(target) == {"b.txt": b"two\n"}  # the old content is gone, not merged
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index"]  # no temporaries left


def test_failure_inside_the_block_keeps_the_old_folder(tmp_path):
    target = tmp_path / "index"
    with atomic.open_dir_for_write(target) as d:
        atomic.write_text(d / "a.txt", "old\n")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic.open_dir_for_write(target) as d:
            atomic.write_text(d / "a.txt", "new\n")
            raise RuntimeError("boom")
    assert _tree(target) == {"a.txt": b"old\n"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index"]


def test_failed_rename_puts_the_old_folder_back(tmp_path, monkeypatch):
    target = tmp_path / "index"
    with atomic.open_dir_for_write(target) as d:
        atomic.write_text(d / "a.txt", "old\n")
    real = os.replace

    def replace(src, dst):
        if os.fspath(dst) == os.fspath(target) and atomic.is_temp_name(os.path.basename(src)) \
                and os.path.exists(os.path.join(src, "a.txt")) and open(os.path.join(src, "a.txt")).read() == "new\n":
            raise OSError(28, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(atomic.WriteError, match="no space left"):
        with atomic.open_dir_for_write(target) as d:
            atomic.write_text(d / "a.txt", "new\n")
    monkeypatch.undo()
    assert _tree(target) == {"a.txt": b"old\n"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["index"]


def test_stale_temp_folders_of_dead_writers_are_removed(tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = tmp_path / f".index.{dead.pid}.abc123.tmp"
    live = tmp_path / f".index.{os.getpid()}.def456.tmp"
    for d in (stale, live):
        d.mkdir()
        (d / "arrays.npz").write_bytes(b"half")
    keep = tmp_path / "index.tmp.1"  # control: not this module's naming, never touched
    keep.mkdir()
    assert atomic.remove_stale_temps(tmp_path) == [stale]
    assert live.is_dir() and keep.is_dir() and not stale.exists()


def test_write_figure_equals_savefig_to_the_path(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1, 2], [2, 0, 1])
    fig.savefig(tmp_path / "plain.png", dpi=50)
    atomic.write_figure(tmp_path / "atomic.png", fig, dpi=50)
    plt.close(fig)
    assert (tmp_path / "atomic.png").read_bytes() == (tmp_path / "plain.png").read_bytes()
    assert not [p for p in tmp_path.iterdir() if atomic.is_temp_name(p.name)]
