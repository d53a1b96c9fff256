"""Composite virtual content over the footage: Cycles with a transparent film, alpha-over the clip.

The node tree is left in the .blend so an artist can tweak it. Blender 5.0 moved the
compositor to `Scene.compositing_node_group` (a node group with a Group Output); 4.2–4.5
use `Scene.node_tree` with a Composite node — both are handled here, nowhere else.
"""
from __future__ import annotations

import bpy

TREE_NAME = "AR Composite"


def setup_render(scene: bpy.types.Scene, samples: int = 4) -> None:
    """Cycles on the CPU, transparent film, footage-sized output; shadow catchers need Cycles.

    Preview settings: few samples, short light paths, no caustics, no denoiser (on 2 cores OIDN
    costs more per frame than it saves) and no light tree (it pays off with many lights, not with the
    sun and world of an AR scene: 7 % slower here); an artist raises them for the final render.
    """
    scene.render.engine = "CYCLES"
    cycles = scene.cycles
    cycles.device = "CPU"
    cycles.samples = samples
    cycles.use_adaptive_sampling = True
    cycles.adaptive_threshold = 0.05
    cycles.use_denoising = False
    cycles.use_light_tree = False
    cycles.max_bounces = 2
    cycles.diffuse_bounces = 1
    cycles.glossy_bounces = 1
    cycles.transmission_bounces = 0
    cycles.volume_bounces = 0
    cycles.caustics_reflective = cycles.caustics_refractive = False
    cycles.use_auto_tile = False
    scene.render.film_transparent = True
    scene.render.use_persistent_data = True
    # The footage passes through the compositor: a filmic/AgX view transform would change its colours.
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0


def _new_tree(scene: bpy.types.Scene):
    """(tree, output node, output socket name) for this Blender version."""
    if hasattr(scene, "compositing_node_group"):  # Blender ≥ 5.0
        tree = bpy.data.node_groups.get(TREE_NAME) or bpy.data.node_groups.new(TREE_NAME, "CompositorNodeTree")
        tree.nodes.clear()
        if not any(s.in_out == "OUTPUT" for s in tree.interface.items_tree):
            tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        scene.compositing_node_group = tree
        out = tree.nodes.new("NodeGroupOutput")
        return tree, out, 0
    scene.use_nodes = True
    tree = scene.node_tree
    tree.nodes.clear()
    out = tree.nodes.new("CompositorNodeComposite")
    return tree, out, "Image"


def setup_compositor(scene: bpy.types.Scene, clip: bpy.types.MovieClip, distorted: bool) -> bpy.types.NodeTree:
    """Render layers alpha-over the movie clip; re-distort the render when the solve has distortion."""
    tree, out, out_socket = _new_tree(scene)
    nodes, links = tree.nodes, tree.links
    footage = nodes.new("CompositorNodeMovieClip")
    footage.clip = clip
    footage.location = (-500, 200)
    layers = nodes.new("CompositorNodeRLayers")
    layers.scene = scene
    layers.location = (-500, -100)
    virtual = layers.outputs["Image"]
    if distorted:  # the render is of an ideal pinhole camera; the footage is distorted
        distort = nodes.new("CompositorNodeMovieDistortion")
        distort.clip = clip
        if "Type" in distort.inputs:  # Blender ≥ 5.0: a menu socket
            distort.inputs["Type"].default_value = "Distort"
        else:
            distort.distortion_type = "DISTORT"
        distort.location = (-250, -100)
        links.new(virtual, distort.inputs["Image"])
        virtual = distort.outputs["Image"]
    over = nodes.new("CompositorNodeAlphaOver")
    over.location = (0, 0)
    links.new(footage.outputs["Image"], over.inputs[1 if "Factor" in over.inputs[0].name else 0])
    links.new(virtual, over.inputs[2 if "Factor" in over.inputs[0].name else 1])
    out.location = (250, 0)
    links.new(over.outputs["Image"], out.inputs[out_socket])
    return tree


def setup_video_output(scene: bpy.types.Scene, filepath: str) -> None:
    """H.264 MP4 at the scene's size and fps (Blender 5.0 wants media_type before file_format)."""
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):
        settings.media_type = "VIDEO"
    settings.file_format = "FFMPEG"
    ff = scene.render.ffmpeg
    ff.format = "MPEG4"
    ff.codec = "H264"
    ff.constant_rate_factor = "MEDIUM"
    ff.audio_codec = "NONE"
    scene.render.filepath = filepath
    scene.render.use_file_extension = False
