"""mulran -> wild: a GeoAdapt experiment of the paper on the real datasets. Argument: venman (default) or karawatha, e.g. --config=experiments/mulran_to_wild.py:karawatha.

  python -m experiments.run --config=experiments/mulran_to_wild.py \
      --config.source.root=/path/to/mulran --config.target.root=/path/to/wild --workdir=runs/mulran_to_wild
"""

from experiments._real import make


def get_config(arg=None):
    return make("mulran", "wild", arg)
