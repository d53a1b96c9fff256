"""Occluders for unknown objects fused from the phone's depth maps, seen through the refined camera track.

A sparse cluster is a thin sample of an object, so the height field built from it is a guess; a LiDAR phone
measured the object's visible surface in every depth frame. The depth frames are matched to video frames by
the sidecar alignment's clock offset, placed with the reconstruction's (refined, oriented) cameras, and fused
in a TSDF volume over the object's box (core.depth_fusion), closed on the plane it stands on.

Depth is metric in the phone's scale; the scene's world units are metres by its best scale source (a gallery
object may set it), so the fusion runs in the phone's metres (the world scaled by the phone-measured metres
per world unit) and the mesh is brought back.
"""
from __future__ import annotations

import numpy as np

from scipy import ndimage

from .depth_fusion import OBJECT_MIN_HEIGHT_M, fuse_volume, lazy_maps, spread_frames
from .errors import SidecarError
from .occluders import OccluderMesh
from .reconstruction import Reconstruction
from .sidecar_align import Alignment
from .sidecars import DepthFrames

#: The fused box is the object's box grown by this much (metres) on every side but the bottom: a sparse
#: cluster rarely reaches the object's outline.
BOX_MARGIN_M = 0.03
#: Larger boxes (metres, largest side, before growing) are a scatter of stray points rather than an object: the
#: fused volume would take in whole walls and furniture, so they keep the sparse occluder.
MAX_OBJECT_M = 1.5
#: Voxel size for hand-sized objects (metres); larger boxes (furniture) get larger voxels, at most this many.
VOXEL_M = 0.005
MAX_BOX_VOXELS = 500_000
#: Measured skins and fused solids smaller than this (voxels, and cubic metres) are depth noise, not objects.
MIN_SKIN_VOXELS = 8
MIN_SKIN_M3 = 2e-6


def depth_cameras(depth: DepthFrames, alignment: Alignment, rec: Reconstruction) -> list[np.ndarray | None]:
    """world_from_cv_cam of the video frame each depth frame was taken with (None: no registered frame within
    half a frame interval of its timestamp, on the sidecar clock shifted by the alignment's offset)."""
    frame_times = np.asarray(alignment.frame_times_s, float) + alignment.offset_s
    half_step = 0.5 * float(np.median(np.diff(frame_times))) if len(frame_times) > 1 else np.inf
    pose_of = {int(f): p for f, p in zip(rec.frames, rec.world_from_cv_cam)}
    cameras = []
    for t in np.asarray(depth.timestamps_s, float):
        k = int(np.argmin(np.abs(frame_times - t)))
        frame = int(alignment.frames[k])
        cameras.append(pose_of.get(frame) if abs(frame_times[k] - t) <= half_step else None)
    return cameras


def _metric_camera(world_from_cam: np.ndarray, m_per_unit: float) -> np.ndarray:
    cam = np.array(world_from_cam, float)
    cam[:3, 3] *= m_per_unit
    return cam


def fused_object_occluders(depth: DepthFrames, cameras: list, bbox_world, support_plane, m_per_unit: float,
                           name: str, reasons: list[str] | None = None, planes=()) -> list[OccluderMesh]:
    """Closed occluders fused from depth inside the object's grown box: one per object the depth shows there
    (a sparse cluster often holds several standing close), or none (the reason appended).

    support_plane: (normal, offset) in world units, normal pointing up out of the plane, or None; planes: every
    detected plane as (normal, offset) in world units — the space a view sees hidden behind a table top or a
    wall is not an object's inside (a cluster under a table would otherwise fill down to the floor). The box is
    fused once to find the objects' measured skins; each skin is then fused again in its own box, where
    only its own pixels bound its unseen back (core.depth_fusion)."""
    lo, hi = (np.asarray(b, float) * m_per_unit for b in bbox_world)
    if float(np.max(hi - lo)) > MAX_OBJECT_M:
        _say(reasons, f"{name}: not fused from depth: its points span {float(np.max(hi - lo)):.1f} m, more than "
                      f"an object ({MAX_OBJECT_M} m)")
        return []
    lo, hi = lo - BOX_MARGIN_M, hi + BOX_MARGIN_M
    plane = None
    if support_plane is not None:
        normal = np.asarray(support_plane[0], float)
        plane = (normal, float(support_plane[1]) * m_per_unit)
        if abs(normal[2]) > 0.9:  # the box reaches 2 cm below the plane the object stands on (world z up)
            lo[2] = min(lo[2], -plane[1] / normal[2] - 0.02)
    chosen = set(spread_frames(cameras))
    scaled = [_metric_camera(cam, m_per_unit) if i in chosen else None for i, cam in enumerate(cameras)]
    depths, confidences = lazy_maps(depth)
    thin = [(np.asarray(n, float), float(d) * m_per_unit) for n, d in planes]

    def fuse(box_lo, box_hi, is_object=None):
        voxel_m = max(VOXEL_M, float(np.cbrt(np.prod(box_hi - box_lo) / MAX_BOX_VOXELS)))
        return fuse_volume(depths, depth.intrinsics, scaled, (box_lo, box_hi), voxel_m, 3.0 * voxel_m, confidences,
                           support_plane=plane, is_object=is_object, thin_planes=thin)

    try:
        whole = fuse(lo, hi)
        skins = _object_skins(whole) if plane is not None else []
        if plane is not None and not skins:
            _say(reasons, f"{name}: nothing the depth maps measured in its box stands "
                          f"{OBJECT_MIN_HEIGHT_M * 100:.0f} cm above its support")
            return []
        if not skins:  # no plane to stand on: the box's closed surface as a whole
            parts = [(whole, None)]
        else:
            parts = []
            for skin in skins:
                box_lo, box_hi = _skin_box(whole, skin, lo, hi)
                near_skin = _voxel_lookup(ndimage.binary_dilation(skin, iterations=2), whole)
                vol = fuse(box_lo, box_hi, near_skin)
                parts.append((vol, _voxel_lookup(skin, whole)(vol.centres(np.arange(vol.tsdf.size))).reshape(vol.shape)))
    except SidecarError as exc:
        _say(reasons, f"{name}: depth fusion failed ({exc})")
        return []
    out = []
    for vol, keep in parts:
        vertices, faces = vol.mesh(keep, min_voxels=_min_voxels(vol))
        occ = OccluderMesh(name if len(parts) == 1 else f"{name}-{len(out) + 1}", "unknown", vertices / m_per_unit,
                           faces, {"method": "depth_fusion", "depth_frames": len(chosen), "voxel_m": vol.voxel_m})
        if len(faces) and occ.is_closed():
            out.append(occ)
    if not out:
        _say(reasons, f"{name}: the depth maps hold no closed surface in the object's box")
    return out


def _say(reasons: list[str] | None, message: str) -> None:
    if reasons is not None:
        reasons.append(message)


def _object_skins(volume) -> list[np.ndarray]:
    """Voxel masks of the objects' measured skins standing on the support plane, largest first. A skin that
    rises less than OBJECT_MIN_HEIGHT_M above the plane is the plane's own surface (a mat, or a patch the depth
    reads a little high): fused as an object it would fill what the objects beside it hide with a slab."""
    labels, n = ndimage.label(volume.measured_inside(), structure=np.ones((3, 3, 3)))
    sizes = np.bincount(labels.reshape(-1), minlength=n + 1)[1:]
    top = ndimage.maximum(volume.height_above_support(), labels, np.arange(1, n + 1)) if n else np.zeros(0)
    return [labels == k + 1 for k in np.argsort(-sizes)
            if sizes[k] >= _min_voxels(volume) and top[k] >= OBJECT_MIN_HEIGHT_M]


def _min_voxels(volume) -> int:
    """Solids (and measured skins) smaller than this many voxels are depth noise, not objects."""
    return max(MIN_SKIN_VOXELS, int(np.ceil(MIN_SKIN_M3 / volume.voxel_m**3)))


def _skin_box(volume, skin: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A skin's box grown across by its own horizontal size (the unseen back lies behind it), within lo..hi."""
    pts = volume.centres(np.flatnonzero(skin.reshape(-1)))
    s_lo, s_hi = pts.min(axis=0), pts.max(axis=0)
    grow = max(BOX_MARGIN_M, float(np.max(s_hi[:2] - s_lo[:2])))
    box_lo = np.array([s_lo[0] - grow, s_lo[1] - grow, lo[2]])
    box_hi = np.array([s_hi[0] + grow, s_hi[1] + grow, s_hi[2] + BOX_MARGIN_M])
    return np.maximum(box_lo, lo), np.minimum(box_hi, hi)


def _voxel_lookup(mask: np.ndarray, volume):
    """points (N, 3) → whether each falls in a voxel of `mask` (a mask on `volume`'s grid)."""

    def inside(points: np.ndarray) -> np.ndarray:
        ijk = np.rint((np.asarray(points, float) - volume.origin) / volume.voxel_m).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < np.array(mask.shape)), axis=1)
        out = np.zeros(len(ijk), bool)
        out[ok] = mask[ijk[ok, 0], ijk[ok, 1], ijk[ok, 2]]
        return out

    return inside
