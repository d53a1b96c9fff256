"""Thumbnail of a gallery mesh: a shaded orthographic view rasterised with numpy and PIL (no Blender in core).

Triangles are drawn far to near (painter's order) with Lambert shading: enough for a picture in a list.
"""
from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image, ImageDraw

#: View direction (from the object towards the camera) and light, in the mesh frame (Z up): a three-quarter view.
_VIEW = np.array([0.55, -0.75, 0.45])
_LIGHT = np.array([0.3, -0.5, 0.8])


def render_thumbnail(mesh: trimesh.Trimesh, size_px: int = 256, max_faces: int = 20000) -> Image.Image:
    back = _VIEW / np.linalg.norm(_VIEW)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    tris = mesh.triangles
    normals = mesh.face_normals
    if len(tris) > max_faces:
        keep = np.random.default_rng(0).choice(len(tris), max_faces, replace=False)
        tris, normals = tris[keep], normals[keep]
    centre = (mesh.bounds[0] + mesh.bounds[1]) / 2.0
    rel = tris - centre
    u, v, depth = rel @ right, rel @ up, rel @ back
    span = max(np.abs(u).max(), np.abs(v).max()) * 1.1 or 1.0
    scale = size_px / (2.0 * span)
    px = np.stack([size_px / 2.0 + u * scale, size_px / 2.0 - v * scale], axis=-1)
    facing = normals @ back
    light = _LIGHT / np.linalg.norm(_LIGHT)
    shade = 0.25 + 0.75 * np.abs(normals @ light)  # scans have unreliable winding: shade both sides
    img = Image.new("RGBA", (size_px, size_px), (0, 0, 0, 0))
    draw = ImageDraw.Draw(img)
    for i in np.argsort(depth.mean(axis=1)):
        g = int(255 * shade[i] * (1.0 if facing[i] >= 0 else 0.8))
        draw.polygon([tuple(p) for p in px[i]], fill=(g, int(g * 0.95), int(g * 0.85), 255))
    return img
