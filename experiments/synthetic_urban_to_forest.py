"""The embedded default: simulated urban HDL-64E source -> simulated forest VLP-16 target.

A "severe" shift in the paper's sense (urban 64-beam to forest 16-beam), generated on this
machine by geoadapt_jax.data.synthetic (deterministic for the seed) the first time it runs.

  python -m experiments.run --config=experiments/synthetic_urban_to_forest.py --workdir=workdir/demo
  python -m experiments.run --config=experiments/synthetic_urban_to_forest.py:quality --workdir=workdir/quality
  python -m experiments.run --config=experiments/synthetic_urban_to_forest.py:short --workdir=workdir/short
  python -m experiments.run --config=experiments/synthetic_urban_to_forest.py:smoke --workdir=/tmp/smoke

Expected on a 2-core CPU: see README.md ("Results on the simulated default").
"""

from __future__ import annotations

import ml_collections

from experiments.common import base_config, dataset


# The quality config: what the encoder study (benchmarks/RESULTS.md, "encoder", docs/encoder.md)
# found worth its minutes, on top of the demo's: re-training (GeoAdapt and the supervised bound
# alike) 10 x 240 steps instead of 6 x 240; the global head over both set-abstraction levels (as
# the demo's); alpha_pos from the GCC's held-out source pairs (at most 0.1% of their negatives
# pass) instead of the fixed 0.95, which means something else for each encoder; SGV re-ranking
# on every point's correspondence, as SpectralGV matches. 78 minutes for every stage of KITTI 05
# on a busy 2-core CPU.
QUALITY = dict(
    adapt=dict(epochs=10, decay_epochs=(8,), steps_per_epoch=240),
    model=dict(global_levels=(0, 1)),
    pseudo=dict(alpha_pos_fpr=1e-3),
    eval=dict(sgv_num_corr=1024),
)

# The short config: the paper's one-level GeM head and 3 x 80 re-training steps, a quarter of the
# demo's stage minutes. The encoder study's "base" lever and the README's short-config KITTI BEV
# columns are this config (docs/encoder.md).
SHORT = dict(
    adapt=dict(epochs=3, decay_epochs=(2,), steps_per_epoch=80),
    model=dict(global_levels=(-1,)),
)


def _lay_over(c: ml_collections.ConfigDict, fields: dict, suffix: str) -> ml_collections.ConfigDict:
    for section, values in fields.items():
        c[section].update(values)
    c.experiment = c.experiment + suffix
    return c


def quality(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Lays QUALITY over a demo config (in place; returns it): the same worlds and pre-training
    schedule; see QUALITY for what changes."""
    return _lay_over(c, QUALITY, "_quality")


def short(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Lays SHORT over a demo config (in place; returns it): the same worlds, pre-training
    schedule and thresholds; see SHORT for what changes."""
    return _lay_over(c, SHORT, "_short")


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = base_config()
    c.experiment = "synthetic_urban_to_forest"
    c.source = dataset("synthetic", "data/synthetic", "sim-urban (HDL-64E)")
    # revisit_changes: what differs between runs of a world (docs/synthetic.md, "Changes between
    # runs"); "v1" regenerates the worlds of generator version 1, where only cars, bushes and
    # canopies changed.
    c.source.generate = ml_collections.ConfigDict(dict(world="urban", sensor="hdl64", runs=4, scans_per_run=500, seed=0,
                                                       revisit_changes="realistic"))
    c.source.holdout_runs = [3]
    c.target = dataset("synthetic", "data/synthetic", "sim-forest (VLP-16)")
    c.target.generate = ml_collections.ConfigDict(dict(world="forest", sensor="vlp16", runs=4, scans_per_run=500, seed=0,
                                                       revisit_changes="realistic"))

    # Yaw-invariant point features (the reverse traversals then look alike without having to
    # learn rotation invariance) and L2-normalised descriptors with a 0.2 margin.
    c.model.update(dict(
        num_points=1024, sa_centres=(256, 64), sa_k=(16, 16), sa_radius=(None, None),
        sa_mlps=((32, 64), (64, 128)), fp_mlps=((64,), (32,)), global_mlp=(256,),
        yaw_invariant=True, global_normalize=True,
        # The global head pools both set-abstraction levels (256 and 64 centres) and concatenates
        # them: on the forest it lifts source only from 9.0 to 19.8 R@1 and GeoAdapt's anchors
        # from 74 to 338 (docs/encoder.md, "On the simulated forest").
        global_levels=(0, 1),
    ))
    # Light augmentation: random block removal and translation of the MinkLoc3D recipe are sized
    # for normalised submaps; on single scans around the sensor a block can erase most points.
    c.augment = ml_collections.ConfigDict(dict(enabled=True, block_p=0.0, translation=0.0, flip_x=0.0, flip_y=0.0))
    c.preprocess.source = dict(preset="synthetic", num_points=1024)
    c.preprocess.target = dict(preset="synthetic", num_points=1024)
    c.pretrain.update(dict(epochs=5, decay_epochs=(4,), tuples_per_batch=8, steps_per_epoch=100, margin=0.2,
                           num_corr=256, num_neg=256, corr_max_dist=0.3, corr_icp_dist=0.6, corr_icp_iters=30,
                           val_max_queries=200))
    # The GCC reads each pair against its anchor's other candidates (gcc.GCCConfig.context): the
    # paper's profile-only classifier, calibrated on urban HDL-64E features, finds almost no
    # forest pair above alpha_pos (docs/gcc.md, "Anchor context"). Its MLP trains in seconds,
    # so 30 epochs instead of 5.
    c.gcc.update(dict(d_thr=1.2, epochs=30, max_anchors=1000, context="anchor"))
    # 6 epochs of 240 steps instead of 40 epochs (the CPU budget), so lr 3e-4 rather than 1e-4;
    # the supervised bound uses the same schedule. An epoch is its 240 steps even when few target
    # clouds are pseudo-labelled (fill_epochs: the passes over them repeat), so GeoAdapt trains
    # as many steps as the supervised bound. (3 x 80 steps, the short config, leaves the
    # supervised bound at 25.7 R@1, below ScanContext's 45.9.)
    c.adapt.update(dict(epochs=6, decay_epochs=(5,), lr=3e-4, steps_per_epoch=240, margin=0.2, fill_epochs=True))
    # Clouds the descriptor does not even retrieve among an anchor's top 50 count as its
    # negatives too (pseudo_labels.PseudoLabels.to_pair_labels).
    c.pseudo.update(dict(k=50, negatives="unretrieved"))

    if arg == "quality":
        quality(c)
    elif arg == "short":
        short(c)
    elif arg == "smoke":
        # Minutes-long end-to-end run of every stage on tiny worlds (used by the test suite).
        c.source.root = c.target.root = "data/synthetic_smoke"
        c.source.generate.update(dict(runs=2, scans_per_run=40))
        c.source.holdout_runs = [1]
        c.target.generate.update(dict(runs=2, scans_per_run=40))
        c.model.update(dict(num_points=256, sa_centres=(64, 16), sa_k=(8, 8), sa_mlps=((16,), (32,)),
                            fp_mlps=((16,), (16,)), global_mlp=(64,), global_dim=64))
        c.preprocess.source = dict(preset="synthetic", num_points=256, capacity=32768)
        c.preprocess.target = dict(preset="synthetic", num_points=256, capacity=32768)
        c.pretrain.update(dict(epochs=1, decay_epochs=(), steps_per_epoch=3, tuples_per_batch=2, num_corr=64,
                               num_neg=64, corr_icp=False, val_max_queries=10))
        c.gcc.update(dict(num_corr=64, epochs=1, max_anchors=20))
        # The one-epoch GCC of this tiny run is far from calibrated (its betas lie around 0.2-0.3),
        # so the thresholds sit inside that range: some candidates become pseudo-positives and the
        # adaptation stage really runs (the test suite checks that it does).
        c.pseudo.update(dict(k=5, pair_chunk=16, alpha_pos=0.28, alpha_neg=0.25))
        c.adapt.update(dict(epochs=1, decay_epochs=(), steps_per_epoch=2, tuples_per_batch=2))
        c.eval.update(dict(sgv_top_k=5))
        c.embed_batch = 8
    elif arg:
        raise ValueError(f"unknown config argument {arg!r}; expected nothing, 'quality', 'short' or 'smoke'")
    return c
