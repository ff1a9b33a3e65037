"""The driver's stage plan (``pipeline.plan_stages``) against the rules it replaced, written out as
set arithmetic, for every combination of wanted stages and completed markers."""

from __future__ import annotations

import itertools

import pytest

from geoadapt_jax import pipeline

MARKABLE = ("pseudo_label", "adapt", "supervised")


def _old_rules(want: set, marked: set) -> set:
    plan = {"pretrain"} if want else set()
    if want & {"gcc", "pseudo_label", "adapt", "evaluate"}:
        plan.add("gcc")
    if want & {"pseudo_label", "adapt"} or ("evaluate" in want and "pseudo_label" in marked):
        plan.add("pseudo_label")
    if "adapt" in want or ("evaluate" in want and "adapt" in marked):
        plan.add("adapt")
    if "supervised" in want or ("evaluate" in want and "supervised" in marked):
        plan.add("supervised")
    return plan | ({"evaluate"} & want)


def test_plan_matches_the_old_rules_everywhere():
    checked = 0
    for r in range(1, len(pipeline.ALL_STAGES) + 1):
        for want in itertools.combinations(pipeline.ALL_STAGES, r):
            for k in range(len(MARKABLE) + 1):
                for marked in itertools.combinations(MARKABLE, k):
                    old = _old_rules(set(want), set(marked))
                    if "adapt" in old and "pseudo_label" not in old:
                        continue  # the old rules then read labels that were never loaded (a crash)
                    plan = pipeline.plan_stages(want, lambda s, m=set(marked): s in m)
                    assert set(plan) == old, (want, marked)
                    assert list(plan) == [s for s in pipeline.ALL_STAGES if s in plan]  # in stage order
                    checked += 1
    assert checked > 400


def test_plan_loads_labels_for_an_adapted_model():
    # Evaluating a workdir whose adapt stage ran needs its pseudo-labels too (the old rules crashed).
    assert pipeline.plan_stages(["evaluate"], lambda s: s == "adapt") == (
        "pretrain", "gcc", "pseudo_label", "adapt", "evaluate")


def test_every_need_comes_first():
    order = {s.name: i for i, s in enumerate(pipeline.STAGES)}
    for s in pipeline.STAGES:
        assert all(order[n] < order[s.name] for n in s.needs + s.reads_if_done), s.name


def test_unknown_stage_names_are_refused():
    with pytest.raises(ValueError, match=r"unknown stages \['pretrian'\]"):
        pipeline.plan_stages(["pretrian"], lambda s: False)
