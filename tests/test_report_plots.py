"""report: short table headers, the paper's numbers, and what each plot draws (figures inspected
before saving: curves, bars, marked precisions, titles neither cut nor covered)."""

import numpy as np
import pytest

from geoadapt_jax import report


def _results(target="sim-forest (VLP-16)"):
    return {
        "experiment": "synthetic_urban_to_forest", "source": "sim-urban (HDL-64E)", "target": target,
        "methods": {m: {"R@1": 10.0 + 7 * i, "R@5": 20.0 + 7 * i, "R@1%": 30.0 + 7 * i}
                    for i, m in enumerate(report.METHODS)},
    }


def test_single_run_table_has_short_headers_and_the_target_in_the_title(tmp_path):
    r = _results()
    table = report.results_table(r)
    assert table.splitlines()[0] == "| Method | R@1 | R@5 | R@1% |"
    report.write_report(tmp_path, r, {"shift": "severe"})
    text = (tmp_path / "report.md").read_text()
    assert "## Place recognition on sim-forest (VLP-16) (trained on sim-urban (HDL-64E))" in text
    headers = [line for line in text.splitlines() if line.startswith("| Method |")]
    assert len(headers) == 2 and not any("sim-forest" in h for h in headers)
    # Several runs: each run named once, at the first column of its group.
    two = report.results_table([r, _results("sim-campus")]).splitlines()[0]
    assert two.count("sim-forest") == 1 and two.count("sim-campus") == 1 and two.count("R@1%") == 3
    assert "Average R@1 | R@5 | R@1% |" in two


def test_paper_numbers_by_shift(tmp_path):
    from experiments import kitti_to_alita, kitti_to_nclt, kitti_to_wild, synthetic_urban_to_forest

    assert report.paper_shift(synthetic_urban_to_forest.get_config().target) == "severe"
    assert report.paper_shift(kitti_to_wild.get_config("karawatha").target) == "severe"
    assert report.paper_shift(kitti_to_nclt.get_config().target) == "moderate"
    assert report.paper_shift(kitti_to_alita.get_config().target) == "moderate"
    assert report.paper_shift({"kind": "synthetic", "generate": {"world": "urban"}}) == "moderate"
    assert report.paper_shift({"kind": "kitti"}) is None
    # Table III / II "Average" columns (../shared/seed/geoadapt_paper.tex).
    assert report.PAPER_RESULTS["severe"]["geoadapt_sgv"] == ("GeoAdapt+SGV", (64.88, 84.21, 92.67))
    assert report.PAPER_RESULTS["severe"]["source_only_sgv"][1][0] == 17.76
    assert report.PAPER_RESULTS["moderate"]["geoadapt"][1] == (83.99, 93.40, 96.81)
    r = _results()
    rows = report.paper_table(r["methods"], "severe").splitlines()
    geo = next(x for x in rows if x.startswith("| GeoAdapt + SGV |")).split("|")
    assert [c.strip() for c in geo[1:9]] == ["GeoAdapt + SGV", "38.00", "48.00", "58.00", "GeoAdapt+SGV", "64.88",
                                              "84.21", "92.67"]
    assert report.paper_table(r["methods"], None) == ""
    # The bar chart: this run's R@1 and, beside each method the paper has, its number.
    fig = report.paper_comparison_figure(r["methods"], "severe", target=r["target"])
    ax = fig.axes[0]
    heights = [round(b.get_height(), 2) for b in ax.patches]
    ours = [r["methods"][m]["R@1"] for m in report.METHODS]
    theirs = [report.PAPER_RESULTS["severe"][m][1][0] for m in report.METHODS if m != "supervised"]
    assert heights[: len(ours)] == ours
    assert [h for h in heights[len(ours):] if np.isfinite(h)] == theirs
    assert "Table III average" in [t.get_text() for t in fig.legends[0].get_texts()][1]
    assert report.layout_problems(fig) == []
    only = report.paper_comparison_figure(r["methods"], None).axes[0]
    assert len(only.patches) == len(ours)  # no paper bars without a known shift


def test_precision_recall_draws_every_method():
    curves = {m: (np.linspace(1, 0.1 * i, 30), np.linspace(0, 1, 30)) for i, m in enumerate(report.METHODS)}
    fig = report.precision_recall_figure(dict(reversed(list(curves.items()))))
    ax = fig.axes[0]
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == [report.METHOD_NAMES[m] for m in report.METHODS]  # one curve each, paper order
    assert len(ax.lines) == len(report.METHODS)
    for line, m in zip(ax.lines, report.METHODS):
        np.testing.assert_array_equal(line.get_ydata(), curves[m][0])
        assert line.get_linestyle() == ("--" if m.endswith("_sgv") else "-")
    assert report.layout_problems(fig) == []


def test_pseudo_label_figure_marks_the_two_precisions():
    rng = np.random.default_rng(0)
    pos = np.abs(rng.normal(0, 3, 500))
    neg = rng.uniform(0, 120, 4000)
    fig = report.pseudo_label_figure(pos, neg, t_pos=3.0, t_neg=20.0)
    hist, prec = fig.axes
    want_p, want_n = 100 * np.mean(pos <= 3.0), 100 * np.mean(neg >= 20.0)
    dots = [ln for ln in prec.lines if ln.get_marker() == "o"]
    assert [(float(d.get_xdata()[0]), float(d.get_ydata()[0])) for d in dots] == [(3.0, want_p), (20.0, want_n)]
    curve_p, curve_n = prec.lines[0], prec.lines[1]
    d = curve_p.get_xdata()
    np.testing.assert_allclose(curve_p.get_ydata(), [100 * np.mean(pos <= x) for x in d])
    np.testing.assert_allclose(curve_n.get_ydata(), [100 * np.mean(neg >= x) for x in d])
    assert f"{want_p:.1f}% of positives within 3 m" in prec.get_title().replace("\n", " ")
    lines_at = sorted({float(ln.get_xdata()[0]) for ln in hist.lines})
    assert lines_at == [3.0, 20.0]  # the T_pos / T_neg lines
    assert report.layout_problems(fig) == []


def _pairs(rng):
    out = {}
    for name, noise in (("positive pair (0.8 m apart, beta 0.97)", 0.05), ("negative pair (63.2 m apart, beta 0.03)", 5)):
        xa = rng.uniform(-20, 20, (400, 3))
        xb = xa + rng.normal(0, noise, xa.shape)
        xa[:, 0] *= 2.0
        out[name] = {"xyz_a": xa, "xyz_b": xb, "corr_a": xa[:50], "corr_b": xb[:50], "inlier": rng.random(50)}
    return out


def test_correspondence_titles_are_not_covered_and_the_old_layout_was():
    from matplotlib.cm import ScalarMappable
    from matplotlib.figure import Figure

    pairs = _pairs(np.random.default_rng(1))
    fig = report.correspondences_figure(pairs)
    assert report.layout_problems(fig) == []
    assert sum(ax.get_label() == "<colorbar>" for ax in fig.axes) == 1
    # Control: the former layout (a colorbar beside each panel, tight_layout, one-line titles).
    old = Figure(figsize=(12, 4.5), dpi=100)
    for i, (title, p) in enumerate(pairs.items()):
        ax = old.add_subplot(1, 2, i + 1)
        ax.scatter(p["xyz_a"][:, 0], p["xyz_a"][:, 1], s=0.5)
        ax.scatter(p["xyz_b"][:, 0] + 90, p["xyz_b"][:, 1], s=0.5)
        ax.set_aspect("equal")
        ax.set_title(f"{title} (50 correspondences)")
        old.colorbar(ScalarMappable(), ax=ax, label="inlier probability (scaled eigenvector)")
    old.tight_layout()
    problems = report.layout_problems(old)
    assert problems and all("overlaps axes" in p and "<colorbar>" in p for p in problems)


@pytest.mark.parametrize("make", ["histograms", "ablation", "pseudo_positives_only"])
def test_other_figures_have_clear_titles(make):
    rng = np.random.default_rng(2)
    if make == "histograms":
        fig = report.distance_histograms_figure(rng.normal(1, 0.3, 200), rng.normal(1.2, 0.3, 400),
                                                rng.normal(0.5, 0.2, 200), rng.normal(1.5, 0.2, 400))
    elif make == "ablation":
        fig = report.ablation_figure([{"scaling": s, "sorting": o, "R@1": 40.0, "R@5": 60.0, "R@1%": 80.0}
                                      for s in (False, True) for o in (False, True)])
    else:
        fig = report.pseudo_label_figure(np.abs(rng.normal(0, 3, 300)))
    assert report.layout_problems(fig) == []
