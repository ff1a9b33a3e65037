"""Embedding whole splits: preprocess every cloud once and run the model over fixed-size batches.

One compiled forward pass per (model config, batch size): the last partial batch is padded with
empty clouds and its filler rows dropped on the host.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from geoadapt_jax import faults


def embed_clouds(params, model_cfg, dataset, indices, preprocess_cfg, *, batch_size: int = 16, seed: int = 0,
                 with_local: bool = True, keep_clouds: bool = True, desc: str | None = None) -> dict:
    """Global (and local) features of ``dataset`` scans ``indices``.

    Args:
      params, model_cfg: the model (``models.embed``).
      dataset: ``data.ScanDataset`` or ``data.UnlabeledView``.
      indices: [S] dataset indices, in the order wanted.
      preprocess_cfg: ``data.PreprocessConfig``; cloud i is preprocessed with ``fold_in(key(seed), i)``.
      with_local: also return the dense local features.
      keep_clouds: also return the preprocessed clouds (needed by the GCC).
      desc: progress-bar label (None: no bar).

    Returns:
      {"global": [S, D] float32, and when asked "local": [S, N, F] float32, "xyz": [S, N, 3]
       float32, "mask": [S, N] bool}.
    """
    from geoadapt_jax.data.batching import Prefetcher, iterate_clouds
    from geoadapt_jax.models import embed

    idx = np.asarray(indices, np.int64).reshape(-1)
    out = {"global": [], "local": [], "xyz": [], "mask": []}
    steps = -(-idx.size // batch_size)
    bar = tqdm(total=idx.size, desc=desc, unit="cloud", disable=desc is None, leave=False)
    with Prefetcher(iterate_clouds(dataset, idx, preprocess_cfg, batch_size, seed=seed), depth=2) as batches:
        for _, b in zip(range(steps), batches):
            res = embed(params, model_cfg, jnp.asarray(b["xyz"]), jnp.asarray(b["mask"]), with_local=with_local)
            keep = np.asarray(b["valid"])
            out["global"].append(np.asarray(res["global"])[keep])
            if with_local:
                out["local"].append(np.asarray(res["local"])[keep])
            if keep_clouds:
                out["xyz"].append(np.asarray(b["xyz"])[keep])
                out["mask"].append(np.asarray(b["mask"])[keep])
            bar.update(int(keep.sum()))
            faults.point("embed:batch")
    bar.close()
    result = {}
    for k, v in out.items():
        if v:
            result[k] = np.concatenate(v)
    if "global" not in result:
        result["global"] = np.zeros((0, model_cfg.global_dim), np.float32)
    return result
