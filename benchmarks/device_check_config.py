"""The demo's stages at the real configs' sizes for a few steps, for benchmarks/device_check.sh.

The smoke worlds of `experiments/synthetic_urban_to_forest.py:smoke` (2 runs x 40 scans each,
generated in seconds) with the real configs' encoder (`experiments/common.py`: 4,096 points,
three set-abstraction levels) and GCC size (256 correspondences), every stage for a couple of
steps. It checks that the whole job runs and how much device memory it takes at that size, not
what it learns.

  python -m experiments.run --config=benchmarks/device_check_config.py --workdir=/tmp/device_check_stages
  python -m experiments.run --config=benchmarks/device_check_config.py:cpu ...  # 1,024 points (CPU)
"""

from __future__ import annotations

from experiments.common import base_config
from experiments.synthetic_urban_to_forest import get_config as demo_config


def get_config(arg: str | None = None):
    if arg not in (None, "cpu"):
        raise ValueError(f"unknown config argument {arg!r}; expected nothing or 'cpu'")
    c = demo_config("smoke")
    c.experiment = "device_check_stages"
    real = base_config()
    c.model = real.model
    points = 1024 if arg == "cpu" else int(real.model.num_points)
    if arg == "cpu":
        c.model.update(dict(num_points=points, sa_centres=(256, 64, 16)))
    c.preprocess.source = dict(preset="synthetic", num_points=points, capacity=32768)
    c.preprocess.target = dict(preset="synthetic", num_points=points, capacity=32768)
    c.pretrain.update(dict(num_corr=256, num_neg=256, steps_per_epoch=2, tuples_per_batch=2))
    c.gcc.update(dict(num_corr=int(real.gcc.num_corr), epochs=1, max_anchors=10))
    c.adapt.update(dict(steps_per_epoch=2))
    c.eval.update(dict(scancontext=False))
    return c
