"""Loading pickles of plain data without letting them run code.

Other place-recognition code bases ship their training tuples and query/database splits as
pickles. ``pickle.load`` on such a file executes whatever callable it names; ``load`` here only
resolves a short whitelist of globals needed for plain data: containers of str/int/float/bool/
None/bytes, and numpy arrays, dtypes and scalars. Anything else (``os.system``, ``eval``,
arbitrary classes) raises ``UnsafePickleError`` before it can be called.

Nothing here is meant for pickles of Python objects with behaviour; save such data as .npz/.json.
"""

from __future__ import annotations

import codecs
import io
import os
import pickle

__all__ = ["UnsafePickleError", "load", "loads"]


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle references a global outside the plain-data whitelist."""


def _latin1_encode(obj, encoding="latin1"):
    # Protocol-2 pickles of numpy arrays carry their bytes as a str encoded back with
    # _codecs.encode(s, "latin1"); any other codec name is refused so the codec registry
    # (which imports modules by name) is never reached with attacker-chosen input.
    if encoding not in ("latin1", "latin-1", "iso8859-1"):
        raise UnsafePickleError(f"_codecs.encode with encoding {encoding!r} is not allowed (only latin1)")
    if not isinstance(obj, str):
        raise UnsafePickleError(f"_codecs.encode of a {type(obj).__name__} is not allowed (only str)")
    return codecs.encode(obj, "latin1")


def _allowed() -> dict[tuple[str, str], object]:
    import numpy as np
    from numpy._core import multiarray, numeric

    table = {
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("builtins", "complex"): complex,
        ("builtins", "bytearray"): bytearray,
        ("builtins", "slice"): slice,
        ("_codecs", "encode"): _latin1_encode,
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
    }
    # numpy 2 pickles name numpy._core; numpy 1.x pickles name numpy.core: same functions.
    for mod in ("numpy._core.multiarray", "numpy.core.multiarray"):
        table[(mod, "_reconstruct")] = multiarray._reconstruct
        table[(mod, "scalar")] = multiarray.scalar
    for mod in ("numpy._core.numeric", "numpy.core.numeric"):
        table[(mod, "_frombuffer")] = numeric._frombuffer
    return table


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str):
        super().__init__(file, fix_imports=True)
        self._source = source
        self._table = _allowed()

    def find_class(self, module, name):
        # Python-2 style pickles (protocol < 3) name the builtins module __builtin__.
        module = "builtins" if module == "__builtin__" else module
        try:
            return self._table[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"{self._source}: refuses to load global {module}.{name}; only plain data (dict, list, "
                "tuple, set, str, bytes, int, float, complex, bool, None, numpy arrays/dtypes/scalars) "
                "is allowed. Re-save the data as .npz or .json if it is trusted."
            ) from None

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self._source}: persistent ids are not allowed")


def loads(data: bytes, source: str = "<bytes>"):
    """Unpickles ``data`` with the plain-data whitelist (see module docstring)."""
    return _RestrictedUnpickler(io.BytesIO(data), source).load()


def load(path: str | os.PathLike):
    """Unpickles the file at ``path`` with the plain-data whitelist.

    Raises:
      FileNotFoundError: no such file.
      UnsafePickleError: the pickle names a callable or class outside the whitelist (nothing
        from the file is executed).
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        return _RestrictedUnpickler(f, path).load()
