"""The paper's eight configs end to end on simulated data in their datasets' own layouts (slow).

Each test generates the stand-ins with the real layout writers (``experiments.rehearsal``), runs
``python -m experiments.run`` with the rehearsal's schedule overrides, and checks that every stage
completed and every method was evaluated on the target's own protocol. With two training steps
the GCC is uncalibrated (its betas sit in a narrow band somewhere in 0.4-0.8), so the paper's 0.95 /
0.2 thresholds find no pseudo-label and adaptation is skipped with a note. Each test then re-runs
the same workdir with thresholds inside that band (``_band_thresholds``), as a user re-labelling
with other thresholds would: the
pseudo-label stage runs again and the adaptation stage itself runs on each layout (``make
rehearsal`` does not do this second pass).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import rehearsal

METHODS = {"scancontext", "source_only", "source_only_sgv", "geoadapt", "geoadapt_sgv", "supervised"}
# Expected protocol per target: (kind, radius, whether the database is a split of its own).
PROTOCOL = {"alita": ("inter_sequence", 5.0), "nclt": ("inter_sequence", 3.0),
            "wild_venman": ("inter_sequence", 3.0), "wild_karawatha": ("inter_sequence", 3.0)}


def _band_thresholds(betas: np.ndarray) -> tuple[float, float]:
    """(alpha_neg, alpha_pos) inside the betas' band that give the most anchors both a positive
    and a negative: alpha_neg = the beta t inside most anchors' [min, max) ranges, alpha_pos =
    the next larger beta."""
    mins, maxs, values = betas.min(axis=1), betas.max(axis=1), np.unique(betas)
    counts = [int(np.sum((mins <= t) & (maxs > t))) for t in values[:-1]]
    i = int(np.argmax(counts))
    assert counts[i] >= 8, f"no threshold gives a batch of 8 anchors (best {counts[i]})"
    return float(values[i]), float(values[i + 1])


@pytest.fixture(scope="session")
def rehearsal_data(tmp_path_factory):
    return tmp_path_factory.mktemp("rehearsal_data")


@pytest.mark.slow
@pytest.mark.parametrize("config,arg,source,target", rehearsal.CONFIGS,
                         ids=[rehearsal.name_of(c, a) for c, a, _, _ in rehearsal.CONFIGS])
def test_config_runs_end_to_end_on_its_layouts(config, arg, source, target, rehearsal_data, tmp_path):
    row = rehearsal.run_one(config, arg, source, target, tmp_path, rehearsal_data, log=tmp_path / "run.log")
    assert row["returncode"] == 0, (tmp_path / "run.log").read_text()[-4000:]
    work = tmp_path / rehearsal.name_of(config, arg).replace(":", "_")
    first = json.loads((work / "results.json").read_text())
    assert set(first["methods"]) == METHODS and "adaptation skipped" in (work / "report.md").read_text()
    # Second pass: thresholds inside the uncalibrated GCC's band, so that adaptation runs.
    with np.load(work / "pseudo_labels.npz") as z:
        betas = z["betas"]
    lo, hi = _band_thresholds(betas)
    for stale in ("stages/pseudo_label.json", "stages/evaluate.json", "pseudo_labels.npz"):
        (work / stale).unlink()
    row = rehearsal.run_one(config, arg, source, target, tmp_path, rehearsal_data, log=tmp_path / "run2.log",
                            extra=(f"--config.pseudo.alpha_pos={hi!r}", f"--config.pseudo.alpha_neg={lo!r}"))
    assert row["returncode"] == 0, (tmp_path / "run2.log").read_text()[-4000:]
    results = json.loads((work / "results.json").read_text())
    assert set(results["methods"]) == METHODS
    for m, rec in results["methods"].items():
        assert 0.0 <= rec["R@1"] <= 100.0, (m, rec)
    kind, radius = PROTOCOL[target]
    assert results["protocol"]["kind"] == kind and results["protocol"]["radius_m"] == radius
    assert results["protocol"]["queries"] > 0
    # Every stage ran, adaptation included, at the config's own sizes.
    assert {p.stem for p in (work / "stages").glob("*.json")} == set(rehearsal.STAGES)
    assert results["config"]["model"]["num_points"] == 4096
    assert results["config"]["preprocess"]["target"]["num_points"] == 4096
    assert results["pseudo_labels"]["anchors"] > 0
    assert (work / "report.md").is_file() and len(list((work / "plots").glob("*.png"))) >= 3
    if target in ("alita", "nclt"):
        # Their own query / database split: the database is not every cloud.
        assert "database split" in (work / "report.md").read_text()
