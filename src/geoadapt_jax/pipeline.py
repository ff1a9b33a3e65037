"""The GeoAdapt main job: pre-train -> GCC -> pseudo-label -> adapt (+ supervised) -> evaluate -> report.

``run_experiment(config, workdir)`` is what ``python -m experiments.run`` calls. Each stage
writes its output into the workdir and a ``stages/<stage>.json`` marker when it completes; a
stage whose marker exists is skipped, and an interrupted stage resumes from its orbax
checkpoints (the training loops own that). Datasets are opened, and checked, before any work.

Ground truth of the target is kept out of adaptation structurally: the pseudo-label and adapt
stages only ever see ``target.subset("train").without_poses()`` (a ``data.UnlabeledView``,
which holds no poses). Target poses are used by ``evaluate``, by the supervised upper bound
(``supervised``, a separate stage that exists to be compared against) and by the reported
pseudo-label precisions.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from typing import Sequence

import numpy as np

from geoadapt_jax import faults
from geoadapt_jax.data.registry import holdout_split, open_dataset
from geoadapt_jax.eval.analysis import EvalProtocol, evaluate_method, pair_distances
from geoadapt_jax.eval.analysis import eval_protocol as _protocol_of
from geoadapt_jax.eval.analysis import pseudo_label_distances, scancontext_rank_fns, sgv_description, sgv_rank_fns, top1_pr
from geoadapt_jax.workdir import Run, jax_to_numpy, read_json, tree_digest, write_json

__all__ = ["ALL_STAGES", "STAGES", "EvalProtocol", "Run", "Stage", "eval_protocol", "model_configs", "open_dataset",
           "plan_stages", "resolved_sections", "run_experiment", "stage_config"]

log = logging.getLogger("geoadapt_jax.pipeline")

ALL_STAGES = ("pretrain", "gcc", "pseudo_label", "adapt", "supervised", "evaluate")


def _say(msg: str) -> None:
    print(f"[geoadapt] {msg}", flush=True)


def eval_protocol(target, config) -> EvalProtocol:
    """The evaluation protocol of a labelled target under an experiment config's ``eval``
    section (``eval.analysis.eval_protocol`` on the typed section; ``config`` may be that
    ``train.config.EvalSection`` itself)."""
    from geoadapt_jax.train.config import EvalSection, typed_section

    return _protocol_of(target, config if isinstance(config, EvalSection) else typed_section(config, "eval"))


# ----------------------------------------------------------------------------- stage configs
def stage_config(config, domain: str):
    """The experiment config as a training stage reads it: every section, with ``preprocess``
    narrowed to the domain's ("source" or "target")."""
    import ml_collections

    cd = ml_collections.ConfigDict(config.to_dict())
    cd.preprocess = config.preprocess[domain]
    return cd


def resolved_sections(config) -> dict:
    """Every section of the experiment config as its stage reads it (defaults filled in):
    {"pretrain", "gcc" (training fields and the GCCConfig), "pseudo", "adapt", "eval",
    "model", "preprocess": {"source", "target"}, "augment"}."""
    from geoadapt_jax.train import config as tc
    from geoadapt_jax.train.gcc_stage import gcc_config_of

    model_cfg, pre, gcc_cfg = model_configs(config)
    aug = tc.augment_config_of(config)
    out = {name: tc.resolve(config, name) for name in ("pretrain", "pseudo", "adapt", "eval")}
    out["gcc"] = {**gcc_config_of(stage_config(config, "source"))[1], **dataclasses.asdict(gcc_cfg)}
    out["model"] = model_cfg.to_dict()
    out["preprocess"] = {d: dataclasses.asdict(c) for d, c in pre.items()}
    out["augment"] = None if aug is None else dataclasses.asdict(aug)
    return out


def model_configs(config):
    """(models.ModelConfig, {"source"|"target": data.PreprocessConfig}, gcc.GCCConfig) of an experiment config."""
    from geoadapt_jax import gcc
    from geoadapt_jax.data import PreprocessConfig
    from geoadapt_jax.models import ModelConfig
    from geoadapt_jax.train.gcc_stage import gcc_config_of

    model_cfg = ModelConfig.from_config(config.model)
    pre = {d: PreprocessConfig.from_config(config.preprocess[d]) for d in ("source", "target")}
    gcc_cfg, _ = gcc_config_of(stage_config(config, "source"))
    assert isinstance(gcc_cfg, gcc.GCCConfig)
    return model_cfg, pre, gcc_cfg


def _report_nonfinite(stage: str, tally) -> dict:
    """Says how many non-finite points the readers dropped during a stage; returns the counts."""
    s = tally.summary()
    if s["points"]:
        worst = ", ".join(f"{p} ({n})" for p, n in tally.largest(3))
        _say(f"  WARNING stage {stage}: dropped {s['points']} non-finite points in {s['files']} scan files "
             f"(most: {worst})")
    return s


# ----------------------------------------------------------------------------------- stages
def pretrain_stage(config, run: Run, source_train, source_val, mesh=None, stage_cfg=None):
    """Pre-trains on the labelled source (stage_cfg: ``train.config.PretrainStageConfig``, built
    from ``config`` when None); returns the parameters (host numpy)."""
    from geoadapt_jax import io
    from geoadapt_jax.train import config as tc
    from geoadapt_jax.train import run_pretrain

    if run.done("pretrain"):
        return run.load_stage("pretrain")
    stage_cfg = tc.pretrain_stage_config(config) if stage_cfg is None else stage_cfg
    _say(f"stage pretrain: {len(source_train)} source scans, {stage_cfg.pretrain.epochs} epochs")
    faults.point("stage-start:pretrain")
    t0 = time.perf_counter()
    with io.count_nonfinite() as tally:
        # Host copies: the training steps donate their state, so device buffers handed to a later
        # stage could be consumed by it.
        params = jax_to_numpy(run_pretrain(stage_cfg, source_train, source_val, str(run.workdir), mesh=mesh))
    model_cfg, pre, _ = model_configs(config)
    files = run.save_stage("pretrain", model_cfg, pre["source"], params)
    vp = run.workdir / "pretrain_val.json"
    val = read_json(vp)
    sections = resolved_sections(config)
    run.mark("pretrain", time.perf_counter() - t0, outputs=files + ([vp] if val else []),
             validation=val, config={k: sections[k] for k in ("pretrain", "model", "augment")},
             preprocess=sections["preprocess"]["source"],
             nonfinite_points=_report_nonfinite("pretrain", tally))
    if val:
        _say("  source validation (held-out run, 3 m): untrained R@1 {:.1f}  ->  trained R@1 {:.1f}".format(
            val.get("untrained", {}).get("R@1", float("nan")), val.get("trained", {}).get("R@1", float("nan"))))
    return params


def gcc_stage(config, run: Run, model_params, model_cfg, source_train, mesh=None, stage_cfg=None):
    """Trains the GCC on source pairs with the encoder frozen (stage_cfg:
    ``train.config.GCCStageConfig``, built from ``config`` when None); returns its parameters."""
    from geoadapt_jax import io
    from geoadapt_jax.train import config as tc
    from geoadapt_jax.train.gcc_stage import run_gcc_training

    inputs = {"model params": tree_digest(model_params)}
    if run.done("gcc", inputs):
        return run.load_stage("gcc")
    _say("stage gcc: training the Geometric Consistency Classifier on source pairs (encoder frozen)")
    faults.point("stage-start:gcc")
    t0 = time.perf_counter()
    with io.count_nonfinite() as tally:
        stage_cfg = tc.gcc_stage_config(config) if stage_cfg is None else stage_cfg
        gcc_params = jax_to_numpy(run_gcc_training(stage_cfg, model_params, model_cfg, source_train, str(run.workdir),
                                                   mesh=mesh))
    # The bundle of the pre-trained model with its classifier: what pseudo-labelling uses.
    _, pre, gcc_cfg = model_configs(config)
    files = run.save_stage("gcc", model_cfg, pre["source"], model_params, gcc_cfg, gcc_params)
    vp = run.workdir / "gcc_val.json"
    val = read_json(vp)
    run.mark("gcc", time.perf_counter() - t0, outputs=files + ([vp] if val else []), inputs=inputs,
             validation=val, config={"gcc": resolved_sections(config)["gcc"]}, candidates=val.get("candidates"),
             nonfinite_points=_report_nonfinite("gcc", tally))
    return gcc_params


def _calibrated_pseudo(p, val_path):
    """The pseudo section with alpha_pos read from the gcc stage's calibration (gcc_val.json,
    "calibrated") when p.alpha_pos_fpr is set; p itself otherwise."""
    if p.alpha_pos_fpr is None:
        return p
    val = read_json(val_path) or {}
    # The stage's own calibration, else its operating point at that rate (FPR_GRID).
    points = [val.get("calibrated")] + list(val.get("operating_points") or [])
    cal = next((c for c in points if c and float(c["alpha_pos_fpr"]) == float(p.alpha_pos_fpr)), None)
    if cal is None:
        seen = (f"alpha_pos_fpr {val['calibrated']['alpha_pos_fpr']}" if val.get("calibrated")
                else "no calibration")
        raise ValueError(f"{val_path}: pseudo.alpha_pos_fpr={p.alpha_pos_fpr} needs the gcc stage's calibration at "
                         f"that rate, found {seen}; re-run the gcc stage with this config")
    alpha = float(cal["alpha_pos"])
    if not alpha > p.alpha_neg:
        raise ValueError(f"{val_path}: alpha_pos calibrated at FPR {p.alpha_pos_fpr} is {alpha:.4f}, not above "
                         f"alpha_neg {p.alpha_neg}; lower alpha_neg or the rate")
    tpr = "n/a" if cal.get("tpr") is None else f"{100 * cal['tpr']:.1f}%"
    _say(f"  alpha_pos {alpha:.4f}, calibrated on the source's held-out pairs: {100 * cal['fpr']:.3f}% of their "
         f"negatives and {tpr} of their positives reach it")
    return dataclasses.replace(p, alpha_pos=alpha)


def pseudo_label_stage(config, run: Run, model_params, model_cfg, gcc_params, gcc_cfg, target_view, pre_cfg,
                       mesh=None, section=None):
    """Pseudo-labels of an unlabelled target view; returns ``pseudo_labels.PseudoLabels``.

    ``target_view`` is a ``data.UnlabeledView``: nothing here can read target poses.
    section: ``train.config.PseudoSection`` (built from ``config`` when None).
    """
    import jax

    from geoadapt_jax import distributed, io
    from geoadapt_jax import pseudo_labels as pl
    from geoadapt_jax.embedding import embed_clouds

    out = run.workdir / "pseudo_labels.npz"
    inputs = {"model params": tree_digest(model_params), "gcc params": tree_digest(gcc_params)}
    if run.done("pseudo_label", inputs):
        return pl.PseudoLabels.load(out)
    from geoadapt_jax.train.config import typed_section

    p = typed_section(config, "pseudo") if section is None else section
    p = _calibrated_pseudo(p, run.workdir / "gcc_val.json")
    _say(f"stage pseudo_label: {len(target_view)} unlabelled target clouds, top-{p.k} candidates each")
    faults.point("stage-start:pseudo_label")
    t0 = time.perf_counter()
    with io.count_nonfinite() as tally:
        emb = embed_clouds(model_params, model_cfg, target_view, np.arange(len(target_view)), pre_cfg,
                           batch_size=int(config.embed_batch), seed=int(config.seed), desc="embed target")
    if jax.process_count() > 1:
        # Each process scores its own anchors and writes a part; process 0 merges them.
        pl.pseudo_label_shard(emb["global"], emb["xyz"], emb["local"], emb["mask"], gcc_params, gcc_cfg,
                              str(run.workdir), k=int(p.k), alpha_pos=float(p.alpha_pos),
                              alpha_neg=float(p.alpha_neg), mesh=distributed.local_mesh(),
                              pair_chunk=int(p.pair_chunk))
        distributed.sync("pseudo_label_parts")
        if distributed.is_main_process():
            pl.merge_pseudo_label_parts(str(run.workdir), jax.process_count(), str(out))
        distributed.sync("pseudo_label_merged")
        labels = pl.PseudoLabels.load(out)
    else:
        labels = pl.generate_pseudo_labels(emb["global"], emb["xyz"], emb["local"], emb["mask"], gcc_params,
                                           gcc_cfg, k=int(p.k), alpha_pos=float(p.alpha_pos),
                                           alpha_neg=float(p.alpha_neg), pair_chunk=int(p.pair_chunk),
                                           progress=True, mesh=mesh)
        labels.save(out)
    run.mark("pseudo_label", time.perf_counter() - t0, outputs=[out], inputs=inputs,
             config={"pseudo": dataclasses.asdict(p)}, nonfinite_points=_report_nonfinite("pseudo_label", tally))
    return labels


def adapt_stage(config, run: Run, init_params, target_view, labels, name: str = "adapt", mesh=None, stage_cfg=None,
                gcc_params=None):
    """Re-trains encoder + global head on ``labels`` (a ``data.PairLabels`` over the view;
    stage_cfg: ``train.config.AdaptStageConfig``, built from ``config`` when None). Its bundle
    carries the GCC when ``gcc_params`` are given (the adapted model keeps the source's local
    decoder, which the GCC was trained on)."""
    from geoadapt_jax import io
    from geoadapt_jax.train import config as tc
    from geoadapt_jax.train import run_adapt

    inputs = {"initial params": tree_digest(init_params), "labels": labels.fingerprint()}
    if run.done(name, inputs):
        return run.load_stage(name)
    stage_cfg = tc.adapt_stage_config(config) if stage_cfg is None else stage_cfg
    _say(f"stage {name}: re-training on {len(target_view)} target clouds, {stage_cfg.adapt.epochs} epochs")
    faults.point(f"stage-start:{name}")
    t0 = time.perf_counter()
    with io.count_nonfinite() as tally:
        params = jax_to_numpy(run_adapt(stage_cfg, target_view, labels, init_params, str(run.workdir), name=name,
                                        mesh=mesh))
    model_cfg, pre, gcc_cfg = model_configs(config)
    files = run.save_stage(name, model_cfg, pre["target"], params, None if gcc_params is None else gcc_cfg, gcc_params)
    run.mark(name, time.perf_counter() - t0, outputs=files, inputs=inputs,
             config={"adapt": resolved_sections(config)["adapt"]}, nonfinite_points=_report_nonfinite(name, tally))
    return params


def evaluate_stage(config, run: Run, target, methods_params: dict, model_cfg, pre_cfg, gcc_params, gcc_cfg,
                   labels=None, notes=(), proto: EvalProtocol | None = None, section=None):
    """Evaluates every method on the target's evaluation protocol and writes the report
    (section: ``train.config.EvalSection``, built from ``config`` when None)."""
    from geoadapt_jax import eval as ev
    from geoadapt_jax import io, report
    from geoadapt_jax import pseudo_labels as pl
    from geoadapt_jax.embedding import embed_clouds
    from geoadapt_jax.gcc.inspection import example_pairs
    from geoadapt_jax.train.config import typed_section

    faults.point("stage-start:evaluate")
    t0 = time.perf_counter()
    tally = io.count_nonfinite().start()
    e = typed_section(config, "eval") if section is None else section
    proto = eval_protocol(target, e) if proto is None else proto
    rows, pos = proto.rows, proto.positions
    what = (f"inter-sequence protocol at {proto.radius:g} m" if proto.kind == "inter_sequence" else
            f"intra-sequence protocol (one run) at {proto.radius:g} m, {proto.time_window:g} s window")
    _say(f"stage evaluate: {len(rows)} target clouds, {int(proto.query.sum())} "
         f"{'in test regions' if proto.kind == 'inter_sequence' and proto.database.all() else 'queries'}, "
         f"{len(np.unique(proto.run_ids))} runs, {what}")
    methods, curves = {}, {}

    def record(name, r):
        c = r.pop("curve", None)
        methods[name] = r
        if c is not None:
            curves[name] = (c.precision, c.recall)
        _say(f"  {name:16s} R@1 {r['R@1']:6.2f}  R@5 {r['R@5']:6.2f}  R@1% {r['R@1%']:6.2f}"
             + (f"  F1max {r['F1max']:.3f}" if "F1max" in r else ""))
        faults.point(f"evaluate:{name}")

    emb = {}
    for name, params in methods_params.items():
        emb[name] = embed_clouds(params, model_cfg, target, rows, pre_cfg, batch_size=int(config.embed_batch),
                                 seed=int(config.seed), with_local=name == "source_only", keep_clouds=name == "source_only",
                                 desc=f"embed {name}")
        record(name, evaluate_method(proto, desc=emb[name]["global"]))

    # SGV re-ranking of the top-k by the SGV score; local features come from the source local
    # decoder, which adaptation leaves untouched, so both re-rankings use the same features.
    # Top-1 of each run pair of the ranking methods (SGV, ScanContext), for their inter-sequence
    # precision-recall curves: {method: [(q_rows, db_rows, idx, dist)]}.
    top1: dict[str, list] = {}
    k_sgv = int(e.sgv_top_k)
    sgv_note = ""
    if e.sgv and "source_only" in emb:
        src = emb["source_only"]
        # SpectralGV's re-ranking: its iterations and feature normalisation, the GCC's d_thr and
        # (unless eval.sgv_num_corr says otherwise, at most every point) correspondence count.
        num_corr = int(gcc_cfg.num_corr) if e.sgv_num_corr is None else min(int(e.sgv_num_corr), src["xyz"].shape[1])
        sgv = dict(k=k_sgv, d_thr=float(gcc_cfg.d_thr), num_iters=int(e.sgv_num_iters),
                   num_corr=num_corr, normalize=e.sgv_normalize)
        sgv_note = " " + sgv_description(sgv)
        memo: dict = {}  # a pair both rankings retrieve is scored once
        for name in [m for m in ("source_only", "geoadapt") if m in emb]:
            inter_rank, intra_rank = sgv_rank_fns(emb[name]["global"], src, sgv, top1.setdefault(f"{name}_sgv", []),
                                                  memo=memo)
            record(f"{name}_sgv", evaluate_method(proto, emb[name]["global"], inter_rank=inter_rank,
                                                  intra_rank=intra_rank))

    if e.scancontext:
        sc_cfg = ev.scancontext.ScanContextConfig(max_range=float(e.scancontext_max_range))
        scs = ev.scancontext.describe_many([target.load(int(i))[:, :3] for i in rows], sc_cfg)
        sc_inter, sc_intra = scancontext_rank_fns(scs, sc_cfg, top1.setdefault("scancontext", []))
        record("scancontext", evaluate_method(proto, scs.reshape(len(scs), -1), inter_rank=sc_inter, intra_rank=sc_intra))

    # Pseudo-label quality against ground truth: a diagnostic, reported only.
    stats = None
    extras: dict = {"protocol": proto.describe(k_sgv) + sgv_note, "shift": report.paper_shift(config.target)}
    if labels is not None:
        # Ground truth read here only, after every training stage, for the report.
        train = target.subset("train")
        stats = pl.statistics(labels, train.positions(), t_pos=proto.t_pos, t_neg=proto.t_neg)
        extras["pseudo_label_distances"], extras["pseudo_negative_distances"] = pseudo_label_distances(
            labels, train.positions())
        extras["t_pos"], extras["t_neg"] = proto.t_pos, proto.t_neg
    if notes:
        extras["notes"] = "\n".join(notes)
    if "source_only" in emb and "geoadapt" in emb:
        extras["histograms"] = {
            "before": pair_distances(emb["source_only"]["global"], proto, np.random.default_rng(0)),
            "after": pair_distances(emb["geoadapt"]["global"], proto, np.random.default_rng(0)),
        }
    if proto.kind == "inter_sequence":
        for name in methods:
            if name not in emb and name not in top1:
                continue
            c = top1_pr(emb[name]["global"] if name in emb else None, proto, top1.get(name))
            curves[name] = (c.precision, c.recall)
            methods[name]["F1max"] = float(ev.f1_max(c)[0])
    extras["pr_curves"] = {name: curves[name] for name in methods if name in curves}
    if "source_only" in emb:
        extras["pairs"] = example_pairs(emb["source_only"], proto, gcc_params, gcc_cfg,
                                         k=int(typed_section(config, "pseudo").k))
    ablation_path = run.workdir / "ablation.json"
    if ablation_path.is_file():
        extras["ablation"] = json.loads(ablation_path.read_text())

    tally.stop()
    nonfinite = _report_nonfinite("evaluate", tally)
    # The marker is written after the report, so it is never there without results.json; this
    # run's evaluate time enters results.json before its marker exists.
    seconds = time.perf_counter() - t0
    results = {
        "experiment": config.experiment,
        "source": config.source.name,
        "target": config.target.name,
        "protocol": {"kind": proto.kind, "radius_m": proto.radius, "queries": int(proto.query.sum()),
                     "clouds": int(len(rows)), "runs": int(len(np.unique(proto.run_ids))),
                     "time_window_s": proto.time_window if proto.kind == "intra_sequence" else None},
        "methods": methods,
        "pseudo_labels": stats,
        "timings_s": {**run.timings(), "evaluate": round(seconds, 1)},
        "nonfinite_points": nonfinite,
        "config": resolved_sections(config),
    }
    paths = report.write_report(run.workdir, results, extras)
    run.mark("evaluate", seconds, outputs=[paths["results"], paths["report"], *paths["plots"]],
             config={"eval": dataclasses.asdict(e)},
             protocol=proto.kind, nonfinite_points=nonfinite)
    return results, paths


# ------------------------------------------------------------------------------------ driver
@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage of the main job, as the driver plans it.

    needs: stages whose outputs it reads; they run (or load their outputs) before it.
    reads_if_done: stages whose outputs it reads only when they completed once (their marker
      exists): evaluation reports every method that was trained, and trains none itself.
    outputs: what it writes into the workdir (besides its marker ``stages/<name>.json`` and its
      ``checkpoints/<name>/``); a folder ends in "/".
    """

    name: str
    needs: tuple[str, ...] = ()
    reads_if_done: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()


STAGES = (
    Stage("pretrain", outputs=("bundles/pretrain/", "pretrain_val.json")),
    Stage("gcc", needs=("pretrain",), outputs=("bundles/gcc/", "gcc_val.json")),
    Stage("pseudo_label", needs=("pretrain", "gcc"), outputs=("pseudo_labels.npz",)),
    Stage("adapt", needs=("pretrain", "pseudo_label"), outputs=("bundles/adapt/",)),
    Stage("supervised", needs=("pretrain",), outputs=("bundles/supervised/",)),
    Stage("evaluate", needs=("pretrain", "gcc"), reads_if_done=("pseudo_label", "adapt", "supervised"),
          outputs=("results.json", "report.md", "plots/")),
)
assert tuple(s.name for s in STAGES) == ALL_STAGES


def plan_stages(wanted: Sequence[str], marked) -> tuple[str, ...]:
    """The stages a run of ``wanted`` goes through, in order: the wanted ones, what they need,
    and what they read of the stages that completed once (``marked(name) -> bool``). A stage in
    the plan whose outputs are intact loads them instead of running again."""
    by_name = {s.name: s for s in STAGES}
    unknown = sorted(set(wanted) - set(by_name))
    if unknown:
        raise ValueError(f"unknown stages {unknown}; known: {list(ALL_STAGES)}")
    plan: set[str] = set()

    def add(name):
        if name not in plan:
            plan.add(name)
            for need in by_name[name].needs:
                add(need)

    for name in wanted:
        add(name)
    for name in sorted(plan):
        for done in by_name[name].reads_if_done:
            if marked(done):
                add(done)
    return tuple(s.name for s in STAGES if s.name in plan)


def run_experiment(config, workdir, stages: Sequence[str] | None = None) -> dict | None:
    """Runs the configured stages of one experiment in ``workdir``; returns results (or None
    when ``evaluate`` is not among the stages)."""
    from geoadapt_jax import distributed

    stages = list(stages or [s.strip() for s in str(config.stages).split(",") if s.strip()])
    plan_stages(stages, lambda _: False)  # unknown stage names stop here, before any work
    distributed.initialize(config)
    # Data-parallel over every device there is (GSPMD); a single device runs without a mesh.
    import jax

    mesh = distributed.make_mesh() if jax.device_count() > 1 and config.distributed.get("data_parallel", True) else None
    # One writer per workdir: a second run on it stops here, naming the process that holds it.
    with Run(workdir, lock=distributed.is_main_process()) as run, preprocess_cache(config) as cache:
        results = _run_stages(config, run, stages, mesh)
        if cache is not None and cache.hits:
            st = cache.stats()
            _say(f"preprocessing cache: {st['hits']} of {st['hits'] + st['misses']} clouds reused, "
                 f"{st['clouds']} kept ({st['bytes'] / 2**20:.0f} MiB), {st['evicted']} evicted")
        return results


def preprocess_cache(config):
    """The run's cache of reduced clouds (``data.cache``), ``config.preprocess_cache_mb`` MiB
    (0: none), as a context manager that makes it the loaders' cache for the run."""
    from geoadapt_jax.data import cache as dc

    mb = config.get("preprocess_cache_mb", 0)
    mb = 0 if mb is None else float(mb)
    if mb < 0:
        raise ValueError(f"preprocess_cache_mb must be >= 0 (MiB; 0 switches the cache off), got {mb}")
    return dc.caching(dc.ReducedCache(int(mb * 2**20)) if mb > 0 else None)


def _run_stages(config, run: Run, stages: Sequence[str], mesh) -> dict | None:
    from geoadapt_jax.data.mining import mine_pairs
    from geoadapt_jax.train import config as tc

    t_start = time.perf_counter()
    model_cfg, pre, gcc_cfg = model_configs(config)
    stage_cfgs = tc.stage_configs(config)  # typed and validated once, before any data is read
    write_json(run.workdir / "config.json", json.loads(config.to_json_best_effort()))

    # Open (and for the simulated default, generate) both datasets before any training.
    source = open_dataset(config.source)
    target = open_dataset(config.target)
    source_train, source_val = holdout_split(source, list(config.source.get("holdout_runs") or []))
    target_train = target.subset("train")
    target_view = target_train.without_poses()
    _say(f"source {config.source.name}: {len(source_train)} training scans"
         f"{'' if source_val is None else f', {len(source_val)} validation scans'}; "
         f"target {config.target.name}: {len(target_view)} unlabelled training clouds, {len(target)} in all")
    plan = plan_stages(stages, run.marked)
    proto = None
    if "evaluate" in plan:
        proto = eval_protocol(target, stage_cfgs["eval"])  # a target with nothing to evaluate stops here
        _say(f"target evaluation: {proto.kind.replace('_', '-')} protocol, {int(proto.query.sum())} queries over "
             f"{len(np.unique(proto.run_ids))} run(s)")
    if len(target_view) < 2:
        raise ValueError(f"target {config.target.name!r}: {len(target_view)} training clouds (split 'train'); "
                         f"pseudo-labelling needs at least 2")
    params = pretrain_stage(config, run, source_train, source_val, mesh, stage_cfgs["pretrain"])  # every stage needs it
    gcc_params = None
    if "gcc" in plan:
        gcc_params = gcc_stage(config, run, params, model_cfg, source_train, mesh, stage_cfgs["gcc"])
    labels = None
    if "pseudo_label" in plan:
        labels = pseudo_label_stage(config, run, params, model_cfg, gcc_params, gcc_cfg, target_view, pre["target"],
                                    mesh, section=stage_cfgs["pseudo"])
        st = labels_summary(labels)
        _say(f"  pseudo-labels: {st['anchors']} anchors, {st['positives']} positives, {st['negatives']} negatives, "
             f"{st['excluded_anchors']} anchors excluded")
    methods = {"source_only": params} if "evaluate" in plan else {}
    notes = []
    if "adapt" in plan:
        pair_labels = labels.to_pair_labels(len(target_view), negatives=str(stage_cfgs["gcc"].pseudo.negatives))
        # Anchors the batcher can use: a positive and a negative under the configured negatives rule.
        usable = int(pair_labels.valid_anchors().size)
        tuples = int(stage_cfgs["adapt"].adapt.tuples_per_batch)
        if usable < tuples:
            msg = (f"adaptation skipped: only {usable} target anchors have both a pseudo-positive "
                   f"(beta >= {labels.alpha_pos}) and a pseudo-negative (beta <= {labels.alpha_neg}), fewer than one "
                   f"batch of {tuples}; 'geoadapt' below is the source model")
            _say("  WARNING " + msg)
            notes.append(msg)
            methods["geoadapt"] = params
        else:
            methods["geoadapt"] = adapt_stage(config, run, params, target_view, pair_labels, mesh=mesh,
                                              stage_cfg=stage_cfgs["adapt"], gcc_params=gcc_params)
    if "supervised" in plan:
        # The same pose labels as pre-training's (positives within pos_radius, negatives beyond neg_radius).
        pr = stage_cfgs["pretrain"].pretrain
        gt = mine_pairs(target_train.positions(), float(pr.pos_radius), float(pr.neg_radius))
        methods["supervised"] = adapt_stage(config, run, params, target_train, gt, name="supervised", mesh=mesh,
                                            stage_cfg=stage_cfgs["adapt"], gcc_params=gcc_params)
    results = None
    if "evaluate" in plan:
        results, paths = evaluate_stage(config, run, target, methods, model_cfg, pre["target"], gcc_params, gcc_cfg,
                                        labels, notes=notes, proto=proto, section=stage_cfgs["eval"])
        _say(f"report: {paths['report']}  results: {paths['results']}  plots: {len(paths['plots'])} in "
             f"{run.workdir / 'plots'}")
    _say(f"done in {time.perf_counter() - t_start:.0f} s")
    return results


def labels_summary(labels) -> dict:
    from geoadapt_jax import pseudo_labels as pl

    return pl.statistics(labels)
