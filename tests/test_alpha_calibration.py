"""alpha_pos calibrated on the GCC's held-out source pairs (pseudo.alpha_pos_fpr).

`calibrate_alpha_pos` against a brute-force float64 search over every threshold the betas
allow; the pipeline's reading of the gcc stage's calibration, and bad input.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from geoadapt_jax import pipeline
from geoadapt_jax.train import config as tc
from geoadapt_jax.train.gcc_stage import FPR_GRID, calibrate_alpha_pos


def _brute_force(beta, labels, fpr):
    """The smallest threshold among the betas themselves (and just above the largest) that at
    most floor(fpr * n_neg) negatives reach, by trying every one."""
    beta = np.asarray(beta, np.float64)
    y = labels.astype(bool)
    allowed = np.floor(fpr * (~y).sum())
    cands = np.unique(np.concatenate([beta, [np.nextafter(np.float32(beta.max()), np.float32(np.inf))]]))
    ok = [t for t in cands if np.sum(beta[~y] >= t) <= allowed]
    return min(ok)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("fpr", [1e-3, 0.01, 0.1, 0.5])
def test_matches_brute_force(seed, fpr):
    rng = np.random.default_rng(seed)
    n = 3000
    labels = rng.random(n) < 0.4
    beta = np.where(labels, rng.beta(5, 2, n), rng.beta(2, 5, n)).astype(np.float32)
    beta[:50] = beta[50]  # ties
    got = calibrate_alpha_pos(beta, labels, fpr)
    want = _brute_force(beta, labels, fpr)
    # The same selection: no beta lies between the two thresholds.
    sel_got, sel_want = beta >= np.float32(got["alpha_pos"]), beta >= want
    np.testing.assert_array_equal(sel_got, sel_want)
    assert got["fpr"] == pytest.approx(np.mean(sel_want[~labels]), abs=0)
    assert got["fpr"] <= fpr
    assert got["tpr"] == pytest.approx(np.mean(sel_want[labels]), abs=0)
    # Control: one more negative would have passed just below the threshold.
    below = np.nextafter(np.float32(got["alpha_pos"]), np.float32(-np.inf))
    assert np.sum(beta[~labels] >= below) > np.floor(fpr * (~labels).sum())


def test_rate_orders_thresholds():
    rng = np.random.default_rng(3)
    labels = rng.random(2000) < 0.5
    beta = np.where(labels, rng.beta(4, 2, 2000), rng.beta(2, 4, 2000))
    alphas = [calibrate_alpha_pos(beta, labels, f)["alpha_pos"] for f in FPR_GRID]
    assert all(a >= b for a, b in zip(alphas, alphas[1:])) and alphas[0] > alphas[-1]


def test_no_negatives_is_an_error():
    with pytest.raises(ValueError, match="no held-out negative"):
        calibrate_alpha_pos(np.array([0.9, 0.8]), np.array([1, 1]), 0.01)


def test_bad_rate_refused():
    with pytest.raises(ValueError, match="alpha_pos_fpr"):
        tc.typed_section({"pseudo": {"alpha_pos_fpr": 1.5}}, "pseudo")
    assert tc.typed_section({"pseudo": {}}, "pseudo").alpha_pos_fpr is None


def _val_json(path, cal, points=None):
    path.write_text(json.dumps({"calibrated": cal, "operating_points": points}))
    return path


def test_pipeline_reads_the_calibration(tmp_path):
    p = tc.typed_section({"pseudo": {"alpha_pos_fpr": 0.01}}, "pseudo")
    vp = _val_json(tmp_path / "gcc_val.json", {"alpha_pos_fpr": 0.01, "alpha_pos": 0.61, "fpr": 0.009, "tpr": 0.3})
    got = pipeline._calibrated_pseudo(p, vp)
    assert got.alpha_pos == 0.61 and dataclasses.replace(got, alpha_pos=p.alpha_pos) == p
    # A rate of the listed operating points is read from them.
    q = tc.typed_section({"pseudo": {"alpha_pos_fpr": 0.001}}, "pseudo")
    vq = _val_json(tmp_path / "points.json", None, [{"alpha_pos_fpr": 0.001, "alpha_pos": 0.9, "fpr": 0.0, "tpr": 0.1},
                                                    {"alpha_pos_fpr": 0.01, "alpha_pos": 0.7, "fpr": 0.01, "tpr": 0.2}])
    assert pipeline._calibrated_pseudo(q, vq).alpha_pos == 0.9
    # Without a rate, the configured alpha_pos stands whatever the file says.
    plain = tc.typed_section({"pseudo": {}}, "pseudo")
    assert pipeline._calibrated_pseudo(plain, vp) is plain


def test_pipeline_refuses_a_stale_or_missing_calibration(tmp_path):
    p = tc.typed_section({"pseudo": {"alpha_pos_fpr": 0.001}}, "pseudo")
    vp = _val_json(tmp_path / "gcc_val.json", {"alpha_pos_fpr": 0.01, "alpha_pos": 0.61, "fpr": 0.009, "tpr": 0.3})
    with pytest.raises(ValueError, match=r"gcc_val.json.*alpha_pos_fpr 0.01.*re-run the gcc stage"):
        pipeline._calibrated_pseudo(p, vp)
    with pytest.raises(ValueError, match="no calibration"):
        pipeline._calibrated_pseudo(p, _val_json(tmp_path / "other.json", None))
    low = _val_json(tmp_path / "low.json", {"alpha_pos_fpr": 0.001, "alpha_pos": 0.1, "fpr": 0.0, "tpr": 1.0})
    with pytest.raises(ValueError, match="not above alpha_neg"):
        pipeline._calibrated_pseudo(p, low)
