"""Many pairs at once: chunked, shardable GCC scoring and SGV scores.

`score_pairs` vmaps the one-pair functions of `classifier.py` over chunks of pairs and runs the
chunks one after another with `lax.map`, so at most one chunk's [chunk, N, N] working set is
alive at a time. Pairs are laid out as [chunk, n_chunks] before the loop, so when the pair axis
is sharded over devices (in blocks, `jax.jit` with `NamedSharding`) every device keeps scoring
its own pairs: there is no gather and no host callback anywhere.

`score_pairs` takes a fast route on the dense path (`block_size=None`): the same numbers as the
one-pair functions (within float32 rounding), computed in the orders XLA on CPU runs fastest:
  * with `selection="first"` and one-directional matching, which rows of a are kept depends only
    on the masks, so only those `num_corr` rows are matched (not all Na);
  * the row selection is a cumulative count plus a scatter, not a stable argsort;
  * matching is one product per pair with |b|^2 folded in, laid out b-major, and its
    first-index argmin a pairwise tournament over whole rows (`_first_argmin_rows`);
  * M is built without its mask/diagonal selects (its diagonal is exactly 1 already) and the
    masks act on the power-iteration vector instead, (M o m m^T) v = m o (M (m o v));
  * the descending sort of the (non-negative) profile sorts its int32 bit patterns, which order
    like the floats and sort ~5x faster than floats on XLA CPU;
  * chunks default to about 1 MiB of consistency matrices, so the ten matrix-vector products
    of a chunk read M from cache instead of from memory.
`_score_pairs_reference` keeps the direct composition of the one-pair functions; tests check
the two against each other and the benchmark uses it as its baseline.

`score_candidate_sets` / `candidate_set_profiles` take pairs as anchors and their candidates
and, on the same route, do each anchor's share once (`_anchor_profiles`): its kept rows,
features and pairwise lengths, and one matching product for several candidates at a time.
`_candidate_set_outputs` returns everything those routes compute (scores, profiles, the
unsorted eigenvector and the kept rows) for the public `gcc.verify` / `gcc.verify_batch`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from geoadapt_jax.gcc import classifier, core
from geoadapt_jax.gcc.classifier import GCCConfig


def pair_bytes(n_a, n_b, config: GCCConfig) -> int:
    """Rough float32 working set of one pair inside `score_pairs` (bytes)."""
    k = config.num_corr
    if config.block_size is not None and config.block_size < k:
        rows = config.block_size
        return 4 * (3 * rows * max(n_b, k) + 16 * (n_a + n_b + k))
    # feature distances [Na, Nb] (+ its transposed argmin input when mutual), M and the two
    # length matrices XLA may keep while building it.
    return 4 * ((2 if config.mutual else 1) * n_a * n_b + 3 * k * k + 16 * (n_a + n_b + k))


# Consistency-matrix bytes per chunk on the fast path: a chunk's M is read num_iters times, so
# it should stay in the per-core L2 cache (2 MiB on the machines this was tuned on).
_CACHE_BYTES = 1 << 20


def _budget_chunk_size(num_pairs, n_a, n_b, config: GCCConfig) -> int:
    """Pairs per chunk from config.chunk_size or `memory_budget_mb` alone (the reference path)."""
    if config.chunk_size is not None:
        return max(1, min(int(config.chunk_size), int(num_pairs)))
    budget = int(config.memory_budget_mb) * (1 << 20)
    return max(1, min(int(num_pairs), budget // max(pair_bytes(n_a, n_b, config), 1)))


def auto_chunk_size(num_pairs, n_a, n_b, config: GCCConfig) -> int:
    """Pairs per chunk of `score_pairs`: config.chunk_size, else as many as fit both
    `memory_budget_mb` and (dense path) about 1 MiB of consistency matrices (>= 1)."""
    c = _budget_chunk_size(num_pairs, n_a, n_b, config)
    if config.chunk_size is None and not _blockwise(config):
        c = max(1, min(c, _CACHE_BYTES // (4 * config.num_corr * config.num_corr)))
    return c


def _blockwise(config: GCCConfig) -> bool:
    return config.block_size is not None and config.block_size < config.num_corr


def chunked_vmap(fn, args, chunk_size):
    """`jax.vmap(fn)(*args)` computed `chunk_size` pairs at a time (leading axis P of args).

    The last chunk is padded with copies of zeros whose results are dropped; `fn` must therefore
    be safe on all-zero inputs (a fully masked pair is). Outputs keep the leading axis P.
    """
    return _chunked(jax.vmap(fn), args, chunk_size)


def _chunked_vmap_reference(fn, args, chunk_size):
    """The former `chunked_vmap`: chunks moved to the front by a transpose, then `lax.map`."""
    p = jax.tree_util.tree_leaves(args)[0].shape[0]
    c = max(1, min(int(chunk_size), p))
    vfn = jax.vmap(fn)
    if c >= p:
        return vfn(*args)
    n_chunks = -(-p // c)
    pad = n_chunks * c - p

    def to_chunks(x):
        x = jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))
        return jnp.swapaxes(x.reshape((c, n_chunks) + x.shape[1:]), 0, 1)

    def from_chunks(y):
        y = jnp.swapaxes(y, 0, 1)
        return y.reshape((n_chunks * c,) + y.shape[2:])[:p]

    out = lax.map(lambda xs: vfn(*xs), jax.tree_util.tree_map(to_chunks, args))
    return jax.tree_util.tree_map(from_chunks, out)


def _chunked(batched_fn, args, chunk_size):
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
def _sort_desc_nonneg(e):
    """Descending sort of a non-negative float32 vector [N] (as `-jnp.sort(-e)`).

    Non-negative IEEE floats order like their int32 bit patterns, and XLA on CPU sorts int32
    several times faster than float32 (no NaN-aware comparator). The derivative permutes the
    tangent like the stable float sort does (ties keep their index order).
    """
    bits = lax.bitcast_convert_type(e, jnp.int32)
    return lax.bitcast_convert_type(-jnp.sort(-bits), e.dtype)


@_sort_desc_nonneg.defjvp
def _sort_desc_nonneg_jvp(primals, tangents):
    (e,), (de,) = primals, tangents
    bits = lax.bitcast_convert_type(e, jnp.int32)
    ids = lax.iota(jnp.int32, e.shape[0])
    _, perm = lax.sort((-bits, ids), num_keys=1, is_stable=True)
    return e[perm], de[perm]


def _first_rows(valid, num_corr):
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


def _first_argmin_rows(s, axis=0):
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


# Rows of the product per block in `_first_argmin_blocked`: the first log2(block) rounds of the
# reduction carry no index (measured best at 4 for N = 256 and 1024, see the benchmarks).
_ARGMIN_BLOCK = 4


def _first_argmin_blocked(s, axis=0, block=None):
    """First-index argmin along `axis` of s (as `jnp.argmin(s, axis)`) -> int32, that axis dropped.

    The same answer as `_first_argmin_rows`, with less index work: the rows are cut into blocks
    of `block` consecutive rows, a plain min gives each block's minimum (no index, so XLA on
    CPU vectorises it over the trailing axes), the tournament finds the first block holding
    the overall minimum, and only that block's `block` values are gathered back and searched
    for their first minimum. The first block whose minimum equals the overall minimum holds the
    first index of it, so ties go to the lowest index exactly as in a plain argmin.
    """
    block = _ARGMIN_BLOCK if block is None else int(block)
    axis = axis % s.ndim
    m = s.shape[axis]
    if block <= 1 or m <= block:
        return _first_argmin_rows(s, axis)
    nblk = -(-m // block)
    if nblk * block != m:  # pad with rows that lose every comparison they tie
        shape = list(s.shape)
        shape[axis] = nblk * block - m
        s = jnp.concatenate([s, jnp.full(shape, jnp.finfo(s.dtype).max, s.dtype)], axis=axis)
    sb = s.reshape(s.shape[:axis] + (nblk, block) + s.shape[axis + 1:])
    first = _first_argmin_rows(jnp.min(sb, axis=axis + 1), axis)  # [..., trailing] block ids
    vals = jnp.take_along_axis(sb, jnp.expand_dims(first, (axis, axis + 1)), axis=axis)
    within = _first_argmin_rows(jnp.squeeze(vals, axis), axis)
    return first * block + within


def _match_lhs(fb, mb):
    """b's side of the matching product: [..., M, C] features, [..., M] mask -> [..., M, C+1].

    Rows carry -2 b (exact: a power of two) and |b|^2, masked rows 0 and half finfo.max, so
    that a row times (a, 1) is `core.match_features`' key |b|^2 - 2 a.b.
    """
    fb = jnp.where(mb[..., None], fb, 0.0)
    key_b = jnp.where(mb, jnp.sum(fb * fb, axis=-1), 0.5 * jnp.finfo(fb.dtype).max)
    return jnp.concatenate([-2.0 * fb, key_b[..., None]], axis=-1)


def _match_rhs(fa_rows):
    """a's side of the matching product: [R, C] -> [R, C+1] (a, 1)."""
    return jnp.concatenate([fa_rows, jnp.ones_like(fa_rows[:, :1])], axis=1)


def _nearest_in_b(fa_rows, fb, mb):
    """Feature nearest neighbour in b of each row of fa_rows -> [R] int32 (first among ties).

    fa_rows: [R, C] float32; fb: [M, C] float32; mb: [M] bool. Same key as
    `core.match_features`, computed as one [M, C+1] x [C+1, R] product (`_match_lhs`); it comes
    out b-major, so the argmin runs over whole rows.
    """
    return _first_argmin_blocked(_match_lhs(fb, mb) @ _match_rhs(fa_rows).T)


def _fast_pair_profile(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig, with_score: bool = False,
                       with_inliers: bool = False, with_profile: bool = True):
    """`classifier.pair_profile` on the dense path, rearranged for speed (module docstring).

    Arguments and results as `classifier.pair_profile` (mask_a / mask_b are [Na] / [Nb] bool);
    with_score=True also returns the SGV score v^T M v / N_valid (`pair_profile_and_score`);
    with_inliers=True then appends the unsorted eigenvector [K] (0 in empty slots) and the
    kept rows of a and b ([K] int32 each, 0 in empty slots); with_profile as `_profile_from_rows`.
    """
    k = config.num_corr
    ma = jnp.asarray(mask_a, bool)
    mb = jnp.asarray(mask_b, bool)
    if config.mutual or config.selection != "first":
        # The kept rows depend on the matches themselves: match every row (reference functions).
        idx, valid, d2 = core.match_features(feat_a, feat_b, ma, mb, mutual=config.mutual)
        rows_a, rows_b, corr_mask = core.select_correspondences(idx, valid, k, dist2=d2, method=config.selection)
    else:
        # One-directional "first": valid = mask_a & (b has a point), known before matching.
        rows_a, corr_mask = _first_rows(ma & jnp.any(mb), k)
        fa = jnp.where(ma[:, None], feat_a, 0.0)[rows_a]
        rows_b = jnp.where(corr_mask, _nearest_in_b(fa, feat_b, mb), 0)
    # [3, K] coordinate rows of the kept correspondences (padded points zeroed before gathering).
    ca = jnp.where(ma[:, None], xyz_a, 0.0).T[:, rows_a]
    cb = jnp.where(mb[:, None], xyz_b, 0.0).T[:, rows_b]
    out = _profile_from_rows(_lengths(ca), cb, corr_mask, config, with_score, with_inliers, with_profile)
    if with_inliers:
        return (*out, rows_a, rows_b)
    return out


def _lengths(c):
    """Pairwise lengths of the columns of c [3, K] -> [K, K] (sqrt(|x_i - x_j|^2 + eps))."""
    sq = 0.0
    for i in range(3):
        d = c[i][:, None] - c[i][None, :]
        sq = sq + d * d
    return jnp.sqrt(sq + core._SQRT_EPS)


def _profile_from_rows(len_a, cb, corr_mask, config: GCCConfig, with_score: bool, with_inliers: bool = False,
                       with_profile: bool = True):
    """Profile (and SGV score) from a's pairwise lengths [K, K] and b's kept coordinates [3, K].

    Returns (profile [K], corr_mask [K]), then the score () with with_score, then the unsorted
    eigenvector [K] with with_inliers. with_profile=False leaves the profile's scaling and sort
    out (the first result is then the unsorted eigenvector: for callers that read only scores).
    """
    diff = len_a - _lengths(cb)
    # No diagonal select: d_ii = sqrt(eps) on both sides, so m_ii = 1 exactly. No mask select:
    # the masks are applied to v below. m is exactly symmetric, so v @ m = m @ v.
    m = jnp.maximum(0.0, 1.0 - diff * diff * (1.0 / (config.d_thr * config.d_thr)))
    fm = corr_mask.astype(m.dtype)

    def normalise(w):
        return w / (core._safe_norm(w) + core._POWER_EPS)

    # m @ v as a [K, K] x [K, 1] matrix product: under vmap XLA on CPU runs that batched product
    # ~1.5-2x faster than the matrix-vector (or vector-matrix) form, and unlike a major-axis
    # multiply-reduce it has no slow corner at one pair per chunk.
    e = lax.fori_loop(0, int(config.num_iters), lambda _, v: normalise((m @ v[:, None])[:, 0] * fm), fm)
    if int(config.num_iters) == 0:
        e = normalise(e)
    raw = e
    if with_score:
        score = jnp.dot(e, (m @ e[:, None])[:, 0] * fm) / jnp.maximum(jnp.sum(fm), 1.0)
    if with_profile and config.scale:
        top = jnp.max(e)
        e = e / jnp.where(top > 0, top, 1.0)
        e = jnp.where(corr_mask, jnp.maximum(e, core.PROFILE_FLOOR), 0.0)
    if with_profile and config.sort:
        e = _sort_desc_nonneg(e)
    out = (e, corr_mask)
    if with_score:
        out = out + (score,)
    if with_inliers:
        out = out + (raw,)
    return out


def _shares_anchor_rows(config: GCCConfig) -> bool:
    """True when a pair's kept rows of a depend only on a (dense path, one-directional "first")."""
    return config.block_size is None and not config.mutual and config.selection == "first"


# Bytes of one matching product [candidates, Nb, K] in `_anchor_profiles` (per loop step): larger
# products leave the per-core L2 cache (2 MiB here) before the argmin reads them back. 1 MiB
# (with `_first_argmin_blocked`) measured 1.3-1.4x faster per call than 4 MiB at N = 256 and at
# 1024 points per cloud; 256 KiB and 1.5 MiB within the noise of 1 MiB.
_MATCH_BYTES = 1 << 20


def _anchor_profiles(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig, with_score: bool,
                     with_inliers: bool = False, with_profile: bool = True):
    """Profiles of one anchor against K candidates, sharing the anchor's work -> per-pair results.

    Args:
      xyz_a, feat_a, mask_a: the anchor, [Na, 3], [Na, C], [Na] bool.
      xyz_b, feat_b, mask_b: its candidates, [K, Nb, 3], [K, Nb, C], [K, Nb] bool.
      with_score, with_inliers, with_profile: as `_profile_from_rows` / `_fast_pair_profile`.
    Returns what `_fast_pair_profile` returns for each (anchor, candidate), stacked on a leading
    K axis (with with_inliers, the rows of a as [K, num_corr] too). Valid only when
    `_shares_anchor_rows(config)`: then the kept rows of the anchor are the same for every
    candidate (a candidate with no valid point keeps none), so the anchor's rows, features and
    pairwise lengths are computed once, and its features meet all the candidates' in one
    [K Nb, C+1] x [C+1, num_corr] product per loop step instead of K small ones.
    """
    k = config.num_corr
    ma = jnp.asarray(mask_a, bool)
    mb = jnp.asarray(mask_b, bool)
    kk, nb = mb.shape
    rows_a, kept = _first_rows(ma, k)
    corr = kept[None, :] & jnp.any(mb, axis=1)[:, None]  # [K, num_corr]
    rhs = _match_rhs(jnp.where(ma[:, None], feat_a, 0.0)[rows_a])  # [num_corr, C+1]
    len_a = _lengths(jnp.where(ma[:, None], xyz_a, 0.0).T[:, rows_a])

    def match(fb, mbc):  # [c, Nb, C], [c, Nb] -> [c, num_corr]; as `_nearest_in_b` per candidate
        lhs = _match_lhs(fb, mbc)
        c = lhs.shape[0]
        prod = (lhs.reshape(c * nb, -1) @ rhs.T).reshape(c, nb, k)
        return _first_argmin_blocked(prod, axis=1)

    per_cand = 4 * nb * k
    rows_b = _chunked(match, (feat_b, mb), max(1, _MATCH_BYTES // per_cand))
    rows_b = jnp.where(corr, rows_b, 0)

    def one(xb, mbi, rb, cm):
        cb = jnp.where(mbi[:, None], xb, 0.0).T[:, rb]
        return _profile_from_rows(len_a, cb, cm, config, with_score, with_inliers, with_profile)

    out = chunked_vmap(one, (xyz_b, mb, rows_b, corr), auto_chunk_size(kk, k, nb, config))
    if with_inliers:
        return (*out, jnp.where(corr, rows_a[None, :], 0), rows_b)
    return out


def _check_batch(name, batch):
    for k in ("xyz", "feat", "mask"):
        if k not in batch:
            raise ValueError(f"score_pairs: {name} lacks key {k!r}; expected xyz [P,N,3], feat [P,N,C], mask [P,N]")
    p, n = batch["mask"].shape
    if batch["xyz"].shape != (p, n, 3) or batch["feat"].shape[:2] != (p, n):
        raise ValueError(
            f"score_pairs: {name} shapes disagree: xyz {batch['xyz'].shape}, feat "
            f"{batch['feat'].shape}, mask {batch['mask'].shape} (expected [P,N,3], [P,N,C], [P,N])"
        )
    return p, n


def _profiles(batch_a, batch_b, config: GCCConfig, fast: bool, with_score: bool = False):
    pa, na = _check_batch("batch_a", batch_a)
    pb, nb = _check_batch("batch_b", batch_b)
    if pa != pb:
        raise ValueError(f"score_pairs: batch_a has {pa} pairs, batch_b {pb}")
    args = (batch_a["xyz"], batch_a["feat"], batch_a["mask"], batch_b["xyz"], batch_b["feat"], batch_b["mask"])
    ref = classifier.pair_profile_and_score if with_score else classifier.pair_profile
    if not fast:
        def one(xa, fa, ma, xb, fb, mb):
            return ref(xa, fa, ma, xb, fb, mb, config)

        return _chunked_vmap_reference(one, args, _budget_chunk_size(pa, na, nb, config))
    if config.block_size is None:
        pair_fn = functools.partial(_fast_pair_profile, with_score=with_score)
    else:
        pair_fn = ref
    return chunked_vmap(lambda xa, fa, ma, xb, fb, mb: pair_fn(xa, fa, ma, xb, fb, mb, config), args,
                        auto_chunk_size(pa, na, nb, config))


def pair_profiles(batch_a, batch_b, config: GCCConfig):
    """Inlier profiles of P pairs -> ([P, num_corr] float32, [P, num_corr] bool), chunked.

    Args:
      batch_a, batch_b: {"xyz": [P, N, 3] float32 metres, "feat": [P, N, C] float32,
        "mask": [P, N] bool}; pair p is (batch_a[p], batch_b[p]). Na and Nb may differ.
      config: GCCConfig (static).

    Equal to `classifier.pair_profile` per pair up to float32 rounding (fast path on the dense
    route, see the module docstring).
    """
    return _profiles(batch_a, batch_b, config, fast=True)


def pair_profiles_and_scores(batch_a, batch_b, config: GCCConfig):
    """`pair_profiles` plus each pair's SGV score -> ([P, num_corr], [P, num_corr] bool, [P]).

    The score v^T M v / N_valid uses the same correspondences and eigenvector as the profile
    (one extra matrix-vector product per pair).
    """
    return _profiles(batch_a, batch_b, config, fast=True, with_score=True)


def score_candidate_sets(params, anchors, candidates, config: GCCConfig, valid=None):
    """Pair likelihoods of A anchors against K candidates each -> beta [A, K] float32.

    Args:
      params: GCC parameters (`init_gcc`).
      anchors: {"xyz": [A, N, 3], "feat": [A, N, C], "mask": [A, N]}.
      candidates: {"xyz": [A, K, N', 3], "feat": [A, K, N', C], "mask": [A, K, N']}.
      config: GCCConfig (static). With context="anchor" each pair is scored relative to its
        anchor's other candidates (`classifier.context_features`); with "none" this equals
        `score_pairs` of the A*K pairs.
      valid: [A, K] bool or None; invalid candidates (padding) are left out of the context and
        their betas are meaningless.

    Jit- and vmap-friendly like `score_pairs`; anchors run one after another, each against all
    its candidates (`candidate_set_profiles`).
    """
    for k in ("xyz", "feat", "mask"):
        if k not in anchors or k not in candidates:
            raise ValueError(f"score_candidate_sets: anchors and candidates need key {k!r}")
    a = anchors["mask"].shape[0]
    if candidates["mask"].ndim != 3 or candidates["mask"].shape[0] != a:
        raise ValueError(f"score_candidate_sets: candidates' mask must be [A={a}, K, N], got {candidates['mask'].shape}")
    profiles, scores = _candidate_set_profiles(anchors, candidates, config, config.context == "anchor")
    logits = classifier.candidate_logits(params, profiles, scores, config, valid)
    return jax.nn.sigmoid(logits)


def candidate_set_profiles(anchors, candidates, config: GCCConfig):
    """Inlier profiles and SGV scores of A anchors against K candidates each.

    Args: anchors / candidates / config as `score_candidate_sets`.
    Returns: ([A, K, num_corr] float32 profiles, [A, K] float32 SGV scores); the same numbers as
    `pair_profiles_and_scores` of the A*K (anchor, candidate) pairs, within float32 rounding.

    On the dense path with one-directional "first" selection (the default) each anchor's own
    work (kept rows, features, pairwise lengths) is done once for its K candidates and the
    feature matching of a loop step is one matrix product; otherwise the anchors are repeated.
    Anchors run one after another (each against all its candidates, chunked), so the working
    set is one anchor's, whatever A.
    """
    return _candidate_set_profiles(anchors, candidates, config, True)


def _candidate_set_profiles(anchors, candidates, config: GCCConfig, with_score: bool):
    """`candidate_set_profiles`; with_score=False returns zeros for the scores (not computed)."""
    a = anchors["mask"].shape[0]
    kk = candidates["mask"].shape[1]
    if not _shares_anchor_rows(config):
        rep = {k: jnp.repeat(jnp.asarray(anchors[k]), kk, axis=0) for k in ("xyz", "feat", "mask")}
        flat = {k: jnp.reshape(jnp.asarray(candidates[k]), (a * kk,) + candidates[k].shape[2:])
                for k in ("xyz", "feat", "mask")}
        out = _profiles(rep, flat, config, fast=True, with_score=with_score)
        scores = out[2] if with_score else jnp.zeros(out[0].shape[:1], out[0].dtype)
        return out[0].reshape(a, kk, -1), scores.reshape(a, kk)
    args = tuple(jnp.asarray(d[k]) for d in (anchors, candidates) for k in ("xyz", "feat", "mask"))

    def one_anchor(xa, fa, ma, xb, fb, mb):
        out = _anchor_profiles(xa, fa, ma, xb, fb, mb, config, with_score)
        return out[0], (out[2] if with_score else jnp.zeros(out[0].shape[:1], out[0].dtype))

    return chunked_vmap(one_anchor, args, 1)


def _pair_outputs(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig, with_profile: bool):
    """One pair -> (profile, corr_mask, score, eigenvector, rows_a, rows_b), any route.

    The dense route is `_fast_pair_profile`; the matrix-free one (block_size) the one-pair
    functions of `classifier.py`. with_profile=False: the first result is the raw eigenvector.
    """
    if config.block_size is None:
        return _fast_pair_profile(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config, with_score=True,
                                  with_inliers=True, with_profile=with_profile)
    e, corr_mask, score, rows_a, rows_b = classifier._pair_eigenvector(
        xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config)
    prof = core.inlier_profile(e, corr_mask, sort=config.sort, scale=config.scale) if with_profile else e
    return prof, corr_mask, score, e, rows_a, rows_b


def _candidate_set_outputs(anchors, candidates, config: GCCConfig, *, with_profile: bool = True):
    """Everything the GCC computes for A anchors against K candidates each, on the fastest route.

    Args:
      anchors: {"xyz": [A, Na, 3] float32 metres, "feat": [A, Na, C] float32, "mask": [A, Na] bool}.
      candidates: {"xyz": [A, K, Nb, 3], "feat": [A, K, Nb, C], "mask": [A, K, Nb]}.
      config: GCCConfig (static).
      with_profile: False leaves the profiles' scaling and sort out ("profiles" is then the raw
        eigenvector), for callers that read only scores and inliers.

    Returns a dict of [A, K, ...] arrays: "profiles" [.., num_corr] float32, "scores" [..]
    float32 (SGV v^T M v / N_valid), "weights" [.., num_corr] float32 (the unsorted leading
    eigenvector, 0 in empty slots), "rows_a" / "rows_b" [.., num_corr] int32 (kept rows of the
    anchor and their matched rows of the candidate, 0 in empty slots) and "corr_mask"
    [.., num_corr] bool. The rows and the eigenvector exist on every route anyway; returning
    them costs only their copy out of the loop.

    The shared-anchor route of `candidate_set_profiles` where it applies (dense, one-directional
    "first"), the pair route otherwise; the same numbers either way within float32 rounding.
    """
    a = anchors["mask"].shape[0]
    kk = candidates["mask"].shape[1]
    keys = ("profiles", "corr_mask", "scores", "weights", "rows_a", "rows_b")
    if not _shares_anchor_rows(config):
        rep = [jnp.repeat(jnp.asarray(anchors[k]), kk, axis=0) for k in ("xyz", "feat", "mask")]
        flat = [jnp.reshape(jnp.asarray(candidates[k]), (a * kk,) + candidates[k].shape[2:])
                for k in ("xyz", "feat", "mask")]

        def one(xa, fa, ma, xb, fb, mb):
            return _pair_outputs(xa, fa, ma, xb, fb, mb, config, with_profile)

        out = chunked_vmap(one, (*rep, *flat), auto_chunk_size(a * kk, rep[2].shape[1], flat[2].shape[1], config))
        return {k: v.reshape((a, kk) + v.shape[1:]) for k, v in zip(keys, out)}
    args = tuple(jnp.asarray(d[k]) for d in (anchors, candidates) for k in ("xyz", "feat", "mask"))

    def one_anchor(xa, fa, ma, xb, fb, mb):
        return _anchor_profiles(xa, fa, ma, xb, fb, mb, config, True, with_inliers=True, with_profile=with_profile)

    return dict(zip(keys, chunked_vmap(one_anchor, args, 1)))


def score_pairs_logits(params, batch_a, batch_b, config: GCCConfig):
    """Logits of `score_pairs` -> [P] float32."""
    classifier._require_no_context(config, "score_pairs")
    profiles, _ = pair_profiles(batch_a, batch_b, config)
    return classifier.gcc_logit(params, profiles, config)


def score_pairs(params, batch_a, batch_b, config: GCCConfig):
    """Pair likelihoods beta of P pairs -> [P] float32 in (0, 1).

    Args:
      params: GCC parameters from `init_gcc`.
      batch_a, batch_b: {"xyz": [P, N, 3] float32 metres, "feat": [P, N, C] float32 local
        features, "mask": [P, N] bool}; pair p = (batch_a[p], batch_b[p]).
      config: GCCConfig (static under jit). `chunk_size` / `memory_budget_mb` bound how many
        pairs are in flight; `block_size` switches to the matrix-free path for very large N.

    Works under jit (shapes static), vmap and grad, and with the pair axis sharded over devices.
    """
    return jax.nn.sigmoid(score_pairs_logits(params, batch_a, batch_b, config))


def _score_pairs_reference(params, batch_a, batch_b, config: GCCConfig):
    """`score_pairs` as the plain chunked vmap of `classifier.pair_profile` (tests, benchmark)."""
    profiles, _ = _profiles(batch_a, batch_b, config, fast=False)
    return jax.nn.sigmoid(classifier.gcc_logit(params, profiles, config))


def sgv_scores(xyz_a, xyz_b, mask=None, d_thr=0.4, num_iters=5, *, chunk_size=None, block_size=None):
    """Batched `core.sgv_score` over P correspondence sets -> [P] float32.

    Args:
      xyz_a, xyz_b: [P, N, 3] float32, metres; row i of pair p = correspondence i.
      mask: [P, N] bool or None.
      d_thr, num_iters: as `core.sgv_score` (static num_iters).
      chunk_size: pairs per chunk (None: as many as fit 256 MiB).
      block_size: rows per block for the matrix-free path (None: dense M).
    """
    xyz_a = jnp.asarray(xyz_a)
    p, n = xyz_a.shape[:2]
    if mask is None:
        mask = jnp.ones((p, n), bool)
    if chunk_size is None:
        chunk_size = max(1, (256 << 20) // (4 * 3 * n * n))

    def one(xa, xb, m):
        return core.sgv_score(xa, xb, m, d_thr, num_iters, block_size=block_size)

    return chunked_vmap(one, (xyz_a, jnp.asarray(xyz_b), jnp.asarray(mask)), chunk_size)
