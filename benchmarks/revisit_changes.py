"""ScanContext (and a trained model) on the simulated forest target as the changes between runs are switched on.

For each setting of `revisit_changes` ("v1": none; each group alone; "realistic": all) this
generates the forest VLP-16 world (seed 0) into a temporary folder, loads it with
`load_synthetic`, takes the evaluation protocol the pipeline's evaluate stage uses on the
demo's config (inter-sequence over every ordered pair of runs, 3 m; `pipeline.eval_protocol`)
and evaluates ScanContext on the raw clouds as that stage does (`eval.scancontext`, max range
from the config). With ``--checkpoint B`` (a bundle or a workdir, `checkpoints.load_bundle`) it
also evaluates B's model as the evaluate stage evaluates "source only" and "source only + SGV"
(the target's preprocessing of the config, SGV re-ranking of the eval section) on each setting,
so the table says which change moves which method by how much. The "vehicles" group adds
nothing to the forest (it changes the urban and campus worlds), so it is measured on the urban
HDL-64E world only when asked (--urban).

  .venv/bin/python -m benchmarks.revisit_changes                       # demo size, 4 x 500 scans
  .venv/bin/python -m benchmarks.revisit_changes --scans-per-run 250 --settings v1,realistic
  .venv/bin/python -m benchmarks.revisit_changes --checkpoint workdir/demo/bundles/gcc   # + the pre-trained model
  .venv/bin/python -m benchmarks.revisit_changes --write     # into benchmarks/results/revisit_changes.md
  .venv/bin/python -m benchmarks.revisit_changes --smoke     # 2 runs x 12 scans, v1 only (checks it runs)

Prints a markdown table (and records it with --write). Several minutes per setting at demo size
on a 2-core CPU (generation is most of it).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile
import time

import numpy as np

from benchmarks import harness
from experiments.synthetic_urban_to_forest import get_config
from geoadapt_jax import eval as ev
from geoadapt_jax.data import load_synthetic
from geoadapt_jax.data.synthetic import REVISIT_GROUPS, generate_dataset
from geoadapt_jax import pipeline
from geoadapt_jax.checkpoints import load_bundle
from geoadapt_jax.embedding import embed_clouds
from geoadapt_jax.eval.analysis import evaluate_method, sgv_rank_fns
from geoadapt_jax.pipeline import eval_protocol
from geoadapt_jax.train.config import resolve, typed_section

SETTINGS = ("v1",) + tuple(g for g in REVISIT_GROUPS if g != "vehicles") + ("realistic",)


def scancontext_recall(root: pathlib.Path, config) -> dict:
    """ScanContext on a written dataset, as the evaluate stage computes it: {"R@1", "R@5", "R@1%", ...}."""
    target = load_synthetic(root)
    proto = eval_protocol(target, config)
    sc = ev.scancontext
    cfg = sc.ScanContextConfig(max_range=float(resolve(config, "eval")["scancontext_max_range"]))
    desc = sc.describe_many([target.load(int(i))[:, :3] for i in proto.rows], cfg)

    def rank(q_rows, db_rows, depth):
        m = sc.retrieve(desc[q_rows], desc[db_rows], cfg, num_candidates=max(depth, cfg.num_candidates))
        return np.asarray(m.idx)[:, :depth]

    r = ev.evaluate_inter_sequence(desc.reshape(len(desc), -1), proto.positions, proto.run_ids, proto.query,
                                   radius=proto.radius, rank_fn=rank)
    pairs = [v["R@1"] for v in r["pairs"].values()]
    return {"R@1": float(r["R@1"]), "R@5": float(r["R@5"]), "R@1%": float(r["R@1%"]),
            "pair_min": float(np.min(pairs)), "pair_max": float(np.max(pairs)), "queries": int(proto.query.sum())}


def model_recall(root: pathlib.Path, config, bundle) -> dict:
    """A bundle's model on a written dataset as the evaluate stage computes "source only" and
    "source only + SGV": {"model": {"R@1", ...}, "model_sgv": {...}}."""
    target = load_synthetic(root)
    proto = eval_protocol(target, config)
    model_cfg, pre, gcc_cfg = pipeline.model_configs(config)
    if model_cfg != bundle.model_cfg:
        raise ValueError(f"--checkpoint {bundle.path}: its model is not the one of the config it is evaluated under "
                         f"(pass --variant of the config it was trained with)")
    e = typed_section(config, "eval")
    emb = embed_clouds(bundle.params, model_cfg, target, proto.rows, pre["target"], batch_size=int(config.embed_batch),
                       seed=int(config.seed), with_local=True, keep_clouds=True)
    sgv = dict(k=int(e.sgv_top_k), d_thr=float(gcc_cfg.d_thr), num_iters=int(e.sgv_num_iters),
               num_corr=int(gcc_cfg.num_corr), normalize=e.sgv_normalize)
    inter, intra = sgv_rank_fns(emb["global"], emb, sgv, [])
    return {"model": evaluate_method(proto, emb["global"]),
            "model_sgv": evaluate_method(proto, emb["global"], inter_rank=inter, intra_rank=intra)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated revisit_changes settings")
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--scans-per-run", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--urban", action="store_true", help="also the urban HDL-64E world (v1, vehicles, realistic)")
    ap.add_argument("--keep", default=None, help="generate into this folder (kept) instead of a temporary one")
    ap.add_argument("--checkpoint", default=None,
                    help="also evaluate this bundle's model (a bundle or workdir), as source only and + SGV")
    ap.add_argument("--variant", default="", help="variant of experiments/synthetic_urban_to_forest.py (e.g. smoke)")
    harness.add_write_flag(ap)
    ap.add_argument("--smoke", action="store_true", help="2 runs x 12 scans, v1 only (checks that it runs)")
    a = ap.parse_args(argv)
    cmd = harness.command("benchmarks.revisit_changes", argv)
    if a.smoke:
        a.runs, a.scans_per_run, a.settings, a.urban = 2, 12, "v1", False
    config = get_config(a.variant)
    bundle = load_bundle(a.checkpoint) if a.checkpoint else None
    cases = [("forest", "vlp16", s) for s in a.settings.split(",") if s]
    if a.urban:
        cases += [("urban", "hdl64", s) for s in ("v1", "vehicles", "realistic")]
    rows = []
    with tempfile.TemporaryDirectory(prefix="revisits_") as tmp:
        base = pathlib.Path(a.keep or tmp)
        for world, sensor, spec in cases:
            t0 = time.perf_counter()
            root = generate_dataset(world, sensor, a.runs, a.scans_per_run, a.seed, base / f"{world}_{spec}",
                                    revisit_changes=spec, progress=False)
            t1 = time.perf_counter()
            r = scancontext_recall(root, config)
            if bundle is not None and world == "forest":
                r.update(model_recall(root, config, bundle))
            t2 = time.perf_counter()
            rows.append((world, sensor, spec, r))
            learned = (f"  model R@1 {r['model']['R@1']:6.2f}  + SGV {r['model_sgv']['R@1']:6.2f}" if "model" in r else "")
            print(f"{world} {sensor} {spec:10s} R@1 {r['R@1']:6.2f}  R@5 {r['R@5']:6.2f}  R@1% {r['R@1%']:6.2f}  "
                  f"pairs {r['pair_min']:.1f}-{r['pair_max']:.1f}{learned}  ({t1 - t0:.0f} s generate, "
                  f"{t2 - t1:.0f} s eval)", flush=True)
    lines = [f"ScanContext, inter-sequence protocol at 3 m over the {a.runs * (a.runs - 1)} ordered run pairs, "
             f"{a.runs} runs x {a.scans_per_run} scans, seed {a.seed}:", "",
             "| world | sensor | revisit_changes | R@1 | R@5 | R@1% | R@1 range over pairs | queries |"
             + (" model R@1 | model R@5 | model + SGV R@1 |" if bundle is not None else ""),
             "|---|---|---|---:|---:|---:|---|---:|" + ("---:|---:|---:|" if bundle is not None else "")]
    for world, sensor, spec, r in rows:
        lines.append(f"| {world} | {sensor} | {spec} | {r['R@1']:.2f} | {r['R@5']:.2f} | {r['R@1%']:.2f} | "
                     f"{r['pair_min']:.1f}-{r['pair_max']:.1f} | {r['queries']} |"
                     + ((f" {r['model']['R@1']:.2f} | {r['model']['R@5']:.2f} | {r['model_sgv']['R@1']:.2f} |"
                         if "model" in r else " - | - | - |") if bundle is not None else ""))
    if bundle is not None:
        lines += ["", f"model: {bundle.path}, evaluated as source only and source only + SGV."]
    table = "\n".join(lines)
    print(table)
    if a.write:
        harness.write_table("revisit_changes", "revisit_changes", table, cmd)
    return 0


if __name__ == "__main__":
    sys.exit(main())
