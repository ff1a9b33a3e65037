"""Ordered collections of LiDAR scans with their splits, and the label-free view adaptation sees.

A ``ScanDataset`` is host-side bookkeeping only: file paths in time order, timestamps, run ids,
split index arrays, optionally poses. Scans stay on disk until ``load(i)`` reads one, so a
dataset of tens of thousands of scans costs a few megabytes.

``UnlabeledView`` is what target adaptation is allowed to touch. It is built by copying the
label-free fields out of a dataset and never holds a reference to the poses (nor to the dataset
they came from), so a bug in adaptation code cannot read ground truth by accident: asking for
poses or positions raises ``LabelAccessError``.

This module must not read files itself (the adapters do) and must not import jax.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Sequence

import numpy as np

__all__ = [
    "DatasetNotFoundError",
    "EvalPair",
    "LabelAccessError",
    "Reader",
    "ScanDataset",
    "UnlabeledView",
]


class DatasetNotFoundError(FileNotFoundError):
    """A dataset directory is missing or does not have the expected layout."""


class LabelAccessError(RuntimeError):
    """Adaptation code asked for ground truth (poses / positions) of an unlabelled target."""


class EvalPair(NamedTuple):
    """One ordered pair of runs of an inter-sequence evaluation.

    database_run, query_run: sequence ids (index into ``names``), different from each other.
    query: [Q] int64 dataset indices of the queries (query split, run ``query_run``).
    database: [D] int64 dataset indices of the database (database split, run ``database_run``).
    """

    database_run: int
    query_run: int
    query: np.ndarray
    database: np.ndarray


class Reader:
    """A picklable scan reader: ``path -> [n, 4] float32`` (x, y, z metres, intensity).

    Wraps a module-level function returning [n, 3] or [n, 4]; a missing intensity column is
    filled with zeros so every dataset hands out the same layout.
    """

    def __init__(self, fn: Callable[[str], np.ndarray]):
        self.fn = fn

    def __call__(self, path: str) -> np.ndarray:
        pts = np.asarray(self.fn(path), dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"{path}: reader {self.fn.__name__} returned shape {pts.shape}, expected [n, 3|4]")
        if pts.shape[1] == 3:
            pts = np.concatenate([pts, np.zeros((pts.shape[0], 1), np.float32)], axis=1)
        return np.ascontiguousarray(pts[:, :4])

    def __repr__(self) -> str:
        return f"Reader({getattr(self.fn, '__module__', '?')}.{getattr(self.fn, '__name__', '?')})"


def _as_index(a, num: int, what: str) -> np.ndarray:
    idx = np.asarray(a, dtype=np.int64).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= num):
        raise IndexError(f"{what}: indices must lie in [0, {num}), got range [{idx.min()}, {idx.max()}]")
    return idx


def _reindex_splits(splits: dict[str, np.ndarray], keep: np.ndarray, num: int) -> dict[str, np.ndarray]:
    """Splits of a subset: each split's members that are kept, as positions within ``keep``."""
    new_pos = np.full(num, -1, np.int64)
    new_pos[keep] = np.arange(keep.size)
    out = {}
    for name, idx in splits.items():
        mapped = new_pos[idx]
        out[name] = mapped[mapped >= 0]
    return out


def _eval_pairs(splits, sequence, names, query_split, database_split) -> list[EvalPair]:
    for s in (query_split, database_split):
        if s not in splits:
            raise KeyError(
                f"eval_pairs: split {s!r} not defined (splits: {sorted(splits)}); datasets with an "
                "inter-sequence protocol (Wild-Places, the simulated forest) define 'query' and 'database'"
            )
    q_all, db_all = splits[query_split], splits[database_split]
    pairs = []
    for i in range(len(names)):
        db = db_all[sequence[db_all] == i]
        if db.size == 0:
            continue
        for j in range(len(names)):
            if i == j:
                continue
            q = q_all[sequence[q_all] == j]
            if q.size:
                pairs.append(EvalPair(i, j, q, db))
    return pairs


@dataclasses.dataclass(eq=False)
class ScanDataset:
    """An ordered collection of scans (time order within each run).

    Fields:
      name: dataset name, e.g. "kitti", "wild_places_venman".
      paths: list[str], one scan file per entry.
      timestamps: [S] float64 seconds (per-run clock; compare only within one run).
      sequence: [S] int64 run id, an index into ``names``.
      names: tuple[str, ...], one name per run ("00", "DCC/01", "V-01", ...).
      reader: ``path -> [n, 4] float32`` (x, y, z metres in the sensor frame, intensity).
      splits: dict split name -> [k] int64 sorted indices ("train", "query", "database", ...).
      poses: [S, 4, 4] float64 T_world_sensor, or None for unlabelled data.
      meta: plain-data facts of the protocol (eval radius, test regions, preprocessing preset).
    """

    name: str
    paths: list[str]
    timestamps: np.ndarray
    sequence: np.ndarray
    names: tuple[str, ...]
    reader: Callable[[str], np.ndarray]
    splits: dict[str, np.ndarray]
    poses: np.ndarray | None = None
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        s = len(self.paths)
        self.paths = [str(p) for p in self.paths]
        self.timestamps = np.asarray(self.timestamps, np.float64).reshape(-1)
        self.sequence = np.asarray(self.sequence, np.int64).reshape(-1)
        self.names = tuple(str(n) for n in self.names)
        if self.timestamps.shape != (s,) or self.sequence.shape != (s,):
            raise ValueError(
                f"ScanDataset {self.name!r}: {s} paths but timestamps {self.timestamps.shape}, "
                f"sequence {self.sequence.shape}; expected ({s},) each"
            )
        if s and (self.sequence.min() < 0 or self.sequence.max() >= len(self.names)):
            raise ValueError(f"ScanDataset {self.name!r}: sequence ids must index names (len {len(self.names)})")
        if self.poses is not None:
            self.poses = np.asarray(self.poses, np.float64)
            if self.poses.shape != (s, 4, 4):
                raise ValueError(f"ScanDataset {self.name!r}: poses shape {self.poses.shape}, expected ({s}, 4, 4)")
        self.splits = {k: np.unique(_as_index(v, s, f"split {k!r}")) for k, v in self.splits.items()}

    def __len__(self) -> int:
        return len(self.paths)

    def __repr__(self) -> str:
        # The generated dataclass repr would print every path and pose.
        sizes = {k: int(v.size) for k, v in self.splits.items()}
        return (
            f"ScanDataset({self.name!r}, {len(self)} scans, runs {self.names}, splits {sizes}, "
            f"poses {'yes' if self.poses is not None else 'no'})"
        )

    @property
    def has_poses(self) -> bool:
        return self.poses is not None

    def load(self, i: int) -> np.ndarray:
        """Reads scan ``i`` from disk: [n, 4] float32."""
        return self.reader(self.paths[int(i)])

    def positions(self) -> np.ndarray:
        """[S, 3] float64 world positions (the translation of each pose)."""
        if self.poses is None:
            raise LabelAccessError(f"dataset {self.name!r} has no poses (unlabelled); positions are not available")
        return self.poses[:, :3, 3].copy()

    def split(self, name: str) -> np.ndarray:
        if name not in self.splits:
            raise KeyError(f"dataset {self.name!r} has no split {name!r}; available: {sorted(self.splits)}")
        return self.splits[name]

    def subset(self, split: str | Sequence[int] | np.ndarray) -> "ScanDataset":
        """A new dataset with only the scans of ``split`` (a split name or indices), order kept."""
        keep = self.split(split) if isinstance(split, str) else np.unique(_as_index(split, len(self), "subset"))
        return ScanDataset(
            name=self.name,
            paths=[self.paths[i] for i in keep],
            timestamps=self.timestamps[keep],
            sequence=self.sequence[keep],
            names=self.names,
            reader=self.reader,
            splits=_reindex_splits(self.splits, keep, len(self)),
            poses=None if self.poses is None else self.poses[keep],
            meta=dict(self.meta),
        )

    def eval_pairs(self, query_split: str = "query", database_split: str = "database") -> list[EvalPair]:
        """Every ordered pair of runs (i, j), i != j: queries = run j's ``query_split`` scans,
        database = run i's ``database_split`` scans (the Wild-Places inter-sequence protocol).
        Pairs whose query or database would be empty are left out."""
        return _eval_pairs(self.splits, self.sequence, self.names, query_split, database_split)

    def without_poses(self) -> "UnlabeledView":
        """The adaptation-facing view: the same scans, no access to ground truth."""
        return UnlabeledView(
            name=self.name,
            paths=list(self.paths),
            timestamps=self.timestamps.copy(),
            sequence=self.sequence.copy(),
            names=self.names,
            reader=self.reader,
            splits={k: v.copy() for k, v in self.splits.items()},
            meta=_label_free_meta(self.meta),
        )


def _label_free_meta(meta: dict) -> dict:
    # meta holds protocol constants only (radii, regions, presets); arrays are dropped anyway so
    # that a pose table someone put there can never travel into the view.
    return {k: v for k, v in meta.items() if not isinstance(v, np.ndarray)}


_LABEL_MSG = (
    "target labels are not available to adaptation: {what} of dataset {name!r} were removed by "
    "without_poses(); use the labelled ScanDataset for evaluation or for the supervised upper bound"
)


class UnlabeledView:
    """Scans, timestamps and run ids of a dataset, with no poses (the adaptation-facing view).

    Fields (copies, not references into the labelled dataset):
      name, paths, timestamps [S] float64, sequence [S] int64, names, reader, splits, meta.
    ``poses`` and ``positions()`` raise ``LabelAccessError``.
    """

    __slots__ = ("name", "paths", "timestamps", "sequence", "names", "reader", "splits", "meta")
    has_poses = False

    def __init__(self, name, paths, timestamps, sequence, names, reader, splits, meta=None):
        self.name = name
        self.paths = list(paths)
        self.timestamps = np.asarray(timestamps, np.float64)
        self.sequence = np.asarray(sequence, np.int64)
        self.names = tuple(names)
        self.reader = reader
        self.splits = dict(splits)
        self.meta = dict(meta or {})

    def __len__(self) -> int:
        return len(self.paths)

    def __repr__(self) -> str:
        return f"UnlabeledView({self.name!r}, {len(self)} scans, runs {self.names}, splits {sorted(self.splits)})"

    @property
    def poses(self):
        raise LabelAccessError(_LABEL_MSG.format(what="poses", name=self.name))

    def positions(self):
        raise LabelAccessError(_LABEL_MSG.format(what="positions", name=self.name))

    def load(self, i: int) -> np.ndarray:
        """Reads scan ``i`` from disk: [n, 4] float32."""
        return self.reader(self.paths[int(i)])

    def split(self, name: str) -> np.ndarray:
        if name not in self.splits:
            raise KeyError(f"view {self.name!r} has no split {name!r}; available: {sorted(self.splits)}")
        return self.splits[name]

    def subset(self, split: str | Sequence[int] | np.ndarray) -> "UnlabeledView":
        keep = self.split(split) if isinstance(split, str) else np.unique(_as_index(split, len(self), "subset"))
        return UnlabeledView(
            self.name,
            [self.paths[i] for i in keep],
            self.timestamps[keep],
            self.sequence[keep],
            self.names,
            self.reader,
            _reindex_splits(self.splits, keep, len(self)),
            self.meta,
        )

    def eval_pairs(self, query_split: str = "query", database_split: str = "database") -> list[EvalPair]:
        return _eval_pairs(self.splits, self.sequence, self.names, query_split, database_split)

    def without_poses(self) -> "UnlabeledView":
        return self

    def __getstate__(self):
        return {k: getattr(self, k) for k in self.__slots__}

    def __setstate__(self, state):
        for k in self.__slots__:
            setattr(self, k, state[k])
