"""What the benchmarks share: timers, peak memory, one process per setting, and the result tables.

    from benchmarks import harness

* Timers: `timeit` (best of repeats within a time budget), `best_of` (several callables timed in
  interleaved rounds, so that each sees the same spread of load on a shared machine),
  `median_time`, `mean_time`. A timed callable must wait for its result itself
  (`block(x)` = `jax.block_until_ready`); the first call of each is a warm-up (compilation).
* Memory: `maxrss_mib` (the process's peak resident set, everything it ever held), `PeakRSS` (the
  peak above the level at entry, sampled while a block runs), `device_peak_mib` (the largest
  `peak_bytes_in_use` an accelerator reports; None on the CPU), `xla_temp_mib` (XLA's temporary
  buffers of a compiled call).
* `isolated(fn, **kwargs)`: runs ``fn(**kwargs)`` in a fresh interpreter (its own peak memory, its
  own XLA flags) and returns the JSON it returned.
* `write_table(topic, name, text, command)`: writes a table into benchmarks/results/<topic>.md
  atomically, between marker comments, with the command that reproduced it; the human-written
  text around the markers is kept.

Must not import jax at import time: a child process sets XLA_FLAGS / JAX_PLATFORMS before jax
starts, and benchmarks that measure no jax code should not pay for it.
"""

from __future__ import annotations

import importlib
import json
import os
import pathlib
import resource
import shlex
import subprocess
import sys
import threading
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PYTHON = ".venv/bin/python"  # how the recorded commands name the interpreter (run from ROOT)
_RESULT_TAG = "BENCHMARK_RESULT "


# ---------------------------------------------------------------------------------------- timing
def block(x):
    """Waits for every array in ``x`` (a pytree) and returns it; plain values pass through."""
    jax = sys.modules.get("jax")
    return jax.block_until_ready(x) if jax is not None else x


def timeit(fn, min_reps: int = 3, budget_s: float = 3.0, max_reps: int = 50) -> float:
    """Best wall time of ``fn()`` in seconds: one warm-up call, then at least ``min_reps`` calls and
    more while ``budget_s`` lasts (at most ``max_reps``). The minimum, because the machine is shared."""
    fn()
    best, spent, reps = float("inf"), 0.0, 0
    while reps < min_reps or (spent < budget_s and reps < max_reps):
        t = time.perf_counter()
        fn()
        dt = time.perf_counter() - t
        best, spent, reps = min(best, dt), spent + dt, reps + 1
    return best


def best_of(fns: dict, rounds: int, timer=None, warm: bool = True) -> dict:
    """Best time (seconds) of each callable of ``fns`` over ``rounds`` interleaved rounds.

    Each round times every callable once, in order, with ``timer(fn)`` (default: one call); the
    callables are warmed up first unless ``warm`` is False (a ``timer`` such as `timeit` warms its
    own). Returns {name: seconds}, in the order of ``fns``.
    """
    if warm:
        for f in fns.values():
            f()
    timer = timer or _once
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for name, f in fns.items():
            best[name] = min(best[name], timer(f))
    return best


def _once(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def median_time(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` calls after one warm-up call."""
    fn()
    ts = sorted(_once(fn) for _ in range(repeats))
    mid = len(ts) // 2
    return ts[mid] if len(ts) % 2 else 0.5 * (ts[mid - 1] + ts[mid])


def mean_time(fn, reps: int) -> float:
    """Mean wall time of ``fn()`` in seconds over ``reps`` back-to-back calls after one warm-up call."""
    fn()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps


def cpu_seconds() -> float:
    """CPU seconds (user + system) this process has used, all its threads together."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# ---------------------------------------------------------------------------------------- memory
def maxrss_mib() -> float:
    """Peak resident set size of this process over its whole life, MiB (ru_maxrss, KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rss_mib() -> float:
    """Current resident set size of this process, MiB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


class PeakRSS:
    """Peak resident memory (MiB) while the block runs, sampled every 2 ms by a thread: ``peak``,
    ``base`` (at entry) and ``delta`` = peak - base (the process-lifetime ru_maxrss would include
    warm-up and compilation). In a process whose allocator keeps freed memory
    (``allocator.tune_allocator``) the heap's free memory is given back first
    (``allocator.release_free_memory``), so that the block's growth shows."""

    def __enter__(self):
        from geoadapt_jax.allocator import is_tuned, release_free_memory

        if is_tuned():
            release_free_memory()
        self.base = self.peak = rss_mib()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()
        return self

    def _poll(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_mib())
            time.sleep(0.002)

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, rss_mib())
        self.delta = self.peak - self.base


def device_peak_mib() -> float | None:
    """Largest ``peak_bytes_in_use`` over the local devices, MiB; None where the devices report no
    memory statistics (the CPU) or jax never started a backend."""
    jax = sys.modules.get("jax")
    if jax is None:
        return None
    stats = [d.memory_stats() or {} for d in jax.local_devices()]
    peak = max((s.get("peak_bytes_in_use", 0) for s in stats), default=0)
    return peak / 2**20 if peak else None


def xla_temp_mib(jitted, *args, **kwargs) -> float:
    """XLA's temporary-buffer size of ``jitted(*args, **kwargs)`` once compiled, MiB (0 if unknown)."""
    mem = jitted.lower(*args, **kwargs).compile().memory_analysis()
    return (mem.temp_size_in_bytes if mem else 0) / 2**20


# ------------------------------------------------------------------------- one process per setting
def _module_name(fn) -> str:
    mod = fn.__module__
    if mod == "__main__":  # a script run with -m: its importable name
        spec = getattr(sys.modules["__main__"], "__spec__", None)
        if spec is None:
            raise ValueError(f"isolated: {fn.__qualname__} is defined in a script run by path; run it as "
                             f"`python -m benchmarks.<topic>` from {ROOT}")
        mod = spec.name
    return mod


def isolated(fn, *, env: dict | None = None, unset=(), check: bool = True, **kwargs):
    """Runs ``fn(**kwargs)`` in a fresh Python process and returns what it returned (through JSON).

    ``fn`` must be a module-level function of an importable module; ``kwargs`` and the result must
    be JSON-serialisable. ``env`` adds variables to the child's environment and ``unset`` removes
    some (e.g. XLA_FLAGS, fixed once jax starts). The child runs in the repository root. Raises
    RuntimeError with the end of the child's stderr when it fails (``check``; else returns None).
    """
    child_env = {k: v for k, v in os.environ.items() if k not in set(unset)}
    child_env.update(env or {})
    cmd = [sys.executable, "-m", "benchmarks.harness", f"{_module_name(fn)}:{fn.__qualname__}", json.dumps(kwargs)]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=child_env)
    if out.returncode != 0:
        if not check:
            return None
        raise RuntimeError(f"{fn.__qualname__}({kwargs}) failed in its own process (exit {out.returncode}):\n"
                           f"{out.stderr[-3000:]}")
    for line in reversed(out.stdout.splitlines()):
        if line.startswith(_RESULT_TAG):
            return json.loads(line[len(_RESULT_TAG):])
    raise RuntimeError(f"{fn.__qualname__}({kwargs}): the child printed no result; its output ended with:\n"
                       f"{out.stdout[-2000:]}{out.stderr[-2000:]}")


def _child_main(target: str, kwargs: str) -> None:
    module, _, name = target.partition(":")
    fn = importlib.import_module(module)
    for part in name.split("."):
        fn = getattr(fn, part)
    result = fn(**json.loads(kwargs))
    sys.stdout.flush()
    print(_RESULT_TAG + json.dumps(result), flush=True)


# -------------------------------------------------------------------------------- result tables
def command(module: str, argv=None) -> str:
    """The command line that reproduces this run, as the results files record it."""
    args = sys.argv[1:] if argv is None else list(argv)
    return " ".join([PYTHON, "-m", module, *(shlex.quote(a) for a in args)])


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- benchmark:{name} (written by the benchmark; edit outside these markers) -->", f"<!-- /benchmark:{name} -->"


def write_table(topic: str, name: str, text: str, cmd: str, *, path=None) -> pathlib.Path:
    """Writes ``text`` (a Markdown table and its notes) with the command ``cmd`` into
    benchmarks/results/<topic>.md (or ``path``), between the markers of ``name``.

    The markers' old content is replaced; everything outside them is kept as it is. A file
    without them gets the block appended at its end (a new file: just the block). Written
    atomically: a reader sees the old file or the new one, never a part.
    """
    from geoadapt_jax import atomic

    path = pathlib.Path(path) if path is not None else RESULTS / f"{topic}.md"
    begin, end = _markers(name)
    block_text = f"{begin}\nCommand:\n\n    {cmd}\n\n{text.strip()}\n{end}"
    old = path.read_text(encoding="utf-8") if path.is_file() else ""
    i, j = old.find(begin), old.find(end)
    if i >= 0 and j > i:
        new = old[:i] + block_text + old[j + len(end):]
    elif old.strip():
        new = old.rstrip("\n") + "\n\n" + block_text + "\n"
    else:
        new = block_text + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(path, new)
    return path


def add_write_flag(parser) -> None:
    """The ``--write`` flag every measurement takes: record its table in benchmarks/results/."""
    parser.add_argument("--write", action="store_true",
                        help="write the table (and this command) into benchmarks/results/<topic>.md")


def emit(args, topic: str, name: str, lines) -> str:
    """Prints a measurement's table (``lines`` joined) and, with ``--write``, records it with the
    command that reproduced it (:func:`write_table`); returns the text."""
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_table(topic, name, text, args.cmd)
    return text


def measurements(parser):
    """The sub-commands of a topic's parser (one per measurement); each one added takes
    ``--write`` and ``--smoke``."""
    sub = parser.add_subparsers(dest="measurement", required=True)
    add = sub.add_parser

    def add_measurement(name, **kwargs):
        p = add(name, **kwargs)
        add_write_flag(p)
        p.add_argument("--smoke", action="store_true", help="the smallest sizes (checks that it runs; measures nothing)")
        return p

    sub.add_parser = add_measurement
    return sub


def run_measurement(parser, module: str, smoke: dict, argv=None, adjust=None):
    """Parses ``argv`` with a topic's parser and runs the chosen measurement (``args.run(args)``):
    ``args.cmd`` is the command that reproduces it, ``--smoke`` lays ``smoke[measurement]`` over
    the arguments, ``adjust(args)`` may change them last."""
    args = parser.parse_args(argv)
    args.cmd = command(module, argv)
    if args.smoke:
        vars(args).update(smoke[args.measurement])
    if adjust is not None:
        adjust(args)
    return args.run(args)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit("usage: python -m benchmarks.harness MODULE:FUNCTION JSON_KWARGS")
    _child_main(sys.argv[1], sys.argv[2])
