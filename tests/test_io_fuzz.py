"""Every reader of outside files against a property-based fuzzer (hypothesis).

Readers: ``read_kitti_bin`` (KITTI / MulRan / Wild-Places v3 scans), ``read_nclt_bin``, ``read_pcd``
(ascii, binary, binary_compressed; lying headers, odd field orders, padding and multi-count
fields, NaN / inf, huge WIDTH / POINTS), ``read_ply``, ``read_npy_scan``, the pose files of KITTI
(poses + calib), Wild-Places, MulRan, NCLT and ALITA, ``read_kitti_times``, ``lzf_decompress`` and
the restricted unpickler ``data.safe_pickle``, and the KITTI BEV images and poses (``read_bev_png``,
``read_bev_poses``).

The property, for every input: the reader returns finite points ([n, 3|4] float32, n >= 1) or
finite poses, or raises ``io.DataFormatError`` whose message names the file; never another
exception type, never longer than ``TIME_LIMIT_S`` (a hang), never more resident memory than
``MEM_BOUND(file size)``. Inputs are valid files built from known arrays (then the output must
equal those arrays: the oracle), the same files with a lying header, and the same files truncated,
bit-flipped or spliced with random bytes.

The fast suite runs a fixed, derandomised budget per reader (``FAST_EXAMPLES``); the slow test runs
``SLOW_EXAMPLES`` per reader. Statistics (inputs per reader, outcomes, exception types, peak
memory, slowest input) are printed, and written as JSON to ``$GEOADAPT_FUZZ_STATS`` when set.
"""

from __future__ import annotations

import collections
import contextlib
import io as _pyio
import json
import os
import pathlib
import pickle
import signal
import struct
import sys
import tempfile
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from geoadapt_jax import io
from geoadapt_jax.allocator import is_tuned, release_free_memory
from geoadapt_jax.data import safe_pickle

FAST_EXAMPLES = 120
SLOW_EXAMPLES = 3000
TIME_LIMIT_S = 10.0  # per input, on a busy 2-core machine; real inputs here take milliseconds


def MEM_BOUND(nbytes: int) -> int:
    """Resident memory an input of ``nbytes`` may add: 32 MiB of slack plus 128x the input (the
    ascii readers hold a token list; LZF may legitimately expand 88x)."""
    return (32 << 20) + 128 * nbytes


# ------------------------------------------------------------------ harness and statistics
STATS: dict = collections.defaultdict(lambda: {"inputs": 0, "outcomes": collections.Counter(), "peak_mb": 0.0,
                                               "slowest_s": 0.0})


class Hang(Exception):
    pass


def _hwm_kb() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _rss_kb() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_hwm() -> bool:
    # Where glibc keeps freed memory (geoadapt_jax.allocator tuned), give it back first, or an
    # input's allocations would reuse resident pages and its growth would not show.
    if is_tuned():
        release_free_memory()
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets the peak resident set size (VmHWM) to the current one
        return True
    except OSError:
        return False


@contextlib.contextmanager
def _time_limit(seconds: float):
    def on_alarm(signum, frame):
        raise Hang(f"no result after {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def run_reader(name: str, path, call, nbytes: int):
    """Runs one reader on one input and checks the property; returns the result or None.

    path: the input file, or a list of them (an error must name one of them).
    """
    paths = [str(q) for q in (path if isinstance(path, (list, tuple)) else [path])]
    rec = STATS[name]
    rec["inputs"] += 1
    measured = _reset_hwm()
    rss0 = _rss_kb()
    t0 = time.perf_counter()
    result, outcome = None, None
    try:
        with _time_limit(TIME_LIMIT_S):
            result = call()
        outcome = "parsed"
    except Hang as e:
        pytest.fail(f"{name}: hang on {path} ({nbytes} bytes): {e}")
    except io.DataFormatError as e:
        outcome = type(e).__name__
        assert any(q in str(e) for q in paths), f"{name}: the error does not name the file: {e}"
    except Exception as e:  # noqa: BLE001 - the property under test
        rec["outcomes"][f"escaped {type(e).__name__}"] += 1
        raise AssertionError(f"{name}: {type(e).__name__} escaped on {path} ({nbytes} bytes): {e}") from e
    dt = time.perf_counter() - t0
    rec["outcomes"][outcome] += 1
    rec["slowest_s"] = max(rec["slowest_s"], dt)
    if measured and rss0 is not None:
        grew = max(0, (_hwm_kb() or 0) - rss0) * 1024
        rec["peak_mb"] = max(rec["peak_mb"], grew / 2**20)
        assert grew <= MEM_BOUND(nbytes), f"{name}: {grew / 2**20:.1f} MiB for a {nbytes}-byte input"
    return result


def check_points(pts, name):
    assert isinstance(pts, np.ndarray) and pts.dtype == np.float32, name
    assert pts.ndim == 2 and pts.shape[1] in (3, 4) and pts.shape[0] >= 1, (name, pts.shape)
    assert np.isfinite(pts).all(), name


def check_poses(T, n=None):
    T = np.asarray(T)
    assert T.ndim == 3 and T.shape[1:] == (4, 4) and np.isfinite(T).all()
    if n is not None:
        assert len(T) == n


@pytest.fixture(scope="module")
def workdir():
    with tempfile.TemporaryDirectory(prefix="fuzz_") as d:
        yield pathlib.Path(d)


def _write(folder: pathlib.Path, name: str, data: bytes) -> pathlib.Path:
    p = folder / name
    p.write_bytes(data)
    return p


def _report():
    out = {}
    for name, rec in sorted(STATS.items()):
        out[name] = {"inputs": rec["inputs"], "outcomes": dict(rec["outcomes"]), "peak_mb": round(rec["peak_mb"], 2),
                     "slowest_s": round(rec["slowest_s"], 4)}
    return out


@pytest.fixture(scope="module", autouse=True)
def _print_statistics():
    yield
    report = _report()
    for name, r in report.items():
        print(f"fuzz {name}: {r['inputs']} inputs, outcomes {r['outcomes']}, peak +{r['peak_mb']} MiB, "
              f"slowest {r['slowest_s']} s")
    path = os.environ.get("GEOADAPT_FUZZ_STATS")
    if path:
        old = json.loads(pathlib.Path(path).read_text()) if pathlib.Path(path).is_file() else {}
        old.update(report)
        pathlib.Path(path).write_text(json.dumps(old, indent=1))


# ------------------------------------------------------------------ mutations of valid files
@st.composite
def mutated(draw, data: bytes):
    """The bytes unchanged, truncated, with bytes flipped or replaced, or with random bytes spliced in."""
    kind = draw(st.sampled_from(["same", "truncate", "flip", "splice", "replace_tail"]))
    if kind == "same" or not data:
        return data, kind
    b = bytearray(data)
    if kind == "truncate":
        return bytes(b[: draw(st.integers(0, len(b) - 1))]), kind
    if kind == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] ^= 1 << draw(st.integers(0, 7))
        return bytes(b), kind
    if kind == "splice":
        i = draw(st.integers(0, len(b)))
        return bytes(b[:i]) + draw(st.binary(max_size=64)) + bytes(b[i:]), kind
    i = draw(st.integers(0, len(b)))
    return bytes(b[:i]) + draw(st.binary(max_size=256)), kind


special_floats = st.sampled_from([0.0, -0.0, 1.5, -3.25, 1e-30, 3.0e38, -3.0e38, 1e300, float("nan"), float("inf"),
                                  -float("inf")])
point_values = st.one_of(st.floats(-200, 200, width=32), special_floats)


def _points(draw, max_n=40, ncols=4):
    n = draw(st.integers(0, max_n))
    vals = draw(st.lists(point_values, min_size=n * ncols, max_size=n * ncols))
    return np.asarray(vals, np.float64).reshape(n, ncols)


def _expected(points: np.ndarray, cols: int) -> np.ndarray:
    """The oracle: what a reader must return for these points (float32 x, y, z[, intensity],
    rows with any non-finite value dropped)."""
    with np.errstate(over="ignore", invalid="ignore"):
        p = points[:, :cols].astype(np.float32)
    return p[np.isfinite(p).all(axis=1)]


# ------------------------------------------------------------------ binary scans
@st.composite
def kitti_bins(draw):
    if draw(st.booleans()):
        return draw(st.binary(max_size=2048)), None
    pts = _points(draw)
    data = pts.astype("<f4").tobytes()
    out, kind = draw(mutated(data))
    return out, (pts if kind == "same" else None)


def _kitti_case(workdir, case):
    data, pts = case
    p = _write(workdir, "scan.bin", data)
    out = run_reader("read_kitti_bin", p, lambda: io.read_kitti_bin(p), len(data))
    if out is not None:
        check_points(out, "read_kitti_bin")
    if pts is not None:
        exp = _expected(pts, 4)
        if len(exp):
            np.testing.assert_array_equal(out, exp)
        else:
            assert out is None


@st.composite
def nclt_bins(draw):
    n = draw(st.integers(0, 64))
    if draw(st.booleans()):
        return draw(st.binary(max_size=n * 8 + 7)), None
    raw = draw(st.binary(min_size=n * 8, max_size=n * 8))
    return raw, raw


def _nclt_case(workdir, case):
    data, raw = case
    p = _write(workdir, "scan_nclt.bin", data)
    out = run_reader("read_nclt_bin", p, lambda: io.read_nclt_bin(p), len(data))
    if out is not None:
        check_points(out, "read_nclt_bin")
    if raw is not None and len(raw):
        # Independent decoding with struct: <HHHBB records, metres = raw * 0.005 - 100.
        recs = [struct.unpack_from("<HHHBB", raw, 8 * i) for i in range(len(raw) // 8)]
        exp = np.array([[x * 0.005 - 100, y * 0.005 - 100, z * 0.005 - 100, i] for x, y, z, i, _ in recs])
        np.testing.assert_allclose(out, exp, atol=1e-4)


# ------------------------------------------------------------------ PCD
def lzf_compress(data: bytes) -> bytes:
    """A small LZF encoder (greedy, brute-force match search): literals of up to 32 bytes and back
    references of 3..264 bytes within 8 KiB, so the decoder's both paths are exercised."""
    out, lit, i, n = bytearray(), bytearray(), 0, len(data)

    def flush():
        nonlocal lit
        while lit:
            chunk, lit = lit[:32], lit[32:]
            out.append(len(chunk) - 1)
            out.extend(chunk)

    while i < n:
        best_len, best_off = 0, 0
        for j in range(max(0, i - 8192), i):
            k = 0
            while i + k < n and k < 264 and data[j + k] == data[i + k]:
                k += 1
            if k > best_len:
                best_len, best_off = k, i - j - 1
        if best_len >= 3:
            flush()
            length = best_len - 2
            if length < 7:
                out.append((length << 5) | (best_off >> 8))
            else:
                out.append((7 << 5) | (best_off >> 8))
                out.append(length - 7)
            out.append(best_off & 0xFF)
            i += best_len
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


_PCD_FIELD_TYPES = [("F", 4, "<f4"), ("F", 8, "<f8"), ("I", 2, "<i2"), ("I", 4, "<i4"), ("U", 1, "u1"), ("U", 4, "<u4")]


@st.composite
def pcd_files(draw):
    """(bytes, expected points or None): valid PCDs of any field order, types, padding and COUNTs,
    ascii / binary / binary_compressed, optionally with a lying header or damaged bytes."""
    extras = draw(st.lists(st.sampled_from(["rgb", "normal_x", "_", "curvature", "ring"]), max_size=3))
    names = ["x", "y", "z"] + (["intensity"] if draw(st.booleans()) else []) + extras
    order = draw(st.permutations(names))
    types = {nm: (draw(st.sampled_from(_PCD_FIELD_TYPES[:2])) if nm in "xyz" or nm == "intensity"
                  else draw(st.sampled_from(_PCD_FIELD_TYPES))) for nm in names}
    counts = {nm: (1 if nm in ("x", "y", "z", "intensity") else draw(st.integers(1, 3))) for nm in names}
    if draw(st.integers(0, 9)) == 0:  # a coordinate with COUNT > 1: its first element is the value
        counts[draw(st.sampled_from(["x", "y", "z"]))] = 2
    pts = _points(draw, max_n=30, ncols=4)
    n = len(pts)
    cols = {}
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    for nm in order:
        t, size, dt = types[nm]
        c = counts[nm]
        if nm in ("x", "y", "z", "intensity"):
            v = pts[:, ["x", "y", "z", "intensity"].index(nm)]
            block = np.repeat(v[:, None], c, axis=1)
        else:
            info = np.iinfo(np.dtype(dt)) if t in "IU" else None
            block = (rng.integers(info.min, info.max, size=(n, c), endpoint=True) if info is not None
                     else rng.normal(size=(n, c)))
        with np.errstate(over="ignore", invalid="ignore"):
            cols[nm] = block.astype(dt)
    mode = draw(st.sampled_from(["ascii", "binary", "binary_compressed"]))
    claimed = n
    lie = draw(st.sampled_from(["none"] * 6 + ["more", "fewer", "huge", "negative", "width_only_huge"]))
    if lie == "more":
        claimed = n + draw(st.integers(1, 5))
    elif lie == "fewer" and n:
        claimed = draw(st.integers(0, n - 1))
    elif lie == "huge":
        claimed = draw(st.sampled_from([10**9, 2**31 - 1, 2**40, 10**18]))
    elif lie == "negative":
        claimed = -draw(st.integers(1, 10**6))
    header = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", "FIELDS " + " ".join(order),
              "SIZE " + " ".join(str(types[nm][1]) for nm in order), "TYPE " + " ".join(types[nm][0] for nm in order),
              "COUNT " + " ".join(str(counts[nm]) for nm in order)]
    if lie == "width_only_huge":
        header += [f"WIDTH {10**12}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0"]
    else:
        header += [f"WIDTH {claimed}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {claimed}"]
    header.append(f"DATA {mode}")
    head = ("\n".join(header) + "\n").encode()
    if mode == "ascii":
        rows = []
        for i in range(n):
            vals = []
            for nm in order:
                vals += [repr(float(v)) if np.dtype(types[nm][2]).kind == "f" else str(int(v)) for v in cols[nm][i]]
            rows.append(" ".join(vals))
        body = ("\n".join(rows) + ("\n" if rows else "")).encode()
    else:
        rec = np.dtype([(f"{nm}__{k}", np.dtype(types[nm][2]), (counts[nm],)) for k, nm in enumerate(order)])
        if mode == "binary":
            arr = np.zeros(n, rec)
            for k, nm in enumerate(order):
                arr[f"{nm}__{k}"] = cols[nm]
            body = arr.tobytes()
        else:
            raw = b"".join(cols[nm].tobytes() for nm in order)  # field by field (column-major)
            comp = lzf_compress(raw)
            usize = len(raw) if lie == "none" else draw(st.sampled_from([len(raw), 2**32 - 1, 88 * len(comp) + 1]))
            body = struct.pack("<II", len(comp), usize) + comp
    data, kind = draw(mutated(head + body))
    valid = kind == "same" and lie == "none"
    want = 4 if "intensity" in names else 3
    return data, (_expected(pts, want) if valid else None)


def _pcd_case(workdir, case):
    data, exp = case
    p = _write(workdir, "cloud.pcd", data)
    out = run_reader("read_pcd", p, lambda: io.read_pcd(p), len(data))
    if out is not None:
        check_points(out, "read_pcd")
    if exp is not None:
        if len(exp):
            np.testing.assert_array_equal(out, exp)
        else:
            assert out is None  # an empty (or all non-finite) cloud is an error


# ------------------------------------------------------------------ PLY
@st.composite
def ply_files(draw):
    names = ["x", "y", "z"] + (["intensity"] if draw(st.booleans()) else []) + \
        draw(st.lists(st.sampled_from(["red", "green", "nx", "t"]), max_size=2, unique=True))
    order = draw(st.permutations(names))
    tmap = {nm: draw(st.sampled_from(["float", "double"])) if nm in ("x", "y", "z", "intensity")
            else draw(st.sampled_from(["uchar", "int", "float"])) for nm in order}
    pts = _points(draw, max_n=30, ncols=4)
    n = len(pts)
    fmt = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]))
    claimed = draw(st.sampled_from([n] * 6 + [n + 3, max(n - 1, 0), 10**12, -5]))
    faces = draw(st.booleans())
    head = ["ply", f"format {fmt} 1.0", "comment fuzzed", f"element vertex {claimed}"]
    head += [f"property {tmap[nm]} {nm}" for nm in order]
    if faces:
        head += ["element face 1", "property list uchar int vertex_indices"]
    head.append("end_header")
    np_t = {"float": "f4", "double": "f8", "uchar": "u1", "int": "i4"}
    cols = {}
    for nm in order:
        if nm in ("x", "y", "z", "intensity"):
            v = pts[:, ["x", "y", "z", "intensity"].index(nm)]
        else:
            v = np.arange(n) % 200
        with np.errstate(over="ignore", invalid="ignore"):
            cols[nm] = v.astype(np_t[tmap[nm]])
    if fmt == "ascii":
        body = "".join(" ".join(repr(float(cols[nm][i])) if tmap[nm] in ("float", "double") else str(int(cols[nm][i]))
                                for nm in order) + "\n" for i in range(n)).encode()
        if faces:
            body += b"3 0 1 2\n"
    else:
        e = "<" if fmt.endswith("little_endian") else ">"
        arr = np.zeros(n, [(nm, e + np_t[tmap[nm]]) for nm in order])
        for nm in order:
            arr[nm] = cols[nm]
        body = arr.tobytes() + (b"\x03" + struct.pack(e + "iii", 0, 1, 2) if faces else b"")
    data, kind = draw(mutated(("\n".join(head) + "\n").encode() + body))
    valid = kind == "same" and claimed == n
    return data, (_expected(pts, 4 if "intensity" in names else 3) if valid else None)


def _ply_case(workdir, case):
    data, exp = case
    p = _write(workdir, "cloud.ply", data)
    out = run_reader("read_ply", p, lambda: io.read_ply(p), len(data))
    if out is not None:
        check_points(out, "read_ply")
    if exp is not None:
        if len(exp):
            np.testing.assert_array_equal(out, exp)
        else:
            assert out is None


# ------------------------------------------------------------------ NPY scans and ALITA poses
@st.composite
def npy_files(draw):
    kind = draw(st.sampled_from(["points", "points", "other_dtype", "object", "structured", "not_npy", "header_lie"]))
    pts = _points(draw, max_n=30, ncols=draw(st.sampled_from([3, 4, 5, 2])))
    buf = _pyio.BytesIO()
    if kind == "object":
        np.save(buf, np.array([[1, None, "x"]], dtype=object), allow_pickle=True)
    elif kind == "structured":
        np.save(buf, np.zeros(3, [("x", "f4"), ("y", "f4"), ("z", "f4")]))
    elif kind == "other_dtype":
        dt = draw(st.sampled_from(["<U3", "c8", "<i8", "u1", "?", "<M8[s]", ">f8"]))
        np.save(buf, np.zeros((4, 4), dt))
    elif kind == "not_npy":
        return draw(st.binary(max_size=512)), None
    else:
        order = draw(st.sampled_from(["C", "F"]))
        dt = draw(st.sampled_from(["<f4", "<f8", ">f4"]))
        with np.errstate(over="ignore", invalid="ignore"):
            np.save(buf, np.asarray(pts.astype(dt), order=order))
    data = buf.getvalue()
    if kind == "header_lie":
        data = data.replace(b"'shape': (", b"'shape': (10000000000, ", 1)
    out, mk = draw(mutated(data))
    valid = kind == "points" and mk == "same" and pts.shape[1] >= 3
    return out, (_expected(pts, min(pts.shape[1], 4)) if valid else None)


def _npy_case(workdir, case):
    data, exp = case
    p = _write(workdir, "cloud.npy", data)
    out = run_reader("read_npy_scan", p, lambda: io.read_npy_scan(p), len(data))
    if out is not None:
        check_points(out, "read_npy_scan")
    if exp is not None:
        if len(exp):
            np.testing.assert_array_equal(out, exp)
        else:
            assert out is None


@st.composite
def alita_files(draw):
    v = draw(st.lists(point_values, min_size=draw(st.sampled_from([7, 7, 7, 6, 8, 0])), max_size=8))
    buf = _pyio.BytesIO()
    np.save(buf, np.asarray(v, np.float64))
    data, kind = draw(mutated(buf.getvalue()))
    return data, (np.asarray(v) if kind == "same" else None)


def _alita_case(workdir, case):
    data, v = case
    p = _write(workdir, "pose.npy", data)
    out = run_reader("read_alita_pose", p, lambda: io.read_alita_pose(p), len(data))
    if out is not None:
        T, t = out
        check_poses(np.asarray(T)[None])
        assert np.isfinite(t)
    if v is not None:
        assert (out is not None) == (v.size == 7 and bool(np.isfinite(v).all()))
        if out is not None:
            np.testing.assert_allclose(out[0][:3, 3], v[:3])
            assert out[1] == v[6]


# ------------------------------------------------------------------ pose text files
number_text = st.one_of(
    st.floats(-1e6, 1e6).map(repr), st.integers(-10**6, 10**6).map(str),
    st.sampled_from(["nan", "inf", "-inf", "1e400", "-0", "0x10", "1_0", "", "abc", "1.2.3", "١٢", "\x00", "9" * 30]))


def _rows_text(draw, ncols, min_rows=0, max_rows=6, numeric=False, int_first=False):
    rows = []
    for _ in range(draw(st.integers(min_rows, max_rows))):
        k = ncols if numeric or draw(st.integers(0, 5)) else draw(st.integers(0, ncols + 2))
        vals = [repr(draw(st.floats(-1e3, 1e3))) if numeric else draw(number_text) for _ in range(k)]
        if numeric and int_first:  # a timestamp in integer ns / us, as MulRan and NCLT write them
            vals[0] = str(draw(st.integers(0, 2**53 - 1)))
        sep = "," if numeric else draw(st.sampled_from([" ", ",", "\t", ", "]))
        rows.append(sep.join(vals))
    return rows


@st.composite
def text_files(draw, ncols, header=None, int_first=False):
    valid = draw(st.booleans())
    rows = _rows_text(draw, ncols, min_rows=1 if valid else 0, numeric=valid, int_first=int_first)
    text = ("\n".join(([header] if header else []) + rows) + "\n").encode()
    if draw(st.integers(0, 4)) == 0:
        text, _ = draw(mutated(text))
    return text


def _pose_case(workdir, reader_name, call_for, files, checker=check_poses):
    paths = {k: _write(workdir, k, v) for k, v in files.items()}
    out = run_reader(reader_name, list(paths.values()), lambda: call_for(paths), sum(len(v) for v in files.values()))
    if out is not None:
        checker(out)


calib_text = st.one_of(
    st.just(b"Tr: " + " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]).encode() + b"\n"),
    st.builds(lambda vals: ("Tr: " + " ".join(vals) + "\n").encode(), st.lists(number_text, max_size=14)),
    st.binary(max_size=64))


# ------------------------------------------------------------------ pickles
plain_leaves = st.one_of(
    st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True), st.text(max_size=8),
    st.binary(max_size=8), st.complex_numbers(allow_nan=False, allow_infinity=False),
    st.builds(lambda a: np.asarray(a, np.float32), st.lists(st.floats(width=32), max_size=6)),
    st.builds(lambda a: np.asarray(a, np.int64).reshape(-1, 1), st.lists(st.integers(-2**60, 2**60), max_size=6)),
    st.builds(lambda a: np.array(a, dtype="<U4"), st.lists(st.text(max_size=4), max_size=3)),
    st.builds(lambda n: np.array([np.arange(n), None], dtype=object), st.integers(0, 4)),
    st.sampled_from([np.float32(1.5), np.int16(-3), np.bool_(True), np.datetime64("2021-01-01", "s"),
                     np.dtype(">i4"), np.zeros((2, 3), order="F")]))
plain_data = st.recursive(plain_leaves, lambda kids: st.one_of(
    st.lists(kids, max_size=4), st.tuples(kids, kids), st.dictionaries(st.text(max_size=4), kids, max_size=4),
    st.frozensets(st.integers(0, 9), max_size=3)), max_leaves=12)


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and (
            all(_equal(x, y) for x, y in zip(a.ravel(), b.ravel())) if a.dtype.hasobject
            else a.tobytes() == b.tobytes())
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, float) and a != a:
        return isinstance(b, float) and b != b
    return type(a) is type(b) and a == b


_ALLOWED = (type(None), bool, int, float, complex, str, bytes, bytearray, list, tuple, dict, set, frozenset, slice,
            np.ndarray, np.generic, np.dtype)


def _plain(x, depth=0) -> bool:
    if depth > 200:
        return True
    if not isinstance(x, _ALLOWED):
        return False
    if isinstance(x, dict):
        return all(_plain(k, depth + 1) and _plain(v, depth + 1) for k, v in x.items())
    if isinstance(x, (list, tuple, set, frozenset)):
        return all(_plain(v, depth + 1) for v in x)
    if isinstance(x, np.ndarray) and x.dtype.hasobject:
        return all(_plain(v, depth + 1) for v in x.ravel())
    return True


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo fuzz-escape",))


@st.composite
def pickle_files(draw):
    obj = draw(plain_data)
    proto = draw(st.integers(0, 5))
    if draw(st.integers(0, 9)) == 0:
        obj = [obj, _Evil()]
    data = pickle.dumps(obj, protocol=proto)
    out, kind = draw(mutated(data))
    return out, (obj if kind == "same" and not (isinstance(obj, list) and obj and isinstance(obj[-1], _Evil))
                 else None)


# ------------------------------------------------------------------ BEV occupancy images
def _bev_points(counts: np.ndarray, cap: int) -> np.ndarray:
    """The oracle of read_bev_png: k stacked points per pixel of count k (pixel and voxel loop)."""
    m, g = counts.shape[0] // 2, io.BEV_GRID
    rows = [((m - r + 0.5) * g, (m - c + 0.5) * g, io.BEV_GROUND_Z + (j + 0.5) * g, round(counts[r, c] * 255 / cap) / 255)
            for r in range(counts.shape[0]) for c in range(counts.shape[1]) for j in range(int(counts[r, c]))]
    return np.asarray(rows, np.float64).reshape(-1, 4)


@st.composite
def bev_pngs(draw):
    from PIL import Image

    if draw(st.integers(0, 4)) == 0:
        return b"\x89PNG\r\n\x1a\n" + draw(st.binary(max_size=512)), None
    side = draw(st.sampled_from([1, 3, 4, 7, 15]))
    cap = draw(st.integers(1, 10))
    counts = np.asarray(draw(st.lists(st.integers(0, cap), min_size=side * side, max_size=side * side))).reshape(side, side)
    img = np.round(counts * 255.0 / cap).astype(np.uint8)
    mode = draw(st.sampled_from(["L", "L", "L", "RGB"]))
    buf = _pyio.BytesIO()
    Image.fromarray(np.repeat(img[..., None], 3, 2) if mode == "RGB" else img, mode=mode).save(buf, format="PNG")
    data, kind = draw(mutated(buf.getvalue()))
    # The oracle holds where the image is a valid BEV image whose fullest column is the cap and
    # whose levels pin the cap down: a column of count 1 reads round(255 / cap), which no smaller
    # cap explains (without one, a 0/255 image is cap 1 whatever cap drew it).
    valid = kind == "same" and mode == "L" and side % 2 == 1 and counts.max() == cap and (counts == 1).any()
    return data, (_bev_points(counts, cap) if valid else None)


# ------------------------------------------------------------------ the tests
def _fuzz(n):
    return settings(max_examples=n, derandomize=True, deadline=None, database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture, HealthCheck.filter_too_much])


def _all_cases(n):
    @_fuzz(n)
    @given(case=kitti_bins())
    def kitti(workdir, case):
        _kitti_case(workdir, case)

    @_fuzz(n)
    @given(case=nclt_bins())
    def nclt(workdir, case):
        _nclt_case(workdir, case)

    @_fuzz(n)
    @given(case=pcd_files())
    def pcd(workdir, case):
        _pcd_case(workdir, case)

    @_fuzz(n)
    @given(case=ply_files())
    def ply(workdir, case):
        _ply_case(workdir, case)

    @_fuzz(n)
    @given(case=npy_files())
    def npy(workdir, case):
        _npy_case(workdir, case)

    @_fuzz(n)
    @given(case=alita_files())
    def alita(workdir, case):
        _alita_case(workdir, case)

    @_fuzz(n)
    @given(poses=text_files(12), calib=calib_text)
    def kitti_poses(workdir, poses, calib):
        _pose_case(workdir, "read_kitti_poses", lambda p: io.read_kitti_poses(p["poses.txt"], p["calib.txt"]),
                   {"poses.txt": poses, "calib.txt": calib})

    @_fuzz(n)
    @given(data=text_files(1))
    def kitti_times(workdir, data):
        _pose_case(workdir, "read_kitti_times", lambda p: io.read_kitti_times(p["times.txt"]), {"times.txt": data},
                   checker=lambda t: np.isfinite(t).all())

    @_fuzz(n)
    @given(data=st.one_of(text_files(8, header="timestamp,x,y,z,qx,qy,qz,qw"),
                          text_files(8, header="%time,x,y,z,qx,qy,qz,qw"), text_files(8)))
    def wild_places(workdir, data):
        _pose_case(workdir, "read_wild_places_poses", lambda p: io.read_wild_places_poses(p["poses.csv"])[1],
                   {"poses.csv": data})

    @_fuzz(n)
    @given(data=text_files(13, int_first=True))
    def mulran(workdir, data):
        _pose_case(workdir, "read_mulran_poses", lambda p: io.read_mulran_poses(p["global_pose.csv"])[1],
                   {"global_pose.csv": data})

    @_fuzz(n)
    @given(data=text_files(7, int_first=True))
    def nclt_poses(workdir, data):
        _pose_case(workdir, "read_nclt_poses", lambda p: io.read_nclt_poses(p["groundtruth.csv"])[1],
                   {"groundtruth.csv": data})

    @_fuzz(n)
    @given(case=bev_pngs())
    def bev_png(workdir, case):
        data, expected = case
        p = _write(workdir, "000000.png", data)
        out = run_reader("read_bev_png", p, lambda: io.read_bev_png(p), len(data))
        if out is not None:
            check_points(out, "read_bev_png")
        if expected is not None:
            np.testing.assert_allclose(out, expected, atol=1e-6)

    @_fuzz(n)
    @given(data=text_files(12))
    def bev_poses(workdir, data):
        _pose_case(workdir, "read_bev_poses", lambda p: io.read_bev_poses(p["pose.txt"]), {"pose.txt": data})

    @st.composite
    def lzf_streams(draw):
        if draw(st.booleans()):
            return draw(st.binary(max_size=600)), draw(st.integers(0, 4096)), None
        raw = draw(st.one_of(st.binary(max_size=400), st.builds(lambda b, k: b * k, st.binary(min_size=1, max_size=8),
                                                                 st.integers(1, 300))))
        comp, kind = draw(mutated(lzf_compress(raw)))
        size = len(raw) if draw(st.integers(0, 3)) else draw(st.integers(0, 4096))
        return comp, size, (raw if kind == "same" and size == len(raw) else None)

    @_fuzz(n)
    @given(case=lzf_streams())
    def lzf(workdir, case):
        data, size, raw = case
        p = workdir / "<lzf stream>"

        def call():
            try:
                return io.lzf_decompress(data, size)
            except io.DataFormatError as e:  # the codec names no file; read_pcd prefixes it
                raise io.DataFormatError(f"{p}: {e}") from e

        out = run_reader("lzf_decompress", p, call, len(data) + size)
        assert out is None or len(out) == size
        if raw is not None:
            assert out == raw  # the oracle: the bytes given to the independent encoder

    @_fuzz(n)
    @given(case=pickle_files())
    def pickles(workdir, case):
        data, obj = case
        p = _write(workdir, "data.pickle", data)
        out = run_reader("safe_pickle.load", p, lambda: safe_pickle.load(p), len(data))
        if out is not None:
            assert _plain(out), f"safe_pickle returned a non-plain object: {type(out)}"
        if obj is not None:
            assert _equal(obj, out), (obj, out)

    return [kitti, nclt, pcd, ply, npy, alita, kitti_poses, kitti_times, wild_places, mulran, nclt_poses, lzf,
            pickles, bev_png, bev_poses]


_FAST = _all_cases(FAST_EXAMPLES)
_NAMES = [f.__name__ for f in _FAST]


@pytest.mark.parametrize("case", _FAST, ids=_NAMES)
def test_reader_survives_fuzzing(case, workdir):
    case(workdir)


@pytest.mark.slow
@pytest.mark.parametrize("case", _all_cases(SLOW_EXAMPLES), ids=_NAMES)
def test_reader_survives_long_fuzzing(case, workdir):
    case(workdir)


# ------------------------------------------------------------------ the harness's own controls
def test_harness_catches_an_escaping_exception_and_a_hang(workdir):
    p = _write(workdir, "x.bin", b"")
    with pytest.raises(AssertionError, match="KeyError escaped"):
        run_reader("control", p, lambda: {}["missing"], 0)
    with pytest.raises(pytest.fail.Exception, match="hang"):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(sys.modules[__name__], "TIME_LIMIT_S", 0.2)
            run_reader("control", p, lambda: time.sleep(5), 0)
    with pytest.raises(AssertionError, match="does not name the file"):
        run_reader("control", p, lambda: (_ for _ in ()).throw(io.DataFormatError("somewhere: bad")), 0)
    if _reset_hwm():
        with pytest.raises(AssertionError, match="MiB for a"):
            run_reader("control", p, lambda: np.ones(80 << 20, np.uint8).sum(), 0)
    STATS.pop("control", None)


def test_known_crashers_are_refused(workdir):
    """Inputs the fuzzer's mutations reach, fixed here: an object-array pickle whose shape lies
    (numpy trusts it and crashes the interpreter), bytearray(int), a PCD with a 4 GiB
    binary_compressed size, and an .npy header claiming ten billion rows."""
    a = pickle.dumps(np.array([None, 1], dtype=object), protocol=2)
    i = a.index(b"K\x02\x85")
    lie = a[:i] + b"J" + (10**9).to_bytes(4, "little") + b"\x85" + a[i + 3:]
    for name, data in (("objarray.pickle", lie), ("bytearray.pickle", b"\x80\x02c__builtin__\nbytearray\nJ\x00\x00\x00\x40\x85R.")):
        p = _write(workdir, name, data)
        with pytest.raises(safe_pickle.UnsafePickleError, match=str(p)):
            safe_pickle.load(p)
    head = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 357913941\nHEIGHT 1\n"
            "POINTS 357913941\nDATA binary_compressed\n").encode()
    p = _write(workdir, "big.pcd", head + struct.pack("<II", 2, 357913941 * 12) + b"\x00\x00")
    with pytest.raises(io.DataFormatError, match="cannot come from 2 bytes"):
        io.read_pcd(p)
    buf = _pyio.BytesIO()
    np.save(buf, np.zeros((2, 3), np.float32))
    p = _write(workdir, "big.npy", buf.getvalue().replace(b"(2, 3)", b"(10000000000, 3)"))
    with pytest.raises(io.DataFormatError, match=str(p)):
        io.read_npy_scan(p)
