"""Named moments at which a test can kill the process, for the crash-consistency tests.

``point(name)`` is called at the moments that matter for a killed run: a temporary file written
but not yet renamed, a scan of a simulated dataset written, a train step or checkpoint done, a
stage marker written, and so on (names such as ``write-tmp:results.json``,
``generate:scan``, ``train-step:pretrain``, ``stage-done:gcc``). It does nothing unless one of
two environment variables is set when the process starts:

* ``GEOADAPT_KILL_AT=PATTERN[@N]``: the process sends itself SIGKILL at the N-th (default the
  first) point whose name matches the shell-style ``PATTERN`` (``fnmatch``). Nothing runs after
  it: no ``finally`` block, no atexit handler, no buffered write, exactly as for a kill from
  outside, but at a moment that repeats run after run.
* ``GEOADAPT_FAULT_TRACE=FILE``: every point reached is appended to FILE, one name a line (what
  the tests read to choose their moments).

This module must stay free of imports beyond the standard library: it is imported by the
low-level writers.
"""

from __future__ import annotations

import fnmatch
import os
import signal
import threading

__all__ = ["KILL_ENV", "TRACE_ENV", "point"]

KILL_ENV = "GEOADAPT_KILL_AT"
TRACE_ENV = "GEOADAPT_FAULT_TRACE"

_lock = threading.Lock()
_pattern: str | None = None
_target = 1
_seen = 0
_trace = os.environ.get(TRACE_ENV) or None

_spec = os.environ.get(KILL_ENV) or None
if _spec:
    _pattern, _, _n = _spec.rpartition("@") if "@" in _spec else (_spec, "", "1")
    _target = int(_n)
    if _target < 1:
        raise ValueError(f"{KILL_ENV}={_spec!r}: the occurrence after '@' must be >= 1")

_active = bool(_pattern or _trace)


def point(name: str) -> None:
    """A named moment; kills the process here if ``GEOADAPT_KILL_AT`` selects it (see module doc)."""
    if not _active:
        return
    global _seen
    with _lock:
        if _trace:
            with open(_trace, "a", encoding="utf-8") as f:
                f.write(name + "\n")
        if _pattern is not None and fnmatch.fnmatchcase(name, _pattern):
            _seen += 1
            if _seen == _target:
                os.kill(os.getpid(), signal.SIGKILL)
