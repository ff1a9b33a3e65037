"""Pseudo-labels over several processes: each labels its own anchors into a part file, process 0 merges.

Process ``k`` of ``n`` writes ``<workdir>/pseudo_labels.part-<k>-of-<n>.npz`` (a
``PseudoLabels`` file of its rows, anchors holding cloud ids); ``merge_pseudo_label_parts``
puts the rows of all parts in anchor order into ``pseudo_labels.npz``. The names and the format
are the ones earlier runs wrote, so their parts still merge.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np
from jax.sharding import Mesh

from geoadapt_jax import distributed
from geoadapt_jax.pseudo_labels.labels import PseudoLabels, label_pairs
from geoadapt_jax.pseudo_labels.retrieval import retrieve_topk
from geoadapt_jax.pseudo_labels.scoring import score_candidates

__all__ = ["PART_PATTERN", "merge_pseudo_label_parts", "pseudo_label_part_path", "pseudo_label_shard"]

PART_PATTERN = "pseudo_labels.part-{k}-of-{n}.npz"


def pseudo_label_part_path(workdir, k: int, n: int) -> str:
    """Path of part ``k`` (0-based) of ``n``: ``<workdir>/pseudo_labels.part-<k>-of-<n>.npz``."""
    return os.path.join(os.fspath(workdir), PART_PATTERN.format(k=int(k), n=int(n)))


def pseudo_label_shard(global_desc, xyz, local, mask, gcc_params, gcc_cfg, workdir, *, k: int = 50,
                       alpha_pos: float = 0.95, alpha_neg: float = 0.2, process_index: int | None = None,
                       process_count: int | None = None, mesh: Mesh | None = None, retrieval_chunk: int = 1024,
                       pair_chunk: int = 256, progress: bool = False, score_fn=None) -> str:
    """Pseudo-labels of this process's anchors, written as its part file; returns the path.

    Process ``k`` of ``n`` labels the anchors ``distributed.process_shard(S, k, n)``: it retrieves their K
    candidates among all S clouds, scores those pairs with the GCC on ``mesh`` (use
    ``distributed.local_mesh``: no other host is involved) and saves the rows with
    ``PseudoLabels.save`` to :func:`pseudo_label_part_path`. Process 0 then calls
    :func:`merge_pseudo_label_parts` (after ``distributed.sync``).

    Args:
      global_desc: [S, D] float32, global descriptors of *all* S target clouds (each process
        embeds its shard and gathers them with ``distributed.allgather_rows``; they are small).
      xyz: [S, N, 3] float32 padded clouds (metres), local: [S, N, C] float32 local features,
        mask: [S, N] bool; indexed by cloud id, and only the rows of this process's anchors and
        their candidates are read (so an ``np.memmap`` or any array-like that supports integer
        array indexing works).
      gcc_params, gcc_cfg: the trained GCC.
      workdir: folder of the part files.
      k, alpha_pos, alpha_neg, retrieval_chunk, pair_chunk, progress, score_fn: as
        ``generate_pseudo_labels``.
      process_index, process_count: default ``jax.process_index()`` / ``jax.process_count()``;
        given explicitly to simulate several processes in one.
      mesh: devices that score this process's pairs (None: the default device).
    """
    pi = jax.process_index() if process_index is None else int(process_index)
    pc = jax.process_count() if process_count is None else int(process_count)
    if not 0 <= pi < pc:
        raise ValueError(f"pseudo_label_shard: process_index {pi} outside [0, {pc})")
    desc = np.asarray(global_desc, np.float32)
    s = desc.shape[0]
    if xyz.shape[0] != s or local.shape[0] != s or mask.shape[0] != s:
        raise ValueError(f"pseudo_label_shard: global_desc has {s} clouds but xyz/local/mask have "
                         f"{xyz.shape[0]}/{local.shape[0]}/{mask.shape[0]} (all must be indexed by cloud id)")
    rows = distributed.process_shard(s, pi, pc)
    # Retrieval against every cloud is O(S^2 D) and cheap next to GCC scoring; each process keeps
    # its own rows, which are bit-identical to the rows of a single-process run.
    idx, _ = retrieve_topk(desc, k=k, chunk=retrieval_chunk, exclude_self=True, mesh=mesh)
    idx = idx[rows].astype(np.int64)
    # Only the clouds this process's pairs touch are gathered, in a compact id space.
    needed = np.unique(np.concatenate([rows, idx.reshape(-1)]))
    pos = np.searchsorted(needed, np.arange(s))  # valid where needed holds the id
    beta = score_candidates(gcc_params, gcc_cfg, np.asarray(xyz[needed]), np.asarray(local[needed]),
                            np.asarray(mask[needed]), pos[idx], chunk=pair_chunk, progress=progress,
                            score_fn=score_fn, mesh=mesh, anchors=pos[rows])
    labels = label_pairs(idx, beta, alpha_pos, alpha_neg, ids=np.arange(s, dtype=np.int64))
    labels = dataclasses.replace(labels, anchors=rows.astype(np.int64))
    path = pseudo_label_part_path(workdir, pi, pc)
    labels.save(path)
    return path


def merge_pseudo_label_parts(workdir, n: int, out: str | None = None, *, remove_parts: bool = False):
    """Merges the ``n`` part files of :func:`pseudo_label_shard` into ``pseudo_labels.npz``.

    Called on process 0 once every part exists. Rows are put in anchor order; the parts must
    cover the anchors 0..S-1 exactly once and share their thresholds, else ValueError naming the
    offending file. Returns the merged ``PseudoLabels`` (also written to ``out``, default
    ``<workdir>/pseudo_labels.npz``, atomically).
    """
    parts = []
    for k in range(int(n)):
        path = pseudo_label_part_path(workdir, k, n)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"merge_pseudo_label_parts: part {k} of {n} missing: {path}")
        parts.append((path, PseudoLabels.load(path)))
    first_path, first = parts[0]
    for path, p in parts[1:]:
        if (p.alpha_pos, p.alpha_neg) != (first.alpha_pos, first.alpha_neg):
            raise ValueError(f"merge_pseudo_label_parts: {path} has thresholds ({p.alpha_pos}, {p.alpha_neg}), "
                             f"{first_path} has ({first.alpha_pos}, {first.alpha_neg})")
        if p.candidates.shape[1:] != first.candidates.shape[1:]:
            raise ValueError(f"merge_pseudo_label_parts: {path} has K={p.candidates.shape[1:]}, "
                             f"{first_path} has K={first.candidates.shape[1:]}")
    cat = {f: np.concatenate([getattr(p, f) for _, p in parts])
           for f in ("anchors", "candidates", "betas", "positive", "negative", "excluded")}
    order = np.argsort(cat["anchors"], kind="stable")
    cat = {f: v[order] for f, v in cat.items()}
    if not np.array_equal(cat["anchors"], np.arange(cat["anchors"].size)):
        raise ValueError(f"merge_pseudo_label_parts: the {n} parts in {workdir} do not cover anchors "
                         f"0..{cat['anchors'].size - 1} exactly once (duplicated or missing rows)")
    merged = PseudoLabels(**cat, alpha_pos=first.alpha_pos, alpha_neg=first.alpha_neg)
    merged.save(out or os.path.join(os.fspath(workdir), "pseudo_labels.npz"))
    if remove_parts:
        for path, _ in parts:
            os.unlink(path)
    return merged
