"""Dataset adapters: one loader per benchmark layout, each returning a ``ScanDataset``.

Every loader checks the whole layout first (directories, scan files, pose files) and raises
``DatasetNotFoundError`` naming the path it looked at, the layout it expected and where the
dataset comes from, before reading any pose or scan. Scans are never read here: the dataset
holds paths and a reader. Protocol choices (splits, association tolerances, test regions) are
explained per dataset in docs/datasets.md.

File formats are decoded by ``geoadapt_jax.io``; this module only knows where files live and
how the benchmarks split them.
"""

from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path
from typing import Sequence

import numpy as np

from geoadapt_jax.data.dataset import DatasetNotFoundError, Reader, ScanDataset

__all__ = [
    "KITTI_SEQUENCES",
    "MULRAN_SEQUENCES",
    "NCLT_EVAL",
    "NCLT_TRAIN",
    "load_alita",
    "load_folder",
    "load_kitti",
    "load_kitti_bev",
    "load_mulran",
    "load_nclt",
    "load_synthetic",
    "load_wild_places",
    "test_region_splits",
]

KITTI_SEQUENCES = tuple(f"{i:02d}" for i in range(11))
MULRAN_SEQUENCES = ("DCC/01", "DCC/02", "Riverside/01", "Riverside/03")
NCLT_TRAIN = ("2012-01-08", "2012-01-15")
NCLT_EVAL = ("2012-11-04", "2012-11-16", "2012-11-17", "2012-12-01", "2013-02-23", "2013-04-05")
KITTI_FRAME_PERIOD_S = 0.1  # 10 Hz Velodyne, used when times.txt is absent

log = logging.getLogger(__name__)


def _io():
    # Imported lazily: the package must import even where io is being rebuilt, and this keeps
    # import of geoadapt_jax.data cheap.
    from geoadapt_jax import io

    return io


def _missing(dataset: str, looked_at, problem: str, layout: str, source: str) -> DatasetNotFoundError:
    return DatasetNotFoundError(
        f"{dataset}: {problem} (looked at {looked_at}).\nExpected layout:\n{layout}\n"
        f"Where it comes from: {source}"
    )


def _refuse_unfinished(root: Path, dataset: str) -> None:
    """A simulated dataset whose generation has not finished is never read as if it were whole."""
    meta_file = root / "meta.json"
    if not meta_file.is_file():
        return
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, ValueError):
        return  # not the generator's meta.json; the loader judges the folder
    if isinstance(meta, dict) and "generator_version" in meta and meta.get("complete") is False:
        raise DatasetNotFoundError(
            f"{dataset}: {root} holds a simulated dataset whose generation has not finished ({meta_file} says "
            f"complete: false; it was interrupted, or another process is still writing it). Run the experiment "
            f"(or geoadapt_jax.data.synthetic.generate_dataset) again with the same settings to finish it.")


def _by_stamp(scans, dtype, error):
    """(scans sorted by the timestamp their names hold, the timestamps [S] of ``dtype``); a name
    that is no number raises ``error()`` (a DatasetNotFoundError naming the folder)."""
    try:
        parse = float if np.issubdtype(dtype, np.floating) else int
        stamps = np.array([parse(p.stem) for p in scans], dtype)
    except ValueError:
        raise error() from None
    order = np.argsort(stamps)
    return [scans[i] for i in order], stamps[order]


def _files(d: Path, suffix: str) -> list[Path]:
    return [p for p in d.iterdir() if p.is_file() and p.suffix.lower() == suffix] if d.is_dir() else []


def _present(dataset: str, standard: Sequence[str], is_present, looked_at: str, what: str, layout: str,
             source: str) -> tuple[tuple[str, ...], list[str]]:
    """The runs of a standard list that exist (at least one), and the missing ones (logged)."""
    present = tuple(s for s in standard if is_present(s))
    missing = [s for s in standard if s not in present]
    if not present:
        raise _missing(dataset, looked_at, f"none of the standard {what} {list(standard)} found", layout, source)
    if missing:
        log.info("%s: %s %s not found, using the %d present: %s", dataset, what, missing, len(present), list(present))
    return present, missing


def _numeric_sort(paths: list[Path]) -> list[Path]:
    def k(p):
        try:
            return (0, float(p.stem), p.name)
        except ValueError:
            return (1, 0.0, p.name)

    return sorted(paths, key=k)


def _associate(scan_t, pose_t, max_dt, what):
    """Nearest pose for each scan timestamp: (pose index [S], ok [S] bool).

    A run where no scan finds a pose is an error (wrong clock unit or wrong pose file), not
    something to drop silently.
    """
    io = _io()
    scan_t, pose_t = np.asarray(scan_t), np.asarray(pose_t)
    idx, ok = io.associate_nearest(scan_t, pose_t, max_dt)
    if not np.any(ok):
        raise io.DataFormatError(
            f"{what}: no pose within {max_dt} s of any of its {scan_t.size} scans (scans "
            f"{scan_t.min():.6f}..{scan_t.max():.6f} s, poses {pose_t.min():.6f}..{pose_t.max():.6f} s)"
        )
    return np.asarray(idx, np.int64), np.asarray(ok, bool)


def _test_region_array(regions) -> np.ndarray | None:
    if regions is None:
        return None
    r = np.asarray(regions, np.float64).reshape(-1, 3) if len(regions) else np.zeros((0, 3))
    if np.any(r[:, 2] <= 0):
        raise ValueError(f"test regions must be [x, y, radius] with radius > 0, got {r.tolist()}")
    return r


def test_region_splits(positions: np.ndarray, regions, train_buffer: float = 0.0) -> dict[str, np.ndarray]:
    """Wild-Places-style splits from test regions (discs in the world xy plane).

    Args:
      positions: [S, 2|3] metres; regions: [[x, y, radius], ...] world frame, metres.
      train_buffer: extra metres around each region also kept out of training.

    Returns:
      {"train": outside every region (+ buffer), "query": inside any region,
       "database": every scan (each run's database is all of it)}.
    """
    pos = np.asarray(positions, np.float64)[:, :2]
    r = _test_region_array(regions)
    if r is None or r.shape[0] == 0:
        inside = near = np.zeros(pos.shape[0], bool)
    else:
        dist = np.linalg.norm(pos[:, None, :] - r[None, :, :2], axis=-1)  # [S, R]
        inside = np.any(dist <= r[:, 2], axis=1)
        near = np.any(dist <= r[:, 2] + train_buffer, axis=1)
    return {
        "train": np.flatnonzero(~near),
        "query": np.flatnonzero(inside),
        "database": np.arange(pos.shape[0]),
    }


# ------------------------------------------------------------------------------------ KITTI
KITTI_LAYOUT = """  ROOT/sequences/XX/velodyne/%06d.bin   float32 x, y, z, reflectance (XX = 00 .. 10)
  ROOT/sequences/XX/calib.txt           with a 'Tr:' line (velodyne -> cam0)
  ROOT/sequences/XX/poses.txt  or  ROOT/poses/XX.txt   12 floats a line (cam0 poses)
  ROOT/sequences/XX/times.txt           optional, seconds (else 0.1 s a frame)"""
KITTI_SOURCE = (
    "KITTI Vision Benchmark Suite, odometry benchmark (cvlibs.net): 'velodyne laser data', "
    "'calibration files' and 'ground truth poses' archives (or SemanticKITTI's poses.txt)"
)


def load_kitti(root, sequences: Sequence[str | int] | None = None, name: str = "kitti") -> ScanDataset:
    """KITTI odometry (the source protocol uses all 11 sequences 00-10; one run each).

    ``sequences=None``: those of 00-10 that are present (a ``sequences/XX/velodyne/`` folder; at
    least one), the others listed in ``meta["missing_sequences"]``; named sequences must all
    exist. Scans are frame-numbered; poses and times are indexed by the frame number in the file
    name, so a folder holding only some frames of a sequence works. Splits: {"train": all}.
    """
    root = Path(root)
    _refuse_unfinished(root, "KITTI")
    missing: list[str] = []
    if sequences is None:
        seqs, missing = _present(
            "KITTI", KITTI_SEQUENCES, lambda s: (root / "sequences" / s / "velodyne").is_dir(),
            f"{root / 'sequences' / KITTI_SEQUENCES[0] / 'velodyne'} .. {KITTI_SEQUENCES[-1]}", "sequences",
            KITTI_LAYOUT, KITTI_SOURCE)
    else:
        seqs = tuple(f"{int(s):02d}" if str(s).isdigit() else str(s) for s in sequences)
    plan = []
    for s in seqs:
        d = root / "sequences" / s
        scans = _files(d / "velodyne", ".bin")
        if not scans:
            raise _missing("KITTI", d / "velodyne", f"no .bin scans for sequence {s}", KITTI_LAYOUT, KITTI_SOURCE)
        pose_file = next((p for p in (d / "poses.txt", root / "poses" / f"{s}.txt") if p.is_file()), None)
        calib = d / "calib.txt"
        if pose_file is not None and not calib.is_file():
            raise _missing("KITTI", calib, f"poses found for sequence {s} but no calib.txt", KITTI_LAYOUT, KITTI_SOURCE)
        try:
            frames = np.array([int(p.stem) for p in scans], np.int64)
        except ValueError:
            raise _missing("KITTI", d / "velodyne", "scan names must be frame numbers (%06d.bin)", KITTI_LAYOUT, KITTI_SOURCE) from None
        order = np.argsort(frames)
        plan.append((s, d, [scans[i] for i in order], frames[order], pose_file, calib))
    has = [p[4] is not None for p in plan]
    if any(has) and not all(has):
        lacking = [p[0] for p in plan if p[4] is None]
        raise _missing("KITTI", root, f"sequences {lacking} have no poses while others do", KITTI_LAYOUT, KITTI_SOURCE)

    io = _io()
    paths, ts, seq, poses = [], [], [], []
    for k, (s, d, scans, frames, pose_file, calib) in enumerate(plan):
        times_file = d / "times.txt"
        times = io.read_kitti_times(times_file) if times_file.is_file() else None
        if pose_file is not None:
            p = io.read_kitti_poses(pose_file, calib)
            if frames[-1] >= len(p):
                raise io.DataFormatError(f"{pose_file}: {len(p)} poses, but scan frame {frames[-1]} exists in {d / 'velodyne'}")
            poses.append(p[frames])
        if times is not None:
            if frames[-1] >= len(times):
                raise io.DataFormatError(f"{times_file}: {len(times)} times, but scan frame {frames[-1]} exists")
            ts.append(np.asarray(times, np.float64)[frames])
        else:
            ts.append(frames * KITTI_FRAME_PERIOD_S)
        paths += [str(x) for x in scans]
        seq.append(np.full(len(scans), k, np.int64))
    n = len(paths)
    return ScanDataset(
        name=name,
        paths=paths,
        timestamps=np.concatenate(ts),
        sequence=np.concatenate(seq),
        names=seqs,
        reader=io.read_kitti_bin,
        splits={"train": np.arange(n)},
        poses=np.concatenate(poses) if all(has) else None,
        meta={"preset": "kitti", "eval_radius": 3.0, "time_window": 30.0, "missing_sequences": missing},
    )


# -------------------------------------------------------------------------------- KITTI BEV
KITTI_BEV_LAYOUT = """  ROOT/imgs/%06d.png   one 151 x 151 8-bit grey occupancy image per Velodyne scan (frame number)
  ROOT/pose.txt        one row per image in frame order: 12 floats, row-major 3x4 T_world_velo"""
KITTI_BEV_SOURCE = ("BEVPlace's published KITTI odometry BEV images (one folder per sequence, e.g. "
                    "KITTI/05/imgs and KITTI/05/pose.txt)")


def load_kitti_bev(root, name: str | None = None, poses=True, stride: int = 1) -> ScanDataset:
    """One KITTI sequence as BEV occupancy images (BEVPlace's format): a one-run dataset.

    Each image is read by ``io.read_bev_png`` as a 2.5D cloud in the velodyne frame; poses are
    pose.txt's T_world_velo (indexed by the frame number in the file name, so a folder holding
    only some frames works); times are frame x 0.1 s (KITTI's Velodyne runs at 10 Hz and the
    images carry no clock). Splits: {"train": all}; evaluated with the intra-sequence protocol
    (3 m, 30 s). ``name`` defaults to "kitti_bev_<folder name>". ``poses``: True reads ROOT/pose.txt
    when present, False reads none (an unlabelled run), or the path of another pose file.
    ``stride``: keep every stride-th image (by file order; frame numbers, poses and times kept).
    """
    root = Path(root)
    img_dir, pose_file = root / "imgs", root / "pose.txt"
    scans = _files(img_dir, ".png")
    if not scans:
        raise _missing("KITTI BEV", img_dir, "no .png images", KITTI_BEV_LAYOUT, KITTI_BEV_SOURCE)
    try:
        frames = np.array([int(p.stem) for p in scans], np.int64)
    except ValueError:
        raise _missing("KITTI BEV", img_dir, "image names must be frame numbers (%06d.png)", KITTI_BEV_LAYOUT,
                       KITTI_BEV_SOURCE) from None
    if int(stride) < 1:
        raise ValueError(f"load_kitti_bev: stride must be a positive integer, got {stride!r}")
    order = np.argsort(frames)[:: int(stride)]
    scans, frames = [scans[i] for i in order], frames[order]
    io = _io()
    if poses is not True and poses is not False:
        pose_file = Path(poses)
        if not pose_file.is_file():
            raise _missing("KITTI BEV", pose_file, "poses file not found", KITTI_BEV_LAYOUT, KITTI_BEV_SOURCE)
    want_poses = poses is not False and pose_file.is_file()
    poses = None
    if want_poses:
        poses = io.read_bev_poses(pose_file)
        if frames[-1] >= len(poses):
            raise io.DataFormatError(f"{pose_file}: {len(poses)} poses, but image frame {frames[-1]} exists in {img_dir}")
        poses = poses[frames]
    n = len(scans)
    return ScanDataset(
        name=name or "kitti_bev_" + (re.sub(r"\W+", "_", root.name) or "seq"),
        paths=[str(p) for p in scans],
        timestamps=frames * KITTI_FRAME_PERIOD_S,
        sequence=np.zeros(n, np.int64),
        names=(root.name,),
        reader=io.read_bev_png,
        splits={"train": np.arange(n)},
        poses=poses,
        meta={"preset": "kitti_bev", "eval_radius": 3.0, "time_window": 30.0},
    )


# ----------------------------------------------------------------------------------- MulRan
MULRAN_LAYOUT = """  ROOT/<Env>/<NN>/Ouster/<timestamp_ns>.bin   float32 x, y, z, intensity
  ROOT/<Env>/<NN>/global_pose.csv              ts_ns + 12 floats (3x4 base pose), no header
  (<Env>/<NN> may also be <Env>/<Env>_<NN>, <Env><NN> or <Env>_<NN>; Ouster/ may sit under sensor_data/)"""
MULRAN_SOURCE = "MulRan dataset (sites.google.com/view/mulran-pr): Ouster point clouds and global_pose.csv per sequence"


def _mulran_dir(root: Path, seq: str) -> tuple[Path, Path] | None:
    env, _, num = seq.partition("/")
    for d in (root / env / num, root / env / f"{env}_{num}", root / f"{env}{num}", root / f"{env}_{num}"):
        for scans in (d / "Ouster", d / "sensor_data" / "Ouster"):
            if scans.is_dir():
                return d, scans
    return None


def load_mulran(root, sequences: Sequence[str] | None = None, max_dt: float = 0.1, name: str = "mulran") -> ScanDataset:
    """MulRan (LoGG3D-Net's training sequences by default), one run per sequence.

    ``sequences=None``: those of ``MULRAN_SEQUENCES`` (DCC/01, DCC/02, Riverside/01,
    Riverside/03) that are present (at least one), the others listed in
    ``meta["missing_sequences"]``; named sequences must all exist. Each scan takes the global
    pose nearest in time (within ``max_dt`` seconds; scans without one are dropped and counted in
    ``meta["dropped_without_pose"]``), composed with the fixed base-to-lidar extrinsic:
    T_world_lidar = T_world_base @ T_base_lidar. Splits: {"train": all}.
    """
    root = Path(root)
    _refuse_unfinished(root, "MulRan")
    missing: list[str] = []
    if sequences is None:
        sequences, missing = _present("MulRan", MULRAN_SEQUENCES, lambda s: _mulran_dir(root, s) is not None,
                                      f"{root}/<Env>/<NN>/Ouster", "sequences", MULRAN_LAYOUT, MULRAN_SOURCE)
    plan = []
    for s in sequences:
        found = _mulran_dir(root, s)
        if found is None:
            raise _missing("MulRan", root / s, f"no Ouster/ folder for sequence {s}", MULRAN_LAYOUT, MULRAN_SOURCE)
        d, scan_dir = found
        scans = _files(scan_dir, ".bin")
        if not scans:
            raise _missing("MulRan", scan_dir, f"no .bin scans for sequence {s}", MULRAN_LAYOUT, MULRAN_SOURCE)
        if not (d / "global_pose.csv").is_file():
            raise _missing("MulRan", d / "global_pose.csv", f"no global_pose.csv for sequence {s}", MULRAN_LAYOUT, MULRAN_SOURCE)
        try:
            stamps = np.array([int(p.stem) for p in scans], np.int64)
        except ValueError:
            raise _missing("MulRan", scan_dir, "scan names must be integer nanosecond timestamps", MULRAN_LAYOUT, MULRAN_SOURCE) from None
        order = np.argsort(stamps)
        # Seconds for the association; the pose file sits beside the scans' folder.
        plan.append((s, [scans[i] for i in order], stamps[order] * 1e-9, d / "global_pose.csv"))

    io = _io()

    def read_poses(path):
        # to_lidar: T_world_lidar = T_world_base @ T_base_lidar (io.MULRAN_T_BASE_LIDAR).
        pose_ns, pose = io.read_mulran_poses(path, to_lidar=True)
        return np.asarray(pose_ns) * 1e-9, pose

    return _timestamped_runs("MulRan", plan, read_poses, max_dt, name, io.read_mulran_bin,
                             {"preset": "mulran", "eval_radius": 3.0, "time_window": 90.0,
                              "missing_sequences": missing})


# ------------------------------------------------------------------------------------- NCLT
NCLT_LAYOUT = """  ROOT/<date>/velodyne_sync/<utime>.bin    8 bytes a point (<HHHBB)
  ROOT/<date>/groundtruth_<date>.csv  or  ROOT/ground_truth/groundtruth_<date>.csv  or  ROOT/groundtruth_<date>.csv
  (<date> like 2012-01-08; utime in microseconds)"""
NCLT_SOURCE = "The University of Michigan North Campus Long-Term (NCLT) dataset (robots.engin.umich.edu/nclt): 'Velodyne' (velodyne_sync) and 'Ground Truth Pose' archives"


def load_nclt(
    root,
    train: Sequence[str] | None = None,
    eval: Sequence[str] | None = None,  # noqa: A002 - the protocol's own word
    database: Sequence[str] | None = None,
    max_dt: float = 0.1,
    name: str = "nclt",
) -> ScanDataset:
    """NCLT: train runs and evaluation runs (one run per date).

    ``train=None`` / ``eval=None``: the dates of ``NCLT_TRAIN`` / ``NCLT_EVAL`` that are present
    (a ``<date>/velodyne_sync/`` folder): at least one training date and two evaluation dates
    (a database and a query); the missing ones are listed in ``meta["missing_dates"]``. Named
    dates must all exist. Splits: "train" = the train dates; "database" = the ``database`` dates
    (default: the first evaluation date); "query" = the other evaluation dates; "eval" = all
    evaluation dates. Scans take the ground-truth pose nearest in time (within ``max_dt`` s;
    others dropped). Poses are the Velodyne's, T_world_velodyne = T_world_body @
    ``io.NCLT_T_BODY_VELODYNE`` (world: NCLT's NED frame), so they move the scans (in the
    Velodyne frame) onto the world.
    """
    root = Path(root)
    _refuse_unfinished(root, "NCLT")
    missing: list[str] = []
    has = lambda d: (root / d / "velodyne_sync").is_dir()  # noqa: E731
    if train is None:
        train, gone = _present("NCLT", NCLT_TRAIN, has, f"{root}/<date>/velodyne_sync", "training dates",
                               NCLT_LAYOUT, NCLT_SOURCE)
        missing += gone
    if eval is None:
        eval, gone = _present("NCLT", NCLT_EVAL, has, f"{root}/<date>/velodyne_sync", "evaluation dates",
                              NCLT_LAYOUT, NCLT_SOURCE)
        missing += gone
        if len(eval) < 2:
            raise _missing("NCLT", root, f"only one evaluation date present ({eval[0]}); evaluation needs two of "
                           f"{list(NCLT_EVAL)}, the first as database and the others as queries",
                           NCLT_LAYOUT, NCLT_SOURCE)
    train, eval = tuple(train), tuple(eval)
    database = tuple(database) if database is not None else tuple(eval[:1])
    dates = tuple(dict.fromkeys(tuple(train) + tuple(eval)))
    unknown = [d for d in database if d not in eval]
    if unknown:
        raise ValueError(f"load_nclt: database dates {unknown} are not evaluation dates {tuple(eval)}")
    plan = []
    for date in dates:
        scan_dir = root / date / "velodyne_sync"
        scans = _files(scan_dir, ".bin")
        if not scans:
            raise _missing("NCLT", scan_dir, f"no .bin scans for {date}", NCLT_LAYOUT, NCLT_SOURCE)
        cands = (root / date / f"groundtruth_{date}.csv", root / "ground_truth" / f"groundtruth_{date}.csv", root / f"groundtruth_{date}.csv")
        gt = next((c for c in cands if c.is_file()), None)
        if gt is None:
            raise _missing("NCLT", cands[0], f"no ground truth for {date}", NCLT_LAYOUT, NCLT_SOURCE)
        scans, stamps = _by_stamp(scans, np.int64, lambda: _missing(
            "NCLT", scan_dir, "scan names must be integer microsecond utimes", NCLT_LAYOUT, NCLT_SOURCE))
        plan.append((date, scans, stamps, gt))

    io = _io()
    paths, ts, seq, poses, dropped = [], [], [], [], 0
    for k, (date, scans, stamps, gt) in enumerate(plan):
        utime, pose = io.read_nclt_poses(gt)
        pose = pose @ io.NCLT_T_BODY_VELODYNE  # T_world_body -> T_world_velodyne
        idx, ok = _associate(stamps * 1e-6, np.asarray(utime) * 1e-6, max_dt, f"{gt} ({date})")
        dropped += int((~ok).sum())
        paths += [str(scans[i]) for i in np.flatnonzero(ok)]
        ts.append(stamps[ok] * 1e-6)
        seq.append(np.full(int(ok.sum()), k, np.int64))
        poses.append(pose[idx[ok]])
    sequence = np.concatenate(seq)
    in_dates = lambda ds: np.flatnonzero(np.isin(sequence, [dates.index(d) for d in ds]))  # noqa: E731
    return ScanDataset(
        name=name,
        paths=paths,
        timestamps=np.concatenate(ts),
        sequence=sequence,
        names=dates,
        reader=io.read_nclt_bin,
        splits={
            "train": in_dates(train),
            "database": in_dates(database),
            "query": in_dates([d for d in eval if d not in database]),
            "eval": in_dates(eval),
        },
        poses=np.concatenate(poses),
        meta={"preset": "nclt", "eval_radius": 3.0, "dropped_without_pose": dropped, "missing_dates": missing},
    )


# ------------------------------------------------------------------------------------ ALITA
ALITA_LAYOUT = """  ROOT/TRAIN/<run>/<name>.pcd        (or ROOT/TRAIN/<run>/pcd/<name>.pcd)
  ROOT/DATABASE/<val>/<name>.pcd     ROOT/QUERY/<val>/<name>.pcd     (<val> = val_5 by default)
  one pose a scan: <name>.npy beside the .pcd, or in a sibling poses/ folder
  (x, y, z, roll, pitch, yaw, timestamp)"""
ALITA_SOURCE = "ALITA (the UGV part of the 'General Place Recognition' city-scale challenge; github.com/MetaSLAM/ALITA)"


def _alita_group(d: Path) -> list[tuple[Path, Path]] | None:
    scan_dir = d / "pcd" if (d / "pcd").is_dir() else d
    scans = _files(scan_dir, ".pcd")
    if not scans:
        return None
    out = []
    for p in _numeric_sort(scans):
        cands = (p.with_suffix(".npy"), scan_dir.parent / "poses" / (p.stem + ".npy"))
        pose = next((c for c in cands if c.is_file()), None)
        if pose is None:
            raise _missing("ALITA", cands[0], f"no pose file for scan {p.name}", ALITA_LAYOUT, ALITA_SOURCE)
        out.append((p, pose))
    return out


def load_alita(root, val: str = "val_5", name: str = "alita") -> ScanDataset:
    """ALITA with the authors' splits: "train" (TRAIN runs), "database", "query" (``val``).

    Runs: each TRAIN sub-folder, then DATABASE/<val>, then QUERY/<val>; each run in time order.
    """
    root = Path(root)
    _refuse_unfinished(root, "ALITA")
    groups = []
    train_dir = root / "TRAIN"
    if train_dir.is_dir():
        runs = sorted(p for p in train_dir.iterdir() if p.is_dir())
        direct = _alita_group(train_dir)
        if direct:
            groups.append(("TRAIN", "train", direct))
        for r in runs:
            if r.name in ("pcd", "poses"):
                continue
            g = _alita_group(r)
            if g:
                groups.append((f"TRAIN/{r.name}", "train", g))
    if not any(g[1] == "train" for g in groups):
        raise _missing("ALITA", train_dir, "no training scans", ALITA_LAYOUT, ALITA_SOURCE)
    for part, split in (("DATABASE", "database"), ("QUERY", "query")):
        g = _alita_group(root / part / val)
        if not g:
            raise _missing("ALITA", root / part / val, f"no {split} scans", ALITA_LAYOUT, ALITA_SOURCE)
        groups.append((f"{part}/{val}", split, g))

    io = _io()
    paths, ts, seq, poses, splits = [], [], [], [], {"train": [], "database": [], "query": []}
    for k, (run, split, files) in enumerate(groups):
        read = [io.read_alita_pose(pose) for _, pose in files]
        t = np.array([r[1] for r in read], np.float64)
        order = np.argsort(t, kind="stable")
        start = len(paths)
        paths += [str(files[i][0]) for i in order]
        ts.append(t[order])
        poses.append(np.stack([read[i][0] for i in order]))
        seq.append(np.full(len(files), k, np.int64))
        splits[split].append(np.arange(start, len(paths)))
    return ScanDataset(
        name=name,
        paths=paths,
        timestamps=np.concatenate(ts),
        sequence=np.concatenate(seq),
        names=tuple(g[0] for g in groups),
        reader=Reader(io.read_pcd),
        splits={k: np.concatenate(v) for k, v in splits.items()},
        poses=np.concatenate(poses),
        meta={"preset": "alita", "eval_radius": 5.0},
    )


# ------------------------------------------------------------------------------ Wild-Places
WILD_PLACES_LAYOUT = """  v2: ROOT/<Env>/<run>/Clouds_downsampled/<timestamp>.pcd + ROOT/<Env>/<run>/poses_aligned.csv
  v3: ROOT/<V-01..K-04>/Clouds_downsampled/<time>.bin + ROOT/<run>/submap_poses.csv  (or under ROOT/<Env>/)
  (<Env> = Venman or Karawatha; poses: timestamp, x, y, z, qx, qy, qz, qw)
  test regions (needed for evaluation): the test_regions argument, or test_regions.json beside the runs
  (v2: ROOT/<Env>/test_regions.json, v3: ROOT/test_regions.json; [[x, y, radius], ...], metres)"""
WILD_PLACES_SOURCE = "Wild-Places (CSIRO Data61, data.csiro.au; github.com/csiro-robotics/Wild-Places)"


def _wild_places_runs(root: Path, env: str, version: str) -> tuple[Path, list[tuple[str, Path, Path, str]]]:
    prefix = env[0].upper() + "-"
    bases = [root / env, root] if root.name != env else [root]
    for base in bases:
        if not base.is_dir():
            continue
        runs = []
        for r in sorted(p for p in base.iterdir() if p.is_dir() and (p / "Clouds_downsampled").is_dir()):
            if base == root and root.name != env and not r.name.startswith(prefix):
                continue  # a v3 root holds both environments side by side
            v = "v2" if (r / "poses_aligned.csv").is_file() else "v3" if (r / "submap_poses.csv").is_file() else None
            if v is None:
                raise _missing("Wild-Places", r, "run without poses_aligned.csv (v2) or submap_poses.csv (v3)", WILD_PLACES_LAYOUT, WILD_PLACES_SOURCE)
            if version not in ("auto", v):
                continue
            poses = r / ("poses_aligned.csv" if v == "v2" else "submap_poses.csv")
            runs.append((r.name, r / "Clouds_downsampled", poses, v))
        if runs:
            return base, runs
    raise _missing("Wild-Places", root / env, f"no {env} runs (version {version})", WILD_PLACES_LAYOUT, WILD_PLACES_SOURCE)


def load_wild_places(
    root,
    env: str = "Venman",
    version: str = "auto",
    test_regions=None,
    train_buffer: float = 0.0,
    max_dt: float = 1e-3,
    name: str | None = None,
) -> ScanDataset:
    """Wild-Places (v2 or v3 layout, detected per run), one run per traversal.

    Splits (inter-sequence protocol): "train" = clouds outside every test region (and
    ``train_buffer``), "query" = clouds inside a test region, "database" = every cloud;
    ``eval_pairs()`` then gives, for runs i != j, queries of run j against all of run i.
    Test regions are [[x, y, radius], ...] in the aligned world frame, metres: from the argument,
    else ``test_regions.json`` in the folder holding the runs (v2: ``ROOT/<Env>/``; v3 with the
    runs directly under ROOT: ``ROOT/``). Without them only "train" and "database" exist and a
    warning is logged: Wild-Places evaluation (the "query" split and ``eval_pairs()``) needs them.
    """
    if version not in ("auto", "v2", "v3"):
        raise ValueError(f"load_wild_places: version must be 'auto', 'v2' or 'v3', got {version!r}")
    root = Path(root)
    _refuse_unfinished(root, "Wild-Places")
    base, runs = _wild_places_runs(root, env, version)
    versions = {r[3] for r in runs}
    if len(versions) > 1:
        raise _missing("Wild-Places", base, f"runs mix layouts {sorted(versions)}", WILD_PLACES_LAYOUT, WILD_PLACES_SOURCE)
    ver = versions.pop()
    suffix = ".pcd" if ver == "v2" else ".bin"
    plan = []
    for run, cdir, pose_file, _ in runs:
        scans = _files(cdir, suffix)
        if not scans:
            raise _missing("Wild-Places", cdir, f"no {suffix} clouds in run {run}", WILD_PLACES_LAYOUT, WILD_PLACES_SOURCE)
        scans, stamps = _by_stamp(scans, np.float64, lambda: _missing(
            "Wild-Places", cdir, "cloud names must be timestamps", WILD_PLACES_LAYOUT, WILD_PLACES_SOURCE))
        plan.append((run, scans, stamps, pose_file))
    if test_regions is None and (base / "test_regions.json").is_file():
        test_regions = json.loads((base / "test_regions.json").read_text())
    if test_regions is None:
        log.warning("Wild-Places %s: no test regions (neither the test_regions argument nor %s); only the train and "
                    "database splits exist, and evaluation, which needs the query split, cannot run",
                    env, base / "test_regions.json")
    ds = _timestamped_runs(
        "Wild-Places", plan, _io().read_wild_places_poses, max_dt,
        name or f"wild_places_{env.lower()}",
        _io().read_kitti_bin if ver == "v3" else Reader(_io().read_pcd),
        {"preset": "wild_places", "eval_radius": 3.0, "version": ver},
    )
    return _with_test_regions(ds, test_regions, train_buffer)


def _timestamped_runs(dataset, plan, read_poses, max_dt, name, reader, meta) -> ScanDataset:
    """Runs whose clouds are named by timestamp and whose poses come with timestamps."""
    paths, ts, seq, poses, dropped = [], [], [], [], 0
    for k, (run, scans, stamps, pose_file) in enumerate(plan):
        pt, pose = read_poses(pose_file)
        idx, ok = _associate(stamps, pt, max_dt, f"{pose_file} (run {run})")
        dropped += int((~ok).sum())
        paths += [str(scans[i]) for i in np.flatnonzero(ok)]
        ts.append(stamps[ok])
        seq.append(np.full(int(ok.sum()), k, np.int64))
        poses.append(pose[idx[ok]])
    return ScanDataset(
        name=name,
        paths=paths,
        timestamps=np.concatenate(ts),
        sequence=np.concatenate(seq),
        names=tuple(p[0] for p in plan),
        reader=reader,
        splits={"train": np.arange(len(paths))},
        poses=np.concatenate(poses),
        meta=dict(meta, dropped_without_pose=dropped),
    )


def _with_test_regions(ds: ScanDataset, regions, train_buffer: float) -> ScanDataset:
    r = _test_region_array(regions)
    if r is None:
        ds.splits = {"train": np.arange(len(ds)), "database": np.arange(len(ds))}
        ds.meta["test_regions"] = None
        return ds
    ds.splits = test_region_splits(ds.positions(), r, train_buffer)
    ds.meta["test_regions"] = r.tolist()
    return ds


# -------------------------------------------------------------------------------- synthetic
SYNTHETIC_LAYOUT = """  DIR/meta.json   {"world": "urban"|"forest", "sensor", "layout", "test_regions": [[x, y, r], ...], ...}
  urban, campus: DIR/sequences/<NN>/{velodyne/%06d.bin, poses.txt, calib.txt, times.txt}   (KITTI layout)
  forest: DIR/Forest/<NN>/{Clouds_downsampled/<t>.pcd, poses_aligned.csv}           (Wild-Places v2)
  (other layouts on request: --layout mulran|nclt|alita|wild_places_v3, --env Venman|Karawatha)"""
SYNTHETIC_SOURCE = "generated on this machine: python -m geoadapt_jax.data.synthetic --world urban|forest ... --out DIR"


def load_synthetic(root) -> ScanDataset:
    """A simulated dataset written by ``geoadapt_jax.data.synthetic`` (DIR = one world/sensor).

    KITTI layout (urban, campus by default): splits "train" = all, plus "query"/"database" if
    meta.json lists test regions. Wild-Places layout (the forest by default, environment and
    version from meta.json): the Wild-Places splits with meta.json's test regions. Datasets in
    the MulRan, NCLT or ALITA layout are read by their own loader (``load_mulran(DIR)``, ...).
    """
    root = Path(root)
    _refuse_unfinished(root, "synthetic")
    meta_file = root / "meta.json"
    if not meta_file.is_file():
        subs = sorted(p.name for p in root.iterdir() if (p / "meta.json").is_file()) if root.is_dir() else []
        hint = f"; datasets found below it: {subs}" if subs else ""
        raise _missing("synthetic", meta_file, "no meta.json" + hint, SYNTHETIC_LAYOUT, SYNTHETIC_SOURCE)
    try:
        meta = json.loads(meta_file.read_text())
        world, sensor = meta["world"], meta.get("sensor", "?")
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise _missing("synthetic", meta_file, f"malformed meta.json ({e})", SYNTHETIC_LAYOUT, SYNTHETIC_SOURCE) from None
    name = f"synthetic_{world}_{sensor}"
    regions = meta.get("test_regions") or None
    base_meta = {"preset": "synthetic", "eval_radius": 3.0, "world": world, "sensor": sensor, "seed": meta.get("seed")}
    layout = meta.get("layout") or {"urban": "kitti", "campus": "kitti", "forest": "wild_places"}.get(world)
    if layout in ("mulran", "nclt", "alita"):
        raise _missing("synthetic", meta_file, f"this dataset is in the {layout} layout: load it with "
                       f"load_{layout}({str(root)!r}) (dataset kind {layout!r})", SYNTHETIC_LAYOUT, SYNTHETIC_SOURCE)
    if layout == "kitti":
        seq_dir = root / "sequences"
        seqs = sorted(p.name for p in seq_dir.iterdir() if p.is_dir()) if seq_dir.is_dir() else []
        if not seqs:
            raise _missing("synthetic", seq_dir, "no sequences", SYNTHETIC_LAYOUT, SYNTHETIC_SOURCE)
        ds = load_kitti(root, seqs, name=name)
        ds.meta = dict(base_meta, time_window=30.0)
        if regions:
            ds = _with_test_regions(ds, regions, 0.0)
            ds.splits["train"] = np.arange(len(ds))  # the source trains on everything
        return ds
    if layout == "wild_places":
        env, version = meta.get("env", "Forest"), meta.get("wild_places_version", "v2")
        try:
            ds = load_wild_places(root, env=env, version=version, test_regions=regions, name=name)
        except DatasetNotFoundError as e:
            raise _missing("synthetic", root / env, f"Wild-Places layout incomplete ({str(e).splitlines()[0]})", SYNTHETIC_LAYOUT, SYNTHETIC_SOURCE) from None
        ds.meta.update(base_meta)
        return ds
    raise _missing("synthetic", meta_file, f"unknown world {world!r}", SYNTHETIC_LAYOUT, SYNTHETIC_SOURCE)


# ----------------------------------------------------------------------------------- folder
FOLDER_LAYOUT = """  DIR/<name>.{bin,pcd,ply,npy}   one scan a file (.bin: float32 x, y, z, intensity), ordered by
                                 numeric name, else by name
  or DIR/imgs/%06d.png           a KITTI BEV sequence (see load_kitti_bev; its pose.txt is read
                                 only when passed as the poses file)
  optional times: a text file, one time (s) a line, or an array
  optional poses: a text file of KITTI rows (12 floats a line: 3x4 T_world_sensor, one a scan)
                  or a CSV t, x, y, z, qx, qy, qz, qw (header optional; matched by nearest time)"""
FOLDER_SOURCE = "your own recordings"
_SCAN_SUFFIXES = (".bin", ".pcd", ".ply", ".npy")


def _stem_times(paths: list[Path]) -> np.ndarray:
    try:
        raw = np.array([float(p.stem) for p in paths], np.float64)
    except ValueError:
        return np.arange(len(paths), dtype=np.float64)
    # Integer clocks by magnitude: ns since 1970 ~1.6e18, us ~1.6e15, ms ~1.6e12.
    m = np.max(np.abs(raw)) if raw.size else 0.0
    for limit, scale in ((1e17, 1e-9), (1e14, 1e-6), (1e11, 1e-3)):
        if m >= limit:
            return raw * scale
    return raw


def _read_folder_poses(path: Path, times: np.ndarray, max_dt: float) -> np.ndarray:
    from geoadapt_jax.ops import se3_from_quaternion

    io = _io()
    text = path.read_text().strip().splitlines()
    rows = [ln.replace(",", " ").split() for ln in text if ln.strip()]

    def numeric(r):
        try:
            return [float(x) for x in r]
        except ValueError:
            return None

    if rows and numeric(rows[0]) is None:
        rows = rows[1:]  # a header line
    vals = [numeric(r) for r in rows]
    widths = {len(v) for v in vals if v is not None}
    if any(v is None for v in vals) or len(widths) != 1 or widths.pop() not in (8, 12):
        raise io.DataFormatError(f"{path}: expected rows of 12 floats (KITTI) or 8 (t,x,y,z,qx,qy,qz,qw), got {len(rows)} rows of widths {sorted({len(r) for r in rows})}")
    a = np.asarray(vals, np.float64)
    if a.shape[1] == 12:
        if a.shape[0] != times.shape[0]:
            raise io.DataFormatError(f"{path}: {a.shape[0]} pose rows for {times.shape[0]} scans (KITTI rows are one per scan)")
        t = np.tile(np.eye(4), (a.shape[0], 1, 1))
        t[:, :3, :] = a.reshape(-1, 3, 4)
        return t
    idx, ok = _associate(times, a[:, 0], max_dt, str(path))
    if not ok.all():
        raise io.DataFormatError(f"{path}: {int((~ok).sum())} scans have no pose within {max_dt} s")
    return se3_from_quaternion(a[idx, 4:8], a[idx, 1:4])


def load_folder(dir, poses=None, times=None, suffix: str | None = None, max_dt: float = 0.05, name: str | None = None) -> ScanDataset:
    """Any folder of scans as a one-run dataset (splits: {"train": all}).

    Args:
      dir: folder of .bin/.pcd/.ply/.npy scans (one suffix; pass ``suffix`` if several).
      poses: optional pose file (see FOLDER_LAYOUT); poses are T_world_sensor.
      times: optional times file (one per line, seconds) or array [S]; default: numeric file
        names read as time (integer ns / us / ms recognised by magnitude), else 1 s a scan.
      max_dt: seconds, for matching CSV poses to scans.
    """
    d = Path(dir)
    if not d.is_dir():
        raise _missing("folder", d, "not a directory", FOLDER_LAYOUT, FOLDER_SOURCE)
    files = [p for p in d.iterdir() if p.is_file() and p.suffix.lower() in _SCAN_SUFFIXES]
    if not files and times is None and _files(d / "imgs", ".png"):
        # A KITTI BEV sequence folder (imgs/ + pose.txt): its own loader, its poses only when asked.
        return load_kitti_bev(d, name=name, poses=False if poses is None else poses)
    if suffix is not None:
        suffix = suffix if suffix.startswith(".") else "." + suffix
        files = [p for p in files if p.suffix.lower() == suffix.lower()]
    kinds = sorted({p.suffix.lower() for p in files})
    if not files:
        raise _missing("folder", d, f"no scan files ({', '.join(_SCAN_SUFFIXES)})", FOLDER_LAYOUT, FOLDER_SOURCE)
    if len(kinds) > 1:
        raise _missing("folder", d, f"several scan types {kinds}; pass suffix=", FOLDER_LAYOUT, FOLDER_SOURCE)
    if poses is not None and not Path(poses).is_file():
        raise _missing("folder", poses, "poses file not found", FOLDER_LAYOUT, FOLDER_SOURCE)
    if isinstance(times, (str, os.PathLike)) and not Path(times).is_file():
        raise _missing("folder", times, "times file not found", FOLDER_LAYOUT, FOLDER_SOURCE)
    files = _numeric_sort(files)
    io = _io()
    if times is None:
        ts = _stem_times(files)
    elif isinstance(times, (str, os.PathLike)):
        ts = np.asarray(io.read_kitti_times(times), np.float64)
    else:
        ts = np.asarray(times, np.float64).reshape(-1)
    if ts.shape != (len(files),):
        raise io.DataFormatError(f"{times}: {ts.shape[0]} times for {len(files)} scans in {d}")
    p = _read_folder_poses(Path(poses), ts, max_dt) if poses is not None else None
    reader = io.read_kitti_bin if kinds[0] == ".bin" else io.read_scan
    return ScanDataset(
        name=name or re.sub(r"\W+", "_", d.name) or "folder",
        paths=[str(f) for f in files],
        timestamps=ts,
        sequence=np.zeros(len(files), np.int64),
        names=(d.name,),
        reader=reader,
        splits={"train": np.arange(len(files))},
        poses=p,
        meta={"eval_radius": 3.0},
    )
