"""Keep freed memory in the process, so that a jitted step does not fault its buffers in again.

XLA:CPU allocates the temporaries of a computation on every call: about 440 MB for the demo's
pre-training step (24 clouds of 1,024 points, forward and backward). glibc serves an allocation
that large from a thread's arena with a fresh ``mmap`` and unmaps it when it is freed, so every
step touches about 110,000 new pages: measured on a 2-core CPU, 250 ms of kernel time a step
beside 330 ms of user time, and the step took 340-420 ms. With the settings below the same step
takes 260-285 ms (about 19,000 page faults, 40 ms of kernel time), with the same results to
the last bit: where memory comes from does not change what is computed.

``tune_allocator()`` sets, through glibc's ``mallopt``:
  - ``M_ARENA_MAX`` 1: every thread allocates from the main heap (a thread arena cannot hold
    an allocation of hundreds of MB, so it maps one);
  - ``M_MMAP_MAX`` 0 and ``M_MMAP_THRESHOLD`` 32 MiB: no allocation is served by ``mmap``;
  - ``M_TRIM_THRESHOLD`` 2 GiB - 1: freed memory at the top of the heap stays mapped.

The cost: the process keeps its high-water mark of heap memory instead of giving it back
between steps, and a single heap fragments more (the demo's peak resident memory rose from
2.7 GB to 3.5-3.6 GB; benchmarks/RESULTS.md, "demo"). Call it first thing in a process,
before JAX has run anything (its threads keep the arena they first allocate from);
``python -m experiments.run`` and the ``geoadapt`` command do (the test suite keeps glibc as
it comes and tests the setting in processes of its own). ``GEOADAPT_ALLOCATOR=system`` in
the environment leaves the allocator as it is. On a C library without ``mallopt`` (not
glibc) it does nothing.

Memory that is kept this way is not resident-new when it is reused, so a measurement of how
much a piece of code makes the process grow (peak resident set size) sees only what exceeds
the kept heap; ``release_free_memory()`` (glibc's ``malloc_trim(0)``) gives the free memory
back first (where ``is_tuned()``), as the readers' memory bounds and the benchmarks' ``PeakRSS``
do.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["ENV_VAR", "SETTINGS", "is_tuned", "release_free_memory", "tune_allocator"]

ENV_VAR = "GEOADAPT_ALLOCATOR"

# glibc's mallopt parameters (malloc.h) and the values set.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -3, -4, -8
SETTINGS = {"M_ARENA_MAX": 1, "M_MMAP_MAX": 0, "M_MMAP_THRESHOLD": 32 * 2**20, "M_TRIM_THRESHOLD": 2**31 - 1}
_CODES = {"M_ARENA_MAX": _M_ARENA_MAX, "M_MMAP_MAX": _M_MMAP_MAX, "M_MMAP_THRESHOLD": _M_MMAP_THRESHOLD,
          "M_TRIM_THRESHOLD": _M_TRIM_THRESHOLD}
_applied: dict | None = None


def _libc():
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        lib = ctypes.CDLL(name)
    except OSError:
        return None
    return lib if hasattr(lib, "mallopt") and hasattr(lib, "gnu_get_libc_version") else None


def tune_allocator() -> dict | None:
    """Apply ``SETTINGS`` to glibc's allocator (once per process); returns them, or None when
    ``GEOADAPT_ALLOCATOR=system`` or the C library is not glibc.

    Raises ValueError when ``GEOADAPT_ALLOCATOR`` holds anything but "system" or "tuned", or
    when glibc refuses a setting.
    """
    global _applied
    mode = os.environ.get(ENV_VAR, "tuned").strip().lower()
    if mode not in ("tuned", "system"):
        raise ValueError(f"{ENV_VAR} must be 'tuned' (the default) or 'system', got {os.environ[ENV_VAR]!r}")
    if mode == "system":
        return None
    if _applied is not None:
        return _applied
    lib = _libc()
    if lib is None:
        return None
    for name, value in SETTINGS.items():
        if lib.mallopt(ctypes.c_int(_CODES[name]), ctypes.c_int(value)) != 1:
            raise ValueError(f"tune_allocator: glibc refused mallopt({name}, {value})")
    _applied = dict(SETTINGS)
    return _applied


def release_free_memory() -> bool:
    """Give the heap's free memory back to the system (glibc ``malloc_trim(0)``), e.g. before
    measuring how much resident memory a call adds. Returns False where that is not glibc."""
    lib = _libc()
    if lib is None or not hasattr(lib, "malloc_trim"):
        return False
    lib.malloc_trim(ctypes.c_size_t(0))
    return True


def is_tuned() -> bool:
    """Whether ``tune_allocator`` applied its settings in this process."""
    return _applied is not None
