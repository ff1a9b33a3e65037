"""Command line: write a synthetic dataset (or the demo pair) to disk.

  python -m geoadapt_jax.data.synthetic --world forest --sensor vlp16 --runs 4 --scans-per-run 500 \
      --seed 0 --out DIR
  python -m geoadapt_jax.data.synthetic --world urban --sensor os1_64 --layout mulran --runs 2 \
      --scans-per-run 60 --out DIR                                 # load_mulran(DIR/urban_os1_64)
  python -m geoadapt_jax.data.synthetic --world forest --sensor vlp16 --layout wild_places \
      --env Karawatha --runs 2 --scans-per-run 60 --out DIR        # load_wild_places(DIR/forest_vlp16, "Karawatha")
  python -m geoadapt_jax.data.synthetic --demo --out DIR
  python -m geoadapt_jax.data.synthetic --demo --revisit-changes v1 --out DIR   # generator version 1's worlds

Prints the dataset directory (DIR/<world>_<sensor>), the root to give the layout's loader.
"""

from __future__ import annotations

import argparse
import sys

from geoadapt_jax.data.synthetic.generate import LAYOUT_CHOICES, generate_dataset, generate_demo
from geoadapt_jax.data.synthetic.layouts import WILD_PLACES_ENVS, WILD_PLACES_VERSIONS
from geoadapt_jax.data.synthetic.revisits import GROUPS, PRESET_CHOICES
from geoadapt_jax.data.synthetic.sensors import SENSORS
from geoadapt_jax.data.synthetic.worlds import WORLDS


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m geoadapt_jax.data.synthetic", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="parent directory; writes OUT/<world>_<sensor>/")
    p.add_argument("--demo", action="store_true", help="the demo pair: urban hdl64 4x500 + forest vlp16 4x500")
    p.add_argument("--world", choices=WORLDS)
    p.add_argument("--sensor", choices=sorted(SENSORS))
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--scans-per-run", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layout", choices=LAYOUT_CHOICES, default=None,
                   help="dataset layout (default: kitti for urban/campus, wild_places for forest)")
    p.add_argument("--env", type=str.capitalize, choices=WILD_PLACES_ENVS, default=None,
                   help="Wild-Places environment (wild_places layouts only; default Forest, the demo's)")
    p.add_argument("--wild-places-version", choices=WILD_PLACES_VERSIONS, default=None,
                   help="Wild-Places layout version (default v2; --layout wild_places_v3 is the same as v3)")
    p.add_argument("--revisit-changes", default="realistic", metavar="SPEC",
                   help=f"what differs between runs: {' | '.join(PRESET_CHOICES)} (v1 and none: generator version "
                        f"1's datasets), or groups of {', '.join(GROUPS)} joined by '+' (default realistic: all)")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset made with other parameters")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if a.demo:
        try:
            paths = generate_demo(a.out, seed=a.seed, progress=not a.quiet, revisit_changes=a.revisit_changes)
        except (ValueError, FileExistsError) as e:
            p.error(str(e))
        for role, path in paths.items():
            print(f"{role}: {path}")
        return 0
    if a.world is None or a.sensor is None:
        p.error("--world and --sensor are required unless --demo is given")
    try:
        path = generate_dataset(a.world, a.sensor, a.runs, a.scans_per_run, a.seed, a.out, layout=a.layout,
                                env=a.env, wild_places_version=a.wild_places_version, overwrite=a.overwrite,
                                progress=not a.quiet, revisit_changes=a.revisit_changes)
    except (ValueError, FileExistsError) as e:
        p.error(str(e))
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
