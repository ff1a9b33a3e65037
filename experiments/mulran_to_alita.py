"""mulran -> alita: a GeoAdapt experiment of the paper on the real datasets.

  python -m experiments.run --config=experiments/mulran_to_alita.py \
      --config.source.root=/path/to/mulran --config.target.root=/path/to/alita --workdir=runs/mulran_to_alita
"""

from experiments._real import make


def get_config(arg=None):
    return make("mulran", "alita", arg)
