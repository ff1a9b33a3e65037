"""One writer per folder: a lock file that names its holder and dies with it.

``FolderLock(folder).acquire()`` takes an exclusive ``flock`` on ``folder/.lock`` and writes the
holder into it (pid, host, start time, command line). The kernel drops the lock when the
holding process ends in any way, SIGKILL included, so a lock is never left held by a dead
process; the file's stale content is then recognised ("pid N on this host no longer runs") and
taken over with a message. A second process that finds the lock held stops at once with
``FolderBusyError`` naming the holder (``acquire(wait=True)`` waits for it instead).

Where a file system offers no ``flock`` (some network mounts), the lock falls back to the
content alone: it is held if it names a live process on this host, or any process on another
host (which this host cannot check); a dead holder on this host is taken over.

Within one process the lock is re-entrant (a second ``FolderLock`` on the same folder shares
the first one's hold); it guards against other processes, not threads.
"""

from __future__ import annotations

import datetime
import errno
import json
import logging
import os
import pathlib
import socket
import sys
import threading
import time

try:
    import fcntl
except ImportError:  # not POSIX: content-only locking
    fcntl = None

__all__ = ["LOCK_NAME", "FolderBusyError", "FolderLock", "read_holder"]

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"

_registry: dict[str, list] = {}  # real path -> [fd, hold count]
_registry_lock = threading.Lock()


class FolderBusyError(RuntimeError):
    """Another process holds the folder's lock."""

    def __init__(self, folder, holder: dict | None, what: str, lock_file=None):
        self.folder, self.holder = pathlib.Path(folder), holder or {}
        lock_file = lock_file or self.folder / LOCK_NAME
        super().__init__(f"{what} {self.folder} is in use by {describe_holder(self.holder)}; wait for it to finish or "
                         f"stop it, then run again (lock file {lock_file})")


def describe_holder(h: dict) -> str:
    if not h.get("pid"):
        return "another process (it has not written its details yet)"
    cmd = " ".join(h.get("argv") or [])[:160]
    return (f"pid {h['pid']} on host {h.get('host', '?')}, started {h.get('started', '?')}"
            + (f" ({cmd})" if cmd else ""))


def read_holder(lock) -> dict | None:
    """The holder recorded in a lock file (or a folder's ``.lock``); None when there is no readable record."""
    lock = pathlib.Path(lock)
    if lock.is_dir():
        lock = lock / LOCK_NAME
    try:
        text = lock.read_text(encoding="utf-8")
        h = json.loads(text) if text.strip() else None
        return h if isinstance(h, dict) else None
    except (OSError, ValueError):
        return None


def _alive_here(h: dict) -> bool:
    if h.get("host") != socket.gethostname():
        return True  # cannot check another host's processes: assume it runs
    try:
        os.kill(int(h["pid"]), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, KeyError, TypeError, ValueError):
        return True
    return True


def _record() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"), "argv": list(sys.argv)}


class FolderLock:
    """Exclusive lock of one folder by this process (see the module docstring).

    folder: created if missing. what: how messages name it ("workdir", "dataset folder").
    lock_file: where the lock lives (default ``folder/.lock``; beside the folder keeps the
      folder's own content untouched).
    """

    def __init__(self, folder, what: str = "workdir", lock_file=None):
        self.folder = pathlib.Path(folder)
        self.path = pathlib.Path(lock_file) if lock_file is not None else self.folder / LOCK_NAME
        self.what = what
        self._held = False

    def acquire(self, wait: bool = False, poll_s: float = 1.0) -> "FolderLock":
        """Takes the lock; FolderBusyError when another process holds it (``wait``: block until free)."""
        if self._held:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        key = os.path.realpath(self.path)
        announced = False
        while True:
            with _registry_lock:
                if key in _registry:
                    _registry[key][1] += 1
                    self._held = True
                    return self
                try:
                    fd = self._try_lock()
                except FolderBusyError as busy:
                    if not wait:
                        raise
                    if not announced:
                        log.warning("waiting for %s, which holds %s %s", describe_holder(busy.holder), self.what,
                                    self.folder)
                        announced = True
                else:
                    _registry[key] = [fd, 1]
                    self._held = True
                    return self
            time.sleep(poll_s)

    def _try_lock(self) -> int:
        from geoadapt_jax.atomic import WriteError

        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        except OSError as e:  # a read-only or full file system: nothing could be written there anyway
            raise WriteError(self.path, e) from e
        try:
            flocked = False
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    flocked = True
                except BlockingIOError:
                    raise FolderBusyError(self.folder, self._holder_after_wait(), self.what, self.path) from None
                except OSError as e:
                    if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                        raise
            prev = read_holder(self.path)
            if prev and prev.get("pid") != os.getpid():
                if not flocked and _alive_here(prev):
                    raise FolderBusyError(self.folder, prev, self.what, self.path)
                log.warning("%s %s: taking over the lock of %s, which no longer runs", self.what, self.folder,
                            describe_holder(prev))
            data = json.dumps(_record()).encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
            os.fsync(fd)
            return fd
        except BaseException:
            os.close(fd)
            raise

    def _holder_after_wait(self) -> dict | None:
        # The holder writes its record right after taking the lock; give it a moment.
        for _ in range(20):
            h = read_holder(self.path)
            if h:
                return h
            time.sleep(0.05)
        return None

    def release(self) -> None:
        if not self._held:
            return
        self._held = False
        key = os.path.realpath(self.path)
        with _registry_lock:
            entry = _registry.get(key)
            if entry is None:
                return
            entry[1] -= 1
            if entry[1] > 0:
                return
            fd = entry[0]
            del _registry[key]
            try:
                os.ftruncate(fd, 0)  # a released lock names nobody
            except OSError:
                pass
            os.close(fd)  # drops the flock

    @property
    def held(self) -> bool:
        return self._held

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
