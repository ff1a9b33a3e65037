"""Run logging: `metrics.jsonl` (one JSON object a line) and a tqdm progress bar.

Each record is written with a single `write` on a file opened in append mode and flushed, so a
killed run leaves whole lines only (a reader skips at most a torn last line, see `read_metrics`);
a writer opening a file that ends in a torn line ends that line first, so a resumed run's records
stay readable.
"""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np
from tqdm.auto import tqdm


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if hasattr(v, "item") and np.ndim(v) == 0:
        v = v.item()
    elif hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)  # JSON has no NaN/Inf
    return v


class MetricsWriter:
    """Appends records to `path` (created with its folder). Usable as a context manager."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        torn = False
        if os.path.isfile(self.path) and os.path.getsize(self.path):
            with open(self.path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                torn = f.read(1) != b"\n"
        self._f = open(self.path, "a", encoding="utf-8")
        if torn:
            # A run killed mid-line left a torn record: end it, so the next record starts a line.
            self._f.write("\n")
            self._f.flush()

    def write(self, step: int, metrics: dict, **fields) -> None:
        """One line: {"step": step, "time": unix seconds, **fields, **metrics} (arrays to lists)."""
        rec = {"step": int(step), "time": time.time(), **_plain(fields), **_plain(dict(metrics))}
        self._f.write(json.dumps(rec) + "\n")
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """All complete records of a metrics.jsonl (a torn last line from a kill is skipped)."""
    out = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


class Progress:
    """tqdm bar over optimizer steps showing the loss and the throughput in clouds/s."""

    def __init__(self, total: int, desc: str, clouds_per_step: int, initial: int = 0, disable: bool | None = None):
        self.bar = tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, disable=disable, leave=False)
        self.clouds_per_step = clouds_per_step
        self._t = time.perf_counter()

    def update(self, loss: float, n: int = 1) -> float:
        """Advance n steps; returns the clouds/s since the last update."""
        now = time.perf_counter()
        rate = n * self.clouds_per_step / max(now - self._t, 1e-9)
        self._t = now
        self.bar.set_postfix(loss=f"{loss:.4f}", clouds_s=f"{rate:.1f}")
        self.bar.update(n)
        return rate

    def close(self):
        self.bar.close()
