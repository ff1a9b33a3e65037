"""Many pairs at once: chunked, shardable GCC scoring and SGV scores.

`score_pairs` vmaps the one-pair functions of `classifier.py` over chunks of pairs and runs the
chunks one after another with `lax.map`, so at most one chunk's [chunk, N, N] working set is
alive at a time. Pairs are laid out as [chunk, n_chunks] before the loop, so when the pair axis
is sharded over devices (in blocks, `jax.jit` with `NamedSharding`) every device keeps scoring
its own pairs: there is no gather and no host callback anywhere.
"""

from __future__ import annotations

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


def auto_chunk_size(num_pairs, n_a, n_b, config: GCCConfig) -> int:
    """Pairs per chunk: config.chunk_size, or as many as fit `memory_budget_mb` (>= 1)."""
    if config.chunk_size is not None:
        return max(1, min(int(config.chunk_size), int(num_pairs)))
    budget = int(config.memory_budget_mb) * (1 << 20)
    return max(1, min(int(num_pairs), budget // max(pair_bytes(n_a, n_b, config), 1)))


def chunked_vmap(fn, args, chunk_size):
    """`jax.vmap(fn)(*args)` computed `chunk_size` pairs at a time (leading axis P of args).

    The last chunk is padded with copies of zeros whose results are dropped; `fn` must therefore
    be safe on all-zero inputs (a fully masked pair is). Outputs keep the leading axis P.
    """
    leaves = jax.tree_util.tree_leaves(args)
    p = leaves[0].shape[0]
    c = max(1, min(int(chunk_size), p))
    vfn = jax.vmap(fn)
    if c >= p:
        return vfn(*args)
    n_chunks = -(-p // c)
    pad = n_chunks * c - p

    def to_chunks(x):
        x = jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))
        # [c, n_chunks, ...]: pair c_i * n_chunks + k sits at (c_i, k); a block-sharded pair axis
        # stays sharded along c, so each loop step works on every device's own pairs.
        return jnp.swapaxes(x.reshape((c, n_chunks) + x.shape[1:]), 0, 1)

    def from_chunks(y):
        y = jnp.swapaxes(y, 0, 1)
        return y.reshape((n_chunks * c,) + y.shape[2:])[:p]

    chunks = jax.tree_util.tree_map(to_chunks, args)
    out = lax.map(lambda xs: vfn(*xs), chunks)
    return jax.tree_util.tree_map(from_chunks, out)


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


def pair_profiles(batch_a, batch_b, config: GCCConfig):
    """Inlier profiles of P pairs -> ([P, num_corr] float32, [P, num_corr] bool), chunked.

    Args:
      batch_a, batch_b: {"xyz": [P, N, 3] float32 metres, "feat": [P, N, C] float32,
        "mask": [P, N] bool}; pair p is (batch_a[p], batch_b[p]). Na and Nb may differ.
      config: GCCConfig (static).
    """
    pa, na = _check_batch("batch_a", batch_a)
    pb, nb = _check_batch("batch_b", batch_b)
    if pa != pb:
        raise ValueError(f"score_pairs: batch_a has {pa} pairs, batch_b {pb}")

    def one(xa, fa, ma, xb, fb, mb):
        return classifier.pair_profile(xa, fa, ma, xb, fb, mb, config)

    args = (batch_a["xyz"], batch_a["feat"], batch_a["mask"], batch_b["xyz"], batch_b["feat"], batch_b["mask"])
    return chunked_vmap(one, args, auto_chunk_size(pa, na, nb, config))


def score_pairs_logits(params, batch_a, batch_b, config: GCCConfig):
    """Logits of `score_pairs` -> [P] float32."""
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

    Works under jit (shapes static) and with the pair axis sharded over devices.
    """
    return jax.nn.sigmoid(score_pairs_logits(params, batch_a, batch_b, config))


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
