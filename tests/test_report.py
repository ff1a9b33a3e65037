"""report: results.json schema, the markdown table's numbers, and that every plot is produced."""

import json

import numpy as np
import pytest

from geoadapt_jax import report


def _results(target="Wild-Places (K)", shift=0.0):
    return {
        "experiment": "kitti_to_wild_places",
        "source": "KITTI",
        "target": target,
        "methods": {
            "scancontext": {"R@1": 38.44 + shift, "R@5": 53.56, "R@1%": 66.16},
            "source_only": {"R@1": 8.55 + shift, "R@5": 19.43, "R@1%": 37.26},
            "geoadapt": {"R@1": 47.95 + shift, "R@5": 75.23, "R@1%": 93.02},
            "geoadapt_sgv": {"R@1": 58.68 + shift, "R@5": 81.09, "R@1%": np.float64(93.02)},
        },
        "pseudo_labels": {"anchors": 900, "positives": np.int64(4000), "negatives": 30000, "excluded_anchors": 100,
                          "positive_precision": 0.91, "negative_precision": None},
        "timings_s": {"pretrain": 12.5, "gcc": 3.25, "pseudo_labels": float("nan")},
    }


def _extras(rng):
    pairs = {}
    for name, noise in (("positive pair", 0.05), ("negative pair", 5.0)):
        xa = rng.uniform(-20, 20, (400, 3))
        xb = xa + rng.normal(0, noise, xa.shape)
        pairs[name] = {"xyz_a": xa, "xyz_b": xb, "corr_a": xa[:50], "corr_b": xb[:50], "inlier": rng.random(50)}
    return {
        "histograms": {"before": (rng.normal(1, 0.3, 200), rng.normal(1.2, 0.3, 400)),
                       "after": (rng.normal(0.5, 0.2, 200), rng.normal(1.5, 0.2, 400))},
        "pseudo_label_distances": np.abs(rng.normal(0, 3, 300)),
        "pr_curves": {"source only": (np.linspace(1, 0.3, 20), np.linspace(0, 1, 20)),
                      "GeoAdapt": (np.linspace(1, 0.7, 20), np.linspace(0, 1, 20))},
        "pairs": pairs,
        "ablation": [{"scaling": s, "sorting": o, "R@1": r1, "R@5": r5, "R@1%": rp}
                     for s, o, r1, r5, rp in ((False, False, 24.41, 49.14, 72.21), (True, False, 38.36, 66.32, 88.29),
                                              (False, True, 45.19, 72.68, 92.2), (True, True, 47.95, 75.23, 93.02))],
        "protocol": "Wild-Places inter-sequence, 3 m.",
    }


def test_write_report_files_and_numbers(tmp_path):
    rng = np.random.default_rng(0)
    out = report.write_report(tmp_path, _results(), _extras(rng))
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["methods"]["geoadapt"] == {"R@1": 47.95, "R@5": 75.23, "R@1%": 93.02}
    assert data["pseudo_labels"]["positives"] == 4000 and data["pseudo_labels"]["negative_precision"] is None
    assert data["timings_s"]["pseudo_labels"] is None  # NaN -> null, valid JSON
    text = (tmp_path / "report.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| GeoAdapt + SGV |"))
    assert row == "| GeoAdapt + SGV | **58.68** | **81.09** | **93.02** |"
    assert "| ScanContext | 38.44 | 53.56 | 66.16 |" in text
    assert "| Method | R@1 | R@5 | R@1% |" in text and "Wild-Places inter-sequence, 3 m." in text
    assert "| 900 | 4000 | 30000 | 100 | 91.00% | - |" in text
    assert "| ✓ | ✓ | 47.95 | 75.23 | 93.02 |" in text
    names = sorted(p.name for p in out["plots"])
    assert names == ["ablation_sort_scale.png", "correspondences.png", "l2_distance_histograms.png",
                     "precision_recall.png", "pseudo_label_distances.png", "recall_vs_paper.png"]
    for p in out["plots"]:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
        assert f"(plots/{p.name})" in text
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_table_with_several_runs_has_average():
    runs = [_results("Wild-Places (V)", shift=2.0), _results("Wild-Places (K)")]
    del runs[1]["methods"]["scancontext"]
    table = report.results_table(runs)
    header = table.splitlines()[0]
    assert header.count("R@1%") == 3 and "Average R@1" in header
    src = next(line for line in table.splitlines() if line.startswith("| Source only |")).split("|")
    assert src[1 + 6 + 1].strip() == f"{(10.55 + 8.55) / 2:.2f}"  # Average R@1 column
    sc = next(line for line in table.splitlines() if line.startswith("| ScanContext |")).split("|")
    assert sc[1 + 3 + 1].strip() == "-" and sc[1 + 6 + 1].strip() == "40.44"  # missing run skipped in average


def test_validate_rejects_bad_results(tmp_path):
    bad = _results()
    bad["methods"]["mystery"] = {"R@1": 1, "R@5": 1, "R@1%": 1}
    with pytest.raises(ValueError, match="mystery"):
        report.write_report(tmp_path, bad)
    bad = _results()
    del bad["methods"]["geoadapt"]["R@5"]
    with pytest.raises(ValueError, match=r"geoadapt.*R@5"):
        report.validate_results(bad)
    with pytest.raises(ValueError, match="target"):
        report.validate_results({"experiment": "x", "source": "y", "methods": {}})
    assert not (tmp_path / "results.json").exists()
