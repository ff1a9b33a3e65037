"""The encoder study's lever table: combinations are exactly their parts, and a lever that reuses
another's pre-training is trained after it."""

import pytest

from benchmarks.encoder import LEVERS, ordered_levers


def test_reused_levers_exist_and_change_nothing_pretraining_reads():
    for name, (_, overrides, reuse) in LEVERS.items():
        if reuse is None:
            continue
        assert reuse in LEVERS and LEVERS[reuse][2] is None, name
        # What a reusing lever adds to its source lever must leave the model and pre-training alone.
        added = [o for o in overrides if o not in LEVERS[reuse][1]]
        assert added and all(o.startswith("--config.adapt.") for o in added), (name, added)
        assert all(o in overrides for o in LEVERS[reuse][1]), name


@pytest.mark.parametrize("combo, parts", [("multiscale_adapt_x4", ("multiscale", "adapt_x4")),
                                          ("multiscale_adapt_x10", ("multiscale", "adapt_x10"))])
def test_combinations_are_their_parts(combo, parts):
    union = [o for p in parts for o in LEVERS[p][1]]
    assert sorted(LEVERS[combo][1]) == sorted(union)
    assert sorted(LEVERS["multiscale"][1]) != sorted(LEVERS[combo][1])  # control: a part alone differs


def test_ordered_levers_puts_the_reused_lever_first_once():
    assert ordered_levers(["multiscale_adapt_x4"]) == ["multiscale", "multiscale_adapt_x4"]
    assert ordered_levers(["adapt_x4", "multiscale_adapt_x10", "base", "multiscale"]) == [
        "base", "adapt_x4", "multiscale", "multiscale_adapt_x10"]
    assert ordered_levers(["netvlad", "kpconv"]) == ["netvlad", "kpconv"]  # nothing reused: order kept
    out = ordered_levers(list(LEVERS))
    assert sorted(out) == sorted(LEVERS) and len(out) == len(set(out))
    for n in out:
        if LEVERS[n][2] is not None:
            assert out.index(LEVERS[n][2]) < out.index(n)


def _apply(config, overrides):
    """`--config.a.b=v` overrides (as the study passes them) applied to a config dict."""
    import ast

    for o in overrides:
        key, value = o[len("--config."):].split("=", 1)
        *path, leaf = key.split(".")
        node = config
        for k in path:
            node = node[k]
        value = {"true": "True", "false": "False"}.get(value, value)
        node[leaf] = list(v) if isinstance(v := ast.literal_eval(value), tuple) else v
    return config


def _plain(c):
    import json

    return json.loads(c.to_json_best_effort())


@pytest.mark.parametrize("target", ["forest", "kitti_bev:05", "kitti_bev:02"])
def test_the_demo_is_the_short_config_with_the_x6_lever(target):
    """The study's levers change the short config; the demo's own config is multiscale_adapt_x6 over
    it, and the base lever is not (control)."""
    import importlib

    from benchmarks.encoder import TARGETS

    config_arg = TARGETS[target][0]
    path, arg = config_arg.split(":")
    module = path.removesuffix(".py").replace("/", ".")
    get = importlib.import_module(module).get_config
    short, demo = _plain(get(arg)), _plain(get(arg.replace(",short", "") if "," in arg else None))
    assert arg.endswith("short")
    x6 = _apply(short, LEVERS["multiscale_adapt_x6"][1])
    x6["experiment"] = demo["experiment"]
    assert x6 == demo
    base = _apply(_plain(get(arg)), LEVERS["base"][1])
    base["experiment"] = demo["experiment"]
    assert base != demo


def test_short_config_is_the_paper_head_and_three_short_epochs():
    from experiments import synthetic_urban_to_forest as forest

    c = forest.get_config("short")
    assert tuple(c.model.global_levels) == (-1,)
    assert (c.adapt.epochs, tuple(c.adapt.decay_epochs), c.adapt.steps_per_epoch) == (3, (2,), 80)
    assert c.experiment == "synthetic_urban_to_forest_short"
    d = forest.get_config()
    assert (tuple(d.model.global_levels), d.adapt.epochs, d.adapt.steps_per_epoch) == ((0, 1), 6, 240)
