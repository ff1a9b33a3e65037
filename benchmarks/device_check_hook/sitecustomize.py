"""Peak device memory of every Python process of benchmarks/device_check.sh (on its PYTHONPATH).

When ``DEVICE_CHECK_PEAKS`` names a file, each process that imported jax appends one JSON line
to it at exit: the largest ``peak_bytes_in_use`` over its local devices (accelerators report
it) or, on the CPU, where device memory is host memory, the process's peak resident set. The
check's table takes the maximum over the lines of a step. Nothing happens without the variable.
Must not import jax itself (processes that never use it stay untouched).
"""

import atexit
import json
import os
import sys


def _record():
    path = os.environ.get("DEVICE_CHECK_PEAKS")
    jax = sys.modules.get("jax")
    if not path or jax is None:
        return
    bridge = sys.modules.get("jax._src.xla_bridge")
    if bridge is None or not getattr(bridge, "_backends", None):
        return  # jax imported but never started a backend: nothing to report, nothing to start
    try:
        import resource

        devices = jax.local_devices()
        stats = [d.memory_stats() or {} for d in devices]
        peak = max((s.get("peak_bytes_in_use", 0) for s in stats), default=0)
        kind = devices[0].platform if peak else "host-rss"
        if not peak:
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps({"pid": os.getpid(), "argv": sys.argv[:3], "kind": kind, "peak_bytes": int(peak)}) + "\n")
    except Exception as e:  # a report must never turn a passing step into a failing one
        print(f"device_check_hook: could not record peak memory: {e}", file=sys.stderr)


# jax's own atexit handler frees its backends, and atexit runs its handlers last-registered
# first, so a handler registered here (before jax is imported) would find them gone. The
# threading module's exit callbacks run before every atexit handler.
try:
    import threading

    threading._register_atexit(_record)
except (AttributeError, RuntimeError):
    atexit.register(_record)
