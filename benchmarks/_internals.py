"""The library internals the benchmarks measure: the only module of benchmarks/ that touches a
private name of geoadapt_jax.

Each name says which public name should replace it once the library has one (a module of test
oracles and references, and the GCC's internals as the benchmarks time them). Nothing here
changes what the library computes: the reference routes give the same numbers by another
composition, and the settings switched here are the ones the library reads when a call is traced.
"""

from __future__ import annotations

import contextlib


# ------------------------------------------------------------------------------ GCC
# Public now, in geoadapt_jax.testing (the GCC's kernels and references under documented names);
# kept here under the names the benchmarks use.
def score_pairs_reference(*args, **kwargs):
    """The plain chunked vmap of the one-pair GCC functions (`gcc.score_pairs` before its fast path)."""
    from geoadapt_jax import testing

    return testing.score_pairs_reference(*args, **kwargs)


def match_rhs(feat_a):
    """[N, C] -> [N, C+1], the right-hand side of the matching product."""
    from geoadapt_jax import testing

    return testing.match_rhs(feat_a)


def match_lhs(feat_b, mask_b):
    """[N, C], [N] -> [N, C+1], the left-hand side of the matching product (masked rows pushed away)."""
    from geoadapt_jax import testing

    return testing.match_lhs(feat_b, mask_b)


def first_argmin_rows(scores, axis=0):
    """First-index argmin of the matching product along ``axis`` (the tournament)."""
    from geoadapt_jax import testing

    return testing.first_argmin_rows(scores, axis)


def pair_lengths(xyz_t):
    """[3, N] -> [N, N] pairwise distances, as the consistency matrix builds them."""
    from geoadapt_jax import testing

    return testing.pairwise_lengths(xyz_t)


def chunked(fn, args, step):
    """``fn`` over leading-axis chunks of ``step`` rows of ``args``, concatenated (the matching's loop)."""
    from geoadapt_jax import testing

    return testing.chunked(fn, args, step)


def match_bytes() -> int:
    """Bytes of the matching product per step."""
    from geoadapt_jax import testing

    return testing.kernel_sizes()[1]


def argmin_block() -> int:
    """Rows per block of the blocked first-index argmin."""
    from geoadapt_jax import testing

    return testing.kernel_sizes()[0]


def set_matching(argmin_block: int, match_bytes: int) -> tuple[int, int]:
    """Sets the matching's argmin block and step size for the rest of the process (read when a
    call is traced); returns the previous pair."""
    from geoadapt_jax.gcc import batched

    return batched.set_kernel_sizes(argmin_block=int(argmin_block), match_bytes=int(match_bytes))


def matching(argmin_block: int, match_bytes: int):
    """Context with the matching's argmin block and step size set (read when a call is traced);
    ``(1, 4 << 20)`` is the route before the blocked argmin (a tournament over all rows in 4 MiB
    steps)."""
    from geoadapt_jax import testing

    return testing.kernel_settings(argmin_block=int(argmin_block), match_bytes=int(match_bytes))


def use_context_median(median_fn) -> None:
    """Replaces the anchor context's masked median (`gcc.classifier.masked_median`) for the rest
    of the process, e.g. by the full sort it was before."""
    from geoadapt_jax.gcc import classifier

    classifier.masked_median = median_fn


def safe_norm(x):
    """The power iteration's norm."""
    from geoadapt_jax import testing

    return testing.safe_norm(x)


def power_eps() -> float:
    """The power iteration's normalisation epsilon."""
    from geoadapt_jax import testing

    return testing.POWER_EPS


# ------------------------------------------------------------------------------ ops
def use_reference_neighbour_ops() -> None:
    """Swaps the fast kNN and FPS kernels for their first implementations, model-wide, for the rest
    of the process (`neighbors._knn` <- `_knn_reference_jit`, `sampling._fps` <- `_fps_reference`).
    Public replacement: a testing.reference_neighbour_ops() context manager."""
    from geoadapt_jax.ops import neighbors, sampling

    neighbors._knn = neighbors._knn_reference_jit
    sampling._fps = sampling._fps_reference


def voxel_downsample(xyz, mask, voxel_size, reduce="segment"):
    """`ops.voxel_downsample` without its checks, with the choice of in-jit reduction ("segment":
    the library's; "scan": the segmented scan it measured against) (`voxel._voxel_downsample`).
    Public replacement: testing.voxel_downsample(..., reduce=)."""
    from geoadapt_jax.ops import voxel

    return voxel._voxel_downsample(xyz, mask, voxel_size, reduce=reduce)


# ------------------------------------------------------------------------------ loop-closure index
def verify_reference(*args, **kwargs):
    """The index's verification before the GCC fast path: the direct vmap of the one-pair functions."""
    from geoadapt_jax import testing

    return testing.verify_candidates_reference(*args, **kwargs)


def index_append(idx, *arrays):
    """Stores already-encoded rows in a LoopClosureIndex (`LoopClosureIndex._append`).
    Public replacement: LoopClosureIndex.add_encoded (or a testing helper)."""
    return idx._append(*arrays)


def index_retrieve(idx, desc, timestamp, k):
    """The index's brute-force L2 top-k of a descriptor (`LoopClosureIndex._retrieve`).
    Public replacement: LoopClosureIndex.retrieve."""
    return idx._retrieve(desc, timestamp, k)


def index_store_encoded(idx, enc, timestamp):
    """Stores one encoded scan with its odometry step (`LoopClosureIndex._store_encoded`).
    Public replacement: LoopClosureIndex.add_encoded."""
    return idx._store_encoded(enc, timestamp)


def index_drop_last(idx) -> None:
    """Forgets the last stored row again (`LoopClosureIndex._store.size -= 1`).
    Public replacement: a testing helper (the index has no public removal)."""
    idx._store.size -= 1
