"""The unseen back of an object fused from depth, completed by central symmetry.

A phone that orbits part way round an object never sees its back, and free space carves only the wedge
outside its silhouettes; what remains behind the measured skin is a guess. Most things on a table are
centrally symmetric in their horizontal cross-sections (cans, bottles, boxes, capsules, lying or standing),
and for such a shape the midpoint of its width across any view lies on the line of sight through its
centre: views spread some 20° (three at least) place the centre, and the skin reflected through it is the
back.
Shapes that are not symmetric give lines that miss a common point, or a reflection that lands where the
views saw empty space, and are left to the caller's own bound.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

#: The views' directions must spread enough to place the centre along them: the smaller eigenvalue of their
#: across-directions' scatter over the larger (0.01: views spanning about 20°).
MIN_SPREAD = 0.01
#: How far (metres, RMS) the views' midpoint lines may miss the centre before the shape counts as asymmetric.
MAX_MISS_M = 0.006
#: Largest share of the reflected skin that may land in space the views saw empty.
MAX_IN_FREE = 0.1


def symmetry_centre(across_xy: np.ndarray, mid_m: np.ndarray, away_xy: np.ndarray) -> np.ndarray | None:
    """The horizontal point (2,) whose coordinate along each view's across-direction `across_xy` (K, 2) best
    matches that view's width midpoint `mid_m` (K,), moved one standard error of its least-squares fit
    toward `away_xy` (the views' mean direction, away from the cameras) along its least certain axis: the
    reflected back moves twice as far as the centre, and too short a back is the worse error (the layers
    are grown by a voxel on top; two standard errors left rounded box backs 1-2 cm deep). None when the
    views cannot place it (fewer than three, too little spread) or their lines miss it by more than
    MAX_MISS_M (not a symmetric shape)."""
    a = np.asarray(across_xy, float).reshape(-1, 2)
    b = np.asarray(mid_m, float).reshape(-1)
    if len(a) < 3:
        return None
    scatter, axes = np.linalg.eigh(a.T @ a)
    if scatter[0] < MIN_SPREAD * scatter[1]:
        return None
    centre = np.linalg.lstsq(a, b, rcond=None)[0]
    rms = float(np.sqrt(np.mean((a @ centre - b) ** 2)))
    if rms > MAX_MISS_M:
        return None
    loose = axes[:, 0] * np.sign(axes[:, 0] @ np.asarray(away_xy, float) or 1.0)
    return centre + rms / np.sqrt(scatter[0]) * loose


def reflected_indices(skin: np.ndarray, axis_ij: np.ndarray) -> np.ndarray:
    """(N, 3) voxel indices of the skin's voxels reflected, layer by layer, through the symmetry axis, which
    crosses layer k at axis_ij[k] ((nz, 2), voxel units)."""
    ijk = np.argwhere(skin).astype(float)
    ijk[:, :2] = 2.0 * np.asarray(axis_ij, float)[ijk[:, 2].astype(np.int64)] - ijk[:, :2]
    return np.rint(ijk).astype(np.int64)


def share_in_free(reflected: np.ndarray, seen_free: np.ndarray) -> float:
    """Share of the reflected voxels (inside the grid) that land in seen-empty space a voxel clear of anything
    else (reflections of a symmetric skin scatter by a voxel about its true back)."""
    clear = ndimage.binary_erosion(seen_free, structure=np.ones((3, 3, 1), bool), border_value=1)
    inside = np.all((reflected >= 0) & (reflected < np.array(seen_free.shape)), axis=1)
    if not inside.any():
        return 1.0
    r = reflected[inside]
    return float(clear[r[:, 0], r[:, 1], r[:, 2]].mean())


def completed_sections(skin: np.ndarray, axis_ij: np.ndarray, grow_voxels: int = 1) -> np.ndarray:
    """Voxel mask of each horizontal layer's convex hull of the skin and its reflection through the axis
    (`reflected_indices`; the layers next to it included), grown by `grow_voxels`. Layers with too little
    skin get the hull of the whole skin and its reflection."""
    out = np.zeros(skin.shape, bool)
    reflected = reflected_indices(skin, axis_ij)
    ijk = np.argwhere(skin)
    both = np.concatenate([ijk, reflected])
    whole = _hull_mask(both[:, :2], skin.shape[:2])
    for k in range(skin.shape[2]):
        near = both[np.abs(both[:, 2] - k) <= 1]
        out[:, :, k] = _hull_mask(near[:, :2], skin.shape[:2]) if len(near) >= 6 else whole
    if grow_voxels:
        out = ndimage.binary_dilation(out, structure=np.ones((3, 3, 1), bool), iterations=grow_voxels)
    return out


def _hull_mask(ij: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    mask = np.zeros(shape, np.uint8)
    if len(ij):
        hull = cv2.convexHull(ij[:, ::-1].astype(np.int32))  # OpenCV points are (column, row)
        cv2.fillConvexPoly(mask, hull, 1)
    return mask.astype(bool)
