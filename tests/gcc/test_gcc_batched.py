"""Many-pair scoring: chunking, the matrix-free path, sharding, memory bound, recompilation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from geoadapt_jax import gcc, testing
from geoadapt_jax.gcc import batched, core


def _batches(rng, p, n, c=8):
    xa = rng.uniform(-20, 20, size=(p, n, 3))
    fa = rng.normal(size=(p, n, c))
    xb = xa + rng.normal(size=(p, n, 3)) * 0.05
    fb = fa + 0.1 * rng.normal(size=(p, n, c))
    half = n // 2
    xb[::2, half:] = rng.uniform(-20, 20, size=xb[::2, half:].shape)  # every other pair: half outliers
    xb[1::3] = rng.uniform(-20, 20, size=xb[1::3].shape)  # some pairs: no geometry at all
    ma = rng.uniform(size=(p, n)) > 0.1
    mb = rng.uniform(size=(p, n)) > 0.1
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return ({"xyz": f32(xa), "feat": f32(fa), "mask": jnp.asarray(ma)},
            {"xyz": f32(xb), "feat": f32(fb), "mask": jnp.asarray(mb)})


CFG = gcc.GCCConfig(num_corr=40, d_thr=1.0, num_iters=10)
_score = jax.jit(gcc.score_pairs, static_argnames=("config", "tuning"))


def test_score_pairs_matches_per_pair_loop_and_chunking():
    rng = np.random.default_rng(0)
    ba, bb = _batches(rng, 7, 48)
    params = gcc.init_gcc(jax.random.key(0), CFG)
    one = jax.jit(gcc.pair_likelihood, static_argnames="config")
    loop = [float(one(params, ba["xyz"][i], ba["feat"][i], ba["mask"][i], bb["xyz"][i], bb["feat"][i],
                      bb["mask"][i], config=CFG)) for i in range(7)]
    whole = np.asarray(_score(params, ba, bb, config=CFG))
    np.testing.assert_allclose(whole, loop, rtol=1e-5, atol=1e-6)
    assert len(set(np.round(whole, 5))) > 3  # pairs really differ
    chunked = np.asarray(_score(params, ba, bb, config=CFG, tuning=gcc.GCCTuning(chunk_size=3)))  # 3+3+1 (padded)
    np.testing.assert_allclose(chunked, whole, rtol=1e-5, atol=1e-6)
    blocked = np.asarray(_score(params, ba, bb, config=CFG, tuning=gcc.GCCTuning(chunk_size=2, block_size=16)))
    np.testing.assert_allclose(blocked, whole, rtol=1e-4, atol=1e-5)


def test_score_pairs_no_recompile_and_bad_input():
    rng = np.random.default_rng(1)
    params = gcc.init_gcc(jax.random.key(0), CFG)
    traces = []

    def counted(p, a, b):
        traces.append(1)
        return gcc.score_pairs(p, a, b, CFG)

    f = jax.jit(counted)
    for seed in range(3):
        f(params, *_batches(np.random.default_rng(seed), 5, 48))
    assert len(traces) == 1
    ba, bb = _batches(rng, 5, 48)
    with pytest.raises(ValueError, match="lacks key 'feat'"):
        gcc.score_pairs(params, {"xyz": ba["xyz"], "mask": ba["mask"]}, bb, CFG)
    with pytest.raises(ValueError, match="shapes disagree"):
        gcc.score_pairs(params, {**ba, "xyz": ba["xyz"][:, :10]}, bb, CFG)
    with pytest.raises(ValueError, match="pairs"):
        gcc.score_pairs(params, ba, jax.tree_util.tree_map(lambda x: x[:4], bb), CFG)


def test_score_pairs_sharded_over_devices(cpu_devices):
    rng = np.random.default_rng(2)
    ba, bb = _batches(rng, 8, 48)
    params = gcc.init_gcc(jax.random.key(0), CFG)
    cfg, tuning = CFG, gcc.GCCTuning(chunk_size=4)
    want = np.asarray(_score(params, ba, bb, config=cfg, tuning=tuning))
    mesh = Mesh(np.array(cpu_devices), ("pairs",))
    shard = NamedSharding(mesh, PartitionSpec("pairs"))
    sa = jax.device_put(ba, shard)
    sb = jax.device_put(bb, shard)
    f = jax.jit(gcc.score_pairs, static_argnames=("config", "tuning"), out_shardings=shard)
    got = f(params, sa, sb, config=cfg, tuning=tuning)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
    hlo = f.lower(params, sa, sb, config=cfg, tuning=tuning).compile().as_text()
    assert "all-gather" not in hlo and "all-to-all" not in hlo  # each device scores its own pairs


def test_memory_bound_at_4096_points_50_pairs():
    # Compile only (no run): XLA's own accounting of the temporary buffers of one call.
    cfg = gcc.GCCConfig(num_corr=4096)
    p, n, c = 50, 4096, 16
    spec = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)  # noqa: E731
    batch = {"xyz": spec(p, n, 3), "feat": spec(p, n, c), "mask": jax.ShapeDtypeStruct((p, n), jnp.bool_)}
    params = jax.eval_shape(lambda: gcc.init_gcc(jax.random.key(0), cfg))
    assert testing.auto_chunk_size(p, n, n, cfg) < p  # the default really chunks here
    mem = jax.jit(gcc.score_pairs, static_argnames="config").lower(params, batch, batch, config=cfg).compile().memory_analysis()
    assert mem.temp_size_in_bytes < (1 << 30), mem.temp_size_in_bytes
    # Control: one unchunked chunk of 50 pairs would need far more.
    big = gcc.GCCTuning(chunk_size=50)
    mem_big = jax.jit(gcc.score_pairs, static_argnames=("config", "tuning")).lower(
        params, batch, batch, config=cfg, tuning=big).compile().memory_analysis()
    assert mem_big.temp_size_in_bytes > 2 * mem.temp_size_in_bytes


def test_sgv_scores_match_per_pair():
    rng = np.random.default_rng(3)
    ba, bb = _batches(rng, 6, 32)
    mask = ba["mask"] & bb["mask"]
    got = np.asarray(jax.jit(lambda a, b, m: batched.sgv_scores(a, b, m, 1.0, 5, chunk_size=4))(ba["xyz"], bb["xyz"], mask))
    want = [float(core.sgv_score(ba["xyz"][i], bb["xyz"][i], mask[i], 1.0, 5)) for i in range(6)]
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert got[0] > 3 * got[1]  # pair 0 is half inliers, pair 1 has no geometry


def test_candidate_set_memory_bound_at_4096_points_50_candidates():
    # One query against 50 candidates of 4096 points through the shared-anchor route, compiled
    # only: within 1 GiB of XLA temporaries. Control: the route's matching step for all 50
    # candidates at once (a larger per-step product budget) needs far more.
    cfg = gcc.GCCConfig(num_corr=4096)
    k, n, c = 50, 4096, 16
    spec = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)  # noqa: E731
    anchor = {"xyz": spec(1, n, 3), "feat": spec(1, n, c), "mask": jax.ShapeDtypeStruct((1, n), jnp.bool_)}
    cands = {"xyz": spec(1, k, n, 3), "feat": spec(1, k, n, c), "mask": jax.ShapeDtypeStruct((1, k, n), jnp.bool_)}
    params = jax.eval_shape(lambda: gcc.init_gcc(jax.random.key(0), cfg))

    def temp():
        f = jax.jit(lambda p, a, b: gcc.score_candidate_sets(p, a, b, cfg))  # a new trace each time
        return f.lower(params, anchor, cands).compile().memory_analysis().temp_size_in_bytes

    used = temp()
    assert used < (1 << 30), used
    with testing.kernel_settings(match_bytes=k * n * n * 4):
        assert temp() > 2 * used
