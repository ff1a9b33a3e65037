"""Readers (and a few writers) of the on-disk scan and pose formats of every benchmark dataset.

Host-side numpy only: no JAX here. Scans come back as ``np.ndarray [n, 4] float32`` (x, y, z in
metres in the sensor frame, intensity) or ``[n, 3]`` where a format has no intensity; poses as
``T_world_sensor [S, 4, 4] float64`` with their timestamps. Every malformed input raises
``DataFormatError`` naming the file, what was expected and what was seen; nothing is silently
guessed: a reader either returns finite points (poses) or raises ``DataFormatError``, whatever
the bytes of the file (``tests/test_io_fuzz.py`` holds them to it), and never allocates much more
than the file's size, whatever its header claims. Non-finite points are dropped or raised on, by
option; dropped points are counted per file (``count_nonfinite``) and each file with some is
logged once as a warning.
"""

from __future__ import annotations

import logging
import os
import pathlib
import re
import threading

import numpy as np

from geoadapt_jax import atomic
from geoadapt_jax.ops.se3 import se3_from_quaternion, se3_from_rpy, se3_invert

__all__ = [
    "DataFormatError",
    "MULRAN_T_BASE_LIDAR",
    "NonfiniteTally",
    "NCLT_T_BODY_VELODYNE",
    "associate_nearest",
    "count_nonfinite",
    "lzf_decompress",
    "nonfinite_dropped_count",
    "BEV_GRID",
    "read_alita_pose",
    "read_bev_png",
    "read_bev_poses",
    "read_kitti_bin",
    "read_kitti_poses",
    "read_kitti_times",
    "read_mulran_bin",
    "read_mulran_poses",
    "read_nclt_bin",
    "read_nclt_poses",
    "read_npy_scan",
    "read_pcd",
    "read_ply",
    "read_scan",
    "read_wild_places_poses",
    "write_kitti_bin",
    "write_kitti_poses",
    "write_kitti_times",
    "write_pcd",
    "write_wild_places_poses",
]

log = logging.getLogger(__name__)

PathLike = str | os.PathLike


class DataFormatError(ValueError):
    """A dataset file is missing, truncated or not in the expected format."""


# --------------------------------------------------------------------------------------------
# Shared helpers

_nonfinite_lock = threading.Lock()
_nonfinite_total = 0
_nonfinite_warned: set[str] = set()
_tallies: list["NonfiniteTally"] = []


class NonfiniteTally:
    """Non-finite points the scan readers dropped while it is started, per file, from any thread.

    ``files``: {path: points dropped from that file} (a file read twice counts once).
    Use as a context manager, or ``start()`` / ``stop()``.
    """

    def __init__(self):
        self.files: dict[str, int] = {}

    def start(self) -> "NonfiniteTally":
        with _nonfinite_lock:
            if self not in _tallies:
                _tallies.append(self)
        return self

    def stop(self) -> None:
        with _nonfinite_lock:
            if self in _tallies:
                _tallies.remove(self)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def summary(self) -> dict:
        """{"files": files with dropped points, "points": points dropped from them}."""
        with _nonfinite_lock:
            return {"files": len(self.files), "points": int(sum(self.files.values()))}

    def largest(self, k: int = 3) -> list[tuple[str, int]]:
        """The k files with the most dropped points, as (path, count)."""
        with _nonfinite_lock:
            return sorted(self.files.items(), key=lambda kv: (-kv[1], kv[0]))[:k]


def count_nonfinite() -> NonfiniteTally:
    """A tally of the non-finite points dropped from here on (``with io.count_nonfinite() as t:``)."""
    return NonfiniteTally()


def nonfinite_dropped_count(reset: bool = False) -> int:
    """Total number of non-finite points dropped by the scan readers in this process so far
    (every read counts, also of a file read before)."""
    global _nonfinite_total
    with _nonfinite_lock:
        total = _nonfinite_total
        if reset:
            _nonfinite_total = 0
    return total


def _existing(path: PathLike, what: str) -> pathlib.Path:
    p = pathlib.Path(path)
    if not p.is_file():
        raise DataFormatError(f"{p}: {what} not found (expected a file at this path)")
    return p


def _finish_scan(points: np.ndarray, path: pathlib.Path, on_nonfinite: str) -> np.ndarray:
    """Drops (or raises on) non-finite rows and rejects empty scans."""
    global _nonfinite_total
    if on_nonfinite not in ("drop", "raise"):
        raise ValueError(f"on_nonfinite must be 'drop' or 'raise', got {on_nonfinite!r}")
    finite = np.isfinite(points).all(axis=1)
    bad = int(points.shape[0] - finite.sum())
    if bad:
        if on_nonfinite == "raise":
            raise DataFormatError(f"{path}: expected finite points, found {bad} non-finite of {points.shape[0]}")
        key = str(path)
        with _nonfinite_lock:
            _nonfinite_total += bad
            first = key not in _nonfinite_warned
            _nonfinite_warned.add(key)
            for t in _tallies:
                t.files[key] = bad
        if first:
            log.warning("%s: dropped %d non-finite points of %d", path, bad, points.shape[0])
        points = points[finite]
    if points.shape[0] == 0:
        raise DataFormatError(f"{path}: expected at least one point, the scan is empty")
    return np.ascontiguousarray(points, dtype=np.float32)


def _text(path: pathlib.Path, what: str) -> str:
    """A text file's content; DataFormatError naming the file when it is not text."""
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise DataFormatError(f"{path}: expected a text file ({what}), saw non-text bytes at offset {e.start}") from None


def _finite_poses(path: pathlib.Path, T: np.ndarray) -> np.ndarray:
    """T [S, 4, 4] itself when every entry is finite (finite but huge inputs can overflow)."""
    bad = np.flatnonzero(~np.isfinite(T.reshape(len(T), -1)).all(axis=1))
    if bad.size:
        raise DataFormatError(f"{path}: pose {int(bad[0]) + 1} (and {bad.size - 1} more) is not finite once "
                              f"composed (values too large?)")
    return T


def _finite_rows(path: pathlib.Path, rows: np.ndarray, what: str) -> None:
    bad = np.flatnonzero(~np.isfinite(rows).all(axis=1))
    if bad.size:
        raise DataFormatError(f"{path}: expected finite numbers ({what}), {bad.size} rows have NaN or inf "
                              f"(first: data row {int(bad[0]) + 1})")


def _f32(values: np.ndarray) -> np.ndarray:
    """float32 copy; values beyond float32's range become inf (then dropped as non-finite points)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.asarray(values).astype(np.float32)


def _check_count(path: pathlib.Path, n: int, expected_count: int | None, what: str) -> None:
    if expected_count is not None and n != int(expected_count):
        raise DataFormatError(f"{path}: expected {expected_count} {what}, found {n}")


def _numeric_rows(path: pathlib.Path, ncols: int, what: str, *, skip_header: bool = False,
                  finite: bool = True) -> np.ndarray:
    """Rows of a comma- or whitespace-separated numeric text file as [S, ncols] float64.

    finite: NaN / inf values are an error (naming the line); False keeps them for the caller.
    """
    rows = []
    for lineno, line in enumerate(_text(path, what).splitlines(), 1):
        line = line.strip()
        if not line or (skip_header and lineno == 1):
            continue
        parts = [s for s in re.split(r"[,\s]+", line) if s]
        if len(parts) != ncols:
            raise DataFormatError(f"{path}:{lineno}: expected {ncols} numbers per line ({what}), saw {len(parts)}")
        try:
            vals = [float(s) for s in parts]
        except ValueError as e:
            raise DataFormatError(f"{path}:{lineno}: expected numbers ({what}), saw {line[:80]!r}") from e
        if finite and not all(np.isfinite(vals)):
            raise DataFormatError(f"{path}:{lineno}: expected finite numbers ({what}), saw {line[:80]!r}")
        rows.append(vals)
    if not rows:
        raise DataFormatError(f"{path}: expected at least one line of {what}, the file is empty")
    return np.asarray(rows, np.float64)


# --------------------------------------------------------------------------------------------
# Binary scans


def _read_records(path: PathLike, dtype: np.dtype, what: str) -> tuple[pathlib.Path, np.ndarray]:
    p = _existing(path, what)
    size = p.stat().st_size
    if size % dtype.itemsize:
        raise DataFormatError(
            f"{p}: expected a whole number of {dtype.itemsize}-byte records ({what}), file has {size} bytes"
        )
    return p, np.fromfile(p, dtype=dtype)


def read_kitti_bin(path: PathLike, *, on_nonfinite: str = "drop") -> np.ndarray:
    """KITTI / MulRan / Wild-Places v3 ``.bin``: float32 records x, y, z, reflectance -> [n, 4] float32."""
    p, raw = _read_records(path, np.dtype(("<f4", (4,))), "KITTI-style float32 x, y, z, intensity scan")
    return _finish_scan(raw.reshape(-1, 4), p, on_nonfinite)


def read_mulran_bin(path: PathLike, *, on_nonfinite: str = "drop") -> np.ndarray:
    """MulRan Ouster ``.bin`` (same layout as KITTI) -> [n, 4] float32."""
    return read_kitti_bin(path, on_nonfinite=on_nonfinite)


_NCLT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])


def read_nclt_bin(path: PathLike, *, on_nonfinite: str = "drop") -> np.ndarray:
    """NCLT ``velodyne_sync`` ``.bin``: 8-byte ``<HHHBB`` records -> [n, 4] float32.

    x, y, z in metres (raw * 0.005 - 100, Velodyne frame); intensity 0..255 as float; the laser
    id byte is discarded.
    """
    p, raw = _read_records(path, _NCLT_DTYPE, "NCLT <HHHBB x, y, z, intensity, laser")
    out = np.empty((raw.shape[0], 4), np.float32)
    for c, name in enumerate("xyz"):
        out[:, c] = raw[name].astype(np.float32) * np.float32(0.005) - np.float32(100.0)
    out[:, 3] = raw["i"]
    return _finish_scan(out, p, on_nonfinite)


def write_kitti_bin(path: PathLike, points: np.ndarray) -> None:
    """Writes [n, 4] (or [n, 3], intensity 0) points as KITTI float32 records."""
    pts = np.asarray(points, np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"write_kitti_bin: points must be [n, 3] or [n, 4], got shape {pts.shape}")
    if pts.shape[1] == 3:
        pts = np.concatenate([pts, np.zeros((pts.shape[0], 1), np.float32)], axis=1)
    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic.write_bytes(path, pts.astype("<f4").tobytes())


# --------------------------------------------------------------------------------------------
# PCD


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompresses an LZF stream (the codec of PCD ``binary_compressed``).

    Control byte c < 32: a literal run of c + 1 bytes follows. Otherwise a back reference of
    length (c >> 5) + 2 (7 means "plus the next byte") at distance ((c & 31) << 8 | next) + 1.
    Runs are copied as slices; an overlapping reference is a repeated pattern, built by tiling.
    """
    out = bytearray(expected_size)
    n = len(data)
    ip = op = 0
    try:
        while ip < n:
            ctrl = data[ip]
            ip += 1
            if ctrl < 32:
                length = ctrl + 1
                if ip + length > n or op + length > expected_size:
                    raise DataFormatError(f"literal run of {length} bytes overruns the stream at byte {ip}")
                out[op : op + length] = data[ip : ip + length]
                ip += length
                op += length
                continue
            length = ctrl >> 5
            if length == 7:
                length += data[ip]
                ip += 1
            ref = op - ((ctrl & 0x1F) << 8) - data[ip] - 1
            ip += 1
            length += 2
            if ref < 0 or op + length > expected_size:
                raise DataFormatError(f"back reference (distance {op - ref}, length {length}) out of range at byte {ip}")
            if ref + length <= op:
                out[op : op + length] = out[ref : ref + length]
            else:
                pattern = bytes(out[ref:op])
                out[op : op + length] = (pattern * (length // len(pattern) + 1))[:length]
            op += length
    except IndexError as e:
        raise DataFormatError(f"LZF stream truncated at byte {ip} of {n}") from e
    if op != expected_size:
        raise DataFormatError(f"LZF stream decodes to {op} bytes, header says {expected_size}")
    return bytes(out)


LZF_MAX_RATIO = 88  # the most bytes one LZF input byte can decode to (a 3-byte reference of 264)

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}  # fmt: skip


def _parse_pcd_header(p: pathlib.Path, buf: bytes) -> tuple[dict, int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = buf.find(b"\n", pos)
        if end < 0:
            raise DataFormatError(f"{p}: PCD header ends before a DATA line (saw keys {sorted(header)})")
        try:
            line = buf[pos:end].decode("ascii").strip()
        except UnicodeDecodeError as e:
            raise DataFormatError(f"{p}: expected an ASCII PCD header, saw binary bytes at offset {pos}") from e
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    for req in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if req not in header:
            raise DataFormatError(f"{p}: PCD header lacks {req} (saw {sorted(header)})")
    return header, pos


def read_pcd(path: PathLike, *, on_nonfinite: str = "drop") -> np.ndarray:
    """PCD v0.7 (``ascii``, ``binary``, ``binary_compressed``) -> [n, 3] or [n, 4] float32.

    Returns x, y, z, plus ``intensity`` as a 4th column when the file has that field; other
    fields (rgb, normals, ...) are ignored.
    """
    p = _existing(path, "PCD point cloud")
    buf = p.read_bytes()
    header, offset = _parse_pcd_header(p, buf)
    fields, sizes, types = header["FIELDS"], header["SIZE"], header["TYPE"]
    counts = header.get("COUNT", ["1"] * len(fields))
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise DataFormatError(
            f"{p}: PCD FIELDS/SIZE/TYPE/COUNT lengths differ: {len(fields)}/{len(sizes)}/{len(types)}/{len(counts)}"
        )
    try:
        sizes_i, counts_i = [int(s) for s in sizes], [int(c) for c in counts]
        dtypes = [np.dtype("<" + _PCD_TYPES[(t.upper(), s)]) for t, s in zip(types, sizes_i)]
        if "POINTS" in header:
            n = int(header["POINTS"][0])
        else:
            n = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (KeyError, ValueError, IndexError) as e:
        raise DataFormatError(f"{p}: bad PCD header values (SIZE {sizes}, TYPE {types}, COUNT {counts}): {e}") from e
    if n < 0 or any(c < 1 for c in counts_i):
        raise DataFormatError(f"{p}: expected a point count >= 0 and field COUNTs >= 1, saw {n} points, COUNT {counts}")
    missing = [f for f in "xyz" if f not in fields]
    if missing:
        raise DataFormatError(f"{p}: expected PCD fields x, y, z, saw {fields}")
    want = ["x", "y", "z"] + (["intensity"] if "intensity" in fields else [])
    # Unique names so repeated padding fields ("_") still form a valid structured dtype.
    names = [f"{f}__{i}" for i, f in enumerate(fields)]
    col = {f: names[fields.index(f)] for f in want}  # the first field of each name
    # A record larger than the whole file cannot describe it (and would not fit a dtype).
    point_bytes = sum(dt.itemsize * c for dt, c in zip(dtypes, counts_i))
    if point_bytes > max(len(buf), 1) * 8:
        raise DataFormatError(f"{p}: PCD header describes {point_bytes}-byte points, the whole file has {len(buf)} bytes")
    try:
        rec = np.dtype([(nm, dt, (c,)) if c > 1 else (nm, dt) for nm, dt, c in zip(names, dtypes, counts_i)])
    except ValueError as e:
        raise DataFormatError(f"{p}: PCD fields {fields} with COUNT {counts} do not form a point record: {e}") from e
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    body = buf[offset:]
    if mode == "ascii":
        try:
            vals = np.array(body.decode("ascii").split(), dtype=np.float64)
        except ValueError as e:
            raise DataFormatError(f"{p}: PCD ascii data is not numeric: {e}") from e
        width = sum(counts_i)
        if vals.size != n * width:
            raise DataFormatError(f"{p}: expected {n} points x {width} values of ascii data, saw {vals.size} values")
        vals = vals.reshape(n, width)
        starts = np.cumsum([0] + counts_i)
        out = np.stack([vals[:, starts[fields.index(f)]] for f in want], axis=1)
    elif mode == "binary":
        if len(body) < n * rec.itemsize:
            raise DataFormatError(f"{p}: expected {n * rec.itemsize} bytes of binary PCD data, saw {len(body)}")
        arr = np.frombuffer(body, dtype=rec, count=n)
        # A field with COUNT > 1 contributes its first element.
        out = np.stack([arr[col[f]] if arr[col[f]].ndim == 1 else arr[col[f]][:, 0] for f in want], axis=1)
    elif mode == "binary_compressed":
        if len(body) < 8:
            raise DataFormatError(f"{p}: binary_compressed PCD lacks its 8-byte size header")
        csize, usize = (int(v) for v in np.frombuffer(body[:8], "<u4"))
        if len(body) < 8 + csize:
            raise DataFormatError(f"{p}: expected {csize} bytes of compressed PCD data, saw {len(body) - 8}")
        if usize != n * rec.itemsize:
            raise DataFormatError(f"{p}: uncompressed size {usize} != {n} points x {rec.itemsize} bytes")
        if usize > LZF_MAX_RATIO * csize:
            # LZF expands 3 bytes into at most 264: the header lies (checked before allocating).
            raise DataFormatError(f"{p}: uncompressed size {usize} cannot come from {csize} bytes of LZF data "
                                  f"(at most {LZF_MAX_RATIO}x)")
        try:
            raw = lzf_decompress(body[8 : 8 + csize], usize)
        except DataFormatError as e:
            raise DataFormatError(f"{p}: bad binary_compressed data: {e}") from e
        # binary_compressed stores each field as one contiguous column (all points, then the next).
        cols, start = {}, 0
        for nm, dt, c in zip(names, dtypes, counts_i):
            nbytes = n * dt.itemsize * c
            cols[nm] = np.frombuffer(raw, dtype=dt, count=n * c, offset=start).reshape(n, c)[:, 0]
            start += nbytes
        out = np.stack([cols[col[f]] for f in want], axis=1)
    else:
        raise DataFormatError(f"{p}: expected DATA ascii, binary or binary_compressed, saw {header['DATA']}")
    return _finish_scan(_f32(out), p, on_nonfinite)


def write_pcd(path: PathLike, points: np.ndarray, binary: bool = True) -> None:
    """Writes [n, 3] (x y z) or [n, 4] (x y z intensity) float32 points as PCD v0.7 ascii/binary."""
    pts = np.asarray(points, np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"write_pcd: points must be [n, 3] or [n, 4], got shape {pts.shape}")
    names = ["x", "y", "z", "intensity"][: pts.shape[1]]
    k, n = len(names), pts.shape[0]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(names)}\nSIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\n"
        f"COUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    )
    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic.open_for_write(path, "wb") as f:
        f.write(header.encode("ascii"))
        if binary:
            f.write(pts.astype("<f4").tobytes())
        else:
            np.savetxt(f, pts, fmt="%.8g")


# --------------------------------------------------------------------------------------------
# PLY, NPY and dispatch

_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
              "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
              "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}  # fmt: skip


def read_ply(path: PathLike, *, on_nonfinite: str = "drop") -> np.ndarray:
    """PLY (ascii / binary little or big endian) vertices -> [n, 3] or [n, 4] float32.

    The vertex element must come first and have scalar properties x, y, z (and optionally
    intensity, returned as a 4th column).
    """
    p = _existing(path, "PLY point cloud")
    buf = p.read_bytes()
    if not buf.startswith(b"ply"):
        raise DataFormatError(f"{p}: expected a PLY file starting with 'ply', saw {buf[:8]!r}")
    end = buf.find(b"end_header")
    newline = buf.find(b"\n", end) if end >= 0 else -1
    if end < 0 or newline < 0:
        raise DataFormatError(f"{p}: PLY header has no end_header line")
    lines = buf[:end].decode("ascii", "replace").splitlines()
    body = buf[newline + 1 :]
    fmt, n, props, element = None, None, [], None
    for lineno, line in enumerate(lines[1:], 2):
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            fmt = parts[1] if len(parts) > 1 else ""
        elif parts[0] == "element":
            if element == "vertex":
                break  # later elements follow the vertex block; not needed
            element = parts[1] if len(parts) > 1 else ""
            if element != "vertex":
                raise DataFormatError(f"{p}: expected the vertex element first, saw element {element!r}")
            try:
                n = int(parts[2])
            except (IndexError, ValueError):
                n = -1
            if n < 0:
                raise DataFormatError(f"{p}:{lineno}: expected 'element vertex COUNT' with COUNT >= 0, saw {line[:80]!r}")
        elif parts[0] == "property" and element == "vertex":
            if len(parts) != 3 or parts[1] not in _PLY_TYPES:
                raise DataFormatError(f"{p}: unsupported vertex property {' '.join(parts[1:])[:80]!r} (expected a "
                                      f"scalar type of {sorted(_PLY_TYPES)} and a name)")
            if parts[2] in [nm for nm, _ in props]:
                raise DataFormatError(f"{p}: vertex property {parts[2]!r} is declared twice")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    names = [nm for nm, _ in props]
    if n is None or not {"x", "y", "z"} <= set(names):
        raise DataFormatError(f"{p}: expected a vertex element with x, y, z, saw properties {names}")
    want = ["x", "y", "z"] + (["intensity"] if "intensity" in names else [])
    if fmt == "ascii":
        try:
            vals = np.array(body.decode("ascii").split()[: n * len(props)], dtype=np.float64)
        except ValueError as e:  # non-ASCII bytes or a token that is not a number
            raise DataFormatError(f"{p}: expected ascii numbers in the vertex data: {str(e)[:120]}") from None
        if vals.size != n * len(props):
            raise DataFormatError(f"{p}: expected {n} vertices x {len(props)} values, saw {vals.size} values")
        vals = vals.reshape(n, len(props))
        out = np.stack([vals[:, names.index(f)] for f in want], axis=1)
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        rec = np.dtype([(nm, order + dt) for nm, dt in props])
        if len(body) < n * rec.itemsize:
            raise DataFormatError(f"{p}: expected {n * rec.itemsize} bytes of vertex data, saw {len(body)}")
        arr = np.frombuffer(body, dtype=rec, count=n)
        out = np.stack([arr[f] for f in want], axis=1)
    else:
        raise DataFormatError(f"{p}: expected PLY format ascii or binary_*_endian, saw {fmt!r}")
    return _finish_scan(_f32(out), p, on_nonfinite)


_NPY_MAGIC = b"\x93NUMPY"


def _load_npy(p: pathlib.Path, what: str) -> np.ndarray:
    """A plain numeric .npy array, read only after its header was checked against the file's size
    (a header claiming more data than the file holds, or objects, is a DataFormatError)."""
    with open(p, "rb") as f:
        head = f.read(len(_NPY_MAGIC))
    if head != _NPY_MAGIC:
        raise DataFormatError(f"{p}: expected a .npy file ({what}), it does not start with the .npy magic bytes")
    try:
        # Memory-mapping reads the header and checks that the data it describes is in the file.
        mm = np.load(p, mmap_mode="r", allow_pickle=False)
        if not isinstance(mm, np.ndarray):
            raise ValueError(f"loaded a {type(mm).__name__}")
        if mm.dtype.kind not in "biuf" or mm.dtype.fields is not None:
            raise ValueError(f"dtype {mm.dtype} is not a plain number type")
        arr = np.array(mm)
        del mm
    except Exception as e:  # numpy's header parser raises ValueError, SyntaxError, tokenize errors, ...
        raise DataFormatError(f"{p}: expected a plain numeric .npy array ({what}), could not read it "
                              f"({type(e).__name__}: {str(e)[:200]})") from None
    return arr


def read_npy_scan(path: PathLike, *, on_nonfinite: str = "drop") -> np.ndarray:
    """``.npy`` array [n, >= 3] -> [n, 3] or [n, 4] float32 (x, y, z, and column 3 if present)."""
    p = _existing(path, "NPY point cloud")
    arr = _load_npy(p, "[n, 3+] points")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise DataFormatError(f"{p}: expected an [n, 3+] point array, saw shape {arr.shape}")
    return _finish_scan(_f32(arr[:, :4]), p, on_nonfinite)


def read_scan(path: PathLike, *, bin_format: str = "kitti", on_nonfinite: str = "drop") -> np.ndarray:
    """Any supported scan file -> [n, 4] float32 (x, y, z, intensity; 0 where a format has none).

    Dispatches on the suffix: ``.bin`` (``bin_format`` 'kitti' for float32 x4 records as in
    KITTI/MulRan/Wild-Places v3, or 'nclt'), ``.pcd``, ``.ply``, ``.npy``.
    """
    suffix = pathlib.Path(path).suffix.lower()
    if suffix == ".bin":
        readers = {"kitti": read_kitti_bin, "mulran": read_mulran_bin, "nclt": read_nclt_bin}
        if bin_format not in readers:
            raise ValueError(f"read_scan: bin_format must be one of {sorted(readers)}, got {bin_format!r}")
        pts = readers[bin_format](path, on_nonfinite=on_nonfinite)
    elif suffix in (".pcd", ".ply", ".npy"):
        pts = {".pcd": read_pcd, ".ply": read_ply, ".npy": read_npy_scan}[suffix](path, on_nonfinite=on_nonfinite)
    else:
        raise DataFormatError(f"{path}: expected a scan with suffix .bin, .pcd, .ply or .npy, saw {suffix!r}")
    if pts.shape[1] == 3:
        pts = np.concatenate([pts, np.zeros((pts.shape[0], 1), np.float32)], axis=1)
    return pts


# --------------------------------------------------------------------------------------------
# Poses


def _rows_to_T(rows12: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (rows12.shape[0], 1, 1))
    T[:, :3, :] = rows12.reshape(-1, 3, 4)
    return T


def _read_kitti_tr(calib_path: PathLike) -> np.ndarray:
    p = _existing(calib_path, "KITTI calib.txt")
    for line in _text(p, "KITTI calibration").splitlines():
        if line.startswith("Tr:"):
            try:
                vals = np.array([float(v) for v in line[3:].split()], np.float64)
            except ValueError as e:
                raise DataFormatError(f"{p}: expected 12 numbers on the Tr: line, saw {line[:80]!r}") from e
            if vals.size != 12 or not np.isfinite(vals).all():
                raise DataFormatError(f"{p}: expected 12 finite numbers on the Tr: line, saw {vals.size}: {line[:80]!r}")
            T = _rows_to_T(vals[None])[0]
            if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4):
                raise DataFormatError(f"{p}: the Tr: rotation is not orthonormal")
            return T
    raise DataFormatError(f"{p}: expected a 'Tr:' line (velodyne -> cam0) in the calibration file, found none")


def read_kitti_poses(poses_path: PathLike, calib_path: PathLike, *, expected_count: int | None = None) -> np.ndarray:
    """KITTI ``poses.txt`` + ``calib.txt`` -> T_world_velo [S, 4, 4] float64.

    Each line of ``poses.txt`` is the row-major 3x4 pose of cam0 in the first cam0 frame;
    ``T_world_velo = T_world_cam0 @ Tr``, with ``Tr`` (velodyne -> cam0) from the ``Tr:`` line.
    """
    p = _existing(poses_path, "KITTI poses.txt")
    tr = _read_kitti_tr(calib_path)
    rows = _numeric_rows(p, 12, "row-major 3x4 cam0 pose")
    _check_count(p, rows.shape[0], expected_count, "poses (one per scan)")
    return _finite_poses(p, _rows_to_T(rows) @ tr)


def read_kitti_times(path: PathLike, *, expected_count: int | None = None) -> np.ndarray:
    """KITTI ``times.txt`` (one time in seconds a line) -> [S] float64."""
    p = _existing(path, "KITTI times.txt")
    t = _numeric_rows(p, 1, "time in seconds")[:, 0]
    _check_count(p, t.shape[0], expected_count, "timestamps (one per scan)")
    return t


def write_kitti_poses(poses_path: PathLike, calib_path: PathLike, poses: np.ndarray, tr: np.ndarray | None = None) -> None:
    """Writes T_world_velo [S, 4, 4] as KITTI cam0 poses (``T_world_velo @ inv(Tr)``) plus a calib.txt
    whose ``Tr:`` line is ``tr`` (identity if None), so ``read_kitti_poses`` returns ``poses``."""
    poses = np.asarray(poses, np.float64)
    tr = np.eye(4) if tr is None else np.asarray(tr, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or tr.shape != (4, 4):
        raise ValueError(f"write_kitti_poses: expected poses [S, 4, 4] and tr [4, 4], got {poses.shape} and {tr.shape}")
    cam = poses @ se3_invert(tr)
    for fp in (poses_path, calib_path):
        pathlib.Path(fp).parent.mkdir(parents=True, exist_ok=True)
    with atomic.open_for_write(poses_path, "w") as f:
        np.savetxt(f, cam[:, :3, :].reshape(-1, 12), fmt="%.12e")
    with atomic.open_for_write(calib_path, "w") as f:
        f.write("Tr: " + " ".join(f"{v:.12e}" for v in tr[:3, :].ravel()) + "\n")


def write_kitti_times(path: PathLike, times: np.ndarray) -> None:
    """Writes [S] times in seconds, one a line."""
    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic.open_for_write(path, "w") as f:
        np.savetxt(f, np.asarray(times, np.float64).reshape(-1), fmt="%.6e")


# Base -> Ouster extrinsic of the MulRan platform (about Rz(180 deg) and the lever arm in metres).
MULRAN_T_BASE_LIDAR = se3_from_rpy(0.0, 0.0, np.pi, np.array([1.7042, -0.0210, 1.8047]))


def read_mulran_poses(
    csv_path: PathLike, *, expected_count: int | None = None, to_lidar: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """MulRan ``global_pose.csv`` (no header; ts_ns, then row-major 3x4 [R|t]) ->
    (ts_ns [S] int64, T_world_base [S, 4, 4] float64).

    ``to_lidar=True`` returns T_world_lidar = T_world_base @ ``MULRAN_T_BASE_LIDAR`` instead.
    Timestamps are parsed as integers: nanoseconds since the epoch exceed float64 precision.
    """
    p = _existing(csv_path, "MulRan global_pose.csv")
    ts, rows = [], []
    for lineno, line in enumerate(_text(p, "MulRan poses").splitlines(), 1):
        parts = [s for s in re.split(r"[,\s]+", line.strip()) if s]
        if not parts:
            continue
        if len(parts) != 13:
            raise DataFormatError(f"{p}:{lineno}: expected 13 columns (ts_ns + 3x4 pose), saw {len(parts)}")
        try:
            t = int(parts[0])
            vals = [float(v) for v in parts[1:]]
        except ValueError as e:
            raise DataFormatError(f"{p}:{lineno}: expected an integer ts_ns and 12 numbers, saw {line[:80]!r}") from e
        if not -(2**63) <= t < 2**63 or not all(np.isfinite(vals)):
            raise DataFormatError(f"{p}:{lineno}: expected an int64 ts_ns and 12 finite numbers, saw {line[:80]!r}")
        ts.append(t)
        rows.append(vals)
    if not ts:
        raise DataFormatError(f"{p}: expected at least one pose line, the file is empty")
    _check_count(p, len(ts), expected_count, "poses")
    T = _rows_to_T(np.asarray(rows, np.float64))
    if to_lidar:
        T = T @ MULRAN_T_BASE_LIDAR
    return np.asarray(ts, np.int64), _finite_poses(p, T)


def associate_nearest(scan_ts: np.ndarray, pose_ts: np.ndarray, max_dt) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-timestamp association of scans to poses.

    Args:
      scan_ts: [n] timestamps of the scans.
      pose_ts: [S] timestamps of the poses (any order), same unit as ``scan_ts``.
      max_dt: largest accepted |scan_ts - pose_ts|, same unit.

    Returns:
      idx: [n] int64 index into ``pose_ts`` of the nearest pose.
      ok: [n] bool, False where the nearest pose is more than ``max_dt`` away.
    """
    scan_ts, pose_ts = np.asarray(scan_ts), np.asarray(pose_ts)
    if pose_ts.size == 0:
        raise ValueError("associate_nearest: pose_ts is empty")
    order = np.argsort(pose_ts, kind="stable")
    sorted_ts = pose_ts[order]
    right = np.clip(np.searchsorted(sorted_ts, scan_ts), 0, len(sorted_ts) - 1)
    left = np.clip(right - 1, 0, len(sorted_ts) - 1)
    # Differences in the input dtype (int64 ns stay exact), compared as absolute values.
    d_left = np.abs(scan_ts - sorted_ts[left])
    d_right = np.abs(sorted_ts[right] - scan_ts)
    pick = np.where(d_left <= d_right, left, right)
    dt = np.minimum(d_left, d_right)
    return order[pick].astype(np.int64), dt <= max_dt


_TIME_NAMES = ("timestamp", "%time", "time", "#timestamp", "# timestamp")


def read_wild_places_poses(csv_path: PathLike, *, expected_count: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Wild-Places poses -> (timestamps [S] float64 seconds, T_world_sensor [S, 4, 4] float64).

    v2 ``poses_aligned.csv`` (header ``timestamp,x,y,z,qx,qy,qz,qw``) and v3 ``submap_poses.csv``
    (header ``%time,x,y,z,qx,qy,qz,qw``); a header row is detected and its names locate the
    columns; without a header the column order above is assumed. Quaternions are scalar-last.
    """
    p = _existing(csv_path, "Wild-Places pose CSV")
    lines = _text(p, "Wild-Places poses").splitlines()
    first = lines[0].strip() if lines else ""
    cols = [c.strip().lower() for c in first.split(",")]
    has_header = bool(cols) and not re.match(r"^[-+0-9.eE]+$", cols[0] or "x")
    names = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
    if has_header:
        lookup = {("t" if c in _TIME_NAMES else c): i for i, c in enumerate(cols)}
        missing = [nm for nm in names if nm not in lookup]
        if missing:
            raise DataFormatError(f"{p}: expected header columns timestamp|%time,x,y,z,qx,qy,qz,qw, saw {first!r}")
        pick = [lookup[nm] for nm in names]
        rows = _numeric_rows(p, len(cols), "Wild-Places pose", skip_header=True)[:, pick]
    else:
        rows = _numeric_rows(p, 8, "timestamp,x,y,z,qx,qy,qz,qw")
    _check_count(p, rows.shape[0], expected_count, "poses")
    if not np.isfinite(rows).all():
        raise DataFormatError(f"{p}: expected finite pose values, found non-finite rows")
    with np.errstate(over="ignore"):
        qn = np.linalg.norm(rows[:, 4:8], axis=1)
    bad = np.flatnonzero(~np.isfinite(qn) | (qn < 1e-9))
    if bad.size:
        raise DataFormatError(f"{p}: expected unit quaternions (qx, qy, qz, qw), data row {int(bad[0]) + 1} has one of "
                              f"length {qn[bad[0]]:.3g}")
    return rows[:, 0].copy(), _finite_poses(p, se3_from_quaternion(rows[:, 4:8] / qn[:, None], rows[:, 1:4]))


def write_wild_places_poses(csv_path: PathLike, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """Writes a v2 ``poses_aligned.csv`` (timestamp,x,y,z,qx,qy,qz,qw) from T_world_sensor [S, 4, 4]."""
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses, np.float64)
    ts = np.asarray(timestamps, np.float64).reshape(-1)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] != ts.shape[0]:
        raise ValueError(f"write_wild_places_poses: expected poses [S, 4, 4] with S = {ts.shape[0]}, got {poses.shape}")
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    table = np.concatenate([ts[:, None], poses[:, :3, 3], q], axis=1)
    pathlib.Path(csv_path).parent.mkdir(parents=True, exist_ok=True)
    with atomic.open_for_write(csv_path, "w") as f:
        f.write("timestamp,x,y,z,qx,qy,qz,qw\n")
        for r in table:
            f.write(f"{r[0]:.6f}," + ",".join(f"{v:.10g}" for v in r[1:]) + "\n")


# Body -> Velodyne extrinsic of the NCLT Segway, as published with the dataset (x_body_velodyne):
# t = (0.002, -0.004, -0.957) m (the Velodyne sits about 0.96 m above the body origin; z is down),
# roll 0.807, pitch 0.166, yaw -90.703 degrees, R = Rz(yaw) Ry(pitch) Rx(roll). Points in the
# Velodyne frame map into the body frame with it: T_world_velodyne = T_world_body @ this.
NCLT_T_BODY_VELODYNE = se3_from_rpy(np.deg2rad(0.807), np.deg2rad(0.166), np.deg2rad(-90.703), np.array([0.002, -0.004, -0.957]))


def read_nclt_poses(csv_path: PathLike, *, expected_count: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """NCLT ``groundtruth_<date>.csv`` (no header: utime, x, y, z, roll, pitch, heading) ->
    (utime [S] int64 microseconds, T_world_body [S, 4, 4] float64).

    The world frame is NCLT's local NED frame (x north, y east, z down), the pose that of the
    Segway body; R = Rz(heading) Ry(pitch) Rx(roll). Rows with non-finite values (the files
    start with some) are dropped with a warning; ``expected_count`` applies to the rows kept.
    The Velodyne's pose is ``T_world_body @ NCLT_T_BODY_VELODYNE`` (what ``load_nclt`` returns).
    """
    p = _existing(csv_path, "NCLT ground-truth CSV")
    rows = _numeric_rows(p, 7, "utime,x,y,z,roll,pitch,heading", finite=False)
    finite = np.isfinite(rows).all(axis=1)
    if not finite.all():
        log.warning("%s: dropped %d ground-truth rows with non-finite values", p, int((~finite).sum()))
        rows = rows[finite]
    if rows.shape[0] == 0:
        raise DataFormatError(f"{p}: expected finite ground-truth rows, every row has non-finite values")
    _check_count(p, rows.shape[0], expected_count, "poses")
    # utime (~1.3e15 us) is exactly representable in float64 (< 2**53).
    u = rows[:, 0]
    bad = np.flatnonzero((np.abs(u) >= 2.0**53) | (u != np.round(u)))
    if bad.size:
        raise DataFormatError(f"{p}: expected integer utime microseconds below 2^53, kept row {int(bad[0]) + 1} has "
                              f"{u[bad[0]]!r}")
    return u.astype(np.int64), _finite_poses(p, se3_from_rpy(rows[:, 4], rows[:, 5], rows[:, 6], rows[:, 1:4]))


def read_alita_pose(npy_path: PathLike) -> tuple[np.ndarray, float]:
    """ALITA per-scan pose ``.npy`` (x, y, z, roll, pitch, yaw [scipy 'xyz', radians], timestamp)
    -> (T_world_sensor [4, 4] float64, timestamp)."""
    p = _existing(npy_path, "ALITA pose .npy")
    v = _load_npy(p, "7 pose values").astype(np.float64).reshape(-1)
    if v.size != 7 or not np.isfinite(v).all():
        raise DataFormatError(f"{p}: expected 7 finite values (x, y, z, roll, pitch, yaw, timestamp), saw {v.size}: {v[:8]}")
    return se3_from_rpy(v[3], v[4], v[5], v[:3]), float(v[6])


# --------------------------------------------------------------------------------------------
# Bird's-eye-view occupancy images (BEVPlace's KITTI BEV images)

BEV_GRID = 0.4  # metres: the pixel pitch and the voxel height of a BEV occupancy image
BEV_SIZE = 151  # pixels a side; the sensor sits at the centre pixel (75, 75)
BEV_GROUND_Z = -1.73  # metres: the ground under a KITTI HDL-64E in its velodyne frame (mounted 1.73 m up)
BEV_MAX_COUNT = 10  # the generator caps a column at 10 occupied voxels
_BEV_MAX_PIXELS = 4096 * 4096


def _bev_cap(path: pathlib.Path, levels: np.ndarray) -> int:
    """The count cap c of an image: every level v is round(k * 255 / c) for an integer k <= c.

    The generator scales each image so that its fullest column reads 255; the smallest c that
    explains every level is the image's fullest count (10 for almost every KITTI image).
    """
    v = levels.astype(np.float64)
    for c in range(1, BEV_MAX_COUNT + 1):
        k = np.round(v * c / 255.0)
        if np.all(np.abs(k * 255.0 / c - v) <= 0.51):
            return c
    raise DataFormatError(
        f"{path}: expected a BEV occupancy image whose grey levels are multiples of 255 / c for a count cap c of "
        f"1..{BEV_MAX_COUNT}, saw levels {levels[:12].tolist()}{' ...' if levels.size > 12 else ''}"
    )


def read_bev_png(path: PathLike, *, ground_z: float = BEV_GROUND_Z, grid: float = BEV_GRID) -> np.ndarray:
    """A BEV occupancy image (BEVPlace's KITTI format) -> a 2.5D cloud [n, 4] float32.

    The image (8-bit grey, square, odd side S, sensor at the centre pixel m = S // 2) counts the
    occupied ``grid``-metre voxels of each ``grid`` x ``grid`` column of one scan, scaled so that
    the fullest column reads 255. Pixel (row r, column c) is the column at
        x = (m - r + 0.5) * grid   (up in the image is forward, +x)
        y = (m - c + 0.5) * grid   (left is +y)
    in the velodyne frame. A column of count k becomes k points at z = ground_z + (j + 0.5) * grid,
    j = 0..k-1 (the voxels stacked upward from the ground: heights are not in the image, only how
    many voxels a column holds). The count is recovered from the grey level v as
    k = round(v * cap / 255), with ``cap`` the smallest count cap (1..10) that explains every level
    of the image (see ``_bev_cap``). The fourth column is v / 255 (a normalised occupancy, in
    place of an intensity; the models ignore it).

    Errors (DataFormatError, naming the file): not a PNG, not 8-bit greyscale, not square with an
    odd side, grey levels that are no image's counts, or no occupied column.
    """
    p = _existing(path, "BEV occupancy PNG")
    with open(p, "rb") as f:
        head = f.read(8)
    if head != b"\x89PNG\r\n\x1a\n":
        raise DataFormatError(f"{p}: expected a PNG file (signature 89 50 4E 47 0D 0A 1A 0A), saw {head.hex(' ')}")
    from PIL import Image  # pillow: matplotlib's own image dependency

    try:
        with Image.open(p) as im:
            mode, size = im.mode, im.size
            if size[0] * size[1] > _BEV_MAX_PIXELS:
                raise DataFormatError(f"{p}: expected a BEV image of at most {_BEV_MAX_PIXELS} pixels, the header says {size}")
            if mode != "L":
                raise DataFormatError(f"{p}: expected an 8-bit greyscale PNG (mode 'L'), saw mode {mode!r}")
            img = np.asarray(im, dtype=np.uint8)
    except DataFormatError:
        raise
    except Exception as e:  # truncated / corrupt PNG: PIL raises OSError, SyntaxError, ValueError, zlib.error ...
        raise DataFormatError(f"{p}: damaged or truncated PNG ({type(e).__name__}: {e})") from None
    if img.ndim != 2 or img.shape[0] != img.shape[1] or img.shape[0] % 2 == 0:
        raise DataFormatError(f"{p}: expected a square image with an odd side (sensor at the centre pixel), saw {img.shape}")
    rows, cols = np.nonzero(img)
    if rows.size == 0:
        raise DataFormatError(f"{p}: expected at least one occupied column, the image is all zero")
    v = img[rows, cols]
    cap = _bev_cap(p, np.unique(v))
    count = np.maximum(np.round(v.astype(np.float64) * cap / 255.0).astype(np.int64), 1)
    m = img.shape[0] // 2
    x = (m - rows + 0.5) * grid
    y = (m - cols + 0.5) * grid
    rep = np.repeat(np.arange(count.size), count)
    level = np.arange(rep.size) - np.repeat(np.cumsum(count) - count, count)
    out = np.empty((rep.size, 4), np.float32)
    out[:, 0] = x[rep]
    out[:, 1] = y[rep]
    out[:, 2] = ground_z + (level + 0.5) * grid
    out[:, 3] = v[rep] / 255.0
    return out


def read_bev_poses(path: PathLike, *, expected_count: int | None = None) -> np.ndarray:
    """BEVPlace's ``pose.txt`` (12 floats a line, row-major 3x4 T_world_velo) -> [S, 4, 4] float64.

    Unlike KITTI's poses.txt these are the velodyne's poses (x forward), not cam0's.
    """
    p = _existing(path, "BEV pose.txt")
    rows = _numeric_rows(p, 12, "row-major 3x4 velodyne pose")
    _check_count(p, rows.shape[0], expected_count, "poses (one per image)")
    T = _finite_poses(p, _rows_to_T(rows))
    R = T[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(err > 1e-3)
    if bad.size:
        raise DataFormatError(f"{p}: expected rotations (orthonormal 3x3 blocks), row {int(bad[0]) + 1} is off by {err[bad[0]]:.2g}")
    return T
