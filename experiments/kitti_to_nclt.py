"""kitti -> nclt: a GeoAdapt experiment of the paper on the real datasets.

  python -m experiments.run --config=experiments/kitti_to_nclt.py \
      --config.source.root=/path/to/kitti --config.target.root=/path/to/nclt --workdir=runs/kitti_to_nclt
"""

from experiments._real import make


def get_config(arg=None):
    return make("kitti", "nclt", arg)
