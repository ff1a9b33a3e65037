"""`geoadapt index --poses`: the documented command on the pipeline's own smoke workdir, scored
against a brute-force numpy evaluation, and the poses kept out of every decision (the same edges
and records with and without --poses; the pose file is opened only after the last scan)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoadapt_jax import cli
from geoadapt_jax.index import LoopClosureIndex

# Thresholds loose enough for the smoke model (two training steps, 256 points a cloud) to accept
# some closures, true and false, so that every number below is exercised.
LOOSE = ["--beta-threshold", "0.25", "--min-fitness", "0.02", "--max-rmse", "off", "--min-spread", "0.5",
         "--min-inliers", "4", "--min-support", "off", "--top-k", "8"]


@pytest.fixture(scope="module")
def two_runs(smoke_run, tmp_path_factory):
    """The smoke target's two forest runs as one folder of scans (the second revisits the first),
    with the merged pose CSV beside it."""
    _, work, _ = smoke_run
    runs = sorted(p for p in (work.parent / "data").glob("forest_*/Forest/*") if p.is_dir())[:2]
    d = tmp_path_factory.mktemp("two_runs")
    scans = d / "scans"
    scans.mkdir()
    lines = []
    for r in runs:
        for f in (r / "Clouds_downsampled").iterdir():
            shutil.copy(f, scans / f.name)
        rows = (r / "poses_aligned.csv").read_text().splitlines()
        lines += rows[1:] if lines else rows
    (d / "poses.csv").write_text("\n".join(lines) + "\n")
    return {"work": work, "dir": scans, "poses": d / "poses.csv", "root": d}


@pytest.fixture(scope="module")
def runs(two_runs, tmp_path_factory):
    """The index command twice, without and with --poses; the order of reads and queries logged."""
    import geoadapt_jax.data as data_mod

    out = tmp_path_factory.mktemp("index_runs")
    events = []
    real_load, real_add = data_mod.load_folder, LoopClosureIndex.add_and_query

    def load(*a, **kw):
        events.append(("load", kw.get("poses")))
        return real_load(*a, **kw)

    def add(self, *a, **kw):
        events.append(("query", None))
        return real_add(self, *a, **kw)

    mp = pytest.MonkeyPatch()
    mp.setattr(data_mod, "load_folder", load)
    mp.setattr(LoopClosureIndex, "add_and_query", add)
    said = {}
    try:
        base = ["index", "--checkpoint", str(two_runs["work"]), "--data", str(two_runs["dir"]), "--icp", "--verbose"] + LOOSE
        for name, extra in (("plain", []), ("scored", ["--poses", str(two_runs["poses"]), "--pr-curve", str(out / "pr.png"),
                                                        "--eval-json", str(out / "eval.json"),
                                                        "--refine-reference"]),
                            ("searched", ["--search", "1.5", "--information", "landscape"])):
            events.append(("run", name))
            import contextlib
            import io

            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                assert cli.main(base + ["--out", str(out / f"{name}.g2o"), "--save-index", str(out / name)] + extra) == 0
            said[name] = buf.getvalue()
    finally:
        mp.undo()
    return {"out": out, "events": events, "said": said}


def test_poses_never_reach_a_decision(runs):
    out, ev = runs["out"], runs["events"]
    # Same edges, byte for byte, and the same recorded measurements, with and without --poses.
    assert (out / "plain.g2o").read_bytes() == (out / "scored.g2o").read_bytes()
    a, b = LoopClosureIndex.load(out / "plain"), LoopClosureIndex.load(out / "scored")
    assert len(a.records) == len(b.records) > 0
    for x, y in zip(a.records, b.records):
        assert (x.query_id, x.candidate_id, x.beta, x.num_inliers) == (y.query_id, y.candidate_id, y.beta, y.num_inliers)
        np.testing.assert_array_equal(x.T_query_candidate, y.T_query_candidate)
    assert [d.accepted for d in a.decisions()] == [d.accepted for d in b.decisions()]
    # Structurally: the folder is opened without poses for the stream, and the pose file only
    # after the last scan was queried.
    scored = ev[ev.index(("run", "scored")):ev.index(("run", "searched"))]
    with_poses = [i for i, e in enumerate(scored) if e[0] == "load" and e[1] is not None]
    queries = [i for i, e in enumerate(scored) if e[0] == "query"]
    assert with_poses and queries and min(with_poses) > max(queries)
    assert [e for e in scored[: min(queries)] if e[0] == "load"] == [("load", None)]
    # Without --poses the tool says so and prints no score.
    assert "no ground truth used" in runs["said"]["plain"] and "recall:" not in runs["said"]["plain"]


def _read_csv_poses(path):
    rows = np.loadtxt(path, delimiter=",", skiprows=1)
    t = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    t[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    t[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], t


def test_scores_match_a_brute_force_evaluation(runs, two_runs):
    out = runs["out"]
    rep = json.loads((out / "eval.json").read_text())
    s = rep["scores"]
    times, poses = _read_csv_poses(two_runs["poses"])
    order = np.argsort(times)
    times, poses = times[order] - 0.0, poses[order]
    closures = LoopClosureIndex.load(out / "scored").loop_closures()
    assert s["closures"] == len(closures) > 0
    # Brute force: every pair of scans, every closure, one at a time.
    n = len(times)
    revisit = [any(np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3]) <= 3.0 and times[i] - times[j] >= 30.0
                   for j in range(n)) for i in range(n)]
    true = between = false = recalled = 0
    t_err, r_err = [], []
    for c in closures:
        d = np.linalg.norm(poses[c.query_id, :3, 3] - poses[c.candidate_id, :3, 3])
        if d <= 3.0:
            true += 1
            recalled += revisit[c.query_id]
            gt = np.linalg.solve(poses[c.query_id], poses[c.candidate_id])
            t_err.append(np.linalg.norm(c.T_query_candidate[:3, 3] - gt[:3, 3]))
            r_err.append(Rotation.from_matrix(c.T_query_candidate[:3, :3].T @ gt[:3, :3]).magnitude() * 180 / np.pi)
        elif d <= 20.0:
            between += 1
        else:
            false += 1
    assert (s["true"], s["between"], s["false"]) == (true, between, false)
    assert false > 0 and true > 0  # the case is not trivial: both kinds occur
    assert s["revisit_queries"] == sum(revisit) > 0 and s["recalled"] == recalled
    np.testing.assert_allclose(s["recall"], recalled / sum(revisit))
    np.testing.assert_allclose(s["precision"], true / len(closures))
    np.testing.assert_allclose([s["t_err_median"], s["t_err_p90"]], np.percentile(t_err, [50, 90]), rtol=1e-6)
    np.testing.assert_allclose([s["r_err_median"], s["r_err_p90"]], np.percentile(r_err, [50, 90]), rtol=1e-5, atol=1e-5)
    acc = np.mean((np.array(t_err) <= 0.3) & (np.array(r_err) <= 2.0))
    np.testing.assert_allclose(s["frac_accurate"], acc)
    # The printed lines carry the same numbers with their protocol.
    said = runs["said"]["scored"]
    assert f"recall: {recalled} of {sum(revisit)} revisit queries" in said and "at least 30.0 s older" in said
    assert f"beyond 20 m ({false})" in said and str(two_runs["poses"]) in said


def test_pr_curve_and_verbose_reasons(runs):
    out = runs["out"]
    assert (out / "pr.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rep = json.loads((out / "eval.json").read_text())
    guarded = {round(r["threshold"], 6): r for r in rep["pr_curve"]["beta + guards"]}
    at = guarded[0.25]  # the index's own threshold: the curve passes through the reported point
    assert (at["closures"], at["false"]) == (rep["scores"]["closures"], rep["scores"]["false"])
    alone = rep["pr_curve"]["beta alone"]
    assert [r["closures"] for r in alone] == sorted((r["closures"] for r in alone), reverse=True)  # stricter -> fewer
    said = runs["said"]["plain"]
    lines = [ln for ln in said.splitlines() if ln.startswith("rejected closure ")]
    assert lines and all(": " in ln and ("inliers" in ln or "spread" in ln or "fitness" in ln) for ln in lines)
    assert "rejections by guard" in said


def test_refined_reference_on_exact_poses(runs, two_runs):
    """The simulated forest's poses are exact: the reference refined from its clouds must stay on
    them, and the printed and written numbers must be the estimate's errors against it."""
    from geoadapt_jax.closure_eval import planar_errors

    rep = json.loads((runs["out"] / "eval.json").read_text())
    ref = rep["refined_reference"]
    s = rep["scores"]
    assert ref["all"]["closures"] == s["true"] > 0
    assert ref["reference_moved_median"] < 0.1  # centimetres from exact poses, where KITTI 02's move by 0.78 m
    assert ref["fitness_median"] >= ref["fitness_ground_truth_median"] - 1e-9
    times, poses = _read_csv_poses(two_runs["poses"])
    poses = poses[np.argsort(times)]
    by_pair = {(c.query_id, c.candidate_id): c for c in LoopClosureIndex.load(runs["out"] / "scored").loop_closures()}
    est = np.stack([by_pair[tuple(pq)].T_query_candidate for pq in ref["pairs"]])
    te, re = planar_errors(est, np.array(ref["T"]))
    np.testing.assert_allclose(ref["t_err"], te, atol=1e-9)
    ok = (te <= 0.3) & (re <= 2.0)
    assert ref["all"]["accurate"] == int(ok.sum())
    det = np.array(ref["determined_mask"], bool)
    assert ref["determined"]["accurate"] + ref["undetermined"]["accurate"] == int(ok.sum())
    assert ref["determined"]["closures"] == int(det.sum())
    said = runs["said"]["scored"]
    assert f"against the refined reference (horizontal part): {100 * ok.mean():.1f}% within 0.3 m" in said
    assert "never seeing the estimate" in said
    assert "within the 95% ellipse of their edges' x, y information (fixed)" in said
    el = ref["within_stated_ellipse"]
    # Oracle: the fixed information says sigma_t = 0.2 m on x and y, so the ellipse is a circle.
    err = est[:, :2, 3] - np.array(ref["T"])[:, :2, 3]
    inside = np.sum(err ** 2, axis=1) / 0.04 <= 5.991
    np.testing.assert_allclose(el["determined"], inside[det].mean())


def test_refine_reference_needs_poses(two_runs, capsys):
    base = ["index", "--checkpoint", str(two_runs["work"]), "--data", str(two_runs["dir"]), "--out",
            str(two_runs["root"] / "x.g2o")]
    assert cli.main(base + ["--refine-reference"]) == 2
    assert "--refine-reference refines ground truth: pass --poses" in capsys.readouterr().out
    assert cli.main(base + ["--poses", str(two_runs["poses"]), "--refine-reference", "--reference-window", "-1"]) == 2
    assert "--reference-window must be a number of seconds >= 0, saw -1.0" in capsys.readouterr().out
    assert not (two_runs["root"] / "x.g2o").exists()  # refused before any work


def _g2o(path):
    rows = [ln.split() for ln in path.read_text().splitlines()]
    return [(int(r[1]), int(r[2])) for r in rows], np.array([[float(v) for v in r[3:6]] for r in rows])


def test_search_moves_transforms_never_closures(runs):
    """--search re-aligns each accepted closure on the stored clouds: the same closures, in the
    same order, some with new transforms (finite, rigid)."""
    out = runs["out"]
    pairs, t = _g2o(out / "plain.g2o")
    pairs_s, t_s = _g2o(out / "searched.g2o")
    assert pairs_s == pairs and len(pairs) > 0
    moved = np.linalg.norm(t_s - t, axis=1)
    assert np.all(np.isfinite(t_s)) and np.any(moved > 0.05)  # the search changed something
    quats = np.array([[float(v) for v in ln.split()[6:10]] for ln in (out / "searched.g2o").read_text().splitlines()])
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-6)
    assert "re-aligned by a search within 1.5 m / 2 deg on the stored clouds, then ICP" in runs["said"]["searched"]
    # --information landscape: each x, y block its own, positive definite, never above sigma_t's 25.
    info = []
    for ln in (out / "searched.g2o").read_text().splitlines():
        m = np.zeros((6, 6))
        m[np.triu_indices(6)] = np.array(ln.split()[10:], float)
        info.append(m + np.triu(m, 1).T)
    info = np.array(info)
    assert np.all(np.linalg.eigvalsh(info) > 0) and np.all(np.linalg.eigvalsh(info[:, :2, :2]) <= 25.0 + 1e-6)
    assert len({round(float(x), 6) for x in info[:, 0, 0]}) > 1  # not one value for all
    assert "x, y information from its own fitness landscape" in runs["said"]["searched"]
    assert "re-aligned" not in runs["said"]["plain"]


def test_search_needs_a_positive_distance(two_runs, capsys):
    base = ["index", "--checkpoint", str(two_runs["work"]), "--data", str(two_runs["dir"]), "--out",
            str(two_runs["root"] / "y.g2o")]
    assert cli.main(base + ["--search", "0"]) == 2
    assert "--search must be a distance in metres > 0, saw 0.0" in capsys.readouterr().out
    assert not (two_runs["root"] / "y.g2o").exists()
