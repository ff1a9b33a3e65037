"""CheckpointManager round trip and retention, MetricsWriter lines, schedules, step keys."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from geoadapt_jax.train import (
    CheckpointManager, MetricsWriter, create_train_state, read_checkpoint_meta, read_metrics, step_decay, step_key,
)
from geoadapt_jax.train.schedules import cosine


def _state():
    params = {"w": jnp.arange(6.0).reshape(2, 3), "b": {"c": jnp.ones(4, jnp.int32)}}
    return create_train_state(params, optax.adam(1e-3), jax.random.key(7))


def test_checkpoint_roundtrip_retention_meta(tmp_path):
    st = _state()
    with CheckpointManager(tmp_path / "ck", meta={"model": {"a": 1}}, max_to_keep=2) as mgr:
        assert mgr.restore_latest(st) is None
        for step in (1, 2, 3):
            s = st.replace(step=jnp.asarray(step, jnp.int32), params=jax.tree.map(lambda x: x + step, st.params))
            mgr.save(step, s, extra={"epoch": step})
        mgr.wait_until_finished()
        assert mgr.all_steps() == [2, 3]
    with CheckpointManager(tmp_path / "ck") as mgr:
        got, extra = mgr.restore_latest(st)
    assert extra == {"epoch": 3} and int(got.step) == 3
    np.testing.assert_array_equal(np.asarray(got.params["w"]), np.arange(6.0).reshape(2, 3) + 3)
    np.testing.assert_array_equal(np.asarray(got.rng), np.asarray(st.rng))
    # The restored key drives the same step key as the original.
    assert np.array_equal(jax.random.key_data(step_key(got)), jax.random.key_data(step_key(st.replace(step=got.step))))
    meta = read_checkpoint_meta(tmp_path / "ck")
    assert meta["model"] == {"a": 1} and "package_version" in meta
    with pytest.raises(FileNotFoundError, match="config.json"):
        read_checkpoint_meta(tmp_path)


def test_metrics_writer_lines_and_torn_tail(tmp_path):
    path = tmp_path / "m" / "metrics.jsonl"
    with MetricsWriter(path) as w:
        w.write(1, {"loss": jnp.float32(0.5), "v": np.arange(2)}, stage="pretrain")
        w.write(2, {"loss": float("nan")})
    with open(path, "a") as f:
        f.write('{"step": 3, "lo')  # a kill in the middle of a line
    recs = read_metrics(path)
    assert [r["step"] for r in recs] == [1, 2]
    assert recs[0]["loss"] == 0.5 and recs[0]["v"] == [0, 1] and recs[0]["stage"] == "pretrain"
    assert recs[1]["loss"] == "nan"
    json.loads(open(path).readline())


def test_step_decay_and_cosine():
    s = step_decay(1e-3, 10, (30, 60))
    np.testing.assert_allclose([float(s(i)) for i in (0, 299, 300, 599, 600, 900)], [1e-3, 1e-3, 1e-4, 1e-4, 1e-5, 1e-5], rtol=1e-6)
    c = cosine(0.01, 100)
    np.testing.assert_allclose([float(c(0)), float(c(50)), float(c(100))], [0.01, 0.005, 0.0], atol=1e-7)
    with pytest.raises(ValueError, match="steps_per_epoch"):
        step_decay(1e-3, 0, (1,))


def test_step_key_depends_on_step_only():
    st = _state()
    k0 = jax.random.key_data(step_key(st))
    k1 = jax.random.key_data(step_key(st.replace(step=st.step + 1)))
    assert not np.array_equal(k0, k1)
    assert np.array_equal(k0, jax.random.key_data(step_key(_state())))
