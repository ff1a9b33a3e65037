"""The report a real pipeline run writes (the ``:smoke`` run): its tables and readable plots, and,
from its evaluate stage run again on a copy, what each plot is drawn from."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from geoadapt_jax import pipeline, report

PLOTS = {"correspondences.png", "l2_distance_histograms.png", "precision_recall.png", "pseudo_label_distances.png",
         "recall_vs_paper.png"}


def test_smoke_report_tables_and_plots(smoke_run):
    from matplotlib import image

    c, work, results = smoke_run
    text = (work / "report.md").read_text()
    target = c.target.name
    assert f"## Place recognition on {target} (trained on {c.source.name})" in text
    headers = [line for line in text.splitlines() if line.startswith("| Method |")]
    assert headers[0] == "| Method | R@1 | R@5 | R@1% |"
    assert not any(target in h for h in headers)  # the target is named in titles only
    assert "## Beside the paper (severe shift)" in text and "Table III average" in text
    row = next(line for line in text.splitlines() if line.startswith("| GeoAdapt + SGV |") and "GeoAdapt+SGV" in line)
    assert row.endswith("| GeoAdapt+SGV | 64.88 | 84.21 | 92.67 |")
    assert f"| {results['methods']['geoadapt_sgv']['R@1']:.2f} |" in row
    pngs = {p.name: p for p in (work / "plots").glob("*.png")}
    assert PLOTS <= set(pngs)
    for name in PLOTS:
        img = image.imread(pngs[name])
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300, (name, img.shape)
        assert float(np.std(img[..., :3])) > 0.01, f"{name} is blank"
        assert f"(plots/{name})" in text
    on_disk = json.loads((work / "results.json").read_text())
    # Inter-sequence: an F1max for every method, the re-ranked and ScanContext ones included.
    assert all("F1max" in m for m in on_disk["methods"].values()), on_disk["methods"]


@pytest.fixture(scope="module")
def reevaluated(smoke_run, tmp_path_factory):
    """The smoke run's evaluate stage run again on a copy of its workdir, with spies on the SGV
    re-ranking's options and on what the report is given."""
    from geoadapt_jax.eval import rerank

    c, work, _ = smoke_run
    copy = tmp_path_factory.mktemp("report") / "work"
    shutil.copytree(work, copy, ignore=shutil.ignore_patterns(".lock"))
    seen = {"sgv": [], "report": []}
    real_rerank, real_write = rerank.sgv_rerank, report.write_report

    def rerank_spy(*args, **kwargs):
        seen["sgv"].append(kwargs)
        return real_rerank(*args, **kwargs)

    def write_spy(workdir, results, extras=None):
        seen["report"].append((results, extras))
        return real_write(workdir, results, extras)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rerank, "sgv_rerank", rerank_spy)
        mp.setattr(report, "write_report", write_spy)
        results = pipeline.run_experiment(c, copy, stages=["evaluate"])
    return c, copy, results, seen


def test_sgv_rows_use_spectralgv_options(reevaluated):
    c, _, results, seen = reevaluated
    assert seen["sgv"], "the + SGV rows were not re-ranked"
    for kw in seen["sgv"]:
        assert kw["normalize"] == "channels" and kw["num_iters"] == 5
        assert kw["d_thr"] == pytest.approx(c.gcc.d_thr) and kw["k"] == c.eval.sgv_top_k
    assert {"source_only_sgv", "geoadapt_sgv"} <= set(results["methods"])


def test_report_gets_every_curve_and_the_pseudo_label_distances(reevaluated):
    c, work, _, seen = reevaluated
    (res, extras), = seen["report"]
    assert extras["shift"] == "severe"
    # One precision-recall curve per evaluated method, ScanContext and the re-rankings included.
    assert set(extras["pr_curves"]) == set(res["methods"]) and "scancontext" in extras["pr_curves"]
    for p, r in extras["pr_curves"].values():
        assert len(p) == len(r) > 10 and np.all((0 <= np.asarray(p)) & (np.asarray(p) <= 1))
    # Pseudo-label distances: brute force from the saved labels and the target's ground truth.
    with np.load(work / "pseudo_labels.npz") as z:
        anchors, cands, pos, neg, excl = (z[k] for k in ("anchors", "candidates", "positive", "negative", "excluded"))
    xyz = pipeline.open_dataset(c.target).subset("train").positions()
    want_p, want_n = [], []
    for row in range(len(anchors)):
        if excl[row]:
            continue
        for s in range(cands.shape[1]):
            d = float(np.sqrt(np.sum((np.asarray(xyz[anchors[row]], float) - xyz[cands[row, s]]) ** 2)))
            if pos[row, s]:
                want_p.append(d)
            if neg[row, s]:
                want_n.append(d)
    np.testing.assert_allclose(np.sort(extras["pseudo_label_distances"]), np.sort(want_p), rtol=1e-9)
    np.testing.assert_allclose(np.sort(extras["pseudo_negative_distances"]), np.sort(want_n), rtol=1e-9)
    stats = res["pseudo_labels"]
    assert stats["positives"] == len(want_p) and stats["negatives"] == len(want_n)
    if want_p:
        assert stats["positive_precision"] == pytest.approx(np.mean(np.asarray(want_p) <= extras["t_pos"]))
    if want_n:
        assert stats["negative_precision"] == pytest.approx(np.mean(np.asarray(want_n) >= extras["t_neg"]))
    # Every figure drawn from these extras has clear titles.
    figs = [report.precision_recall_figure(extras["pr_curves"]),
            report.pseudo_label_figure(extras["pseudo_label_distances"], extras["pseudo_negative_distances"]),
            report.correspondences_figure(extras["pairs"]),
            report.paper_comparison_figure(res["methods"], extras["shift"], target=res["target"])]
    for fig in figs:
        assert report.layout_problems(fig) == []
