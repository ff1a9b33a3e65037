"""kitti -> wild: a GeoAdapt experiment of the paper on the real datasets. Argument: venman (default) or karawatha, e.g. --config=experiments/kitti_to_wild.py:karawatha.

  python -m experiments.run --config=experiments/kitti_to_wild.py \
      --config.source.root=/path/to/kitti --config.target.root=/path/to/wild --workdir=runs/kitti_to_wild
"""

from experiments._real import make


def get_config(arg=None):
    return make("kitti", "wild", arg)
