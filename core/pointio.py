"""Point-cloud files: PLY (ascii and binary) read and write; PCL's PCD read.

Points are (N, 3) float64 in metres (or reconstruction units before scale is known);
colours are (N, 3) uint8 or None.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .errors import PointCloudError

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def write_ply(path, points_xyz: np.ndarray, points_rgb: np.ndarray | None = None,
              extra: dict[str, np.ndarray] | None = None) -> None:
    """Write a binary little-endian PLY atomically (x, y, z as double; optional colour and scalars)."""
    pts = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if points_rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    extra = extra or {}
    fields += [(name, "<f4") for name in extra]
    data = np.empty(len(pts), dtype=fields)
    data["x"], data["y"], data["z"] = pts.T
    if points_rgb is not None:
        rgb = np.asarray(points_rgb, dtype=np.uint8).reshape(-1, 3)
        data["red"], data["green"], data["blue"] = rgb.T
    for name, values in extra.items():
        data[name] = values
    ply_names = {"<f8": "double", "u1": "uchar", "<f4": "float"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}"]
    header += [f"property {ply_names[t]} {n}" for n, t in fields]
    header += ["end_header"]
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())


def read_ply(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read the vertex element of a PLY file: (points_xyz, points_rgb or None)."""
    path = Path(path)
    if not path.is_file():
        raise PointCloudError(f"{path}: no such file")
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PointCloudError(f"{path}: not a PLY file")
    body_start = raw.index(b"\n", end) + 1
    header = raw[:end].decode("ascii", "replace").splitlines()
    fmt, elements = None, []
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property":
            if not elements:
                raise PointCloudError(f"{path}: property before any element")
            if tok[1] == "list":
                elements[-1][2].append((tok[4], "list", tok[2], tok[3]))
            else:
                if tok[1] not in _PLY_TYPES:
                    raise PointCloudError(f"{path}: unknown PLY type {tok[1]!r}")
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PointCloudError(f"{path}: unsupported PLY format {fmt!r}")
    if not elements or elements[0][0] != "vertex":
        raise PointCloudError(f"{path}: the first PLY element must be 'vertex'")
    _, count, props = elements[0]
    if any(p[1] == "list" for p in props):
        raise PointCloudError(f"{path}: list properties on vertices are not supported")
    names = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(names):
        raise PointCloudError(f"{path}: vertices need x, y and z properties")
    try:
        if fmt == "ascii":
            lines = raw[body_start:].decode("ascii").split("\n")[:count]
            table = np.array([ln.split()[: len(props)] for ln in lines], dtype=np.float64)
            if table.shape != (count, len(props)):
                raise ValueError("short vertex table")
            cols = {n: table[:, i] for i, n in enumerate(names)}
        else:
            endian = "<" if fmt == "binary_little_endian" else ">"
            dtype = np.dtype([(n, endian + t) for n, t in props])
            data = np.frombuffer(raw, dtype=dtype, count=count, offset=body_start)
            cols = {n: data[n] for n in names}
    except ValueError as exc:
        raise PointCloudError(f"{path}: truncated or malformed vertex data ({exc})") from None
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64)
    rgb = None
    if {"red", "green", "blue"} <= set(names):
        rgb = np.stack([cols["red"], cols["green"], cols["blue"]], axis=1).astype(np.uint8)
    return pts, rgb


# --- PCD (Point Cloud Library) -------------------------------------------------------------

_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_PCD_TYPES = {("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
              ("F", 4): "f4", ("F", 8): "f8"}


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decode liblzf's format (PCD's binary_compressed): literal runs and back-references.

    Control byte c < 32: copy the next c + 1 bytes; otherwise a back-reference of
    length (c >> 5) + 2 (extended by one byte when c >> 5 == 7) at distance
    ((c & 31) << 8) + next byte + 1. References may overlap the bytes they produce.
    """
    src = memoryview(data)
    out = bytearray()
    i, n = 0, len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:
            run = ctrl + 1
            if i + run > n:
                raise ValueError("literal run past the end of the compressed data")
            out += src[i:i + run]
            i += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise ValueError("back-reference length past the end of the compressed data")
            length += src[i]
            i += 1
        if i >= n:
            raise ValueError("back-reference offset past the end of the compressed data")
        ref = len(out) - ((ctrl & 0x1F) << 8) - src[i] - 1
        i += 1
        length += 2
        if ref < 0:
            raise ValueError("back-reference before the start of the output")
        distance = len(out) - ref
        if distance >= length:
            out += out[ref:ref + length]
        else:  # overlapping: the reference repeats its last `distance` bytes
            pattern = bytes(out[ref:])
            out += (pattern * (length // distance + 1))[:length]
        if len(out) > expected_size:
            raise ValueError("decompressed data larger than the header says")
    if len(out) != expected_size:
        raise ValueError(f"decompressed {len(out)} bytes, header says {expected_size}")
    return bytes(out)


def _pcd_header(path: Path, raw: bytes) -> tuple[dict, int]:
    """Parse the header lines up to and including DATA; returns (fields, body offset)."""
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise PointCloudError(f"{path}: PCD header has no DATA line")
        line = raw[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key.upper() not in _PCD_KEYS:
            raise PointCloudError(f"{path}: unknown PCD header field {key!r}")
        header[key.upper()] = values
    fields = header.get("FIELDS")
    if not fields:
        raise PointCloudError(f"{path}: PCD header has no FIELDS")
    sizes = header.get("SIZE", [])
    types = header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(fields))
    if not (len(sizes) == len(types) == len(counts) == len(fields)):
        raise PointCloudError(f"{path}: PCD FIELDS, SIZE, TYPE and COUNT have different lengths")
    if "POINTS" in header:
        n_points = int(header["POINTS"][0])
    else:
        n_points = int(header.get("WIDTH", ["0"])[0]) * int(header.get("HEIGHT", ["1"])[0])
    columns = []
    for i, (name, size, kind, count) in enumerate(zip(fields, sizes, types, counts)):
        key = (kind.upper(), int(size))
        if key not in _PCD_TYPES:
            raise PointCloudError(f"{path}: unknown PCD field type {kind}{size} for field {name!r}")
        columns.append((name if name != "_" else f"_pad{i}", "<" + _PCD_TYPES[key], int(count)))
    names = [c[0] for c in columns]
    if not {"x", "y", "z"} <= set(names):
        raise PointCloudError(f"{path}: PCD needs fields x, y and z (has {' '.join(fields)})")
    return {"columns": columns, "points": n_points, "data": header["DATA"][0].lower()}, pos


def read_pcd(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a PCL .pcd file (DATA ascii, binary or binary_compressed): (points_xyz, points_rgb or None).

    Colour comes from a packed `rgb`/`rgba` field (float or uint32 bits, 0x00RRGGBB) or
    from separate `r g b` fields. Points with non-finite coordinates (organised clouds
    mark missing depth with NaN) are dropped with a warning that gives their count.
    """
    path = Path(path)
    if not path.is_file():
        raise PointCloudError(f"{path}: no such file")
    raw = path.read_bytes()
    head, body = _pcd_header(path, raw)
    columns, n, mode = head["columns"], head["points"], head["data"]
    dtype = np.dtype([(name, t, (c,)) if c > 1 else (name, t) for name, t, c in columns])
    if n <= 0:
        raise PointCloudError(f"{path}: PCD file has no points")
    try:
        if mode == "ascii":
            tokens = raw[body:].split()
            width = sum(c for _, _, c in columns)
            if len(tokens) < n * width:
                raise ValueError(f"{len(tokens)} values for {n} points of {width} values")
            table = np.array(tokens[: n * width], dtype=np.float64).reshape(n, width)
            cols, at = {}, 0
            for name, t, c in columns:
                values = table[:, at:at + c] if c > 1 else table[:, at]
                # Packed colour written as a float keeps its bits only once cast back to float32.
                cols[name] = values.astype(np.float32) if t == "<f4" else values.astype(t)
                at += c
        elif mode == "binary":
            if len(raw) - body < n * dtype.itemsize:
                raise ValueError(f"{len(raw) - body} bytes for {n} points of {dtype.itemsize} bytes")
            data = np.frombuffer(raw, dtype=dtype, count=n, offset=body)
            cols = {name: data[name] for name in dtype.names}
        elif mode == "binary_compressed":
            if len(raw) - body < 8:
                raise ValueError("no compressed block sizes")
            packed, unpacked = np.frombuffer(raw, dtype="<u4", count=2, offset=body)
            block = raw[body + 8: body + 8 + int(packed)]
            if len(block) < packed:
                raise ValueError(f"compressed block has {len(block)} of {packed} bytes")
            if unpacked != n * dtype.itemsize:
                raise ValueError(f"uncompressed size {unpacked} does not match {n} points")
            plain = lzf_decompress(block, int(unpacked))
            cols, at = {}, 0
            for name, t, c in columns:  # column-major: every point's value of one field, then the next
                values = np.frombuffer(plain, dtype=t, count=n * c, offset=at)
                cols[name] = values.reshape(n, c) if c > 1 else values
                at += n * c * np.dtype(t).itemsize
        else:
            raise PointCloudError(f"{path}: unknown PCD DATA type {mode!r}")
    except ValueError as exc:
        raise PointCloudError(f"{path}: truncated or malformed PCD data ({exc})") from None
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64)
    rgb = None
    packed_name = next((k for k in ("rgb", "rgba") if k in cols), None)
    if packed_name is not None:
        bits = np.ascontiguousarray(cols[packed_name])
        bits = bits.view(np.uint32) if bits.dtype.itemsize == 4 else bits.astype(np.uint32)
        rgb = np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=1).astype(np.uint8)
    elif {"r", "g", "b"} <= set(cols):
        rgb = np.stack([cols["r"], cols["g"], cols["b"]], axis=1).astype(np.uint8)
    return _finite_points(path, pts, rgb)


def _finite_points(path: Path, pts: np.ndarray, rgb: np.ndarray | None):
    """Drop points with NaN/inf coordinates (warning with the count); refuse a cloud left empty."""
    finite = np.isfinite(pts).all(axis=1)
    dropped = int(len(pts) - finite.sum())
    if dropped:
        if dropped == len(pts):
            raise PointCloudError(f"{path}: no points (all {dropped} have NaN or infinite coordinates)")
        warnings.warn(f"{path}: dropped {dropped} points with NaN or infinite coordinates", stacklevel=3)
        pts = pts[finite]
        rgb = rgb[finite] if rgb is not None else None
    return pts, rgb


def read_points(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a .ply or .pcd point cloud: (points_xyz float64 (N, 3), points_rgb uint8 (N, 3) or None)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pcd":
        return read_pcd(path)
    if suffix == ".ply":
        pts, rgb = read_ply(path)
        if len(pts) == 0:
            raise PointCloudError(f"{path}: no points")
        return _finite_points(path, pts, rgb)
    raise PointCloudError(f"{path}: unsupported point-cloud format {suffix or '(no extension)'!r} (use .ply or .pcd)")
