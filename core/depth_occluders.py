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

from .depth_fusion import fuse_depth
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
#: Depth frames fused per object, evenly spread over those with a camera: neighbouring frames of a clip see
#: the same surface, so more frames add time, not coverage.
MAX_FRAMES = 24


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


def fused_object_occluder(depth: DepthFrames, cameras: list, bbox_world, support_plane, m_per_unit: float,
                          name: str, reasons: list[str] | None = None) -> OccluderMesh | None:
    """Closed occluder fused from depth inside the object's grown box, or None (the reason appended).

    support_plane: (normal, offset) in world units, normal pointing up out of the plane, or None."""
    lo, hi = (np.asarray(b, float) * m_per_unit for b in bbox_world)
    if float(np.max(hi - lo)) > MAX_OBJECT_M:
        if reasons is not None:
            reasons.append(f"{name}: not fused from depth: its points span {float(np.max(hi - lo)):.1f} m, more than "
                           f"an object ({MAX_OBJECT_M} m)")
        return None
    lo, hi = lo - BOX_MARGIN_M, hi + BOX_MARGIN_M
    plane = None
    if support_plane is not None:
        normal = np.asarray(support_plane[0], float)
        plane = (normal, float(support_plane[1]) * m_per_unit)
        if abs(normal[2]) > 0.9:  # the box reaches 2 cm below the plane the object stands on (world z up)
            lo[2] = min(lo[2], -plane[1] / normal[2] - 0.02)
    have = [i for i, c in enumerate(cameras) if c is not None]
    chosen = {have[int(round(k))] for k in np.linspace(0, len(have) - 1, min(MAX_FRAMES, len(have)))} if have else set()
    scaled = [_metric_camera(cam, m_per_unit) if i in chosen else None for i, cam in enumerate(cameras)]
    voxel_m = max(VOXEL_M, float(np.cbrt(np.prod(hi - lo) / MAX_BOX_VOXELS)))
    try:
        vertices, faces = fuse_depth(depth, scaled, bounds=(lo, hi), voxel_m=voxel_m, trunc_m=3.0 * voxel_m,
                                     support_plane=plane)
    except SidecarError as exc:
        if reasons is not None:
            reasons.append(f"{name}: depth fusion failed ({exc})")
        return None
    occ = OccluderMesh(name, "unknown", vertices / m_per_unit, faces,
                       {"method": "depth_fusion", "depth_frames": len(chosen), "voxel_m": voxel_m})
    if not len(faces) or not occ.is_closed():
        if reasons is not None:
            reasons.append(f"{name}: the depth maps hold no closed surface in the object's box")
        return None
    return occ
