"""Object symmetry: the string encoding stored in gallery.json and the rotations it stands for.

Encoding: ``"none"``, or one or more comma-separated terms

- ``"rotational:AXIS"`` — continuous symmetry about AXIS (a can: ``rotational:Z``);
- ``"n-fold:AXIS:N"`` — the object looks the same after turning by 360°/N about AXIS (a square box: ``n-fold:Z:4``);

AXIS is X, Y or Z of the entry's mesh frame (mesh.ply, metres, Z-up), or a direction in that frame written
``x/y/z`` (a scan whose box is not aligned with its file's axes: ``n-fold:0.669/0.743/0:2``); every axis passes
through the centre of the mesh's axis-aligned bounding box (``GalleryModel.center``). Example:
``"n-fold:Z:2,n-fold:X:2"`` for a rectangular box. Fitting uses the symmetry to skip equivalent yaw angles and
to warn that the yaw of a rotationally symmetric object is not determined; the benchmark measures rotation
error up to it.
"""
from __future__ import annotations

import numpy as np
import trimesh

from .errors import GalleryError

AXES = {"X": np.array([1.0, 0.0, 0.0]), "Y": np.array([0.0, 1.0, 0.0]), "Z": np.array([0.0, 0.0, 1.0])}

#: Continuous symmetries are sampled at this many steps when a finite rotation set is needed.
CONTINUOUS_STEPS = 72


def _parse_axis(text: str) -> np.ndarray | None:
    """X/Y/Z, or a direction x/y/z (normalised); None if neither."""
    if text.upper() in AXES:
        return AXES[text.upper()]
    try:
        a = np.array([float(v) for v in text.split("/")])
    except ValueError:
        return None
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
        return None
    return a / np.linalg.norm(a)


def _axis_text(a: np.ndarray) -> str:
    for name, basis in AXES.items():
        if abs(float(a @ basis)) > 1.0 - 1e-9:
            return name
    a = a if a[np.argmax(np.abs(a))] > 0 else -a  # a turn about -a is a turn about a
    return "/".join(f"{v:.3f}".rstrip("0").rstrip(".") if abs(v) >= 5e-4 else "0" for v in a)


def parse_symmetry(text: str) -> list[tuple[str, np.ndarray, int]]:
    """Terms of a symmetry string as (kind, unit axis, order); order 0 means continuous. Raises GalleryError."""
    text = (text or "none").strip()
    if text.lower() == "none":
        return []
    terms = []
    for raw in text.split(","):
        parts = raw.strip().split(":")
        kind = parts[0].lower()
        axis = _parse_axis(parts[1]) if len(parts) >= 2 else None
        if kind == "rotational" and len(parts) == 2 and axis is not None:
            terms.append(("rotational", axis, 0))
        elif kind == "n-fold" and len(parts) == 3 and axis is not None and parts[2].isdigit() and int(parts[2]) >= 2:
            terms.append(("n-fold", axis, int(parts[2])))
        else:
            raise GalleryError(
                f"bad symmetry {raw.strip()!r}: use 'none', 'rotational:AXIS' or 'n-fold:AXIS:N' (AXIS X/Y/Z or a "
                "direction x/y/z, N ≥ 2), comma-separated for several")
    return terms


def normalise_symmetry(text: str) -> str:
    terms = parse_symmetry(text)
    if not terms:
        return "none"
    return ",".join(f"rotational:{_axis_text(a)}" if k == "rotational" else f"n-fold:{_axis_text(a)}:{n}"
                    for k, a, n in terms)


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def symmetry_rotations(text: str, continuous_steps: int = CONTINUOUS_STEPS) -> np.ndarray:
    """(G, 3, 3) rotations (about the bounding-box centre) under which the object looks the same; identity first."""
    gens = []
    for kind, axis, order in parse_symmetry(text):
        n = continuous_steps if kind == "rotational" else order
        gens.append([axis_rotation(axis, 2.0 * np.pi * i / n) for i in range(n)])
    group = [np.eye(3)]
    for gen in gens:  # products of the terms' cyclic groups (closure is enough for the encodings above)
        group = [g @ r for g in group for r in gen]
    out: list[np.ndarray] = []
    for g in group:
        if not any(np.abs(g - h).max() < 1e-6 for h in out):
            out.append(g)
    return np.array(out)


def continuous_axes(text: str) -> list[np.ndarray]:
    """Axes of continuous symmetry (yaw about them is not observable)."""
    return [a for k, a, _ in parse_symmetry(text) if k == "rotational"]


def fold_about(text: str, axis: np.ndarray, tol_deg: float = 5.0) -> int:
    """How many equivalent turns about `axis` the symmetry has (0 = continuous, 1 = none)."""
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    best = 1
    for kind, a, n in parse_symmetry(text):
        if abs(abs(float(a @ axis)) - 1.0) < 1.0 - np.cos(np.radians(tol_deg)):
            if kind == "rotational":
                return 0
            best = max(best, n)
    return best


def rotation_error_deg(r_est: np.ndarray, r_true: np.ndarray, symmetry: str = "none") -> float:
    """Angle of r_true⁻¹·r_est, minimised over the object's symmetry rotations (mesh-frame rotations)."""
    return min(_angle_deg(r_true, r_est @ g.T) for g in symmetry_rotations(symmetry, continuous_steps=360))


def detect_symmetry(points: np.ndarray, tree, center: np.ndarray, tolerance_m: float) -> str:
    """Near-symmetries of a mesh about its X/Y/Z axes and its principal axes through `center`, in the same encoding.

    A turn counts when the turned surface samples (re-centred) lie on average within `tolerance_m` of the surface: below the
    noise of a sparse cloud, so a fit cannot tell those poses apart (BOP-style symmetry detection). Scans are often
    not aligned with their file's axes (YCB's gelatin box and potted meat can stand ~50° off them), so the axes of
    the samples' minimum-volume box are tried too, unless a symmetry found already implies their turns.
    """
    sample = np.asarray(points)[:: max(1, len(points) // 2000)] - center
    terms = []

    def same(axis: np.ndarray, n: int) -> bool:
        turned = sample @ axis_rotation(axis, 2.0 * np.pi / n).T + center
        for _ in range(4):  # let the axis shift: scans are rarely centred exactly on their bounding box
            d, i = tree.query(turned)
            turned += np.mean(tree.data[i] - turned, axis=0)
        return float(np.mean(tree.query(turned)[0])) <= tolerance_m

    for axis in _candidate_axes(sample):
        half_turn = axis_rotation(axis, np.pi)
        if (len(terms) and not any(np.array_equal(axis, b) for b in AXES.values())
                and any(_angle_deg(g, half_turn) < 5.0 for g in symmetry_rotations(",".join(terms)))):
            continue  # a box axis whose half turn the terms imply (a can's flip about a tilted horizontal axis)
        name = _axis_text(axis)
        if same(axis, 8) and same(axis, 3):
            terms.append(f"rotational:{name}")
        elif same(axis, 4):
            terms.append(f"n-fold:{name}:4")
        elif same(axis, 2):
            terms.append(f"n-fold:{name}:2")
    return ",".join(terms) or "none"


def _candidate_axes(sample: np.ndarray, min_deg: float = 5.0) -> list[np.ndarray]:
    """X, Y, Z, then the axes of the samples' minimum-volume box that are more than min_deg from all of those."""
    to_box, _ = trimesh.bounds.oriented_bounds(sample)
    axes = list(AXES.values())
    for a in to_box[:3, :3]:  # rows: the box's axes in the mesh frame
        if all(abs(float(a @ b)) < np.cos(np.radians(min_deg)) for b in axes):
            axes.append(a / np.linalg.norm(a))
    return axes


def _angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Angle of the rotation r_a⁻¹·r_b."""
    return float(np.degrees(np.arccos(np.clip((np.trace(r_a.T @ r_b) - 1.0) / 2.0, -1.0, 1.0))))


def combine_symmetry(*texts: str) -> str:
    """Union of symmetry strings (for measuring rotation error up to declared and detected symmetry)."""
    terms = [t for text in texts for t in normalise_symmetry(text).split(",") if t != "none"]
    return ",".join(dict.fromkeys(terms)) or "none"
