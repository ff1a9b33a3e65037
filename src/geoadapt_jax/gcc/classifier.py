"""The Geometric Consistency Classifier: config, MLP parameters and the pair likelihood beta.

`pair_likelihood` chains the numerics of `core.py` for one pair of clouds,
  beta = sigmoid(f(inlier_profile(leading_eigenvector(M(match(l_a, l_b)))))),
with f a small ReLU MLP whose parameters are a plain pytree (dict of arrays) so they can be
optimised with optax, checkpointed with orbax and passed through jit/vmap/grad unchanged.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp

from geoadapt_jax.gcc import _kernels, core


CONTEXTS = ("none", "anchor")
# log(s + _SCORE_EPS) of SGV scores s in [0, 1]: finite for a pair without any consistency.
_SCORE_EPS = 1e-4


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
      context: "none" (the paper: beta of a pair from its own profile) or "anchor": a pair is
        read together with the other candidates of its anchor. The MLP then sees
        [e_hat, e_hat - median_k e_hat_k, log s, log s - median_k log s_k] (width
        2 num_corr + 2), s the SGV score v^T M v / N of the same correspondences and the
        medians over the anchor's candidates. A shift of the target's local features lowers
        every candidate of an anchor alike; the relative halves cancel it. See docs/gcc.md
        ("Anchor context"). Score with `score_candidate_sets` (a pair alone has no context).
    """

    num_corr: int = 256
    d_thr: float = 1.2
    num_iters: int = 10
    sort: bool = True
    scale: bool = True
    hidden: tuple[int, ...] = (64, 32)
    mutual: bool = False
    selection: str = "first"
    context: str = "none"

    def __post_init__(self):
        if self.num_corr < 1:
            raise ValueError(f"GCCConfig.num_corr must be >= 1, got {self.num_corr}")
        if not self.d_thr > 0:
            raise ValueError(f"GCCConfig.d_thr must be > 0 metres, got {self.d_thr}")
        if self.num_iters < 0:
            raise ValueError(f"GCCConfig.num_iters must be >= 0, got {self.num_iters}")
        if self.selection not in ("first", "best"):
            raise ValueError(f"GCCConfig.selection must be 'first' or 'best', got {self.selection!r}")
        if self.context not in CONTEXTS:
            raise ValueError(f"GCCConfig.context must be one of {CONTEXTS}, got {self.context!r}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))


@dataclasses.dataclass(frozen=True)
class GCCTuning:
    """Host-side tuning of how the GCC's numbers are computed, never what they are (hashable).

    Kept apart from `GCCConfig` so that it is not saved with a classifier and a change of it
    does not change the config a classifier is known by. Functions that take it (`score_pairs`,
    `score_candidate_sets`, `verify`, ...) read it as a static argument; None means the defaults.

    Attributes:
      chunk_size: pairs per chunk in `score_pairs`; None picks it from `memory_budget_mb`.
      block_size: rows per block for the matrix-free path (M and feature distances recomputed
        in row blocks, never held whole); None = dense [N, N] per pair. Worth it only when one
        [N, N] float32 matrix is large against memory (N of about 8192 and more).
      memory_budget_mb: working-set target of one chunk in `score_pairs` when chunk_size is None.
    """

    chunk_size: int | None = None
    block_size: int | None = None
    memory_budget_mb: int = 256

    def __post_init__(self):
        if self.chunk_size is not None and self.chunk_size < 1:
            raise ValueError(f"GCCTuning.chunk_size must be >= 1 or None, got {self.chunk_size}")
        if self.block_size is not None and self.block_size < 1:
            raise ValueError(f"GCCTuning.block_size must be >= 1 or None, got {self.block_size}")


DEFAULT_TUNING = GCCTuning()
# Keys of a config's "gcc" section (and of bundles written before GCCTuning existed) that are
# host tuning, not classifier settings.
TUNING_KEYS = frozenset(f.name for f in dataclasses.fields(GCCTuning))
CONFIG_KEYS = frozenset(f.name for f in dataclasses.fields(GCCConfig)) | TUNING_KEYS


def _items(cd):
    return dict(cd.items()) if hasattr(cd, "items") else dict(cd)


def from_config(cd: Mapping[str, Any] | None) -> GCCConfig:
    """GCCConfig from an ml-collections ConfigDict (or dict); unknown keys are an error.

    The host-tuning keys chunk_size / block_size / memory_budget_mb (GCCConfig fields before
    `GCCTuning`; old bundles and config.json files carry them) are accepted and left out: read
    them with `tuning_from_config`.
    """
    if cd is None:
        return GCCConfig()
    items = _items(cd)
    names = {f.name for f in dataclasses.fields(GCCConfig)}
    unknown = sorted(set(items) - names - TUNING_KEYS)
    if unknown:
        raise ValueError(f"gcc config: unknown keys {unknown}; expected a subset of {sorted(names)}")
    items = {k: v for k, v in items.items() if k in names}
    if "hidden" in items:
        items["hidden"] = tuple(items["hidden"])
    return GCCConfig(**items)


def tuning_from_config(cd: Mapping[str, Any] | None) -> GCCTuning:
    """GCCTuning from the host-tuning keys of a "gcc" config section (other keys ignored)."""
    if cd is None:
        return DEFAULT_TUNING
    return GCCTuning(**{k: v for k, v in _items(cd).items() if k in TUNING_KEYS})


def tuning_or_default(tuning: GCCTuning | None) -> GCCTuning:
    if tuning is None:
        return DEFAULT_TUNING
    if not isinstance(tuning, GCCTuning):
        raise TypeError(f"tuning must be a gcc.GCCTuning or None, got {type(tuning).__name__}")
    return tuning


def blockwise(config: GCCConfig, tuning: GCCTuning | None) -> bool:
    """True when the eigenvector is computed matrix-free (block_size < num_corr)."""
    bs = tuning_or_default(tuning).block_size
    return bs is not None and bs < config.num_corr


def input_width(config: GCCConfig) -> int:
    """Width of the MLP's input: num_corr, or 2 num_corr + 2 with context="anchor"."""
    return 2 * config.num_corr + 2 if config.context == "anchor" else config.num_corr


def init_gcc(key, config: GCCConfig):
    """MLP parameters: {"dense_k": {"kernel": [in, out], "bias": [out]}} for k = 0..len(hidden).

    Consumes `key` (one split per layer). Kernels use LeCun-normal scaling; the output bias starts
    at 0 so an untrained classifier gives beta near 0.5.
    """
    widths = (input_width(config), *config.hidden, 1)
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
      profile: [W] float32, W = `input_width(config)`: the profile from `inlier_profile`, or with
        context="anchor" the output of `context_features`; leading batch axes also work.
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


class Correspondences(NamedTuple):
    """The GCC's correspondences of one pair and what it computes on them ([K] = num_corr slots;
    leading axes added by vmap). Slot j pairs point rows_a[j] of a with point rows_b[j] of b."""

    rows_a: jax.Array  # [K] int32 rows of cloud a (0 in empty slots)
    rows_b: jax.Array  # [K] int32 matched rows of cloud b (0 in empty slots)
    xyz_a: jax.Array  # [K, 3] float32 metres, the points of a (0 in empty slots)
    xyz_b: jax.Array  # [K, 3] float32 metres, their matched points of b
    mask: jax.Array  # [K] bool, filled slots (they come first)
    eigenvector: jax.Array  # [K] float32 leading eigenvector of M (>= 0, unit norm, 0 in empty slots)
    score: jax.Array  # () float32 SGV score v^T M v / N_valid


def pair_correspondences(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig,
                         tuning: GCCTuning | None = None, *, fast: bool = False) -> Correspondences:
    """Correspondences, leading eigenvector and SGV score of one pair of clouds (vmap for many).

    match_features -> select_correspondences -> gather -> consistency M -> power iteration ->
    v^T M v / N_valid, with the config's num_corr, selection, mutual, d_thr and num_iters.

    Args:
      xyz_a: [Na, 3] float32, metres; feat_a: [Na, C] float32 local features; mask_a: [Na] bool
        or None (all real).
      xyz_b: [Nb, 3] float32, metres; feat_b: [Nb, C] float32; mask_b: [Nb] bool or None.
      config: GCCConfig (static).
      tuning: GCCTuning or None; its block_size switches to the matrix-free route.
      fast: static; True takes the fused route of `score_pairs` / `verify` (the same numbers
        within float32 rounding, several times faster on CPU); False (default) the direct
        composition of the `core` functions. The matrix-free route has no fused form.

    Returns:
      `Correspondences`.
    """
    tuning = tuning_or_default(tuning)
    ma = jnp.ones(xyz_a.shape[0], bool) if mask_a is None else jnp.asarray(mask_a, bool)
    mb = jnp.ones(xyz_b.shape[0], bool) if mask_b is None else jnp.asarray(mask_b, bool)
    if fast and tuning.block_size is None:
        rows_a, rows_b, corr_mask, ca, cb = _kernels.fast_rows(xyz_a, feat_a, ma, xyz_b, feat_b, mb, config)
        e, score = _kernels.fast_eigenvector(_kernels.lengths(ca), cb, corr_mask, config)
        return Correspondences(rows_a, rows_b, ca.T, cb.T, corr_mask, e, score)
    idx, valid, d2 = core.match_features(
        feat_a, feat_b, mask_a, mask_b, mutual=config.mutual, block_size=tuning.block_size
    )
    rows_a, rows_b, corr_mask = core.select_correspondences(
        idx, valid, config.num_corr, dist2=d2, method=config.selection
    )
    # Padded rows may hold anything; zero them before gathering so empty slots (row 0) are clean.
    ca = jnp.where(ma[:, None], jnp.asarray(xyz_a), 0.0)[rows_a]
    cb = jnp.where(mb[:, None], jnp.asarray(xyz_b), 0.0)[rows_b]
    if blockwise(config, tuning):
        e = core.leading_eigenvector_blockwise(
            ca, cb, config.d_thr, config.num_iters, corr_mask, block_size=tuning.block_size
        )
        me = core.consistency_matvec(ca, cb, e, config.d_thr, corr_mask, block_size=tuning.block_size)
    else:
        m = core.consistency_matrix(ca, cb, config.d_thr, corr_mask)
        e = core.leading_eigenvector(m, config.num_iters, corr_mask)
        me = m @ e
    return Correspondences(rows_a, rows_b, ca, cb, corr_mask, e, core.spectral_score(e, me, corr_mask))


def pair_profile_and_score(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig,
                           tuning: GCCTuning | None = None):
    """`pair_profile` plus the SGV score v^T M v / N_valid of the same correspondences.

    Returns (profile [num_corr] float32, corr_mask [num_corr] bool, score () float32).
    """
    c = pair_correspondences(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config, tuning)
    return core.inlier_profile(c.eigenvector, c.mask, sort=config.sort, scale=config.scale), c.mask, c.score


def pair_profile(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig, tuning: GCCTuning | None = None):
    """Inlier profile of one pair of clouds (everything before the MLP).

    Args:
      xyz_a: [Na, 3] float32, metres; feat_a: [Na, C] float32 local features; mask_a: [Na] bool.
      xyz_b: [Nb, 3] float32, metres; feat_b: [Nb, C] float32; mask_b: [Nb] bool.
      config: GCCConfig; tuning: GCCTuning or None (block_size: matrix-free route).

    Returns:
      profile: [num_corr] float32, the classifier's input.
      corr_mask: [num_corr] bool, filled correspondence slots.
    """
    profile, corr_mask, _ = pair_profile_and_score(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config, tuning)
    return profile, corr_mask


def pair_logit(params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig,
               tuning: GCCTuning | None = None):
    """Logit of `pair_likelihood` (use it with a from-logits BCE loss)."""
    check_no_context(config, "pair_logit")
    profile, _ = pair_profile(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config, tuning)
    return gcc_logit(params, profile, config)


def pair_likelihood(params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config: GCCConfig,
                    tuning: GCCTuning | None = None):
    """Pair likelihood beta = sigmoid(f(e_hat)) that clouds a and b are a positive pair.

    Arguments as `pair_profile`, plus `params` from `init_gcc`. Returns a scalar float32 in
    (0, 1) (float32 rounds it to exactly 1.0 for logits above about 17).
    """
    return jax.nn.sigmoid(pair_logit(params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, config, tuning))


def masked_median(x, valid):
    """Median over the last axis of x [..., K] restricted to valid [..., K] (0 when none valid)."""
    big = jnp.finfo(x.dtype).max
    # The K // 2 + 1 smallest, ascending, hold both middle order statistics of any count of
    # valid entries; XLA's TopK kernel finds them ~3x faster on CPU than a sort of all K
    # (the same values: benchmarks/results/pseudo_label_scale.md).
    neg, _ = jax.lax.top_k(-jnp.where(valid, x, big), x.shape[-1] // 2 + 1)
    srt = -neg
    n = jnp.sum(valid, axis=-1)
    lo = jnp.maximum((n - 1) // 2, 0)
    hi = jnp.maximum(n // 2, 0)
    take = lambda i: jnp.take_along_axis(srt, i[..., None], axis=-1)[..., 0]  # noqa: E731
    return jnp.where(n > 0, 0.5 * (take(lo) + take(hi)), 0.0)


# The masked median `context_features` reads (replaced by `set_context_median`, e.g. by
# testing.context_median for the benchmark of its previous route). Read when a call is traced.
_context_median = masked_median


def set_context_median(median_fn=None):
    """Makes `context_features` take its per-anchor medians with ``median_fn(x [..., K],
    valid [..., K]) -> [...]`` (None: `masked_median`, the default); returns the previous one.

    Read when a call is traced, so trace (call a fresh jit) after setting it. For a scoped
    replacement use `testing.context_median(median_fn)`.
    """
    global _context_median
    old = _context_median
    _context_median = masked_median if median_fn is None else median_fn
    return old


def context_features(profiles, scores, valid=None):
    """The anchor-context input of the MLP (GCCConfig.context = "anchor").

    Args:
      profiles: [A, K, N] float32, inlier profiles of each anchor's K candidate pairs.
      scores: [A, K] float32, their SGV scores v^T M v / N (>= 0).
      valid: [A, K] bool or None; invalid candidates (padding) are left out of the medians.

    Returns:
      [A, K, 2N + 2] float32: the profiles, the profiles minus the anchor's median profile (per
      slot), log(score), and log(score) minus the anchor's median log(score).
    """
    profiles = jnp.asarray(profiles, jnp.float32)
    scores = jnp.asarray(scores, jnp.float32)
    if profiles.ndim != 3 or scores.shape != profiles.shape[:2]:
        raise ValueError(f"context_features: expected profiles [A, K, N] and scores [A, K], got "
                         f"{profiles.shape} and {scores.shape}")
    valid = jnp.ones(scores.shape, bool) if valid is None else jnp.asarray(valid, bool)
    med_p = _context_median(jnp.swapaxes(profiles, 1, 2), valid[:, None, :])  # [A, N]
    ls = jnp.log(jnp.maximum(scores, 0.0) + _SCORE_EPS)
    med_s = _context_median(ls, valid)  # [A]
    return jnp.concatenate([profiles, profiles - med_p[:, None, :], ls[..., None], (ls - med_s[:, None])[..., None]],
                           axis=-1)


def candidate_logits(params, profiles, scores, config: GCCConfig, valid=None):
    """Logits of every (anchor, candidate) pair from their profiles and SGV scores -> [A, K].

    With context="none" this is `gcc_logit` of each profile (scores unused); with "anchor" the
    MLP reads `context_features(profiles, scores, valid)`.
    """
    if config.context == "anchor":
        return gcc_logit(params, context_features(profiles, scores, valid), config)
    return gcc_logit(params, profiles, config)


def check_no_context(config: GCCConfig, name: str):
    """Raise when config.context is not "none" (a pair alone has no anchor context)."""
    if config.context != "none":
        raise ValueError(f"{name}: GCCConfig.context={config.context!r} scores a pair relative to its anchor's "
                         "other candidates; use gcc.score_candidate_sets with the candidate set")
