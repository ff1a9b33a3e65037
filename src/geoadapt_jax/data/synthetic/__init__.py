"""Simulated LiDAR worlds: the embedded default dataset (urban HDL-64E source, forest VLP-16 target).

Worlds are analytic primitives (boxes, capped cylinders, ellipsoids) on a flat or heightfield
terrain, generated from a seed; scans are exact ray casts in JAX with distance and sector
culling; datasets are written in the layouts the real loaders read (KITTI and Wild-Places by
default; MulRan, NCLT, ALITA and the real Wild-Places names on request, see `layouts`).

  make_world(name, seed)                        -> World
  SENSORS["hdl64" | "os1_64" | "hdl32" | "vlp16"] -> Sensor
  make_runs(world, runs, scans_per_run, seed, sensor) -> [Run]
  cast_scan(world, pose, sensor, key=..., run=0)  -> Scan
  generate_dataset(world, sensor, runs, scans_per_run, seed, out, layout=None, env=None,
                   wild_places_version=None) -> path
  generate_demo(out)                             -> {"source": path, "target": path}
  make_world(name, seed, revisit_changes="realistic" | "v1" | "trees+sensor" ...): what differs
                                                 between runs (`revisits`, RevisitChanges)

Command line: ``python -m geoadapt_jax.data.synthetic --world forest --sensor vlp16 --runs 4
--scans-per-run 500 --seed 0 --out DIR`` (``--layout kitti|mulran|nclt|alita|wild_places|wild_places_v3``,
``--env Venman|Karawatha``), or ``--demo --out DIR``.
"""

from geoadapt_jax.data.synthetic.generate import DEMO, LAYOUT_CHOICES, LAYOUTS, generate_dataset, generate_demo
from geoadapt_jax.data.synthetic.primitives import BOX, CYLINDER, ELLIPSOID, MATERIALS, Primitives, Terrain
from geoadapt_jax.data.synthetic.revisits import GROUPS as REVISIT_GROUPS
from geoadapt_jax.data.synthetic.revisits import RevisitChanges, SensorEffects, get_revisit_changes
from geoadapt_jax.data.synthetic.raycast import HIT_NONE, HIT_TERRAIN, CastConfig, Scan, ScanCaster, cast_scan
from geoadapt_jax.data.synthetic.sensors import SENSORS, Sensor, get_sensor
from geoadapt_jax.data.synthetic.trajectory import Run, held_out_regions, make_runs
from geoadapt_jax.data.synthetic.worlds import WORLDS, World, make_world

__all__ = [
    "BOX", "CYLINDER", "ELLIPSOID", "HIT_NONE", "HIT_TERRAIN", "DEMO", "LAYOUT_CHOICES", "LAYOUTS", "MATERIALS", "SENSORS", "WORLDS",
    "REVISIT_GROUPS", "CastConfig", "Primitives", "RevisitChanges", "Run", "Scan", "ScanCaster", "Sensor",
    "SensorEffects", "Terrain", "World",
    "cast_scan", "generate_dataset", "generate_demo", "get_revisit_changes", "get_sensor", "held_out_regions",
    "make_runs", "make_world",
]
