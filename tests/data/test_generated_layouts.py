"""The simulated layouts as the generator writes them, through the regular loaders (slow)."""

import numpy as np
import pytest

from geoadapt_jax.data import PreprocessConfig, TupleBatcher, load_synthetic, mine_pairs


@pytest.mark.slow
@pytest.mark.parametrize("world,sensor", [("forest", "vlp16"), ("urban", "hdl64")])
def test_generated_dataset_loads_and_batches(tmp_path, world, sensor):
    synthetic = pytest.importorskip("geoadapt_jax.data.synthetic")
    root = synthetic.generate_dataset(world, sensor, runs=2, scans_per_run=24, seed=0, out=tmp_path, progress=False)
    ds = load_synthetic(root)
    assert len(ds) == 48 and ds.names and set(ds.sequence.tolist()) == {0, 1}
    assert np.all(np.diff(ds.timestamps[ds.sequence == 0]) > 0)
    if world == "forest":
        assert ds.splits["query"].size > 0 and ds.splits["train"].size > 0
        assert np.intersect1d(ds.splits["query"], ds.splits["train"]).size == 0
        assert len(ds.eval_pairs()) == 2
    labels = mine_pairs(ds.positions(), 3.0, 20.0, sequence=ds.sequence, same_sequence=False)
    assert labels.valid_anchors().size > 0  # the runs revisit each other
    view = ds.subset("train").without_poses()
    b = TupleBatcher(ds, labels, 2, PreprocessConfig.for_dataset(ds.name), None, seed=0)
    batch = next(b.epoch(0))
    assert batch["xyz"].shape == (6, 1024, 3) and np.asarray(batch["mask"]).sum(1).min() > 100
    assert len(view) == ds.splits["train"].size
