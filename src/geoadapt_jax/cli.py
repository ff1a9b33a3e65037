"""`geoadapt`: the command-line tool for your own robot's data.

    geoadapt describe DIR [--poses FILE]                          what is in a folder of scans
    geoadapt embed    --checkpoint B --data DIR --out FILE.npz    global descriptors
    geoadapt evaluate --checkpoint B --data DIR --poses FILE      intra-sequence F1-max and R@1
    geoadapt adapt    --checkpoint B --data DIR --workdir W       GeoAdapt on unlabelled scans
    geoadapt index    --checkpoint B --data DIR --out edges.g2o   streaming loop closures

B is a bundle (`checkpoints.save_bundle`, or W/bundle written by `geoadapt adapt`) or a training
workdir. Every command preprocesses with the bundle's own settings; passing a different
``--voxel-size`` / ``--num-points`` / ``--min-range`` / ``--max-range`` stops with a message
naming both values before any work. Every result line is printed with its protocol (radius, time
window, top-k, where the ground truth came from).

This module only parses arguments and prints; the work is done by the library.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import os
import sys

import numpy as np

# (beams, top elevation deg, bottom elevation deg), from the sensors' published fields of view.
SENSOR_TABLE = {
    "Velodyne HDL-64E": (64, 2.0, -24.9),
    "Ouster OS1-64": (64, 16.6, -16.6),
    "Velodyne HDL-32E": (32, 10.67, -30.67),
    "Velodyne VLP-16": (16, 15.0, -15.0),
}


def _say(*a):
    print(*a, flush=True)


# ----------------------------------------------------------------------------- sensor layout
_COMMON_BEAMS = (8, 16, 32, 40, 64, 128)


def ring_count(points: np.ndarray) -> int:
    """Rings of a scan stored ring after ring (KITTI, the simulator), from azimuth wrap-arounds.

    A ring that starts at the azimuth seam adds no wrap of its own (wraps = rings - 1); one that
    starts elsewhere crosses the seam once (wraps = rings). Of the two, a common beam count wins.
    """
    az = np.arctan2(points[:, 1], points[:, 0])
    wraps = int(np.sum(np.abs(np.diff(az)) > np.pi))
    return wraps if wraps in _COMMON_BEAMS and wraps + 1 not in _COMMON_BEAMS else wraps + 1


def elevation_peaks(points_list, min_horizontal_range: float = 1.0, bin_deg: float = 0.05):
    """Distinct beam elevations from a histogram of elevation angles -> (count, top, bottom) deg."""
    from scipy.signal import find_peaks

    el = []
    for p in points_list:
        r = np.linalg.norm(p[:, :2], axis=1)
        keep = r > min_horizontal_range
        el.append(np.degrees(np.arctan2(p[keep, 2], r[keep])))
    el = np.concatenate(el) if el else np.zeros(0)
    if el.size < 100:
        return 0, float("nan"), float("nan")
    bins = np.arange(-60.0, 60.0 + bin_deg, bin_deg)
    h, _ = np.histogram(el, bins)
    hs = np.convolve(h, [0.25, 0.5, 0.25], mode="same")
    pk, _ = find_peaks(hs, distance=4, prominence=0.3 * np.median(hs[hs > 0]))
    return int(pk.size), float(np.percentile(el, 99.9)), float(np.percentile(el, 0.1))


def detect_sensor(points_list) -> dict:
    """Estimate beams and vertical field of view; match them to SENSOR_TABLE.

    Ring-ordered scans (consistent azimuth wrap counts) give the beam count directly; otherwise
    the elevation-angle histogram's peaks are counted (less reliable on real scans, where each
    laser's offset from the centre spreads its elevations).
    """
    rings = [ring_count(p) for p in points_list if p.shape[0] > 100]
    peaks, top, bottom = elevation_peaks(points_list)
    ring_ordered = len(rings) > 0 and 8 <= np.median(rings) <= 256 and (np.ptp(rings) <= 0.25 * np.median(rings))
    beams = int(np.median(rings)) if ring_ordered else peaks
    method = "ring order (azimuth wrap-arounds)" if ring_ordered else "elevation-angle histogram peaks"

    def cost(spec):
        b, t, bt = spec
        return abs(np.log2(max(beams, 1) / b)) + (abs(top - t) + abs(bottom - bt)) / 10.0

    best = min(SENSOR_TABLE, key=lambda k: cost(SENSOR_TABLE[k]))
    return {"beams": beams, "method": method, "histogram_peaks": peaks, "top_deg": top, "bottom_deg": bottom,
            "match": best, "match_cost": float(cost(SENSOR_TABLE[best]))}


# ----------------------------------------------------------------------------- helpers
def _load_data(args, with_poses: bool):
    from geoadapt_jax.data import load_folder

    poses = getattr(args, "poses", None) if with_poses else None
    return load_folder(args.data if hasattr(args, "data") else args.dir, poses=poses, times=getattr(args, "times", None),
                       suffix=getattr(args, "suffix", None))


def _bundle(args, fields=("voxel_size", "num_points", "min_range", "max_range")):
    """The --checkpoint bundle; the preprocessing `fields` given on the command line must equal its."""
    from geoadapt_jax.checkpoints import bundle_summary, check_preprocessing, load_bundle

    b = load_bundle(args.checkpoint)
    _say(f"model: {bundle_summary(b)}")
    wanted = {k: getattr(args, k) for k in fields if getattr(args, k, None) is not None}
    if wanted:
        check_preprocessing(b, dataclasses.replace(b.preprocess_cfg, **wanted))
    return b


def _add_data_args(p, poses: bool = True):
    p.add_argument("--data", required=True, help="folder of scans (.bin KITTI float32 x4, .pcd, .ply, .npy)")
    p.add_argument("--times", default=None, help="optional times file, one time (s) a line (default: file names)")
    p.add_argument("--suffix", default=None, help="scan file suffix when the folder holds several kinds")
    if poses:
        p.add_argument("--poses", default=None, help="pose file: KITTI rows (3x4 T_world_sensor) or CSV t,x,y,z,qx,qy,qz,qw")


def _add_model_args(p, retarget: bool = False):
    p.add_argument("--checkpoint", required=True, help="bundle folder (or a training workdir)")
    p.add_argument("--batch-size", type=int, default=8)
    for name, typ in (("voxel-size", float), ("num-points", int), ("min-range", float), ("max-range", float)):
        settable = retarget and name != "num-points"
        p.add_argument(f"--{name}", type=typ, default=None,
                       help=("the target's value, written into the adapted bundle" if settable else
                             "must equal the bundle's value (checked before any work)") + "; default: the bundle's")


# ----------------------------------------------------------------------------- describe
def cmd_describe(args) -> int:
    from tqdm.auto import tqdm

    ds = _load_data(args, with_poses=True)
    n = len(ds)
    pick = np.unique(np.linspace(0, n - 1, min(n, args.max_scans)).round().astype(int))
    counts, ranges, v01, v05, sample = [], [], [], [], []
    for i in tqdm(pick, desc="reading scans", unit="scan"):
        p = ds.load(i)
        p = p[np.isfinite(p[:, :3]).all(axis=1)]
        counts.append(p.shape[0])
        r = np.linalg.norm(p[:, :3], axis=1)
        ranges.append(np.percentile(r, [1, 50, 99]) if r.size else np.full(3, np.nan))
        v01.append(np.unique(np.floor(p[:, :3] / 0.1).astype(np.int64), axis=0).shape[0])
        v05.append(np.unique(np.floor(p[:, :3] / 0.5).astype(np.int64), axis=0).shape[0])
        if len(sample) < 5:
            sample.append(p)
    counts, ranges = np.asarray(counts), np.asarray(ranges)
    dt = np.diff(ds.timestamps)
    _say(f"folder: {args.dir}  ({n} scans; statistics over {pick.size} evenly spaced)")
    _say(f"time span: {ds.timestamps[-1] - ds.timestamps[0]:.1f} s, median {np.median(dt) if dt.size else float('nan'):.3f} s between scans")
    _say(f"points per scan: min {counts.min():,}  median {int(np.median(counts)):,}  max {counts.max():,}")
    _say(f"range (m): 1st pct {np.nanmedian(ranges[:, 0]):.1f}, median {np.nanmedian(ranges[:, 1]):.1f}, "
         f"99th pct {np.nanmedian(ranges[:, 2]):.1f}")
    _say(f"density: median occupied voxels per scan {int(np.median(v01)):,} at 0.1 m, {int(np.median(v05)):,} at 0.5 m")
    s = detect_sensor(sample)
    _say(f"sensor layout: {s['beams']} beams by {s['method']}; elevation {s['bottom_deg']:.1f} to {s['top_deg']:.1f} deg; "
         f"closest match {s['match']} {SENSOR_TABLE[s['match']]} (mismatch cost {s['match_cost']:.2f}; < 0.5 is a good match)")
    if ds.poses is not None:
        pos = ds.positions()
        t = ds.timestamps
        from scipy.spatial import cKDTree

        pairs = cKDTree(pos).query_pairs(args.radius, output_type="ndarray")
        if pairs.size:
            pairs = pairs[np.abs(t[pairs[:, 0]] - t[pairs[:, 1]]) > args.time_window]
        scans = np.unique(pairs.max(axis=1) if pairs.size else np.zeros(0, int))
        length = float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1)))
        _say(f"trajectory: {length:.1f} m; revisits: {pairs.shape[0]} pairs, {scans.size} scans with an older scan "
             f"within {args.radius} m [protocol: radius {args.radius} m, separated by more than {args.time_window} s; "
             f"ground truth: {args.poses}]")
    else:
        _say("revisits: no poses given (--poses FILE to count them)")
    return 0


# ----------------------------------------------------------------------------- embed
def cmd_embed(args) -> int:
    from geoadapt_jax.embedding import embed_clouds

    b = _bundle(args)
    ds = _load_data(args, with_poses=False)
    emb = embed_clouds(b.params, b.model_cfg, ds, np.arange(len(ds)), b.preprocess_cfg, batch_size=args.batch_size,
                       with_local=False, keep_clouds=False, desc="embed")
    from geoadapt_jax import atomic

    out = os.path.abspath(args.out)
    with atomic.open_for_write(out) as f:
        np.savez(f, descriptors=emb["global"], timestamps=ds.timestamps,
                 files=np.asarray([os.path.basename(p) for p in ds.paths]))
    _say(f"wrote {out}: descriptors [{emb['global'].shape[0]}, {emb['global'].shape[1]}] float32, timestamps, files "
         f"[protocol: preprocessing of the bundle, voxel {b.preprocess_cfg.voxel_size} m, {b.preprocess_cfg.num_points} points]")
    return 0


# ----------------------------------------------------------------------------- evaluate
def cmd_evaluate(args) -> int:
    from geoadapt_jax.embedding import embed_clouds
    from geoadapt_jax.eval import evaluate_intra_sequence

    if args.poses is None:
        _say("evaluate needs ground truth: pass --poses FILE (KITTI rows of T_world_sensor or CSV t,x,y,z,qx,qy,qz,qw)")
        return 2
    b = _bundle(args)
    ds = _load_data(args, with_poses=True)
    emb = embed_clouds(b.params, b.model_cfg, ds, np.arange(len(ds)), b.preprocess_cfg, batch_size=args.batch_size,
                       with_local=False, keep_clouds=False, desc="embed")
    r = evaluate_intra_sequence(emb["global"], ds.positions(), ds.timestamps, time_window=args.time_window,
                                revisit_radius=args.radius)
    _say(f"F1max {r['F1max']:.3f}  R@1 {r['R@1']:.2f}%  ({r['num_queries']} queries, {r['num_revisits']} revisits) "
         f"[protocol: intra-sequence, top-1 by L2 among scans at least {args.time_window} s older, revisit radius "
         f"{args.radius} m, false positive beyond 20 m, F1 over 1000 thresholds; ground truth: {args.poses}]")
    return 0


# ----------------------------------------------------------------------------- adapt
def adapt_config(bundle, args):
    """The experiment-config view `pipeline.pseudo_label_stage` / `adapt_stage` read: the typed
    "pseudo" and "adapt" sections from the arguments (defaults and checks of train.config), the
    bundle's model and preprocessing (for both domains), default augmentation."""
    from geoadapt_jax.data.augment import AugmentConfig
    from geoadapt_jax.train import config as tc

    pseudo = tc.typed_section({"pseudo": dict(k=int(args.k), alpha_pos=float(args.alpha_pos),
                                              alpha_neg=float(args.alpha_neg), pair_chunk=int(args.pair_chunk),
                                              negatives=str(getattr(args, "negatives", "listed")))}, "pseudo")
    adapt = dict(epochs=int(args.epochs), lr=float(args.lr), decay_epochs=tuple(int(e) for e in args.decay_epochs),
                 tuples_per_batch=int(args.tuples_per_batch), seed=int(args.seed))
    if args.steps_per_epoch is not None:
        adapt["steps_per_epoch"] = int(args.steps_per_epoch)
    stage = tc.AdaptStageConfig(tc.typed_section({"adapt": adapt}, "adapt"), bundle.model_cfg, bundle.preprocess_cfg,
                                AugmentConfig())
    return tc.experiment_config(seed=int(args.seed), embed_batch=int(args.batch_size), model=stage.model,
                                preprocess={"target": stage.preprocess, "source": stage.preprocess},
                                augment=stage.augment, pseudo=pseudo, adapt=stage.adapt)


def _retargeted_bundle(args):
    """The bundle for `geoadapt adapt`, or None after a message (bad values): its voxel size and
    ranges may be set to the target's (the adapted bundle then records them, as the pipeline
    adapts a source model to a target's preprocessing); the number of points, the model's input
    size, must equal the bundle's (`_bundle` checks it)."""
    b = _bundle(args, fields=("num_points",))
    target = {k: float(getattr(args, k)) for k in ("voxel_size", "min_range", "max_range") if getattr(args, k) is not None}
    if not target:
        return b
    try:
        new = dataclasses.replace(b.preprocess_cfg, **target)
    except ValueError as exc:  # PreprocessConfig's own checks
        print(f"geoadapt adapt: the target preprocessing needs voxel size > 0 and 0 <= min range < max range "
              f"({exc})", file=sys.stderr, flush=True)
        return None
    if new != b.preprocess_cfg:
        _say(f"target preprocessing: voxel {new.voxel_size} m, range {new.min_range}-{new.max_range} m (the bundle's: "
             f"voxel {b.preprocess_cfg.voxel_size} m, range {b.preprocess_cfg.min_range}-{b.preprocess_cfg.max_range} m)")
    return b._replace(preprocess_cfg=new)


def cmd_adapt(args) -> int:
    from geoadapt_jax import pipeline
    from geoadapt_jax.data import load_folder

    b = _retargeted_bundle(args)
    if b is None:
        return 2
    if b.gcc_params is None:
        _say(f"{args.checkpoint}: the bundle has no GCC; adaptation needs the classifier trained on a labelled source")
        return 2
    # Adaptation never reads poses, even when a pose file lies in the folder.
    view = load_folder(args.data, poses=None, times=args.times, suffix=args.suffix).without_poses()
    k = min(int(args.k), len(view) - 1)
    if k < 1:
        _say(f"{args.data}: adaptation needs at least 2 scans, found {len(view)}")
        return 2
    args.k = k
    config = adapt_config(b, args)
    # The workdir's lock is held from the first output to the bundle: a second `geoadapt adapt`
    # (or an experiment) on it stops at once, naming this process.
    with pipeline.Run(args.workdir) as run:
        return _adapt_in(run, args, b, view, config, k)


def _adapt_in(run, args, b, view, config, k) -> int:
    from geoadapt_jax import pipeline, pseudo_labels
    from geoadapt_jax.checkpoints import save_bundle

    labels = pipeline.pseudo_label_stage(config, run, b.params, b.model_cfg, b.gcc_params, b.gcc_cfg, view, b.preprocess_cfg)
    st = pseudo_labels.statistics(labels)
    _say(f"pseudo-labels: {st['anchors']} anchors, {st['positives']} positives, {st['negatives']} negatives, "
         f"{st['excluded_anchors']} excluded [protocol: top-{k} by L2, beta >= {args.alpha_pos} positive, "
         f"<= {args.alpha_neg} negative; no ground truth read]")
    if st["anchors"] == 0:
        _say("no anchor has both a positive and a negative: nothing to re-train on (lower --alpha-pos, raise --alpha-neg, "
             "or check the GCC with `geoadapt index`); the bundle is copied unchanged")
        params = b.params
    else:
        pair_labels = labels.to_pair_labels(len(view), negatives=str(config.pseudo.negatives))
        params = pipeline.adapt_stage(config, run, b.params, view, pair_labels, gcc_params=b.gcc_params)
    out = save_bundle(os.path.join(args.workdir, "bundle"), b.model_cfg, b.preprocess_cfg, params, b.gcc_cfg, b.gcc_params,
                      meta={"adapted_from": b.path, "target_folder": os.path.abspath(args.data), "epochs": int(args.epochs),
                            "pseudo_labels": st})
    _say(f"wrote adapted bundle {out}")
    return 0


# ----------------------------------------------------------------------------- index
def _guards_from_args(args):
    from geoadapt_jax.index import GuardConfig

    if args.no_guards:
        return GuardConfig.off()
    base = GuardConfig()
    wanted = {name: getattr(args, name) for name in ("min_fitness", "max_rmse", "min_inliers", "min_spread", "min_support",
                                                     "min_support_fraction", "support_window", "min_support_span", "ratio")
              if getattr(args, name) is not _DEFAULT}
    if args.absolute:
        wanted["relative"] = False
    return dataclasses.replace(base, **wanted)


def _guards_text(g, reference=None) -> str:
    on = [f"{n} {getattr(g, n)}" for n in ("min_inliers", "min_spread") if getattr(g, n) is not None]
    rel = f" x odometry's {{:.3g}}" if g.relative else ""
    ref = reference if reference is not None else (float("nan"), float("nan"))
    if g.min_fitness is not None:
        on.append(f"min_fitness {g.min_fitness}" + rel.format(ref[0]))
    if g.max_rmse is not None:
        on.append(f"max_rmse {g.max_rmse}" + (rel.format(ref[1]) + " m" if g.relative else " m"))
    if g.ratio is not None:
        on.append(f"ratio {g.ratio}")
    if g.consistency:
        on.append(f"support >= {g.min_support} and >= {g.min_support_fraction:.0%} of linked neighbours within "
                  f"{g.support_window} s ({g.support_t} m + {g.support_t_per_m} m/m, {g.support_r_deg} deg)"
                  + (f", spanning >= {g.min_support_span} s" if g.min_support_span is not None else ""))
    return ", ".join(on) if on else "none (beta alone)"


def cmd_index(args) -> int:
    from tqdm.auto import tqdm

    from geoadapt_jax.index import LoopClosureIndex, best_per_query, closure_covariance, search_closures, write_g2o
    from geoadapt_jax.registration import RegistrationConfig

    if args.search is not None and not (np.isfinite(args.search) and args.search > 0):
        _say(f"--search must be a distance in metres > 0, saw {args.search}")
        return 2
    b = _bundle(args)
    # The index is fed from the pose-free view: nothing it decides can read ground truth.
    view = _load_data(args, with_poses=False).without_poses()
    if b.gcc_params is None:
        _say(f"{args.checkpoint}: the bundle has no GCC; the index verifies candidates with it (train one on a labelled source)")
        return 2
    if args.pr_curve and not args.poses:
        _say("--pr-curve needs ground truth to score the curve: pass --poses FILE")
        return 2
    if args.refine_reference and not args.poses:
        _say("--refine-reference refines ground truth: pass --poses FILE")
        return 2
    if not (np.isfinite(args.reference_window) and args.reference_window >= 0):
        _say(f"--reference-window must be a number of seconds >= 0, saw {args.reference_window}")
        return 2
    guards = _guards_from_args(args)
    idx = LoopClosureIndex(b, time_window=args.time_window, top_k=args.top_k, beta_threshold=args.beta_threshold,
                           features=args.features, registration=RegistrationConfig(), icp=args.icp, guards=guards,
                           measure_floor=args.measure_floor)
    for i in tqdm(range(len(view)), desc="index", unit="scan"):
        idx.add_and_query(view.load(i), float(view.timestamps[i]))
    decisions = idx.decisions()
    closures = best_per_query([d.closure for d in decisions if d.accepted])
    if args.search is not None:
        bar = tqdm(total=len(closures), desc="search", unit="closure")
        closures = search_closures(idx, closures, search=args.search, progress=lambda n, _: bar.update(n - bar.n))
        bar.close()
    cov = closure_covariance(idx, closures) if args.information == "landscape" else None
    count = write_g2o(args.out, closures, sigma_t=args.sigma_t, sigma_r_deg=args.sigma_r, translation_cov=cov)
    if args.save_index:
        idx.save(args.save_index)
    rejected = [d for d in decisions if not d.accepted]
    if args.verbose:
        for d in rejected:
            c = d.closure
            _say(f"rejected closure {c.query_id} -> {c.candidate_id} (beta {c.beta:.3f}): {d.reason}")
    odo = idx.odometry
    ref = odo.reference()
    _say(f"wrote {count} loop closures to {args.out} ({len(view)} scans, {idx.bytes_per_scan:,} bytes a stored scan; "
         f"{len(decisions)} candidates at beta >= {args.beta_threshold}, {len(rejected)} rejected by the guards"
         + (f"; odometry chained {int(odo.ok.sum())} of {max(len(view) - 1, 0)} consecutive scans, median fitness "
            f"{ref[0]:.3f}, RMSE {ref[1]:.3f} m" if guards.needs_odometry else "")
         + f") [protocol: top-{args.top_k} by L2 excluding scans within {args.time_window} s, accepted at beta >= "
         f"{args.beta_threshold} and guards: {_guards_text(guards, ref)}; {args.features} local features"
         f"{', ICP' if args.icp else ''}"
         + (f"; each closure re-aligned by a search within {args.search} m / 2 deg on the stored clouds, then ICP"
            if args.search is not None else "")
         + ("; each edge's x, y information from its own fitness landscape (floor sigma_t)"
            if args.information == "landscape" else f"; information {args.sigma_t} m / {args.sigma_r} deg for every edge")
         + "; no ground truth used]")
    by_guard = {}
    for d in rejected:
        for g in d.failed:
            by_guard[g] = by_guard.get(g, 0) + 1
    if by_guard:
        _say("rejections by guard (a candidate may fail several): " + ", ".join(f"{g} {n}" for g, n in sorted(by_guard.items())))
    if args.poses:
        _score_index(args, idx, view, closures, decisions, cov)
    return 0


def _score_index(args, idx, view, closures, decisions, cov=None) -> None:
    """Evaluation after every decision is made: the poses are read here and only here."""
    from geoadapt_jax import atomic
    from geoadapt_jax.closure_eval import (closure_errors, ground_truth_check, plot_pr_curves, pr_curve, revisit_queries,
                                           score_closures)
    from geoadapt_jax.index import GUARD_NAMES, GuardConfig, best_per_query

    ds = _load_data(args, with_poses=True)
    if len(ds) != len(view) or not np.array_equal(ds.timestamps, view.timestamps):
        raise ValueError(f"{args.poses}: the labelled folder does not match the scans indexed ({len(ds)} vs {len(view)})")
    poses, ts = ds.poses, ds.timestamps
    hz = bool(args.horizontal)
    rev = revisit_queries(poses[:, : 2 if hz else 3, 3], ts, args.radius, args.time_window)
    s = score_closures(closures, poses, ts, args.radius, args.time_window, revisits=rev, horizontal=hz)
    gt = f"ground truth: {args.poses}" + ("; distances in x, y only" if hz else "")
    _say(f"closures: {s['closures']}: {100 * s['precision']:.1f}% within {args.radius} m ({s['true']}), "
         f"{100 * s['frac_between']:.1f}% {args.radius}-20 m ({s['between']}), {100 * s['frac_false']:.1f}% beyond 20 m "
         f"({s['false']}) [protocol: best closure per scan, distance between the two scans' positions; {gt}]")
    _say(f"recall: {s['recalled']} of {s['revisit_queries']} revisit queries ({100 * s['recall']:.1f}%) have a closure within "
         f"{args.radius} m [protocol: a revisit query has a scan within {args.radius} m at least {args.time_window} s older]")
    _say(f"true closures: translation error median {s['t_err_median']:.3f} m, p90 {s['t_err_p90']:.3f} m; rotation error "
         f"median {s['r_err_median']:.2f} deg, p90 {s['r_err_p90']:.2f} deg; {100 * s['frac_accurate']:.1f}% within 0.3 m "
         f"and 2 deg [protocol: against inv(P_query) P_candidate]")
    pl = s["planar"]
    _say(f"true closures, horizontal part (x, y, yaw): translation error median {pl['t_err_median']:.3f} m, p90 "
         f"{pl['t_err_p90']:.3f} m; yaw error median {pl['r_err_median']:.2f} deg, p90 {pl['r_err_p90']:.2f} deg; "
         f"{100 * pl['frac_accurate']:.1f}% within 0.3 m and 2 deg [protocol: height, roll and pitch left out]")
    # Inaccurate true closures: is the estimate or the ground truth off? (Which puts the clouds on each other.)
    dist_c, te_c, re_c = closure_errors(closures, poses, planar=True, horizontal=hz)
    off = [c for c, d, te, re in zip(closures, dist_c, te_c, re_c) if d <= args.radius and (te > 0.3 or re > 2.0)]
    check = None
    if off:
        fe, fg = ground_truth_check(off, poses, idx.stored_cloud)
        check = {"inaccurate": len(off), "estimate_fits_better": int(np.sum(fe > fg)),
                 "fitness_estimate_median": float(np.median(fe)), "fitness_ground_truth_median": float(np.median(fg))}
        _say(f"ground-truth check: of the {len(off)} true closures outside 0.3 m / 2 deg (horizontal part), "
             f"{check['estimate_fits_better']} put the two clouds on each other better with the estimated transform than "
             f"with the ground truth's (median fitness {check['fitness_estimate_median']:.3f} vs "
             f"{check['fitness_ground_truth_median']:.3f}) [protocol: x, y, yaw of both transforms, clouds flattened, "
             f"inliers within 0.3 m]")
    refined = _score_refined(args, closures, dist_c, poses, ts, ds, cov) if args.refine_reference else None
    # What each guard did: the candidates it rejected, by ground-truth distance.
    per_guard = {}
    dist, _, _ = closure_errors([d.closure for d in decisions], poses, horizontal=hz)
    for g in GUARD_NAMES:
        hit = np.array([g in d.failed for d in decisions], bool)
        if hit.any():
            per_guard[g] = {"rejected": int(hit.sum()), "true": int(np.sum(hit & (dist <= args.radius))),
                            "false": int(np.sum(hit & (dist > 20.0)))}
    if per_guard:
        _say("guards rejected (true within 3 m / false beyond 20 m): " + ", ".join(
            f"{g} {v['rejected']} ({v['true']}/{v['false']})" for g, v in per_guard.items()))
    beta_only = score_closures(idx.loop_closures(guards=GuardConfig.off()), poses, ts, args.radius, args.time_window,
                               revisits=rev, horizontal=hz)
    _say(f"beta alone (no guards): {beta_only['closures']} closures, {beta_only['false']} beyond 20 m, recall "
         f"{100 * beta_only['recall']:.1f}%")
    report = {"scores": s, "beta_only": beta_only, "per_guard": per_guard, "scans": len(view), "ground_truth_check": check,
              "refined_reference": refined}
    if args.pr_curve:
        lo = idx.measure_floor
        grid = np.unique(np.concatenate([np.linspace(lo, 1.0, 11)[:-1], [idx.beta_threshold, 0.97, 0.99, 0.995, 0.999]]))
        grid = grid[(grid >= lo) & (grid < 1.0)]
        curves = {
            "beta + guards": pr_curve(lambda t: best_per_query([d.closure for d in idx.decisions(t) if d.accepted]), grid,
                                      poses, ts, args.radius, args.time_window, horizontal=hz),
            "beta alone": pr_curve(lambda t: best_per_query([d.closure for d in idx.decisions(t, GuardConfig.off())]), grid,
                                   poses, ts, args.radius, args.time_window, horizontal=hz),
        }
        plot_pr_curves(curves, args.pr_curve, mark=idx.beta_threshold,
                       title=f"{os.path.basename(os.path.normpath(args.data))}: closures over the beta threshold")
        report["pr_curve"] = curves
        _say(f"wrote precision-recall curve {args.pr_curve} ({grid.size} thresholds from {lo:.2f}; beta + guards and beta alone)")
    if args.eval_json:
        atomic.write_json(args.eval_json, report, indent=1)


def _score_refined(args, closures, dist, poses, ts, ds, cov=None) -> dict:
    """The true closures' horizontal errors against the refined reference (closure_eval.refine_reference),
    and how many lie within the 95% ellipse of the x, y information their edges state."""
    from tqdm.auto import tqdm

    from geoadapt_jax.closure_eval import planar_errors, refine_reference
    from geoadapt_jax.index import translation_information

    is_true = np.asarray(dist) <= args.radius
    true = [c for c, t in zip(closures, is_true) if t]
    bar = tqdm(total=len(true), desc="reference", unit="pair")
    ref = refine_reference([(c.query_id, c.candidate_id) for c in true], poses, ts, lambda i: ds.load(i)[:, :3],
                           window=args.reference_window, progress=lambda n, _: bar.update(n - bar.n))
    bar.close()
    est = np.stack([np.asarray(c.T_query_candidate, np.float64) for c in true]) if true else np.zeros((0, 4, 4))
    te, re = planar_errors(est, ref["T"])
    moved, _ = planar_errors(ref["T"], ref["T_ground_truth"])
    ok = (te <= 0.3) & (re <= 2.0)
    det = ref["determined"]

    def stats(m):
        n = int(m.sum())
        pct = (lambda x, q: float(np.percentile(x[m], q)) if n else float("nan"))
        return {"closures": n, "accurate": int(ok[m].sum()), "frac_accurate": float(ok[m].mean()) if n else float("nan"),
                "t_err_median": pct(te, 50), "t_err_p90": pct(te, 90), "r_err_median": pct(re, 50), "r_err_p90": pct(re, 90)}

    # The edges' stated x, y covariance (write_g2o's: sigma_t^2 or the landscape's, floored at it).
    stated = np.tile(np.eye(2) * args.sigma_t ** 2, (len(true), 1, 1)) if cov is None else np.asarray(cov)[is_true]
    inv = translation_information(stated, args.sigma_t)
    err = est[:, :2, 3] - ref["T"][:, :2, 3]
    inside = np.einsum("ni,nij,nj->n", err, inv, err) <= 5.991  # chi-square, 2 dof, 95%
    allm = np.ones(len(true), bool)
    out = {"all": stats(allm), "determined": stats(det), "undetermined": stats(~det),
           "reference_moved_median": float(np.median(moved)) if len(true) else float("nan"),
           "reference_moved_p90": float(np.percentile(moved, 90)) if len(true) else float("nan"),
           "fitness_median": float(np.median(ref["fitness"])) if len(true) else float("nan"),
           "fitness_ground_truth_median": float(np.median(ref["fitness_ground_truth"])) if len(true) else float("nan"),
           "window": args.reference_window,
           "pairs": [[int(c.query_id), int(c.candidate_id)] for c in true], "determined_mask": det.tolist(),
           "T": ref["T"].tolist(),
           "t_err": te.tolist(), "r_err": re.tolist(),
           "within_stated_ellipse": {"determined": float(inside[det].mean()) if det.any() else float("nan"),
                                     "undetermined": float(inside[~det].mean()) if (~det).any() else float("nan"),
                                     "information": args.information}}
    a, d, u = out["all"], out["determined"], out["undetermined"]
    _say(f"true closures against the refined reference (horizontal part): {100 * a['frac_accurate']:.1f}% within 0.3 m and "
         f"2 deg ({a['accurate']} of {a['closures']}), translation error median {a['t_err_median']:.3f} m, p90 "
         f"{a['t_err_p90']:.3f} m, yaw error median {a['r_err_median']:.2f} deg; "
         + (f"where the clouds determine the reference {100 * d['frac_accurate']:.1f}% ({d['accurate']} of {d['closures']}), "
            f"where they do not (a shift of more than 1 m fits as well) {100 * u['frac_accurate']:.1f}% ({u['accurate']} of "
            f"{u['closures']})" if u["closures"] else f"the clouds determine every reference")
         + f" [protocol: submaps of the "
         f"scans within {args.reference_window} s placed with the poses' local motion, search within 2.5 m / 3 deg of the "
         f"poses' transform then ICP, never seeing the estimate; the reference moved the poses' transform by a median "
         f"{out['reference_moved_median']:.3f} m (p90 {out['reference_moved_p90']:.3f} m) and raised the submaps' "
         f"fitness from {out['fitness_ground_truth_median']:.3f} to {out['fitness_median']:.3f}]")
    el = out["within_stated_ellipse"]
    if len(true):
        _say(f"true closures within the 95% ellipse of their edges' x, y information ({args.information}): "
             f"{100 * el['determined']:.1f}% where the reference is determined"
             + (f", {100 * el['undetermined']:.1f}% where it is not" if (~det).any() else "")
             + " [protocol: error against the refined reference, chi-square 2 dof]")
    return out


# ----------------------------------------------------------------------------- parser
_DEFAULT = object()  # "not given": the GuardConfig default stands


def _opt_float(v: str):
    return None if v.lower() in ("off", "none") else float(v)


def _opt_int(v: str):
    return None if v.lower() in ("off", "none") else int(v)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="geoadapt", description="GeoAdapt place recognition on your own LiDAR data.")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("describe", help="scans, points, range, density, sensor layout, revisits")
    d.add_argument("dir")
    d.add_argument("--poses", default=None)
    d.add_argument("--times", default=None)
    d.add_argument("--suffix", default=None)
    d.add_argument("--max-scans", type=int, default=200, help="scans read for the statistics (evenly spaced)")
    d.add_argument("--radius", type=float, default=3.0)
    d.add_argument("--time-window", type=float, default=30.0)
    d.set_defaults(fn=cmd_describe)

    e = sub.add_parser("embed", help="global descriptors of every scan")
    _add_model_args(e)
    _add_data_args(e, poses=False)
    e.add_argument("--out", required=True)
    e.set_defaults(fn=cmd_embed)

    v = sub.add_parser("evaluate", help="intra-sequence F1-max and R@1 (needs poses)")
    _add_model_args(v)
    _add_data_args(v)
    v.add_argument("--time-window", type=float, default=30.0)
    v.add_argument("--radius", type=float, default=3.0)
    v.set_defaults(fn=cmd_evaluate)

    a = sub.add_parser("adapt", help="pseudo-label an unlabelled folder and re-train (poses never read)")
    _add_model_args(a, retarget=True)
    _add_data_args(a, poses=False)
    a.add_argument("--workdir", required=True)
    a.add_argument("--epochs", type=int, default=40)
    a.add_argument("--lr", type=float, default=1e-4)
    a.add_argument("--decay-epochs", type=int, nargs="*", default=[25])
    a.add_argument("--steps-per-epoch", type=int, default=None)
    a.add_argument("--tuples-per-batch", type=int, default=8)
    a.add_argument("--k", type=int, default=50, help="candidates per scan for pseudo-labels")
    a.add_argument("--alpha-pos", type=float, default=0.95)
    a.add_argument("--alpha-neg", type=float, default=0.2)
    a.add_argument("--negatives", choices=("listed", "unretrieved"), default="listed",
                   help="listed: negatives are candidates with beta <= alpha-neg (the paper); unretrieved: also every "
                        "cloud outside an anchor's top-k candidates")
    a.add_argument("--pair-chunk", type=int, default=256)
    a.add_argument("--seed", type=int, default=0)
    a.set_defaults(fn=cmd_adapt)

    x = sub.add_parser("index", help="stream the folder through a loop-closure index, write g2o edges")
    _add_model_args(x)
    _add_data_args(x, poses=False)
    x.add_argument("--out", required=True, help="g2o edge file")
    x.add_argument("--time-window", type=float, default=30.0)
    x.add_argument("--top-k", type=int, default=20)
    x.add_argument("--beta-threshold", type=float, default=0.7,
                   help="GCC beta a candidate needs before the guards check it (with --no-guards use 0.95)")
    x.add_argument("--features", choices=("model", "fpfh"), default="model")
    x.add_argument("--icp", action="store_true", help="refine the transforms of candidates at or above the measuring floor "
                                                     "with ICP (the fitness and RMSE guards then measure the refined one)")
    x.add_argument("--search", type=float, default=None, metavar="METRES",
                   help="re-align each accepted closure before writing it: a search within METRES m and 2 deg of its "
                        "transform on the two stored clouds, then ICP (for roads whose structure repeats along them; "
                        "changes the transforms, never which closures; default off)")
    x.add_argument("--information", choices=("fixed", "landscape"), default="fixed",
                   help="fixed: every edge's information from --sigma-t / --sigma-r; landscape: its x, y block from how "
                        "far the closure slides on its stored clouds at almost no cost in fitness (long along a road that "
                        "looks the same along itself), floored at --sigma-t")
    x.add_argument("--sigma-t", type=float, default=0.2, help="metres, translation sigma of the g2o information")
    x.add_argument("--sigma-r", type=float, default=2.0, help="degrees, rotation sigma of the g2o information")
    x.add_argument("--save-index", default=None, help="also save the index to this folder")
    x.add_argument("--measure-floor", type=float, default=None,
                   help="candidates with beta at or above it get ICP and fitness (default: the beta threshold); lower it "
                        "for a --pr-curve reaching lower thresholds (costs time, changes no decision)")
    g = x.add_argument_group("guards (thresholds of index.GuardConfig; 'off' switches one off)")
    g.add_argument("--no-guards", action="store_true", help="accept on beta alone")
    g.add_argument("--min-fitness", type=_opt_float, default=_DEFAULT, help="ICP fitness, fraction of points aligned")
    g.add_argument("--max-rmse", type=_opt_float, default=_DEFAULT, help="metres, ICP inlier RMSE")
    g.add_argument("--min-inliers", type=_opt_int, default=_DEFAULT, help="GCC inlier correspondences of the transform")
    g.add_argument("--min-spread", type=_opt_float, default=_DEFAULT, help="metres, the inliers' spread across the ground")
    g.add_argument("--min-support", type=_opt_int, default=_DEFAULT,
                   help="agreeing closures of neighbouring queries (0 or off: no consistency check)")
    g.add_argument("--min-support-fraction", type=float, default=_DEFAULT,
                   help="fraction of the neighbour closures linked by odometry that must agree")
    g.add_argument("--absolute", action="store_true",
                   help="read --min-fitness / --max-rmse as absolute numbers, not relative to the index's odometry")
    g.add_argument("--support-window", type=float, default=_DEFAULT, help="seconds, what a neighbouring query is")
    g.add_argument("--min-support-span", type=_opt_float, default=_DEFAULT,
                   help="seconds the query and its agreeing neighbours' queries must span (off: no span check)")
    g.add_argument("--ratio", type=_opt_float, default=_DEFAULT, help="second-candidate ratio on ICP fitness (default off)")
    x.add_argument("--verbose", action="store_true", help="print every rejected closure with its reason")
    x.add_argument("--poses", default=None,
                   help="score the closures against these poses after they are decided (never read before): "
                        "precision, recall, transform errors")
    x.add_argument("--radius", type=float, default=3.0, help="metres, a true closure and the revisit radius (with --poses)")
    x.add_argument("--horizontal", action="store_true",
                   help="with --poses: distances between scans in x, y only (2.5D clouds such as BEV images, or a "
                        "ground truth whose height drifts between visits)")
    x.add_argument("--refine-reference", action="store_true",
                   help="with --poses: also score the true closures' horizontal transforms against a reference re-measured "
                        "from the clouds (submaps placed with the poses' local motion, aligned by a search around the "
                        "poses' transform that never sees the estimate); for ground truth that disagrees between passes")
    x.add_argument("--reference-window", type=float, default=1.0,
                   help="seconds: a reference submap holds the scans this close in time to the closure's scan")
    x.add_argument("--pr-curve", default=None, help="PNG: precision-recall over the beta threshold (needs --poses)")
    x.add_argument("--eval-json", default=None, help="also write the --poses numbers (and curve) to this JSON file")
    x.set_defaults(fn=cmd_index)
    return p


def main(argv=None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad input)."""
    from geoadapt_jax import io
    from geoadapt_jax.atomic import WriteError
    from geoadapt_jax.checkpoints import PreprocessingMismatchError
    from geoadapt_jax.data import DatasetNotFoundError
    from geoadapt_jax.io import DataFormatError
    from geoadapt_jax.locking import FolderBusyError

    args = build_parser().parse_args(argv)
    from geoadapt_jax.allocator import tune_allocator

    try:
        tune_allocator()  # before JAX runs anything (geoadapt_jax.allocator)
    except ValueError as exc:
        print(f"geoadapt {args.command}: {exc}", file=sys.stderr, flush=True)
        return 2
    try:
        with _warnings_to_stderr(args.command), io.count_nonfinite() as tally:
            rc = int(args.fn(args) or 0)
    except (PreprocessingMismatchError, DatasetNotFoundError, DataFormatError, FileNotFoundError, WriteError,
            FolderBusyError) as exc:
        print(f"geoadapt {args.command}: {exc}", file=sys.stderr, flush=True)
        return 2
    s = tally.summary()
    if s["points"]:
        print(f"geoadapt {args.command}: warning: dropped {s['points']} non-finite points (NaN or inf) in {s['files']} "
              f"scan files, each named above; the rest of each scan was used", file=sys.stderr, flush=True)
    return rc


class _WarningFormatter(logging.Formatter):
    def __init__(self, command: str):
        super().__init__()
        self.command = command

    def format(self, record):
        return f"geoadapt {self.command}: warning: {record.getMessage()}"


@contextlib.contextmanager
def _warnings_to_stderr(command: str):
    """The library's warnings (a scan's dropped non-finite points, a damaged checkpoint step, a
    lock taken over) as one line each on stderr while a command runs."""
    logger = logging.getLogger("geoadapt_jax")
    h = logging.StreamHandler(sys.stderr)
    h.setLevel(logging.WARNING)
    h.setFormatter(_WarningFormatter(command))
    propagate = logger.propagate
    logger.addHandler(h)
    logger.propagate = False  # other libraries install handlers on the root logger: say it once
    try:
        yield
    finally:
        logger.removeHandler(h)
        logger.propagate = propagate

if __name__ == "__main__":
    sys.exit(main())
