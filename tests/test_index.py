"""The streaming loop-closure index: planted revisit, time window, compilations, persistence, g2o."""

import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from _own_data_scenes import REVISIT_OF, bundle_dir, rot_err_deg, scene  # noqa: F401  (fixtures)
from geoadapt_jax import index as index_lib
from geoadapt_jax import testing
from geoadapt_jax.checkpoints import load_bundle
from geoadapt_jax.io import read_kitti_bin


def _scans(scene):
    files = sorted(os.listdir(scene["dir"]), key=float_stem)
    return [read_kitti_bin(scene["dir"] / f) for f in files]


def float_stem(name):
    return float(os.path.splitext(name)[0])


@pytest.fixture(scope="module")
def filled(scene, bundle_dir):
    """An FPFH index holding the 8 route scans (the revisit is kept back as the query)."""
    idx = index_lib.LoopClosureIndex(load_bundle(bundle_dir), time_window=30.0, top_k=8, beta_threshold=0.0,
                                     features="fpfh", icp=True)
    scans = _scans(scene)
    for s, t in zip(scans[:8], scene["times"][:8]):
        idx.add(s, t)
    return idx, scans


def test_planted_revisit_found_with_accurate_transform(filled, scene):
    """What this proves: with learned-feature-free FPFH correspondences, the GCC's eigenvector
    weights and ICP, the index returns the planted revisit among its verified candidates and
    estimates T_query_candidate within 0.3 m and 2 degrees of the ground truth. It does not
    prove that an untrained GCC separates revisits from other places (its beta is ~0.5)."""
    idx, scans = filled
    cands = idx.query(scans[8], timestamp=100.0)
    assert len(cands) == 8 and sorted(c.id for c in cands) == list(range(8))
    c = next(c for c in cands if c.id == REVISIT_OF)
    t_true = np.linalg.inv(scene["poses"][8]) @ scene["poses"][REVISIT_OF]
    assert np.linalg.norm(c.T_query_candidate[:3, 3] - t_true[:3, 3]) < 0.3
    assert rot_err_deg(c.T_query_candidate, t_true) < 2.0
    assert c.num_inliers >= 3 and 0.0 < c.beta < 1.0 and c.sgv > 0
    # Control: the identity (no registration) is off by the planted 1.8 m and 15 degrees.
    assert np.linalg.norm(t_true[:3, 3]) > 1.5 and rot_err_deg(np.eye(4), t_true) > 14


def test_time_window_and_retrieval_order_match_brute_force(filled):
    idx, scans = filled
    # Every stored scan lies within 30 s of t = 5: nothing may be returned.
    assert idx.query(scans[8], timestamp=5.0) == []
    desc, _, _, _ = idx.encode(scans[8], 99)
    ids, l2 = idx.retrieve(desc, 36.5, 8)  # scans at t <= 6 are at least 30.5 s away; 7 is not
    brute = np.linalg.norm(idx.descriptors - desc[None], axis=1)
    eligible = np.flatnonzero(np.abs(idx.timestamps - 36.5) >= 30.0)
    assert set(ids.tolist()) == set(eligible.tolist()) and 7 not in ids
    np.testing.assert_allclose(l2, np.sort(brute[eligible]), rtol=1e-5)
    with pytest.raises(ValueError, match="k must lie"):
        idx.query(scans[8], k=9)


def test_bounded_compilations_over_many_cloud_sizes(bundle_dir):
    from geoadapt_jax.data import preprocess as pre
    from geoadapt_jax.models import embed

    b = load_bundle(bundle_dir)
    idx = index_lib.LoopClosureIndex(b, time_window=0.0, top_k=4, beta_threshold=2.0)
    rng = np.random.default_rng(0)
    sizes = [300, 4000, 1500, 777, 2500, 3100, 50, 1999]
    program = pre._program(b.preprocess_cfg)
    before = None
    for i, n in enumerate(sizes):
        pts = rng.uniform(-30, 30, (n, 4)).astype(np.float32)
        idx.add_and_query(pts, float(i))
        if i == 1:  # after the first query ran (the index was empty on the very first scan)
            before = (program._cache_size(), embed._cache_size(), index_lib.verify_candidates._cache_size())
    after = (program._cache_size(), embed._cache_size(), index_lib.verify_candidates._cache_size())
    assert after == before, f"recompiled over cloud sizes: {before} -> {after}"
    assert len(idx) == len(sizes)


def test_growable_storage_and_bytes_per_scan(bundle_dir):
    b = load_bundle(bundle_dir)
    idx = index_lib.LoopClosureIndex(b, initial_capacity=2)
    n, c, d = b.model_cfg.num_points, b.model_cfg.local_dim, b.model_cfg.global_dim
    # descriptor, cloud, features, mask, timestamp, odometry step (4x4 float64), its flag, fitness and RMSE
    assert idx.bytes_per_scan == 4 * d + n * (12 + 4 * c + 1) + 8 + 128 + 1 + 16
    k = 5
    rows = idx.add_encoded_rows(np.arange(k * d, dtype=np.float32).reshape(k, d), np.zeros((k, n, 3), np.float32),
                                np.zeros((k, n, c), np.float32), np.ones((k, n), bool), np.arange(k))
    assert rows.tolist() == list(range(k)) and idx._store.capacity == 8
    np.testing.assert_array_equal(idx.descriptors, np.arange(k * d, dtype=np.float32).reshape(k, d))


def test_add_encoded_and_retrieve_are_add_and_its_retrieval(filled, scene, bundle_dir):
    """add_encoded(encode(scan)) stores what add(scan) stores (odometry step included), retrieve
    is the brute-force L2 order, and testing.forget_last_row takes a stored scan back out."""
    _, scans = filled
    kw = dict(time_window=30.0, top_k=8, beta_threshold=0.0, features="fpfh")
    via_add = index_lib.LoopClosureIndex(load_bundle(bundle_dir), **kw)
    via_enc = index_lib.LoopClosureIndex(load_bundle(bundle_dir), **kw)
    times = scene["times"]
    for s, t in zip(scans[:3], times[:3]):
        i = via_add.add(s, t)
        assert via_enc.add_encoded(via_enc.encode(s, len(via_enc)), t) == i
    for a, b in [(via_add.descriptors, via_enc.descriptors), (via_add.timestamps, via_enc.timestamps),
                 *zip(via_add.odometry, via_enc.odometry)]:
        np.testing.assert_array_equal(a, b)
    assert via_enc.odometry.ok[1:].all()  # the odometry step ran (the guards read it)
    desc = via_enc.encode(scans[8], 99)[0]
    ids, l2 = via_enc.retrieve(desc)
    brute = np.linalg.norm(via_enc.descriptors - desc[None], axis=1)
    assert ids.tolist() == np.argsort(brute, kind="stable").tolist() and ids.dtype == np.int64
    np.testing.assert_allclose(l2, np.sort(brute), rtol=1e-5)
    assert via_enc.retrieve(desc, k=1)[0].tolist() == ids[:1].tolist()
    # Store a scan and take it out again: the index is as before and the id is reused.
    before = (via_enc.descriptors, via_enc.timestamps, *via_enc.odometry)
    enc = via_enc.encode(scans[3], len(via_enc))
    assert via_enc.add_encoded(enc, times[3]) == 3 and len(via_enc) == 4
    testing.forget_last_row(via_enc)
    assert len(via_enc) == 3
    for a, b in zip(before, (via_enc.descriptors, via_enc.timestamps, *via_enc.odometry)):
        np.testing.assert_array_equal(a, b)
    assert via_enc.add_encoded(enc, times[3]) == 3
    # Refused while a record refers to the scan, and on an empty index.
    via_enc._records.append(index_lib.LoopClosure(3, 0, times[3], times[0], np.eye(4), 0.9, 0.3, 40, 1.0))
    with pytest.raises(ValueError, match="records refer"):
        testing.forget_last_row(via_enc)
    with pytest.raises(ValueError, match="stores no scan"):
        testing.forget_last_row(index_lib.LoopClosureIndex(load_bundle(bundle_dir), **kw))


def test_save_load_round_trip(filled, scene, tmp_path):
    idx, scans = filled
    idx._records.append(index_lib.LoopClosure(8, 5, 100.0, 5.0, np.eye(4), 0.97, 0.3, 40, 1.5, 3.0, 0.8, 0.1))
    out = idx.save(tmp_path / "idx")
    idx.save(tmp_path / "idx")  # overwrite in place
    assert sorted(os.listdir(tmp_path)) == ["idx"], "temporary folders left behind"
    back = index_lib.LoopClosureIndex.load(out)
    np.testing.assert_array_equal(back.descriptors, idx.descriptors)
    np.testing.assert_array_equal(back.timestamps, idx.timestamps)
    assert back.features == "fpfh" and back.top_k == 8 and back.icp and back.guards == idx.guards
    r = back.records[-1]
    assert len(back.records) == len(idx.records) and (r.query_id, r.candidate_id, r.beta, r.num_inliers) == (8, 5, 0.97, 40)
    assert (r.inlier_spread, r.fitness, r.rmse) == (3.0, 0.8, 0.1)
    np.testing.assert_array_equal(back.odometry.T_prev_this, idx.odometry.T_prev_this)
    assert back.loop_closures(guards=index_lib.GuardConfig.off())[0].candidate_id == 5
    a, b = idx.query(scans[8], timestamp=100.0), back.query(scans[8], timestamp=100.0)
    assert [c.id for c in a] == [c.id for c in b]
    np.testing.assert_allclose([c.beta for c in a], [c.beta for c in b], rtol=1e-6)
    idx._records.clear()
    with pytest.raises(FileNotFoundError, match="index.json"):
        index_lib.LoopClosureIndex.load(tmp_path)


def test_add_and_query_records_closures(scene, bundle_dir):
    idx = index_lib.LoopClosureIndex(load_bundle(bundle_dir), time_window=30.0, top_k=8, beta_threshold=0.0,
                                     features="fpfh", icp=True)
    scans = _scans(scene)
    for s, t in zip(scans, scene["times"]):
        new_id, cands = idx.add_and_query(s, t)
    assert new_id == 8 and len(cands) == 8
    assert len(idx.records) == 8 and {r.query_id for r in idx.records} == {8}
    off = index_lib.GuardConfig.off()
    closures = idx.loop_closures(guards=off)
    # Only the revisit has scans older than 30 s; best_only keeps its best candidate.
    assert len(closures) == 1 and closures[0].query_id == 8
    assert len(idx.loop_closures(best_only=False, guards=off)) == 8
    assert idx.loop_closures(min_beta=1.0, guards=off) == []
    # The route's own odometry: 7 chained steps (1 s apart) and the reference of the relative guards.
    odo = idx.odometry
    assert odo.ok.tolist() == [False] + [True] * 7 + [False]
    ref = odo.reference()
    assert 0.3 < ref[0] <= 1.0 and 0.0 < ref[1] < idx.icp_max_dist
    p = scene["poses"]
    gt = np.linalg.inv(p[:7]) @ p[1:8]
    err = np.linalg.norm(odo.T_prev_this[1:8, :3, 3] - gt[:, :3, 3], axis=1)
    assert err.max() < 0.25, err  # against the scene's poses, which the index never saw
    assert np.linalg.norm(gt[:, :3, 3], axis=1).min() > 1.0  # control: the steps are not trivial
    # With the default guards the lone revisit has no neighbouring query to support it.
    d = idx.decisions()
    assert len(d) == 8 and not any(x.accepted for x in d) and all(x.failed for x in d)
    true = next(x for x in d if x.closure.candidate_id == REVISIT_OF)
    assert true.failed == ("support",) and "no neighbour closure within 3.0 s" in true.reason, true
    assert idx.loop_closures() == []


def test_write_g2o(tmp_path):
    rng = np.random.default_rng(0)
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = [1.0, -2.0, 0.5]
    c = index_lib.LoopClosure(12, 3, 50.0, 1.0, t, 0.99, 0.4, 30, 0.8)
    path = tmp_path / "edges.g2o"
    assert index_lib.write_g2o(path, [c], sigma_t=0.5, sigma_r_deg=1.0) == 1
    parts = path.read_text().split()
    assert parts[:3] == ["EDGE_SE3:QUAT", "12", "3"] and len(parts) == 3 + 7 + 21
    vals = np.array(parts[3:], float)
    np.testing.assert_allclose(vals[:3], t[:3, 3])
    np.testing.assert_allclose(Rotation.from_quat(vals[3:7]).as_matrix(), t[:3, :3], atol=1e-7)
    info = np.zeros((6, 6))
    info[np.triu_indices(6)] = vals[7:]
    np.testing.assert_allclose(np.diag(info), [4.0] * 3 + [1 / np.deg2rad(1.0) ** 2] * 3)
    assert np.count_nonzero(info - np.diag(np.diag(info))) == 0


def test_write_g2o_with_a_translation_covariance(tmp_path):
    """The x, y block is the inverse of each closure's covariance, its variances floored at sigma_t^2;
    the rest of the information stays diagonal."""
    t = np.eye(4)
    cs = [index_lib.LoopClosure(12, 3, 50.0, 1.0, t, 0.99, 0.4, 30, 0.8), index_lib.LoopClosure(13, 4, 50.1, 1.1, t, 0.9,
                                                                                                  0.4, 30, 0.8)]
    a = np.deg2rad(30.0)
    u = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    cov = np.stack([u @ np.diag([1.5 ** 2, 0.05 ** 2]) @ u.T, np.diag([0.01, 0.01])])  # a road at 30 deg; a point
    path = tmp_path / "edges.g2o"
    assert index_lib.write_g2o(path, cs, sigma_t=0.2, sigma_r_deg=1.0, translation_cov=cov) == 2
    for line, want_xy in zip(path.read_text().splitlines(),
                             [np.linalg.inv(u @ np.diag([1.5 ** 2, 0.2 ** 2]) @ u.T), np.eye(2) / 0.04]):
        vals = np.array(line.split()[3:], float)
        info = np.zeros((6, 6))
        info[np.triu_indices(6)] = vals[7:]
        info = info + np.triu(info, 1).T
        np.testing.assert_allclose(info[:2, :2], want_xy, rtol=1e-7)
        np.testing.assert_allclose(np.diag(info)[2:], [25.0] + [1 / np.deg2rad(1.0) ** 2] * 3)
        assert np.count_nonzero(info[2:, :2]) == 0 and np.all(np.linalg.eigvalsh(info) > 0)
    # The first edge: weak along the road (1.5 m), as sure as sigma_t across it.
    vals = np.array(path.read_text().splitlines()[0].split()[3:], float)
    info = np.zeros((6, 6))
    info[np.triu_indices(6)] = vals[7:]
    info = info + np.triu(info, 1).T
    along, across = u[:, 0], u[:, 1]
    np.testing.assert_allclose([along @ info[:2, :2] @ along, across @ info[:2, :2] @ across], [1 / 1.5 ** 2, 25.0])
    with pytest.raises(ValueError, match=r"expected a finite translation_cov \[2, 2, 2\], saw \(1, 2, 2\)"):
        index_lib.write_g2o(path, cs, translation_cov=cov[:1])


def test_bad_inputs(bundle_dir):
    b = load_bundle(bundle_dir)
    idx = index_lib.LoopClosureIndex(b)
    with pytest.raises(ValueError, match=r"\[n, 3\] or \[n, 4\]"):
        idx.add(np.zeros((10, 2), np.float32), 0.0)
    assert idx.query(np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)) == []  # empty index
    with pytest.raises(ValueError, match="no GCC"):
        index_lib.LoopClosureIndex(b._replace(gcc_cfg=None, gcc_params=None))
    with pytest.raises(ValueError, match="features"):
        index_lib.LoopClosureIndex(b, features="sift")
    with pytest.raises(TypeError, match="Bundle or a tuple"):
        index_lib.LoopClosureIndex({"params": 1})


def test_measure_candidates_matches_the_one_pair_composition(filled):
    """The index verifies on the GCC's fast path (gcc.verify with its inliers, the transform fitted
    on them); the direct vmap of correspondences -> profile -> fit must give the same numbers,
    padding slots included in the anchor context as invalid."""
    import jax

    idx, scans = filled
    _, xyz, feat, mask = idx.encode(scans[8], 99)
    s = idx._store
    rows = np.array([0, 3, 5, 7, 5, 5])
    valid = np.array([True, True, True, True, False, False])
    args = (idx.gcc_params, xyz, feat, mask, s.xyz[rows], s.feat[rows], s.mask[rows], valid)
    kw = dict(gcc_cfg=idx.gcc_cfg, reg_cfg=idx.registration)
    fast = index_lib.measure_candidates(*args, **kw)
    ref = jax.jit(testing.verify_candidates_reference, static_argnames=("gcc_cfg", "reg_cfg"))(*args, **kw)
    # float32 rounding differs between the two routes: a weight at the inlier threshold may flip.
    for name, a, b, tol in zip(("beta", "sgv", "T", "inliers", "spread"), fast, ref, (1e-5, 1e-5, 2e-2, 1, 2e-2)):
        np.testing.assert_allclose(np.asarray(a)[valid], np.asarray(b)[valid], atol=tol, err_msg=name)
    assert np.asarray(fast[3])[valid].min() >= 3 and np.asarray(fast[4])[valid].max() > 0.5  # not a trivial case
    beta4, _, _, _ = index_lib.verify_candidates(*args, **kw)
    np.testing.assert_array_equal(np.asarray(beta4), np.asarray(fast[0]))


def test_stored_cloud_is_the_encoded_points(filled):
    idx, scans = filled
    _, xyz, _, mask = idx.encode(scans[3], 3)  # the id add() gave it (its preprocessing key)
    got_xyz, got_mask = idx.stored_cloud(3)
    np.testing.assert_array_equal(got_mask, np.asarray(mask))
    np.testing.assert_array_equal(got_xyz[got_mask], np.asarray(xyz)[np.asarray(mask)])
    other_xyz, _ = idx.stored_cloud(4)  # control: another scan's points
    assert not np.array_equal(other_xyz, got_xyz)
    with pytest.raises(IndexError, match="stored scan 8: the index holds 8"):
        idx.stored_cloud(len(idx))
