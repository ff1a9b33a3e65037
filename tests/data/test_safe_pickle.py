"""The restricted unpickler: plain data round-trips, code-running pickles are refused unrun."""

import os
import pickle

import numpy as np
import pytest

from geoadapt_jax.data import safe_pickle


class _Payload:
    def __init__(self, cmd):
        self.cmd = cmd

    def __reduce__(self):
        return (os.system, (self.cmd,))


class _Custom:
    pass


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_plain_data_round_trips(tmp_path, protocol):
    data = {
        "queries": {0: {"query": "a.bin", "positives": [1, 2], "negatives": np.arange(5)}},
        "f": np.linspace(0, 1, 7, dtype=np.float32).reshape(7, 1),
        "s": np.float64(2.5), "i": np.int32(3), "b": np.bool_(True), "u": np.array(["x", "yz"]),
        "t": (1, 2.0, None, True, b"raw", 1 + 2j), "set": {1, 2}, "fs": frozenset({"a"}),
        "obj": np.array([1, "two", None], dtype=object),
    }
    path = tmp_path / "d.pickle"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    out = safe_pickle.load(path)
    assert out["queries"][0]["positives"] == [1, 2]
    np.testing.assert_array_equal(out["queries"][0]["negatives"], np.arange(5))
    np.testing.assert_array_equal(out["f"], data["f"])
    assert out["f"].dtype == np.float32 and out["s"] == 2.5 and out["i"] == 3 and out["b"]
    assert out["t"] == data["t"] and out["set"] == {1, 2} and out["fs"] == frozenset({"a"})
    assert out["obj"].tolist() == [1, "two", None] and out["u"].tolist() == ["x", "yz"]


def test_malicious_pickle_is_refused_without_running(tmp_path):
    sentinel = tmp_path / "pwned"
    blob = pickle.dumps({"ok": 1, "evil": _Payload(f"touch {sentinel}")})
    path = tmp_path / "evil.pickle"
    path.write_bytes(blob)
    with pytest.raises(safe_pickle.UnsafePickleError, match="system"):
        safe_pickle.load(path)
    assert not sentinel.exists()
    # Control: the payload is live, the ordinary unpickler runs it.
    pickle.loads(blob)
    assert sentinel.exists()


@pytest.mark.parametrize("obj", [_Custom(), eval, getattr, np.load, pickle.loads])
def test_other_globals_are_refused(obj):
    with pytest.raises(safe_pickle.UnsafePickleError, match="refuses to load global"):
        safe_pickle.loads(pickle.dumps(obj))


def test_codecs_gadget_restricted():
    # _codecs.encode is admitted for numpy's protocol-2 byte strings, with latin1 only.
    import _codecs

    class Gadget:
        def __reduce__(self):
            return (_codecs.encode, ("abc", "rot13"))

    with pytest.raises(safe_pickle.UnsafePickleError, match="latin1"):
        safe_pickle.loads(pickle.dumps(Gadget(), protocol=2))


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        safe_pickle.load(tmp_path / "nope.pickle")
