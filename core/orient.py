"""World frame for the solved scene: which way is up, where the floor is, and how big a unit is.

The new world is Blender's: Z up, the floor (or lowest support plane) at z = 0, the
origin on the floor where the first camera's optical axis meets it (below the first
camera when the axis misses the floor), and the first camera looking along +Y.
Metric scale comes from the best source the caller has, in this order: a fitted
gallery object of known size, a distance the user typed between two points, a plane
of known area, the phone's metric poses, and last a default average camera height of
1.4 m above the floor (a hand-held phone). The report says which one was used. (The pipeline fits the gallery at the phone's
scale when it has one, and only lets fits set the scale otherwise: `pipeline.MEASURED_SCALES`.)
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .planes import Plane, label_planes, plane_height, up_from_planes

#: Average height of a hand-held phone above the floor, used only when nothing else sets the scale.
DEFAULT_CAMERA_HEIGHT_M = 1.4

SCALE_SOURCES = ("gallery_object", "user_distance", "plane_size", "sidecar_poses", "camera_height",
                 "default_camera_height")


@dataclass
class ScaleHint:
    """Whatever is known about metric scale; `orient_scene` uses the best one present.

    gallery_m_per_unit: from fitting a scanned object of known size.
    point_a, point_b, distance_m: two points in reconstruction units and their true distance.
    plane_index, plane_area_m2: a detected plane (index into `planes`) of known area.
    sidecar_cam_centres_m: (F, 3) metric camera centres from the phone, one per pose.
    camera_height_m: the cameras' mean height over the floor as the user knows it (the default's place).
    """

    gallery_m_per_unit: float | None = None
    point_a: np.ndarray | None = None
    point_b: np.ndarray | None = None
    distance_m: float | None = None
    plane_index: int | None = None
    plane_area_m2: float | None = None
    sidecar_cam_centres_m: np.ndarray | None = None
    camera_height_m: float | None = None


@dataclass
class Orientation:
    """A similarity `new_from_old` (rotation times scale, then translation) and where it came from."""

    new_from_old: np.ndarray
    up: np.ndarray  # up in the old frame
    up_source: str
    scale_m_per_unit: float
    scale_source: str
    floor_plane: int | None
    warnings: list[str] = field(default_factory=list)

    def to_report(self) -> dict:
        return {
            "up": {"vector": [float(v) for v in self.up], "source": self.up_source},
            "scale": {"value": float(self.scale_m_per_unit), "source": self.scale_source},
        }


def camera_up_vectors(world_from_cv_cam: np.ndarray) -> np.ndarray:
    """World directions of each camera's Blender +Y (image up), i.e. the OpenCV camera's -Y."""
    poses = np.asarray(world_from_cv_cam, dtype=np.float64).reshape(-1, 4, 4)
    return -poses[:, :3, 1]


def _unit(v) -> np.ndarray | None:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = np.linalg.norm(v)
    return v / n if np.isfinite(n) and n > 1e-12 else None


def estimate_up(planes, cam_up_vectors=None, gravity=None, cam_right_vectors=None) -> tuple[np.ndarray, str]:
    """World up vector and its source.

    gravity (pointing down) wins when given. Otherwise the family of parallel planes
    that best fits a hand-held camera is up: its normal within 75 deg of the cameras'
    average up (60 deg without right vectors; phones tilt a lot but stay upright) and, when `cam_right_vectors`
    (F, 3) are given, perpendicular to the cameras' right axes (phones barely roll);
    among those the largest area times alignment wins. Walls then tighten it (up is
    perpendicular to them). With walls only, the camera estimate is made perpendicular
    to them; with no planes, the cameras alone give it.
    """
    g = _unit(gravity) if gravity is not None else None
    if g is not None:
        return -g, "gravity"
    cam = None
    if cam_up_vectors is not None and len(np.asarray(cam_up_vectors)):
        cam = _unit(np.asarray(cam_up_vectors, dtype=np.float64).reshape(-1, 3).mean(axis=0))
    rights = None
    if cam_right_vectors is not None and len(np.asarray(cam_right_vectors)):
        rights = np.asarray(cam_right_vectors, dtype=np.float64).reshape(-1, 3)
    planes = list(planes or [])
    if cam is None:
        if planes:
            corners = np.concatenate([p.polygon for p in planes])
            up, _ = up_from_planes(planes, corners)
            return up, "planes"
        return np.array([0.0, 0.0, 1.0]), "default"

    best, best_score = None, 0.0
    max_tilt_deg = 75.0 if rights is not None else 60.0  # without the roll test, be stricter
    for family in _families(planes):
        ref = family[0].normal * (1.0 if family[0].normal @ cam >= 0 else -1.0)
        if ref @ cam < np.cos(np.radians(max_tilt_deg)):
            continue
        if rights is not None and np.median(np.abs(rights @ ref)) > np.sin(np.radians(20.0)):
            continue  # the cameras would all be rolled by more than 20 deg
        score = sum(p.area_m2 for p in family) * float(ref @ cam)
        if score > best_score:
            best, best_score = (family, ref), score
    if best is not None:
        family, ref = best
        up0 = _unit(sum(p.area_m2 * p.normal * np.sign(p.normal @ ref) for p in family))
        walls = [p for p in planes if abs(p.normal @ up0) < np.sin(np.radians(10.0))]
        scatter = sum(p.area_m2 * np.outer(p.normal, p.normal) for p in family)
        scatter = scatter - sum(0.5 * p.area_m2 * np.outer(p.normal, p.normal) for p in walls)
        up = np.linalg.eigh(scatter)[1][:, -1]
        return (up if up @ cam > 0 else -up), "planes+camera"

    if rights is not None:
        evals, evecs = np.linalg.eigh(rights.T @ rights)
        if evals[1] > 10.0 * evals[0]:  # the cameras turned: up is what all right axes avoid
            cam = evecs[:, 0] if evecs[:, 0] @ cam > 0 else -evecs[:, 0]
    walls = [p for p in planes if abs(p.normal @ cam) < np.sin(np.radians(35.0))]
    if walls:
        normals = np.array([p.normal for p in walls])
        _, sv, vt = np.linalg.svd(normals)
        if len(sv) >= 2 and sv[1] > 0.5:  # two non-parallel walls fix up up to its sign
            up = vt[2]
        else:
            up = _unit(cam - (cam @ vt[0]) * vt[0])
        return (up if up @ cam > 0 else -up), "walls+camera"
    return cam, "camera"


def _families(planes) -> list[list[Plane]]:
    """Planes grouped by parallel normals (within 10 deg), largest plane first in each group."""
    families: list[list[Plane]] = []
    for plane in sorted(planes, key=lambda p: -p.area_m2):
        for family in families:
            if abs(family[0].normal @ plane.normal) > np.cos(np.radians(10.0)):
                family.append(plane)
                break
        else:
            families.append([plane])
    return families


def _rotation_z_from(up: np.ndarray, forward: np.ndarray | None) -> np.ndarray:
    """Rotation taking `up` to +Z and the horizontal part of `forward` to +Y."""
    f = None if forward is None else _unit(forward - (forward @ up) * up)
    if f is None:
        helper = np.eye(3)[np.argmin(np.abs(up))]
        f = _unit(helper - (helper @ up) * up)
    return np.stack([np.cross(f, up), f, up])  # rows: the new axes in old coordinates


def orient_scene(points_xyz, planes, world_from_cv_cam, scale: ScaleHint | None = None,
                 gravity=None, up=None) -> Orientation:
    """Similarity to the Z-up, floor-at-zero, metric world (see the module docstring).

    gravity: (3,) world vector pointing down from a sidecar; up: a known up (skips estimation).
    """
    points = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    poses = np.asarray(world_from_cv_cam, dtype=np.float64).reshape(-1, 4, 4)
    planes = list(planes or [])
    warnings: list[str] = []
    if up is not None:
        up, up_source = _unit(up), "given"
    else:
        up, up_source = estimate_up(planes, camera_up_vectors(poses) if len(poses) else None, gravity,
                                    poses[:, :3, 0] if len(poses) else None)
    labelled = label_planes(planes, up)
    floor = next((i for i, p in enumerate(labelled) if p.label == "floor"), None)
    if floor is not None:
        floor_h = plane_height(labelled[floor], up)
    elif len(points):
        floor_h = float(np.percentile(points @ up, 1))
        warnings.append("no floor plane: z = 0 set at the lowest points (1st percentile)")
    elif len(poses):
        floor_h = float(np.mean(poses[:, :3, 3] @ up)) - 1.0
        warnings.append("no floor plane and no points: z = 0 set one unit below the cameras")
    else:
        floor_h = 0.0
        warnings.append("no floor plane, points or cameras: z = 0 kept")

    scale_m, scale_source = _scale(scale, labelled, poses, up, floor_h, warnings)

    forward = poses[0, :3, 2] if len(poses) else None
    if len(poses):
        c0, axis = poses[0, :3, 3], poses[0, :3, 2]
        height0 = float(c0 @ up - floor_h)
        along = float(axis @ up)
        t = -height0 / along if abs(along) > 1e-9 else -1.0
        if 0.0 < t < 50.0 * max(abs(height0), 1e-12):
            origin = c0 + t * axis
        else:
            origin = c0
            warnings.append("the first camera does not look at the floor: origin set below it")
        if forward is not None and np.linalg.norm(np.cross(forward, up)) < 1e-3:
            forward = -poses[0, :3, 1]  # looking straight down: its image top is "forward"
    elif floor is not None:
        origin = labelled[floor].polygon.mean(axis=0)
    elif len(points):
        origin = np.median(points, axis=0)
    else:
        origin = np.zeros(3)
    origin = origin - (origin @ up - floor_h) * up

    rotation = _rotation_z_from(up, forward)
    new_from_old = np.eye(4)
    new_from_old[:3, :3] = scale_m * rotation
    new_from_old[:3, 3] = -scale_m * rotation @ origin
    return Orientation(new_from_old, up, up_source, scale_m, scale_source, floor, warnings)


def _scale(hint: ScaleHint | None, planes: list[Plane], poses, up, floor_h, warnings) -> tuple[float, str]:
    """Metres per unit from the best source available (order of `SCALE_SOURCES`)."""
    hint = hint or ScaleHint()

    def usable(value, what) -> bool:
        if value is not None and np.isfinite(value) and value > 0:
            return True
        warnings.append(f"ignored {what}: it is not a positive finite number ({value})")
        return False

    if hint.gallery_m_per_unit is not None and usable(hint.gallery_m_per_unit, "gallery scale"):
        return float(hint.gallery_m_per_unit), "gallery_object"
    if hint.distance_m is not None and hint.point_a is not None and hint.point_b is not None:
        units = float(np.linalg.norm(np.asarray(hint.point_a, float) - np.asarray(hint.point_b, float)))
        if usable(units, "user distance (the two points coincide)") and usable(hint.distance_m, "user distance"):
            return float(hint.distance_m) / units, "user_distance"
    if hint.plane_index is not None and hint.plane_area_m2 is not None:
        if not 0 <= hint.plane_index < len(planes):
            warnings.append(f"ignored plane size: there is no plane {hint.plane_index}")
        elif usable(planes[hint.plane_index].area_m2, "plane size (the plane has no area)") \
                and usable(hint.plane_area_m2, "plane size"):
            return float(np.sqrt(hint.plane_area_m2 / planes[hint.plane_index].area_m2)), "plane_size"
    if hint.sidecar_cam_centres_m is not None:
        metric = np.asarray(hint.sidecar_cam_centres_m, dtype=np.float64).reshape(-1, 3)
        if len(metric) != len(poses) or len(poses) < 2:
            warnings.append(f"ignored sidecar poses: {len(metric)} centres for {len(poses)} cameras")
        else:
            ours = poses[:, :3, 3]
            spread = float(np.sqrt(np.sum((ours - ours.mean(axis=0)) ** 2)))
            if usable(spread, "sidecar poses (the cameras did not move)"):
                return float(np.sqrt(np.sum((metric - metric.mean(axis=0)) ** 2))) / spread, "sidecar_poses"
    given = hint.camera_height_m is not None and usable(hint.camera_height_m, "camera height")
    if len(poses):
        height = float(np.mean(poses[:, :3, 3] @ up) - floor_h)
        if height > 1e-12:
            if given:
                return float(hint.camera_height_m) / height, "camera_height"
            return DEFAULT_CAMERA_HEIGHT_M / height, "default_camera_height"
        warnings.append("the cameras are not above the floor: scale left at 1 m per unit")
    else:
        warnings.append("no cameras and no scale hint: scale left at 1 m per unit")
    return 1.0, "default_camera_height"


def transform_plane(plane: Plane, new_from_old: np.ndarray) -> Plane:
    """The plane in the new frame of a similarity (normal rotated, offset and area scaled)."""
    m = np.asarray(new_from_old, dtype=np.float64)
    scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
    rotation, t = m[:3, :3] / scale, m[:3, 3]
    normal = rotation @ plane.normal
    return replace(
        plane,
        normal=normal,
        offset=float(scale * plane.offset - normal @ t),
        polygon=plane.polygon @ m[:3, :3].T + t,
        area_m2=float(plane.area_m2 * scale**2),
    )


def relabel_planes(planes, up=(0.0, 0.0, 1.0), threshold: float = 0.0) -> list[Plane]:
    """Labels in the oriented frame (floor = lowest large horizontal, table above it, wall, other)."""
    return label_planes(planes, up, threshold)


def floor_alignment(normal: np.ndarray, offset: float, camera_centres: np.ndarray) -> np.ndarray:
    """Similarity (rigid) that puts the plane at z = 0 with the cameras above it."""
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    if len(camera_centres) and np.mean(camera_centres @ n + offset) < 0:
        n, offset = -n, -offset
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(n, z), float(n @ z)
    if np.linalg.norm(v) < 1e-12:
        rot = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        rot = np.eye(3) + k + k @ k / (1.0 + c)
    m = np.eye(4)
    m[:3, :3] = rot
    m[2, 3] = offset  # a point x on the plane has n·x = −offset, so its new height is n·x + offset = 0
    return m
