"""Pseudo-labelling at scale: the blocked first-index argmin of the matching, concurrent scoring
calls, the time split, and the helpers of `python -m benchmarks.pseudo_labels scale`."""

import re
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _paths import REPO_ROOT
from geoadapt_jax import gcc
from geoadapt_jax import pseudo_labels as pl
from geoadapt_jax import testing
from geoadapt_jax.pseudo_labels import scoring

sys.path.insert(0, str(REPO_ROOT))  # the repository's benchmarks package, ahead of any installed one
from benchmarks import pseudo_labels as bench  # noqa: E402


def _tied(rng, shape):
    s = rng.integers(0, 4, size=shape).astype(np.float32)  # many exact ties
    s[..., 0] = 7.0  # a whole column tied
    s[..., -1, 1] = -1.0
    s[..., 0, 2] = s[..., -1, 2] = -2.0  # the first and the last row tie
    return s


@pytest.mark.parametrize("m", [1, 3, 4, 5, 9, 64, 100])
@pytest.mark.parametrize("block", [2, 4, 16])
def test_blocked_argmin_equals_numpy_first_index(m, block):
    rng = np.random.default_rng(m * 31 + block)
    s = _tied(rng, (3, m, 37))  # reduced along axis 1 (and axis 0 of one slice)
    got = np.asarray(jax.jit(lambda x: testing.first_argmin_blocked(x, 1, block))(jnp.asarray(s)))
    np.testing.assert_array_equal(got, np.argmin(s, axis=1))
    got0 = np.asarray(jax.jit(lambda x: testing.first_argmin_blocked(x, 0, block))(jnp.asarray(s[1])))
    np.testing.assert_array_equal(got0, np.argmin(s[1], axis=0))
    if m > 1:  # control: the last index among ties is another answer on these inputs
        last = m - 1 - np.argmin(s[:, ::-1], axis=1)
        assert not np.array_equal(got, last)


def test_blocked_argmin_is_the_matching_default_and_agrees_with_the_tournament():
    assert testing.kernel_sizes()[0] > 1
    rng = np.random.default_rng(5)
    prod = rng.normal(size=(4, 1000, 48)).astype(np.float32)
    prod[:, 500] = prod[:, 17]  # exact ties across blocks
    a = jax.jit(lambda x: testing.first_argmin_blocked(x, 1))(prod)
    b = jax.jit(lambda x: testing.first_argmin_rows(x, 1))(prod)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(a), np.argmin(prod, axis=1))


def _clouds(rng, s, n, c):
    xyz = rng.uniform(-20, 20, size=(s, n, 3)).astype(np.float32)
    feat = rng.normal(size=(s, n, c)).astype(np.float32)
    mask = np.ones((s, n), bool)
    mask[3, n // 2:] = False
    for i in range(1, s):  # neighbours share part of their points, so the GCC sees inliers
        xyz[i, : n // 2] = xyz[i - 1, : n // 2] + rng.normal(size=(n // 2, 3)).astype(np.float32) * 0.05
        feat[i, : n // 2] = feat[i - 1, : n // 2] + rng.normal(size=(n // 2, c)).astype(np.float32) * 0.1
    return xyz, feat, mask


@pytest.mark.parametrize("context", ["none", "anchor"])
def test_workers_give_the_same_betas_and_split_the_time(context):
    cfg = gcc.GCCConfig(num_corr=16, hidden=(8,), context=context)
    params = gcc.init_gcc(jax.random.key(3), cfg)
    xyz, feat, mask = _clouds(np.random.default_rng(1), 11, 24, 4)
    idx, _ = pl.retrieve_topk(np.random.default_rng(2).normal(size=(11, 5)).astype(np.float32), k=4)
    runs = {}
    for w in (1, 2, 3):
        t = {}
        runs[w] = pl.score_candidates(params, cfg, xyz, feat, mask, idx, chunk=8, progress=False, workers=w,
                                      timings=t)  # 2 anchors a call: 6 calls, the last padded
        assert set(t) == {"gather", "gcc"} and min(t.values()) >= 0.0
    np.testing.assert_array_equal(runs[1], runs[2])
    np.testing.assert_array_equal(runs[1], runs[3])
    if context == "none":  # oracle: the unbatched one-pair likelihood
        one = jax.jit(gcc.pair_likelihood, static_argnums=(7,))
        for a in (0, 3, 10):
            for j, b in enumerate(idx[a]):
                want = one(params, xyz[a], feat[a], mask[a], xyz[b], feat[b], mask[b], cfg)
                assert runs[1][a, j] == pytest.approx(float(want), rel=1e-4, abs=1e-6)
    else:  # control: the context makes a pair's beta depend on its anchor's other candidates
        other = idx.copy()
        other[0, 1:] = [5, 6, 7]
        moved = pl.score_candidates(params, cfg, xyz, feat, mask, other, chunk=8, progress=False, workers=2)
        assert moved[0, 0] != runs[1][0, 0]
        np.testing.assert_array_equal(moved[1:], runs[1][1:])


def test_generate_pseudo_labels_reports_every_part():
    cfg = gcc.GCCConfig(num_corr=16, hidden=(8,))
    params = gcc.init_gcc(jax.random.key(0), cfg)
    xyz, feat, mask = _clouds(np.random.default_rng(4), 9, 24, 4)
    desc = np.random.default_rng(5).normal(size=(9, 6)).astype(np.float32)
    t = {}
    lab = pl.generate_pseudo_labels(desc, xyz, feat, mask, params, cfg, k=3, pair_chunk=6, progress=False, timings=t)
    assert set(t) == {"retrieval", "gather", "gcc", "labelling"} and min(t.values()) >= 0.0
    again = pl.generate_pseudo_labels(desc, xyz, feat, mask, params, cfg, k=3, pair_chunk=6, progress=False,
                                      workers=1)
    np.testing.assert_array_equal(lab.betas, again.betas)


def test_an_error_in_one_worker_stops_the_others(monkeypatch):
    cfg = gcc.GCCConfig(num_corr=16, hidden=(8,))
    params = gcc.init_gcc(jax.random.key(0), cfg)
    xyz, feat, mask = _clouds(np.random.default_rng(6), 40, 24, 4)
    idx, _ = pl.retrieve_topk(np.random.default_rng(7).normal(size=(40, 5)).astype(np.float32), k=4)
    calls = []
    real = scoring._jitted_score_candidate_sets

    def failing(mesh=None):
        fn = real(mesh)

        def wrapped(p, a, c, config):
            calls.append(1)
            if len(calls) == 3:
                raise RuntimeError("scorer failed on its third call")
            return fn(p, a, c, config)

        return wrapped

    monkeypatch.setattr(scoring, "_jitted_score_candidate_sets", failing)
    with pytest.raises(RuntimeError, match="third call"):
        pl.score_candidates(params, cfg, xyz, feat, mask, idx, chunk=4, progress=False, workers=2)
    assert len(calls) < 40  # one anchor a call: the calls not yet started were dropped


def test_growth_exponent_against_power_laws():
    s = np.array([5000, 10000, 20000, 40000])
    assert bench.growth_exponent(s, 3e-3 * s) == pytest.approx(1.0, abs=1e-9)
    assert bench.growth_exponent(s, 1e-7 * s ** 2 + 0.0) == pytest.approx(2.0, abs=1e-9)
    # Linear work plus a quadratic retrieval that is 5% of the time at 40k: still well below 1.1.
    z = bench.growth_exponent(s, 1e-3 * s + 0.05 * 40.0 * (s / 40000.0) ** 2)
    assert 1.0 < z < 1.1
    assert np.isnan(bench.growth_exponent([5000], [1.0]))


def test_simulated_descriptors_retrieve_the_same_stretch_of_every_traversal():
    desc = bench.simulated_descriptors(400, 32)
    assert desc.shape == (400, 32) and desc.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, rtol=1e-5)
    idx, _ = pl.retrieve_topk(desc, k=8)
    place = np.arange(400) // bench.RUNS
    gap = np.abs(place[idx] - place[:, None])
    assert np.median(gap) <= 2 and (gap <= 10).mean() > 0.95
    runs = np.arange(400) % bench.RUNS
    assert (runs[idx] != runs[:, None]).mean() > 0.5  # revisits: most neighbours are other traversals
    # Control: unstructured descriptors have no such neighbourhoods.
    rand = np.random.default_rng(0).normal(size=(400, 32)).astype(np.float32)
    ridx, _ = pl.retrieve_topk(rand, k=8)
    assert np.median(np.abs(place[ridx] - place[:, None])) > 10


def test_simulated_clouds_depend_only_on_the_cloud_id():
    a = bench.simulated_clouds([3, 7, 11], 64, 4)
    b = bench.simulated_clouds([11, 3], 64, 4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x[0], y[1])
        np.testing.assert_array_equal(x[2], y[0])
    xyz, feat, mask = a
    assert xyz.shape == (3, 64, 3) and feat.shape == (3, 64, 4) and mask.shape == (3, 64)
    assert (np.abs(xyz) <= 40).all() and (mask.sum(1) >= int(0.8 * 64)).all()
    assert not np.array_equal(feat[0], feat[1])  # control: different ids differ


def test_summary_line_format():
    row = {"pairs_per_s": 7012.4, "peak_rss_mib": 4321.6}
    line = bench.summary_line(row, 1.0312)
    assert re.fullmatch(r"pairs_per_s=\d+ peak_rss_mib=\d+ exponent=\d+\.\d{3}", line)
    assert line == "pairs_per_s=7012 peak_rss_mib=4322 exponent=1.031"


def test_match_points_matches_against_the_first_rows_of_each_candidate():
    cfg = gcc.GCCConfig(num_corr=16, hidden=(8,))
    params = gcc.init_gcc(jax.random.key(2), cfg)
    xyz, feat, mask = _clouds(np.random.default_rng(8), 7, 32, 4)
    idx, _ = pl.retrieve_topk(np.random.default_rng(9).normal(size=(7, 5)).astype(np.float32), k=3)
    full = pl.score_candidates(params, cfg, xyz, feat, mask, idx, chunk=6, progress=False)
    same = pl.score_candidates(params, cfg, xyz, feat, mask, idx, chunk=6, progress=False, match_points=32)
    np.testing.assert_array_equal(full, same)  # all the rows: nothing changes
    sub = pl.score_candidates(params, cfg, xyz, feat, mask, idx, chunk=6, progress=False, match_points=20)
    one = jax.jit(gcc.pair_likelihood, static_argnums=(7,))
    for a in (0, 3, 6):  # oracle: the pair with the candidate cut to its first 20 rows
        for j, b in enumerate(idx[a]):
            want = one(params, xyz[a], feat[a], mask[a], xyz[b, :20], feat[b, :20], mask[b, :20], cfg)
            assert sub[a, j] == pytest.approx(float(want), rel=1e-4, abs=1e-6)
    assert not np.array_equal(sub, full)  # control: fewer rows to match, other betas
    with pytest.raises(ValueError, match="match_points"):
        pl.score_candidates(params, cfg, xyz, feat, mask, idx, progress=False, match_points=0)


@pytest.mark.parametrize("k", [1, 2, 5, 50])
def test_masked_median_equals_numpy_median_of_the_valid_entries(k):
    rng = np.random.default_rng(k)
    x = rng.integers(-3, 4, size=(6, 9, k)).astype(np.float32) * 0.5  # ties
    valid = rng.uniform(size=(6, 9, k)) > 0.3
    valid[0, 0] = False  # no valid entry: 0
    valid[0, 1] = True
    got = np.asarray(jax.jit(testing.masked_median)(jnp.asarray(x), jnp.asarray(valid)))
    want = np.array([[np.median(x[i, j][valid[i, j]].astype(np.float64)) if valid[i, j].any() else 0.0
                      for j in range(9)] for i in range(6)])
    np.testing.assert_array_equal(got, want.astype(np.float32))
    if k > 2:  # control: the mean of the valid entries is another statistic on these inputs
        mean = np.where(valid.any(-1), (x * valid).sum(-1) / np.maximum(valid.sum(-1), 1), 0.0)
        assert not np.allclose(got, mean)
