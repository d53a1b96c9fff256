"""The one layer that turns core results into Blender data.

Everything it creates lives in the add-on's generated collections under "AR Scene" and is
tagged with the custom property GENERATED_TAG (and the name it was made under, NAME_TAG); a re-run
replaces tagged objects only, so user objects are never deleted or moved.
"""
from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from ..core.camera import SENSOR_WIDTH_MM, Intrinsics, blender_from_opencv_cam
from ..core.footage import FootageInfo
from ..core.reconstruction import Reconstruction
from .clip_context import delete_tracks

GENERATED_TAG = "ar_scene_generated"
#: The name a generated object was made under. An artist's copy of one (Shift+D) carries both tags but not
#: that name, so it is theirs: a re-run leaves it alone, as it does a generated object they renamed.
NAME_TAG = "ar_scene_name"
ROOT_COLLECTION = "AR Scene"
CAMERA_NAME = "AR Camera"


# --- collections ------------------------------------------------------------------------------

def generated_collection(scene: bpy.types.Scene, name: str | None = None) -> bpy.types.Collection:
    """The add-on's root collection, or its child `name` (created on first use)."""
    root = next((c for c in scene.collection.children if c.get(GENERATED_TAG) and c.name.startswith(ROOT_COLLECTION)), None)
    if root is None:
        root = bpy.data.collections.new(ROOT_COLLECTION)
        root[GENERATED_TAG] = True
        scene.collection.children.link(root)
    if name is None:
        return root
    child = next((c for c in root.children if c.get(GENERATED_TAG) == name), None)
    if child is None:
        child = bpy.data.collections.new(f"AR {name.title()}")
        child[GENERATED_TAG] = name
        root.children.link(child)
    return child


def mark_generated(obj: bpy.types.Object, kind=True) -> None:
    obj[GENERATED_TAG] = kind
    obj[NAME_TAG] = obj.name


def generated_kind(obj: bpy.types.Object):
    """The GENERATED_TAG of an object this add-on made (True or what it is, e.g. "points"), else None."""
    kind = obj.get(GENERATED_TAG)
    return kind if kind and obj.get(NAME_TAG, obj.name) == obj.name else None  # files before NAME_TAG: by tag


def clear_generated(collection: bpy.types.Collection) -> None:
    """Remove the objects this add-on generated in `collection`; leave anything else alone."""
    for obj in list(collection.objects):
        if generated_kind(obj):
            _remove(obj)


def _remove(obj: bpy.types.Object) -> None:
    """Remove the object, and its data once nothing else uses it (else it stays in the file as an orphan)."""
    data = obj.data
    bpy.data.objects.remove(obj, do_unlink=True)
    if data is not None and data.users == 0:
        getattr(bpy.data, _data_collection(data)).remove(data)


def _data_collection(data) -> str:
    return {bpy.types.Mesh: "meshes", bpy.types.Camera: "cameras", bpy.types.SunLight: "lights"}.get(
        type(data), "meshes")


def new_object(name: str, data, collection: bpy.types.Collection) -> bpy.types.Object:
    obj = bpy.data.objects.new(name, data)
    mark_generated(obj)
    collection.objects.link(obj)
    return obj


# --- footage ----------------------------------------------------------------------------------

def clip_filepath(info: FootageInfo) -> str:
    """What Blender's MovieClip loader wants: the video, or the first file of a sequence."""
    return info.files[0] if info.kind == "sequence" else str(Path(info.path).resolve())


def load_footage(scene: bpy.types.Scene, info: FootageInfo,
                 frame_range: tuple[int, int] | None = None) -> bpy.types.MovieClip:
    """Load the clip, match the scene's fps and resolution to it and its frame range to the footage
    frames `frame_range` (1-based, inclusive; default the whole clip): the preview renders and the
    physics bakes the scene's range, which outside a processed range has no solved camera."""
    path = clip_filepath(info)
    clip = next((c for c in bpy.data.movieclips if bpy.path.abspath(c.filepath) == path), None)
    if clip is None:
        clip = bpy.data.movieclips.load(path)
    clip.frame_start = 1
    scene.active_clip = clip
    first, last = frame_range or (1, info.frame_count)
    scene.frame_start, scene.frame_end = (int(f) for f in info.blender_frames()[[first - 1, last - 1]])
    fps = info.playback_fps
    scene.render.fps = max(1, round(fps))
    scene.render.fps_base = scene.render.fps / fps
    scene.render.resolution_x = info.width
    scene.render.resolution_y = info.height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    scene.ar_scene.footage_path = str(Path(info.path).resolve())  # the .blend may be opened from anywhere
    return clip


def ensure_camera(scene: bpy.types.Scene, clip: bpy.types.MovieClip | None) -> bpy.types.Object:
    """The add-on's camera (created once, reused on re-runs), with the clip as background."""
    coll = generated_collection(scene, "tracking")
    cam_obj = next((o for o in coll.objects if generated_kind(o) and o.type == "CAMERA"), None)
    if cam_obj is None:
        cam_obj = new_object(CAMERA_NAME, bpy.data.cameras.new(CAMERA_NAME), coll)
    cam = cam_obj.data
    if clip is not None:
        cam.show_background_images = True
        bg = cam.background_images[0] if len(cam.background_images) else cam.background_images.new()
        bg.source = "MOVIE_CLIP"
        bg.clip = clip
        bg.alpha = 1.0
        bg.clip_user.use_render_undistorted = False
    scene.camera = cam_obj
    return cam_obj


def apply_intrinsics(cam_obj: bpy.types.Object, clip: bpy.types.MovieClip | None, intr: Intrinsics) -> None:
    """Set lens, sensor and shift (and the clip's tracking camera) from OpenCV intrinsics.

    Blender's shift is in units of the larger image side; a positive shift moves the view
    right/up, i.e. the principal point left/down in OpenCV pixels.
    """
    cam = cam_obj.data
    longer = max(intr.width, intr.height)
    cam.sensor_fit = "HORIZONTAL" if intr.width >= intr.height else "VERTICAL"
    cam.sensor_width = cam.sensor_height = SENSOR_WIDTH_MM
    cam.lens = intr.fx * SENSOR_WIDTH_MM / longer
    cam.shift_x = ((intr.width - 1) / 2.0 - intr.cx) / longer
    cam.shift_y = (intr.cy - (intr.height - 1) / 2.0) / longer
    if clip is None:
        return
    tcam = clip.tracking.camera
    tcam.sensor_width = SENSOR_WIDTH_MM * intr.width / longer
    tcam.units = "MILLIMETERS"
    tcam.focal_length = cam.lens * intr.width / longer if intr.width < intr.height else cam.lens
    tcam.principal_point_pixels = (intr.cx + 0.5, intr.height - (intr.cy + 0.5))
    k = list(intr.distortion_params) + [0.0, 0.0]
    tcam.distortion_model = "POLYNOMIAL"
    tcam.k1, tcam.k2, tcam.k3 = k[0], k[1], 0.0


# --- reconstruction ---------------------------------------------------------------------------

def animate_camera(cam_obj: bpy.types.Object, rec: Reconstruction, info: FootageInfo) -> None:
    """Keyframe the camera on every registered frame (at its Blender frame), with continuous Euler angles."""
    old = cam_obj.animation_data.action if cam_obj.animation_data else None
    cam_obj.animation_data_clear()
    if old is not None and old.users == 0:  # the last solve's action would stay in the file as an orphan
        bpy.data.actions.remove(old)
    cam_obj.rotation_mode = "XYZ"
    poses = blender_from_opencv_cam(rec.world_from_cv_cam)
    to_scene = info.blender_frames()
    prev = None
    for frame, pose in zip(to_scene[rec.frames - 1], poses):
        loc, rot, _ = to_matrix(pose).decompose()
        euler = rot.to_euler("XYZ", prev) if prev is not None else rot.to_euler("XYZ")
        prev = euler
        cam_obj.location = loc
        cam_obj.rotation_euler = euler
        cam_obj.keyframe_insert("location", frame=int(frame))
        cam_obj.keyframe_insert("rotation_euler", frame=int(frame))
    _keyframe_quality(cam_obj, rec, to_scene)


def _keyframe_quality(cam_obj: bpy.types.Object, rec: Reconstruction, to_scene: np.ndarray) -> None:
    """Per-frame solve quality as animated custom properties (visible in the Graph Editor)."""
    cam_obj["ar_reprojection_error_px"] = 0.0
    cam_obj["ar_track_count"] = 0
    for frame, err, count in zip(to_scene[rec.frames - 1], rec.frame_error_px, rec.frame_track_count):
        cam_obj["ar_reprojection_error_px"] = float(err)
        cam_obj["ar_track_count"] = int(count)
        cam_obj.keyframe_insert('["ar_reprojection_error_px"]', frame=int(frame))
        cam_obj.keyframe_insert('["ar_track_count"]', frame=int(frame))


def write_points(scene: bpy.types.Scene, rec: Reconstruction) -> bpy.types.Object:
    """The sparse cloud as a point-cloud object with a colour attribute (not rendered)."""
    coll = generated_collection(scene, "tracking")
    for obj in list(coll.objects):
        if generated_kind(obj) == "points":
            _remove(obj)
    mesh = bpy.data.meshes.new("AR Points")
    n = len(rec.points_xyz)
    mesh.vertices.add(n)
    mesh.vertices.foreach_set("co", rec.points_xyz.astype(np.float32).ravel())
    mesh.vertices.foreach_set("select", np.zeros(n, dtype=bool))  # new vertices come selected: Set Floor reads these
    colour = mesh.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
    rgba = np.ones((n, 4), dtype=np.float32)
    rgba[:, :3] = (rec.points_rgb.astype(np.float32) / 255.0) ** 2.2  # sRGB → linear (approx.)
    colour.data.foreach_set("color", rgba.ravel())
    err = mesh.attributes.new("reprojection_error_px", "FLOAT", "POINT")
    err.data.foreach_set("value", rec.points_error_px.astype(np.float32))
    mesh.update()
    obj = new_object("AR Points", mesh, coll)
    mark_generated(obj, "points")
    obj.hide_render = True
    _add_points_display(obj)
    return obj


def _add_points_display(obj: bpy.types.Object) -> None:
    """Show the vertices as small points in the viewport (Mesh to Points geometry nodes)."""
    group = bpy.data.node_groups.get("AR Points Display")
    if group is None:
        group = bpy.data.node_groups.new("AR Points Display", "GeometryNodeTree")
        group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
        group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
        n_in = group.nodes.new("NodeGroupInput")
        n_out = group.nodes.new("NodeGroupOutput")
        to_points = group.nodes.new("GeometryNodeMeshToPoints")
        to_points.inputs["Radius"].default_value = 0.004
        group.links.new(n_in.outputs[0], to_points.inputs["Mesh"])
        group.links.new(to_points.outputs["Points"], n_out.inputs[0])
    mod = obj.modifiers.new("AR Points Display", "NODES")
    mod.node_group = group


def write_tracks(clip: bpy.types.MovieClip, rec: Reconstruction, info: FootageInfo, max_tracks: int = 800) -> int:
    """Write the solve's 2D tracks into the clip so artists can inspect them in the Clip Editor.

    Previously generated tracks (name prefix "AR_") are replaced; the artist's own tracks stay.
    The longest tracks are kept when there are more than `max_tracks`.
    """
    tracks = clip.tracking.tracks
    delete_tracks(clip, {t.name for t in tracks if t.name.startswith("AR_")})
    obs = rec.observations.copy()
    if not len(obs):
        return 0
    obs[:, 1] = info.blender_frames()[obs[:, 1].astype(np.int64) - 1]  # decode index → clip frame
    order = np.argsort(obs[:, 0], kind="stable")
    obs = obs[order]
    ids, starts, counts = np.unique(obs[:, 0].astype(np.int64), return_index=True, return_counts=True)
    keep = np.argsort(-counts, kind="stable")[:max_tracks]
    w, h = rec.intrinsics.width, rec.intrinsics.height
    for k in sorted(keep):
        rows = obs[starts[k]:starts[k] + counts[k]]
        rows = rows[np.argsort(rows[:, 1])]
        track = tracks.new(name=f"AR_{ids[k]}", frame=int(rows[0, 1]))
        for _, frame, x, y in rows:
            track.markers.insert_frame(int(frame), co=((x + 0.5) / w, 1.0 - (y + 0.5) / h))
        last = int(rows[-1, 1])
        if last < clip.frame_duration:
            track.markers.insert_frame(last + 1, co=((rows[-1, 2] + 0.5) / w, 1.0 - (rows[-1, 3] + 0.5) / h)).mute = True
    return len(keep)


# --- meshes -----------------------------------------------------------------------------------

def mesh_from_arrays(name: str, vertices: np.ndarray, faces: list | np.ndarray) -> bpy.types.Mesh:
    """A Blender mesh from vertex positions and polygons (triangles or one n-gon per row/list)."""
    mesh = bpy.data.meshes.new(name)
    verts = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    polys = [list(map(int, f)) for f in faces]
    mesh.vertices.add(len(verts))
    mesh.vertices.foreach_set("co", verts.ravel())
    loop_totals = np.array([len(p) for p in polys], dtype=np.int32)
    mesh.loops.add(int(loop_totals.sum()))
    mesh.loops.foreach_set("vertex_index", np.concatenate(polys).astype(np.int32) if polys else np.zeros(0, np.int32))
    mesh.polygons.add(len(polys))
    mesh.polygons.foreach_set("loop_start", np.concatenate([[0], np.cumsum(loop_totals)[:-1]]).astype(np.int32))
    mesh.polygons.foreach_set("loop_total", loop_totals)
    mesh.update(calc_edges=True)
    mesh.validate()
    return mesh


def to_matrix(m: np.ndarray) -> Matrix:
    """A 4×4 numpy transform as a mathutils Matrix (for matrix_world and keyframes)."""
    return Matrix([list(map(float, row)) for row in np.asarray(m)])


# --- planes -----------------------------------------------------------------------------------

#: Which plane labels catch shadows (virtual objects rest on them) and which hide virtual content.
SHADOW_CATCHER_LABELS = {"floor", "table"}


def write_planes(scene: bpy.types.Scene, planes: list) -> list[bpy.types.Object]:
    """Each plane as a mesh of its boundary polygon: floors/tables catch shadows, the rest are holdouts."""
    coll = generated_collection(scene, "planes")
    clear_generated(coll)
    objects = []
    for i, plane in enumerate(planes):
        polygon = np.asarray(plane.polygon, dtype=np.float64)
        if len(polygon) < 3:
            continue
        obj = new_object(f"AR Plane {i} ({plane.label})", mesh_from_arrays(f"AR Plane {i}", polygon,
                                                                               [list(range(len(polygon)))]), coll)
        normal = np.asarray(plane.normal, dtype=np.float64)
        if np.dot(_newell_normal(polygon), normal) < 0:  # face the plane's normal (up for floors)
            obj.data.flip_normals()
        obj["ar_label"] = plane.label
        obj["ar_normal"] = [float(v) for v in normal]
        obj["ar_offset"] = float(plane.offset)
        obj["ar_area_m2"] = float(plane.area_m2)
        obj.is_shadow_catcher = plane.label in SHADOW_CATCHER_LABELS
        obj.is_holdout = plane.label not in SHADOW_CATCHER_LABELS
        obj.visible_shadow = False  # real surfaces' own shadows are already in the footage: catch, never cast
        objects.append(obj)
    return objects


def _newell_normal(polygon: np.ndarray) -> np.ndarray:
    nxt = np.roll(polygon, -1, axis=0)
    return np.array([
        np.sum((polygon[:, 1] - nxt[:, 1]) * (polygon[:, 2] + nxt[:, 2])),
        np.sum((polygon[:, 2] - nxt[:, 2]) * (polygon[:, 0] + nxt[:, 0])),
        np.sum((polygon[:, 0] - nxt[:, 0]) * (polygon[:, 1] + nxt[:, 1])),
    ])


# --- fitted gallery objects -------------------------------------------------------------------

def gallery_mesh(gallery, entry) -> bpy.types.Mesh:
    """The entry's mesh.ply as one shared Blender mesh (fitted instances link to it)."""
    import trimesh

    name = f"AR Gallery {entry.id}"
    mesh = bpy.data.meshes.get(name)
    if mesh is not None and mesh.get("ar_gallery_updated") == entry.updated:
        return mesh
    tm = trimesh.load(str(Path(gallery.root) / entry.path("mesh")), force="mesh", process=False)
    mesh = mesh_from_arrays(name, np.asarray(tm.vertices), np.asarray(tm.faces))
    mesh["ar_gallery_updated"] = entry.updated
    mesh.asset_mark()  # the gallery's scans show up in the Asset Browser (Current File)
    mesh.asset_data.description = f"AR Scene gallery entry {entry.id} ({entry.name})"
    return mesh


def write_fitted_objects(scene: bpy.types.Scene, objects: list, gallery) -> list[bpy.types.Object]:
    """Each fitted object as a linked instance of its gallery mesh at its pose (not rendered:
    the occluder stage adds the holdout version)."""
    coll = generated_collection(scene, "objects")
    clear_generated(coll)
    written = []
    for i, fit in enumerate(objects):
        if fit.gallery_id is None:
            continue
        entry = gallery.get(fit.gallery_id)
        obj = new_object(f"AR {entry.name}", gallery_mesh(gallery, entry), coll)
        obj.matrix_world = to_matrix(fit.world_from_object)
        obj["ar_gallery_id"] = entry.id
        obj["ar_score"] = float(fit.score)
        obj["ar_inlier_ratio"] = float(fit.inlier_ratio)
        obj["ar_residual_m"] = float(fit.residual_m or 0.0)
        obj["ar_object_index"] = i
        obj["ar_moving"] = bool(fit.moving)  # it moved during the clip: the pose is where it stood
        proxies = entry.paths("proxy")
        obj["ar_proxy"] = str(Path(gallery.root) / proxies[0]) if proxies else ""
        obj.hide_render = True
        written.append(obj)
    return written


# --- occluders --------------------------------------------------------------------------------

def write_occluders(scene: bpy.types.Scene, occluders: list, fitted: list | None = None) -> list[bpy.types.Object]:
    """Closed holdout meshes: they hide virtual content behind real things and never render themselves. A fitted
    object's holdout is parented to its object (`fitted`, as `write_fitted_objects` wrote them), so it follows the
    object when the artist moves it."""
    coll = generated_collection(scene, "occluders")
    clear_generated(coll)
    parents = {int(o["ar_object_index"]): o for o in fitted or []}
    written = []
    for occ in occluders:
        obj = new_object(f"AR Occluder {occ.name}", mesh_from_arrays(f"AR Occluder {occ.name}", occ.vertices,
                                                                      occ.faces), coll)
        obj.is_holdout = True
        obj.visible_shadow = False  # hides virtual content only; real objects' shadows are in the footage
        obj.display_type = "WIRE"
        obj["ar_kind"] = occ.kind
        obj["ar_dilation_mm"] = float(occ.dilation_m * 1000.0)
        parent = parents.get(occ.source.get("object", -1))
        if parent is not None:  # vertices stay in world coordinates: the parent's inverse cancels its pose
            obj.parent = parent
            obj.matrix_parent_inverse = parent.matrix_world.inverted()
        written.append(obj)
    return written


def ensure_lighting(scene: bpy.types.Scene) -> None:
    """A soft key light and a grey world, so virtual objects are lit and cast shadows on the catchers."""
    coll = generated_collection(scene, "tracking")
    if not any(generated_kind(o) == "light" for o in coll.objects):
        sun = bpy.data.lights.new("AR Sun", "SUN")
        sun.energy = 3.0
        sun.angle = np.radians(8.0)
        obj = new_object("AR Sun", sun, coll)
        mark_generated(obj, "light")
        obj.rotation_euler = (np.radians(35.0), 0.0, np.radians(30.0))
    world = scene.world or bpy.data.worlds.new("AR World")
    scene.world = world
    world.use_nodes = True
    background = next((n for n in world.node_tree.nodes if n.type == "BACKGROUND"), None)
    if background is not None:
        background.inputs["Color"].default_value = (0.5, 0.5, 0.5, 1.0)
        background.inputs["Strength"].default_value = 0.6
