"""Data parallelism over simulated CPU devices: sharded == single-device, one compiled program.

Oracles: the single-device (``mesh=None``) path of the same functions, which the rest of the
suite checks against numpy / brute force; controls show each check can fail (a placement that
is not actually split, a mis-merged part file, a batch that does not split evenly).
"""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax import distributed, gcc
from geoadapt_jax import pseudo_labels as pl
from geoadapt_jax.pseudo_labels import scoring
from geoadapt_jax.models import LOCAL_DECODER, ModelConfig, init_model
from geoadapt_jax.train import StepConfig, create_train_state
from geoadapt_jax.train.pretrain import DEVICE_KEYS, OptimizerConfig, compiled_step, run_epochs
from geoadapt_jax.train.adapt import ADAPT_DEVICE_KEYS

pytestmark = pytest.mark.multidevice

MODEL = dataclasses.replace(ModelConfig.tiny(num_points=64), local_normalize=False)
GCC = gcc.GCCConfig(num_corr=32, hidden=(16,), num_iters=5)


# ------------------------------------------------------------------------------- helpers
def _clouds(seed, s=12, n=64, c=8):
    """S clouds of 4 places (views i, i+4, ... share a place), each a noisy, shuffled re-sample.

    Every point of a place carries a random feature code, shared by its views up to small noise,
    so a view of the same place matches point for point and the GCC sees real inliers. Codes are
    random rather than smooth functions of position on purpose: GCC matching is an argmin, and
    near-tied feature distances would let float rounding that depends on the batch shape (on
    one device too: see docs/distributed.md) flip a match.
    """
    rng = np.random.default_rng(seed)
    places = rng.normal(size=(4, n, 3)).astype(np.float32) * [6, 6, 1]
    codes = rng.normal(size=(4, n, c)).astype(np.float32)
    perm = np.stack([rng.permutation(n) for _ in range(s)])
    xyz = np.stack([places[i % 4][perm[i]] for i in range(s)]) + rng.normal(size=(s, n, 3)) * 0.03
    local = np.stack([codes[i % 4][perm[i]] for i in range(s)]) + rng.normal(size=(s, n, c)) * 0.01
    mask = np.ones((s, n), bool)
    mask[:, -6:] = False
    desc = np.stack([places[i % 4].mean(0) for i in range(s)]) + rng.normal(size=(s, 3)) * 0.05
    desc = np.concatenate([desc, rng.normal(size=(s, 5)) * 0.3], 1).astype(np.float32)
    return desc, xyz.astype(np.float32), local.astype(np.float32), mask


def _gcc_params():
    p = gcc.init_gcc(jax.random.key(7), GCC)
    # A bias that spreads betas over (0, 1) so both thresholds select something.
    return jax.tree.map(lambda x: x * 3.0, p)


def _thresholds(beta):
    """(alpha_pos, alpha_neg) in the middle of gaps of the betas at 70 % / 30 %, so each selects
    some pairs and a float32 rounding difference cannot move a pair across a threshold."""
    b = np.sort(beta.reshape(-1))
    out = []
    for q in (0.7, 0.3):
        i = int(q * (b.size - 1))
        gaps = b[i + 1 :] - b[i:-1]
        j = i + int(np.argmax(gaps > 1e-4))
        out.append(float(0.5 * (b[j] + b[j + 1])))
    return tuple(out)


def _recording(fn, seen):
    def wrapped(params, a, b, cfg):
        seen.append(len(a["xyz"].sharding.device_set))
        return fn(params, a, b, cfg)

    return wrapped


# ------------------------------------------------------------------------------- placement
def test_shard_batch_splits_and_rejects_uneven(cpu_devices):
    mesh = distributed.make_mesh(cpu_devices)
    x = np.arange(24, dtype=np.float32).reshape(8, 3)
    out = distributed.shard_batch({"x": x, "tag": "host"}, mesh)
    assert out["tag"] == "host"
    assert len(out["x"].sharding.device_set) == 4
    assert [s.data.shape for s in out["x"].addressable_shards] == [(2, 3)] * 4
    np.testing.assert_array_equal(np.asarray(out["x"]), x)
    with pytest.raises(ValueError, match=r"\['bad'\].*multiple of the 4 devices"):
        distributed.shard_batch({"bad": np.zeros((6, 2))}, mesh)
    padded, n = distributed.pad_to_multiple(np.ones((6, 2)), 4)
    assert padded.shape == (8, 2) and n == 6 and padded[6:].sum() == 0
    rep = distributed.replicate({"w": x}, mesh)
    assert all(s.data.shape == (8, 3) for s in rep["w"].addressable_shards)
    with pytest.raises(ValueError, match="tuples_per_batch = 6 must be a multiple.*\\(4\\)"):
        distributed.check_divisible(6, mesh, "tuples_per_batch")
    distributed.check_divisible(6, None, "tuples_per_batch")  # no mesh: anything goes


def test_process_shard_covers_range_once():
    for s, n in [(11, 2), (12, 4), (3, 4), (0, 2)]:
        parts = [distributed.process_shard(s, k, n) for k in range(n)]
        np.testing.assert_array_equal(np.concatenate(parts), np.arange(s))


# ------------------------------------------------------------------------------- pseudo-labels
_PAIRS_JIT = jax.jit(gcc.score_pairs, static_argnums=(3,))


def _record_candidate_sets(monkeypatch, seen):
    """Route score_candidates' jitted candidate-set scorer through a recorder of how many devices
    its anchors and its betas live on."""
    real = scoring._jitted_score_candidate_sets

    def patched(mesh=None):
        fn = real(mesh)

        def wrapped(params, anchors, cands, cfg):
            out = fn(params, anchors, cands, cfg)
            seen.append((len(anchors["xyz"].sharding.device_set), len(out.sharding.device_set)))
            return out

        return wrapped

    monkeypatch.setattr(scoring, "_jitted_score_candidate_sets", patched)


@pytest.mark.parametrize("ndev", [4, 2, 1])
def test_sharded_pseudo_labels_equal_single_device(cpu_devices, ndev, monkeypatch):
    desc, xyz, local, mask = _clouds(0)
    params = _gcc_params()
    a_pos, a_neg = _thresholds(pl.generate_pseudo_labels(desc, xyz, local, mask, params, GCC, k=5,
                                                         progress=False).betas)
    single = pl.generate_pseudo_labels(desc, xyz, local, mask, params, GCC, k=5, retrieval_chunk=5,
                                       pair_chunk=14, progress=False, alpha_pos=a_pos, alpha_neg=a_neg)
    # Both thresholds select pairs, so "labels equal" is a real check.
    assert single.positive.any() and single.negative.any() and not single.positive.all()
    mesh = distributed.make_mesh(cpu_devices[:ndev])
    seen = []
    _record_candidate_sets(monkeypatch, seen)
    sharded = pl.generate_pseudo_labels(desc, xyz, local, mask, params, GCC, k=5, retrieval_chunk=5,
                                        pair_chunk=14, progress=False, alpha_pos=a_pos, alpha_neg=a_neg, mesh=mesh)
    assert seen and set(seen) == {(ndev, ndev)}  # every call's anchors and betas really were split
    np.testing.assert_array_equal(sharded.candidates, single.candidates)
    np.testing.assert_allclose(sharded.betas, single.betas, rtol=1e-6, atol=1e-6)
    for f in ("anchors", "positive", "negative", "excluded"):
        np.testing.assert_array_equal(getattr(sharded, f), getattr(single, f))
    # A pair scorer passed as score_fn gets its chunks of pairs split over the mesh too.
    pairs_seen = []
    by_pairs = pl.generate_pseudo_labels(desc, xyz, local, mask, params, GCC, k=5, retrieval_chunk=5,
                                         pair_chunk=14, progress=False, alpha_pos=a_pos, alpha_neg=a_neg, mesh=mesh,
                                         score_fn=_recording(_PAIRS_JIT, pairs_seen))
    assert pairs_seen and set(pairs_seen) == {ndev}
    np.testing.assert_allclose(by_pairs.betas, single.betas, rtol=1e-6, atol=1e-6)
    idx1, d1 = pl.retrieve_topk(desc, k=5, chunk=5)
    idx4, d4 = pl.retrieve_topk(desc, k=5, chunk=5, mesh=mesh)
    np.testing.assert_array_equal(idx4, idx1)
    np.testing.assert_allclose(d4, d1, rtol=1e-6, atol=1e-6)


def test_sharded_scoring_compiles_once_per_mesh_and_control_is_unsplit(cpu_devices, monkeypatch):
    desc, xyz, local, mask = _clouds(1)
    idx, _ = pl.retrieve_topk(desc, k=5)
    params = _gcc_params()
    mesh = distributed.make_mesh(cpu_devices)
    fn = scoring._jitted_score_candidate_sets(mesh)
    pl.score_candidates(params, GCC, xyz, local, mask, idx, chunk=16, progress=False, mesh=mesh)
    size = fn._cache_size()
    # 12 anchors, 3 per call rounded up to 4 (the device count): new values, no new compilation.
    beta = pl.score_candidates(params, GCC, xyz * 1.01, local, mask, idx, chunk=16, progress=False, mesh=mesh)
    assert fn._cache_size() == size
    assert beta.shape == (12, 5) and np.all((beta > 0) & (beta < 1))
    # chunk 15 -> 3 anchors -> 4 per call: still the same program; chunk 25 -> 5 -> 8: a new one.
    pl.score_candidates(params, GCC, xyz, local, mask, idx, chunk=15, progress=False, mesh=mesh)
    assert fn._cache_size() == size
    pl.score_candidates(params, GCC, xyz, local, mask, idx, chunk=25, progress=False, mesh=mesh)
    assert fn._cache_size() == size + 1
    seen = []
    _record_candidate_sets(monkeypatch, seen)
    pl.score_candidates(params, GCC, xyz, local, mask, idx, chunk=16, progress=False)
    assert set(seen) == {(1, 1)}  # control: without a mesh nothing is split


def test_process_parts_merge_to_single_process_file(cpu_devices, tmp_path):
    desc, xyz, local, mask = _clouds(2, s=11)
    params = _gcc_params()
    a_pos, a_neg = _thresholds(pl.generate_pseudo_labels(desc, xyz, local, mask, params, GCC, k=5,
                                                         progress=False).betas)
    kw = dict(k=5, alpha_pos=a_pos, alpha_neg=a_neg, pair_chunk=8, progress=False)
    single = pl.generate_pseudo_labels(desc, xyz, local, mask, params, GCC, **kw)
    assert single.positive.any() and single.negative.any() and not single.excluded.all()
    single.save(tmp_path / "single.npz")
    mesh = distributed.make_mesh(cpu_devices[:2])
    paths = [pl.pseudo_label_shard(desc, xyz, local, mask, params, GCC, tmp_path, process_index=i,
                                   process_count=2, mesh=mesh, **kw) for i in (1, 0)]
    assert sorted(p.rsplit("/", 1)[1] for p in paths) == [
        "pseudo_labels.part-0-of-2.npz", "pseudo_labels.part-1-of-2.npz"]
    part1 = pl.PseudoLabels.load(paths[0])
    np.testing.assert_array_equal(part1.anchors, np.arange(6, 11))  # process 1: the last 5 of 11
    merged = pl.merge_pseudo_label_parts(tmp_path, 2)
    disk = pl.PseudoLabels.load(tmp_path / "pseudo_labels.npz")
    want = pl.PseudoLabels.load(tmp_path / "single.npz")
    for got in (merged, disk):
        for f in ("anchors", "candidates", "positive", "negative", "excluded"):
            np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f)
        np.testing.assert_allclose(got.betas, want.betas, rtol=1e-6, atol=1e-6)
        assert (got.alpha_pos, got.alpha_neg) == (want.alpha_pos, want.alpha_neg)
    assert disk.to_lists(11)[0][3].tolist() == want.to_lists(11)[0][3].tolist()

    # Controls: a missing part, and a part duplicated in place of another, are refused.
    os.unlink(paths[0])
    with pytest.raises(FileNotFoundError, match="part 1 of 2 missing"):
        pl.merge_pseudo_label_parts(tmp_path, 2)
    part1.save(paths[0])
    part1.save(pl.pseudo_label_part_path(tmp_path, 0, 2))
    with pytest.raises(ValueError, match="exactly once"):
        pl.merge_pseudo_label_parts(tmp_path, 2)
    with pytest.raises(ValueError, match="process_index 2 outside"):
        pl.pseudo_label_shard(desc, xyz, local, mask, params, GCC, tmp_path, process_index=2,
                              process_count=2, **kw)


def test_distributed_knows_nothing_of_pseudo_labels_and_part_names_are_kept():
    import subprocess
    import sys

    code = ("import sys, geoadapt_jax.distributed as d; "
            "print(sorted(m for m in sys.modules if m.startswith('geoadapt_jax.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['geoadapt_jax.distributed']"
    assert not hasattr(distributed, "pseudo_label_shard")
    # The names earlier runs wrote, so their parts still merge.
    assert pl.PART_PATTERN == "pseudo_labels.part-{k}-of-{n}.npz"
    assert pl.pseudo_label_part_path("w", 1, 3) == os.path.join("w", "pseudo_labels.part-1-of-3.npz")


# ------------------------------------------------------------------------------- training
def _batch(seed=0, t=4, n=MODEL.num_points, c=16):
    """T places: anchor, its noisy re-sample as positive, another place as negative."""
    rng = np.random.default_rng(seed)
    places = [rng.normal(size=(n, 3)).astype(np.float32) * [8, 8, 1] for _ in range(2 * t)]
    anc = np.stack(places[:t])
    xyz = np.concatenate([anc, anc + rng.normal(size=anc.shape).astype(np.float32) * 0.02, np.stack(places[t:])])
    mask = np.ones(xyz.shape[:2], bool)
    mask[:, -5:] = False
    b = 3 * t
    pos_mask = np.zeros((b, b), bool)
    pos_mask[np.arange(t), t + np.arange(t)] = True
    pos_mask[t + np.arange(t), np.arange(t)] = True
    place = np.r_[np.arange(t), np.arange(t), t + np.arange(t)]
    corr = np.repeat(np.arange(c, dtype=np.int32)[:, None], 2, axis=1)
    return {"xyz": xyz, "mask": mask, "pos_mask": pos_mask, "neg_mask": place[:, None] != place[None, :],
            "pairs": np.stack([np.arange(t), t + np.arange(t)], 1).astype(np.int32),
            "corr": np.broadcast_to(corr, (t, c, 2)).copy(), "corr_valid": np.ones((t, c), bool),
            "index": np.arange(b, dtype=np.int64)}


def _run_steps(step, state, batches, mesh):
    """Runs the steps; returns (final state, [metrics of every step]) on the host."""
    if mesh is not None:
        state = distributed.replicate(state, mesh)
    ms = []
    for b in batches:
        state, m = step(state, b if mesh is None else distributed.shard_batch(b, mesh))
        ms.append(m)
    return jax.device_get(state), jax.device_get(ms)


def _assert_params_close(got, want, lr, steps: int = 2):
    """float32 agreement of params after ``steps`` Adam steps: Adam turns a gradient that is ~0
    (noise-dominated) into an update of up to lr either way, so a few elements may sit outside
    rtol 1e-5 (+ 2 % of an update); all but 1 % must not, and none by more than one update a
    step."""
    off, total, worst = 0, 0, 0.0
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        a, b = np.asarray(a), np.asarray(b)
        off += int(np.sum(np.abs(a - b) > 1e-5 * np.abs(b) + 2e-2 * lr))
        total += a.size
        worst = max(worst, float(np.max(np.abs(a - b))))
    assert off <= 0.01 * total, (off, total)
    assert worst <= steps * lr, worst


# The paper's learning rates (pre-training 1e-3, re-training 1e-4): Adam normalises each update,
# so a float32 difference in a gradient shows up in the params scaled by lr, not by the gradient.
ADAPT_OPT = OptimizerConfig(lr=1e-4, steps_per_epoch=2, freeze_local=True)
ADAPT_STEP = StepConfig(local_weight=0.0)


def _check_data_parallel(cpu_devices, step_cfg, opt, keys, *, check_mesh_of_one):
    tx, _, step = compiled_step(MODEL, step_cfg, opt)
    params = init_model(jax.random.key(0), MODEL)
    batches = [{k: _batch(s)[k] for k in keys} for s in (0, 1)]
    fresh = lambda: create_train_state(jax.tree.map(jnp.array, params), tx, jax.random.key(1))  # noqa: E731

    ref, m_ref = _run_steps(step, fresh(), [jax.tree.map(jnp.asarray, b) for b in batches], None)
    size = step._cache_size()
    mesh = distributed.make_mesh(cpu_devices)
    state = distributed.replicate(fresh(), mesh)
    m_dp = []
    for b in batches:
        state, m = step(state, distributed.shard_batch(b, mesh))
        m_dp.append(m)
    assert len(jax.tree.leaves(state.params)[0].sharding.device_set) == 4  # it ran on the mesh
    assert step._cache_size() == size + 1  # the same jitted function, one program for the mesh
    dp, m_dp = jax.device_get(state), jax.device_get(m_dp)
    assert int(dp.step) == 2
    dev = lambda o: max(jax.tree.leaves(jax.tree.map(  # noqa: E731
        lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))), o, ref.params)))
    assert dev(params) > 1.5 * opt.lr  # two Adam steps of about lr each: 75x the tolerance below
    # The float32 noise floor of this very model: the same batch with its rows reordered, on one
    # device (batch-hard mining and the normalisations sum over rows in another order). The mesh
    # must be no worse than that, and within rtol 1e-5 plus a few hundredths of an Adam update.
    perm = np.r_[np.arange(4)[::-1], 4 + np.arange(4)[::-1], 8 + np.arange(4)[::-1]]
    reordered = [{k: (v[perm][:, perm] if k.endswith("_mask") and v.ndim == 2 else
                      v[perm] if k in ("xyz", "mask") else v) for k, v in b.items()} for b in batches]
    if "pairs" in keys:  # the tuples keep their order (and so their sampling keys); rows move
        inv = np.argsort(perm)
        reordered = [dict(r, pairs=inv[b["pairs"]].astype(np.int32)) for r, b in zip(reordered, batches)]
    noise = dev(_run_steps(step, fresh(), [jax.tree.map(jnp.asarray, b) for b in reordered], None)[0].params)
    # Sums split over devices round in yet another order, which the reordering on one device
    # does not always reach (on AVX-512 CPUs it stays near 1e-7): the floor is at least 2 % of
    # an Adam update, still 50x below what a step that is wrong on the mesh would move.
    assert dev(dp.params) <= max(3 * noise, 0.02 * opt.lr), (dev(dp.params), noise)
    _assert_params_close(dp.params, ref.params, opt.lr)
    # Step 1 sees identical params: loss and gradient norm agree to float32 rounding (the
    # triplet distances of near-identical anchor / positive descriptors cancel, hence atol).
    np.testing.assert_allclose(m_dp[0]["loss"], m_ref[0]["loss"], rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(m_dp[0]["grad_norm"], m_ref[0]["grad_norm"], rtol=1e-4)
    np.testing.assert_allclose(m_dp[1]["loss"], m_ref[1]["loss"], rtol=1e-3)
    if opt.freeze_local:  # the frozen decoder stays put on the mesh too
        jax.tree.map(np.testing.assert_array_equal, dp.params[LOCAL_DECODER], params[LOCAL_DECODER])
    if check_mesh_of_one:  # a mesh of one device is the single-device step
        one, _ = _run_steps(step, fresh(), batches, distributed.make_mesh(cpu_devices[:1]))
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8), one.params, ref.params)


def test_data_parallel_adapt_step_equals_single_device(cpu_devices):
    _check_data_parallel(cpu_devices, ADAPT_STEP, ADAPT_OPT, ADAPT_DEVICE_KEYS, check_mesh_of_one=False)


@pytest.mark.slow  # compiles the full pre-training step (triplet + local loss) three times: ~1 min here
def test_data_parallel_pretrain_step_equals_single_device(cpu_devices):
    step_cfg = StepConfig(num_neg=32, neg_exclude_radius=0.3)
    opt = OptimizerConfig(lr=1e-3, steps_per_epoch=2)
    _check_data_parallel(cpu_devices, step_cfg, opt, DEVICE_KEYS, check_mesh_of_one=True)


class _FixedBatcher:
    def __init__(self, batches):
        self.batches = batches

    def epoch(self, e):
        return iter(self.batches)


def test_run_epochs_with_mesh_matches_and_resumes(cpu_devices, tmp_path):
    # The adapt test's step: compiled_step is cached, so this reuses its two programs.
    tx, _, step = compiled_step(MODEL, ADAPT_STEP, ADAPT_OPT)
    params = init_model(jax.random.key(3), MODEL)
    batcher = _FixedBatcher([_batch(s) for s in (2, 3)])
    to_dev = lambda b: {k: b[k] for k in ADAPT_DEVICE_KEYS}  # noqa: E731
    fresh = lambda: create_train_state(jax.tree.map(jnp.array, params), tx, jax.random.key(1))  # noqa: E731
    common = dict(name="adapt", train_step=step, batcher=batcher, steps_per_epoch=2, clouds_per_step=12,
                  meta={}, keep=2, log_every=1, to_device=to_dev)
    ref = run_epochs(workdir=str(tmp_path / "one"), state=fresh(), epochs=2, **common)
    mesh = distributed.make_mesh(cpu_devices)
    run_epochs(workdir=str(tmp_path / "mesh"), state=fresh(), epochs=1, mesh=mesh, **common)
    # Resume the mesh run from its epoch-1 checkpoint for the second epoch.
    dp = run_epochs(workdir=str(tmp_path / "mesh"), state=fresh(), epochs=2, mesh=mesh, **common)
    assert int(dp.step) == int(ref.step) == 4
    assert len(jax.tree.leaves(dp.params)[0].sharding.device_set) == 4  # still replicated on the mesh
    _assert_params_close(jax.device_get(dp.params), jax.device_get(ref.params), ADAPT_OPT.lr, steps=4)
