"""What each pseudo-labelling speed option does to the demo's labels, and what it saves.

Reads a finished demo workdir (`make demo`: `workdir/demo`; only read, never written): the
pre-trained encoder and the GCC of its params/, and its pseudo_labels.npz. Embeds the target's
1,500 unlabelled clouds as the pseudo_label stage does (same preprocessing seed), checks that
the default route reproduces the workdir's labels, then labels them again with each option and
reports, against the workdir's labels and the target ground truth (read only here, as the
report does): the anchors kept, positives and negatives, how many of the workdir's positive
and negative pairs each keeps, positive precision within 3 m, negative precision beyond 20 m,
and the GCC scoring time of each option against the default, interleaved in this one process
(best of `--repeats` on a sample of `--time-anchors` anchors).

Options (`pseudo_labels.score_candidates` arguments or GCCConfig fields):
  * match_points M: each anchor's rows matched against only the first M of a candidate's points;
  * num_iters I: I power-iteration steps instead of the GCC's 10 (the GCC was trained with 10).

    .venv/bin/python benchmarks/pseudo_label_options.py --workdir workdir/demo \
        [--options match512,match256,iters5] [--time-anchors 100] [--repeats 3] [--out FILE]

Also prints the share of candidate pairs whose reverse pair is a candidate too (what scoring
each unordered pair once could save at most).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
OPTIONS = {"default": {}, "match512": {"match_points": 512}, "match256": {"match_points": 256},
           "iters5": {"num_iters": 5}, "iters7": {"num_iters": 7}}


def _load(workdir: pathlib.Path):
    """(config, target train subset, model params, model cfg, GCC params, GCC cfg, preprocess cfg)."""
    import json

    import ml_collections

    sys.path.insert(0, str(ROOT))
    from geoadapt_jax import pipeline

    config = ml_collections.ConfigDict(json.loads((workdir / "config.json").read_text()))
    model_cfg, pre, gcc_cfg = pipeline._configs(config)
    # Read the simulated target where the demo generated it; never regenerate it from here.
    sec = config.target
    root = sec.root if sec.get("generate") is None else os.path.join(sec.root, f"{sec.generate.world}_{sec.generate.sensor}")
    target = pipeline._loader(sec.kind)(root, **dict(sec.get("args") or {})).subset("train")
    model = pipeline.load_params(workdir / "params" / "pretrain.msgpack")
    gparams = pipeline.load_params(workdir / "params" / "gcc.msgpack")
    return config, target, model, model_cfg, gparams, gcc_cfg, pre["target"]


def _label(emb, gparams, gcc_cfg, k, p, option, anchors=None):
    from geoadapt_jax import pseudo_labels as pl

    kw = dict(OPTIONS[option])
    cfg = dataclasses.replace(gcc_cfg, num_iters=kw.pop("num_iters")) if "num_iters" in kw else gcc_cfg
    idx, _ = pl.retrieve_topk(emb["global"], k=k)
    rows = np.arange(idx.shape[0]) if anchors is None else anchors
    t0 = time.perf_counter()
    beta = pl.score_candidates(gparams, cfg, emb["xyz"], emb["local"], emb["mask"], idx[rows], chunk=int(p["pair_chunk"]),
                               progress=False, anchors=rows, **kw)
    dt = time.perf_counter() - t0
    return pl.label_pairs(idx[rows], beta, float(p["alpha_pos"]), float(p["alpha_neg"]), ids=np.arange(idx.shape[0])), dt


def _pairs(labels, which):
    m = getattr(labels, which) & ~labels.excluded[:, None]
    r, c = np.nonzero(m)
    return set(zip(labels.anchors[r].tolist(), labels.candidates[r, c].tolist()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", default="workdir/demo")
    ap.add_argument("--options", default="match512,match256,iters5")
    ap.add_argument("--time-anchors", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from geoadapt_jax import pseudo_labels as pl
    from geoadapt_jax.embedding import embed_clouds
    from geoadapt_jax.train.config import resolve

    workdir = pathlib.Path(args.workdir)
    config, target, model, model_cfg, gparams, gcc_cfg, pre = _load(workdir)
    p = resolve(config, "pseudo")
    k = int(p["k"])
    view = target.without_poses()
    emb = embed_clouds(model, model_cfg, view, np.arange(len(view)), pre, batch_size=int(config.embed_batch),
                       seed=int(config.seed))
    ref = pl.PseudoLabels.load(workdir / "pseudo_labels.npz")
    positions = target.positions()
    options = ["default"] + [o for o in args.options.split(",") if o]
    for o in options:
        if o not in OPTIONS:
            raise SystemExit(f"pseudo_label_options: unknown option {o!r}; expected some of {sorted(OPTIONS)}")
    ref_pos, ref_neg = _pairs(ref, "positive"), _pairs(ref, "negative")
    cand = set(zip(np.repeat(ref.anchors, k).tolist(), ref.candidates.reshape(-1).tolist()))
    mutual = np.mean([(b, a) in cand for a, b in cand])
    rows = []
    for o in options:
        lab, _ = _label(emb, gparams, gcc_cfg, k, p, o)
        st = pl.statistics(lab, positions)
        pos, neg = _pairs(lab, "positive"), _pairs(lab, "negative")
        rows.append({"option": o, **st, "same_betas": bool(np.array_equal(lab.betas, ref.betas)),
                     "pos_kept": len(pos & ref_pos) / max(len(ref_pos), 1),
                     "neg_kept": len(neg & ref_neg) / max(len(ref_neg), 1),
                     "max_beta_diff": float(np.abs(lab.betas - ref.betas).max())})
    # Timing: the options interleaved on one sample of anchors, best of repeats.
    sample = np.linspace(0, len(view) - 1, min(args.time_anchors, len(view))).astype(np.int64)
    best = dict.fromkeys(options, float("inf"))
    for o in options:  # compile each option's call shape
        _label(emb, gparams, gcc_cfg, k, p, o, anchors=sample[:8])
    for _ in range(args.repeats):
        for o in options:
            best[o] = min(best[o], _label(emb, gparams, gcc_cfg, k, p, o, anchors=sample)[1])
    lines = ["| option | anchors kept | positives | negatives | workdir's positives kept | workdir's negatives kept | "
             "positive precision (3 m) | negative precision (20 m) | max beta change | GCC pairs/s | vs default |",
             "|" + "---|" * 11]
    for r in rows:
        rate = sample.size * k / best[r["option"]]
        lines.append(f"| {r['option']} | {r['anchors']} | {r['positives']} | {r['negatives']} | {100 * r['pos_kept']:.1f}% | "
                     f"{100 * r['neg_kept']:.1f}% | {100 * (r['positive_precision'] or 0):.1f}% | "
                     f"{100 * (r['negative_precision'] or 0):.1f}% | {r['max_beta_diff']:.2e} | {rate:,.0f} | "
                     f"{best['default'] / best[r['option']]:.2f}x |")
    text = "\n".join(lines) + (f"\n\nDefault route reproduces the workdir's betas exactly: {rows[0]['same_betas']} "
                               f"(max difference {rows[0]['max_beta_diff']:.1e}). Candidate pairs whose reverse is a "
                               f"candidate too: {100 * mutual:.1f}%.")
    print(text)
    if args.out:
        from geoadapt_jax import atomic

        atomic.write_text(args.out, text + "\n")
    return rows


if __name__ == "__main__":
    main()
