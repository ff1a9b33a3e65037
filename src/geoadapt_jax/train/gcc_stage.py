"""GCC training on the labelled source, encoder frozen (paper: 5 epochs, lr 0.01, cosine).

Because the encoder is frozen, everything before the MLP (local features, matching, M, its
leading eigenvector, the sorted and scaled profile) is a fixed function of each pair of clouds.
So the stage
  1. mines balanced positive (<= 3 m) and negative (> 20 m) pairs from the source poses,
  2. preprocesses and embeds every cloud it needs once (`models.embed(...)["local"]`),
  3. computes every pair's profile once (`gcc.pair_profiles`, chunked),
  4. trains only the MLP on those profiles with binary cross-entropy from logits,
which is exactly equivalent to training end to end and makes the epochs nearly free.

With GCCConfig.context = "anchor" the pairs are instead each anchor's top-K retrieved
candidates (K = `candidates`, by default the pseudo-labelling K), as the target's candidates
will be: positive within pos_radius, negative beyond `context_neg_radius` (3 m: a confident
positive must be a revisit, not merely an overlapping scan), the rest left out; the MLP reads
`gcc.context_features` of each anchor's candidate set.

Held-out pairs (anchors drawn aside before training) give the validation numbers in
workdir/gcc_val.json; the MLP state is checkpointed per epoch under workdir/checkpoints/gcc and
a rerun resumes from the newest checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from geoadapt_jax import atomic, faults, gcc, losses
from geoadapt_jax.train.checkpoint import CheckpointManager
from geoadapt_jax.train.metrics import MetricsWriter
from geoadapt_jax.train.config import DEFAULTS, preprocess_config_of, resolve, section
from geoadapt_jax.train.state import TrainState, create_train_state

__all__ = ["GCC_TRAIN_DEFAULTS", "gcc_config_of", "make_gcc_train_step", "pair_metrics", "run_gcc_training"]

# Training-loop fields of the config's "gcc" section; every other key must be a GCCConfig field.
GCC_TRAIN_DEFAULTS = DEFAULTS["gcc"]  # the one table of defaults is train.config.DEFAULTS


def gcc_config_of(config) -> tuple[gcc.GCCConfig, dict]:
    """(GCCConfig, training fields) from the config's "gcc" section (None: all defaults)."""
    sec = section(config, "gcc")
    d = {} if sec is None else dict(sec.to_dict() if hasattr(sec, "to_dict") else sec)
    model_keys = {f.name for f in dataclasses.fields(gcc.GCCConfig)} | gcc.classifier.TUNING_KEYS
    train = resolve(config, "gcc")
    return gcc.from_config({k: v for k, v in d.items() if k in model_keys}), train


def make_gcc_train_step(tx: optax.GradientTransformation, gcc_cfg: gcc.GCCConfig):
    """Jitted `step(state, profiles [B, K], labels [B], valid [B]) -> (state, loss)`; the state
    argument is donated."""

    def loss_fn(params, profiles, labels, valid):
        logits = gcc.gcc_logit(params, profiles, gcc_cfg)
        return losses.binary_cross_entropy(logits, labels, valid)

    def step(state: TrainState, profiles, labels, valid):
        loss, grads = jax.value_and_grad(loss_fn)(state.params, profiles, labels, valid)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), loss

    return jax.jit(step, donate_argnums=(0,))


def pair_metrics(beta: np.ndarray, labels: np.ndarray, alpha_pos: float = 0.95, alpha_neg: float = 0.2) -> dict:
    """Classification numbers of betas [P] against labels [P] (1 = positive pair).

    accuracy: at beta >= 0.5; precision / recall: of the pairs with beta >= alpha_pos (the
    pseudo-label positive rule); neg_precision: of the pairs with beta <= alpha_neg. Undefined
    ratios (nothing selected) are None.
    """
    beta = np.asarray(beta, np.float64)
    y = np.asarray(labels).astype(bool)
    sel_p, sel_n = beta >= alpha_pos, beta <= alpha_neg
    ratio = lambda a, b: (float(a) / float(b)) if b else None  # noqa: E731
    return {
        "pairs": int(y.size),
        "positives": int(y.sum()),
        "accuracy": ratio(np.sum((beta >= 0.5) == y), y.size),
        "precision": ratio(np.sum(sel_p & y), np.sum(sel_p)),
        "recall": ratio(np.sum(sel_p & y), np.sum(y)),
        "neg_precision": ratio(np.sum(sel_n & ~y), np.sum(sel_n)),
        "neg_recall": ratio(np.sum(sel_n & ~y), np.sum(~y)),
        "mean_beta_pos": float(beta[y].mean()) if y.any() else None,
        "mean_beta_neg": float(beta[~y].mean()) if (~y).any() else None,
    }


def _sample_pairs(labels, anchors, per_anchor, rng):
    """Balanced (anchor, partner, label) rows: per anchor up to `per_anchor` positives and as
    many negatives; anchors without both kinds are skipped."""
    rows = []
    for a in anchors:
        pos = labels.positives(int(a))
        if pos.size == 0 or labels.num_negatives()[int(a)] == 0:
            continue
        k = min(per_anchor, pos.size)
        for p in rng.choice(pos, size=k, replace=False):
            rows.append((a, int(p), 1))
        for _ in range(k):
            rows.append((a, labels.sample_negative(int(a), rng), 0))
    return np.asarray(rows, np.int64).reshape(-1, 3)


def _embed_clouds(model_params, model_cfg, dataset, indices, pre_cfg, batch, seed):
    """Preprocess and embed `indices` once -> (xyz [S,N,3], mask [S,N], local [S,N,F]) numpy."""
    from geoadapt_jax.embedding import embed_clouds

    e = embed_clouds(model_params, model_cfg, dataset, indices, pre_cfg, batch_size=batch, seed=seed)
    return e["xyz"], e["mask"], e["local"]


def _pair_calls(fn, xyz, mask, local, pairs, gcc_cfg, chunk, sets=False):
    """Outputs of jitted fn(batch_a, batch_b, gcc_cfg) over rows pairs [P, 2] (positions into the
    cloud arrays) in fixed-size calls (the last padded: one compiled shape), concatenated.
    sets=True: pairs is [A, 1 + K], an anchor and its K candidates per row, and batch_b is the
    candidates' [A, K, ...] (for `gcc.candidate_set_profiles`)."""
    outs = []
    for s in range(0, len(pairs), chunk):
        rows = pairs[s : s + chunk]
        n = len(rows)
        rows = np.concatenate([rows, np.repeat(rows[-1:], chunk - n, axis=0)])
        a, b = rows[:, 0], (rows[:, 1:] if sets else rows[:, 1])
        res = fn({"xyz": xyz[a], "feat": local[a], "mask": mask[a]},
                 {"xyz": xyz[b], "feat": local[b], "mask": mask[b]}, gcc_cfg)
        outs.append([np.asarray(r)[:n] for r in res])
    return [np.concatenate(parts) for parts in zip(*outs)] if outs else None


def _profiles(xyz, mask, local, pairs, gcc_cfg, chunk):
    """Profiles [P, K] of rows pairs [P, 2]."""
    out = _pair_calls(jax.jit(gcc.pair_profiles, static_argnums=(2,)), xyz, mask, local, pairs, gcc_cfg, chunk)
    return out[0] if out else np.zeros((0, gcc_cfg.num_corr), np.float32)


def _paired_rows(model_params, model_cfg, ds, labels, train_anchors, val_anchors, gcc_cfg, t, pre_cfg, rng, timings,
                 t0, name, n_anchors):
    """The paper's pairs: per anchor balanced positives and random negatives, and their profiles."""
    train_rows = _sample_pairs(labels, train_anchors, int(t["pairs_per_anchor"]), rng)
    val_rows = _sample_pairs(labels, val_anchors, int(t["pairs_per_anchor"]), rng)
    if len(train_rows) == 0:
        raise ValueError(
            f"run_gcc_training: no training pairs in {name!r} ({len(ds)} scans, "
            f"{n_anchors} anchors with a positive within {t['pos_radius']} m and a negative beyond {t['neg_radius']} m)"
        )

    needed = np.unique(np.concatenate([train_rows[:, :2].ravel(), val_rows[:, :2].ravel()]))
    xyz, mask, local = _embed_clouds(model_params, model_cfg, ds, needed, pre_cfg, int(t["embed_batch"]), t["seed"])
    where = {int(i): k for k, i in enumerate(needed)}
    to_local = lambda rows: np.vectorize(where.__getitem__, otypes=[np.int64])(rows[:, :2])  # noqa: E731
    timings["embed_s"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    chunk = int(t["profile_chunk"])
    train_prof = _profiles(xyz, mask, local, to_local(train_rows), gcc_cfg, chunk)
    val_prof = _profiles(xyz, mask, local, to_local(val_rows), gcc_cfg, chunk) if len(val_rows) else None
    timings["profiles_s"] = time.perf_counter() - t1

    return train_prof, val_prof, train_rows, val_rows


def _context_rows(model_params, model_cfg, ds, anchors, gcc_cfg, t, pre_cfg, k):
    """Anchor-context training rows: (features [A*K, W], labels [A*K], kept [A*K] bool); each
    anchor's K candidates are its nearest clouds by global descriptor (itself excluded)."""
    from geoadapt_jax import pseudo_labels as pl
    from geoadapt_jax.embedding import embed_clouds

    k = int(min(k, len(ds) - 1))
    if len(anchors) == 0 or k < 1:
        return np.zeros((0, gcc.input_width(gcc_cfg)), np.float32), np.zeros((0,), np.int64), np.zeros((0,), bool)
    glob = embed_clouds(model_params, model_cfg, ds, np.arange(len(ds)), pre_cfg, batch_size=int(t["embed_batch"]),
                        seed=int(t["seed"]), with_local=False, keep_clouds=False)["global"]
    idx, _ = pl.retrieve_topk(glob, k=k)
    cand = np.asarray(idx)[anchors]  # [A, K]
    needed = np.unique(np.concatenate([anchors, cand.ravel()]))
    xyz, mask, local = _embed_clouds(model_params, model_cfg, ds, needed, pre_cfg, int(t["embed_batch"]), t["seed"])
    where = np.full(len(ds), -1, np.int64)
    where[needed] = np.arange(needed.size)
    # Whole anchors per call (about profile_chunk pairs), so each anchor's share is done once.
    rows = np.concatenate([where[anchors][:, None], where[cand]], axis=1)  # [A, 1 + K]
    fn = jax.jit(gcc.candidate_set_profiles, static_argnums=(2,))
    prof, score = _pair_calls(fn, xyz, mask, local, rows, gcc_cfg, max(1, int(t["profile_chunk"]) // k), sets=True)
    feats = np.asarray(gcc.context_features(prof, score))
    pos = np.asarray(ds.positions(), np.float64)
    dist = np.linalg.norm(pos[np.repeat(anchors, k)] - pos[cand.ravel()], axis=-1)
    labels = (dist <= float(t["pos_radius"])).astype(np.int64)
    kept = (dist <= float(t["pos_radius"])) | (dist > float(t["context_neg_radius"]))
    return feats.reshape(len(anchors) * k, -1), labels, kept


def run_gcc_training(config, model_params, model_cfg, source_dataset, workdir: str, mesh=None):
    """Train the GCC's MLP on a labelled source with the encoder frozen; returns its params.

    Args:
      config: experiment ConfigDict; reads the "gcc" section (GCCConfig fields plus the
        `GCC_TRAIN_DEFAULTS` fields) and "preprocess" (as pre-training does).
      model_params, model_cfg: the pre-trained model (frozen; only its local features are used).
      source_dataset: data.ScanDataset with poses; its "train" split is used when present.
      workdir: checkpoints under workdir/checkpoints/gcc, validation in workdir/gcc_val.json,
        one line per epoch in workdir/metrics.jsonl.
      mesh: optional device mesh: the MLP state is replicated and each step's batch_pairs rows
        are split over its devices (batch_pairs must be a multiple of the device count).
    """
    gcc_cfg, t = gcc_config_of(config)
    pseudo = resolve(config, "pseudo")  # K of the candidate sets, and the thresholds reported
    if t["schedule"] not in ("cosine", "constant") or t["optimizer"] not in ("adam", "sgd"):
        raise ValueError(f"gcc: schedule must be cosine|constant and optimizer adam|sgd, got {t['schedule']!r}, {t['optimizer']!r}")
    from geoadapt_jax.data.mining import mine_pairs

    os.makedirs(workdir, exist_ok=True)
    timings = {}
    t0 = time.perf_counter()
    pre_cfg = preprocess_config_of(config, model_cfg, source_dataset.name)
    ds = source_dataset.subset("train") if "train" in source_dataset.splits else source_dataset
    labels = mine_pairs(ds.positions(), t["pos_radius"], t["neg_radius"], sequence=ds.sequence)
    rng = np.random.default_rng(t["seed"])
    anchors = labels.valid_anchors()
    rng.shuffle(anchors)
    if t["max_anchors"] is not None:
        anchors = anchors[: int(t["max_anchors"])]
    n_val = int(round(len(anchors) * float(t["val_fraction"])))
    val_anchors, train_anchors = anchors[:n_val], anchors[n_val:]
    if gcc_cfg.context == "anchor":
        k = t["candidates"]
        if k is None:
            k = int(pseudo["k"])
        x, y, keep = _context_rows(model_params, model_cfg, ds, anchors, gcc_cfg, t, pre_cfg, k)
        cut = n_val * (x.shape[0] // max(len(anchors), 1))  # rows of the validation anchors come first
        val_x, val_y, val_keep = x[:cut], y[:cut], keep[:cut]
        train_x, train_y, train_keep = x[cut:], y[cut:], keep[cut:]
        train_prof, val_prof = train_x[train_keep], (val_x[val_keep] if val_keep.any() else None)
        train_rows = np.zeros((int(train_keep.sum()), 3), np.int64)
        train_rows[:, 2] = train_y[train_keep]
        val_rows = np.zeros((int(val_keep.sum()), 3), np.int64)
        val_rows[:, 2] = val_y[val_keep]
        timings["features_s"] = time.perf_counter() - t0
        if len(train_rows) == 0 or not train_rows[:, 2].any():
            raise ValueError(
                f"run_gcc_training: no positive candidate among the top-{k} of {len(train_anchors)} anchors in "
                f"{source_dataset.name!r}; check the pre-trained model and pos_radius={t['pos_radius']}"
            )
    else:
        train_prof, val_prof, train_rows, val_rows = _paired_rows(
            model_params, model_cfg, ds, labels, train_anchors, val_anchors, gcc_cfg, t, pre_cfg, rng, timings, t0,
            source_dataset.name, len(anchors))

    bs = int(t["batch_pairs"])
    steps_per_epoch = -(-len(train_rows) // bs)
    total = steps_per_epoch * int(t["epochs"])
    lr = optax.cosine_decay_schedule(float(t["lr"]), max(total, 1)) if t["schedule"] == "cosine" else float(t["lr"])
    tx = optax.adam(lr) if t["optimizer"] == "adam" else optax.sgd(lr, momentum=0.9)
    key = jax.random.key(int(t["seed"]))
    state = create_train_state(gcc.init_gcc(jax.random.fold_in(key, 0), gcc_cfg), tx, jax.random.fold_in(key, 1))
    step_fn = make_gcc_train_step(tx, gcc_cfg)
    put = jnp.asarray
    if mesh is not None:
        from geoadapt_jax import distributed

        distributed.check_divisible(bs, mesh, "gcc.batch_pairs")
        put = lambda x: distributed.shard_batch(x, mesh)  # noqa: E731

    meta = {"stage": "gcc", "gcc": dataclasses.asdict(gcc_cfg), "train": t, "source": source_dataset.name}
    ckpt = CheckpointManager(os.path.join(workdir, "checkpoints", "gcc"), meta=meta, max_to_keep=int(t["keep_checkpoints"]))
    start_epoch = 0
    restored = ckpt.restore_latest(state)
    if restored is not None:
        state, extra = restored
        start_epoch = int(extra.get("epoch", -1)) + 1
    if mesh is not None:
        state = distributed.replicate(state, mesh)

    t2 = time.perf_counter()
    y_train = train_rows[:, 2].astype(np.float32)
    with MetricsWriter(os.path.join(workdir, "metrics.jsonl")) as log:
        for epoch in range(start_epoch, int(t["epochs"])):
            order = np.random.default_rng([int(t["seed"]), epoch]).permutation(len(train_rows))
            order = np.concatenate([order, np.zeros(steps_per_epoch * bs - len(order), np.int64)])
            valid = np.arange(steps_per_epoch * bs) < len(train_rows)
            epoch_loss = []
            for s in range(steps_per_epoch):
                sl = slice(s * bs, (s + 1) * bs)
                state, loss = step_fn(state, put(train_prof[order[sl]]), put(y_train[order[sl]]), put(valid[sl]))
                epoch_loss.append(float(loss))
            log.write(int(state.step), {"loss": float(np.mean(epoch_loss))}, stage="gcc", epoch=epoch)
            faults.point("train-epoch:gcc")
            ckpt.save(epoch, state, extra={"epoch": epoch})
    ckpt.close()
    timings["train_s"] = time.perf_counter() - t2

    params = state.params
    beta_of = jax.jit(lambda p, x: jax.nn.sigmoid(gcc.gcc_logit(p, x, gcc_cfg)))
    result = {
        "train": pair_metrics(np.asarray(beta_of(params, jnp.asarray(train_prof))), train_rows[:, 2], pseudo["alpha_pos"], pseudo["alpha_neg"]),
        "val": (pair_metrics(np.asarray(beta_of(params, jnp.asarray(val_prof))), val_rows[:, 2], pseudo["alpha_pos"], pseudo["alpha_neg"])
                if val_prof is not None else None),
        "alpha_pos": pseudo["alpha_pos"],
        "alpha_neg": pseudo["alpha_neg"],
        "candidates": int(k) if gcc_cfg.context == "anchor" else None,
        "gcc_config": dataclasses.asdict(gcc_cfg),
        "timings_s": timings,
    }
    atomic.write_json(os.path.join(workdir, "gcc_val.json"), result, indent=2, default=float)
    return params
