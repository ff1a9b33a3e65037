"""Changes between runs: each group is present with its drawn magnitude, "v1" is generator version
1 byte for byte, the generator stays deterministic, and poses stay exact under the new sensor
mounting (a static surface seen from two runs lands where it is)."""

import dataclasses
import hashlib
import json

import jax
import numpy as np
import pytest

from geoadapt_jax.data.synthetic import (
    HIT_TERRAIN, SENSORS, ScanCaster, SensorEffects, generate_dataset, generate_demo, get_revisit_changes,
    make_runs, make_world,
)
from geoadapt_jax.data.synthetic import revisits as rv
from geoadapt_jax.data.synthetic.primitives import (
    BUSH, CANOPY, CLUTTER, CYLINDER, FERN, MATERIAL_IDS, PEDESTRIAN, STATIC, TRAFFIC, TREE_NEW,
)
from geoadapt_jax.data.synthetic.trajectory import Polyline

SEED, ROUTE = 3, 250.0


@pytest.fixture(scope="module")
def worlds():
    """The same base world under every setting that the tests compare."""
    out = {}
    for name in ("forest", "urban", "campus"):
        for spec in ("v1", "realistic", "sensor", "lateral"):
            out[name, spec] = make_world(name, SEED, route_length=ROUTE, revisit_changes=spec)
    return out


def _trunks(prims):
    return np.flatnonzero((prims.kind == CYLINDER) & (prims.material == MATERIAL_IDS["bark"]) &
                          (prims.change == STATIC))


def test_specs_and_bad_specs():
    assert get_revisit_changes(None).name == "realistic" and get_revisit_changes("v1").groups == ()
    assert get_revisit_changes("none").name == "v1"
    assert get_revisit_changes("sensor+trees").groups == ("trees", "sensor")  # canonical order
    assert get_revisit_changes("trees,seasons").name == "trees+seasons"
    assert get_revisit_changes(",".join(rv.GROUPS)).name == "realistic"
    for bad in ("winter", "trees+snow", "+"):
        with pytest.raises(ValueError, match="unknown revisit_changes"):
            get_revisit_changes(bad)
    with pytest.raises(ValueError, match="unknown revisit change group"):
        rv.RevisitChanges(("trees", "snow"))


def test_base_scene_does_not_depend_on_the_changes(worlds):
    a, b = worlds["forest", "v1"].primitives, worlds["forest", "realistic"].primitives
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_trees_sway_shift_grow_fall_and_saplings_appear(worlds):
    w, v1 = worlds["forest", "realistic"], worlds["forest", "v1"]
    base = w.primitives
    t = _trunks(base)
    axis0 = base.rot[t][:, :, 2]
    foot0 = base.center[t] - axis0 * base.half[t, 2:3]
    fallen_before = np.zeros(len(t), bool)
    saplings_before = 0
    for run in range(4):
        p, valid = w.primitives_for_run(run)
        axis = p.rot[t][:, :, 2]
        standing = axis[:, 2] > 0.5
        fallen = ~standing
        assert np.all(fallen >= fallen_before)  # a fallen tree stays down
        fallen_before = fallen
        s = standing
        foot = p.center[t[s]] - axis[s] * p.half[t[s], 2:3]
        shift = np.linalg.norm(foot[:, :2] - foot0[s, :2], axis=1)
        assert shift.max() <= rv.TRUNK_SHIFT_MAX * np.sqrt(2) + 1e-9
        assert np.median(shift) > 0.3 * rv.TRUNK_SHIFT_SD  # the drawn displacement is there
        np.testing.assert_allclose(foot[:, 2], foot0[s, 2], atol=1e-9)  # the foot stays in the ground
        tilt = np.degrees(np.arccos(np.clip(np.sum(axis[s] * axis0[s], 1), -1, 1)))
        assert tilt.max() <= rv.SWAY_MAX_DEG + 1e-6 and np.median(tilt) > 0.2
        grow = p.half[t[s], 2] / base.half[t[s], 2]
        assert np.all(grow >= 1.0) and np.all(grow <= 1.0 + rv.GROWTH_PER_RUN * run + 1e-12)
        if run:
            assert grow.max() > 1.0 + 0.5 * rv.GROWTH_PER_RUN * run
        # Fallen trunks lie on the ground (their ends at most their radius above it) without crowns.
        f = t[fallen]
        ends = p.center[f][:, None, :] + np.array([-1, 1])[None, :, None] * (p.rot[f][:, :, 2] * p.half[f, 2:3])[:, None]
        gap = ends[..., 2] - w.terrain.height(ends[..., :2]) - p.half[f, 0][:, None]
        assert np.abs(gap).max(initial=0) < 1e-6
        new = np.flatnonzero(valid & (p.change == TREE_NEW))
        assert len(new) > saplings_before or run == 0
        saplings_before = len(new)
        # Control: version 1 keeps every trunk where it was, in every run.
        pv, vv = v1.primitives_for_run(run)
        np.testing.assert_array_equal(pv.center[t], base.center[t])
        np.testing.assert_array_equal(pv.rot[t], base.rot[t])
        assert pv.count == base.count and np.all(vv[t])
    assert fallen_before.sum() >= 1  # over 3 intervals at 2% some trees fell
    assert fallen_before.mean() < 0.15


def test_crowns_move_with_their_trunks_and_follow_the_seasons(worlds):
    w = worlds["forest", "realistic"]
    base = w.primitives
    crown = np.flatnonzero(base.change == CANOPY)
    leaves = [rv.leafiness(r) for r in range(4)]
    assert max(leaves) - min(leaves) > 0.6  # the runs span the seasons
    bare_counts = []
    for run in range(4):
        p, valid = w.primitives_for_run(run)
        por = w.porosity_for_run(run)
        assert por.shape == (p.count,)
        bare_counts.append(int(np.sum(np.isclose(por[crown], rv.POROSITY["bare"]))))
        moved = np.linalg.norm(p.center[crown, :2] - base.center[crown, :2], axis=1)
        assert np.median(moved[valid[crown]]) > 0.02  # crowns sway with the trunk
        solid = (base.change == STATIC) & (base.material != MATERIAL_IDS["foliage"])
        assert np.all(por[:base.count][solid] == 0) and np.all(por[:base.count][crown] > 0)
        ferns = p.change == FERN
        assert ferns.sum() > 100 and np.all(por[ferns] == rv.FERN_POROSITY)  # the seasonal ground layer
    order = np.argsort(leaves)
    assert bare_counts[order[0]] > bare_counts[order[-1]]  # more bare crowns in the leaf-off run
    assert worlds["forest", "v1"].porosity_for_run(1) is None  # control: solid foliage in version 1
    # Bushes are smaller in the leaf-off run than in full leaf (same bush, both present).
    bush = base.change == BUSH
    lo, hi = (w.primitives_for_run(int(order[i])) for i in (0, -1))
    both = np.flatnonzero(bush & lo[1][:base.count] & hi[1][:base.count])
    assert np.median(lo[0].half[both, 2] / hi[0].half[both, 2]) < 0.9


def test_vehicles_and_pedestrians(worlds):
    w = worlds["urban", "realistic"]
    line = Polyline(w.route)
    for run in (0, 1):
        p, valid = w.primitives_for_run(run)
        traffic = np.flatnonzero(valid & (p.change == TRAFFIC))
        people = np.flatnonzero(valid & (p.change == PEDESTRIAN))
        expect = line.length / rv.TRAFFIC_SPACING
        assert 0.5 * expect < len(traffic) < 1.6 * expect
        assert len(people) > 0.4 * line.length / rv.PEDESTRIAN_SPACING["urban"]
        # Oncoming traffic keeps to the other side of the centreline from the run's lane.
        pts, tan = rv._route_points(w.route, 0.5)
        d = p.center[traffic, :2][:, None] - pts[None]
        k = np.argmin(np.linalg.norm(d, axis=-1), axis=1)
        left = np.sum(d[np.arange(len(k)), k] * np.stack([-tan[k, 1], tan[k, 0]], 1), 1)
        own_side = 1.0 if run % 2 else -1.0
        assert np.mean(np.sign(left) == -own_side) > 0.9
        assert np.median(np.abs(left)) == pytest.approx(2.1, abs=0.3)
    a, b = (w.primitives_for_run(r)[0] for r in (0, 2))
    assert not np.array_equal(a.center[a.change == PEDESTRIAN][:5], b.center[b.change == PEDESTRIAN][:5])
    assert worlds["urban", "v1"].primitives_for_run(0)[0].count == w.primitives.count  # control: no additions
    c = worlds["campus", "realistic"].primitives_for_run(0)
    assert np.sum(c[1] & (c[0].change == PEDESTRIAN)) > 5 and not np.any(c[0].change == TRAFFIC)


def test_ground_changes_per_run(worlds):
    w = worlds["forest", "realistic"]
    xy = np.random.default_rng(0).uniform(-100, 100, (2000, 2))
    h = [w.terrain_for_run(r).height(xy) - w.terrain.height(xy) for r in range(2)]
    for d in h:
        assert np.abs(d).max() <= rv.GROUND_TERMS * rv.GROUND_AMP + 1e-12
        assert np.std(d) > 0.3 * rv.GROUND_AMP
    assert np.abs(h[0] - h[1]).max() > 0.02  # another relief in another run
    p, valid = w.primitives_for_run(0)
    assert np.sum(valid & (p.change == CLUTTER)) > 10  # fallen branches
    assert worlds["forest", "v1"].terrain_for_run(1) is worlds["forest", "v1"].terrain  # control
    assert worlds["urban", "realistic"].terrain_for_run(1) is worlds["urban", "realistic"].terrain  # asphalt


def test_sensor_mounting_is_in_the_poses(worlds):
    """Only the sensor group on: same path as version 1, the poses moved by the drawn extrinsic."""
    for name in ("forest", "urban"):
        a = make_runs(worlds[name, "v1"], 3, 60, SEED, "vlp16")
        b = make_runs(worlds[name, "sensor"], 3, 60, SEED, "vlp16")
        offsets = []
        for ra, rb in zip(a, b):
            e = rb.sensor
            assert ra.sensor == SensorEffects()
            assert abs(e.mount_offset) <= rv.MOUNT_HEIGHT_MAX and max(map(abs, e.tilt_deg)) <= rv.MOUNT_TILT_MAX_DEG
            np.testing.assert_array_equal(ra.poses[:, :2, 3], rb.poses[:, :2, 3])
            np.testing.assert_allclose(rb.poses[:, 2, 3] - ra.poses[:, 2, 3], e.mount_offset, atol=1e-12)
            rel = np.swapaxes(ra.poses[:, :3, :3], 1, 2) @ rb.poses[:, :3, :3]
            np.testing.assert_allclose(rel, np.broadcast_to(rv.tilt_rotation(e.tilt_deg), rel.shape), atol=1e-12)
            assert rv.RANGE_NOISE_SCALE[0] <= e.range_noise_scale <= rv.RANGE_NOISE_SCALE[1]
            assert rv.EXTRA_DROPOUT[0] <= e.extra_dropout <= rv.EXTRA_DROPOUT[1]
            offsets.append(e.mount_offset)
        assert np.ptp(offsets) > 0.005  # each run its own mounting


def test_lateral_line_varies_per_run_within_the_track(worlds):
    for name in ("forest", "urban", "campus"):
        a = make_runs(worlds[name, "v1"], 4, 150, SEED, "vlp16")
        b = make_runs(worlds[name, "lateral"], 4, 150, SEED, "vlp16")
        lo, hi = rv.LATERAL_LIMITS[name]
        spread = []
        for ra, rb in zip(a, b):
            side = 1.0 if rb.reverse else -1.0
            own = side * rb.offset
            assert own.min() >= lo - 1e-12 and own.max() <= hi + 1e-12
            spread.append(np.mean(rb.offset - ra.offset))
            assert np.std(rb.offset - ra.offset) > 0.05 or np.all((own == lo) | (own == hi))  # varies along
            # The positions follow the offset: route point + offset to the left.
            xy, tan = Polyline(worlds[name, "lateral"].route).at(rb.arc)
            left = np.stack([-tan[:, 1], tan[:, 0]], 1)
            np.testing.assert_allclose(rb.poses[:, :2, 3], xy + left * rb.offset[:, None], atol=1e-9)
        assert np.ptp(spread) > 0.2, (name, spread)


def test_extra_range_noise_and_dropout_match_their_draws(worlds):
    w = worlds["urban", "v1"]
    sensor = dataclasses.replace(SENSORS["vlp16"], name="vlp16_noisy", azimuth_steps=180, range_noise=0.05,
                                 dropout=0.0)
    prims, valid = w.primitives_for_run(0)
    pose = make_runs(w, 1, 20, SEED, sensor)[0].poses[7]
    key = jax.random.key(4)
    plain = ScanCaster(prims, valid, w.terrain, sensor).cast(pose, key)
    e = SensorEffects(range_noise_scale=1.5, extra_dropout=0.2)
    worse = ScanCaster(prims, valid, w.terrain, sensor, effects=e).cast(pose, key)
    assert np.all(worse.valid <= plain.valid)
    kept = worse.valid.sum() / plain.valid.sum()
    assert abs(kept - 0.8) < 0.03, kept
    both = worse.valid
    dr = np.linalg.norm(worse.xyz[both], axis=1) - np.linalg.norm(plain.xyz[both], axis=1)
    expect = 0.05 * np.sqrt(1.5 ** 2 - 1)
    assert abs(np.std(dr) / expect - 1) < 0.1, (np.std(dr), expect)
    # Along the ray: directions are unchanged.
    u0 = plain.xyz[both] / np.linalg.norm(plain.xyz[both], axis=1, keepdims=True)
    u1 = worse.xyz[both] / np.linalg.norm(worse.xyz[both], axis=1, keepdims=True)
    np.testing.assert_allclose(u0, u1, atol=1e-5)
    # Control: neutral effects give the same scan.
    same = ScanCaster(prims, valid, w.terrain, sensor, effects=SensorEffects()).cast(pose, key)
    np.testing.assert_array_equal(same.xyz, plain.xyz)


def test_foliage_gaps(worlds, tiny_sensor, tiny_config):
    w = worlds["forest", "v1"]
    prims, valid = w.primitives_for_run(0)
    pose = make_runs(w, 1, 40, SEED, tiny_sensor)[0].poses[17]
    key = jax.random.key(2)
    solid = ScanCaster(prims, valid, w.terrain, tiny_sensor, tiny_config).cast(pose, key)
    foliage = prims.material == MATERIAL_IDS["foliage"]
    on_foliage = np.isin(solid.hit, np.flatnonzero(foliage))
    assert on_foliage.sum() > 100
    zero = ScanCaster(prims, valid, w.terrain, tiny_sensor, tiny_config, porosity=np.zeros(prims.count)).cast(pose, key)
    np.testing.assert_array_equal(zero.xyz, solid.xyz)  # control: porosity 0 is the solid cast
    por = np.where(foliage, 0.5, 0.0)
    half = ScanCaster(prims, valid, w.terrain, tiny_sensor, tiny_config, porosity=por).cast(pose, key)
    still = np.isin(half.hit, np.flatnonzero(foliage))
    # Rays that hit solid things first are unchanged; about half of the foliage hits pass on.
    np.testing.assert_array_equal(half.hit[~on_foliage & (solid.hit >= 0)], solid.hit[~on_foliage & (solid.hit >= 0)])
    frac = np.sum(on_foliage & (half.hit == solid.hit)) / on_foliage.sum()
    assert 0.35 < frac < 0.75, frac
    assert np.sum(on_foliage & ~still & (half.hit != -2)) > 20  # passed rays hit what lies behind
    brute = ScanCaster(prims, valid, w.terrain, tiny_sensor, tiny_config, porosity=por).cast(pose, key, brute=True)
    np.testing.assert_array_equal(brute.hit[half.valid], half.hit[half.valid])  # culling still exact
    again = ScanCaster(prims, valid, w.terrain, tiny_sensor, tiny_config, porosity=por).cast(pose, key)
    np.testing.assert_array_equal(again.xyz, half.xyz)  # deterministic for the key
    fully = ScanCaster(prims, valid, w.terrain, tiny_sensor, tiny_config, porosity=np.where(foliage, 1.0, 0.0))
    assert not np.any(np.isin(fully.cast(pose, key).hit, np.flatnonzero(foliage)))


def test_poses_stay_exact_a_static_surface_lands_in_place(worlds, tiny_sensor, tiny_config, surface_residual,
                                                          to_world):
    """Scans of two runs through one place, with every change on: returns off static primitives
    and the ground, moved by the written poses, lie on those surfaces; the version-1 pose (without
    the run's mounting offset and tilt) puts them off."""
    w = worlds["forest", "realistic"]
    runs = make_runs(w, 2, 40, SEED, tiny_sensor)
    # The same paths and ground without the sensor group: poses without the mounting changes.
    unmounted = make_runs(dataclasses.replace(w, changes=get_revisit_changes("lateral+ground")), 2, 40, SEED,
                          tiny_sensor)
    for r, run in enumerate(runs):
        prims, valid = w.primitives_for_run(r)
        e = run.sensor
        assert abs(e.mount_offset) > 0.005 or max(map(abs, e.tilt_deg)) > 0.2
        caster = ScanCaster(prims, valid, w.terrain_for_run(r), tiny_sensor, tiny_config, effects=e,
                            porosity=w.porosity_for_run(r))
        pose = run.poses[20]
        scan = caster.cast(pose, jax.random.key(r))
        hit = scan.hit[scan.valid]
        static = (hit >= 0) & (hit < w.primitives.count)
        static[static] = prims.change[hit[static]] == STATIC
        ground = hit == HIT_TERRAIN
        assert static.sum() > 50 and ground.sum() > 50
        pts = to_world(scan, pose)
        assert np.percentile(surface_residual(prims, hit[static], pts[static]), 99) < 2e-3
        ter = w.terrain_for_run(r)
        assert np.percentile(np.abs(pts[ground, 2] - ter.height(pts[ground, :2])), 99) < 2e-3
        # Control: the same scan under the pose without this run's mounting offset and tilt.
        wrong = to_world(scan, unmounted[r].poses[20])
        assert np.median(np.abs(wrong[ground, 2] - ter.height(wrong[ground, :2]))) > 0.02


def test_generator_is_deterministic_and_records_the_changes(tmp_path, tiny_sensor, tiny_config):
    def digest(root):
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    a = generate_dataset("forest", tiny_sensor, 2, 4, SEED, tmp_path / "a", config=tiny_config, route_length=150.0,
                         progress=False)
    b = generate_dataset("forest", tiny_sensor, 2, 4, SEED, tmp_path / "b", config=tiny_config, route_length=150.0,
                         progress=False)
    assert digest(a) == digest(b)
    meta = json.loads((a / "meta.json").read_text())
    assert meta["generator_version"] == 2 and meta["revisit_changes"] == "realistic"
    w = make_world("forest", SEED, route_length=150.0)
    runs = make_runs(w, 2, 4, SEED, tiny_sensor)
    for rec, run in zip(meta["revisits"], runs):
        assert rec["mount_offset_m"] == pytest.approx(run.sensor.mount_offset, abs=1e-6)
        assert rec["tilt_deg"] == pytest.approx(list(run.sensor.tilt_deg), abs=1e-6)
        assert rec["added"]["saplings"] > 0 and rec["added"]["branches"] > 0
    # The written poses are the true sensor poses: height above the run's ground = mount + offset.
    from geoadapt_jax import io

    for r, run in enumerate(runs):
        _, poses = io.read_wild_places_poses(a / "Forest" / f"{r + 1:02d}" / "poses_aligned.csv")
        z = poses[:, 2, 3] - w.terrain_for_run(r).height(poses[:, :2, 3])
        np.testing.assert_allclose(z, tiny_sensor.mount_height + meta["revisits"][r]["mount_offset_m"], atol=1e-5)
    c = generate_dataset("forest", tiny_sensor, 2, 4, SEED, tmp_path / "c", config=tiny_config, route_length=150.0,
                         progress=False, revisit_changes="v1")
    assert digest(c) != digest(a)
    assert "revisits" not in json.loads((c / "meta.json").read_text())


# Generator version 1's datasets, recorded with its own code (the commit before version 2):
# 2 runs x 5 scans, seed 3, 150 m route, the tiny noise-free VLP-16 of conftest and capacity
# 256. Digest = sha256 of the JSON {relative path: sha256 of the file} with sorted keys. The
# forest's bytes differ between the two CPU models of the machines this suite has run on (their
# vectorised float kernels round differently), so
# each one's digest is listed; on each, the version-1 code and revisit_changes="v1" write the
# same bytes. The urban bytes agree on both.
V1_DATASETS = {"forest": ("f7ce340d83a49317", {"1eaf8714be5d44f703e7bc625556d3e5207d8bd25d3c0cd6690b443db728b4fd",
                                               "48026eabd18847ec3e01eb19efe62c17be695efb3d074759d7c90f099b44ab89"}),
               "urban": ("d95f1cbe01551cf8", {"39226c91c8975c6c5178be11dd1981b7128d5a90beb2ef30ea157c9b0dd67fe6"})}


@pytest.mark.parametrize("world", ["forest", "urban"])
def test_v1_writes_version_1_byte_for_byte(tmp_path, tiny_sensor, tiny_config, world):
    root = generate_dataset(world, tiny_sensor, 2, 5, 3, tmp_path, config=tiny_config, route_length=150.0,
                            progress=False, revisit_changes="v1")
    files = {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(root.rglob("*")) if p.is_file()}
    meta = json.loads((root / "meta.json").read_text())
    assert meta["params_hash"] == V1_DATASETS[world][0] and meta["generator_version"] == 1
    assert hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest() in V1_DATASETS[world][1]


def test_demo_folders_of_version_1_stay_complete_and_the_new_default_says_what_to_do(tmp_path):
    # Folders of the demo written by generator version 1 are still complete under "v1": no casting.
    for name, digest in (("urban_hdl64", "48f953c9431060ba"), ("forest_vlp16", "298d6afbc45016a2")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "meta.json").write_text(json.dumps(
            {"params_hash": digest, "complete": True, "world": name.split("_")[0], "generator_version": 1}))
    assert generate_demo(tmp_path, progress=False, revisit_changes="v1") == {
        "source": tmp_path / "urban_hdl64", "target": tmp_path / "forest_vlp16"}
    # The new default is another dataset: refused, with what to do.
    with pytest.raises(FileExistsError) as e:
        generate_demo(tmp_path, progress=False)
    msg = str(e.value)
    for part in ("urban_hdl64", "generator_version=1", "revisit_changes=v1", "revisit_changes=realistic",
                 "--revisit-changes v1", "--out", "--overwrite"):
        assert part in msg, (part, msg)
    # Nothing written but the lock file the refused generator took beside the folder.
    names = sorted(p.name for p in tmp_path.rglob("*") if p.name != ".urban_hdl64.lock")
    assert names == ["forest_vlp16", "meta.json", "meta.json", "urban_hdl64"]
    assert json.loads((tmp_path / "urban_hdl64" / "meta.json").read_text())["params_hash"] == "48f953c9431060ba"
