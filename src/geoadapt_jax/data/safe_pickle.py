"""Loading pickles of plain data without letting them run code.

Other place-recognition code bases ship their training tuples and query/database splits as
pickles. ``pickle.load`` on such a file executes whatever callable it names; ``load`` here only
resolves a short whitelist of globals needed for plain data: containers of str/int/float/bool/
None/bytes, and numpy arrays, dtypes and scalars. Anything else (``os.system``, ``eval``,
arbitrary classes) raises ``UnsafePickleError`` before it can be called.

Numpy is never handed an unchecked state: an array's shape, dtype and data are checked against
each other before the array is built (numpy trusts them, and a lying object-array state crashes
the interpreter), dtypes are rebuilt from their type code (structured dtypes are refused), and
``bytes`` / ``bytearray`` accept bytes only (``bytearray(10**12)`` would allocate). Whatever the bytes of the
file, ``load`` returns plain data or raises ``DataFormatError`` naming the source
(``UnsafePickleError`` is one), never another exception.

Nothing here is meant for pickles of Python objects with behaviour; save such data as .npz/.json.
"""

from __future__ import annotations

import codecs
import io
import math
import os
import pickle
import re

from geoadapt_jax.io import DataFormatError

__all__ = ["UnsafePickleError", "load", "loads"]


class UnsafePickleError(DataFormatError, pickle.UnpicklingError):
    """The pickle references a global outside the plain-data whitelist, or describes numpy data
    inconsistently."""


def _latin1_encode(obj, encoding="latin1"):
    # Protocol-2 pickles of numpy arrays carry their bytes as a str encoded back with
    # _codecs.encode(s, "latin1"); any other codec name is refused so the codec registry
    # (which imports modules by name) is never reached with attacker-chosen input.
    if encoding not in ("latin1", "latin-1", "iso8859-1"):
        raise UnsafePickleError(f"_codecs.encode with encoding {encoding!r} is not allowed (only latin1)")
    if not isinstance(obj, str):
        raise UnsafePickleError(f"_codecs.encode of a {type(obj).__name__} is not allowed (only str)")
    return codecs.encode(obj, "latin1")


def _bytes(*args):
    # Protocols 0-2 pickle b"" as bytes(); bytes(int) (a zero-filled allocation) is refused.
    if not args:
        return b""
    if len(args) == 1 and isinstance(args[0], (bytes, bytearray)):
        return bytes(args[0])
    raise UnsafePickleError(f"bytes{tuple(type(a).__name__ for a in args)} is not allowed (only from bytes)")


def _bytearray(*args):
    # What bytearray's own reduction produces: (), (bytes,) or (latin-1 str, "latin-1").
    if not args:
        return bytearray()
    if len(args) == 1 and isinstance(args[0], (bytes, bytearray)):
        return bytearray(args[0])
    if len(args) == 2 and isinstance(args[0], str) and args[1] in ("latin-1", "latin1"):
        return bytearray(args[0], "latin-1")
    raise UnsafePickleError(f"bytearray{tuple(type(a).__name__ for a in args)} is not allowed (only from bytes)")


# ------------------------------------------------------------------ numpy dtypes and arrays
_DTYPE_CODE = re.compile(r"^[<>|=]?(b1|[iuf][1248]|f2|f16|c8|c16|c32|[SUV]\d*|O[48]?|O|[Mm]8|\?)$")


class _DtypeState:
    """Stands in for ``np.dtype(code, align, copy)`` until its state arrives (BUILD)."""

    def __init__(self, code, align=False, copy=True):
        if not isinstance(code, str) or not _DTYPE_CODE.match(code):
            raise UnsafePickleError(f"numpy dtype code {code!r} is not allowed (plain number, string, bytes or "
                                    "object dtypes only)")
        self.code, self.state, self._value = code, None, None

    def __setstate__(self, state):
        self.state = state

    def value(self):
        import numpy as np

        if self._value is not None:
            return self._value
        st = self.state
        dt = np.dtype(self.code)
        if st is not None:
            if not isinstance(st, tuple) or len(st) < 8 or st[2:5] != (None, None, None):
                raise UnsafePickleError(f"numpy dtype {self.code!r}: state {str(st)[:80]} is not that of a plain dtype "
                                        "(structured and sub-array dtypes are not supported)")
            order = st[1]
            if dt.kind in "Mm":
                meta = st[8] if len(st) > 8 else None
                meta = meta[1] if isinstance(meta, tuple) and len(meta) == 2 and isinstance(meta[1], tuple) else meta
                if not (isinstance(meta, tuple) and len(meta) == 4 and isinstance(meta[0], bytes)
                        and isinstance(meta[1], int) and 0 < meta[1] < 2**31):
                    raise UnsafePickleError(f"numpy dtype {self.code!r}: bad datetime metadata {str(meta)[:80]}")
                dt = np.dtype(f"{self.code}[{meta[1] if meta[1] != 1 else ''}{meta[0].decode('ascii', 'replace')}]")
            if order in ("<", ">") and dt.byteorder != "|":
                dt = dt.newbyteorder(order)
            elif order not in ("<", ">", "|", "="):
                raise UnsafePickleError(f"numpy dtype {self.code!r}: byte order {order!r}")
            want = dt.__reduce__()[2]
            if tuple(st[1:7]) != tuple(want[1:7]):
                raise UnsafePickleError(f"numpy dtype {self.code!r}: state {str(st)[:80]} does not match the dtype "
                                        f"{dt} (expected {want})")
        self._value = dt
        return dt


def _as_dtype(x):
    import numpy as np

    if isinstance(x, _DtypeState):
        return x.value()
    if isinstance(x, np.dtype):
        return x
    raise UnsafePickleError(f"expected a numpy dtype, the pickle gives a {type(x).__name__}")


def _size(shape) -> int:
    if not isinstance(shape, tuple) or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise UnsafePickleError(f"numpy array shape {str(shape)[:80]} is not a tuple of sizes >= 0")
    return math.prod(shape)


class _ArrayState:
    """Stands in for ``_reconstruct(ndarray, (0,), 'b')`` until BUILD gives the array's state,
    which is checked (shape x dtype = data) before numpy builds the array from it."""

    def __init__(self):
        self._value = None

    def __setstate__(self, state):
        import numpy as np
        from numpy._core import multiarray

        if isinstance(state, tuple) and len(state) == 5:
            version, shape, dtype, fortran, data = state
        elif isinstance(state, tuple) and len(state) == 4:
            version, (shape, dtype, fortran, data) = 1, state
        else:
            raise UnsafePickleError(f"numpy array state {str(state)[:80]} is not (version, shape, dtype, fortran, data)")
        dtype = _as_dtype(dtype)
        n = _size(shape)
        if not isinstance(fortran, bool):
            raise UnsafePickleError(f"numpy array state: is_fortran must be a bool, saw {type(fortran).__name__}")
        if dtype.hasobject:
            if not isinstance(data, list) or len(data) != n:
                raise UnsafePickleError(f"numpy object array of shape {shape}: expected a list of {n} items, saw "
                                        f"{type(data).__name__} of {len(data) if hasattr(data, '__len__') else '?'}")
            data = [_value(v) for v in data]
        elif not isinstance(data, (bytes, bytearray)) or len(data) != n * dtype.itemsize:
            got = len(data) if isinstance(data, (bytes, bytearray)) else type(data).__name__
            raise UnsafePickleError(f"numpy array of shape {shape} and dtype {dtype}: expected {n * dtype.itemsize} "
                                    f"bytes of data, saw {got}")
        arr = multiarray._reconstruct(np.ndarray, (0,), b"b")
        arr.__setstate__((version, shape, dtype, fortran, data))
        self._value = arr

    def value(self):
        if self._value is None:
            raise UnsafePickleError("a numpy array without its state (truncated or reordered pickle)")
        return self._value


def _reconstruct(subtype, shape, dtype):
    import numpy as np

    if subtype is not np.ndarray or shape != (0,) or dtype not in (b"b", "b"):
        raise UnsafePickleError(f"numpy _reconstruct({getattr(subtype, '__name__', subtype)!s}, {str(shape)[:40]}, "
                                f"{str(dtype)[:20]}) is not how numpy pickles an array")
    return _ArrayState()


def _scalar(dtype, data=None):
    from numpy._core import multiarray

    dtype = _as_dtype(dtype)
    if dtype.hasobject:
        return _value(data)
    if not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise UnsafePickleError(f"numpy scalar of dtype {dtype}: expected {dtype.itemsize} bytes, saw "
                                f"{len(data) if isinstance(data, bytes) else type(data).__name__}")
    return multiarray.scalar(dtype, data)


def _frombuffer(buf, dtype, shape, order):
    from numpy._core import numeric

    dtype = _as_dtype(dtype)
    n = _size(shape)
    if not isinstance(buf, (bytes, bytearray)) or len(buf) != n * dtype.itemsize or dtype.hasobject:
        raise UnsafePickleError(f"numpy buffer for shape {shape}, dtype {dtype}: expected {n * dtype.itemsize} bytes")
    if order not in ("C", "F"):
        raise UnsafePickleError(f"numpy buffer order {order!r}")
    return numeric._frombuffer(buf, dtype, shape, order)


def _value(x):
    return x.value() if isinstance(x, (_ArrayState, _DtypeState)) else x


def _resolve(obj, memo: dict):
    """obj with every stand-in replaced by its numpy value (containers updated in place, tuples
    and sets rebuilt); memo maps id -> result, for shared and cyclic references."""
    import numpy as np

    if isinstance(obj, (_ArrayState, _DtypeState)):
        obj = obj.value()
    key = id(obj)
    if key in memo:
        return memo[key]
    if isinstance(obj, list):
        memo[key] = obj
        for i, v in enumerate(obj):
            r = _resolve(v, memo)
            if r is not v:
                obj[i] = r
    elif isinstance(obj, dict):
        memo[key] = obj
        items = [(_resolve(k, memo), _resolve(v, memo)) for k, v in obj.items()]
        obj.clear()
        obj.update(items)
    elif isinstance(obj, (tuple, set, frozenset)):
        memo[key] = obj  # a cycle through a tuple can only pass a list or dict, already memoised
        out = type(obj)(_resolve(v, memo) for v in obj)
        memo[key] = out
        return out
    elif isinstance(obj, np.ndarray) and obj.dtype.hasobject:
        memo[key] = obj
        flat = obj.reshape(-1) if obj.flags.c_contiguous else obj.ravel(order="K")
        for i, v in enumerate(flat):
            r = _resolve(v, memo)
            if r is not v:
                flat[i] = r
    else:
        memo[key] = obj
    return obj


def _allowed() -> dict[tuple[str, str], object]:
    table = {
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("builtins", "complex"): complex,
        ("builtins", "bytes"): _bytes,
        ("builtins", "bytearray"): _bytearray,
        ("builtins", "slice"): slice,
        ("_codecs", "encode"): _latin1_encode,
        ("numpy", "dtype"): _DtypeState,
    }
    # numpy 2 pickles name numpy._core; numpy 1.x pickles name numpy.core: same functions.
    for mod in ("numpy._core.multiarray", "numpy.core.multiarray"):
        table[(mod, "_reconstruct")] = _reconstruct
        table[(mod, "scalar")] = _scalar
    for mod in ("numpy._core.numeric", "numpy.core.numeric"):
        table[(mod, "_frombuffer")] = _frombuffer
    return table


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str):
        super().__init__(file, fix_imports=True)
        self._source = source
        self._table = _allowed()

    def find_class(self, module, name):
        import numpy as np

        # Python-2 style pickles (protocol < 3) name the builtins module __builtin__.
        module = "builtins" if module == "__builtin__" else module
        if (module, name) == ("numpy", "ndarray"):
            return np.ndarray  # only ever the first argument of _reconstruct, checked there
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
    """Unpickles ``data`` with the plain-data whitelist (see module docstring).

    Raises DataFormatError naming ``source`` for anything that is not such a pickle
    (UnsafePickleError for a refused global or an inconsistent numpy state).
    """
    try:
        out = _RestrictedUnpickler(io.BytesIO(data), source).load()
        return _resolve(out, {})
    except UnsafePickleError as e:
        msg = str(e)
        raise UnsafePickleError(msg if msg.startswith(source) else f"{source}: {msg}") from None
    except RecursionError:
        raise DataFormatError(f"{source}: the pickle nests its data too deeply to read") from None
    except Exception as e:  # the unpickler raises many types on damaged input; all mean "not readable"
        raise DataFormatError(f"{source}: expected a pickle of plain data, could not read it "
                              f"({type(e).__name__}: {str(e)[:160]})") from None


def load(path: str | os.PathLike):
    """Unpickles the file at ``path`` with the plain-data whitelist.

    Raises:
      FileNotFoundError: no such file.
      DataFormatError: the file is not a pickle of plain data; UnsafePickleError (a
        DataFormatError) when it names a callable or class outside the whitelist (nothing from the
        file is executed).
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        data = f.read()  # from memory: a read the pickle asks for never returns more than the file holds
    return loads(data, path)
