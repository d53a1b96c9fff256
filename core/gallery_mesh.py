"""Mesh work for gallery entries: reading sources, units and up axis, the closed occluder and the physics proxy.

Real scans are open (holes underneath, loose shells), so the occluder is rebuilt from a filled voxel grid rather
than decimated: the grid's boundary is a closed surface by construction, smoothed and then pulled back onto the scan.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage

from .errors import GalleryError, GallerySizeError

UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048}
MESH_SUFFIXES = {".obj", ".ply", ".stl", ".glb", ".gltf", ".off"}
#: Real objects the gallery is for: a size outside this range means wrong units.
MIN_SIZE_M, MAX_SIZE_M = 0.005, 10.0
#: Without a unit or size, coordinates are read as metres only up to this: a scan in cm or mm read as metres is
#: larger (a 9 cm brick in cm is 9 units), while a sofa or a car is rare enough to need its unit said.
UNSTATED_MAX_M = 1.0

#: Rotation (3×3) that turns each source up axis into +Z.
_UP_ROTATIONS = {
    "Z": np.eye(3),
    "-Z": np.diag([1.0, -1.0, -1.0]),
    "Y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "-Y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    "X": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
    "-X": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
}


def default_up(source_path: str | os.PathLike) -> str:
    """glTF is Y-up by specification; other formats carry no convention, so Z (Blender's)."""
    return "Y" if Path(source_path).suffix.lower() in (".glb", ".gltf") else "Z"


def up_rotation(up: str) -> np.ndarray:
    key = (up or "Z").strip().upper()
    if key.startswith("+"):
        key = key[1:]
    if key not in _UP_ROTATIONS:
        raise GalleryError(f"bad up axis {up!r}: use one of X, Y, Z, -X, -Y, -Z")
    return _UP_ROTATIONS[key]


def read_source(path: str | os.PathLike) -> trimesh.Trimesh:
    """One triangle mesh from an OBJ/PLY/STL/GLB/glTF file (scene parts concatenated with their transforms)."""
    path = Path(path)
    if not path.is_file():
        raise GalleryError(f"mesh file not found: {path}")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise GalleryError(f"unsupported mesh format {path.suffix!r} for {path.name}: use OBJ, PLY, STL, GLB or glTF")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise GalleryError(f"cannot read mesh {path.name}: {exc}") from exc
    if isinstance(loaded, trimesh.Scene):  # force="mesh" returns an empty Scene for files without geometry
        raise GalleryError(f"mesh {path.name} holds no triangles")
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise GalleryError(f"mesh {path.name} holds no triangles (is it a point cloud?)")
    return loaded


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, label: str) -> trimesh.Trimesh:
    """Validated triangle mesh: finite vertices, valid indices, degenerate triangles dropped."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces).reshape(-1, 3) if np.size(faces) else np.zeros((0, 3), dtype=np.int64)
    if len(v) == 0 or len(f) == 0:
        raise GalleryError(f"mesh {label} is empty (no vertices or no triangles)")
    if not np.all(np.isfinite(v)):
        raise GalleryError(f"mesh {label} has non-finite vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise GalleryError(f"mesh {label} has triangle indices outside its {len(v)} vertices")
    mesh = trimesh.Trimesh(v, f.astype(np.int64), process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0 or mesh.area <= 0.0:
        raise GalleryError(f"mesh {label} has zero size (all triangles degenerate)")
    return mesh


def metres_per_unit(mesh_extent_units: float, unit: str | None, size_m: float | None, label: str) -> tuple[float, str]:
    """Scale from source units to metres, from `unit` or from `size_m` (the largest bounding-box side).

    With neither, the source is read as metres only if that gives a scanned object's size; the error names the
    units that would, with the size each gives, since the same mesh can be a plausible object in cm and in mm.
    """
    if unit and size_m:
        raise GalleryError("give either a unit or a real size (size_m), not both")
    if mesh_extent_units <= 0.0:
        raise GalleryError(f"mesh {label} has zero size")
    if size_m is not None:
        if not (MIN_SIZE_M <= size_m <= MAX_SIZE_M):
            raise GalleryError(f"real size {size_m} m for {label} is outside {MIN_SIZE_M * 1000:.0f} mm–{MAX_SIZE_M:.0f} m")
        return float(size_m) / mesh_extent_units, "scaled"
    stated = unit is not None
    unit = (unit or "m").lower()
    if unit not in UNITS_M:
        raise GalleryError(f"unknown unit {unit!r}: use one of {', '.join(UNITS_M)}")
    scale = UNITS_M[unit]
    size = mesh_extent_units * scale
    top = MAX_SIZE_M if stated else UNSTATED_MAX_M
    if not (MIN_SIZE_M <= size <= top):
        readings = [f"--unit {u} ({mesh_extent_units * UNITS_M[u] * 100:.3g} cm across)" for u in ("m", "cm", "mm")
                    if u != unit and MIN_SIZE_M <= mesh_extent_units * UNITS_M[u] <= UNSTATED_MAX_M]
        fix = f"pass its unit, {' or '.join(readings)}, or" if readings else "pass"
        fix += " its real size with --size-m"
        if not stated and MIN_SIZE_M <= size <= MAX_SIZE_M:
            fix += f"; --unit m if it really is {size:.3g} m across"
        read = f"in {unit}" if stated else "read as metres (no unit given)"
        bounds = f"{MIN_SIZE_M * 1000:.0f} mm–{top:.0f} m" + ("" if stated else " without a unit")
        raise GallerySizeError(f"mesh {label} would be {size:.4g} m across {read}, not a plausible object size "
                               f"({bounds}): {fix}", size)
    return scale, unit


# ---------------------------------------------------------------- occluder

def _fix_edge_contacts(solid: np.ndarray) -> np.ndarray:
    """Fill voxels where two filled voxels touch only along an edge (their boundary would be non-manifold)."""
    solid = solid.copy()
    for _ in range(20):
        changed = False
        for a, b in ((0, 1), (0, 2), (1, 2)):
            s = np.moveaxis(solid, (a, b), (0, 1))
            p, q, r, t = s[:-1, :-1], s[1:, 1:], s[1:, :-1], s[:-1, 1:]
            diag = p & q & ~r & ~t
            anti = r & t & ~p & ~q
            if diag.any() or anti.any():
                s[1:, :-1] |= diag
                s[:-1, :-1] |= anti
                changed = True
        if not changed:
            break
    return solid


def _boundary_mesh(solid: np.ndarray, origin: np.ndarray, pitch: float) -> trimesh.Trimesh:
    """Closed quad surface (as triangles) around the filled voxels; voxel (i,j,k) spans origin + pitch·[i, i+1]."""
    dims = np.array(solid.shape) + 1
    padded = np.pad(solid, 1)
    faces = []
    # Corner offsets of the face on the +axis side, ordered counter-clockwise seen from outside.
    quads = {0: [(1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)],
             1: [(0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0)],
             2: [(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]}
    for axis in range(3):
        for sign in (1, -1):
            shift = [slice(1, -1)] * 3
            shift[axis] = slice(1 + sign, padded.shape[axis] - 1 + sign)
            exposed = solid & ~padded[tuple(shift)]
            idx = np.argwhere(exposed)
            if len(idx) == 0:
                continue
            corners = np.array(quads[axis])
            if sign < 0:  # the -axis face: same corners moved back one voxel, reversed winding
                corners = corners.copy()
                corners[:, axis] = 0
                corners = corners[::-1]
            c = idx[:, None, :] + corners[None]  # (n, 4, 3)
            lin = np.ravel_multi_index(c.reshape(-1, 3).T, dims).reshape(-1, 4)
            faces.append(np.concatenate([lin[:, [0, 1, 2]], lin[:, [0, 2, 3]]]))
    f = np.concatenate(faces)
    used, inv = np.unique(f, return_inverse=True)
    verts = np.stack(np.unravel_index(used, dims), axis=1) * pitch + origin
    return trimesh.Trimesh(verts, inv.reshape(-1, 3), process=True)


def voxel_occluder(mesh: trimesh.Trimesh, resolution: int = 32) -> tuple[trimesh.Trimesh, "SolidGrid"]:
    """Closed occluder and its solid voxels (centre of mass, sight-line tests); raises ValueError if it fails.

    A voxel is solid if it holds scan surface or if the scan surrounds it in at least 5 of the 6 axis directions:
    that fills an open-bottomed scan without filling concavities such as a banana's curve.
    """
    pitch = float(mesh.extents.max()) / resolution
    grid = mesh.voxelized(pitch)
    shell = np.pad(grid.matrix, 2)
    origin = grid.transform[:3, 3] - 2.0 * pitch - 0.5 * pitch  # corner of voxel (0,0,0) in the padded grid
    shell = ndimage.binary_closing(shell, structure=np.ones((3, 3, 3), bool), border_value=0) | shell
    hits = np.zeros(shell.shape, dtype=np.int8)
    for axis in range(3):
        fwd = np.maximum.accumulate(shell, axis=axis)
        back = np.flip(np.maximum.accumulate(np.flip(shell, axis), axis=axis), axis)
        hits += fwd.astype(np.int8) + back.astype(np.int8)
    solid = ndimage.binary_fill_holes(shell | (hits >= 5))
    solid = _fix_edge_contacts(solid)
    occ = _boundary_mesh(solid, origin, pitch)
    if not occ.is_watertight:
        raise ValueError("voxel boundary is not closed")
    trimesh.smoothing.filter_taubin(occ, lamb=0.5, nu=-0.53, iterations=8)
    # Pull vertices back onto the scan along their normals (the voxel boundary sits ~½ voxel outside).
    samples, _ = trimesh.sample.sample_surface(mesh, 40000, seed=0)
    from scipy.spatial import cKDTree

    _, near = cKDTree(samples).query(occ.vertices)
    normals = occ.vertex_normals
    step = np.einsum("ij,ij->i", samples[near] - occ.vertices, normals)
    occ.vertices = occ.vertices + normals * np.clip(step, -0.4 * pitch, 0.4 * pitch)[:, None]
    if not occ.is_watertight or occ.volume <= 0.0:
        raise ValueError("smoothed occluder is not a closed positive volume")
    return occ, SolidGrid(solid, origin, pitch)


@dataclass
class SolidGrid:
    """The object's volume as voxels: voxel (i, j, k) spans origin + pitch·[i, i+1] (mesh frame, metres).

    trimesh's ray casting needs rtree, which the project does not ship; sight-line tests march through this grid.
    """

    occupied: np.ndarray  # (nx, ny, nz) bool
    origin: np.ndarray
    pitch: float

    def centres(self) -> np.ndarray:
        return np.argwhere(self.occupied) * self.pitch + self.origin + 0.5 * self.pitch

    @property
    def volume_m3(self) -> float:
        return float(self.occupied.sum()) * self.pitch**3

    def interior(self, depth_m: float) -> "SolidGrid":
        """The voxels at least `depth_m` inside the surface (the solid eroded by that many voxels)."""
        steps = int(np.ceil(depth_m / self.pitch))
        inner = ndimage.binary_erosion(self.occupied, iterations=steps) if steps > 0 else self.occupied
        return SolidGrid(inner, self.origin, self.pitch)

    def contains(self, points: np.ndarray) -> np.ndarray:
        ijk = np.floor((np.asarray(points) - self.origin) / self.pitch).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.occupied.shape)), axis=-1)
        out = np.zeros(ijk.shape[:-1], dtype=bool)
        out[inside] = self.occupied[tuple(ijk[inside].T)]
        return out

    def first_hit(self, origins: np.ndarray, directions: np.ndarray, t_min: np.ndarray, t_max: np.ndarray) -> np.ndarray:
        """Distance along each unit ray to the first solid voxel within [t_min, t_max] (inf if none)."""
        step = 0.5 * self.pitch
        n = int(np.ceil(np.max(t_max - t_min, initial=0.0) / step)) + 1
        t = t_min[:, None] + step * np.arange(n)[None]
        t = np.minimum(t, t_max[:, None])
        hit = self.contains(origins[:, None] + directions[:, None] * t[..., None])
        first = np.where(hit.any(axis=1), t[np.arange(len(t)), np.argmax(hit, axis=1)], np.inf)
        return first

    @classmethod
    def from_convex(cls, hull: trimesh.Trimesh, resolution: int = 32) -> "SolidGrid":
        pitch = float(hull.extents.max()) / resolution
        origin = hull.bounds[0] - pitch
        shape = np.ceil(hull.extents / pitch).astype(int) + 2
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).reshape(-1, 3)
        centres = idx * pitch + origin + 0.5 * pitch
        eq = np.column_stack([hull.face_normals, -np.einsum("ij,ij->i", hull.face_normals, hull.triangles[:, 0])])
        inside = np.all(centres @ eq[:, :3].T + eq[:, 3] <= 0.5 * pitch, axis=1)
        return cls(inside.reshape(shape), origin, pitch)


def make_occluder(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, SolidGrid, str]:
    """(closed occluder, its solid voxels, method): voxel remesh, or the convex hull if that fails."""
    try:
        occ, solid = voxel_occluder(mesh)
        return occ, solid, "voxel-remesh"
    except (ValueError, IndexError, MemoryError):
        hull = mesh.convex_hull
        return hull, SolidGrid.from_convex(hull), "convex-hull"


# ---------------------------------------------------------------- physics proxy

@contextlib.contextmanager
def _quiet_stdout(log_path: Path):
    """V-HACD prints to the C stdout; send it to the log file instead of the user's terminal."""
    fd = os.dup(1)
    with open(log_path, "ab") as log:
        os.dup2(log.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(fd, 1)
            os.close(fd)


def _read_obj_parts(path: Path) -> list[trimesh.Trimesh]:
    """Split a V-HACD OBJ (one `o` group per convex part, global vertex numbering) into meshes."""
    verts, parts, current = [], [], None
    for line in path.read_text().splitlines():
        if line.startswith("o "):
            current = []
            parts.append(current)
        elif line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f ") and current is not None:
            current.append([int(x.split("/")[0]) - 1 for x in line.split()[1:4]])
    v = np.array(verts)
    return [trimesh.Trimesh(v, np.array(f), process=True) for f in parts if f]


def physics_proxy(mesh: trimesh.Trimesh, method: str = "vhacd") -> tuple[list[trimesh.Trimesh], str]:
    """Convex parts for rigid-body physics: V-HACD via pybullet, else the convex hull."""
    if method == "vhacd":
        try:
            with tempfile.TemporaryDirectory() as tmp:
                tmp = Path(tmp)
                mesh.export(tmp / "in.obj")
                with _quiet_stdout(tmp / "log.txt"):
                    import pybullet  # prints its build time on import

                    pybullet.vhacd(str(tmp / "in.obj"), str(tmp / "out.obj"), str(tmp / "log.txt"), resolution=100000)
                parts = [p.convex_hull for p in _read_obj_parts(tmp / "out.obj") if len(p.faces) >= 4]
            if parts:
                return parts, "vhacd"
        except Exception:  # pybullet missing or V-HACD failed: the hull is a safe proxy
            pass
    return [mesh.convex_hull], "convex-hull"
