"""PCD reading (ascii, binary, binary_compressed) and the .ply/.pcd dispatcher."""
from __future__ import annotations

import numpy as np
import pytest

from core.errors import PointCloudError
from core.pointio import lzf_decompress, read_pcd, read_points, write_ply


def lzf_compress(data: bytes) -> bytes:
    """Greedy liblzf-format compressor (test only): 3-byte hash matches, offsets up to 8192."""
    out, literal, last_seen = bytearray(), bytearray(), {}
    i, n = 0, len(data)

    def flush():
        while literal:
            chunk = literal[:32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
            del literal[:32]

    while i < n:
        key = data[i:i + 3]
        ref = last_seen.get(key) if len(key) == 3 else None
        if len(key) == 3:
            last_seen[key] = i
        if ref is not None and i - ref <= 8192:
            length, longest = 3, min(264, n - i)
            while length < longest and data[ref + length] == data[i + length]:
                length += 1
            flush()
            off, code = i - ref - 1, length - 2
            if code < 7:
                out.append((code << 5) | (off >> 8))
            else:
                out += bytes([(7 << 5) | (off >> 8), code - 7])
            out.append(off & 0xFF)
            i += length
        else:
            literal.append(data[i])
            i += 1
    flush()
    return bytes(out)


def write_pcd(path, columns: dict[str, np.ndarray], mode: str, type_size: dict[str, tuple[str, int]]):
    """Minimal PCD writer: columns are (N,) or (N, C) arrays; type_size maps name -> (TYPE, SIZE)."""
    names = list(columns)
    n = len(next(iter(columns.values())))
    counts = [1 if columns[k].ndim == 1 else columns[k].shape[1] for k in names]
    dtypes = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 4): "<u4", ("I", 2): "<i2"}
    header = [
        "# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(str(type_size[k][1]) for k in names),
        "TYPE " + " ".join(type_size[k][0] for k in names),
        "COUNT " + " ".join(map(str, counts)),
        f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}", f"DATA {mode}",
    ]
    head = ("\n".join(header) + "\n").encode("ascii")
    typed = {k: np.asarray(columns[k]).astype(dtypes[type_size[k]]) for k in names}
    if mode == "ascii":
        rows = []
        for i in range(n):
            vals = []
            for k in names:
                v = np.atleast_1d(typed[k][i])
                vals += [repr(float(x)) if type_size[k][0] == "F" else str(int(x)) for x in v]
            rows.append(" ".join(vals))
        body = ("\n".join(rows) + "\n").encode("ascii")
    else:
        record = np.dtype([(k, typed[k].dtype, (c,)) if c > 1 else (k, typed[k].dtype)
                           for k, c in zip(names, counts)])
        table = np.empty(n, dtype=record)
        for k in names:
            table[k] = typed[k]
        if mode == "binary":
            body = table.tobytes()
        else:
            plain = b"".join(np.ascontiguousarray(typed[k]).tobytes() for k in names)
            packed = lzf_compress(plain)
            body = np.array([len(packed), len(plain)], dtype="<u4").tobytes() + packed
    path.write_bytes(head + body)


def _cloud(n=200, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    xyz[:, 2] = np.round(xyz[:, 2], 1)  # repeated values make long LZF matches
    rgb = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    return xyz, rgb


def _packed(rgb):
    return (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2]


def test_lzf_decodes_literals_references_and_overlapping_runs():
    # "abc", then a 3-byte reference 3 back ("abc"), then 'z' repeated by an overlapping reference.
    data = bytes([2, 97, 98, 99, (1 << 5) | 0, 2, 0, 122, (7 << 5) | 0, 3, 0])
    assert lzf_decompress(data, 6 + 1 + 12) == b"abcabc" + b"z" * 13
    with pytest.raises(ValueError):
        lzf_decompress(data, 5)
    with pytest.raises(ValueError):
        lzf_decompress(bytes([(1 << 5), 9]), 3)  # reference before the start


def test_lzf_round_trip_of_test_compressor():
    rng = np.random.default_rng(1)
    plain = bytes(1000) + rng.integers(0, 4, 3000, dtype=np.uint8).tobytes() + b"xyz" * 400
    packed = lzf_compress(plain)
    assert len(packed) < len(plain) / 2
    assert lzf_decompress(packed, len(plain)) == plain


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_float_packed_rgb_round_trip(tmp_path, mode):
    xyz, rgb = _cloud()
    rgb_float = _packed(rgb).view(np.float32)  # PCL's usual packing: the uint32 bits in a float field
    path = tmp_path / "cloud.pcd"
    write_pcd(path, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "rgb": rgb_float}, mode,
              {"x": ("F", 4), "y": ("F", 4), "z": ("F", 4), "rgb": ("F", 4)})
    pts, colours = read_pcd(path)
    assert pts.dtype == np.float64 and pts.shape == (200, 3)
    np.testing.assert_array_equal(pts, xyz.astype(np.float64))
    np.testing.assert_array_equal(colours, rgb)


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_separate_rgb_extra_fields_and_uint_colour(tmp_path, mode):
    xyz, rgb = _cloud(seed=2)
    normals = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (len(xyz), 1))
    cols = {"x": xyz[:, 0], "normal": normals, "y": xyz[:, 1], "z": xyz[:, 2],
            "r": rgb[:, 0], "g": rgb[:, 1], "b": rgb[:, 2], "intensity": np.arange(len(xyz))}
    types = {"x": ("F", 4), "normal": ("F", 4), "y": ("F", 4), "z": ("F", 4),
             "r": ("U", 1), "g": ("U", 1), "b": ("U", 1), "intensity": ("I", 2)}
    path = tmp_path / "cloud.pcd"
    write_pcd(path, cols, mode, types)
    pts, colours = read_points(path)
    np.testing.assert_array_equal(pts, xyz.astype(np.float64))
    np.testing.assert_array_equal(colours, rgb)

    write_pcd(path, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "rgb": _packed(rgb)}, mode,
              {"x": ("F", 4), "y": ("F", 4), "z": ("F", 4), "rgb": ("U", 4)})
    np.testing.assert_array_equal(read_pcd(path)[1], rgb)


def test_pcd_nan_points_dropped_with_count(tmp_path):
    xyz, _ = _cloud(50)
    xyz[[3, 7, 11]] = np.nan
    path = tmp_path / "organised.pcd"
    write_pcd(path, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}, "binary",
              {"x": ("F", 4), "y": ("F", 4), "z": ("F", 4)})
    with pytest.warns(UserWarning, match="dropped 3 points"):
        pts, colours = read_pcd(path)
    assert len(pts) == 47 and colours is None
    np.testing.assert_array_equal(pts, np.delete(xyz, [3, 7, 11], axis=0).astype(np.float64))


def test_pcd_errors(tmp_path):
    xyz, _ = _cloud(20)
    path = tmp_path / "bad.pcd"
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    types = {"x": ("F", 4), "y": ("F", 4), "z": ("F", 4)}
    write_pcd(path, cols, "binary", types)
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(PointCloudError, match="truncated"):
        read_pcd(path)
    write_pcd(path, cols, "binary_compressed", types)
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(PointCloudError, match="truncated"):
        read_pcd(path)
    text = path.read_bytes().split(b"DATA")[0].decode()
    path.write_text(text.replace("TYPE F F F", "TYPE F F Q") + "DATA ascii\n")
    with pytest.raises(PointCloudError, match="unknown PCD field type"):
        read_pcd(path)
    path.write_text(text.replace("VERSION", "COLOUR") + "DATA ascii\n")
    with pytest.raises(PointCloudError, match="unknown PCD header field"):
        read_pcd(path)
    write_pcd(path, {"x": xyz[:, 0], "y": xyz[:, 1]}, "ascii", types)
    with pytest.raises(PointCloudError, match="x, y and z"):
        read_pcd(path)
    nan = np.full(5, np.nan, np.float32)
    write_pcd(path, {"x": nan, "y": nan, "z": nan}, "ascii", types)
    with pytest.raises(PointCloudError, match="no points"):
        read_pcd(path)
    with pytest.raises(PointCloudError, match="no such file"):
        read_points(tmp_path / "missing.pcd")
    with pytest.raises(PointCloudError, match="unsupported"):
        read_points(tmp_path / "cloud.xyz")


def test_read_points_ply(tmp_path):
    xyz, rgb = _cloud(30)
    write_ply(tmp_path / "c.ply", xyz, rgb)
    pts, colours = read_points(tmp_path / "c.ply")
    np.testing.assert_allclose(pts, xyz)
    np.testing.assert_array_equal(colours, rgb)
