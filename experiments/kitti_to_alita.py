"""kitti -> alita: a GeoAdapt experiment of the paper on the real datasets.

  python -m experiments.run --config=experiments/kitti_to_alita.py \
      --config.source.root=/path/to/kitti --config.target.root=/path/to/alita --workdir=runs/kitti_to_alita
"""

from experiments._real import make


def get_config(arg=None):
    return make("kitti", "alita", arg)
