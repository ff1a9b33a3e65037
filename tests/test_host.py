"""host.map_chunks / pad_rows against the plain whole-array call, with controls."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from geoadapt_jax import host


@jax.jit
def _rowwise(x, y):
    return jnp.sin(x) * 2.0 + y[:, None], jnp.sum(x, axis=1)


@pytest.mark.parametrize("rows,chunk", [(10, 4), (8, 4), (3, 8), (1, 1), (7, 7)])
def test_map_chunks_equals_one_call_and_compiles_once(rows, chunk):
    rng = np.random.default_rng(rows)
    x = rng.normal(size=(rows, 5)).astype(np.float32)
    y = rng.normal(size=rows).astype(np.float32)
    seen = []

    def fn(start, a, b):
        seen.append((start, a.shape, b.shape))
        return _rowwise(a, b)

    got = host.map_chunks(fn, (x, y), chunk, pad="zeros")
    want = _rowwise(x, y)
    for g, w in zip(got, want):
        assert g.shape == w.shape and isinstance(g, np.ndarray)
        np.testing.assert_allclose(g, np.asarray(w), rtol=1e-6)  # oracle: one call over all rows
    assert [s for s, _, _ in seen] == list(range(0, rows, chunk))
    assert {a for _, a, _ in seen} == {(chunk, 5)}  # every call has the one fixed shape


def test_map_chunks_second_pass_does_not_recompile():
    x = np.arange(30, dtype=np.float32).reshape(10, 3)
    host.map_chunks(lambda _, a, b: _rowwise(a, b), (x, x[:, 0]), 4)
    size = _rowwise._cache_size()
    host.map_chunks(lambda _, a, b: _rowwise(a, b), (x[:9] + 1, x[:9, 0]), 4)
    assert _rowwise._cache_size() == size
    host.map_chunks(lambda _, a, b: _rowwise(a, b), (x[:9], x[:9, 0]), 5)  # control: new chunk, new shape
    assert _rowwise._cache_size() == size + 1


def test_pad_modes_fill_with_the_chunk_rows_and_outputs_drop_them():
    idx = np.arange(7) * 10
    blocks = []
    for pad in ("first", "last", "zeros"):
        out = host.map_chunks(lambda s, a: (blocks.append(a.copy()), a * 2)[1], (idx,), 3, pad=pad)
        np.testing.assert_array_equal(out, idx * 2)
    assert blocks[2].tolist() == [60, 60, 60]  # "first": row 6 repeated
    assert blocks[5].tolist() == [60, 60, 60]  # "last"
    assert blocks[8].tolist() == [60, 0, 0]  # "zeros"
    assert host.pad_rows(np.array([[1, 2], [3, 4]]), 4, "last").tolist() == [[1, 2], [3, 4], [3, 4], [3, 4]]
    assert host.pad_rows(np.array([1, 2]), 3, "first").dtype == np.array([1, 2]).dtype
    full = np.arange(3)
    assert host.pad_rows(full, 3) is full


def test_map_chunks_dict_outputs_callbacks_and_empty_input():
    calls = []
    out = host.map_chunks(lambda s, a: {"twice": a * 2, "start": np.full(a.shape[0], s)}, (np.arange(5),), 2,
                          on_chunk=lambda s, e: calls.append((s, e)))
    np.testing.assert_array_equal(out["twice"], np.arange(5) * 2)
    np.testing.assert_array_equal(out["start"], [0, 0, 2, 2, 4])
    assert calls == [(0, 2), (2, 4), (4, 5)]
    assert host.map_chunks(lambda s, a: a, (np.zeros((0, 3)),), 4) is None


def test_map_chunks_refuses_bad_inputs():
    with pytest.raises(ValueError, match="disagree"):
        host.map_chunks(lambda s, a, b: a, (np.zeros(3), np.zeros(4)), 2)
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        host.map_chunks(lambda s, a: a, (np.zeros(3),), 0)
    with pytest.raises(ValueError, match="pad must be one of"):
        host.pad_rows(np.zeros(2), 3, "edge")
    with pytest.raises(ValueError, match="do not fit"):
        host.pad_rows(np.zeros(4), 3)
