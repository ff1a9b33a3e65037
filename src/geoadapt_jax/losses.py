"""Training losses of GeoAdapt: triplet (global), hardest-contrastive (local), binary cross-entropy.

Pure, masked and jittable. Every reduction divides by the number of valid terms (never by a padded
length) and is zero-safe: with no valid term the loss is 0 and its gradient is 0, never NaN.
The module does no sampling and holds no state; callers choose negatives, masks and margins.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Floor under squared distances before the square root: sqrt has an infinite derivative at 0,
# and identical descriptors (or the diagonal of a distance matrix) would otherwise give NaN grads.
_SQRT_FLOOR = 1e-12


def pairwise_sq_dists(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared Euclidean distances between rows.

    a: [P, D] float; b: [Q, D] float. Returns [P, Q], clamped at 0 (the expansion
    ||a||^2 + ||b||^2 - 2 a.b can go slightly negative in float32).
    """
    aa = jnp.sum(a * a, axis=-1)[:, None]
    bb = jnp.sum(b * b, axis=-1)[None, :]
    return jnp.maximum(aa + bb - 2.0 * (a @ b.T), 0.0)


def _safe_norm_from_sq(d2: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.maximum(d2, _SQRT_FLOOR))


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    m = mask.astype(x.dtype)
    return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


def triplet_loss(desc: jax.Array, pos_mask: jax.Array, neg_mask: jax.Array, margin: float):
    """Batch-hard triplet loss over a whole batch (paper eq. triplet, hardest mining).

    For each anchor row i the hardest positive is the farthest row j with pos_mask[i, j], the
    hardest negative the nearest row j with neg_mask[i, j]; the anchor's loss is
    [d_ap - d_an + margin]_+ with Euclidean (not squared) distances. The loss is the mean over
    anchors having at least one positive and one negative (0 where there is none).

    desc: [B, D] float32 global descriptors.
    pos_mask: [B, B] bool, row i col j: j is a positive of i (diagonal should be False).
    neg_mask: [B, B] bool, j is a negative of i.
    margin: delta, in descriptor distance units.
    Returns (loss scalar, stats dict of scalars: num_anchors, frac_active, d_pos, d_neg).
    """
    if desc.ndim != 2 or pos_mask.shape != (desc.shape[0],) * 2 or neg_mask.shape != pos_mask.shape:
        raise ValueError(
            f"triplet_loss: expected desc [B, D] and masks [B, B]; got desc {desc.shape}, "
            f"pos_mask {pos_mask.shape}, neg_mask {neg_mask.shape}"
        )
    dist = _safe_norm_from_sq(pairwise_sq_dists(desc, desc))
    big = jnp.finfo(dist.dtype).max
    d_ap = jnp.max(jnp.where(pos_mask, dist, jnp.finfo(dist.dtype).min), axis=1)
    d_an = jnp.min(jnp.where(neg_mask, dist, big), axis=1)
    valid = jnp.any(pos_mask, axis=1) & jnp.any(neg_mask, axis=1)
    # Replace the sentinels before subtracting: finfo.min - finfo.max overflows to -inf.
    d_ap = jnp.where(valid, d_ap, 0.0)
    d_an = jnp.where(valid, d_an, 0.0)
    per_anchor = jnp.where(valid, jax.nn.relu(d_ap - d_an + margin), 0.0)
    loss = _masked_mean(per_anchor, valid)
    stats = {
        "num_anchors": jnp.sum(valid),
        "frac_active": _masked_mean((per_anchor > 0).astype(dist.dtype), valid),
        "d_pos": _masked_mean(d_ap, valid),
        "d_neg": _masked_mean(d_an, valid),
    }
    return loss, stats


def triplet_loss_tuples(anc: jax.Array, pos: jax.Array, neg: jax.Array, margin: float, mask=None):
    """Triplet loss on explicit tuples: mean over valid t of [||a_t - p_t|| - ||a_t - n_t|| + margin]_+.

    anc, pos, neg: [T, D] float32 descriptors of anchor, positive and negative of tuple t.
    mask: optional [T] bool, True = tuple is real (default all True).
    Returns (loss scalar, stats dict: frac_active, d_pos, d_neg).
    """
    if not (anc.shape == pos.shape == neg.shape) or anc.ndim != 2:
        raise ValueError(f"triplet_loss_tuples: expected three [T, D] arrays; got {anc.shape}, {pos.shape}, {neg.shape}")
    if mask is None:
        mask = jnp.ones(anc.shape[0], bool)
    d_ap = _safe_norm_from_sq(jnp.sum((anc - pos) ** 2, axis=-1))
    d_an = _safe_norm_from_sq(jnp.sum((anc - neg) ** 2, axis=-1))
    per = jnp.where(mask, jax.nn.relu(d_ap - d_an + margin), 0.0)
    loss = _masked_mean(per, mask)
    stats = {
        "frac_active": _masked_mean((per > 0).astype(per.dtype), mask),
        "d_pos": _masked_mean(d_ap, mask),
        "d_neg": _masked_mean(d_an, mask),
    }
    return loss, stats


def exclusion_mask(partner_xyz: jax.Array, neg_xyz: jax.Array, radius: float) -> jax.Array:
    """Which sampled negatives are true positives of a correspondence, to be left out.

    A candidate negative k (a point of the other cloud) is excluded for correspondence i when it
    lies within `radius` metres of i's partner point in that same cloud: then it is (nearly) the
    same surface point and not a negative. Both inputs are in the frame of the negatives' cloud,
    so no pose is needed.

    partner_xyz: [C, 3] float32, partner point of each correspondence (metres).
    neg_xyz: [M, 3] float32, sampled negative points of the same cloud (metres).
    Returns [C, M] bool, True = exclude.
    """
    return pairwise_sq_dists(partner_xyz, neg_xyz) < radius * radius


def hardest_contrastive_loss(
    feat_a,
    feat_b,
    valid,
    neg_a,
    neg_b,
    neg_valid_a,
    neg_valid_b,
    m_p: float = 0.1,
    m_n: float = 2.0,
    lambda_n: float = 1.0,
    exclude_a=None,
    exclude_b=None,
):
    """Hardest-contrastive loss on point correspondences (paper eq. L_local, from LoGG3D-Net).

    With |C| the number of valid correspondences:
      sum_i [||l_a^i - l_b^i||^2 - m_p]_+ / |C|
      + lambda_n sum_i [m_n - min_k ||l_a^i - l_b^k||^2]_+ / |C|   (k over negatives of cloud b)
      + lambda_n sum_i [m_n - min_k ||l_b^i - l_a^k||^2]_+ / |C|   (k over negatives of cloud a)
    A correspondence whose negative set is empty (all invalid or excluded) adds nothing to the
    negative terms.

    feat_a, feat_b: [C, F] float32, features of the two ends of correspondence i.
    valid: [C] bool, True = correspondence i is real.
    neg_a: [M, F] float32, features of a random subset of cloud a (negatives for l_b^i).
    neg_b: [M, F] float32, random subset of cloud b (negatives for l_a^i).
    neg_valid_a, neg_valid_b: [M] bool, True = that sampled point is a real point.
    exclude_a: optional [C, M] bool, True = neg_b[k] is a true positive of l_a^i (skip it);
      build it with `exclusion_mask(xyz_b_of_corr, xyz_of_neg_b, radius)`.
    exclude_b: optional [C, M] bool, True = neg_a[k] is a true positive of l_b^i.
    Returns (loss scalar, stats dict: pos, neg, num_corr).
    """
    if feat_a.shape != feat_b.shape or valid.shape != feat_a.shape[:1]:
        raise ValueError(
            f"hardest_contrastive_loss: expected feat_a, feat_b [C, F] and valid [C]; got "
            f"{feat_a.shape}, {feat_b.shape}, {valid.shape}"
        )
    num = jnp.maximum(jnp.sum(valid.astype(feat_a.dtype)), 1.0)
    d_pos = jnp.sum((feat_a - feat_b) ** 2, axis=-1)
    pos_term = jnp.sum(jnp.where(valid, jax.nn.relu(d_pos - m_p), 0.0)) / num

    def neg_term(f, negs, neg_valid, exclude):
        d2 = pairwise_sq_dists(f, negs)  # [C, M]
        ok = jnp.broadcast_to(neg_valid[None, :], d2.shape)
        if exclude is not None:
            ok = ok & ~exclude
        has = jnp.any(ok, axis=1) & valid
        dmin = jnp.min(jnp.where(ok, d2, jnp.finfo(d2.dtype).max), axis=1)
        dmin = jnp.where(has, dmin, 0.0)
        return jnp.sum(jnp.where(has, jax.nn.relu(m_n - dmin), 0.0)) / num

    neg_term_a = neg_term(feat_a, neg_b, neg_valid_b, exclude_a)
    neg_term_b = neg_term(feat_b, neg_a, neg_valid_a, exclude_b)
    neg = lambda_n * (neg_term_a + neg_term_b)
    return pos_term + neg, {"pos": pos_term, "neg": neg, "num_corr": jnp.sum(valid)}


def binary_cross_entropy(logits: jax.Array, labels: jax.Array, mask=None) -> jax.Array:
    """Mean binary cross-entropy from logits, -(y log s(x) + (1 - y) log(1 - s(x))).

    Written as max(x, 0) - x y + log1p(exp(-|x|)), which never overflows for large |x|.
    logits: [...] float; labels: [...] float or bool in {0, 1} (1 = positive pair);
    mask: optional [...] bool, True = term counts. Mean over the valid terms (0 if none).
    """
    x = jnp.asarray(logits)
    y = jnp.asarray(labels, x.dtype)
    if x.shape != y.shape:
        raise ValueError(f"binary_cross_entropy: logits {x.shape} and labels {y.shape} must have the same shape")
    per = jnp.maximum(x, 0.0) - x * y + jnp.log1p(jnp.exp(-jnp.abs(x)))
    if mask is None:
        return jnp.mean(per)
    return _masked_mean(per, jnp.broadcast_to(mask, per.shape))
