"""Where and how each benchmark layout stores the simulated runs: the writers behind `generate_dataset`.

One class per layout the real loaders in `geoadapt_jax.data.adapters` read: KITTI odometry,
MulRan, NCLT, ALITA and Wild-Places (v2 and v3). Each one maps the simulator's runs onto that
dataset's folders, file names, clocks, binary formats, pose files and frames, so that the real
loader, with its default arguments, returns poses that move its scans onto the simulated world.

Frames. The simulator's world is x east, y north, z up; its sensor frame is x forward, y left,
z up, and a run's poses are T_world_sensor in it. Per layout:
  KITTI        velodyne = the simulator's sensor; poses.txt holds cam0 = velo @ inv(Tr).
  MulRan       the Ouster frame is the simulator's sensor turned 180 deg about z (x backward), as
               MulRan's base-to-lidar extrinsic implies; the base is then x forward, 1.8 m below
               and 1.7 m behind the lidar; global_pose.csv holds T_world_base.
  NCLT         world = NED of the simulator's world (x north, y east, z down, `NCLT_T_NED_WORLD`);
               the Velodyne frame is x left, y forward, z down (the published body-to-Velodyne
               calibration's ~-90 deg yaw on a z-down body); the ground truth holds the body.
  ALITA        the scan frame is the simulator's sensor; one pose .npy per scan.
  Wild-Places  the scan frame is the simulator's sensor; poses in the CSV are T_world_sensor.

Host numpy only (no JAX); every file is written atomically (`writers.atomic_write`), so a
resumed generation may trust any file that exists.
"""

from __future__ import annotations

import pathlib

import numpy as np
from scipy.spatial.transform import Rotation

from geoadapt_jax import io
from geoadapt_jax.data.adapters import MULRAN_SEQUENCES, NCLT_EVAL, NCLT_TRAIN
from geoadapt_jax.data.synthetic import writers
from geoadapt_jax.data.synthetic.raycast import Scan
from geoadapt_jax.data.synthetic.trajectory import Run

LAYOUT_NAMES = ("kitti", "mulran", "nclt", "alita", "wild_places")
# The sensor each benchmark was recorded with (keys of SENSORS).
DATASET_SENSORS = {"kitti": "hdl64", "mulran": "os1_64", "nclt": "hdl32", "alita": "vlp16", "wild_places": "vlp16"}
WILD_PLACES_ENVS = ("Forest", "Venman", "Karawatha")  # Forest: the demo's simulated environment
WILD_PLACES_VERSIONS = ("v2", "v3")
ALITA_VAL = "val_5"

_FLIP_XY_Z = np.array([[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
# Simulator world (x east, y north, z up) -> NCLT's NED world (x north, y east, z down).
NCLT_T_NED_WORLD = _FLIP_XY_Z.copy()
# NCLT Velodyne frame (x left, y forward, z down) expressed in the simulator's sensor frame.
NCLT_T_SENSOR_VELODYNE = _FLIP_XY_Z.copy()
# MulRan Ouster frame (x backward, y right, z up) in the simulator's sensor frame: Rz(180 deg).
MULRAN_T_SENSOR_LIDAR = np.diag([-1.0, -1.0, 1.0, 1.0])
# Pose rows are written this many milliseconds off their scan's time (cycling), inside the
# loaders' 0.1 s association window, so the association is exercised rather than exact.
POSE_OFFSETS_MS = (3.0, -2.0, 5.0, -4.0, 1.0)
NCLT_NAN_ROWS = 3  # leading ground-truth rows with NaN values, as the real files have


def _pose_offsets(n: int) -> np.ndarray:
    """[n] float64 milliseconds, the pose-versus-scan time offsets."""
    return np.resize(np.asarray(POSE_OFFSETS_MS, np.float64), n)


def _transform_points(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """[n, 4] (x, y, z, intensity) points of frame A, T = T_A_B rotation only -> [n, 4] in frame B."""
    out = np.array(points, np.float32, copy=True)
    out[:, :3] = points[:, :3] @ T[:3, :3]  # p_B = R_A_B^T p_A, row vectors
    return out


def mulran_run_names(runs: int) -> list[str]:
    """Sequence names of `runs` MulRan runs: LoGG3D-Net's training sequences first (`MULRAN_SEQUENCES`),
    then further numbers of the same environments (DCC/03, Riverside/02, DCC/04, Riverside/04, ...)."""
    names = list(MULRAN_SEQUENCES)
    extra, k = ["DCC/03", "Riverside/02"], 4
    while len(names) + len(extra) < runs:
        extra += [f"DCC/{k:02d}", f"Riverside/{k:02d}"]
        k += 1
    return (names + extra)[:runs]


def nclt_dates(runs: int) -> list[str]:
    """Dates of `runs` NCLT runs: training dates first, always leaving two evaluation dates.

    The NCLT protocol needs at least one training date and two evaluation dates (the first is
    the database, the others queries), so 3 runs give 2012-01-08 + 2012-11-04, 2012-11-16 and
    4 or more give both training dates, then the evaluation dates in order (at most 8 runs).
    """
    limit = len(NCLT_TRAIN) + len(NCLT_EVAL)
    if not 3 <= runs <= limit:
        raise ValueError(
            f"the NCLT layout needs 3 to {limit} runs (one per date of NCLT_TRAIN + NCLT_EVAL: at least one "
            f"training date and two evaluation dates, a database and a query), got runs={runs}")
    n_train = min(len(NCLT_TRAIN), runs - 2)
    return list(NCLT_TRAIN[:n_train]) + list(NCLT_EVAL[: runs - n_train])


class Layout:
    """One dataset layout under `root`, for `runs` runs of the simulator.

    Subclasses give, per run r (0-based) and scan i: `scan_path(r, i, run)` (computable before the
    scan is cast, so a resumed generation can skip existing files), `write_scan(path, scan)`,
    `finish_run(r, run)` (pose, time and calibration files, rewritten on every pass), and
    `finish(test_regions)` for files of the whole dataset; `run_names` are the names the real
    loader reports.
    """

    key = ""

    def __init__(self, root: pathlib.Path, runs: int):
        self.root = pathlib.Path(root)
        self.runs = int(runs)
        self.run_names = self.names(self.runs)

    @classmethod
    def names(cls, runs: int) -> list[str]:
        raise NotImplementedError

    def scan_path(self, r: int, i: int, run: Run) -> pathlib.Path:
        raise NotImplementedError

    def write_scan(self, path: pathlib.Path, scan: Scan) -> None:
        raise NotImplementedError

    def finish_run(self, r: int, run: Run) -> None:
        raise NotImplementedError

    def finish(self, test_regions) -> None:
        """Files of the whole dataset (none by default)."""

    @staticmethod
    def count_points(path: pathlib.Path) -> int:
        return path.stat().st_size // 16  # float32 x4 records


class KittiLayout(Layout):
    """``sequences/NN/{velodyne/%06d.bin, calib.txt, poses.txt, times.txt}``, one sequence a run."""

    key = "kitti"

    @classmethod
    def names(cls, runs):
        return [f"{r:02d}" for r in range(runs)]

    def seq(self, run: int) -> pathlib.Path:
        return self.root / "sequences" / f"{run:02d}"

    def scan_path(self, r, i, run):
        return self.seq(r) / "velodyne" / f"{i:06d}.bin"

    def write_scan(self, path, scan):
        writers.write_bin(path, scan.points())

    def finish_run(self, r, run):
        writers.write_kitti_calib(self.seq(r) / "calib.txt")
        writers.write_kitti_poses(self.seq(r) / "poses.txt", run.poses)
        writers.write_kitti_times(self.seq(r) / "times.txt", run.timestamps - run.timestamps[0])


class WildPlacesLayout(Layout):
    """Wild-Places v2 ``<Env>/<NN>/{Clouds_downsampled/<t>.pcd, poses_aligned.csv}`` or v3
    ``<E>-<NN>/{Clouds_downsampled/<t>.bin, submap_poses.csv}`` (E = the environment's initial).

    `regions_file`: also write the test regions where `load_wild_places` reads them
    (v2 ``<Env>/test_regions.json``, v3 ``test_regions.json`` at the root).
    """

    key = "wild_places"

    def __init__(self, root, runs, env: str = "Forest", version: str = "v2", regions_file: bool = False):
        self.env, self.version, self.regions_file = env, version, regions_file
        super().__init__(root, runs)

    def names(self, runs):  # depends on env and version, hence not a classmethod
        if self.version == "v2":
            return [f"{r + 1:02d}" for r in range(runs)]
        return [f"{self.env[0].upper()}-{r + 1:02d}" for r in range(runs)]

    def run_dir(self, r: int) -> pathlib.Path:
        base = self.root / self.env if self.version == "v2" else self.root
        return base / self.run_names[r]

    def scan_path(self, r, i, run):
        name = (writers.wild_places_scan_name if self.version == "v2" else writers.wild_places_v3_scan_name)
        return self.run_dir(r) / "Clouds_downsampled" / name(run.timestamps[i])

    def write_scan(self, path, scan):
        (writers.write_pcd if self.version == "v2" else writers.write_bin)(path, scan.points())

    def finish_run(self, r, run):
        if self.version == "v2":
            writers.write_wild_places_poses(self.run_dir(r) / "poses_aligned.csv", run.timestamps, run.poses)
        else:
            writers.write_wild_places_poses(self.run_dir(r) / "submap_poses.csv", run.timestamps, run.poses,
                                            time_column="%time")

    def finish(self, test_regions):
        if self.regions_file:
            base = self.root / self.env if self.version == "v2" else self.root
            writers.write_json(base / "test_regions.json", [list(map(float, r)) for r in test_regions])

    def count_points(self, path):
        if self.version == "v3":
            return path.stat().st_size // 16
        with open(path, "rb") as f:
            head = f.read(512)
        return int(head.split(b"\nPOINTS ")[1].split(b"\n")[0])


class MulRanLayout(Layout):
    """``<Env>/<NN>/Ouster/<ts_ns>.bin`` (float32 x, y, z, intensity, Ouster frame) and
    ``<Env>/<NN>/global_pose.csv`` (no header: ts_ns, row-major 3x4 T_world_base)."""

    key = "mulran"

    @classmethod
    def names(cls, runs):
        return mulran_run_names(runs)

    def seq_dir(self, r: int) -> pathlib.Path:
        env, _, num = self.run_names[r].partition("/")
        return self.root / env / num

    @staticmethod
    def stamps_ns(run: Run) -> np.ndarray:
        """[S] int64 nanoseconds of the scans: the run's seconds to the microsecond, exactly."""
        return np.round(run.timestamps * 1e6).astype(np.int64) * 1000

    def scan_path(self, r, i, run):
        return self.seq_dir(r) / "Ouster" / f"{int(self.stamps_ns(run)[i])}.bin"

    def write_scan(self, path, scan):
        writers.write_bin(path, _transform_points(scan.points(), MULRAN_T_SENSOR_LIDAR))

    def finish_run(self, r, run):
        t_world_lidar = run.poses @ MULRAN_T_SENSOR_LIDAR
        t_world_base = t_world_lidar @ np.linalg.inv(io.MULRAN_T_BASE_LIDAR)
        stamps = self.stamps_ns(run) + np.round(_pose_offsets(len(run.poses)) * 1e6).astype(np.int64)
        writers.write_mulran_poses(self.seq_dir(r) / "global_pose.csv", stamps, t_world_base)


class NCLTLayout(Layout):
    """``<date>/velodyne_sync/<utime>.bin`` (``<HHHBB`` records, Velodyne frame, 5 mm) and
    ``ground_truth/groundtruth_<date>.csv`` (no header: utime, x, y, z, roll, pitch, heading of the
    body in NED), one date a run (`nclt_dates`)."""

    key = "nclt"

    @classmethod
    def names(cls, runs):
        return nclt_dates(runs)

    @staticmethod
    def utime(run: Run) -> np.ndarray:
        """[S] int64 microseconds of the scans."""
        return np.round(run.timestamps * 1e6).astype(np.int64)

    def scan_path(self, r, i, run):
        return self.root / self.run_names[r] / "velodyne_sync" / f"{int(self.utime(run)[i])}.bin"

    def write_scan(self, path, scan):
        pts = _transform_points(scan.points(), NCLT_T_SENSOR_VELODYNE)
        writers.write_nclt_bin(path, pts[:, :3], pts[:, 3], scan.ring[scan.valid])

    @staticmethod
    def body_poses(run: Run) -> np.ndarray:
        """[S, 4, 4] float64 T_ned_body such that T_ned_body @ io.NCLT_T_BODY_VELODYNE is the
        Velodyne (the simulator's sensor turned into the Velodyne frame, in NED)."""
        t_ned_velodyne = NCLT_T_NED_WORLD @ run.poses @ NCLT_T_SENSOR_VELODYNE
        return t_ned_velodyne @ np.linalg.inv(io.NCLT_T_BODY_VELODYNE)

    def finish_run(self, r, run):
        body = self.body_poses(run)
        ut = self.utime(run) + np.round(_pose_offsets(len(body)) * 1e3).astype(np.int64)
        rpy = Rotation.from_matrix(body[:, :3, :3]).as_euler("xyz")
        lead = ut[0] - 10_000 * np.arange(NCLT_NAN_ROWS, 0, -1, dtype=np.int64)  # 10 ms apart, before the first
        nan = np.full((NCLT_NAN_ROWS, 3), np.nan)
        writers.write_nclt_groundtruth(
            self.root / "ground_truth" / f"groundtruth_{self.run_names[r]}.csv",
            np.concatenate([lead, ut]), np.concatenate([nan, body[:, :3, 3]]), np.concatenate([nan, rpy]))

    @staticmethod
    def count_points(path):
        return path.stat().st_size // writers.NCLT_DTYPE.itemsize


class ALITALayout(Layout):
    """``TRAIN/<NN>/`` for runs 0..R-3, ``DATABASE/val_5/`` for run R-2, ``QUERY/val_5/`` for run R-1;
    each scan ``%06d.pcd`` (binary, sensor frame) with its pose ``%06d.npy`` beside it."""

    key = "alita"

    @classmethod
    def names(cls, runs):
        if runs < 3:
            raise ValueError(
                f"the ALITA layout needs at least 3 runs (>= 1 for TRAIN/, then one for DATABASE/{ALITA_VAL} "
                f"and one for QUERY/{ALITA_VAL}), got runs={runs}")
        return [f"TRAIN/{r:02d}" for r in range(runs - 2)] + [f"DATABASE/{ALITA_VAL}", f"QUERY/{ALITA_VAL}"]

    def run_dir(self, r: int) -> pathlib.Path:
        return self.root / self.run_names[r]

    def scan_path(self, r, i, run):
        return self.run_dir(r) / f"{i:06d}.pcd"

    def write_scan(self, path, scan):
        writers.write_pcd(path, scan.points())

    def finish_run(self, r, run):
        for i, (pose, t) in enumerate(zip(run.poses, run.timestamps)):
            writers.write_alita_pose(self.run_dir(r) / f"{i:06d}.npy", pose, t)

    @staticmethod
    def count_points(path):
        with open(path, "rb") as f:
            head = f.read(512)
        return int(head.split(b"\nPOINTS ")[1].split(b"\n")[0])


def make_layout(layout: str, root: pathlib.Path, runs: int, *, env: str = "Forest", version: str = "v2",
                regions_file: bool = False) -> Layout:
    """The `Layout` writer of `layout` (one of LAYOUT_NAMES) for `runs` runs under `root`.

    Raises ValueError for an unknown layout or a run count the layout cannot hold.
    """
    if layout == "wild_places":
        return WildPlacesLayout(root, runs, env=env, version=version, regions_file=regions_file)
    classes = {"kitti": KittiLayout, "mulran": MulRanLayout, "nclt": NCLTLayout, "alita": ALITALayout}
    if layout not in classes:
        raise ValueError(f"unknown layout {layout!r}; expected one of {LAYOUT_NAMES}")
    return classes[layout](root, runs)
