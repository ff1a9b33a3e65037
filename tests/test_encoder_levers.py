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
