"""Pre-training step: loss goes down on a fixed batch, no recompilation, jit == no-jit, freezing."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from geoadapt_jax.models import LOCAL_DECODER, ModelConfig, init_model
from geoadapt_jax.train import StepConfig, create_train_state, make_pretrain_step, make_train_step, pretrain_loss
from geoadapt_jax.train.optim import local_decoder_frozen, make_optimizer

CFG = dataclasses.replace(ModelConfig.tiny(num_points=64), local_normalize=False)
STEP = StepConfig(margin=0.5, num_neg=32, neg_exclude_radius=0.3)


def fixed_batch(seed=0, t=2, n=CFG.num_points, c=32):
    """T places; the positive of a place is its cloud re-sampled with noise, the negative another place."""
    rng = np.random.default_rng(seed)
    places = [rng.normal(size=(n, 3)).astype(np.float32) * [8, 8, 1] for _ in range(2 * t)]
    anc = np.stack(places[:t])
    pos = anc + rng.normal(size=anc.shape).astype(np.float32) * 0.02
    neg = np.stack(places[t:])
    xyz = np.concatenate([anc, pos, neg])
    mask = np.ones(xyz.shape[:2], bool)
    mask[:, -5:] = False  # some padding
    b = 3 * t
    pos_mask = np.zeros((b, b), bool)
    pos_mask[np.arange(t), t + np.arange(t)] = True
    pos_mask[t + np.arange(t), np.arange(t)] = True
    place = np.r_[np.arange(t), np.arange(t), t + np.arange(t)]
    neg_mask = place[:, None] != place[None, :]
    corr = np.repeat(np.arange(c, dtype=np.int32)[:, None], 2, axis=1)
    return {
        "xyz": jnp.asarray(xyz), "mask": jnp.asarray(mask), "pos_mask": jnp.asarray(pos_mask),
        "neg_mask": jnp.asarray(neg_mask), "pairs": jnp.asarray(np.stack([np.arange(t), t + np.arange(t)], 1), jnp.int32),
        "corr": jnp.asarray(np.broadcast_to(corr, (t, c, 2)).copy()), "corr_valid": jnp.ones((t, c), bool),
    }


def test_loss_halves_in_a_few_dozen_steps_and_compiles_once():
    batch = fixed_batch()
    tx = optax.adam(1e-2)
    state = create_train_state(init_model(jax.random.key(0), CFG), tx, jax.random.key(1))
    step = make_pretrain_step(CFG, STEP, tx)
    losses_seen = []
    for _ in range(40):
        state, m = step(state, batch)
        losses_seen.append(float(m["loss"]))
    assert step._cache_size() == 1
    assert int(state.step) == 40
    first = losses_seen[0]
    assert first > 0.1
    assert np.mean(losses_seen[-3:]) <= 0.5 * first, losses_seen
    assert all(np.isfinite(losses_seen))


def test_loss_jit_matches_eager_and_local_term_matters():
    batch = fixed_batch(seed=1)
    params = init_model(jax.random.key(2), CFG)
    k = jax.random.key(3)
    eager, m_e = pretrain_loss(params, CFG, STEP, batch, k)
    jitted, m_j = jax.jit(pretrain_loss, static_argnums=(1, 2))(params, CFG, STEP, batch, k)
    # float32 sums over thousands of terms, fused and ordered differently by XLA per CPU model:
    # 1.5e-5 apart on one of this suite's machines; the terms' own checks below stay at 1e-5.
    np.testing.assert_allclose(float(jitted), float(eager), rtol=1e-4)
    np.testing.assert_allclose(float(m_e["loss"]), float(m_e["triplet"]) + float(m_e["local"]), rtol=1e-5)
    assert float(m_e["local"]) > 0
    trip_only, _ = pretrain_loss(params, CFG, dataclasses.replace(STEP, local_weight=0.0), batch, k)
    np.testing.assert_allclose(float(trip_only), float(m_e["triplet"]), rtol=1e-5)
    # Padded correspondences must not count: invalidating half changes num_corr accordingly.
    b2 = dict(batch, corr_valid=batch["corr_valid"].at[:, 16:].set(False))
    _, m2 = pretrain_loss(params, CFG, STEP, b2, k)
    assert float(m2["local/num_corr"]) == 16.0


def test_frozen_local_decoder_stays_put_control_moves():
    batch = fixed_batch(seed=2)
    params = init_model(jax.random.key(4), CFG)

    def run(frozen):
        tx, _ = make_optimizer(1e-3, 10, (), 0.1, 0.0, frozen=frozen)
        step = make_train_step(CFG, STEP, tx)
        state = create_train_state(jax.tree.map(jnp.copy, params), tx, jax.random.key(5))
        for _ in range(2):
            state, _ = step(state, batch)
        return state.params

    def moved(p, part):
        return max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(p[part]), jax.tree.leaves(params[part])))

    frozen = run(local_decoder_frozen)
    assert moved(frozen, LOCAL_DECODER) == 0.0
    assert moved(frozen, "encoder") > 0.0
    assert moved(run(None), LOCAL_DECODER) > 0.0
