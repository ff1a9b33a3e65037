"""Scoring loop closures against poses (`closure_eval`), each number against a brute-force numpy /
scipy computation on a small constructed trajectory."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoadapt_jax.closure_eval import closure_errors, ground_truth_check, pr_curve, revisit_queries, score_closures
from geoadapt_jax.index import LoopClosure


def _pose(x, y, yaw_deg, z=0.0):
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    t[:3, 3] = [x, y, z]
    return t


def _trajectory():
    """A 40-scan square loop (30 m sides, 3 m and 1 s apart) driven twice: the second lap revisits
    the first 40 s later, 0.5-2.5 m to the side, its height drifting 0..3.9 m (as a bad ground
    truth's would)."""
    rng = np.random.default_rng(0)
    lap = []
    for i in range(40):
        side, f = divmod(i, 10)
        x, y = [(1.5 + 3 * f, 0), (30, 3 * f), (30 - 3 * f, 30), (0, 30 - 3 * f)][side]
        lap.append((x, y, 90.0 * side))
    poses = [_pose(x, y, yaw) for x, y, yaw in lap]
    poses += [_pose(x + rng.uniform(0.5, 2.5), y, yaw + rng.normal(0, 3), z=0.1 * i) for i, (x, y, yaw) in enumerate(lap)]
    return np.stack(poses), np.arange(80, dtype=float)


def _closure(q, c, t):
    return LoopClosure(q, c, float(q), float(c), t, 0.99, 0.5, 50, 0.3)


def _closures(poses):
    rng = np.random.default_rng(1)
    out = []
    for q in range(40, 80, 2):
        gt = np.linalg.solve(poses[q], poses[q - 40])
        noise = _pose(*rng.normal(0, 0.2, 2), rng.normal(0, 1.5), z=rng.normal(0, 0.1))
        out.append(_closure(q, q - 40, gt @ noise))
    out.append(_closure(41, 15, np.eye(4)))  # about 29 m away: false
    out.append(_closure(43, 3, np.eye(4)))  # the right place, the transform off by the lateral offset
    out.append(_closure(45, 7, _pose(1.0, 0.0, 0.0)))  # 3.5-5.5 m away: between
    return out


def _brute(closures, poses, times, horizontal):
    d = 2 if horizontal else 3
    n = len(times)
    rev = np.array([any(np.linalg.norm(poses[i, :d, 3] - poses[j, :d, 3]) <= 3.0 and times[i] - times[j] >= 30.0
                        for j in range(n)) for i in range(n)])
    res = {"true": 0, "between": 0, "false": 0, "recalled": 0, "t": [], "r": [], "tp": [], "rp": []}
    for c in closures:
        dist = np.linalg.norm(poses[c.query_id, :d, 3] - poses[c.candidate_id, :d, 3])
        if dist <= 3.0:
            res["true"] += 1
            res["recalled"] += bool(rev[c.query_id])
            gt = np.linalg.inv(poses[c.query_id]) @ poses[c.candidate_id]
            e = c.T_query_candidate
            res["t"].append(np.linalg.norm(e[:3, 3] - gt[:3, 3]))
            res["r"].append(np.degrees(Rotation.from_matrix(e[:3, :3].T @ gt[:3, :3]).magnitude()))
            res["tp"].append(np.hypot(*(e[:2, 3] - gt[:2, 3])))
            yaw = Rotation.from_matrix(e[:3, :3]).as_euler("zyx")[0] - Rotation.from_matrix(gt[:3, :3]).as_euler("zyx")[0]
            res["rp"].append(abs(np.degrees(np.arctan2(np.sin(yaw), np.cos(yaw)))))
        elif dist <= 20.0:
            res["between"] += 1
        else:
            res["false"] += 1
    return rev, res


@pytest.mark.parametrize("horizontal", [False, True])
def test_scores_match_brute_force(horizontal):
    poses, times = _trajectory()
    closures = _closures(poses)
    s = score_closures(closures, poses, times, horizontal=horizontal)
    rev, b = _brute(closures, poses, times, horizontal)
    assert (s["true"], s["between"], s["false"]) == (b["true"], b["between"], b["false"])
    assert s["revisit_queries"] == rev.sum() and s["recalled"] == b["recalled"]
    np.testing.assert_allclose(s["recall"], b["recalled"] / rev.sum())
    np.testing.assert_allclose(s["precision"], b["true"] / len(closures))
    for key, ref in (("t_err", b["t"]), ("r_err", b["r"])):
        np.testing.assert_allclose([s[key + "_median"], s[key + "_p90"]], np.percentile(ref, [50, 90]), rtol=1e-6, atol=1e-9)
    for key, ref in (("t_err", b["tp"]), ("r_err", b["rp"])):
        got = [s["planar"][key + "_median"], s["planar"][key + "_p90"]]
        np.testing.assert_allclose(got, np.percentile(ref, [50, 90]), rtol=1e-6, atol=1e-9)
    acc = np.mean((np.array(b["t"]) <= 0.3) & (np.array(b["r"]) <= 2.0))
    np.testing.assert_allclose(s["frac_accurate"], acc)
    np.testing.assert_allclose(s["planar"]["frac_accurate"], np.mean((np.array(b["tp"]) <= 0.3) & (np.array(b["rp"]) <= 2.0)))
    assert s["false"] >= 1 and s["between"] >= 1 and s["true"] >= 10  # every band is exercised


def test_height_drift_separates_the_two_distances():
    """The second lap's ground truth climbs 0.1 m a scan: in 3-D its late revisits are more than 3 m
    away (not revisits, their closures not true); horizontally they are."""
    poses, times = _trajectory()
    rev3, rev2 = revisit_queries(poses[:, :3, 3], times), revisit_queries(poses[:, :2, 3], times)
    assert rev2[40:].all() and not rev2[:40].any() and rev3.sum() < 40 and not (rev3 & ~rev2).any()
    closures = _closures(poses)
    assert score_closures(closures, poses, times, horizontal=True)["true"] > score_closures(closures, poses, times)["true"]
    # A height-only error is invisible to the planar errors and fully in the 3-D ones.
    c = _closure(50, 10, np.linalg.solve(poses[50], poses[10]) @ _pose(0, 0, 0, z=0.7))
    _, t3, r3 = closure_errors([c], poses)
    _, tp, rp = closure_errors([c], poses, planar=True)
    np.testing.assert_allclose([t3[0], tp[0], rp[0], r3[0]], [0.7, 0.0, 0.0, 0.0], atol=1e-9)


def test_one_closure_per_query():
    poses, times = _trajectory()
    with pytest.raises(ValueError, match="more than one closure per query scan"):
        score_closures([_closure(50, 10, np.eye(4)), _closure(50, 11, np.eye(4))], poses, times)
    empty = score_closures([], poses, times)
    assert empty["closures"] == 0 and np.isnan(empty["precision"]) and empty["recall"] == 0.0


def test_pr_curve_follows_the_threshold():
    poses, times = _trajectory()
    closures = _closures(poses)
    betas = np.linspace(0.5, 1.0, len(closures), endpoint=False)
    ranked = [c._replace(beta=float(b)) for c, b in zip(closures, betas)]
    rows = pr_curve(lambda t: [c for c in ranked if c.beta >= t], [0.5, 0.7, 0.9], poses, times)
    assert [r["closures"] for r in rows] == [sum(betas >= t) for t in (0.5, 0.7, 0.9)]
    full = score_closures(ranked, poses, times)
    assert (rows[0]["precision"], rows[0]["recall"], rows[0]["false"]) == (full["precision"], full["recall"], full["false"])


def test_ground_truth_check_names_the_transform_that_aligns():
    """Two flattened views of one scene: the estimate that maps one onto the other aligns better than
    a ground truth 1 m to the side; with the roles swapped, the ground truth wins (the control)."""
    rng = np.random.default_rng(2)
    scene = rng.uniform(-20, 20, (600, 3))
    t_true = _pose(2.0, -1.0, 12.0)
    a = scene
    b = (scene - t_true[:3, 3]) @ t_true[:3, :3]  # b = T^-1 a: x_a = T x_b
    clouds = {0: (a, np.ones(600, bool)), 1: (b, np.ones(600, bool))}
    poses = np.stack([np.eye(4), t_true @ _pose(0.0, 1.0, 0.0)])  # ground truth off by 1 m
    fe, fg = ground_truth_check([_closure(0, 1, t_true)], poses, clouds.__getitem__)
    assert fe[0] > 0.95 and fg[0] < 0.5
    right = np.stack([np.eye(4), t_true])
    fe, fg = ground_truth_check([_closure(0, 1, t_true @ _pose(0.0, 1.0, 0.0))], right, clouds.__getitem__)
    assert fe[0] < 0.5 and fg[0] > 0.95
