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
import os
import pathlib
import time
from typing import Any, Sequence

import numpy as np

from geoadapt_jax import atomic, faults

log = logging.getLogger("geoadapt_jax.pipeline")

ALL_STAGES = ("pretrain", "gcc", "pseudo_label", "adapt", "supervised", "evaluate")


# ------------------------------------------------------------------------------------ helpers
def _write_json(path: pathlib.Path, obj: Any) -> None:
    atomic.write_json(path, obj, indent=2, default=_jsonable)


def _jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x)}")


def _say(msg: str) -> None:
    print(f"[geoadapt] {msg}", flush=True)


def save_params(path: pathlib.Path, params) -> None:
    """Writes a parameter pytree as flax msgpack, atomically."""
    from flax import serialization

    atomic.write_bytes(path, serialization.msgpack_serialize(jax_to_numpy(params)))


def load_params(path: pathlib.Path):
    """Reads a parameter pytree written by :func:`save_params` (nested dicts of numpy arrays).

    Raises DataFormatError naming the file when it does not decode (truncated, damaged).
    """
    from flax import serialization

    from geoadapt_jax.io import DataFormatError

    with open(path, "rb") as f:
        data = f.read()
    try:
        tree = serialization.msgpack_restore(data)
    except Exception as e:  # msgpack raises several unrelated types on damaged input
        raise DataFormatError(f"{path}: expected parameters written by save_params, could not decode "
                              f"{len(data)} bytes ({type(e).__name__}: {e})") from e
    if not isinstance(tree, dict):
        raise DataFormatError(f"{path}: expected a parameter tree (a mapping), decoded a {type(tree).__name__}")
    return tree


def jax_to_numpy(tree):
    import jax

    return jax.tree.map(lambda x: np.array(x, copy=True), tree)


# ---------------------------------------------------------------------------------- datasets
def _loader(kind: str):
    from geoadapt_jax import data

    loaders = {
        "synthetic": data.load_synthetic,
        "kitti": data.load_kitti,
        "kitti_bev": data.load_kitti_bev,
        "mulran": data.load_mulran,
        "nclt": data.load_nclt,
        "alita": data.load_alita,
        "wild_places": data.load_wild_places,
        "folder": data.load_folder,
    }
    if kind not in loaders:
        raise ValueError(f"unknown dataset kind {kind!r}; known: {sorted(loaders)}")
    return loaders[kind]


def open_dataset(section) -> Any:
    """Opens the dataset a config section describes (``kind``, ``root``, ``args``).

    A simulated dataset (``kind="synthetic"``) with a ``generate`` block is generated first
    when its root does not hold it yet (skipped when it does, resumed when partial).
    """
    kind, root = section.kind, section.root
    if kind == "synthetic" and section.get("generate") is not None:
        # root is the parent folder; the dataset lands in root/<world>_<sensor>/.
        from geoadapt_jax.data import synthetic

        g = section.generate
        t0 = time.perf_counter()
        root = synthetic.generate_dataset(world=g.world, sensor=g.sensor, runs=int(g.runs),
                                          scans_per_run=int(g.scans_per_run), seed=int(g.seed), out=root,
                                          revisit_changes=g.get("revisit_changes"))
        dt = time.perf_counter() - t0
        if dt > 2.0:
            _say(f"  simulated {g.world} world ({g.sensor}, {g.runs} runs x {g.scans_per_run} scans) ready in {dt:.0f} s")
    args = dict(section.get("args") or {})
    return _loader(kind)(root, **args)


def _holdout_split(ds, holdout_runs: Sequence[int]):
    """(train dataset, validation dataset) of a labelled source: validation queries come from
    the held-out runs, against the first run as database."""
    runs = np.unique(ds.sequence)
    hold = [r for r in runs if int(r) in {int(h) % len(runs) for h in holdout_runs}]
    if not hold or len(runs) < 2:
        return ds, None
    train_idx = np.flatnonzero(~np.isin(ds.sequence, hold))
    val_idx = np.flatnonzero(np.isin(ds.sequence, hold) | (ds.sequence == runs[0]))
    return ds.subset(train_idx), ds.subset(val_idx)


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

    model_cfg, pre, gcc_cfg = _configs(config)
    aug = tc.augment_config_of(config)
    out = {name: tc.resolve(config, name) for name in ("pretrain", "pseudo", "adapt", "eval")}
    out["gcc"] = {**gcc_config_of(stage_config(config, "source"))[1], **dataclasses.asdict(gcc_cfg)}
    out["model"] = model_cfg.to_dict()
    out["preprocess"] = {d: dataclasses.asdict(c) for d, c in pre.items()}
    out["augment"] = None if aug is None else dataclasses.asdict(aug)
    return out


def _configs(config):
    from geoadapt_jax import gcc
    from geoadapt_jax.data import PreprocessConfig
    from geoadapt_jax.models import ModelConfig
    from geoadapt_jax.train.gcc_stage import gcc_config_of

    model_cfg = ModelConfig.from_config(config.model)
    pre = {d: PreprocessConfig.from_config(config.preprocess[d]) for d in ("source", "target")}
    gcc_cfg, _ = gcc_config_of(stage_config(config, "source"))
    assert isinstance(gcc_cfg, gcc.GCCConfig)
    return model_cfg, pre, gcc_cfg


class Run:
    """Book-keeping of one experiment run in a workdir: the lock, markers, timings, params files.

    Taking a ``Run`` takes the workdir's lock (``locking.FolderLock``): a second process on the
    same workdir stops with ``locking.FolderBusyError`` naming the holder; the lock of a killed
    process is taken over. Release it with ``close()`` (or use the Run as a context manager).
    ``lock=False`` is for the processes of a multi-host run other than the first, which write
    their own files under the lock process 0 holds.

    A stage marker ``stages/<stage>.json`` is written after the stage's outputs and records the
    sha256 of each of them and of the files it was computed from. ``done(stage)`` trusts a marker
    only while every one of those files still has its recorded checksum; otherwise it says which
    file is missing, damaged or changed, and the stage runs again (resuming from its newest
    intact checkpoint, so a completed stage recomputes its outputs in seconds).
    """

    def __init__(self, workdir, lock: bool = True):
        from geoadapt_jax import locking

        self.workdir = pathlib.Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._lock = locking.FolderLock(self.workdir, "workdir").acquire() if lock else None
        (self.workdir / "stages").mkdir(exist_ok=True)
        (self.workdir / "params").mkdir(exist_ok=True)
        if lock:
            # Half-written files of a killed run (never under a final name): safe to remove under the lock.
            for d in [self.workdir, *(q for q in self.workdir.rglob("*") if q.is_dir())]:
                atomic.remove_stale_temps(d)

    def close(self) -> None:
        """Releases the workdir's lock."""
        if self._lock is not None:
            self._lock.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _rel(self, path) -> str:
        path = pathlib.Path(path)
        try:
            return str(path.resolve().relative_to(self.workdir.resolve()))
        except ValueError:
            return str(path)

    def digest(self, path) -> str | None:
        """sha256 of a file (relative paths are under the workdir); None when it does not exist."""
        path = self.workdir / path
        return atomic.sha256_file(path) if path.is_file() else None

    def done(self, stage: str, inputs: dict | None = None) -> dict | None:
        """The stage's marker if the stage completed and its outputs are intact, else None.

        inputs: {name: sha256} of what the stage is computed from now (see ``mark``); a marker
        recorded from other inputs is not trusted either.
        """
        p = self.workdir / "stages" / f"{stage}.json"
        if not p.is_file():
            return None
        try:
            marker = json.loads(p.read_text())
            if not isinstance(marker, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as e:
            _say(f"WARNING stage {stage}: its marker {p} is unreadable ({e}); running the stage again")
            return None
        outputs = marker.get("outputs")
        if outputs is None:
            return marker  # a marker written before outputs were recorded: trusted as it was then
        for rel, digest in outputs.items():
            f = self.workdir / rel
            problem = None
            if not f.is_file():
                problem = "is missing"
            elif atomic.sha256_file(f) != digest:
                problem = "does not match the checksum its stage recorded (damaged or changed since)"
            if problem:
                _say(f"WARNING stage {stage}: its output {f} {problem}; running the stage again")
                return None
        for name, digest in (inputs or {}).items():
            was = (marker.get("inputs") or {}).get(name)
            if was is not None and was != digest:
                _say(f"WARNING stage {stage}: it was computed from another {name} than the one there now; "
                     f"running the stage again")
                self.discard_checkpoints(stage)
                return None
        return marker

    def marked(self, stage: str) -> bool:
        """Whether the stage has a marker file (it completed once; ``done`` says if it still holds)."""
        return (self.workdir / "stages" / f"{stage}.json").is_file()

    def discard_checkpoints(self, stage: str) -> None:
        """Moves checkpoints/<stage> aside (its steps were trained from other inputs)."""
        ck = self.workdir / "checkpoints" / stage
        if ck.is_dir():
            aside = ck.with_name(f"{stage}.stale.{int(time.time())}")
            os.replace(ck, aside)
            _say(f"  its checkpoints were moved to {aside}")

    def mark(self, stage: str, seconds: float, outputs=(), inputs: dict | None = None, **info) -> None:
        """Writes the stage's marker, with the sha256 of each output file (paths) and the inputs
        ({name: sha256}) it was computed from."""
        digests = {self._rel(o): atomic.sha256_file(o) for o in outputs}
        _write_json(self.workdir / "stages" / f"{stage}.json",
                    {"stage": stage, "seconds": seconds, **info, "outputs": digests, "inputs": dict(inputs or {})})
        faults.point(f"stage-done:{stage}")

    def params_path(self, name: str) -> pathlib.Path:
        return self.workdir / "params" / f"{name}.msgpack"

    def timings(self) -> dict:
        out = {}
        for p in sorted((self.workdir / "stages").glob("*.json")):
            try:
                d = json.loads(p.read_text())
                out[d["stage"]] = round(float(d["seconds"]), 1)
            except (OSError, ValueError, KeyError, TypeError):
                continue  # an unreadable marker is reported by done()
        return out


def _report_nonfinite(stage: str, tally) -> dict:
    """Says how many non-finite points the readers dropped during a stage; returns the counts."""
    s = tally.summary()
    if s["points"]:
        worst = ", ".join(f"{p} ({n})" for p, n in tally.largest(3))
        _say(f"  WARNING stage {stage}: dropped {s['points']} non-finite points in {s['files']} scan files "
             f"(most: {worst})")
    return s


# ----------------------------------------------------------------------------------- stages
def tree_digest(tree) -> str:
    """sha256 of a pytree's structure and leaf values (dtype, shape and bytes of every leaf, in
    path order): what a stage marker records of the parameters a stage was computed from."""
    import hashlib

    import jax

    h = hashlib.sha256()
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    for path, leaf in leaves:
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _read_json(path: pathlib.Path) -> dict:
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except ValueError:
        return {}


def pretrain_stage(config, run: Run, source_train, source_val, mesh=None):
    from geoadapt_jax import io
    from geoadapt_jax.train import run_pretrain

    if run.done("pretrain"):
        return load_params(run.params_path("pretrain"))
    from geoadapt_jax.train.config import resolve

    _say(f"stage pretrain: {len(source_train)} source scans, {resolve(config, 'pretrain')['epochs']} epochs")
    faults.point("stage-start:pretrain")
    t0 = time.perf_counter()
    with io.count_nonfinite() as tally:
        # Host copies: the training steps donate their state, so device buffers handed to a later
        # stage could be consumed by it.
        params = jax_to_numpy(run_pretrain(stage_config(config, "source"), source_train, source_val, str(run.workdir),
                                           mesh=mesh))
    save_params(run.params_path("pretrain"), params)
    vp = run.workdir / "pretrain_val.json"
    val = _read_json(vp)
    sections = resolved_sections(config)
    run.mark("pretrain", time.perf_counter() - t0, outputs=[run.params_path("pretrain")] + ([vp] if val else []),
             validation=val, config={k: sections[k] for k in ("pretrain", "model", "augment")},
             preprocess=sections["preprocess"]["source"],
             nonfinite_points=_report_nonfinite("pretrain", tally))
    if val:
        _say("  source validation (held-out run, 3 m): untrained R@1 {:.1f}  ->  trained R@1 {:.1f}".format(
            val.get("untrained", {}).get("R@1", float("nan")), val.get("trained", {}).get("R@1", float("nan"))))
    return params


def gcc_stage(config, run: Run, model_params, model_cfg, source_train, mesh=None):
    from geoadapt_jax import io
    from geoadapt_jax.train.gcc_stage import run_gcc_training

    inputs = {"model params": tree_digest(model_params)}
    if run.done("gcc", inputs):
        return load_params(run.params_path("gcc"))
    _say("stage gcc: training the Geometric Consistency Classifier on source pairs (encoder frozen)")
    faults.point("stage-start:gcc")
    t0 = time.perf_counter()
    with io.count_nonfinite() as tally:
        gcc_params = jax_to_numpy(run_gcc_training(stage_config(config, "source"), model_params, model_cfg,
                                                   source_train, str(run.workdir), mesh=mesh))
    save_params(run.params_path("gcc"), gcc_params)
    vp = run.workdir / "gcc_val.json"
    val = _read_json(vp)
    run.mark("gcc", time.perf_counter() - t0, outputs=[run.params_path("gcc")] + ([vp] if val else []), inputs=inputs,
             validation=val, config={"gcc": resolved_sections(config)["gcc"]}, candidates=val.get("candidates"),
             nonfinite_points=_report_nonfinite("gcc", tally))
    return gcc_params


def pseudo_label_stage(config, run: Run, model_params, model_cfg, gcc_params, gcc_cfg, target_view, pre_cfg,
                       mesh=None):
    """Pseudo-labels of an unlabelled target view; returns ``pseudo_labels.PseudoLabels``.

    ``target_view`` is a ``data.UnlabeledView``: nothing here can read target poses.
    """
    import jax

    from geoadapt_jax import distributed, io
    from geoadapt_jax import pseudo_labels as pl
    from geoadapt_jax.embedding import embed_clouds

    out = run.workdir / "pseudo_labels.npz"
    inputs = {"model params": tree_digest(model_params), "gcc params": tree_digest(gcc_params)}
    if run.done("pseudo_label", inputs):
        return pl.PseudoLabels.load(out)
    from geoadapt_jax.train.config import resolve

    p = resolve(config, "pseudo")
    _say(f"stage pseudo_label: {len(target_view)} unlabelled target clouds, top-{p['k']} candidates each")
    faults.point("stage-start:pseudo_label")
    t0 = time.perf_counter()
    with io.count_nonfinite() as tally:
        emb = embed_clouds(model_params, model_cfg, target_view, np.arange(len(target_view)), pre_cfg,
                           batch_size=int(config.embed_batch), seed=int(config.seed), desc="embed target")
    if jax.process_count() > 1:
        # Each process scores its own anchors and writes a part; process 0 merges them.
        pl.pseudo_label_shard(emb["global"], emb["xyz"], emb["local"], emb["mask"], gcc_params, gcc_cfg,
                              str(run.workdir), k=int(p["k"]), alpha_pos=float(p["alpha_pos"]),
                              alpha_neg=float(p["alpha_neg"]), mesh=distributed.local_mesh(),
                              pair_chunk=int(p["pair_chunk"]))
        distributed.sync("pseudo_label_parts")
        if distributed.is_main_process():
            pl.merge_pseudo_label_parts(str(run.workdir), jax.process_count(), str(out))
        distributed.sync("pseudo_label_merged")
        labels = pl.PseudoLabels.load(out)
    else:
        labels = pl.generate_pseudo_labels(emb["global"], emb["xyz"], emb["local"], emb["mask"], gcc_params,
                                           gcc_cfg, k=int(p["k"]), alpha_pos=float(p["alpha_pos"]),
                                           alpha_neg=float(p["alpha_neg"]), pair_chunk=int(p["pair_chunk"]),
                                           progress=True, mesh=mesh)
        labels.save(out)
    run.mark("pseudo_label", time.perf_counter() - t0, outputs=[out], inputs=inputs,
             config={"pseudo": dict(p)}, nonfinite_points=_report_nonfinite("pseudo_label", tally))
    return labels


def adapt_stage(config, run: Run, init_params, target_view, labels, name: str = "adapt", mesh=None):
    """Re-trains encoder + global head on ``labels`` (a ``data.PairLabels`` over the view)."""
    from geoadapt_jax import io
    from geoadapt_jax.train import run_adapt

    inputs = {"initial params": tree_digest(init_params), "labels": labels.fingerprint()}
    if run.done(name, inputs):
        return load_params(run.params_path(name))
    from geoadapt_jax.train.config import resolve

    _say(f"stage {name}: re-training on {len(target_view)} target clouds, {resolve(config, 'adapt')['epochs']} epochs")
    faults.point(f"stage-start:{name}")
    t0 = time.perf_counter()
    with io.count_nonfinite() as tally:
        params = jax_to_numpy(run_adapt(stage_config(config, "target"), target_view, labels, init_params,
                                        str(run.workdir), name=name, mesh=mesh))
    save_params(run.params_path(name), params)
    run.mark(name, time.perf_counter() - t0, outputs=[run.params_path(name)], inputs=inputs,
             config={"adapt": resolved_sections(config)["adapt"]}, nonfinite_points=_report_nonfinite(name, tally))
    return params


# ------------------------------------------------------------------------------- evaluation
@dataclasses.dataclass(frozen=True)
class EvalProtocol:
    """What the evaluate stage measures on a target, chosen once from its runs and splits.

    kind: "inter_sequence" (queries of one run against the database clouds of another, every
      ordered pair of runs; Wild-Places test regions, NCLT's and ALITA's query / database splits)
      or "intra_sequence" (one run: LoGG3D-Net's protocol, a query against every scan at least
      ``time_window`` seconds older).
    rows: [R] target indices evaluated; per row: positions [R, 3] m, run_ids [R], times [R] s,
      query [R] bool, database [R] bool.
    radius: a retrieval is correct within it (m); t_pos / t_neg: precision-recall thresholds (m);
    time_window: seconds (intra-sequence only).
    """

    kind: str
    rows: np.ndarray
    positions: np.ndarray
    run_ids: np.ndarray
    times: np.ndarray
    query: np.ndarray
    database: np.ndarray
    radius: float
    t_pos: float
    t_neg: float
    time_window: float

    def separated(self, i, j) -> np.ndarray:
        """Row pairs that may be a query and its match: other runs (inter-sequence), or at least
        time_window seconds apart (intra-sequence)."""
        if self.kind == "inter_sequence":
            return self.run_ids[i] != self.run_ids[j]
        return np.abs(self.times[i] - self.times[j]) >= self.time_window

    def describe(self, sgv_top_k: int) -> str:
        r = f"{self.radius:g}"
        if self.kind == "intra_sequence":
            return (
                f"Intra-sequence (LoGG3D-Net's protocol; the target has a single run): a query counts only with at "
                f"least {self.time_window:g} s of the run before it, and its database is every scan at least "
                f"{self.time_window:g} s older; it is a revisit if that database holds a scan within {r} m. R@N: of "
                f"the revisit queries, those with a scan within {r} m among their top N (R@1% uses the top "
                f"max(round(S/100), 1) of the S scans). F1-max over 1000 thresholds on the top-1 distance: true "
                f"positive within {self.t_pos:g} m, false positive beyond {self.t_neg:g} m, in between ignored. SGV "
                f"re-ranks the top {sgv_top_k} by v^T M v / N.")
        db_all = bool(self.database.all())
        db = "all of run i" if db_all else "run i's clouds of the database split"
        q = "run j's clouds inside the test regions" if db_all else "run j's clouds of the query split"
        return (
            f"Inter-sequence: every ordered pair of runs (i, j), i != j, that has database and query clouds; "
            f"queries are {q}, the database is {db}; a query is correct if a retrieved database cloud lies within "
            f"{r} m; R@1% uses the top max(round(N_db/100), 1). Recalls are averaged over run pairs. SGV re-ranks "
            f"the top {sgv_top_k} by v^T M v / N.")


def eval_protocol(target, config) -> EvalProtocol:
    """The evaluation protocol of a labelled target (``config.eval``; see ``train.config``).

    Raises ValueError, before any work, when the target has nothing to evaluate: no query or
    no database cloud, or an inter-sequence protocol asked of a single run.
    """
    from geoadapt_jax.train.config import resolve

    e = resolve(config, "eval")
    kind = e["protocol"]
    if kind not in ("auto", "inter_sequence", "intra_sequence"):
        raise ValueError(f"eval.protocol must be 'auto', 'inter_sequence' or 'intra_sequence', got {kind!r}")
    seq = np.asarray(target.sequence)
    if kind == "auto":
        kind = "intra_sequence" if len(np.unique(seq)) == 1 else "inter_sequence"
    splits = target.splits
    name = getattr(target, "name", "target")
    if kind == "inter_sequence":
        q = np.asarray(splits.get("query", np.zeros(0, np.int64)), np.int64)
        db = np.asarray(splits.get("database", np.arange(len(target))), np.int64)
        rows = np.union1d(q, db)
        query, database = np.isin(rows, q), np.isin(rows, db)
        if not query.any():
            raise ValueError(
                f"evaluate: target {name!r} has no query clouds (split 'query' is empty or missing; "
                f"splits: { {k: len(v) for k, v in splits.items()} }). Wild-Places needs its test regions "
                f"(ROOT/<Env>/test_regions.json or the dataset's test_regions argument); NCLT and ALITA name "
                f"their query runs. A single-run target takes --config.eval.protocol=intra_sequence.")
        if len(np.unique(seq[rows])) < 2:
            raise ValueError(f"evaluate: the inter-sequence protocol needs two runs, target {name!r} has one "
                             f"(use --config.eval.protocol=intra_sequence or auto)")
    else:
        rows = np.arange(len(target))
        query = database = np.ones(rows.size, bool)
    tw = e["time_window"]
    if tw is None:
        tw = float((getattr(target, "meta", None) or {}).get("time_window") or 30.0)
    times = np.asarray(target.timestamps, np.float64)[rows]
    if kind == "intra_sequence":
        if len(np.unique(seq)) > 1:
            raise ValueError(f"evaluate: the intra-sequence protocol reads one run, target {name!r} has "
                             f"{len(np.unique(seq))} (use eval.protocol=inter_sequence or auto)")
        query = times - times.min() >= float(tw)
        if not query.any():
            raise ValueError(f"evaluate: target {name!r} spans {np.ptp(times):.1f} s, less than the "
                             f"intra-sequence time window of {float(tw):g} s: no scan can be a query")
    return EvalProtocol(kind, rows, target.positions()[rows], seq[rows], times, query, database,
                        float(e["radius"]), float(e["t_pos"]), float(e["t_neg"]), float(tw))


def _pair_distances(desc, proto: EvalProtocol, rng, max_pairs=20000):
    """L2 descriptor distances of ground-truth positive and negative pairs (Fig. 2): positives
    within t_pos, negatives beyond t_neg, both separated as the protocol's queries and matches."""
    from scipy.spatial import cKDTree

    pos = proto.positions
    qi = np.flatnonzero(proto.query)
    tree = cKDTree(pos[:, :2])
    pos_pairs = []
    for i in qi:
        for j in tree.query_ball_point(pos[i, :2], proto.t_pos):
            if proto.separated(i, j):
                pos_pairs.append((i, j))
    pos_pairs = np.asarray(pos_pairs, np.int64).reshape(-1, 2)
    if len(pos_pairs) > max_pairs:
        pos_pairs = pos_pairs[rng.choice(len(pos_pairs), max_pairs, replace=False)]
    a = rng.choice(qi, size=max(len(pos_pairs), 1) * 2)
    b = rng.integers(0, len(pos), size=a.size)
    far = np.linalg.norm(pos[a, :2] - pos[b, :2], axis=1) >= proto.t_neg
    neg_pairs = np.stack([a[far], b[far]], 1)[: max(len(pos_pairs), 1)]
    d = lambda pp: np.linalg.norm(desc[pp[:, 0]] - desc[pp[:, 1]], axis=1) if len(pp) else np.zeros(0)  # noqa: E731
    return d(pos_pairs), d(neg_pairs)


def _top1_pr(desc, proto: EvalProtocol, top1=None):
    """Precision-recall of top-1 retrieval over every ordered (database run, query run) pair,
    queries pooled (inter-sequence).

    top1: for a method that ranks rather than compares descriptors (SGV, ScanContext), the
    list of (q_rows [Q], db_rows [B], idx [Q] into db_rows, dist [Q]) its rank function saw, one
    per run pair, with dist its top-1 distance (smaller = more alike; -score for SGV); default
    L2 retrieval on ``desc``.
    """
    from geoadapt_jax.eval import retrieval_precision_recall, topk_neighbours

    if top1 is None:
        top1 = []
        run_ids = proto.run_ids
        runs = np.unique(run_ids)
        for i in runs:
            db = np.flatnonzero((run_ids == i) & proto.database)
            if not db.size:
                continue
            for j in runs:
                if i == j:
                    continue
                q = np.flatnonzero((run_ids == j) & proto.query)
                if not q.size:
                    continue
                idx, dist = topk_neighbours(desc[q], desc[db], 1)
                top1.append((q, db, idx[:, 0], dist[:, 0]))
    d1, g1, rev = [], [], []
    pos = proto.positions
    for q, db, idx, dist in top1:
        geo = np.linalg.norm(pos[q, None, :2] - pos[None, db, :2], axis=-1)
        d1.append(np.asarray(dist, np.float64))  # inf (an empty slot): never predicted positive
        g1.append(geo[np.arange(q.size), np.maximum(np.asarray(idx), 0)])
        rev.append(geo.min(axis=1) <= proto.t_pos)
    return retrieval_precision_recall(np.concatenate(d1), np.concatenate(g1), np.concatenate(rev), t_pos=proto.t_pos,
                                      t_neg=proto.t_neg)


def _finite_distance(d) -> np.ndarray:
    """Top-1 distances with empty slots (inf) put just beyond the largest finite one."""
    d = np.asarray(d, np.float64)
    fin = np.isfinite(d)
    return np.where(fin, d, (d[fin].max() + 1.0) if fin.any() else 1.0)


def _evaluate(proto: EvalProtocol, desc=None, inter_rank=None, intra_rank=None) -> dict:
    """One method on the protocol: {"R@1", "R@5", "R@1%", ["F1max"], "curve" (intra only)}."""
    from geoadapt_jax import eval as ev

    if proto.kind == "inter_sequence":
        r = ev.evaluate_inter_sequence(desc, proto.positions, proto.run_ids, proto.query, radius=proto.radius,
                                       rank_fn=inter_rank, database_mask=None if proto.database.all() else proto.database)
        return {k: float(r[k]) for k in ("R@1", "R@5", "R@1%")}
    r = ev.evaluate_intra_sequence(desc, proto.positions, proto.times, time_window=proto.time_window,
                                   revisit_radius=proto.radius, t_neg=proto.t_neg, rank_fn=intra_rank)
    out = {k: float(r[k]) for k in ("R@1", "R@5", "R@1%", "F1max")}
    out["num_queries"], out["num_revisits"] = int(r["num_queries"]), int(r["num_revisits"])
    return {**out, "curve": r["curve"]}


def evaluate_stage(config, run: Run, target, methods_params: dict, model_cfg, pre_cfg, gcc_params, gcc_cfg,
                   labels=None, notes=(), proto: EvalProtocol | None = None):
    """Evaluates every method on the target's evaluation protocol and writes the report."""
    from geoadapt_jax import eval as ev
    from geoadapt_jax import io, report
    from geoadapt_jax import pseudo_labels as pl
    from geoadapt_jax.embedding import embed_clouds
    from geoadapt_jax.train.config import resolve

    faults.point("stage-start:evaluate")
    t0 = time.perf_counter()
    tally = io.count_nonfinite().start()
    e = resolve(config, "eval")
    proto = eval_protocol(target, config) if proto is None else proto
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
        record(name, _evaluate(proto, desc=emb[name]["global"]))

    # SGV re-ranking of the top-k by the SGV score; local features come from the source local
    # decoder, which adaptation leaves untouched, so both re-rankings use the same features.
    # Top-1 of each run pair of the ranking methods (SGV, ScanContext), for their inter-sequence
    # precision-recall curves: {method: [(q_rows, db_rows, idx, dist)]}.
    top1: dict[str, list] = {}
    k_sgv = int(e["sgv_top_k"])
    sgv_note = ""
    if e["sgv"] and "source_only" in emb:
        src = emb["source_only"]
        # SpectralGV's re-ranking: its iterations and feature normalisation, the GCC's d_thr and
        # correspondence count.
        sgv = dict(k=k_sgv, d_thr=float(gcc_cfg.d_thr), num_iters=int(e["sgv_num_iters"]),
                   num_corr=int(gcc_cfg.num_corr), normalize=e["sgv_normalize"])
        sgv_note = (f" SGV: {sgv['num_iters']} power iterations, d_thr {sgv['d_thr']:g} m, the first "
                    f"{sgv['num_corr']} points of the query matched to their nearest neighbours in the candidate's "
                    f"local features, " + ("each feature channel L2-normalised over its cloud's points first "
                                           "(SpectralGV)." if e["sgv_normalize"] == "channels" else
                                           "features as given (no normalisation)."))
        for name in [m for m in ("source_only", "geoadapt") if m in emb]:
            desc = emb[name]["global"]

            def inter_rank(q_rows, db_rows, depth, desc=desc, seen=top1.setdefault(f"{name}_sgv", [])):
                idx, _ = ev.topk_neighbours(desc[q_rows], desc[db_rows], max(depth, k_sgv))
                rr = ev.sgv_rerank(idx, src["xyz"][q_rows], src["local"][q_rows], src["mask"][q_rows],
                                   src["xyz"][db_rows], src["local"][db_rows], src["mask"][db_rows], **sgv)
                seen.append((q_rows, db_rows, rr.rankings[:, 0], -rr.scores[:, 0].astype(np.float64)))
                return rr.rankings[:, :depth]

            def intra_rank(q_rows, db_valid, depth, desc=desc):
                idx, _ = ev.topk_neighbours(desc[q_rows], desc, max(depth, k_sgv), db_valid=db_valid)
                rr = ev.sgv_rerank(idx, src["xyz"][q_rows], src["local"][q_rows], src["mask"][q_rows],
                                   src["xyz"], src["local"], src["mask"], **sgv)
                return rr.rankings[:, :depth], _finite_distance(-rr.scores[:, 0])

            record(f"{name}_sgv", _evaluate(proto, desc, inter_rank=inter_rank, intra_rank=intra_rank))

    if e["scancontext"]:
        sc = ev.scancontext
        sc_cfg = sc.ScanContextConfig(max_range=float(e["scancontext_max_range"]))
        scs = sc.describe_many([target.load(int(i))[:, :3] for i in rows], sc_cfg)

        def sc_inter(q_rows, db_rows, depth, seen=top1.setdefault("scancontext", [])):
            m = sc.retrieve(scs[q_rows], scs[db_rows], sc_cfg, num_candidates=max(depth, sc_cfg.num_candidates))
            seen.append((q_rows, db_rows, np.asarray(m.idx)[:, 0], np.asarray(m.dist, np.float64)[:, 0]))
            return np.asarray(m.idx)[:, :depth]

        def sc_intra(q_rows, db_valid, depth):
            m = sc.retrieve(scs[q_rows], scs, sc_cfg, num_candidates=max(depth, sc_cfg.num_candidates),
                            db_valid=db_valid)
            return np.asarray(m.idx)[:, :depth], _finite_distance(np.asarray(m.dist)[:, 0])

        record("scancontext", _evaluate(proto, scs.reshape(len(scs), -1), inter_rank=sc_inter, intra_rank=sc_intra))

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
            "before": _pair_distances(emb["source_only"]["global"], proto, np.random.default_rng(0)),
            "after": _pair_distances(emb["geoadapt"]["global"], proto, np.random.default_rng(0)),
        }
    if proto.kind == "inter_sequence":
        for name in methods:
            if name not in emb and name not in top1:
                continue
            c = _top1_pr(emb[name]["global"] if name in emb else None, proto, top1.get(name))
            curves[name] = (c.precision, c.recall)
            methods[name]["F1max"] = float(ev.f1_max(c)[0])
    extras["pr_curves"] = {name: curves[name] for name in methods if name in curves}
    if "source_only" in emb:
        extras["pairs"] = _example_pairs(emb["source_only"], proto, gcc_params, gcc_cfg,
                                         k=int(resolve(config, "pseudo")["k"]))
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
    run.mark("evaluate", seconds, outputs=[paths["results"], paths["report"], *paths["plots"]], config={"eval": e},
             protocol=proto.kind, nonfinite_points=nonfinite)
    return results, paths


def pseudo_label_distances(labels, positions):
    """Ground-truth distances of the pseudo-labelled pairs of the anchors kept for training.

    Args:
      labels: ``pseudo_labels.PseudoLabels``.
      positions: [num_clouds, 2|3] float, metres, indexed by cloud id.

    Returns:
      (positives [P], negatives [M]) float64 metres, anchor to candidate (the listed,
      scored negatives), the pairs and distances ``pseudo_labels.statistics`` counts.
    """
    p = np.asarray(positions, np.float64)
    keep = ~np.asarray(labels.excluded, bool)
    d = np.linalg.norm(p[np.asarray(labels.anchors)][:, None, :] - p[np.asarray(labels.candidates)], axis=-1)
    return d[np.asarray(labels.positive, bool) & keep[:, None]], d[np.asarray(labels.negative, bool) & keep[:, None]]


def correspondence_details(gcc_params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, gcc_cfg, others=None) -> dict:
    """The GCC's intermediate results for one pair: matched points, inlier probabilities, beta.

    others: with GCCConfig.context="anchor", (xyz [K, N, 3], feat [K, N, C], mask [K, N]) of a's
    other candidates, the context beta is computed in (required then).

    Returns numpy {"corr_a": [K, 3], "corr_b": [K, 3], "eigenvector": [K], "valid": [K], "beta": ()}.
    """
    import jax.numpy as jnp

    from geoadapt_jax import gcc

    xyz_a, feat_a, mask_a = jnp.asarray(xyz_a), jnp.asarray(feat_a), jnp.asarray(mask_a)
    xyz_b, feat_b, mask_b = jnp.asarray(xyz_b), jnp.asarray(feat_b), jnp.asarray(mask_b)
    idx, valid, d2 = gcc.match_features(feat_a, feat_b, mask_a, mask_b, mutual=gcc_cfg.mutual)
    ra, rb, cm = gcc.select_correspondences(idx, valid, gcc_cfg.num_corr, dist2=d2, method=gcc_cfg.selection)
    ca, cb = xyz_a[ra], xyz_b[rb]
    e = gcc.leading_eigenvector(gcc.consistency_matrix(ca, cb, gcc_cfg.d_thr, cm), gcc_cfg.num_iters, cm)
    if gcc_cfg.context == "anchor":
        if others is None:
            raise ValueError("correspondence_details: GCCConfig.context='anchor' needs the anchor's other candidates")
        cands = {"xyz": jnp.concatenate([xyz_b[None], jnp.asarray(others[0])]),
                 "feat": jnp.concatenate([feat_b[None], jnp.asarray(others[1])]),
                 "mask": jnp.concatenate([mask_b[None], jnp.asarray(others[2])])}
        anchor = {"xyz": xyz_a[None], "feat": feat_a[None], "mask": mask_a[None]}
        beta = gcc.score_candidate_sets(gcc_params, anchor, {k: v[None] for k, v in cands.items()}, gcc_cfg)[0, 0]
    else:
        beta = gcc.pair_likelihood(gcc_params, xyz_a, feat_a, mask_a, xyz_b, feat_b, mask_b, gcc_cfg)
    e = e / jnp.maximum(jnp.max(e), 1e-12)
    return {"corr_a": np.asarray(ca), "corr_b": np.asarray(cb), "eigenvector": np.asarray(e),
            "valid": np.asarray(cm), "beta": float(beta)}


def _example_pairs(emb, proto: EvalProtocol, gcc_params, gcc_cfg, k: int = 50) -> dict:
    """One positive and one negative target pair (across runs, or far apart in time for one run)
    with their correspondences and inlier probabilities, for the report's GCC figure (k: context
    size for context="anchor")."""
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


# ------------------------------------------------------------------------------------ driver
def run_experiment(config, workdir, stages: Sequence[str] | None = None) -> dict | None:
    """Runs the configured stages of one experiment in ``workdir``; returns results (or None
    when ``evaluate`` is not among the stages)."""
    from geoadapt_jax import distributed

    stages = list(stages or [s.strip() for s in str(config.stages).split(",") if s.strip()])
    unknown = sorted(set(stages) - set(ALL_STAGES))
    if unknown:
        raise ValueError(f"unknown stages {unknown}; known: {list(ALL_STAGES)}")
    distributed.initialize(config)
    # Data-parallel over every device there is (GSPMD); a single device runs without a mesh.
    import jax

    mesh = distributed.make_mesh() if jax.device_count() > 1 and config.distributed.get("data_parallel", True) else None
    # One writer per workdir: a second run on it stops here, naming the process that holds it.
    with Run(workdir, lock=distributed.is_main_process()) as run:
        return _run_stages(config, run, stages, mesh)


def _run_stages(config, run: Run, stages: Sequence[str], mesh) -> dict | None:
    from geoadapt_jax.data.mining import mine_pairs
    from geoadapt_jax.train.config import resolve

    t_start = time.perf_counter()
    model_cfg, pre, gcc_cfg = _configs(config)
    _write_json(run.workdir / "config.json", json.loads(config.to_json_best_effort()))

    # Open (and for the simulated default, generate) both datasets before any training.
    source = open_dataset(config.source)
    target = open_dataset(config.target)
    source_train, source_val = _holdout_split(source, list(config.source.get("holdout_runs") or []))
    target_train = target.subset("train")
    target_view = target_train.without_poses()
    _say(f"source {config.source.name}: {len(source_train)} training scans"
         f"{'' if source_val is None else f', {len(source_val)} validation scans'}; "
         f"target {config.target.name}: {len(target_view)} unlabelled training clouds, {len(target)} in all")
    want = set(stages)
    proto = None
    if "evaluate" in want:
        proto = eval_protocol(target, config)  # a target with nothing to evaluate stops here
        _say(f"target evaluation: {proto.kind.replace('_', '-')} protocol, {int(proto.query.sum())} queries over "
             f"{len(np.unique(proto.run_ids))} run(s)")
    if len(target_view) < 2:
        raise ValueError(f"target {config.target.name!r}: {len(target_view)} training clouds (split 'train'); "
                         f"pseudo-labelling needs at least 2")
    need_pre = want & {"pretrain", "gcc", "pseudo_label", "adapt", "supervised", "evaluate"}
    params = pretrain_stage(config, run, source_train, source_val, mesh) if need_pre else None
    gcc_params = None
    if want & {"gcc", "pseudo_label", "adapt", "evaluate"}:
        gcc_params = gcc_stage(config, run, params, model_cfg, source_train, mesh)
    labels = None
    # A stage that ran before (it has a marker) feeds the evaluation; its stage function
    # verifies the marker and recomputes damaged outputs.
    if want & {"pseudo_label", "adapt"} or (want & {"evaluate"} and run.marked("pseudo_label")):
        labels = pseudo_label_stage(config, run, params, model_cfg, gcc_params, gcc_cfg, target_view, pre["target"],
                                    mesh)
        st = labels_summary(labels)
        _say(f"  pseudo-labels: {st['anchors']} anchors, {st['positives']} positives, {st['negatives']} negatives, "
             f"{st['excluded_anchors']} anchors excluded")
    methods = {"source_only": params} if "evaluate" in want else {}
    notes = []
    if want & {"adapt"} or ("evaluate" in want and run.marked("adapt")):
        pair_labels = labels.to_pair_labels(len(target_view), negatives=str(resolve(config, "pseudo")["negatives"]))
        # Anchors the batcher can use: a positive and a negative under the configured negatives rule.
        usable = int(pair_labels.valid_anchors().size)
        tuples = int(resolve(config, "adapt")["tuples_per_batch"])
        if usable < tuples:
            msg = (f"adaptation skipped: only {usable} target anchors have both a pseudo-positive "
                   f"(beta >= {labels.alpha_pos}) and a pseudo-negative (beta <= {labels.alpha_neg}), fewer than one "
                   f"batch of {tuples}; 'geoadapt' below is the source model")
            _say("  WARNING " + msg)
            notes.append(msg)
            methods["geoadapt"] = params
        else:
            methods["geoadapt"] = adapt_stage(config, run, params, target_view, pair_labels, mesh=mesh)
    if "supervised" in want or ("evaluate" in want and run.marked("supervised")):
        # The same pose labels as pre-training's (positives within pos_radius, negatives beyond neg_radius).
        pr = resolve(config, "pretrain")
        gt = mine_pairs(target_train.positions(), float(pr["pos_radius"]), float(pr["neg_radius"]))
        methods["supervised"] = adapt_stage(config, run, params, target_train, gt, name="supervised", mesh=mesh)
    results = None
    if "evaluate" in want:
        results, paths = evaluate_stage(config, run, target, methods, model_cfg, pre["target"], gcc_params, gcc_cfg,
                                        labels, notes=notes, proto=proto)
        _say(f"report: {paths['report']}  results: {paths['results']}  plots: {len(paths['plots'])} in "
             f"{run.workdir / 'plots'}")
    _say(f"done in {time.perf_counter() - t_start:.0f} s")
    return results


def labels_summary(labels) -> dict:
    from geoadapt_jax import pseudo_labels as pl

    return pl.statistics(labels)
