"""The GCC's intermediate results for people to look at: the correspondences of a pair, their
inlier probabilities and beta, and a positive and a negative example pair for the report."""

from __future__ import annotations

import functools

import jax
import numpy as np

from geoadapt_jax import gcc

__all__ = ["correspondence_details", "example_pairs"]


def correspondence_details(gcc_params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, gcc_cfg, others=None) -> dict:
    """The GCC's intermediate results for one pair: matched points, inlier probabilities, beta.

    others: with GCCConfig.context="anchor", (xyz [K, N, 3], feat [K, N, C], mask [K, N]) of a's
    other candidates, the context beta is computed in (required then).

    Returns numpy {"corr_a": [K, 3], "corr_b": [K, 3], "eigenvector": [K], "valid": [K], "beta": ()}.
    One jitted call per configuration (not an eager chain of small compilations).
    """
    import jax.numpy as jnp

    if gcc_cfg.context == "anchor" and others is None:
        raise ValueError("correspondence_details: GCCConfig.context='anchor' needs the anchor's other candidates")
    if gcc_cfg.context != "anchor":
        others = None
    arrays = [jnp.asarray(x) for x in (xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b)]
    others = None if others is None else tuple(jnp.asarray(x) for x in others)
    ca, cb, e, cm, beta = _details(gcc_params, *arrays, others, gcc_cfg)
    return {"corr_a": np.asarray(ca), "corr_b": np.asarray(cb), "eigenvector": np.asarray(e),
            "valid": np.asarray(cm), "beta": float(beta)}


@functools.partial(jax.jit, static_argnums=(8,))
def _details(gcc_params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, others, gcc_cfg):
    import jax.numpy as jnp

    c = gcc.pair_correspondences(xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, gcc_cfg)
    # The clouds indexed by the chain's rows (its xyz_a / xyz_b hold 0 in empty slots).
    ca, cb, e, cm = xyz_a[c.rows_a], xyz_b[c.rows_b], c.eigenvector, c.mask
    if others is not None:
        cands = {"xyz": jnp.concatenate([xyz_b[None], others[0]]),
                 "feat": jnp.concatenate([feat_b[None], others[1]]),
                 "mask": jnp.concatenate([mask_b[None], others[2]])}
        anchor = {"xyz": xyz_a[None], "feat": feat_a[None], "mask": mask_a[None]}
        beta = gcc.score_candidate_sets(gcc_params, anchor, {k: v[None] for k, v in cands.items()}, gcc_cfg)[0, 0]
    else:
        beta = gcc.pair_likelihood(gcc_params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, gcc_cfg)
    return ca, cb, e / jnp.maximum(jnp.max(e), 1e-12), cm, beta


def example_pairs(emb, proto, gcc_params, gcc_cfg, k: int = 50) -> dict:
    """One positive and one negative target pair (across runs, or far apart in time for one run)
    with their correspondences and inlier probabilities, for the report's GCC figure.

    Args:
      emb: {"global" [R, D], "xyz" [R, N, 3], "local" [R, N, C], "mask" [R, N]} of the protocol's rows.
      proto: the evaluation protocol (``eval.analysis.EvalProtocol``): its ``positions`` [R, 3]
        and ``separated(i, j)``.
      k: context size for context="anchor".

    Returns:
      {title: {"xyz_a", "xyz_b", "corr_a", "corr_b", "inlier"}} (``report.plot_correspondences``).
    """
    pos = proto.positions
    rng = np.random.default_rng(0)
    probe = rng.choice(len(pos), size=min(len(pos), 400), replace=False)
    d = np.linalg.norm(pos[probe, None, :2] - pos[None, :, :2], axis=-1)
    apart = proto.separated(probe[:, None], np.arange(len(pos))[None, :])
    out = {}
    for title, ok in (("positive pair", (d <= 1.5) & apart), ("negative pair", (d >= 50.0) & apart)):
        cand = np.argwhere(ok)
        if not len(cand):
            continue
        i, b = cand[len(cand) // 2]
        a = probe[i]
        others = None
        if gcc_cfg.context == "anchor":
            # The pair's context: the anchor's nearest clouds by descriptor, as in pseudo-labelling.
            d_glob = np.linalg.norm(emb["global"] - emb["global"][a], axis=1)
            d_glob[[a, b]] = np.inf
            near = np.argsort(d_glob, kind="stable")[: max(min(k, len(d_glob) - 2) - 1, 0)]
            others = (emb["xyz"][near], emb["local"][near], emb["mask"][near])
        info = correspondence_details(gcc_params, emb["xyz"][a], emb["local"][a], emb["mask"][a],
                                      emb["xyz"][b], emb["local"][b], emb["mask"][b], gcc_cfg, others)
        dist = float(np.linalg.norm(pos[a, :2] - pos[b, :2]))
        out[f"{title} ({dist:.1f} m apart, beta {info['beta']:.2f})"] = {
            "xyz_a": emb["xyz"][a][emb["mask"][a]], "xyz_b": emb["xyz"][b][emb["mask"][b]],
            "corr_a": info["corr_a"][info["valid"]], "corr_b": info["corr_b"][info["valid"]],
            "inlier": info["eigenvector"][info["valid"]],
        }
    return out
