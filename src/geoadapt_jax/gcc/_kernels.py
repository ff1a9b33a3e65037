"""Fused kernels of the GCC's fast route (private to `geoadapt_jax.gcc`).

The same numbers as the one-pair functions of `core.py` / `classifier.py` (within float32
rounding), computed in the orders XLA on CPU runs fastest:
  * with `selection="first"` and one-directional matching, which rows of a are kept depends only
    on the masks, so only those `num_corr` rows are matched (not all Na);
  * the row selection is a cumulative count plus a scatter, not a stable argsort;
  * matching is one product per pair with |b|^2 folded in, laid out b-major, and its
    first-index argmin a pairwise tournament over whole rows (`first_argmin_rows`);
  * M is built without its mask/diagonal selects (its diagonal is exactly 1 already) and the
    masks act on the power-iteration vector instead, (M o m m^T) v = m o (M (m o v));
  * the descending sort of the (non-negative) profile sorts its int32 bit patterns, which order
    like the floats and sort ~5x faster than floats on XLA CPU.
The eigenvector and the SGV score come from `core.power_iteration` / `core.spectral_score`, as
on every other route. Only `batched.py` and `classifier.py` use this module; the names other
code may need (tests, benchmarks) are re-exported under documented names by
`geoadapt_jax.testing`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from geoadapt_jax.gcc import core

# Rows of the product per block in `first_argmin_blocked`: the first log2(block) rounds of the
# reduction carry no index (measured best at 4 for N = 256 and 1024, see the benchmarks).
ARGMIN_BLOCK = 4
# Bytes of one matching product [candidates, Nb, K] in `batched` (per loop step of the shared-
# anchor route): larger products leave the per-core L2 cache (2 MiB here) before the argmin
# reads them back. 1 MiB (with `first_argmin_blocked`) measured 1.3-1.4x faster per call than
# 4 MiB at N = 256 and at 1024 points per cloud; 256 KiB and 1.5 MiB within the noise of 1 MiB.
MATCH_BYTES = 1 << 20


def set_kernel_sizes(argmin_block=None, match_bytes=None):
    """Set ARGMIN_BLOCK / MATCH_BYTES (None keeps one); returns the previous (argmin_block,
    match_bytes). Read when a call is traced, so set them before the first call of a shape."""
    global ARGMIN_BLOCK, MATCH_BYTES
    old = (ARGMIN_BLOCK, MATCH_BYTES)
    if argmin_block is not None:
        ARGMIN_BLOCK = int(argmin_block)
    if match_bytes is not None:
        MATCH_BYTES = int(match_bytes)
    return old


def kernel_sizes():
    """(ARGMIN_BLOCK, MATCH_BYTES) now in force."""
    return ARGMIN_BLOCK, MATCH_BYTES


def chunked(batched_fn, args, chunk_size):
    """`batched_fn(*args)` (leading axis P) computed `chunk_size` rows at a time in a loop."""
    leaves = jax.tree_util.tree_leaves(args)
    p = leaves[0].shape[0]
    c = max(1, min(int(chunk_size), p))
    if c >= p:
        return batched_fn(*args)
    n_chunks = -(-p // c)
    pad = n_chunks * c - p

    def to_chunks(x):
        if pad:
            x = jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))
        # [c, n_chunks, ...]: pair c_i * n_chunks + k sits at (c_i, k); a block-sharded pair axis
        # stays sharded along c, so each loop step works on every device's own pairs. A free
        # reshape: the loop slices column k out of it (moving the chunk axis to the front
        # instead would transpose every input, which costs as much as the scoring at N=256).
        return x.reshape((c, n_chunks) + x.shape[1:])

    def from_chunks(y):
        y = jnp.swapaxes(y, 0, 1)
        return y.reshape((n_chunks * c,) + y.shape[2:])[:p]

    chunks = jax.tree_util.tree_map(to_chunks, args)

    def step(_, k):
        xs = jax.tree_util.tree_map(lambda x: lax.dynamic_index_in_dim(x, k, axis=1, keepdims=False), chunks)
        return None, batched_fn(*xs)

    _, out = lax.scan(step, None, jnp.arange(n_chunks, dtype=jnp.int32))
    return jax.tree_util.tree_map(from_chunks, out)




@jax.custom_jvp
def sort_desc_nonneg(e):
    """Descending sort of a non-negative float32 vector [N] (as `-jnp.sort(-e)`).

    Non-negative IEEE floats order like their int32 bit patterns, and XLA on CPU sorts int32
    several times faster than float32 (no NaN-aware comparator). The derivative permutes the
    tangent like the stable float sort does (ties keep their index order).
    """
    bits = lax.bitcast_convert_type(e, jnp.int32)
    return lax.bitcast_convert_type(-jnp.sort(-bits), e.dtype)


@sort_desc_nonneg.defjvp
def _sort_desc_nonneg_jvp(primals, tangents):
    (e,), (de,) = primals, tangents
    bits = lax.bitcast_convert_type(e, jnp.int32)
    ids = lax.iota(jnp.int32, e.shape[0])
    _, perm = lax.sort((-bits, ids), num_keys=1, is_stable=True)
    return e[perm], de[perm]


def first_rows(valid, num_corr):
    """Rows of the first `num_corr` True entries of valid [N] bool, in order -> ([K] int32, [K] bool).

    Same result as `core.select_correspondences(..., method="first")`'s rows_a and corr_mask:
    row i goes to slot (number of valid rows before it) when that is < num_corr.
    """
    n = valid.shape[0]
    pos = jnp.cumsum(valid.astype(jnp.int32)) - 1
    pos = jnp.where(valid, pos, num_corr)  # out of range: dropped by the scatter
    rows = jnp.zeros((num_corr,), jnp.int32).at[pos].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    corr_mask = jnp.arange(num_corr, dtype=jnp.int32) < jnp.sum(valid.astype(jnp.int32))
    return jnp.where(corr_mask, rows, 0), corr_mask


def first_argmin_rows(s, axis=0):
    """First-index argmin along `axis` of s (as `jnp.argmin(s, axis)`) -> int32, that axis dropped.

    A pairwise tournament: each round keeps, of rows 2i and 2i+1, the smaller (the even row on a
    tie), so a row always stands for a contiguous block of indices and ties go to the lowest
    index. Every round is an elementwise select over whole rows, which XLA on CPU fuses and
    vectorises along the trailing axes; argmin's variadic reduction, and min-then-min over the
    minor axis, are not (the tournament is ~1.4x faster over the whole fast path at N=256-1024).
    """
    m = s.shape[axis]
    p2 = 1 << max(m - 1, 0).bit_length()
    if p2 != m:  # pad to a power of two with rows that lose every comparison they tie
        shape = list(s.shape)
        shape[axis] = p2 - m
        s = jnp.concatenate([s, jnp.full(shape, jnp.finfo(s.dtype).max, s.dtype)], axis=axis)

    def half(x, start):
        return lax.slice_in_dim(x, start, None, 2, axis)

    idx = None
    while s.shape[axis] > 1:
        a, b = half(s, 0), half(s, 1)
        take_b = b < a
        if idx is None:
            even = 2 * lax.broadcasted_iota(jnp.int32, a.shape, axis)
            idx = jnp.where(take_b, even + 1, even)
        else:
            idx = jnp.where(take_b, half(idx, 1), half(idx, 0))
        s = jnp.where(take_b, b, a)
    if idx is None:
        return jnp.zeros(jnp.squeeze(s, axis).shape, jnp.int32)
    return jnp.squeeze(idx, axis)


def first_argmin_blocked(s, axis=0, block=None):
    """First-index argmin along `axis` of s (as `jnp.argmin(s, axis)`) -> int32, that axis dropped.

    The same answer as `first_argmin_rows`, with less index work: the rows are cut into blocks
    of `block` consecutive rows, a plain min gives each block's minimum (no index, so XLA on
    CPU vectorises it over the trailing axes), the tournament finds the first block holding
    the overall minimum, and only that block's `block` values are gathered back and searched
    for their first minimum. The first block whose minimum equals the overall minimum holds the
    first index of it, so ties go to the lowest index exactly as in a plain argmin.
    """
    block = ARGMIN_BLOCK if block is None else int(block)
    axis = axis % s.ndim
    m = s.shape[axis]
    if block <= 1 or m <= block:
        return first_argmin_rows(s, axis)
    nblk = -(-m // block)
    if nblk * block != m:  # pad with rows that lose every comparison they tie
        shape = list(s.shape)
        shape[axis] = nblk * block - m
        s = jnp.concatenate([s, jnp.full(shape, jnp.finfo(s.dtype).max, s.dtype)], axis=axis)
    sb = s.reshape(s.shape[:axis] + (nblk, block) + s.shape[axis + 1:])
    first = first_argmin_rows(jnp.min(sb, axis=axis + 1), axis)  # [..., trailing] block ids
    vals = jnp.take_along_axis(sb, jnp.expand_dims(first, (axis, axis + 1)), axis=axis)
    within = first_argmin_rows(jnp.squeeze(vals, axis), axis)
    return first * block + within


def match_lhs(fb, mb):
    """b's side of the matching product: [..., M, C] features, [..., M] mask -> [..., M, C+1].

    Rows carry -2 b (exact: a power of two) and |b|^2, masked rows 0 and half finfo.max, so
    that a row times (a, 1) is `core.match_features`' key |b|^2 - 2 a.b.
    """
    fb = jnp.where(mb[..., None], fb, 0.0)
    key_b = jnp.where(mb, jnp.sum(fb * fb, axis=-1), 0.5 * jnp.finfo(fb.dtype).max)
    return jnp.concatenate([-2.0 * fb, key_b[..., None]], axis=-1)


def match_rhs(fa_rows):
    """a's side of the matching product: [R, C] -> [R, C+1] (a, 1)."""
    return jnp.concatenate([fa_rows, jnp.ones_like(fa_rows[:, :1])], axis=1)


def nearest_in_b(fa_rows, fb, mb):
    """Feature nearest neighbour in b of each row of fa_rows -> [R] int32 (first among ties).

    fa_rows: [R, C] float32; fb: [M, C] float32; mb: [M] bool. Same key as
    `core.match_features`, computed as one [M, C+1] x [C+1, R] product (`match_lhs`); it comes
    out b-major, so the argmin runs over whole rows.
    """
    return first_argmin_blocked(match_lhs(fb, mb) @ match_rhs(fa_rows).T)




def lengths(c):
    """Pairwise lengths of the columns of c [3, K] -> [K, K] (sqrt(|x_i - x_j|^2 + eps))."""
    sq = 0.0
    for i in range(3):
        d = c[i][:, None] - c[i][None, :]
        sq = sq + d * d
    return jnp.sqrt(sq + core.SQRT_EPS)




def fast_rows(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config):
    """Kept correspondences of one pair on the fast route -> (rows_a [K], rows_b [K] int32,
    corr_mask [K] bool, ca [3, K], cb [3, K] float32 coordinate rows; 0 in empty slots).

    mask_a / mask_b: [Na] / [Nb] bool. With mutual matching or selection="best" the kept rows
    depend on the matches themselves, so every row is matched with the core functions.
    """
    k = config.num_corr
    ma = jnp.asarray(mask_a, bool)
    mb = jnp.asarray(mask_b, bool)
    if config.mutual or config.selection != "first":
        idx, valid, d2 = core.match_features(feat_a, feat_b, ma, mb, mutual=config.mutual)
        rows_a, rows_b, corr_mask = core.select_correspondences(idx, valid, k, dist2=d2, method=config.selection)
    else:
        # One-directional "first": valid = mask_a & (b has a point), known before matching.
        rows_a, corr_mask = first_rows(ma & jnp.any(mb), k)
        fa = jnp.where(ma[:, None], feat_a, 0.0)[rows_a]
        rows_b = jnp.where(corr_mask, nearest_in_b(fa, feat_b, mb), 0)
    # [3, K] coordinate rows of the kept correspondences (padded points zeroed before gathering).
    ca = jnp.where(ma[:, None], xyz_a, 0.0).T[:, rows_a]
    cb = jnp.where(mb[:, None], xyz_b, 0.0).T[:, rows_b]
    return rows_a, rows_b, corr_mask, ca, cb


def fast_eigenvector(len_a, cb, corr_mask, config):
    """Leading eigenvector and SGV score from a's pairwise lengths [K, K] (`lengths`) and b's
    kept coordinates [3, K] -> (e [K] float32, 0 in empty slots; score () float32)."""
    diff = len_a - lengths(cb)
    # No diagonal select: d_ii = sqrt(eps) on both sides, so m_ii = 1 exactly. No mask select:
    # the masks are applied to v below. m is exactly symmetric, so v @ m = m @ v.
    m = jnp.maximum(0.0, 1.0 - diff * diff * (1.0 / (config.d_thr * config.d_thr)))
    fm = corr_mask.astype(m.dtype)

    # m @ v as a [K, K] x [K, 1] matrix product: under vmap XLA on CPU runs that batched product
    # ~1.5-2x faster than the matrix-vector (or vector-matrix) form, and unlike a major-axis
    # multiply-reduce it has no slow corner at one pair per chunk.
    def matvec(v):
        return (m @ v[:, None])[:, 0] * fm

    e = core.power_iteration(matvec, fm, num_iters=config.num_iters)
    return e, core.spectral_score(e, matvec(e), corr_mask)


def fast_profile(e, corr_mask, config):
    """`core.inlier_profile(e, corr_mask, sort=config.sort, scale=config.scale)` with the
    bit-pattern sort (`sort_desc_nonneg`) -> [K] float32."""
    if config.scale:
        top = jnp.max(e)
        e = e / jnp.where(top > 0, top, 1.0)
        e = jnp.where(corr_mask, jnp.maximum(e, core.PROFILE_FLOOR), 0.0)
    if config.sort:
        e = sort_desc_nonneg(e)
    return e
