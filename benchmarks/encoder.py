"""Encoder study: R@1 against minutes of training on this CPU, one lever of the model or its
schedule at a time, on a real or simulated target.

  .venv/bin/python -m benchmarks.encoder study --target kitti_bev:05 --levers base,adapt_x10,netvlad
  .venv/bin/python -m benchmarks.encoder study --target kitti_bev:05 --root /tmp/encoder --write
  .venv/bin/python -m benchmarks.encoder study --target forest --with-adapt   # GeoAdapt per lever too
  .venv/bin/python -m benchmarks.encoder study --smoke         # the :smoke config, two levers (checks that it runs)

Each lever is a set of `--config.` overrides of the target's experiment config (LEVERS). For
each, the pipeline itself (`python -m experiments.run`, one subprocess) pre-trains on the
simulated source and re-trains on the target with its ground truth (`--stages=supervised`:
the supervised bound of the README's tables, the stage that says what the encoder can learn
on the target at all); a lever that changes neither the model nor pre-training reuses the
pre-trained model of the lever it builds on ("base", or "multiscale" for the combinations;
its bundle and stage marker are copied, so that stage is not run again, and the lever it
builds on runs first even when not asked for). The bundles the stages wrote are then
evaluated here as the evaluate stage evaluates them (the target's protocol, `eval.analysis.evaluate_method`): "source only" (the
pre-trained model) and "supervised". With ``--with-adapt`` each lever also runs the GCC,
pseudo-labelling and GeoAdapt stages (`--stages=gcc,pseudo_label,adapt,supervised`) and the
table gains GeoAdapt's R@1 and those stages' minutes: what the lever is worth to the method, not
only to the encoder. Training minutes are the stages' own wall-clock seconds from their markers
(`stages/<stage>.json`), on this machine's cores; a reused pre-training counts with its own
minutes.

Targets: ``kitti_bev:05`` / ``kitti_bev:02`` (experiments/synthetic_urban_to_kitti_bev.py
``:05,short`` / ``:02,short``, with the version-1 simulated source as in the README's real-target
table), ``forest`` (experiments/synthetic_urban_to_forest.py``:short``, the embedded default's
worlds), ``smoke`` (its :smoke). The levers change the short config (one-level GeM head, 3 x 80
re-training steps); the demo's own config is the ``multiscale_adapt_x6`` lever.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import subprocess
import sys
import tempfile

from benchmarks import harness

# name -> (what changes, --config overrides, the lever whose pre-training it reuses or None)
LEVERS = {
    "base": ("the short config (1,024 points, GeM, 5 x 100 pre-training, 3 x 80 re-training steps)",
             [], None),
    "adapt_x4": ("re-training 4 x longer (12 x 80 steps)",
                 ["--config.adapt.epochs=12", "--config.adapt.decay_epochs=(9,)"], "base"),
    "adapt_x10": ("re-training 10 x longer (10 x 240 steps)",
                  ["--config.adapt.epochs=10", "--config.adapt.decay_epochs=(8,)",
                   "--config.adapt.steps_per_epoch=240"], "base"),
    "netvlad": ("NetVLAD head (16 clusters of 64-d features) instead of GeM",
                ["--config.model.global_pool=netvlad"], None),
    "multiscale": ("global head on both set-abstraction levels (256 and 64 centres), pooled and concatenated",
                   ["--config.model.global_levels=(0,1)"], None),
    "kpconv": ("kernel-point convolutions (15 rigid kernel points) instead of the shared MLP + max-pool of each level",
               ["--config.model.sa_conv=kpconv"], None),
    "points_2048": ("2,048 points (512 / 128 centres)",
                    ["--config.model.num_points=2048", "--config.model.sa_centres=(512,128)",
                     "--config.preprocess.source.num_points=2048", "--config.preprocess.target.num_points=2048"],
                    None),
    "pretrain_x4": ("pre-training 4 x longer (20 x 100 steps)",
                    ["--config.pretrain.epochs=20", "--config.pretrain.decay_epochs=(16,)"], None),
    "level_ground": ("ground-levelled inputs: each cloud's ground plane fitted, the cloud rotated level and put at "
                     "z = 0 before the yaw-invariant features (roll, pitch and mounting height taken out)",
                     ["--config.model.level_ground=true"], None),
    # Combinations: the multi-scale head (the one lever that lifted every row on the forest) with
    # longer re-training, on the multiscale lever's pre-trained model.
    "multiscale_adapt_x4": ("multi-scale head and re-training 4 x longer (12 x 80 steps)",
                            ["--config.model.global_levels=(0,1)", "--config.adapt.epochs=12",
                             "--config.adapt.decay_epochs=(9,)"], "multiscale"),
    # The demo's config (experiments/synthetic_urban_to_forest.py without an argument).
    "multiscale_adapt_x6": ("multi-scale head and re-training 6 x longer (6 x 240 steps)",
                            ["--config.model.global_levels=(0,1)", "--config.adapt.epochs=6",
                             "--config.adapt.decay_epochs=(5,)", "--config.adapt.steps_per_epoch=240"], "multiscale"),
    "multiscale_adapt_x10": ("multi-scale head and re-training 10 x longer (10 x 240 steps)",
                             ["--config.model.global_levels=(0,1)", "--config.adapt.epochs=10",
                              "--config.adapt.decay_epochs=(8,)", "--config.adapt.steps_per_epoch=240"], "multiscale"),
}

# Each lever is an override of the target's short config (SHORT in experiments/synthetic_urban_to_forest.py).
TARGETS = {
    "kitti_bev:05": ("experiments/synthetic_urban_to_kitti_bev.py:05,short", ["--config.source.generate.revisit_changes=v1"]),
    "kitti_bev:02": ("experiments/synthetic_urban_to_kitti_bev.py:02,short", ["--config.source.generate.revisit_changes=v1"]),
    "forest": ("experiments/synthetic_urban_to_forest.py:short", []),
    "smoke": ("experiments/synthetic_urban_to_forest.py:smoke", []),
}


def _split(value: str) -> list[str]:
    return [v for v in value.split(",") if v]


def ordered_levers(levers: list[str]) -> list[str]:
    """The levers asked for, each preceded by the lever whose pre-training it reuses (added when
    not asked for), every lever once: a lever is trained after the one it copies from."""
    out: list[str] = []

    def visit(name: str) -> None:
        if name in out:
            return
        if LEVERS[name][2] is not None:
            visit(LEVERS[name][2])
        out.append(name)

    for n in levers:
        visit(n)
    return out


def train_lever(config_arg: str, overrides: list[str], workdir: pathlib.Path, reuse: pathlib.Path | None,
                stages: str = "supervised") -> None:
    """Runs the pipeline's `stages` (and pre-training, unless reused) in a subprocess (their
    minutes are read from the stage markers it writes)."""
    if reuse is not None and not (workdir / "stages" / "pretrain.json").exists():
        # Every output the marker lists (the bundle's files, the validation), then the marker.
        marker = reuse / "stages" / "pretrain.json"
        for rel in json.loads(marker.read_text())["outputs"]:
            (workdir / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(reuse / rel, workdir / rel)
        (workdir / "stages").mkdir(parents=True, exist_ok=True)
        shutil.copy2(marker, workdir / "stages" / "pretrain.json")
    cmd = [sys.executable, "-m", "experiments.run", f"--config={config_arg}", *overrides,
           f"--stages={stages}", f"--workdir={workdir}"]
    print("  $", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def evaluate_lever(workdir: pathlib.Path) -> dict:
    """The workdir's source-only, supervised and (where the adapt stage ran) GeoAdapt bundles on
    the target's protocol, as the evaluate stage computes them (under the experiment config the
    run wrote, config.json): {"source_only": {...}, "supervised": {...}[, "geoadapt": {...}]}."""
    import ml_collections

    from geoadapt_jax import pipeline
    from geoadapt_jax.checkpoints import load_bundle
    from geoadapt_jax.data.registry import open_dataset
    from geoadapt_jax.embedding import embed_clouds
    from geoadapt_jax.eval.analysis import evaluate_method
    from geoadapt_jax.train.config import typed_section

    config = ml_collections.ConfigDict(json.loads((workdir / "config.json").read_text()))
    target = open_dataset(config.target)
    proto = pipeline.eval_protocol(target, typed_section(config, "eval"))
    model_cfg, pre, _ = pipeline.model_configs(config)
    out = {}
    for method, stage in (("source_only", "pretrain"), ("supervised", "supervised"), ("geoadapt", "adapt")):
        if stage == "adapt" and not (workdir / "stages" / "adapt.json").exists():
            continue
        b = load_bundle(workdir / "bundles" / stage)
        emb = embed_clouds(b.params, model_cfg, target, proto.rows, pre["target"], batch_size=int(config.embed_batch),
                           seed=int(config.seed), with_local=False, keep_clouds=False)
        r = evaluate_method(proto, emb["global"])
        r.pop("curve", None)
        out[method] = r
    return out


def cached_evaluation(workdir: pathlib.Path) -> dict:
    """:func:`evaluate_lever`, kept in workdir/encoder_eval.json beside the stage markers it was
    computed from (a lever run again with nothing new to train is not embedded again)."""
    from geoadapt_jax import atomic

    key = {s: (workdir / "stages" / f"{s}.json").read_text() for s in ("pretrain", "supervised", "adapt")
           if s != "adapt" or (workdir / "stages" / "adapt.json").exists()}
    path = workdir / "encoder_eval.json"
    if path.exists():
        cached = json.loads(path.read_text())
        if cached.get("markers") == key:
            return cached["results"]
    r = evaluate_lever(workdir)
    atomic.write_json(path, {"markers": key, "results": r})
    return r


def holdout_recall(workdir: pathlib.Path):
    """R@1 of the pre-trained model on the source's held-out run (pre-training's validation,
    workdir/pretrain_val.json), or None without one."""
    p = workdir / "pretrain_val.json"
    if not p.exists():
        return None
    return float(json.loads(p.read_text())["trained"]["R@1"])


def pseudo_label_quality(workdir: pathlib.Path):
    """(anchors, fraction of pseudo-positives within the protocol's radius of their anchor) of the
    workdir's pseudo-labels against the target's ground truth (a diagnostic, read after every
    stage), or None without pseudo-labels."""
    import ml_collections

    from geoadapt_jax import pseudo_labels as pl
    from geoadapt_jax.data.registry import open_dataset
    from geoadapt_jax.pseudo_labels.labels import PseudoLabels

    path = workdir / "pseudo_labels.npz"
    if not path.exists():
        return None
    config = ml_collections.ConfigDict(json.loads((workdir / "config.json").read_text()))
    train = open_dataset(config.target).subset("train")
    st = pl.statistics(PseudoLabels.load(path), train.positions(), t_pos=float(config.pretrain.pos_radius),
                       t_neg=float(config.pretrain.neg_radius))
    return int(st["anchors"]), float(st["positive_precision"])


def stage_minutes(workdir: pathlib.Path) -> dict:
    """{stage: minutes} from the workdir's stage markers."""
    out = {}
    for stage in ("pretrain", "gcc", "pseudo_label", "adapt", "supervised"):
        p = workdir / "stages" / f"{stage}.json"
        if p.exists():
            out[stage] = float(json.loads(p.read_text())["seconds"]) / 60.0
    return out


def study(args) -> list:
    config_arg, target_overrides = TARGETS[args.target]
    extra = list(args.override or [])
    levers = _split(args.levers)
    unknown = [n for n in levers if n not in LEVERS]
    if unknown:
        raise SystemExit(f"benchmarks.encoder: unknown levers {unknown}; known: {sorted(LEVERS)}")
    levers = ordered_levers(levers)
    if args.smoke:  # a fresh folder each time, with the smoke worlds in it
        args.root = tempfile.mkdtemp(prefix="geoadapt_encoder_smoke_")
        extra += [f"--config.source.root={args.root}/data", f"--config.target.root={args.root}/data"]
    root = pathlib.Path(args.root) / args.target.replace(":", "_")
    rows = []
    for name in levers:
        what, overrides, reuse = LEVERS[name]
        overrides = target_overrides + extra + overrides + (list(args.smoke_overrides) if args.smoke else [])
        wd = root / name
        print(f"[encoder] {args.target} lever {name}: {what}", flush=True)
        stages = "gcc,pseudo_label,adapt,supervised" if args.with_adapt else "supervised"
        train_lever(config_arg, overrides, wd, None if reuse is None else root / reuse, stages)
        r = cached_evaluation(wd)
        m = stage_minutes(wd)
        rows.append((name, what, m, holdout_recall(wd), r, pseudo_label_quality(wd) if args.with_adapt else None))
        ga = f", GeoAdapt {r['geoadapt']['R@1']:.2f}" if "geoadapt" in r else ""
        print(f"[encoder] {name}: pretrain {m.get('pretrain', 0):.1f} min, supervised {m.get('supervised', 0):.1f} min; "
              f"R@1 source only {r['source_only']['R@1']:.2f}, supervised {r['supervised']['R@1']:.2f}{ga}", flush=True)
    lines = [f"Target {args.target} ({config_arg}), supervised bound and source only per lever"
             f"{', and GeoAdapt' if args.with_adapt else ''}; minutes of training are the stages' wall clock on this CPU.",
             ""]
    if args.with_adapt:
        lines += ["| lever | what changes | pre-training min | GCC + pseudo-labels + GeoAdapt min | supervised min | "
                  "source hold-out R@1 | source only R@1 | pseudo-labelled anchors (positives within radius) | "
                  "GeoAdapt R@1 (R@5) | supervised R@1 (R@5) |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    else:
        lines += ["| lever | what changes | pre-training min | re-training min | training min | source hold-out R@1 | "
                  "source only R@1 | supervised R@1 | supervised R@5 | supervised F1max |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, what, m, hold, r, pq in rows:
        s = r["supervised"]
        h = '-' if hold is None else f'{hold:.2f}'
        if args.with_adapt:
            g = r.get("geoadapt")
            ga = "skipped" if g is None else f"{g['R@1']:.2f} ({g['R@5']:.2f})"
            mid = m.get("gcc", 0) + m.get("pseudo_label", 0) + m.get("adapt", 0)
            lines.append(f"| {name} | {what} | {m.get('pretrain', 0):.1f} | {mid:.1f} | {m.get('supervised', 0):.1f} | "
                         f"{h} | {r['source_only']['R@1']:.2f} | "
                         f"{'-' if pq is None else f'{pq[0]:,} ({100 * pq[1]:.1f}%)'} | {ga} | "
                         f"{s['R@1']:.2f} ({s['R@5']:.2f}) |")
            continue
        f1 = f"{s['F1max']:.3f}" if "F1max" in s else "-"
        lines.append(f"| {name} | {what} | {m.get('pretrain', 0):.1f} | {m.get('supervised', 0):.1f} | "
                     f"{m.get('pretrain', 0) + m.get('supervised', 0):.1f} | "
                     f"{h} | {r['source_only']['R@1']:.2f} | "
                     f"{s['R@1']:.2f} | {s['R@5']:.2f} | {f1} |")
    name = f"study_{args.target.replace(':', '_')}{'_adapt' if args.with_adapt else ''}"
    harness.emit(args, "encoder", name, lines)
    return rows


# The smoke run takes a combination: its lever's pre-training (multiscale, not asked for) is
# trained first and reused, as a lever reusing the base's is.
SMOKE = {"study": dict(target="smoke", levers="base,multiscale_adapt_x4", with_adapt=True, smoke_overrides=["--config.adapt.steps_per_epoch=2", "--config.adapt.epochs=2",
                                        "--config.adapt.decay_epochs=()"])}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.encoder", description=__doc__.splitlines()[0])
    sub = harness.measurements(ap)
    p = sub.add_parser("study", help="R@1 (source only, supervised) against training minutes, per lever")
    p.add_argument("--target", choices=sorted(TARGETS), default="kitti_bev:05")
    p.add_argument("--levers", default=",".join(LEVERS), help=f"comma-separated, of {', '.join(LEVERS)}")
    p.add_argument("--root", default="workdir/encoder_study", help="the levers' workdirs go under ROOT/<target>/")
    p.add_argument("--override", action="append", help="a further --config.<field>=<value> for every lever")
    p.add_argument("--with-adapt", action="store_true",
                   help="also run the GCC, pseudo-labels and GeoAdapt per lever, and report GeoAdapt's R@1")
    p.set_defaults(run=study, smoke_overrides=[])
    return ap


def main(argv=None):
    return harness.run_measurement(parser(), "benchmarks.encoder", SMOKE, argv)


if __name__ == "__main__":
    main()
