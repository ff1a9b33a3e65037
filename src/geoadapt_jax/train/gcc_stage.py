"""GCC training on the labelled source, encoder frozen (paper: 5 epochs, lr 0.01, cosine).

Because the encoder is frozen, everything before the MLP (local features, matching, M, its
leading eigenvector, the sorted and scaled profile) is a fixed function of each pair of clouds.
So the stage
  1. mines balanced positive (<= 3 m) and negative (> 20 m) pairs from the source poses,
  2. preprocesses and embeds every cloud it needs once (`models.embed(...)["local"]`),
  3. computes every pair's profile once (`gcc.batched.pair_profiles`, chunked),
  4. trains only the MLP on those profiles with binary cross-entropy from logits,
which is exactly equivalent to training end to end and makes the epochs nearly free.

With GCCConfig.context = "anchor" the pairs are instead each anchor's top-K retrieved
candidates (K = `candidates`, by default the pseudo-labelling K), as the target's candidates
will be: positive within pos_radius, negative beyond `context_neg_radius` (3 m: a confident
positive must be a revisit, not merely an overlapping scan), the rest left out; the MLP reads
`gcc.classifier.context_features` of each anchor's candidate set.

Held-out pairs (anchors drawn aside before training) give the validation numbers in
workdir/gcc_val.json. The MLP trains on the shared loop (train.loop.run_epochs) with its own
conventions: checkpoints under workdir/checkpoints/gcc numbered by epoch (`loop.EPOCH_NUMBERED`),
one metrics line an epoch (the mean loss); a rerun resumes from the newest checkpoint.

Config: `train.config.GCCStageConfig`, or an experiment config it is built from
(`train.config.gcc_stage_config`; the loop's defaults are `train.config.DEFAULTS["gcc"]`).
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from geoadapt_jax import atomic, gcc, host, losses
from geoadapt_jax.gcc import batched, classifier
from geoadapt_jax.train.config import DEFAULTS, check_preprocess, gcc_model_config_of, gcc_stage_config, resolve
from geoadapt_jax.train.loop import EPOCH_NUMBERED, run_epochs
from geoadapt_jax.train.state import TrainState, create_train_state

__all__ = ["GCC_TRAIN_DEFAULTS", "ProfileBatcher", "gcc_config_of", "make_gcc_train_step", "pair_metrics",
           "run_gcc_training"]

# Training-loop fields of the config's "gcc" section; every other key must be a GCCConfig field.
GCC_TRAIN_DEFAULTS = DEFAULTS["gcc"]  # the one table of defaults is train.config.DEFAULTS


def gcc_config_of(config) -> tuple[gcc.GCCConfig, dict]:
    """(GCCConfig, training fields as a dict) from the config's "gcc" section (None: all defaults)."""
    return gcc_model_config_of(config), resolve(config, "gcc")


def make_gcc_train_step(tx: optax.GradientTransformation, gcc_cfg: gcc.GCCConfig):
    """Jitted `step(state, profiles [B, K], labels [B], valid [B]) -> (state, loss)`; the state
    argument is donated."""

    def loss_fn(params, profiles, labels, valid):
        logits = classifier.gcc_logit(params, profiles, gcc_cfg)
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


# False-positive rates at which gcc_val.json lists the held-out operating points.
FPR_GRID = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1)


def calibrate_alpha_pos(beta: np.ndarray, labels: np.ndarray, fpr: float) -> dict:
    """The lowest beta threshold that at most ``fpr`` of the negative pairs reach.

    beta [P] and labels [P] (1 = positive) are held-out source pairs. With the negatives' betas
    sorted descending, n_neg * fpr of them (rounded down) may pass: the threshold is the next
    float32 above the first one that may not, so ``beta >= alpha_pos`` (the pseudo-label rule)
    selects at most that many. Returns {"alpha_pos_fpr", "alpha_pos", "fpr", "tpr"} (the rates
    the threshold reaches on these pairs). Raises ValueError without negatives.
    """
    beta = np.asarray(beta, np.float32)
    y = np.asarray(labels).astype(bool)
    neg = np.sort(beta[~y])[::-1]
    if neg.size == 0:
        raise ValueError("calibrate_alpha_pos: no held-out negative pairs to calibrate on")
    allowed = int(np.floor(float(fpr) * neg.size))
    alpha = float(np.nextafter(neg[allowed], np.float32(np.inf))) if allowed < neg.size else float(neg[-1])
    sel = beta >= np.float32(alpha)
    return {"alpha_pos_fpr": float(fpr), "alpha_pos": alpha, "fpr": float(np.mean(sel[~y])),
            "tpr": float(np.mean(sel[y])) if y.any() else None}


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
    candidates' [A, K, ...] (for `gcc.batched.candidate_set_profiles`)."""
    def call(_, rows):
        a, b = rows[:, 0], (rows[:, 1:] if sets else rows[:, 1])
        return tuple(fn({"xyz": xyz[a], "feat": local[a], "mask": mask[a]},
                        {"xyz": xyz[b], "feat": local[b], "mask": mask[b]}, gcc_cfg))

    out = host.map_chunks(call, (pairs,), chunk, pad="last")
    return None if out is None else list(out)


def _profiles(xyz, mask, local, pairs, gcc_cfg, chunk):
    """Profiles [P, K] of rows pairs [P, 2]."""
    out = _pair_calls(jax.jit(batched.pair_profiles, static_argnums=(2,)), xyz, mask, local, pairs, gcc_cfg, chunk)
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
        return np.zeros((0, classifier.input_width(gcc_cfg)), np.float32), np.zeros((0,), np.int64), np.zeros((0,), bool)
    # When the anchors and their candidates can cover the dataset (every anchor, the default),
    # one pass over every cloud gives both the descriptors to retrieve with and the local
    # features: a cloud's embedding depends neither on the batch it is in nor on with_local, so
    # this equals a descriptor pass followed by a local pass over the candidates, bit for bit
    # (tests/train/test_gcc_stage.py). With few anchors (max_anchors) only the candidates'
    # clouds are kept with their local features, as that second pass.
    anchors = np.asarray(anchors, np.int64)
    one_pass = len(anchors) * (k + 1) >= len(ds)
    e = embed_clouds(model_params, model_cfg, ds, np.arange(len(ds)), pre_cfg, batch_size=int(t["embed_batch"]),
                     seed=int(t["seed"]), with_local=one_pass, keep_clouds=one_pass)
    idx, _ = pl.retrieve_topk(e["global"], k=k)
    cand = np.asarray(idx)[anchors]  # [A, K]
    if one_pass:
        xyz, mask, local = e["xyz"], e["mask"], e["local"]
        where = np.arange(len(ds))
    else:
        needed = np.unique(np.concatenate([anchors, cand.ravel()]))
        xyz, mask, local = _embed_clouds(model_params, model_cfg, ds, needed, pre_cfg, int(t["embed_batch"]),
                                         t["seed"])
        where = np.full(len(ds), -1, np.int64)
        where[needed] = np.arange(needed.size)
    # Whole anchors per call (about profile_chunk pairs), so each anchor's share is done once.
    rows = np.concatenate([where[anchors][:, None], where[cand]], axis=1)  # [A, 1 + K]
    fn = jax.jit(batched.candidate_set_profiles, static_argnums=(2,))
    prof, score = _pair_calls(fn, xyz, mask, local, rows, gcc_cfg, max(1, int(t["profile_chunk"]) // k), sets=True)
    feats = np.asarray(classifier.context_features(prof, score))
    pos = np.asarray(ds.positions(), np.float64)
    dist = np.linalg.norm(pos[np.repeat(anchors, k)] - pos[cand.ravel()], axis=-1)
    labels = (dist <= float(t["pos_radius"])).astype(np.int64)
    kept = (dist <= float(t["pos_radius"])) | (dist > float(t["context_neg_radius"]))
    return feats.reshape(len(anchors) * k, -1), labels, kept


class ProfileBatcher:
    """Batches of training rows for `loop.run_epochs`: epoch e visits the rows in the order of
    default_rng([seed, e]), padded to whole batches of `batch_pairs` (padding rows invalid).

    profiles: [P, W] float32 inputs of the MLP; labels: [P] float32 (1 = positive).
    epoch(e) yields {"profiles" [B, W], "labels" [B], "valid" [B] bool} numpy batches.
    """

    def __init__(self, profiles, labels, batch_pairs: int, seed: int):
        self.profiles, self.labels = profiles, labels
        self.batch_pairs, self.seed = int(batch_pairs), int(seed)

    def __len__(self) -> int:
        return -(-len(self.labels) // self.batch_pairs)

    def epoch(self, epoch: int):
        n, bs, steps = len(self.labels), self.batch_pairs, len(self)
        order = np.random.default_rng([self.seed, epoch]).permutation(n)
        order = np.concatenate([order, np.zeros(steps * bs - len(order), np.int64)])
        valid = np.arange(steps * bs) < n
        for s in range(steps):
            sl = slice(s * bs, (s + 1) * bs)
            yield {"profiles": self.profiles[order[sl]], "labels": self.labels[order[sl]], "valid": valid[sl]}


def _training_rows(cfg, model_params, model_cfg, source_dataset, pre_cfg, timings, t0):
    """(train_prof, val_prof, train_rows, val_rows, k): the MLP's inputs and (.., .., label) rows
    of the training and held-out anchors; k: candidates per anchor (context "anchor"), else None."""
    from geoadapt_jax.data.mining import mine_pairs

    t, gcc_cfg = dataclasses.asdict(cfg.train), cfg.gcc
    ds = source_dataset.subset("train") if "train" in source_dataset.splits else source_dataset
    labels = mine_pairs(ds.positions(), t["pos_radius"], t["neg_radius"], sequence=ds.sequence)
    rng = np.random.default_rng(t["seed"])
    anchors = labels.valid_anchors()
    rng.shuffle(anchors)
    if t["max_anchors"] is not None:
        anchors = anchors[: int(t["max_anchors"])]
    n_val = int(round(len(anchors) * float(t["val_fraction"])))
    val_anchors, train_anchors = anchors[:n_val], anchors[n_val:]
    if gcc_cfg.context != "anchor":
        return (*_paired_rows(model_params, model_cfg, ds, labels, train_anchors, val_anchors, gcc_cfg, t, pre_cfg,
                              rng, timings, t0, source_dataset.name, len(anchors)), None)
    k = t["candidates"]
    if k is None:
        k = int(cfg.pseudo.k)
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
    return train_prof, val_prof, train_rows, val_rows, k


def gcc_optimizer(t, steps_per_epoch: int) -> optax.GradientTransformation:
    """Adam or SGD (momentum 0.9) at lr, cosine-decayed over the run's steps or constant."""
    total = steps_per_epoch * int(t.epochs)
    lr = optax.cosine_decay_schedule(float(t.lr), max(total, 1)) if t.schedule == "cosine" else float(t.lr)
    return optax.adam(lr) if t.optimizer == "adam" else optax.sgd(lr, momentum=0.9)


def run_gcc_training(config, model_params, model_cfg, source_dataset, workdir: str, mesh=None):
    """Train the GCC's MLP on a labelled source with the encoder frozen; returns its params.

    Args:
      config: a train.config.GCCStageConfig, or an experiment config (a view of one) it is built
        from: the "gcc" section (GCCConfig fields plus the `GCC_TRAIN_DEFAULTS` fields), "pseudo"
        (K of the candidate sets, the reported thresholds) and "preprocess" (as pre-training).
      model_params, model_cfg: the pre-trained model (frozen; only its local features are used).
      source_dataset: data.ScanDataset with poses; its "train" split is used when present.
      workdir: checkpoints under workdir/checkpoints/gcc, validation in workdir/gcc_val.json,
        one line per epoch in workdir/metrics.jsonl.
      mesh: optional device mesh: the MLP state is replicated and each step's batch_pairs rows
        are split over its devices (batch_pairs must be a multiple of the device count).
    """
    from geoadapt_jax.data.preprocess import PreprocessConfig

    cfg = gcc_stage_config(config)
    t, gcc_cfg, pseudo = cfg.train, cfg.gcc, cfg.pseudo
    os.makedirs(workdir, exist_ok=True)
    timings = {}
    t0 = time.perf_counter()
    pre_cfg = check_preprocess(cfg.preprocess or PreprocessConfig.for_dataset(source_dataset.name), model_cfg)
    train_prof, val_prof, train_rows, val_rows, k = _training_rows(cfg, model_params, model_cfg, source_dataset,
                                                                   pre_cfg, timings, t0)

    batcher = ProfileBatcher(train_prof, train_rows[:, 2].astype(np.float32), t.batch_pairs, t.seed)
    tx = gcc_optimizer(t, len(batcher))
    key = jax.random.key(int(t.seed))
    state = create_train_state(gcc.init_gcc(jax.random.fold_in(key, 0), gcc_cfg), tx, jax.random.fold_in(key, 1))
    step_fn = make_gcc_train_step(tx, gcc_cfg)

    def train_step(state, b):
        state, loss = step_fn(state, b["profiles"], b["labels"], b["valid"])
        return state, {"loss": loss}

    to_device = lambda b: {k_: jnp.asarray(v) for k_, v in b.items()}  # noqa: E731
    if mesh is not None:
        from geoadapt_jax import distributed

        distributed.check_divisible(int(t.batch_pairs), mesh, "gcc.batch_pairs")
        to_device = dict  # run_epochs splits the numpy batch over the mesh

    meta = {"stage": "gcc", "gcc": dataclasses.asdict(gcc_cfg), "train": dataclasses.asdict(t),
            "source": source_dataset.name}
    t2 = time.perf_counter()
    state = run_epochs(
        name="gcc", workdir=workdir, state=state, train_step=train_step, batcher=batcher, epochs=int(t.epochs),
        steps_per_epoch=len(batcher), clouds_per_step=int(t.batch_pairs), meta=meta, keep=int(t.keep_checkpoints),
        log_every=max(1, len(batcher)), to_device=to_device, mesh=mesh, scheme=EPOCH_NUMBERED, log="epochs",
    )
    timings["train_s"] = time.perf_counter() - t2
    result = _validation(state.params, gcc_cfg, pseudo, train_prof, val_prof, train_rows, val_rows, k, timings)
    atomic.write_json(os.path.join(workdir, "gcc_val.json"), result, indent=2, default=float)
    return state.params


def _validation(params, gcc_cfg, pseudo, train_prof, val_prof, train_rows, val_rows, k, timings) -> dict:
    """gcc_val.json: pair_metrics of the trained MLP on the training and held-out rows, the
    held-out operating points over FPR_GRID and, with pseudo.alpha_pos_fpr, the calibrated
    alpha_pos (pairs reported at that threshold)."""
    beta_of = jax.jit(lambda p, x: jax.nn.sigmoid(classifier.gcc_logit(p, x, gcc_cfg)))
    train_beta = np.asarray(beta_of(params, jnp.asarray(train_prof)))
    val_beta = np.asarray(beta_of(params, jnp.asarray(val_prof))) if val_prof is not None else None
    has_neg = val_beta is not None and not val_rows[:, 2].astype(bool).all()
    calibrated = None
    alpha_pos = pseudo.alpha_pos
    if pseudo.alpha_pos_fpr is not None:
        if not has_neg:
            raise ValueError("gcc stage: pseudo.alpha_pos_fpr calibrates alpha_pos on held-out source negative "
                             "pairs, but this run holds none out (raise gcc.val_fraction or gcc.max_anchors)")
        calibrated = calibrate_alpha_pos(val_beta, val_rows[:, 2], float(pseudo.alpha_pos_fpr))
        alpha_pos = calibrated["alpha_pos"]
    return {
        "train": pair_metrics(train_beta, train_rows[:, 2], alpha_pos, pseudo.alpha_neg),
        "val": (pair_metrics(val_beta, val_rows[:, 2], alpha_pos, pseudo.alpha_neg) if val_beta is not None else None),
        "operating_points": ([calibrate_alpha_pos(val_beta, val_rows[:, 2], f) for f in FPR_GRID] if has_neg
                             else None),
        "calibrated": calibrated,
        "alpha_pos": alpha_pos,
        "alpha_neg": pseudo.alpha_neg,
        "candidates": int(k) if gcc_cfg.context == "anchor" else None,
        "gcc_config": dataclasses.asdict(gcc_cfg),
        "timings_s": timings,
    }
