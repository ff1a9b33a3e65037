"""Geometric-consistency numerics for one pair of clouds: matching, M, eigenvector, profile.

Everything here is a pure function of one pair (vmap it for many) that works under `jit`,
`vmap` and `grad`. Shapes are fixed: correspondences come as `[N]` slots plus a boolean mask,
and masked slots never influence any output (their values may be anything, even inf/NaN).

The pipeline (paper, section "Geometric Consistency Classifier"):
  local features --match_features--> idx --select_correspondences--> (rows_a, rows_b, mask)
  --consistency_matrix--> M --leading_eigenvector--> e --inlier_profile--> e_hat
The classifier on top of `e_hat` lives in `classifier.py`; many-pair scoring in `batched.py`.

For large N, `consistency_matvec` computes `M @ v` from row blocks of M that are recomputed on
the fly, so a single `[N, N]` matrix never exists; `leading_eigenvector_blockwise` and the
blockwise branch of `match_features` build on it.

This module does no I/O and no host work; it must stay free of host callbacks so that callers
can shard it over devices.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

# Added under the square root of squared lengths: sqrt(s + SQRT_EPS) has a finite gradient at
# s = 0 (coincident points, the diagonal) and shifts a length by at most 1e-6 m.
SQRT_EPS = 1e-12
# Power-iteration denominator, as in spectral matching / SGV: v <- Mv / (||Mv|| + 1e-6).
POWER_EPS = 1e-6
# Smallest value of a valid slot in a scaled profile; keeps valid slots inside (0, 1].
PROFILE_FLOOR = 1e-6


def _as_mask(mask, n):
    if mask is None:
        return jnp.ones((n,), dtype=bool)
    return jnp.asarray(mask).astype(bool)


def safe_norm(x, axis=-1):
    """L2 norm with a zero (not NaN) gradient at x = 0."""
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _check_pair_shapes(xyz_a, xyz_b):
    if xyz_a.ndim != 2 or xyz_a.shape[-1] != 3 or xyz_a.shape != xyz_b.shape:
        raise ValueError(
            "consistency_matrix: expected xyz_a and xyz_b of the same shape [N, 3] "
            f"(row i of both = correspondence i), got {xyz_a.shape} and {xyz_b.shape}"
        )


def _pairwise_lengths(x, y):
    """Euclidean lengths between the rows of x [R, 3] and y [N, 3] -> [R, N].

    Written per coordinate on [3, R] / [3, N] views, not as a [R, N, 3] broadcast (XLA on CPU
    reduces a minor axis of size 3 badly: ~25x slower) nor via the Gram identity (loses ~1e-2 m
    for nearby points at 80 m range in float32).
    """
    xt, yt = x.T, y.T
    s = 0.0
    for c in range(3):
        d = xt[c][:, None] - yt[c][None, :]
        s = s + d * d
    return jnp.sqrt(s + SQRT_EPS)


def _consistency_rows(xa_rows, xb_rows, xyz_a, xyz_b, row_ids, d_thr):
    """Rows `row_ids` of the (unmasked) consistency matrix -> [R, N]."""
    da = _pairwise_lengths(xa_rows, xyz_a)
    db = _pairwise_lengths(xb_rows, xyz_b)
    diff = da - db
    m = jnp.maximum(0.0, 1.0 - diff * diff * (1.0 / (d_thr * d_thr)))
    n = xyz_a.shape[0]
    diag = row_ids[:, None] == jnp.arange(n)[None, :]
    return jnp.where(diag, 1.0, m)


def consistency_matrix(xyz_a, xyz_b, d_thr, mask=None):
    """Pairwise length-consistency matrix of N correspondences.

    Args:
      xyz_a: [N, 3] float32, metres; row i = point of cloud a in correspondence i.
      xyz_b: [N, 3] float32, metres; row i = its matched point in cloud b.
      d_thr: scalar (python float or traced), metres; length difference at which m_ij reaches 0.
      mask: [N] bool or None; True = real correspondence. Masked rows/columns come out 0.

    Returns:
      m: [N, N] float32, m_ij = max(0, 1 - d_ij^2 / d_thr^2) with
        d_ij = | ||x_a^i - x_a^j|| - ||x_b^i - x_b^j|| |, m_ii = 1 (valid i), symmetric.
    """
    xyz_a = jnp.asarray(xyz_a)
    xyz_b = jnp.asarray(xyz_b)
    _check_pair_shapes(xyz_a, xyz_b)
    n = xyz_a.shape[0]
    mask = _as_mask(mask, n)
    # Zero the padded rows first so that inf/NaN there cannot leak into values or gradients.
    xyz_a = jnp.where(mask[:, None], xyz_a, 0.0)
    xyz_b = jnp.where(mask[:, None], xyz_b, 0.0)
    ids = jnp.arange(n)
    m = _consistency_rows(xyz_a, xyz_b, xyz_a, xyz_b, ids, d_thr)
    return jnp.where(mask[:, None] & mask[None, :], m, 0.0)


def _block_layout(n, block_size):
    nb = -(-n // block_size)
    return nb, nb * block_size - n


def consistency_matvec(xyz_a, xyz_b, v, d_thr, mask=None, *, block_size=512):
    """`consistency_matrix(xyz_a, xyz_b, d_thr, mask) @ v` without holding the [N, N] matrix.

    Row blocks of M are recomputed (`lax.map` over blocks of `block_size` rows), so peak memory
    is O(block_size * N) instead of O(N^2) at the price of recomputing M on every call.

    Args:
      xyz_a, xyz_b: [N, 3] float32, metres (as `consistency_matrix`).
      v: [N] float32 vector.
      d_thr: scalar, metres.
      mask: [N] bool or None.
      block_size: static int, rows of M per block.

    Returns:
      [N] float32, masked entries 0.
    """
    xyz_a = jnp.asarray(xyz_a)
    xyz_b = jnp.asarray(xyz_b)
    _check_pair_shapes(xyz_a, xyz_b)
    n = xyz_a.shape[0]
    mask = _as_mask(mask, n)
    fmask = mask.astype(xyz_a.dtype)
    xyz_a = jnp.where(mask[:, None], xyz_a, 0.0)
    xyz_b = jnp.where(mask[:, None], xyz_b, 0.0)
    v = v * fmask  # masked columns of M are 0: drop them from the product
    block_size = min(int(block_size), n)
    nb, pad = _block_layout(n, block_size)
    xa = jnp.pad(xyz_a, ((0, pad), (0, 0))).reshape(nb, block_size, 3)
    xb = jnp.pad(xyz_b, ((0, pad), (0, 0))).reshape(nb, block_size, 3)
    ids = jnp.arange(nb * block_size).reshape(nb, block_size)

    def one_block(args):
        ra, rb, rid = args
        return _consistency_rows(ra, rb, xyz_a, xyz_b, rid, d_thr) @ v

    out = lax.map(one_block, (xa, xb, ids)).reshape(-1)[:n]
    return out * fmask


def power_iteration(matrix_or_matvec, v0, *, num_iters=10):
    """Static-count power iteration v <- A v / (||A v|| + 1e-6) from v0 (differentiable).

    The one power iteration of the GCC: every eigenvector (dense, matrix-free, fast route)
    comes from here. As `optax.power_iteration`, the operator is either a matrix or a function.

    Args:
      matrix_or_matvec: [N, N] float32 array A, or a function v [N] -> A v [N] (e.g. a
        matrix-free product such as `consistency_matvec`, or a masked product).
      v0: [N] float32 start vector (ones on the valid entries for the GCC).
      num_iters: static int, number of steps; 0 returns v0 / (||v0|| + 1e-6).

    Returns:
      [N] float32, unit L2 norm up to the 1e-6 in the denominator; zeros stay zeros (no NaN).
    """
    if callable(matrix_or_matvec):
        matvec = matrix_or_matvec
    else:
        a = jnp.asarray(matrix_or_matvec)

        def matvec(v):
            return a @ v

    def normalise(w):
        return w / (safe_norm(w) + POWER_EPS)

    if int(num_iters) == 0:
        return normalise(v0)
    return lax.fori_loop(0, int(num_iters), lambda _, v: normalise(matvec(v)), v0)


def spectral_score(v, mv, mask):
    """SGV's score v^T M v / N_valid from an eigenvector and its product (the one place it is
    written).

    Args:
      v: [N] float32 eigenvector (0 on masked slots); mv: [N] float32, M v (0 on masked slots).
      mask: [N] bool valid slots.

    Returns:
      () float32; 0 when no slot is valid.
    """
    count = jnp.sum(jnp.asarray(mask).astype(v.dtype))
    return jnp.dot(v, mv) / jnp.maximum(count, 1.0)


def leading_eigenvector(m, num_iters=10, mask=None):
    """Leading eigenvector of a non-negative symmetric matrix by power iteration.

    Starts from ones on the valid entries (zeros on masked ones) and runs exactly `num_iters`
    steps of v <- Mv / (||Mv|| + 1e-6), so it is differentiable and jit-friendly.

    Args:
      m: [N, N] float32, non-negative (e.g. from `consistency_matrix`).
      num_iters: static int, number of power-iteration steps (0 returns the start vector).
      mask: [N] bool or None; masked rows/columns of m are ignored and come out 0.

    Returns:
      [N] float32, non-negative. Unit L2 norm up to the 1e-6 in the denominator (norm
      ||Mv|| / (||Mv|| + 1e-6)); all zeros for a zero or fully masked matrix (no NaN).
    """
    m = jnp.asarray(m)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"leading_eigenvector: expected a square [N, N] matrix, got {m.shape}")
    n = m.shape[0]
    mask = _as_mask(mask, n)
    m = jnp.where(mask[:, None] & mask[None, :], m, 0.0)
    return power_iteration(m, mask.astype(m.dtype), num_iters=num_iters)


def leading_eigenvector_blockwise(xyz_a, xyz_b, d_thr, num_iters=10, mask=None, *, block_size=512):
    """`leading_eigenvector(consistency_matrix(...))` without holding the [N, N] matrix.

    Same arguments as `consistency_matrix` plus `num_iters` and `block_size` (static); every
    iteration recomputes M in row blocks (see `consistency_matvec`).

    Returns:
      [N] float32, as `leading_eigenvector`.
    """
    xyz_a = jnp.asarray(xyz_a)
    n = xyz_a.shape[0]
    mask = _as_mask(mask, n)

    def mv(v):
        return consistency_matvec(xyz_a, xyz_b, v, d_thr, mask, block_size=block_size)

    return power_iteration(mv, mask.astype(xyz_a.dtype), num_iters=num_iters)


def inlier_profile(e, mask=None, sort=True, scale=True):
    """Turn an eigenvector into the classifier's input: sorted and scaled inlier confidences.

    Args:
      e: [N] float32, non-negative (leading eigenvector).
      mask: [N] bool or None; masked slots are set to 0.
      sort: sort descending, so the profile no longer depends on the correspondence order
        (masked zeros then sit at the end).
      scale: divide by the largest valid value and floor valid slots at `PROFILE_FLOOR`, so valid
        slots lie in (0, 1] whatever the number of correspondences.
      (sort/scale are switchable for the paper's Table IV ablation.)

    Returns:
      [N] float32 profile; all zeros when every slot is masked.
    """
    e = jnp.asarray(e)
    n = e.shape[0]
    mask = _as_mask(mask, n)
    e = jnp.where(mask, e, 0.0)
    if scale:
        top = jnp.max(e)
        # where (not a tiny floor) keeps the gradient finite when every slot is masked.
        e = e / jnp.where(top > 0, top, 1.0)
        e = jnp.where(mask, jnp.maximum(e, PROFILE_FLOOR), 0.0)
    if sort:
        e = -jnp.sort(-e)
    return e


def _first_argmin(k):
    """(argmin, min) along the last axis of k [R, M]; the first index among ties, as argmin.

    XLA on CPU lowers argmin to a variadic (value, index) reduction that runs ~3x slower than a
    min followed by a second plain min over the float indices where k equals its minimum.
    """
    best = jnp.min(k, axis=-1)
    ids = lax.broadcasted_iota(k.dtype, k.shape, k.ndim - 1)
    hit = jnp.where(k <= best[..., None], ids, jnp.asarray(k.shape[-1], k.dtype))
    return jnp.min(hit, axis=-1).astype(jnp.int32), best


# torch.nn.functional.normalize's eps: x / max(||x||, eps), as SpectralGV applies it.
_NORMALIZE_EPS = 1e-12
FEATURE_NORMALIZATIONS = (None, "channels")


def normalize_channels(feat, mask=None, eps=_NORMALIZE_EPS):
    """Each feature channel divided by its L2 norm over the cloud's valid points (SpectralGV).

    SpectralGV normalises local features shaped [batch, points, dim] along the points axis
    before its nearest-neighbour search; for one cloud that is, for every channel c,
    feat[:, c] / max(||feat[valid, c]||_2, eps). Padded points neither enter the norms nor keep
    their values, so padding cannot change the result.

    Args:
      feat: [N, C] float local features of one cloud.
      mask: [N] bool or None; True = real point.
      eps: lower bound of each channel's norm (torch's 1e-12), so an all-zero channel stays 0.

    Returns:
      [N, C] same dtype; masked rows 0, each channel of unit L2 norm over the valid rows
      (0 where the channel is 0 on every valid row).
    """
    feat = jnp.asarray(feat)
    if feat.ndim != 2:
        raise ValueError(f"normalize_channels: expected feat [N, C], got shape {feat.shape}")
    mask = _as_mask(mask, feat.shape[0])
    feat = jnp.where(mask[:, None], feat, 0.0)
    norm = safe_norm(feat, axis=0)  # [C]; zero gradient (not NaN) for an all-zero channel
    return feat / jnp.maximum(norm, eps)[None, :]


def match_features(feat_a, feat_b, mask_a=None, mask_b=None, *, mutual=False, block_size=None, normalize=None):
    """Nearest neighbour in b's feature space for every point of a (L2 distance).

    Args:
      feat_a: [N, C] float32 local features of cloud a.
      feat_b: [M, C] float32 local features of cloud b.
      mask_a: [N] bool or None; masked points of a give invalid matches.
      mask_b: [M] bool or None; masked points of b are never matched.
      mutual: also require a's point to be the nearest neighbour of its match (mutual NN).
      block_size: static int or None; if set and smaller than N, rows of a are processed in
        blocks so the [N, M] distance matrix is never held at once.
      normalize: None (features as given) or "channels": before matching, each channel of
        each cloud is divided by its L2 norm over that cloud's valid points
        (`normalize_channels`; SpectralGV's `F.normalize(features, dim=1)` on
        [batch, points, dim]). Distances are then those of the normalised features.

    Returns:
      idx: [N] int32 row of b matched to each row of a (0 where invalid).
      valid: [N] bool, True where the match is real (mask_a, b has a real point, mutual check).
      dist2: [N] float32 squared feature distance of the match (large where invalid).
    """
    feat_a = jnp.asarray(feat_a)
    feat_b = jnp.asarray(feat_b)
    if feat_a.ndim != 2 or feat_b.ndim != 2 or feat_a.shape[1] != feat_b.shape[1]:
        raise ValueError(
            f"match_features: expected feat_a [N, C] and feat_b [M, C] with the same C, got "
            f"{feat_a.shape} and {feat_b.shape}"
        )
    if normalize not in FEATURE_NORMALIZATIONS:
        raise ValueError(f"match_features: normalize must be one of {FEATURE_NORMALIZATIONS}, got {normalize!r}")
    n, m = feat_a.shape[0], feat_b.shape[0]
    mask_a = _as_mask(mask_a, n)
    mask_b = _as_mask(mask_b, m)
    if normalize == "channels":
        feat_a = normalize_channels(feat_a, mask_a)
        feat_b = normalize_channels(feat_b, mask_b)
    dtype = feat_a.dtype
    # Half of finfo.max: stands for "never matched" and leaves room for the |a|^2 added to it.
    big = 0.5 * jnp.finfo(dtype).max
    feat_a = jnp.where(mask_a[:, None], feat_a, 0.0)
    feat_b = jnp.where(mask_b[:, None], feat_b, 0.0)
    sq_a = jnp.sum(feat_a * feat_a, axis=-1)
    sq_b = jnp.sum(feat_b * feat_b, axis=-1)
    # Row-constant |a|^2 is left out of the argmin over b (and |b|^2 out of the one over a).
    key_b = jnp.where(mask_b, sq_b, big)

    def block(fa, sa, ma):
        g = fa @ feat_b.T  # [R, M]
        j, best = _first_argmin(key_b[None, :] - 2.0 * g)  # masked b stay at ~big
        d2 = jnp.maximum(sa + best, 0.0)
        if not mutual:
            return j, d2, None, None
        # For the reverse direction: nearest a of every b within this block of a.
        cj, cbest = _first_argmin(jnp.where(ma[:, None], sa[:, None] - 2.0 * g, big).T)
        return j, d2, cj, cbest

    if block_size is None or block_size >= n:
        idx, d2, col_arg, _ = block(feat_a, sq_a, mask_a)
    else:
        bs = int(block_size)
        nb, pad = _block_layout(n, bs)
        fa = jnp.pad(feat_a, ((0, pad), (0, 0))).reshape(nb, bs, -1)
        sa = jnp.pad(sq_a, (0, pad)).reshape(nb, bs)
        ma = jnp.pad(mask_a, (0, pad)).reshape(nb, bs)

        def step(carry, xs):
            best, arg = carry
            b_id, fab, sab, mab = xs
            j, d2b, cj, cbest = block(fab, sab, mab)
            if mutual:
                better = cbest < best  # strict: the earlier block wins ties, like argmin
                best = jnp.where(better, cbest, best)
                arg = jnp.where(better, cj + b_id * bs, arg)
            return (best, arg), (j, d2b)

        init = (jnp.full((m,), big, dtype), jnp.zeros((m,), jnp.int32))
        (_, col_arg), (idx, d2) = lax.scan(step, init, (jnp.arange(nb, dtype=jnp.int32), fa, sa, ma))
        idx = idx.reshape(-1)[:n]
        d2 = d2.reshape(-1)[:n]
    valid = mask_a & jnp.any(mask_b)
    if mutual:
        valid = valid & (col_arg[idx] == jnp.arange(n, dtype=jnp.int32))
    idx = jnp.where(valid, idx, 0)
    d2 = jnp.where(valid, d2, big)
    return idx, valid, d2


def select_correspondences(idx, valid, num_corr, *, dist2=None, method="first"):
    """Fixed number of correspondences out of a variable number of valid matches.

    Args:
      idx: [N] int32 matched row of b for each row of a (from `match_features`).
      valid: [N] bool, which matches are real.
      num_corr: static int, number of correspondence slots returned.
      dist2: [N] float32 match distances; needed for method="best".
      method: "first" keeps the first `num_corr` valid rows of a in their order (clouds are
        randomly ordered by preprocessing, so this is a uniform random subset, deterministic
        and cheap); "best" keeps the `num_corr` valid matches of smallest feature distance.

    Returns:
      rows_a: [num_corr] int32 rows of cloud a (0 in empty slots).
      rows_b: [num_corr] int32 matched rows of cloud b (0 in empty slots).
      corr_mask: [num_corr] bool, True for filled slots (they come first).
    """
    n = idx.shape[0]
    num_corr = int(num_corr)
    if method == "first":
        # Stable sort on "not valid" puts valid rows first, in their original order.
        order = jnp.argsort(~valid, stable=True).astype(jnp.int32)
    elif method == "best":
        if dist2 is None:
            raise ValueError("select_correspondences: method='best' needs dist2 from match_features")
        order = jnp.argsort(jnp.where(valid, dist2, jnp.finfo(dist2.dtype).max), stable=True).astype(jnp.int32)
    else:
        raise ValueError(f"select_correspondences: method must be 'first' or 'best', got {method!r}")
    if num_corr <= n:
        rows_a = order[:num_corr]
    else:
        rows_a = jnp.concatenate([order, jnp.zeros((num_corr - n,), jnp.int32)])
    count = jnp.sum(valid)
    corr_mask = jnp.arange(num_corr) < count
    rows_a = jnp.where(corr_mask, rows_a, 0)
    rows_b = jnp.where(corr_mask, idx[rows_a], 0)
    return rows_a, rows_b, corr_mask


def sgv_score(xyz_a, xyz_b, mask=None, d_thr=0.4, num_iters=5, *, block_size=None):
    """Spectral geometric verification score v^T M v / N_valid (SGV re-ranking).

    Args:
      xyz_a, xyz_b: [N, 3] float32, metres; row i of both = correspondence i.
      mask: [N] bool or None, valid correspondences.
      d_thr: scalar, metres (SGV uses 0.4 with 0.1 m voxels).
      num_iters: static int, power-iteration steps (SGV uses 5).
      block_size: static int or None; if set, M is never held (row blocks recomputed).

    Returns:
      scalar float32; 0 when no correspondence is valid.
    """
    xyz_a = jnp.asarray(xyz_a)
    n = xyz_a.shape[0]
    mask = _as_mask(mask, n)
    if block_size is None or block_size >= n:
        m = consistency_matrix(xyz_a, xyz_b, d_thr, mask)
        v = leading_eigenvector(m, num_iters, mask)
        mv = m @ v
    else:
        v = leading_eigenvector_blockwise(xyz_a, xyz_b, d_thr, num_iters, mask, block_size=block_size)
        mv = consistency_matvec(xyz_a, xyz_b, v, d_thr, mask, block_size=block_size)
    return spectral_score(v, mv, mask)
