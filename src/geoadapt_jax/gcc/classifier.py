"""The Geometric Consistency Classifier: config, MLP parameters and the pair likelihood beta.

`pair_likelihood` chains the numerics of `core.py` for one pair of clouds,
  beta = sigmoid(f(inlier_profile(leading_eigenvector(M(match(l_a, l_b)))))),
with f a small ReLU MLP whose parameters are a plain pytree (dict of arrays) so they can be
optimised with optax, checkpointed with orbax and passed through jit/vmap/grad unchanged.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from geoadapt_jax.gcc import core


@dataclasses.dataclass(frozen=True)
class GCCConfig:
    """Hyperparameters of the GCC (hashable: pass as a static argument of jitted functions).

    Attributes:
      num_corr: number of correspondence slots N (the MLP's input width).
      d_thr: metres; length difference at which two correspondences stop being consistent.
        Default 1.2 m, suited to clouds voxelised at 0.3-0.5 m: a matched point is off by up to
        about one voxel, so the length between two correspondences is off by up to about two
        voxels, and d_thr should sit a little above that (SGV uses 0.4 m at 0.1 m voxels,
        PointDSC 1.2 m at 0.3 m voxels; both about 4 voxels).
      num_iters: power-iteration steps (SGV 5, PointDSC 10).
      sort: sort the eigenvector descending before the MLP (paper Table IV).
      scale: scale the eigenvector by its maximum into (0, 1] (paper Table IV).
      hidden: widths of the MLP's hidden layers (ReLU); the output layer has width 1.
      mutual: keep only mutual nearest-neighbour matches (the paper uses one direction).
      selection: "first" (the first num_corr valid points of a; preprocessing shuffles clouds)
        or "best" (the num_corr matches of smallest feature distance); see
        `core.select_correspondences`.
      chunk_size: pairs per chunk in `score_pairs`; None picks it from `memory_budget_mb`.
      block_size: rows per block for the matrix-free path (M and feature distances recomputed
        in row blocks, never held whole); None = dense [N, N] per pair. Worth it only when one
        [N, N] float32 matrix is large against memory (N of about 8192 and more).
      memory_budget_mb: working-set target of one chunk in `score_pairs` when chunk_size is None.
    """

    num_corr: int = 256
    d_thr: float = 1.2
    num_iters: int = 10
    sort: bool = True
    scale: bool = True
    hidden: tuple[int, ...] = (64, 32)
    mutual: bool = False
    selection: str = "first"
    chunk_size: int | None = None
    block_size: int | None = None
    memory_budget_mb: int = 256

    def __post_init__(self):
        if self.num_corr < 1:
            raise ValueError(f"GCCConfig.num_corr must be >= 1, got {self.num_corr}")
        if not self.d_thr > 0:
            raise ValueError(f"GCCConfig.d_thr must be > 0 metres, got {self.d_thr}")
        if self.num_iters < 0:
            raise ValueError(f"GCCConfig.num_iters must be >= 0, got {self.num_iters}")
        if self.selection not in ("first", "best"):
            raise ValueError(f"GCCConfig.selection must be 'first' or 'best', got {self.selection!r}")
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"GCCConfig.chunk_size must be >= 1 or None, got {self.chunk_size}")
        if self.block_size is not None and self.block_size < 1:
            raise ValueError(f"GCCConfig.block_size must be >= 1 or None, got {self.block_size}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))


def from_config(cd: Mapping[str, Any] | None) -> GCCConfig:
    """GCCConfig from an ml-collections ConfigDict (or dict); unknown keys are an error."""
    if cd is None:
        return GCCConfig()
    items = dict(cd.items()) if hasattr(cd, "items") else dict(cd)
    names = {f.name for f in dataclasses.fields(GCCConfig)}
    unknown = sorted(set(items) - names)
    if unknown:
        raise ValueError(f"gcc config: unknown keys {unknown}; expected a subset of {sorted(names)}")
    if "hidden" in items:
        items["hidden"] = tuple(items["hidden"])
    return GCCConfig(**items)


def init_gcc(key, config: GCCConfig):
    """MLP parameters: {"dense_k": {"kernel": [in, out], "bias": [out]}} for k = 0..len(hidden).

    Consumes `key` (one split per layer). Kernels use LeCun-normal scaling; the output bias starts
    at 0 so an untrained classifier gives beta near 0.5.
    """
    widths = (config.num_corr, *config.hidden, 1)
    keys = jax.random.split(key, len(widths) - 1)
    params = {}
    for k, (w_in, w_out) in enumerate(zip(widths[:-1], widths[1:])):
        kernel = jax.random.normal(keys[k], (w_in, w_out), jnp.float32) / jnp.sqrt(float(w_in))
        params[f"dense_{k}"] = {"kernel": kernel, "bias": jnp.zeros((w_out,), jnp.float32)}
    return params


def gcc_logit(params, profile, config: GCCConfig):
    """MLP logit f(e_hat) of one profile.

    Args:
      params: from `init_gcc`.
      profile: [num_corr] float32 (from `inlier_profile`); a leading batch axis also works.
      config: GCCConfig (only the layer count is read, from params).

    Returns:
      scalar float32 logit (or [B] with a batch axis).
    """
    del config  # the structure is carried by params
    h = profile
    n_layers = len(params)
    for k in range(n_layers):
        layer = params[f"dense_{k}"]
        h = h @ layer["kernel"] + layer["bias"]
        if k < n_layers - 1:
            h = jax.nn.relu(h)
    return h[..., 0]


def pair_profile(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig):
    """Inlier profile of one pair of clouds (everything before the MLP).

    Args:
      xyz_a: [Na, 3] float32, metres; feat_a: [Na, C] float32 local features; mask_a: [Na] bool.
      xyz_b: [Nb, 3] float32, metres; feat_b: [Nb, C] float32; mask_b: [Nb] bool.
      config: GCCConfig.

    Returns:
      profile: [num_corr] float32, the classifier's input.
      corr_mask: [num_corr] bool, filled correspondence slots.
    """
    idx, valid, d2 = core.match_features(
        feat_a, feat_b, mask_a, mask_b, mutual=config.mutual, block_size=config.block_size
    )
    rows_a, rows_b, corr_mask = core.select_correspondences(
        idx, valid, config.num_corr, dist2=d2, method=config.selection
    )
    # Padded rows may hold anything; zero them before gathering so empty slots (row 0) are clean.
    ma = jnp.ones(xyz_a.shape[0], bool) if mask_a is None else jnp.asarray(mask_a, bool)
    mb = jnp.ones(xyz_b.shape[0], bool) if mask_b is None else jnp.asarray(mask_b, bool)
    ca = jnp.where(ma[:, None], jnp.asarray(xyz_a), 0.0)[rows_a]
    cb = jnp.where(mb[:, None], jnp.asarray(xyz_b), 0.0)[rows_b]
    if config.block_size is not None and config.block_size < config.num_corr:
        e = core.leading_eigenvector_blockwise(
            ca, cb, config.d_thr, config.num_iters, corr_mask, block_size=config.block_size
        )
    else:
        m = core.consistency_matrix(ca, cb, config.d_thr, corr_mask)
        e = core.leading_eigenvector(m, config.num_iters, corr_mask)
    return core.inlier_profile(e, corr_mask, sort=config.sort, scale=config.scale), corr_mask


def pair_logit(params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig):
    """Logit of `pair_likelihood` (use it with a from-logits BCE loss)."""
    profile, _ = pair_profile(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config)
    return gcc_logit(params, profile, config)


def pair_likelihood(params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig):
    """Pair likelihood beta = sigmoid(f(e_hat)) that clouds a and b are a positive pair.

    Arguments as `pair_profile`, plus `params` from `init_gcc`. Returns a scalar float32 in
    (0, 1) (float32 rounds it to exactly 1.0 for logits above about 17).
    """
    return jax.nn.sigmoid(pair_logit(params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config))
