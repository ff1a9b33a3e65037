"""Ray casting: returns lie on the surfaces they hit, beams follow the sensor's table, the culled
cast agrees with the un-culled one, and the caster neither recompiles nor depends on jit."""

import dataclasses

import jax
import numpy as np
import pytest

from geoadapt_jax.data.synthetic import (
    BOX, CYLINDER, ELLIPSOID, HIT_TERRAIN, SENSORS, CastConfig, ScanCaster, Sensor, make_runs, make_world,
)
from geoadapt_jax.data.synthetic.primitives import PrimitiveBuilder, Terrain, rot_y, rot_z
from geoadapt_jax.data.synthetic.raycast import cast_scene


def _caster(world, sensor, config, run=0):
    prims, valid = world.primitives_for_run(run)
    return ScanCaster(prims, valid, world.terrain, sensor, config), prims


@pytest.mark.parametrize("world_name", ["urban_world", "forest_world"])
def test_returns_lie_on_the_surface_they_hit(request, world_name, tiny_sensor, tiny_config, surface_residual,
                                             to_world, key):
    world = request.getfixturevalue(world_name)
    caster, prims = _caster(world, tiny_sensor, tiny_config)
    pose = make_runs(world, 1, 40, 0, tiny_sensor)[0].poses[17]
    scan = caster.cast(pose, key)
    pts = to_world(scan, pose)
    hit = scan.hit[scan.valid]
    on_prim, on_ground = hit >= 0, hit == HIT_TERRAIN
    assert on_prim.sum() > 100 and on_ground.sum() > 100, (on_prim.sum(), on_ground.sum())
    res_prim = surface_residual(prims, hit[on_prim], pts[on_prim])
    res_ground = np.abs(pts[on_ground, 2] - world.height(pts[on_ground, :2]))
    assert np.max(res_prim) < 2e-3, np.max(res_prim)
    assert np.max(res_ground) < 2e-3, np.max(res_ground)
    # Control: the same points pushed 5 cm along their rays are off the surface.
    ray = scan.xyz[scan.valid] / np.linalg.norm(scan.xyz[scan.valid], axis=1, keepdims=True)
    pushed = pts + 0.05 * ray @ pose[:3, :3].T
    assert np.median(surface_residual(prims, hit[on_prim], pushed[on_prim])) > 0.01


def _sample_oracle(prims, d, t_max, step=0.02):
    """First-entry distance of rays d [R, 3] from the origin by dense sampling + bisection (float64)."""
    def inside(p, i):  # p: [..., 3] world points, primitive i
        u = (p - prims.center[i]) @ prims.rot[i] / prims.half[i]
        if prims.kind[i] == BOX:
            return np.abs(u).max(-1) <= 1
        if prims.kind[i] == CYLINDER:
            return np.maximum(np.hypot(u[..., 0], u[..., 1]), np.abs(u[..., 2])) <= 1
        return np.linalg.norm(u, axis=-1) <= 1

    ts = np.arange(0.3, t_max, step)
    best = np.full(len(d), np.inf)
    for i in range(prims.count):
        ins = inside(ts[None, :, None] * d[:, None, :], i)
        any_in = ins.any(1)
        j = ins.argmax(1)
        lo, hi = ts[np.maximum(j - 1, 0)], ts[j]
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            m_in = inside(mid[:, None] * d, i)
            lo, hi = np.where(m_in, lo, mid), np.where(m_in, mid, hi)
        best = np.where(any_in, np.minimum(best, hi), best)
    return best


def test_distances_match_a_sampling_oracle(key):
    """Rotated boxes, leaning capped cylinders and ellipsoids around the sensor, flat ground far below."""
    rng = np.random.default_rng(0)
    b = PrimitiveBuilder()
    n = 8
    ang = np.linspace(0, 2 * np.pi, 3 * n, endpoint=False) + rng.uniform(-0.1, 0.1, 3 * n)
    dist = rng.uniform(4, 12, 3 * n)
    centres = np.stack([dist * np.cos(ang), dist * np.sin(ang), rng.uniform(-1.5, 1.5, 3 * n)], 1)
    rots = rot_z(rng.uniform(0, np.pi, 3 * n)) @ rot_y(rng.uniform(-0.6, 0.6, 3 * n))
    halves = rng.uniform(0.3, 1.2, (3 * n, 3))
    for kind, sl in ((BOX, slice(0, n)), (CYLINDER, slice(n, 2 * n)), (ELLIPSOID, slice(2 * n, 3 * n))):
        b.add(kind, centres[sl], halves[sl], rot=rots[sl], material="concrete")
    prims = b.build()
    ground = Terrain(-30.0, np.zeros(0), np.zeros((0, 2)), np.zeros(0), 0)
    sensor = Sensor("probe", tuple(np.linspace(12, -12, 10)), 48, max_range=25.0, min_range=0.3,
                    range_noise=0.0, dropout=0.0, mount_height=1.0)
    caster = ScanCaster(prims, np.ones(prims.count, bool), ground, sensor, CastConfig(capacity=64))
    scan = caster.cast(np.eye(4), key)
    d = sensor.directions().reshape(-1, 3)
    t_oracle = _sample_oracle(prims, d, 25.0)
    t_cast = np.where(scan.valid, np.linalg.norm(scan.xyz, axis=1), np.inf)
    hit_oracle = np.isfinite(t_oracle)
    assert hit_oracle.sum() > 100 and (~hit_oracle).sum() > 50  # both hits and misses are exercised
    np.testing.assert_array_equal(scan.valid, hit_oracle)
    np.testing.assert_allclose(t_cast[hit_oracle], t_oracle[hit_oracle], atol=2e-3)
    # Every kind was hit.
    assert set(prims.kind[scan.hit[scan.valid]]) == {BOX, CYLINDER, ELLIPSOID}


@pytest.mark.parametrize("name", sorted(SENSORS))
def test_elevations_match_the_beam_table(name, urban_world, key):
    sensor = dataclasses.replace(SENSORS[name], azimuth_steps=60)  # range noise and dropout on
    caster, _ = _caster(urban_world, sensor, CastConfig(capacity=256))
    pose = make_runs(urban_world, 1, 40, 0, sensor)[0].poses[5]
    scan = caster.cast(pose, key)
    xyz = scan.xyz[scan.valid]
    elev = np.rad2deg(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    table = np.asarray(sensor.elevations_deg)
    np.testing.assert_allclose(elev, table[scan.ring[scan.valid]], atol=2e-3)
    assert len(np.unique(scan.ring[scan.valid])) >= 0.75 * sensor.beams
    assert table.max() == pytest.approx(max(SENSORS[name].elevations_deg)) and len(table) in (16, 32, 64)
    # Dropout removes about the configured share of otherwise valid returns.
    assert 0.0 < 1.0 - scan.valid.mean() < 0.5


def test_published_fields_of_view():
    fov = {"hdl64": (2.0, -24.9, 64), "os1_64": (16.6, -16.6, 64), "hdl32": (10.67, -30.67, 32),
           "vlp16": (15.0, -15.0, 16)}
    for name, (top, bottom, beams) in fov.items():
        el = SENSORS[name].elevations_deg
        assert (el[0], el[-1], len(el)) == (top, bottom, beams)
        assert np.all(np.diff(el) < 0)


def test_culled_returns_are_exact(forest_world, tiny_sensor, tiny_config, key):
    """Culling may shorten the range (uncertain rays give no return) but never changes a return."""
    pose = make_runs(forest_world, 1, 40, 0, tiny_sensor)[0].poses[20]
    # The forest's runs hold a dense ground layer (revisit changes, "seasons"): a buffer of 512.
    config = dataclasses.replace(tiny_config, capacity=512)
    caster, _ = _caster(forest_world, tiny_sensor, config)
    brute = caster.cast(pose, key, brute=True)
    culled = caster.cast(pose, key)
    assert culled.candidates > config.capacity  # both culling stages are active
    assert not np.any(culled.valid & ~brute.valid)
    np.testing.assert_array_equal(culled.hit[culled.valid], brute.hit[culled.valid])
    np.testing.assert_allclose(culled.xyz[culled.valid], brute.xyz[culled.valid], atol=1e-5)
    assert culled.valid.sum() > 0.7 * brute.valid.sum()
    assert culled.valid.sum() + culled.uncertain >= brute.valid.sum()
    # Control: one primitive per sector loses most returns, and says so, but stays exact.
    starved, _ = _caster(forest_world, tiny_sensor, dataclasses.replace(config, per_sector=1))
    low = starved.cast(pose, key)
    assert low.valid.sum() < 0.5 * brute.valid.sum() and low.overflow > 0 and low.uncertain > 0
    np.testing.assert_array_equal(low.hit[low.valid], brute.hit[low.valid])


def test_second_cast_does_not_recompile(urban_world, tiny_sensor, tiny_config, key):
    caster, _ = _caster(urban_world, tiny_sensor, tiny_config)
    poses = make_runs(urban_world, 1, 40, 0, tiny_sensor)[0].poses
    caster.cast(poses[0], key)
    before = cast_scene._cache_size()
    scans = list(caster.cast_many(poses[1:6], [jax.random.fold_in(key, i) for i in range(5)]))
    assert cast_scene._cache_size() == before
    assert len({int(s.valid.sum()) for s in scans}) > 1  # different scenes, same compiled shape


@pytest.mark.slow  # op-by-op execution compiles every primitive op once: ~40 s on this machine
def test_jit_and_no_jit_agree(forest_world, key):
    """A few primitives of every kind on the forest's heightfield, cast jitted and op by op."""
    g = float(forest_world.height(np.zeros((1, 2)))[0])
    at = lambda deg, r, z: [[r * np.cos(np.radians(deg)), r * np.sin(np.radians(deg)), g + z]]  # noqa: E731
    b = PrimitiveBuilder()  # on the columns at 22.5, 112.5 and -67.5 degrees
    b.add(BOX, at(22.5, 6.0, 1.0), [1.0, 0.5, 2.0], yaw=[0.3], material="concrete")
    b.add(CYLINDER, at(112.5, 5.0, 2.0), [0.4, 0.4, 3.0], rot=rot_y(np.array([0.2])), material="bark")
    b.add(ELLIPSOID, at(-67.5, 5.0, 1.0), [1.5, 1.0, 1.2], material="foliage")
    prims = b.build()
    sensor = Sensor("micro", (5.0, -5.0, -15.0), 8, max_range=60.0, min_range=0.5, range_noise=0.02,
                    dropout=0.1, mount_height=1.6)
    config = CastConfig(capacity=4, per_sector=4, march_steps=8, bisect_iters=4)
    caster = ScanCaster(prims, np.ones(3, bool), forest_world.terrain, sensor, config)
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, g + 1.6]
    jitted = caster.cast(pose, key)
    with jax.disable_jit():
        eager = caster.cast(pose, key)
    np.testing.assert_array_equal(jitted.valid, eager.valid)
    np.testing.assert_array_equal(jitted.hit, eager.hit)
    np.testing.assert_allclose(jitted.xyz, eager.xyz, atol=1e-4)
    assert jitted.valid.sum() > 8 and (jitted.hit == HIT_TERRAIN).any() and (jitted.hit >= 0).any()


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown sensor"):
        ScanCaster(*make_world("campus", 0, route_length=100).primitives_for_run(0),
                   make_world("campus", 0, route_length=100).terrain, "hdl65")
    with pytest.raises(ValueError, match="min_range"):
        dataclasses.replace(SENSORS["vlp16"], min_range=200.0)
    with pytest.raises(ValueError, match="unknown world"):
        make_world("desert", 0)
    with pytest.raises(ValueError, match="half-extents"):
        PrimitiveBuilder().add(BOX, [[0, 0, 0]], [1, 0, 1], material="concrete")
