"""Host-side loops around jitted functions: fixed-size chunks, the last one padded.

A jitted function compiles once per input shape, so work over a variable number of rows runs
in chunks of one fixed size: every chunk is cut from the rows, the last one padded up to that
size, the function is called on it and the padded rows of its outputs are dropped.
``map_chunks`` is that loop; ``pad_rows`` its padding, for loops that schedule the calls
themselves (threads, pipelining).

Host numpy only: nothing here is traced or jitted, and the arrays passed to ``fn`` are numpy
(placing them on a device is ``fn``'s job, so it can shard them or time the transfer).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import numpy as np

__all__ = ["map_chunks", "pad_rows"]

PAD_MODES = ("first", "last", "zeros")


def pad_rows(x, size: int, pad: str = "first") -> np.ndarray:
    """``x`` [n, ...] with rows appended up to ``size`` rows (n <= size; n >= 1 unless "zeros").

    pad: "first" repeats row 0, "last" repeats row n - 1, "zeros" appends zeros of x's dtype.
    Returns [size, ...] of x's dtype; x itself (not a copy) when n == size.
    """
    x = np.asarray(x)
    n = x.shape[0]
    if pad not in PAD_MODES:
        raise ValueError(f"pad_rows: pad must be one of {PAD_MODES}, got {pad!r}")
    if not 0 <= n <= size:
        raise ValueError(f"pad_rows: {n} rows do not fit in size {size}")
    if n == size:
        return x
    if pad == "zeros":
        fill = np.zeros((size - n,) + x.shape[1:], x.dtype)
    else:
        if n == 0:
            raise ValueError(f"pad_rows: pad={pad!r} needs at least one row to repeat")
        row = x[:1] if pad == "first" else x[n - 1:]
        fill = np.repeat(row, size - n, axis=0)
    return np.concatenate([x, fill])


def map_chunks(fn: Callable[..., Any], arrays: Sequence, chunk: int, *, pad: str = "first",
               on_chunk: Callable[[int, int], None] | None = None) -> Any:
    """``fn`` over the rows of ``arrays`` in chunks of exactly ``chunk`` rows, outputs concatenated.

    Args:
      fn: called as ``fn(start, *chunk_arrays)`` for start = 0, chunk, 2 chunk, ...: ``start``
        is the index of the chunk's first row (an int) and every chunk array is [chunk, ...],
        rows start..start + chunk - 1 of its array, the last chunk padded with ``pad_rows``.
        Returns an array [chunk, ...] or a pytree (tuple, dict) of them; row i of each belongs
        to row start + i of the inputs.
      arrays: the inputs, each [R, ...] with the same number R of rows (numpy or array-likes).
      chunk: rows per call, used as given (so a caller can round it to a multiple of the device
        count, or keep it above R so one compiled shape serves inputs of any size); >= 1.
      pad: how the last chunk is filled: "first" / "last" (copies of that chunk's first / last
        row, so an index array stays in range) or "zeros"; the filler rows' outputs are dropped.
      on_chunk: optional ``on_chunk(start, stop)`` after each chunk's outputs are read back
        (progress bars, fault points); stop - start real rows.

    Returns:
      fn's output structure with every leaf [R, ...] (numpy; chunks in row order), or None when
      R == 0 (fn is never called, so the structure is unknown).

    Chunks run one after another and each chunk's outputs are copied to the host before the next
    call, so peak device memory is one chunk's.
    """
    arrays = [np.asarray(a) if not hasattr(a, "shape") else a for a in arrays]
    if not arrays:
        raise ValueError("map_chunks: needs at least one input array")
    rows = arrays[0].shape[0]
    if any(a.shape[0] != rows for a in arrays):
        raise ValueError(f"map_chunks: inputs disagree in their number of rows: {[a.shape[0] for a in arrays]}")
    chunk = int(chunk)
    if chunk < 1:
        raise ValueError(f"map_chunks: chunk must be >= 1, got {chunk}")
    outs = []
    for start in range(0, rows, chunk):
        stop = min(start + chunk, rows)
        block = [pad_rows(a[start:stop], chunk, pad) for a in arrays]
        out = fn(start, *block)
        outs.append(jax.tree.map(lambda y, n=stop - start: np.asarray(y)[:n], out))
        if on_chunk is not None:
            on_chunk(start, stop)
    if not outs:
        return None
    return jax.tree.map(lambda *ys: np.concatenate(ys), *outs)
