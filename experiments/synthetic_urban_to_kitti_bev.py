"""Simulated urban HDL-64E source -> real KITTI geometry: BEVPlace's BEV images of KITTI 05 or 02.

The source, model and every training setting are the embedded default's
(experiments/synthetic_urban_to_forest.py); the target is one real KITTI sequence read from
BEVPlace's published occupancy images (dataset kind ``kitti_bev``: ROOT/imgs/%06d.png and
ROOT/pose.txt, lifted to 2.5D clouds by ``io.read_bev_png``), evaluated with the intra-sequence
protocol (3 m, 30 s). Argument: the sequence, ``05`` (default) or ``02``, optionally followed by
``,quality`` for the longer quality config (synthetic_urban_to_forest.QUALITY) or ``,short`` for
the short one (synthetic_urban_to_forest.SHORT); ``smoke`` is the default's minutes-long smoke
run against every 10th image of 05 (used by the test suite).

  python -m experiments.run --config=experiments/synthetic_urban_to_kitti_bev.py:05 --workdir=workdir/kitti_bev_05
  python -m experiments.run --config=experiments/synthetic_urban_to_kitti_bev.py:02 --workdir=workdir/kitti_bev_02
  python -m experiments.run --config=experiments/synthetic_urban_to_kitti_bev.py:05,quality --workdir=workdir/kitti_bev_05_q
  python -m experiments.run --config=experiments/synthetic_urban_to_kitti_bev.py:02,short --workdir=workdir/kitti_bev_02_s

The images are looked for at ../shared/data/real/kitti_bev/<seq> from the repository root (or
$GEOADAPT_REAL_DATA/kitti_bev/<seq>); elsewhere pass --config.target.root=/path/to/KITTI/05.
These two sequences are for development: the simulated worlds stay the default.
"""

from __future__ import annotations

import os

from experiments import synthetic_urban_to_forest
from experiments.common import dataset

SEQUENCES = ("05", "02")
# The modifiers an argument may add after the sequence: each lays its fields over the config.
VARIANTS = {"quality": synthetic_urban_to_forest.quality, "short": synthetic_urban_to_forest.short}


def get_config(arg: str | None = None):
    parts = [p for p in (arg or "").split(",") if p]
    variants = [p for p in parts if p in VARIANTS]
    rest = [p for p in parts if p not in VARIANTS]
    if (len(rest) > 1 or (rest and rest[0] not in ("smoke",) + SEQUENCES) or len(variants) > 1
            or (variants and "smoke" in rest)):
        raise ValueError(f"synthetic_urban_to_kitti_bev: argument must be one of {SEQUENCES} or 'smoke', optionally "
                         f"with one of {tuple(VARIANTS)} after a sequence (e.g. '05,quality'); got {arg!r}")
    arg = rest[0] if rest else None
    smoke = arg == "smoke"
    seq = "05" if smoke or arg is None else arg
    c = synthetic_urban_to_forest.get_config("smoke" if smoke else None)
    c.experiment = f"synthetic_urban_to_kitti_bev_{arg or seq}"
    if variants:
        VARIANTS[variants[0]](c)
    real = os.environ.get("GEOADAPT_REAL_DATA", "../shared/data/real")
    c.target = dataset("kitti_bev", f"{real}/kitti_bev/{seq}", f"KITTI {seq} (BEV images)",
                       **(dict(stride=10) if smoke else {}))
    # The images are already on a 0.4 m grid (about 5,000 lifted points, +-30 m); the model sees
    # as many points as it does on the simulated target.
    c.preprocess.target = dict(preset="kitti_bev", num_points=int(c.model.num_points))
    c.eval.protocol = "intra_sequence"
    # ScanContext's rings over the images' reach (their corners are 42 m from the sensor), not
    # over a raw HDL-64E scan's 80 m.
    c.eval.scancontext_max_range = 42.5
    return c
