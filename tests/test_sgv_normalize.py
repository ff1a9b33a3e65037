"""SpectralGV's feature normalisation: each channel of each cloud L2-normalised over the cloud's
valid points before nearest-neighbour matching (core.match_features(normalize="channels"), the
default of the "+ SGV" re-ranking in eval.rerank).

Oracles: numpy float64 normalisation, brute-force nearest neighbours over every valid pair and a
float64 SGV score (consistency matrix, 5 power iterations, v^T M v / N).
"""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax.eval import rerank
from geoadapt_jax.gcc import core
from geoadapt_jax.gcc.core import normalize_channels


# One compilation per option set and shape; the tests read the jitted matcher.
_match = jax.jit(core.match_features, static_argnames=("mutual", "block_size", "normalize"))


# ------------------------------------------------------------------------------------ oracles
def _np_normalize(f, mask):
    """float64 SpectralGV normalisation: x / max(||x||, 1e-12) per channel over valid rows."""
    f = np.where(mask[:, None], np.asarray(f, np.float64), 0.0)
    return f / np.maximum(np.linalg.norm(f, axis=0), 1e-12)[None, :]


def _np_match(fa, fb, ma, mb, mutual=False):
    """Brute-force NN of every valid row of a among the valid rows of b: (idx, valid, d2, margin)
    with margin the float64 gap between the second-best and the best squared distance."""
    fa, fb = np.asarray(fa, np.float64), np.asarray(fb, np.float64)
    d2 = (fa * fa).sum(1)[:, None] + (fb * fb).sum(1)[None, :] - 2.0 * fa @ fb.T  # float64: ~1e-15 off
    d2 = np.where(mb[None, :], d2, np.inf)
    idx = np.argmin(d2, axis=1)
    srt = np.sort(d2, axis=1)
    margin = srt[:, 1] - srt[:, 0] if d2.shape[1] > 1 else np.full(d2.shape[0], np.inf)
    valid = ma & mb.any()
    if mutual:
        back = np.argmin(np.where(ma[:, None], d2, np.inf), axis=0)
        valid = valid & (back[idx] == np.arange(len(idx)))
    return idx, valid, srt[:, 0], margin


def _np_sgv(xa, xb, mask, d_thr, num_iters):
    """float64 SGV score of correspondences (xa[i], xb[i]) with mask."""
    xa, xb = np.asarray(xa, np.float64)[mask], np.asarray(xb, np.float64)[mask]
    if not len(xa):
        return 0.0
    la = np.linalg.norm(xa[:, None] - xa[None], axis=-1)
    lb = np.linalg.norm(xb[:, None] - xb[None], axis=-1)
    m = np.maximum(0.0, 1.0 - (la - lb) ** 2 / d_thr**2)
    np.fill_diagonal(m, 1.0)
    v = np.ones(len(xa))
    for _ in range(num_iters):
        w = m @ v
        v = w / (np.linalg.norm(w) + 1e-6)
    return float(v @ m @ v / len(xa))


def _features(rng, n, c, scales):
    return (rng.normal(size=(n, c)) * scales[None, :]).astype(np.float32)


# ------------------------------------------------------------------------------------ tests
def test_normalize_channels_equals_float64_oracle_and_ignores_padding():
    rng = np.random.default_rng(0)
    n, c = 120, 16
    f = _features(rng, n, c, 10.0 ** rng.uniform(-2, 2, c))
    mask = rng.uniform(size=n) > 0.3
    f[~mask] = 1e4  # padding garbage must not enter the norms
    f[:, 3] = np.where(mask, 0.0, f[:, 3])  # a channel that is zero on every valid point
    got = np.asarray(normalize_channels(f, mask))
    want = _np_normalize(f, mask)
    np.testing.assert_allclose(got, want, rtol=2e-6, atol=1e-7)
    assert np.all(got[~mask] == 0.0) and np.all(got[:, 3] == 0.0)
    np.testing.assert_allclose(np.linalg.norm(got[:, np.arange(c) != 3], axis=0), 1.0, rtol=1e-5)
    # Control: normalising over every row (padding included) is a different result.
    assert not np.allclose(np.asarray(normalize_channels(f)), want, atol=1e-3)
    # Differentiable, with a finite (zero) gradient through the all-zero channel.
    g = jax.jit(jax.grad(lambda x: jnp.sum(normalize_channels(x, mask) ** 3)))(jnp.asarray(f))
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("mutual,block_size", [(False, None), (False, 32), (True, None), (True, 48)])
def test_normalized_matches_equal_brute_force(mutual, block_size):
    rng = np.random.default_rng(1)
    n, m, c = 150, 170, 16
    fa = _features(rng, n, c, 10.0 ** rng.uniform(-1.5, 1.5, c))
    fb = _features(rng, m, c, 10.0 ** rng.uniform(-1.5, 1.5, c))
    ma, mb = rng.uniform(size=n) > 0.2, rng.uniform(size=m) > 0.2
    idx, valid, d2 = (np.asarray(x) for x in _match(fa, fb, ma, mb, mutual=mutual, block_size=block_size,
                                                                normalize="channels"))
    na, nb = _np_normalize(fa, ma), _np_normalize(fb, mb)
    w_idx, w_valid, w_d2, margin = _np_match(na, nb, ma, mb, mutual=mutual)
    clear = ma & (margin > 1e-4)  # float32 may swap near-ties; everything else must agree exactly
    assert clear.sum() > 0.9 * ma.sum()
    if mutual:
        assert 0.1 * ma.sum() < (clear & w_valid).sum() < 0.9 * ma.sum()  # the mutual check bites
        np.testing.assert_array_equal(valid[clear], w_valid[clear])
    else:
        np.testing.assert_array_equal(valid, w_valid)
    both = clear & w_valid
    np.testing.assert_array_equal(idx[both], w_idx[both])
    # Every kept pick is a nearest neighbour up to float32 rounding, and its distance is right.
    v = valid
    picked = ((na[v] - nb[idx[v]]) ** 2).sum(-1)
    np.testing.assert_allclose(picked, w_d2[v], atol=1e-5)
    np.testing.assert_allclose(d2[v], w_d2[v], atol=1e-5)
    assert np.all(idx[~valid] == 0)


def test_normalisation_recovers_matches_across_channel_gains_and_control_fails():
    # Cloud b = cloud a's points shuffled, with small noise, every channel under its own gain
    # (another sensor / domain): the channel normalisation undoes the gains, plain L2 does not.
    rng = np.random.default_rng(2)
    n, c = 256, 16
    fa = _features(rng, n, c, np.ones(c))
    perm = rng.permutation(n)
    gains = (10.0 ** rng.uniform(-1.0, 1.0, c)).astype(np.float32)
    fb = ((fa[perm] + rng.normal(0, 0.02, (n, c))) * gains).astype(np.float32)
    truth = np.argsort(perm)  # row i of a is row truth[i] of b
    ones = np.ones(n, bool)
    with_norm = np.asarray(_match(fa, fb, normalize="channels")[0])
    plain = np.asarray(_match(fa, fb)[0])
    assert (with_norm == truth).mean() > 0.97
    assert (plain == truth).mean() < 0.5  # control: without the normalisation the gains win
    # The plain matches are themselves right (brute force on the raw features): the difference
    # is the normalisation, not a matching error.
    w_plain, _, _, margin = _np_match(fa.astype(np.float64), fb.astype(np.float64), ones, ones)
    clear = margin > 1e-3
    np.testing.assert_array_equal(plain[clear], w_plain[clear])
    # Invariance: positive channel gains on either cloud leave the normalised matches unchanged.
    again = np.asarray(_match(fa * gains[::-1], fb * 3.0, normalize="channels")[0])
    assert (again == with_norm).mean() > 0.99


def test_padding_does_not_change_normalized_matches():
    rng = np.random.default_rng(3)
    n, m, c, pad = 90, 100, 12, 40
    fa = _features(rng, n, c, 10.0 ** rng.uniform(-1, 1, c))
    fb = _features(rng, m, c, 10.0 ** rng.uniform(-1, 1, c))
    ref_idx, ref_valid, ref_d2 = (np.asarray(x) for x in _match(fa, fb, normalize="channels"))

    def padded(f, k):
        # Real rows scattered among k padded rows of large garbage values.
        rows = np.sort(rng.permutation(len(f) + k)[: len(f)])
        out = rng.normal(0, 1e3, (len(f) + k, f.shape[1])).astype(np.float32)
        mask = np.zeros(len(f) + k, bool)
        out[rows], mask[rows] = f, True
        return out, mask, rows

    pa, ma, rows_a = padded(fa, pad)
    pb, mb, rows_b = padded(fb, pad + 7)
    idx, valid, d2 = (np.asarray(x) for x in _match(pa, pb, ma, mb, normalize="channels"))
    np.testing.assert_array_equal(valid[rows_a], ref_valid)
    assert not valid[~ma].any()
    np.testing.assert_array_equal(idx[rows_a], rows_b[ref_idx])
    np.testing.assert_allclose(d2[rows_a], ref_d2, rtol=1e-5, atol=1e-6)
    # Control: the same padded arrays with the padding counted as points match differently.
    bad = np.asarray(_match(pa, pb, normalize="channels")[0])
    assert (bad[rows_a] != rows_b[ref_idx]).mean() > 0.3


@pytest.mark.parametrize("num_corr", [None, 48])
def test_pair_sgv_scores_default_equals_float64_oracle(num_corr):
    # The whole "+ SGV" score per pair against float64: normalise, NN, the first num_corr valid
    # rows of the query, M, 5 power iterations, v^T M v / N.
    rng = np.random.default_rng(4)
    p, n, c, d_thr = 4, 64, 8, 1.0
    xq = rng.uniform(-20, 20, (p, n, 3)).astype(np.float32)
    fq = np.stack([_features(rng, n, c, 10.0 ** rng.uniform(-1, 1, c)) for _ in range(p)])
    gains = (10.0 ** rng.uniform(-1, 1, (p, 1, c))).astype(np.float32)
    perm = np.stack([rng.permutation(n) for _ in range(p)])
    xc = np.take_along_axis(xq, perm[..., None], 1) + rng.normal(0, 0.05, xq.shape).astype(np.float32)
    fc = (np.take_along_axis(fq, perm[..., None], 1) + rng.normal(0, 0.05, fq.shape)) * gains
    xc[2:] = rng.uniform(-20, 20, xc[2:].shape)  # pairs 2, 3: other places
    fc = fc.astype(np.float32)
    mq, mc = rng.uniform(size=(p, n)) > 0.15, rng.uniform(size=(p, n)) > 0.15
    got = np.asarray(rerank.pair_sgv_scores(xq, fq, mq, xc, fc, mc, d_thr=d_thr, num_corr=num_corr))
    want = []
    for i in range(p):
        idx, valid, _, _ = _np_match(_np_normalize(fq[i], mq[i]), _np_normalize(fc[i], mc[i]), mq[i], mc[i])
        rows = np.flatnonzero(valid)[: num_corr or n]
        want.append(_np_sgv(xq[i][rows], xc[i][idx[rows]], np.ones(len(rows), bool), d_thr, 5))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    assert min(got[:2]) > 3 * max(got[2:])
    # Control: without the normalisation the gains scramble the matches of the true pairs.
    plain = np.asarray(rerank.pair_sgv_scores(xq, fq, mq, xc, fc, mc, d_thr=d_thr, num_corr=num_corr,
                                              normalize="none"))
    assert max(plain[:2]) < 0.5 * min(got[:2])


def test_rerank_default_and_bad_options():
    import inspect

    from geoadapt_jax.train.config import DEFAULTS

    assert inspect.signature(rerank.sgv_rerank).parameters["normalize"].default == "channels"
    assert inspect.signature(rerank.sgv_rerank).parameters["num_iters"].default == 5
    assert DEFAULTS["eval"]["sgv_normalize"] == "channels" and DEFAULTS["eval"]["sgv_num_iters"] == 5
    f = np.ones((4, 3), np.float32)
    with pytest.raises(ValueError, match=r"normalize must be one of \(None, 'channels'\), got 'rows'"):
        core.match_features(f, f, normalize="rows")
    x = np.zeros((1, 4, 3), np.float32)
    with pytest.raises(ValueError, match=r"'channels', 'none' or None, got 'l2'"):
        rerank.pair_sgv_scores(x, f[None], np.ones((1, 4), bool), x, f[None], np.ones((1, 4), bool), normalize="l2")
    with pytest.raises(ValueError, match=r"expected feat \[N, C\], got shape \(4,\)"):
        normalize_channels(np.ones(4, np.float32))
    # eval.sgv_num_corr: None (the GCC's count) or a positive count.
    from geoadapt_jax.train.config import typed_section

    assert DEFAULTS["eval"]["sgv_num_corr"] is None
    assert typed_section({"eval": {"sgv_num_corr": 1024}}, "eval").sgv_num_corr == 1024
    with pytest.raises(ValueError, match="sgv_num_corr must be positive"):
        typed_section({"eval": {"sgv_num_corr": 0}}, "eval")


# ------------------------------------------------------------------------ real KITTI scans
POSITIVES = [(94, 95), (198, 199)]
NEGATIVES = [(0, 94), (94, 198), (0, 199), (95, 198)]


@pytest.fixture(scope="module")
def kitti_fpfh(real_data):
    """KITTI 00 scans at 0.5 m voxels, 1-60 m, 1024 random points, raw FPFH features (open3d;
    not row-normalised: its 33 channels' norms over a cloud span about 290 to 3,600)."""
    o3d = pytest.importorskip("open3d")
    from geoadapt_jax import io

    root = pathlib.Path(real_data) / "kitti" / "sequences" / "00"
    poses = io.read_kitti_poses(root / "poses.txt", root / "calib.txt")
    out = {}
    for i in sorted({i for p in POSITIVES + NEGATIVES for i in p}):
        x = io.read_kitti_bin(root / "velodyne" / f"{i:06d}.bin")[:, :3]
        r = np.linalg.norm(x, axis=1)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x[(r > 1) & (r < 60)].astype(np.float64)))
        pc = pc.voxel_down_sample(0.5)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.5, max_nn=30))
        f = o3d.pipelines.registration.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=3.0,
                                                                                                     max_nn=100))
        p, f = np.asarray(pc.points, np.float32), np.asarray(f.data).T.astype(np.float32)
        sel = np.random.default_rng(i).permutation(len(p))[:1024]
        out[i] = (p[sel], f[sel])
    return out, poses


@pytest.mark.real_data
def test_real_kitti_normalized_matching_and_sgv(kitti_fpfh):
    clouds, poses = kitti_fpfh
    norms = np.linalg.norm(clouds[94][1], axis=0)
    assert norms.max() > 5 * norms.min()  # the channel scales really differ on this data
    ones = np.ones(1024, bool)

    def inlier_share(a, b, idx):
        # Share of a's matches that land within 1 m of their point under the ground-truth pose.
        t = np.linalg.inv(poses[a]) @ poses[b]
        xb = clouds[b][0][idx] @ t[:3, :3].T + t[:3, 3]
        return float((np.linalg.norm(clouds[a][0] - xb, axis=1) < 1.0).mean())

    shares = {}
    for a, b in POSITIVES:
        fa, fb = clouds[a][1], clouds[b][1]
        idx = np.asarray(_match(fa, fb, normalize="channels")[0])
        w_idx, _, w_d2, margin = _np_match(_np_normalize(fa, ones), _np_normalize(fb, ones), ones, ones)
        clear = margin > 1e-6
        assert clear.mean() > 0.95
        np.testing.assert_array_equal(idx[clear], w_idx[clear])
        plain = np.asarray(_match(fa, fb)[0])
        assert (plain != idx).mean() > 0.2  # the normalisation changes many matches here
        shares[(a, b)] = (inlier_share(a, b, idx), inlier_share(a, b, plain))
    # Measured: 0.203 / 0.201 of the normalised matches are true, 0.170 / 0.197 of the plain ones.
    assert sum(s[0] for s in shares.values()) > sum(s[1] for s in shares.values()), shares

    def score(a, b, normalize):
        (xa, fa), (xb, fb) = clouds[a], clouds[b]
        return float(rerank.pair_sgv_scores(xa[None], fa[None], ones[None], xb[None], fb[None], ones[None],
                                            d_thr=1.2, normalize=normalize)[0])

    pos = [score(a, b, "channels") for a, b in POSITIVES]
    neg = [score(a, b, "channels") for a, b in NEGATIVES]
    # Measured: positives about 0.205, negatives at most 0.038.
    assert min(pos) > 3 * max(neg), (pos, neg)
    assert min(pos) > min(score(a, b, "none") for a, b in POSITIVES)
