"""Floor and table planes re-fitted to the phone's depth maps.

The sparse cloud holds a few hundred noisy points on a table top; LiDAR measures it with thousands per
frame. A support plane a few millimetres off moves every shadow catcher, holdout slab and resting virtual
object with it, and cuts (or pads) the bottom of every occluder fused on it (orbit_960d: the sparse table
plane 5 mm high cut 10 % off a 5 cm foam brick). Each support is re-fitted to the depth points near it and
over its outline; walls keep their sparse fit (they only bound occluder slabs).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .camera import Intrinsics
from .depth_fusion import pixel_points, spread_frames
from .occluders import plane_basis
from .planes import Plane, plane_outline, robust_fit_plane

#: Depth points this close to a plane (metres), and over its outline grown by OUTLINE_MARGIN_M, are its
#: candidates; the robust fit then weighs off what stands on it (an object's lowest centimetres). The fit is
#: repeated around its last result until it settles (a sparse plane off by more than the band, or tilted, only
#: crosses part of the measured surface: orbit_320's floor, 3.6 cm low and 1 deg off, took three rounds).
BAND_M = 0.03
#: How far beyond the sparse outline the depth may extend a plane (the sparse cloud rarely reaches a table's
#: corners); its new outline is then traced from the depth points on it (planes.plane_outline).
OUTLINE_MARGIN_M = 0.25
MAX_ROUNDS = 5
#: Refits that would move or turn a plane more than this are another surface, not the same one measured better.
MAX_SHIFT_M = 0.10
MAX_TILT_DEG = 2.0
MIN_POINTS = 500
#: Points kept per plane (a fit needs no more).
MAX_POINTS = 200_000
#: ARKit confidence a pixel needs: flat interiors are high confidence, edges and far pixels are not.
MIN_CONFIDENCE = 2


@dataclass
class PlaneRefit:
    """How one plane moved: along its normal at its outline's centre (metres), and its turn (degrees)."""

    label: str
    points: int
    shift_m: float
    tilt_deg: float

    def to_report(self) -> dict:
        return {"label": self.label, "depth_points": self.points, "shift_m": round(self.shift_m, 5),
                "tilt_deg": round(self.tilt_deg, 4)}


def refit_supports(planes: list[Plane], depths, confidences, intrinsics: Intrinsics, cameras: list,
                   m_per_unit: float) -> tuple[list[Plane], list[PlaneRefit]]:
    """Planes (world units) with each floor and table re-fitted to the depth maps, and what moved.

    depths/confidences: sequences of depth maps (metres, NaN = none) and confidence maps (or None);
    cameras: world_from_cv_cam per depth map in world units (None: no camera); m_per_unit: the depth's
    metres per world unit. Planes the depth does not measure well enough are returned unchanged."""
    chosen = spread_frames(cameras)
    supports = [i for i, p in enumerate(planes) if p.label in ("floor", "table")]
    if not chosen or not supports:
        return list(planes), []
    gathered = {i: [] for i in supports}
    masks = {i: outline_mask(planes[i], m_per_unit) for i in supports}
    for k in chosen:
        pts = depth_world_points(depths[k], None if confidences is None else confidences[k], intrinsics, cameras[k],
                            m_per_unit)
        for i in supports:
            p = planes[i]
            near = np.abs(pts @ p.normal + p.offset) * m_per_unit < MAX_SHIFT_M + BAND_M
            near[near] = masks[i](pts[near])
            gathered[i].append(pts[near])
    out, moved = list(planes), []
    for i in supports:
        pts = np.concatenate(gathered[i])
        if len(pts) < MIN_POINTS:
            continue
        pts = pts[:: int(np.ceil(len(pts) / MAX_POINTS))]
        p = planes[i]
        normal, offset, used = p.normal, p.offset, 0
        for _ in range(MAX_ROUNDS):
            band = pts[np.abs(pts @ normal + offset) * m_per_unit < BAND_M]
            if len(band) < MIN_POINTS:
                break
            previous = normal * offset
            normal, offset = robust_fit_plane(band)
            if normal @ p.normal < 0:
                normal, offset = -normal, -offset
            used = len(band)
            if np.linalg.norm(normal * offset - previous) * m_per_unit < 1e-4:
                break
        if not used:
            continue
        centre = p.polygon.mean(axis=0)
        shift_m = float(-(normal @ centre + offset) * m_per_unit)  # signed, along the normal, at the outline's centre
        tilt = float(np.degrees(np.arccos(np.clip(normal @ p.normal, -1.0, 1.0))))
        if abs(shift_m) > MAX_SHIFT_M or tilt > MAX_TILT_DEG:
            continue
        polygon, area = plane_outline(band, normal, offset)
        out[i] = replace(p, normal=normal, offset=float(offset), polygon=polygon, area_m2=area)
        moved.append(PlaneRefit(p.label, used, shift_m, tilt))
    return out, moved


def depth_world_points(depth, confidence, intr: Intrinsics, world_from_cv_cam, m_per_unit: float) -> np.ndarray:
    """(N, 3) world points (world units) of a depth map's confident pixels."""
    depth = np.asarray(depth, np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    if confidence is not None:
        valid &= np.asarray(confidence) >= MIN_CONFIDENCE
    return pixel_points(depth.astype(np.float64) / m_per_unit, valid, intr, world_from_cv_cam)[2]


def outline_mask(plane: Plane, m_per_unit: float, cell_m: float = 0.01):
    """points (N, 3) → whether each lies over the plane's outline grown by OUTLINE_MARGIN_M (a raster in the plane)."""
    basis = plane_basis(plane.normal)
    cell = cell_m / m_per_unit
    margin = OUTLINE_MARGIN_M / m_per_unit
    uv = plane.polygon @ basis.T
    lo = uv.min(axis=0) - margin - cell
    size = np.ceil((uv.max(axis=0) + margin + cell - lo) / cell).astype(int) + 1
    raster = np.zeros((size[1], size[0]), np.uint8)
    cv2.fillPoly(raster, [np.rint((uv - lo) / cell).astype(np.int32).reshape(-1, 1, 2)], 1)
    grow = int(np.ceil(margin / cell))
    raster = cv2.dilate(raster, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1)))

    def inside(points: np.ndarray) -> np.ndarray:
        ij = np.rint((points @ basis.T - lo) / cell).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < size[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < size[1])
        res = np.zeros(len(points), bool)
        res[ok] = raster[ij[ok, 1], ij[ok, 0]] > 0
        return res

    return inside
