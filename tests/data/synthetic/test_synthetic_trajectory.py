"""Runs: revisits across reverse and offset traversals, spacing, proper poses, per-run changes."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from geoadapt_jax.data.synthetic import SENSORS, get_revisit_changes, make_runs
from geoadapt_jax.data.synthetic.primitives import BOX, BUSH, CAR, STATIC


@pytest.mark.parametrize("world_name", ["urban_world", "forest_world"])
def test_every_run_revisits_every_other_within_3m(request, world_name):
    world = request.getfixturevalue(world_name)
    runs = make_runs(world, 4, 100, 0, SENSORS["vlp16"])
    assert [r.reverse for r in runs] == [False, True, False, True]
    for i, a in enumerate(runs):
        for j, b in enumerate(runs):
            if i == j:
                continue
            d, k = cKDTree(b.poses[:, :3, 3]).query(a.poses[:, :3, 3])
            assert d.max() < 3.0, (world.name, i, j, d.max())
            fwd_a, fwd_b = a.poses[:, :3, 0], b.poses[k, :3, 0]
            facing = np.sum(fwd_a * fwd_b, 1)
            if a.reverse != b.reverse:  # opposite headings and opposite sides of the route
                assert np.median(facing) < -0.9
                assert np.median(np.abs(a.offset - b.offset[k])) > world.lane_offset
            else:
                assert np.median(facing) > 0.9
    # Control: a traversal 4 m to the side has no partner within 3 m for most scans.
    shifted = runs[0].poses[:, :3, 3] + 4.0 * runs[0].poses[:, :3, 1]
    d, _ = cKDTree(runs[2].poses[:, :3, 3]).query(shifted)
    assert np.mean(d < 3.0) < 0.2


def test_poses_spacing_and_time(forest_world):
    sensor = SENSORS["vlp16"]
    runs = make_runs(forest_world, 2, 120, 5, sensor)
    for k, run in enumerate(runs):
        r = run.poses[:, :3, :3]
        np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
        np.testing.assert_array_equal(run.poses[:, 3], np.broadcast_to([0, 0, 0, 1.0], (120, 4)))
        xyz = run.poses[:, :3, 3]
        # The sensor's height above the run's ground: its mounting height plus the run's offset.
        ground = forest_world.terrain_for_run(k).height(xyz[:, :2])
        np.testing.assert_allclose(xyz[:, 2] - ground, sensor.mount_height + run.sensor.mount_offset, atol=1e-9)
        step = np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1)
        assert 0.6 < step.min() and step.max() < 2.5 and 1.0 < step.mean() < 2.0, (step.min(), step.max())
        assert np.all(np.diff(run.timestamps) > 0.1)
        # The forest platform tilts with the slopes (not a constant orientation).
        assert np.std(np.degrees(np.arccos(np.clip(r[:, 2, 2], -1, 1)))) > 0.3
    assert runs[1].timestamps[0] - runs[0].timestamps[0] > 86400.0


def test_runs_are_deterministic_and_seed_dependent(urban_world):
    a = make_runs(urban_world, 2, 50, 1, "hdl64")
    b = make_runs(urban_world, 2, 50, 1, "hdl64")
    c = make_runs(urban_world, 2, 50, 2, "hdl64")
    np.testing.assert_array_equal(a[1].poses, b[1].poses)
    assert np.abs(a[1].poses - c[1].poses).max() > 0.01


def test_scene_changes_between_runs(urban_world, forest_world):
    # Version 1's jitter, on the same base worlds (the revisit changes are tests/.../test_revisit_changes.py).
    realistic = urban_world
    urban_world = dataclasses.replace(urban_world, changes=get_revisit_changes("v1"))
    forest_world = dataclasses.replace(forest_world, changes=get_revisit_changes("v1"))
    p0, v0 = urban_world.primitives_for_run(0)
    p1, v1 = urban_world.primitives_for_run(1)
    car = urban_world.primitives.change == CAR
    assert car.sum() > 20
    assert np.mean(v0[car] != v1[car]) > 0.2  # cars come and go
    assert np.all(v0[~car]) and np.array_equal(p0.center[~car], p1.center[~car])  # buildings stay
    f0, _ = forest_world.primitives_for_run(0)
    f1, _ = forest_world.primitives_for_run(1)
    bush = forest_world.primitives.change == BUSH
    assert np.abs(f0.half[bush] - f1.half[bush]).max() > 0.05
    np.testing.assert_array_equal(urban_world.primitives_for_run(1)[1], v1)
    # With every change on, the buildings still stay where they are, in every run.
    building = (urban_world.primitives.kind == BOX) & (urban_world.primitives.change == STATIC)
    r0, r1 = (realistic.primitives_for_run(r) for r in (0, 1))
    assert building.sum() > 20 and np.all(r0[1][:len(building)][building]) and np.all(r1[1][:len(building)][building])
    np.testing.assert_array_equal(r1[0].center[:len(building)][building], urban_world.primitives.center[building])


def test_bad_run_requests(urban_world):
    with pytest.raises(ValueError, match="route is"):
        make_runs(urban_world, 1, 10_000, 0, "hdl64")
    with pytest.raises(ValueError, match="runs >= 1"):
        make_runs(urban_world, 0, 10, 0, "hdl64")
