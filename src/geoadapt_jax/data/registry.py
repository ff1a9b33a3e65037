"""The dataset kinds an experiment config can name, and how a config section opens one.

A config section ``source`` / ``target`` has ``kind`` (a key of :data:`LOADERS`), ``root``,
optional ``args`` (keyword arguments of the loader) and, for ``kind="synthetic"``, an optional
``generate`` block that writes the simulated dataset first.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import numpy as np

__all__ = ["KINDS", "holdout_split", "loader", "open_dataset"]

KINDS = ("synthetic", "kitti", "kitti_bev", "mulran", "nclt", "alita", "wild_places", "folder")


def loader(kind: str) -> Callable[..., Any]:
    """The loader of a dataset kind (``data.load_<kind>``); ValueError naming the known kinds."""
    from geoadapt_jax import data

    if kind not in KINDS:
        raise ValueError(f"unknown dataset kind {kind!r}; known: {sorted(KINDS)}")
    return getattr(data, f"load_{kind}")


def open_dataset(section) -> Any:
    """Opens the dataset a config section describes (``kind``, ``root``, ``args``).

    A simulated dataset (``kind="synthetic"``) with a ``generate`` block is generated first
    when its root does not hold it yet (skipped when it does, resumed when partial).
    """
    kind, root = section.kind, section.root
    if kind == "synthetic" and section.get("generate") is not None:
        # root is the parent folder; the dataset lands in root/<world>_<sensor>/.
        from geoadapt_jax.data import synthetic

        g = section.generate
        t0 = time.perf_counter()
        root = synthetic.generate_dataset(world=g.world, sensor=g.sensor, runs=int(g.runs),
                                          scans_per_run=int(g.scans_per_run), seed=int(g.seed), out=root,
                                          revisit_changes=g.get("revisit_changes"))
        dt = time.perf_counter() - t0
        if dt > 2.0:
            print(f"[geoadapt]   simulated {g.world} world ({g.sensor}, {g.runs} runs x {g.scans_per_run} scans) "
                  f"ready in {dt:.0f} s", flush=True)
    args = dict(section.get("args") or {})
    return loader(kind)(root, **args)


def holdout_split(ds, holdout_runs: Sequence[int]):
    """(train dataset, validation dataset or None) of a labelled source: validation queries come
    from the held-out runs (indices modulo the number of runs), against the first run as
    database. None when nothing is held out or the source has a single run."""
    runs = np.unique(ds.sequence)
    hold = [r for r in runs if int(r) in {int(h) % len(runs) for h in holdout_runs}]
    if not hold or len(runs) < 2:
        return ds, None
    train_idx = np.flatnonzero(~np.isin(ds.sequence, hold))
    val_idx = np.flatnonzero(np.isin(ds.sequence, hold) | (ds.sequence == runs[0]))
    return ds.subset(train_idx), ds.subset(val_idx)
