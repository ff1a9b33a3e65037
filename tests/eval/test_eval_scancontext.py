"""ScanContext on rotated copies of a real KITTI scan, with a brute-force distance oracle."""

import numpy as np
import pytest

from geoadapt_jax.eval import scancontext as sc

pytestmark = pytest.mark.real_data


def _rotz(points, deg):
    a = np.deg2rad(deg)
    r = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return points[:, :3].astype(np.float64) @ r.T


@pytest.fixture(scope="module")
def kitti(real_data):
    d = real_data / "kitti/sequences/00/velodyne"
    return {n: np.fromfile(d / f"{n:06d}.bin", np.float32).reshape(-1, 4) for n in (0, 94, 95)}


def _brute_distance(dq, dc):
    """Python loops: min over shifts of 1 - mean cos over columns non-empty in both."""
    r, s = dq.shape
    best, best_n = np.inf, -1
    for n in range(s):
        total, count = 0.0, 0
        for j in range(s):
            a, b = dq[:, j].astype(np.float64), dc[:, (j - n) % s].astype(np.float64)
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if na > 0 and nb > 0:
                total += a @ b / (na * nb)
                count += 1
        d = 1.0 - total / count if count else 1.0
        if d < best:
            best, best_n = d, n
    return best, best_n


def test_descriptor_layout(kitti):
    desc = sc.describe(kitti[0])
    assert desc.shape == (20, 60) and desc.dtype == np.float32
    assert desc.min() == 0.0 and 0.2 < (desc > 0).mean() < 0.9
    # Ground near z = -1.7 m shifted by 2 m: bins hold heights from about 0.3 m upwards.
    assert np.median(desc[desc > 0]) > 0.2
    # Hand-made cloud: one point per bin checks the ring/sector indexing and the height shift.
    pts = np.array([[5.0, 0.1, -1.0], [0.1, 5.0, 1.0], [-70.0, -0.1, 0.5], [100.0, 0.0, 3.0], [1.0, 0.0, -5.0]])
    d = sc.describe(pts)
    assert d[1, 0] == pytest.approx(1.0) and d[1, 14] == pytest.approx(3.0) and d[17, 30] == pytest.approx(2.5)
    assert d[0, 0] == 0.0  # -5 + 2 < 0 clipped to "empty"; the point at 100 m is dropped
    assert np.count_nonzero(d) == 3
    with pytest.raises(ValueError, match="points"):
        sc.describe(np.zeros((5, 2)))


@pytest.mark.parametrize("k", [0, 1, 7, 30, 59])
def test_rotation_by_sector_multiples(kitti, k):
    base = sc.describe(kitti[0])
    rot = sc.describe(_rotz(kitti[0], 6.0 * k))
    dist, shift = sc.column_shift_distance(rot, base)
    assert dist < 1e-3 and shift == k
    np.testing.assert_allclose(sc.ring_key(rot), sc.ring_key(base), rtol=1e-3, atol=1e-3)
    dist_s, shift_s = sc.column_shift_distance(rot, base, sector_search=2)
    assert dist_s < 1e-3 and shift_s == k


def test_other_place_is_far_and_near_place_close(kitti):
    base = sc.describe(kitti[0])
    far, _ = sc.column_shift_distance(sc.describe(kitti[94]), base)
    near, _ = sc.column_shift_distance(sc.describe(kitti[95]), sc.describe(kitti[94]))  # 0.5 m apart
    half = sc.column_shift_distance(sc.describe(_rotz(kitti[0], 3.0)), base)[0]  # half-sector rotation
    assert far > 0.3 and near < 0.2 and half < far


def test_distance_matches_brute_force(kitti):
    a = sc.describe(_rotz(kitti[0], 47.0))
    b = sc.describe(kitti[94])
    a[:, 5] = 0.0  # an empty column in one of them
    for dq, dc in ((a, b), (b, a), (a, sc.describe(kitti[0]))):
        got = sc.column_shift_distance(dq, dc)
        want = _brute_distance(dq, dc)
        assert got[0] == pytest.approx(want[0], abs=1e-9) and got[1] == want[1]
    assert sc.column_shift_distance(np.zeros((20, 60)), b) == (1.0, 0)


def test_retrieve_finds_rotated_copies(kitti):
    clouds = [kitti[0], kitti[94], kitti[95]]
    db = sc.describe_many(clouds)
    queries = sc.describe_many([_rotz(kitti[0], 120.0), _rotz(kitti[94], -36.0)])
    m = sc.retrieve(queries, db, sc.ScanContextConfig(num_candidates=3))
    assert m.idx[:, 0].tolist() == [0, 1]
    assert m.shift[:, 0].tolist() == [20, 54]
    assert (m.dist[:, 0] < 1e-3).all() and (np.diff(m.dist, axis=1) >= 0).all()
