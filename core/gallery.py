"""The scan gallery: a folder of real objects' meshes, each prepared for fitting, holdout and physics.

Layout (`schema_version` 1)::

    gallery.json                  index: schema_version and one record per entry (GalleryEntry.to_dict)
    entries/<id>/mesh.ply         the source mesh in metres, Z up: mesh = mesh_from_source · source
    entries/<id>/occluder.ply     closed simplified surface for the holdout (voxel remesh, else convex hull)
    entries/<id>/proxy/part_NNN.ply  convex parts for rigid-body physics (V-HACD, else the convex hull)
    entries/<id>/points.npz       what fitting needs: surface samples + normals, stable poses + probabilities,
                                  the solid voxels of the occluder
    entries/<id>/thumbnail.png    shaded render for lists

The "object frame" every fit reports (`world_from_object`) is the frame of mesh.ply: the source's own
coordinates scaled to metres, rotated only if the source's up axis is not Z (`mesh_from_source` records both).
`size_m` is the largest side of the mesh's axis-aligned bounding box in that frame (what a ruler measures).

Writes are crash-safe: an entry is built in `entries/.tmp-*`, renamed into place, and the index is written
last (atomically), so an interrupted add leaves the index as it was; `check()` reports the orphan folders.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import shutil
import uuid
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from . import atomic
from .errors import GalleryEntryExistsError, GalleryError
from .gallery_mesh import (SolidGrid, clean_mesh, default_up, make_occluder, metres_per_unit, physics_proxy, read_source,
                           up_rotation)
from .gallery_render import render_thumbnail
from .gallery_stable import stable_poses
from .gallery_symmetry import detect_symmetry, normalise_symmetry
from .progress import CancelFn, ProgressFn, check_cancel, never_cancel, no_progress

SCHEMA_VERSION = 1
INDEX_NAME = "gallery.json"
ENTRIES_DIR = "entries"
#: Surface samples kept per entry for fitting (about 1–2 mm apart on a hand-sized object).
N_SURFACE_SAMPLES = 20000
#: Every COARSE_STEP-th sample builds the tree used while searching (the full set scores the final pose).
COARSE_STEP = 4
_ID_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
_GENERIC_STEMS = {"model", "mesh", "scan", "object", "untitled", "textured", "scene"}


def slugify(text: str) -> str:
    slug = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:64]
    return slug or "object"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


@dataclass
class FileRecord:
    role: str  # "mesh", "occluder", "proxy", "points", "thumbnail"
    path: str  # relative to the gallery folder, '/'-separated
    sha256: str


@dataclass
class GalleryEntry:
    id: str
    name: str
    source_file: str
    size_m: float
    unit: str  # unit of the source ("m", "mm", ...) or "scaled" when size_m set the size
    metres_per_unit: float
    up_axis: str
    symmetry: str  # declared by the author (see core.gallery_symmetry for the encoding)
    created: str
    updated: str
    mesh_from_source: list  # 4×4: source coordinates → mesh.ply (metres, Z up)
    files: list[FileRecord] = field(default_factory=list)
    extents_m: list = field(default_factory=list)
    n_faces: int = 0
    occluder_method: str = ""
    proxy_method: str = ""
    n_stable_poses: int = 0
    detected_symmetry: str = "none"  # near-symmetries found in the mesh (within the noise of a sparse cloud)

    def paths(self, role: str) -> list[str]:
        return [f.path for f in self.files if f.role == role]

    def path(self, role: str) -> str:
        found = self.paths(role)
        if not found:
            raise GalleryError(f"entry {self.id!r} has no {role} file: gallery check says how to rebuild it")
        return found[0]

    def summary(self) -> str:
        """One line for `gallery list`."""
        ext = " × ".join(f"{e * 100:.1f}" for e in self.extents_m)
        sym = "" if self.symmetry == "none" else f"  symmetry {self.symmetry}"
        if self.detected_symmetry != "none":
            sym += f"  looks alike under {self.detected_symmetry}"
        return (f"{self.id:<24} {self.name!r:<26} {ext} cm  {self.n_faces} tris  {self.n_stable_poses} rest poses  "
                f"proxy {self.proxy_method} ({len(self.paths('proxy'))} parts){sym}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "GalleryEntry":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        known["files"] = [FileRecord(**f) for f in d.get("files", [])]
        return cls(**known)


@dataclass
class Problem:
    """One thing `check` found broken, and how to repair it."""

    entry_id: str | None
    path: str
    message: str
    repair: str

    def __str__(self) -> str:
        who = f"entry {self.entry_id!r}: " if self.entry_id else ""
        return f"{who}{self.path}: {self.message} — {self.repair}"


@dataclass
class GalleryModel:
    """An entry's precomputed fitting data (mesh frame, metres), loaded once per gallery."""

    entry: GalleryEntry
    points: np.ndarray  # (N, 3) surface samples
    normals: np.ndarray  # (N, 3) unit normals (scan winding, so sign unreliable)
    stable_transforms: np.ndarray  # (K, 4, 4) mesh → rest frame (lying on z = 0, COM above the origin)
    stable_probs: np.ndarray  # (K,)
    center: np.ndarray  # bounding-box centre: symmetry axes pass through it
    center_mass: np.ndarray
    extents: np.ndarray
    area_m2: float
    occluder_path: Path
    solid: SolidGrid  # the closed volume as voxels, for sight-line tests

    @cached_property
    def tree(self) -> cKDTree:
        return cKDTree(self.points)

    @cached_property
    def coarse_points(self) -> np.ndarray:
        return self.points[::COARSE_STEP]

    @cached_property
    def coarse_normals(self) -> np.ndarray:
        return self.normals[::COARSE_STEP]

    @cached_property
    def coarse_tree(self) -> cKDTree:
        return cKDTree(self.coarse_points)

    @cached_property
    def occluder(self) -> trimesh.Trimesh:
        return trimesh.load(str(self.occluder_path), force="mesh", process=False)


class Gallery:
    """A gallery folder. `open` reads only the index; entries' data load lazily through `load_model`."""

    def __init__(self, root: Path, entries: list[GalleryEntry]):
        self.root = Path(root)
        self._entries = {e.id: e for e in entries}  # an id listed twice: the last record is used, check reports it
        positions: dict[str, list[int]] = {}
        for i, e in enumerate(entries):
            positions.setdefault(e.id, []).append(i)
        self._repeated = {entry_id: at for entry_id, at in positions.items() if len(at) > 1}
        self._models: dict[str, GalleryModel] = {}

    # ------------------------------------------------------------ opening
    @classmethod
    def create(cls, directory) -> "Gallery":
        gallery = cls._unwritten(directory)
        (gallery.root / ENTRIES_DIR).mkdir(parents=True, exist_ok=True)
        gallery._write_index()
        return gallery

    @classmethod
    def _unwritten(cls, directory) -> "Gallery":
        """An empty gallery in memory only: nothing is on disk until its index is first written."""
        root = Path(directory)
        if (root / INDEX_NAME).exists():
            raise GalleryError(f"{root} is already a gallery: open it instead")
        if root.exists() and not root.is_dir():
            raise GalleryError(f"{root} exists and is not a folder")
        return cls(root, [])

    @classmethod
    def open(cls, directory) -> "Gallery":
        root = Path(directory)
        index = root / INDEX_NAME
        if not index.is_file():
            raise GalleryError(f"no gallery at {root} ({INDEX_NAME} missing): create one with gallery add --gallery DIR")
        try:
            data = json.loads(index.read_text(encoding="utf-8"))
            version = int(data["schema_version"])
        except (ValueError, KeyError, TypeError) as exc:
            raise GalleryError(f"{index} is not a valid gallery index ({exc}): restore it from a backup") from exc
        if version > SCHEMA_VERSION:
            raise GalleryError(f"gallery {root} was written by a newer AR Scene Author (schema {version} > "
                               f"{SCHEMA_VERSION}): update the add-on")
        records = data.get("entries", [])
        if not isinstance(records, list):
            raise GalleryError(f"{index} is malformed: 'entries' is a {type(records).__name__}, not a list: "
                               "restore it from a backup")
        entries = []
        for i, record in enumerate(records):
            try:
                if not isinstance(record, dict):
                    raise TypeError(f"a {type(record).__name__}, not an object")
                entries.append(GalleryEntry.from_dict(record))
            except TypeError as exc:
                raise GalleryError(f"{index} has a malformed entry at entries[{i}] ({exc}): "
                                   "restore it from a backup") from exc
        return cls(root, entries)

    @classmethod
    def open_or_create(cls, directory) -> "Gallery":
        """A new gallery is written by its first add, so a first add that fails leaves no empty gallery behind."""
        return cls.open(directory) if (Path(directory) / INDEX_NAME).is_file() else cls._unwritten(directory)

    @property
    def entries(self) -> list[GalleryEntry]:
        return list(self._entries.values())

    def get(self, entry_id: str) -> GalleryEntry:
        if entry_id not in self._entries:
            raise GalleryError(f"no entry {entry_id!r} in gallery {self.root} (see gallery list)")
        return self._entries[entry_id]

    # ------------------------------------------------------------ adding
    def add(self, source_path, name: str | None = None, size_m: float | None = None, unit: str | None = None,
            up: str | None = None, symmetry: str = "none", entry_id: str | None = None, replace: bool = False,
            proxy: str = "vhacd", progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel) -> GalleryEntry:
        """Add a mesh file (OBJ/PLY/STL/GLB/glTF). `up=None` uses the format's convention (glTF: Y, else Z)."""
        source = Path(source_path)
        mesh = read_source(source)
        if name is None:
            name = source.parent.name if source.stem.lower() in _GENERIC_STEMS and source.parent.name else source.stem
        return self._add(mesh.vertices, mesh.faces, name, str(source), size_m, unit, up or default_up(source),
                         symmetry, entry_id, replace, proxy, progress, should_cancel)

    def add_mesh(self, vertices, faces, name: str, size_m: float | None = None, unit: str | None = "m",
                 up: str = "Z", symmetry: str = "none", entry_id: str | None = None, source_label: str = "",
                 replace: bool = False, proxy: str = "vhacd", progress: ProgressFn = no_progress,
                 should_cancel: CancelFn = never_cancel) -> GalleryEntry:
        """Add an in-memory mesh (the Blender side: modifiers and object scale already applied)."""
        return self._add(vertices, faces, name, source_label or name, size_m, None if size_m else unit, up,
                         symmetry, entry_id, replace, proxy, progress, should_cancel)

    def _add(self, vertices, faces, name, source_label, size_m, unit, up, symmetry, entry_id, replace, proxy,
             progress, should_cancel) -> GalleryEntry:
        label = Path(source_label).name or name
        entry_id = entry_id or slugify(name)
        if not _ID_RE.match(entry_id):
            raise GalleryError(f"bad entry id {entry_id!r}: use lowercase letters, digits, '-' and '_'")
        old = self._entries.get(entry_id)
        if old is not None and not replace:
            raise GalleryEntryExistsError(f"gallery already has an entry {entry_id!r} ({old.name}): pass --replace to "
                                          "rebuild it or choose another --name/--id", entry_id, old.name)
        symmetry = normalise_symmetry(symmetry)
        rot = up_rotation(up)
        progress(0.0, f"{name}: reading mesh")
        mesh = clean_mesh(np.asarray(vertices, dtype=np.float64) @ rot.T, faces, label)
        scale, unit_used = metres_per_unit(float(mesh.extents.max()), unit, size_m, label)
        mesh.apply_scale(scale)
        mesh_from_source = np.eye(4)
        mesh_from_source[:3, :3] = scale * rot
        check_cancel(should_cancel)

        progress(0.1, f"{name}: closed occluder")
        occluder, solid, occ_method = make_occluder(mesh)
        center_mass = solid.centres().mean(axis=0)
        check_cancel(should_cancel)
        progress(0.3, f"{name}: rest poses")
        center = (mesh.bounds[0] + mesh.bounds[1]) / 2.0
        transforms, probs = stable_poses(mesh, center_mass, symmetry)
        check_cancel(should_cancel)
        progress(0.45, f"{name}: physics proxy")
        parts, proxy_method = physics_proxy(mesh, proxy)
        check_cancel(should_cancel)
        progress(0.8, f"{name}: surface samples and thumbnail")
        samples, face_idx = trimesh.sample.sample_surface(mesh, N_SURFACE_SAMPLES, seed=0)
        tolerance = float(np.clip(0.0125 * np.linalg.norm(mesh.extents), 0.0015, 0.0035))
        detected = detect_symmetry(samples, cKDTree(samples), center, tolerance)
        thumb = render_thumbnail(mesh)

        entries_dir = self.root / ENTRIES_DIR
        entries_dir.mkdir(parents=True, exist_ok=True)
        tmp = entries_dir / f".tmp-{entry_id}-{uuid.uuid4().hex[:8]}"
        final = entries_dir / entry_id
        trash = None
        try:
            (tmp / "proxy").mkdir(parents=True)
            mesh.export(tmp / "mesh.ply")
            occluder.export(tmp / "occluder.ply")
            for i, part in enumerate(parts):
                part.export(tmp / "proxy" / f"part_{i:03d}.ply")
            np.savez_compressed(tmp / "points.npz", points=samples.astype(np.float32),
                                normals=mesh.face_normals[face_idx].astype(np.float32),
                                stable_transforms=transforms, stable_probs=probs, center=center,
                                center_mass=center_mass, extents=mesh.extents, area_m2=mesh.area,
                                solid_bits=np.packbits(solid.occupied), solid_shape=solid.occupied.shape,
                                solid_origin=solid.origin, solid_pitch=solid.pitch)
            thumb.save(tmp / "thumbnail.png")
            rel = f"{ENTRIES_DIR}/{entry_id}"
            roles = [("mesh", "mesh.ply"), ("occluder", "occluder.ply")]
            roles += [("proxy", f"proxy/part_{i:03d}.ply") for i in range(len(parts))]
            roles += [("points", "points.npz"), ("thumbnail", "thumbnail.png")]
            files = [FileRecord(role, f"{rel}/{p}", sha256_file(tmp / p)) for role, p in roles]
            check_cancel(should_cancel)
            if final.exists():  # the old version of a replaced entry, or an orphan from a crash
                trash = entries_dir / f".old-{entry_id}-{uuid.uuid4().hex[:8]}"
                os.replace(final, trash)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            if trash is not None and not final.exists():
                os.replace(trash, final)
            raise
        now = _now()
        entry = GalleryEntry(
            id=entry_id, name=name, source_file=str(source_label), size_m=float(mesh.extents.max()), unit=unit_used,
            metres_per_unit=float(scale), up_axis=up.upper(), symmetry=symmetry,
            created=old.created if old else now, updated=now, mesh_from_source=mesh_from_source.tolist(),
            files=files, extents_m=[float(e) for e in mesh.extents], n_faces=int(len(mesh.faces)),
            occluder_method=occ_method, proxy_method=proxy_method, n_stable_poses=int(len(probs)),
            detected_symmetry=detected)
        previous = dict(self._entries)
        self._entries[entry_id] = entry
        self._models.pop(entry_id, None)
        try:
            self._write_index()
        except BaseException:
            self._entries = previous  # the index on disk still describes the old state
            if trash is not None:  # put the replaced version back so index and files agree
                failed = entries_dir / f".tmp-{entry_id}-{uuid.uuid4().hex[:8]}"
                os.replace(final, failed)
                os.replace(trash, final)
                shutil.rmtree(failed, ignore_errors=True)
            raise
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
        progress(1.0, f"{name}: added as {entry_id}")
        return entry

    def remove(self, entry_id: str) -> None:
        self.get(entry_id)
        del self._entries[entry_id]
        self._models.pop(entry_id, None)
        self._write_index()  # index first: a crash now leaves only an orphan folder, which check reports
        shutil.rmtree(self.root / ENTRIES_DIR / entry_id, ignore_errors=True)

    def _write_index(self) -> None:
        atomic.write_json(self.root / INDEX_NAME, {
            "schema_version": SCHEMA_VERSION,
            "generator": "AR Scene Author",
            "entries": [e.to_dict() for e in self._entries.values()],
        })
        self._repeated = {}  # the index now lists each id once

    # ------------------------------------------------------------ checking
    def check(self) -> list[Problem]:
        """Verify every entry's files and hashes, and find folders the index does not know."""
        problems = []
        for e in self._entries.values():
            repair = self.repair_hint(e)
            if e.id in self._repeated:
                at = ", ".join(f"entries[{i}]" for i in self._repeated[e.id])
                problems.append(Problem(e.id, INDEX_NAME, f"the id is listed {len(self._repeated[e.id])} times ({at}); "
                                        "the last record is the one used", repair))
            for role in ("mesh", "occluder", "proxy", "points", "thumbnail"):
                if not e.paths(role):
                    problems.append(Problem(e.id, f"{ENTRIES_DIR}/{e.id}", f"the index lists no {role} file", repair))
            for f in e.files:
                path = self.root / f.path
                if not path.is_file():
                    problems.append(Problem(e.id, f.path, "missing", repair))
                elif sha256_file(path) != f.sha256:
                    problems.append(Problem(e.id, f.path, "changed since it was added (sha256 mismatch)", repair))
        entries_dir = self.root / ENTRIES_DIR
        if entries_dir.is_dir():
            for child in sorted(entries_dir.iterdir()):
                if child.name not in self._entries:
                    what = ("left by an interrupted add" if child.name.startswith((".tmp-", ".old-"))
                            else "not in the index (an add or remove was interrupted?)")
                    problems.append(Problem(None, f"{ENTRIES_DIR}/{child.name}", f"orphan folder {what}",
                                            "delete the folder, or add its object again"))
        return problems

    def repair_hint(self, e: GalleryEntry) -> str:
        """The `gallery add` that rebuilds `e` as it is (same id, name, size, up axis, symmetry and proxy), or its
        removal."""
        found = Path(e.source_file).is_file()
        args = ["gallery", "add", e.source_file if found else "FILE", "--gallery", str(self.root), "--name", e.name,
                "--id", e.id]
        args += ["--size-m", f"{e.size_m:.9g}"] if e.unit == "scaled" else ["--unit", e.unit]
        args.append(f"--up={e.up_axis}")  # argparse takes `--up -Y` for two flags
        if e.symmetry != "none":
            args += ["--symmetry", e.symmetry]
        if e.proxy_method == "convex-hull":  # chosen, or V-HACD's fallback: either way what the rebuild gives
            args += ["--proxy", "hull"]
        args.append("--replace")
        source = "" if found else f", FILE being its source mesh ({e.source_file!r} is not a file here)"
        return (f"re-run {shlex.join(args)}{source}; "
                f"or remove it: {shlex.join(['gallery', 'remove', e.id, '--gallery', str(self.root)])}")

    # ------------------------------------------------------------ fitting data
    def load_model(self, entry_id: str) -> GalleryModel:
        if entry_id in self._models:
            return self._models[entry_id]
        e = self.get(entry_id)
        path = self.root / e.path("points")
        try:
            with np.load(path) as data:
                model = GalleryModel(
                    entry=e, points=data["points"].astype(np.float64), normals=data["normals"].astype(np.float64),
                    stable_transforms=data["stable_transforms"], stable_probs=data["stable_probs"],
                    center=data["center"], center_mass=data["center_mass"], extents=data["extents"],
                    area_m2=float(data["area_m2"]),
                    occluder_path=self.root / e.path("occluder"),
                    solid=SolidGrid(np.unpackbits(data["solid_bits"])[: int(np.prod(data["solid_shape"]))]
                                    .reshape(data["solid_shape"]).astype(bool), data["solid_origin"],
                                    float(data["solid_pitch"])))
        except (OSError, KeyError, ValueError) as exc:
            raise GalleryError(f"entry {entry_id!r}: cannot read {e.path('points')} ({exc}): "
                               f"{self.repair_hint(e)}") from exc
        self._models[entry_id] = model
        return model
