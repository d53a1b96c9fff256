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
VOXEL_M = 0.005
TRUNC_M = 0.015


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


def fused_object_occluder(depth: DepthFrames, cameras: list, bbox_world, support_plane, m_per_unit: float,
                          name: str, reasons: list[str] | None = None) -> OccluderMesh | None:
    """Closed occluder fused from depth inside the object's grown box, or None (the reason appended).

    support_plane: (normal, offset) in world units, normal pointing up out of the plane, or None."""
    lo, hi = (np.asarray(b, float) * m_per_unit for b in bbox_world)
    lo, hi = lo - BOX_MARGIN_M, hi + BOX_MARGIN_M
    plane = None
    if support_plane is not None:
        normal = np.asarray(support_plane[0], float)
        offset = float(support_plane[1]) * m_per_unit
        plane = (normal, offset)
        lo[2] = min(lo[2], -offset / normal[2] - 0.02) if abs(normal[2]) > 0.9 else lo[2]
    scaled = []
    for cam in cameras:
        if cam is None:
            scaled.append(None)
            continue
        cam = np.array(cam, float)
        cam[:3, 3] *= m_per_unit
        scaled.append(cam)
    try:
        vertices, faces = fuse_depth(depth, scaled, bounds=(lo, hi), voxel_m=VOXEL_M, trunc_m=TRUNC_M,
                                     support_plane=plane)
    except SidecarError as exc:
        if reasons is not None:
            reasons.append(f"{name}: depth fusion failed ({exc})")
        return None
    occ = OccluderMesh(name, "unknown", vertices / m_per_unit, faces,
                       {"method": "depth_fusion", "depth_frames": int(sum(c is not None for c in cameras)),
                        "voxel_m": VOXEL_M})
    if not len(faces) or not occ.is_closed():
        if reasons is not None:
            reasons.append(f"{name}: the depth maps hold no closed surface in the object's box")
        return None
    return occ
