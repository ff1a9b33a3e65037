"""Crash-safe file writes: a file holds either its previous content or the new one, never a mix.

Every writer of the project that leaves a file for a later run or for a person goes through
here (orbax writes the checkpoints themselves, atomically per step):

* ``write_bytes`` / ``write_text`` / ``write_json`` / ``write_figure`` / ``open_for_write``: the
  data goes to a temporary file beside the target (``.NAME.PID.XXXXXX.tmp``), is flushed and
  fsynced, renamed over the target with ``os.replace`` (atomic on POSIX file systems), and the
  folder is fsynced so that the rename survives a power cut too. On any failure the temporary
  file is removed and the target is left as it was.
* ``open_dir_for_write``: the same for a whole folder: it is filled under a temporary name
  beside the target (same naming) and renamed into place, the previous folder moved aside
  first and removed after (so a reader sees the old folder or the new one, never a mix).
* A write that the file system refuses (full disk, read-only mount, no permission, quota) raises
  ``WriteError`` (an ``OSError`` with the same errno) naming the file and the reason, and saying
  that the previous file is unchanged.
* ``remove_stale_temps(folder)``: deletes the temporaries (files and folders) left by a writer
  that was killed mid-write (their process no longer runs). Call it only while holding the
  folder's lock.
* ``sha256_file(path)``: the checksum the stage markers and checkpoint manifests record.

``durable=False`` skips the fsyncs (the rename stays atomic against a killed process, not
against a power cut); the dataset generator uses it per scan and syncs once before it marks
the dataset complete.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import pathlib
import re
import shutil
import tempfile
from typing import Any, Iterator

from geoadapt_jax import faults

__all__ = ["WriteError", "is_temp_name", "open_dir_for_write", "open_for_write", "remove_stale_temps", "sha256_bytes",
           "sha256_file", "write_bytes", "write_figure", "write_json", "write_text"]

_REASONS = {
    errno.ENOSPC: "no space left on the device",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EDQUOT: "disk quota exceeded",
    errno.EFBIG: "the file is larger than this file system or the process's size limit allows",
    errno.ENAMETOOLONG: "the file name is too long",
    errno.EIO: "input/output error on the device",
}

# Files are created with the permissions open() would give them (mkstemp alone gives 0600).
_UMASK = os.umask(0)
os.umask(_UMASK)
_MODE = 0o666 & ~_UMASK
_DIR_MODE = 0o777 & ~_UMASK

_TEMP_RE = re.compile(r"^\..+\.(?P<pid>\d+)\.[A-Za-z0-9_]+\.tmp$")


class WriteError(OSError):
    """A file could not be written (the previous content of the target, if any, is unchanged)."""

    def __init__(self, path, cause: OSError, reason: str | None = None):
        code = cause.errno if cause.errno is not None else errno.EIO
        reason = reason or _REASONS.get(code, cause.strerror or str(cause))
        super().__init__(code, reason, os.fspath(path))
        self.path = pathlib.Path(path)
        self.reason = reason

    def __str__(self) -> str:
        return (f"could not write {self.path}: {self.reason} (errno {errno.errorcode.get(self.errno, self.errno)}); "
                f"the previous {self.path.name}, if there was one, is unchanged")


def is_temp_name(name: str) -> bool:
    """Whether a file name is one of this module's temporaries."""
    return _TEMP_RE.match(name) is not None


def _fsync_dir(folder: pathlib.Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems cannot fsync a directory; the rename is still atomic
    finally:
        os.close(fd)


def _temp_prefix(path: pathlib.Path) -> str:
    """The one temporary-name scheme, files and folders: ``.NAME.PID.`` + random + ``.tmp``."""
    return f".{path.name[:180]}.{os.getpid()}."


@contextlib.contextmanager
def open_for_write(path, mode: str = "wb", *, durable: bool = True, encoding: str | None = None) -> Iterator[Any]:
    """A file object whose content replaces ``path`` atomically when the block ends without error.

    ``mode`` is "wb" or "w" (text, ``encoding`` default utf-8). Raises WriteError when the file
    system refuses the write; any exception inside the block leaves ``path`` untouched.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"open_for_write: mode must be 'wb' or 'w', got {mode!r}")
    path = pathlib.Path(path)
    name = path.name
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_temp_prefix(path), suffix=".tmp")
        os.fchmod(fd, _MODE)
        kw = {} if mode == "wb" else {"encoding": encoding or "utf-8", "newline": ""}
        with os.fdopen(fd, mode, **kw) as f:
            yield f
            f.flush()
            if durable:
                os.fsync(f.fileno())
        faults.point(f"write-tmp:{name}")
        os.replace(tmp, path)
        tmp = None
        if durable:
            _fsync_dir(path.parent)
    except WriteError:
        raise
    except OSError as e:
        raise WriteError(path, e) from e
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    faults.point(f"write-done:{name}")


@contextlib.contextmanager
def open_dir_for_write(path) -> Iterator[pathlib.Path]:
    """A fresh empty folder whose content replaces the folder ``path`` when the block ends without error.

    The block writes its files into the yielded folder (a temporary ``.NAME.PID.XXXXXX.tmp``
    beside ``path``; write them with this module's functions so each file is complete). Then an
    existing ``path`` is renamed aside, the temporary renamed to ``path``, the old folder
    removed and the parent fsynced. Any exception inside the block removes the temporary and
    leaves ``path`` untouched; a refused folder operation raises WriteError.
    """
    path = pathlib.Path(path)
    tmp = aside = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = pathlib.Path(tempfile.mkdtemp(dir=path.parent, prefix=_temp_prefix(path), suffix=".tmp"))
        os.chmod(tmp, _DIR_MODE)  # what os.makedirs would give (mkdtemp gives 0700)
        yield tmp
        if path.exists():
            aside = pathlib.Path(tempfile.mkdtemp(dir=path.parent, prefix=_temp_prefix(path), suffix=".tmp"))
            os.replace(path, aside)
        os.replace(tmp, path)
        tmp = None
        _fsync_dir(path.parent)
    except WriteError:
        raise
    except OSError as e:
        raise WriteError(path, e) from e
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        if aside is not None:
            if path.exists():
                shutil.rmtree(aside, ignore_errors=True)
            else:  # the new folder never arrived: put the old one back
                with contextlib.suppress(OSError):
                    os.replace(aside, path)


def write_bytes(path, data: bytes, *, durable: bool = True) -> None:
    """Replaces ``path`` with ``data`` atomically (see the module docstring)."""
    data = bytes(data)
    with open_for_write(path, "wb", durable=durable) as f:
        # Written in two halves so that a kill between them leaves a truly half-written
        # temporary (the moment "write-half:NAME" of the crash tests).
        half = len(data) // 2
        f.write(data[:half])
        f.flush()
        faults.point(f"write-half:{pathlib.Path(path).name}")
        f.write(data[half:])


def write_text(path, text: str, *, durable: bool = True, encoding: str = "utf-8") -> None:
    """Replaces ``path`` with ``text`` atomically."""
    write_bytes(path, text.encode(encoding), durable=durable)


def write_json(path, obj, *, durable: bool = True, **dumps_kwargs) -> None:
    """Replaces ``path`` with ``json.dumps(obj, **dumps_kwargs)`` and a final newline, atomically."""
    write_text(path, json.dumps(obj, **dumps_kwargs) + "\n", durable=durable)


def write_figure(path, fig, *, durable: bool = True, **savefig_kwargs) -> None:
    """Replaces ``path`` with matplotlib figure ``fig`` atomically, in the format its suffix names
    (png without one); ``savefig_kwargs`` (dpi, ...) go to ``fig.savefig``."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format=pathlib.Path(path).suffix.lstrip(".").lower() or "png", **savefig_kwargs)
    write_bytes(path, buf.getvalue(), durable=durable)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(folder) -> list[pathlib.Path]:
    """Deletes this module's temporaries (files and folders) in ``folder`` whose writer no longer runs.

    Returns the removed paths. Only safe while no other host writes into the folder (the pid is
    checked on this host): call it while holding the folder's lock.
    """
    folder = pathlib.Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        m = _TEMP_RE.match(p.name)
        if m and not _pid_alive(int(m.group("pid"))):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
            elif p.is_file():
                with contextlib.suppress(OSError):
                    p.unlink()
                    removed.append(p)
    return removed
