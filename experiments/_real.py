"""Builders of the paper's real-dataset experiments (Tables II and III).

Dataset roots are empty by default and must be given on the command line, e.g.
``--config.source.root=/data/kitti --config.target.root=/data/wild_places``; a missing or
malformed dataset stops before any work with the layout expected and where to get it.
"""

from __future__ import annotations

from experiments.common import base_config, dataset

SOURCES = {
    # KITTI: all 11 sequences; MulRan: DCC 01/02 and Riverside 01/03.
    "kitti": lambda: (dataset("kitti", "", "KITTI"), dict(preset="kitti", num_points=4096)),
    "mulran": lambda: (dataset("mulran", "", "MulRan"), dict(preset="mulran", num_points=4096)),
}
TARGETS = {
    "alita": lambda arg: (dataset("alita", "", "ALITA"), dict(preset="alita", num_points=4096), 5.0),
    "nclt": lambda arg: (dataset("nclt", "", "NCLT"), dict(preset="nclt", num_points=4096), 3.0),
    "wild": lambda arg: (dataset("wild_places", "", f"Wild-Places ({(arg or 'venman').capitalize()})",
                                 env=(arg or "venman").capitalize()),
                         dict(preset="wild_places", num_points=4096), 3.0),
}


def make(source: str, target: str, arg: str | None = None):
    if target != "wild" and arg:
        raise ValueError(f"{source}_to_{target} takes no argument, got {arg!r}")
    if target == "wild" and arg not in (None, "venman", "karawatha"):
        raise ValueError(f"{source}_to_wild: argument must be 'venman' or 'karawatha', got {arg!r}")
    c = base_config()
    c.experiment = f"{source}_to_{target}" + (f"_{arg}" if arg else "")
    c.source, c.preprocess.source = SOURCES[source]()
    c.target, c.preprocess.target, radius = TARGETS[target](arg)
    c.eval.radius = radius
    return c
