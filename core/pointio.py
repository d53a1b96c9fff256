"""Point-cloud files: PLY (ascii and binary) read and write.

Points are (N, 3) float64 in metres (or reconstruction units before scale is known);
colours are (N, 3) uint8 or None.
"""
from __future__ import annotations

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
